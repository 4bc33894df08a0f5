"""The per-joint merge of every sensor's view of each person (Duong and Choi, section 4.6, Table 2), and better.

Inputs are stacked over persons P, sensors S and the 20 uniform joints, all in the world frame; nothing here
loops over joints or sensors in Python.

- `merge_table`: the paper's rules. Status before rank: a tracked joint beats an inferred one. Among tracked
  joints the best rank wins (rank 1 taken, rank 2 averaged with the other rank-2 sensors, rank 3 taken unless
  the joint is on the side turned away from that sensor and something else has it, rank 4 only if nothing
  better); if no sensor tracks the joint, the inferred position from the top-ranked sensor. Alpha governs the
  upper-body joints, beta the lower body. Missing limbs come from whichever sensor sees them (Fig. 7).
- `merge_weighted` (the default): a confidence-weighted average that generalises the table: each sensor's joint
  weighs status x facing (cos^2 falloff, zero past `zero_at_deg` unless nothing else sees the joint) x the
  sensor's calibration health x its recent agreement with the fused result, then a few rounds of robust
  (Cauchy) reweighting against the weighted mean drop a sensor's outlying joints.

The engine calls these every tick on small arrays (3-32 sensors, 1-4 persons), where each numpy call costs about
a microsecond whatever its size: the hot paths are written for few calls (per-view weight tables gathered by
cached status indices, joint-major stacks whose weighted sums are one product, the bone-length rounds on the
bone vectors), and tests/mocap_hub/test_merge_equivalence.py holds them to the straightforward formulas.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypeVar

import numpy as np
import numpy.typing as npt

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

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
_Scalar = TypeVar("_Scalar", bound=np.generic)

#: (20,) True for the joints alpha governs (upper body), False for beta's (lower body); the Spine uses both.
_UPPER = np.zeros(N_UNIFORM_JOINTS, dtype=bool)
_UPPER[UPPER_BODY_JOINTS] = True
_LOWER = np.zeros(N_UNIFORM_JOINTS, dtype=bool)
_LOWER[LOWER_BODY_JOINTS] = True
_BOTH = ~(_UPPER | _LOWER)
#: (20,) which of (|alpha|, |beta|, their mean) governs each joint (see joint_angles_deg)
_GOVERNING_ANGLE = np.where(_UPPER, 0, np.where(_LOWER, 1, 2)).astype(np.intp)

#: (20,) +1 for the actor's left joints, -1 for the right, 0 central; and the shoulder/hip pair that tells which
#: side of the body faces a sensor.
_SIDE = np.array([1 if "Left" in n else -1 if "Right" in n else 0 for n in UNIFORM.joint_names], dtype=np.int8)
_SHOULDER_L, _SHOULDER_R = UNIFORM.index("ShoulderLeft"), UNIFORM.index("ShoulderRight")
#: (20, 1) the joint masks as columns, for merge_table's joint-major (P, 20, S) arrays
_UPPER_COLUMN, _LOWER_COLUMN = _UPPER[:, None], _LOWER[:, None]
_LEFT_COLUMN, _RIGHT_COLUMN = (_SIDE > 0)[:, None], (_SIDE < 0)[:, None]
_HIP_L, _HIP_R = UNIFORM.index("HipLeft"), UNIFORM.index("HipRight")

#: Status weights of the weighted merge: an inferred joint is a guess (often 10 cm off), worth a tenth of a
#: tracked one; an unknown joint is nothing.
STATUS_WEIGHT = np.array([0.0, 0.1, 1.0])
#: The error model of the trackers (/work/shared/SENSORS.md, typical preset) that the "variance" facing weights
#: invert: a tracked joint's per-axis sigma grows from SIGMA_FACE_ON_MM face-on as 1 + 2 (min(|psi|, 90) / 90)^2
#: (3x side-on); a view of the back (|psi| > 90, flip-repaired) has SIGMA_BACK_MM; an inferred joint
#: SIGMA_INFERRED_MM; each sensor's fixed bias (20 mm along its ray, 10 mm isotropic) adds about BIAS_MM per axis
#: that no averaging over time removes.
SIGMA_FACE_ON_MM = 20.0
SIGMA_BACK_MM = 50.0
SIGMA_INFERRED_MM = 80.0
BIAS_MM = 15.0
FACING_MODES = ("variance", "cos2")
#: The facing weight is cos^2 of the angle scaled so that it reaches zero at this angle ...
ZERO_AT_DEG = 100.0
#: ... and a sensor past it keeps this residual weight, which only matters when nothing else sees the joint.
FACING_FLOOR = 1e-6
#: Cauchy scale of the robust reweighting: a joint 10 cm from the consensus keeps half its weight.
ROBUST_SCALE_M = 0.10
ROBUST_ROUNDS = 2
#: A sensor is listed among a joint's sources when it carries at least this share of the joint's weight.
SOURCE_SHARE = 0.05
#: Scale of a sensor's agreement with the fused result (agreement_update): a sensor whose joints sit this far
#: from the fused ones on average keeps half its weight. It flags gross disagreement (a wrong pose) only: the
#: variance weights already carry the noise, and a side view's honest 60 mm per axis (about 0.1 m mean distance)
#: at the earlier 8 cm scale cost it another 60 % of its weight, which left the fused result to the sensors it
#: already agreed with (arc3 and ring4 seeds 1-3: ring4's seeds 2 and 3 reached the full turn with 0.3 m).
AGREEMENT_SCALE_M = 0.3
#: Jacobi rounds of `project_bone_lengths` the engine runs on the merged skeleton before imposing bone lengths.
BONE_PROJECTION_ROUNDS = 12
#: (19, 20) the bone vectors as a linear map of the joints (+1 at each bone's child, -1 at its parent) ...
_BONE_FROM_JOINT = np.zeros((N_BONES, N_UNIFORM_JOINTS))
_BONE_FROM_JOINT[np.arange(N_BONES), BONE_CHILD] = 1.0
_BONE_FROM_JOINT[np.arange(N_BONES), BONE_PARENT] = -1.0
#: ... (20, 19) each bone's correction shared by its two joints, averaged over each joint's bones ...
_INCIDENCE = np.ascontiguousarray(_BONE_FROM_JOINT.T)
_DEGREE = np.abs(_INCIDENCE).sum(axis=1)
_JOINT_FROM_FIX = _INCIDENCE / _DEGREE[:, None]
#: ... and (20, 19) which bones lie on the path from the root to each joint (a walk out from the root in one
#: product: joint = root + the sum of the bone vectors on its path).
_PATH = np.zeros((N_UNIFORM_JOINTS, N_BONES))
for _bone in range(N_BONES):  # import-time only, over the tree's 19 bones
    _up = _bone
    while _up >= 0:
        _PATH[BONE_CHILD[_bone], _up] = 1.0
        _up = int(PARENT_BONE[_up])
#: (19, 19) how one round's corrections change the bone vectors (the bone map of _JOINT_FROM_FIX): the rounds
#: of `project_bone_lengths` run on the bone vectors alone. A round takes bones d to d + K ((half / |d| - 1/2) d)
#: = [I - K/2 | K] [d; (half / |d|) d]: one product a round (_ROUND_FROM_STACKED, see _bone_rounds) ...
_BONE_COUPLING = _BONE_FROM_JOINT @ _JOINT_FROM_FIX
_ROUND_FROM_STACKED = np.hstack([np.eye(N_BONES) - 0.5 * _BONE_COUPLING, _BONE_COUPLING])
#: ... then (20, 19) the joints' total move from the bone vectors' total change (the coupling, a tree's edge
#: Laplacian, is invertible: condition number about 60), and (20, 38) the walk of impose_bone_lengths from the
#: root moved so (its row of that map, every joint) along the scaled bones (_PATH): [root move | walk] applied
#: to [bones - start; scaled bones].
_JOINT_FROM_BONE_CHANGE = _JOINT_FROM_FIX @ np.linalg.inv(_BONE_COUPLING)
_WALK_FROM_STACKED = np.hstack([np.tile(_JOINT_FROM_BONE_CHANGE[ROOT], (N_UNIFORM_JOINTS, 1)), _PATH])


@dataclass(frozen=True, eq=False)
class MergeResult:
    """The merge of P persons over S sensors.

    joints_m: (P, 20, 3) world, NaN where no sensor has the joint; status: (P, 20) int8 JointStatus;
    confidence: (P, 20) in [0, 1]; sources: (P, 20, S) bool, the sensors each joint came from;
    weight: (P, S, 20) the weight each sensor's joint received (table mode: 1 for the chosen, 0 otherwise).
    """

    joints_m: FloatArray
    status: npt.NDArray[np.int8]
    confidence: FloatArray
    sources: BoolArray
    weight: FloatArray


def joint_angles_deg(alpha_deg: npt.ArrayLike, beta_deg: npt.ArrayLike) -> FloatArray:
    """(..., 20) the facing angle governing each joint: |alpha| for the upper body, |beta| for the lower body, the
    mean of the two (or whichever is known) for the Spine. alpha_deg, beta_deg: (...)."""
    a = np.abs(np.asarray(alpha_deg, dtype=np.float64))
    b = np.abs(np.asarray(beta_deg, dtype=np.float64))
    angles = np.empty((*np.broadcast_shapes(a.shape, b.shape), 3))
    angles[..., 0] = a
    angles[..., 1] = b
    angles[..., 2] = 0.5 * (np.fmax(a, b) + np.fmin(a, b))  # the mean, or whichever is known (fmax/fmin skip NaN)
    return np.take(angles, _GOVERNING_ANGLE, axis=-1)  # np.take: cheaper than indexing with an array


def facing_weight(angle_deg: npt.ArrayLike, zero_at_deg: float = ZERO_AT_DEG) -> FloatArray:
    """cos^2 falloff of the facing angle: 1 face-on, 0.5 at zero_at/2, FACING_FLOOR at and past zero_at (and for
    NaN). Any shape."""
    angle = np.abs(np.asarray(angle_deg, dtype=np.float64))
    scaled = np.radians(np.clip(np.where(np.isfinite(angle), angle, 180.0), 0.0, zero_at_deg) * (90.0 / zero_at_deg))
    return np.maximum(np.cos(scaled) ** 2, FACING_FLOOR)


def _tracked_sigma_mm(angle_deg: FloatArray) -> FloatArray:
    """A tracked joint's per-axis sigma (mm) at facing angles |angle_deg| (NaN: a view of the back). At most
    3 x SIGMA_FACE_ON_MM (side-on) or SIGMA_BACK_MM."""
    # Past 90 deg, and for NaN (NaN <= 90 is False), the view is of the back: the square there is never used.
    side = (2.0 * SIGMA_FACE_ON_MM / 8100.0) * (angle_deg * angle_deg)
    return np.where(angle_deg <= 90.0, SIGMA_FACE_ON_MM + side, SIGMA_BACK_MM)


#: A tracked face-on joint's per-axis error variance (mm^2), the unit of the variance weights ...
_BEST_VARIANCE_MM2 = SIGMA_FACE_ON_MM * SIGMA_FACE_ON_MM + BIAS_MM * BIAS_MM
#: ... and an inferred joint's weight: its sigma, max(tracked sigma, SIGMA_INFERRED_MM), is SIGMA_INFERRED_MM at
#: every facing angle, since a tracked sigma never exceeds 3 x SIGMA_FACE_ON_MM or SIGMA_BACK_MM (test_merge_equivalence
#: pins it; error_variance_mm2 keeps the general form).
_INFERRED_WEIGHT = _BEST_VARIANCE_MM2 / (SIGMA_INFERRED_MM * SIGMA_INFERRED_MM + BIAS_MM * BIAS_MM)
#: (3, 20) the column of a view's weight table (_view_weight_table) that each joint takes, by status (rows:
#: unknown, inferred, tracked): 4 (zero), 3 (the inferred weight), or its governing angle's tracked weight.
_VIEW_COLUMN = np.stack([np.full(N_UNIFORM_JOINTS, 4), np.full(N_UNIFORM_JOINTS, 3), _GOVERNING_ANGLE]).astype(np.intp)
#: the gather indices of the last statuses seen per use and shape (_status_index): a tick's statuses are nearly
#: always the last tick's. Keyed on the statuses' bytes, so any caller may share it; one entry per use and shape.
_INDEX_CACHE: dict[tuple[str, tuple[int, ...], str], tuple[bytes, npt.NDArray[np.intp]]] = {}
_INDEX_CACHE_SIZE = 64


def _status_index(use: str, states: npt.NDArray[np.int8]) -> npt.NDArray[np.intp]:
    """Flat indices into a table of per-view weights for statuses (..., 20) (a status above 2 counts as
    tracked, below 0 as unknown), cached (_INDEX_CACHE). use "merge": (P, S, 20) statuses into the (P, S, 5)
    _view_weight_table, the result joint-major (P, 20, S) as the weighted merge works; "tracked": (..., 20) into
    a (..., 4) table (tracked_variance_weight: only TRACKED counts), the result (..., 20)."""
    key = states.tobytes()
    where = (use, states.shape, states.dtype.str)
    cached = _INDEX_CACHE.get(where)
    if cached is not None and cached[0] == key:
        return cached[1]
    n_views = states.size // N_UNIFORM_JOINTS
    if use == "merge":
        column = _VIEW_COLUMN[np.clip(states, 0, 2), np.arange(N_UNIFORM_JOINTS)]
        view = np.arange(0, 5 * n_views, 5).reshape(*states.shape[:-1], 1)
        index = np.ascontiguousarray(np.swapaxes(view + column, 1, 2))
    else:
        column = np.where(states == JointStatus.TRACKED, _GOVERNING_ANGLE, 3)
        index = np.arange(0, 4 * n_views, 4).reshape(*states.shape[:-1], 1) + column
    if len(_INDEX_CACHE) >= _INDEX_CACHE_SIZE:
        _INDEX_CACHE.clear()
    _INDEX_CACHE[where] = (key, index)
    return index


def _tracked_view_weights(alpha_deg: npt.ArrayLike, beta_deg: npt.ArrayLike, out: FloatArray) -> None:
    """Into out (..., 3): the variance weights of a tracked joint at each of a view's three governing angles
    (|alpha|, |beta| and their mean, as joint_angles_deg); alpha_deg, beta_deg: (...)."""
    a = np.abs(np.asarray(alpha_deg, dtype=np.float64))
    b = np.abs(np.asarray(beta_deg, dtype=np.float64))
    angles = np.empty((*a.shape, 3))
    angles[..., 0] = a
    angles[..., 1] = b
    angles[..., 2] = 0.5 * (np.fmax(a, b) + np.fmin(a, b))  # the mean, or whichever is known (fmax/fmin skip NaN)
    sigma = _tracked_sigma_mm(angles)
    np.divide(_BEST_VARIANCE_MM2, sigma * sigma + BIAS_MM * BIAS_MM, out=out)


def _view_weight_table(alpha_deg: npt.ArrayLike, beta_deg: npt.ArrayLike) -> FloatArray:
    """(P, S, 5) each view's variance weights by column: tracked at each of its three governing angles,
    inferred, unknown (0). alpha_deg, beta_deg: (P, S). Gathered by _status_index("merge", states), it gives
    variance_weight(joint_angles_deg(alpha_deg, beta_deg), states), joint-major: the formula runs per view, not
    per joint."""
    table = np.zeros((*np.shape(alpha_deg), 5))
    _tracked_view_weights(alpha_deg, beta_deg, table[..., :3])
    table[..., 3] = _INFERRED_WEIGHT
    return table


def tracked_variance_weight(alpha_deg: npt.ArrayLike, beta_deg: npt.ArrayLike, status: npt.ArrayLike) -> FloatArray:
    """(..., 20) the variance weight of each tracked joint, 0 for the others: the same as
    np.where(status == TRACKED, variance_weight(joint_angles_deg(alpha_deg, beta_deg), status), 0.0) (the
    calibration's joint weights), worked out per view and gathered by status. alpha_deg, beta_deg: (...) each
    view's facing angles; status: (..., 20)."""
    states = np.asarray(status)
    shape = np.shape(alpha_deg)
    if np.shape(beta_deg) != shape or states.shape != (*shape, N_UNIFORM_JOINTS):  # shapes that only broadcast
        angles = joint_angles_deg(alpha_deg, beta_deg)
        return np.where(states == JointStatus.TRACKED, variance_weight(angles, states), 0.0)
    table = np.zeros((*shape, 4))
    _tracked_view_weights(alpha_deg, beta_deg, table[..., :3])
    return np.take(table, _status_index("tracked", states))


def error_variance_mm2(angle_deg: npt.ArrayLike, status: npt.ArrayLike) -> FloatArray:
    """Per-axis error variance (mm^2) of a joint seen at facing angle angle_deg (NaN: a view of the back) with
    status (0 unknown: inf; 1 inferred; 2 tracked), by the error model above. Shapes broadcast."""
    sigma = _tracked_sigma_mm(np.abs(np.asarray(angle_deg, dtype=np.float64)))
    states = np.asarray(status)
    sigma = np.where(states == JointStatus.INFERRED, np.maximum(sigma, SIGMA_INFERRED_MM), sigma)
    return np.where(states == JointStatus.UNKNOWN, np.inf, sigma * sigma + BIAS_MM * BIAS_MM)


def variance_weight(angle_deg: npt.ArrayLike, status: npt.ArrayLike) -> FloatArray:
    """Inverse-variance weight in [0, 1] of a joint (1: tracked face-on): error_variance_mm2 relative to a
    tracked face-on joint's. Shapes broadcast."""
    return _BEST_VARIANCE_MM2 / error_variance_mm2(angle_deg, status)


def _check(joints_m: npt.ArrayLike, status: npt.ArrayLike, where: str) -> tuple[FloatArray, npt.NDArray[np.int8]]:
    joints = np.asarray(joints_m, dtype=np.float64)
    states = np.asarray(status)
    if joints.ndim != 4 or joints.shape[2:] != (N_UNIFORM_JOINTS, 3) or states.shape != joints.shape[:3]:
        raise ValueError(
            f"{where}: joints_m must be (P, S, 20, 3) and status (P, S, 20); got {joints.shape} and {states.shape}"
        )
    return joints, states.astype(np.int8, copy=False)


def _joint_major(joints: FloatArray) -> tuple[BoolArray | None, FloatArray]:
    """The views (P, S, 20, 3) joint-major for the weighted sums over sensors: (P, 20, S) which joints are
    finite (None: all of them), and (P, 20, 4, S) per joint its coordinates over the sensors, 0 where unknown
    (so that a weighted sum with zero weights there stays finite), and a fourth row of 1, so that one product
    gives a weighted sum and its total weight (_weighted_mean, _finish). Sensors last: the arithmetic over
    sensors runs along contiguous rows, which at 32 sensors costs a third less than 4-vectors."""
    n_persons, n_sensors = joints.shape[:2]
    stacked = np.empty((n_persons, N_UNIFORM_JOINTS, 4, n_sensors))
    stacked[:, :, :3] = joints.transpose(0, 2, 3, 1)
    stacked[:, :, 3] = 1.0
    # One sum tells whether every coordinate is finite (an overflowing sum only takes the path below).
    if np.isfinite(joints.sum()):
        return None, stacked
    # A coordinate sum is NaN when any coordinate is: cheaper than a reduction over 3-vectors. A joint with one
    # unknown coordinate keeps the others, which its zero weight ignores.
    total = stacked[:, :, 0] + stacked[:, :, 1]
    total += stacked[:, :, 2]
    xyz = stacked[:, :, :3]
    np.copyto(xyz, 0.0, where=~np.isfinite(xyz))
    return np.isfinite(total), stacked


def _weighted_mean(stacked: FloatArray, weight: FloatArray) -> FloatArray:
    """(P, 20, 4, 1) the weighted mean over sensors of stacked (P, 20, 4, S) with weight (P, 20, S) (fourth
    row 1 where the total weight is positive). Where the total is 0 every weight is 0 too: dividing by at
    least _TINY instead of testing it gives 0 there."""
    summed = stacked @ weight[..., None]  # the weighted sum of the joints, and in the fourth row the total
    return summed / np.maximum(summed[:, :, 3:], _TINY)


def _finish(
    stacked: FloatArray, states: npt.NDArray[np.int8], weight: FloatArray, quality: FloatArray
) -> MergeResult:
    """The merge's result from the final weights, all joint-major: stacked (P, 20, 4, S) as from _joint_major
    (zero weight where unknown); states, weight, quality: (P, 20, S)."""
    summed = stacked @ weight[..., None]  # (P, 20, 4, 1): the weighted sum, and the total weight
    total = summed[:, :, 3]  # (P, 20, 1): broadcasts against (P, 20, 3) and (P, 20, S) as it is
    # Dividing by at least _TINY instead of testing total > 0: where the total is 0 every weight is 0 too.
    divisor = np.maximum(total, _TINY)
    mean = summed[:, :, :3, 0] / divisor
    seen = total[..., 0] > 0
    if not seen.all():
        mean[~seen] = np.nan
    sources = weight / divisor >= SOURCE_SHARE
    fused_status = _max_over_sensors(np.multiply(sources, states))  # int8: a non-source's status counts as 0
    confidence = np.minimum(np.maximum(_max_over_sensors(np.where(sources, quality, 0.0)), 0.0), 1.0)
    return MergeResult(mean, fused_status, confidence, sources, np.swapaxes(weight, 1, 2))


#: per (P, 20, S) shape, the flat index of each row's first element (_max_over_sensors)
_ROW_START: dict[tuple[int, ...], npt.NDArray[np.intp]] = {}


def _max_over_sensors(values: npt.NDArray[_Scalar]) -> npt.NDArray[_Scalar]:
    """(P, 20) the maximum of values (P, 20, S) over the sensors (NaN if any is NaN). From 16 sensors on, the
    value at the argmax: argmax runs vectorised along rows of a few tens, where max does not (about a third of
    the cost at 32 sensors); below, max, one call instead of four."""
    if values.shape[-1] < 16:
        return values.max(axis=-1)
    start = _ROW_START.get(values.shape)
    if start is None:
        if len(_ROW_START) >= _INDEX_CACHE_SIZE:
            _ROW_START.clear()
        start = _ROW_START[values.shape] = np.arange(0, values.size, values.shape[-1]).reshape(values.shape[:-1])
    return np.take(values, start + values.argmax(axis=-1))


_TINY = 1e-300
_ONES3 = np.ones(3)
#: the squared lengths of (x, y, z, 1) rows' first three coordinates as one product (_joint_major's layout)
_XYZ = np.array([1.0, 1.0, 1.0, 0.0])


def merge_weighted(
    joints_m: npt.ArrayLike,
    status: npt.ArrayLike,
    alpha_deg: npt.ArrayLike,
    beta_deg: npt.ArrayLike,
    available: npt.ArrayLike,
    sensor_health: npt.ArrayLike | None = None,
    agreement: npt.ArrayLike | None = None,
    zero_at_deg: float = ZERO_AT_DEG,
    robust_scale_m: float = ROBUST_SCALE_M,
    robust_rounds: int = ROBUST_ROUNDS,
    facing: str = "variance",
) -> MergeResult:
    """Confidence-weighted average of every sensor's joints.

    facing: "variance" (default), each joint weighs the inverse of its error variance by the trackers' error
    model (`variance_weight`: status and facing angle together; a side view keeps a ninth of a face-on view's
    weight, a flip-repaired view of the back a fifth); "cos2", STATUS_WEIGHT x cos^2 of the angle scaled to zero
    at zero_at_deg (views past it count only when nothing else sees the joint).

    joints_m: (P, S, 20, 3) world frame, metres, NaN where absent; status: (P, S, 20); alpha_deg, beta_deg: (P, S)
    each sensor's facing angles to each person; available: (P, S) bool, the sensor sees the person (and may be
    merged, e.g. within the locality window); sensor_health: (S,) in [0, 1], calibration health (default 1);
    agreement: (P, S) in [0, 1], the sensor's recent agreement with the fused result (default 1).
    """
    joints, states = _check(joints_m, status, "merge_weighted")
    n_persons, n_sensors = joints.shape[:2]
    ok = np.asarray(available, dtype=bool)
    health = np.ones(n_sensors) if sensor_health is None else np.asarray(sensor_health, dtype=np.float64)
    agree = np.ones((n_persons, n_sensors)) if agreement is None else np.asarray(agreement, dtype=np.float64)
    if ok.shape != (n_persons, n_sensors) or health.shape != (n_sensors,) or agree.shape != ok.shape:
        raise ValueError(
            f"merge_weighted: available and agreement must be {(n_persons, n_sensors)} and sensor_health "
            f"({n_sensors},); got {ok.shape}, {agree.shape}, {health.shape}"
        )
    if facing not in FACING_MODES:
        raise ValueError(f"merge_weighted: facing must be one of {FACING_MODES}, got {facing!r}")
    if robust_scale_m == 0:
        raise ValueError("merge_weighted: robust_scale_m must not be 0")
    # Joint-major (P, 20, S) from here on: each weighted sum over sensors is then one product (_weighted_mean).
    finite, stacked = _joint_major(joints)
    if facing == "variance":
        # x health (S,) after the gather: joint-major, it broadcasts along the sensors as it is
        quality = np.take(_view_weight_table(alpha_deg, beta_deg), _status_index("merge", states)) * health
    else:
        angles = joint_angles_deg(alpha_deg, beta_deg)
        quality = STATUS_WEIGHT[np.clip(states, 0, 2)] * facing_weight(angles, zero_at_deg) * health[:, None]
        quality = np.swapaxes(quality, 1, 2)
    # The prior: the quality x the agreement where the sensor may be merged (0 where not), 0 for unknown joints.
    prior = quality * np.where(ok, agree, 0.0)[:, None, :]
    if finite is not None:
        prior = np.where(finite, prior, 0.0)
    weight = prior
    # Cauchy weights prior / (1 + d^2 / scale^2), as prior scale^2 / (scale^2 + d^2): one call less a round.
    scale2 = robust_scale_m * robust_scale_m
    prior_scaled = prior * scale2 if robust_rounds else prior
    for _ in range(robust_rounds):
        # Cauchy reweighting against the weighted mean. Where a joint's total weight is 0 so is every prior,
        # so the mean there (0) never matters; unknown joints have zero prior.
        off = stacked - _weighted_mean(stacked, weight)
        weight = prior_scaled / (scale2 + _XYZ @ (off * off))  # @: the cheapest sum over the rows
    return _finish(stacked, np.swapaxes(states, 1, 2), weight, quality)


def merge_table(
    joints_m: npt.ArrayLike,
    status: npt.ArrayLike,
    rank_upper: npt.ArrayLike,
    rank_lower: npt.ArrayLike,
    available: npt.ArrayLike,
    lead_index: npt.ArrayLike,
    joints_sensor_m: npt.ArrayLike | None = None,
) -> MergeResult:
    """Table 2, vectorised over persons, sensors and joints.

    joints_m: (P, S, 20, 3) world frame; status: (P, S, 20); rank_upper, rank_lower: (P, S) Table 1 ranks from
    alpha and beta; available: (P, S) bool; lead_index: (P,) the top-ranked sensor per person (-1: none);
    joints_sensor_m: (P, S, 20, 3) the same skeletons in each sensor's own frame, which tells the side of the body
    turned away from the sensor (the shoulder or hip farther along +Z); without it rank 3 is always taken.
    """
    joints, states = _check(joints_m, status, "merge_table")
    n_sensors = joints.shape[1]
    ok = np.asarray(available, dtype=bool)
    # Joint-major (P, 20, S) like the weighted merge: per-view values (P, S) enter as (P, 1, S), per-joint
    # ones (20,) as (20, 1).
    ru = np.asarray(rank_upper, dtype=np.int8)[:, None, :]
    rl = np.asarray(rank_lower, dtype=np.int8)[:, None, :]
    lead = np.asarray(lead_index, dtype=np.intp)
    # Per joint, the rank of the angle that governs it (alpha upper, beta lower; the Spine takes the better one).
    rank = np.where(_UPPER_COLUMN, ru, np.where(_LOWER_COLUMN, rl, np.minimum(ru, rl)))
    finite, stacked = _joint_major(joints)
    states = np.swapaxes(states, 1, 2)
    present = ok[:, None, :] if finite is None else finite & ok[:, None, :]
    tracked = present & (states == JointStatus.TRACKED)
    inferred = present & (states == JointStatus.INFERRED)

    # Rank 3: a joint on the far side of the body from the sensor is a guess even when reported tracked.
    rank3 = tracked & (rank == 3)
    if joints_sensor_m is not None:
        local = np.asarray(joints_sensor_m, dtype=np.float64)
        upper_left_far = local[..., _SHOULDER_L, 2] > local[..., _SHOULDER_R, 2]  # +Z points away from the sensor
        lower_left_far = local[..., _HIP_L, 2] > local[..., _HIP_R, 2]
        left_far = np.where(_UPPER_COLUMN, upper_left_far[:, None, :], lower_left_far[:, None, :])
        far_side = np.where(_LEFT_COLUMN, left_far, np.where(_RIGHT_COLUMN, ~left_far, False))
        rank3_far = rank3 & far_side
    else:
        rank3_far = np.zeros_like(rank3)

    # Priority per sensor and joint (lower is better); status before rank (Table 2).
    big = np.int16(99)
    priority = np.where(tracked, rank.astype(np.int16), big)  # tracked: 1..4
    priority = np.where(rank3_far, np.int16(7), priority)  # ignored when anything else has the joint
    priority = np.where(tracked & (rank == 4), np.int16(5), priority)  # rank 4 only if nothing better
    is_lead = np.arange(n_sensors)[None, :] == lead[:, None]
    inferred_priority = np.where(is_lead[:, None, :], np.int16(6), np.int16(8))  # the top-ranked sensor's guess
    priority = np.where(inferred & ~tracked, inferred_priority, priority)
    best = priority.min(axis=-1, keepdims=True)
    chosen = (priority == best) & (best < big)
    weight = chosen.astype(np.float64)
    quality = np.where(tracked, 1.0 / rank.astype(np.float64), np.where(inferred, 0.1, 0.0))
    return _finish(stacked, states, weight, quality)


def agreement_update(
    previous: npt.ArrayLike, residual_m: npt.ArrayLike, rate: float = 0.1, scale_m: float = AGREEMENT_SCALE_M
) -> FloatArray:
    """Exponentially averaged agreement of each sensor with the fused result.

    previous: (P, S) in [0, 1]; residual_m: (P, S) this tick's median joint distance to the fused skeleton (NaN
    where unseen: agreement is kept). Agreement of one tick is 1 / (1 + (residual / scale)^2).
    """
    prev = np.asarray(previous, dtype=np.float64)
    r = np.asarray(residual_m, dtype=np.float64)
    now = 1.0 / (1.0 + (r / scale_m) ** 2)
    return np.where(np.isfinite(r), prev + rate * (now - prev), prev)


def _bone_vectors(joints: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(..., 19, 3) bone vectors (child minus parent) and (..., 19) their lengths, of finite joints (..., 20, 3)."""
    d = _BONE_FROM_JOINT @ joints
    return d, np.sqrt((d * d) @ _ONES3)


def project_bone_lengths(
    joints_m: npt.ArrayLike, bone_length_m: npt.ArrayLike, rounds: int = BONE_PROJECTION_ROUNDS
) -> FloatArray:
    """Skeletons brought near their bone lengths by moving both ends of every bone: Jacobi rounds of the
    position-based length constraint, each bone's length error shared half and half by its two joints and each
    joint's corrections averaged over its bones. The correction spreads over the skeleton where a walk out from
    the root would pile it onto the extremities. The lengths come close, not exact (a few rounds).

    Each round is three small matrix products (bone vectors, lengths, corrections back onto the joints); a
    skeleton with every joint and length known skips the masks.

    joints_m: (..., 20, 3) metres, NaN where unknown (bones with an unknown end do not act, unknown joints stay
    NaN); bone_length_m: (..., 19) or (19,), NaN or 0 where unknown. Returns (..., 20, 3).
    """
    joints = np.asarray(joints_m, dtype=np.float64)
    lengths = np.asarray(bone_length_m, dtype=np.float64)
    known = np.isfinite(joints)
    everything = bool(known.all()) and bool(np.isfinite(lengths).all()) and bool((lengths > 0).all())
    out = joints if everything else np.where(known, joints, 0.0)
    acting: npt.NDArray[np.bool_] | bool = True  # every bone, or (..., 19) those with both ends and a length
    if not everything:
        joint_known = np.all(known, axis=-1)
        acting = joint_known[..., BONE_CHILD] & joint_known[..., BONE_PARENT] & np.isfinite(lengths) & (lengths > 0)
        lengths = np.where(acting, lengths, 0.0)
    half = 0.5 * lengths
    if everything and rounds > 0 and (half.ndim == 1 or half.shape[:-1] == out.shape[:-2]):
        fast = _project_known(out, half, rounds)
        if fast is not None:
            return fast
    for _ in range(rounds):
        d, norm = _bone_vectors(out)
        if everything and norm.min() > 1e-9:
            fix = (half / norm - 0.5)[..., None] * d  # (..., 19, 3): half of each bone's length error, each end
        else:
            live = acting & (norm > 1e-9)
            fix = np.where(live[..., None], (half / np.where(live, norm, 1.0) - 0.5)[..., None] * d, 0.0)
        out = out + _JOINT_FROM_FIX @ fix
    return out if everything else np.where(known, out, joints)


def _bone_rounds(start: FloatArray, half: FloatArray, rounds: int, norms: FloatArray) -> FloatArray:
    """`rounds` > 0 of project_bone_lengths' Jacobi rounds for N skeletons with every joint and length known, run
    on their bone vectors, bone-major: start (19, N, 3); half (19, N), half the target lengths. Each round's bone
    lengths go into norms[k] (norms: (>= rounds, 19, N)) for the caller's test that no bone came near zero
    length; none is tested inside the loop (the caller silences the warnings of such a bone). Returns
    (38, N, 3): the bone vectors after the rounds, then 19 rows free for the caller.

    A round is five numpy calls (the engine runs 12 rounds a tick, each call costing about a microsecond), four
    for one skeleton: the lengths, the bones scaled to their half lengths beside the bones themselves in one
    (38, N, 3) buffer, and one product with _ROUND_FROM_STACKED over every skeleton at once into the other
    buffer's bones."""
    n_skeletons = start.shape[1]
    # Two buffers in turn, with their views made once: [bones, scaled bones, the whole as a matrix, its bones].
    views = []
    for _ in range(2):
        buffer = np.empty((2 * N_BONES, n_skeletons, 3))
        matrix = buffer.reshape(2 * N_BONES, 3 * n_skeletons)
        views.append((buffer, buffer[:N_BONES], buffer[N_BONES:], matrix, matrix[:N_BONES]))
    views[0][1][...] = start
    # One skeleton (the usual case): its half lengths go into the matrix, [I - K/2 | K diag(half)], and the
    # buffer holds unit bones instead, one call less a round.
    single = n_skeletons == 1
    round_matrix = _ROUND_FROM_STACKED
    if single:
        round_matrix = _ROUND_FROM_STACKED.copy()
        np.multiply(_BONE_COUPLING, half[:, 0], out=round_matrix[:, N_BONES:])
    for k in range(rounds):
        _, bones, scaled, matrix, _ = views[k & 1]
        norm = np.sqrt(np.vecdot(bones, bones), out=norms[k])
        if single:
            np.divide(bones, norm[..., None], out=scaled)
        else:
            np.multiply((half / norm)[..., None], bones, out=scaled)
        np.matmul(round_matrix, matrix, out=views[(k + 1) & 1][4])
    return views[rounds & 1][0]


def _project_known(joints: FloatArray, half: FloatArray, rounds: int) -> FloatArray | None:
    """project_bone_lengths' rounds (> 0) for skeletons (..., 20, 3) with every joint and length known
    (_bone_rounds; half: (..., 19) or (19,)), the joints moved by the bone vectors' total change; None when a
    bone came near zero length in some round (the caller then runs the rounds that leave such a bone out)."""
    if joints.size == 0:
        return joints
    skeletons = joints.reshape(-1, N_UNIFORM_JOINTS, 3)
    n_skeletons = skeletons.shape[0]
    start = (_BONE_FROM_JOINT @ skeletons).transpose(1, 0, 2)
    half_bones = half[:, None] if half.ndim == 1 else half.reshape(n_skeletons, N_BONES).T
    norms = np.empty((rounds, N_BONES, n_skeletons))
    with np.errstate(divide="ignore", invalid="ignore"):
        stacked = _bone_rounds(start, half_bones, rounds, norms)
    if not norms.min() > 1e-9:
        return None
    change = (stacked[:N_BONES] - start).reshape(N_BONES, 3 * n_skeletons)
    moved = (_JOINT_FROM_BONE_CHANGE @ change).reshape(N_UNIFORM_JOINTS, n_skeletons, 3).transpose(1, 0, 2)
    return joints + moved.reshape(joints.shape)


def _impose_known(joints: FloatArray, lengths: FloatArray, rounds: int) -> FloatArray | None:
    """impose_bone_lengths for skeletons (..., 20, 3) with every joint and length known (lengths above 1e-9 m),
    `rounds` > 0 and lengths (19,) or one row per skeleton: the rounds on the bone vectors (_bone_rounds), then
    the walk from the root with them, without going back to the joints in between (only the root's move is
    needed). None when that does not apply or a bone came near zero length (the caller then takes the general
    path)."""
    if joints.size == 0 or (lengths.ndim > 1 and lengths.shape[:-1] != joints.shape[:-2]):
        return None
    skeletons = joints.reshape(-1, N_UNIFORM_JOINTS, 3)
    n_skeletons = skeletons.shape[0]
    lengths_bones = lengths[:, None] if lengths.ndim == 1 else lengths.reshape(n_skeletons, N_BONES).T
    # checks: every round's bone lengths, the final ones and the target lengths, tested at once after the
    # rounds (fewer calls than testing the inputs first): an unknown joint makes its bones' lengths NaN, an
    # infinite one infinite or NaN, and a bad target length (unknown, infinite, 0 or below) fails too. The
    # rounds run on regardless, without warnings; the general path then redoes the call.
    checks = np.empty((rounds + 2, N_BONES, n_skeletons))
    checks[rounds + 1] = lengths_bones
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        start = (_BONE_FROM_JOINT @ skeletons).transpose(1, 0, 2)
        stacked = _bone_rounds(start, 0.5 * lengths_bones, rounds, checks)
        bones = stacked[:N_BONES]
        norm = np.sqrt(np.vecdot(bones, bones), out=checks[rounds])
    if not (checks.min() > 1e-9 and checks.max() < np.inf):
        return None
    # The buffer becomes [bones - start; bones scaled to their lengths] for one product with the walk.
    np.multiply((lengths_bones / norm)[..., None], bones, out=stacked[N_BONES:])
    np.subtract(bones, start, out=bones)
    walked = (_WALK_FROM_STACKED @ stacked.reshape(2 * N_BONES, 3 * n_skeletons)).reshape(
        N_UNIFORM_JOINTS, n_skeletons, 3
    )
    walked += skeletons[:, ROOT]
    return np.ascontiguousarray(walked.transpose(1, 0, 2)).reshape(joints.shape)


def impose_bone_lengths(
    joints_m: FloatArray, bone_length_m: FloatArray, rounds: int = BONE_PROJECTION_ROUNDS
) -> FloatArray:
    """Skeletons with each bone set to its length along its own direction, walking out from the root (the
    uniform skeleton of section 4.4: the merge averages joints, which shortens bones; this restores them).

    The walk alone piles every bone's length error onto the joints beyond it (a hand moves by the errors of
    five bones: arc3 face-on, fused 50 mm against 37 mm); `rounds` of `merge.project_bone_lengths` first, which
    move both ends of each bone, bring the lengths nearly right where the merge put the joints, so the exact
    walk that follows moves little. With every joint and length known (the engine's case) rounds and walk run on
    the bone vectors alone (_impose_known).

    joints_m: (..., 20, 3), NaN where unknown (a bone with an unknown end keeps its joint as is);
    bone_length_m: (..., 19) or (19,). Returns (..., 20, 3).
    """
    if rounds > 0:
        fast = _impose_known(np.asarray(joints_m, dtype=np.float64), np.asarray(bone_length_m, dtype=np.float64), rounds)
        if fast is not None:
            return fast
        joints_m = project_bone_lengths(joints_m, bone_length_m, rounds)
    lengths = np.asarray(bone_length_m, dtype=np.float64)
    finite = np.isfinite(joints_m)
    known = bool(finite.all()) and bool(np.isfinite(lengths).all())
    d, norm = _bone_vectors(joints_m if known else np.where(finite, joints_m, 0.0))
    if known and (norm > 1e-9).all():
        # Every joint and length known: the walk is one product with the root-to-joint paths.
        step = d * (lengths / norm)[..., None]
        return joints_m[..., ROOT : ROOT + 1, :] + _PATH @ step
    d = joints_m[..., BONE_CHILD, :] - joints_m[..., BONE_PARENT, :]
    norm = np.sqrt(np.sum(d * d, axis=-1, keepdims=True))
    with np.errstate(invalid="ignore", divide="ignore"):
        step = d * (np.broadcast_to(lengths, d.shape[:-1])[..., None] / norm)
    step = np.where(norm > 1e-9, step, np.nan)  # NaN where either end is unknown
    out = joints_m.copy()
    for level in BONE_LEVELS:  # five levels: each joint placed from its (already placed) parent
        placed = out[..., BONE_PARENT[level], :] + step[..., level, :]
        out[..., BONE_CHILD[level], :] = np.where(np.isfinite(placed), placed, joints_m[..., BONE_CHILD[level], :])
    return out


#: How long a joint no view has is held where the person's prediction puts it, and how long it then takes to
#: settle into its rest pose (settle_unseen_joints), seconds. A hand behind the back or a knee behind a chair for
#: a moment is best where it just was; an ankle under the field of view for seconds is not: held, it drifts with
#: its bones wherever the joints above it pull them (arc3 occlusion, the passer's ankles: 0.64 m off). Settling
#: over 0.5 s and 1 s gave the same walks (within 0.1 mm); 0.5 s was 0.1-2.4 mm better on arc3 occlusion seeds
#: 1-8; holding 0.25 s cost 1.3 mm on arc3 walk.
UNSEEN_HOLD_S = 0.5
UNSEEN_SETTLE_S = 0.5

# Each joint's rest pose from its parent (settle_unseen_joints): 0 stays where it is, 1 hangs straight down from
# its parent, 2 carries on its parent bone (a straight limb), 3 points forwards, a little down (a foot). A joint
# that was seen settles only on the legs and the head (_SETTLE_RULE): the arms are held, since a hand out of view
# is more often where it went than hanging (arc3 occlusion, the passer's hands: 91 mm held, 102 mm settled); a
# joint never seen (NaN) takes the full rule (_REST_RULE). The trunk, the shoulders and the hips never move: views
# lose them together with the whole body.
_REST_HOLD, _REST_DOWN, _REST_ON, _REST_FORWARD = 0, 1, 2, 3
_REST_RULE = np.zeros(N_UNIFORM_JOINTS, dtype=np.intp)
_SETTLE_RULE = np.zeros(N_UNIFORM_JOINTS, dtype=np.intp)
for _names, _rule, _settles in (
    (("KneeLeft", "KneeRight"), _REST_DOWN, True),
    (("ElbowLeft", "ElbowRight"), _REST_DOWN, False),
    (("Head", "AnkleLeft", "AnkleRight"), _REST_ON, True),
    (("WristLeft", "WristRight", "HandLeft", "HandRight"), _REST_ON, False),
    (("FootLeft", "FootRight"), _REST_FORWARD, True),
):
    for _name in _names:
        _REST_RULE[UNIFORM.index(_name)] = _rule
        _SETTLE_RULE[UNIFORM.index(_name)] = _rule if _settles else _REST_HOLD
_BONE_REST_RULE = _REST_RULE[BONE_CHILD]
_BONE_SETTLE_RULE = _SETTLE_RULE[BONE_CHILD]
_FOOT_DOWN = 0.3  # the foot's drop per unit forward, a foot at rest (ankle about 8 cm up, the foot's joint 3)


def unseen_weights(unseen_s: FloatArray) -> FloatArray:
    """(...) how far each unseen joint has settled into its rest pose, 0 to 1, after unseen_s seconds without a
    view (UNSEEN_HOLD_S held, then UNSEEN_SETTLE_S to settle; inf: never seen, 1; -inf: seen, 0)."""
    return np.clip((unseen_s - UNSEEN_HOLD_S) * (1.0 / UNSEEN_SETTLE_S), 0.0, 1.0)


# _SUBTREE[j, k]: joint k is j or lies beyond it, away from the root (a knee's: itself, the ankle and the foot):
# the joints whose root paths (_PATH) hold the bone ending at j; everything lies beyond the root
_SUBTREE = np.eye(N_UNIFORM_JOINTS, dtype=bool)
_SUBTREE[BONE_CHILD] |= (_PATH > 0).T
_SUBTREE[ROOT] = True


def settle_steps(unseen: BoolArray, unseen_s: FloatArray, tick_s: float) -> FloatArray:
    """(P, 20) the share of the way left to its rest pose that each joint moves this tick (settle_unseen_joints'
    weight), so that a joint is where unseen_weights puts it between its held position and its rest pose, at any
    tick rate: the held position each tick is the last tick's output, already moved part of the way.

    unseen: (P, 20) the joints no view has this tick; unseen_s: (P, 20) for how long each has had none (seconds;
    read only where unseen); tick_s: the time since the last tick. A joint settles only once the whole limb beyond
    it is unseen, timed from when the last of it was lost: a knee behind a chair stays where it was while its
    ankle is seen (settled, its shin would pull the seen ankle off its measurement)."""
    ages = np.where(unseen, unseen_s, -np.inf)
    limb_s = np.where(_SUBTREE[None], ages[:, None, :], np.inf).min(axis=2)  # -inf where any of the limb is seen
    now = unseen_weights(limb_s)
    before = unseen_weights(limb_s - tick_s)
    left = 1.0 - before
    return np.divide(now - before, left, out=np.ones_like(now), where=left > 0)


def settle_unseen_joints(joints_m: FloatArray, weight: FloatArray, bone_length_m: FloatArray) -> FloatArray:
    """Skeletons (P, 20, 3) with each joint moved the share weight (P, 20) of the way to its rest pose from its
    parent (_REST_RULE), parents first, so that a limb no view has for a while hangs from the joints that are seen
    instead of drifting; a joint not known at all (NaN: never seen) goes to its rest pose. bone_length_m: (P, 19).
    The trunk's joints, and any joint whose parent is unknown, stay as they are. Y is up."""
    out = np.array(joints_m, dtype=np.float64)
    weight = np.where(np.isnan(out[..., 0]), 1.0, weight)
    hips = out[:, _HIP_R] - out[:, _HIP_L]
    shoulders = out[:, _SHOULDER_R] - out[:, _SHOULDER_L]
    # the hips' left-to-right, or the shoulders' where the hips give none (unknown, or no horizontal extent)
    use_hips = np.hypot(hips[:, 0], hips[:, 2]) > 1e-9
    right = np.where(use_hips[:, None], hips, shoulders)
    # forward = up x right for up = +Y, horizontal, then tipped down a little (a foot rests toe down); NaN where
    # neither gives one (the feet then hang, as an unknown parent bone does)
    forward = np.stack([right[:, 2], np.full(len(out), -_FOOT_DOWN), -right[:, 0]], axis=-1)
    across = np.hypot(right[:, 0], right[:, 2])[:, None]
    forward[:, [0, 2]] = np.divide(forward[:, [0, 2]], across, out=np.full((len(out), 2), np.nan), where=across > 1e-9)
    forward /= np.sqrt(1.0 + _FOOT_DOWN * _FOOT_DOWN)
    down = np.array([0.0, -1.0, 0.0])
    for level in BONE_LEVELS:
        child = BONE_CHILD[level]
        held = out[:, child]
        rule = np.where(np.isnan(held[..., 0]), _BONE_REST_RULE[level], _BONE_SETTLE_RULE[level])  # (P, n)
        w = weight[:, child] * (rule > 0)
        if not (w > 0).any():
            continue
        parent = out[:, BONE_PARENT[level]]
        grand = BONE_PARENT[np.maximum(PARENT_BONE[level], 0)]
        on = parent - out[:, grand]
        with np.errstate(invalid="ignore", divide="ignore"):
            on = on / np.sqrt(np.sum(on * on, axis=-1, keepdims=True))
        direction = np.where((rule == _REST_DOWN)[..., None], down, on)
        direction = np.where((rule == _REST_FORWARD)[..., None], forward[:, None], direction)
        known = np.isfinite(direction).all(axis=-1, keepdims=True)
        direction = np.where(known, direction, down)  # a parent bone or a forward unknown: hang down
        rest = parent + bone_length_m[:, level, None] * direction
        moved = np.where(np.isnan(held), rest, held + w[..., None] * (rest - held))
        moved = np.where(np.isfinite(rest) & (w > 0)[..., None], moved, held)
        out[:, child] = moved
    return out
