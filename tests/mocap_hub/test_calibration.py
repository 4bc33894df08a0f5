"""RuntimeCalibrator and its geometry on exact synthetic data: the simulator's true motion seen from known poses."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocap_hub.calibration import (
    CalibrationState,
    CalibratorConfig,
    RuntimeCalibrator,
    SensorCalibration,
    level_from_tilt,
    up_from_tilt,
)
from mocap_hub.posegraph import (
    kabsch,
    matrix_from_rotvec,
    rotation_angle_rad,
    rotvec_from_matrix,
    solve_pose_graph,
)
from mocap_node.sim import SimulatedRoom
from mocap_node.sim.rig import rotation_from_ypr
from shared.errors import CalibrationError
from shared.topology import UNIFORM

NS = 1_000_000_000
TICK_NS = NS // 30


def pose(yaw_deg: float, pitch_deg: float, roll_deg: float, position_m: tuple[float, float, float]) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = rotation_from_ypr(yaw_deg, pitch_deg, roll_deg)
    out[:3, 3] = position_m
    return out


#: four sensors around the actor, pitched and rolled, in the simulator's pose convention
POSES = {
    "a": pose(180.0, -10.0, 1.0, (0.0, 1.6, 2.5)),
    "b": pose(-130.0, 8.0, -2.0, (1.9, 0.6, 1.6)),
    "c": pose(135.0, 15.0, 0.5, (-1.8, 0.4, 1.8)),
    "d": pose(-60.0, -5.0, 0.0, (2.2, 1.2, -1.3)),
}


def tilt_of(world_from_sensor: np.ndarray) -> tuple[float, float]:
    """(pitch, roll) of a pose in the simulator's convention, from its up axis."""
    up = world_from_sensor[:3, :3].T @ np.array([0.0, 1.0, 0.0])
    return float(np.degrees(np.arcsin(up[2]))), float(np.degrees(np.arctan2(up[0], up[1])))


@pytest.fixture(scope="module")
def motion() -> np.ndarray:
    """(T, 20, 3) the simulator's true actor over 12 s at 30 Hz (the bundled CMU clip), room frame."""
    room = SimulatedRoom("arc3", "static", "ideal", seed=0)
    t = np.arange(12 * 30) * TICK_NS
    return room.truth_at(t)[:, 0]


def observe(joints_world: np.ndarray, world_from_sensor: np.ndarray) -> np.ndarray:
    """(..., 20, 3) world points in a sensor's frame."""
    sensor_from_world = np.linalg.inv(world_from_sensor)
    return joints_world @ sensor_from_world[:3, :3].T + sensor_from_world[:3, 3]


def feed(cal: RuntimeCalibrator, motion: np.ndarray, ids: list[str], frames: range, reference: str,
         poses: dict[str, np.ndarray] | None = None, seen: dict[str, np.ndarray] | None = None) -> None:
    """Tick the calibrator with exact skeletons of `ids` (seen[id]: (T,) bool where that sensor sees the actor)."""
    poses = poses or POSES
    for f in frames:
        joints = np.stack([observe(motion[f], poses[s]) for s in ids])[:, None]
        weight = np.ones((len(ids), 1, 20))
        if seen is not None:
            for k, s in enumerate(ids):
                if not seen[s][f]:
                    joints[k] = np.nan
                    weight[k] = 0.0
        cal.update(f * TICK_NS, ids, joints, weight, reference)


def relative_error(cal: RuntimeCalibrator, reference: str, sensor: str,
                   poses: dict[str, np.ndarray] | None = None) -> tuple[float, float]:
    """(deg, mm) between estimated and true reference_from_sensor."""
    poses = poses or POSES
    est = cal.world_from_sensor([reference, sensor])
    est_rel = np.linalg.inv(est[0]) @ est[1]
    true_rel = np.linalg.inv(poses[reference]) @ poses[sensor]
    angle = Rotation.from_matrix(true_rel[:3, :3].T @ est_rel[:3, :3]).magnitude()
    return float(np.degrees(angle)), float(1000 * np.linalg.norm(est_rel[:3, 3] - true_rel[:3, 3]))


# --- geometry ---------------------------------------------------------------------------------------------------
def test_kabsch_matches_scipy_align_vectors_and_recovers_a_transform(rng: np.random.Generator) -> None:
    true_r = Rotation.random(4, random_state=1).as_matrix()
    true_t = rng.normal(size=(4, 3))
    x = rng.normal(size=(4, 50, 3))
    y = x @ np.swapaxes(true_r, 1, 2) + true_t[:, None] + rng.normal(0, 0.01, size=(4, 50, 3))
    w = rng.uniform(0.1, 1.0, size=(4, 50))
    r, _ = kabsch(x, y, w)
    for b in range(4):
        cx = np.average(x[b], axis=0, weights=w[b])
        cy = np.average(y[b], axis=0, weights=w[b])
        expected, _ = Rotation.align_vectors(y[b] - cy, x[b] - cx, weights=w[b])
        np.testing.assert_allclose(r[b], expected.as_matrix(), atol=1e-9)
    exact_r, exact_t = kabsch(x, x @ np.swapaxes(true_r, 1, 2) + true_t[:, None], np.ones((4, 50)))
    np.testing.assert_allclose(exact_r, true_r, atol=1e-9)
    np.testing.assert_allclose(exact_t, true_t, atol=1e-9)


def test_kabsch_level_prior_pins_the_up_axis_of_a_degenerate_point_set() -> None:
    """Points on a vertical line leave the rotation about it free: the prior cannot fix that, but with points on
    a horizontal line the up prior fixes the roll about that line that the points leave free."""
    x = np.zeros((1, 10, 3))
    x[0, :, 0] = np.linspace(-1, 1, 10)  # along X: rotation about X is free
    true = Rotation.from_euler("y", 30, degrees=True).as_matrix()
    y = x @ true.T
    up = np.array([[0.0, 1.0, 0.0]])
    r, _ = kabsch(x, y, np.ones((1, 10)), up, up @ true.T, np.array([1.0]))
    np.testing.assert_allclose(r[0], true, atol=1e-9)


def test_rotation_vector_helpers_round_trip(rng: np.random.Generator) -> None:
    vectors = Rotation.random(20, random_state=2).as_rotvec()
    matrices = matrix_from_rotvec(vectors)
    np.testing.assert_allclose(matrices, Rotation.from_rotvec(vectors).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(rotvec_from_matrix(matrices), vectors, atol=1e-9)
    np.testing.assert_allclose(matrix_from_rotvec(np.zeros((2, 3))), np.tile(np.eye(3), (2, 1, 1)))


def test_pose_graph_chains_and_averages_loops(rng: np.random.Generator) -> None:
    world = {k: p for k, p in enumerate(POSES.values())}
    edges = [(0, 1), (1, 2), (2, 3), (0, 2)]
    ei = np.array([e[0] for e in edges])
    ej = np.array([e[1] for e in edges])
    rel = np.stack([np.linalg.inv(world[i]) @ world[j] for i, j in edges])
    poses, reached, parent, parent_edge = solve_pose_graph(
        5, ei, ej, rel[:, :3, :3], rel[:, :3, 3], np.ones(4), {0: world[0]}
    )
    assert reached.tolist() == [True, True, True, True, False]
    for k in range(4):
        np.testing.assert_allclose(poses[k], world[k], atol=1e-9)
    assert np.isnan(poses[4]).all()
    assert parent[3] == 2 and parent[0] == -1 and parent_edge[3] == 2

    # a noisy loop: the averaged solution is nearer the truth than the worst single path
    noisy = rel.copy()
    noisy[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.02, size=(4, 3))).as_matrix() @ rel[:, :3, :3]
    poses, *_ = solve_pose_graph(5, ei, ej, noisy[:, :3, :3], noisy[:, :3, 3], np.ones(4), {0: world[0]})
    err = np.degrees(Rotation.from_matrix(np.swapaxes(poses[2, :3, :3], 0, 1) @ world[2][:3, :3]).magnitude())
    via_chain = noisy[0] @ noisy[1]
    err_chain = np.degrees(Rotation.from_matrix(via_chain[:3, :3].T @ rel[3][:3, :3]).magnitude())
    err_direct = np.degrees(Rotation.from_matrix(noisy[3][:3, :3].T @ rel[3][:3, :3]).magnitude())
    assert err <= max(err_chain, err_direct) + 1e-9


def test_up_from_tilt_follows_the_simulator_convention() -> None:
    for pitch, roll in ((0.0, 0.0), (20.0, 0.0), (-15.0, 3.0), (7.0, -4.0)):
        world_from_sensor = rotation_from_ypr(37.0, pitch, roll)
        up = world_from_sensor.T @ np.array([0.0, 1.0, 0.0])
        np.testing.assert_allclose(up_from_tilt((pitch, roll)), up, atol=1e-12)
        assert tilt_of(np.pad(world_from_sensor, ((0, 1), (0, 1)))) == pytest.approx((pitch, roll), abs=1e-9)
        level = level_from_tilt((pitch, roll))
        np.testing.assert_allclose(level[:3, :3] @ up, [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_array_equal(level_from_tilt(None), np.eye(4))


# --- the calibrator ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("method", ["robust", "paper"])
def test_exact_data_calibrates_every_sensor_and_locks(motion: np.ndarray, method: str) -> None:
    cal = RuntimeCalibrator(method)
    ids = ["a", "b", "c"]
    for s in ids:
        cal.add_sensor(s, tilt_of(POSES[s]))
    assert [r.state for r in cal.report()] == [CalibrationState.UNCALIBRATED] * 3
    feed(cal, motion, ids, range(0, 10), "a")
    states = {r.sensor_id: r.state for r in cal.report()}
    assert states["a"] == CalibrationState.LOCKED  # the world anchor
    feed(cal, motion, ids, range(10, 90), "a")
    report = {r.sensor_id: r for r in cal.report()}
    for s in ("b", "c"):
        rotation_deg, translation_mm = relative_error(cal, "a", s)
        print(f"{method}: a->{s} {rotation_deg:.4f} deg {translation_mm:.3f} mm, {report[s].state.value}")
        if method == "robust":
            assert rotation_deg < 0.01 and translation_mm < 0.5
            assert report[s].state == CalibrationState.LOCKED
            assert report[s].residual_mm < 0.5
            assert report[s].joints_used == 20 and report[s].frames_used >= 10
        else:  # rotation about the vertical only: the pitched sensors are off by about their tilt
            assert 2.0 < rotation_deg < 40.0
        assert report[s].method == method
    # the world is the first reference's frame, levelled by its tilt
    world_a = cal.world_from_sensor(["a"])[0]
    np.testing.assert_allclose(world_a, level_from_tilt(tilt_of(POSES["a"])), atol=1e-12)
    up_world = world_a[:3, :3] @ up_from_tilt(tilt_of(POSES["a"]))
    np.testing.assert_allclose(up_world, [0.0, 1.0, 0.0], atol=1e-12)


def test_joints_in_fast_moves_count_less_where_the_interpolation_errs() -> None:
    """The engine interpolates each sensor's skeleton linearly between its two tracker frames around the tick;
    for an accelerating joint that errs by a tau (1 - tau) dt^2 / 2 (tau the tick's phase between the frames).
    Sensors at the same phase err alike in the world, which cancels; c, at another phase than a and b, disagrees
    with them by a bias that does not average out (ring4 ideal seed 1's k4). Weighting the joints by their
    acceleration (tracker_interval_s) brings c from 0.39 mm to 0.07 mm; b, at a's phase, stays exact."""
    room = SimulatedRoom("arc3", "static", "ideal", seed=0)
    phase = {"a": 0.5, "b": 0.5, "c": 0.1}
    t_ns = np.arange(1, 91) * TICK_NS
    joints = {}
    for s, tau in phase.items():  # each tick, the linear blend of the two 30 Hz frames around it
        before = room.truth_at(t_ns - round(tau * TICK_NS))[:, 0]
        after = room.truth_at(t_ns + round((1.0 - tau) * TICK_NS))[:, 0]
        joints[s] = observe((1.0 - tau) * before + tau * after, POSES[s])

    def worst_mm(config: CalibratorConfig) -> dict[str, float]:
        cal = RuntimeCalibrator(config=config)
        for s in phase:
            cal.add_sensor(s, tilt_of(POSES[s]))
        worst = dict.fromkeys(("b", "c"), 0.0)
        for k, t in enumerate(t_ns.tolist()):
            cal.update(t, list(phase), np.stack([joints[s][k] for s in phase])[:, None], np.ones((3, 1, 20)), "a")
            if k >= 45:  # from 1.5 s on
                for s in worst:
                    worst[s] = max(worst[s], relative_error(cal, "a", s)[1])
        return worst

    weighted, plain = worst_mm(CalibratorConfig()), worst_mm(CalibratorConfig(tracker_interval_s=0.0))
    print(f"worst from 1.5 s, mm: {weighted} weighted by acceleration, {plain} not")
    assert plain["c"] > 0.25 and weighted["c"] < 0.12
    assert weighted["b"] < 0.05 and plain["b"] < 0.05


def test_paper_method_is_exact_for_level_sensors(motion: np.ndarray) -> None:
    level = {k: pose(y, 0.0, 0.0, p) for k, (y, p) in
             {"a": (180.0, (0.0, 1.0, 2.5)), "b": (-135.0, (1.8, 1.0, 1.8))}.items()}
    cal = RuntimeCalibrator("paper")
    for s in level:
        cal.add_sensor(s)
    feed(cal, motion, ["a", "b"], range(0, 60), "a", poses=level)
    rotation_deg, translation_mm = relative_error(cal, "a", "b", poses=level)
    assert rotation_deg < 0.01 and translation_mm < 0.5


def test_a_sensor_that_never_sees_the_reference_is_calibrated_through_a_chain(motion: np.ndarray) -> None:
    cal = RuntimeCalibrator()
    ids = ["a", "b", "c"]
    for s in ids:
        cal.add_sensor(s)
    n = len(motion)
    # a and c never see the actor at the same time; b overlaps both
    seen = {"a": np.arange(n) % 120 < 60, "b": np.ones(n, bool), "c": np.arange(n) % 120 >= 60}
    feed(cal, motion, ids, range(0, 300), "a", seen=seen)
    rotation_deg, translation_mm = relative_error(cal, "a", "c")
    assert rotation_deg < 0.01 and translation_mm < 0.5
    assert cal.state("c") == CalibrationState.LOCKED


def test_the_world_stays_put_when_the_reference_changes_or_leaves(motion: np.ndarray) -> None:
    cal = RuntimeCalibrator()
    ids = ["a", "b", "c"]
    for s in ids:
        cal.add_sensor(s)
    feed(cal, motion, ids, range(0, 60), "a")
    before = cal.world_from_sensor(ids)
    feed(cal, motion, ids, range(60, 120), "b")  # the reference switched: nothing moves
    np.testing.assert_allclose(cal.world_from_sensor(ids), before, atol=1e-6)
    cal.remove_sensor("a")
    feed(cal, motion, ["b", "c"], range(120, 180), "c")
    np.testing.assert_allclose(cal.world_from_sensor(["b", "c"]), before[1:], atol=1e-6)
    assert cal.world_anchor in ("b", "c")


def test_a_moved_sensor_is_detected_and_relocks_within_three_seconds(motion: np.ndarray) -> None:
    cal = RuntimeCalibrator()
    ids = ["a", "b", "c"]
    for s in ids:
        cal.add_sensor(s, tilt_of(POSES[s]))
    feed(cal, motion, ids, range(0, 150), "a")
    assert cal.state("b") == CalibrationState.LOCKED
    moved = dict(POSES)
    bump = np.eye(4)
    bump[:3, :3] = Rotation.from_euler("y", 15, degrees=True).as_matrix()
    moved_b = POSES["b"].copy()
    moved_b[:3, 3] += POSES["b"][:3, :3] @ np.array([0.5, 0.0, 0.0])
    moved_b[:3, :3] = bump[:3, :3] @ moved_b[:3, :3]
    moved["b"] = moved_b
    relock_at = None
    states = []
    for f in range(150, 300):
        feed(cal, motion, ids, range(f, f + 1), "a", poses=moved)
        states.append(cal.state("b"))
        if relock_at is None and CalibrationState.LOST in states and cal.state("b") == CalibrationState.LOCKED:
            relock_at = (f - 150) / 30
    assert cal.moves_detected == 1 and cal.take_moved() == ["b"] and cal.take_moved() == []
    assert CalibrationState.LOST in states
    assert relock_at is not None and relock_at <= 3.0, relock_at
    print(f"moved sensor re-locked {relock_at:.2f} s after the move")
    rotation_deg, translation_mm = relative_error(cal, "a", "b", poses=moved)
    assert rotation_deg < 0.01 and translation_mm < 0.5
    assert cal.state("c") == CalibrationState.LOCKED  # the others are untouched


def test_no_data_for_a_while_is_lost_and_comes_back(motion: np.ndarray) -> None:
    cal = RuntimeCalibrator(config=CalibratorConfig(lost_after_s=1.0))
    for s in ("a", "b"):
        cal.add_sensor(s)
    feed(cal, motion, ["a", "b"], range(0, 90), "a")
    assert cal.state("b") == CalibrationState.LOCKED
    seen = {"a": np.ones(len(motion), bool), "b": np.zeros(len(motion), bool)}
    feed(cal, motion, ["a", "b"], range(90, 150), "a", seen=seen)
    assert cal.state("b") == CalibrationState.LOST
    assert np.isfinite(cal.world_from_sensor(["b"])).all()  # the last pose stays as the best guess
    feed(cal, motion, ["a", "b"], range(150, 160), "a")
    assert cal.state("b") == CalibrationState.LOCKED


def test_save_load_reset_and_set_by_hand(motion: np.ndarray, tmp_path: Path) -> None:
    cal = RuntimeCalibrator()
    ids = ["a", "b", "c"]
    for s in ids:
        cal.add_sensor(s, tilt_of(POSES[s]))
    feed(cal, motion, ids, range(0, 90), "a")
    path = tmp_path / "calibration" / "calibration.json"
    cal.save(path)
    assert sorted(p.name for p in path.parent.iterdir()) == ["calibration.json"]  # no temporary left behind
    document = json.loads(path.read_text())
    assert document["version"] == 1 and document["method"] == "robust" and document["world_anchor"] == "a"
    assert document["sensors"]["b"]["state"] == "locked"
    assert np.asarray(document["sensors"]["b"]["world_from_sensor"]).shape == (4, 4)

    restored = RuntimeCalibrator()
    restored.load(path)
    np.testing.assert_allclose(restored.world_from_sensor(ids), cal.world_from_sensor(ids), atol=1e-12)
    assert [r.state for r in restored.report()] == [CalibrationState.LOCKED] * 3
    assert {r.sensor_id: r.method for r in restored.report()}["b"] == "loaded"
    # new data keeps it where it was (same sensors, same room)
    feed(restored, motion, ids, range(90, 150), "b")
    np.testing.assert_allclose(restored.world_from_sensor(ids), cal.world_from_sensor(ids), atol=1e-4)

    restored.reset("c")
    assert restored.state("c") == CalibrationState.UNCALIBRATED
    assert np.isnan(restored.world_from_sensor(["c"])).all()
    by_hand = POSES["c"].copy()
    restored.set("c", by_hand)
    report = {r.sensor_id: r for r in restored.report()}
    assert report["c"].method == "manual" and report["c"].state == CalibrationState.LOCKED
    np.testing.assert_allclose(restored.world_from_sensor(["c"])[0], by_hand)
    with pytest.raises(ValueError, match="rotation"):
        restored.set("c", np.diag([1.0, 1.0, -1.0, 1.0]))
    restored.reset()
    assert all(r.state == CalibrationState.UNCALIBRATED for r in restored.report())
    assert restored.world_anchor is None


def test_load_rejects_bad_files(tmp_path: Path) -> None:
    cal = RuntimeCalibrator()
    missing = tmp_path / "missing.json"
    with pytest.raises(CalibrationError, match=r"missing\.json"):
        cal.load(missing)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"version": 99, "sensors": {}}))
    with pytest.raises(CalibrationError, match="version"):
        cal.load(bad)
    bad.write_text(json.dumps({"version": 1, "sensors": {"a": {"state": "locked", "world_from_sensor": [[1]]}}}))
    with pytest.raises(CalibrationError, match="sensor 'a'"):
        cal.load(bad)


def test_update_validates_its_input() -> None:
    cal = RuntimeCalibrator()
    cal.add_sensor("a")
    with pytest.raises(ValueError, match="joints_m"):
        cal.update(0, ["a"], np.zeros((1, 1, 19, 3)), np.zeros((1, 1, 19)), "a")
    with pytest.raises(ValueError, match="weight"):
        cal.update(0, ["a"], np.zeros((1, 1, 20, 3)), np.zeros((1, 2, 20)), "a")
    with pytest.raises(ValueError, match="distinct"):
        cal.update(0, ["a", "a"], np.zeros((2, 1, 20, 3)), np.zeros((2, 1, 20)), "a")
    with pytest.raises(ValueError, match="unknown sensor 'z'"):
        cal.update(0, ["z"], np.zeros((1, 1, 20, 3)), np.zeros((1, 1, 20)), "a")
    with pytest.raises(ValueError, match="method"):
        RuntimeCalibrator("kabsch")
    report = cal.report()
    assert isinstance(report[0], SensorCalibration) and report[0].world_from_sensor.shape == (4, 4)
    assert math.isnan(report[0].residual_mm)


def test_many_sensors_and_people_at_once(motion: np.ndarray, rng: np.random.Generator) -> None:
    """Eight sensors on a ring, two people (the second one shifted), every pair of sensors solved in turn."""
    poses = {}
    for k in range(8):
        bearing = 360.0 * k / 8
        position = (2.6 * math.sin(math.radians(bearing)), 1.0, 2.6 * math.cos(math.radians(bearing)))
        poses[f"s{k}"] = pose(bearing + 180.0 + rng.uniform(-5, 5), rng.uniform(-10, 10), 0.0, position)
    ids = list(poses)
    cal = RuntimeCalibrator()
    for s in ids:
        cal.add_sensor(s)
    second = motion + np.array([0.8, 0.0, -0.4])
    for f in range(0, 150):
        joints = np.stack([np.stack([observe(motion[f], poses[s]), observe(second[f], poses[s])]) for s in ids])
        cal.update(f * TICK_NS, ids, joints, np.ones((8, 2, 20)), "s0")
    for s in ids[1:]:
        rotation_deg, translation_mm = relative_error(cal, "s0", s, poses=poses)
        assert rotation_deg < 0.01 and translation_mm < 0.5, s
    assert all(r.state == CalibrationState.LOCKED for r in cal.report())


def test_a_tilt_change_counts_as_a_move(motion: np.ndarray) -> None:
    cal = RuntimeCalibrator()
    for s in ("a", "b"):
        cal.add_sensor(s, tilt_of(POSES[s]))
    feed(cal, motion, ["a", "b"], range(0, 90), "a")
    assert cal.state("b") == CalibrationState.LOCKED
    cal.set_tilt("b", tilt_of(POSES["b"]))  # the same tilt again: nothing happens
    assert cal.moves_detected == 0
    pitched = POSES["b"].copy()
    pitched[:3, :3] = pitched[:3, :3] @ Rotation.from_euler("x", -5, degrees=True).as_matrix()
    cal.set_tilt("b", tilt_of(pitched))
    assert cal.moves_detected == 1
    assert cal.state("b") == CalibrationState.LOST
    moved = dict(POSES, b=pitched)
    feed(cal, motion, ["a", "b"], range(90, 180), "a", poses=moved)
    rotation_deg, translation_mm = relative_error(cal, "a", "b", poses=moved)
    assert cal.state("b") == CalibrationState.LOCKED
    assert rotation_deg < 0.01 and translation_mm < 0.5


def test_a_removed_sensor_comes_back_where_it_was_and_slots_are_reused(motion: np.ndarray) -> None:
    cal = RuntimeCalibrator()
    for s in ("a", "b", "c"):
        cal.add_sensor(s)
    feed(cal, motion, ["a", "b", "c"], range(0, 60), "a")
    pose_c = cal.world_from_sensor(["c"])[0]
    for _ in range(20):  # a flapping node: remove and add again, many times
        cal.remove_sensor("c")
        cal.add_sensor("c")
    assert cal._capacity == 4
    report = {r.sensor_id: r for r in cal.report()}
    assert report["c"].method == "loaded" and report["c"].state == CalibrationState.CONVERGING
    np.testing.assert_allclose(cal.world_from_sensor(["c"])[0], pose_c)
    feed(cal, motion, ["a", "b", "c"], range(60, 120), "a")
    assert cal.state("c") == CalibrationState.LOCKED
    rotation_deg, translation_mm = relative_error(cal, "a", "c")
    assert rotation_deg < 0.01 and translation_mm < 0.5


def test_only_credible_solves_restart_the_averaging() -> None:
    """A locked-in estimate is restarted by solves far from it only when they are about as certain as it is: three
    noisy (side-view) solves 6 deg off leave it near where it was, three as certain as it restart it there."""
    from mocap_hub.calibration import _Solve

    cal = RuntimeCalibrator("robust")
    cal.add_sensor("a")
    cal.add_sensor("b")
    edge = np.array([0])

    def solve(deg: float, sigma_deg: float) -> _Solve:
        rotation = Rotation.from_euler("y", deg, degrees=True).as_matrix()[None]
        return _Solve(rotation, np.zeros((1, 3)), np.array([40.0]), np.array([16]), np.array([20]),
                      np.array([True]), np.array([sigma_deg]))

    t = 0
    for _ in range(3):
        t += 500_000_000
        cal._accept(t, edge, solve(0.0, 0.5), np.array([20]))
    for _ in range(3):
        t += 500_000_000
        cal._accept(t, edge, solve(6.0, 2.0), np.array([5]))
    assert math.degrees(rotation_angle_rad(cal._e.rotation[0])) < 2.0
    for _ in range(3):
        t += 500_000_000
        cal._accept(t, edge, solve(6.0, 0.4), np.array([5]))
    assert math.degrees(rotation_angle_rad(cal._e.rotation[0])) == pytest.approx(6.0, abs=0.01)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_a_sensor_seeing_only_the_back_is_not_placed_half_round_the_actor(motion: np.ndarray, seed: int) -> None:
    """A view of the back keeps the measured positions under swapped labels (SENSORS.md) and, read as labelled,
    fits a pose turned about half round the actor. With the typical trackers' noise (50 mm per axis mirrored,
    20 mm face-on) a single frame's fits differ by less than a clean ratio, so the mirrored-frame test must still
    catch most frames: b is placed within a few degrees, where without the test it lands 150-180 deg off."""
    mirror = np.asarray(UNIFORM.mirror)

    def run(config: CalibratorConfig) -> float:
        cal = RuntimeCalibrator(config=config)
        for s in ("a", "b"):
            cal.add_sensor(s, tilt_of(POSES[s]))
        noise = np.random.default_rng(seed)
        for f in range(0, 90):
            a = observe(motion[f], POSES["a"]) + noise.normal(0.0, 0.02, (20, 3))
            b = observe(motion[f], POSES["b"])[mirror] + noise.normal(0.0, 0.05, (20, 3))
            cal.update(f * TICK_NS, ["a", "b"], np.stack([a, b])[:, None], np.ones((2, 1, 20)), "a")
        return relative_error(cal, "a", "b")[0]

    with_test, without = run(CalibratorConfig()), run(CalibratorConfig(mirror_fit_ratio=0.0))
    print(f"seed {seed}: b's rotation error {with_test:.1f} deg with the mirrored-frame test, {without:.1f} without")
    assert without > 90.0
    assert with_test < 5.0


def test_report_of_fixed_sensors_gives_each_its_best_edge(rng: np.random.Generator) -> None:
    """A fixed sensor (the anchor, or posed by hand) reports the edge with the most frames among those with an
    estimate (the first such in the order of the others): report() finds them in one table of pair rows; here
    against the per-sensor search it replaced, on random edge tables."""
    cal = RuntimeCalibrator()
    ids = [f"s{k}" for k in range(9)]
    for k, sensor_id in enumerate(ids):
        cal.add_sensor(sensor_id)
        if k % 2:
            cal.set(sensor_id, np.eye(4))
    edges = cal._e
    for _ in range(20):
        edges.has[:] = rng.random(len(edges.has)) < 0.4
        edges.frames[:] = rng.integers(0, 4, len(edges.frames))
        edges.residual_mm[:] = rng.random(len(edges.residual_mm)) * 100.0
        edges.joints[:] = rng.integers(0, 20, len(edges.joints))
        cal._version += 1
        got = {c.sensor_id: c for c in cal.report()}
        for k, sensor_id in enumerate(ids):
            if not (cal._s.fixed[k] and cal._s.parent_edge[k] < 0):
                continue
            rows = cal._edges_of(k)
            rows = rows[edges.has[rows]]
            if len(rows) == 0:
                assert got[sensor_id].frames_used == 0 and math.isnan(got[sensor_id].residual_mm)
                continue
            e = int(rows[np.argmax(edges.frames[rows])])
            assert got[sensor_id].frames_used == edges.frames[e]
            assert got[sensor_id].joints_used == edges.joints[e]
            assert got[sensor_id].residual_mm == edges.residual_mm[e]
