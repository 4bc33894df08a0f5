"""The clock fit's robust line (Theil-Sen) against its plain definition: every pair's slope by loops, numpy's
median. The arrival fit runs over up to 300 arrival minima per sensor (every second while its window fills, about
every 10 s once it is full) and the ping fit at every pong, so it is written for speed (one subtraction table, one
partition); these cases pin that it gives the same numbers."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from mocap_hub.clock import ClockConfig, ClockModel, _median, _theil_sen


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


def _reference_ping_fit(model: ClockModel) -> None:
    """ClockModel._fit as first written (np.median, np.mean, the deque of pings converted at every fit), kept to
    pin that the fit written for speed (_median, the pings' int64 rows) gives the same numbers."""
    cfg = model.config
    pings = model._pings
    newest = pings[-1][0]
    horizon = newest - int(cfg.window_s * 1e9)
    while pings and pings[0][0] < horizon:
        pings.popleft()
    samples = np.array(pings, dtype=np.int64)
    if not model._has_model:
        model._theta_base = int(samples[0, 1])
    rtt = samples[:, 2]
    n_keep = max(min(cfg.min_fit_samples, len(rtt)), int(np.ceil(cfg.low_rtt_fraction * len(rtt))))
    chosen = np.sort(np.argsort(rtt, kind="stable")[:n_keep])
    x = (samples[chosen, 0] - newest).astype(np.float64)
    y = (samples[chosen, 1] - model._theta_base).astype(np.float64)
    if len(chosen) >= 4 and x.max() - x.min() >= cfg.min_drift_span_s * 1e9:
        slope, _, slope_error = _plain_theil_sen(x, y)
        model._drift_from_pings = (slope, max(slope_error, 1e-8))
    model._drift = model._combined_drift()
    model._offset_rel_ns = float(np.median(y - model._drift * x))
    model._t_ref_ns = int(newest)
    model._has_model = True
    model._mapping = None


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_ping_fit_gives_the_first_fits_numbers(seed: int) -> None:
    """Seeded ping streams (fast then 2 Hz, jittery round trips, pongs out of order, clock jumps, more pings than
    max_pings, gaps past the window, arrivals between): after every ping, the model's drift, offset, reference time
    and mapped times equal those of the fit as first written, exactly."""
    rng = np.random.default_rng(seed)
    config = ClockConfig(max_pings=int(rng.integers(8, 40)), window_s=float(rng.uniform(5.0, 20.0)))
    fast, reference = ClockModel(config), ClockModel(config)
    reference._fit = lambda: _reference_ping_fit(reference)  # type: ignore[method-assign]
    drift, offset_ns, t_ns = float(rng.uniform(-50e-6, 50e-6)), int(rng.integers(-10**9, 10**9)), 0
    for k in range(600):
        t_ns += int(rng.uniform(0.05e9, 0.6e9)) + (int(30e9) if k == 300 else 0)  # one gap longer than the window
        if k in (150, 420):
            offset_ns += int(rng.choice([-1, 1]) * rng.uniform(0.1e9, 3e9))  # the node clock steps
        rtt_ns = int(2e5 + rng.exponential(3e5)) if rng.random() > 0.1 else int(rng.uniform(5e6, 50e6))
        t2 = round(t_ns * (1 + drift)) + offset_ns + rtt_ns // 2
        t3 = t2 + int(rng.integers(10_000, 100_000))
        t4 = t_ns + rtt_ns + (t3 - t2)
        for model in (fast, reference):
            model.add_ping(t_ns, t2, t3, t4)
            if k % 3 == 0:
                model.add_arrival(t2 - 1_000_000, t_ns - 500_000)
        assert fast.jumps == reference.jumps
        assert fast._drift == reference._drift
        assert fast._offset_rel_ns == reference._offset_rel_ns
        assert fast._drift_from_pings == reference._drift_from_pings
        assert (fast.t_ref_hub_ns, fast.offset_ns, fast.n_samples) == (
            reference.t_ref_hub_ns, reference.offset_ns, reference.n_samples)
        assert fast.hub_from_node(t2) == reference.hub_from_node(t2)
    assert fast.jumps >= 2 and fast._drift_from_pings is not None


def test_a_full_ping_fit_refits_its_drift_once_a_refit_period_and_its_offset_at_every_ping(
    rng: np.random.Generator,
) -> None:
    """While the ping fit holds fewer than drift_every_ping_below samples its drift is refitted at every ping;
    from there at most once per drift_refit_s of ping time; the offset follows every ping with the drift it has."""
    config = ClockConfig()
    model = ClockModel(config)
    period_ns = 500_000_000
    refits, offsets = [], []
    fitted_ns = model._drift_fitted_ns
    for k in range(100):
        t1 = 10**12 + k * period_ns
        rtt = int(rng.uniform(2e5, 9e5))
        theta = 5_000_000 + round(40e-6 * k * period_ns) + int(rng.normal(0.0, 5e4))  # 40 ppm, 50 us noise
        model.add_ping(t1, t1 + rtt // 2 + theta, t1 + rtt // 2 + theta + 10_000, t1 + rtt + 10_000)
        if model._drift_fitted_ns != fitted_ns:
            refits.append(k)
            fitted_ns = model._drift_fitted_ns
        offsets.append(model.offset_ns)
    # the fit holds the lower-round-trip half of the pings: drift_every_ping_below samples from ping `full` on
    full = 2 * config.drift_every_ping_below - 2  # (ping k is the (k + 1)-th)
    first = refits[0]  # once the samples span min_drift_span_s
    assert first <= 2 * config.min_drift_span_s * 1e9 / period_ns
    assert refits[: full - first] == list(range(first, full))
    late = [k for k in refits if k >= full]
    assert len(late) >= 10
    gaps_ns = np.diff(late) * period_ns
    assert gaps_ns.min() >= config.drift_refit_s * 1e9 and gaps_ns.max() <= config.drift_refit_s * 1e9 + period_ns
    assert len(set(offsets[-40:])) == 40  # the offset moves at every ping
    assert model.drift_ppm == pytest.approx(40.0, abs=2.0)
