"""The JSON Lines import format, as the node's sources see it: records in, SensorInfo and SensorFrame out.

The format itself (its records, checks and error messages naming the file and line) belongs to
shared.readers.jsonl; this module adapts its records to the source contract (mocap_node.sources.base), for the
replay of files and for the bridge's datagrams, so both read the format the same way.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mocap_node.sources.base import BodyObservation, SensorFrame, SensorInfo
from shared.errors import CorruptLineError
from shared.readers.jsonl import (
    FrameRecord,
    JsonlParser,
    SensorRecord,
    read_jsonl,
    read_lines,
    record_to_json,
)

log = logging.getLogger(__name__)

_WARN_FIRST = 10  # warn of the first few bad lines of a read, then of every 100th

#: keys of a sensor line that shared.readers.jsonl reads; any others are kept as SensorDescription.extra
_SENSOR_KEYS = frozenset(
    {"type", "sensor", "model", "topology", "rate_hz", "tilt_deg", "fov_deg", "depth_range_m"}
)


@dataclass(frozen=True)
class SensorDescription:
    """A sensor line: the sensor's description, and every other key it carried (e.g. a ground-truth matrix)."""

    info: SensorInfo
    extra: dict[str, Any] = field(default_factory=dict)


def sensor_info(record: SensorRecord) -> SensorInfo:
    """A jsonl sensor record as the SensorInfo a source reports."""
    return SensorInfo(
        sensor_id=record.sensor,
        model=record.model,
        topology=record.topology,
        rate_hz=record.rate_hz,
        fov_deg=record.fov_deg,
        depth_range_m=record.depth_range_m,
        tilt_deg=record.tilt_deg,
    )


def sensor_frame(record: FrameRecord) -> SensorFrame:
    """A jsonl frame record as a SensorFrame (t_capture_ns = the record's t_ns; NaN joints where null)."""
    bodies = tuple(
        BodyObservation(body_id=b.body_id, joints_m=b.joints_m, status=b.states) for b in record.bodies
    )
    return SensorFrame(
        sensor_id=record.sensor, t_capture_ns=record.t_ns, bodies=bodies, tilt_deg=record.tilt_deg
    )


class BadLines:
    """An on_error for shared.readers.jsonl: counts the corrupt lines of a read and logs them with file and line,
    the first 10 and then every 100th, so that a file of nothing but bad lines cannot flood the log and still
    none goes unnoticed. `who` starts each message ("eval")."""

    def __init__(self, who: str) -> None:
        self.who = who
        self.count = 0

    def __call__(self, error: CorruptLineError) -> None:
        self.count += 1
        if self.count <= _WARN_FIRST or self.count % 100 == 0:
            log.warning("%s: skipped a corrupt line (%d so far): %s", self.who, self.count, error)

    def log_total(self, where: str) -> None:
        """One warning with the total, when the rate limit left some lines unlogged."""
        if self.count > _WARN_FIRST:
            log.warning("%s: skipped %d corrupt lines in all in %s", self.who, self.count, where)


def _looks_like_frame(text: str) -> bool:
    # a cheap skip for list_sensors; a frame line written any other way is simply parsed
    return text.startswith(('{"type":"frame"', '{"type": "frame"'))


def list_sensors(path: str | Path) -> list[SensorDescription]:
    """The sensors a JSON Lines import file declares, in file order, with their extra keys. Bad lines and damage
    part way are skipped (replaying the file reports them); ValueError (ReaderError) naming the file if it cannot be
    read at all, or with the first refused line if it declares no sensor."""
    path = Path(path)
    parser = JsonlParser(str(path))
    found: dict[str, SensorDescription] = {}
    refused: list[CorruptLineError] = []
    for number, text in read_lines(path, refused.append):
        if _looks_like_frame(text):
            continue
        try:
            record = parser.parse(text, number)
        except CorruptLineError as error:
            refused.append(error)
            continue
        if isinstance(record, SensorRecord) and record.sensor not in found:
            extra = {k: v for k, v in json.loads(text).items() if k not in _SENSOR_KEYS}
            found[record.sensor] = SensorDescription(sensor_info(record), extra)
    if not found:
        reason = f"; the first refused line: {refused[0]}" if refused else ""
        raise ValueError(f"{path}: no valid sensor line (a sensor line declares each sensor first){reason}")
    return list(found.values())


class BridgeDecoder:
    """Decodes import-format text that arrives in pieces (bridge datagrams) into SensorFrames.

    A frame may carry any sensor id; unless a sensor line declared that id, it is read with `sensor`'s description
    (model, topology, rate), since trackers send frame lines and often no sensor line. Each payload is parsed afresh, so a tracker that restarts (its times starting over) is
    not locked out by the format's time-order check.
    """

    def __init__(self, sensor: SensorRecord) -> None:
        self._default = sensor
        self.sensors: dict[str, SensorRecord] = {sensor.sensor: sensor}

    def _declare(self, parser: JsonlParser, record: SensorRecord) -> None:
        parser.parse(record_to_json(record), 0)

    def decode(self, payload: bytes, origin: str) -> tuple[list[SensorFrame], list[CorruptLineError]]:
        """The frames of one payload (one or more lines), and the errors of its bad lines."""
        frames: list[SensorFrame] = []
        errors: list[CorruptLineError] = []
        try:
            text = payload.decode("utf-8")
        except UnicodeDecodeError as exc:
            return frames, [CorruptLineError(origin, 1, f"not UTF-8 text: {exc}")]
        parser = JsonlParser(origin)
        for known in self.sensors.values():
            self._declare(parser, known)
        for number, line in enumerate(text.splitlines(), start=1):
            self._declare_unknown(parser, line)
            try:
                record = parser.parse(line, number)
            except CorruptLineError as exc:
                errors.append(exc)
                continue
            if isinstance(record, SensorRecord):
                self.sensors.setdefault(record.sensor, record)
            elif isinstance(record, FrameRecord):
                frames.append(sensor_frame(record))
        return frames, errors

    def _declare_unknown(self, parser: JsonlParser, line: str) -> None:
        try:
            obj = json.loads(line)
        except (ValueError, RecursionError):  # (RecursionError: nested thousands deep)
            return  # the parser reports it
        sensor = obj.get("sensor") if isinstance(obj, dict) and obj.get("type") == "frame" else None
        if isinstance(sensor, str) and sensor and sensor not in parser.sensors:
            d = self._default
            self._declare(parser, SensorRecord(sensor, d.model, d.topology, d.rate_hz))


def frame_records(path: Path, on_error: Any) -> Iterator[FrameRecord]:
    """The frame records of a file, in file order (shared.readers.jsonl.read_jsonl; bad lines to on_error)."""
    for record in read_jsonl(path, on_error=on_error):
        if isinstance(record, FrameRecord):
            yield record
