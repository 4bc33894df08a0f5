"""`mocap-hub eval` end to end on short runs: the JSON keys, determinism for a seed, the replay path, plots and
the suite's report."""

from __future__ import annotations

import gzip
import json
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mocap_hub.cli import main
from mocap_hub.evaluation.report import format_table, plot_evaluation
from mocap_hub.evaluation.runner import SimulationSpec, engine_config, run_replay, run_simulation
from mocap_hub.evaluation.suite import REGENERATE, SuiteRun, run_suite

KMT = Path(str(resources.files("mocap_node.data").joinpath("kinectmultitrack.jsonl.gz")))


def _eval_json(tmp_path: Path, name: str, *args: str) -> dict[str, Any]:
    out = tmp_path / name
    assert main(["eval", *args, "--no-progress", "--json", str(out)]) == 0
    result: dict[str, Any] = json.loads(out.read_text())
    return result


def _standing_kinect_v1() -> np.ndarray:
    """(20, 3) a person standing, Kinect v1 joint order, facing the sensor (-Z), sensor frame, metres."""
    xs = [0, 0, 0, 0, -0.2, -0.3, -0.32, -0.33, 0.2, 0.3, 0.32, 0.33, -0.1, -0.11, -0.11, -0.11, 0.1, 0.11, 0.11, 0.11]
    ys = [-0.05, 0.15, 0.45, 0.65, 0.42, 0.15, -0.1, -0.18, 0.42, 0.15, -0.1, -0.18, -0.08, -0.5, -0.92, -0.98, -0.08,
          -0.5, -0.92, -0.98]  # fmt: skip
    zs = [0.0] * 13 + [-0.02, 0.0, -0.1, 0.0, -0.02, 0.0, -0.1]
    return np.stack([xs, ys, zs], axis=1).astype(float)


def _without_costs(summary: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in summary.items() if k != "cost_ms"}


@pytest.fixture(scope="module")
def short_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    tmp = tmp_path_factory.mktemp("eval")
    return _eval_json(tmp, "a.json", "--rig", "arc3", "--scenario", "static", "--preset", "ideal", "--seed", "3",
                      "--duration", "3", "--settle", "1")  # fmt: skip


def test_json_has_the_documented_keys(short_run: dict[str, Any]) -> None:
    s = short_run
    for key in ("schema", "kind", "input", "ticks", "frames", "reference_sensor", "accuracy", "per_yaw_bin",
                "reliability", "paper_5_3", "mirrored_frame_rate", "jitter_mps2", "bone_length_std_mm", "calibration",
                "paper_5_1", "clock", "id_swaps", "extra_person_ticks", "without_truth", "cost_ms", "sensors"):  # fmt: skip
        assert key in s, key
    assert s["kind"] == "simulation" and s["ticks"] == 90 and s["extra_person_ticks"] == 0
    assert set(s["sensors"]) == {"k1", "k2", "k3"}
    for sensor in s["sensors"].values():
        matrix = np.array(sensor["world_from_sensor"], dtype=float)
        assert matrix.shape == (4, 4)
        assert sensor["state"] in ("uncalibrated", "converging", "locked", "lost")
    anchor = s["sensors"][s["reference_sensor"]]
    np.testing.assert_allclose(np.array(anchor["world_from_sensor"], dtype=float)[3], [0, 0, 0, 1])
    for name in ("fused", "reference_alone", "best_single"):
        assert set(s["accuracy"][name]) == {"mpjpe_mm", "pck_10cm", "per_group_mm", "coverage", "missing_joints"}
        assert 0.0 <= s["accuracy"][name]["missing_joints"] <= 1.0
        assert len(s["per_yaw_bin"][name]["lo_deg"]) == 36
    # the ideal preset, face-on: the sensors alone are near-perfect, and so is the fused result
    assert s["accuracy"]["reference_alone"]["mpjpe_mm"] < 25.0
    assert s["accuracy"]["fused"]["mpjpe_mm"] < 60.0
    assert s["accuracy"]["best_single"]["mpjpe_mm"] <= s["accuracy"]["reference_alone"]["mpjpe_mm"] + 1e-6
    assert s["calibration"][s["reference_sensor"]]["anchor"] is True
    # what the first 2 s of (ideal) data allow: a batch fit onto the anchor within hundredths of a degree
    for sid, c in s["calibration"].items():
        if c["anchor"]:
            assert "batch_fit_2s" not in c
            continue
        fit = c["batch_fit_2s"]
        assert fit["joint_pairs"] > 200, sid
        assert fit["rotation_error_deg"] < 0.05 and fit["translation_error_mm"] < 2.0, (sid, fit)
    assert s["clock"]["samples"] == 0  # nothing after 5 s in a 3 s run


def test_json_is_deterministic_for_a_seed(tmp_path: Path, short_run: dict[str, Any]) -> None:
    again = _eval_json(tmp_path, "b.json", "--rig", "arc3", "--scenario", "static", "--preset", "ideal", "--seed", "3",
                       "--duration", "3", "--settle", "1")  # fmt: skip
    assert _without_costs(again) == _without_costs(short_run)


def test_another_seed_gives_other_figures(tmp_path: Path, short_run: dict[str, Any]) -> None:
    other = _eval_json(tmp_path, "c.json", "--rig", "arc3", "--scenario", "static", "--preset", "ideal", "--seed", "4",
                       "--duration", "3", "--settle", "1")  # fmt: skip
    assert other["accuracy"] != short_run["accuracy"]


def test_json_to_stdout_puts_the_table_on_stderr(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["eval", "--rig", "pair30", "--scenario", "static", "--duration", "1.5", "--no-progress", "--json"]) == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    assert summary["input"]["rig"] == "pair30"
    assert "MPJPE fused" in captured.err


def test_bad_input_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["eval", "--rig", "no_such_rig", "--no-progress"]) in (1, 2)
    assert "no_such_rig" in capsys.readouterr().err


def test_plots_and_table_of_a_turning_actor(tmp_path: Path) -> None:
    evaluation = run_simulation(SimulationSpec("arc3", "turntable", duration_s=4.0, settle_s=1.0, seed=2),
                                engine_config(merge="table"))  # fmt: skip
    table = format_table(evaluation.summary)
    assert "reliability range fused" in table and "calibration k1" in table
    paths = plot_evaluation(evaluation, tmp_path, "t")
    assert {p.name for p in paths} >= {"t-yaw.png", "t-calibration.png", "t-mpjpe.png"}
    for path in paths:
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    bins = evaluation.summary["per_yaw_bin"]["fused"]
    settled = int(np.count_nonzero(evaluation.series["t_s"] >= 1.0))
    assert sum(bins["frames"]) == settled > 60


def test_replay_of_the_kinectmultitrack_file_reports_the_known_transform(tmp_path: Path) -> None:
    # the first seconds of the shipped two-Kinect file: the person stands still
    evaluation = run_replay([KMT], engine_config(potential_references=("kmt_front",)), max_duration_s=6.0)
    s = evaluation.summary
    assert s["kind"] == "replay" and s["reference_sensor"] == "kmt_front"
    # the frames replayed, not the file's 3732 (both sensors at about 28 Hz over the 6 s)
    assert 170 <= s["ticks"] <= 180 and 250 < s["frames"] < 400
    assert set(s["sensors"]) == {"kmt_front", "kmt_side"}
    side = s["known_transform"]["kmt_side"]
    assert side["final_rotation_error_deg"] is not None
    assert side["skeleton_fit_vs_known"]["rotation_error_deg"] is not None
    np.testing.assert_allclose(np.array(side["known_anchor_from_sensor"], dtype=float)[:3, 3],
                               -np.array([[0.766044443119, 0.0, 0.642787609687], [-0.056022631551, 0.996194698092,
                               0.066765172418], [-0.640341608769, -0.087155742748, 0.763129412738]]) @ [1.2, 0.1, 0.8],
                               atol=1e-6)  # fmt: skip
    agreement = s["without_truth"]["agreement"]
    assert agreement["kmt_front"]["samples"] > 0 and agreement["kmt_front"]["median_mm"] is not None
    assert "known transform kmt_side" in format_table(s)
    assert plot_evaluation(evaluation, tmp_path, "kmt")[0].name == "kmt-extrinsics.png"


def test_replay_of_a_jsonl_file_from_the_cli(tmp_path: Path) -> None:
    # a small import-format file: one sensor, one body drifting sideways, no known transform
    path = tmp_path / "one.jsonl.gz"
    lines = [json.dumps({"type": "sensor", "sensor": "a", "model": "kinect_v1", "topology": "kinect_v1", "rate_hz": 30})]
    rng = np.random.default_rng(7)
    base = _standing_kinect_v1()
    for k in range(60):
        joints = base + np.array([0.002 * k, 0.0, 2.0]) + rng.normal(0, 0.003, base.shape)
        lines.append(json.dumps({"type": "frame", "sensor": "a", "t_ns": 1_000_000_000 + k * 33_333_333,
                                 "bodies": [{"id": 0, "joints_m": np.round(joints, 5).tolist(), "states": [2] * 20}]}))  # fmt: skip
    with gzip.open(path, "wt") as handle:
        handle.write("\n".join(lines) + "\n")
    s = _eval_json(tmp_path, "r.json", "--replay", str(path))
    assert s["kind"] == "replay" and s["frames"] == 60
    assert s["sensors"]["a"]["world_from_sensor"][3] == [0.0, 0.0, 0.0, 1.0]
    assert s["known_transform"] == {}
    assert s["without_truth"]["person_coverage"] > 0.5
    assert s["without_truth"]["agreement"]["a"]["median_mm"] < 5.0  # one sensor agrees with itself


def test_suite_writes_a_report_with_the_regenerate_command(tmp_path: Path) -> None:
    runs = [SuiteRun("arc3-turntable-typical-robust", "arc3", "turntable", plots=True, duration_s=3.0)]
    report = run_suite(tmp_path, runs=runs, replay=False)
    text = report.read_text()
    assert REGENERATE in text
    assert "reliability range: arc3 at least +-110 deg" in text
    assert "**met**" in text or "**not met**" in text
    assert (tmp_path / "arc3-turntable-typical-robust-yaw.png").is_file()
    assert "arc3-turntable-typical-robust" in json.loads((tmp_path / "suite.json").read_text())


def test_replay_of_a_hub_recording(tmp_path: Path) -> None:
    """An MCAP recording as the hub writes it (HELLO and FRAME packets, fused-tick markers at 30 Hz), through
    mocap_hub.recording.replay: the agreement metrics and the final calibration of every sensor."""
    from mocap_hub.offline import hello_for, node_frame
    from mocap_hub.recording import Recorder
    from mocap_node.sim import SimulatedRoom
    from shared import protocol

    room = SimulatedRoom("pair30", scenario="static", preset="ideal", seed=2)
    path = tmp_path / "session.mcap"
    recorder = Recorder(path)
    hub_offset_ns = 5_000_000_000
    for sensor_id in room.sensor_ids:
        kind, body = protocol.encode(hello_for(room, sensor_id))
        recorder.write_packet(hub_offset_ns, sensor_id.encode(), kind, body)
    seq = dict.fromkeys(room.sensor_ids, 0)
    period_ns = round(1e9 / 30)
    next_tick, tick_seq = hub_offset_ns + period_ns, 0
    for frame, t_deliver in room.run(3.0):
        t_hub = t_deliver + hub_offset_ns
        while next_tick <= t_hub:
            tick_seq += 1
            recorder.write_fused(next_tick, next_tick, tick_seq, b"{}")
            next_tick += period_ns
        seq[frame.sensor_id] += 1
        message = node_frame(frame, seq[frame.sensor_id], room.sensor_info(frame.sensor_id).topology)
        kind, body = protocol.encode(message)
        recorder.write_packet(t_hub, frame.sensor_id.encode(), kind, body)
    recorder.close()
    s = _eval_json(tmp_path, "rec.json", "--replay", str(path))
    assert s["kind"] == "replay" and s["ticks"] == tick_seq
    assert set(s["sensors"]) == {"k1", "k2"}
    assert s["without_truth"]["person_coverage"] > 0.5
    for sensor in s["sensors"].values():
        assert np.array(sensor["world_from_sensor"], dtype=float).shape == (4, 4)


def test_the_ray_bias_of_the_simulated_trackers_is_corrected(tmp_path: Path) -> None:
    """arc3 ideal but for SENSORS.md's bias along the viewing ray (20 mm toward each sensor, the rig file says):
    by default eval corrects the rig's own (20 mm here, though the ideal preset's is 0), which takes it out of the
    calibration and the fused skeleton; --ray-bias-mm 0 leaves it in."""
    rig = (Path(__file__).parents[2] / "mocap_node" / "sim" / "rigs" / "arc3.toml").read_text()
    assert rig.count('model = "kinect_v1"\n') == 1
    biased = tmp_path / "arc3_ray.toml"
    biased.write_text(rig.replace('model = "kinect_v1"\n', 'model = "kinect_v1"\n[errors]\nbias_ray_mm = 20.0\n'))
    common = ("--rig", str(biased), "--preset", "ideal", "--scenario", "static", "--duration", "4", "--settle", "2",
              "--seed", "3")  # fmt: skip
    corrected = _eval_json(tmp_path, "default.json", *common)
    left_in = _eval_json(tmp_path, "0.json", *common, "--ray-bias-mm", "0")
    assert corrected["input"]["engine"]["ray_bias_mm"] == 20.0 and left_in["input"]["engine"]["ray_bias_mm"] == 0.0
    for sensor in ("k1", "k3"):
        assert corrected["calibration"][sensor]["final_translation_error_mm"] < 2.0
        assert left_in["calibration"][sensor]["final_translation_error_mm"] > 5.0
    assert corrected["accuracy"]["fused"]["mpjpe_mm"] < 6.0 < 15.0 < left_in["accuracy"]["fused"]["mpjpe_mm"]
    assert corrected["accuracy"]["reference_alone"]["mpjpe_mm"] < 3.0  # single sensors are scored corrected too


def test_bad_eval_arguments_get_one_line_before_any_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a_file = tmp_path / "taken"
    a_file.write_text("")
    for args, named in (
        (["--duration", "-5"], "positive number of seconds"),  # (an IndexError traceback once)
        (["--duration", "inf"], "positive number of seconds"),
        (["--settle", "-1"], "non-negative"),
        (["--seed", "-1"], "seed"),
        (["--ray-bias-mm", "-3"], "ray bias"),
        (["--plot", str(a_file)], "not a folder"),  # (a FileExistsError traceback after the run, once)
        (["--suite", str(a_file)], "not a folder"),
        (["--json", str(tmp_path / "no" / "such" / "out.json")], "existing folder"),
        (["--potential-references", "zz"], "not in rig arc3"),  # (accepted: nothing fused, exit 0)
    ):
        try:
            code = main(["eval", "--no-progress", *args])
        except SystemExit as exited:  # argparse's own refusals
            code = exited.code
        assert code == 2 and named in capsys.readouterr().err, args


def test_flags_a_run_does_not_use_are_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A replay takes no rig or seed, a simulation no --max-duration: said on stderr (they were silently
    ignored), and the run goes on."""
    assert main(["eval", "--replay", str(KMT), "--max-duration", "1", "--rig", "ring4", "--seed", "3",
                 "--no-progress", "--json", str(tmp_path / "r.json")]) == 0
    err = capsys.readouterr().err
    assert "--rig, --seed not used by a replay" in err and "--max-duration" not in err
    assert main(["eval", "--rig", "pair30", "--scenario", "static", "--duration", "1.5", "--max-duration", "1",
                 "--no-progress", "--json", str(tmp_path / "s.json")]) == 0
    assert "--max-duration not used by a simulation" in capsys.readouterr().err


def test_a_replay_refuses_a_file_given_twice_and_unknown_references() -> None:
    with pytest.raises(ValueError, match="given twice"):  # (its frames went in twice, as one sensor, once)
        run_replay([KMT, KMT], engine_config())
    with pytest.raises(ValueError, match=r"potential references \['zz'\]"):
        run_replay([KMT], engine_config(potential_references=("zz",)), max_duration_s=1.0)


def test_a_bumped_sensor_gets_a_batch_fit_of_the_seconds_after_the_bump(tmp_path: Path) -> None:
    """Exact data: the oracle fit of the 3 s after the bump onto an unmoved sensor is the moved pose, to the
    trackers' interpolation (a few hundredths of a degree); the unmoved sensors have none."""
    s = _eval_json(tmp_path, "moved.json", "--rig", "arc3", "--scenario", "sensor_moved", "--preset", "ideal",
                   "--seed", "1", "--duration", "13.2")  # fmt: skip
    moved = {sid: c for sid, c in s["calibration"].items() if "moved_at_s" in c}
    assert list(moved) == ["k2"]
    fit = moved["k2"]["batch_fit_after_move"]
    assert fit["partner"] in ("k1", "k3") and fit["joint_pairs"] > 200
    assert fit["rotation_error_deg"] < 0.1 and fit["translation_error_mm"] < 3.0, fit
    assert all("batch_fit_after_move" not in c for sid, c in s["calibration"].items() if sid != "k2")
