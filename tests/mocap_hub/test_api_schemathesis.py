"""Malformed REST input gets a 4xx, never a 500: schemathesis against the hub's own OpenAPI spec, in-process over
ASGI, positive and negative examples (bounded), authorised so the state-changing endpoints are reached. And
malformed WebSocket input (bad query, junk messages) gets an error message and a close, never a crash."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import hypothesis
import pytest
import schemathesis
import websockets
from hub_fixtures import running_hub
from schemathesis.config import SchemathesisConfig

from mocap_hub.api import create_app
from mocap_hub.config import HubConfig
from mocap_hub.engine import FusionEngine

TOKEN = "schemathesis-token-0123456789"
MAX_EXAMPLES = 30

APP = create_app(HubConfig(zmq_endpoint="tcp://127.0.0.1:0", recordings_dir=tempfile.mkdtemp(prefix="mocap-st-"),
                           token=TOKEN), engine=FusionEngine())
CONFIG = SchemathesisConfig.from_dict(
    {"generation": {"mode": "all", "max-examples": MAX_EXAMPLES, "deterministic": True}})
SCHEMA = schemathesis.openapi.from_asgi("/openapi.json", APP, config=CONFIG)


@SCHEMA.parametrize()
@hypothesis.settings(max_examples=MAX_EXAMPLES, deadline=None, derandomize=True,
                     suppress_health_check=list(hypothesis.HealthCheck))
def test_no_input_makes_the_api_fail(case: schemathesis.Case) -> None:
    response = case.call(headers={"Authorization": f"Bearer {TOKEN}"})
    assert response.status_code < 500, (case.method, case.formatted_path, case.body, response.text[:300])
    if response.status_code >= 400:
        assert "detail" in response.json()


async def test_malformed_websocket_input(tmp_path: Path) -> None:
    async with running_hub(tmp_path) as hub:
        for query, named, not_named in (("format=xml", "format", "sensors"), ("sensors=2", "sensors", "format"),
                                         ("format=%00", "format", "sensors"),
                                         ("sensors=1&format=json;drop", "format", "sensors"),
                                         ("format=json&format=msgpack", "format given 2 times", "sensors"),
                                         ("token=a&token=b", "token given 2 times", "format"),
                                         ("sensor=1", "unknown parameters ['sensor']", "format must"),
                                         # the close frame's reason cut to 123 bytes, not 120 characters of 4 bytes
                                         ("sensors=" + "%F0%9F%8E%A5" * 40, "sensors must be 0 or 1", "format")):
            async with websockets.connect(f"{hub.ws_url}/ws/skeleton?{query}") as ws:
                message = json.loads(await ws.recv())
                assert message["type"] == "error" and "bad query" in message["detail"]
                assert named in message["detail"] and not_named not in message["detail"], message  # only what is wrong
                with pytest.raises(websockets.ConnectionClosed) as closed:
                    await ws.recv()
                assert closed.value.rcvd is not None and closed.value.rcvd.code == 1008  # policy violation, not 1011
        async with websockets.connect(f"{hub.ws_url}/ws/skeleton") as ws:
            assert json.loads(await ws.recv())["type"] == "hello"
            for junk in (b"\x00\xff" * 100, "not json", json.dumps({"type": "hello", "x": [1] * 1000})):
                await ws.send(junk)
            assert json.loads(await ws.recv())["type"] == "skeleton"  # ignored; the stream goes on
        assert hub.service.running
