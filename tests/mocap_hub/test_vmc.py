"""VMC output: a real python-osc UDP server receives the sink's bundles; the bone rotations rebuilt from them match
the fused skeleton.

The check is independent of the sender's solver: the test composes the received local rotations down its own copy
of the Unity humanoid hierarchy, turns its own T-pose bone directions with them, and compares with the fused
skeleton's bone directions converted to Unity coordinates (Z negated) - within 0.5 deg. The received quaternions
also match the ones the pose solver computed (float32 on the wire) within 0.5 deg, and every message's address
and OSC type tags follow the VMC Marionette spec.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pythonosc.dispatcher import Dispatcher
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_server import ThreadingOSCUDPServer
from pythonosc.parsing import osc_types
from scipy.spatial.transform import Rotation

from mocap_hub.calibration import CalibrationState, SensorCalibration
from mocap_hub.config import HubConfig
from mocap_hub.engine import FusedPerson, FusedTick, SensorView
from mocap_hub.merge import impose_bone_lengths
from mocap_hub.outputs.rotations import rest_joints, tpose_directions
from mocap_hub.outputs.vmc import BONE_NAMES, VmcSink, humanoid_pose
from mocap_hub.service import HubService
from shared.errors import ConfigError
from shared.kinematics import bone_lengths
from shared.readers.bvh import cmu_uniform, load_bvh
from shared.topology import UNIFORM

CLIP = Path(__file__).resolve().parents[2] / "mocap_node" / "sim" / "motions" / "131_01.bvh"
TICKS = 12
WAIT_S = 10.0
TOLERANCE_DEG = 0.5

# The test's own Unity humanoid: bone -> (parent, uniform joint it starts at, joint it points at, T-pose direction).
# Unity: +X right, +Y up, +Z forward; an avatar facing +Z has its left arm along -X.
L, R, UP, DOWN, FWD = (-1, 0, 0), (1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1)
HUMANOID: dict[str, tuple[str | None, str, str | None, tuple[int, int, int] | None]] = {
    "Hips": (None, "HipCenter", "Spine", UP),
    "Spine": ("Hips", "Spine", "ShoulderCenter", UP),
    "Chest": ("Spine", "Spine", None, None),
    "Neck": ("Chest", "ShoulderCenter", "Head", UP),
    "Head": ("Neck", "Head", None, None),
    "LeftShoulder": ("Chest", "ShoulderCenter", "ShoulderLeft", L),
    "LeftUpperArm": ("LeftShoulder", "ShoulderLeft", "ElbowLeft", L),
    "LeftLowerArm": ("LeftUpperArm", "ElbowLeft", "WristLeft", L),
    "LeftHand": ("LeftLowerArm", "WristLeft", "HandLeft", L),
    "RightShoulder": ("Chest", "ShoulderCenter", "ShoulderRight", R),
    "RightUpperArm": ("RightShoulder", "ShoulderRight", "ElbowRight", R),
    "RightLowerArm": ("RightUpperArm", "ElbowRight", "WristRight", R),
    "RightHand": ("RightLowerArm", "WristRight", "HandRight", R),
    "LeftUpperLeg": ("Hips", "HipLeft", "KneeLeft", DOWN),
    "LeftLowerLeg": ("LeftUpperLeg", "KneeLeft", "AnkleLeft", DOWN),
    "LeftFoot": ("LeftLowerLeg", "AnkleLeft", "FootLeft", FWD),
    "RightUpperLeg": ("Hips", "HipRight", "KneeRight", DOWN),
    "RightLowerLeg": ("RightUpperLeg", "KneeRight", "AnkleRight", DOWN),
    "RightFoot": ("RightLowerLeg", "AnkleRight", "FootRight", FWD),
}
SPEC_TYPES = {  # VMC Marionette spec: address -> OSC type tags
    "/VMC/Ext/Root/Pos": "sfffffff",
    "/VMC/Ext/Bone/Pos": "sfffffff",
    "/VMC/Ext/OK": "iiii",
    "/VMC/Ext/T": "f",
}


def unity(points_m: np.ndarray) -> np.ndarray:
    return points_m * np.array([1.0, 1.0, -1.0])


def fused_motion() -> tuple[np.ndarray, np.ndarray]:
    """TICKS frames of the CMU clip, 0.25 s apart, turned to face the sensor at 2 m, with its own bone lengths."""
    clip = cmu_uniform(load_bvh(CLIP))[::30][:TICKS]
    turn = Rotation.from_euler("y", 150, degrees=True).as_matrix()
    joints = (clip - clip[:1, :1]) @ turn.T + np.array([0.3, 0.0, 2.0])
    lengths = np.nanmedian(bone_lengths(joints), axis=0)
    return impose_bone_lengths(joints, lengths), lengths


def tick_of(joints_m: np.ndarray, lengths: np.ndarray, t_ns: int) -> FusedTick:
    calibration = SensorCalibration("s1", CalibrationState.LOCKED, np.eye(4), 3.0, 20, 50, "robust")
    person = FusedPerson(
        person_id=4, joints_m=joints_m, status=np.full(20, 2, np.int8), confidence=np.ones(20),
        sources=np.ones((20, 1), bool), lead_sensor="s1", reference_sensor="s1", bone_length_m=lengths,
    )  # fmt: skip
    view = SensorView("s1", 10.0, 12.0, 1, 1, True, True, False, calibration, joints_m[None], np.array([4]))
    return FusedTick(t_ns, (person,), (view,))


class Recorder(Dispatcher):
    """Keeps every datagram the server receives."""

    def __init__(self) -> None:
        super().__init__()
        self.datagrams: list[bytes] = []
        self.changed = threading.Condition()

    def call_handlers_for_packet(self, data: bytes, client_address: tuple[str, int]) -> list[Any]:
        with self.changed:
            self.datagrams.append(data)
            self.changed.notify_all()
        return []

    def wait_for(self, count: int) -> list[bytes]:
        with self.changed:
            assert self.changed.wait_for(lambda: len(self.datagrams) >= count, timeout=WAIT_S), (
                f"{len(self.datagrams)} of {count} datagrams arrived")
            return list(self.datagrams)


@pytest.fixture
def osc_server() -> Any:
    recorder = Recorder()
    server = ThreadingOSCUDPServer(("127.0.0.1", 0), recorder)
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    try:
        yield server, recorder
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=WAIT_S)


def messages_of(datagram: bytes) -> list[tuple[str, str, list[Any]]]:
    """(address, type tags, arguments) of every message in a bundle."""
    assert OscBundle.dgram_is_bundle(datagram), "every tick must be one OSC bundle"
    out = []
    for message in OscBundle(datagram):
        address, index = osc_types.get_string(message.dgram, 0)
        tags, _ = osc_types.get_string(message.dgram, index)
        out.append((address, tags.lstrip(","), list(message.params)))
    return out


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    cos = np.sum(a * b, axis=-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


async def test_bundles_reconstruct_the_fused_bone_rotations(osc_server: Any) -> None:
    server, recorder = osc_server
    joints, lengths = fused_motion()
    sink = VmcSink("127.0.0.1", server.server_address[1])
    await sink.start()
    try:
        for k in range(TICKS):
            sink.publish(tick_of(joints[k], lengths, k * 33_333_333), k + 1)
        datagrams = recorder.wait_for(TICKS)
    finally:
        await sink.stop()
    assert sink.sent == TICKS + 1 and sink.dropped == 0  # the ticks and the final "not loaded"
    expected = humanoid_pose(joints, lengths)
    worst_direction = worst_quaternion = 0.0
    for k, datagram in enumerate(datagrams[:TICKS]):
        messages = messages_of(datagram)
        for address, tags, _ in messages:
            assert tags == SPEC_TYPES[address], (address, tags)
        addresses = [m[0] for m in messages]
        assert addresses[0] == "/VMC/Ext/Root/Pos" and addresses[-2:] == ["/VMC/Ext/OK", "/VMC/Ext/T"]
        # The root stands on the floor under the world origin: 3 cm below the lowest foot seen so far.
        root = messages[0][2]
        floor_y = np.min(joints[: k + 1, [UNIFORM.index("FootLeft"), UNIFORM.index("FootRight")], 1]) - 0.03
        assert root[0] == "root"
        np.testing.assert_allclose(root[1:], [0.0, floor_y, 0.0, 0.0, 0.0, 0.0, 1.0], atol=1e-6)
        ok = messages[-2][2]
        assert ok == [1, 3, 0, 1]  # loaded, calibrated (reference locked), normal mode, tracking
        bones = {args[0]: np.array(args[1:], dtype=np.float64) for address, _, args in messages
                 if address == "/VMC/Ext/Bone/Pos"}
        assert sorted(bones) == sorted(HUMANOID) == sorted(BONE_NAMES)
        hips = np.array(root[1:4]) + bones["Hips"][:3]  # the hips' local position is relative to the root
        np.testing.assert_allclose(hips, unity(joints[k, UNIFORM.index("HipCenter")]), atol=1e-5)

        # Compose the received local rotations down the hierarchy ...
        world: dict[str, Rotation] = {}
        for name, (parent, origin, target, rest) in HUMANOID.items():
            local = Rotation.from_quat(bones[name][3:])
            world[name] = local if parent is None else world[parent] * local
            received = Rotation.from_quat(bones[name][3:])
            computed = Rotation.from_quat(expected.local_rotation[k, BONE_NAMES.index(name)])
            worst_quaternion = max(worst_quaternion, np.degrees((received.inv() * computed).magnitude()))
            if target is None or rest is None:
                continue
            # ... and the T-pose bone they turn must point where the fused bone points.
            fused = unity(joints[k, UNIFORM.index(target)] - joints[k, UNIFORM.index(origin)])
            worst_direction = max(worst_direction, float(angle_deg(world[name].apply(np.array(rest, float)), fused)))
    assert worst_direction < TOLERANCE_DEG, worst_direction
    assert worst_quaternion < TOLERANCE_DEG, worst_quaternion
    # The stop message says the avatar is no longer driven.
    last = messages_of(datagrams[TICKS] if len(datagrams) > TICKS else recorder.wait_for(TICKS + 1)[TICKS])
    assert [m[0] for m in last] == ["/VMC/Ext/OK", "/VMC/Ext/T"] and last[0][2][0] == 0


def test_the_pose_turns_with_the_actor() -> None:
    """An actor facing the reference sensor in a T-pose is the avatar's rest pose; turning the actor by +90 deg
    about the world's up axis turns the hips by -90 deg in Unity's left-handed axes, and nothing else."""
    _, lengths = fused_motion()
    rest = rest_joints(tpose_directions((-1.0, 0.0, 0.0), (0.0, 0.0, -1.0)), lengths) + np.array([0.0, 1.0, 2.5])
    pose = humanoid_pose(rest, lengths)
    np.testing.assert_allclose(pose.local_rotation[0], np.tile([0.0, 0.0, 0.0, 1.0], (len(BONE_NAMES), 1)), atol=1e-9)
    turned = (rest - rest[1]) @ Rotation.from_euler("y", 90, degrees=True).as_matrix().T + rest[1]
    pose = humanoid_pose(turned, lengths)
    hips = Rotation.from_quat(pose.local_rotation[0, 0])
    np.testing.assert_allclose(hips.as_rotvec(), [0.0, -np.pi / 2, 0.0], atol=1e-9)
    np.testing.assert_allclose(pose.local_rotation[0, 1:], np.tile([0.0, 0.0, 0.0, 1.0], (len(BONE_NAMES) - 1, 1)),
                               atol=1e-9)


async def test_no_person_sends_not_loaded(osc_server: Any) -> None:
    server, recorder = osc_server
    sink = VmcSink("127.0.0.1", server.server_address[1])
    await sink.start()
    try:
        sink.publish(FusedTick(0, (), ()), 1)
        messages = messages_of(recorder.wait_for(1)[0])
    finally:
        await sink.stop()
    assert [m[0] for m in messages] == ["/VMC/Ext/OK", "/VMC/Ext/T"]
    assert messages[0][2] == [0, 0, 0, 0]


def test_config_turns_the_sink_on() -> None:
    assert not [s for s in HubService(HubConfig()).sinks if isinstance(s, VmcSink)]
    (sink,) = [s for s in HubService(HubConfig(vmc_enabled=True, vmc_host="192.0.2.7", vmc_port=40000)).sinks
               if isinstance(s, VmcSink)]
    assert (sink.host, sink.port) == ("192.0.2.7", 40000)
    with pytest.raises(ConfigError, match="vmc_port"):
        HubConfig(vmc_port=0)
