"""Security: `mocap-hub keys`, CURVE with the ZAP handler on a running hub (authorised, unauthorised and plain
nodes, through the node's own HubLink), sensor-id claims, and the HTTP guard (token, protect_reads, CORS, limits).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import stat
from collections.abc import AsyncIterator
from pathlib import Path

import httpx
import pytest
import websockets
import zmq
import zmq.asyncio
from hub_fixtures import ScriptedNode, frame, hello, running_hub

from mocap_hub.api import create_app
from mocap_hub.cli import main as hub_main
from mocap_hub.config import HubConfig, load_config
from mocap_hub.engine import FusionEngine
from mocap_hub.recording import RecordingReader
from mocap_hub.security import AUTHORIZED_DIR, HubKeys, create_keys, is_loopback
from mocap_node.config import NodeConfig
from mocap_node.transport import HubLink
from shared.errors import ConfigError

TOKEN = "test-token-5f1c2a9e8d7b"
pytestmark = pytest.mark.skipif(not zmq.has("curve"), reason="libzmq without CURVE")


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


# --- keys ---------------------------------------------------------------------------------------------------------
def test_keys_command_writes_private_files_and_refuses_to_overwrite(tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    keys = tmp_path / "keys"
    assert hub_main(["keys", str(keys), "k1", "k2"]) == 0
    assert "--keys-dir" in capsys.readouterr().out
    files = sorted(p for p in keys.rglob("*") if p.is_file())
    assert {p.relative_to(keys).as_posix() for p in files} == {
        "hub.key", "hub.key_secret", "nodes/k1.key", "nodes/k1.key_secret", "nodes/k2.key", "nodes/k2.key_secret",
        "authorized_nodes/k1.key", "authorized_nodes/k2.key"}
    assert {_mode(p) for p in files} == {0o600}
    assert {_mode(d) for d in (keys, keys / "nodes", keys / AUTHORIZED_DIR)} == {0o700}
    assert b"secret-key" not in (keys / AUTHORIZED_DIR / "k1.key").read_bytes()

    hub_secret = (keys / "hub.key_secret").read_bytes()
    assert hub_main(["keys", str(keys), "k1"]) == 2  # exists: refused, nothing changed
    assert "exist" in capsys.readouterr().err
    assert hub_main(["keys", str(keys), "k3"]) == 0  # a new node; the hub's key is kept
    assert (keys / "hub.key_secret").read_bytes() == hub_secret
    assert hub_main(["keys", str(keys), "../evil"]) == 2
    assert HubKeys.load(keys).authorized_dir == keys / AUTHORIZED_DIR

    (keys / "hub.key_secret").chmod(0o644)
    with pytest.raises(ConfigError, match="chmod 600"):
        HubKeys.load(keys)
    with pytest.raises(ConfigError, match="mocap-hub keys"):
        HubKeys.load(tmp_path / "nowhere")


# --- CURVE on a running hub -------------------------------------------------------------------------------------
def _link(endpoint: str, sensor_id: str, server_key: Path | None, secret_key: Path | None) -> HubLink:
    config = NodeConfig(hub=endpoint, hello_interval_s=0.2, heartbeat_interval_s=0.2, hub_timeout_s=2.0,
                        curve_server_key=server_key, curve_secret_key=secret_key)
    return HubLink(config, hello(sensor_id), context=zmq.asyncio.Context.instance())


@contextlib.asynccontextmanager
async def running_link(link: HubLink) -> AsyncIterator[HubLink]:
    task = asyncio.create_task(link.run())
    try:
        yield link
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        await link.close()


async def test_curve_admits_only_authorised_nodes(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    keys = create_keys(tmp_path / "keys", ["k1", "k2"])
    stranger = create_keys(tmp_path / "other", ["k9"])  # a valid key pair the hub never authorised
    caplog.set_level(logging.WARNING, logger="mocap_hub.security")
    async with running_hub(tmp_path, keys_dir=str(keys.keys_dir)) as hub:
        service, engine = hub.service, hub.engine
        good = _link(hub.zmq_endpoint, "k1", keys.hub_public, keys.node_secrets["k1"])
        refused = _link(hub.zmq_endpoint, "k9", keys.hub_public, stranger.node_secrets["k9"])
        plain = _link(hub.zmq_endpoint, "k8", None, None)
        async with running_link(good), running_link(refused), running_link(plain):
            async with asyncio.timeout(10):
                await good.wait_connected()
            good.send_frame(frame("k1", 1, 1))
            await hub.until(lambda: hub.frames() >= 1)
            rejects = service.ingest.rejects
            # Refusals happen on the sockets' own schedule: look at the counters on every output tick.
            await hub.until(lambda: rejects["unauthorised_key"] >= 1 and rejects["handshake"] >= 1, timeout_s=10)
            assert not refused.connected and not plain.connected
            status = service.status()
        sensors = service.ingest.sensors
        assert set(sensors) == {"k1"}, "an unauthorised node's HELLO reached ingest"
        engine_sensors = engine.stats()["sensors"]
        assert set(engine_sensors) == {"k1"}, "an unauthorised node's HELLO reached the engine"
        assert engine_sensors["k1"]["frames"] >= 1
        assert sensors["k1"].peer_key == _z85_public(keys.authorized["k1"])
        assert status["security"]["curve"] is True and status["security"]["authorised_keys"] == 2
        assert status["security"]["refused"]["unauthorised_key"] >= 1
        assert status["rejects_total"]["unauthorised_key"] >= 1 and status["rejects_total"]["handshake"] >= 1
    assert any("refused a node" in r.getMessage() for r in caplog.records), caplog.text
    assert any("handshake failed" in r.getMessage() for r in caplog.records), caplog.text


def _z85_public(path: Path) -> str:
    public, _ = zmq.auth.load_certificate(path)
    return public.decode("ascii")


async def test_a_sensor_id_belongs_to_the_key_that_first_said_hello(tmp_path: Path) -> None:
    keys = create_keys(tmp_path / "keys", ["k1", "k2"])
    async with running_hub(tmp_path, keys_dir=str(keys.keys_dir)) as hub:
        ingest = hub.service.ingest
        owner = _link(hub.zmq_endpoint, "k1", keys.hub_public, keys.node_secrets["k1"])
        async with running_link(owner):
            async with asyncio.timeout(10):
                await owner.wait_connected()
            owner.send_frame(frame("k1", 1, 1))
            await hub.until(lambda: hub.frames() == 1)
        joined_ns = ingest.sensors["k1"].first_seen_ns
        # k1's node is gone; node k2 (authorised, but its own key) takes k1's identity and speaks for it.
        impostor = _link(hub.zmq_endpoint, "k1", keys.hub_public, keys.node_secrets["k2"])
        async with running_link(impostor):
            for seq in range(2, 6):
                impostor.send_frame(frame("k1", seq, seq))
            await hub.until(lambda: ingest.sensors["k1"].rejects["claim"] >= 3, timeout_s=10)
            assert not impostor.connected  # its HELLO was refused too: no ack
        # Neither its frames nor its HELLO got through: a taken HELLO would restart k1's sequence and join time.
        assert hub.frames() == 1 and hub.engine.stats()["sensors"]["k1"]["frames"] == 1
        assert ingest.sensors["k1"].first_seen_ns == joined_ns and ingest.sensors["k1"].last_seq == 1
        # The real k1 comes back with its key: taken back at once.
        owner = _link(hub.zmq_endpoint, "k1", keys.hub_public, keys.node_secrets["k1"])
        async with running_link(owner):
            async with asyncio.timeout(10):
                await owner.wait_connected()
            owner.send_frame(frame("k1", 1, 1))
            await hub.until(lambda: hub.frames() == 2)
        assert ingest.sensors["k1"].first_seen_ns > joined_ns  # its HELLO was taken


async def test_a_sensor_id_with_a_key_of_its_own_name_is_that_keys_alone(tmp_path: Path) -> None:
    # `mocap-hub keys DIR k1 k2` names each key after its sensor: k1's key cannot be the first to claim k2 (it
    # could before, the binding being to whichever key said HELLO first); an id with no key of its name stays open
    # to any authorised key (keys named after hosts).
    keys = create_keys(tmp_path / "keys", ["k1", "k2"])
    async with running_hub(tmp_path, keys_dir=str(keys.keys_dir)) as hub:
        ingest = hub.service.ingest
        wrong = _link(hub.zmq_endpoint, "k2", keys.hub_public, keys.node_secrets["k1"])
        spare = _link(hub.zmq_endpoint, "k7", keys.hub_public, keys.node_secrets["k1"])
        async with running_link(wrong), running_link(spare):
            async with asyncio.timeout(10):
                await spare.wait_connected()
            await hub.until(lambda: ingest.rejects["claim"] >= 2, timeout_s=10)  # its HELLOs, resent, refused
            assert not wrong.connected and "k2" not in ingest.sensors and "k2" not in hub.engine.stats()["sensors"]
        assert ingest.sensors["k7"].peer_key == _z85_public(keys.authorized["k1"])
        right = _link(hub.zmq_endpoint, "k2", keys.hub_public, keys.node_secrets["k2"])
        async with running_link(right):
            async with asyncio.timeout(10):
                await right.wait_connected()
        assert ingest.sensors["k2"].peer_key == _z85_public(keys.authorized["k2"])


async def test_without_keys_a_live_identity_cannot_be_taken_and_the_hub_warns(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.WARNING, logger="mocap_hub.security")
    async with running_hub(tmp_path) as hub:
        assert any("unauthenticated" in r.getMessage() and "loopback" in r.getMessage() for r in caplog.records)
        ctx = zmq.asyncio.Context()
        owner, impostor = ScriptedNode(ctx, hub.zmq_endpoint, "k1"), None
        try:
            await owner.join()
            await owner.send_frame()
            await hub.until(lambda: hub.frames() == 1)
            # ZeroMQ refuses a second connection with a connected identity: its frames never arrive.
            impostor = ScriptedNode(ctx, hub.zmq_endpoint, "k1")
            for seq in range(100, 110):
                await impostor.send(frame("k1", seq, seq, shift_m=1.0))
            await owner.send_frame()
            await hub.until(lambda: hub.frames() == 2)
            sensor = hub.service.ingest.sensors["k1"]
            assert (sensor.frames, sensor.last_seq, sensor.drops) == (2, 2, 0)  # the owner's seq 1 and 2 only
            assert hub.engine.stats()["sensors"]["k1"]["frames"] == 2
        finally:
            owner.close()
            if impostor is not None:
                impostor.close()
            ctx.destroy(linger=0)


# --- HTTP ---------------------------------------------------------------------------------------------------------
async def test_token_guards_state_changes_and_optionally_reads(tmp_path: Path) -> None:
    async with running_hub(tmp_path, token=TOKEN) as hub:
        async with httpx.AsyncClient(base_url=hub.http_url, timeout=5) as http:
            assert (await http.get("/api/status")).status_code == 200  # reads open by default
            for method, path, body in (("PUT", "/api/config", {"merge_mode": "table"}),
                                       ("POST", "/api/calibration/reset", None),
                                       ("POST", "/api/recordings", {"action": "start"}),
                                       ("DELETE", "/api/recordings/x", None)):
                response = await http.request(method, path, json=body)
                assert response.status_code == 401, (method, path, response.text)
                assert response.headers["www-authenticate"].startswith("Bearer")
                wrong = await http.request(method, path, json=body, headers={"Authorization": "Bearer nope"})
                assert wrong.status_code == 401
            assert hub.engine.config.merge_mode == "weighted" and hub.service.recordings.active is None
            ok = await http.put("/api/config", json={"merge_mode": "table"},
                                headers={"Authorization": f"Bearer {TOKEN}"})
            assert ok.status_code == 200 and hub.engine.config.merge_mode == "table"
            # The body limit still holds for an authorised client.
            big = await http.put("/api/config", content=b"x" * (2 << 20),
                                 headers={"Authorization": f"Bearer {TOKEN}", "Content-Type": "application/json"})
            assert big.status_code == 413
        async with websockets.connect(hub.ws_url + "/ws/skeleton") as ws:  # the stream is open by default
            assert json.loads(await ws.recv())["type"] == "hello"

    async with running_hub(tmp_path / "b", token=TOKEN, protect_reads=True) as hub:
        async with httpx.AsyncClient(base_url=hub.http_url, timeout=5) as http:
            assert (await http.get("/api/health")).status_code == 200  # liveness stays open
            assert (await http.get("/api/status")).status_code == 401
            assert (await http.get("/api/status", headers={"Authorization": f"Bearer {TOKEN}"})).status_code == 200
            assert (await http.get("/")).status_code == 200  # the viewer's files
        with pytest.raises(websockets.InvalidStatus) as refused:
            async with websockets.connect(hub.ws_url + "/ws/skeleton"):
                pass
        assert refused.value.response.status_code == 403
        async with websockets.connect(hub.ws_url + f"/ws/skeleton?token={TOKEN}") as ws:
            assert json.loads(await ws.recv())["type"] == "hello"
        async with websockets.connect(hub.ws_url + "/ws/skeleton",
                                      additional_headers={"Authorization": f"Bearer {TOKEN}"}) as ws:
            assert json.loads(await ws.recv())["type"] == "hello"


async def test_without_a_token_state_changes_need_loopback_and_cors_is_off_by_default(tmp_path: Path) -> None:
    exposed = HubConfig(http_host="0.0.0.0", recordings_dir=str(tmp_path))
    app = create_app(exposed, engine=FusionEngine())
    async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://hub") as http:
        refused = await http.put("/api/config", json={"merge_mode": "table"})
        assert refused.status_code == 403 and "token" in refused.json()["detail"]
        assert (await http.get("/api/config")).status_code == 200
        cors = await http.get("/api/config", headers={"Origin": "http://evil.example"})
        assert "access-control-allow-origin" not in cors.headers
        preflight = await http.options("/api/config", headers={
            "Origin": "http://evil.example", "Access-Control-Request-Method": "PUT"})
        assert "access-control-allow-origin" not in preflight.headers

    loopback = HubConfig(recordings_dir=str(tmp_path), cors_origins=("http://viewer.example",))
    app = create_app(loopback, engine=FusionEngine())
    async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://hub") as http:
        assert (await http.put("/api/config", json={"merge_mode": "table"})).status_code == 200
        allowed = await http.get("/api/config", headers={"Origin": "http://viewer.example"})
        assert allowed.headers["access-control-allow-origin"] == "http://viewer.example"
        other = await http.get("/api/config", headers={"Origin": "http://evil.example"})
        assert "access-control-allow-origin" not in other.headers


def test_config_defaults_are_loopback_and_the_token_stays_secret(tmp_path: Path) -> None:
    defaults = HubConfig()
    assert is_loopback(defaults.http_host) and defaults.zmq_endpoint.startswith("tcp://127.0.0.1:")
    assert defaults.token is None and defaults.cors_origins == () and defaults.keys_dir is None
    config = load_config(environ={"MOCAP_HUB_TOKEN": TOKEN, "MOCAP_HUB_PROTECT_READS": "1"})
    assert config.token == TOKEN and config.protect_reads
    assert TOKEN not in repr(config) and config.redacted()["token"] == "***"
    toml = tmp_path / "hub.toml"
    toml.write_text(f'token = "{TOKEN}"\ncors_origins = ["http://a.example"]\n')
    assert load_config(config_path=toml, environ={}).token == TOKEN
    with pytest.raises(ConfigError, match="at least"):
        HubConfig(token="short")
    with pytest.raises(ConfigError, match="protect_reads needs a token"):
        HubConfig(protect_reads=True)


async def test_the_token_never_reaches_a_recording(tmp_path: Path) -> None:
    async with running_hub(tmp_path, token=TOKEN) as hub:
        ctx = zmq.asyncio.Context()
        node = ScriptedNode(ctx, hub.zmq_endpoint, "k1")
        try:
            await node.join()
            hub.service.recordings.start("take")
            await node.send(frame("k1", 1, 1))
            await hub.until(lambda: hub.frames() >= 1)
            await hub.service.stop_recording()
        finally:
            node.close()
            ctx.destroy(linger=0)
    path = tmp_path / "recordings" / "take.mcap"
    reader = RecordingReader(path)
    list(reader.messages())
    assert json.loads(reader.metadata["mocap-hub"]["config"])["token"] == "***"
    assert TOKEN.encode() not in path.read_bytes()


def test_a_key_rewritten_in_place_is_read_again(tmp_path: Path) -> None:
    # `mocap-hub keys --force k1` copies k1's new public key over the old one: the folder's time stays, and so
    # may the file's within the timestamp granularity; the hub must still admit the new key and drop the old.
    from mocap_hub.security import NodeAuthenticator

    keys = create_keys(tmp_path / "keys", ["k1"])
    old = _z85_public(keys.authorized["k1"]).encode()
    context = zmq.asyncio.Context()
    try:
        authenticator = NodeAuthenticator(context, keys.keys_dir / AUTHORIZED_DIR)
        assert authenticator.keys() == {old: "k1"}
        create_keys(tmp_path / "keys", ["k1"], overwrite=True)
        new = _z85_public(keys.authorized["k1"]).encode()
        assert new != old and authenticator.keys() == {new: "k1"}
    finally:
        context.destroy(linger=0)


def test_one_unreadable_key_file_does_not_drop_the_others(tmp_path: Path) -> None:
    # `sudo mocap-hub keys DIR k3` adds k3's key as root, mode 0600: a hub running as another user cannot read
    # that one file. It must keep admitting k1 and k2 (every key was dropped once, every node cut off). An entry
    # that no one can read as a file stands for it here (the tests may run as root, which reads any mode).
    from mocap_hub.security import NodeAuthenticator

    keys = create_keys(tmp_path / "keys", ["k1", "k2"])
    known = {_z85_public(keys.authorized[name]).encode(): name for name in ("k1", "k2")}
    (keys.keys_dir / AUTHORIZED_DIR / "k3.key").mkdir()
    context = zmq.asyncio.Context()
    try:
        authenticator = NodeAuthenticator(context, keys.keys_dir / AUTHORIZED_DIR)
        assert authenticator.keys() == known
        (keys.keys_dir / AUTHORIZED_DIR / "k3.key").rmdir()
        create_keys(tmp_path / "keys", ["k3"])
        assert set(authenticator.keys().values()) == {"k1", "k2", "k3"}  # readable now: taken in
    finally:
        context.destroy(linger=0)


def test_keys_refuses_a_file_for_its_folder_and_a_hub_key_it_would_keep_but_cannot_use(tmp_path: Path) -> None:
    (tmp_path / "a-file").write_text("")
    with pytest.raises(ConfigError, match="not a folder"):
        create_keys(tmp_path / "a-file", ["k1"])
    keys = tmp_path / "keys"
    files = create_keys(keys, ["k1"])
    files.hub_secret.write_text("curve\n    public-key = \"garbage\"\n")  # spoilt: serve would refuse the folder
    with pytest.raises(ConfigError, match=r"hub\.key_secret"):
        create_keys(keys, ["k2"])  # (it once said all was well, and kept the spoilt key)
