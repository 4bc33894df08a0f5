"""BVH export re-read by an independent parser (bvhio): joint positions within 1 mm of the fused skeleton.

- The simulator's motion (the CMU clip) through the uniform skeleton, recorded by the hub's Recorder as fused
  ticks and exported with `mocap-hub export REC --bvh FILE`: exact bone lengths, so the positions agree to float
  rounding.
- The fusion engine run offline on a simulated arc3 room after its bone-length estimate has settled.
"""

from __future__ import annotations

import io
import json
import warnings
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocap_hub.calibration import CalibrationState, SensorCalibration
from mocap_hub.cli import main as hub_main
from mocap_hub.engine import EngineConfig, FusedPerson, FusedTick, FusionEngine, SensorView
from mocap_hub.outputs.bvh import BVH_RIG, ROTATION_CHANNELS, export_ticks, tick_messages, write_bvh
from mocap_hub.recording import Recorder
from mocap_hub.ws import tick_message
from shared.kinematics import bone_lengths, uniform_skeleton
from shared.readers.bvh import cmu_uniform, load_bvh
from shared.topology import BONE_OF_JOINT, UNIFORM

with warnings.catch_warnings():
    # bvhio imports PyGLM as `glm`, which PyGLM now warns about; nothing to do with this test.
    warnings.simplefilter("ignore", PendingDeprecationWarning)
    import bvhio

CLIP = Path(__file__).resolve().parents[2] / "mocap_node" / "sim" / "motions" / "131_01.bvh"
TOLERANCE_M = 0.001
PERIOD_NS = 33_333_333


def reread_m(path: Path, unit_m: float = 0.01) -> dict[str, np.ndarray]:
    """{joint name: (F, 3) world positions in metres} as bvhio computes them."""
    root = bvhio.readAsHierarchy(str(path))
    frames = len(root.Keyframes)
    positions: dict[str, list[np.ndarray]] = {}
    for f in range(frames):
        root.loadPose(f)
        for joint, _, _ in root.layout():
            positions.setdefault(joint.Name, []).append(np.array(joint.PositionWorld, dtype=np.float64) * unit_m)
    return {name: np.stack(p) for name, p in positions.items()}


def truth_through_uniform() -> tuple[np.ndarray, np.ndarray]:
    """60 frames (2 s at 30 Hz) of the CMU clip rebuilt on the uniform skeleton with its median bone lengths."""
    clip = cmu_uniform(load_bvh(CLIP))[::4][:60]  # 120 Hz -> 30 Hz
    lengths = np.nanmedian(bone_lengths(clip), axis=0)
    joints, _ = uniform_skeleton(clip, np.full(clip.shape[:2], 2, np.int8), lengths)
    return joints, lengths


def fused_tick(joints_m: np.ndarray, lengths: np.ndarray, t_ns: int) -> FusedTick:
    calibration = SensorCalibration("a", CalibrationState.LOCKED, np.eye(4), 2.0, 20, 40, "robust")
    person = FusedPerson(1, joints_m, np.full(20, 2, np.int8), np.ones(20), np.ones((20, 1), bool), "a", "a", lengths)
    view = SensorView("a", 0.0, 0.0, 1, 1, True, True, False, calibration, joints_m[None], np.array([1]))
    return FusedTick(t_ns, (person,), (view,))


def test_recording_export_rereads_exactly(tmp_path: Path) -> None:
    joints, lengths = truth_through_uniform()
    recording = tmp_path / "take.mcap"
    recorder = Recorder(recording)
    for k, frame in enumerate(joints):
        message = tick_message(fused_tick(frame, lengths, k * PERIOD_NS), k + 1, with_skeletons=True)
        recorder.write_fused(k * PERIOD_NS, k * PERIOD_NS, k + 1, json.dumps(message).encode())
    recorder.close()

    out = tmp_path / "take.bvh"
    assert hub_main(["export", str(recording), "--bvh", str(out)]) == 0
    assert hub_main(["export", str(recording), "--bvh", str(tmp_path / "p7.bvh"), "--person", "7"]) == 2  # none
    assert hub_main(["export", str(recording), "--bvh", str(tmp_path / "p1.bvh"), "--person", "1"]) == 0
    assert (tmp_path / "p1.bvh").read_text() == out.read_text()

    reread = reread_m(out)
    assert set(UNIFORM.joint_names) <= set(reread)
    worst = max(float(np.abs(reread[name] - joints[:, j]).max()) for j, name in enumerate(UNIFORM.joint_names))
    assert worst < 1e-4, f"worst joint error {worst * 1000:.3f} mm"
    text = out.read_text()
    assert "Frames: 60" in text and "Frame Time: 0.033333" in text
    assert f"CHANNELS 6 Xposition Yposition Zposition {' '.join(ROTATION_CHANNELS)}" in text
    # The offsets are the actor's bone lengths: ShoulderLeft -> ElbowLeft, in centimetres.
    lines = text.splitlines()
    elbow = next(i for i, line in enumerate(lines) if line.strip() == "JOINT ElbowLeft")
    offset_cm = np.array(lines[elbow + 2].split()[1:], dtype=np.float64)
    upper_arm_m = lengths[BONE_OF_JOINT[UNIFORM.index("ElbowLeft")]]
    np.testing.assert_allclose(offset_cm, [upper_arm_m * 100, 0.0, 0.0], atol=1e-3)  # along +X, the actor's left


def test_a_tracking_gap_keeps_the_clips_time(tmp_path: Path) -> None:
    # The person missing from 20 ticks mid-clip: the clip still has a frame per tick (the last pose held), so it
    # stays in sync with the recording (the gap was squeezed out, a 0.67 s jump).
    joints, lengths = truth_through_uniform()
    messages = [tick_message(fused_tick(frame, lengths, k * PERIOD_NS), k + 1) for k, frame in enumerate(joints)]
    for k in range(20, 40):
        messages[k]["persons"] = []
    out = tmp_path / "gap.bvh"
    assert export_ticks(out, messages) == 60
    reread = reread_m(out)
    hand = reread["HandLeft"]
    j = UNIFORM.index("HandLeft")
    np.testing.assert_allclose(hand[:20], joints[:20, j], atol=1e-4)
    np.testing.assert_allclose(hand[20:40], np.repeat(joints[19:20, j], 20, axis=0), atol=1e-4)  # held
    np.testing.assert_allclose(hand[40:], joints[40:, j], atol=1e-4)


def test_offline_engine_export_within_a_millimetre(tmp_path: Path) -> None:
    """The engine refines its bone-length estimate as it goes (by centimetres over these 2 s): with stretch,
    the per-joint position channels carry that and the positions read back stay within 1 mm; the default
    fixed-length export is off by the refinement, as a fixed skeleton must be."""
    from mocap_hub.offline import run_offline
    from mocap_node.sim import SimulatedRoom, load_rig

    room = SimulatedRoom(load_rig("arc3"), scenario="walk", preset="typical", seed=5)
    run = run_offline(room, FusionEngine(EngineConfig()), 8.0, keep_ticks_from_s=6.0)
    messages = tick_messages(run.ticks)
    persons = [m["persons"][0] for m in messages if m["persons"]]
    assert len(persons) > 50
    first = persons[0]["id"]
    fused = np.array([p["joints_m"] for p in persons if p["id"] == first], dtype=np.float64)
    assert np.isfinite(fused).all()

    def errors_m(stretch: bool) -> np.ndarray:
        out = tmp_path / f"engine-{stretch}.bvh"
        assert export_ticks(out, messages, unit_m=1.0, stretch=stretch) == len(fused)
        reread = reread_m(out, unit_m=1.0)
        return np.stack([np.linalg.norm(reread[name] - fused[:, j], axis=-1)
                         for j, name in enumerate(UNIFORM.joint_names)])

    stretched = errors_m(stretch=True)
    assert stretched.max() < TOLERANCE_M, f"worst {stretched.max() * 1000:.3f} mm"
    fixed = errors_m(stretch=False)
    spread_m = np.ptp(bone_lengths(fused), axis=0).sum()  # no chain can be off by more than every bone's change
    assert fixed.max() <= spread_m, (fixed.max(), spread_m)


def test_hierarchy_and_rotation_order() -> None:
    """Every uniform joint is a joint of the file; the four zero-offset joints sit under the two branch joints; a
    turn about +Y shows up in the root's Yrotation channel only."""
    joints, lengths = truth_through_uniform()
    names = BVH_RIG.names
    assert set(UNIFORM.joint_names) <= set(names)
    assert set(names) - set(UNIFORM.joint_names) == {"ClavicleLeft", "ClavicleRight", "PelvisLeft", "PelvisRight"}
    turn = Rotation.from_euler("y", 40, degrees=True)
    frames = np.stack([joints[0], (joints[0] - joints[0, 0]) @ turn.as_matrix().T + joints[0, 0]])
    text = io.StringIO()
    write_bvh(text, frames, lengths, 1 / 30)
    rows = np.array([list(map(float, line.split())) for line in text.getvalue().splitlines()[-2:]])
    assert rows.shape == (2, 3 + 3 * len(names))  # root position, then Z X Y rotations of every joint
    np.testing.assert_allclose(rows[1, :3], rows[0, :3], atol=1e-9)  # the root (HipCenter) stays put
    root = [Rotation.from_euler("ZXY", row[3:6], degrees=True) for row in rows]
    assert np.degrees((root[1] * (turn * root[0]).inv()).magnitude()) < 1e-4  # the root turned by 40 deg
    np.testing.assert_allclose(rows[1, 6:], rows[0, 6:], atol=1e-4)  # nothing else moved relative to its parent


def test_bad_input_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no fused person"):
        export_ticks(tmp_path / "x.bvh", [{"type": "skeleton", "t_tick_ns": 0, "persons": []}])
    with pytest.raises(ValueError, match="bone_length_m"):
        write_bvh(tmp_path / "x.bvh", np.zeros((1, 20, 3)), np.zeros(19), 1 / 30)
