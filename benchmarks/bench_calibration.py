"""Runtime calibration: cost per update call, and (with --accuracy) the issue 7 accuracy table on the simulator.

    .venv/bin/python benchmarks/bench_calibration.py [--seconds 20] [--sensors 3,8,32] [--accuracy]

Cost: RuntimeCalibrator("robust").update() timed call by call (wall: time.perf_counter_ns; cpu: process time,
which a busy machine inflates less) at 30 Hz ticks for 3, 8 and
32 sensors (--sensors: 128 too) on a ring and 1 or 4 people, every sensor seeing everyone (the worst case: every pair co-observes),
after a 3 s warm-up. Mean, p50, p99 and max in ms, and p99 as a fraction of the 33 ms frame period. Each call
does one piece of work (mocap_hub.calibration's module docstring): store a frame (15 Hz: every pair's moments up
to 8 sensors, past that a budget of them) and check it for jumps, or re-solve up to 8 due pairs from their
moments, or the pose graph.

Accuracy: the simulator's arc3 and ring4 re-posed (pitched up to 20 deg, aimed off centre), actor appearing at
t = 0, presets ideal and typical, robust and paper: rotation (deg) and translation (mm) errors of
reference_from_sensor from 2 s to the end, per sensor, and when it first locked; then a sensor moved 0.5 m and
turned 15 deg at 6 s. Targets (issue 7): robust within 1.0 deg and 50 mm from 2 s on (typical), 0.05 deg and 1 mm
(ideal); re-lock within 3 s of a move.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
for extra in (REPO, REPO / "tests" / "mocap_hub"):
    if str(extra) not in sys.path:
        sys.path.insert(0, str(extra))

import numpy as np  # noqa: E402

from mocap_hub.calibration import CalibrationState, RuntimeCalibrator  # noqa: E402
from mocap_node.sim import Scenario, SensorMove, SimulatedRoom  # noqa: E402
from mocap_node.sim.rig import rotation_from_ypr  # noqa: E402

NS = 1_000_000_000
TICK_NS = NS // 30
FRAME_PERIOD_MS = 1000.0 / 30


def ring_poses(n: int, rng: np.random.Generator) -> np.ndarray:
    poses = np.zeros((n, 4, 4))
    for k in range(n):
        bearing = 360.0 * k / n
        poses[k, :3, :3] = rotation_from_ypr(bearing + 180.0 + rng.uniform(-5, 5), rng.uniform(-10, 10), 0.0)
        poses[k, :3, 3] = (2.6 * math.sin(math.radians(bearing)), 1.0, 2.6 * math.cos(math.radians(bearing)))
        poses[k, 3, 3] = 1.0
    return poses


def bench_cost(n_sensors: int, n_persons: int, seconds: float, warmup_s: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(n_sensors * 10 + n_persons)
    truth = SimulatedRoom("arc3", "static", "ideal", seed=0).truth_at(
        np.arange(int((seconds + warmup_s) * 30)) * TICK_NS
    )[:, 0]
    offsets = np.array([[0.0, 0.0, 0.0], [0.9, 0.0, -0.3], [-0.8, 0.0, 0.4], [0.2, 0.0, 0.9]])[:n_persons]
    people = truth[:, None] + offsets[None, :, None, :]  # (T, P, 20, 3)
    poses = ring_poses(n_sensors, rng)
    sensor_from_world = np.linalg.inv(poses)
    # (T, S, P, 20, 3): every sensor's view, with 20 mm of noise
    joints = np.einsum("sij,tpkj->tspki", sensor_from_world[:, :3, :3], people) + sensor_from_world[:, None, None, :3, 3]
    joints += rng.normal(0, 0.02, size=joints.shape)
    weight = np.ones(joints.shape[:-1])
    ids = [f"s{k}" for k in range(n_sensors)]
    cal = RuntimeCalibrator("robust")
    for s in ids:
        cal.add_sensor(s)
    wall, cpu = [], []
    warm = int(warmup_s * 30)
    for f in range(len(joints)):
        start, start_cpu = time.perf_counter_ns(), time.process_time_ns()
        cal.update(f * TICK_NS, ids, joints[f], weight[f], "s0")
        if f >= warm:
            wall.append(time.perf_counter_ns() - start)
            cpu.append(time.process_time_ns() - start_cpu)
    return np.array(wall) / 1e6, np.array(cpu) / 1e6


def report_cost(seconds: float, sensors: tuple[int, ...] = (3, 8, 32)) -> None:
    load = os.getloadavg()[0]
    print(f"RuntimeCalibrator.update cost, {seconds:.0f} s at 30 Hz after a 3 s warm-up (ms per call); "
          f"load average {load:.1f} on {os.cpu_count()} cores")
    print(f"{'sensors':>7} {'people':>6} {'mean':>7} {'p50':>7} {'p99':>7} {'max':>7}  p99/frame  cpu mean  cpu p99")
    for n_sensors in sensors:
        for n_persons in (1, 4):
            ms, cpu = bench_cost(n_sensors, n_persons, seconds)
            p99 = np.percentile(ms, 99)
            print(f"{n_sensors:7d} {n_persons:6d} {ms.mean():7.3f} {np.median(ms):7.3f} {p99:7.3f} {ms.max():7.3f}"
                  f"  {100 * p99 / FRAME_PERIOD_MS:7.1f} %  {cpu.mean():8.3f} {np.percentile(cpu, 99):8.3f}")


def nan_stat(fn: Callable[..., Any], values: np.ndarray, axis: int | None = None) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.asarray(fn(values, axis=axis))


def report_accuracy() -> None:
    from calibration_scenes import pitched_rig, relative_errors, sim_scene

    front = {"arc3": "k2", "ring4": "k1"}
    print("\nAccuracy on the simulator (errors of reference_from_sensor from 2 s on; max / mean; placed = share of"
          " ticks with a pose; lock = first LOCKED, s)")
    cases = [(rig, preset, scenario, seed) for rig in ("arc3", "ring4") for preset in ("ideal", "typical")
             for scenario in ("static", "turntable") for seed in (0, 1)]
    for rig, preset, scenario, seed in cases:
        sc = sim_scene(pitched_rig(rig, seed), scenario, preset, seed, 12.0 if rig == "ring4" else 8.0)
        reference = front[rig]
        ref = sc.sensor_ids.index(reference)
        for method in ("robust", "paper"):
            cal = RuntimeCalibrator(method)
            for k, sensor_id in enumerate(sc.sensor_ids):
                cal.add_sensor(sensor_id, sc.tilt_deg[k])
            rot, tra = [], []
            lock = np.full(len(sc.sensor_ids), np.nan)
            for f, t_ns in enumerate(sc.t_ns):
                cal.update(int(t_ns), sc.sensor_ids, sc.joints_m[f], sc.weight[f], reference)
                for k, r in enumerate(cal.report()):
                    if np.isnan(lock[k]) and r.state == CalibrationState.LOCKED:
                        lock[k] = t_ns / NS
                if t_ns >= 2 * NS:
                    r_deg, t_mm = relative_errors(cal.world_from_sensor(sc.sensor_ids), sc.world_from_sensor[f], ref)
                    rot.append(r_deg)
                    tra.append(t_mm)
            rot_a, tra_a = np.array(rot), np.array(tra)
            cells = []
            for k, sensor_id in enumerate(sc.sensor_ids):
                if k == ref:
                    continue
                placed = np.isfinite(rot_a[:, k]).mean()
                cells.append(
                    f"{sensor_id} {nan_stat(np.nanmax, rot_a[:, k]):5.2f}/{nan_stat(np.nanmean, rot_a[:, k]):4.2f} deg "
                    f"{nan_stat(np.nanmax, tra_a[:, k]):4.0f}/{nan_stat(np.nanmean, tra_a[:, k]):3.0f} mm "
                    f"placed {100 * placed:3.0f}% lock {lock[k]:4.1f}"
                )
            print(f"{rig:5s} {preset:7s} {scenario:9s} seed {seed} {method:6s} | " + " | ".join(cells))

    print("\nA sensor moved 0.5 m sideways and turned 15 deg at 6 s (robust): seconds until it is LOCKED and within"
          " tolerance (ideal 0.05 deg / 2 mm, typical 2 deg / 100 mm) for good")
    for rig, sensor, shift in (("arc3", "k1", 0.5), ("ring4", "k4", -0.5), ("ring4", "k2", 0.5)):
        actors = Scenario.named("turntable" if rig == "ring4" else "static").actors
        moved = Scenario("moved", actors, (SensorMove(sensor, 6.0, (shift, 0.0, 0.0), 15.0),))
        for preset, tol_deg, tol_mm in (("ideal", 0.05, 2.0), ("typical", 2.0, 100.0)):
            sc = sim_scene(pitched_rig(rig, 0), moved, preset, 0, 12.0)
            reference = front[rig]
            ref, k = sc.sensor_ids.index(reference), sc.sensor_ids.index(sensor)
            cal = RuntimeCalibrator()
            for j, sensor_id in enumerate(sc.sensor_ids):
                cal.add_sensor(sensor_id, sc.tilt_deg[j])
            good, times = [], []
            for f, t_ns in enumerate(sc.t_ns):
                cal.update(int(t_ns), sc.sensor_ids, sc.joints_m[f], sc.weight[f], reference)
                r_deg, t_mm = relative_errors(cal.world_from_sensor(sc.sensor_ids), sc.world_from_sensor[f], ref)
                good.append(cal.state(sensor) == CalibrationState.LOCKED and r_deg[k] <= tol_deg and t_mm[k] <= tol_mm)
                times.append(t_ns / NS)
            g, t = np.array(good), np.array(times)
            before = bool(g[(t > 5.0) & (t < 6.0)].all())
            bad_after = np.flatnonzero((t > 6.0) & ~g)
            relock = "never" if len(bad_after) and bad_after[-1] == len(g) - 1 else (
                f"{t[bad_after[-1]] - 6.0 + 1 / 30:.2f} s" if len(bad_after) else "0 s")
            print(f"{rig:5s} {preset:7s} {sensor}: good before the move {before}, moves detected "
                  f"{cal.moves_detected}, good again after {relock}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=20.0, help="timed seconds per cost case")
    parser.add_argument("--accuracy", action="store_true", help="also print the accuracy table (about a minute)")
    parser.add_argument("--sensors", default="3,8,32", help="sensor counts of the cost table (128 takes minutes)")
    args = parser.parse_args()
    report_cost(args.seconds, tuple(int(v) for v in args.sensors.split(",")))
    if args.accuracy:
        report_accuracy()


if __name__ == "__main__":
    main()
