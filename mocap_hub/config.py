"""The hub's one frozen configuration, and where each setting comes from.

Precedence, highest first: a command-line flag, the environment (`MOCAP_HUB_<SETTING>` in upper case, for example
`MOCAP_HUB_HTTP_PORT=8600`), a TOML file (`--config hub.toml`, flat `setting = value` keys, optionally under a
`[hub]` table), then the defaults below. Every setting is documented once, here, in `HubConfig`.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from shared.errors import ConfigError

ENV_PREFIX = "MOCAP_HUB_"
MERGE_MODES = ("weighted", "table")
CALIBRATION_METHODS = ("robust", "paper")
#: the fused output rate's range: below 1 Hz the default deadline (one period) outgrows the alignment's buffers
MIN_OUTPUT_RATE_HZ = 1.0
MAX_OUTPUT_RATE_HZ = 240.0
MIN_TOKEN_CHARS = 16


@dataclass(frozen=True)
class HubConfig:
    """Every hub setting. Bind addresses default to loopback: exposing the hub is a deliberate choice."""

    #: ZeroMQ ROUTER endpoint the nodes connect to; port 0 (or `*`) picks a free port, reported at start.
    zmq_endpoint: str = "tcp://127.0.0.1:7600"
    #: HTTP/WebSocket bind address and port; port 0 picks a free port, reported at start.
    http_host: str = "127.0.0.1"
    http_port: int = 8600
    #: fused output rate (ticks per second) for the WebSocket stream, recording and output sinks.
    output_rate_hz: float = 30.0
    #: alignment deadline in seconds: how long a tick waits for late frames. None: one output period.
    deadline_s: float | None = None
    #: per-joint merge: "weighted" (confidence-weighted mean) or "table" (the paper's Table 2 selection).
    merge_mode: str = "weighted"
    #: run-time calibration: "robust" (RANSAC-style, default) or "paper" (the paper's section 4.5 method).
    calibration_method: str = "robust"
    #: where calibration is loaded from at start and saved to; None: not persisted.
    calibration_path: str | None = None
    #: One Euro smoothing of the fused joints.
    smoothing: bool = False
    #: repair left/right flips of back-facing sensors before merging.
    flip_repair: bool = True
    #: depth trackers place each joint a few cm in front of its true centre, toward the sensor along the joint's
    #: viewing ray; the hub moves every sensor's joints back by this much (mm) before calibration and merge (0: off).
    #: 20 mm is SENSORS.md's typical tracker; measure yours with docs/fusion.md's recipe.
    ray_bias_mm: float = 20.0
    #: sensor ids allowed to serve as the calibration reference; empty: every sensor.
    potential_references: tuple[str, ...] = ()
    #: directory for recordings (MCAP files), created when the first recording starts.
    recordings_dir: str = "recordings"
    #: start a recording as soon as the hub starts (raw packets from the first HELLO, so `fuse` replays exactly).
    record_on_start: bool = False
    #: a sensor silent for this long is marked lost; fusion carries on without it.
    lost_after_s: float = 1.0
    #: the most sensors the hub takes; a HELLO under a new id beyond it is refused (counted as `capacity`), unless
    #: a sensor has been silent for 60 s: that one is forgotten to make room. The calibration's memory grows with
    #: the square of the sensors (the hub about 0.26 GB at 128, some 1 GB at 256).
    max_sensors: int = 128
    #: ingest drains in batches: a message arriving this soon after the last drain waits for the next one (its
    #: receive stamp is late by at most this; clock pongs never wait). Larger saves CPU (the first message of a
    #: drain costs about twice the others, its code cold); 0 drains on every wake-up. None: 2 ms.
    ingest_batch_ms: float | None = None
    #: largest accepted HTTP request body (and WebSocket message), bytes; larger requests get 413.
    max_request_bytes: int = 1 << 20
    #: offer WebSocket permessage-deflate to clients that ask for it. Off by default: skeleton messages are small,
    #: and compressing every message once per client was the largest cost of a hub serving 50 clients (the soak).
    ws_compression: bool = False
    #: build each tick's WebSocket frame once and write it straight to every uncompressed client's connection
    #: (uvicorn's default WebSocket protocol), instead of one send per client through its own task: with 100
    #: clients that send path put milliseconds between the first client's tick and the last's. Off: every client
    #: takes the ASGI send.
    ws_direct_fanout: bool = True
    #: CURVE security for the nodes (docs/security.md): a folder made by `mocap-hub keys` holding hub.key_secret
    #: and authorized_nodes/*.key. Set: only nodes with an authorised key connect. None: unauthenticated (warned).
    keys_dir: str | None = None
    #: bearer token for the HTTP API (set it in the config file or MOCAP_HUB_TOKEN, never on the command line).
    #: Every state-changing request needs it; without one, state changes are allowed only on a loopback http_host.
    token: str | None = dataclasses.field(default=None, repr=False)
    #: also require the token for reads under /api/ (but /api/health) and for the WebSocket (header, or ?token=).
    protect_reads: bool = False
    #: origins allowed to call the API from a browser page served elsewhere (CORS); empty: CORS off.
    cors_origins: tuple[str, ...] = ()
    #: if set, the hub writes {"http": url, "zmq": endpoint, "pid": n} here (atomically) once it is listening.
    ports_file: str | None = None
    #: logging level for the hub's loggers: debug, info, warning, error.
    log_level: str = "info"
    #: VMC protocol output over OSC/UDP (mocap_hub.outputs.vmc): send the first fused person's avatar pose each
    #: tick to vmc_host:vmc_port (39539 is where VSeeFace, Warudo and EVMC4U listen by default).
    vmc_enabled: bool = False
    vmc_host: str = "127.0.0.1"
    vmc_port: int = 39539

    def __post_init__(self) -> None:
        _check(self.http_port, 0 <= self.http_port <= 65535, "http_port", "a port number 0..65535")
        _check(self.output_rate_hz, MIN_OUTPUT_RATE_HZ <= self.output_rate_hz <= MAX_OUTPUT_RATE_HZ, "output_rate_hz",
               f"in [{MIN_OUTPUT_RATE_HZ:g}, {MAX_OUTPUT_RATE_HZ:g}] Hz")
        if self.deadline_s is not None:
            _check(self.deadline_s, 0 < self.deadline_s <= 1.0, "deadline_s", "in (0, 1] s")
        _check(self.merge_mode, self.merge_mode in MERGE_MODES, "merge_mode", f"one of {MERGE_MODES}")
        _check(self.calibration_method, self.calibration_method in CALIBRATION_METHODS, "calibration_method",
               f"one of {CALIBRATION_METHODS}")
        _check(self.ray_bias_mm, 0 <= self.ray_bias_mm <= 200, "ray_bias_mm", "in [0, 200] mm")
        _check(self.lost_after_s, 0 < self.lost_after_s <= 60, "lost_after_s", "in (0, 60] s")
        _check(self.max_sensors, 1 <= self.max_sensors <= 256, "max_sensors", "in [1, 256]")
        if self.ingest_batch_ms is not None:
            _check(self.ingest_batch_ms, 0 <= self.ingest_batch_ms <= 20, "ingest_batch_ms", "in [0, 20] ms")
        _check(self.max_request_bytes, self.max_request_bytes >= 1024, "max_request_bytes", "at least 1024")
        _check(self.log_level, self.log_level.lower() in ("debug", "info", "warning", "error"), "log_level",
               "debug, info, warning or error")
        _check(self.vmc_port, 1 <= self.vmc_port <= 65535, "vmc_port", "a port number 1..65535")
        if self.token is not None and len(self.token) < MIN_TOKEN_CHARS:
            raise ConfigError(f"token: at least {MIN_TOKEN_CHARS} characters (e.g. `openssl rand -hex 24`)")
        if self.protect_reads and self.token is None:
            raise ConfigError("protect_reads needs a token (config file or MOCAP_HUB_TOKEN)")
        if not self.zmq_endpoint.startswith(("tcp://", "ipc://", "inproc://")):
            raise ConfigError(f"zmq_endpoint: {self.zmq_endpoint!r} is not a tcp://, ipc:// or inproc:// endpoint")
        if self.zmq_endpoint.startswith("tcp://"):
            # (ZeroMQ takes a port past 65535 modulo 65536: tcp://host:99999 bound 34463)
            host, colon, port = self.zmq_endpoint[len("tcp://"):].rpartition(":")
            if not host or not colon or not (port == "*" or (port.isdigit() and int(port) <= 65535)):
                raise ConfigError(f"zmq_endpoint: {self.zmq_endpoint!r} must be tcp://HOST:PORT with a port 0-65535 "
                                  f"(or *; 0 and * pick a free one)")

    def redacted(self) -> dict[str, Any]:
        """Every setting as a dict, the token replaced by "***" (for recordings' metadata and logs)."""
        settings = dataclasses.asdict(self)
        if settings["token"] is not None:
            settings["token"] = "***"
        return settings

    @property
    def effective_deadline_s(self) -> float:
        return 1.0 / self.output_rate_hz if self.deadline_s is None else self.deadline_s

    def engine_options(self) -> dict[str, Any]:
        """The settings the fusion engine takes (mocap_hub.engine.EngineConfig keyword arguments)."""
        return {
            "output_rate_hz": self.output_rate_hz,
            "deadline_s": self.effective_deadline_s,
            "calibration_method": self.calibration_method,
            "merge_mode": self.merge_mode,
            "flip_repair": self.flip_repair,
            "ray_bias_mm": self.ray_bias_mm,
            "smoothing": self.smoothing,
            "potential_references": self.potential_references,
            "calibration_path": self.calibration_path,
        }


def _check(value: object, ok: bool, name: str, want: str) -> None:
    if not ok:
        raise ConfigError(f"{name}: {value!r} is out of range; expected {want}")


FIELDS: dict[str, dataclasses.Field[Any]] = {f.name: f for f in dataclasses.fields(HubConfig)}
_HINTS = typing.get_type_hints(HubConfig)


def _coerce(name: str, value: object, where: str) -> object:
    """Convert a TOML or environment value to the setting's type; ConfigError naming the setting and source."""
    hint = _HINTS[name]
    optional = isinstance(hint, types.UnionType) and type(None) in typing.get_args(hint)
    base = next(a for a in typing.get_args(hint) if a is not type(None)) if optional else hint
    text = value if isinstance(value, str) else None
    try:
        if optional and (value is None or (text is not None and text.strip().lower() in ("", "none"))):
            return None
        if base is bool:
            if isinstance(value, bool):
                return value
            if text is not None and text.strip().lower() in ("1", "true", "yes", "on"):
                return True
            if text is not None and text.strip().lower() in ("0", "false", "no", "off"):
                return False
            raise ValueError("expected true or false")
        if base is int:
            if isinstance(value, bool) or not isinstance(value, int | str):
                raise ValueError("expected an integer")
            return int(value)
        if base is float:
            if isinstance(value, bool) or not isinstance(value, int | float | str):
                raise ValueError("expected a number")
            number = float(value)
            if not math.isfinite(number):
                raise ValueError("expected a finite number")
            return number
        if base is str:
            if not isinstance(value, str):
                raise ValueError("expected a string")
            return value
        if typing.get_origin(base) is tuple:
            items = value.split(",") if isinstance(value, str) else value
            if not isinstance(items, list | tuple) or not all(isinstance(i, str) for i in items):
                raise ValueError("expected a list of strings (comma-separated in the environment)")
            return tuple(i.strip() for i in items if i.strip())
    except ValueError as exc:
        raise ConfigError(f"{name} from {where}: {value!r}: {exc}") from None
    raise ConfigError(f"{name}: unsupported setting type {hint}")  # pragma: no cover - a programming error


def read_toml(path: str | Path) -> dict[str, object]:
    """The settings in a TOML file, checked against the known names."""
    try:
        with open(path, "rb") as file:
            data = tomllib.load(file)
    except OSError as exc:
        raise ConfigError(f"config file {path}: {exc.strerror or exc}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"config file {path}: {exc}") from None
    # Settings at the top level and under [hub] alike (a [hub] table once hid every top-level setting).
    table = dict(data)
    hub = table.pop("hub", {})
    if not isinstance(hub, dict):
        raise ConfigError(f"config file {path}: [hub] must be a table")
    twice = sorted(set(table) & set(hub))
    if twice:
        raise ConfigError(f"config file {path}: {twice} given both at the top level and under [hub]")
    table.update(hub)
    unknown = sorted(set(table) - set(FIELDS))
    if unknown:
        raise ConfigError(f"config file {path}: unknown settings {unknown}; known: {sorted(FIELDS)}")
    return {k: _coerce(k, v, f"config file {path}") for k, v in table.items()}


def read_env(environ: Mapping[str, str] | None = None) -> dict[str, object]:
    """The settings given as MOCAP_HUB_* environment variables (unknown MOCAP_HUB_ names are an error)."""
    environ = os.environ if environ is None else environ
    settings: dict[str, object] = {}
    for key, value in environ.items():
        if not key.startswith(ENV_PREFIX) or key == ENV_PREFIX + "CONFIG":
            continue
        name = key[len(ENV_PREFIX):].lower()
        if name not in FIELDS:
            raise ConfigError(f"environment {key}: unknown setting; known: {sorted(FIELDS)}")
        settings[name] = _coerce(name, value, f"environment {key}")
    return settings


def load_config(
    flags: Mapping[str, object] | None = None,
    config_path: str | Path | None = None,
    environ: Mapping[str, str] | None = None,
) -> HubConfig:
    """Build the HubConfig: flags (None values are "not given") over environment over TOML over defaults.

    config_path falls back to the MOCAP_HUB_CONFIG environment variable.
    """
    environ = os.environ if environ is None else environ
    settings: dict[str, object] = {}
    config_path = config_path or environ.get(ENV_PREFIX + "CONFIG") or None
    if config_path:
        settings.update(read_toml(config_path))
    settings.update(read_env(environ))
    for name, value in (flags or {}).items():
        if value is None:
            continue
        if name not in FIELDS:
            raise ConfigError(f"flag {name}: unknown setting")
        settings[name] = _coerce(name, value, "the command line") if isinstance(value, str) else value
    try:
        return HubConfig(**settings)  # type: ignore[arg-type]
    except TypeError as exc:  # pragma: no cover - names are checked above
        raise ConfigError(str(exc)) from None


def with_changes(config: HubConfig, **changes: object) -> HubConfig:
    """A copy of `config` with some settings changed, validated again."""
    return dataclasses.replace(config, **changes)  # type: ignore[arg-type]


__all__ = ["FIELDS", "HubConfig", "load_config", "read_env", "read_toml", "with_changes"]
