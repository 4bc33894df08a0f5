"""One evaluation run: the fusion engine offline on a simulated room (with ground truth) or on replay files
(without), summarised into a JSON-ready dict (`Evaluation.summary`, keys in docs/evaluation.md) plus the time
series the report plots (`Evaluation.series`).

The simulated case plays the room through mocap_hub.offline.run_offline (the engine sees what a live hub sees);
the replay case feeds each file's frames as their node would send them (mocap_hub.offline.node_frame) with the
file's time base as the hub's clock, or, for a hub recording (MCAP), replays it with mocap_hub.recording.replay.

Choices where issue 9 is silent (docs/evaluation.md says the same):
- "the reference sensor" of the yaw bins, the single-sensor baseline and the paper's 5.1 metric is the world
  anchor: the engine's first reference, whose frame is the output's world frame.
- Single sensors are scored with their true extrinsics and without flip repair (what the sensor alone gives);
  the best single sensor per frame is an oracle: the sensor with the lowest MPJPE in that frame.
- Figures over the yaw bins use the ticks after `settle_s` (default 2 s), once calibration had a chance to lock.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.optimize import linear_sum_assignment

from mocap_hub.calibration import CalibrationState
from mocap_hub.engine import STAGES, EngineConfig, FusedTick, FusionEngine
from mocap_hub.evaluation import metrics
from mocap_hub.offline import OfflineRun, node_frame, run_offline
from mocap_node.sim import Scenario, SimulatedRoom
from mocap_node.sources.base import SensorFrame, SensorInfo
from shared import protocol
from shared.topology import ROOT, JointStatus

FloatArray = npt.NDArray[np.float64]

SCHEMA = (1, 2)  # (1, 1): extra_person_ticks; (1, 2): accuracy.*.missing_joints
#: default run length per scenario, seconds of room time (settle time + enough to see the scenario through)
DEFAULT_DURATION_S = {
    "static": 8.0,
    "turntable": 26.0,  # 2 s to lock, then two full turns at 30 deg/s (the clip turns the body too)
    "walk": 16.0,
    "walk_circle": 16.0,
    "walk_figure8": 22.0,
    "occlusion": 12.0,
    "sensor_moved": 16.0,  # the bump at 10 s, then 6 s to re-lock and hold
    "two_people": 22.0,
    "clock_skew": 12.0,
}
#: issue 7's calibration targets (robust method): typical and ideal presets
CALIBRATION_TARGETS = {"typical": (1.0, 50.0), "ideal": (0.05, 1.0)}
_ACTOR_GATE_M = 0.5  # a sensor body farther than this from every actor's true Spine is no actor's
#: issue 7 asks for calibration on target within 2 s: the batch fit (_batch_fit) says what those 2 s of data allow
BATCH_FIT_WINDOW_S = 2.0
#: ... and a moved sensor to re-lock within 3 s: the batch fit of those 3 s after the bump
RELOCK_WINDOW_S = 3.0
_AFTER_BUMP_S = 0.1
_REPLAY_LATENCY_NS = 30_000_000
_REPLAY_PING_NS = 500_000_000


@dataclass(frozen=True)
class SimulationSpec:
    """What to simulate. rig: preset name or TOML path; motion: "default" (the CMU clip), "procedural" or a BVH
    path; duration_s: None for the scenario's default (DEFAULT_DURATION_S)."""

    rig: str = "arc3"
    scenario: str = "turntable"
    preset: str = "typical"
    seed: int = 0
    motion: str = "default"
    duration_s: float | None = None
    settle_s: float = 2.0
    encode: bool = False

    @property
    def run_s(self) -> float:
        return self.duration_s if self.duration_s is not None else DEFAULT_DURATION_S.get(self.scenario, 12.0)


@dataclass
class Evaluation:
    """summary: the JSON-ready result (docs/evaluation.md); series: arrays for plots (not in the JSON)."""

    summary: dict[str, Any]
    series: dict[str, Any] = field(default_factory=dict)


def engine_config(
    calibration: str = "robust",
    merge: str = "weighted",
    flip_repair: bool = True,
    smoothing: bool = False,
    potential_references: Sequence[str] = (),
    ray_bias_mm: float = 0.0,
) -> EngineConfig:
    return EngineConfig(calibration_method=calibration, merge_mode=merge, flip_repair=flip_repair,
                        smoothing=smoothing, potential_references=tuple(potential_references),
                        ray_bias_mm=ray_bias_mm)  # fmt: skip


def simulated_ray_bias_mm(rig: str, preset_name: str) -> float:
    """The ray bias an engine fed by the simulated rig's trackers corrects: theirs (the preset's, typical 20 mm and
    ideal 0, with the rig file's overrides; their mean), as a user sets `ray_bias_mm` for the trackers they have."""
    from mocap_node.sim import load_rig

    return load_rig(rig).ray_bias_mm(preset_name)


class _RecordingEngine(FusionEngine):
    """The engine, keeping each tick's aligned sensor skeletons (their own frames, before flip repair) for the
    single-sensor baselines, and advancing an optional progress callback."""

    def __init__(self, config: EngineConfig, on_tick: Callable[[], None] | None = None) -> None:
        super().__init__(config)
        #: per tick (sensor slot, body id, joints (N, 20, 3), status (N, 20)) of the aligned skeletons
        self.aligned_history: list[
            tuple[npt.NDArray[np.intp], npt.NDArray[np.intp], FloatArray, npt.NDArray[np.int8]]
        ] = []
        self._on_tick = on_tick

    def tick(self, t_tick_hub_ns: int | None = None) -> FusedTick:
        result = super().tick(t_tick_hub_ns)
        aligned = self.last_aligned
        if aligned is None:
            self.aligned_history.append(
                (np.zeros(0, np.intp), np.zeros(0, np.intp), np.zeros((0, 20, 3)), np.zeros((0, 20), np.int8))
            )
        else:
            self.aligned_history.append(
                (aligned.sensor_index.copy(), aligned.body_id.copy(), aligned.joints_m.copy(), aligned.status.copy())
            )
        if self._on_tick is not None:
            self._on_tick()
        return result


def _progress(total: int, enabled: bool, label: str) -> tuple[Callable[[], None] | None, Callable[[], None]]:
    if not enabled:
        return None, lambda: None
    from tqdm import tqdm

    bar = tqdm(total=total, desc=label, unit="tick", leave=False)
    return (lambda: bar.update(1)), bar.close


# --- JSON helpers -----------------------------------------------------------------------------------------------
def _num(value: Any, digits: int = 3) -> float | None:
    value = float(value)
    return round(value, digits) if math.isfinite(value) else None


def json_ready(value: Any) -> Any:
    """value with every non-finite float replaced by None (JSON has no NaN), recursively."""
    if isinstance(value, dict):
        return {k: json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_ready(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _matrix(m: FloatArray) -> list[list[float | None]]:
    return [[_num(v, 6) for v in row] for row in np.asarray(m, dtype=np.float64).tolist()]


def _transform(points: FloatArray, transform: FloatArray) -> FloatArray:
    """points (..., 3) through one (4, 4)."""
    return np.asarray(points @ transform[:3, :3].T + transform[:3, 3], dtype=np.float64)


def _sensor_section(engine: FusionEngine) -> dict[str, Any]:
    return {
        c.sensor_id: {
            "world_from_sensor": _matrix(c.world_from_sensor),
            "state": c.state.value,
            "residual_mm": _num(c.residual_mm),
            "joints_used": int(c.joints_used),
            "frames_used": int(c.frames_used),
            "method": c.method,
        }
        for c in engine.calibration()
    }


def _cost_section(engine: FusionEngine) -> dict[str, Any]:
    costs = engine.stage_costs_ns() / 1e6
    if not len(costs):
        return {}
    return {
        name: {"p50_ms": _num(np.percentile(costs[:, k], 50), 4), "p99_ms": _num(np.percentile(costs[:, k], 99), 4)}
        for k, name in enumerate(STAGES)
    }


def _config_section(config: EngineConfig) -> dict[str, Any]:
    keep = ("output_rate_hz", "calibration_method", "merge_mode", "flip_repair", "smoothing", "potential_references",
            "ray_bias_mm")
    raw = asdict(config)
    return {k: (list(raw[k]) if isinstance(raw[k], tuple) else raw[k]) for k in keep}


# --- per-tick extraction ----------------------------------------------------------------------------------------
def _per_sensor_views(ticks: Sequence[FusedTick], sensor_ids: Sequence[str]) -> dict[str, Any]:
    """(T, S, 4, 4) estimated world_from_sensor, (T, S) states, (T, S) mirrored flags."""
    n, s = len(ticks), len(sensor_ids)
    where = {sid: k for k, sid in enumerate(sensor_ids)}
    world = np.full((n, s, 4, 4), np.nan)
    state = np.full((n, s), CalibrationState.UNCALIBRATED.value, dtype=object)
    mirrored = np.zeros((n, s), dtype=bool)
    for i, tick in enumerate(ticks):
        for view in tick.sensors:
            k = where.get(view.sensor_id)
            if k is None:
                continue
            world[i, k] = view.calibration.world_from_sensor
            state[i, k] = view.calibration.state.value
            mirrored[i, k] = view.mirrored
    return {"world": world, "state": state, "mirrored": mirrored}


def _fused_of_person(ticks: Sequence[FusedTick], person_id: int) -> FloatArray:
    """(T, 20, 3) one person's fused joints (engine world), NaN where absent."""
    out = np.full((len(ticks), 20, 3), np.nan)
    for i, tick in enumerate(ticks):
        for p in tick.persons:
            if p.person_id == person_id:
                out[i] = p.joints_m
    return out


def _agreement(ticks: Sequence[FusedTick], sensor_ids: Sequence[str]) -> dict[str, Any]:
    """Per sensor: median distance of its (repaired, world) joints to its person's fused skeleton, and how often
    its left/right agrees with the fused skeleton's. Over every tick and matched body."""
    pairs: dict[str, tuple[list[FloatArray], list[FloatArray]]] = {s: ([], []) for s in sensor_ids}
    for tick in ticks:
        fused = {p.person_id: p.joints_m for p in tick.persons}
        for view in tick.sensors:
            if view.sensor_id not in pairs:
                continue
            for b, pid in enumerate(view.person_of_body.tolist()):
                if pid in fused and np.isfinite(view.joints_world_m[b]).any():
                    pairs[view.sensor_id][0].append(view.joints_world_m[b])
                    pairs[view.sensor_id][1].append(fused[pid])
    out: dict[str, Any] = {}
    for sid, (mine, theirs) in pairs.items():
        if not mine:
            out[sid] = {"median_mm": None, "left_right_consistent": None, "samples": 0}
            continue
        sensor_m, fused_m = np.stack(mine), np.stack(theirs)
        out[sid] = {
            "median_mm": _num(metrics.agreement_mm(sensor_m, fused_m), 2),
            "left_right_consistent": _num(metrics.rate(metrics.left_right_consistent(sensor_m, fused_m)), 4),
            "samples": len(mine),
        }
    return out


def _primary_person(ticks: Sequence[FusedTick]) -> int | None:
    counts: dict[int, int] = {}
    for tick in ticks:
        for p in tick.persons:
            counts[p.person_id] = counts.get(p.person_id, 0) + 1
    return max(counts, key=lambda k: (counts[k], -k)) if counts else None


def _without_truth(ticks: Sequence[FusedTick], sensor_ids: Sequence[str], rate_hz: float,
                   views: dict[str, Any]) -> dict[str, Any]:  # fmt: skip
    """The metrics that need no ground truth (also reported for simulated runs)."""
    primary = _primary_person(ticks)
    fused = _fused_of_person(ticks, primary) if primary is not None else np.full((0, 20, 3), np.nan)
    stability = {}
    for k, sid in enumerate(sensor_ids):
        locked = np.flatnonzero(views["state"][:, k] == CalibrationState.LOCKED.value)
        series = views["world"][locked[0]:, k] if len(locked) else views["world"][:0, k]
        stability[sid] = {key: (_num(v, 4) if isinstance(v, float) else v)
                          for key, v in metrics.extrinsics_stability(series).items()}  # fmt: skip
    present = np.isfinite(fused).any(axis=(1, 2)) if len(fused) else np.zeros(0, dtype=bool)
    return {
        "primary_person": primary,
        "person_coverage": _num(metrics.rate(present), 4),
        "agreement": _agreement(ticks, sensor_ids),
        "extrinsics_stability": stability,
        "bone_length_std_mm": _num(metrics.bone_length_std_mm(fused), 3),
        "jitter_mps2": _num(metrics.jitter_mps2(fused, 1.0 / rate_hz), 3),
        "fused_side_swaps": metrics.fused_side_swaps(fused[present]) if present.any() else 0,
    }


# --- the simulated case -----------------------------------------------------------------------------------------
def _actor_rows(
    run: OfflineRun, engine: _RecordingEngine, sensor_ids: Sequence[str], actor_roots: FloatArray
) -> npt.NDArray[np.intp]:
    """(S, T, A) which row of each tick's aligned skeletons (engine.aligned_history) stands for each actor in each
    sensor's view, -1 for none: the sensor body nearest the actor's true Spine (within 0.5 m) through the sensor's
    true extrinsics."""
    n_ticks, n_actors = run.truth_m.shape[:2]
    slots = engine.sensor_slots()
    out = np.full((len(sensor_ids), n_ticks, n_actors), -1, dtype=np.intp)
    where = {sid: k for k, sid in enumerate(sensor_ids)}
    poses = {sid: run.room.true_world_from_sensor(sid, int(run.t_sample_true_ns[0])) for sid in sensor_ids}
    moves = bool(run.room.scenario.sensor_moves)
    for i, (sensor_index, _, joints, _) in enumerate(engine.aligned_history[-n_ticks:]):
        for s_slot in np.unique(sensor_index).tolist():
            sid = slots[s_slot]
            k = where[sid]
            pose = run.room.true_world_from_sensor(sid, int(run.t_sample_true_ns[i])) if moves else poses[sid]
            rows = np.flatnonzero(sensor_index == s_slot)
            room = _transform(joints[rows, ROOT], pose)  # (B, 3)
            distance = np.linalg.norm(room[:, None] - actor_roots[i][None], axis=-1)  # (B, A)
            for a in range(n_actors):
                if not np.isfinite(distance[:, a]).any():
                    continue
                b = int(np.nanargmin(distance[:, a]))
                if distance[b, a] <= _ACTOR_GATE_M:
                    out[k, i, a] = rows[b]
    return out


def _single_sensor_rows(run: OfflineRun, engine: _RecordingEngine, sensor_ids: Sequence[str],
                        rows: npt.NDArray[np.intp]) -> FloatArray:
    """(S, T, A, 20, 3) each sensor's own skeleton of each actor in the room, through its true extrinsics, NaN
    where it has none; rows: _actor_rows."""
    n_sensors, n_ticks, n_actors = rows.shape
    out = np.full((n_sensors, n_ticks, n_actors, 20, 3), np.nan)
    poses = {sid: run.room.true_world_from_sensor(sid, int(run.t_sample_true_ns[0])) for sid in sensor_ids}
    moves = bool(run.room.scenario.sensor_moves)
    for i, (_, _, joints, _) in enumerate(engine.aligned_history[-n_ticks:]):
        for k, sid in enumerate(sensor_ids):
            mine = rows[k, i]
            if (mine < 0).all():
                continue
            pose = run.room.true_world_from_sensor(sid, int(run.t_sample_true_ns[i])) if moves else poses[sid]
            for a in np.flatnonzero(mine >= 0).tolist():
                out[k, i, a] = _transform(joints[mine[a]], pose)
    return out


def _moved_at_s(room: SimulatedRoom) -> dict[str, float]:
    """{sensor_id: when it is bumped (s of room time)} of the scenario's sensor moves."""
    return {room.rig.sensors[room._move_index(m.sensor)].sensor_id: m.at_s for m in room.scenario.sensor_moves}


def _pair_fit(
    history: Sequence[tuple[npt.NDArray[np.intp], npt.NDArray[np.intp], FloatArray, npt.NDArray[np.int8]]],
    rows: npt.NDArray[np.intp], swapped: npt.NDArray[np.bool_], k: int, partner: int, ticks: npt.NDArray[np.intp],
) -> tuple[FloatArray | None, int]:  # fmt: skip
    """(partner_from_sensor (4, 4) or None, joints used): one rigid fit (metrics.rigid_fit) of every joint sensor
    k and the partner both track at `ticks`, from the views of each actor whose labels are right (swapped: (S,
    T, A), the oracle's), onto the partner's. None where there are none to fit (fewer than three, or on a line)."""
    source, target = [], []
    for i in ticks.tolist():
        _, _, joints, status = history[i]
        for a in np.flatnonzero((rows[k, i] >= 0) & (rows[partner, i] >= 0)).tolist():
            if swapped[k, i, a] or swapped[partner, i, a]:
                continue
            mine, theirs = rows[k, i, a], rows[partner, i, a]
            both = (status[mine] == JointStatus.TRACKED) & (status[theirs] == JointStatus.TRACKED)
            source.append(joints[mine][both])
            target.append(joints[theirs][both])
    used = int(sum(len(p) for p in source))
    if not used:
        return None, 0
    try:
        return metrics.rigid_fit(np.concatenate(source), np.concatenate(target)), used
    except ValueError:  # too few, not finite, or on a line
        return None, used


def _batch_fit(
    run: OfflineRun, engine: _RecordingEngine, sensor_ids: Sequence[str], anchor_k: int, rows: npt.NDArray[np.intp],
    singles: FloatArray, t_s: FloatArray, window_s: float = BATCH_FIT_WINDOW_S,
) -> dict[str, dict[str, dict[str, Any]]]:  # fmt: skip
    """What the data allow an estimator that already knew which views are mirrored (the ground truth says), per
    sensor: {"batch_fit_2s": ...} for each non-anchor sensor, one rigid fit (_pair_fit) of the first window_s
    onto the anchor, its error as the sensor's pose error (rotation deg, translation mm) and the joints used;
    and for a sensor moved during the run {"batch_fit_after_move": ...}, the same fit of the RELOCK_WINDOW_S
    after the bump onto the unmoved sensor with the most joints in common, its error as the error of the pose
    relative to that sensor (true poses after the bump), and the sensor it took. The errors None where no joints
    are to fit (no unmirrored view of an actor at the same time, fewer than three joints, or on a line)."""
    n_ticks = rows.shape[1]
    history = engine.aligned_history[-n_ticks:]
    swapped = metrics.labels_swapped(singles, run.truth_m[None])  # (S, T, A)
    room = run.room
    t0 = int(run.t_sample_true_ns[0])
    out: dict[str, dict[str, dict[str, Any]]] = {sid: {} for sid in sensor_ids}

    def entry(fit: FloatArray | None, used: int, partner_pose: FloatArray, truth: FloatArray) -> dict[str, Any]:
        if fit is None:
            return {"rotation_error_deg": None, "translation_error_mm": None, "joint_pairs": used}
        rotation, translation = metrics.rigid_error(partner_pose @ fit, truth)
        return {"rotation_error_deg": _num(rotation, 4), "translation_error_mm": _num(translation, 2),
                "joint_pairs": used}  # fmt: skip

    first = np.flatnonzero(t_s <= window_s)
    anchor_pose = room.true_world_from_sensor(sensor_ids[anchor_k], t0)
    for k, sid in enumerate(sensor_ids):
        if k != anchor_k:
            fit, used = _pair_fit(history, rows, swapped, k, anchor_k, first)
            out[sid]["batch_fit_2s"] = entry(fit, used, anchor_pose, room.true_world_from_sensor(sid, t0))
    moves = _moved_at_s(room)
    for sid, at_s in moves.items():
        k = sensor_ids.index(sid)
        # (from a tick after the bump whose skeletons are interpolated between frames both after it)
        after = np.flatnonzero((t_s >= at_s + _AFTER_BUMP_S) & (t_s <= at_s + RELOCK_WINDOW_S))
        if not len(after):
            continue
        t_end = int(run.t_sample_true_ns[after[-1]])
        fits = [(*_pair_fit(history, rows, swapped, k, j, after), j)
                for j, other in enumerate(sensor_ids) if other != sid and other not in moves]  # fmt: skip
        if not fits:
            continue
        fit, used, j = max(fits, key=lambda f: f[1])
        out[sid]["batch_fit_after_move"] = {
            **entry(fit, used, room.true_world_from_sensor(sensor_ids[j], t_end), room.true_world_from_sensor(sid, t_end)),
            "partner": sensor_ids[j],
        }
    return out


def room_from_world(run: OfflineRun) -> FloatArray:
    """(4, 4) the engine's world frame onto the room's: the first tick's (mocap_hub.offline maps it through the
    anchor's true pose at each tick; the engine holds its world fixed, so once is right, and a bumped anchor
    then shows as the anchor's own calibration error instead of moving the whole world). NaN if never known."""
    finite = np.flatnonzero(np.all(np.isfinite(run.world_true_from_world_est.reshape(-1, 16)), axis=1))
    return run.world_true_from_world_est[finite[0]].copy() if len(finite) else np.full((4, 4), np.nan)


def _fused_rows(run: OfflineRun, room_from: FloatArray) -> tuple[FloatArray, list[dict[int, int]]]:
    """(T, A, 20, 3) the fused skeleton standing for each actor in the room (NaN where none), and the per-tick
    {person_id: actor} matches (Hungarian assignment on the Spine, room frame)."""
    n_ticks, n_actors = run.truth_m.shape[:2]
    room = np.full((n_ticks, n_actors, 20, 3), np.nan)
    matches: list[dict[int, int]] = []
    for i in range(n_ticks):
        persons = run.ticks[i].persons
        if not persons or not np.all(np.isfinite(room_from)):
            matches.append({})
            continue
        placed = _transform(np.stack([p.joints_m for p in persons]), room_from)  # (P, 20, 3)
        cost = np.linalg.norm(placed[:, None, ROOT] - run.truth_m[i][None, :, ROOT], axis=-1)
        rows, cols = linear_sum_assignment(np.where(np.isfinite(cost), cost, 1e6))
        match = {persons[r].person_id: int(c) for r, c in zip(rows, cols, strict=True) if np.isfinite(cost[r, c])}
        matches.append(match)
        for r, c in zip(rows, cols, strict=True):
            if np.isfinite(cost[r, c]):
                room[i, c] = placed[r]
    return room, matches


def _accuracy(errors: FloatArray) -> dict[str, Any]:
    """errors: (R, 20) metres (NaN: no joint; the error figures leave those out, missing_joints counts them among
    the rows with a skeleton)."""
    covered = np.isfinite(errors).any(axis=1)
    return {
        "mpjpe_mm": _num(metrics.mpjpe_mm(errors), 2),
        "pck_10cm": _num(metrics.pck(errors), 4),
        "per_group_mm": {k: _num(v, 2) for k, v in metrics.mpjpe_per_group_mm(errors).items()},
        "coverage": _num(float(np.isfinite(errors).any(axis=1).mean()) if len(errors) else math.nan, 4),
        "missing_joints": _num(float(np.isnan(errors[covered]).mean()) if covered.any() else math.nan, 5),
    }


def _calibration_section(
    run: OfflineRun, sensor_ids: Sequence[str], views: dict[str, Any], t_s: FloatArray, method: str, preset: str,
) -> tuple[dict[str, Any], dict[str, FloatArray]]:  # fmt: skip
    """Per sensor: calibration error over time (in the room, through the anchor's true pose), time to lock, time
    to reach and hold issue 7's accuracy targets, re-lock time after a bump."""
    n = len(t_s)
    est_room = np.einsum("ij,tsjk->tsik", room_from_world(run), views["world"])
    truth = np.stack([np.stack([run.room.true_world_from_sensor(sid, int(t)) for sid in sensor_ids])
                      for t in run.t_sample_true_ns]) if n else np.zeros((0, len(sensor_ids), 4, 4))  # fmt: skip
    rotation_deg, translation_mm = metrics.rigid_error(est_room, truth)
    max_deg, max_mm = CALIBRATION_TARGETS.get(preset, CALIBRATION_TARGETS["typical"])
    anchor = run.engine.world_anchor
    moves = _moved_at_s(run.room)
    out: dict[str, Any] = {}
    for k, sid in enumerate(sensor_ids):
        rot, trans = rotation_deg[:, k], translation_mm[:, k]
        ok = (rot <= max_deg) & (trans <= max_mm)
        locked = views["state"][:, k] == CalibrationState.LOCKED.value
        entry: dict[str, Any] = {
            "anchor": sid == anchor,
            "final_state": views["state"][-1, k] if n else None,
            "time_to_lock_s": _num(metrics.time_to_first_s(t_s, locked, since_s=0.0), 3),
            "time_to_target_s": _num(metrics.time_to_hold_s(t_s, ok, since_s=0.0), 3),
            "target_deg_mm": [max_deg, max_mm],
            "final_rotation_error_deg": _num(rot[-1], 4) if n else None,
            "final_translation_error_mm": _num(trans[-1], 2) if n else None,
            "median_rotation_error_deg": _num(np.nanmedian(rot) if np.isfinite(rot).any() else math.nan, 4),
            "median_translation_error_mm": _num(np.nanmedian(trans) if np.isfinite(trans).any() else math.nan, 2),
            "method": method,
        }
        held = t_s >= 2.0
        if sid in moves:
            at = moves[sid]
            entry["moved_at_s"] = at
            entry["relock_s"] = _num(metrics.time_to_hold_s(t_s, ok, since_s=at), 3)
            held &= (t_s < at) | (t_s >= at + 3.0)
        # issue 7: "within 2 s ... and holds it": the worst error from 2 s on (sparing 3 s after a bump)
        entry["max_rotation_error_after_2s_deg"] = _num(np.nanmax(rot[held]) if np.isfinite(rot[held]).any() else math.nan, 4)
        entry["max_translation_error_after_2s_mm"] = _num(np.nanmax(trans[held]) if np.isfinite(trans[held]).any() else math.nan, 2)
        out[sid] = entry
    return out, {"rotation_deg": rotation_deg, "translation_mm": translation_mm}


def _paper_5_1(
    singles: FloatArray, views: dict[str, Any], run: OfflineRun, engine: _RecordingEngine,
    sensor_ids: Sequence[str], anchor_k: int,
) -> tuple[dict[str, Any], dict[str, FloatArray]]:  # fmt: skip
    """Section 5.1: each child sensor's skeleton (actor 0) synced into the reference's frame with the true
    extrinsics (B, input-time calibration) and with the runtime calibration (C), percent error of its
    joint-to-root distances against the reference skeleton's, per frame and over the first 100 frames."""
    n_ticks = len(run.ticks)
    room_from = room_from_world(run)
    reference = singles[anchor_k, :, 0]  # the reference sensor's own skeleton, room frame (true pose)
    slots = engine.sensor_slots()
    out: dict[str, Any] = {}
    series: dict[str, FloatArray] = {}
    for k, sid in enumerate(sensor_ids):
        if k == anchor_k:
            continue
        synced_b = singles[k, :, 0]
        # C: the same local skeleton through the estimated calibration, then the engine world onto the room
        synced_c = np.full((n_ticks, 20, 3), np.nan)
        for i, (sensor_index, _, joints, _) in enumerate(engine.aligned_history[-n_ticks:]):
            if not np.isfinite(synced_b[i]).any():
                continue
            rows = np.flatnonzero(np.array([slots[j] == sid for j in sensor_index.tolist()], dtype=bool))
            if not len(rows):
                continue
            transform = room_from @ views["world"][i, k]
            if not np.all(np.isfinite(transform)):
                continue
            # the body the true extrinsics put on actor 0
            candidates = _transform(joints[rows], transform)
            d = np.linalg.norm(candidates[:, ROOT] - synced_b[i, ROOT], axis=-1)
            synced_c[i] = candidates[int(np.argmin(d))]
        b = metrics.root_distance_error_pct(synced_b, reference)
        c = metrics.root_distance_error_pct(synced_c, reference)
        # the same against the true skeleton (the simulator has it; the paper had not)
        truth0 = run.truth_m[:, 0]
        b_true = metrics.root_distance_error_pct(synced_b, truth0)
        c_true = metrics.root_distance_error_pct(synced_c, truth0)
        c_from = np.flatnonzero(np.isfinite(c))
        start = int(c_from[0]) if len(c_from) else 0
        out[sid] = {
            "input_time_B": {"mean_100_pct": _num(metrics.first_n_mean(b[start:]), 3),
                             "mean_pct": _num(float(metrics._nanmean(b)), 3),
                             "vs_truth_mean_100_pct": _num(metrics.first_n_mean(b_true[start:]), 3)},
            "runtime_C": {"mean_100_pct": _num(metrics.first_n_mean(c), 3),
                          "mean_pct": _num(float(metrics._nanmean(c)), 3),
                          "vs_truth_mean_100_pct": _num(metrics.first_n_mean(c_true), 3)},
            "from_s": _num(float(run.t_sample_true_ns[start] - run.room.epoch_true_ns) / 1e9, 3) if len(c_from) else None,
        }  # fmt: skip
        series[sid] = np.stack([b, c])
    return out, series


def _clock_section(run: OfflineRun, t_s: FloatArray) -> dict[str, Any]:
    """How far each aligned skeleton's true capture time is from the tick's true sample time, after 5 s."""
    errors = []
    for i, source in enumerate(run.aligned):
        if t_s[i] < 5.0 or not len(source.t_true_ns):
            continue
        use = source.interpolated & np.isfinite(source.t_true_ns)
        errors.append(np.abs(source.t_true_ns[use] - float(run.t_sample_true_ns[i])) / 1e6)
    e = np.concatenate(errors) if errors else np.zeros(0)
    if not len(e):
        return {"samples": 0, "p50_ms": None, "p99_ms": None, "max_ms": None}
    return {"samples": len(e), "p50_ms": _num(np.percentile(e, 50), 4), "p99_ms": _num(np.percentile(e, 99), 4),
            "max_ms": _num(e.max(), 4)}  # fmt: skip


def run_simulation(
    spec: SimulationSpec, config: EngineConfig | None = None, progress: bool = False
) -> Evaluation:
    """Simulate spec's room through a fresh engine with config; every metric with ground truth (docs/evaluation.md)."""
    config = config or EngineConfig()
    room = SimulatedRoom(spec.rig, Scenario.named(spec.scenario, motion=spec.motion), preset=spec.preset,
                         seed=spec.seed)  # fmt: skip
    n_ticks = round(spec.run_s * config.output_rate_hz)
    label = f"{Path(spec.rig).stem}/{spec.scenario}/{spec.preset}"
    on_tick, close = _progress(n_ticks, progress, label)
    engine = _RecordingEngine(config, on_tick)
    try:
        run = run_offline(room, engine, spec.run_s, encode=spec.encode, seed=spec.seed)
    finally:
        close()
    return evaluate_run(run, engine, spec)


def evaluate_run(run: OfflineRun, engine: _RecordingEngine, spec: SimulationSpec) -> Evaluation:
    sensor_ids = list(run.room.sensor_ids)
    config = engine.config
    n_ticks, n_actors = run.truth_m.shape[:2]
    t_s = (run.t_sample_true_ns - run.room.epoch_true_ns) / 1e9
    views = _per_sensor_views(run.ticks, sensor_ids)
    anchor = engine.world_anchor
    anchor_k = sensor_ids.index(anchor) if anchor in sensor_ids else 0
    truth = run.truth_m  # (T, A, 20, 3)
    fused_room, matches = _fused_rows(run, room_from_world(run))
    actor_rows = _actor_rows(run, engine, sensor_ids, truth[:, :, ROOT])  # (S, T, A)
    singles = _single_sensor_rows(run, engine, sensor_ids, actor_rows)  # (S, T, A, 20, 3)

    settled = t_s >= spec.settle_s
    anchor_position = run.room.true_world_from_sensor(sensor_ids[anchor_k], 0)[:3, 3]
    yaw = np.stack([metrics.yaw_to_sensor_deg(truth[:, a], anchor_position) for a in range(n_actors)], axis=1)

    def rows(x: npt.NDArray[Any]) -> npt.NDArray[Any]:  # (T, A, ...) settled ticks -> (R, ...)
        return x[settled].reshape(-1, *x.shape[2:])

    fused_err = metrics.joint_errors_m(fused_room, truth)  # (T, A, 20)
    single_err = metrics.joint_errors_m(singles, truth[None])  # (S, T, A, 20)
    frame_single = metrics._nanmean(single_err, axis=-1)  # (S, T, A)
    any_single = np.asarray(np.isfinite(frame_single).any(axis=0))
    best_k = np.argmin(np.where(np.isfinite(frame_single), frame_single, np.inf), axis=0)  # (T, A)
    best_err = np.take_along_axis(single_err, best_k[None, ..., None], axis=0)[0]
    best_err = np.where(any_single[..., None], best_err, np.nan)
    ref_err = single_err[anchor_k]
    fused_mirror = metrics.mirrored_frames(fused_room.reshape(-1, 20, 3), truth.reshape(-1, 20, 3)).reshape(n_ticks, n_actors)
    ref_mirror = metrics.mirrored_frames(singles[anchor_k].reshape(-1, 20, 3), truth.reshape(-1, 20, 3)).reshape(n_ticks, n_actors)

    fused_bins = metrics.yaw_bins(rows(fused_err), rows(yaw), rows(fused_mirror))
    ref_bins = metrics.yaw_bins(rows(ref_err), rows(yaw), rows(ref_mirror))
    best_bins = metrics.yaw_bins(rows(best_err), rows(yaw))
    face_on_ref = metrics.face_on_mpjpe_mm(ref_bins)
    threshold = metrics.RELIABLE_FACTOR * face_on_ref
    fused_range = metrics.reliability_range(fused_bins, threshold)
    ref_range = metrics.reliability_range(ref_bins, threshold)
    face_on_fused = metrics.face_on_mpjpe_mm(fused_bins)

    calibration, calibration_series = _calibration_section(run, sensor_ids, views, t_s, config.calibration_method,
                                                           spec.preset)  # fmt: skip
    for sid, fits in _batch_fit(run, engine, sensor_ids, anchor_k, actor_rows, singles, t_s).items():
        calibration[sid].update(fits)
    paper_5_1, paper_series = _paper_5_1(singles, views, run, engine, sensor_ids, anchor_k)
    fused_actor0 = fused_room[:, 0]
    dt_s = 1.0 / config.output_rate_hz
    stats = engine.stats()
    summary: dict[str, Any] = {
        "schema": list(SCHEMA),
        "kind": "simulation",
        "input": {
            "rig": spec.rig, "scenario": spec.scenario, "preset": spec.preset, "seed": spec.seed,
            "motion": spec.motion, "duration_s": spec.run_s, "settle_s": spec.settle_s, "encode": spec.encode,
            "engine": _config_section(config),
        },
        "ticks": n_ticks,
        "frames": run.frames,
        "actors": n_actors,
        "reference_sensor": sensor_ids[anchor_k],
        "accuracy": {
            "fused": _accuracy(rows(fused_err)),
            "reference_alone": _accuracy(rows(ref_err)),
            "best_single": _accuracy(rows(best_err)),
        },
        "per_yaw_bin": {"fused": fused_bins.to_json(), "reference_alone": ref_bins.to_json(),
                        "best_single": best_bins.to_json()},
        "reliability": {
            "face_on_reference_mm": _num(face_on_ref, 2),
            "face_on_fused_mm": _num(face_on_fused, 2),
            "face_on_ratio": _num(face_on_fused / face_on_ref if face_on_ref else math.nan, 4),
            "threshold_mm": _num(threshold, 2),
            "fused": fused_range.to_json(),
            "reference_alone": ref_range.to_json(),
        },
        "paper_5_3": {"single_sensor_deg": ref_range.half_width_deg, "fused_deg": fused_range.half_width_deg},
        "mirrored_frame_rate": {"fused": _num(metrics.rate(rows(fused_mirror)[np.isfinite(rows(fused_err)).any(axis=1)]), 5),
                                "reference_alone": _num(metrics.rate(rows(ref_mirror)[np.isfinite(rows(ref_err)).any(axis=1)]), 5),
                                "fused_frames": int(np.count_nonzero(fused_mirror))},
        "jitter_mps2": {"fused": _num(metrics.jitter_mps2(fused_actor0[settled], dt_s), 3),
                        "truth": _num(metrics.jitter_mps2(truth[settled, 0], dt_s), 3)},
        "bone_length_std_mm": _num(metrics.bone_length_std_mm(fused_actor0[settled]), 3),
        "calibration": calibration,
        "paper_5_1": paper_5_1,
        "clock": _clock_section(run, t_s),
        "id_swaps": metrics.id_swaps(matches),
        # (a ghost: a person only a sensor with a wrong pose places, beside the actor it sees)
        "extra_person_ticks": sum(len(tick.persons) > n_actors for tick in run.ticks),
        "flips": stats.get("flips"),
        "reference_switches": stats.get("reference_switches"),
        "late_frames": stats.get("late_frames"),
        "without_truth": _without_truth(run.ticks, sensor_ids, config.output_rate_hz, views),
        "cost_ms": _cost_section(engine),
        "sensors": _sensor_section(engine),
    }
    series = {
        "t_s": t_s, "sensor_ids": sensor_ids, "yaw_deg": yaw[:, 0],
        "fused_frame_mpjpe_mm": metrics.frame_mpjpe_mm(fused_err[:, 0]),
        "reference_frame_mpjpe_mm": metrics.frame_mpjpe_mm(ref_err[:, 0]),
        "bins": {"fused": fused_bins, "reference_alone": ref_bins, "best_single": best_bins},
        "threshold_mm": threshold,
        "calibration": calibration_series,
        "paper_5_1": paper_series,
    }  # fmt: skip
    return Evaluation(json_ready(summary), series)


# --- replay files (no ground truth) -----------------------------------------------------------------------------
@dataclass
class _ReplayInput:
    infos: dict[str, SensorInfo]
    frames: list[SensorFrame]
    known_world_from_sensor: dict[str, FloatArray]
    #: corrupt JSON Lines lines skipped, all files together (each logged with its file and line)
    bad_lines: int = 0


def _known_transform(path: Path, sensor_id: str, truth: Any) -> FloatArray:
    """world_from_sensor from a sensor line's truth_sensor_from_recorded (a rigid 4x4); ValueError naming the file
    and sensor otherwise (a bare "Singular matrix" said neither)."""
    try:
        matrix = np.asarray(truth, dtype=np.float64)
        if matrix.shape != (4, 4) or not np.isfinite(matrix).all():
            raise ValueError(f"a finite 4x4 matrix is wanted, got shape {matrix.shape}")
        return np.asarray(np.linalg.inv(matrix), dtype=np.float64)
    except (ValueError, TypeError, np.linalg.LinAlgError) as error:
        raise ValueError(f"{path}: sensor {sensor_id!r}: truth_sensor_from_recorded: {error}") from None


def _load_replay(paths: Sequence[str | Path]) -> _ReplayInput:
    from mocap_node.sources.importformat import BadLines, frame_records, list_sensors, sensor_frame
    from mocap_node.sources.replay import NtuReplaySource, ntu_bodies

    infos: dict[str, SensorInfo] = {}
    frames: list[SensorFrame] = []
    known: dict[str, FloatArray] = {}
    bad_lines = 0
    for raw in paths:
        path = Path(raw)
        if not path.is_file():
            raise FileNotFoundError(f"eval: no such replay file {path}")
        if path.name.endswith(".skeleton"):
            source = NtuReplaySource(path)
            info = source.info
            infos[info.sensor_id] = info
            for index, bodies in enumerate(ntu_bodies(source.sequence)):
                frames.append(SensorFrame(info.sensor_id, source.sequence.t_frame_ns(index), bodies))
            continue
        for description in list_sensors(path):
            infos[description.info.sensor_id] = description.info
            truth = description.extra.get("truth_sensor_from_recorded")
            if truth is not None:
                # the recorded frame is the unmoved sensor's: world_from_sensor = inv(sensor_from_recorded)
                known[description.info.sensor_id] = _known_transform(path, description.info.sensor_id, truth)
        # list_sensors passes over the bad lines; this read reports them (docs/import-format.md promises it)
        report = BadLines("eval")
        frames.extend(sensor_frame(record) for record in frame_records(path, on_error=report))
        report.log_total(str(path))
        bad_lines += report.count
    frames.sort(key=lambda f: (f.t_capture_ns, f.sensor_id))
    return _ReplayInput(infos, frames, known, bad_lines)


def _hello(info: SensorInfo) -> protocol.Hello:
    return protocol.Hello(node_id=f"replay-{info.sensor_id}", sensor_id=info.sensor_id, sensor_model=info.model,
                          topology=info.topology, software_version="eval", rate_hz=info.rate_hz,
                          tilt_deg=info.tilt_deg, fov_deg=info.fov_deg, depth_range_m=info.depth_range_m)  # fmt: skip


def _known_transform_errors(
    known: dict[str, FloatArray], anchor: str | None, sensor_ids: Sequence[str], views: dict[str, Any]
) -> dict[str, Any]:
    """Recovered vs known world_from_sensor, both relative to the anchor (the world frames may differ by the
    anchor's levelling): at the end, at the last tick the sensor was locked, and the median over locked ticks."""
    if not known or anchor is None or anchor not in known or anchor not in sensor_ids:
        return {}
    a = list(sensor_ids).index(anchor)
    out: dict[str, Any] = {}
    for k, sid in enumerate(sensor_ids):
        if sid == anchor or sid not in known:
            continue
        true_rel = np.linalg.inv(known[anchor]) @ known[sid]
        world = views["world"]
        est_rel = np.linalg.inv(np.where(np.isfinite(world[:, a]), world[:, a], np.eye(4))) @ world[:, k]
        rot, trans = metrics.rigid_error(est_rel, true_rel)
        locked = np.flatnonzero(views["state"][:, k] == CalibrationState.LOCKED.value)
        entry: dict[str, Any] = {
            "final_state": views["state"][-1, k] if len(world) else None,
            "final_rotation_error_deg": _num(rot[-1], 3) if len(rot) else None,
            "final_translation_error_mm": _num(trans[-1], 1) if len(trans) else None,
            "locked_fraction": _num(len(locked) / len(world), 4) if len(world) else None,
        }
        if len(locked):
            entry.update({
                "last_locked_rotation_error_deg": _num(rot[locked[-1]], 3),
                "last_locked_translation_error_mm": _num(trans[locked[-1]], 1),
                "median_locked_rotation_error_deg": _num(np.nanmedian(rot[locked]), 3),
                "median_locked_translation_error_mm": _num(np.nanmedian(trans[locked]), 1),
            })
        entry["known_anchor_from_sensor"] = _matrix(true_rel)
        out[sid] = entry
    return out


def skeleton_fit(data: _ReplayInput, anchor: str, sensor_id: str) -> FloatArray | None:
    """(4, 4) anchor_from_sensor that best aligns the two sensors' skeletons over the whole file (an oracle for
    what the skeletons themselves support, to tell the engine's error from the data's): frames captured at the
    same instant, first body each, tracked uniform joints; Kabsch (scipy align_vectors), refitted once without
    the worst 20 % of the joints. None when fewer than 50 joints pair up."""
    from shared.topology import JointStatus, to_uniform, topology

    def uniform_by_time(sid: str) -> dict[int, tuple[FloatArray, npt.NDArray[np.int8]]]:
        topo = topology(data.infos[sid].topology)
        out = {}
        for f in data.frames:
            if f.sensor_id == sid and f.bodies:
                out[f.t_capture_ns] = to_uniform(f.bodies[0].joints_m, f.bodies[0].status, topo)
        return out

    a_frames, b_frames = uniform_by_time(anchor), uniform_by_time(sensor_id)
    common = sorted(set(a_frames) & set(b_frames))
    if not common:
        return None
    a = np.stack([a_frames[t][0] for t in common]).reshape(-1, 3)
    b = np.stack([b_frames[t][0] for t in common]).reshape(-1, 3)
    tracked = (np.stack([a_frames[t][1] for t in common]).reshape(-1) == JointStatus.TRACKED) & (
        np.stack([b_frames[t][1] for t in common]).reshape(-1) == JointStatus.TRACKED)
    keep = tracked & np.all(np.isfinite(a), axis=1) & np.all(np.isfinite(b), axis=1)
    a, b = a[keep], b[keep]
    if len(a) < 50:
        return None
    first = metrics.rigid_fit(b, a)
    residual = np.linalg.norm(_transform(b, first) - a, axis=1)
    inliers = residual <= np.percentile(residual, 80)
    return metrics.rigid_fit(b[inliers], a[inliers])


def run_replay(
    paths: Sequence[str | Path], config: EngineConfig | None = None, progress: bool = False,
    max_duration_s: float | None = None, keep_recorded: Sequence[str] = (),
) -> Evaluation:  # fmt: skip
    """Replay files (JSON Lines import format, NTU .skeleton, or one hub recording .mcap) through a fresh engine;
    the metrics that need no ground truth, and, where a sensor record carries `truth_sensor_from_recorded`, the
    error of the recovered transform against that known one. keep_recorded: settings a hub recording's own values
    keep (config's are not applied for them)."""
    config = config or EngineConfig()
    if len(paths) == 1 and str(paths[0]).endswith(".mcap"):
        return _run_recording(paths[0], config, progress, max_duration_s, keep_recorded)
    if len({Path(p).resolve() for p in paths}) != len(paths):
        raise ValueError(f"eval: a replay file is given twice in {', '.join(map(str, paths))}")
    data = _load_replay(paths)
    if not data.frames:
        raise ValueError(f"eval: no frames in {', '.join(map(str, paths))}")
    _check_references(config, list(data.infos))
    t0 = data.frames[0].t_capture_ns
    t_end = data.frames[-1].t_capture_ns
    if max_duration_s is not None:
        t_end = min(t_end, t0 + round(max_duration_s * 1e9))
    period = round(1e9 / config.output_rate_hz)
    n_ticks = (t_end - t0) // period + 1
    on_tick, close = _progress(int(n_ticks), progress, "replay")
    engine = _RecordingEngine(config, on_tick)
    for info in data.infos.values():
        engine.add_sensor(_hello(info))
    seq = dict.fromkeys(data.infos, 0)
    ticks: list[FusedTick] = []
    next_ping = t0 - period
    next_tick = t0 + period
    pushed = 0
    try:
        for frame in data.frames:
            t_recv = frame.t_capture_ns + _REPLAY_LATENCY_NS
            if frame.t_capture_ns > t_end:
                break
            while next_tick <= t_recv:
                while next_ping <= next_tick:
                    # the file's time base is every node's clock and the hub's: zero offset, 250 us round trip
                    for sid in data.infos:
                        engine.clock_sample(sid, next_ping, next_ping + 100_000, next_ping + 150_000,
                                            next_ping + 250_000)  # fmt: skip
                    next_ping += _REPLAY_PING_NS
                ticks.append(engine.tick(next_tick))
                next_tick += period
            message = node_frame(frame, seq[frame.sensor_id], data.infos[frame.sensor_id].topology)
            seq[frame.sensor_id] += 1
            engine.push_frame(message, t_recv)
            pushed += 1
    finally:
        close()
    sensor_ids = list(data.infos)
    evaluation = _replay_summary(engine, ticks, sensor_ids, [str(p) for p in paths], data.known_world_from_sensor,
                                 pushed, bad_lines=data.bad_lines)  # fmt: skip
    anchor = engine.world_anchor
    known = evaluation.summary["known_transform"]
    views = _per_sensor_views(ticks, sensor_ids)
    for sid, entry in known.items():
        if anchor is None:
            break
        fitted = skeleton_fit(data, anchor, sid)
        if fitted is None:
            continue
        true_rel = np.linalg.inv(data.known_world_from_sensor[anchor]) @ data.known_world_from_sensor[sid]
        rot, trans = metrics.rigid_error(fitted, true_rel)
        entry["skeleton_fit_vs_known"] = {"rotation_error_deg": _num(rot, 3), "translation_error_mm": _num(trans, 1)}
        k, a = sensor_ids.index(sid), sensor_ids.index(anchor)
        locked = np.flatnonzero(views["state"][:, k] == CalibrationState.LOCKED.value)
        if len(locked):
            est = np.linalg.inv(views["world"][locked, a]) @ views["world"][locked, k]
            rot_e, trans_e = metrics.rigid_error(est, fitted)
            entry["engine_vs_skeleton_fit"] = {"median_locked_rotation_error_deg": _num(np.nanmedian(rot_e), 3),
                                               "median_locked_translation_error_mm": _num(np.nanmedian(trans_e), 1)}  # fmt: skip
    return evaluation


def _check_references(config: EngineConfig, sensor_ids: list[str]) -> None:
    unknown = sorted(set(config.potential_references) - set(sensor_ids))
    if unknown:
        raise ValueError(f"eval: potential references {unknown} are not sensors of the replay; it has {sensor_ids}")


def _run_recording(path: str | Path, config: EngineConfig, progress: bool,
                   max_duration_s: float | None = None, keep_recorded: Sequence[str] = ()) -> Evaluation:
    from mocap_hub.recording import replay

    options = {"calibration_method": config.calibration_method, "merge_mode": config.merge_mode,
               "flip_repair": config.flip_repair, "smoothing": config.smoothing,
               "potential_references": config.potential_references, "ray_bias_mm": config.ray_bias_mm}  # fmt: skip
    options = {k: v for k, v in options.items() if k not in keep_recorded}
    holder: dict[str, FusionEngine] = {}

    def factory(engine_options: dict[str, Any], now_ns: Callable[[], int]) -> FusionEngine:
        from mocap_hub.service import engine_from_options

        engine = engine_from_options(engine_options, now_ns)
        holder["engine"] = engine
        return engine

    ticks: list[FusedTick] = []
    t_first: int | None = None
    for _, fused in replay(path, options, factory):
        if fused is None:
            continue
        t_first = fused[1] if t_first is None else t_first
        if max_duration_s is not None and fused[1] - t_first > max_duration_s * 1e9:
            break
        ticks.append(fused[2])
    engine = holder.get("engine")
    if engine is None:
        raise ValueError(f"eval: {path} holds no messages")
    sensor_ids = [c.sensor_id for c in engine.calibration()]
    _check_references(config, sensor_ids)
    frames = engine.stats().get("frames", 0)
    return _replay_summary(engine, ticks, sensor_ids, [str(path)], {}, frames if isinstance(frames, int) else 0)


def _replay_summary(
    engine: FusionEngine, ticks: list[FusedTick], sensor_ids: list[str], paths: list[str],
    known: dict[str, FloatArray], frames: int, bad_lines: int = 0,
) -> Evaluation:  # fmt: skip
    config = engine.config
    views = _per_sensor_views(ticks, sensor_ids)
    anchor = engine.world_anchor
    summary: dict[str, Any] = {
        "schema": list(SCHEMA),
        "kind": "replay",
        "input": {"replay": paths, "engine": _config_section(config)},
        "ticks": len(ticks),
        "frames": frames,
        "bad_lines": bad_lines,  # corrupt JSON Lines lines skipped (each logged with its file and line)
        "reference_sensor": anchor,
        "known_transform": _known_transform_errors(known, anchor, sensor_ids, views),
        "without_truth": _without_truth(ticks, sensor_ids, config.output_rate_hz, views),
        "flips": engine.stats().get("flips"),
        "cost_ms": _cost_section(engine),
        "sensors": _sensor_section(engine),
    }
    t_s = np.array([(t.t_tick_ns - ticks[0].t_tick_ns) / 1e9 for t in ticks]) if ticks else np.zeros(0)
    return Evaluation(json_ready(summary), {"t_s": t_s, "sensor_ids": sensor_ids, "world": views["world"]})
