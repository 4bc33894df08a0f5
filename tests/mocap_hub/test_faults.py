"""Faults (issue 5): nodes killed, stopped and restarted, the hub killed and restarted, a node clock jumping by
10 s, the disk filling during a recording, and damaged recordings and import files.

The process tests run a real hub and real node processes (simulated arc3, ideal preset) on loopback; every wait is
for a state the API or the stream reports, paced by the stream's ticks, under a timeout. The clock jump runs
in-process with the real engine, so the node's clock can be moved.
"""

from __future__ import annotations

import asyncio
import contextlib
import gzip
import json
import os
import resource
import signal
import sys
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import websockets
import zmq
import zmq.asyncio
from hub_fixtures import hello
from skeletons import STANDING_M, TRACKED
from test_fuzz_ingest import real_hub

from mocap_hub.cli import READY_PREFIX
from mocap_hub.recording import RecordingReader
from mocap_node.sim import load_rig
from shared import protocol
from shared.errors import CorruptLineError
from shared.packets import pack_body
from shared.readers.jsonl import FrameRecord, read_jsonl

SEED = 5
RATE_HZ = 30.0
LOCK_TIMEOUT_S = 40.0
SILENT_S = 5.0
CLOCK_JUMP_NS = 10_000_000_000
#: the walking person of the clock test moves along x at this speed, so a frame placed 10 s off is 1 m off
WALK_M_PER_S = 0.1
#: how far the fused person may trail the truth (render delay and alignment, well under a second of walking)
WALK_TOLERANCE_M = 0.1


# --- processes ------------------------------------------------------------------------------------------------
async def _spawn(args: list[str], log_path: Path, *, stdout: int | None = None,
                 preexec: Callable[[], None] | None = None) -> asyncio.subprocess.Process:
    with open(log_path, "ab") as log:  # the child keeps its own descriptor
        return await asyncio.create_subprocess_exec(
            sys.executable, *args, stdout=stdout if stdout is not None else log, stderr=log, preexec_fn=preexec,
            env={**os.environ, "PYTHONUNBUFFERED": "1"})


async def _reap(process: asyncio.subprocess.Process) -> None:
    if process.returncode is None:
        with contextlib.suppress(ProcessLookupError):
            os.kill(process.pid, signal.SIGCONT)
            process.kill()
    with contextlib.suppress(TimeoutError):
        await asyncio.wait_for(process.wait(), 10)


async def start_hub(tmp_path: Path, zmq_endpoint: str, *extra: str,
                    preexec: Callable[[], None] | None = None) -> tuple[asyncio.subprocess.Process, str, str]:
    """A hub process; (process, http url, zmq endpoint) once it says it listens."""
    hub = await _spawn(["-m", "mocap_hub", "serve", "--zmq-endpoint", zmq_endpoint, "--http-port", "0",
                        "--output-rate", str(RATE_HZ), "--recordings-dir", str(tmp_path / "rec"),
                        "--calibration-path", str(tmp_path / "calibration.json"), "--log-level", "info", *extra],
                       tmp_path / "hub.log", stdout=asyncio.subprocess.PIPE, preexec=preexec)
    assert hub.stdout is not None
    line = (await asyncio.wait_for(hub.stdout.readline(), 30)).decode()
    assert line.startswith(READY_PREFIX), (line, (tmp_path / "hub.log").read_text()[-3000:])
    fields = dict(part.split("=", 1) for part in line.split()[2:])
    return hub, fields["http"], fields["zmq"]


async def start_node(tmp_path: Path, n: int, zmq_endpoint: str) -> asyncio.subprocess.Process:
    source = f"sim:arc3/{n}?preset=ideal&seed={SEED}&scenario=turntable"
    return await _spawn(["-m", "mocap_node", "run", "--source", source, "--hub", zmq_endpoint,
                         "--log-level", "warning"], tmp_path / f"node{n}.log")


class Watch:
    """The hub seen from outside: its stream (which paces the checks) and its REST API."""

    def __init__(self, http: httpx.AsyncClient, ws: Any) -> None:
        self.http, self.ws = http, ws

    async def tick(self, timeout_s: float = 10.0) -> dict[str, Any]:
        async with asyncio.timeout(timeout_s):
            while True:
                message = json.loads(await self.ws.recv())
                if message["type"] == "skeleton":
                    return message

    async def until(self, what: str, condition: Callable[[], Any], timeout_s: float) -> Any:
        """Check condition() (awaitable) once per tick until it returns something true."""
        deadline = time.monotonic() + timeout_s
        while True:
            result = await condition()
            if result:
                return result
            if time.monotonic() > deadline:
                status = (await self.http.get("/api/status")).json()
                sensors = (await self.http.get("/api/sensors")).json()
                pytest.fail(f"{what}: not after {timeout_s} s; sensors "
                            f"{[(s['id'], s['state'], (s['calibration'] or {}).get('state')) for s in sensors]}; "
                            f"status {status}")
            await self.tick()

    async def sensors(self) -> dict[str, dict[str, Any]]:
        return {s["id"]: s for s in (await self.http.get("/api/sensors")).json()}


@contextlib.asynccontextmanager
async def watching(http_url: str) -> AsyncIterator[Watch]:
    async with httpx.AsyncClient(base_url=http_url, timeout=10) as http, \
            websockets.connect(http_url.replace("http://", "ws://") + "/ws/skeleton", ping_interval=None) as ws:
        yield Watch(http, ws)


def _all(sensors: dict[str, dict[str, Any]], n: int, state: str, calibration: str | None = None) -> bool:
    return len(sensors) == n and all(
        s["state"] == state and (calibration is None or (s["calibration"] or {}).get("state") == calibration)
        for s in sensors.values())


@pytest.mark.slow
@pytest.mark.timeout(240)
async def test_nodes_and_the_hub_killed_stopped_and_restarted(tmp_path: Path) -> None:
    processes: list[asyncio.subprocess.Process] = []
    try:
        hub, http_url, zmq_endpoint = await start_hub(tmp_path, "tcp://127.0.0.1:0", "--record-on-start")
        processes.append(hub)
        nodes = {n: await start_node(tmp_path, n, zmq_endpoint) for n in (1, 2, 3)}
        processes.extend(nodes.values())
        async with watching(http_url) as watch:
            await watch.until("three locked sensors", lambda: _locked(watch, 3), LOCK_TIMEOUT_S)
            ids = list(load_rig("arc3").sensor_ids)  # node n streams the rig's n-th sensor
            assert sorted(await watch.sensors()) == sorted(ids)

            # A node silent for 5 s (SIGSTOP): lost, then back and calibrated again after SIGCONT.
            silent = ids[2]
            os.kill(nodes[3].pid, signal.SIGSTOP)
            stopped_at = time.monotonic()
            await watch.until("the stopped node lost", lambda: _state(watch, silent, "lost"), 5)
            # The other two sensors keep the person. (A tick whose frames all came later than its deadline, the
            # hub starved of CPU on a loaded machine, has nobody in it: late frames are counted, not waited for.)
            with_person = ticks = 0
            while time.monotonic() - stopped_at < SILENT_S:
                frame = await watch.tick()
                ticks += 1
                with_person += bool(frame["persons"])
            assert with_person >= 0.9 * ticks, f"the person in {with_person} of {ticks} ticks"
            os.kill(nodes[3].pid, signal.SIGCONT)
            await watch.until("the resumed node connected and locked",
                              lambda: _state(watch, silent, "connected", "locked"), 20)

            # kill -9 a node mid-stream and start it again: it rejoins and its calibration locks again.
            victim = ids[1]
            nodes[2].kill()
            await nodes[2].wait()
            await watch.until("the killed node lost", lambda: _state(watch, victim, "lost"), 5)
            nodes[2] = await start_node(tmp_path, 2, zmq_endpoint)
            processes.append(nodes[2])
            await watch.until("the restarted node connected and locked",
                              lambda: _state(watch, victim, "connected", "locked"), 30)
            recording = (await watch.http.get("/api/status")).json()["recording"]
            assert recording is not None
            calibration_file = tmp_path / "calibration.json"
            await watch.until("the calibration saved", lambda: _true(calibration_file.is_file()), 10)
            before_kill = {c["sensor_id"]: c for c in (await watch.http.get("/api/calibration")).json()}

        # kill -9 the hub: the recording is readable up to its last chunk; a new hub on the same port gets the
        # nodes back by themselves, with the calibration from disk.
        hub.kill()
        await hub.wait()
        reader = RecordingReader(tmp_path / "rec" / f"{recording}.mcap")
        messages = list(reader.messages())
        assert reader.truncated is not None, "a killed hub cannot have finished its recording"
        kinds = {m.kind for m in messages}
        assert {"packet", "fused", "event"} <= kinds, kinds
        fused = [m.json() for m in messages if m.kind == "fused"]
        assert len(fused) > RATE_HZ * 5 and fused[-1]["persons"], len(fused)

        hub, http_url, endpoint_again = await start_hub(tmp_path, zmq_endpoint)
        processes.append(hub)
        assert endpoint_again == zmq_endpoint
        async with watching(http_url) as watch:
            loaded = {c["sensor_id"]: c for c in (await watch.http.get("/api/calibration")).json()}
            assert sorted(loaded) == ids, loaded
            for sensor_id, calibration in loaded.items():  # from the file, before any new frame could lock it
                assert calibration["state"] != "uncalibrated", calibration
                moved_m = np.subtract(np.array(calibration["world_from_sensor"], dtype=float)[:3, 3],
                                      np.array(before_kill[sensor_id]["world_from_sensor"], dtype=float)[:3, 3])
                assert np.linalg.norm(moved_m) < 0.05, (sensor_id, calibration, before_kill[sensor_id])
            await watch.until("the nodes back at the new hub, locked",
                              lambda: _locked(watch, 3), 30)
            async def fused_person() -> Any:
                return (await watch.tick())["persons"]

            await watch.until("a fused person from the new hub", fused_person, 10)
            assert all(n.returncode is None for n in nodes.values()), "the nodes were not restarted"
    finally:
        for process in processes:
            await _reap(process)


async def _locked(watch: Watch, n: int) -> bool:
    return _all(await watch.sensors(), n, "connected", "locked")


async def _state(watch: Watch, sensor_id: str, state: str, calibration: str | None = None) -> bool:
    sensor = (await watch.sensors()).get(sensor_id)
    return sensor is not None and sensor["state"] == state and (
        calibration is None or (sensor["calibration"] or {}).get("state") == calibration)


async def _true(value: bool) -> bool:
    return value


# --- the disk fills during a recording -----------------------------------------------------------------------------
FILE_LIMIT_BYTES = 256 * 1024


def _limit_file_size() -> None:
    # A file-size limit on the hub process stands in for a full disk: a write past it fails with EFBIG (Python
    # ignores SIGXFSZ), which the recorder sees exactly as it would see ENOSPC. A real small filesystem needs
    # root here; this needs nothing and hits the same code path.
    resource.setrlimit(resource.RLIMIT_FSIZE, (FILE_LIMIT_BYTES, FILE_LIMIT_BYTES))


@pytest.mark.slow
@pytest.mark.timeout(120)
async def test_the_disk_fills_during_a_recording(tmp_path: Path) -> None:
    processes: list[asyncio.subprocess.Process] = []
    try:
        hub, http_url, zmq_endpoint = await start_hub(tmp_path, "tcp://127.0.0.1:0", preexec=_limit_file_size)
        processes.append(hub)
        nodes = [await start_node(tmp_path, n, zmq_endpoint) for n in (1, 2, 3)]
        processes.extend(nodes)
        async with watching(http_url) as watch:
            await watch.until("three connected sensors", lambda: _connected(watch, 3), LOCK_TIMEOUT_S)
            started = await watch.http.post("/api/recordings", json={"action": "start", "name": "full"})
            assert started.status_code == 200, started.text

            async def failed() -> Any:
                return (await watch.http.get("/api/status")).json()["recording_error"]

            error = await watch.until("the recording stopped on the full disk", failed, 60)
            assert error["id"] == "full" and "File too large" in error["error"], error
            status = (await watch.http.get("/api/status")).json()
            assert status["recording"] is None and status["running"]
            # Fusion and streaming go on.
            before = (await watch.tick())["seq"]
            after = [await watch.tick() for _ in range(30)]
            assert after[-1]["seq"] - before >= 30 and all(m["persons"] for m in after[-10:])
            listed = {r["id"]: r for r in (await watch.http.get("/api/recordings")).json()}
            assert listed["full"]["state"] == "finished"
        log = (tmp_path / "hub.log").read_text()
        assert "recording full stopped" in log and "File too large" in log, log[-2000:]
        reader = RecordingReader(tmp_path / "rec" / "full.mcap")
        readable = sum(1 for _ in reader.messages())
        assert readable > 0  # what was written before the disk filled is readable
        # ... and the hub counts those, not the ones it queued after (it once did)
        assert listed["full"]["messages"] == readable, (listed["full"], readable)
    finally:
        for process in processes:
            await _reap(process)


async def _connected(watch: Watch, n: int) -> bool:
    return _all(await watch.sensors(), n, "connected")


# --- a node's clock jumps by 10 s -------------------------------------------------------------------------------
async def jumping_node(ctx: zmq.asyncio.Context, endpoint: str, offset_ns: list[int], t0_ns: int) -> None:
    """Sensor k1: a person walking along x at WALK_M_PER_S (true time = the monotonic clock); its node clock is
    the monotonic clock plus offset_ns[0], which the test changes. Runs until cancelled."""
    dealer = ctx.socket(zmq.DEALER)
    dealer.setsockopt(zmq.IDENTITY, b"k1")
    dealer.setsockopt(zmq.LINGER, 0)
    dealer.connect(endpoint)

    async def answer() -> None:
        while True:
            message = protocol.decode(await dealer.recv_multipart())
            if isinstance(message, protocol.ClockPing):
                now = time.monotonic_ns() + offset_ns[0]
                await dealer.send_multipart(protocol.encode(
                    protocol.ClockPong("k1", message.ping_id, message.t_hub_send_ns, now, now)))

    try:
        async with asyncio.TaskGroup() as tasks:
            tasks.create_task(answer())
            await dealer.send_multipart(protocol.encode(hello("k1", RATE_HZ)))
            period_ns, seq = round(1e9 / RATE_HZ), 0
            next_ns = time.monotonic_ns()
            while True:
                seq += 1
                t_true_ns = time.monotonic_ns()
                joints = STANDING_M + np.array([walk_x_m(t_true_ns, t0_ns), 0.0, 0.0])
                body = (pack_body(0, joints, TRACKED),)
                await dealer.send_multipart(protocol.encode(
                    protocol.Frame("k1", seq, t_true_ns + offset_ns[0], body)))
                next_ns += period_ns
                await asyncio.sleep(max(0.0, (next_ns - time.monotonic_ns()) / 1e9))  # the sensor's frame rate
    finally:
        dealer.close(linger=0)


def walk_x_m(t_true_ns: int, t0_ns: int) -> float:
    return WALK_M_PER_S * (t_true_ns - t0_ns) / 1e9 - 0.5


@pytest.mark.timeout(90)
async def test_a_node_clock_jump_is_detected_and_resynced_without_garbage_frames(tmp_path: Path) -> None:
    async with real_hub(tmp_path) as hub:
        ctx = zmq.asyncio.Context()
        offset_ns = [0]
        t0_ns = time.monotonic_ns()
        node = asyncio.create_task(jumping_node(ctx, hub.zmq_endpoint, offset_ns, t0_ns))
        try:
            async with websockets.connect(hub.http_url.replace("http://", "ws://") + "/ws/skeleton",
                                          ping_interval=None) as ws:
                watch = Watch(httpx.AsyncClient(base_url=hub.http_url), ws)

                async def person_x() -> tuple[float, int] | None:
                    """(fused pelvis x, t_tick_ns) of the next tick, None without a person."""
                    tick = await watch.tick()
                    if not tick["persons"]:
                        return None
                    assert len(tick["persons"]) == 1, tick["persons"]
                    return tick["persons"][0]["joints_m"][0][0], tick["t_tick_ns"]

                async with asyncio.timeout(15):
                    while "k1" not in hub.service.ingest.sensors:
                        await watch.tick()
                hub.service.set_calibration("k1", np.eye(4))
                async with asyncio.timeout(15):
                    while await person_x() is None:
                        pass

                def offset_ns_now() -> float:
                    return float(hub.service.engine.stats()["sensors"]["k1"]["clock_offset_ns"])

                before_ns = offset_ns_now()
                errors: list[float] = []
                jumped_at = time.monotonic()
                offset_ns[0] = CLOCK_JUMP_NS  # the node's clock steps 10 s ahead (NTP, a suspended laptop)
                resynced_s = None
                while time.monotonic() - jumped_at < 6.0:
                    seen = await person_x()
                    if seen is not None:
                        x_m, t_tick_ns = seen
                        errors.append(abs(x_m - walk_x_m(t_tick_ns, t0_ns) - STANDING_M[0, 0]))
                    if resynced_s is None and abs(offset_ns_now() - before_ns - CLOCK_JUMP_NS) < 50e6:
                        resynced_s = time.monotonic() - jumped_at
                await watch.http.aclose()
        finally:
            node.cancel()
            await asyncio.gather(node, return_exceptions=True)
            ctx.destroy(linger=0)
    print(f"\nclock jump re-synced after {resynced_s} s; {len(errors)} ticks with the person after the jump, "
          f"worst x error {max(errors) * 100:.1f} cm")
    assert resynced_s is not None and resynced_s < 3.0, "the 10 s jump was not taken into the clock model"
    assert len(errors) > RATE_HZ * 2, "the person did not come back after the jump"
    assert max(errors) < WALK_TOLERANCE_M, "a frame placed by the old clock reached the output"


# --- damaged files ---------------------------------------------------------------------------------------------
def test_a_recording_damaged_in_the_middle_skips_the_damage_and_reads_on(tmp_path: Path) -> None:
    from mocap_hub.recording import Recorder

    path = tmp_path / "take.mcap"
    recorder = Recorder(path, flush_period_s=0.01)
    for k in range(400):
        recorder.write_event(k * 10_000_000, "mark", {"k": k, "pad": "x" * 200})
        if k % 50 == 49:
            recorder.flushed.clear()
            assert recorder.flushed.wait(5)
    recorder.close()
    whole = [m.json()["k"] for m in RecordingReader(path).messages()]
    assert whole == list(range(400))
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    data[middle:middle + 64] = bytes(64)  # a damaged sector
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    reader = RecordingReader(damaged)
    read = [m.json()["k"] for m in reader.messages()]
    # the damaged chunk's messages lost, counted; those after it read (reading once stopped at the damage)
    assert read[-1] == 399 and 0 < len(read) < 400 and read == sorted(read)
    assert reader.skipped_records == 1 and reader.skipped_messages == 400 - len(read)
    assert reader.truncated is not None and str(damaged) in reader.truncated and "byte" in reader.truncated


def test_a_damaged_import_file_names_the_line_and_reads_the_rest(tmp_path: Path) -> None:
    sensor = {"type": "sensor", "sensor": "k2", "model": "kinect_v2", "topology": "kinect_v2", "rate_hz": 30}
    joints = [[0.1 * j, 1.0, 2.0] for j in range(25)]

    def frame(k: int) -> str:
        return json.dumps({"type": "frame", "sensor": "k2", "t_ns": 1_000_000_000 + k * 33_333_333,
                           "bodies": [{"id": 0, "joints_m": joints, "states": [2] * 25}]})

    lines = [json.dumps(sensor), *(frame(k) for k in range(10))]
    lines[4] = lines[4][:40]  # a line cut short
    lines[7] = "\x00\x01 not json"
    path = tmp_path / "take.jsonl.gz"
    with gzip.open(path, "wt") as file:
        file.write("\n".join(lines) + "\n" + frame(10)[:25])  # and a truncated last line
    errors: list[CorruptLineError] = []
    frames = [r for r in read_jsonl(path, on_error=errors.append) if isinstance(r, FrameRecord)]
    assert len(frames) == 8
    assert [e.line for e in errors] == [5, 8, 12]
    assert all(str(path) in str(e) for e in errors)
