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


async def _first_fused_person(url: str, n_sensors: int) -> tuple[dict[str, object], list[object]]:
    """The first fused person the stream sends, and /api/sensors once it lists n_sensors (the nodes are processes
    of their own: the first skeletons may come before the last node has joined; asked again after each tick)."""
    ws_url = url.replace("http://", "ws://") + "/ws/skeleton"
    person: dict[str, object] | None = None
    async with (asyncio.timeout(START_TIMEOUT_S), websockets.connect(ws_url) as ws,
                httpx.AsyncClient(base_url=url) as client):
        hello = json.loads(await ws.recv())
        assert hello["type"] == "hello"
        while True:
            message = json.loads(await ws.recv())
            if person is None and message["type"] == "skeleton" and message["persons"]:
                person = message["persons"][0]
            if person is not None:
                listed = (await client.get("/api/sensors")).json()
                sensors = listed if isinstance(listed, list) else listed["sensors"]
                if len(sensors) >= n_sensors:
                    return person, sensors


async def test_demo_serves_fused_skeletons_and_stops_on_ctrl_c(
    demo: tuple[subprocess.Popen[str], str],
) -> None:
    process, url = demo
    person, sensors = await _first_fused_person(url, 3)  # arc3: one node per sensor
    joints = person["joints_m"]
    assert isinstance(joints, list) and len(joints) == 20
    assert len(sensors) == 3

    async with httpx.AsyncClient(base_url=url) as client:
        page = await client.get("/")
    assert page.status_code == 200 and "<html" in page.text.lower()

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


def test_the_demo_hub_corrects_the_simulated_trackers_own_ray_bias() -> None:
    """The hub of a simulated demo takes out the preset's bias along the viewing ray (ideal 0, typical 20, harsh
    40 mm); a --hub-arg given after it wins."""
    import argparse

    from mocap_hub.demo import add_arguments, plan_demo

    parser = argparse.ArgumentParser()
    add_arguments(parser)

    def hub_args(*args: str) -> list[str]:
        return list(plan_demo(parser.parse_args(list(args))).hub_args)

    for args, bias in (((), "20"), (("--preset", "ideal"), "0"), (("--preset", "harsh"), "40")):
        given = hub_args(*args)
        assert given[given.index("--ray-bias") + 1] == bias, args
    given = hub_args("--hub-arg=--ray-bias=5")  # (argparse takes the last of a flag given twice)
    assert given.index("--ray-bias") < given.index("--ray-bias=5")
