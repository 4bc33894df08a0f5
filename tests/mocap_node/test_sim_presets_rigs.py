"""The simulator's presets carry SENSORS.md's numbers, and rigs load from TOML with every number settable."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from mocap_node.sim import MODELS, PRESETS, SimulatedRoom, load_rig
from mocap_node.sim.presets import HARSH, IDEAL, TYPICAL


def test_typical_preset_has_the_numbers_of_sensors_md() -> None:
    t = TYPICAL
    assert (t.noise_face_mm, t.noise_side_gain, t.extremity_factor, t.noise_rho) == (20.0, 2.0, 1.5, 0.7)
    assert (t.bias_ray_mm, t.bias_iso_mm) == (20.0, 10.0)
    capsules = (t.capsule_torso_m, t.capsule_upper_arm_m, t.capsule_forearm_m, t.capsule_thigh_m,
                t.capsule_shin_m, t.capsule_head_m)  # fmt: skip
    assert capsules == (0.15, 0.05, 0.04, 0.08, 0.06, 0.10)
    assert (t.inferred_sigma_mm, t.inferred_pull) == (80.0, 0.3)
    assert (t.mirror_start_deg, t.mirror_full_deg, t.mirror_sigma_mm, t.mirror_min_s) == (
        90.0,
        120.0,
        50.0,
        0.5,
    )
    assert (t.drop_fraction, t.bursts_per_min, t.burst_frames, t.timestamp_jitter_ms) == (0.01, 1.0, 10, 2.0)
    assert (t.clock_offset_max_s, t.clock_drift_max_ppm, t.latency_ms, t.latency_jitter_ms) == (
        0.5,
        50.0,
        60.0,
        10.0,
    )
    assert (t.interference_mm, t.interference_range_m, t.interference_angle_deg) == (10.0, 4.0, 30.0)


def test_ideal_has_no_noise_bias_drops_or_clock_error_and_harsh_doubles_typical() -> None:
    i = IDEAL
    assert i.noise_face_mm == i.bias_ray_mm == i.bias_iso_mm == i.inferred_sigma_mm == i.inferred_pull == 0.0
    assert i.drop_fraction == i.bursts_per_min == i.timestamp_jitter_ms == i.latency_jitter_ms == 0.0
    assert i.clock_offset_max_s == i.clock_drift_max_ppm == i.interference_mm == 0.0
    assert not i.mirroring and i.occlusion  # geometry stays: statuses still follow occlusion and view
    h = HARSH
    assert (h.noise_face_mm, h.bias_ray_mm, h.bias_iso_mm) == (40.0, 40.0, 20.0)
    assert (h.inferred_sigma_mm, h.mirror_sigma_mm) == (160.0, 100.0)
    assert (h.drop_fraction, h.mirror_full_deg) == (0.05, 100.0)
    changed = {f.name for f in dataclasses.fields(h) if getattr(h, f.name) != getattr(TYPICAL, f.name)}
    assert changed == {"noise_face_mm", "inferred_sigma_mm", "mirror_sigma_mm", "interference_mm", "bias_ray_mm",
                       "bias_iso_mm", "drop_fraction", "mirror_full_deg"}  # fmt: skip
    assert set(PRESETS) == {"typical", "ideal", "harsh", "measured"}
    measured = PRESETS["measured"]  # typical refit to the KinectMultiTrack disagreements, beside the others
    changed = {
        f.name for f in dataclasses.fields(measured) if getattr(measured, f.name) != getattr(TYPICAL, f.name)
    }
    assert changed == {"noise_side_gain", "bias_ray_mm"}


def test_models_have_the_field_of_view_and_range_of_sensors_md() -> None:
    assert (MODELS["kinect_v1"].fov_deg, MODELS["kinect_v1"].depth_range_m) == ((57.0, 43.0), (0.8, 4.0))
    assert (MODELS["kinect_v2"].fov_deg, MODELS["kinect_v2"].depth_range_m) == ((70.6, 60.0), (0.5, 4.5))
    assert (MODELS["azure_kinect"].fov_deg, MODELS["azure_kinect"].depth_range_m) == (
        (75.0, 65.0),
        (0.5, 3.86),
    )


def _axis_and_position(rig_name: str) -> tuple[np.ndarray, np.ndarray]:
    rig = load_rig(rig_name)
    poses = np.stack([s.world_from_sensor() for s in rig.sensors])
    return poses[:, :3, 2], poses[:, :3, 3]


def _horizontal_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(
        math.acos(
            np.clip(
                np.dot(a[[0, 2]], b[[0, 2]]) / np.linalg.norm(a[[0, 2]]) / np.linalg.norm(b[[0, 2]]), -1, 1
            )
        )
    )


def test_arc3_is_three_sensors_on_a_90_degree_arc_looking_at_the_centre() -> None:
    axis, position = _axis_and_position("arc3")
    assert axis.shape == (3, 3)
    np.testing.assert_allclose(np.linalg.norm(position[:, [0, 2]], axis=1), 2.5, atol=0.01)
    np.testing.assert_allclose(position[:, 1], 1.0)
    assert _horizontal_angle_deg(position[0], position[2]) == pytest.approx(90.0, abs=0.1)
    assert _horizontal_angle_deg(position[0], position[1]) == pytest.approx(45.0, abs=0.1)
    for a, p in zip(axis, position, strict=True):  # each optical axis points at the centre (horizontally)
        assert _horizontal_angle_deg(a, -p) == pytest.approx(0.0, abs=0.01)


def test_ring4_is_four_sensors_90_degrees_apart_and_pair30_meets_at_30_degrees_2_m_apart() -> None:
    axis, position = _axis_and_position("ring4")
    angles = sorted(_horizontal_angle_deg(position[0], p) for p in position[1:])
    np.testing.assert_allclose(angles, [90.0, 90.0, 180.0], atol=0.01)
    axis, position = _axis_and_position("pair30")
    assert np.linalg.norm(position[0] - position[1]) == pytest.approx(2.0, abs=0.01)
    assert _horizontal_angle_deg(axis[0], axis[1]) == pytest.approx(30.0, abs=0.05)


def test_a_rig_file_sets_every_number_per_sensor(tmp_path: Path) -> None:
    path = tmp_path / "mine.toml"
    path.write_text(
        """
name = "mine"
model = "kinect_v2"
[errors]
noise_face_mm = 25.0
[[sensors]]
id = "front"
position_m = [0.0, 1.2, 3.0]
look_at_m = [0.0, 1.2, 0.0]
clock_offset_s = 0.25
clock_drift_ppm = -12.0
[sensors.errors]
bias_ray_mm = 33.0
drop_fraction = 0.2
[[sensors]]
id = "side"
model = "azure_kinect"
position_m = [3.0, 1.0, 0.0]
yaw_deg = -90.0
pitch_deg = 10.0
fov_deg = [120.0, 120.0]
depth_range_m = [0.25, 2.88]
preset = "ideal"
"""
    )
    rig = load_rig(path)
    room = SimulatedRoom(rig, "static", preset="typical", seed=1)
    front, side = room.error_model("front"), room.error_model("side")
    assert (front.noise_face_mm, front.bias_ray_mm, front.drop_fraction) == (25.0, 33.0, 0.2)
    assert front.noise_rho == 0.7  # the rest stays the preset's
    assert side.noise_face_mm == 25.0 and side.bias_ray_mm == 0.0  # pinned to ideal, rig-wide override on top
    clock = room.sensor_clock("front")
    assert (clock.offset_ns, clock.drift_ppm) == (250_000_000, -12.0)
    info = room.sensor_info("side")
    assert (info.fov_deg, info.depth_range_m, info.topology, info.tilt_deg) == (
        (120.0, 120.0),
        (0.25, 2.88),
        "azure_kinect",
        (10.0, 0.0),
    )
    pose = room.true_world_from_sensor("side", 0)
    np.testing.assert_allclose(
        pose[:3, 2], [-math.cos(math.radians(10)), math.sin(math.radians(10)), 0.0], atol=1e-12
    )
    assert room.sensor_info("front").tilt_deg is None  # Kinect v2 has no accelerometer


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[[sensors]]\nposition_m = [0, 1, 2]\n[sensors.errors]\nnoise_mm = 3\n", "noise_mm"),
        ("[[sensors]]\nposition_m = [0, 1]\n", "position_m"),
        ('[[sensors]]\nposition_m = [0, 1, 2]\nmodel = "kinect_v9"\n', "kinect_v9"),
        ("[[sensors]]\nposition_m = [0, 1, 2]\nheight = 3\n", "height"),
        ("[errors]\nnoise_rho = 1.5\n[[sensors]]\nposition_m = [0, 1, 2]\n", "noise_rho"),
        ('name = "x"\n', "at least one"),
        # values outside what a sensor can be (accepted once, the sensor then seeing nothing, or a traceback)
        ("[[sensors]]\nposition_m = [0, 1, 2]\nfov_deg = [0, 200]\n", "fov_deg"),
        ("[[sensors]]\nposition_m = [0, 1, 2]\ndepth_range_m = [4, 0.5]\n", "depth_range_m"),
        ("[[sensors]]\nposition_m = [0, 1, 2]\npitch_deg = 200\n", "pitch_deg"),
        ("[[sensors]]\nposition_m = [0, 1, 2]\nrate_hz = 1e9\n", "rate_hz"),
        ("[[sensors]]\nposition_m = [0, 1, 2]\nclock_offset_s = 1e30\n", "clock_offset_s"),
        ("[[sensors]]\nposition_m = [0, 1, 2]\nclock_drift_ppm = 1e9\n", "clock_drift_ppm"),
        # error-model numbers that become integer nanoseconds: once an OverflowError in eval and in the node
        ("[[sensors]]\nposition_m = [0, 1, 2]\n[sensors.errors]\nclock_offset_max_s = 1e15\n",
         "clock_offset_max_s must be at most 86400"),
        ("[errors]\nclock_drift_max_ppm = 1e9\n[[sensors]]\nposition_m = [0, 1, 2]\n", "clock_drift_max_ppm"),
        ("[errors]\nlatency_ms = 1e12\n[[sensors]]\nposition_m = [0, 1, 2]\n", "latency_ms must be at most"),
        ("[errors]\ntimestamp_jitter_ms = 1e300\n[[sensors]]\nposition_m = [0, 1, 2]\n", "timestamp_jitter_ms"),
    ],
)
def test_a_bad_rig_file_is_refused_naming_the_problem(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=message):
        load_rig(path)


def test_unknown_rig_names_the_presets() -> None:
    with pytest.raises(ValueError, match="arc3"):
        load_rig("arc99")
