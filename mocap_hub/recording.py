"""Recordings: the raw incoming sensor packets and the fused output in an MCAP file, and reading them back.

Layout (docs/api.md, "Recordings"):
- `/raw/<sensor_id>/<TYPE>`: every message a node sent, the wire body exactly as received (message encoding
  "mocap-wire"), log_time = the hub's receive time (monotonic ns).
- `/fused`: one schema-1.0 skeleton message per tick as JSON (with per-sensor skeletons), log_time = when the
  tick ran, publish_time = the tick's time t_tick_ns, sequence = the tick's seq.
- `/hub/events`: JSON lifecycle and control events (lost sensors, configuration and calibration changes, the
  state at the start of the recording), which an offline replay applies at the same point.
Messages are written in the order they happened, so file order is replay order.

Writing happens on a dedicated thread; chunks are closed and flushed at least every second, so a crash loses at
most about the last second. The reader reads chunk by chunk and stops cleanly at a truncated tail.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as dt
import json
import logging
import queue
import re
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from mocap_hub import __version__
from shared.errors import ConfigError, ReaderError

log = logging.getLogger(__name__)

#: the 8 bytes every MCAP file begins with (the MCAP specification's magic, version 0)
MCAP_MAGIC = b"\x89MCAP0\r\n"
RAW_PREFIX = "/raw/"
FUSED_TOPIC = "/fused"
EVENTS_TOPIC = "/hub/events"
RAW_ENCODING = "mocap-wire"
FLUSH_PERIOD_S = 1.0
CHUNK_SIZE_BYTES = 512 * 1024
SUFFIX = ".mcap"
#: recording ids are file stems: letters, digits, dot, dash, underscore (no path separators)
RECORDING_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,99}")  # fullmatch: "$" also matched before a final "\n"


@dataclass(frozen=True)
class RecordedMessage:
    """One message read back. kind: "packet" (identity and type set, data = wire body), "fused" or "event"."""

    kind: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: bytes
    sensor_id: str = ""
    type: bytes = b""

    def json(self) -> Any:
        return json.loads(self.data)


class Recorder:
    """Writes one MCAP file from a background thread. The write_* methods never block the caller."""

    def __init__(self, path: str | Path, metadata: dict[str, str] | None = None,
                 flush_period_s: float = FLUSH_PERIOD_S) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._queued = 0  # messages handed to the writer
        self._written = 0  # messages in chunks flushed to disk (the writer thread's count)
        self.started_wall_ns = time.time_ns()
        self._flush_period_s = flush_period_s
        self._queue: queue.SimpleQueue[tuple[str, int, int, int, bytes] | None] = queue.SimpleQueue()
        self._file: IO[bytes] = open(self.path, "xb")  # noqa: SIM115 - closed by the writer thread
        self._writer = Writer(self._file, chunk_size=CHUNK_SIZE_BYTES, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library=f"mocap-hub {__version__}")
        self._writer.add_metadata("mocap-hub", {
            "version": __version__,
            "started_wall_ns": str(self.started_wall_ns),
            "started_monotonic_ns": str(time.monotonic_ns()),
            **(metadata or {}),
        })
        # The header and metadata on disk at once: a hub killed in its first second leaves an MCAP file without
        # messages, not an empty file.
        self._file.flush()
        self._channels: dict[str, int] = {}
        self._error: BaseException | None = None
        #: set after every flush to disk (tests wait on it instead of on time)
        self.flushed = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"recorder {self.path.name}", daemon=True)
        self._thread.start()

    # --- called on the event loop ------------------------------------------------------------------------------
    def write_packet(self, t_hub_recv_ns: int, identity: bytes, kind: bytes, body: bytes) -> None:
        try:
            topic = f"{RAW_PREFIX}{identity.decode('utf-8')}/{kind.decode('ascii')}"
        except UnicodeDecodeError:
            return  # such a peer is rejected by ingest anyway
        self._put(topic, t_hub_recv_ns, t_hub_recv_ns, 0, body)

    def write_fused(self, t_ns: int, t_tick_ns: int, seq: int, message_json: bytes) -> None:
        self._put(FUSED_TOPIC, t_ns, t_tick_ns, seq, message_json)

    def write_event(self, t_ns: int, event: str, details: dict[str, Any]) -> None:
        self._put(EVENTS_TOPIC, t_ns, t_ns, 0, json.dumps({"event": event, **details}).encode())

    def write_event_json(self, t_ns: int, event_json: bytes) -> None:
        """An event already serialised (copying a recording)."""
        self._put(EVENTS_TOPIC, t_ns, t_ns, 0, event_json)

    def _put(self, topic: str, log_time_ns: int, publish_time_ns: int, sequence: int, data: bytes) -> None:
        if self._error is not None:
            return
        self._queued += 1
        self._queue.put((topic, log_time_ns, publish_time_ns, sequence, data))

    def close(self) -> None:
        """Finish the file (blocking: call through asyncio.to_thread from async code)."""
        self._queue.put(None)
        self._thread.join()

    @property
    def messages(self) -> int:
        """Messages recorded: handed to the writer, or once it has failed, those in the chunks it got to disk."""
        return self._written if self._error is not None else self._queued

    @property
    def error(self) -> BaseException | None:
        """Why the writer thread stopped early (disk full, file too large, permissions); None while it is fine."""
        return self._error

    @property
    def size_bytes(self) -> int:
        with contextlib.suppress(OSError):
            return self.path.stat().st_size
        return 0

    # --- the writer thread ---------------------------------------------------------------------------------------
    def _channel(self, topic: str) -> int:
        channel = self._channels.get(topic)
        if channel is None:
            encoding = RAW_ENCODING if topic.startswith(RAW_PREFIX) else "json"
            channel = self._channels[topic] = self._writer.register_channel(topic, encoding, schema_id=0)
        return channel

    def _run(self) -> None:
        # A chunk closes after flush_period_s of wall-clock time or of recorded time, whichever comes first, so
        # an offline replay writing faster than real time chunks the same way as the live hub.
        next_flush = time.monotonic() + self._flush_period_s
        period_ns = round(self._flush_period_s * 1e9)
        chunk_start_ns: int | None = None
        pending = 0  # messages added since the last chunk went to the file
        position = self._file.tell()
        try:
            while True:
                try:
                    item = self._queue.get(timeout=max(0.0, next_flush - time.monotonic()))
                except queue.Empty:
                    item = ()  # type: ignore[assignment]
                if item is None:
                    break
                recorded_span_due = False
                if item:
                    topic, log_time_ns, publish_time_ns, sequence, data = item
                    self._writer.add_message(self._channel(topic), log_time_ns, data, publish_time_ns, sequence)
                    pending += 1
                    now_at = self._file.tell()
                    if now_at != position:  # the writer closed a full chunk (this message its last)
                        position = now_at
                        self._written += pending
                        pending = 0
                    chunk_start_ns = log_time_ns if chunk_start_ns is None else chunk_start_ns
                    recorded_span_due = log_time_ns - chunk_start_ns >= period_ns
                if recorded_span_due or time.monotonic() >= next_flush:
                    chunk_start_ns = None
                    self._writer.flush()  # closes the open chunk: a crash now loses at most one period
                    self._file.flush()  # (out of Python's buffer too: a full disk shows here, on this chunk)
                    position = self._file.tell()
                    self._written += pending
                    pending = 0
                    self.flushed.set()
                    next_flush = time.monotonic() + self._flush_period_s
            self._writer.finish()
            self._written += pending
        except BaseException as exc:  # disk full, permissions: stop recording, keep the hub running
            self._error = exc
            log.error("recording %s failed: %s; it is readable up to its last flushed chunk", self.path, exc)
        finally:
            self._file.close()


class RecordingReader:
    """Reads a recording in file order; a truncated or damaged tail ends the messages instead of raising.

    A file that is not MCAP at all (another format) raises shared.errors.ReaderError on the first read; an empty
    one reads as a recording with no messages, `truncated` saying so."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.metadata: dict[str, dict[str, str]] = {}
        #: set once reading stopped at a damaged or truncated tail (the reason, for the log)
        self.truncated: str | None = None

    def messages(self) -> Iterator[RecordedMessage]:
        channels: dict[int, tuple[str, str, bytes]] = {}
        read = 0
        with open(self.path, "rb") as file:
            head = file.read(len(MCAP_MAGIC))
            if head != MCAP_MAGIC:
                if MCAP_MAGIC.startswith(head):  # empty, or cut inside the magic: a recording that never got going
                    self.truncated = f"{self.path}: empty ({len(head)} bytes): the recording stopped at its start"
                    log.info("recording ends early: %s", self.truncated)
                    return
                raise ReaderError(f"{self.path}: not an MCAP recording (it does not begin with MCAP's magic bytes)")
            file.seek(0)
            records = StreamReader(file, record_size_limit=1 << 30).records
            while True:
                try:
                    record = next(records)
                except StopIteration:
                    return
                except Exception as exc:  # a damaged tail may fail in any decoder
                    # A partial chunk never yields its messages; everything before it has been read.
                    self.truncated = (f"{self.path}: damaged or truncated at about byte {file.tell()}, after "
                                      f"{read} messages ({type(exc).__name__}: {exc})")
                    log.info("recording ends early: %s", self.truncated)
                    return
                if isinstance(record, Channel):
                    if record.topic.startswith(RAW_PREFIX):
                        sensor_id, _, kind = record.topic[len(RAW_PREFIX):].rpartition("/")
                        channels[record.id] = ("packet", sensor_id, kind.encode())
                    elif record.topic == FUSED_TOPIC:
                        channels[record.id] = ("fused", "", b"")
                    else:
                        channels[record.id] = ("event", "", b"")
                elif isinstance(record, Message):
                    kind_, sensor_id, type_ = channels.get(record.channel_id, ("event", "", b""))
                    yield RecordedMessage(kind_, record.log_time, record.publish_time, record.sequence,
                                          record.data, sensor_id, type_)
                    read += 1
                elif isinstance(record, Metadata):
                    self.metadata[record.name] = dict(record.metadata)


# --- the set of recordings a hub keeps ------------------------------------------------------------------------------
@dataclass
class RecordingInfo:
    id: str
    path: Path
    state: str  # "recording" | "finished"
    size_bytes: int
    started_wall_ns: int | None = None
    messages: int | None = None

    def as_dict(self) -> dict[str, Any]:
        info = dataclasses.asdict(self)
        info["path"] = str(self.path)
        return info


class RecordingManager:
    """Starts and stops the hub's recording in `directory`; at most one at a time."""

    def __init__(self, directory: str | Path, snapshot: Callable[[Recorder], None] | None = None,
                 metadata: dict[str, str] | None = None) -> None:
        self.directory = Path(directory)
        self.active: Recorder | None = None
        self.active_id: str | None = None
        self._snapshot = snapshot
        self._metadata = metadata or {}
        self._stopped: dict[str, tuple[int, int]] = {}  # recordings this hub stopped: (started_wall_ns, messages)

    def start(self, name: str | None = None) -> RecordingInfo:
        """Open a new recording; RuntimeError if one is running, ValueError for a bad name, FileExistsError."""
        if self.active is not None:
            raise RuntimeError(f"recording {self.active_id} is already running")
        if name is None:
            name = dt.datetime.now(dt.UTC).strftime("rec-%Y%m%dT%H%M%S.%fZ")
        if not RECORDING_ID.fullmatch(name) or name.endswith(SUFFIX):
            raise ValueError(f"recording name {name!r}: a letter or digit, then letters, digits, '.', '-', '_' "
                             f"(at most 100 in all; not ending in {SUFFIX})")
        recorder = Recorder(self.directory / f"{name}{SUFFIX}", metadata=self._metadata)
        self.active, self.active_id = recorder, name
        if self._snapshot is not None:
            self._snapshot(recorder)
        log.info("recording to %s", recorder.path)
        return self.info(name)

    def stop(self) -> tuple[Recorder, str]:
        """Detach the running recording (the caller closes it, off the event loop); RuntimeError if none."""
        if self.active is None or self.active_id is None:
            raise RuntimeError("no recording is running")
        recorder, name = self.active, self.active_id
        self.active = self.active_id = None
        self._stopped[name] = (recorder.started_wall_ns, recorder.messages)  # no more writes come once detached
        return recorder, name

    def path(self, recording_id: str) -> Path:
        """The file of a recording; KeyError if there is none of that id."""
        if not RECORDING_ID.fullmatch(recording_id):
            raise KeyError(recording_id)
        path = self.directory / f"{recording_id}{SUFFIX}"
        if not path.is_file():
            raise KeyError(recording_id)
        return path

    def info(self, recording_id: str) -> RecordingInfo:
        path = self.path(recording_id)
        if recording_id == self.active_id and self.active is not None:
            return RecordingInfo(recording_id, path, "recording", self.active.size_bytes,
                                 self.active.started_wall_ns, self.active.messages)
        stopped = self._stopped.get(recording_id)
        if stopped is not None:
            return RecordingInfo(recording_id, path, "finished", path.stat().st_size, *stopped)
        return RecordingInfo(recording_id, path, "finished", path.stat().st_size)  # made before this hub started

    def list(self) -> list[RecordingInfo]:
        if not self.directory.is_dir():
            return []
        ids = sorted(p.name[: -len(SUFFIX)] for p in self.directory.glob(f"*{SUFFIX}") if p.is_file())
        return [self.info(i) for i in ids if RECORDING_ID.fullmatch(i)]


# --- offline replay through the engine ---------------------------------------------------------------------------
#: engine settings the replay takes from the command line; the rest of a recording's events are applied as they were
REPLAY_SETTINGS = ("output_rate_hz", "deadline_s", "merge_mode", "calibration_method", "calibration_path",
                   "smoothing", "flip_repair", "ray_bias_mm", "potential_references")
EngineFactory = Callable[[dict[str, Any], Callable[[], int]], Any]


def _recorded_engine_options(metadata: dict[str, dict[str, str]]) -> dict[str, Any]:
    """The engine settings the hub had when it made the recording (defaults if the file does not say)."""
    from mocap_hub.config import FIELDS, HubConfig

    try:
        recorded = json.loads(metadata.get("mocap-hub", {}).get("config", "{}"))
    except json.JSONDecodeError:
        recorded = {}
    known: dict[str, Any] = {k: (tuple(v) if isinstance(v, list) else v) for k, v in recorded.items() if k in FIELDS}
    if "ray_bias_mm" not in known:
        # Made before the hub corrected the trackers' ray bias (or saying nothing): it fused without, and its
        # calibration snapshot was fitted to uncorrected views. (`fuse --ray-bias MM` replays with one.)
        known["ray_bias_mm"] = 0.0
    try:
        config = HubConfig(**known)
    except (TypeError, ValueError):  # a setting today's checks refuse (an older hub's range): drop it, keep the rest
        kept = {}
        for key, value in known.items():
            try:
                HubConfig(**{key: value})
            except (TypeError, ValueError) as exc:
                log.warning("replay: the recorded setting %s=%r is not used: %s", key, value, exc)
                continue
            kept[key] = value
        try:
            config = HubConfig(**kept)
        except (TypeError, ValueError):  # (only settings that are bad together are left)
            config = HubConfig()
    # Not the live hub's calibration file: a replay would load it and save its own results over it (a replay
    # starts from the recording's calibration snapshot; --calibration-path gives it a file of its own).
    return {**config.engine_options(), "calibration_path": None}


def replay(
    path: str | Path,
    options: dict[str, Any] | None = None,
    engine_factory: EngineFactory | None = None,
) -> Iterator[tuple[RecordedMessage, tuple[int, int, Any] | None]]:
    """Feed a recording's raw packets and events through a fresh engine, ticking where the hub ticked.

    options: engine settings that replace the recorded ones (REPLAY_SETTINGS); a new output_rate_hz ticks on a
    new grid instead of at the recorded tick times. Yields (message, None) for every packet and event, and
    (fused message, (seq, t_tick_ns, FusedTick)) for every tick (message None on a new grid).
    """
    from mocap_hub.ingest import Ingest
    from mocap_hub.service import engine_from_options

    options = dict(options or {})
    unknown = sorted(set(options) - set(REPLAY_SETTINGS))
    if unknown:
        raise ValueError(f"replay: settings {unknown} are not engine settings; known: {list(REPLAY_SETTINGS)}")
    factory = engine_factory or engine_from_options
    reader = RecordingReader(path)
    clock_ns = [0]

    def now_ns() -> int:
        return clock_ns[0]

    engine: Any = None
    ingest: Ingest | None = None
    if "output_rate_hz" in options:  # checked before the grid is made of it (and before the file is opened)
        from mocap_hub.engine import EngineConfig

        try:
            EngineConfig(output_rate_hz=options["output_rate_hz"])
        except (ValueError, TypeError) as exc:
            raise ConfigError(f"replay: {exc}") from None
    regrid_period_ns = round(1e9 / options["output_rate_hz"]) if "output_rate_hz" in options else None
    next_tick_ns: int | None = None
    seq = 0
    for message in reader.messages():
        if engine is None:
            engine_options = _recorded_engine_options(reader.metadata)
            engine_options.update(options)
            engine = factory(engine_options, now_ns)
            ingest = Ingest(engine, now_ns=now_ns)
        assert ingest is not None  # for mypy: set together with engine
        clock_ns[0] = message.log_time_ns
        if regrid_period_ns is not None:
            if next_tick_ns is None:
                next_tick_ns = message.log_time_ns + regrid_period_ns
            while next_tick_ns <= message.log_time_ns:
                clock_ns[0] = next_tick_ns
                seq += 1
                yield RecordedMessage("fused", next_tick_ns, next_tick_ns, seq, b""), (
                    seq, next_tick_ns, engine.tick(next_tick_ns))
                next_tick_ns += regrid_period_ns
            clock_ns[0] = message.log_time_ns
        if message.kind == "packet":
            ingest.handle(message.sensor_id.encode(), message.type, message.data, message.log_time_ns)
        elif message.kind == "event":
            _apply_event(engine, ingest, message.json(), set(options))
        elif message.kind == "fused" and regrid_period_ns is None:
            yield message, (message.sequence, message.publish_time_ns, engine.tick(message.publish_time_ns))
            continue
        yield message, None
    if reader.truncated:
        log.warning("replay of %s stopped at a damaged tail: %s", path, reader.truncated)


def _apply_event(engine: Any, ingest: Any, event: dict[str, Any], overridden: set[str]) -> None:
    """Re-apply a recorded lifecycle or control event, unless the replay's own options override it."""
    kind = event.get("event")
    sensor_id = event.get("sensor_id")
    if kind == "lost" and sensor_id in ingest.sensors:
        ingest.sensors[sensor_id].state = "lost"
        engine.mark_lost(sensor_id)
    elif kind == "configure":
        changes = {k: v for k, v in event.get("changes", {}).items() if k not in overridden}
        if changes:
            try:
                engine.configure(**changes)
            except (TypeError, ValueError) as exc:  # (an older hub took values today's engine refuses)
                log.warning("replay: a recorded settings change %s is not applied: %s", changes, exc)
    elif kind == "set_potential_references" and "potential_references" not in overridden:
        engine.set_potential_references(tuple(event.get("sensor_ids", ())))
    elif kind == "reset_calibration":
        engine.reset_calibration(sensor_id)
    elif kind == "set_calibration":
        engine.set_calibration(sensor_id, np.asarray(event["world_from_sensor"], dtype=np.float64))
    elif kind == "snapshot":
        settings = event.get("settings", {})
        live = ("merge_mode", "calibration_method", "smoothing", "flip_repair", "output_rate_hz")
        changes = {k: settings[k] for k in live
                   if k in settings and k not in overridden and getattr(engine.config, k, None) != settings[k]}
        if changes:
            engine.configure(**changes)
        references = tuple(settings.get("potential_references", ()))
        if "potential_references" not in overridden and references != tuple(engine.config.potential_references):
            engine.set_potential_references(references)
        document = event.get("calibration_document")
        if document is not None and hasattr(engine, "restore_calibration"):
            # The calibration as the live hub held it: loaded poses re-estimated from the data, the anchor held,
            # sensors not yet joined included (a recording started with the hub); poses set by hand stay set.
            engine.restore_calibration(document)
            for calibration in event.get("calibration", ()):
                if calibration.get("method") == "manual" and calibration.get("world_from_sensor") is not None:
                    engine.set_calibration(calibration["sensor_id"],
                                           np.asarray(calibration["world_from_sensor"], dtype=np.float64))
            return
        for calibration in event.get("calibration", ()):  # (recordings made before calibration_document)
            if calibration.get("state") == "locked" and calibration["sensor_id"] in ingest.sensors:
                matrix = np.asarray(calibration["world_from_sensor"], dtype=np.float64)
                engine.set_calibration(calibration["sensor_id"], matrix)


def fuse_recording(
    path: str | Path,
    options: dict[str, Any] | None = None,
    *,
    out: str | Path | None = None,
    json_lines: IO[str] | None = None,
    engine_factory: EngineFactory | None = None,
) -> int:
    """`mocap-hub fuse`: replay `path`; write a new recording to `out` and/or JSON lines; returns the tick count."""
    from mocap_hub.ws import encode_json, tick_message

    recorder = None
    if out is not None:
        recorder = Recorder(out, metadata={"fused_from": str(path), "options": json.dumps(options or {}, default=list)})
    ticks = 0
    try:
        for message, fused in replay(path, options, engine_factory):
            if fused is None:
                if recorder is not None:
                    if message.kind == "packet":
                        recorder.write_packet(message.log_time_ns, message.sensor_id.encode(), message.type,
                                              message.data)
                    else:
                        recorder.write_event_json(message.log_time_ns, message.data)
                continue
            seq, t_tick_ns, tick = fused
            ticks += 1
            text = encode_json(tick_message(tick, seq, with_skeletons=True)).decode()  # as the live hub writes it
            if recorder is not None:
                recorder.write_fused(message.log_time_ns, t_tick_ns, seq, text.encode())
            if json_lines is not None:
                json_lines.write(text + "\n")
    finally:
        if recorder is not None:
            recorder.close()
    return ticks


# --- export -----------------------------------------------------------------------------------------------------
def export_jsonl(path: str | Path, out: str | Path) -> int:
    """Write the recorded sensor frames in the JSON Lines import format; returns the number of frames written.

    Each FRAME is rebuilt on the uniform skeleton (shared.packets.rebuild_body) in its sensor's own frame, with
    the bone lengths it carried (the last measured ones, or defaults, where it carried none); t_ns is the node's
    capture time. Rejected or undecodable packets are skipped.
    """
    from mocap_hub.ws import nan_to_none
    from shared import protocol
    from shared.errors import ProtocolError
    from shared.kinematics import default_bone_lengths
    from shared.packets import rebuild_body

    reader = RecordingReader(path)
    bone_lengths: dict[tuple[str, int], np.ndarray] = {}
    announced: set[str] = set()
    frames = 0
    with open(out, "w", encoding="utf-8") as file:
        for message in reader.messages():
            if message.kind != "packet" or message.type not in (b"HELLO", b"FRAME"):
                continue
            try:
                decoded = protocol.decode([message.type, message.data])
            except ProtocolError:
                continue
            if isinstance(decoded, protocol.Hello):
                if decoded.sensor_id not in announced:
                    announced.add(decoded.sensor_id)
                    line: dict[str, Any] = {"type": "sensor", "sensor": decoded.sensor_id,
                                            "model": decoded.sensor_model, "topology": "uniform",
                                            "rate_hz": decoded.rate_hz}
                    for name in ("tilt_deg", "fov_deg", "depth_range_m"):  # what the viewer and levelling use
                        value = getattr(decoded, name, None)
                        if value is not None:
                            line[name] = [float(v) for v in value]
                    file.write(json.dumps(line) + "\n")
                continue
            if not isinstance(decoded, protocol.Frame) or decoded.sensor_id not in announced:
                continue
            bodies = []
            for body in decoded.bodies:
                key = (decoded.sensor_id, body.body_id)
                lengths = bone_lengths.get(key, default_bone_lengths())
                measured = np.isfinite(body.bone_length_m)
                lengths = np.where(measured, body.bone_length_m, lengths)
                bone_lengths[key] = lengths
                joints_m, status = rebuild_body(body, lengths)
                # The format's unknown joint is null, not [null, null, null] (which its reader refuses).
                rows = nan_to_none(joints_m, 5)
                finite = np.isfinite(joints_m)
                known = (finite[:, 0] & finite[:, 1] & finite[:, 2]).tolist()
                bodies.append({"id": int(body.body_id),
                               "joints_m": [row if ok else None for row, ok in zip(rows, known, strict=True)],
                               "states": np.asarray(status, dtype=np.int64).tolist()})
            frame: dict[str, Any] = {"type": "frame", "sensor": decoded.sensor_id, "t_ns": decoded.t_capture_ns,
                                     "bodies": bodies}
            if decoded.tilt_deg is not None:
                frame["tilt_deg"] = [float(v) for v in decoded.tilt_deg]
            file.write(json.dumps(frame) + "\n")
            frames += 1
    return frames
