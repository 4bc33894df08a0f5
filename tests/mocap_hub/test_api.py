"""REST API against the real app and engine under uvicorn: every endpoint, and 4xx with a JSON body on bad input."""

from __future__ import annotations

import math
from collections.abc import AsyncIterator
from pathlib import Path

import httpx
import numpy as np
import zmq.asyncio
from hub_fixtures import ScriptedNode, running_hub

from mocap_hub.recording import RecordingReader
from shared import protocol

IDENTITY = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
QUARTER_TURN = [[0.0, 0.0, 1.0, 0.5], [0.0, 1.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 2.0], [0.0, 0.0, 0.0, 1.0]]


def _detail(response: httpx.Response) -> str:
    assert response.headers["content-type"].startswith("application/json")
    return str(response.json()["detail"])


async def test_every_endpoint(tmp_path: Path) -> None:
    async with running_hub(tmp_path) as hub:
        ctx = zmq.asyncio.Context()
        nodes = [ScriptedNode(ctx, hub.zmq_endpoint, sensor_id) for sensor_id in ("k1", "k2")]
        try:
            for node in nodes:
                await node.join()
                await node.send_frame()
            await hub.until(lambda: hub.frames() >= 2)
            async with httpx.AsyncClient(base_url=hub.http_url, timeout=5) as http:
                health = (await http.get("/api/health")).json()
                assert health["status"] == "ok" and health["schema_version"] == [1, 0]

                status = (await http.get("/api/status")).json()
                assert status["sensors"]["connected"] == 2 and status["running"] is True
                assert status["zmq_endpoint"] == hub.zmq_endpoint and status["engine"]["frames"] >= 2

                sensors = (await http.get("/api/sensors")).json()
                assert sorted(s["id"] for s in sensors) == ["k1", "k2"]
                one = (await http.get("/api/sensors/k1")).json()
                assert one["connected"] is True and one["frames"] == 1 and one["model"] == "simulated"
                assert one["calibration"]["state"] == "uncalibrated"

                put = await http.put("/api/calibration/k2", json={"world_from_sensor": QUARTER_TURN})
                assert put.status_code == 200 and put.json()["state"] == "locked"
                assert put.json()["world_from_sensor"] == QUARTER_TURN
                calibration = {c["sensor_id"]: c for c in (await http.get("/api/calibration")).json()}
                assert calibration["k2"]["state"] == "locked"
                assert calibration["k1"]["world_from_sensor"][0] == [None] * 4  # NaN travels as null

                # a rotation printed with four decimals is one within the API's 1e-3 (the engine wants 1e-6):
                # the nearest rotation is set, not a 422 from the engine
                c, s = round(math.cos(0.3), 4), round(math.sin(0.3), 4)
                typed = [[c, 0.0, s, 0.5], [0.0, 1.0, 0.0, 1.2], [-s, 0.0, c, -2.0], [0.0, 0.0, 0.0, 1.0]]
                put = await http.put("/api/calibration/k1", json={"world_from_sensor": typed})
                assert put.status_code == 200, put.text
                got = np.array(put.json()["world_from_sensor"])
                assert np.allclose(got, typed, atol=1e-4) and np.allclose(got[:3, :3] @ got[:3, :3].T, np.eye(3), atol=1e-12)
                await http.put("/api/calibration/k1", json={"world_from_sensor": IDENTITY})
                reset = await http.post("/api/calibration/reset", json={"sensor_id": "k2"})
                assert {c["sensor_id"]: c["state"] for c in reset.json()} == {"k1": "locked", "k2": "uncalibrated"}
                reset_all = await http.post("/api/calibration/reset")
                assert {c["state"] for c in reset_all.json()} == {"uncalibrated"}

                reference = await http.put("/api/reference", json={"sensor_ids": ["k2"]})
                assert reference.status_code == 200 and reference.json()["potential_references"] == ["k2"]
                assert hub.engine.config.potential_references == ("k2",)

                config = (await http.get("/api/config")).json()
                assert config["merge_mode"] == "weighted" and config["output_rate_hz"] == 30.0
                assert config["ray_bias_mm"] == hub.engine.config.ray_bias_mm == 0.0  # (the fixture's: exact joints)
                changed = await http.put("/api/config", json={"merge_mode": "table", "output_rate_hz": 60})
                assert changed.json()["merge_mode"] == "table" and changed.json()["output_rate_hz"] == 60.0
                assert hub.engine.config.merge_mode == "table" and hub.service.output_rate_hz == 60.0

                started = await http.post("/api/recordings", json={"action": "start", "name": "take-1"})
                assert started.status_code == 200 and started.json()["state"] == "recording"
                await nodes[0].send_frame()
                await hub.until(lambda: hub.frames() >= 3)
                stopped = await http.post("/api/recordings", json={"action": "stop"})
                assert stopped.status_code == 200 and stopped.json()["state"] == "finished"
                assert stopped.json()["messages"] >= 2 and stopped.json()["started_wall_ns"] > 0
                listed = (await http.get("/api/recordings")).json()
                assert [r["id"] for r in listed] == ["take-1"]
                assert listed[0]["messages"] == stopped.json()["messages"]  # known once finished too
                download = await http.get("/api/recordings/take-1")
                assert download.status_code == 200 and download.content[:5] == b"\x89MCAP"
                saved = tmp_path / "download.mcap"
                saved.write_bytes(download.content)
                kinds = [m.kind for m in RecordingReader(saved).messages()]
                assert "packet" in kinds and "event" in kinds  # the snapshot and k1's frame

                spec = (await http.get("/openapi.json")).json()
                for path in ("/api/health", "/api/status", "/api/sensors", "/api/sensors/{sensor_id}",
                             "/api/calibration", "/api/calibration/reset", "/api/calibration/{sensor_id}",
                             "/api/reference", "/api/config", "/api/recordings", "/api/recordings/{recording_id}"):
                    assert path in spec["paths"], path
                assert "SensorOut" in spec["components"]["schemas"]
        finally:
            for node in nodes:
                node.close()
            ctx.destroy(linger=0)


async def test_bad_input_gets_4xx_with_a_json_reason(tmp_path: Path) -> None:
    async with running_hub(tmp_path, max_request_bytes=4096) as hub:
        ctx = zmq.asyncio.Context()
        node = ScriptedNode(ctx, hub.zmq_endpoint, "k1")
        try:
            await node.join()
            async with httpx.AsyncClient(base_url=hub.http_url, timeout=5) as http:
                r = await http.get("/api/sensors/nope")
                assert r.status_code == 404 and "nope" in _detail(r)
                r = await http.post("/api/calibration/reset", json={"sensor_id": "nope"})
                assert r.status_code == 404 and "nope" in _detail(r)
                r = await http.put("/api/calibration/nope", json={"world_from_sensor": IDENTITY})
                assert r.status_code == 404
                r = await http.put("/api/calibration/k1", json={"world_from_sensor": [[1, 2, 3]]})
                assert r.status_code == 422 and "4 rows of 4" in _detail(r)
                skewed = [row[:] for row in IDENTITY]
                skewed[0][1] = 0.5
                r = await http.put("/api/calibration/k1", json={"world_from_sensor": skewed})
                assert r.status_code == 422 and "rotation" in _detail(r)
                mirror = [row[:] for row in IDENTITY]
                mirror[0][0] = -1.0
                r = await http.put("/api/calibration/k1", json={"world_from_sensor": mirror})
                assert r.status_code == 422 and "det +1" in _detail(r)
                r = await http.put("/api/calibration/k1", json={"matrix": IDENTITY})
                assert r.status_code == 422 and "world_from_sensor" in _detail(r)
                r = await http.put("/api/reference", json={"sensor_ids": ["k1", "ghost"]})
                assert r.status_code == 422 and "ghost" in _detail(r)
                r = await http.put("/api/config", json={"merge_mode": "median"})
                assert r.status_code == 422 and "merge_mode" in _detail(r)
                r = await http.put("/api/config", json={"output_rate_hz": -5})
                assert r.status_code == 422 and "output_rate_hz" in _detail(r)
                r = await http.put("/api/config", json={"colour": "red"})
                assert r.status_code == 422 and "colour" in _detail(r)
                r = await http.put("/api/config", json={"ray_bias_mm": 30})  # hub.toml's, not a live setting
                assert r.status_code == 422 and "ray_bias_mm" in _detail(r)
                # A trailing slash is the same endpoint (it was a bare 404 from the viewer's files), method and all.
                r = await http.get("/api/sensors/?x=1")
                assert r.status_code == 307 and r.headers["location"] == "/api/sensors?x=1"
                r = await http.get("/api/sensors/%3Fx%23//")  # an escaped ? stays escaped, every / goes
                assert r.status_code == 307 and r.headers["location"] == "/api/sensors/%3Fx%23"
                followed = await http.get("/api/sensors/", follow_redirects=True)  # (last_seen_s_ago moves on)
                assert followed.status_code == 200 and [s["id"] for s in followed.json()] == ["k1"]
                r = await http.put("/api/config/", json={"smoothing": True}, follow_redirects=True)
                assert r.status_code == 200 and r.json()["smoothing"] is True
                assert (await http.put("/api/config", json={"smoothing": False})).status_code == 200
                r = await http.put("/api/config", content=b"{not json", headers={"content-type": "application/json"})
                assert r.status_code == 422
                r = await http.post("/api/recordings", json={"action": "pause"})
                assert r.status_code == 422 and "action" in _detail(r)
                r = await http.post("/api/recordings", json={"action": "stop"})
                assert r.status_code == 409 and "no recording" in _detail(r)
                for bad_name in ("../escape", "take1\n", "x.mcap\n"):  # ("$" matched before a final newline)
                    r = await http.post("/api/recordings", json={"action": "start", "name": bad_name})
                    assert r.status_code == 422 and "name" in _detail(r)
                assert (await http.post("/api/recordings", json={"action": "start", "name": "a"})).status_code == 200
                r = await http.post("/api/recordings", json={"action": "start", "name": "b"})
                assert r.status_code == 409 and "already running" in _detail(r)
                r = await http.get("/api/recordings/..%2Fsecret")
                assert r.status_code == 404
                r = await http.get("/api/recordings/missing")
                assert r.status_code == 404 and "missing" in _detail(r)
                r = await http.put("/api/config", content=b"x" * 10_000, headers={"content-type": "application/json"})
                assert r.status_code == 413 and "4096" in _detail(r)

                async def chunks() -> AsyncIterator[bytes]:
                    for _ in range(10):
                        yield b" " * 1000

                r = await http.put("/api/config", content=chunks(), headers={"content-type": "application/json"})
                assert r.status_code == 413
                assert hub.engine.config.merge_mode == "weighted"  # nothing bad got through
        finally:
            node.close()
            ctx.destroy(linger=0)
            assert protocol.PROTOCOL_VERSION[0] == 1
