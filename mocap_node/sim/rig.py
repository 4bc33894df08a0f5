"""Simulated sensor rigs: where each sensor stands, which model it is, and the error numbers it uses.

A rig is a TOML file (presets in `mocap_node/sim/rigs/`: arc3, ring4, pair30, single, mixed3):

    name = "arc3"
    model = "kinect_v1"              # default model of every sensor
    [errors]                         # optional: error-model numbers for every sensor of the rig
    noise_face_mm = 20.0
    [[sensors]]
    id = "k1"
    position_m = [-1.77, 1.0, 1.77]  # room frame, metres, +Y up
    yaw_deg = 135.0                  # or look_at_m = [0.0, 1.0, 0.0]
    pitch_deg = -5.0                 # positive tilts the sensor up
    roll_deg = 0.0
    model = "kinect_v1"              # optional per sensor; so are fov_deg, depth_range_m, rate_hz, preset,
    clock_offset_s = 0.2             # clock_offset_s and clock_drift_ppm (else drawn from the preset's ranges)
    [sensors.errors]                 # optional: error-model numbers for this sensor only
    bias_ray_mm = 30.0

Pose convention: world_from_sensor = [R | p] with R = Ry(yaw) @ Rx(-pitch) @ Rz(roll). The sensor frame is the
Kinect one (+X to the sensor's left, +Y up, +Z out of the sensor); yaw 0 looks along the room's +Z, yaw 90 along +X.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from mocap_node.sim.presets import ErrorModel, preset

FloatArray = npt.NDArray[np.float64]

RIGS_DIR = Path(__file__).parent / "rigs"


@dataclass(frozen=True)
class SensorModel:
    """A tracker model as SENSORS.md describes it."""

    name: str
    topology: str
    fov_deg: tuple[float, float]  # (horizontal, vertical)
    depth_range_m: tuple[float, float]  # (near, far), along the optical axis
    max_bodies: int
    measures_tilt: bool  # accelerometer (Kinect v1) or IMU (Azure Kinect)


MODELS: dict[str, SensorModel] = {
    "kinect_v1": SensorModel("kinect_v1", "kinect_v1", (57.0, 43.0), (0.8, 4.0), 2, True),
    "kinect_v2": SensorModel("kinect_v2", "kinect_v2", (70.6, 60.0), (0.5, 4.5), 6, False),
    # NFOV unbinned, the Body Tracking SDK's usual depth mode.
    "azure_kinect": SensorModel("azure_kinect", "azure_kinect", (75.0, 65.0), (0.5, 3.86), 6, True),
}


def sensor_model(name: str) -> SensorModel:
    try:
        return MODELS[name]
    except KeyError:
        raise ValueError(f"unknown sensor model {name!r}; known: {', '.join(MODELS)}") from None


def rotation_from_ypr(yaw_deg: Any, pitch_deg: Any, roll_deg: Any) -> FloatArray:
    """world_from_sensor rotations R = Ry(yaw) @ Rx(-pitch) @ Rz(roll): (..., 3, 3) from (...) angles in degrees."""
    yaw, pitch, roll = (np.radians(np.asarray(a, dtype=np.float64)) for a in (yaw_deg, pitch_deg, roll_deg))
    yaw, pitch, roll = np.broadcast_arrays(yaw, pitch, roll)
    cy, sy, cp, sp, cr, sr = (
        np.cos(yaw),
        np.sin(yaw),
        np.cos(-pitch),
        np.sin(-pitch),
        np.cos(roll),
        np.sin(roll),
    )
    one, zero = np.ones_like(yaw), np.zeros_like(yaw)
    ry = np.stack([cy, zero, sy, zero, one, zero, -sy, zero, cy], axis=-1).reshape((*yaw.shape, 3, 3))
    rx = np.stack([one, zero, zero, zero, cp, -sp, zero, sp, cp], axis=-1).reshape((*yaw.shape, 3, 3))
    rz = np.stack([cr, -sr, zero, sr, cr, zero, zero, zero, one], axis=-1).reshape((*yaw.shape, 3, 3))
    return ry @ rx @ rz


def look_at_angles(position_m: npt.ArrayLike, target_m: npt.ArrayLike) -> tuple[float, float]:
    """(yaw_deg, pitch_deg) that point a sensor at `position_m` toward `target_m` (both (3,) room metres)."""
    d = np.asarray(target_m, dtype=np.float64) - np.asarray(position_m, dtype=np.float64)
    if not np.linalg.norm(d) > 0:
        raise ValueError("look_at_m must differ from position_m")
    yaw = math.degrees(math.atan2(d[0], d[2]))
    pitch = math.degrees(math.atan2(d[1], math.hypot(d[0], d[2])))
    return yaw, pitch


@dataclass(frozen=True)
class SensorSpec:
    """One sensor of a rig. position_m: (3,) room metres. errors: the resolved error-model overrides."""

    sensor_id: str
    model: str
    position_m: tuple[float, float, float]
    yaw_deg: float = 0.0
    pitch_deg: float = 0.0
    roll_deg: float = 0.0
    fov_deg: tuple[float, float] | None = None
    depth_range_m: tuple[float, float] | None = None
    rate_hz: float = 30.0
    preset: str | None = None  # pins this sensor to a preset whatever the room's preset
    clock_offset_s: float | None = None
    clock_drift_ppm: float | None = None
    errors: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        sensor_model(self.model)
        if not self.sensor_id:
            raise ValueError("sensor id must not be empty")
        where = f"sensor {self.sensor_id}"
        if not (0 < self.rate_hz <= 120):  # (1e9 Hz once tried to allocate 26 GiB of frames)
            raise ValueError(f"{where}: rate_hz must be in (0, 120], got {self.rate_hz}")
        if not -90 <= self.pitch_deg <= 90 or not -180 <= self.roll_deg <= 180:
            raise ValueError(f"{where}: pitch_deg must be in [-90, 90] and roll_deg in [-180, 180], got "
                             f"{self.pitch_deg}, {self.roll_deg}")
        if self.fov_deg is not None and not all(0 < v < 180 for v in self.fov_deg):
            raise ValueError(f"{where}: fov_deg must be two angles in (0, 180), got {list(self.fov_deg)}")
        if self.depth_range_m is not None and not 0 <= self.depth_range_m[0] < self.depth_range_m[1] <= 20:
            raise ValueError(f"{where}: depth_range_m must be [near, far] with 0 <= near < far <= 20, got "
                             f"{list(self.depth_range_m)}")
        if self.clock_offset_s is not None and not abs(self.clock_offset_s) <= 86_400:
            raise ValueError(f"{where}: clock_offset_s must be within a day, got {self.clock_offset_s}")
        if self.clock_drift_ppm is not None and not abs(self.clock_drift_ppm) <= 1000:
            raise ValueError(f"{where}: clock_drift_ppm must be within +-1000, got {self.clock_drift_ppm}")
        if self.preset is not None:
            preset(self.preset)

    @property
    def spec_model(self) -> SensorModel:
        return sensor_model(self.model)

    @property
    def fov(self) -> tuple[float, float]:
        return self.fov_deg if self.fov_deg is not None else self.spec_model.fov_deg

    @property
    def depth_range(self) -> tuple[float, float]:
        return self.depth_range_m if self.depth_range_m is not None else self.spec_model.depth_range_m

    def world_from_sensor(self) -> FloatArray:
        """(4, 4) the sensor's pose in the room."""
        pose = np.eye(4)
        pose[:3, :3] = rotation_from_ypr(self.yaw_deg, self.pitch_deg, self.roll_deg)
        pose[:3, 3] = self.position_m
        return pose

    def error_model(self, room_preset: str) -> ErrorModel:
        """The preset (this sensor's own if pinned, else the room's) with the rig's overrides applied."""
        return preset(self.preset or room_preset).with_overrides(
            self.errors, f"sensor {self.sensor_id} errors"
        )


@dataclass(frozen=True)
class Rig:
    name: str
    sensors: tuple[SensorSpec, ...]
    description: str = ""

    def ray_bias_mm(self, room_preset: str) -> float:
        """The sensors' bias along the viewing ray under room_preset (with the rig's overrides), their mean: what a
        hub fed by them corrects (its ray_bias_mm is one number for every sensor)."""
        if not self.sensors:
            return float(preset(room_preset).bias_ray_mm)
        return float(np.mean([s.error_model(room_preset).bias_ray_mm for s in self.sensors]))

    def __post_init__(self) -> None:
        if not self.sensors:
            raise ValueError(f"rig {self.name}: no sensors")
        ids = [s.sensor_id for s in self.sensors]
        if len(set(ids)) != len(ids):
            raise ValueError(f"rig {self.name}: duplicate sensor ids {ids}")

    @property
    def sensor_ids(self) -> tuple[str, ...]:
        return tuple(s.sensor_id for s in self.sensors)

    def index(self, sensor: str | int) -> int:
        """0-based index of a sensor given by id, or by 1-based number (int or digit string)."""
        if isinstance(sensor, str) and sensor in self.sensor_ids:
            return self.sensor_ids.index(sensor)
        if isinstance(sensor, int) or (isinstance(sensor, str) and sensor.isdigit()):
            number = int(sensor)
            if 1 <= number <= len(self.sensors):
                return number - 1
        raise ValueError(
            f"rig {self.name} has no sensor {sensor!r}: use 1..{len(self.sensors)} or one of {list(self.sensor_ids)}"
        )


_SENSOR_KEYS = {
    "id", "model", "position_m", "yaw_deg", "pitch_deg", "roll_deg", "look_at_m", "fov_deg", "depth_range_m",
    "rate_hz", "preset", "clock_offset_s", "clock_drift_ppm", "errors",
}  # fmt: skip
_RIG_KEYS = {"name", "description", "model", "errors", "sensors"}


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{where} must be a finite number, got {value!r}")
    return float(value)


def _vector(value: Any, n: int, where: str) -> tuple[float, ...]:
    if not isinstance(value, list) or len(value) != n:
        raise ValueError(f"{where} must be a list of {n} numbers, got {value!r}")
    return tuple(_number(v, where) for v in value)


def rig_from_mapping(data: Mapping[str, Any], source: str = "<rig>") -> Rig:
    """Build a Rig from parsed TOML; ValueError naming the file, sensor and key for anything wrong."""
    unknown = sorted(set(data) - _RIG_KEYS)
    if unknown:
        raise ValueError(f"{source}: unknown rig keys {unknown}; known: {sorted(_RIG_KEYS)}")
    name = str(data.get("name", Path(source).stem))
    default_model = data.get("model", "kinect_v2")
    rig_errors = data.get("errors", {})
    if not isinstance(rig_errors, Mapping):
        raise ValueError(f"{source}: [errors] must be a table")
    ErrorModel().with_overrides(rig_errors, f"{source} [errors]")
    raw_sensors = data.get("sensors")
    if not isinstance(raw_sensors, list) or not raw_sensors:
        raise ValueError(f"{source}: a rig needs at least one [[sensors]] table")
    sensors = []
    for i, raw in enumerate(raw_sensors):
        where = f"{source} sensor {i + 1}"
        if not isinstance(raw, Mapping):
            raise ValueError(f"{where}: must be a table")
        bad = sorted(set(raw) - _SENSOR_KEYS)
        if bad:
            raise ValueError(f"{where}: unknown keys {bad}; known: {sorted(_SENSOR_KEYS)}")
        sensor_id = str(raw.get("id", f"k{i + 1}"))
        where = f"{source} sensor {sensor_id}"
        if "position_m" not in raw:
            raise ValueError(f"{where}: position_m is required")
        position = _vector(raw["position_m"], 3, f"{where} position_m")
        if "look_at_m" in raw:
            if "yaw_deg" in raw:
                raise ValueError(f"{where}: give look_at_m or yaw_deg, not both")
            yaw, pitch = look_at_angles(position, _vector(raw["look_at_m"], 3, f"{where} look_at_m"))
            pitch = _number(raw["pitch_deg"], f"{where} pitch_deg") if "pitch_deg" in raw else pitch
        else:
            yaw = _number(raw.get("yaw_deg", 0.0), f"{where} yaw_deg")
            pitch = _number(raw.get("pitch_deg", 0.0), f"{where} pitch_deg")
        errors = raw.get("errors", {})
        if not isinstance(errors, Mapping):
            raise ValueError(f"{where}: errors must be a table")
        merged = {**rig_errors, **errors}
        ErrorModel().with_overrides(merged, f"{where} errors")
        optional: dict[str, Any] = {}
        for key, n in (("fov_deg", 2), ("depth_range_m", 2)):
            if key in raw:
                optional[key] = _vector(raw[key], n, f"{where} {key}")
        for key in ("rate_hz", "clock_offset_s", "clock_drift_ppm"):
            if key in raw:
                optional[key] = _number(raw[key], f"{where} {key}")
        try:
            spec = SensorSpec(
                sensor_id=sensor_id,
                model=str(raw.get("model", default_model)),
                position_m=(position[0], position[1], position[2]),
                yaw_deg=yaw,
                pitch_deg=pitch,
                roll_deg=_number(raw.get("roll_deg", 0.0), f"{where} roll_deg"),
                preset=raw.get("preset"),
                errors=merged,
                **optional,
            )
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None
        sensors.append(spec)
    return Rig(name=name, sensors=tuple(sensors), description=str(data.get("description", "")))


def available_rigs() -> list[str]:
    """Names of the preset rigs shipped in mocap_node/sim/rigs/."""
    return sorted(p.stem for p in RIGS_DIR.glob("*.toml"))


def load_rig(name_or_path: str | Path) -> Rig:
    """A preset rig by name (arc3, ring4, pair30, single, mixed3) or a rig TOML file by path."""
    text = str(name_or_path)
    path = Path(text)
    if not text.endswith(".toml") and (RIGS_DIR / f"{text}.toml").is_file():
        path = RIGS_DIR / f"{text}.toml"
    if not path.is_file():
        raise ValueError(f"no rig {text!r}: not a file, and not one of the presets {available_rigs()}")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"{path}: cannot read rig: {exc}") from exc
    return rig_from_mapping(data, str(path))
