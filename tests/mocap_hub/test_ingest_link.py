"""The hub's ROUTER link: a hub that falls behind keeps its node connections; dead ones are still dropped by TCP.

libzmq (4.3.5 and before) aborts the process on "Assertion failed: _input_stopped" after a ZMTP heartbeat times
out a connection whose input was stopped by a full receive pipe (libzmq #3937). So the ROUTER sets no ZMTP
heartbeats: a backlogged hub must not time out a healthy node, and dead hosts are left to TCP keepalive and the
TCP user timeout, which the kernel runs whatever the hub's backlog.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator

import pytest
import zmq
import zmq.asyncio
from zmq.utils.monitor import recv_monitor_message

from mocap_hub.engine import FusionEngine
from mocap_hub.ingest import RCVHWM_PER_PEER, TCP_MAXRT_MS, Ingest
from shared import protocol

#: longer than the 1 s + 3 s a ZMTP heartbeat of the old settings took to time a stalled connection out
STALL_S = 5.0


def test_router_uses_tcp_liveness_not_zmtp_heartbeats() -> None:
    ctx = zmq.asyncio.Context()
    ingest = Ingest(FusionEngine())
    try:
        ingest.bind(ctx, "tcp://127.0.0.1:0")
        raw = ingest._raw
        assert raw is not None
        assert raw.getsockopt(zmq.HEARTBEAT_IVL) == 0 and raw.getsockopt(zmq.HEARTBEAT_TIMEOUT) == -1
        assert raw.getsockopt(zmq.TCP_KEEPALIVE) == 1 and raw.getsockopt(zmq.TCP_MAXRT) == TCP_MAXRT_MS
    finally:
        ingest.close()
        ctx.destroy(linger=0)


async def test_a_backlogged_hub_keeps_the_connection_of_a_flooding_node() -> None:
    # The hub's pipe from the node fills (nobody drains it) and stays full for longer than a heartbeat timeout;
    # the connection must survive it, and everything queued must still arrive once the hub reads again.
    ctx = zmq.asyncio.Context()
    ingest = Ingest(FusionEngine())
    node = ctx.socket(zmq.DEALER)
    monitor: zmq.asyncio.Socket | None = None
    try:
        endpoint = ingest.bind(ctx, "tcp://127.0.0.1:0")
        assert ingest._socket is not None
        monitor = ingest._socket.get_monitor_socket(zmq.EVENT_ACCEPTED | zmq.EVENT_DISCONNECTED)
        node.setsockopt(zmq.IDENTITY, b"k1")
        node.setsockopt(zmq.LINGER, 0)
        node.setsockopt(zmq.SNDHWM, 100_000)
        node.connect(endpoint)
        async with asyncio.timeout(5):
            assert (await recv_monitor_message(monitor))["event"] == zmq.EVENT_ACCEPTED
        sent = 0
        for seq in range(20 * RCVHWM_PER_PEER):  # far more than the hub's pipe and the TCP buffers hold
            try:
                node.send_multipart(protocol.encode(protocol.Heartbeat("k1", seq)), zmq.NOBLOCK)
                sent += 1
            except zmq.Again:
                break
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(STALL_S):
                event = await recv_monitor_message(monitor)
                pytest.fail(f"the stalled hub dropped the node's connection: {event}")
        assert ingest._raw is not None
        received = 0
        async with asyncio.timeout(10):
            while received < sent:
                if await ingest._socket.poll(1000):
                    while True:
                        try:
                            ingest._raw.recv_multipart(zmq.NOBLOCK)
                        except zmq.Again:
                            break
                        received += 1
        assert received == sent
    finally:
        if monitor is not None:
            monitor.close(linger=0)
        node.close(linger=0)
        ingest.close()
        ctx.destroy(linger=0)


@contextlib.asynccontextmanager
async def flooded_ingest(monkeypatch: pytest.MonkeyPatch, messages: int) -> AsyncIterator[Ingest]:
    """An Ingest on a real ROUTER with `messages` heartbeats from one node waiting in its pipe, drains of 10."""
    monkeypatch.setattr("mocap_hub.ingest.MAX_DRAIN_BATCH", 10)
    ctx = zmq.asyncio.Context()
    ingest = Ingest(FusionEngine())
    node = ctx.socket(zmq.DEALER)
    try:
        endpoint = ingest.bind(ctx, "tcp://127.0.0.1:0")
        node.setsockopt(zmq.IDENTITY, b"k1")
        node.setsockopt(zmq.LINGER, 0)
        node.connect(endpoint)
        for seq in range(messages):
            await node.send_multipart(protocol.encode(protocol.Heartbeat("k1", seq)))
        assert ingest._socket is not None and ingest._raw is not None
        async with asyncio.timeout(5):  # the first messages are in the hub's pipe
            while not int(ingest._raw.getsockopt(zmq.EVENTS)) & zmq.POLLIN:
                await ingest._socket.poll(100)
        yield ingest
    finally:
        if ingest._drain_again is not None:
            ingest._drain_again.cancel()
        node.close(linger=0)
        ingest.close()
        ctx.destroy(linger=0)


async def test_drains_never_run_side_by_side(monkeypatch: pytest.MonkeyPatch) -> None:
    # A drain that runs out of budget schedules the rest behind the ready callbacks; the reader callback or the
    # housekeeping may start another meanwhile. There must stay one chain: drains that multiplied (a new one
    # every 20 ms of a flood) starved the tick loop and moved the fused output by centimetres.
    async with flooded_ingest(monkeypatch, 200) as ingest:
        assert ingest._socket is not None
        for _ in range(3):  # three starts, as the reader and the housekeeping would make them
            ingest._drain()
        assert 1 <= ingest.messages <= 30
        counts = []
        async with asyncio.timeout(10):
            while ingest.messages < 200:
                before = ingest.messages
                await asyncio.sleep(0)  # one pass of the loop: each scheduled drain runs once
                counts.append(ingest.messages - before)
                if ingest._drain_again is None:  # the pipe ran dry (ZeroMQ refills it as it reads the TCP stream)
                    await ingest._socket.poll(100)  # what the reader callback waits for
                    ingest._drain()
        assert ingest.messages == 200 and max(counts) <= 10, counts
