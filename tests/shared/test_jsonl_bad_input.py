"""The JSON Lines reader on hostile input: every line that once crashed the parser, stopped the whole file or was
dropped unseen is now one skipped, reported line, and a damaged gzip keeps what came before the damage."""

from __future__ import annotations

import gzip
import json
import struct
from pathlib import Path

import pytest

from shared.errors import CorruptLineError, ReaderError
from shared.readers.jsonl import FrameRecord, JsonlParser, load_jsonl, read_jsonl

T0_NS = 1_700_000_000_000_000_000
SENSOR = {"type": "sensor", "sensor": "k1", "model": "kinect_v1", "topology": "uniform", "rate_hz": 30}


def _frame(i: int, x_m: object = 0.1) -> dict[str, object]:
    joints = [[x_m, 0.2, 2.5]] + [[0.1, 0.2, 2.5]] * 19
    return {"type": "frame", "sensor": "k1", "t_ns": T0_NS + i * 33_333_333,
            "bodies": [{"id": 0, "joints_m": joints, "states": [2] * 20}]}  # fmt: skip


def _lines(n_frames: int = 5) -> list[bytes]:
    return [json.dumps(SENSOR).encode()] + [json.dumps(_frame(i)).encode() for i in range(n_frames)]


def _write(path: Path, lines: list[bytes]) -> Path:
    data = b"\n".join(lines) + b"\n"
    path.write_bytes(gzip.compress(data) if path.suffix == ".gz" else data)
    return path


def test_a_byte_order_mark_on_the_first_line_is_ignored(tmp_path: Path) -> None:
    # (it made the sensor line invalid JSON, and so dropped every frame of that sensor)
    lines = _lines()
    lines[0] = b"\xef\xbb\xbf" + lines[0]
    contents = load_jsonl(_write(tmp_path / "bom.jsonl", lines))
    assert contents.errors == ()
    assert list(contents.sensors) == ["k1"] and len(contents.frames) == 5


def test_a_line_that_is_not_utf8_is_one_bad_line(tmp_path: Path) -> None:
    # (it refused the whole file, without naming the file or the line)
    lines = _lines()
    lines[3] = lines[3][:20] + b"\xff" + lines[3][20:]
    for name in ("latin.jsonl", "latin.jsonl.gz"):
        path = _write(tmp_path / name, lines)
        contents = load_jsonl(path)
        assert [e.line for e in contents.errors] == [4]
        assert str(contents.errors[0]).startswith(f"{path}:4: not UTF-8 text: byte 0xff")
        assert len(contents.frames) == 4


def test_a_gzip_with_a_bad_crc_keeps_its_lines_and_reports_the_damage(tmp_path: Path) -> None:
    # (every byte decompresses and only the trailer is wrong: once refused whole)
    path = _write(tmp_path / "crc.jsonl.gz", _lines())
    data = bytearray(path.read_bytes())
    (crc,) = struct.unpack("<I", data[-8:-4])
    data[-8:-4] = struct.pack("<I", crc ^ 1)
    path.write_bytes(bytes(data))
    contents = load_jsonl(path)
    assert len(contents.frames) == 5
    assert [e.line for e in contents.errors] == [7]  # the first line not read
    assert "is damaged here (CRC check failed" in str(contents.errors[0])


def test_bytes_after_the_gzip_stream_keep_its_lines(tmp_path: Path) -> None:
    path = _write(tmp_path / "tail.jsonl.gz", _lines())
    path.write_bytes(path.read_bytes() + b"garbage")
    contents = load_jsonl(path)
    assert len(contents.frames) == 5 and len(contents.errors) == 1


def test_a_file_that_is_not_gzip_at_all_is_a_reader_error_naming_it(tmp_path: Path) -> None:
    path = tmp_path / "plain.jsonl.gz"
    path.write_bytes(b"\n".join(_lines()))
    with pytest.raises(ReaderError, match=r"plain\.jsonl\.gz: cannot read: Not a gzipped file"):
        list(read_jsonl(path))


@pytest.mark.parametrize(
    ("line", "message"),
    [
        # 400-digit integers: OverflowError in the finite-number check
        (json.dumps(_frame(9, x_m=10**400)), "each joint must be [x, y, z] of finite numbers"),
        (json.dumps({**SENSOR, "sensor": "k2", "rate_hz": 10**400}), "rate_hz must be a number"),
        (json.dumps({**SENSOR, "sensor": "k2", "tilt_deg": [10**400, 0]}), "tilt_deg must be [number, number]"),
        (json.dumps({**_frame(9), "tilt_deg": [0, -(10**400)]}), "tilt_deg must be [number, number]"),
        # unhashable topologies: TypeError from `topology not in TOPOLOGIES`
        (json.dumps({**SENSOR, "sensor": "k2", "topology": ["uniform"]}), "unknown topology ['uniform']"),
        (json.dumps({**SENSOR, "sensor": "k2", "topology": {"a": 1}}), "unknown topology {'a': 1}"),
        # RecursionError in json itself
        ("[" * 100_000 + "]" * 100_000, "nested too deeply"),
        ('{"type": "frame", "bodies": ' + "[" * 100_000 + "]" * 100_000 + "}", "nested too deeply"),
        # a lone surrogate is valid JSON, but not UTF-8: writing eval's JSON output crashed on it
        (json.dumps({**SENSOR, "sensor": "\ud800"}), "sensor must be a non-empty string of printable text"),
        (json.dumps({**SENSOR, "sensor": "k2", "model": "m\ud800"}), "model must be a non-empty string"),
        (json.dumps({**SENSOR, "sensor": "k\n2"}), "sensor must be a non-empty string of printable text"),
        (json.dumps({**SENSOR, "sensor": "k" * 65}), "at most 64 UTF-8 bytes"),  # the wire protocol's limit
        (json.dumps({**SENSOR, "sensor": "rack1/k2"}), "without '/'"),  # a HELLO's sensor id has none
        # a body id the wire protocol cannot carry (uint64) once ended the whole evaluation
        (json.dumps({**_frame(9), "bodies": [{**_frame(9)["bodies"][0], "id": 2**64}]}),  # type: ignore[index]
         "id must be a non-negative integer below 2**64"),
    ],
)
def test_values_that_crashed_the_parser_are_one_bad_line(tmp_path: Path, line: str, message: str) -> None:
    lines = _lines()
    lines.insert(3, line.encode())  # (json.dumps writes a surrogate as the escape \ud800: plain ASCII)
    contents = load_jsonl(_write(tmp_path / "hostile.jsonl", lines))
    assert [e.line for e in contents.errors] == [4], contents.errors
    assert message in str(contents.errors[0])
    assert list(contents.sensors) == ["k1"] and len(contents.frames) == 5  # the rest still reads


def test_the_parser_refuses_a_surrogate_id_on_a_single_line_too() -> None:
    parser = JsonlParser("bridge datagram")
    with pytest.raises(CorruptLineError, match="printable"):
        parser.parse(json.dumps({**SENSOR, "sensor": "\udcff"}), 1)
    assert parser.parse(json.dumps({**SENSOR, "sensor": "kinect-links-ü"}), 2) is not None  # any printable text
    assert isinstance(parser.parse(json.dumps({**_frame(0), "sensor": "kinect-links-ü"}), 3), FrameRecord)
