"""One sensor of the simulated room as a live SkeletonSource, paced on the wall clock.

The room's true time is the host's wall clock (time.time_ns()), so several node processes on one host, each
simulating one sensor of the same rig, scenario, preset and seed, watch the same actor. Each frame is yielded at
its true delivery time (capture + latency); dropped frames are never yielded. Besides iterating, a consumer may
`await source.deliver(on_frame)` (base.PacedSource): the same frames at the same times, each handed over by one
event-loop timer callback, with no Future or task switch per frame, which is most of a paced frame's cost.

Spec (also the `sim:` source of the registry): `RIG[/SENSOR][?key=value&...]`
- RIG: a preset rig name (arc3, ring4, pair30, single, mixed3) or a rig TOML path; SENSOR: a 1-based number or a
  sensor id (default 1).
- keys: preset (typical | ideal | harsh | measured, default typical), seed (int, default 0), scenario (default static),
  motion (default | procedural | a BVH path), epoch_ns (the room's time zero, default 0: scenario times count from
  it, so every node of a room must share it; give the same value to start a scenario "now" on all of them),
  clock_ref_ns (when the sensor clock's offset is exactly its drawn value; default the start of the UTC day).
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass
from urllib.parse import parse_qsl

from mocap_node.sim import Scenario, SimulatedRoom, load_rig
from mocap_node.sources.base import SensorFrame, SensorInfo

_DAY_NS = 86_400 * 1_000_000_000
_KEYS = ("preset", "seed", "scenario", "motion", "epoch_ns", "clock_ref_ns")

#: One simulated frame: the frame, its true delivery time (room clock, ns) and whether the sensor dropped it.
_Simulated = tuple[SensorFrame, int, bool]
#: How deliver() waits: call_later(delay_s, callback, *args), returning something with cancel().
CallLater = Callable[..., asyncio.Handle]


def _int_option(options: dict[str, str], key: str, spec: str) -> int | None:
    if key not in options:
        return None
    try:
        value = int(options[key])
    except ValueError:
        raise ValueError(f"{key} must be an integer, got {options[key]!r}") from None  # (the caller names the spec)
    if not 0 <= value < 2**63:  # nanoseconds and seeds as the clocks and generators take them
        raise ValueError(f"{key} must be an integer in [0, 2**63), got {options[key]!r}")
    return value


def parse_spec(spec: str) -> tuple[str, str, dict[str, str]]:
    """(rig name or path, sensor number or id, options) from a spec; ValueError naming what is wrong."""
    target, _, query = spec.partition("?")
    if ".toml" in target:
        head, _, tail = target.partition(".toml")
        rig, sensor = head + ".toml", tail.lstrip("/") or "1"
    else:
        rig, _, sensor = target.partition("/")
        sensor = sensor or "1"
    if not rig:
        raise ValueError(f"simulated source {spec!r}: no rig, expected e.g. arc3/1?preset=typical")
    try:
        options = dict(parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query)))
    except ValueError:
        raise ValueError(f"simulated source {spec!r}: options must be key=value&key=value") from None
    unknown = sorted(set(options) - set(_KEYS))
    if unknown:
        raise ValueError(f"simulated source {spec!r}: unknown option(s) {unknown}; known: {list(_KEYS)}")
    return rig, sensor, options


@dataclass
class _Batches:
    """Where a live session is: the batch of frames k0 .. k0 + len(batch) - 1, the one after it being simulated
    in a worker thread (`ahead`), and the next frame to deliver, k0 + i (i may run past the batch after a lag)."""

    k0: int
    batch: list[_Simulated]
    ahead: asyncio.Task[list[_Simulated]]
    i: int = 0


class SimulatedSource:
    """A SkeletonSource (and a base.PacedSource) for one sensor of a SimulatedRoom.

    now_ns: the room's true time (default the wall clock); sleep: how the iterator waits, call_later: how
    deliver() waits (default the running loop's call_later; both injected in tests). If the source falls more
    than max_lag_s behind (a suspended host), it skips ahead to the newest frames. batch_s: how much of the room
    is simulated at a time, off the event loop and one batch ahead (frames are the same whatever it is; it only
    trades memory and start-up time for CPU per frame).
    """

    def __init__(
        self,
        room: SimulatedRoom,
        sensor_id: str,
        now_ns: Callable[[], int] = time.time_ns,
        sleep: Callable[[float], Awaitable[object]] = asyncio.sleep,
        max_lag_s: float = 1.0,
        batch_s: float = 2.0,
        call_later: CallLater | None = None,
    ) -> None:
        self.room = room
        self.sensor_id = room.sensor_ids[room.rig.index(sensor_id)]
        self._info = room.sensor_info(self.sensor_id)
        self._now_ns = now_ns
        self._sleep = sleep
        self._call_later = call_later
        self._max_lag_ns = round(max_lag_s * 1e9)
        self._batch_frames = max(1, round(self._info.rate_hz * batch_s))
        self._batch_lock = threading.Lock()
        self._closed = False

    @classmethod
    def from_spec(
        cls,
        spec: str,
        now_ns: Callable[[], int] = time.time_ns,
        sleep: Callable[[float], Awaitable[object]] = asyncio.sleep,
        call_later: CallLater | None = None,
    ) -> SimulatedSource:
        """A source from a spec such as "arc3/1?preset=typical&seed=7&scenario=turntable" (see the module doc)."""
        rig_name, sensor, options = parse_spec(spec)
        try:
            rig = load_rig(rig_name)
            scenario = Scenario.named(
                options.get("scenario", "static"), motion=options.get("motion", "default")
            )
            seed = _int_option(options, "seed", spec) or 0
            epoch = _int_option(options, "epoch_ns", spec) or 0
            reference = _int_option(options, "clock_ref_ns", spec)
            if reference is None:
                reference = now_ns() // _DAY_NS * _DAY_NS
            room = SimulatedRoom(
                rig,
                scenario,
                preset=options.get("preset", "typical"),
                seed=seed,
                epoch_true_ns=epoch,
                clock_reference_ns=reference,
            )
            return cls(room, sensor, now_ns=now_ns, sleep=sleep, call_later=call_later)
        except ValueError as exc:
            raise ValueError(f"simulated source {spec!r}: {exc}") from None

    @property
    def info(self) -> SensorInfo:
        return self._info

    def now_ns(self) -> int:
        """The simulated sensor host's clock now: the clock t_capture_ns is on (offset and drift from the room's
        true time, no jitter). A node answers the hub's CLOCK_PING with it, as a real host uses one clock."""
        return int(self.room.sensor_clock(self.sensor_id).node_from_true(self._now_ns()))

    def __aiter__(self) -> AsyncIterator[SensorFrame]:
        return self._frames()

    async def _frames(self) -> AsyncIterator[SensorFrame]:
        batches = await self._start()
        try:
            while not self._closed:
                now = self._now_ns()
                due = self._next_frame(batches, now)
                if due is None:
                    await self._move_on(batches)
                    continue
                frame, t_deliver_ns = due
                if t_deliver_ns > now:
                    await self._sleep((t_deliver_ns - now) / 1e9)
                    if self._closed:
                        return
                yield frame
        finally:
            await self._stop(batches)

    async def deliver(self, on_frame: Callable[[SensorFrame], None]) -> None:
        """Call on_frame(frame) for every frame at its delivery time, from event-loop timer callbacks, until
        aclose() (or cancellation). The frames and times are the iterator's. on_frame must not block; an
        exception from it ends the delivery and is raised here."""
        call_later = self._call_later or asyncio.get_running_loop().call_later
        batches = await self._start()
        timer: asyncio.Handle | None = None

        def run(frame: SensorFrame | None, batch_done: asyncio.Future[None]) -> None:
            """Hand over `frame` (its time has come), then every frame already due; then set a timer for the
            next one, or end the batch."""
            nonlocal timer
            timer = None
            try:
                if frame is not None and not self._closed:
                    on_frame(frame)
                while not self._closed:
                    now = self._now_ns()
                    due = self._next_frame(batches, now)
                    if due is None:
                        break
                    frame, t_deliver_ns = due
                    if t_deliver_ns > now:
                        timer = call_later((t_deliver_ns - now) / 1e9, run, frame, batch_done)
                        return
                    on_frame(frame)
                if not batch_done.done():  # cancelled: deliver() was stopped while this callback was ready
                    batch_done.set_result(None)
            except Exception as exc:
                if not batch_done.done():
                    batch_done.set_exception(exc)

        try:
            while not self._closed:
                batch_done: asyncio.Future[None] = asyncio.get_running_loop().create_future()
                run(None, batch_done)
                await batch_done
                if not self._closed:
                    await self._move_on(batches)
        finally:
            if timer is not None:
                timer.cancel()
            await self._stop(batches)

    # --- the live session, a batch at a time -----------------------------------------------------------------
    # The room is simulated a batch ahead (two seconds of frames, vectorised over frames, in a worker thread),
    # so the event loop only paces: one frame at a time costs ~30 times as much CPU per frame, and a batch of two
    # seconds costs a quarter less per frame than one of a second (arc3: 63 against 88 us a frame).
    def _simulate_batch(self, k0: int) -> list[_Simulated]:
        """Frames k0 .. k0 + batch - 1 of the live session (run in a worker thread; the lock keeps batches of
        one source from running at once, as they advance the session's body ids)."""
        with self._batch_lock:
            return self.room.frames_for_indices(self.sensor_id, k0, self._batch_frames)

    def _simulate_ahead(self, k0: int) -> asyncio.Task[list[_Simulated]]:
        return asyncio.create_task(asyncio.to_thread(self._simulate_batch, k0))

    async def _start(self) -> _Batches:
        k0 = self.room.frame_index_at(self.sensor_id, self._now_ns()) + 1
        batch = await asyncio.to_thread(self._simulate_batch, k0)
        return _Batches(k0, batch, self._simulate_ahead(k0 + self._batch_frames))

    def _next_frame(self, batches: _Batches, now_ns: int) -> tuple[SensorFrame, int] | None:
        """The next frame to deliver and its delivery time (ns, room clock), skipping dropped ones; None when the
        current batch has no more (then `_move_on`)."""
        size = self._batch_frames
        while batches.i < size:
            frame, t_deliver_ns, dropped = batches.batch[batches.i]
            if now_ns - t_deliver_ns > self._max_lag_ns:
                # fell behind (a suspended host): resume at the newest frame
                batches.i = self.room.frame_index_at(self.sensor_id, now_ns) + 1 - batches.k0
                continue
            batches.i += 1
            if not dropped:
                return frame, t_deliver_ns
        return None

    async def _move_on(self, batches: _Batches) -> None:
        """On to the batch ahead and start the one after it; or, when a lag jumped beyond the batch ahead too,
        start afresh at the frame it jumped to."""
        size = self._batch_frames
        if batches.i < 2 * size:
            batches.k0, batches.batch, batches.i = batches.k0 + size, await batches.ahead, batches.i - size
        else:
            await asyncio.wait([batches.ahead])  # batches advance the session's body ids in order
            batches.k0, batches.i = batches.k0 + batches.i, 0
            batches.batch = await asyncio.to_thread(self._simulate_batch, batches.k0)
        batches.ahead = self._simulate_ahead(batches.k0 + size)

    async def _stop(self, batches: _Batches) -> None:
        batches.ahead.cancel()
        await asyncio.wait([batches.ahead])
        if not batches.ahead.cancelled():
            batches.ahead.exception()  # retrieved: a failed batch nobody will read is not worth a warning

    async def aclose(self) -> None:
        """Stop: the iterator (or deliver) ends at its next frame."""
        self._closed = True
