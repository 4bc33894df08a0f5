"""The per-sensor pipeline: one captured SensorFrame in, one protocol.Frame of angle-set packets out.

Steps per body (Duong and Choi, section 4): map the sensor's joints onto the uniform skeleton
(shared.topology.to_uniform), settle each joint's status (4.1), smooth (4.2: the paper's joint average, or a
One Euro filter as an option, both from shared.filters), then pack the angle set, measured bone lengths and the
confidence angles alpha and beta (shared.packets.pack_bodies, sections 4.3-4.6).

Pure numpy and synchronous: the agent calls `SensorPipeline.process` on the event loop for each frame, which costs
well under a millisecond for a few bodies.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

from mocap_node.sources.base import SensorFrame
from shared import protocol
from shared.filters import ONE_EURO_BETA, ONE_EURO_MIN_CUTOFF_HZ, JointAveragingFilter, OneEuroFilter
from shared.packets import pack_bodies
from shared.protocol import MAX_BODIES
from shared.topology import N_UNIFORM_JOINTS, ROOT, JointStatus, Topology, to_uniform

FloatArray = npt.NDArray[np.float64]

#: A body unseen for this long loses its filter state, so a body id reused later starts afresh.
BODY_FORGET_NS = 500_000_000
_UNKNOWN = np.int8(JointStatus.UNKNOWN)  # numpy numbers: an enum member costs a lookup at every use
_INFERRED = np.int8(JointStatus.INFERRED)
_TRACKED = np.int8(JointStatus.TRACKED)
#: Whether an int8 status is a known code (INFERRED or TRACKED), indexed by the status itself: 256 entries, so a
#: negative status indexes from the end, where every entry is False.
_KNOWN_CODE = np.zeros(256, dtype=bool)
_KNOWN_CODE[[_INFERRED, _TRACKED]] = True


class JointSmoother(Protocol):
    """One body's smoothing state. joints_m: (20, 3) uniform, sensor frame, metres, NaN where the joint is
    unknown (a NaN restarts that joint). Returns the smoothed (20, 3), NaN where unknown."""

    def __call__(self, t_capture_ns: int, joints_m: FloatArray) -> FloatArray: ...


class _JointAverage:
    """Section 4.2: each joint is the average of its last k positions."""

    def __init__(self, k: int) -> None:
        self._filter = JointAveragingFilter(k)

    def __call__(self, t_capture_ns: int, joints_m: FloatArray) -> FloatArray:
        return self._filter(joints_m)


class _OneEuro:
    """One Euro per joint, the x, y and z of a joint sharing one speed-dependent cutoff."""

    def __init__(self, min_cutoff_hz: float, beta: float) -> None:
        self._filter = OneEuroFilter(min_cutoff_hz=min_cutoff_hz, beta=beta, vector_speed=True)

    def __call__(self, t_capture_ns: int, joints_m: FloatArray) -> FloatArray:
        return self._filter(t_capture_ns, joints_m)


@dataclass(frozen=True)
class Smoothing:
    """Which smoothing the pipeline applies: mode "none" | "average" | "one_euro" and its parameters."""

    mode: str = "none"
    window: int = 3
    one_euro_min_cutoff_hz: float = ONE_EURO_MIN_CUTOFF_HZ
    one_euro_beta: float = ONE_EURO_BETA

    def __post_init__(self) -> None:
        if self.mode not in ("none", "average", "one_euro"):
            raise ValueError(f"smoothing mode must be none, average or one_euro, got {self.mode!r}")

    def factory(self) -> Callable[[], JointSmoother] | None:
        """A maker of one body's smoother, None when smoothing is off."""
        if self.mode == "average":
            return lambda: _JointAverage(self.window)
        if self.mode == "one_euro":
            return lambda: _OneEuro(self.one_euro_min_cutoff_hz, self.one_euro_beta)
        return None


def settle_status(
    joints_m: FloatArray, status: npt.NDArray[np.int8]
) -> tuple[FloatArray, npt.NDArray[np.int8]]:
    """Section 4.1: a joint without a finite position in front of the sensor is UNKNOWN, whatever the tracker said.

    joints_m: (..., 20, 3) sensor frame, metres; status: (..., 20). Returns copies: joints NaN where UNKNOWN,
    status with out-of-range values clipped to UNKNOWN.
    """
    # +Z is out of the sensor toward the scene (NaN compares False); a ufunc's reduce costs less than .all()
    usable = np.logical_and.reduce(np.isfinite(joints_m), axis=-1) & (joints_m[..., 2] > 0.0)
    if status.dtype == np.int8:  # the usual case (to_uniform gives int8): one lookup instead of two comparisons
        usable &= _KNOWN_CODE[status]
    else:
        usable &= (status >= _INFERRED) & (status <= _TRACKED)
    settled = np.where(usable, status, _UNKNOWN).astype(np.int8, copy=False)
    joints = np.where(usable[..., None], joints_m, np.nan)
    return joints, settled


class SensorPipeline:
    """Turns one sensor's frames into wire frames, keeping per-body smoothing state between frames.

    sensor_id: the id frames are sent under; topology: the source's joint layout.
    """

    def __init__(self, sensor_id: str, topology: Topology, smoothing: Smoothing | None = None) -> None:
        self.sensor_id = sensor_id
        self.topology = topology
        # A Kinect v1 (and the simulator) reports joints in the uniform order: no mapping to do.
        self._in_uniform_order = np.array_equal(topology.uniform_index, np.arange(N_UNIFORM_JOINTS))
        self._seq = 0
        self._smoothers: dict[int, tuple[JointSmoother, int]] = {}
        self._make_smoother: Callable[[], JointSmoother] | None = None
        self.smoothing = smoothing or Smoothing()

    @property
    def smoothing(self) -> Smoothing:
        return self._smoothing

    @smoothing.setter
    def smoothing(self, value: Smoothing) -> None:
        self._smoothing = value
        self._make_smoother = value.factory()
        self._smoothers.clear()

    def _smooth(self, body_id: int, t_capture_ns: int, joints_m: FloatArray) -> FloatArray:
        if self._make_smoother is None:
            return joints_m
        entry = self._smoothers.get(body_id)
        smoother = entry[0] if entry is not None else self._make_smoother()
        self._smoothers[body_id] = (smoother, t_capture_ns)
        return smoother(t_capture_ns, joints_m)

    def _forget_absent(self, t_capture_ns: int) -> None:
        if not self._smoothers:
            return
        stale = [b for b, (_, t_seen) in self._smoothers.items() if t_capture_ns - t_seen > BODY_FORGET_NS]
        for body_id in stale:
            del self._smoothers[body_id]

    def _to_uniform(
        self, joints_m: FloatArray, status: npt.NDArray[np.int8]
    ) -> tuple[FloatArray, npt.NDArray[np.int8]]:
        """to_uniform, without its copies where the source's arrays are uniform already (settle_status copies)."""
        if (
            self._in_uniform_order
            and type(joints_m) is np.ndarray
            and joints_m.dtype == np.float64
            and joints_m.shape == (N_UNIFORM_JOINTS, 3)
            and type(status) is np.ndarray
            and status.dtype == np.int8
            and status.shape == (N_UNIFORM_JOINTS,)
        ):
            return joints_m, status
        return to_uniform(joints_m, status, self.topology)

    def uniform_bodies(self, frame: SensorFrame) -> list[tuple[int, FloatArray, npt.NDArray[np.int8]]]:
        """The frame's bodies on the uniform skeleton, statuses settled and smoothed: (body_id, (20,3), (20,))."""
        self._forget_absent(frame.t_capture_ns)
        bodies = []
        for body in frame.bodies:
            joints, status = self._to_uniform(body.joints_m, body.status)
            joints, status = settle_status(joints, status)
            joints = self._smooth(body.body_id, frame.t_capture_ns, joints)
            # Smoothing keeps NaN where the joint is unknown; a joint known now but NaN after the average
            # cannot happen (the newest sample is finite), so statuses stand as settled.
            bodies.append((body.body_id, joints, status))
        return bodies

    def process(self, frame: SensorFrame) -> protocol.Frame:
        """One captured frame as the FRAME message to send; seq counts the frames this pipeline produced.

        A body whose Spine (the angle set's root) is unknown is not sent: the tracker has lost it. At most
        protocol.MAX_BODIES bodies are sent, the first the source reported.
        """
        bodies = [b for b in self.uniform_bodies(frame) if b[2][ROOT] != _UNKNOWN][:MAX_BODIES]
        packets: tuple[protocol.BodyPacket, ...] = ()
        if len(bodies) == 1:  # the usual frame: views, not np.stack's copies
            packets = pack_bodies([bodies[0][0]], bodies[0][1][None], bodies[0][2][None])
        elif bodies:
            packets = pack_bodies(
                [b[0] for b in bodies], np.stack([b[1] for b in bodies]), np.stack([b[2] for b in bodies])
            )
        message = protocol.Frame(
            sensor_id=self.sensor_id,
            seq=self._seq,
            t_capture_ns=frame.t_capture_ns,
            bodies=packets,
            tilt_deg=frame.tilt_deg,
        )
        self._seq += 1
        return message
