"""pack_bodies cost per frame (angle set, bone lengths, confidence angles), for 1 to 6 bodies, on simulator frames.

    .venv/bin/python benchmarks/bench_packing.py [--calls 2000] [--repeat 5] [--bodies 1,4,6]

The frames are the simulated room's (arc3, turntable, typical preset, seed 1), mapped onto the uniform skeleton by
the node's pipeline before timing. Each figure is CPU time of this thread (time.thread_time_ns) over --calls calls
of shared.packets.pack_bodies, cycling through the frames, best of --repeat passes (the machine is shared: the best
pass is the least disturbed). A B-body call packs B consecutive frames' skeletons as one sensor frame's bodies.
"Cold" figures write a 32 MB buffer between calls (not timed), so that each call starts with caches that other work
has filled, as on the node, which packs one frame every 33 ms among its other work; they are medians over --calls/10
calls.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
import numpy.typing as npt  # noqa: E402

from mocap_node.pipeline import SensorPipeline  # noqa: E402
from mocap_node.sim import SimulatedRoom  # noqa: E402
from shared.packets import pack_bodies  # noqa: E402
from shared.topology import ROOT, TOPOLOGIES, JointStatus  # noqa: E402

Batch = tuple[list[int], npt.NDArray[np.float64], npt.NDArray[np.int8]]


def uniform_skeletons(seconds: float) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int8]]:
    """joints_m (N, 20, 3) and status (N, 20) of every body the room's sensors see, on the uniform skeleton."""
    room = SimulatedRoom("arc3", "turntable", preset="typical", seed=1)
    pipelines = {
        sensor_id: SensorPipeline(sensor_id, TOPOLOGIES[room.sensor_info(sensor_id).topology])
        for sensor_id in room.sensor_ids
    }
    joints, states = [], []
    for frame, _ in room.run(seconds):
        for _, body_joints, status in pipelines[frame.sensor_id].uniform_bodies(frame):
            if status[ROOT] != JointStatus.UNKNOWN:
                joints.append(body_joints)
                states.append(status)
    return np.stack(joints), np.stack(states)


def batches(joints: npt.NDArray[np.float64], states: npt.NDArray[np.int8], n_bodies: int) -> list[Batch]:
    n = len(joints) // n_bodies * n_bodies
    return [
        (list(range(n_bodies)), joints[i : i + n_bodies].copy(), states[i : i + n_bodies].copy())
        for i in range(0, n, n_bodies)
    ]


def best_us_per_call(work: list[Batch], calls: int, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        start = time.thread_time_ns()
        for i in range(calls):
            ids, joints, status = work[i % len(work)]
            pack_bodies(ids, joints, status)
        best = min(best, time.thread_time_ns() - start)
    return best / calls / 1e3


def cold_us_per_call(work: list[Batch], calls: int) -> float:
    scratch = np.empty(4 << 20)  # 32 MB: more than the caches
    times = []
    for i in range(calls):
        scratch.fill(float(i))
        ids, joints, status = work[i % len(work)]
        start = time.thread_time_ns()
        pack_bodies(ids, joints, status)
        times.append(time.thread_time_ns() - start)
    return float(np.median(times)) / 1e3


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=2000)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--seconds", type=float, default=10.0, help="simulated seconds of frames (default 10)")
    parser.add_argument("--bodies", default="1,2,4,6", help="comma-separated body counts (default 1,2,4,6)")
    args = parser.parse_args(argv)
    joints, states = uniform_skeletons(args.seconds)
    print(f"{len(joints)} simulated skeletons (arc3 turntable typical, seed 1), {args.calls} calls, best of {args.repeat}")
    for n_bodies in (int(b) for b in args.bodies.split(",")):
        us = best_us_per_call(batches(joints, states, n_bodies), args.calls, args.repeat)
        cold = cold_us_per_call(batches(joints, states, n_bodies), max(args.calls // 10, 1))
        name = f"{n_bodies} bod{'y' if n_bodies == 1 else 'ies'}"
        print(f"pack_bodies, {name}: {us:8.1f} us per frame hot, {cold:8.1f} us cold (thread CPU)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
