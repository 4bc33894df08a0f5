"""The wire protocol between sensor nodes and the hub. This module alone touches msgpack and the multipart layout.

A message is a ZeroMQ multipart message of two frames, [type, body] (docs/protocol.md has the full layout):
- type: the MessageType's bytes (b"FRAME", ...), first, so routing and filtering never need to decode the body;
- body: one msgpack map holding "v": [major, minor] and the message's fields.

`encode(msg)` validates a message and returns its two frames; a node cannot send what the hub would reject.
`decode(frames)` checks the type and the size before unpacking, then validates every field (types, finite numbers,
ranges, known enums) and raises only `ProtocolError`, whose `.reason` is one of REJECT_REASONS, so the hub can count
rejects by reason. Arrays travel as little-endian raw bytes, never as lists of floats and never pickled. A FRAME's
bodies are packed compactly (quantised angle set of the valid bones, raw joints as small offsets from the root,
bit-packed flags): see `_checked_bodies_to_wire` for the layout; a one-body frame is at most 388 bytes.

Versioning: an unknown major is rejected; unknown keys of a known major are ignored, so a minor version may add
keys (with defaults) without breaking older peers.
"""

from __future__ import annotations

import enum
import math
import numbers
import struct
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, NoReturn, Self, TypeVar, cast

import msgpack
import numpy as np
import numpy.typing as npt

from shared.errors import ProtocolError
from shared.topology import (
    BONE_CHILD,
    BONE_GRANDPARENT,
    BONE_PARENT,
    N_BONES,
    N_UNIFORM_JOINTS,
    ROOT,
    TOPOLOGIES,
    JointStatus,
)

#: (major, minor). An unknown major is rejected; unknown keys of a known major are ignored.
PROTOCOL_VERSION = (1, 1)
#: The oldest minor whose FRAME bodies this decoder reads: 1.1 changed the body layout before the first release
#: (docs/protocol.md, Versioning), so a 1.0 FRAME is rejected as a version mismatch rather than misread.
MIN_FRAME_MINOR = 1

#: The fixed vocabulary of ProtocolError.reason, for counting rejects:
#: size (a frame over its limit), malformed (not two frames, not msgpack, not a map), version (missing or unknown
#: major), type (unknown message type), field (a key missing or of the wrong type or length), value (a field of the
#: right type whose value is out of range, not finite or inconsistent with the others).
REJECT_REASONS = ("size", "malformed", "version", "type", "field", "value")


class MessageType(enum.Enum):
    HELLO = b"HELLO"
    FRAME = b"FRAME"
    HEARTBEAT = b"HEARTBEAT"
    CLOCK_PING = b"CLOCK_PING"
    CLOCK_PONG = b"CLOCK_PONG"
    BYE = b"BYE"
    CONFIG = b"CONFIG"
    COMMAND = b"COMMAND"


# --- Limits ---------------------------------------------------------------------------------------------------------
MAX_ID_BYTES = 64  # node, sensor and setting ids, model and topology names, software version: UTF-8 bytes
MAX_TEXT_BYTES = 256  # free text (BYE reason, string settings)
MAX_BODIES = 8  # bodies per FRAME (Kinect v2 tracks 6)
MAX_COORDINATE_M = 20.0  # |x|, |y|, |z| of any position in a sensor's frame
MAX_BONE_LENGTH_M = 3.0
MAX_ROTVEC_RAD = math.pi + 1e-3  # an angle-set theta is in [0, pi]; the slack absorbs rounding
MAX_RATE_HZ = 1000.0
MAX_CONFIG_ENTRIES = 32
MAX_TILT_DEG = (90.0, 180.0)  # |pitch|, |roll|
MAX_COMMAND_TILT_DEG = 90.0
INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1
UINT64_MAX = 2**64 - 1

#: Largest body frame accepted per message type, checked before unpacking. The largest FRAME this version sends
#: (MAX_BODIES bodies, a 64-byte sensor id, tilt) is about 2.0 kB; the rest leaves room for later minor versions.
MAX_BODY_BYTES: dict[MessageType, int] = {
    MessageType.HELLO: 2048,
    MessageType.FRAME: 8192,
    MessageType.HEARTBEAT: 512,
    MessageType.CLOCK_PING: 256,
    MessageType.CLOCK_PONG: 512,
    MessageType.BYE: 1024,
    MessageType.CONFIG: 16384,
    MessageType.COMMAND: 256,
}
#: decode()'s default cap on any body, whatever its type
MAX_MESSAGE_BYTES = max(MAX_BODY_BYTES.values())
_MAX_TYPE_BYTES = max(len(t.value) for t in MessageType)

# --- FRAME quantisation -----------------------------------------------------------------------------------------
# Scales are integers so that decoding divides by an exact number: 1167 / 10000 is the double nearest 0.1167.
#: rotvec components travel as int16 in units of 0.1 mrad: the error is at most 0.05 mrad per component, below
#: 0.005 deg per bone, so bone directions stay within 0.03 deg after the tree's five levels.
ROTVEC_UNITS_PER_RAD = 10_000
#: raw joints travel as int16 offsets from the root (the Spine) in units of 0.1 mm: the error is at most 0.05 mm per
#: coordinate, so a valid bone whose reference direction comes from two raw joints (its parent bone has no angle)
#: stays within the angle set's accuracy; 1 mm units would cost up to 1.7 deg on a 6 cm hand bone. The offset is
#: limited to MAX_RAW_OFFSET_M per coordinate (int16 holds 3.2767 m): no joint of a human is more than about 1.2 m
#: from the spine, and a joint further off is a tracking glitch, which pack_body reports as unknown.
RAW_UNITS_PER_M = 10_000
MAX_RAW_OFFSET_M = 3.2
_MAX_RAW_OFFSET_UNITS = round(MAX_RAW_OFFSET_M * RAW_UNITS_PER_M)
#: bone lengths travel as uint16 in units of 0.1 mm; 0xFFFF means not measured (NaN)
BONE_LENGTH_UNITS_PER_M = 10_000
BONE_LENGTH_NAN = 0xFFFF
#: alpha and beta travel as int16 centidegrees; -32768 means unknown (NaN)
ANGLE_UNITS_PER_DEG = 100
ANGLE_NAN = -32768
_STATUS_SHIFTS = np.array([0, 2, 4, 6], dtype=np.uint8)  # four 2-bit statuses per byte, joint 0 in the low bits
_STATUS_BYTES = N_UNIFORM_JOINTS // 4
_BONE_BITS = np.arange(N_BONES, dtype=np.int64)
_JOINT_BITS = np.arange(N_UNIFORM_JOINTS, dtype=np.int64)
_TRACKED = np.int8(JointStatus.TRACKED)  # plain numbers: an enum member costs a lookup at every use
_UNKNOWN = np.int8(JointStatus.UNKNOWN)
_HAS_GRANDPARENT = BONE_GRANDPARENT >= 0
_GRANDPARENT = np.maximum(BONE_GRANDPARENT, 0)


def _reject(reason: str, message: str) -> NoReturn:
    raise ProtocolError(message, reason=reason)


# --- Typed access to decoded maps ------------------------------------------------------------------------------------
class _Fields:
    """Read typed, range-checked values from a decoded msgpack map; errors name the message and the key."""

    def __init__(self, fields: Any, where: str) -> None:
        if not isinstance(fields, Mapping):
            _reject("field", f"{where}: expected a map, got {type(fields).__name__}")
        self.fields = fields
        self.where = where

    def has(self, key: str) -> bool:
        return self.fields.get(key) is not None

    def value(self, key: str) -> Any:
        if key not in self.fields:
            _reject("field", f"{self.where}: missing field {key!r}")
        return self.fields[key]

    def text(self, key: str, *, max_bytes: int = MAX_ID_BYTES, allow_empty: bool = False) -> str:
        value = self.value(key)
        if not isinstance(value, str):
            _reject("field", f"{self.where}.{key}: expected a string, got {type(value).__name__}")
        return _check_text(value, f"{self.where}.{key}", max_bytes=max_bytes, allow_empty=allow_empty)

    def integer(self, key: str, lo: int, hi: int) -> int:
        return _check_integer(self.value(key), f"{self.where}.{key}", lo, hi)

    def boolean(self, key: str) -> bool:
        value = self.value(key)
        if not isinstance(value, bool):
            _reject("field", f"{self.where}.{key}: expected a boolean, got {type(value).__name__}")
        return value

    def number(self, key: str, lo: float, hi: float, *, lo_open: bool = False) -> float:
        return _check_number(self.value(key), f"{self.where}.{key}", lo, hi, lo_open=lo_open)

    def optional_pair(self, key: str, limits: tuple[tuple[float, float], tuple[float, float]]) -> tuple[float, float] | None:
        if not self.has(key):
            return None
        value = self.fields[key]
        if not isinstance(value, list | tuple) or len(value) != 2:
            _reject("field", f"{self.where}.{key}: expected a pair of numbers")
        first = _check_number(value[0], f"{self.where}.{key}[0]", *limits[0])
        second = _check_number(value[1], f"{self.where}.{key}[1]", *limits[1])
        return (first, second)

    def binary(self, key: str, n_bytes: int | None = None) -> bytes:
        value = self.value(key)
        if not isinstance(value, bytes):
            _reject("field", f"{self.where}.{key}: expected bytes, got {type(value).__name__}")
        if n_bytes is not None and len(value) != n_bytes:
            _reject("field", f"{self.where}.{key}: expected {n_bytes} bytes, got {len(value)}")
        return value


def _check_text(value: str, where: str, *, max_bytes: int, allow_empty: bool) -> str:
    if not value and not allow_empty:
        _reject("value", f"{where}: must not be empty")
    if not value.isprintable():
        _reject("value", f"{where}: contains control or unprintable characters")
    if len(value.encode("utf-8")) > max_bytes:
        _reject("value", f"{where}: longer than {max_bytes} bytes")
    return value


def _check_integer(value: Any, where: str, lo: int, hi: int) -> int:
    if not isinstance(value, int) or isinstance(value, bool):
        _reject("field", f"{where}: expected an integer, got {type(value).__name__}")
    if not lo <= value <= hi:
        _reject("value", f"{where}: {value} is outside [{lo}, {hi}]")
    return value


def _check_number(value: Any, where: str, lo: float, hi: float, *, lo_open: bool = False) -> float:
    if not isinstance(value, int | float) or isinstance(value, bool):
        _reject("field", f"{where}: expected a number, got {type(value).__name__}")
    number = float(value)  # a huge int raises OverflowError here; decode() turns it into ProtocolError
    if not math.isfinite(number):
        _reject("value", f"{where}: {number} is not finite")
    if number > hi or number < lo or (lo_open and number == lo):
        _reject("value", f"{where}: {number} is outside {'(' if lo_open else '['}{lo}, {hi}]")
    return number


# --- Python values for msgpack: numpy scalars become plain numbers, so a node may pass them --------------------------
def _plain(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    return value


def _plain_number(value: Any) -> Any:
    value = _plain(value)
    if isinstance(value, numbers.Real) and not isinstance(value, bool):
        return float(value)
    return value


def _plain_pair(value: Any) -> Any:
    if isinstance(value, tuple | list | np.ndarray):
        return [_plain_number(v) for v in value]
    return value


# --- FRAME bodies -------------------------------------------------------------------------------------------------
def required_raw_joints(valid: npt.ArrayLike, status: npt.ArrayLike) -> npt.NDArray[np.bool_]:
    """(..., 20) bool: the joints whose position must travel raw in a BodyPacket.

    valid: (..., 19) bool, the angle set's valid bits; status: (..., 20) JointStatus values.
    A joint travels raw when its bone has no valid angle and its status is not UNKNOWN; the root (Spine) never
    does, its position travels as root_m.
    """
    valid_bones = np.asarray(valid, dtype=bool)
    states = np.asarray(status)
    has_angle = np.ones((*valid_bones.shape[:-1], N_UNIFORM_JOINTS), dtype=bool)
    has_angle[..., BONE_CHILD] = valid_bones
    return ~has_angle & (states != _UNKNOWN)


def _angle_joints_tracked(status: npt.NDArray[np.integer]) -> npt.NDArray[np.bool_]:
    """(..., 19): whether every joint an angle is measured from is tracked (section 4.3), so the bone may be valid."""
    tracked = status == _TRACKED
    grandparent = tracked[..., _GRANDPARENT] | ~_HAS_GRANDPARENT
    return np.asarray(tracked[..., BONE_PARENT] & tracked[..., BONE_CHILD] & grandparent, dtype=bool)


def _check_body_arrays(
    root: npt.NDArray[np.float64],
    rotvec: npt.NDArray[np.float64],
    valid: npt.NDArray[np.bool_],
    raw: npt.NDArray[np.float64],
    raw_mask: npt.NDArray[np.bool_],
    status: npt.NDArray[np.integer],
    bone_length: npt.NDArray[np.float64],
    angles_deg: npt.NDArray[np.float64],
) -> None:
    """Value checks shared by encode and decode, over B stacked bodies (B, ...).

    encode runs them on a packet's own arrays before quantising, decode on the wire's values: the quantisation
    rules (a rounding that would cross a limit truncates toward zero instead) keep whatever passes here on encoding
    passing on decoding. rotvec is checked only for valid bones and raw only for the joints in raw_mask: nothing
    else travels. The raw joints' offsets from the root are checked in wire units by _check_raw_offsets.
    """

    def reject_body(bad: npt.ArrayLike, what: str) -> NoReturn:
        flags = np.asarray(bad)
        body = int(np.flatnonzero(flags.reshape(len(flags), -1).any(axis=1))[0])
        _reject("value", f"FRAME.bodies[{body}]: {what}")

    def within(values: npt.NDArray[np.float64], limit: float) -> npt.NDArray[np.bool_]:
        return np.abs(values) <= limit  # False for NaN and infinities too

    root_ok = within(root, MAX_COORDINATE_M)
    if not root_ok.all():
        reject_body(~root_ok, f"root_m must be finite and within {MAX_COORDINATE_M} m")
    in_box = within(rotvec, MAX_ROTVEC_RAD).all(axis=-1) | ~valid
    if not in_box.all():
        reject_body(~in_box, "rotvec must be finite")
    sent = np.where((valid & in_box)[..., None], rotvec, 0.0)
    too_long = _rotation_rad(sent) > MAX_ROTVEC_RAD
    if too_long.any():
        reject_body(too_long, f"an angle-set rotation exceeds {MAX_ROTVEC_RAD:.4f} rad")
    bad_status = (status < _UNKNOWN) | (status > _TRACKED)
    if bad_status.any():
        reject_body(bad_status, "status must be 0 (unknown), 1 (inferred) or 2 (tracked)")
    untracked_angle = valid & ~_angle_joints_tracked(status)
    if untracked_angle.any():
        reject_body(untracked_angle, "a valid angle needs its three joints tracked (section 4.3)")
    missing_raw = required_raw_joints(valid, status) & ~raw_mask
    if missing_raw.any():
        reject_body(missing_raw, "a joint with no valid angle and a known status needs its raw position")
    bad_raw = raw_mask & ~within(raw, MAX_COORDINATE_M).all(axis=-1)
    if bad_raw.any():
        reject_body(bad_raw, f"raw positions must be finite and within {MAX_COORDINATE_M} m")
    length_ok = np.isnan(bone_length) | ((bone_length >= 0.0) & (bone_length <= MAX_BONE_LENGTH_M))
    if not length_ok.all():
        reject_body(~length_ok, f"bone lengths must be NaN or within [0, {MAX_BONE_LENGTH_M}] m")
    angle_ok = np.isnan(angles_deg) | within(angles_deg, 180.0)
    if not angle_ok.all():
        reject_body(~angle_ok, "alpha_deg and beta_deg must be NaN or within [-180, 180]")


def _rotation_rad(rotvec: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """(...,) the rotation angle of rotvecs (..., 3): one expression for encode and decode, so that they agree."""
    return np.sqrt((rotvec * rotvec).sum(axis=-1))


def _check_raw_offsets(offset_units: npt.NDArray[np.floating | np.integer], raw_mask: npt.NDArray[np.bool_]) -> None:
    """Raw joints' offsets from the root, (B, 20, 3) in RAW_UNITS_PER_M units: within MAX_RAW_OFFSET_M a coordinate."""
    far = raw_mask & (np.abs(offset_units) > _MAX_RAW_OFFSET_UNITS).any(axis=-1)
    if far.any():
        body = int(np.flatnonzero(far.any(axis=-1))[0])
        _reject("value", f"FRAME.bodies[{body}]: a raw joint is more than {MAX_RAW_OFFSET_M} m from the root")


def _stack_field(
    bodies: Sequence[BodyPacket], name: str, shape: tuple[int, ...], dtype: type, kinds: str = "iufb"
) -> npt.NDArray[Any]:
    """np.stack of one array field over bodies, as dtype, after checking each body's shape and dtype kind."""
    arrays = []
    for i, body in enumerate(bodies):
        try:
            array = np.asarray(getattr(body, name))
            if array.dtype.kind not in kinds:
                raise TypeError(f"dtype {array.dtype}")
            array = array.astype(dtype, copy=False)
        except (TypeError, ValueError) as exc:
            _reject("field", f"FRAME.bodies[{i}].{name}: not a numeric array ({exc})")
        if array.shape != shape:
            _reject("field", f"FRAME.bodies[{i}].{name}: shape must be {shape}, got {array.shape}")
        arrays.append(array)
    return arrays[0][None] if len(arrays) == 1 else np.stack(arrays)


def _bodies_to_wire(bodies: Sequence[BodyPacket]) -> list[dict[str, Any]]:
    """The compact wire form of a FRAME's bodies, validated and quantised (the layout: _checked_bodies_to_wire).

    A node encodes a frame every 33 ms, with caches cold from other work, so what counts is the number of Python
    and numpy calls: usual bodies take a fast path (_wire_body_if_usual) that gives the checked path's bytes with a
    third of its calls, and anything it does not accept goes through _checked_bodies_to_wire, which names what is
    wrong. tests/shared/test_protocol_encode_fast_path.py pins that both paths give the same bytes wherever the fast
    one answers.
    """
    if not bodies:
        return []
    if len(bodies) <= MAX_BODIES:
        maps = []
        for body in bodies:
            wire = _wire_body_if_usual(body)
            if wire is None:
                break
            maps.append(wire)
        else:
            if len(maps) < 2 or len({m["id"] for m in maps}) == len(maps):
                return maps
    return _checked_bodies_to_wire(bodies)


def _checked_bodies_to_wire(bodies: Sequence[BodyPacket]) -> list[dict[str, Any]]:
    """The compact wire form of a FRAME's bodies, validated and quantised together (vectorised over bodies).

    One msgpack map per body (docs/protocol.md has the byte budget):
      "id"   int, body_id (0 .. 2**64-1)
      "root" 12 bytes, root_m as 3 float32
      "ok"   int, valid bits: bit k set when bone k has a valid angle
      "rv"   6 bytes per set bit of "ok": the valid bones' rotvecs as int16, ROTVEC_UNITS_PER_RAD per radian,
             in bone order
      "st"   5 bytes, status: 2 bits per joint, joint j in bits 2(j%4).. of byte j//4
      "rm"   int, raw mask: bit j set when joint j's raw position follows
      "raw"  6 bytes per set bit of "rm": the raw joint minus the root (as sent, float32) as int16,
             RAW_UNITS_PER_M per metre, x, y, z, in joint order
      "bl"   38 bytes, bone_length_m (19,) as uint16, BONE_LENGTH_UNITS_PER_M per metre, BONE_LENGTH_NAN for NaN
      "ab"   4 bytes, alpha_deg and beta_deg as int16 centidegrees, ANGLE_NAN for NaN
    The raw mask is exactly `required_raw_joints(valid, status)`. Rotvecs of invalid bones and raw values of the
    other joints are not sent (nor checked); decoding gives 0 and NaN there.
    """
    if not bodies:
        return []
    ids: list[int] = []
    angles = np.empty((len(bodies), 2))
    for i, body in enumerate(bodies):
        if not isinstance(body, BodyPacket):
            _reject("field", f"FRAME.bodies[{i}]: expected a BodyPacket, got {type(body).__name__}")
        ids.append(_check_integer(_plain(body.body_id), f"FRAME.bodies[{i}].body_id", 0, UINT64_MAX))
        for j, name in enumerate(("alpha_deg", "beta_deg")):
            value = _plain(getattr(body, name))
            if not isinstance(value, int | float) or isinstance(value, bool):
                _reject("field", f"FRAME.bodies[{i}].{name}: expected a number, got {type(value).__name__}")
            angles[i, j] = value
    if len(set(ids)) != len(ids):
        _reject("value", "FRAME.bodies: body ids must be unique within a frame")
    root = _stack_field(bodies, "root_m", (3,), np.float64)
    rotvec = _stack_field(bodies, "rotvec", (N_BONES, 3), np.float64)
    valid = _stack_field(bodies, "valid", (N_BONES,), bool, kinds="biu")
    raw = _stack_field(bodies, "raw_joints_m", (N_UNIFORM_JOINTS, 3), np.float64)
    status = _stack_field(bodies, "status", (N_UNIFORM_JOINTS,), np.int64, kinds="iub")
    bone_length = _stack_field(bodies, "bone_length_m", (N_BONES,), np.float64)
    raw_mask = required_raw_joints(valid, status)
    _check_body_arrays(root, rotvec, valid, raw, raw_mask, status, bone_length, angles)  # before any narrowing cast

    rotvec_units = np.where(valid[..., None], rotvec, 0.0) * ROTVEC_UNITS_PER_RAD
    quantised = np.rint(rotvec_units)
    # Rounding may push a rotation of nearly MAX_ROTVEC_RAD past it; truncating toward zero never does.
    over = _rotation_rad(quantised / ROTVEC_UNITS_PER_RAD) > MAX_ROTVEC_RAD  # as decode will check it
    if over.any():
        quantised = np.where(over[..., None], np.trunc(rotvec_units), quantised)
    rv16 = quantised.astype("<i2")

    root32 = root.astype("<f4")
    root_sent = root32.astype(np.float64)[:, None, :]  # offsets from the root the hub will see
    offset = (np.where(raw_mask[..., None], raw, root_sent) - root_sent) * RAW_UNITS_PER_M
    offset_units = np.rint(offset)
    _check_raw_offsets(offset_units, raw_mask)
    # The decoded joint is root + offset: where rounding would carry it past MAX_COORDINATE_M, truncate the offset
    # toward the root instead; the result lies between root and joint, both inside the limit.
    outside = np.abs(root_sent + offset_units / RAW_UNITS_PER_M) > MAX_COORDINATE_M
    if outside.any():
        offset_units = np.where(outside, np.trunc(offset), offset_units)
    raw16 = offset_units.astype("<i2")

    valid_bits = (valid.astype(np.int64) << _BONE_BITS).sum(axis=-1)
    raw_bits = (raw_mask.astype(np.int64) << _JOINT_BITS).sum(axis=-1)
    status_bytes = (status.astype(np.uint8).reshape(-1, _STATUS_BYTES, 4) << _STATUS_SHIFTS).sum(axis=-1, dtype=np.uint8)
    lengths = np.where(np.isnan(bone_length), BONE_LENGTH_NAN, np.rint(bone_length * BONE_LENGTH_UNITS_PER_M))
    centideg = np.where(np.isnan(angles), ANGLE_NAN, np.rint(angles * ANGLE_UNITS_PER_DEG))
    lengths16 = lengths.astype("<u2")
    angles16 = centideg.astype("<i2")
    return [
        {
            "id": ids[i],
            "root": root32[i].tobytes(),
            "ok": int(valid_bits[i]),
            "rv": rv16[i][valid[i]].tobytes(),
            "st": status_bytes[i].tobytes(),
            "rm": int(raw_bits[i]),
            "raw": raw16[i][raw_mask[i]].tobytes(),
            "bl": lengths16[i].tobytes(),
            "ab": angles16[i].tobytes(),
        }
        for i in range(len(bodies))
    ]


def _bodies_from_wire(maps: Any) -> tuple[BodyPacket, ...]:
    """Parse and validate a FRAME's list of body maps (the inverse of _bodies_to_wire).

    The hub decodes about a thousand frames a second, so well-formed bodies take a fast path (_body_if_valid)
    that runs the same checks as _checked_bodies_from_wire on integers and a few small arrays; a body the fast path
    does not accept goes through _checked_bodies_from_wire, which names what is wrong. A body the fast path accepts
    is final: tests/shared/test_protocol_fast_path.py pins that both paths agree wherever the fast one answers.
    """
    if type(maps) is list and len(maps) <= MAX_BODIES:
        bodies = []
        for body in maps:
            packet = _body_if_valid(body)
            if packet is None:
                break
            bodies.append(packet)
        else:
            if len(bodies) < 2 or len({b.body_id for b in bodies}) == len(bodies):
                return tuple(bodies)
    return _checked_bodies_from_wire(maps)


# Lookup tables of the fast path, from the topology (a status byte holds joints 4i .. 4i+3, 2 bits each).
def _status_byte_tables() -> tuple[npt.NDArray[np.int8], list[list[int]]]:
    """(256, 4) statuses of every byte value, and per byte position a table of packed facts about it."""
    statuses = (np.arange(256, dtype=np.uint8)[:, None] >> _STATUS_SHIFTS & 3).astype(np.int8)
    needs = [{int(j) for j in (BONE_PARENT[k], BONE_CHILD[k], BONE_GRANDPARENT[k]) if j >= 0} for k in range(N_BONES)]
    tables = []
    for position in range(_STATUS_BYTES):
        table = []
        for byte in range(256):
            joint_status = {4 * position + q: int(statuses[byte, q]) for q in range(4)}
            untracked = [j for j, s in joint_status.items() if s != _TRACKED]
            known = sum(1 << j for j, s in joint_status.items() if s != _UNKNOWN)
            untracked_bones = sum(1 << k for k in range(N_BONES) if needs[k] & set(untracked))
            bad = any(s > _TRACKED for s in joint_status.values())
            table.append(untracked_bones | known << _KNOWN_SHIFT | bad << _BAD_STATUS_BIT)
        tables.append(table)
    return statuses, tables


#: the packed facts of a status byte (OR-ed over the bytes): bits 0-18 the bones whose angle needs a joint of the
#: byte that is not tracked (section 4.3), bits 20-39 the joints whose status is known, bit 40 a status of 3
_KNOWN_SHIFT = 20
_BAD_STATUS_BIT = _KNOWN_SHIFT + N_UNIFORM_JOINTS
_BONES_MASK = (1 << N_BONES) - 1
_JOINTS_MASK = (1 << N_UNIFORM_JOINTS) - 1
_STATUS_OF_BYTE, _STATUS_FACTS = _status_byte_tables()
#: the joints whose position an angle set gives, by halves of the valid bits: the root and each valid bone's child
_HALF_BONES = 10
_ANGLE_JOINTS_LOW = [sum(1 << int(BONE_CHILD[k]) for k in range(_HALF_BONES) if bits >> k & 1) for bits in
                     range(1 << _HALF_BONES)]
_ANGLE_JOINTS_HIGH = [sum(1 << int(BONE_CHILD[_HALF_BONES + k]) for k in range(N_BONES - _HALF_BONES) if bits >> k & 1)
                      for bits in range(1 << (N_BONES - _HALF_BONES))]
_ROOT_BIT = 1 << ROOT
_MAX_BONE_LENGTH_UNITS = round(MAX_BONE_LENGTH_M * BONE_LENGTH_UNITS_PER_M)
_MAX_ANGLE_UNITS = 180 * ANGLE_UNITS_PER_DEG
_ROOT_STRUCT = struct.Struct("<3f")
_ANGLES_STRUCT = struct.Struct("<2h")


def _bits_array(bits: int, n: int) -> npt.NDArray[np.bool_]:
    """(n,) bool: bit k of `bits` (little-endian), for k < n."""
    return np.unpackbits(np.frombuffer(bits.to_bytes(4, "little"), dtype=np.uint8), count=n,
                         bitorder="little").view(np.bool_)


def _body_fields(body: Any) -> tuple[Any, ...] | None:
    """The checks on one body map's keys, types, sizes and status bytes that _body_if_valid and
    _usual_body_fields share: (body_id, root_bytes, valid_bits, rv, st, raw_bits, raw_bytes, bl, ab,
    required_bits), or None where they refuse. required_bits: the joints that must travel raw."""
    if type(body) is not dict:
        return None
    get = body.get
    body_id, root_bytes, valid_bits, rv, st, raw_bits, raw_bytes, bl, ab = (
        get("id"), get("root"), get("ok"), get("rv"), get("st"), get("rm"), get("raw"), get("bl"), get("ab"))
    if not (type(body_id) is int and 0 <= body_id <= UINT64_MAX
            and type(valid_bits) is int and 0 <= valid_bits <= _BONES_MASK
            and type(raw_bits) is int and 0 <= raw_bits <= _JOINTS_MASK and not raw_bits & _ROOT_BIT
            and type(root_bytes) is bytes and len(root_bytes) == 12
            and type(rv) is bytes and len(rv) == 6 * valid_bits.bit_count()
            and type(st) is bytes and len(st) == _STATUS_BYTES
            and type(raw_bytes) is bytes and len(raw_bytes) == 6 * raw_bits.bit_count()
            and type(bl) is bytes and len(bl) == 2 * N_BONES
            and type(ab) is bytes and len(ab) == 4):
        return None
    facts = 0
    for position, byte in enumerate(st):
        facts |= _STATUS_FACTS[position][byte]
    if facts >> _BAD_STATUS_BIT or valid_bits & facts:  # a status of 3; a valid angle on an untracked joint
        return None
    angle_joints = _ROOT_BIT | _ANGLE_JOINTS_LOW[valid_bits & 0x3FF] | _ANGLE_JOINTS_HIGH[valid_bits >> _HALF_BONES]
    required_bits = facts >> _KNOWN_SHIFT & _JOINTS_MASK & ~angle_joints
    return body_id, root_bytes, valid_bits, rv, st, raw_bits, raw_bytes, bl, ab, required_bits


def _body_if_valid(body: Any) -> BodyPacket | None:
    """One body map as a BodyPacket if it passes every check of _checked_bodies_from_wire, else None.

    The checks are those of _check_body_arrays and _check_raw_offsets, on what travels: the status and validity
    rules on bit masks (_STATUS_FACTS), the limits on the integer units where dividing by the unit is exact
    (bone lengths, angles), and on floats as the checked path computes them where it is not (rotvecs, raw joints).
    """
    fields = _body_fields(body)
    if fields is None:
        return None
    body_id, root_bytes, valid_bits, rv, st, raw_bits, raw_bytes, bl, ab, required_bits = fields
    if required_bits & ~raw_bits:  # a joint with no angle and a known status travels raw
        return None
    x, y, z = _ROOT_STRUCT.unpack(root_bytes)
    if not (-MAX_COORDINATE_M <= x <= MAX_COORDINATE_M and -MAX_COORDINATE_M <= y <= MAX_COORDINATE_M
            and -MAX_COORDINATE_M <= z <= MAX_COORDINATE_M):  # False for NaN too
        return None
    alpha_units, beta_units = _ANGLES_STRUCT.unpack(ab)
    if not (-_MAX_ANGLE_UNITS <= alpha_units <= _MAX_ANGLE_UNITS or alpha_units == ANGLE_NAN) or not (
            -_MAX_ANGLE_UNITS <= beta_units <= _MAX_ANGLE_UNITS or beta_units == ANGLE_NAN):
        return None
    length_units = np.frombuffer(bl, dtype="<u2")
    bone_length = length_units / BONE_LENGTH_UNITS_PER_M
    bone_length[length_units == BONE_LENGTH_NAN] = np.nan
    if np.fmax.reduce(bone_length) > MAX_BONE_LENGTH_M:  # fmax skips NaN: not measured passes
        return None

    valid = _bits_array(valid_bits, N_BONES)
    rotvec = np.zeros((N_BONES, 3))
    if valid_bits:
        sent = np.frombuffer(rv, dtype="<i2").reshape(-1, 3) / ROTVEC_UNITS_PER_RAD
        # int16 units are never NaN, so max() is the whole check. _body_if_valid's check of each component is
        # implied: a component over MAX_ROTVEC_RAD is at least 3.1426 (units of 0.1 mrad), a rotation angle of at
        # least that, far more than rounding's few ulps above the limit.
        if _rotation_rad(sent).max() > MAX_ROTVEC_RAD:
            return None
        rotvec[valid] = sent
    raw = np.full((N_UNIFORM_JOINTS, 3), np.nan)
    root = np.array((x, y, z))
    if raw_bits:
        offset_units = np.frombuffer(raw_bytes, dtype="<i2").reshape(-1, 3).astype(np.int32)  # abs(-32768) fits
        if np.abs(offset_units).max() > _MAX_RAW_OFFSET_UNITS:
            return None
        joints = root + offset_units / RAW_UNITS_PER_M  # the checked path's expression, value for value
        if np.abs(joints).max() > MAX_COORDINATE_M:  # finite: a checked root plus int16 offsets
            return None
        if raw_bits == required_bits:
            raw[_bits_array(raw_bits, N_UNIFORM_JOINTS)] = joints
        else:  # a later minor version may send more raw joints than this one needs; keep exactly the documented
            required = _bits_array(required_bits, N_UNIFORM_JOINTS)
            raw[required] = joints[required[_bits_array(raw_bits, N_UNIFORM_JOINTS)]]
    return BodyPacket(
        body_id=body_id,
        root_m=root,
        rotvec=rotvec,
        valid=valid,
        raw_joints_m=raw,
        status=_STATUS_OF_BYTE[np.frombuffer(st, dtype=np.uint8)].reshape(N_UNIFORM_JOINTS),
        bone_length_m=bone_length,
        alpha_deg=math.nan if alpha_units == ANGLE_NAN else alpha_units / ANGLE_UNITS_PER_DEG,
        beta_deg=math.nan if beta_units == ANGLE_NAN else beta_units / ANGLE_UNITS_PER_DEG,
    )


def _status_facts(status_bytes: bytes) -> int:
    """The packed facts (_STATUS_FACTS) of a body's five status bytes, OR-ed together."""
    facts = 0
    for position, byte in enumerate(status_bytes):
        facts |= _STATUS_FACTS[position][byte]
    return facts


# Tables of the encoder's fast path.
_F64, _BOOL, _I8 = np.dtype(np.float64), np.dtype(np.bool_), np.dtype(np.int8)
_STATUS_VALUES = bytes(range(int(_UNKNOWN), int(_TRACKED) + 1))  # what a status byte may hold: 0, 1, 2
#: Statuses (one byte each) to the wire's 2-bit fields, on the whole body as one integer: with joint j's status in
#: bits 8j.., OR-ing the integer shifted right by 6, 12 and 18 moves joints 4i+1, 4i+2, 4i+3 next to joint 4i
#: (bits 32i..32i+7, every status below 4), and this mask keeps those bytes; the packed bytes are then every 4th.
_STATUS_LANES = sum(0xFF << 32 * i for i in range(_STATUS_BYTES))
#: A rotvec whose rounded units have a squared norm up to this lies a unit inside MAX_ROTVEC_RAD after rounding,
#: and inside it before (rounding moves it by at most sqrt(3)/2 units): both of the checked path's limits hold
#: without its truncation (integers: the squares are exact).
_FAST_MAX_ROTVEC_UNITS_SQ = math.floor((MAX_ROTVEC_RAD * ROTVEC_UNITS_PER_RAD - 1.0) ** 2)
#: A raw joint this far inside MAX_COORDINATE_M stays inside it however its offset rounds (half a unit, 0.05 mm).
_FAST_MAX_RAW_M = MAX_COORDINATE_M - 1.0 / RAW_UNITS_PER_M
#: Bone lengths that round to at most this many units were below MAX_BONE_LENGTH_M before rounding.
_FAST_MAX_BONE_LENGTH_UNITS = _MAX_BONE_LENGTH_UNITS - 1
_JOINT_MASKS: dict[int, npt.NDArray[np.bool_]] = {}  # raw masks by their bits: a sensor sends few different ones


def _joint_mask(bits: int) -> npt.NDArray[np.bool_]:
    """(20,) bool of joint bits, cached (read-only)."""
    mask = _JOINT_MASKS.get(bits)
    if mask is None:
        if len(_JOINT_MASKS) >= 1024:
            _JOINT_MASKS.clear()
        mask = _bits_array(bits, N_UNIFORM_JOINTS)
        mask.setflags(write=False)
        _JOINT_MASKS[bits] = mask
    return mask


def _centideg_if_usual(angle_deg: float) -> int | None:
    """alpha or beta in wire units (ANGLE_NAN for NaN), None outside [-180, 180]. round() rounds half to even,
    as np.rint does."""
    if angle_deg != angle_deg:
        return ANGLE_NAN
    if not -180.0 <= angle_deg <= 180.0:
        return None
    return round(angle_deg * ANGLE_UNITS_PER_DEG)


def _wire_body_if_usual(body: Any) -> dict[str, Any] | None:
    """One body's wire map, byte for byte _checked_bodies_to_wire's, if the body is a usual one; else None.

    Usual: a BodyPacket with exactly the dtypes the node's packer and the decoder produce (float64 arrays, bool
    valid, int8 status, Python int id and float angles) that passes _check_body_arrays and _check_raw_offsets with a
    margin that rules out the checked path's rare truncations (see _FAST_MAX_*), so both paths quantise alike. The
    status and validity rules run on bit masks, as in the decoder's fast path (_STATUS_FACTS); the limits on the
    values gathered for the wire. Anything else, valid or not, is for the checked path to encode or to reject.
    """
    if type(body) is not BodyPacket:
        return None
    body_id, alpha_deg, beta_deg = body.body_id, body.alpha_deg, body.beta_deg
    root, rotvec, valid, raw = body.root_m, body.rotvec, body.valid, body.raw_joints_m
    status, bone_length = body.status, body.bone_length_m
    if not (type(body_id) is int and 0 <= body_id <= UINT64_MAX
            and type(alpha_deg) is float and type(beta_deg) is float
            and type(root) is np.ndarray and root.dtype is _F64 and root.shape == (3,)
            and type(rotvec) is np.ndarray and rotvec.dtype is _F64 and rotvec.shape == (N_BONES, 3)
            and type(valid) is np.ndarray and valid.dtype is _BOOL and valid.shape == (N_BONES,)
            and type(raw) is np.ndarray and raw.dtype is _F64 and raw.shape == (N_UNIFORM_JOINTS, 3)
            and type(status) is np.ndarray and status.dtype is _I8 and status.shape == (N_UNIFORM_JOINTS,)
            and type(bone_length) is np.ndarray and bone_length.dtype is _F64 and bone_length.shape == (N_BONES,)):
        return None
    alpha_units, beta_units = _centideg_if_usual(alpha_deg), _centideg_if_usual(beta_deg)
    x, y, z = root.tolist()
    if (alpha_units is None or beta_units is None
            or not (-MAX_COORDINATE_M <= x <= MAX_COORDINATE_M and -MAX_COORDINATE_M <= y <= MAX_COORDINATE_M
                    and -MAX_COORDINATE_M <= z <= MAX_COORDINATE_M)):  # False for NaN too
        return None

    joint_status = status.tobytes()
    if joint_status.translate(None, _STATUS_VALUES):  # a status other than 0, 1, 2
        return None
    lanes = int.from_bytes(joint_status, "little")
    status_bytes = ((lanes | lanes >> 6 | lanes >> 12 | lanes >> 18) & _STATUS_LANES).to_bytes(
        4 * _STATUS_BYTES, "little")[::4]
    facts = _status_facts(status_bytes)
    valid_bits = int.from_bytes(np.packbits(valid, bitorder="little").tobytes(), "little")
    if valid_bits & facts:  # a valid angle on an untracked joint (section 4.3)
        return None
    angle_joints = _ROOT_BIT | _ANGLE_JOINTS_LOW[valid_bits & 0x3FF] | _ANGLE_JOINTS_HIGH[valid_bits >> _HALF_BONES]
    raw_bits = facts >> _KNOWN_SHIFT & _JOINTS_MASK & ~angle_joints  # required_raw_joints(valid, status)

    rv = b""
    if valid_bits:
        sent = rotvec[valid]
        if not np.abs(sent).max() <= MAX_ROTVEC_RAD:  # False for NaN too; no overflow in what follows
            return None
        units = np.rint(sent * ROTVEC_UNITS_PER_RAD)
        if (units * units).sum(axis=1).max() > _FAST_MAX_ROTVEC_UNITS_SQ:
            return None
        rv = units.astype("<i2").tobytes()
    root_bytes = _ROOT_STRUCT.pack(x, y, z)
    raw_bytes = b""
    if raw_bits:
        joints = raw[_joint_mask(raw_bits)]
        if not np.abs(joints).max() <= _FAST_MAX_RAW_M:
            return None
        # offsets from the root as sent (float32), as the checked path computes them
        offset_units = np.rint((joints - _ROOT_STRUCT.unpack(root_bytes)) * RAW_UNITS_PER_M)
        if not np.abs(offset_units).max() <= _MAX_RAW_OFFSET_UNITS:
            return None
        raw_bytes = offset_units.astype("<i2").tobytes()
    length_units = np.rint(bone_length * BONE_LENGTH_UNITS_PER_M)
    # fmax and fmin skip NaN (not measured); a body with no bone measured gives NaN, which passes as it should
    if np.fmax.reduce(length_units) > _FAST_MAX_BONE_LENGTH_UNITS or np.fmin.reduce(bone_length) < 0.0:
        return None
    return {
        "id": body_id,
        "root": root_bytes,
        "ok": valid_bits,
        "rv": rv,
        "st": status_bytes,
        "rm": raw_bits,
        "raw": raw_bytes,
        "bl": np.fmin(length_units, float(BONE_LENGTH_NAN)).astype("<u2").tobytes(),  # fmin: NaN becomes the NaN code
        "ab": _ANGLES_STRUCT.pack(alpha_units, beta_units),
    }


def _checked_bodies_from_wire(maps: Any) -> tuple[BodyPacket, ...]:
    """_bodies_from_wire on whatever the fast path refused, vectorised over bodies: every check in turn, raising a
    ProtocolError that names the first failing field of the first bad body."""
    if not isinstance(maps, list | tuple):
        _reject("field", f"FRAME.bodies: expected a list, got {type(maps).__name__}")
    if len(maps) > MAX_BODIES:
        _reject("value", f"FRAME.bodies: {len(maps)} bodies, at most {MAX_BODIES}")
    if not maps:
        return ()
    ids, roots, rvs, valid_bits, states, raw_bits, raws, lengths, angles = ([] for _ in range(9))
    for i, body in enumerate(maps):
        f = _Fields(body, f"FRAME.bodies[{i}]")
        ids.append(f.integer("id", 0, UINT64_MAX))
        roots.append(f.binary("root", 12))
        bits = f.integer("ok", 0, 2**N_BONES - 1)
        valid_bits.append(bits)
        rvs.append(f.binary("rv", 6 * bits.bit_count()))
        states.append(f.binary("st", _STATUS_BYTES))
        mask = f.integer("rm", 0, 2**N_UNIFORM_JOINTS - 1)
        if mask >> ROOT & 1:
            _reject("value", f"FRAME.bodies[{i}].rm: the root travels as 'root', not raw")
        raw_bits.append(mask)
        raws.append(f.binary("raw", 6 * mask.bit_count()))
        lengths.append(f.binary("bl", 2 * N_BONES))
        angles.append(f.binary("ab", 4))
    if len(set(ids)) != len(ids):
        _reject("value", "FRAME.bodies: body ids must be unique within a frame")

    n = len(maps)
    with np.errstate(invalid="ignore"):  # a signalling NaN from the wire warns when widened; the checks reject it
        root = np.frombuffer(b"".join(roots), dtype="<f4").reshape(n, 3).astype(np.float64)
    valid = (np.array(valid_bits, dtype=np.int64)[:, None] >> _BONE_BITS & 1).astype(bool)
    rotvec = np.zeros((n, N_BONES, 3))
    rotvec[valid] = np.frombuffer(b"".join(rvs), dtype="<i2").reshape(-1, 3) / ROTVEC_UNITS_PER_RAD
    packed = np.frombuffer(b"".join(states), dtype=np.uint8).reshape(n, _STATUS_BYTES)
    status = (packed[:, :, None] >> _STATUS_SHIFTS & 3).reshape(n, N_UNIFORM_JOINTS).astype(np.int8)
    raw_mask = (np.array(raw_bits, dtype=np.int64)[:, None] >> _JOINT_BITS & 1).astype(bool)
    offset_units = np.zeros((n, N_UNIFORM_JOINTS, 3))
    offset_units[raw_mask] = np.frombuffer(b"".join(raws), dtype="<i2").reshape(-1, 3)
    _check_raw_offsets(offset_units, raw_mask)
    # The same expression as the encoder's, so that a decoded joint encodes again to the same offset.
    raw = np.where(raw_mask[..., None], root[:, None, :] + offset_units / RAW_UNITS_PER_M, np.nan)
    length_units = np.frombuffer(b"".join(lengths), dtype="<u2").reshape(n, N_BONES)
    bone_length = np.where(length_units == BONE_LENGTH_NAN, np.nan, length_units / BONE_LENGTH_UNITS_PER_M)
    angle_units = np.frombuffer(b"".join(angles), dtype="<i2").reshape(n, 2)
    angles_deg = np.where(angle_units == ANGLE_NAN, np.nan, angle_units / ANGLE_UNITS_PER_DEG)
    _check_body_arrays(root, rotvec, valid, raw, raw_mask, status, bone_length, angles_deg)
    # A later minor version may send more raw joints than this one needs; keep exactly the documented ones.
    raw[~required_raw_joints(valid, status)] = np.nan
    return tuple(
        BodyPacket(
            body_id=ids[i],
            root_m=root[i],
            rotvec=rotvec[i],
            valid=valid[i],
            raw_joints_m=raw[i],
            status=status[i],
            bone_length_m=bone_length[i],
            alpha_deg=float(angles_deg[i, 0]),
            beta_deg=float(angles_deg[i, 1]),
        )
        for i in range(n)
    )


# --- Messages -------------------------------------------------------------------------------------------------------
_PITCH_ROLL_LIMITS = ((-MAX_TILT_DEG[0], MAX_TILT_DEG[0]), (-MAX_TILT_DEG[1], MAX_TILT_DEG[1]))


@dataclass(frozen=True)
class Hello:
    """Node to hub, on connect: who this node is and what its sensor is."""

    message_type: ClassVar[MessageType] = MessageType.HELLO

    node_id: str
    sensor_id: str
    sensor_model: str  # "kinect_v1" | "kinect_v2" | "azure_kinect" | "orbbec_femto" | "simulated"
    topology: str  # the name of the sensor's own topology (shared.topology.TOPOLOGIES)
    software_version: str
    rate_hz: float = 30.0
    tilt_deg: tuple[float, float] | None = None  # (pitch, roll) from an accelerometer, when the sensor has one
    fov_deg: tuple[float, float] | None = None  # (horizontal, vertical)
    depth_range_m: tuple[float, float] | None = None  # (near, far)

    def to_wire(self) -> dict[str, Any]:
        wire = {
            "node_id": self.node_id,
            "sensor_id": self.sensor_id,
            "sensor_model": self.sensor_model,
            "topology": self.topology,
            "software_version": self.software_version,
            "rate_hz": _plain_number(self.rate_hz),
        }
        for key in ("tilt_deg", "fov_deg", "depth_range_m"):
            if getattr(self, key) is not None:
                wire[key] = _plain_pair(getattr(self, key))
        return wire

    @classmethod
    def from_wire(cls, fields: Mapping[str, Any]) -> Self:
        f = _Fields(fields, "HELLO")
        topology = f.text("topology")
        if topology not in TOPOLOGIES:
            _reject("value", f"HELLO.topology: unknown topology {topology!r}; known: {', '.join(TOPOLOGIES)}")
        depth_range = f.optional_pair("depth_range_m", ((0.0, MAX_COORDINATE_M), (0.0, MAX_COORDINATE_M)))
        if depth_range is not None and not depth_range[0] < depth_range[1]:
            _reject("value", f"HELLO.depth_range_m: near {depth_range[0]} must be below far {depth_range[1]}")
        fov = f.optional_pair("fov_deg", ((0.0, 180.0), (0.0, 180.0)))
        if fov is not None and min(fov) <= 0.0:
            _reject("value", f"HELLO.fov_deg: {fov} must be positive")
        sensor_id = f.text("sensor_id")
        if "/" in sensor_id:  # the hub's REST API names a sensor in one path segment (/api/sensors/{id})
            _reject("value", f"HELLO.sensor_id: {sensor_id!r} must not contain '/'")
        return cls(
            node_id=f.text("node_id"),
            sensor_id=sensor_id,
            sensor_model=f.text("sensor_model"),
            topology=topology,
            software_version=f.text("software_version"),
            rate_hz=f.number("rate_hz", 0.0, MAX_RATE_HZ, lo_open=True),
            tilt_deg=f.optional_pair("tilt_deg", _PITCH_ROLL_LIMITS),
            fov_deg=fov,
            depth_range_m=depth_range,
        )


@dataclass(frozen=True, eq=False)
class BodyPacket:
    """One tracked body of one frame, on the uniform skeleton, in the sensor's camera frame (metres).

    root_m: (3,) Spine position. rotvec: (19, 3) the angle set as axis-angle vectors (shared.kinematics.AngleSet).
    valid: (19,) bool. raw_joints_m: (20, 3), carried only for joints whose bone has no valid angle and whose status
    is not UNKNOWN (`required_raw_joints`); NaN elsewhere after decoding. status: (20,) int8 JointStatus.
    bone_length_m: (19,) measured this frame, NaN where not measured. alpha_deg, beta_deg: confidence angles
    (section 4.6), NaN when unknown. Decoded packets carry the wire's quantisation (see ROTVEC_UNITS_PER_RAD etc.).
    """

    body_id: int
    root_m: npt.NDArray[np.float64]
    rotvec: npt.NDArray[np.float64]
    valid: npt.NDArray[np.bool_]
    raw_joints_m: npt.NDArray[np.float64]
    status: npt.NDArray[np.int8]
    bone_length_m: npt.NDArray[np.float64]
    alpha_deg: float
    beta_deg: float

    def to_wire(self) -> dict[str, Any]:
        return _bodies_to_wire([self])[0]

    @classmethod
    def from_wire(cls, fields: Mapping[str, Any]) -> BodyPacket:
        return _bodies_from_wire([fields])[0]


@dataclass(frozen=True, eq=False)
class Frame:
    """Node to hub, one per captured sensor frame. t_capture_ns is on the node's own clock."""

    message_type: ClassVar[MessageType] = MessageType.FRAME

    sensor_id: str
    seq: int
    t_capture_ns: int
    bodies: tuple[BodyPacket, ...] = ()
    tilt_deg: tuple[float, float] | None = None

    def to_wire(self) -> dict[str, Any]:
        bodies = self.bodies
        if not isinstance(bodies, tuple | list):
            _reject("field", f"FRAME.bodies: expected a tuple of BodyPacket, got {type(bodies).__name__}")
        if len(bodies) > MAX_BODIES:
            _reject("value", f"FRAME.bodies: {len(bodies)} bodies, at most {MAX_BODIES}")
        wire = {
            "sensor_id": self.sensor_id,
            "seq": _plain(self.seq),
            "t_capture_ns": _plain(self.t_capture_ns),
            "bodies": _bodies_to_wire(bodies),
        }
        if self.tilt_deg is not None:
            wire["tilt_deg"] = _plain_pair(self.tilt_deg)
        return wire

    @classmethod
    def from_wire(cls, fields: Mapping[str, Any]) -> Self:
        f = _Fields(fields, "FRAME")
        sensor_id, seq, t_capture_ns, tilt_deg = _frame_envelope(f)
        return cls(sensor_id, seq, t_capture_ns, _bodies_from_wire(f.value("bodies")), tilt_deg)


def _frame_envelope(f: _Fields) -> tuple[str, int, int, tuple[float, float] | None]:
    """A FRAME's fields other than its bodies, checked: (sensor_id, seq, t_capture_ns, tilt_deg)."""
    return (
        f.text("sensor_id"),
        f.integer("seq", 0, INT64_MAX),
        f.integer("t_capture_ns", INT64_MIN, INT64_MAX),
        f.optional_pair("tilt_deg", _PITCH_ROLL_LIMITS),
    )


def _usual_frame_envelope(wire: dict[str, Any]) -> bool:
    """Whether a FRAME's wire map passes _frame_envelope, for the usual types (str, int, a pair of floats); False
    does not mean it fails: _frame_envelope decides (a node encodes 30 frames a second: this costs a fifth)."""
    sensor_id, seq, t_capture_ns, tilt = wire["sensor_id"], wire["seq"], wire["t_capture_ns"], wire.get("tilt_deg")
    return (
        type(sensor_id) is str and sensor_id.isprintable() and 0 < len(sensor_id.encode("utf-8")) <= MAX_ID_BYTES
        and type(seq) is int and 0 <= seq <= INT64_MAX
        and type(t_capture_ns) is int and INT64_MIN <= t_capture_ns <= INT64_MAX
        and (tilt is None or (
            type(tilt) is list and len(tilt) == 2 and type(tilt[0]) is float and type(tilt[1]) is float
            and -MAX_TILT_DEG[0] <= tilt[0] <= MAX_TILT_DEG[0] and -MAX_TILT_DEG[1] <= tilt[1] <= MAX_TILT_DEG[1]
        ))  # NaN fails the comparisons; an infinity lies outside the limits
    )  # fmt: skip


@dataclass(frozen=True)
class Heartbeat:
    """Node to hub at 1 Hz, with the node's counters."""

    message_type: ClassVar[MessageType] = MessageType.HEARTBEAT

    sensor_id: str
    t_node_ns: int
    frames_read: int = 0
    frames_sent: int = 0
    frames_dropped: int = 0
    paused: bool = False

    def to_wire(self) -> dict[str, Any]:
        return {
            "sensor_id": self.sensor_id,
            "t_node_ns": _plain(self.t_node_ns),
            "frames_read": _plain(self.frames_read),
            "frames_sent": _plain(self.frames_sent),
            "frames_dropped": _plain(self.frames_dropped),
            "paused": _plain(self.paused),
        }

    @classmethod
    def from_wire(cls, fields: Mapping[str, Any]) -> Self:
        f = _Fields(fields, "HEARTBEAT")
        return cls(
            sensor_id=f.text("sensor_id"),
            t_node_ns=f.integer("t_node_ns", INT64_MIN, INT64_MAX),
            frames_read=f.integer("frames_read", 0, INT64_MAX),
            frames_sent=f.integer("frames_sent", 0, INT64_MAX),
            frames_dropped=f.integer("frames_dropped", 0, INT64_MAX),
            paused=f.boolean("paused"),
        )


@dataclass(frozen=True)
class ClockPing:
    """Hub to node: t_hub_send_ns on the hub's clock."""

    message_type: ClassVar[MessageType] = MessageType.CLOCK_PING

    ping_id: int
    t_hub_send_ns: int

    def to_wire(self) -> dict[str, Any]:
        return {"ping_id": _plain(self.ping_id), "t_hub_send_ns": _plain(self.t_hub_send_ns)}

    @classmethod
    def from_wire(cls, fields: Mapping[str, Any]) -> Self:
        f = _Fields(fields, "CLOCK_PING")
        return cls(
            ping_id=f.integer("ping_id", 0, INT64_MAX),
            t_hub_send_ns=f.integer("t_hub_send_ns", INT64_MIN, INT64_MAX),
        )


@dataclass(frozen=True)
class ClockPong:
    """Node to hub: the ping echoed with the node's receive and send times on the node's clock."""

    message_type: ClassVar[MessageType] = MessageType.CLOCK_PONG

    sensor_id: str
    ping_id: int
    t_hub_send_ns: int
    t_node_recv_ns: int
    t_node_send_ns: int

    def to_wire(self) -> dict[str, Any]:
        return {
            "sensor_id": self.sensor_id,
            "ping_id": _plain(self.ping_id),
            "t_hub_send_ns": _plain(self.t_hub_send_ns),
            "t_node_recv_ns": _plain(self.t_node_recv_ns),
            "t_node_send_ns": _plain(self.t_node_send_ns),
        }

    @classmethod
    def from_wire(cls, fields: Mapping[str, Any]) -> Self:
        f = _Fields(fields, "CLOCK_PONG")
        return cls(
            sensor_id=f.text("sensor_id"),
            ping_id=f.integer("ping_id", 0, INT64_MAX),
            t_hub_send_ns=f.integer("t_hub_send_ns", INT64_MIN, INT64_MAX),
            t_node_recv_ns=f.integer("t_node_recv_ns", INT64_MIN, INT64_MAX),
            t_node_send_ns=f.integer("t_node_send_ns", INT64_MIN, INT64_MAX),
        )


@dataclass(frozen=True)
class Bye:
    """Node to hub, on a clean stop."""

    message_type: ClassVar[MessageType] = MessageType.BYE

    sensor_id: str
    reason: str = ""

    def to_wire(self) -> dict[str, Any]:
        return {"sensor_id": self.sensor_id, "reason": self.reason}

    @classmethod
    def from_wire(cls, fields: Mapping[str, Any]) -> Self:
        f = _Fields(fields, "BYE")
        return cls(sensor_id=f.text("sensor_id"), reason=f.text("reason", max_bytes=MAX_TEXT_BYTES, allow_empty=True))


#: Settings the node knows, with their checks: (expected Python type, low, high) for numbers, or bool.
_KNOWN_SETTINGS: dict[str, tuple[type, float, float] | type] = {
    "rate_hz": (float, 0.0, MAX_RATE_HZ),
    "smoothing": bool,
    "resend_hello": bool,
}


@dataclass(frozen=True)
class Config:
    """Hub to node: settings to apply (known keys: rate_hz, smoothing, resend_hello; others ignored by the node).

    Values are bool, int (int64), finite float or str (at most MAX_TEXT_BYTES); at most MAX_CONFIG_ENTRIES keys.
    """

    message_type: ClassVar[MessageType] = MessageType.CONFIG

    settings: dict[str, float | int | str | bool] = field(default_factory=dict)

    def to_wire(self) -> dict[str, Any]:
        settings = self.settings
        if isinstance(settings, Mapping):
            settings = {_plain(k): _plain(v) for k, v in settings.items()}
        return {"settings": settings}

    @classmethod
    def from_wire(cls, fields: Mapping[str, Any]) -> Self:
        f = _Fields(fields, "CONFIG")
        raw = f.value("settings")
        if not isinstance(raw, Mapping):
            _reject("field", f"CONFIG.settings: expected a map, got {type(raw).__name__}")
        if len(raw) > MAX_CONFIG_ENTRIES:
            _reject("value", f"CONFIG.settings: {len(raw)} entries, at most {MAX_CONFIG_ENTRIES}")
        settings: dict[str, float | int | str | bool] = {}
        for key, value in raw.items():
            if not isinstance(key, str):
                _reject("field", f"CONFIG.settings: keys must be strings, got {type(key).__name__}")
            where = f"CONFIG.settings[{key!r}]"
            _check_text(key, "CONFIG.settings key", max_bytes=MAX_ID_BYTES, allow_empty=False)
            known = _KNOWN_SETTINGS.get(key)
            if known is bool:
                if not isinstance(value, bool):
                    _reject("field", f"{where}: expected a boolean, got {type(value).__name__}")
                settings[key] = value
            elif isinstance(known, tuple):
                settings[key] = _check_number(value, where, known[1], known[2], lo_open=True)
            elif isinstance(value, bool):  # before int: a bool is an int to Python
                settings[key] = value
            elif isinstance(value, int):
                if not INT64_MIN <= value <= INT64_MAX:
                    _reject("value", f"{where}: {value} is outside int64")
                settings[key] = value
            elif isinstance(value, float):
                settings[key] = _check_number(value, where, -math.inf, math.inf)
            elif isinstance(value, str):
                settings[key] = _check_text(value, where, max_bytes=MAX_TEXT_BYTES, allow_empty=True)
            else:
                _reject("field", f"{where}: expected bool, int, float or str, got {type(value).__name__}")
        return cls(settings=settings)


class CommandName(enum.Enum):
    PAUSE = "pause"
    RESUME = "resume"
    SET_TILT = "set_tilt"
    SET_RATE = "set_rate"


#: Commands that take a value, with its range: set_tilt in degrees, set_rate in Hz (above 0).
_COMMAND_VALUE_LIMITS = {
    CommandName.SET_TILT: (-MAX_COMMAND_TILT_DEG, MAX_COMMAND_TILT_DEG, False),
    CommandName.SET_RATE: (0.0, MAX_RATE_HZ, True),
}


@dataclass(frozen=True)
class Command:
    """Hub to node: a command; `value` is degrees for set_tilt and Hz for set_rate, None for pause and resume."""

    message_type: ClassVar[MessageType] = MessageType.COMMAND

    name: CommandName
    value: float | None = None

    def to_wire(self) -> dict[str, Any]:
        wire = {"name": self.name.value if isinstance(self.name, CommandName) else self.name}
        if self.value is not None:
            wire["value"] = _plain_number(self.value)
        return wire

    @classmethod
    def from_wire(cls, fields: Mapping[str, Any]) -> Self:
        f = _Fields(fields, "COMMAND")
        text = f.text("name")
        try:
            name = CommandName(text)
        except ValueError:
            _reject("value", f"COMMAND.name: unknown command {text!r}; known: {', '.join(c.value for c in CommandName)}")
        limits = _COMMAND_VALUE_LIMITS.get(name)
        if limits is None:
            if f.has("value"):
                _reject("value", f"COMMAND {name.value} takes no value")
            return cls(name=name)
        if not f.has("value"):
            _reject("field", f"COMMAND {name.value} needs a value")
        return cls(name=name, value=f.number("value", limits[0], limits[1], lo_open=limits[2]))


Message = Hello | Frame | Heartbeat | ClockPing | ClockPong | Bye | Config | Command

_MESSAGE_CLASSES: dict[MessageType, type[Message]] = {
    cls.message_type: cls for cls in (Hello, Frame, Heartbeat, ClockPing, ClockPong, Bye, Config, Command)
}


# --- encode / decode --------------------------------------------------------------------------------------------
#: what decode() takes as one multipart frame (zmq.Frame works too: it exposes the buffer protocol)
WireBytes = bytes | bytearray | memoryview
def encode(msg: Message) -> list[bytes]:
    """The multipart frames [type, body] of a message, after validating it.

    Raises ProtocolError (a ValueError) when the message is not valid, by the decoder's own checks, so whatever
    encode() accepts, decode() accepts: a FRAME's bodies are checked on their arrays while they are quantised
    (_bodies_to_wire and decode share _check_body_arrays) and its other fields as decode checks them; every other
    message's wire map goes through its from_wire. encode never decodes its own output. A usual FRAME (what a
    node's pipeline or the decoder makes) takes a fast path with the same checks and bytes (_usual_frame_wire).
    """
    if type(msg) is Frame:  # a node sends 30 a second: the usual one skips the generic path's indirections
        wire = _usual_frame_wire(msg)
        if wire is not None:
            body = msgpack.packb(wire, use_bin_type=True)
            if len(body) <= _MAX_FRAME_BODY_BYTES:
                return [_FRAME_TYPE_BYTES, body]
    kind = getattr(type(msg), "message_type", None)
    if kind not in _MESSAGE_CLASSES or not isinstance(msg, _MESSAGE_CLASSES[kind]):
        _reject("type", f"cannot encode {type(msg).__name__}: not a protocol message")
    wire = {"v": list(PROTOCOL_VERSION), **msg.to_wire()}
    if isinstance(msg, Frame):
        if not _usual_frame_envelope(wire):
            _checked(kind.name, lambda: _frame_envelope(_Fields(wire, "FRAME")))
    else:
        _checked(kind.name, lambda: type(msg).from_wire(wire))
    try:
        body = msgpack.packb(wire, use_bin_type=True)
    except (TypeError, ValueError, OverflowError) as exc:
        _reject("field", f"{kind.name}: cannot be packed: {exc}")
    limit = MAX_BODY_BYTES[kind]
    if len(body) > limit:
        _reject("size", f"{kind.name}: body of {len(body)} bytes exceeds {limit}")
    return [kind.value, body]


_FRAME_TYPE_BYTES = MessageType.FRAME.value
_MAX_FRAME_BODY_BYTES = MAX_BODY_BYTES[MessageType.FRAME]


def _usual_frame_wire(frame: Frame) -> dict[str, Any] | None:
    """The wire map encode() would pack for a usual FRAME (a tuple of usual bodies, a str id, int seq and time, a
    tuple of two float tilts or None), key for key, or None: then the generic path encodes it or says what is
    wrong. Its checks are those of _usual_frame_envelope and _bodies_to_wire's fast path."""
    bodies, tilt = frame.bodies, frame.tilt_deg
    if type(bodies) is not tuple or len(bodies) > MAX_BODIES:
        return None
    wire: dict[str, Any] = {
        "v": list(PROTOCOL_VERSION),
        "sensor_id": frame.sensor_id,
        "seq": frame.seq,
        "t_capture_ns": frame.t_capture_ns,
        "bodies": [],
    }
    if tilt is not None:
        if type(tilt) is not tuple:
            return None
        wire["tilt_deg"] = list(tilt)
    if not _usual_frame_envelope(wire):
        return None
    maps = wire["bodies"]
    for body in bodies:
        body_map = _wire_body_if_usual(body)
        if body_map is None:
            return None
        maps.append(body_map)
    if len(maps) > 1 and len({m["id"] for m in maps}) < len(maps):
        return None
    return wire


_T = TypeVar("_T")


def _checked(what: str, check: Callable[[], _T]) -> _T:
    """check(), with any error it raises on bad data as a ProtocolError."""
    try:
        return check()
    except ProtocolError:
        raise
    except (KeyError, IndexError, TypeError, ValueError, OverflowError, AttributeError) as exc:
        # Validation should catch everything; anything that slips through is still the peer's bad data.
        raise ProtocolError(f"{what}: invalid field ({type(exc).__name__}: {exc})", reason="field") from exc


_MESSAGE_TYPES = {t.value: t for t in MessageType}


def message_type(frames: Sequence[WireBytes]) -> MessageType:
    """The type of a multipart message without decoding its body (for routing); ProtocolError when unknown."""
    if isinstance(frames, bytes | bytearray | memoryview | str) or len(frames) != 2:
        _reject("malformed", "a message is exactly two frames, [type, body]")
    try:
        type_bytes = memoryview(frames[0]).tobytes()
    except TypeError:
        _reject("malformed", f"frame 0 is not bytes but {type(frames[0]).__name__}")
    if len(type_bytes) > _MAX_TYPE_BYTES:
        _reject("type", f"message type of {len(type_bytes)} bytes is not a known type")
    kind = _MESSAGE_TYPES.get(type_bytes)  # a dict lookup: MessageType(...) costs a microsecond a message
    if kind is None:
        _reject("type", f"unknown message type {type_bytes!r}")
    return kind


def decode(frames: Sequence[WireBytes], *, max_size: int = MAX_MESSAGE_BYTES) -> Message:
    """The message in multipart frames [type, body] (bytes, bytearray, memoryview or zmq.Frame).

    The body's size is checked against min(MAX_BODY_BYTES[type], max_size) before it is unpacked. Raises only
    ProtocolError, with .reason in REJECT_REASONS.
    """
    kind = message_type(frames)
    try:
        body_view = memoryview(frames[1])
    except TypeError:
        _reject("malformed", f"frame 1 is not bytes but {type(frames[1]).__name__}")
    limit = min(MAX_BODY_BYTES[kind], max_size)
    if body_view.nbytes > limit:
        _reject("size", f"{kind.name}: body of {body_view.nbytes} bytes exceeds {limit}")
    try:
        wire = msgpack.unpackb(
            body_view,
            raw=False,
            strict_map_key=True,
            use_list=True,
            max_str_len=limit,
            max_bin_len=limit,
            max_array_len=limit,
            max_map_len=limit,
            max_ext_len=0,
        )
    except Exception as exc:  # msgpack raises a family of exception types for bad bytes; all mean malformed
        raise ProtocolError(f"{kind.name}: body is not valid msgpack ({type(exc).__name__}: {exc})", reason="malformed") from exc
    if not isinstance(wire, dict):
        _reject("malformed", f"{kind.name}: body must be a msgpack map, got {type(wire).__name__}")
    version = wire.get("v")
    if not (
        type(version) is list
        and len(version) == 2
        and type(version[0]) is int  # msgpack gives exactly int: not bool, not a subclass
        and type(version[1]) is int
    ):
        _reject("version", f"{kind.name}: missing or malformed protocol version 'v': {version!r}")
    if version[0] != PROTOCOL_VERSION[0] or version[1] < 0:
        _reject("version", f"{kind.name}: protocol version {version[0]}.{version[1]} is not supported (major {PROTOCOL_VERSION[0]})")
    if kind is MessageType.FRAME and version[1] < MIN_FRAME_MINOR:
        _reject("version", f"FRAME: the body layout of protocol {version[0]}.{version[1]} is not supported (1.{MIN_FRAME_MINOR} or later)")
    cls = _MESSAGE_CLASSES[kind]
    return _checked(cls.__name__, lambda: cls.from_wire(wire))


def decode_frames(bodies: Sequence[WireBytes], *, max_size: int = MAX_MESSAGE_BYTES) -> list[Frame | ProtocolError]:
    """decode([b"FRAME", body]) of each FRAME body, as one batch: per body the Frame or the ProtocolError that
    decode raises for it (the same reason and text), in order.

    The hub drains its socket every few milliseconds and decodes a drain's frames together: the per-body array
    work (bit masks to bools, units to metres, the limits on rotvecs, raw joints and bone lengths) runs as a few
    numpy calls over every body of the batch rather than some twenty per body, which on a drain's cold caches cost
    more than the checks themselves. The checks are _body_if_valid's, on integers and Python floats per body and on
    the stacked arrays per batch; anything they do not accept (a message in another form, a body out of range, an
    error to name) is decode's to answer, one message at a time. The decoded bodies' arrays are rows of the batch's
    arrays (views: one body's row is its own). tests/shared/test_protocol_decode_frames.py pins the equivalence.
    """
    results: list[Frame | ProtocolError | None] = [None] * len(bodies)
    limit = min(_MAX_FRAME_BODY_BYTES, max_size)
    # per usual message: (index, sensor_id, seq, t_capture_ns, tilt_deg, first body row, number of bodies)
    usual: list[tuple[int, str, int, int, tuple[float, float] | None, int, int]] = []
    fields: list[tuple[Any, ...]] = []  # per body row: _usual_body_fields
    for index, body in enumerate(bodies):
        envelope = _usual_frame_fields(body, limit)
        if envelope is not None:
            maps = envelope[4]
            rows = [_usual_body_fields(m) for m in maps]
            if None not in rows and (len(rows) < 2 or len({r[0] for r in rows}) == len(rows)):  # type: ignore[index]
                usual.append((index, *envelope[:4], len(fields), len(rows)))
                fields.extend(rows)  # type: ignore[arg-type]
                continue
        results[index] = _decoded_or_error(body, max_size)
    packets = _usual_bodies(fields) if fields else []
    for index, sensor_id, seq, t_capture_ns, tilt_deg, first, count in usual:
        if packets is None:  # a body out of range somewhere in the batch: decode names it, and answers the rest
            results[index] = _decoded_or_error(bodies[index], max_size)
        else:
            frame = _new_object(Frame)  # Frame(sensor_id, seq, t_capture_ns, bodies, tilt_deg): see _body_packets
            frame.__dict__.update(sensor_id=sensor_id, seq=seq, t_capture_ns=t_capture_ns,
                                  bodies=tuple(packets[first : first + count]), tilt_deg=tilt_deg)
            results[index] = frame
    return results  # type: ignore[return-value]


def _decoded_or_error(body: WireBytes, max_size: int) -> Frame | ProtocolError:
    try:
        return cast(Frame, decode([_FRAME_TYPE_BYTES, body], max_size=max_size))  # a FRAME or a ProtocolError
    except ProtocolError as exc:
        return exc


def _usual_frame_fields(
    body: Any, limit: int
) -> tuple[str, int, int, tuple[float, float] | None, list[Any]] | None:
    """(sensor_id, seq, t_capture_ns, tilt_deg, body maps) of a FRAME body that decode would take in the usual way
    (bytes within the limit, msgpack, the version, usual types within their limits), else None: then decode
    answers for it (None does not mean it is bad)."""
    if type(body) is not bytes or len(body) > limit:
        return None
    try:
        wire = msgpack.unpackb(body, raw=False, strict_map_key=True, use_list=True, max_str_len=limit,
                               max_bin_len=limit, max_array_len=limit, max_map_len=limit, max_ext_len=0)
    except Exception:  # decode names what is wrong
        return None
    if type(wire) is not dict:
        return None
    get = wire.get
    version, sensor_id, seq, t_capture_ns, tilt, maps = (
        get("v"), get("sensor_id"), get("seq"), get("t_capture_ns"), get("tilt_deg"), get("bodies"))
    if not (type(version) is list and len(version) == 2 and version[0] == PROTOCOL_VERSION[0]
            and type(version[0]) is int and type(version[1]) is int and version[1] >= MIN_FRAME_MINOR
            and type(sensor_id) is str and sensor_id.isprintable() and 0 < len(sensor_id.encode("utf-8")) <= MAX_ID_BYTES
            and type(seq) is int and 0 <= seq <= INT64_MAX
            and type(t_capture_ns) is int and INT64_MIN <= t_capture_ns <= INT64_MAX
            and type(maps) is list and len(maps) <= MAX_BODIES):
        return None
    if tilt is None:
        return sensor_id, seq, t_capture_ns, None, maps
    if not (type(tilt) is list and len(tilt) == 2 and type(tilt[0]) is float and type(tilt[1]) is float
            and -MAX_TILT_DEG[0] <= tilt[0] <= MAX_TILT_DEG[0] and -MAX_TILT_DEG[1] <= tilt[1] <= MAX_TILT_DEG[1]):
        return None  # NaN fails the comparisons; an infinity lies outside the limits
    return sensor_id, seq, t_capture_ns, (tilt[0], tilt[1]), maps


def _usual_body_fields(body: Any) -> tuple[Any, ...] | None:
    """The checks of _body_if_valid that run on integers and Python floats, for one body map: (body_id, root xyz,
    the valid bits and raw mask as 8 bytes, rv, st, raw mask, raw joints sent, raw, bl, alpha_deg, beta_deg), or
    None where it would refuse or where the body sends more raw joints than required (a later minor version's:
    decode keeps exactly the documented ones)."""
    fields = _body_fields(body)
    if fields is None:
        return None
    body_id, root_bytes, valid_bits, rv, st, raw_bits, raw_bytes, bl, ab, required_bits = fields
    if required_bits != raw_bits:  # a joint with no angle and a known status travels raw; more is decode's
        return None
    root = _ROOT_STRUCT.unpack(root_bytes)
    x, y, z = root
    if not (-MAX_COORDINATE_M <= x <= MAX_COORDINATE_M and -MAX_COORDINATE_M <= y <= MAX_COORDINATE_M
            and -MAX_COORDINATE_M <= z <= MAX_COORDINATE_M):  # False for NaN too
        return None
    alpha_units, beta_units = _ANGLES_STRUCT.unpack(ab)
    if not (-_MAX_ANGLE_UNITS <= alpha_units <= _MAX_ANGLE_UNITS or alpha_units == ANGLE_NAN) or not (
            -_MAX_ANGLE_UNITS <= beta_units <= _MAX_ANGLE_UNITS or beta_units == ANGLE_NAN):
        return None
    return (body_id, root, (valid_bits | raw_bits << 32).to_bytes(8, "little"), rv, st, raw_bits,
            raw_bits.bit_count(), raw_bytes, bl,
            math.nan if alpha_units == ANGLE_NAN else alpha_units / ANGLE_UNITS_PER_DEG,
            math.nan if beta_units == ANGLE_NAN else beta_units / ANGLE_UNITS_PER_DEG)


_MAX_RAW_OFFSET_M_DIVIDED = _MAX_RAW_OFFSET_UNITS / RAW_UNITS_PER_M
#: (65536,) float64, read-only: a bone length's wire units in metres (units / BONE_LENGTH_UNITS_PER_M, as the
#: checked path divides), NaN for BONE_LENGTH_NAN
_BONE_LENGTH_M_OF_UNITS = np.arange(1 << 16) / BONE_LENGTH_UNITS_PER_M
_BONE_LENGTH_M_OF_UNITS[BONE_LENGTH_NAN] = np.nan
_BONE_LENGTH_M_OF_UNITS.setflags(write=False)


def _usual_bodies(fields: list[tuple[Any, ...]]) -> list[BodyPacket] | None:
    """_body_if_valid's array checks and arrays over B bodies that passed _usual_body_fields (each with exactly
    its required raw joints): the packets, rows of (B, ...) arrays holding _body_if_valid's values, or None when
    a body of the batch fails a check (its message is then decode's to answer, and so are the others'). Each
    check is one reduction over the whole batch: on a drain's cold caches, every numpy call costs microseconds.
    """
    n = len(fields)
    body_ids, roots, valid_bits, rvs, sts, _raw_bits, raw_counts, raws, bls, alphas, betas = zip(*fields, strict=True)
    # units to metres by table: the quotient _body_if_valid computes, and NaN for the not-measured code, in one call
    bone_length = _BONE_LENGTH_M_OF_UNITS.take(np.frombuffer(b"".join(bls), dtype="<u2").reshape(n, N_BONES))
    if np.fmax.reduce(bone_length, axis=None) > MAX_BONE_LENGTH_M:  # fmax skips NaN: not measured passes
        return None
    rv, raw_bytes = b"".join(rvs), b"".join(raws)
    whole = len(rv) == 6 * N_BONES * n  # every angle of every body sent (bodies wholly in view)
    if whole and not raw_bytes:
        valid = np.ones((n, N_BONES), dtype=np.bool_)
    else:  # the valid bits and raw masks of every body, as bools: (B, 2, 32), little-endian bit order
        masks = np.unpackbits(np.frombuffer(b"".join(valid_bits), dtype=np.uint8).reshape(n, 2, 4), axis=-1,
                              bitorder="little").view(np.bool_)
        valid = masks[:, 0, :N_BONES]
    if rv:
        sent = np.frombuffer(rv, dtype="<i2").reshape(-1, 3) / ROTVEC_UNITS_PER_RAD
        # int16 units are never NaN, so max() is the whole check. _body_if_valid's check of each component is
        # implied: a component over MAX_ROTVEC_RAD is at least 3.1426 (units of 0.1 mrad), a rotation angle of at
        # least that, far more than rounding's few ulps above the limit.
        if _rotation_rad(sent).max() > MAX_ROTVEC_RAD:
            return None
        if whole:  # no scatter
            rotvec = sent.reshape(n, N_BONES, 3)
        else:
            rotvec = np.zeros((n, N_BONES, 3))
            rotvec[valid] = sent
    else:
        rotvec = np.zeros((n, N_BONES, 3))
    root = np.array(roots)
    raw = np.full((n, N_UNIFORM_JOINTS, 3), np.nan)
    if raw_bytes:
        # int16 units to metres are exact in float64 and the division rounds monotonically, so the limit on the
        # units holds exactly when it holds on the metres (the limit divided alike); and root + offset_m is the
        # checked path's expression, value for value, with each raw joint's own body's root
        offset_m = np.frombuffer(raw_bytes, dtype="<i2").reshape(-1, 3) / RAW_UNITS_PER_M
        if np.abs(offset_m).max() > _MAX_RAW_OFFSET_M_DIVIDED:
            return None
        joints = root.repeat(raw_counts, axis=0) + offset_m
        if np.abs(joints).max() > MAX_COORDINATE_M:  # finite: checked roots plus int16 offsets
            return None
        raw[masks[:, 1, :N_UNIFORM_JOINTS]] = joints  # body by body, joint by joint: the order they travel in
    status = _STATUS_OF_BYTE[np.frombuffer(b"".join(sts), dtype=np.uint8)].reshape(n, N_UNIFORM_JOINTS)
    return _body_packets(body_ids, root, rotvec, valid, raw, status, bone_length, alphas, betas)


_new_object = object.__new__


def _body_packets(*columns: Any) -> list[BodyPacket]:
    """BodyPacket(*row) for each row of columns (BodyPacket's fields in order: sequences or (B, ...) arrays,
    whose rows are views), built as its __init__ would build them, without it: a frozen dataclass's __init__ sets
    each field through object.__setattr__, half a body's decoding cost after the batch's array work. The instance
    dict holds the same fields in the same order; Frame is built alike in decode_frames. Neither class has a
    __post_init__ or __slots__ (tests/shared/test_protocol_decode_frames.py checks it), so nothing is skipped."""
    packets = []
    for body_id, root_m, rotvec, valid, raw, status, bone_length_m, alpha_deg, beta_deg in zip(*columns, strict=True):
        packet = _new_object(BodyPacket)
        packet.__dict__.update(body_id=body_id, root_m=root_m, rotvec=rotvec, valid=valid, raw_joints_m=raw,
                               status=status, bone_length_m=bone_length_m, alpha_deg=alpha_deg, beta_deg=beta_deg)
        packets.append(packet)
    return packets
