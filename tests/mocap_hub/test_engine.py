"""The fusion engine on synthetic skeletons with known sensor poses: outputs, flip repair, merge modes, settings."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from skeletons import standing_skeleton

from mocap_hub.calibration import CalibrationState
from mocap_hub.engine import STAGES, EngineConfig, FusedPerson, FusedTick, FusionEngine, impose_bone_lengths
from mocap_hub.merge import UNSEEN_HOLD_S, UNSEEN_SETTLE_S
from mocap_node.sim import load_rig
from shared import protocol
from shared.kinematics import bone_lengths, default_bone_lengths
from shared.packets import pack_bodies
from shared.topology import BONE_OF_JOINT, UNIFORM, JointStatus

PERIOD_NS = 33_333_333
HAND_L, HAND_R = UNIFORM.index("HandLeft"), UNIFORM.index("HandRight")


class Room:
    """arc3's three sensors at their true poses, one actor standing at the origin facing k2 (+Z)."""

    def __init__(self, engine: FusionEngine, rng: np.random.Generator, noise_m: float = 0.01,
                 ray_bias_m: float = 0.0) -> None:
        self.engine = engine
        self.rng = rng
        self.noise_m = noise_m
        self.ray_bias_m = ray_bias_m  # every joint reported this far toward its sensor, as depth trackers do
        self.poses = {s.sensor_id: s.world_from_sensor() for s in load_rig("arc3").sensors}
        self.mirrored: set[str] = set()
        for sensor_id, pose in self.poses.items():
            engine.add_sensor(protocol.Hello(f"node-{sensor_id}", sensor_id, "simulated", "kinect_v1", "test"))
            engine.set_calibration(sensor_id, pose)
            for k in range(4):  # clock pings: node clock = hub clock, 1 ms each way
                t = k * 1_000_000
                engine.clock_sample(sensor_id, t, t + 500_000, t + 510_000, t + 1_010_000)

    def truth(self, t_ns: int) -> np.ndarray:
        return standing_skeleton(root=(0.0, 1.0, 0.0), yaw_deg=180.0 + 2.0 * t_ns / 1e9)

    def step(self, k: int) -> FusedTick:
        t = k * PERIOD_NS
        truth = self.truth(t)
        for sensor_id, pose in self.poses.items():
            inverse = np.linalg.inv(pose)
            local = truth @ inverse[:3, :3].T + inverse[:3, 3] + self.rng.normal(0, self.noise_m, (20, 3))
            local -= self.ray_bias_m * local / np.linalg.norm(local, axis=-1, keepdims=True)
            if sensor_id in self.mirrored:
                local = local[UNIFORM.mirror]
            bodies = pack_bodies([3], local[None], np.full((1, 20), JointStatus.TRACKED, dtype=np.int8))
            self.engine.push_frame(protocol.Frame(sensor_id, k, t, bodies), t + 2_000_000)
        return self.engine.tick(t + 2_000_000)


def _run(config: EngineConfig, rng: np.random.Generator, ticks: int = 45, mirrored: tuple[str, ...] = ()) -> tuple[Room, list[FusedTick]]:
    room = Room(FusionEngine(config), rng)
    room.mirrored = set(mirrored)
    return room, [room.step(k) for k in range(ticks)]


def _error_m(room: Room, tick: FusedTick) -> float:
    person = tick.persons[0]
    truth = room.truth(tick.t_sample_ns)
    return float(np.nanmean(np.linalg.norm(person.joints_m - truth, axis=-1)))


@pytest.mark.parametrize("mode", ["weighted", "table"])
def test_fused_person_follows_the_truth(mode: str, rng: np.random.Generator) -> None:
    room, ticks = _run(EngineConfig(merge_mode=mode, render_delay_s=0.01), rng)
    last = ticks[-1]
    assert len(last.persons) == 1
    person = last.persons[0]
    assert _error_m(room, last) < 0.02
    assert person.sources.shape == (20, 3) and person.sources.any(axis=1).all()
    assert (person.status == JointStatus.TRACKED).all()
    assert ((person.confidence > 0) & (person.confidence <= 1)).all()
    assert person.lead_sensor == "k2" and person.reference_sensor == "k2"
    # every tick's output carries the bone lengths its skeleton was built with (the estimate is refreshed after
    # the output, so a refresh tick too)
    for tick in ticks:
        for fused in tick.persons:
            np.testing.assert_allclose(bone_lengths(fused.joints_m), fused.bone_length_m, atol=1e-9)
    assert last.t_tick_ns - last.t_sample_ns == 10_000_000
    views = {v.sensor_id: v for v in last.sensors}
    assert set(views) == {"k1", "k2", "k3"}
    assert views["k2"].lead and views["k2"].reference and views["k2"].rank_upper == 1
    assert abs(views["k2"].alpha_deg) < 10 and 35 < abs(views["k1"].alpha_deg) < 55
    assert views["k1"].joints_world_m.shape == (1, 20, 3) and views["k1"].person_of_body.tolist() == [0]


@pytest.mark.parametrize("own_lengths", [True, False])
def test_the_trackers_bias_along_the_viewing_ray_is_moved_back(own_lengths: bool, rng: np.random.Generator) -> None:
    """Every sensor reports the joints 30 mm toward itself: with ray_bias_mm 30 the views agree and the fused
    skeleton is the truth; without, each view sits 30 mm off toward its sensor and the fused skeleton with them.
    Views rebuilt with the person's lengths (views_own_lengths False) come out at the person's size too (those
    lengths are measured after the correction: they were once enlarged by it a second time, 1 %)."""
    errors = {}
    for bias_mm in (30.0, 0.0):
        config = EngineConfig(render_delay_s=0.01, ray_bias_mm=bias_mm, views_own_lengths=own_lengths)
        room = Room(FusionEngine(config), rng, noise_m=0.0, ray_bias_m=0.03)
        last = [room.step(k) for k in range(30)][-1]
        truth = room.truth(last.t_sample_ns)
        views = {v.sensor_id: v.joints_world_m[0] for v in last.sensors}
        errors[bias_mm] = (_error_m(room, last), max(np.linalg.norm(j - truth, axis=-1).mean() for j in views.values()))
    assert errors[30.0][0] < 0.001 and errors[30.0][1] < 0.001
    assert errors[0.0][1] == pytest.approx(0.03, abs=0.003)  # each view: 30 mm (the rays fan out a little)
    assert errors[0.0][0] > 0.02  # three views from a 90 deg arc: pulled 30 mm x |mean of their rays|
    with pytest.raises(ValueError, match="ray_bias_mm"):
        EngineConfig(ray_bias_mm=-1.0)
    with pytest.raises(ValueError, match="ray_bias_mm"):
        EngineConfig(ray_bias_mm=float("nan"))


def test_a_mirrored_view_is_swapped_back(rng: np.random.Generator) -> None:
    room, ticks = _run(EngineConfig(render_delay_s=0.01), rng, ticks=20)
    room.mirrored = {"k1"}  # from now on k1 reports left as right
    ticks = [room.step(k) for k in range(20, 50)]
    last = ticks[-1]
    assert {v.sensor_id: v.mirrored for v in last.sensors} == {"k1": True, "k2": False, "k3": False}
    truth = room.truth(last.t_sample_ns)
    k1 = next(v for v in last.sensors if v.sensor_id == "k1").joints_world_m[0]
    assert np.linalg.norm(k1[HAND_L] - truth[HAND_L]) < 0.05  # its view, repaired
    for tick in ticks:
        joints = tick.persons[0].joints_m
        truth = room.truth(tick.t_sample_ns)
        assert np.linalg.norm(joints[HAND_L] - truth[HAND_L]) < np.linalg.norm(joints[HAND_L] - truth[HAND_R])
    assert room.engine.stats()["flips"] >= 1


class _WideLeftShoulder(Room):
    """The actor's left arm 20 mm further out than the right (a left shoulder bone 20 mm longer), measured to 1 mm."""

    def truth(self, t_ns: int) -> np.ndarray:
        joints = super().truth(t_ns)
        shoulder = joints[UNIFORM.index("ShoulderLeft")] - joints[UNIFORM.index("ShoulderCenter")]
        arm = [UNIFORM.index(f"{name}Left") for name in ("Shoulder", "Elbow", "Wrist", "Hand")]
        joints[arm] += 0.02 * shoulder / np.linalg.norm(shoulder)
        return joints


def test_a_mirrored_views_bone_lengths_are_swapped_back_too(rng: np.random.Generator) -> None:
    """Two of three sensors report the actor mirrored: their views are swapped back, and so are the bone lengths
    they measured, so the person's left shoulder comes out the longer one (left unswapped, two thirds of the left
    samples would be the right's)."""
    room = _WideLeftShoulder(FusionEngine(EngineConfig(render_delay_s=0.01)), rng, noise_m=0.001)
    for k in range(10):
        room.step(k)
    room.mirrored = {"k1", "k3"}
    ticks = [room.step(k) for k in range(10, 90)]
    assert {v.sensor_id: v.mirrored for v in ticks[-1].sensors} == {"k1": True, "k2": False, "k3": True}
    lengths = ticks[-1].persons[0].bone_length_m
    left, right = BONE_OF_JOINT[UNIFORM.index("ShoulderLeft")], BONE_OF_JOINT[UNIFORM.index("ShoulderRight")]
    assert lengths[left] - lengths[right] == pytest.approx(0.02, abs=0.003)


def test_without_flip_repair_the_mirrored_view_pulls_the_hands(rng: np.random.Generator) -> None:
    _, repaired = _run(EngineConfig(render_delay_s=0.01), rng, ticks=30, mirrored=("k1",))
    room, plain = _run(EngineConfig(render_delay_s=0.01, flip_repair=False), rng, ticks=30, mirrored=("k1",))
    assert not any(v.mirrored for v in plain[-1].sensors)
    assert _error_m(room, repaired[-1]) < _error_m(room, plain[-1])


def test_locality_keeps_the_merge_near_the_lead(rng: np.random.Generator) -> None:
    _, ticks = _run(EngineConfig(render_delay_s=0.01, locality_k=0), rng, ticks=20)
    sources = ticks[-1].persons[0].sources
    names = [v.sensor_id for v in ticks[-1].sensors]
    assert sources[:, names.index("k2")].all() and not sources[:, [names.index("k1"), names.index("k3")]].any()


def test_smoothing_reduces_jitter(rng: np.random.Generator) -> None:
    def jitter(smoothing: bool) -> float:
        room, ticks = _run(EngineConfig(render_delay_s=0.01, smoothing=smoothing), np.random.default_rng(5), ticks=60)
        return float(np.mean([_error_m(room, t) for t in ticks[30:]]))

    assert jitter(True) < jitter(False)


def test_stage_costs_split_the_tick_cpu_time(rng: np.random.Generator) -> None:
    # The stages are shares of the tick's wall time scaled to its CPU time (engine.STAGES): they add up to it.
    room, _ = _run(EngineConfig(render_delay_s=0.01), rng, ticks=12)
    costs = room.engine.stage_costs_ns()
    total = STAGES.index("total")
    assert costs.shape == (12, len(STAGES))
    assert (costs >= 0).all() and (costs[:, total] > 0).all()
    np.testing.assert_allclose(costs[:, :total].sum(axis=1), costs[:, total], rtol=1e-9)
    stats = room.engine.stats()["stage_cost"]
    assert stats["total"]["p50_ms"] == pytest.approx(float(np.percentile(costs[:, total], 50)) / 1e6)


def test_stats_configure_and_sensor_lifecycle(rng: np.random.Generator, tmp_path: Path) -> None:
    path = tmp_path / "calibration.json"
    room, _ = _run(EngineConfig(render_delay_s=0.01, calibration_path=str(path)), rng, ticks=10)
    engine = room.engine
    stats = engine.stats()
    assert set(stats["stage_cost"]) == set(STAGES)
    assert stats["ticks"] == 10 and stats["frames"] == 30 and stats["late_frames"] == 0
    assert path.is_file()
    reloaded = FusionEngine(EngineConfig(calibration_path=str(path)))
    saved = {c.sensor_id: c.world_from_sensor for c in reloaded.calibration()}
    np.testing.assert_allclose(saved["k3"], room.poses["k3"], atol=1e-9)

    assert engine.configure(merge_mode="table").merge_mode == "table"
    with pytest.raises(ValueError, match="unknown engine settings"):
        engine.configure(colour="red")
    with pytest.raises(ValueError, match="merge_mode"):
        engine.configure(merge_mode="best")
    engine.set_potential_references(["k1", "k3"])
    assert engine.config.potential_references == ("k1", "k3")

    engine.remove_sensor("k3")
    assert [v.sensor_id for v in engine.tick(11 * PERIOD_NS).sensors] == ["k1", "k2"]
    engine.mark_lost("k1")
    tick = engine.tick(11 * PERIOD_NS + 1_000_000)
    assert next(v for v in tick.sensors if v.sensor_id == "k1").joints_world_m.shape == (0, 20, 3)
    with pytest.raises(ValueError, match="unknown sensor"):
        engine.push_frame(protocol.Frame("k9", 0, 0, ()), 0)
    engine.reset_calibration("k2")


def test_a_pose_set_by_hand_stays_until_reset(rng: np.random.Generator) -> None:
    # k3 set 0.5 m off by hand: its views disagree with the fused person by 0.5 m, which makes the pose watch reset
    # a sensor the run-time calibration placed; one the user placed stays (docs/api.md), however it fits.
    room = Room(FusionEngine(EngineConfig()), rng)
    wrong = room.poses["k3"].copy()
    wrong[0, 3] += 0.5
    room.engine.set_calibration("k3", wrong)
    for k in range(90):  # 3 s: the watch would have reset it after about 1 s
        room.step(k)
    k3 = next(c for c in room.engine.calibration() if c.sensor_id == "k3")
    assert k3.method == "manual" and k3.state.value == "locked"
    np.testing.assert_array_equal(k3.world_from_sensor, wrong)
    room.engine.reset_calibration("k3")
    assert next(c for c in room.engine.calibration() if c.sensor_id == "k3").method != "manual"


def test_engine_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="output_rate_hz"):
        EngineConfig(output_rate_hz=0)
    with pytest.raises(ValueError, match="output_rate_hz"):
        EngineConfig(output_rate_hz=0.5)  # below 1 Hz a tick's deadline outgrows the alignment's buffers
    with pytest.raises(ValueError, match="calibration_method"):
        EngineConfig(calibration_method="guess")
    with pytest.raises(ValueError, match="locality_k"):
        EngineConfig(locality_k=-1)


def test_impose_bone_lengths_keeps_directions() -> None:
    joints = standing_skeleton()
    joints[UNIFORM.index("HandRight")] = np.nan
    lengths = default_bone_lengths(1.9)
    out = impose_bone_lengths(joints, lengths)
    known = np.isfinite(bone_lengths(out))
    np.testing.assert_allclose(bone_lengths(out)[known], lengths[known], atol=1e-9)
    assert np.isnan(out[UNIFORM.index("HandRight")]).all()


def test_ticks_without_sensors_frames_or_pings() -> None:
    engine = FusionEngine(EngineConfig())
    assert engine.tick(0).persons == () and engine.tick(1).sensors == ()
    engine.add_sensor(protocol.Hello("node-a", "a", "simulated", "kinect_v2", "test"))
    tick = engine.tick(PERIOD_NS)
    assert tick.persons == () and [v.sensor_id for v in tick.sensors] == ["a"]
    # A frame before any clock ping is placed at its arrival time rather than refused.
    joints = standing_skeleton()[None]
    engine.push_frame(protocol.Frame("a", 0, 123, pack_bodies([0], joints, np.full((1, 20), 2, np.int8))), 2 * PERIOD_NS)
    assert engine.stats()["frames"] == 1


def test_sensors_joining_one_by_one_while_the_first_reference_is_chosen() -> None:
    """Live nodes join at different times: ticks in between must not fail, and a person is fused at last."""
    from mocap_hub.engine import EngineConfig, FusionEngine
    from shared.packets import pack_body
    from shared.protocol import Frame, Hello

    t_ns = 1_000_000_000
    engine = FusionEngine(EngineConfig(), now_ns=lambda: t_ns)
    body = pack_body(0, standing_skeleton(), np.full(20, 2, dtype=np.int8))
    joined: list[str] = []
    fused = 0
    for sensor_id in ("a", "b", "c"):
        engine.add_sensor(Hello("node", sensor_id, "kinect_v2", "kinect_v2", "test"))
        joined.append(sensor_id)
        for seq in range(5):  # fewer ticks than choosing the first reference takes
            t_ns += 33_333_333
            for name in joined:
                engine.clock_sample(name, t_ns - 1_000_000, t_ns, t_ns, t_ns + 1_000_000)
                engine.push_frame(Frame(name, seq, t_ns, (body,)), t_ns + 1_000_000)
            fused += len(engine.tick(t_ns).persons)
    for seq in range(5, 40):
        t_ns += 33_333_333
        for name in joined:
            engine.clock_sample(name, t_ns - 1_000_000, t_ns, t_ns, t_ns + 1_000_000)
            engine.push_frame(Frame(name, seq, t_ns, (body,)), t_ns + 1_000_000)
        fused += len(engine.tick(t_ns).persons)
    assert fused > 0


def test_a_joint_no_sensor_has_is_held_from_the_prediction(rng: np.random.Generator) -> None:
    """When every sensor loses a joint (out of every view) the fused skeleton stays whole: the joint is held
    where the person's prediction puts it, UNKNOWN, with zero confidence, and the bones keep their lengths."""
    engine = FusionEngine(EngineConfig(render_delay_s=0.01))
    room = Room(engine, rng)
    for k in range(30):
        room.step(k)
    foot = UNIFORM.index("FootRight")
    t = 30 * PERIOD_NS
    truth = room.truth(t)
    for sensor_id, pose in room.poses.items():
        inverse = np.linalg.inv(pose)
        local = truth @ inverse[:3, :3].T + inverse[:3, 3]
        status = np.full((1, 20), JointStatus.TRACKED, dtype=np.int8)
        status[0, foot] = JointStatus.UNKNOWN
        engine.push_frame(protocol.Frame(sensor_id, 30, t, pack_bodies([3], local[None], status)), t + 2_000_000)
    person = engine.tick(t + 2_000_000).persons[0]
    assert np.isfinite(person.joints_m).all()
    assert person.status[foot] == JointStatus.UNKNOWN and person.confidence[foot] == 0.0
    assert np.linalg.norm(person.joints_m[foot] - truth[foot]) < 0.05
    np.testing.assert_allclose(bone_lengths(person.joints_m), person.bone_length_m, atol=1e-9)


def test_a_leg_no_sensor_has_for_a_while_settles_under_the_hip(rng: np.random.Generator) -> None:
    """A lower leg every sensor loses (below every field of view) is held where it was for UNSEEN_HOLD_S, then
    settles into its rest pose under the knee instead of staying where it was last seen: here the right leg was
    seen swung out sideways, and it hangs within UNSEEN_HOLD_S + UNSEEN_SETTLE_S. Its joints stay
    UNKNOWN with zero confidence; the left leg, still tracked, does not move."""
    engine = FusionEngine(EngineConfig(render_delay_s=0.01))
    room = Room(engine, rng)
    knee, ankle, foot = (UNIFORM.index(n) for n in ("KneeRight", "AnkleRight", "FootRight"))
    out = np.array([0.3, 0.0, 0.0])

    def step(k: int, lower_leg_seen: bool) -> FusedPerson | None:
        t = k * PERIOD_NS
        reported = room.truth(t)
        status = np.full((1, 20), JointStatus.TRACKED, dtype=np.int8)
        if lower_leg_seen:
            reported[[ankle, foot]] += out  # swung out to the side while the sensors see it
        else:
            status[0, [ankle, foot]] = JointStatus.UNKNOWN
        for sensor_id, pose in room.poses.items():
            inverse = np.linalg.inv(pose)
            local = reported @ inverse[:3, :3].T + inverse[:3, 3] + rng.normal(0, 0.002, (20, 3))
            engine.push_frame(protocol.Frame(sensor_id, k, t, pack_bodies([3], local[None], status)), t + 2_000_000)
        persons = engine.tick(t + 2_000_000).persons
        return persons[0] if persons else None

    for k in range(30):
        seen = step(k, lower_leg_seen=True)
    assert seen is not None
    held = seen.joints_m[ankle].copy()
    ticks_held = int(UNSEEN_HOLD_S * 30) - 2
    ticks_settled = int((UNSEEN_HOLD_S + UNSEEN_SETTLE_S) * 30) + 2
    for k in range(30, 30 + ticks_settled):
        person = step(k, lower_leg_seen=False)
        assert person is not None
        if k == 30 + ticks_held:
            assert np.linalg.norm(person.joints_m[ankle] - held) < 0.02  # still held
    shin = person.joints_m[ankle] - person.joints_m[knee]
    assert np.degrees(np.arccos(-shin[1] / np.linalg.norm(shin))) < 6.0  # hanging (the bone projection tips it)
    assert np.linalg.norm(person.joints_m[ankle] - held) > 0.2
    assert person.joints_m[foot, 1] < person.joints_m[ankle, 1]  # the foot rests toe down
    assert person.status[ankle] == person.status[foot] == JointStatus.UNKNOWN
    assert person.confidence[ankle] == person.confidence[foot] == 0.0
    left_ankle = UNIFORM.index("AnkleLeft")
    assert np.linalg.norm(person.joints_m[left_ankle] - room.truth((29 + ticks_settled) * PERIOD_NS)[left_ankle]) < 0.03
    np.testing.assert_allclose(bone_lengths(person.joints_m), person.bone_length_m, atol=1e-9)


def _persons_compared_equal(rooms: tuple[Room, Room], ticks: int) -> int:
    """Step both rooms `ticks` times; every tick's fused persons must be equal, joints and statuses, array for
    array. Returns how many persons were compared."""
    compared = 0
    for k in range(ticks):
        a, b = rooms[0].step(k), rooms[1].step(k)
        assert len(a.persons) == len(b.persons)
        for pa, pb in zip(a.persons, b.persons, strict=True):
            np.testing.assert_array_equal(pa.joints_m, pb.joints_m)
            np.testing.assert_array_equal(pa.status, pb.status)
            compared += 1
    return compared


def test_frames_prepared_as_they_come_give_the_same_ticks() -> None:
    """FusionEngine.prepare after every frame (as the hub's ingest calls it, between ticks) leaves the ticks as
    they were: the same fused skeletons and statuses, tick by tick, while the learning it runs early and the
    frames it rebuilds are what the next tick would have done first."""
    plain = FusionEngine(EngineConfig(render_delay_s=0.01))
    prepared = FusionEngine(EngineConfig(render_delay_s=0.01))
    rooms = Room(plain, np.random.default_rng(5)), Room(prepared, np.random.default_rng(5))
    push = prepared.push_frame

    def push_and_prepare(frame: protocol.Frame, t_hub_recv_ns: int) -> None:
        push(frame, t_hub_recv_ns)
        prepared.prepare()

    prepared.push_frame = push_and_prepare  # type: ignore[method-assign]
    assert _persons_compared_equal(rooms, 45) > 30


def test_frames_held_for_one_rebuild_ahead_of_the_tick_give_the_same_ticks() -> None:
    """As the live hub runs it: builds held from each tick (hold_builds), prepare after every frame then only
    learns, and build_ahead before the next tick rebuilds every sensor's new frame at once. The ticks are the
    plain engine's, array for array; build_ahead found each tick's new frames unbuilt, and once they are built
    a second call finds none."""
    plain = FusionEngine(EngineConfig(render_delay_s=0.01))
    held = FusionEngine(EngineConfig(render_delay_s=0.01))
    rooms = Room(plain, np.random.default_rng(5)), Room(held, np.random.default_rng(5))
    push, tick = held.push_frame, held.tick
    rebuilt: list[tuple[int, int]] = []

    def push_and_prepare(frame: protocol.Frame, t_hub_recv_ns: int) -> None:
        push(frame, t_hub_recv_ns)
        held.prepare()

    def build_ahead_then_tick(t_ns: int) -> FusedTick:
        rebuilt.append((held.build_ahead(), held.build_ahead()))
        fused = tick(t_ns)
        held.hold_builds()
        return fused

    held.push_frame = push_and_prepare  # type: ignore[method-assign]
    held.tick = build_ahead_then_tick  # type: ignore[method-assign]
    held.hold_builds()
    assert _persons_compared_equal(rooms, 45) > 30
    assert rebuilt == [(len(rooms[1].poses), 0)] * 45


def test_a_calibration_file_that_does_not_load_is_kept_aside_not_saved_over(
    rng: np.random.Generator, tmp_path: Path
) -> None:
    path = tmp_path / "calibration.json"
    room, _ = _run(EngineConfig(render_delay_s=0.01, calibration_path=str(path)), rng, ticks=10)
    document = json.loads(path.read_text())
    good = json.dumps(document)
    # Hand-edited with four decimals: a rotation within 1e-3 loads (as the nearest rotation).
    pose = np.array(document["sensors"]["k3"]["world_from_sensor"])
    document["sensors"]["k3"]["world_from_sensor"] = np.round(pose, 4).tolist()
    path.write_text(json.dumps(document))
    reloaded = {c.sensor_id: c.world_from_sensor for c in FusionEngine(EngineConfig(calibration_path=str(path))).calibration()}
    np.testing.assert_allclose(reloaded["k3"], room.poses["k3"], atol=1e-3)
    # One entry spoilt (a skewed matrix, an infinite tilt, a list for the anchor, bad UTF-8): the file is refused
    # whole, and renamed aside with everything in it, so the first save writes a new file rather than over it.
    for spoil in ("skew", "tilt", "anchor", "utf8"):
        bad = json.loads(good)
        if spoil == "skew":
            bad["sensors"]["k1"]["world_from_sensor"][0][1] = 0.2
        elif spoil == "tilt":
            bad["sensors"]["k1"]["tilt_deg"] = [1e400, 0.0]
        elif spoil == "anchor":
            bad["world_anchor"] = ["k1"]
        text = json.dumps(bad).encode() + (b"\xff" if spoil == "utf8" else b"")
        path.write_bytes(text)
        engine = FusionEngine(EngineConfig(calibration_path=str(path)))
        assert all(c.state == CalibrationState.UNCALIBRATED for c in engine.calibration())
        kept = sorted(tmp_path.glob("calibration.json.unreadable-*"))
        assert not path.exists() and len(kept) == 1 and kept[0].read_bytes() == text, spoil
        kept[0].unlink()
