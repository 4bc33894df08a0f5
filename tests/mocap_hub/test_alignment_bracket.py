"""The aligner's tick arithmetic at its edges: frames exactly at and one ns beyond the deadline on each side, a
frame exactly at the tick, equal stamps, and the rebuild's rotation matrices against scipy's.

The bracket search takes each side's distance to the tick as an unsigned number and lets an empty frame, set just
beyond the deadline, win where no frame serves; these cases pin that it keeps the rule "earlier: t_tick - deadline
<= t <= t_tick, later: t_tick < t <= t_tick + deadline"."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from skeletons import standing_skeleton

from mocap_hub.alignment import FrameAligner, _rotation_matrices
from shared import protocol
from shared.kinematics import default_bone_lengths
from shared.packets import pack_bodies

DEADLINE_NS = 1_000_000
BONES = default_bone_lengths()


def _lengths(sensor_index: np.ndarray, body_id: np.ndarray) -> np.ndarray:
    return np.tile(BONES, (len(sensor_index), 1))


def _frame(seq: int, t_ns: int, x_m: float = 0.0) -> protocol.Frame:
    joints = standing_skeleton(root=(x_m, 1.0, 2.5))[None]
    return protocol.Frame("a", seq, t_ns, pack_bodies([0], joints, np.full((1, 20), 2, dtype=np.int8)))


def _aligner(*stamps_ns: int) -> FrameAligner:
    aligner = FrameAligner(capacity=4, deadline_ns=DEADLINE_NS, own_lengths=True)
    aligner.add_sensor("a")
    for seq, t_ns in enumerate(stamps_ns):
        aligner.push(_frame(seq, t_ns, 0.1 * seq), t_ns)
    return aligner


T_TICK = 10_000_000_000


@pytest.mark.parametrize(
    ("offset_ns", "serves"),
    [(0, True), (-DEADLINE_NS, True), (-DEADLINE_NS - 1, False), (-1, True), (DEADLINE_NS, True),
     (DEADLINE_NS + 1, False), (1, True)],
)  # fmt: skip
def test_a_frame_serves_within_the_deadline_on_either_side(offset_ns: int, serves: bool) -> None:
    got = _aligner(T_TICK + offset_ns).align(T_TICK, _lengths)
    assert got.n == int(serves)
    if serves:
        before = offset_ns <= 0  # a frame at the tick itself is the earlier one
        assert (got.seq_before[0], got.seq_after[0]) == ((0, -1) if before else (-1, 0))
        assert got.weight_after[0] == (0.0 if before else 1.0)
        assert got.t_before_hub_ns[0] == got.t_after_hub_ns[0] == T_TICK + offset_ns


def test_the_nearest_frame_on_each_side_is_taken_and_interpolated() -> None:
    aligner = _aligner(T_TICK - 2 * DEADLINE_NS, T_TICK - 600_000, T_TICK - 200_000, T_TICK + 300_000)
    got = aligner.align(T_TICK, _lengths)
    assert (got.seq_before[0], got.seq_after[0]) == (2, 3)
    np.testing.assert_allclose(got.weight_after, [200_000 / 500_000], rtol=1e-15)
    assert got.t_before_hub_ns[0] == T_TICK - 200_000 and got.t_after_hub_ns[0] == T_TICK + 300_000


def test_equal_stamps_take_the_first_ring_slot_and_an_empty_ring_gives_nothing() -> None:
    got = _aligner(T_TICK - 5, T_TICK - 5).align(T_TICK, _lengths)
    assert got.seq_before.tolist() == [0]
    assert _aligner().align(T_TICK, _lengths).n == 0
    assert _aligner(T_TICK + 5 * DEADLINE_NS).align(T_TICK, _lengths).n == 0


def test_a_tick_far_from_zero_and_before_every_frame() -> None:
    big = 2**61  # hub clocks in ns are far smaller; the unsigned distance must still order every frame
    aligner = _aligner(big - 700_000, big + 100_000)
    got = aligner.align(big, _lengths)
    assert (got.seq_before[0], got.seq_after[0]) == (0, 1)
    assert aligner.align(0, _lengths).n == 0


@pytest.mark.parametrize("n_bodies", [1, 3, 40])
def test_rotation_matrices_match_scipy(rng: np.random.Generator, n_bodies: int) -> None:
    """Rodrigues' formula as the rebuild writes it (components first, (3, K, N)), against scipy, angles up to pi
    and exactly zero."""
    axis = rng.normal(size=(19 * n_bodies, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    rotvec = axis * rng.uniform(0.0, np.pi, size=(19 * n_bodies, 1))
    rotvec[::7] = 0.0
    want = Rotation.from_rotvec(rotvec).as_matrix().reshape(19, n_bodies, 3, 3).transpose(2, 3, 0, 1)
    got = _rotation_matrices(np.ascontiguousarray(rotvec.reshape(19, n_bodies, 3).transpose(2, 0, 1)))
    np.testing.assert_allclose(got, want, atol=1e-14)


def test_no_sensors_and_frames_without_bodies_give_empty_arrays() -> None:
    aligner = FrameAligner(deadline_ns=DEADLINE_NS)
    for step in ("no sensor", "no frame", "a frame without bodies"):
        if step == "no frame":
            aligner.add_sensor("a")
        if step == "a frame without bodies":
            aligner.push(protocol.Frame("a", 0, T_TICK, ()), T_TICK)
        got = aligner.align(T_TICK, _lengths)
        assert got.n == 0, step
        assert got.joints_m.shape == (0, 20, 3) and got.status.shape == (0, 20) and got.bone_length_m.shape == (0, 19)
        assert got.seq_before.shape == got.t_after_hub_ns.shape == got.weight_after.shape == (0,)
