"""`mocap-hub demo`: a hub and one real node process per sensor on loopback, as deployed, until Ctrl+C.

The simulated rig (default arc3) or a shipped real recording (`--replay kinectmultitrack`) feeds the nodes; each
node is its own process speaking ZeroMQ to the hub, exactly as on separate sensor PCs. The viewer URL is printed
once the hub listens. Ctrl+C (or SIGTERM) stops the nodes first, then the hub, each within a bounded time.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote

log = logging.getLogger(__name__)

STOP_TIMEOUT_S = 5.0
HUB_START_TIMEOUT_S = 30.0


@dataclass(frozen=True)
class DemoPlan:
    """What the demo starts: the hub's arguments and one node source spec per sensor."""

    hub_args: tuple[str, ...]
    node_sources: tuple[str, ...]
    description: str


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rig", default="arc3",
                        help="simulated rig: a preset (arc3, ring4, pair30, mixed3, single) or a TOML file")
    # (the names checked in plan_demo: importing the simulator to list them would slow every mocap-hub command)
    parser.add_argument("--preset", default="typical",
                        help="sensor error preset: typical, ideal, harsh or measured (default typical)")
    parser.add_argument("--scenario", default="turntable",
                        help="what the simulated actor does: static, turntable, walk (= walk_circle), walk_figure8, "
                             "occlusion, sensor_moved, two_people, clock_skew (default turntable)")
    parser.add_argument("--motion", default=None, help="a BVH file for the simulated actor (default: the CMU clip)")
    parser.add_argument("--seed", type=int, default=1, help="simulator seed (default 1)")
    parser.add_argument("--replay", default=None, metavar="NAME|FILE",
                        help="replay a recording instead of simulating: 'kinectmultitrack' (two real Kinect v2, "
                             "shipped) or a JSON Lines import file; one node per sensor in it")
    parser.add_argument("--http-port", type=int, default=8600, help="viewer and API port (default 8600; 0 = any free)")
    parser.add_argument("--duration", type=_positive_seconds, default=None, metavar="S",
                        help="stop by itself after S seconds (default: run until Ctrl+C)")
    parser.add_argument("--hub-arg", action="append", default=[], metavar="ARG",
                        help="extra argument passed to `mocap-hub serve` (repeatable), e.g. --hub-arg=--merge-mode=table")


def _positive_seconds(text: str) -> float:
    value = float(text)
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"{text!r} is not a positive number of seconds")
    return value


def plan_demo(args: argparse.Namespace) -> DemoPlan:
    """Turn the demo's options into the processes to start."""
    hub_args = ("--zmq-endpoint", "tcp://127.0.0.1:0", "--http-port", str(args.http_port), *args.hub_arg)
    if args.replay:
        from mocap_node.sources.importformat import list_sensors
        from mocap_node.sources.registry import SHIPPED_REPLAYS

        path = SHIPPED_REPLAYS.get(args.replay, Path(args.replay))
        if not path.exists():
            raise SystemExit(f"mocap-hub demo: no recording {args.replay!r} (known: {', '.join(SHIPPED_REPLAYS)})")
        try:
            sensors = [s.info.sensor_id for s in list_sensors(path)]
        except (ValueError, OSError) as exc:  # not a readable import file, or it declares no sensor
            raise SystemExit(f"mocap-hub demo: {exc}") from None
        # Every node starts the file at the same host instant so paired frames stay paired.
        start_ns = time.time_ns() + 3_000_000_000
        sources = tuple(f"replay:{path}#{s}?pace=realtime&loop=1&start_ns={start_ns}" for s in sensors)
        return DemoPlan(hub_args, sources, f"replay of {path.name}: {len(sources)} sensors ({', '.join(sensors)})")

    from mocap_node.sim import PRESETS, SCENARIOS, load_rig

    # Checked here, before any process starts: a node refusing its source would leave a hub with no sensors.
    if args.preset not in PRESETS:
        raise SystemExit(f"mocap-hub demo: unknown preset {args.preset!r}; known: {', '.join(PRESETS)}")
    if args.scenario not in SCENARIOS:
        raise SystemExit(f"mocap-hub demo: unknown scenario {args.scenario!r}; known: {', '.join(SCENARIOS)}")
    try:
        rig = load_rig(args.rig)
    except (ValueError, OSError) as exc:
        raise SystemExit(f"mocap-hub demo: {exc}") from None
    if args.seed < 0:
        raise SystemExit(f"mocap-hub demo: --seed {args.seed}: a seed is an integer >= 0")
    if args.motion and not Path(args.motion).is_file():
        raise SystemExit(f"mocap-hub demo: --motion {args.motion}: no such BVH file")
    query = f"preset={args.preset}&seed={args.seed}&scenario={args.scenario}"
    if args.motion:
        query += f"&motion={quote(str(Path(args.motion).resolve()))}"
    sources = tuple(f"sim:{args.rig}/{i + 1}?{query}" for i in range(len(rig.sensors)))
    # The hub corrects the simulated trackers' own bias along the viewing ray (a --hub-arg=--ray-bias=... wins).
    hub_args = (*hub_args[:4], "--ray-bias", f"{rig.ray_bias_mm(args.preset):g}", *hub_args[4:])
    return DemoPlan(hub_args, sources, f"simulated rig {args.rig}: {len(sources)} sensors, {args.preset} preset, "
                                       f"scenario {args.scenario}")


def _wait_for_ports(path: Path, hub: subprocess.Popen[bytes], timeout_s: float) -> dict[str, str]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if hub.poll() is not None:
            raise SystemExit(f"mocap-hub demo: the hub exited with code {hub.returncode} before listening")
        try:
            ports: dict[str, str] = json.loads(path.read_text())
            return ports
        except (FileNotFoundError, json.JSONDecodeError):
            threading.Event().wait(0.05)  # the hub writes the file once it listens
    raise SystemExit(f"mocap-hub demo: the hub did not listen within {timeout_s:.0f} s")


def _stop(processes: list[subprocess.Popen[bytes]], name: str) -> None:
    for process in processes:
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + STOP_TIMEOUT_S
    for process in processes:
        try:
            process.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            log.warning("%s %d did not stop within %.0f s; killing it", name, process.pid, STOP_TIMEOUT_S)
            process.kill()
            process.wait()


def run_demo(args: argparse.Namespace) -> int:
    plan = plan_demo(args)
    stop = threading.Event()

    def request_stop(signum: int, _frame: object) -> None:
        stop.set()

    previous = {s: signal.signal(s, request_stop) for s in (signal.SIGINT, signal.SIGTERM)}
    nodes: list[subprocess.Popen[bytes]] = []
    with tempfile.TemporaryDirectory(prefix="mocap-demo-") as tmp:
        ports_file = Path(tmp) / "ports.json"
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        hub = subprocess.Popen(
            [sys.executable, "-m", "mocap_hub", "serve", *plan.hub_args, "--ports-file", str(ports_file),
             "--calibration-path", str(Path(tmp) / "calibration.json")],
            env=env,
        )
        try:
            ports = _wait_for_ports(ports_file, hub, HUB_START_TIMEOUT_S)
            for source in plan.node_sources:
                nodes.append(subprocess.Popen(
                    [sys.executable, "-m", "mocap_node", "run", "--source", source, "--hub", ports["zmq"]],
                    env=env,
                ))
            print(f"mocap-fusion demo: {plan.description}", flush=True)
            print(f"viewer: {ports['http']}/   (Ctrl+C to stop)", flush=True)
            deadline = None if args.duration is None else time.monotonic() + args.duration
            while not stop.is_set():
                if hub.poll() is not None:
                    log.error("the hub exited with code %s", hub.returncode)
                    return 1
                if all(node.poll() is not None for node in nodes):
                    log.error("every node exited (codes %s); see their messages above",
                              sorted({node.returncode for node in nodes}))
                    return 1
                if deadline is not None and time.monotonic() >= deadline:
                    break
                stop.wait(0.2)
            return 0
        finally:
            _stop(nodes, "node")
            _stop([hub], "hub")
            for signum, handler in previous.items():
                signal.signal(signum, handler)
            print("mocap-fusion demo: stopped", flush=True)
