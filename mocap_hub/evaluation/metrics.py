"""Evaluation metrics (issue 9), pure numpy: arrays in, numbers out, NaN where a joint or frame is unknown.

Shapes: T frames (output ticks), J = 20 uniform joints, S sensors. Positions in metres in one frame (the room's,
Y up) unless a name says otherwise; errors are reported in mm, angles in degrees, fractions in [0, 1].

With ground truth: joint errors, MPJPE overall / per joint group / per 10 deg bin of the actor's yaw relative to a
sensor, PCK, the reliability range of issue 7, mirrored frames, jitter, bone-length stability, calibration error
over time, time to lock, the paper's section 5.1 percent error of joint-to-root distances. Without ground truth:
inter-sensor agreement, extrinsics stability, left/right consistency (jitter and bone lengths need no truth).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from mocap_hub.flip import facing_angles_deg, forward_direction
from shared.topology import BONE_CHILD, BONE_PARENT, ROOT, UNIFORM

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

#: joint groups of the uniform skeleton, by name (MPJPE per group)
JOINT_GROUPS: dict[str, tuple[str, ...]] = {
    "torso": ("HipCenter", "Spine", "ShoulderCenter", "Head"),
    "left_arm": ("ShoulderLeft", "ElbowLeft", "WristLeft", "HandLeft"),
    "right_arm": ("ShoulderRight", "ElbowRight", "WristRight", "HandRight"),
    "left_leg": ("HipLeft", "KneeLeft", "AnkleLeft", "FootLeft"),
    "right_leg": ("HipRight", "KneeRight", "AnkleRight", "FootRight"),
}
GROUP_INDEX = {name: np.array([UNIFORM.index(j) for j in joints]) for name, joints in JOINT_GROUPS.items()}
HAND_LEFT = UNIFORM.index("HandLeft")
HAND_RIGHT = UNIFORM.index("HandRight")
#: the left/right joint pairs (left index, right index) of the uniform skeleton
LATERAL_PAIRS = np.array([(j, int(UNIFORM.mirror[j])) for j in range(UNIFORM.n_joints)
                          if "Left" in UNIFORM.joint_names[j]])  # fmt: skip

YAW_BIN_DEG = 10.0
PCK_THRESHOLD_M = 0.10
#: issue 7: fused MPJPE per bin at most this many times the single reference sensor's face-on MPJPE
RELIABLE_FACTOR = 1.5


def _nanmean(values: npt.ArrayLike, axis: int | tuple[int, ...] | None = None) -> FloatArray:
    """np.nanmean without the empty-slice warning: NaN where nothing is known."""
    v = np.asarray(values, dtype=np.float64)
    known = np.isfinite(v)
    count = known.sum(axis=axis)
    total = np.where(known, v, 0.0).sum(axis=axis)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.asarray(np.where(count > 0, total / np.maximum(count, 1), np.nan), dtype=np.float64)


def _float(value: npt.ArrayLike) -> float:
    return float(np.asarray(value, dtype=np.float64))


# --- accuracy against ground truth ------------------------------------------------------------------------------
def joint_errors_m(estimate_m: npt.ArrayLike, truth_m: npt.ArrayLike) -> FloatArray:
    """(..., J) Euclidean error of each joint, metres; NaN where either is unknown.

    estimate_m, truth_m: (..., J, 3), one frame, broadcast against each other.
    """
    e = np.asarray(estimate_m, dtype=np.float64)
    t = np.asarray(truth_m, dtype=np.float64)
    if e.shape[-2:] != t.shape[-2:] or e.shape[-1] != 3:
        raise ValueError(f"estimate {e.shape} and truth {t.shape} must both be (..., J, 3)")
    return np.asarray(np.linalg.norm(e - t, axis=-1), dtype=np.float64)


def mpjpe_mm(errors_m: npt.ArrayLike) -> float:
    """Mean per-joint position error over every known joint of every frame, mm (NaN when none is known).

    errors_m: (..., J) from joint_errors_m.
    """
    return _float(_nanmean(errors_m)) * 1000.0


def frame_mpjpe_mm(errors_m: npt.ArrayLike) -> FloatArray:
    """(T,) MPJPE of each frame, mm. errors_m: (T, J)."""
    return _nanmean(errors_m, axis=-1) * 1000.0


def mpjpe_per_group_mm(errors_m: npt.ArrayLike) -> dict[str, float]:
    """MPJPE of each joint group (JOINT_GROUPS), mm. errors_m: (..., J)."""
    e = np.asarray(errors_m, dtype=np.float64)
    return {name: mpjpe_mm(e[..., index]) for name, index in GROUP_INDEX.items()}


def pck(errors_m: npt.ArrayLike, threshold_m: float = PCK_THRESHOLD_M) -> float:
    """Percentage of correct keypoints as a fraction: known joints within threshold_m of the truth."""
    e = np.asarray(errors_m, dtype=np.float64)
    known = np.isfinite(e)
    if not known.any():
        return math.nan
    return float(np.count_nonzero(e[known] <= threshold_m) / np.count_nonzero(known))


def yaw_to_sensor_deg(truth_m: npt.ArrayLike, sensor_position_m: npt.ArrayLike) -> FloatArray:
    """(T,) the actor's yaw relative to a sensor, degrees in (-180, 180]: 0 when the actor faces it, signed as
    mocap_hub.flip.facing_angles_deg (counter-clockwise from above positive).

    truth_m: (T, J, 3) true joints, room frame; sensor_position_m: (3,) the sensor's position, room frame.
    """
    joints = np.asarray(truth_m, dtype=np.float64)
    position = np.asarray(sensor_position_m, dtype=np.float64).reshape(1, 3)
    if not len(joints):
        return np.zeros(0)
    yaw = facing_angles_deg(forward_direction(joints, "both"), joints[:, ROOT], position)
    return np.asarray(yaw[:, 0], dtype=np.float64)


@dataclass(frozen=True)
class YawBins:
    """Per 10 deg bin of yaw: bin b covers [lo_deg[b], lo_deg[b] + width). mpjpe_mm: (B,) NaN for an empty bin;
    frames: (B,) frames in the bin; mirrored: (B,) frames in the bin flagged mirrored."""

    lo_deg: FloatArray
    mpjpe_mm: FloatArray
    frames: npt.NDArray[np.int64]
    mirrored: npt.NDArray[np.int64]

    @property
    def width_deg(self) -> float:
        return float(self.lo_deg[1] - self.lo_deg[0]) if len(self.lo_deg) > 1 else 360.0

    def to_json(self) -> dict[str, list[float] | list[int] | float]:
        return {
            "width_deg": self.width_deg,
            "lo_deg": self.lo_deg.tolist(),
            "mpjpe_mm": [round(v, 3) if math.isfinite(v) else None for v in self.mpjpe_mm.tolist()],
            "frames": self.frames.tolist(),
            "mirrored": self.mirrored.tolist(),
        }


def yaw_bins(
    errors_m: npt.ArrayLike,
    yaw_deg: npt.ArrayLike,
    mirrored: npt.ArrayLike | None = None,
    width_deg: float = YAW_BIN_DEG,
) -> YawBins:
    """MPJPE per bin of yaw (bins with edges at multiples of width_deg, from -180 to 180).

    errors_m: (T, J); yaw_deg: (T,) in (-180, 180], NaN frames are left out; mirrored: (T,) bool or None.
    A bin's MPJPE is the mean over its frames' known joints.
    """
    e = np.asarray(errors_m, dtype=np.float64)
    yaw = np.asarray(yaw_deg, dtype=np.float64)
    if e.ndim != 2 or yaw.shape != e.shape[:1]:
        raise ValueError(f"errors {e.shape} must be (T, J) and yaw {yaw.shape} (T,)")
    if not (0 < width_deg <= 180 and (360.0 / width_deg).is_integer()):
        raise ValueError(f"width_deg must divide 360, got {width_deg}")
    flags = np.zeros(len(yaw), dtype=bool) if mirrored is None else np.asarray(mirrored, dtype=bool)
    n_bins = round(360.0 / width_deg)
    lo = np.asarray(-180.0 + width_deg * np.arange(n_bins), dtype=np.float64)
    ok = np.isfinite(yaw)
    index = np.clip(np.floor((np.where(ok, yaw, 0.0) + 180.0) / width_deg).astype(np.int64), 0, n_bins - 1)
    known = np.isfinite(e) & ok[:, None]
    total = np.bincount(index, weights=np.where(known, e, 0.0).sum(axis=1), minlength=n_bins)
    count = np.bincount(index, weights=known.sum(axis=1), minlength=n_bins)
    frames = np.bincount(index[ok], minlength=n_bins).astype(np.int64)
    flagged = np.bincount(index[ok & flags], minlength=n_bins).astype(np.int64)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_mm = np.where(count > 0, total / np.maximum(count, 1), np.nan) * 1000.0
    return YawBins(lo, mean_mm, frames, flagged)


@dataclass(frozen=True)
class ReliabilityRange:
    """The widest yaw interval [lo_deg, hi_deg] around face-on (yaw 0) in which every bin passes (issue 7).
    half_width_deg: min(-lo_deg, hi_deg), the "+-" figure; full_circle: every bin passes; threshold_mm: the
    per-bin limit used."""

    lo_deg: float
    hi_deg: float
    threshold_mm: float
    full_circle: bool

    @property
    def half_width_deg(self) -> float:
        return 180.0 if self.full_circle else max(0.0, min(-self.lo_deg, self.hi_deg))

    def to_json(self) -> dict[str, float | bool]:
        return {"lo_deg": self.lo_deg, "hi_deg": self.hi_deg, "half_width_deg": self.half_width_deg,
                "full_circle": self.full_circle, "threshold_mm": round(self.threshold_mm, 3)}  # fmt: skip


def reliability_range(bins: YawBins, threshold_mm: float) -> ReliabilityRange:
    """Issue 7's reliability range: starting at face-on (the bins either side of yaw 0), grow the interval one
    bin at a time on each side while the next bin has frames, MPJPE at most threshold_mm, and no mirrored frame.
    An empty or failing bin stops that side; each side ends at the back (+-180 deg) at the latest. Returns [0, 0] when neither bin next to face-on passes.
    """
    width = bins.width_deg
    n = len(bins.lo_deg)
    passing = (bins.frames > 0) & (bins.mpjpe_mm <= threshold_mm) & (bins.mirrored == 0)
    if passing.all():
        return ReliabilityRange(-180.0, 180.0, threshold_mm, True)
    zero = int(np.argmin(np.abs(bins.lo_deg)))  # the bin [0, width)
    half = n // 2  # each side stops at the back (yaw +-180)
    hi_count = 0
    while hi_count < half and passing[(zero + hi_count) % n]:
        hi_count += 1
    lo_count = 0
    while lo_count < half and passing[(zero - 1 - lo_count) % n]:
        lo_count += 1
    return ReliabilityRange(0.0 - lo_count * width, hi_count * width, threshold_mm, False)


def face_on_mpjpe_mm(bins: YawBins) -> float:
    """MPJPE of the two bins either side of face-on (yaw in [-width, width)), frame-weighted, mm."""
    zero = int(np.argmin(np.abs(bins.lo_deg)))
    pick = np.array([zero - 1, zero]) % len(bins.lo_deg)
    frames = bins.frames[pick]
    values = bins.mpjpe_mm[pick]
    ok = (frames > 0) & np.isfinite(values)
    if not ok.any():
        return math.nan
    return float(np.sum(values[ok] * frames[ok]) / np.sum(frames[ok]))


def mirrored_frames(estimate_m: npt.ArrayLike, truth_m: npt.ArrayLike) -> BoolArray:
    """(T,) frames whose left hand is nearer the true right hand than the true left hand (issue 7's flip test).

    estimate_m, truth_m: (T, J, 3). False where the left hand is unknown.
    """
    e = np.asarray(estimate_m, dtype=np.float64)
    t = np.asarray(truth_m, dtype=np.float64)
    to_left = np.linalg.norm(e[:, HAND_LEFT] - t[:, HAND_LEFT], axis=-1)
    to_right = np.linalg.norm(e[:, HAND_LEFT] - t[:, HAND_RIGHT], axis=-1)
    with np.errstate(invalid="ignore"):
        return np.asarray(np.isfinite(to_left) & np.isfinite(to_right) & (to_right < to_left))


def rate(flags: npt.ArrayLike) -> float:
    """Fraction of True in flags (NaN for none)."""
    f = np.asarray(flags, dtype=bool)
    return float(f.mean()) if f.size else math.nan


# --- smoothness and body shape (need no truth) ------------------------------------------------------------------
def jitter_mps2(joints_m: npt.ArrayLike, dt_s: float) -> float:
    """Mean joint acceleration magnitude, m/s^2, from second differences of consecutive frames.

    joints_m: (T, J, 3) on a regular grid dt_s apart; frames with an unknown joint leave that joint out.
    """
    j = np.asarray(joints_m, dtype=np.float64)
    if dt_s <= 0:
        raise ValueError(f"dt_s must be > 0, got {dt_s}")
    if len(j) < 3:
        return math.nan
    acceleration = (j[2:] - 2.0 * j[1:-1] + j[:-2]) / (dt_s * dt_s)
    return _float(_nanmean(np.linalg.norm(acceleration, axis=-1)))


def bone_lengths_m(joints_m: npt.ArrayLike) -> FloatArray:
    """(..., 19) bone lengths of uniform skeletons (..., J, 3), numbered by child joint (shared.topology)."""
    j = np.asarray(joints_m, dtype=np.float64)
    return np.asarray(np.linalg.norm(j[..., BONE_CHILD, :] - j[..., BONE_PARENT, :], axis=-1), dtype=np.float64)


def bone_length_std_mm(joints_m: npt.ArrayLike) -> float:
    """Bone-length stability: each bone's standard deviation over frames, averaged over bones, mm.

    joints_m: (T, J, 3). A rigid body gives 0.
    """
    lengths = bone_lengths_m(joints_m)
    known = np.isfinite(lengths)
    count = known.sum(axis=0)
    mean = np.where(known, lengths, 0.0).sum(axis=0) / np.maximum(count, 1)
    var = np.where(known, (lengths - mean) ** 2, 0.0).sum(axis=0) / np.maximum(count, 1)
    std = np.where(count >= 2, np.sqrt(var), np.nan)
    return _float(_nanmean(std)) * 1000.0


# --- calibration ------------------------------------------------------------------------------------------------
def rigid_error(estimate: npt.ArrayLike, truth: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Rotation error (deg) and translation error (mm) of estimated vs true transforms.

    estimate, truth: (..., 4, 4) world_from_sensor in one world frame. Returns ((...,), (...,)), NaN where the
    estimate is NaN. The rotation error is the angle of R_true^T R_est.
    """
    e = np.asarray(estimate, dtype=np.float64)
    t = np.asarray(truth, dtype=np.float64)
    if e.shape[-2:] != (4, 4) or t.shape[-2:] != (4, 4):
        raise ValueError(f"transforms must be (..., 4, 4), got {e.shape} and {t.shape}")
    e, t = np.broadcast_arrays(e, t)
    relative = np.swapaxes(t[..., :3, :3], -1, -2) @ np.where(np.isfinite(e[..., :3, :3]), e[..., :3, :3], 0.0)
    cos = np.clip((np.trace(relative, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    rotation_deg = np.degrees(np.arccos(cos))
    translation_mm = np.linalg.norm(e[..., :3, 3] - t[..., :3, 3], axis=-1) * 1000.0
    bad = ~np.all(np.isfinite(e.reshape(*e.shape[:-2], 16)), axis=-1)
    return np.where(bad, np.nan, rotation_deg), np.where(bad, np.nan, translation_mm)


def rigid_fit(source: npt.ArrayLike, target: npt.ArrayLike) -> FloatArray:
    """(4, 4) the rigid transform T minimising sum |target - T source|^2 (Kabsch on the centred points:
    scipy's Rotation.align_vectors, a rotation, never a reflection). source, target: (N, 3) corresponding
    points, finite, N >= 3 not all on a line (ValueError otherwise)."""
    p = np.asarray(source, dtype=np.float64)
    q = np.asarray(target, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or q.shape != p.shape or len(p) < 3:
        raise ValueError(f"rigid_fit: source and target must be the same (N >= 3, 3); got {p.shape} and {q.shape}")
    if not (np.isfinite(p).all() and np.isfinite(q).all()):
        raise ValueError("rigid_fit: the points must be finite")
    p_mean, q_mean = p.mean(axis=0), q.mean(axis=0)
    spread = np.linalg.svd(p - p_mean, compute_uv=False)
    if spread[1] <= 1e-9 * max(spread[0], 1.0):
        raise ValueError("rigid_fit: the source points lie on a line (no rotation about it is determined)")
    rotation = Rotation.align_vectors(q - q_mean, p - p_mean)[0].as_matrix()
    out = np.eye(4)
    out[:3, :3] = rotation
    out[:3, 3] = q_mean - rotation @ p_mean
    return out


def labels_swapped(estimate_m: npt.ArrayLike, truth_m: npt.ArrayLike) -> BoolArray:
    """(...,) skeletons (..., 20, 3) whose left/right joints lie nearer the true ones with their labels swapped
    (mean distance over the lateral joints known); False where none is known. Shapes broadcast."""
    e = np.asarray(estimate_m, dtype=np.float64)
    t = np.asarray(truth_m, dtype=np.float64)
    lateral = np.flatnonzero(UNIFORM.mirror != np.arange(UNIFORM.n_joints))
    as_labelled = _nanmean(np.linalg.norm(e[..., lateral, :] - t[..., lateral, :], axis=-1), axis=-1)
    swapped = _nanmean(np.linalg.norm(e[..., UNIFORM.mirror[lateral], :] - t[..., lateral, :], axis=-1), axis=-1)
    with np.errstate(invalid="ignore"):
        return np.asarray(swapped < as_labelled)


def time_to_hold_s(t_s: npt.ArrayLike, ok: npt.ArrayLike, since_s: float = -math.inf) -> float:
    """Seconds from since_s until ok became True and stayed True to the end (NaN if it never settles).

    t_s: (T,) increasing; ok: (T,) bool. Frames before since_s are ignored.
    """
    t = np.asarray(t_s, dtype=np.float64)
    flags = np.asarray(ok, dtype=bool)
    after = t >= since_s
    t, flags = t[after], flags[after]
    if not len(t) or not flags[-1]:
        return math.nan
    failing = np.flatnonzero(~flags)
    first = 0 if not len(failing) else int(failing[-1]) + 1
    start = t[0] if math.isinf(since_s) else since_s
    return float(t[first] - start)


def time_to_first_s(t_s: npt.ArrayLike, ok: npt.ArrayLike, since_s: float = -math.inf) -> float:
    """Seconds from since_s (default the first frame) to the first frame where ok is True (NaN if never)."""
    t = np.asarray(t_s, dtype=np.float64)
    flags = np.asarray(ok, dtype=bool) & (t >= since_s)
    hit = np.flatnonzero(flags)
    if not len(hit) or not len(t):
        return math.nan
    start = t[0] if math.isinf(since_s) else since_s
    return float(t[hit[0]] - start)


def extrinsics_stability(world_from_sensor: npt.ArrayLike) -> dict[str, float]:
    """How much an estimated world_from_sensor wanders over time, without truth.

    world_from_sensor: (T, 4, 4), NaN rows (uncalibrated) left out. Returns rotation_std_deg (RMS angle from the
    mean rotation), translation_std_mm (RMS distance from the mean position) and samples.
    """
    w = np.asarray(world_from_sensor, dtype=np.float64)
    ok = np.all(np.isfinite(w.reshape(len(w), 16)), axis=1) if len(w) else np.zeros(0, dtype=bool)
    w = w[ok]
    if len(w) < 2:
        return {"rotation_std_deg": math.nan, "translation_std_mm": math.nan, "samples": len(w)}
    rotations = Rotation.from_matrix(w[:, :3, :3])
    mean = rotations.mean()
    angle = (mean.inv() * rotations).magnitude()
    position = w[:, :3, 3]
    spread = np.linalg.norm(position - position.mean(axis=0), axis=-1)
    return {
        "rotation_std_deg": float(np.degrees(np.sqrt(np.mean(angle**2)))),
        "translation_std_mm": float(np.sqrt(np.mean(spread**2)) * 1000.0),
        "samples": len(w),
    }


# --- the paper's section 5.1 metric -----------------------------------------------------------------------------
def root_distance_error_pct(
    child_m: npt.ArrayLike, reference_m: npt.ArrayLike, reference_root_m: npt.ArrayLike | None = None
) -> FloatArray:
    """(T,) the paper's 5.1 metric per frame: percent error of joint-to-root distances of a child sensor's
    skeleton synced into the reference's frame, against the same distances of the reference skeleton.

    For each joint j other than the root: d_ref = |x_ref_j - r|, d_child = |x_child_j - r| with r the reference
    skeleton's root (Spine), error = |d_child - d_ref| / d_ref * 100; averaged over the joints known in both.
    child_m, reference_m: (T, J, 3) one frame; reference_root_m: (T, 3), default reference_m's Spine.
    A perfect calibration and identical skeletons give 0; a child shifted by a few cm gives a few percent.
    """
    child = np.asarray(child_m, dtype=np.float64)
    reference = np.asarray(reference_m, dtype=np.float64)
    if child.shape != reference.shape:
        raise ValueError(f"child {child.shape} and reference {reference.shape} must match")
    root = reference[:, ROOT] if reference_root_m is None else np.asarray(reference_root_m, dtype=np.float64)
    d_ref = np.linalg.norm(reference - root[:, None], axis=-1)
    d_child = np.linalg.norm(child - root[:, None], axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        pct = np.abs(d_child - d_ref) / d_ref * 100.0
    pct[:, ROOT] = np.nan
    pct = np.where(d_ref > 1e-6, pct, np.nan)
    return _nanmean(pct, axis=1)


def first_n_mean(values: npt.ArrayLike, n: int = 100) -> float:
    """Mean of the first n finite values (the paper averages 5.1 over 100 frames); NaN if none."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)][:n]
    return float(v.mean()) if len(v) else math.nan


# --- without ground truth ---------------------------------------------------------------------------------------
def agreement_mm(sensor_m: npt.ArrayLike, fused_m: npt.ArrayLike) -> float:
    """Agreement of one sensor with the fused result: the median distance of its joints to the fused
    skeleton's, over every known joint of every frame, mm. sensor_m, fused_m: (T, J, 3)."""
    d = joint_errors_m(sensor_m, fused_m)
    d = d[np.isfinite(d)]
    return float(np.median(d) * 1000.0) if len(d) else math.nan


def left_right_consistent(sensor_m: npt.ArrayLike, fused_m: npt.ArrayLike) -> BoolArray:
    """(T,) whether a sensor's skeleton keeps the fused skeleton's left and right: its left/right joints fit the
    fused ones better as they are than swapped. NaN-free; a frame with no lateral joint known counts as True.

    sensor_m, fused_m: (T, J, 3).
    """
    s = np.asarray(sensor_m, dtype=np.float64)
    f = np.asarray(fused_m, dtype=np.float64)
    left, right = LATERAL_PAIRS[:, 0], LATERAL_PAIRS[:, 1]
    lateral = np.concatenate([left, right])
    swapped = np.concatenate([right, left])
    straight = _nanmean(np.linalg.norm(s[:, lateral] - f[:, lateral], axis=-1), axis=1)
    crossed = _nanmean(np.linalg.norm(s[:, lateral] - f[:, swapped], axis=-1), axis=1)
    with np.errstate(invalid="ignore"):
        return np.asarray(~(crossed < straight))


def fused_side_swaps(fused_m: npt.ArrayLike) -> int:
    """How often consecutive fused frames swap left and right (the later frame fits the earlier better swapped).
    fused_m: (T, J, 3)."""
    f = np.asarray(fused_m, dtype=np.float64)
    if len(f) < 2:
        return 0
    return int(np.count_nonzero(~left_right_consistent(f[1:], f[:-1])))


def id_swaps(person_actor: Sequence[Mapping[int, int]]) -> int:
    """How many times a fused person id changed the true actor it stands for, over ticks ({person_id: actor})."""
    last: dict[int, int] = {}
    swaps = 0
    for mapping in person_actor:
        for person, actor in mapping.items():
            if person in last and last[person] != actor:
                swaps += 1
            last[person] = actor
    return swaps
