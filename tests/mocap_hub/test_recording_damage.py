"""Damaged, crafted and misused recordings: every file here is made at run time from a recording the test makes.

- The reader checks chunk CRCs, skips a damaged record or chunk and reads on, and says how much it lost; a cut
  file still reads up to the cut.
- Replay skips malformed events, snapshot parts and settings with a counted warning instead of a traceback.
- Export refuses to write over its own recording, writes JSON Lines its own reader takes (gzipped for .gz), and
  the BVH export skips damaged fused messages and names the persons there are.
"""

from __future__ import annotations

import gzip
import json
import logging
import os
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.writer import CompressionType, Writer
from test_recording import _record_session

from mocap_hub.cli import main as hub_main
from mocap_hub.outputs.bvh import export_bvh
from mocap_hub.recording import MCAP_MAGIC, RAW_PREFIX, RecordedMessage, Recorder, RecordingReader, replay
from mocap_hub.service import HubService
from shared.readers.jsonl import FrameRecord, read_jsonl

CHUNK = 0x06


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, HubService]:
    return _record_session(tmp_path_factory.mktemp("damage"), duration_s=2.5)


def _records(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, end) of each top-level MCAP record: an opcode byte, a uint64 length, the contents."""
    found, position = [], len(MCAP_MAGIC)
    while position + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, position)
        found.append((position, opcode, position + 9 + length))
        position += 9 + length
    return found


def _chunks(data: bytes) -> list[tuple[int, int]]:
    return [(start, end) for start, opcode, end in _records(data) if opcode == CHUNK]


def _key(message: RecordedMessage) -> tuple[object, ...]:
    return (message.kind, message.sensor_id, message.type, message.log_time_ns, message.data)


def _is_subsequence(part: list[tuple[object, ...]], whole: list[tuple[object, ...]]) -> bool:
    rest = iter(whole)
    return all(any(p == w for w in rest) for p in part)


def _copy_recording(source: Path, target: Path, insert: list[tuple[str | int, bytes]] | None = None,
                    at: int = 200, metadata: dict[str, str] | None = None) -> Path:
    """Write `source`'s messages again to `target` with mcap's own writer, inserting (topic or raw channel id,
    data) messages before message `at`, and with other hub metadata if given."""
    reader = RecordingReader(source)
    messages = list(reader.messages())
    with open(target, "wb") as file:
        writer = Writer(file, compression=CompressionType.ZSTD)
        writer.start(profile="", library="test")
        writer.add_metadata("mocap-hub", metadata if metadata is not None else reader.metadata["mocap-hub"])
        channels: dict[str, int] = {}

        def channel(topic: str) -> int:
            if topic not in channels:
                channels[topic] = writer.register_channel(
                    topic, "mocap-wire" if topic.startswith(RAW_PREFIX) else "json", 0)
            return channels[topic]

        for k, message in enumerate(messages):
            if k == at:
                for where, data in insert or []:
                    channel_id = where if isinstance(where, int) else channel(where)
                    writer.add_message(channel_id, message.log_time_ns, data, message.log_time_ns, 0)
            topic = {"packet": f"{RAW_PREFIX}{message.sensor_id}/{message.type.decode()}", "fused": "/fused",
                     "event": "/hub/events"}[message.kind]
            writer.add_message(channel(topic), message.log_time_ns, message.data, message.publish_time_ns,
                               message.sequence)
        writer.finish()
    return target


# --- the reader --------------------------------------------------------------------------------------------------
def test_a_flipped_bit_that_still_decompresses_is_caught_by_the_chunk_crc(tmp_path: Path) -> None:
    # Incompressible payloads: zstd stores them as they are, so a flipped bit in one still decompresses (as in
    # the reviewer's flip_25, where a frame's t_ns silently changed) and only the chunk's CRC shows it.
    rng = np.random.default_rng(1234)
    payloads = [rng.bytes(2000) for _ in range(40)]
    recorder = Recorder(tmp_path / "rec.mcap", flush_period_s=60.0)
    for k, payload in enumerate(payloads):
        recorder.write_packet(1_000 + k, b"k1", b"FRAME", payload)
    recorder.close()
    data = bytearray(recorder.path.read_bytes())
    at = data.index(payloads[17][100:132]) + 10
    data[at] ^= 0x04
    damaged = tmp_path / "flipped.mcap"
    damaged.write_bytes(bytes(data))
    reader = RecordingReader(damaged)
    got = [m.data for m in reader.messages()]
    assert all(d in payloads for d in got)  # never a changed message
    assert got == []  # (all 40 were in the one chunk)
    assert reader.skipped_records == 1 and reader.skipped_messages == 40
    assert reader.truncated is not None and "CRC" in reader.truncated and "40 messages lost" in reader.truncated


def test_a_flipped_digit_in_the_recorded_settings_is_caught_by_the_metadata_crc(tmp_path: Path) -> None:
    """MCAP gives metadata no CRC: the hub adds one, so a recording whose settings changed on disk (30 Hz read as
    38, still valid JSON) is not replayed with them. The messages are unharmed; the damage is counted and said."""
    recorder = Recorder(tmp_path / "rec.mcap", metadata={"config": json.dumps({"output_rate_hz": 30.0})})
    recorder.write_packet(1_000, b"k1", b"FRAME", b"payload")
    recorder.close()
    intact = RecordingReader(recorder.path)
    assert [m.data for m in intact.messages()] == [b"payload"]
    assert json.loads(intact.metadata["mocap-hub"]["config"]) == {"output_rate_hz": 30.0}
    assert "crc32" not in intact.metadata["mocap-hub"] and intact.truncated is None
    data = bytearray(recorder.path.read_bytes())
    at = data.index(b'"output_rate_hz": 30.0') + len(b'"output_rate_hz": 3')
    data[at : at + 1] = b"8"
    damaged = tmp_path / "settings-flipped.mcap"
    damaged.write_bytes(bytes(data))
    reader = RecordingReader(damaged)
    assert [m.data for m in reader.messages()] == [b"payload"]
    assert "mocap-hub" not in reader.metadata
    assert reader.skipped_records == 1 and reader.truncated is not None and "metadata" in reader.truncated


def test_a_damaged_chunk_is_skipped_and_reading_goes_on(session: tuple[Path, HubService], tmp_path: Path) -> None:
    path, _ = session
    whole = [_key(m) for m in RecordingReader(path).messages()]
    data = path.read_bytes()
    chunks = _chunks(data)
    assert len(chunks) >= 3
    for index in (0, 1):  # the first chunk also declares the channels (found again in the summary)
        start, end = chunks[index]
        broken = bytearray(data)
        broken[(start + end) // 2] ^= 0x10
        damaged = tmp_path / f"chunk{index}.mcap"
        damaged.write_bytes(bytes(broken))
        reader = RecordingReader(damaged)
        got = [_key(m) for m in reader.messages()]
        assert _is_subsequence(got, whole) and got[-1] == whole[-1]  # read on to the end
        assert 0 < len(got) < len(whole)
        assert reader.skipped_records == 1 and reader.skipped_messages == len(whole) - len(got)
        assert reader.truncated is not None and "damaged stretch skipped" in reader.truncated


def test_channels_whose_declarations_were_damaged_are_placed_by_their_messages(
    session: tuple[Path, HubService], tmp_path: Path
) -> None:
    """A hub killed mid-recording leaves no summary; if the first chunk, which declares the channels, is damaged
    too, the later chunks' messages are on channels the file never declares. Each such channel is placed by its
    messages (a node packet decoding as one type and naming its sensor, the fused JSON, an event): every later
    message is read, with its sensor and type, none invented."""
    path, _ = session
    whole = [_key(m) for m in RecordingReader(path).messages()]
    data = path.read_bytes()
    chunks = _chunks(data)
    start, end = chunks[0]
    broken = bytearray(data[: chunks[-1][1]])  # cut after the last chunk: no summary, no footer
    broken[(start + end) // 2] ^= 0x10
    damaged = tmp_path / "declarations.mcap"
    damaged.write_bytes(bytes(broken))
    reader = RecordingReader(damaged)
    got = [_key(m) for m in reader.messages()]
    later = [_key(m) for m in RecordingReader(path).messages()][len(whole) - len(got):]
    assert len(got) > len(whole) // 2 and got == later  # everything after the damaged chunk, as recorded
    assert {k[0] for k in got} >= {"packet", "fused"}
    assert reader.truncated is not None and "placed by their messages' contents" in reader.truncated


def test_a_damaged_compression_name_loses_only_its_chunk(session: tuple[Path, HubService], tmp_path: Path) -> None:
    path, _ = session
    whole = [_key(m) for m in RecordingReader(path).messages()]
    data = bytearray(path.read_bytes())
    start, _ = _chunks(bytes(data))[0]
    name_at = start + 9 + 8 + 8 + 8 + 4 + 4  # start and end times, size, CRC, the name's length
    assert data[name_at: name_at + 4] == b"zstd"
    data[name_at] = ord("Z")
    damaged = tmp_path / "compression.mcap"
    damaged.write_bytes(bytes(data))
    reader = RecordingReader(damaged)
    got = [_key(m) for m in reader.messages()]
    assert got and got[-1] == whole[-1] and _is_subsequence(got, whole)  # (it once read 0 frames)
    assert "unknown compression 'Zstd'" in (reader.truncated or "")


@pytest.mark.parametrize("offset, value", [
    (30, 0xFF),  # a byte of the header's library string: no longer UTF-8
    (10, None),  # the header's length, swallowing the records after it if trusted
    (8, 0x00),  # the header's opcode
])
def test_a_damaged_header_loses_nothing(session: tuple[Path, HubService], tmp_path: Path, offset: int,
                                        value: int | None) -> None:
    path, _ = session
    whole = [_key(m) for m in RecordingReader(path).messages()]
    data = bytearray(path.read_bytes())
    data[offset] = data[offset] ^ 0xFF if value is None else value
    damaged = tmp_path / "header.mcap"
    damaged.write_bytes(bytes(data))
    reader = RecordingReader(damaged)
    assert [_key(m) for m in reader.messages()] == whole  # (it once read 0 ticks, exit 0)
    assert "config" in reader.metadata["mocap-hub"]
    assert reader.skipped_records == 1 and reader.skipped_messages == 0 and reader.truncated is not None


def test_a_cut_anywhere_keeps_everything_before_it(session: tuple[Path, HubService], tmp_path: Path) -> None:
    path, _ = session
    whole = [_key(m) for m in RecordingReader(path).messages()]
    data = path.read_bytes()
    rng = np.random.default_rng(1234)
    cuts = {start + d for start, _, _ in _records(data) for d in (-1, 0, 1, 9, 40)}
    cuts |= set(rng.integers(0, len(data), 60).tolist())
    counts = {}
    for cut in sorted(c for c in cuts if 0 <= c < len(data)):
        target = tmp_path / "cut.mcap"
        target.write_bytes(data[:cut])
        reader = RecordingReader(target)
        got = [_key(m) for m in reader.messages()]
        assert got == whole[: len(got)], cut
        assert reader.truncated is not None and reader.skipped_records == 0, (cut, reader.truncated)
        counts[cut] = len(got)
    assert list(counts.values()) == sorted(counts.values())
    for _, end in _chunks(data)[:-1]:  # a cut right after a chunk keeps it
        assert counts[end + 1] > counts[end - 1]


def test_a_message_on_an_undeclared_channel_is_skipped_and_counted(session: tuple[Path, HubService],
                                                                     tmp_path: Path) -> None:
    path, _ = session
    crafted = _copy_recording(path, tmp_path / "undeclared.mcap", [(9999, b"\x00\x01binary")])
    reader = RecordingReader(crafted)
    messages = list(reader.messages())
    assert len(messages) == len(list(RecordingReader(path).messages()))  # (it was read as an event, once)
    assert reader.skipped_messages == 1 and "never declares" in (reader.truncated or "")
    assert hub_main(["fuse", str(crafted), "--json"]) == 0


# --- replay ---------------------------------------------------------------------------------------------------------
_IDENTITY = np.eye(4).tolist()
BAD_EVENTS = [
    b"not json", b"\xff\xfe{}", b"[1, 2, 3]", b"null", b"{" * 100_000,
    {"event": "set_calibration", "sensor_id": "k1"},
    {"event": "set_calibration", "sensor_id": "k1", "world_from_sensor": np.eye(3).tolist()},
    {"event": "set_calibration", "sensor_id": "k1", "world_from_sensor": np.diag([2.0, 1, 1, 1]).tolist()},
    {"event": "set_calibration", "sensor_id": "k1", "world_from_sensor": "abc"},
    {"event": "set_calibration", "sensor_id": "zz", "world_from_sensor": _IDENTITY},
    {"event": "set_calibration", "world_from_sensor": _IDENTITY},
    {"event": "reset_calibration", "sensor_id": "nope"},
    {"event": "reset_calibration", "sensor_id": ["a"]},
    {"event": "lost", "sensor_id": ["a"]},
    {"event": "configure", "changes": [1, 2]},
    {"event": "set_potential_references", "sensor_ids": 5},
    {"event": "snapshot", "settings": {"merge_mode": "bogus"}},
    {"event": "snapshot", "settings": {"output_rate_hz": 0}},
    {"event": "snapshot", "settings": [1]},
    {"event": "snapshot", "settings": {}, "calibration": [{"state": "locked", "sensor_id": "k1",
                                                           "world_from_sensor": [[1, 2], [3, 4]]}]},
    {"event": "snapshot", "settings": {}, "calibration_document": "x"},
]


def _fused_lines(path: Path) -> list[str]:
    from mocap_hub.ws import encode_json, tick_message

    return [encode_json(tick_message(fused[2], fused[0], with_skeletons=True)).decode()
            for _, fused in replay(path) if fused is not None]


def test_replay_skips_malformed_events_and_goes_on(session: tuple[Path, HubService], tmp_path: Path,
                                                   caplog: pytest.LogCaptureFixture,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    from mocap_hub import recording

    monkeypatch.setattr(recording._Skipped, "LOGGED", 100)  # every reason logged, to check them all
    path, service = session
    sensor = next(iter(service.ingest.sensors))
    events = [e if isinstance(e, bytes) else json.dumps(e).replace('"k1"', json.dumps(sensor)).encode()
              for e in BAD_EVENTS]
    crafted = _copy_recording(path, tmp_path / "events.mcap", [("/hub/events", e) for e in events])
    with caplog.at_level(logging.WARNING, logger="mocap_hub.recording"):
        lines = _fused_lines(crafted)  # (each of these once ended the replay with a traceback)
    assert lines == _fused_lines(path)  # skipped without a trace in the fused output
    text = caplog.text
    assert f"{len(BAD_EVENTS)} recorded events (or parts of them) could not be used" in text
    for reason in ("not JSON", "not a JSON object", "has no world_from_sensor", "4x4", "not a rotation",
                   "not a matrix of numbers", "unknown sensor 'zz'", "sensor_id must be a string",
                   "changes must be an object", "list of sensor ids", "merge_mode", "output_rate_hz",
                   "the snapshot's settings", "the snapshot's pose", "not a version 1 calibration"):
        assert reason in text, reason
    # A snapshot whose calibration document is good (so it is applied) but whose hand-set pose is not.
    manual = {"event": "snapshot", "settings": {}, "calibration_document": {"version": 1, "sensors": {}},
              "calibration": [{"method": "manual", "sensor_id": sensor, "world_from_sensor": [[1, 2], [3, 4]]}]}
    crafted = _copy_recording(path, tmp_path / "manual.mcap", [("/hub/events", json.dumps(manual).encode())])
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="mocap_hub.recording"):
        assert len(_fused_lines(crafted)) == len(lines)
    assert "the snapshot's pose of sensor" in caplog.text and "4x4" in caplog.text
    # (the command configures logging for itself: last, after the log checks)
    assert hub_main(["fuse", str(tmp_path / "events.mcap"), "--json"]) == 0


@pytest.mark.parametrize("config", ["[1, 2]", json.dumps({"output_rate_hz": "fast", "merge_mode": 3,
                                                           "potential_references": 7}), "not json"])
def test_replay_of_malformed_recorded_settings_uses_the_defaults(session: tuple[Path, HubService], tmp_path: Path,
                                                                 config: str) -> None:
    path, _ = session
    metadata = {**_metadata(path), "config": config}
    crafted = _copy_recording(path, tmp_path / "settings.mcap", metadata=metadata)
    assert hub_main(["fuse", str(crafted), "--json"]) == 0  # (AttributeError, TypeError once)


def _metadata(path: Path) -> dict[str, str]:
    reader = RecordingReader(path)
    list(reader.messages())
    return reader.metadata["mocap-hub"]


# --- export ---------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("flag", ["--jsonl", "--bvh"])
def test_export_refuses_to_write_over_its_recording(session: tuple[Path, HubService], tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str], flag: str) -> None:
    path, _ = session
    copy = tmp_path / "same.mcap"
    copy.write_bytes(path.read_bytes())
    link = tmp_path / "link.mcap"
    link.symlink_to(copy)
    for out in (copy, link, tmp_path / "." / "same.mcap"):
        assert hub_main(["export", str(copy), flag, str(out)]) == 2  # (it once emptied it: "wrote 0 frames")
        assert "is the recording" in capsys.readouterr().err
    assert copy.read_bytes() == path.read_bytes()


def test_export_leaves_its_output_alone_when_the_input_is_no_recording(tmp_path: Path) -> None:
    garbage, out = tmp_path / "garbage.mcap", tmp_path / "keep.jsonl"
    garbage.write_bytes(b"# not a recording\n")
    out.write_text("kept\n")
    assert hub_main(["export", str(garbage), "--jsonl", str(out)]) == 2
    assert out.read_text() == "kept\n"  # (opened for writing first, it was emptied)


@pytest.mark.parametrize("name", ["frames.jsonl", "frames.jsonl.gz"])
def test_json_lines_export_reads_back_whole(session: tuple[Path, HubService], tmp_path: Path, name: str) -> None:
    from shared import protocol

    path, _ = session
    out = tmp_path / name
    assert hub_main(["export", str(path), "--jsonl", str(out)]) == 0
    assert (out.read_bytes()[:2] == b"\x1f\x8b") == name.endswith(".gz")  # (plain text under .gz, once)
    refused: list[object] = []
    frames = [r for r in read_jsonl(out, on_error=refused.append) if isinstance(r, FrameRecord)]
    captured = [d.t_capture_ns for m in RecordingReader(path).messages() if m.kind == "packet" and m.type == b"FRAME"
                for d in [protocol.decode([m.type, m.data])] if isinstance(d, protocol.Frame)]
    # This session's simulated node clocks start below zero, which the format refuses: one shift for all.
    assert min(captured) < 0
    assert refused == [] and len(frames) == len(captured)
    shift = frames[0].t_ns - captured[0]
    assert min(f.t_ns for f in frames) == 0 and [f.t_ns - shift for f in frames] == captured
    if name.endswith(".gz"):
        with gzip.open(out, "rt") as text:
            assert json.loads(text.readline())["type"] == "sensor"


def test_bvh_export_skips_damaged_fused_messages(session: tuple[Path, HubService], tmp_path: Path,
                                                 caplog: pytest.LogCaptureFixture) -> None:
    path, _ = session
    clean = tmp_path / "clean.bvh"
    assert export_bvh(path, clean) > 0
    fused = next(m for m in RecordingReader(path).messages() if m.kind == "fused" and m.json()["persons"])
    person_bad = json.loads(fused.data)
    person_bad["persons"][0]["joints_m"] = person_bad["persons"][0]["joints_m"][:5]
    bad = [b"{broken", b"\xff\xff", b"[1,2]", json.dumps({"type": "skeleton", "t_tick_ns": "x"}).encode(),
           json.dumps(person_bad).encode()]
    crafted = _copy_recording(path, tmp_path / "fused.mcap", [("/fused", b) for b in bad])
    out = tmp_path / "damaged.bvh"
    with caplog.at_level(logging.WARNING, logger="mocap_hub.outputs.bvh"):
        assert export_bvh(crafted, out) > 0  # (JSONDecodeError, once)
    assert out.read_text() == clean.read_text()
    assert "5 fused messages" in caplog.text and "joints_m must be (20, 3)" in caplog.text


def test_bvh_export_of_a_missing_person_names_the_persons_there(session: tuple[Path, HubService], tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    path, _ = session
    persons = sorted({p["id"] for m in RecordingReader(path).messages() if m.kind == "fused"
                      for p in m.json()["persons"]})
    assert persons
    assert hub_main(["export", str(path), "--bvh", str(tmp_path / "x.bvh"), "--person", "99"]) == 2
    err = capsys.readouterr().err
    assert "person 99 is not in the input" in err and ", ".join(map(str, persons)) in err
    assert not os.path.exists(tmp_path / "x.bvh")


def test_false_record_starts_in_damage_are_ruled_out_before_they_are_parsed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Ten false statistics records, each claiming the rest of a 1 MB file: each was once parsed whole (copied,
    # and walked by mcap's parser) before the reader looked at what follows it; 50 MB took 40 s.
    import mocap_hub.recording as recording

    def rec(opcode: int, body: bytes) -> bytes:
        return struct.pack("<BQ", opcode, len(body)) + body

    out = bytearray(recording.MCAP_MAGIC + rec(0x01, struct.pack("<I", 0) + struct.pack("<I", 1) + b"x"))
    out += b"\x20" + b"\xff" * 8  # no record has opcode 0x20: damage, and the search for a record start begins
    total = len(out) + 10 * 15 + 1_000_000
    for _ in range(10):
        length = total - len(out) - 9 - 1  # one byte left after it: no record follows, so it is no record
        out += struct.pack("<BQHI", 0x07, length, 1, length - 6)
    out += bytes(1_000_000)
    path = tmp_path / "false-starts.mcap"
    path.write_bytes(bytes(out))
    parsed: list[int] = []
    real = recording._parse_record

    def counting(data: Any, position: int, end: int, in_chunk: bool = False) -> Any:
        parsed.append(data[position])  # the opcode
        return real(data, position, end, in_chunk)

    monkeypatch.setattr(recording, "_parse_record", counting)
    reader = recording.RecordingReader(path)
    assert list(reader.messages()) == [] and reader.truncated is not None
    assert 0x07 not in parsed  # none of the false statistics records was parsed
