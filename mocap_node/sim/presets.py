"""The reference error presets of /shared/SENSORS.md (`typical`, `ideal`, `harsh`) as data.

Every number of a sensor's error model lives in one frozen `ErrorModel`; a rig file can override any field per rig
or per sensor (`[errors]` / `[sensors.errors]` tables), so other conditions can be tried without touching the
presets. The presets' numbers are those of SENSORS.md and must not be changed to make a result look better: add a
new preset beside them instead.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

#: upper limits of the fields that become integer nanoseconds or a clock's rate: a value such as 1e15 is a typo, to
#: be refused here naming the field rather than met as an OverflowError (or wrapped int64 times) in the simulation
_UPPER_LIMITS = {
    "clock_offset_max_s": 86_400.0,  # a day, as a rig's own clock_offset_s (mocap_node.sim.rig.SensorSpec)
    "clock_drift_max_ppm": 1000.0,  # as a rig's clock_drift_ppm
    "latency_ms": 60_000.0,  # a minute
    "latency_jitter_ms": 60_000.0,
    "timestamp_jitter_ms": 60_000.0,
}


@dataclass(frozen=True)
class ErrorModel:
    """How one simulated tracker fails. Lengths in mm (as SENSORS.md states them) or m where named so."""

    # Tracked joints: per-axis sigma_mm = noise_face_mm * (1 + noise_side_gain * (min(|psi|, 90) / 90) ** 2).
    noise_face_mm: float = 20.0
    noise_side_gain: float = 2.0
    #: multiplies the sigma of hands, wrists, feet and ankles (and the hand tips and thumbs of the models with them)
    extremity_factor: float = 1.5
    #: AR(1) coefficient of the joint noise at 30 Hz (rescaled as rho ** (30 / rate) for other rates)
    noise_rho: float = 0.7
    # Bias drawn once per session and sensor: bias_ray_mm along the viewing ray toward the sensor, plus isotropic.
    bias_ray_mm: float = 20.0
    bias_iso_mm: float = 10.0
    # Self-occlusion by body capsules (radii in metres); an occluded joint is inferred.
    occlusion: bool = True
    capsule_torso_m: float = 0.15
    capsule_upper_arm_m: float = 0.05
    capsule_forearm_m: float = 0.04
    capsule_thigh_m: float = 0.08
    capsule_shin_m: float = 0.06
    capsule_head_m: float = 0.10
    #: a joint lies under the body's surface: a capsule hides it only when the line of sight enters the capsule
    #: more than this many times max(capsule radius, joint depth) in front of the joint (the implementation's
    #: reading of "line of sight passes through"; the joint's depth is the radius of its thickest own capsule)
    occlusion_depth_radii: float = 1.2
    inferred_sigma_mm: float = 80.0
    #: fraction of the way an inferred joint is pulled toward the spine
    inferred_pull: float = 0.3
    # Mirroring with the back to the sensor.
    mirroring: bool = True
    mirror_start_deg: float = 90.0
    mirror_full_deg: float = 120.0
    mirror_sigma_mm: float = 50.0
    mirror_min_s: float = 0.5
    #: 0: a mirrored report keeps the measured positions under swapped labels; 1: its depth order is reversed about
    #: the spine as well (sensor_model.mirror_pose). Not a SENSORS.md number.
    mirror_reflect: float = 0.0
    # Frames and clocks.
    drop_fraction: float = 0.01
    bursts_per_min: float = 1.0
    burst_frames: int = 10
    timestamp_jitter_ms: float = 2.0
    clock_offset_max_s: float = 0.5
    clock_drift_max_ppm: float = 50.0
    latency_ms: float = 60.0
    latency_jitter_ms: float = 10.0
    # Kinect v1 structured-light interference.
    interference_mm: float = 10.0
    interference_range_m: float = 4.0
    interference_angle_deg: float = 30.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool):
                continue
            if not isinstance(value, int | float) or not math.isfinite(value) or value < 0:
                raise ValueError(f"error model: {f.name} must be a finite number >= 0, got {value!r}")
            if value > _UPPER_LIMITS.get(f.name, math.inf):
                raise ValueError(f"error model: {f.name} must be at most {_UPPER_LIMITS[f.name]:g}, got {value!r}")
        if self.noise_rho >= 1.0:
            raise ValueError(f"error model: noise_rho must be < 1, got {self.noise_rho}")
        if self.drop_fraction > 1.0 or self.inferred_pull > 1.0 or self.mirror_reflect > 1.0:
            raise ValueError("error model: drop_fraction, inferred_pull and mirror_reflect must be <= 1")
        if self.mirror_full_deg < self.mirror_start_deg:
            raise ValueError(
                f"error model: mirror_full_deg ({self.mirror_full_deg}) < mirror_start_deg ({self.mirror_start_deg})"
            )
        if not isinstance(self.burst_frames, int):
            raise ValueError(f"error model: burst_frames must be an integer, got {self.burst_frames!r}")

    def with_overrides(self, overrides: Mapping[str, Any], where: str = "overrides") -> ErrorModel:
        """A copy with the fields named in `overrides` replaced; ValueError naming an unknown key or a bad value."""
        known = {f.name: f for f in dataclasses.fields(self)}
        unknown = sorted(set(overrides) - set(known))
        if unknown:
            raise ValueError(f"{where}: unknown error-model keys {unknown}; known: {sorted(known)}")
        values: dict[str, Any] = {}
        for key, value in overrides.items():
            default = getattr(self, key)
            if isinstance(default, bool):
                if not isinstance(value, bool):
                    raise ValueError(f"{where}: {key} must be true or false, got {value!r}")
            elif isinstance(default, int):
                if isinstance(value, bool) or not isinstance(value, int):
                    raise ValueError(f"{where}: {key} must be an integer, got {value!r}")
            elif isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"{where}: {key} must be a number, got {value!r}")
            else:
                value = float(value)
            values[key] = value
        try:
            return dataclasses.replace(self, **values)
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None


TYPICAL = ErrorModel()

# "The same geometry with no noise, no bias, no drops and perfect clocks." Occlusion and the field of view still
# decide joint statuses (geometry); inferred joints sit at their true positions and bodies are never mirrored, so a
# pipeline test can demand exactness. Latency stays at its mean, without jitter.
IDEAL = dataclasses.replace(
    TYPICAL,
    noise_face_mm=0.0,
    bias_ray_mm=0.0,
    bias_iso_mm=0.0,
    inferred_sigma_mm=0.0,
    inferred_pull=0.0,
    mirroring=False,
    mirror_sigma_mm=0.0,
    drop_fraction=0.0,
    bursts_per_min=0.0,
    timestamp_jitter_ms=0.0,
    clock_offset_max_s=0.0,
    clock_drift_max_ppm=0.0,
    latency_jitter_ms=0.0,
    interference_mm=0.0,
)

# "typical with sigma and bias doubled, 5% drops and mirroring from |psi| > 100": every joint-position sigma
# (tracked, inferred, mirrored, interference) and both bias terms doubled; always mirrored beyond 100 deg.
HARSH = dataclasses.replace(
    TYPICAL,
    noise_face_mm=2 * TYPICAL.noise_face_mm,
    inferred_sigma_mm=2 * TYPICAL.inferred_sigma_mm,
    mirror_sigma_mm=2 * TYPICAL.mirror_sigma_mm,
    interference_mm=2 * TYPICAL.interference_mm,
    bias_ray_mm=2 * TYPICAL.bias_ray_mm,
    bias_iso_mm=2 * TYPICAL.bias_iso_mm,
    drop_fraction=0.05,
    mirror_full_deg=100.0,
)

# Not a SENSORS.md preset: typical is kinder than real sensors where two of them see a person from different sides.
# Two registered Kinect v2 2.5 m from a person facing one of them disagree (median over joints and frames,
# mocap_node.sim.report.pair_disagreement_mm) by 71 / 96 / 182 mm under typical, 0.5 m apart / 45 deg apart / 90 deg
# apart, against 70 / 120 / 240 mm in the KinectMultiTrack recordings (SENSORS.md). Side-on noise growing faster
# and a stronger bias along the ray give 81 / 132 / 234 mm.
MEASURED = dataclasses.replace(TYPICAL, noise_side_gain=4.5, bias_ray_mm=40.0)

PRESETS: dict[str, ErrorModel] = {"typical": TYPICAL, "ideal": IDEAL, "harsh": HARSH, "measured": MEASURED}


def preset(name: str) -> ErrorModel:
    """The preset called `name`; ValueError naming the known ones otherwise."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown simulator preset {name!r}; known: {', '.join(PRESETS)}") from None
