"""Node agent cost at 30 Hz: CPU as a percentage of one core, and bytes per FRAME on the wire.

    .venv/bin/python benchmarks/bench_node.py [--source SPEC] [--seconds 10] [--warmup 2]

The agent runs in this process (source, pipeline, encoding, ZeroMQ I/O thread: everything a node host pays for),
streaming to a hub stand-in in a child process that acks HELLO, pings the clock twice a second and measures each
FRAME's size. CPU is os.times() user + system over a `--seconds` window after `--warmup`, so interpreter start-up
and imports are not counted. Targets (issue 4): at most 5 % of a core and 400 bytes for a one-body frame.
Then, per thread (Linux /proc): CPU split into user and system, and wake-ups (voluntary context switches) per
frame, so a change can be told apart as less work or fewer wake-ups. A second figure times the pipeline and
encoding alone per frame (hot, in a loop: on a loaded host the same work costs about twice that at 30 Hz).
The machine is shared: compare runs made at the same time, not across hours.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
import zmq  # noqa: E402

from mocap_node.agent import NodeAgent  # noqa: E402
from mocap_node.config import NodeConfig  # noqa: E402
from mocap_node.pipeline import SensorPipeline  # noqa: E402
from mocap_node.sources.base import BodyObservation, PacedSource, SensorFrame, SkeletonSource  # noqa: E402
from shared import protocol  # noqa: E402
from shared.topology import KINECT_V1, JointStatus  # noqa: E402

DEFAULT_SOURCE = "sim:arc3/1?preset=typical&seed=1"
CPU_TARGET_PERCENT = 5.0
BYTES_TARGET = 400


def serve_hub(port: int, seconds: float) -> None:
    """The hub stand-in: runs `seconds`, then prints one JSON line of what it saw."""
    with zmq.Context() as ctx, ctx.socket(zmq.ROUTER) as router:
        router.linger = 0
        router.bind(f"tcp://127.0.0.1:{port}")
        print("ready", flush=True)
        sizes: dict[int, list[int]] = {}
        known: set[bytes] = set()
        ping_id, next_ping = 0, time.monotonic()
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            if time.monotonic() >= next_ping:
                next_ping += 0.5
                for identity in known:
                    ping_id += 1
                    ping = protocol.ClockPing(ping_id=ping_id, t_hub_send_ns=time.time_ns())
                    router.send_multipart([identity, *protocol.encode(ping)])
            if not router.poll(timeout=50):
                continue
            identity, *frames = router.recv_multipart()
            message = protocol.decode(frames)
            if isinstance(message, protocol.Hello):
                known.add(identity)
                router.send_multipart([identity, *protocol.encode(protocol.Config(settings={}))])
            elif isinstance(message, protocol.Frame):
                sizes.setdefault(len(message.bodies), []).append(sum(len(f) for f in frames))
        print(json.dumps({"sizes": {str(k): v for k, v in sizes.items()}}), flush=True)


@dataclass(frozen=True)
class ThreadUse:
    """One thread's CPU time so far (s, user and system) and context switches, from /proc (Linux only)."""

    name: str
    user_s: float
    system_s: float
    wakeups: int  # voluntary context switches: each one a sleep and a wake-up
    preempted: int  # involuntary context switches


def thread_use() -> dict[int, ThreadUse]:
    """Every thread of this process by id; empty where /proc is not there."""
    tick = os.sysconf("SC_CLK_TCK")
    threads = {}
    try:
        tids = os.listdir("/proc/self/task")
    except FileNotFoundError:
        return {}
    for tid in tids:
        try:
            stat = Path(f"/proc/self/task/{tid}/stat").read_text()
            status = Path(f"/proc/self/task/{tid}/status").read_text()
        except FileNotFoundError:  # the thread ended meanwhile
            continue
        name = "event loop" if int(tid) == os.getpid() else stat[stat.index("(") + 1 : stat.rindex(")")]
        fields = stat[stat.rindex(")") + 2 :].split()  # utime and stime are fields 14 and 15 of proc(5) stat
        counts = dict(line.split(":\t") for line in status.splitlines() if "ctxt_switches" in line)
        threads[int(tid)] = ThreadUse(
            name,
            int(fields[11]) / tick,
            int(fields[12]) / tick,
            int(counts["voluntary_ctxt_switches"]),
            int(counts["nonvoluntary_ctxt_switches"]),
        )
    return threads


def thread_figures(
    before: dict[int, ThreadUse], after: dict[int, ThreadUse], window_s: float, frames: int
) -> list[str]:
    """Per thread name: CPU % of a core (user + system) and wake-ups per frame over the window."""
    rows: dict[str, list[float]] = {}
    for tid, end in after.items():
        start = before.get(tid, ThreadUse(end.name, 0.0, 0.0, 0, 0))
        row = rows.setdefault(end.name, [0.0] * 5)
        row[0] += 1
        row[1] += end.user_s - start.user_s
        row[2] += end.system_s - start.system_s
        row[3] += end.wakeups - start.wakeups
        row[4] += end.preempted - start.preempted
    per = max(frames, 1)
    return [
        f"    {name:<12} x{int(n)}: CPU {100 * (user_s + system_s) / window_s:5.2f} %"
        f" ({100 * user_s / window_s:.2f} user + {100 * system_s / window_s:.2f} system),"
        f" wake-ups {wakeups / per:.2f} per frame (+{preempted / per:.2f} preempted)"
        for name, (n, user_s, system_s, wakeups, preempted) in sorted(rows.items(), key=lambda kv: -kv[1][3])
    ]


def open_bench_source(spec: str) -> tuple[SkeletonSource, str]:
    from mocap_node.sources.registry import open_source

    return open_source(spec), spec


async def measure_agent(spec: str, port: int, warmup_s: float, seconds: float) -> dict[str, float | str]:
    source, used = open_bench_source(spec)
    config = NodeConfig(source=spec, hub=f"tcp://127.0.0.1:{port}", status_interval_s=3600.0)
    agent = NodeAgent(config, source)
    stop = asyncio.Event()
    task = asyncio.create_task(agent.run(stop))
    await asyncio.sleep(warmup_s)
    read0, sent0 = agent.counters.frames_read, agent.counters.frames_sent
    threads0, cpu0, wall0 = thread_use(), os.times(), time.monotonic()
    await asyncio.sleep(seconds)
    cpu1, wall1, threads1 = os.times(), time.monotonic(), thread_use()
    read1, sent1 = agent.counters.frames_read, agent.counters.frames_sent
    stop.set()
    await task
    busy_s = (cpu1.user - cpu0.user) + (cpu1.system - cpu0.system)
    return {
        "source": used,
        "window_s": wall1 - wall0,
        "cpu_percent": 100.0 * busy_s / (wall1 - wall0),
        "read_hz": (read1 - read0) / (wall1 - wall0),
        "sent_hz": (sent1 - sent0) / (wall1 - wall0),
        "dropped": agent.counters.frames_dropped,
        "threads": "\n".join(thread_figures(threads0, threads1, wall1 - wall0, read1 - read0)),
    }


async def measure_source_alone(spec: str, warmup_s: float, seconds: float) -> float:
    """CPU percent of the source on its own (frames discarded), consumed as the agent consumes it (pushed from
    timers for a PacedSource, else iterated): what the node pays before its pipeline."""
    source, _ = open_bench_source(spec)

    async def iterate() -> None:
        async for _ in source:
            pass

    consume = source.deliver(lambda frame: None) if isinstance(source, PacedSource) else iterate()
    task = asyncio.create_task(consume)
    await asyncio.sleep(warmup_s)
    cpu0, wall0 = os.times(), time.monotonic()
    await asyncio.sleep(seconds)
    cpu1, wall1 = os.times(), time.monotonic()
    await source.aclose()
    task.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await task
    return 100.0 * ((cpu1.user - cpu0.user) + (cpu1.system - cpu0.system)) / (wall1 - wall0)


def time_pipeline(n: int = 2000) -> float:
    """Microseconds per frame for the pipeline (to uniform, statuses, pack) plus protocol.encode, one body."""
    rng = np.random.default_rng(9)
    joints = np.array([0.0, 1.0, 2.5]) + rng.normal(0.0, 0.3, (20, 3))
    status = np.full(20, JointStatus.TRACKED, dtype=np.int8)
    pipeline = SensorPipeline("bench-1", KINECT_V1)
    frames = [SensorFrame("bench-1", i, (BodyObservation(0, joints, status),)) for i in range(n)]
    start = time.perf_counter()
    for frame in frames:
        protocol.encode(pipeline.process(frame))
    return (time.perf_counter() - start) / n * 1e6


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--source", default=DEFAULT_SOURCE, help=f"source spec (default {DEFAULT_SOURCE})")
    parser.add_argument("--seconds", type=float, default=10.0, help="measurement window, s (default 10)")
    parser.add_argument("--warmup", type=float, default=2.0, help="seconds before measuring (default 2)")
    parser.add_argument("--serve-hub", type=int, metavar="PORT", help=argparse.SUPPRESS)
    parser.add_argument("--hub-seconds", type=float, default=0.0, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.serve_hub:
        serve_hub(args.serve_hub, args.hub_seconds)
        return 0

    with zmq.Context() as ctx, ctx.socket(zmq.ROUTER) as probe:
        port = probe.bind_to_random_port("tcp://127.0.0.1")
    hub = subprocess.Popen(
        [sys.executable, __file__, "--serve-hub", str(port), "--hub-seconds", str(args.warmup + args.seconds + 3)],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert hub.stdout is not None
        if hub.stdout.readline().strip() != "ready":
            raise RuntimeError("the hub stand-in did not start")
        figures = asyncio.run(measure_agent(args.source, port, args.warmup, args.seconds))
        report = json.loads(hub.stdout.readline())
    finally:
        hub.kill()
        hub.wait()
    source_cpu = asyncio.run(measure_source_alone(args.source, args.warmup, args.seconds))
    per_frame_us = time_pipeline()
    one_body = report["sizes"].get("1", [])
    print(f"node agent, source: {figures['source']}")
    if hasattr(os, "getloadavg"):  # the machine is shared: say how busy it was
        print("  load average after the run: {:.2f}, {:.2f}, {:.2f} (1, 5, 15 min)".format(*os.getloadavg()))
    print(
        f"  window {figures['window_s']:.1f} s: read {figures['read_hz']:.1f} Hz, sent {figures['sent_hz']:.1f} Hz,"
        f" dropped {figures['dropped']}"
    )
    cpu = float(figures["cpu_percent"])
    print(
        f"  CPU: {cpu:.2f} % of one core (target <= {CPU_TARGET_PERCENT:.0f} %)"
        f" {'OK' if cpu <= CPU_TARGET_PERCENT else 'OVER'}"
    )
    print(
        f"  of which the source alone: {source_cpu:.2f} %; the node's own work (pipeline, encoding, asyncio,"
        f" ZeroMQ): {cpu - source_cpu:.2f} %"
    )
    if figures["threads"]:
        print("  by thread (CPU from /proc ticks; a wake-up is a voluntary context switch):")
        print(figures["threads"])
    if one_body:
        worst = max(one_body)
        over = sum(size > BYTES_TARGET for size in one_body)
        print(
            f"  one-body FRAME: mean {statistics.mean(one_body):.0f} B, max {worst} B over {len(one_body)} frames,"
            f" {over} above {BYTES_TARGET} B"
            f" (target <= {BYTES_TARGET} B) {'OK' if worst <= BYTES_TARGET else 'OVER'}"
        )
    for bodies, sizes in sorted(report["sizes"].items()):
        if bodies != "1":
            print(f"  {bodies}-body FRAME: mean {statistics.mean(sizes):.0f} B over {len(sizes)} frames")
    print(
        f"  pipeline + encode alone: {per_frame_us:.0f} us per one-body frame"
        f" ({per_frame_us * 30 / 1e4:.2f} % of a core at 30 Hz)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
