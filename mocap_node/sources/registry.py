"""Open a skeleton source from a spec string, and say which sources this host can use.

Specs (`mocap-node --source SPEC`):
- `sim:RIG/SENSOR?preset=typical&seed=7&scenario=turntable`: one sensor of the simulated room
  (mocap_node.sources.simulated.SimulatedSource.from_spec).
- `replay:FILE[#SENSOR]?pace=realtime|fast&loop=1&start_ns=T`: one sensor of a JSON Lines import file (`.jsonl`,
  `.jsonl.gz`); FILE may also be the name of a recording shipped with the node (`kinectmultitrack`), and an NTU
  `.skeleton` file is replayed as with `ntu:` and a hub recording (`.mcap`) as with `recording:`. start_ns: the
  host time at which the file's first frame plays (give several nodes replaying one file the same value so their
  frames stay paired).
- `ntu:FILE?pace=...&sensor=ID`: an NTU RGB+D `.skeleton` file (one camera).
- `recording:FILE[#SENSOR]?pace=realtime|fast&loop=1&start_ns=T`: one sensor of a hub recording (MCAP), its FRAME
  packets rebuilt on the uniform skeleton (mocap_node.sources.recording.RecordingReplaySource).
- `bridge:udp://HOST:PORT?sensor=ID&model=kinect_v1&topology=...&accept=ID&clock=arrival|sender` or
  `bridge:zmq+tcp://HOST:PORT?...` (PULL, bound) or `bridge:zmq+sub+tcp://HOST:PORT?...` (SUB, connected).
- `azure:INDEX?model=azure_kinect|orbbec_femto&depth_mode=nfov_unbinned&sensor=ID`.
- `kinect_v1:INDEX?bridge=udp://0.0.0.0:7700&sensor=ID&clock=arrival&tilt_poll_s=0.5`: tilt over this host's
  USB, skeletons from the bridge.

A spec that names a source this host cannot use raises SensorUnavailable saying what is missing; a malformed spec
raises ValueError naming the bad part.
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import parse_qsl

from mocap_node.sources.base import SkeletonSource
from shared.errors import SensorUnavailable

DATA_DIR = Path(__file__).resolve().parent.parent / "data"
#: recordings shipped with the node, by the name `replay:NAME` and `mocap-hub demo --replay NAME` accept
SHIPPED_REPLAYS: dict[str, Path] = {"kinectmultitrack": DATA_DIR / "kinectmultitrack.jsonl.gz"}
DEFAULT_KINECT_V1_BRIDGE = "udp://0.0.0.0:7700"


@dataclass(frozen=True)
class SourceAvailability:
    """Whether this host can use a kind of source, and in plain words what is there or missing."""

    name: str
    available: bool
    detail: str


def shipped_replay(name: str) -> Path:
    """The path of a recording shipped with the node; ValueError naming the known ones otherwise."""
    try:
        return SHIPPED_REPLAYS[name]
    except KeyError:
        raise ValueError(f"no shipped recording {name!r}; known: {', '.join(SHIPPED_REPLAYS)}") from None


def _split_spec(spec: str) -> tuple[str, str, dict[str, str], str | None]:
    """'kind:target#fragment?query' (or ...?query#fragment) -> (kind, target, options, fragment)."""
    kind, sep, rest = spec.partition(":")
    if not sep or not kind:
        raise ValueError(f"source spec {spec!r}: expected KIND:..., e.g. sim:arc3/1 or replay:FILE#SENSOR")
    query = fragment = None
    if "?" in rest:
        rest, query = rest.split("?", 1)
        if "#" in query:
            query, fragment = query.split("#", 1)
    if "#" in rest:
        rest, fragment = rest.split("#", 1)
    options = dict(parse_qsl(query or "", keep_blank_values=True, strict_parsing=False))
    return kind, rest, options, fragment


def _flag(options: dict[str, str], name: str, default: bool = False) -> bool:
    value = options.pop(name, None)
    if value is None:
        return default
    if value.lower() in ("1", "true", "yes", "on", ""):
        return True
    if value.lower() in ("0", "false", "no", "off"):
        return False
    raise ValueError(f"source option {name}={value!r}: expected 1/0, true/false, yes/no")


def _int(options: dict[str, str], name: str) -> int | None:
    value = options.pop(name, None)
    if value is None:
        return None
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"source option {name}={value!r}: expected an integer") from None


def _float(options: dict[str, str], name: str, default: str | None = None) -> float | None:
    value = options.pop(name, default)
    if value is None:
        return None
    try:
        number = float(value)
    except ValueError:
        raise ValueError(f"source option {name}={value!r}: expected a number") from None
    if not math.isfinite(number) or number <= 0:
        raise ValueError(f"source option {name}={value!r}: expected a positive number")
    return number


def _no_more(kind: str, options: dict[str, str]) -> None:
    if options:
        raise ValueError(f"source {kind}: unknown option(s) {', '.join(sorted(options))}")


def _index(kind: str, target: str) -> int:
    try:
        index = int(target or "0")
    except ValueError:
        raise ValueError(f"source {kind}:{target}: expected a device index, e.g. {kind}:0") from None
    if index < 0:
        raise ValueError(f"source {kind}:{target}: the device index must be >= 0")
    return index


def _open_sim(target: str, query: str) -> SkeletonSource:
    try:
        simulated = importlib.import_module("mocap_node.sources.simulated")
    except ImportError as exc:
        raise SensorUnavailable(f"the simulated source did not import: {exc}") from exc
    source: SkeletonSource = simulated.SimulatedSource.from_spec(target + (f"?{query}" if query else ""))
    return source


def _open_replay(target: str, options: dict[str, str], fragment: str | None) -> SkeletonSource:
    from mocap_node.sources.replay import JsonlReplaySource, NtuReplaySource

    path = shipped_replay(target) if target in SHIPPED_REPLAYS else Path(target)
    if path.suffix == ".mcap":
        return _open_recording(str(path), options, fragment, "replay")
    common = _replay_options(options)
    if path.suffix == ".skeleton":
        sensor = fragment or options.pop("sensor", None)
        _no_more("replay", options)
        return NtuReplaySource(path, sensor, **common)  # type: ignore[arg-type]
    sensor = fragment or options.pop("sensor", None)
    _no_more("replay", options)
    return JsonlReplaySource(path, sensor, **common)  # type: ignore[arg-type]


def _replay_options(options: dict[str, str]) -> dict[str, object]:
    return {
        "pace": options.pop("pace", "realtime"),
        "loop": _flag(options, "loop"),
        "start_ns": _int(options, "start_ns"),
    }


def _open_recording(target: str, options: dict[str, str], fragment: str | None, kind: str) -> SkeletonSource:
    try:
        recording = importlib.import_module("mocap_node.sources.recording")
    except ImportError as exc:  # the mcap package is missing
        raise SensorUnavailable(f"replay of hub recordings (MCAP) did not import: {exc}") from exc
    common = _replay_options(options)
    sensor = fragment or options.pop("sensor", None)
    _no_more(kind, options)
    source: SkeletonSource = recording.RecordingReplaySource(target, sensor, **common)
    return source


def _bridge_options(options: dict[str, str]) -> dict[str, object]:
    chosen: dict[str, object] = {}
    for name, key in (
        ("sensor", "sensor_id"),
        ("model", "model"),
        ("topology", "topology"),
        ("accept", "accept"),
    ):
        if name in options:
            chosen[key] = options.pop(name)
    if "clock" in options:
        chosen["clock"] = options.pop("clock")
    if "rate_hz" in options:
        chosen["rate_hz"] = _float(options, "rate_hz")
    return chosen


def _open_bridge(target: str, options: dict[str, str]) -> SkeletonSource:
    from mocap_node.sources.bridge import BridgeSource

    chosen = _bridge_options(options)
    _no_more("bridge", options)
    return BridgeSource(target, **chosen)  # type: ignore[arg-type]


def _open_azure(target: str, options: dict[str, str]) -> SkeletonSource:
    from mocap_node.sources.azure import AzureKinectSource

    index = _index("azure", target)
    chosen: dict[str, str] = {}
    for name, key in (("sensor", "sensor_id"), ("model", "model"), ("depth_mode", "depth_mode")):
        if name in options:
            chosen[key] = options.pop(name)
    _no_more("azure", options)
    return AzureKinectSource(index, **chosen)  # type: ignore[arg-type]


def _open_kinect_v1(target: str, options: dict[str, str]) -> SkeletonSource:
    from mocap_node.sources.bridge import BridgeSource
    from mocap_node.sources.kinect_v1 import KinectV1Motor, KinectV1Source

    index = _index("kinect_v1", target)
    url = options.pop("bridge", DEFAULT_KINECT_V1_BRIDGE)
    tilt_poll_s = _float(options, "tilt_poll_s", "0.5") or 0.5
    chosen = _bridge_options(options)
    chosen.setdefault("sensor_id", f"kinect_v1_{index}")
    chosen["model"] = "kinect_v1"
    _no_more("kinect_v1", options)
    motor = KinectV1Motor.open(index)  # first, so a missing device is reported before a port is taken
    try:
        bridge = BridgeSource(url, **chosen)  # type: ignore[arg-type]
    except BaseException:
        motor.close()
        raise
    return KinectV1Source(bridge, motor, tilt_poll_s=tilt_poll_s)


def open_source(spec: str) -> SkeletonSource:
    """The source a spec names (see the module docstring)."""
    kind, target, options, fragment = _split_spec(spec)
    if kind == "sim":
        _, _, query = spec.partition("?")
        return _open_sim(target, query)
    if kind == "replay":
        return _open_replay(target, options, fragment)
    if kind == "ntu":
        from mocap_node.sources.replay import NtuReplaySource

        sensor = fragment or options.pop("sensor", None)
        pace = options.pop("pace", "realtime")
        loop = _flag(options, "loop")
        start_ns = _int(options, "start_ns")
        _no_more("ntu", options)
        return NtuReplaySource(target, sensor, pace=pace, loop=loop, start_ns=start_ns)
    if kind == "recording":
        return _open_recording(target, options, fragment, "recording")
    if kind == "bridge":
        return _open_bridge(target, options)
    if kind == "azure":
        return _open_azure(target, options)
    if kind == "kinect_v1":
        return _open_kinect_v1(target, options)
    raise ValueError(f"source spec {spec!r}: unknown kind {kind!r}; known: {', '.join(KINDS)}")


KINDS = ("sim", "replay", "ntu", "recording", "bridge", "azure", "kinect_v1")


def _probe_sim() -> tuple[bool, str]:
    try:
        importlib.import_module("mocap_node.sources.simulated")
        from mocap_node.sim.rig import available_rigs
    except ImportError as exc:
        return False, f"the simulator did not import: {exc}"
    return True, f"built in: sim:arc3/1 (rigs {', '.join(available_rigs())}, or a rig TOML file)"


def _probe_recording() -> tuple[bool, str]:
    try:
        importlib.import_module("mocap_node.sources.recording")
    except ImportError as exc:
        return False, f"replay of hub recordings needs the mcap package (pip install mcap): {exc}"
    return True, "the hub's own recordings (.mcap): recording:FILE#SENSOR, one sensor's frames"


def _probe_azure() -> tuple[bool, str]:
    from mocap_node.sources import azure

    return azure.probe()


def _probe_kinect_v1() -> tuple[bool, str]:
    from mocap_node.sources import kinect_v1

    return kinect_v1.probe()


def available_sources() -> list[SourceAvailability]:
    """Every kind of source, whether this host can use it, and what is there or missing (`mocap-node sources`)."""
    shipped = ", ".join(f"replay:{name}" for name in SHIPPED_REPLAYS)
    probes: list[tuple[str, Callable[[], tuple[bool, str]]]] = [
        ("sim", _probe_sim),
        (
            "replay",
            lambda: (
                True,
                f"JSON Lines import files (.jsonl, .jsonl.gz), NTU .skeleton and hub recordings (.mcap);"
                f" shipped: {shipped}",
            ),
        ),
        ("ntu", lambda: (True, "NTU RGB+D .skeleton files, one per camera")),
        ("recording", _probe_recording),
        ("bridge", lambda: (True, "skeletons pushed as import-format JSON lines over UDP or ZeroMQ")),
        ("azure", _probe_azure),
        ("kinect_v1", _probe_kinect_v1),
    ]
    result = []
    for name, probe in probes:
        try:
            available, detail = probe()
        except Exception as exc:  # one broken probe must not hide the others
            available, detail = False, f"probe failed: {exc!r}"
        result.append(SourceAvailability(name, available, detail))
    return result
