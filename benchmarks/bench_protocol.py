"""FRAME cost per frame: pack_body, encode, decode and rebuild, and bytes per one-body frame, on simulator frames.

    .venv/bin/python benchmarks/bench_protocol.py [--scenario turntable] [--preset typical] [--seconds 20]

The frames are the simulated room's (arc3, every sensor), mapped onto the uniform skeleton by the node's pipeline
before timing, so the figures are the protocol's own cost: pack_body (angle set, bone lengths, confidence angles),
protocol.encode, and on the hub protocol.decode (and, for comparison, msgpack alone and the bodies through the checked
path that the fast path hands bad input to: decode's cost before the fast path) and packets.rebuild_body. Each step is
timed over all frames in CPU time (time.process_time), best of --repeat passes: the machine is shared, and the best
pass is the least disturbed. Bytes are the FRAME body as sent.
Targets (issues 2 and 4): at most 400 bytes for a one-body frame; the node's whole budget is 5 % of a core at 30 Hz
(1.67 ms per frame).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import msgpack  # noqa: E402
import numpy as np  # noqa: E402
import numpy.typing as npt  # noqa: E402

from mocap_node.pipeline import SensorPipeline  # noqa: E402
from mocap_node.sim import SimulatedRoom  # noqa: E402
from shared import protocol  # noqa: E402
from shared.kinematics import default_bone_lengths  # noqa: E402
from shared.packets import pack_body, rebuild_body  # noqa: E402
from shared.topology import ROOT, TOPOLOGIES, JointStatus  # noqa: E402

BYTES_TARGET = 400


Body = tuple[str, int, npt.NDArray[np.float64], npt.NDArray[np.int8]]


def uniform_bodies(rig: str, scenario: str, preset: str, seconds: float) -> list[Body]:
    """(sensor_id, body_id, joints_m (20,3), status (20,)) of every body the room's sensors see, uniform skeleton."""
    room = SimulatedRoom(rig, scenario=scenario, preset=preset, seed=1)
    pipelines = {
        sensor_id: SensorPipeline(sensor_id, TOPOLOGIES[room.sensor_info(sensor_id).topology])
        for sensor_id in room.sensor_ids
    }
    bodies: list[Body] = []
    for frame, _ in room.run(seconds):
        for body_id, joints, status in pipelines[frame.sensor_id].uniform_bodies(frame):
            if status[ROOT] != JointStatus.UNKNOWN:
                bodies.append((frame.sensor_id, body_id, joints, status))
    return bodies


def best_us(step: Callable[[], object], n: int, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        start = time.process_time()
        step()
        best = min(best, time.process_time() - start)
    return best / n * 1e6


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rig", default="arc3")
    parser.add_argument("--scenario", default="turntable")
    parser.add_argument("--preset", default="typical")
    parser.add_argument("--seconds", type=float, default=20.0, help="simulated seconds of frames (default 20)")
    parser.add_argument("--repeat", type=int, default=5, help="timed passes, best kept (default 5)")
    args = parser.parse_args(argv)

    bodies = uniform_bodies(args.rig, args.scenario, args.preset, args.seconds)
    n = len(bodies)
    packets = [pack_body(body_id, joints, status) for _, body_id, joints, status in bodies]
    messages = [
        protocol.Frame(sensor_id=sensor_id, seq=i, t_capture_ns=1_765_000_000_000_000_000 + i, bodies=(packet,))
        for i, ((sensor_id, _, _, _), packet) in enumerate(zip(bodies, packets, strict=True))
    ]
    encoded = [protocol.encode(m) for m in messages]
    decoded = [protocol.decode(frames) for frames in encoded]
    table = default_bone_lengths()

    def pack_all() -> None:
        for _, body_id, joints, status in bodies:
            pack_body(body_id, joints, status)

    def encode_all() -> None:
        for message in messages:
            protocol.encode(message)

    def node_all() -> None:
        for i, (sensor_id, body_id, joints, status) in enumerate(bodies):
            protocol.encode(protocol.Frame(sensor_id, i, i, (pack_body(body_id, joints, status),)))

    def decode_all() -> None:
        for frames in encoded:
            protocol.decode(frames)

    def decode_checked_all() -> None:  # decode as it was before the fast path: every body on the checked path
        for frames in encoded:
            wire = msgpack.unpackb(frames[1], raw=False)
            protocol._checked_bodies_from_wire(wire["bodies"])

    def unpack_all() -> None:
        for frames in encoded:
            msgpack.unpackb(frames[1], raw=False)

    def rebuild_all() -> None:
        for message in decoded:
            assert isinstance(message, protocol.Frame)
            rebuild_body(message.bodies[0], table)

    sizes = [len(frames[1]) for frames in encoded]
    raw_joints = [int(protocol.required_raw_joints(p.valid, p.status).sum()) for p in packets]
    print(f"{args.rig} {args.scenario} preset={args.preset}: {n} one-body frames, protocol {protocol.PROTOCOL_VERSION}")
    print(
        f"  FRAME body: mean {statistics.mean(sizes):.0f} B, max {max(sizes)} B,"
        f" {sum(s > BYTES_TARGET for s in sizes)} above {BYTES_TARGET} B;"
        f" raw joints per body mean {statistics.mean(raw_joints):.1f}, max {max(raw_joints)}"
    )
    figures = {
        "pack_body": best_us(pack_all, n, args.repeat),
        "encode": best_us(encode_all, n, args.repeat),
        "pack_body + encode": best_us(node_all, n, args.repeat),
        "decode": best_us(decode_all, n, args.repeat),
        "  of which unpackb": best_us(unpack_all, n, args.repeat),
        "unpackb + checked path": best_us(decode_checked_all, n, args.repeat),
        "rebuild_body": best_us(rebuild_all, n, args.repeat),
    }
    for name, us in figures.items():
        print(f"  {name:<20} {us:7.1f} us per frame ({us * 30 / 1e4:.2f} % of a core at 30 Hz)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
