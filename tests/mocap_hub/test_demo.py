"""`mocap-hub demo` as a newcomer runs it: real hub and node processes, the viewer URL, fused frames, Ctrl+C."""

from __future__ import annotations

import asyncio
import json
import re
import signal
import subprocess
import sys
from collections.abc import Iterator

import httpx
import pytest
import websockets

pytestmark = pytest.mark.slow

START_TIMEOUT_S = 60.0


@pytest.fixture
def demo() -> Iterator[tuple[subprocess.Popen[str], str]]:
    process = subprocess.Popen(
        [sys.executable, "-m", "mocap_hub", "demo", "--http-port", "0", "--duration", "120", "--seed", "5"],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        assert process.stdout is not None
        url = None
        for line in process.stdout:  # blocks until the demo prints; bounded by the test timeout
            found = re.search(r"viewer: (http://\S+?)/?\s", line)
            if found:
                url = found.group(1)
                break
        assert url, "the demo never printed the viewer URL"
        yield process, url
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
        if process.stdout is not None:
            process.stdout.close()


async def _first_fused_person(url: str) -> dict[str, object]:
    ws_url = url.replace("http://", "ws://") + "/ws/skeleton"
    async with asyncio.timeout(START_TIMEOUT_S), websockets.connect(ws_url) as ws:
        hello = json.loads(await ws.recv())
        assert hello["type"] == "hello"
        while True:
            message = json.loads(await ws.recv())
            if message["type"] == "skeleton" and message["persons"]:
                person: dict[str, object] = message["persons"][0]
                return person


async def test_demo_serves_fused_skeletons_and_stops_on_ctrl_c(
    demo: tuple[subprocess.Popen[str], str],
) -> None:
    process, url = demo
    person = await _first_fused_person(url)
    joints = person["joints_m"]
    assert isinstance(joints, list) and len(joints) == 20

    async with httpx.AsyncClient(base_url=url) as client:
        page = await client.get("/")
        sensors = (await client.get("/api/sensors")).json()
    assert page.status_code == 200 and "<html" in page.text.lower()
    assert len(sensors if isinstance(sensors, list) else sensors["sensors"]) == 3  # arc3: one node per sensor

    process.send_signal(signal.SIGINT)
    assert process.wait(timeout=20) == 0
    assert process.stdout is not None
    assert "stopped" in process.stdout.read()


@pytest.mark.parametrize("flags, named", [
    (["--scenario", "nope"], "unknown scenario 'nope'"),
    (["--preset", "nope"], "unknown preset 'nope'"),
    (["--rig", "nope"], "nope"),
    (["--motion", "nope.bvh"], "no such BVH file"),
])
def test_a_bad_option_stops_the_demo_before_any_process_starts(flags: list[str], named: str) -> None:
    # Checked up front: a node refusing its source used to leave a hub running with no sensors, until killed.
    result = subprocess.run([sys.executable, "-m", "mocap_hub", "demo", "--http-port", "0", *flags],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode != 0 and named in result.stderr
    assert "viewer:" not in result.stdout and "Traceback" not in result.stderr


def test_a_duration_must_be_positive() -> None:
    result = subprocess.run([sys.executable, "-m", "mocap_hub", "demo", "--duration", "-1"],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "positive number of seconds" in result.stderr
