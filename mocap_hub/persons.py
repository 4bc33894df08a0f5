"""Several people: which sensor body is which person, with person ids that stay put (issue 7, section 6).

Each tick every sensor reports some bodies, with body ids of its own. `PersonTracker.associate` assigns them to
the fused persons:

- a calibrated sensor's bodies by the Hungarian assignment (scipy.optimize.linear_sum_assignment) on the distance
  between the body's root (Spine) in the world frame and each person's predicted root (constant velocity), with a
  gate, and a bonus for keeping last tick's pairing (trackers keep their body ids while they track someone);
- an uncalibrated sensor's bodies (before calibration: no common frame) by size: the total tracked bone length,
  again by Hungarian assignment, also with the pairing bonus; a single body with a single person just pairs;
- a calibrated sensor's body that was there at the last association, paired with a person, and now lands outside
  every gate while that person is still there is displaced, not someone new: a tracker keeps a body's id while it
  tracks the same person, so what moved is the sensor's pose (a sensor bumped). It starts no person (a ghost
  beside the real one until the pose watch noticed, about a second) and joins none; `displaced` names its
  person, for the calibration, which then sees the moved sensor's edges break;
- unmatched bodies of sensors allowed to create persons (the reference, and locked sensors) become new persons,
  one per cluster of nearby unmatched bodies; a body whose own skeleton is turned sideways (the caller's
  facing_deg) waits up to BIRTH_WAIT_S for a better view first. A new person takes the id of a person who left
  recently if their bone lengths agree (someone leaving and coming back keeps their id), else a new id.

A person not seen for `lost_after_s` leaves; the tracker remembers them for `forget_after_s`.

Each person also keeps their estimated bone lengths (section 4.4: the same on every sensor): the median over time
of the tracked bone lengths every sensor measured, left and right averaged, the default table before enough data.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from itertools import repeat

import numpy as np
import numpy.typing as npt
from scipy.optimize import linear_sum_assignment

from shared.kinematics import default_bone_lengths
from shared.topology import BONE_CHILD, BONE_OF_JOINT, N_BONES, UNIFORM

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]

#: bone k's mirror bone (left <-> right), for symmetric bone lengths
MIRROR_BONE = BONE_OF_JOINT[UNIFORM.mirror[BONE_CHILD]]
#: estimate_person_bones keeps a person's left and right bone lengths apart where the two sides' medians differ by
#: more than this many times their spread (interquartile range / 1.349), and pools them otherwise. The simulator's
#: actor (the CMU clip) has a left shoulder 14 mm wider than its right: pooled, the ideal preset's fused MPJPE was
#: 4.3 mm against the reference sensor's 0.95 (arc3 turntable; ring4 4.0, pair30 4.2, arc3 walk 7.1), kept apart
#: 1.4 (1.3, 1.5, 5.1). Under the typical preset (spreads of 10-20 mm, the side views' biases as large) the sides
#: stay pooled: 27 typical runs (turntable, walk, two_people, occlusion, figure8, sensor_moved; several seeds)
#: moved by -0.27 to +0.21 mm against pooling always, +0.03 on average; 2 or 4 here gave the same.
ASYMMETRY_SPREADS = 3.0

GATE_M = 0.6
STICKY_BONUS_M = 0.25
LOST_AFTER_S = 1.0
FORGET_AFTER_S = 30.0
RETURN_BONE_MATCH_M = 0.03
#: measured rows a person's bone lengths are estimated from: 8 s at BONE_ROWS_PER_TICK rows a tick (30 Hz). The
#: trackers' length errors change with the view (a side view's far arm), so seconds of turning average them: 240
#: rows (2 s) against 960, 13 typical runs (arc3 and ring4 turntable seeds 1-3, pair30 turntable, two_people on
#: ring4 and pair30, arc3 walk, figure8, occlusion and sensor_moved): fused MPJPE 0.1-0.8 mm lower in every run
#: (arc3 turntable seed 1 46.8 -> 46.0), the output's bone-length std 8.7 -> 4.0 mm; sampling every 4th tick
#: instead (240 rows, 8 s) lost 1.6 mm on the occlusion run, whose passer is seen briefly.
BONE_HISTORY = 960
BONE_MIN_SAMPLES = 10
BONE_REFRESH_TICKS = 30
BONE_ROWS_PER_TICK = 4
#: A person's left and right are those of the view that starts them: flip repair judges every later view
#: against that person. A tracker seeing someone side-on (90-120 deg) mirrors them at random (SENSORS.md), and
#: its skeleton then looks turned 60-90 deg: a body whose own facing angles (associate's facing_deg: the
#: node's alpha and beta; those known, a body with neither waits) are not within BIRTH_FACING_DEG starts a
#: person only once it has waited BIRTH_WAIT_S unmatched, unless it turns to a better view first. pair30 two_people seed 1: the actor behind,
#: first seen side-on and mirrored, was born with its labels swapped and kept them for 15 s (463 mirrored output
#: frames; 155.7 mm against the reference alone's 79.5).
BIRTH_FACING_DEG = 60.0
BIRTH_WAIT_S = 1.0
#: up to this many (body, person) pairs a tick, the first match is worked out in Python floats (cheaper than numpy
#: calls on so few)
_MATCH_IN_PYTHON = 64
_NONE_DISPLACED = np.full(0, -1, dtype=np.intp)  # (PersonTracker.displaced when no body is)
#: up to this many bodies a tick, the persons' running mean sizes are updated one body at a time in Python floats
_SIZES_IN_PYTHON = 16


@dataclass(eq=False)
class Person:
    """A fused person. root_m, velocity_mps: (3,) world; bone_length_m: (19,) the current estimate.

    fused_joints_m: (20, 3) the last fused skeleton (world), NaN before the first merge.
    """

    person_id: int
    root_m: FloatArray
    velocity_mps: FloatArray
    last_seen_ns: int
    created_ns: int
    bone_length_m: FloatArray = field(default_factory=default_bone_lengths)
    fused_joints_m: FloatArray = field(default_factory=lambda: np.full((20, 3), np.nan))
    _bone_samples: FloatArray = field(default_factory=lambda: np.full((BONE_HISTORY, N_BONES), np.nan))
    _bone_next: int = 0
    _bone_count: int = 0
    _ticks_since_refresh: int = 0
    return_checked: bool = False
    size_m: float = float("nan")  # running mean of the total tracked bone length the sensors measure

    def predicted_root(self, t_ns: int) -> FloatArray:
        dt_s = min(max((t_ns - self.last_seen_ns) * 1e-9, 0.0), 0.5)
        return self.root_m + self.velocity_mps * dt_s

    def add_bone_samples(self, bone_length_m: FloatArray) -> None:
        """Add (N, 19) measured bone lengths (NaN where not measured); rows with nothing measured are skipped. The
        estimate follows in update_bone_estimate."""
        rows = np.atleast_2d(bone_length_m)
        measured = np.isfinite(rows).sum(axis=1).tolist()
        # The views that measured the most bones, a few per tick, so that the history spans seconds even with
        # many sensors; views that measured nothing are skipped. (Python's sort is stable too, and on a handful
        # of views far cheaper than numpy calls.)
        if len(set(measured)) <= 1:  # every view measured as many bones (the usual case): no sort
            order = list(range(min(len(measured), BONE_ROWS_PER_TICK)))
        else:
            order = sorted(range(len(measured)), key=measured.__getitem__, reverse=True)[:BONE_ROWS_PER_TICK]
        keep = [k for k in order if measured[k] > 0]
        n_rows = len(keep)
        if n_rows:
            if keep != list(range(len(measured))):
                rows = rows[keep]
            start = self._bone_next
            if start + n_rows <= BONE_HISTORY:
                self._bone_samples[start : start + n_rows] = rows
            else:
                self._bone_samples[(start + np.arange(n_rows)) % BONE_HISTORY] = rows
            self._bone_next = (start + n_rows) % BONE_HISTORY
            self._bone_count += n_rows
        self._ticks_since_refresh += 1

    def update_bone_estimate(self) -> bool:
        """Estimate bone_length_m again from the samples when it is due: every BONE_REFRESH_TICKS calls of
        add_bone_samples, and at each while the person has few samples. Returns whether it did."""
        if self._ticks_since_refresh >= BONE_REFRESH_TICKS or (
            self._ticks_since_refresh and self._bone_count <= 4 * BONE_MIN_SAMPLES
        ):
            self._ticks_since_refresh = 0
            self.bone_length_m = estimate_person_bones(self._bone_samples)
            return True
        return False

    @property
    def bone_samples(self) -> int:
        return self._bone_count


def _column_quantiles(values: FloatArray, count: npt.NDArray[np.intp], fractions: Sequence[float]) -> FloatArray:
    """(len(fractions), C) quantiles of each column's finite values of values (N, C), whose counts are `count`,
    interpolated linearly between order statistics (numpy's default method); NaN where a column has none. One sort,
    NaN pushed last, for every fraction (several times cheaper than np.nanquantile on these sizes)."""
    ordered = np.sort(np.where(np.isfinite(values), values, np.inf), axis=0)
    columns = np.arange(values.shape[1])
    last = np.maximum(count - 1, 0)
    position = last * np.asarray(fractions, dtype=np.float64)[:, None]
    low = np.floor(position).astype(np.intp)
    high = np.minimum(low + 1, last)
    below, above = ordered[low, columns], ordered[high, columns]
    with np.errstate(invalid="ignore"):  # (inf - inf in a column with no value, masked below)
        quantile = below + (position - low) * np.where(high > low, above - below, 0.0)
    return np.where(count > 0, quantile, np.nan)


def estimate_person_bones(samples_m: FloatArray, min_samples: int = BONE_MIN_SAMPLES) -> FloatArray:
    """(19,) bone lengths from (N, 19) measured samples (NaN where not measured), the default table for bones
    with fewer than min_samples (own and mirror's together).

    A measured length is the distance between two noisy joints, which is longer than the bone on average: with
    per-axis noise sigma on the bone vector, the median measured length is about sqrt(L^2 + 2 sigma^2). sigma is
    estimated from the spread of the samples (interquartile range / 1.349, the noise along the bone) and taken
    out: L = sqrt(median^2 - 2 sigma^2), never below half the median. Short bones (hands, feet) gain several
    centimetres otherwise.

    Left and right are pooled (the count-weighted mean of the two sides' medians and spreads), unless the sides'
    medians differ by more than ASYMMETRY_SPREADS times their mean spread: trackers whose samples spread by sigma
    carry biases of that order too (a side view's far arm), so they cannot tell a smaller asymmetry from their
    own error, while precise ones can (see ASYMMETRY_SPREADS). A bone seen too rarely takes its mirror's.
    """
    count = np.isfinite(samples_m).sum(axis=0)
    default = default_bone_lengths()
    if not (count >= min_samples).any():
        return default
    q1, median, q3 = _column_quantiles(samples_m, count, (0.25, 0.5, 0.75))
    sigma = (q3 - q1) / 1.349
    mirror_count, mirror_median, mirror_sigma = count[MIRROR_BONE], median[MIRROR_BONE], sigma[MIRROR_BONE]
    total = count + mirror_count
    with np.errstate(invalid="ignore"):  # (NaN medians of unseen bones: their zero counts weigh them out)
        distinct = (count >= min_samples) & (mirror_count >= min_samples) & (
            np.abs(median - mirror_median) > ASYMMETRY_SPREADS * 0.5 * (sigma + mirror_sigma)
        )
    share = count / np.maximum(total, 1)
    own = share > 0
    mirror = share < 1
    pooled_median = np.where(own, median, 0.0) * share + np.where(mirror, mirror_median, 0.0) * (1 - share)
    pooled_sigma = np.where(own, sigma, 0.0) * share + np.where(mirror, mirror_sigma, 0.0) * (1 - share)
    median = np.where(distinct, median, pooled_median)
    sigma = np.where(distinct, sigma, pooled_sigma)
    corrected = np.sqrt(np.maximum(median**2 - 2.0 * sigma**2, (0.5 * median) ** 2))
    return np.where(total >= min_samples, corrected, default)


@dataclass
class _Lost:
    person_id: int
    bone_length_m: FloatArray
    left_ns: int


class PersonTracker:
    """Keeps the fused persons and assigns each tick's sensor bodies to them."""

    def __init__(
        self,
        gate_m: float = GATE_M,
        sticky_bonus_m: float = STICKY_BONUS_M,
        lost_after_s: float = LOST_AFTER_S,
        forget_after_s: float = FORGET_AFTER_S,
        birth_wait_s: float = BIRTH_WAIT_S,
    ) -> None:
        self.gate_m = float(gate_m)
        self.sticky_bonus_m = float(sticky_bonus_m)
        self.lost_after_ns = int(lost_after_s * 1e9)
        self.forget_after_ns = int(forget_after_s * 1e9)
        self.birth_wait_ns = int(birth_wait_s * 1e9)
        # (sensor_id, body_id) -> (when it began waiting to start a person, when it last waited)
        self._waiting: dict[tuple[str, int], tuple[int, int]] = {}
        self._last_association_ns: int | None = None
        self._previous_association_ns: int | None = None
        self.persons: list[Person] = []
        self._lost: list[_Lost] = []
        self._next_id = 0
        self._pairing: dict[tuple[str, int], int] = {}  # (sensor_id, body_id) -> person_id
        self._ghosts: set[int] = set()  # person ids only a reset sensor saw (forget_sensor), dropped next tick
        #: (N,) for each body of the last association, the index in `persons` of the person it was displaced
        #: from (see the module's docstring), -1 for every other body; empty when none was
        self.displaced: IntArray = _NONE_DISPLACED
        self._keys: tuple[list[str], bytes, list[tuple[str, int]]] = ([], b"", [])
        # the key list the last update paired every body of, and the person ids it wrote (None once anything
        # else changed the pairings)
        self._written: tuple[list[tuple[str, int]], list[int]] | None = None
        # _update_sizes_at_once's arrays for the last assignment of bodies to persons
        self._sizes_plan: tuple[tuple[int, bytes], FloatArray, npt.NDArray[np.bool_], FloatArray, list[int]] | None = None

    def body_keys(self, sensor_ids: Sequence[str], body_sensor: IntArray, body_ids: IntArray) -> list[tuple[str, int]]:
        """(sensor_id, body_id) of each of N bodies (body_sensor: (N,) index into sensor_ids). The same bodies
        tick after tick reuse last tick's list (do not change it)."""
        signature = np.asarray(body_sensor, dtype=np.intp).tobytes() + np.asarray(body_ids, dtype=np.intp).tobytes()
        known_ids, known_signature, keys = self._keys
        if signature != known_signature or known_ids != sensor_ids:
            keys = list(zip([sensor_ids[s] for s in body_sensor.tolist()], body_ids.tolist(), strict=True))
            self._keys = (list(sensor_ids), signature, keys)
        return keys

    def person_id_of(self, sensor_id: str, body_id: int) -> int:
        """The person a sensor's body was last assigned to, -1 if none."""
        return self._pairing.get((sensor_id, body_id), -1)

    def person_index(self, person_id: int) -> int:
        for i, p in enumerate(self.persons):
            if p.person_id == person_id:
                return i
        return -1

    def associate(
        self,
        t_ns: int,
        sensor_ids: Sequence[str],
        body_sensor: IntArray,
        body_ids: IntArray,
        roots_world_m: FloatArray,
        size_m: FloatArray,
        calibrated: npt.NDArray[np.bool_],
        may_create: npt.NDArray[np.bool_],
        facing_deg: tuple[FloatArray, FloatArray] | None = None,
    ) -> IntArray:
        """Assign N sensor bodies to persons, creating and retiring persons as needed.

        body_sensor: (N,) index into sensor_ids; body_ids: (N,) each sensor's own body id; roots_world_m: (N, 3)
        Spine in the world frame (NaN for uncalibrated sensors); size_m: (N,) total tracked bone length, for the
        size heuristic; calibrated: (S,) whether each sensor has a usable world transform; may_create: (S,)
        whose unmatched bodies may start a person; facing_deg: (alpha, beta), each (N,), the bodies' own facing
        angles (None: every body may start a person at once; else BIRTH_FACING_DEG). Returns (N,) the index in
        self.persons of each body's person, -1 for unassigned bodies.
        """
        self._retire(t_ns)
        # (the time of the association before this one: a body waiting to start a person waits at every one)
        self._previous_association_ns, self._last_association_ns = self._last_association_ns, t_ns
        n = len(body_sensor)
        self.displaced = _NONE_DISPLACED
        if n == 0:
            return np.full(0, -1, dtype=np.intp)
        last_keys = self._keys[2]  # the last association's bodies (body_keys replaces them)
        keys = self.body_keys(sensor_ids, body_sensor, body_ids)
        # last tick's person id of each body: what the last update wrote when it was for these very keys
        written = self._written
        if written is not None and written[0] is keys:
            previous_ids = written[1]
        else:
            previous_ids = list(map(self._pairing.get, keys, repeat(-1)))
        if n * len(self.persons) <= _MATCH_IN_PYTHON:
            # Few bodies and persons (the usual case): the first match in Python floats, where every body found
            # its person no numpy call at all.
            sizes = size_m.tolist()
            first = self._match_few(
                t_ns, body_sensor.tolist(), previous_ids, roots_world_m.tolist(), sizes, calibrated.tolist()
            )
            if first is not None and -1 not in first:
                person_ids = [p.person_id for p in self.persons]
                self._write_pairing(keys, [person_ids[i] for i in first], previous_ids)
                self._update_sizes_few(first, sizes)
                return np.array(first, dtype=np.intp)
            previous = np.array(previous_ids, dtype=np.intp)
            assigned = np.array(first, dtype=np.intp) if first is not None else np.full(n, -1, dtype=np.intp)
        else:
            previous = np.array(previous_ids, dtype=np.intp)
            assigned = np.full(n, -1, dtype=np.intp)
            self._match(t_ns, len(sensor_ids), body_sensor, previous, roots_world_m, size_m, calibrated, None, assigned)

        # Unmatched bodies of creating sensors start persons: greedy clusters within the gate. Not those displaced
        # from their person.
        unmatched = assigned < 0
        if unmatched.any():
            unmatched &= ~self._find_displaced(keys, last_keys, previous, unmatched, roots_world_m)
        fresh = (
            np.flatnonzero(unmatched & may_create[body_sensor] & np.isfinite(roots_world_m).all(axis=1))
            if unmatched.any()
            else np.zeros(0, dtype=np.intp)
        )
        if facing_deg is not None and len(fresh):
            fresh = self._ready_to_start(t_ns, keys, fresh, facing_deg)
        new_roots: list[FloatArray] = []
        new_index: list[int] = []
        for b in fresh:
            root = roots_world_m[b]
            near = [k for k, r in enumerate(new_roots) if np.linalg.norm(r - root) <= self.gate_m]
            if near:
                assigned[b] = new_index[near[0]]
                continue
            person = Person(self._next_id, root.copy(), np.zeros(3), t_ns, t_ns)
            person._ticks_since_refresh = self._next_id % BONE_REFRESH_TICKS  # persons refresh on different ticks
            self._next_id += 1
            self.persons.append(person)
            new_roots.append(root)
            new_index.append(len(self.persons) - 1)
            assigned[b] = len(self.persons) - 1
        if new_roots:
            # The other sensors' bodies may belong to the persons just created.
            rest = np.flatnonzero(assigned < 0)
            self._match(t_ns, len(sensor_ids), body_sensor, previous, roots_world_m, size_m, calibrated, rest, assigned)

        person_ids = [p.person_id for p in self.persons]
        if assigned.min() >= 0:  # every body matched (the usual case)
            self._write_pairing(keys, list(map(person_ids.__getitem__, assigned.tolist())), previous_ids)
        else:
            matched = np.flatnonzero(assigned >= 0)
            self._pairing.update(
                zip([keys[k] for k in matched.tolist()], [person_ids[i] for i in assigned[matched].tolist()], strict=True)
            )
            self._written = None
        self._update_sizes(assigned, size_m)
        return assigned

    def _find_displaced(
        self,
        keys: list[tuple[str, int]],
        last_keys: list[tuple[str, int]],
        previous: IntArray,
        unmatched: npt.NDArray[np.bool_],
        roots_world_m: FloatArray,
    ) -> npt.NDArray[np.bool_]:
        """(N,) the unmatched bodies displaced from their person (the module's docstring): placed in the world
        (a calibrated sensor's), there at the last association, and last paired with a person who is still
        here. Sets self.displaced when any is."""
        index_of = {p.person_id: i for i, p in enumerate(self.persons)}
        there = set(last_keys)
        found = np.zeros(len(keys), dtype=bool)
        placed = np.isfinite(roots_world_m).all(axis=1)
        for b in np.flatnonzero(unmatched & placed & (previous >= 0)).tolist():  # (rarely any)
            person = index_of.get(int(previous[b]), -1)
            if person >= 0 and keys[b] in there:
                if not found.any():
                    self.displaced = np.full(len(keys), -1, dtype=np.intp)
                found[b] = True
                self.displaced[b] = person
        return found

    def _ready_to_start(
        self, t_ns: int, keys: list[tuple[str, int]], fresh: IntArray, facing_deg: tuple[FloatArray, FloatArray]
    ) -> IntArray:
        """The bodies of fresh (unmatched, of creating sensors) that start persons this tick: those facing their
        sensor within BIRTH_FACING_DEG (upper and lower body, those of the two that are known; a body with
        neither known waits), and those that waited BIRTH_WAIT_S, unmatched at every association since."""
        alpha, beta = (np.abs(np.asarray(a, dtype=np.float64)[fresh]).tolist() for a in facing_deg)
        waiting = self._waiting
        previous = self._previous_association_ns
        ready = []
        for b, a, c in zip(fresh.tolist(), alpha, beta, strict=True):  # a few new bodies at most
            key = keys[b]
            since, last = waiting.get(key, (t_ns, t_ns))
            if last != previous:  # not waiting at the association before this one: the wait starts now
                since = t_ns
            known = [angle for angle in (a, c) if math.isfinite(angle)]
            facing = bool(known) and max(known) <= BIRTH_FACING_DEG
            if facing or t_ns - since >= self.birth_wait_ns:
                waiting.pop(key, None)
                ready.append(b)
            else:
                waiting[key] = (since, t_ns)
        if len(waiting) > 64:
            for key in [k for k, (_, last) in waiting.items() if last != t_ns]:
                del waiting[key]
        return np.array(ready, dtype=np.intp)

    def _write_pairing(self, keys: list[tuple[str, int]], ids: list[int], previous_ids: list[int]) -> None:
        """Pair every body (keys) with its person id (ids): nothing to write when these keys got the same ids last
        tick (the usual case). previous_ids: each key's pairing before this tick."""
        written = self._written
        if written is None or written[0] is not keys:
            # a new key list: pairing it again next tick needs the keys to be distinct
            self._pairing.update(zip(keys, ids, strict=True))
            self._written = (keys, ids) if len(set(keys)) == len(keys) else None
        elif ids != previous_ids:
            self._pairing.update(zip(keys, ids, strict=True))
            self._written = (keys, ids)

    def _update_sizes_few(self, assigned: list[int], size_m: list[float]) -> None:
        """_update_sizes for every body matched, in Python lists (assigned: (N,) person index of each body)."""
        rows = [(k, size) for k, size in zip(assigned, size_m, strict=True) if size > 0 and math.isfinite(size)]
        persons = self.persons
        if len(rows) > _SIZES_IN_PYTHON:
            who, sizes = zip(*rows, strict=True)
            self._update_sizes_at_once(np.array(who, dtype=np.intp), np.array(sizes))
            return
        for k, size in rows:
            person = persons[k]
            current = person.size_m
            person.size_m = size if math.isnan(current) else current + 0.1 * (size - current)

    def _update_sizes(self, assigned: IntArray, size_m: FloatArray) -> None:
        """Each person's running mean size moves 0.1 of the way to each of their bodies' sizes, in body order (the
        first measurement sets it). Python floats: cheaper than numpy scalars one body at a time."""
        rows = np.flatnonzero((assigned >= 0) & np.isfinite(size_m) & (size_m > 0))
        persons = self.persons
        if len(rows) > _SIZES_IN_PYTHON:
            if len(rows) == len(assigned):  # every body (the usual case): no selection
                self._update_sizes_at_once(assigned, size_m)
            else:
                self._update_sizes_at_once(assigned[rows], size_m[rows])
            return
        for k, size in zip(assigned[rows].tolist(), size_m[rows].tolist(), strict=True):
            person = persons[k]
            current = person.size_m
            person.size_m = size if math.isnan(current) else current + 0.1 * (size - current)

    def _update_sizes_at_once(self, who: IntArray, sizes: FloatArray) -> None:
        """_update_sizes' running means in closed form, for many bodies (who: (M,) person index of each body, in
        body order; sizes: (M,) finite, positive): after m bodies the mean is 0.9^m of the old one plus each
        body's 0.1 x 0.9^(bodies after it); a person without a mean takes its first body's size whole."""
        persons = self.persons
        # What depends only on who is who (the same tick after tick while the bodies stay with their persons) is
        # kept: each body's 0.9 power, which body is its person's first, 0.9^m per person, the persons with bodies.
        signature = (len(persons), who.tobytes())
        plan = self._sizes_plan
        if plan is None or plan[0] != signature:
            count = np.bincount(who, minlength=len(persons))
            order = np.argsort(who, kind="stable")
            position = np.empty(len(who), dtype=np.intp)
            position[order] = np.arange(len(who)) - np.repeat(np.cumsum(count) - count, count)
            power = np.asarray(0.9 ** (count[who] - 1 - position), dtype=np.float64)
            decay = np.asarray(0.9**count, dtype=np.float64)
            plan = self._sizes_plan = (signature, power, position == 0, decay, np.flatnonzero(count).tolist())
        _, power, first, decay, with_bodies = plan
        current = np.array([p.size_m for p in persons])
        fresh = np.isnan(current)
        if fresh.any():
            share = np.where(first & fresh[who], 1.0, 0.1) * power
            mean = np.where(fresh, 0.0, current * decay)
        else:  # (the same products as above with no person fresh)
            share = 0.1 * power
            mean = current * decay
        mean = mean + np.bincount(who, weights=share * sizes, minlength=len(persons))
        for k in with_bodies:
            persons[k].size_m = float(mean[k])

    def _predicted_roots(self, t_ns: int) -> list[list[float]]:
        """Each person's Person.predicted_root at t_ns, in Python floats (the same products and sums)."""
        predicted = []
        for p in self.persons:
            dt_s = min(max((t_ns - p.last_seen_ns) * 1e-9, 0.0), 0.5)
            predicted.append([r + v * dt_s for r, v in zip(p.root_m.tolist(), p.velocity_mps.tolist(), strict=True)])
        return predicted

    def _match_few(
        self,
        t_ns: int,
        body_sensor: list[int],
        previous: list[int],
        roots_world_m: list[list[float]],
        size_m: list[float],
        calibrated: list[bool],
    ) -> list[int] | None:
        """_match of every body, none assigned yet, in Python floats (the same arithmetic in the same order: a
        squared distance is (x^2 + z^2) + y^2, as np.einsum sums it). Returns (N,) each body's person index, -1
        unassigned; None when there are no persons."""
        persons = self.persons
        if not persons:
            return None
        gate_m, bonus = self.gate_m, self.sticky_bonus_m
        predicted = self._predicted_roots(t_ns)
        person_ids = [p.person_id for p in persons]
        person_sizes = [p.size_m for p in persons]
        columns = range(len(persons))
        # cost[b][q] as _match builds it: gated-out pairs 1e6, last tick's pairing sticky_bonus_m cheaper
        cost: list[list[float]] = []
        gate: list[list[bool]] = []
        for b, s in enumerate(body_sensor):
            before = previous[b]
            if calibrated[s]:
                x, y, z = roots_world_m[b]
                row, ok = [], []
                for q in columns:
                    px, py, pz = predicted[q]
                    dx, dy, dz = x - px, y - py, z - pz
                    distance = math.sqrt((dx * dx + dz * dz) + dy * dy)
                    within = distance <= gate_m  # False for NaN
                    ok.append(within)
                    row.append((distance - bonus if before == person_ids[q] else distance) if within else 1e6)
            else:
                size = size_m[b]
                row, ok = [], [True] * len(persons)
                for q in columns:
                    size_cost = abs(size - person_sizes[q]) * 0.1
                    if not math.isfinite(size_cost):
                        size_cost = 0.0
                    row.append(size_cost - bonus if before == person_ids[q] else size_cost)
            cost.append(row)
            gate.append(ok)
        n = len(body_sensor)
        assigned = [-1] * n
        if len(persons) == 1:
            # One person: each sensor gives it its best body within the gate (the first of equal costs).
            best: dict[int, int] = {}
            for b, s in enumerate(body_sensor):
                if s not in best or cost[b][0] < cost[best[s]][0]:
                    best[s] = b
            for b in best.values():
                if gate[b][0]:
                    assigned[b] = 0
            return assigned
        # Per sensor, as in _match: each row's minimum where it is strictly cheapest and no other body of the
        # sensor has the same cheapest person, else the Hungarian assignment of the sensor's bodies.
        groups: dict[int, list[int]] = {}
        for b, s in enumerate(body_sensor):
            groups.setdefault(s, []).append(b)
        for group in groups.values():
            picks = []
            for b in group:
                row = cost[b]
                low = min(row)
                picks.append(row.index(low))
                if sorted(row)[1] <= low:
                    break
            else:
                if len(set(picks)) == len(picks):
                    for b, q in zip(group, picks, strict=True):
                        if gate[b][q]:
                            assigned[b] = q
                    continue
            rows, cols = linear_sum_assignment(np.array([cost[b] for b in group]))
            for r, q in zip(rows.tolist(), cols.tolist(), strict=True):
                if gate[group[r]][q]:
                    assigned[group[r]] = q
        return assigned

    def _match(
        self,
        t_ns: int,
        n_sensors: int,
        body_sensor: IntArray,
        previous: IntArray,
        roots_world_m: FloatArray,
        size_m: FloatArray,
        calibrated: npt.NDArray[np.bool_],
        subset: IntArray | None,
        assigned: IntArray,
    ) -> None:
        """Assign the bodies `subset` to persons not yet taken by another body of the same sensor (in place);
        subset None: every body, none assigned yet (no selection copied).

        previous: (N,) the person id each body was paired with last tick, -1 for none."""
        if not self.persons or (subset is not None and len(subset) == 0):
            return
        n_persons = len(self.persons)
        sensor = body_sensor if subset is None else body_sensor[subset]
        predicted = np.array(self._predicted_roots(t_ns))
        person_ids = np.array([p.person_id for p in self.persons], dtype=np.intp)
        sizes = np.array([p.size_m for p in self.persons])
        sticky = (previous if subset is None else previous[subset])[:, None] == person_ids[None, :]
        body_calibrated = calibrated[sensor]
        all_calibrated = bool(body_calibrated.all())
        if all_calibrated or body_calibrated.any():
            roots = roots_world_m if subset is None else roots_world_m[subset]
            offset = roots[:, None, :] - predicted[None, :, :]
            distance = np.sqrt(np.einsum("bpk,bpk->bp", offset, offset))
            within = distance <= self.gate_m  # False for NaN
        if not all_calibrated:
            # Before calibration there is no common frame: match by size instead (and keep last pairing).
            size_cost = np.abs((size_m if subset is None else size_m[subset])[:, None] - sizes[None, :]) * 0.1
            size_cost = np.where(np.isfinite(size_cost), size_cost, 0.0)
            if body_calibrated.any():
                cost = np.where(body_calibrated[:, None], distance, size_cost)
                gate = np.where(body_calibrated[:, None], within, True)
            else:
                cost, gate = size_cost, np.ones(size_cost.shape, dtype=bool)
        else:
            cost, gate = distance, within
        done = np.flatnonzero(assigned >= 0) if subset is not None else ()
        if len(done):
            taken = np.zeros((n_sensors, n_persons), dtype=bool)
            taken[body_sensor[done], assigned[done]] = True
            gate = gate & ~taken[sensor]
        # Gated-out pairs (and so every unknown distance) cost 1e6; the others are finite.
        cost = np.where(gate, cost - self.sticky_bonus_m * sticky, 1e6)
        everything = np.arange(len(sensor)) if subset is None else subset
        if n_persons == 1:
            # One person: each sensor gives it its best body within the gate (vectorised, no assignment).
            if np.bincount(sensor).max() == 1:  # one body per sensor: each is its sensor's best
                assigned[everything[gate[:, 0]]] = 0
                return
            order = np.lexsort((cost[:, 0], sensor))
            first = np.ones(len(sensor), dtype=bool)
            first[1:] = sensor[order][1:] != sensor[order][:-1]
            best = order[first]
            best = best[gate[best, 0]]
            assigned[everything[best]] = 0
            return
        # Per sensor, the Hungarian assignment of its bodies to the persons. Where every body's cheapest person
        # is strictly cheapest in its row and no other body of the sensor has the same cheapest person, taking
        # each row's minimum is the unique optimum, which is what the assignment would return: the common case
        # (each body near its own person) needs no solve.
        best = cost.argmin(axis=1)
        two = np.partition(cost, 1, axis=1)
        pair = sensor * n_persons + best
        order = pair.argsort(kind="stable")
        clash = np.zeros(len(sensor), dtype=bool)
        same = pair[order][1:] == pair[order][:-1]
        clash[order[1:][same]] = True
        clash[order[:-1][same]] = True
        unsure = np.zeros(n_sensors, dtype=bool)
        unsure[sensor[clash | (two[:, 0] >= two[:, 1])]] = True
        if not unsure.any():  # every body's cheapest person is the answer (the usual case)
            easy = np.flatnonzero(np.take_along_axis(gate, best[:, None], axis=1)[:, 0])
            assigned[everything[easy]] = best[easy]
            return
        easy = np.flatnonzero(~unsure[sensor])
        easy = easy[gate[easy, best[easy]]]
        assigned[everything[easy]] = best[easy]
        hard = np.flatnonzero(unsure[sensor])
        hard = hard[np.argsort(sensor[hard], kind="stable")]
        bounds = np.flatnonzero(np.diff(sensor[hard])) + 1
        for group in np.split(hard, bounds):
            rows, cols = linear_sum_assignment(cost[group])
            keep = gate[group[rows], cols]
            assigned[everything[group[rows[keep]]]] = cols[keep]

    def observe(self, t_ns: int, index: int, root_m: FloatArray, joints_m: FloatArray, bone_length_m: FloatArray) -> None:
        """Record a person's fused result of this tick.

        root_m: (3,) fused Spine, world; joints_m: (20, 3) fused skeleton; bone_length_m: (N, 19) bone lengths the
        sensors measured this tick.
        """
        person = self.persons[index]
        # (finiteness of 3-vectors in Python floats: cheaper than two numpy calls each)
        root = np.asarray(root_m, dtype=np.float64)
        if all(map(math.isfinite, root.tolist())):
            dt_s = (t_ns - person.last_seen_ns) * 1e-9
            if 0 < dt_s < 0.5 and all(map(math.isfinite, person.root_m.tolist())):
                v = (root - person.root_m) / dt_s
                person.velocity_mps = person.velocity_mps + 0.3 * (v - person.velocity_mps)
            else:
                person.velocity_mps = np.zeros(3)
            person.root_m = root.copy()
        person.last_seen_ns = t_ns
        person.fused_joints_m = np.asarray(joints_m, dtype=np.float64).copy()
        person.add_bone_samples(bone_length_m)

    def update_bones(self) -> None:
        """Each person's bone-length estimate from the samples observe() added, where due, and a new person whose
        bones are estimated well enough checked against the persons who left. Not part of observe(): an estimate
        costs a few hundred microseconds once a second, which the engine spends after its output."""
        for person in list(self.persons):
            if person.update_bone_estimate() and not person.return_checked and (
                person.bone_samples >= 2 * BONE_MIN_SAMPLES
            ):
                person.return_checked = True
                self._maybe_return(person)

    def _maybe_return(self, person: Person) -> None:
        """A new person whose measured bones match someone who left recently is that person coming back."""
        if not self._lost:
            return
        measured = person.bone_length_m
        best, best_diff = None, RETURN_BONE_MATCH_M
        taken = {p.person_id for p in self.persons}
        for lost in self._lost:
            if lost.person_id in taken:
                continue
            diff = float(np.nanmean(np.abs(lost.bone_length_m - measured)))
            if diff < best_diff:
                best, best_diff = lost, diff
        if best is not None:
            self._lost.remove(best)
            old_id = person.person_id
            person.person_id = best.person_id
            person.bone_length_m = best.bone_length_m.copy()
            for key, pid in self._pairing.items():
                if pid == old_id:
                    self._pairing[key] = best.person_id
            self._written = None

    def _retire(self, t_ns: int) -> None:
        if self._ghosts:
            self.persons = [p for p in self.persons if p.person_id not in self._ghosts]
            self._ghosts = set()
            self._written = None
        keep: list[Person] = []
        for p in self.persons:
            if t_ns - p.last_seen_ns > self.lost_after_ns:
                self._lost.append(_Lost(p.person_id, p.bone_length_m.copy(), t_ns))
                self._pairing = {k: v for k, v in self._pairing.items() if v != p.person_id}
                self._written = None
            else:
                keep.append(p)
        self.persons = keep
        self._lost = [lost for lost in self._lost if t_ns - lost.left_ns <= self.forget_after_ns]

    def forget_sensor(self, sensor_id: str) -> None:
        """Forget sensor_id's pairings, and the persons only it saw: a sensor reset for a wrong pose may have
        started persons of its own (a moved reference's view lands away from the person the others place), and
        such a ghost would keep matching its bodies (by size, while it is uncalibrated), so that its views never
        join the person the others see and the sensor never calibrates again."""
        others = {v for k, v in self._pairing.items() if k[0] != sensor_id}
        self._ghosts |= {v for k, v in self._pairing.items() if k[0] == sensor_id} - others
        # (dropped at the next association: this tick's indices into self.persons still stand)
        self._pairing = {k: v for k, v in self._pairing.items() if k[0] != sensor_id}
        self._written = None

    def reset(self) -> None:
        self.persons.clear()
        self._lost.clear()
        self._pairing.clear()
        self._ghosts.clear()
        self._written = None
