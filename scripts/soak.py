"""Soak run: a real hub, 32 simulated sensors and 50 WebSocket clients on loopback for N minutes (issue 5).

    .venv/bin/python scripts/soak.py --minutes 10          # the issue's run; --minutes 3 for a quick one

Not a test (CI's default run does not start it); bounded in time, loopback only. The sensors are real node agents
(mocap_node.agent, simulated source, a 32-sensor ring written to a temporary rig file) run in one "node farm"
process, so 32 Python processes do not swamp a small machine; each agent has its own DEALER socket and speaks
the protocol exactly as a node process does. Half the clients take JSON, half msgpack.

Prints, after a warm-up (60 s by default; memory grows through it, as sensors, clients and the calibration's history
arrive, then stays flat): the hub's memory growth from the baseline at the warm-up's end (RSS, target < 10%) and,
raw, from the hub's start, output ticks missed (the hub's tick
overruns, and ticks a client never saw, target < 0.1%), latency from the tick's time to a client receiving it
(p50/p99, same host so the monotonic clocks agree), and the CPU use of the hub and of the node farms.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import msgpack
import numpy as np
import websockets

REPO = Path(__file__).resolve().parents[1]
#: One farm process for all sensors, each source opened before any agent starts, so that every sensor says HELLO
#: before the first body arrives: FusionEngine's first-reference choice fails on every tick when a sensor joins
#: during its settle window (reported; until fixed the soak avoids it rather than measure a hub that emits nothing).
SENSORS_PER_FARM = 32
CLK_TCK = os.sysconf("SC_CLK_TCK")
PAGE_BYTES = os.sysconf("SC_PAGE_SIZE")


def ring_rig(n_sensors: int) -> str:
    """A TOML rig of n Kinect v2 on two rings around the room's centre, looking at it."""
    lines = ['name = "soak"', f'description = "{n_sensors} Kinect v2 around the room (soak)"', 'model = "kinect_v2"']
    for k in range(n_sensors):
        angle = 2 * math.pi * k / n_sensors
        radius_m, height_m = (3.0, 1.0) if k % 2 == 0 else (3.5, 1.8)
        lines += ["", "[[sensors]]", f'id = "s{k + 1:02d}"',
                  f"position_m = [{radius_m * math.sin(angle):.3f}, {height_m}, {radius_m * math.cos(angle):.3f}]",
                  "look_at_m = [0.0, 1.0, 0.0]"]
    return "\n".join(lines) + "\n"


# --- a node farm: several agents in one process ----------------------------------------------------------------
async def run_farm(hub: str, specs: list[str]) -> None:
    from mocap_node.agent import run_node
    from mocap_node.config import NodeConfig
    from mocap_node.sources.registry import open_source

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    sources = [open_source(spec) for spec in specs]
    tasks = [asyncio.create_task(run_node(NodeConfig(source=spec, hub=hub, node_id=f"farm{os.getpid()}",
                                                     log_level="WARNING"), source, handle_signals=False))
             for spec, source in zip(specs, sources, strict=True)]
    await stop.wait()
    for task in tasks:
        task.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)


def connected_ids(sensors: list[dict[str, Any]]) -> int:
    return sum(bool(s["connected"]) for s in sensors)


# --- measuring ----------------------------------------------------------------------------------------------
def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime + stime


def runqueue_wait_s(pid: int) -> float:
    """Time the process's main thread (the hub's event loop) spent runnable but waiting for a CPU, since it
    started (/proc/PID/schedstat): on a shared machine, the part of any lateness that is not the hub's own doing."""
    return int(Path(f"/proc/{pid}/schedstat").read_text().split()[1]) / 1e9


def rss_bytes(pid: int) -> int:
    return int(Path(f"/proc/{pid}/statm").read_text().split()[1]) * PAGE_BYTES


TICK_HEAD_JSON = re.compile(rb'"seq":(\d+),"t_tick_ns":(\d+)')


def tick_head(raw: str | bytes) -> tuple[int, int] | None:
    """(seq, t_tick_ns) of a skeleton message, read from its head only: 50 clients in this one process would
    otherwise spend more time parsing whole messages than the hub spends making them, and measure themselves."""
    if isinstance(raw, str):
        match = TICK_HEAD_JSON.search(raw[:160].encode())
        return None if match is None else (int(match.group(1)), int(match.group(2)))
    unpacker = msgpack.Unpacker(raw=False)
    unpacker.feed(raw)
    fields: dict[str, Any] = {}
    for _ in range(unpacker.read_map_header()):
        key = unpacker.unpack()
        fields[key] = unpacker.unpack()
        if "t_tick_ns" in fields:
            break
    if fields.get("type") != "skeleton":
        return None
    return int(fields["seq"]), int(fields["t_tick_ns"])


class Client:
    """One WebSocket client: counts what it receives and how late."""

    def __init__(self, url: str, format: str, compression: str | None) -> None:
        self.url, self.format, self.compression = f"{url}/ws/skeleton?format={format}", format, compression
        self.latency_ms: list[float] = []
        self.first_seq: int | None = None
        self.last_seq: int | None = None
        self.received = 0
        self.measuring = False

    async def run(self) -> None:
        async with websockets.connect(self.url, max_size=None, ping_interval=None,
                                      compression=self.compression) as ws:
            async for raw in ws:
                now_ns = time.monotonic_ns()
                head = tick_head(raw)
                if head is None or not self.measuring:
                    continue
                seq, t_tick_ns = head
                self.latency_ms.append((now_ns - t_tick_ns) / 1e6)
                self.first_seq = seq if self.first_seq is None else self.first_seq
                self.last_seq = seq
                self.received += 1


async def soak(args: argparse.Namespace) -> int:
    processes: list[subprocess.Popen[bytes]] = []
    with tempfile.TemporaryDirectory(prefix="mocap-soak-") as tmp:
        rig = Path(tmp) / "soak.toml"
        rig.write_text(ring_rig(args.sensors))
        ports = Path(tmp) / "ports.json"
        log = open(Path(tmp) / "hub.log", "wb")  # noqa: SIM115 - kept open for the child's lifetime
        try:
            hub = subprocess.Popen([sys.executable, "-m", "mocap_hub", "serve", "--zmq-endpoint", "tcp://127.0.0.1:0",
                                    "--http-port", "0", "--recordings-dir", str(Path(tmp) / "rec"),
                                    "--ports-file", str(ports), "--log-level", "warning"],
                                   cwd=REPO, stdout=subprocess.DEVNULL, stderr=log)
            processes.append(hub)
            deadline = time.monotonic() + 30
            while not ports.is_file():
                if hub.poll() is not None or time.monotonic() > deadline:
                    print((Path(tmp) / "hub.log").read_text(), file=sys.stderr)
                    return 1
                await asyncio.sleep(0.1)  # the hub writes the file once it listens
            info = json.loads(ports.read_text())
            # One seed for every sensor: the simulated sources of one rig, scenario, preset and seed watch the same
            # actor (mocap_node.sources.simulated); a seed per sensor gave each its own room, which the hub could
            # never fuse (no person, tens of thousands of late frames).
            specs = [f"sim:{rig}/{k + 1}?preset=typical&seed=1&scenario=walk" for k in range(args.sensors)]
            for start in range(0, len(specs), SENSORS_PER_FARM):
                processes.append(subprocess.Popen(
                    [sys.executable, __file__, "--farm", info["zmq"], *specs[start:start + SENSORS_PER_FARM]],
                    cwd=REPO, stdout=subprocess.DEVNULL, stderr=log))
            rss_start = rss_bytes(hub.pid)  # the raw baseline: the hub listening, before any sensor or client
            compression = None if args.no_deflate else "deflate"
            clients = [Client(info["http"].replace("http://", "ws://"), "json" if k % 2 else "msgpack", compression)
                       for k in range(args.clients)]
            tasks = [asyncio.create_task(c.run()) for c in clients]
            async with httpx.AsyncClient(base_url=info["http"], timeout=10) as http:
                print(f"hub {info['http']} zmq {info['zmq']}; {args.sensors} sensors in "
                      f"{len(processes) - 1} node farms; {args.clients} clients "
                      f"({'refusing' if args.no_deflate else 'offering'} permessage-deflate); "
                      f"warm-up {args.warmup_s:.0f} s", flush=True)
                warmup_rss = [rss_start]
                warmup_end = time.monotonic() + args.warmup_s
                while time.monotonic() < warmup_end:
                    await asyncio.sleep(min(10.0, max(0.0, warmup_end - time.monotonic())))
                    warmup_rss.append(rss_bytes(hub.pid))
                status0 = (await http.get("/api/status")).json()
                farms = [p.pid for p in processes[1:]]
                t0, rss0 = time.monotonic(), rss_bytes(hub.pid)
                cpu0 = {pid: cpu_s(pid) for pid in [hub.pid, *farms]}
                wait0 = runqueue_wait_s(hub.pid)
                for client in clients:
                    client.measuring = True
                rss_samples = [rss0]
                end = t0 + args.minutes * 60
                while time.monotonic() < end:
                    await asyncio.sleep(min(10.0, max(0.0, end - time.monotonic())))
                    rss_samples.append(rss_bytes(hub.pid))
                    if any(p.poll() is not None for p in processes):
                        print("a process died:", [p.poll() for p in processes], file=sys.stderr)
                        return 1
                elapsed_s = time.monotonic() - t0
                for client in clients:
                    client.measuring = False
                cpu1 = {pid: cpu_s(pid) for pid in cpu0}
                wait1 = runqueue_wait_s(hub.pid)
                status1 = (await http.get("/api/status")).json()
                sensors = (await http.get("/api/sensors")).json()
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            if connected_ids(sensors) != args.sensors:
                lines = (Path(tmp) / "hub.log").read_text().splitlines()
                print("sensor states at the end:", status1["sensors"], "; the log's last warnings:",
                      *[line for line in lines if "WARNING" in line or "ERROR" in line][-6:], sep="\n  ",
                      file=sys.stderr)
            if status1["tick_errors"]:
                errors = [line for line in (Path(tmp) / "hub.log").read_text().splitlines() if "Error" in line]
                print("hub tick errors, the last:", *errors[-3:], sep="\n  ", file=sys.stderr)
        finally:
            for process in reversed(processes):
                with contextlib.suppress(ProcessLookupError):
                    process.send_signal(signal.SIGTERM)
            for process in processes:
                try:
                    process.wait(10)
                except subprocess.TimeoutExpired:
                    process.kill()
            log.close()

    ticks = status1["ticks"] - status0["ticks"]
    expected = elapsed_s * status1["output_rate_hz"]
    overruns = status1["tick_overruns"] - status0["tick_overruns"]
    seen = [c.received for c in clients]
    spans = [c.last_seq - c.first_seq + 1 for c in clients if c.first_seq is not None and c.last_seq is not None]
    unseen = sum(s - r for s, r in zip(spans, seen, strict=False))
    latency = np.concatenate([np.asarray(c.latency_ms) for c in clients])
    rss1 = rss_samples[-1]
    connected = sum(s["connected"] for s in sensors)
    print(f"\nsoak {elapsed_s / 60:.1f} min, {args.sensors} sensors ({connected} connected at the end), "
          f"{args.clients} WebSocket clients")
    print(f"memory (hub RSS) from the baseline after the {args.warmup_s:.0f} s warm-up: {rss0 / 2**20:.1f} MiB -> "
          f"{rss1 / 2**20:.1f} MiB, growth {100 * (rss1 / rss0 - 1):+.1f}% (target < 10%; max {max(rss_samples) / 2**20:.1f} MiB)")
    print(f"memory raw, from the hub listening with no sensor or client: {rss_start / 2**20:.1f} MiB -> "
          f"{rss1 / 2**20:.1f} MiB, {100 * (rss1 / rss_start - 1):+.1f}% (the warm-up: sensors, clients, "
          f"calibration history and the allocator's first arenas)")
    step = max(1, len(rss_samples) // 8)
    print("hub RSS during the warm-up (MiB):", " ".join(f"{r / 2**20:.0f}" for r in warmup_rss))
    print("hub RSS every ~%.0f s after it (MiB):" % (10 * step), " ".join(f"{r / 2**20:.0f}" for r in rss_samples[::step]))
    print(f"ticks: {ticks} of {expected:.0f} expected at {status1['output_rate_hz']:g} Hz; hub overruns (missed) "
          f"{overruns} = {100 * overruns / max(expected, 1):.3f}%; tick errors {status1['tick_errors']}")
    print(f"clients: {sum(seen)} messages, ticks never seen by a client {unseen} = "
          f"{100 * unseen / max(sum(spans), 1):.3f}% (latest-wins replaced {status1['websocket']['skipped']})")
    if latency.size:
        print(f"latency tick -> client: p50 {np.percentile(latency, 50):.1f} ms, p99 {np.percentile(latency, 99):.1f} ms, "
              f"max {latency.max():.1f} ms")
    hub_cpu = 100 * (cpu1[hub.pid] - cpu0[hub.pid]) / elapsed_s
    farm_cpu = 100 * sum(cpu1[p] - cpu0[p] for p in cpu0 if p != hub.pid) / elapsed_s
    print(f"CPU: hub {hub_cpu:.0f}% of a core, node farms {farm_cpu:.0f}% (machine: {os.cpu_count()} cores, "
          f"load {os.getloadavg()[0]:.1f})")
    print(f"  the hub's event loop waited for a CPU {100 * (wait1 - wait0) / elapsed_s:.0f}% of the time "
          f"(runnable, not running: the machine's other work; a quiet machine shows ~0%)")
    split0, split1 = status0.get("cpu_s"), status1.get("cpu_s")
    if split0 and split1:
        parts = {key: 100 * (split1[key] - split0[key]) / elapsed_s for key in split1}
        print(f"  hub: engine tick {parts['engine_tick']:.0f}%, ingest {parts['ingest']:.0f}%, serialise + fan-out "
              f"{parts['fanout']:.0f}%, the rest (WebSocket sends, event loop, HTTP) "
              f"{hub_cpu - sum(parts.values()):.0f}%")
    print(f"engine: tick cost p50 {status1['tick_cost_ms_p50']:.1f} ms, max {status1['tick_cost_ms_max']:.1f} ms; "
          f"late frames {status1['engine'].get('late_frames')}; persons {status1['persons']}; rejects "
          f"{status1.get('rejects_total', status1['rejects'])}")
    return 0


def main() -> int:
    if len(sys.argv) > 2 and sys.argv[1] == "--farm":
        asyncio.run(run_farm(sys.argv[2], sys.argv[3:]))
        return 0
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=10.0, help="measured duration (default 10)")
    parser.add_argument("--warmup-s", type=float, default=60.0,
                        help="seconds before measuring, the memory baseline taken at its end (default 60)")
    parser.add_argument("--no-deflate", action="store_true",
                        help="clients refuse permessage-deflate (browsers offer it)")
    parser.add_argument("--sensors", type=int, default=32)
    parser.add_argument("--clients", type=int, default=50)
    return asyncio.run(soak(parser.parse_args()))


if __name__ == "__main__":
    sys.exit(main())
