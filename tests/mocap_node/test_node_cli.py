"""mocap-node's command line and settings: precedence flag > env > file > default, complete --help, errors."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from mocap_node.cli import main
from mocap_node.config import SETTINGS, NodeConfig, env_name, load_config
from shared.errors import ConfigError


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_precedence_flag_over_env_over_file_over_default(tmp_path: Path) -> None:
    toml = _write(
        tmp_path / "node.toml", 'hub = "tcp://file:1"\nsend_queue = 7\nsmoothing = "average"\nrate_hz = 15\n'
    )
    env = {"MOCAP_NODE_HUB": "tcp://env:2", "MOCAP_NODE_SEND_QUEUE": "9"}
    config = load_config({"hub": "tcp://flag:3", "source": None}, env=env, config_file=toml)
    assert config.hub == "tcp://flag:3"  # flag beats env and file
    assert config.send_queue == 9  # env beats file
    assert config.smoothing == "average"  # file beats default
    assert config.rate_hz == 15.0
    assert config.source == NodeConfig().source  # a flag given as None is "not given"
    assert config.heartbeat_interval_s == 1.0  # default


def test_node_table_in_toml_is_accepted(tmp_path: Path) -> None:
    toml = _write(tmp_path / "node.toml", '[node]\nsensor_id = "left"\n')
    assert load_config({}, env={}, config_file=toml).sensor_id == "left"


@pytest.mark.parametrize(
    ("flags", "env", "toml", "named"),
    [
        ({"send_queue": "0"}, {}, "", "flag --send-queue"),
        ({}, {"MOCAP_NODE_SMOOTHING": "kalman"}, "", "environment MOCAP_NODE_SMOOTHING"),
        ({}, {}, "rate_hz = -3\n", "rate_hz"),
        ({}, {}, "hubb = 'tcp://x:1'\n", "unknown setting 'hubb'"),
        ({}, {}, "hub = \n", "config file"),
        ({"curve_server_key": "/k/hub.key"}, {}, "", "curve_secret_key"),
    ],
)
def test_bad_settings_name_the_setting_and_origin(
    tmp_path: Path, flags: dict[str, str], env: dict[str, str], toml: str, named: str
) -> None:
    config_file = _write(tmp_path / "node.toml", toml) if toml else None
    with pytest.raises(ConfigError, match=named):
        load_config(flags, env=env, config_file=config_file)


def test_missing_config_file_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"nope\.toml"):
        load_config({}, env={}, config_file=tmp_path / "nope.toml")


def test_help_documents_every_setting_with_its_env_name(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exited:
        main(["run", "--help"])
    assert exited.value.code == 0
    text = capsys.readouterr().out
    normalised = " ".join(text.split())
    for setting in SETTINGS:
        assert "--" + setting.name.replace("_", "-") in text, setting.name
        assert env_name(setting.name) in normalised, setting.name
    assert "--config" in text


def test_bad_flag_value_exits_with_usage_code(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "--source", "sim:arc3/1", "--rate-hz", "fast"]) == 2
    assert "rate_hz" in capsys.readouterr().err


def test_python_dash_m_is_the_same_entry_point() -> None:
    by_module = subprocess.run(
        [sys.executable, "-m", "mocap_node", "run", "--help"], capture_output=True, text=True, timeout=60
    )
    assert by_module.returncode == 0, by_module.stderr
    assert "--hub ENDPOINT" in by_module.stdout and "--log-level" in by_module.stdout


def test_sources_lists_the_simulator(capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("mocap_node.sources.registry", reason="the sources registry is not there yet")
    assert main(["sources"]) == 0
    lines = capsys.readouterr().out.splitlines()
    sim = [line for line in lines if line.split()[:1] == ["sim"]]
    assert sim and sim[0].split()[1] == "yes", lines


@pytest.mark.parametrize(
    ("flag", "value"),
    [
        ("--rate-hz", "1e-300"),  # a period of infinity, once
        ("--sndhwm", "2147483648"),  # beyond ZeroMQ's int, once
        ("--hub-timeout-s", "0.001"),  # a disconnect warning every millisecond, once
        ("--hub-timeout-s", "0.5"),  # the hub's ping period: connected and disconnected by turns
        ("--hello-interval-s", "1e-300"),  # a busy HELLO loop, once
        ("--smoothing-window", "200000"),  # a quarter gigabyte of history, once
        ("--send-queue", "99999999999"),
    ],
)
def test_values_that_would_hurt_the_node_are_refused(flag: str, value: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "--source", "sim:arc3/1", flag, value]) == 2
    err = capsys.readouterr().err
    assert flag[2:].replace("-", "_") in err and "Traceback" not in err


def test_files_that_cannot_be_read_get_one_line_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b"\xff\xfe")
    not_gzip = tmp_path / "junk.jsonl.gz"
    not_gzip.write_bytes(bytes(range(256)) * 4)
    refused = tmp_path / "rate.jsonl"  # its only sensor line refused: the reason, not "holds sensors []"
    refused.write_text('{"type":"sensor","sensor":"k1","model":"kinect_v1","topology":"uniform","rate_hz":1e9}\n')
    cases = [
        (["--config", str(binary)], "not UTF-8"),
        (["--source", "replay:/nonexistent/take.jsonl#k1"], "no such file"),
        (["--source", f"replay:{tmp_path}#k1"], "is a folder"),
        (["--source", f"recording:{tmp_path}#k1"], "is a folder"),
        (["--source", f"replay:{not_gzip}"], "gzip"),
        (["--source", f"replay:{refused}"], "rate_hz"),
    ]
    for args, named in cases:
        assert main(["run", *args]) == 2, args
        err = capsys.readouterr().err
        assert named in err and "Traceback" not in err, (args, err)


def test_settings_sources_edge_cases(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    # A flag replaces a bad environment or file value instead of failing on it (flag > env > file).
    toml = _write(tmp_path / "node.toml", "rate_hz = -3\n")
    config = load_config({"rate_hz": "10"}, env={"MOCAP_NODE_RATE_HZ": "-5"}, config_file=toml)
    assert config.rate_hz == 10.0
    # A typo in an env file is named, not silently ignored.
    with caplog.at_level("WARNING"):
        load_config({}, env={"MOCAP_NODE_SENDQUEUE": "3", "MOCAP_NODE_CONFIG": "x"})
    unknown = [r.args[0] for r in caplog.records if "unknown environment" in r.getMessage()]  # type: ignore[index]
    assert unknown == [["MOCAP_NODE_SENDQUEUE"]]  # (MOCAP_NODE_CONFIG is the config file's own variable)
    # Arrays, tables and a [node] that is not a table are refused, not turned into text.
    for text, named in (('hub = ["tcp://127.0.0.1:1"]\n', "single value"), ("node = 5\n", "table")):
        with pytest.raises(ConfigError, match=named):
            load_config({}, env={}, config_file=_write(tmp_path / "bad.toml", text))
    # Endpoints that could never reach a hub in another process.
    for hub in ("tcp://127.0.0.1:99999", "inproc://x", "udp://127.0.0.1:1", "tcp://127.0.0.1", "tcp://*:7600"):
        with pytest.raises(ConfigError, match="hub"):
            load_config({"hub": hub}, env={})
    assert load_config({"hub": "ipc:///tmp/hub.sock"}, env={}).hub == "ipc:///tmp/hub.sock"
