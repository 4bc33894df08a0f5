"""FrameAligner against a plain per-sensor, per-body re-derivation of every tick: each frame rebuilt afresh with
shared.packets.rebuild_bodies, the bracketing frames picked by a loop, bodies matched by id, interpolated or held.

The aligner rebuilds each frame once (cached, in batches), gathers through one row per body and takes a direct
path when bodies keep their slots; random streams with bodies coming, going and changing slots, dropped, late
and jittered frames, cleared and removed sensors drive both of its paths, and every field must agree."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from skeletons import standing_skeleton

from mocap_hub.alignment import AlignedBodies, FrameAligner
from shared import protocol
from shared.kinematics import default_bone_lengths
from shared.packets import pack_bodies, rebuild_bodies
from shared.topology import ROOT

PERIOD_NS = 33_333_333


def _lengths_of(sensor_id: str, body_id: int) -> np.ndarray:
    """The lookup's bone lengths: a different actor height for every sensor and body."""
    return default_bone_lengths(1.5 + 0.01 * (body_id % 7) + 0.1 * (hash(sensor_id) % 3))


class _Oracle:
    """What the aligner should give, derived per sensor and body with Python loops."""

    def __init__(self, capacity: int, deadline_ns: int) -> None:
        self.capacity, self.deadline_ns = capacity, deadline_ns
        self.frames: dict[str, list[tuple[int, protocol.Frame]]] = {}

    def push(self, frame: protocol.Frame, t_hub_ns: int) -> None:
        ring = self.frames.setdefault(frame.sensor_id, [])
        ring.append((t_hub_ns, frame))
        del ring[: -self.capacity]

    def align(self, t_ns: int, sensor_ids: list[str], own_lengths: bool, max_bodies: int) -> list[dict[str, Any]]:
        earlier, later_only = [], []
        for s, sensor_id in enumerate(sensor_ids):
            ring = self.frames.get(sensor_id, [])
            before = [(t, f) for t, f in ring if -self.deadline_ns <= t - t_ns <= 0]
            after = [(t, f) for t, f in ring if 0 < t - t_ns <= self.deadline_ns]
            b = max(before, key=lambda x: x[0]) if before else None
            a = min(after, key=lambda x: x[0]) if after else None
            a_ids = [p.body_id for p in a[1].bodies[:max_bodies]] if a else []
            b_ids = [p.body_id for p in b[1].bodies[:max_bodies]] if b else []
            if b:
                for packet in b[1].bodies[:max_bodies]:
                    partner = a[1].bodies[a_ids.index(packet.body_id)] if a and packet.body_id in a_ids else None
                    earlier.append(self._body(s, sensor_id, t_ns, b, a if partner else None, packet, partner, own_lengths))
            if a:
                for packet in a[1].bodies[:max_bodies]:
                    if packet.body_id not in b_ids:
                        later_only.append(self._body(s, sensor_id, t_ns, None, a, packet, None, own_lengths))
        return earlier + later_only

    @staticmethod
    def _body(s: int, sensor_id: str, t_ns: int, before: tuple[int, protocol.Frame] | None,
              after: tuple[int, protocol.Frame] | None, packet: protocol.BodyPacket,
              partner: protocol.BodyPacket | None, own_lengths: bool) -> dict[str, Any]:  # fmt: skip
        def rebuilt(p: protocol.BodyPacket) -> tuple[np.ndarray, np.ndarray]:
            lengths = _lengths_of(sensor_id, p.body_id)
            if own_lengths:
                lengths = np.where(np.isfinite(p.bone_length_m), p.bone_length_m, lengths)
            joints, status = rebuild_bodies([p], lengths[None])
            return joints[0], status[0]

        first_joints, first_status = rebuilt(packet)
        if before is not None and partner is not None and after is not None:
            second_joints, second_status = rebuilt(partner)
            w = min(max((t_ns - before[0]) / max(after[0] - before[0], 1), 0.0), 1.0)
            joints = first_joints + w * (second_joints - first_joints)
            joints = np.where(np.isnan(joints), np.where(np.isnan(first_joints), second_joints, first_joints), joints)
            nearer = partner if w >= 0.5 else packet
            return {"sensor_index": s, "body_id": packet.body_id, "joints_m": joints,
                    "status": second_status if w >= 0.5 else first_status, "bone_length_m": nearer.bone_length_m,
                    "alpha_deg": nearer.alpha_deg, "weight_after": w, "seq_before": before[1].seq,
                    "seq_after": after[1].seq, "t_before_hub_ns": before[0], "t_after_hub_ns": after[0]}  # fmt: skip
        held = before if before is not None else after
        assert held is not None
        return {"sensor_index": s, "body_id": packet.body_id, "joints_m": first_joints, "status": first_status,
                "bone_length_m": packet.bone_length_m, "alpha_deg": packet.alpha_deg,
                "weight_after": 0.0 if before is not None else 1.0,
                "seq_before": before[1].seq if before is not None else -1,
                "seq_after": after[1].seq if before is None and after is not None else -1,
                "t_before_hub_ns": held[0], "t_after_hub_ns": held[0]}  # fmt: skip


def _frame(rng: np.random.Generator, sensor_id: str, seq: int, t_ns: int, ids: list[int]) -> protocol.Frame:
    if not ids:
        return protocol.Frame(sensor_id, seq, t_ns, ())
    joints = np.stack([standing_skeleton(root=(rng.uniform(-1, 1), 1.0, 2.5), yaw_deg=rng.uniform(0, 360))
                       + rng.normal(0, 0.02, (20, 3)) for _ in ids])  # fmt: skip
    tracked = rng.random() < 0.5  # half the frames fully tracked (every bone rebuilt), half with gaps
    status = np.where(tracked | (rng.random(joints.shape[:2]) > 0.2), 2, rng.choice([0, 1], size=joints.shape[:2]))
    status[:, ROOT] = 2
    bodies = list(pack_bodies(ids, joints, status.astype(np.int8)))
    for k, body in enumerate(bodies):
        if rng.random() < 0.2:  # a bone the packet has no length for: the lookup's length is needed for it
            lengths = body.bone_length_m.copy()
            lengths[rng.integers(19)] = np.nan
            bodies[k] = replace(body, bone_length_m=lengths)
    return protocol.Frame(sensor_id, seq, t_ns, tuple(bodies))


def _check(got: AlignedBodies, want: list[dict[str, Any]]) -> None:
    assert got.n == len(want)
    for key in ("sensor_index", "body_id", "seq_before", "seq_after", "t_before_hub_ns", "t_after_hub_ns"):
        np.testing.assert_array_equal(getattr(got, key), [w[key] for w in want], err_msg=key)
    for key in ("weight_after", "alpha_deg"):
        np.testing.assert_allclose(getattr(got, key), [w[key] for w in want], atol=1e-12, err_msg=key)
    if want:
        np.testing.assert_allclose(got.joints_m, np.stack([w["joints_m"] for w in want]), atol=1e-9)
        np.testing.assert_array_equal(got.status, np.stack([w["status"] for w in want]))
        np.testing.assert_array_equal(got.bone_length_m, np.stack([w["bone_length_m"] for w in want]))
    assert got.status.dtype == np.int8 and got.joints_m.shape == (got.n, 20, 3)


@pytest.mark.parametrize("seed", range(4))
def test_aligner_matches_a_fresh_rebuild_of_every_tick(seed: int) -> None:
    rng = np.random.default_rng(seed)
    own_lengths = seed % 2 == 0
    capacity, max_bodies = int(rng.integers(3, 9)), int(rng.integers(2, 5))
    aligner = FrameAligner(capacity, max_bodies, PERIOD_NS, own_lengths=own_lengths)
    oracle = _Oracle(capacity, PERIOD_NS)
    sensors = [f"s{i}" for i in range(4)]
    for sensor_id in sensors:
        aligner.add_sensor(sensor_id)
    asked: list[int] = []

    def lookup(sensor_index: np.ndarray, body_id: np.ndarray) -> np.ndarray:
        asked.append(len(sensor_index))
        return np.stack([_lengths_of(aligner.sensor_ids[s], int(b)) for s, b in zip(sensor_index, body_id, strict=True)])

    ids = {s: list(range(int(rng.integers(0, 4)))) for s in sensors}
    seq = dict.fromkeys(sensors, 0)
    later_only = interpolated = held = 0
    for k in range(120):
        t_ns = 10 * PERIOD_NS + k * PERIOD_NS
        for sensor_id in sensors:
            if rng.random() < 0.1:
                continue  # dropped
            if rng.random() < 0.15:  # a body leaves or comes, and the slots are shuffled
                current = ids[sensor_id]
                if current and rng.random() < 0.5:
                    current.pop(int(rng.integers(len(current))))
                else:
                    current.append(int(rng.integers(0, 50)))
                ids[sensor_id] = list(dict.fromkeys(current))
                rng.shuffle(ids[sensor_id])
            t_frame = t_ns + int(rng.normal(0, 4e6)) - (3 * PERIOD_NS if rng.random() < 0.05 else 0)
            frame = _frame(rng, sensor_id, seq[sensor_id], t_frame, ids[sensor_id])
            seq[sensor_id] += 1
            aligner.push(frame, t_frame)
            oracle.push(frame, t_frame)
        if rng.random() < 0.03:
            victim = sensors[int(rng.integers(len(sensors)))]
            aligner.clear(victim)
            oracle.frames.pop(victim, None)
        if rng.random() < 0.02 and len(sensors) > 2:
            victim = sensors.pop(int(rng.integers(len(sensors))))
            aligner.remove_sensor(victim)
            oracle.frames.pop(victim, None)
        t_tick = t_ns - int(rng.uniform(0, 2.5) * PERIOD_NS)
        got = aligner.align(t_tick, lookup)
        _check(got, oracle.align(t_tick, aligner.sensor_ids, own_lengths, max_bodies))
        # A body new in the later frame can only come from the matching path; ticks without one mostly take
        # the direct one.
        later_only += bool((got.seq_before < 0).any())
        interpolated += bool((got.seq_after >= 0).any())
        held += bool(((got.seq_before >= 0) & (got.seq_after < 0)).any())
    assert min(later_only, interpolated, held) > 10 and later_only < 100
    if own_lengths:
        assert 0 < sum(asked) < 150  # asked only for the bodies with a bone of no length of their own


def test_each_frame_is_rebuilt_once_with_the_lengths_of_the_first_tick_that_needs_it() -> None:
    aligner = FrameAligner(deadline_ns=PERIOD_NS, own_lengths=False)
    aligner.add_sensor("a")
    calls: list[list[int]] = []
    scale = [1.0]

    def lookup(sensor_index: np.ndarray, body_id: np.ndarray) -> np.ndarray:
        calls.append(body_id.tolist())
        return np.tile(scale[0] * default_bone_lengths(), (len(body_id), 1))

    def frame(seq: int, ids: list[int]) -> protocol.Frame:
        joints = np.stack([standing_skeleton(root=(0.5 * i, 1.0, 2.5)) for i in ids])
        return protocol.Frame("a", seq, seq * PERIOD_NS, pack_bodies(ids, joints, np.full((len(ids), 20), 2)))

    def spine_length_m(out: AlignedBodies) -> np.ndarray:
        return np.linalg.norm(out.joints_m[:, 2] - out.joints_m[:, ROOT], axis=-1)  # bone 1: Spine to ShoulderCenter

    aligner.push(frame(0, [3, 8]), 0)
    aligner.push(frame(1, [8, 3]), PERIOD_NS)
    first = aligner.align(0, lookup)  # both bracketing frames rebuilt in one batch
    scale[0] = 2.0
    second = aligner.align(0, lookup)  # nothing new to rebuild: the cached skeletons, with the lengths then
    assert calls == [[3, 8, 8, 3]]
    np.testing.assert_allclose(spine_length_m(first), default_bone_lengths()[1], atol=1e-9)
    np.testing.assert_array_equal(second.joints_m, first.joints_m)
    aligner.push(frame(2, [3]), 2 * PERIOD_NS)
    third = aligner.align(2 * PERIOD_NS, lookup)  # the new frame only, with the lengths now
    assert calls[1:] == [[3]]
    assert third.body_id.tolist() == [3] and (third.seq_before[0], third.seq_after[0]) == (2, -1)
    np.testing.assert_allclose(spine_length_m(third), 2.0 * default_bone_lengths()[1], atol=1e-9)
