"""Uniform skeletons to FRAME body packets and back: the node packs (section 4.3), the hub rebuilds (section 4.4).

The node sends each body as its angle set, rooted at the Spine, plus raw positions only for the joints whose bone
has no valid angle; the hub rebuilds the skeleton with its own bone-length table, so every sensor's skeleton of one
actor has the same bone lengths. Pure numpy, vectorised over bodies; the wire format itself is shared.protocol's.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from shared.kinematics import AngleSet, body_measurements, forward_kinematics
from shared.protocol import (
    MAX_BONE_LENGTH_M,
    MAX_COORDINATE_M,
    MAX_RAW_OFFSET_M,
    UINT64_MAX,
    BodyPacket,
)
from shared.topology import BONE_CHILD, N_BONES, N_UNIFORM_JOINTS, ROOT, UNIFORM, JointStatus

FloatArray = npt.NDArray[np.float64]
StatusArray = npt.NDArray[np.int8]

_TRACKED = int(JointStatus.TRACKED)  # plain numbers: an enum member costs a lookup at every use
_UNKNOWN = int(JointStatus.UNKNOWN)


def pack_bodies(
    body_ids: Sequence[int], joints_m: npt.ArrayLike, status: npt.ArrayLike
) -> tuple[BodyPacket, ...]:
    """Body packets for B uniform skeletons of one sensor frame.

    body_ids: B ints (0 .. 2**64-1, unique); joints_m: (B, 20, 3) metres, sensor frame, uniform joint order;
    status: (B, 20) JointStatus values.
    A joint with a non-finite position, one beyond MAX_COORDINATE_M or one further than MAX_RAW_OFFSET_M from the
    Spine on any axis is treated as UNKNOWN. Each packet holds the angle set (kinematics.decompose), the Spine
    position as root, raw positions for exactly the joints whose bone has no valid angle and whose status is not
    UNKNOWN (NaN elsewhere), the tracked bone lengths (NaN where not both ends are tracked or longer than
    MAX_BONE_LENGTH_M) and alpha/beta (kinematics.confidence_angles).
    Raises ValueError on bad shapes or statuses, or when a body's Spine has no usable position (drop that body).
    """
    joints = np.asarray(joints_m, dtype=np.float64)
    states = np.asarray(status)
    ids = [int(i) for i in body_ids]
    if joints.ndim != 3 or joints.shape[1:] != (N_UNIFORM_JOINTS, 3):
        raise ValueError(f"pack_bodies: joints_m must be (B, {N_UNIFORM_JOINTS}, 3), got {joints.shape}")
    if states.shape != joints.shape[:2]:
        raise ValueError(f"pack_bodies: status must be {joints.shape[:2]}, got {states.shape}")
    if len(ids) != len(joints):
        raise ValueError(f"pack_bodies: {len(ids)} body ids for {len(joints)} skeletons")
    if len(set(ids)) != len(ids) or any(not 0 <= i <= UINT64_MAX for i in ids):
        raise ValueError(f"pack_bodies: body ids must be unique and within 0 .. 2**64-1, got {ids}")
    if states.dtype.kind not in "iu" or (states.size and (states.min() < _UNKNOWN or states.max() > _TRACKED)):
        raise ValueError("pack_bodies: status values must be JointStatus 0, 1 or 2")
    if len(joints) == 0:
        return ()

    # The wire carries raw joints as offsets from the root of at most MAX_RAW_OFFSET_M: no human joint is that
    # far from the spine, so a joint that is comes from a tracking glitch. The usual frame passes a cheaper test
    # than the joint-by-joint one: every joint that near a root that far inside MAX_COORDINATE_M lies inside it
    # too. NaN fails it; the root is tested first, so that the offsets are finite or inf without a warning.
    # A frame whose only other joints are NaN and UNKNOWN (lost: the pipeline makes them so) passes a second cheap
    # test: an UNKNOWN joint's position enters no packet, and NaN raises no floating-point warning in measuring.
    root = joints[:, ROOT]
    if not np.abs(root).max() <= MAX_COORDINATE_M - MAX_RAW_OFFSET_M:
        joints, states = _without_unusable_joints(ids, joints, states)
    else:
        offset_m = np.abs(joints - root[:, None])
        if not offset_m.max() <= MAX_RAW_OFFSET_M:
            lost = np.isnan(offset_m) & (states == _UNKNOWN)[..., None]
            if not np.where(lost, 0.0, offset_m).max() <= MAX_RAW_OFFSET_M:
                joints, states = _without_unusable_joints(ids, joints, states)
    states = states.astype(np.int8)

    measured = body_measurements(joints, states)
    # The raw joints: those whose bone has no valid angle and whose status is not UNKNOWN (required_raw_joints).
    no_angle = np.zeros((len(ids), N_UNIFORM_JOINTS), dtype=bool)  # the root never travels raw
    no_angle[:, BONE_CHILD] = ~measured.valid
    raw = np.where((no_angle & (states != _UNKNOWN))[..., None], joints, np.nan)
    # A longer "bone" is a tracking glitch (NaN compares False: unmeasured bones stay NaN).
    lengths = measured.bone_length_m
    lengths = np.where(lengths <= MAX_BONE_LENGTH_M, lengths, np.nan)
    roots = root.copy()  # as usable joints left it: a body's root is usable or the body was refused
    rotvec, valid = measured.rotvec, measured.valid
    alpha_deg, beta_deg = measured.alpha_deg.tolist(), measured.beta_deg.tolist()  # Python floats
    return tuple(
        BodyPacket(
            body_id=ids[b],
            root_m=roots[b],
            rotvec=rotvec[b],
            valid=valid[b],
            raw_joints_m=raw[b],
            status=states[b],
            bone_length_m=lengths[b],
            alpha_deg=alpha_deg[b],
            beta_deg=beta_deg[b],
        )
        for b in range(len(ids))
    )


def _without_unusable_joints(
    ids: list[int], joints: FloatArray, states: npt.NDArray[np.integer]
) -> tuple[FloatArray, npt.NDArray[np.integer]]:
    """pack_bodies' joints (B, 20, 3) and statuses (B, 20) with unusable joints NaN and UNKNOWN (see there).

    Raises ValueError when a body's Spine is unusable. The root is checked first, so that the offsets from it are
    finite (inf - inf would warn).
    """
    usable = np.asarray(np.abs(joints) <= MAX_COORDINATE_M)  # False for NaN and infinities too
    if not usable[:, ROOT].all():
        bad = int(np.flatnonzero(~usable[:, ROOT].all(axis=-1))[0])
        raise ValueError(
            f"pack_bodies: body {ids[bad]} has no usable {UNIFORM.joint_names[ROOT]} position "
            f"{joints[bad, ROOT]} (finite, within {MAX_COORDINATE_M} m)"
        )
    usable &= np.abs(joints - joints[:, ROOT, None]) <= MAX_RAW_OFFSET_M
    usable_joint = np.asarray(usable.all(axis=-1))
    return np.where(usable_joint[..., None], joints, np.nan), np.where(usable_joint, states, _UNKNOWN)


def pack_body(body_id: int, joints_m: npt.ArrayLike, status: npt.ArrayLike) -> BodyPacket:
    """The body packet of one uniform skeleton: joints_m (20, 3) metres, sensor frame; status (20,). See pack_bodies."""
    joints = np.asarray(joints_m, dtype=np.float64)
    states = np.asarray(status)
    if joints.shape != (N_UNIFORM_JOINTS, 3):
        raise ValueError(f"pack_body: joints_m must be ({N_UNIFORM_JOINTS}, 3), got {joints.shape}")
    return pack_bodies([body_id], joints[None], states[None])[0]


def rebuild_bodies(
    packets: Sequence[BodyPacket], bone_length_m: npt.ArrayLike
) -> tuple[FloatArray, StatusArray]:
    """Rebuild B body packets as uniform skeletons by forward kinematics (section 4.4), in the sensor's frame.

    packets: B BodyPackets (as decoded); bone_length_m: (B, 19) or (19,) metres, the hub's table for each body.
    Returns joints_m (B, 20, 3) and status (B, 20): joints of valid bones are TRACKED, at the given bone length
    along the sent direction; the others take the raw position sent (NaN when UNKNOWN) and are at most INFERRED.
    """
    lengths = np.asarray(bone_length_m, dtype=np.float64)
    n = len(packets)
    if lengths.shape not in ((N_BONES,), (n, N_BONES)):
        raise ValueError(f"rebuild_bodies: bone_length_m must be ({N_BONES},) or ({n}, {N_BONES}), got {lengths.shape}")
    if n == 0:
        return np.empty((0, N_UNIFORM_JOINTS, 3)), np.empty((0, N_UNIFORM_JOINTS), dtype=np.int8)
    root = np.stack([np.asarray(p.root_m, dtype=np.float64) for p in packets])
    rotvec = np.stack([np.asarray(p.rotvec, dtype=np.float64) for p in packets])
    valid = np.stack([np.asarray(p.valid, dtype=bool) for p in packets])
    raw = np.stack([np.asarray(p.raw_joints_m, dtype=np.float64) for p in packets])
    status = np.stack([np.asarray(p.status, dtype=np.int8) for p in packets])
    raw[:, ROOT] = root  # the root travels apart from the raw joints
    return forward_kinematics(root, AngleSet.from_rotvec(rotvec, valid), lengths, raw, status)


def rebuild_body(packet: BodyPacket, bone_length_m: npt.ArrayLike) -> tuple[FloatArray, StatusArray]:
    """One packet rebuilt: joints_m (20, 3) and status (20,); bone_length_m (19,) metres. See rebuild_bodies."""
    joints, status = rebuild_bodies([packet], np.asarray(bone_length_m, dtype=np.float64)[None])
    return joints[0], status[0]
