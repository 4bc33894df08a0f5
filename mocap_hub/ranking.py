"""Ranking, the lead token and the reference sensor (Duong and Choi, section 4.6, Table 1, Fig. 3).

Each sensor's view of each person has two confidence angles, alpha (upper body) and beta (lower body): how far
the person is turned away from that sensor. Table 1 maps them to ranks 1 (face-on) to 4 (side-on or worse). The
lead token goes, per person, to the sensor with the best rank. The reference sensor is the one the calibration
registers the others to; it is chosen among the user's potential references and switches when the actor turns
away from it, to the candidate nearest the lead sensor in the locality order (the sensors' order around the
capture area). All functions are vectorised over persons and sensors.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from shared.kinematics import RANK_LIMITS_DEG, rank_from_angle

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]

_RANK_LIMITS_DEG = np.array(RANK_LIMITS_DEG)
#: up to this many angles each, ranks bisects in Python floats (cheaper than numpy calls on so few)
_RANKS_IN_PYTHON = 16
#: up to this many (person, sensor) cells, lead_sensors works in Python floats (cheaper than numpy calls on so few)
_LEAD_IN_PYTHON = 16


def ranks(alpha_deg: npt.ArrayLike, beta_deg: npt.ArrayLike) -> tuple[npt.NDArray[np.int8], npt.NDArray[np.int8]]:
    """Table 1: (rank_upper, rank_lower) from alpha and beta in degrees (any matching shapes; NaN is rank 4)."""
    alpha = np.asarray(alpha_deg, dtype=np.float64)
    beta = np.asarray(beta_deg, dtype=np.float64)
    if alpha.shape != beta.shape:
        return rank_from_angle(alpha), rank_from_angle(beta)
    if alpha.size <= _RANKS_IN_PYTHON:
        # Few angles (the usual case): bisect in Python floats, the same comparisons (NaN compares below no
        # limit, so it is rank 4 as in searchsorted).
        upper = [1 + bisect_right(RANK_LIMITS_DEG, abs(a)) for a in alpha.ravel().tolist()]
        lower = [1 + bisect_right(RANK_LIMITS_DEG, abs(b)) for b in beta.ravel().tolist()]
        return np.array(upper, dtype=np.int8).reshape(alpha.shape), np.array(lower, dtype=np.int8).reshape(beta.shape)
    # shared.kinematics.rank_from_angle for both at once, in four numpy calls: NaN sorts above every limit, so
    # searchsorted alone gives it rank 4.
    rank = 1 + _RANK_LIMITS_DEG.searchsorted(np.abs(np.concatenate([alpha.ravel(), beta.ravel()])), side="right")
    rank = rank.astype(np.int8)
    return rank[: alpha.size].reshape(alpha.shape), rank[alpha.size :].reshape(beta.shape)


def lead_sensors(
    rank_upper: npt.ArrayLike, rank_lower: npt.ArrayLike, alpha_deg: npt.ArrayLike, eligible: npt.ArrayLike
) -> IntArray:
    """The lead token per person: the index of the eligible sensor with the best rank, -1 where none is eligible.

    rank_upper, rank_lower, alpha_deg, eligible: (P, S). The best rank is the smallest rank_upper + rank_lower
    (both halves of the body count); ties go to the smallest |alpha|, then to the lower sensor index.
    Returns (P,) sensor indices.
    """
    ru = np.asarray(rank_upper)
    rl = np.asarray(rank_lower)
    alpha = np.abs(np.asarray(alpha_deg, dtype=np.float64))
    ok = np.asarray(eligible, dtype=bool)
    if not (ru.shape == rl.shape == alpha.shape == ok.shape) or ru.ndim != 2:
        raise ValueError(
            f"lead_sensors: rank_upper, rank_lower, alpha_deg and eligible must all be (P, S); got "
            f"{ru.shape}, {rl.shape}, {alpha.shape}, {ok.shape}"
        )
    # Rank first; |alpha| (at most 180, NaN treated as 180) breaks ties within a rank.
    if ru.size <= _LEAD_IN_PYTHON and ru.dtype.kind in "iu" and rl.dtype.kind in "iu":
        return _lead_sensors_few(ru.tolist(), rl.tolist(), alpha.tolist(), ok.tolist())
    # (the ranks summed as float64 in one call)
    score = np.add(ru, rl, dtype=np.float64) * 1000.0 + np.where(np.isfinite(alpha), alpha, 180.0)
    score = np.where(ok, score, np.inf)
    if score.shape[1] == 0:
        return np.full(score.shape[0], -1, dtype=np.intp)
    best = score.argmin(axis=1)
    # (the row minimum is the score at best, NaN included: argmin and min both stop at the first NaN)
    return np.where(np.isfinite(np.minimum.reduce(score, axis=1)), best, -1).astype(np.intp, copy=False)


def _lead_sensors_few(
    rank_upper: list[list[int]], rank_lower: list[list[int]], abs_alpha_deg: list[list[float]], eligible: list[list[bool]]
) -> IntArray:
    """lead_sensors on a few cells of whole-number ranks, in Python floats: the same scores (whole ranks sum
    exactly), the first of equal bests."""
    lead = []
    for ru, rl, alpha, ok in zip(rank_upper, rank_lower, abs_alpha_deg, eligible, strict=True):
        best, best_score = -1, math.inf
        for s, (upper, lower, a, allowed) in enumerate(zip(ru, rl, alpha, ok, strict=True)):
            if allowed:
                score = float(upper + lower) * 1000.0 + (a if math.isfinite(a) else 180.0)
                if score < best_score:
                    best, best_score = s, score
        lead.append(best)
    return np.array(lead, dtype=np.intp)


def locality_order(world_from_sensor: npt.ArrayLike, centre_m: npt.ArrayLike | None = None) -> IntArray:
    """Each sensor's place in the order of the sensors' angles around the capture area.

    world_from_sensor: (S, 4, 4) (NaN for uncalibrated sensors); centre_m: (3,) world point the angle is taken
    around, default the mean sensor position. The angle is about the vertical (+Y) axis. Returns (S,) places
    0..S-1; uncalibrated sensors come last, in index order.
    """
    transforms = np.asarray(world_from_sensor, dtype=np.float64)
    if transforms.ndim != 3 or transforms.shape[1:] != (4, 4):
        raise ValueError(f"locality_order: world_from_sensor must be (S, 4, 4), got {transforms.shape}")
    positions = transforms[:, :3, 3]
    known = np.all(np.isfinite(positions), axis=1)
    if centre_m is None:
        centre = positions[known].mean(axis=0) if known.any() else np.zeros(3)
    else:
        centre = np.asarray(centre_m, dtype=np.float64)
    offset = positions - centre
    angle = np.where(known, np.arctan2(offset[:, 0], offset[:, 2]), np.inf)
    order = np.lexsort((np.arange(len(angle)), angle))
    place = np.empty(len(angle), dtype=np.intp)
    place[order] = np.arange(len(angle))
    return place


def circular_distance(place: npt.ArrayLike, from_place: int, n: int) -> IntArray:
    """Steps between places on a ring of n sensors (the locality order closes around the capture area)."""
    d = np.abs(np.asarray(place, dtype=np.intp) - from_place)
    return np.minimum(d, n - d).astype(np.intp)


def locality_mask(place: IntArray, lead_place: IntArray, k: int | None) -> npt.NDArray[np.bool_]:
    """(P, S): sensors within k places of each person's lead sensor; all True when k is None or no lead.

    place: (S,) locality places; lead_place: (P,) the lead sensor's place, -1 where there is no lead.
    """
    n = len(place)
    if k is None:
        return np.ones((len(lead_place), n), dtype=bool)
    d = np.abs(place[None, :] - lead_place[:, None])
    d = np.minimum(d, n - d)
    return (d <= k) | (lead_place[:, None] < 0)


@dataclass
class ReferenceChange:
    """A reference switch, for logging and stats."""

    from_sensor: str | None
    to_sensor: str
    reason: str


class ReferenceSelector:
    """Keeps the reference sensor and switches it when the actor turns away (section 4.6, Fig. 3).

    The reference stays while the tracked person's facing angle to it is within switch_angle_deg; past that it
    switches to the candidate nearest the lead sensor in the locality order (ties: smaller |alpha|), but only to a
    candidate the person faces better than the current one. Candidates are the potential references (empty: every
    sensor) that are usable (calibrated, or the current reference).
    """

    def __init__(self, potential_references: Sequence[str] = (), switch_angle_deg: float = 60.0) -> None:
        if not (0.0 < switch_angle_deg <= 180.0):
            raise ValueError(f"switch_angle_deg must be in (0, 180], got {switch_angle_deg}")
        self.potential_references = tuple(potential_references)
        self.switch_angle_deg = float(switch_angle_deg)
        self.reference: str | None = None
        self.switches = 0

    def candidates(self, sensor_ids: Sequence[str]) -> npt.NDArray[np.bool_]:
        """(S,) which sensors may be the reference."""
        if not self.potential_references:
            return np.ones(len(sensor_ids), dtype=bool)
        wanted = set(self.potential_references)
        return np.array([s in wanted for s in sensor_ids], dtype=bool)

    def forget(self, sensor_id: str) -> None:
        if self.reference == sensor_id:
            self.reference = None

    def update(
        self,
        sensor_ids: Sequence[str],
        alpha_deg: npt.ArrayLike,
        usable: npt.ArrayLike,
        lead_index: int,
        place: npt.ArrayLike,
    ) -> ReferenceChange | None:
        """Decide the reference for this tick.

        sensor_ids: (S,); alpha_deg: (S,) the primary person's facing angle to each sensor (NaN where unseen);
        usable: (S,) bool, sensors that could serve (calibrated and seeing the person); lead_index: the lead
        sensor's index or -1; place: (S,) locality places. Returns the change made, if any.
        """
        current = None
        if self.reference is not None and self.reference in sensor_ids:
            current = list(sensor_ids).index(self.reference)
        if current is not None:
            current_alpha = abs(float(np.asarray(alpha_deg, dtype=np.float64)[current]))
            if not (current_alpha > self.switch_angle_deg) and math.isfinite(current_alpha):
                return None  # the actor still faces the reference (the usual case)
        alpha = np.abs(np.asarray(alpha_deg, dtype=np.float64))
        ok = np.asarray(usable, dtype=bool) & self.candidates(sensor_ids)
        places = np.asarray(place, dtype=np.intp)
        if current is None:
            # No reference yet (or it left): the best-facing candidate, else the first candidate.
            pool = np.flatnonzero(self.candidates(sensor_ids))
            if len(pool) == 0:
                return None
            seen = pool[np.isfinite(alpha[pool])]
            choice = int(seen[np.argmin(alpha[seen])]) if len(seen) else int(pool[0])
            previous, self.reference = self.reference, sensor_ids[choice]
            return ReferenceChange(previous, sensor_ids[choice], "initial")
        current_alpha = alpha[current]  # past the switch angle, or unknown
        better = ok & (np.isfinite(alpha)) & ((alpha < current_alpha) | ~np.isfinite(current_alpha))
        better[current] = False
        if not better.any():
            return None
        if lead_index >= 0:
            distance = circular_distance(places, int(places[lead_index]), len(places)).astype(np.float64)
        else:
            distance = np.zeros(len(places))
        score = np.where(better, distance * 1000.0 + alpha, np.inf)
        choice = int(np.argmin(score))
        previous, self.reference = self.reference, sensor_ids[choice]
        self.switches += 1
        return ReferenceChange(previous, sensor_ids[choice], f"actor turned {current_alpha:.0f} deg from it")
