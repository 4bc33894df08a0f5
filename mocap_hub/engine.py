"""The fusion engine: from every sensor's frames to fused persons, once per output tick (issue 7).

Pure numpy and the hub's science modules; no sockets, no asyncio, no clock reads of its own (the caller passes
hub times, and `now_ns` is injected), so the same engine runs live (mocap_hub.service), offline (mocap_hub.offline)
and in tests. Per tick, with S sensors, N sensor bodies and P persons:

1. alignment (mocap_hub.alignment): each sensor's frames around the tick, mapped to hub time by the sensor's
   ClockModel, rebuilt as uniform skeletons with each person's estimated bone lengths, interpolated to the tick;
2. persons (mocap_hub.persons): every sensor body assigned to a fused person (Hungarian on root distance after
   calibration, by size before);
3. flip repair (mocap_hub.flip): mirrored views found against each person's last fused skeleton and swapped back;
4. ranking (mocap_hub.ranking): alpha/beta of every view, Table 1 ranks, the lead token per person, the
   reference sensor (switching when the actor turns away from it);
5. calibration (mocap_hub.calibration.RuntimeCalibrator.update) with the matched, repaired skeletons, after the
   tick's output (`finish_tick`: the tick's own output does not depend on it);
6. merge (mocap_hub.merge): `weighted` or `table`, over (P, S, 20) at once, optionally within the locality window
   of the lead sensor; the fused skeleton rebuilt with the person's bone lengths;
7. smoothing (shared.filters.OneEuroFilter), optional.

Stage costs are measured every tick and reported by `stats()`.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from mocap_hub.alignment import AlignedBodies, CaptureDejitter, FrameAligner
from mocap_hub.calibration import CalibrationState, RuntimeCalibrator, SensorCalibration, level_from_tilt
from mocap_hub.clock import ClockModel
from mocap_hub.flip import (
    MOTION_WINDOW_S,
    FeetPrior,
    FlipRepair,
    MotionPrior,
    consensus_forward,
    facing_angles_deg,
    forward_direction,
    forward_directions_upper_lower,
)
from mocap_hub.merge import (
    MergeResult,
    agreement_update,
    impose_bone_lengths,
    merge_table,
    merge_weighted,
    settle_steps,
    settle_unseen_joints,
    tracked_variance_weight,
)
from mocap_hub.persons import MIRROR_BONE, Person, PersonTracker
from mocap_hub.ranking import ReferenceSelector, lead_sensors, locality_mask, locality_order, ranks
from shared import protocol
from shared.errors import CalibrationError, ClockError
from shared.filters import OneEuroFilter
from shared.kinematics import default_bone_lengths
from shared.topology import (
    N_BONES,
    N_UNIFORM_JOINTS,
    ROOT,
    UNIFORM,
    JointStatus,
)

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

#: the stages timed in every tick (stats()["stage_cost"]): CPU time of the calling thread, which a busy machine
#: inflates far less than wall time; "output" updates the persons' state (velocity, bone-length estimate) and
#: builds the FusedPerson and SensorView records; "total" is the whole tick. The thread's CPU clock is read at
#: the tick's start and end only (a system call here, 2-20 us each, where the wall clock is 0.3 us): each stage
#: is its share of the tick's wall time times the tick's CPU time
STAGES = ("alignment", "persons", "flip_repair", "ranking", "calibration", "merge", "smoothing", "output", "total")
MERGE_MODES = ("weighted", "table")
_STAGE_HISTORY = 1024
_SAVE_INTERVAL_NS = 10_000_000_000
_LATENCY_HISTORY = 512
#: the calibration report (states, residuals) is refreshed this often; poses are read every tick
_REPORT_EVERY_TICKS = 5
#: The output smoothing's One Euro filter (EngineConfig.smoothing): a still joint low-passed at 1 Hz, the cutoff
#: rising 8 Hz per m/s of the joint's speed (a hand at 1 m/s at 9 Hz). shared.filters' earlier default (0.8 Hz per
#: m/s) lagged a moving limb by several centimetres: smoothing made the typical preset's fused MPJPE worse (arc3 turntable
#: 45.8 -> 53.5 mm, walk 53.5 -> 62.9; ring4 41.1 -> 52.2), where with these it is better in each of 13 typical
#: runs (arc3 turntable 45.8 -> 43.5, walk 53.5 -> 51.0, pair30 60.3 -> 56.9, ring4 two_people 37.8 -> 37.5) and
#: the jitter half (arc3 40.5 -> 21.9 m/s^2). Its lag still costs exact data: the ideal preset 0.9 -> 13 mm.
SMOOTHING_MIN_CUTOFF_HZ = 1.0
SMOOTHING_BETA = 8.0
#: the render delay before any frame latency is measured: frames typically travel 50-100 ms
_INITIAL_RENDER_DELAY_NS = 120_000_000
#: health of a sensor's calibration by state, scaled down further by its residual (see _sensor_health)
_STATE_HEALTH = {
    CalibrationState.UNCALIBRATED: 0.0,
    CalibrationState.CONVERGING: 0.3,
    CalibrationState.LOCKED: 1.0,
    CalibrationState.LOST: 0.2,
}
_RESIDUAL_SCALE_MM = 150.0
#: calibration states a sensor must be in to take over as the reference
_USABLE_REFERENCE = (CalibrationState.LOCKED,)
#: calibration states with a pose worth checking against the others
_POSED = (CalibrationState.LOCKED, CalibrationState.CONVERGING)
#: ticks with bodies watched before the first reference is chosen
_REFERENCE_SETTLE_TICKS = 15
#: how much of each body's root history from before the first persons are born is kept (MotionPrior's window)
_PREBIRTH_WINDOW_NS = int(MOTION_WINDOW_S * 1e9)
#: an uncalibrated sensor's view feeds the calibration when its |alpha| is at least the limit (it admits to
#: facing away, so it is not mirrored), or when below it, only when its jitter is within this ratio of the
#: reference's (see _calibration_weights). The limit is side-on: a mirrored back view claims to face its sensor
#: (|alpha| well below 90), so side views up to 90 deg add no mirrored data, and they are what calibrates a sensor
#: the actor turns away from first (70 deg held arc3's k1 back to 9-10 s under the ideal preset)
_UNCALIBRATED_JITTER_RATIO = 1.7
#: ... and beside the reference's view of the back (swapped back by flip repair), one that jitters more than
#: this ratio of it is of the back too (SENSORS.md, typical: 20 mm face-on, 30 at 45 deg, 50 mirrored)
_UNCALIBRATED_FRONT_OF_BACK_RATIO = 0.7
_UNCALIBRATED_MAX_ALPHA_DEG = 90.0
_UNCALIBRATED_UNTRACKED_MARGIN = 0.1
#: ... and, when it claims to face its sensor (|alpha| below this), an untracked share within the margin of the
#: reference's: a view of the back claims to face its sensor and infers more joints than a view of the front
_UNCALIBRATED_FACE_ON_DEG = 30.0
_QUALITY_SETTLE_TICKS = 8
#: two sensors whose calibrated positions are closer than this cannot both be right (see _reject_colliding_poses)
_COLLISION_M = 0.6
_COLLISION_BLOCK_NS = 3_000_000_000
#: prepare() rebuilds frames once a PREPARE_SHARE-th of the sensors have a new one waiting: with frames handled
#: in small batches (32 sensors x 30 Hz: a handful of frames a batch), one rebuild a batch cost the ingest more
#: than it took out of the tick
PREPARE_SHARE = 4
_NO_STATUS = np.zeros(N_UNIFORM_JOINTS, dtype=np.int8)  # (UNKNOWN)
_TRACKED_STATUS = np.int8(JointStatus.TRACKED)
#: the pose watchdog (see _watch_poses): averaging rate per tick, ticks before judging, limits
_WATCH_EVERY_TICKS = 3
_WATCH_RATE = _WATCH_EVERY_TICKS / 30.0
_WATCH_TICKS = 30 // _WATCH_EVERY_TICKS
_WATCH_RESIDUAL_M = 0.2
#: ... unless the other watched sensors sit nearly as far off (trackers noisier than SENSORS.md's typical): then the
#: limit is this many times their median, up to _WATCH_RESIDUAL_CAP_M (below the 0.3 m that each joint's offset is
#: capped at, which is the most an average can reach: a pose wrong enough still fails it). Set when the watch
#: averaged joint distances, whose noise put honest harsh side views at 0.18-0.26 m; its offsets average the noise
#: out, so this rarely matters now.
_WATCH_RELATIVE = 1.5
_WATCH_RESIDUAL_CAP_M = 0.27
_WATCH_MATCHED = 0.4
_ONES3 = np.ones(3)
#: the times (ns, either clock) and body ids the engine takes: its clock mapping and alignment keep them in int64,
#: with room for offsets and the alignment's key (id + 1)
_TIME_LIMIT_NS = 2**62
_MAX_BODY_ID = 2**63 - 2


@dataclass(frozen=True)
class EngineConfig:
    """The fusion engine's settings (each documented once, here).

    output_rate_hz: ticks per second of the output. deadline_s: a frame serves a tick only if its capture time is
    within this of the tick's time (default one output period). calibration_method: "robust" or "paper"
    (mocap_hub.calibration). merge_mode: "weighted" (default) or "table" (the paper's Table 2). flip_repair: find
    and swap back mirrored views. smoothing: One Euro smoothing of the fused joints (SMOOTHING_MIN_CUTOFF_HZ, SMOOTHING_BETA).
    potential_references: sensor ids that may serve as the reference (empty: every sensor). switch_angle_deg: the
    reference switches when the actor turns more than this from it. locality_k: merge only sensors within k
    places of the lead sensor in the locality order (None: all). calibration_path: a JSON file the calibration is
    loaded from at start and saved to (atomically) as it changes.
    rebuild_fused: rebuild the fused skeleton with the person's estimated bone lengths (section 4.4).
    views_own_lengths: rebuild each sensor's view with the bone lengths its packet carries (its own joints back)
    and impose the person's lengths once, on the fused skeleton; False: every view rebuilt with the person's
    lengths (section 4.4), which walks each view's length errors out to its hands and feet before the merge.
    ray_bias_mm: the trackers place each joint this far in front of its true centre, toward the sensor along the
    joint's viewing ray (a joint is found from the visible surface pushed back by a learned offset, SENSORS.md);
    every view's joints are moved back by it as they are rebuilt, before anything else sees them. Two sensors on
    opposite sides then agree instead of disagreeing by twice this, and the fused skeleton is not pulled toward
    the reference. 0 (the engine's default, for inputs that are not a tracker's) turns it off; the hub's default
    (mocap_hub.config.HubConfig) is 20 mm, the simulator's typical preset.
    buffer_frames: frames kept per sensor for alignment. max_bodies: bodies per sensor frame used.
    dejitter: de-jitter capture stamps against the sensor's frame rate before mapping them to hub time.
    render_delay_s: a tick at hub time t fuses the skeletons captured at t - render_delay_s, so that frames have
    arrived (they travel 50-100 ms) and the frames on both sides of that time can be interpolated. None
    (default): adaptive, the 95th percentile of recent frame latencies (hub receive minus capture, on the hub
    clock) plus one frame period.
    """

    output_rate_hz: float = 30.0
    deadline_s: float = 1.0 / 30.0
    calibration_method: str = "robust"
    merge_mode: str = "weighted"
    flip_repair: bool = True
    smoothing: bool = False
    potential_references: tuple[str, ...] = ()
    switch_angle_deg: float = 60.0
    locality_k: int | None = None
    calibration_path: str | None = None
    rebuild_fused: bool = True
    views_own_lengths: bool = True
    ray_bias_mm: float = 0.0
    buffer_frames: int = 8
    max_bodies: int = 6
    dejitter: bool = True
    render_delay_s: float | None = None

    def __post_init__(self) -> None:
        if not (1 <= self.output_rate_hz <= 1000):  # (below 1 Hz a tick's deadline outgrows the buffers)
            raise ValueError(f"output_rate_hz must be in [1, 1000] Hz, got {self.output_rate_hz}")
        if not (0 < self.deadline_s <= 10):
            raise ValueError(f"deadline_s must be in (0, 10], got {self.deadline_s}")
        if self.calibration_method not in ("robust", "paper"):
            raise ValueError(f"calibration_method must be 'robust' or 'paper', got {self.calibration_method!r}")
        if self.merge_mode not in MERGE_MODES:
            raise ValueError(f"merge_mode must be one of {MERGE_MODES}, got {self.merge_mode!r}")
        if not (0 < self.switch_angle_deg <= 180):
            raise ValueError(f"switch_angle_deg must be in (0, 180], got {self.switch_angle_deg}")
        if self.render_delay_s is not None and not (0 <= self.render_delay_s <= 5):
            raise ValueError(f"render_delay_s must be in [0, 5] or None, got {self.render_delay_s}")
        if not (0 <= self.ray_bias_mm <= 200):  # (also refuses NaN)
            raise ValueError(f"ray_bias_mm must be in [0, 200] mm, got {self.ray_bias_mm}")
        if self.locality_k is not None and self.locality_k < 0:
            raise ValueError(f"locality_k must be >= 0 or None, got {self.locality_k}")
        object.__setattr__(self, "potential_references", tuple(self.potential_references))


# FusedPerson and SensorView are read-only by convention rather than frozen: the tick builds one per person and
# per sensor, and a frozen dataclass costs eight times as much to construct (1.8 against 0.23 us here).
@dataclass(eq=False, slots=True)
class FusedPerson:
    """One fused person at one tick (read-only).

    joints_m: (20, 3) world frame, metres (NaN where no sensor has the joint); status: (20,) int8 JointStatus;
    confidence: (20,) in [0, 1]; sources: (20, S) bool over FusedTick.sensors; bone_length_m: (19,) the person's
    estimated bone lengths.
    """

    person_id: int
    joints_m: FloatArray
    status: npt.NDArray[np.int8]
    confidence: FloatArray
    sources: npt.NDArray[np.bool_]
    lead_sensor: str | None
    reference_sensor: str | None
    bone_length_m: FloatArray


@dataclass(eq=False, slots=True)
class SensorView:
    """One sensor at one tick (read-only). alpha/beta/ranks are its view of the first person it sees (NaN / 4 when none).

    joints_world_m: (B, 20, 3) its uniform skeletons (flip-repaired) in the world frame (NaN when uncalibrated);
    person_of_body: (B,) the person id of each body, -1 for none. body_ids: (B,) the sensor's own body ids.
    mirrored: any of its bodies was found mirrored this tick.
    """

    sensor_id: str
    alpha_deg: float
    beta_deg: float
    rank_upper: int
    rank_lower: int
    lead: bool
    reference: bool
    mirrored: bool
    calibration: SensorCalibration
    joints_world_m: FloatArray
    person_of_body: npt.NDArray[np.intp]
    body_ids: npt.NDArray[np.intp] = dataclasses.field(default_factory=lambda: np.zeros(0, dtype=np.intp))


@dataclass(frozen=True, eq=False)
class FusedTick:
    """Everything fused at one output tick. t_tick_ns: when the tick ran (hub clock); t_sample_ns: the capture
    time (hub clock) the skeletons show, t_tick_ns minus the render delay."""

    t_tick_ns: int
    persons: tuple[FusedPerson, ...]
    sensors: tuple[SensorView, ...]
    t_sample_ns: int = -1

    def __post_init__(self) -> None:
        if self.t_sample_ns == -1:
            object.__setattr__(self, "t_sample_ns", self.t_tick_ns)


@dataclass
class _Sensor:
    hello: protocol.Hello
    clock: ClockModel
    dejitter: CaptureDejitter
    frames: int = 0
    lost: bool = False


def _wrap_deg(angle_deg: FloatArray) -> FloatArray:
    """Angles to (-180, 180]."""
    return 180.0 - np.mod(180.0 - angle_deg, 360.0)


def _keep_aside(path: Path) -> Path:
    """Rename an unreadable file to PATH.unreadable-<UTC time> (the first free such name); returns the new name.
    When it cannot be renamed, the calibration is not saved over it either (see _maybe_save)."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    for n in range(100):
        aside = path.with_name(f"{path.name}.unreadable-{stamp}" + (f"-{n}" if n else ""))
        if not aside.exists():
            try:
                os.replace(path, aside)
            except OSError as error:
                log.warning("could not keep %s aside: %s", path, error)
                return path
            return aside
    return path


def _apply(transforms: FloatArray, points: FloatArray) -> FloatArray:
    """transforms (N, 4, 4) applied to points (N, J, 3)."""
    # A batched matmul: about ten times cheaper than the equivalent einsum at 128 bodies (same sums).
    return points @ np.swapaxes(transforms[:, :3, :3], 1, 2) + transforms[:, None, :3, 3]


class FusionEngine:
    """Sensors in, fused persons out (see the module docstring). Not thread-safe: one owner calls it."""

    def __init__(self, config: EngineConfig | None = None, now_ns: Callable[[], int] = time.monotonic_ns) -> None:
        self._config = config or EngineConfig()
        self._now_ns = now_ns
        self._sensors: dict[str, _Sensor] = {}
        self._aligner = FrameAligner(
            self._config.buffer_frames,
            self._config.max_bodies,
            round(self._config.deadline_s * 1e9),
            own_lengths=self._config.views_own_lengths,
            ray_bias_m=self._config.ray_bias_mm / 1000.0,
        )
        self._calibrator = RuntimeCalibrator(method=self._config.calibration_method)
        self._selector = ReferenceSelector(self._config.potential_references, self._config.switch_angle_deg)
        self._tracker = PersonTracker()
        self._flip = FlipRepair()
        self._motion = MotionPrior()
        self._feet = FeetPrior()
        self._fused_status: dict[int, npt.NDArray[np.int8]] = {}  # person id -> (20,) its last output's statuses
        self._first_alphas: list[FloatArray] = []
        self._first_joints: dict[tuple[str, int], FloatArray] = {}  # (sensor, body id) -> its last joints
        # (sensor, body id) -> its roots (sensor frame) while the first reference is chosen, (t_ns, xyz) a tick;
        # then the chosen reference's by body id, until its first persons' walking starts from them
        self._first_roots: dict[tuple[str, int], list[tuple[int, FloatArray]]] = {}
        self._prebirth_roots: dict[int, list[tuple[int, FloatArray]]] = {}
        self._blocked_until: dict[str, int] = {}
        self._watch_state = np.zeros((0, 3))
        self._watch_offset = np.zeros((0, N_UNIFORM_JOINTS, 3))
        self._report_cache: dict[str, SensorCalibration] | None = None
        #: (report, its sorted (sensor, state) pairs) for _maybe_save
        self._report_summary: tuple[dict[str, SensorCalibration], tuple[tuple[str, str], ...]] | None = None
        self._report_tick = 0
        self.rejected_calibrations = 0
        self._quality: dict[tuple[str, int], tuple[FloatArray, float, float, int]] = {}
        self._smoothers: dict[int, OneEuroFilter] = {}
        # person id -> (20,) hub time (ns) since when each of its joints has had no view (NaN: it has one); only
        # persons with such a joint (_settle_unseen)
        self._unseen_since: dict[int, FloatArray] = {}
        self._settle_t_ns: int | None = None  # the tick time of the last _settle_unseen
        # each person's (S,) agreement over sensor slots: the person ids and their rows, one (P, S) array, so the
        # grid is the array itself while the persons stay the same
        self._agreement: tuple[tuple[int, ...], FloatArray] = ((), np.ones((0, 0)))
        # what the tick reads from the calibration report, worked out when the report is refreshed: the report,
        # the sensor ids, (S,) posed (state not UNCALIBRATED), health by state and residual, usable as reference
        self._report_derived: tuple[object, list[str], npt.NDArray[np.bool_], FloatArray, npt.NDArray[np.bool_]] | None
        self._report_derived = None
        # _sensor_views' sort of the views, kept while the same bodies have the same persons: (signature, order,
        # per-sensor starts, each sensor's first row, whether the order is the identity)
        self._views_order: tuple[tuple[int, bytes, bytes], npt.NDArray[np.intp], list[int], npt.NDArray[np.intp], bool] | None
        self._views_order = None
        self._uncalibrated: dict[str, SensorCalibration] = {}
        # _sensor_views' report entry per sensor: (the report, the sensor ids, the entries)
        self._views_calibrations: tuple[object, list[str], list[SensorCalibration]] | None = None
        self._default_bones = default_bone_lengths()
        # per tick: each stage's wall time, the tick's CPU time ("total"), the tick's wall time, then the CPU time
        # up to its output (without the learning that finish_tick runs)
        self._stage_ns = np.zeros((_STAGE_HISTORY, len(STAGES) + 2), dtype=np.int64)
        self._learn: Callable[[], None] | None = None
        self._builds_held = False  # see hold_builds
        self._ticks = 0
        self._frames = 0
        self._unknown_frames = 0
        self._last_saved_ns: int | None = None
        self._saved_report: tuple[tuple[str, str], ...] = ()
        self._place: npt.NDArray[np.intp] = np.zeros(0, dtype=np.intp)
        self._place_tick = -1
        self._latency_ns = np.zeros(_LATENCY_HISTORY, dtype=np.int64)
        self._latency_count = 0
        self._render_delay_ns = _INITIAL_RENDER_DELAY_NS
        self.last_aligned: AlignedBodies | None = None  # the last tick's, for diagnostics and evaluation
        #: the calibration file could not be read nor kept aside: it is not saved over (the user's to look at)
        self._save_blocked = False
        if self._config.calibration_path and Path(self._config.calibration_path).is_file():
            try:
                self._calibrator.load(self._config.calibration_path)
                log.info("calibration loaded from %s", self._config.calibration_path)
            except CalibrationError as error:
                # The first save would write over it, and a file that one bad entry spoils still holds the
                # user's other poses: it is kept aside, under a name that says why.
                kept = _keep_aside(Path(self._config.calibration_path))
                self._save_blocked = kept == Path(self._config.calibration_path)
                log.warning("calibration not loaded: %s; the file is kept as %s, and a new one is saved as the "
                            "sensors calibrate", error, kept)  # fmt: skip

    # --- configuration -----------------------------------------------------------------------------------------
    @property
    def config(self) -> EngineConfig:
        return self._config

    def configure(self, **changes: object) -> EngineConfig:
        """Change settings while running; ValueError for an unknown setting or a bad value."""
        self.finish_tick()
        known = {f.name for f in dataclasses.fields(EngineConfig)}
        unknown = sorted(set(changes) - known)
        if unknown:
            raise ValueError(f"unknown engine settings {unknown}; known: {sorted(known)}")
        new = dataclasses.replace(self._config, **changes)  # type: ignore[arg-type]
        old, self._config = self._config, new
        if new.deadline_s != old.deadline_s:
            self._aligner.deadline_ns = round(new.deadline_s * 1e9)
        self._aligner.own_lengths = new.views_own_lengths  # frames rebuilt from now on
        self._aligner.ray_bias_m = new.ray_bias_mm / 1000.0
        if new.calibration_method != old.calibration_method:
            self._calibrator.method = new.calibration_method
        if new.potential_references != old.potential_references or new.switch_angle_deg != old.switch_angle_deg:
            self._selector.potential_references = new.potential_references
            self._selector.switch_angle_deg = new.switch_angle_deg
        if not new.smoothing:
            self._smoothers.clear()
        return new

    def set_potential_references(self, sensor_ids: Sequence[str]) -> None:
        self.configure(potential_references=tuple(sensor_ids))

    # --- sensors and input -------------------------------------------------------------------------------------
    def add_sensor(self, hello: protocol.Hello) -> None:
        """Register a sensor from its HELLO (again on a repeated HELLO: the clock restarts, calibration stays)."""
        self.finish_tick()
        existing = self._sensors.get(hello.sensor_id)
        if existing is not None:
            existing.hello = hello
            existing.lost = False
            existing.clock.reset()
            existing.dejitter = CaptureDejitter(hello.rate_hz)
            self._calibrator.add_sensor(hello.sensor_id, hello.tilt_deg)
            return
        self._sensors[hello.sensor_id] = _Sensor(hello, ClockModel(), CaptureDejitter(hello.rate_hz))
        self._aligner.add_sensor(hello.sensor_id)
        self._calibrator.add_sensor(hello.sensor_id, hello.tilt_deg)
        self._place_tick = -1
        self._report_cache = None

    def remove_sensor(self, sensor_id: str) -> None:
        self.finish_tick()
        if sensor_id not in self._sensors:
            return
        del self._sensors[sensor_id]
        self._aligner.remove_sensor(sensor_id)
        self._calibrator.remove_sensor(sensor_id)
        self._selector.forget(sensor_id)
        self._tracker.forget_sensor(sensor_id)
        self._flip.forget(lambda key: key[0] == sensor_id)
        self._place_tick = -1
        # Per-slot state: the aligner moved its last sensor into the freed slot.
        self._agreement = ((), np.ones((0, 0)))
        self._watch_state = np.zeros((0, 3))
        self._watch_offset = np.zeros((0, N_UNIFORM_JOINTS, 3))
        self._report_cache = None

    def mark_lost(self, sensor_id: str) -> None:
        """The sensor stopped talking: drop its buffered frames; it comes back with its next frame."""
        sensor = self._sensors.get(sensor_id)
        if sensor is None:
            return
        sensor.lost = True
        self._aligner.clear(sensor_id)
        self._flip.forget(lambda key: key[0] == sensor_id)

    def clock_sample(
        self, sensor_id: str, t_hub_send_ns: int, t_node_recv_ns: int, t_node_send_ns: int, t_hub_recv_ns: int
    ) -> None:
        sensor = self._require(sensor_id)
        times = (t_hub_send_ns, t_node_recv_ns, t_node_send_ns, t_hub_recv_ns)
        if not all(-_TIME_LIMIT_NS <= t <= _TIME_LIMIT_NS for t in times):
            raise ValueError(f"clock sample times must be within +-2**62 ns (146 years), got {times}")
        sensor.clock.add_ping(t_hub_send_ns, t_node_recv_ns, t_node_send_ns, t_hub_recv_ns)

    def push_frame(self, frame: protocol.Frame, t_hub_recv_ns: int) -> None:
        """A decoded frame received at t_hub_recv_ns. ValueError for a sensor without HELLO, and for times or body
        ids the engine's int64 arithmetic cannot hold (the wire allows any int64 time and uint64 id; nothing of
        the frame is kept then)."""
        sensor = self._require(frame.sensor_id)
        if not -_TIME_LIMIT_NS <= frame.t_capture_ns <= _TIME_LIMIT_NS:
            raise ValueError(f"capture time {frame.t_capture_ns} ns is beyond +-2**62 ns (146 years)")
        for body in frame.bodies:
            if body.body_id > _MAX_BODY_ID:
                raise ValueError(f"body id {body.body_id} is above {_MAX_BODY_ID} (the engine keeps ids as int64)")
        sensor.lost = False
        sensor.frames += 1
        self._frames += 1
        sensor.clock.add_arrival(frame.t_capture_ns, t_hub_recv_ns)
        t_node = sensor.dejitter(frame.t_capture_ns) if self._config.dejitter else frame.t_capture_ns
        try:
            t_hub = int(sensor.clock.hub_from_node(t_node))
        except ClockError:
            t_hub = int(t_hub_recv_ns)  # no clock sample yet: the frame is at least this old
        if frame.tilt_deg is not None and frame.tilt_deg != sensor.hello.tilt_deg:
            self.finish_tick()
            self._calibrator.set_tilt(frame.sensor_id, frame.tilt_deg)
        self._aligner.push(frame, t_hub)
        self._latency_ns[self._latency_count % _LATENCY_HISTORY] = int(t_hub_recv_ns) - t_hub
        self._latency_count += 1

    def prepare(self) -> None:
        """Do now what the next tick would do first for the frames pushed since the last one: the last tick's
        learning (finish_tick), then each sensor's newest frame rebuilt (FrameAligner.build_newest), with the
        lengths the tick would use. The hub's ingest calls it after each batch of frames, between ticks, so the
        tick finds its frames built; the results are the tick's own either way. While hold_builds() is in
        force, only the learning runs: the frames wait for build_ahead()."""
        self.finish_tick()
        if not self._builds_held:
            self._aligner.build_newest(self._bone_lengths_of, max(1, len(self._aligner.sensor_ids) // PREPARE_SHARE))

    def hold_builds(self) -> None:
        """Until build_ahead(), prepare() leaves the frames unbuilt. The live hub holds them from each tick until
        shortly before the next one and then builds them in one go: a rebuild's cost is mostly fixed (live, on
        cold caches, some 0.2 ms for one frame and 0.35 ms for 16 at 32 sensors), so one rebuild a tick costs
        less than one per batch of frames."""
        self._builds_held = True

    def build_ahead(self) -> int:
        """The last tick's learning if still due, then every sensor's newest frame not yet built, rebuilt now,
        whatever their number; prepare() builds again from here on. Returns how many frames were rebuilt."""
        self._builds_held = False
        self.finish_tick()
        return self._aligner.build_newest(self._bone_lengths_of, 1)

    def _require(self, sensor_id: str) -> _Sensor:
        sensor = self._sensors.get(sensor_id)
        if sensor is None:
            raise ValueError(f"unknown sensor {sensor_id!r} (no HELLO yet)")
        return sensor

    def hub_from_node(self, sensor_id: str, t_node_ns: int) -> int:
        """A node clock time of sensor_id on the hub's clock (ClockError before the first ping)."""
        return int(self._require(sensor_id).clock.hub_from_node(t_node_ns))

    # --- calibration -------------------------------------------------------------------------------------------
    def calibration(self) -> list[SensorCalibration]:
        self.finish_tick()
        return self._calibrator.report()

    def reset_calibration(self, sensor_id: str | None = None) -> None:
        self.finish_tick()
        self._calibrator.reset(sensor_id)
        self._report_cache = None

    def set_calibration(self, sensor_id: str, world_from_sensor: npt.ArrayLike) -> None:
        self.finish_tick()
        self._calibrator.set(sensor_id, world_from_sensor)
        self._report_cache = None

    def calibration_document(self) -> dict[str, Any]:
        """The calibration as the calibration file holds it (mocap_hub.calibration.RuntimeCalibrator.document)."""
        self.finish_tick()
        return self._calibrator.document()

    def restore_calibration(self, document: Any) -> None:
        """Start again from a calibration document, as from the file at start (CalibrationError if malformed)."""
        self.finish_tick()
        self._calibrator.restore(document, "a recorded calibration")
        self._report_cache = None

    @property
    def reference_sensor(self) -> str | None:
        return self._selector.reference

    @property
    def world_anchor(self) -> str | None:
        """The sensor whose frame is the world frame (the first reference; see mocap_hub.calibration)."""
        self.finish_tick()
        anchor = self._calibrator.world_anchor
        return anchor if anchor is not None else self._selector.reference

    def sensor_slots(self) -> list[str]:
        """Sensor ids in the order of AlignedBodies.sensor_index (and of FusedTick.sensors)."""
        return list(self._aligner.sensor_ids)

    @property
    def persons(self) -> PersonTracker:
        self.finish_tick()  # the pose watch may forget a sensor's bodies
        return self._tracker

    # --- the tick ----------------------------------------------------------------------------------------------
    def _bone_lengths_of(self, sensor_index: npt.NDArray[np.intp], body_id: npt.NDArray[np.intp]) -> FloatArray:
        ids = self._aligner.sensor_ids
        person_of = self._tracker.person_id_of
        persons = self._tracker.persons
        # One gather from a (1 + P, 19) table (row 0: the default lengths) rather than an array built of N rows.
        row_of = {p.person_id: k for k, p in enumerate(persons, start=1)}
        rows = [
            row_of.get(person_of(ids[s], b), 0) for s, b in zip(sensor_index.tolist(), body_id.tolist(), strict=True)
        ]
        if not rows:
            return np.zeros((0, N_BONES))
        table = np.array([self._default_bones, *(p.bone_length_m for p in persons)])
        return table[rows]

    def tick(self, t_tick_hub_ns: int | None = None) -> FusedTick:
        """Fuse everything at t_tick_hub_ns (hub clock; default now_ns()).

        The tick's learning (the calibration update, each sensor's agreement with the fused result, the checks
        of the sensors' poses) does not change this tick's output, so it is left for `finish_tick()`: the live
        hub runs it once the fused persons are on their way to the clients. The next tick, and every method that
        reads or changes what it updates, runs it first when the caller did not, so results are the same."""
        self.finish_tick()
        t_tick = int(self._now_ns() if t_tick_hub_ns is None else t_tick_hub_ns)
        cfg = self._config
        t = t_tick - self.render_delay_ns()
        clock = time.perf_counter_ns
        stage = np.zeros(len(STAGES) + 2, dtype=np.int64)
        cpu0 = time.thread_time_ns()
        t0 = clock()

        # 1. Alignment.
        aligned = self._aligner.align(t, self._bone_lengths_of)
        self.last_aligned = aligned
        sensor_ids = list(self._aligner.sensor_ids)
        n_sensors = len(sensor_ids)
        # (refreshed by the last tick's learning when due, unless a call since dropped it)
        report, posed, state_health, usable_reference = self._calibration_report(sensor_ids)
        world_from_sensor = self._calibrator.world_from_sensor(sensor_ids) if n_sensors else np.zeros((0, 4, 4))
        reference = self._selector.reference
        if reference not in self._sensors:
            reference = None
        if reference is None and aligned.n:
            reference = self._choose_first_reference(sensor_ids, aligned, t)
        ref_index = sensor_ids.index(reference) if reference is not None else -1
        # (a sum over the 16 entries is finite only when every entry is: one call cheaper than isfinite + all)
        calibrated = np.isfinite(world_from_sensor.reshape(n_sensors, 16).sum(axis=1))
        calibrated &= posed
        if ref_index >= 0 and not calibrated[ref_index]:
            # Before the calibrator has anchored the world, the world is the reference's (levelled) frame.
            tilt = self._sensors[sensor_ids[ref_index]].hello.tilt_deg
            world_from_sensor[ref_index] = level_from_tilt(tilt)
            calibrated[ref_index] = True
        health = state_health * calibrated
        if ref_index >= 0:
            health[ref_index] = max(health[ref_index], 1.0)
        t1 = clock()
        stage[0] = t1 - t0

        # 2. Persons.
        n = aligned.n
        s_of = aligned.sensor_index
        local = aligned.joints_m
        status = aligned.status
        if n:
            world = _apply(world_from_sensor[s_of], local)
            if not calibrated.all():
                world = np.where(calibrated[s_of][:, None, None], world, np.nan)
        else:
            world = np.full_like(local, np.nan)
        bones = aligned.bone_length_m
        size = np.where(np.isnan(bones), 0.0, bones).sum(axis=1)
        # Only the reference starts persons: a sensor with a wrong pose would start ghosts.
        may_create = np.zeros(n_sensors, dtype=bool)
        if ref_index >= 0:
            may_create[ref_index] = True
        person_index = self._tracker.associate(
            t, sensor_ids, s_of, aligned.body_id, world[:, ROOT] if n else np.zeros((0, 3)), size, calibrated,
            may_create, facing_deg=(aligned.alpha_deg, aligned.beta_deg),
        )  # fmt: skip
        persons = list(self._tracker.persons)
        n_persons = len(persons)
        displaced = self._tracker.displaced  # (views that left their person with their sensor's pose)
        t2 = clock()
        stage[1] = t2 - t1

        # Each person's skeleton predicted at this tick from the last fused one (constant velocity of the root).
        if n_persons:
            step = [p.velocity_mps * min(max((t - p.last_seen_ns) * 1e-9, 0.0), 0.5) for p in persons]
            predicted = np.array([p.fused_joints_m for p in persons]) + np.array(step)[:, None, :]
        else:
            predicted = np.zeros((0, N_UNIFORM_JOINTS, 3))
        prediction_swapped = np.zeros(n_persons, dtype=bool)  # (P,) swapped by a prior below
        if n_persons and cfg.flip_repair:
            # Views are judged against this prediction, which cannot correct itself when every view was swapped
            # the same wrong way (the actor started with their back to the sensors). People walk forwards: a
            # prediction walking backwards is mirrored, so it is swapped before the views are judged against it.
            person_keys = [p.person_id for p in persons]
            if self._prebirth_roots and ref_index >= 0:
                self._seed_walking(persons, person_index, aligned, ref_index, world_from_sensor[ref_index])
            # the statuses of each person's last output, none for a person no view is assigned to this tick
            viewed = np.bincount(person_index[person_index >= 0], minlength=n_persons) > 0
            statuses = np.array([self._fused_status.get(key, _NO_STATUS) if seen else _NO_STATUS
                                 for key, seen in zip(person_keys, viewed.tolist(), strict=True)])  # fmt: skip
            walking = self._motion.walking_direction(person_keys, t, predicted[:, ROOT])
            if not np.isnan(walking).all():  # nobody walking (the usual case): nobody walks backwards
                backwards = self._motion.backwards(forward_direction(predicted), walking)
                predicted = np.where(backwards[:, None, None], predicted[:, UNIFORM.mirror], predicted)
                statuses = np.where(backwards[:, None], statuses[:, UNIFORM.mirror], statuses)
                prediction_swapped = backwards
            self._motion.forget(person_keys)
            # And feet point forwards: a prediction whose feet point against the forward of its labels has them
            # swapped (a person first seen from behind, turned to the sensors). Its feet no sensor tracked are
            # where the engine put them, which FeetPrior must not read.
            turned = self._feet.backwards(person_keys, t, predicted, statuses == _TRACKED_STATUS)
            if turned.any():
                predicted = np.where(turned[:, None, None], predicted[:, UNIFORM.mirror], predicted)
                prediction_swapped = prediction_swapped ^ turned

        # Each person's facing angles to every sensor, from the prediction: upper (alpha) and lower (beta) body in
        # one pass, rows 0..P-1 and P..2P-1 (for flip repair's witnesses and for the ranking).
        facing: FloatArray | None = None
        if n_persons and n:
            root = predicted[:, ROOT]
            forward = forward_directions_upper_lower(predicted)
            facing = facing_angles_deg(forward, np.concatenate([root, root]), world_from_sensor[:, :3, 3])

        # 3. Flip repair (in the world frame, against each person's predicted skeleton).
        mirrored = np.zeros(n, dtype=bool)
        # The views placed in the world with a person (usually all of them: then no selection is copied).
        idx = np.flatnonzero((person_index >= 0) & calibrated[s_of])
        every_view = len(idx) == n
        if cfg.flip_repair and n:
            if len(idx):
                world_idx = world if every_view else world[idx]
                person_idx = person_index if every_view else person_index[idx]
                target = predicted.take(person_idx, axis=0)
                have_fused = np.asarray(np.isfinite(predicted).any(axis=(1, 2)), dtype=bool)  # per person: P checks
                hint = None if have_fused.all() else self._facing_hint(
                    world_idx, person_idx, s_of if every_view else s_of[idx], n_persons, n_sensors,
                    have_fused[person_idx], ref_index,
                )  # fmt: skip
                every_key = self._tracker.body_keys(sensor_ids, s_of, aligned.body_id)
                keys = every_key if every_view else [every_key[i] for i in idx.tolist()]
                witness = None if facing is None else facing[person_idx, s_of if every_view else s_of[idx]]
                mirrored[idx] = self._flip.decide(keys, world_idx, target, consensus_forward=hint, person=person_idx,
                                                  facing_deg=witness,
                                                  prediction_swapped=prediction_swapped[person_idx])  # fmt: skip
            if mirrored.any():
                local = np.where(mirrored[:, None, None], local[:, UNIFORM.mirror], local)
                world = np.where(mirrored[:, None, None], world[:, UNIFORM.mirror], world)
                status = np.where(mirrored[:, None], status[:, UNIFORM.mirror], status)
        t3 = clock()
        stage[2] = t3 - t2

        # 4. Ranking: alpha/beta of every view, ranks, the lead per person, the reference.
        # The node's angles, a view swapped back facing the other way (its body-plane normals reverse) ...
        if mirrored.any():
            alpha = np.where(mirrored, _wrap_deg(aligned.alpha_deg + 180.0), aligned.alpha_deg)
            beta = np.where(mirrored, _wrap_deg(aligned.beta_deg + 180.0), aligned.beta_deg)
        else:
            alpha, beta = aligned.alpha_deg.copy(), aligned.beta_deg.copy()
        # ... but once a person has a fused skeleton, the facing angles to every calibrated sensor come from it:
        # one skeleton seen by all, rather than each view's own noisy shoulder and hip triangles (a side view's
        # hidden shoulder is a guess, and a mirrored view always claims to face its sensor).
        if facing is not None:
            rows = slice(None) if every_view else idx
            p_rows, s_rows = person_index[rows], s_of[rows]
            a_f = facing[p_rows, s_rows]
            b_f = facing[p_rows + n_persons, s_rows]
            alpha[rows] = np.where(np.isnan(a_f), alpha[rows], a_f)
            beta[rows] = np.where(np.isnan(b_f), beta[rows], b_f)
        rank_upper, rank_lower = ranks(alpha, beta)
        # The views into (P, S) grids; one body per sensor and person (the assignment guarantees it), so one flat
        # index into the (P, S) cells. Every body matched (the usual case) needs no selection at all, and when
        # every cell is filled too (each sensor sees each person) the flat index is a permutation of the cells:
        # each grid is then one gather in cell order instead of a fill and a scatter.
        has = person_index >= 0
        matched_all = bool(has.all())
        pick: slice | npt.NDArray[np.bool_] = slice(None) if matched_all else has
        p_of = person_index[pick]
        s_has = s_of[pick]
        cell = p_of * n_sensors + s_has
        n_cells = n_persons * n_sensors
        dense = matched_all and n == n_cells
        in_cell_order = np.argsort(cell) if dense else cell

        def to_grid(values: npt.NDArray[Any], fill: float, index: npt.NDArray[np.intp] = cell,
                    order: npt.NDArray[np.intp] = in_cell_order) -> npt.NDArray[Any]:
            """(n_cells, ...) the matched views' values (N, ...) in their cells, `fill` in empty cells."""
            if dense:
                return values[order]
            out = np.full((n_cells, *values.shape[1:]), fill, dtype=values.dtype)
            out[index] = values[pick]
            return out

        grid_alpha = to_grid(alpha, np.nan).reshape(n_persons, n_sensors)
        grid_beta = to_grid(beta, np.nan).reshape(n_persons, n_sensors)
        grid_ru = to_grid(rank_upper, 4).reshape(n_persons, n_sensors)
        grid_rl = to_grid(rank_lower, 4).reshape(n_persons, n_sensors)
        if dense:
            observed = np.ones((n_persons, n_sensors), dtype=bool)
        else:
            observed_flat = np.zeros(n_cells, dtype=bool)
            observed_flat[cell] = True
            observed = observed_flat.reshape(n_persons, n_sensors)
        eligible = observed & (health[None, :] > 0)
        lead = lead_sensors(grid_ru, grid_rl, grid_alpha, eligible)
        if self._place_tick < 0 or self._ticks - self._place_tick >= int(cfg.output_rate_hz) or len(
            self._place
        ) != n_sensors:
            self._place = locality_order(world_from_sensor) if n_sensors else np.zeros(0, dtype=np.intp)
            self._place_tick = self._ticks
        if n_persons and n_sensors:
            primary = min(range(n_persons), key=lambda k: persons[k].person_id)
            usable = observed[primary] & usable_reference
            if ref_index >= 0:
                usable[ref_index] = True
            self._selector.update(sensor_ids, grid_alpha[primary], usable, int(lead[primary]), self._place)
            reference = self._selector.reference
        t4 = clock()
        stage[3] = t4 - t3

        # 5. Calibration: left for finish_tick (see learn() below); it reads this tick's arrays, changes none of
        # them, and the merge places the views with the poses this tick started with.

        # 6. Merge, over (P, S, 20) at once.
        results: MergeResult | None = None
        if n_persons:
            grid_world = to_grid(world, np.nan).reshape(n_persons, n_sensors, N_UNIFORM_JOINTS, 3)
            grid_status = to_grid(status, 0).reshape(n_persons, n_sensors, N_UNIFORM_JOINTS)
            lead_place = np.where(lead >= 0, self._place[np.maximum(lead, 0)], -1) if n_sensors else lead
            available = observed & (health[None, :] > 0) & locality_mask(self._place, lead_place, cfg.locality_k)
            if cfg.merge_mode == "table":
                grid_local_p = to_grid(local, np.nan).reshape(n_persons, n_sensors, N_UNIFORM_JOINTS, 3)
                results = merge_table(grid_world, grid_status, grid_ru, grid_rl, available, lead, grid_local_p)
            else:
                results = merge_weighted(grid_world, grid_status, grid_alpha, grid_beta, available, health,
                                         self._agreement_grid(persons, n_sensors))  # fmt: skip
            fused = results.joints_m
            fused_status = results.status
            # A joint no sensor has this tick (out of every view, or its only views not calibrated yet) is held
            # where the person's prediction puts it, status UNKNOWN and confidence 0, so the output stays whole.
            merged = np.isfinite(fused)
            fused = np.where(merged, fused, predicted)
            # ... and a limb no view has had for a while settles into its rest pose from its parent.
            unseen = ~merged[..., 0]
            if unseen.any() or self._unseen_since:
                fused = self._settle_unseen(t, persons, unseen, fused)
            else:
                self._settle_t_ns = t
            if cfg.rebuild_fused:
                fused = impose_bone_lengths(fused, np.array([p.bone_length_m for p in persons]))
        elif self._unseen_since:
            self._unseen_since.clear()  # nobody left
        t6 = clock()
        stage[5] = t6 - t4

        # 7. Smoothing (optional), then the persons' state and the outputs.
        smoothed: list[FloatArray] = []
        if results is not None:
            for k, person in enumerate(persons):
                joints_k = fused[k]
                if cfg.smoothing and observed[k].any():
                    smoother = self._smoothers.get(person.person_id)
                    if smoother is None:
                        smoother = self._smoothers[person.person_id] = OneEuroFilter(SMOOTHING_MIN_CUTOFF_HZ,
                                                                                     SMOOTHING_BETA)
                    joints_k = smoother(t, joints_k)
                smoothed.append(joints_k)
        t7 = clock()
        stage[6] = t7 - t6

        out_persons: list[FusedPerson] = []
        observed_persons: list[int] = []
        if results is not None:
            for k, person in enumerate(persons):
                if not observed[k].any():
                    self._fused_status.pop(person.person_id, None)  # its output is the prediction's
                    continue
                observed_persons.append(k)  # (recorded with the tracker in learn(), after the output)
                self._fused_status[person.person_id] = fused_status[k]
                lead_k = int(lead[k])
                out_persons.append(
                    FusedPerson(
                        person_id=person.person_id,
                        joints_m=smoothed[k],
                        status=fused_status[k],
                        confidence=results.confidence[k],
                        sources=results.sources[k],
                        lead_sensor=sensor_ids[lead_k] if lead_k >= 0 else None,
                        reference_sensor=reference,
                        bone_length_m=person.bone_length_m.copy(),
                    )
                )
            live = {p.person_id for p in self._tracker.persons}
            for gone in [pid for pid in self._smoothers if pid not in live]:
                del self._smoothers[gone]
            for gone in [pid for pid in self._fused_status if pid not in live]:
                del self._fused_status[gone]
        views = self._sensor_views(
            sensor_ids, report, s_of, aligned.body_id, world, person_index, persons, alpha, beta, rank_upper,
            rank_lower, mirrored, lead, reference,
        )  # fmt: skip
        t8 = clock()
        stage[7] = t8 - t7
        cpu_output = time.thread_time_ns() - cpu0
        stage[8] = cpu_output
        stage[9] = t8 - t0
        stage[10] = cpu_output
        tick_no = self._ticks
        self._stage_ns[tick_no % _STAGE_HISTORY] = stage
        self._ticks += 1

        def learn() -> None:
            """This tick's learning, in the order the tick once ran it (the results are the same): the
            calibration update with the matched, repaired skeletons in each sensor's frame, weighted by status
            and facing; each sensor's agreement with the fused result, and the watch on the sensors' poses."""
            cpu_start = time.thread_time_ns()
            t_start = clock()
            # Each person seen this tick recorded with the tracker (its root, velocity and skeleton for the next
            # tick's prediction, the views' measured bone lengths, a view swapped back by flip repair with its
            # left and right swapped too), then the bone-length estimates: the persons' work of the tick.
            if observed_persons:
                measured_bones = aligned.bone_length_m
                if mirrored.any():
                    measured_bones = np.where(mirrored[:, None], measured_bones[:, MIRROR_BONE], measured_bones)
                for k in observed_persons:
                    self._tracker.observe(t, k, fused[k, ROOT], fused[k], measured_bones[person_index == k])
            self._tracker.update_bones()
            t_bones = clock()
            if n_persons and reference is not None:
                local_has = local[pick]
                weight, backs = self._calibration_weights(
                    t, sensor_ids, calibrated, ref_index, has, s_has, p_of, local_has, status[pick], alpha[pick],
                    beta[pick], aligned.body_id[pick], mirrored[pick],
                )  # fmt: skip
                calibration_local = local
                if len(backs):  # views of the back beside the reference's swapped one: swapped alike
                    calibration_local = local.copy()
                    rows = backs if isinstance(pick, slice) else np.flatnonzero(pick)[backs]
                    calibration_local[rows] = local[rows][:, UNIFORM.mirror]
                # (S, P) cells, sensor-major for the calibrator.
                cell_sp = s_has * n_persons + p_of
                sp_order = np.argsort(cell_sp) if dense else cell_sp
                grid_local = to_grid(calibration_local, np.nan, cell_sp, sp_order).reshape(
                    n_sensors, n_persons, N_UNIFORM_JOINTS, 3)
                if dense:
                    grid_weight = weight[sp_order]
                else:
                    grid_weight = np.zeros((n_cells, N_UNIFORM_JOINTS))
                    grid_weight[cell_sp] = weight
                grid_weight = grid_weight.reshape(n_sensors, n_persons, N_UNIFORM_JOINTS)
                if len(displaced):
                    self._add_displaced(t, sensor_ids, displaced, s_of, local, status, alpha, beta, grid_local,
                                        grid_weight)  # fmt: skip
                self._calibrator.update(t, sensor_ids, grid_local, grid_weight, reference)
                for sensor_id in self._calibrator.take_moved():
                    log.info("calibration: %s moved (its pairs with the others broke); it is placed again from its "
                             "views since", sensor_id)  # fmt: skip
                if tick_no % _REPORT_EVERY_TICKS == 0:
                    self._reject_colliding_poses(t)
            t_calibrated = clock()
            if results is not None:
                residual = self._update_agreement(persons, grid_world, fused, available)
                if tick_no % _WATCH_EVERY_TICKS == 0:
                    self._watch_poses(t, sensor_ids, calibrated, ref_index, s_of, person_index, residual,
                                      grid_world, fused, grid_status)  # fmt: skip
            self._maybe_save(t, report)
            # the report the next tick reads, if due by then, worked out now rather than on its way to the output
            # (nothing changes the calibration in between but a call, which drops the report)
            t_saved = clock()
            self._calibration_report(list(self._aligner.sensor_ids))
            t_end = clock()
            row = self._stage_ns[tick_no % _STAGE_HISTORY]
            row[1] += t_bones - t_start
            row[4] += t_calibrated - t_bones
            row[0] += t_end - t_saved
            row[5] += t_saved - t_calibrated
            row[8] += time.thread_time_ns() - cpu_start
            row[9] += t_end - t_start

        self._learn = learn
        return FusedTick(t_tick, tuple(out_persons), views, t_sample_ns=t)

    def _calibration_report(
        self, sensor_ids: list[str]
    ) -> tuple[dict[str, SensorCalibration], npt.NDArray[np.bool_], FloatArray, npt.NDArray[np.bool_]]:
        """The calibration report the ticks read, refreshed every _REPORT_EVERY_TICKS ticks (a report of 32
        sensors costs 0.4 ms), and what follows from it per sensor (in sensor_ids' order): posed (not
        uncalibrated), the calibration's health and usable as a reference."""
        if self._report_cache is None or self._ticks - self._report_tick >= _REPORT_EVERY_TICKS:
            self._report_cache = {c.sensor_id: c for c in self._calibrator.report()}
            self._report_tick = self._ticks
        report = self._report_cache
        derived = self._report_derived
        if derived is None or derived[0] is not report or derived[1] != sensor_ids:
            # Only a refreshed report (or a sensor added or removed) changes these: not worked out every tick.
            states = [report[s].state if s in report else CalibrationState.UNCALIBRATED for s in sensor_ids]
            derived = (
                report,
                sensor_ids,
                np.array([s != CalibrationState.UNCALIBRATED for s in states], dtype=bool),
                self._sensor_health(states, report, sensor_ids),
                np.array([s in _USABLE_REFERENCE for s in states], dtype=bool),
            )
            self._report_derived = derived
        return report, derived[2], derived[3], derived[4]

    def finish_tick(self) -> None:
        """Run the last tick's learning if it has not run yet (see tick()). The live hub calls it right after
        the tick's fan-out; anything else may leave it to the next tick."""
        learn, self._learn = self._learn, None
        if learn is not None:
            learn()

    def render_delay_ns(self) -> int:
        """How far behind the tick's time the fused skeletons are (see EngineConfig.render_delay_s)."""
        if self._config.render_delay_s is not None:
            return round(self._config.render_delay_s * 1e9)
        if self._latency_count and (self._ticks % 30 == 0 or self._latency_count < _LATENCY_HISTORY):
            recent = self._latency_ns[: min(self._latency_count, _LATENCY_HISTORY)]
            p95 = float(np.percentile(recent, 95))
            period = 1e9 / self._config.output_rate_hz
            self._render_delay_ns = int(np.clip(p95 + period, 0.0, 1e9))
        return self._render_delay_ns

    # --- helpers -----------------------------------------------------------------------------------------------
    def _reject_colliding_poses(self, t: int) -> None:
        """Two sensors cannot stand in one place. A view of the back that got into the calibration places its
        sensor where a sensor facing the actor would be (the back view is the front view turned half round the
        actor): on the far side, often right on another sensor. Such a pose is reset, and the sensor kept out of
        the calibration for a while."""
        # The report this tick read (refreshed every _REPORT_EVERY_TICKS, one update old), not a second one: at
        # 32 sensors a report costs half a millisecond.
        cached = self._report_cache
        report = list(cached.values()) if cached is not None else self._calibrator.report()
        candidates = [c for c in report if c.state in _POSED]
        if len(candidates) < 2:
            return
        # every candidate's pose checked in one array (rather than a check and a copy per sensor)
        poses = np.array([c.world_from_sensor for c in candidates])  # (C, 4, 4)
        finite = np.isfinite(poses).all(axis=(1, 2))
        posed = [c for c, ok in zip(candidates, finite.tolist(), strict=True) if ok]
        if len(posed) < 2:
            return
        positions = poses[finite, :3, 3]
        distance = np.linalg.norm(positions[:, None] - positions[None], axis=-1)
        np.fill_diagonal(distance, np.inf)
        anchor = self._calibrator.world_anchor
        for i, j in zip(*np.nonzero(np.triu(distance < _COLLISION_M)), strict=True):
            a, b = posed[int(i)], posed[int(j)]
            # Keep the anchor and locked sensors; of two alike, drop the one that fits worse.
            def rank(c: SensorCalibration) -> tuple[bool, bool, float]:
                return (c.sensor_id == anchor, c.state == CalibrationState.LOCKED, -np.nan_to_num(c.residual_mm, nan=1e9))

            loser = a if rank(a) < rank(b) else b
            # a pose set by hand is the user's word (32 sensors on a 3 m ring stand 0.59 m apart)
            if self._blocked_until.get(loser.sensor_id, -1) > t or loser.method == "manual":
                continue
            log.info("calibration of %s put it on top of another sensor (a mirrored view); reset", loser.sensor_id)
            self._calibrator.reset(loser.sensor_id)
            self._report_cache = None
            self._blocked_until[loser.sensor_id] = t + _COLLISION_BLOCK_NS
            self.rejected_calibrations += 1

    def _view_quality(
        self,
        sensor_ids: Sequence[str],
        s_has: npt.NDArray[np.intp],
        body_id: npt.NDArray[np.intp],
        local: FloatArray,
        status: npt.NDArray[np.int8],
    ) -> FloatArray:
        """(M, 2) per matched view, an exponential average of its joint jitter between ticks (mm, median over the
        tracked joints) and of its untracked fraction: how clean a tracker's view is."""
        out = np.full((len(s_has), 2), np.nan)
        untracked = np.mean(status != JointStatus.TRACKED, axis=1)
        for k, (s, b) in enumerate(zip(s_has.tolist(), body_id.tolist(), strict=True)):
            key = (sensor_ids[s], b)
            previous = self._quality.get(key)
            if previous is None:
                state = (local[k].copy(), math.nan, float(untracked[k]), 0)
            else:
                # Tracked joints only: a side view's hidden joints are guesses that jitter by design.
                moved = np.linalg.norm(local[k] - previous[0], axis=-1)[status[k] == JointStatus.TRACKED]
                step = float(np.nanmedian(moved)) * 1e3 if np.isfinite(moved).any() else math.nan
                jitter = previous[1]
                if np.isfinite(step):
                    jitter = step if not np.isfinite(jitter) else jitter + 0.2 * (step - jitter)
                state = (local[k].copy(), jitter, previous[2] + 0.2 * (float(untracked[k]) - previous[2]),
                         previous[3] + 1)  # fmt: skip
            self._quality[key] = state
            # Judged only after a settling period (the averages start from one frame).
            out[k] = state[1:3] if state[3] >= _QUALITY_SETTLE_TICKS else (math.nan, math.nan)
        if len(self._quality) > 4 * max(len(s_has), 16):
            live = set(zip((sensor_ids[s] for s in s_has.tolist()), body_id.tolist(), strict=True))
            self._quality = {k: v for k, v in self._quality.items() if k in live}
        return out

    def _seed_walking(
        self, persons: Sequence[Person], person_index: npt.NDArray[np.intp], aligned: AlignedBodies, ref_index: int,
        world_from_reference: FloatArray,
    ) -> None:
        """The first persons are born once the first reference is chosen, REFERENCE_SETTLE_TICKS ticks after the
        first bodies: each one's root history for MotionPrior starts with the reference's view of its body over
        those ticks (into the world frame), so that a person born walking, its back to every sensor (its labels
        swapped), has a walking direction at birth instead of 0.3-0.6 s later (arc3 walk: mirrored from birth at
        0.43 s until 1.1 s). Once used, or when the reference sees no body, the roots are dropped."""
        roots_of, self._prebirth_roots = self._prebirth_roots, {}
        rotation, translation = world_from_reference[:3, :3], world_from_reference[:3, 3]
        for k in np.flatnonzero((aligned.sensor_index == ref_index) & (person_index >= 0)).tolist():
            history = roots_of.get(int(aligned.body_id[k]))
            if history:
                self._motion.seed(persons[int(person_index[k])].person_id,
                                  [(t_ns, rotation @ root + translation) for t_ns, root in history])

    def _choose_first_reference(self, sensor_ids: Sequence[str], aligned: AlignedBodies, t: int) -> str | None:
        """The first reference holds the world frame, so it must be a sensor the actor faces, and a view of the
        back claims to face its sensor too (mirrored, section 5). Over the first REFERENCE_SETTLE_TICKS ticks
        with bodies, each candidate scores median |alpha| (deg) + 100 x its untracked fraction + its median
        joint jitter between ticks (mm), of its best body each tick: a tracker seeing a back infers more joints
        and jitters more. Lowest wins. Returns the reference once chosen, else None.

        (It once scored each sensor's first body, as the tracker lists them. In ring4 occlusion a passer stands
        between the actor and the front sensor k1, whose first body was the passer with their legs out of view
        (62 % untracked), so the sensor behind won and the persons were born mirrored: fused MPJPE seeds
        1-6 109.5 / 78.6 / 57.1 / 224.5 / 472.7 / 213.1 mm -> 71.6 / 46.8 / 77.7 / 46.2 / 77.9 / 48.1, k1 chosen in
        each; arc3 occlusion seeds 2, 5, 6 took k2 instead of k1, 79.9 / 84.1 / 84.6 -> 89.0 / 84.2 / 84.5 mm;
        one person in view: the same choice.)"""
        n_sensors = len(sensor_ids)
        alpha = np.full(n_sensors, np.nan)
        untracked = np.full(n_sensors, np.nan)
        jitter = np.full(n_sensors, np.nan)
        # Each sensor's best body this tick: with several people in view, its first body may be one that stands
        # half out of its view or behind another, while its view of the actor it faces is good.
        best = np.full(n_sensors, np.inf)
        for k in range(aligned.n):  # (the first ticks with bodies only)
            s = int(aligned.sensor_index[k])
            key = (sensor_ids[s], int(aligned.body_id[k]))
            body_alpha = abs(float(aligned.alpha_deg[k]))
            body_untracked = float(np.mean(aligned.status[k] != JointStatus.TRACKED))
            previous = self._first_joints.get(key)
            body_jitter = math.nan
            if previous is not None:
                body_jitter = float(np.nanmedian(np.linalg.norm(aligned.joints_m[k] - previous, axis=-1))) * 1e3
            self._first_joints[key] = aligned.joints_m[k].copy()
            roots = self._first_roots.setdefault(key, [])
            # (a root the tracker infers, the body half hidden, moves where the guess goes: not a walk)
            roots.append((t, aligned.joints_m[k, ROOT].copy() if aligned.status[k, ROOT] == JointStatus.TRACKED
                          else np.full(3, np.nan)))
            while t - roots[0][0] > _PREBIRTH_WINDOW_NS:
                roots.pop(0)
            score = body_alpha + 100.0 * body_untracked + (body_jitter if math.isfinite(body_jitter) else 100.0)
            if score < best[s]:  # (False for NaN)
                best[s], alpha[s], untracked[s], jitter[s] = score, body_alpha, body_untracked, body_jitter
        if len(self._first_roots) > 4 * max(aligned.n, 8):  # bodies gone while the choice goes on
            self._first_roots = {key: roots for key, roots in self._first_roots.items()
                                 if t - roots[-1][0] <= _PREBIRTH_WINDOW_NS}  # fmt: skip
        sample = np.stack([alpha, untracked, jitter])
        if self._first_alphas and self._first_alphas[-1].shape != sample.shape:
            # A sensor joined or left while the first reference is being chosen (live nodes join one by one):
            # the candidates changed, so the choice starts over with every sensor now present.
            self._first_alphas.clear()
        self._first_alphas.append(sample)
        if len(self._first_alphas) < _REFERENCE_SETTLE_TICKS:
            return None
        samples = np.stack(self._first_alphas)  # (ticks, 3, S)
        enough = np.isfinite(samples[:, 0]).sum(axis=0) >= _REFERENCE_SETTLE_TICKS // 2
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            median = np.nanmedian(samples, axis=0)  # (3, S)
        score = median[0] + 100.0 * median[1] + np.where(np.isfinite(median[2]), median[2], 100.0)
        seen = self._selector.candidates(sensor_ids) & enough & np.isfinite(score)
        if not seen.any():
            return None
        self._selector.update(sensor_ids, np.where(seen, score, np.nan), seen, -1, np.arange(n_sensors))
        self._first_alphas.clear()
        self._first_joints.clear()
        chosen = self._selector.reference
        self._prebirth_roots = {body: roots for (sensor, body), roots in self._first_roots.items() if sensor == chosen}
        self._first_roots.clear()
        return chosen

    def _add_displaced(
        self,
        t: int,
        sensor_ids: Sequence[str],
        displaced: npt.NDArray[np.intp],
        s_of: npt.NDArray[np.intp],
        local: FloatArray,
        status: npt.NDArray[np.int8],
        alpha: FloatArray,
        beta: FloatArray,
        grid_local: FloatArray,
        grid_weight: FloatArray,
    ) -> None:
        """Give the calibration the views displaced from their person (persons.PersonTracker.displaced: a body
        that jumped out of its person's gate with its sensor's pose), each in its person's cell, weighted as a
        calibrated sensor's view: the merge leaves them out, and the calibrator's edge check sees the moved
        sensor's residuals jump and re-places it from the frames since (arc3: the pose watch took 1.1 s to
        notice a sensor moved 0.5 m; meanwhile its edges had no common frames to break on)."""
        views = np.flatnonzero(displaced >= 0)
        s_v, p_v = s_of[views], displaced[views]
        free = ~(grid_weight[s_v, p_v] > 0).any(axis=1)  # (a cell a matched view of the sensor took keeps it)
        if self._blocked_until:
            free &= np.array([self._blocked_until.get(sensor_ids[k], -1) <= t for k in s_v.tolist()], dtype=bool)
        views, s_v, p_v = views[free], s_v[free], p_v[free]
        grid_local[s_v, p_v] = local[views]
        grid_weight[s_v, p_v] = tracked_variance_weight(alpha[views], beta[views], status[views])

    def _calibration_weights(
        self,
        t: int,
        sensor_ids: Sequence[str],
        calibrated: npt.NDArray[np.bool_],
        ref_index: int,
        has: npt.NDArray[np.bool_],
        s_has: npt.NDArray[np.intp],
        p_of: npt.NDArray[np.intp],
        local: FloatArray,
        status: npt.NDArray[np.int8],
        alpha: FloatArray,
        beta: FloatArray,
        body_id: npt.NDArray[np.intp],
        mirrored: npt.NDArray[np.bool_],
    ) -> tuple[FloatArray, npt.NDArray[np.intp]]:
        """(M, 20) calibration weights of the M matched views: tracked joints by the inverse of their error
        variance (1 face-on, 0.16 side-on, 0.23 flip-repaired from behind). Views of uncalibrated sensors count
        only when they look like views of the front, or admit to facing away (then they are not mirrored), or,
        with the robust calibration, look like views of the back beside the reference's swapped-back view of
        it (mirrored: (M,) the views flip repair swapped back this tick): those (the second array, rows of the
        M) are to be swapped too, and are weighted as seen from behind."""
        # Tracked joints by the inverse of their error variance (merge.variance_weight), views from the side and,
        # flip-repaired, from behind included at their low weights: they are what links a sensor that sees the
        # actor's front to one that sees the side or back (with cos^2, zero at 90 deg, they gave nothing).
        weight = tracked_variance_weight(alpha, beta, status)
        backs: list[int] = []
        # (the usual case, nothing blocked and every sensor calibrated, costs no further numpy call)
        if self._blocked_until and max(self._blocked_until.values()) > t:
            blocked = np.array([self._blocked_until.get(sensor_ids[k], -1) > t for k in s_has.tolist()], dtype=bool)
            weight[blocked] = 0.0
            unsure = np.flatnonzero(~calibrated[s_has] & ~blocked)
        else:
            unsure = np.zeros(0, dtype=np.intp) if calibrated.all() else np.flatnonzero(~calibrated[s_has])
        if len(unsure):
            # Before a sensor is calibrated nothing places its view in the world, so its mirror state cannot be
            # read from a fit, and a mirrored view fed to the calibration puts the sensor on the wrong side of
            # the actor. A view of the back also claims to face its sensor; what gives it away is that the
            # tracker guesses: it jitters far more than a view of the front (SENSORS.md: sigma 50 mm mirrored
            # against 20 mm face-on and 30 mm at 45 deg). So an uncalibrated view counts only while its jitter
            # stays within UNCALIBRATED_JITTER_RATIO of the reference's own (and its |alpha| is small).
            quality = self._view_quality(sensor_ids, s_has, body_id, local, status)
            ref_rows = np.flatnonzero(s_has == ref_index)
            # A view whose shoulders are not both tracked (part of the body out of its field of view) has no
            # alpha: its hips' beta tells front from back instead.
            facing = np.abs(np.where(np.isnan(alpha), beta, alpha))
            # (the robust method only: it weighs each frame's fit and drops outliers, while the paper's averages
            # every view, and a view of the side taken for one of the back turned ring4's k2 and k4 half round)
            swap_backs = self._calibrator.method == "robust"
            for k in unsure.tolist():
                mine = ref_rows[p_of[ref_rows] == p_of[k]]
                usable = False
                if len(mine) and abs(alpha[k]) >= _UNCALIBRATED_MAX_ALPHA_DEG:
                    # A view that admits to facing away is not mirrored (a mirrored back claims the front,
                    # SENSORS.md), so its labels are right: seen from behind or from the side past 90 deg, and
                    # noisy, but weighted as such (and under the ideal preset, exact: ring4's k3 and k4 calibrated
                    # at 3.8-5.1 s without them, 1.3-3.9 s with them). Its shoulders must say so: the hips' beta
                    # of a body half out of view swings wildly (arc3's moved anchor, re-placed 0.3 s later)
                    usable = True
                elif len(mine) and facing[k] < _UNCALIBRATED_MAX_ALPHA_DEG:
                    ref_jitter, ref_untracked = quality[int(mine[0])]
                    if (swap_backs and mirrored[int(mine[0])]
                            and _UNCALIBRATED_FRONT_OF_BACK_RATIO * ref_jitter < quality[k, 0]
                            <= _UNCALIBRATED_JITTER_RATIO * ref_jitter):
                        # The reference's view swapped back is of the actor's back, and a view that jitters as
                        # much claiming the front is of the back too: mirrored as the reference's came. Left as
                        # it is, beside the reference's swapped one, it is a mirrored pair for the calibration.
                        backs.append(k)
                        continue
                    usable = bool(
                        quality[k, 0] <= _UNCALIBRATED_JITTER_RATIO * ref_jitter
                        and (facing[k] >= _UNCALIBRATED_FACE_ON_DEG
                             or quality[k, 1] <= ref_untracked + _UNCALIBRATED_UNTRACKED_MARGIN)
                    )
                if not usable:
                    weight[k] = 0.0
            if backs:
                swapped_status = status[backs][:, UNIFORM.mirror]
                weight[backs] = tracked_variance_weight(_wrap_deg(alpha[backs] + 180.0), _wrap_deg(beta[backs] + 180.0),
                                                        swapped_status)  # fmt: skip
        return weight, np.array(backs, dtype=np.intp)

    @staticmethod
    def _sensor_health(
        states: Sequence[CalibrationState], report: dict[str, SensorCalibration], sensor_ids: Sequence[str]
    ) -> FloatArray:
        """(S,) calibration health in [0, 1]: by state, scaled by 1 / (1 + (residual / 150 mm)^2)."""
        health = np.array([_STATE_HEALTH[s] for s in states], dtype=np.float64)
        residual = np.array([report[s].residual_mm if s in report else math.nan for s in sensor_ids])
        scale = np.where(np.isfinite(residual), 1.0 / (1.0 + (residual / _RESIDUAL_SCALE_MM) ** 2), 1.0)
        return health * scale

    def _facing_hint(
        self,
        world: FloatArray,
        person_index: npt.NDArray[np.intp],
        sensor_index: npt.NDArray[np.intp],
        n_persons: int,
        n_sensors: int,
        have_fused: npt.NDArray[np.bool_],
        ref_index: int,
    ) -> FloatArray | None:
        """(M, 3) each view's person's consensus forward direction, for views whose person has no fused skeleton.

        The reference's view outweighs the others: it was chosen as a view of the front, while of two sensors
        facing each other one sees a back that claims to be a front, and their votes would tie."""
        if have_fused.all():
            return None
        weight = np.ones((n_persons, n_sensors))
        if ref_index >= 0:
            weight[:, ref_index] = max(3.0, float(n_sensors))
        forward = np.full((n_persons, n_sensors, 3), np.nan)
        forward[person_index, sensor_index] = forward_direction(world)
        consensus = consensus_forward(forward, weight)
        return consensus[person_index]

    def _agreement_grid(self, persons: Sequence[Person], n_sensors: int) -> FloatArray:
        """(P, S) each sensor's recent agreement with each person's fused result (1 when new)."""
        ids = tuple(p.person_id for p in persons)
        known_ids, grid = self._agreement
        if ids == known_ids and grid.shape == (len(ids), n_sensors):
            return grid
        row_of = {pid: k for k, pid in enumerate(known_ids)} if grid.shape[1:] == (n_sensors,) else {}
        out = np.ones((len(ids), n_sensors))
        for k, pid in enumerate(ids):
            if pid in row_of:
                out[k] = grid[row_of[pid]]
        return out

    def _update_agreement(
        self,
        persons: Sequence[Person],
        grid_world: FloatArray,
        fused: FloatArray,
        available: npt.NDArray[np.bool_],
    ) -> FloatArray:
        """Each sensor's recent agreement with the fused result: mean joint distance (each capped at 0.3 m),
        exponentially averaged. Returns this tick's (P, S) distances (NaN where unseen)."""
        diff = grid_world - fused[:, None]
        diff *= diff
        distance = np.sqrt(diff @ _ONES3)  # a product with ones: far cheaper than a sum over the 3-vectors
        # A robust mean: each joint's distance capped at 0.3 m, so one wild joint does not sink a good sensor.
        known = np.isfinite(distance) & available[..., None]
        count = known.sum(axis=-1)
        capped = np.where(known, np.minimum(distance, 0.3), 0.0).sum(axis=-1)
        residual = np.where(count > 0, capped / np.maximum(count, 1), np.nan)
        updated = agreement_update(self._agreement_grid(persons, grid_world.shape[1]), residual)
        self._agreement = (tuple(p.person_id for p in persons), updated)
        return residual

    def _watch_poses(
        self,
        t: int,
        sensor_ids: Sequence[str],
        calibrated: npt.NDArray[np.bool_],
        ref_index: int,
        s_of: npt.NDArray[np.intp],
        person_index: npt.NDArray[np.intp],
        residual: FloatArray,
        grid_world: FloatArray,
        fused: FloatArray,
        grid_status: npt.NDArray[np.int8],
    ) -> None:
        """A posed sensor whose views keep sitting off the fused persons (_watch_offsets over WATCH_RESIDUAL_M)
        or keep matching no person that another sensor sees too (a share under WATCH_MATCHED) for about a second
        has a wrong pose (typically from views of the back, or it moved): reset it, and when its views disagreed
        and it was not locked, keep it out of the calibration a while."""
        n_sensors = len(sensor_ids)
        bodies = np.bincount(s_of, minlength=n_sensors)
        # A view counts as matched when its person is seen by another sensor too, once any person is: a moved
        # reference's view no longer lands on the person the others place and starts a person of its own, which
        # only it sees (and which agrees with it perfectly).
        valid = person_index >= 0
        observers = np.bincount(person_index[valid], minlength=1)
        shared = observers >= 2
        view_ok = valid & (shared[np.maximum(person_index, 0)] | ~shared.any())
        matched = np.bincount(s_of[view_ok], minlength=n_sensors)
        with np.errstate(invalid="ignore", divide="ignore"):
            share = np.where(bodies > 0, matched / np.maximum(bodies, 1), np.nan)
        if self._watch_state.shape[0] != n_sensors:
            self._watch_state = np.zeros((n_sensors, 3))  # ticks watched, offset (_watch_offsets), matched share
        state = self._watch_state
        # The anchor too once it is not the reference: a moved anchor's views stop matching the persons the
        # other sensors place, and nothing else would ever re-estimate it (the calibrator re-anchors on a reset).
        watched = calibrated & (bodies > 0)
        if ref_index >= 0:
            watched[ref_index] = False
        # The averages of the watched sensors move toward this tick's (starting from it), the others restart.
        restart = state[:, 0] == 0
        offset = self._watch_offsets(residual, grid_world, fused, grid_status, restart)
        share_average = np.where(restart, share, state[:, 2])
        share_average += _WATCH_RATE * (share - share_average)
        state = np.where(watched[:, None], np.stack([state[:, 0] + 1, offset, share_average], axis=1), 0.0)
        self._watch_state = state
        settled = state[:, 0] >= _WATCH_TICKS
        over = settled & (state[:, 1] > _WATCH_RESIDUAL_M)
        for s in np.flatnonzero(over).tolist():  # (rarely any)
            others = state[settled & (np.arange(n_sensors) != s), 1]
            others = others[np.isfinite(others)]
            if len(others):
                limit = min(_WATCH_RESIDUAL_CAP_M, max(_WATCH_RESIDUAL_M, _WATCH_RELATIVE * float(np.median(others))))
                over[s] = state[s, 1] > limit
        bad = settled & (over | (state[:, 2] < _WATCH_MATCHED))
        for s in np.flatnonzero(bad).tolist():
            if self._calibrator.is_manual(sensor_ids[s]):
                continue  # a pose set by hand is the user's word until they reset it (docs/calibration.md)
            log.info("calibration of %s disagrees with the fused persons (%.2f m, %.0f%% matched); reset",
                     sensor_ids[s], state[s, 1], 100 * state[s, 2])  # fmt: skip
            was_locked = self._calibrator.state(sensor_ids[s]) == CalibrationState.LOCKED
            self._calibrator.reset(sensor_ids[s])
            self._tracker.forget_sensor(sensor_ids[s])  # its bodies may have started a person of their own
            self._report_cache = None
            if over[s] and not was_locked:
                # views that disagree (typically of the back) stay out a while; views that merely match no one
                # (a sensor moved) are what re-calibrates it, and so are a locked sensor's: views of the back
                # rarely lock, and a locked pose that goes wrong is a sensor moved (ring4 typical: k2 moved 0.5 m
                # at 10 s disagrees by 0.20-0.21 m; kept out 3 s it was placed again at 14.5 s or not at all,
                # now at 11.8-12.2 s)
                self._blocked_until[sensor_ids[s]] = t + _COLLISION_BLOCK_NS
            self.rejected_calibrations += 1
            state[s] = 0.0

    def _watch_offsets(
        self,
        residual: FloatArray,
        grid_world: FloatArray,
        fused: FloatArray,
        grid_status: npt.NDArray[np.int8],
        restart: npt.NDArray[np.bool_],
    ) -> FloatArray:
        """(S,) how far each sensor's views sit from the fused persons on average over time: per joint, the
        exponential average (_WATCH_RATE; restarting where `restart`) of the offset of the sensor's tracked joint
        from the fused one (of the person its view is nearest, each offset capped at 0.3 m), then the mean length
        of those averages over the joints. A wrong pose offsets every view the same way, so its averages keep
        their length; the trackers' noise averages out. (The mean joint distance, averaged, once stood in for it:
        it keeps the noise, and under the harsh preset an honest side view's 0.18-0.26 m had the watch reset
        arc3's side sensors again and again: 38 resets over seeds 1-4 of arc3 and ring4 turning, 5 of the 20
        non-reference sensors uncalibrated at the end; now 3 resets, none.) NaN for a sensor without any average
        yet."""
        n_sensors = len(restart)
        if self._watch_offset.shape[0] != n_sensors:
            self._watch_offset = np.full((n_sensors, N_UNIFORM_JOINTS, 3), np.nan)
        old = self._watch_offset
        if residual.size:
            nearest = np.argmin(np.where(np.isfinite(residual), residual, np.inf), axis=0)  # (S,) person index
            columns = np.arange(n_sensors)
            offset = grid_world[nearest, columns] - fused[nearest]  # (S, 20, 3), NaN where the view has none
            offset = np.where((grid_status[nearest, columns] == _TRACKED_STATUS)[..., None], offset, np.nan)
            length = np.sqrt(np.sum(offset * offset, axis=-1, keepdims=True))
            with np.errstate(invalid="ignore", divide="ignore"):
                offset *= np.minimum(1.0, 0.3 / length)
        else:
            offset = np.full_like(old, np.nan)
        # where this tick has no offset the average stays (none yet after a restart)
        fresh = restart[:, None, None] | np.isnan(old)
        average = np.where(fresh, offset, old + _WATCH_RATE * (offset - old))
        average = np.where(np.isnan(offset), np.where(restart[:, None, None], np.nan, old), average)
        self._watch_offset = average
        length = np.sqrt(np.sum(average * average, axis=-1))  # (S, 20)
        known = np.isfinite(length)
        count = known.sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(count > 0, np.where(known, length, 0.0).sum(axis=1) / count, np.nan)

    def _settle_unseen(self, t: int, persons: Sequence[Person], unseen: npt.NDArray[np.bool_],
                       fused: FloatArray) -> FloatArray:
        """fused (P, 20, 3) with each limb no view has had for UNSEEN_HOLD_S (unseen: (P, 20), this tick) moving
        into its rest pose from its parent (merge.settle_steps, merge.settle_unseen_joints); the persons'
        unseen-since times updated (a person with every joint seen is dropped from them). A person back in view
        after more than UNSEEN_HOLD_S + UNSEEN_SETTLE_S with a limb still unseen has that limb at rest at once."""
        since = np.full(unseen.shape, float(t))
        for k, person in enumerate(persons):
            if not unseen[k].any():
                self._unseen_since.pop(person.person_id, None)
                continue
            before = self._unseen_since.get(person.person_id)
            row = np.where(unseen[k], t if before is None else np.where(np.isnan(before), t, before), np.nan)
            self._unseen_since[person.person_id] = row
            since[k] = np.where(unseen[k], row, t)
        live = {p.person_id for p in persons}
        for gone in [pid for pid in self._unseen_since if pid not in live]:
            del self._unseen_since[gone]
        tick_s = min(max((t - self._settle_t_ns) * 1e-9, 0.0), 0.5) if self._settle_t_ns is not None else 0.0
        self._settle_t_ns = t
        step = settle_steps(unseen, (t - since) * 1e-9, tick_s)
        if not ((step > 0).any() or np.isnan(fused).any()):
            return fused
        return settle_unseen_joints(fused, step, np.array([p.bone_length_m for p in persons]))

    def _sensor_views(
        self,
        sensor_ids: Sequence[str],
        report: dict[str, SensorCalibration],
        s_of: npt.NDArray[np.intp],
        body_id: npt.NDArray[np.intp],
        world: FloatArray,
        person_index: npt.NDArray[np.intp],
        persons: Sequence[Person],
        alpha: FloatArray,
        beta: FloatArray,
        rank_upper: npt.NDArray[np.int8],
        rank_lower: npt.NDArray[np.int8],
        mirrored: npt.NDArray[np.bool_],
        lead: npt.NDArray[np.intp],
        reference: str | None,
    ) -> tuple[SensorView, ...]:
        # One sort by (sensor, person id, unmatched last) and per-sensor slices of the sorted arrays: a handful of
        # numpy calls per tick however many sensors, rather than a handful per sensor. The same bodies with the
        # same persons (tick after tick) reuse last tick's sort, and views already in order are not copied.
        n_sensors = len(sensor_ids)
        person_ids = np.array([p.person_id for p in persons] + [-1], dtype=np.intp)
        pid = person_ids[person_index]
        signature = (n_sensors, s_of.tobytes(), pid.tobytes())
        if self._views_order is None or self._views_order[0] != signature:
            order = np.lexsort((np.where(person_index >= 0, pid, 1 << 30), s_of))
            starts = np.searchsorted(s_of[order], np.arange(n_sensors + 1)).tolist()
            firsts = order[np.minimum(starts[:-1], max(len(order) - 1, 0))] if len(order) else order
            in_order = bool((order == np.arange(len(order))).all())
            self._views_order = (signature, order, starts, firsts, in_order)
        _, order, starts, firsts, in_order = self._views_order
        world_sorted = world if in_order else world[order]
        pid_sorted = pid if in_order else pid[order]
        body_sorted = (body_id if in_order else body_id[order]).astype(np.intp, copy=False)
        if mirrored.any():
            any_mirrored = (np.bincount(s_of[mirrored], minlength=n_sensors) > 0).tolist()
        else:
            any_mirrored = [False] * n_sensors
        first_alpha, first_beta = alpha[firsts].tolist(), beta[firsts].tolist()
        first_ru, first_rl = rank_upper[firsts].tolist(), rank_lower[firsts].tolist()
        lead_set = set(lead[lead >= 0].tolist())
        cached = self._views_calibrations
        if cached is None or cached[0] is not report or cached[1] != sensor_ids:
            # each sensor's report entry, looked up once per refreshed report rather than once per sensor a tick
            calibrations = [report.get(sensor_id) or self._no_calibration(sensor_id) for sensor_id in sensor_ids]
            cached = self._views_calibrations = (report, list(sensor_ids), calibrations)
        calibrations = cached[2]
        views: list[SensorView] = []
        append = views.append
        # (positional arguments, in SensorView's field order: a third cheaper than keywords, 32 views a tick)
        for s, sensor_id in enumerate(sensor_ids):
            start, stop = starts[s], starts[s + 1]
            if stop > start:
                append(SensorView(
                    sensor_id, first_alpha[s], first_beta[s], first_ru[s], first_rl[s], s in lead_set,
                    sensor_id == reference, any_mirrored[s], calibrations[s], world_sorted[start:stop],
                    pid_sorted[start:stop], body_sorted[start:stop],
                ))  # fmt: skip
            else:
                append(SensorView(
                    sensor_id, math.nan, math.nan, 4, 4, s in lead_set, sensor_id == reference, any_mirrored[s],
                    calibrations[s], world_sorted[start:stop], pid_sorted[start:stop], body_sorted[start:stop],
                ))  # fmt: skip
        return tuple(views)

    def _no_calibration(self, sensor_id: str) -> SensorCalibration:
        """The report entry of a sensor the calibrator does not know yet (one per sensor, reused)."""
        entry = self._uncalibrated.get(sensor_id)
        if entry is None:
            pose = np.full((4, 4), np.nan)
            pose.flags.writeable = False
            entry = SensorCalibration(sensor_id, CalibrationState.UNCALIBRATED, pose, math.nan, 0, 0, "none")
            self._uncalibrated[sensor_id] = entry
        return entry

    def _maybe_save(self, t: int, report: dict[str, SensorCalibration]) -> None:
        path = self._config.calibration_path
        if not path or self._save_blocked:
            return
        cached = self._report_summary
        if cached is None or cached[0] is not report:  # (the report is refreshed every few ticks, not every tick)
            cached = self._report_summary = (report, tuple(sorted((s, c.state.value) for s, c in report.items())))
        summary = cached[1]
        due = self._last_saved_ns is None or t - self._last_saved_ns >= _SAVE_INTERVAL_NS
        if summary != self._saved_report or (due and any(c.state == CalibrationState.LOCKED for c in report.values())):
            try:
                self._calibrator.save(os.fspath(path))
            except OSError as error:
                log.warning("calibration not saved to %s: %s", path, error)
            self._saved_report = summary
            self._last_saved_ns = t

    # --- statistics --------------------------------------------------------------------------------------------
    def stats(self) -> dict[str, Any]:
        """Counters and per-stage cost (p50 and p99 over the last ticks, in ms)."""
        self.finish_tick()
        n = min(self._ticks, _STAGE_HISTORY)
        cost: dict[str, dict[str, float]] = {}
        to_output: dict[str, float] = {}
        if n:
            recent = self.stage_costs_ns() / 1e6
            for k, name in enumerate(STAGES):
                cost[name] = {
                    "p50_ms": float(np.percentile(recent[:, k], 50)),
                    "p99_ms": float(np.percentile(recent[:, k], 99)),
                }
            output = self.output_costs_ns() / 1e6
            to_output = {"p50_ms": float(np.percentile(output, 50)), "p99_ms": float(np.percentile(output, 99))}
        return {
            "ticks": self._ticks,
            "frames": self._frames,
            "late_frames": self._aligner.late_frames,
            "render_delay_ms": self._render_delay_ns / 1e6,
            "dropped_bodies": self._aligner.dropped_bodies,
            "flips": self._flip.flips,
            "reference_sensor": self._selector.reference,
            "reference_switches": self._selector.switches,
            "rejected_calibrations": self.rejected_calibrations,
            "moves_detected": self._calibrator.moves_detected,
            "persons": len(self._tracker.persons),
            "sensors": {
                sid: {
                    "frames": s.frames,
                    "lost": s.lost,
                    "clock_synced": s.clock.synced,
                    "clock_offset_ns": s.clock.offset_ns,
                    "clock_drift_ppm": s.clock.drift_ppm,
                }
                for sid, s in self._sensors.items()
            },
            "stage_cost": cost,
            # the tick's CPU up to its output, without the learning finish_tick runs after it (the latency part)
            "output_cost": to_output,
        }

    def stage_costs_ns(self) -> FloatArray:
        """(ticks, len(STAGES)) the per-stage cost of the last ticks, ns (for benchmarks)."""
        self.finish_tick()
        n = min(self._ticks, _STAGE_HISTORY)
        recorded = self._stage_ns[:n].astype(np.float64)
        total = STAGES.index("total")
        costs = recorded[:, : len(STAGES)]
        # the stages' wall times scaled to the tick's CPU time (see STAGES)
        costs[:, :total] *= (recorded[:, total] / np.maximum(recorded[:, total + 1], 1.0))[:, None]
        return costs

    def output_costs_ns(self) -> FloatArray:
        """(ticks,) the CPU time of the last ticks up to their output, ns: the tick without its learning (the
        calibration update and the pose checks, which finish_tick runs once the output is on its way)."""
        n = min(self._ticks, _STAGE_HISTORY)
        return self._stage_ns[:n, len(STAGES) + 1].astype(np.float64)
