"""BVH export of fused skeletons, for Blender, Maya and MotionBuilder.

The hierarchy is the uniform skeleton re-rooted at its hips, with every uniform joint a BVH joint of the same
name, so a joint's position read back from the file is the fused joint's:

    HipCenter (root: Xposition Yposition Zposition Zrotation Xrotation Yrotation)
      Spine - ShoulderCenter - Head
                             - ClavicleLeft  - ShoulderLeft - ElbowLeft - WristLeft - HandLeft
                             - ClavicleRight - ShoulderRight - ...
      PelvisLeft  - HipLeft  - KneeLeft  - AnkleLeft  - FootLeft
      PelvisRight - HipRight - ...

A BVH joint's rotation turns the offsets of all its children, so a joint with several children could only place
them all exactly if they kept their angles to each other, which fused joints do not. ClavicleLeft/Right and
PelvisLeft/Right are zero-offset joints (as in the CMU BVH files' LHipJoint) that give each such child bone its
own rotation; every other joint's rotation aims its one child bone exactly.

Offsets are the actor's estimated bone lengths along a T-pose facing +Z (arms along +X/-X for left/right, legs
down, feet forward); rotations are per frame, "Zrotation Xrotation Yrotation" (R = Rz Rx Ry, intrinsic), in
degrees. Coordinates are the hub's world frame (right-handed, +Y up, the reference sensor's), in centimetres by
default (`unit_m`). Positions read back equal the fused joints to float rounding when the bone lengths stay
constant over the clip. The engine keeps refining a person's bone lengths; the export takes each bone's median
over the clip, and a frame is then off by the change. `stretch=True` gives every joint position channels too
(its per-frame position under its parent), so positions read back equal the fused ones whatever the lengths do,
at the price of bones that change length slightly. A joint the fused skeleton lacks (NaN) keeps its parent's
rotation in that frame. See docs/outputs.md.

`export_bvh(recording, bvh_path)` exports the first person of a recording's fused stream; `write_bvh(path,
joints_m, bone_length_m, frame_time_s)` any sequence of uniform skeletons.
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from mocap_hub.outputs.rotations import (
    Rig,
    Segment,
    forward,
    global_rotations,
    local_rotations,
    rest_joints,
    rest_offsets,
    tpose_directions,
)
from shared.errors import ReaderError
from shared.topology import N_BONES, N_UNIFORM_JOINTS

FloatArray = npt.NDArray[np.float64]
log = logging.getLogger(__name__)

UNIT_CM = 0.01
_LEFT = (1.0, 0.0, 0.0)  # right-handed, +Y up, facing +Z: the actor's left is +X
_RIGHT = (-1.0, 0.0, 0.0)
_UP = (0.0, 1.0, 0.0)
_DOWN = (0.0, -1.0, 0.0)
_FORWARD = (0.0, 0.0, 1.0)
_BACK = (0.0, 0.0, -1.0)
ROTATION_CHANNELS = ("Zrotation", "Xrotation", "Yrotation")
POSITION_CHANNELS = ("Xposition", "Yposition", "Zposition")
_EULER_ORDER = "ZXY"  # intrinsic, matching ROTATION_CHANNELS
#: End Site offsets of the leaves, metres along their rest direction (a BVH joint needs one to be drawn)
_END_SITE_M = 0.05


def _arm(side: str, out: tuple[float, float, float]) -> list[Segment]:
    s = side
    return [
        Segment(f"Clavicle{s}", "ShoulderCenter", f"Shoulder{s}", "ShoulderCenter", out, "swing"),
        Segment(f"Shoulder{s}", f"Shoulder{s}", f"Elbow{s}", f"Clavicle{s}", out, "bend", (f"Wrist{s}",), _FORWARD),
        Segment(f"Elbow{s}", f"Elbow{s}", f"Wrist{s}", f"Shoulder{s}", out, "swing"),
        Segment(f"Wrist{s}", f"Wrist{s}", f"Hand{s}", f"Elbow{s}", out, "swing"),
        Segment(f"Hand{s}", f"Hand{s}", None, f"Wrist{s}", mode="parent"),
    ]


def _leg(side: str, out: tuple[float, float, float]) -> list[Segment]:
    s = side
    return [
        Segment(f"Pelvis{s}", "HipCenter", f"Hip{s}", "HipCenter", out, "swing"),
        Segment(f"Hip{s}", f"Hip{s}", f"Knee{s}", f"Pelvis{s}", _DOWN, "bend", (f"Ankle{s}",), _BACK),
        Segment(f"Knee{s}", f"Knee{s}", f"Ankle{s}", f"Hip{s}", _DOWN, "swing"),
        Segment(f"Ankle{s}", f"Ankle{s}", f"Foot{s}", f"Knee{s}", _FORWARD, "swing"),
        Segment(f"Foot{s}", f"Foot{s}", None, f"Ankle{s}", mode="parent"),
    ]


#: the exported hierarchy, parents first (the order joints appear in the file)
BVH_RIG = Rig([
    Segment("HipCenter", "HipCenter", "Spine", None, _UP, "lateral", ("HipLeft", "HipRight"), _RIGHT),
    Segment("Spine", "Spine", "ShoulderCenter", "HipCenter", _UP, "lateral", ("ShoulderLeft", "ShoulderRight"), _RIGHT),
    Segment("ShoulderCenter", "ShoulderCenter", "Head", "Spine", _UP, "lateral", ("ShoulderLeft", "ShoulderRight"), _RIGHT),
    Segment("Head", "Head", None, "ShoulderCenter", mode="parent"),
    *_arm("Left", _LEFT),
    *_arm("Right", _RIGHT),
    *_leg("Left", _LEFT),
    *_leg("Right", _RIGHT),
])  # fmt: skip
_REST_DIRECTIONS = tpose_directions(_LEFT, _FORWARD)
_LEAF_DIRECTION = {"Head": _UP, "HandLeft": _LEFT, "HandRight": _RIGHT, "FootLeft": _FORWARD, "FootRight": _FORWARD}


def _children(rig: Rig) -> list[list[int]]:
    children: list[list[int]] = [[] for _ in range(len(rig))]
    for k, p in enumerate(rig.parent_index.tolist()):
        if p >= 0:
            children[p].append(k)
    return children


def _translated(offsets: FloatArray, stretch: bool) -> npt.NDArray[np.bool_]:
    """(K,) which joints carry position channels: the root, and with stretch every joint with a bone to it."""
    moving = np.asarray(BVH_RIG.parent_index < 0, dtype=bool).copy()
    if stretch:
        moving |= np.linalg.norm(offsets, axis=1) > 0
    return moving


def _hierarchy(offsets: FloatArray, scale: float, translated: npt.NDArray[np.bool_]) -> list[str]:
    children = _children(BVH_RIG)
    lines = ["HIERARCHY"]

    def fmt(v: Iterable[float]) -> str:
        return " ".join(f"{x * scale:.6f}" for x in v)

    def emit(k: int, depth: int) -> None:
        pad = "\t" * depth
        name = BVH_RIG.names[k]
        root = BVH_RIG.parent_index[k] < 0
        lines.append(f"{pad}{'ROOT' if root else 'JOINT'} {name}")
        lines.append(pad + "{")
        lines.append(f"{pad}\tOFFSET {fmt(offsets[k])}")
        channels = (POSITION_CHANNELS if translated[k] else ()) + ROTATION_CHANNELS
        lines.append(f"{pad}\tCHANNELS {len(channels)} {' '.join(channels)}")
        for child in children[k]:
            emit(child, depth + 1)
        if not children[k]:
            lines.append(f"{pad}\tEnd Site")
            lines.append(pad + "\t{")
            end = np.asarray(_LEAF_DIRECTION.get(name, _UP)) * _END_SITE_M
            lines.append(f"{pad}\t\tOFFSET {fmt(end)}")
            lines.append(pad + "\t}")
        lines.append(pad + "}")

    emit(0, 0)
    return lines


def bvh_motion(joints_m: npt.ArrayLike, bone_length_m: npt.ArrayLike
               ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """The BVH pose of uniform skeletons.

    joints_m: (F, 20, 3) world frame, metres; bone_length_m: (19,). Returns (offsets_m (K, 3) the rest offsets,
    root_m (F, 3), euler_deg (F, K, 3) in ROTATION_CHANNELS order, local_m (F, K, 3) each joint's position in
    its parent's frame, which equals its offset where the skeleton has exactly these bone lengths), K =
    len(BVH_RIG).
    """
    joints = np.asarray(joints_m, dtype=np.float64)
    if joints.ndim != 3 or joints.shape[1:] != (N_UNIFORM_JOINTS, 3):
        raise ValueError(f"bvh: joints_m must be (F, {N_UNIFORM_JOINTS}, 3), got {joints.shape}")
    lengths = np.asarray(bone_length_m, dtype=np.float64)
    if lengths.shape != (N_BONES,) or not np.isfinite(lengths).all() or (lengths <= 0).any():
        raise ValueError(f"bvh: bone_length_m must be ({N_BONES},) positive lengths, got {lengths}")
    offsets = rest_offsets(BVH_RIG, rest_joints(_REST_DIRECTIONS, lengths))
    rotation = global_rotations(BVH_RIG, joints)
    local = local_rotations(BVH_RIG, rotation).reshape(-1, 3, 3)
    with warnings.catch_warnings():
        # At gimbal lock scipy sets the last angle to zero and says so; the angles still give the rotation.
        warnings.filterwarnings("ignore", message="Gimbal lock detected")
        euler = Rotation.from_matrix(local).as_euler(_EULER_ORDER, degrees=True).reshape(len(joints), -1, 3)
    root = joints[:, BVH_RIG.origin_index[0]]
    root = np.where(np.isfinite(root), root, 0.0)
    # Each joint's position relative to its parent joint, in the parent's rotated frame.
    parents = np.maximum(BVH_RIG.parent_index, 0)
    delta = joints[:, BVH_RIG.origin_index] - joints[:, BVH_RIG.origin_index[parents]]
    local_m = np.einsum("fkji,fkj->fki", rotation[:, parents], delta)
    local_m = np.where(np.isfinite(local_m), local_m, offsets)
    local_m[:, BVH_RIG.parent_index < 0] = 0.0
    return offsets, root, euler, local_m


def bvh_positions(offsets_m: FloatArray, root_m: FloatArray, euler_deg: FloatArray) -> FloatArray:
    """(F, K, 3): every BVH joint's position from the motion (this module's forward kinematics, for checks)."""
    local = Rotation.from_euler(_EULER_ORDER, euler_deg.reshape(-1, 3), degrees=True).as_matrix()
    local = local.reshape(*euler_deg.shape[:2], 3, 3)
    rotation = np.zeros_like(local)
    for k, p in enumerate(BVH_RIG.parent_index.tolist()):
        rotation[:, k] = local[:, k] if p < 0 else rotation[:, p] @ local[:, k]
    return forward(BVH_RIG, rotation, offsets_m, root_m)


def write_bvh(path: str | Path | IO[str], joints_m: npt.ArrayLike, bone_length_m: npt.ArrayLike,
              frame_time_s: float, unit_m: float = UNIT_CM, stretch: bool = False) -> int:
    """Write uniform skeletons (F, 20, 3) (world, metres) with bone lengths (19,) as BVH; returns F.

    unit_m: the length of one BVH unit in metres (0.01: centimetres, 1.0: metres). stretch: give every joint
    position channels too, carrying its per-frame position under its parent, so that positions read back equal
    the input even where its bone lengths change from frame to frame (the offsets stay the rest pose); without
    it (the default, what retargeting expects) bones keep the given lengths and only rotations move.
    """
    if not (frame_time_s > 0 and np.isfinite(frame_time_s)):
        raise ValueError(f"bvh: frame_time_s must be positive, got {frame_time_s}")
    if not unit_m > 0:
        raise ValueError(f"bvh: unit_m must be positive, got {unit_m}")
    offsets, root, euler, local_m = bvh_motion(joints_m, bone_length_m)
    local_m[:, 0] = root
    translated = _translated(offsets, stretch)
    scale = 1.0 / unit_m
    lines = _hierarchy(offsets, scale, translated)
    lines += ["MOTION", f"Frames: {len(root)}", f"Frame Time: {frame_time_s:.6f}"]
    # Per joint, in file order (depth first, as the hierarchy was written): its positions if any, then rotations.
    order = _file_order()
    columns = []
    for k in order:
        if translated[k]:
            columns.append(local_m[:, k] * scale)
        columns.append(euler[:, k])
    values = np.concatenate(columns, axis=1)
    lines += [" ".join(f"{v:.6f}" for v in row) for row in values.tolist()]
    text = "\n".join(lines) + "\n"
    if isinstance(path, str | Path):
        Path(path).write_text(text, encoding="utf-8")
    else:
        path.write(text)
    return len(root)


def _file_order() -> list[int]:
    """The segments in the order the hierarchy lists them (depth first), which is the order of the channels."""
    children = _children(BVH_RIG)
    order: list[int] = []
    stack = [0]
    while stack:
        k = stack.pop()
        order.append(k)
        stack.extend(reversed(children[k]))
    return order


def person_track(messages: Iterable[dict[str, Any]], person_id: int | None = None
                 ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """One person's fused joints from schema-1.0 skeleton messages.

    person_id None: the first person to appear. Returns (t_tick_ns (F,), joints_m (F, 20, 3), bone_length_m
    (F, 19)) over the ticks where that person is present.
    """
    times, joints, lengths = [], [], []
    for message in messages:
        if message.get("type") != "skeleton":
            continue
        for person in message.get("persons", ()):
            if person_id is None:
                person_id = int(person["id"])
            if int(person["id"]) != person_id:
                continue
            times.append(int(message["t_tick_ns"]))
            joints.append(np.array(person["joints_m"], dtype=np.float64))  # None -> NaN
            lengths.append(np.array(person.get("bone_length_m") or [np.nan] * N_BONES, dtype=np.float64))
    if not times:
        return np.zeros(0), np.zeros((0, N_UNIFORM_JOINTS, 3)), np.zeros((0, N_BONES))
    return np.array(times, dtype=np.float64), np.stack(joints), np.stack(lengths)


def clip_bone_lengths(joints_m: FloatArray, bone_length_m: FloatArray) -> FloatArray:
    """(19,) the bone lengths for a clip: per bone the median over frames of the fused skeleton's own lengths
    (joints_m (F, 20, 3)), else of the engine's reported estimates (bone_length_m (F, 19)), else the default."""
    from shared.kinematics import bone_lengths, default_bone_lengths

    default = default_bone_lengths()
    if len(joints_m) == 0:
        return default
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="All-NaN slice")
        measured = np.nanmedian(bone_lengths(joints_m), axis=0)
        reported = np.nanmedian(bone_length_m, axis=0)
    lengths = np.where(np.isfinite(measured) & (measured > 0), measured, reported)
    return np.where(np.isfinite(lengths) & (lengths > 0), lengths, default)


def export_ticks(path: str | Path, messages: Sequence[dict[str, Any]], person_id: int | None = None,
                 unit_m: float = UNIT_CM, stretch: bool = False) -> int:
    """BVH of one person over skeleton messages (schema 1.0, as recorded); returns the frames written.

    One frame per tick from the person's first tick to their last, so the clip keeps the recording's time (for
    sync with video or sound): a tick the person is missing from holds their last pose. The offsets are
    clip_bone_lengths(); the frame time is the median tick interval (the hub ticks on a grid).
    """
    times, joints, lengths = person_track(messages, person_id)
    if len(times) == 0:
        present = sorted({int(p["id"]) for m in messages if m.get("type") == "skeleton" for p in m.get("persons", ())})
        if person_id is not None and present:
            raise ReaderError(f"bvh: person {person_id} is not in the input; its fused persons are "
                              f"{', '.join(map(str, present))}")
        raise ReaderError("bvh: no fused person in the input (a recording without fused output, or empty)")
    ticks = np.array(sorted({int(m["t_tick_ns"]) for m in messages if m.get("type") == "skeleton"}),
                     dtype=np.float64)
    ticks = ticks[(ticks >= times[0]) & (ticks <= times[-1])]
    held = np.searchsorted(times, ticks, side="right") - 1  # each tick's latest frame of the person
    frame_time_s = float(np.median(np.diff(ticks))) / 1e9 if len(ticks) > 1 else 1.0 / 30.0
    return write_bvh(path, joints[held], clip_bone_lengths(joints, lengths), frame_time_s, unit_m, stretch)


def export_bvh(recording: str | Path, bvh_path: str | Path, person_id: int | None = None,
               unit_m: float = UNIT_CM, stretch: bool = False) -> int:
    """`mocap-hub export REC --bvh FILE`: the first person (or person_id) of a recording's fused stream.

    A fused message that is not a well-formed skeleton message (a damaged or foreign file) is skipped, counted
    in a warning; the file is written only once the recording has been read."""
    from mocap_hub.recording import RecordingReader, refuse_overwriting

    refuse_overwriting(recording, bvh_path, "--bvh")
    reader = RecordingReader(recording)
    messages, refused = [], 0
    for recorded in reader.messages():
        if recorded.kind != "fused" or not recorded.data:
            continue
        try:
            messages.append(_skeleton_message(recorded.data))
        except ValueError as exc:
            refused += 1
            if refused <= 5:
                log.warning("bvh: skipping the fused message at %d ns: %s", recorded.log_time_ns, exc)
    if refused:
        log.warning("bvh: %d fused messages of %s are not skeleton messages and were skipped", refused, recording)
    if reader.truncated:
        log.warning("bvh: the recording is not whole: %s", reader.truncated)
    return export_ticks(bvh_path, messages, person_id, unit_m, stretch)


def _skeleton_message(data: bytes) -> dict[str, Any]:
    """A recorded /fused message, checked as far as person_track and export_ticks read it; ValueError naming the
    first thing wrong. (Other message types pass: they are left out later.)"""
    from mocap_hub.recording import json_object

    message = json_object(data)
    if message.get("type") != "skeleton":
        return message
    t_tick_ns = message.get("t_tick_ns")
    if not isinstance(t_tick_ns, int) or isinstance(t_tick_ns, bool):
        raise ValueError(f"t_tick_ns must be an integer, got {t_tick_ns!r}")
    persons = message.get("persons", [])
    if not isinstance(persons, list):
        raise ValueError(f"persons must be a list, got {persons!r}")
    for person in persons:
        if not isinstance(person, dict) or not isinstance(person.get("id"), int) or isinstance(person["id"], bool):
            raise ValueError(f"a person must be an object with an integer id, got {str(person)[:60]}")
        try:
            joints = np.array(person.get("joints_m"), dtype=np.float64)  # None -> NaN
            lengths = person.get("bone_length_m")
            lengths = None if lengths is None else np.array(lengths, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"person {person['id']}: joints_m or bone_length_m are not numbers ({exc})") from None
        if joints.shape != (N_UNIFORM_JOINTS, 3) or (lengths is not None and lengths.shape != (N_BONES,)):
            raise ValueError(f"person {person['id']}: joints_m must be ({N_UNIFORM_JOINTS}, 3) and bone_length_m "
                             f"({N_BONES},), got {joints.shape} and {None if lengths is None else lengths.shape}")
    return message


def tick_messages(ticks: Iterable[Any]) -> list[dict[str, Any]]:
    """Engine FusedTicks as skeleton messages (mocap_hub.ws.tick_message), for export_ticks."""
    from mocap_hub.ws import tick_message

    return [tick_message(tick, seq) for seq, tick in enumerate(ticks, start=1)]


__all__ = ["BVH_RIG", "ROTATION_CHANNELS", "bvh_motion", "bvh_positions", "export_bvh", "export_ticks",
           "person_track", "tick_messages", "write_bvh"]
