"""The node agent's settings: one frozen NodeConfig, each setting documented once, here, where it is defined.

Precedence, highest first: a command-line flag, a `MOCAP_NODE_<NAME>` environment variable, a key of the TOML
file given with `--config`, the default below. The CLI builds its `run` flags and their help from these same
fields, so `mocap-node run --help`, the environment names and the TOML keys can never disagree with this module.

TOML keys are the field names (`hub = "tcp://10.0.0.2:7600"`), at the top level or under a `[node]` table.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import socket
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from shared.errors import ConfigError
from shared.filters import ONE_EURO_BETA, ONE_EURO_MIN_CUTOFF_HZ

ENV_PREFIX = "MOCAP_NODE_"
log = logging.getLogger(__name__)

SMOOTHING_MODES = ("none", "average", "one_euro")
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")


def _parse_str(text: str) -> str:
    if not text.strip():
        raise ValueError("must not be empty")
    return text.strip()


def _parse_endpoint(text: str) -> str:
    """A ZeroMQ endpoint another process can reach: tcp://HOST:PORT (1-65535) or ipc://PATH."""
    value = _parse_str(text)
    if value.startswith("tcp://"):
        host, colon, port = value[len("tcp://"):].rpartition(":")
        if not colon or not port.isdigit() or not 1 <= int(port) <= 65535:
            raise ValueError(f"must name a port 1-65535, as tcp://HOST:PORT, got {value!r}")
        if host in ("", "*"):
            raise ValueError(f"must name the hub's host (a node connects; it does not bind), got {value!r}")
    elif not value.startswith("ipc://"):
        raise ValueError(f"must be tcp://HOST:PORT or ipc://PATH (the hub is another process), got {value!r}")
    return value


def _parse_positive_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value) or value <= 0:
        raise ValueError(f"must be a positive number, got {text!r}")
    return value


#: a rate limit below this is a typo (and 1e-300 Hz made a period of infinity)
MIN_RATE_HZ = 1.0


def _parse_optional_rate(text: str) -> float | None:
    if text.strip().lower() in ("", "none", "native"):
        return None
    value = _parse_positive_float(text)
    if not MIN_RATE_HZ <= value <= 120:
        raise ValueError(f"must be in [{MIN_RATE_HZ:g}, 120] Hz, got {text!r}")
    return value


def _float_in(low: float, high: float) -> Callable[[str], float]:
    """A parser of a finite number in [low, high]: the bounds keep a typo from a busy loop or a huge buffer."""

    def parse(text: str) -> float:
        value = float(text)
        if not (math.isfinite(value) and low <= value <= high):
            raise ValueError(f"must be in [{low:g}, {high:g}], got {text!r}")
        return value

    return parse


def _int_in(low: int, high: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        value = int(text)
        if not low <= value <= high:
            raise ValueError(f"must be an integer in [{low}, {high}], got {text!r}")
        return value

    return parse


def _parse_non_negative_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"must be a number >= 0, got {text!r}")
    return value


def _parse_optional_path(text: str) -> Path | None:
    return Path(text).expanduser() if text.strip() else None


def _parse_optional_str(text: str) -> str | None:
    return text.strip() or None


def _choice(options: tuple[str, ...], *, upper: bool = False) -> Callable[[str], str]:
    def parse(text: str) -> str:
        value = text.strip().upper() if upper else text.strip().lower()
        if value not in options:
            raise ValueError(f"must be one of {', '.join(options)}, got {text!r}")
        return value

    return parse


def _setting(default: Any, help: str, parse: Callable[[str], Any], metavar: str = "", **kwargs: Any) -> Any:
    return field(default=default, metadata={"help": help, "parse": parse, "metavar": metavar}, **kwargs)


@dataclass(frozen=True)
class NodeConfig:
    """Everything the node agent can be told. Build it with `load_config`, which validates every value."""

    source: str = _setting(
        "sim:arc3/1",
        "the skeleton source, e.g. sim:arc3/1?preset=typical&seed=7, replay:FILE, kinect_v1:0, azure:0 "
        "(`mocap-node sources` lists what this host can open)",
        _parse_str,
        "SPEC",
    )
    hub: str = _setting(
        "tcp://127.0.0.1:7600", "the hub's ZeroMQ ROUTER endpoint to connect to", _parse_endpoint, "ENDPOINT"
    )
    node_id: str = _setting(
        socket.gethostname(),
        "this host's name as the hub shows it (default: the host name)",
        _parse_str,
        "NAME",
    )
    sensor_id: str | None = _setting(
        None,
        "the sensor's id on the hub and the ZeroMQ identity (default: the id the source reports); "
        "unique per hub",
        _parse_optional_str,
        "ID",
    )
    rate_hz: float | None = _setting(
        None,
        "send at most this many frames per second, dropping the rest (default: the sensor's native rate); "
        "the hub may change it with set_rate",
        _parse_optional_rate,
        "HZ",
    )
    smoothing: str = _setting(
        "none",
        "per-joint smoothing before packing (section 4.2): none, average (the paper's joint average over "
        "the last smoothing_window frames) or one_euro; off by default because it adds lag the hub's "
        "time alignment cannot remove",
        _choice(SMOOTHING_MODES),
        "MODE",
    )
    smoothing_window: int = _setting(
        3, "frames the joint average spans (smoothing = average), 1-300", _int_in(1, 300), "N"
    )
    one_euro_min_cutoff_hz: float = _setting(
        ONE_EURO_MIN_CUTOFF_HZ,
        "One Euro filter (smoothing = one_euro): cutoff of a still joint, Hz (lower = smoother when still)",
        _parse_positive_float,
        "HZ",
    )
    one_euro_beta: float = _setting(
        ONE_EURO_BETA,
        "One Euro filter: cutoff increase per m/s of joint speed, Hz (higher = less lag when moving)",
        _parse_non_negative_float,
        "BETA",
    )
    send_queue: int = _setting(
        4,
        "frames waiting to be sent at most (1-10000); when full the oldest is dropped and counted, so the newest "
        "wins",
        _int_in(1, 10_000),
        "N",
    )
    sndhwm: int = _setting(
        8,
        "ZeroMQ send high-water mark in messages (1-100000); beyond it frames are dropped and counted",
        _int_in(1, 100_000),
        "N",
    )
    heartbeat_interval_s: float = _setting(
        1.0, "seconds between HEARTBEATs while the hub is connected (0.05-60)", _float_in(0.05, 60.0), "S"
    )
    hello_interval_s: float = _setting(
        1.0, "seconds between HELLOs while no hub has answered (0.05-60)", _float_in(0.05, 60.0), "S"
    )
    hub_timeout_s: float = _setting(
        3.0,
        "seconds of silence from the hub after which it counts as disconnected (1-3600; the hub pings every "
        "0.5 s)",
        _float_in(1.0, 3600.0),
        "S",
    )
    status_interval_s: float = _setting(
        10.0,
        "seconds between status lines in the log (frames read, sent, dropped, hub connected), 0.1-86400",
        _float_in(0.1, 86_400.0),
        "S",
    )
    shutdown_timeout_s: float = _setting(
        1.5,
        "seconds the clean stop (closing the source, sending BYE) may take, 0.1-60; the process then exits "
        "anyway",
        _float_in(0.1, 60.0),
        "S",
    )
    # A Path-typed field() like the others; ruff cannot see that _setting wraps dataclasses.field.
    curve_server_key: Path | None = _setting(  # noqa: RUF009
        None,
        "CURVE: the hub's public key file (zmq.auth certificate); with curve_secret_key, encrypts the link",
        _parse_optional_path,
        "FILE",
    )
    curve_secret_key: Path | None = _setting(  # noqa: RUF009
        None,
        "CURVE: this node's secret certificate file (zmq.auth, holding public and secret key)",
        _parse_optional_path,
        "FILE",
    )
    log_level: str = _setting("INFO", "log level on stderr", _choice(LOG_LEVELS, upper=True), "LEVEL")

    def __post_init__(self) -> None:
        if (self.curve_server_key is None) != (self.curve_secret_key is None):
            raise ConfigError("curve_server_key and curve_secret_key go together: give both or neither")

    def replace(self, **changes: Any) -> NodeConfig:
        return dataclasses.replace(self, **changes)


SETTINGS: tuple[dataclasses.Field[Any], ...] = tuple(dataclasses.fields(NodeConfig))
_BY_NAME = {f.name: f for f in SETTINGS}


def env_name(setting: str) -> str:
    """The environment variable for `setting`: MOCAP_NODE_ and the name in capitals."""
    return ENV_PREFIX + setting.upper()


def _coerce(name: str, value: Any, where: str) -> Any:
    spec = _BY_NAME.get(name)
    if spec is None:
        raise ConfigError(f"{where}: unknown setting {name!r}; known: {', '.join(_BY_NAME)}")
    # TOML gives typed values; flags and environment give text. Both go through the one parser per setting.
    text = value if isinstance(value, str) else str(value)
    if isinstance(value, bool):
        raise ConfigError(f"{where}: {name} must not be a boolean, got {value!r}")
    try:
        return spec.metadata["parse"](text)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{where}: {name}: {exc}") from None


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        with path.open("rb") as handle:
            table = tomllib.load(handle)
    except OSError as exc:
        raise ConfigError(f"config file {path}: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path}: {exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"config file {path}: not UTF-8 text, as TOML must be ({exc.reason} at byte {exc.start})") from None
    node = table.pop("node", None)
    if isinstance(node, dict):
        table = {**table, **node}
    elif node is not None:
        raise ConfigError(f"config file {path}: node must be a table ([node]) of settings, got {node!r}")
    return table


def load_config(
    flags: Mapping[str, Any] | None = None,
    env: Mapping[str, str] | None = None,
    config_file: Path | None = None,
) -> NodeConfig:
    """Merge the sources of settings, highest first: `flags` (only those given), `env`, `config_file`, defaults.

    flags: setting name -> value (text or typed), None values are ignored; env: the process environment by default.
    Raises ConfigError naming the setting and where its bad value came from.
    """
    env = os.environ if env is None else env
    flags = flags or {}
    given = {name for name, value in flags.items() if value is not None}
    values: dict[str, Any] = {}
    if config_file is not None:
        for name, value in _read_toml(config_file).items():
            if isinstance(value, dict | list):
                raise ConfigError(f"config file {config_file}: {name} must be a single value, got {value!r}")
            if name not in given:  # (a flag replaces it: a bad value here does not matter then)
                values[name] = _coerce(name, value, f"config file {config_file}")
    known_env = {env_name(name) for name in _BY_NAME} | {"MOCAP_NODE_CONFIG"}
    unknown_env = sorted(k for k in env if k.startswith(ENV_PREFIX) and k not in known_env)
    if unknown_env:  # a typo in a unit's env file would otherwise run with the default, unnoticed
        log.warning("unknown environment variables %s ignored; known: %s", unknown_env, sorted(known_env))
    for name in _BY_NAME:
        if env_name(name) in env and name not in given:
            values[name] = _coerce(name, env[env_name(name)], f"environment {env_name(name)}")
    for name in given:
        values[name] = _coerce(name, flags[name], f"flag --{name.replace('_', '-')}")
    return NodeConfig(**values)
