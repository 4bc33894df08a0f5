"""ZeroMQ ingest: the hub's ROUTER socket, per-sensor state, clock pings and commands to nodes.

Nodes connect DEALER sockets whose identity is their sensor id; the ROUTER sees [identity, type, body]. Every
drain takes all queued messages without awaiting between them (one await per message caps an asyncio loop near
60k msg/s; draining reaches several hundred thousand). Drains come in batches: a message arriving within
MIN_DRAIN_GAP_NS of the last drain waits for the next one (at 32 sensors x 30 Hz nearly every frame was a
wake-up of its own), the tick loop drains right before each tick, and while clock pongs are due every arrival is
drained at once, so no round trip is stretched; after a large drain (a backlog, a flood) the next starts at once.
A drain that took messages looks again at the gap's end (a timer, the reader off) and only one that finds nothing
turns the reader back on: the same batches, with one wake-up each instead of two. Received FRAMEs wait, each
with its own receive stamp, until HANDLE_BATCH of them, another kind of message, the socket's going quiet, the
housekeeping or the tick: the engine gets the same calls in the same order, in larger decode batches.
Decoding is shared.protocol's; bad input is dropped and counted by reason, with a rate-limited warning.

`Ingest.handle()` is the whole per-message logic and needs no socket, so a recording replays through it offline.

Claims (docs/security.md): a sensor id belongs to the peer that first said HELLO with it. ZeroMQ itself refuses a
second live connection with an identity already connected; with CURVE on, each message also carries the sender's
public key ("User-Id"), and a sensor's messages must come with the key its first HELLO came with. A peer without a
HELLO costs no decoding: anything but a HELLO from it is counted "unknown_peer" unread.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import zmq
import zmq.asyncio

from shared import protocol
from shared.errors import ProtocolError

log = logging.getLogger(__name__)

#: how often pings go out: fast while a new sensor's clock model settles, then 2 Hz
PING_FAST_PERIOD_NS = 100_000_000
PING_FAST_FOR_NS = 3_000_000_000
PING_PERIOD_NS = 500_000_000
#: a pong whose round trip exceeds this is stale (queued behind a stall) and useless for clock sync
MAX_PING_ROUND_TRIP_NS = 2_000_000_000
#: how often the loop checks for silent sensors and due pings
HOUSEKEEPING_PERIOD_NS = 20_000_000
#: at most this many messages, or this long, per wake-up before yielding to the tick loop (a flood of messages
#: that are slow to validate must not stall the ticks)
MAX_DRAIN_BATCH = 4096
MAX_DRAIN_NS = 5_000_000
#: a drain receives this many messages (or what is queued), then handles them, the FRAMEs decoded together
#: (protocol.decode_frames: a batch's per-body array work is a few numpy calls, not some twenty per body); the
#: time budget above is checked between chunks
DRAIN_CHUNK = 16
#: FRAMEs received wait, each with its receive stamp, until this many are waiting, and are then handled together
#: (a larger batch for decode_frames, and the handling code warm across it); any other message (a pong, a HELLO)
#: is handled at once with the frames before it, in order. The tick loop's drain_now, the housekeeping and a drain
#: that finds nothing take them too, so a frame waits at most until the next tick (or housekeeping). The engine gets the
#: same calls in the same order with the same stamps, only later (by at most a tick).
HANDLE_BATCH = 16
#: a drain due sooner than this after the last one ended waits for it: messages that arrive close together are
#: taken in one wake-up. A frame's receive stamp (its hub arrival time, which the clock model's arrival
#: envelope reads as per-second minima) is late by at most this; the engine's tick already holds arrivals back by
#: its own cost (3-10 ms), and the tick loop drains right before each tick, so no frame misses a tick by it.
MIN_DRAIN_GAP_NS = 2_000_000
#: after clock pings go out, arrivals are drained at once (no gap) until every pong is back or this has passed:
#: a pong's receive stamp is the end of its round trip, and a stretched round trip is a worse clock sample
PONG_WAIT_NS = 50_000_000
#: a drain that took at least this many messages means a backlog or a flood: the next one starts at once, since
#: each wake-up is amortised already and idling through the gap would only slow the drain (on a loaded machine a
#: timer wakes late, and a 100k-message flood took ten times as long to drain)
BATCH_ENOUGH = 32
#: ZeroMQ drops a connection that sends a message larger than this, before it is buffered whole (the protocol's
#: own limits are far below: shared.protocol.MAX_BODY_BYTES)
MAX_ZMQ_MESSAGE_BYTES = 1 << 16
#: messages queued per node before ZeroMQ stops reading its connection (the node then drops its oldest frames, the
#: newest winning). A hub that falls behind must not buffer seconds of stale frames: at 100k per peer, a starved
#: hub with 32 nodes grew by 220 MiB in a 4-minute soak and answered pongs seconds late; at 256 (8 s of a 30 Hz
#: sensor) a starved hub still decoded frames too old for any tick (a quarter of them "late") and got pongs back
#: over 2 s late. 64 is 2 s at 30 Hz.
RCVHWM_PER_PEER = 64
#: The kernel's receive buffer per connection is left at its default (128 KiB, grown by Linux as needed). A
#: 32 KiB one (tried to hold fewer stale frames behind the pipe) made a flooded connection trickle once ZeroMQ
#: stopped reading it at the high-water mark: the 100k-message fuzz then drained at ~50 messages/s in about one run
#: of four (test_fuzz_ingest timed out), none of twelve without it.
#: A dead connection (node host powered off, cable pulled) is dropped by TCP itself: keepalive probes after 1 s
#: of silence, and a TCP user timeout (ZMQ_TCP_MAXRT) of 3 s on unacknowledged data, the hub's clock pings. Not
#: ZMTP heartbeats: with a receive high-water mark, a hub that falls behind stops reading a full pipe, so it
#: cannot see the PINGs, times the healthy connection out, and libzmq (4.3.5 and earlier) then aborts the whole
#: process on "Assertion failed: _input_stopped" when the reconnected peer's pipe restarts (libzmq issues #3937,
#: #4767; fix proposed in PR #4830). TCP probes are answered by the kernel, however far behind the hub is.
TCP_KEEPALIVE_IDLE_S = 1
TCP_KEEPALIVE_INTERVAL_S = 1
TCP_KEEPALIVE_COUNT = 3
TCP_MAXRT_MS = 3000
#: rate estimates are over windows of this length
RATE_WINDOW_NS = 1_000_000_000
#: a sequence number this far below the last one means the node restarted, not a reordered frame
SEQ_RESTART_GAP = 1000
#: resend_hello requests to one unknown peer at most this often
RESEND_HELLO_PERIOD_NS = 500_000_000
WARNING_PERIOD_NS = 5_000_000_000
#: sensors the hub takes at most (hub.toml `max_sensors`): the calibration's pair tables grow with the square of
#: the sensors ever seen, so HELLOs under ever new ids from a broken or hostile node would exhaust the memory
MAX_SENSORS = 128
#: at that limit, a new sensor takes the place of the one silent the longest, if it has been silent this long
EVICT_SILENT_NS = 60_000_000_000
_FRAME_TYPE = protocol.MessageType.FRAME.value
# pyzmq's constants are enums, and `&` on them builds a new enum member (some microseconds a message on the
# drain's path, as mocap_node/transport.py found): the hot path uses them as plain ints.
_EVENTS = int(zmq.EVENTS)
_POLLIN = int(zmq.POLLIN)
_NOBLOCK = int(zmq.NOBLOCK)

PacketHook = Callable[[int, bytes, bytes, bytes], None]
"""(t_hub_recv_ns, identity, type, body): every received message, as wire bytes, before decoding."""
EventHook = Callable[[int, str, dict[str, Any]], None]
"""(t_hub_ns, event, details): sensor lifecycle events ("hello", "lost", "returned", "bye")."""


class IngestEngine(Protocol):
    """What ingest needs of the fusion engine (mocap_hub.engine.FusionEngine provides it)."""

    def add_sensor(self, hello: protocol.Hello) -> None: ...

    def mark_lost(self, sensor_id: str) -> None: ...

    def remove_sensor(self, sensor_id: str) -> None: ...

    def clock_sample(
        self, sensor_id: str, t_hub_send_ns: int, t_node_recv_ns: int, t_node_send_ns: int, t_hub_recv_ns: int
    ) -> None: ...

    def push_frame(self, frame: protocol.Frame, t_hub_recv_ns: int) -> None: ...


@dataclass
class SensorState:
    """What the hub knows about one sensor's connection. Times are on the hub's monotonic clock."""

    sensor_id: str
    hello: protocol.Hello
    hello_wire: tuple[bytes, bytes]
    first_seen_ns: int
    last_seen_ns: int
    state: str = "connected"  # connected | lost | stopped (said BYE)
    frames: int = 0
    drops: int = 0  # frames missing by sequence gaps
    last_seq: int | None = None
    rate_hz: float = 0.0
    rejects: collections.Counter[str] = field(default_factory=collections.Counter)
    node_frames_dropped: int = 0
    paused: bool = False
    #: the CURVE public key (z85) the first HELLO came with; None without CURVE
    peer_key: str | None = None
    pings_sent: int = 0
    pongs: int = 0
    last_round_trip_ns: int | None = None
    next_ping_ns: int = 0
    _window_start_ns: int = 0
    _window_frames: int = 0

    @property
    def connected(self) -> bool:
        return self.state == "connected"

    def summary(self, now_ns: int) -> dict[str, Any]:
        return {
            "id": self.sensor_id,
            "node_id": self.hello.node_id,
            "model": self.hello.sensor_model,
            "topology": self.hello.topology,
            "software_version": self.hello.software_version,
            "nominal_rate_hz": self.hello.rate_hz,
            "fov_deg": None if self.hello.fov_deg is None else list(self.hello.fov_deg),
            "depth_range_m": None if self.hello.depth_range_m is None else list(self.hello.depth_range_m),
            "state": self.state,
            "connected": self.connected,
            "last_seen_s_ago": (now_ns - self.last_seen_ns) / 1e9,
            "rate_hz": self.rate_hz,
            "frames": self.frames,
            "drops": self.drops,
            "node_frames_dropped": self.node_frames_dropped,
            "paused": self.paused,
            "rejects": dict(self.rejects),
            "peer_key": self.peer_key,
            "round_trip_ms": None if self.last_round_trip_ns is None else self.last_round_trip_ns / 1e6,
        }


def bind_endpoint(endpoint: str) -> str:
    """An endpoint ZeroMQ can bind: tcp port 0 becomes the wildcard port `*`."""
    if endpoint.startswith("tcp://") and endpoint.endswith(":0"):
        return endpoint[:-2] + ":*"
    return endpoint


class Ingest:
    """The hub's side of the node protocol.

    engine: receives sensors, clock samples and frames. send: where replies go (identity, message); None to drop
    them (offline replay). on_packet / on_event: recording hooks, called on the event loop; they must not block.
    min_drain_gap_s: the batching gap (None: MIN_DRAIN_GAP_NS).
    """

    def __init__(
        self,
        engine: IngestEngine,
        *,
        lost_after_s: float = 1.0,
        now_ns: Callable[[], int] = time.monotonic_ns,
        on_packet: PacketHook | None = None,
        on_event: EventHook | None = None,
        min_drain_gap_s: float | None = None,
        max_sensors: int = MAX_SENSORS,
    ) -> None:
        if max_sensors < 1:
            raise ValueError(f"max_sensors must be at least 1, got {max_sensors}")
        self.engine = engine
        self.max_sensors = max_sensors
        self.sensors: dict[str, SensorState] = {}
        #: rejects that belong to no known sensor (unknown peers, undecodable identities)
        self.rejects: collections.Counter[str] = collections.Counter()
        self.messages = 0
        #: CPU time (this thread's) spent receiving, decoding and handling messages, since bind
        self.cpu_ns = 0
        self.endpoint: str | None = None
        self.on_packet = on_packet
        self.on_event = on_event
        #: with CURVE keys: may this key (z85) claim this sensor id? (mocap_hub.security.IngestSecurity.may_claim)
        self.may_claim: Callable[[str, str], bool] | None = None
        self._lost_after_ns = int(lost_after_s * 1e9)
        #: None: MIN_DRAIN_GAP_NS (read at each use)
        self._min_drain_gap_ns = None if min_drain_gap_s is None else round(min_drain_gap_s * 1e9)
        self._now_ns = now_ns
        self._ping_id = 0
        self._resend_hello_at: dict[bytes, int] = {}
        self._warned_at: dict[str, int] = {}
        self._socket: zmq.asyncio.Socket | None = None
        self._raw: zmq.Socket[bytes] | None = None
        self._peer_keys = False
        #: the drain to come: a deferred batch (MIN_DRAIN_GAP_NS) or the rest of one that ran out of budget
        self._drain_again: asyncio.Handle | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._fd: int | None = None  # the socket's descriptor while run() watches it
        self._watching = False  # the reader callback is registered on _fd
        self._draining = False
        self._last_drain_ns: int | None = None
        self._last_drain_messages = 0
        self._pongs_due = 0
        self._pongs_due_until_ns = 0
        self._sends = 0  # sends tried, so a drain knows whether its handling sent anything
        #: received FRAMEs not handled yet (HANDLE_BATCH), in order: (frames, t_hub_recv_ns, peer_key)
        self._waiting: list[tuple[list[bytes], int, str | None]] = []

    # --- the socket -----------------------------------------------------------------------------------------
    def bind(self, ctx: zmq.asyncio.Context, endpoint: str,
             secure: Callable[[zmq.asyncio.Socket], None] | None = None) -> str:
        """Bind the ROUTER socket; returns the actual endpoint (with the chosen port).

        secure: sets up CURVE on the socket before it binds (mocap_hub.security.IngestSecurity.secure); then
        every message's sender key is read and sensor ids are bound to keys.
        """
        socket = ctx.socket(zmq.ROUTER)
        socket.setsockopt(zmq.LINGER, 0)
        socket.setsockopt(zmq.RCVHWM, RCVHWM_PER_PEER)
        socket.setsockopt(zmq.SNDHWM, 1000)
        socket.setsockopt(zmq.MAXMSGSIZE, MAX_ZMQ_MESSAGE_BYTES)
        # A dead connection must go within seconds: while it lingered, its identity would lock the restarted node
        # out. TCP keepalive and user timeout, not ZMTP heartbeats (see TCP_MAXRT_MS for why).
        socket.setsockopt(zmq.TCP_KEEPALIVE, 1)
        socket.setsockopt(zmq.TCP_KEEPALIVE_IDLE, TCP_KEEPALIVE_IDLE_S)
        socket.setsockopt(zmq.TCP_KEEPALIVE_INTVL, TCP_KEEPALIVE_INTERVAL_S)
        socket.setsockopt(zmq.TCP_KEEPALIVE_CNT, TCP_KEEPALIVE_COUNT)
        socket.setsockopt(zmq.TCP_MAXRT, TCP_MAXRT_MS)
        if secure is not None:
            secure(socket)
            self._peer_keys = True
            # With keys, a new connection may take over an identity: its data still counts only with the key the
            # sensor id is bound to, and the rightful node can always take its id back. Without keys, the first
            # connection keeps it (taking it over would be taking over the sensor).
            socket.setsockopt(zmq.ROUTER_HANDOVER, 1)
        try:
            socket.bind(bind_endpoint(endpoint))
        except zmq.ZMQError:
            socket.close(linger=0)
            raise
        self._socket = socket
        # A synchronous shadow of the same socket: draining with NOBLOCK recv needs no await per message.
        self._raw = zmq.Socket.shadow(socket.underlying)
        actual = socket.getsockopt_string(zmq.LAST_ENDPOINT)
        self.endpoint = actual
        log.info("ingest listening on %s", actual)
        return actual

    def close(self) -> None:
        if self._socket is not None:
            self._socket.close(linger=0)
            self._socket = None
            self._raw = None

    async def run(self) -> None:
        """Receive until cancelled: drain the socket when it becomes readable, and keep house every 20 ms.

        The draining runs in a reader callback on the socket's file descriptor, not in an awaited poll: a poll
        future plus a task switch per wake-up cost more than decoding the message. This task owns the callback:
        it adds it and removes it (the callback is off while a drain is scheduled, see _on_readable).
        """
        if self._socket is None or self._raw is None:
            raise RuntimeError("Ingest.run() before bind()")
        self._loop = asyncio.get_running_loop()
        self._fd = int(self._raw.getsockopt(zmq.FD))
        self._watch(True)
        try:
            self._drain()  # what was queued before the callback was in place
            while True:
                await asyncio.sleep(HOUSEKEEPING_PERIOD_NS / 1e9)
                self.handle_waiting()  # a sensor's frames waiting must count before silence is judged
                now_ns = self._now_ns()
                self.housekeeping(now_ns)
                if self._pongs_pending(now_ns) and self._drain_again is not None:
                    self._drain()  # pings went out: their pongs must not wait for a batch (the reader comes back on)
                else:
                    # ZeroMQ's descriptor signals edges: a send (the pings above) may have taken in messages whose
                    # edge no callback will see, so look again.
                    self._look_again()
        finally:
            if self._drain_again is not None:
                self._drain_again.cancel()
                self._drain_again = None
            self.handle_waiting()  # frames received are never dropped unhandled, even at shutdown
            self._watch(False)
            self._fd = None
            self._loop = None

    def drain_now(self) -> None:
        """Receive and handle what has arrived, now (the tick loop calls it right before each tick, so a frame that
        came in before the tick is fused in it, whatever batch it was waiting for)."""
        if not self._draining:
            self._drain(handle_all=True)

    def handle_waiting(self) -> None:
        """Handle the received FRAMEs that wait for a batch (HANDLE_BATCH), now."""
        if self._waiting and not self._draining:
            cpu0_ns = time.thread_time_ns()
            self._draining = True
            try:
                self._handle_waiting()
            finally:
                self._draining = False
                self.cpu_ns += time.thread_time_ns() - cpu0_ns

    def _handle_waiting(self) -> None:
        waiting, self._waiting = self._waiting, []
        self._receive_chunk(waiting)

    def _watch(self, on: bool) -> None:
        """Add or remove the reader callback on the socket's descriptor (only while run() owns it)."""
        if self._fd is None or self._loop is None or on == self._watching:
            return
        if on:
            self._loop.add_reader(self._fd, self._on_readable)
        else:
            self._loop.remove_reader(self._fd)
        self._watching = on

    def _on_readable(self) -> None:
        """The descriptor signalled: drain now, or once MIN_DRAIN_GAP_NS has passed since the last drain.

        While a drain is scheduled the callback is off: the descriptor stays readable until the socket is read,
        so a callback left on would fire on every loop pass until then.
        """
        if self._drain_again is not None:  # pragma: no cover - the callback is off while a drain is scheduled
            return
        now_ns = self._now_ns()
        gap_ns = MIN_DRAIN_GAP_NS if self._min_drain_gap_ns is None else self._min_drain_gap_ns
        wait_ns = 0 if self._last_drain_ns is None else self._last_drain_ns + gap_ns - now_ns
        if wait_ns <= 0 or self._last_drain_messages >= BATCH_ENOUGH or self._pongs_pending(now_ns):
            self._drain()
            return
        raw = self._raw
        # The descriptor also signals ZeroMQ's own commands (a send's acknowledgements, a new connection): defer
        # only for messages. Reading EVENTS takes in the signal; with nothing queued, the next arrival signals anew.
        if raw is None or not int(raw.getsockopt(_EVENTS)) & _POLLIN:
            return
        loop = self._loop if self._loop is not None else asyncio.get_running_loop()
        self._watch(False)
        self._drain_again = loop.call_later(wait_ns / 1e9, self._drain)

    def _pongs_pending(self, now_ns: int) -> bool:
        return self._pongs_due > 0 and now_ns < self._pongs_due_until_ns

    def _look_again(self) -> None:
        """After a send from outside a drain: the send may have taken in the descriptor's signal of messages that
        arrived, which no callback would then see, so ask the socket itself and drain if something waits."""
        raw = self._raw
        if raw is None or self._draining or self._drain_again is not None:
            return  # the drain in progress, or the one scheduled, reads on until the socket is empty
        if self._loop is None:  # not running (offline use): nothing waits on the descriptor
            return
        if int(raw.getsockopt(_EVENTS)) & _POLLIN:
            self._on_readable()

    def _drain(self, handle_all: bool = False) -> None:
        """Receive and handle every queued message, up to MAX_DRAIN_BATCH messages or MAX_DRAIN_NS; FRAMEs wait
        for a batch of HANDLE_BATCH, unless handle_all or the socket was empty (then every one is handled).

        When the budget runs out with messages left, the rest is drained from a callback scheduled behind what
        is ready now (the tick loop among them), so a flood never stalls the ticks. The descriptor is
        edge-triggered, so a drain always ends on an empty socket (EVENTS without POLLIN, or Again), or with the next
        drain scheduled and the reader callback off (one chain of drains, never several side by side): the rest
        of a budget, or, when it took messages (fewer than BATCH_ENOUGH), a look at the gap's end. A drain that
        finds nothing, or ends while pongs are due, turns the reader callback on.
        """
        if self._drain_again is not None:  # called by the reader or the housekeeping while one was scheduled:
            self._drain_again.cancel()  # one drain at a time, or they would multiply and starve the ticks
            self._drain_again = None
        raw = self._raw
        if raw is None:
            return
        cpu0_ns = time.thread_time_ns()
        now_ns = self._now_ns
        drain_until_ns = now_ns() + MAX_DRAIN_NS
        budget = MAX_DRAIN_BATCH
        taken = 0
        self._draining = True
        try:
            while taken < budget:
                # Received DRAIN_CHUNK at a time and then handled, so that the chunk's frames decode together
                # (protocol.decode_frames); each keeps its own receive stamp, taken as it is received.
                chunk: list[tuple[list[bytes], int, str | None]] = []
                empty = False
                # In a drain's first chunk, the socket's EVENTS, not a receive that fails with Again, says it is
                # empty: both take in ZeroMQ's pending commands and leave the descriptor to signal the next arrival,
                # but the Again is an exception built and caught, at the end of every drain (some 15 us of CPU on
                # a drain's cold caches; the look before each message costs 1-3). Most drains take a few messages;
                # a flood's further chunks end on Again, with no look per message.
                ask = taken == 0
                try:
                    for _ in range(min(DRAIN_CHUNK, budget - taken)):
                        try:
                            if ask and not int(raw.getsockopt(_EVENTS)) & _POLLIN:
                                empty = True
                                break
                            if self._peer_keys:
                                parts = raw.recv_multipart(_NOBLOCK, copy=False)
                                peer_key = str(parts[0].get("User-Id"))
                                chunk.append(([p.bytes for p in parts], now_ns(), peer_key))
                            else:
                                chunk.append((raw.recv_multipart(_NOBLOCK), now_ns(), None))
                        except zmq.Again:
                            empty = True
                            break
                        except zmq.ZMQError:
                            raise
                        except Exception:  # as a bug in handling one message (see _receive_chunk)
                            self._count_internal()
                finally:  # a ZMQError other than Again goes on up, after what was received is handled
                    taken += len(chunk)
                    sends0 = self._sends
                    waiting = self._waiting
                    waiting.extend(chunk)
                    # a batch's worth, the caller's wish, a ZMQError on its way up, or a message other than a
                    # FRAME: handle what waits, in order
                    if (len(waiting) >= HANDLE_BATCH or handle_all or not empty
                            or any(len(m[0]) != 3 or m[0][1] != _FRAME_TYPE for m in chunk)):
                        self._handle_waiting()
                look = False
                if empty:
                    end_ns = now_ns()
                    gap_ns = MIN_DRAIN_GAP_NS if self._min_drain_gap_ns is None else self._min_drain_gap_ns
                    # Messages came: more are likely within the gap, and the reader would only defer them to its
                    # end (_on_readable), so look then, without the reader (its wake-up, the socket's EVENTS and
                    # the reader's removal and return cost as much as a frame's decoding). The same batches as the
                    # reader's, one wake-up each; a look that finds nothing turns the reader back on.
                    look = (0 < taken < BATCH_ENOUGH and gap_ns > 0 and self._loop is not None
                            and self._fd is not None and not self._pongs_pending(end_ns))
                    if not look and self._waiting:
                        self._handle_waiting()  # no drain is scheduled that would take them
                # A reply sent while handling (a HELLO's ack, a resend_hello) may have taken in the descriptor's
                # signal of messages that arrived after the socket was found empty: ask the socket, as _look_again
                # does (without this a flood from unknown peers drained at the housekeeping's pace).
                if empty and self._sends != sends0 and int(raw.getsockopt(_EVENTS)) & _POLLIN:
                    empty = False
                if empty:
                    self._last_drain_ns = end_ns
                    if look and self._loop is not None:
                        self._watch(False)
                        self._drain_again = self._loop.call_later(gap_ns / 1e9, self._drain)
                    else:
                        self._watch(True)
                    return
                if now_ns() >= drain_until_ns:
                    break
            self._last_drain_ns = now_ns()
            self._watch(False)
            self._drain_again = asyncio.get_running_loop().call_soon(self._drain)
        finally:
            self._draining = False
            self._last_drain_messages = taken
            self.cpu_ns += time.thread_time_ns() - cpu0_ns

    def _receive_chunk(self, chunk: list[tuple[list[bytes], int, str | None]]) -> None:
        """receive() each message of a drain's chunk, in order, with the FRAMEs of known peers decoded together
        first (their decoding does not depend on what the messages before them do; a peer unknown or with another
        key costs no decoding, as in handle)."""
        decoded: list[protocol.Message | ProtocolError | None] = [None] * len(chunk)
        # the sensor each batch-decoded FRAME comes from (its key checked): a sensor, once known, stays in
        # self.sensors with the same key, so what the batch found still holds when the message's turn comes
        senders: list[SensorState | None] = [None] * len(chunk)
        try:
            batch: list[int] = []
            sensors = self.sensors
            for index, (frames, _, peer_key) in enumerate(chunk):
                if len(frames) == 3 and frames[1] == _FRAME_TYPE:
                    try:
                        sensor = sensors.get(frames[0].decode("utf-8"))
                    except UnicodeDecodeError:
                        continue
                    if sensor is not None and sensor.peer_key == peer_key:
                        batch.append(index)
                        senders[index] = sensor
            if batch:
                for index, result in zip(batch, protocol.decode_frames([chunk[i][0][2] for i in batch]), strict=True):
                    decoded[index] = result
        except Exception:  # a bug in the batch must not cost its messages: each decodes on its own below
            decoded = [None] * len(chunk)
            senders = [None] * len(chunk)
            if self._warn_due("internal"):
                log.exception("ingest's batched decode failed; decoding one by one")
        frames_in = False
        for (frames, t_hub_recv_ns, peer_key), message, sender in zip(chunk, decoded, senders, strict=True):
            try:
                if sender is not None and type(message) is protocol.Frame:
                    self._receive_frame(sender, frames, t_hub_recv_ns, message)
                    frames_in = True
                else:
                    self._receive(frames, t_hub_recv_ns, peer_key, message)
            except Exception:  # a bug in handling one message must not stop the drain chain or kill run()
                self._count_internal()
        # The engine's work for the next tick that these frames allow (FusionEngine.prepare: their rebuild), done
        # now rather than in the tick, which is latency; an engine without it does it in the tick.
        prepare = getattr(self.engine, "prepare", None) if frames_in else None
        if prepare is not None:
            try:
                prepare()
            except Exception:
                self._count_internal()

    def _receive_frame(self, sensor: SensorState, frames: list[bytes], t_hub_recv_ns: int,
                       frame: protocol.Frame) -> None:
        """_receive of a FRAME [identity, type, body] from a known sensor with its key, decoded (_receive_chunk
        checked all of that): the steps _receive and _handle take for it, without asking again (on the drain's
        cold caches, each call and lookup costs)."""
        self.messages += 1
        if self.on_packet is not None:
            self.on_packet(t_hub_recv_ns, *frames)
        sensor_id = sensor.sensor_id
        if frame.sensor_id != sensor_id:
            self._reject(sensor, "identity", "message for %r from peer %r", frame.sensor_id, sensor_id)
            return
        sensor.last_seen_ns = t_hub_recv_ns
        if sensor.state != "connected":
            sensor.state = "connected"
            self._event(t_hub_recv_ns, "returned", sensor_id)
        self._on_frame(sensor, frame, t_hub_recv_ns)

    def _count_internal(self) -> None:
        self.rejects["internal"] += 1
        if self._warn_due("internal"):
            log.exception("ingest failed on a message (counted as 'internal')")

    def _send(self, identity: bytes, message: protocol.Message) -> bool:
        if self._raw is None:
            return False
        self._sends += 1
        try:
            self._raw.send_multipart([identity, *protocol.encode(message)], zmq.NOBLOCK)
        except zmq.Again:
            return False
        except zmq.ZMQError as exc:  # the peer vanished between receive and reply
            self._warn("send", "cannot send to %r: %s", identity, exc)
            return False
        return True

    # --- per message ------------------------------------------------------------------------------------------
    def receive(self, frames: list[bytes], t_hub_recv_ns: int, peer_key: str | None = None) -> None:
        """One ROUTER message [identity, type, body] received at t_hub_recv_ns (peer_key: its CURVE key)."""
        self._receive(frames, t_hub_recv_ns, peer_key, None)

    def _receive(self, frames: list[bytes], t_hub_recv_ns: int, peer_key: str | None,
                 decoded: protocol.Message | ProtocolError | None) -> None:
        """receive(), with the body's decoding done already (decoded: protocol.decode's message or error) or not
        (None)."""
        self.messages += 1
        if len(frames) != 3:
            self._reject(None, "multipart", "message with %d parts, want 3", len(frames))
            return
        identity, kind, body = frames
        if self.on_packet is not None:
            self.on_packet(t_hub_recv_ns, identity, kind, body)
        self._handle(identity, kind, body, t_hub_recv_ns, peer_key, decoded)

    def handle(self, identity: bytes, kind: bytes, body: bytes, t_hub_recv_ns: int,
               peer_key: str | None = None) -> None:
        """Decode and act on one message from the peer `identity` (peer_key: its CURVE key, if any)."""
        self._handle(identity, kind, body, t_hub_recv_ns, peer_key, None)

    def _handle(self, identity: bytes, kind: bytes, body: bytes, t_hub_recv_ns: int, peer_key: str | None,
                decoded: protocol.Message | ProtocolError | None) -> None:
        """handle(), with the body decoded already (decoded: protocol.decode's answer for [kind, body]) or not."""
        try:
            sensor_id = identity.decode("utf-8")
        except UnicodeDecodeError:
            self._reject(None, "identity", "peer identity %r is not utf-8", identity)
            return
        sensor = self.sensors.get(sensor_id)
        if sensor is None and kind != protocol.MessageType.HELLO.value:
            self._unknown_peer(identity, t_hub_recv_ns)
            return
        if sensor is not None and sensor.peer_key != peer_key:
            self._reject(sensor, "claim", "message for sensor %r with key %s; it belongs to key %s",
                         sensor_id, peer_key or "none", sensor.peer_key or "none")
            return
        if decoded is None:
            try:
                decoded = protocol.decode([kind, body])
            except ProtocolError as exc:
                decoded = exc
        if isinstance(decoded, ProtocolError):
            self._reject(sensor, decoded.reason, "rejected message from %r: %s", sensor_id, decoded)
            return
        message = decoded
        if isinstance(message, protocol.Hello):
            self._on_hello(identity, sensor_id, message, (kind, body), t_hub_recv_ns, peer_key)
            return
        if sensor is None:  # pragma: no cover - only a HELLO gets here without a sensor
            self._unknown_peer(identity, t_hub_recv_ns)
            return
        if getattr(message, "sensor_id", sensor_id) != sensor_id:
            self._reject(sensor, "identity", "message for %r from peer %r", getattr(message, "sensor_id", ""), sensor_id)
            return
        sensor.last_seen_ns = t_hub_recv_ns
        if isinstance(message, protocol.Bye):
            sensor.state = "stopped"
            self.engine.mark_lost(sensor_id)
            self._event(t_hub_recv_ns, "bye", sensor_id, reason=message.reason)
            return
        if sensor.state != "connected":
            sensor.state = "connected"
            self._event(t_hub_recv_ns, "returned", sensor_id)
        if isinstance(message, protocol.Frame):
            self._on_frame(sensor, message, t_hub_recv_ns)
        elif isinstance(message, protocol.ClockPong):
            self._on_pong(sensor, message, t_hub_recv_ns)
        elif isinstance(message, protocol.Heartbeat):
            sensor.node_frames_dropped = message.frames_dropped
            sensor.paused = message.paused
        else:
            self._reject(sensor, "direction", "hub-bound message of type %s from %r", kind, sensor_id)

    def _on_hello(
        self, identity: bytes, sensor_id: str, hello: protocol.Hello, wire: tuple[bytes, bytes], t_ns: int,
        peer_key: str | None = None,
    ) -> None:
        if hello.sensor_id != sensor_id:
            self._reject(self.sensors.get(sensor_id), "identity",
                         "HELLO for sensor %r from peer %r", hello.sensor_id, sensor_id)
            return
        sensor = self.sensors.get(sensor_id)
        if sensor is None and peer_key is not None and self.may_claim is not None and not self.may_claim(sensor_id,
                                                                                                        peer_key):
            self.rejects["claim"] += 1
            self._warn("claim", "HELLO for sensor %r with key %s refused: the id has an authorised key of its own",
                       sensor_id, peer_key)
            return
        if sensor is None and len(self.sensors) >= self.max_sensors and not self._make_room(t_ns):
            self.rejects["capacity"] += 1
            self._warn("capacity", "HELLO for new sensor %r refused: the hub has its max_sensors (%d), none of "
                       "them silent for %.0f s", sensor_id, self.max_sensors, EVICT_SILENT_NS / 1e9)  # fmt: skip
            return
        try:
            # Again on a repeated HELLO: the node restarted or reconnected, so the engine restarts its clock
            # model (its calibration stays).
            self.engine.add_sensor(hello)
        except ValueError as exc:
            (self.rejects if sensor is None else sensor.rejects)["hello"] += 1
            self._warn("hello", "refused HELLO from %r: %s", sensor_id, exc)
            return
        if sensor is None:
            sensor = SensorState(sensor_id, hello, wire, first_seen_ns=t_ns, last_seen_ns=t_ns, peer_key=peer_key,
                                 next_ping_ns=t_ns, _window_start_ns=t_ns)
            self.sensors[sensor_id] = sensor
            log.info("sensor %s joined (%s, node %s, %g Hz)", sensor_id, hello.sensor_model, hello.node_id,
                     hello.rate_hz)
        else:
            # The node restarted or missed our ack: same sensor, fresh sequence and clock-sync burst.
            sensor.hello, sensor.hello_wire = hello, wire
            sensor.last_seq = None
            sensor.first_seen_ns = t_ns
            sensor.next_ping_ns = t_ns
            sensor.state = "connected"
        sensor.last_seen_ns = t_ns
        self._resend_hello_at.pop(identity, None)
        self._event(t_ns, "hello", sensor_id, model=hello.sensor_model)
        self._send(identity, protocol.Config(settings={"hello_ack": True}))

    def _make_room(self, t_ns: int) -> bool:
        """At max_sensors: forget the sensor silent the longest, if it is not connected and has been silent for
        EVICT_SILENT_NS (a sensor replaced or renamed long ago); whether there is room now."""
        silent = [s for s in self.sensors.values() if s.state != "connected" and t_ns - s.last_seen_ns >= EVICT_SILENT_NS]
        if not silent:
            return False
        gone = min(silent, key=lambda s: s.last_seen_ns)
        log.warning("sensor %s forgotten (silent for %.0f s) to make room for a new one (max_sensors %d)",
                    gone.sensor_id, (t_ns - gone.last_seen_ns) / 1e9, self.max_sensors)  # fmt: skip
        del self.sensors[gone.sensor_id]
        self.engine.remove_sensor(gone.sensor_id)
        self._event(t_ns, "forgotten", gone.sensor_id)
        return True

    def _on_frame(self, sensor: SensorState, frame: protocol.Frame, t_hub_recv_ns: int) -> None:
        if sensor.last_seq is not None:
            gap = frame.seq - sensor.last_seq
            if gap <= 0 and -gap < SEQ_RESTART_GAP:
                sensor.rejects["reordered"] += 1
                return
            if gap > 1:
                sensor.drops += gap - 1
        sensor.last_seq = frame.seq
        sensor.frames += 1
        sensor._window_frames += 1
        try:
            self.engine.push_frame(frame, t_hub_recv_ns)
        except ValueError as exc:  # a frame the engine cannot use (e.g. before the clock is synced)
            self._reject(sensor, "engine", "frame %d from %r refused: %s", frame.seq, sensor.sensor_id, exc)

    def _on_pong(self, sensor: SensorState, pong: protocol.ClockPong, t_hub_recv_ns: int) -> None:
        round_trip_ns = t_hub_recv_ns - pong.t_hub_send_ns
        if not 0 <= round_trip_ns <= MAX_PING_ROUND_TRIP_NS:
            sensor.rejects["pong_stale"] += 1
            return
        try:
            self.engine.clock_sample(sensor.sensor_id, pong.t_hub_send_ns, pong.t_node_recv_ns, pong.t_node_send_ns,
                                     t_hub_recv_ns)
        except ValueError as exc:  # impossible timestamps (a node clock stepped mid-exchange, or a bad peer)
            self._reject(sensor, "pong_invalid", "clock pong from %r refused: %s", sensor.sensor_id, exc)
            return
        sensor.pongs += 1
        sensor.last_round_trip_ns = round_trip_ns
        if self._pongs_due > 0:
            self._pongs_due -= 1

    def _unknown_peer(self, identity: bytes, t_ns: int) -> None:
        """A peer we have no HELLO from (the hub restarted): ask it to introduce itself again."""
        self.rejects["unknown_peer"] += 1
        last = self._resend_hello_at.get(identity)
        if last is None or t_ns - last >= RESEND_HELLO_PERIOD_NS:
            self._resend_hello_at[identity] = t_ns
            self._send(identity, protocol.Config(settings={"resend_hello": True}))

    # --- time-driven ------------------------------------------------------------------------------------------
    def housekeeping(self, now_ns: int) -> None:
        """Mark silent sensors lost, send due clock pings, update rate estimates."""
        if now_ns >= self._pongs_due_until_ns:
            self._pongs_due = 0  # the pongs still out are lost or stale
        for sensor in self.sensors.values():
            if sensor.state == "connected" and now_ns - sensor.last_seen_ns > self._lost_after_ns:
                sensor.state = "lost"
                self.engine.mark_lost(sensor.sensor_id)
                self._event(now_ns, "lost", sensor.sensor_id)
                log.warning("sensor %s lost (silent for %.2f s)", sensor.sensor_id,
                            (now_ns - sensor.last_seen_ns) / 1e9)
            if now_ns - sensor._window_start_ns >= RATE_WINDOW_NS:
                sensor.rate_hz = sensor._window_frames * 1e9 / (now_ns - sensor._window_start_ns)
                sensor._window_start_ns, sensor._window_frames = now_ns, 0
            if sensor.state == "connected" and now_ns >= sensor.next_ping_ns:
                self._ping_id += 1
                t_send_ns = self._now_ns()
                if self._send(sensor.sensor_id.encode(), protocol.ClockPing(self._ping_id, t_send_ns)):
                    sensor.pings_sent += 1
                    # Until its pong is back, arrivals are drained at once: no batching gap in its round trip.
                    self._pongs_due += 1
                    self._pongs_due_until_ns = t_send_ns + PONG_WAIT_NS
                fast = now_ns - sensor.first_seen_ns < PING_FAST_FOR_NS
                sensor.next_ping_ns = now_ns + (PING_FAST_PERIOD_NS if fast else PING_PERIOD_NS)

    # --- commands ---------------------------------------------------------------------------------------------
    def send_command(self, sensor_id: str, name: protocol.CommandName, value: float | None = None) -> bool:
        """Send a COMMAND to one node; KeyError for an unknown sensor; False if it could not be queued."""
        if sensor_id not in self.sensors:
            raise KeyError(sensor_id)
        sent = self._send(sensor_id.encode(), protocol.Command(name, value))
        self._look_again()
        return sent

    def send_config(self, sensor_id: str, settings: dict[str, float | int | str | bool]) -> bool:
        if sensor_id not in self.sensors:
            raise KeyError(sensor_id)
        sent = self._send(sensor_id.encode(), protocol.Config(settings=settings))
        self._look_again()
        return sent

    # --- reporting ----------------------------------------------------------------------------------------------
    def summary(self) -> list[dict[str, Any]]:
        now_ns = self._now_ns()
        return [s.summary(now_ns) for s in self.sensors.values()]

    def counts(self) -> dict[str, int]:
        states = collections.Counter(s.state for s in self.sensors.values())
        return {"connected": states["connected"], "lost": states["lost"], "stopped": states["stopped"]}

    def _event(self, t_ns: int, event: str, sensor_id: str, **details: Any) -> None:
        if self.on_event is not None:
            self.on_event(t_ns, event, {"sensor_id": sensor_id, **details})

    def _reject(self, sensor: SensorState | None, reason: str, message: str, *args: object) -> None:
        (sensor.rejects if sensor is not None else self.rejects)[reason] += 1
        self._warn(reason, message, *args)

    def _warn(self, key: str, message: str, *args: object) -> None:
        if self._warn_due(key):
            log.warning(message + " (further %s warnings muted for 5 s)", *args, key)

    def _warn_due(self, key: str) -> bool:
        now_ns = self._now_ns()
        last = self._warned_at.get(key)
        if last is None or now_ns - last >= WARNING_PERIOD_NS:
            self._warned_at[key] = now_ns
            return True
        return False
