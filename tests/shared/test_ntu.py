"""The NTU RGB+D `.skeleton` reader, on files written here in the dataset's real format."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from shared.errors import ReaderError
from shared.readers.ntu import NtuSequence, read_ntu_skeleton
from shared.topology import KINECT_V2, JointStatus

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "ntu_two_bodies.skeleton"
BODY_A = 72057594037931101
BODY_B = 72057594037931104


def _joint_line(xyz: np.ndarray, state: int, k: int) -> str:
    # the dataset prints floats with up to 7 significant digits, pixel coordinates too
    depth = (256 + 60 * xyz[0] / xyz[2], 212 - 60 * xyz[1] / xyz[2])
    color = (960 + 1000 * xyz[0] / xyz[2], 540 - 1000 * xyz[1] / xyz[2])
    quat = (0.1 * k, -0.2, 0.9, 0.05) if k % 4 else (0, 0, 0, 0)
    values = (*xyz, *depth, *color, *quat)
    return " ".join(f"{v:.7g}" for v in values) + f" {state}"


def _body_lines(body_id: int, joints: np.ndarray, states: np.ndarray) -> list[str]:
    lines = [f"{body_id} 0 1 1 1 1 0 0.02764003 0.05211547 2", "25"]
    lines += [_joint_line(joints[k], int(states[k]), k) for k in range(25)]
    return lines


def _skeleton(rng: np.random.Generator, offset_x: float) -> np.ndarray:
    joints = rng.normal(scale=0.3, size=(25, 3))
    joints[:, 0] += offset_x
    joints[:, 2] = 3.2 + rng.normal(scale=0.1, size=25)
    return joints


def write_ntu(
    path: Path, frames: list[list[tuple[int, np.ndarray, np.ndarray]]], newline: str = "\r\n"
) -> None:
    lines = [str(len(frames))]
    for bodies in frames:
        lines.append(str(len(bodies)))
        for body_id, joints, states in bodies:
            lines += _body_lines(body_id, joints, states)
    path.write_bytes((newline.join(lines) + newline).encode("ascii"))


def _example_frames() -> list[list[tuple[int, np.ndarray, np.ndarray]]]:
    """Four frames: no body, one body, two bodies with inferred and untracked joints, one body."""
    rng = np.random.default_rng(21)
    tracked = np.full(25, 2)
    partly = tracked.copy()
    partly[[KINECT_V2.index("WristLeft"), KINECT_V2.index("HandLeft"), KINECT_V2.index("HandTipLeft")]] = 1
    partly[KINECT_V2.index("FootRight")] = 0
    a = [_skeleton(rng, -0.4) for _ in range(4)]
    b = [_skeleton(rng, 0.6) for _ in range(4)]
    return [
        [],
        [(BODY_A, a[1], tracked)],
        [(BODY_A, a[2], tracked), (BODY_B, b[2], partly)],
        [(BODY_B, b[3], partly)],
    ]


def test_reads_the_real_format_with_crlf_two_bodies_and_inferred_joints(tmp_path: Path) -> None:
    frames = _example_frames()
    path = tmp_path / "S001C002P003R002A013.skeleton"
    write_ntu(path, frames)
    assert b"\r\n" in path.read_bytes()
    sequence = read_ntu_skeleton(path)
    assert isinstance(sequence, NtuSequence)
    assert sequence.n_frames == 4
    assert [len(f) for f in sequence.frames] == [0, 1, 2, 1]
    assert sequence.body_ids == (BODY_A, BODY_B)
    assert sequence.topology == "kinect_v2"
    assert sequence.t_frame_ns(3) == 100_000_000
    for got_frame, want_frame in zip(sequence.frames, frames, strict=True):
        for body, (body_id, joints, states) in zip(got_frame, want_frame, strict=True):
            assert body.body_id == body_id
            assert body.joints_m.shape == (25, 3)
            assert body.joints_m.dtype == np.float64
            np.testing.assert_allclose(body.joints_m, joints, rtol=1e-6, atol=1e-7)
            np.testing.assert_array_equal(body.status, states)
            assert body.status.dtype == np.int8
            assert body.tracking_state == 2
            assert body.lean_xy == pytest.approx((0.02764003, 0.05211547))
    inferred_body = sequence.frames[2][1]
    assert inferred_body.status[KINECT_V2.index("HandLeft")] == JointStatus.INFERRED
    assert inferred_body.status[KINECT_V2.index("FootRight")] == JointStatus.UNKNOWN
    assert inferred_body.depth_xy.shape == inferred_body.color_xy.shape == (25, 2)
    assert inferred_body.orientation_wxyz.shape == (25, 4)


def test_lf_line_endings_read_the_same(tmp_path: Path) -> None:
    frames = _example_frames()
    crlf, lf = tmp_path / "crlf.skeleton", tmp_path / "lf.skeleton"
    write_ntu(crlf, frames)
    write_ntu(lf, frames, newline="\n")
    a, b = read_ntu_skeleton(crlf), read_ntu_skeleton(lf)
    for fa, fb in zip(a.frames, b.frames, strict=True):
        for ba, bb in zip(fa, fb, strict=True):
            np.testing.assert_array_equal(ba.joints_m, bb.joints_m)


def test_shipped_fixture_reads() -> None:
    sequence = read_ntu_skeleton(FIXTURE)
    assert [len(f) for f in sequence.frames] == [0, 1, 2, 1]
    assert sequence.body_ids == (BODY_A, BODY_B)


def test_truncated_file_names_file_and_line(tmp_path: Path) -> None:
    path = tmp_path / "cut.skeleton"
    write_ntu(path, _example_frames())
    lines = path.read_bytes().split(b"\r\n")
    cut = 40  # inside the first body of the third frame
    path.write_bytes(b"\r\n".join(lines[:cut]) + b"\r\n")
    with pytest.raises(ReaderError, match=rf"{re.escape(str(path))}:{cut + 1}: file ends inside joint line"):
        read_ntu_skeleton(path)
    path.write_bytes(b"\r\n".join(lines[:31]))  # ends after frame 2's body count
    with pytest.raises(ReaderError, match=r"cut\.skeleton:32: file ends where a body line was expected"):
        read_ntu_skeleton(path)


@pytest.mark.parametrize(
    ("line", "replacement", "message"),
    [
        (0, "four", r":1: expected the frame count, got 'four'"),
        (3, "72057594037931101 0 1 1 1 1 0 0.02 2", r":4: body line: expected 10 values, got 9"),
        (4, "24", r":5: expected 25 joints \(Kinect v2\), got 24"),
        (10, "0.1 0.2 3.1 277 191 1036 519 0 0 0 1", r":11: joint line: expected 12 values, got 11"),
        (12, "0.1 0.2 x 277 191 1036 519 0 0 0 1 2", r":13: joint line: not a number"),
        (13, "0.1 nan 3.1 277 191 1036 519 0 0 0 1 2", r":14: joint line: a value is not finite"),
        (14, "0.1 0.2 3.1 277 191 1036 519 0 0 0 1 3", r":15: joint trackingState must be 0, 1 or 2, got 3"),
        # millimetres, or garbage: the JSON Lines reader's 100 m limit (both were once accepted silently)
        (15, "2500 0.2 3.1 277 191 1036 519 0 0 0 1 2", r":16: joint x, y, z must be within 100 m"),
        (16, "0.1 1e300 3.1 277 191 1036 519 0 0 0 1 2", r":17: joint x, y, z must be within 100 m"),
        # a count too long for int() (a ValueError naming neither file nor line)
        (0, "9" * 5000, r":1: expected the frame count, got '9999"),
        (2, "one", r":3: expected a body count, got 'one'"),
    ],
)
def test_corrupt_values_name_their_line(tmp_path: Path, line: int, replacement: str, message: str) -> None:
    path = tmp_path / "bad.skeleton"
    write_ntu(path, _example_frames())
    lines = path.read_bytes().decode().split("\r\n")
    lines[line] = replacement
    path.write_bytes("\r\n".join(lines).encode())
    with pytest.raises(ReaderError, match=r"bad\.skeleton" + message):
        read_ntu_skeleton(path)


def test_data_after_the_declared_frames_is_an_error(tmp_path: Path) -> None:
    path = tmp_path / "long.skeleton"
    write_ntu(path, _example_frames())
    lines = path.read_bytes().decode().split("\r\n")
    lines[0] = "3"
    path.write_bytes("\r\n".join(lines).encode())
    with pytest.raises(ReaderError, match=r"long\.skeleton:\d+: more data after the 3 frames"):
        read_ntu_skeleton(path)


def test_missing_file_names_the_file(tmp_path: Path) -> None:
    with pytest.raises(ReaderError, match=r"none\.skeleton"):
        read_ntu_skeleton(tmp_path / "none.skeleton")


if __name__ == "__main__":  # regenerate the shipped fixture
    write_ntu(FIXTURE, _example_frames())


def test_keep_partial_keeps_the_frames_before_the_damage(tmp_path: Path) -> None:
    # (the node replays what a cut or damaged file holds, as it does a truncated MCAP; strict reading is the default)
    path = tmp_path / "cut.skeleton"
    write_ntu(path, _example_frames())
    whole = read_ntu_skeleton(path)
    lines = path.read_bytes().split(b"\r\n")
    path.write_bytes(b"\r\n".join(lines[:40]) + b"\r\n")  # inside the first body of the third frame
    partial = read_ntu_skeleton(path, keep_partial=True)
    assert len(partial.frames) == 2 and partial.damaged is not None and "file ends inside" in partial.damaged
    for a, b in zip(partial.frames, whole.frames, strict=False):
        assert [body.body_id for body in a] == [body.body_id for body in b]
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x.joints_m, y.joints_m)
    assert whole.damaged is None
    path.write_bytes(lines[0] + b"\r\n")  # the frame count and not even one frame
    with pytest.raises(ReaderError, match="file ends"):
        read_ntu_skeleton(path, keep_partial=True)
