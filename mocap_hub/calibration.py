"""Runtime calibration: every sensor's world pose, estimated from the skeletons themselves (section 4.5).

Two pairwise estimators, selectable (docs/calibration.md has the details and the measured figures):

- `paper` (Duong and Choi, 4.5): rotation about the vertical (the sensor's own +Y) only, from the difference of
  the body-plane yaw angles (upper and lower planes averaged, shared.kinematics.confidence_angles); translation
  from the Spine and HipCenter differences, averaged; all averaged over the window. No tilt, no outlier rejection.
- `robust` (default): 6-DoF weighted rigid registration (Kabsch, posegraph.kabsch) of one sensor's uniform
  skeletons onto the other's over a sliding window of time-aligned frames, using the joints both sensors give
  good weight, with Tukey reweighting of each sensor's joints by their distance from the other placed sensors'
  (in the world), a mirrored-frame test for pairs not yet locked (a stored frame that a rigid fit of its own
  explains clearly better with the source's left and right swapped is used swapped: a view of the back, which
  as labelled fits a pose turned half round the actor; mirror_fit_ratio), rejection of whole frames that do not
  fit (a mirrored or mismatched skeleton: a frame RMS above frame_reject_factor times the median frame's), a
  level prior aligning both sensors' measured up axes when both report their tilt, less weight for joints in
  fast moves where the pairs fit to within millimetres (the engine's linear interpolation between tracker frames
  errs there by a bias that differs between sensors; CalibratorConfig.tracker_interval_s), an
  expected error per solve (the information of the points about a rotation), and smoothing over time (an
  information filter with forgetting over the window solves).

Both feed the same machinery:

- Pairwise estimates between every pair of sensors that co-observe a person (edges), each with its residual,
  joints, frames and information; world poses come from the pose graph (posegraph.solve_pose_graph), so a sensor
  that never sees the actor together with the reference is calibrated through a chain of sensors that do.
- The world frame is the first reference sensor's frame, levelled by its tilt when known. It never moves after
  that: when the reference changes nothing moves, and when the anchor sensor leaves or moves, another sensor whose
  world pose is known becomes the fixed anchor of the graph.
- States per sensor: UNCALIBRATED (no pose yet) -> CONVERGING (a pose, not yet stable) -> LOCKED (every edge on
  its path to the anchor locked: enough frames and joints, a sane residual, a small expected error and recent
  window solves that agree) and LOST (no co-observed data for lost_after_s, or a residual jump: the sensor moved;
  the last pose is kept as a guess meanwhile).
- A moved sensor: on every stored frame, each locked edge's newest residual is checked against the edge's own;
  jump_frames bad frames in a row break the edge. The sensor with the most broken edges (net of its healthy ones;
  the anchor last) is declared moved: its edges and their windows are dropped and it is re-solved from the frames
  after the jump.

Cadence and cost: frames are stored at most at sample_hz. A stored frame's correspondence moments per sensor pair
(posegraph.edge_moments: 28 numbers per pair, as labelled and with the source's left and right swapped; a joint
counts at the geometric mean of the two sensors' weights, times each sensor's Tukey agreement with the other placed
sensors) are kept for every pair up to max_pairs_per_store pairs (8 sensors). Past that, the solves could not take
every pair anyway (a few a call), so a frame keeps a budget of pairs (_pair_budget): the anchor's and the pose
graph's tree edges first, then those next in the re-solve queue, which takes them in the same order; the pose graph
takes each sensor's best edges; so the work per frame follows the sensors, not the pairs. A window solve sums
per-frame moments and costs the same whatever the joints, frames and people under it; frames that do not fit are
dropped by their moments. Each update call does one piece of work: a call that stores a frame checks it for jumps;
a call between two stores re-solves up to max_pairs_per_solve due pairs (converging ones first, then the longest
unsolved; converging pairs at solve_hz, locked ones at locked_solve_hz), or else the pose graph (at most at
solve_hz, and only when an edge changed). report() is cached until something changes.

Times are int ns on the hub clock; points in metres; weights in [0, 1] per joint.
"""

from __future__ import annotations

import collections
import enum
import functools
import json
import math
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from mocap_hub.posegraph import (
    MOMENT_SIZE,
    best_fit_ss_from_moments,
    edge_moments,
    kabsch_from_moments,
    matrix_from_rotvec,
    project_to_rotation,
    residual_coefficients,
    residual_ss_from_moments,
    rotation_angle_rad,
    rotation_information_from_moments,
    rotvec_from_matrix,
    solve_pose_graph,
)
from shared.errors import CalibrationError
from shared.kinematics import confidence_angles
from shared.protocol import MAX_TILT_DEG
from shared.topology import N_UNIFORM_JOINTS, UNIFORM

FloatArray = npt.NDArray[np.float64]

SAVE_VERSION = 1
METHODS = ("robust", "paper")
_NS_PER_S = 1_000_000_000
_SPINE = UNIFORM.index("Spine")
_HIP_CENTER = UNIFORM.index("HipCenter")
_MIRROR = np.asarray(UNIFORM.mirror)
_JOINT_BITS = np.left_shift(np.int64(1), np.arange(N_UNIFORM_JOINTS, dtype=np.int64))


class CalibrationState(enum.Enum):
    UNCALIBRATED = "uncalibrated"
    CONVERGING = "converging"
    LOCKED = "locked"
    LOST = "lost"


@dataclass(frozen=True, eq=False)
class SensorCalibration:
    """One sensor's calibration. world_from_sensor: (4, 4), NaN when uncalibrated. residual_mm: weighted RMS
    distance between this sensor's joints and its partner's over the window of the edge that places it (NaN if
    none). method: "robust", "paper", "manual" (set by hand) or "loaded" (from a file, not yet re-estimated)."""

    sensor_id: str
    state: CalibrationState
    world_from_sensor: FloatArray
    residual_mm: float
    joints_used: int
    frames_used: int
    method: str


@dataclass(frozen=True)
class CalibratorConfig:
    """Tuning of RuntimeCalibrator (units in the names; frames are stored frames, at most sample_hz)."""

    #: every other frame of a 30 Hz tracker. 10 Hz before; measured in the engine (turntable, arc3 and ring4,
    #: seeds 1-3, from 3 s on), calibration mean 1.1-28 deg at 10 Hz, 1.2-22 at 15 Hz, 0.9-11 at 30 Hz; but at
    #: 30 Hz the worst case (32 sensors, 4 people, every pair co-observing) cost 21 ms per update against 3-4
    #: ms at 10 Hz
    sample_hz: float = 15.0
    #: a joint is used only when both sensors give it at least this weight
    min_weight: float = 0.1
    #: a pair is solved once its window holds this many co-observed frames and this many distinct joints
    min_frames: int = 5
    min_joints: int = 6
    #: LOCKED needs this many frames, a residual below lock_residual_mm, and stable recent solves
    lock_frames: int = 6
    lock_residual_mm: float = 250.0
    lock_spread_deg: float = 4.0
    lock_spread_mm: float = 150.0
    #: ... and the estimate's expected rotation error (from its information) below this
    lock_sigma_deg: float = 2.0
    #: the lock test looks at this many window solves, kept history_interval_s apart
    spread_solves: int = 3
    history_interval_s: float = 0.2
    #: each active pair is re-solved over its window at this rate (locked ones at locked_solve_hz), at most
    #: max_pairs_per_solve pairs per call; the pose graph at most at solve_hz
    solve_hz: float = 3.0
    locked_solve_hz: float = 1.0
    max_pairs_per_solve: int = 8
    #: a stored frame keeps the moments of at most this many sensor pairs (all of them up to 8 sensors): past
    #: that, the pairs with the anchor and the pose graph's tree edges, then the next ones to re-solve (past 37
    #: sensors 3/4 of the sensor count of them), and the solves take that / (2 lock_frames) pairs a call, those
    #: pairs first (see _pairs_to_store). Measured (benchmarks/bench_calibration.py's ring, 32 sensors, 1 person,
    #: 20 mm noise, from unknown poses): all sensors locked 4.4 s after the start, 0.15 deg / 7 mm at 28 s, update
    #: p99 0.9 ms; storing every pair (8 solves a call, no pairs first): 13.9 s, 0.19 deg / 8 mm, p99 2.2 ms; 48
    #: pairs: 2.2 s, 0.18 deg / 9 mm, p99 1.8 ms
    max_pairs_per_store: int = 28
    irls_iterations: int = 3
    #: Tukey's c as a multiple of the weighted RMS joint residual of the previous round (floored at
    #: residual_floor_mm)
    tukey_c: float = 4.0
    residual_floor_mm: float = 2.0
    #: a frame whose mean residual exceeds this multiple of the median frame's is dropped (mirrored, mismatched)
    frame_reject_factor: float = 2.5
    #: a stored frame of a pair not yet locked is taken as mirrored (one of the two views left/right swapped) when
    #: a rigid fit of it with the source's left and right swapped leaves an RMS residual below this fraction of
    #: the fit as labelled, and the latter is above mirror_min_mm. A mirrored view keeps the measured positions
    #: under swapped labels (SENSORS.md), and as labelled it fits a pose turned about half round the actor, to
    #: within the body's front/back asymmetry (feet, arms, head): measured on the typical trackers' back views,
    #: 0.5-0.8 of the as-labelled fit, against 1.0-1.5 for correct side views. At 0.6 most mirrored frames
    #: stayed in and the window still solved to 157-180 deg (arc3 seeds 2-3, ring4 seeds 1-3, turntable); at
    #: 0.8 and 0.9 no seed 1-3 case did. 0 turns the test off
    mirror_fit_ratio: float = 0.85
    mirror_min_mm: float = 40.0
    #: how well a sensor's reported tilt gives its up axis (the level prior's strength), degrees
    tilt_sigma_deg: float = 0.5
    #: a reported tilt changing by more than this means the sensor moved
    tilt_change_deg: float = 1.0
    #: (20,) per-joint multipliers of the solve weights (None: all 1)
    joint_weight: tuple[float, ...] | None = None
    #: stored frames per independent sample of the trackers' correlated noise (AR(1) rho 0.7 at 30 Hz, so
    #: rho^2 = 0.49 between frames stored at 15 Hz: (1 + 0.49) / (1 - 0.49) = 2.9; about 2 at 10 Hz, 5.7 at
    #: 30 Hz), so the expected error of a solve is not understated
    correlation_factor: float = 2.9
    #: a window solve whose expected rotation error (worst axis) exceeds this is not used unless it beats the
    #: estimate so far (the first solve of a pair: max_first_sigma_deg, so a sensor gets a rough pose, not none)
    max_solve_sigma_deg: float = 3.0
    max_first_sigma_deg: float = 10.0
    #: once the window slides past frames already seen, solves are averaged over up to memory_s of frames
    memory_s: float = 20.0
    #: a solve this far from the estimate, reset_solves times in a row, restarts the averaging
    reset_deg: float = 4.0
    reset_mm: float = 150.0
    reset_solves: int = 3
    #: ... counting only solves whose expected error is at most this multiple of the estimate's own: a side or
    #: back view's solve (larger expected error, and biased by a few degrees by the trackers' guesses) must not
    #: restart an estimate made from front views; a bump too small to break an edge still shows in good solves
    reset_sigma_ratio: float = 1.5
    lost_after_s: float = 3.0
    #: an edge breaks after jump_frames frames in a row with a residual above
    #: max(jump_factor * its residual, its residual + jump_margin_mm)
    jump_factor: float = 3.0
    jump_margin_mm: float = 100.0
    jump_frames: int = 3
    #: the trackers' frame interval. The engine interpolates each sensor's skeleton linearly between its two
    #: tracker frames around the tick, which errs by |a| tau (1 - tau) interval^2 / 2 for a joint accelerating
    #: at a (tau: the tick's phase between the frames; at most |a| interval^2 / 8, 1.4 mm at 10 m/s^2 and 30
    #: Hz). The errors of two sensors at the same phase are the same in the world and cancel; at different
    #: phases they leave a bias along the acceleration that does not average out over a window (ring4 ideal
    #: seed 1: k4's frames near the ticks, the others' near halfway; k4's pairs fit to 0.8-1.2 mm, the others'
    #: to 0.05-0.3 mm, and k4 was off by 1.0-1.3 mm until 3.9 s; fed the true joints at the tick times
    #: instead, every sensor was within 0.05 deg / 1 mm at 1.3 s). So a stored joint counts at
    #: 1 / (1 + (e / s)^2) of its weight, e = |a| interval^2 / 8 with a from the sensor's last three inputs, s
    #: the smallest residual of the sensor's pair estimates (at least interpolation_floor_mm). 0 turns it off
    tracker_interval_s: float = 1.0 / 30.0
    interpolation_floor_mm: float = 1.0
    #: ... only for sensors with a pair estimate within this: against tens of mm of tracker noise the
    #: interpolation's millimetre is nothing, and the acceleration of noisy joints is mostly their noise (a
    #: second difference of 20 mm noise at 30 Hz is some 20 m/s^2), which would only reweight the noise at
    #: random
    interpolation_max_residual_mm: float = 10.0
    #: ... the three inputs (one call each) spanning at most this (else no reweighting)
    acceleration_span_s: float = 0.15


def up_from_tilt(tilt_deg: tuple[float, float]) -> FloatArray:
    """The world's up direction in a sensor's frame, from the sensor's (pitch, roll) in degrees.

    The simulator's and the nodes' convention: world_from_sensor's rotation is Ry(yaw) @ Rx(-pitch) @ Rz(roll),
    pitch positive when the sensor looks up. Up in the sensor frame is that rotation's transpose applied to +Y:
    Rz(-roll) @ Rx(pitch) @ +Y = (sin(roll) cos(pitch), cos(roll) cos(pitch), sin(pitch)).
    """
    pitch, roll = (math.radians(float(a)) for a in tilt_deg)
    return np.array([math.sin(roll) * math.cos(pitch), math.cos(roll) * math.cos(pitch), math.sin(pitch)])


def level_from_tilt(tilt_deg: tuple[float, float] | None) -> FloatArray:
    """(4, 4) the rotation that levels a sensor (its measured up becomes +Y, no yaw); identity without a tilt."""
    transform = np.eye(4)
    if tilt_deg is not None:
        up = up_from_tilt(tilt_deg)
        rotation, _ = Rotation.align_vectors([[0.0, 1.0, 0.0]], [up])
        transform[:3, :3] = rotation.as_matrix()
    return transform


def _to_4x4(rotation: FloatArray, translation: FloatArray) -> FloatArray:
    out = np.zeros((*rotation.shape[:-2], 4, 4))
    out[..., :3, :3] = rotation
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1.0
    return out


@functools.lru_cache(maxsize=64)
def _pairs_cached(n: int) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]:
    i, j = np.triu_indices(n, k=1)
    i.setflags(write=False)
    j.setflags(write=False)
    return i, j


def _pairs_of(n: int) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]:
    """The (i, j), i < j, index pairs of n items (cached; read-only)."""
    return _pairs_cached(int(n))


def _pair_weight(w_a: FloatArray, w_b: FloatArray, min_weight: float) -> FloatArray:
    """Per-joint weight of a correspondence: 2 w_a w_b / (w_a + w_b) (variances add), 0 below min_weight."""
    both = (w_a >= min_weight) & (w_b >= min_weight)
    return np.divide(2.0 * w_a * w_b, w_a + w_b, out=np.zeros(np.broadcast(w_a, w_b).shape), where=both)


@dataclass
class _Solve:
    """Results of a batch of window solves: per pair a_from_b rotation (B,3,3), translation (B,3), residual_mm,
    joints_used, frames_used, whether the solve had enough data (ok) and its expected error (sigma_deg)."""

    rotation: FloatArray
    translation: FloatArray
    residual_mm: FloatArray
    joints_used: npt.NDArray[np.intp]
    frames_used: npt.NDArray[np.intp]
    ok: npt.NDArray[np.bool_]
    sigma_deg: FloatArray  # (B,) expected rotation error of the solve along its worst axis


@dataclass
class _Table:
    """Arrays with one row per item; grown by copying rows into a bigger table."""

    def copy_rows(self, other: _Table, to_rows: npt.NDArray[np.intp], from_rows: npt.NDArray[np.intp]) -> None:
        for item in fields(self):
            getattr(self, item.name)[to_rows] = getattr(other, item.name)[from_rows]


@dataclass
class _SensorTable(_Table):
    """Per sensor slot: pose (C, 4, 4) world_from_sensor; state index into _STATES; fixed (anchor or set by
    hand), manual, loaded flags; up (C, 3) the measured up axis (NaN without tilt); last_seen_ns (last co-observed
    frame); parent_edge (the edge that placed it in the pose graph, -1 if none); reached (placed by the graph)."""

    pose: FloatArray
    state: npt.NDArray[np.int8]
    fixed: npt.NDArray[np.bool_]
    manual: npt.NDArray[np.bool_]
    loaded: npt.NDArray[np.bool_]
    up: FloatArray
    last_seen_ns: npt.NDArray[np.int64]
    parent_edge: npt.NDArray[np.intp]
    reached: npt.NDArray[np.bool_]

    @classmethod
    def empty(cls, capacity: int) -> _SensorTable:
        return cls(
            pose=np.full((capacity, 4, 4), np.nan),
            state=np.zeros(capacity, dtype=np.int8),
            fixed=np.zeros(capacity, dtype=bool),
            manual=np.zeros(capacity, dtype=bool),
            loaded=np.zeros(capacity, dtype=bool),
            up=np.full((capacity, 3), np.nan),
            last_seen_ns=np.full(capacity, np.iinfo(np.int64).min, dtype=np.int64),
            parent_edge=np.full(capacity, -1, dtype=np.intp),
            reached=np.zeros(capacity, dtype=bool),
        )


@dataclass
class _EdgeTable(_Table):
    """Per sensor pair (i < j): the smoothed estimate T_i_from_j (rotation, translation), whether it exists and is
    locked, its window's residual_mm, joints and frames used, valid_from_ns (frames before it are stale: the sensor
    moved), last_solve_ns, new_data (co-observed frames since), accumulated (frames folded into the estimate),
    information (of the estimate, 1/rad^2, forgetting over memory_s), last_accept_ns,
    disagree (solves in a row far from it), bad (residual jump frames in a row), first_bad_ns, history_rotation
    (E, K, 3, 3) and history_translation (E, K, 3): recent window solves, history_n, history_t_ns."""

    rotation: FloatArray
    translation: FloatArray
    has: npt.NDArray[np.bool_]
    locked: npt.NDArray[np.bool_]
    residual_mm: FloatArray
    joints: npt.NDArray[np.intp]
    frames: npt.NDArray[np.intp]
    valid_from_ns: npt.NDArray[np.int64]
    last_solve_ns: npt.NDArray[np.int64]
    new_data: npt.NDArray[np.int64]
    accumulated: FloatArray
    information: FloatArray
    last_accept_ns: npt.NDArray[np.int64]
    disagree: npt.NDArray[np.intp]
    history_t_ns: npt.NDArray[np.int64]
    bad: npt.NDArray[np.intp]
    first_bad_ns: npt.NDArray[np.int64]
    history_rotation: FloatArray
    history_translation: FloatArray
    history_n: npt.NDArray[np.intp]

    @classmethod
    def empty(cls, pairs: int, history: int) -> _EdgeTable:
        return cls(
            rotation=np.tile(np.eye(3), (pairs, 1, 1)),
            translation=np.zeros((pairs, 3)),
            has=np.zeros(pairs, dtype=bool),
            locked=np.zeros(pairs, dtype=bool),
            residual_mm=np.full(pairs, np.nan),
            joints=np.zeros(pairs, dtype=np.intp),
            frames=np.zeros(pairs, dtype=np.intp),
            valid_from_ns=np.full(pairs, np.iinfo(np.int64).min, dtype=np.int64),
            last_solve_ns=np.full(pairs, np.iinfo(np.int64).min // 2, dtype=np.int64),
            new_data=np.zeros(pairs, dtype=np.int64),
            accumulated=np.zeros(pairs),
            information=np.zeros(pairs),
            last_accept_ns=np.zeros(pairs, dtype=np.int64),
            disagree=np.zeros(pairs, dtype=np.intp),
            history_t_ns=np.full(pairs, np.iinfo(np.int64).min // 2, dtype=np.int64),
            bad=np.zeros(pairs, dtype=np.intp),
            first_bad_ns=np.zeros(pairs, dtype=np.int64),
            history_rotation=np.tile(np.eye(3), (pairs, history, 1, 1)),
            history_translation=np.zeros((pairs, history, 3)),
            history_n=np.zeros(pairs, dtype=np.intp),
        )


class RuntimeCalibrator:
    """World poses of sensors from time-aligned uniform skeletons of matched persons (see the module docstring)."""

    def __init__(self, method: str = "robust", window_s: float = 2.0, config: CalibratorConfig | None = None) -> None:
        if method not in METHODS:
            raise ValueError(f"calibration method must be one of {METHODS}, got {method!r}")
        if not window_s > 0:
            raise ValueError(f"window_s must be positive, got {window_s}")
        self._method = method
        self._version = 0
        self.window_s = float(window_s)
        self.config = config or CalibratorConfig()
        self._ids: list[str] = []
        self._index: dict[str, int] = {}
        self._capacity = 0
        self._persons = 1
        self._frames = math.ceil(self.window_s * self.config.sample_hz * 1.25) + 2
        self._ring_t = np.full(self._frames, np.iinfo(np.int64).min, dtype=np.int64)
        self._ring_slot = 0
        self._last_store_ns: int | None = None
        self._stored = 0
        self._anchor: int | None = None
        self._s = _SensorTable.empty(0)
        self._e = _EdgeTable.empty(0, self.config.spread_solves)
        self._ring_x: FloatArray = np.zeros((0, self._frames, 1, N_UNIFORM_JOINTS, 3))
        # the two calls before this one (every call, not only stored frames): time, slots and a copy of the
        # joints, for the joints' accelerations on a stored frame (CalibratorConfig.tracker_interval_s)
        self._recent: collections.deque[tuple[int, npt.NDArray[np.intp], FloatArray]] = collections.deque(maxlen=2)
        self._ring_w: FloatArray = np.zeros((0, self._frames, 1, N_UNIFORM_JOINTS))
        # per stored frame and edge: the correspondence moments (posegraph.edge_moments) and a bit mask of the
        # joints co-observed; a window solve sums these, whatever the number of joints and people under them
        self._ring_m: FloatArray = np.zeros((self._frames, 0, MOMENT_SIZE))
        self._ring_joints: npt.NDArray[np.int64] = np.zeros((self._frames, 0), dtype=np.int64)
        # ... and the moments with the source's left and right swapped: a frame that fits better that way is a
        # mirrored view (section 5) of one of the two sensors, and is used swapped back
        self._ring_flip: FloatArray = np.zeros((self._frames, 0, MOMENT_SIZE))
        # ... and per stored frame and edge the mirrored-frame test's verdict once made (_unmirror)
        self._ring_swap: npt.NDArray[np.int8] = np.zeros((self._frames, 0), dtype=np.int8)
        # per slot, the edges its frame wrote (None: unknown, clear them all)
        self._slot_edges: list[npt.NDArray[np.intp] | None] = [None] * self._frames
        #: bumped whenever a pose, state or edge changes: report() is cached against it
        self._version = 0
        self._report_cache: tuple[int, list[SensorCalibration]] | None = None
        self._rows_cache: dict[tuple[str, ...], npt.NDArray[np.intp]] = {}
        self._store_pairs_cache: dict[tuple[bytes, int], tuple[npt.NDArray[np.intp], ...]] = {}
        self._workspace: dict[str, FloatArray] = {}  # scratch arrays of posegraph.edge_moments, reused
        # the live sensors' pairs (a, b, edge row), for the capacity and sensor list they were made for
        self._live_pairs: tuple[tuple[int, tuple[str, ...]], npt.NDArray[np.intp], npt.NDArray[np.intp],
                                npt.NDArray[np.intp]] | None = None
        self._frame: tuple[Any, ...] | None = None  # the newest stored frame's pairs and moments (_check_jumps)
        self._tilt: dict[str, tuple[float, float] | None] = {}
        self._departed: dict[str, FloatArray] = {}  # removed sensors' last poses
        self._new_slot = 0
        self._graph_dirty = True
        self._solve_pending = False
        self._last_call_ns: int | None = None
        self._stale_checked_ns = np.iinfo(np.int64).min // 2
        self._graph_solved_ns = np.iinfo(np.int64).min // 2
        #: how many times a sensor was found moved (a residual jump) and re-solved
        self.moves_detected = 0
        self._moved: list[str] = []  # the sensors found moved since the last take_moved()
        self._grow(4)

    @property
    def method(self) -> str:
        """The pairwise estimator, "robust" or "paper" (may be changed between updates)."""
        return self._method

    @method.setter
    def method(self, value: str) -> None:
        if value not in METHODS:
            raise ValueError(f"calibration method must be one of {METHODS}, got {value!r}")
        self._method = value
        self._version += 1

    # --- sensors -----------------------------------------------------------------------------------------------
    def _grow(self, capacity: int) -> None:
        old = self._capacity
        sensors = _SensorTable.empty(capacity)
        edges = _EdgeTable.empty(capacity * (capacity - 1) // 2, self.config.spread_solves)
        ring_x = np.zeros((capacity, self._frames, self._persons, N_UNIFORM_JOINTS, 3))
        ring_w = np.zeros((capacity, self._frames, self._persons, N_UNIFORM_JOINTS))
        n_edges = capacity * (capacity - 1) // 2
        ring_m = np.zeros((self._frames, n_edges, MOMENT_SIZE))
        ring_joints = np.zeros((self._frames, n_edges), dtype=np.int64)
        ring_flip = np.zeros((self._frames, n_edges, MOMENT_SIZE))
        ring_swap = np.zeros((self._frames, n_edges), dtype=np.int8)
        if old:
            sensors.copy_rows(self._s, np.arange(old), np.arange(old))
            # an edge's row depends on the capacity: map pair by pair
            i, j = np.triu_indices(old, k=1)
            to_rows, from_rows = self._pair_rows(i, j, capacity), self._pair_rows(i, j, old)
            edges.copy_rows(self._e, to_rows, from_rows)
            ring_x[:old], ring_w[:old] = self._ring_x, self._ring_w
            ring_m[:, to_rows], ring_joints[:, to_rows] = self._ring_m[:, from_rows], self._ring_joints[:, from_rows]
            ring_flip[:, to_rows] = self._ring_flip[:, from_rows]
            ring_swap[:, to_rows] = self._ring_swap[:, from_rows]
        self._s, self._e, self._ring_x, self._ring_w = sensors, edges, ring_x, ring_w
        self._ring_m, self._ring_joints, self._ring_flip, self._ring_swap = ring_m, ring_joints, ring_flip, ring_swap
        self._slot_edges = [None] * self._frames  # (edge rows follow the capacity)
        self._capacity = capacity
        self._rows_cache.clear()

    def _grow_persons(self, persons: int) -> None:
        pad = persons - self._persons
        self._ring_x = np.concatenate(
            [self._ring_x, np.zeros((*self._ring_x.shape[:2], pad, N_UNIFORM_JOINTS, 3))], axis=2
        )
        self._ring_w = np.concatenate(
            [self._ring_w, np.zeros((*self._ring_w.shape[:2], pad, N_UNIFORM_JOINTS))], axis=2
        )
        self._persons = persons

    @staticmethod
    def _pair_rows(i: npt.ArrayLike, j: npt.ArrayLike, capacity: int) -> npt.NDArray[np.intp]:
        """Row of pair (i, j), i < j, in the upper-triangle edge arrays of a given capacity."""
        a = np.asarray(i, dtype=np.intp)
        b = np.asarray(j, dtype=np.intp)
        return a * capacity - a * (a + 1) // 2 + (b - a - 1)

    def _pair_row(self, i: int, j: int) -> int:
        a, b = min(i, j), max(i, j)
        return int(self._pair_rows(a, b, self._capacity))

    def add_sensor(self, sensor_id: str, tilt_deg: tuple[float, float] | None = None) -> None:
        """Register a sensor (idempotent; a repeated call updates the tilt). A sensor removed earlier comes back
        with the pose it had, as a starting guess (method "loaded") that new data confirm or replace."""
        if sensor_id not in self._index:
            free = [k for k, s in enumerate(self._ids) if not s]
            if free:  # reuse an emptied slot, so sensors that come and go do not grow the tables
                k = free[0]
                self._ids[k] = sensor_id
            else:
                if len(self._ids) >= self._capacity:
                    self._grow(2 * self._capacity)
                k = len(self._ids)
                self._ids.append(sensor_id)
            self._index[sensor_id] = k
            self._clear_sensor(k)
            self._tilt.pop(sensor_id, None)
            previous = self._departed.pop(sensor_id, None)
            if previous is not None:
                self._s.pose[k] = previous
                self._s.loaded[k] = True
                self._s.state[k] = _STATES.index(CalibrationState.CONVERGING)
        self._version += 1
        self.set_tilt(sensor_id, tilt_deg)

    def set_tilt(self, sensor_id: str, tilt_deg: tuple[float, float] | None) -> None:
        """A sensor's (pitch, roll) in degrees from its accelerometer, or None when it has none.

        A tilt that changes by more than tilt_change_deg (a motorised tilt, a bumped sensor) counts as a move: the
        sensor's pair estimates start again from the next frames."""
        k = self._require(sensor_id)
        new = None if tilt_deg is None else (float(tilt_deg[0]), float(tilt_deg[1]))
        old = self._tilt.get(sensor_id)
        changed = (
            old is not None and new is not None
            and max(abs(new[0] - old[0]), abs(new[1] - old[1])) > self.config.tilt_change_deg
        )
        if changed and self._last_store_ns is not None and np.isfinite(self._s.pose[k, 0, 0]):
            self._sensor_moved(k, self._last_store_ns + 1)
        self._s.up[k] = np.nan if new is None else up_from_tilt(new)
        self._tilt[sensor_id] = new

    def remove_sensor(self, sensor_id: str) -> None:
        """Forget a sensor's data and edges; its last pose is kept for an add_sensor of the same id."""
        k = self._require(sensor_id)
        if np.isfinite(self._s.pose[k, 0, 0]):
            self._departed[sensor_id] = self._s.pose[k].copy()
        self._clear_sensor(k)
        if self._anchor == k:
            self._anchor = None
        del self._index[sensor_id]
        self._ids[k] = ""
        self._version += 1
        self._rows_cache.clear()

    def _require(self, sensor_id: str) -> int:
        try:
            return self._index[sensor_id]
        except KeyError:
            raise ValueError(f"unknown sensor {sensor_id!r}: call add_sensor first") from None

    def _clear_sensor(self, k: int, keep_pose: bool = False) -> None:
        self._graph_dirty = True
        self._version += 1
        self._rows_cache.clear()
        self._reset_edges_of(k, self._last_store_ns)
        self._ring_w[k] = 0.0
        self._ring_x[k] = 0.0
        self._recent.clear()  # (its slot may hold another sensor next)
        rows = self._edges_of(k)
        self._ring_m[:, rows] = 0.0
        self._ring_joints[:, rows] = 0
        self._ring_flip[:, rows] = 0.0
        self._ring_swap[:, rows] = 0
        if not keep_pose:
            self._s.pose[k] = np.nan
            self._s.state[k] = _STATES.index(CalibrationState.UNCALIBRATED)
        self._s.fixed[k] = False
        self._s.manual[k] = False
        self._s.loaded[k] = False
        self._s.parent_edge[k] = -1

    def _edges_of(self, k: int) -> npt.NDArray[np.intp]:
        others = np.array([o for o in range(len(self._ids)) if o != k], dtype=np.intp)
        if len(others) == 0:
            return others
        return self._pair_rows(np.minimum(others, k), np.maximum(others, k), self._capacity)

    def _reset_edges_of(self, k: int, valid_from_ns: int | None) -> None:
        self._version += 1
        rows = self._edges_of(k)
        self._e.has[rows] = False
        self._e.locked[rows] = False
        self._e.rotation[rows] = np.eye(3)
        self._e.translation[rows] = 0.0
        self._e.residual_mm[rows] = np.nan
        self._e.joints[rows] = 0
        self._e.frames[rows] = 0
        self._e.bad[rows] = 0
        self._e.history_n[rows] = 0
        self._e.new_data[rows] = 0
        self._e.accumulated[rows] = 0.0
        self._e.information[rows] = 0.0
        self._e.disagree[rows] = 0
        if valid_from_ns is not None:
            self._e.valid_from_ns[rows] = valid_from_ns

    # --- the update ------------------------------------------------------------------------------------------------
    def update(
        self,
        t_ns: int,
        sensor_ids: Sequence[str],
        joints_m: npt.ArrayLike,
        weight: npt.ArrayLike,
        reference: str,
    ) -> None:
        """Feed one time-aligned tick.

        t_ns: hub clock. sensor_ids: (S,) registered sensors. joints_m: (S, P, 20, 3) uniform skeletons in each
        sensor's own frame, metres, NaN where absent; person p is the same actor in every sensor (and, as far
        as possible, from one call to the next: the joints' accelerations come from consecutive calls, see
        CalibratorConfig.tracker_interval_s). weight: (S, P, 20) in [0, 1], 0 = do not use. reference: the
        current reference sensor (registered; need not be in sensor_ids).
        """
        joints = np.asarray(joints_m, dtype=np.float64)
        weights = np.asarray(weight, dtype=np.float64)
        n = len(sensor_ids)
        if joints.ndim != 4 or joints.shape[0] != n or joints.shape[2:] != (N_UNIFORM_JOINTS, 3):
            raise ValueError(f"joints_m must be (S={n}, P, {N_UNIFORM_JOINTS}, 3), got {joints.shape}")
        if weights.shape != joints.shape[:3]:
            raise ValueError(f"weight must be {joints.shape[:3]}, got {weights.shape}")
        rows = self._rows_of(sensor_ids)
        reference_index = self._require(reference)
        t = int(t_ns)
        if self._anchor is None:
            self._choose_anchor(reference_index, rows)

        # The work is spread over the calls, one piece per call: a call that stores a frame checks it for jumps;
        # a call between two stores re-solves the due pairs, or the pose graph when no pair is due (or when the
        # graph has waited a whole solve period). When calls come no faster than frames are stored (no call in
        # between), everything pending runs with the store.
        cfg = self.config
        period_ns = _NS_PER_S / cfg.sample_hz
        graph_period_ns = _NS_PER_S / cfg.solve_hz
        graph_due = self._graph_dirty and t - self._graph_solved_ns >= 0.999 * graph_period_ns
        slow_calls = self._last_call_ns is None or t - self._last_call_ns >= 0.9 * period_ns
        self._last_call_ns = t
        if self._last_store_ns is None or t - self._last_store_ns >= 0.9 * period_ns:
            if slow_calls:
                if self._solve_pending:
                    self._run_solves(t)
                if self._graph_dirty and t - self._graph_solved_ns >= 0.999 * graph_period_ns:
                    self._run_graph(t)
            self._last_store_ns = t
            self._store(t, rows, joints, weights)
            self._stored += 1
            self._check_jumps(t, rows)
            if t - self._stale_checked_ns >= _NS_PER_S // 2:
                self._check_stale(t)
                self._stale_checked_ns = t
            self._solve_pending = True
        else:
            starved = graph_due and t - self._graph_solved_ns >= 2 * graph_period_ns
            if starved or (not (self._solve_pending and self._run_solves(t)) and graph_due):
                self._run_graph(t)
        if cfg.tracker_interval_s > 0:
            self._recent.append((t, rows, joints.copy()))

    def _rows_of(self, sensor_ids: Sequence[str]) -> npt.NDArray[np.intp]:
        """(S,) the slots of distinct registered sensors (cached per id tuple until sensors come or go)."""
        key = tuple(sensor_ids)
        rows = self._rows_cache.get(key)
        if rows is None:
            rows = np.array([self._require(s) for s in key], dtype=np.intp)
            if len(set(rows.tolist())) != len(rows):
                raise ValueError(f"sensor_ids must be distinct, got {list(sensor_ids)}")
            rows.setflags(write=False)
            if len(self._rows_cache) > 64:
                self._rows_cache.clear()
            self._rows_cache[key] = rows
        return rows

    def _run_solves(self, t: int) -> bool:
        """Re-solve the due pairs; whether any was."""
        solved = self._solve_due(t)
        self._graph_dirty |= solved
        self._solve_pending = False
        return solved

    def _run_graph(self, t: int) -> None:
        self._solve_graph(t)
        self._graph_dirty = False
        self._graph_solved_ns = t

    def _choose_anchor(self, reference: int, present: npt.NDArray[np.intp]) -> None:
        """The world stays where it is: anchor a sensor whose world pose is known, else level the reference."""
        known = [k for k in [reference, *present.tolist(), *range(len(self._ids))] if np.isfinite(self._s.pose[k, 0, 0])]
        if known:
            locked = [k for k in known if _STATES[self._s.state[k]] == CalibrationState.LOCKED]
            self._anchor = (locked or known)[0]
        else:
            self._anchor = reference
            tilt = self._tilt.get(self._ids[reference])
            self._s.pose[reference] = level_from_tilt(tilt)
        self._s.fixed[self._anchor] = True
        self._version += 1

    def _store(self, t: int, rows: npt.NDArray[np.intp], joints: FloatArray, weights: FloatArray) -> None:
        cfg = self.config
        persons = joints.shape[1]
        if persons > self._persons:
            self._grow_persons(persons)
        slot = self._ring_slot
        self._ring_slot = (slot + 1) % self._frames
        self._ring_t[slot] = t
        # absent joints are stored as zeros with weight 0, so the solves never meet a NaN
        self._ring_x[:, slot] = 0.0
        self._ring_w[:, slot] = 0.0
        # (a NaN or infinite coordinate makes the sum so; cheaper than all() over the last axis of 3)
        finite = np.isfinite(joints[..., 0] + joints[..., 1] + joints[..., 2])
        # weights clipped to [0, 1], NaN as 0 (fmax ignores a NaN)
        w = np.where(finite, np.fmin(np.fmax(weights, 0.0), 1.0), 0.0)
        x = np.where((w > 0)[..., None], joints, 0.0)
        self._ring_x[rows, slot, :persons] = x
        self._ring_w[rows, slot, :persons] = w
        self._new_slot = slot
        # the slot's previous frame: only the pairs it wrote are not zero (with many sensors, a budget of them)
        written = self._slot_edges[slot]
        self._slot_edges[slot] = None
        if written is None:
            self._ring_m[slot] = 0.0
            self._ring_joints[slot] = 0
            self._ring_flip[slot] = 0.0
            self._ring_swap[slot] = 0
        else:
            self._ring_m[slot, written] = 0.0
            self._ring_joints[slot, written] = 0
            self._ring_flip[slot, written] = 0.0
            self._ring_swap[slot, written] = 0
        self._frame = None
        if len(rows) < 2:
            self._slot_edges[slot] = np.zeros(0, dtype=np.intp)
            return

        # Every pair's moments of this frame (posegraph.edge_moments), as labelled and with the source's left and
        # right swapped, from the same products. A joint counts when both sensors give it at least min_weight.
        n = len(rows)
        target, source, edge, target_rows, source_rows, stacked_target, stacked_source = self._store_pairs(rows)
        # the pair weight is the geometric mean of the two (separable, and exact for equal weights; the harmonic
        # mean 2 w_a w_b / (w_a + w_b) of two variances adding is not separable)
        source_w = np.sqrt(np.where(w >= cfg.min_weight, w, 0.0)).reshape(n, -1)  # (S, N), N = P * 20
        points = x.reshape(n, -1, 3)
        source_w = source_w * self._joint_agreement(rows, points, source_w)
        if cfg.tracker_interval_s > 0:  # (a joint in a fast move: the engine's interpolation errs there)
            source_w = source_w * self._interpolation_factor(t, rows, joints, target, source, edge)
        target_w = source_w
        if cfg.joint_weight is not None:
            target_w = source_w * np.tile(np.asarray(cfg.joint_weight, dtype=np.float64), persons)
        # joints seen by both, as bit masks per person: their union is the pair's joints, their count (summed over
        # persons) says whether the pair co-observed the frame
        bits = np.add.reduce((source_w > 0).reshape(n, persons, N_UNIFORM_JOINTS) * _JOINT_BITS, axis=-1)  # (S, P)
        both = bits[target] & bits[source]  # (E, P)
        if persons == 1:
            joint_bits, co_observed = both[:, 0], np.bitwise_count(both[:, 0])
        else:
            joint_bits, co_observed = np.bitwise_or.reduce(both, axis=-1), np.bitwise_count(both).sum(-1)
        seen = co_observed >= cfg.min_joints
        self._s.last_seen_ns[target_rows[seen]] = t
        self._s.last_seen_ns[source_rows[seen]] = t
        chosen = self._pairs_to_store(edge, target_rows, source_rows, co_observed)
        mirror = self._mirror_index(persons)
        sources_m = np.concatenate([points, points[:, mirror]])  # the S sources, then their S swapped copies
        sources_w = np.concatenate([source_w, source_w[:, mirror]])
        n_pairs = len(target)
        if chosen is None:
            stacked = edge_moments(points, target_w, sources_m, sources_w, stacked_target, stacked_source,
                                   self._workspace)  # (2E, K): as labelled, then swapped
            moments, flipped = stacked[:n_pairs], stacked[n_pairs:]
        else:
            # With many sensors, the swapped moments only for pairs not locked: a locked pair's solve does not
            # look for mirrored frames, and its jump check makes them for the few frames that need them
            target, source, edge, seen, joint_bits = (
                target[chosen], source[chosen], edge[chosen], seen[chosen], joint_bits[chosen]
            )
            n_pairs = len(target)
            swap = np.flatnonzero(~self._e.locked[edge])
            stacked = edge_moments(points, target_w, sources_m, sources_w, np.concatenate([target, target[swap]]),
                                   np.concatenate([source, source[swap] + n]), self._workspace)
            moments = stacked[:n_pairs]
            flipped = np.zeros_like(moments)
            flipped[swap] = stacked[n_pairs:]
        self._ring_m[slot, edge] = moments
        self._ring_joints[slot, edge] = joint_bits
        self._slot_edges[slot] = edge
        # the left/right-swapped moments, for the solves that look for mirrored frames (when that test is on)
        if cfg.mirror_fit_ratio > 0:
            self._ring_flip[slot, edge] = flipped
        self._e.new_data[edge[seen]] += 1
        # kept for the jump check of this frame
        self._frame = (target, source, edge, seen, moments, flipped, chosen is None, points, target_w, sources_m,
                       sources_w, n)

    def _pairs_to_store(
        self, edge: npt.NDArray[np.intp], target_rows: npt.NDArray[np.intp], source_rows: npt.NDArray[np.intp],
        co_observed: npt.NDArray[np.integer[Any]],
    ) -> npt.NDArray[np.intp] | None:
        """Which of a frame's pairs (E,) get their moments stored: all (None) up to max_pairs_per_store; past that,
        _pair_budget of them: the anchor's and the pose graph's tree edges, then the pairs next in the re-solve
        queue (converging before locked, the longest unsolved first, as _solve_due takes them), among those with
        joints in common.

        The solves take a few pairs per call, so with many sensors a pair is re-solved every few seconds whatever
        is stored (32 sensors: 496 pairs, 30 solves/s): a frame's moments are worth storing for the pairs whose
        solve comes next. The queue moves on by the solves (which take _pair_budget / (2 lock_frames) a call), so
        each pair is stored for the 2 lock_frames frames before its solve and none for most of the rest; the work
        per frame follows the budget and the sensors, not the pairs."""
        cfg = self.config
        if len(edge) <= cfg.max_pairs_per_store:
            return None
        budget = self._pair_budget(len(self._ids))
        overlap = np.flatnonzero(co_observed > 0)
        if len(overlap) <= budget:
            return overlap
        edge = edge[overlap]
        # the queue's order (_solve_due's, past max_pairs_per_store) as one int64 key: the pairs that hold the graph
        # together first, then converging before locked, then the longest unsolved (never: 0; times are >= 0)
        key = np.maximum(self._e.last_solve_ns[edge], -1) + 1
        key += np.where(self._e.locked[edge], np.int64(1) << 60, 0)
        key += np.where(self._structural(target_rows[overlap], source_rows[overlap], edge), 0, np.int64(1) << 61)
        return np.sort(overlap[np.argpartition(key, budget - 1)[:budget]])

    def _pair_budget(self, n_sensors: int) -> int:
        """Pairs a stored frame keeps past max_pairs_per_store: that many, or 3 / 4 of the sensor count if more
        (128 sensors: 96), so the star of the anchor's pairs is re-solved often enough to lock soon; the work per
        frame still follows the sensors, not the pairs."""
        return max(self.config.max_pairs_per_store, 3 * n_sensors // 4)

    def _structural(
        self, a: npt.NDArray[np.intp], b: npt.NDArray[np.intp], edge: npt.NDArray[np.intp]
    ) -> npt.NDArray[np.bool_]:
        """(E,) the pairs that place sensors with many of them: with the world anchor (a star that places every
        sensor that co-observes it, in one step) and the edges of the pose graph's tree."""
        parents = self._s.parent_edge[: len(self._ids)]
        # a table over the edge rows rather than np.isin (the same answer in three numpy calls instead of a dozen:
        # this runs on every stored frame and every solve past max_pairs_per_store)
        is_parent = np.zeros(len(self._e.locked), dtype=bool)
        is_parent[parents[parents >= 0]] = True
        tree = is_parent[edge]
        return tree if self._anchor is None else tree | (a == self._anchor) | (b == self._anchor)

    def _store_pairs(self, rows: npt.NDArray[np.intp]) -> tuple[npt.NDArray[np.intp], ...]:
        """The pairs of a frame's sensors (S,) slots, cached per slots: indices into the frame of each pair's target
        (the lower slot: edge (a, b), a < b, is T_a_from_b) and source, its edge row, the two slots, and the target
        and source indices into the stack of the S sources and their S left/right-swapped copies (2E,)."""
        key = (rows.tobytes(), self._capacity)
        cached = self._store_pairs_cache.get(key)
        if cached is None:
            n = len(rows)
            i, j = _pairs_of(n)
            a_first = rows[i] < rows[j]
            target, source = np.where(a_first, i, j), np.where(a_first, j, i)
            target_rows, source_rows = rows[target], rows[source]
            edge = self._pair_rows(target_rows, source_rows, self._capacity)
            cached = (target, source, edge, target_rows, source_rows, np.concatenate([target, target]),
                      np.concatenate([source, source + n]))
            if len(self._store_pairs_cache) > 64:
                self._store_pairs_cache.clear()
            self._store_pairs_cache[key] = cached
        return cached

    @staticmethod
    @functools.lru_cache(maxsize=8)
    def _mirror_index(persons: int) -> npt.NDArray[np.intp]:
        """(P * 20,) the left/right-swapped joint order of P skeletons flattened."""
        return (np.arange(persons)[:, None] * N_UNIFORM_JOINTS + _MIRROR[None, :]).ravel()

    def _joint_agreement(self, rows: npt.NDArray[np.intp], points: FloatArray, weight: FloatArray) -> FloatArray:
        """(S, N) Tukey biweights of each sensor's joints by their distance, in the world, from the other placed
        sensors' weighted mean of the same joint (1 where no other placed sensor sees it, or for an unplaced
        sensor). A per sensor and joint factor keeps the pair weights separable (posegraph.edge_moments), and with two
        sensors it is the pairwise Tukey weight of the joint's residual. The scale is each sensor's weighted RMS
        distance (at least residual_floor_mm), so a sensor whose pose is still rough is not cut to nothing."""
        cfg = self.config
        pose = self._s.pose[rows]
        placed = np.isfinite(pose[:, 0, 0])
        n_placed = int(np.count_nonzero(placed))
        if n_placed < 2:
            return np.ones_like(weight)
        w = weight
        if n_placed < len(placed):
            pose = np.where(placed[:, None, None], pose, 0.0)
            w = np.where(placed[:, None], weight, 0.0)
        world = points @ pose[:, :3, :3].swapaxes(1, 2) + pose[:, None, :3, 3]  # (S, N, 3)
        total_w = np.add.reduce(w, axis=0)  # (N,)
        weighted = w[..., None] * world
        total = np.add.reduce(weighted, axis=0)  # (N, 3)
        others_w = total_w[None] - w
        has_others = (others_w > 1e-9) & (w > 0)
        offset = world - (total[None] - weighted) / np.where(has_others, others_w, 1.0)[..., None]
        distance = np.where(has_others, np.sqrt(np.einsum("snc,snc->sn", offset, offset)), 0.0)
        w_used = np.where(has_others, w, 0.0)
        scale = np.sqrt(np.add.reduce(w_used * distance**2, axis=-1) / np.maximum(np.add.reduce(w_used, axis=-1), 1e-12))
        scale = np.maximum(scale, cfg.residual_floor_mm / 1000.0)
        u = np.minimum(distance / (cfg.tukey_c * scale[:, None]), 1.0)
        return np.where(has_others, (1.0 - u * u) ** 2, 1.0)

    def _interpolation_factor(
        self, t: int, rows: npt.NDArray[np.intp], joints: FloatArray, target: npt.NDArray[np.intp],
        source: npt.NDArray[np.intp], edge: npt.NDArray[np.intp],
    ) -> FloatArray | float:
        """(S, N) per sensor and joint of this frame (joints: (S, P, 20, 3) as passed in, N = P * 20), the square
        root of 1 / (1 + (e / s)^2) (CalibratorConfig.tracker_interval_s; a pair's weight is the product of its
        two sensors' factors, so about 1 / (1 + (e / s)^2) itself, the two seeing the same acceleration):
        e = |a| interval^2 / 8 in metres, the worst error of a linear interpolation at the joint's acceleration a
        (m/s^2, the second difference of this call's input and the two before), s the smallest residual of the
        sensor's pair estimates (at least interpolation_floor_mm). 1 for a joint or sensor without these, or
        with no pair estimate within interpolation_max_residual_mm; 1.0 when no sensor has."""
        cfg = self.config
        if len(self._recent) < 2:
            return 1.0
        residual_mm = self._e.residual_mm[edge]
        close = self._e.has[edge] & (residual_mm <= cfg.interpolation_max_residual_mm)
        if not close.any():  # (typical trackers: no reweighting, a few numpy calls)
            return 1.0
        (t_first, rows_first, x_first), (t_before, rows_before, x_before) = self._recent
        late_s, early_s = (t - t_before) / _NS_PER_S, (t_before - t_first) / _NS_PER_S
        if not (late_s > 0 and early_s > 0 and late_s + early_s <= cfg.acceleration_span_s):
            return 1.0
        n, persons = joints.shape[:2]
        # each sensor's smallest residual among its close pairs (an S x S table: cheaper than np.minimum.at)
        table = np.full((n, n), np.inf)
        table[target[close], source[close]] = residual_mm[close]
        table[source[close], target[close]] = residual_mm[close]
        scale_mm = table.min(axis=1)
        # the second difference at uneven spacing (NaN for a sensor or joint missing from one of the calls)
        span_s = late_s + early_s
        acceleration = (2.0 / (late_s * span_s)) * joints
        acceleration -= (2.0 / (late_s * early_s)) * self._aligned_input(rows_before, x_before, rows, persons)
        acceleration += (2.0 / (early_s * span_s)) * self._aligned_input(rows_first, x_first, rows, persons)
        # (e / s)^2 = |a|^2 (interval^2 / 8 / s)^2; 0 for a sensor without a close pair
        gain = np.where(np.isfinite(scale_mm), cfg.tracker_interval_s**2 / 8.0
                        / (np.maximum(scale_mm, cfg.interpolation_floor_mm) / 1000.0), 0.0) ** 2
        ratio_sq = np.einsum("spjc,spjc->spj", acceleration, acceleration) * gain[:, None, None]
        # fmin makes the NaN of a joint without three finite inputs 1
        return np.fmin((1.0 + ratio_sq) ** -0.5, 1.0).reshape(n, -1)

    @staticmethod
    def _aligned_input(
        rows_then: npt.NDArray[np.intp], x_then: FloatArray, rows: npt.NDArray[np.intp], persons: int
    ) -> FloatArray:
        """(S, P, 20, 3) an earlier call's joints x_then (of slots rows_then) for this call's slots and persons,
        NaN where that call had no such sensor or person."""
        if rows_then is rows or (len(rows_then) == len(rows) and np.array_equal(rows_then, rows)):
            if x_then.shape[1] == persons:
                return x_then
            source, at = x_then, np.arange(len(rows))
        else:
            position = {slot: i for i, slot in enumerate(rows_then.tolist())}
            index = np.array([position.get(slot, -1) for slot in rows.tolist()], dtype=np.intp)
            source, at = x_then[index[index >= 0]], np.flatnonzero(index >= 0)
        out = np.full((len(rows), persons, N_UNIFORM_JOINTS, 3), np.nan)
        p = min(persons, source.shape[1])
        out[at, :p] = source[:, :p]
        return out

    def _check_stale(self, t: int) -> None:
        """A placed sensor that has not co-observed anyone for lost_after_s is LOST (its pose is kept)."""
        n = len(self._ids)
        stale = (t - self._s.last_seen_ns[:n]) > self.config.lost_after_s * _NS_PER_S
        placed = np.isin(self._s.state[:n], [_STATES.index(CalibrationState.LOCKED),
                                              _STATES.index(CalibrationState.CONVERGING)])
        going = stale & placed & ~self._s.fixed[:n]
        if going.any():
            self._s.state[:n][going] = _STATES.index(CalibrationState.LOST)
            self._version += 1
        # data again after being lost: the graph decides the state anew
        back = ~stale & (self._s.state[:n] == _STATES.index(CalibrationState.LOST)) & self._s.reached[:n]
        self._graph_dirty |= bool(back.any())

    # --- jumps: a sensor moved ---------------------------------------------------------------------------------
    def _check_jumps(self, t: int, rows: npt.NDArray[np.intp]) -> None:
        """Each locked edge's residual on the newest frame against its window residual (from the frame's moments)."""
        cfg = self.config
        if self._frame is None:
            return
        target, source, edge, seen, moments, flipped, all_swapped, points, target_w, sources_m, sources_w, n = self._frame
        check = self._e.locked[edge] & seen
        if not check.any():
            return
        target, source, edge = target[check], source[check], edge[check]
        rotation, translation = self._e.rotation[edge], self._e.translation[edge]
        frame = moments[check]
        frame_mm = 1000.0 * np.sqrt(residual_ss_from_moments(frame, rotation, translation) / frame[:, 0])
        edge_mm = self._e.residual_mm[edge]
        limit_mm = np.maximum(cfg.jump_factor * edge_mm, edge_mm + cfg.jump_margin_mm)
        bad = frame_mm > limit_mm
        if bad.any():
            # a flipped skeleton is not a moved sensor: the source's left/right-swapped joints may fit instead
            if all_swapped:
                flipped = flipped[check][bad]
            else:  # (made for the frames that need them: see _store)
                flipped = edge_moments(points, target_w, sources_m, sources_w, target[bad], source[bad] + n)
            flipped_mm = 1000.0 * np.sqrt(residual_ss_from_moments(flipped, rotation[bad], translation[bad])
                                          / np.maximum(flipped[:, 0], 1e-12))
            bad[bad] = np.where(flipped[:, 0] > 0, flipped_mm, np.inf) > limit_mm[bad]
        self._e.first_bad_ns[edge[bad & (self._e.bad[edge] == 0)]] = t
        self._e.bad[edge] = np.where(bad, self._e.bad[edge] + 1, 0)
        broken = edge[self._e.bad[edge] >= cfg.jump_frames]
        if len(broken):
            a = np.minimum(rows[target], rows[source])
            b = np.maximum(rows[target], rows[source])
            self._blame(broken, a, b, edge, bad)

    def _blame(
        self,
        broken: npt.NDArray[np.intp],
        a: npt.NDArray[np.intp],
        b: npt.NDArray[np.intp],
        edge: npt.NDArray[np.intp],
        bad: npt.NDArray[np.bool_],
    ) -> None:
        """Decide which sensor moved: the most broken edges net of healthy co-observed ones; the anchor last."""
        broken_set = set(broken.tolist())
        score: dict[int, int] = {}
        for k in range(len(a)):
            is_broken = int(edge[k]) in broken_set
            for end in (int(a[k]), int(b[k])):
                score[end] = score.get(end, 0) + (1 if is_broken else (-1 if not bad[k] else 0))
        remaining = set(broken_set)
        while remaining:
            involved = {int(x) for k in range(len(a)) if int(edge[k]) in remaining for x in (a[k], b[k])}
            moved = max(involved, key=lambda s: (score[s], not self._s.fixed[s], s))
            first_bad = int(min(self._e.first_bad_ns[e] for e in remaining))
            self._sensor_moved(moved, first_bad)
            remaining = {int(edge[k]) for k in range(len(a)) if int(edge[k]) in remaining and moved not in (a[k], b[k])}

    def _sensor_moved(self, k: int, since_ns: int) -> None:
        self._graph_dirty = True
        self.moves_detected += 1
        if len(self._moved) < 64:
            self._moved.append(self._ids[k])
        if self._s.fixed[k] and not self._s.manual[k]:
            # the anchor moved: another sensor with a known pose holds the world where it is
            others = [
                o for o in range(len(self._ids))
                if o != k and self._ids[o] and np.isfinite(self._s.pose[o, 0, 0])
                and _STATES[self._s.state[o]] == CalibrationState.LOCKED
            ]
            if others:
                self._s.fixed[k] = False
                self._anchor = others[0]
                self._s.fixed[self._anchor] = True
        self._reset_edges_of(k, since_ns)
        self._s.loaded[k] = False
        if not self._s.fixed[k]:
            # LOST, and without a pose: the old one is wrong, and a sensor placed by it has its views merged and
            # flip-repaired where they are not; without one, its views are taken as an uncalibrated sensor's
            # until the graph places it again
            self._s.state[k] = _STATES.index(CalibrationState.LOST)
            self._s.pose[k] = np.nan

    # --- window solves -------------------------------------------------------------------------------------------
    def _solve_due(self, t: int) -> bool:
        cfg = self.config
        key = (self._capacity, tuple(self._ids))
        if self._live_pairs is None or self._live_pairs[0] != key:  # (sensors came or went)
            live = np.array([k for k, s in enumerate(self._ids) if s], dtype=np.intp)
            i, j = _pairs_of(len(live))
            self._live_pairs = (key, live[i], live[j], self._pair_rows(live[i], live[j], self._capacity))
        _, a, b, edge = self._live_pairs
        if len(edge) == 0:
            return False
        active = self._e.new_data[edge] > 0
        rate_hz = np.where(self._e.locked[edge], cfg.locked_solve_hz, cfg.solve_hz)
        due = active & (t - self._e.last_solve_ns[edge] >= 0.999 * _NS_PER_S / rate_hz)
        if not due.any():
            return False
        # spread the pairs over the stored frames so every call costs about the same; converging pairs first
        budget = min(cfg.max_pairs_per_solve, max(1, math.ceil(active.sum() * cfg.solve_hz / cfg.sample_hz)))
        many = len(edge) > cfg.max_pairs_per_store
        if many:
            # frames are stored for the pairs next in this queue only (_pairs_to_store): taking fewer per call
            # leaves each of them 2 lock_frames frames before its solve
            budget = min(budget, max(1, self._pair_budget(len(self._ids)) // (2 * cfg.lock_frames)))
        a, b, edge = a[due], b[due], edge[due]
        if many:  # ... and the pairs that hold the graph together go first
            order = np.lexsort((self._e.last_solve_ns[edge], self._e.locked[edge], ~self._structural(a, b, edge)))
        else:
            order = np.lexsort((self._e.last_solve_ns[edge], self._e.locked[edge]))
        order = order[:budget]
        a, b, edge = a[order], b[order], edge[order]
        new_frames = self._e.new_data[edge].copy()
        self._e.new_data[edge] = 0
        self._e.last_solve_ns[edge] = t

        in_window = (self._ring_t > t - int(self.window_s * _NS_PER_S))[None, :] & (
            self._ring_t[None, :] >= self._e.valid_from_ns[edge][:, None]
        )  # (B, F)
        if self.method == "robust":
            # only the stored frames with data for one of the pairs: the others add nothing to any sum or test
            frame_w = self._ring_m[:, edge, 0]  # (F, B)
            slots = np.flatnonzero((in_window.T & (frame_w > 0)).any(axis=1))
            in_window = in_window[:, slots]
            moments = self._ring_m[slots[:, None], edge].swapaxes(0, 1) * in_window[..., None]  # (B, F', K)
            joint_bits = np.where(in_window, self._ring_joints[slots[:, None], edge].T, 0)
            # a locked pair's sensors are placed, and the engine repairs their mirrored views itself
            converging = ~self._e.locked[edge]
            if converging.any() and cfg.mirror_fit_ratio > 0:
                flipped = self._ring_flip[slots[:, None], edge[converging]].swapaxes(0, 1)
                flipped = flipped * in_window[converging][..., None]  # (B', F', K)
                moments[converging] = self._unmirror(moments[converging], flipped, slots, edge[converging])
            solve = self._solve_robust(moments, joint_bits, a, b, edge)
        else:
            xa, xb = self._ring_x[a], self._ring_x[b]  # (B, F, P, 20, 3)
            pw = _pair_weight(self._ring_w[a], self._ring_w[b], cfg.min_weight) * in_window[:, :, None, None]
            if cfg.joint_weight is not None:
                pw = pw * np.asarray(cfg.joint_weight)
            solve = self._solve_paper(xa, xb, pw)
        self._accept(t, edge, solve, new_frames)
        return True

    def _unmirror(
        self, moments: FloatArray, flipped: FloatArray, slots: npt.NDArray[np.intp], edge: npt.NDArray[np.intp]
    ) -> FloatArray:
        """(B, F, K) each frame's moments as they are or with left and right swapped, whichever a rigid fit of that
        frame alone explains far better (mirror_fit_ratio): a mirrored view (the actor's back to a sensor) claims
        the front, and before a sensor is placed nothing else can tell; swapped back, its joints are good data.
        (Swapping the source's labels repairs either sensor's mirroring: the correspondences are physical again.)
        slots: (F,) the ring slots of the frames, edge: (B,) the pairs' rows. A frame's verdict depends on its own
        moments only, so it is kept per slot and edge (_ring_swap) for the pair's next solves over the window."""
        cfg = self.config
        candidate = (moments[..., 0] > 0) & (flipped[..., 0] > 0)  # (B, F)
        verdict = self._ring_swap[slots[None, :], edge[:, None]]  # (B, F): 0 not judged yet, 1 as is, 2 swapped
        todo = candidate & (verdict == 0)
        if todo.any():
            pair, frame = np.nonzero(todo)
            flat = np.concatenate([moments[pair, frame], flipped[pair, frame]])  # as labelled, then swapped
            ms = best_fit_ss_from_moments(flat) / flat[:, 0]
            ms_plain, ms_flip = ms[: len(pair)], ms[len(pair):]
            floor_m = cfg.residual_floor_mm / 1000.0
            swap = (ms_flip < cfg.mirror_fit_ratio**2 * ms_plain) & (
                ms_plain > (cfg.mirror_min_mm / 1000.0) ** 2 + floor_m**2
            )
            verdict[pair, frame] = np.where(swap, 2, 1)
            self._ring_swap[slots[frame], edge[pair]] = verdict[pair, frame]
        swapped = candidate & (verdict == 2)
        if not swapped.any():
            return moments
        out = moments.copy()
        out[swapped] = flipped[swapped]
        return out

    def _solve_robust(
        self, moments: FloatArray, joint_bits: npt.NDArray[np.int64], a: npt.NDArray[np.intp],
        b: npt.NDArray[np.intp], edge: npt.NDArray[np.intp],
    ) -> _Solve:
        """Robust rigid registration of b's joints onto a's over the window, from per-frame moments: T_a_from_b.

        moments: (B, F, K) per pair and stored frame (zero outside the window); joint_bits: (B, F) co-observed
        joints. Frames that do not fit (mirrored, mismatched: a frame RMS above frame_reject_factor times the
        median frame's) are dropped, irls_iterations rounds (one fewer from a warm start)."""
        cfg = self.config
        n_pairs = len(moments)
        frame_w = moments[..., 0]
        has_frame = frame_w > 0
        count = np.add.reduce(has_frame, axis=-1)
        ok = (count >= cfg.min_frames) & (np.bitwise_count(np.bitwise_or.reduce(joint_bits, axis=1)) >= cfg.min_joints)
        all_ok = bool(ok.all())
        if not all_ok:
            if not ok.any():
                return _Solve(np.tile(np.eye(3), (n_pairs, 1, 1)), np.zeros((n_pairs, 3)), np.full(n_pairs, np.nan),
                              np.zeros(n_pairs, np.intp), np.zeros(n_pairs, np.intp), ok, np.full(n_pairs, np.inf))
            moments, joint_bits, frame_w, has_frame, count = (
                moments[ok], joint_bits[ok], frame_w[ok], has_frame[ok], count[ok]
            )
            a, b, edge = a[ok], b[ok], edge[ok]
        up = self._s.up[np.concatenate([a, b])]  # (2B, 3), NaN without a tilt
        known = ~np.isnan(up)
        both_up = known[: len(a)].all(-1) & known[len(a):].all(-1)
        up = np.where(known, up, 0.0)
        up_a, up_b = up[: len(a)], up[len(a):]
        # The level prior |R u_b - u_a|^2 weighs like the data when scaled by the points' noise: (tilt_sigma)^-2
        # information times sigma_axis^2 / the correlation factor, in the data's weight units. The noise is not
        # known before the solve: the first pass takes a 50 mm guess, later passes the residual scale.
        tilt_information = np.where(both_up, np.radians(cfg.tilt_sigma_deg) ** -2, 0.0)

        def prior(total: FloatArray, sigma_axis_m: FloatArray | float) -> FloatArray:
            n_eff = total[:, 0] ** 2 / np.maximum(total[:, 1], 1e-12) / cfg.correlation_factor
            return tilt_information * sigma_axis_m**2 * total[:, 0] / np.maximum(n_eff, 1e-12)

        # start from the current estimate where there is one
        has = self._e.has[edge]
        warm = bool(has.all())
        # a warm start needs fewer rounds; a locked estimate, one (its residuals already pick the frames)
        rounds = cfg.irls_iterations - (1 if warm else 0)
        if self._e.locked[edge].all():
            rounds = 1
        total = np.add.reduce(moments, axis=1) if not warm or rounds < 1 else moments  # (the rounds make their own)
        if warm:
            r_est, t_est = self._e.rotation[edge], self._e.translation[edge]
        else:
            r_est, t_est = kabsch_from_moments(total, up_b, up_a, prior(total, 0.05))
            r_est = np.where(has[:, None, None], self._e.rotation[edge], r_est)
            t_est = np.where(has[:, None], self._e.translation[edge], t_est)
        floor_m = cfg.residual_floor_mm / 1000.0
        use = has_frame
        median_at = (np.arange(len(count)), np.minimum(count // 2, has_frame.shape[1] - 1))
        for _ in range(rounds):
            # every frame's residual under the estimate at once: the residual is linear in the moments
            coefficients = residual_coefficients(r_est, t_est)  # (B, K)
            frame_ss = np.maximum((moments @ coefficients[:, :, None])[..., 0], 0.0)
            frame_ms = frame_ss / np.maximum(frame_w, 1e-12)
            # the median frame's mean square (frames without data sort last)
            ordered = np.where(has_frame, frame_ms, np.inf)
            ordered.sort(axis=-1)
            median_ms = ordered[median_at]
            limit_ms = cfg.frame_reject_factor**2 * np.maximum(median_ms, floor_m**2)
            use = has_frame & (frame_ms <= limit_ms[:, None])
            total = np.add.reduce(moments * use[..., None], axis=1)
            total_ss = np.maximum(np.add.reduce(total * coefficients, axis=-1), 0.0)
            sigma_axis_m = np.sqrt(total_ss / total[:, 0] / 3.0)
            r_est, t_est = kabsch_from_moments(total, up_b, up_a, prior(total, sigma_axis_m))
        total_ss = np.maximum(np.add.reduce(total * residual_coefficients(r_est, t_est), axis=-1), 0.0)
        rms_m = np.sqrt(total_ss / total[:, 0])
        # the expected error: the points' information about a rotation (see _rotation_sigma_deg) plus the prior's
        sigma_axis = np.maximum(rms_m, floor_m) / np.sqrt(3.0)
        information = rotation_information_from_moments(total, cfg.correlation_factor) / sigma_axis[:, None, None] ** 2
        information += tilt_information[:, None, None] * (_EYE3 - up_b[:, :, None] * up_b[:, None, :])
        smallest = np.linalg.eigvalsh(information)[:, 0]
        sigma_deg = np.degrees(1.0 / np.sqrt(np.maximum(smallest, 1e-12)))
        joints_used = np.bitwise_count(np.bitwise_or.reduce(np.where(use, joint_bits, 0), axis=1)).astype(np.intp)
        frames_used = np.add.reduce(use, axis=-1)
        if all_ok:
            return _Solve(r_est, t_est, 1000.0 * rms_m, joints_used, frames_used, ok, sigma_deg)
        result = _Solve(np.tile(np.eye(3), (n_pairs, 1, 1)), np.zeros((n_pairs, 3)), np.full(n_pairs, np.nan),
                        np.zeros(n_pairs, np.intp), np.zeros(n_pairs, np.intp), ok, np.full(n_pairs, np.inf))
        result.rotation[ok] = r_est
        result.translation[ok] = t_est
        result.residual_mm[ok] = 1000.0 * rms_m
        result.sigma_deg[ok] = sigma_deg
        result.joints_used[ok] = joints_used
        result.frames_used[ok] = frames_used
        return result

    def _rotation_sigma_deg(
        self, x: FloatArray, w: FloatArray, rms_m: FloatArray, up: FloatArray, tilt_information: FloatArray
    ) -> FloatArray:
        """(B,) the expected rotation error of weighted registrations along their worst-determined axis, degrees.

        Information about a small rotation from points x (B, N, 3) with weights w (B, N): n_eff / sigma^2 times
        sum w~ (|x|^2 I - x x^T) over the centred points (w~ = w / sum w; n_eff = (sum w)^2 / sum w^2 over the
        correlation factor, as the trackers' noise is correlated over frames; sigma = rms / sqrt(3) per axis),
        plus the level prior's information about the two axes perpendicular to up. Joints in a line, or a few
        joints close together, leave an axis nearly free: a large sigma, whatever the residual says.
        """
        cfg = self.config
        total = np.maximum(w.sum(-1), 1e-12)
        share = w / total[:, None]
        centre = (share[..., None] * x).sum(1)
        xc = x - centre[:, None, :]
        second = np.swapaxes(share[..., None] * xc, 1, 2) @ xc  # (B, 3, 3) sum w~ x x^T
        spread = np.trace(second, axis1=1, axis2=2)[:, None, None] * np.eye(3) - second
        n_eff = total**2 / np.maximum((w**2).sum(-1), 1e-12) / cfg.correlation_factor
        sigma_axis = np.maximum(rms_m, cfg.residual_floor_mm / 1000.0) / np.sqrt(3.0)
        information = (n_eff / sigma_axis**2)[:, None, None] * spread
        information += tilt_information[:, None, None] * (np.eye(3) - up[:, :, None] * up[:, None, :])
        smallest = np.linalg.eigvalsh(information)[:, 0]
        return np.degrees(1.0 / np.sqrt(np.maximum(smallest, 1e-12)))

    def _solve_paper(self, xa: FloatArray, xb: FloatArray, pw: FloatArray) -> _Solve:
        """Section 4.5: yaw from the body-plane normals, translation from Spine and HipCenter; window averages."""
        cfg = self.config
        n_pairs = pw.shape[0]
        status_a = np.where(pw > 0, 2, 0)
        alpha_a, beta_a = confidence_angles(xa, status_a)
        alpha_b, beta_b = confidence_angles(xb, status_a)
        # yaw of a body direction in b's frame plus phi gives its yaw in a's frame: phi = yaw_a - yaw_b. Upper and
        # lower planes are averaged where both are seen; a frame with only one of them uses that one.
        angles = np.radians(np.stack([alpha_a - alpha_b, beta_a - beta_b], -1))  # (B, F, P, 2)
        unit = np.stack([np.cos(angles), np.sin(angles)], -1)
        plane_ok = np.isfinite(angles)
        vectors = np.where(plane_ok[..., None], unit, 0.0).sum(-2)
        valid = plane_ok.any(-1)  # (B, F, P)
        summed = vectors.sum(axis=(1, 2))
        phi = np.arctan2(summed[:, 1], summed[:, 0])
        rotation = Rotation.from_euler("y", phi[:, None]).as_matrix().reshape(n_pairs, 3, 3)
        # translation: the Spine and HipCenter differences, averaged (either where only one is seen)
        centre = np.array([_SPINE, _HIP_CENTER])
        centre_w = (pw[..., centre] > 0).astype(np.float64)  # (B, F, P, 2)
        mapped_centre = np.einsum("bij,bfpkj->bfpki", rotation, xb[..., centre, :])
        diff = ((xa[..., centre, :] - mapped_centre) * centre_w[..., None]).sum(-2)  # (B, F, P, 3)
        centre_ok = valid & (centre_w.sum(-1) > 0)
        count = centre_ok.sum(axis=(1, 2))
        with np.errstate(invalid="ignore", divide="ignore"):
            per_frame = diff / centre_w.sum(-1, keepdims=True)
            translation = np.where(centre_ok[..., None], per_frame, 0.0).sum(axis=(1, 2)) / count[:, None]
        joints_seen = (pw.sum(axis=(1, 2)) > 0).sum(axis=-1)
        ok = (count >= cfg.min_frames) & (joints_seen >= cfg.min_joints)
        # the residual over every usable joint, for the report and the lock test
        translation = np.nan_to_num(translation)
        mapped = np.einsum("bij,bfpkj->bfpki", rotation, xb) + translation[:, None, None, None, :]
        residual = np.linalg.norm(mapped - xa, axis=-1)
        total = np.maximum(pw.sum(axis=(1, 2, 3)), 1e-12)
        residual_mm = 1000.0 * np.sqrt(np.nan_to_num((pw * residual**2).sum(axis=(1, 2, 3)) / total))
        frames_used = centre_ok.any(axis=-1).sum(-1)
        flat_w = pw.reshape(n_pairs, -1)
        sigma_deg = self._rotation_sigma_deg(xb.reshape(n_pairs, -1, 3), flat_w, residual_mm / 1000.0,
                                             np.zeros((n_pairs, 3)), np.zeros(n_pairs))
        return _Solve(rotation, translation, residual_mm, joints_seen.astype(np.intp),
                      frames_used.astype(np.intp), ok, sigma_deg)

    def _accept(self, t: int, edge: npt.NDArray[np.intp], solve: _Solve, new_frames: npt.NDArray[np.int64]) -> None:
        """Fold new window solves into the edges' estimates and update their lock flags.

        While the window still holds every frame seen since the edge (re)started, the estimate is the newest window
        solve. Then each solve is blended in by the share of new frames in the memory (new / accumulated, up to
        memory_s of frames): overlapping windows
        average like the frames under them, so a steady estimate keeps improving. A solve that keeps disagreeing
        (deviation above reset_deg / reset_mm for reset_solves solves) restarts the accumulation.
        """
        cfg = self.config
        # a rough first pose beats none; after that, solves that are good, or better than the estimate so far
        current_deg = np.degrees(np.maximum(self._e.information[edge], 1e-12) ** -0.5)
        has_estimate = self._e.has[edge]
        good = solve.sigma_deg <= np.where(has_estimate, cfg.max_solve_sigma_deg, cfg.max_first_sigma_deg)
        # "better" by more than rounding: a solve over the very frames of the estimate has its sigma, and whether
        # the round trip through the information lands a hair above or below must not decide
        better = has_estimate & (solve.sigma_deg < current_deg * (1.0 - 1e-9))
        keep = solve.ok & (good | better)
        if self.method == "paper":  # section 4.5 takes every window average as it comes
            keep = solve.ok
        if keep.all():  # (the usual case: no copies)
            r_new, t_new, frames, sigma_deg = solve.rotation, solve.translation, solve.frames_used, solve.sigma_deg
            residual_mm, joints_used = solve.residual_mm, solve.joints_used
        else:
            edge, new_frames, current_deg = edge[keep], new_frames[keep], current_deg[keep]
            if len(edge) == 0:
                return
            r_new, t_new, frames, sigma_deg = (
                solve.rotation[keep], solve.translation[keep], solve.frames_used[keep], solve.sigma_deg[keep]
            )
            residual_mm, joints_used = solve.residual_mm[keep], solve.joints_used[keep]
        has = self._e.has[edge]
        r_old, t_old = self._e.rotation[edge], self._e.translation[edge]
        step = r_old.swapaxes(-1, -2) @ r_new
        deviation_deg = np.degrees(rotation_angle_rad(step))
        shift = t_new - t_old
        deviation_mm = 1000.0 * np.sqrt(np.add.reduce(shift * shift, axis=-1))
        credible = sigma_deg <= cfg.reset_sigma_ratio * current_deg
        far = has & credible & ((deviation_deg > cfg.reset_deg) | (deviation_mm > cfg.reset_mm))
        self._e.disagree[edge] = np.where(far, self._e.disagree[edge] + 1, 0)
        restart = self._e.disagree[edge] >= cfg.reset_solves
        # While the window still holds everything seen since the (re)start, its solve is the estimate. Later, an
        # information filter with exponential forgetting (memory_s): each solve brings its information times the
        # share of its window that is new (the rest was counted before).
        information = np.radians(sigma_deg) ** -2
        grown = self._e.accumulated[edge] + new_frames
        accumulating = has & ~restart & (grown > frames)
        elapsed_s = (t - self._e.last_accept_ns[edge]) / _NS_PER_S
        kept = self._e.information[edge] * np.exp(-np.maximum(elapsed_s, 0.0) / cfg.memory_s)
        fresh = information * new_frames / np.maximum(frames, 1)
        total_information = np.where(accumulating, kept + fresh, information)
        alpha = np.where(accumulating, fresh / np.maximum(total_information, 1e-12), 1.0)
        accumulated = np.where(accumulating, grown, frames).astype(np.float64)
        self._e.information[edge] = total_information
        self._e.last_accept_ns[edge] = t
        # a fraction of the step (small once accumulating: far solves restart instead); all of it otherwise
        blended = alpha < 1.0
        if blended.any():
            partial = r_old @ matrix_from_rotvec(alpha[:, None] * rotvec_from_matrix(step))
            r_blend = np.where(blended[:, None, None], partial, r_new)
        else:
            r_blend = r_new
        t_blend = t_old + alpha[:, None] * shift
        self._e.accumulated[edge] = accumulated
        self._e.disagree[edge] = np.where(restart, 0, self._e.disagree[edge])
        self._e.rotation[edge] = r_blend
        self._e.translation[edge] = t_blend
        self._e.has[edge] = True
        self._e.residual_mm[edge] = residual_mm
        self._e.joints[edge] = joints_used
        self._e.frames[edge] = frames

        # lock: recent window solves (kept history_interval_s apart) agree with the estimate, enough data
        record = t - self._e.history_t_ns[edge] >= cfg.history_interval_s * _NS_PER_S
        record |= restart | ~has
        self._e.history_n[edge] = np.where(restart | ~has, 0, self._e.history_n[edge])
        rec = edge[record]
        slot = self._e.history_n[rec] % cfg.spread_solves
        self._e.history_rotation[rec, slot] = r_new[record]
        self._e.history_translation[rec, slot] = t_new[record]
        self._e.history_n[rec] += 1
        self._e.history_t_ns[rec] = t
        staying = self._e.locked[edge] & ~restart
        if staying.all():  # locked and not restarted: the lock test has nothing to decide
            self._version += 1
            return
        full = self._e.history_n[edge] >= cfg.spread_solves
        # (E, K): how far each recent solve is from the estimate; unfilled rows do not count (full is False)
        spread = self._e.history_rotation[edge].swapaxes(-1, -2) @ r_blend[:, None]
        spread_deg = np.degrees(rotation_angle_rad(spread)).max(-1)
        spread_m = self._e.history_translation[edge] - t_blend[:, None, :]
        spread_mm = 1000.0 * np.sqrt((spread_m * spread_m).sum(-1)).max(-1)
        can_lock = (
            full
            & (np.degrees(total_information**-0.5) <= cfg.lock_sigma_deg)
            & (spread_deg <= cfg.lock_spread_deg)
            & (spread_mm <= cfg.lock_spread_mm)
            & (frames >= cfg.lock_frames)
            & (joints_used >= cfg.min_joints)
            & (residual_mm <= cfg.lock_residual_mm)
        )
        self._e.locked[edge] = (self._e.locked[edge] & ~restart) | can_lock
        self._version += 1

    # --- the pose graph ----------------------------------------------------------------------------------------
    def _solve_graph(self, t: int) -> None:
        cfg = self.config
        n = len(self._ids)
        if self._anchor is None or n == 0:
            return
        i, j = _pairs_of(n)
        edge = self._pair_rows(i, j, self._capacity)
        live = np.array([bool(s) for s in self._ids])
        use = self._e.has[edge] & live[i] & live[j]
        i, j, edge = i[use], j[use], edge[use]
        information = self._e.information[edge]
        if len(edge) > cfg.max_pairs_per_store:
            # many sensors: each one's GRAPH_EDGES_PER_SENSOR best-informed edges (and every tree edge) are plenty
            # for the graph's loops, and keep its cost per sensor rather than per pair
            keep = np.zeros(len(edge), dtype=bool)
            for end in (i, j):
                order = np.lexsort((-information, end))
                first = np.searchsorted(end[order], end[order])  # the group's first place in the order
                keep[order[np.arange(len(order)) - first < _GRAPH_EDGES_PER_SENSOR]] = True
            keep |= np.isin(edge, self._s.parent_edge[:n])
            i, j, edge, information = i[keep], j[keep], edge[keep], information[keep]
        fixed = {k: self._s.pose[k] for k in range(n) if self._s.fixed[k] and live[k]}
        if not fixed:
            return
        poses, reached, _, parent_edge = solve_pose_graph(
            n, i, j, self._e.rotation[edge], self._e.translation[edge], information, fixed
        )
        stale_ns = int(cfg.lost_after_s * _NS_PER_S)
        self._s.reached[:n] = reached
        fixed_now = self._s.fixed[:n] & live
        placed = live & ~fixed_now & reached
        lost_unreached = live & ~fixed_now & ~reached & np.isfinite(self._s.pose[:n, 0, 0]) & ~self._s.loaded[:n]
        # LOCKED when every edge on the tree path to the fixed set is locked: walk up all paths at once
        locked_edge = self._e.locked[edge]
        path_locked = np.ones(n, dtype=bool)
        node = np.where(placed, np.arange(n), -1)
        for _ in range(n):
            walking = (node >= 0) & ~self._s.fixed[np.maximum(node, 0)] & (parent_edge[np.maximum(node, 0)] >= 0)
            if not walking.any():
                break
            e = parent_edge[np.maximum(node, 0)]
            path_locked &= np.where(walking, locked_edge[np.maximum(e, 0)], True)
            other = np.where(j[np.maximum(e, 0)] == node, i[np.maximum(e, 0)], j[np.maximum(e, 0)])
            node = np.where(walking, other, -1)
        state = np.where(path_locked, _STATES.index(CalibrationState.LOCKED), _STATES.index(CalibrationState.CONVERGING))
        state = np.where(t - self._s.last_seen_ns[:n] > stale_ns, _STATES.index(CalibrationState.LOST), state)
        self._s.state[:n][fixed_now] = _STATES.index(CalibrationState.LOCKED)
        self._s.parent_edge[:n][fixed_now] = -1
        self._s.state[:n][lost_unreached] = _STATES.index(CalibrationState.LOST)
        self._s.pose[:n][placed] = poses[placed]
        self._s.loaded[:n][placed] = False
        self._s.parent_edge[:n][placed] = edge[parent_edge[placed]]
        self._s.state[:n][placed] = state[placed]
        self._version += 1

    # --- queries -------------------------------------------------------------------------------------------------
    def world_from_sensor(self, sensor_ids: Sequence[str]) -> FloatArray:
        """(S, 4, 4) world_from_sensor per sensor, NaN for a sensor without a pose."""
        return self._s.pose[self._rows_of(sensor_ids)]  # fancy indexing: a copy

    def take_moved(self) -> list[str]:
        """The sensors found moved since the last call, in order (for the caller's log), and forget them."""
        moved, self._moved = self._moved, []
        return moved

    def state(self, sensor_id: str) -> CalibrationState:
        return _STATES[self._s.state[self._require(sensor_id)]]

    def is_manual(self, sensor_id: str) -> bool:
        """The sensor's pose was set by hand (set()): it stays until reset."""
        return bool(self._s.manual[self._require(sensor_id)])

    @property
    def world_anchor(self) -> str | None:
        """The sensor whose pose currently holds the world frame fixed."""
        return None if self._anchor is None else self._ids[self._anchor]

    def report(self) -> list[SensorCalibration]:
        """Per registered sensor, in registration order. Cached until a pose, state or edge changes; the
        entries' world_from_sensor arrays are read-only (copy to modify)."""
        cached = self._report_cache
        if cached is not None and cached[0] == self._version:
            return list(cached[1])
        # Every per-sensor number read as Python values in one go, and the poses copied in one block (each
        # entry's pose a read-only view of it): a report of 32 sensors is a few numpy calls, not a few hundred.
        s, edges = self._s, self._e
        n = len(self._ids)
        poses = s.pose[:n].copy()
        poses.setflags(write=False)
        parent = s.parent_edge[:n].tolist()
        fixed, manual, loaded, state = (s.fixed[:n].tolist(), s.manual[:n].tolist(), s.loaded[:n].tolist(),
                                        s.state[:n].tolist())  # fmt: skip
        present = [k for k, sensor_id in enumerate(self._ids) if sensor_id]
        placing = [parent[k] for k in present]  # the edge that places each sensor, -1 for none
        # A fixed sensor (the anchor, or one posed by hand) is placed by no edge: it reports its best edge, the
        # one with the most frames among those with an estimate (the first such, in the order of the others),
        # all of them found in one (fixed sensors, sensors) table of pair rows.
        fixed_at = [i for i, k in enumerate(present) if placing[i] < 0 and fixed[k]]
        if fixed_at and n > 1:
            mine = np.array([present[i] for i in fixed_at], dtype=np.intp)[:, None]
            other = np.arange(n)[None, :]
            valid = other != mine
            rows = np.where(valid, self._pair_rows(np.minimum(mine, other), np.maximum(mine, other), self._capacity), 0)
            has = edges.has[rows] & valid
            best = np.argmax(np.where(has, edges.frames[rows], -1), axis=1)
            best_row = np.where(has.any(axis=1), rows[np.arange(len(mine)), best], -1).tolist()
            for i, e in zip(fixed_at, best_row, strict=True):
                placing[i] = e
        at = np.maximum(np.array(placing, dtype=np.intp), 0) if len(edges.residual_mm) else np.zeros(0, np.intp)
        residual, joints, frames = edges.residual_mm[at].tolist(), edges.joints[at].tolist(), edges.frames[at].tolist()
        if not len(at):  # a single sensor: no edge places it
            residual, joints, frames = [math.nan] * len(present), [0] * len(present), [0] * len(present)
        out = []
        for i, (k, e) in enumerate(zip(present, placing, strict=True)):
            method = "manual" if manual[k] else "loaded" if loaded[k] else self.method
            out.append(
                SensorCalibration(
                    sensor_id=self._ids[k],
                    state=_STATES[state[k]],
                    world_from_sensor=poses[k],
                    residual_mm=float(residual[i]) if e >= 0 else math.nan,
                    joints_used=int(joints[i]) if e >= 0 else 0,
                    frames_used=int(frames[i]) if e >= 0 else 0,
                    method=method,
                )
            )
        self._report_cache = (self._version, out)
        return list(out)

    # --- by hand, reset, persistence ---------------------------------------------------------------------------
    def reset(self, sensor_id: str | None = None) -> None:
        """Forget one sensor's calibration (it re-converges from new data), or everything (a new world frame)."""
        if sensor_id is None:
            for k in range(len(self._ids)):
                if self._ids[k]:
                    self._clear_sensor(k)
            self._anchor = None
            return
        k = self._require(sensor_id)
        self._clear_sensor(k)
        if self._anchor == k:
            self._anchor = None

    def set(self, sensor_id: str, world_from_sensor: npt.ArrayLike) -> None:
        """Set a sensor's pose by hand: it is held fixed (like the anchor) until reset."""
        k = self._require(sensor_id)
        pose = _check_pose(world_from_sensor, f"world_from_sensor for {sensor_id!r}")
        self._s.pose[k] = pose
        self._s.fixed[k] = True
        self._s.manual[k] = True
        self._s.loaded[k] = False
        self._s.state[k] = _STATES.index(CalibrationState.LOCKED)
        self._graph_dirty = True
        self._version += 1
        if self._anchor is None:
            self._anchor = k

    def document(self) -> dict[str, Any]:
        """The calibration as the JSON document save() writes and restore() reads."""
        sensors: dict[str, Any] = {}
        for item in self.report():
            pose = item.world_from_sensor
            sensors[item.sensor_id] = {
                "state": item.state.value,
                "world_from_sensor": pose.tolist() if np.all(np.isfinite(pose)) else None,
                "residual_mm": None if math.isnan(item.residual_mm) else round(item.residual_mm, 3),
                "joints_used": item.joints_used,
                "frames_used": item.frames_used,
                "method": item.method,
                "tilt_deg": self._tilt.get(item.sensor_id),
            }
        return {
            "version": SAVE_VERSION,
            "method": self.method,
            "world_anchor": self.world_anchor,
            "sensors": sensors,
        }

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the calibration as JSON (document()), atomically (a temporary file in the same folder, then
        os.replace)."""
        target = Path(path)
        document = self.document()
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, temporary = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as handle:
                json.dump(document, handle, indent=1)
                handle.flush()
                os.fsync(handle.fileno())
            os.replace(temporary, target)
        except BaseException:
            Path(temporary).unlink(missing_ok=True)
            raise

    def load(self, path: str | os.PathLike[str]) -> None:
        """Read a saved calibration: its sensors are registered with their poses, the world anchor is held fixed,
        and everything is re-estimated from new data as it arrives. Raises CalibrationError naming the problem."""
        source = Path(path)
        try:
            document = json.loads(source.read_text(encoding="utf-8"))
        except (OSError, ValueError, RecursionError) as error:  # (ValueError: bad JSON, bad UTF-8)
            raise CalibrationError(f"{source}: cannot read calibration: {error}") from error
        self.restore(document, str(source))

    def restore(self, document: Any, source: str = "calibration") -> None:
        """load() from a document already read (document()'s form), e.g. a recording's snapshot of one."""
        if not isinstance(document, dict) or document.get("version") != SAVE_VERSION:
            raise CalibrationError(f"{source}: not a version {SAVE_VERSION} calibration file")
        sensors = document.get("sensors")
        if not isinstance(sensors, dict):
            raise CalibrationError(f"{source}: 'sensors' must be an object")
        parsed: dict[str, tuple[FloatArray | None, CalibrationState, Any]] = {}
        for sensor_id, entry in sensors.items():
            try:
                pose = None if entry["world_from_sensor"] is None else _saved_pose(entry["world_from_sensor"])
                state = CalibrationState(entry["state"])
                tilt = entry.get("tilt_deg")
                tilt = None if tilt is None else (float(tilt[0]), float(tilt[1]))
                if tilt is not None and not (abs(tilt[0]) <= MAX_TILT_DEG[0] and abs(tilt[1]) <= MAX_TILT_DEG[1]):
                    raise ValueError(f"tilt_deg {tilt} is not a (pitch, roll) within +-{MAX_TILT_DEG} deg")
            except (KeyError, TypeError, ValueError, IndexError, OverflowError) as error:
                raise CalibrationError(f"{source}: sensor {sensor_id!r}: bad entry ({error})") from error
            parsed[str(sensor_id)] = (pose, state, tilt)
        anchor = document.get("world_anchor")
        if anchor is not None and not isinstance(anchor, str):
            raise CalibrationError(f"{source}: 'world_anchor' must be a sensor id or null, got {anchor!r}")
        for sensor_id, (pose, state, tilt) in parsed.items():
            self.add_sensor(sensor_id, tilt)
            k = self._index[sensor_id]
            self._clear_sensor(k)
            if pose is not None:
                self._s.pose[k] = pose
                self._s.loaded[k] = True
                self._s.state[k] = _STATES.index(
                    CalibrationState.LOCKED if state == CalibrationState.LOCKED else CalibrationState.CONVERGING
                )
        self._anchor = None
        self._version += 1
        if anchor in self._index and parsed.get(anchor, (None,))[0] is not None:
            self._anchor = self._index[anchor]
            self._s.fixed[self._anchor] = True


_STATES = tuple(CalibrationState)
#: with many sensors (past max_pairs_per_store pairs) the pose graph takes each sensor's this many best edges
_GRAPH_EDGES_PER_SENSOR = 8
_EYE3 = np.eye(3)
_EYE3.setflags(write=False)


#: how far from a rotation a pose typed or printed by hand (a few decimals) may be: it is taken as the nearest one
#: (the engine's own check, _check_pose, wants 1e-6)
HAND_ROTATION_TOLERANCE = 1e-3


def nearest_pose(pose: FloatArray) -> FloatArray:
    """A (4, 4) pose with its rotation part replaced by the nearest rotation (posegraph.project_to_rotation)."""
    out = np.array(pose, dtype=np.float64)
    out[:3, :3] = project_to_rotation(out[:3, :3])
    return out


def _saved_pose(value: Any) -> FloatArray:
    """A pose from a calibration file: a rotation part within HAND_ROTATION_TOLERANCE of one (a file edited by
    hand) becomes the nearest rotation, then the engine's own check (_check_pose)."""
    pose = np.array(value, dtype=np.float64)
    if pose.shape == (4, 4) and np.all(np.isfinite(pose)):
        rotation = pose[:3, :3]
        if np.allclose(rotation @ rotation.T, np.eye(3), atol=HAND_ROTATION_TOLERANCE) and np.linalg.det(rotation) > 0:
            pose = nearest_pose(pose)
    return _check_pose(pose, "world_from_sensor")


def _check_pose(value: npt.ArrayLike, what: str) -> FloatArray:
    pose = np.asarray(value, dtype=np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise ValueError(f"{what}: must be a finite 4x4 matrix, got shape {pose.shape}")
    rotation = pose[:3, :3]
    if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6) or np.linalg.det(rotation) < 0:
        raise ValueError(f"{what}: the upper-left 3x3 is not a rotation")
    if not np.allclose(pose[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError(f"{what}: the last row must be 0 0 0 1")
    return pose
