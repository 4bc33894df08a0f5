"""Source specs to sources, and what this host can use."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from mocap_node.sources.bridge import BridgeSource
from mocap_node.sources.registry import KINDS, available_sources, open_source
from mocap_node.sources.replay import JsonlReplaySource, NtuReplaySource
from shared.errors import SensorUnavailable

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
TWO_SENSORS = FIXTURES / "replay_two_sensors.jsonl"


def test_available_sources_lists_every_kind_with_a_detail() -> None:
    found = {s.name: s for s in available_sources()}
    assert set(found) == set(KINDS)
    for name in ("replay", "ntu", "bridge"):
        assert found[name].available
    assert found["recording"].available and ".mcap" in found["recording"].detail
    assert all(s.detail for s in found.values())
    if importlib.util.find_spec("pykinect_azure") is None:
        assert not found["azure"].available and "pip install" in found["azure"].detail
    if not found["kinect_v1"].available:
        assert "045e:02b0" in found["kinect_v1"].detail or "libusb" in found["kinect_v1"].detail


async def test_replay_specs() -> None:
    source = open_source(f"replay:{TWO_SENSORS}#k2?pace=fast")
    assert isinstance(source, JsonlReplaySource) and source.info.sensor_id == "k2"
    frames = [frame async for frame in source]
    assert len(frames) == 5
    # the query may also come first, and the sensor may be an option
    source = open_source(f"replay:{TWO_SENSORS}?pace=fast&loop=0&sensor=k1")
    assert isinstance(source, JsonlReplaySource) and source.info.sensor_id == "k1"
    shipped = open_source("replay:kinectmultitrack#kmt_side?pace=fast&start_ns=5")
    assert shipped.info.sensor_id == "kmt_side" and shipped.info.topology == "kinect_v2"
    ntu = open_source(f"ntu:{FIXTURES / 'ntu_two_bodies.skeleton'}?pace=fast&sensor=cam1")
    assert isinstance(ntu, NtuReplaySource) and ntu.info.sensor_id == "cam1"
    assert isinstance(open_source(f"replay:{FIXTURES / 'ntu_two_bodies.skeleton'}"), NtuReplaySource)


async def test_bridge_spec() -> None:
    source = open_source("bridge:udp://127.0.0.1:0?sensor=pc1&model=kinect_v2&clock=sender")
    assert isinstance(source, BridgeSource)
    assert source.info.sensor_id == "pc1" and source.info.topology == "kinect_v2"
    assert source.address[1] != 0
    await source.aclose()


def test_bad_specs() -> None:
    with pytest.raises(FileNotFoundError, match=r"no such file session\.mcap"):
        open_source("recording:session.mcap")
    with pytest.raises(FileNotFoundError, match=r"no such file session\.mcap"):
        open_source("replay:session.mcap")
    with pytest.raises(ValueError, match="unknown kind 'webcam'"):
        open_source("webcam:0")
    with pytest.raises(ValueError, match="expected KIND"):
        open_source("arc3")
    with pytest.raises(ValueError, match="unknown option"):
        open_source(f"replay:{TWO_SENSORS}#k1?speed=2")
    with pytest.raises(ValueError, match="device index"):
        open_source("azure:first")
    with pytest.raises(FileNotFoundError, match="no such file"):
        open_source("replay:nowhere.jsonl#k1")
    # numbers name their option (once "could not convert string to float: 'abc'")
    with pytest.raises(ValueError, match=r"tilt_poll_s='abc': expected a number"):
        open_source("kinect_v1:0?tilt_poll_s=abc")
    with pytest.raises(ValueError, match=r"rate_hz='-3': expected a positive number"):
        open_source("bridge:udp://127.0.0.1:0?sensor=k1&rate_hz=-3")
    with pytest.raises(ValueError, match=r"^simulated source 'arc3/1\?seed=abc': seed must be an integer") as raised:
        open_source("sim:arc3/1?seed=abc")
    assert str(raised.value).count("simulated source") == 1
    with pytest.raises(ValueError, match=r"epoch_ns must be an integer in \[0, 2\*\*63\)"):  # (an OverflowError once)
        open_source("sim:arc3/1?epoch_ns=99999999999999999999999")


def test_kinect_v1_without_a_device_says_what_to_check() -> None:
    found = {s.name: s for s in available_sources()}
    if found["kinect_v1"].available:
        pytest.skip("a Kinect v1 is connected to this host")
    with pytest.raises(SensorUnavailable, match=r"libusb|045e:02b0"):
        open_source("kinect_v1:0")


@pytest.mark.skipif(
    importlib.util.find_spec("pykinect_azure") is not None, reason="pykinect_azure is installed"
)
def test_azure_without_bindings_says_how_to_install() -> None:
    with pytest.raises(SensorUnavailable, match=r"pip install 'mocap-fusion\[azure\]'"):
        open_source("azure:0")


def test_sim_spec_opens_the_simulator() -> None:
    simulated = pytest.importorskip("mocap_node.sources.simulated")
    source = open_source("sim:arc3/2?preset=ideal&seed=3&scenario=turntable")
    assert isinstance(source, simulated.SimulatedSource)
    assert source.info.sensor_id == "k2" and source.info.topology == "kinect_v1"
    with pytest.raises(ValueError):
        open_source("sim:no_such_rig/1")
