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
from dataclasses import dataclass, field
from itertools import compress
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


def _state_name(state: object) -> str:
    name = getattr(state, "name", None)
    return name.lower() if isinstance(name, str) else str(state)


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

    Array fields are rounded and converted once per tick for all sensors together: this runs every tick.
    """
    views = tick.sensors
    sensor_ids = [view.sensor_id for view in views]
    n_joints = len(UNIFORM.joint_names)
    persons = []
    for person in tick.persons:
        sources = np.asarray(person.sources, dtype=bool).reshape(n_joints, len(sensor_ids)).tolist()
        persons.append({
            "id": int(person.person_id),
            "joints_m": nan_to_none(person.joints_m, 5),
            "status": np.asarray(person.status, dtype=np.int64).tolist(),
            "confidence": nan_to_none(person.confidence, 3),
            "sources": [list(compress(sensor_ids, row)) for row in sources],
            "lead_sensor": person.lead_sensor,
            "reference_sensor": person.reference_sensor,
            "bone_length_m": nan_to_none(person.bone_length_m, 4),
        })
    transforms = (nan_to_none(np.stack([np.asarray(v.calibration.world_from_sensor, dtype=np.float64)
                                        for v in views]), 6) if views else [])
    angles = nan_to_none(np.array([(v.alpha_deg, v.beta_deg, v.calibration.residual_mm) for v in views],
                                  dtype=np.float64).reshape(len(views), 3), 2)
    skeletons: list[list[dict[str, Any]]] = [[] for _ in views]
    if with_skeletons and views:
        # All sensors' skeletons converted in one pass, then dealt back to their sensors.
        joints = [np.asarray(v.joints_world_m, dtype=np.float64).reshape(-1, n_joints, 3) for v in views]
        all_joints = nan_to_none(np.concatenate(joints), 5)
        all_persons = np.concatenate([np.asarray(v.person_of_body, dtype=np.int64).reshape(-1)
                                      for v in views]).tolist()
        start = 0
        for k, view_joints in enumerate(joints):
            end = start + len(view_joints)
            skeletons[k] = [{"person": p, "joints_m": j}
                            for j, p in zip(all_joints[start:end], all_persons[start:end], strict=True)]
            start = end
    sensors = []
    for view, world_from_sensor, (alpha_deg, beta_deg, residual_mm), view_skeletons in zip(
            views, transforms, angles, skeletons, strict=True):
        calibration = view.calibration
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
                "state": _state_name(calibration.state),
                "residual_mm": residual_mm,
            },
            "world_from_sensor": world_from_sensor,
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
            return
        self.published += 1
        messages: dict[bool, dict[str, Any]] = {}
        encoded: dict[tuple[str, bool], bytes] = {}
        payloads: dict[tuple[str, bool], str | bytes] = {}
        frames: dict[tuple[str, bool], bytes] = {}
        for client in self.clients:
            key = (client.format, client.sensors)
            data = encoded.get(key)
            if data is None:
                message = messages.get(client.sensors)
                if message is None:
                    message = messages[client.sensors] = tick_message(tick, seq, client.sensors)
                data = encoded[key] = encode_bytes(message, client.format)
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
    format = websocket.query_params.get("format", "json")
    sensors_flag = websocket.query_params.get("sensors", "0")
    await websocket.accept()
    if format not in FORMATS or sensors_flag not in ("0", "1"):
        reason = f"bad query: format must be one of {FORMATS} (got {format!r}), sensors 0 or 1 (got {sensors_flag!r})"
        await websocket.send_text(json.dumps({"type": "error", "detail": reason}))
        await websocket.close(code=CLOSE_BAD_REQUEST, reason=reason[:120])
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
