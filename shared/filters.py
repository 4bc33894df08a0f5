"""Temporal filters for skeleton streams, vectorised over any array shape (joints, bodies, persons).

- `OneEuroFilter`: the 1-euro filter of Casiez, Roussel and Vogel (CHI 2012), an adaptive low-pass whose cutoff
  rises with speed: little lag when a limb moves fast, little jitter when it is still. Used by the node's
  smoothing and by the hub's optional output smoothing.
- `JointAveragingFilter`: the paper's joint filter (Duong and Choi, section 4.2): each joint is the average of its
  last k frames.

Both take samples of a fixed shape, NaN where a value is missing. A NaN sample resets that element, so a joint that
reappears starts from its new position instead of gliding in from where it was lost.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

#: Defaults for joint positions in metres at 30 Hz: a still joint is low-passed at 1 Hz (jitter of a few
#: millimetres vanishes); each m/s of speed raises the cutoff by 4 Hz, so a hand at 2 m/s is filtered at 9 Hz.
#: The derivative itself is low-passed at 1 Hz before it sets the cutoff. Measured on one simulated sensor's
#: stream (typical preset, arc3 k2, MPJPE of its unmirrored frames; turntable / walk / occlusion): unfiltered
#: 88.0 / 91.8 / 78.6 mm, beta 0.8 (the earlier default, a hand at 2 m/s at 2.6 Hz, lagging it by centimetres)
#: 85.2 / 86.3 / 77.9, beta 4 81.5 / 84.1 / 73.9, beta 8 82.2 / 85.6 / 74.2. The hub's output smoothing, on
#: the fused skeleton, has its own (mocap_hub.engine.SMOOTHING_BETA).
ONE_EURO_MIN_CUTOFF_HZ = 1.0
ONE_EURO_BETA = 4.0
ONE_EURO_D_CUTOFF_HZ = 1.0


def _smoothing_factor(dt_s: float, cutoff_hz: FloatArray | float) -> FloatArray:
    tau = 1.0 / (2.0 * np.pi * np.asarray(cutoff_hz, dtype=np.float64))
    return np.asarray(1.0 / (1.0 + tau / dt_s), dtype=np.float64)


class OneEuroFilter:
    """A One Euro filter over arrays of a fixed shape.

    Each element is filtered on its own; the speed that sets the cutoff is taken per element too, or per vector
    along the last axis when `vector_speed` is True (e.g. per joint for (..., 20, 3) positions, so the x, y and z
    of one joint share one cutoff).

    min_cutoff_hz: cutoff of a still signal; beta: cutoff increase per unit of speed (per m/s for metres);
    d_cutoff_hz: cutoff of the speed estimate.
    """

    def __init__(
        self,
        min_cutoff_hz: float = ONE_EURO_MIN_CUTOFF_HZ,
        beta: float = ONE_EURO_BETA,
        d_cutoff_hz: float = ONE_EURO_D_CUTOFF_HZ,
        vector_speed: bool = True,
    ) -> None:
        if not (min_cutoff_hz > 0 and d_cutoff_hz > 0 and beta >= 0):
            raise ValueError(
                f"OneEuroFilter: need min_cutoff_hz > 0, d_cutoff_hz > 0, beta >= 0; got "
                f"{min_cutoff_hz}, {d_cutoff_hz}, {beta}"
            )
        self.min_cutoff_hz = float(min_cutoff_hz)
        self.beta = float(beta)
        self.d_cutoff_hz = float(d_cutoff_hz)
        self.vector_speed = vector_speed
        self._x: FloatArray | None = None
        self._dx: FloatArray | None = None
        self._t_ns: int | None = None

    def reset(self) -> None:
        self._x = self._dx = None
        self._t_ns = None

    def __call__(self, t_ns: int, x: npt.ArrayLike) -> FloatArray:
        """Filter one sample taken at t_ns (any clock, nanoseconds); returns the filtered sample, same shape."""
        sample = np.asarray(x, dtype=np.float64)
        if self._x is None or self._t_ns is None or self._x.shape != sample.shape or t_ns <= self._t_ns:
            # First sample, new shape, or time not moving forward: restart from this sample.
            self._x = sample.copy()
            self._dx = np.zeros_like(sample)
            self._t_ns = t_ns
            return sample.copy()
        assert self._dx is not None
        dt_s = (t_ns - self._t_ns) * 1e-9
        self._t_ns = t_ns
        fresh = ~np.isfinite(self._x)  # elements that were missing restart from the new value
        previous = np.where(fresh, sample, self._x)
        dx = (sample - previous) / dt_s
        a_d = _smoothing_factor(dt_s, self.d_cutoff_hz)
        dx_hat = np.where(fresh, 0.0, self._dx + a_d * (dx - self._dx))
        speed = np.linalg.norm(dx_hat, axis=-1, keepdims=True) if self.vector_speed else np.abs(dx_hat)
        with np.errstate(invalid="ignore"):
            a = _smoothing_factor(dt_s, self.min_cutoff_hz + self.beta * speed)
        x_hat = previous + a * (sample - previous)
        self._x = x_hat
        self._dx = np.where(np.isfinite(dx_hat), dx_hat, 0.0)
        return x_hat.copy()


class JointAveragingFilter:
    """The paper's joint filter (section 4.2): the average of the last k samples, per element, ignoring NaN.

    A NaN sample clears that element's history, so the output is NaN there until it is seen again.
    """

    def __init__(self, k: int = 3) -> None:
        if k < 1:
            raise ValueError(f"JointAveragingFilter: k must be >= 1, got {k}")
        self.k = int(k)
        self._history: FloatArray | None = None  # (k, *shape), NaN where empty
        self._next = 0

    def reset(self) -> None:
        self._history = None
        self._next = 0

    def __call__(self, x: npt.ArrayLike) -> FloatArray:
        """Add one sample; returns the average of the last k samples of each element (same shape as x)."""
        sample = np.asarray(x, dtype=np.float64)
        if self._history is None or self._history.shape[1:] != sample.shape:
            self._history = np.full((self.k, *sample.shape), np.nan)
            self._next = 0
        missing = ~np.isfinite(sample)
        self._history[:, missing] = np.nan
        self._history[self._next] = sample
        self._next = (self._next + 1) % self.k
        finite = np.isfinite(self._history)
        count = finite.sum(axis=0)
        total = np.where(finite, self._history, 0.0).sum(axis=0)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(count > 0, total / np.maximum(count, 1), np.nan)
