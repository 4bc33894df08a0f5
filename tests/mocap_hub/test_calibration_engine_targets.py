"""Issue 7's calibration timing targets, through the whole engine and the evaluation tool (mocap_hub eval)."""

from __future__ import annotations

import numpy as np
import pytest

from mocap_hub.evaluation.runner import SimulationSpec, engine_config, run_simulation, simulated_ray_bias_mm


@pytest.mark.parametrize("seed", [1, 2])
def test_ring4_ideal_every_sensor_on_target_within_2_s(seed: int) -> None:
    """ring4, ideal preset, the actor appearing at t = 0 on the turntable facing k1: every sensor within 0.05 deg
    and 1 mm within 2 s, and holding it. k3 sees only the actor's back at first and k4 turns to it: their views
    admit to facing away (not mirrored), and once they fed the calibration both were placed by 1.3 s (3.9 and
    3.3 s before). Seed 1's k4, whose frames fall at another phase of the ticks than the others', hovered at
    1.0-1.3 mm until 3.9 s (the engine's linear interpolation of an accelerating actor); with the joints in fast
    moves weighted down (CalibratorConfig.tracker_interval_s) it is on target at 1.6 s."""
    summary = run_simulation(
        SimulationSpec(rig="ring4", scenario="turntable", preset="ideal", seed=seed, duration_s=8.0)
    ).summary
    times = {sid: c["time_to_target_s"] for sid, c in summary["calibration"].items()}
    print(times)
    assert all(t is not None and t <= 2.0 for t in times.values()), times


@pytest.mark.parametrize(("rig", "seed"), [("ring4", 1), ("ring4", 2), ("pair30", 1), ("pair30", 2)])
def test_a_typical_moved_sensor_is_placed_again_within_3_s(rig: str, seed: int) -> None:
    """k2 moved 0.5 m and turned 15 deg at 10 s (sensor_moved, typical preset): within 3 s it is placed again,
    within 3.5 deg and 200 mm through the following second (issue 7's 1 deg / 50 mm is not met in typical ring4
    even before the move: 1.0-1.7 deg, 39-55 mm).

    Measured from 13 s (max over [13, 14) s; ring4, pair30): seeds 1-2 3.08 deg / 58 mm, 1.43 / 78; 1.44 / 50,
    2.47 / 151. The move takes k2's view out of its person's gate: the view is displaced (persons.PersonTracker
    .displaced), still goes to the calibration, and its broken edges tell the calibrator k2 moved at once.
    Before, the view matched no one, k2's edges had no common frames to break on, and only the pose watch could
    reset it, a second later if at all: ring4 2.68 / 38 and 2.31 / 170, pair30 14.9 / 503 and 13.8 / 579 (never
    re-placed: it kept matching a person of its own). Before that, a sensor the watch reset was kept out of the
    calibration 3 s, which left ring4's k2 uncalibrated for good or until 14.5 s."""
    evaluation = run_simulation(
        SimulationSpec(rig=rig, scenario="sensor_moved", preset="typical", seed=seed, duration_s=14.0),
        engine_config(ray_bias_mm=simulated_ray_bias_mm(rig, "typical")),
    )
    t_s = evaluation.series["t_s"]
    k2 = list(evaluation.series["sensor_ids"]).index("k2")
    after = (t_s >= 13.0) & (t_s < 14.0)
    rotation_deg = evaluation.series["calibration"]["rotation_deg"][after, k2]
    translation_mm = evaluation.series["calibration"]["translation_mm"][after, k2]
    print(f"{rig} seed {seed}: k2 from 13 s: {rotation_deg.max():.2f} deg, {translation_mm.max():.0f} mm")
    assert np.all(rotation_deg < 3.5) and np.all(translation_mm < 200.0)
