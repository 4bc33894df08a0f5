"""Ranks, the lead token and the reference sensor (section 4.6, Table 1, Fig. 3)."""

from __future__ import annotations

import numpy as np
import pytest

from mocap_hub import ranking
from mocap_hub.ranking import (
    ReferenceSelector,
    circular_distance,
    lead_sensors,
    locality_mask,
    locality_order,
    ranks,
)


def _ring(n: int, radius_m: float = 2.5) -> np.ndarray:
    """(n, 4, 4) sensors on a circle around the origin, listed in a scrambled order."""
    angles = np.radians(np.arange(n) * 360.0 / n)
    transforms = np.tile(np.eye(4), (n, 1, 1))
    transforms[:, 0, 3] = radius_m * np.sin(angles)
    transforms[:, 2, 3] = radius_m * np.cos(angles)
    return transforms


def test_table1_ranks() -> None:
    upper, lower = ranks([0.0, -15.0, 45.0, 70.0, np.nan], [5.0, 29.0, -59.0, 180.0, 0.0])
    np.testing.assert_array_equal(upper, [1, 2, 3, 4, 4])
    np.testing.assert_array_equal(lower, [1, 2, 3, 4, 1])


def test_lead_goes_to_best_rank_and_ties_to_smallest_alpha() -> None:
    ru = np.array([[2, 1, 1, 3], [4, 4, 4, 4]])
    rl = np.array([[1, 1, 1, 1], [4, 4, 4, 4]])
    alpha = np.array([[12.0, 8.0, -3.0, 50.0], [100.0, 120.0, 90.0, 95.0]])
    eligible = np.array([[True, True, True, True], [True, False, False, False]])
    np.testing.assert_array_equal(lead_sensors(ru, rl, alpha, eligible), [2, 0])
    none = lead_sensors(ru, rl, alpha, np.zeros_like(eligible))
    np.testing.assert_array_equal(none, [-1, -1])
    with pytest.raises(ValueError, match=r"\(P, S\)"):
        lead_sensors(ru[0], rl[0], alpha[0], eligible[0])


def test_locality_order_follows_the_angle_around_the_area() -> None:
    transforms = _ring(6)[[3, 0, 5, 1, 4, 2]]
    place = locality_order(transforms)
    # Neighbours on the circle are neighbours in the order (up to the ring's wrap-around).
    order = np.argsort(place)
    angles = np.degrees(np.arctan2(transforms[order, 0, 3], transforms[order, 2, 3]))
    steps = np.diff(np.concatenate([angles, angles[:1] + 360]))
    np.testing.assert_allclose(np.sort(steps), 60.0, atol=1e-6)
    unknown = transforms.copy()
    unknown[2] = np.nan
    assert locality_order(unknown)[2] == 5  # uncalibrated sensors come last
    assert circular_distance(np.array([0, 5]), 0, 6).tolist() == [0, 1]


def test_locality_mask_keeps_k_neighbours_of_the_lead() -> None:
    mask = locality_mask(np.arange(8), np.array([0, -1]), k=1)
    assert mask[0].tolist() == [True, True, False, False, False, False, False, True]
    assert mask[1].all()
    assert locality_mask(np.arange(3), np.array([1]), None).all()


def test_reference_switches_when_the_actor_turns_away() -> None:
    ids = ["a", "b", "c", "d"]
    place = np.arange(4)
    usable = np.ones(4, dtype=bool)
    selector = ReferenceSelector(potential_references=("a", "c", "d"), switch_angle_deg=60.0)
    change = selector.update(ids, [5.0, 80.0, 170.0, 100.0], usable, 0, place)
    assert change is not None and selector.reference == "a"
    # Turned 50 deg: below the switch angle, the reference stays.
    assert selector.update(ids, [50.0, 40.0, 130.0, 140.0], usable, 1, place) is None
    # Turned 95 deg from a: b leads but is not a potential reference; c is one step from b, d two.
    change = selector.update(ids, [95.0, 5.0, 85.0, 175.0], usable, 1, place)
    assert change is not None and selector.reference == "c"
    assert selector.switches == 1
    # A candidate the actor faces worse than the current reference is never chosen.
    assert selector.update(ids, [130.0, 20.0, 65.0, 175.0], usable, 1, place) is None
    with pytest.raises(ValueError, match="switch_angle_deg"):
        ReferenceSelector(switch_angle_deg=0.0)


@pytest.mark.parametrize("in_python", [0, 1000])
def test_lead_sensors_matches_the_formula_it_replaced(
    in_python: int, rng: np.random.Generator, monkeypatch: pytest.MonkeyPatch
) -> None:
    """lead_sensors in numpy (a float64 sum in one call, the row minimum for "any eligible") and in Python floats
    (few cells) give the old formula's leads: random Table 1 ranks, angles with unknowns, sometimes nobody
    eligible."""
    monkeypatch.setattr(ranking, "_LEAD_IN_PYTHON", in_python)
    for _ in range(200):
        n_persons, n_sensors = int(rng.integers(1, 5)), int(rng.integers(1, 9))
        ru = rng.integers(1, 5, (n_persons, n_sensors)).astype(np.int8)
        rl = rng.integers(1, 5, (n_persons, n_sensors)).astype(np.int8)
        alpha = np.where(rng.random(ru.shape) < 0.2, np.nan, rng.choice([-30.0, 5.0, 12.5, 90.0], ru.shape))
        eligible = rng.random(ru.shape) < 0.6
        score = (ru.astype(np.float64) + rl.astype(np.float64)) * 1000.0 + np.where(
            np.isfinite(np.abs(alpha)), np.abs(alpha), 180.0
        )
        score = np.where(eligible, score, np.inf)
        best = np.argmin(score, axis=1)
        want = np.where(np.isfinite(score[np.arange(len(best)), best]), best, -1).astype(np.intp)
        got = lead_sensors(ru, rl, alpha, eligible)
        assert got.dtype == np.intp
        np.testing.assert_array_equal(got, want)


def test_few_ranks_bisected_in_python_equal_the_searchsorted(rng: np.random.Generator, monkeypatch: pytest.MonkeyPatch) -> None:
    """ranks' Python bisect (few angles) and its numpy searchsorted agree on Table 1's limits themselves, either
    side of them, signed zeros, NaN and infinities, and random angles."""
    edges = np.array([10.0, 30.0, 60.0, -10.0, -30.0, -60.0, np.nan, np.inf, -np.inf, 0.0, -0.0, 180.0,
                      np.nextafter(10.0, 0.0), np.nextafter(10.0, 20.0), np.nextafter(-60.0, -70.0)])  # fmt: skip
    for n in range(13):
        alpha = np.where(rng.random(n) < 0.5, rng.choice(edges, n), rng.uniform(-200.0, 200.0, n))
        beta = rng.choice(edges, n)
        got = []
        for limit in (1000, 0):
            monkeypatch.setattr(ranking, "_RANKS_IN_PYTHON", limit)
            got.append(ranks(alpha, beta))
        for python, numpy in zip(*got, strict=True):
            assert python.dtype == numpy.dtype == np.int8
            np.testing.assert_array_equal(python, numpy)
