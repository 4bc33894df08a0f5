"""The per-sensor pipeline: to uniform, statuses, smoothing (section 4.2), packing; checked through the wire."""

from __future__ import annotations

import numpy as np
import pytest

from mocap_node.pipeline import SensorPipeline, Smoothing, settle_status
from mocap_node.sources.base import BodyObservation, SensorFrame
from shared import protocol
from shared.kinematics import default_bone_lengths
from shared.packets import rebuild_body
from shared.topology import (
    BONE_CHILD,
    BONE_OF_JOINT,
    BONE_PARENT,
    KINECT_V1,
    KINECT_V2,
    ROOT,
    UNIFORM,
    JointStatus,
)

TRACKED = np.int8(JointStatus.TRACKED)


def pose(rng: np.random.Generator, spine_m: tuple[float, float, float] = (0.2, 0.9, 2.6)) -> np.ndarray:
    """(20, 3) a standing skeleton in the sensor frame with the default bone lengths and random limb directions."""
    lengths = default_bone_lengths()
    down, up = np.array([0.0, -1.0, 0.0]), np.array([0.0, 1.0, 0.0])
    # Facing the sensor (-Z), the actor's left is the sensor's right: -X in the Kinect convention.
    side = {"Left": np.array([-1.0, 0.0, 0.0]), "Right": np.array([1.0, 0.0, 0.0])}
    joints = np.zeros((20, 3))
    joints[ROOT] = spine_m
    order = [UNIFORM.index(n) for n in (
        "HipCenter", "ShoulderCenter", "Head", "ShoulderLeft", "ShoulderRight", "HipLeft", "HipRight",
        "ElbowLeft", "ElbowRight", "KneeLeft", "KneeRight", "WristLeft", "WristRight", "AnkleLeft", "AnkleRight",
        "HandLeft", "HandRight", "FootLeft", "FootRight",
    )]  # fmt: skip  # parents before children
    for child in order:
        name = UNIFORM.joint_names[child]
        bone = int(BONE_OF_JOINT[child])
        if name in ("ShoulderCenter", "Head"):
            direction = up
        elif name.startswith(("Shoulder", "Hip")) and name not in ("HipCenter",):
            direction = side[name.removeprefix("Shoulder").removeprefix("Hip")]
        elif name == "HipCenter":
            direction = down
        else:
            direction = down + rng.normal(0.0, 0.4, 3)
        joints[child] = joints[BONE_PARENT[bone]] + lengths[bone] * direction / np.linalg.norm(direction)
    return joints


def bone_directions(joints_m: np.ndarray) -> np.ndarray:
    d = joints_m[..., BONE_CHILD, :] - joints_m[..., BONE_PARENT, :]
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)))


def frame_of(
    joints_m: np.ndarray, t_ns: int = 10**9, status: np.ndarray | None = None, body_id: int = 1
) -> SensorFrame:
    states = np.full(len(joints_m), TRACKED) if status is None else status
    return SensorFrame("s1", t_ns, (BodyObservation(body_id, joints_m, states),), tilt_deg=(-3.0, 0.5))


def through_the_wire(message: protocol.Frame) -> protocol.Frame:
    decoded = protocol.decode(protocol.encode(message))
    assert isinstance(decoded, protocol.Frame)
    return decoded


def test_rebuilt_skeleton_keeps_bone_directions_through_the_wire(rng: np.random.Generator) -> None:
    pipeline = SensorPipeline("s1", KINECT_V1)
    for i in range(20):
        joints = pose(rng)
        sent = through_the_wire(pipeline.process(frame_of(joints, t_ns=10**9 + i)))
        (body,) = sent.bodies
        rebuilt, status = rebuild_body(body, default_bone_lengths(1.6))  # the hub's own lengths
        assert (status == TRACKED).all()
        assert angle_deg(bone_directions(rebuilt), bone_directions(joints)).max() < 0.05
        np.testing.assert_allclose(body.bone_length_m, default_bone_lengths(), atol=2e-4)
        assert abs(body.alpha_deg) < 1.0  # facing the sensor (-Z)


def test_frame_carries_seq_time_tilt_and_sensor_id(rng: np.random.Generator) -> None:
    pipeline = SensorPipeline("left", KINECT_V1)
    first = pipeline.process(frame_of(pose(rng), t_ns=123))
    second = pipeline.process(frame_of(pose(rng), t_ns=456))
    assert (first.seq, second.seq) == (0, 1)
    assert (second.sensor_id, second.t_capture_ns, second.tilt_deg) == ("left", 456, (-3.0, 0.5))


def test_kinect_v2_skeletons_map_onto_the_uniform_joints(rng: np.random.Generator) -> None:
    uniform = pose(rng)
    v2 = np.full((KINECT_V2.n_joints, 3), 9.0)  # the five extra joints sit far away: they must not be used
    v2[KINECT_V2.uniform_index] = uniform
    (body,) = SensorPipeline("s1", KINECT_V2).process(frame_of(v2)).bodies
    rebuilt, _ = rebuild_body(body, default_bone_lengths())
    np.testing.assert_allclose(rebuilt, uniform, atol=1e-9)


def test_settle_status_marks_unusable_joints_unknown() -> None:
    joints = np.ones((20, 3))
    joints[3] = np.nan  # lost
    joints[5, 2] = -0.5  # behind the sensor: impossible for a depth camera
    status = np.full(20, TRACKED)
    status[7] = 5  # not a JointStatus
    settled_joints, settled = settle_status(joints, status)
    assert set(np.flatnonzero(settled == JointStatus.UNKNOWN)) == {3, 5, 7}
    assert (
        np.isnan(settled_joints[[3, 5, 7]]).all()
        and np.isfinite(np.delete(settled_joints, [3, 5, 7], 0)).all()
    )


def test_unknown_joints_travel_as_unknown_and_inferred_ones_raw(rng: np.random.Generator) -> None:
    joints = pose(rng)
    status = np.full(20, TRACKED)
    hand, wrist = UNIFORM.index("HandLeft"), UNIFORM.index("WristRight")
    joints[hand] = np.nan
    status[wrist] = JointStatus.INFERRED
    (body,) = through_the_wire(
        SensorPipeline("s1", KINECT_V1).process(frame_of(joints, status=status))
    ).bodies
    rebuilt, rebuilt_status = rebuild_body(body, default_bone_lengths())
    assert rebuilt_status[hand] == JointStatus.UNKNOWN
    assert rebuilt_status[wrist] == JointStatus.INFERRED
    np.testing.assert_allclose(rebuilt[wrist], joints[wrist], atol=1e-3)  # raw, at the wire's resolution


def test_a_body_without_its_spine_is_not_sent(rng: np.random.Generator) -> None:
    joints = pose(rng)
    status = np.full(20, TRACKED)
    status[ROOT] = JointStatus.UNKNOWN
    assert SensorPipeline("s1", KINECT_V1).process(frame_of(joints, status=status)).bodies == ()


def test_malformed_body_raises_value_error(rng: np.random.Generator) -> None:
    with pytest.raises(ValueError, match="to_uniform"):
        SensorPipeline("s1", KINECT_V1).process(frame_of(pose(rng)[:19]))


def jittered_stream(rng: np.random.Generator, n: int, sigma_m: float) -> tuple[np.ndarray, np.ndarray]:
    still = pose(rng)
    return still, still + rng.normal(0.0, sigma_m, (n, 20, 3))


@pytest.mark.parametrize("mode", ["average", "one_euro"])
def test_smoothing_reduces_jitter_on_a_still_actor(rng: np.random.Generator, mode: str) -> None:
    still, noisy = jittered_stream(rng, 90, sigma_m=0.01)
    pipeline = SensorPipeline("s1", KINECT_V1, Smoothing(mode=mode))
    out = np.stack(
        [pipeline.uniform_bodies(frame_of(j, t_ns=10**9 + i * 33_333_333))[0][1] for i, j in enumerate(noisy)]
    )
    raw_error = np.linalg.norm(noisy[30:] - still, axis=-1).mean()
    smoothed_error = np.linalg.norm(out[30:] - still, axis=-1).mean()
    assert smoothed_error < 0.7 * raw_error, (mode, raw_error, smoothed_error)


def test_joint_average_is_the_mean_of_the_last_k_frames(rng: np.random.Generator) -> None:
    _, noisy = jittered_stream(rng, 6, sigma_m=0.02)
    pipeline = SensorPipeline("s1", KINECT_V1, Smoothing(mode="average", window=3))
    outs = [pipeline.uniform_bodies(frame_of(j, t_ns=i))[0][1] for i, j in enumerate(noisy)]
    np.testing.assert_allclose(outs[-1], noisy[-3:].mean(axis=0), atol=1e-12)


def test_smoothing_state_is_per_body_and_forgotten_when_a_body_leaves(rng: np.random.Generator) -> None:
    a, b = pose(rng), pose(rng, spine_m=(-0.8, 0.9, 3.0))
    pipeline = SensorPipeline("s1", KINECT_V1, Smoothing(mode="average", window=4))
    status = np.full(20, TRACKED)
    for i in range(4):
        frame = SensorFrame(
            "s1", i * 33_000_000, (BodyObservation(1, a, status), BodyObservation(2, b, status))
        )
        bodies = pipeline.uniform_bodies(frame)
    np.testing.assert_allclose(bodies[0][1], a)  # body 1 never averaged with body 2
    np.testing.assert_allclose(bodies[1][1], b)
    # Body 1 leaves for a second, then its id comes back on someone else: no gliding in from the old pose.
    later = SensorFrame("s1", 2_000_000_000, (BodyObservation(1, b, status),))
    np.testing.assert_allclose(pipeline.uniform_bodies(later)[0][1], b)


def test_one_body_frame_fits_the_byte_budget(rng: np.random.Generator) -> None:
    message = SensorPipeline("kinect-1", KINECT_V1).process(frame_of(pose(rng)))
    size = sum(len(part) for part in protocol.encode(message))
    assert size <= 400, size


def test_settle_status_is_the_same_for_int8_and_wider_statuses() -> None:
    """int8 statuses take a lookup table, others two comparisons: every int8 value, NaN, inf and z <= 0 agree."""
    rng = np.random.default_rng(12)
    joints = rng.normal(0.0, 2.0, (26, 20, 3))
    joints[rng.random(joints.shape) < 0.05] = np.nan
    joints[rng.random(joints.shape) < 0.02] = np.inf
    every_int8 = np.arange(-128, 128)
    status = rng.permutation(np.concatenate([every_int8, rng.integers(0, 3, 26 * 20 - 256)])).astype(np.int8)
    status = status.reshape(26, 20)
    got_joints, got = settle_status(joints, status)
    want_joints, want = settle_status(joints, status.astype(np.int64))
    np.testing.assert_array_equal(got_joints, want_joints)
    np.testing.assert_array_equal(got, want)
    assert got.dtype == want.dtype == np.int8
    assert set(np.unique(got)) == {0, 1, 2}
