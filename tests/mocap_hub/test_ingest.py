"""Ingest into the real FusionEngine: HELLO/CONFIG handshake, clock pings, frames to the engine, drops, rejects,
lost and returned sensors."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from typing import Any

import pytest
import zmq
import zmq.asyncio
from hub_fixtures import ScriptedNode, frame, hello, until

from mocap_hub.engine import FusionEngine
from mocap_hub.ingest import PING_FAST_PERIOD_NS, Ingest
from shared import protocol


def _sensor_stats(engine: FusionEngine, sensor_id: str) -> dict[str, Any]:
    sensors: dict[str, dict[str, Any]] = engine.stats()["sensors"]
    return sensors[sensor_id]


@dataclass
class LiveIngest:
    """Ingest on a random loopback port feeding a real engine; `changed` is set on every message received (by
    the time a waiter wakes, ingest has handled it: the hook runs just before, in the same call)."""

    ingest: Ingest
    engine: FusionEngine
    changed: asyncio.Event
    ctx: zmq.asyncio.Context
    endpoint: str
    nodes: list[ScriptedNode] = field(default_factory=list)

    def node(self, sensor_id: str) -> ScriptedNode:
        """A scripted node connected to ingest, closed when the block ends."""
        node = ScriptedNode(self.ctx, self.endpoint, sensor_id)
        self.nodes.append(node)
        return node

    async def until(self, condition: Callable[[], bool], timeout_s: float = 5.0) -> None:
        await until(condition, self.changed, timeout_s)


@contextlib.asynccontextmanager
async def live_ingest() -> AsyncIterator[LiveIngest]:
    changed = asyncio.Event()
    ctx = zmq.asyncio.Context()
    engine = FusionEngine()
    ingest = Ingest(engine, on_packet=lambda *_: changed.set())
    ingest.bind(ctx, "tcp://127.0.0.1:0")
    assert ingest.endpoint is not None
    live = LiveIngest(ingest, engine, changed, ctx, ingest.endpoint)
    task = asyncio.create_task(ingest.run())
    try:
        yield live
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        for node in live.nodes:
            node.close()
        ingest.close()
        ctx.destroy(linger=0)


async def test_hello_is_acked_and_clock_pings_feed_the_engine() -> None:
    async with live_ingest() as live:
        assert not live.endpoint.endswith(":0")
        node = live.node("k1")
        ack = await node.join()
        assert ack.settings.get("hello_ack") is True
        assert live.engine.sensor_slots() == ["k1"]
        ping = await node.recv_until(protocol.ClockPing)
        await node.send(protocol.ClockPong("k1", ping.ping_id, ping.t_hub_send_ns, 111, 222))
        await live.until(lambda: live.ingest.sensors["k1"].pongs == 1)
        t_after_ns = time.monotonic_ns()
        # The engine's clock model took the sample: its offset (node minus hub) is ((t2 - t1) + (t3 - t4)) / 2
        # with t1 the ping's send time, t2, t3 the node's stamps and t4 the hub's receive time, which lies
        # between t1 and now on the hub's clock.
        t1 = ping.t_hub_send_ns
        offset_ns = _sensor_stats(live.engine, "k1")["clock_offset_ns"]
        assert ((111 - t1) + (222 - t_after_ns)) // 2 <= offset_ns <= ((111 - t1) + (222 - t1)) // 2


async def test_frames_reach_the_engine_and_gaps_count_as_drops() -> None:
    async with live_ingest() as live:
        node = live.node("k1")
        await node.join()
        for seq in (1, 2, 5, 6, 4):  # 3 and 4 missing; 4 then arrives late
            await node.send(frame("k1", seq, 1_000 * seq))
        await live.until(lambda: live.ingest.sensors["k1"].rejects["reordered"] == 1)
        state = live.ingest.sensors["k1"]
        assert _sensor_stats(live.engine, "k1")["frames"] == 4  # 1, 2, 5, 6: the late 4 never reaches it
        assert state.frames == 4 and state.drops == 2


async def test_many_queued_messages_are_drained() -> None:
    async with live_ingest() as live:
        node = live.node("k1")
        await node.join()
        for seq in range(1, 3001):
            await node.send(frame("k1", seq, seq) if seq % 1000 == 0 else protocol.Heartbeat("k1", seq))
        await live.until(lambda: live.ingest.messages >= 3001, timeout_s=20)
        assert live.engine.stats()["frames"] == 3 and live.ingest.sensors["k1"].drops == 2 * 999


async def test_unknown_peer_is_asked_to_resend_hello_and_bad_input_is_counted() -> None:
    async with live_ingest() as live:
        ingest, engine = live.ingest, live.engine
        stranger, node = live.node("k9"), live.node("k1")
        await stranger.send(frame("k9", 1, 0))
        config = await stranger.recv_until(protocol.Config)
        assert config.settings == {"resend_hello": True}
        assert ingest.rejects["unknown_peer"] == 1 and engine.stats()["frames"] == 0 and not engine.sensor_slots()

        await node.join()
        await node.send_raw([b"FRAME", b"\xc1 not msgpack"])
        await node.send_raw([b"NOPE", b""])
        await node.send(frame("k2", 1, 0))  # a frame for another sensor from k1's socket
        await live.until(lambda: sum(ingest.sensors["k1"].rejects.values()) >= 3)
        rejects = ingest.sensors["k1"].rejects
        assert rejects["identity"] == 1 and rejects["type"] == 1
        assert set(rejects) - {"identity", "type"} <= set(protocol.REJECT_REASONS)
        assert engine.stats()["frames"] == 0 and engine.sensor_slots() == ["k1"]


async def test_commands_reach_the_node() -> None:
    async with live_ingest() as live:
        node = live.node("k1")
        await node.join()
        assert live.ingest.send_command("k1", protocol.CommandName.SET_TILT, 12.5)
        command = await node.recv_until(protocol.Command)
        assert command.name is protocol.CommandName.SET_TILT and command.value == 12.5
        with pytest.raises(KeyError):
            live.ingest.send_command("nobody", protocol.CommandName.PAUSE)


def test_silent_sensor_is_lost_then_taken_back_on_an_injected_clock() -> None:
    clock = [0]
    engine = FusionEngine()
    events: list[tuple[int, str, str]] = []
    ingest = Ingest(engine, lost_after_s=1.0, now_ns=lambda: clock[0],
                    on_event=lambda t, e, d: events.append((t, e, d["sensor_id"])))

    def deliver(message: protocol.Message, t_ns: int) -> None:
        clock[0] = t_ns
        ingest.receive([b"k1", *protocol.encode(message)], t_ns)

    deliver(hello("k1"), 0)
    deliver(frame("k1", 1, 0), 30_000_000)
    for t_ns in range(40_000_000, 1_030_000_001, 20_000_000):
        clock[0] = t_ns
        ingest.housekeeping(t_ns)
    assert ingest.sensors["k1"].state == "connected"  # 1.0 s after the last frame, not more
    clock[0] = 1_050_000_000
    ingest.housekeeping(clock[0])
    assert ingest.sensors["k1"].state == "lost" and _sensor_stats(engine, "k1")["lost"]
    deliver(frame("k1", 2, 1_100_000_000), 1_100_000_000)
    assert ingest.sensors["k1"].state == "connected" and not _sensor_stats(engine, "k1")["lost"]
    assert [e for _, e, _ in events] == ["hello", "lost", "returned"]
    for ping_id, t_ns in enumerate(range(1_110_000_000, 1_150_000_000, 10_000_000)):  # pongs sync its clock
        deliver(protocol.ClockPong("k1", ping_id, t_ns - 1_000_000, t_ns - 500_000, t_ns - 500_000), t_ns)
    assert _sensor_stats(engine, "k1")["clock_synced"]
    deliver(protocol.Bye("k1", "stopping"), 1_200_000_000)
    assert ingest.sensors["k1"].state == "stopped" and _sensor_stats(engine, "k1")["lost"]
    # the node restarts: HELLO again (the engine restarts the sensor's clock), its sequence starts over
    deliver(hello("k1"), 2_000_000_000)
    assert not _sensor_stats(engine, "k1")["clock_synced"]
    deliver(frame("k1", 1, 2_000_000_000), 2_010_000_000)
    assert ingest.sensors["k1"].state == "connected" and not _sensor_stats(engine, "k1")["lost"]
    assert engine.sensor_slots() == ["k1"] and _sensor_stats(engine, "k1")["frames"] == 3
    assert ingest.sensors["k1"].rejects["reordered"] == 0 and ingest.sensors["k1"].frames == 3


def test_pings_are_fast_at_first_then_2_hz() -> None:
    clock = [0]
    ingest = Ingest(FusionEngine(), now_ns=lambda: clock[0])
    sent: list[int] = []

    def record_send(identity: bytes, message: protocol.Message) -> bool:  # the socket's side, on the injected clock
        sent.append(clock[0])
        return True

    ingest._send = record_send  # type: ignore[method-assign]
    ingest.receive([b"k1", *protocol.encode(hello("k1"))], 0)
    sent.clear()  # the CONFIG ack
    for t_ns in range(0, 6_000_000_001, 10_000_000):
        clock[0] = t_ns
        ingest.sensors["k1"].last_seen_ns = t_ns  # a live node
        ingest.housekeeping(t_ns)
    early = [t for t in sent if t < 3_000_000_000]
    late = [t for t in sent if t >= 3_100_000_000]
    assert len(early) == pytest.approx(3_000_000_000 / PING_FAST_PERIOD_NS, abs=1)
    assert len(late) == pytest.approx(2 * 2.9, abs=1)  # 2 Hz over the last 2.9 s


def test_sensors_beyond_max_sensors_are_refused_and_counted_until_one_has_been_silent_a_minute() -> None:
    # HELLOs under ever new ids (a broken or hostile node) once grew the calibration's pair tables with the square
    # of the ids seen, until the hub ran out of memory.
    clock = [0]
    engine = FusionEngine()
    events: list[str] = []
    ingest = Ingest(engine, now_ns=lambda: clock[0], max_sensors=2, on_event=lambda t, e, d: events.append(e))

    def deliver(message: protocol.Message, sensor_id: str, t_ns: int) -> None:
        clock[0] = t_ns
        ingest.receive([sensor_id.encode(), *protocol.encode(message)], t_ns)

    deliver(hello("k1"), "k1", 0)
    deliver(hello("k2"), "k2", 0)
    deliver(hello("k3"), "k3", 1_000_000)
    assert sorted(ingest.sensors) == ["k1", "k2"] and engine.sensor_slots() == ["k1", "k2"]
    assert ingest.rejects["capacity"] == 1
    deliver(hello("k2"), "k2", 2_000_000)  # a known sensor's HELLO again is no new sensor
    assert ingest.rejects["capacity"] == 1 and ingest.sensors["k2"].state == "connected"
    # k1 falls silent: lost after 1 s, but still kept (it may come back) until it has been silent for 60 s
    for t_ns in range(0, 61_000_000_000, 500_000_000):
        clock[0] = t_ns
        ingest.sensors["k2"].last_seen_ns = t_ns  # k2 lives on
        ingest.housekeeping(t_ns)
        if t_ns == 30_000_000_000:
            deliver(hello("k3"), "k3", t_ns)
            assert "k3" not in ingest.sensors and ingest.rejects["capacity"] == 2
    deliver(hello("k3"), "k3", 61_000_000_000)
    assert sorted(ingest.sensors) == ["k2", "k3"] and sorted(engine.sensor_slots()) == ["k2", "k3"]
    assert ingest.rejects["capacity"] == 2 and "forgotten" in events
    with pytest.raises(ValueError, match="max_sensors"):
        Ingest(engine, max_sensors=0)


@pytest.mark.parametrize("case", ["t_capture_max", "t_capture_min", "body_id_uint64", "body_id_int64_max"])
def test_wire_valid_extremes_the_engine_cannot_hold_are_refused_on_the_sensor_not_crashed_on(case: str) -> None:
    # The wire takes any int64 time and uint64 body id; the engine's clock mapping and alignment keys are int64,
    # where these once raised OverflowError deep inside (counted as the hub's own 'internal' failure, after the
    # aligner had half-written its slot and the clock model restarted).
    engine = FusionEngine()
    ingest = Ingest(engine, now_ns=lambda: 10**9)
    ingest.receive([b"k1", *protocol.encode(hello("k1"))], 10**9)
    good = frame("k1", 1, 10**9)
    ingest.receive([b"k1", *protocol.encode(good)], 10**9)
    t_capture, body_id = {
        "t_capture_max": (2**63 - 1, 0), "t_capture_min": (-(2**63), 0),
        "body_id_uint64": (10**9, 2**64 - 1), "body_id_int64_max": (10**9, 2**63 - 1),
    }[case]  # fmt: skip
    bad = frame("k1", 2, t_capture)
    bad = protocol.Frame("k1", 2, t_capture, (dataclasses.replace(bad.bodies[0], body_id=body_id),))
    ingest.receive([b"k1", *protocol.encode(bad)], 10**9 + 1)
    sensor = ingest.sensors["k1"]
    assert sensor.rejects["engine"] == 1 and ingest.rejects["internal"] == 0
    ingest.receive([b"k1", *protocol.encode(frame("k1", 3, 10**9 + 33_000_000))], 10**9 + 2)
    assert _sensor_stats(engine, "k1")["frames"] == 2  # the frames before and after, not the bad one
    views = engine.tick(10**9 + 40_000_000).sensors  # and the sensor's frames still align
    assert [v.sensor_id for v in views] == ["k1"] and views[0].body_ids.tolist() == [0]


def test_clock_pongs_with_times_beyond_the_engine_are_refused_as_invalid() -> None:
    engine = FusionEngine()
    ingest = Ingest(engine, now_ns=lambda: 10**9)
    ingest.receive([b"k1", *protocol.encode(hello("k1"))], 10**9)
    for t_node in (-(2**63), 2**63 - 1):
        ingest.receive([b"k1", *protocol.encode(protocol.ClockPong("k1", 1, 10**9 - 1000, t_node, t_node))], 10**9)
    assert ingest.sensors["k1"].rejects["pong_invalid"] == 2 and ingest.rejects["internal"] == 0
    assert not _sensor_stats(engine, "k1")["clock_synced"]
