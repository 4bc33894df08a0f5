"""Left/right flip repair: find the sensors whose skeleton is mirrored and swap it back (issue 7, section 5).

A tracker trained on people facing it still reports a person facing it when it sees their back: the reported
left hand is the person's right hand. Nothing in one sensor's skeleton says so. Across sensors it shows: in the
world frame the mirrored skeleton's left/right joints sit on the wrong side of the person the other sensors see.

Per sensor body and tick, `FlipRepair.decide` compares how the skeleton as reported and its left/right-swapped
version (shared.topology.mirror_uniform) fit the person's current fused skeleton, and keeps the better one with
hysteresis (a body's mirror state changes only when the other labelling fits clearly better). Before there is a
fused skeleton it uses the facing direction instead: a view whose forward direction points away from the
consensus of the other views is mirrored. Everything is vectorised over the sensor bodies of a tick.
"""

from __future__ import annotations

import math
import operator
from collections import deque
from collections.abc import Hashable, Sequence
from itertools import repeat

import numpy as np
import numpy.typing as npt

from shared.topology import UNIFORM

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

_LATERAL = np.flatnonzero(UNIFORM.mirror != np.arange(UNIFORM.n_joints))
_ONES3 = np.ones(3)
#: (2, L) the lateral joints as reported and their mirror partners, to fit both labellings in one pass
_BOTH_LABELLINGS = np.stack([_LATERAL, UNIFORM.mirror[_LATERAL]])
_SPINE = UNIFORM.index("Spine")
_SHOULDER_L, _SHOULDER_R = UNIFORM.index("ShoulderLeft"), UNIFORM.index("ShoulderRight")
_HIP_L, _HIP_R = UNIFORM.index("HipLeft"), UNIFORM.index("HipRight")
#: per (P, 20), forward_directions_upper_lower's rows of the (P * 20, 3) joints: the right shoulders then the
#: right hips, and the same of the left
_UPPER_LOWER_ROWS: dict[tuple[int, ...], tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]] = {}

#: The swapped labelling must fit the fused skeleton this much better (mean lateral joint distance) to change a
#: body's mirror state; a shoulder width is ~0.36 m, so a real flip changes the fit by far more.
HYSTERESIS_M = 0.03
#: Without a fused skeleton, a view is mirrored when its forward direction is this far from the consensus.
FACING_LIMIT_DEG = 90.0
#: A tracker seeing a back is noisier than one seeing a front (SENSORS.md: sigma 50 mm mirrored, 20 mm face-on).
#: Each view's jitter is measured on label-free points (the central joints and the midpoints of the left/right
#: pairs) relative to the fused skeleton, exponentially averaged at JITTER_RATE, trusted after JITTER_SETTLE_TICKS.
JITTER_RATE = 0.1
JITTER_SETTLE_TICKS = 10
#: Per tick, a person's evidence of having its labels the wrong way round is the log of the cleanest unmirrored
#: view's jitter over the cleanest mirrored view's, leaking by EVIDENCE_LEAK; past TURN_EVIDENCE the person's
#: views turn over together (seed 1 two_people: a person with right labels sits at -10 to -20, one with wrong
#: labels at +4 to +12).
EVIDENCE_LEAK = 0.97
TURN_EVIDENCE = 6.0
#: ... where, given each view's facing angle to the fused person (decide's facing_deg), only a view that sees
#: the person's front within this angle witnesses for the views taken as unmirrored, and one that sees the back
#: within it (180 deg minus it, or more) for those taken as mirrored. A side view jitters nearly as much as a
#: view of the back (typical: 48 mm at 75 deg, 50 from behind), and a view in the trackers' 90-120 deg zone
#: flips back and forth: their jitters witness nothing, and they turned right persons over, which then stayed
#: turned (the views of the front that followed all judged against it). Without this, arc3 turntable (typical)
#: seeds 4, 5 and 6 of 10 had 156, 143 and 90 mirrored output frames (MPJPE 116, 111, 86 mm), sensor_moved seeds 4
#: and 5 (the front sensor bumped: the person then seen from the side and the back only) 139 and 136; with it
#: 1, 0, 0 and 0, 0 (47.6, 46.4, 45.6 and 40.0, 39.3 mm). The one run it made worse: ring4 two_people seed 1,
#: 47 -> 59 mirrored frames (38.6 -> 41.5 mm).
WITNESS_DEG = 50.0
_CENTRAL = np.flatnonzero(UNIFORM.mirror == np.arange(UNIFORM.n_joints))
_PAIR_LEFT = np.array([j for j in _LATERAL if j < UNIFORM.mirror[j]], dtype=np.intp)
_PAIR_RIGHT = UNIFORM.mirror[_PAIR_LEFT]
_LABEL_FREE_A = np.concatenate([_CENTRAL, _PAIR_LEFT])
_LABEL_FREE_B = np.concatenate([_CENTRAL, _PAIR_RIGHT])
_N_LABEL_FREE = len(_LABEL_FREE_A)
_N_LATERAL = len(_LATERAL)
#: up to this many views a tick, FlipRepair.decide's per-view decisions are made in Python floats (cheaper than
#: numpy calls on so few)
_VIEWS_IN_PYTHON = 16
#: the columns of FlipRepair's per-view state
_JITTER, _TICKS, _EVIDENCE = 0, 1, 2
#: views' slots in FlipRepair's arrays: a slice when consecutive, else (N,) indices
_Slots = slice | npt.NDArray[np.intp]
#: the jitter's low quantile, the (count - 1) // 4-th smallest of a view's known points: with all of them known
_QUANTILE_ALL_KNOWN = (_N_LABEL_FREE - 1) // 4
#: decide's one gather: the reported joints at both labellings' lateral joints and at the label-free pairs
#: (_GATHER_REPORTED), less the fused joints at the lateral joints twice and at the same pairs (_GATHER_FUSED):
#: the fit offsets (N, 2L, 3) then joints - fused at _LABEL_FREE_A and _LABEL_FREE_B, in one take and subtraction
_GATHER_REPORTED = np.concatenate([_BOTH_LABELLINGS.ravel(), _LABEL_FREE_A, _LABEL_FREE_B])
_GATHER_FUSED = np.concatenate([_LATERAL, _LATERAL, _LABEL_FREE_A, _LABEL_FREE_B])
_GATHER_FREE = np.concatenate([_LABEL_FREE_A, _LABEL_FREE_B])
_FREE_A = slice(2 * _N_LATERAL, 2 * _N_LATERAL + _N_LABEL_FREE)
_FREE_B = slice(2 * _N_LATERAL + _N_LABEL_FREE, None)


def lateral_fit_m(joints_m: npt.ArrayLike, reference_m: npt.ArrayLike) -> FloatArray:
    """(...,) mean distance over the left/right joints known in both; NaN when none is.

    joints_m, reference_m: (..., 20, 3) in one frame.
    """
    a = np.asarray(joints_m, dtype=np.float64)[..., _LATERAL, :]
    b = np.asarray(reference_m, dtype=np.float64)[..., _LATERAL, :]
    return _mean_known_distance(a - b)


def _mean_known_distance(offset: FloatArray) -> FloatArray:
    """(...,) the mean length of the finite vectors among offset (..., L, 3); NaN where none is."""
    distance = np.sqrt((offset * offset) @ _ONES3)  # a product with ones: the cheapest sum over 3-vectors
    total = np.add.reduce(distance, axis=-1)
    if math.isfinite(np.add.reduce(total, axis=None)):
        # Every distance known (distances >= 0: their sum is finite when every one is); np.mean is this sum and
        # division, through a slower Python wrapper.
        return np.asarray(total / distance.shape[-1])
    known = np.isfinite(distance)
    count = known.sum(axis=-1)
    total = np.where(known, distance, 0.0).sum(axis=-1)
    return np.divide(total, count, out=np.full(total.shape, np.nan), where=count > 0)


def forward_direction(joints_m: npt.ArrayLike, part: str = "both") -> FloatArray:
    """(..., 3) the horizontal unit forward direction of skeletons (..., 20, 3) in a Y-up frame.

    The actor's left-to-right axis crossed with up: from the shoulders (part "upper"), the hips ("lower") or
    both summed ("both"). NaN when unknown.
    """
    j = np.asarray(joints_m, dtype=np.float64)
    if part == "upper":
        right = j[..., _SHOULDER_R, :] - j[..., _SHOULDER_L, :]
    elif part == "lower":
        right = j[..., _HIP_R, :] - j[..., _HIP_L, :]
    elif part == "both":
        right = (j[..., _SHOULDER_R, :] - j[..., _SHOULDER_L, :]) + (j[..., _HIP_R, :] - j[..., _HIP_L, :])
    else:
        raise ValueError(f"part must be 'upper', 'lower' or 'both', got {part!r}")
    # right = forward x up, so forward = up x right = (right_z, 0, -right_x) for up = +Y (right-handed frame)
    forward = np.zeros(right.shape)
    forward[..., 0] = right[..., 2]
    forward[..., 2] = -right[..., 0]
    norm = np.hypot(right[..., 0], right[..., 2])[..., None]
    return np.divide(forward, norm, out=np.full(forward.shape, np.nan), where=norm > 0)


class FlipRepair:
    """Per sensor body mirror state, with hysteresis.

    Keys identify a sensor body across ticks (e.g. (sensor_id, body_id)); a key not seen for a while starts again
    unmirrored.
    """

    def __init__(self, hysteresis_m: float = HYSTERESIS_M, facing_limit_deg: float = FACING_LIMIT_DEG) -> None:
        self.hysteresis_m = float(hysteresis_m)
        self.cos_limit = float(np.cos(np.radians(facing_limit_deg)))
        self._mirrored: dict[Hashable, bool] = {}
        self.flips = 0
        self.kept_person_states = 0
        self.turned_persons = 0
        # Per view key, a slot in the jitter arrays: last label-free residual (12, 3), and the view's state
        # (_JITTER, _TICKS, _EVIDENCE): averaged jitter (m), ticks averaged (a whole number), evidence of its
        # person's labels being the wrong way round. One array for the three: one gather and scatter a tick.
        self._slot: dict[Hashable, int] = {}
        self._next_slot = 0
        # the last key list and its slots: the engine passes the same list while its bodies stay the same
        self._slots_cache: tuple[Sequence[Hashable] | None, int, _Slots] = (None, 0, slice(0, 0))
        # Known of the cached slots (False when not known, and whenever the cache changes): every view averages
        # its jitter already (its ticks only grow), every view's evidence is 0 (until evidence is written).
        self._slots_averaging = False
        self._slots_without_evidence = False
        self._residual = np.full((0, _N_LABEL_FREE, 3), np.nan)
        self._view_state = np.zeros((0, 3))

    def forget(self, predicate: object = None) -> None:
        """Forget all states (predicate None) or those whose key the callable predicate accepts."""
        self._slots_cache = (None, 0, slice(0, 0))
        if predicate is None:
            self._mirrored.clear()
            self._slot.clear()
        elif callable(predicate):
            for key in [k for k in self._mirrored if predicate(k)]:
                del self._mirrored[key]
            for key in [k for k in self._slot if predicate(k)]:
                del self._slot[key]

    def previous(self, keys: Sequence[Hashable]) -> BoolArray:
        return np.fromiter(map(self._mirrored.get, keys, repeat(False)), dtype=bool, count=len(keys))

    def decide(
        self,
        keys: Sequence[Hashable],
        joints_world_m: npt.ArrayLike,
        fused_world_m: npt.ArrayLike,
        consensus_forward: npt.ArrayLike | None = None,
        person: npt.ArrayLike | None = None,
        facing_deg: npt.ArrayLike | None = None,
        prediction_swapped: npt.ArrayLike | None = None,
    ) -> BoolArray:
        """Which of N sensor bodies are mirrored this tick (and remember it).

        joints_world_m: (N, 20, 3) each body's skeleton as reported, in the world frame; fused_world_m: (N, 20, 3)
        the fused skeleton of the person each body belongs to (NaN where there is none yet);
        consensus_forward: (N, 3) the person's forward direction from the other views (NaN where unknown), used
        where there is no fused skeleton; person: (N,) which person each body belongs to (default: bodies with
        the same fused skeleton); facing_deg: (N,) the facing angle of each body's sensor to the fused person
        (degrees, 0 face-on, NaN unknown; default: every view may witness in the jitter test, WITNESS_DEG);
        prediction_swapped: (N,) whether a prior (MotionPrior, FeetPrior) swapped the labels of the fused
        skeleton each body is judged against this tick (default: any may have). Returns (N,) bool.

        A person's views all changing state at once, when some were mirrored and some not, against a fused
        skeleton a prior swapped, means the swap was wrong, not that every tracker changed its mind in the same
        tick: the views keep their states (counted in `kept_person_states`). Against a fused skeleton no prior
        swapped, they are followed: two trackers do change their minds in one tick when the actor turns between
        them (one stops reporting a mirrored front as the other starts). Only a person whose views were all
        in one state may turn over as a whole: every tracker reporting a front is how a person walking away
        from all sensors looks, which is what MotionPrior corrects.
        """
        joints = np.asarray(joints_world_m, dtype=np.float64)
        fused = np.asarray(fused_world_m, dtype=np.float64)
        n = len(keys)
        if joints.shape != (n, 20, 3) or fused.shape != joints.shape:
            raise ValueError(
                f"FlipRepair.decide: joints_world_m and fused_world_m must be ({n}, 20, 3); got {joints.shape}, "
                f"{fused.shape}"
            )
        before_list = list(map(self._mirrored.get, keys, repeat(False)))
        # (N, 2): the fit as reported and with the left/right labels swapped, and the differences _turn_by_jitter
        # measures (take: several times cheaper than fancy indexing over many bodies; the method, not np.take's
        # Python wrapper)
        if n <= _VIEWS_IN_PYTHON:
            # few views: both from one gather and subtraction (fewer calls)
            offset = joints.take(_GATHER_REPORTED, axis=1) - fused.take(_GATHER_FUSED, axis=1)
            fit_offset = offset[:, : 2 * _N_LATERAL].reshape(n, 2, _N_LATERAL, 3)
            free_a, free_b = offset[:, _FREE_A], offset[:, _FREE_B]
        else:
            # many views: the same differences in smaller arrays (the fused lateral joints gathered once)
            fit_offset = joints.take(_BOTH_LABELLINGS, axis=1) - fused.take(_LATERAL, axis=1)[:, None]
            free = joints.take(_GATHER_FREE, axis=1) - fused.take(_GATHER_FREE, axis=1)
            free_a, free_b = free[:, :_N_LABEL_FREE], free[:, _N_LABEL_FREE:]
        fit = _mean_known_distance(fit_offset)
        # gain > 0: the swapped labels fit better; a view's state changes only past the hysteresis
        hysteresis = self.hysteresis_m
        decided_list: list[bool] | None = None
        if n <= _VIEWS_IN_PYTHON:
            # Few views (the usual case): the per-view decisions in Python floats, the same comparisons.
            gain_list = [as_reported - swapped for as_reported, swapped in fit.tolist()]
            fit_list = [math.isfinite(g) for g in gain_list]
            decided_list = [
                ((g > -hysteresis) if was else (g > hysteresis)) if known else was
                for g, was, known in zip(gain_list, before_list, fit_list, strict=True)
            ]
            before = np.array(before_list, dtype=bool)
            have_fit = np.array(fit_list, dtype=bool)
            decided = np.array(decided_list, dtype=bool)
            all_fit, changed = all(fit_list), decided_list != before_list
        else:
            before = np.array(before_list, dtype=bool)
            gain = fit[:, 0] - fit[:, 1]
            by_fit = np.where(before, gain > -hysteresis, gain > hysteresis)
            have_fit = np.isfinite(gain)
            decided = np.where(have_fit, by_fit, before)
            all_fit, changed = bool(have_fit.all()), bool((decided != before).any())
        unchanged = decided
        if n > 1:
            group = self._groups(fused, person)
            if changed:
                if decided_list is not None:
                    gain = np.array(gain_list)
                decided = self._keep_mixed_states(keys, group, before, decided, have_fit, gain, prediction_swapped)
            # The points of joints - fused that a left/right swap leaves alone: the central joints and the
            # midpoints of the left/right pairs (a central joint is its own partner: half of twice it is itself).
            label_free = 0.5 * (free_a + free_b)
            any_decided = any(decided_list) if decided is unchanged and decided_list is not None else bool(decided.any())
            decided = self._turn_by_jitter(keys, group, label_free, decided, have_fit, all_fit, any_decided,
                                           facing_deg)  # fmt: skip
        if consensus_forward is not None:
            hint = np.asarray(consensus_forward, dtype=np.float64)
            forward = forward_direction(joints)
            cos = np.sum(forward * hint, axis=-1)
            by_facing = cos < self.cos_limit
            use_facing = ~have_fit & np.isfinite(cos)
            decided = np.where(use_facing, by_facing, decided)
        if decided is unchanged and decided_list is not None:
            self.flips += sum(map(operator.ne, decided_list, before_list))
        else:
            self.flips += int(np.count_nonzero(decided != before))
            decided_list = decided.tolist()
        self._mirrored.update(zip(keys, decided_list, strict=True))
        return decided

    @staticmethod
    def _groups(fused: FloatArray, person: npt.ArrayLike | None) -> npt.NDArray[np.intp]:
        """(N,) 0-based group per view: its person, by default the views judged against the same fused skeleton
        (copies of one skeleton: its root tells them apart)."""
        if person is not None:
            return np.asarray(person, dtype=np.intp).reshape(-1)  # person indices (the groups may have gaps)
        # (views without a fused skeleton, NaN here, share a group: they have no fit, so no state to judge)
        _, group = np.unique(fused[:, _SPINE, 0] + 1e3 * fused[:, _SPINE, 2], return_inverse=True)
        return np.asarray(group, dtype=np.intp).reshape(-1)

    def _turn_by_jitter(
        self,
        keys: Sequence[Hashable],
        group: npt.NDArray[np.intp],
        label_free: FloatArray,
        decided: BoolArray,
        have_fit: BoolArray,
        all_fit: bool,
        any_decided: bool,
        facing_deg: npt.ArrayLike | None = None,
    ) -> BoolArray:
        """decided, with every person turned over whose evidence of wrong labels passed TURN_EVIDENCE.

        label_free: (N, 12, 3) each view's label-free points of joints - fused (see decide), NaN where either is
        unknown; all_fit: have_fit.all(); any_decided: decided.any(); facing_deg: decide's (which views witness).

        Fit to the fused skeleton cannot tell a person whose labels are right from one whose labels and every
        view's state are all the wrong way round (a person born from a mirrored view keeps it): each labelling
        agrees with itself. What tells them apart is that the views taken for views of the front must be the
        clean ones: if the cleanest view is one taken as mirrored, and clearly cleaner than every view taken as
        unmirrored, the labels are the wrong way round."""
        slots = self._slots_of(keys)
        # (with the slots a slice, the usual case, `residual` and `state` are views: updated in place)
        residual = self._residual[slots]
        step = label_free - residual
        moved = np.sqrt((step * step) @ _ONES3)  # (N, 12)
        residual[...] = label_free
        state = self._view_state[slots]
        jitter, ticks = state[:, _JITTER], state[:, _TICKS]
        # A low quantile over the points: occluded (inferred) joints jitter far more, and a view of the front
        # loses some of them behind the other person. (moved >= 0: its sum is finite when every value is.)
        if all_fit and math.isfinite(np.add.reduce(moved, axis=None)) and (self._slots_averaging or ticks.min() > 0):
            self._slots_averaging = True
            # Every point of every view known, and every view averaging already (the usual case): the quantile
            # is the same element of every row, and every view's average moves.
            moved.partition(_QUANTILE_ALL_KNOWN, axis=1)  # (in place: moved is not needed again)
            sample = moved[:, _QUANTILE_ALL_KNOWN]
            jitter += JITTER_RATE * (sample - jitter)
            ticks += 1.0
        else:
            known = np.isfinite(moved)
            count = known.sum(axis=1)
            ordered = np.sort(np.where(known, moved, np.inf), axis=1)
            sample = ordered[np.arange(len(keys)), np.maximum(count - 1, 0) // 4]
            fresh = (count >= 4) & have_fit
            jitter[...] = np.where(fresh, np.where(ticks > 0, jitter + JITTER_RATE * (sample - jitter), sample), jitter)
            ticks += fresh
        if not isinstance(slots, slice):
            self._residual[slots] = residual
            self._view_state[slots] = state
        previous_evidence = state[:, _EVIDENCE]

        if not any_decided:
            # No view taken as mirrored: no evidence this tick, the old evidence only leaks away; with none left
            # (the usual case) no person can turn, and the evidence stays 0.
            if self._slots_without_evidence or not previous_evidence.any():
                self._slots_without_evidence = True
                return decided
            evidence = EVIDENCE_LEAK * previous_evidence
            if not evidence.any():
                self._view_state[slots, _EVIDENCE] = evidence
                return decided
        self._slots_without_evidence = False
        settled = (ticks >= JITTER_SETTLE_TICKS) & have_fit
        n_groups = int(group.max()) + 1
        member = group[None, :] == np.arange(n_groups)[:, None]  # (G, N)
        if facing_deg is None:
            kept_witness, mirrored_witness = settled & ~decided, settled & decided
        else:
            facing = np.abs(np.asarray(facing_deg, dtype=np.float64))  # (NaN compares False: no witness)
            kept_witness = settled & ~decided & (facing <= WITNESS_DEG)
            mirrored_witness = settled & decided & (facing >= 180.0 - WITNESS_DEG)
        clean_kept = np.where(member & kept_witness, jitter, np.inf).min(axis=1)
        clean_mirrored = np.where(member & mirrored_witness, jitter, np.inf).min(axis=1)
        both = np.isfinite(clean_kept) & np.isfinite(clean_mirrored) & (clean_mirrored > 0)
        tick_evidence = np.zeros(n_groups)
        tick_evidence[both] = np.log(clean_kept[both] / clean_mirrored[both])
        evidence = EVIDENCE_LEAK * previous_evidence + tick_evidence[group]
        views = np.maximum(np.bincount(group, minlength=n_groups), 1)
        person_evidence = np.bincount(group, weights=evidence, minlength=n_groups) / views
        turn = person_evidence > TURN_EVIDENCE
        if turn.any():
            self.turned_persons += int(np.count_nonzero(turn))
            mine = turn[group]
            evidence = np.where(mine, 0.0, evidence)
            decided = np.where(mine & have_fit, ~decided, decided)
        self._view_state[slots, _EVIDENCE] = evidence
        return decided

    def _slots_of(self, keys: Sequence[Hashable]) -> _Slots:
        """Each key's slot in the jitter arrays, new keys given fresh slots (the arrays grow by doubling): a slice
        when they are consecutive (the usual case: slots are handed out in the order the keys come), else (N,)."""
        cached_keys, cached_n, cached_slots = self._slots_cache
        if keys is cached_keys and cached_n == len(keys):
            return cached_slots
        slot = self._slot
        if self._next_slot > 2 * len(slot) + 64:
            self._compact_slots()
            slot = self._slot
        missing = [k for k in keys if k not in slot]
        if missing:
            # Slots are handed out in order and not reused (a key forgotten leaves a hole): a few hundred bytes each.
            start = self._next_slot
            free = start + len(missing)
            self._next_slot = free
            if free > len(self._view_state):
                size = max(16, 2 * free)
                grow = size - len(self._view_state)
                self._residual = np.concatenate([self._residual, np.full((grow, _N_LABEL_FREE, 3), np.nan)])
                self._view_state = np.concatenate([self._view_state, np.zeros((grow, 3))])
            for k, key in enumerate(missing, start=start):
                slot[key] = k
                self._residual[k] = np.nan
                self._view_state[k] = 0.0
        index = [slot[k] for k in keys]
        slots: _Slots = np.array(index, dtype=np.intp)
        if index and index == list(range(index[0], index[0] + len(index))):
            slots = slice(index[0], index[0] + len(index))
        self._slots_cache = (keys, len(keys), slots)
        self._slots_averaging = self._slots_without_evidence = False
        return slots

    def _compact_slots(self) -> None:
        """Renumber the live keys' slots from 0 (forgotten keys leave holes)."""
        keys = list(self._slot)
        old = np.fromiter(self._slot.values(), dtype=np.intp, count=len(keys))
        self._residual = self._residual[old]
        self._view_state = self._view_state[old]
        self._slot = dict(zip(keys, range(len(keys)), strict=True))
        self._next_slot = len(keys)
        self._slots_cache = (None, 0, slice(0, 0))

    def _keep_mixed_states(
        self,
        keys: Sequence[Hashable],
        group: npt.NDArray[np.intp],
        before: BoolArray,
        decided: BoolArray,
        have_fit: BoolArray,
        gain: FloatArray,
        prediction_swapped: npt.ArrayLike | None = None,
    ) -> BoolArray:
        """decided, with the persons whose views (two or more, some mirrored before and some not) all changed
        state put back: known views keep their state, new views are judged against the fused skeleton with its
        labels swapped back (the swapped labels' gain is -gain)."""
        change = decided != before
        if not change.any():
            return decided
        known = have_fit & np.fromiter(map(self._mirrored.__contains__, keys), dtype=bool, count=len(keys))
        n_groups = int(group.max()) + 1 if len(group) else 0
        count = np.bincount(group[known], minlength=n_groups)
        changed = np.bincount(group[known & change], minlength=n_groups)
        were_mirrored = np.bincount(group[known & before], minlength=n_groups)
        turned = (count >= 2) & (changed == count) & (were_mirrored > 0) & (were_mirrored < count)
        if prediction_swapped is not None:
            swapped = np.zeros(n_groups, dtype=bool)
            swapped[group[np.asarray(prediction_swapped, dtype=bool)]] = True
            turned &= swapped
        if not turned.any():
            return decided
        self.kept_person_states += int(np.count_nonzero(turned))
        mine = turned[group] & have_fit
        again = np.where(known, before, -gain > self.hysteresis_m)
        return np.where(mine, again, decided)


def forward_directions_upper_lower(joints_m: FloatArray) -> FloatArray:
    """(2P, 3) forward_direction(joints_m, "upper") then forward_direction(joints_m, "lower") of skeletons
    (P, 20, 3), in one pass (the same arithmetic)."""
    # rows 0..P-1 the shoulders, P..2P-1 the hips: gathered in that order from the (P * 20, 3) joints
    joints = np.asarray(joints_m, dtype=np.float64)
    shape = joints.shape[:2]
    rows = _UPPER_LOWER_ROWS.get(shape)
    if rows is None:
        base = np.arange(shape[0]) * shape[1]
        rows = _UPPER_LOWER_ROWS[shape] = (
            np.concatenate([base + _SHOULDER_R, base + _HIP_R]),
            np.concatenate([base + _SHOULDER_L, base + _HIP_L]),
        )
    flat = joints.reshape(-1, 3)
    right = flat.take(rows[0], axis=0) - flat.take(rows[1], axis=0)  # (2P, 3)
    forward = np.zeros(right.shape)
    forward[:, 0] = right[:, 2]
    np.negative(right[:, 0], out=forward[:, 2])
    norm = np.hypot(right[:, 0], right[:, 2])[:, None]
    return np.divide(forward, norm, out=np.full(forward.shape, np.nan), where=norm > 0)


def facing_angles_deg(forward: npt.ArrayLike, root_m: npt.ArrayLike, sensor_position_m: npt.ArrayLike) -> FloatArray:
    """(P, S) each person's facing angle to each sensor, degrees in (-180, 180]: the angle about +Y from the
    direction toward the sensor to the person's forward direction (0 face-on, positive when the person has
    turned counter-clockwise seen from above: the sign of shared.kinematics.confidence_angles).

    forward: (P, 3) horizontal unit vectors (world); root_m: (P, 3); sensor_position_m: (S, 3) world.
    """
    f = np.asarray(forward, dtype=np.float64)[:, None, :]
    u = np.asarray(sensor_position_m, dtype=np.float64)[None, :, :] - np.asarray(root_m, dtype=np.float64)[:, None, :]
    sin = u[..., 2] * f[..., 0] - u[..., 0] * f[..., 2]
    cos = u[..., 0] * f[..., 0] + u[..., 2] * f[..., 2]
    return np.degrees(np.arctan2(sin, cos))


def consensus_forward(forward: npt.ArrayLike, weight: npt.ArrayLike) -> FloatArray:
    """The forward direction most views agree on, per person, robust to mirrored views.

    forward: (P, S, 3) each view's horizontal forward direction in the world (NaN where unseen); weight: (P, S)
    trust in each view. Each view votes for its own direction; the candidate direction with the largest weighted
    agreement sum(w * max(cos, 0)) wins, then is refined by the weighted mean of the views within 90 deg of it.
    Returns (P, 3) unit vectors, NaN where no view.
    """
    f = np.asarray(forward, dtype=np.float64)
    w = np.where(np.all(np.isfinite(f), axis=-1), np.asarray(weight, dtype=np.float64), 0.0)
    f0 = np.where(np.isfinite(f), f, 0.0)
    cos = np.einsum("pak,pbk->pab", f0, f0)  # candidate a against view b
    support = np.einsum("pab,pb->pa", np.maximum(cos, 0.0), w)
    support = np.where(w > 0, support, -np.inf)
    best = np.argmax(support, axis=1)
    rows = np.arange(f.shape[0])
    agree = (cos[rows, best] > 0) & (w > 0)
    mean = np.einsum("ps,psk->pk", np.where(agree, w, 0.0), f0)
    norm = np.linalg.norm(mean, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(norm > 0, mean / norm, np.nan)



#: A person whose root moved at least this far over the motion window is walking (metres).
WALKING_DISPLACEMENT_M = 0.25
_NAN3 = [math.nan] * 3
#: Seconds of root history the walking direction is measured over.
MOTION_WINDOW_S = 0.6
#: A walking person whose fused forward direction is this far from the walking direction faces backwards.
BACKWARDS_COS = -0.5
#: ... for this long (the ticks facing backwards, each counting the time since the tick before, at most
#: _MAX_TICK_S) before the prediction is swapped; a tick facing forwards starts the count again, one without a
#: walking direction or forward direction neither counts nor breaks it. The CMU clip turns its torso while a
#: path carries it, which takes the forward direction past BACKWARDS_COS for a moment: swapped then, a person
#: whose views all had the right labels turned over as a whole (arc3 walk seed 1 at 3.2 s, ring4 two_people
#: seed 2). A prediction that really has its labels swapped stays backwards until it is swapped, so the hold
#: only delays the correction (12 ticks at 30 Hz).
BACKWARDS_HOLD_S = 0.39
#: ... but a person first seen less than YOUNG_S ago is swapped after YOUNG_HOLD_S: their labels are those of the
#: view that started them, which is often a mirrored view of the back (an actor walking away from the one sensor
#: that sees them), not labels many views have agreed on. arc3 and pair30 walk, seeds 1-3: mirrored output frames
#: 32 / 21 / 32 and 31 / 22 / 50 -> 25 / 13 / 24 and 17 / 14 / 27 (fused MPJPE from the settled ticks -0.3 to
#: +0.5 mm); hold 0 cut a few more (22 / 10 / 18, 15 / 10 / 26) at up to +0.6 mm; walk_figure8, two_people and
#: the ring4 walks unchanged
YOUNG_S = 2.0
YOUNG_HOLD_S = 0.1
#: ... and walks once its root moved this far over the window, not WALKING_DISPLACEMENT_M: at an actor's
#: 0.45 m/s the direction is known 0.4 s after birth instead of 0.55 s. Over 87 typical runs, mirrored output
#: frames fell in 10 (arc3 walk seeds 1, 3, 4: 25 / 24 / 33 -> 21 / 17 / 19; ring4 occlusion seed 3, the
#: passer born from a view of its back: 84 -> 16, 77.6 -> 49.0 mm) and rose in one (pair30 two_people seed 3,
#: 0 -> 11); 0.12 m went further (arc3 walk 19 / 13 / 18) but took torsos turned while the fused root still
#: settles for walking backwards (arc3 and pair30 two_people seed 2: 0 -> 73 and 67 mirrored frames). A young
#: person's hold must be unbroken: a tick without a walking direction starts it again (pair30 two_people seed 3,
#: a direction that came and went with a turned torso: 11 -> 0 mirrored frames, no other of 89 runs changed).
#: Its step is measured over a quarter of the window from the oldest root (half for others), so a fast passer
#: born from a view of its back is turned once it has walked the step, not after 0.3 s of history: pair30
#: occlusion seeds 1-6 and 8, 13 / 13 / 39 / 15 / 13 / 12 / 12 -> 8 / 8 / 8 / 10 / 9 / 8 / 9 mirrored frames
#: (seed 3 50.1 -> 42.3 mm, seed 2 59.7 -> 56.2, seeds 5 and 8 +0.06 / +0.08 mm), ring4 occlusion seed 2
#: 13 -> 8 (+0.12 mm), seed 8 51 -> 52 (+0.8 mm); the other runs of 89 + 11 (typical, harsh, ideal) unchanged
YOUNG_DISPLACEMENT_M = 0.18
_MAX_TICK_S = 0.1


class MotionPrior:
    """People walk forwards: a fused skeleton that walks backwards has its left and right swapped.

    Flip repair judges each view against the fused skeleton, which cannot correct the fused skeleton itself
    when every view was swapped the same wrong way (the actor started with their back to the sensors, or all of
    them saw the back at once). The walking direction is independent evidence: the root's displacement over the
    last MOTION_WINDOW_S, used only when it exceeds WALKING_DISPLACEMENT_M, so noise and turning in place never
    trigger it; and only once a person has faced backwards for BACKWARDS_HOLD_S (hold_s), so a torso turned for
    a moment while walking does not. Keys identify persons across ticks.
    """

    def __init__(
        self,
        window_s: float = MOTION_WINDOW_S,
        min_displacement_m: float = WALKING_DISPLACEMENT_M,
        hold_s: float = BACKWARDS_HOLD_S,
        young_s: float = YOUNG_S,
        young_hold_s: float = YOUNG_HOLD_S,
        young_displacement_m: float = YOUNG_DISPLACEMENT_M,
    ) -> None:
        self.window_ns = int(window_s * 1e9)
        self.hold_ns = int(hold_s * 1e9)
        self.young_ns = int(young_s * 1e9)
        self.young_hold_ns = int(young_hold_s * 1e9)
        self.min_displacement_m = float(min_displacement_m)
        self.young_displacement_m = float(young_displacement_m)
        self._history: dict[Hashable, list[tuple[int, list[float]]]] = {}
        self.corrections = 0
        # the persons of the last walking_direction call, the time since the call before (capped), and how long
        # each person has faced backwards
        self._keys: list[Hashable] = []
        self._t_ns: int | None = None
        self._tick_ns = 0
        self._backwards_ns: dict[Hashable, int] = {}
        self._born_ns: dict[Hashable, int] = {}  # when each person was first passed to walking_direction

    def walking_direction(self, keys: Sequence[Hashable], t_ns: int, root_m: npt.ArrayLike) -> FloatArray:
        """(P, 3) horizontal unit walking direction of each person (NaN when not walking), remembering roots.

        root_m: (P, 3) each person's root (Spine) in a Y-up world frame at t_ns.
        """
        roots = np.asarray(root_m, dtype=np.float64)
        self._keys = list(keys)
        self._tick_ns = 0 if self._t_ns is None else min(max(t_ns - self._t_ns, 0), int(_MAX_TICK_S * 1e9))
        self._t_ns = t_ns
        if roots.shape != (len(keys), 3):
            raise ValueError(f"MotionPrior: root_m must be ({len(keys)}, 3), got {roots.shape}")
        rows = roots.tolist()  # Python floats: cheaper than a numpy row per person and tick
        oldest: list[list[float]] = []
        least: list[list[float]] = []  # per person, the step that is a walk
        any_oldest = False
        for p, key in enumerate(keys):  # per person (a handful), not per joint
            young = t_ns - self._born_ns.setdefault(key, t_ns) < self.young_ns
            least.append([self.young_displacement_m if young else self.min_displacement_m])
            history = self._history.setdefault(key, [])
            row = rows[p]
            if math.isfinite(row[0]) and math.isfinite(row[1]) and math.isfinite(row[2]):
                history.append((t_ns, row))
            while history and t_ns - history[0][0] > self.window_ns:
                history.pop(0)
            # (the oldest root must be this old: a quarter of the window for a young person, see YOUNG_DISPLACEMENT_M)
            span_ns = self.window_ns // 4 if young else self.window_ns // 2
            if history and t_ns - history[0][0] >= span_ns:
                oldest.append(history[0][1])
                any_oldest = True
            else:
                oldest.append(_NAN3)
        if not any_oldest:
            return np.full((len(keys), 3), np.nan)  # no root history long enough: nobody is known to walk
        step = roots - np.array(oldest)
        step[:, 1] = 0.0
        distance = np.hypot(step[:, 0], step[:, 2])[:, None]
        # (divided by NaN where not walking, NaN included: NaN)
        return step / np.where(distance >= np.array(least), distance, np.nan)

    def backwards(self, forward: npt.ArrayLike, walking: npt.ArrayLike) -> BoolArray:
        """(P,) which persons face against their walking direction and have for hold_s (BACKWARDS_HOLD_S).

        forward, walking: (P, 3) unit, NaN unknown, for the persons and tick of the last walking_direction call
        (called once per tick after it, as the engine does)."""
        cos = np.sum(np.asarray(forward, dtype=np.float64) * np.asarray(walking, dtype=np.float64), axis=-1)
        known = np.isfinite(cos).tolist()
        now = (np.isfinite(cos) & (cos < BACKWARDS_COS)).tolist()
        # (the persons of the last walking_direction call, in its order; by position when called without one)
        keys: Sequence[Hashable] = self._keys if len(self._keys) == len(now) else range(len(now))
        held = self._backwards_ns
        result = np.zeros(len(now), dtype=bool)
        t_ns = self._t_ns if self._t_ns is not None else 0
        for p, key in enumerate(keys):  # per person (a handful)
            young = t_ns - self._born_ns.get(key, t_ns) < self.young_ns
            if now[p]:
                held[key] = held.get(key, 0) + self._tick_ns
                result[p] = held[key] >= (self.young_hold_ns if young else self.hold_ns)
            elif known[p] or young:
                # (a young person's short hold must be unbroken: its walking direction, from a shorter step,
                # comes and goes while the root still settles)
                held.pop(key, None)
        self.corrections += int(np.count_nonzero(result))
        return result

    def seed(self, key: Hashable, roots: Sequence[tuple[int, npt.ArrayLike]]) -> None:
        """Start the root history of a person not seen yet with (t_ns, root (3,)) samples, oldest first, taken
        before it was born (the engine's first persons: the reference's view of their bodies while it was chosen).
        A person already known keeps its own history."""
        if key in self._history:
            return
        history = []
        for t_ns, root in roots:
            row = [float(v) for v in np.asarray(root, dtype=np.float64).reshape(3)]
            if math.isfinite(row[0]) and math.isfinite(row[1]) and math.isfinite(row[2]):
                history.append((int(t_ns), row))
        self._history[key] = history

    def forget(self, keep: Sequence[Hashable]) -> None:
        """Drop the history of persons not in `keep`."""
        alive = set(keep)
        for key in [k for k in self._history if k not in alive]:
            del self._history[key]
        for key in [k for k in self._backwards_ns if k not in alive]:
            del self._backwards_ns[key]
        for key in [k for k in self._born_ns if k not in alive]:
            del self._born_ns[key]


#: FeetPrior's joints, gathered at once: the shoulders and hips (right, left) for the forward of the labels,
#: then the ankles and feet (left, right)
_FEET_PRIOR_JOINTS = np.array([UNIFORM.index(name) for name in (
    "ShoulderRight", "ShoulderLeft", "HipRight", "HipLeft", "AnkleLeft", "FootLeft", "AnkleRight", "FootRight")])
#: A fused skeleton whose feet point this far from the forward direction of its labels faces backwards ...
FEET_BACKWARDS_COS = -0.5
#: ... once it has for this long (seconds) without a break. Unbroken, because a tracker's view of the back is
#: noisy (typical: 75 mm per axis on a 10 cm foot) and its feet then point backwards for up to 0.6 s at a time
#: with the labels right (pair30 turntable seed 3 at 3.0-3.7 s: cos -0.3 to -0.97 a tick, truth +0.8): an
#: exponential average of the cosine (rate 0.1, below -0.5) or a sum of them (CUSUM) turned right persons over in
#: typical runs (pair30 turntable seed 3, arc3 walk seed 6, arc3 turntable seed 4: 0 -> 36, 26 -> 57, 1 -> 54
#: mirrored frames), though either would have turned harsh's mirrored persons sooner (arc3 harsh seeds 1, 3, 4:
#: 217, 226, 323 mm with the hold; 182, 132, 182 with the average). Measured cosine per tick: typical, labels
#: right, mean +0.8 (0-5 % of ticks below -0.5), but +0.44 (22 %) with the back to every sensor; harsh, labels
#: right +0.36, swapped -0.37.
FEET_HOLD_S = 0.5
#: ... or, on the whole, over FEET_WINDOW_S: the mean cosine of the ticks in it below FEET_WINDOW_COS, the feet
#: seen in FEET_WINDOW_SEEN of at least FEET_WINDOW_TICKS ticks. Far from the hold's -0.5, and over more than
#: twice the 0.6 s a right person's noisy feet point backwards: a person with swapped labels and noisy feet
#: breaks the unbroken hold every few ticks (pair30 turntable seed 4: cosine -0.7 to -1.0 for 2.9 s, a tick in
#: ten above -0.5; 86 mirrored output frames, 100.5 mm -> 37 and 77.9 mm). 87 typical runs, and arc3 and ring4
#: harsh seeds 1-3, otherwise unchanged but arc3 harsh seed 1 (81 -> 78 frames); a mean below -0.65 went further
#: (pair30 walk_figure8 seed 4, 137 -> 86) but turned ring4 harsh seed 1 the wrong way (225 -> 304).
FEET_WINDOW_S = 1.2
FEET_WINDOW_COS = -0.75
FEET_WINDOW_SEEN = 0.75
FEET_WINDOW_TICKS = 20
#: feet shorter than this (m, horizontal, both summed) point nowhere
_FEET_MIN_M = 0.02


class FeetPrior:
    """Feet point forwards: a fused skeleton whose feet point against the forward direction its left/right labels
    give has those labels swapped.

    A tracker seeing a back still reports a front, with the labels swapped over the measured positions
    (SENSORS.md): the feet it reports point away from it, against the reported forward. A person whose views
    were all taken the wrong way round (one first seen from behind) keeps swapped labels while it faces the
    sensors; nothing in the fit of the views to it says so, but its feet point backwards. The direction of the
    feet (ankle to foot, horizontal, both feet summed) is independent of the labels; a person faces backwards
    once it has, with its feet seen, for FEET_HOLD_S without a break. Keys identify persons across ticks."""

    def __init__(self, hold_s: float = FEET_HOLD_S, window_s: float = FEET_WINDOW_S) -> None:
        self.hold_ns = int(hold_s * 1e9)
        self.window_ns = int(window_s * 1e9)
        self._since: dict[Hashable, int] = {}
        self._recent: dict[Hashable, deque[tuple[int, float]]] = {}  # per person: (t_ns, cosine or NaN) a tick
        self.corrections = 0

    def backwards(
        self, keys: Sequence[Hashable], t_ns: int, joints_m: FloatArray, tracked: npt.ArrayLike | None = None
    ) -> BoolArray:
        """(P,) which of the skeletons (P, 20, 3) (Y up) have faced against their feet for hold_s, at t_ns.
        tracked: (P, 20) bool, the joints some sensor tracked (a foot counts only with its ankle; default all):
        a foot no sensor sees is where the engine put it, which says nothing. In Python floats: a handful of
        persons, eight joints each."""
        points = np.asarray(joints_m, dtype=np.float64).take(_FEET_PRIOR_JOINTS, axis=1).tolist()
        seen = (np.ones((len(keys), 8), dtype=bool) if tracked is None
                else np.asarray(tracked, dtype=bool).take(_FEET_PRIOR_JOINTS, axis=1)).tolist()  # fmt: skip
        result = np.zeros(len(keys), dtype=bool)
        since = self._since
        recent_of = self._recent
        if (since and not since.keys() <= set(keys)) or len(recent_of) > len(keys):
            # a person gone (or renamed) loses its hold: one coming back must hold again from the start
            for key in since.keys() - set(keys):
                del since[key]
            for key in recent_of.keys() - set(keys):
                del recent_of[key]
        for p, key in enumerate(keys):  # per person (a handful)
            (srx, _, srz), (slx, _, slz), (hrx, _, hrz), (hlx, _, hlz), *feet = points[p]
            rx, rz = (srx - slx) + (hrx - hlx), (srz - slz) + (hrz - hlz)  # right, from the labels
            fx = fz = 0.0
            for (ax, _, az), (tx, _, tz), ankle_seen, foot_seen in ((feet[0], feet[1], *seen[p][4:6]),
                                                                      (feet[2], feet[3], *seen[p][6:8])):
                if ankle_seen and foot_seen and math.isfinite(tx - ax + tz - az):
                    fx += tx - ax
                    fz += tz - az
            # forward = up x right = (right_z, 0, -right_x): cos of its angle with the feet
            norms = math.hypot(rx, rz) * math.hypot(fx, fz)
            known = math.hypot(fx, fz) >= _FEET_MIN_M and math.isfinite(norms) and norms > 0.0
            cos = (rz * fx - rx * fz) / norms if known else math.nan
            against = known and cos < FEET_BACKWARDS_COS
            if self._window_against(key, t_ns, cos):
                result[p] = True
                since.pop(key, None)
                self.corrections += 1
                continue
            if against:
                start = since.setdefault(key, t_ns)
                if t_ns - start >= self.hold_ns:
                    result[p] = True
                    del since[key]
                    self.corrections += 1
            else:  # feet unseen, or not against: the hold starts again (it must be unbroken)
                since.pop(key, None)
        return result

    def _window_against(self, key: Hashable, t_ns: int, cos: float) -> bool:
        """Whether the person's feet pointed against its forward over the last window_s on the whole (their
        cosine's mean below FEET_WINDOW_COS, seen in FEET_WINDOW_SEEN of at least FEET_WINDOW_TICKS ticks),
        though not unbroken; its record starts again when it does."""
        recent = self._recent.get(key)
        if recent is None:
            recent = self._recent[key] = deque()
        recent.append((t_ns, cos))
        while t_ns - recent[0][0] > self.window_ns:
            recent.popleft()
        if len(recent) < FEET_WINDOW_TICKS or t_ns - recent[0][0] < 0.9 * self.window_ns:
            return False
        seen = [c for _, c in recent if c == c]  # (NaN: feet unseen that tick)
        if len(seen) < FEET_WINDOW_SEEN * len(recent) or sum(seen) >= FEET_WINDOW_COS * len(seen):
            return False
        recent.clear()
        return True
