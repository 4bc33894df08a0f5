"""Time alignment: de-jittered capture stamps, the per-tick bracket search, interpolation and hold, late frames."""

from __future__ import annotations

import numpy as np
import pytest
from skeletons import standing_skeleton

from mocap_hub.alignment import CaptureDejitter, FrameAligner, rebuild
from shared import protocol
from shared.kinematics import bone_lengths, default_bone_lengths
from shared.packets import pack_bodies, rebuild_bodies
from shared.topology import ROOT

PERIOD_NS = 33_333_333
BONES = default_bone_lengths()


def _frame(sensor_id: str, seq: int, t_ns: int, roots: dict[int, float]) -> protocol.Frame:
    """A frame whose bodies (by id) stand at x = roots[id]."""
    ids = sorted(roots)
    joints = np.stack([standing_skeleton(root=(roots[i], 1.0, 2.5)) for i in ids]) if ids else np.zeros((0, 20, 3))
    status = np.full((len(ids), 20), 2, dtype=np.int8)
    return protocol.Frame(sensor_id, seq, t_ns, pack_bodies(ids, joints, status) if ids else ())


def _lengths(sensor_index: np.ndarray, body_id: np.ndarray) -> np.ndarray:
    return np.tile(BONES, (len(sensor_index), 1))


@pytest.mark.parametrize("p_untracked", [0.0, 0.4])
def test_rebuild_matches_the_packet_rebuild(rng: np.random.Generator, p_untracked: float) -> None:
    """Both of rebuild's ways (every bone rebuilt: one path product; some not: level by level from raw joints)."""
    joints = np.stack([standing_skeleton(yaw_deg=y) + rng.normal(0, 0.03, (20, 3)) for y in range(0, 360, 30)])
    status = np.where(rng.random(joints.shape[:2]) < p_untracked, rng.choice([0, 1], size=joints.shape[:2]), 2)
    status = status.astype(np.int8)
    status[:, ROOT] = 2
    joints[status == 0] = np.nan
    packets = pack_bodies(range(len(joints)), joints, status)
    lengths = rng.uniform(0.05, 0.45, size=(len(joints), 19))
    if p_untracked:
        lengths[rng.random(lengths.shape) < 0.1] = np.nan  # a bone of unknown length keeps its raw joint
    assert np.stack([p.valid for p in packets]).all() == (p_untracked == 0)
    want, want_status = rebuild_bodies(packets, lengths)
    raw = np.stack([p.raw_joints_m for p in packets])
    raw[:, ROOT] = np.stack([p.root_m for p in packets])
    got, got_status = rebuild(np.stack([p.root_m for p in packets]), np.stack([p.rotvec for p in packets]),
                              np.stack([p.valid for p in packets]), raw, np.stack([p.status for p in packets]), lengths)  # fmt: skip
    np.testing.assert_allclose(got, want, atol=1e-12)
    np.testing.assert_array_equal(got_status, want_status)


def test_dejitter_removes_timestamp_jitter(rng: np.random.Generator) -> None:
    dejitter = CaptureDejitter(30.0)
    true_ns = 5_000_000_000 + np.arange(600) * (PERIOD_NS * (1 + 40e-6))  # a clock 40 ppm fast
    stamped = true_ns + rng.normal(0.0, 2e6, len(true_ns))
    out = np.array([dejitter(int(t)) for t in stamped], dtype=np.float64)
    assert (stamped[300:] - true_ns[300:]).std() > 1.8e6
    assert np.abs(out[300:] - true_ns[300:]).max() < 0.6e6
    assert (out[300:] - true_ns[300:]).std() < 0.25e6
    assert dejitter.period_ns == pytest.approx(PERIOD_NS * (1 + 40e-6), abs=1000)
    # A stamp far off the beat is left as stamped; the next one off the old beat too (a clock step) restarts the
    # fit on it rather than dragging the beat along.
    stepped = int(true_ns[-1] + 10 * PERIOD_NS + 12e6)
    assert dejitter(stepped) == stepped and dejitter.restarts == 0
    assert dejitter(stepped + PERIOD_NS) == stepped + PERIOD_NS
    assert dejitter.restarts == 1
    with pytest.raises(ValueError, match="rate_hz"):
        CaptureDejitter(0.0)
    with pytest.raises(ValueError, match="window_s"):
        CaptureDejitter(30.0, window_s=0.0)


def _stamps(rng: np.random.Generator, seconds: float, rate_hz: float, jitter_ms: float) -> tuple[np.ndarray, np.ndarray]:
    """(true capture times, stamps) of a sensor at rate_hz on the host clock: 1 % of frames dropped and one burst
    of 10, stamps with Gaussian jitter."""
    n = round(seconds * 30)
    true_ns = 7_000_000_000 + 0.37 * PERIOD_NS + np.arange(n) * 1e9 / rate_hz
    keep = rng.random(n) > 0.01
    keep[n // 3 : n // 3 + 10] = False
    return true_ns[keep], np.round(true_ns[keep] + rng.normal(0.0, jitter_ms * 1e6, n)[keep]).astype(np.int64)


@pytest.mark.parametrize("rate_hz", [30.0, 30.0 / 1.001, 30.0 * (1 + 300e-6)])
def test_dejitter_error_keeps_falling_as_the_window_fills(rng: np.random.Generator, rate_hz: float) -> None:
    """Nominal 30 Hz while the sensor runs at 30, 29.97 or 300 ppm fast: from 5 s on every de-jittered stamp is
    well within 1 ms of its true time (a fixed-gain loop stays near 1 ms at this 2 ms jitter), later better still;
    the burst of dropped frames costs nothing, no restart."""
    dejitter = CaptureDejitter(30.0)
    true_ns, stamps = _stamps(rng, 60.0, rate_hz, 2.0)
    error_ms = (np.array([dejitter(int(t)) for t in stamps]) - true_ns) / 1e6
    t_s = (true_ns - true_ns[0]) / 1e9
    assert dejitter.restarts == 0
    assert np.abs(error_ms[(t_s >= 5) & (t_s < 12)]).max() < 0.8
    assert np.percentile(np.abs(error_ms[t_s >= 20]), 99) < 0.5
    assert dejitter.period_ns == pytest.approx(1e9 / rate_hz, rel=20e-6)


def test_dejitter_without_jitter_gives_the_beat_back(rng: np.random.Generator) -> None:
    dejitter = CaptureDejitter(30.0)
    _, stamps = _stamps(rng, 20.0, 30.0, 0.0)
    out = np.array([dejitter(int(t)) for t in stamps])
    assert np.abs(out - stamps).max() <= 1  # ns: the stamps are rounded to whole ns
    assert dejitter(int(stamps[-1])) == int(stamps[-1])  # repeated: left as stamped
    assert dejitter.restarts == 0


def test_dejitter_follows_a_beat_moved_by_less_than_the_restart_bound(rng: np.random.Generator) -> None:
    """The beat's phase moves by 6 ms (too little for the one-stamp restart): the innovations stay on one side,
    the fit restarts within a second and is back within 1 ms soon after."""
    dejitter = CaptureDejitter(30.0)
    true_ns, stamps = _stamps(rng, 40.0, 30.0, 1.0)
    moved = true_ns - true_ns[0] > 20e9
    true_ns = true_ns + np.where(moved, 6e6, 0.0)
    stamps = stamps + np.where(moved, 6_000_000, 0)
    error_ms = (np.array([dejitter(int(t)) for t in stamps]) - true_ns) / 1e6
    t_s = (true_ns - true_ns[0]) / 1e9
    assert dejitter.restarts == 1
    assert np.abs(error_ms[(t_s > 15) & (t_s < 20)]).max() < 0.5
    assert np.abs(error_ms[t_s > 23]).max() < 1.0


@pytest.mark.parametrize("late_ms", [8.0, 12.0])
def test_one_late_stamp_neither_restarts_the_fit_nor_enters_it(rng: np.random.Generator, late_ms: float) -> None:
    """A host hiccup stamps one frame late (beyond the one-stamp bound at 12 ms, far beyond the jitter at 8):
    the 20 s fit carries on and the stamps after it stay as good as before it."""
    dejitter = CaptureDejitter(30.0)
    true_ns, stamps = _stamps(rng, 40.0, 30.0, 0.5)
    t_s = (true_ns - true_ns[0]) / 1e9
    hiccup = int(np.argmax(t_s > 30))
    stamps[hiccup] += round(late_ms * 1e6)
    error_ms = (np.array([dejitter(int(t)) for t in stamps]) - true_ns) / 1e6
    assert dejitter.restarts == 0
    assert np.abs(error_ms[hiccup + 1 : hiccup + 31]).max() < 0.2


def test_a_clock_stepped_back_restarts_the_fit(rng: np.random.Generator) -> None:
    """The host clock steps back 10 s (NTP): within two stamps the fit restarts on the new clock instead of
    passing raw stamps until the clock is back where it was."""
    dejitter = CaptureDejitter(30.0)
    true_ns, stamps = _stamps(rng, 40.0, 30.0, 1.0)
    back = np.where((true_ns - true_ns[0]) > 20e9, 10_000_000_000, 0)
    true_ns, stamps = true_ns - back, stamps - back
    error_ms = (np.array([dejitter(int(t)) for t in stamps]) - true_ns) / 1e6
    stepped = int(np.argmax(back > 0))
    assert dejitter.restarts == 1
    assert np.abs(error_ms[stepped + 60 :]).max() < 1.0


def test_a_stream_off_its_announced_beat_passes_through_as_stamped(rng: np.random.Generator) -> None:
    """A 30 Hz sensor whose node sends two frames in three announces 20 Hz: no 20 Hz beat fits its stamps, so
    the de-jitter stands aside within a few seconds rather than adding error (it made 4.7 ms of a 2 ms jitter)."""
    dejitter = CaptureDejitter(20.0)
    true_ns, stamps = _stamps(rng, 30.0, 30.0, 2.0)
    kept = np.arange(len(stamps)) % 3 != 2
    true_ns, stamps = true_ns[kept], stamps[kept]
    out = np.array([dejitter(int(t)) for t in stamps])
    assert dejitter.bypassed
    late = (true_ns - true_ns[0]) > 5e9
    assert np.array_equal(out[late], stamps[late])


def test_a_stream_on_its_beat_is_never_bypassed(rng: np.random.Generator) -> None:
    """Drops and host hiccups are not a wrong beat: a 30 Hz stream with every tenth frame dropped and a 12 ms
    hiccup every 2 s stays de-jittered."""
    dejitter = CaptureDejitter(30.0)
    true_ns, stamps = _stamps(rng, 30.0, 30.0, 2.0)
    kept = np.arange(len(stamps)) % 10 != 9
    true_ns, stamps = true_ns[kept], stamps[kept].copy()
    stamps[::60] += 12_000_000
    error_ms = (np.array([dejitter(int(t)) for t in stamps]) - true_ns) / 1e6
    assert not dejitter.bypassed
    assert np.percentile(np.abs(error_ms[(true_ns - true_ns[0]) > 10e9]), 90) < 1.0


def test_a_body_is_interpolated_between_the_bracketing_frames() -> None:
    aligner = FrameAligner(deadline_ns=PERIOD_NS)
    aligner.add_sensor("a")
    aligner.push(_frame("a", 0, 0, {7: 0.0}), 0)
    aligner.push(_frame("a", 1, PERIOD_NS, {7: 0.3}), PERIOD_NS)
    out = aligner.align(PERIOD_NS // 3, _lengths)
    assert out.n == 1 and out.body_id.tolist() == [7]
    assert out.weight_after[0] == pytest.approx(1 / 3, abs=1e-6)
    np.testing.assert_allclose(out.joints_m[0, ROOT], [0.1, 1.0, 2.5], atol=1e-6)
    np.testing.assert_allclose(bone_lengths(out.joints_m[0]), BONES, atol=1e-6)  # rebuilt with the given lengths
    assert (out.seq_before[0], out.seq_after[0]) == (0, 1)


def test_frames_built_as_they_come_align_as_the_tick_would_build_them() -> None:
    """build_newest rebuilds each sensor's newest frame once (then there is nothing left to build), with the
    lengths it is given then; the tick's alignment after it is the one an aligner that left the rebuild to the
    tick gives, every array equal."""
    def lengths(sensor_index: np.ndarray, body_id: np.ndarray) -> np.ndarray:
        return np.tile(BONES * (1.0 + 0.01 * body_id[:, None]), 1)

    early, late = FrameAligner(deadline_ns=PERIOD_NS), FrameAligner(deadline_ns=PERIOD_NS)
    built = []
    for aligner in (early, late):
        aligner.add_sensor("a")
        aligner.add_sensor("b")
    for k in range(4):
        for aligner in (early, late):
            aligner.push(_frame("a", k, k * PERIOD_NS, {7: 0.1 * k, 8: 1.0}), k * PERIOD_NS)
            aligner.push(_frame("b", k, k * PERIOD_NS + 5_000_000, {3: -0.1 * k}), k * PERIOD_NS + 5_000_000)
        built.append(early.build_newest(lengths))
        assert early.build_newest(lengths) == 0  # built once
        got, want = early.align(k * PERIOD_NS + PERIOD_NS // 3, lengths), late.align(k * PERIOD_NS + PERIOD_NS // 3, lengths)
        for name in ("joints_m", "status", "sensor_index", "body_id", "weight_after", "bone_length_m"):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name))
    assert built == [2, 2, 2, 2]


def test_hold_within_the_deadline_nothing_beyond_and_late_frames_counted() -> None:
    aligner = FrameAligner(deadline_ns=PERIOD_NS)
    aligner.add_sensor("a")
    aligner.push(_frame("a", 0, 0, {1: 0.5}), 0)
    held = aligner.align(PERIOD_NS // 2, _lengths)
    assert held.n == 1 and held.weight_after[0] == 0.0 and held.seq_after[0] == -1
    np.testing.assert_allclose(held.joints_m[0, ROOT], [0.5, 1.0, 2.5], atol=1e-9)
    assert aligner.align(3 * PERIOD_NS, _lengths).n == 0  # the only frame is beyond the deadline
    assert aligner.push(_frame("a", 1, PERIOD_NS, {1: 0.6}), PERIOD_NS) is False  # older than the last tick
    assert aligner.late_frames == 1


def test_bodies_match_by_id_across_slots_and_new_bodies_are_held() -> None:
    aligner = FrameAligner(deadline_ns=PERIOD_NS)
    aligner.add_sensor("a")
    aligner.add_sensor("b")
    aligner.push(_frame("a", 0, 0, {4: 0.0, 9: 1.0}), 0)
    aligner.push(_frame("a", 1, PERIOD_NS, {2: -1.0, 9: 1.2}), PERIOD_NS)  # 4 left, 2 came, 9 changed slot
    aligner.push(_frame("b", 0, 0, {0: 3.0}), 0)
    out = aligner.align(PERIOD_NS // 2, _lengths)
    roots = {(aligner.sensor_ids[s], int(b)): x for s, b, x in zip(out.sensor_index, out.body_id, out.joints_m[:, ROOT, 0], strict=True)}
    assert roots == pytest.approx({("a", 4): 0.0, ("a", 9): 1.1, ("a", 2): -1.0, ("b", 0): 3.0}, abs=1e-6)
    aligner.remove_sensor("a")
    assert aligner.sensor_ids == ["b"]
    out = aligner.align(PERIOD_NS // 2, _lengths)
    assert out.sensor_index.tolist() == [0] and out.body_id.tolist() == [0]
    with pytest.raises(ValueError, match="capacity"):
        FrameAligner(capacity=1)


def test_own_lengths_give_back_the_sensor_joints() -> None:
    """With own_lengths a body is rebuilt with the lengths its packet carries: the sensor's joints come back
    (to the wire's quantisation) whatever the lookup says; without, the lookup's lengths."""
    frame = _frame("a", 0, 0, {3: 0.2})
    for own in (True, False):
        aligner = FrameAligner(deadline_ns=PERIOD_NS, own_lengths=own)
        aligner.add_sensor("a")
        aligner.push(frame, 0)
        out = aligner.align(0, lambda s, b: np.tile(1.3 * BONES, (len(s), 1)))
        expected = bone_lengths(standing_skeleton(root=(0.2, 1.0, 2.5))) if own else 1.3 * BONES
        np.testing.assert_allclose(bone_lengths(out.joints_m[0]), expected, atol=1e-3)
