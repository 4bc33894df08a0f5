"""deploy/: the hub's systemd unit passes `systemd-analyze verify`, and the shipped TOML and env files are valid."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from mocap_hub.config import ENV_PREFIX, FIELDS, load_config, read_env
from mocap_hub.service import HubService

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
UNIT = DEPLOY / "mocap-hub.service"
INSTALLED_EXECUTABLE = "/opt/mocap-fusion/bin/mocap-hub"


def _directives(text: str) -> dict[str, list[str]]:
    found: dict[str, list[str]] = {}
    for line in text.splitlines():
        match = re.match(r"^([A-Za-z]+)=(.*)$", line.strip())
        if match:
            found.setdefault(match.group(1), []).append(match.group(2).strip())
    return found


def test_unit_passes_settings_only_through_config_and_environment_file() -> None:
    d = _directives(UNIT.read_text())
    (exec_start,) = d["ExecStart"]
    assert exec_start.split() == [INSTALLED_EXECUTABLE, "serve", "--config", "/etc/mocap-fusion/hub.toml"]
    assert d["EnvironmentFile"] == ["-/etc/mocap-fusion/mocap-hub.env"]
    assert d["User"] == ["mocap"] and d["Restart"] == ["on-failure"]
    for hardening in ("NoNewPrivileges", "ProtectHome", "PrivateTmp", "PrivateDevices"):
        assert d[hardening] == ["yes"], hardening
    assert d["ProtectSystem"] == ["strict"] and d["StateDirectory"] == ["mocap-hub"]


def test_systemd_analyze_verify_accepts_the_unit(tmp_path: Path) -> None:
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze is not installed (apt-get install systemd)")
    # verify insists that ExecStart's program exists: point it at this environment's mocap-hub (or the
    # interpreter) and verify everything else exactly as shipped.
    executable = Path(sys.executable).with_name("mocap-hub")
    program = str(executable if executable.exists() else Path(sys.executable))
    unit = tmp_path / UNIT.name
    unit.write_text(UNIT.read_text().replace(INSTALLED_EXECUTABLE, program))
    result = subprocess.run([analyze, "verify", str(unit)], capture_output=True, text=True, timeout=60)
    problems = [line for line in (result.stdout + result.stderr).splitlines() if UNIT.name in line]
    assert result.returncode == 0 and not problems, result.stdout + result.stderr


def test_shipped_toml_and_env_files_are_valid_configs() -> None:
    config = load_config(config_path=DEPLOY / "hub.toml", environ={})
    assert config.http_host == "127.0.0.1" and config.zmq_endpoint.startswith("tcp://127.0.0.1:")
    env = {}
    for line in (DEPLOY / "mocap-hub.env").read_text().splitlines():
        line = line.strip().lstrip("#").strip()
        if line.startswith(ENV_PREFIX) and "=" in line:
            key, value = line.split("=", 1)
            env[key] = value
    assert env, "the env file documents at least one example"
    assert set(read_env(env)) <= set(FIELDS)
    assert load_config(config_path=DEPLOY / "hub.toml", environ=env).http_host == "0.0.0.0"


def test_precedence_flag_over_environment_over_file(tmp_path: Path) -> None:
    toml = tmp_path / "hub.toml"
    toml.write_text('[hub]\nhttp_port = 9001\noutput_rate_hz = 60.0\nmerge_mode = "table"\n')
    env = {"MOCAP_HUB_HTTP_PORT": "9002", "MOCAP_HUB_POTENTIAL_REFERENCES": "k1, k2"}
    config = load_config({"http_port": 9003}, toml, env)
    assert config.http_port == 9003 and config.output_rate_hz == 60.0 and config.merge_mode == "table"
    assert config.potential_references == ("k1", "k2")
    assert load_config({}, toml, env).http_port == 9002
    assert load_config({}, toml, {}).http_port == 9001
    assert load_config({}, None, {}).http_port == 8600


def test_bad_settings_name_the_setting_and_the_source(tmp_path: Path) -> None:
    from shared.errors import ConfigError

    toml = tmp_path / "hub.toml"
    toml.write_text("htp_port = 1\n")
    with pytest.raises(ConfigError, match=r"unknown settings .*htp_port"):
        load_config({}, toml, {})
    with pytest.raises(ConfigError, match="MOCAP_HUB_HTTP_PORT"):
        load_config({}, None, {"MOCAP_HUB_HTTP_PORT": "eighty"})
    with pytest.raises(ConfigError, match="merge_mode"):
        load_config({"merge_mode": "median"}, None, {})
    assert load_config({}, None, {"MOCAP_HUB_RAY_BIAS_MM": "35"}).engine_options()["ray_bias_mm"] == 35.0
    assert HubService(load_config({"ray_bias_mm": 12.5}, None, {})).engine.config.ray_bias_mm == 12.5
    for bias in ("-1", "250", "nan"):
        with pytest.raises(ConfigError, match="ray_bias_mm"):
            load_config({}, None, {"MOCAP_HUB_RAY_BIAS_MM": bias})
    for rate in ("0", "0.05"):  # (0.05 Hz once passed this check and failed later, on the deadline it implies)
        result = subprocess.run([sys.executable, "-m", "mocap_hub", "serve", "--output-rate", rate],
                                capture_output=True, text=True, timeout=60, cwd=Path(__file__).resolve().parents[2])
        assert result.returncode == 2 and "output_rate_hz" in result.stderr and "Traceback" not in result.stderr


def test_help_lists_every_subcommand_and_setting() -> None:
    result = subprocess.run([sys.executable, "-m", "mocap_hub", "serve", "--help"], capture_output=True, text=True,
                            timeout=60, cwd=Path(__file__).resolve().parents[2])
    assert result.returncode == 0
    for flag in ("--config", "--zmq-endpoint", "--http-port", "--output-rate", "--merge-mode", "--calibration-method",
                 "--recordings-dir", "--ports-file", "--potential-references", "--ray-bias"):
        assert flag in result.stdout, flag
    top = subprocess.run([sys.executable, "-m", "mocap_hub", "--help"], capture_output=True, text=True, timeout=60,
                         cwd=Path(__file__).resolve().parents[2])
    assert all(name in top.stdout for name in ("serve", "fuse", "export"))


def test_settings_at_the_top_level_and_under_hub_are_both_read(tmp_path: Path) -> None:
    from shared.errors import ConfigError

    toml = tmp_path / "hub.toml"
    toml.write_text('http_port = 9001\nmerge_mode = "table"\n[hub]\nsmoothing = true\n')  # [hub] once hid the rest
    config = load_config({}, toml, {})
    assert config.http_port == 9001 and config.merge_mode == "table" and config.smoothing is True
    toml.write_text("http_port = 9001\n[hub]\nhttp_port = 9002\n")
    with pytest.raises(ConfigError, match="both at the top level and under"):
        load_config({}, toml, {})
    toml.write_bytes(b'merge_mode = "caf\xe9"\n')
    with pytest.raises(ConfigError, match=r"hub\.toml: .*utf-8"):
        load_config({}, toml, {})
    for endpoint in ("tcp://127.0.0.1:99999", "tcp://127.0.0.1", "tcp://:7600"):  # (99999 once bound 34463)
        with pytest.raises(ConfigError, match="zmq_endpoint"):
            load_config({"zmq_endpoint": endpoint}, None, {})


def test_serve_names_what_keeps_it_from_starting(tmp_path: Path) -> None:
    import zmq

    taken = zmq.Context.instance().socket(zmq.ROUTER)
    port = taken.bind_to_random_port("tcp://127.0.0.1")
    (tmp_path / "a-file").write_text("")
    cases = {
        "zmq_endpoint": ["--zmq-endpoint", f"tcp://127.0.0.1:{port}"],  # in use
        "ports_file": ["--ports-file", str(tmp_path / "missing" / "ports.json")],
        "recordings_dir": ["--recordings-dir", str(tmp_path / "a-file")],
    }
    try:
        for name, flags in cases.items():
            result = subprocess.run([sys.executable, "-m", "mocap_hub", "serve", "--http-port", "0", *flags],
                                    capture_output=True, text=True, timeout=60,
                                    cwd=Path(__file__).resolve().parents[2])  # fmt: skip
            assert result.returncode == 2 and name in result.stderr, (name, result.stderr[-500:])
            assert "Traceback" not in result.stderr, name
    finally:
        taken.close(linger=0)


def test_fuse_checks_its_settings_as_serve_does_and_never_replaces_a_file(tmp_path: Path) -> None:
    recording = tmp_path / "take.mcap"
    recording.write_bytes(b"not read: the settings are checked first")
    for flags, named in ((["--deadline", "-1"], "deadline_s"), (["--ray-bias", "nan"], "ray_bias_mm"),
                         (["--out", str(recording)], "exists")):  # fmt: skip
        output = ["--json"] if "--out" not in flags else []
        result = subprocess.run([sys.executable, "-m", "mocap_hub", "fuse", str(recording), *output, *flags],
                                capture_output=True, text=True, timeout=60, cwd=Path(__file__).resolve().parents[2])
        assert result.returncode == 2 and named in result.stderr and "Traceback" not in result.stderr, result.stderr
    assert recording.read_bytes() == b"not read: the settings are checked first"
