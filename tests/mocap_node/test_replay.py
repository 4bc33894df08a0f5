"""Replay of JSON Lines import files (one sensor of several, a corrupt line skipped), NTU files and the shipped
KinectMultiTrack recording, paced on an injected clock or as fast as possible."""

from __future__ import annotations

import gzip
import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest

from mocap_node.sources.base import SensorFrame, SkeletonSource
from mocap_node.sources.registry import SHIPPED_REPLAYS
from mocap_node.sources.replay import JsonlReplaySource, NtuReplaySource, list_sensors
from shared.topology import KINECT_V2

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
TWO_SENSORS = FIXTURES / "replay_two_sensors.jsonl"
NTU_FIXTURE = FIXTURES / "ntu_two_bodies.skeleton"  # H2's NTU fixture, written in the dataset's real format
CORRUPT_LINE = 9
T0_NS = 1_700_000_000_000_000_000


class FakeClock:
    """now_ns and sleep for paced replay: sleeping moves the clock, and the sleeps are recorded."""

    def __init__(self, start_ns: int) -> None:
        self.t_ns = start_ns
        self.sleeps_s: list[float] = []

    def now_ns(self) -> int:
        return self.t_ns

    async def sleep(self, seconds: float) -> None:
        self.sleeps_s.append(seconds)
        self.t_ns += round(seconds * 1e9)


async def collect(source: SkeletonSource, limit: int = 100_000) -> list[SensorFrame]:
    frames = []
    async for frame in source:
        frames.append(frame)
        if len(frames) >= limit:
            break
    await source.aclose()
    return frames


def _file_lines() -> list[dict[str, object] | None]:
    records: list[dict[str, object] | None] = []
    for line in TWO_SENSORS.read_text().splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            records.append(None)
    return records


def test_list_sensors() -> None:
    sensors = list_sensors(TWO_SENSORS)
    assert [s.info.sensor_id for s in sensors] == ["k1", "k2"]
    assert [s.info.topology for s in sensors] == ["kinect_v1", "kinect_v2"]


async def test_one_sensor_of_a_file_fast_with_a_corrupt_line_skipped(
    caplog: pytest.LogCaptureFixture,
) -> None:
    source = JsonlReplaySource(TWO_SENSORS, "k1", pace="fast")
    assert isinstance(source, SkeletonSource) and source.info.model == "kinect_v1"
    with caplog.at_level(logging.WARNING, logger="mocap_node.sources.replay"):
        frames = await collect(source)

    want = [r for r in _file_lines() if r is not None and r["type"] == "frame" and r["sensor"] == "k1"]
    assert len(frames) == len(want) == 4  # five k1 frames in the file, one of them corrupt
    assert [f.t_capture_ns for f in frames] == [r["t_ns"] for r in want]  # fast: the file's own times
    assert [len(f.bodies) for f in frames] == [1, 1, 0, 1]
    body = frames[0].bodies[0]
    want_body = want[0]["bodies"][0]  # type: ignore[index]
    np.testing.assert_allclose(body.joints_m, want_body["joints_m"])
    np.testing.assert_array_equal(body.status, want_body["states"])
    assert body.joints_m.shape == (20, 3) and body.status.dtype == np.int8 and body.body_id == 1

    assert source.stats.bad_lines == 1 and source.stats.frames == 4
    error = source.stats.errors[0]
    assert error.line == CORRUPT_LINE and str(error).startswith(
        f"{TWO_SENSORS}:{CORRUPT_LINE}: not valid JSON"
    )
    assert any(f"{TWO_SENSORS}:{CORRUPT_LINE}:" in r.getMessage() for r in caplog.records)


async def test_realtime_pacing_shifts_the_time_base_to_the_host_clock() -> None:
    clock = FakeClock(start_ns=5_000_000_000)
    source = JsonlReplaySource(TWO_SENSORS, "k2", pace="realtime", now_ns=clock.now_ns, sleep=clock.sleep)
    frames = await collect(source)
    file_times = [
        r["t_ns"] for r in _file_lines() if r is not None and r["type"] == "frame" and r["sensor"] == "k2"
    ]
    # the anchor is the file's first frame line (k1's, 5 ms before k2's first frame)
    want = [5_000_000_000 + int(t) - T0_NS for t in file_times]  # type: ignore[call-overload]
    assert [f.t_capture_ns for f in frames] == want
    assert [len(f.bodies) for f in frames] == [1, 1, 1, 2, 1]
    assert clock.t_ns == want[-1]  # each frame was yielded when its time came, not before
    assert sum(clock.sleeps_s) == pytest.approx((want[-1] - 5_000_000_000) / 1e9)


async def test_two_sensors_given_one_start_stay_paired() -> None:
    clock = FakeClock(start_ns=0)
    start_ns = 42_000_000_000
    k1 = await collect(
        JsonlReplaySource(TWO_SENSORS, "k1", start_ns=start_ns, now_ns=clock.now_ns, sleep=clock.sleep)
    )
    k2 = await collect(
        JsonlReplaySource(TWO_SENSORS, "k2", start_ns=start_ns, now_ns=clock.now_ns, sleep=clock.sleep)
    )
    assert k1[0].t_capture_ns == start_ns
    assert k2[0].t_capture_ns - k1[0].t_capture_ns == 5_000_000  # the file's own offset between the sensors


async def test_loop_keeps_times_increasing() -> None:
    frames = await collect(JsonlReplaySource(TWO_SENSORS, "k2", pace="fast", loop=True), limit=12)
    times = np.array([f.t_capture_ns for f in frames])
    assert len(frames) == 12 and np.all(np.diff(times) > 0)
    # the whole file's span (k1's first frame to k2's last) plus one period, the same for every sensor
    span_ns = (T0_NS + 4 * 33_333_333 + 5_000_000) - T0_NS
    np.testing.assert_array_equal(times[5:10] - times[0:5], span_ns + 33_333_333)


def test_bad_choices_are_clear(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"holds sensors \['k1', 'k2'\]; choose one"):
        JsonlReplaySource(TWO_SENSORS)
    with pytest.raises(ValueError, match="no sensor 'k9'"):
        JsonlReplaySource(TWO_SENSORS, "k9")
    with pytest.raises(ValueError, match="pace"):
        JsonlReplaySource(TWO_SENSORS, "k1", pace="slow")
    with pytest.raises(FileNotFoundError):
        JsonlReplaySource(tmp_path / "missing.jsonl", "k1")


async def test_gzipped_file_replays_the_same(tmp_path: Path) -> None:
    packed = tmp_path / "two.jsonl.gz"
    with TWO_SENSORS.open("rb") as raw, gzip.open(packed, "wb") as out:
        shutil.copyfileobj(raw, out)
    plain = await collect(JsonlReplaySource(TWO_SENSORS, "k2", pace="fast"))
    gz = await collect(JsonlReplaySource(packed, "k2", pace="fast"))
    assert [f.t_capture_ns for f in gz] == [f.t_capture_ns for f in plain]
    np.testing.assert_array_equal(gz[3].bodies[1].joints_m, plain[3].bodies[1].joints_m)


async def test_a_gzipped_file_cut_short_replays_up_to_the_cut(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    # (a copy or a recording that did not finish: once an EOFError at open, a traceback)
    whole = SHIPPED_REPLAYS["kinectmultitrack"]
    cut = tmp_path / "cut.jsonl.gz"
    cut.write_bytes(whole.read_bytes()[: whole.stat().st_size // 2])
    assert {s.info.sensor_id for s in list_sensors(cut)} == {"kmt_front", "kmt_side"}
    full = await collect(JsonlReplaySource(whole, "kmt_front", pace="fast"))
    with caplog.at_level(logging.WARNING):
        part = await collect(JsonlReplaySource(cut, "kmt_front", pace="fast"))
    assert 0 < len(part) < len(full)
    assert [f.t_capture_ns for f in part] == [f.t_capture_ns for f in full[: len(part)]]
    assert any("ends early" in r.getMessage() for r in caplog.records), caplog.text


async def test_ntu_file_yields_its_frames_at_30_hz() -> None:
    source = NtuReplaySource(NTU_FIXTURE, pace="fast", t0_ns=1_000)
    assert source.info.topology == KINECT_V2.name and source.info.rate_hz == 30.0
    frames = await collect(source)
    assert [len(f.bodies) for f in frames] == [0, 1, 2, 1]
    assert [f.t_capture_ns for f in frames] == [1_000 + round(i * 1e9 / 30) for i in range(4)]
    first = frames[1].bodies[0]
    # the fixture's first joint line: -0.9685365 -0.1156682 3.310464 ... 2
    np.testing.assert_allclose(first.joints_m[0], [-0.9685365, -0.1156682, 3.310464])
    assert first.status[0] == 2 and first.joints_m.shape == (25, 3)
    assert [b.body_id for b in frames[2].bodies] == [0, 1]  # 64-bit tracking ids become 0, 1, ...


async def test_a_damaged_ntu_file_replays_the_frames_before_the_damage(tmp_path: Path,
                                                                      caplog: pytest.LogCaptureFixture) -> None:
    lines = NTU_FIXTURE.read_bytes().splitlines(keepends=True)
    damaged = tmp_path / "S001C001P001R001A001.skeleton"
    damaged.write_bytes(b"".join(lines[:-3]))  # the last body cut short
    with caplog.at_level(logging.WARNING):
        frames = await collect(NtuReplaySource(damaged, pace="fast"))
    assert [len(f.bodies) for f in frames] == [0, 1, 2]  # the whole file: 0, 1, 2, 1
    assert "before the damage" in caplog.text


async def test_shipped_kinectmultitrack_replays_two_sensors() -> None:
    path = SHIPPED_REPLAYS["kinectmultitrack"]
    sensors = {s.info.sensor_id: s for s in list_sensors(path)}
    assert set(sensors) == {"kmt_front", "kmt_side"}
    truth = np.array(sensors["kmt_side"].extra["truth_sensor_from_recorded"])
    assert truth.shape == (4, 4)
    np.testing.assert_allclose(truth[:3, :3] @ truth[:3, :3].T, np.eye(3), atol=1e-9)  # a rotation
    np.testing.assert_allclose(np.array(sensors["kmt_front"].extra["truth_sensor_from_recorded"]), np.eye(4))

    front = await collect(JsonlReplaySource(path, "kmt_front", pace="fast"))
    side = await collect(JsonlReplaySource(path, "kmt_side", pace="fast"))
    assert len(front) == len(side) == 1866
    assert [f.t_capture_ns for f in front] == [f.t_capture_ns for f in side]  # paired frames share an instant
    joints_front = np.stack([f.bodies[0].joints_m for f in front])
    joints_side = np.stack([f.bodies[0].joints_m for f in side])
    assert joints_front.shape == (1866, KINECT_V2.n_joints, 3)
    # sane joints: a person 1-4 m in front of the sensor, head above the feet
    assert np.all((joints_front[..., 2] > 0.5) & (joints_front[..., 2] < 4.5))
    head, foot = KINECT_V2.index("Head"), KINECT_V2.index("FootLeft")
    assert np.all(joints_front[:, head, 1] > joints_front[:, foot, 1] + 1.0)
    # undoing the known transform brings the side Kinect back onto the front one, to the recorder's ~12 cm
    recorded_side = (joints_side - truth[:3, 3]) @ truth[:3, :3]
    median_m = np.median(np.linalg.norm(recorded_side - joints_front, axis=-1))
    assert 0.05 < median_m < 0.20
    # the reference fit brings the torsos closer together than the recorder's own registration did
    fit = np.array(sensors["kmt_side"].extra["fit_world_from_sensor"])
    np.testing.assert_allclose(fit[:3, :3] @ fit[:3, :3].T, np.eye(3), atol=1e-6)
    torso = [
        KINECT_V2.index(n)
        for n in ("SpineBase", "SpineMid", "SpineShoulder", "ShoulderLeft", "ShoulderRight")
    ]
    fitted_side = joints_side[:, torso] @ fit[:3, :3].T + fit[:3, 3]
    fit_median_m = np.median(np.linalg.norm(fitted_side - joints_front[:, torso], axis=-1))
    recorded_median_m = np.median(np.linalg.norm(recorded_side[:, torso] - joints_front[:, torso], axis=-1))
    assert fit_median_m < 0.06 < recorded_median_m


async def test_a_looping_replay_whose_file_is_spoilt_fails_instead_of_ending(tmp_path: Path) -> None:
    # (it once ended "source ended", exit 0, so a supervisor that restarts on failure left the node down)
    from shared.errors import ReaderError

    path = tmp_path / "take.jsonl"
    shutil.copy(TWO_SENSORS, path)
    source = JsonlReplaySource(path, "k2", pace="fast", loop=True)
    frames = []
    with pytest.raises(ReaderError, match="looping replay"):
        async for frame in source:
            frames.append(frame)
            if len(frames) == 2:  # during the first pass: the next pass reads the spoilt file
                lines = path.read_text().splitlines()
                path.write_text("\n".join(lines[:1] + ["{not json"] * (len(lines) - 1)) + "\n")
    assert source.stats.loops >= 1 and len(frames) >= 2
    await source.aclose()
