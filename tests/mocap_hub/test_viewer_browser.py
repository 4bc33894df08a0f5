"""The viewer in headless Chromium (Debian's chromium, driven by playwright), against a real hub process fed by three
real node processes (simulated arc3, turntable).

The page loads with nothing fetched from outside the hub (three.js is vendored), the panel lists the three sensors,
the skeleton moves between two screenshots taken some ticks apart (the joints the page exposes on
window.mocapViewer move, and the screenshots differ), and the record and recalibrate buttons reach the REST API.
Every wait is on page or process state, under a timeout. The screenshots are kept under artifacts/.
"""

from __future__ import annotations

import io
import json
import os
import queue
import subprocess
import sys
import threading
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mocap_hub.cli import READY_PREFIX

CHROMIUM = Path("/usr/bin/chromium")
REPO = Path(__file__).resolve().parents[2]
ARTIFACTS = REPO / "artifacts"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run"]
STARTUP_S = 30.0
SENSORS_MS = 60_000  # nodes start, say HELLO, the hub ticks (a loaded CI machine is slow to import numpy and scipy)
TICKS_APART = 45  # about 1.5 s of the walking clip at 30 Hz: tens of centimetres at the hands and feet
MOVED_M = 0.05

pytestmark = [
    pytest.mark.browser,
    # Four Python processes and a browser start here: on a loaded 2-core machine that alone can take a minute.
    pytest.mark.timeout(240),
    pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian's chromium is not installed at /usr/bin/chromium "
                                                     "(apt-get install chromium; .ci/run does)"),
]


class Process:
    """A child process whose output lines are read by a thread into a queue."""

    def __init__(self, args: list[str], log_path: Path) -> None:
        env = {k: v for k, v in os.environ.items() if not k.startswith(("MOCAP_HUB_", "MOCAP_NODE_"))}
        env["PYTHONUNBUFFERED"] = "1"
        self.log_path = log_path
        self._log = open(log_path, "w")  # noqa: SIM115 - closed in stop()
        self.process = subprocess.Popen([sys.executable, *args], cwd=REPO, env=env, stdin=subprocess.DEVNULL,
                                        stdout=subprocess.PIPE, stderr=self._log, text=True)
        self.lines: queue.Queue[str] = queue.Queue()
        self._reader = threading.Thread(target=self._drain, daemon=True)
        self._reader.start()

    def _drain(self) -> None:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            self.lines.put(line)

    def line_starting(self, prefix: str, timeout_s: float) -> str:
        try:
            while not (line := self.lines.get(timeout=timeout_s)).startswith(prefix):
                pass
        except queue.Empty:
            raise AssertionError(f"no line {prefix!r} in {timeout_s} s; log:\n{self.log_path.read_text()}") from None
        return line

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
        self.process.wait(timeout=10)
        self._reader.join(timeout=10)
        if self.process.stdout is not None:
            self.process.stdout.close()
        self._log.close()


@pytest.fixture
def hub_with_nodes(tmp_path: Path) -> Iterator[tuple[str, Path]]:
    """A real hub on random ports and three simulated arc3 nodes; yields the hub's HTTP URL and the log folder."""
    processes: list[Process] = []
    try:
        hub = Process(["-m", "mocap_hub", "serve", "--zmq-endpoint", "tcp://127.0.0.1:0", "--http-port", "0",
                       "--output-rate", "30", "--recordings-dir", str(tmp_path / "rec"), "--log-level", "warning"],
                      tmp_path / "hub.log")
        processes.append(hub)
        fields = dict(part.split("=", 1) for part in hub.line_starting(READY_PREFIX, STARTUP_S).split()[2:])
        for n in (1, 2, 3):
            source = f"sim:arc3/{n}?preset=ideal&seed=4&scenario=static"
            processes.append(Process(["-m", "mocap_node", "run", "--source", source, "--hub", fields["zmq"],
                                      "--log-level", "warning"], tmp_path / f"node{n}.log"))
        yield fields["http"], tmp_path
    finally:
        for process in processes:
            process.stop()


def _get(url: str) -> Any:
    with urllib.request.urlopen(url, timeout=5) as response:
        return json.loads(response.read())


def _wait(page: Any, condition: str, timeout_ms: float, http_url: str, logs: Path) -> Any:
    """Wait for a JavaScript condition and return its (JSON) value; on timeout fail with what the page and the
    hub show."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    try:
        return page.wait_for_function(condition, timeout=timeout_ms).json_value()
    except PlaywrightTimeout:
        viewer = page.evaluate("() => window.mocapViewer && {connected: window.mocapViewer.connected, "
                               "ticks: window.mocapViewer.ticks, frames: window.mocapViewer.frames, "
                               "sensors: window.mocapViewer.sensors, persons: window.mocapViewer.persons.length}")
        try:
            sensors: list[Any] = [(s["id"], s["state"], s["rate_hz"]) for s in _get(http_url + "/api/sensors")]
            status = _get(http_url + "/api/status")
            sensors.append({k: status.get(k) for k in ("ticks", "tick_errors", "persons")})
        except OSError as exc:
            sensors = [repr(exc)]
        tails = "".join(f"\n--- {p.name}:\n" + "".join(p.read_text().splitlines(keepends=True)[-15:])
                        for p in sorted(logs.glob("*.log")))
        pytest.fail(f"{condition} not true within {timeout_ms / 1000:.0f} s; page: {viewer}; hub sensors: {sensors}"
                    f"{tails}")


#: the page's state when a person (with most joints known) is drawn, else null; read in one go so it cannot change
#: half way
SAMPLE = """() => {{
  const v = window.mocapViewer;
  const person = v.persons.find((p) => ({person}) && p.joints_m.filter((j) => j.every((x) => x !== null)).length >= 15);
  return person && {until} ? {{ticks: v.ticks, frames: v.frames, person: person}} : null;
}}"""


def _pixels(png: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)


def test_viewer_draws_the_moving_skeleton_and_lists_the_sensors(hub_with_nodes: tuple[str, Path]) -> None:
    from playwright.sync_api import sync_playwright

    http_url, logs = hub_with_nodes
    ARTIFACTS.mkdir(exist_ok=True)
    outside: list[str] = []
    errors: list[str] = []
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 720})
            page.on("request", lambda r: None if r.url.startswith((http_url, "ws://" + http_url[7:]))
                    else outside.append(r.url))
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.goto(http_url + "/")

            # The panel lists the three sensors, and a fused person is drawn.
            _wait(page, "() => window.mocapViewer && window.mocapViewer.sensors.length === 3", SENSORS_MS, http_url, logs)
            first = _wait(page, SAMPLE.format(person="true", until="v.frames > 2"), SENSORS_MS, http_url, logs)
            sensors = sorted(s["id"] for s in _get(http_url + "/api/sensors"))
            assert sorted(page.evaluate("() => window.mocapViewer.sensors")) == sensors
            assert sorted(page.locator("#sensors .sensor .id").all_inner_texts()) == sensors
            assert page.locator("#connection").inner_text() == "connected"
            # The frusta open with each sensor's own field of view, as its node said (arc3: Kinect v1, 57 x 43 deg),
            # learnt from /api/sensors with the status poll.
            assert {s["fov_deg"][0] for s in _get(http_url + "/api/sensors")} == {57.0}
            frusta = _wait(page, "() => { const f = window.mocapViewer.frusta; "
                                 "return Object.keys(f).length === 3 && Object.values(f).every(d => d[0] === 57) && f; }",
                           SENSORS_MS, http_url, logs)
            assert sorted(frusta) == sensors and {tuple(d) for d in frusta.values()} == {(57.0, 43.0)}

            # Two screenshots some ticks apart: the joints moved, so did the pixels. (The fused person may be re-found
            # under a new id in between, so the second sample takes whoever is drawn.)
            shot_1 = page.screenshot(path=str(ARTIFACTS / "viewer-1.png"))
            later = f"v.ticks >= {first['ticks'] + TICKS_APART} && v.frames > {first['frames'] + 2}"
            second = _wait(page, SAMPLE.format(person="true", until=later), 20_000,
                           http_url, logs)
            shot_2 = page.screenshot(path=str(ARTIFACTS / "viewer-2.png"))

            def joints(sample: dict[str, Any]) -> np.ndarray:
                return np.array(sample["person"]["joints_m"], dtype=np.float64)  # null -> NaN

            moved_m = np.nanmax(np.linalg.norm(joints(second) - joints(first), axis=1))
            assert moved_m > MOVED_M, f"the skeleton moved only {moved_m * 1000:.1f} mm"
            scene_width = page.evaluate("() => document.getElementById('scene').clientWidth")
            diff = np.abs(_pixels(shot_2) - _pixels(shot_1))[:, :scene_width]
            changed = float((diff.max(axis=2) > 30).mean())
            assert changed > 0.001, f"only {changed:.4%} of the 3D view's pixels changed"

            # The plain-skeleton toggle changes the picture too.
            page.uncheck("#show-mannequin")
            page.evaluate("() => new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")
            page.screenshot(path=str(ARTIFACTS / "viewer-plain.png"))

            # Record: start, the API has it running, stop, the file is listed as finished.
            page.click("#record")
            _wait(page, "() => document.getElementById('record').dataset.recording === 'true'", 10_000, http_url, logs)
            assert _get(http_url + "/api/status")["recording"] is not None
            page.click("#record")
            _wait(page, "() => document.getElementById('record').dataset.recording === 'false'", 10_000, http_url, logs)
            recordings = _get(http_url + "/api/recordings")
            assert len(recordings) == 1 and recordings[0]["state"] == "finished"

            # Recalibrate one sensor from its panel: the hub says so.
            page.locator(f"#sensors .sensor[data-sensor='{sensors[1]}'] .recalibrate").click()
            _wait(page, f"() => document.getElementById('message').textContent === 'recalibrating {sensors[1]}'",
                  10_000, http_url, logs)
        finally:
            browser.close()
    assert outside == [], f"the page fetched from outside the hub: {outside}"
    assert errors == [], f"errors in the page: {errors}"
