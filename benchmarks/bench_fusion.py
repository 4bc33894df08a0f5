"""Fusion engine cost per output tick, by stage, for 3, 8, 32 and 128 sensors with 1 and 4 people.

    .venv/bin/python benchmarks/bench_fusion.py [--ticks 300] [--sensors 3,8,32,128] [--people 1,4] [--live]

Set-up: S sensors on a ring (3 m, wider past 23 sensors to keep 0.8 m between them) looking at the centre, calibrated by hand (mocap_hub.engine.set_calibration: the
calibrator still runs its per-tick update, whose cost is its own), P actors standing 0.8 m apart near the centre
and slowly turning, every sensor seeing every actor (the worst case). Frames are packed once (shared.packets) and
replayed with fresh sequence numbers and times, 30 Hz, hub-clock synced, then `tick()` at 30 Hz after a 1 s warm-up.
Per stage (mocap_hub.engine.STAGES: CPU time of the thread inside tick, which the load of a shared machine inflates far less than wall time): p50 and p99 in ms; the total's p99 also as a
fraction of the 33.3 ms frame period; "to output", the tick's CPU up to its output (without the learning that
FusionEngine.finish_tick runs after the fan-out: the part of the tick that is latency); and the cost of push_frame
per frame (outside the tick: decode-side work), and of FusionEngine.prepare and build_ahead per tick (outside the
tick too: the hub's ingest calls prepare after each batch of frames, its tick loop build_ahead BUILD_AHEAD_NS before
each tick, which rebuilds the frames the tick would otherwise rebuild first; --live only).
Targets (issue 7): total p99 <= 0.5 ms for 3 sensors, 1.5 ms for 32, on the 2-core machine.

--live: the work of the live hub as bench_latency feeds it: no poses by hand (the runtime calibration places and
locks every sensor), the sensors' frames staggered over the period (pushed in capture order between the ticks),
the default adaptive render delay, and the ticks measured once every sensor is locked. About the same work per
tick as without --live (32 x 1: a median 349-370 Python calls a tick either way, and a py-spy profile of the live
hub's tick splits over the functions as this one's does, each within a few points): the live hub's tick costs
more because each call costs more there (ingest, the event loop and the senders between ticks leave the caches
cold) and because its tick_cost is wall time, which includes waiting for a CPU.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as mocap-hub runs (mocap_hub/cli.py)

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mocap_hub.calibration import CalibrationState
from mocap_hub.config import HubConfig
from mocap_hub.engine import STAGES, EngineConfig, FusionEngine
from mocap_hub.service import BUILD_AHEAD_NS
from shared import protocol
from shared.packets import pack_bodies
from shared.topology import JointStatus

PERIOD_NS = 33_333_333
LOOP_FRAMES = 30


def _skeleton(root: np.ndarray, yaw_deg: float) -> np.ndarray:
    local = np.array([
        [0.0, -0.10, 0.0], [0.0, 0.0, 0.0], [0.0, 0.38, 0.0], [0.0, 0.58, 0.0],
        [-0.18, 0.38, 0.0], [-0.20, 0.10, 0.0], [-0.22, -0.15, 0.0], [-0.22, -0.23, 0.0],
        [0.18, 0.38, 0.0], [0.20, 0.10, 0.0], [0.22, -0.15, 0.0], [0.22, -0.23, 0.0],
        [-0.10, -0.10, 0.0], [-0.10, -0.52, 0.02], [-0.10, -0.92, 0.0], [-0.10, -0.95, -0.12],
        [0.10, -0.10, 0.0], [0.10, -0.52, 0.02], [0.10, -0.92, 0.0], [0.10, -0.95, -0.12],
    ])  # fmt: skip
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    return local @ np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]).T + root


def _ring(n: int, radius_m: float = 3.0) -> np.ndarray:
    """(n, 4, 4) world_from_sensor: on a circle, 1 m high, each looking at the centre (+Z to the centre)."""
    poses = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        angle = 2 * np.pi * i / n
        position = np.array([radius_m * np.sin(angle), 1.0, radius_m * np.cos(angle)])
        z = -position / np.linalg.norm(position)
        z[1] = 0.0
        z /= np.linalg.norm(z)
        x = np.cross([0.0, 1.0, 0.0], z)
        poses[i, :3, :3] = np.stack([x, [0.0, 1.0, 0.0], z], axis=1)
        poses[i, :3, 3] = position
    return poses


def pack_ring_frames(
    poses: np.ndarray, n_people: int, rng: np.random.Generator
) -> list[list[tuple[protocol.BodyPacket, ...]]]:
    """LOOP_FRAMES packed frames per sensor (poses: (S, 4, 4) world_from_sensor), replayed in a loop: P actors
    standing 0.8 m apart round the centre (one at the centre), turning 1 deg per frame, 10 mm of noise."""
    roots = np.array([[0.8 * np.sin(a), 1.0, 0.8 * np.cos(a)] for a in np.linspace(0, 2 * np.pi, n_people, endpoint=False)])
    if n_people == 1:
        roots[:] = [0.0, 1.0, 0.0]
    packed: list[list[tuple[protocol.BodyPacket, ...]]] = []
    for pose in poses:
        inverse = np.linalg.inv(pose)
        frames = []
        for f in range(LOOP_FRAMES):
            world = np.stack([_skeleton(r, 180.0 + f + 40.0 * p) for p, r in enumerate(roots)])
            local = world @ inverse[:3, :3].T + inverse[:3, 3] + rng.normal(0, 0.01, world.shape)
            status = np.full(local.shape[:2], JointStatus.TRACKED, dtype=np.int8)
            frames.append(pack_bodies(list(range(n_people)), local, status))
        packed.append(frames)
    return packed


def bench(n_sensors: int, n_people: int, ticks: int, rng: np.random.Generator, live: bool = False) -> dict[str, np.ndarray]:
    if live:
        return bench_live(n_sensors, n_people, ticks, rng)
    engine = FusionEngine(EngineConfig(render_delay_s=0.0, ray_bias_mm=HubConfig.ray_bias_mm))  # as the hub runs it
    # At least 0.8 m between neighbours: the engine resets a calibration that puts two sensors within 0.6 m
    # (mocap_hub.engine._COLLISION_M), so a crowded ring would measure mostly reset sensors.
    poses = _ring(n_sensors, radius_m=max(3.0, 0.8 * n_sensors / (2 * np.pi)))
    ids = [f"s{i:03d}" for i in range(n_sensors)]
    for sensor_id, pose in zip(ids, poses, strict=True):
        engine.add_sensor(protocol.Hello(f"node-{sensor_id}", sensor_id, "simulated", "kinect_v2", "bench"))
        engine.set_calibration(sensor_id, pose)
        for k in range(4):
            t = k * 1_000_000
            engine.clock_sample(sensor_id, t, t + 400_000, t + 410_000, t + 810_000)
    packed = pack_ring_frames(poses, n_people, rng)
    push_ns: list[int] = []
    prepare_ns: list[int] = []  # per tick
    warm = 30
    for k in range(warm + ticks):
        t = 10 * PERIOD_NS + k * PERIOD_NS
        for s, sensor_id in enumerate(ids):
            frame = protocol.Frame(sensor_id, k, t, packed[s][k % LOOP_FRAMES])
            t0 = time.thread_time_ns()
            engine.push_frame(frame, t + 1_000_000)
            push_ns.append(time.thread_time_ns() - t0)
        t0 = time.thread_time_ns()
        engine.prepare()  # as the hub's ingest does after a batch of frames
        prepare_ns.append(time.thread_time_ns() - t0)
        engine.tick(t + PERIOD_NS // 2)
    costs = engine.stage_costs_ns()[-ticks:] / 1e6
    return {"stages": costs, "output_ms": engine.output_costs_ns()[-ticks:] / 1e6,
            "push_ms": np.array(push_ns[-ticks * n_sensors :]) / 1e6,
            "prepare_ms": np.array(prepare_ns[-ticks:]) / 1e6}


def bench_live(n_sensors: int, n_people: int, ticks: int, rng: np.random.Generator,
               lock_timeout_ticks: int = 3000) -> dict[str, np.ndarray]:
    """bench() as the live hub runs (see --live in the module docstring)."""
    engine = FusionEngine(EngineConfig(ray_bias_mm=HubConfig.ray_bias_mm))
    poses = _ring(n_sensors, radius_m=max(3.0, 0.8 * n_sensors / (2 * np.pi)))
    ids = [f"s{i:03d}" for i in range(n_sensors)]
    for sensor_id in ids:
        engine.add_sensor(protocol.Hello(f"node-{sensor_id}", sensor_id, "simulated", "uniform", "bench"))
        for k in range(4):
            t = k * 1_000_000
            engine.clock_sample(sensor_id, t, t + 400_000, t + 410_000, t + 810_000)
    packed = pack_ring_frames(poses, n_people, rng)
    phase_ns = [s * PERIOD_NS // n_sensors for s in range(n_sensors)]  # staggered like free-running sensors
    push_ns: list[int] = []
    prepare_ns: list[int] = []  # per tick, every prepare before it
    prepare_tick_ns = 0
    locked_at: int | None = None
    k = 0
    while locked_at is None or k - locked_at < ticks:
        if locked_at is None and k >= lock_timeout_ticks:
            raise SystemExit(f"{n_sensors} sensors x {n_people}: not every sensor locked in {k} ticks")
        t = 10 * PERIOD_NS + k * PERIOD_NS
        t_tick = t + 1_000_000
        built_ahead = False
        for s, sensor_id in enumerate(ids):
            t_capture = t - PERIOD_NS + phase_ns[s]
            t_received = t_capture + 500_000
            if not built_ahead and t_received >= t_tick - BUILD_AHEAD_NS:
                # the hub's tick loop, BUILD_AHEAD_NS before the tick: what came since the last one, rebuilt
                t0 = time.thread_time_ns()
                engine.build_ahead()
                prepare_tick_ns += time.thread_time_ns() - t0
                built_ahead = True
            frame = protocol.Frame(sensor_id, k, t_capture, packed[s][k % LOOP_FRAMES])
            t0 = time.thread_time_ns()
            engine.push_frame(frame, t_received)
            push_ns.append(time.thread_time_ns() - t0)
            t0 = time.thread_time_ns()
            engine.prepare()  # the hub's ingest, frames staggered: about one batch a frame
            prepare_tick_ns += time.thread_time_ns() - t0
        if not built_ahead:
            t0 = time.thread_time_ns()
            engine.build_ahead()
            prepare_tick_ns += time.thread_time_ns() - t0
        prepare_ns.append(prepare_tick_ns)
        prepare_tick_ns = 0
        engine.tick(t_tick)
        engine.hold_builds()  # until the next build ahead, as the hub's tick loop holds them
        k += 1
        if locked_at is None and all(c.state == CalibrationState.LOCKED for c in engine.calibration()):
            locked_at = k
    costs = engine.stage_costs_ns()[-ticks:] / 1e6
    return {"stages": costs, "output_ms": engine.output_costs_ns()[-ticks:] / 1e6,
            "push_ms": np.array(push_ns[-ticks * n_sensors :]) / 1e6,
            "prepare_ms": np.array(prepare_ns[-ticks:]) / 1e6}


def numpy_add_reference_us() -> float:
    """How loaded the machine is: the thread CPU cost of one tiny numpy operation, us (about 0.5-0.9 on an idle
    core of the development machine, which varies by half within a session); the fusion's stage costs are mostly
    such operations, so they scale with it."""
    a = np.ones((3, 19, 3))
    t0 = time.thread_time_ns()
    for _ in range(20000):
        a + a
    return (time.thread_time_ns() - t0) / 20000 / 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=300)
    parser.add_argument("--sensors", default="3,8,32,128")
    parser.add_argument("--people", default="1,4")
    parser.add_argument("--live", action="store_true", help="runtime calibration and staggered frames, as the live hub")
    args = parser.parse_args()
    rng = np.random.default_rng(7)
    period_ms = PERIOD_NS / 1e6
    print(f"reference: one numpy add of (3, 19, 3) arrays costs {numpy_add_reference_us():.2f} us")
    after = "every sensor locked (--live)" if args.live else "a 1 s warm-up"
    print(f"fusion cost per tick, ms (p50 / p99); {args.ticks} ticks after {after}")
    header = ("S   P  " + "  ".join(f"{name:>15s}" for name in [*STAGES, "to output"])
              + "  p99/period  push/frame p50  prepare/tick p50")
    print(header)
    for n_sensors in (int(v) for v in args.sensors.split(",")):
        for n_people in (int(v) for v in args.people.split(",")):
            ticks = args.ticks if n_sensors <= 32 else max(60, args.ticks // 3)
            result = bench(n_sensors, n_people, ticks, rng, live=args.live)
            stages = result["stages"]
            cells = "  ".join(
                f"{np.percentile(stages[:, k], 50):6.3f} /{np.percentile(stages[:, k], 99):7.3f}" for k in range(len(STAGES))
            )
            output = result["output_ms"]
            cells += f"  {np.percentile(output, 50):6.3f} /{np.percentile(output, 99):7.3f}"
            total_p99 = np.percentile(stages[:, STAGES.index("total")], 99)
            push = np.percentile(result["push_ms"], 50)
            prepare = np.percentile(result["prepare_ms"], 50)
            print(f"{n_sensors:<3d} {n_people:<2d} {cells}  {100 * total_p99 / period_ms:8.1f} %  {push:8.3f}"
                  f"  {prepare:15.3f}")
    print("targets: total p99 <= 0.5 ms at 3 sensors, <= 1.5 ms at 32 (issue 7)")


if __name__ == "__main__":
    main()
