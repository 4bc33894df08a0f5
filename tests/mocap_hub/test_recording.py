"""Recording: write and read back, a crash mid-recording (truncated file) readable up to the last chunk, the
periodic flush, offline replay through the real engine reproducing the live fused output, JSON Lines export."""

from __future__ import annotations

import io
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from mocap_hub.cli import main as hub_main
from mocap_hub.config import HubConfig
from mocap_hub.offline import hello_for, node_frame
from mocap_hub.recording import Recorder, RecordingReader, fuse_recording, replay
from mocap_hub.service import HubService, create_engine
from mocap_node.sim import SimulatedRoom
from shared import protocol

HUB_OFFSET_NS = 7_000_000_000  # the hub's clock is the room's plus this
ONE_WAY_NS = 200_000


def _record_session(tmp_path: Path, duration_s: float = 3.0, **settings: object) -> tuple[Path, HubService]:
    """A hub session driven offline on a fake clock: three simulated sensors' HELLOs, clock pongs and frames
    through ingest as wire bytes, ticks at 30 Hz, everything recorded from before the first HELLO."""
    clock = [HUB_OFFSET_NS]
    config = HubConfig(zmq_endpoint="tcp://127.0.0.1:0", recordings_dir=str(tmp_path), **settings)  # type: ignore[arg-type]
    service = HubService(config, create_engine(config, now_ns=lambda: clock[0]), now_ns=lambda: clock[0])
    service.recordings.start("live")
    room = SimulatedRoom("arc3", scenario="turntable", preset="typical", seed=5)
    topologies = {s: room.sensor_info(s).topology for s in room.sensor_ids}

    def deliver(sensor_id: str, message: protocol.Message, t_hub_ns: int) -> None:
        clock[0] = t_hub_ns
        service.ingest.receive([sensor_id.encode(), *protocol.encode(message)], t_hub_ns)

    for sensor_id in room.sensor_ids:
        deliver(sensor_id, hello_for(room, sensor_id), clock[0])
    # Events in hub-time order: pongs every 100 ms, frames at their delivery time, ticks at 30 Hz.
    events: list[tuple[int, int, object]] = []
    t_end_true = round(duration_s * 1e9)
    for sensor_id in room.sensor_ids:
        node_clock = room.sensor_clock(sensor_id)
        for ping_id, t_true in enumerate(range(0, t_end_true, 100_000_000)):
            t_node = int(node_clock.node_from_true(np.array([t_true + ONE_WAY_NS]))[0])
            pong = protocol.ClockPong(sensor_id, ping_id, t_true + HUB_OFFSET_NS, t_node, t_node + 10_000)
            events.append((t_true + 2 * ONE_WAY_NS + HUB_OFFSET_NS, 0, pong))
    seq = dict.fromkeys(room.sensor_ids, 0)
    for sensor_frame, t_deliver_true in room.run(duration_s):
        seq[sensor_frame.sensor_id] += 1
        message = node_frame(sensor_frame, seq[sensor_frame.sensor_id], topologies[sensor_frame.sensor_id])
        events.append((t_deliver_true + HUB_OFFSET_NS, 1, message))
    period_ns = round(1e9 / 30)
    events.extend((t, 2, None) for t in range(HUB_OFFSET_NS + period_ns, HUB_OFFSET_NS + t_end_true, period_ns))
    for t_hub, kind, message in sorted(events, key=lambda e: (e[0], e[1])):
        if kind == 2:
            clock[0] = t_hub
            service.tick_once(t_hub)
        else:
            assert isinstance(message, protocol.ClockPong | protocol.Frame)
            deliver(message.sensor_id, message, t_hub)
    recorder, _ = service.recordings.stop()
    recorder.close()
    return recorder.path, service


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, HubService]:
    return _record_session(tmp_path_factory.mktemp("recording"))


def test_a_recording_reads_back_whole(session: tuple[Path, HubService]) -> None:
    path, service = session
    reader = RecordingReader(path)
    messages = list(reader.messages())
    assert reader.truncated is None
    assert reader.metadata["mocap-hub"]["version"] and "config" in reader.metadata["mocap-hub"]
    packets = [m for m in messages if m.kind == "packet"]
    fused = [m for m in messages if m.kind == "fused"]
    assert {m.sensor_id for m in packets} == {"1", "2", "3"} or len({m.sensor_id for m in packets}) == 3
    assert len(packets) == service.ingest.messages  # every received message, as wire bytes
    assert [m.sequence for m in fused] == list(range(1, service.seq + 1))
    first_frame = next(m for m in packets if m.type == b"FRAME")
    decoded = protocol.decode([first_frame.type, first_frame.data])
    assert isinstance(decoded, protocol.Frame) and decoded.sensor_id == first_frame.sensor_id
    last = fused[-1].json()
    assert last["type"] == "skeleton" and last["persons"] and "skeletons" in last["sensors"][0]
    log_times = [m.log_time_ns for m in messages]
    assert log_times == sorted(log_times)  # file order is the order things happened


def test_a_truncated_recording_reads_up_to_the_last_complete_chunk(session: tuple[Path, HubService],
                                                                    tmp_path: Path) -> None:
    path, _ = session
    whole = list(RecordingReader(path).messages())
    data = path.read_bytes()
    counts = []
    for fraction in (0.3, 0.6, 0.9):
        cut = tmp_path / f"cut-{fraction}.mcap"
        cut.write_bytes(data[: int(len(data) * fraction)])
        reader = RecordingReader(cut)
        partial = list(reader.messages())
        assert reader.truncated is not None
        assert 0 < len(partial) < len(whole)
        assert [m.data for m in partial] == [m.data for m in whole[: len(partial)]]  # a clean prefix
        counts.append(len(partial))
    assert counts == sorted(counts)


def test_a_running_recording_is_on_disk_after_each_flush(tmp_path: Path) -> None:
    recorder = Recorder(tmp_path / "open.mcap", flush_period_s=0.05)
    try:
        for i in range(100):
            recorder.write_packet(1_000 + i, b"k1", b"HEARTBEAT", b"x" * 50)
        recorder.flushed.clear()
        assert recorder.flushed.wait(5)
        # the file is still open (as if the hub crashed now): what was flushed reads back
        crashed = tmp_path / "crashed.mcap"
        shutil.copy(recorder.path, crashed)
        reader = RecordingReader(crashed)
        assert len(list(reader.messages())) == 100 and reader.truncated is not None
    finally:
        recorder.close()
    assert len(list(RecordingReader(tmp_path / "open.mcap").messages())) == 100


def test_replay_reproduces_the_live_fused_output(session: tuple[Path, HubService]) -> None:
    path, _ = session
    _assert_replay_reproduces(path)


def _assert_replay_reproduces(path: Path) -> None:
    recorded = [m.json() for m in RecordingReader(path).messages() if m.kind == "fused"]
    out = io.StringIO()
    ticks = fuse_recording(path, json_lines=out)
    replayed = [json.loads(line) for line in out.getvalue().splitlines()]
    assert ticks == len(recorded) == len(replayed)
    with_persons = [i for i, m in enumerate(recorded) if m["persons"]]
    assert len(with_persons) > len(recorded) // 2
    for live, offline in zip(recorded, replayed, strict=True):
        assert offline["seq"] == live["seq"] and offline["t_tick_ns"] == live["t_tick_ns"]
        assert [p["id"] for p in offline["persons"]] == [p["id"] for p in live["persons"]]
        for p_live, p_offline in zip(live["persons"], offline["persons"], strict=True):
            got = np.array(p_offline["joints_m"], dtype=float)
            want = np.array(p_live["joints_m"], dtype=float)
            np.testing.assert_allclose(got, want, atol=1e-5, equal_nan=True)
            assert p_offline["lead_sensor"] == p_live["lead_sensor"]
        assert [s["calibration"] for s in offline["sensors"]] == [s["calibration"] for s in live["sensors"]]
    assert any(s["calibration"]["state"] == "locked" for s in recorded[-1]["sensors"])


def test_replay_with_other_settings_and_a_new_rate(session: tuple[Path, HubService], tmp_path: Path) -> None:
    path, _ = session
    out = tmp_path / "table.mcap"
    assert hub_main(["fuse", str(path), "--merge-mode", "table", "--output-rate", "15", "--out", str(out)]) == 0
    messages = list(RecordingReader(out).messages())
    fused = [m for m in messages if m.kind == "fused"]
    live_fused = [m for m in RecordingReader(path).messages() if m.kind == "fused"]
    assert len(fused) == pytest.approx(len(live_fused) / 2, abs=2)
    assert sum(m.kind == "packet" for m in messages) == sum(m.kind == "packet" for m in RecordingReader(path).messages())
    with pytest.raises(ValueError, match="not engine settings"):
        next(replay(path, {"http_port": 1}))


def test_fuse_replays_with_another_ray_bias(session: tuple[Path, HubService],
                                            capsys: pytest.CaptureFixture[str]) -> None:
    """The recording says the hub's ray bias (20 mm, recorded as a setting); `fuse --ray-bias 0` replays without
    it: the fused joints move by about that much (the views nearer their sensors), the person stays."""
    path, hub = session
    assert hub.engine.config.ray_bias_mm == 20.0
    live = [m.json() for m in RecordingReader(path).messages() if m.kind == "fused"]
    assert hub_main(["fuse", str(path), "--ray-bias", "0", "--json"]) == 0
    replayed = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    moved = [np.linalg.norm(np.array(b["persons"][0]["joints_m"], dtype=float)
                            - np.array(a["persons"][0]["joints_m"], dtype=float), axis=-1).mean()
             for a, b in zip(live, replayed, strict=True) if a["persons"] and b["persons"]]
    assert len(moved) > len(live) // 2 and 0.01 < float(np.median(moved)) < 0.04


def test_fuse_refuses_potential_references_the_recording_does_not_have(
    session: tuple[Path, HubService], capsys: pytest.CaptureFixture[str]
) -> None:
    # (it once fused every tick with every sensor uncalibrated and no person, exit 0)
    path, _ = session
    assert hub_main(["fuse", str(path), "--json", "--potential-references", "k1,zz"]) == 2
    assert "['zz'] not in" in capsys.readouterr().err


def test_sensor_ids_come_from_the_summary_or_from_the_messages(session: tuple[Path, HubService],
                                                                tmp_path: Path) -> None:
    """A finished recording's sensors from its summary; cut (no summary), from reading its messages: the same."""
    path, _ = session
    everything = {m.sensor_id for m in RecordingReader(path).messages() if m.kind == "packet"}
    assert len(everything) == 3 and RecordingReader(path).sensor_ids() == everything
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size * 3 // 4])
    reader = RecordingReader(cut)
    assert reader.sensor_ids() == everything and reader.truncated is not None  # (read to its cut end)


def test_export_to_json_lines(session: tuple[Path, HubService], tmp_path: Path) -> None:
    path, _ = session
    out = tmp_path / "frames.jsonl"
    assert hub_main(["export", str(path), "--jsonl", str(out)]) == 0
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    sensors = [line for line in lines if line["type"] == "sensor"]
    frames = [line for line in lines if line["type"] == "frame"]
    assert len(sensors) == 3 and {s["topology"] for s in sensors} == {"uniform"}
    recorded = sum(m.type == b"FRAME" for m in RecordingReader(path).messages() if m.kind == "packet")
    assert len(frames) == recorded
    body = next(f["bodies"][0] for f in frames if f["bodies"])
    assert len(body["joints_m"]) == 20 and len(body["states"]) == 20
    spine = np.array(body["joints_m"][1], dtype=float)
    assert 0.5 < np.linalg.norm(spine) < 8.0  # metres from the sensor, in its own frame
    # What the export writes, the import format's own reader takes whole (an unknown joint once went out as
    # [null, null, null], which it refuses), with the sensors' tilt, field of view and depth range (once dropped).
    from shared.readers.jsonl import read_jsonl

    refused: list[object] = []
    records = list(read_jsonl(out, on_error=refused.append))
    # (this offline session's node clocks start half a second either side of zero, and the format refuses
    # t_ns < 0: the export shifts every time by one constant; test_recording_damage.py checks the shift)
    assert refused == []
    assert sum(r.__class__.__name__ == "FrameRecord" for r in records) == len(frames)
    hellos = {m.sensor_id: protocol.decode([m.type, m.data]) for m in RecordingReader(path).messages()
              if m.kind == "packet" and m.type == b"HELLO"}
    for line in sensors:
        hello = hellos[line["sensor"]]
        assert isinstance(hello, protocol.Hello) and hello.fov_deg is not None
        assert line["fov_deg"] == list(hello.fov_deg)
        assert ("tilt_deg" in line) == (hello.tilt_deg is not None)


def test_an_unknown_joint_exports_as_null(tmp_path: Path) -> None:
    from skeletons import standing_skeleton

    from shared.packets import pack_body
    from shared.readers.jsonl import read_jsonl
    from shared.topology import UNIFORM, JointStatus

    joints = standing_skeleton(root=(0.0, 1.0, 2.5))
    status = np.full(20, JointStatus.TRACKED, dtype=np.int8)
    hand = UNIFORM.index("HandLeft")
    joints[hand], status[hand] = np.nan, JointStatus.UNKNOWN
    hello = protocol.Hello("node", "k1", "simulated", "uniform", "t", tilt_deg=(-5.0, 0.0), fov_deg=(57.0, 43.0))
    frame = protocol.Frame("k1", 1, 1_000_000_000, (pack_body(0, joints, status),), tilt_deg=(-5.0, 0.5))
    recorder = Recorder(tmp_path / "one.mcap")
    for message in (hello, frame):
        recorder.write_packet(1, b"k1", *protocol.encode(message))
    recorder.close()
    out = tmp_path / "one.jsonl"
    assert hub_main(["export", str(recorder.path), "--jsonl", str(out)]) == 0
    sensor_line, frame_line = (json.loads(line) for line in out.read_text().splitlines())
    assert sensor_line["tilt_deg"] == [-5.0, 0.0] and sensor_line["fov_deg"] == [57.0, 43.0]
    assert frame_line["tilt_deg"] == [-5.0, 0.5] and frame_line["bodies"][0]["joints_m"][hand] is None
    refused: list[object] = []
    records = list(read_jsonl(out, on_error=refused.append))
    assert refused == [] and len(records) == 2


def test_a_replay_leaves_the_hubs_calibration_file_alone(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # The recording names the live hub's calibration file among its settings; a replay that loaded and saved it
    # would put its own results in place of the hub's, which the hub loads at its next start.
    live_file = tmp_path / "calibration.json"
    path, _ = _record_session(tmp_path, duration_s=2.0, calibration_path=str(live_file))
    assert live_file.exists()  # the live hub saved its calibration as it converged
    live_file.unlink()
    assert hub_main(["fuse", str(path), "--json"]) == 0
    assert '"persons"' in capsys.readouterr().out
    assert not live_file.exists()
    own_file = tmp_path / "replay-calibration.json"
    assert hub_main(["fuse", str(path), "--json", "--calibration-path", str(own_file)]) == 0
    assert own_file.exists() and not live_file.exists()  # a file of its own when asked for one


def test_the_commands_refuse_what_is_not_a_recording(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from shared.errors import ReaderError

    garbage, other = tmp_path / "garbage.mcap", tmp_path / "other.mcap"
    garbage.write_bytes(b"# not a recording\n" * 10)
    other.write_bytes(b"PK\x03\x04")  # a zip: shorter than the magic, and not a piece of it
    for bad in (garbage, other):
        with pytest.raises(ReaderError, match="not an MCAP recording"):
            next(RecordingReader(bad).messages())
        assert hub_main(["fuse", str(bad), "--json"]) == 2
        assert "not an MCAP recording" in capsys.readouterr().err
        assert hub_main(["export", str(bad), "--jsonl", str(tmp_path / "out.jsonl")]) == 2
        assert "not an MCAP recording" in capsys.readouterr().err
    assert hub_main(["fuse", str(tmp_path), "--json"]) == 1  # a folder: the system's reason, one line
    assert "directory" in capsys.readouterr().err.lower()


def test_fuse_refuses_an_output_rate_below_1_hz(session: tuple[Path, HubService],
                                                capsys: pytest.CaptureFixture[str]) -> None:
    path, _ = session
    for rate in ("0.5", "1e-300", "-1"):
        assert hub_main(["fuse", str(path), "--json", "--output-rate", rate]) == 2
        err = capsys.readouterr().err
        assert "output_rate_hz" in err and "Traceback" not in err


def test_fuse_into_a_pipe_that_closes_early_ends_quietly(session: tuple[Path, HubService]) -> None:
    import subprocess
    import sys

    path, _ = session
    process = subprocess.Popen([sys.executable, "-m", "mocap_hub", "fuse", str(path), "--json"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert process.stdout is not None and process.stderr is not None
    assert process.stdout.readline().startswith(b"{")  # `| head -1`: one line, then the reader is gone
    process.stdout.close()
    err = process.stderr.read().decode()
    process.stderr.close()
    assert process.wait(timeout=60) == 0 and "Traceback" not in err and "Broken pipe" not in err, err


def test_a_recording_started_with_the_hub_replays_from_the_calibration_it_loaded(tmp_path: Path) -> None:
    # The live hub loaded its calibration file before any sensor joined; the recording, started with it, holds
    # that calibration in its snapshot (the replay reads no file), and the replay starts from it as the hub did.
    calibration = tmp_path / "calibration.json"
    _record_session(tmp_path / "first", duration_s=5.0, calibration_path=str(calibration))
    loaded = json.loads(calibration.read_text())
    assert sum(entry["state"] == "locked" for entry in loaded["sensors"].values()) >= 2
    path, _ = _record_session(tmp_path / "second", duration_s=2.0, calibration_path=str(calibration))
    snapshot = next(m.json() for m in RecordingReader(path).messages() if m.kind == "event")
    assert snapshot["event"] == "snapshot" and snapshot["calibration_document"]["sensors"].keys() == loaded["sensors"].keys()
    first = next(m.json() for m in RecordingReader(path).messages() if m.kind == "fused" and m.json()["persons"])
    assert any(s["calibration"]["state"] == "locked" for s in first["sensors"])  # calibrated from the first ticks
    _assert_replay_reproduces(path)


def test_an_older_recordings_settings_survive_one_that_todays_checks_refuse() -> None:
    from mocap_hub.recording import _recorded_engine_options

    config = {"output_rate_hz": 0.5, "merge_mode": "table", "flip_repair": False}  # 0.5 Hz: refused since 1 Hz
    options = _recorded_engine_options({"mocap-hub": {"config": json.dumps(config)}})
    assert options["merge_mode"] == "table" and options["flip_repair"] is False  # (all dropped, once)
    assert options["output_rate_hz"] == 30.0 and options["calibration_path"] is None
    # Made before the hub corrected the trackers' ray bias: it fused without, so the replay does too.
    assert options["ray_bias_mm"] == 0.0
    recorded = _recorded_engine_options({"mocap-hub": {"config": json.dumps({**config, "ray_bias_mm": 35.0})}})
    assert recorded["ray_bias_mm"] == 35.0


def test_a_recording_killed_at_its_start_is_readable(tmp_path: Path) -> None:
    # The header is on disk as soon as the recording starts (it once waited for the writer's first flush, ~1 s):
    # a hub killed then leaves an MCAP file; an empty file (killed even earlier) reads as one with no messages.
    recorder = Recorder(tmp_path / "early.mcap", metadata={"note": "x"})
    copy = tmp_path / "copy.mcap"
    shutil.copyfile(recorder.path, copy)  # what a kill now would leave
    recorder.close()
    reader = RecordingReader(copy)
    assert list(reader.messages()) == [] and reader.metadata["mocap-hub"]["note"] == "x"
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    reader = RecordingReader(empty)
    assert list(reader.messages()) == [] and reader.truncated is not None and "empty" in reader.truncated
    assert hub_main(["fuse", str(empty), "--json"]) == 0


_FILLS_THE_DISK = """
import random, resource, sys
from mocap_hub.recording import Recorder, RecordingReader
limit = int(sys.argv[2])
if limit:  # a small disk: a write past it fails (EFBIG)
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
# Messages 1 s apart close a chunk each in the recorded-time flush; 1 ns apart only full chunks (512 KiB) do.
recorder = Recorder(sys.argv[1], flush_period_s=10.0)
step_ns, data = int(sys.argv[3]), random.Random(1)
for k in range(600):  # 4.8 MB, incompressible
    recorder.write_packet(k * step_ns, b"k1", b"FRAME", data.randbytes(8000))
recorder.close()
readable = sum(1 for _ in RecordingReader(sys.argv[1]).messages())
print(recorder.messages, readable, type(recorder.error).__name__, *(end for end, _ in recorder._chunks._ends))
"""


def _fill_the_disk(path: Path, limit: int, step_ns: int) -> tuple[int, int, str, list[int]]:
    """(messages the recorder claims, messages the file holds, its error's type, where its chunks end)."""
    import subprocess
    import sys

    result = subprocess.run([sys.executable, "-c", _FILLS_THE_DISK, str(path), str(limit), str(step_ns)], capture_output=True,
                            text=True, timeout=120, cwd=Path(__file__).resolve().parents[2])
    assert result.returncode == 0, result.stderr
    claimed, readable, error, *ends = result.stdout.split()
    return int(claimed), int(readable), error, [int(end) for end in ends]


@pytest.mark.parametrize("step_ns", [1, 1_000_000_000], ids=["full chunks", "flushed chunks"])
def test_a_recording_the_disk_stopped_counts_what_it_holds(tmp_path: Path, step_ns: int) -> None:
    """However the disk cuts the file, the recorder claims exactly the messages the file holds: messages in full
    chunks the writer closed itself (it once claimed none of them until the next periodic flush: 0 of 173), a chunk
    whose message index did not fit (the reader reads it; it once was not counted: 709 claimed of 840), and none
    of a chunk cut short (it once claimed 132 of 66)."""
    claimed, readable, error, ends = _fill_the_disk(tmp_path / "whole.mcap", 0, step_ns)
    assert (claimed, readable, error) == (600, 600, "NoneType") and len(ends) >= 8
    for limit in (2 << 20, ends[1] + 20, ends[1] - 20, ends[0] + 1):
        claimed, readable, error, _ = _fill_the_disk(tmp_path / f"full{limit}.mcap", limit, step_ns)
        assert error == "OSError" and 0 < readable < 600, (limit, readable, error)
        assert claimed == readable, limit


def test_a_replay_refuses_the_sensors_the_live_hub_refused(tmp_path: Path) -> None:
    # The HELLOs are recorded as packets before ingest judges them: a replay with the default max_sensors once took
    # the third sensor that a hub with max_sensors = 2 had refused.
    path, service = _record_session(tmp_path, duration_s=1.0, max_sensors=2)
    live = sorted(service.ingest.sensors)
    assert len(live) == 2
    replayed = {view.sensor_id for _, tick in replay(path) if tick is not None for view in tick[2].sensors}
    assert sorted(replayed) == live
