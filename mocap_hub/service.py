"""The running hub: ingest and the tick loop as tasks, and the fan-out of every fused tick.

Each tick (at the output rate) the fusion engine merges what has arrived; the result goes to the WebSocket
broadcaster, the recording (if one runs) and every output sink. Sinks are the plug-in point for outputs (VMC
over OSC, ...): anything with `name`, `start()`, `publish(tick, seq)` and `stop()`.

Control calls (configuration, calibration, references) go through HubService so that a recording sees them as
events and an offline replay applies them at the same point.
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import gc
import json
import logging
import math
import time
from collections.abc import Callable, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt
import zmq
import zmq.asyncio

from mocap_hub import __version__
from mocap_hub.config import HubConfig
from mocap_hub.ingest import Ingest
from mocap_hub.recording import Recorder, RecordingManager
from mocap_hub.security import HubKeys, IngestSecurity, warn_posture
from mocap_hub.ws import SkeletonBroadcaster, tick_json

log = logging.getLogger(__name__)

#: how long before each tick the frames that came since the last one are rebuilt (at most a quarter period)
BUILD_AHEAD_NS = 4_000_000
#: the engine settings that may change while the hub runs (PUT /api/config)
LIVE_SETTINGS = ("output_rate_hz", "merge_mode", "calibration_method", "smoothing", "flip_repair")


@runtime_checkable
class OutputSink(Protocol):
    """An output fed with every fused tick. publish() runs on the event loop: it must not block."""

    name: str

    async def start(self) -> None: ...

    def publish(self, tick: Any, seq: int) -> None: ...

    async def stop(self) -> None: ...


def create_engine(config: HubConfig, now_ns: Callable[[], int] = time.monotonic_ns) -> Any:
    """The fusion engine for `config` (mocap_hub.engine)."""
    return engine_from_options(config.engine_options(), now_ns)


def engine_from_options(options: dict[str, Any], now_ns: Callable[[], int] = time.monotonic_ns) -> Any:
    """A mocap_hub.engine.FusionEngine with these EngineConfig settings (ones it does not know are ignored)."""
    from mocap_hub.engine import EngineConfig, FusionEngine

    known = {f.name for f in dataclasses.fields(EngineConfig)}
    dropped = sorted(set(options) - known)
    if dropped:
        log.warning("the engine does not take settings %s; ignored", dropped)
    return FusionEngine(EngineConfig(**{k: v for k, v in options.items() if k in known}), now_ns=now_ns)


def _wake(future: asyncio.Future[None]) -> None:
    if not future.done():
        future.set_result(None)


def jsonable(value: Any) -> Any:
    """Engine statistics and calibration as plain JSON values (NaN and infinities as None)."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, np.generic):
        return jsonable(value.item())
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, str | int | bool) or value is None:
        return value
    name = getattr(value, "name", None)
    return name.lower() if isinstance(name, str) else str(value)


def calibration_dict(calibration: Any) -> dict[str, Any]:
    """A SensorCalibration as JSON."""
    return {
        "sensor_id": calibration.sensor_id,
        "state": jsonable(calibration.state),
        "world_from_sensor": jsonable(np.asarray(calibration.world_from_sensor, dtype=np.float64)),
        "residual_mm": jsonable(calibration.residual_mm),
        "joints_used": jsonable(calibration.joints_used),
        "frames_used": jsonable(calibration.frames_used),
        "method": jsonable(calibration.method),
    }


class HubService:
    """Owns the engine, the ZeroMQ ingest, the tick loop, the broadcaster, recordings and output sinks."""

    def __init__(
        self,
        config: HubConfig,
        engine: Any | None = None,
        *,
        now_ns: Callable[[], int] = time.monotonic_ns,
        sinks: Sequence[OutputSink] = (),
    ) -> None:
        self.config = config
        self.engine = engine if engine is not None else create_engine(config, now_ns)
        self.output_rate_hz = config.output_rate_hz
        self.broadcaster = SkeletonBroadcaster()
        self.broadcaster.output_rate_hz = self.output_rate_hz
        self.broadcaster.direct_fanout = bool(getattr(config, "ws_direct_fanout", True))
        self.recordings = RecordingManager(
            config.recordings_dir, snapshot=self._snapshot,
            metadata={"config": json.dumps(jsonable(config.redacted()))},
        )
        batch_ms = getattr(config, "ingest_batch_ms", None)
        self.ingest = Ingest(self.engine, lost_after_s=config.lost_after_s, now_ns=now_ns, max_sensors=config.max_sensors,
                             on_packet=self._on_packet, on_event=self._on_event,
                             min_drain_gap_s=None if batch_ms is None else batch_ms / 1e3)
        #: CURVE on the node link when keys are configured (ConfigError now if they are unusable)
        self.security = (IngestSecurity(HubKeys.load(config.keys_dir), on_refused=self._on_refused, now_ns=now_ns)
                         if config.keys_dir else None)
        if self.security is not None:
            self.ingest.may_claim = self.security.may_claim
        #: the last recording that stopped on an error: {"id", "error"}
        self.recording_error: dict[str, str] | None = None
        self.sinks: list[OutputSink] = list(sinks)
        if getattr(config, "vmc_enabled", False):
            from mocap_hub.outputs.vmc import VmcSink

            self.sinks.append(VmcSink(config.vmc_host, config.vmc_port, now_ns=now_ns))
        self.seq = 0
        self.tick_overruns = 0
        self.tick_errors = 0
        self.sink_errors: collections.Counter[str] = collections.Counter()
        #: the last 300 ticks' cost: all of tick_once, the engine's part, and serialising + fan-out + sinks
        self.tick_cost_ns: collections.deque[int] = collections.deque(maxlen=300)
        self.engine_cost_ns: collections.deque[int] = collections.deque(maxlen=300)
        self.fanout_cost_ns: collections.deque[int] = collections.deque(maxlen=300)
        #: CPU time (this thread's) spent in the engine's tick and in serialising + fan-out, since start
        self.engine_cpu_ns = 0
        self.fanout_cpu_ns = 0
        self.started_ns: int | None = None
        self.latest_tick: Any | None = None
        self._now_ns = now_ns
        self._ctx: zmq.asyncio.Context | None = None
        self._runner: asyncio.Task[None] | None = None
        self._frozen = False  # this hub froze the start-up heap out of the cyclic collector (see start)
        self._sink_error_logged: set[str] = set()
        self._closing: set[asyncio.Future[None]] = set()
        self._tick_errors_logged: set[str] = set()
        #: called with the exception if the hub's tasks fail (the serve command then exits, for systemd to restart)
        self.on_failure: list[Callable[[BaseException], None]] = []
        self._tick_sleep: asyncio.Future[None] | None = None  # the tick loop's wait, woken early by a rate change
        self._regrid = False

    # --- lifecycle ------------------------------------------------------------------------------------------------
    def add_sink(self, sink: OutputSink) -> None:
        """Add an output before start()."""
        self.sinks.append(sink)

    async def start(self) -> None:
        """Bind the ZeroMQ socket, start the sinks, ingest and the tick loop."""
        self._ctx = zmq.asyncio.Context()
        warn_posture(keys_dir=self.config.keys_dir, zmq_endpoint=self.config.zmq_endpoint, token=self.config.token,
                     http_host=self.config.http_host)
        if self.security is not None:
            self.security.start(self._ctx)
        self.ingest.bind(self._ctx, self.config.zmq_endpoint,
                         secure=None if self.security is None else self.security.secure)
        for sink in self.sinks:
            await sink.start()
        self.started_ns = self._now_ns()
        if self.config.record_on_start:
            self.recordings.start()
        # What exists now (modules, the app, the engine's tables) lives as long as the hub: out of the cyclic
        # collector's sight, a full collection scans only what the run allocates and stays short (one of the
        # whole heap took ~30 ms, a missed tick). stop() hands it back.
        gc.collect()  # once, so no start-up garbage is frozen in with the rest
        gc.freeze()
        self._frozen = True
        self._runner = asyncio.create_task(self._run(), name="hub")

    async def _run(self) -> None:
        try:
            async with asyncio.TaskGroup() as tasks:
                tasks.create_task(self.ingest.run(), name="ingest")
                if self.security is not None:
                    tasks.create_task(self.security.run(), name="handshakes")
                tasks.create_task(self._tick_loop(), name="tick")
        except* Exception as group:
            for exc in group.exceptions:
                log.critical("hub task failed: %r", exc, exc_info=exc)
            for hook in self.on_failure:
                hook(group.exceptions[0])
            raise

    async def stop(self) -> None:
        """Stop the tasks, finish the recording, stop the sinks, close the socket and the context."""
        if self._runner is not None:
            self._runner.cancel()
            await asyncio.gather(self._runner, return_exceptions=True)
            self._runner = None
        self.broadcaster.close()
        if self.recordings.active is not None:
            await self.stop_recording()
        await asyncio.gather(*self._closing, return_exceptions=True)
        for sink in self.sinks:
            try:
                await sink.stop()
            except Exception:
                log.exception("output %s failed to stop", sink.name)
        if self.security is not None:
            self.security.stop()
        self.ingest.close()
        if self._ctx is not None:
            self._ctx.term()
            self._ctx = None
        if self._frozen:
            gc.unfreeze()
            self._frozen = False

    @property
    def running(self) -> bool:
        return self._runner is not None and not self._runner.done()

    @property
    def failed(self) -> bool:
        """The hub's tasks ended on an error (ingest and ticks have stopped; /api/health says so)."""
        runner = self._runner
        return runner is not None and runner.done() and not runner.cancelled() and runner.exception() is not None

    # --- the tick loop ---------------------------------------------------------------------------------------------
    async def _tick_loop(self) -> None:
        loop = asyncio.get_running_loop()
        grid_ns = self._now_ns()  # the grid point of the last tick
        while True:
            self._regrid = False
            period_ns = round(1e9 / self.output_rate_hz)
            next_ns = grid_ns + period_ns
            late_ns = self._now_ns() - next_ns
            if late_ns < 0:
                # asyncio.sleep's own mechanism (a future and a timer), kept so that a rate change can end it
                self._tick_sleep = wake = loop.create_future()
                timer = loop.call_later(-late_ns / 1e9, _wake, wake)
                # The frames that came since the last tick, rebuilt in one go shortly before this one (the engine
                # holds them until then: FusionEngine.hold_builds); those that come after are the tick's.
                ahead_ns = -late_ns - min(BUILD_AHEAD_NS, period_ns // 4)
                builder = loop.call_later(ahead_ns / 1e9, self._build_ahead) if ahead_ns > 0 else None
                try:
                    await wake
                finally:
                    timer.cancel()
                    if builder is not None:
                        builder.cancel()
                    self._tick_sleep = None
                if self._regrid:  # the rate changed: one new period after the last tick (now, if that has passed)
                    continue
            else:
                if late_ns > period_ns:  # a stall: skip the missed ticks instead of bursting them out
                    self.tick_overruns += late_ns // period_ns
                    next_ns += (late_ns // period_ns) * period_ns
                await asyncio.sleep(0)  # let the clients' senders take the last tick before the next replaces it
            grid_ns = next_ns
            # The tick's time is when it runs (the loop wakes up to ~1 ms after the grid point), after every frame
            # that arrived before it is in: ingest drains in batches, and one may be waiting.
            try:
                self.ingest.drain_now()
                self.tick_once(self._now_ns())
                self.engine.hold_builds()
            except Exception as exc:  # one bad tick must not stop ingest or the stream; counted, logged sparsely
                self.tick_errors += 1
                kind = f"{type(exc).__name__}: {exc}"[:200]
                if kind not in self._tick_errors_logged or self.tick_errors % 1000 == 0:
                    if len(self._tick_errors_logged) < 100:
                        self._tick_errors_logged.add(kind)
                    log.exception("tick failed (%d so far)", self.tick_errors)

    def _build_ahead(self) -> None:
        """Shortly before a tick: the frames waiting for a batch handled, and every sensor's newest frame rebuilt
        (counted as the ingest's CPU, as its prepare is)."""
        try:
            self.ingest.handle_waiting()
            cpu0_ns = time.thread_time_ns()
            self.engine.build_ahead()
            self.ingest.cpu_ns += time.thread_time_ns() - cpu0_ns
        except Exception:  # the tick rebuilds what is left; counted with the ticks' failures, logged sparsely
            self.tick_errors += 1
            if self.tick_errors % 1000 == 1:
                log.exception("rebuilding the frames ahead of a tick failed (%d tick errors so far)", self.tick_errors)

    def tick_once(self, t_tick_ns: int) -> Any:
        """Fuse at t_tick_ns and fan the result out."""
        # No cyclic collection between the tick's time and the last client's write: one falling there (a tick
        # allocates enough to trigger some 1 in 15 at 32 sensors, 0.1-0.4 ms each) was latency; the collector
        # runs on the first allocation after, with the frames on their way. Only if it was on (a test may own it).
        collecting = gc.isenabled()
        if collecting:
            gc.disable()
        try:
            return self._tick_once(t_tick_ns)
        finally:
            if collecting:
                gc.enable()

    def _tick_once(self, t_tick_ns: int) -> Any:
        t0_ns, cpu0_ns = self._now_ns(), time.thread_time_ns()
        tick = self.engine.tick(t_tick_ns)
        t_engine_ns, cpu_engine_ns = self._now_ns(), time.thread_time_ns()
        self.engine_cost_ns.append(t_engine_ns - t0_ns)
        self.engine_cpu_ns += cpu_engine_ns - cpu0_ns
        self.seq += 1
        self.latest_tick = tick
        self.broadcaster.publish(tick, self.seq)
        recorder = self.recordings.active
        if recorder is not None and recorder.error is not None:
            self._recording_failed(recorder)
            recorder = None
        if recorder is not None:
            # the JSON with every sensor's skeletons, as a viewer client gets it: built once if one is connected
            message = self.broadcaster.encoded.get(("json", True)) or tick_json(tick, self.seq, with_skeletons=True)
            recorder.write_fused(self._now_ns(), t_tick_ns, self.seq, message)
        for sink in self.sinks:
            try:
                sink.publish(tick, self.seq)
            except Exception:
                self.sink_errors[sink.name] += 1
                if sink.name not in self._sink_error_logged:  # once per sink: a broken output must not flood
                    self._sink_error_logged.add(sink.name)
                    log.exception("output %s failed (counted from now on)", sink.name)
        t_end_ns, cpu_end_ns = self._now_ns(), time.thread_time_ns()
        self.tick_cost_ns.append(t_end_ns - t0_ns)
        self.fanout_cost_ns.append(t_end_ns - t_engine_ns)
        self.fanout_cpu_ns += cpu_end_ns - cpu_engine_ns
        # The tick's learning (calibration update, pose checks) once its output is on the way: it changes
        # nothing in this tick's output, so it is not latency (FusionEngine.tick).
        self.engine.finish_tick()
        self.engine_cpu_ns += time.thread_time_ns() - cpu_end_ns
        return tick

    # --- recording hooks -------------------------------------------------------------------------------------------
    def _on_packet(self, t_hub_recv_ns: int, identity: bytes, kind: bytes, body: bytes) -> None:
        recorder = self.recordings.active
        if recorder is not None:
            recorder.write_packet(t_hub_recv_ns, identity, kind, body)

    def _on_event(self, t_ns: int, event: str, details: dict[str, Any]) -> None:
        recorder = self.recordings.active
        if recorder is not None:
            recorder.write_event(t_ns, event, details)

    def _snapshot(self, recorder: Recorder) -> None:
        """The state at the start of a recording, so a replay can begin mid-session."""
        now_ns = self._now_ns()
        for sensor in self.ingest.sensors.values():
            kind, body = sensor.hello_wire
            recorder.write_packet(now_ns, sensor.sensor_id.encode(), kind, body)
        recorder.write_event(now_ns, "snapshot", {
            "settings": self.settings(),
            "sensors": {s.sensor_id: s.state for s in self.ingest.sensors.values()},
            "calibration": [calibration_dict(c) for c in self.engine.calibration()],
            # what a replay starts from: the calibration file's form, world anchor and all (mocap_hub.recording)
            "calibration_document": self.engine.calibration_document(),
        })

    def _recording_failed(self, recorder: Recorder) -> None:
        """The writer thread stopped on an error: detach the recording; fusion and streaming go on."""
        _, name = self.recordings.stop()
        error = recorder.error
        self.recording_error = {"id": name, "error": f"{type(error).__name__}: {error}"}
        log.error("recording %s stopped: %s; fusion and streaming go on", name, self.recording_error["error"])
        self._closing.add(asyncio.ensure_future(asyncio.to_thread(recorder.close)))
        self._closing = {task for task in self._closing if not task.done()}

    def _on_refused(self, reason: str) -> None:
        self.ingest.rejects[reason] += 1

    async def start_recording(self, name: str | None = None) -> dict[str, Any]:
        return self.recordings.start(name).as_dict()

    async def stop_recording(self) -> dict[str, Any]:
        recorder, name = self.recordings.stop()
        await asyncio.to_thread(recorder.close)
        info = self.recordings.info(name).as_dict()
        info["messages"] = recorder.messages
        log.info("recording %s finished: %d messages, %d bytes", name, recorder.messages, info["size_bytes"])
        return info

    # --- control -----------------------------------------------------------------------------------------------------
    def settings(self) -> dict[str, Any]:
        config = self.engine.config
        return {
            "output_rate_hz": self.output_rate_hz,
            "merge_mode": config.merge_mode,
            "calibration_method": config.calibration_method,
            "smoothing": bool(config.smoothing),
            "flip_repair": bool(config.flip_repair),
            "deadline_s": float(config.deadline_s),
            "potential_references": list(config.potential_references),
            "ray_bias_mm": float(config.ray_bias_mm),
        }

    def configure(self, **changes: Any) -> dict[str, Any]:
        """Change live settings (LIVE_SETTINGS); ValueError for an unknown name or a value the engine refuses."""
        unknown = sorted(set(changes) - set(LIVE_SETTINGS))
        if unknown:
            raise ValueError(f"settings {unknown} cannot be changed; allowed: {list(LIVE_SETTINGS)}")
        if changes:
            engine_changes = dict(changes)
            if "output_rate_hz" in changes and self.config.deadline_s is None:  # the default deadline: one period
                engine_changes["deadline_s"] = 1.0 / float(changes["output_rate_hz"])
            self.engine.configure(**engine_changes)
            if "output_rate_hz" in changes and float(changes["output_rate_hz"]) != self.output_rate_hz:
                self.output_rate_hz = float(changes["output_rate_hz"])
                self.broadcaster.output_rate_hz = self.output_rate_hz
                self._regrid = True
                if self._tick_sleep is not None:
                    _wake(self._tick_sleep)
            self._on_event(self._now_ns(), "configure", {"changes": engine_changes})  # as the engine got them
        return self.settings()

    def set_potential_references(self, sensor_ids: Sequence[str]) -> None:
        self.engine.set_potential_references(tuple(sensor_ids))
        self._on_event(self._now_ns(), "set_potential_references", {"sensor_ids": list(sensor_ids)})

    def reset_calibration(self, sensor_id: str | None = None) -> None:
        self.engine.reset_calibration(sensor_id)
        self._on_event(self._now_ns(), "reset_calibration", {"sensor_id": sensor_id})

    def set_calibration(self, sensor_id: str, world_from_sensor: npt.NDArray[np.float64]) -> None:
        self.engine.set_calibration(sensor_id, world_from_sensor)
        self._on_event(self._now_ns(), "set_calibration",
                       {"sensor_id": sensor_id, "world_from_sensor": np.asarray(world_from_sensor).tolist()})

    def calibration(self) -> list[dict[str, Any]]:
        return [calibration_dict(c) for c in self.engine.calibration()]

    # --- reporting -----------------------------------------------------------------------------------------------------
    def sensors(self) -> list[dict[str, Any]]:
        calibration = {c["sensor_id"]: c for c in self.calibration()}
        sensors = self.ingest.summary()
        for sensor in sensors:
            sensor["calibration"] = calibration.get(sensor["id"])
        return sensors

    def status(self) -> dict[str, Any]:
        now_ns = self._now_ns()
        costs = np.array(self.tick_cost_ns, dtype=np.float64) / 1e6
        engine_costs = np.array(self.engine_cost_ns, dtype=np.float64) / 1e6
        fanout = np.array(self.fanout_cost_ns, dtype=np.float64) / 1e6
        try:
            engine_stats = jsonable(self.engine.stats())
        except Exception as exc:  # reporting must not take the API down
            engine_stats = {"error": repr(exc)}
        return {
            "version": __version__,
            "running": self.running,
            "uptime_s": 0.0 if self.started_ns is None else (now_ns - self.started_ns) / 1e9,
            "zmq_endpoint": self.ingest.endpoint,
            "output_rate_hz": self.output_rate_hz,
            "ticks": self.seq,
            "tick_overruns": self.tick_overruns,
            "tick_errors": self.tick_errors,
            "tick_cost_ms_p50": float(np.median(costs)) if costs.size else None,
            "tick_cost_ms_max": float(costs.max()) if costs.size else None,
            "tick_cost_ms_p99": float(np.percentile(costs, 99)) if costs.size else None,
            "engine_cost_ms_p99": float(np.percentile(engine_costs, 99)) if engine_costs.size else None,
            "fanout_cost_ms_p50": float(np.median(fanout)) if fanout.size else None,
            "cpu_s": {"engine_tick": self.engine_cpu_ns / 1e9, "fanout": self.fanout_cpu_ns / 1e9,
                      "ingest": self.ingest.cpu_ns / 1e9},
            "persons": 0 if self.latest_tick is None else len(self.latest_tick.persons),
            "sensors": self.ingest.counts(),
            "messages": self.ingest.messages,
            "rejects": dict(self.ingest.rejects),
            "rejects_total": self.rejects_total(),
            "security": self.security_status(),
            "websocket": self.broadcaster.stats(),
            "recording": self.recordings.active_id,
            "recording_error": self.recording_error,
            "sink_errors": dict(self.sink_errors),
            "engine": engine_stats,
        }

    def rejects_total(self) -> dict[str, int]:
        """Every rejected message by reason: unknown or invalid peers' and every sensor's."""
        total = collections.Counter(self.ingest.rejects)
        for sensor in self.ingest.sensors.values():
            total.update(sensor.rejects)
        return dict(total)

    def security_status(self) -> dict[str, Any]:
        if self.security is None:
            return {"curve": False, "authorised_keys": 0, "admitted": 0, "refused": {}}
        return self.security.stats()
