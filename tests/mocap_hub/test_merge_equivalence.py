"""The merge's fast paths against the implementation they replaced (copied below as the oracle, commit 7d8a660):
both merge modes, the facing weights and the bone-length projection and walk give the same results to float
round-off on seeded random inputs with unknown and inferred joints, unseen sensors, no-one-sees-it joints,
several sensors and persons."""

from __future__ import annotations

import numpy as np
import pytest
from skeletons import standing_skeleton

from mocap_hub import engine as engine_module
from mocap_hub import merge
from mocap_hub.engine import EngineConfig, FusionEngine
from mocap_hub.offline import run_offline
from mocap_node.sim import SimulatedRoom
from shared.kinematics import bone_lengths
from shared.topology import (
    BONE_CHILD,
    BONE_LEVELS,
    BONE_PARENT,
    LOWER_BODY_JOINTS,
    N_BONES,
    N_UNIFORM_JOINTS,
    PARENT_BONE,
    ROOT,
    UNIFORM,
    UPPER_BODY_JOINTS,
    JointStatus,
)

# ---- the oracle: mocap_hub/merge.py as of 7d8a660, docstrings dropped -------------------------------------
_UPPER = np.zeros(N_UNIFORM_JOINTS, dtype=bool)
_UPPER[UPPER_BODY_JOINTS] = True
_LOWER = np.zeros(N_UNIFORM_JOINTS, dtype=bool)
_LOWER[LOWER_BODY_JOINTS] = True
_GOVERNING_ANGLE = np.where(_UPPER, 0, np.where(_LOWER, 1, 2)).astype(np.intp)
_SIDE = np.array([1 if "Left" in n else -1 if "Right" in n else 0 for n in UNIFORM.joint_names], dtype=np.int8)
_SHOULDER_L, _SHOULDER_R = UNIFORM.index("ShoulderLeft"), UNIFORM.index("ShoulderRight")
_HIP_L, _HIP_R = UNIFORM.index("HipLeft"), UNIFORM.index("HipRight")
SIGMA_FACE_ON_MM, SIGMA_BACK_MM, SIGMA_INFERRED_MM, BIAS_MM = 20.0, 50.0, 80.0, 15.0
STATUS_WEIGHT = np.array([0.0, 0.1, 1.0])
SOURCE_SHARE = 0.05
_BONE_FROM_JOINT = np.zeros((N_BONES, N_UNIFORM_JOINTS))
_BONE_FROM_JOINT[np.arange(N_BONES), BONE_CHILD] = 1.0
_BONE_FROM_JOINT[np.arange(N_BONES), BONE_PARENT] = -1.0
_INCIDENCE = np.ascontiguousarray(_BONE_FROM_JOINT.T)
_DEGREE = np.abs(_INCIDENCE).sum(axis=1)
_JOINT_FROM_FIX = _INCIDENCE / _DEGREE[:, None]
_PATH = np.zeros((N_UNIFORM_JOINTS, N_BONES))
for _bone in range(N_BONES):
    _up = _bone
    while _up >= 0:
        _PATH[BONE_CHILD[_bone], _up] = 1.0
        _up = int(PARENT_BONE[_up])
_TINY = 1e-300
_ONES3 = np.ones(3)


def old_joint_angles_deg(alpha_deg, beta_deg):
    a = np.abs(np.asarray(alpha_deg, dtype=np.float64))
    b = np.abs(np.asarray(beta_deg, dtype=np.float64))
    angles = np.empty((*np.broadcast_shapes(a.shape, b.shape), 3))
    angles[..., 0] = a
    angles[..., 1] = b
    angles[..., 2] = np.where(np.isnan(a), b, np.where(np.isnan(b), a, 0.5 * (a + b)))
    return angles[..., _GOVERNING_ANGLE]


def old_facing_weight(angle_deg, zero_at_deg=100.0):
    angle = np.abs(np.asarray(angle_deg, dtype=np.float64))
    scaled = np.radians(np.clip(np.where(np.isfinite(angle), angle, 180.0), 0.0, zero_at_deg) * (90.0 / zero_at_deg))
    return np.maximum(np.cos(scaled) ** 2, 1e-6)


def old_tracked_sigma_mm(angle_deg):
    x = np.minimum(angle_deg, 90.0)
    return np.where(angle_deg <= 90.0, SIGMA_FACE_ON_MM + (2.0 * SIGMA_FACE_ON_MM / 8100.0) * (x * x), SIGMA_BACK_MM)


def old_view_variance_weight(alpha_deg, beta_deg, states, health):
    a = np.abs(np.asarray(alpha_deg, dtype=np.float64))
    b = np.abs(np.asarray(beta_deg, dtype=np.float64))
    angles = np.empty((*a.shape, 3))
    angles[..., 0] = a
    angles[..., 1] = b
    angles[..., 2] = 0.5 * (np.fmax(a, b) + np.fmin(a, b))
    sigma = old_tracked_sigma_mm(angles)
    best = SIGMA_FACE_ON_MM * SIGMA_FACE_ON_MM + BIAS_MM * BIAS_MM
    inferred = np.maximum(sigma, SIGMA_INFERRED_MM)
    table = np.zeros((*a.shape, 3, 3))
    table[..., JointStatus.INFERRED, :] = best / (inferred * inferred + BIAS_MM * BIAS_MM)
    table[..., JointStatus.TRACKED, :] = best / (sigma * sigma + BIAS_MM * BIAS_MM)
    table *= health[:, None, None]
    view = np.arange(0, 9 * a.size, 9).reshape(*a.shape, 1) + _GOVERNING_ANGLE
    return np.take(table, view + np.minimum(states, 2) * 3, mode="clip")


def old_error_variance_mm2(angle_deg, status):
    sigma = old_tracked_sigma_mm(np.abs(np.asarray(angle_deg, dtype=np.float64)))
    states = np.asarray(status)
    sigma = np.where(states == JointStatus.INFERRED, np.maximum(sigma, SIGMA_INFERRED_MM), sigma)
    return np.where(states == JointStatus.UNKNOWN, np.inf, sigma * sigma + BIAS_MM * BIAS_MM)


def old_variance_weight(angle_deg, status):
    best = SIGMA_FACE_ON_MM * SIGMA_FACE_ON_MM + BIAS_MM * BIAS_MM
    return best / old_error_variance_mm2(angle_deg, status)


def old_check(joints_m, status):
    joints = np.asarray(joints_m, dtype=np.float64)
    return joints, np.asarray(status).astype(np.int8, copy=False)


def old_known_joints(joints):
    total = joints[..., 0] + joints[..., 1]
    total += joints[..., 2]
    finite = np.isfinite(total)
    return finite, (joints if finite.all() else np.where(np.isfinite(joints), joints, 0.0))


def old_weighted_sum(joints0, weight):
    return np.einsum("psj,psjk->pjk", weight, joints0), weight.sum(axis=1)


def old_finish(joints0, states, weight, quality):
    summed, total = old_weighted_sum(joints0, weight)
    divisor = np.maximum(total, _TINY)
    mean = np.where(total[..., None] > 0, summed / divisor[..., None], np.nan)
    sources = weight / divisor[:, None, :] >= SOURCE_SHARE
    fused_status = np.where(sources, states, 0).max(axis=1).astype(np.int8)
    confidence = np.clip(np.where(sources, quality, 0.0).max(axis=1), 0.0, 1.0)
    return merge.MergeResult(mean, fused_status, confidence, np.swapaxes(sources, 1, 2), weight)


def old_merge_weighted(joints_m, status, alpha_deg, beta_deg, available, sensor_health=None, agreement=None,
                       zero_at_deg=100.0, robust_scale_m=0.10, robust_rounds=2, facing="variance"):  # fmt: skip
    joints, states = old_check(joints_m, status)
    n_persons, n_sensors = joints.shape[:2]
    ok = np.asarray(available, dtype=bool)
    health = np.ones(n_sensors) if sensor_health is None else np.asarray(sensor_health, dtype=np.float64)
    agree = np.ones((n_persons, n_sensors)) if agreement is None else np.asarray(agreement, dtype=np.float64)
    finite, joints0 = old_known_joints(joints)
    if facing == "variance":
        quality = old_view_variance_weight(alpha_deg, beta_deg, states, health)
    else:
        angles = old_joint_angles_deg(alpha_deg, beta_deg)
        quality = STATUS_WEIGHT[np.clip(states, 0, 2)] * old_facing_weight(angles, zero_at_deg) * health[:, None]
    prior = np.where(finite & ok[..., None], quality * agree[..., None], 0.0)
    weight = prior
    inverse_scale2 = 1.0 / (robust_scale_m * robust_scale_m)
    for _ in range(robust_rounds):
        summed, total = old_weighted_sum(joints0, weight)
        off = joints0 - (summed / np.maximum(total, _TINY)[..., None])[:, None]
        weight = prior / (1.0 + ((off * off) @ _ONES3) * inverse_scale2)
    return old_finish(joints0, states, weight, quality)


def old_merge_table(joints_m, status, rank_upper, rank_lower, available, lead_index, joints_sensor_m=None):
    joints, states = old_check(joints_m, status)
    n_sensors = joints.shape[1]
    ok = np.asarray(available, dtype=bool)
    ru = np.asarray(rank_upper, dtype=np.int8)
    rl = np.asarray(rank_lower, dtype=np.int8)
    lead = np.asarray(lead_index, dtype=np.intp)
    rank = np.where(_UPPER, ru[..., None], np.where(_LOWER, rl[..., None], np.minimum(ru, rl)[..., None]))
    finite, joints0 = old_known_joints(joints)
    present = finite & ok[..., None]
    tracked = present & (states == JointStatus.TRACKED)
    inferred = present & (states == JointStatus.INFERRED)
    far_side = np.zeros_like(tracked)
    if joints_sensor_m is not None:
        local = np.asarray(joints_sensor_m, dtype=np.float64)
        upper_left_far = local[..., _SHOULDER_L, 2] > local[..., _SHOULDER_R, 2]
        lower_left_far = local[..., _HIP_L, 2] > local[..., _HIP_R, 2]
        left_far = np.where(_UPPER, upper_left_far[..., None], lower_left_far[..., None])
        far_side = np.where(_SIDE > 0, left_far, np.where(_SIDE < 0, ~left_far, False))
    rank3_far = tracked & (rank == 3) & far_side
    big = np.int16(99)
    priority = np.where(tracked, rank.astype(np.int16), big)
    priority = np.where(rank3_far, np.int16(7), priority)
    priority = np.where(tracked & (rank == 4), np.int16(5), priority)
    is_lead = np.arange(n_sensors)[None, :] == lead[:, None]
    inferred_priority = np.where(is_lead[..., None], np.int16(6), np.int16(8))
    priority = np.where(inferred & ~tracked, inferred_priority, priority)
    best = priority.min(axis=1, keepdims=True)
    chosen = (priority == best) & (best < big)
    weight = chosen.astype(np.float64)
    quality = np.where(tracked, 1.0 / rank.astype(np.float64), np.where(inferred, 0.1, 0.0))
    return old_finish(joints0, states, weight, quality)


def old_bone_vectors(joints):
    d = _BONE_FROM_JOINT @ joints
    return d, np.sqrt((d * d) @ _ONES3)


def old_project_bone_lengths(joints_m, bone_length_m, rounds=12):
    joints = np.asarray(joints_m, dtype=np.float64)
    lengths = np.asarray(bone_length_m, dtype=np.float64)
    known = np.isfinite(joints)
    everything = bool(known.all()) and bool(np.isfinite(lengths).all()) and bool((lengths > 0).all())
    out = joints if everything else np.where(known, joints, 0.0)
    acting = True
    if not everything:
        joint_known = np.all(known, axis=-1)
        acting = joint_known[..., BONE_CHILD] & joint_known[..., BONE_PARENT] & np.isfinite(lengths) & (lengths > 0)
        lengths = np.where(acting, lengths, 0.0)
    half = 0.5 * lengths
    if everything and rounds > 0:
        fast = old_project_known(out, half, rounds)
        if fast is not None:
            return fast
    for _ in range(rounds):
        d, norm = old_bone_vectors(out)
        if everything and norm.min() > 1e-9:
            fix = (half / norm - 0.5)[..., None] * d
        else:
            live = acting & (norm > 1e-9)
            fix = np.where(live[..., None], (half / np.where(live, norm, 1.0) - 0.5)[..., None] * d, 0.0)
        out = out + _JOINT_FROM_FIX @ fix
    return out if everything else np.where(known, out, joints)


def old_project_known(joints, half, rounds):
    if joints.size == 0:
        return joints
    out = joints
    norms = []
    with np.errstate(divide="ignore", invalid="ignore"):
        for _ in range(rounds):
            d = _BONE_FROM_JOINT @ out
            norm = np.sqrt(np.vecdot(d, d))
            norms.append(norm)
            out = out + _JOINT_FROM_FIX @ ((half / norm - 0.5)[..., None] * d)
    return out if np.min(norms) > 1e-9 else None


def old_impose_bone_lengths(joints_m, bone_length_m, rounds=12):
    if rounds > 0:
        joints_m = old_project_bone_lengths(joints_m, bone_length_m, rounds)
    lengths = np.asarray(bone_length_m, dtype=np.float64)
    finite = np.isfinite(joints_m)
    known = bool(finite.all()) and bool(np.isfinite(lengths).all())
    d, norm = old_bone_vectors(joints_m if known else np.where(finite, joints_m, 0.0))
    if known and (norm > 1e-9).all():
        step = d * (lengths / norm)[..., None]
        return joints_m[..., ROOT : ROOT + 1, :] + _PATH @ step
    d = joints_m[..., BONE_CHILD, :] - joints_m[..., BONE_PARENT, :]
    norm = np.sqrt(np.sum(d * d, axis=-1, keepdims=True))
    with np.errstate(invalid="ignore", divide="ignore"):
        step = d * (np.broadcast_to(lengths, d.shape[:-1])[..., None] / norm)
    step = np.where(norm > 1e-9, step, np.nan)
    out = joints_m.copy()
    for level in BONE_LEVELS:
        placed = out[..., BONE_PARENT[level], :] + step[..., level, :]
        out[..., BONE_CHILD[level], :] = np.where(np.isfinite(placed), placed, joints_m[..., BONE_CHILD[level], :])
    return out


# ---- random scenes ----------------------------------------------------------------------------------------
#: (persons, sensors) of the scenes: one view, the engine's 3 and 32 sensors, several persons
SHAPES = [(1, 1), (1, 3), (2, 3), (1, 7), (3, 5), (4, 32), (1, 32)]
ATOL = 1e-12


def _scene(rng: np.random.Generator, n_persons: int, n_sensors: int, holes: bool) -> dict[str, np.ndarray]:
    """Noisy views of a standing skeleton per person, with (holes) unknown and inferred joints, single NaN
    coordinates, a wild sensor, unseen sensors, a person no one sees and a joint no one has."""
    truth = standing_skeleton() + rng.normal(0.0, 0.5, size=(n_persons, 1, 1, 3))
    joints = truth + rng.normal(0.0, 0.02, size=(n_persons, n_sensors, 20, 3))
    status = np.full((n_persons, n_sensors, 20), JointStatus.TRACKED, dtype=np.int8)
    available = np.ones((n_persons, n_sensors), dtype=bool)
    if holes:
        status = rng.choice(np.array([0, 1, 2], dtype=np.int8), p=[0.15, 0.25, 0.6], size=status.shape)
        joints[rng.random(status.shape) < 0.1] = np.nan
        joints[rng.random(joints.shape) < 0.01] = np.nan  # one coordinate unknown
        joints[:, 0] += rng.normal(0.0, 0.3, size=(n_persons, 20, 3))  # a wild sensor
        available = rng.random(available.shape) < 0.8
        joints[:, :, UNIFORM.index("HandLeft")] = np.nan  # no one has it
        if n_persons > 1:
            available[-1] = False
    alpha = rng.uniform(-180.0, 180.0, size=(n_persons, n_sensors))
    beta = alpha + rng.normal(0.0, 20.0, size=alpha.shape)
    if holes:
        alpha[rng.random(alpha.shape) < 0.15] = np.nan
        beta[rng.random(beta.shape) < 0.15] = np.nan
    health = rng.uniform(0.0, 1.0, size=n_sensors)
    health[rng.random(n_sensors) < 0.2] = 0.0
    health[rng.random(n_sensors) < 0.3] = 1.0
    agreement = rng.uniform(0.2, 1.0, size=(n_persons, n_sensors))
    rank_upper = rng.integers(1, 5, size=(n_persons, n_sensors)).astype(np.int8)
    rank_lower = np.clip(rank_upper + rng.integers(-1, 2, size=rank_upper.shape), 1, 4).astype(np.int8)
    lead = np.argmin(rank_upper + 0.01 * rng.random(rank_upper.shape), axis=1)
    if holes:
        lead[rng.random(n_persons) < 0.3] = -1
    local = joints + rng.normal(0.0, 0.1, size=joints.shape)
    return dict(joints=joints, status=status, available=available, alpha=alpha, beta=beta, health=health,
                agreement=agreement, rank_upper=rank_upper, rank_lower=rank_lower, lead=lead, local=local)  # fmt: skip


def _same_result(got: merge.MergeResult, want: merge.MergeResult) -> None:
    np.testing.assert_allclose(got.joints_m, want.joints_m, rtol=0, atol=ATOL)
    np.testing.assert_array_equal(np.isnan(got.joints_m), np.isnan(want.joints_m))
    np.testing.assert_array_equal(got.status, want.status)
    assert got.status.dtype == np.int8
    np.testing.assert_allclose(got.confidence, want.confidence, rtol=1e-12, atol=ATOL)
    np.testing.assert_array_equal(got.sources, want.sources)
    np.testing.assert_allclose(got.weight, want.weight, rtol=1e-12, atol=ATOL)
    assert got.sources.shape == want.sources.shape and got.weight.shape == want.weight.shape


@pytest.mark.parametrize("holes", [False, True])
@pytest.mark.parametrize("shape", SHAPES)
def test_weighted_merge_matches_the_oracle(shape: tuple[int, int], holes: bool) -> None:
    rng = np.random.default_rng(100 * shape[0] + shape[1] + 7 * holes)
    for _ in range(4):
        sc = _scene(rng, *shape, holes)
        args = (sc["joints"], sc["status"], sc["alpha"], sc["beta"], sc["available"])
        _same_result(merge.merge_weighted(*args), old_merge_weighted(*args))
        for kwargs in (
            dict(sensor_health=sc["health"], agreement=sc["agreement"]),
            dict(sensor_health=sc["health"], robust_rounds=0),
            dict(agreement=sc["agreement"], robust_rounds=4, robust_scale_m=0.05),
            dict(sensor_health=sc["health"], agreement=sc["agreement"], facing="cos2", zero_at_deg=80.0),
            dict(facing="cos2"),
        ):
            _same_result(merge.merge_weighted(*args, **kwargs), old_merge_weighted(*args, **kwargs))


def test_weighted_merge_matches_the_oracle_on_list_inputs_and_new_states_each_call() -> None:
    """Array-likes are accepted as before, and a status that changes between calls (a cache of its gather
    indices must follow it) gives the same result as a fresh computation."""
    rng = np.random.default_rng(5)
    sc = _scene(rng, 2, 3, holes=True)
    args = [sc["joints"].tolist(), sc["status"].tolist(), sc["alpha"].tolist(), sc["beta"].tolist(),
            sc["available"].tolist()]  # fmt: skip
    _same_result(merge.merge_weighted(*args), old_merge_weighted(*args))
    status = sc["status"].copy()
    for _ in range(5):
        status[rng.random(status.shape) < 0.3] = rng.integers(0, 3, dtype=np.int8)  # in place, same array
        fresh = (sc["joints"], status, sc["alpha"], sc["beta"], sc["available"], sc["health"])
        _same_result(merge.merge_weighted(*fresh), old_merge_weighted(*fresh))


def test_an_inferred_joints_sigma_is_the_inferred_sigma_at_every_angle() -> None:
    """The weighted merge's per-view table takes an inferred joint's weight as one constant: that holds while
    no tracked sigma exceeds SIGMA_INFERRED_MM (the error model's constants)."""
    angles = np.concatenate([np.linspace(0.0, 360.0, 3601), [np.nan, np.inf]])
    assert np.max(old_tracked_sigma_mm(angles)) <= merge.SIGMA_INFERRED_MM
    np.testing.assert_allclose(merge.variance_weight(angles, JointStatus.INFERRED), merge._INFERRED_WEIGHT, rtol=1e-15)


@pytest.mark.parametrize("holes", [False, True])
@pytest.mark.parametrize("shape", SHAPES)
def test_table_merge_matches_the_oracle(shape: tuple[int, int], holes: bool) -> None:
    rng = np.random.default_rng(200 * shape[0] + shape[1] + 7 * holes)
    for _ in range(4):
        sc = _scene(rng, *shape, holes)
        args = (sc["joints"], sc["status"], sc["rank_upper"], sc["rank_lower"], sc["available"], sc["lead"])
        _same_result(merge.merge_table(*args), old_merge_table(*args))
        _same_result(merge.merge_table(*args, sc["local"]), old_merge_table(*args, sc["local"]))


def test_facing_weights_match_the_oracle() -> None:
    rng = np.random.default_rng(11)
    alpha = rng.uniform(-200.0, 200.0, size=(3, 7))
    beta = rng.uniform(-200.0, 200.0, size=(3, 7))
    alpha[rng.random(alpha.shape) < 0.2] = np.nan
    beta[rng.random(beta.shape) < 0.2] = np.nan
    status = rng.integers(0, 3, size=(3, 7, 20)).astype(np.int8)
    angles = merge.joint_angles_deg(alpha, beta)
    np.testing.assert_array_equal(angles, old_joint_angles_deg(alpha, beta))
    np.testing.assert_allclose(merge.variance_weight(angles, status), old_variance_weight(angles, status), rtol=1e-14)
    np.testing.assert_allclose(
        merge.error_variance_mm2(angles, status), old_error_variance_mm2(angles, status), rtol=1e-14
    )
    np.testing.assert_allclose(merge.facing_weight(angles, 80.0), old_facing_weight(angles, 80.0), rtol=1e-14)
    assert merge.variance_weight(30.0, 2) == pytest.approx(old_variance_weight(30.0, 2), rel=1e-14)


def test_tracked_variance_weight_is_the_engines_calibration_weight() -> None:
    """tracked_variance_weight against the expression it stands for (engine._calibration_weights), for views
    (M,) and (P, S), statuses beyond 0..2, a status changing in place between calls, and shapes that only
    broadcast."""
    rng = np.random.default_rng(12)
    for shape in [(1,), (7,), (3, 5), (0,)]:
        alpha = rng.uniform(-200.0, 200.0, size=shape)
        beta = rng.uniform(-200.0, 200.0, size=shape)
        alpha[rng.random(shape) < 0.2] = np.nan
        beta[rng.random(shape) < 0.2] = np.nan
        status = rng.integers(-1, 4, size=(*shape, 20)).astype(np.int8)
        for _ in range(3):
            want = np.where(
                status == JointStatus.TRACKED, old_variance_weight(old_joint_angles_deg(alpha, beta), status), 0.0
            )
            np.testing.assert_allclose(merge.tracked_variance_weight(alpha, beta, status), want, rtol=1e-14, atol=0)
            status[rng.random(status.shape) < 0.3] = JointStatus.TRACKED
    alpha, beta = rng.uniform(-90.0, 90.0, size=(2, 4))
    status = np.full((3, 4, 20), JointStatus.TRACKED, dtype=np.int8)
    want = np.where(status == 2, old_variance_weight(old_joint_angles_deg(alpha, beta), status), 0.0)
    np.testing.assert_allclose(merge.tracked_variance_weight(alpha, beta, status), want, rtol=1e-14, atol=0)


def _skeletons(rng: np.random.Generator, n: int, noise_m: float) -> tuple[np.ndarray, np.ndarray]:
    truth = standing_skeleton()
    joints = truth + rng.normal(0.0, 0.4, size=(n, 1, 3)) + rng.normal(0.0, noise_m, size=(n, 20, 3))
    lengths = bone_lengths(truth) * rng.uniform(0.9, 1.1, size=(n, 19))
    return joints, lengths


@pytest.mark.parametrize("n", [0, 1, 2, 4])
def test_bone_projection_and_walk_match_the_oracle(n: int) -> None:
    rng = np.random.default_rng(40 + n)
    for noise_m in (0.0, 0.01, 0.05, 0.2):
        joints, lengths = _skeletons(rng, n, noise_m)
        for rounds in (0, 1, 3, 12):
            np.testing.assert_allclose(
                merge.project_bone_lengths(joints, lengths, rounds), old_project_bone_lengths(joints, lengths, rounds),
                rtol=0, atol=ATOL,
            )  # fmt: skip
            np.testing.assert_allclose(
                merge.impose_bone_lengths(joints, lengths, rounds), old_impose_bone_lengths(joints, lengths, rounds),
                rtol=0, atol=ATOL,
            )  # fmt: skip
        shared = lengths[0] if n else bone_lengths(standing_skeleton())  # (19,) lengths for every skeleton
        np.testing.assert_allclose(
            merge.impose_bone_lengths(joints, shared), old_impose_bone_lengths(joints, shared), rtol=0, atol=ATOL
        )


def test_bone_projection_and_walk_match_the_oracle_with_unknowns_and_collapsed_bones() -> None:
    """The slow paths: unknown joints, unknown or zero lengths, a bone whose joints coincide (during the rounds
    and only after them), and one skeleton (no batch axis)."""
    rng = np.random.default_rng(9)
    wrist, hand = UNIFORM.index("WristLeft"), UNIFORM.index("HandLeft")
    for case in range(10):
        joints, lengths = _skeletons(rng, 3, 0.02)
        if case == 0:
            joints[1, hand] = np.nan
        elif case == 1:
            lengths[2, 5] = np.nan
        elif case == 2:
            lengths[0, 3] = 0.0
        elif case == 3:
            joints[1, hand] = joints[1, wrist]  # a collapsed bone
        elif case == 4:
            joints[0, hand] = joints[0, wrist] + 1e-12
            lengths[0, BONE_CHILD.tolist().index(hand)] = 0.0  # stays collapsed through the rounds
        elif case == 5:
            joints[2, hand, 1] = np.inf  # the fast paths' tests run after the rounds: no warning on the way
        elif case == 6:
            lengths[1, 7] = np.inf
        elif case == 7:
            lengths[0, 2] = -0.1
        elif case == 8:
            lengths[2, 9] = 1e-12  # kept by the rounds, too short for the fast walk's test
        else:
            joints, lengths = joints[0], lengths[0]
        for rounds in (0, 12):
            got = merge.project_bone_lengths(joints, lengths, rounds)
            want = old_project_bone_lengths(joints, lengths, rounds)
            np.testing.assert_allclose(got, want, rtol=0, atol=ATOL)
            got = merge.impose_bone_lengths(joints, lengths, rounds)
            want = old_impose_bone_lengths(joints, lengths, rounds)
            np.testing.assert_allclose(got, want, rtol=0, atol=ATOL)


def old_tracked_variance_weight(alpha_deg, beta_deg, status):
    states = np.asarray(status)
    weight = old_variance_weight(old_joint_angles_deg(alpha_deg, beta_deg), states)
    return np.where(states == JointStatus.TRACKED, weight, 0.0)


def _fused_run(rig: str, scenario: str, mode: str) -> list[list[tuple[int, np.ndarray, np.ndarray, np.ndarray]]]:
    room = SimulatedRoom(rig, scenario, preset="typical", seed=1)
    run = run_offline(room, FusionEngine(EngineConfig(merge_mode=mode)), 4.0, keep_ticks_from_s=0.0)
    return [[(p.person_id, p.joints_m, p.status, p.sources) for p in tick.persons] for tick in run.ticks]


@pytest.mark.parametrize(("rig", "scenario", "mode"), [("ring4", "two_people", "weighted"), ("arc3", "turntable", "table")])
def test_the_engine_fuses_the_same_with_the_oracle_merge(
    monkeypatch: pytest.MonkeyPatch, rig: str, scenario: str, mode: str
) -> None:
    """End to end on the simulator (4 s, calibration from scratch): the engine with this module and with the
    oracle in its place put out the same persons, joints to round-off (the loop feeds the fused result back into
    calibration, agreement and flip repair, so a real difference would grow), the same statuses and sources."""
    got = _fused_run(rig, scenario, mode)
    for name, oracle in (("merge_weighted", old_merge_weighted), ("merge_table", old_merge_table),
                         ("impose_bone_lengths", old_impose_bone_lengths),
                         ("tracked_variance_weight", old_tracked_variance_weight)):  # fmt: skip
        monkeypatch.setattr(engine_module, name, oracle)
    want = _fused_run(rig, scenario, mode)
    assert len(got) == len(want) and sum(len(tick) for tick in want) > len(want) // 2
    for tick_got, tick_want in zip(got, want, strict=True):
        assert [p[0] for p in tick_got] == [p[0] for p in tick_want]
        for (_, joints, status, sources), (_, joints_want, status_want, sources_want) in zip(tick_got, tick_want, strict=True):
            np.testing.assert_allclose(joints, joints_want, rtol=0, atol=1e-9)
            np.testing.assert_array_equal(status, status_want)
            np.testing.assert_array_equal(sources, sources_want)
