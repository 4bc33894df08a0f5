"""The WebSocket skeleton stream, `/ws/skeleton`, and the message schema it carries (docs/api.md, schema 1.0).

Query: `format=json|msgpack` (default json), `sensors=0|1` (1 adds each sensor's own skeletons in the world
frame). The first message is a hello with the joint names and bones, then one skeleton message per tick.

Each tick is serialised once per (format, sensors) variant that some client asked for, never once per client,
and handed to every client's latest-wins slot: a slow client skips ticks instead of delaying the others or the
merge. Under uvicorn's default WebSocket protocol with no extension negotiated, the WebSocket frame itself is
built once per variant too and written straight to each client's transport (see direct_connection), and a
client whose transport still holds more than DIRECT_BUFFER_LIMIT_BYTES unsent skips the tick.
"""

from __future__ import annotations

import asyncio
import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from itertools import compress
from operator import is_
from typing import Any

import msgpack
import numpy as np
import numpy.typing as npt
import orjson
from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from websockets.frames import Frame, Opcode
from websockets.protocol import State

try:  # uvicorn's default WebSocket protocol (uvicorn >= 0.35), whose transport the direct fan-out writes to
    from uvicorn.protocols.websockets.websockets_sansio_impl import WebSocketsSansIOProtocol
except ImportError:  # pragma: no cover - another uvicorn: every client takes the ASGI path
    WebSocketsSansIOProtocol = None  # type: ignore[assignment,misc]

from shared.topology import BONE_CHILD, BONE_PARENT, UNIFORM

log = logging.getLogger(__name__)

#: (major, minor) of the WebSocket message schema; minor versions only add keys
SCHEMA_VERSION = (1, 0)
FORMATS = ("json", "msgpack")
#: WebSocket close code for a bad request (RFC 6455 "policy violation")
CLOSE_BAD_REQUEST = 1008
#: a close frame's reason: at most 123 bytes of UTF-8 (RFC 6455 5.5: control frames carry 125, the code takes 2)
CLOSE_REASON_BYTES = 123


def close_reason(text: str) -> str:
    """text cut to fit a close frame (CLOSE_REASON_BYTES of UTF-8), on a character boundary: the full message goes
    in the error message before it. Cut by characters, a query of emoji once made the close frame too long, and
    the client got no close at all."""
    return text.encode(errors="replace")[:CLOSE_REASON_BYTES].decode(errors="ignore")
#: the stream's query parameters (token: the bearer token, for browsers, which cannot set headers)
QUERY_PARAMETERS = frozenset({"format", "sensors", "token"})
#: a directly written client whose transport holds more than this unsent skips the tick (latest wins): asyncio's
#: default high-water mark, where uvicorn's own send would start waiting
DIRECT_BUFFER_LIMIT_BYTES = 64 * 1024

router = APIRouter()


# --- serialisation ----------------------------------------------------------------------------------------------
def nan_to_none(values: npt.ArrayLike, decimals: int) -> list[Any]:
    """A nested list of rounded floats with NaN as None (JSON has no NaN)."""
    array = np.round(np.asarray(values, dtype=np.float64), decimals)
    if array.ndim == 0:
        return None if np.isnan(array) else float(array)  # type: ignore[return-value]
    nan = np.isnan(array)
    n_nan = int(np.count_nonzero(nan))
    if n_nan == 0:
        return array.tolist()
    if n_nan * 8 > array.size:  # many (an uncalibrated sensor's pose, a view without bodies): box them all
        values_or_none = array.astype(object)
        values_or_none[nan] = None
        return values_or_none.tolist()
    nested: list[Any] = array.tolist()  # few (a person's unknown joints): patch them in the lists
    for index in np.argwhere(nan).tolist():
        row = nested
        for i in index[:-1]:
            row = row[i]
        row[index[-1]] = None
    return nested


#: lower-case names of the calibration states met so far (a handful of enum members): looked up, not rebuilt per sensor
_STATE_NAMES: dict[object, str] = {}


def _state_name(state: object) -> str:
    try:
        return _STATE_NAMES[state]
    except (KeyError, TypeError):  # TypeError: an unhashable stand-in (tests); not cached
        name = getattr(state, "name", None)
        text = name.lower() if isinstance(name, str) else str(state)
        if len(_STATE_NAMES) < 64 and getattr(state, "__hash__", None) is not None:
            _STATE_NAMES[state] = text
        return text


def _rounded(values: npt.NDArray[np.float64], scale: npt.NDArray[np.float64] | float) -> npt.NDArray[np.float64]:
    """np.round(values, d) with scale = 10.0 ** d (per element if an array): numpy rounds by exactly this
    multiply, rint and divide, so several fields with different decimals round in one pass, bit for bit the same."""
    rounded = np.multiply(values, scale)
    np.rint(rounded, out=rounded)
    np.true_divide(rounded, scale, out=rounded)
    return rounded


def _lists_or_none(rounded: npt.NDArray[np.float64]) -> list[Any]:
    """rounded (already rounded, any shape but 0-d) as nested lists with NaN as None (nan_to_none's conversion)."""
    nan = np.isnan(rounded)
    if not nan.any():
        return rounded.tolist()
    values_or_none = rounded.astype(object)
    values_or_none[nan] = None
    return values_or_none.tolist()


class _CalibrationLists:
    """The sensors' rounded transforms and residuals as lists, kept while the calibration report is the same.

    The engine reports the calibration afresh only every few ticks, and each report's world_from_sensor arrays
    are read-only views of a private copy: the same array objects hold the same numbers. Converting 32 sensors'
    4x4 transforms was a third of a skeleton message's cost; now it happens when the report changes. Writable
    arrays (stand-ins in tests) are never trusted to stay the same.
    """

    def __init__(self) -> None:
        self._calibrations: tuple[Any, ...] = ()
        self._poses: tuple[Any, ...] = ()
        self._lists: tuple[list[Any], list[Any], list[str]] = ([], [], [])

    def get(self, views: Sequence[Any]) -> tuple[list[Any], list[Any], list[str]]:
        """(per view: world_from_sensor as 4x4 lists rounded to 6 decimals, residual_mm rounded to 2, state name)."""
        calibrations = tuple([v.calibration for v in views])
        poses = tuple([c.world_from_sensor for c in calibrations])
        # (map with operator.is_: the identity tests in C, a fifth of a generator's cost at 32 sensors)
        if (len(poses) == len(self._poses) and all(map(is_, calibrations, self._calibrations))
                and all(map(is_, poses, self._poses))):
            return self._lists
        stacked = np.stack([np.asarray(p, dtype=np.float64) for p in poses])
        transforms = nan_to_none(stacked, 6)
        residuals = nan_to_none(np.array([c.residual_mm for c in calibrations], dtype=np.float64), 2)
        states = [_state_name(c.state) for c in calibrations]
        lists = (transforms, residuals, states)
        if all(isinstance(p, np.ndarray) and not p.flags.writeable for p in poses):
            self._calibrations, self._poses, self._lists = calibrations, poses, lists
        return lists


_calibration_lists = _CalibrationLists()


def hello_message(format: str = "json", sensors: bool = False, output_rate_hz: float | None = None) -> dict[str, Any]:
    """The first message on every connection: how to read the ones that follow."""
    return {
        "type": "hello",
        "schema": list(SCHEMA_VERSION),
        "joints": list(UNIFORM.joint_names),
        "bones": [[int(p), int(c)] for p, c in zip(BONE_PARENT, BONE_CHILD, strict=True)],
        "format": format,
        "sensors": sensors,
        "output_rate_hz": output_rate_hz,
    }


def tick_message(tick: Any, seq: int, with_skeletons: bool = False) -> dict[str, Any]:
    """One engine.FusedTick as a schema-1.0 skeleton message (plain lists, ints, floats, strings, None).

    This runs every tick, so array fields are rounded and converted a few numpy calls per tick: every person's
    numbers in one array, all sensors' angles in another, the calibration only when the engine's report changed.
    Nothing in the message is shared with another message (callers may change theirs).
    """
    return _message(tick, seq, with_skeletons, arrays=False)


def tick_json(tick: Any, seq: int, with_skeletons: bool = False) -> bytes:
    """encode_json(tick_message(tick, seq, with_skeletons)), the same bytes, without building the number lists.

    orjson writes a float64 array exactly as the list of its floats (the same shortest form; NaN as null, as the
    schema's None), so the rounded arrays go to it as they are: a person's joints, confidence and bone lengths and
    every sensor's skeletons are not turned into hundreds of Python lists and floats each tick (nor collected).
    """
    return encode_json(_message(tick, seq, with_skeletons, arrays=True))


def _message(tick: Any, seq: int, with_skeletons: bool, arrays: bool) -> dict[str, Any]:
    """tick_message's dict; with `arrays`, for orjson only: rounded float64 arrays (NaN for None) in place of
    nested lists, and the cached calibration lists shared, not copied (the dict never leaves tick_json)."""
    views = tick.sensors
    sensor_ids = [view.sensor_id for view in views]
    n_joints = len(UNIFORM.joint_names)
    persons = _person_entries(tick.persons, sensor_ids, n_joints, arrays)
    transforms, residuals, states = _calibration_lists.get(views) if views else ([], [], [])
    # (two flat lists into one (2, S) array, then its transpose: a third of the cost of a list of pairs)
    angles = (_lists_or_none(_rounded(np.array([[v.alpha_deg for v in views], [v.beta_deg for v in views]],
                                               dtype=np.float64).T, 100.0))
              if views else [])
    skeletons: list[list[dict[str, Any]]] = [[] for _ in views]
    if with_skeletons and views:
        # All sensors' skeletons converted in one pass, then dealt back to their sensors.
        joints = [np.asarray(v.joints_world_m, dtype=np.float64).reshape(-1, n_joints, 3) for v in views]
        rounded_joints = _rounded(np.concatenate(joints), 1e5)
        all_joints: Any = rounded_joints if arrays else _skeleton_lists(rounded_joints)
        all_persons = np.concatenate([np.asarray(v.person_of_body, dtype=np.int64).reshape(-1)
                                      for v in views]).tolist()
        start = 0
        for k, view_joints in enumerate(joints):
            end = start + len(view_joints)
            skeletons[k] = [{"person": p, "joints_m": j}
                            for j, p in zip(all_joints[start:end], all_persons[start:end], strict=True)]
            start = end
    sensors = []
    for view, world_from_sensor, (alpha_deg, beta_deg), residual_mm, state, view_skeletons in zip(
            views, transforms, angles, residuals, states, skeletons, strict=True):
        entry: dict[str, Any] = {
            "id": view.sensor_id,
            "alpha_deg": alpha_deg,
            "beta_deg": beta_deg,
            "rank_upper": int(view.rank_upper),
            "rank_lower": int(view.rank_lower),
            "lead": bool(view.lead),
            "reference": bool(view.reference),
            "mirrored": bool(view.mirrored),
            "calibration": {
                "state": state,
                "residual_mm": residual_mm,
            },
            # the cached rows copied: a message is the caller's to change
            "world_from_sensor": world_from_sensor if arrays else [*map(list.copy, world_from_sensor)],
        }
        if with_skeletons:
            entry["skeletons"] = view_skeletons
        sensors.append(entry)
    return {
        "type": "skeleton",
        "schema": list(SCHEMA_VERSION),
        "seq": seq,
        "t_tick_ns": int(tick.t_tick_ns),
        "persons": persons,
        "sensors": sensors,
    }


def _skeleton_lists(rounded: npt.NDArray[np.float64]) -> list[Any]:
    """(B, J, 3) rounded skeletons as B nested lists, NaN as None. An uncalibrated sensor's bodies are all NaN
    (the viewer asks for every sensor's skeletons): those are written as None lists directly, instead of boxing
    every number of every body as an object array first."""
    nan_count = np.isnan(rounded).sum(axis=(1, 2))
    if not nan_count.any():
        return rounded.tolist()
    unknown = ((None, None, None),) * rounded.shape[1]  # rows copied into fresh lists for each body
    full = 3 * rounded.shape[1]
    return [rounded[b].tolist() if count == 0 else list(map(list, unknown)) if count == full
            else _lists_or_none(rounded[b])
            for b, count in enumerate(nan_count.tolist())]


def _person_entries(persons: Sequence[Any], sensor_ids: list[str], n_joints: int,
                    arrays: bool = False) -> list[dict[str, Any]]:
    """The persons of a tick as message entries: all their rounded numbers from one array, one pass (with
    `arrays`, left as rounded float64 arrays for orjson, see tick_json)."""
    if not persons:
        return []
    n_bones = len(BONE_PARENT)
    fields = [(np.asarray(p.joints_m, dtype=np.float64), np.asarray(p.confidence, dtype=np.float64),
               np.asarray(p.bone_length_m, dtype=np.float64)) for p in persons]
    if any(j.shape != (n_joints, 3) or c.shape != (n_joints,) or b.shape != (n_bones,) for j, c, b in fields):
        numbers = [(nan_to_none(j, 5), nan_to_none(c, 3), nan_to_none(b, 4)) for j, c, b in fields]  # odd shapes
    else:
        width = 4 * n_joints + n_bones
        flat = np.concatenate([a.reshape(-1) for f in fields for a in f]).reshape(len(persons), width)
        rounded = _rounded(flat, _person_scale(n_joints, n_bones))
        if arrays:
            numbers = [(row[:3 * n_joints].reshape(n_joints, 3), row[3 * n_joints:4 * n_joints], row[4 * n_joints:])
                       for row in rounded]
        elif np.isnan(rounded).any():  # a person's unknown joints: each field boxes its NaN as None
            numbers = [(_lists_or_none(row[:3 * n_joints].reshape(n_joints, 3)),
                        _lists_or_none(row[3 * n_joints:4 * n_joints]), _lists_or_none(row[4 * n_joints:]))
                       for row in rounded]
        else:
            numbers = [(row[:3 * n_joints].reshape(n_joints, 3).tolist(), row[3 * n_joints:4 * n_joints].tolist(),
                        row[4 * n_joints:].tolist()) for row in rounded]
    entries = []
    for person, (joints_m, confidence, bone_length_m) in zip(persons, numbers, strict=True):
        sources = np.asarray(person.sources, dtype=bool).reshape(n_joints, len(sensor_ids)).tolist()
        entries.append({
            "id": int(person.person_id),
            "joints_m": joints_m,
            "status": np.asarray(person.status, dtype=np.int64).tolist(),
            "confidence": confidence,
            "sources": [list(compress(sensor_ids, row)) for row in sources],
            "lead_sensor": person.lead_sensor,
            "reference_sensor": person.reference_sensor,
            "bone_length_m": bone_length_m,
        })
    return entries


_PERSON_SCALES: dict[tuple[int, int], npt.NDArray[np.float64]] = {}


def _person_scale(n_joints: int, n_bones: int) -> npt.NDArray[np.float64]:
    """10 ** decimals per number of a person's row: joints_m (3 per joint) 5, confidence 3, bone_length_m 4."""
    scale = _PERSON_SCALES.get((n_joints, n_bones))
    if scale is None:
        scale = np.concatenate([np.full(3 * n_joints, 1e5), np.full(n_joints, 1e3), np.full(n_bones, 1e4)])
        scale.setflags(write=False)
        scale = _PERSON_SCALES[(n_joints, n_bones)] = scale
    return scale


def encode(message: dict[str, Any], format: str) -> str | bytes:
    """A message as a JSON text frame or a msgpack binary frame."""
    if format == "msgpack":
        return msgpack.packb(message, use_bin_type=True)
    return encode_json(message).decode()


def encode_bytes(message: dict[str, Any], format: str) -> bytes:
    """A message as the bytes of its frame: UTF-8 JSON or msgpack."""
    if format == "msgpack":
        return msgpack.packb(message, use_bin_type=True)
    return encode_json(message)


def encode_json(message: dict[str, Any]) -> bytes:
    """A message as compact UTF-8 JSON, by orjson (about ten times json.dumps, and this runs every tick).

    NaN and infinities come out as null, which is what the schema says an unknown number is; numpy scalars and
    arrays are written as numbers and lists. TypeError (orjson.JSONEncodeError) for anything else JSON cannot carry.
    """
    return orjson.dumps(message, option=orjson.OPT_SERIALIZE_NUMPY)


# --- fan-out ----------------------------------------------------------------------------------------------------
class LatestSlot:
    """A queue of size one where a new item replaces an unsent old one."""

    def __init__(self) -> None:
        self._item: str | bytes | None = None
        self._event = asyncio.Event()
        self.closed = False
        self.replaced = 0

    def put(self, item: str | bytes) -> None:
        if self._item is not None:
            self.replaced += 1
        self._item = item
        self._event.set()

    def discard(self) -> None:
        """Drop the unsent item, if any."""
        self._item = None

    def close(self) -> None:
        self.closed = True
        self._event.set()

    async def get(self) -> str | bytes | None:
        """The newest item, waiting for one; None once closed."""
        while True:
            await self._event.wait()
            self._event.clear()
            if self.closed:
                return None
            item, self._item = self._item, None
            if item is not None:
                return item


@dataclass(eq=False)
class SkeletonClient:
    """One connection. Ticks go to `slot` (its task sends them), or straight to `direct`'s transport once set.

    slot.replaced counts the ticks this client skipped either way; sent, the ones handed to its connection.
    """

    format: str
    sensors: bool
    slot: LatestSlot = field(default_factory=LatestSlot)
    sent: int = 0
    #: uvicorn's protocol object of the connection, once its hello is out (direct_connection), or None
    direct: Any | None = None

    def write_direct(self, frame: bytes) -> None:
        """Write one prebuilt WebSocket frame to the connection, or skip it while the connection is backed up."""
        protocol: Any = self.direct
        transport = protocol.transport
        if protocol.conn.state is not State.OPEN or transport.is_closing():
            return  # closing: the connection's task sees the disconnect and removes the client
        if transport.get_write_buffer_size() > DIRECT_BUFFER_LIMIT_BYTES:
            self.slot.replaced += 1
            return
        transport.write(frame)
        self.sent += 1


#: the scope key under which ServerSendCapture keeps the server's own send callable of a WebSocket connection
SERVER_SEND_SCOPE_KEY = "mocap_hub.server_send"


class ServerSendCapture:
    """ASGI middleware, the outermost: keeps the server's own `send` of each WebSocket connection in its scope.

    Middleware further in (Starlette's exception handling among it) wraps `send` in closures, which hide the
    server's protocol object that direct_connection needs.
    """

    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] == "websocket":
            scope[SERVER_SEND_SCOPE_KEY] = send
        await self.app(scope, receive, send)


def direct_connection(websocket: WebSocket) -> Any | None:
    """The uvicorn protocol object under `websocket` if ticks may be written straight to its transport, else None.

    Why: a tick handed to each client's task and sent through Starlette's and uvicorn's send cost tens of
    microseconds per client, on the event loop after the tick: with 100 clients the last got it milliseconds after
    the first. A server's WebSocket frame is the same bytes for every client (server frames are not masked), so
    with no extension negotiated it is built once and written to each transport, as uvicorn's send would write it
    (one whole frame per write: the protocol's own pings and closes, also whole frames, never interleave with it).
    With permessage-deflate (compressed per client), another WebSocket protocol or server, or an app without
    ServerSendCapture, the ASGI path stays.
    """
    if WebSocketsSansIOProtocol is None:  # pragma: no cover
        return None
    server_send = websocket.scope.get(SERVER_SEND_SCOPE_KEY)
    protocol = getattr(server_send, "__self__", None)  # uvicorn's ASGI send is a method of the connection's protocol
    if not isinstance(protocol, WebSocketsSansIOProtocol):
        return None
    conn = getattr(protocol, "conn", None)
    if conn is None or getattr(protocol, "transport", None) is None or conn.extensions:
        return None
    return protocol


class SkeletonBroadcaster:
    """Hands each tick to every connected client, serialised once per variant."""

    def __init__(self) -> None:
        self.clients: set[SkeletonClient] = set()
        self.published = 0
        self.output_rate_hz: float | None = None
        #: the last published tick's encodings by (format, sensors), the variants some client asked for
        self.encoded: dict[tuple[str, bool], bytes] = {}
        #: write ticks straight to the connections that allow it (direct_connection; HubConfig.ws_direct_fanout)
        self.direct_fanout = True

    def add(self, format: str, sensors: bool) -> SkeletonClient:
        client = SkeletonClient(format, sensors)
        self.clients.add(client)
        return client

    def remove(self, client: SkeletonClient) -> None:
        self.clients.discard(client)
        client.slot.close()

    def publish(self, tick: Any, seq: int) -> None:
        if not self.clients:
            self.encoded = {}
            return
        self.published += 1
        encoded = self.encoded = {}
        payloads: dict[tuple[str, bool], str | bytes] = {}
        frames: dict[tuple[str, bool], bytes] = {}
        for client in self.clients:
            key = (client.format, client.sensors)
            data = encoded.get(key)
            if data is None:
                data = encoded[key] = (tick_json(tick, seq, client.sensors) if client.format == "json" else
                                       encode_bytes(tick_message(tick, seq, client.sensors), client.format))
            if client.direct is not None:
                frame = frames.get(key)
                if frame is None:
                    opcode = Opcode.BINARY if client.format == "msgpack" else Opcode.TEXT
                    frame = frames[key] = Frame(opcode, data).serialize(mask=False)
                client.write_direct(frame)
                continue
            payload = payloads.get(key)
            if payload is None:
                payload = payloads[key] = data if client.format == "msgpack" else data.decode()
            client.slot.put(payload)

    def close(self) -> None:
        for client in list(self.clients):
            self.remove(client)

    def stats(self) -> dict[str, int]:
        return {
            "clients": len(self.clients),
            "direct": sum(c.direct is not None for c in self.clients),
            "published": self.published,
            "skipped": sum(c.slot.replaced for c in self.clients),
        }


@router.websocket("/ws/skeleton")
async def skeleton_stream(websocket: WebSocket) -> None:
    broadcaster: SkeletonBroadcaster = websocket.app.state.hub.broadcaster
    query = websocket.query_params
    format = query.get("format", "json")
    sensors_flag = query.get("sensors", "0")
    await websocket.accept()
    problems = [f"{name} given {len(query.getlist(name))} times" for name in ("format", "sensors", "token")
                if len(query.getlist(name)) > 1]
    unknown = sorted(set(query.keys()) - QUERY_PARAMETERS)
    if unknown:  # (a typo such as sensor=1 would otherwise pass silently with the default)
        problems.append(f"unknown parameters {unknown}; known: {sorted(QUERY_PARAMETERS)}")
    if format not in FORMATS:
        problems.append(f"format must be one of {FORMATS} (got {format!r})")
    if sensors_flag not in ("0", "1"):
        problems.append(f"sensors must be 0 or 1 (got {sensors_flag!r})")
    if problems:
        reason = "bad query: " + "; ".join(problems)
        await websocket.send_text(json.dumps({"type": "error", "detail": reason}))
        await websocket.close(code=CLOSE_BAD_REQUEST, reason=close_reason(reason))
        return
    sensors = sensors_flag == "1"
    client = broadcaster.add(format, sensors)
    watcher = asyncio.create_task(_until_disconnect(websocket, client.slot))
    try:
        hello = encode(hello_message(format, sensors, broadcaster.output_rate_hz), format)
        await _send(websocket, hello)
        # From now on ticks may go straight to the connection (the hello is out, so it stays first); a tick put in
        # the slot meanwhile is dropped, so none goes out behind a newer one. The loop then only waits for the close.
        client.direct = direct_connection(websocket) if broadcaster.direct_fanout else None
        if client.direct is not None:
            client.slot.discard()
        while (payload := await client.slot.get()) is not None:
            await _send(websocket, payload)
            client.sent += 1
    except (WebSocketDisconnect, RuntimeError, OSError):
        pass  # the client went away mid-send
    finally:
        broadcaster.remove(client)
        watcher.cancel()
        await asyncio.gather(watcher, return_exceptions=True)


async def _send(websocket: WebSocket, payload: str | bytes) -> None:
    if isinstance(payload, bytes):
        await websocket.send_bytes(payload)
    else:
        await websocket.send_text(payload)


async def _until_disconnect(websocket: WebSocket, slot: LatestSlot) -> None:
    """Read (and ignore) what the client sends, so a close is noticed even while no tick is due."""
    try:
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                break
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        slot.close()
