"""The per-joint merge: Table 2 and the confidence-weighted average."""

from __future__ import annotations

import numpy as np
import pytest
from skeletons import standing_skeleton

from mocap_hub.merge import (
    UNSEEN_HOLD_S,
    UNSEEN_SETTLE_S,
    agreement_update,
    facing_weight,
    impose_bone_lengths,
    joint_angles_deg,
    merge_table,
    merge_weighted,
    project_bone_lengths,
    settle_steps,
    settle_unseen_joints,
    unseen_weights,
    variance_weight,
)
from shared.kinematics import bone_lengths
from shared.topology import LOWER_BODY_JOINTS, UNIFORM, UPPER_BODY_JOINTS, JointStatus

T, INF, U = JointStatus.TRACKED, JointStatus.INFERRED, JointStatus.UNKNOWN
HAND_L = UNIFORM.index("HandLeft")
KNEE_R = UNIFORM.index("KneeRight")


def _views(n_sensors: int, rng: np.random.Generator, noise_m: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    truth = standing_skeleton()
    joints = truth + rng.normal(0.0, noise_m, size=(1, n_sensors, 20, 3))
    return joints, np.full((1, n_sensors, 20), T, dtype=np.int8)


def test_facing_weight_falls_to_zero_at_the_limit() -> None:
    w = facing_weight([0.0, 50.0, 100.0, 170.0, np.nan])
    assert w[0] == pytest.approx(1.0)
    assert w[1] == pytest.approx(0.5)
    assert w[2] < 1e-5 and w[3] == w[2] and w[4] == w[2]


def test_joint_angles_use_alpha_above_and_beta_below() -> None:
    angles = joint_angles_deg(np.array([10.0]), np.array([-40.0]))[0]
    np.testing.assert_allclose(angles[UPPER_BODY_JOINTS], 10.0)
    np.testing.assert_allclose(angles[LOWER_BODY_JOINTS], 40.0)
    assert angles[UNIFORM.index("Spine")] == pytest.approx(25.0)


def test_weighted_merge_averages_noise_and_favours_face_on(rng: np.random.Generator) -> None:
    joints, status = _views(3, rng, noise_m=0.03)
    truth = standing_skeleton()
    available = np.ones((1, 3), dtype=bool)
    result = merge_weighted(joints, status, np.zeros((1, 3)), np.zeros((1, 3)), available)
    single_err = np.linalg.norm(joints[0] - truth, axis=-1).mean(axis=1)
    fused_err = np.linalg.norm(result.joints_m[0] - truth, axis=-1).mean()
    assert fused_err < single_err.min()
    assert result.sources.shape == (1, 20, 3) and result.sources.all()
    np.testing.assert_array_equal(result.status, T)
    np.testing.assert_allclose(result.confidence, 1.0)
    # A sensor seeing the actor side-on counts by the inverse of its error variance: a sixth of a face-on one.
    side = np.array([[0.0, 90.0, 0.0]])
    exact, _ = _views(3, rng)
    exact[0, 1] += 0.03
    result = merge_weighted(exact, status, side, side, available)
    w_side = variance_weight(90.0, T)
    assert w_side == pytest.approx((20.0**2 + 15.0**2) / (60.0**2 + 15.0**2))
    shift = result.joints_m[0] - standing_skeleton()
    expected = 0.03 * w_side / (2.0 + w_side)
    assert np.all((shift > 0.8 * expected) & (shift < 1.01 * expected))
    # With the paper-like cos^2 falloff a sensor past 90 deg barely counts beside a face-on one.
    skewed = joints.copy()
    skewed[0, 1] += 0.5
    beyond = np.array([[0.0, 95.0, 0.0]])
    result = merge_weighted(skewed, status, beyond, beyond, available, facing="cos2")
    assert np.abs(result.joints_m[0] - joints[0, [0, 2]].mean(axis=0)).max() < 0.01
    assert not result.sources[0, :, 1].any()
    with pytest.raises(ValueError, match="facing"):
        merge_weighted(joints, status, beyond, beyond, available, facing="cos")


def test_weighted_merge_drops_an_outlying_sensor_joint(rng: np.random.Generator) -> None:
    joints, status = _views(4, rng, noise_m=0.01)
    joints[0, 3, HAND_L] += np.array([0.6, 0.0, 0.0])  # one sensor's hand is 60 cm off
    result = merge_weighted(joints, status, np.zeros((1, 4)), np.zeros((1, 4)), np.ones((1, 4), dtype=bool))
    truth = standing_skeleton()
    assert np.linalg.norm(result.joints_m[0, HAND_L] - truth[HAND_L]) < 0.05
    assert not result.sources[0, HAND_L, 3]


def test_weighted_merge_uses_inferred_or_far_views_only_when_nothing_else(rng: np.random.Generator) -> None:
    joints, status = _views(2, rng)
    joints[0, 1] += 0.2
    status[0, 0, KNEE_R] = INF
    status[0, 1, HAND_L] = U
    joints[0, 1, HAND_L] = np.nan
    alpha = np.array([[0.0, 150.0]])
    result = merge_weighted(joints, status, alpha, alpha, np.ones((1, 2), dtype=bool), facing="cos2")
    # The hand: only sensor 0 has it. The knee: sensor 0 infers it, sensor 1 tracks it but sees the back.
    np.testing.assert_allclose(result.joints_m[0, HAND_L], joints[0, 0, HAND_L])
    assert result.sources[0, KNEE_R].tolist() == [True, False]
    # By the error model a tracked joint seen from behind (50 mm, flip-repaired) beats an inferred guess (80 mm).
    result = merge_weighted(joints, status, alpha, alpha, np.ones((1, 2), dtype=bool))
    np.testing.assert_allclose(result.joints_m[0, HAND_L], joints[0, 0, HAND_L])
    assert result.sources[0, KNEE_R].tolist() == [False, True]
    assert variance_weight(150.0, T) > variance_weight(0.0, INF) > 0.0 == variance_weight(0.0, U)
    # Nobody at all: NaN and unknown.
    result = merge_weighted(joints, status, alpha, alpha, np.zeros((1, 2), dtype=bool))
    assert np.isnan(result.joints_m).all() and (result.status == U).all() and (result.confidence == 0).all()


def test_weighted_merge_counts_calibration_health_and_agreement(rng: np.random.Generator) -> None:
    joints, status = _views(2, rng)
    joints[0, 1] += 0.05
    zeros, ok = np.zeros((1, 2)), np.ones((1, 2), dtype=bool)
    healthy_first = merge_weighted(joints, status, zeros, zeros, ok, sensor_health=np.array([1.0, 0.0]))
    np.testing.assert_allclose(healthy_first.joints_m[0], joints[0, 0])
    agreeing_second = merge_weighted(joints, status, zeros, zeros, ok, agreement=np.array([[0.0, 1.0]]))
    np.testing.assert_allclose(agreeing_second.joints_m[0], joints[0, 1])
    with pytest.raises(ValueError, match="available"):
        merge_weighted(joints, status, zeros, zeros, ok[:, :1])


def test_table_status_before_rank_and_rank_rules(rng: np.random.Generator) -> None:
    joints, status = _views(3, rng)
    joints[0, 1] += 0.1
    joints[0, 2] += 0.2
    ok = np.ones((1, 3), dtype=bool)
    # rank 1 beats rank 2: sensor 0 alone.
    result = merge_table(joints, status, [[1, 2, 2]], [[1, 2, 2]], ok, [0])
    np.testing.assert_allclose(result.joints_m[0], joints[0, 0])
    # rank 2 is averaged with the other rank-2 sensors.
    result = merge_table(joints, status, [[3, 2, 2]], [[3, 2, 2]], ok, [1])
    np.testing.assert_allclose(result.joints_m[0], joints[0, 1:].mean(axis=0))
    # Status before rank: a tracked rank-4 joint beats an inferred rank-1 one; with nobody tracking, the
    # top-ranked sensor's inferred guess.
    status[0, 0, HAND_L] = INF
    status[0, 2, HAND_L] = U
    result = merge_table(joints, status, [[1, 4, 4]], [[1, 4, 4]], ok, [0])
    np.testing.assert_allclose(result.joints_m[0, HAND_L], joints[0, 1, HAND_L])
    status[0, 1, HAND_L] = INF
    result = merge_table(joints, status, [[1, 4, 4]], [[1, 4, 4]], ok, [0])
    np.testing.assert_allclose(result.joints_m[0, HAND_L], joints[0, 0, HAND_L])
    assert result.status[0, HAND_L] == INF


def test_table_alpha_governs_the_upper_body_and_beta_the_lower(rng: np.random.Generator) -> None:
    joints, status = _views(2, rng)
    joints[0, 1] += 0.1
    ok = np.ones((1, 2), dtype=bool)
    # Sensor 0 faces the upper body best, sensor 1 the lower body (the actor twists).
    result = merge_table(joints, status, [[1, 3]], [[3, 1]], ok, [0])
    np.testing.assert_allclose(result.joints_m[0, UPPER_BODY_JOINTS], joints[0, 0, UPPER_BODY_JOINTS])
    np.testing.assert_allclose(result.joints_m[0, LOWER_BODY_JOINTS], joints[0, 1, LOWER_BODY_JOINTS])


def test_table_rank3_ignores_the_far_side_when_something_else_has_it(rng: np.random.Generator) -> None:
    joints, status = _views(2, rng)
    # Sensor 0 sees the actor turned 50 deg (rank 3): the left side is farther along its +Z.
    local = standing_skeleton(yaw_deg=50.0)[None, None].repeat(2, axis=1)
    status[0, 1, :] = INF  # sensor 1 only guesses, but is the top-ranked sensor
    joints[0, 1] += 0.1
    result = merge_table(joints, status, [[3, 1]], [[3, 1]], np.ones((1, 2), dtype=bool), [1], joints_sensor_m=local)
    left_far = local[0, 0, UNIFORM.index("ShoulderLeft"), 2] > local[0, 0, UNIFORM.index("ShoulderRight"), 2]
    far_hand = HAND_L if left_far else UNIFORM.index("HandRight")
    near_hand = UNIFORM.index("HandRight") if left_far else HAND_L
    np.testing.assert_allclose(result.joints_m[0, far_hand], joints[0, 1, far_hand])
    np.testing.assert_allclose(result.joints_m[0, near_hand], joints[0, 0, near_hand])


def test_agreement_update_moves_toward_the_tick() -> None:
    got = agreement_update(np.array([[1.0, 1.0, 0.5]]), np.array([[0.0, 0.08, np.nan]]), rate=0.5, scale_m=0.08)
    np.testing.assert_allclose(got, [[1.0, 0.75, 0.5]])
    # by default only gross disagreement counts: a side view's honest 0.1 m keeps most of its weight
    got = agreement_update(np.array([[1.0, 1.0]]), np.array([[0.1, 0.6]]), rate=1.0)
    assert got[0, 0] > 0.85 and got[0, 1] < 0.25


def test_bone_projection_spreads_the_correction(rng: np.random.Generator) -> None:
    """Lengths come near the target while joints stay near where they were: the correction is shared by both
    ends of each bone rather than walked out to the extremities; unknown joints stay unknown."""
    truth = standing_skeleton()
    target = bone_lengths(truth)
    noisy = truth + rng.normal(0.0, 0.02, size=(4, 20, 3))
    noisy[0, HAND_L] = np.nan
    out = project_bone_lengths(noisy, target, rounds=12)
    assert np.isnan(out[0, HAND_L]).all() and np.isfinite(out[1:]).all()
    before = np.abs(bone_lengths(noisy) - target)
    after = np.abs(bone_lengths(out) - target)
    known = np.isfinite(before)
    assert np.nanmean(after[known]) < 0.5 * np.nanmean(before[known])
    moved = np.linalg.norm(out - noisy, axis=-1)
    assert np.nanmax(moved) < 0.05
    np.testing.assert_allclose(project_bone_lengths(truth, target), truth, atol=1e-12)  # nothing to fix


def test_imposed_lengths_the_same_whether_the_walk_is_one_product_or_level_by_level(rng: np.random.Generator) -> None:
    """Skeletons with every joint known take the one-product walk; a batch with an unknown joint takes the
    level-by-level walk for all: the known skeletons come out the same, with the target lengths."""
    truth = standing_skeleton()
    target = bone_lengths(truth) * 1.1
    noisy = truth + rng.normal(0.0, 0.02, size=(3, 20, 3))
    whole = impose_bone_lengths(noisy, target)
    holed = noisy.copy()
    holed[2, HAND_L] = np.nan
    partial = impose_bone_lengths(holed, target)
    np.testing.assert_allclose(partial[:2], whole[:2], atol=1e-12)
    np.testing.assert_allclose(bone_lengths(whole), np.broadcast_to(target, (3, 19)), atol=1e-9)
    assert np.isnan(partial[2, HAND_L]).all() and np.isfinite(np.delete(partial[2], HAND_L, axis=0)).all()


def test_bone_projection_of_no_skeletons_and_of_a_zero_length_bone() -> None:
    """No persons give no skeletons; a bone whose two joints coincide leaves the rounds that skip it (without a
    division warning) and still comes out finite."""
    truth = standing_skeleton()
    target = bone_lengths(truth)
    assert impose_bone_lengths(np.zeros((0, 20, 3)), np.zeros((0, 19))).shape == (0, 20, 3)
    collapsed = truth.copy()[None]
    collapsed[0, HAND_L] = collapsed[0, UNIFORM.index("WristLeft")]
    out = project_bone_lengths(collapsed, target)
    assert np.isfinite(out).all()
    np.testing.assert_allclose(np.delete(out[0], HAND_L, axis=0), np.delete(truth, HAND_L, axis=0), atol=0.03)


def test_unseen_joints_are_held_then_settle() -> None:
    """A joint without a view is held for UNSEEN_HOLD_S, then settles over UNSEEN_SETTLE_S; one never seen
    (inf) is at rest at once."""
    hold, settle = UNSEEN_HOLD_S, UNSEEN_SETTLE_S
    ages = np.array([-np.inf, 0.0, hold, hold + 0.5 * settle, hold + settle, 10.0, np.inf])
    np.testing.assert_allclose(unseen_weights(ages), [0.0, 0.0, 0.0, 0.5, 1.0, 1.0, 1.0])


def test_a_leg_settles_under_its_hip_and_a_never_seen_arm_is_placed() -> None:
    """Settled, a knee hangs under its hip and the ankle carries on the thigh, at their bone lengths, and the
    foot points forward, toe down; half settled, the knee is half way. A hand that was seen stays where it was
    held (arms do not settle); a hand never seen (NaN) is placed on its forearm. The trunk never moves."""
    truth = standing_skeleton()  # facing -Z
    lengths = bone_lengths(truth)[None]
    hip, knee, ankle, foot = (UNIFORM.index(n) for n in ("HipRight", "KneeRight", "AnkleRight", "FootRight"))
    wrist = UNIFORM.index("WristLeft")
    held = truth.copy()[None]
    held[0, [knee, ankle, foot]] += np.array([0.0, 0.2, -0.3])  # the leg last seen raised forward
    held[0, HAND_L] += np.array([0.0, 0.25, 0.0])
    weight = np.zeros((1, 20))
    weight[0, [knee, ankle, foot, HAND_L]] = 1.0
    out = settle_unseen_joints(held, weight, lengths)[0]
    thigh, shin = np.linalg.norm(truth[knee] - truth[hip]), np.linalg.norm(truth[ankle] - truth[knee])
    np.testing.assert_allclose(out[knee], truth[hip] + [0.0, -thigh, 0.0], atol=1e-12)
    np.testing.assert_allclose(out[ankle], out[knee] + [0.0, -shin, 0.0], atol=1e-12)
    toe = out[foot] - out[ankle]
    assert toe[2] < -0.05 and toe[1] < 0.0 and abs(toe[0]) < 1e-9
    np.testing.assert_allclose(out[HAND_L], held[0, HAND_L])
    untouched = [j for j in range(20) if j not in (knee, ankle, foot)]
    np.testing.assert_allclose(out[untouched], held[0, untouched])

    weight[0] = 0.0
    weight[0, knee] = 0.5
    half = settle_unseen_joints(held, weight, lengths)[0]
    np.testing.assert_allclose(half[knee], 0.5 * (held[0, knee] + out[knee]), atol=1e-12)

    never = truth.copy()[None]
    never[0, HAND_L] = np.nan
    placed = settle_unseen_joints(never, np.zeros((1, 20)), lengths)[0]
    forearm = truth[wrist] - truth[UNIFORM.index("ElbowLeft")]
    hand_length = np.linalg.norm(truth[HAND_L] - truth[wrist])
    np.testing.assert_allclose(placed[HAND_L], truth[wrist] + hand_length * forearm / np.linalg.norm(forearm),
                               atol=1e-12)  # fmt: skip
    assert np.isfinite(placed).all()


@pytest.mark.parametrize("rate_hz", [30.0, 120.0])
def test_a_settling_joint_is_where_its_weight_says_at_any_tick_rate(rate_hz: float) -> None:
    """Each tick moves a joint from the last tick's output (already part of the way): the steps compound to
    unseen_weights of its time unseen, so the knee is half way at UNSEEN_HOLD_S + UNSEEN_SETTLE_S / 2 at 30 Hz
    and at 120 Hz alike, and at rest by the end."""
    truth = standing_skeleton()
    lengths = bone_lengths(truth)[None]
    knee, ankle, foot = (UNIFORM.index(n) for n in ("KneeRight", "AnkleRight", "FootRight"))
    held = truth.copy()[None]
    held[0, [knee, ankle, foot]] += np.array([0.0, 0.2, -0.3])
    rest = settle_unseen_joints(held, np.where(np.arange(20) == knee, 1.0, 0.0)[None], lengths)[0, knee]
    unseen = np.zeros((1, 20), dtype=bool)
    unseen[0, [knee, ankle, foot]] = True
    out = held
    tick_s = 1.0 / rate_hz
    for k in range(1, int((UNSEEN_HOLD_S + UNSEEN_SETTLE_S) * rate_hz) + 2):
        out = settle_unseen_joints(out, settle_steps(unseen, np.full((1, 20), k * tick_s), tick_s), lengths)
        share = float(unseen_weights(np.array(k * tick_s)))
        np.testing.assert_allclose(out[0, knee], held[0, knee] + share * (rest - held[0, knee]), atol=1e-9)
    np.testing.assert_allclose(out[0, knee], rest, atol=1e-12)


def test_a_joint_settles_only_once_its_whole_limb_is_unseen() -> None:
    """A knee behind a chair, its ankle and foot seen, does not move; once the ankle and foot are lost too, the
    knee is timed from then, not from its own loss."""
    knee, ankle, foot = (UNIFORM.index(n) for n in ("KneeRight", "AnkleRight", "FootRight"))
    unseen = np.zeros((1, 20), dtype=bool)
    unseen[0, knee] = True
    long_ago = np.full((1, 20), 5.0)
    assert (settle_steps(unseen, long_ago, 1 / 30)[0, knee]) == 0.0
    unseen[0, [ankle, foot]] = True
    ages = long_ago.copy()
    ages[0, [ankle, foot]] = UNSEEN_HOLD_S + 0.5 * UNSEEN_SETTLE_S
    steps = settle_steps(unseen, ages, 1 / 30)
    assert 0.0 < steps[0, knee] < 0.2 and steps[0, knee] == steps[0, ankle]
    assert steps[0, HAND_L] == 0.0  # seen


def test_a_never_seen_foot_of_a_skeleton_without_a_forward_hangs() -> None:
    """Hips that coincide and no shoulders give no forward direction: a never-seen foot then hangs from its ankle
    (no division warning: the suite runs with warnings as errors)."""
    truth = standing_skeleton()
    lengths = bone_lengths(truth)[None]
    joints = truth.copy()[None]
    ankle, foot = UNIFORM.index("AnkleRight"), UNIFORM.index("FootRight")
    joints[0, UNIFORM.index("HipLeft")] = joints[0, UNIFORM.index("HipRight")]
    joints[0, [UNIFORM.index("ShoulderLeft"), UNIFORM.index("ShoulderRight"), foot]] = np.nan
    out = settle_unseen_joints(joints, np.zeros((1, 20)), lengths)[0]
    foot_length = np.linalg.norm(truth[foot] - truth[ankle])
    np.testing.assert_allclose(out[foot], out[ankle] + [0.0, -foot_length, 0.0], atol=1e-12)
