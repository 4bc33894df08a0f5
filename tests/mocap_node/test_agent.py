"""The agent in-process: a scripted source, the real pipeline and link, a real ROUTER as the hub.

Covers the sensor loop, hub commands (pause, resume, set_rate, set_tilt), hub settings, dropping malformed frames,
the source ending, the clean stop with BYE, and the rate limiter. Waits are message waits under timeouts.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import AsyncIterator, Callable

import numpy as np
import pytest
import zmq
import zmq.asyncio

from mocap_node.agent import NodeAgent, RateLimiter
from mocap_node.config import NodeConfig
from mocap_node.sources.base import BodyObservation, SensorFrame, SensorInfo
from shared import protocol
from shared.errors import SensorUnavailable
from shared.topology import BONE_CHILD, BONE_PARENT, JointStatus

WAIT_S = 5.0
PERIOD_NS = 10_000_000  # the scripted sensor runs at 100 Hz


def standing_joints() -> np.ndarray:
    """(20, 3) a plausible standing pose facing the sensor 2.5 m away, in the sensor frame."""
    rng = np.random.default_rng(7)
    joints = np.zeros((20, 3))
    joints[1] = [0.0, 1.0, 2.5]
    offsets = {
        0: [0, -0.1, 0],
        2: [0, 0.38, 0],
        3: [0, 0.2, 0],
        4: [0.18, 0, 0],
        5: [0.05, -0.27, 0],
        6: [0.02, -0.25, 0],
        7: [0, -0.08, 0],
        8: [-0.18, 0, 0],
        9: [-0.05, -0.27, 0],
        10: [-0.02, -0.25, 0],
        11: [0, -0.08, 0],
        12: [0.1, -0.02, 0],
        13: [0.02, -0.42, 0],
        14: [0, -0.4, 0],
        15: [0, -0.02, -0.12],
        16: [-0.1, -0.02, 0],
        17: [-0.02, -0.42, 0],
        18: [0, -0.4, 0],
        19: [0, -0.02, -0.12],
    }
    for level_child in (0, 2, 3, 4, 8, 12, 16, 5, 9, 13, 17, 6, 10, 14, 18, 7, 11, 15, 19):
        parent = BONE_PARENT[list(BONE_CHILD).index(level_child)]
        joints[level_child] = joints[parent] + np.array(offsets[level_child]) + rng.normal(0, 0.005, 3)
    return joints


class ScriptedSource:
    """A 100 Hz source with synthetic capture times; `bad_every` makes every n-th frame malformed."""

    def __init__(self, n_frames: int | None = None, bad_every: int | None = None) -> None:
        self._info = SensorInfo(
            sensor_id="scripted-1", model="simulated", topology="kinect_v1", rate_hz=100.0
        )
        self.n_frames = n_frames
        self.bad_every = bad_every
        self.closed = False
        self.tilt_requests: list[float] = []
        self.tilted = asyncio.Event()
        self.streaming = asyncio.Event()  # set once the first frame is out
        self._joints = standing_joints()

    @property
    def info(self) -> SensorInfo:
        return self._info

    def __aiter__(self) -> AsyncIterator[SensorFrame]:
        return self._frames()

    def frame(self, i: int) -> SensorFrame:
        status = np.full(20, JointStatus.TRACKED, dtype=np.int8)
        joints = (
            self._joints[:19] if self.bad_every and i % self.bad_every == self.bad_every - 1 else self._joints
        )
        body = BodyObservation(body_id=3, joints_m=joints, status=status[: len(joints)])
        return SensorFrame(sensor_id="scripted-1", t_capture_ns=1_000_000_000 + i * PERIOD_NS, bodies=(body,))

    async def _frames(self) -> AsyncIterator[SensorFrame]:
        i = 0
        while self.n_frames is None or i < self.n_frames:
            await asyncio.sleep(PERIOD_NS * 1e-9)  # the sensor's own pace
            yield self.frame(i)
            self.streaming.set()
            i += 1

    async def set_tilt(self, angle_deg: float) -> float:
        self.tilt_requests.append(angle_deg)
        self.tilted.set()
        return angle_deg

    async def aclose(self) -> None:
        self.closed = True


class PacedScriptedSource(ScriptedSource):
    """The scripted frames pushed from loop timers (a base.PacedSource, as the simulator is)."""

    def __init__(self, n_frames: int | None = None, start: asyncio.Event | None = None) -> None:
        super().__init__(n_frames)
        self.pushed = 0
        #: set: the frames begin (None: at once)
        self.start = start

    def __aiter__(self) -> AsyncIterator[SensorFrame]:
        raise AssertionError("a paced source is not iterated by the agent")

    async def deliver(self, on_frame: Callable[[SensorFrame], None]) -> None:
        if self.start is not None:
            await self.start.wait()
        loop = asyncio.get_running_loop()
        done: asyncio.Future[None] = loop.create_future()
        timer: asyncio.TimerHandle | None = None

        def tick(i: int) -> None:
            nonlocal timer
            if self.closed or (self.n_frames is not None and i >= self.n_frames):
                done.set_result(None)
                return
            on_frame(self.frame(i))
            self.pushed += 1
            self.streaming.set()
            timer = loop.call_later(PERIOD_NS * 1e-9, tick, i + 1)

        timer = loop.call_later(PERIOD_NS * 1e-9, tick, 0)
        try:
            await done
        finally:
            if timer is not None:
                timer.cancel()


class Hub:
    def __init__(self, context: zmq.asyncio.Context) -> None:
        self.socket = context.socket(zmq.ROUTER)
        self.socket.linger = 0
        self.endpoint = f"tcp://127.0.0.1:{self.socket.bind_to_random_port('tcp://127.0.0.1')}"
        self.identity = b""

    async def expect(self, kind: type, timeout_s: float = WAIT_S) -> protocol.Message:
        async with asyncio.timeout(timeout_s):
            while True:
                self.identity, *frames = await self.socket.recv_multipart()
                message = protocol.decode(frames)
                if isinstance(message, kind):
                    return message

    async def send(self, message: protocol.Message) -> None:
        await self.socket.send_multipart([self.identity, *protocol.encode(message)])

    async def accept(self) -> protocol.Hello:
        hello = await self.expect(protocol.Hello)
        await self.send(protocol.Config(settings={}))
        assert isinstance(hello, protocol.Hello)
        return hello


@pytest.fixture
async def context() -> AsyncIterator[zmq.asyncio.Context]:
    ctx = zmq.asyncio.Context()
    yield ctx
    ctx.destroy(linger=0)


@contextlib.asynccontextmanager
async def running(agent: NodeAgent) -> AsyncIterator[asyncio.Event]:
    stop = asyncio.Event()
    task = asyncio.create_task(agent.run(stop))
    try:
        yield stop
    finally:
        stop.set()
        async with asyncio.timeout(WAIT_S):
            await task


def config(hub: Hub, **changes: object) -> NodeConfig:
    return NodeConfig(hub=hub.endpoint, heartbeat_interval_s=0.1, hub_timeout_s=5.0).replace(**changes)


async def test_streams_frames_then_stops_cleanly_with_bye(context: zmq.asyncio.Context) -> None:
    hub = Hub(context)
    source = ScriptedSource()
    agent = NodeAgent(config(hub, node_id="host-a"), source, context=context)
    async with running(agent) as stop:
        hello = await hub.accept()
        assert (hello.node_id, hello.sensor_id, hello.topology, hello.rate_hz) == (
            "host-a",
            "scripted-1",
            "kinect_v1",
            100.0,
        )
        seqs = []
        for _ in range(3):
            frame = await hub.expect(protocol.Frame)
            assert isinstance(frame, protocol.Frame) and len(frame.bodies) == 1
            assert frame.bodies[0].body_id == 3 and frame.bodies[0].valid.all()
            seqs.append(frame.seq)
        assert seqs == sorted(seqs) and len(set(seqs)) == 3
        loop = asyncio.get_running_loop()
        t_stop = loop.time()
        stop.set()
        bye = await hub.expect(protocol.Bye)
        assert loop.time() - t_stop < 2.0
    assert bye == protocol.Bye(sensor_id="scripted-1", reason="stop")
    assert source.closed


async def test_pause_stops_sending_but_not_reading_and_resume_restarts(context: zmq.asyncio.Context) -> None:
    hub = Hub(context)
    agent = NodeAgent(config(hub), ScriptedSource(), context=context)
    async with running(agent):
        await hub.accept()
        await hub.expect(protocol.Frame)
        await hub.send(protocol.Command(protocol.CommandName.PAUSE))
        first = await hub.expect(protocol.Heartbeat)
        while not (isinstance(first, protocol.Heartbeat) and first.paused):
            first = await hub.expect(protocol.Heartbeat)
        later = await hub.expect(protocol.Heartbeat)
        assert isinstance(later, protocol.Heartbeat) and later.paused
        assert later.frames_read > first.frames_read  # still reading the sensor
        assert later.frames_sent == first.frames_sent  # but sending nothing
        await hub.send(protocol.Command(protocol.CommandName.RESUME))
        await hub.expect(protocol.Frame)


async def test_set_rate_thins_frames_by_capture_time_and_updates_hello(context: zmq.asyncio.Context) -> None:
    hub = Hub(context)
    agent = NodeAgent(config(hub), ScriptedSource(), context=context)
    async with running(agent):
        await hub.accept()
        await hub.send(protocol.Command(protocol.CommandName.SET_RATE, 25.0))
        hello = await hub.expect(protocol.Hello)
        while not (isinstance(hello, protocol.Hello) and hello.rate_hz == 25.0):  # skip the startup HELLOs
            hello = await hub.expect(protocol.Hello)
        times = []
        for _ in range(6):
            frame = await hub.expect(protocol.Frame)
            assert isinstance(frame, protocol.Frame)
            times.append(frame.t_capture_ns)
    gaps_ms = np.diff(times[1:]) / 1e6  # the first frame may predate the command
    np.testing.assert_allclose(gaps_ms, 40.0, atol=0.5)


async def test_a_set_rate_below_1_hz_is_ignored(context: zmq.asyncio.Context) -> None:
    hub = Hub(context)
    agent = NodeAgent(config(hub), ScriptedSource(n_frames=0), context=context)
    for value in (1e-300, 0.5):  # within the protocol's (0, 1000]; 1e-300 once made a period of infinity
        await agent._apply(protocol.Command(protocol.CommandName.SET_RATE, value))
        assert agent.rate.rate_hz is None
    await agent._apply(protocol.Command(protocol.CommandName.SET_RATE, 1.0))
    assert agent.rate.rate_hz == 1.0
    hub.socket.close(linger=0)


async def test_set_tilt_reaches_a_source_with_a_motor(context: zmq.asyncio.Context) -> None:
    hub = Hub(context)
    source = ScriptedSource()
    agent = NodeAgent(config(hub), source, context=context)
    async with running(agent):
        await hub.accept()
        await hub.send(protocol.Command(protocol.CommandName.SET_TILT, -7.5))
        async with asyncio.timeout(WAIT_S):
            await source.tilted.wait()
    assert source.tilt_requests == [-7.5]


async def test_hub_settings_change_smoothing(context: zmq.asyncio.Context) -> None:
    hub = Hub(context)
    agent = NodeAgent(config(hub), ScriptedSource(n_frames=0), context=context)
    assert agent.pipeline.smoothing.mode == "none"
    await agent._apply({"smoothing": "one_euro"})
    assert agent.pipeline.smoothing.mode == "one_euro"
    await agent._apply({"smoothing": False})
    assert agent.pipeline.smoothing.mode == "none"
    await agent._apply({"smoothing": True})
    assert agent.pipeline.smoothing.mode == "average"  # on, with nothing configured: the paper's average
    await agent._apply({"smoothing": "kalman"})
    assert agent.pipeline.smoothing.mode == "average"  # unknown modes are ignored
    hub.socket.close(linger=0)


async def test_clock_pongs_use_the_sources_clock_when_it_has_one(context: zmq.asyncio.Context) -> None:
    """A source whose capture times are on their own clock (a simulated sensor's skewed clock) says so with
    now_ns(); the node must answer the hub's clock pings on that clock, or the hub maps captures wrongly."""
    hub = Hub(context)
    source = ScriptedSource()
    offset_ns = 400_000_000_000
    source.now_ns = lambda: time.time_ns() + offset_ns  # type: ignore[attr-defined]
    agent = NodeAgent(config(hub), source, context=context)
    async with running(agent):
        await hub.accept()
        t_send = time.time_ns()
        await hub.send(protocol.ClockPing(ping_id=7, t_hub_send_ns=t_send))
        pong = await hub.expect(protocol.ClockPong)
        assert isinstance(pong, protocol.ClockPong) and pong.ping_id == 7
        assert abs(pong.t_node_recv_ns - (t_send + offset_ns)) < 1_000_000_000


async def test_a_bad_hub_request_is_ignored_and_later_ones_still_apply(context: zmq.asyncio.Context) -> None:
    hub = Hub(context)
    agent = NodeAgent(config(hub), ScriptedSource(), context=context)
    async with running(agent):
        await hub.accept()
        agent._on_config({"rate_hz": "fast"})  # the protocol refuses this; the agent survives it anyway
        await hub.send(protocol.Command(protocol.CommandName.PAUSE))
        beat = await hub.expect(protocol.Heartbeat)
        while not (isinstance(beat, protocol.Heartbeat) and beat.paused):
            beat = await hub.expect(protocol.Heartbeat)


async def test_malformed_frames_are_dropped_and_counted(context: zmq.asyncio.Context) -> None:
    hub = Hub(context)
    agent = NodeAgent(config(hub), ScriptedSource(bad_every=2), context=context)
    async with running(agent):
        await hub.accept()
        beat = await hub.expect(protocol.Heartbeat)
        while not (
            isinstance(beat, protocol.Heartbeat) and beat.frames_dropped >= 2 and beat.frames_sent >= 2
        ):
            beat = await hub.expect(protocol.Heartbeat)


class FailingSource(ScriptedSource):
    """Loses its sensor once `unplug` is set, as an unplugged USB device would."""

    def __init__(self) -> None:
        super().__init__()
        self.unplug = asyncio.Event()

    async def _frames(self) -> AsyncIterator[SensorFrame]:
        async for frame in super()._frames():
            yield frame
            if self.unplug.is_set():
                raise SensorUnavailable("the sensor went away")


async def test_a_failing_source_stops_the_agent_with_bye_and_the_error(context: zmq.asyncio.Context) -> None:
    hub = Hub(context)
    source = FailingSource()
    agent = NodeAgent(config(hub), source, context=context)
    run = asyncio.create_task(agent.run(asyncio.Event()))
    await hub.accept()
    await hub.expect(protocol.Frame)  # connected and streaming
    source.unplug.set()
    bye = await hub.expect(protocol.Bye)
    assert bye == protocol.Bye(sensor_id="scripted-1", reason="error")
    with pytest.raises(ExceptionGroup) as failed:
        async with asyncio.timeout(WAIT_S):
            await run
    assert failed.group_contains(SensorUnavailable)
    assert source.closed


async def test_stopping_without_a_hub_is_quick(context: zmq.asyncio.Context) -> None:
    hub = Hub(context)
    endpoint = hub.endpoint
    hub.socket.close(linger=0)  # nobody there
    agent = NodeAgent(NodeConfig(hub=endpoint), ScriptedSource(), context=context)
    stop = asyncio.Event()
    source = agent.source
    assert isinstance(source, ScriptedSource)
    run = asyncio.create_task(agent.run(stop))
    async with asyncio.timeout(WAIT_S):
        await source.streaming.wait()
    loop = asyncio.get_running_loop()
    t_stop = loop.time()
    stop.set()
    async with asyncio.timeout(2.0):
        await run
    assert loop.time() - t_stop < 2.0
    assert agent.counters.frames_sent == 0 and agent.counters.frames_read >= 1


async def test_source_ending_stops_the_agent(context: zmq.asyncio.Context) -> None:
    hub = Hub(context)
    source = ScriptedSource(n_frames=5)
    agent = NodeAgent(config(hub), source, context=context)
    stop = asyncio.Event()
    async with asyncio.timeout(WAIT_S):
        await agent.run(stop)  # returns by itself: the source ran out
    assert stop.is_set() and source.closed and agent.counters.frames_read == 5
    hub.socket.close(linger=0)


async def test_a_paced_source_pushes_frames_and_its_end_stops_the_agent(context: zmq.asyncio.Context) -> None:
    hub = Hub(context)
    # The frames begin once the hub has the node's HELLO: 30 frames take 0.3 s, and on a loaded machine the
    # connection took longer (the source ran out first, its frames dropped and the HELLO never out: 3 runs in 25).
    source = PacedScriptedSource(n_frames=30, start=asyncio.Event())
    agent = NodeAgent(config(hub), source, context=context)
    run = asyncio.create_task(agent.run(asyncio.Event()))
    await hub.accept()
    assert source.start is not None
    source.start.set()
    frame = await hub.expect(protocol.Frame)
    assert isinstance(frame, protocol.Frame) and frame.bodies[0].body_id == 3
    bye = await hub.expect(protocol.Bye)  # the source ran out: the agent stops by itself
    async with asyncio.timeout(WAIT_S):
        await run
    assert bye == protocol.Bye(sensor_id="scripted-1", reason="stop")
    assert source.pushed == agent.counters.frames_read == 30 and source.closed
    assert agent.counters.frames_sent + agent.counters.frames_dropped == 30
    hub.socket.close(linger=0)


def test_rate_limiter_passes_two_in_three_of_30_hz_at_20_hz() -> None:
    period = 33_333_333
    limiter = RateLimiter(20.0, source_rate_hz=30.0)
    passed = [limiter.admit(i * period) for i in range(300)]
    assert sum(passed) == 200
    limiter.rate_hz = None
    assert all(limiter.admit(i * period) for i in range(300, 310))


def test_rate_limiter_restarts_after_a_gap_instead_of_bursting() -> None:
    limiter = RateLimiter(10.0, source_rate_hz=30.0)
    assert limiter.admit(0)
    assert limiter.admit(5_000_000_000)  # 5 s later
    assert not limiter.admit(5_033_000_000)  # no catch-up burst
    assert limiter.admit(5_100_000_000)


def test_status_line_reports_the_counters() -> None:
    agent = NodeAgent(NodeConfig(), ScriptedSource(n_frames=0))
    agent.counters.frames_read, agent.counters.frames_sent, agent.counters.frames_dropped = 10, 8, 2
    assert agent.status_line() == "status: frames read=10 sent=8 dropped=2 hub=disconnected"


async def test_a_source_that_ends_without_a_frame_says_so(context: zmq.asyncio.Context,
                                                          caplog: pytest.LogCaptureFixture) -> None:
    # (a replay whose every line was refused once ended with "source ... ended" and exit 0, nothing more)
    hub = Hub(context)
    stop = asyncio.Event()
    with caplog.at_level(logging.INFO, logger="mocap_node.agent"):
        async with asyncio.timeout(WAIT_S):
            await NodeAgent(config(hub), ScriptedSource(n_frames=0), context=context).run(stop)
        async with asyncio.timeout(WAIT_S):
            await NodeAgent(config(hub), ScriptedSource(n_frames=3), context=context).run(asyncio.Event())
    messages = [r.getMessage() for r in caplog.records if "ended" in r.getMessage()]
    assert "without a single frame" in messages[0] and messages[1].endswith("ended after 3 frames"), messages
    hub.socket.close(linger=0)


async def test_a_flood_of_hub_requests_keeps_the_newest_and_warns_once(caplog: pytest.LogCaptureFixture) -> None:
    # (10,000 requests once dropped the PAUSE that came last, and logged a warning for each one dropped)
    agent = NodeAgent(NodeConfig(), ScriptedSource(n_frames=0))
    with caplog.at_level(logging.WARNING):
        for _ in range(10_000):
            agent._on_config({"foo": 1})  # a setting the agent does not apply: nothing queued
            agent._on_config({"rate_hz": 20.0})
        agent._enqueue(protocol.Command(protocol.CommandName.PAUSE))  # (the link hands commands to _enqueue)
    queued = [agent._commands.get_nowait() for _ in range(agent._commands.qsize())]
    assert len(queued) == 64 and queued[-1] == protocol.Command(protocol.CommandName.PAUSE)
    assert all(q == {"rate_hz": 20.0} for q in queued[:-1])
    assert len([r for r in caplog.records if "faster than they can be applied" in r.getMessage()]) == 1
