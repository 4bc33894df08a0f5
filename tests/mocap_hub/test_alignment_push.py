"""FrameAligner.push stores a frame exactly as it was first written: every ring array, counter and raised error the
same, on seeded frames of 0 to more than max_bodies bodies, partial and whole, late, and with body ids an int64
key cannot hold. A pin for any change made to push for speed (merging its numpy stores into fewer calls was tried:
a tuple or list converted into a store costs as much as the scalar stores it replaces)."""

from __future__ import annotations

import numpy as np
import pytest
from skeletons import standing_skeleton

from mocap_hub import alignment
from mocap_hub.alignment import FrameAligner
from shared.packets import pack_bodies
from shared.protocol import Frame
from shared.topology import N_UNIFORM_JOINTS, JointStatus


def _push_as_first_written(aligner: FrameAligner, frame: Frame, t_hub_ns: int) -> bool:
    """FrameAligner.push as first written (the reference)."""
    i = aligner._slot[frame.sensor_id]
    c = aligner._next[i]
    aligner._next[i] = c % aligner.capacity + 1
    t = int(t_hub_ns)
    meta = aligner._meta[i]
    meta[alignment._T, c] = t
    meta[alignment._T_AFTER, c] = 1 - t
    meta[alignment._SEQ, c] = frame.seq
    meta[alignment._STALE, c] = 1
    bodies = frame.bodies[: aligner.max_bodies]
    aligner.dropped_bodies += len(frame.bodies) - len(bodies)
    keys = aligner._body_key[i, c]
    keys[:] = 0
    if bodies:
        packet, raw, rows = aligner._packet[i, c], aligner._raw[i, c], aligner._rows[i, c]
        for b, body in enumerate(bodies):
            keys[b] = body.body_id + 1
            np.concatenate(
                (body.rotvec.reshape(-1), body.root_m, body.valid, body.bone_length_m, body.status), out=packet[b]
            )
            raw[b] = body.raw_joints_m
            rows[b, alignment._ALPHA] = body.alpha_deg
            rows[b, alignment._BETA] = body.beta_deg
        if len(bodies) > aligner._used_bodies:
            aligner._used_bodies = len(bodies)
    late = aligner.last_tick_ns is not None and t < aligner.last_tick_ns
    if late:
        aligner.late_frames += 1
    return not late


def _state(aligner: FrameAligner) -> list[object]:
    arrays = [getattr(aligner, name).copy() for name in FrameAligner._ARRAYS]
    return [*arrays, list(aligner._next), aligner._used_bodies, aligner.dropped_bodies, aligner.late_frames]


def _assert_same(got: FrameAligner, want: FrameAligner) -> None:
    for g, w in zip(_state(got), _state(want), strict=True):
        if isinstance(w, np.ndarray):
            np.testing.assert_array_equal(g, w)  # NaN where NaN, value for value
        else:
            assert g == w


def _frames(rng: np.random.Generator, sensor_ids: list[str], n: int) -> list[Frame]:
    """Seeded frames: 0 to 8 bodies (max_bodies is 6 below), some partly out of view, some body ids huge."""
    frames = []
    for k in range(n):
        n_bodies = int(rng.integers(0, 9))
        joints = np.array([standing_skeleton(root=(float(rng.uniform(-2, 2)), 1.0, float(rng.uniform(2, 4))),
                                             yaw_deg=float(rng.uniform(-180, 180))) for _ in range(n_bodies)])
        joints = joints.reshape(n_bodies, N_UNIFORM_JOINTS, 3) + rng.normal(0.0, 0.01, (n_bodies, N_UNIFORM_JOINTS, 3))
        status = np.full((n_bodies, N_UNIFORM_JOINTS), int(JointStatus.TRACKED), dtype=np.int8)
        status[rng.random(status.shape) < 0.15] = int(JointStatus.INFERRED)
        status[rng.random(status.shape) < 0.05] = int(JointStatus.UNKNOWN)
        ids = [int(i) for i in rng.choice(1000, size=n_bodies, replace=False)]
        if n_bodies and rng.random() < 0.1:  # an id the protocol allows and an int64 key cannot hold
            ids[int(rng.integers(0, n_bodies))] = [2**63 - 2, 2**63 - 1, 2**63, 2**64 - 1][int(rng.integers(0, 4))]
        bodies = pack_bodies(ids, joints, status)
        frames.append(Frame(sensor_ids[k % len(sensor_ids)], k + 1, 1_000_000 * k, bodies))
    return frames


def test_push_stores_every_frame_as_first_written() -> None:
    rng = np.random.default_rng(1234)
    sensor_ids = ["a", "b", "c"]
    got, want = FrameAligner(capacity=4, max_bodies=6), FrameAligner(capacity=4, max_bodies=6)
    for aligner in (got, want):
        for sensor_id in sensor_ids:
            aligner.add_sensor(sensor_id)
    raised = 0
    for k, frame in enumerate(_frames(rng, sensor_ids, 300)):
        t_hub_ns = int(rng.integers(0, 400_000_000))
        if k == 150:
            for aligner in (got, want):
                aligner.last_tick_ns = 200_000_000  # some frames late from here on
        try:
            expected: bool | type[BaseException] = _push_as_first_written(want, frame, t_hub_ns)
        except Exception as exc:  # the reference's error, whatever it is, is the one to match
            expected = type(exc)
        if isinstance(expected, bool):
            assert got.push(frame, t_hub_ns) is expected
        else:
            raised += 1
            with pytest.raises(expected):
                got.push(frame, t_hub_ns)
        _assert_same(got, want)
    assert raised >= 5  # the huge ids were pushed, and raised in both alike
    assert got.late_frames > 0 and got.dropped_bodies > 0 and got._used_bodies == 6
