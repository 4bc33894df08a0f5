"""Ingest drains in batches (MIN_DRAIN_GAP_NS) without losing a wake-up of ZeroMQ's edge-triggered descriptor, and
without stretching a clock pong's round trip."""

from __future__ import annotations

import asyncio
import time

import pytest
import zmq
from test_ingest import live_ingest

from mocap_hub.config import HubConfig, load_config
from mocap_hub.ingest import Ingest
from mocap_hub.service import HubService
from shared import protocol
from shared.errors import ConfigError


async def _until_deferred(ingest: Ingest, timeout_s: float = 5.0) -> None:
    """Until the reader callback has seen the socket readable and put the drain off."""
    async with asyncio.timeout(timeout_s):
        while ingest._drain_again is None:
            await asyncio.sleep(0.001)  # ok-sleep: polls ingest's own state, under a timeout


async def _until_watching(ingest: Ingest, timeout_s: float = 5.0) -> None:
    """Until a drain has found the socket empty and turned the reader callback back on."""
    async with asyncio.timeout(timeout_s):
        while not (ingest._watching and ingest._drain_again is None):
            await asyncio.sleep(0.001)  # ok-sleep: polls ingest's own state, under a timeout


async def test_a_message_close_behind_a_drain_waits_for_the_batch_and_drain_now_takes_it(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("mocap_hub.ingest.HOUSEKEEPING_PERIOD_NS", 60_000_000_000)  # no pings, no look-agains
    async with live_ingest() as live:
        node = live.node("k1")
        await node.join()
        await _until_watching(live.ingest)  # the look after the join's drain found nothing: the reader is on
        monkeypatch.setattr("mocap_hub.ingest.MIN_DRAIN_GAP_NS", 5_000_000_000)  # from the join's drain on
        before = live.ingest.messages
        await node.send(protocol.Heartbeat("k1", 1, frames_dropped=4))
        await _until_deferred(live.ingest)  # the reader saw it and put the drain off to the gap's end
        # Within the gap: the message waits, and the reader is off (a readable descriptor would fire every pass).
        assert live.ingest.messages == before and not live.ingest._watching
        live.ingest.drain_now()  # what the tick loop does right before a tick
        assert live.ingest.messages == before + 1
        assert live.ingest.sensors["k1"].node_frames_dropped == 4
        # It took a message: the next look is at the gap's end, with the reader still off; a drain that finds
        # nothing (here drain_now again, or that look) turns the reader back on.
        assert live.ingest._drain_again is not None and not live.ingest._watching
        live.ingest.drain_now()
        assert live.ingest.messages == before + 1
        assert live.ingest._drain_again is None and live.ingest._watching


async def test_a_deferred_batch_is_drained_when_its_time_comes(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("mocap_hub.ingest.HOUSEKEEPING_PERIOD_NS", 60_000_000_000)
    async with live_ingest() as live:
        node = live.node("k1")
        await node.join()
        monkeypatch.setattr("mocap_hub.ingest.MIN_DRAIN_GAP_NS", 300_000_000)
        for seq in range(1, 4):
            await node.send(protocol.Heartbeat("k1", seq, frames_dropped=seq))
        # Nothing but the scheduled drain can take them (the housekeeping sleeps for a minute). It took messages,
        # so it looks again at the gap's end, the reader off; a message meanwhile waits for that look.
        await live.until(lambda: live.ingest.sensors["k1"].node_frames_dropped == 3)
        assert live.ingest._drain_again is not None and not live.ingest._watching
        await node.send(protocol.Heartbeat("k1", 4, frames_dropped=5))
        await live.until(lambda: live.ingest.sensors["k1"].node_frames_dropped == 5)
        # The look after that one finds nothing and turns the reader back on, and later messages wake it.
        await _until_watching(live.ingest)
        await node.send(protocol.Heartbeat("k1", 5, frames_dropped=9))
        await live.until(lambda: live.ingest.sensors["k1"].node_frames_dropped == 9)


async def test_a_pong_is_drained_at_once_while_pongs_are_due(monkeypatch: pytest.MonkeyPatch) -> None:
    # A batching gap of 10 s: a pong that waited for it would arrive with a 10 s round trip (or time out here).
    async with live_ingest() as live:
        node = live.node("k1")
        await node.join()
        monkeypatch.setattr("mocap_hub.ingest.MIN_DRAIN_GAP_NS", 10_000_000_000)
        ping = await node.recv_until(protocol.ClockPing)
        t_sent_ns = time.monotonic_ns()
        await node.pong(ping)
        await live.until(lambda: live.ingest.sensors["k1"].pongs == 1, timeout_s=5)
        round_trip_ns = live.ingest.sensors["k1"].last_round_trip_ns
        assert round_trip_ns is not None and round_trip_ns <= time.monotonic_ns() - ping.t_hub_send_ns
        assert time.monotonic_ns() - t_sent_ns < 5_000_000_000


async def test_messages_that_arrive_around_a_command_are_drained_without_the_housekeeping(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A command sent from another task may take in the descriptor's edge (found in review): ingest looks again."""
    monkeypatch.setattr("mocap_hub.ingest.HOUSEKEEPING_PERIOD_NS", 60_000_000_000)
    async with live_ingest() as live:
        node = live.node("k1")
        await node.join()
        raw = live.ingest._raw
        assert raw is not None
        before = live.ingest.messages
        await node.send(protocol.Heartbeat("k1", 1, frames_dropped=3))
        # Without yielding to the loop (whose reader would drain it): wait until the heartbeat is in the hub's
        # pipe. Reading EVENTS takes in the descriptor's edge, as a send's command processing does.
        deadline_s = time.monotonic() + 5
        while not int(raw.getsockopt(zmq.EVENTS)) & zmq.POLLIN:
            assert time.monotonic() < deadline_s
        assert live.ingest.messages == before
        assert live.ingest.send_command("k1", protocol.CommandName.PAUSE)
        await live.until(lambda: live.ingest.sensors["k1"].node_frames_dropped == 3, timeout_s=2)



def test_the_hub_setting_sets_the_gap() -> None:
    """HubConfig.ingest_batch_ms (here from the environment) reaches ingest; out of range is a ConfigError."""
    config = load_config(config_path=None, environ={"MOCAP_HUB_ZMQ_ENDPOINT": "tcp://127.0.0.1:0",
                                                    "MOCAP_HUB_INGEST_BATCH_MS": "7.5"})
    assert config.ingest_batch_ms == 7.5
    assert HubService(config).ingest._min_drain_gap_ns == 7_500_000
    assert HubService(HubConfig()).ingest._min_drain_gap_ns is None  # the module default, 2 ms
    with pytest.raises(ConfigError, match="ingest_batch_ms"):
        HubConfig(ingest_batch_ms=25.0)


async def test_frames_wait_for_a_batch_and_reach_the_engine_in_the_order_and_with_the_stamps_they_came(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """FRAMEs wait (HANDLE_BATCH) and other messages do not, yet the engine gets every call in receive order: 60
    frames with a clock pong after every 7th, their receive stamps in order and each before the frame was handled;
    every frame taken, none left waiting once the socket is quiet (no housekeeping, no tick here)."""
    monkeypatch.setattr("mocap_hub.ingest.HOUSEKEEPING_PERIOD_NS", 60_000_000_000)  # no pings of the hub's own
    async with live_ingest() as live:
        node = live.node("k1")
        await node.join()
        calls: list[tuple[str, int, int, int]] = []  # (what, seq or t1, t_hub_recv_ns, handled at)
        push_frame, clock_sample = live.engine.push_frame, live.engine.clock_sample

        def pushed(frame: protocol.Frame, t_hub_recv_ns: int) -> None:
            calls.append(("frame", frame.seq, t_hub_recv_ns, time.monotonic_ns()))
            push_frame(frame, t_hub_recv_ns)

        def sampled(sensor_id: str, t1: int, t2: int, t3: int, t4: int) -> None:
            calls.append(("pong", t1, t4, time.monotonic_ns()))
            clock_sample(sensor_id, t1, t2, t3, t4)

        monkeypatch.setattr(live.engine, "push_frame", pushed)
        monkeypatch.setattr(live.engine, "clock_sample", sampled)
        sent: list[tuple[str, int]] = []
        for seq in range(1, 61):
            await node.send(protocol.Frame("k1", seq, 1_000_000 * seq))
            sent.append(("frame", seq))
            if seq % 7 == 0:
                t1 = time.monotonic_ns()
                await node.send(protocol.ClockPong("k1", seq, t1, t1 + 1000, t1 + 2000))
                sent.append(("pong", t1))
        await live.until(lambda: len(calls) == len(sent))
        assert [(what, key) for what, key, _, _ in calls] == sent
        stamps = [t for _, _, t, _ in calls]
        assert stamps == sorted(stamps) and all(t <= handled for _, _, t, handled in calls)
        assert live.ingest.sensors["k1"].frames == 60 and not live.ingest._waiting
