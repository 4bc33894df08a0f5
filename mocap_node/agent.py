"""The node agent: one asyncio process per sensor, from its source through the pipeline to the hub.

Tasks, owned by one TaskGroup: the sensor loop (read a frame, run the pipeline, hand it to the link; never waits
on the network; a base.PacedSource pushes its frames from timer callbacks instead of being iterated), the hub
link (transport.HubLink), the command loop (pause, resume, set tilt, set rate from the hub) and a periodic status
line. A stop Event, set by SIGTERM/SIGINT (or by the source running out), ends them; the clean stop that follows
(closing the source, sending BYE) is bounded by `asyncio.timeout(shutdown_timeout_s)`.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import math
import signal
import time
from collections.abc import Callable, Mapping
from dataclasses import replace
from typing import Any

import zmq.asyncio

import mocap_node
from mocap_node.config import MIN_RATE_HZ, SMOOTHING_MODES, NodeConfig
from mocap_node.pipeline import SensorPipeline, Smoothing
from mocap_node.sources.base import PacedSource, SensorFrame, SkeletonSource
from mocap_node.transport import HubLink, LinkCounters
from shared import protocol
from shared.errors import ConfigError
from shared.topology import topology

log = logging.getLogger(__name__)

#: the CONFIG settings the agent applies (the link takes its own: hello_ack, resend_hello)
_CONFIG_KEYS = frozenset({"rate_hz", "smoothing"})
#: a warning about the hub's requests repeats at most this often (a flood once logged 39,000 lines)
_WARN_PERIOD_S = 5.0


def make_hello(config: NodeConfig, source: SkeletonSource, rate_hz: float | None = None) -> protocol.Hello:
    """HELLO for this node: the source's description, with the configured ids and rate."""
    info = source.info
    return protocol.Hello(
        node_id=config.node_id,
        sensor_id=config.sensor_id or info.sensor_id,
        sensor_model=info.model,
        topology=info.topology,
        software_version=mocap_node.__version__,
        rate_hz=float(rate_hz or config.rate_hz or info.rate_hz),
        tilt_deg=info.tilt_deg,
        fov_deg=info.fov_deg,
        depth_range_m=info.depth_range_m,
    )


def smoothing_of(config: NodeConfig, mode: str | None = None) -> Smoothing:
    return Smoothing(
        mode=mode or config.smoothing,
        window=config.smoothing_window,
        one_euro_min_cutoff_hz=config.one_euro_min_cutoff_hz,
        one_euro_beta=config.one_euro_beta,
    )


class RateLimiter:
    """Passes frames at most at rate_hz (None: all), by capture time, tolerant of capture jitter.

    A frame passes when it is no earlier than half a source period before the next due time, so a 30 Hz source
    limited to 20 Hz passes two frames in three, not one in two.
    """

    def __init__(self, rate_hz: float | None, source_rate_hz: float) -> None:
        self.source_period_ns = int(1e9 / source_rate_hz)
        self.rate_hz = rate_hz
        self._next_due_ns: int | None = None

    @property
    def rate_hz(self) -> float | None:
        return self._rate_hz

    @rate_hz.setter
    def rate_hz(self, value: float | None) -> None:
        if value is not None and not MIN_RATE_HZ <= value <= 1000:
            raise ValueError(f"rate limit must be in [{MIN_RATE_HZ:g}, 1000] Hz, got {value!r}")
        self._rate_hz = value
        self._period_ns = None if value is None else int(1e9 / value)
        self._next_due_ns = None

    def admit(self, t_capture_ns: int) -> bool:
        if self._period_ns is None:
            return True
        if self._next_due_ns is not None and t_capture_ns < self._next_due_ns - self.source_period_ns // 2:
            return False
        due = (
            t_capture_ns + self._period_ns
            if self._next_due_ns is None
            else self._next_due_ns + self._period_ns
        )
        if (
            due <= t_capture_ns
        ):  # after a gap (drops, a pause) restart from now instead of bursting to catch up
            due = t_capture_ns + self._period_ns
        self._next_due_ns = due
        return True


class NodeAgent:
    """One sensor's agent. `await agent.run(stop)` returns after `stop` is set and the clean stop is done.

    node_clock_ns: the clock the source's t_capture_ns is on, used for CLOCK_PONG and HEARTBEAT times, so the
    hub's clock sync maps capture times correctly. By default the source's own `now_ns()` when it has one (a
    source whose frames carry a clock of their own, like a simulated sensor's skewed clock, must offer it), else
    the host's wall clock, which replay, bridge and hardware sources stamp frames with.
    """

    def __init__(
        self,
        config: NodeConfig,
        source: SkeletonSource,
        *,
        context: zmq.asyncio.Context | None = None,
        node_clock_ns: Callable[[], int] | None = None,
    ) -> None:
        self.config = config
        self.source = source
        self.counters = LinkCounters()
        self.paused = False
        self._context = context
        self._node_clock_ns = node_clock_ns or getattr(source, "now_ns", None) or time.time_ns
        info = source.info
        self.hello = make_hello(config, source)
        self.pipeline = SensorPipeline(self.hello.sensor_id, topology(info.topology), smoothing_of(config))
        self.rate = RateLimiter(config.rate_hz, info.rate_hz)
        self._commands: asyncio.Queue[protocol.Command | dict[str, Any]] = asyncio.Queue(maxsize=64)
        self._dropped_requests = 0
        self._dropped_warned_at = -math.inf
        self._warned_at: dict[str, float] = {}
        self.link: HubLink | None = None

    # --- hub requests, queued so the link's receive loop never waits on them -------------------------------
    def _enqueue(self, request: protocol.Command | dict[str, Any]) -> None:
        """Queue a hub request; when the queue is full the oldest goes (a later request supersedes it: a flood of
        10,000 requests once dropped the PAUSE that came last), with one counted warning every few seconds."""
        if self._commands.full():
            self._commands.get_nowait()
            self._dropped_requests += 1
            now = time.monotonic()
            if now - self._dropped_warned_at >= _WARN_PERIOD_S:
                log.warning("hub requests arrive faster than they can be applied; %d dropped so far (the oldest "
                            "first)", self._dropped_requests)  # fmt: skip
                self._dropped_warned_at = now
        self._commands.put_nowait(request)

    def _warn(self, key: str, message: str, *args: object) -> None:
        """log.warning, at most once every _WARN_PERIOD_S per key (the hub may repeat a bad request endlessly)."""
        now = time.monotonic()
        if now - self._warned_at.get(key, -math.inf) >= _WARN_PERIOD_S:
            self._warned_at[key] = now
            log.warning(message + " (further such warnings muted for %g s)", *args, _WARN_PERIOD_S)

    def _on_config(self, settings: Mapping[str, Any]) -> None:
        known = {k: v for k, v in settings.items() if k in _CONFIG_KEYS}  # (others change nothing: not queued)
        if known:
            self._enqueue(known)

    async def _apply(self, request: protocol.Command | dict[str, Any]) -> None:
        if isinstance(request, dict):
            if "rate_hz" in request:
                await self._apply(protocol.Command(protocol.CommandName.SET_RATE, float(request["rate_hz"])))
            mode = request.get("smoothing")
            if isinstance(mode, bool):  # on: the configured mode, or the paper's joint average; off: none
                configured = self.config.smoothing
                mode = ("average" if configured == "none" else configured) if mode else "none"
            if isinstance(mode, str):
                if mode in SMOOTHING_MODES:
                    self.pipeline.smoothing = smoothing_of(self.config, mode)
                    log.info("smoothing set to %s by the hub", mode)
                else:
                    log.warning(
                        "hub asked for unknown smoothing %r; keeping %s", mode, self.pipeline.smoothing.mode
                    )
            return
        name, value = request.name, request.value
        if name is protocol.CommandName.PAUSE:
            self.paused = True
            log.info("paused by the hub")
        elif name is protocol.CommandName.RESUME:
            self.paused = False
            log.info("resumed by the hub")
        elif name is protocol.CommandName.SET_RATE:
            if value is None or not (MIN_RATE_HZ <= value <= 120):
                self._warn("set_rate", "ignored set_rate %r: need %g <= Hz <= 120", value, MIN_RATE_HZ)
                return
            self.rate.rate_hz = float(value)
            self.hello = replace(self.hello, rate_hz=min(float(value), self.source.info.rate_hz))
            if self.link is not None:
                self.link.update_hello(self.hello)
            log.info("send rate set to %.1f Hz by the hub", value)
        elif name is protocol.CommandName.SET_TILT:
            set_tilt = getattr(self.source, "set_tilt", None)
            if value is None or set_tilt is None:
                self._warn("set_tilt", "ignored set_tilt %r: source %s has no tilt motor", value, self.source.info.model)
                return
            try:
                async with asyncio.timeout(5.0):
                    applied = await set_tilt(float(value))
            except TimeoutError:
                log.warning("set_tilt %.1f deg timed out", value)
                return
            except Exception as exc:  # a motor failing must not take the node down
                log.warning("set_tilt %.1f deg failed: %s", value, exc)
                return
            log.info("tilt set to %s deg by the hub", applied)

    async def _command_loop(self) -> None:
        while True:
            request = await self._commands.get()
            try:
                await self._apply(request)
            except (ValueError, TypeError) as exc:  # a bad value from the hub must not take the node down
                log.warning("ignored hub request %r: %s", request, exc)

    # --- the sensor loop -------------------------------------------------------------------------------------
    async def _sensor_loop(self, stop: asyncio.Event, link: HubLink) -> None:
        on_frame = functools.partial(self._on_frame, link)
        try:
            if isinstance(self.source, PacedSource):  # one timer callback per frame, no task switch
                await self.source.deliver(on_frame)
            else:
                async for frame in self.source:
                    on_frame(frame)
            if self.counters.frames_read == 0:
                log.warning("source %s ended without a single frame (were all its records skipped? the warnings "
                            "above say why)", self.config.source)
            else:
                log.info("source %s ended after %d frames", self.config.source, self.counters.frames_read)
        finally:
            stop.set()

    def _on_frame(self, link: HubLink, frame: SensorFrame) -> None:
        """One frame from the source: count it, thin it, run the pipeline and hand it to the link (which sends it
        at once or queues it; it never waits on the network)."""
        self.counters.frames_read += 1
        if self.paused or not self.rate.admit(frame.t_capture_ns):
            return
        try:
            message = self.pipeline.process(frame)
        except ValueError as exc:  # a malformed frame from a driver: drop it, keep the sensor running
            self.counters.frames_dropped += 1
            log.warning("dropped frame at %d: %s", frame.t_capture_ns, exc)
            return
        link.send_frame(message)

    async def _status_loop(self, link: HubLink) -> None:
        while True:
            await asyncio.sleep(self.config.status_interval_s)
            log.info("%s", self.status_line(link))

    def status_line(self, link: HubLink | None = None) -> str:
        c = self.counters
        hub = "connected" if link is not None and link.connected else "disconnected"
        paused = " paused" if self.paused else ""
        return (
            f"status: frames read={c.frames_read} sent={c.frames_sent} dropped={c.frames_dropped} "
            f"hub={hub}{paused}"
        )

    # --- lifecycle -------------------------------------------------------------------------------------------
    async def run(self, stop: asyncio.Event) -> None:
        """Stream until `stop` is set (or the source ends), then stop cleanly within shutdown_timeout_s."""
        context = self._context or zmq.asyncio.Context()
        link = HubLink(
            self.config,
            self.hello,
            context=context,
            counters=self.counters,
            on_command=self._enqueue,
            on_config=self._on_config,
            paused=lambda: self.paused,
            node_clock_ns=self._node_clock_ns,
        )
        self.link = link
        log.info(
            "started: node %s, sensor %s (%s) from %s, hub %s",
            self.hello.node_id,
            self.hello.sensor_id,
            self.hello.sensor_model,
            self.config.source,
            self.config.hub,
        )
        reason = "stop"
        try:
            async with asyncio.TaskGroup() as tasks:
                children = [
                    tasks.create_task(link.run(), name="hub-link"),
                    tasks.create_task(self._sensor_loop(stop, link), name="sensor"),
                    tasks.create_task(self._command_loop(), name="commands"),
                    tasks.create_task(self._status_loop(link), name="status"),
                ]
                await stop.wait()
                for child in children:
                    child.cancel()
        except BaseException:
            reason = "error"
            raise
        finally:
            try:
                async with asyncio.timeout(self.config.shutdown_timeout_s):
                    await self.source.aclose()
            except TimeoutError:
                log.warning("source did not close within %.1f s", self.config.shutdown_timeout_s)
            except Exception as exc:
                log.warning("closing the source failed: %s", exc)
            bye_sent = await link.close(reason)
            log.info("%s; BYE %s", self.status_line(link), "sent" if bye_sent else "not sent (no hub)")
            if self._context is None:
                context.term()


def install_stop_handlers(stop: asyncio.Event) -> None:
    """SIGTERM and SIGINT set `stop` (a second signal is ignored; the stop is already bounded)."""
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)


async def run_node(
    config: NodeConfig, source: SkeletonSource | None = None, *, handle_signals: bool = True
) -> None:
    """Open the configured source (unless given) and run the agent until SIGTERM/SIGINT or the source ends."""
    if source is None:
        from mocap_node.sources.registry import open_source

        try:
            source = open_source(config.source)
        except (ValueError, OSError, EOFError) as exc:  # a malformed spec or file, a missing one; SensorUnavailable
            raise ConfigError(f"source {config.source!r}: {exc}") from None  # (hardware missing) passes through
    stop = asyncio.Event()
    if handle_signals:
        install_stop_handlers(stop)
    agent = NodeAgent(config, source)
    try:
        await agent.run(stop)
    finally:
        if handle_signals:
            loop = asyncio.get_running_loop()
            for sig in (signal.SIGTERM, signal.SIGINT):
                with contextlib.suppress(Exception):
                    loop.remove_signal_handler(sig)
