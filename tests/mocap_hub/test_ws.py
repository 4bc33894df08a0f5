"""WebSocket /ws/skeleton on the real app and engine: schema, msgpack, per-sensor skeletons, bad queries, and
latest-wins fan-out."""

from __future__ import annotations

import asyncio
import base64
import contextlib
import json
import socket
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import websockets
import zmq.asyncio
from hub_fixtures import STANDING_M, RunningHub, ScriptedNode, frame, hello, running_hub

from mocap_hub.engine import FusionEngine
from mocap_hub.ws import LatestSlot, SkeletonBroadcaster, SkeletonClient
from shared.kinematics import bone_lengths

IDENTITY = np.eye(4).tolist()
STANDING_BONES_M = bone_lengths(STANDING_M)


async def _skeleton(ws: websockets.ClientConnection, decode: Callable[[Any], Any] = json.loads,
                    persons: int = 1) -> dict[str, Any]:
    """The next skeleton message with `persons` persons whose bone lengths are the packets' own, as in the
    message before it.

    The engine's first persons come once a sensor is the reference, some 20 ticks after its first bodies; for
    their first few ticks they carry default bone lengths, until the estimate from the packets takes over, and
    a tick's joints are rebuilt with the lengths reported the tick before.
    """
    settled = False
    async with asyncio.timeout(10):
        while True:
            message = decode(await ws.recv())
            if message["type"] != "skeleton":
                continue
            if settled and len(message["persons"]) == persons:
                return message
            settled = len(message["persons"]) == persons and all(
                np.allclose(p["bone_length_m"], STANDING_BONES_M, atol=0.001) for p in message["persons"])


async def test_json_stream_follows_the_schema(tmp_path: Path) -> None:
    async with running_hub(tmp_path) as hub:
        ctx = zmq.asyncio.Context()
        node = ScriptedNode(ctx, hub.zmq_endpoint, "k1")
        silent = ScriptedNode(ctx, hub.zmq_endpoint, "k2")  # joins, sends no frames: stays uncalibrated
        try:
            await node.join()
            await silent.join()
            async with node.streaming(), websockets.connect(f"{hub.ws_url}/ws/skeleton") as ws:
                greeting = json.loads(await ws.recv())
                assert greeting["type"] == "hello" and greeting["schema"] == [1, 0]
                assert len(greeting["joints"]) == 20 and greeting["joints"][1] == "Spine"
                assert len(greeting["bones"]) == 19
                message = await _skeleton(ws)
                assert message["schema"] == [1, 0] and isinstance(message["t_tick_ns"], int)
                (person,) = message["persons"]
                np.testing.assert_allclose(np.array(person["joints_m"]), STANDING_M, atol=0.01)
                assert person["sources"] == [["k1"]] * 20 and person["lead_sensor"] == "k1"  # not the silent k2
                assert person["reference_sensor"] == "k1" and person["status"] == [2] * 20
                assert len(person["confidence"]) == 20 and len(person["bone_length_m"]) == 19
                # the only sensor is the reference: the world frame is its own, so its calibration is locked
                sensor, other = sorted(message["sensors"], key=lambda s: s["id"])
                assert sensor["id"] == "k1" and sensor["calibration"]["state"] == "locked" and sensor["reference"]
                assert sensor["world_from_sensor"] == IDENTITY and "skeletons" not in sensor
                assert abs(sensor["alpha_deg"]) < 5 and abs(sensor["beta_deg"]) < 5  # the actor faces it
                assert other["id"] == "k2" and other["calibration"]["state"] == "uncalibrated"
                assert other["world_from_sensor"] == [[None] * 4] * 4  # NaN travels as null
                following = await _skeleton(ws)
                assert following["seq"] > message["seq"]
        finally:
            node.close()
            silent.close()
            ctx.destroy(linger=0)


async def test_msgpack_with_sensor_skeletons(tmp_path: Path) -> None:
    async with running_hub(tmp_path) as hub:
        ctx = zmq.asyncio.Context()
        node = ScriptedNode(ctx, hub.zmq_endpoint, "k1")
        try:
            await node.join()
            query = "format=msgpack&sensors=1"
            async with node.streaming(bodies=2), websockets.connect(f"{hub.ws_url}/ws/skeleton?{query}") as ws:
                first = await ws.recv()
                assert isinstance(first, bytes) and msgpack.unpackb(first)["type"] == "hello"
                message = await _skeleton(ws, msgpack.unpackb, persons=2)
                (sensor,) = message["sensors"]
                skeletons = sensor["skeletons"]  # in the sensor's body order: body 1 stands 0.6 m to +X
                for skeleton, shift_m in zip(skeletons, (0.0, 0.6), strict=True):
                    np.testing.assert_allclose(np.array(skeleton["joints_m"]), STANDING_M + np.array([shift_m, 0, 0]),
                                               atol=0.01)
                fused = {p["id"]: np.array(p["joints_m"]) for p in message["persons"]}
                assert sorted(fused) == sorted(s["person"] for s in skeletons) == [0, 1]
                # each body is matched to the fused person standing where it does
                np.testing.assert_allclose(fused[skeletons[1]["person"]], STANDING_M + np.array([0.6, 0, 0]), atol=0.01)
        finally:
            node.close()
            ctx.destroy(linger=0)


async def test_bad_query_is_refused_with_a_reason(tmp_path: Path) -> None:
    async with running_hub(tmp_path) as hub, websockets.connect(f"{hub.ws_url}/ws/skeleton?format=xml") as ws:
        error = json.loads(await ws.recv())
        assert error["type"] == "error" and "format" in error["detail"]
        with pytest.raises(websockets.ConnectionClosed) as closed:
            await ws.recv()
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1008


async def test_slot_keeps_only_the_newest() -> None:
    slot = LatestSlot()
    for item in ("a", "b", "c"):
        slot.put(item)
    assert await slot.get() == "c" and slot.replaced == 2
    slot.close()
    assert await slot.get() is None


def test_each_variant_is_serialised_once() -> None:
    engine = FusionEngine(now_ns=lambda: 0)
    engine.add_sensor(hello("k1"))
    engine.push_frame(frame("k1", 1, 0), 0)
    broadcaster = SkeletonBroadcaster()
    clients = [broadcaster.add(f, s) for f in ("json", "msgpack") for s in (False, True) for _ in range(5)]
    tick = engine.tick(1)
    assert len(tick.sensors) == 1 and tick.sensors[0].joints_world_m.shape == (1, 20, 3)
    broadcaster.publish(tick, 1)
    payloads = {id(c.slot._item) for c in clients}
    assert len(payloads) == 4  # one object per (format, sensors) variant, shared by its clients


def _stalled_websocket(port: int, path: str) -> socket.socket:
    """A WebSocket client that completes the handshake and then never reads (a tiny receive buffer)."""
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.settimeout(5)
    sock.connect(("127.0.0.1", port))
    key = base64.b64encode(b"0123456789abcdef").decode()
    sock.sendall(f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                 f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n".encode())
    response = b""
    while b"\r\n\r\n" not in response:
        response += sock.recv(1)  # byte by byte: leave every frame after the headers unread
    assert response.startswith(b"HTTP/1.1 101"), response
    return sock


@contextlib.asynccontextmanager
async def _stalled_client(hub: RunningHub) -> AsyncIterator[SkeletonClient]:
    """Two sensors of six bodies each streaming (every message several kilobytes: the per-sensor skeletons) and a
    WebSocket client that never reads; yields the hub's record of that client."""
    ctx = zmq.asyncio.Context()
    nodes = [ScriptedNode(ctx, hub.zmq_endpoint, f"k{i}") for i in range(2)]
    stalled: socket.socket | None = None
    streams = contextlib.AsyncExitStack()
    try:
        for node in nodes:
            await node.join()
        for node in nodes:
            await streams.enter_async_context(node.streaming(bodies=6))
        broadcaster = hub.service.broadcaster
        port = int(hub.http_url.rsplit(":", 1)[1])
        stalled = await asyncio.to_thread(_stalled_websocket, port, "/ws/skeleton?sensors=1")
        await hub.until(lambda: len(broadcaster.clients) == 1)
        (slow_client,) = broadcaster.clients
        yield slow_client
    finally:
        await streams.aclose()
        if stalled is not None:
            stalled.close()
        for node in nodes:
            node.close()
        ctx.destroy(linger=0)


async def test_slow_client_does_not_delay_a_fast_one(tmp_path: Path) -> None:
    # A client that stops reading fills its (small) socket buffers within a few ticks; from then on its slot
    # skips ticks while the fast client still gets every one, and the tick loop never waits.
    async with running_hub(tmp_path, send_buffer_bytes=4096, output_rate_hz=60.0, lost_after_s=60.0) as hub, \
            _stalled_client(hub) as slow_client, \
            websockets.connect(f"{hub.ws_url}/ws/skeleton?sensors=1", max_size=None) as fast:
        seqs: list[int] = []
        async with asyncio.timeout(20):
            while slow_client.slot.replaced < 30:  # the slow client has skipped 30 ticks (0.5 s)
                message = json.loads(await fast.recv())
                if message["type"] == "skeleton":
                    seqs.append(message["seq"])
        # Over the same stretch the fast client got (nearly) every tick: it shares this test's event loop and
        # the small send buffer, so one may slip past now and then, never dozens.
        tail = seqs[-30:]
        assert tail[-1] - tail[0] + 1 - len(tail) <= 3, tail  # at least 90 % of the ticks
        # meanwhile the tick loop published on: 30 ticks the stalled client never got
        assert slow_client.sent < 40


async def test_a_stalled_client_with_the_systems_buffers_gets_the_newest_not_a_backlog(tmp_path: Path) -> None:
    # The test above shrinks the send buffer; a real hub has the system's, which grows to megabytes: the stalled
    # client's ticks went into it for a minute and it then got them all, stale. The hub caps what the kernel holds
    # unsent (TCP_NOTSENT_LOWAT), so skipping starts once the client's receive buffer, the cap and asyncio's
    # 64 KiB are full.
    async with running_hub(tmp_path, output_rate_hz=60.0, lost_after_s=60.0) as hub, \
            _stalled_client(hub) as slow_client:
        await hub.until(lambda: slow_client.slot.replaced > 0, timeout_s=20)
        size = len(hub.service.broadcaster.encoded[("json", True)])
        assert slow_client.sent * size < 512 * 1024, (slow_client.sent, size)  # (4 MiB and more without the cap)


async def test_clients_are_counted_and_removed(tmp_path: Path) -> None:
    async with running_hub(tmp_path) as hub:
        broadcaster = hub.service.broadcaster
        async with websockets.connect(f"{hub.ws_url}/ws/skeleton") as ws:
            await ws.recv()
            assert len(broadcaster.clients) == 1
        # the server notices the close through its reader task; wait for a tick to pass after it
        await hub.until(lambda: len(broadcaster.clients) == 0)


@pytest.mark.parametrize("nan_share", [0.0, 0.05, 0.5, 1.0])
def test_nan_to_none_rounds_and_puts_none_exactly_where_nan(nan_share: float) -> None:
    from mocap_hub.ws import nan_to_none

    rng = np.random.default_rng(31)
    for shape in [(19,), (4, 4), (3, 20, 3), (0, 20, 3)]:
        values = rng.normal(size=shape)
        values[rng.random(shape) < nan_share] = np.nan
        got = nan_to_none(values, 3)
        assert json.loads(json.dumps(got)) == got  # plain lists, floats and None
        flat = np.array(got, dtype=object).reshape(-1) if values.size else np.zeros(0, dtype=object)
        want = np.round(values, 3).reshape(-1)
        assert [v is None for v in flat] == np.isnan(want).tolist()
        assert [v for v in flat if v is not None] == want[~np.isnan(want)].tolist()
    assert nan_to_none(np.float64(np.nan), 2) is None and nan_to_none(1.23456, 2) == 1.23
