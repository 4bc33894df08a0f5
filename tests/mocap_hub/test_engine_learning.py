"""The tick's learning (calibration update, agreement, pose checks) runs after its output (FusionEngine.finish_tick):
whether the caller runs it right after the tick, as the live hub does, or leaves it to the next tick, every output
and the calibration are the same."""

from __future__ import annotations

import numpy as np
import pytest

from mocap_hub.calibration import CalibrationState
from mocap_hub.engine import EngineConfig, FusedTick, FusionEngine
from mocap_hub.offline import run_offline
from mocap_node.sim import SimulatedRoom


class _Recorder(FusionEngine):
    """Keeps every tick's output; finish_now: each tick's learning right after the tick (the live hub's order),
    else left to the next tick (nothing else here reads the engine between ticks)."""

    def __init__(self, finish_now: bool) -> None:
        super().__init__(EngineConfig())
        self.finish_now = finish_now
        self.outputs: list[FusedTick] = []

    def tick(self, t_tick_hub_ns: int | None = None) -> FusedTick:
        result = super().tick(t_tick_hub_ns)
        if self.finish_now:
            self.finish_tick()
        self.outputs.append(result)
        return result


def _fused(ticks: list[FusedTick]) -> np.ndarray:
    return np.array([[p.joints_m for p in t.persons] for t in ticks])


def test_running_the_learning_after_the_output_changes_no_result() -> None:
    # arc3 from unknown poses: the runtime calibration places the sensors within these 4 s, so the learning
    # (which later ticks' outputs depend on) has to run, and in the same order, for the runs to agree. No tick
    # is kept by run_offline, so it reads nothing from the engine between ticks.
    engines = {}
    for finish_now in (True, False):
        engine = _Recorder(finish_now)
        run_offline(SimulatedRoom("arc3", "turntable", preset="typical", seed=4), engine, 4.0, seed=4,
                    keep_ticks_from_s=1e9)  # fmt: skip
        engines[finish_now] = engine
    now, later = engines[True], engines[False]
    assert len(now.outputs) == len(later.outputs) > 100
    assert all(len(t.persons) == 1 for t in now.outputs[-30:])
    np.testing.assert_array_equal(_fused(now.outputs[-90:]), _fused(later.outputs[-90:]))
    # the last tick's learning is still pending in `later`: reading the calibration runs it first
    report_now, report_later = now.calibration(), later.calibration()
    assert [c.state for c in report_now] == [c.state for c in report_later]
    assert sum(c.state == CalibrationState.LOCKED for c in report_now) >= 2
    for a, b in zip(report_now, report_later, strict=True):
        np.testing.assert_array_equal(a.world_from_sensor, b.world_from_sensor)
        assert a.frames_used == b.frames_used


def test_the_output_cost_leaves_out_the_learning() -> None:
    engine = FusionEngine(EngineConfig())
    run_offline(SimulatedRoom("arc3", "turntable", preset="typical", seed=4), engine, 2.0, seed=4)
    total = engine.stage_costs_ns()[:, -1]
    to_output = engine.output_costs_ns()
    assert to_output.shape == total.shape
    assert (to_output > 0).all() and (to_output <= total).all()
    assert (to_output < total).any()  # the calibration update costs something on the ticks with bodies
    assert engine.stats()["output_cost"]["p50_ms"] == pytest.approx(float(np.percentile(to_output, 50)) / 1e6)
