"""The moment form of the calibration's registration (posegraph.pair_moments and friends) against the point form,
and the calibrator's caches and mirrored-frame repair."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocap_hub.calibration import CalibrationState, CalibratorConfig, RuntimeCalibrator, _Solve
from mocap_hub.posegraph import (
    best_fit_ss_from_moments,
    edge_moments,
    kabsch,
    kabsch_from_moments,
    pair_moments,
    residual_coefficients,
    residual_ss_from_moments,
    rotation_angle_rad,
    rotation_information_from_moments,
)
from mocap_node.sim import SimulatedRoom
from shared.topology import UNIFORM

NS = 1_000_000_000
TICK_NS = NS // 30


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


def test_pair_moments_give_the_point_form_registration_for_every_pair(rng: np.random.Generator) -> None:
    n_sets, n_points = 4, 40
    points = rng.normal(size=(n_sets, n_points, 3))
    weight = rng.uniform(0.0, 1.0, size=(n_sets, n_points)) * (rng.uniform(size=(n_sets, n_points)) > 0.2)
    points = np.where(weight[..., None] > 0, points, 0.0)
    moments = pair_moments(points, weight, points, weight)
    assert moments.shape == (n_sets, n_sets, 28)
    for i in range(n_sets):
        for j in range(n_sets):
            w = weight[i] * weight[j]
            rotation, translation = kabsch(points[j][None], points[i][None], w[None])
            got_r, got_t = kabsch_from_moments(moments[i, j][None])
            np.testing.assert_allclose(got_r, rotation, atol=1e-9)
            np.testing.assert_allclose(got_t, translation, atol=1e-9)
            # the residual of any transform, and of the best one from singular values alone
            other = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
            shift = rng.normal(size=3)
            direct = (w * np.sum((points[j] @ other.T + shift - points[i]) ** 2, axis=-1)).sum()
            assert residual_ss_from_moments(moments[i, j], other, shift) == pytest.approx(direct, rel=1e-9)
            best = (w * np.sum((points[j] @ rotation[0].T + translation[0] - points[i]) ** 2, axis=-1)).sum()
            assert best_fit_ss_from_moments(moments[i, j][None])[0] == pytest.approx(best, rel=1e-8, abs=1e-12)
            # the shape of the rotation information: n_eff sum w~ (|xc|^2 I - xc xc^T)
            share = w / w.sum()
            centred = points[j] - share @ points[j]
            second = (share[:, None, None] * centred[:, :, None] * centred[:, None, :]).sum(0)
            n_eff = w.sum() ** 2 / (w**2).sum()
            want = n_eff * (np.trace(second) * np.eye(3) - second)
            np.testing.assert_allclose(rotation_information_from_moments(moments[i, j][None])[0], want, atol=1e-9)


def _static_views(world_from_sensor: dict[str, np.ndarray], seconds: float) -> tuple[np.ndarray, list[str]]:
    """(T, S, 1, 20, 3) the simulator's true actor (ideal) in each sensor's frame."""
    room = SimulatedRoom("arc3", "turntable", "ideal", seed=0)
    truth = room.truth_at(np.arange(int(seconds * 30)) * TICK_NS)[:, 0]  # (T, 20, 3)
    ids = list(world_from_sensor)
    views = []
    for sensor_id in ids:
        inverse = np.linalg.inv(world_from_sensor[sensor_id])
        views.append(truth @ inverse[:3, :3].T + inverse[:3, 3])
    return np.stack(views, axis=1)[:, :, None], ids


def _pose(yaw_deg: float, position_m: tuple[float, float, float]) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = Rotation.from_euler("y", yaw_deg, degrees=True).as_matrix()
    out[:3, 3] = position_m
    return out


POSES = {"a": _pose(180.0, (0.0, 1.0, 2.5)), "b": _pose(135.0, (-1.8, 1.0, 1.8))}


def test_report_is_cached_until_something_changes_and_poses_are_copies() -> None:
    views, ids = _static_views(POSES, 3.0)
    cal = RuntimeCalibrator()
    for sensor_id in ids:
        cal.add_sensor(sensor_id)
    for f in range(len(views)):
        cal.update(f * TICK_NS, ids, views[f], np.ones(views.shape[1:4]), "a")
    first, again = cal.report(), cal.report()
    assert [r.state for r in first] == [r.state for r in again]
    assert first[1].state == CalibrationState.LOCKED
    with pytest.raises(ValueError):
        first[1].world_from_sensor[0, 3] = 5.0  # read-only: the cache cannot be changed from outside
    poses = cal.world_from_sensor(ids)
    poses[1, 0, 3] = 5.0  # a copy
    assert cal.world_from_sensor(ids)[1, 0, 3] != 5.0
    moved = _pose(90.0, (2.0, 1.0, 0.0))
    cal.set("b", moved)
    np.testing.assert_allclose(cal.report()[1].world_from_sensor, moved)
    assert cal.report()[1].method == "manual"
    cal.method = "paper"
    assert cal.report()[0].method == "paper"


@pytest.mark.parametrize("ratio", [0.0, 0.6])
def test_mirrored_frames_are_used_swapped_back_when_the_test_is_on(ratio: float) -> None:
    """b reports the actor left/right swapped in 4 frames of 5 (a back view that claims the front): with the test
    on, b is placed as well as with clean data; off, the swapped majority misplaces it (turned half round). (At 2
    frames of 3 the clean third alone places b now, with the test off too, since the simulator's actor keeps its
    bones rigid through the clip's seam.)"""
    views, ids = _static_views(POSES, 6.0)
    swapped = views.copy()
    mirrored = np.arange(len(views)) % 5 != 0
    swapped[mirrored, 1] = views[mirrored, 1][..., UNIFORM.mirror, :]
    config = dataclasses.replace(CalibratorConfig(), mirror_fit_ratio=ratio)
    cal = RuntimeCalibrator(config=config)
    for sensor_id in ids:
        cal.add_sensor(sensor_id)
    for f in range(len(swapped)):
        cal.update(f * TICK_NS, ids, swapped[f], np.ones(swapped.shape[1:4]), "a")
    got = cal.world_from_sensor(ids)
    a_from_b = np.linalg.inv(got[0]) @ got[1]
    want = np.linalg.inv(POSES["a"]) @ POSES["b"]
    error_deg = np.degrees(rotation_angle_rad(a_from_b[:3, :3].T @ want[:3, :3]))
    error_mm = 1000.0 * np.linalg.norm(a_from_b[:3, 3] - want[:3, 3])
    print(f"mirror_fit_ratio {ratio}: b off by {error_deg:.4f} deg, {error_mm:.2f} mm")
    if ratio > 0:
        assert error_deg < 0.01 and error_mm < 0.5
    else:
        assert error_deg > 1.0 or error_mm > 20.0


def test_edge_moments_are_pair_moments_picked_pair_by_pair(rng: np.random.Generator) -> None:
    # the calibrator's store: every pair as labelled and with the source's left and right swapped, stacked
    n_sets, n_points = 5, 40
    points = rng.normal(size=(n_sets, n_points, 3))
    weight = rng.uniform(0.0, 1.0, size=(n_sets, n_points)) * (rng.uniform(size=(n_sets, n_points)) > 0.2)
    points = np.where(weight[..., None] > 0, points, 0.0)
    swap = rng.permutation(n_points)
    i, j = np.triu_indices(n_sets, k=1)
    got = edge_moments(points, weight, np.concatenate([points, points[:, swap]]),
                       np.concatenate([weight, weight[:, swap]]), np.concatenate([j, i]), np.concatenate([i, j + n_sets]))
    np.testing.assert_allclose(got[: len(i)], pair_moments(points, weight, points, weight)[j, i], rtol=1e-12, atol=1e-12)
    swapped = pair_moments(points, weight, points[:, swap], weight[:, swap])[i, j]
    np.testing.assert_allclose(got[len(i):], swapped, rtol=1e-12, atol=1e-12)


def test_residual_coefficients_give_the_residual_of_any_transform(rng: np.random.Generator) -> None:
    points = rng.normal(size=(2, 30, 3))
    weight = rng.uniform(0.0, 1.0, size=(2, 30))
    moments = pair_moments(points, weight, points, weight)[0, 1][None]
    rotation = Rotation.from_rotvec(rng.normal(size=(4, 3))).as_matrix()
    shift = rng.normal(size=(4, 3))
    want = residual_ss_from_moments(np.repeat(moments, 4, axis=0), rotation, shift)
    np.testing.assert_allclose((moments * residual_coefficients(rotation, shift)).sum(-1), want, rtol=1e-10)


@pytest.mark.parametrize("ratio", [1.0 - 1e-12, 1.0 + 1e-12])
def test_a_solve_as_good_as_the_estimate_to_rounding_is_not_taken(ratio: float) -> None:
    # a window solve over the estimate's own frames has its sigma; the round trip through the information must
    # not decide whether it counts as new frames (it did, by the last bit, before)
    cal = RuntimeCalibrator("robust")
    cal.add_sensor("a")
    cal.add_sensor("b")
    edge = np.array([cal._pair_row(0, 1)])
    sigma_deg = 5.0  # above max_solve_sigma_deg: taken only if better than the estimate
    cal._e.has[edge] = True
    cal._e.information[edge] = np.radians(sigma_deg) ** -2
    cal._e.accumulated[edge] = 6.0
    solve = _Solve(np.eye(3)[None], np.zeros((1, 3)), np.array([20.0]), np.array([12]), np.array([6]),
                   np.array([True]), np.array([sigma_deg * ratio]))
    cal._accept(1_000_000_000, edge, solve, np.array([1]))
    assert cal._e.accumulated[edge][0] == 6.0
    solve.sigma_deg[:] = sigma_deg * 0.9
    cal._accept(1_100_000_000, edge, solve, np.array([1]))
    assert cal._e.accumulated[edge][0] == 7.0
