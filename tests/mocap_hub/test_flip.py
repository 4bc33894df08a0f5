"""Left/right flip repair: mirrored views are found by their fit to the fused skeleton, with hysteresis."""

from __future__ import annotations

import numpy as np
import pytest
from skeletons import standing_skeleton

from mocap_hub.flip import (
    FEET_HOLD_S,
    FEET_WINDOW_S,
    FeetPrior,
    FlipRepair,
    consensus_forward,
    forward_direction,
    lateral_fit_m,
)
from shared.topology import UNIFORM


def test_forward_direction_matches_the_facing_convention() -> None:
    np.testing.assert_allclose(forward_direction(standing_skeleton()), [0.0, 0.0, -1.0], atol=1e-12)
    np.testing.assert_allclose(forward_direction(standing_skeleton(yaw_deg=90.0)), [-1.0, 0.0, 0.0], atol=1e-12)
    mirrored = standing_skeleton()[UNIFORM.mirror]
    np.testing.assert_allclose(forward_direction(mirrored), [0.0, 0.0, 1.0], atol=1e-12)


def test_lateral_fit_ignores_unknown_joints() -> None:
    a = standing_skeleton()
    b = a.copy()
    b[UNIFORM.index("HandLeft")] += [0.4, 0.0, 0.0]
    b[UNIFORM.index("HandRight")] = np.nan
    assert lateral_fit_m(a, b) == pytest.approx(0.4 / 15)
    assert np.isnan(lateral_fit_m(a, np.full((20, 3), np.nan)))


def test_a_mirrored_view_is_swapped_back_with_hysteresis(rng: np.random.Generator) -> None:
    fused = standing_skeleton(yaw_deg=170.0)
    truthful = fused + rng.normal(0, 0.02, (20, 3))
    mirrored = truthful[UNIFORM.mirror]
    repair = FlipRepair()
    keys = [("a", 0), ("b", 0)]
    decided = repair.decide(keys, np.stack([truthful, mirrored]), np.stack([fused, fused]))
    assert decided.tolist() == [False, True]
    # An ambiguous view (both labellings fit about as well: a side-on skeleton with the arms at the sides fits
    # both ways within the hysteresis) keeps its last state.
    ambiguous = np.tile(fused[[UNIFORM.index("Spine")]], (20, 1))
    decided = repair.decide(keys, np.stack([ambiguous, ambiguous]), np.stack([fused, fused]))
    assert decided.tolist() == [False, True]
    assert repair.flips == 1
    repair.forget(lambda key: key[0] == "b")
    assert repair.previous(keys).tolist() == [False, False]


def test_without_a_fused_skeleton_the_consensus_facing_decides() -> None:
    views = np.stack([standing_skeleton(yaw_deg=y) for y in (0.0, 20.0, -25.0)])
    views[2] = views[2][UNIFORM.mirror]  # the third view reports the back as a front
    forward = forward_direction(views)
    consensus = consensus_forward(forward[None], np.ones((1, 3)))
    assert consensus[0] @ [0.0, 0.0, -1.0] > np.cos(np.radians(15.0))
    repair = FlipRepair()
    no_fused = np.full((3, 20, 3), np.nan)
    decided = repair.decide([0, 1, 2], views, no_fused, consensus_forward=np.repeat(consensus, 3, axis=0))
    assert decided.tolist() == [False, False, True]
    with pytest.raises(ValueError, match="joints_world_m"):
        repair.decide([0], views, no_fused)


def test_a_person_whose_views_disagree_does_not_turn_over_with_its_fused_skeleton(rng: np.random.Generator) -> None:
    """Two sensors see the front and one the back (its tracker reports a mirrored front): the back view is
    swapped. When the fused skeleton they are judged against comes with its labels swapped (as MotionPrior does
    to a person it believes walks backwards), every view would change state at once: they keep their states.
    A second person whose views were all unmirrored (every tracker reported a front) may turn over whole."""
    fused = standing_skeleton(yaw_deg=10.0)
    front = [fused + rng.normal(0, 0.02, (20, 3)) for _ in range(2)]
    back = (fused + rng.normal(0, 0.02, (20, 3)))[UNIFORM.mirror]
    repair = FlipRepair()
    keys = [("a", 0), ("b", 0), ("c", 0)]
    views = np.stack([*front, back])
    assert repair.decide(keys, views, np.stack([fused] * 3)).tolist() == [False, False, True]
    swapped = fused[UNIFORM.mirror]
    assert repair.decide(keys, views, np.stack([swapped] * 3)).tolist() == [False, False, True]
    assert repair.kept_person_states == 1
    # A view that joins this tick is judged against the fused skeleton with its labels put back.
    joined = repair.decide([*keys, ("d", 0)], np.stack([*views, front[0]]), np.stack([swapped] * 4))
    assert joined.tolist() == [False, False, True, False]

    other = standing_skeleton(yaw_deg=10.0) + np.array([2.0, 0.0, 0.0])  # a second person, all views of the front
    other_keys = [("a", 1), ("b", 1)]
    other_views = np.stack([other + rng.normal(0, 0.02, (20, 3)) for _ in range(2)])
    assert repair.decide(other_keys, other_views, np.stack([other] * 2)).tolist() == [False, False]
    turned = repair.decide(other_keys, other_views, np.stack([other[UNIFORM.mirror]] * 2), person=[0, 0])
    assert turned.tolist() == [True, True] and repair.kept_person_states == 2


def test_two_trackers_changing_their_minds_in_one_tick_are_followed(rng: np.random.Generator) -> None:
    """Keeping the states applies to a fused skeleton a prior swapped this tick. When the prediction was not
    swapped, views that all change state at once are trackers changing their minds in the same tick (an actor
    turning between two sensors 30 deg apart: one stops reporting a mirrored front as the other starts), and
    they are followed; kept, both views would be wrong and the person fused mirrored (pair30 occlusion seed 2:
    101 mirrored frames, 13 followed)."""
    fused = standing_skeleton(yaw_deg=10.0)
    first = fused + rng.normal(0, 0.02, (20, 3))
    second = fused + rng.normal(0, 0.02, (20, 3))
    keys = [("a", 0), ("b", 0)]
    repair = FlipRepair()
    assert repair.decide(keys, np.stack([first[UNIFORM.mirror], second]), np.stack([fused] * 2)).tolist() == [True, False]
    changed = np.stack([first, second[UNIFORM.mirror]])  # a's tracker stops mirroring as b's starts
    for swapped, expected in ((True, [True, False]), (False, [False, True])):
        again = FlipRepair()
        again.decide(keys, np.stack([first[UNIFORM.mirror], second]), np.stack([fused] * 2))
        target = fused[UNIFORM.mirror] if swapped else fused
        views = np.stack([first[UNIFORM.mirror], second]) if swapped else changed
        decided = again.decide(keys, views, np.stack([target] * 2), prediction_swapped=np.array([swapped] * 2))
        assert decided.tolist() == expected
        assert again.kept_person_states == int(swapped)


def _front_and_back_views(rng: np.random.Generator, truth: np.ndarray) -> np.ndarray:
    """(2, 20, 3) a tracker seeing the front (sigma 20 mm) and one seeing the back, which reports a front:
    noisier (sigma 50 mm, SENSORS.md) and with left and right swapped."""
    front = truth + rng.normal(0, 0.02, (20, 3))
    back = (truth + rng.normal(0, 0.05, (20, 3)))[UNIFORM.mirror]
    return np.stack([front, back])


def test_a_person_with_every_label_the_wrong_way_round_is_turned_over_by_the_cleaner_view(
    rng: np.random.Generator,
) -> None:
    """Judged against a fused skeleton whose labels are swapped, the view of the front fits swapped and the view
    of the back fits as it is: a consistent, wrong state that no fit can undo. The view taken as mirrored being
    the clean one gives it away: within a second the person is turned over, and then stays."""
    truth = standing_skeleton(yaw_deg=10.0)
    repair = FlipRepair()
    keys = [("front", 0), ("back", 0)]
    states = []
    for _ in range(30):
        views = _front_and_back_views(rng, truth)
        states.append(repair.decide(keys, views, np.stack([truth[UNIFORM.mirror]] * 2)).tolist())
    assert states[0] == [True, False]  # the wrong way round, by fit
    assert states[-1] == [False, True] and repair.turned_persons == 1
    for _ in range(60):  # the fused skeleton now built from the turned views: right labels, no further turn
        views = _front_and_back_views(rng, truth)
        assert repair.decide(keys, views, np.stack([truth] * 2)).tolist() == [False, True]
    assert repair.turned_persons == 1


def test_a_person_with_the_right_labels_is_never_turned_over(rng: np.random.Generator) -> None:
    truth = standing_skeleton(yaw_deg=-20.0)
    repair = FlipRepair()
    keys = [("front", 0), ("back", 0)]
    for _ in range(90):
        decided = repair.decide(keys, _front_and_back_views(rng, truth), np.stack([truth] * 2), person=[3, 3])
        assert decided.tolist() == [False, True]
    assert repair.turned_persons == 0


def _side_and_back_views(rng: np.random.Generator, truth: np.ndarray) -> np.ndarray:
    """(2, 20, 3) a tracker seeing the side (sigma 60 mm, typical at 90 deg) and one seeing the back, which
    reports a mirrored front (sigma 50 mm): the side view jitters more."""
    side = truth + rng.normal(0, 0.06, (20, 3))
    back = (truth + rng.normal(0, 0.05, (20, 3)))[UNIFORM.mirror]
    return np.stack([side, back])


@pytest.mark.parametrize("with_facing", [False, True])
def test_a_side_view_noisier_than_a_back_view_turns_no_one_given_the_facing_angles(
    rng: np.random.Generator, with_facing: bool
) -> None:
    """The labels are right: the side view is taken as unmirrored, the back view as mirrored. The back view is
    the cleaner of the two, which without the facing angles reads as the labels being the wrong way round (the
    person is turned over, wrongly: arc3 turntable seeds 4-6 before WITNESS_DEG). A side view witnesses
    nothing: given the facing angles, nobody turns. The person seen from the front and the back (wrong labels)
    still turns with them."""
    truth = standing_skeleton(yaw_deg=80.0)
    repair = FlipRepair()
    keys = [("side", 0), ("back", 0)]
    facing = np.array([80.0, 170.0]) if with_facing else None
    for _ in range(120):
        decided = repair.decide(keys, _side_and_back_views(rng, truth), np.stack([truth] * 2), person=[0, 0],
                                facing_deg=facing)  # fmt: skip
    assert repair.turned_persons == (0 if with_facing else 1)
    assert decided.tolist() == ([False, True] if with_facing else [True, False])

    wrong = FlipRepair()  # front and back, judged against swapped labels: the front faces 10 deg, the back 170
    for _ in range(30):
        turned = wrong.decide([("front", 0), ("back", 0)], _front_and_back_views(rng, truth),
                              np.stack([truth[UNIFORM.mirror]] * 2), facing_deg=np.array([170.0, 10.0]))  # fmt: skip
    assert turned.tolist() == [False, True] and wrong.turned_persons == 1


TICK_NS = 33_333_333


def _feet_turns(prior: FeetPrior, skeletons: list[np.ndarray], tracked: np.ndarray | None = None) -> list[bool]:
    """FeetPrior.backwards for one person at 30 Hz, one skeleton a tick."""
    return [bool(prior.backwards([7], k * TICK_NS, s[None], None if tracked is None else tracked[None])[0])
            for k, s in enumerate(skeletons)]  # fmt: skip


def test_a_person_whose_feet_point_against_its_labels_is_turned_after_the_hold() -> None:
    """A tracker seeing a back reports a front with the labels swapped over the measured positions: the feet
    still point the way the person faces, against the forward of the swapped labels."""
    hold_ticks = int(np.ceil(FEET_HOLD_S * 1e9 / TICK_NS))
    swapped = standing_skeleton(yaw_deg=30.0)[UNIFORM.mirror]
    turns = _feet_turns(FeetPrior(), [swapped] * (hold_ticks + 1))
    assert turns == [False] * hold_ticks + [True]
    assert not any(_feet_turns(FeetPrior(), [standing_skeleton(yaw_deg=30.0)] * (3 * hold_ticks)))


def test_feet_unseen_or_a_break_in_the_hold_turn_no_one() -> None:
    hold_ticks = int(np.ceil(FEET_HOLD_S * 1e9 / TICK_NS))
    swapped = standing_skeleton()[UNIFORM.mirror]
    feet_unseen = np.ones(20, dtype=bool)
    feet_unseen[[UNIFORM.index("FootLeft"), UNIFORM.index("FootRight")]] = False
    assert not any(_feet_turns(FeetPrior(), [swapped] * (3 * hold_ticks), feet_unseen))
    # against, then one tick of agreement, then against again: the hold starts over
    broken = [swapped] * (hold_ticks - 1) + [standing_skeleton()] + [swapped] * (hold_ticks - 1)
    assert not any(_feet_turns(FeetPrior(), broken))


def test_feet_against_on_the_whole_turn_a_person_whose_hold_keeps_breaking() -> None:
    """Noisy feet break the unbroken hold every tenth tick: a person whose feet point against its labels over
    FEET_WINDOW_S on the whole (mean cosine -0.8) is turned once the window is full. A right person whose noisy
    feet point backwards for 14 ticks at a time, just under the hold, as often as forwards (mean 0) is not."""
    hold_ticks = int(np.ceil(FEET_HOLD_S * 1e9 / TICK_NS))
    swapped, right = standing_skeleton()[UNIFORM.mirror], standing_skeleton()
    noisy = ([swapped] * 9 + [right]) * 6
    assert hold_ticks > 9  # the runs of 9 never reach the hold
    turns = _feet_turns(FeetPrior(), noisy)
    first = turns.index(True)
    assert 0.9 * FEET_WINDOW_S <= first * TICK_NS / 1e9 <= FEET_WINDOW_S + 2 * TICK_NS / 1e9
    assert not any(_feet_turns(FeetPrior(), ([swapped] * 14 + [right] * 14) * 4))


def test_a_person_who_leaves_mid_hold_holds_again_from_the_start_when_back() -> None:
    """A hold belongs to a person while it is there: one that left facing against its feet, and comes back
    (its id returned to it), must hold the whole time again."""
    hold_ticks = int(np.ceil(FEET_HOLD_S * 1e9 / TICK_NS))
    swapped, right = standing_skeleton()[UNIFORM.mirror], standing_skeleton()
    prior = FeetPrior()
    for k in range(hold_ticks - 2):  # person 0 against, nearly long enough; person 1 right
        assert not prior.backwards([0, 1], k * TICK_NS, np.stack([swapped, right])).any()
    later = 10 * hold_ticks
    for k in range(hold_ticks - 2, later):  # person 0 gone
        assert not prior.backwards([1], k * TICK_NS, right[None]).any()
    assert not prior.backwards([1, 0], later * TICK_NS, np.stack([right, swapped])).any()
