"""The FRAME decoder's fast path agrees with the checked path on every body, valid or not.

shared.protocol decodes well-formed bodies on a fast path (bit masks and integer units) and hands anything it
does not accept to the checked path, which names the error. The fast path must never accept what the checked path
rejects, nor refuse what it accepts; these tests mutate valid bodies right at the limits of every check and
compare the two paths' answers, array for array and error for error.
"""

from __future__ import annotations

import copy
import struct
from typing import Any

import msgpack
import numpy as np
from test_protocol import golden_body, random_body

from shared import protocol
from shared.errors import ProtocolError
from shared.protocol import MAX_BODIES, BodyPacket, Frame, decode, encode
from shared.topology import N_BONES, N_UNIFORM_JOINTS, ROOT

Outcome = tuple[str, Any]


def _outcome(decoder: Any, maps: Any) -> Outcome:
    try:
        return "ok", decoder(copy.deepcopy(maps))
    except ProtocolError as exc:
        return "rejected", (exc.reason, str(exc))


def _assert_same_bodies(got: tuple[BodyPacket, ...], want: tuple[BodyPacket, ...]) -> None:
    assert len(got) == len(want)
    for a, b in zip(got, want, strict=True):
        assert a.body_id == b.body_id
        for name in ("root_m", "rotvec", "valid", "raw_joints_m", "status", "bone_length_m"):
            x, y = getattr(a, name), getattr(b, name)
            assert x.dtype == y.dtype and x.shape == y.shape, name
            np.testing.assert_array_equal(x, y, err_msg=name)  # NaN equals NaN here
        np.testing.assert_array_equal([a.alpha_deg, a.beta_deg], [b.alpha_deg, b.beta_deg])


def _assert_paths_agree(maps: Any) -> str:
    fast, checked = _outcome(protocol._bodies_from_wire, maps), _outcome(protocol._checked_bodies_from_wire, maps)
    assert fast[0] == checked[0], (fast, checked, maps)
    if fast[0] == "ok":
        _assert_same_bodies(fast[1], checked[1])
    else:
        assert fast[1] == checked[1]
    return fast[0]


def _wire_bodies(bodies: tuple[BodyPacket, ...]) -> list[dict[str, Any]]:
    _, body = encode(Frame("s", 1, 1, bodies))
    wire = msgpack.unpackb(body, raw=False)
    return list(wire["bodies"])


def _set_int16(data: bytes, index: int, value: int) -> bytes:
    out = bytearray(data)
    out[2 * index : 2 * index + 2] = struct.pack("<h", value)
    return bytes(out)


# Values right at (and just past) each limit, in wire units.
_INT16_EDGES = [-32768, -32767, -32001, -32000, -31427, -31426, -18001, -18000, 0, 18000, 18001, 31426, 31427,
                32000, 32001, 32767]
_UINT16_EDGES = [0, 29999, 30000, 30001, 65534, 65535]
_ROOT_EDGES = [0.0, 19.999, 20.0, 20.000002, -20.0, -20.000002, 1e9, float("nan"), float("inf"), -float("inf")]


def _mutate(rng: np.random.Generator, body: dict[str, Any]) -> None:
    """One change to a wire body map that lands near a check's limit (or breaks its form)."""
    types = {"id": int, "root": bytes, "ok": int, "rv": bytes, "st": bytes, "rm": int, "raw": bytes, "bl": bytes,
             "ab": bytes}
    if any(type(body.get(key)) is not kind for key, kind in types.items()) or (
            (len(body["root"]), len(body["st"]), len(body["bl"]), len(body["ab"])) != (12, 5, 38, 4)
            or not (0 <= body["ok"] < 1 << N_BONES and 0 <= body["rm"] < 1 << N_UNIFORM_JOINTS)):
        return  # already broken in form by an earlier change: one such change per body is enough
    choice = int(rng.integers(11))
    if choice == 0:  # a status byte: statuses of 3, untracked joints under valid angles, unknown joints
        data = bytearray(body["st"])
        data[int(rng.integers(len(data)))] = int(rng.integers(256))
        body["st"] = bytes(data)
    elif choice == 1 and body["ok"]:  # drop a valid angle (its joint now needs a raw position)
        bits = [k for k in range(N_BONES) if body["ok"] >> k & 1]
        k = bits[int(rng.integers(len(bits)))]
        order = bits.index(k)
        body["ok"] &= ~(1 << k)
        body["rv"] = body["rv"][: 6 * order] + body["rv"][6 * order + 6 :]
    elif choice == 2:  # claim a valid angle, with some rotvec
        missing = [k for k in range(N_BONES) if not body["ok"] >> k & 1]
        if missing:
            k = missing[int(rng.integers(len(missing)))]
            order = sum(1 for b in range(k) if body["ok"] >> b & 1)
            body["ok"] |= 1 << k
            units = struct.pack("<3h", *(int(u) for u in rng.choice(_INT16_EDGES, 3)))
            body["rv"] = body["rv"][: 6 * order] + units + body["rv"][6 * order :]
    elif choice == 3 and body["rv"]:
        index = int(rng.integers(len(body["rv"]) // 2))
        body["rv"] = _set_int16(body["rv"], index, int(rng.choice(_INT16_EDGES)))
    elif choice == 4:  # add or drop a raw joint (an extra one is what a later minor version may send)
        joint = int(rng.integers(N_UNIFORM_JOINTS))
        order = sum(1 for j in range(joint) if body["rm"] >> j & 1)
        if body["rm"] >> joint & 1:
            body["rm"] &= ~(1 << joint)
            body["raw"] = body["raw"][: 6 * order] + body["raw"][6 * order + 6 :]
        else:
            body["rm"] |= 1 << joint
            units = struct.pack("<3h", *(int(u) for u in rng.integers(-3000, 3000, 3)))
            body["raw"] = body["raw"][: 6 * order] + units + body["raw"][6 * order :]
    elif choice == 5 and body["raw"]:
        index = int(rng.integers(len(body["raw"]) // 2))
        body["raw"] = _set_int16(body["raw"], index, int(rng.choice(_INT16_EDGES)))
    elif choice == 6:  # the root near the coordinate limit (raw joints then land beyond it too)
        root = list(struct.unpack("<3f", body["root"]))
        root[int(rng.integers(3))] = float(rng.choice(_ROOT_EDGES)) * (1 if rng.random() < 0.5 else -1)
        body["root"] = struct.pack("<3f", *root)
    elif choice == 7:
        data = bytearray(body["bl"])
        index = int(rng.integers(N_BONES))
        data[2 * index : 2 * index + 2] = struct.pack("<H", int(rng.choice(_UINT16_EDGES)))
        body["bl"] = bytes(data)
    elif choice == 8:
        body["ab"] = _set_int16(body["ab"], int(rng.integers(2)), int(rng.choice(_INT16_EDGES)))
    elif choice == 9:  # a field missing, None, of another type or length
        key = list(body)[int(rng.integers(len(body)))]
        replacement: Any = [None, True, 1, -1, 2**64, 1.5, "x", b"", b"\x00" * 12, [], {}][int(rng.integers(11))]
        if rng.random() < 0.3:
            del body[key]
        else:
            body[key] = replacement
    else:  # the root bit in the raw mask, or bits beyond the joints and bones
        key, limit = ("rm", N_UNIFORM_JOINTS + 2) if rng.random() < 0.5 else ("ok", N_BONES + 2)
        bit = ROOT if key == "rm" and rng.random() < 0.5 else int(rng.integers(limit))
        body[key] ^= 1 << bit


def test_valid_bodies_take_the_fast_path_and_decode_as_the_checked_path() -> None:
    rng = np.random.default_rng(77)
    for _ in range(300):
        bodies = tuple(random_body(rng, i) for i in range(int(rng.integers(1, MAX_BODIES + 1))))
        maps = _wire_bodies(bodies)
        assert all(protocol._body_if_valid(m) is not None for m in maps)  # the fast path is the one taken
        assert _assert_paths_agree(maps) == "ok"
    assert protocol._body_if_valid(_wire_bodies((golden_body(),))[0]) is not None


def test_mutated_bodies_get_the_same_answer_from_both_paths() -> None:
    rng = np.random.default_rng(78)
    outcomes = {"ok": 0, "rejected": 0}
    reasons: set[str] = set()
    for case in range(3000):
        bodies = tuple(random_body(rng, i) for i in range(int(rng.integers(1, 4))))
        maps = _wire_bodies(bodies)
        for _ in range(int(rng.integers(1, 4))):
            _mutate(rng, maps[int(rng.integers(len(maps)))])
        if case % 50 == 0 and len(maps) > 1:
            maps[1]["id"] = maps[0]["id"]  # duplicate body ids
        outcome = _assert_paths_agree(maps)
        outcomes[outcome] += 1
        if outcome == "rejected":
            reasons.add(_outcome(protocol._checked_bodies_from_wire, maps)[1][0])
    # both sides of the limits were reached often enough to mean something
    assert outcomes["ok"] > 200 and outcomes["rejected"] > 1000, outcomes
    assert reasons == {"field", "value"}


def test_a_later_minor_versions_extra_raw_joints_are_dropped_on_both_paths() -> None:
    maps = _wire_bodies((golden_body(),))
    body = maps[0]
    extra = next(j for j in range(N_UNIFORM_JOINTS) if j != ROOT and not body["rm"] >> j & 1)
    order = sum(1 for j in range(extra) if body["rm"] >> j & 1)
    body["rm"] |= 1 << extra
    body["raw"] = body["raw"][: 6 * order] + struct.pack("<3h", 100, 200, 300) + body["raw"][6 * order :]
    assert protocol._body_if_valid(body) is not None
    assert _assert_paths_agree(maps) == "ok"
    (packet,) = protocol._bodies_from_wire(maps)
    assert np.isnan(packet.raw_joints_m[extra]).all()
    np.testing.assert_array_equal(np.isnan(packet.raw_joints_m).all(axis=1),
                                  ~protocol.required_raw_joints(packet.valid, packet.status))


def test_decode_of_a_frame_uses_the_fast_path_result() -> None:
    frame = Frame("s", 3, 4, (golden_body(),))
    got = decode(encode(frame))
    assert isinstance(got, Frame)
    _assert_same_bodies(got.bodies, protocol._checked_bodies_from_wire(_wire_bodies(frame.bodies)))
