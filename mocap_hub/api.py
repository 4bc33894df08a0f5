"""The hub's HTTP application: the REST control API, the WebSocket stream and the viewer's static files.

`create_app(config)` builds the FastAPI app; its lifespan starts the hub's ZeroMQ and tick tasks and stops them.
uvicorn owns the process's signals. Every error is JSON: `{"detail": "what was wrong"}` (or FastAPI's list of
field errors for a body that does not match its model, status 422).

Security (mocap_hub.security, docs/security.md): every state-changing request needs the bearer token; reads
and the WebSocket too with protect_reads; CORS is off unless cors_origins lists origins; bodies are size-limited.
"""

from __future__ import annotations

import logging
import math
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import Body, FastAPI, HTTPException, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import FileResponse, JSONResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from mocap_hub import __version__
from mocap_hub.calibration import HAND_ROTATION_TOLERANCE, nearest_pose
from mocap_hub.config import MAX_OUTPUT_RATE_HZ, MIN_OUTPUT_RATE_HZ, HubConfig
from mocap_hub.security import ApiGuard, is_loopback
from mocap_hub.service import HubService
from mocap_hub.ws import SCHEMA_VERSION, ServerSendCapture
from mocap_hub.ws import router as ws_router

log = logging.getLogger(__name__)

API_VERSION = "1.0"
STATIC_DIR = Path(__file__).parent / "viewer" / "static"
#: tolerance for a hand-set transform's rotation part to count as a rotation
ROTATION_TOLERANCE = HAND_ROTATION_TOLERANCE
#: a hand-set sensor position farther than this from the world origin is a typo (a room, not a stadium)
MAX_TRANSLATION_M = 100.0


# --- models (they document the OpenAPI spec) -------------------------------------------------------------------
class Strict(BaseModel):
    """A request body: no unknown keys, and no coercion ("30" is not a number, "yes" not a boolean)."""

    model_config = ConfigDict(extra="forbid", strict=True)


class Health(BaseModel):
    status: Literal["ok", "starting", "failed"]
    version: str
    api_version: str
    schema_version: list[int] = Field(description="WebSocket message schema (major, minor)")


class CalibrationOut(BaseModel):
    sensor_id: str
    state: str = Field(description="uncalibrated | converging | locked | lost")
    world_from_sensor: list[list[float | None]] = Field(description="4x4, maps sensor-frame points to the world; null while it has no pose (uncalibrated, or lost after a move)")
    residual_mm: float | None
    joints_used: int | None
    frames_used: int | None
    method: str | None


class SensorOut(BaseModel):
    id: str
    node_id: str
    model: str
    topology: str
    software_version: str
    nominal_rate_hz: float
    fov_deg: list[float] | None = Field(default=None, description="(horizontal, vertical) as the node said; null: not said")
    depth_range_m: list[float] | None = Field(default=None, description="(near, far) as the node said; null: not said")
    state: str = Field(description="connected | lost (silent > lost_after_s) | stopped (said BYE)")
    connected: bool
    last_seen_s_ago: float
    rate_hz: float = Field(description="frames per second received over the last second")
    frames: int
    drops: int = Field(description="frames missing by sequence-number gaps")
    node_frames_dropped: int
    paused: bool
    rejects: dict[str, int] = Field(description="messages dropped, by reason")
    peer_key: str | None = Field(default=None, description="the CURVE public key (z85) this sensor id is bound to")
    round_trip_ms: float | None = Field(description="the last clock ping's round trip")
    calibration: CalibrationOut | None


class Status(BaseModel):
    version: str
    running: bool
    uptime_s: float
    zmq_endpoint: str | None
    output_rate_hz: float
    ticks: int
    tick_overruns: int
    tick_errors: int = Field(description="ticks that raised (logged); the stream carries on")
    tick_cost_ms_p50: float | None
    tick_cost_ms_max: float | None
    tick_cost_ms_p99: float | None = Field(default=None, description="engine tick plus fan-out, last 300 ticks")
    engine_cost_ms_p99: float | None = Field(default=None, description="the engine's tick alone, last 300 ticks")
    fanout_cost_ms_p50: float | None = Field(description="serialising, WebSocket hand-off, recording and sinks")
    persons: int
    sensors: dict[str, int] = Field(description="how many sensors are connected, lost, stopped")
    messages: int
    rejects: dict[str, int] = Field(description="messages from unknown or invalid peers, by reason")
    rejects_total: dict[str, int] = Field(default_factory=dict,
                                          description="every rejected message by reason (peers' and sensors')")
    security: dict[str, Any] = Field(default_factory=dict,
                                     description="CURVE on or off, authorised keys, admitted and refused handshakes")
    websocket: dict[str, int]
    recording: str | None
    recording_error: dict[str, str] | None = Field(
        default=None, description="the last recording that stopped on an error (disk full): its id and the error")
    sink_errors: dict[str, int]
    engine: dict[str, Any] = Field(description="the fusion engine's statistics (late frames, stage costs)")
    cpu_s: dict[str, float] = Field(
        default_factory=dict, description="thread CPU seconds since start: engine_tick, fanout, ingest")


class CalibrationReset(Strict):
    sensor_id: str | None = Field(default=None, description="one sensor; omit (or null) for all")


class CalibrationSet(Strict):
    world_from_sensor: list[list[float]] = Field(description="4x4 rigid transform, metres")


class ReferenceSet(Strict):
    sensor_ids: list[str] = Field(description="the sensors allowed to be the calibration reference; [] = all")


class Settings(BaseModel):
    output_rate_hz: float
    merge_mode: str
    calibration_method: str
    smoothing: bool
    flip_repair: bool
    deadline_s: float
    potential_references: list[str]
    ray_bias_mm: float = Field(description="joints moved back this far along each sensor's viewing ray (hub.toml)")


class SettingsChange(Strict):
    output_rate_hz: float | None = Field(default=None, ge=MIN_OUTPUT_RATE_HZ, le=MAX_OUTPUT_RATE_HZ)
    merge_mode: Literal["weighted", "table"] | None = None
    calibration_method: Literal["robust", "paper"] | None = None
    smoothing: bool | None = None
    flip_repair: bool | None = None


class RecordingAction(Strict):
    action: Literal["start", "stop"]
    name: str | None = Field(default=None, description="recording id for start; default: a UTC timestamp",
                             max_length=100)


class RecordingOut(BaseModel):
    id: str
    path: str
    state: Literal["recording", "finished"]
    size_bytes: int
    started_wall_ns: int | None = None
    messages: int | None = None


# --- request body size limit ---------------------------------------------------------------------------------------
class BodySizeLimit:
    """Refuse request bodies over `max_bytes` with 413: by Content-Length, or by reading a chunked body first.

    The body is read here (at most max_bytes of it) and handed on whole, so no route ever sees a larger one.
    """

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for name, value in scope.get("headers", ()):
            if name == b"content-length" and value.isdigit() and int(value) > self.max_bytes:
                await self._too_large(send)
                return
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] != "http.request":  # the client went away
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_bytes:
                await self._too_large(send)
                return
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body_sent = False

        async def replay_receive() -> Message:
            nonlocal body_sent
            if not body_sent:
                body_sent = True
                return {"type": "http.request", "body": b"".join(chunks), "more_body": False}
            return await receive()  # after the body: wait for the disconnect, as the server would

        await self.app(scope, replay_receive, send)

    async def _too_large(self, send: Send) -> None:
        response = JSONResponse({"detail": f"request body larger than {self.max_bytes} bytes"}, status_code=413)
        await response({"type": "http"}, _no_receive, send)


async def _no_receive() -> Message:  # pragma: no cover - JSONResponse never reads the request
    return {"type": "http.disconnect"}


# --- the app -------------------------------------------------------------------------------------------------------
def _hub(request: Request) -> HubService:
    return request.app.state.hub


def _known_sensor(hub: HubService, sensor_id: str) -> None:
    if sensor_id not in hub.ingest.sensors:
        raise HTTPException(404, detail=f"unknown sensor {sensor_id!r}; known: {sorted(hub.ingest.sensors)}")


def _rigid_transform(matrix: list[list[float]]) -> np.ndarray:
    """The 4x4 as an array, or 422 saying why it is not a rigid transform."""
    m = np.asarray(matrix, dtype=np.float64) if all(len(r) == 4 for r in matrix) else np.empty(0)
    if m.shape != (4, 4):
        raise HTTPException(422, detail="world_from_sensor must be 4 rows of 4 numbers")
    if not np.isfinite(m).all():
        raise HTTPException(422, detail="world_from_sensor must be finite")
    if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0]):
        raise HTTPException(422, detail="world_from_sensor's last row must be [0, 0, 0, 1]")
    rotation = m[:3, :3]
    if not np.allclose(rotation @ rotation.T, np.eye(3), atol=ROTATION_TOLERANCE) or np.linalg.det(rotation) < 0:
        raise HTTPException(422, detail="world_from_sensor's upper-left 3x3 must be a rotation (orthonormal, det +1)")
    if np.abs(m[:3, 3]).max() > MAX_TRANSLATION_M or np.linalg.norm(m[:3, 3]) > MAX_TRANSLATION_M:  # (no overflow)
        raise HTTPException(422, detail=f"world_from_sensor's translation must be within {MAX_TRANSLATION_M:g} m "
                                        f"of the world origin (metres, not millimetres)")
    # A matrix typed or printed with a few decimals is a rotation within the tolerance, not within the engine's
    # 1e-6: the nearest rotation is what is set.
    return nearest_pose(m)


def _finite(value: Any) -> Any:
    """value with every non-finite float as its name ("nan", "inf", "-inf"), for a JSON body."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


def create_app(
    config: HubConfig,
    *,
    engine: Any | None = None,
    service: HubService | None = None,
    on_started: Callable[[HubService], Awaitable[None] | None] | None = None,
) -> FastAPI:
    """The hub as an ASGI app. engine/service: injected for tests; on_started: called once listening."""
    hub = service if service is not None else HubService(config, engine)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        await hub.start()
        try:
            if on_started is not None:
                result = on_started(hub)
                if result is not None:
                    await result
            yield
        finally:
            await hub.stop()

    app = FastAPI(
        title="mocap-fusion hub",
        version=__version__,
        summary="Full-body skeletons fused from a network of depth sensors: control API and skeleton stream",
        description=f"REST API {API_VERSION}. WebSocket `/ws/skeleton` (schema {SCHEMA_VERSION[0]}.{SCHEMA_VERSION[1]}): see docs/api.md.",
        lifespan=lifespan,
    )
    app.state.hub = hub
    app.add_middleware(BodySizeLimit, max_bytes=config.max_request_bytes)
    # Added last = runs first: refuse a request without its token before reading its body.
    app.add_middleware(ApiGuard, token=config.token, protect_reads=config.protect_reads,
                       allow_without_token=is_loopback(config.http_host))
    if config.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=list(config.cors_origins), allow_credentials=False,
                           allow_methods=["GET", "POST", "PUT"], allow_headers=["Authorization", "Content-Type"])
    # Outermost: the skeleton stream's direct fan-out needs the server's own send (mocap_hub.ws.direct_connection).
    app.add_middleware(ServerSendCapture)
    app.include_router(ws_router)

    @app.exception_handler(RequestValidationError)
    async def invalid_request(request: Request, exc: RequestValidationError) -> JSONResponse:
        # FastAPI's own handler echoes each field's input, and a NaN or Infinity there cannot be written as JSON
        # (a plain-text 500 instead of the 422): the field errors with such values as strings.
        errors = jsonable_encoder(exc.errors())
        try:
            detail = _finite(errors)
        except RecursionError:  # a deeply nested body: the errors without the inputs
            detail = [{k: v for k, v in e.items() if k != "input"} for e in errors]
        return JSONResponse({"detail": detail}, status_code=422)

    @app.get("/api/health", response_model=Health, tags=["status"],
             responses={503: {"model": Health, "description": "the hub's tasks failed (ingest and ticks stopped)"}})
    async def health(request: Request) -> Any:
        """Liveness: ok once the hub's tasks are running; 503 and "failed" if they ended on an error."""
        hub = _hub(request)
        status = "ok" if hub.running else "failed" if hub.failed else "starting"
        body = {"status": status, "version": __version__, "api_version": API_VERSION,
                "schema_version": list(SCHEMA_VERSION)}
        return JSONResponse(body, status_code=503) if status == "failed" else body

    @app.get("/api/status", response_model=Status, tags=["status"])
    async def status(request: Request) -> dict[str, Any]:
        """Hub-wide counters: ticks, sensors by state, rejects, WebSocket clients, recording, engine statistics."""
        return _hub(request).status()

    @app.get("/api/sensors", response_model=list[SensorOut], tags=["sensors"])
    async def sensors(request: Request) -> list[dict[str, Any]]:
        """Every sensor that said HELLO, with its connection state, rate, drops, rejects and calibration."""
        return _hub(request).sensors()

    @app.get("/api/sensors/{sensor_id}", response_model=SensorOut, tags=["sensors"],
             responses={404: {"description": "unknown sensor"}})
    async def sensor(request: Request, sensor_id: str) -> dict[str, Any]:
        """One sensor."""
        hub = _hub(request)
        _known_sensor(hub, sensor_id)
        return next(s for s in hub.sensors() if s["id"] == sensor_id)

    @app.get("/api/calibration", response_model=list[CalibrationOut], tags=["calibration"])
    async def calibration(request: Request) -> list[dict[str, Any]]:
        """Each sensor's world_from_sensor, state and residual."""
        return _hub(request).calibration()

    @app.post("/api/calibration/reset", response_model=list[CalibrationOut], tags=["calibration"],
              responses={404: {"description": "unknown sensor"}})
    async def calibration_reset(request: Request, body: Annotated[CalibrationReset | None, Body()] = None) -> list[dict[str, Any]]:
        """Forget the calibration of one sensor, or of all (no body, or sensor_id null); it is found again."""
        hub = _hub(request)
        sensor_id = None if body is None else body.sensor_id
        if sensor_id is not None:
            _known_sensor(hub, sensor_id)
        hub.reset_calibration(sensor_id)
        return hub.calibration()

    @app.put("/api/calibration/{sensor_id}", response_model=CalibrationOut, tags=["calibration"],
             responses={404: {"description": "unknown sensor"}, 422: {"description": "not a rigid transform"}})
    async def calibration_set(request: Request, sensor_id: str, body: CalibrationSet) -> dict[str, Any]:
        """Set a sensor's world_from_sensor by hand."""
        hub = _hub(request)
        _known_sensor(hub, sensor_id)
        matrix = _rigid_transform(body.world_from_sensor)
        try:
            hub.set_calibration(sensor_id, matrix)
        except ValueError as exc:
            raise HTTPException(422, detail=str(exc)) from None
        return next(c for c in hub.calibration() if c["sensor_id"] == sensor_id)

    @app.put("/api/reference", response_model=Settings, tags=["calibration"],
             responses={422: {"description": "unknown sensor ids"}})
    async def reference(request: Request, body: ReferenceSet) -> dict[str, Any]:
        """The potential references: the sensors the calibration may take as its reference ([] for all)."""
        hub = _hub(request)
        unknown = sorted(set(body.sensor_ids) - set(hub.ingest.sensors))
        if unknown:
            raise HTTPException(422, detail=f"unknown sensor ids {unknown}; known: {sorted(hub.ingest.sensors)}")
        try:
            hub.set_potential_references(list(dict.fromkeys(body.sensor_ids)))  # each once, in the order given
        except ValueError as exc:
            raise HTTPException(422, detail=str(exc)) from None
        return hub.settings()

    @app.get("/api/config", response_model=Settings, tags=["config"])
    async def get_config(request: Request) -> dict[str, Any]:
        """The live fusion settings."""
        return _hub(request).settings()

    @app.put("/api/config", response_model=Settings, tags=["config"])
    async def put_config(request: Request, body: SettingsChange) -> dict[str, Any]:
        """Change merge mode, calibration method, output rate, smoothing or flip repair; omitted keys stay."""
        changes = body.model_dump(exclude_none=True)
        try:
            return _hub(request).configure(**changes)
        except ValueError as exc:
            raise HTTPException(422, detail=str(exc)) from None

    @app.post("/api/recordings", response_model=RecordingOut, tags=["recordings"],
              responses={409: {"description": "already recording / not recording"},
                         507: {"description": "the recordings folder is full or not writable"}})
    async def recordings_action(request: Request, body: RecordingAction) -> dict[str, Any]:
        """Start or stop the recording (raw sensor packets and fused output, MCAP)."""
        hub = _hub(request)
        try:
            if body.action == "start":
                return await hub.start_recording(body.name)
            if body.name is not None:
                raise HTTPException(422, detail="stop takes no name")
            return await hub.stop_recording()
        except RuntimeError as exc:
            raise HTTPException(409, detail=str(exc)) from None
        except FileExistsError:
            raise HTTPException(409, detail=f"recording {body.name!r} exists") from None
        except ValueError as exc:
            raise HTTPException(422, detail=str(exc)) from None
        except OSError as exc:  # the recordings folder is full or not writable
            raise HTTPException(507, detail=f"cannot record: {exc}") from None

    @app.get("/api/recordings", response_model=list[RecordingOut], tags=["recordings"])
    async def recordings(request: Request) -> list[dict[str, Any]]:
        """The recordings in the recordings directory."""
        return [r.as_dict() for r in _hub(request).recordings.list()]

    @app.get("/api/recordings/{recording_id}", tags=["recordings"],
             responses={200: {"content": {"application/octet-stream": {}}, "description": "the MCAP file"},
                        404: {"description": "no such recording"}})
    async def recording_download(request: Request, recording_id: str) -> FileResponse:
        """Download a recording (while it runs: what has been flushed so far)."""
        try:
            path = _hub(request).recordings.path(recording_id)
        except KeyError:
            raise HTTPException(404, detail=f"no recording {recording_id!r}") from None
        return FileResponse(path, media_type="application/octet-stream", filename=path.name)

    @app.api_route("/api/{rest:path}/", methods=["GET", "HEAD", "PUT", "POST", "DELETE"], include_in_schema=False)
    async def without_trailing_slash(request: Request, rest: str) -> RedirectResponse:
        """/api/sensors/ is /api/sensors (307: the method and body go along). Without this the viewer's files,
        mounted at /, answered every such path with a bare 404."""
        # From the path as sent (percent-escapes kept: a decoded %3F would become the query), every trailing / off.
        raw = request.scope.get("raw_path") or request.url.path.encode()
        target = raw.decode("latin-1").split("?", 1)[0].rstrip("/")
        query = f"?{request.url.query}" if request.url.query else ""
        return RedirectResponse(f"{target}{query}", status_code=307)

    if STATIC_DIR.is_dir():
        app.mount("/", StaticFiles(directory=STATIC_DIR, html=True), name="viewer")
    return app
