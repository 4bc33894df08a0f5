"""decode_frames (a drain's FRAME bodies decoded together) answers exactly as decode does, message by message.

The hub decodes each drain's frames as one batch; whatever the batch path accepts must decode to the same Frame,
array for array, and whatever it cannot take must get decode's own error (reason and text), so the hub counts
every reject as before. The inputs: valid frames, bodies mutated at the limits of every check (the fast path
tests' mutations), envelopes of other types and values, and bytes that are not a FRAME at all, in mixed batches.
"""

from __future__ import annotations

import copy
import dataclasses
from typing import Any

import msgpack
import numpy as np
import pytest
from test_protocol import golden_body, random_body
from test_protocol_fast_path import _assert_same_bodies, _mutate

from shared import protocol
from shared.errors import ProtocolError
from shared.protocol import MAX_BODIES, Frame, decode, decode_frames, encode


def _decode_each(bodies: list[Any], **kwargs: Any) -> list[Frame | ProtocolError]:
    out: list[Frame | ProtocolError] = []
    for body in bodies:
        try:
            frame = decode([b"FRAME", body], **kwargs)
        except ProtocolError as exc:
            out.append(exc)
        else:
            assert isinstance(frame, Frame)
            out.append(frame)
    return out


def _assert_same(got: list[Frame | ProtocolError], want: list[Frame | ProtocolError]) -> dict[str, int]:
    assert len(got) == len(want)
    counts = {"ok": 0, "rejected": 0}
    for a, b in zip(got, want, strict=True):
        if isinstance(b, ProtocolError):
            assert isinstance(a, ProtocolError), (a, b)
            assert (a.reason, str(a)) == (b.reason, str(b))
            counts["rejected"] += 1
            continue
        assert isinstance(a, Frame), (a, b)
        assert (a.sensor_id, a.seq, a.t_capture_ns, a.tilt_deg) == (b.sensor_id, b.seq, b.t_capture_ns, b.tilt_deg)
        assert type(a.bodies) is tuple and type(a.seq) is type(b.seq) and type(a.tilt_deg) is type(b.tilt_deg)
        _assert_same_bodies(a.bodies, b.bodies)
        counts["ok"] += 1
    return counts


def _wire_frame(rng: np.random.Generator, seq: int) -> dict[str, Any]:
    bodies = tuple(random_body(rng, i) for i in range(int(rng.integers(0, 4))))
    tilt = None if rng.random() < 0.5 else (float(rng.uniform(-10, 10)), float(rng.uniform(-10, 10)))
    _, body = encode(Frame(f"s{seq % 5}", seq, int(rng.integers(0, 2**62)), bodies, tilt))
    wire = msgpack.unpackb(body, raw=False)
    assert isinstance(wire, dict)
    return wire


_ODD_VALUES: list[Any] = [None, True, 0, -1, 2**63, 2**64 - 1, -(2**63), 1.5, float("nan"), "", "x", "a\nb", "k" * 65, b"", [], {},
                          [1, 1], [0.0, 0.0], [1.0, float("inf")], [1.0, 90.5], [0.0, 180.0], (1.0, 2.0)]


def _mutate_envelope(rng: np.random.Generator, wire: dict[str, Any]) -> None:
    key = ["v", "sensor_id", "seq", "t_capture_ns", "tilt_deg", "bodies", "extra"][int(rng.integers(7))]
    choice = rng.random()
    if key == "v" and choice < 0.5:
        wire["v"] = [[1, 0], [1, 1], [1, 9], [2, 1], [0, 1], [1, -1], [1], [True, 1], [1.0, 1]][int(rng.integers(9))]
    elif key == "bodies" and choice < 0.5:
        wire["bodies"] = wire["bodies"] * int(rng.integers(2, 4)) if wire["bodies"] else [wire["bodies"]]
        if len(wire["bodies"]) > MAX_BODIES or rng.random() < 0.3:
            wire["bodies"] = [copy.deepcopy(wire["bodies"][0])] * (MAX_BODIES + 1) if wire["bodies"] else []
    elif choice < 0.2 and key in wire:
        del wire[key]
    else:
        wire[key] = _ODD_VALUES[int(rng.integers(len(_ODD_VALUES)))]


def _packed(wire: Any) -> bytes:
    return msgpack.packb(wire, use_bin_type=True)


def test_mixed_batches_decode_as_decode_does_message_by_message() -> None:
    rng = np.random.default_rng(91)
    totals = {"ok": 0, "rejected": 0}
    for case in range(400):
        batch: list[Any] = []
        for k in range(int(rng.integers(1, 12))):
            wire = _wire_frame(rng, 16 * case + k)
            what = rng.random()
            if what < 0.35 and wire["bodies"]:
                for _ in range(int(rng.integers(1, 3))):
                    _mutate(rng, wire["bodies"][int(rng.integers(len(wire["bodies"])))])
            elif what < 0.5:
                _mutate_envelope(rng, wire)
            elif what < 0.55 and len(wire["bodies"]) > 1:
                wire["bodies"][1]["id"] = wire["bodies"][0]["id"]  # duplicate body ids
            try:
                body: Any = _packed(wire)
            except OverflowError:  # a mutation to 2**64, which msgpack cannot carry
                continue
            if rng.random() < 0.04:
                body = [b"\xc1", body[: len(body) // 2], b"\x93\x01\x02\x03", _packed([1, 2]), bytearray(body),
                        memoryview(body), b"x" * 9000][int(rng.integers(7))]
            batch.append(body)
        counts = _assert_same(decode_frames(batch), _decode_each(batch))
        for key in totals:
            totals[key] += counts[key]
    # both sides were reached often enough to mean something
    assert totals["ok"] > 1000 and totals["rejected"] > 500, totals


def test_a_batch_of_usual_frames_is_decoded_together_as_decode_does() -> None:
    rng = np.random.default_rng(92)
    batch = [_packed(_wire_frame(rng, seq)) for seq in range(64)]
    batch.append(encode(Frame("g", 1, 2, (golden_body(),)))[1])
    got = decode_frames(batch)
    assert _assert_same(got, _decode_each(batch)) == {"ok": len(batch), "rejected": 0}
    # the batch's own path answered (its bodies are rows of the batch's arrays), not decode one by one
    assert all(b.root_m.base is not None for f in got if isinstance(f, Frame) for b in f.bodies)
    assert decode_frames([]) == []


def test_the_size_cap_is_decodes(monkeypatch: Any) -> None:
    rng = np.random.default_rng(93)
    batch = [_packed(_wire_frame(rng, seq)) for seq in range(20)]
    cap = sorted(len(b) for b in batch)[10]
    got = decode_frames(batch, max_size=cap)
    counts = _assert_same(got, _decode_each(batch, max_size=cap))
    assert counts["ok"] >= 10 and counts["rejected"] >= 1
    assert all(e.reason == "size" for e in got if isinstance(e, ProtocolError))


def test_a_body_refused_by_the_batch_checks_takes_decodes_answer_alone() -> None:
    rng = np.random.default_rng(94)
    wires = [_wire_frame(rng, seq) for seq in range(6)]
    wires = [w for w in wires if w["bodies"]] or [_wire_frame(rng, 99)]
    wires[0]["bodies"][0]["bl"] = b"\x31\x75" * 19  # 30001 units: over MAX_BONE_LENGTH_M, for the arrays to find
    batch = [_packed(w) for w in wires]
    got = decode_frames(batch)
    _assert_same(got, _decode_each(batch))
    assert isinstance(got[0], ProtocolError) and got[0].reason == "value"
    assert all(isinstance(f, Frame) for f in got[1:])
    assert protocol._body_if_valid(wires[0]["bodies"][0]) is None


def test_the_batch_limits_in_metres_are_the_limits_in_units_for_every_int16() -> None:
    units = np.arange(-32768, 32768, dtype=np.int16)
    # raw offsets: the batch checks metres against the limit divided alike; decode checks the units
    np.testing.assert_array_equal(np.abs(units / protocol.RAW_UNITS_PER_M) > protocol._MAX_RAW_OFFSET_M_DIVIDED,
                                  np.abs(units.astype(np.int32)) > protocol._MAX_RAW_OFFSET_UNITS)
    # rotvecs: a component over the limit makes a rotation over it, so the batch checks the rotation alone
    component = units / protocol.ROTVEC_UNITS_PER_RAD
    over = component[np.abs(component) > protocol.MAX_ROTVEC_RAD]
    alone = np.stack([over, np.zeros_like(over), np.zeros_like(over)], axis=-1)
    assert (protocol._rotation_rad(alone) > protocol.MAX_ROTVEC_RAD).all()


def test_the_bone_length_table_is_the_checked_paths_quotient_for_every_uint16() -> None:
    units = np.arange(1 << 16, dtype=np.uint16)
    want = np.where(units == protocol.BONE_LENGTH_NAN, np.nan, units / protocol.BONE_LENGTH_UNITS_PER_M)
    got = protocol._BONE_LENGTH_M_OF_UNITS.take(units)
    assert np.array_equal(got, want, equal_nan=True) and np.isnan(got[protocol.BONE_LENGTH_NAN])
    assert not protocol._BONE_LENGTH_M_OF_UNITS.flags.writeable


def _whole_body(rng: np.random.Generator, body_id: int) -> protocol.BodyPacket:
    """random_body with every joint tracked and every angle valid (a body wholly in view): no raw joints."""
    body = random_body(rng, body_id)
    rotvec = body.rotvec.copy()
    axis = rng.normal(size=(protocol.N_BONES, 3))
    rotvec[~body.valid] = axis[~body.valid] / np.linalg.norm(axis[~body.valid], axis=-1, keepdims=True)
    return protocol.BodyPacket(body_id, body.root_m, rotvec, np.ones(protocol.N_BONES, dtype=bool),
                               np.full((20, 3), np.nan), np.full(20, 2, dtype=np.int8), body.bone_length_m,
                               body.alpha_deg, body.beta_deg)


def test_batches_of_whole_bodies_alone_and_mixed_decode_as_decode_does() -> None:
    """The batch takes its rotvecs whole when every body sends every angle, and scatters them otherwise."""
    rng = np.random.default_rng(95)
    for case in range(60):
        mixed = case % 2 == 1
        batch = []
        for seq in range(int(rng.integers(1, 8))):
            n_bodies = int(rng.integers(1, 4))
            bodies = tuple(random_body(rng, i) if mixed and rng.random() < 0.3 else _whole_body(rng, i)
                           for i in range(n_bodies))
            batch.append(encode(Frame(f"s{seq}", seq, 1000 + seq, bodies))[1])
        got = decode_frames(batch)
        assert _assert_same(got, _decode_each(batch)) == {"ok": len(batch), "rejected": 0}
        frames = [f for f in got if isinstance(f, Frame)]
        assert all(b.root_m.base is not None for f in frames for b in f.bodies)  # the batch path answered
        if not mixed:
            assert all(b.valid.all() for f in frames for b in f.bodies)


def test_the_batch_builds_frames_and_bodies_as_their_init_would() -> None:
    # decode_frames builds Frame and BodyPacket without their (frozen dataclass) __init__: that is only the same
    # while neither has a __post_init__ or slots and each instance holds exactly its fields, in order.
    for cls in (Frame, protocol.BodyPacket):
        assert dataclasses.is_dataclass(cls) and cls.__dataclass_params__.frozen  # type: ignore[attr-defined]
        assert not hasattr(cls, "__post_init__") and "__slots__" not in vars(cls)
    rng = np.random.default_rng(21)
    bodies = [_packed(_wire_frame(rng, seq)) for seq in range(40)]
    got, want = decode_frames(bodies), _decode_each(bodies)
    assert _assert_same(got, want)["ok"] == 40
    # the batch's own path built them (its bodies are rows of the batch's arrays), not decode one by one
    assert sum(b.root_m.base is not None for f in got if isinstance(f, Frame) for b in f.bodies) > 30
    for a, b in zip(got, want, strict=True):
        assert isinstance(a, Frame) and isinstance(b, Frame) and type(a) is Frame
        assert list(vars(a)) == list(vars(b)) == [f.name for f in dataclasses.fields(Frame)]
        for body_a, body_b in zip(a.bodies, b.bodies, strict=True):
            assert type(body_a) is protocol.BodyPacket
            assert list(vars(body_a)) == list(vars(body_b)) == [f.name for f in dataclasses.fields(body_b)]
        with pytest.raises(dataclasses.FrozenInstanceError):
            a.seq = 1  # type: ignore[misc]
