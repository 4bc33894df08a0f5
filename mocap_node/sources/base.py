"""What every skeleton source yields, and the Protocol every source implements.

A source is an async iterator of SensorFrame: capture time on the sensor host's clock, the bodies it sees with
joints in the sensor's own camera frame (Kinect convention: metres, +X to the sensor's left, +Y up, +Z out of the
sensor) in its own topology's joint order, and joint statuses. Ground truth, where a simulator has it, travels
beside the frame in `truth` and never inside what the hub fuses.
"""

from __future__ import annotations

from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt


@dataclass(frozen=True)
class SensorInfo:
    """A sensor as its node describes it in HELLO."""

    sensor_id: str
    model: str  # "kinect_v1" | "kinect_v2" | "azure_kinect" | "orbbec_femto"
    topology: str  # shared.topology name of the joints this source yields
    rate_hz: float = 30.0
    fov_deg: tuple[float, float] | None = None  # (horizontal, vertical)
    depth_range_m: tuple[float, float] | None = None  # (near, far)
    tilt_deg: tuple[float, float] | None = None  # (pitch, roll), when the sensor measures it


@dataclass(frozen=True, eq=False)
class BodyObservation:
    """One body in one frame. joints_m: (J, 3) sensor frame, metres; status: (J,) int8 JointStatus."""

    body_id: int
    joints_m: npt.NDArray[np.float64]
    status: npt.NDArray[np.int8]


@dataclass(frozen=True, eq=False)
class GroundTruth:
    """What really happened, for evaluation only.

    joints_world_m: (P, 20, 3) true uniform joints of every actor in room coordinates (Y up), metres.
    world_from_sensor: (4, 4) the sensor's true extrinsics. t_true_ns: the true capture time (room clock).
    body_actor: for each reported body, the index of the actor it really is (-1 if none). mirrored: per reported
    body, whether the tracker reported it mirrored (left/right swapped).
    """

    joints_world_m: npt.NDArray[np.float64]
    world_from_sensor: npt.NDArray[np.float64]
    t_true_ns: int
    body_actor: tuple[int, ...] = ()
    mirrored: tuple[bool, ...] = ()


@dataclass(frozen=True, eq=False)
class SensorFrame:
    """One captured frame. t_capture_ns is on the sensor host's clock."""

    sensor_id: str
    t_capture_ns: int
    bodies: tuple[BodyObservation, ...]
    tilt_deg: tuple[float, float] | None = None
    truth: GroundTruth | None = None


@runtime_checkable
class SkeletonSource(Protocol):
    """Every source: simulator, replay, bridge and hardware drivers."""

    @property
    def info(self) -> SensorInfo: ...

    def __aiter__(self) -> AsyncIterator[SensorFrame]: ...

    async def aclose(self) -> None: ...


@runtime_checkable
class PacedSource(SkeletonSource, Protocol):
    """A source that can also push its frames: `await source.deliver(on_frame)` calls on_frame(frame) on the event
    loop as each frame arrives, the frames and times its iterator would give, until aclose() or cancellation.
    A paced source (the simulator) hands a frame over from one timer callback, without the Future and task
    switch an iterator costs per frame; on_frame must not block, and what it raises ends deliver()."""

    async def deliver(self, on_frame: Callable[[SensorFrame], None]) -> None: ...
