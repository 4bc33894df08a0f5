"""The JSON Lines import format, as the node's sources see it: records in, SensorInfo and SensorFrame out.

The format itself (its records, checks and error messages naming the file and line) belongs to
shared.readers.jsonl; this module adapts its records to the source contract (mocap_node.sources.base), for the
replay of files and for the bridge's datagrams, so both read the format the same way.
"""

from __future__ import annotations

import gzip
import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from mocap_node.sources.base import BodyObservation, SensorFrame, SensorInfo
from shared.errors import CorruptLineError
from shared.readers.jsonl import FrameRecord, JsonlParser, SensorRecord, read_jsonl, record_to_json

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


def open_text(path: Path) -> IO[str]:
    """A `.jsonl` or gzipped `.jsonl.gz` file as text."""
    if path.suffix == ".gz":
        return gzip.open(path, "rt", encoding="utf-8")
    return path.open(encoding="utf-8")


def _looks_like_frame(text: str) -> bool:
    # a cheap skip for list_sensors; a frame line written any other way is simply parsed
    return text.startswith(('{"type":"frame"', '{"type": "frame"'))


def list_sensors(path: str | Path) -> list[SensorDescription]:
    """The sensors a JSON Lines import file declares, in file order, with their extra keys. Bad lines are skipped
    (replaying the file reports them); ValueError, with the first refused line, if it declares none."""
    path = Path(path)
    parser = JsonlParser(str(path))
    found: dict[str, SensorDescription] = {}
    refused: list[CorruptLineError] = []
    with open_text(path) as lines:
        try:
            for number, text in enumerate(lines, start=1):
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
        except EOFError:  # a gzipped file cut short: the sensors declared before the cut (replaying it says more)
            pass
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
        except ValueError:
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
