"""Hub latency and CPU on loopback: what the hub adds beyond the alignment deadline, and what it costs.

    .venv/bin/python benchmarks/bench_latency.py [--seconds 8] [--warmup 3] [--quick] [--sensors 3 32]
        [--clients 1 10 100] [--skip-loss] [--client-processes 1]

A real hub process (`python -m mocap_hub serve`, ports chosen by the hub) is fed by simulated nodes: ZeroMQ
DEALERs in a child process, one per sensor, each sending a FRAME (one standing body, packed once; only seq and
capture time change) at the sensor rate with staggered phases, and answering the hub's clock pings. The node
clock is CLOCK_MONOTONIC, shared by all processes, so times compare across them.

Latency: each WebSocket client (in this process, 1, 10 or 100 of them) stamps every skeleton message on receipt
and subtracts the tick's own time `t_tick_ns`. A frame sent before a tick's alignment deadline is fused in that
tick, so this is the latency from a node's send to a client's receive beyond the deadline: engine tick, JSON
serialisation, fan-out and the WebSocket hop. The clients offer permessage-deflate as browsers do, unless
--no-deflate: a hub that accepts it compresses every message once per client. (Clients read only the message head, so 100 of them in one Python
process do not measure their own JSON parsing; still, one process receives the 100 copies of a tick one after
another, some 30 us each: --client-processes N spreads them over N child processes.) p50 and p99 over `--seconds` after `--warmup`.

CPU: the hub process's user + system time (/proc/PID/stat) over the window, as % of one core and per tick, in
every run (the target is for 32 sensors x 30 Hz with one client), split by the hub's own thread-CPU accounts (/api/status cpu_s) into the engine's tick and
the rest (ingest, which includes the engine's push_frame and prepare, the frames' rebuild; serialise + fan-out; event loop, sends and HTTP). Frame loss: at 32 sensors x 60 Hz, frames the hub counted (plus sequence-gap drops) against
frames sent.

Targets (issue 8): p50 <= 2 ms and p99 <= 5 ms up to 32 sensors and 10 clients, p99 <= 10 ms with 100 clients;
hub <= 25 % of one core at 32 x 30 Hz; no frame lost at 32 x 60 Hz.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import multiprocessing as mp
import os
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import httpx  # noqa: E402
import numpy as np  # noqa: E402
import websockets  # noqa: E402
import zmq  # noqa: E402
import zmq.asyncio  # noqa: E402

sys.path.insert(0, str(REPO / "benchmarks"))
from bench_fusion import LOOP_FRAMES, _ring, numpy_add_reference_us, pack_ring_frames  # noqa: E402

from mocap_hub.cli import READY_PREFIX  # noqa: E402
from shared import protocol  # noqa: E402

#: after the warm-up, how long to wait for every sensor's calibration to lock before measuring anyway
LOCK_TIMEOUT_S = 20.0
TICK_TIME = re.compile(rb'"t_tick_ns":(\d+)')
CLOCK_TICKS_PER_S = os.sysconf("SC_CLK_TCK")


# --- the simulated nodes (child process) -------------------------------------------------------------------------
def ring_frames(n_sensors: int) -> list[list[tuple[protocol.BodyPacket, ...]]]:
    """What each of n sensors on a ring sees of one actor at the centre, turning (bench_fusion's set-up: 3 m, wider
    past 23 sensors to keep 0.8 m between them; LOOP_FRAMES frames each, packed once, 10 mm of noise). Each sensor
    sends its own view, so the hub's runtime calibration places and locks them as a real rig's; one body packed
    once for every sensor (as this benchmark sent before) put every sensor in one place, and the engine rejected
    those calibrations (sensors within 0.6 m) and re-solved them on every tick, a state no real rig is in."""
    poses = _ring(n_sensors, radius_m=max(3.0, 0.8 * n_sensors / (2 * np.pi)))
    return pack_ring_frames(poses, 1, np.random.default_rng(7))


def _senders_main(endpoint: str, n_sensors: int, rate_hz: float, prefix: str, stop: Any,
                  sent: Any) -> None:
    asyncio.run(_senders(endpoint, n_sensors, rate_hz, prefix, stop, sent))


async def _senders(endpoint: str, n_sensors: int, rate_hz: float, prefix: str, stop: Any,
                   sent: Any) -> None:
    ctx = zmq.asyncio.Context()
    packed = ring_frames(n_sensors)
    sockets = []
    for i in range(n_sensors):
        sensor_id = f"{prefix}{i:02d}"
        socket = ctx.socket(zmq.DEALER)
        socket.setsockopt(zmq.IDENTITY, sensor_id.encode())
        socket.setsockopt(zmq.LINGER, 0)
        socket.connect(endpoint)
        hello = protocol.Hello(node_id=f"bench-{i}", sensor_id=sensor_id, sensor_model="simulated",
                               topology="uniform", software_version="bench", rate_hz=rate_hz)
        await socket.send_multipart(protocol.encode(hello))
        sockets.append((sensor_id, socket))

    async def answer(sensor_id: str, socket: zmq.asyncio.Socket) -> None:
        while True:
            message = protocol.decode((await socket.recv_multipart())[-2:])
            if isinstance(message, protocol.ClockPing):
                now = time.monotonic_ns()
                await socket.send_multipart(protocol.encode(
                    protocol.ClockPong(sensor_id, message.ping_id, message.t_hub_send_ns, now, now)))

    async def send(index: int, sensor_id: str, socket: zmq.asyncio.Socket) -> None:
        period_ns = round(1e9 / rate_hz)
        next_ns = time.monotonic_ns() + index * period_ns // n_sensors  # staggered like free-running sensors
        seq = 0
        while not stop.is_set():
            delay = (next_ns - time.monotonic_ns()) / 1e9
            if delay > 0:
                await asyncio.sleep(delay)
            seq += 1
            frame = protocol.Frame(sensor_id, seq, time.monotonic_ns(), packed[index][seq % LOOP_FRAMES])
            await socket.send_multipart(protocol.encode(frame))
            with sent.get_lock():
                sent.value += 1
            next_ns += period_ns

    tasks = [asyncio.create_task(answer(s, k)) for s, k in sockets]
    tasks += [asyncio.create_task(send(i, s, k)) for i, (s, k) in enumerate(sockets)]
    while not stop.is_set():
        await asyncio.sleep(0.05)
    for task in tasks:
        task.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)
    ctx.destroy(linger=15_000)  # deliver every frame already queued (a busy hub reads slowly), so sent and received compare


# --- the hub ---------------------------------------------------------------------------------------------------------
class Hub:
    def __init__(self, log_path: Path) -> None:
        self.log = open(log_path, "wb")  # noqa: SIM115 - closed in stop()
        self.process = subprocess.Popen(
            [sys.executable, "-m", "mocap_hub", "serve", "--zmq-endpoint", "tcp://127.0.0.1:0", "--http-port", "0",
             "--log-level", "warning", "--lost-after", "5", "--recordings-dir", str(log_path.parent / "rec")],
            stdout=subprocess.PIPE, stderr=self.log, cwd=REPO)
        assert self.process.stdout is not None
        line = self.process.stdout.readline().decode()
        if not line.startswith(READY_PREFIX):
            raise SystemExit(f"the hub did not start: {line!r}; see {log_path}")
        fields = dict(part.split("=", 1) for part in line.split()[2:])
        self.http, self.zmq = fields["http"], fields["zmq"]

    def cpu_s(self) -> float:
        stat = Path(f"/proc/{self.process.pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(stat[11]) + int(stat[12])) / CLOCK_TICKS_PER_S  # utime, stime

    def runqueue_wait_s(self) -> float:
        """Time the hub's main thread (its event loop) was runnable but waiting for a CPU (/proc/PID/schedstat)."""
        return int(Path(f"/proc/{self.process.pid}/schedstat").read_text().split()[1]) / 1e9

    def stop(self) -> None:
        self.process.terminate()
        try:
            self.process.wait(10)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
        self.log.close()


def _own_runqueue_wait_s() -> float:
    """Time this process's main thread (the clients' event loop) was runnable but waiting for a CPU."""
    return int(Path("/proc/self/schedstat").read_text().split()[1]) / 1e9


async def _client(url: str, latencies_ns: list[int], recording: asyncio.Event, done: asyncio.Event,
                  compression: str | None = "deflate") -> None:
    async with websockets.connect(url, max_size=None, compression=compression) as ws:
        while not done.is_set():
            # The client's own cost per message is kept small, as it is part of what is measured: no task per
            # receive (asyncio.wait_for makes one), and text frames as bytes, not decoded to str.
            try:
                async with asyncio.timeout(1.0):
                    data = await ws.recv(decode=False)
            except TimeoutError:
                continue
            t_recv = time.monotonic_ns()
            head = data[:200].encode() if isinstance(data, str) else data[:200]
            match = TICK_TIME.search(head)
            if match and recording.is_set():
                latencies_ns.append(t_recv - int(match.group(1)))


def _clients_main(url: str, clients: int, compression: str | None, recording: Any, done: Any, results: Any) -> None:
    """Clients in a child process (--client-processes): latencies back through `results` once `done` is set."""

    async def run() -> list[int]:
        latencies: list[list[int]] = [[] for _ in range(clients)]
        recording_now, done_now = asyncio.Event(), asyncio.Event()
        tasks = [asyncio.create_task(_client(url, lat, recording_now, done_now, compression)) for lat in latencies]
        while not done.is_set():  # mirror the parent's process-shared events into this loop's
            if recording.is_set() != recording_now.is_set():
                (recording_now.set if recording.is_set() else recording_now.clear)()
            await asyncio.sleep(0.01)
        done_now.set()
        await asyncio.gather(*tasks, return_exceptions=True)
        return [t for lat in latencies for t in lat]

    results.put(asyncio.run(run()))


async def _scenario(hub: Hub, n_sensors: int, rate_hz: float, clients: int, seconds: float, warmup: float,
                    prefix: str, measure_cpu: bool = False, compression: str | None = "deflate",
                    client_processes: int = 1) -> dict[str, float]:
    stop = mp.Event()
    sent = mp.Value("q", 0)
    senders = mp.Process(target=_senders_main, args=(hub.zmq, n_sensors, rate_hz, prefix, stop, sent))
    senders.start()
    latencies: list[list[int]] = [[] for _ in range(clients)]
    recording, done = asyncio.Event(), asyncio.Event()
    url = hub.http.replace("http://", "ws://") + "/ws/skeleton"
    children: list[mp.Process] = []
    if client_processes > 1:  # the clients spread over child processes; this one only drives the run
        shared_recording, shared_done = mp.Event(), mp.Event()
        results: Any = mp.Queue()
        shares = [clients // client_processes + (k < clients % client_processes) for k in range(client_processes)]
        children = [mp.Process(target=_clients_main, args=(url, n, compression, shared_recording, shared_done,
                                                           results)) for n in shares if n]
        for child in children:
            child.start()
        tasks = [asyncio.create_task(_mirror(recording, done, shared_recording, shared_done, results, latencies,
                                             len(children)))]
    else:
        tasks = [asyncio.create_task(_client(url, lat, recording, done, compression)) for lat in latencies]
    try:
        async with httpx.AsyncClient(base_url=hub.http, timeout=10) as http:
            await asyncio.sleep(warmup)
            # Measured once the runtime calibration holds every sensor (LOCKED), as a rig in use does.
            locked, lock_deadline = 0, time.monotonic() + LOCK_TIMEOUT_S
            while time.monotonic() < lock_deadline:
                calibration = (await http.get("/api/calibration")).json()
                locked = sum(c["state"] == "locked" for c in calibration if c["sensor_id"].startswith(prefix))
                if locked == n_sensors:
                    break
                await asyncio.sleep(0.5)
            cpu_before, wall_before, wait_before = hub.cpu_s(), time.monotonic(), hub.runqueue_wait_s()
            clients_wait_before = _own_runqueue_wait_s()
            status_before = (await http.get("/api/status")).json()
            recording.set()
            await asyncio.sleep(seconds)
            recording.clear()
            cpu_after, wall_after, wait_after = hub.cpu_s(), time.monotonic(), hub.runqueue_wait_s()
            clients_wait_after = _own_runqueue_wait_s()
            status = (await http.get("/api/status")).json()
            done.set()
            stop.set()
            await asyncio.to_thread(senders.join, 25)
            received_before = -1
            for _ in range(50):  # until the hub has taken in every frame queued for it
                totals = {s["id"]: s for s in (await http.get("/api/sensors")).json() if s["id"].startswith(prefix)}
                received_now = sum(s["frames"] for s in totals.values())
                if received_now == received_before or received_now >= sent.value:
                    break
                received_before = received_now
                await asyncio.sleep(0.3)
    finally:
        done.set()
        await asyncio.gather(*tasks, return_exceptions=True)
        for child in children:
            child.join(10)
        stop.set()
        senders.join(10)
    all_ns = np.concatenate([np.array(lat, dtype=np.int64) for lat in latencies]) if any(latencies) else np.zeros(1)
    received = sum(s["frames"] for s in totals.values())
    result = {
        "sensors": n_sensors, "rate_hz": rate_hz, "clients": clients,
        "p50_ms": float(np.percentile(all_ns, 50)) / 1e6, "p99_ms": float(np.percentile(all_ns, 99)) / 1e6,
        "messages": int(all_ns.size), "sensors_seen": len(totals), "sensors_locked": locked,
        "frames_sent": int(sent.value), "frames_received": received,
        "drops": sum(s["drops"] for s in totals.values()),
        "tick_cost_ms_p50": status["tick_cost_ms_p50"] or float("nan"),
        "fanout_cost_ms_p50": status["fanout_cost_ms_p50"] or float("nan"),
        "tick_cost_ms_p99": status.get("tick_cost_ms_p99") or float("nan"),
        "engine_cost_ms_p99": status.get("engine_cost_ms_p99") or float("nan"),
        "tick_overruns": status["tick_overruns"] - status_before["tick_overruns"],
        "ticks": status["ticks"] - status_before["ticks"],
        "load_average": os.getloadavg()[0],
        "runqueue_wait_percent": 100.0 * (wait_after - wait_before) / (wall_after - wall_before),
        "clients_runqueue_wait_percent": 100.0 * (clients_wait_after - clients_wait_before) / (wall_after - wall_before),
    }
    if measure_cpu:
        wall_s = wall_after - wall_before
        result["cpu_percent"] = 100.0 * (cpu_after - cpu_before) / wall_s
        # per tick the hub ran: CPU time, so a loaded machine (fewer ticks, longer waits) shifts it less
        result["cpu_ms_per_tick"] = 1e3 * (cpu_after - cpu_before) / max(1, result["ticks"])
        split_before, split_after = status_before.get("cpu_s"), status.get("cpu_s")
        if split_before and split_after:  # the hub's own thread-CPU accounts (engine tick, fan-out, ingest)
            for key in ("engine_tick", "fanout", "ingest"):
                result[f"cpu_{key}_percent"] = 100.0 * (split_after[key] - split_before[key]) / wall_s
            result["cpu_outside_engine_percent"] = result["cpu_percent"] - result["cpu_engine_tick_percent"]
            # A starved hub does less (fewer ticks): the same accounts per tick and per message, at the full rate.
            ticks = max(1, status["ticks"] - status_before["ticks"])
            messages = max(1, status["messages"] - status_before["messages"])
            full_ticks, full_messages = 30.0 * wall_s, n_sensors * rate_hz * wall_s
            result["cpu_full_rate_percent"] = 100.0 * (
                (split_after["engine_tick"] - split_before["engine_tick"]
                 + split_after["fanout"] - split_before["fanout"]) * full_ticks / ticks
                + (split_after["ingest"] - split_before["ingest"]) * full_messages / messages) / wall_s
    return result


async def _mirror(recording: asyncio.Event, done: asyncio.Event, shared_recording: Any, shared_done: Any,
                  results: Any, latencies: list[list[int]], children: int) -> None:
    """Hand this loop's recording/done events to the client processes; collect their latencies at the end."""
    while not done.is_set():
        if recording.is_set() != shared_recording.is_set():
            (shared_recording.set if recording.is_set() else shared_recording.clear)()
        await asyncio.sleep(0.01)
    shared_recording.clear()
    shared_done.set()
    for _ in range(children):
        latencies[0].extend(await asyncio.to_thread(results.get, True, 30))


async def main_async(args: argparse.Namespace) -> int:
    log_dir = Path(args.log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, float]] = []
    client_counts = [c for c in args.clients if c <= 10] if args.quick else args.clients
    compression = None if args.no_deflate else "deflate"
    print(f"clients {'refuse' if args.no_deflate else 'offer'} permessage-deflate", flush=True)
    # the machine's speed, which shifts these figures by half within a session (before the runs and after them)
    print(f"reference: one numpy add of (3, 19, 3) arrays costs {numpy_add_reference_us():.2f} us", flush=True)
    for n_sensors in args.sensors:
        for clients in client_counts:
            # A hub of its own per run: the sensors of the run before would linger, lost, and the new ones
            # calibrate from nothing beside them.
            hub = Hub(log_dir / f"hub-{n_sensors}x{clients}.log")
            try:
                row = await _scenario(hub, n_sensors, 30.0, clients, args.seconds, args.warmup,
                                      prefix=f"s{n_sensors}c{clients}-", measure_cpu=True,
                                      compression=compression,
                                      client_processes=min(args.client_processes, clients))
            finally:
                hub.stop()
            rows.append(row)
            print(_row_text(row), flush=True)
    loss = None
    if not args.skip_loss:
        hub = Hub(log_dir / "hub-32x60.log")
        try:
            loss = await _scenario(hub, 32, 60.0, 1, args.seconds, args.warmup, prefix="l-", measure_cpu=True,
                                   compression=compression)
            print(_row_text(loss), flush=True)
        finally:
            hub.stop()

    print(f"reference after the runs: one numpy add of (3, 19, 3) arrays costs {numpy_add_reference_us():.2f} us")
    print("\nsummary (targets from issue 8)")
    for row in rows:
        target_p99 = 10.0 if row["clients"] > 10 else 5.0
        ok = row["p99_ms"] <= target_p99 and (row["clients"] > 10 or row["p50_ms"] <= 2.0)
        print(f"  {int(row['sensors']):2d} sensors x {int(row['clients']):3d} clients: p50 {row['p50_ms']:6.2f} ms, "
              f"p99 {row['p99_ms']:6.2f} ms (p99 target {target_p99:g} ms{'' if row['clients'] > 10 else ', p50 2 ms'}) "
              f"{'ok' if ok else 'MISSED'}")
    for row in rows:
        print(f"  {int(row['sensors']):2d} sensors x {int(row['clients']):3d} clients: hub CPU "
              f"{row['cpu_ms_per_tick']:.2f} ms per tick ({row['cpu_percent']:.1f} % of one core)")
    row32 = next((r for r in rows if r["sensors"] == 32 and r["clients"] == 1), None)
    if row32 is not None:
        cpu = row32["cpu_percent"]
        print(f"  hub CPU at 32 x 30 Hz, 1 client: {cpu:.1f} % of one core (target 25 %) "
              f"{'ok' if cpu <= 25 else 'MISSED'}")
    if row32 is not None and "cpu_engine_tick_percent" in row32:
        print(f"    of which the engine's tick {row32['cpu_engine_tick_percent']:.1f} %, outside it "
              f"{row32['cpu_outside_engine_percent']:.1f} % (ingest: receive, decode, bookkeeping and the engine's "
              f"push_frame and prepare {row32['cpu_ingest_percent']:.1f} %; serialise + fan-out "
              f"{row32['cpu_fanout_percent']:.1f} %; the rest: event loop, WebSocket sends, HTTP)")
        print(f"    engine tick + ingest + fan-out scaled to every tick and frame (a starved hub skips ticks): "
              f"{row32['cpu_full_rate_percent']:.1f} %")
    runs = [*rows, loss] if loss is not None else rows
    starved = [r for r in runs if r["runqueue_wait_percent"] > 10]
    if starved:
        print(f"  NOTE: the hub was starved in {len(starved)} of {len(runs)} runs (waited for a CPU up to "
              f"{max(r['runqueue_wait_percent'] for r in starved):.0f}% of the time): their latency and CPU say more "
              f"about this machine than about the hub; rerun on a quiet one")
    if loss is not None:
        lost = loss["frames_sent"] - loss["frames_received"]
        print(f"  32 x 60 Hz: sent {int(loss['frames_sent'])}, hub received {int(loss['frames_received'])}, "
              f"sequence gaps {int(loss['drops'])}, lost {int(lost)} (target 0) {'ok' if lost == 0 else 'MISSED'}; "
              f"hub CPU {loss['cpu_percent']:.1f} %")
    print(f"  (load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores: the figures include other work "
          f"on this machine)")
    print(json.dumps({"rows": rows, "loss_32x60": loss}), file=open(log_dir / "bench_latency.json", "w"))  # noqa: SIM115
    return 0


def _row_text(row: dict[str, float]) -> str:
    text = (f"{int(row['sensors']):2d} sensors @ {row['rate_hz']:g} Hz ({int(row['sensors_locked'])} locked), "
            f"{int(row['clients']):3d} clients: "
            f"tick->client p50 {row['p50_ms']:6.2f} ms p99 {row['p99_ms']:6.2f} ms over {int(row['messages'])} msgs; "
            f"frames sent {int(row['frames_sent'])} received {int(row['frames_received'])} gaps {int(row['drops'])}; "
            f"hub tick p50 {row['tick_cost_ms_p50']:.2f} ms (of which serialise + fan-out "
            f"{row['fanout_cost_ms_p50']:.2f}), p99 {row['tick_cost_ms_p99']:.2f} (engine's p99 "
            f"{row['engine_cost_ms_p99']:.2f}); ticks {int(row['ticks'])}, "
            f"overruns {int(row['tick_overruns'])}; load {row['load_average']:.1f}, waited for a CPU: hub "
            f"{row['runqueue_wait_percent']:.0f}%, clients {row['clients_runqueue_wait_percent']:.0f}% of the time")
    if "cpu_percent" in row:
        text += f"; hub CPU {row['cpu_percent']:.1f} %"
    if "cpu_engine_tick_percent" in row:
        text += (f" (engine tick {row['cpu_engine_tick_percent']:.1f}, ingest {row['cpu_ingest_percent']:.1f}, "
                 f"fan-out {row['cpu_fanout_percent']:.1f})")
    return text


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=8.0, help="measurement window per scenario")
    parser.add_argument("--warmup", type=float, default=3.0, help="seconds before measuring (connect, sync)")
    parser.add_argument("--quick", action="store_true", help="skip the 100-client runs")
    parser.add_argument("--sensors", type=int, nargs="+", default=[3, 32], help="sensor counts (default 3 32)")
    parser.add_argument("--clients", type=int, nargs="+", default=[1, 10, 100],
                        help="WebSocket client counts (default 1 10 100)")
    parser.add_argument("--skip-loss", action="store_true", help="skip the 32 x 60 Hz frame-loss run")
    parser.add_argument("--no-deflate", action="store_true",
                        help="clients refuse permessage-deflate (browsers offer it; what a hub that declines costs)")
    parser.add_argument("--client-processes", type=int, default=1,
                        help="spread the WebSocket clients over this many child processes (default 1: all in this "
                             "one, whose own receiving then adds to the latency of the later clients at 100)")
    parser.add_argument("--log-dir", default="/tmp/mocap-bench-latency", help="hub logs and the JSON figures")
    args = parser.parse_args()
    with contextlib.suppress(KeyboardInterrupt):
        return asyncio.run(main_async(args))
    return 130


if __name__ == "__main__":
    raise SystemExit(main())
