"""Ingest._receive_chunk (a drain's messages, the FRAMEs of known peers decoded together and then handled without
asking again who sent them) does exactly what receive() does message by message: the engine's calls in order
with their stamps, every sensor's counters and rejects, the hooks' calls, on a seeded mix of good, bad, reordered,
foreign and unknown messages."""

from __future__ import annotations

from typing import Any

import numpy as np
from skeletons import standing_skeleton

from mocap_hub.ingest import Ingest
from shared import protocol
from shared.packets import pack_bodies
from shared.topology import N_UNIFORM_JOINTS, JointStatus


class RecordingEngine:
    """Every call ingest makes, in order; a frame is recorded by its fields (decoded arrays compared by value)."""

    def __init__(self) -> None:
        self.calls: list[tuple[Any, ...]] = []

    def add_sensor(self, hello: protocol.Hello) -> None:
        self.calls.append(("add_sensor", hello.sensor_id))

    def mark_lost(self, sensor_id: str) -> None:
        self.calls.append(("mark_lost", sensor_id))

    def clock_sample(self, sensor_id: str, t1: int, t2: int, t3: int, t4: int) -> None:
        self.calls.append(("clock_sample", sensor_id, t1, t2, t3, t4))

    def push_frame(self, frame: protocol.Frame, t_hub_recv_ns: int) -> None:
        if frame.seq % 17 == 5:
            raise ValueError("refused by the engine")  # counted as "engine"
        bodies = tuple((b.body_id, b.root_m.tobytes(), b.rotvec.tobytes(), b.valid.tobytes(),
                        b.raw_joints_m.tobytes(), b.status.tobytes(), b.bone_length_m.tobytes(),
                        repr(b.alpha_deg), repr(b.beta_deg)) for b in frame.bodies)
        self.calls.append(("push_frame", frame.sensor_id, frame.seq, frame.t_capture_ns, frame.tilt_deg, bodies,
                           t_hub_recv_ns))


def _messages(rng: np.random.Generator) -> list[tuple[list[bytes], int, str | None]]:
    """Seeded ROUTER messages [identity, type, body] with receive stamps and peer keys."""
    def hello(sensor_id: str) -> list[bytes]:
        return [sensor_id.encode(), *protocol.encode(protocol.Hello(f"node-{sensor_id}", sensor_id, "simulated",
                                                                    "uniform", "test", 30.0))]

    def frame(sensor_id: str, seq: int, body_id: int = 1) -> list[bytes]:
        joints = standing_skeleton(root=(float(rng.uniform(-1, 1)), 1.0, 2.5))[None]
        joints = joints + rng.normal(0.0, 0.01, (1, N_UNIFORM_JOINTS, 3))
        status = np.full((1, N_UNIFORM_JOINTS), int(JointStatus.TRACKED), dtype=np.int8)
        if rng.random() < 0.3:
            status[0, 6:8] = int(JointStatus.INFERRED)  # a partial body (raw joints travel)
        bodies = pack_bodies([body_id], joints, status)
        return [sensor_id.encode(), *protocol.encode(protocol.Frame(sensor_id, seq, 1_000 * seq, bodies))]

    messages: list[tuple[list[bytes], int, str | None]] = []
    t = 1_000_000
    seqs = {"a": 0, "b": 0, "c": 0}
    for sensor_id in ("a", "b"):
        t += 1000
        messages.append((hello(sensor_id), t, "key-" + sensor_id))
    for _ in range(400):
        t += int(rng.integers(1, 200_000))
        sensor_id = ["a", "b", "c"][int(rng.integers(0, 3))]
        key = "key-" + sensor_id
        roll = rng.random()
        if sensor_id == "c" and roll < 0.05:
            parts = hello("c")  # c joins midway; its frames before were from an unknown peer
        elif roll < 0.70:
            seqs[sensor_id] += int(rng.integers(1, 3))  # some gaps: drops
            parts = frame(sensor_id, seqs[sensor_id])
        elif roll < 0.74:
            parts = frame(sensor_id, max(seqs[sensor_id] - 1, 0))  # reordered
        elif roll < 0.78:
            parts = frame(sensor_id, seqs[sensor_id] + 1)
            parts[2] = parts[2][:-3]  # truncated: malformed
        elif roll < 0.81:
            parts = frame("b" if sensor_id != "b" else "a", 10_000 + int(rng.integers(0, 100)))
            parts[0] = sensor_id.encode()  # a frame naming another sensor
        elif roll < 0.84:
            parts = frame(sensor_id, seqs[sensor_id] + 1)
            key = "someone-else"  # the claim check
        elif roll < 0.86:
            parts = [b"\xff\xfe", *frame(sensor_id, 1)[1:]]  # identity not utf-8
        elif roll < 0.88:
            parts = frame(sensor_id, 1)[:2]  # two parts
        elif roll < 0.92:
            parts = [sensor_id.encode(), *protocol.encode(protocol.ClockPong(sensor_id, 7, t - 500_000, 10, 20))]
        elif roll < 0.94:
            parts = [sensor_id.encode(), *protocol.encode(protocol.Heartbeat(sensor_id, 3, frames_dropped=2))]
        elif roll < 0.96:
            parts = [sensor_id.encode(), *protocol.encode(protocol.Bye(sensor_id, "restart"))]  # then "returned"
        else:
            parts = [sensor_id.encode(), b"FRAME", b"\x81\xa1v\x92\x01\x01"]  # a map without the fields
        messages.append((parts, t, key))
    return messages


def _observed(ingest: Ingest, engine: RecordingEngine, packets: list[tuple[Any, ...]],
              events: list[tuple[Any, ...]]) -> dict[str, Any]:
    sensors = {sid: {k: v for k, v in vars(s).items() if k != "hello"} for sid, s in ingest.sensors.items()}
    return {"calls": engine.calls, "packets": packets, "events": events, "messages": ingest.messages,
            "rejects": dict(ingest.rejects), "sensors": sensors}


def _ingest() -> tuple[Ingest, RecordingEngine, list[tuple[Any, ...]], list[tuple[Any, ...]]]:
    engine = RecordingEngine()
    packets: list[tuple[Any, ...]] = []
    events: list[tuple[Any, ...]] = []
    ingest = Ingest(engine, now_ns=lambda: 0, on_packet=lambda *args: packets.append(args),
                    on_event=lambda t, e, d: events.append((t, e, dict(d))))
    return ingest, engine, packets, events


def test_receive_chunk_acts_as_receive_one_by_one() -> None:
    messages = _messages(np.random.default_rng(1234))
    one, one_engine, one_packets, one_events = _ingest()
    for frames, t_ns, key in messages:
        one.receive(list(frames), t_ns, key)
    chunked, engine, packets, events = _ingest()
    rng = np.random.default_rng(99)
    at = 0
    while at < len(messages):
        size = int(rng.integers(1, 24))
        chunked._receive_chunk([(list(f), t, k) for f, t, k in messages[at : at + size]])
        at += size
    want = _observed(one, one_engine, one_packets, one_events)
    assert _observed(chunked, engine, packets, events) == want
    # the mix reached every branch it is meant to
    pushed = sum(call[0] == "push_frame" for call in want["calls"])
    rejects = {reason for s in one.sensors.values() for reason in s.rejects} | set(one.rejects)
    assert pushed > 150 and {"reordered", "malformed", "identity", "claim", "engine", "field"} <= rejects
    assert {"unknown_peer", "multipart"} <= set(one.rejects)
    assert any(e[1] == "returned" for e in want["events"]) and "c" in one.sensors


class PreparingEngine(RecordingEngine):
    """RecordingEngine with FusionEngine.prepare, which may be told to fail."""

    def __init__(self) -> None:
        super().__init__()
        self.fail = False

    def prepare(self) -> None:
        self.calls.append(("prepare",))
        if self.fail:
            raise RuntimeError("prepare broke")


def test_a_chunk_with_frames_prepares_the_engine_after_them_and_a_failure_is_counted() -> None:
    """After a chunk's frames are pushed, the engine prepares the next tick once (its rebuild of them); a chunk
    without frames does not ask. A prepare that fails is counted as internal and the next chunk goes on."""
    messages = _messages(np.random.default_rng(1234))
    engine = PreparingEngine()
    ingest = Ingest(engine, now_ns=lambda: 0)
    hellos = [m for m in messages if m[0][1] == b"HELLO"][:2]
    ingest._receive_chunk([(list(f), t, k) for f, t, k in hellos])
    assert ("prepare",) not in engine.calls
    frames = [m for m in messages if m[0][1] == b"FRAME" and m[0][0] in (b"a", b"b") and m[2] in ("key-a", "key-b")]
    ingest._receive_chunk([(list(f), t, k) for f, t, k in frames[:3]])
    kinds = [call[0] for call in engine.calls]
    assert kinds.count("prepare") == 1 and kinds[-1] == "prepare" and "push_frame" in kinds
    engine.fail = True
    ingest._receive_chunk([(list(f), t, k) for f, t, k in frames[3:6]])
    assert ingest.rejects["internal"] == 1
    engine.fail = False
    pushed = sum(call[0] == "push_frame" for call in engine.calls)
    ingest._receive_chunk([(list(f), t, k) for f, t, k in frames[6:9]])
    assert sum(call[0] == "push_frame" for call in engine.calls) > pushed
