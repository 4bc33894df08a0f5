"""Replay recorded sensor frames from a file, paced by their timestamps or as fast as possible.

Formats:
- the JSON Lines import format (docs/, shared.readers.jsonl), `.jsonl` or gzipped `.jsonl.gz`. One file may hold
  several sensors; a source replays one of them, chosen by id (`list_sensors(path)` tells which there are).
- NTU RGB+D `.skeleton` files (shared.readers.ntu), one file per sensor: Kinect v2 joints at 30 Hz, no timestamps
  in the file, so frame i is at i / 30 s.
- the hub's own recordings (MCAP): mocap_node.sources.recording, paced the same way (it builds on _PacedReplay).

Pacing: `pace="realtime"` yields each frame when its time comes, with the file's time base shifted onto this
host's clock: t_capture_ns = t_file_ns + (start_ns - t_anchor_ns), where t_anchor_ns is the first frame line's
time in the file (whatever its sensor) and start_ns is when replay starts (`now_ns()`, time.time_ns by default,
unless given; `sleep` waits, asyncio.sleep by default; both injectable). Sources replaying different sensors of
one file therefore keep the file's relative timing, exactly so when they are given the same `start_ns` (several
node processes: pass them one start time). `pace="fast"` yields frames as fast as the consumer takes them, with
the file's own timestamps. `loop=True` starts over at the end, every time moving on by the whole file's span
(first to last frame, all sensors) plus one frame period, so times keep increasing and sensors stay paired.
The file is read in a worker thread, a batch of frames at a time, so the event loop only paces.

A corrupt line is logged with the file and line number (ReaderError), counted in `stats.bad_lines`, kept in
`stats.errors` (the first 100), and skipped: the rest still plays.
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from mocap_node.sources.base import BodyObservation, SensorFrame, SensorInfo
from mocap_node.sources.importformat import (
    BadLines,
    SensorDescription,
    frame_records,
    list_sensors,
    sensor_frame,
)
from shared.errors import CorruptLineError, ReaderError
from shared.readers import ntu
from shared.readers.jsonl import FrameRecord, read_jsonl
from shared.topology import KINECT_V2

__all__ = ["JsonlReplaySource", "NtuReplaySource", "ReplayStats", "SensorDescription", "list_sensors"]

log = logging.getLogger(__name__)

Pace = Literal["realtime", "fast"]
PACES = ("realtime", "fast")
_MAX_KEPT_ERRORS = 100
_READ_BATCH = 32  # frames read from the file per trip to the worker thread


@dataclass
class ReplayStats:
    frames: int = 0
    bad_lines: int = 0
    loops: int = 0
    errors: list[CorruptLineError] = field(default_factory=list)


def _validate_pace(pace: str) -> Pace:
    if pace not in PACES:
        raise ValueError(f"replay: pace must be one of {PACES}, got {pace!r}")
    return pace  # type: ignore[return-value]


class _PacedReplay:
    """What both file formats share: pacing, looping, the time shift and the counters."""

    def __init__(
        self,
        info: SensorInfo,
        pace: str,
        loop: bool,
        start_ns: int | None,
        now_ns: Callable[[], int],
        sleep: Callable[[float], Awaitable[object]],
    ) -> None:
        self._info = info
        self._sleep = sleep
        self._pace = _validate_pace(pace)
        self._loop = loop
        self._start_ns = start_ns
        self._now_ns = now_ns
        self._closed = False
        self.stats = ReplayStats()

    @property
    def info(self) -> SensorInfo:
        return self._info

    def _file_frames(self) -> Iterator[SensorFrame]:
        """This sensor's frames with the file's own times (a fresh pass over the file per call)."""
        raise NotImplementedError

    def _anchor_ns(self) -> int:
        """The file's time origin for pacing (the first frame line's time)."""
        raise NotImplementedError

    def _span_ns(self) -> int:
        """The whole file's span, first frame to last, over all its sensors (for looping)."""
        raise NotImplementedError

    def _time_base_ns(self) -> int:
        """What puts this sensor's own times on the file's common time base for realtime pacing (0 when the file's
        times already share one clock; a recording of several node clocks puts each on the hub's)."""
        return 0

    def __aiter__(self) -> AsyncIterator[SensorFrame]:
        return self._frames()

    async def _frames(self) -> AsyncIterator[SensorFrame]:
        # span and anchor may read the whole file: in the worker thread too
        span_ns = await asyncio.to_thread(self._span_ns) if self._loop else 0
        loop_shift_ns = span_ns + round(1e9 / self._info.rate_hz) if self._loop else 0
        shift_ns = 0
        if self._pace == "realtime":
            anchor_ns = await asyncio.to_thread(self._anchor_ns)
            start_ns = self._now_ns() if self._start_ns is None else self._start_ns
            shift_ns = start_ns - anchor_ns + self._time_base_ns()
        while not self._closed:
            n_frames = 0
            file_frames = self._file_frames()
            try:
                while True:
                    # the file is read in a worker thread, a batch at a time: the event loop only paces
                    batch = await asyncio.to_thread(list, itertools.islice(file_frames, _READ_BATCH))
                    for frame in batch:
                        if self._closed:
                            return
                        n_frames += 1
                        t_ns = frame.t_capture_ns + shift_ns
                        if self._pace == "realtime":
                            wait_ns = t_ns - self._now_ns()
                            if wait_ns > 0:
                                await self._sleep(wait_ns / 1e9)
                        else:
                            await asyncio.sleep(0)  # let the consumer's loop breathe between frames
                        self.stats.frames += 1
                        yield SensorFrame(
                            sensor_id=self._info.sensor_id,
                            t_capture_ns=t_ns,
                            bodies=frame.bodies,
                            tilt_deg=frame.tilt_deg,
                        )
                    if len(batch) < _READ_BATCH:
                        break
            finally:
                close = getattr(file_frames, "close", None)
                if close is not None:
                    close()
            if not self._loop:
                return
            if n_frames == 0:
                if self.stats.loops == 0:
                    return  # (a file with no frame for this sensor ends at once: the agent says why)
                # The file changed under a looping replay (replaced, emptied, spoilt): an error, so that a
                # supervisor restarting on failure restarts the node (it once ended "source ended", exit 0).
                raise ReaderError(f"replay of {self._info.sensor_id}: no frame on pass {self.stats.loops + 1} of a "
                                  f"looping replay: was the file replaced or damaged?")
            self.stats.loops += 1
            shift_ns += loop_shift_ns

    async def aclose(self) -> None:
        self._closed = True


def choose_sensor(kind: str, path: Path, sensor_id: str | None, known: Iterable[str]) -> str:
    """The sensor a file replays: `sensor_id`, or the only one the file holds; ValueError naming the choices."""
    names = sorted(known)
    if sensor_id is None:
        if len(names) != 1:
            raise ValueError(f"{kind}: {path} holds sensors {names}; choose one with FILE#SENSOR_ID")
        return names[0]
    if sensor_id not in names:
        raise ValueError(f"{kind}: {path} has no sensor {sensor_id!r}; it holds {names}")
    return sensor_id


class JsonlReplaySource(_PacedReplay):
    """One sensor of a JSON Lines import file (`.jsonl` or `.jsonl.gz`) as a SkeletonSource.

    sensor_id: which sensor to replay; may be omitted when the file holds just one.
    """

    def __init__(
        self,
        path: str | Path,
        sensor_id: str | None = None,
        *,
        pace: str = "realtime",
        loop: bool = False,
        start_ns: int | None = None,
        now_ns: Callable[[], int] = time.time_ns,
        sleep: Callable[[float], Awaitable[object]] = asyncio.sleep,
    ) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"replay: {self.path} is a folder, not a file" if self.path.is_dir() else f"replay: no such file {self.path}")
        self.sensors = {s.info.sensor_id: s for s in list_sensors(self.path)}
        self.sensor = self.sensors[choose_sensor("replay", self.path, sensor_id, self.sensors)]
        super().__init__(self.sensor.info, pace, loop, start_ns, now_ns, sleep)
        self._bad_lines = BadLines("replay")

    def _anchor_ns(self) -> int:
        for record in read_jsonl(self.path, on_error=lambda error: None):
            if isinstance(record, FrameRecord):
                return record.t_ns
        return 0

    def _span_ns(self) -> int:
        times = [record.t_ns for record in frame_records(self.path, on_error=lambda error: None)]
        return max(times) - times[0] if times else 0

    def _file_frames(self) -> Iterator[SensorFrame]:
        for record in frame_records(self.path, on_error=self._bad_line):
            if record.sensor == self._info.sensor_id:
                yield sensor_frame(record)

    def _bad_line(self, error: CorruptLineError) -> None:
        if len(self.stats.errors) < _MAX_KEPT_ERRORS:
            self.stats.errors.append(error)
        self._bad_lines(error)  # (counted and logged, rate-limited)
        self.stats.bad_lines = self._bad_lines.count


class NtuReplaySource(_PacedReplay):
    """One NTU RGB+D `.skeleton` file (one camera) as a SkeletonSource: Kinect v2 joints at 30 Hz.

    sensor_id defaults to the file's camera, e.g. "ntu_C001" for S001C001P001R001A001.skeleton. Frame i is at
    t0_ns + i / 30 s in the file's time base (t0_ns = 0 unless given). The file is read whole when the source is
    made, so a malformed file fails here with a ReaderError naming the file and line (NTU's nested counts leave
    no way to skip a bad line and stay in step).
    """

    def __init__(
        self,
        path: str | Path,
        sensor_id: str | None = None,
        *,
        pace: str = "realtime",
        loop: bool = False,
        start_ns: int | None = None,
        t0_ns: int = 0,
        now_ns: Callable[[], int] = time.time_ns,
        sleep: Callable[[float], Awaitable[object]] = asyncio.sleep,
    ) -> None:
        self.path = Path(path)
        self.sequence = ntu.read_ntu_skeleton(self.path, keep_partial=True)
        if self.sequence.damaged:
            log.warning("ntu: replaying the %d frames before the damage: %s", len(self.sequence.frames),
                        self.sequence.damaged)
        camera = (
            self.path.name[4:8] if len(self.path.name) >= 8 and self.path.name[4] == "C" else self.path.stem
        )
        info = SensorInfo(
            sensor_id=sensor_id or f"ntu_{camera}",
            model="kinect_v2",
            topology=KINECT_V2.name,
            rate_hz=self.sequence.rate_hz,
            fov_deg=(70.6, 60.0),
            depth_range_m=(0.5, 4.5),
        )
        self._t0_ns = t0_ns
        super().__init__(info, pace, loop, start_ns, now_ns, sleep)

    def _anchor_ns(self) -> int:
        return self._t0_ns

    def _span_ns(self) -> int:
        return self.sequence.t_frame_ns(max(self.sequence.n_frames - 1, 0))

    def _file_frames(self) -> Iterator[SensorFrame]:
        for index, bodies in enumerate(ntu_bodies(self.sequence)):
            yield SensorFrame(
                sensor_id=self._info.sensor_id,
                t_capture_ns=self._t0_ns + self.sequence.t_frame_ns(index),
                bodies=bodies,
            )


def ntu_bodies(sequence: ntu.NtuSequence) -> Iterator[tuple[BodyObservation, ...]]:
    """The bodies of each frame of an NTU sequence, in frame order.

    The Kinect's 64-bit tracking ids become small ones, 0, 1, ... in order of first appearance in the file.
    """
    small_id = {body_id: index for index, body_id in enumerate(sequence.body_ids)}
    for frame in sequence.frames:
        yield tuple(
            BodyObservation(body_id=small_id[body.body_id], joints_m=body.joints_m, status=body.status)
            for body in frame
        )
