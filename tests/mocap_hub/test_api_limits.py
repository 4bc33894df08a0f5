"""The REST API at its edges, against the real app under uvicorn: values JSON cannot carry, rates at their limits,
a rate change on a sleeping tick loop, a hub whose tasks died, values of the wrong type or scale."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import httpx
import zmq.asyncio
from hub_fixtures import ScriptedNode, running_hub

JSON = {"content-type": "application/json"}


async def test_non_finite_numbers_get_a_json_422_everywhere(tmp_path: Path) -> None:
    # JSON has no NaN or Infinity, but Python's parser (and so FastAPI's) reads them; the field errors echo the
    # input, which then had to be written back as JSON.
    bodies = [
        ("PUT", "/api/config", b'{"output_rate_hz": NaN}'),
        ("PUT", "/api/config", b'{"output_rate_hz": Infinity}'),
        ("PUT", "/api/config", b'{"output_rate_hz": -Infinity}'),
        ("PUT", "/api/config", b'{"output_rate_hz": 1e400}'),
        ("PUT", "/api/config", b'{"smoothing": NaN}'),
        ("PUT", "/api/config", b'{"bogus": NaN}'),
        ("POST", "/api/calibration/reset", b'{"sensor_id": NaN}'),
        ("POST", "/api/recordings", b'{"action": NaN}'),
        ("PUT", "/api/reference", b'{"sensor_ids": [NaN, {"deep": [Infinity]}]}'),
    ]
    async with running_hub(tmp_path) as hub, httpx.AsyncClient(base_url=hub.http_url, timeout=5) as http:
        for method, path, body in bodies:
            r = await http.request(method, path, content=body, headers=JSON)
            assert r.status_code == 422, (path, body, r.status_code, r.text)
            assert r.headers["content-type"].startswith("application/json")
            detail = r.json()["detail"]
            assert isinstance(detail, list) and detail and all("msg" in e for e in detail), r.text
        r = await http.put("/api/config", content=b'{"output_rate_hz": NaN}', headers=JSON)
        assert r.json()["detail"][0]["input"] == "nan"  # named, not dropped
        assert (await http.get("/api/health")).json()["status"] == "ok"
        assert hub.service.output_rate_hz == 30.0


async def test_output_rates_outside_1_to_240_hz_are_refused(tmp_path: Path) -> None:
    async with running_hub(tmp_path) as hub, httpx.AsyncClient(base_url=hub.http_url, timeout=5) as http:
        for rate in (1e-300, 0.001, 0.99, 240.5, 1e308):
            r = await http.put("/api/config", json={"output_rate_hz": rate})
            assert r.status_code == 422 and "output_rate_hz" in r.text, (rate, r.text)
        for rate in (1, 240, 30, 60):
            r = await http.put("/api/config", json={"output_rate_hz": rate})
            assert r.status_code == 200 and r.json()["output_rate_hz"] == rate
            assert r.json()["deadline_s"] == 1.0 / rate  # the default deadline follows: one output period
        assert hub.service.running


async def test_a_rate_change_ends_the_wait_for_the_next_tick(tmp_path: Path) -> None:
    async with running_hub(tmp_path) as hub, httpx.AsyncClient(base_url=hub.http_url, timeout=5) as http:
        assert (await http.put("/api/config", json={"output_rate_hz": 1})).status_code == 200
        ticks = hub.service.seq
        await hub.until(lambda: hub.service.seq > ticks, timeout_s=5)  # on the 1 Hz grid: ~1 s to the next tick
        changed_at = time.monotonic()
        ticks = hub.service.seq
        assert (await http.put("/api/config", json={"output_rate_hz": 30})).status_code == 200
        await hub.until(lambda: hub.service.seq >= ticks + 3, timeout_s=5)
        # Three ticks at 30 Hz take 0.1 s; had the loop slept out the 1 Hz wait, the first alone would take ~1 s.
        assert time.monotonic() - changed_at < 0.8


async def test_health_says_failed_when_the_hubs_tasks_die(tmp_path: Path) -> None:
    async with running_hub(tmp_path) as hub, httpx.AsyncClient(base_url=hub.http_url, timeout=5) as http:
        failures: list[BaseException] = []
        failed = asyncio.Event()
        hub.service.on_failure.append(lambda exc: (failures.append(exc), failed.set()))
        assert (await http.get("/api/health")).status_code == 200
        hub.service.output_rate_hz = 0.0  # past every check: the tick loop's next period divides by zero
        async with asyncio.timeout(5):
            await failed.wait()  # (the hook runs as the hub's task ends, which is done by the next request)
        r = await http.get("/api/health")
        assert r.status_code == 503 and r.json()["status"] == "failed"
        assert len(failures) == 1 and isinstance(failures[0], ZeroDivisionError)
        assert hub.service.failed and not hub.service.running
        status = await http.get("/api/status")  # the API still answers
        assert status.status_code == 200 and status.json()["running"] is False


async def test_no_coercion_no_far_poses_and_references_once(tmp_path: Path) -> None:
    async with running_hub(tmp_path) as hub, httpx.AsyncClient(base_url=hub.http_url, timeout=5) as http:
        ctx = zmq.asyncio.Context()
        nodes = [ScriptedNode(ctx, hub.zmq_endpoint, sensor_id) for sensor_id in ("k1", "k2")]
        try:
            for node in nodes:
                await node.join()
            for change in ({"output_rate_hz": "30"}, {"output_rate_hz": True}, {"smoothing": "yes"},
                           {"flip_repair": "false"}, {"smoothing": 1}):
                r = await http.put("/api/config", json=change)
                assert r.status_code == 422, (change, r.text)
            assert (await http.put("/api/config", json={"output_rate_hz": 60})).json()["output_rate_hz"] == 60.0
            assert hub.service.output_rate_hz == 60.0 and hub.engine.config.smoothing is False

            far = [[1.0, 0.0, 0.0, 1e300], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
            r = await http.put("/api/calibration/k2", json={"world_from_sensor": far})
            assert r.status_code == 422 and "within 100 m" in r.json()["detail"]
            far[0][3] = 3000.0  # millimetres by mistake
            assert (await http.put("/api/calibration/k2", json={"world_from_sensor": far})).status_code == 422
            far[0][3] = 3.0
            assert (await http.put("/api/calibration/k2", json={"world_from_sensor": far})).status_code == 200

            r = await http.put("/api/reference", json={"sensor_ids": ["k2", "k1", "k2", "k2"]})
            assert r.status_code == 200 and r.json()["potential_references"] == ["k2", "k1"]
            assert hub.engine.config.potential_references == ("k2", "k1")
        finally:
            for node in nodes:
                node.close()
            ctx.destroy(linger=0)


async def test_rate_changes_faster_than_a_period_do_not_hold_the_ticks_back(tmp_path: Path) -> None:
    # A slider or a script PUTting the rate back and forth: each change once put the next tick a new period from
    # the change, so changes within a period held every tick back; the grid now runs on from the last tick.
    async with running_hub(tmp_path) as hub, httpx.AsyncClient(base_url=hub.http_url, timeout=5) as http:
        ticks = hub.service.seq
        puts = 0
        async with asyncio.timeout(10):
            while hub.service.seq < ticks + 3:
                rate = 10 if puts % 2 else 11  # 100 and 91 ms periods; a PUT on loopback takes a few ms
                assert (await http.put("/api/config", json={"output_rate_hz": rate})).status_code == 200
                puts += 1
        assert puts >= 3 * 3  # (several changes within each period)
