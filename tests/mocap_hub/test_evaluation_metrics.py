"""Evaluation metrics on cases with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocap_hub.evaluation import metrics
from shared.kinematics import default_bone_lengths
from shared.topology import ROOT, UNIFORM

RNG = np.random.default_rng(1234)


def _skeletons(t: int = 50) -> np.ndarray:
    """(T, 20, 3) a plausible standing skeleton, facing +Z, with small random motion."""
    base = np.zeros((20, 3))
    names = UNIFORM.joint_names
    layout = {
        "HipCenter": (0, 0.95, 0), "Spine": (0, 1.15, 0), "ShoulderCenter": (0, 1.45, 0), "Head": (0, 1.65, 0),
        "ShoulderLeft": (0.2, 1.42, 0), "ElbowLeft": (0.3, 1.15, 0), "WristLeft": (0.32, 0.9, 0),
        "HandLeft": (0.33, 0.82, 0), "ShoulderRight": (-0.2, 1.42, 0), "ElbowRight": (-0.3, 1.15, 0),
        "WristRight": (-0.32, 0.9, 0), "HandRight": (-0.33, 0.82, 0), "HipLeft": (0.1, 0.92, 0),
        "KneeLeft": (0.11, 0.5, 0.02), "AnkleLeft": (0.11, 0.08, 0), "FootLeft": (0.11, 0.02, 0.1),
        "HipRight": (-0.1, 0.92, 0), "KneeRight": (-0.11, 0.5, 0.02), "AnkleRight": (-0.11, 0.08, 0),
        "FootRight": (-0.11, 0.02, 0.1),
    }  # fmt: skip
    for name, xyz in layout.items():
        base[names.index(name)] = xyz
    return base + RNG.normal(0.0, 0.002, size=(t, 20, 3))


def test_mpjpe_of_truth_shifted_by_10_mm_is_10_mm() -> None:
    truth = _skeletons()
    shift = RNG.normal(size=3)
    shifted = truth + 0.010 * shift / np.linalg.norm(shift)
    errors = metrics.joint_errors_m(shifted, truth)
    assert metrics.mpjpe_mm(errors) == pytest.approx(10.0, abs=1e-9)
    np.testing.assert_allclose(metrics.frame_mpjpe_mm(errors), 10.0, atol=1e-9)
    for value in metrics.mpjpe_per_group_mm(errors).values():
        assert value == pytest.approx(10.0, abs=1e-9)


def test_mpjpe_leaves_unknown_joints_out_and_groups_separate() -> None:
    truth = _skeletons(4)
    estimate = truth.copy()
    estimate[:, UNIFORM.index("HandLeft"), 0] += 0.08  # one joint of the left arm off by 80 mm
    estimate[:, UNIFORM.index("Head")] = np.nan
    errors = metrics.joint_errors_m(estimate, truth)
    assert metrics.mpjpe_mm(errors) == pytest.approx(80.0 / 19.0, abs=1e-9)
    groups = metrics.mpjpe_per_group_mm(errors)
    assert groups["left_arm"] == pytest.approx(20.0, abs=1e-9)
    assert groups["right_arm"] == pytest.approx(0.0, abs=1e-9)
    assert metrics.pck(errors, 0.10) == 1.0
    assert metrics.pck(errors, 0.05) == pytest.approx(18.0 / 19.0)
    assert math.isnan(metrics.mpjpe_mm(np.full((3, 20), np.nan)))


def test_yaw_relative_to_a_sensor_is_zero_face_on_and_signed() -> None:
    truth = _skeletons(1)  # faces +Z
    assert metrics.yaw_to_sensor_deg(truth, (0.0, 1.0, 3.0))[0] == pytest.approx(0.0, abs=1.0)
    turned = Rotation.from_euler("y", 40.0, degrees=True).apply(truth.reshape(-1, 3)).reshape(truth.shape)
    a = metrics.yaw_to_sensor_deg(turned, (0.0, 1.0, 3.0))[0]
    b = metrics.yaw_to_sensor_deg(truth, (-3.0 * math.sin(math.radians(40)), 1.0, 3.0 * math.cos(math.radians(40))))[0]
    assert abs(a) == pytest.approx(40.0, abs=1.5)
    assert a == pytest.approx(b, abs=1.5)  # turning the actor one way = moving the sensor the other way
    assert abs(metrics.yaw_to_sensor_deg(truth, (0.0, 1.0, -3.0))[0]) == pytest.approx(180.0, abs=1.0)


def _bins_from_per_bin(per_bin_mm: np.ndarray, mirrored_bins: tuple[int, ...] = ()) -> metrics.YawBins:
    """Synthetic frames: 3 per 10 deg bin, every joint off by that bin's error."""
    lo = -180.0 + 10.0 * np.arange(36)
    yaw = np.repeat(lo + 5.0, 3)
    errors = np.repeat(per_bin_mm / 1000.0, 3)[:, None] * np.ones((1, 20))
    mirrored = np.isin(np.repeat(np.arange(36), 3), mirrored_bins)
    return metrics.yaw_bins(errors, yaw, mirrored)


def test_yaw_bins_average_their_frames() -> None:
    per_bin = np.linspace(10.0, 80.0, 36)
    bins = _bins_from_per_bin(per_bin)
    np.testing.assert_allclose(bins.mpjpe_mm, per_bin, atol=1e-9)
    assert bins.frames.tolist() == [3] * 36
    assert bins.width_deg == 10.0
    assert bins.lo_deg[18] == 0.0


def test_reliability_range_on_synthetic_per_bin_errors() -> None:
    lo = -180.0 + 10.0 * np.arange(36)
    centre = lo + 5.0
    # error grows with |yaw|; threshold 30 mm is crossed past |yaw| = 100 on the left and 60 on the right
    per_bin = np.where(centre < 0, np.where(centre > -100, 20.0, 40.0), np.where(centre < 60, 20.0, 40.0))
    result = metrics.reliability_range(_bins_from_per_bin(per_bin), 30.0)
    assert (result.lo_deg, result.hi_deg) == (-100.0, 60.0)
    assert result.half_width_deg == 60.0
    assert not result.full_circle
    everywhere = metrics.reliability_range(_bins_from_per_bin(np.full(36, 20.0)), 30.0)
    assert everywhere.full_circle and everywhere.half_width_deg == 180.0
    # a mirrored frame in the bin [20, 30) stops the right side there, whatever its error
    flipped = metrics.reliability_range(_bins_from_per_bin(np.full(36, 20.0), mirrored_bins=(20,)), 30.0)
    assert (flipped.lo_deg, flipped.hi_deg) == (-180.0, 20.0)
    none = metrics.reliability_range(_bins_from_per_bin(np.full(36, 50.0)), 30.0)
    assert (none.lo_deg, none.hi_deg) == (0.0, 0.0)


def test_empty_bins_stop_the_range_and_face_on_is_frame_weighted() -> None:
    errors = np.full((4, 20), 0.02)
    errors[2:] = 0.04
    yaw = np.array([1.0, 2.0, -3.0, 25.0])  # bin [10, 20) empty
    bins = metrics.yaw_bins(errors, yaw)
    assert metrics.reliability_range(bins, 100.0).hi_deg == 10.0
    assert metrics.face_on_mpjpe_mm(bins) == pytest.approx((20.0 * 2 + 40.0) / 3.0)


def test_mirrored_frames_find_swapped_hands() -> None:
    truth = _skeletons(6)
    estimate = truth.copy()
    estimate[3:] = truth[3:, UNIFORM.mirror]
    assert metrics.mirrored_frames(estimate, truth).tolist() == [False] * 3 + [True] * 3
    assert metrics.rate(metrics.mirrored_frames(estimate, truth)) == 0.5


def test_jitter_of_constant_velocity_is_zero_and_of_a_parabola_its_acceleration() -> None:
    dt = 1.0 / 30.0
    t = np.arange(30) * dt
    still = np.broadcast_to(_skeletons(1), (30, 20, 3))
    moving = still + (0.5 * t)[:, None, None] * np.array([1.0, 0.0, 0.0])
    assert metrics.jitter_mps2(moving, dt) == pytest.approx(0.0, abs=1e-9)
    falling = still + (0.5 * 9.81 * t**2)[:, None, None] * np.array([0.0, -1.0, 0.0])
    assert metrics.jitter_mps2(falling, dt) == pytest.approx(9.81, rel=1e-6)


def test_bone_length_std_is_zero_for_a_rigid_body_and_the_noise_for_one_stretching_bone() -> None:
    base = _skeletons(1)[0]
    frames = np.stack([Rotation.from_euler("y", a, degrees=True).apply(base) for a in range(0, 90, 5)])
    assert metrics.bone_length_std_mm(frames) == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(metrics.bone_lengths_m(base[None])[0].shape, (19,))
    hand = UNIFORM.index("HandLeft")
    stretched = frames.copy()
    direction = base[hand] - base[UNIFORM.index("WristLeft")]
    stretched[::2, hand] += 0.01 * direction / np.linalg.norm(direction)  # one bone alternates +-5 mm
    assert metrics.bone_length_std_mm(stretched) == pytest.approx(5.0 / 19.0, rel=0.05)
    assert len(default_bone_lengths()) == 19


def test_rigid_error_of_a_known_perturbation() -> None:
    truth = np.eye(4)
    truth[:3, :3] = Rotation.from_euler("yx", [30.0, 10.0], degrees=True).as_matrix()
    truth[:3, 3] = (1.0, 0.5, 2.0)
    estimate = truth.copy()
    estimate[:3, :3] = Rotation.from_rotvec([0.0, 0.0, math.radians(2.0)]).as_matrix() @ truth[:3, :3]
    estimate[:3, 3] += (0.03, 0.04, 0.0)
    rotation_deg, translation_mm = metrics.rigid_error(np.stack([estimate, np.full((4, 4), np.nan)]), truth)
    assert rotation_deg[0] == pytest.approx(2.0, abs=1e-6)
    assert translation_mm[0] == pytest.approx(50.0, abs=1e-6)
    assert math.isnan(rotation_deg[1]) and math.isnan(translation_mm[1])


def test_rigid_fit_recovers_a_transform_and_refuses_too_few_points(rng: np.random.Generator) -> None:
    truth = np.eye(4)
    truth[:3, :3] = Rotation.from_euler("zyx", [20.0, -35.0, 5.0], degrees=True).as_matrix()
    truth[:3, 3] = (0.4, -1.0, 2.5)
    source = rng.normal(0.0, 0.5, (40, 3))
    target = source @ truth[:3, :3].T + truth[:3, 3]
    np.testing.assert_allclose(metrics.rigid_fit(source, target), truth, atol=1e-9)
    # a reflection fits mirrored points better, but is not a pose: the fit stays a rotation
    mirrored = target * np.array([1.0, 1.0, -1.0])
    assert np.linalg.det(metrics.rigid_fit(source, mirrored)[:3, :3]) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="rigid_fit"):
        metrics.rigid_fit(source[:2], target[:2])
    on_a_line = np.outer(np.arange(5.0), [1.0, 2.0, 0.5])
    with pytest.raises(ValueError, match="on a line"):
        metrics.rigid_fit(on_a_line, on_a_line)
    with pytest.raises(ValueError, match="finite"):
        metrics.rigid_fit(np.where(np.arange(40)[:, None] == 3, np.nan, source), target)


def test_labels_swapped_finds_a_skeleton_with_left_and_right_exchanged() -> None:
    truth = _skeletons(1)[0]
    assert metrics.labels_swapped(np.stack([truth + 0.02, truth[UNIFORM.mirror]]), truth).tolist() == [False, True]
    assert not metrics.labels_swapped(np.full((20, 3), np.nan), truth)


def test_time_to_hold_and_to_first() -> None:
    t = np.arange(10.0)
    ok = np.array([0, 0, 1, 0, 1, 1, 1, 1, 1, 1], dtype=bool)
    assert metrics.time_to_hold_s(t, ok) == 4.0
    assert metrics.time_to_first_s(t, ok) == 2.0
    assert metrics.time_to_hold_s(t, ok, since_s=3.0) == 1.0
    assert math.isnan(metrics.time_to_hold_s(t, ~ok))


def test_extrinsics_stability_of_a_fixed_and_a_wobbling_transform() -> None:
    fixed = np.broadcast_to(np.eye(4), (20, 4, 4)).copy()
    fixed[:, :3, 3] = (1.0, 2.0, 3.0)
    still = metrics.extrinsics_stability(fixed)
    assert still["rotation_std_deg"] == pytest.approx(0.0, abs=1e-6)
    assert still["translation_std_mm"] == pytest.approx(0.0, abs=1e-9)
    wobble = fixed.copy()
    wobble[::2, 0, 3] += 0.004
    wobble[1::2, 0, 3] -= 0.004
    wobble[3] = np.nan  # uncalibrated: left out
    result = metrics.extrinsics_stability(wobble)
    assert result["samples"] == 19
    assert result["translation_std_mm"] == pytest.approx(4.0, rel=0.01)


def test_paper_root_distance_error() -> None:
    reference = _skeletons(10)
    assert np.allclose(metrics.root_distance_error_pct(reference, reference), 0.0)
    # the child scaled by 10% about the reference's root: every joint-to-root distance 10% off
    root = reference[:, ROOT : ROOT + 1]
    child = root + 1.1 * (reference - root)
    np.testing.assert_allclose(metrics.root_distance_error_pct(child, reference), 10.0, atol=1e-9)
    # rotating the child about the root keeps the distances: the metric cannot see that
    turned = root + np.einsum("ij,tkj->tki", Rotation.from_euler("y", 30, degrees=True).as_matrix(), reference - root)
    np.testing.assert_allclose(metrics.root_distance_error_pct(turned, reference), 0.0, atol=1e-9)
    assert metrics.first_n_mean([np.nan, 1.0, 3.0, 100.0], n=2) == 2.0


def test_agreement_and_left_right_consistency() -> None:
    fused = _skeletons(8)
    sensor = fused + np.array([0.0, 0.0, 0.03])
    assert metrics.agreement_mm(sensor, fused) == pytest.approx(30.0, abs=1e-9)
    swapped = sensor.copy()
    swapped[4:] = sensor[4:, UNIFORM.mirror]
    assert metrics.left_right_consistent(swapped, fused).tolist() == [True] * 4 + [False] * 4
    sequence = fused.copy()
    sequence[5:] = fused[5:, UNIFORM.mirror]
    assert metrics.fused_side_swaps(sequence) == 1


def test_id_swaps_counts_changes_of_actor() -> None:
    ticks = [{0: 0, 1: 1}, {0: 0, 1: 1}, {0: 1, 1: 0}, {0: 1}]
    assert metrics.id_swaps(ticks) == 2
    assert metrics.id_swaps([{0: 0}, {1: 1}, {0: 0}]) == 0


def test_bad_shapes_are_refused() -> None:
    with pytest.raises(ValueError, match="must both be"):
        metrics.joint_errors_m(np.zeros((2, 20, 3)), np.zeros((2, 19, 3)))
    with pytest.raises(ValueError, match="divide 360"):
        metrics.yaw_bins(np.zeros((2, 20)), np.zeros(2), width_deg=7.0)
    with pytest.raises(ValueError, match="4, 4"):
        metrics.rigid_error(np.zeros((3, 3)), np.eye(4))
