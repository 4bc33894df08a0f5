"""The time aligner alone (mocap_hub.alignment): FrameAligner.push per frame and align per tick, and the capture
de-jitter per stamp, for 3, 8, 32 and 128 sensors with 1 and 4 people.

    .venv/bin/python benchmarks/bench_alignment.py [--ticks 300] [--sensors 3,32] [--people 1,4]

The frames are bench_fusion's (packed once, every sensor seeing every actor, all joints tracked), replayed at
30 Hz with fresh sequence numbers; one tick per frame period. Two tick times: "held" half a period after the
newest frame (what bench_fusion's render delay of 0 gives: every body held from its latest frame) and
"interpolated" half a period before it (every body between two frames, as with the engine's adaptive delay).
The lookup returns the default bone lengths (with own lengths, as the engine runs by default, it is asked only
for bodies with a rebuildable bone of no length of their own, which these frames do not have). CPU time of the
thread, p50 and p99 in ms; the cost of one tiny numpy operation is printed first, since these costs are mostly
such operations and scale with it on a loaded machine. These are warm-cache figures, the aligner running alone in
a loop: inside the engine's tick, where the other stages run between two alignments, the same calls cost about
twice as much (bench_fusion's alignment column, which also holds the engine's own part of that stage).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_fusion import LOOP_FRAMES, PERIOD_NS, _ring, pack_ring_frames

from mocap_hub.alignment import CaptureDejitter, FrameAligner
from shared import protocol
from shared.kinematics import default_bone_lengths

BONES = default_bone_lengths()


def _frames(n_sensors: int, n_people: int, rng: np.random.Generator) -> list[list[tuple[protocol.BodyPacket, ...]]]:
    """The fusion benchmark's frames (bench_fusion.pack_ring_frames) on its 3 m ring."""
    return pack_ring_frames(_ring(n_sensors), n_people, rng)


def bench(n_sensors: int, n_people: int, ticks: int, tick_offset_ns: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    packed = _frames(n_sensors, n_people, rng)
    ids = [f"s{i:03d}" for i in range(n_sensors)]
    aligner = FrameAligner(8, 6, PERIOD_NS, own_lengths=True)
    for sensor_id in ids:
        aligner.add_sensor(sensor_id)

    def lookup(sensor_index: np.ndarray, body_id: np.ndarray) -> np.ndarray:
        return np.tile(BONES, (len(sensor_index), 1))

    push_ns: list[int] = []
    align_ns: list[int] = []
    warm = 30
    for k in range(warm + ticks):
        t = 10 * PERIOD_NS + k * PERIOD_NS
        for s, sensor_id in enumerate(ids):
            frame = protocol.Frame(sensor_id, k, t, packed[s][k % LOOP_FRAMES])
            t0 = time.thread_time_ns()
            aligner.push(frame, t)
            push_ns.append(time.thread_time_ns() - t0)
        t0 = time.thread_time_ns()
        aligner.align(t + tick_offset_ns, lookup)
        align_ns.append(time.thread_time_ns() - t0)
    return {"align_ms": np.array(align_ns[warm:]) / 1e6, "push_ms": np.array(push_ns[warm * n_sensors :]) / 1e6}


def dejitter_us(rng: np.random.Generator, n: int = 3000) -> float:
    stamps = (7e9 + np.arange(n) * PERIOD_NS + rng.normal(0.0, 2e6, n)).astype(np.int64).tolist()
    dejitter = CaptureDejitter(30.0)
    t0 = time.thread_time_ns()
    for t in stamps:
        dejitter(t)
    return (time.thread_time_ns() - t0) / n / 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=300)
    parser.add_argument("--sensors", default="3,8,32,128")
    parser.add_argument("--people", default="1,4")
    args = parser.parse_args()
    rng = np.random.default_rng(7)
    a = np.ones((3, 19, 3))
    t0 = time.thread_time_ns()
    for _ in range(20000):
        a + a
    print(f"reference: one numpy add of (3, 19, 3) arrays costs {(time.thread_time_ns() - t0) / 20000 / 1e3:.2f} us")
    print(f"capture de-jitter: {dejitter_us(rng):.2f} us per stamp")
    print(f"aligner cost, ms (p50 / p99); {args.ticks} ticks after a 1 s warm-up")
    print("S    P           held align    interpolated align    push/frame p50 / p99")
    for n_sensors in (int(v) for v in args.sensors.split(",")):
        for n_people in (int(v) for v in args.people.split(",")):
            ticks = args.ticks if n_sensors <= 32 else max(60, args.ticks // 3)
            held = bench(n_sensors, n_people, ticks, PERIOD_NS // 2, rng)
            between = bench(n_sensors, n_people, ticks, -PERIOD_NS // 2, rng)
            cells = "  ".join(
                f"{np.percentile(r['align_ms'], 50):7.3f} / {np.percentile(r['align_ms'], 99):7.3f}" for r in (held, between)
            )
            push = held["push_ms"]
            print(f"{n_sensors:<4d} {n_people:<2d} {cells}     {np.percentile(push, 50):7.4f} / {np.percentile(push, 99):7.4f}")


if __name__ == "__main__":
    main()
