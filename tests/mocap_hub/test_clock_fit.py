"""The clock fit's robust line (Theil-Sen) against its plain definition: every pair's slope by loops, numpy's
median. The fit runs once a second per sensor over up to 300 arrival minima, so it is written for speed (one
subtraction table, one partition); these cases pin that it gives the same numbers."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from mocap_hub.clock import _median, _theil_sen


def _plain_theil_sen(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    slopes = [(y[j] - y[i]) / (x[j] - x[i]) for i, j in itertools.combinations(range(len(x)), 2) if x[j] != x[i]]
    slope = float(np.median(slopes))
    intercept = float(np.median(y - slope * x))
    scale = 1.4826 * float(np.median(np.abs(y - slope * x - intercept)))
    spread = float(np.sum((x - x.mean()) ** 2))
    return slope, intercept, scale / np.sqrt(spread) if spread > 0 else np.inf


@pytest.mark.parametrize("n", [2, 3, 4, 7, 30, 61])
def test_theil_sen_matches_its_definition(rng: np.random.Generator, n: int) -> None:
    for ties in (False, True):
        x = np.sort(rng.uniform(-60e9, 0.0, n)).round(-6)
        if ties and n > 2:
            x[1] = x[0]  # a repeated x: that pair has no slope
        y = 3e-5 * x + rng.normal(0.0, 2e5, n).round()
        assert _theil_sen(x, y) == _plain_theil_sen(x, y)


def test_median_is_numpys(rng: np.random.Generator) -> None:
    for n in (1, 2, 3, 10, 11, 1000, 1001):
        values = rng.normal(size=n)
        values[: n // 3] = values[0]  # ties at the middle too
        assert _median(values) == float(np.median(values))


def test_a_long_run_keeps_few_pair_tables_and_refits_at_its_own_phase() -> None:
    """Ten minutes of 30 Hz arrivals on three sensors: the pair tables of the window's sizes are not all kept
    (every size from 5 to 300 held 36 MiB), a full window is refitted about ARRIVAL_FITS_PER_WINDOW times per
    window, not once a second, and the sensors refit at different seconds (32 refitting in one second held a tick
    up 25 ms)."""
    from mocap_hub import clock as clock_module

    clock_module._pairs.cache_clear()
    ns = 1_000_000_000
    models = [clock_module.ClockModel() for _ in range(3)]
    fits: list[list[int]] = [[] for _ in models]
    for k, model in enumerate(models):
        fit = model._fit_arrivals

        def counted(fit=fit, seconds=fits[k], model=model) -> None:  # type: ignore[no-untyped-def]
            if len(model._buckets) >= 5:  # as _fit_arrivals: fewer is no fit
                seconds.append(model._buckets[-1][0] // ns)
            fit()

        model._fit_arrivals = counted  # type: ignore[method-assign]
    offsets_ns = [123_000_000, 457_000_000, 789_000_000]
    for t in range(0, 600 * ns, ns // 30):
        for model, offset in zip(models, offsets_ns, strict=True):
            model.add_arrival(t + offset, t + 60_000_000)
    assert clock_module._pairs.cache_info().currsize <= 4
    late = [[s for s in seconds if s >= 400] for seconds in fits]  # the window (300 buckets) is full
    window_fits = clock_module.ARRIVAL_FITS_PER_WINDOW * 200 / 300
    assert all(0.8 * window_fits <= len(s) <= 1.2 * window_fits for s in late), [len(s) for s in late]
    assert len(set(late[0]) & set(late[1]) & set(late[2])) < len(late[0]) / 2
