"""Time alignment: every sensor's skeletons at the output tick's time (issue 7, section 1).

This replaces the paper's MPI barrier (Duong and Choi, section 4.2). Frames arrive whenever they arrive, stamped
on their node's clock. Each sensor has a bounded ring of recent frames; a frame's capture stamp is first
de-jittered against the sensor's frame rate (CaptureDejitter, a least-squares fit of the stamps to the
tracker's regular capture beat on the node clock: the stamps jitter by a few ms, the beat does not), then mapped to hub time through the sensor's ClockModel. At each
output tick every sensor's frames within the deadline of the tick are taken; a body seen in the frames on both
sides of the tick is interpolated linearly to the tick's time, a body seen on one side only is held. Frames
that arrive after a tick they should have served are counted as late, never waited for.

All sensors' rings are stored in one set of arrays, so a tick's bracket search, gather, forward kinematics
(`rebuild`: shared.kinematics.forward_kinematics's rule, the angle set rebuilt with each body's bone lengths as
shared.packets.rebuild_bodies does per frame) and interpolation run once for every sensor and body together.
A tick costs a near-fixed number of numpy calls whatever the sensor and body counts (a few dozen for the bracket,
gathers and interpolation, as many for the one batched rebuild of the frames new since the last tick), and at 3
sensors that number is the cost, so the layouts are chosen to keep it small: one argmin finds both bracketing frames, an empty ring slot stands in for a
missing side, each body is one packet row for the rebuild and one row for the ticks.
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

try:  # numpy's einsum and count_nonzero without their Python wrappers (1.5 and 0.3 us a call, several calls a
    # tick); the same functions underneath
    from numpy._core.multiarray import c_einsum as _einsum
    from numpy._core.multiarray import count_nonzero as _count_nonzero
except ImportError:  # pragma: no cover - another numpy layout
    _einsum = np.einsum
    _count_nonzero = np.count_nonzero

from shared.kinematics import ROOT_REFERENCE
from shared.protocol import Frame
from shared.topology import (
    BONE_CHILD,
    BONE_GRANDPARENT,
    BONE_LEVELS,
    BONE_PARENT,
    N_BONES,
    N_UNIFORM_JOINTS,
    PARENT_BONE,
    ROOT,
    JointStatus,
)

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]


# Forward kinematics works on the bones sorted by tree level, so that each of the five levels is a slice (a view,
# not a gather) of every per-bone array. Computed once.
_LEVEL_ORDER = np.concatenate(BONE_LEVELS)  # level-order position -> bone
_LEVEL_POSITION = np.argsort(_LEVEL_ORDER)  # bone -> level-order position
_HAS_PARENT_BONE = PARENT_BONE[_LEVEL_ORDER] >= 0
# Level-order position of each bone's parent bone (0 for root bones, which never use it).
_PARENT_POSITION = np.where(_HAS_PARENT_BONE, _LEVEL_POSITION[np.maximum(PARENT_BONE[_LEVEL_ORDER], 0)], 0)
_PARENT_JOINT = BONE_PARENT[_LEVEL_ORDER]
_CHILD_JOINT = BONE_CHILD[_LEVEL_ORDER]
_GRANDPARENT_JOINT = np.maximum(BONE_GRANDPARENT[_LEVEL_ORDER], 0)
_LEVEL_BOUNDS = np.cumsum([0] + [len(level) for level in BONE_LEVELS])


def _parents_of(lo: int, hi: int) -> slice | IntArray:
    """The parent positions of the level [lo, hi): a slice where they are consecutive (a view, no gather)."""
    positions = _PARENT_POSITION[lo:hi]
    if np.array_equal(positions, np.arange(positions[0], positions[0] + len(positions))):
        return slice(int(positions[0]), int(positions[0]) + len(positions))
    return positions


# Per level: its slice of level-order positions, its bones' parent-bone positions (a slice where it can be), parent
# and child joints.
_LEVELS = tuple(
    (slice(int(lo), int(hi)), _parents_of(int(lo), int(hi)), _PARENT_JOINT[lo:hi], _CHILD_JOINT[lo:hi])
    for lo, hi in itertools.pairwise(_LEVEL_BOUNDS)
)
if not (_LEVELS[0][0] == slice(0, len(BONE_LEVELS[0])) and not _HAS_PARENT_BONE[_LEVELS[0][0]].any()):
    raise ImportError("alignment: the first tree level must hold exactly the root bones")
_LEVEL_OF_POSITION = np.repeat(np.arange(len(BONE_LEVELS)), [len(level) for level in BONE_LEVELS])
# Directions are carried with the sign of their level, e = (-1)^level d: a bone's true direction is d = R a with
# a = -d(parent bone), so e = R e(parent) and every level is a plain product with the bone's own rotation matrix.
# The sign comes back where the directions are used: in the path matrix, and per level on the partial path.
_LEVEL_SIGN = np.where(_LEVEL_OF_POSITION % 2 == 0, 1.0, -1.0)[:, None]  # (19, 1)
_PARENT_LEVEL_SIGN = -_LEVEL_SIGN  # the sign of each bone's parent's level (root bones never use it)
# path[j, k]: the bone at level-order position k lies on the chain from the root to joint j (its own bone included),
# with that bone's level sign.
_PATH = np.zeros((N_UNIFORM_JOINTS, N_BONES))
for _k in range(N_BONES):
    _PATH[_CHILD_JOINT[_k], _k] = 1.0
    _PATH[_CHILD_JOINT[_k]] += _PATH[_PARENT_JOINT[_k]]  # parents come first in level order
_SIGNED_PATH = _PATH * _LEVEL_SIGN[:, 0]
# The cross-product matrix [r]x has entry e = sign[e] * r[component[e]] (row-major, 0 on the diagonal).
_SKEW_COMPONENT = np.array([0, 2, 1, 2, 0, 0, 1, 0, 0])
_SKEW_SIGN = np.array([0.0, -1.0, 1.0, 1.0, 0.0, -1.0, -1.0, 1.0, 0.0])[:, None, None]
_SKEW_GATHER_MAX = 400  # rotations (bones times bodies) up to which the gather of nine entries is the faster
_ROOT_REFERENCE = np.asarray(ROOT_REFERENCE, dtype=np.float64)
# The root bones turn the fixed reference direction; a coordinate axis picks a column of their matrices.
_REFERENCE_AXIS = int(np.argmax(_ROOT_REFERENCE)) if np.array_equal(np.sort(_ROOT_REFERENCE), [0.0, 0.0, 1.0]) else -1


def _rotation_matrices(rotvec: FloatArray) -> FloatArray:
    """Rotation vectors (3, K, N) to rotation matrices (3, 3, K, N), by Rodrigues' formula in terms of the vector
    itself, R = cos(t) I + sin(t)/t [r]x + (1 - cos(t))/t^2 r r^T, so no axis is divided out. Components come
    first, so that every operation runs along the K * N rotations at once."""
    _, k, n = rotvec.shape
    theta = np.sqrt(_einsum("ikn,ikn->kn", rotvec, rotvec))
    safe = np.maximum(theta, 1e-150)  # theta = 0: the skew and outer terms vanish with r, any finite factor does
    cos = np.cos(theta)
    matrices = _einsum("ikn,jkn,kn->ijkn", rotvec, rotvec, (1.0 - cos) / (safe * safe))  # (r_i r_j) q, one call
    flat = matrices.reshape(9, k, n)
    skew = rotvec * (np.sin(safe) / safe)  # [r]x sin(t)/t
    if k * n <= _SKEW_GATHER_MAX:  # few rotations: one gather of the nine entries (fewer calls)
        flat += skew.take(_SKEW_COMPONENT, axis=0) * _SKEW_SIGN
    else:  # many: the six off-diagonal entries one by one (less memory traffic than nine)
        flat[1] -= skew[2]
        flat[2] += skew[1]
        flat[3] += skew[2]
        flat[5] -= skew[0]
        flat[6] -= skew[1]
        flat[7] += skew[0]
    flat[::4] += cos  # the diagonal
    return matrices


def _forward_kinematics(
    root_m: FloatArray, rotvec: FloatArray, rebuilt: npt.NDArray[np.bool_], every_bone: bool,
    bone_length_m: FloatArray, raw_joints_m: FloatArray | None, out: FloatArray | None = None,
) -> FloatArray:
    """rebuild()'s joints, components first and bodies last so that the per-level work runs along the bones and
    bodies (numpy is slow on arrays whose innermost axis is a 3-vector): root_m (3, N); rotvec (3, 19, N), rebuilt
    (19, N) and bone_length_m (19, N), all three in level order; every_bone: rebuilt.all(); raw_joints_m
    (N, 20, 3) as given (the root's row is not read), needed only when not every_bone. Returns (3, 20, N), into
    out if given (any strides)."""
    n = root_m.shape[1]
    rotation = _rotation_matrices(rotvec)
    if not every_bone:
        if raw_joints_m is None:
            raise ValueError("_forward_kinematics: raw joints are needed where a bone is not rebuilt")
        raw = raw_joints_m.transpose(2, 1, 0).copy()
        raw[:, ROOT] = root_m
        from_rebuilt = _HAS_PARENT_BONE[:, None] & rebuilt[_PARENT_POSITION]
        # The parent's direction where the parent bone is not rebuilt: from the raw joints, with its level's sign.
        raw_parent = raw.take(_PARENT_JOINT, axis=1) - raw.take(_GRANDPARENT_JOINT, axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):  # a raw joint unknown or two on one spot
            raw_parent /= np.sqrt(_einsum("ikn,ikn->kn", raw_parent, raw_parent))
        raw_parent *= _PARENT_LEVEL_SIGN
    # Stored bones first, so that the offsets go to the path product without a copy; worked on as (3, 19, N).
    directions_by_bone = np.empty((N_BONES, 3, n))
    directions = directions_by_bone.transpose(1, 0, 2)
    for level, parent_position, _, _ in _LEVELS:
        if level.start == 0:  # the root bones turn the fixed reference direction
            if _REFERENCE_AXIS >= 0:
                directions[:, level] = rotation[:, _REFERENCE_AXIS, level]
            else:
                directions[:, level] = _einsum("ijkn,j->ikn", rotation[:, :, level], _ROOT_REFERENCE)
            continue
        if isinstance(parent_position, slice):
            a = directions[:, parent_position]
        else:
            a = directions.take(parent_position, axis=1)
        if not every_bone:
            a = np.where(from_rebuilt[level], a, raw_parent[:, level])
        _einsum("ijkn,jkn->ikn", rotation[:, :, level], a, out=directions[:, level])
    offsets_by_bone = bone_length_m[:, None] * directions_by_bone
    if every_bone:
        joints = (_SIGNED_PATH @ offsets_by_bone.reshape(N_BONES, -1)).reshape(N_UNIFORM_JOINTS, 3, n)
        return np.add(joints.transpose(1, 0, 2), root_m[:, None], out=out)
    offsets_by_bone *= _LEVEL_SIGN[:, :, None]
    offsets = offsets_by_bone.transpose(1, 0, 2)
    joints = np.empty((3, N_UNIFORM_JOINTS, n)) if out is None else out
    joints[:, ROOT] = root_m
    raw_child = raw.take(_CHILD_JOINT, axis=1)
    for level, _, parent, child in _LEVELS:
        placed = joints.take(parent, axis=1) + offsets[:, level]
        joints[:, child] = np.where(rebuilt[level], placed, raw_child[:, level])
    return joints


def _status(raw_status: npt.NDArray[np.int8], rebuilt: npt.NDArray[np.bool_], every_bone: bool) -> npt.NDArray[np.int8]:
    """(N, 20): TRACKED where a joint's bone is rebuilt (rebuilt: (19, N) in level order), else the raw status at
    most INFERRED; the root keeps its own."""
    if every_bone:
        status = np.full(raw_status.shape, np.int8(JointStatus.TRACKED))
        status[:, ROOT] = raw_status[:, ROOT]
        return status
    status = np.minimum(raw_status, np.int8(JointStatus.INFERRED))
    # TRACKED is the largest status, so where a bone is rebuilt the maximum sets it, elsewhere it keeps the raw one.
    status[:, _CHILD_JOINT] = np.maximum(status[:, _CHILD_JOINT], rebuilt.T * np.int8(JointStatus.TRACKED))
    status[:, ROOT] = raw_status[:, ROOT]
    return status


def rebuild(
    root_m: FloatArray,
    rotvec: FloatArray,
    valid: npt.NDArray[np.bool_],
    raw_joints_m: FloatArray,
    raw_status: npt.NDArray[np.int8],
    bone_length_m: FloatArray,
) -> tuple[FloatArray, npt.NDArray[np.int8]]:
    """Forward kinematics of N body packets at once: shared.kinematics.forward_kinematics's result (the same
    rule, section 4.4), written for the hub's hot path: every bone's rotation matrix is built once from the
    rotation vectors as sent (Rodrigues), then each of the five tree levels is one matrix-vector product; when
    every bone is rebuilt the joints are one product of the bone offsets with the tree's root-to-joint paths.

    root_m: (N, 3); rotvec: (N, 19, 3); valid: (N, 19); raw_joints_m: (N, 20, 3) with the root at ROOT;
    raw_status: (N, 20); bone_length_m: (N, 19). Returns joints (N, 20, 3) and status (N, 20).
    A bone whose length is not finite cannot be rebuilt: its joint keeps the raw position.
    """
    lengths = bone_length_m.T.take(_LEVEL_ORDER, axis=0)
    rebuilt = valid.T.take(_LEVEL_ORDER, axis=0) & np.isfinite(lengths)
    every_bone = bool(rebuilt.all())
    joints = _forward_kinematics(
        root_m.T, rotvec.transpose(2, 1, 0).take(_LEVEL_ORDER, axis=1), rebuilt, every_bone, lengths, raw_joints_m
    )
    return np.ascontiguousarray(joints.transpose(2, 1, 0)), _status(raw_status, rebuilt, every_bone)


class CaptureDejitter:
    """Removes timestamp jitter from a regular frame stream (node clock, ns).

    A tracker captures on a regular beat; its host stamps the frames with a few ms of jitter. Each stamp is
    replaced by its beat's time on a least-squares line through the stamps of the last window_s against their beat
    numbers (a dropped frame counts its beat), evaluated at the newest beat. The line's slope, the period, is held
    towards the nominal period by a prior of PERIOD_PRIOR_PPM (how far a sensor's true rate may be from its
    nominal one on the host's clock: crystals, and rates such as 29.97 Hz announced as 30): N stamps of jitter s
    fix the period only to s * sqrt(12 / N^3), so for the first second the nominal period is the better guess. Unlike a fixed-gain loop, whose error stays at the level its gain lets through, the error
    keeps falling as the window fills (about 2 sigma / sqrt(N) at the newest beat, for N stamps of jitter sigma).

    A stamp more than _RESTART_FRACTION of a period off the beat, or before the last beat (a clock step either
    way), restarts the fit once the next stamp is off the old beat too; a single such stamp (a host hiccup) is left
    as stamped and kept out of the fit. A run of stamps all off to one side (the beat's phase moved by less than
    that: the innovations' running mean, each innovation clipped at _CLIP_SIGMAS of the jitter so one outlier
    cannot move it, is then far beyond what the jitter explains) restarts it too. Sums are exact integers, so
    hours of stamps lose no precision.
    """

    PERIOD_PRIOR_PPM = 1000.0
    #: A stamp this far (fraction of a period) from the predicted beat restarts the fit.
    _RESTART_FRACTION = 0.3
    #: Beats before the period is fitted at all (before, the nominal period alone).
    _MIN_FIT_BEATS = 10
    #: Gain of the innovations' running mean, and how many of its standard deviations mean a moved phase.
    _DRIFT_GAIN = 0.1
    _DRIFT_SIGMAS = 5.0
    #: Innovations enter the running mean clipped at this many jitter deviations.
    _CLIP_SIGMAS = 3.0
    #: A stream whose stamps are off the beat this often (exponential average over about 1 / _OFF_BEAT_GAIN
    #: stamps) is not on the announced beat at all, for instance a 30 Hz sensor whose node sends two frames in
    #: three (announced as 20 Hz): it is passed through as stamped, since fitting a wrong beat adds error.
    _OFF_BEAT_LIMIT = 0.2
    _OFF_BEAT_GAIN = 0.05

    def __init__(self, rate_hz: float = 30.0, window_s: float = 20.0) -> None:
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        if not window_s > 0:
            raise ValueError(f"window_s must be > 0, got {window_s}")
        self.nominal_period_ns = 1e9 / rate_hz
        self.window_beats = max(self._MIN_FIT_BEATS, round(window_s * rate_hz))
        self.restarts = 0
        #: True once the stream proved not to be on the announced beat: stamps pass through unchanged
        self.bypassed = False
        self._off_beat_rate = 0.0
        self._stamps = 0
        self.reset()

    def reset(self) -> None:
        self.period_ns = self.nominal_period_ns
        self._anchor_ns: int | None = None  # the first stamp since the (re)start: times are relative to it
        self._beats: deque[tuple[int, int]] = deque()  # (beat number, stamp - anchor)
        self._sum_n = self._sum_nn = self._sum_t = self._sum_nt = self._sum_tt = 0
        self._last_beat = 0
        self._last_fit_ns = 0.0  # the line at the last beat, relative to the anchor
        self._innovation_mean_ns = 0.0
        self._jitter_var_ns2: float | None = None
        self._off_beat = False  # the previous stamp was off the beat (kept out of the fit)

    def _add(self, beat: int, t_rel: int) -> None:
        self._beats.append((beat, t_rel))
        self._sum_n += beat
        self._sum_nn += beat * beat
        self._sum_t += t_rel
        self._sum_nt += beat * t_rel
        self._sum_tt += t_rel * t_rel
        while beat - self._beats[0][0] >= self.window_beats:
            old_beat, old_t = self._beats.popleft()
            self._sum_n -= old_beat
            self._sum_nn -= old_beat * old_beat
            self._sum_t -= old_t
            self._sum_nt -= old_beat * old_t
            self._sum_tt -= old_t * old_t

    def _fit(self, beat: int) -> float:
        """The line at `beat` (relative to the anchor), after refitting the period."""
        n = len(self._beats)
        # Centred sums times n, exact: n Sxx, n Sxy, n Syy.
        dxx = n * self._sum_nn - self._sum_n * self._sum_n
        dxy = n * self._sum_nt - self._sum_n * self._sum_t
        if n >= self._MIN_FIT_BEATS and dxx > 0:
            dyy = n * self._sum_tt - self._sum_t * self._sum_t
            residual = (dyy * dxx - dxy * dxy) / (n * dxx)  # the plain fit's sum of squared residuals
            self._jitter_var_ns2 = max(residual, 0.0) / (n - 2)
            prior = self._jitter_var_ns2 / (self.PERIOD_PRIOR_PPM * 1e-6 * self.nominal_period_ns) ** 2
            self.period_ns = (dxy / n + prior * self.nominal_period_ns) / (dxx / n + prior)
        else:
            self.period_ns = self.nominal_period_ns
        return self._sum_t / n + self.period_ns * ((n * beat - self._sum_n) / n)

    def _restart(self, t_capture_ns: int) -> int:
        self.reset()
        self._anchor_ns = t_capture_ns
        self._add(0, 0)
        return t_capture_ns

    def __call__(self, t_capture_ns: int) -> int:
        t = int(t_capture_ns)
        if self.bypassed:
            return t
        if self._anchor_ns is None:
            return self._restart(t)
        t_rel = t - self._anchor_ns
        steps = round((t_rel - self._last_fit_ns) / self.period_ns)
        stepped_back = steps < 0  # a whole period before the last beat: the clock stepped back
        if steps == 0:  # repeated (or jitter around the last beat): leave it as stamped
            return t
        beat = self._last_beat + steps
        innovation = t_rel - (self._last_fit_ns + steps * self.period_ns)
        off_beat = stepped_back or abs(innovation) > self._RESTART_FRACTION * self.period_ns
        self._stamps += 1
        self._off_beat_rate += self._OFF_BEAT_GAIN * (float(off_beat) - self._off_beat_rate)
        if self._stamps * self._OFF_BEAT_GAIN >= 1.0 and self._off_beat_rate > self._OFF_BEAT_LIMIT:
            self.bypassed = True
            return t
        if off_beat:
            if not self._off_beat:  # one stamp off the beat is a hiccup until the next one confirms a step
                self._off_beat = True
                return t
            self.restarts += 1
            return self._restart(t)
        self._off_beat = False
        moved = False
        if self._jitter_var_ns2 is not None:
            clip = self._CLIP_SIGMAS * math.sqrt(self._jitter_var_ns2) + 1.0
            clipped = min(max(innovation, -clip), clip)
            self._innovation_mean_ns += self._DRIFT_GAIN * (clipped - self._innovation_mean_ns)
            spread = math.sqrt(self._jitter_var_ns2 * self._DRIFT_GAIN / (2.0 - self._DRIFT_GAIN))
            moved = abs(self._innovation_mean_ns) > self._DRIFT_SIGMAS * spread + 1.0
        else:
            self._innovation_mean_ns += self._DRIFT_GAIN * (innovation - self._innovation_mean_ns)
        if moved:
            self.restarts += 1
            return self._restart(t)
        self._add(beat, t_rel)
        self._last_beat = beat
        self._last_fit_ns = self._fit(beat)
        return self._anchor_ns + round(self._last_fit_ns)


@dataclass(frozen=True, eq=False)
class AlignedBodies:
    """Every sensor body at one tick, flattened over N bodies.

    sensor_index: (N,) the body's sensor (slot index into the aligner's sensors); body_id: (N,) the sensor's own
    body id; joints_m: (N, 20, 3) uniform skeleton in the sensor's frame, metres, rebuilt with the bone lengths
    given; status: (N, 20) int8; bone_length_m: (N, 19) the bone lengths the sensor measured (NaN where not);
    alpha_deg, beta_deg: (N,) the confidence angles of the upper and lower body the node computed, degrees, of the
    frame nearer the tick;
    weight_after: (N,) interpolation weight of the later frame (0: the earlier frame held, 1: the later held);
    seq_before, seq_after: (N,) the frames used (-1 where none); t_before_hub_ns, t_after_hub_ns: (N,) their hub
    times (the later one equals the earlier when a frame is held).
    """

    sensor_index: IntArray
    body_id: IntArray
    joints_m: FloatArray
    status: npt.NDArray[np.int8]
    bone_length_m: FloatArray
    alpha_deg: FloatArray
    beta_deg: FloatArray
    weight_after: FloatArray
    seq_before: npt.NDArray[np.int64]
    seq_after: npt.NDArray[np.int64]
    t_before_hub_ns: npt.NDArray[np.int64]
    t_after_hub_ns: npt.NDArray[np.int64]

    @property
    def n(self) -> int:
        return len(self.sensor_index)


BoneLengthLookup = Callable[[IntArray, IntArray], FloatArray]
"""(sensor_index (N,), body_id (N,)) -> (N, 19) the bone lengths to rebuild each body with."""

#: The hub time of an empty ring slot: so far in the past that it is beyond every deadline, yet subtracting a
#: tick's time from it cannot overflow int64.
_EMPTY = -(2**62)
#: The ring slot of the empty frame that stands in for a missing side (see FrameAligner).
_NO_FRAME = 0

# A stored frame's bodies as the ticks read them, one float64 row per body: the rebuilt joints (flattened), their
# status, the bone lengths the packet carries, its alpha and beta. One row means one gather per bracketing frame.
# Until the frame is rebuilt, the status columns hold the packet's own (raw) status.
_JOINTS = slice(0, 3 * N_UNIFORM_JOINTS)
_STATUS = slice(_JOINTS.stop, _JOINTS.stop + N_UNIFORM_JOINTS)
_BONES = slice(_STATUS.stop, _STATUS.stop + N_BONES)
_ALPHA = _BONES.stop
_BETA = _ALPHA + 1
_ROW = _BETA + 1
_AFTER_JOINTS = slice(_STATUS.start, _ROW)  # everything but the joints: taken from the nearer frame
_BUILT = slice(0, _BONES.stop)  # what the rebuild writes (the bone lengths as the packet has them)
# A stored frame's bodies as the rebuild reads them, one float64 row per body (one gather): the packet's rotation
# vectors (19 x 3), root, valid flags (1.0 or 0.0), bone lengths and status.
_P_ROTVEC = slice(0, 3 * N_BONES)
_P_ROOT = slice(_P_ROTVEC.stop, _P_ROTVEC.stop + 3)
_P_VALID = slice(_P_ROOT.stop, _P_ROOT.stop + N_BONES)
_P_BONES = slice(_P_VALID.stop, _P_VALID.stop + N_BONES)
_P_STATUS = slice(_P_BONES.stop, _P_BONES.stop + N_UNIFORM_JOINTS)
_PACKET = _P_STATUS.stop
# A stored frame's times, one int64 column per ring slot: its hub time t, 1 - t and its seq. The bracket search
# reads the first two as one array: u = t_tick - t is in [0, deadline] for a frame that may serve as the earlier
# one, the nearest with the smallest u; u = -t_tick - (1 - t) = t - t_tick - 1 is in [0, deadline - 1] for one that
# may serve as the later. Taken as unsigned, u of a frame on the wrong side is huge, so both sides are one argmin;
# the empty frame's u is set to just beyond the deadline at each tick, so that it wins where no frame serves.
# The fourth row flags a frame pushed and not rebuilt yet.
_T, _T_AFTER, _SEQ, _STALE = 0, 1, 2, 3


_ONE_SCALE = np.ones((1, 1))  # (the looked-up lengths' scale without a ray bias; never indexed then)


def _move_back_along_rays(joints: FloatArray, lengths: FloatArray, bias_m: float) -> None:
    """In place: every joint (N, 20, 3) bias_m further from the sensor along its ray, j (1 + d / |j|) (at most
    doubled, for a joint nearer than d), and each measured bone length (N, 19) by the change of its bone."""
    # (take and vecdot: a third less than fancy indexing and einsum on a frame's few rows)
    before = joints.take(BONE_CHILD, axis=1) - joints.take(BONE_PARENT, axis=1)
    distance = np.sqrt(np.vecdot(joints, joints))[..., None]
    joints *= 1.0 + bias_m / np.maximum(distance, bias_m)
    after = joints.take(BONE_CHILD, axis=1) - joints.take(BONE_PARENT, axis=1)
    lengths *= np.sqrt(np.vecdot(after, after) / np.maximum(np.vecdot(before, before), 1e-18))


class FrameAligner:
    """The ring buffers of every sensor and the per-tick alignment.

    capacity: frames kept per sensor; max_bodies: bodies kept per frame (more are dropped and counted);
    deadline_ns: a frame serves a tick only within this distance of the tick's time. own_lengths: rebuild each
    body with the bone lengths its packet carries where it has them (which gives back the sensor's own joints),
    the lookup's lengths only for the others; False: the lookup's lengths for every bone (section 4.4).
    ray_bias_m: every rebuilt joint is moved this far away from the sensor along its viewing ray (the trackers
    place joints that far in front of the true joint centres; mocap_hub.engine.EngineConfig.ray_bias_mm); 0: not.

    Each frame is rebuilt (forward kinematics) once, at the first tick that needs it, with the lengths then; all
    frames a tick needs are rebuilt in one batch. With own_lengths the lookup is asked only for the bodies that
    have a rebuildable bone without a length of their own (a bone the node measured longer than the wire allows),
    since the lengths of bones that are not rebuilt do not matter.

    Each sensor's ring has one more slot than its capacity, slot 0, never pushed to: an empty frame (no bodies,
    NaN rows) that stands for "no frame" on a side of the tick, so that the gathers need no masks.
    """

    def __init__(
        self, capacity: int = 8, max_bodies: int = 6, deadline_ns: int = 33_333_333, own_lengths: bool = False,
        ray_bias_m: float = 0.0,
    ) -> None:
        if capacity < 2 or max_bodies < 1 or deadline_ns <= 0:
            raise ValueError(
                f"FrameAligner: need capacity >= 2, max_bodies >= 1, deadline_ns > 0; got {capacity}, "
                f"{max_bodies}, {deadline_ns}"
            )
        self.capacity = capacity
        self.max_bodies = max_bodies
        self._body_slots = np.arange(max_bodies)
        self.deadline_ns = int(deadline_ns)
        self.own_lengths = own_lengths
        self.ray_bias_m = float(ray_bias_m)
        self.sensor_ids: list[str] = []
        self._slot: dict[str, int] = {}
        self._next: list[int] = []  # per sensor, the ring slot the next frame goes to
        self._alloc(0)
        self._tick_pair = np.zeros((2, 1), dtype=np.int64)  # (t_tick, -t_tick): subtracted from a slot's (t, 1 - t)
        self._grids: dict[tuple[int, int], tuple[IntArray, IntArray, IntArray, IntArray]] = {}
        self.late_frames = 0
        self.dropped_bodies = 0
        self.last_tick_ns: int | None = None

    def _alloc(self, n: int) -> None:
        c, b = self.capacity + 1, self.max_bodies  # slot 0 is the empty frame
        self._meta = np.zeros((n, 4, c), dtype=np.int64)  # (sensor, what, slot): the bracket reduces along slots
        self._meta[:, _T] = _EMPTY
        self._meta[:, _T_AFTER] = -_EMPTY
        self._meta[:, _SEQ] = -1
        self._body_key = np.zeros((n, c, b), dtype=np.int64)  # body id + 1; 0: no body in that slot
        # The packets as sent, for the rebuild (see _PACKET), and their raw joints (the root's row unused: the
        # root travels apart), read only where a bone is not rebuilt.
        self._packet = np.zeros((n, c, b, _PACKET))
        self._raw = np.full((n, c, b, N_UNIFORM_JOINTS, 3), np.nan)
        # What the ticks read (see _ROW): bone lengths and angles from the packet, joints once rebuilt.
        self._rows = np.full((n, c, b, _ROW), np.nan)
        self._sensor_rows = np.arange(n)[:, None]
        self._used_bodies = 0  # the largest body count held, so ticks gather only that many

    _ARRAYS = ("_meta", "_body_key", "_packet", "_raw", "_rows")

    def _grow(self) -> None:
        old = {name: getattr(self, name) for name in self._ARRAYS}
        n = self._meta.shape[0]
        used = self._used_bodies
        self._alloc(max(4, 2 * n))
        for name, prev in old.items():
            getattr(self, name)[:n] = prev
        self._used_bodies = used

    def add_sensor(self, sensor_id: str) -> int:
        if sensor_id in self._slot:
            return self._slot[sensor_id]
        if len(self.sensor_ids) >= self._meta.shape[0]:
            self._grow()
        index = len(self.sensor_ids)
        self.sensor_ids.append(sensor_id)
        self._next.append(1)
        self._slot[sensor_id] = index
        self.clear(sensor_id)
        return index

    def remove_sensor(self, sensor_id: str) -> None:
        """Drop a sensor; the last sensor moves into its slot (slot indices of others may change)."""
        index = self._slot.pop(sensor_id)
        last = len(self.sensor_ids) - 1
        if index != last:
            moved = self.sensor_ids[last]
            for name in self._ARRAYS:
                array = getattr(self, name)
                array[index] = array[last]
            self.sensor_ids[index] = moved
            self._next[index] = self._next[last]
            self._slot[moved] = index
        self.sensor_ids.pop()
        self._next.pop()

    def slot(self, sensor_id: str) -> int:
        return self._slot[sensor_id]

    def clear(self, sensor_id: str) -> None:
        i = self._slot[sensor_id]
        self._meta[i, _T] = _EMPTY
        self._meta[i, _T_AFTER] = -_EMPTY
        self._meta[i, _SEQ] = -1
        self._meta[i, _STALE] = 0
        self._body_key[i] = 0
        self._next[i] = 1

    def push(self, frame: Frame, t_hub_ns: int) -> bool:
        """Store a decoded frame whose capture time is t_hub_ns on the hub's clock. Returns False if it is late
        (its time is before the last tick already produced); it is stored anyway."""
        i = self._slot[frame.sensor_id]
        c = self._next[i]
        self._next[i] = c % self.capacity + 1  # slots 1 to capacity
        t = int(t_hub_ns)
        meta = self._meta[i]
        meta[_T, c] = t
        meta[_T_AFTER, c] = 1 - t
        meta[_SEQ, c] = frame.seq
        meta[_STALE, c] = 1
        bodies = frame.bodies[: self.max_bodies]
        self.dropped_bodies += len(frame.bodies) - len(bodies)
        keys = self._body_key[i, c]
        keys[:] = 0
        if bodies:
            packet, raw, rows = self._packet[i, c], self._raw[i, c], self._rows[i, c]
            for b, body in enumerate(bodies):
                keys[b] = body.body_id + 1
                # The packet row in one call, in _PACKET's order (valid and status cast to float).
                np.concatenate(
                    (body.rotvec.reshape(-1), body.root_m, body.valid, body.bone_length_m, body.status), out=packet[b]
                )
                raw[b] = body.raw_joints_m
                rows[b, _ALPHA] = body.alpha_deg
                rows[b, _BETA] = body.beta_deg
            if len(bodies) > self._used_bodies:
                self._used_bodies = len(bodies)
        late = self.last_tick_ns is not None and t < self.last_tick_ns
        if late:
            self.late_frames += 1
        return not late

    def build_newest(self, bone_length_of: BoneLengthLookup, at_least: int = 1) -> int:
        """Rebuild (forward kinematics) each sensor's newest frame now, if it is not yet, all at once: what the
        next tick would otherwise do first (a frame is rebuilt once, by whichever comes first, with the lengths
        bone_length_of gives then). The hub calls it as frames come in, so that the tick, which is latency,
        finds them built. Only once at_least (>= 1) frames wait: each call costs some tens of microseconds besides
        its frames, and a few calls a tick take most of the work out of it. Returns how many frames were
        rebuilt."""
        n_sensors = len(self.sensor_ids)
        if not n_sensors:
            return 0
        newest = (np.array(self._next[:n_sensors]) - 2) % self.capacity + 1
        sensors = np.arange(n_sensors)
        stale = self._meta[sensors, _STALE, newest] != 0
        if np.count_nonzero(stale) < at_least:
            return 0
        self._build(sensors[stale], newest[stale], max(self._used_bodies, 1), bone_length_of)
        return int(np.count_nonzero(stale))

    def _build(self, sensor: IntArray, slot: IntArray, n_bodies: int, bone_length_of: BoneLengthLookup) -> None:
        """Rebuild (forward kinematics) the frames (sensor, slot), (F,) each, all at once."""
        self._meta[sensor, _STALE, slot] = 0
        keys = self._body_key[sensor, slot, :n_bodies]
        n = _count_nonzero(keys)
        if not n:
            return
        if n == keys.size:  # every frame full: the frames' first n_bodies slots, gathered without a search
            at: tuple[IntArray, IntArray, IntArray] = (sensor[:, None], slot[:, None], self._body_slots[:n_bodies])
            body_keys = keys.reshape(-1)
        else:
            fi, bi = keys.nonzero()
            at = (sensor[fi], slot[fi], bi)
            body_keys = keys[fi, bi]
        packet = self._packet[at].reshape(n, _PACKET)
        valid = packet[:, _P_VALID]  # 1.0 or 0.0: logical_and reads it as the flag
        raw_status = packet[:, _P_STATUS]
        lengths = packet[:, _P_BONES]
        # Looked-up lengths are the person's true ones, but the body is built from the tracker's root, which the ray
        # bias puts nearer the sensor, and then moved back, which enlarges it by about 1 + d / distance: the
        # looked-up lengths are shrunk by that first, so the body comes out at their size.
        lookup_scale = _ONE_SCALE
        if self.ray_bias_m:
            root = packet[:, _P_ROOT]
            lookup_scale = 1.0 / (1.0 + self.ray_bias_m / np.maximum(np.sqrt(np.vecdot(root, root)),
                                                                       self.ray_bias_m))[:, None]
        if self.own_lengths:
            rebuilt = np.logical_and(valid, np.isfinite(lengths))
            every_bone = _count_nonzero(rebuilt) == rebuilt.size
            if not every_bone:
                missing = np.logical_and(valid, ~rebuilt)
                ask = np.flatnonzero(missing.any(axis=1))
                if len(ask):
                    s_b = np.broadcast_arrays(*at)[0].reshape(-1)
                    looked_up = bone_length_of(s_b[ask].astype(np.intp), (body_keys[ask] - 1).astype(np.intp))
                    if self.ray_bias_m:
                        looked_up = looked_up * lookup_scale[ask]
                    lengths = lengths.copy()  # the row keeps the packet's own lengths
                    lengths[ask] = np.where(missing[ask], looked_up, lengths[ask])
                    rebuilt = np.logical_and(valid, np.isfinite(lengths))
                    every_bone = bool(rebuilt.all())
        else:
            s_b = np.broadcast_arrays(*at)[0].reshape(-1)
            lengths = np.asarray(bone_length_of(s_b.astype(np.intp), (body_keys - 1).astype(np.intp)), dtype=np.float64)
            if self.ray_bias_m:
                lengths = lengths * lookup_scale
            rebuilt = np.logical_and(valid, np.isfinite(lengths))
            every_bone = _count_nonzero(rebuilt) == rebuilt.size
        # Rotation vectors in level order, components before bodies (see _forward_kinematics).
        rotvec = packet[:, _P_ROTVEC].reshape(n, N_BONES, 3).transpose(2, 1, 0).take(_LEVEL_ORDER, axis=1)
        level_rebuilt = rebuilt if every_bone else rebuilt.T.take(_LEVEL_ORDER, axis=0)  # read only if not every_bone
        built = np.empty((n, _BUILT.stop))
        joints = built[:, _JOINTS].reshape(n, N_UNIFORM_JOINTS, 3)
        _forward_kinematics(
            packet[:, _P_ROOT].T, rotvec, level_rebuilt, every_bone, lengths.T.take(_LEVEL_ORDER, axis=0),
            None if every_bone else self._raw[at].reshape(n, N_UNIFORM_JOINTS, 3),
            out=joints.transpose(2, 1, 0),
        )  # fmt: skip
        built[:, _BONES] = packet[:, _P_BONES]
        if self.ray_bias_m:
            _move_back_along_rays(joints, built[:, _BONES], self.ray_bias_m)
        if every_bone:
            built[:, _STATUS] = JointStatus.TRACKED
            built[:, _STATUS.start + ROOT] = raw_status[:, ROOT]
        else:
            built[:, _STATUS] = _status(raw_status.astype(np.int8), level_rebuilt, False)
        self._rows[(*at, _BUILT)] = built.reshape(*keys.shape, -1) if n == keys.size else built

    def _grid(self, n_sensors: int, n_bodies: int) -> tuple[IntArray, IntArray, IntArray, IntArray]:
        """Index arrays of the (sensor, body slot) grid: sensors (S, 1, 1) and slots (1, B, 1) for a gather that
        broadcasts against the bracket's (S, 1, 2) frames, and both flattened (S * B,)."""
        grid = self._grids.get((n_sensors, n_bodies))
        if grid is None:
            sensors, slots = np.arange(n_sensors), np.arange(n_bodies)
            grid = (sensors[:, None, None], slots[None, :, None], np.repeat(sensors, n_bodies), np.tile(slots, n_sensors))
            self._grids[(n_sensors, n_bodies)] = grid
        return grid

    def align(self, t_tick_ns: int, bone_length_of: BoneLengthLookup) -> AlignedBodies:
        """Every sensor's bodies at t_tick_ns (hub clock), rebuilt with bone_length_of's lengths."""
        t_tick_ns = int(t_tick_ns)
        self.last_tick_ns = t_tick_ns if self.last_tick_ns is None else max(self.last_tick_ns, t_tick_ns)
        n_sensors = len(self.sensor_ids)
        n_bodies = max(self._used_bodies, 1)
        deadline = self.deadline_ns
        pair = self._tick_pair
        pair[0, 0] = t_tick_ns
        pair[1, 0] = -t_tick_ns
        # The bracketing frames, (S, 2): the latest at or before the tick and the earliest after it; each serves
        # only within the deadline (when the nearest one on a side is beyond it, all on that side are), else the
        # empty frame stands in (see _T). Empty slots: far in the past (and future), beyond any deadline.
        meta = self._meta[:n_sensors]
        meta[:, _T, _NO_FRAME] = t_tick_ns - deadline - 1
        meta[:, _T_AFTER, _NO_FRAME] = -t_tick_ns - deadline
        frames = (pair - meta[:, :2]).view(np.uint64).argmin(axis=2)
        rows = self._sensor_rows[:n_sensors]
        meta = self._meta[rows, :, frames]  # (S, 2, 4): each side's hub time, 1 - time, seq, stale
        todo = meta[:, :, _STALE]
        if _count_nonzero(todo):
            side, s = todo.T.nonzero()  # the earlier frames first, then the later ones
            self._build(s, frames[s, side], n_bodies, bone_length_of)
        sensor_grid, slot_grid, s_flat, b_flat = self._grid(n_sensors, n_bodies)
        # Per (sensor, body slot): the body keys of the earlier frame and of the later one, (S * B, 2).
        keys = self._body_key[sensor_grid, frames[:, None, :], slot_grid].reshape(-1, 2)
        key_before, key_after = keys[:, 0], keys[:, 1]
        paired = _count_nonzero(key_after)
        if not paired:
            usual = True
        elif paired == len(key_after):
            usual = not _count_nonzero(key_after != key_before)
        else:
            usual = not _count_nonzero((key_after != key_before) & (key_after != 0))
        if usual:
            # The usual tick: each body of a sensor's earlier frame sits in the same slot of its later frame (then it
            # is interpolated) or the later frame does not have it (held), and the later frame has no new bodies.
            # (A body found in another slot of the later frame would break this: its id is in no other slot there.)
            n = _count_nonzero(key_before)
            sides = frames if paired else frames[:, :1]  # every body held: the earlier frames' rows only
            if n == len(key_before):  # every slot of the grid holds a body
                s_idx, b_idx = s_flat, b_flat
                body_rows = self._rows[sensor_grid, sides[:, None, :], slot_grid].reshape(n, sides.shape[1], _ROW)
            else:
                present = np.flatnonzero(key_before)
                s_idx, b_idx = s_flat[present], b_flat[present]
                key_before, key_after = key_before[present], key_after[present]
                body_rows = self._rows[s_idx[:, None], sides[s_idx], b_idx[:, None]]
            first, second = body_rows[:, 0], body_rows[:, -1]
            times = meta if n_bodies == 1 and n == n_sensors else meta[s_idx]  # (N, 2, 4)
            if not paired:  # every body held (no later frame, as when the tick follows the newest frames)
                w = np.zeros(n)
                t_after, seq_after = times[:, 0, _T], np.empty(n, dtype=np.int64)
                seq_after.fill(-1)
                joints = first[:, _JOINTS].reshape(n, N_UNIFORM_JOINTS, 3)
                nearer = first[:, _AFTER_JOINTS]
            else:
                pair_of = key_after != 0
                t_first, t_second = times[:, 0, _T], times[:, 1, _T]
                if paired == n:
                    # Both frames there: t_first <= t_tick < t_second, so the weight needs no guard and no clip.
                    w = (t_tick_ns - t_first) / (t_second - t_first)
                    later = times[:, 1]
                    joints_second = second[:, _JOINTS]
                else:  # (the later time of a held body is the empty frame's: guarded, then not used)
                    w = np.where(pair_of, (t_tick_ns - t_first) / np.maximum(t_second - t_first, 1), 0.0)
                    # A held body: its earlier frame's time on both sides, no later seq.
                    later = np.where(pair_of[:, None], times[:, 1], times[:, 0] * _HELD_SCALE + _HELD_SHIFT)
                    joints_second = np.where(pair_of[:, None], second[:, _JOINTS], first[:, _JOINTS])
                t_after, seq_after = later[:, _T], later[:, _SEQ]
                joints, nearer = _interpolate(first, second, joints_second, w)
            return AlignedBodies(
                sensor_index=s_idx.copy(),
                body_id=(key_before - 1).astype(np.intp, copy=False),
                joints_m=joints,
                status=nearer[:, : N_UNIFORM_JOINTS].astype(np.int8),
                bone_length_m=nearer[:, _BONES.start - _STATUS.start : _BONES.stop - _STATUS.start],
                alpha_deg=nearer[:, _ALPHA - _STATUS.start],
                beta_deg=nearer[:, _BETA - _STATUS.start],
                weight_after=w,
                seq_before=times[:, 0, _SEQ],
                seq_after=seq_after,
                t_before_hub_ns=times[:, 0, _T],
                t_after_hub_ns=t_after,
            )

        # Bodies are matched across the two frames by body id (a body may sit in another slot in each frame):
        # every body of the earlier frame (interpolated, or held), then the later frame's new ones (held).
        has_before, has_after = frames[:, 0] != _NO_FRAME, frames[:, 1] != _NO_FRAME
        before, after = frames[:, 0], frames[:, 1]
        t_b = np.where(has_before, meta[:, 0, _T], np.int64(t_tick_ns))
        t_a = np.where(has_after, meta[:, 1, _T], t_b)
        w_lerp = np.minimum(np.maximum((t_tick_ns - t_b) / np.maximum(t_a - t_b, 1), 0.0), 1.0)
        id_before = key_before.reshape(n_sensors, n_bodies) - 1
        id_after = key_after.reshape(n_sensors, n_bodies) - 1
        match = (id_before[:, :, None] == id_after[:, None, :]) & (id_before >= 0)[:, :, None]
        s_0, b_0 = np.nonzero(id_before >= 0)
        s_1, b_1 = np.nonzero((id_after >= 0) & ~match.any(axis=1))
        pair_of = match.any(axis=2)[s_0, b_0]
        partner = np.argmax(match, axis=2)[s_0, b_0]
        s_idx = np.concatenate([s_0, s_1])
        first = self._rows[s_idx, np.concatenate([before[s_0], after[s_1]]), np.concatenate([b_0, b_1])]
        c_pair = np.where(pair_of, after[s_0], before[s_0])
        second = self._rows[
            s_idx, np.concatenate([c_pair, after[s_1]]), np.concatenate([np.where(pair_of, partner, b_0), b_1])
        ]
        ids = np.concatenate([id_before[s_0, b_0], id_after[s_1, b_1]])
        w = np.concatenate([np.where(pair_of, w_lerp[s_0], 0.0), np.zeros(len(s_1))])
        weight_after = np.concatenate([w[: len(s_0)], np.ones(len(s_1))])
        seq = meta[:, :, _SEQ]
        seq_b = np.concatenate([seq[s_0, 0], np.full(len(s_1), -1, dtype=np.int64)])
        seq_a = np.concatenate([np.where(pair_of, seq[s_0, 1], -1), seq[s_1, 1]])
        t_first = np.concatenate([t_b[s_0], t_a[s_1]])
        t_second = np.concatenate([np.where(pair_of, t_a[s_0], t_b[s_0]), t_a[s_1]])
        joints, nearer = _interpolate(first, second, second[:, _JOINTS], w)
        return AlignedBodies(
            sensor_index=s_idx.astype(np.intp, copy=False),
            body_id=ids.astype(np.intp),
            joints_m=joints,
            status=nearer[:, : N_UNIFORM_JOINTS].astype(np.int8),
            bone_length_m=nearer[:, _BONES.start - _STATUS.start : _BONES.stop - _STATUS.start],
            alpha_deg=nearer[:, _ALPHA - _STATUS.start],
            beta_deg=nearer[:, _BETA - _STATUS.start],
            weight_after=weight_after,
            seq_before=seq_b.astype(np.int64, copy=False),
            seq_after=seq_a.astype(np.int64, copy=False),
            t_before_hub_ns=t_first.astype(np.int64, copy=False),
            t_after_hub_ns=t_second.astype(np.int64, copy=False),
        )


# A held body's later side from its earlier frame's (t, 1 - t, seq): the same time, no seq.
_HELD_SCALE = np.array([1, 1, 0, 0], dtype=np.int64)
_HELD_SHIFT = np.array([0, 0, -1, 0], dtype=np.int64)


def _interpolate(first: FloatArray, second: FloatArray, joints_second: FloatArray, w: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Joints (N, 20, 3) between the rows first and second (N, _ROW) at weight w (N,) of the later, joints_second
    (N, 60) the later side's joints (the earlier's where a body is held); and the rest of the nearer row."""
    n = len(w)
    joints_first = first[:, _JOINTS]
    joints = joints_first + w[:, None] * (joints_second - joints_first)
    unknown = np.isnan(joints)
    if _count_nonzero(unknown):  # a joint known in only one of the two frames is held from that frame
        joints = np.where(unknown, np.where(np.isfinite(joints_first), joints_first, joints_second), joints)
    near = w >= 0.5
    n_near = _count_nonzero(near)
    if not n_near:
        nearer = first[:, _AFTER_JOINTS]
    elif n_near == n:
        nearer = second[:, _AFTER_JOINTS]
    else:
        nearer = np.where(near[:, None], second[:, _AFTER_JOINTS], first[:, _AFTER_JOINTS])
    return joints.reshape(n, N_UNIFORM_JOINTS, 3), nearer
