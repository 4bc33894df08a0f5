"""Many sensors: past max_pairs_per_store pairs a stored frame keeps a budget of pairs (the anchor's, the pose
graph's tree, the next to re-solve), and every sensor is still placed and locked from unknown poses."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocap_hub import posegraph
from mocap_hub.calibration import CalibrationState, RuntimeCalibrator
from mocap_node.sim import SimulatedRoom
from mocap_node.sim.rig import rotation_from_ypr

NS = 1_000_000_000
TICK_NS = NS // 30


def ring_poses(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 4, 4) world_from_sensor: on a 2.6 m circle, 1 m high, looking at the centre, pitched up to 10 deg."""
    poses = np.zeros((n, 4, 4))
    for k in range(n):
        bearing = 360.0 * k / n
        poses[k, :3, :3] = rotation_from_ypr(bearing + 180.0 + rng.uniform(-5, 5), rng.uniform(-10, 10), 0.0)
        poses[k, :3, 3] = (2.6 * math.sin(math.radians(bearing)), 1.0, 2.6 * math.cos(math.radians(bearing)))
        poses[k, 3, 3] = 1.0
    return poses


def test_sixteen_sensors_from_unknown_poses_lock_with_a_budget_of_pairs_per_frame() -> None:
    rng = np.random.default_rng(16)
    n_sensors, seconds = 16, 5.0
    truth = SimulatedRoom("arc3", "turntable", "ideal", seed=0).truth_at(np.arange(int(seconds * 30)) * TICK_NS)[:, 0]
    poses = ring_poses(n_sensors, rng)
    sensor_from_world = np.linalg.inv(poses)
    joints = np.einsum("sij,tkj->tski", sensor_from_world[:, :3, :3], truth) + sensor_from_world[:, None, :3, 3]
    joints = joints[:, :, None] + rng.normal(0, 0.02, size=(len(truth), n_sensors, 1, 20, 3))  # (T, S, 1, 20, 3)
    weight = np.ones(joints.shape[:-1])
    ids = [f"s{k:02d}" for k in range(n_sensors)]
    cal = RuntimeCalibrator("robust")
    for sensor_id in ids:
        cal.add_sensor(sensor_id)
    budget = cal.config.max_pairs_per_store
    assert n_sensors * (n_sensors - 1) // 2 > budget
    stored_most = 0
    for f in range(len(joints)):
        stored = cal._stored
        cal.update(f * TICK_NS, ids, joints[f], weight[f], ids[0])
        if cal._stored > stored:  # this call stored a frame: at most the budget of pairs has moments
            stored_most = max(stored_most, int((cal._ring_m[cal._new_slot, :, 0] > 0).sum()))
    assert 0 < stored_most <= budget
    assert all(item.state == CalibrationState.LOCKED for item in cal.report())
    estimate = cal.world_from_sensor(ids)
    got = np.linalg.inv(estimate[0]) @ estimate  # s00_from_sensor
    want = np.linalg.inv(poses[0]) @ poses
    step = np.swapaxes(want[:, :3, :3], 1, 2) @ got[:, :3, :3]
    rotation_deg = np.degrees(np.arccos(np.clip((np.trace(step, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)))
    translation_mm = 1000.0 * np.linalg.norm(got[:, :3, 3] - want[:, :3, 3], axis=-1)
    print(f"16 sensors after {seconds:.0f} s: rotation max {rotation_deg.max():.2f} deg, translation max "
          f"{translation_mm.max():.0f} mm")
    assert rotation_deg.max() <= 1.0
    assert translation_mm.max() <= 50.0


def test_a_moved_sensor_among_sixteen_is_found_and_placed_again() -> None:
    rng = np.random.default_rng(17)
    n_sensors, seconds, move_s = 16, 9.0, 4.0
    truth = SimulatedRoom("arc3", "turntable", "ideal", seed=0).truth_at(np.arange(int(seconds * 30)) * TICK_NS)[:, 0]
    poses = ring_poses(n_sensors, rng)
    moved = poses.copy()
    moved[5, :3, :3] = rotation_from_ypr(15.0, 0.0, 0.0) @ poses[5, :3, :3]
    moved[5, :3, 3] += (0.5, 0.0, 0.0)
    t_s = np.arange(len(truth)) / 30.0
    world_from_sensor = np.where((t_s >= move_s)[:, None, None, None], moved[None], poses[None])  # (T, S, 4, 4)
    sensor_from_world = np.linalg.inv(world_from_sensor)
    joints = np.einsum("tsij,tkj->tski", sensor_from_world[..., :3, :3], truth) + sensor_from_world[:, :, None, :3, 3]
    joints = joints[:, :, None] + rng.normal(0, 0.01, size=(len(truth), n_sensors, 1, 20, 3))
    weight = np.ones(joints.shape[:-1])
    ids = [f"s{k:02d}" for k in range(n_sensors)]
    cal = RuntimeCalibrator("robust")
    for sensor_id in ids:
        cal.add_sensor(sensor_id)
    for f in range(len(joints)):
        cal.update(f * TICK_NS, ids, joints[f], weight[f], ids[0])
    assert cal.moves_detected >= 1
    assert cal.state("s05") == CalibrationState.LOCKED
    estimate = cal.world_from_sensor(ids)
    got = np.linalg.inv(estimate[0]) @ estimate[5]
    want = np.linalg.inv(moved[0]) @ moved[5]
    assert 1000.0 * np.linalg.norm(got[:3, 3] - want[:3, 3]) <= 50.0


def test_the_pose_graph_of_many_sensors_solves_sparse_as_the_dense_least_squares(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    rng = np.random.default_rng(20)
    n = 20
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.random(n, random_state=3).as_matrix()
    poses[:, :3, 3] = rng.normal(size=(n, 3))
    i, j = np.triu_indices(n, k=1)
    keep = rng.uniform(size=len(i)) < 0.4
    i, j = i[keep], j[keep]
    relative = np.linalg.inv(poses[i]) @ poses[j]
    noisy_r = Rotation.from_rotvec(rng.normal(0, 0.01, size=(len(i), 3))).as_matrix() @ relative[:, :3, :3]
    noisy_t = relative[:, :3, 3] + rng.normal(0, 0.01, size=(len(i), 3))
    information = rng.uniform(1.0, 10.0, size=len(i))
    sparse_poses, reached, *_ = posegraph.solve_pose_graph(n, i, j, noisy_r, noisy_t, information, {0: poses[0]})
    monkeypatch.setattr(posegraph, "_LARGE_GRAPH", 10_000)
    dense_poses, *_ = posegraph.solve_pose_graph(n, i, j, noisy_r, noisy_t, information, {0: poses[0]})
    assert reached.all()
    np.testing.assert_allclose(sparse_poses, dense_poses, atol=1e-9)
    assert np.abs(sparse_poses[:, :3, 3] - poses[:, :3, 3]).max() < 0.1  # and near the truth
