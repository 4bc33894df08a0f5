"""The fusion engine's must-shows (issue 7) on the simulator, with its ground truth; the figures are printed.

Each scenario runs once per module (mocap_hub.offline.run_offline, typical preset, seed 1) and the tests read the
result. Targets the engine does not meet are marked xfail(strict=True) with the measured figure in the reason,
so that meeting them later turns the test red until the mark is removed.
"""

from __future__ import annotations

import numpy as np
import pytest

from mocap_hub.calibration import CalibrationState
from mocap_hub.engine import EngineConfig, FusionEngine
from mocap_hub.evaluation import metrics
from mocap_hub.evaluation.runner import SimulationSpec, engine_config, run_simulation, simulated_ray_bias_mm
from mocap_hub.offline import OfflineRun, run_offline, yaw_bins
from mocap_node.sim import SimulatedRoom

TURN_S = 15.0  # 3 s to calibrate, then one full turn at 30 deg/s
WARM_UP_S = 3.0


def _run(rig: str, scenario: str, duration_s: float, keep_from_s: float, encode: bool = False) -> OfflineRun:
    room = SimulatedRoom(rig, scenario, preset="typical", seed=1)
    return run_offline(room, FusionEngine(EngineConfig()), duration_s, encode=encode, keep_ticks_from_s=keep_from_s)


@pytest.fixture(scope="module")
def arc3_turn() -> OfflineRun:
    return _run("arc3", "turntable", TURN_S, WARM_UP_S)


@pytest.fixture(scope="module")
def ring4_turn() -> OfflineRun:
    return _run("ring4", "turntable", TURN_S, WARM_UP_S)


def _report(name: str, run: OfflineRun, sensor_id: str) -> tuple[float, float, float, float]:
    bins = yaw_bins(run, sensor_id)
    low, high = bins.reliable_range_deg()
    ratio = bins.face_on_fused_mm / bins.face_on_single_mm
    print(f"\n{name}: reference {sensor_id} alone face-on {bins.face_on_single_mm:.1f} mm; fused face-on "
          f"{bins.face_on_fused_mm:.1f} mm (ratio {ratio:.2f}); reliable yaw range {low:+.0f}..{high:+.0f} deg")
    for edge, fused, single, mirrored in zip(bins.edges_deg, bins.fused_mm, bins.single_mm, bins.mirrored, strict=False):
        print(f"  yaw {edge:+5.0f}: fused {fused:6.1f} mm, {sensor_id} alone {single:6.1f} mm{'  MIRRORED' if mirrored else ''}")
    return low, high, ratio, float(bins.mirrored.sum())


def test_arc3_turntable_every_tick_has_the_actor(arc3_turn: OfflineRun) -> None:
    assert len(arc3_turn.ticks) >= 30 * (TURN_S - WARM_UP_S) - 2
    assert all(len(t.persons) == 1 for t in arc3_turn.ticks)
    assert np.isfinite(arc3_turn.world_true_from_world_est).all()


def test_arc3_reliability_range(arc3_turn: OfflineRun) -> None:
    low, high, _, _ = _report("arc3 turntable", arc3_turn, "k2")
    assert low <= -110 and high >= 110


def test_arc3_face_on_fused_beats_single(arc3_turn: OfflineRun) -> None:
    _, _, ratio, _ = _report("arc3 face-on", arc3_turn, "k2")
    assert ratio <= 0.8


def test_arc3_flip_repair_never_outputs_a_mirrored_frame(arc3_turn: OfflineRun) -> None:
    bins = yaw_bins(arc3_turn, "k2")
    covered = np.isfinite(bins.fused_mm)
    print(f"\narc3: yaw bins covered {covered.sum()}/36, mirrored bins {bins.mirrored.sum()}")
    assert covered.all()  # the whole 360 deg turn
    assert not bins.mirrored.any()


def test_arc3_flip_repair_within_the_reliable_range(arc3_turn: OfflineRun) -> None:
    """What is met: no mirrored output frame while some sensor sees the actor within 90 deg of face-on."""
    bins = yaw_bins(arc3_turn, "k2")
    inside = np.abs(bins.edges_deg[:-1] + 5.0) < 130.0  # k1/k3 sit at +-45 deg: within 90 deg of one of them
    assert not bins.mirrored[inside].any()


def test_ring4_reliability_full_turn(ring4_turn: OfflineRun) -> None:
    low, high, _, _ = _report("ring4 turntable", ring4_turn, "k1")
    assert low <= -180 and high >= 180


def test_ring4_face_on_fused_beats_single(ring4_turn: OfflineRun) -> None:
    _, _, ratio, _ = _report("ring4 face-on", ring4_turn, "k1")
    assert ratio <= 0.8


def test_ring4_flip_repair_never_outputs_a_mirrored_frame(ring4_turn: OfflineRun) -> None:
    bins = yaw_bins(ring4_turn, "k1")
    print(f"\nring4: yaw bins covered {np.isfinite(bins.fused_mm).sum()}/36, mirrored bins {bins.mirrored.sum()}")
    assert np.isfinite(bins.fused_mm).all()
    assert not bins.mirrored.any()


@pytest.fixture(scope="module")
def ring4_two() -> OfflineRun:
    return _run("ring4", "two_people", 12.0, 2.0)  # they cross every 5 s


def test_ring4_two_actors_crossing_keep_their_ids(ring4_two: OfflineRun) -> None:
    first: dict[int, int] = {}
    swapped = 0
    for i in range(len(ring4_two.ticks)):
        for person, actor in ring4_two.match_actors(i).items():
            if first.setdefault(actor, person) != person:
                swapped += 1
    counts = [len(t.persons) for t in ring4_two.ticks]
    errors = [
        np.nanmean(np.linalg.norm(dict(ring4_two.fused_in_room(i))[p] - ring4_two.truth_m[i, a], axis=-1))
        for i in range(len(ring4_two.ticks))
        for p, a in ring4_two.match_actors(i).items()
    ]
    print(f"\nring4 two actors: actor -> first person id {first}; ticks with a swapped id {swapped}/{len(counts)}; "
          f"persons per tick min {min(counts)} max {max(counts)}; fused MPJPE mean {1e3 * np.mean(errors):.0f} mm")
    assert swapped == 0 and max(counts) == 2


def _mirrored_fused_skeletons(run: OfflineRun) -> tuple[int, int]:
    """(fused skeletons matched to an actor, how many of them have left and right swapped) over a run's ticks."""
    fused, truth = [], []
    for i in range(len(run.ticks)):
        placed = dict(run.fused_in_room(i))
        for person, actor in run.match_actors(i).items():
            fused.append(placed[person])
            truth.append(run.truth_m[i, actor])
    return len(fused), int(metrics.mirrored_frames(np.array(fused), np.array(truth)).sum())


def test_arc3_an_actor_first_seen_from_behind_is_turned_by_its_feet() -> None:
    """arc3 two_people seed 5: the actor behind shows the sensors its back when it first appears; born from
    those (mirrored) views, the person kept swapped labels for 15 s once it faced the sensors (475 mirrored
    frames, 160 mm), every view judged against it. Its feet point against its labels' forward
    (mocap_hub.flip.FeetPrior): turned at 1.5 s."""
    room = SimulatedRoom("arc3", "two_people", preset="typical", seed=5)
    run = run_offline(room, FusionEngine(EngineConfig()), 5.0, keep_ticks_from_s=2.5)
    n, mirrored = _mirrored_fused_skeletons(run)
    print(f"\narc3 two actors, seed 5, 2.5-5 s: {n} fused skeletons, {mirrored} mirrored")
    assert n >= 2 * 30 * 2.0
    assert mirrored == 0


def test_pair30_an_actor_first_seen_side_on_is_not_born_mirrored() -> None:
    """pair30 two_people seed 1: the actor behind first shows itself to the reference turned about 105 deg, where
    the trackers mirror at random, and was mirrored. Started from that view, the person kept swapped labels for
    15 s (mocap_hub.persons.BIRTH_FACING_DEG); now it waits for a better view."""
    run = _run("pair30", "two_people", 4.0, 1.5)
    n, mirrored = _mirrored_fused_skeletons(run)
    print(f"\npair30 two actors, 1.5-4 s: {n} fused skeletons, {mirrored} mirrored")
    assert n >= 2 * 30 * 2.0  # both actors, nearly every tick of the 2.5 s
    assert mirrored == 0


def test_arc3_an_actor_born_walking_away_from_every_sensor_turns_within_a_few_ticks() -> None:
    """arc3 walk seed 1: the actor walks away from the sensors from the start, so every view is of its back
    (mirrored), and the first person is born from one, with swapped labels, when the first reference is chosen
    (0.43 s). Its walking direction tells them apart (MotionPrior), but it took a root history of its own: 0.66 s
    mirrored (20 frames; 16 of this test's 1.5 s with the default engine). The reference's view of the body before the birth now starts that history."""
    run = _run("arc3", "walk", 1.5, 0.0)
    n, mirrored = _mirrored_fused_skeletons(run)
    print(f"\narc3 walk, 0-1.5 s: {n} fused skeletons, {mirrored} mirrored")
    assert n >= 20  # (the person is born once the first reference is chosen, some 0.5 s in)
    assert mirrored <= 5  # (16 before)


def test_ring4_a_standing_actor_half_hidden_by_a_passer_is_not_born_walking_backwards() -> None:
    """ring4 occlusion seed 3: while the first reference is chosen, a passer hides the standing actor's legs
    from it, and the tracker guesses the actor's root. Those guesses, taken as the actor's walk from before its
    birth, turned it over for 0.5 s (16 frames); the roots the tracker only inferred are left out of that
    history."""
    room = SimulatedRoom("ring4", "occlusion", preset="typical", seed=3)
    config = engine_config(ray_bias_mm=simulated_ray_bias_mm("ring4", "typical"))
    run = run_offline(room, FusionEngine(config), 2.0, keep_ticks_from_s=0.0)
    fused, truth = [], []
    for i in range(len(run.ticks)):
        placed = dict(run.fused_in_room(i))
        fused += [placed[person] for person, actor in run.match_actors(i).items() if actor == 0]
        truth += [run.truth_m[i, 0]] * (len(fused) - len(truth))
    mirrored = int(metrics.mirrored_frames(np.array(fused), np.array(truth)).sum())
    print(f"\nring4 occlusion seed 3, 0-2 s: the actor fused {len(fused)} times, {mirrored} mirrored")
    assert len(fused) >= 30
    assert mirrored == 0


def test_output_smoothing_is_more_accurate_and_half_the_jitter() -> None:
    """arc3 turntable, typical preset, 8 s: the One Euro smoothing (EngineConfig.smoothing) lowers the fused MPJPE
    and roughly halves its jitter. With a cutoff rising 0.8 Hz per m/s (shared.filters' earlier default) its lag made
    the error worse (arc3 turntable over 26 s: 45.8 -> 53.5 mm)."""
    summaries = {}
    for smoothing in (False, True):
        config = engine_config(smoothing=smoothing, ray_bias_mm=simulated_ray_bias_mm("arc3", "typical"))
        summaries[smoothing] = run_simulation(
            SimulationSpec(rig="arc3", scenario="turntable", preset="typical", seed=1, duration_s=8.0), config
        ).summary
    error = {k: v["accuracy"]["fused"]["mpjpe_mm"] for k, v in summaries.items()}
    jitter = {k: v["jitter_mps2"]["fused"] for k, v in summaries.items()}
    print(f"\nsmoothing off / on: {error[False]:.1f} / {error[True]:.1f} mm, jitter {jitter[False]:.1f} / "
          f"{jitter[True]:.1f} m/s^2")
    assert error[True] < error[False]
    assert jitter[True] < 0.65 * jitter[False]


def test_clock_skew_aligned_skeletons_within_1ms_of_true_capture_time() -> None:
    room = SimulatedRoom("arc3", "clock_skew", preset="typical", seed=1)
    clocks = [room.sensor_clock(s) for s in room.sensor_ids]
    assert max(abs(c.offset_ns) for c in clocks) >= 400_000_000  # the scenario's +-0.5 s
    assert max(abs(c.drift_ppm) for c in clocks) >= 40.0
    run = run_offline(room, FusionEngine(EngineConfig()), 8.0, keep_ticks_from_s=5.0)
    errors_ms = np.concatenate([(a.t_true_ns - t) / 1e6 for a, t in zip(run.aligned, run.t_sample_true_ns, strict=True)])
    interpolated = np.concatenate([a.interpolated for a in run.aligned])
    held = ~interpolated
    print(f"\nclock skew: {interpolated.sum()} aligned skeletons interpolated, |error| p50 "
          f"{np.percentile(np.abs(errors_ms[interpolated]), 50):.3f} ms, p99 {np.percentile(np.abs(errors_ms[interpolated]), 99):.3f}"
          f" ms, max {np.abs(errors_ms[interpolated]).max():.3f} ms; {held.sum()} held (a frame missing on one side)")
    assert interpolated.mean() > 0.9
    assert np.abs(errors_ms[interpolated]).max() <= 1.0


def test_offline_through_the_wire_with_the_ideal_preset() -> None:
    """The offline driver's encode path (protocol encode/decode, quantised) against exact truth."""
    room = SimulatedRoom("arc3", "static", preset="ideal", seed=1)
    run = run_offline(room, FusionEngine(EngineConfig()), 3.0, encode=True, keep_ticks_from_s=2.0)
    errors = [
        np.nanmean(np.linalg.norm(joints - run.truth_m[i, 0], axis=-1))
        for i in range(len(run.ticks))
        for _, joints in run.fused_in_room(i)
    ]
    print(f"\narc3 ideal through the wire: fused MPJPE mean {1e3 * np.mean(errors):.1f} mm over {len(errors)} ticks")
    assert len(errors) == len(run.ticks) >= 29
    assert np.mean(errors) < 0.015  # bone-length estimate and interpolation only: no noise, exact clocks


def test_ring4_with_calibration_set_by_hand_never_mirrors() -> None:
    """Sensors calibrated before the actor appears (set by hand): the first fused skeleton comes from the views'
    consensus, where the sensor behind the actor claims a front as loudly as the one in front; the reference's
    view (chosen as a front) must break the tie, or every later frame follows the mirrored start."""
    from mocap_hub.offline import hello_for

    room = SimulatedRoom("ring4", "turntable", preset="typical", seed=1)
    engine = FusionEngine(EngineConfig(potential_references=("k1",)))
    world_from_k1 = room.true_world_from_sensor("k1", 0)
    for sensor_id in room.sensor_ids:
        engine.add_sensor(hello_for(room, sensor_id))
        engine.set_calibration(sensor_id, np.linalg.inv(world_from_k1) @ room.true_world_from_sensor(sensor_id, 0))
    run = run_offline(room, engine, 13.0, keep_ticks_from_s=1.0)  # yaw 30 .. 390 deg: face-on at the end
    bins = yaw_bins(run, "k1")
    print(f"\nring4 calibrated by hand: face-on fused {bins.face_on_fused_mm:.1f} mm, k1 alone "
          f"{bins.face_on_single_mm:.1f} mm; mirrored bins {int(bins.mirrored.sum())}")
    assert not bins.mirrored.any()
    assert bins.face_on_fused_mm < 1.2 * bins.face_on_single_mm


def test_a_moved_world_anchor_is_re_estimated_and_relocks() -> None:
    """arc3's front sensor k2 holds the world frame and is moved 0.5 m and turned 15 deg at 10 s (the
    sensor_moved scenario), after which its left arm is out of its view. The watchdog resets it and re-anchors
    the world on another sensor; the person its displaced view started alone must go with it (or its body keeps
    pairing with that ghost), and a view without alpha (one shoulder unseen) is judged by beta, so it locks
    again within 3 s of the move (ideal preset: to 0.05 deg / 1 mm)."""
    from mocap_hub.evaluation.runner import SimulationSpec, run_simulation

    evaluation = run_simulation(SimulationSpec(rig="arc3", scenario="sensor_moved", preset="ideal", seed=1))
    moved = evaluation.summary["calibration"]["k2"]
    print(f"\narc3 ideal sensor_moved: k2 re-locks {moved['relock_s']} s after the move at {moved['moved_at_s']} s; "
          f"final {moved['final_rotation_error_deg']} deg / {moved['final_translation_error_mm']} mm")
    assert moved["final_state"] == "locked"
    assert moved["relock_s"] is not None and moved["relock_s"] <= 3.0


@pytest.mark.parametrize("seed", [2, 4])
def test_ring4_a_passer_in_front_of_the_actor_leaves_the_front_sensor_the_reference(seed: int) -> None:
    """ring4 occlusion: a passer side-steps between the actor and the front sensor k1, close enough that k1 sees
    their legs out of view. The first reference is chosen by each sensor's best body; by its first (the passer,
    62 % untracked in seed 2) the sensor behind, k3, won, and the actor was born mirrored (seed 4: 332 mirrored
    frames, fused MPJPE 224 mm; now 8 and 46)."""
    room = SimulatedRoom("ring4", "occlusion", preset="typical", seed=seed)
    engine = FusionEngine(engine_config(ray_bias_mm=simulated_ray_bias_mm("ring4", "typical")))
    run = run_offline(room, engine, 3.0)
    print(f"\nring4 occlusion seed {seed}: first reference {engine.world_anchor}")
    assert engine.world_anchor == "k1"
    assert run.ticks[-1].persons


def test_a_bumped_reference_starts_no_ghost_and_its_calibration_sees_the_move(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """arc3's k2, the reference when it is moved 0.5 m and turned 15 deg at 10 s (sensor_moved, typical), places
    the actor outside the gate of the person the others place. Its view once started a person of its own, a
    ghost beside the actor from 10.13 to 11.17 s, until the pose watch reset the sensor; the calibration had no
    common frames of k2 to notice anything by. Now the view is displaced from its person: no ghost, the
    calibration still gets it, finds k2 moved and re-places it (the watch never has to)."""
    room = SimulatedRoom("arc3", "sensor_moved", preset="typical", seed=1)
    engine = FusionEngine(engine_config(ray_bias_mm=simulated_ray_bias_mm("arc3", "typical")))
    caplog.set_level("INFO", logger="mocap_hub.engine")
    run = run_offline(room, engine, 12.5, keep_ticks_from_s=2.0)
    persons = np.array([len(tick.persons) for tick in run.ticks])
    stats = engine.stats()
    k2 = {c.sensor_id: c.state for c in engine.calibration()}["k2"]
    print(f"\narc3 sensor_moved: persons per tick from 2 s {sorted(set(persons.tolist()))}; moves detected "
          f"{stats['moves_detected']}, watch resets {stats['rejected_calibrations']}; k2 at 12.5 s {k2.value}")
    assert (persons == 1).all()
    assert stats["moves_detected"] == 1 and stats["rejected_calibrations"] == 0
    assert k2 in (CalibrationState.CONVERGING, CalibrationState.LOCKED)
    assert [r.getMessage() for r in caplog.records if "moved" in r.getMessage()] == [
        "calibration: k2 moved (its pairs with the others broke); it is placed again from its views since"]


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_noisier_trackers_keep_their_calibration(seed: int) -> None:
    """Under the harsh preset (typical's noise and bias doubled) an honest side view sits 0.18-0.26 m from the
    fused skeleton on average, joint by joint: the pose watch, which once judged that mean distance, reset arc3's
    side sensors again and again (seeds 1-4: 4-10 resets each, one or both side sensors uncalibrated at the end of
    the 26 s turn). It judges the time-averaged offset of each joint now (FusionEngine._watch_offsets), where the
    noise averages out and a wrong pose does not: no resets, both side sensors placed in every seed."""
    from mocap_hub.evaluation.runner import SimulationSpec, engine_config, run_simulation

    evaluation = run_simulation(SimulationSpec(rig="arc3", scenario="turntable", preset="harsh", seed=seed),
                                engine_config(ray_bias_mm=40.0))
    others = {k: c for k, c in evaluation.summary["calibration"].items() if not c["anchor"]}
    print(f"\narc3 harsh seed {seed}:", {k: (c["final_state"], c["final_rotation_error_deg"],
                                           c["final_translation_error_mm"]) for k, c in others.items()})
    assert len(others) == 2 and all(c["final_state"] in ("locked", "converging") for c in others.values())
    assert all(c["final_rotation_error_deg"] < 5.0 and c["final_translation_error_mm"] < 200.0 for c in others.values())
