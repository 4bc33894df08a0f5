"""NTU RGB+D `.skeleton` files: Kinect v2 skeletons, one file per camera and recording.

The format, as the dataset's own reader (read_skeleton.m) parses it, every value separated by spaces:

    <frame count>
    per frame:  <body count>                      (0, 1, 2 or more)
      per body: bodyID clipedEdges handLeftConfidence handLeftState handRightConfidence handRightState
                isResticted leanX leanY trackingState                                        (10 values)
                <joint count>                                                                (25)
                per joint: x y z depthX depthY colorX colorY orientationW orientationX orientationY orientationZ
                           trackingState                                                     (12 values)

x, y, z are Kinect v2 camera space: metres, +X to the sensor's left, +Y up, +Z out of the sensor, the project's own
convention, so positions are kept as they are. trackingState is the SDK's NotTracked 0 / Inferred 1 / Tracked 2
(shared.topology.JointStatus). Joints in the Kinect v2 SDK order (shared.topology.KINECT_V2). Real files use CRLF
line endings; both CRLF and LF are read. The recordings are 30 Hz; the files carry no timestamps.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from shared.errors import ReaderError
from shared.readers.jsonl import MAX_COORDINATE_M
from shared.topology import KINECT_V2

#: NTU RGB+D was recorded at the Kinect v2's 30 Hz; frame i is at i / 30 s.
NTU_RATE_HZ = 30.0
_BODY_VALUES = 10
_JOINT_VALUES = 12


@dataclass(frozen=True, eq=False)
class NtuBody:
    """One body of one frame.

    body_id: the Kinect's 64-bit tracking id. joints_m: (25, 3) float64 camera space, metres, KINECT_V2 order.
    status: (25,) int8 trackingState (0 not tracked, 1 inferred, 2 tracked). depth_xy, color_xy: (25, 2) pixel
    coordinates in the depth and colour images. orientation_wxyz: (25, 4) joint orientation quaternions.
    tracking_state: the body's own trackingState; lean_xy: (2,) the SDK's lean values; clipped_edges: bit field.
    """

    body_id: int
    joints_m: npt.NDArray[np.float64]
    status: npt.NDArray[np.int8]
    depth_xy: npt.NDArray[np.float64]
    color_xy: npt.NDArray[np.float64]
    orientation_wxyz: npt.NDArray[np.float64]
    tracking_state: int
    lean_xy: tuple[float, float]
    clipped_edges: int


@dataclass(frozen=True, eq=False)
class NtuSequence:
    """A whole `.skeleton` file: frames[i] holds the bodies seen in frame i (possibly none)."""

    path: str
    frames: tuple[tuple[NtuBody, ...], ...]
    rate_hz: float = NTU_RATE_HZ
    topology: str = KINECT_V2.name
    #: read with keep_partial: why reading stopped before the end (the frames before it are all here), else None
    damaged: str | None = None

    @property
    def n_frames(self) -> int:
        return len(self.frames)

    def t_frame_ns(self, index: int) -> int:
        """The time of frame `index` from the start of the recording, in ns (the files have no timestamps)."""
        return round(index * 1e9 / self.rate_hz)

    @property
    def body_ids(self) -> tuple[int, ...]:
        """Every body id in the file, in order of first appearance."""
        return tuple(dict.fromkeys(body.body_id for frame in self.frames for body in frame))


class _Lines:
    """The file's non-blank lines with their 1-based line numbers, consumed in order."""

    def __init__(self, path: str, text: str) -> None:
        self.path = path
        self.lines = [(i + 1, line) for i, line in enumerate(text.splitlines()) if line.strip()]
        self.pos = 0
        self.last_line = len(text.splitlines())

    def error(self, line: int, message: str) -> ReaderError:
        return ReaderError(f"{self.path}:{line}: {message}")

    def next(self, what: str) -> tuple[int, list[str]]:
        if self.pos >= len(self.lines):
            raise self.error(self.last_line + 1, f"file ends where {what} was expected")
        number, text = self.lines[self.pos]
        self.pos += 1
        return number, text.split()

    def count(self, what: str) -> tuple[int, int]:
        number, tokens = self.next(what)
        # (int() refuses strings of over 4300 digits with a ValueError that names no file; no count is that long)
        if len(tokens) != 1 or not tokens[0].isdigit() or len(tokens[0]) > 18:
            raise self.error(number, f"expected {what}, got {' '.join(tokens)[:40]!r}")
        return number, int(tokens[0])

    def block(self, rows: int, columns: int, what: str) -> tuple[int, npt.NDArray[np.float64]]:
        """The next `rows` lines as a (rows, columns) float array; the first line's number."""
        if self.pos + rows > len(self.lines):
            raise self.error(self.last_line + 1, f"file ends inside {what}")
        chunk = self.lines[self.pos : self.pos + rows]
        self.pos += rows
        values: list[list[str]] = []
        for number, text in chunk:
            tokens = text.split()
            if len(tokens) != columns:
                raise self.error(number, f"{what}: expected {columns} values, got {len(tokens)}")
            values.append(tokens)
        try:
            array = np.array(values, dtype=np.float64)
        except ValueError:
            for number, text in chunk:
                try:
                    np.array(text.split(), dtype=np.float64)
                except ValueError:
                    raise self.error(number, f"{what}: not a number in {text.strip()!r}") from None
            raise  # pragma: no cover - the loop above finds the line
        finite = np.isfinite(array).all(axis=1)
        if not finite.all():
            raise self.error(chunk[int(np.argmin(finite))][0], f"{what}: a value is not finite")
        return chunk[0][0], array


def _read_body(lines: _Lines) -> NtuBody:
    number, tokens = lines.next("a body line")
    if len(tokens) != _BODY_VALUES:
        raise lines.error(number, f"body line: expected {_BODY_VALUES} values, got {len(tokens)}")
    try:
        body_id = int(tokens[0])
        clipped_edges = int(tokens[1])
        tracking_state = int(tokens[9])
        lean_xy = (float(tokens[7]), float(tokens[8]))
    except ValueError:
        raise lines.error(number, f"body line: bad value in {' '.join(tokens)!r}") from None
    joint_line, n_joints = lines.count("the joint count")
    if n_joints != KINECT_V2.n_joints:
        raise lines.error(joint_line, f"expected {KINECT_V2.n_joints} joints (Kinect v2), got {n_joints}")
    first, values = lines.block(n_joints, _JOINT_VALUES, "joint line")
    states = values[:, 11]
    bad = (states != np.round(states)) | (states < 0) | (states > 2)
    if bad.any():
        raise lines.error(
            first + int(np.argmax(bad)), f"joint trackingState must be 0, 1 or 2, got {states[bad][0]}"
        )
    # the JSON Lines reader's limit: a joint farther than that is millimetres (or garbage), not metres
    too_far = (np.abs(values[:, 0:3]) > MAX_COORDINATE_M).any(axis=1)
    if too_far.any():
        row = int(np.argmax(too_far))
        raise lines.error(
            first + row,
            f"joint x, y, z must be within {MAX_COORDINATE_M:g} m (camera space, metres), got {values[row, 0:3].tolist()}",
        )
    return NtuBody(
        body_id=body_id,
        joints_m=values[:, 0:3].copy(),
        status=states.astype(np.int8),
        depth_xy=values[:, 3:5].copy(),
        color_xy=values[:, 5:7].copy(),
        orientation_wxyz=values[:, 7:11].copy(),
        tracking_state=tracking_state,
        lean_xy=lean_xy,
        clipped_edges=clipped_edges,
    )


def _read_frames(lines: _Lines) -> Iterator[tuple[NtuBody, ...]]:
    _, n_frames = lines.count("the frame count")
    for _ in range(n_frames):
        _, n_bodies = lines.count("a body count")
        yield tuple(_read_body(lines) for _ in range(n_bodies))
    if lines.pos < len(lines.lines):
        number, text = lines.lines[lines.pos]
        raise lines.error(
            number, f"more data after the {n_frames} frames the file declares: {text.strip()[:40]!r}"
        )


def read_ntu_skeleton(path: str | Path, *, keep_partial: bool = False) -> NtuSequence:
    """Read an NTU RGB+D `.skeleton` file. Raises ReaderError naming the file and the line on anything malformed,
    a file that ends early included.

    keep_partial: keep the frames before the first malformed one instead (the format has no markers to find the
    next good frame from), with the reason in `damaged`; ReaderError still if not even one frame reads."""
    name = str(path)
    try:
        text = Path(path).read_text(encoding="ascii")
    except (OSError, UnicodeDecodeError) as exc:
        raise ReaderError(f"{name}: cannot read: {exc}") from exc
    frames: list[tuple[NtuBody, ...]] = []
    try:
        frames.extend(_read_frames(_Lines(name, text)))
    except ReaderError as exc:
        if not keep_partial or not frames:
            raise
        return NtuSequence(path=name, frames=tuple(frames), damaged=str(exc))
    return NtuSequence(path=name, frames=tuple(frames))
