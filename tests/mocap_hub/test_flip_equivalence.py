"""Flip repair's cheaper arithmetic against the formulas it replaced: the same fit, jitter and decisions, bit for bit.

The oracle below is FlipRepair's fit and jitter average as first written (separate gathers for the fit and the
label-free points, np.mean, a sort for the quantile, per-quantity arrays indexed by slot); FlipRepair now does
them in one gather, with a partition where every point is known and its per-view state in one array, sliced where
the slots are consecutive.
"""

from __future__ import annotations

from collections.abc import Hashable

import numpy as np
import pytest
from skeletons import standing_skeleton

from mocap_hub import flip
from mocap_hub.flip import JITTER_RATE, FlipRepair, forward_direction, forward_directions_upper_lower
from shared.topology import UNIFORM

_LATERAL = np.flatnonzero(UNIFORM.mirror != np.arange(UNIFORM.n_joints))
_CENTRAL = np.flatnonzero(UNIFORM.mirror == np.arange(UNIFORM.n_joints))
_PAIR_LEFT = np.array([j for j in _LATERAL if j < UNIFORM.mirror[j]], dtype=np.intp)
_LABEL_FREE_A = np.concatenate([_CENTRAL, _PAIR_LEFT])
_LABEL_FREE_B = np.concatenate([_CENTRAL, UNIFORM.mirror[_PAIR_LEFT]])


def _oracle_mean_known_distance(offset: np.ndarray) -> np.ndarray:
    distance = np.sqrt((offset * offset) @ np.ones(3))
    known = np.isfinite(distance)
    if known.all():
        return np.asarray(distance.mean(axis=-1))
    count = known.sum(axis=-1)
    total = np.where(known, distance, 0.0).sum(axis=-1)
    return np.divide(total, count, out=np.full(total.shape, np.nan), where=count > 0)


class _Oracle:
    """The fit (N, 2) and the jitter average per key, as FlipRepair first computed them."""

    def __init__(self) -> None:
        self.residual: dict[Hashable, np.ndarray] = {}
        self.jitter: dict[Hashable, float] = {}
        self.ticks: dict[Hashable, int] = {}

    def step(self, keys: list[tuple[str, int]], joints: np.ndarray, fused: np.ndarray) -> np.ndarray:
        both = np.stack([_LATERAL, UNIFORM.mirror[_LATERAL]])
        fit = _oracle_mean_known_distance(np.take(joints, both, axis=1) - np.take(fused, _LATERAL, axis=1)[:, None])
        have_fit = np.isfinite(fit[:, 0] - fit[:, 1])
        diff = joints - fused
        label_free = 0.5 * (np.take(diff, _LABEL_FREE_A, axis=1) + np.take(diff, _LABEL_FREE_B, axis=1))
        residual = np.array([self.residual.get(k, np.full((len(_LABEL_FREE_A), 3), np.nan)) for k in keys])
        step = label_free - residual
        moved = np.sqrt((step * step) @ np.ones(3))
        known = np.isfinite(moved)
        count = known.sum(axis=1)
        ordered = np.sort(np.where(known, moved, np.inf), axis=1)
        sample = ordered[np.arange(len(keys)), np.maximum(count - 1, 0) // 4]
        fresh = (count >= 4) & have_fit
        ticks = np.array([self.ticks.get(k, 0) for k in keys])
        jitter = np.array([self.jitter.get(k, 0.0) for k in keys])
        jitter = np.where(fresh, np.where(ticks > 0, jitter + JITTER_RATE * (sample - jitter), sample), jitter)
        ticks = ticks + fresh
        for k, key in enumerate(keys):
            self.residual[key] = label_free[k]
            self.jitter[key] = float(jitter[k])
            self.ticks[key] = int(ticks[k])
        return fit


@pytest.mark.parametrize("seed", range(4))
def test_fit_and_jitter_match_the_formulas_they_replaced(seed: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """Five views of two persons over 80 ticks, some mirrored, with joints going unknown in some ticks, a view
    leaving and coming back (non-consecutive slots) and the views' order changing (a new key list)."""
    rng = np.random.default_rng(seed)
    fits: list[np.ndarray] = []
    monkeypatch.setattr(flip, "_mean_known_distance", _wrap_fit(flip._mean_known_distance, fits))
    repair, oracle = FlipRepair(), _Oracle()
    truth = np.stack([standing_skeleton(yaw_deg=30.0), standing_skeleton(yaw_deg=200.0) + np.array([1.0, 0.0, 0.0])])
    all_keys = [("s0", 0), ("s0", 1), ("s1", 0), ("s1", 1), ("s2", 0)]
    person = np.array([0, 1, 0, 1, 0])
    mirrored = np.array([False, True, False, False, True])
    keys, views = list(all_keys), np.arange(5)
    for tick in range(80):
        if tick in (20, 50):  # a view leaves, then comes back; the order changes
            views = np.array([0, 1, 2, 4]) if tick == 20 else np.array([4, 0, 1, 2, 3])
            keys = [all_keys[v] for v in views]
        joints = truth[person[views]] + rng.normal(0.0, 0.02, (len(views), 20, 3))
        joints = np.where(mirrored[views, None, None], joints[:, UNIFORM.mirror], joints)
        if tick % 7 == 3:
            joints[rng.random(joints.shape[:2]) < 0.05] = np.nan
        fused = truth[person[views]] + rng.normal(0.0, 0.005, (len(views), 20, 3))
        if tick == 5:
            fused[0] = np.nan  # a view without a fused skeleton: no fit
        fits.clear()
        repair.decide(keys, joints, fused, person=person[views])
        want_fit = oracle.step(keys, joints, fused)
        np.testing.assert_array_equal(fits[0], want_fit)
        state = repair._view_state[repair._slots_of(keys)]
        np.testing.assert_array_equal(state[:, 0], [oracle.jitter[k] for k in keys])
        np.testing.assert_array_equal(state[:, 1], [oracle.ticks[k] for k in keys])


def _wrap_fit(function: object, into: list[np.ndarray]) -> object:
    def recording(offset: np.ndarray) -> np.ndarray:
        result = function(offset)  # type: ignore[operator]
        into.append(result)
        return result

    return recording


@pytest.mark.parametrize("n_persons", [1, 2, 4])
def test_upper_and_lower_forward_directions_in_one_pass_equal_forward_direction(n_persons: int) -> None:
    """forward_directions_upper_lower is forward_direction's "upper" then "lower", bit for bit, unknown and
    degenerate (shoulders on top of each other: NaN) skeletons included."""
    rng = np.random.default_rng(n_persons)
    for trial in range(20):
        joints = standing_skeleton(yaw_deg=float(rng.uniform(-180, 180))) + rng.normal(0, 0.05, (n_persons, 20, 3))
        if trial % 4 == 1:
            joints[0, UNIFORM.index("ShoulderRight")] = joints[0, UNIFORM.index("ShoulderLeft")]
        if trial % 4 == 2:
            joints[-1, UNIFORM.index("HipLeft")] = np.nan
        want = np.concatenate([forward_direction(joints, "upper"), forward_direction(joints, "lower")])
        got = forward_directions_upper_lower(joints)
        assert got.tobytes() == want.tobytes()


@pytest.mark.parametrize("seed", range(3))
def test_few_views_decide_in_python_as_many_views_do_in_numpy(seed: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """decide's per-view decisions in Python floats (few views) and in numpy (many) agree tick by tick: views
    mirrored and not, some flipping mid-way (hysteresis), ambiguous ones, unknown joints and fused skeletons."""
    rng = np.random.default_rng(seed)
    truth = np.stack([standing_skeleton(yaw_deg=-20.0), standing_skeleton(yaw_deg=150.0) + np.array([0.9, 0.0, 0.2])])
    keys = [(f"s{k}", 0) for k in range(6)]
    person = np.array([0, 0, 0, 1, 1, 1])
    repairs = []
    for limit in (100, 0):
        monkeypatch.setattr(flip, "_VIEWS_IN_PYTHON", limit)
        repairs.append(FlipRepair())
    mirrored = np.array([False, True, False, True, False, False])
    for tick in range(60):
        if tick == 30:
            mirrored[[0, 4]] = True  # two trackers change their minds
        joints = truth[person] + rng.normal(0.0, 0.02 + 0.03 * mirrored[:, None, None], (6, 20, 3))
        joints = np.where(mirrored[:, None, None], joints[:, UNIFORM.mirror], joints)
        if tick % 9 == 4:
            joints[2] = np.tile(truth[0, [UNIFORM.index("Spine")]], (20, 1))  # ambiguous: fits both ways
        if tick % 11 == 5:
            joints[rng.random((6, 20)) < 0.1] = np.nan
        fused = truth[person] + rng.normal(0.0, 0.005, (6, 20, 3))
        if tick < 3:
            fused[3:] = np.nan  # person 1 has no fused skeleton yet: the facing hint decides
        hint = np.tile([0.0, 0.0, -1.0], (6, 1))
        got = []
        for repair, limit in zip(repairs, (100, 0), strict=True):
            monkeypatch.setattr(flip, "_VIEWS_IN_PYTHON", limit)
            decided = repair.decide(keys, joints, fused, consensus_forward=hint, person=person)
            got.append((decided.tolist(), repair.flips, repair.kept_person_states, repair.turned_persons,
                        repair._view_state[:6].tobytes()))  # fmt: skip
        assert got[0] == got[1]
