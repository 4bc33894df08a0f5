"""The live simulated source: one sensor of the room, paced on an (injected) wall clock."""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mocap_node.sim import Scenario, SimulatedRoom, load_rig
from mocap_node.sources.base import PacedSource, SensorFrame, SkeletonSource
from mocap_node.sources.simulated import SimulatedSource, parse_spec

S = 1_000_000_000
DAY = 86_400 * S
START = 1_765_000_000 * S + 123_456_789  # some wall-clock time in December 2025


class FakeClock:
    def __init__(self, now_ns: int) -> None:
        self.now_ns = now_ns
        self.slept_s: list[float] = []
        self.timers: list[asyncio.Handle] = []

    def now(self) -> int:
        return self.now_ns

    async def sleep(self, seconds: float) -> None:
        self.slept_s.append(seconds)
        self.now_ns += round(seconds * 1e9)

    def call_later(self, seconds: float, callback: Callable[..., object], *args: Any) -> asyncio.Handle:
        """deliver()'s timer: the time passes at once, the callback runs on the loop's next pass."""
        self.slept_s.append(seconds)
        self.now_ns += round(seconds * 1e9)
        self.timers.append(asyncio.get_running_loop().call_soon(callback, *args))
        return self.timers[-1]


def fake_source(spec: str, clock: FakeClock) -> SimulatedSource:
    return SimulatedSource.from_spec(spec, now_ns=clock.now, sleep=clock.sleep, call_later=clock.call_later)


async def _delivered(
    source: SimulatedSource, n: int, clock: FakeClock, on_frame: Callable[[int], None] = lambda i: None
) -> list[tuple[SensorFrame, int]]:
    """The first n frames deliver() hands over, with the (fake) time of each; on_frame(i) runs after the i-th."""
    out: list[tuple[SensorFrame, int]] = []

    def take(frame: SensorFrame) -> None:
        out.append((frame, clock.now()))
        on_frame(len(out))
        if len(out) == n:
            asyncio.get_running_loop().create_task(source.aclose())

    async with asyncio.timeout(30):
        await source.deliver(take)
    return out


async def _take(source: SimulatedSource, n: int, clock: FakeClock) -> list[tuple[SensorFrame, int]]:
    out = []
    async for frame in source:
        out.append((frame, clock.now()))
        if len(out) == n:
            break
    return out


async def test_frames_come_at_their_delivery_time_and_match_the_offline_room() -> None:
    clock = FakeClock(START)
    spec = "arc3/2?preset=typical&seed=7&scenario=turntable&motion=procedural"
    source = SimulatedSource.from_spec(spec, now_ns=clock.now, sleep=clock.sleep)
    assert isinstance(source, SkeletonSource)
    assert (source.info.sensor_id, source.info.model, source.info.topology) == (
        "k2",
        "kinect_v1",
        "kinect_v1",
    )
    assert source.info.tilt_deg == (-5.0, 0.0)
    live = await _take(source, 90, clock)
    await source.aclose()

    room = SimulatedRoom(
        load_rig("arc3"), Scenario.named("turntable", motion="procedural"), preset="typical", seed=7,
        clock_reference_ns=START // DAY * DAY,
    )  # fmt: skip
    offline = [(f, t) for f, t in room.run(4.0, t0_true_ns=START + 1) if f.sensor_id == "k2"][:90]
    assert len(offline) == 90
    for (got, yielded_at), (want, t_deliver) in zip(live, offline, strict=True):
        assert yielded_at == t_deliver  # paced: yielded when delivered, capture + latency
        assert got.t_capture_ns == want.t_capture_ns
        assert (
            got.truth is not None and want.truth is not None and got.truth.t_true_ns == want.truth.t_true_ns
        )
        assert [b.body_id for b in got.bodies] == [b.body_id for b in want.bodies]
        for a, b in zip(got.bodies, want.bodies, strict=True):
            np.testing.assert_array_equal(a.joints_m, b.joints_m)
            np.testing.assert_array_equal(a.status, b.status)
    # the source's own clock is the one its timestamps are on (the node answers clock pings with it)
    clock_now = room.sensor_clock("k2")
    assert source.now_ns() == int(clock_now.node_from_true(clock.now()))
    assert abs(source.now_ns() - clock.now()) > 1_000_000  # a typical clock is off the wall clock
    latency_ms = np.array([(t - f.truth.t_true_ns) / 1e6 for f, t in live if f.truth])
    assert 40 < latency_ms.mean() < 80
    # the wall clock is the room's true time; the sensor's clock is its own, within +-0.5 s of it today
    offset_s = np.array([(f.t_capture_ns - f.truth.t_true_ns) / S for f, _ in live if f.truth])
    assert np.all(np.abs(offset_s) < 0.5 + 50e-6 * 86_400 + 0.01)


async def test_a_source_that_falls_behind_skips_to_the_newest_frames() -> None:
    clock = FakeClock(START)
    source = SimulatedSource.from_spec(
        "single?preset=ideal&motion=procedural", now_ns=clock.now, sleep=clock.sleep
    )
    frames = []
    async for frame in source:
        frames.append(frame)
        if len(frames) == 5:
            clock.now_ns += 10 * S  # the host was suspended
        if len(frames) == 8:
            break
    assert frames[5].truth is not None and frames[4].truth is not None
    assert frames[5].truth.t_true_ns - frames[4].truth.t_true_ns > 9 * S
    assert frames[5].truth.t_true_ns > clock.now_ns - S
    assert np.diff([f.t_capture_ns for f in frames[5:]]).max() < S // 20  # then 30 Hz again


async def test_a_short_suspension_resumes_inside_the_batch_ahead_and_keeps_body_ids() -> None:
    clock = FakeClock(START)
    source = SimulatedSource.from_spec(
        "single?preset=ideal&motion=procedural", now_ns=clock.now, sleep=clock.sleep
    )
    frames = []
    async for frame in source:
        frames.append(frame)
        if len(frames) == 40:
            clock.now_ns += 3 * S // 2  # more than max_lag_s, less than the batch ahead reaches
        if len(frames) == 45:
            break
    await source.aclose()
    before, after = frames[39].truth, frames[40].truth
    assert before is not None and after is not None
    assert 1.4 * S < after.t_true_ns - before.t_true_ns < 1.7 * S
    assert [b.body_id for b in frames[40].bodies] == [b.body_id for b in frames[39].bodies] == [0]
    assert np.diff([f.t_capture_ns for f in frames[40:]]).max() < S // 20


async def test_batches_are_simulated_off_the_event_loop_and_equal_frames_one_at_a_time() -> None:
    clock = FakeClock(START)
    source = SimulatedSource.from_spec(
        "arc3/3?preset=typical&seed=3&scenario=walk&motion=procedural", now_ns=clock.now, sleep=clock.sleep
    )
    threads: set[int] = set()
    batched = source.room.frames_for_indices

    def recording_threads(sensor_id: str, k0: int, n: int) -> list[tuple[SensorFrame, int, bool]]:
        threads.add(threading.get_ident())
        return batched(sensor_id, k0, n)

    source.room.frames_for_indices = recording_threads  # type: ignore[method-assign]
    live = [frame for frame, _ in await _take(source, 70, clock)]
    await source.aclose()
    assert threads and threading.get_ident() not in threads

    one_at_a_time = SimulatedSource.from_spec(
        "arc3/3?preset=typical&seed=3&scenario=walk&motion=procedural", now_ns=clock.now, sleep=clock.sleep
    ).room
    k = one_at_a_time.frame_index_at("k3", START) + 1
    singles = [one_at_a_time.frame_for_index("k3", k + i) for i in range(120)]
    want = [frame for frame, _, dropped in singles if not dropped][:70]
    for got, expected in zip(live, want, strict=True):
        assert got.t_capture_ns == expected.t_capture_ns
        assert [b.body_id for b in got.bodies] == [b.body_id for b in expected.bodies]
        for a, b in zip(got.bodies, expected.bodies, strict=True):
            np.testing.assert_array_equal(a.joints_m, b.joints_m)
            np.testing.assert_array_equal(a.status, b.status)


async def test_aclose_ends_the_iteration() -> None:
    clock = FakeClock(START)
    source = SimulatedSource.from_spec("pair30/k2?motion=procedural", now_ns=clock.now, sleep=clock.sleep)
    count = 0
    async for _ in source:
        count += 1
        if count == 3:
            await source.aclose()
    assert count == 3


def test_specs_name_rig_sensor_and_options(tmp_path: Path) -> None:
    assert parse_spec("arc3") == ("arc3", "1", {})
    assert parse_spec("ring4/k3?seed=2") == ("ring4", "k3", {"seed": "2"})
    rig = tmp_path / "room" / "mine.toml"
    rig.parent.mkdir()
    rig.write_text(
        '[[sensors]]\nid = "a"\nposition_m = [0, 1, 2.5]\nyaw_deg = 180\n[[sensors]]\nid = "b"\nposition_m = [1, 1, 2.5]\nyaw_deg = 180\n'
    )
    assert parse_spec(f"{rig}/2?preset=ideal") == (str(rig), "2", {"preset": "ideal"})
    source = SimulatedSource.from_spec(f"{rig}/2?preset=ideal&epoch_ns=5&clock_ref_ns=0")
    assert source.info.sensor_id == "b" and source.room.epoch_true_ns == 5
    assert SimulatedSource.from_spec(str(rig)).info.sensor_id == "a"
    for bad, message in (
        ("arc3/1?colour=red", "colour"),
        ("arc3/9", "no sensor"),
        ("arc3/1?seed=x", "seed"),
        ("arc3/1?preset=nice", "nice"),
        ("arc3/1?scenario=spin", "spin"),
        ("nowhere/1", "nowhere"),
    ):
        with pytest.raises(ValueError, match=message):
            SimulatedSource.from_spec(bad)


SPEC_WALK = "arc3/2?preset=typical&seed=7&scenario=walk&motion=procedural"


async def test_deliver_hands_over_the_iterators_frames_at_the_same_times() -> None:
    clock = FakeClock(START)
    iterated = await _take(fake_source(SPEC_WALK, clock), 75, clock)  # past the first batch
    clock = FakeClock(START)
    source = fake_source(SPEC_WALK, clock)
    assert isinstance(source, PacedSource)
    delivered = await _delivered(source, 75, clock)
    assert len(delivered) == 75 and clock.slept_s and min(clock.slept_s) > 0
    for (got, t_got), (want, t_want) in zip(delivered, iterated, strict=True):
        assert t_got == t_want  # paced: handed over when delivered, capture + latency
        assert got.t_capture_ns == want.t_capture_ns
        assert [b.body_id for b in got.bodies] == [b.body_id for b in want.bodies]
        for a, b in zip(got.bodies, want.bodies, strict=True):
            np.testing.assert_array_equal(a.joints_m, b.joints_m)
            np.testing.assert_array_equal(a.status, b.status)


async def test_deliver_skips_to_the_newest_frames_after_falling_behind() -> None:
    clock = FakeClock(START)

    def suspend(i: int) -> None:
        if i == 5:
            clock.now_ns += 10 * S  # beyond the batch ahead: started afresh
        if i == 40:
            clock.now_ns += 3 * S // 2  # inside the batch ahead

    source = fake_source("single?preset=ideal&motion=procedural", clock)
    frames = [f for f, _ in await _delivered(source, 46, clock, suspend)]
    truth = [f.truth.t_true_ns for f in frames if f.truth is not None]
    assert len(truth) == 46
    assert truth[5] - truth[4] > 9 * S and 1.4 * S < truth[40] - truth[39] < 1.7 * S
    steps = np.diff([f.t_capture_ns for f in frames])
    assert np.delete(steps, [4, 39]).max() < S // 20  # 30 Hz again after each jump
    assert [b.body_id for b in frames[40].bodies] == [b.body_id for b in frames[39].bodies] == [0]


async def test_deliver_with_the_real_loop_is_paced_on_the_wall_clock() -> None:
    source = SimulatedSource.from_spec("single?preset=ideal&motion=procedural")
    t_deliver_ns: dict[int, int] = {}  # by capture time, from the batches the source simulates
    batched = source.room.frames_for_indices

    def recording(sensor_id: str, k0: int, n: int) -> list[tuple[SensorFrame, int, bool]]:
        frames = batched(sensor_id, k0, n)
        t_deliver_ns.update((frame.t_capture_ns, t) for frame, t, _ in frames)
        return frames

    source.room.frames_for_indices = recording  # type: ignore[method-assign]
    early_ms: list[float] = []

    def take(frame: SensorFrame) -> None:
        early_ms.append((t_deliver_ns[frame.t_capture_ns] - time.time_ns()) / 1e6)
        if len(early_ms) == 6:
            asyncio.get_running_loop().create_task(source.aclose())

    async with asyncio.timeout(10):
        await source.deliver(take)
    assert len(early_ms) == 6
    assert max(early_ms) < 2.0  # never early, beyond the loop clock's resolution


async def test_an_error_in_on_frame_ends_deliver_and_cancelling_stops_the_timers() -> None:
    clock = FakeClock(START)
    source = fake_source("pair30/k2?motion=procedural", clock)

    def fail(frame: SensorFrame) -> None:
        raise RuntimeError("the consumer broke")

    with pytest.raises(RuntimeError, match="consumer broke"):
        async with asyncio.timeout(10):
            await source.deliver(fail)

    clock = FakeClock(START)
    source = fake_source("pair30/k2?motion=procedural", clock)
    got: list[SensorFrame] = []
    first = asyncio.Event()

    def take(frame: SensorFrame) -> None:
        got.append(frame)
        first.set()

    task = asyncio.create_task(source.deliver(take))
    async with asyncio.timeout(10):
        await first.wait()
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    assert clock.timers and clock.timers[-1].cancelled()  # the timer of the next frame went with the task
    seen = len(got)
    for _ in range(5):  # the fake timers fire on the loop's next pass: none is left to fire
        await asyncio.sleep(0)
    assert len(got) == seen


async def test_deliver_cancelled_while_its_last_callback_of_a_batch_is_ready_logs_no_error() -> None:
    """The agent cancels the sensor task from another callback of the same loop pass: the frame's callback, already
    ready, ends its batch on a cancelled future, which must not raise from the callback."""
    loop = asyncio.get_running_loop()
    errors: list[str] = []
    loop.set_exception_handler(lambda _loop, context: errors.append(context["message"]))
    try:
        clock = FakeClock(START)
        source = SimulatedSource.from_spec(
            "single?preset=ideal&motion=procedural", now_ns=clock.now, sleep=clock.sleep, call_later=clock.call_later
        )
        source._batch_frames = 1  # every frame ends its batch
        task: asyncio.Task[None] | None = None

        def cancel_from_the_frame(frame: SensorFrame) -> None:
            assert task is not None
            task.cancel()

        task = asyncio.create_task(source.deliver(cancel_from_the_frame))
        with pytest.raises(asyncio.CancelledError):
            async with asyncio.timeout(10):
                await task
        await asyncio.sleep(0)  # any callback still ready runs
        assert errors == []
    finally:
        loop.set_exception_handler(None)
