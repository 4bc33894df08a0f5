"""Body packets: a node's skeleton through pack, encode, decode and rebuild keeps its bone directions and joints."""

from __future__ import annotations

import numpy as np
import pytest

from shared.kinematics import (
    confidence_angles,
    decompose,
    default_bone_lengths,
    tracked_bone_lengths,
    uniform_skeleton,
)
from shared.packets import pack_bodies, pack_body, rebuild_bodies, rebuild_body
from shared.protocol import MAX_BONE_LENGTH_M, Frame, decode, encode, required_raw_joints
from shared.topology import BONE_CHILD, BONE_LEVELS, BONE_OF_JOINT, BONE_PARENT, ROOT, UNIFORM, JointStatus

TRACKED, INFERRED, UNKNOWN = JointStatus.TRACKED, JointStatus.INFERRED, JointStatus.UNKNOWN
T_NS = 1_765_000_000_000_000_000
#: raw joints travel as 0.1 mm steps from the root (itself float32): at most 0.05 mm off per coordinate
RAW_ATOL_M = 0.5e-4 + 1e-6


def random_poses(
    rng: np.random.Generator, n: int, p_untracked: float = 0.15
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """n random skeletons in a sensor's view: joints (n, 20, 3) m, status (n, 20), bone lengths (n, 19) m.

    Bone directions are uniform on the sphere (folded and straight limbs included), lengths 80-120 % of the adult
    table. Unknown joints get NaN positions, as some sources report them.
    """
    lengths = default_bone_lengths() * rng.uniform(0.8, 1.2, (n, len(BONE_CHILD)))
    directions = rng.normal(size=(n, len(BONE_CHILD), 3))
    directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
    joints = np.empty((n, 20, 3))
    joints[:, ROOT] = rng.uniform([-1.5, -0.8, 1.0], [1.5, 0.8, 4.5], (n, 3))
    for level in BONE_LEVELS:
        joints[:, BONE_CHILD[level]] = joints[:, BONE_PARENT[level]] + lengths[:, level, None] * directions[:, level]
    p = [1.0 - p_untracked, 2 * p_untracked / 3, p_untracked / 3]
    status = rng.choice(np.array([TRACKED, INFERRED, UNKNOWN], dtype=np.int8), p=p, size=(n, 20))
    status[:, ROOT] = TRACKED
    joints[(status == UNKNOWN) & (rng.random((n, 20)) < 0.5)] = np.nan
    return joints, status, lengths


def through_the_wire(packets: tuple, sensor_id: str = "kinect-1") -> tuple:
    frames = encode(Frame(sensor_id=sensor_id, seq=1, t_capture_ns=T_NS, bodies=packets))
    decoded = decode(frames)
    assert isinstance(decoded, Frame)
    return decoded.bodies


def bone_angle_error_deg(got_m: np.ndarray, want_m: np.ndarray) -> np.ndarray:
    """(..., 19) angle between the bones of two skeletons (..., 20, 3)."""
    a = got_m[..., BONE_CHILD, :] - got_m[..., BONE_PARENT, :]
    b = want_m[..., BONE_CHILD, :] - want_m[..., BONE_PARENT, :]
    cross = np.linalg.norm(np.cross(a, b), axis=-1)
    return np.degrees(np.arctan2(cross, np.sum(a * b, axis=-1)))


def pointing_pose() -> tuple[np.ndarray, np.ndarray]:
    """A standing actor pointing at the sensor with the right arm: hand tracked, wrist and elbow inferred."""
    joints, _, _ = random_poses(np.random.default_rng(5), 1, p_untracked=0.0)
    status = np.full(20, TRACKED, dtype=np.int8)
    status[[UNIFORM.index("ElbowRight"), UNIFORM.index("WristRight")]] = INFERRED
    return joints[0], status


def test_wire_round_trip_keeps_bone_directions_and_joints() -> None:
    rng = np.random.default_rng(11)
    n = 400
    joints, status, lengths = random_poses(rng, n)
    packets: tuple = ()
    for start in range(0, n, 8):  # frames of 8 bodies
        chunk = slice(start, start + 8)
        packets += through_the_wire(pack_bodies(range(start, start + 8), joints[chunk], status[chunk]))
    rebuilt, rebuilt_status = rebuild_bodies(packets, lengths)

    want, want_status = uniform_skeleton(joints, status, lengths)  # the same, without the wire
    np.testing.assert_array_equal(rebuilt_status, want_status)
    valid = np.stack([p.valid for p in packets])
    assert valid.mean() > 0.5  # the poses exercise the angle set, not just raw joints
    error_deg = bone_angle_error_deg(rebuilt, joints)[valid]
    print(f"wire round trip, {n} poses: bone direction error max {error_deg.max():.4f} deg")
    assert error_deg.max() <= 0.05
    known = status != UNKNOWN
    # With the pose's own bone lengths, rebuilding reproduces the pose itself.
    np.testing.assert_allclose(rebuilt[known], joints[known], atol=0.002)
    np.testing.assert_allclose(rebuilt[known], want[known], atol=0.002)
    assert np.isnan(rebuilt[~known]).all()
    print(f"wire round trip, {n} poses: joint error max {np.abs(rebuilt[known] - joints[known]).max() * 1000:.3f} mm")


def test_rebuilt_skeleton_takes_the_hubs_bone_lengths() -> None:
    joints, status, _ = random_poses(np.random.default_rng(12), 50, p_untracked=0.0)
    table = default_bone_lengths(1.6)
    rebuilt, rebuilt_status = rebuild_bodies(through_the_wire(pack_bodies(range(8), joints[:8], status[:8])), table)
    assert (rebuilt_status == TRACKED).all()
    got_lengths = np.linalg.norm(rebuilt[:, BONE_CHILD] - rebuilt[:, BONE_PARENT], axis=-1)
    np.testing.assert_allclose(got_lengths, np.broadcast_to(table, got_lengths.shape), atol=1e-9)
    assert bone_angle_error_deg(rebuilt, joints[:8]).max() <= 0.05


def test_pointing_example_carries_raw_positions_for_exactly_the_joints_without_angles() -> None:
    joints, status = pointing_pose()
    packet = pack_body(3, joints, status)
    arm = [UNIFORM.index(n) for n in ("ElbowRight", "WristRight", "HandRight")]
    np.testing.assert_array_equal(np.flatnonzero(~packet.valid), BONE_OF_JOINT[arm])
    (decoded,) = through_the_wire((packet,))
    np.testing.assert_array_equal(np.flatnonzero(~decoded.valid), BONE_OF_JOINT[arm])
    carried = np.isfinite(decoded.raw_joints_m).all(axis=-1)
    np.testing.assert_array_equal(np.flatnonzero(carried), arm)
    np.testing.assert_allclose(decoded.raw_joints_m[arm], joints[arm], atol=RAW_ATOL_M)

    rebuilt, rebuilt_status = rebuild_body(decoded, default_bone_lengths())
    np.testing.assert_allclose(rebuilt[arm], joints[arm], atol=RAW_ATOL_M)  # the raw positions, as the paper does
    assert (rebuilt_status[arm] == INFERRED).all()  # the tracked hand lost its angle, so it is not tracked
    others = np.setdiff1d(np.arange(20), arm)
    assert (rebuilt_status[others] == TRACKED).all()


def test_one_body_frame_fits_the_byte_budget() -> None:
    joints, status, _ = random_poses(np.random.default_rng(13), 1, p_untracked=0.0)
    tracked = encode(Frame("kinect-1", 123_456, T_NS, (pack_body(0, joints[0], status[0]),)))
    pointing_joints, pointing_status = pointing_pose()
    # The largest header (a 64-byte sensor id, the largest seq and body id, a tilt) with the pointing arm's 3 raw
    # joints, and with every joint but the root inferred, so that all 19 travel raw.
    header = ("k" * 64, 2**63 - 1, 2**63 - 1)
    worst_pointing = encode(Frame(*header, (pack_body(2**64 - 1, pointing_joints, pointing_status),), (-5.0, 0.5)))
    inferred = np.full(20, INFERRED, dtype=np.int8)
    inferred[ROOT] = TRACKED
    all_raw_packet = pack_body(2**64 - 1, pointing_joints, inferred)
    others = np.arange(20) != ROOT
    assert not all_raw_packet.valid.any() and np.isfinite(all_raw_packet.raw_joints_m[others]).all()
    all_raw = encode(Frame(*header, (all_raw_packet,), (-5.0, 0.5)))
    print(
        f"one-body FRAME: {len(tracked[1])} bytes all tracked; worst header: {len(worst_pointing[1])} bytes with"
        f" 3 raw joints, {len(all_raw[1])} bytes with 19"
    )
    assert len(tracked[1]) <= 300
    assert len(worst_pointing[1]) <= 400
    assert len(all_raw[1]) <= 400
    (decoded,) = through_the_wire((all_raw_packet,))
    np.testing.assert_allclose(decoded.raw_joints_m[others], pointing_joints[others], atol=RAW_ATOL_M)


def test_unusable_joints_are_unknown_and_an_unusable_spine_is_refused() -> None:
    joints, status = pointing_pose()
    glitch = joints.copy()
    glitch[UNIFORM.index("HandLeft")] = [1e9, 0.0, 0.0]
    glitch[UNIFORM.index("FootLeft")] = np.nan
    packet = pack_body(1, glitch, status)
    assert packet.status[UNIFORM.index("HandLeft")] == UNKNOWN
    assert packet.status[UNIFORM.index("FootLeft")] == UNKNOWN
    assert through_the_wire((packet,))[0].status[UNIFORM.index("HandLeft")] == UNKNOWN
    # The wire carries raw joints within 3.2 m of the Spine on each axis: a joint further off is a glitch.
    far = joints.copy()
    far[UNIFORM.index("HandRight")] = joints[ROOT] + [0.0, 0.0, 3.3]
    far[UNIFORM.index("WristRight")] = joints[ROOT] + [0.0, -3.19, 0.0]
    packet = pack_body(1, far, status)
    assert packet.status[UNIFORM.index("HandRight")] == UNKNOWN
    assert packet.status[UNIFORM.index("WristRight")] == INFERRED
    (decoded,) = through_the_wire((packet,))
    wrist = UNIFORM.index("WristRight")
    np.testing.assert_allclose(decoded.raw_joints_m[wrist], far[wrist], atol=RAW_ATOL_M)
    no_spine = joints.copy()
    no_spine[ROOT] = np.nan
    with pytest.raises(ValueError, match="Spine"):
        pack_body(1, no_spine, status)
    with pytest.raises(ValueError, match="status"):
        pack_body(1, joints, np.full(20, 3))
    with pytest.raises(ValueError, match="joints_m"):
        pack_body(1, joints[:19], status[:19])
    with pytest.raises(ValueError, match="body ids"):
        pack_bodies([1], np.stack([joints, joints]), np.stack([status, status]))
    with pytest.raises(ValueError, match="unique"):
        pack_bodies([1, 1], np.stack([joints, joints]), np.stack([status, status]))
    with pytest.raises(ValueError, match="unique"):
        pack_bodies([-1], joints[None], status[None])


def test_vectorised_and_single_body_functions_agree() -> None:
    joints, status, lengths = random_poses(np.random.default_rng(14), 6)
    packets = pack_bodies([10, 11, 12, 13, 14, 15], joints, status)
    for b, packet in enumerate(packets):
        single = pack_body(10 + b, joints[b], status[b])
        for name in ("root_m", "rotvec", "valid", "raw_joints_m", "status", "bone_length_m"):
            np.testing.assert_array_equal(getattr(packet, name), getattr(single, name), err_msg=name)
        np.testing.assert_array_equal([packet.alpha_deg, packet.beta_deg], [single.alpha_deg, single.beta_deg])
    rebuilt, rebuilt_status = rebuild_bodies(packets, lengths)
    one, one_status = rebuild_body(packets[2], lengths[2])
    np.testing.assert_array_equal(rebuilt[2], one)
    np.testing.assert_array_equal(rebuilt_status[2], one_status)
    shared_table, _ = rebuild_bodies(packets, lengths[0])
    np.testing.assert_array_equal(shared_table[0], rebuilt[0])
    empty, empty_status = rebuild_bodies([], default_bone_lengths())
    assert empty.shape == (0, 20, 3) and empty_status.shape == (0, 20)
    assert pack_bodies([], np.empty((0, 20, 3)), np.empty((0, 20), dtype=np.int8)) == ()
    with pytest.raises(ValueError, match="bone_length_m"):
        rebuild_bodies(packets, lengths[:2])


def test_confidence_angles_and_bone_lengths_travel() -> None:
    joints, status = pointing_pose()
    packet = pack_body(1, joints, status)
    (decoded,) = through_the_wire((packet,))
    assert abs(decoded.alpha_deg - packet.alpha_deg) <= 0.005 and abs(decoded.beta_deg - packet.beta_deg) <= 0.005
    measured = np.isfinite(packet.bone_length_m)
    np.testing.assert_array_equal(np.isfinite(decoded.bone_length_m), measured)
    np.testing.assert_allclose(decoded.bone_length_m[measured], packet.bone_length_m[measured], atol=5e-5)
    # the bones of the pointing arm that touch an inferred joint are not measured
    assert not measured[BONE_OF_JOINT[[UNIFORM.index("ElbowRight"), UNIFORM.index("WristRight"), UNIFORM.index("HandRight")]]].any()


@pytest.mark.parametrize("n_bodies", [1, 2, 4, 6])
def test_packets_hold_exactly_what_the_kinematics_functions_give(n_bodies: int) -> None:
    # pack_bodies measures in one pass and tests joints cheaply when it can: the packets must be bit for bit what
    # the definitions give, on usual frames, on glitches (far, infinite, NaN joints) and near the coordinate limit.
    rng = np.random.default_rng(60 + n_bodies)
    for case in range(12):
        joints, status, _ = random_poses(rng, n_bodies)
        if case % 3 == 1:
            hand = UNIFORM.index("HandLeft")
            joints[0, hand] = [np.inf, 0.0, 0.0] if case % 2 else joints[0, ROOT] + [3.5, 0.0, 0.0]
        if case % 3 == 2:  # 17-19 m away: inside the limit but past the cheap test
            joints += [0.0, 0.0, rng.uniform(17.0, 19.0)] - joints[:, ROOT, None] * [0.0, 0.0, 1.0]
        _assert_packets_are_the_definitions(joints, status)


@pytest.mark.parametrize("n_bodies", [1, 3])
def test_lost_joints_take_the_cheap_test_and_give_the_definitions(n_bodies: int) -> None:
    # A lost joint (NaN, UNKNOWN: as the pipeline sends it) needs no cleaning; NaN on a known joint, or an UNKNOWN
    # one far off or infinite, still goes the joint-by-joint way. Either way: the definitions, bit for bit.
    rng = np.random.default_rng(70 + n_bodies)
    for case in range(12):
        joints, status, _ = random_poses(rng, n_bodies)
        lost = rng.random(status.shape) < 0.15
        lost[:, ROOT] = False
        status[lost] = UNKNOWN
        joints[lost] = np.nan
        b, j = 0, int(rng.choice(np.delete(np.arange(20), ROOT)))
        if case % 4 == 1:
            joints[b, j, 0] = np.nan  # one coordinate lost
            status[b, j] = UNKNOWN
        elif case % 4 == 2:
            joints[b, j] = np.nan  # NaN but still called known: UNKNOWN in the packet
            status[b, j] = INFERRED
        elif case % 4 == 3:
            joints[b, j] = [np.inf, 0.0, 0.0] if case % 8 == 3 else joints[b, ROOT] + [0.0, 5.0, 0.0]
            status[b, j] = UNKNOWN
        _assert_packets_are_the_definitions(joints, status)


def _assert_packets_are_the_definitions(joints: np.ndarray, status: np.ndarray) -> None:
    n_bodies = len(joints)
    packets = pack_bodies(list(range(n_bodies)), joints, status)
    usable = (np.abs(joints) <= 20.0).all(-1) & (np.abs(joints - joints[:, ROOT, None]) <= 3.2).all(-1)
    clean = np.where(usable[..., None], joints, np.nan)
    states = np.where(usable, status, UNKNOWN).astype(np.int8)
    angles = decompose(clean, states)
    lengths = tracked_bone_lengths(clean, states)
    with np.errstate(invalid="ignore"):
        lengths = np.where(lengths <= MAX_BONE_LENGTH_M, lengths, np.nan)
    alpha, beta = confidence_angles(clean, states)
    raw = np.where(required_raw_joints(angles.valid, states)[..., None], clean, np.nan)
    for b, packet in enumerate(packets):
        np.testing.assert_array_equal(packet.root_m, joints[b, ROOT])
        np.testing.assert_array_equal(packet.rotvec, angles.rotvec[b])
        np.testing.assert_array_equal(packet.valid, angles.valid[b])
        np.testing.assert_array_equal(packet.raw_joints_m, raw[b])
        np.testing.assert_array_equal(packet.status, states[b])
        np.testing.assert_array_equal(packet.bone_length_m, lengths[b])
        np.testing.assert_array_equal([packet.alpha_deg, packet.beta_deg], [alpha[b], beta[b]])
        assert type(packet.alpha_deg) is float and packet.status.dtype == np.int8
