"""Replay of the hub's own recordings (MCAP, mocap_hub.recording): one sensor's FRAME packets as a SkeletonSource.

The hub records every message a node sent, the wire bytes as received, under `/raw/<sensor_id>/<TYPE>`
(docs/api.md, "Recordings"). This source reads one sensor's FRAME packets in file order, decodes them with
shared.protocol and rebuilds each body's uniform skeleton by forward kinematics (shared.packets.rebuild_bodies)
with the bone lengths the packet itself measured, default adult lengths (shared.kinematics.default_bone_lengths)
where it measured none: joints of valid bones at their bone length along the sent direction, the others at the
raw position sent (NaN when UNKNOWN), each with the status the node sent. Frames are in the uniform topology, in
the sensor's own camera frame, and the SensorInfo is the one the sensor's HELLO in the recording gave (model, rate,
tilt, field of view).

Pacing as for the JSON Lines replay (mocap_node.sources.replay): pace="realtime" yields each frame when its time
comes, the recording's time base shifted so that its first frame plays at start_ns; pace="fast" yields frames as
fast as the consumer takes them, with the recorded capture times; loop=True starts over, every time moving on by
the recording's span plus one frame period. A recording holds several node clocks, so for realtime pacing each
sensor's capture times are put on the hub's receive clock by the least (receive - capture) time of its frames
(its clock offset plus the quickest delivery): sensors replayed from one recording with one start_ns keep the
relative timing the hub saw. Within a sensor, frames are paced by their own capture times.

A truncated recording (a hub that stopped mid-recording) plays up to its last complete chunk; the reason is
logged and kept in `stats.truncated`. An undecodable packet is logged, counted in `stats.bad_packets` and skipped.
Opening a source reads the whole recording once (sensors, times; read_contents), like the JSON Lines replay, but
decodes only each sensor's HELLO, first frames and last frame; playing reads it in a worker thread.
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import time
from collections.abc import Awaitable, Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mocap_hub.recording import RecordingReader  # mcap and numpy only: no web stack on a node
from mocap_node.sources.base import BodyObservation, SensorFrame, SensorInfo
from mocap_node.sources.replay import ReplayStats, _PacedReplay, choose_sensor
from shared import protocol
from shared.errors import ProtocolError
from shared.kinematics import default_bone_lengths
from shared.packets import rebuild_bodies
from shared.topology import UNIFORM, JointStatus

__all__ = [
    "OFFSET_FRAMES",
    "RecordedSensor",
    "RecordingContents",
    "RecordingReplaySource",
    "RecordingStats",
    "read_contents",
    "recording_sensors",
    "sensor_frame",
    "sensor_frames",
]

log = logging.getLogger(__name__)

_WARN_FIRST = 10  # warn for the first few bad packets of a recording, then every 100th
_DEFAULT_RATE_HZ = 30.0
_REBUILD_BATCH = 32  # frames rebuilt together
#: frames per sensor decoded when a recording is opened, for its clock offset (10 s at 30 Hz); the rest are counted
OFFSET_FRAMES = 300


@dataclass(frozen=True)
class RecordedSensor:
    """One sensor of a recording.

    info: from its (first) HELLO, topology "uniform" (what the replay yields); model "unknown" if the recording
    holds no HELLO of it. frames: its FRAME packets (one that does not decode is skipped when played).
    first/last_capture_ns: on the node's clock (None without frames). hub_minus_node_ns: the least (hub receive -
    capture) time over its first OFFSET_FRAMES frames and its last: the node clock's offset from the hub's plus
    the quickest delivery (None without frames); a drifting node clock drifts from it over a long recording.
    """

    info: SensorInfo
    frames: int = 0
    first_capture_ns: int | None = None
    last_capture_ns: int | None = None
    hub_minus_node_ns: int | None = None

    @property
    def first_hub_ns(self) -> int | None:
        """The first frame's capture time on the hub's clock (see hub_minus_node_ns)."""
        if self.first_capture_ns is None or self.hub_minus_node_ns is None:
            return None
        return self.first_capture_ns + self.hub_minus_node_ns

    @property
    def last_hub_ns(self) -> int | None:
        if self.last_capture_ns is None or self.hub_minus_node_ns is None:
            return None
        return self.last_capture_ns + self.hub_minus_node_ns


@dataclass(frozen=True)
class RecordingContents:
    """What a recording holds. sensors: by id, in order of first appearance. truncated: why reading stopped
    early (None when the file is whole). bad_packets: packets decoded at opening that did not decode (see
    read_contents; a source counts every one it skips in its stats)."""

    path: Path
    sensors: dict[str, RecordedSensor]
    truncated: str | None = None
    bad_packets: int = 0

    @property
    def first_hub_ns(self) -> int | None:
        """The earliest frame over all sensors, on the hub's clock: the recording's time origin for pacing."""
        times = [s.first_hub_ns for s in self.sensors.values() if s.first_hub_ns is not None]
        return min(times) if times else None

    @property
    def span_ns(self) -> int:
        """First frame to last over all sensors, on the hub's clock (0 without frames)."""
        first = self.first_hub_ns
        times = [s.last_hub_ns for s in self.sensors.values() if s.last_hub_ns is not None]
        return max(times) - first if times and first is not None else 0


@dataclass
class RecordingStats(ReplayStats):
    """ReplayStats plus what only a recording has: undecodable packets, and a truncated tail."""

    bad_packets: int = 0
    truncated: str | None = None


def _decoded_packets(
    reader: RecordingReader, sensor_id: str, on_bad: Callable[[str, ProtocolError], None]
) -> Iterator[tuple[int, protocol.Frame]]:
    """(hub receive time, frame) of one sensor's FRAME packets in the recording, in file order."""
    for message in reader.messages():
        if message.kind != "packet" or message.type != b"FRAME" or message.sensor_id != sensor_id:
            continue
        try:
            decoded = protocol.decode([message.type, message.data])
        except ProtocolError as exc:
            on_bad(message.sensor_id, exc)
            continue
        if isinstance(decoded, protocol.Frame):
            yield message.log_time_ns, decoded


def _info_from_hello(sensor_id: str, hello: protocol.Hello | None) -> SensorInfo:
    if hello is None:
        return SensorInfo(
            sensor_id=sensor_id, model="unknown", topology=UNIFORM.name, rate_hz=_DEFAULT_RATE_HZ
        )
    return SensorInfo(
        sensor_id=sensor_id,
        model=hello.sensor_model,
        topology=UNIFORM.name,
        rate_hz=hello.rate_hz,
        fov_deg=hello.fov_deg,
        depth_range_m=hello.depth_range_m,
        tilt_deg=hello.tilt_deg,
    )


@dataclass
class _Tally:
    """What read_contents keeps of one sensor while it reads."""

    hello: protocol.Hello | None = None
    frames: int = 0
    decoded: int = 0
    first_capture_ns: int | None = None
    last_capture_ns: int | None = None
    hub_minus_node_ns: int | None = None
    last_packet: tuple[int, bytes] | None = None  # (hub receive time, body) of the last FRAME not yet decoded

    def add_frame(self, t_hub_ns: int, frame: protocol.Frame) -> None:
        t_ns = frame.t_capture_ns
        if self.first_capture_ns is None:
            self.first_capture_ns = t_ns
        self.last_capture_ns = t_ns
        offset = t_hub_ns - t_ns
        self.hub_minus_node_ns = (
            offset if self.hub_minus_node_ns is None else min(self.hub_minus_node_ns, offset)
        )


def _decode(kind: bytes, body: bytes) -> protocol.Message | None:
    try:
        return protocol.decode([kind, body])
    except ProtocolError:
        return None


def read_contents(path: str | Path) -> RecordingContents:
    """Read a whole recording once: its sensors, their frame counts and times. A truncated file is read up to
    its last complete chunk (`truncated` says why it ended); FileNotFoundError if there is no such file.

    Decoding is what costs, so only each sensor's HELLO, its first OFFSET_FRAMES frames (for the clock offset)
    and its last frame are decoded; the others are counted. bad_packets counts those that did not decode.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"recording: {path} is a folder, not a file" if path.is_dir() else f"recording: no such file {path}")
    reader = RecordingReader(path)
    tallies: dict[str, _Tally] = {}
    bad = 0
    for message in reader.messages():
        if message.kind != "packet" or message.type not in (b"HELLO", b"FRAME"):
            continue
        tally = tallies.setdefault(message.sensor_id, _Tally())
        if message.type == b"HELLO":
            if tally.hello is None:
                hello = _decode(message.type, message.data)
                bad += not isinstance(hello, protocol.Hello)
                tally.hello = hello if isinstance(hello, protocol.Hello) else None
            continue
        tally.frames += 1
        if tally.decoded >= OFFSET_FRAMES:
            tally.last_packet = (message.log_time_ns, message.data)
            continue
        frame = _decode(message.type, message.data)
        if isinstance(frame, protocol.Frame):
            tally.decoded += 1
            tally.add_frame(message.log_time_ns, frame)
        else:
            bad += 1
    sensors = {}
    for sensor_id, tally in tallies.items():
        if tally.last_packet is not None:
            frame = _decode(b"FRAME", tally.last_packet[1])
            if isinstance(frame, protocol.Frame):
                tally.add_frame(tally.last_packet[0], frame)
            else:
                bad += 1
        sensors[sensor_id] = RecordedSensor(
            _info_from_hello(sensor_id, tally.hello),
            tally.frames,
            tally.first_capture_ns,
            tally.last_capture_ns,
            tally.hub_minus_node_ns,
        )
    return RecordingContents(path, sensors, reader.truncated, bad)


def recording_sensors(path: str | Path) -> list[RecordedSensor]:
    """The sensors a recording holds, in order of first appearance (see RecordedSensor)."""
    return list(read_contents(path).sensors.values())


_DEFAULT_BONE_LENGTH_M = default_bone_lengths()


def sensor_frames(sensor_id: str, frames: Sequence[protocol.Frame]) -> list[SensorFrame]:
    """Decoded FRAMEs as the SensorFrames they came from, on the uniform skeleton in the sensor's frame: each body
    rebuilt with the bone lengths it measured, the default ones where it measured none. Vectorised over every
    body of every frame given (forward kinematics costs the same for one body as for a hundred)."""
    packets = [body for frame in frames for body in frame.bodies]
    if packets:
        measured = np.stack([np.asarray(body.bone_length_m, dtype=np.float64) for body in packets])
        lengths = np.where(np.isfinite(measured), measured, _DEFAULT_BONE_LENGTH_M[None, :])
        joints_m, _ = rebuild_bodies(packets, lengths)
        # The statuses the node sent, not the rebuild's (which caps joints off the angle chain at INFERRED, as
        # the hub trusts them less): a node replaying the frame then packs the same valid bones as the original.
        sent = np.stack([np.asarray(body.status, dtype=np.int8) for body in packets])
        status = np.where(np.isfinite(joints_m).all(axis=-1), sent, np.int8(JointStatus.UNKNOWN)).astype(
            np.int8
        )
    out = []
    b = 0
    for frame in frames:
        bodies = []
        for body in frame.bodies:
            # copies, so that a frame owns its arrays and does not pin the whole batch in memory
            bodies.append(BodyObservation(int(body.body_id), joints_m[b].copy(), status[b].copy()))
            b += 1
        out.append(SensorFrame(sensor_id, frame.t_capture_ns, tuple(bodies), tilt_deg=frame.tilt_deg))
    return out


def sensor_frame(sensor_id: str, frame: protocol.Frame) -> SensorFrame:
    """One decoded FRAME as a SensorFrame (see sensor_frames)."""
    return sensor_frames(sensor_id, [frame])[0]


class RecordingReplaySource(_PacedReplay):
    """One sensor of a hub recording (`.mcap`) as a SkeletonSource (see the module doc).

    sensor_id: which sensor to replay; may be omitted when the recording holds just one. Raises
    FileNotFoundError without the file and ValueError naming the sensors it holds for a sensor it does not.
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
        self.contents = read_contents(self.path)
        sensor_id = choose_sensor("recording", self.path, sensor_id, self.contents.sensors)
        self.sensor = self.contents.sensors[sensor_id]
        super().__init__(self.sensor.info, pace, loop, start_ns, now_ns, sleep)
        self.stats: RecordingStats = RecordingStats(truncated=self.contents.truncated)
        if self.contents.truncated is not None:
            log.warning(
                "recording %s ends early (%s): sensor %s plays its %d frames before that",
                self.path, self.contents.truncated, sensor_id, self.sensor.frames,
            )  # fmt: skip

    def _anchor_ns(self) -> int:
        return self.contents.first_hub_ns or 0

    def _span_ns(self) -> int:
        return self.contents.span_ns

    def _time_base_ns(self) -> int:
        return self.sensor.hub_minus_node_ns or 0

    def _file_frames(self) -> Iterator[SensorFrame]:
        reader = RecordingReader(self.path)
        sensor_id = self._info.sensor_id
        packets = _decoded_packets(reader, sensor_id, self._bad_packet)
        while batch := [frame for _, frame in itertools.islice(packets, _REBUILD_BATCH)]:
            yield from sensor_frames(sensor_id, batch)
        if reader.truncated is not None:
            self.stats.truncated = reader.truncated

    def _bad_packet(self, sensor_id: str, error: ProtocolError) -> None:
        self.stats.bad_packets += 1
        if self.stats.bad_packets <= _WARN_FIRST or self.stats.bad_packets % 100 == 0:
            log.warning(
                "recording %s: skipped a packet of %s that does not decode (%d so far): %s",
                self.path, sensor_id, self.stats.bad_packets, error,
            )  # fmt: skip
