"""Damaged and hostile JSON Lines files as the node and eval open them: a clear ValueError naming the file instead of
a traceback, bad lines skipped and counted with a warning naming file and line, the rest still replayed."""

from __future__ import annotations

import gzip
import json
import logging
import struct
from pathlib import Path

import pytest

from mocap_node.sources.importformat import BadLines, BridgeDecoder, list_sensors
from mocap_node.sources.replay import JsonlReplaySource
from shared.errors import CorruptLineError
from shared.readers.jsonl import SensorRecord

T0_NS = 1_700_000_000_000_000_000
SENSOR = {"type": "sensor", "sensor": "k1", "model": "kinect_v1", "topology": "uniform", "rate_hz": 30}


def _frame(i: int) -> str:
    body = {"id": 0, "joints_m": [[0.1, 0.2, 2.5]] * 20, "states": [2] * 20}
    return json.dumps({"type": "frame", "sensor": "k1", "t_ns": T0_NS + i * 33_333_333, "bodies": [body]})


def _text(n_frames: int) -> bytes:
    return ("\n".join([json.dumps(SENSOR)] + [_frame(i) for i in range(n_frames)]) + "\n").encode()


def test_a_file_that_is_not_gzip_is_a_value_error_naming_it(tmp_path: Path) -> None:
    # (gzip.BadGzipFile escaped list_sensors: a traceback from eval, and from the node at start)
    plain = tmp_path / "plain.jsonl.gz"
    plain.write_bytes(_text(3))
    with pytest.raises(ValueError, match=r"plain\.jsonl\.gz: cannot read: Not a gzipped file"):
        list_sensors(plain)
    bad_method = bytearray(gzip.compress(_text(3)))
    bad_method[2] = 9  # the header's compression method: only 8 (deflate) exists
    (tmp_path / "method.jsonl.gz").write_bytes(bytes(bad_method))
    with pytest.raises(ValueError, match=r"method\.jsonl\.gz: cannot read"):
        JsonlReplaySource(tmp_path / "method.jsonl.gz", pace="fast")


async def test_a_gzip_damaged_part_way_replays_up_to_the_damage(tmp_path: Path) -> None:
    # stored (uncompressed) deflate blocks, so that breaking the second block's header is damage part way
    packed = bytearray(gzip.compress(_text(400), compresslevel=0))
    (first_length,) = struct.unpack("<H", packed[11:13])
    packed[10 + 5 + first_length + 3] ^= 0xFF
    path = tmp_path / "broken.jsonl.gz"
    path.write_bytes(bytes(packed))
    assert [s.info.sensor_id for s in list_sensors(path)] == ["k1"]
    source = JsonlReplaySource(path, pace="fast")
    frames = [frame async for frame in source]
    assert 0 < len(frames) < 400
    assert source.stats.bad_lines == 1
    assert "is damaged here" in str(source.stats.errors[0])
    assert source.stats.errors[0].line == len(frames) + 2  # the sensor line, the frames, then the damage


async def test_a_bad_crc_keeps_every_line_and_counts_the_damage(tmp_path: Path) -> None:
    packed = bytearray(gzip.compress(_text(5)))
    (crc,) = struct.unpack("<I", packed[-8:-4])
    packed[-8:-4] = struct.pack("<I", crc ^ 1)
    path = tmp_path / "crc.jsonl.gz"
    path.write_bytes(bytes(packed))
    source = JsonlReplaySource(path, pace="fast")
    assert len([frame async for frame in source]) == 5
    assert source.stats.bad_lines == 1 and "CRC check failed" in str(source.stats.errors[0])


async def test_the_node_replays_a_file_with_lines_that_once_stopped_it(tmp_path: Path) -> None:
    # (a non-UTF-8 line refused the whole file; a 400-digit number, an unhashable topology and deep nesting
    # raised OverflowError, TypeError and RecursionError, which open_source does not catch)
    lines = _text(4).split(b"\n")
    lines[2:2] = [
        b'{"type": "frame", "sensor": "k1", "t_ns": 5, "bodies": [], "note": "\xff"}',
        _frame(10).replace("0.1", "1" + "0" * 400, 1).encode(),
        json.dumps({**SENSOR, "sensor": "k2", "topology": ["uniform"]}).encode(),
        b"[" * 100_000 + b"]" * 100_000,
    ]
    path = tmp_path / "hostile.jsonl"
    path.write_bytes(b"\n".join(lines))
    assert [s.info.sensor_id for s in list_sensors(path)] == ["k1"]
    source = JsonlReplaySource(path, pace="fast")
    assert len([frame async for frame in source]) == 4
    assert [e.line for e in source.stats.errors] == [3, 4, 5, 6]
    assert "not UTF-8 text: byte 0xff" in str(source.stats.errors[0])


def test_the_bridge_reports_a_deeply_nested_datagram() -> None:
    # (its own json.loads, before the parser's, let the RecursionError out of the source)
    decoder = BridgeDecoder(SensorRecord("k1", "kinect_v1", "uniform"))
    frames, errors = decoder.decode(b"[" * 100_000 + b"]" * 100_000, "a bridge datagram")
    assert frames == [] and len(errors) == 1 and "nested too deeply" in str(errors[0])


def test_bad_lines_are_counted_and_logged_rate_limited(caplog: pytest.LogCaptureFixture) -> None:
    report = BadLines("eval")
    with caplog.at_level(logging.WARNING, logger="mocap_node.sources.importformat"):
        for line in range(1, 251):
            report(CorruptLineError("f.jsonl", line, "not valid JSON"))
        report.log_total("f.jsonl")
    assert report.count == 250
    logged = [r.getMessage() for r in caplog.records]
    assert len(logged) == 10 + 2 + 1  # the first 10, the 100th and 200th, the total
    assert "f.jsonl:1: not valid JSON" in logged[0] and "f.jsonl:200:" in logged[11]
    assert "skipped 250 corrupt lines in all in f.jsonl" in logged[-1]


def test_eval_replay_counts_and_reports_bad_lines(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    # mocap_hub.evaluation.runner: it passed corrupt lines to `lambda error: None`, so `eval --replay` dropped them
    # without a word; now each is logged and the count is in the evaluation's JSON
    from mocap_hub.evaluation.runner import _load_replay, run_replay

    lines = _text(6).split(b"\n")
    lines[3] = b'{"type": "frame", "sensor": "k1", "t_ns": 3, "bodies": [{"id": 0, "joints_m": [[NaN, 0, 0]]}]}'
    path = tmp_path / "nan.jsonl"
    path.write_bytes(b"\n".join(lines))
    with caplog.at_level(logging.WARNING):
        data = _load_replay([path])
    assert data.bad_lines == 1 and len(data.frames) == 5
    assert f"{path}:4:" in caplog.text
    assert run_replay([path]).summary["bad_lines"] == 1


@pytest.mark.parametrize("truth", [[[1.0] * 4] * 5, [[0.0] * 4] * 4, "abc"])
def test_eval_replay_names_the_file_and_sensor_of_a_bad_known_transform(tmp_path: Path, truth: object) -> None:
    from mocap_hub.evaluation.runner import _load_replay

    path = tmp_path / "truth.jsonl"
    line = json.dumps({"type": "sensor", "sensor": "k1", "model": "kinect_v2", "topology": "uniform",
                       "truth_sensor_from_recorded": truth})  # fmt: skip
    path.write_text(line + "\n")
    with pytest.raises(ValueError, match=r"truth\.jsonl: sensor 'k1': truth_sensor_from_recorded"):
        _load_replay([path])
