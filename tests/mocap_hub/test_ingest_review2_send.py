"""A command sent from another task does not leave arrived messages waiting for the housekeeping: the send may
take in the descriptor's edge, so ingest looks again (found in review)."""

from __future__ import annotations

import asyncio
import contextlib
import time

import pytest
import zmq
import zmq.asyncio
from hub_fixtures import ScriptedNode

from mocap_hub.engine import FusionEngine
from mocap_hub.ingest import Ingest
from shared import protocol


async def test_messages_that_arrive_around_a_command_are_drained_without_the_housekeeping(
        monkeypatch: pytest.MonkeyPatch) -> None:
    ctx = zmq.asyncio.Context()
    ingest = Ingest(FusionEngine())
    endpoint = ingest.bind(ctx, "tcp://127.0.0.1:0")
    node = ScriptedNode(ctx, endpoint, "k1")
    task = asyncio.create_task(ingest.run())
    try:
        await node.join()
        monkeypatch.setattr("mocap_hub.ingest.HOUSEKEEPING_PERIOD_NS", 60_000_000_000)
        await asyncio.sleep(0.05)  # the housekeeping now sleeps for a minute
        assert ingest._raw is not None
        before = ingest.messages
        await node.send(protocol.Heartbeat("k1", 1, frames_dropped=3))
        # Without yielding to the loop (whose reader would drain it): wait until the heartbeat is in the hub's
        # pipe. Reading EVENTS takes in the descriptor's edge, as a send's command processing does.
        deadline_s = time.monotonic() + 5
        while not int(ingest._raw.getsockopt(zmq.EVENTS)) & zmq.POLLIN:
            assert time.monotonic() < deadline_s
        assert ingest.messages == before
        assert ingest.send_command("k1", protocol.CommandName.PAUSE)
        async with asyncio.timeout(2):
            while ingest.sensors["k1"].node_frames_dropped != 3:
                await asyncio.sleep(0.005)
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        node.close()
        ingest.close()
        ctx.destroy(linger=0)
