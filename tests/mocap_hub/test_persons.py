"""Several people: association of sensor bodies to persons, stable ids, bone-length estimates."""

from __future__ import annotations

import math

import numpy as np
import pytest

import mocap_hub.persons as persons_module
from mocap_hub.persons import Person, PersonTracker, estimate_person_bones
from shared.kinematics import default_bone_lengths
from shared.topology import BONE_OF_JOINT, UNIFORM

TICK_NS = 33_333_333
IDS = ["s0", "s1", "s2"]


def _tick(tracker: PersonTracker, t_ns: int, roots: np.ndarray, body_ids: np.ndarray | None = None) -> np.ndarray:
    """Every sensor sees every actor at `roots` (A, 3); returns the person id of each (sensor, actor) body."""
    n_actors = len(roots)
    sensors = np.repeat(np.arange(3), n_actors)
    ids = np.tile(np.arange(n_actors), 3) if body_ids is None else body_ids
    observed = np.tile(roots, (3, 1))
    index = tracker.associate(
        t_ns, IDS, sensors, ids, observed, np.full(len(sensors), 3.0), np.ones(3, bool), np.array([True, False, False])
    )
    for p in set(index.tolist()) - {-1}:
        mine = index == p
        tracker.observe(t_ns, p, observed[mine].mean(axis=0), np.full((20, 3), np.nan), np.full((1, 19), np.nan))
    return np.array([tracker.persons[i].person_id if i >= 0 else -1 for i in index])


def test_two_people_crossing_keep_their_ids() -> None:
    tracker = PersonTracker()
    t = np.arange(120)
    # Two actors walk past each other along x at 1 m/s, 0.3 m apart in depth at the crossing.
    a = np.stack([-2.0 + t * TICK_NS * 1e-9, np.ones_like(t), 2.5 + 0.15 * np.ones_like(t)], axis=1)
    b = np.stack([2.0 - t * TICK_NS * 1e-9, np.ones_like(t), 2.5 - 0.15 * np.ones_like(t)], axis=1)
    first = _tick(tracker, 0, np.stack([a[0], b[0]]))
    assert sorted(set(first.tolist())) == [0, 1]
    for k in range(1, 120):
        # The trackers swap body ids halfway (as real ones do after an occlusion): the roots still decide.
        body_ids = np.tile([0, 1] if k < 60 else [1, 0], 3)
        got = _tick(tracker, k * TICK_NS, np.stack([a[k], b[k]]), body_ids)
        np.testing.assert_array_equal(got, first)


def test_a_person_leaves_and_comes_back_with_the_same_id() -> None:
    tracker = PersonTracker(lost_after_s=0.5)
    bones = default_bone_lengths(1.62)
    root = np.array([[0.0, 1.0, 2.5]])

    def tick(t_ns: int, visible: bool) -> list[int]:
        if not visible:
            tracker.associate(t_ns, IDS, np.zeros(0, np.intp), np.zeros(0, np.intp), np.zeros((0, 3)),
                              np.zeros(0), np.ones(3, bool), np.ones(3, bool))  # fmt: skip
            return []
        index = tracker.associate(t_ns, IDS, np.array([0]), np.array([7]), root, np.array([3.0]),
                                  np.ones(3, bool), np.ones(3, bool))  # fmt: skip
        tracker.observe(t_ns, int(index[0]), root[0], np.full((20, 3), np.nan), bones[None])
        tracker.update_bones()  # (the engine's learning, after its output)
        return [tracker.persons[int(index[0])].person_id]

    seen = [tick(k * TICK_NS, True) for k in range(30)]
    assert seen[-1] == [0]
    np.testing.assert_allclose(tracker.persons[0].bone_length_m, bones)
    for k in range(30, 60):
        tick(k * TICK_NS, False)
    assert tracker.persons == []
    # Someone else first: other bones, a new id.
    bones_other = bones.copy()
    bones = default_bone_lengths(1.9)
    seen = [tick(k * TICK_NS, True) for k in range(60, 90)]
    assert seen[-1] == [1]
    for k in range(90, 120):
        tick(k * TICK_NS, False)
    bones = bones_other
    seen = [tick(k * TICK_NS, True) for k in range(120, 150)]
    assert seen[-1] == [0]


def test_before_calibration_bodies_match_by_size() -> None:
    tracker = PersonTracker()
    ref_roots = np.array([[0.0, 1.0, 2.0], [1.0, 1.0, 3.0]])
    size_small = float(np.sum(default_bone_lengths(1.62)))
    size_big = float(np.sum(default_bone_lengths(1.95)))
    index = tracker.associate(0, IDS, np.array([0, 0]), np.array([0, 1]), ref_roots, np.array([size_small, size_big]),
                              np.array([True, False, False]), np.array([True, False, False]))  # fmt: skip
    for i, size in zip(index, (1.62, 1.95), strict=True):
        tracker.observe(0, int(i), ref_roots[i], np.full((20, 3), np.nan), default_bone_lengths(size)[None])
    # Sensor 1 (uncalibrated: no world roots) reports the bigger body first.
    index = tracker.associate(TICK_NS, IDS, np.array([1, 1]), np.array([4, 5]), np.full((2, 3), np.nan),
                              np.array([size_big, size_small]), np.array([True, False, False]),
                              np.array([True, False, False]))  # fmt: skip
    assert [tracker.persons[i].person_id for i in index] == [1, 0]


def test_observing_stores_bone_samples_and_updating_estimates_them() -> None:
    tracker = PersonTracker()
    bones = default_bone_lengths(1.9)
    index = tracker.associate(0, IDS, np.array([0]), np.array([0]), np.array([[0.0, 1.0, 2.5]]), np.array([3.0]),
                              np.ones(3, bool), np.ones(3, bool))  # fmt: skip
    for _ in range(12):
        tracker.observe(0, int(index[0]), np.array([0.0, 1.0, 2.5]), np.full((20, 3), np.nan), bones[None])
    person = tracker.persons[0]
    np.testing.assert_allclose(person.bone_length_m, default_bone_lengths())  # observed, not estimated yet
    tracker.update_bones()
    np.testing.assert_allclose(person.bone_length_m, bones)
    assert not person.update_bone_estimate()  # nothing new since


def test_bone_estimate_pools_left_and_right_and_falls_back_to_defaults(rng: np.random.Generator) -> None:
    truth = default_bone_lengths(1.8)
    samples = truth + rng.normal(0, 0.01, (50, 19))
    samples[:, BONE_OF_JOINT[UNIFORM.index("HandLeft")]] = np.nan  # never seen: take the right
    samples[:, BONE_OF_JOINT[UNIFORM.index("Head")]] = np.nan  # never seen at all: default
    got = estimate_person_bones(samples)
    head = BONE_OF_JOINT[UNIFORM.index("Head")]
    assert got[head] == default_bone_lengths()[head]
    others = np.setdiff1d(np.arange(19), head)
    np.testing.assert_allclose(got[others], truth[others], atol=0.006)


def test_bone_estimate_keeps_an_asymmetry_precise_samples_show_and_pools_noisy_ones(rng: np.random.Generator) -> None:
    """A left shoulder 14 mm wider than the right (the simulator's actor): measured to a millimetre the sides stay
    apart; measured with 15 mm of noise (where the trackers' biases are as large) they are pooled."""
    truth = default_bone_lengths(1.8)
    left, right = BONE_OF_JOINT[UNIFORM.index("ShoulderLeft")], BONE_OF_JOINT[UNIFORM.index("ShoulderRight")]
    truth[left] += 0.014
    precise = estimate_person_bones(truth + rng.normal(0, 0.001, (400, 19)))
    np.testing.assert_allclose(precise[[left, right]], truth[[left, right]], atol=0.001)
    noisy = estimate_person_bones(truth + rng.normal(0, 0.015, (400, 19)))
    assert abs(noisy[left] - noisy[right]) < 0.001
    np.testing.assert_allclose(noisy[left], truth[[left, right]].mean(), atol=0.004)


def _two_persons(tracker: PersonTracker) -> None:
    """Persons 0 and 1 at x = 0 and x = 1 (2.5 m in front of the sensors), from the reference's bodies."""
    roots = np.array([[0.0, 1.0, 2.5], [1.0, 1.0, 2.5]])
    index = tracker.associate(0, IDS, np.array([0, 0]), np.array([0, 1]), roots, np.full(2, 3.0),
                              np.ones(3, bool), np.array([True, False, False]))  # fmt: skip
    assert [tracker.persons[i].person_id for i in index] == [0, 1]
    for i in index.tolist():
        tracker.observe(0, i, roots[i], np.full((20, 3), np.nan), np.full((1, 19), np.nan))


def test_bodies_nearest_the_same_person_are_split_by_the_assignment() -> None:
    """Sensor 1's bodies at x = 0.35 and 0.45 are both nearest person 0: the Hungarian assignment (least total
    distance) gives the first to person 0 and the second to person 1, whatever the order of the bodies;
    sensor 2's bodies, each nearest its own person, pair directly."""
    for order in ([0, 1], [1, 0]):
        tracker = PersonTracker(sticky_bonus_m=0.0)
        _two_persons(tracker)
        roots = np.array([[0.35, 1.0, 2.5], [0.45, 1.0, 2.5], [0.95, 1.0, 2.5], [0.05, 1.0, 2.5]])
        roots[:2] = roots[order]
        index = tracker.associate(TICK_NS, IDS, np.array([1, 1, 2, 2]), np.array([3, 4, 5, 6]), roots,
                                  np.full(4, 3.0), np.ones(3, bool), np.array([True, False, False]))  # fmt: skip
        got = [tracker.persons[i].person_id for i in index]
        assert got[2:] == [1, 0]
        assert [got[order.index(0)], got[order.index(1)]] == [0, 1]


def test_a_body_outside_the_gate_pairs_with_nobody_and_sizes_average_in_body_order() -> None:
    tracker = PersonTracker()
    _two_persons(tracker)
    roots = np.array([[0.02, 1.0, 2.5], [3.0, 1.0, 2.5], [0.01, 1.0, 2.5]])
    index = tracker.associate(TICK_NS, IDS, np.array([1, 1, 2]), np.array([3, 4, 5]), roots,
                              np.array([4.0, 9.0, 5.0]), np.ones(3, bool), np.array([True, False, False]))  # fmt: skip
    assert index[1] == -1 and index[0] == index[2] == tracker.person_index(0)
    # Person 0's size (3.0) moves 0.1 of the way to 4.0, then 0.1 of the way to 5.0; person 1 keeps 3.0.
    assert tracker.persons[index[0]].size_m == pytest.approx(3.1 + 0.1 * (5.0 - 3.1), abs=1e-12)
    assert tracker.persons[tracker.person_index(1)].size_m == 3.0


def _random_tracker(rng: np.random.Generator, n_persons: int) -> PersonTracker:
    """A tracker with n_persons persons near the origin (moving, some without a size) and some pairings."""
    tracker = PersonTracker()
    for k in range(n_persons):
        person = Person(10 + k, rng.uniform(-0.8, 0.8, 3), rng.normal(0.0, 0.5, 3), -int(rng.integers(0, 400_000_000)), 0)
        person.size_m = float(rng.uniform(2.0, 4.0)) if rng.random() < 0.7 else math.nan
        tracker.persons.append(person)
    tracker._next_id = 10 + n_persons
    for s in range(4):
        for b in range(3):
            if rng.random() < 0.5:
                tracker._pairing[(f"s{s}", b)] = 10 + int(rng.integers(0, max(n_persons, 1)))
    return tracker


@pytest.mark.parametrize("seed", range(8))
def test_the_few_bodies_match_in_python_floats_equals_the_numpy_match(seed: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """associate's Python-float first match (few bodies and persons) and its numpy match give the same persons,
    pairings and sizes: random persons and bodies, several bodies per sensor (some at one spot: ties the
    assignment must settle), uncalibrated sensors (matched by size), bodies outside the gate, NaN roots."""
    rng = np.random.default_rng(seed)
    ids = [f"s{s}" for s in range(4)]
    for trial in range(60):
        n_persons = int(rng.integers(0, 4))
        state = rng.bit_generator.state
        trackers = []
        for _ in range(2):
            rng.bit_generator.state = state
            trackers.append(_random_tracker(rng, n_persons))
        sensors = np.sort(rng.integers(0, 4, int(rng.integers(1, 9))))
        bodies = np.arange(len(sensors)) % 3
        roots = rng.uniform(-1.0, 1.0, (len(sensors), 3))
        if trial % 3 == 0 and len(roots) > 1:
            roots[1] = roots[0]  # one spot: equal costs
        roots[rng.random(len(roots)) < 0.1] = np.nan
        sizes = np.where(rng.random(len(sensors)) < 0.8, rng.uniform(2.0, 4.0, len(sensors)), np.nan)
        calibrated = rng.random(4) < 0.8
        may_create = rng.random(4) < 0.3
        t_ns = int(rng.integers(0, 300_000_000))
        got = []
        for tracker, limit in zip(trackers, (10**9, 0), strict=True):
            monkeypatch.setattr(persons_module, "_MATCH_IN_PYTHON", limit)
            index = tracker.associate(t_ns, ids, sensors, bodies, roots, sizes, calibrated, may_create)
            got.append((index.tolist(), [p.person_id for p in tracker.persons], dict(tracker._pairing),
                        [p.size_m for p in tracker.persons]))  # fmt: skip
        assert repr(got[0]) == repr(got[1])  # (repr: NaN sizes compare equal)


def _sizes_in_closed_form(current: np.ndarray, who: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """PersonTracker._update_sizes_at_once's running means as first written, every array worked out each call."""
    count = np.bincount(who, minlength=len(current))
    order = np.argsort(who, kind="stable")
    position = np.empty(len(who), dtype=np.intp)
    position[order] = np.arange(len(who)) - np.repeat(np.cumsum(count) - count, count)
    fresh = np.isnan(current)
    share = np.where((position == 0) & fresh[who], 1.0, 0.1) * 0.9 ** (count[who] - 1 - position)
    mean = np.where(fresh, 0.0, current * 0.9**count) + np.bincount(who, weights=share * sizes, minlength=len(current))
    return np.where(count > 0, mean, current)


def test_the_running_sizes_of_many_bodies_keep_the_closed_form(rng: np.random.Generator) -> None:
    """The closed form's arrays kept while the same bodies go to the same persons give the sizes worked out
    afresh, bit for bit: the same assignment tick after tick, a new one, persons without a size yet."""
    tracker = PersonTracker()
    for k in range(4):
        tracker.persons.append(Person(k, np.zeros(3), np.zeros(3), 0, 0))
    who = rng.integers(0, 3, 40)
    for tick in range(12):
        if tick == 6:
            who = rng.integers(0, 4, 40)
        if tick == 8:
            tracker.persons[3].size_m = math.nan
        sizes = rng.uniform(2.0, 4.0, len(who))
        want = _sizes_in_closed_form(np.array([p.size_m for p in tracker.persons]), who, sizes)
        tracker._update_sizes_at_once(who, sizes)
        assert np.array([p.size_m for p in tracker.persons]).tobytes() == want.tobytes()


@pytest.mark.parametrize("n_actors", [1, 3])
def test_pairings_kept_from_last_tick_equal_the_pairings_looked_up(n_actors: int) -> None:
    """associate reads last tick's pairings from what it wrote when the bodies are the same; a tracker made to
    look every pairing up gives the same persons and pairings tick by tick: actors moving, a body lost for a
    while, sensors swapping body ids, a sensor forgotten, a person retired and a new one."""
    rng = np.random.default_rng(n_actors)
    trackers = [PersonTracker(lost_after_s=0.2), PersonTracker(lost_after_s=0.2)]
    roots = np.stack([np.arange(n_actors) * 1.2, np.ones(n_actors), np.full(n_actors, 2.5)], axis=1)
    for k in range(90):
        roots += rng.normal(0.0, 0.01, roots.shape)
        sensors = np.repeat(np.arange(3), n_actors)
        body_ids = np.tile(np.arange(n_actors), 3) if k < 40 else np.tile(np.arange(n_actors)[::-1], 3)
        observed = np.tile(roots, (3, 1)) + rng.normal(0.0, 0.01, (3 * n_actors, 3))
        if k == 85 and n_actors > 1:
            # For one tick the reference's first two bodies trade places and a body is out of every gate
            # (a partial update), then all is as before.
            observed[[0, 1]] = observed[[1, 0]]
            observed[-1] += 3.0
        keep = np.ones(len(sensors), bool)
        if 20 <= k < 30:
            keep[-1] = False  # a body lost for a while
        if 60 <= k < 70:
            keep[:] = False  # nobody: the persons retire
        got = []
        for which, tracker in enumerate(trackers):
            if which == 1:
                tracker._written = None  # look every pairing up
            if k == 50:
                tracker.forget_sensor("s1")
            index = tracker.associate(k * TICK_NS, IDS, sensors[keep], body_ids[keep], observed[keep],
                                      np.full(keep.sum(), 3.0), np.ones(3, bool), np.array([True, False, False]))  # fmt: skip
            for p in set(index.tolist()) - {-1}:
                mine = index == p
                tracker.observe(k * TICK_NS, p, observed[keep][mine].mean(axis=0), np.full((20, 3), np.nan),
                                np.full((1, 19), np.nan))  # fmt: skip
            got.append(([tracker.persons[i].person_id for i in index.tolist()], dict(tracker._pairing)))
        assert got[0] == got[1]


def test_forgetting_a_sensor_drops_the_persons_only_it_saw() -> None:
    """A reset sensor (a wrong pose: a moved reference) may have started a person its displaced views alone see.
    forget_sensor drops such a ghost at the next association, so the sensor's uncalibrated body pairs with the
    person the others see; a person other sensors see too stays."""
    tracker = PersonTracker()
    everyone = np.ones(3, bool)
    # s0 and s1 see the actor at x = 0; s2 (moved, pose not yet known to be wrong) places it 1.5 m away.
    roots = np.array([[0.0, 1.0, 2.5], [0.0, 1.0, 2.5], [1.5, 1.0, 2.5]])
    sensors, bodies, sizes = np.arange(3), np.zeros(3, np.intp), np.full(3, 3.0)
    index = tracker.associate(0, IDS, sensors, bodies, roots, sizes, everyone, everyone)
    ids = [tracker.persons[i].person_id for i in index]
    assert ids[0] == ids[1] != ids[2]
    tracker.forget_sensor("s2")
    assert len(tracker.persons) == 2  # this tick's indices stand until the next association
    # Next tick s2 is uncalibrated: its root is unknown and it is matched by size alone.
    roots[2] = np.nan
    calibrated = np.array([True, True, False])
    index = tracker.associate(TICK_NS, IDS, sensors, bodies, roots, sizes, calibrated, calibrated)
    assert [p.person_id for p in tracker.persons] == [ids[0]]
    np.testing.assert_array_equal(index, [0, 0, 0])


def test_a_body_that_jumps_out_of_its_persons_gate_is_displaced_not_someone_new() -> None:
    """A tracker keeps a body's id while it tracks the same person: a body paired with a person at the last
    association that lands outside every gate (its sensor moved) starts no person of its own and joins none,
    and `displaced` names its person. A body with an id not seen at the last association starts a person there;
    once its person is gone, a displaced body may too."""
    tracker = PersonTracker(lost_after_s=0.5)
    everyone = np.ones(3, bool)
    sensors, sizes = np.arange(3), np.full(3, 3.0)
    roots = np.array([[0.0, 1.0, 2.5]] * 3)
    index = tracker.associate(0, IDS, sensors, np.zeros(3, np.intp), roots, sizes, everyone, everyone)
    np.testing.assert_array_equal(index, [0, 0, 0])
    assert len(tracker.displaced) == 0  # (empty while no body is displaced)
    # s2 is bumped: its body 0 lands 1.2 m away.
    roots[2] = [1.2, 1.0, 2.5]
    index = tracker.associate(TICK_NS, IDS, sensors, np.zeros(3, np.intp), roots, sizes, everyone, everyone)
    assert len(tracker.persons) == 1
    np.testing.assert_array_equal(index, [0, 0, -1])
    np.testing.assert_array_equal(tracker.displaced, [-1, -1, 0])
    # ... and stays displaced while it stays out
    index = tracker.associate(2 * TICK_NS, IDS, sensors, np.zeros(3, np.intp), roots, sizes, everyone, everyone)
    assert len(tracker.persons) == 1 and index[2] == -1 and tracker.displaced[2] == 0
    # A body the sensor did not have at the last association is someone new.
    index = tracker.associate(3 * TICK_NS, IDS, sensors, np.array([0, 0, 5]), roots, sizes, everyone, everyone)
    assert len(tracker.persons) == 2 and index[2] == 1 and len(tracker.displaced) == 0
    # Once its person has left (seen by no one for lost_after_s), a displaced body starts a person.
    tracker = PersonTracker(lost_after_s=0.5)
    tracker.associate(0, IDS, sensors, np.zeros(3, np.intp), roots[:1].repeat(3, 0), sizes, everyone, everyone)
    one = (np.zeros(1, np.intp), np.zeros(1, np.intp), roots[2:], sizes[:1], everyone[:1], everyone[:1])
    for k in range(1, 20):  # s0 alone from here, its body 1.2 m off
        index = tracker.associate(k * TICK_NS, IDS, *one)
        if k < 15:  # (0.47 s)
            assert len(tracker.persons) == 1 and index[0] == -1 and tracker.displaced[0] == 0, k
    assert len(tracker.persons) == 1 and index[0] == 0 and len(tracker.displaced) == 0


def _start(tracker: PersonTracker, t_ns: int, alpha_deg: float, beta_deg: float, body_id: int = 3) -> int:
    """One body of the creating sensor s0 with its own facing angles; returns how many persons there are."""
    tracker.associate(t_ns, IDS, np.array([0]), np.array([body_id]), np.array([[0.0, 1.0, 2.5]]), np.array([3.0]),
                      np.ones(3, bool), np.array([True, False, False]),
                      facing_deg=(np.array([alpha_deg]), np.array([beta_deg])))  # fmt: skip
    return len(tracker.persons)


def test_a_body_facing_its_sensor_starts_a_person_at_once() -> None:
    assert _start(PersonTracker(), 0, 10.0, -20.0) == 1


@pytest.mark.parametrize(("alpha", "beta"), [(80.0, 10.0), (10.0, -75.0), (math.nan, 100.0), (math.nan, math.nan)])
def test_a_body_turned_sideways_waits_before_it_starts_a_person(alpha: float, beta: float) -> None:
    """A side view's labels are a coin toss (the trackers mirror at 90-120 deg), and a person keeps the labels of
    the view that starts it: a body turned past BIRTH_FACING_DEG (by either known angle, or with neither known)
    starts one only after BIRTH_WAIT_S unmatched."""
    tracker = PersonTracker()
    wait_ticks = math.ceil(persons_module.BIRTH_WAIT_S * 1e9 / TICK_NS)
    counts = [_start(tracker, k * TICK_NS, alpha, beta) for k in range(wait_ticks + 1)]
    assert counts[:wait_ticks] == [0] * wait_ticks
    assert counts[wait_ticks] == 1


def test_a_waiting_body_that_turns_to_its_sensor_starts_a_person_then() -> None:
    tracker = PersonTracker()
    assert [_start(tracker, k * TICK_NS, 85.0, 85.0) for k in range(5)] == [0] * 5
    assert _start(tracker, 5 * TICK_NS, 40.0, 30.0) == 1


def test_a_body_gone_for_a_while_waits_afresh() -> None:
    """The wait counts while the body waits at every association: one seen turned sideways, gone for a while
    (associations without it), and back turned sideways waits the whole time again."""
    tracker = PersonTracker()
    wait_ticks = math.ceil(persons_module.BIRTH_WAIT_S * 1e9 / TICK_NS)
    assert _start(tracker, 0, 85.0, 85.0) == 0
    for k in range(1, 2 * wait_ticks):  # nobody there
        tracker.associate(k * TICK_NS, IDS, np.zeros(0, np.intp), np.zeros(0, np.intp), np.zeros((0, 3)),
                          np.zeros(0), np.ones(3, bool), np.array([True, False, False]))  # fmt: skip
    back = 2 * wait_ticks
    counts = [_start(tracker, (back + k) * TICK_NS, 85.0, 85.0) for k in range(wait_ticks)]
    assert counts == [0] * wait_ticks


@pytest.mark.parametrize("rate_hz", [30.0, 4.0, 1.0])
def test_the_wait_is_a_time_whatever_the_tick_rate(rate_hz: float) -> None:
    """A body turned sideways starts a person once BIRTH_WAIT_S has passed, at any output rate (one that
    restarted the wait after a fixed gap never started it below 5 Hz)."""
    tracker = PersonTracker()
    period_ns = round(1e9 / rate_hz)
    started = next(k for k in range(100) if _start(tracker, k * period_ns, 85.0, 85.0) == 1)
    assert started * period_ns >= persons_module.BIRTH_WAIT_S * 1e9
    assert (started - 1) * period_ns < persons_module.BIRTH_WAIT_S * 1e9


def test_a_body_facing_its_sensor_with_one_angle_unknown_starts_at_once() -> None:
    """Hips unknown (beta NaN) and shoulders face-on: the known angle decides; with neither known it waits."""
    assert _start(PersonTracker(), 0, 5.0, math.nan) == 1
    assert _start(PersonTracker(), 0, math.nan, math.nan) == 0
