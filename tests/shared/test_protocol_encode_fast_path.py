"""The FRAME encoder's fast path gives the checked path's bytes on every body it answers, and answers the usual ones.

shared.protocol encodes usual bodies on a fast path (bit masks for the status rules, the limits checked with a
margin on what travels) and hands anything else to the checked path, which quantises with its truncation rules or
names the error. These tests mutate valid bodies right at the limits of every check (and change their types), and
compare what encoding gives through the fast path with what the checked path alone gives, map for map and error
for error.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np
from test_protocol import golden_body, golden_messages, random_body, random_frame

from shared import protocol
from shared.errors import ProtocolError
from shared.packets import pack_bodies
from shared.protocol import (
    MAX_COORDINATE_M,
    MAX_RAW_OFFSET_M,
    MAX_ROTVEC_RAD,
    BodyPacket,
    Frame,
    required_raw_joints,
)
from shared.topology import N_BONES, N_UNIFORM_JOINTS, ROOT

Outcome = tuple[str, Any]


def _outcome(encoder: Any, bodies: Any) -> Outcome:
    try:
        return "ok", encoder(bodies)
    except ProtocolError as exc:
        return "rejected", (exc.reason, str(exc))


def _assert_paths_agree(bodies: list[BodyPacket]) -> str:
    fast, checked = _outcome(protocol._bodies_to_wire, bodies), _outcome(protocol._checked_bodies_to_wire, bodies)
    assert fast == checked, (fast, checked)
    return fast[0]


def _replaced(body: BodyPacket, **changes: Any) -> BodyPacket:
    """dataclasses.replace, also with values of other types than the field's (the point of some mutations)."""
    return replace(body, **changes)


def _with_array(body: BodyPacket, name: str, index: Any, value: Any) -> BodyPacket:
    array = np.array(getattr(body, name))
    array[index] = value
    return _replaced(body, **{name: array})


def _mutations(rng: np.random.Generator, body: BodyPacket) -> list[BodyPacket]:
    """Bodies one change away from `body`, each near a limit of one check or of another type."""
    valid_bones = np.flatnonzero(body.valid)
    invalid_bones = np.flatnonzero(~body.valid)
    raw_joints = np.flatnonzero(required_raw_joints(body.valid, body.status))
    other_joints = np.flatnonzero(~required_raw_joints(body.valid, body.status))
    out = []
    for edge in (19.999, 20.0, 20.000002, -20.0, -20.000002, 1e300, math.nan, math.inf):
        out.append(_with_array(body, "root_m", int(rng.integers(3)), edge))
    if len(valid_bones):
        k = int(rng.choice(valid_bones))
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        for norm in (MAX_ROTVEC_RAD - 2e-4, MAX_ROTVEC_RAD - 1e-4, MAX_ROTVEC_RAD - 4e-5, MAX_ROTVEC_RAD,
                     MAX_ROTVEC_RAD + 1e-6, math.pi, 0.0):
            out.append(_with_array(body, "rotvec", k, direction * norm))
        for bad in (math.nan, math.inf, 1e300, -1e200):
            out.append(_with_array(body, "rotvec", (k, int(rng.integers(3))), bad))
        out.append(_with_array(body, "valid", k, False))  # a joint then needs its raw position, which is missing
    if len(invalid_bones):
        out.append(_with_array(body, "rotvec", int(rng.choice(invalid_bones)), math.nan))  # not sent
        out.append(_with_array(body, "valid", int(rng.choice(invalid_bones)), True))
    if len(raw_joints):
        j = int(rng.choice(raw_joints))
        axis = int(rng.integers(3))
        sign = float(rng.choice([-1.0, 1.0]))
        for coordinate in (MAX_COORDINATE_M - 2e-4, MAX_COORDINATE_M - 1e-4, MAX_COORDINATE_M - 4e-5,
                           MAX_COORDINATE_M, MAX_COORDINATE_M + 1e-6):
            out.append(_with_array(body, "raw_joints_m", (j, axis), sign * coordinate))
        root = body.root_m[axis]
        for offset in (MAX_RAW_OFFSET_M - 4e-5, MAX_RAW_OFFSET_M, MAX_RAW_OFFSET_M + 4e-5, MAX_RAW_OFFSET_M + 1e-3):
            out.append(_with_array(body, "raw_joints_m", (j, axis), root + sign * offset))
        for bad in (math.nan, math.inf, 1e300):
            out.append(_with_array(body, "raw_joints_m", (j, axis), bad))
    if len(other_joints) > 1:
        out.append(_with_array(body, "raw_joints_m", int(rng.choice(other_joints[other_joints != ROOT])), 1e300))
    k = int(rng.integers(N_BONES))
    for length in (3.0, 2.99996, 2.99994, 3.00004, 0.0, -0.0, -1e-9, math.inf, -math.inf, math.nan, 1e300):
        out.append(_with_array(body, "bone_length_m", k, length))
    out.append(replace(body, bone_length_m=np.full(N_BONES, math.nan)))
    for angle in (180.0, 180.004, -180.0, -180.006, 179.995, 0.125, 0.005, math.nan, math.inf, -math.inf):
        out.append(replace(body, alpha_deg=angle))
        out.append(replace(body, beta_deg=angle))
    for other in (np.float64(12.0), 12, True, "12"):
        out.append(_replaced(body, alpha_deg=other))
    j = int(rng.integers(N_UNIFORM_JOINTS))
    for status in (0, 1, 2, 3, -1, 100):
        out.append(_with_array(body, "status", j, status))
    for body_id in (0, 2**64 - 1, 2**64, -1, True, np.uint64(5), 5.0):
        out.append(_replaced(body, body_id=body_id))
    out += [
        replace(body, root_m=body.root_m.astype(np.float32)),
        _replaced(body, root_m=list(body.root_m)),
        replace(body, rotvec=body.rotvec.astype(np.float32)),
        replace(body, valid=body.valid.astype(np.int8)),
        replace(body, raw_joints_m=body.raw_joints_m.astype(np.float32)),
        replace(body, status=body.status.astype(np.int64)),
        replace(body, bone_length_m=body.bone_length_m.astype(np.float32)),
        replace(body, rotvec=body.rotvec[:-1]),
        replace(body, status=body.status[:, None]),
        replace(body, rotvec=np.asfortranarray(np.array(body.rotvec))),  # another memory layout, same values
        replace(body, raw_joints_m=np.asarray(body.raw_joints_m.astype(">f8"))),  # big-endian, same values
    ]
    return out


def test_the_fast_path_answers_every_usual_body() -> None:
    rng = np.random.default_rng(41)
    bodies = [golden_body()] + [random_body(rng, i) for i in range(200)]
    for body in bodies:
        assert protocol._wire_body_if_usual(body) == protocol._checked_bodies_to_wire([body])[0]


def test_the_fast_path_answers_the_packers_bodies_too() -> None:
    rng = np.random.default_rng(42)
    joints = np.array([0.1, 0.9, 2.6]) + rng.normal(0.0, 0.3, (6, N_UNIFORM_JOINTS, 3))
    status = rng.choice(np.array([0, 1, 2, 2, 2, 2], dtype=np.int8), size=(6, N_UNIFORM_JOINTS))
    status[:, ROOT] = 2
    for packet in pack_bodies(range(6), joints, status):
        assert protocol._wire_body_if_usual(packet) == protocol._checked_bodies_to_wire([packet])[0]


def test_both_paths_agree_near_every_limit() -> None:
    rng = np.random.default_rng(43)
    outcomes = []
    for i in range(12):
        body = golden_body() if i == 0 else random_body(rng, i)
        for mutated in _mutations(rng, body):
            outcomes.append(_assert_paths_agree([mutated]))
    assert outcomes.count("ok") > 100 and outcomes.count("rejected") > 100  # both kinds of answer were tested


def test_both_paths_agree_on_several_bodies() -> None:
    rng = np.random.default_rng(44)
    for n in (2, 3, 8):
        bodies = [random_body(rng, i) for i in range(n)]
        assert _assert_paths_agree(bodies) == "ok"
        bodies[-1] = replace(bodies[-1], body_id=bodies[0].body_id)  # duplicate ids
        assert _assert_paths_agree(bodies) == "rejected"
        bodies[-1] = replace(bodies[-1], body_id=99, alpha_deg=200.0)  # a bad body after good ones
        assert _assert_paths_agree(bodies) == "rejected"


def _envelope_passes(wire: dict[str, Any]) -> bool:
    try:
        protocol._checked("FRAME", lambda: protocol._frame_envelope(protocol._Fields(wire, "FRAME")))
    except ProtocolError:
        return False
    return True


def test_the_usual_envelope_passes_only_what_the_checked_envelope_passes() -> None:
    ids: list[Any] = ["kinect-1", "", "x" * 64, "x" * 65, "é" * 32, "é" * 33, "tab\there", "\ud800", 7, None]
    ints: list[Any] = [0, -1, 2**63 - 1, 2**63, -(2**63), -(2**63) - 1, True, 1.0, np.int64(3)]
    tilts: list[Any] = [None, [0.0, 0.0], [90.0, -180.0], [90.5, 0.0], [0.0, 180.5], [math.nan, 0.0],
                        [math.inf, 0.0], [1, 2.0], [1.0], [1.0, 2.0, 3.0], (1.0, 2.0), "ab"]
    usual = 0
    for sensor_id in ids:
        for seq in ints:
            for t_capture_ns in ints:
                for tilt in tilts:
                    wire = {"sensor_id": sensor_id, "seq": seq, "t_capture_ns": t_capture_ns}
                    if tilt is not None:
                        wire["tilt_deg"] = tilt
                    if protocol._usual_frame_envelope(wire):
                        usual += 1
                        assert _envelope_passes(wire), wire
    assert usual == 3 * 2 * 4 * 3  # every combination of usual values


class _GenericFrame(Frame):
    """A Frame that encode() takes through its generic path (the usual-frame path wants exactly a Frame)."""


def _generic(frame: Frame) -> _GenericFrame:
    return _GenericFrame(frame.sensor_id, frame.seq, frame.t_capture_ns, frame.bodies, frame.tilt_deg)


def test_the_usual_frame_path_gives_the_generic_paths_bytes() -> None:
    rng = np.random.default_rng(45)
    frames = [golden_messages()["frame"], golden_messages()["frame_empty"]] + [random_frame(rng) for _ in range(60)]
    for frame in frames:
        assert isinstance(frame, Frame)
        assert protocol._usual_frame_wire(frame) is not None
        assert protocol.encode(frame) == protocol.encode(_generic(frame))


def test_an_unusual_frame_goes_the_generic_way() -> None:
    rng = np.random.default_rng(46)
    frame = random_frame(rng)
    body = random_body(rng, 1)
    unusual = [
        replace(frame, tilt_deg=[1.0, 2.0]),  # type: ignore[arg-type]
        replace(frame, tilt_deg=(np.float64(1.0), 2.0)),
        replace(frame, tilt_deg=(1, 2.0)),
        replace(frame, seq=np.int64(5)),  # type: ignore[arg-type]
        replace(frame, bodies=[body]),  # type: ignore[arg-type]
        replace(frame, bodies=(body, body)),  # duplicate ids: rejected
        replace(frame, bodies=(replace(body, alpha_deg=np.float64(3.0)),)),
        replace(frame, sensor_id=""),  # rejected
        replace(frame, tilt_deg=(math.nan, 0.0)),  # rejected
    ]
    for message in unusual:
        assert protocol._usual_frame_wire(message) is None
        assert _outcome(protocol.encode, message) == _outcome(protocol.encode, _generic(message))
