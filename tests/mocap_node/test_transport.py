"""The node's DEALER link against a real ROUTER on loopback: HELLO until acked, heartbeats, clock pongs, commands,
resend_hello, disconnect detection, the latest-wins queue, BYE and CURVE. Waits are message waits under timeouts."""

from __future__ import annotations

import asyncio
import contextlib
import select
from collections.abc import AsyncIterator
from pathlib import Path
from typing import cast

import pytest
import zmq
import zmq.asyncio
import zmq.auth
from zmq.utils.monitor import parse_monitor_message

from mocap_node.config import NodeConfig
from mocap_node.transport import MAX_HUB_MESSAGE_BYTES, HubLink, LinkCounters
from shared import protocol
from shared.errors import ConfigError

WAIT_S = 5.0
HELLO = protocol.Hello(
    node_id="host-a", sensor_id="kin-1", sensor_model="simulated", topology="kinect_v1", software_version="t"
)


def frame(seq: int) -> protocol.Frame:
    return protocol.Frame(sensor_id="kin-1", seq=seq, t_capture_ns=1_000_000_000 + seq)


def fast_config(endpoint: str, **changes: object) -> NodeConfig:
    return NodeConfig(
        hub=endpoint, hello_interval_s=0.2, heartbeat_interval_s=0.2, hub_timeout_s=0.8
    ).replace(**changes)


class Hub:
    """The test's hub: a ROUTER bound to a random port."""

    def __init__(self, context: zmq.asyncio.Context, port: int | None = None, **sockopts: object) -> None:
        self.socket = context.socket(zmq.ROUTER)
        self.socket.linger = 0
        for name, value in sockopts.items():
            setattr(self.socket, name, value)
        if port is None:
            self.port = self.socket.bind_to_random_port("tcp://127.0.0.1")
        else:
            self.port = port
            self.socket.bind(f"tcp://127.0.0.1:{port}")
        self.endpoint = f"tcp://127.0.0.1:{self.port}"

    async def recv(self, timeout_s: float = WAIT_S) -> tuple[bytes, protocol.Message]:
        async with asyncio.timeout(timeout_s):
            identity, *frames = await self.socket.recv_multipart()
        return identity, protocol.decode(frames)

    async def expect(self, kind: type, timeout_s: float = WAIT_S) -> tuple[bytes, protocol.Message]:
        """The next message of this kind, skipping others, within timeout_s overall."""
        async with asyncio.timeout(timeout_s):
            while True:
                identity, message = await self.recv(timeout_s)
                if isinstance(message, kind):
                    return identity, message

    async def send(self, identity: bytes, message: protocol.Message) -> None:
        await self.socket.send_multipart([identity, *protocol.encode(message)])

    def close(self) -> None:
        self.socket.close(linger=0)


@pytest.fixture
async def context() -> AsyncIterator[zmq.asyncio.Context]:
    ctx = zmq.asyncio.Context()
    yield ctx
    ctx.destroy(linger=0)


@contextlib.asynccontextmanager
async def running(link: HubLink) -> AsyncIterator[HubLink]:
    task = asyncio.create_task(link.run())
    try:
        yield link
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        await link.close()


async def connected(link: HubLink, state: bool = True, timeout_s: float = WAIT_S) -> None:
    async with asyncio.timeout(timeout_s):
        await link.wait_connected(state)


async def test_hello_repeats_until_acked_then_frames_and_heartbeats_flow(
    context: zmq.asyncio.Context,
) -> None:
    hub = Hub(context)
    link = HubLink(fast_config(hub.endpoint), HELLO, context=context)
    async with running(link):
        identity, first = await hub.expect(protocol.Hello)
        assert identity == b"kin-1" and first == HELLO
        _, again = await hub.expect(protocol.Hello)  # no answer yet: HELLO again after hello_interval_s
        assert again == HELLO
        link.send_frame(frame(0))  # not acked: held back, not sent
        assert not link.connected
        await hub.send(identity, protocol.Config(settings={}))  # CONFIG acks HELLO
        _, sent = await hub.expect(protocol.Frame)
        assert isinstance(sent, protocol.Frame) and sent.seq == 0
        assert link.connected
        _, beat = await hub.expect(protocol.Heartbeat)
        assert isinstance(beat, protocol.Heartbeat) and beat.sensor_id == "kin-1" and beat.frames_sent == 1
    hub.close()


async def test_clock_ping_is_answered_with_pong(context: zmq.asyncio.Context) -> None:
    hub = Hub(context)
    clock = iter(range(5_000, 10**9, 1_000))
    link = HubLink(fast_config(hub.endpoint), HELLO, context=context, node_clock_ns=lambda: next(clock))
    async with running(link):
        identity, _ = await hub.expect(protocol.Hello)
        await hub.send(identity, protocol.ClockPing(ping_id=42, t_hub_send_ns=123_456))
        _, pong = await hub.expect(protocol.ClockPong)
        assert isinstance(pong, protocol.ClockPong)
        assert (pong.ping_id, pong.t_hub_send_ns, pong.sensor_id) == (42, 123_456, "kin-1")
        assert 5_000 <= pong.t_node_recv_ns < pong.t_node_send_ns
    hub.close()


async def test_commands_and_settings_reach_the_callbacks(context: zmq.asyncio.Context) -> None:
    hub = Hub(context)
    commands: list[protocol.Command] = []
    settings: list[dict[str, object]] = []
    link = HubLink(
        fast_config(hub.endpoint),
        HELLO,
        context=context,
        on_command=commands.append,
        on_config=lambda s: settings.append(dict(s)),
    )
    async with running(link):
        identity, _ = await hub.expect(protocol.Hello)
        await hub.send(identity, protocol.Config(settings={}))
        await hub.expect(protocol.Heartbeat)  # connected: periodic HELLOs have stopped
        await hub.send(identity, protocol.Command(protocol.CommandName.SET_RATE, 15.0))
        await hub.send(identity, protocol.Config(settings={"rate_hz": 10.0, "resend_hello": True}))
        _, hello = await hub.expect(protocol.Hello)  # resend_hello: the hub restarted and wants HELLO again
        assert hello == HELLO  # sent after both callbacks ran
    assert commands == [protocol.Command(protocol.CommandName.SET_RATE, 15.0)]
    assert settings == [{"rate_hz": 10.0}]  # resend_hello is the link's business, not the agent's
    hub.close()


async def test_bad_messages_from_the_hub_are_counted_not_fatal(context: zmq.asyncio.Context) -> None:
    hub = Hub(context)
    link = HubLink(fast_config(hub.endpoint), HELLO, context=context)
    async with running(link):
        identity, _ = await hub.expect(protocol.Hello)
        await hub.socket.send_multipart([identity, b"FRAME", b"\xc1 not msgpack"])
        await hub.socket.send_multipart([identity, b"NO_SUCH_TYPE", b""])
        await hub.send(identity, protocol.ClockPing(ping_id=1, t_hub_send_ns=1))
        await hub.expect(protocol.ClockPong)  # still answering; the two before the ping were counted
        assert link.counters.messages_rejected == 2
    hub.close()


async def test_newest_frames_win_while_the_hub_is_away(context: zmq.asyncio.Context) -> None:
    hub = Hub(context)
    counters = LinkCounters()
    link = HubLink(fast_config(hub.endpoint, send_queue=4), HELLO, context=context, counters=counters)
    async with running(link):
        identity, _ = await hub.expect(protocol.Hello)
        for seq in range(10):  # never blocks, whatever the hub does
            link.send_frame(frame(seq))
        assert counters.frames_dropped == 6 and link.queued == 4
        await hub.send(identity, protocol.Config(settings={}))
        received = []
        for _ in range(4):
            _, message = await hub.expect(protocol.Frame)
            assert isinstance(message, protocol.Frame)
            received.append(message.seq)
        assert received == [6, 7, 8, 9]
        async with asyncio.timeout(WAIT_S):
            beat = protocol.Heartbeat(sensor_id="", t_node_ns=0)
            while beat.frames_sent < 4:
                _, beat = await hub.expect(protocol.Heartbeat)  # type: ignore[assignment]
        assert (beat.frames_sent, beat.frames_dropped) == (4, 6)
    hub.close()


async def test_while_connected_a_frame_goes_to_the_socket_at_once(context: zmq.asyncio.Context) -> None:
    hub = Hub(context)
    counters = LinkCounters()
    link = HubLink(fast_config(hub.endpoint), HELLO, context=context, counters=counters)
    async with running(link):
        identity, _ = await hub.expect(protocol.Hello)
        await hub.send(identity, protocol.Config(settings={}))
        await connected(link)
        link.send_frame(frame(1))  # from the caller's own step: no task to wake, nothing queued
        assert (counters.frames_sent, link.queued) == (1, 0)
        _, sent = await hub.expect(protocol.Frame)
        assert isinstance(sent, protocol.Frame) and sent.seq == 1
    hub.close()


async def test_newest_frames_win_while_the_hub_does_not_keep_up(context: zmq.asyncio.Context) -> None:
    """Connected, but the hub stops reading: once ZeroMQ's pipe and the TCP buffers are full the socket refuses
    frames, and the link keeps the newest in its queue (dropping the oldest, counted) instead of dropping the
    frame at hand, so when the hub reads again the last frame it gets is the last one sent."""
    hub = Hub(context, rcvhwm=1, rcvbuf=4096)
    counters = LinkCounters()
    link = HubLink(fast_config(hub.endpoint, send_queue=4, sndhwm=1, hub_timeout_s=120.0), HELLO,
                   context=context, counters=counters)  # fmt: skip
    async with running(link):
        identity, _ = await hub.expect(protocol.Hello)
        await hub.send(identity, protocol.Config(settings={}))
        await connected(link)
        seq = 0
        async with asyncio.timeout(4 * WAIT_S):  # a loaded machine takes a while to fill the kernel's buffers
            while link.queued == 0:  # the hub does not read: fill the pipe and the buffers
                for _ in range(500):
                    seq += 1
                    link.send_frame(frame(seq))
                await asyncio.sleep(0)  # let the link's reader see its socket (no time passes on purpose)
        last = seq + 20
        while seq < last:
            seq += 1
            link.send_frame(frame(seq))
        assert link.queued <= 4  # (the socket may have found room again meanwhile)
        received = -1
        async with asyncio.timeout(4 * WAIT_S):
            while received != last:
                _, message = await hub.expect(protocol.Frame)
                assert isinstance(message, protocol.Frame)
                received = message.seq
        assert link.queued == 0
        assert counters.frames_sent + counters.frames_dropped == last  # every frame sent or counted as dropped
    hub.close()


async def test_a_ping_whose_signal_a_send_took_is_still_answered(context: zmq.asyncio.Context) -> None:
    """ZMQ_FD is edge-like: a send that runs just after a message arrived takes the FD's signal of it, and the
    loop's reader would not hear of the message until some later signal. The link looks after every send."""
    hub = Hub(context)
    # Nothing else may signal the FD meanwhile: no heartbeat due, and a high-water mark so high that the I/O
    # thread's acknowledgements of sent messages (every sndhwm / 2) do not come within the test.
    quiet = fast_config(hub.endpoint, heartbeat_interval_s=60.0, hub_timeout_s=120.0, sndhwm=1000)
    link = HubLink(quiet, HELLO, context=context)
    async with running(link):
        identity, _ = await hub.expect(protocol.Hello)
        await hub.send(identity, protocol.Config(settings={}))
        await connected(link)
        await hub.expect(protocol.Heartbeat)  # the first heartbeat; the next is a minute away
        fd = cast(int, link.socket.get(zmq.FD))
        for ping_id in range(5):
            await hub.send(identity, protocol.ClockPing(ping_id=ping_id, t_hub_send_ns=1))
            # Hold the loop until the ping has reached the node's socket, then send before the reader runs.
            readable, _, _ = select.select([fd], [], [], WAIT_S)
            assert readable
            link.send_frame(frame(ping_id))
            _, pong = await hub.expect(protocol.ClockPong)
            assert isinstance(pong, protocol.ClockPong) and pong.ping_id == ping_id
    hub.close()


async def test_a_frame_the_protocol_refuses_is_dropped_and_streaming_goes_on(
    context: zmq.asyncio.Context,
) -> None:
    hub = Hub(context)
    counters = LinkCounters()
    link = HubLink(fast_config(hub.endpoint), HELLO, context=context, counters=counters)
    async with running(link):
        identity, _ = await hub.expect(protocol.Hello)
        await hub.send(identity, protocol.Config(settings={}))
        await connected(link)
        link.send_frame(protocol.Frame(sensor_id="kin-1", seq=-1, t_capture_ns=5))  # seq must be >= 0
        link.send_frame(frame(1))
        _, sent = await hub.expect(protocol.Frame)
        assert isinstance(sent, protocol.Frame) and sent.seq == 1
        assert (counters.frames_sent, counters.frames_dropped) == (1, 1)
    hub.close()


async def test_silent_hub_counts_as_disconnected_and_hello_resumes(context: zmq.asyncio.Context) -> None:
    hub = Hub(context)
    link = HubLink(fast_config(hub.endpoint), HELLO, context=context)
    async with running(link):
        identity, _ = await hub.expect(protocol.Hello)
        await hub.send(identity, protocol.Config(settings={}))
        await hub.expect(protocol.Heartbeat)
        assert link.connected
        # The hub now says nothing: after hub_timeout_s (0.8 s) the node gives up on it and says HELLO again.
        await hub.expect(protocol.Hello, timeout_s=3.0)
        assert not link.connected
        await hub.send(identity, protocol.Config(settings={}))
        await connected(link)
    hub.close()


async def test_hub_restart_on_the_same_port_reconnects(context: zmq.asyncio.Context) -> None:
    # The first hub has a context of its own: terminating it releases the port at once, for the second hub.
    first_context = zmq.asyncio.Context()
    hub = Hub(first_context)
    link = HubLink(fast_config(hub.endpoint, hub_timeout_s=30.0), HELLO, context=context)
    async with running(link):
        identity, _ = await hub.expect(protocol.Hello)
        await hub.send(identity, protocol.Config(settings={}))
        await connected(link)
        port = hub.port
        hub.close()
        first_context.term()
        await connected(link, False)  # the TCP connection dropped: no need to wait 30 s
        hub = Hub(context, port=port)
        await hub.expect(protocol.Hello)  # introduced itself to the new hub at once
        await hub.send(identity, protocol.Config(settings={}))
        link.send_frame(frame(99))
        _, sent = await hub.expect(protocol.Frame)
        assert isinstance(sent, protocol.Frame) and sent.seq == 99
    hub.close()


async def test_a_connection_the_hub_never_reads_is_dropped_and_dialled_again(context: zmq.asyncio.Context) -> None:
    # How a hub that stalled past the heartbeat timeout locked a node out: the node's new connection reached the
    # ROUTER while an older one still held its identity, and a ROUTER without handover never reads such a
    # connection, even after the older one has gone. Here the older connection is a ghost DEALER with the id.
    hub = Hub(context)
    handshakes = hub.socket.get_monitor_socket(zmq.EVENT_HANDSHAKE_SUCCEEDED)
    ghost = context.socket(zmq.DEALER)
    ghost.linger = 0
    ghost.setsockopt(zmq.IDENTITY, HELLO.sensor_id.encode())
    ghost.connect(hub.endpoint)
    await ghost.send_multipart(protocol.encode(HELLO))
    identity, _ = await hub.expect(protocol.Hello)  # the ROUTER knows the id now, on the ghost's connection
    counters = LinkCounters()
    link = HubLink(fast_config(hub.endpoint), HELLO, context=context, counters=counters)
    async with running(link):
        async with asyncio.timeout(WAIT_S):
            for _ in range(2):  # the ghost's connection and the link's, which the ROUTER leaves unread
                parse_monitor_message(await handshakes.recv_multipart())
        ghost.close(linger=0)  # the id is free again, but the link's connection stays unread
        await hub.expect(protocol.Hello)  # heard only on a new connection
        assert counters.redials >= 1
        await hub.send(identity, protocol.Config(settings={}))
        await connected(link)
    hub.socket.disable_monitor()
    handshakes.close(linger=0)
    hub.close()


async def test_close_sends_bye(context: zmq.asyncio.Context) -> None:
    hub = Hub(context)
    link = HubLink(fast_config(hub.endpoint), HELLO, context=context)
    task = asyncio.create_task(link.run())
    identity, _ = await hub.expect(protocol.Hello)
    await hub.send(identity, protocol.Config(settings={}))
    await connected(link)
    task.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await task
    assert await link.close("test over")
    _, bye = await hub.expect(protocol.Bye)
    assert bye == protocol.Bye(sensor_id="kin-1", reason="test over")
    hub.close()


async def test_curve_encrypted_link(context: zmq.asyncio.Context, tmp_path: Path) -> None:
    if not zmq.has("curve"):
        pytest.skip("libzmq without CURVE")
    hub_public, hub_secret = zmq.auth.create_certificates(tmp_path, "hub")
    _, node_secret = zmq.auth.create_certificates(tmp_path, "node")
    server_public, server_secret = zmq.auth.load_certificate(hub_secret)
    hub = Hub(context, curve_server=True, curve_publickey=server_public, curve_secretkey=server_secret)
    config = fast_config(hub.endpoint, curve_server_key=Path(hub_public), curve_secret_key=Path(node_secret))
    link = HubLink(config, HELLO, context=context)
    async with running(link):
        identity, hello = await hub.expect(protocol.Hello)
        assert hello == HELLO and identity == b"kin-1"
    hub.close()


async def test_curve_with_the_wrong_hub_key_gets_nowhere(
    context: zmq.asyncio.Context, tmp_path: Path
) -> None:
    if not zmq.has("curve"):
        pytest.skip("libzmq without CURVE")
    _, hub_secret = zmq.auth.create_certificates(tmp_path, "hub")
    impostor_public, _ = zmq.auth.create_certificates(tmp_path, "impostor")
    _, node_secret = zmq.auth.create_certificates(tmp_path, "node")
    server_public, server_secret = zmq.auth.load_certificate(hub_secret)
    hub = Hub(context, curve_server=True, curve_publickey=server_public, curve_secretkey=server_secret)
    config = fast_config(
        hub.endpoint, curve_server_key=Path(impostor_public), curve_secret_key=Path(node_secret)
    )
    link = HubLink(config, HELLO, context=context)
    async with running(link):
        with pytest.raises(TimeoutError):
            await hub.expect(protocol.Hello, timeout_s=1.0)  # the handshake fails: nothing gets through
        assert not link.connected
    hub.close()


async def test_a_hello_the_protocol_refuses_fails_at_once(context: zmq.asyncio.Context) -> None:
    bad = protocol.Hello(
        node_id="n", sensor_id="x" * 200, sensor_model="simulated", topology="kinect_v1", software_version="t"
    )
    with pytest.raises(ConfigError, match="cannot introduce itself"):
        HubLink(fast_config("tcp://127.0.0.1:1"), bad, context=context)


async def test_an_endpoint_zeromq_cannot_connect_to_is_a_config_error(context: zmq.asyncio.Context) -> None:
    with pytest.raises(ConfigError, match=r"hub endpoint 'tcp://127\.0\.0\.1'"):
        HubLink(fast_config("tcp://127.0.0.1"), HELLO, context=context)


async def test_a_flood_of_resend_hello_gets_one_hello_an_interval(context: zmq.asyncio.Context) -> None:
    # (each request once got its HELLO and its log line: 100k requests sent 15,000 HELLOs in 5 s)
    hub = Hub(context)
    # (2 s: every request within one interval; and a first HELLO sent before the TCP connection is up is lost,
    # the next one comes an interval later)
    link = HubLink(fast_config(hub.endpoint, hello_interval_s=2.0), HELLO, context=context)
    async with running(link):
        identity, _ = await hub.expect(protocol.Hello)
        await hub.send(identity, protocol.Config(settings={}))
        await hub.expect(protocol.Heartbeat)  # connected: periodic HELLOs have stopped
        for _ in range(50):  # (within the node's RCVHWM of 100: a ROUTER drops what a full pipe cannot take)
            await hub.send(identity, protocol.Config(settings={"resend_hello": True}))
        await hub.send(identity, protocol.ClockPing(ping_id=7, t_hub_send_ns=1))
        hellos = 0
        async with asyncio.timeout(WAIT_S):
            while True:  # everything the node sent up to its answer to the ping, which it read after the 50
                _, message = await hub.recv()
                hellos += isinstance(message, protocol.Hello)
                if isinstance(message, protocol.ClockPong):
                    break
        assert hellos == 1
    hub.close()


async def test_a_message_of_the_wrong_direction_is_no_answer_from_the_hub(context: zmq.asyncio.Context) -> None:
    hub = Hub(context)
    link = HubLink(fast_config(hub.endpoint), HELLO, context=context)
    assert link.socket.getsockopt(zmq.MAXMSGSIZE) == MAX_HUB_MESSAGE_BYTES  # (a 200 MB CONFIG was buffered whole)
    async with running(link):
        identity, _ = await hub.expect(protocol.Hello)
        await hub.send(identity, protocol.Heartbeat("kin-1", 0, 0, 0, 0))  # node-to-hub: refused, no ack
        async with asyncio.timeout(WAIT_S):
            while link.counters.messages_rejected == 0:  # the node introduces itself on, every hello interval
                await hub.expect(protocol.Hello)
        _, again = await hub.expect(protocol.Hello)  # and goes on after the refusal: not connected
        assert again == HELLO and not link.connected and link.counters.messages_rejected == 1
    hub.close()
