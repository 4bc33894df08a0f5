"""The simulator's geometry and noise pieces, each against a direct computation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mocap_node.sim import sensor_model as sm
from mocap_node.sim.actor import Actor, ActorSpec, PathSpec, procedural_joints, yaw_matrices
from mocap_node.sim.presets import TYPICAL
from mocap_node.sim.streams import CounterStream
from shared.topology import BONE_CHILD, BONE_OF_JOINT, BONE_PARENT, KINECT_V1, UNIFORM


def test_segment_distance_matches_dense_sampling(rng: np.random.Generator) -> None:
    p0, p1, q0, q1 = (rng.normal(size=(60, 3)) for _ in range(4))
    got = sm.segment_distance(p0, p1, q0, q1)
    s = np.linspace(0, 1, 201)
    a = p0[:, None] + s[None, :, None] * (p1 - p0)[:, None]
    b = q0[:, None] + s[None, :, None] * (q1 - q0)[:, None]
    brute = np.min(np.linalg.norm(a[:, :, None] - b[:, None, :], axis=-1), axis=(1, 2))
    assert np.all(got <= brute + 1e-12)
    np.testing.assert_allclose(got, brute, atol=1e-2)
    # parallel and degenerate segments
    assert sm.segment_distance(
        np.zeros(3), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([1.0, 1, 0])
    ) == pytest.approx(1.0)
    assert sm.segment_distance(
        np.zeros(3), np.zeros(3), np.array([0, 2.0, 0]), np.array([0, 2.0, 0])
    ) == pytest.approx(2.0)


def _standing_in_sensor_frame(distance_m: float, yaw_deg: float) -> np.ndarray:
    """(1, 1, 20, 3) the procedural actor standing distance_m in front of a sensor at the origin, yawed."""
    joints = procedural_joints(np.array([0.0]))
    joints[..., 1] -= 1.0  # sensor 1 m above the floor
    # the actor faces -Z (toward the sensor) at yaw 0
    joints = np.einsum("ij,kmj->kmi", yaw_matrices(np.radians(180.0 + yaw_deg)), joints)
    joints[..., 2] += distance_m
    return joints[:, None]


def test_face_on_nothing_is_hidden_and_side_on_the_far_arm_is() -> None:
    adjacent = sm.adjacent_capsules(UNIFORM)
    radii = sm.capsule_radii_m(TYPICAL)
    face_on = _standing_in_sensor_frame(2.5, 0.0)
    assert not sm.occluded(face_on, face_on, radii, TYPICAL.occlusion_depth_radii, adjacent).any()
    # turned 90 deg: the actor's left side faces the sensor, so the right arm is behind the torso
    side_on = _standing_in_sensor_frame(2.5, -90.0)
    hidden = sm.occluded(side_on, side_on, radii, TYPICAL.occlusion_depth_radii, adjacent)[0, 0]
    names = {UNIFORM.joint_names[j] for j in np.flatnonzero(hidden)}
    assert {"ShoulderRight", "ElbowRight", "HipRight"} <= names
    assert not names & {"ShoulderLeft", "ElbowLeft", "WristLeft", "HandLeft", "Head"}


def test_a_second_body_in_front_hides_the_one_behind() -> None:
    behind = _standing_in_sensor_frame(3.0, 0.0)
    front = _standing_in_sensor_frame(1.8, 0.0)
    both = np.concatenate([behind, front], axis=1)  # (1, 2, 20, 3)
    hidden = sm.occluded(
        both, both, sm.capsule_radii_m(TYPICAL), TYPICAL.occlusion_depth_radii, sm.adjacent_capsules(UNIFORM)
    )
    spine = UNIFORM.index("Spine")
    assert hidden[0, 0, spine] and hidden[0, 0].sum() >= 8
    assert not hidden[0, 1].any()


def test_view_frustum_and_clipping() -> None:
    fov, depth = (60.0, 40.0), (0.5, 4.0)
    points = np.array(
        [[0, 0, 2.0], [1.2, 0, 2.0], [0, 0.8, 2.0], [0, 0, 0.3], [0, 0, 4.5], [-1.1, -0.7, 2.0]]
    )
    np.testing.assert_array_equal(sm.in_view(points, fov, depth), [True, False, False, False, False, True])
    clipped = sm.clip_to_view(points, fov, depth)
    assert sm.in_view(clipped * (1 - 1e-9) + np.array([0, 0, 1e-9]), fov, depth).all()
    np.testing.assert_allclose(clipped[1], [2.0 * np.tan(np.radians(30.0)), 0.0, 2.0])


def test_facing_angle_is_zero_face_on_and_signed_by_side() -> None:
    actor = Actor(ActorSpec(motion="procedural", turntable_dps=90.0))
    joints = actor.joints_at(np.array([0.0, 1.0, 2.0, 3.0]))[:, None]  # yaw 0, 90, 180, 270
    sensor = np.tile([[0.0, 1.0, 2.5]], (4, 1))  # in front of the actor at yaw 0 (+Z)
    psi = sm.facing_angle_deg(joints, sensor)[:, 0]
    # yaw 90 faces +X, the sensor on the actor's right: negative
    np.testing.assert_allclose(np.abs(psi), [0.0, 90.0, 180.0, 90.0], atol=1.0)
    assert psi[1] < 0 < psi[3]


def test_ar1_noise_has_unit_variance_and_rho_between_frames() -> None:
    taps = sm.ar1_taps(0.7)
    assert np.sum(taps**2) == pytest.approx(1.0)
    white = CounterStream(3, "k", "test", 1).normal(0, 200_000 + taps.size - 1)[:, 0]
    noise = sm.ar1_filter(white, taps)
    assert noise.std() == pytest.approx(1.0, abs=0.01)
    assert np.corrcoef(noise[1:], noise[:-1])[0, 1] == pytest.approx(0.7, abs=0.01)
    assert np.corrcoef(noise[2:], noise[:-2])[0, 1] == pytest.approx(0.49, abs=0.01)


def test_counter_streams_give_any_frame_the_same_draws_from_any_start() -> None:
    stream = CounterStream(7, "k1", "noise", 60)
    long = stream.normal(-50, 200)
    np.testing.assert_array_equal(long[80:90], stream.normal(30, 10))
    assert not np.array_equal(CounterStream(8, "k1", "noise", 60).normal(30, 10), long[80:90])
    assert not np.array_equal(CounterStream(7, "k2", "noise", 60).normal(30, 10), long[80:90])


def test_mirror_state_holds_half_a_second_and_follows_the_band() -> None:
    errors = TYPICAL
    n = 15
    # back turned for 5 frames, then face-on: the mirror state entered still lasts 15 frames (0.5 s at 30 Hz)
    psi = np.concatenate(
        [np.zeros(n), np.full(5, 130.0), np.full(40, 30.0), np.full(30, 130.0), np.full(10, 0.0)]
    )
    held = sm.mirror_states(psi[:, None], np.full((psi.size, 1), 0.5), errors, n)[:, 0]
    np.testing.assert_array_equal(np.flatnonzero(held[:45]), np.arange(15))
    assert held[45:75].all() and not held[75:].any()  # a long run ends when the back turns away
    # in the band, the chance rises linearly from 90 to 120 deg
    np.testing.assert_allclose(
        sm.mirror_probability(np.array([80.0, 90.0, 105.0, 120.0, 150.0]), errors), [0, 0, 0.5, 1, 1]
    )
    u = CounterStream(1, "k", "m", 1).uniform(0, 20_000)
    slots = np.repeat(u, n, axis=0)[:200_000]
    raw = sm.mirror_states(
        np.full((200_000, 1), 105.0), slots, dataclasses.replace(errors, mirror_min_s=0.0), 1
    )
    assert raw.mean() == pytest.approx(0.5, abs=0.02)


def test_mirrored_pose_swaps_labels_and_keeps_positions() -> None:
    joints = _standing_in_sensor_frame(2.5, 180.0)[0]  # (1, 20, 3), back to the sensor
    spine = joints[:, UNIFORM.index("Spine")]
    normal = np.array([[0.0, 0.0, 1.0]])
    mirrored = sm.mirror_pose(joints, spine, normal, KINECT_V1.mirror)
    np.testing.assert_array_equal(
        mirrored[0, UNIFORM.index("HandLeft")], joints[0, UNIFORM.index("HandRight")]
    )
    reflected = sm.mirror_pose(joints, spine, normal, KINECT_V1.mirror, reflect=1.0)
    depth_behind = joints[0, UNIFORM.index("FootRight"), 2] - spine[0, 2]
    assert reflected[0, UNIFORM.index("FootLeft"), 2] - spine[0, 2] == pytest.approx(-depth_behind)


def test_interference_needs_two_kinect_v1_close_and_aligned() -> None:
    def pose(x: float, yaw_deg: float) -> np.ndarray:
        p = np.eye(4)
        p[:3, :3] = yaw_matrices(np.radians(yaw_deg))
        p[:3, 3] = [x, 1.0, 0.0]
        return p

    fov, depth = (57.0, 43.0), (0.8, 4.0)
    side_by_side = sm.sensors_interfere(np.stack([pose(0, 0), pose(0.5, 0)]), fov, depth, TYPICAL)
    assert side_by_side[0, 1] and side_by_side[1, 0] and not side_by_side[0, 0]
    assert not sm.sensors_interfere(np.stack([pose(0, 0), pose(0.5, 45)]), fov, depth, TYPICAL)[0, 1]
    assert not sm.sensors_interfere(np.stack([pose(0, 0), pose(5.0, 0)]), fov, depth, TYPICAL)[0, 1]


def test_paths_and_turntable_place_the_actor() -> None:
    circle = Actor(ActorSpec(motion="procedural", path=PathSpec("circle", radius_m=1.0, period_s=8.0)))
    t = np.linspace(0, 8, 33)
    yaw, xz = circle.yaw_position(t)
    np.testing.assert_allclose(np.linalg.norm(xz, axis=1), 1.0)
    heading = np.stack([np.sin(yaw), np.cos(yaw)], axis=1)
    velocity = np.gradient(xz, t, axis=0)
    cos = np.sum(heading * velocity, axis=1) / np.linalg.norm(velocity, axis=1)
    assert np.all(cos > 0.99)  # walks facing the way it goes
    eight = Actor(ActorSpec(motion="procedural", path=PathSpec("figure8", radius_m=1.0, period_s=10.0)))
    _, xz = eight.yaw_position(np.linspace(0, 10, 101))
    assert xz[:, 0].max() == pytest.approx(1.0, abs=0.01) and abs(xz[:, 1]).max() == pytest.approx(
        0.5, abs=0.01
    )
    spin = Actor(ActorSpec(motion="procedural", turntable_dps=36.0))
    yaw, _ = spin.yaw_position(np.array([0.0, 10.0]))
    assert np.degrees(yaw[1] - yaw[0]) == pytest.approx(360.0)


def test_the_cross_faded_seam_keeps_the_bones_rigid() -> None:
    """The clip's bones keep their lengths (its head aside, which the clip itself moves by a millimetre) through
    the seam too, where the cross-fade of positions alone shortened the right arm by up to 5 cm."""
    motion = Actor(ActorSpec(motion="default")).motion
    t = np.arange(0.0, 2 * motion.loop_s, 1.0 / 60.0)
    joints = motion.at(t)
    lengths = np.linalg.norm(joints[:, BONE_CHILD] - joints[:, BONE_PARENT], axis=-1)
    clip = np.linalg.norm(motion.joints_m[0, BONE_CHILD] - motion.joints_m[0, BONE_PARENT], axis=-1)
    body = np.arange(len(clip)) != BONE_OF_JOINT[UNIFORM.index("Head")]
    assert np.abs(lengths[:, body] - clip[body]).max() < 1e-4


def test_the_clip_loops_without_a_jump_at_the_seam() -> None:
    actor = Actor(ActorSpec(motion="default"))
    loop = actor.motion.loop_s
    step = actor.motion.frame_time_s
    t = np.array([loop - step, loop - 1e-9, loop, loop + step])
    joints = actor.motion.at(t)
    jumps = np.linalg.norm(np.diff(joints, axis=0), axis=-1).max(axis=1)
    assert jumps.max() < 0.05  # no more than a frame's motion
    # in place: the root stays above the spot the actor stands on
    root = actor.joints_at(np.linspace(0, 20, 200))[:, UNIFORM.index("HipCenter")]
    assert np.abs(root[:, [0, 2]]).max() < 1e-9
