"""A CLOCK_PONG with impossible timestamps is refused and counted; it never escapes ingest (found in review)."""

from __future__ import annotations

from test_ingest import live_ingest

from mocap_hub.engine import FusionEngine
from mocap_hub.ingest import Ingest
from shared import protocol


def test_a_pong_with_impossible_timestamps_is_counted_not_raised() -> None:
    engine = FusionEngine()
    ingest = Ingest(engine, now_ns=lambda: 10**9)
    kind, body = protocol.encode(protocol.Hello("n", "k1", "simulated", "kinect_v2", "1"))
    ingest.handle(b"k1", kind, body, 10**9)
    # the node's send time before its receive time (its clock stepped back mid-exchange)
    pong = protocol.ClockPong("k1", 1, 10**9 - 1000, 500, 400)
    kind, body = protocol.encode(pong)
    ingest.handle(b"k1", kind, body, 10**9)
    assert ingest.sensors["k1"].rejects["pong_invalid"] == 1
    assert ingest.sensors["k1"].pongs == 0


async def test_the_drain_goes_on_after_a_bad_pong() -> None:
    async with live_ingest() as live:
        node = live.node("k1")
        await node.join()
        ping = await node.recv_until(protocol.ClockPing)
        await node.send(protocol.ClockPong("k1", ping.ping_id, ping.t_hub_send_ns, 500, 400))
        await node.send(protocol.Heartbeat("k1", 1, frames_dropped=7))
        await live.until(lambda: live.ingest.sensors["k1"].node_frames_dropped == 7)
        assert live.ingest.sensors["k1"].rejects["pong_invalid"] == 1
