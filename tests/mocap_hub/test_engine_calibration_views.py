"""Which views of an uncalibrated sensor feed the runtime calibration (FusionEngine._calibration_weights): the
jitter between ticks tells a tracker's view of the back (mirrored, claiming the front) from one of the front."""

from __future__ import annotations

import numpy as np
import pytest
from skeletons import STANDING_M, TRACKED

from mocap_hub.engine import EngineConfig, FusionEngine
from mocap_hub.merge import tracked_variance_weight
from shared import protocol
from shared.topology import N_UNIFORM_JOINTS

FRAME_NS = 33_333_333


def _weights(ref_sigma_m: float, other_sigma_m: float, reference_swapped: bool,
             rng: np.random.Generator, method: str = "robust") -> tuple[np.ndarray, np.ndarray]:
    """The weights and the views to swap after 12 ticks: the reference r (calibrated, its view swapped back by
    flip repair or not) and the uncalibrated u both claim to face their sensors (alpha 5 deg, the reference's
    turned by the swap), their joints jittering with the given sigmas."""
    engine = FusionEngine(EngineConfig(calibration_method=method))
    for sensor_id in ("r", "u"):
        engine.add_sensor(protocol.Hello(f"node-{sensor_id}", sensor_id, "simulated", "uniform", "test"))
    status = np.stack([TRACKED, TRACKED])
    alpha = np.array([185.0 if reference_swapped else 5.0, 5.0])
    beta = alpha.copy()
    for k in range(12):
        local = np.stack([STANDING_M + rng.normal(0.0, sigma, (N_UNIFORM_JOINTS, 3)) for sigma in (ref_sigma_m, other_sigma_m)])
        weight, backs = engine._calibration_weights(
            k * FRAME_NS, ["r", "u"], np.array([True, False]), 0, np.ones(2, dtype=bool), np.array([0, 1]),
            np.array([0, 0]), local, status, np.where(alpha > 180.0, alpha - 360.0, alpha),
            np.where(beta > 180.0, beta - 360.0, beta), np.array([1, 1]), np.array([reference_swapped, False]),
        )
    return weight, backs


def test_beside_the_reference_swapped_back_a_view_that_jitters_as_much_is_of_the_back_and_is_swapped_too(
    rng: np.random.Generator,
) -> None:
    """The reference sees the actor's back (its view swapped back); the uncalibrated sensor's view jitters as
    much and claims the front: a view of the back too, to be swapped as the reference's was, and weighted as
    seen from behind."""
    weight, backs = _weights(0.05, 0.05, True, rng)
    assert backs.tolist() == [1]
    behind = tracked_variance_weight(np.array([-175.0]), np.array([-175.0]), TRACKED[None])[0]
    np.testing.assert_allclose(weight[1], behind)
    assert 0.0 < weight[1].max() < 0.5


@pytest.mark.parametrize(("reference_swapped", "other_sigma_m"), [(True, 0.015), (False, 0.04)])
def test_a_view_of_the_front_or_one_beside_an_unswapped_reference_is_not_swapped(
    reference_swapped: bool, other_sigma_m: float, rng: np.random.Generator
) -> None:
    """Beside the reference's swapped-back view of the back, a view jittering far less is of the front: used as
    it is. Beside a reference seen from the front, a view jittering more than it is left as it is too (the usual
    rule: within 1.7 times the reference's jitter it counts, unswapped)."""
    weight, backs = _weights(0.05 if reference_swapped else 0.03, other_sigma_m, reference_swapped, rng)
    assert backs.tolist() == []
    assert weight[1].max() > 0.5  # face-on, tracked: the full weight


def test_the_paper_calibration_takes_no_view_swapped(rng: np.random.Generator) -> None:
    """The paper's calibration averages every view it gets: it is given no view swapped by the rule above (a
    view of the side taken for one of the back turned ring4's k2 and k4 half round, 65.9 -> 114.2 mm)."""
    _, backs = _weights(0.05, 0.05, True, rng, method="paper")
    assert backs.tolist() == []
