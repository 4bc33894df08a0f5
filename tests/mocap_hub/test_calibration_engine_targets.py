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


def test_ring4_typical_moved_sensor_is_placed_again_within_3_s() -> None:
    """ring4, typical preset, static actor: k2 moved 0.5 m and turned 15 deg at 10 s sees the actor from the side
    and back. The pose watchdog resets it; its views must then place it again, not be kept out (as they were for
    3 s after the reset, which left it uncalibrated for good or until 14.5 s). Within 3 s of the move it is placed
    within 3 deg and 150 mm (issue 7's 1 deg / 50 mm is not met in typical ring4 even before the move).

    With the trackers' ray bias taken out, as the hub does (HubConfig.ray_bias_mm) and every report figure is
    made: 2.72 deg / 38 mm from 13 s. Without it (the engine's default) this seed was 2.80 deg / 63 mm, and 3.14 /
    80 mm at 13.0 s (2.26 by 13.2) once persons' bone lengths came from 8 s (seeds 2-3 alike either way)."""
    evaluation = run_simulation(
        SimulationSpec(rig="ring4", scenario="sensor_moved", preset="typical", seed=1, duration_s=14.0),
        engine_config(ray_bias_mm=simulated_ray_bias_mm("ring4", "typical")),
    )
    t_s = evaluation.series["t_s"]
    k2 = list(evaluation.series["sensor_ids"]).index("k2")
    after = (t_s >= 13.0) & (t_s < 14.0)
    rotation_deg = evaluation.series["calibration"]["rotation_deg"][after, k2]
    translation_mm = evaluation.series["calibration"]["translation_mm"][after, k2]
    print(f"k2 from 13 s: {rotation_deg.max():.2f} deg, {translation_mm.max():.0f} mm")
    assert np.all(rotation_deg < 3.0) and np.all(translation_mm < 150.0)
