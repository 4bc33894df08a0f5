"""The skeleton message builder (mocap_hub.ws.tick_message) against the straightforward conversion it replaced:
the same message, value for value and byte for byte in both encodings, on seeded random ticks with unknown
joints, uncalibrated sensors, several persons, and calibration reports that stay or change between ticks."""

from __future__ import annotations

import math
from itertools import compress
from typing import Any

import numpy as np
import pytest

from mocap_hub.calibration import CalibrationState, SensorCalibration
from mocap_hub.engine import FusedPerson, FusedTick, SensorView
from mocap_hub.ws import (
    SCHEMA_VERSION,
    SkeletonBroadcaster,
    _rounded,
    encode_bytes,
    nan_to_none,
    tick_json,
    tick_message,
)
from shared.topology import UNIFORM

N_JOINTS = len(UNIFORM.joint_names)
N_BONES = N_JOINTS - 1
STATES = list(CalibrationState)


def reference_tick_message(tick: Any, seq: int, with_skeletons: bool = False) -> dict[str, Any]:
    """The schema-1.0 conversion as written before (one nan_to_none per field, every tick)."""
    views = tick.sensors
    sensor_ids = [view.sensor_id for view in views]
    persons = []
    for person in tick.persons:
        sources = np.asarray(person.sources, dtype=bool).reshape(N_JOINTS, len(sensor_ids)).tolist()
        persons.append({
            "id": int(person.person_id),
            "joints_m": nan_to_none(person.joints_m, 5),
            "status": np.asarray(person.status, dtype=np.int64).tolist(),
            "confidence": nan_to_none(person.confidence, 3),
            "sources": [list(compress(sensor_ids, row)) for row in sources],
            "lead_sensor": person.lead_sensor,
            "reference_sensor": person.reference_sensor,
            "bone_length_m": nan_to_none(person.bone_length_m, 4),
        })
    sensors = []
    for view in views:
        alpha, beta, residual = nan_to_none(
            np.array([view.alpha_deg, view.beta_deg, view.calibration.residual_mm], dtype=np.float64), 2)
        entry: dict[str, Any] = {
            "id": view.sensor_id, "alpha_deg": alpha, "beta_deg": beta,
            "rank_upper": int(view.rank_upper), "rank_lower": int(view.rank_lower), "lead": bool(view.lead),
            "reference": bool(view.reference), "mirrored": bool(view.mirrored),
            "calibration": {"state": view.calibration.state.name.lower(), "residual_mm": residual},
            "world_from_sensor": nan_to_none(np.asarray(view.calibration.world_from_sensor, dtype=np.float64), 6),
        }
        if with_skeletons:
            joints = np.asarray(view.joints_world_m, dtype=np.float64).reshape(-1, N_JOINTS, 3)
            entry["skeletons"] = [{"person": int(p), "joints_m": nan_to_none(j, 5)}
                                  for j, p in zip(joints, view.person_of_body, strict=True)]
        sensors.append(entry)
    return {"type": "skeleton", "schema": list(SCHEMA_VERSION), "seq": seq, "t_tick_ns": int(tick.t_tick_ns),
            "persons": persons, "sensors": sensors}


def _calibrations(rng: np.random.Generator, n_sensors: int, writable: bool) -> list[SensorCalibration]:
    out = []
    for s in range(n_sensors):
        state = STATES[int(rng.integers(len(STATES)))]
        pose = np.full((4, 4), np.nan) if state is CalibrationState.UNCALIBRATED else rng.normal(0, 2, (4, 4))
        pose.setflags(write=writable)
        residual = math.nan if rng.random() < 0.3 else float(rng.uniform(0, 300))
        out.append(SensorCalibration(f"k{s}", state, pose, residual, 10, 20, "robust"))
    return out


def _tick(rng: np.random.Generator, calibrations: list[SensorCalibration], t_ns: int) -> FusedTick:
    n_sensors = len(calibrations)
    persons = []
    for p in range(int(rng.integers(0, 4))):
        scale = 10.0 ** rng.uniform(-3, 2)
        joints = rng.normal(0, scale, (N_JOINTS, 3))
        confidence, bones = rng.uniform(0, 1, N_JOINTS), rng.uniform(0.05, 0.6, N_BONES)
        if rng.random() < 0.5:  # unknown joints
            joints[rng.random(N_JOINTS) < 0.2] = np.nan
            confidence[rng.random(N_JOINTS) < 0.1] = np.nan
        if rng.random() < 0.2:  # infinities are null in JSON too
            joints[int(rng.integers(N_JOINTS)), 0] = np.inf * rng.choice([-1, 1])
        persons.append(FusedPerson(p + 7, joints, rng.integers(0, 3, N_JOINTS).astype(np.int8), confidence,
                                   rng.random((N_JOINTS, n_sensors)) < 0.4, "k0" if p else None, "k0", bones))
    views = []
    for s, calibration in enumerate(calibrations):
        bodies = int(rng.integers(0, 3))
        joints = rng.normal(0, 1, (bodies, N_JOINTS, 3))
        if calibration.state is CalibrationState.UNCALIBRATED:
            joints[:] = np.nan
        elif bodies and rng.random() < 0.3:  # a body with unknown joints
            joints[0, rng.random(N_JOINTS) < 0.3] = np.nan
        seen = bodies > 0
        views.append(SensorView(
            f"k{s}", float(rng.uniform(-180, 180)) if seen else math.nan, float(rng.uniform(-90, 90)) if seen else math.nan,
            int(rng.integers(1, 5)), int(rng.integers(1, 5)), bool(rng.random() < 0.3), s == 0,
            bool(rng.random() < 0.1), calibration, joints, rng.integers(-1, 3, bodies).astype(np.intp)))
    return FusedTick(t_ns, tuple(persons), tuple(views))


@pytest.mark.parametrize("n_sensors", [0, 1, 3, 32])
@pytest.mark.parametrize("writable", [False, True])
def test_message_is_the_reference_conversion(n_sensors: int, writable: bool) -> None:
    rng = np.random.default_rng(1234 + n_sensors)
    calibrations = _calibrations(rng, n_sensors, writable)
    for k in range(40):
        if k % 5 == 0:  # a new report every few ticks, as the engine's; the same objects in between
            calibrations = _calibrations(rng, n_sensors, writable)
        tick = _tick(rng, calibrations, 10**9 + k * 33_333_333)
        for with_skeletons in (False, True):
            got, want = tick_message(tick, k, with_skeletons), reference_tick_message(tick, k, with_skeletons)
            assert got == want
            for format in ("json", "msgpack"):
                assert encode_bytes(got, format) == encode_bytes(want, format)
            assert tick_json(tick, k, with_skeletons) == encode_bytes(want, "json")


def test_broadcaster_sends_each_variant_as_the_reference_encodes_it() -> None:
    rng = np.random.default_rng(99)
    broadcaster = SkeletonBroadcaster()
    clients = {(format, sensors): broadcaster.add(format, sensors)
               for format in ("json", "msgpack") for sensors in (False, True)}
    calibrations = _calibrations(rng, 4, writable=False)
    for k in range(10):
        tick = _tick(rng, calibrations, k)
        broadcaster.publish(tick, k)
        for (format, sensors), client in clients.items():
            want = encode_bytes(reference_tick_message(tick, k, sensors), format)
            got = client.slot._item
            assert (got.encode() if isinstance(got, str) else got) == want
            assert broadcaster.encoded[(format, sensors)] == want


def test_a_message_shares_nothing_with_the_next() -> None:
    rng = np.random.default_rng(5)
    calibrations = _calibrations(rng, 3, writable=False)
    first = tick_message(_tick(rng, calibrations, 1), 1)
    first["sensors"][0]["world_from_sensor"][0][0] = "changed"
    first["sensors"][1]["world_from_sensor"].append("changed")
    tick = _tick(rng, calibrations, 2)
    assert tick_message(tick, 2) == reference_tick_message(tick, 2)


def test_rounding_in_one_pass_is_numpy_round_bit_for_bit() -> None:
    rng = np.random.default_rng(77)
    values = rng.normal(0, 1, 200_000) * 10.0 ** rng.uniform(-6, 6, 200_000)
    values[::97] = np.round(values[::97], 3) + 5e-4  # near ties
    values[::101] = np.nan
    for decimals in (2, 3, 4, 5, 6):
        got, want = _rounded(values, 10.0 ** decimals), np.round(values, decimals)
        np.testing.assert_array_equal(got.view(np.int64)[~np.isnan(want)], want.view(np.int64)[~np.isnan(want)])
        assert np.array_equal(np.isnan(got), np.isnan(want))
