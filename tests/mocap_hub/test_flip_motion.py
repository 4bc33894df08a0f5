"""The walking-direction prior of flip repair: a fused skeleton that walks backwards is mirrored."""

from __future__ import annotations

import numpy as np
import pytest

from mocap_hub.flip import (
    BACKWARDS_HOLD_S,
    MOTION_WINDOW_S,
    WALKING_DISPLACEMENT_M,
    YOUNG_DISPLACEMENT_M,
    YOUNG_HOLD_S,
    YOUNG_S,
    MotionPrior,
    forward_direction,
)
from shared.topology import UNIFORM

FRAME_NS = 33_333_333


def standing_skeleton() -> np.ndarray:
    """(20, 3) the joints forward_direction reads, for an actor facing -Z (their left at -X); the rest NaN."""
    joints = np.full((20, 3), np.nan)
    for name, x, y in (("ShoulderLeft", -0.18, 1.4), ("ShoulderRight", 0.18, 1.4), ("HipLeft", -0.1, 0.9),
                       ("HipRight", 0.1, 0.9)):
        joints[UNIFORM.index(name)] = (x, y, 2.5)
    return joints


def _walk(prior: MotionPrior, velocity_mps: np.ndarray, seconds: float = 1.0) -> np.ndarray:
    """Feed a person walking with constant velocity; return the last walking direction."""
    walking = np.full((1, 3), np.nan)
    for k in range(int(seconds * 30)):
        root = np.array([[0.0, 1.0, 2.5]]) + velocity_mps * k / 30.0
        walking = prior.walking_direction(["p"], k * FRAME_NS, root)
    return walking


def test_walking_forwards_is_not_backwards() -> None:
    prior = MotionPrior()
    skeleton = standing_skeleton()  # faces -Z
    walking = _walk(prior, np.array([0.0, 0.0, -1.2]))
    np.testing.assert_allclose(walking[0], [0.0, 0.0, -1.0], atol=1e-9)
    forward = forward_direction(skeleton[None])
    assert not prior.backwards(forward, walking)[0]


def test_a_mirrored_skeleton_walking_forwards_is_caught_once_held() -> None:
    """Caught once it has faced backwards for BACKWARDS_HOLD_S of ticks; ticks without a forward direction
    (NaN) neither count nor break the hold. (A person seen for some time: young_s 0.)"""
    prior = MotionPrior(young_s=0.0)
    mirrored = standing_skeleton()[UNIFORM.mirror]  # labels swapped: its forward points +Z
    forward = forward_direction(mirrored[None])
    unknown = np.full((1, 3), np.nan)
    velocity = np.array([0.0, 0.0, -1.2])
    answers: list[tuple[bool, bool]] = []  # (forward known, caught) per tick asked
    for k in range(60):
        walking = prior.walking_direction(["p"], k * FRAME_NS, np.array([[0.0, 1.0, 2.5]]) + velocity * k / 30.0)
        if not np.isnan(walking).all():  # as the engine: asked only while someone walks
            seen = len(answers) % 3 != 2
            answers.append((seen, bool(prior.backwards(forward if seen else unknown, walking)[0])))
    assert not any(caught for seen, caught in answers if not seen)
    backwards_ticks = [caught for seen, caught in answers if seen]
    first = backwards_ticks.index(True)  # (each tick counts the 1/30 s since the one before)
    assert (first + 1) * FRAME_NS >= BACKWARDS_HOLD_S * 1e9 > first * FRAME_NS
    assert all(backwards_ticks[first:])
    assert prior.corrections == len(backwards_ticks) - first


def test_a_torso_turned_for_a_moment_is_not_backwards() -> None:
    """Facing against the walk for less than the hold, then a tick facing forwards: never caught."""
    prior = MotionPrior(young_s=0.0)
    ahead = forward_direction(standing_skeleton()[None])
    behind = -ahead
    velocity = np.array([0.0, 0.0, -1.2])
    hold_ticks = int(np.ceil(BACKWARDS_HOLD_S * 1e9 / FRAME_NS))
    pattern = ([behind] * (hold_ticks - 1) + [ahead]) * 3
    answers: list[bool] = []
    for k in range(60):
        walking = prior.walking_direction(["p"], k * FRAME_NS, np.array([[0.0, 1.0, 2.5]]) + velocity * k / 30.0)
        if not np.isnan(walking).all():
            answers.append(bool(prior.backwards(pattern[len(answers) % len(pattern)], walking)[0]))
    assert len(answers) > len(pattern)
    assert not any(answers)
    assert prior.corrections == 0


def _ticks_until_caught(prior: MotionPrior, start: int, forward: np.ndarray) -> int:
    """Walk person "p" from tick `start` on; the ticks asked (while walking) until it is caught, facing forward."""
    asked = 0
    for k in range(start, start + 120):
        walking = prior.walking_direction(["p"], k * FRAME_NS, np.array([[0.0, 1.0, 2.5 - 1.2 * k / 30.0]]))
        if not np.isnan(walking).all():
            asked += 1
            if prior.backwards(forward, walking)[0]:
                return asked
    raise AssertionError("never caught")


def test_a_young_person_walking_backwards_is_caught_sooner() -> None:
    """Within YOUNG_S of being first seen, a person's labels are the first view's: one walking backwards is
    swapped after YOUNG_HOLD_S of ticks, a person seen for longer after BACKWARDS_HOLD_S."""
    mirrored = forward_direction(standing_skeleton()[UNIFORM.mirror][None])
    young = _ticks_until_caught(MotionPrior(), 0, mirrored)
    assert (young - 1) * FRAME_NS < YOUNG_HOLD_S * 1e9 <= young * FRAME_NS
    prior = MotionPrior()
    prior.walking_direction(["p"], 0, np.array([[0.0, 1.0, 2.5]]))  # first seen at 0, standing until YOUNG_S
    older = _ticks_until_caught(prior, int(YOUNG_S * 30) + 1, mirrored)
    assert (older - 1) * FRAME_NS < BACKWARDS_HOLD_S * 1e9 <= older * FRAME_NS


def test_a_young_person_is_walking_from_a_shorter_step() -> None:
    """A person first seen less than YOUNG_S ago walks once their root has moved YOUNG_DISPLACEMENT_M over the
    window, a person seen for longer only past WALKING_DISPLACEMENT_M: at 0.35 m/s (0.21 m in the 0.6 s window)
    the young one walks and the older one does not."""
    speed = 0.35
    assert YOUNG_DISPLACEMENT_M < 0.6 * speed < WALKING_DISPLACEMENT_M
    young = _walk(MotionPrior(), np.array([0.0, 0.0, -speed]))
    np.testing.assert_allclose(young[0], [0.0, 0.0, -1.0], atol=1e-9)
    older = _walk(MotionPrior(young_s=0.0), np.array([0.0, 0.0, -speed]))
    assert np.isnan(older).all()


def test_a_young_persons_short_hold_is_broken_by_a_tick_without_a_walking_direction() -> None:
    """From the shorter young step a walking direction comes and goes while the root settles: a tick without one
    breaks a young person's hold (pair30 two_people seed 3: a torso turned against a flickering direction was
    swapped, 11 mirrored frames), where an older person's hold only pauses."""
    backwards = forward_direction(standing_skeleton()[UNIFORM.mirror][None])
    walking = np.array([[0.0, 0.0, -1.0]])
    unknown = np.full((1, 3), np.nan)
    pattern = [walking, walking, unknown, walking, walking, unknown] * 3

    def caught(prior: MotionPrior) -> bool:
        hits = []
        for k, w in enumerate(pattern):
            prior.walking_direction(["p"], k * FRAME_NS, np.array([[0.0, 1.0, 2.5 - 0.02 * k]]))
            hits.append(bool(prior.backwards(backwards, w)[0]))
        return any(hits)

    assert 2 * FRAME_NS < YOUNG_HOLD_S * 1e9  # two ticks in a row never reach the young hold
    assert not caught(MotionPrior())
    assert caught(MotionPrior(young_s=0.0, hold_s=YOUNG_HOLD_S))


def test_the_hold_is_per_person() -> None:
    prior = MotionPrior(hold_s=0.0, young_hold_s=0.0)
    ahead = forward_direction(standing_skeleton()[None])[0]
    roots = np.array([[0.0, 1.0, 2.5], [2.0, 1.0, 2.5]])
    velocity = np.array([[0.0, 0.0, -1.2], [0.0, 0.0, -1.2]])
    for k in range(30):
        walking = prior.walking_direction(["a", "b"], k * FRAME_NS, roots + velocity * k / 30.0)
    assert not np.isnan(walking).any()
    np.testing.assert_array_equal(prior.backwards(np.stack([ahead, -ahead]), walking), [False, True])


@pytest.mark.parametrize("velocity", [np.zeros(3), np.array([0.0, 0.0, -0.1])])
def test_standing_or_shuffling_gives_no_direction(velocity: np.ndarray) -> None:
    prior = MotionPrior()
    rng = np.random.default_rng(7)
    walking = np.full((1, 3), np.nan)
    for k in range(30):
        root = np.array([[0.0, 1.0, 2.5]]) + velocity * k / 30.0 + rng.normal(0.0, 0.03, size=(1, 3))
        walking = prior.walking_direction(["p"], k * FRAME_NS, root)
    assert np.isnan(walking).all()


def test_history_is_per_person_and_forgotten() -> None:
    prior = MotionPrior()
    prior.walking_direction(["a", "b"], 0, np.zeros((2, 3)))
    prior.forget(["b"])
    with pytest.raises(ValueError, match=r"\(1, 3\)"):
        prior.walking_direction(["b"], FRAME_NS, np.zeros((2, 3)))
    assert np.isnan(prior.walking_direction(["b"], FRAME_NS, np.zeros((1, 3)))).all()


def test_a_person_seeded_with_roots_from_before_its_birth_walks_from_its_first_tick() -> None:
    """MotionPrior.seed starts a new person's root history with samples taken before it was born (the engine's
    first persons: the reference's view of their bodies while it was chosen): walking 0.45 m/s for the 0.45 s
    before, it has a walking direction at its first tick, where an unseeded person has none; non-finite samples
    are left out, and a person already known keeps its own history."""
    velocity = np.array([0.0, 0.0, -0.45])
    before = [(k * FRAME_NS, np.array([0.0, 1.0, 2.5]) + velocity * k / 30.0) for k in range(14)]
    before.insert(3, (3 * FRAME_NS, np.array([np.nan, 1.0, 2.5])))
    now_ns = 14 * FRAME_NS
    root = np.array([[0.0, 1.0, 2.5]]) + velocity * 14 / 30.0
    seeded = MotionPrior()
    seeded.seed("p", before)
    np.testing.assert_allclose(seeded.walking_direction(["p"], now_ns, root)[0], [0.0, 0.0, -1.0], atol=1e-9)
    assert np.isnan(MotionPrior().walking_direction(["p"], now_ns, root)).all()
    known = MotionPrior()
    known.walking_direction(["p"], now_ns - FRAME_NS, root)  # standing where it is now
    known.seed("p", before)
    assert np.isnan(known.walking_direction(["p"], now_ns, root)).all()


def _first_walking_tick(prior: MotionPrior, velocity_mps: np.ndarray, ticks: int = 20) -> int | None:
    for k in range(ticks):
        root = np.array([[0.0, 1.0, 2.5]]) + velocity_mps * k / 30.0
        if np.isfinite(prior.walking_direction(["p"], k * FRAME_NS, root)).all():
            return k
    return None


def test_a_young_person_walks_from_a_quarter_window_of_roots() -> None:
    """A person first seen less than YOUNG_S ago has a walking direction once a quarter of MOTION_WINDOW_S of its
    roots shows the step (a passer born from a view of its back is turned sooner); one seen for longer needs half
    the window. At 1.5 m/s both steps are long enough from the first ticks."""
    fast = np.array([0.0, 0.0, -1.5])
    young = _first_walking_tick(MotionPrior(), fast)
    older = _first_walking_tick(MotionPrior(young_s=0.0), fast)
    assert young is not None and older is not None
    quarter_ns, half_ns = MOTION_WINDOW_S * 1e9 / 4, MOTION_WINDOW_S * 1e9 / 2
    assert (young - 1) * FRAME_NS < quarter_ns <= young * FRAME_NS
    assert (older - 1) * FRAME_NS < half_ns <= older * FRAME_NS
