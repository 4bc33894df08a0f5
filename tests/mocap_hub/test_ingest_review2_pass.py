"""Under a flood, one drain batch per loop pass: the reader and the housekeeping add none while one is scheduled
(found in review: they cancelled it and drained again, two or three batches a pass)."""

from __future__ import annotations

import asyncio

import pytest
import zmq
import zmq.asyncio

from mocap_hub.engine import FusionEngine
from mocap_hub.ingest import Ingest
from shared import protocol


async def test_a_second_start_while_a_drain_is_scheduled_drains_nothing(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("mocap_hub.ingest.MAX_DRAIN_BATCH", 10)
    ctx = zmq.asyncio.Context()
    ingest = Ingest(FusionEngine())
    node = ctx.socket(zmq.DEALER)
    try:
        endpoint = ingest.bind(ctx, "tcp://127.0.0.1:0")
        node.setsockopt(zmq.IDENTITY, b"k1")
        node.setsockopt(zmq.LINGER, 0)
        node.connect(endpoint)
        for seq in range(100):
            await node.send_multipart(protocol.encode(protocol.Heartbeat("k1", seq)))
        assert ingest._raw is not None
        async with asyncio.timeout(5):  # a full batch is in the hub's pipe
            while True:
                await asyncio.sleep(0.01)
                if int(ingest._raw.getsockopt(zmq.EVENTS)) & zmq.POLLIN:
                    break
        ingest._drain()
        assert ingest._drain_again is not None and ingest.messages == 10
        ingest._drain()  # the reader callback and the housekeeping, in the same loop pass
        ingest._drain()
        assert ingest.messages == 10
        await asyncio.sleep(0)  # the scheduled drain runs: one more batch
        assert ingest.messages == 20
    finally:
        if ingest._drain_again is not None:
            ingest._drain_again.cancel()
        node.close(linger=0)
        ingest.close()
        ctx.destroy(linger=0)
