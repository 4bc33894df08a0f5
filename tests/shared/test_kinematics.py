"""The angle set, forward kinematics, confidence angles, ranks and bone lengths (sections 4.3, 4.4, 4.6).

Property tests draw a seed with hypothesis (derandomised, so CI is reproducible) and build a batch of random poses
from it with numpy, so each example checks many poses at once.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from shared.kinematics import (
    ROOT_REFERENCE,
    AngleSet,
    body_measurements,
    bone_lengths,
    confidence_angles,
    decompose,
    default_bone_lengths,
    estimate_bone_lengths,
    forward_kinematics,
    rank_from_angle,
    rotate,
    tracked_bone_lengths,
    uniform_skeleton,
)
from shared.topology import (
    BONE_CHILD,
    BONE_GRANDPARENT,
    BONE_LEVELS,
    BONE_OF_JOINT,
    BONE_PARENT,
    N_BONES,
    PARENT_BONE,
    ROOT,
    UNIFORM,
    JointStatus,
    mirror_uniform,
)

J = UNIFORM.index
TRACKED = JointStatus.TRACKED
INFERRED = JointStatus.INFERRED
UNKNOWN = JointStatus.UNKNOWN
SEEDS = st.integers(min_value=0, max_value=2**32 - 1)
PROPERTY = settings(max_examples=60, deadline=None, derandomize=True)
CLIP = Path(__file__).resolve().parents[2] / "mocap_node" / "sim" / "motions" / "131_01.bvh"


# --- Building poses -----------------------------------------------------------------------------------------------


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _random_perpendicular(rng: np.random.Generator, a: np.ndarray) -> np.ndarray:
    v = rng.normal(size=a.shape)
    return _unit(v - np.sum(v * a, axis=-1, keepdims=True) * a)


def build_skeleton(root_m: np.ndarray, directions: np.ndarray, lengths_m: np.ndarray) -> np.ndarray:
    """(N, 20, 3) joints from the Spine position (N, 3), unit bone directions (N, 19, 3) and lengths (19,)."""
    joints = np.empty((*root_m.shape[:-1], 20, 3))
    joints[..., ROOT, :] = root_m
    for level in BONE_LEVELS:
        for k in level:
            joints[..., BONE_CHILD[k], :] = (
                joints[..., BONE_PARENT[k], :] + lengths_m[k] * directions[..., k, :]
            )
    return joints


def random_poses(rng: np.random.Generator, n: int, lengths_m: np.ndarray) -> np.ndarray:
    """(n, 20, 3) random skeletons; about a third of the bones are nearly or exactly collinear with their parent
    bone, continuing straight on (theta near pi) or folding back onto it (theta near 0), at distances from the
    collinear case from 0 to 1e-2 rad, including around the collinearity threshold."""
    directions = _unit(rng.normal(size=(n, N_BONES, 3)))
    for level in BONE_LEVELS:
        for k in level:
            a = (
                np.broadcast_to(ROOT_REFERENCE, (n, 3))
                if PARENT_BONE[k] < 0
                else -directions[:, PARENT_BONE[k]]
            )
            mode = rng.integers(0, 6, size=n)  # 0, 1: straight on; 2, 3: folded back; else random
            eps = np.where(rng.random(n) < 0.2, 0.0, 10.0 ** rng.uniform(-12, -2, size=n))
            sign = np.where(mode < 2, -1.0, 1.0)[:, None]  # straight on: b = -a
            near = _unit(sign * a + eps[:, None] * _random_perpendicular(rng, a))
            directions[:, k] = np.where((mode < 4)[:, None], near, directions[:, k])
    root_m = rng.uniform([-2, -1, 0.5], [2, 1, 5], size=(n, 3))
    return build_skeleton(root_m, directions, lengths_m)


def all_tracked(shape: tuple[int, ...]) -> np.ndarray:
    return np.full((*shape, 20), TRACKED, dtype=np.int8)


def standing_skeleton() -> np.ndarray:
    """(20, 3) a person standing 2.5 m in front of the sensor, facing it (facing -Z), arms a little out, leaning
    forward 8 degrees. The actor's left is the sensor's right: -X."""
    half = {
        "Spine": (0, 0, 0), "HipCenter": (0, -0.10, 0), "ShoulderCenter": (0, 0.38, 0), "Head": (0, 0.58, 0),
        "ShoulderLeft": (-0.18, 0.33, 0.01), "ElbowLeft": (-0.25, 0.07, 0.02), "WristLeft": (-0.28, -0.17, -0.05),
        "HandLeft": (-0.29, -0.25, -0.07), "HipLeft": (-0.09, -0.15, 0), "KneeLeft": (-0.10, -0.57, -0.02),
        "AnkleLeft": (-0.10, -0.97, 0.02), "FootLeft": (-0.11, -1.02, -0.10),
    }  # fmt: skip
    joints = np.zeros((20, 3))
    for name, p in half.items():
        joints[J(name)] = p
        if name.endswith("Left"):
            joints[J(name.replace("Left", "Right"))] = (-p[0], p[1], p[2])
    lean = Rotation.from_euler("x", -8, degrees=True)  # head toward the sensor (-Z)
    return lean.apply(joints) + np.array([0.1, 0.2, 2.5])


def yawed(joints: np.ndarray, psi_deg: np.ndarray) -> np.ndarray:
    """Rotate skeletons (20, 3) about the vertical axis through their spine by psi_deg (...,): (..., 20, 3)."""
    spine = joints[ROOT]
    rotations = Rotation.from_euler("y", np.ravel(psi_deg)[:, None], degrees=True)
    out = np.stack([r.apply(joints - spine) + spine for r in rotations])
    return out.reshape(*np.shape(psi_deg), 20, 3)


# --- Angle set and forward kinematics -------------------------------------------------------------------------------


@PROPERTY
@given(seed=SEEDS)
def test_decompose_then_rebuild_reproduces_every_joint(seed: int) -> None:
    rng = np.random.default_rng(seed)
    lengths_m = default_bone_lengths(rng.uniform(1.2, 2.1))
    joints = random_poses(rng, 200, lengths_m)
    status = all_tracked((200,))
    angles = decompose(joints, status)
    assert angles.valid.all()
    assert np.all((angles.theta_rad >= 0) & (angles.theta_rad <= np.pi))
    np.testing.assert_allclose(np.linalg.norm(angles.axis, axis=-1), 1.0, atol=1e-12)
    rebuilt, rebuilt_status = forward_kinematics(joints[:, ROOT], angles, lengths_m, joints, status)
    np.testing.assert_allclose(rebuilt, joints, atol=1e-5, rtol=0)
    assert np.abs(rebuilt - joints).max() < 1e-6  # near-collinear axes cost ~1e-8 m; the rest is rounding
    np.testing.assert_array_equal(rebuilt_status, status)


@PROPERTY
@given(seed=SEEDS)
def test_rebuilt_raw_skeleton_has_uniform_lengths_and_raw_directions(seed: int) -> None:
    rng = np.random.default_rng(seed)
    uniform_m = default_bone_lengths(1.75)
    raw_lengths_m = uniform_m * rng.uniform(0.6, 1.5, size=N_BONES)  # another actor, a noisy sensor
    raw = random_poses(rng, 200, raw_lengths_m)
    rebuilt, status = uniform_skeleton(raw, all_tracked((200,)), uniform_m)
    np.testing.assert_allclose(bone_lengths(rebuilt), np.broadcast_to(uniform_m, (200, N_BONES)), atol=1e-9)

    def directions(j: np.ndarray) -> np.ndarray:
        return _unit(j[:, BONE_CHILD] - j[:, BONE_PARENT])

    # bones just above the collinearity threshold get their axis from a ~1e-9 cross product: ~1e-8 rad off
    np.testing.assert_allclose(directions(rebuilt), directions(raw), atol=1e-7, rtol=0)
    np.testing.assert_allclose(rebuilt[:, ROOT], raw[:, ROOT], atol=0)
    assert np.all(status == TRACKED)


@PROPERTY
@given(seed=SEEDS)
def test_rotvec_round_trip_rebuilds_the_same_skeleton(seed: int) -> None:
    # The wire carries the angle set as axis-angle vectors (AngleSet.rotvec): rebuilding from them must agree.
    rng = np.random.default_rng(seed)
    lengths_m = default_bone_lengths(1.75)
    joints = random_poses(rng, 100, lengths_m)
    status = all_tracked((100,))
    angles = decompose(joints, status)
    again = AngleSet.from_rotvec(angles.rotvec, angles.valid)
    rebuilt, _ = forward_kinematics(joints[:, ROOT], again, lengths_m, joints, status)
    np.testing.assert_allclose(rebuilt, joints, atol=1e-6, rtol=0)


def test_exactly_collinear_bones_rebuild() -> None:
    # A T-pose with straight arms and legs: every limb bone exactly continues its parent (theta = pi).
    lengths_m = default_bone_lengths(1.75)
    directions = np.zeros((1, N_BONES, 3))
    down, up, x = np.array([0, -1.0, 0]), np.array([0, 1.0, 0]), np.array([1.0, 0, 0])
    for k, c in enumerate(BONE_CHILD):
        name = UNIFORM.joint_names[c]
        if name in ("HipCenter",) or name.startswith(("Knee", "Ankle")):
            directions[0, k] = down
        elif name in ("ShoulderCenter", "Head"):
            directions[0, k] = up
        elif name.startswith(("Hip", "Foot")):
            directions[0, k] = x if "Right" in name else -x
        else:  # the whole arm along one line
            directions[0, k] = x if "Right" in name else -x
    joints = build_skeleton(np.array([[0.0, 1.0, 2.0]]), directions, lengths_m)
    angles = decompose(joints, all_tracked((1,)))
    straight = [J(n) for n in ("ElbowLeft", "WristLeft", "HandLeft", "Head")]
    np.testing.assert_allclose(angles.theta_rad[0, BONE_OF_JOINT[straight]], np.pi, atol=1e-12)
    rebuilt, _ = forward_kinematics(joints[:, ROOT], angles, lengths_m, joints, all_tracked((1,)))
    np.testing.assert_allclose(rebuilt, joints, atol=1e-12)


def test_root_bones_along_the_reference_axis_rebuild() -> None:
    # Lying on the back facing the sensor's axis: Spine -> HipCenter along +Z, the root reference itself.
    joints = standing_skeleton()
    lying = Rotation.from_euler("x", 90, degrees=True).apply(joints - joints[ROOT]) + joints[ROOT]
    hip_bone = BONE_OF_JOINT[J("HipCenter")]
    direction = _unit(lying[J("HipCenter")] - lying[ROOT])
    assert abs(abs(direction @ ROOT_REFERENCE) - 1) < 0.05
    lying[J("HipCenter")] = lying[ROOT] + ROOT_REFERENCE * 0.1  # exactly along the reference
    status = all_tracked(())
    angles = decompose(lying, status)
    assert angles.theta_rad[hip_bone] == pytest.approx(0.0, abs=1e-12)
    rebuilt, _ = forward_kinematics(lying[ROOT], angles, bone_lengths(lying), lying, status)
    np.testing.assert_allclose(rebuilt, lying, atol=1e-12)


def test_angle_set_matches_the_paper_definition() -> None:
    joints = standing_skeleton()
    angles = decompose(joints, all_tracked(()))
    elbow = BONE_OF_JOINT[J("WristLeft")]  # the angle at the elbow, between upper arm and forearm
    a = _unit(joints[J("ShoulderLeft")] - joints[J("ElbowLeft")])
    b = _unit(joints[J("WristLeft")] - joints[J("ElbowLeft")])
    assert angles.theta_rad[elbow] == pytest.approx(np.arccos(a @ b), abs=1e-12)
    np.testing.assert_allclose(angles.axis[elbow], _unit(np.cross(a, b)), atol=1e-12)
    np.testing.assert_allclose(rotate(a, angles.axis[elbow], angles.theta_rad[elbow]), b, atol=1e-12)
    hips = BONE_OF_JOINT[J("HipCenter")]
    b_root = _unit(joints[J("HipCenter")] - joints[ROOT])
    assert angles.theta_rad[hips] == pytest.approx(np.arccos(ROOT_REFERENCE @ b_root), abs=1e-12)


def test_pointing_example_hand_tracked_wrist_and_elbow_inferred() -> None:
    # Section 4.3: the hand is tracked but the wrist and elbow are inferred (occluded by the pointing hand).
    joints = standing_skeleton()
    status = all_tracked(())
    status[[J("ElbowLeft"), J("WristLeft")]] = INFERRED
    angles = decompose(joints, status)
    touching = {
        k
        for k in range(N_BONES)
        if {BONE_GRANDPARENT[k], BONE_PARENT[k], BONE_CHILD[k]} & {J("ElbowLeft"), J("WristLeft")}
    }
    assert {UNIFORM.joint_names[BONE_CHILD[k]] for k in touching} == {"ElbowLeft", "WristLeft", "HandLeft"}
    for k in range(N_BONES):
        assert angles.valid[k] == (k not in touching), UNIFORM.joint_names[BONE_CHILD[k]]
    invalid = ~angles.valid
    np.testing.assert_array_equal(angles.theta_rad[invalid], 0.0)

    other_lengths = default_bone_lengths(1.5)
    rebuilt, rebuilt_status = forward_kinematics(joints[ROOT], angles, other_lengths, joints, status)
    for name in ("ElbowLeft", "WristLeft", "HandLeft"):
        np.testing.assert_array_equal(rebuilt[J(name)], joints[J(name)])  # the raw position
        assert rebuilt_status[J(name)] == INFERRED  # not tracked, the hand included
    others = [j for j in range(20) if j not in (J("ElbowLeft"), J("WristLeft"), J("HandLeft"))]
    assert np.all(rebuilt_status[others] == TRACKED)
    # the right arm is rebuilt with the other lengths
    assert np.linalg.norm(rebuilt[J("WristRight")] - rebuilt[J("ElbowRight")]) == pytest.approx(
        other_lengths[BONE_OF_JOINT[J("WristRight")]], abs=1e-12
    )


def test_forward_kinematics_keeps_unknown_joints_unknown_and_nan_safe() -> None:
    joints = standing_skeleton()
    status = all_tracked(())
    joints[J("FootRight")] = np.nan
    status[J("FootRight")] = UNKNOWN
    status[J("KneeLeft")] = INFERRED
    angles = decompose(joints, status)
    assert not angles.valid[BONE_OF_JOINT[J("FootRight")]]
    assert not angles.valid[BONE_OF_JOINT[J("AnkleLeft")]]  # its middle joint is inferred
    rebuilt, rebuilt_status = forward_kinematics(joints[ROOT], angles, default_bone_lengths(), joints, status)
    assert np.isnan(rebuilt[J("FootRight")]).all()
    assert rebuilt_status[J("FootRight")] == UNKNOWN
    assert rebuilt_status[J("KneeLeft")] == INFERRED
    assert np.isfinite(np.delete(rebuilt, J("FootRight"), axis=0)).all()


def test_a_bone_whose_parent_bone_is_invalid_starts_from_the_raw_parent() -> None:
    # ShoulderCenter inferred: the upper arm's angle is invalid, the forearm's is valid (its three joints are
    # tracked). The rebuilt wrist hangs off the raw elbow at the uniform length along the raw forearm.
    joints = standing_skeleton()
    status = all_tracked(())
    status[J("ShoulderCenter")] = INFERRED
    lengths_m = default_bone_lengths(2.0)
    rebuilt, rebuilt_status = uniform_skeleton(joints, status, lengths_m)
    np.testing.assert_array_equal(rebuilt[J("ElbowLeft")], joints[J("ElbowLeft")])
    forearm = BONE_OF_JOINT[J("WristLeft")]
    want = joints[J("ElbowLeft")] + lengths_m[forearm] * _unit(
        joints[J("WristLeft")] - joints[J("ElbowLeft")]
    )
    np.testing.assert_allclose(rebuilt[J("WristLeft")], want, atol=1e-12)
    assert rebuilt_status[J("WristLeft")] == TRACKED
    assert rebuilt_status[J("ElbowLeft")] == INFERRED


@PROPERTY
@given(seed=SEEDS)
def test_rebuild_needs_raw_positions_only_where_the_angle_is_invalid(seed: int) -> None:
    # The wire carries raw positions only for joints whose bone has no valid angle (shared.packets): the hub's
    # rebuild from that, NaN elsewhere (the root included, it travels as root_m), must equal the full rebuild.
    rng = np.random.default_rng(seed)
    raw = random_poses(rng, 100, default_bone_lengths(1.7) * rng.uniform(0.8, 1.2, N_BONES))
    status = rng.choice(np.array([TRACKED] * 6 + [INFERRED, UNKNOWN], dtype=np.int8), size=(100, 20))
    raw[status == UNKNOWN] = np.nan
    angles = decompose(raw, status)
    lengths_m = default_bone_lengths(1.8)
    full, full_status = forward_kinematics(raw[:, ROOT], angles, lengths_m, raw, status)
    bone_valid = np.zeros((100, 20), dtype=bool)
    bone_valid[:, BONE_CHILD] = angles.valid
    sent = np.where((bone_valid | (np.arange(20) == ROOT))[..., None], np.nan, raw)
    from_wire, wire_status = forward_kinematics(raw[:, ROOT], angles, lengths_m, sent, status)
    np.testing.assert_array_equal(np.isnan(from_wire), np.isnan(full))
    np.testing.assert_allclose(from_wire, full, atol=1e-12)
    np.testing.assert_array_equal(wire_status, full_status)
    assert 0.2 < angles.valid.mean() < 0.9  # a mix of valid and invalid bones was exercised

    # Section 4.4 with any mix of statuses: a bone with a valid angle has the uniform length and the raw
    # direction and its joint is tracked; any other joint keeps its raw position and is at most inferred.
    valid = angles.valid
    rebuilt_lengths = bone_lengths(full)
    np.testing.assert_allclose(
        rebuilt_lengths[valid], np.broadcast_to(lengths_m, valid.shape)[valid], atol=1e-9
    )
    raw_dir = _unit(raw[:, BONE_CHILD] - raw[:, BONE_PARENT])
    full_dir = _unit(full[:, BONE_CHILD] - full[:, BONE_PARENT])
    np.testing.assert_allclose(full_dir[valid], raw_dir[valid], atol=1e-7, rtol=0)
    child_status = full_status[:, BONE_CHILD]
    assert np.all(child_status[valid] == TRACKED)
    np.testing.assert_array_equal(child_status[~valid], np.minimum(status[:, BONE_CHILD], INFERRED)[~valid])
    np.testing.assert_array_equal(full[:, BONE_CHILD][~valid], raw[:, BONE_CHILD][~valid])
    np.testing.assert_array_equal(full_status[:, ROOT], status[:, ROOT])


def test_coincident_tracked_joints_give_an_invalid_bone_without_warnings() -> None:
    joints = standing_skeleton()
    joints[J("HandLeft")] = joints[J("WristLeft")]  # a zero-length bone cannot have a direction
    angles = decompose(joints, all_tracked(()))
    assert not angles.valid[BONE_OF_JOINT[J("HandLeft")]]
    assert angles.valid.sum() == N_BONES - 1
    rebuilt, status = forward_kinematics(
        joints[ROOT], angles, default_bone_lengths(), joints, all_tracked(())
    )
    assert status[J("HandLeft")] == INFERRED
    np.testing.assert_array_equal(rebuilt[J("HandLeft")], joints[J("HandLeft")])


def test_leading_axes_broadcast_over_frames_bodies_and_sensors() -> None:
    rng = np.random.default_rng(11)
    lengths_m = default_bone_lengths(1.75)
    shape = (3, 2, 4)  # frames, bodies, sensors
    raw = random_poses(rng, int(np.prod(shape)), lengths_m * rng.uniform(0.8, 1.2, N_BONES)).reshape(
        *shape, 20, 3
    )
    status = rng.choice(np.array([TRACKED, TRACKED, TRACKED, INFERRED], dtype=np.int8), size=(*shape, 20))
    per_sensor_lengths = default_bone_lengths(1.6) * rng.uniform(0.9, 1.1, size=(4, N_BONES))

    angles = decompose(raw, status)
    assert angles.theta_rad.shape == (*shape, N_BONES)
    assert angles.axis.shape == (*shape, N_BONES, 3)
    rebuilt, rebuilt_status = forward_kinematics(raw[..., ROOT, :], angles, per_sensor_lengths, raw, status)
    alpha, beta = confidence_angles(raw, status)
    assert rebuilt.shape == (*shape, 20, 3)
    assert alpha.shape == beta.shape == shape
    assert bone_lengths(raw).shape == (*shape, N_BONES)
    for f, b, s in np.ndindex(*shape):
        one_angles = decompose(raw[f, b, s], status[f, b, s])
        np.testing.assert_array_equal(one_angles.valid, angles.valid[f, b, s])
        one, one_status = forward_kinematics(
            raw[f, b, s, ROOT], one_angles, per_sensor_lengths[s], raw[f, b, s], status[f, b, s]
        )
        np.testing.assert_allclose(rebuilt[f, b, s], one, atol=1e-12)
        np.testing.assert_array_equal(rebuilt_status[f, b, s], one_status)
        one_alpha, one_beta = confidence_angles(raw[f, b, s], status[f, b, s])
        np.testing.assert_allclose([alpha[f, b, s], beta[f, b, s]], [one_alpha, one_beta], atol=1e-12)


@pytest.mark.parametrize(
    ("call", "shape"),
    [
        (lambda: decompose(np.zeros((19, 3)), np.zeros(19)), r"\(19, 3\)"),
        (lambda: decompose(np.zeros((5, 20, 2)), np.zeros((5, 20))), r"\(5, 20, 2\)"),
        (lambda: decompose(np.zeros((5, 20, 3)), np.zeros((5, 19))), r"\(5, 19\)"),
        (lambda: decompose(np.zeros(60), np.zeros(20)), r"\(60,\)"),
        (lambda: uniform_skeleton(np.zeros((20, 3)), np.zeros(21), np.ones(19)), r"\(21,\)"),
        (lambda: confidence_angles(np.zeros((2, 3))), r"\(2, 3\)"),
        (lambda: confidence_angles(np.zeros((20, 3)), np.zeros((2, 20))), r"\(2, 20\)"),
        (lambda: bone_lengths(np.zeros((4, 25, 3))), r"\(4, 25, 3\)"),
        (lambda: tracked_bone_lengths(np.zeros((20, 3)), np.zeros(3)), r"\(3,\)"),
        (
            lambda: forward_kinematics(
                np.zeros(3),
                decompose(np.zeros((20, 3)), np.zeros(20)),
                np.ones(19),
                np.zeros((20, 4)),
                np.zeros(20),
            ),
            r"\(20, 4\)",
        ),
        (
            lambda: forward_kinematics(
                np.zeros(3),
                decompose(np.zeros((20, 3)), np.zeros(20)),
                np.ones(18),
                np.zeros((20, 3)),
                np.zeros(20),
            ),
            r"\(18,\)",
        ),
    ],
)
def test_bad_shapes_raise_value_error_naming_the_shape(call: Callable[[], object], shape: str) -> None:
    with pytest.raises(ValueError, match=shape):
        call()


# --- Confidence angles and ranks -------------------------------------------------------------------------------------


def test_face_on_skeleton_has_zero_angles() -> None:
    alpha, beta = confidence_angles(standing_skeleton())
    assert alpha == pytest.approx(0.0, abs=1e-9)
    assert beta == pytest.approx(0.0, abs=1e-9)


def test_yaw_gives_alpha_and_beta_equal_to_psi() -> None:
    psi_deg = np.linspace(-84.9, 84.9, 341)
    alpha, beta = confidence_angles(yawed(standing_skeleton(), psi_deg))
    np.testing.assert_allclose(alpha, psi_deg, atol=0.5)
    np.testing.assert_allclose(beta, psi_deg, atol=0.5)
    # counter-clockwise seen from above (+Y) is positive: a turn toward the sensor's +X
    assert alpha[-1] > 80 and beta[0] < -80


def _wrap_deg(x: np.ndarray) -> np.ndarray:
    return (np.asarray(x) + 180.0) % 360.0 - 180.0


def test_yaw_shifts_alpha_and_beta_by_psi_on_cmu_poses() -> None:
    # Realistic, asymmetric poses: 20 frames of the CMU walk, put 2.5 m in front of a sensor facing it.
    from shared.readers.bvh import cmu_uniform, load_bvh

    room = cmu_uniform(load_bvh(CLIP))[::50]
    sensor_from_room = Rotation.from_euler(
        "y", 180, degrees=True
    )  # the CMU actor faces +Z, the sensor looks at it
    poses = sensor_from_room.apply(room.reshape(-1, 3)).reshape(room.shape)
    poses += np.array([0.0, 0.0, 2.5]) - poses[:, ROOT : ROOT + 1].mean(axis=0)
    alpha0, beta0 = confidence_angles(poses)
    assert np.isfinite(alpha0).all() and np.isfinite(beta0).all()
    rng = np.random.default_rng(5)
    for psi in rng.uniform(-85, 85, size=12):
        turned = np.stack([yawed(p, np.array(psi)) for p in poses])
        alpha, beta = confidence_angles(turned)
        np.testing.assert_allclose(_wrap_deg(alpha - alpha0), psi, atol=0.5)
        np.testing.assert_allclose(_wrap_deg(beta - beta0), psi, atol=0.5)


def test_mirrored_labels_turn_the_angles_by_180() -> None:
    # A tracker that reports the actor mirrored (left and right swapped) sees the body's normal reversed.
    psi_deg = np.array([-60.0, -10.0, 0.0, 25.0, 70.0])
    joints = yawed(standing_skeleton(), psi_deg)
    status = all_tracked((5,))
    mirrored, mirrored_status = mirror_uniform(joints, status)
    alpha, beta = confidence_angles(mirrored, mirrored_status)
    np.testing.assert_allclose(_wrap_deg(alpha - psi_deg - 180), 0.0, atol=1e-6)
    np.testing.assert_allclose(_wrap_deg(beta - psi_deg - 180), 0.0, atol=1e-6)


def test_unknown_torso_joints_make_the_angle_nan() -> None:
    joints = np.stack([standing_skeleton()] * 3)
    status = all_tracked((3,))
    status[0, J("ShoulderLeft")] = UNKNOWN
    status[1, J("HipRight")] = UNKNOWN
    status[2, J("HandLeft")] = UNKNOWN  # not part of either triangle
    alpha, beta = confidence_angles(joints, status)
    assert np.isnan(alpha[0]) and np.isfinite(beta[0])
    assert np.isfinite(alpha[1]) and np.isnan(beta[1])
    assert np.isfinite(alpha[2]) and np.isfinite(beta[2])
    status[:, J("ShoulderLeft")] = INFERRED  # inferred still counts
    assert np.isfinite(confidence_angles(joints, status)[0]).all()
    np.testing.assert_array_equal(rank_from_angle(alpha), [4, 1, 1])


def _table1(angle: float) -> int:
    magnitude = abs(angle)
    if not np.isfinite(magnitude):
        return 4
    return 1 if magnitude < 10 else 2 if magnitude < 30 else 3 if magnitude < 60 else 4


def test_rank_table_boundaries() -> None:
    angles = np.array([0, 9.999, 10, -10, 29.9, 30, -59.99, 60, -60, 90, 180, np.nan, np.inf, -np.inf])
    np.testing.assert_array_equal(rank_from_angle(angles), [_table1(a) for a in angles])
    np.testing.assert_array_equal(rank_from_angle(angles), [1, 1, 2, 2, 2, 3, 3, 4, 4, 4, 4, 4, 4, 4])
    assert rank_from_angle(angles).dtype == np.int8
    assert rank_from_angle(5.0).shape == ()
    assert rank_from_angle(np.zeros((2, 3, 4))).shape == (2, 3, 4)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(angle=st.floats(allow_nan=True, allow_infinity=True, width=64))
def test_rank_follows_table1(angle: float) -> None:
    assert int(rank_from_angle(angle)) == _table1(angle)


# --- Bone lengths ---------------------------------------------------------------------------------------------------


def test_default_bone_lengths_scale_with_height() -> None:
    base = default_bone_lengths()
    assert base.shape == (N_BONES,)
    np.testing.assert_allclose(default_bone_lengths(1.4), base * 1.4 / 1.75)
    leg = base[BONE_OF_JOINT[[J("KneeLeft"), J("AnkleLeft")]]].sum()
    assert 0.7 < leg < 0.95
    # symmetric left and right
    np.testing.assert_array_equal(base[BONE_OF_JOINT[UNIFORM.mirror[BONE_CHILD]]], base)
    with pytest.raises(ValueError, match=r"3\.0"):
        default_bone_lengths(3.0)


def test_estimate_bone_lengths_takes_the_median_of_tracked_frames() -> None:
    rng = np.random.default_rng(3)
    true_m = default_bone_lengths(1.8)
    frames = np.stack([random_poses(rng, 1, true_m * rng.uniform(0.97, 1.03, N_BONES))[0] for _ in range(31)])
    status = all_tracked((31,))
    frames[:5, J("HandLeft")] += 0.5  # outliers, but tracked: the median ignores them
    status[5:, J("FootRight")] = INFERRED  # tracked in 5 frames only
    estimate = estimate_bone_lengths(frames, status)
    foot = BONE_OF_JOINT[J("FootRight")]
    np.testing.assert_allclose(np.delete(estimate, foot), np.delete(true_m, foot), rtol=0.03)
    assert np.isfinite(estimate[foot])
    status[:, J("FootRight")] = INFERRED
    assert np.isnan(estimate_bone_lengths(frames, status)[foot])

    # frames along another axis, counted from either end: (bodies, frames, 20, 3)
    bodies = np.stack([frames, frames])
    bodies_status = np.stack([status, status])
    for axis in (1, -3):
        np.testing.assert_array_equal(
            estimate_bone_lengths(bodies, bodies_status, frame_axis=axis),
            np.stack([estimate_bone_lengths(frames, status)] * 2),
        )


def test_tracked_bone_lengths_need_both_ends_tracked() -> None:
    joints = standing_skeleton()
    status = all_tracked(())
    status[J("ElbowLeft")] = INFERRED
    lengths = tracked_bone_lengths(joints, status)
    assert np.isnan(lengths[BONE_OF_JOINT[[J("ElbowLeft"), J("WristLeft")]]]).all()
    assert np.isfinite(np.delete(lengths, BONE_OF_JOINT[[J("ElbowLeft"), J("WristLeft")]])).all()


def test_inputs_are_never_written_and_any_array_like_is_accepted() -> None:
    joints = np.stack([standing_skeleton()] * 2)
    status = all_tracked((2,))
    status[1, J("ElbowRight")] = INFERRED
    lengths_m = default_bone_lengths(1.6)
    for array in (joints, status, lengths_m):
        array.setflags(write=False)  # writing into an input would raise
    angles = decompose(joints, status)
    rebuilt, rebuilt_status = forward_kinematics(joints[:, ROOT], angles, lengths_m, joints, status)
    alpha, beta = confidence_angles(joints, status)
    np.testing.assert_allclose([alpha, beta], 0.0, atol=1e-9)
    assert np.isfinite(estimate_bone_lengths(joints, status)).all()
    # float32 arrays and nested lists give the same answers
    rebuilt32, _ = uniform_skeleton(joints.astype(np.float32), status.astype(np.uint8), lengths_m)
    np.testing.assert_allclose(rebuilt32, rebuilt, atol=1e-6)
    listed, listed_status = uniform_skeleton(joints.tolist(), status.tolist(), lengths_m.tolist())
    np.testing.assert_array_equal(listed, rebuilt)
    np.testing.assert_array_equal(listed_status, rebuilt_status)
    assert rebuilt.dtype == np.float64 and rebuilt_status.dtype == np.int8


def test_a_bone_without_a_known_length_falls_back_to_the_raw_joint() -> None:
    joints = standing_skeleton()
    lengths_m = default_bone_lengths()
    lengths_m[BONE_OF_JOINT[J("ElbowLeft")]] = np.nan
    rebuilt, status = uniform_skeleton(joints, all_tracked(()), lengths_m)
    tracked = status == TRACKED
    assert np.isfinite(rebuilt[tracked]).all()  # a tracked joint always has a position
    np.testing.assert_array_equal(rebuilt[J("ElbowLeft")], joints[J("ElbowLeft")])
    assert status[J("ElbowLeft")] == INFERRED


# --- The node's measuring pass ---------------------------------------------------------------------------------------


def _reference_angle_set(joints: np.ndarray, status: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Section 4.3 written out with np.cross and np.linalg.norm over the (..., 3) axis: theta, axis, valid bits."""
    reference = np.where(
        (BONE_GRANDPARENT >= 0)[:, None],
        joints[..., np.maximum(BONE_GRANDPARENT, 0), :] - joints[..., BONE_PARENT, :],
        ROOT_REFERENCE,
    )
    a = reference / np.linalg.norm(reference, axis=-1, keepdims=True)
    b = _unit(joints[..., BONE_CHILD, :] - joints[..., BONE_PARENT, :])
    cross = np.cross(a, b)
    sin = np.linalg.norm(cross, axis=-1)
    tracked = status == TRACKED
    valid = tracked[..., BONE_PARENT] & tracked[..., BONE_CHILD]
    valid &= tracked[..., np.maximum(BONE_GRANDPARENT, 0)] | (BONE_GRANDPARENT < 0)
    with np.errstate(invalid="ignore"):  # exactly collinear bones: no axis to measure
        axis = cross / sin[..., None]
    return np.arctan2(sin, np.sum(a * b, axis=-1)), axis, valid


@PROPERTY
@given(seed=SEEDS)
def test_decompose_matches_the_definition_written_out(seed: int) -> None:
    rng = np.random.default_rng(seed)
    joints = random_poses(rng, 40, default_bone_lengths() * rng.uniform(0.8, 1.2, N_BONES))
    status = rng.choice(np.array([TRACKED, TRACKED, TRACKED, INFERRED], dtype=np.int8), size=(40, 20))
    theta, axis, valid = _reference_angle_set(joints, status)
    angles = decompose(joints, status)
    np.testing.assert_array_equal(angles.valid, valid)
    np.testing.assert_allclose(angles.theta_rad[valid], theta[valid], rtol=0, atol=1e-12)
    measured_axis = np.abs(np.sin(theta)) > 1e-6  # elsewhere the axis is chosen, not measured
    np.testing.assert_allclose(angles.axis[valid & measured_axis], axis[valid & measured_axis], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(angles.theta_rad[~valid], 0.0)
    np.testing.assert_allclose(np.linalg.norm(angles.axis, axis=-1), 1.0, atol=1e-12)


@pytest.mark.parametrize("lead", [(), (1,), (4,), (6,), (3, 7)])  # 21 skeletons: past the cached index sizes
def test_body_measurements_are_exactly_the_three_functions(lead: tuple[int, ...]) -> None:
    rng = np.random.default_rng(31 + len(lead))
    n = int(np.prod(lead))
    joints = random_poses(rng, n, default_bone_lengths()).reshape(*lead, 20, 3)
    status = rng.choice(np.array([TRACKED, TRACKED, INFERRED, UNKNOWN], dtype=np.int8), size=(*lead, 20))
    joints[(status == UNKNOWN) & (rng.random(status.shape) < 0.5)] = np.nan
    if n:  # coincident joints: a zero-length bone and a degenerate body plane
        joints.reshape(n, 20, 3)[0, J("HandLeft")] = joints.reshape(n, 20, 3)[0, J("WristLeft")]
        joints.reshape(n, 20, 3)[-1, J("ShoulderLeft")] = joints.reshape(n, 20, 3)[-1, J("ShoulderCenter")]
    measured = body_measurements(joints, status)
    angles = decompose(joints, status)
    alpha, beta = confidence_angles(joints, status)
    np.testing.assert_array_equal(measured.rotvec, angles.rotvec)
    np.testing.assert_array_equal(measured.valid, angles.valid)
    np.testing.assert_array_equal(measured.bone_length_m, tracked_bone_lengths(joints, status))
    np.testing.assert_array_equal(measured.alpha_deg, alpha)
    np.testing.assert_array_equal(measured.beta_deg, beta)
    assert measured.rotvec.shape == (*lead, N_BONES, 3) and measured.alpha_deg.shape == lead


def test_few_and_many_skeletons_measure_alike_and_without_warnings() -> None:
    # Up to 16 skeletons gather by cached flat indices, more by per-skeleton indices: the same numbers either way.
    rng = np.random.default_rng(41)
    joints = random_poses(rng, 40, default_bone_lengths())
    status = rng.choice(np.array([TRACKED, TRACKED, INFERRED, UNKNOWN], dtype=np.int8), size=(40, 20))
    joints[0, J("ElbowLeft")] = np.inf  # tracked but not finite: no angle, no warning (warnings are errors)
    joints[1, J("Head")] = joints[1, J("ShoulderCenter")]
    many = body_measurements(joints, status)
    for start in range(0, 40, 8):
        few = body_measurements(joints[start : start + 8], status[start : start + 8])
        for got, want in zip(few, many, strict=True):
            np.testing.assert_array_equal(got, want[start : start + 8])
    assert not many.valid[0, BONE_OF_JOINT[J("ElbowLeft")]]
    assert not many.valid[1, BONE_OF_JOINT[J("Head")]]
    angles = decompose(joints, status)
    one_by_one = np.stack([decompose(j, s).axis for j, s in zip(joints, status, strict=True)])
    np.testing.assert_array_equal(angles.axis, one_by_one)
    assert angles.axis.flags.c_contiguous and angles.theta_rad.flags.c_contiguous
