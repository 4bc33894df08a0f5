"""The wire protocol: golden bytes, round trips, validation, and a seeded fuzz of the decoder.

Golden files pin the encoding byte for byte. After a deliberate format change (and a version bump), regenerate them
with `.venv/bin/python tests/shared/test_protocol.py --regenerate-golden` and commit the new files.
"""

from __future__ import annotations

import math
import sys
from collections import Counter
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from shared import protocol
from shared.errors import ProtocolError
from shared.protocol import (
    MAX_BODIES,
    MAX_BODY_BYTES,
    PROTOCOL_VERSION,
    REJECT_REASONS,
    BodyPacket,
    Bye,
    ClockPing,
    ClockPong,
    Command,
    CommandName,
    Config,
    Frame,
    Heartbeat,
    Hello,
    Message,
    MessageType,
    decode,
    encode,
)
from shared.topology import BONE_OF_JOINT, N_BONES, ROOT, UNIFORM, JointStatus

GOLDEN = Path(__file__).parent / "golden"
T_NS = 1_765_000_000_123_456_789


def _joint(name: str) -> int:
    return UNIFORM.index(name)


def golden_body() -> BodyPacket:
    """The paper's pointing example (right elbow and wrist inferred, hand tracked) plus an unknown left foot.

    Every number is exact on the wire (multiples of the quantisation units, float32-exact; raw joints 1/8 m
    multiples from the root), so the golden bytes do not depend on any floating-point library.
    """
    status = np.full(20, JointStatus.TRACKED, dtype=np.int8)
    status[[_joint("ElbowRight"), _joint("WristRight")]] = JointStatus.INFERRED
    status[_joint("FootLeft")] = JointStatus.UNKNOWN
    invalid_joints = [_joint(n) for n in ("ElbowRight", "WristRight", "HandRight", "FootLeft")]
    valid = np.ones(N_BONES, dtype=bool)
    valid[BONE_OF_JOINT[invalid_joints]] = False
    units = (
        np.arange(N_BONES * 3).reshape(N_BONES, 3) * 1237 % 30001 - 15000
    ) // 2  # |component| <= 0.75 rad
    rotvec = np.where(valid[:, None], units / 10_000, 0.0)
    raw = np.full((20, 3), np.nan)
    raw[_joint("ElbowRight")] = [-0.375, 0.25, 2.5]
    raw[_joint("WristRight")] = [-0.5, 0.125, 2.375]
    raw[_joint("HandRight")] = [-0.625, 0.0, 2.25]
    bone_length = np.round(np.linspace(0.05, 0.45, N_BONES), 4)
    bone_length[BONE_OF_JOINT[invalid_joints]] = np.nan
    return BodyPacket(
        body_id=7,
        root_m=np.array([0.125, -0.25, 2.75]),
        rotvec=rotvec,
        valid=valid,
        raw_joints_m=raw,
        status=status,
        bone_length_m=bone_length,
        alpha_deg=12.5,
        beta_deg=float("nan"),
    )


def golden_messages() -> dict[str, Message]:
    """One message of each type (two for FRAME and COMMAND), pinned by the files in tests/shared/golden/."""
    return {
        "hello": Hello(
            node_id="node-living-room",
            sensor_id="kinect-1",
            sensor_model="kinect_v1",
            topology="kinect_v1",
            software_version="0.1.0",
            rate_hz=30.0,
            tilt_deg=(-3.5, 0.25),
            fov_deg=(57.0, 43.0),
            depth_range_m=(0.8, 4.0),
        ),
        "frame": Frame(
            sensor_id="kinect-1", seq=1234, t_capture_ns=T_NS, bodies=(golden_body(),), tilt_deg=(-3.5, 0.25)
        ),
        "frame_empty": Frame(sensor_id="kinect-1", seq=0, t_capture_ns=-5),
        "heartbeat": Heartbeat(
            sensor_id="kinect-1", t_node_ns=T_NS, frames_read=300, frames_sent=298, frames_dropped=2
        ),
        "clock_ping": ClockPing(ping_id=42, t_hub_send_ns=T_NS),
        "clock_pong": ClockPong(
            sensor_id="kinect-1",
            ping_id=42,
            t_hub_send_ns=T_NS,
            t_node_recv_ns=T_NS + 1000,
            t_node_send_ns=T_NS + 1500,
        ),
        "bye": Bye(sensor_id="kinect-1", reason="stopped by signal"),
        "config": Config(
            settings={"rate_hz": 15.0, "smoothing": True, "resend_hello": False, "label": "left"}
        ),
        "command": Command(name=CommandName.SET_TILT, value=-5.0),
        "command_pause": Command(name=CommandName.PAUSE),
    }


def regenerate_golden() -> None:
    GOLDEN.mkdir(exist_ok=True)
    for name, message in golden_messages().items():
        kind, body = encode(message)
        (GOLDEN / f"{name}.msgpack").write_bytes(body)
        print(f"{name}: {kind.decode()} {len(body)} bytes")


# --- Helpers --------------------------------------------------------------------------------------------------------
def assert_same_message(got: Message, want: Message) -> None:
    """Equal messages; bodies of frames compared array by array (NaN equal to NaN)."""
    assert type(got) is type(want)
    if not isinstance(want, Frame):
        assert got == want
        return
    assert isinstance(got, Frame)
    assert (got.sensor_id, got.seq, got.t_capture_ns, got.tilt_deg) == (
        want.sensor_id,
        want.seq,
        want.t_capture_ns,
        want.tilt_deg,
    )
    assert len(got.bodies) == len(want.bodies)
    for g, w in zip(got.bodies, want.bodies, strict=True):
        assert g.body_id == w.body_id
        for name in ("root_m", "rotvec", "valid", "raw_joints_m", "status", "bone_length_m"):
            np.testing.assert_array_equal(getattr(g, name), getattr(w, name), err_msg=name)
        np.testing.assert_array_equal([g.alpha_deg, g.beta_deg], [w.alpha_deg, w.beta_deg])


def wire_of(message: Message) -> tuple[bytes, dict[str, Any]]:
    kind, body = encode(message)
    return kind, msgpack.unpackb(body, raw=False)


def reject_reason(frames: list[Any], **kwargs: Any) -> str:
    with pytest.raises(ProtocolError) as info:
        decode(frames, **kwargs)
    return info.value.reason


def random_body(rng: np.random.Generator, body_id: int) -> BodyPacket:
    """A valid random body packet (not a realistic pose: the protocol does not care)."""
    status = rng.choice(
        [JointStatus.TRACKED, JointStatus.INFERRED, JointStatus.UNKNOWN], p=[0.8, 0.12, 0.08], size=20
    )
    status = status.astype(np.int8)
    valid = protocol._angle_joints_tracked(status) & (rng.random(N_BONES) < 0.95)
    axis = rng.normal(size=(N_BONES, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    rotvec = np.where(valid[:, None], axis * rng.uniform(0.0, math.pi, (N_BONES, 1)), 0.0)
    root = rng.uniform(-5.0, 5.0, 3)
    offset = rng.uniform(-protocol.MAX_RAW_OFFSET_M, protocol.MAX_RAW_OFFSET_M, (20, 3))
    raw = np.where(protocol.required_raw_joints(valid, status)[:, None], root + offset, np.nan)
    bone_length = np.where(rng.random(N_BONES) < 0.8, rng.uniform(0.02, 0.6, N_BONES), np.nan)
    return BodyPacket(
        body_id=body_id,
        root_m=root,
        rotvec=rotvec,
        valid=valid,
        raw_joints_m=raw,
        status=status,
        bone_length_m=bone_length,
        alpha_deg=float(rng.uniform(-180, 180)) if rng.random() < 0.9 else math.nan,
        beta_deg=float(rng.uniform(-180, 180)) if rng.random() < 0.9 else math.nan,
    )


def random_frame(rng: np.random.Generator) -> Frame:
    n_bodies = int(rng.integers(0, MAX_BODIES + 1))
    ids = rng.choice(1000, size=n_bodies, replace=False)
    return Frame(
        sensor_id=f"sensor-{rng.integers(100)}",
        seq=int(rng.integers(0, 2**62)),
        t_capture_ns=int(rng.integers(-(2**62), 2**62)),
        bodies=tuple(random_body(rng, int(i)) for i in ids),
        tilt_deg=None if rng.random() < 0.5 else (float(rng.uniform(-30, 30)), float(rng.uniform(-5, 5))),
    )


# --- Golden bytes -------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", sorted(golden_messages()))
def test_encoding_matches_golden_bytes(name: str) -> None:
    message = golden_messages()[name]
    kind, body = encode(message)
    assert kind == message.message_type.value
    golden = (GOLDEN / f"{name}.msgpack").read_bytes()
    assert body == golden, (
        f"the encoding of {name} changed; if deliberate, bump the version and regenerate (see module docstring)"
    )
    assert_same_message(decode([kind, golden]), message)


def test_golden_frame_is_within_the_byte_budget() -> None:
    # Pointing example: three raw joints. The budget of docs/protocol.md: at most 400 bytes for one body.
    body = (GOLDEN / "frame.msgpack").read_bytes()
    print(f"golden one-body FRAME (3 raw joints, tilt): {len(body)} bytes")
    assert len(body) <= 400


def largest_body(raw_joints: np.ndarray) -> BodyPacket:
    """A body with every number in its widest msgpack form: the given joints travel raw (their bones have no
    angle), every other bone has a valid angle."""
    status = np.full(20, JointStatus.TRACKED, dtype=np.int8)
    valid = np.ones(N_BONES, dtype=bool)
    valid[BONE_OF_JOINT[raw_joints]] = False
    root = np.array([-19.0, 19.0, -19.0])
    raw = np.full((20, 3), np.nan)
    raw[raw_joints] = root + np.array([3.2, -3.2, 3.2])  # the largest offsets from the root
    return BodyPacket(
        body_id=2**64 - 1,
        root_m=root,
        rotvec=np.where(valid[:, None], np.full((N_BONES, 3), -1.8), 0.0),
        valid=valid,
        raw_joints_m=raw,
        status=status,
        bone_length_m=np.full(N_BONES, 3.0),
        alpha_deg=-180.0,
        beta_deg=180.0,
    )


#: docs/protocol.md, byte budget: the largest one-body FRAME body (envelope 153 with the tilt, body 235)
WORST_ONE_BODY_FRAME_BYTES = 388


def test_worst_case_one_body_frame_is_at_most_400_bytes() -> None:
    # Issue 2: every one-body 20-joint frame fits 400 bytes. The worst case the validation allows: a 64-byte sensor
    # id, the largest seq, body id and time, the tilt, and any split of the 19 non-root joints between valid angles
    # and raw positions (each costs 6 bytes; a joint needs one or the other, never both), up to all 19 raw.
    rng = np.random.default_rng(7)
    others = np.array([j for j in range(20) if j != ROOT])
    splits = [others[:0], others, others[-1:], others[:-1]]
    splits += [rng.choice(others, size=int(rng.integers(0, 20)), replace=False) for _ in range(200)]
    sizes = []
    for raw_joints in splits:
        body = largest_body(np.sort(raw_joints))
        assert int(protocol.required_raw_joints(body.valid, body.status).sum()) == len(raw_joints)
        frame = Frame("é" * 32, 2**63 - 1, -(2**63), (body,), tilt_deg=(-89.5, 179.5))
        assert len(frame.sensor_id.encode()) == 64
        kind, wire_body = encode(frame)
        sizes.append(len(wire_body))
        if len(raw_joints) == N_BONES:
            assert_same_message(decode([kind, wire_body]), decode(encode(decode([kind, wire_body]))))
    print(f"worst-case one-body FRAME: {min(sizes)}-{max(sizes)} bytes (+{len(kind)} for the type frame)")
    assert max(sizes) == WORST_ONE_BODY_FRAME_BYTES
    assert max(sizes) + len(b"FRAME") <= 400  # counting the type frame too, as the node's benchmark does


def test_frame_body_layout_sends_angles_of_valid_bones_and_raw_joints_as_offsets() -> None:
    _, wire = wire_of(golden_messages()["frame"])
    body = golden_body()
    (packed,) = wire["bodies"]
    assert len(packed["rv"]) == 6 * int(body.valid.sum())
    np.testing.assert_array_equal(
        np.frombuffer(packed["rv"], "<i2").reshape(-1, 3), np.rint(body.rotvec[body.valid] * 10_000)
    )
    carried = protocol.required_raw_joints(body.valid, body.status)
    offsets = np.frombuffer(packed["raw"], "<i2").reshape(-1, 3)
    np.testing.assert_array_equal(offsets, np.rint((body.raw_joints_m[carried] - body.root_m) * 10_000))
    assert wire["v"] == list(PROTOCOL_VERSION) == [1, 1]


def test_a_raw_joint_far_from_the_root_is_rejected() -> None:
    body = golden_body()
    raw = body.raw_joints_m.copy()
    raw[_joint("HandRight")] = body.root_m + np.array([0.0, 3.2, 0.0])  # the limit itself travels
    assert isinstance(decode(encode(Frame("s", 1, 1, (replace(body, raw_joints_m=raw),)))), Frame)
    raw[_joint("HandRight")] = body.root_m + np.array([0.0, 0.0, -3.21])
    with pytest.raises(ProtocolError, match="from the root") as info:
        encode(Frame("s", 1, 1, (replace(body, raw_joints_m=raw),)))
    assert info.value.reason == "value"
    kind, wire = wire_of(golden_messages()["frame"])
    offsets = bytearray(wire["bodies"][0]["raw"])
    offsets[2:4] = np.int16(-32001).tobytes()
    wire["bodies"][0]["raw"] = bytes(offsets)
    assert reject_reason([kind, msgpack.packb(wire)]) == "value"


def test_raw_joints_at_the_coordinate_limit_round_trip() -> None:
    # Rounding an offset could carry a joint just inside the 20 m limit past it; it is truncated toward the root.
    body = golden_body()
    root = np.array([19.99995, -19.99995, 17.00003])  # z: 19.99999999 rounds to 20.00003 from this root
    raw = body.raw_joints_m.copy()
    raw[_joint("ElbowRight")] = [19.99999999, -19.99999999, 19.99999999]
    raw[_joint("WristRight")] = [20.0, -20.0, 20.0]
    raw[_joint("HandRight")] = [19.9, -19.9, 19.9]
    frame = Frame("s", 1, 1, (replace(body, root_m=root, raw_joints_m=raw),))
    frames = encode(frame)
    decoded = decode(frames)
    assert isinstance(decoded, Frame)
    got = decoded.bodies[0].raw_joints_m[[_joint("ElbowRight"), _joint("WristRight")]]
    assert (np.abs(got) <= 20.0).all()
    np.testing.assert_allclose(got, raw[[_joint("ElbowRight"), _joint("WristRight")]], atol=1e-4)
    assert encode(decoded) == frames


def test_a_frame_of_the_pre_release_layout_is_a_version_mismatch() -> None:
    # 1.1 changed the FRAME body layout before the first release: a 1.0 FRAME is refused, not misread.
    kind, wire = wire_of(golden_messages()["frame"])
    wire["v"] = [1, 0]
    assert reject_reason([kind, msgpack.packb(wire)]) == "version"
    for name in ("hello", "heartbeat", "bye", "config", "command", "clock_pong"):  # unchanged since 1.0
        kind, wire = wire_of(golden_messages()[name])
        wire["v"] = [1, 0]
        assert_same_message(decode([kind, msgpack.packb(wire)]), golden_messages()[name])


def test_encode_validates_frames_without_decoding_them(monkeypatch: pytest.MonkeyPatch) -> None:
    # encode checks the arrays it quantises with the decoder's checks instead of decoding its own output.
    def refuse(*args: Any) -> Any:
        raise AssertionError("encode decoded its own FRAME")

    monkeypatch.setattr(protocol, "_bodies_from_wire", refuse)
    monkeypatch.setattr(Frame, "from_wire", refuse)
    _, body = encode(golden_messages()["frame"])
    assert body == (GOLDEN / "frame.msgpack").read_bytes()


# --- Round trips ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "message",
    [
        *golden_messages().values(),
        Hello("n", "s", "simulated", "uniform", "1"),
        Hello("n", "s", "azure_kinect", "azure_kinect", "1", rate_hz=5, tilt_deg=(90.0, -180.0)),
        Heartbeat("s", -(2**63), 2**63 - 1, paused=True),
        ClockPing(2**63 - 1, 2**63 - 1),
        Bye("s"),
        Bye("Ünïcode sensor ✓", reason="é" * 100),
        Config(),
        Command(CommandName.RESUME),
        Command(CommandName.SET_RATE, 15.0),
        Frame("s", 2**63 - 1, 2**63 - 1, (replace(golden_body(), body_id=2**64 - 1),)),
    ],
    ids=lambda m: type(m).__name__,
)
def test_every_message_round_trips(message: Message) -> None:
    frames = encode(message)
    decoded = decode(frames)
    assert_same_message(decoded, message)
    assert encode(decoded) == frames


def test_random_frames_round_trip_within_the_quantisation() -> None:
    rng = np.random.default_rng(20)
    for _ in range(200):
        frame = random_frame(rng)
        frames = encode(frame)
        decoded = decode(frames)
        assert isinstance(decoded, Frame)
        assert encode(decoded) == frames  # decoding then encoding is lossless: the quantisation happens once
        assert len(decoded.bodies) == len(frame.bodies)
        for got, want in zip(decoded.bodies, frame.bodies, strict=True):
            np.testing.assert_allclose(got.root_m, want.root_m, atol=1e-6)
            np.testing.assert_allclose(got.rotvec, want.rotvec, atol=0.5e-4 + 1e-12)
            np.testing.assert_array_equal(got.valid, want.valid)
            np.testing.assert_array_equal(got.status, want.status)
            # raw joints: 0.05 mm steps from the root, which itself is float32; NaN where not sent
            np.testing.assert_allclose(got.raw_joints_m, want.raw_joints_m, atol=0.5e-4 + 1e-6)
            np.testing.assert_allclose(got.bone_length_m, want.bone_length_m, atol=0.5e-4 + 1e-12)
            np.testing.assert_allclose(
                [got.alpha_deg, got.beta_deg], [want.alpha_deg, want.beta_deg], atol=0.005 + 1e-9
            )


def test_decoded_arrays_have_the_documented_types() -> None:
    frame = decode(encode(golden_messages()["frame"]))
    assert isinstance(frame, Frame)
    body = frame.bodies[0]
    assert body.root_m.shape == (3,) and body.root_m.dtype == np.float64
    assert body.rotvec.shape == (19, 3) and body.rotvec.dtype == np.float64
    assert body.valid.shape == (19,) and body.valid.dtype == np.bool_
    assert body.raw_joints_m.shape == (20, 3) and body.raw_joints_m.dtype == np.float64
    assert body.status.shape == (20,) and body.status.dtype == np.int8
    assert body.bone_length_m.shape == (19,) and body.bone_length_m.dtype == np.float64
    assert isinstance(body.alpha_deg, float) and math.isnan(body.beta_deg)


def test_raw_values_of_joints_that_need_none_are_not_sent() -> None:
    body = golden_body()
    filled = np.where(np.isnan(body.raw_joints_m), 1.0, body.raw_joints_m)
    frames = encode(Frame("s", 1, 1, (replace(body, raw_joints_m=filled),)))
    assert frames == encode(Frame("s", 1, 1, (body,)))


def test_accepts_bytearray_memoryview_and_numpy_scalars() -> None:
    message = Heartbeat(sensor_id="s", t_node_ns=np.int64(5), frames_read=np.uint32(3))  # type: ignore[arg-type]
    kind, body = encode(message)
    assert decode([bytearray(kind), memoryview(body)]) == Heartbeat("s", 5, frames_read=3)
    assert protocol.message_type([kind, body]) is MessageType.HEARTBEAT


# --- Versioning and rejects -------------------------------------------------------------------------------------
def test_unknown_keys_of_a_known_major_are_ignored() -> None:
    message = golden_messages()["frame"]
    kind, wire = wire_of(message)
    wire["v"] = [PROTOCOL_VERSION[0], PROTOCOL_VERSION[1] + 7]
    wire["future_field"] = {"anything": [1, 2.5, b"x"]}
    wire["bodies"][0]["future_body_field"] = "ignored"
    assert_same_message(decode([kind, msgpack.packb(wire)]), message)
    for other in golden_messages().values():
        kind, wire = wire_of(other)
        wire["zz_new"] = 1
        assert_same_message(decode([kind, msgpack.packb(wire)]), other)


@pytest.mark.parametrize(
    "version", [[2, 0], [0, 9], [PROTOCOL_VERSION[0], -1], None, "1.0", [1], [1, 0, 0], [1.0, 0], [True, 0]]
)
def test_unknown_or_malformed_version_is_rejected(version: Any) -> None:
    kind, wire = wire_of(golden_messages()["hello"])
    if version is None:
        del wire["v"]
    else:
        wire["v"] = version
    assert reject_reason([kind, msgpack.packb(wire)]) == "version"


def test_unknown_type_and_bad_framing_are_rejected() -> None:
    kind, body = encode(golden_messages()["bye"])
    assert reject_reason([b"GOODBYE", body]) == "type"
    assert reject_reason([b"X" * 1000, body]) == "type"
    assert reject_reason([kind]) == "malformed"
    assert reject_reason([kind, body, b""]) == "malformed"
    assert reject_reason(kind + body) == "malformed"  # type: ignore[arg-type]
    assert reject_reason([kind, 5]) == "malformed"
    assert reject_reason([kind, body + b"\x00"]) == "malformed"  # trailing bytes
    assert reject_reason([kind, msgpack.packb([1, 0])]) == "malformed"  # not a map


def test_size_is_checked_before_unpacking() -> None:
    for message_kind, limit in MAX_BODY_BYTES.items():
        # Invalid msgpack: had it been unpacked first, the reason would be "malformed".
        assert reject_reason([message_kind.value, b"\xc1" * (limit + 1)]) == "size", message_kind
    kind, body = encode(golden_messages()["frame"])
    assert reject_reason([kind, body], max_size=len(body) - 1) == "size"
    assert isinstance(decode([kind, body], max_size=len(body)), Frame)


def test_frame_with_nan_or_far_coordinates_is_rejected() -> None:
    kind, wire = wire_of(golden_messages()["frame"])
    for bad in (math.nan, math.inf, 1e9, -20.01):
        for offset in (0, 8):
            mutated = msgpack.unpackb(msgpack.packb(wire), raw=False)
            data = bytearray(mutated["bodies"][0]["root"])
            data[offset : offset + 4] = np.float32(bad).tobytes()
            mutated["bodies"][0]["root"] = bytes(data)
            assert reject_reason([kind, msgpack.packb(mutated)]) == "value", (bad, offset)
    # Raw joints are int16 offsets from the root (never NaN): one that lands beyond 20 m is rejected.
    for units, index in ((32000, 1), (-32000, 4)):
        mutated = msgpack.unpackb(msgpack.packb(wire), raw=False)
        data = bytearray(mutated["bodies"][0]["raw"])
        data[2 * index : 2 * index + 2] = np.int16(units).tobytes()
        mutated["bodies"][0]["raw"] = bytes(data)
        mutated["bodies"][0]["root"] = np.array([0.125, 18.0 if units > 0 else -18.0, 2.75], "<f4").tobytes()
        assert reject_reason([kind, msgpack.packb(mutated)]) == "value", units
    body = golden_body()
    for bad in (math.nan, 1e9):
        with pytest.raises(ProtocolError) as info:
            encode(Frame("s", 1, 1, (replace(body, root_m=np.array([0.0, bad, 2.0])),)))
        assert info.value.reason == "value"
        raw = body.raw_joints_m.copy()
        raw[_joint("WristRight"), 2] = bad
        with pytest.raises(ProtocolError):
            encode(Frame("s", 1, 1, (replace(body, raw_joints_m=raw),)))


def bad(value: Any) -> Any:
    """A value of the wrong type, on purpose (for the type checker)."""
    return value


def _bad_body(**changes: Any) -> Frame:
    return Frame("s", 1, 1, (replace(golden_body(), **changes),))


def _status_with(joint: str, value: int) -> np.ndarray:
    status = golden_body().status.astype(np.int64)
    status[_joint(joint)] = value
    return status


@pytest.mark.parametrize(
    ("make", "reason"),
    [
        (lambda: Hello("", "s", "kinect_v1", "kinect_v1", "1"), "value"),
        (lambda: Hello("n", "s" * 65, "kinect_v1", "kinect_v1", "1"), "value"),
        (lambda: Hello("n", "s\n", "kinect_v1", "kinect_v1", "1"), "value"),
        (lambda: Hello("n", "rack1/k1", "kinect_v1", "kinect_v1", "1"), "value"),  # the REST API path segment
        (lambda: Hello("n", bad(b"s"), "kinect_v1", "kinect_v1", "1"), "field"),
        (lambda: Hello("n", "s", "kinect_v1", "kinect_v9", "1"), "value"),
        (lambda: Hello("n", "s", "kinect_v1", "kinect_v1", "1", rate_hz=0.0), "value"),
        (lambda: Hello("n", "s", "kinect_v1", "kinect_v1", "1", rate_hz=math.nan), "value"),
        (lambda: Hello("n", "s", "kinect_v1", "kinect_v1", "1", tilt_deg=(math.nan, 0.0)), "value"),
        (lambda: Hello("n", "s", "kinect_v1", "kinect_v1", "1", tilt_deg=bad((1.0,))), "field"),
        (lambda: Hello("n", "s", "kinect_v1", "kinect_v1", "1", depth_range_m=(4.0, 0.8)), "value"),
        (lambda: Hello("n", "s", "kinect_v1", "kinect_v1", "1", fov_deg=(0.0, 43.0)), "value"),
        (lambda: Frame("s", -1, 1), "value"),
        (lambda: Frame("s", 2**63, 1), "value"),
        (lambda: Frame("s", 1, 2**70), "value"),
        (lambda: Frame("s", bad(1.0), 1), "field"),
        (lambda: Frame("s", bad(True), 1), "field"),
        (lambda: Frame("s", 1, 1, (golden_body(),) * 2), "value"),  # duplicate body ids
        (
            lambda: Frame("s", 1, 1, tuple(replace(golden_body(), body_id=i) for i in range(MAX_BODIES + 1))),
            "value",
        ),
        (lambda: Frame("s", 1, 1, bad(("not a body",))), "field"),
        (lambda: _bad_body(body_id=-1), "value"),
        (lambda: _bad_body(root_m=np.zeros(2)), "field"),
        (lambda: _bad_body(rotvec=np.zeros((20, 3))), "field"),
        (lambda: _bad_body(rotvec=np.full((19, 3), 2.0)), "value"),  # |rotvec| > pi
        (lambda: _bad_body(rotvec=np.full((19, 3), math.nan)), "value"),
        (lambda: _bad_body(status=_status_with("Head", 3)), "value"),
        (lambda: _bad_body(status=_status_with("Head", 258)), "value"),  # not wrapped to 2
        (lambda: _bad_body(status=_status_with("Head", 1)), "value"),  # valid angle on an inferred joint
        (lambda: _bad_body(status=golden_body().status.astype(float)), "field"),
        (lambda: _bad_body(status=_status_with("HandLeft", 0)), "value"),
        (lambda: _bad_body(bone_length_m=np.full(19, 3.5)), "value"),
        (lambda: _bad_body(bone_length_m=np.full(19, -0.1)), "value"),
        (lambda: _bad_body(alpha_deg=181.0), "value"),
        (lambda: _bad_body(beta_deg=None), "field"),
        (
            lambda: _bad_body(raw_joints_m=np.full((20, 3), np.nan)),
            "value",
        ),  # the pointing arm has no raw positions
        (lambda: Heartbeat("s", 1, frames_dropped=-1), "value"),
        (lambda: Heartbeat("s", 1, paused=bad(1)), "field"),
        (lambda: ClockPing(-1, 0), "value"),
        (lambda: ClockPong("", 1, 2, 3, 4), "value"),
        (lambda: Bye("s", "x" * 300), "value"),
        (lambda: Config({"rate_hz": -1.0}), "value"),
        (lambda: Config({"smoothing": "yes"}), "field"),
        (lambda: Config({"rate_hz": True}), "field"),
        (lambda: Config({"resend_hello": 1}), "field"),
        (lambda: Config(bad({"nested": {"a": 1}})), "field"),
        (lambda: Config({"x": math.inf}), "value"),
        (lambda: Config({f"k{i}": i for i in range(33)}), "value"),
        (lambda: Config(bad([("a", 1)])), "field"),
        (lambda: Command(CommandName.SET_RATE), "field"),
        (lambda: Command(CommandName.SET_RATE, 0.0), "value"),
        (lambda: Command(CommandName.SET_TILT, 91.0), "value"),
        (lambda: Command(CommandName.PAUSE, 1.0), "value"),
        (lambda: Command(bad("reboot")), "value"),
    ],
)
def test_encode_rejects_invalid_messages(make: Callable[[], Any], reason: str) -> None:
    with pytest.raises(ProtocolError) as info:
        encode(make())
    assert info.value.reason == reason
    assert isinstance(info.value, ValueError)


def test_encode_rejects_what_is_not_a_message() -> None:
    with pytest.raises(ProtocolError) as info:
        encode(golden_body())  # type: ignore[arg-type]
    assert info.value.reason == "type"


# --- Fuzz -----------------------------------------------------------------------------------------------------------
_GARBAGE: list[Any] = [
    None, True, False, 0, -1, 1, 2**63, 2**64 - 1, -(2**63), 1.5, math.nan, math.inf, -math.inf, 1e9, -1e300,
    "", "x", "x" * 300, "\x00", b"", b"\x00" * 12, b"\xff" * 114, [], [1, 2], [math.nan, 0.0], [[1]], {}, {"a": 1},
    msgpack.ExtType(5, b"x"),
]  # fmt: skip


def _mutate_map(rng: np.random.Generator, wire: dict[str, Any]) -> tuple[dict[str, Any], bool]:
    """Replace, delete or retype one field, maybe inside a body; True when the version was broken on purpose."""
    target = wire
    if wire.get("bodies") and rng.random() < 0.6:
        target = wire["bodies"][int(rng.integers(len(wire["bodies"])))]
    keys = list(target)
    choice = rng.random()
    if target is wire and choice < 0.1:
        version = _GARBAGE[int(rng.integers(len(_GARBAGE)))] if rng.random() < 0.5 else [int(rng.integers(2, 300)), 0]
        wire["v"] = version
        # An ext value fails earlier, at unpacking; [1, 2] happens to be a valid version.
        return wire, not isinstance(version, msgpack.ExtType) and version != [1, 2]
    key = keys[int(rng.integers(len(keys)))]
    if key == "v":
        return wire, False
    if choice < 0.25:
        del target[key]
    elif choice < 0.4 and isinstance(target[key], bytes) and target[key]:
        data = bytearray(target[key])
        data[int(rng.integers(len(data)))] = int(rng.integers(256))
        target[key] = bytes(data) if rng.random() < 0.8 else bytes(data[: int(rng.integers(len(data)))])
    elif choice < 0.5 and isinstance(target[key], int) and not isinstance(target[key], bool):
        target[key] = target[key] ^ (1 << int(rng.integers(64)))
    else:
        target[key] = _GARBAGE[int(rng.integers(len(_GARBAGE)))]
    return wire, False


def test_fuzzed_bytes_raise_only_protocol_errors() -> None:
    rng = np.random.default_rng(2024)
    corpus = [encode(m) for m in golden_messages().values()] + [encode(random_frame(rng)) for _ in range(40)]
    kinds = [t.value for t in MessageType]
    reasons: Counter[str] = Counter()
    decoded = 0
    n_cases = 10_000
    for case in range(n_cases):
        kind, body = corpus[int(rng.integers(len(corpus)))]
        expect_version = False
        mode = case % 5
        if mode == 0:  # random bytes under a random type
            kind = kinds[int(rng.integers(len(kinds)))]
            body = rng.integers(0, 256, int(rng.integers(0, 600)), dtype=np.uint8).tobytes()
            if rng.random() < 0.5:  # a map header first, so the decoder gets further
                body = bytes([0x80 | int(rng.integers(16))]) + body
        elif mode == 1:  # truncated
            body = body[: int(rng.integers(len(body)))]
        elif mode == 2:  # bit flips
            data = bytearray(body)
            for _ in range(int(rng.integers(1, 5))):
                data[int(rng.integers(len(data)))] ^= 1 << int(rng.integers(8))
            body = bytes(data)
        elif mode == 3:  # structured: fields of the wrong type, missing, out of range; wrong versions
            wire, expect_version = _mutate_map(rng, msgpack.unpackb(body, raw=False))
            body = msgpack.packb(wire)
        else:  # a valid body under the wrong type, or bad framing
            if rng.random() < 0.8:
                kind = kinds[int(rng.integers(len(kinds)))]
            else:
                kind = rng.integers(0, 256, int(rng.integers(0, 12)), dtype=np.uint8).tobytes()
        try:
            message = decode([kind, body])
        except ProtocolError as exc:
            assert exc.reason in REJECT_REASONS, exc.reason
            if expect_version:
                assert exc.reason == "version", exc
            reasons[exc.reason] += 1
            continue
        decoded += 1
        assert not expect_version
        # Whatever decode accepts is valid: it encodes again, to something that decodes the same.
        assert_same_message(decode(encode(message)), message)
    print(f"fuzz: {n_cases} cases, {decoded} decoded, rejects by reason: {dict(sorted(reasons.items()))}")
    assert sum(reasons.values()) + decoded == n_cases
    assert set(reasons) >= {"malformed", "field", "value", "version", "type"}


if __name__ == "__main__":
    if sys.argv[1:] != ["--regenerate-golden"]:
        sys.exit("usage: python tests/shared/test_protocol.py --regenerate-golden")
    regenerate_golden()
