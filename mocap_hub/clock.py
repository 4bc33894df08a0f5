"""Per-node clock model: the node clock's offset and drift against the hub's clock, from timestamps alone.

This replaces the paper's MPI barrier (Duong and Choi, section 4.2): every node stamps frames on its own clock and
the hub maps those stamps into hub time.

- CLOCK_PING/PONG give NTP-style samples: with hub send t1, node receive t2, node send t3 and hub receive t4,
  the offset sample is theta = ((t2 - t1) + (t3 - t4)) / 2 (node minus hub) and the round trip delta =
  (t4 - t1) - (t3 - t2). The true offset lies within theta +- delta / 2, so samples with the smallest round trips
  are the most precise: the fit uses the lowest-RTT part of a sliding window.
- Offset and drift come from a robust line fit (Theil-Sen) of those samples' offsets against hub time.
- Packet arrivals refine the drift: hub receive time minus capture time is latency minus offset, so the lower
  envelope of that series (per-second minima) falls with the drift; its slope is blended with the ping slope by
  inverse variance, which matters when pings are sparse or the network is jittery.
- Jumps: a node clock stepped by seconds (NTP step, suspend) gives samples outside every physical bound: a ping
  whose offset misses the model by more than half its round trip plus a tolerance, or an arrival with negative or
  absurd latency. A few in a row reset the offset (the crystal's drift is kept) and re-sync from new pings.

Pure and deterministic: every time is passed in, nothing reads a clock. Times are int ns; offsets are node minus hub.
"""

from __future__ import annotations

import functools
import math
from collections import deque
from dataclasses import dataclass
from typing import overload

import numpy as np
import numpy.typing as npt

from shared.errors import ClockError

_NS_PER_S = 1_000_000_000
#: The arrival envelope is refitted about this many times per window of buckets (every bucket while it is short).
ARRIVAL_FITS_PER_WINDOW = 30


@dataclass(frozen=True)
class ClockConfig:
    """Tuning of a ClockModel; the defaults suit a LAN with sub-millisecond to few-millisecond round trips.

    window_s: pings older than this (hub time) leave the fit. max_pings: cap on samples kept.
    low_rtt_fraction: the fit uses this lowest-round-trip fraction of the window (at least min_fit_samples).
    min_synced_samples: pings needed after a (re)start before `synced` is True.
    min_drift_span_s: the selected samples must span this long before a drift is fitted (0 ppm until then).
    arrival_bucket_s: the lower envelope of arrivals keeps one minimum per bucket; arrival_window_s of them.
    min_arrival_span_s: arrival buckets must span this long before their slope counts.
    jump_tolerance_ms: slack beyond the physical bound before a sample counts as inconsistent.
    max_latency_s: an arrival later than this after capture (by the model) is inconsistent.
    jump_pings, jump_arrivals: consecutive inconsistent samples of either kind that declare a jump.
    ping_fast_interval_s / ping_interval_s: the suggested ping period while settling / when synced.
    drift_refit_s: once the ping fit holds drift_every_ping_below samples or more, its drift (a Theil-Sen slope,
    O(N^2): 0.13 ms a pong at 60 samples, 64 pongs a second at 32 sensors) is refitted at most this often (every
    other pong at 2 Hz: 0.13 -> 0.06 ms a pong); the offset still is at every ping, with the last drift.
    """

    window_s: float = 60.0
    max_pings: int = 128
    low_rtt_fraction: float = 0.5
    min_fit_samples: int = 3
    min_synced_samples: int = 3
    min_drift_span_s: float = 2.0
    arrival_bucket_s: float = 1.0
    arrival_window_s: float = 300.0
    min_arrival_span_s: float = 10.0
    jump_tolerance_ms: float = 20.0
    max_latency_s: float = 2.0
    jump_pings: int = 2
    jump_arrivals: int = 5
    ping_fast_interval_s: float = 0.1
    ping_interval_s: float = 0.5
    drift_refit_s: float = 1.0
    drift_every_ping_below: int = 24


@functools.lru_cache(maxsize=4)
def _pairs(n: int) -> npt.NDArray[np.intp]:
    """(N (N - 1) / 2,) flat indices of the pairs i < j in an (N, N) array, read-only. A few sizes are kept: a full
    arrival window holds about the same number of buckets from fit to fit, and every size from 5 to 300 kept (the
    cache was unbounded) held 36 MiB once a sensor's window had filled, a soak's "memory growth" after warm-up."""
    i, j = np.triu_indices(n, k=1)
    pairs = i * n + j
    pairs.setflags(write=False)
    return pairs


def _median(values: npt.NDArray[np.float64]) -> float:
    """np.median of finite values (the same number), by one partition: the lower middle of an even count is the
    largest value left of the upper one. (np.median partitions at both middles, several times slower on the
    arrivals' 44850 slopes.)"""
    n = len(values)
    if not n:
        return float("nan")
    k = n // 2
    part = values.copy()  # np.partition's own steps, without its wrapper's cost
    part.partition(k)
    if n % 2:
        return float(part[k])
    return float((part[:k].max() + part[k]) / 2.0)


def _theil_sen(x: npt.NDArray[np.float64], y: npt.NDArray[np.float64]) -> tuple[float, float, float]:
    """Robust line y = slope * x + intercept: the median of pairwise slopes, then the median intercept.

    x, y: (N,) with N >= 2 and x not all equal. Returns (slope, intercept, slope standard error), the error from
    the residuals' MAD scale over the spread of x, as for least squares.
    """
    # Every pair's differences, x[j] - x[i] for i < j: one (N, N) subtraction then one gather (the arrivals' fit
    # has up to 300 points, 44850 pairs, about every 10 s per sensor once its window is full). The medians are
    # _median's (np.median's numbers at a fraction of its cost: the ping fit runs at every pong, 64 a second at
    # 32 sensors), the mean is np.mean's sum over the count.
    n = len(x)
    pairs = _pairs(n)
    dx = (x - x[:, None]).take(pairs)
    dy = (y - y[:, None]).take(pairs)
    keep = dx != 0
    slope = _median(dy / dx if keep.all() else dy[keep] / dx[keep])
    fitted = y - slope * x
    intercept = _median(fitted)
    scale = 1.4826 * _median(np.abs(fitted - intercept))
    centred = x - np.add.reduce(x) / n
    spread = float(np.add.reduce(centred * centred))
    return slope, intercept, scale / np.sqrt(spread) if spread > 0 else np.inf


class ClockModel:
    """One node's clock against the hub's: offset, drift and the node-to-hub time mapping.

    Model: node_time = hub_time + theta(hub_time), theta(t) = offset_ns + drift * (t - t_ref_hub_ns), drift in
    ns/ns (drift_ppm * 1e-6). `hub_from_node` inverts it.
    """

    def __init__(self, config: ClockConfig | None = None) -> None:
        self.config = config or ClockConfig()
        #: how many clock jumps were detected (each one reset the offset and re-synced)
        self.jumps = 0
        self._drift_prior = 0.0  # survives jumps: the crystal did not change
        self._arrival_limits: tuple[ClockConfig | None, float, float, int] = (None, 0.0, 0.0, 1)
        self.reset()

    def reset(self) -> None:
        """Forget every sample and the drift (a new node, or a node restarted on another host)."""
        self._drift_prior = 0.0
        self._restart()

    def _restart(self) -> None:
        self._pings: deque[tuple[int, int, int]] = deque(maxlen=self.config.max_pings)  # (t_mid_hub, theta, rtt)
        # The same samples as int64 rows, the deque's last len(_pings) rows before _ping_end: _fit reads them
        # without converting a deque of tuples at every pong (room for as many again, then the rows move down).
        self._ping_rows = np.empty((2 * max(1, self.config.max_pings), 3), dtype=np.int64)
        self._ping_end = 0
        self._buckets: deque[tuple[int, int]] = deque()  # (t_hub_recv, hub_recv - capture) per-bucket minima
        self._closed_buckets = 0
        self._refit_phase = 0
        self._bad_pings: list[tuple[int, int, int]] = []
        self._bad_arrivals = 0
        self._theta_base = 0
        self._t_ref_ns = 0
        self._offset_rel_ns = 0.0  # theta at t_ref, relative to _theta_base
        self._drift = self._drift_prior
        self._drift_from_pings: tuple[float, float] | None = None  # (slope, standard error)
        self._drift_fitted_ns = 0  # the newest ping's midpoint when _drift_from_pings was fitted
        self._drift_from_arrivals: tuple[float, float] | None = None
        self._has_model = False
        self._mapping: tuple[int, float, float] | None = None  # hub_from_node's constants, until the model changes

    # --- properties -------------------------------------------------------------------------------------------
    @property
    def synced(self) -> bool:
        """True once enough pings since the last (re)start fix the offset."""
        return self._has_model and len(self._pings) >= self.config.min_synced_samples

    @property
    def offset_ns(self) -> int:
        """Node clock minus hub clock at `t_ref_hub_ns` (the newest ping's midpoint). 0 before any ping."""
        return self._theta_base + round(self._offset_rel_ns)

    @property
    def t_ref_hub_ns(self) -> int:
        return self._t_ref_ns

    @property
    def drift_ppm(self) -> float:
        """How much faster the node clock runs than the hub's, in parts per million."""
        return self._drift * 1e6

    @property
    def n_samples(self) -> int:
        return len(self._pings)

    @property
    def ping_interval_s(self) -> float:
        """The ping period this model would like: fast until synced with a drift fit, then the normal rate."""
        settled = self.synced and self._drift_from_pings is not None
        return self.config.ping_interval_s if settled else self.config.ping_fast_interval_s

    def offset_at(self, t_hub_ns: int) -> int:
        """theta(t): node minus hub at hub time t_hub_ns."""
        return self.offset_ns + round(self._drift * (t_hub_ns - self._t_ref_ns))

    # --- samples -----------------------------------------------------------------------------------------------
    def add_ping(self, t_hub_send_ns: int, t_node_recv_ns: int, t_node_send_ns: int, t_hub_recv_ns: int) -> None:
        """One CLOCK_PING/PONG exchange: hub send, node receive, node send, hub receive (each on its own clock)."""
        t1, t2, t3, t4 = (int(t) for t in (t_hub_send_ns, t_node_recv_ns, t_node_send_ns, t_hub_recv_ns))
        rtt = (t4 - t1) - (t3 - t2)
        if t4 < t1 or t3 < t2 or rtt < 0:
            raise ValueError(f"clock ping with impossible timestamps: t1={t1} t2={t2} t3={t3} t4={t4}")
        theta = ((t2 - t1) + (t3 - t4)) // 2
        t_mid = t1 + (t4 - t1) // 2
        sample = (t_mid, theta, rtt)
        if self._has_model:
            bound_ns = rtt / 2 + self.config.jump_tolerance_ms * 1e6
            if abs(theta - self.offset_at(t_mid)) > bound_ns:
                self._bad_pings.append(sample)
                if len(self._bad_pings) >= self.config.jump_pings:
                    self._jump()
                return
        self._bad_pings.clear()
        self._append_ping(sample)
        self._fit()

    def add_arrival(self, t_capture_node_ns: int, t_hub_recv_ns: int) -> None:
        """A frame captured at t_capture_node_ns (node clock) received at t_hub_recv_ns (hub clock)."""
        t_cap, t_recv = int(t_capture_node_ns), int(t_hub_recv_ns)
        limits = self._arrival_limits
        if limits[0] is not self.config:  # per frame: the config's numbers in ns, worked out once
            cfg = self.config
            limits = self._arrival_limits = (
                cfg, -cfg.jump_tolerance_ms * 1e6, cfg.max_latency_s * _NS_PER_S, int(cfg.arrival_bucket_s * _NS_PER_S)
            )
        _, min_latency_ns, max_latency_ns, bucket_ns = limits
        if self._has_model:
            latency_ns = t_recv - self.hub_from_node(t_cap)
            if latency_ns < min_latency_ns or latency_ns > max_latency_ns:
                self._bad_arrivals += 1
                if self._bad_arrivals >= self.config.jump_arrivals:
                    self._jump()
                return
        self._bad_arrivals = 0
        lag = t_recv - t_cap
        buckets = self._buckets
        if buckets and t_recv // bucket_ns == buckets[-1][0] // bucket_ns:
            if lag < buckets[-1][1]:
                buckets[-1] = (t_recv, lag)
            return
        # A bucket just closed: refit the envelope over the closed ones, then open the new bucket. Once the window
        # is long, not at every close: a full window's fit costs about 0.8 ms, and 32 sensors closing theirs in the
        # same second held one tick up by 25 ms. Each sensor refits at its own phase (from its first lag, so
        # deterministic), about ARRIVAL_FITS_PER_WINDOW times per window.
        if not buckets:
            self._refit_phase = (lag // 1_000_000) % 1000
        self._closed_buckets += 1
        if (self._closed_buckets + self._refit_phase) % max(1, len(buckets) // ARRIVAL_FITS_PER_WINDOW) == 0:
            self._fit_arrivals()
        self._buckets.append((t_recv, lag))
        horizon = t_recv - int(self.config.arrival_window_s * _NS_PER_S)
        while self._buckets and self._buckets[0][0] < horizon:
            self._buckets.popleft()

    def _jump(self) -> None:
        log_pings = list(self._bad_pings)
        self.jumps += 1
        self._drift_prior = self._drift
        self._restart()
        for sample in log_pings:  # the inconsistent pings are the first of the new clock
            self._append_ping(sample)
        if self._pings:
            self._fit()

    def _append_ping(self, sample: tuple[int, int, int]) -> None:
        """Append to _pings and to its rows (first: a number beyond int64 raises here, with both unchanged)."""
        rows, end = self._ping_rows, self._ping_end
        if end == len(rows):
            held = len(self._pings)
            rows[:held] = rows[end - held : end]
            end = held
        rows[end] = sample
        self._ping_end = end + 1
        self._pings.append(sample)

    # --- fitting -----------------------------------------------------------------------------------------------
    def _fit(self) -> None:
        cfg = self.config
        newest = self._pings[-1][0]
        horizon = newest - int(cfg.window_s * _NS_PER_S)
        while self._pings and self._pings[0][0] < horizon:
            self._pings.popleft()
        samples = self._ping_rows[self._ping_end - len(self._pings) : self._ping_end]  # (N, 3): t_mid, theta, rtt
        if not self._has_model:
            self._theta_base = int(samples[0, 1])
        rtt = samples[:, 2]
        n_keep = max(min(cfg.min_fit_samples, len(rtt)), int(np.ceil(cfg.low_rtt_fraction * len(rtt))))
        chosen = np.sort(np.argsort(rtt, kind="stable")[:n_keep])
        x = (samples[chosen, 0] - newest).astype(np.float64)
        y = (samples[chosen, 1] - self._theta_base).astype(np.float64)
        if len(chosen) >= 4 and x.max() - x.min() >= cfg.min_drift_span_s * _NS_PER_S and (
            self._drift_from_pings is None or len(chosen) < cfg.drift_every_ping_below
            or newest - self._drift_fitted_ns >= cfg.drift_refit_s * _NS_PER_S
        ):
            slope, _, slope_error = _theil_sen(x, y)
            # a floor on the error so a lucky, tight fit never fully overrides the arrivals
            self._drift_from_pings = (slope, max(slope_error, 1e-8))
            self._drift_fitted_ns = newest
        drift = self._combined_drift()
        self._drift = drift
        self._offset_rel_ns = _median(y - drift * x)
        self._t_ref_ns = int(newest)
        self._has_model = True
        self._mapping = None

    def _fit_arrivals(self) -> None:
        if len(self._buckets) < 5:
            return
        samples = np.array(self._buckets, dtype=np.int64)
        t0 = samples[-1, 0]
        x = (samples[:, 0] - t0).astype(np.float64)
        if x.max() - x.min() < self.config.min_arrival_span_s * _NS_PER_S:
            return
        y = (samples[:, 1] - samples[-1, 1]).astype(np.float64)
        slope, _, slope_error = _theil_sen(x, y)
        # hub_recv - capture = latency - theta: its envelope falls at the drift rate
        self._drift_from_arrivals = (-slope, max(slope_error, 1e-7))
        if self._has_model:
            self._drift = self._combined_drift()
            self._mapping = None

    def _combined_drift(self) -> float:
        estimates = [e for e in (self._drift_from_pings, self._drift_from_arrivals) if e is not None]
        if not estimates:
            return self._drift_prior
        weights = np.array([1.0 / e[1] ** 2 for e in estimates])
        return float(np.dot(weights, [e[0] for e in estimates]) / weights.sum())

    # --- mapping -----------------------------------------------------------------------------------------------
    @overload
    def hub_from_node(self, t_node_ns: int) -> int: ...

    @overload
    def hub_from_node(self, t_node_ns: npt.NDArray[np.integer]) -> npt.NDArray[np.int64]: ...

    def hub_from_node(self, t_node_ns: int | npt.NDArray[np.integer]) -> int | npt.NDArray[np.int64]:
        """Node clock times to hub clock times: an int for an int, an int64 array for an array (any shape).

        Raises ClockError before the first ping (there is no offset to apply yet).
        """
        mapping = self._mapping
        if mapping is None:
            if not self._has_model:
                raise ClockError("no clock samples yet: cannot map node time to hub time")
            # node = hub + offset + drift * (hub - t_ref)  =>  hub - t_ref = (node - t_ref - offset) / (1 + drift)
            whole = self._theta_base + math.floor(self._offset_rel_ns)
            fraction = self._offset_rel_ns - math.floor(self._offset_rel_ns)
            mapping = self._mapping = (self._t_ref_ns + whole, fraction, 1.0 + self._drift)
        base, fraction, scale = mapping
        if isinstance(t_node_ns, int | np.integer):  # the per-frame path: plain Python integers, exact
            return self._t_ref_ns + round((int(t_node_ns) - base - fraction) / scale)
        t = np.asarray(t_node_ns, dtype=np.int64)
        d_array = (t - np.int64(base)).astype(np.float64) - fraction
        return np.int64(self._t_ref_ns) + np.rint(d_array / scale).astype(np.int64)
