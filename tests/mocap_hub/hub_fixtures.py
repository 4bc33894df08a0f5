"""Test helpers for the hub's I/O tests: protocol messages of a standing skeleton, a running hub (the real app,
the real FusionEngine, under a real uvicorn) on random ports, and a scripted node speaking the node protocol over
a real ZeroMQ DEALER socket."""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import uvicorn
import zmq
import zmq.asyncio
from skeletons import STANDING_M, TRACKED

from mocap_hub.api import create_app
from mocap_hub.cli import listening_socket
from mocap_hub.config import HubConfig
from mocap_hub.engine import FusionEngine
from mocap_hub.service import HubService
from shared import protocol
from shared.packets import pack_body

__all__ = ["STANDING_M", "TRACKED", "RunningHub", "ScriptedNode", "TickWatcher", "frame", "hello", "running_hub",
           "until"]

#: the output ticks a single sensor's bodies take to make it the reference (and so bring out fused persons):
#: the engine watches 15 ticks of bodies first; the rest covers the render delay
TICKS_TO_FIRST_PERSON = 20


def hello(sensor_id: str, rate_hz: float = 30.0) -> protocol.Hello:
    return protocol.Hello(node_id=f"node-{sensor_id}", sensor_id=sensor_id, sensor_model="simulated",
                          topology="uniform", software_version="test", rate_hz=rate_hz)


def frame(sensor_id: str, seq: int, t_capture_ns: int, shift_m: float = 0.0, bodies: int = 1) -> protocol.Frame:
    """A frame of `bodies` standing persons facing the sensor, body b at x = shift_m + 0.6 b."""
    joints = STANDING_M + np.array([shift_m, 0.0, 0.0])
    packets = tuple(pack_body(b, joints + np.array([0.6 * b, 0.0, 0.0]), TRACKED) for b in range(bodies))
    return protocol.Frame(sensor_id=sensor_id, seq=seq, t_capture_ns=t_capture_ns, bodies=packets)


async def until(condition: Callable[[], bool], changed: asyncio.Event, timeout_s: float = 5.0) -> None:
    """Wait until condition() holds, re-checking whenever `changed` is set; TimeoutError after timeout_s."""
    async with asyncio.timeout(timeout_s):
        while not condition():
            changed.clear()
            await changed.wait()


class TickWatcher:
    """An output sink (mocap_hub.service.OutputSink) that sets `ticked` on every tick, so tests wait for the
    hub's state to change tick by tick instead of for a stretch of time."""

    name = "tick-watcher"

    def __init__(self) -> None:
        self.ticked = asyncio.Event()
        self.ticks = 0

    async def start(self) -> None:
        pass

    def publish(self, tick: Any, seq: int) -> None:
        self.ticks += 1
        self.ticked.set()

    async def stop(self) -> None:
        pass


# --- a running hub ----------------------------------------------------------------------------------------------
@dataclass
class RunningHub:
    service: HubService
    http_url: str
    ws_url: str
    zmq_endpoint: str
    engine: FusionEngine
    #: set on every output tick
    ticked: asyncio.Event

    async def until(self, condition: Callable[[], bool], timeout_s: float = 5.0) -> None:
        """Wait until condition() holds, checked once per output tick."""
        await until(condition, self.ticked, timeout_s)

    def frames(self) -> int:
        """Frames the engine has taken."""
        return int(self.engine.stats()["frames"])


@contextlib.asynccontextmanager
async def running_hub(tmp_path: Any, send_buffer_bytes: int | None = None,
                      **settings: Any) -> AsyncIterator[RunningHub]:
    """The real app and engine under a real uvicorn on a free port, ZeroMQ on a free port.

    send_buffer_bytes: SO_SNDBUF of the listening socket, which accepted connections inherit (small: a client
    that stops reading pushes back at once). settings: HubConfig fields.
    """
    # The scripted nodes send exact joints, not a tracker's (no bias to correct) unless the test says otherwise.
    settings.setdefault("ray_bias_mm", 0.0)
    config = HubConfig(zmq_endpoint="tcp://127.0.0.1:0", http_port=0, recordings_dir=str(tmp_path / "recordings"),
                       **settings)
    service = HubService(config)
    assert isinstance(service.engine, FusionEngine)
    watcher = TickWatcher()
    service.add_sink(watcher)
    started = asyncio.Event()
    app = create_app(config, service=service, on_started=lambda _hub: started.set())
    sock = listening_socket("127.0.0.1", 0, send_buffer_bytes)  # as `mocap-hub serve` listens
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, log_config=None, access_log=False, lifespan="on",
                                           ws_per_message_deflate=config.ws_compression))
    task = asyncio.create_task(server.serve(sockets=[sock]))
    try:
        # The socket already listens, so once the lifespan has started the hub, connections are served.
        done, _ = await asyncio.wait([task, asyncio.create_task(started.wait())], timeout=10,
                                     return_when=asyncio.FIRST_COMPLETED)
        if task in done:
            task.result()
        assert started.is_set(), "the hub did not start within 10 s"
        assert service.ingest.endpoint is not None
        yield RunningHub(service, f"http://127.0.0.1:{port}", f"ws://127.0.0.1:{port}", service.ingest.endpoint,
                         service.engine, watcher.ticked)
    finally:
        server.should_exit = True
        with contextlib.suppress(asyncio.CancelledError):
            await asyncio.wait_for(task, 10)
        sock.close()


# --- a scripted node ----------------------------------------------------------------------------------------------
class ScriptedNode:
    """A DEALER socket speaking the node side of the protocol, for driving the hub in tests: the real wire format
    over real ZeroMQ, with the standing skeleton in place of a sensor."""

    def __init__(self, ctx: zmq.asyncio.Context, endpoint: str, sensor_id: str) -> None:
        self.sensor_id = sensor_id
        self.socket = ctx.socket(zmq.DEALER)
        self.socket.setsockopt(zmq.IDENTITY, sensor_id.encode())
        self.socket.setsockopt(zmq.LINGER, 0)
        self.socket.connect(endpoint)
        self.seq = 0

    async def send(self, message: protocol.Message) -> None:
        await self.socket.send_multipart(protocol.encode(message))

    async def send_raw(self, frames: list[bytes]) -> None:
        await self.socket.send_multipart(frames)

    async def recv(self, timeout_s: float = 5.0) -> protocol.Message:
        async with asyncio.timeout(timeout_s):
            return protocol.decode(await self.socket.recv_multipart())

    async def recv_until(self, kind: type, timeout_s: float = 5.0) -> Any:
        """The next message of type `kind`, answering clock pings on the way (as a node does)."""
        async with asyncio.timeout(timeout_s):
            while True:
                message = protocol.decode(await self.socket.recv_multipart())
                if isinstance(message, kind):
                    return message
                if isinstance(message, protocol.ClockPing):
                    await self.pong(message)

    async def pong(self, ping: protocol.ClockPing) -> None:
        now = time.monotonic_ns()
        await self.send(protocol.ClockPong(self.sensor_id, ping.ping_id, ping.t_hub_send_ns, now, now))

    async def join(self) -> protocol.Config:
        await self.send(hello(self.sensor_id))
        config: protocol.Config = await self.recv_until(protocol.Config)
        return config

    async def send_frame(self, shift_m: float = 0.0, bodies: int = 1) -> None:
        self.seq += 1
        await self.send(frame(self.sensor_id, self.seq, time.monotonic_ns(), shift_m, bodies))

    @contextlib.asynccontextmanager
    async def streaming(self, bodies: int = 1, rate_hz: float = 30.0) -> AsyncIterator[None]:
        """Send frames at rate_hz (capture stamped now, as a sensor does) until the block ends."""

        async def stream() -> None:
            while True:
                await self.send_frame(bodies=bodies)
                await asyncio.sleep(1.0 / rate_hz)  # the sensor's frame period: pacing, not waiting for a result

        task = asyncio.create_task(stream())
        try:
            yield
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task

    def close(self) -> None:
        self.socket.close(linger=0)
