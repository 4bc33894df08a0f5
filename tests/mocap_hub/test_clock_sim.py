"""Clocks end to end on the simulator (issue 7, "Must show"): with offsets of +-0.5 s and 50 ppm drift, from 5 s on
every interpolated view stands for a capture time within 1 ms of the tick's, for more seeds than the engine's own
test (seed 1). The error is mostly what is left of the stamps' 2 ms jitter after de-jittering, so it is checked
against the de-jittered stamps too (seeds 1-3, frames from 5 s to 12 s): each within 0.9 ms of its frame's true
capture time on the node's clock (measured: at most 0.81 ms; the raw stamps are off by up to 8 ms)."""

from __future__ import annotations

import numpy as np
import pytest

import mocap_hub.offline as offline
from mocap_hub.alignment import CaptureDejitter
from mocap_hub.engine import EngineConfig, FusionEngine
from mocap_node.sim import SimulatedRoom


@pytest.mark.parametrize("seed", [2, 3])
def test_clock_skew_aligned_within_1ms_for_more_seeds(seed: int) -> None:
    room = SimulatedRoom("arc3", "clock_skew", preset="typical", seed=seed)
    run = offline.run_offline(room, FusionEngine(EngineConfig()), 8.0, keep_ticks_from_s=5.0)
    errors_ms = np.concatenate([(a.t_true_ns - t) / 1e6 for a, t in zip(run.aligned, run.t_sample_true_ns, strict=True)])
    interpolated = np.concatenate([a.interpolated for a in run.aligned])
    print(f"\nseed {seed}: |aligned time error| p99 {np.percentile(np.abs(errors_ms[interpolated]), 99):.3f} ms, "
          f"max {np.abs(errors_ms[interpolated]).max():.3f} ms")
    assert interpolated.mean() > 0.9
    assert np.abs(errors_ms[interpolated]).max() <= 1.0


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_dejittered_stamps_of_the_simulated_sensors(seed: int) -> None:
    room = SimulatedRoom("arc3", "clock_skew", preset="typical", seed=seed)
    for sensor_id in room.sensor_ids:
        clock = room.sensor_clock(sensor_id)
        _, t_true, t_stamp, _, dropped = room.capture_schedule(sensor_id, room.epoch_true_ns, 12.0)
        dejitter = CaptureDejitter(30.0)
        kept = ~dropped
        out = np.array([dejitter(int(t)) for t in t_stamp[kept]])
        error_ms = (out - clock.node_from_true(t_true[kept])) / 1e6
        late = (t_true[kept] - room.epoch_true_ns) >= 5e9
        raw_ms = (t_stamp[kept] - clock.node_from_true(t_true[kept])) / 1e6
        assert np.abs(raw_ms[late]).max() > 4.0  # the preset's 2 ms jitter
        assert np.abs(error_ms[late]).max() < 0.9, sensor_id
        assert dejitter.restarts == 0
