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
most about the last second. The reader reads chunk by chunk, checking each chunk's CRC; it skips a damaged record or
chunk and reads on, stops cleanly at a truncated tail, and reports what it lost (RecordingReader.truncated).
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as dt
import io
import json
import logging
import mmap
import os
import queue
import re
import struct
import threading
import time
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.stream_reader import CRCValidationError, get_chunk_data_stream
from mcap.writer import CompressionType, Writer

from mocap_hub import __version__
from shared import protocol
from shared.errors import CalibrationError, ConfigError, ProtocolError, ReaderError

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

    def json(self) -> dict[str, Any]:
        """The message's JSON object (events, fused messages); ValueError saying what it is instead."""
        return json_object(self.data)


def json_object(data: bytes) -> dict[str, Any]:
    """A recorded message's JSON object; ValueError saying what it is instead (a damaged or foreign file's may be
    anything)."""
    try:
        value = json.loads(data)
    except (ValueError, RecursionError) as exc:  # (bad UTF-8 and bad JSON are both ValueErrors)
        raise ValueError(f"not JSON ({exc})") from None
    if not isinstance(value, dict):
        raise ValueError(f"not a JSON object: {data[:40]!r}")
    return value


class Recorder:
    """Writes one MCAP file from a background thread. The write_* methods never block the caller."""

    def __init__(self, path: str | Path, metadata: dict[str, str] | None = None,
                 flush_period_s: float = FLUSH_PERIOD_S) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._queued = 0  # messages handed to the writer
        self._written = 0  # once the writer has failed: the messages in the chunks wholly on disk
        self.started_wall_ns = time.time_ns()
        self._flush_period_s = flush_period_s
        self._queue: queue.SimpleQueue[tuple[str, int, int, int, bytes] | None] = queue.SimpleQueue()
        self._file: IO[bytes] = open(self.path, "xb")  # noqa: SIM115 - closed by the writer thread
        self._chunks = _ChunkLedger(self._file)
        self._writer = Writer(self._chunks, chunk_size=CHUNK_SIZE_BYTES,  # type: ignore[arg-type]
                              compression=CompressionType.ZSTD)
        self._writer.start(profile="", library=f"mocap-hub {__version__}")
        self._writer.add_metadata("mocap-hub", with_metadata_crc({
            "version": __version__,
            "started_wall_ns": str(self.started_wall_ns),
            "started_monotonic_ns": str(time.monotonic_ns()),
            **(metadata or {}),
        }))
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
                    self._chunks.added += 1  # (before: a chunk the writer closes here holds this message)
                    self._writer.add_message(self._channel(topic), log_time_ns, data, publish_time_ns, sequence)
                    chunk_start_ns = log_time_ns if chunk_start_ns is None else chunk_start_ns
                    recorded_span_due = log_time_ns - chunk_start_ns >= period_ns
                if recorded_span_due or time.monotonic() >= next_flush:
                    chunk_start_ns = None
                    self._writer.flush()  # closes the open chunk: a crash now loses at most one period
                    self.flushed.set()
                    next_flush = time.monotonic() + self._flush_period_s
            self._writer.finish()
        except BaseException as exc:  # disk full, permissions: stop recording, keep the hub running
            # A failed write can leave a chunk on disk whose message index did not follow (the reader reads it)
            # or half a chunk (it does not): the count is what the file holds, from the size the disk took.
            with contextlib.suppress(OSError):
                self._written = self._chunks.messages_within(os.fstat(self._file.fileno()).st_size)
            self._error = exc
            log.error("recording %s failed: %s; it is readable up to its last whole chunk (%d messages)",
                      self.path, exc, self._written)
        finally:
            with contextlib.suppress(OSError):  # (a close that flushes into the full disk again)
                self._file.close()


class _ChunkLedger:
    """The stream the MCAP writer writes to: the file, noting where each chunk record ends and how many
    messages the recording holds up to it, so a failed write can say which messages reached the disk. Each
    write the writer makes holds whole records, and a chunk record is written on its own."""

    def __init__(self, file: IO[bytes]) -> None:
        self._file = file
        #: messages handed to the writer so far (the recorder counts them)
        self.added = 0
        self._ends: list[tuple[int, int]] = []  # (file offset the chunk record ends at, messages up to it)

    def write(self, data: bytes) -> int:
        if data[:1] == _CHUNK_OPCODE:
            self._ends.append((self._file.tell() + len(data), self.added))
        return self._file.write(data)

    def tell(self) -> int:
        return self._file.tell()

    def flush(self) -> None:
        self._file.flush()  # (out of Python's buffer too: a full disk shows here, on this chunk)

    def messages_within(self, size: int) -> int:
        """Messages in the chunks wholly inside the file's first `size` bytes."""
        return max((messages for end, messages in self._ends if end <= size), default=0)


_CHUNK_OPCODE = bytes([Opcode.CHUNK])


class RecordingReader:
    """Reads a recording in file order. Damage does not raise: a damaged record or chunk is skipped and reading
    goes on at the next record that reads intact; a truncated or damaged tail ends the messages.

    A file that is not MCAP at all (another format) raises shared.errors.ReaderError on the first read; an empty
    one reads as a recording with no messages, `truncated` saying so."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.metadata: dict[str, dict[str, str]] = {}
        #: set once a read found the file not whole (for the log): what damage was skipped, how many messages
        #: that lost, and whether reading stopped at a damaged or truncated tail
        self.truncated: str | None = None
        #: damaged stretches skipped in the middle of the file (a record or chunk, or bytes no record starts in)
        self.skipped_records = 0
        #: messages known to be lost to them (a skipped chunk's message index, the summary's count), plus messages
        #: on channels the file never declares; a lower bound when the file has no intact summary
        self.skipped_messages = 0
        self._warned = False

    def sensor_ids(self) -> set[str]:
        """The sensors whose packets the recording holds: from a finished file's summary (its channels, each
        declared at its first message), else by reading every message."""
        with open(self.path, "rb") as file:
            if file.read(len(MCAP_MAGIC)) == MCAP_MAGIC:
                with mmap.mmap(file.fileno(), 0, access=mmap.ACCESS_READ) as data:
                    declared, _ = _summary(data, len(data))
                if declared:
                    return {sensor for kind, sensor, _ in map(_channel_kind, declared.values()) if kind == "packet"}
        return {m.sensor_id for m in self.messages() if m.kind == "packet"}

    def messages(self) -> Iterator[RecordedMessage]:
        self.truncated = None
        self.skipped_records = self.skipped_messages = 0
        with open(self.path, "rb") as file:
            head = file.read(len(MCAP_MAGIC))
            if head != MCAP_MAGIC:
                if MCAP_MAGIC.startswith(head):  # empty, or cut inside the magic: a recording that never got going
                    self.truncated = f"{self.path}: empty ({len(head)} bytes): the recording stopped at its start"
                    log.info("recording ends early: %s", self.truncated)
                    return
                raise ReaderError(f"{self.path}: not an MCAP recording (it does not begin with MCAP's magic bytes)")
            with mmap.mmap(file.fileno(), 0, access=mmap.ACCESS_READ) as data:
                yield from self._messages(data)

    def _messages(self, data: mmap.mmap) -> Iterator[RecordedMessage]:
        end = len(data)
        # Channels are declared in the chunk that first uses them; a finished file lists them all again in its
        # summary, so the messages of a channel whose chunk was damaged can still be placed.
        declared, message_count = _summary(data, end)
        channels: dict[int, tuple[str, str, bytes]] = {}
        read = undeclared = in_skipped_chunk = placed = 0
        counting_index = False  # message index records that follow a skipped chunk count its messages
        damage: list[str] = []
        tail = None
        position = len(MCAP_MAGIC)
        while True:
            if position >= end:
                tail = f"the file ends at byte {end} without MCAP's footer"
                break
            try:
                records, after = _parse_record(data, position, end)
            except _Damaged as exc:
                resume = _resume_after(data, position, end, exc)
                if resume is None:
                    tail = str(exc)
                    break
                damage.append(f"bytes {position}-{resume}: {exc}")
                if len(damage) <= _DAMAGE_WARNINGS and not self._warned:  # (once per reader: exports read twice)
                    log.warning("%s: skipping damaged bytes %d-%d (%s)%s", self.path, position, resume, exc,
                                "; further damage is not logged" if len(damage) == _DAMAGE_WARNINGS else "")
                counting_index = exc.opcode == Opcode.CHUNK and resume == exc.after
                position = resume
                continue
            if not (counting_index and records and isinstance(records[0], MessageIndex)):
                counting_index = False
            position = after
            if records and isinstance(records[0], Footer):
                break  # (what follows is the closing magic)
            for record in records:
                if isinstance(record, Channel):
                    channels.setdefault(record.id, _channel_kind(record))
                elif isinstance(record, Message):
                    channel = channels.get(record.channel_id)
                    if channel is None and record.channel_id in declared:
                        channel = channels[record.channel_id] = _channel_kind(declared[record.channel_id])
                    if channel is None:
                        # Its declaration lost with a damaged chunk (and no summary): placed by what it holds,
                        # if that says it unambiguously; the channel then keeps that placing.
                        channel = _channel_from_contents(record.data)
                        if channel is None:
                            undeclared += 1
                            continue
                        channels[record.channel_id] = channel
                        placed += 1
                    kind, sensor_id, type_ = channel
                    if kind:  # (a channel of a topic this reader does not know is left out, not damage)
                        yield RecordedMessage(kind, record.log_time, record.publish_time, record.sequence,
                                              record.data, sensor_id, type_)
                    read += 1
                elif isinstance(record, Metadata):
                    entries = dict(record.metadata)
                    if METADATA_CRC_KEY in entries and entries[METADATA_CRC_KEY] != _metadata_crc(entries):
                        # (MCAP gives metadata no CRC of its own: a flipped bit in the recorded settings would
                        # replay with other settings, unseen)
                        damage.append(f"metadata {record.name!r}: its {METADATA_CRC_KEY} does not match")
                        if not self._warned:
                            log.warning("%s: the metadata record %r is damaged (its CRC does not match); ignored, "
                                        "a replay takes the default settings", self.path, record.name)
                        continue
                    entries.pop(METADATA_CRC_KEY, None)
                    self.metadata[record.name] = entries
                elif isinstance(record, MessageIndex) and counting_index:
                    in_skipped_chunk += len(record.records)
        self.skipped_records = len(damage)
        lost = in_skipped_chunk + undeclared
        if message_count is not None and tail is None:  # the whole file read: its own count says what is missing
            lost = max(lost, message_count - read)
        self.skipped_messages = lost
        self._warned = self._warned or bool(damage)
        parts = []
        if damage:
            more = f"; and {len(damage) - 3} more" if len(damage) > 3 else ""
            parts.append(f"{len(damage)} damaged stretch{'es' if len(damage) > 1 else ''} skipped "
                         f"({'; '.join(damage[:3])}{more})")
        if lost:
            parts.append(f"{'at least ' if message_count is None or tail else ''}{lost} messages lost"
                         + (f" ({undeclared} of them on channels the file never declares)" if undeclared else ""))
        if placed:
            parts.append(f"{placed} channel{'s' if placed > 1 else ''} the file never declares placed by "
                         "their messages' contents")
        if tail is not None:
            parts.append(f"damaged or truncated at about byte {position}, after {read} messages ({tail})")
        if parts:
            self.truncated = f"{self.path}: " + ", ".join(parts)
            log.info("recording is not whole: %s", self.truncated)


#: the metadata entry the hub's recordings carry their metadata's CRC-32 in (MCAP's metadata records have none);
#: a recording without it (written before it) is read as it is
METADATA_CRC_KEY = "crc32"


def _metadata_crc(entries: dict[str, str]) -> str:
    """The CRC-32 (8 hex digits) of a metadata map without its METADATA_CRC_KEY entry, over its sorted entries."""
    canonical = json.dumps(sorted((k, v) for k, v in entries.items() if k != METADATA_CRC_KEY), separators=(",", ":"))
    return f"{zlib.crc32(canonical.encode()):08x}"


def with_metadata_crc(entries: dict[str, str]) -> dict[str, str]:
    """entries with their CRC added (METADATA_CRC_KEY), as the hub writes a recording's metadata."""
    return {**entries, METADATA_CRC_KEY: _metadata_crc(entries)}


#: the largest record the reader takes (a larger length is damage, not a record to allocate)
RECORD_SIZE_LIMIT = 1 << 30
#: how many damaged stretches of one file are logged one by one
_DAMAGE_WARNINGS = 10
_RECORD_CLASSES: dict[int, Any] = {
    Opcode.HEADER: Header, Opcode.FOOTER: Footer, Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel,
    Opcode.MESSAGE: Message, Opcode.CHUNK: Chunk, Opcode.MESSAGE_INDEX: MessageIndex,
    Opcode.CHUNK_INDEX: ChunkIndex, Opcode.ATTACHMENT: Attachment, Opcode.ATTACHMENT_INDEX: AttachmentIndex,
    Opcode.STATISTICS: Statistics, Opcode.METADATA: Metadata, Opcode.METADATA_INDEX: MetadataIndex,
    Opcode.SUMMARY_OFFSET: SummaryOffset, Opcode.DATA_END: DataEnd,
}
_RECORD_NAMES = {int(op): op.name.lower().replace("_", " ") + " record" for op in Opcode}
_IN_CHUNK = frozenset({Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE})
#: where a record may start: a known opcode, then a length below 4 GiB (little-endian: its top 4 bytes zero)
_RECORD_START = re.compile(rb"[\x01-\x0f].{4}\x00{4}", re.DOTALL)
_FOOTER_SIZE = 1 + 8 + 8 + 8 + 4
#: the exceptions bad bytes raise in mcap's record parsers and the chunk decompressors (zstandard's ZstdError;
#: lz4's RuntimeError); anything else (an AttributeError from an mcap release that changed, a bug here) is not
#: damage and goes up, rather than reading every chunk as damaged
_BAD_BYTES = (struct.error, ValueError, EOFError, IndexError, OverflowError, McapError, zstandard.ZstdError,
              RuntimeError)  # fmt: skip


#: the packets nodes send the hub (what a recording's raw channels hold)
_NODE_MESSAGES = (protocol.MessageType.FRAME, protocol.MessageType.HELLO, protocol.MessageType.HEARTBEAT,
                  protocol.MessageType.CLOCK_PONG, protocol.MessageType.BYE)


def _channel_from_contents(data: bytes) -> tuple[str, str, bytes] | None:
    """_channel_kind of the channel a message of an undeclared channel is on, from the message: a hub's fused
    JSON ("type": "skeleton") or event JSON ("event"), or a node packet that decodes as exactly one of the node's
    message types, with the sensor id it names (the recorder's topic names the peer, which is that sensor for
    every packet the hub took). None when the message does not say."""
    if data[:1] == b"{":
        try:
            decoded = json.loads(data)
        except (ValueError, RecursionError):
            return None
        if isinstance(decoded, dict) and decoded.get("type") == "skeleton":
            return "fused", "", b""
        if isinstance(decoded, dict) and isinstance(decoded.get("event"), str):
            return "event", "", b""
        return None
    found = []
    for kind in _NODE_MESSAGES:
        try:
            message = protocol.decode([kind.value, data])
        except ProtocolError:
            continue
        sensor_id = getattr(message, "sensor_id", "")
        if isinstance(sensor_id, str) and sensor_id:
            found.append(("packet", sensor_id, kind.value))
    return found[0] if len(found) == 1 else None


def _channel_kind(channel: Channel) -> tuple[str, str, bytes]:
    """(kind, sensor id, message type) of a channel's messages; kind "" for a topic the reader does not know."""
    if channel.topic.startswith(RAW_PREFIX):
        sensor_id, _, kind = channel.topic[len(RAW_PREFIX):].rpartition("/")
        return "packet", sensor_id, kind.encode()
    if channel.topic == FUSED_TOPIC:
        return "fused", "", b""
    if channel.topic == EVENTS_TOPIC:
        return "event", "", b""
    return "", "", b""


class _Damaged(Exception):
    """A record that cannot be read. opcode: its opcode if that is one; after: where it ends by its own length
    when that length fits the file (only its contents are bad)."""

    def __init__(self, reason: str, opcode: int = -1, after: int | None = None) -> None:
        super().__init__(reason)
        self.opcode = opcode
        self.after = after


class _ExactStream(ReadDataStream):
    """mcap's record parsers over one record's bytes; a read past them raises (mcap's own returns short data)."""

    def read(self, length: int) -> bytes:
        data = super().read(length) if length > 0 else b""
        if len(data) != length:
            raise _Damaged(f"a field runs past the end of its record ({length} bytes wanted, {len(data)} left)")
        return data


def _parse_record(data: bytes | mmap.mmap, position: int, end: int, in_chunk: bool = False
                  ) -> tuple[list[McapRecord], int]:
    """The record at `position` (a chunk's records for a chunk; none for a type the reader does not use) and
    where the next record starts; _Damaged if it does not read whole. MCAP records are an opcode byte, a uint64
    length, then that many bytes (the specification, "Records")."""
    if position + 9 > end:
        raise _Damaged(f"{end - position} bytes, too few for a record")
    opcode, length = struct.unpack_from("<BQ", data, position)
    if opcode not in _RECORD_NAMES or (in_chunk and opcode not in _IN_CHUNK):
        raise _Damaged(f"no record has the opcode {opcode:#04x}{' in a chunk' if in_chunk else ''}")
    name = _RECORD_NAMES[opcode]
    after = position + 9 + length
    if length > RECORD_SIZE_LIMIT or after > end:
        raise _Damaged(f"a {name} of {length} bytes runs past the end of the {'chunk' if in_chunk else 'file'}",
                       opcode)
    stream = _ExactStream(io.BytesIO(data[position + 9: after]))
    try:
        record = _RECORD_CLASSES[opcode].read(stream, length) if opcode == Opcode.MESSAGE else (
            _RECORD_CLASSES[opcode].read(stream))
        records = _chunk_records(record) if isinstance(record, Chunk) else [record]
    except _Damaged as exc:
        raise _Damaged(f"a {name}: {exc}", opcode, after) from None
    except _BAD_BYTES as exc:  # what mcap's parsers and the decompressors make of bad bytes
        raise _Damaged(f"a {name}: {type(exc).__name__}: {exc}", opcode, after) from None
    if stream.count < length and after != end and not _frames_a_record(data, after, end):
        # Bytes its fields do not use are allowed (later versions may add fields), but a length that leads to no
        # record is a damaged length: trusted, a header's once swallowed the two chunks after it.
        raise _Damaged(f"a {name} of {length} bytes whose fields use {stream.count}, and no record follows it",
                       opcode)
    return records, after


def _chunk_records(chunk: Chunk) -> list[McapRecord]:
    """The records inside a chunk, its CRC checked (unchecked, one flipped bit once changed a frame's time)."""
    if chunk.compression not in ("", "zstd", "lz4"):
        raise _Damaged(f"unknown compression {chunk.compression!r}")
    if chunk.uncompressed_size > RECORD_SIZE_LIMIT:
        raise _Damaged(f"an uncompressed size of {chunk.uncompressed_size} bytes")
    try:
        stream, size = get_chunk_data_stream(chunk, validate_crc=True)
    except CRCValidationError:
        raise _Damaged("its contents do not match their CRC") from None
    body = stream.read(size)
    if len(body) != chunk.uncompressed_size:
        raise _Damaged(f"{len(body)} bytes uncompressed, where it says {chunk.uncompressed_size}")
    records: list[McapRecord] = []
    position = 0
    while position < len(body):
        inner, position = _parse_record(body, position, len(body), in_chunk=True)
        records.extend(inner)
    return records


def _frames_a_record(data: bytes | mmap.mmap, position: int, end: int) -> bool:
    """Whether a record's opcode and length could start at `position` (a known opcode, a length that fits)."""
    if position + 9 > end:
        return False
    opcode, length = struct.unpack_from("<BQ", data, position)
    return opcode in _RECORD_NAMES and position + 9 + length <= end


def _starts_record(data: mmap.mmap, position: int, end: int) -> bool:
    """Whether an intact record starts at `position`. Most records have no CRC, so one is believed only when it
    parses whole and is followed by the end, the next record's framing or (a footer) the closing magic.

    The cheap tests come first: a damaged file offers a false record start every few kilobytes, and parsing one
    whole before looking at what follows it copied up to its claimed gigabyte and ran the parser over it (ten
    false statistics records in 50 MB took 40 s)."""
    if position == end:
        return True
    if position + 9 > end:
        return False
    opcode, length = struct.unpack_from("<BQ", data, position)
    after = position + 9 + length
    if opcode not in _RECORD_NAMES or length > RECORD_SIZE_LIMIT or after > end:
        return False
    if opcode == Opcode.CHUNK:
        if not _chunk_layout_fits(data, position, length):
            return False
        vouched = struct.unpack_from("<I", data, position + 33)[0] != 0  # a CRC: it may end the file, cut there
    else:
        vouched = False
    if opcode == Opcode.FOOTER:
        if data[after: after + len(MCAP_MAGIC)] != MCAP_MAGIC:
            return False
    elif not vouched and after != end and not _frames_a_record(data, after, end):
        return False
    try:
        _parse_record(data, position, end)
    except _Damaged:
        return False
    return True


def _chunk_layout_fits(data: mmap.mmap, position: int, length: int) -> bool:
    """Whether a chunk record's fixed fields agree with its length (the specification, "Chunk": three uint64
    times and size, a uint32 CRC, the compression string, the uint64-prefixed records), before it is copied."""
    fixed = position + 9 + 8 + 8 + 8 + 4
    if length < 8 + 8 + 8 + 4 + 4 + 8:
        return False
    uncompressed_size = struct.unpack_from("<Q", data, position + 9 + 16)[0]
    name_length = struct.unpack_from("<I", data, fixed)[0]
    if name_length > 4 or uncompressed_size > RECORD_SIZE_LIMIT or 8 + 8 + 8 + 4 + 4 + name_length + 8 > length:
        return False
    if bytes(data[fixed + 4: fixed + 4 + name_length]) not in (b"", b"zstd", b"lz4"):
        return False
    records_length = struct.unpack_from("<Q", data, fixed + 4 + name_length)[0]
    return 8 + 8 + 8 + 4 + 4 + name_length + 8 + records_length == length


def _resume_after(data: mmap.mmap, position: int, end: int, damage: _Damaged) -> int | None:
    """Where reading goes on after the damaged record at `position`: past it by its own length when an intact
    record follows there (only its contents were bad), else at the next place an intact record starts; None
    if there is none (a truncated tail, or damage to the end)."""
    if damage.after is not None and _starts_record(data, damage.after, end):
        return damage.after
    candidate = position
    while (match := _RECORD_START.search(data, candidate + 1)) is not None:
        candidate = match.start()
        # Not at a message, channel or schema: those are what chunks hold, and zstd stores incompressible data
        # as is, so a chunk cut short shows them whole inside it (a recording's own are all in chunks).
        if data[candidate] not in _IN_CHUNK and _starts_record(data, candidate, end):
            return candidate
    return None


def _summary(data: mmap.mmap, end: int) -> tuple[dict[int, Channel], int | None]:
    """The channels and the message count of a finished file's summary section (nothing unless the footer is
    intact and the summary matches its CRC: a summary is only a help)."""
    footer_at = end - len(MCAP_MAGIC) - _FOOTER_SIZE
    if footer_at < len(MCAP_MAGIC) or data[end - len(MCAP_MAGIC):] != MCAP_MAGIC:
        return {}, None
    opcode, length, summary_start, _, crc = struct.unpack_from("<BQQQI", data, footer_at)
    if opcode != Opcode.FOOTER or length != _FOOTER_SIZE - 9 or not len(MCAP_MAGIC) <= summary_start < footer_at:
        return {}, None
    if crc != 0 and zlib.crc32(data[summary_start: footer_at + _FOOTER_SIZE - 4]) != crc:
        return {}, None
    channels: dict[int, Channel] = {}
    message_count = None
    position = summary_start
    try:
        while position < footer_at:
            records, position = _parse_record(data, position, footer_at)
            for record in records:
                if isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Statistics):
                    message_count = record.message_count
    except _Damaged:
        return {}, None
    return channels, message_count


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
    """The engine settings the hub had when it made the recording (defaults if the file does not say). A setting
    that today's checks refuse (an older hub's range, or a damaged file) is left out, with a warning."""
    from mocap_hub.config import FIELDS

    recorded = _recorded_settings(metadata, warn=True)
    known: dict[str, Any] = {k: (tuple(v) if isinstance(v, list) else v) for k, v in recorded.items() if k in FIELDS}
    if "ray_bias_mm" not in known:
        # Made before the hub corrected the trackers' ray bias (or saying nothing): it fused without, and its
        # calibration snapshot was fitted to uncorrected views. (`fuse --ray-bias MM` replays with one.)
        known["ray_bias_mm"] = 0.0
    try:
        options = _engine_options_of(known)
    except (TypeError, ValueError):  # drop what is refused, keep the rest
        kept = {}
        for key, value in known.items():
            try:
                _engine_options_of({key: value})
            except (TypeError, ValueError) as exc:
                log.warning("replay: the recorded setting %s=%r is not used: %s", key, value, exc)
                continue
            kept[key] = value
        try:
            options = _engine_options_of(kept)
        except (TypeError, ValueError):  # (only settings that are bad together are left)
            options = _engine_options_of({})
    # Not the live hub's calibration file: a replay would load it and save its own results over it (a replay
    # starts from the recording's calibration snapshot; --calibration-path gives it a file of its own).
    return {**options, "calibration_path": None}


def _recorded_settings(metadata: dict[str, dict[str, str]], warn: bool = False) -> dict[str, Any]:
    """The hub settings a recording says it was made with ({} when it says none, or nothing readable)."""
    try:
        recorded = json.loads(metadata.get("mocap-hub", {}).get("config", "{}"))
    except (ValueError, RecursionError):
        if warn:
            log.warning("replay: the recorded settings are not JSON; using the defaults")
        return {}
    if not isinstance(recorded, dict):
        if warn:
            log.warning("replay: the recorded settings are a JSON %s, not an object; using the defaults",
                        type(recorded).__name__)
        return {}
    return recorded


def _recorded_max_sensors(metadata: dict[str, dict[str, str]]) -> int:
    """The live hub's max_sensors, so a replay refuses the HELLOs it refused (the packets were recorded before
    ingest judged them); the default for a recording that does not say, or says something today's checks refuse."""
    from mocap_hub.config import HubConfig

    value = _recorded_settings(metadata).get("max_sensors", HubConfig.max_sensors)
    try:
        return HubConfig(max_sensors=value).max_sensors
    except (TypeError, ValueError):
        return HubConfig.max_sensors


def _engine_options_of(settings: dict[str, Any]) -> dict[str, Any]:
    """The engine options of these hub settings, checked by both HubConfig and EngineConfig (HubConfig lets some
    wrong types through, e.g. an integer for potential_references); TypeError or ValueError if refused."""
    from mocap_hub.config import HubConfig
    from mocap_hub.engine import EngineConfig

    options = HubConfig(**settings).engine_options()
    engine_fields = {f.name for f in dataclasses.fields(EngineConfig)}
    EngineConfig(**{k: v for k, v in options.items() if k in engine_fields})
    return options


class _Skipped:
    """A replay's recorded entries that cannot be used (events, parts of them): counted, the first few logged,
    as a damaged or foreign file may hold thousands."""

    LOGGED = 10

    def __init__(self, path: str | Path) -> None:
        self.path = path
        self.count = 0

    def __call__(self, what: str) -> None:
        self.count += 1
        if self.count <= self.LOGGED:
            log.warning("replay of %s: skipped %s%s", self.path, what,
                        "; further ones are counted, not logged" if self.count == self.LOGGED else "")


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
    skipped = _Skipped(path)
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
            ingest = Ingest(engine, now_ns=now_ns, max_sensors=_recorded_max_sensors(reader.metadata))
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
            try:
                _apply_event(engine, ingest, message.json(), set(options), skipped)
            except (TypeError, ValueError, CalibrationError) as exc:  # the engine's refusal, or the event's shape
                skipped(f"a recorded event at {message.log_time_ns} ns: {exc}")
        elif message.kind == "fused" and regrid_period_ns is None:
            yield message, (message.sequence, message.publish_time_ns, engine.tick(message.publish_time_ns))
            continue
        yield message, None
    if reader.truncated:
        log.warning("replay of %s: the recording is not whole: %s", path, reader.truncated)
    if skipped.count:
        log.warning("replay of %s: %d recorded events (or parts of them) could not be used and were skipped",
                    path, skipped.count)


def _string(event: dict[str, Any], key: str, what: str) -> str:
    value = event.get(key)
    if not isinstance(value, str):
        raise ValueError(f"{what}: {key} must be a string, got {value!r}")
    return value


def _strings(value: Any, what: str) -> tuple[str, ...]:
    if not (isinstance(value, list | tuple) and all(isinstance(v, str) for v in value)):
        raise ValueError(f"{what} must be a list of sensor ids, got {value!r}")
    return tuple(value)


def _pose(value: Any, what: str) -> np.ndarray:
    """(4, 4) float64 from a recorded matrix; ValueError if it is not numbers (the engine checks the rest)."""
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what}: world_from_sensor is not a matrix of numbers ({exc})") from None


def _apply_event(engine: Any, ingest: Any, event: dict[str, Any], overridden: set[str],
                 skipped: Callable[[str], None]) -> None:
    """Re-apply a recorded lifecycle or control event, unless the replay's own options override it.

    A malformed event raises ValueError (or the engine's TypeError, ValueError, CalibrationError) before it has
    changed anything; the parts of a snapshot are applied one by one and a bad part is passed to `skipped`."""
    kind = event.get("event")
    if kind == "lost":
        sensor_id = _string(event, "sensor_id", "a lost event")
        if sensor_id in ingest.sensors:
            ingest.sensors[sensor_id].state = "lost"
            engine.mark_lost(sensor_id)
    elif kind == "configure":
        changes = event.get("changes", {})
        if not isinstance(changes, dict):
            raise ValueError(f"a configure event: changes must be an object, got {changes!r}")
        changes = {k: v for k, v in changes.items() if k not in overridden}
        if changes:
            try:
                engine.configure(**changes)
            except (TypeError, ValueError) as exc:  # (an older hub took values today's engine refuses)
                log.warning("replay: a recorded settings change %s is not applied: %s", changes, exc)
    elif kind == "set_potential_references" and "potential_references" not in overridden:
        engine.set_potential_references(_strings(event.get("sensor_ids", ()), "set_potential_references"))
    elif kind == "reset_calibration":
        which = event.get("sensor_id")  # None: every sensor
        if which is not None and not isinstance(which, str):
            raise ValueError(f"a reset_calibration event: sensor_id must be a string or null, got {which!r}")
        engine.reset_calibration(which)
    elif kind == "set_calibration":
        sensor_id = _string(event, "sensor_id", "a set_calibration event")
        if "world_from_sensor" not in event:
            raise ValueError(f"a set_calibration event for {sensor_id!r} has no world_from_sensor")
        engine.set_calibration(sensor_id, _pose(event["world_from_sensor"], f"set_calibration {sensor_id!r}"))
    elif kind == "snapshot":
        _apply_snapshot(engine, ingest, event, overridden, skipped)


def _apply_snapshot(engine: Any, ingest: Any, event: dict[str, Any], overridden: set[str],
                    skipped: Callable[[str], None]) -> None:
    """The state at the start of a recording: settings, potential references, calibration, each on its own."""
    settings = event.get("settings", {})
    if not isinstance(settings, dict):
        skipped(f"the snapshot's settings: an object was expected, got {settings!r}")
        settings = {}
    live = ("merge_mode", "calibration_method", "smoothing", "flip_repair", "output_rate_hz")
    changes = {k: settings[k] for k in live
               if k in settings and k not in overridden and getattr(engine.config, k, None) != settings[k]}
    for key, value in changes.items():  # one by one: a refused value leaves the others applied
        try:
            engine.configure(**{key: value})
        except (TypeError, ValueError) as exc:
            skipped(f"the snapshot's setting {key}={value!r}: {exc}")
    if "potential_references" in settings and "potential_references" not in overridden:
        try:
            references = _strings(settings.get("potential_references", ()), "the snapshot's potential_references")
            if references != tuple(engine.config.potential_references):
                engine.set_potential_references(references)
        except (TypeError, ValueError) as exc:
            skipped(str(exc))
    document = event.get("calibration_document")
    calibrations = event.get("calibration", [])
    if not (isinstance(calibrations, list) and all(isinstance(c, dict) for c in calibrations)):
        skipped(f"the snapshot's calibration list: a list of objects was expected, got {calibrations!r}")
        calibrations = []
    if document is not None and hasattr(engine, "restore_calibration"):
        # The calibration as the live hub held it: loaded poses re-estimated from the data, the anchor held,
        # sensors not yet joined included (a recording started with the hub); poses set by hand stay set.
        try:
            engine.restore_calibration(document)
        except CalibrationError as exc:
            skipped(f"the snapshot's calibration: {exc}")
            return
        for calibration in calibrations:
            if calibration.get("method") == "manual" and calibration.get("world_from_sensor") is not None:
                _set_recorded_pose(engine, calibration, skipped)
        return
    for calibration in calibrations:  # (recordings made before calibration_document)
        sensor_id = calibration.get("sensor_id")
        if calibration.get("state") == "locked" and isinstance(sensor_id, str) and sensor_id in ingest.sensors:
            _set_recorded_pose(engine, calibration, skipped)


def _set_recorded_pose(engine: Any, calibration: dict[str, Any], skipped: Callable[[str], None]) -> None:
    sensor_id = calibration.get("sensor_id")
    try:
        if not isinstance(sensor_id, str):
            raise ValueError(f"sensor_id must be a string, got {sensor_id!r}")
        engine.set_calibration(sensor_id, _pose(calibration.get("world_from_sensor"), sensor_id))
    except (TypeError, ValueError) as exc:
        skipped(f"the snapshot's pose of sensor {sensor_id!r}: {exc}")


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
def refuse_overwriting(recording: str | Path, out: str | Path, flag: str) -> None:
    """ConfigError (a ValueError the CLI reports) when an export's output is the recording itself: opened for
    writing it would be emptied before it is read (it once was, "wrote 0 frames")."""
    recording, out = Path(recording), Path(out)
    try:
        same = out.exists() and os.path.samefile(recording, out)  # (also a hard or symbolic link to it)
    except OSError:
        same = False
    if same or out.resolve() == recording.resolve():
        raise ConfigError(f"export: {flag} {out} is the recording {recording} itself; writing it would destroy "
                          f"the recording (choose another output file)")


def export_jsonl(path: str | Path, out: str | Path) -> int:
    """Write the recorded sensor frames in the JSON Lines import format; returns the number of frames written.

    Each FRAME is rebuilt on the uniform skeleton (shared.packets.rebuild_body) in its sensor's own frame, with
    the bone lengths it carried (the last measured ones, or defaults, where it carried none); t_ns is the node's
    capture time. The lines go through shared.readers.jsonl.JsonlWriter, which checks each with the format's own
    reader, so what is written reads back; `out` ending in .gz is gzip-compressed. The format's t_ns is not
    negative while a node's clock may be (a simulated one is): if any is, every t_ns is shifted by one constant
    so that the earliest is 0 (logged; docs/outputs.md). Undecodable packets and frames the format refuses (a
    repeated capture time) are skipped, counted in a warning.
    """
    from shared.errors import CorruptLineError
    from shared.kinematics import default_bone_lengths
    from shared.packets import rebuild_body
    from shared.readers.jsonl import BodyRecord, FrameRecord, JsonlWriter, SensorRecord

    refuse_overwriting(path, out, "--jsonl")

    def decoded_packets() -> Iterator[protocol.Hello | protocol.Frame]:
        for message in reader.messages():
            if message.kind != "packet" or message.type not in (b"HELLO", b"FRAME"):
                continue
            try:
                decoded = protocol.decode([message.type, message.data])
            except ProtocolError:
                continue
            if isinstance(decoded, protocol.Hello | protocol.Frame):
                yield decoded

    reader = RecordingReader(path)
    # A first pass for the earliest capture time (it opens and checks the recording before `out` is touched).
    earliest_ns = min((p.t_capture_ns for p in decoded_packets() if isinstance(p, protocol.Frame)), default=0)
    shift_ns = -earliest_ns if earliest_ns < 0 else 0
    if shift_ns:
        log.info("export: a node clock reads below 0 (as a simulated one can); every t_ns is shifted by +%d ns",
                 shift_ns)
    bone_lengths: dict[tuple[str, int], np.ndarray] = {}
    announced: set[str] = set()
    frames = refused = 0
    with JsonlWriter(out, decimals=5) as writer:
        for decoded in decoded_packets():
            try:
                if isinstance(decoded, protocol.Hello):
                    if decoded.sensor_id not in announced:
                        announced.add(decoded.sensor_id)
                        # (the tilt, field of view and depth range are what the viewer and levelling use)
                        writer.write(SensorRecord(decoded.sensor_id, decoded.sensor_model, "uniform",
                                                  float(decoded.rate_hz), _pair(decoded.tilt_deg),
                                                  _pair(decoded.fov_deg), _pair(decoded.depth_range_m)))
                    continue
                if decoded.sensor_id not in announced:
                    continue
                bodies = []
                for body in decoded.bodies:
                    key = (decoded.sensor_id, body.body_id)
                    lengths = bone_lengths.get(key, default_bone_lengths())
                    lengths = np.where(np.isfinite(body.bone_length_m), body.bone_length_m, lengths)
                    bone_lengths[key] = lengths
                    joints_m, status = rebuild_body(body, lengths)
                    # A joint without a position is unknown (the format's null), whatever its status said.
                    status = np.where(np.isfinite(joints_m).all(axis=1), status, 0).astype(np.int8)
                    bodies.append(BodyRecord(int(body.body_id), joints_m, status))
                writer.write(FrameRecord(decoded.sensor_id, int(decoded.t_capture_ns) + shift_ns, tuple(bodies),
                                         _pair(decoded.tilt_deg)))
                frames += 1
            except CorruptLineError as exc:  # the format's reader would refuse it: not written
                refused += 1
                if refused <= 5:
                    log.warning("export: a %s of sensor %r is not written: %s", type(decoded).__name__.upper(),
                                decoded.sensor_id, exc)
    if refused:
        log.warning("export: %d records the JSON Lines format refuses were not written", refused)
    if reader.truncated:
        log.warning("export of %s: the recording is not whole: %s", path, reader.truncated)
    return frames


def _pair(value: Any) -> tuple[float, float] | None:
    return None if value is None else (float(value[0]), float(value[1]))
