"""The hub's own CPU per message and per tick, outside the fusion engine, in one process without sockets.

    .venv/bin/python benchmarks/bench_hub_overhead.py [--ticks 300] [--repeat 5] [--live-seconds 6] [--drain-ends ROUNDS]

bench_latency measures the whole hub through its sockets on a machine that others share; this measures the
hub's own code paths alone, in CPU time (time.process_time), best of --repeat passes, so the figures hold on a
busy machine: per FRAME, Ingest.handle (decode, checks, per-sensor bookkeeping) with the engine's push_frame
timed apart; per tick, the skeleton message (tick_message) and its JSON and msgpack encodings, and the hand-off
to 1, 10 and 100 clients' latest-wins slots. Not included: the socket and event-loop work (receiving, the
WebSocket sends), which bench_latency's hub CPU covers. The frames are bench_latency's (each sensor's own view of one actor on a ring), one per
sensor per tick; the engine (real, fed on an injected clock) is only the source of realistic ticks here.

Live (--live-seconds > 0): a HubService (ingest, engine, tick loop; no HTTP) in this process, fed over loopback
ZeroMQ by bench_latency's simulated nodes (a child process) at 32 sensors x 30 Hz, once per ingest batching gap
(HubConfig.ingest_batch_ms; 0 is a drain per wake-up, as before batching). Per received frame, in this
thread's CPU time: the ingest's drains, and everything the event loop thread did outside the engine's tick
(wake-ups, the loop itself, housekeeping); per tick, the engine's. CPU time, so a loaded machine slows these
figures less than bench_latency's, though a busy CPU's cold caches still cost some.
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing as mp
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


import mocap_hub.ingest  # noqa: E402
from mocap_hub.config import HubConfig  # noqa: E402
from mocap_hub.engine import FusionEngine  # noqa: E402
from mocap_hub.ingest import Ingest  # noqa: E402
from mocap_hub.service import HubService  # noqa: E402
from mocap_hub.ws import SkeletonBroadcaster, encode, tick_message  # noqa: E402
from shared import protocol  # noqa: E402

sys.path.insert(0, str(REPO / "benchmarks"))
from bench_fusion import LOOP_FRAMES  # noqa: E402
from bench_latency import _senders_main, ring_frames  # noqa: E402

PERIOD_NS = 33_333_333


def best_s(step: Callable[[], object], repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        start = time.process_time()
        step()
        best = min(best, time.process_time() - start)
    return best


def scenario(n_sensors: int, n_ticks: int, repeat: int) -> None:
    clock = [0]
    engine = FusionEngine(now_ns=lambda: clock[0])
    ingest = Ingest(engine, now_ns=lambda: clock[0])
    identities = [f"s{i:02d}".encode() for i in range(n_sensors)]
    for identity in identities:
        kind, body = protocol.encode(protocol.Hello(f"node-{identity.decode()}", identity.decode(), "simulated",
                                                    "uniform", "bench", 30.0))
        ingest.handle(identity, kind, body, 0)
    packed = ring_frames(n_sensors)  # each sensor's own view of one actor on a ring, as bench_latency sends

    def frames_of(first_seq: int, ticks: int = n_ticks) -> list[tuple[bytes, bytes, bytes, int]]:
        messages = []
        for k in range(ticks):
            for i, identity in enumerate(identities):
                t_ns = (first_seq + k) * PERIOD_NS + i * PERIOD_NS // n_sensors
                bodies = packed[i][(first_seq + k) % LOOP_FRAMES]
                kind, body = protocol.encode(protocol.Frame(identity.decode(), first_seq + k, t_ns, bodies))
                messages.append((identity, kind, body, t_ns))
        return messages

    # Warm the engine up (persons, calibration), then time fresh frames: every pass gets frames it has not seen,
    # so none is refused as reordered.
    warm_ticks = max(n_ticks, 150)
    for identity, kind, body, t_ns in frames_of(1, warm_ticks):
        clock[0] = t_ns
        ingest.handle(identity, kind, body, t_ns)
        if identity == identities[-1]:
            engine.tick(t_ns)
    tick = engine.tick(clock[0])  # now, before the timed frames below move the engine's buffers on
    passes = [frames_of(1 + warm_ticks + n_ticks * p) for p in range(repeat)]
    n_messages = len(passes[0])

    def handle_pass() -> None:
        for identity, kind, body, t_ns in passes.pop():
            ingest.handle(identity, kind, body, t_ns)

    handle_us = best_s(handle_pass, repeat) / n_messages * 1e6
    fresh = frames_of(1 + warm_ticks + n_ticks * repeat)
    decode_us = best_s(lambda: [protocol.decode([k, b]) for _, k, b, _ in fresh], repeat) / n_messages * 1e6
    decoded = [m for _, kind, body, _ in fresh if isinstance(m := protocol.decode([kind, body]), protocol.Frame)]
    t_push = [clock[0] + PERIOD_NS * (warm_ticks + (repeat + 3) * n_ticks)]

    def push_pass() -> None:
        for frame in decoded:
            t_push[0] += 1000
            engine.push_frame(frame, t_push[0])

    push_us = best_s(push_pass, repeat) / n_messages * 1e6

    message = tick_message(tick, 1)
    with_skeletons = tick_message(tick, 1, with_skeletons=True)
    per_tick_us = {
        "tick_message": best_s(lambda: [tick_message(tick, s) for s in range(100)], repeat) / 100 * 1e6,
        "  with sensor skeletons": best_s(lambda: [tick_message(tick, s, True) for s in range(100)], repeat) / 100 * 1e6,
        "encode json": best_s(lambda: [encode(message, "json") for _ in range(100)], repeat) / 100 * 1e6,
        "encode msgpack": best_s(lambda: [encode(message, "msgpack") for _ in range(100)], repeat) / 100 * 1e6,
        "  json with skeletons": best_s(lambda: [encode(with_skeletons, "json") for _ in range(100)], repeat) / 100 * 1e6,
    }
    for clients in (1, 10, 100):
        broadcaster = SkeletonBroadcaster()
        for _ in range(clients):
            broadcaster.add("json", False)

        def publish_100(broadcaster: SkeletonBroadcaster = broadcaster) -> None:
            for seq in range(100):
                broadcaster.publish(tick, seq)

        per_tick_us[f"publish to {clients} clients (json)"] = best_s(publish_100, repeat) / 100 * 1e6
    json_bytes = len(encode(message, "json"))
    print(f"{n_sensors} sensors, {len(tick.persons)} person(s), skeleton message {json_bytes} B as JSON")
    print(f"  per FRAME: Ingest.handle {handle_us:6.1f} us, of which decode {decode_us:5.1f} us and the engine's "
          f"push_frame {push_us:5.1f} us; the hub's own part {handle_us - push_us:5.1f} us")
    for name, us in per_tick_us.items():
        print(f"  per tick: {name:<28} {us:7.1f} us")
    rate_hz = 30.0
    own_percent = (n_sensors * rate_hz * (handle_us - push_us) + rate_hz * per_tick_us["publish to 1 clients (json)"]
                   ) / 1e4
    print(f"  at {n_sensors} x {rate_hz:g} Hz, one JSON client: {own_percent:.1f} % of a core in these paths "
          f"(plus receiving and the event loop, see bench_latency)")


async def live_scenario(n_sensors: int, rate_hz: float, seconds: float, warmup_s: float,
                        gap_ns: int) -> dict[str, float]:
    """HubService fed by simulated nodes over loopback; CPU per frame and per tick over `seconds`."""
    hub = HubService(HubConfig(zmq_endpoint="tcp://127.0.0.1:0", lost_after_s=5.0, ingest_batch_ms=gap_ns / 1e6))
    await hub.start()
    stop, sent = mp.Event(), mp.Value("q", 0)
    senders = mp.Process(target=_senders_main, args=(hub.ingest.endpoint, n_sensors, rate_hz, "v", stop, sent))
    senders.start()
    wakeups = [0]
    on_readable = hub.ingest._on_readable

    def counted() -> None:
        wakeups[0] += 1
        on_readable()

    hub.ingest._on_readable = counted  # type: ignore[method-assign]
    try:
        await asyncio.sleep(warmup_s)
        if hub.ingest._watching:  # the callback registered before the counter was in place
            hub.ingest._watch(False)
            hub.ingest._watch(True)
        before = (time.thread_time_ns(), hub.ingest.cpu_ns, hub.engine_cpu_ns, hub.fanout_cpu_ns,
                  hub.ingest.messages, hub.seq, wakeups[0])
        await asyncio.sleep(seconds)
        after = (time.thread_time_ns(), hub.ingest.cpu_ns, hub.engine_cpu_ns, hub.fanout_cpu_ns,
                 hub.ingest.messages, hub.seq, wakeups[0])
    finally:
        stop.set()
        await asyncio.to_thread(senders.join, 20)
        await hub.stop()
    thread_ns, ingest_ns, engine_ns, fanout_ns, messages, ticks, wakes = (b - a for a, b in zip(before, after, strict=True))
    messages, ticks = max(messages, 1), max(ticks, 1)
    return {
        "gap_ms": gap_ns / 1e6, "messages": messages, "ticks": ticks, "wakeups": wakes,
        "ingest_us_per_message": ingest_ns / messages / 1e3,
        "loop_outside_engine_us_per_message": (thread_ns - engine_ns - fanout_ns) / messages / 1e3,
        "engine_us_per_tick": engine_ns / ticks / 1e3,
        "thread_cpu_percent": 100.0 * thread_ns / (seconds * 1e9),
        "outside_engine_percent": 100.0 * (thread_ns - engine_ns) / (seconds * 1e9),
    }


def live(seconds: float, gaps_ms: list[float]) -> None:
    print(f"live: HubService fed by 32 simulated sensors x 30 Hz over loopback, {seconds:g} s per batching gap "
          "(thread CPU time of the hub's event loop)")
    for gap_ms in gaps_ms:
        row = asyncio.run(live_scenario(32, 30.0, seconds, 3.0, round(gap_ms * 1e6)))
        print(f"  gap {row['gap_ms']:3.1f} ms: {row['messages']} messages, {row['wakeups']} wake-ups, "
              f"{row['ticks']} ticks; per message: ingest drains {row['ingest_us_per_message']:6.1f} us, "
              f"all the loop did outside the engine's tick and fan-out {row['loop_outside_engine_us_per_message']:6.1f} "
              f"us; engine tick {row['engine_us_per_tick']:6.0f} us; thread CPU {row['thread_cpu_percent']:5.1f} % "
              f"of a core, outside the engine's tick {row['outside_engine_percent']:5.1f} %")


def _drain_ends_sender(endpoint: str, stop: Any) -> None:
    """32 DEALERs sending a 380-byte FRAME-sized message in turn, about 960 a second (32 sensors x 30 Hz)."""
    import zmq

    ctx = zmq.Context()
    dealers = []
    for i in range(32):
        dealer = ctx.socket(zmq.DEALER)
        dealer.setsockopt(zmq.IDENTITY, b"s%02d" % i)
        dealer.setsockopt(zmq.LINGER, 0)
        dealer.connect(endpoint)
        dealers.append(dealer)
    body = os.urandom(380)
    next_s, k = time.monotonic(), 0
    while not stop.is_set():
        dealers[k % 32].send_multipart([b"FRAME", body])
        k += 1
        next_s += 1.0 / 960
        if next_s > time.monotonic():
            time.sleep(next_s - time.monotonic())
    ctx.destroy(linger=0)


def drain_ends(rounds: int, seconds: float) -> None:
    """Receiver CPU per drain, drains 2 ms apart (the batching gap) taking what came: ending on a receive that
    fails with zmq.Again, or on the socket's EVENTS without POLLIN (Ingest._drain's first chunk). Alternating
    rounds; this thread's CPU (getrusage), which includes the wait between drains (one sleep each)."""
    import resource

    import zmq

    ctx = zmq.Context()
    router = ctx.socket(zmq.ROUTER)
    router.setsockopt(zmq.LINGER, 0)
    port = router.bind_to_random_port("tcp://127.0.0.1")
    stop = mp.Event()
    sender = mp.Process(target=_drain_ends_sender, args=(f"tcp://127.0.0.1:{port}", stop))
    sender.start()

    def until_again() -> int:
        n = 0
        while True:
            try:
                router.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                return n
            n += 1

    def until_events() -> int:
        n = 0
        while int(router.getsockopt(zmq.EVENTS)) & zmq.POLLIN:
            router.recv_multipart(zmq.NOBLOCK)
            n += 1
        return n

    def cpu_s() -> float:
        usage = resource.getrusage(resource.RUSAGE_THREAD)
        return usage.ru_utime + usage.ru_stime

    time.sleep(1.0)  # the connections up
    results: dict[str, list[float]] = {"Again": [], "EVENTS": []}
    try:
        for _ in range(rounds):
            for name, drain in (("Again", until_again), ("EVENTS", until_events)):
                cpu0, start, drains, messages = cpu_s(), time.monotonic(), 0, 0
                while time.monotonic() - start < seconds:
                    time.sleep(0.002)
                    messages += drain()
                    drains += 1
                results[name].append((cpu_s() - cpu0) / drains * 1e6)
                print(f"  ending on {name:6}: {results[name][-1]:6.1f} us CPU a drain ({messages / drains:.1f} "
                      f"messages a drain, load {os.getloadavg()[0]:.1f})")
    finally:
        stop.set()
        sender.join(10)
        ctx.destroy(linger=0)
    for name, values in results.items():
        print(f"  {name:6}: min {min(values):.1f}, median {sorted(values)[len(values) // 2]:.1f} us CPU a drain")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ticks", type=int, default=150, help="ticks of frames per timed pass (default 150)")
    parser.add_argument("--repeat", type=int, default=5, help="timed passes, best kept (default 5)")
    parser.add_argument("--live-seconds", type=float, default=6.0,
                        help="seconds per live run through real sockets (0: skip the live runs)")
    parser.add_argument("--gaps-ms", type=float, nargs="+", default=[0.0, mocap_hub.ingest.MIN_DRAIN_GAP_NS / 1e6],
                        help="ingest batching gaps to run live (0: a drain per wake-up)")
    parser.add_argument("--drain-ends", type=int, default=0, metavar="ROUNDS",
                        help="only compare a drain ending on zmq.Again with one ending on EVENTS, ROUNDS pairs of 3 s")
    args = parser.parse_args()
    if args.drain_ends:
        print("drain ends: a ROUTER fed ~960 messages a second by 32 DEALERs (another process), drained every 2 ms")
        drain_ends(args.drain_ends, 3.0)
        return 0
    for n_sensors in (3, 32):
        scenario(n_sensors, args.ticks, args.repeat)
    if args.live_seconds > 0:
        live(args.live_seconds, args.gaps_ms)
    return 0


if __name__ == "__main__":
    sys.exit(main())
