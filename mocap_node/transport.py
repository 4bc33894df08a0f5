"""The node's side of the ZeroMQ link to the hub: one DEALER socket, a data path and a control path.

Layout (docs: the team contracts' ZeroMQ section). The hub binds a ROUTER; the node connects a DEALER whose
identity is its sensor id. Every message is [type, body] from shared.protocol.encode.

- Data path: `send_frame` never blocks. While the hub is connected and nothing is queued, the frame goes to the
  socket at once (a non-blocking send from the sensor loop: no task to wake per frame); otherwise it waits in a
  bounded queue where the newest wins: when it is full the oldest frame is dropped and counted, and the queue is
  flushed when the hub answers again. A frame the socket refuses (no connection, high-water mark reached) is
  dropped and counted too; the sensor loop never stalls on the network.
- Control path: HELLO on every new connection and then every `hello_interval_s` until the hub answers with
  anything (CONFIG is its ack); HEARTBEAT every `heartbeat_interval_s` while connected; CLOCK_PING answered at
  once with CLOCK_PONG; CONFIG(resend_hello) makes the node introduce itself again (the hub restarted); COMMANDs
  and other CONFIG settings go to the agent through callbacks. Silence from the hub for `hub_timeout_s`, or the
  TCP connection dropping, counts as disconnected: frames are held back (the queue keeps only the newest) and
  HELLO resumes every second until the hub answers.
- ZMQ_IMMEDIATE so nothing queues for a hub that is not there; linger 0 everywhere except a short, bounded
  linger for the final BYE; optional CURVE encryption with the hub's public key and the node's certificate.

The DEALER is a plain (synchronous) zmq.Socket driven from the event loop: every send is non-blocking, and the
receive side is a reader on the socket's ZMQ_FD that drains whatever has arrived. This costs one loop wake-up per
burst of hub messages and nothing per frame sent, where zmq.asyncio would make a Future per send and per receive.
ZMQ_FD is edge-like (any operation on the socket may consume its signal), so after each send the link checks
ZMQ_EVENTS itself and drains on the next loop pass if a message is waiting.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import zmq
import zmq.asyncio
import zmq.auth
from zmq.utils.monitor import parse_monitor_message

from mocap_node.config import NodeConfig
from shared import protocol
from shared.errors import ConfigError, ProtocolError

log = logging.getLogger(__name__)

#: Linger for the BYE alone: long enough for the I/O thread to flush one small message, short enough that a
#: dead hub cannot hold up the 2 s stop.
BYE_LINGER_MS = 300
# Reconnect quickly after the hub comes back: 100 ms at first, backing off to at most 1 s.
RECONNECT_IVL_MS = 100
RECONNECT_IVL_MAX_MS = 1000
# ZMTP heartbeats notice a dead TCP peer (hub host gone without closing) well inside hub_timeout_s.
ZMTP_HEARTBEAT_IVL_MS = 1000
ZMTP_HEARTBEAT_TIMEOUT_MS = 3000
# A live connection on which HELLO goes unanswered this long (at least 3 HELLOs) is dropped and dialled again: a
# ROUTER without handover that still held our identity on an older connection when this one arrived (a hub stalled
# past the heartbeat timeout, then resumed) never reads this one, even once the old one is gone. Each redial that
# did not help doubles the wait, up to REDIAL_MAX_S (a hub that refuses this node on purpose is not dialled hard).
# A redial onto a hub that is still stalled is such a connection again once the hub resumes, so the cap is what
# a node may stay unheard after a long stall: at 60 s, 21 s after a 75 s stall ended; one TCP connect every 10 s
# to a hub that refuses the node is nothing.
REDIAL_AFTER_HELLOS = 3
REDIAL_MAX_S = 10.0
# pyzmq's constants are enums, and arithmetic on them builds a new enum member (microseconds each, at every
# frame): the link uses them as plain ints.
_EVENTS = int(zmq.EVENTS)
_POLLIN = int(zmq.POLLIN)
_POLLOUT = int(zmq.POLLOUT)
_NOBLOCK = int(zmq.NOBLOCK)
_SNDMORE_NOBLOCK = int(zmq.SNDMORE) | _NOBLOCK
#: the largest message the node takes from the hub (libzmq drops a connection that sends a larger one)
MAX_HUB_MESSAGE_BYTES = 1 << 16
#: what a hub sends a node; anything else is refused and does not count as the hub answering
_HUB_TO_NODE = (protocol.ClockPing, protocol.Config, protocol.Command)
#: Hub messages handled per reader call: a hub flooding the node must not starve the sensor's frame timers.
_DRAIN_BATCH = 64
# Rate limit of the warnings about rejected hub messages and failed handshakes.
_REJECT_WARN_INTERVAL_NS = 10_000_000_000
# CONFIG keys about the link itself, handled here and not passed on: the hub's ack of HELLO and its request for one.
_LINK_SETTINGS = frozenset({"hello_ack", "resend_hello"})
_monitor_ids = itertools.count()  # each link's monitor endpoint is its own, even if a closed link's lingers
_HANDSHAKE_FAILED = (
    zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL
    | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL
    | zmq.EVENT_HANDSHAKE_FAILED_AUTH
)


@dataclass
class LinkCounters:
    """What the node counts; the agent fills frames_read, the link the rest. Reported in HEARTBEAT and the log."""

    frames_read: int = 0
    frames_sent: int = 0
    frames_dropped: int = 0  # queue overflow, refused by the socket, or pipeline errors
    messages_rejected: int = 0  # hub messages that failed to decode or made no sense for a node
    hellos_sent: int = 0
    connects: int = 0  # times the hub went from silent to answering
    redials: int = 0  # connections dropped and dialled again because the hub did not answer on them


def load_curve_keys(server_key: Path, secret_key: Path) -> tuple[bytes, bytes, bytes]:
    """(server_public, node_public, node_secret) from zmq.auth certificate files; ConfigError if unusable."""
    try:
        server_public, _ = zmq.auth.load_certificate(server_key)
        node_public, node_secret = zmq.auth.load_certificate(secret_key)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"CURVE key files {server_key}, {secret_key}: {exc}") from None
    if node_secret is None:
        raise ConfigError(f"curve_secret_key {secret_key}: holds no secret key (give the .key_secret file)")
    if not zmq.has("curve"):
        raise ConfigError("CURVE keys given but this libzmq was built without CURVE support")
    return server_public, node_public, node_secret


class HubLink:
    """The DEALER socket to the hub with its send queue, HELLO/HEARTBEAT timers and message dispatch.

    Create it, then run `await link.run()` as a task (it runs until cancelled) and call `send_frame` from the
    sensor loop; finish with `await link.close(reason)`, which sends BYE. Times for the hub's clock sync and the
    heartbeat come from `node_clock_ns`, the clock the frames' t_capture_ns is on; timeouts use `now_ns`.
    """

    def __init__(
        self,
        config: NodeConfig,
        hello: protocol.Hello,
        *,
        context: zmq.asyncio.Context,
        counters: LinkCounters | None = None,
        on_command: Callable[[protocol.Command], None] = lambda command: None,
        on_config: Callable[[Mapping[str, Any]], None] = lambda settings: None,
        paused: Callable[[], bool] = lambda: False,
        node_clock_ns: Callable[[], int] = time.time_ns,
        now_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.config = config
        self.counters = counters or LinkCounters()
        self._hello = hello
        self._on_command = on_command
        self._on_config = on_config
        self._paused = paused
        self._node_clock_ns = node_clock_ns
        self._now_ns = now_ns
        self._queue: deque[protocol.Frame] = deque(maxlen=config.send_queue)
        self._wake_control = asyncio.Event()
        self._drain_soon: Callable[[], None] | None = None  # set while the receive side runs
        self._up = asyncio.Event()  # set while connected
        self._down = asyncio.Event()  # set while disconnected
        self._down.set()
        self._connected = False
        self._last_heard_ns: int | None = None
        self._last_reject_warn_ns: int | None = None
        self._closed = False
        self._hello_due = True
        self._resent_hello_ns: int | None = None  # the last HELLO sent on the hub's resend_hello (rate-limited)
        self._resend_requests = 0  # resend_hello requests since, answered by that HELLO or not
        self._transport_up = False  # a ZMTP connection is up (monitor events), whether or not the hub answers
        self._unanswered_since_ns: int | None = None  # when HELLO went out unanswered on it first
        self._redial_wait_ns = self._first_redial_wait_ns()
        self.sensor_id = hello.sensor_id
        try:
            protocol.encode(hello)  # a HELLO the protocol refuses would be refused forever: fail now
        except ProtocolError as exc:
            raise ConfigError(f"this node cannot introduce itself: {exc}") from None
        self.socket = self._make_socket(context)
        self._fd = cast(int, self.socket.get(zmq.FD))
        # Connection events are rare: their PAIR socket is an ordinary zmq.asyncio one.
        monitor_endpoint = f"inproc://monitor.hub-link-{next(_monitor_ids)}"
        self.socket.monitor(
            monitor_endpoint, zmq.EVENT_HANDSHAKE_SUCCEEDED | zmq.EVENT_DISCONNECTED | _HANDSHAKE_FAILED
        )
        self._monitor = context.socket(zmq.PAIR)
        self._monitor.connect(monitor_endpoint)
        self._last_handshake_warn_ns: int | None = None
        try:
            self.socket.connect(config.hub)
        except zmq.ZMQError as exc:
            self._monitor.close(linger=0)
            self.socket.close(linger=0)
            raise ConfigError(f"hub endpoint {config.hub!r}: ZeroMQ cannot connect to it ({exc})") from None

    def _make_socket(self, context: zmq.asyncio.Context) -> zmq.Socket[bytes]:
        # socket_class: a plain socket, still owned by the context (Context.destroy closes it)
        sock = cast("zmq.Socket[bytes]", context.socket(zmq.DEALER, socket_class=zmq.Socket))  # type: ignore[arg-type]
        sock.setsockopt(zmq.IDENTITY, self._hello.sensor_id.encode("utf-8"))
        sock.setsockopt(zmq.IMMEDIATE, 1)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.SNDHWM, self.config.sndhwm)
        sock.setsockopt(zmq.RCVHWM, 100)
        # A hub-to-node message is a few hundred bytes: a larger one drops the connection in libzmq, before it
        # is buffered (a 200 MB CONFIG took the node from 70 to 242 MB before decode refused it).
        sock.setsockopt(zmq.MAXMSGSIZE, MAX_HUB_MESSAGE_BYTES)
        if self.config.hub.startswith("tcp://["):  # an IPv6 address: libzmq takes one only with IPV6 on
            sock.setsockopt(zmq.IPV6, 1)
        sock.setsockopt(zmq.RECONNECT_IVL, RECONNECT_IVL_MS)
        sock.setsockopt(zmq.RECONNECT_IVL_MAX, RECONNECT_IVL_MAX_MS)
        sock.setsockopt(zmq.HEARTBEAT_IVL, ZMTP_HEARTBEAT_IVL_MS)
        sock.setsockopt(zmq.HEARTBEAT_TIMEOUT, ZMTP_HEARTBEAT_TIMEOUT_MS)
        if self.config.curve_server_key is not None and self.config.curve_secret_key is not None:
            try:
                server_public, node_public, node_secret = load_curve_keys(
                    self.config.curve_server_key, self.config.curve_secret_key
                )
            except BaseException:
                sock.close(linger=0)  # not left to the context: the link was never made
                raise
            sock.curve_serverkey = server_public
            sock.curve_publickey = node_public
            sock.curve_secretkey = node_secret
        return sock

    # --- state ----------------------------------------------------------------------------------------------
    @property
    def connected(self) -> bool:
        """True while the hub has answered within hub_timeout_s on a live connection."""
        return self._connected

    async def wait_connected(self, connected: bool = True) -> None:
        """Return once the link is (or is no longer, with connected=False) connected to the hub."""
        await (self._up if connected else self._down).wait()

    @property
    def queued(self) -> int:
        return len(self._queue)

    def update_hello(self, hello: protocol.Hello) -> None:
        """Replace what HELLO says (rate or tilt changed); it goes out at once."""
        self._hello = hello
        self._request_hello()

    def _request_hello(self) -> None:
        self._hello_due = True
        self._wake_control.set()

    def _set_connected(self, connected: bool, why: str) -> None:
        if connected == self._connected:
            return
        self._connected = connected
        if connected:
            self._unanswered_since_ns = None
            self._redial_wait_ns = self._first_redial_wait_ns()
            self.counters.connects += 1
            log.info("hub %s connected (%s)", self.config.hub, why)
            self._flush_queue()
        else:
            log.warning(
                "hub %s disconnected (%s); sending HELLO every %.1f s",
                self.config.hub,
                why,
                self.config.hello_interval_s,
            )
        self._wake_control.set()
        (self._up if connected else self._down).set()
        (self._down if connected else self._up).clear()

    # --- data path ------------------------------------------------------------------------------------------
    def send_frame(self, frame: protocol.Frame) -> None:
        """Send a frame to the hub, or queue it while the hub is away or the socket is full (high-water mark);
        never blocks. A full queue drops its oldest frame (counted): the newest frames win."""
        if self._connected and not self._queue:
            if not self._send_frame(frame):
                self._queue.append(frame)
            return
        if len(self._queue) == self._queue.maxlen:
            self.counters.frames_dropped += 1
        self._queue.append(frame)
        self._flush_queue()

    def _flush_queue(self) -> None:
        """Send queued frames, oldest first, until the queue is empty or the socket refuses one (it waits)."""
        while self._connected and self._queue:
            if not self._send_frame(self._queue[0]):
                return
            self._queue.popleft()

    def _send_frame(self, frame: protocol.Frame) -> bool:
        """Send one frame; False when the socket refuses it for now (the caller keeps it). A frame the protocol
        refuses is dropped and counted (True: it is done with)."""
        try:
            sent = self._send(frame)
        except ProtocolError as exc:  # a frame the protocol refuses: drop it, keep streaming
            self._warn_rate_limited("refused to encode frame %d: %s", frame.seq, exc)
            self.counters.frames_dropped += 1
            return True
        if sent:
            self.counters.frames_sent += 1
        return sent

    def _send(self, message: protocol.Message) -> bool:
        """Send without blocking; False when the socket refuses (no connection or high-water mark reached)."""
        if self._closed:
            return False
        try:
            kind, body = protocol.encode(message)
            # two sends with plain-int flags: what send_multipart does, without its enum arithmetic per frame
            self.socket.send(kind, _SNDMORE_NOBLOCK)
            self.socket.send(body, _NOBLOCK)
            sent = True
        except zmq.Again:
            sent = False
        # The send may have taken the FD's signal of a message that arrived meanwhile: look for one.
        if self._drain_soon is not None and self._events() & _POLLIN:
            self._drain_soon()
        return sent

    def _send_control(self, message: protocol.Message) -> bool:
        sent = self._send(message)
        if sent and isinstance(message, protocol.Hello):
            self.counters.hellos_sent += 1
        return sent

    # --- control path ---------------------------------------------------------------------------------------
    def _heartbeat(self) -> protocol.Heartbeat:
        c = self.counters
        return protocol.Heartbeat(
            sensor_id=self.sensor_id,
            t_node_ns=self._node_clock_ns(),
            frames_read=c.frames_read,
            frames_sent=c.frames_sent,
            frames_dropped=c.frames_dropped,
            paused=self._paused(),
        )

    async def _control_loop(self) -> None:
        cfg = self.config
        next_hello_ns = self._now_ns()
        next_heartbeat_ns = self._now_ns()
        while True:
            now = self._now_ns()
            silent = self._last_heard_ns is not None and now - self._last_heard_ns > cfg.hub_timeout_s * 1e9
            if self._connected and silent:
                self._set_connected(False, f"silent for {cfg.hub_timeout_s:.1f} s")
                next_hello_ns = now
            if self._hello_due or (not self._connected and now >= next_hello_ns):
                self._hello_due = False
                if not self._connected and self._transport_up:
                    if self._unanswered_since_ns is None:
                        self._unanswered_since_ns = now
                    elif now - self._unanswered_since_ns >= self._redial_wait_ns:
                        self._redial()
                self._send_control(self._hello)
                next_hello_ns = now + int(cfg.hello_interval_s * 1e9)
            if self._connected and now >= next_heartbeat_ns:
                self._send_control(self._heartbeat())
                next_heartbeat_ns = now + int(cfg.heartbeat_interval_s * 1e9)
            deadlines = [next_heartbeat_ns if self._connected else next_hello_ns]
            if self._connected and self._last_heard_ns is not None:
                deadlines.append(self._last_heard_ns + int(cfg.hub_timeout_s * 1e9) + 1)
            delay_s = max(0.0, (min(deadlines) - self._now_ns()) * 1e-9)
            self._wake_control.clear()
            try:
                async with asyncio.timeout(delay_s):
                    await self._wake_control.wait()
            except TimeoutError:
                pass

    def _first_redial_wait_ns(self) -> int:
        cfg = self.config
        return int(max(REDIAL_AFTER_HELLOS * cfg.hello_interval_s, cfg.hub_timeout_s) * 1e9)

    def _redial(self) -> None:
        """Drop the connection the hub does not answer on and dial again (REDIAL_AFTER_HELLOS)."""
        self._unanswered_since_ns = None
        self._redial_wait_ns = min(2 * self._redial_wait_ns, int(REDIAL_MAX_S * 1e9))
        self._transport_up = False
        self.counters.redials += 1
        self._warn_rate_limited(
            "hub %s does not answer HELLO on a live connection; dialling again (is another node using sensor id "
            "%r, or this node's key not the one for that id?)", self.config.hub, self.sensor_id)
        with contextlib.suppress(zmq.ZMQError):  # (already dropped by ZeroMQ: connect alone dials again)
            self.socket.disconnect(self.config.hub)
        self.socket.connect(self.config.hub)

    async def _monitor_loop(self) -> None:
        while True:
            event = parse_monitor_message(await self._monitor.recv_multipart())
            if event["event"] == zmq.EVENT_HANDSHAKE_SUCCEEDED:
                # A new connection may be a restarted hub that has never heard of us: introduce ourselves now
                # rather than waiting for the next HELLO tick.
                log.debug("connection to %s up; sending HELLO", self.config.hub)
                self._transport_up = True
                self._unanswered_since_ns = None
                self._request_hello()
            elif event["event"] == zmq.EVENT_DISCONNECTED:
                self._transport_up = False
                self._set_connected(False, "connection lost")
            elif event["event"] & _HANDSHAKE_FAILED:
                # Most often CURVE keys that do not match the hub's (or CURVE on one side only): say so, since
                # otherwise the node just looks as if the hub were absent.
                now = self._now_ns()
                if (
                    self._last_handshake_warn_ns is None
                    or now - self._last_handshake_warn_ns > _REJECT_WARN_INTERVAL_NS
                ):
                    self._last_handshake_warn_ns = now
                    log.warning(
                        "handshake with %s failed (%s): check the CURVE keys on both sides",
                        self.config.hub,
                        zmq.Event(event["event"]).name,
                    )

    def _warn_rate_limited(self, message: str, *args: object) -> None:
        now = self._now_ns()
        if self._last_reject_warn_ns is None or now - self._last_reject_warn_ns > _REJECT_WARN_INTERVAL_NS:
            self._last_reject_warn_ns = now
            log.warning(message, *args)

    def _reject(self, exc: Exception) -> None:
        self.counters.messages_rejected += 1
        count = self.counters.messages_rejected
        self._warn_rate_limited("rejected a message from the hub (%d so far): %s", count, exc)

    async def _receive_loop(self) -> None:
        """Own the socket's reader: drain arrived messages whenever ZMQ_FD signals, until cancelled."""
        loop = asyncio.get_running_loop()
        fd = self._fd
        failed: asyncio.Future[None] = loop.create_future()
        scheduled = False

        def drain() -> None:
            nonlocal scheduled
            scheduled = False
            try:
                self._drain()
            except Exception as exc:  # a bug (bad input is rejected and counted): end the link's tasks
                loop.remove_reader(fd)
                if not failed.done():
                    failed.set_exception(exc)

        def drain_soon() -> None:
            nonlocal scheduled
            if not scheduled:
                scheduled = True
                loop.call_soon(drain)

        loop.add_reader(fd, drain)
        self._drain_soon = drain_soon
        try:
            drain()  # anything that arrived before the reader was there
            await failed
        finally:
            self._drain_soon = None
            loop.remove_reader(fd)

    def _events(self) -> int:
        return cast(int, self.socket.get(_EVENTS))

    def _drain(self) -> None:
        # Reading ZMQ_EVENTS also clears ZMQ_FD's signal, so the reader is not called again for nothing.
        if self._queue and self._connected and self._events() & _POLLOUT:
            self._flush_queue()  # frames held back by a full socket, which has room again
        for _ in range(_DRAIN_BATCH):
            if self._closed or not self._events() & _POLLIN:
                return
            try:
                frames = self.socket.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                return
            t_node_recv_ns = self._node_clock_ns()
            try:
                message = protocol.decode(frames)
            except ProtocolError as exc:
                self._reject(exc)
                continue
            if not isinstance(message, _HUB_TO_NODE):  # (refused: no answer from a hub, so the link stays as it is)
                self._reject(ProtocolError(f"{type(message).__name__} is not a hub-to-node message", "direction"))
                continue
            self._last_heard_ns = self._now_ns()
            self._set_connected(True, f"hub answered with {type(message).__name__}")
            self._dispatch(message, t_node_recv_ns)
        if self._drain_soon is not None:  # more may be waiting: after the sensor's timers have had their turn
            self._drain_soon()

    def _dispatch(self, message: protocol.Message, t_node_recv_ns: int) -> None:
        if isinstance(message, protocol.ClockPing):
            self._send_control(
                protocol.ClockPong(
                    sensor_id=self.sensor_id,
                    ping_id=message.ping_id,
                    t_hub_send_ns=message.t_hub_send_ns,
                    t_node_recv_ns=t_node_recv_ns,
                    t_node_send_ns=self._node_clock_ns(),
                )
            )
        elif isinstance(message, protocol.Config):
            others = {k: v for k, v in message.settings.items() if k not in _LINK_SETTINGS}
            if others:
                self._on_config(others)
            if message.settings.get("resend_hello"):
                self._resend_hello()
        elif isinstance(message, protocol.Command):
            self._on_command(message)

    def _resend_hello(self) -> None:
        """The hub asks for HELLO again (it restarted): at most one HELLO and one log line a hello interval,
        however often it asks (a flood of requests once sent 15,000 HELLOs in 5 s and filled the send queue)."""
        self._resend_requests += 1
        now = self._now_ns()
        if self._resent_hello_ns is not None and now - self._resent_hello_ns < self.config.hello_interval_s * 1e9:
            return
        more = f" ({self._resend_requests} requests since the last)" if self._resend_requests > 1 else ""
        log.info("hub asked for HELLO again (it restarted)%s", more)
        self._resent_hello_ns, self._resend_requests = now, 0
        self._send_control(self._hello)

    # --- lifecycle ------------------------------------------------------------------------------------------
    async def run(self) -> None:
        """Run the link's tasks until cancelled."""
        async with asyncio.TaskGroup() as tasks:
            tasks.create_task(self._receive_loop(), name="hub-receive")
            tasks.create_task(self._control_loop(), name="hub-control")
            tasks.create_task(self._monitor_loop(), name="hub-monitor")

    async def close(self, reason: str = "stop") -> bool:
        """Send BYE (if a connection exists) and close the socket. Returns whether BYE was handed to ZeroMQ.

        Call it after `run` has been cancelled.
        """
        if self._closed:
            return False
        bye_sent = self._send(protocol.Bye(sensor_id=self.sensor_id, reason=reason))
        self._closed = True
        self.socket.disable_monitor()
        self._monitor.close(linger=0)
        self.socket.close(linger=BYE_LINGER_MS if bye_sent else 0)
        return bye_sent
