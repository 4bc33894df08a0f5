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
