"""The JSON Lines import format: sensor frames from any tracker, one JSON object per line (docs/import-format.md).

    {"type": "sensor", "sensor": "k2", "model": "kinect_v2", "topology": "kinect_v2", "rate_hz": 30}
    {"type": "frame", "sensor": "k2", "t_ns": 1700000000000000000,
     "bodies": [{"id": 0, "joints_m": [[x, y, z], ...], "states": [2, 2, 1, ...]}]}

A sensor line declares a sensor before its frames. Joints are in the sensor topology's order, in the sensor's camera
frame (Kinect convention: metres, +X to the sensor's left, +Y up, +Z out of the sensor); states are 0 unknown,
1 inferred, 2 tracked; a joint may be `null` when its state is 0. t_ns is the capture time on the sensor host's
clock, integer nanoseconds, strictly increasing per sensor. One file may hold several sensors. Keys this version
does not know are ignored, so later versions can add fields.

A corrupt line never stops the reading: it is reported as a CorruptLineError naming the file and the line (to an
`on_error` callback, or logged) and the next line is read. A line that is not UTF-8 is such a line too, and so is
damage that stops a gzipped file early (the lines before it are kept). The same parser reads single lines from a
live bridge (`JsonlParser.parse`). Files ending in `.gz` are read and written gzip-compressed. A UTF-8 byte-order
mark, as Windows tools write, is ignored at the start of any line (cat keeps those of concatenated files).
"""

from __future__ import annotations

import gzip
import json
import logging
import math
import re
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, TypeGuard, cast

import numpy as np
import numpy.typing as npt

from shared.errors import CorruptLineError, ReaderError
from shared.protocol import MAX_ID_BYTES
from shared.topology import TOPOLOGIES, JointStatus

logger = logging.getLogger(__name__)

#: Largest plausible coordinate, metres: anything farther is a unit mistake (millimetres), not a skeleton.
MAX_COORDINATE_M = 100.0


@dataclass(frozen=True)
class SensorRecord:
    """A `"type": "sensor"` line. tilt_deg: (pitch, roll); fov_deg: (horizontal, vertical);
    depth_range_m: (near, far); each optional."""

    sensor: str
    model: str
    topology: str
    rate_hz: float = 30.0
    tilt_deg: tuple[float, float] | None = None
    fov_deg: tuple[float, float] | None = None
    depth_range_m: tuple[float, float] | None = None

    @property
    def n_joints(self) -> int:
        return TOPOLOGIES[self.topology].n_joints


@dataclass(frozen=True, eq=False)
class BodyRecord:
    """One body of a frame. joints_m: (J, 3) float64, sensor frame, metres, NaN for null joints;
    states: (J,) int8 JointStatus values."""

    body_id: int
    joints_m: npt.NDArray[np.float64]
    states: npt.NDArray[np.int8]


@dataclass(frozen=True, eq=False)
class FrameRecord:
    """A `"type": "frame"` line: the bodies one sensor saw at t_ns (its host's clock, ns)."""

    sensor: str
    t_ns: int
    bodies: tuple[BodyRecord, ...] = ()
    tilt_deg: tuple[float, float] | None = None


Record = SensorRecord | FrameRecord


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not a number in JSON")


def _is_int(value: object) -> TypeGuard[int]:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: object) -> TypeGuard[int | float]:
    if not isinstance(value, int | float) or isinstance(value, bool):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:  # an integer of hundreds of digits, which JSON allows and no float holds
        return False


def _is_id_text(value: object) -> TypeGuard[str]:
    """Text the wire protocol takes as an id (shared.protocol._check_text): printable, hence valid UTF-8 (a lone
    surrogate such as "\\ud800" is valid JSON but neither), and at most MAX_ID_BYTES bytes."""
    return isinstance(value, str) and value.isprintable() and 0 < len(value.encode("utf-8")) <= MAX_ID_BYTES


class JsonlParser:
    """Parses lines of the import format one at a time, remembering the sensors declared so far and each sensor's
    last time, so frames can be checked against their sensor's topology and time order.

    `where` names the source in errors (a file name, "udp://127.0.0.1:9000").
    """

    def __init__(self, where: str) -> None:
        self.where = where
        self.sensors: dict[str, SensorRecord] = {}
        self._last_t_ns: dict[str, int] = {}

    def parse(self, text: str, line: int) -> Record | None:
        """The record on one line; None for a blank line. Raises CorruptLineError naming `where` and `line`."""
        if not text.strip():
            return None
        try:
            obj = json.loads(text, parse_constant=_reject_constant)
        except ValueError as exc:  # json.JSONDecodeError is a ValueError
            raise self._error(line, f"not valid JSON: {exc}") from None
        except RecursionError:  # json recurses once per level of nesting: [[[[...]]]] thousands deep
            raise self._error(line, "not valid JSON: nested too deeply") from None
        if not isinstance(obj, dict):
            raise self._error(line, f"expected a JSON object, got {type(obj).__name__}")
        kind = obj.get("type")
        if kind == "sensor":
            return self._sensor(obj, line)
        if kind == "frame":
            return self._frame(obj, line)
        raise self._error(line, f"unknown record type {kind!r}; expected 'sensor' or 'frame'")

    def _error(self, line: int, message: str) -> CorruptLineError:
        return CorruptLineError(self.where, line, message)

    def _pair(self, obj: dict[str, Any], key: str, line: int) -> tuple[float, float] | None:
        value = obj.get(key)
        if value is None:
            return None
        if not (isinstance(value, list) and len(value) == 2 and all(_is_number(v) for v in value)):
            raise self._error(line, f"{key} must be [number, number], got {value!r}")
        return (float(value[0]), float(value[1]))

    def _sensor(self, obj: dict[str, Any], line: int) -> SensorRecord:
        sensor, model, topology = obj.get("sensor"), obj.get("model"), obj.get("topology")
        # the ids go on the wire (HELLO) and into eval's JSON output, which both need printable UTF-8
        if not _is_id_text(sensor) or "/" in sensor:  # (a HELLO's sensor_id has no "/": a REST API path segment)
            raise self._error(
                line, f"sensor must be a non-empty string of printable text without '/', at most {MAX_ID_BYTES} "
                f"UTF-8 bytes, got {sensor!r}"
            )
        if not _is_id_text(model):
            raise self._error(
                line, f"model must be a non-empty string of printable text, at most {MAX_ID_BYTES} UTF-8 bytes, "
                f"got {model!r}"
            )
        if not isinstance(topology, str) or topology not in TOPOLOGIES:  # (a list or dict is not hashable)
            raise self._error(line, f"unknown topology {topology!r}; known: {', '.join(TOPOLOGIES)}")
        rate_hz = obj.get("rate_hz", 30.0)
        if not _is_number(rate_hz) or not 0 < rate_hz <= 1000:
            raise self._error(line, f"rate_hz must be a number in (0, 1000], got {rate_hz!r}")
        record = SensorRecord(
            sensor=sensor,
            model=model,
            topology=str(topology),
            rate_hz=float(rate_hz),
            tilt_deg=self._pair(obj, "tilt_deg", line),
            fov_deg=self._pair(obj, "fov_deg", line),
            depth_range_m=self._pair(obj, "depth_range_m", line),
        )
        known = self.sensors.get(sensor)
        if known is not None and known != record:
            raise self._error(line, f"sensor {sensor!r} declared again with other values (first: {known})")
        self.sensors[sensor] = record
        return record

    def _frame(self, obj: dict[str, Any], line: int) -> FrameRecord:
        sensor, t_ns, bodies = obj.get("sensor"), obj.get("t_ns"), obj.get("bodies", [])
        info = self.sensors.get(sensor) if isinstance(sensor, str) else None
        if info is None:
            raise self._error(line, f"frame for sensor {sensor!r}, which no earlier sensor line declares")
        if not _is_int(t_ns) or not 0 <= t_ns < 2**63:
            raise self._error(line, f"t_ns must be a non-negative integer (nanoseconds), got {t_ns!r}")
        last = self._last_t_ns.get(info.sensor)
        if last is not None and t_ns <= last:
            raise self._error(
                line, f"t_ns {t_ns} of sensor {info.sensor!r} is not after its previous frame's {last}"
            )
        if not isinstance(bodies, list):
            raise self._error(line, f"bodies must be a list, got {type(bodies).__name__}")
        records = tuple(self._body(b, i, info, line) for i, b in enumerate(bodies))
        ids = [b.body_id for b in records]
        if len(set(ids)) != len(ids):
            raise self._error(line, f"body ids repeat within one frame: {ids}")
        record = FrameRecord(info.sensor, int(t_ns), records, self._pair(obj, "tilt_deg", line))
        self._last_t_ns[info.sensor] = int(t_ns)  # only once the whole line is good
        return record

    def _body(self, obj: object, index: int, info: SensorRecord, line: int) -> BodyRecord:
        where = f"body {index}"
        if not isinstance(obj, dict):
            raise self._error(line, f"{where} must be an object")
        body_id = obj.get("id")
        if not _is_int(body_id) or not 0 <= body_id < 2**64:  # the wire protocol's body ids are uint64
            raise self._error(line, f"{where}: id must be a non-negative integer below 2**64, got {body_id!r}")
        joints, states = obj.get("joints_m"), obj.get("states")
        n = info.n_joints
        if not isinstance(joints, list) or len(joints) != n:
            got = len(joints) if isinstance(joints, list) else type(joints).__name__
            raise self._error(
                line, f"{where}: joints_m must list {n} joints for topology {info.topology}, got {got}"
            )
        if not isinstance(states, list) or len(states) != n:
            got = len(states) if isinstance(states, list) else type(states).__name__
            raise self._error(
                line, f"{where}: states must list {n} values for topology {info.topology}, got {got}"
            )
        if not all(_is_int(s) and 0 <= s <= 2 for s in states):
            raise self._error(line, f"{where}: states must be 0, 1 or 2, got {states!r}")
        state_array = np.array(states, dtype=np.int8)
        present = [j is not None for j in joints]
        if not all(p or s == JointStatus.UNKNOWN for p, s in zip(present, states, strict=True)):
            raise self._error(line, f"{where}: a joint may be null only when its state is 0")
        if not all(
            isinstance(j, list) and len(j) == 3 and all(_is_number(v) for v in j)
            for j in joints
            if j is not None
        ):
            raise self._error(line, f"{where}: each joint must be [x, y, z] of finite numbers or null")
        joint_array = np.full((n, 3), np.nan)
        if any(present):
            joint_array[np.array(present)] = np.array([j for j in joints if j is not None], dtype=np.float64)
        if np.nanmax(np.abs(joint_array), initial=0.0) > MAX_COORDINATE_M:
            raise self._error(
                line, f"{where}: a coordinate is beyond {MAX_COORDINATE_M:g} m; joints_m is in metres"
            )
        return BodyRecord(int(body_id), joint_array, state_array)


def _open_text(path: Path, mode: str) -> IO[str]:
    newline = None if mode == "r" else "\n"  # read any line ending, write \n
    # Reading, a byte that is not UTF-8 becomes a lone surrogate (U+DC80..U+DCFF), so read_lines can refuse
    # just its line rather than the whole file; writing stays strict.
    errors = "surrogateescape" if mode == "r" else "strict"
    if path.suffix == ".gz":
        return cast(IO[str], gzip.open(path, mode + "t", encoding="utf-8", errors=errors, newline=newline))
    return open(path, mode, encoding="utf-8", errors=errors, newline=newline)


#: what surrogateescape made of bytes that are not UTF-8; UTF-8 itself never decodes to a surrogate
_NOT_UTF8 = re.compile("[\udc80-\udcff]")


def _log_error(error: CorruptLineError) -> None:
    logger.warning("skipping a corrupt line: %s", error)


def read_lines(path: str | Path, on_error: Callable[[CorruptLineError], None]) -> Iterator[tuple[int, str]]:
    """The text lines of a JSON Lines file (`.gz`: gzipped) with their 1-based numbers, any byte-order mark removed.

    A line that is not UTF-8 is passed to on_error and skipped. Damage that stops the reading part way (a gzipped
    file cut short, a bad CRC, bytes after the end) ends the lines, those before it standing: it is passed to
    on_error as an error on the first line not read, so that it is counted and logged as the bad lines are. A file that cannot be opened, or gives not even one line (not gzip at all,
    say), raises ReaderError naming it.
    """
    number = 0
    try:
        with _open_text(Path(path), "r") as stream:
            for number, text in enumerate(stream, start=1):
                bad = _NOT_UTF8.search(text)
                if bad is not None:
                    message = f"not UTF-8 text: byte 0x{ord(bad.group()) - 0xDC00:02x} at character {bad.start() + 1}"
                    on_error(CorruptLineError(str(path), number, message))
                    continue
                yield number, text.removeprefix("\ufeff")
    except (OSError, EOFError, zlib.error) as exc:  # gzip.BadGzipFile is an OSError
        if number == 0:
            raise ReaderError(f"{path}: cannot read: {exc}") from exc
        why = "ends early" if isinstance(exc, EOFError) else "is damaged here"
        message = f"the file {why} ({exc}); read up to its last whole line, {number}"
        on_error(CorruptLineError(str(path), number + 1, message))  # (on_error logs it: not here as well)


def read_jsonl(
    path: str | Path, on_error: Callable[[CorruptLineError], None] | None = None
) -> Iterator[Record]:
    """The records of a JSON Lines import file, in file order, as SensorRecord and FrameRecord.

    A corrupt line is passed to on_error (logged as a warning when on_error is None) and skipped; reading goes on.
    A gzipped file cut short or damaged (a copy or a recording that did not finish) ends with its last whole line,
    the damage passed to on_error as well (read_lines). A file that cannot be read at all raises ReaderError.
    """
    report = on_error or _log_error
    parser = JsonlParser(str(path))
    for number, text in read_lines(path, report):
        try:
            record = parser.parse(text, number)
        except CorruptLineError as error:
            report(error)
            continue
        if record is not None:
            yield record


@dataclass(frozen=True, eq=False)
class JsonlContents:
    """A whole file: its sensors by id, its frames in file order, and the corrupt lines that were skipped."""

    sensors: dict[str, SensorRecord]
    frames: tuple[FrameRecord, ...]
    errors: tuple[CorruptLineError, ...]

    def frames_of(self, sensor: str) -> tuple[FrameRecord, ...]:
        return tuple(f for f in self.frames if f.sensor == sensor)


def load_jsonl(path: str | Path) -> JsonlContents:
    """Read a whole import file into memory, collecting corrupt lines instead of logging them."""
    errors: list[CorruptLineError] = []
    sensors: dict[str, SensorRecord] = {}
    frames: list[FrameRecord] = []
    for record in read_jsonl(path, on_error=errors.append):
        if isinstance(record, SensorRecord):
            sensors[record.sensor] = record
        else:
            frames.append(record)
    return JsonlContents(sensors, tuple(frames), tuple(errors))


# --- Writing ---------------------------------------------------------------------------------------------------------


def _joint_list(joints_m: npt.NDArray[np.float64], decimals: int | None) -> list[list[float] | None]:
    if decimals is not None:
        joints_m = np.round(joints_m, decimals)
    return [None if not np.isfinite(j).all() else [float(v) for v in j] for j in joints_m]


def record_to_json(record: Record, decimals: int | None = None) -> str:
    """One record as its line of the import format (no newline). NaN joints are written as null.

    decimals: round joint coordinates to this many decimals of a metre (5 keeps 0.01 mm and makes files about
    a third as large); None writes every float exactly, so reading gives back the same bits."""
    obj: dict[str, Any]
    if isinstance(record, SensorRecord):
        obj = {
            "type": "sensor",
            "sensor": record.sensor,
            "model": record.model,
            "topology": record.topology,
            "rate_hz": record.rate_hz,
        }
        for key in ("tilt_deg", "fov_deg", "depth_range_m"):
            value = getattr(record, key)
            if value is not None:
                obj[key] = list(value)
    else:
        obj = {"type": "frame", "sensor": record.sensor, "t_ns": int(record.t_ns)}
        if record.tilt_deg is not None:
            obj["tilt_deg"] = list(record.tilt_deg)
        obj["bodies"] = [
            {
                "id": int(b.body_id),
                "joints_m": _joint_list(np.asarray(b.joints_m, dtype=np.float64), decimals),
                "states": [int(s) for s in np.asarray(b.states)],
            }
            for b in record.bodies
        ]
    return json.dumps(obj, separators=(",", ":"), allow_nan=False)


class JsonlWriter:
    """Writes an import file line by line, checking every record with the reader's own rules (so what an exporter
    writes, the reader reads). Use as a context manager, or call close(). decimals: see record_to_json."""

    def __init__(self, path: str | Path, decimals: int | None = None) -> None:
        self.path = Path(path)
        self.decimals = decimals
        self._stream = _open_text(self.path, "w")
        self._parser = JsonlParser(str(path))
        self._line = 0

    def write(self, record: Record) -> None:
        text = record_to_json(record, self.decimals)
        self._line += 1
        self._parser.parse(text, self._line)  # raises CorruptLineError before anything bad is written
        self._stream.write(text + "\n")

    def write_sensor(
        self, sensor: str, model: str, topology: str, rate_hz: float = 30.0, **optional: Any
    ) -> None:
        self.write(SensorRecord(sensor, model, topology, rate_hz, **optional))

    def write_frame(
        self,
        sensor: str,
        t_ns: int,
        bodies: Iterable[tuple[int, npt.ArrayLike, npt.ArrayLike]] = (),
        tilt_deg: tuple[float, float] | None = None,
    ) -> None:
        """bodies: (body_id, joints_m (J, 3), states (J,)) for each body."""
        records = tuple(
            BodyRecord(int(i), np.asarray(j, dtype=np.float64), np.asarray(s, dtype=np.int8))
            for i, j, s in bodies
        )
        self.write(FrameRecord(sensor, int(t_ns), records, tilt_deg))

    def close(self) -> None:
        self._stream.close()

    def __enter__(self) -> JsonlWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def write_jsonl(path: str | Path, records: Iterable[Record], decimals: int | None = None) -> None:
    """Write records (sensors before their frames) to an import file."""
    with JsonlWriter(path, decimals) as writer:
        for record in records:
            writer.write(record)
