"""The direct fan-out: under uvicorn's default WebSocket protocol, ticks are written once-built to each transport;
clients read the same schema-1.0 messages, in order, as through the ASGI path; with permessage-deflate the ASGI
path stays."""

from __future__ import annotations

import asyncio
import json
import socket
from pathlib import Path
from typing import Any

import msgpack
import pytest
import websockets
import zmq.asyncio
from hub_fixtures import ScriptedNode, running_hub


async def _skeletons(ws: websockets.ClientConnection, count: int) -> list[Any]:
    """The hello, then `count` skeleton messages, decoded (JSON text or msgpack binary)."""
    messages: list[Any] = []
    async with asyncio.timeout(10):
        while len(messages) < count + 1:
            data = await ws.recv()
            messages.append(json.loads(data) if isinstance(data, str) else msgpack.unpackb(data))
    return messages


async def test_ticks_go_straight_to_the_transport_in_order_in_both_formats(tmp_path: Path) -> None:
    async with running_hub(tmp_path, output_rate_hz=60.0) as hub:
        ctx = zmq.asyncio.Context()
        node = ScriptedNode(ctx, hub.zmq_endpoint, "k1")
        try:
            await node.join()
            async with node.streaming(), \
                    websockets.connect(f"{hub.ws_url}/ws/skeleton", compression=None) as as_json, \
                    websockets.connect(f"{hub.ws_url}/ws/skeleton?format=msgpack&sensors=1",
                                       compression=None) as as_msgpack:
                json_messages, msgpack_messages = await asyncio.gather(_skeletons(as_json, 20),
                                                                       _skeletons(as_msgpack, 20))
                clients = hub.service.broadcaster.clients
                assert len(clients) == 2 and all(c.direct is not None for c in clients)
                assert all(c.sent >= 20 for c in clients)
        finally:
            node.close()
            ctx.destroy(linger=0)
    for messages, format in ((json_messages, "json"), (msgpack_messages, "msgpack")):
        assert messages[0]["type"] == "hello" and messages[0]["format"] == format
        ticks = messages[1:]
        assert all(m["type"] == "skeleton" and m["schema"] == [1, 0] for m in ticks)
        seqs = [m["seq"] for m in ticks]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)  # in order, none twice
        assert seqs[-1] - seqs[0] + 1 - len(seqs) <= 2  # and (nearly) every tick: a fast client skips none
    # The same tick reads the same in both formats (msgpack carries the sensors' skeletons on top).
    by_seq = {m["seq"]: m for m in msgpack_messages[1:]}
    common = [m for m in json_messages[1:] if m["seq"] in by_seq]
    assert common
    for message in common:
        other = by_seq[message["seq"]]
        assert other["t_tick_ns"] == message["t_tick_ns"] and other["persons"] == message["persons"]


@pytest.mark.parametrize("settings", [{"ws_compression": True}, {"ws_direct_fanout": False}])
async def test_a_client_with_permessage_deflate_or_with_the_direct_fanout_off_keeps_the_asgi_path(
        tmp_path: Path, settings: dict[str, bool]) -> None:
    async with running_hub(tmp_path, output_rate_hz=60.0, **settings) as hub:
        ctx = zmq.asyncio.Context()
        node = ScriptedNode(ctx, hub.zmq_endpoint, "k1")
        try:
            await node.join()
            async with node.streaming(), \
                    websockets.connect(f"{hub.ws_url}/ws/skeleton", compression="deflate") as ws:
                messages = await _skeletons(ws, 5)
                (client,) = hub.service.broadcaster.clients
                assert client.direct is None and client.sent >= 5
        finally:
            node.close()
            ctx.destroy(linger=0)
    assert [m["type"] for m in messages] == ["hello"] + ["skeleton"] * 5


async def test_a_clients_connection_has_nagles_algorithm_off(tmp_path: Path) -> None:
    """The hub's listening socket says TCP (mocap_hub.cli.listening_socket), so asyncio sets TCP_NODELAY on each
    accepted connection. With proto 0 it did not, and about one tick in 50 waited for the ACK of the one before:
    6-10 ms more on loopback, the 3-sensor latency benchmark's p99 (13-15 ms against the tick's own 5)."""
    async with running_hub(tmp_path) as hub, \
            websockets.connect(f"{hub.ws_url}/ws/skeleton", compression=None) as ws:
        await asyncio.wait_for(ws.recv(), 10)  # the hello: the client is registered by now
        connections = [c.direct for c in hub.service.broadcaster.clients]
        assert len(connections) == 1 and connections[0] is not None
        sock = connections[0].transport.get_extra_info("socket")
        assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) == 1
