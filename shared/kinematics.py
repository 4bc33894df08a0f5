"""Per-sensor kinematics on the uniform skeleton: the angle set, forward kinematics and the confidence angles.

Sections 4.3, 4.4 and 4.6 of Duong and Choi. Every function takes arrays with any leading axes (frames, bodies,
sensors) before the joint axis and contains no per-joint Python loop: forward kinematics walks the tree's five
levels, each level vectorised over its bones and all leading axes.

Conventions (the Kinect camera convention, which the whole project uses): metres, +X to the sensor's left, +Y up,
+Z out of the sensor toward the scene. An actor facing the sensor faces -Z.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from shared.topology import (
    BONE_CHILD,
    BONE_GRANDPARENT,
    BONE_LEVELS,
    BONE_PARENT,
    N_BONES,
    N_UNIFORM_JOINTS,
    PARENT_BONE,
    ROOT,
    UNIFORM,
    JointStatus,
)

FloatArray = npt.NDArray[np.float64]

#: The reference direction "a" for the two bones that leave the root (Spine -> HipCenter, Spine -> ShoulderCenter),
#: which have no parent bone: the sensor's +Z axis. Both bones are near vertical for a standing actor, so their
#: angle to this reference stays near 90 degrees, far from the collinear case where the axis is undefined.
ROOT_REFERENCE = np.array([0.0, 0.0, 1.0])

# Below this |a x b| two bones count as collinear and the rotation axis is chosen, not measured.
_COLLINEAR_EPS = 1e-9

_SPINE = UNIFORM.index("Spine")
_SHOULDER_CENTER = UNIFORM.index("ShoulderCenter")
_SHOULDER_LEFT = UNIFORM.index("ShoulderLeft")
_SHOULDER_RIGHT = UNIFORM.index("ShoulderRight")
_HIP_CENTER = UNIFORM.index("HipCenter")
_HIP_LEFT = UNIFORM.index("HipLeft")
_HIP_RIGHT = UNIFORM.index("HipRight")
#: The body planes of section 4.6, (left, right, centre) joints: row 0 the shoulders (alpha), row 1 the hips (beta).
_PLANE_JOINTS = np.array([[_SHOULDER_LEFT, _SHOULDER_RIGHT, _SHOULDER_CENTER], [_HIP_LEFT, _HIP_RIGHT, _HIP_CENTER]])
_PLANE_SIGN = np.array([[1.0], [-1.0]])  # the hip centre is below the spine: its crossings are reversed
_TRACKED = np.int8(JointStatus.TRACKED)  # plain numbers: an enum member costs a lookup at every use
_INFERRED = np.int8(JointStatus.INFERRED)
_UNKNOWN = np.int8(JointStatus.UNKNOWN)
_HAS_GRANDPARENT = BONE_GRANDPARENT >= 0  # (19,): False for the two bones that leave the root
_GRANDPARENT = np.maximum(BONE_GRANDPARENT, 0)
_BASIS = np.eye(3)
_PLACEHOLDER_AXIS = np.array([1.0, 0.0, 0.0])  # the axis of a bone without a valid angle

# --- The measuring pass: decompose, the confidence angles and a packet's bone lengths share one gather ----------------
# Per frame the node measures small arrays (one to six bodies), where each numpy call costs more than its arithmetic,
# so the measurements are laid out for few calls. Every vector is a head joint minus a tail joint, gathered from the
# flattened joints by precomputed flat indices (far cheaper than fancy indexing over several axes), components first,
# as (5, N, columns) with rows x, y, z, x, y, so that a cross product of two column blocks is three whole-array
# operations on plain row slices. Columns come in two aligned blocks, "a" then "b", so that cross(a, b) pairs
# column k of one block with column k of the other:
#   a block: bone k's reference (grandparent - parent, section 4.3), then the body planes' first edges
#   b block: bone k itself (child - parent), then the planes' second edges
# The plane edges run from the Spine (section 4.6): a = (ShoulderLeft, HipLeft, ShoulderCenter, HipCenter),
# b = (ShoulderCenter, HipCenter, ShoulderRight, HipRight), so that cross(a, b) is the left triangles' normals then
# the right ones', shoulders before hips. Bone vectors are normalised before crossing, plane edges are not (as the
# definitions say). The arithmetic is the definitions', operation for operation and in the same order (a sum of
# squares adds x*x, y*y, z*z in turn, as numpy sums a (..., 3) axis), so results are bit for bit those of the
# (..., 3) layout; NaN stands where a division by zero would give one, without a floating-point warning. (One
# difference: a bone vector whose squared length overflows, coordinates beyond 1e154 m, is NaN, not the zero vector
# d / inf would give; such a bone has no valid angle.)
_XYZXY = np.array([0, 1, 2, 0, 1])
_PLANE_A = np.array([_SHOULDER_LEFT, _HIP_LEFT, _SHOULDER_CENTER, _HIP_CENTER])
_PLANE_B = np.array([_SHOULDER_CENTER, _HIP_CENTER, _SHOULDER_RIGHT, _HIP_RIGHT])
_N_PLANE_EDGES = len(_PLANE_A)
_CACHED_COUNTS = 16  # flat indices kept for up to this many skeletons per call: a sensor frame's bodies


class _FlatIndex:
    """Flat indices of fixed offsets within each of N items that lie `stride` elements apart in a flattened array.

    offsets: the offsets within one item, with a length-1 axis `axis` where the N items go.
    """

    def __init__(self, offsets: npt.ArrayLike, stride: int, axis: int) -> None:
        self._offsets = np.asarray(offsets, dtype=np.intp)
        self._stride = stride
        self._axis = axis
        self._cache: dict[int, npt.NDArray[np.intp]] = {}

    def __call__(self, n: int) -> npt.NDArray[np.intp]:
        index = self._cache.get(n)
        if index is None:
            shape = [1] * self._offsets.ndim
            shape[self._axis] = n
            index = self._offsets + np.arange(n, dtype=np.intp).reshape(shape) * self._stride
            if n <= _CACHED_COUNTS:
                self._cache[n] = index
        return index

    def take(self, items: npt.NDArray[Any]) -> npt.NDArray[Any]:
        """The gathered elements of `items` (N, ...), each item `stride` elements: the index's shape with N items."""
        n = len(items)
        if n <= _CACHED_COUNTS:
            return items.ravel()[self(n)]  # one flat gather: the cheapest on few items
        # Many items (offline, the hub): index within each item instead of building an index as large as the result.
        gathered = items.reshape(n, self._stride)[:, self._offsets.squeeze(self._axis)]
        return np.ascontiguousarray(np.moveaxis(gathered, 0, self._axis))


@dataclass(frozen=True, eq=False)
class _Layout:
    """The gathered columns of a measuring pass: `width` per block; bones first (n_bones of them), then planes."""

    heads: _FlatIndex  # (n) -> (5, n, 2 width) into joints.ravel(): the head joints' x y z x y
    tails: _FlatIndex
    divisor_fill: FloatArray  # (2 width,): 1 where a column is not normalised (plane edges), NaN where it is
    # (2 width,): a length below it divides its column: inf for the normalised columns (an infinite length gives
    # NaN, as inf / inf would, without the warning), -inf for the others (divided by 1)
    divisor_limit: FloatArray
    cross_sign: FloatArray  # (width,): -1 for the hip triangles (the hip centre is below the spine)
    n_bones: int
    width: int


def _layout(bones: bool, planes: bool) -> _Layout:
    heads_a, heads_b, tails, normalised, sign = [], [], [], [], []
    if bones:
        heads_a.append(_GRANDPARENT)
        heads_b.append(BONE_CHILD)
        tails.append(BONE_PARENT)
        normalised.append(np.ones(N_BONES, dtype=bool))
        sign.append(np.ones(N_BONES))
    if planes:
        heads_a.append(_PLANE_A)
        heads_b.append(_PLANE_B)
        tails.append(np.full(_N_PLANE_EDGES, _SPINE))
        normalised.append(np.zeros(_N_PLANE_EDGES, dtype=bool))
        sign.append(np.tile(_PLANE_SIGN[:, 0], 2))  # (shoulders, hips) for the left triangles, then the right
    tail = np.concatenate(tails)
    block_normalised = np.concatenate(normalised)
    both_normalised = np.concatenate([block_normalised, block_normalised])

    def flat(joints: npt.NDArray[np.intp]) -> _FlatIndex:
        return _FlatIndex((joints * 3)[None, None, :] + _XYZXY[:, None, None], N_UNIFORM_JOINTS * 3, axis=1)

    return _Layout(
        heads=flat(np.concatenate([*heads_a, *heads_b])),
        tails=flat(np.concatenate([tail, tail])),
        divisor_fill=np.where(both_normalised, np.nan, 1.0),
        divisor_limit=np.where(both_normalised, np.inf, -np.inf),
        cross_sign=np.concatenate(sign),
        n_bones=N_BONES if bones else 0,
        width=len(tail),
    )


_BONES_AND_PLANES = _layout(bones=True, planes=True)
_BONES = _layout(bones=True, planes=False)
_PLANES = _layout(bones=False, planes=True)
_ROOT_BONES = np.flatnonzero(~_HAS_GRANDPARENT)  # their "a" is ROOT_REFERENCE
_ROOT_REFERENCE_XYZXY = np.array([0.0, 0.0, 1.0, 0.0, 0.0])[:, None, None]
_XZ = slice(0, 3, 2)  # rows x and z of a (3, ...) component array
_ZERO = np.float64(0.0)  # comparing with a numpy scalar skips a Python-float conversion per call


class _Pass(NamedTuple):
    """What a measuring pass computed on N skeletons, components first.

    vectors: (5, N, 2 width) the gathered vectors, bone columns normalised (NaN where of zero length);
    length_m: (N, 2 width) the vectors' lengths before normalising; cross: (3, N, width) cross(a, b), hip
    triangles' negated; cross_norm: (N, width); unit_cross: (3, N, width) cross / cross_norm, NaN where that is 0.
    """

    vectors: FloatArray
    length_m: FloatArray
    cross: FloatArray
    cross_norm: FloatArray
    unit_cross: FloatArray


def _safe_divisor(v: FloatArray) -> FloatArray:
    """v with zeros as NaN: dividing by it gives NaN there, as 0/0 would, without a floating-point warning."""
    return np.where(v > _ZERO, v, np.nan)


def _squared_norm(v: FloatArray) -> FloatArray:
    """(...) x*x + y*y + z*z of components-first vectors v (3, ...), added in that order."""
    return np.add.reduce(v * v, axis=0)


def _measuring_pass(joints: FloatArray, layout: _Layout) -> _Pass:
    """joints: (N, 20, 3). See the comment above _FlatIndex."""
    d = layout.heads.take(joints) - layout.tails.take(joints)  # (5, N, 2 width)
    length = np.sqrt(_squared_norm(d[:3]))
    divisor = np.where((length > _ZERO) & (length < layout.divisor_limit), length, layout.divisor_fill)
    vectors = d / divisor
    if layout.n_bones:
        vectors[:, :, _ROOT_BONES] = _ROOT_REFERENCE_XYZXY
    a, b = vectors[:, :, : layout.width], vectors[:, :, layout.width :]
    cross = a[1:4] * b[2:5] - a[2:5] * b[1:4]
    cross *= layout.cross_sign
    cross_norm = np.sqrt(_squared_norm(cross))
    return _Pass(vectors, length, cross, cross_norm, cross / _safe_divisor(cross_norm))


def _plane_yaw_deg(unit_cross: FloatArray) -> FloatArray:
    """(N, 2) alpha and beta in degrees from a pass's unit plane normals, (3, N, 4) left then right triangles."""
    forward = unit_cross[:, :, :2] + unit_cross[:, :, 2:]  # (3, N, 2): shoulders, hips
    toward = -forward[_XZ] / _safe_divisor(np.sqrt(_squared_norm(forward)))
    # Facing the sensor means facing -Z; a turn about +Y (counter-clockwise seen from above) is positive.
    return np.degrees(np.arctan2(toward[0], toward[1]))


def _bone_angles(measured: _Pass) -> tuple[FloatArray, FloatArray, npt.NDArray[np.bool_]]:
    """theta (N, 19), axis (3, N, 19) and whether both are finite (N, 19), from a pass with bones (section 4.3)."""
    k, width = N_BONES, measured.cross.shape[-1]
    a, b = measured.vectors[:3, :, :k], measured.vectors[:3, :, width : width + k]
    sin = measured.cross_norm[:, :k]
    theta = np.arctan2(sin, np.add.reduce(a * b, axis=0))
    axis = measured.unit_cross[:, :, :k]  # NaN where a joint is missing: such a bone is invalid
    finite = np.isfinite(theta)
    collinear = sin <= _COLLINEAR_EPS
    if collinear.any():  # collinear bones are rare: most frames skip the perpendiculars' cost
        perpendicular = _perpendicular(a.transpose(1, 2, 0)).transpose(2, 0, 1)
        axis = np.where(collinear, perpendicular, axis)
        finite &= np.isfinite(axis).all(axis=0)
    # Elsewhere a finite theta means a finite axis: cross / |cross| with |cross| > _COLLINEAR_EPS.
    return theta, axis, finite


#: flat indices into (N, 20) statuses: bone k's parent, child and grandparent (a root bone: its parent again)
_TRACKED_ENDS = _FlatIndex(
    np.concatenate([BONE_PARENT, BONE_CHILD, np.where(_HAS_GRANDPARENT, _GRANDPARENT, BONE_PARENT)])[None],
    N_UNIFORM_JOINTS,
    axis=0,
)
#: flat indices into (N, 20) statuses, (N, 2, 4): the joints each confidence angle needs known, its triangles'
#: corners and the Spine
_PLANE_KNOWN = _FlatIndex(
    np.concatenate([_PLANE_JOINTS, np.full((2, 1), _SPINE)], axis=1)[None], N_UNIFORM_JOINTS, axis=0
)


def _planes_known(states: npt.NDArray[np.int8]) -> npt.NDArray[np.bool_]:
    """(N, 2) whether every joint of alpha's (column 0) and beta's (column 1) planes is known; states (N, 20)."""
    return np.logical_and.reduce(_PLANE_KNOWN.take(states != _UNKNOWN), axis=-1)


def _cross(a: FloatArray, b: FloatArray) -> FloatArray:
    """a x b over the last axis, (..., 3) each, broadcasting.

    The same products as np.cross, which costs several times more on the small arrays of one frame (it moves axes
    and checks shapes on every call).
    """
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], axis=-1)


def _norm(v: FloatArray) -> FloatArray:
    """(...,) Euclidean norm over the last axis, as np.linalg.norm computes it, without its per-call overhead."""
    return np.sqrt((v * v).sum(axis=-1))


def _normalise(v: FloatArray) -> FloatArray:
    with np.errstate(invalid="ignore", divide="ignore"):
        return v / _norm(v)[..., None]


def _check_joints(joints_m: npt.ArrayLike, where: str) -> FloatArray:
    joints = np.asarray(joints_m, dtype=np.float64)
    if joints.ndim < 2 or joints.shape[-2:] != (N_UNIFORM_JOINTS, 3):
        raise ValueError(f"{where}: joints_m must be (..., {N_UNIFORM_JOINTS}, 3), got {joints.shape}")
    return joints


def _check_status(status: npt.ArrayLike, joints: FloatArray, where: str) -> npt.NDArray[np.int8]:
    states = np.asarray(status)
    if states.shape != joints.shape[:-1]:
        raise ValueError(f"{where}: status must be {joints.shape[:-1]}, got {states.shape}")
    return states.astype(np.int8)


def rotate(v: FloatArray, axis: FloatArray, theta_rad: FloatArray) -> FloatArray:
    """Rotate vectors v about unit axes by theta (Rodrigues' formula, R(n, theta) of section 4.4).

    v, axis: (..., 3); theta_rad: (...). Broadcasts.
    """
    cos = np.cos(theta_rad)[..., None]
    sin = np.sin(theta_rad)[..., None]
    n_dot_v = (axis * v).sum(axis=-1, keepdims=True)
    return v * cos + _cross(axis, v) * sin + axis * n_dot_v * (1.0 - cos)


def _perpendicular(a: FloatArray) -> FloatArray:
    """A unit vector perpendicular to each unit vector in a (..., 3): a crossed with its least aligned basis axis."""
    basis = _BASIS[np.argmin(np.abs(a), axis=-1)]
    return _normalise(_cross(a, basis))


@dataclass(frozen=True)
class AngleSet:
    """One angle and rotation axis per bone of the uniform skeleton (section 4.3).

    theta_rad: (..., 19) in [0, pi]; axis: (..., 19, 3) unit vectors, sensor frame; valid: (..., 19) bool.
    Bone k ends at joint BONE_CHILD[k]; rotating the parent bone's reversed direction `a` about axis[k] by
    theta_rad[k] gives bone k's direction. Invalid bones carry theta 0 and a placeholder axis.
    """

    theta_rad: FloatArray
    axis: FloatArray
    valid: npt.NDArray[np.bool_]

    @property
    def rotvec(self) -> FloatArray:
        """(..., 19, 3) axis-angle vectors, the compact form the wire protocol sends."""
        return self.axis * self.theta_rad[..., None]

    @classmethod
    def from_rotvec(cls, rotvec: npt.ArrayLike, valid: npt.ArrayLike) -> AngleSet:
        rv = np.asarray(rotvec, dtype=np.float64)
        theta = _norm(rv)
        with np.errstate(invalid="ignore", divide="ignore"):
            axis = np.where(theta[..., None] > 0, rv / theta[..., None], _PLACEHOLDER_AXIS)
        return cls(theta, axis, np.asarray(valid, dtype=bool))


def _reference_directions(joints: FloatArray) -> FloatArray:
    """(..., 19, 3): for each bone, a = normalise(J_grandparent - J_parent), or ROOT_REFERENCE for root bones."""
    a = _normalise(joints[..., _GRANDPARENT, :] - joints[..., BONE_PARENT, :])
    return np.where(_HAS_GRANDPARENT[:, None], a, ROOT_REFERENCE)


def decompose(joints_m: npt.ArrayLike, status: npt.ArrayLike) -> AngleSet:
    """The angle set of uniform skeletons (section 4.3).

    joints_m: (..., 20, 3) metres, sensor frame; status: (..., 20) JointStatus values.
    For bone b -> c with parent bone a -> b: a = normalise(Ja - Jb), b = normalise(Jc - Jb), theta = angle(a, b),
    n = normalise(a x b). The bone is valid only when a, b and c are all tracked (a root bone: b and c).
    Collinear bones (|a x b| ~ 0) have no defined axis: theta is 0 or pi and the axis is any unit vector
    perpendicular to a, chosen deterministically, so rebuilding still reproduces the bone.
    """
    joints = _check_joints(joints_m, "decompose")
    states = _check_status(status, joints, "decompose")
    lead = joints.shape[:-2]
    theta, axis, finite = _bone_angles(_measuring_pass(joints.reshape(-1, N_UNIFORM_JOINTS, 3), _BONES))
    valid = _joints_tracked(states.reshape(-1, N_UNIFORM_JOINTS)) & finite
    theta = np.where(valid, theta, 0.0)
    axis = np.where(valid, axis, _PLACEHOLDER_AXIS[:, None, None]).transpose(1, 2, 0).copy()
    return AngleSet(theta.reshape(*lead, N_BONES), axis.reshape(*lead, N_BONES, 3), valid.reshape(*lead, N_BONES))


def _tracked_ends(states: npt.NDArray[np.int8]) -> npt.NDArray[np.bool_]:
    """(N, 57): whether bone k's parent (column k), child (19 + k) and grandparent (38 + k) are tracked."""
    return _TRACKED_ENDS.take(states == _TRACKED)


def _joints_tracked(states: npt.NDArray[np.int8]) -> npt.NDArray[np.bool_]:
    """(N, 19): whether bone k's parent, child and (but for a root bone) grandparent joint are all tracked."""
    ends = _tracked_ends(states)
    k = N_BONES
    return np.asarray(ends[:, :k] & ends[:, k : 2 * k] & ends[:, 2 * k :])


class BodyMeasurements(NamedTuple):
    """What a FRAME body packet carries that is measured from the skeleton (sections 4.3 and 4.6), for (...) bodies.

    rotvec: (..., 19, 3) decompose(...).rotvec, radians; valid: (..., 19) its valid bits; bone_length_m: (..., 19)
    tracked_bone_lengths(...), metres, NaN where not both ends are tracked; alpha_deg, beta_deg: (...) as
    confidence_angles(joints_m, status) gives them, degrees.
    """

    rotvec: FloatArray
    valid: npt.NDArray[np.bool_]
    bone_length_m: FloatArray
    alpha_deg: FloatArray
    beta_deg: FloatArray


def body_measurements(joints_m: npt.ArrayLike, status: npt.ArrayLike) -> BodyMeasurements:
    """decompose, tracked_bone_lengths and confidence_angles of uniform skeletons together, in one measuring pass.

    joints_m: (..., 20, 3) metres, sensor frame; status: (..., 20) JointStatus values. The results are exactly those
    three functions' (see BodyMeasurements), at a fraction of their cost on the few bodies of one sensor frame:
    the node measures every frame this way (shared.packets.pack_bodies). As with confidence_angles, an infinite
    coordinate of a body-plane joint may raise a floating-point warning; NaN never does.
    """
    joints = _check_joints(joints_m, "body_measurements")
    states = _check_status(status, joints, "body_measurements").reshape(-1, N_UNIFORM_JOINTS)
    lead = joints.shape[:-2]
    flat = joints.reshape(-1, N_UNIFORM_JOINTS, 3)
    measured = _measuring_pass(flat, _BONES_AND_PLANES)
    theta, axis, finite = _bone_angles(measured)

    tracked_ends = _tracked_ends(states)
    k = N_BONES
    both_ends = tracked_ends[:, :k] & tracked_ends[:, k : 2 * k]
    valid = both_ends & tracked_ends[:, 2 * k :] & finite
    rotvec = np.zeros((len(flat), N_BONES, 3))
    # rotvec = axis * theta for valid bones, 0 for the others (decompose's theta 0 times its placeholder axis)
    np.multiply(axis, theta, out=rotvec.transpose(2, 0, 1), where=valid)
    width = _BONES_AND_PLANES.width
    bone_length = np.where(both_ends, measured.length_m[:, width : width + k], np.nan)

    yaw = _plane_yaw_deg(measured.unit_cross[:, :, k:])
    yaw = np.where(_planes_known(states), yaw, np.nan)
    if len(lead) == 1:  # (B, 20, 3), as the node packs: already in shape
        return BodyMeasurements(rotvec, valid, bone_length, yaw[:, 0], yaw[:, 1])
    return BodyMeasurements(
        rotvec.reshape(*lead, N_BONES, 3),
        valid.reshape(*lead, N_BONES),
        bone_length.reshape(*lead, N_BONES),
        yaw[:, 0].reshape(lead),
        yaw[:, 1].reshape(lead),
    )


def forward_kinematics(
    root_m: npt.ArrayLike,
    angles: AngleSet,
    bone_length_m: npt.ArrayLike,
    raw_joints_m: npt.ArrayLike,
    raw_status: npt.ArrayLike,
) -> tuple[FloatArray, npt.NDArray[np.int8]]:
    """Rebuild the uniform skeleton from the spine (section 4.4).

    root_m: (..., 3) Spine position; angles: an AngleSet with leading shape (...); bone_length_m: (..., 19) or (19,);
    raw_joints_m: (..., 20, 3) the sensor's own positions, used where a bone has no valid angle or no finite length
    (NaN allowed where a joint is unknown); raw_status: (..., 20).
    Returns joints (..., 20, 3) and status (..., 20): joints of valid bones are TRACKED and lie at the uniform
    bone length along the measured direction; the others take the raw position and are at most INFERRED.
    """
    raw = _check_joints(raw_joints_m, "forward_kinematics")
    raw_states = _check_status(raw_status, raw, "forward_kinematics")
    lead = raw.shape[:-2]
    lengths = np.broadcast_to(np.asarray(bone_length_m, dtype=np.float64), (*lead, N_BONES))
    root = np.broadcast_to(np.asarray(root_m, dtype=np.float64), (*lead, 3))
    # A bone of unknown length cannot be rebuilt: it falls back to the raw joint like a bone without a valid angle.
    valid = np.broadcast_to(angles.valid, (*lead, N_BONES)) & np.isfinite(lengths)

    a_raw = _reference_directions(raw)
    joints = np.empty_like(raw)
    joints[..., ROOT, :] = root
    directions = np.empty((*lead, N_BONES, 3))
    for level in BONE_LEVELS:  # five tree levels, each vectorised over its bones
        parent_bone = PARENT_BONE[level]
        has_parent = parent_bone >= 0
        from_rebuilt = has_parent & valid[..., np.maximum(parent_bone, 0)]
        a = np.where(from_rebuilt[..., None], -directions[..., np.maximum(parent_bone, 0), :], a_raw[..., level, :])
        d = rotate(a, angles.axis[..., level, :], angles.theta_rad[..., level])
        directions[..., level, :] = d
        parent = joints[..., BONE_PARENT[level], :]
        rebuilt = parent + lengths[..., level, None] * d
        joints[..., BONE_CHILD[level], :] = np.where(valid[..., level, None], rebuilt, raw[..., BONE_CHILD[level], :])

    status = np.minimum(raw_states, _INFERRED)
    status[..., BONE_CHILD] = np.where(valid, _TRACKED, status[..., BONE_CHILD])
    status[..., ROOT] = raw_states[..., ROOT]
    return joints, status


def uniform_skeleton(
    joints_m: npt.ArrayLike, status: npt.ArrayLike, bone_length_m: npt.ArrayLike
) -> tuple[FloatArray, npt.NDArray[np.int8]]:
    """Decompose then rebuild with the given bone lengths: the sensor's skeleton as a uniform skeleton.

    joints_m: (..., 20, 3); status: (..., 20); bone_length_m: (..., 19) or (19,).
    """
    joints = _check_joints(joints_m, "uniform_skeleton")
    states = _check_status(status, joints, "uniform_skeleton")
    angles = decompose(joints, states)
    return forward_kinematics(joints[..., ROOT, :], angles, bone_length_m, joints, states)


def confidence_angles(
    joints_m: npt.ArrayLike, status: npt.ArrayLike | None = None
) -> tuple[FloatArray, FloatArray]:
    """alpha (upper body) and beta (lower body), section 4.6: how far the actor is turned away from the sensor.

    joints_m: (..., 20, 3) sensor frame; status: (..., 20), optional.
    alpha averages the unit normals of the triangles (Spine, ShoulderLeft, ShoulderCenter) and
    (Spine, ShoulderRight, ShoulderCenter), both oriented to the actor's front; beta likewise from
    (Spine, HipLeft, HipCenter) and (Spine, HipRight, HipCenter). Each is the signed angle in degrees, about the
    vertical axis, between that normal and the direction toward the sensor (-Z): 0 face-on, positive when the actor
    has turned counter-clockwise seen from above, in (-180, 180]. NaN where a joint it needs is unknown or missing.
    Returns (alpha_deg, beta_deg), each (...).
    """
    joints = _check_joints(joints_m, "confidence_angles")
    states = None if status is None else _check_status(status, joints, "confidence_angles")
    lead = joints.shape[:-2]
    # Both planes at once, (N, 2): column 0 the shoulders (alpha), column 1 the hips (beta).
    yaw = _plane_yaw_deg(_measuring_pass(joints.reshape(-1, N_UNIFORM_JOINTS, 3), _PLANES).unit_cross)
    if states is not None:
        yaw = np.where(_planes_known(states.reshape(-1, N_UNIFORM_JOINTS)), yaw, np.nan)
    return yaw[:, 0].reshape(lead), yaw[:, 1].reshape(lead)


#: Table 1: |angle| below 10, 30 and 60 degrees gives rank 1, 2 and 3; anything else (or unknown) rank 4.
RANK_LIMITS_DEG = (10.0, 30.0, 60.0)


def rank_from_angle(angle_deg: npt.ArrayLike) -> npt.NDArray[np.int8]:
    """Table 1 ranks 1-4 from confidence angles in degrees (any shape); NaN is rank 4."""
    magnitude = np.abs(np.asarray(angle_deg, dtype=np.float64))
    rank = 1 + np.searchsorted(np.array(RANK_LIMITS_DEG), magnitude, side="right")
    return np.where(np.isfinite(magnitude), rank, 4).astype(np.int8)


# --- Bone lengths --------------------------------------------------------------------------------------------------

#: Default adult bone lengths in metres for a 1.75 m actor, by uniform bone (named by the joint each bone ends at).
DEFAULT_HEIGHT_M = 1.75
_DEFAULT_BONE_LENGTH_M = {
    "HipCenter": 0.10, "ShoulderCenter": 0.38, "Head": 0.20,
    "ShoulderLeft": 0.18, "ElbowLeft": 0.28, "WristLeft": 0.25, "HandLeft": 0.08,
    "ShoulderRight": 0.18, "ElbowRight": 0.28, "WristRight": 0.25, "HandRight": 0.08,
    "HipLeft": 0.10, "KneeLeft": 0.42, "AnkleLeft": 0.40, "FootLeft": 0.12,
    "HipRight": 0.10, "KneeRight": 0.42, "AnkleRight": 0.40, "FootRight": 0.12,
}  # fmt: skip


def default_bone_lengths(height_m: float = DEFAULT_HEIGHT_M) -> FloatArray:
    """(19,) default adult bone lengths in metres, scaled to `height_m`."""
    if not (0.5 <= height_m <= 2.5):
        raise ValueError(f"height_m must be within 0.5-2.5 m, got {height_m}")
    table = np.array([_DEFAULT_BONE_LENGTH_M[UNIFORM.joint_names[c]] for c in BONE_CHILD])
    return table * (height_m / DEFAULT_HEIGHT_M)


def bone_lengths(joints_m: npt.ArrayLike) -> FloatArray:
    """(..., 19) the length of each uniform bone in joints_m (..., 20, 3)."""
    joints = _check_joints(joints_m, "bone_lengths")
    return _norm(joints[..., BONE_CHILD, :] - joints[..., BONE_PARENT, :])


def tracked_bone_lengths(joints_m: npt.ArrayLike, status: npt.ArrayLike) -> FloatArray:
    """(..., 19) bone lengths where both ends are tracked, NaN elsewhere."""
    joints = _check_joints(joints_m, "tracked_bone_lengths")
    states = _check_status(status, joints, "tracked_bone_lengths")
    tracked = states == _TRACKED
    both = tracked[..., BONE_CHILD] & tracked[..., BONE_PARENT]
    return np.where(both, bone_lengths(joints), np.nan)


def estimate_bone_lengths(joints_m: npt.ArrayLike, status: npt.ArrayLike, frame_axis: int = 0) -> FloatArray:
    """An actor's own bone lengths: the median over frames of each bone where both its ends are tracked.

    joints_m: (..., F, ..., 20, 3) with frames along `frame_axis`; status likewise without the last axis.
    Returns the input's shape without the frame axis, (..., 19), NaN for a bone never tracked.
    """
    lengths = tracked_bone_lengths(joints_m, status)
    # joints end in (20, 3), lengths in (19,): a negative axis counts one place less from the end
    axis = frame_axis if frame_axis >= 0 else frame_axis + 1
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a bone never tracked stays NaN
        return np.asarray(np.nanmedian(lengths, axis=axis))
