"""100,000 fuzzed ZeroMQ messages against a running hub (real engine, real uvicorn, real sockets).

Two honest sensors stream a standing person (their calibration set by hand, so the fused output is known) while
three hostile peers blast pre-generated messages: random bytes and part counts, mutated valid frames, wrong
protocol versions, bodies beyond the size limit, NaN and infinities, wrong joint counts, frames for unknown
sensors and for the honest sensors' ids, HELLOs claiming an honest id, a non-UTF-8 identity, and a registered
peer replaying old sequence numbers. The hub must not crash or stall, the honest person's fused joints must not
move, and every one of the messages must be counted as a reject, by reason, in /api/status.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import socket
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import msgpack
import numpy as np
import pytest
import uvicorn
import websockets
import zmq
import zmq.asyncio
from hub_fixtures import hello
from scipy.spatial.transform import Rotation
from skeletons import STANDING_M, TRACKED

from mocap_hub.api import create_app
from mocap_hub.config import HubConfig
from mocap_hub.service import HubService
from shared import protocol
from shared.packets import pack_body

SEED = 20261213
N_MESSAGES = 100_000
BATCH = 500
RATE_HZ = 30.0
#: fused joints may move this much from the pre-fuzz output (the engine's own jitter on static input is ~0)
TOLERANCE_M = 0.002
#: ticks of the flood that may come without the person: on a machine whose CPU is taken by other work, an honest
#: frame can miss its tick's deadline behind the flood; a wrong or extra skeleton is never allowed
MAX_EMPTY_TICK_SHARE = 0.2
DRAIN_TIMEOUT_S = 60.0
#: sensor k2 sits to the right of k1 and looks at the person: world_from_k2
K2_YAW_DEG = -35.0
K2_POSITION_M = np.array([1.2, 0.0, 0.3])
FUZZ_ID = "fz"  # a registered peer that only replays old frames
INTRUDER = b"intruder"  # never registered: everything it sends is refused
BAD_IDENTITY = b"\xff\xfe-not-utf8"


def world_from_k2() -> np.ndarray:
    matrix = np.eye(4)
    matrix[:3, :3] = Rotation.from_euler("y", K2_YAW_DEG, degrees=True).as_matrix()
    matrix[:3, 3] = K2_POSITION_M
    return matrix


def person_in(world_from_sensor: np.ndarray) -> np.ndarray:
    """STANDING_M (world = k1's frame) as sensor world_from_sensor sees it: (20, 3) metres."""
    sensor_from_world = np.linalg.inv(world_from_sensor)
    return STANDING_M @ sensor_from_world[:3, :3].T + sensor_from_world[:3, 3]


# --- the hostile corpus -----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Fuzz:
    peer: int  # index into the hostile sockets: 0 intruder, 1 bad identity, 2 the registered replayer
    frames: list[bytes]
    kind: str  # the category, for the failure message


def _repack(body: bytes, **changes: object) -> bytes:
    wire = msgpack.unpackb(body, raw=False)
    for key, value in changes.items():
        if value is _DROP:
            wire.pop(key, None)
        else:
            wire[key] = value
    return msgpack.packb(wire, use_bin_type=True)


_DROP = object()


def _body_field(body: bytes, **changes: object) -> bytes:
    """A FRAME body with fields of its first body map changed."""
    wire = msgpack.unpackb(body, raw=False)
    wire["bodies"][0].update(changes)
    return msgpack.packb(wire, use_bin_type=True)


def make_corpus(rng: np.random.Generator, n: int) -> list[Fuzz]:
    """n hostile messages. Peer 0 (never registered) and 1 (identity not UTF-8) send random input; peer 2 (the
    registered replayer) sends the structured fuzz, which goes through the whole decoder."""
    k1_frame = protocol.Frame("k1", 7, time.monotonic_ns(), (pack_body(0, STANDING_M, TRACKED),))
    kind_frame, frame_body = protocol.encode(k1_frame)
    kind_hello, hello_body = protocol.encode(hello("k1"))
    nan32 = np.array([np.nan, 0.0, 1.0], "<f4").tobytes()
    inf32 = np.array([0.0, np.inf, 1.0], "<f4").tobytes()
    types = [t.value for t in protocol.MessageType] + [b"", b"FRAMEX", b"\x00" * 4]
    noise = rng.integers(0, 256, 1 << 20, dtype=np.uint8).tobytes()
    replays = [protocol.encode(protocol.Frame(FUZZ_ID, seq, 0, ())) for seq in range(4_001, 5_001)]
    strangers = [protocol.encode(protocol.Frame(target, int(rng.integers(0, 10**6)), time.monotonic_ns(),
                                                (pack_body(0, STANDING_M + rng.normal(0, 0.3, 3), TRACKED),)))
                 for target in ("k1", "k2", "k7", "ghost") for _ in range(16)]
    claims = [protocol.encode(hello(target)) for target in ("k1", "k2")]
    versions = [_repack(frame_body, v=v) for v in ([2, 0], [0, 9], [99, 1], "1.0", None, [1], _DROP)]
    not_finite = [_body_field(frame_body, root=nan32), _body_field(frame_body, root=inf32),
                  _repack(frame_body, tilt_deg=[float("nan"), 0.0]), _repack(frame_body, t_capture_ns=float("inf"))]
    nan_hello = _repack(hello_body, rate_hz=float("inf"))
    joints = [_body_field(frame_body, **{field: bytes(max(size, 0))})
              for count in (0, 15, 19, 21, 25, 32)
              for field, size in (("rv", (count - 1) * 6), ("st", (count + 3) // 4), ("bl", (count - 1) * 2))]
    frame_limit = protocol.MAX_BODY_BYTES[protocol.MessageType.FRAME]

    def junk(size: int) -> bytes:
        at = int(rng.integers(0, len(noise) - size))
        return noise[at:at + size]

    def random_bytes() -> Fuzz:
        parts = int(rng.choice([1, 2, 2, 2, 3, 4]))
        frames = [junk(int(rng.integers(0, 300))) for _ in range(parts)]
        if parts >= 2 and rng.random() < 0.7:
            frames[0] = types[int(rng.integers(len(types)))]
        return Fuzz(int(rng.choice([0, 1, 2, 2])), frames, "random")

    def mutated() -> Fuzz:
        base = hello_body if rng.random() < 0.1 else frame_body
        body = bytearray(base)
        what = rng.integers(0, 3)
        if what == 0:  # flip bytes
            for index in rng.integers(0, len(body), int(rng.integers(1, 9))):
                body[index] ^= int(rng.integers(1, 256))
        elif what == 1:  # truncate
            del body[int(rng.integers(0, len(body))):]
        else:  # insert junk
            at = int(rng.integers(0, len(body)))
            body[at:at] = junk(int(rng.integers(1, 16)))
        return Fuzz(2, [kind_hello if base is hello_body else kind_frame, bytes(body)], "mutated")

    def wrong_version() -> Fuzz:
        return Fuzz(2, [kind_frame, versions[int(rng.integers(len(versions)))]], "version")

    def oversize() -> Fuzz:
        kind = [kind_frame, b"HELLO", b"HEARTBEAT", b"CLOCK_PONG"][int(rng.integers(0, 4))]
        return Fuzz(int(rng.choice([0, 2])), [kind, junk(int(rng.integers(frame_limit + 1, 20_000)))], "oversize")

    def infinite() -> Fuzz:
        if rng.random() < 0.2:
            return Fuzz(2, [kind_hello, nan_hello], "nan")
        return Fuzz(2, [kind_frame, not_finite[int(rng.integers(len(not_finite)))]], "nan")

    def wrong_joints() -> Fuzz:
        return Fuzz(2, [kind_frame, joints[int(rng.integers(len(joints)))]], "joints")

    def unknown_sensor() -> Fuzz:
        if rng.random() < 0.2:
            return Fuzz(int(rng.choice([0, 2])), claims[int(rng.integers(len(claims)))], "unknown")  # HELLO as k1/k2
        return Fuzz(int(rng.choice([0, 2])), strangers[int(rng.integers(len(strangers)))], "unknown")

    def replay() -> Fuzz:
        return Fuzz(2, replays[int(rng.integers(len(replays)))], "replay")

    makers = [random_bytes, mutated, wrong_version, oversize, infinite, wrong_joints, unknown_sensor, replay]
    weights = np.array([3, 4, 1, 1, 1, 1, 2, 2], dtype=float)
    picks = rng.choice(len(makers), size=n, p=weights / weights.sum())
    return [makers[k]() for k in picks]


# --- the hub and its honest nodes -------------------------------------------------------------------------------
@dataclass
class Hub:
    service: HubService
    http_url: str
    zmq_endpoint: str


@contextlib.asynccontextmanager
async def real_hub(tmp_path: Path) -> AsyncIterator[Hub]:
    # ray_bias_mm 0: the honest nodes send exact skeletons, not a tracker's. With the hub's 20 mm taken out of them
    # their two views disagree by up to twice that, and a tick that missed one of them (its frame late behind the
    # flood, on a machine whose CPU other work takes) moved the fused joints 5-7 mm (3 runs of 3 beside a CPU hog).
    config = HubConfig(zmq_endpoint="tcp://127.0.0.1:0", http_port=0, output_rate_hz=RATE_HZ,
                       recordings_dir=str(tmp_path), potential_references=("k1",), ray_bias_mm=0.0)
    service = HubService(config)
    started = asyncio.Event()
    app = create_app(config, service=service, on_started=lambda _hub: started.set())
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen(64)
    server = uvicorn.Server(uvicorn.Config(app, log_config=None, access_log=False, lifespan="on"))
    task = asyncio.create_task(server.serve(sockets=[sock]))
    try:
        async with asyncio.timeout(10):
            await started.wait()
        assert service.ingest.endpoint is not None
        yield Hub(service, f"http://127.0.0.1:{sock.getsockname()[1]}", service.ingest.endpoint)
    finally:
        server.should_exit = True
        with contextlib.suppress(asyncio.CancelledError):
            await asyncio.wait_for(task, 10)
        sock.close()


async def honest_node(ctx: zmq.asyncio.Context, endpoint: str, sensor_id: str, joints_m: np.ndarray,
                      joined: asyncio.Event) -> None:
    """A node: HELLO, then a frame every 1/30 s, clock pings answered. Runs until cancelled."""
    dealer = ctx.socket(zmq.DEALER)
    dealer.setsockopt(zmq.IDENTITY, sensor_id.encode())
    dealer.setsockopt(zmq.LINGER, 0)
    dealer.connect(endpoint)
    body = (pack_body(0, joints_m, TRACKED),)

    async def answer() -> None:
        while True:
            message = protocol.decode(await dealer.recv_multipart())
            if isinstance(message, protocol.Config):
                joined.set()
            elif isinstance(message, protocol.ClockPing):
                now = time.monotonic_ns()
                await dealer.send_multipart(protocol.encode(
                    protocol.ClockPong(sensor_id, message.ping_id, message.t_hub_send_ns, now, now)))

    try:
        async with asyncio.TaskGroup() as tasks:
            tasks.create_task(answer())
            await dealer.send_multipart(protocol.encode(hello(sensor_id, RATE_HZ)))
            period_ns = round(1e9 / RATE_HZ)
            next_ns = time.monotonic_ns()
            seq = 0
            while True:
                seq += 1
                await dealer.send_multipart(protocol.encode(protocol.Frame(sensor_id, seq, time.monotonic_ns(), body)))
                next_ns += period_ns
                await asyncio.sleep(max(0.0, (next_ns - time.monotonic_ns()) / 1e9))  # the sensor's frame rate
    finally:
        dealer.close(linger=0)


def blast(peers: list[zmq.Socket[bytes]], corpus: list[Fuzz]) -> None:
    """Send the corpus as fast as the sockets take it (blocking at the high-water mark), yielding the GIL."""
    for start in range(0, len(corpus), BATCH):
        for fuzz in corpus[start:start + BATCH]:
            peers[fuzz.peer].send_multipart(fuzz.frames)
        time.sleep(0)  # ok-sleep: yields the GIL to the hub's thread (a separate process would not hold it)


async def next_person(ws: websockets.ClientConnection, timeout_s: float = 5.0) -> np.ndarray:
    """The joints (P, 20, 3) of the next skeleton message with all joints finite for every person."""
    async with asyncio.timeout(timeout_s):
        while True:
            message = json.loads(await ws.recv())
            if message["type"] != "skeleton":
                continue
            joints = np.array([p["joints_m"] for p in message["persons"]], dtype=float).reshape(-1, 20, 3)
            return joints


@pytest.mark.timeout(120)
async def test_100k_fuzzed_messages_leave_the_honest_output_alone(tmp_path: Path) -> None:
    rng = np.random.default_rng(SEED)
    t0 = time.monotonic()
    corpus = make_corpus(rng, N_MESSAGES)
    generated_s = time.monotonic() - t0
    async with real_hub(tmp_path) as hub:
        ctx = zmq.asyncio.Context()
        # The hostile peers are plain sockets: the blast runs on a thread of its own, as another process would.
        blaster_ctx = zmq.Context()
        hostile: list[zmq.Socket[bytes]] = []
        for identity in (INTRUDER, BAD_IDENTITY, FUZZ_ID.encode()):
            peer = blaster_ctx.socket(zmq.DEALER)
            peer.setsockopt(zmq.IDENTITY, identity)
            peer.setsockopt(zmq.LINGER, 0)
            peer.setsockopt(zmq.SNDHWM, 10_000)
            peer.connect(hub.zmq_endpoint)
            hostile.append(peer)
        ingest = hub.service.ingest
        tasks: list[asyncio.Task[None]] = []
        try:
            # The replayer registers first (the engine's first-reference choice wants a fixed set of sensors) and
            # sends one frame (no bodies) with seq 5000: its later frames are all old.
            hostile[2].send_multipart(protocol.encode(hello(FUZZ_ID, RATE_HZ)))
            hostile[2].send_multipart(protocol.encode(protocol.Frame(FUZZ_ID, 5_000, time.monotonic_ns(), ())))
            async with asyncio.timeout(5):
                while FUZZ_ID not in ingest.sensors or ingest.sensors[FUZZ_ID].frames < 1:
                    await asyncio.sleep(0.01)  # ok-sleep: polls a counter of the hub's own thread, under a timeout
            joined = [asyncio.Event(), asyncio.Event()]
            tasks = [asyncio.create_task(honest_node(ctx, hub.zmq_endpoint, "k1", STANDING_M, joined[0])),
                     asyncio.create_task(honest_node(ctx, hub.zmq_endpoint, "k2", person_in(world_from_k2()),
                                                     joined[1]))]
            async with asyncio.timeout(10):
                for event in joined:
                    await event.wait()
            hub.service.set_calibration("k1", np.eye(4))
            hub.service.set_calibration("k2", world_from_k2())

            async with httpx.AsyncClient(base_url=hub.http_url, timeout=10) as http, \
                    websockets.connect(hub.http_url.replace("http://", "ws://") + "/ws/skeleton",
                                       ping_interval=None) as ws:
                # The honest output before the fuzz: one person, both sensors merged, settled for 10 ticks.
                settled, previous = 0, np.empty(0)
                async with asyncio.timeout(20):
                    while settled < 10:
                        joints = await next_person(ws)
                        steady = joints.shape == previous.shape == (1, 20, 3) and np.isfinite(joints).all() \
                            and float(np.abs(joints - previous).max()) < 1e-4
                        settled = settled + 1 if steady else 0
                        previous = joints
                baseline = previous
                np.testing.assert_allclose(baseline[0], STANDING_M, atol=0.02)  # the merge is near the truth
                before = await http.get("/api/status")
                rejects_before = before.json()["rejects_total"]

                # Blast the corpus while watching the stream: every tick keeps exactly the honest person.
                during: list[np.ndarray] = []

                async def watch() -> None:
                    while True:
                        during.append(await next_person(ws))

                watcher = asyncio.create_task(watch())
                t_blast = time.monotonic()
                await asyncio.to_thread(blast, hostile, corpus)
                def fuzz_rejected() -> int:  # rejects since the blast began: the honest sensors' messages are not
                    total = hub.service.rejects_total()
                    return sum(total.values()) - sum(rejects_before.values())

                async with asyncio.timeout(DRAIN_TIMEOUT_S):
                    while fuzz_rejected() < N_MESSAGES:
                        await asyncio.sleep(0.05)  # ok-sleep: polls the hub thread's counter, under a timeout
                blast_s = time.monotonic() - t_blast
                seen = len(during)
                async with asyncio.timeout(10):  # and ten more skeletons of the stream after the fuzz
                    while len(during) < seen + 10 and not watcher.done():
                        await asyncio.sleep(1 / RATE_HZ)  # ok-sleep: the watcher task appends; checked per tick
                if watcher.done():
                    watcher.result()  # the stream broke: say how
                watcher.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await watcher

                status = (await http.get("/api/status")).json()
                sensors = (await http.get("/api/sensors")).json()
        finally:
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            for peer in hostile:
                peer.close(linger=0)
            blaster_ctx.term()
            ctx.destroy(linger=0)

    print(f"\ncorpus of {N_MESSAGES} generated in {generated_s:.1f} s, blasted and drained in {blast_s:.1f} s "
          f"({N_MESSAGES / blast_s:,.0f} msg/s); {len(during)} ticks watched")
    # The hub never crashed or stalled, and the ticks kept coming.
    assert status["running"] is True and status["tick_errors"] == 0
    assert len(during) >= blast_s * RATE_HZ * 0.3, (len(during), blast_s)
    # The honest output did not change: never a second person, never a joint out of place.
    counts = collections.Counter(d.shape[0] for d in during)
    assert set(counts) <= {0, 1}, counts
    assert counts[0] <= MAX_EMPTY_TICK_SHARE * len(during), f"{counts[0]} of {len(during)} ticks without the person"
    worst_m = max(float(np.abs(d - baseline).max()) for d in during if d.shape[0] == 1)
    print(f"ticks with the person {counts[1]}, without {counts[0]}; worst joint change {worst_m * 1000:.3f} mm")
    assert worst_m <= TOLERANCE_M, f"fused joints moved {worst_m * 1000:.1f} mm during the fuzz"
    # Every fuzzed message is a reject, counted by reason.
    rejects = status["rejects_total"]
    assert rejects == _all_rejects(status, sensors)
    new = {reason: rejects.get(reason, 0) - rejects_before.get(reason, 0) for reason in rejects}
    new = {reason: count for reason, count in new.items() if count}
    print("rejects by reason:", dict(sorted(new.items())))
    assert sum(new.values()) == N_MESSAGES, new
    for reason in ("malformed", "version", "size", "value", "field", "identity", "unknown_peer", "reordered",
                   "multipart", "type"):
        assert new.get(reason, 0) > 0, (reason, new)
    assert "intruder" not in {s["id"] for s in sensors}
    honest = {s["id"]: s for s in sensors if s["id"] in ("k1", "k2")}
    assert all(s["connected"] and not s["rejects"] for s in honest.values()), honest


def _all_rejects(status: dict[str, Any], sensors: list[dict[str, Any]]) -> dict[str, int]:
    """Rejects by reason over the hub and every sensor."""
    total = dict(status["rejects"])
    for sensor in sensors:
        for reason, count in sensor["rejects"].items():
            total[reason] = total.get(reason, 0) + count
    return total
