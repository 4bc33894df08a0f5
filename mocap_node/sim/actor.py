"""Simulated actors: ground-truth uniform skeletons in the room at any time.

An actor plays a motion (the bundled CMU clip 131_01, any CMU BVH file, or a procedural walk in place), looped with
a cross-fade at the seam, optionally carried along a path (circle, figure eight, line) and/or turned on a turntable
(the whole body yawing at a constant rate). Everything is vectorised over the requested times.

Room frame: metres, +Y up, floor at y = 0. At yaw 0 an actor faces +Z with its left at +X (left = up x forward).
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from shared.topology import BONE_CHILD, BONE_LEVELS, BONE_PARENT, UNIFORM

FloatArray = npt.NDArray[np.float64]
log = logging.getLogger(__name__)

MOTIONS_DIR = Path(__file__).parent / "motions"
DEFAULT_CLIP = MOTIONS_DIR / "131_01.bvh"

_J = {name: i for i, name in enumerate(UNIFORM.joint_names)}
HIP_CENTER, SPINE, HIP_LEFT, HIP_RIGHT = _J["HipCenter"], _J["Spine"], _J["HipLeft"], _J["HipRight"]


def yaw_matrices(yaw_rad: FloatArray) -> FloatArray:
    """(..., 3, 3) rotations about +Y by yaw (right-handed: yaw 90 deg turns +Z into +X)."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    one, zero = np.ones_like(c), np.zeros_like(c)
    return np.stack([c, zero, s, zero, one, zero, -s, zero, c], axis=-1).reshape((*np.shape(yaw_rad), 3, 3))


def pelvis_frame(joints_m: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Horizontal unit (forward, left) of uniform skeletons from the hips: (..., 20, 3) -> two (..., 3).

    forward is the pelvis normal, left x up; both have y = 0.
    """
    left = joints_m[..., HIP_LEFT, :] - joints_m[..., HIP_RIGHT, :]
    left = left * np.array([1.0, 0.0, 1.0])
    left = left / np.maximum(np.linalg.norm(left, axis=-1, keepdims=True), 1e-12)
    forward = np.stack([-left[..., 2], np.zeros_like(left[..., 0]), left[..., 0]], axis=-1)  # left x up
    return forward, left


# --- Motions -------------------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Motion:
    """A looping motion: joints_m (F, 20, 3) facing +Z with the root's horizontal start at the origin."""

    name: str
    joints_m: FloatArray
    frame_time_s: float
    blend_s: float

    @property
    def duration_s(self) -> float:
        return (self.joints_m.shape[0] - 1) * self.frame_time_s

    @property
    def loop_s(self) -> float:
        """The period of the looped motion: the clip less the cross-faded seam."""
        return self.duration_s - self.blend_s

    def _sample(self, u_s: FloatArray) -> FloatArray:
        position = np.clip(u_s / self.frame_time_s, 0.0, self.joints_m.shape[0] - 1.0)
        i0 = np.minimum(np.floor(position).astype(np.intp), self.joints_m.shape[0] - 2)
        frac = (position - i0)[..., None, None]
        return self.joints_m[i0] * (1.0 - frac) + self.joints_m[i0 + 1] * frac

    def at(self, t_s: FloatArray) -> FloatArray:
        """(K, 20, 3) the looped motion at times t_s (K,) seconds, linearly interpolated between frames.

        The seam is a cross-fade: over the first blend_s of each loop the clip's start fades in from its end, so the
        loop is continuous (period loop_s).
        """
        u = np.mod(np.asarray(t_s, dtype=np.float64), self.loop_s)
        pose = self._sample(u)
        if self.blend_s > 0:
            x = np.clip(u / self.blend_s, 0.0, 1.0)
            w = x * x * (3.0 - 2.0 * x)  # smoothstep
            seam = np.flatnonzero(w < 1.0)
            if len(seam):
                start, end = pose[seam], self._sample(u[seam] + self.loop_s)
                ws = w[seam, None, None]
                pose[seam] = _rigid_blend(start, end, ws)
        return pose


def _rigid_blend(a: FloatArray, b: FloatArray, w: FloatArray) -> FloatArray:
    """(K, 20, 3) the cross-fade w * a + (1 - w) * b of two poses (w: (K, 1, 1)) with each bone at the blend of its
    two lengths, walked out from the root along the blended bone directions. Blending positions alone shortens
    every bone that points differently in the two poses: the CMU clip's right arm, moving at its seam, came out
    up to 5 cm short for 0.5 s a loop (bone-length std 13.6 mm over a run, against 0 in the clip), which no
    rigid body does and no fusion with fixed bone lengths can follow."""
    blended = w * a + (1.0 - w) * b
    bone_a = a[:, BONE_CHILD] - a[:, BONE_PARENT]
    bone_b = b[:, BONE_CHILD] - b[:, BONE_PARENT]
    length = w * np.linalg.norm(bone_a, axis=-1, keepdims=True) + (1.0 - w) * np.linalg.norm(bone_b, axis=-1, keepdims=True)
    direction = blended[:, BONE_CHILD] - blended[:, BONE_PARENT]
    norm = np.linalg.norm(direction, axis=-1, keepdims=True)
    step = np.where(norm > 1e-12, direction * (length / np.maximum(norm, 1e-12)), w * bone_a + (1.0 - w) * bone_b)
    out = blended.copy()
    for level in BONE_LEVELS:  # each joint from its parent, placed already
        out[:, BONE_CHILD[level]] = out[:, BONE_PARENT[level]] + step[:, level]
    # the whole body moved so the hip centre keeps its blended place (where the clip pins it, "in_place")
    return out + (blended[:, HIP_CENTER] - out[:, HIP_CENTER])[:, None]


def procedural_joints(t_s: FloatArray) -> FloatArray:
    """(K, 20, 3) a procedural actor stepping in place and swinging its arms, facing +Z, hips above the origin.

    A 1.75 m adult: knees lift alternately (hip flexion up to 35 deg, knee flexion twice that), arms swing against
    the legs with a bent elbow and slight abduction, the pelvis bobs, and every 8 s the right arm raises to the side.
    """
    t = np.asarray(t_s, dtype=np.float64)
    phase = 2.0 * np.pi * t / 1.2
    k = t.shape[0]
    joints = np.zeros((k, 20, 3))
    bob = 0.015 * np.cos(2.0 * phase)
    hip_y = 0.93 + bob

    def put(name: str, value: FloatArray) -> None:
        joints[:, _J[name]] = value

    def vec(x: FloatArray | float, y: FloatArray | float, z: FloatArray | float) -> FloatArray:
        return np.stack(
            np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float), np.asarray(z, float)), -1
        ) * np.ones((k, 1))

    put("HipCenter", vec(0.0, hip_y + 0.02, 0.0))
    put("Spine", vec(0.0, hip_y + 0.22, -0.01))
    put("ShoulderCenter", vec(0.0, hip_y + 0.50, -0.01))
    put("Head", vec(0.0, hip_y + 0.70, 0.01))
    for side, sign, leg_phase in (("Left", 1.0, phase), ("Right", -1.0, phase + np.pi)):
        flex = np.radians(35.0) * np.maximum(0.0, np.sin(leg_phase))
        knee = 2.0 * flex
        hip = vec(sign * 0.09, hip_y, 0.0)
        thigh = 0.42 * vec(0.0, -np.cos(flex), np.sin(flex))
        shin = 0.42 * vec(0.0, -np.cos(flex - knee), np.sin(flex - knee))
        put(f"Hip{side}", hip)
        put(f"Knee{side}", hip + thigh)
        put(f"Ankle{side}", hip + thigh + shin)
        put(f"Foot{side}", hip + thigh + shin + vec(0.0, -0.05, 0.12))
        swing = -np.radians(25.0) * np.sin(leg_phase)
        abduct = np.full(k, np.radians(10.0))
        if side == "Right":
            # a slow raise to the side every 8 s (0.3 of the time), so the arms do not only swing
            raise_phase = np.clip((np.mod(t, 8.0) - 5.0) / 2.4, 0.0, 1.0)
            abduct = abduct + np.radians(75.0) * np.sin(np.pi * raise_phase)
        elbow = np.radians(20.0) + np.radians(15.0) * (1.0 + np.sin(leg_phase + np.pi)) / 2.0
        shoulder = vec(sign * 0.18, hip_y + 0.47, -0.01)
        upper_dir = vec(
            sign * np.sin(abduct), -np.cos(abduct) * np.cos(swing), np.cos(abduct) * np.sin(swing)
        )
        fore_dir = vec(
            sign * np.sin(abduct),
            -np.cos(abduct) * np.cos(swing + elbow),
            np.cos(abduct) * np.sin(swing + elbow),
        )
        put(f"Shoulder{side}", shoulder)
        put(f"Elbow{side}", shoulder + 0.28 * upper_dir)
        put(f"Wrist{side}", shoulder + 0.28 * upper_dir + 0.25 * fore_dir)
        put(f"Hand{side}", shoulder + 0.28 * upper_dir + 0.33 * fore_dir)
    return joints


def _normalise_clip(joints_m: FloatArray, root: str) -> FloatArray:
    """Face the clip's mean heading toward +Z and handle its root's horizontal travel.

    root: "in_place" removes the root's horizontal trajectory frame by frame (walks become walks on the spot,
    the right reading when a path carries the actor); "detrend" removes only the net travel, linearly over the
    clip, so the loop returns to where it started; "keep" keeps the travel, starting at the origin.
    """
    forward, _ = pelvis_frame(joints_m)
    heading = math.atan2(float(np.mean(forward[:, 0])), float(np.mean(forward[:, 2])))
    joints = np.einsum("ij,fkj->fki", yaw_matrices(np.asarray(-heading)), joints_m)
    root_xz = joints[:, HIP_CENTER, :] * np.array([1.0, 0.0, 1.0])
    if root == "in_place":
        return joints - root_xz[:, None, :]
    joints = joints - root_xz[:1, None, :]
    if root == "detrend":
        ramp = np.linspace(0.0, 1.0, joints.shape[0])[:, None] * (root_xz[-1] - root_xz[0])
        return joints - ramp[:, None, :]
    if root == "keep":
        return joints
    raise ValueError(f"actor root must be 'in_place', 'detrend' or 'keep', got {root!r}")


@functools.lru_cache(maxsize=8)
def _load_clip(path: str) -> tuple[FloatArray, float]:
    from shared.readers.bvh import cmu_uniform, load_bvh

    clip = load_bvh(path)
    joints = cmu_uniform(clip)
    joints.setflags(write=False)
    return joints, clip.frame_time_s


def load_motion(motion: str | None, root: str = "in_place", blend_s: float = 0.5) -> Motion:
    """A Motion: "default" / "131_01" (the bundled CMU clip), a path to a CMU BVH file, or "procedural" (also
    None: no file given)."""
    if motion is None or motion == "procedural":
        period_s = 24.0  # a whole number of strides (1.2 s) and arm raises (8 s), so the loop needs no blend
        t = np.arange(0.0, period_s + 1e-9, 1.0 / 120.0)
        return Motion("procedural", procedural_joints(t), 1.0 / 120.0, 0.0)
    path = DEFAULT_CLIP if motion in ("default", "131_01") else Path(motion)
    if not path.is_file():
        raise ValueError(f"no motion {motion!r}: not 'procedural', 'default' or a BVH file")
    joints, frame_time_s = _load_clip(str(path))
    if blend_s < 0 or blend_s >= (joints.shape[0] - 1) * frame_time_s / 2:
        raise ValueError(f"blend_s {blend_s} must be >= 0 and shorter than half the clip")
    return Motion(path.stem, _normalise_clip(np.asarray(joints), root), frame_time_s, blend_s)


# --- Actors --------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PathSpec:
    """A path on the floor. centre_m: (x, z). period_s: one lap.

    kind "circle": radius_m around the centre. "figure8": a lemniscate of Gerono radius_m wide on each side.
    "line": back and forth radius_m either side of the centre along axis_deg (0 = along +X), sinusoidally.
    direction +1 runs counter-clockwise seen from above (for a circle), -1 the other way. heading "tangent" faces
    the way the actor goes; "fixed" keeps the actor's own yaw (side-stepping).
    """

    kind: str = "circle"
    centre_m: tuple[float, float] = (0.0, 0.0)
    radius_m: float = 1.0
    period_s: float = 12.0
    direction: float = 1.0
    phase_deg: float = 0.0
    axis_deg: float = 0.0
    heading: str | None = None  # None: "tangent" for circle/figure8, "fixed" for line

    def __post_init__(self) -> None:
        if self.kind not in ("circle", "figure8", "line"):
            raise ValueError(f"path kind must be circle, figure8 or line, got {self.kind!r}")
        if self.heading not in (None, "tangent", "fixed"):
            raise ValueError(f"path heading must be 'tangent' or 'fixed', got {self.heading!r}")
        if not (self.period_s > 0 and self.radius_m >= 0):
            raise ValueError("path period_s must be > 0 and radius_m >= 0")

    def at(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray | None]:
        """(position (K, 2) x, z; heading yaw (K,) radians, or None for a fixed heading)."""
        phi = np.radians(self.phase_deg) + self.direction * 2.0 * np.pi * np.asarray(t_s) / self.period_s
        r = self.radius_m
        if self.kind == "circle":
            # counter-clockwise seen from above (+Y): x = cos, z = -sin
            pos = np.stack([r * np.cos(phi), -r * np.sin(phi)], axis=-1)
            vel = self.direction * np.stack([-np.sin(phi), -np.cos(phi)], axis=-1)
        elif self.kind == "figure8":
            pos = np.stack([r * np.sin(phi), r * np.sin(phi) * np.cos(phi)], axis=-1)
            vel = self.direction * np.stack([np.cos(phi), np.cos(2.0 * phi)], axis=-1)
        else:
            a = np.radians(self.axis_deg)
            axis = np.array([np.cos(a), -np.sin(a)])
            pos = r * np.sin(phi)[..., None] * axis
            vel = (self.direction * np.cos(phi))[..., None] * axis
        heading = self.heading or ("fixed" if self.kind == "line" else "tangent")
        yaw = np.arctan2(vel[..., 0], vel[..., 1]) if heading == "tangent" else None
        return pos + np.asarray(self.centre_m), yaw


@dataclass(frozen=True)
class ActorSpec:
    """One actor. position_m: (x, z) when there is no path. yaw_deg: facing (0 = +Z), added to a path's heading.

    turntable_dps: the whole body yaws at this rate (deg/s, positive turns +Z toward +X). time_offset_s shifts the
    motion so that several actors are not in step.
    """

    motion: str | None = "default"  # "default" (CMU 131_01), a BVH path, or "procedural" / None
    position_m: tuple[float, float] = (0.0, 0.0)
    yaw_deg: float = 0.0
    path: PathSpec | None = None
    turntable_dps: float = 0.0
    time_offset_s: float = 0.0
    root: str = "in_place"
    blend_s: float = 0.5


class Actor:
    """An ActorSpec made playable: `joints_at(t_s)` gives the true uniform joints in the room."""

    def __init__(self, spec: ActorSpec) -> None:
        self.spec = spec
        self.motion = load_motion(spec.motion, spec.root, spec.blend_s)

    def yaw_position(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(yaw (K,) radians, position (K, 2) x, z) of the actor's placement at t_s (K,) seconds."""
        t = np.asarray(t_s, dtype=np.float64)
        yaw = np.radians(self.spec.yaw_deg + self.spec.turntable_dps * t)
        if self.spec.path is None:
            return yaw, np.broadcast_to(np.asarray(self.spec.position_m, dtype=np.float64), (*t.shape, 2))
        position, heading = self.spec.path.at(t)
        return (yaw if heading is None else yaw + heading), position

    def joints_at(self, t_s: FloatArray) -> FloatArray:
        """(K, 20, 3) true uniform joints in room coordinates, metres, at times t_s (K,) seconds of room time."""
        t = np.asarray(t_s, dtype=np.float64)
        local = self.motion.at(t + self.spec.time_offset_s)
        yaw, position = self.yaw_position(t)
        world = np.einsum("kij,kmj->kmi", yaw_matrices(yaw), local)
        world[..., 0] += position[:, None, 0]
        world[..., 2] += position[:, None, 1]
        return world
