"""`mocap-hub`: serve the hub, replay a recording through the engine offline, export a recording.

    mocap-hub serve --config hub.toml            # flags > MOCAP_HUB_* environment > TOML > defaults
    mocap-hub fuse REC.mcap --merge-mode table --out REC2.mcap
    mocap-hub export REC.mcap --jsonl frames.jsonl

More subcommands plug in without editing this file: a module in the `mocap_hub.commands` package that defines
`register(subcommands)` (an argparse sub-parsers object) and sets `run=callable(args) -> int` on its parser with
`set_defaults` is picked up automatically (eval, keys and demo live there).

Logging is configured here, to stderr (journald collects it under systemd).
"""

from __future__ import annotations

import contextlib
import os

# The hub's matrices are tiny (3x3 solves, 4x4 poses, a few hundred joints): a BLAS that starts threads for them
# only competes with the event loop for the cores (small solves ran 10-25x slower on a loaded 2-core machine).
# Set before numpy is first imported (the subcommands import it); an explicit setting in the environment wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import asyncio
import importlib
import json
import logging
import pkgutil
import socket
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mocap_hub import __version__
from mocap_hub.config import CALIBRATION_METHODS, FIELDS, MERGE_MODES, HubConfig, load_config
from shared.errors import ConfigError, MocapError

log = logging.getLogger("mocap_hub")

READY_PREFIX = "mocap-hub listening"
#: unsent bytes the kernel holds for one HTTP/WebSocket connection (TCP_NOTSENT_LOWAT; see listening_socket)
NOTSENT_LOWAT_BYTES = 32 * 1024


def configure_logging(level: str = "info") -> None:
    logging.basicConfig(stream=sys.stderr, level=level.upper(),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", force=True)


def _add_engine_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("fusion settings")
    group.add_argument("--output-rate", dest="output_rate_hz", type=float, metavar="HZ",
                       help="fused output rate (default 30)")
    group.add_argument("--deadline", dest="deadline_s", type=float, metavar="S",
                       help="alignment deadline in seconds (default: one output period)")
    group.add_argument("--merge-mode", choices=MERGE_MODES, help="per-joint merge (default weighted)")
    group.add_argument("--calibration-method", choices=CALIBRATION_METHODS, help="run-time calibration (default robust)")
    group.add_argument("--calibration-path", metavar="FILE", help="load/save calibration here")
    group.add_argument("--smoothing", action=argparse.BooleanOptionalAction, default=None,
                       help="One Euro smoothing of the fused joints (default off)")
    group.add_argument("--flip-repair", action=argparse.BooleanOptionalAction, default=None,
                       help="repair left/right flips of back-facing sensors (default on)")
    group.add_argument("--ray-bias", dest="ray_bias_mm", type=float, metavar="MM",
                       help="move every sensor's joints back this far along its viewing ray, 0-200 (default 20)")
    group.add_argument("--potential-references", metavar="IDS",
                       help="comma-separated sensor ids allowed as calibration reference (default: all)")


def _add_serve(subcommands: Any) -> None:
    parser = subcommands.add_parser(
        "serve", help="run the hub: ZeroMQ ingest, REST API, WebSocket stream, viewer",
        description="Run the hub. Every setting can also come from MOCAP_HUB_<SETTING> (e.g. MOCAP_HUB_HTTP_PORT) "
                    "or a TOML file; a flag wins over the environment, which wins over the file.")
    parser.add_argument("--config", metavar="TOML", help="settings file (also MOCAP_HUB_CONFIG)")
    parser.add_argument("--zmq-endpoint", metavar="URL", help="ROUTER endpoint for nodes (default tcp://127.0.0.1:7600; port 0 = any free)")
    parser.add_argument("--http-host", metavar="HOST", help="HTTP bind address (default 127.0.0.1)")
    parser.add_argument("--http-port", type=int, metavar="PORT", help="HTTP port (default 8600; 0 = any free)")
    parser.add_argument("--recordings-dir", metavar="DIR", help="where recordings go (default ./recordings)")
    parser.add_argument("--record-on-start", action=argparse.BooleanOptionalAction, default=None,
                        help="start recording at once (default off)")
    parser.add_argument("--lost-after", dest="lost_after_s", type=float, metavar="S",
                        help="mark a silent sensor lost after this long (default 1.0)")
    parser.add_argument("--max-request-bytes", type=int, metavar="N", help="largest HTTP request body (default 1 MiB)")
    security = parser.add_argument_group("security (docs/security.md; the token only from the file or MOCAP_HUB_TOKEN)")
    security.add_argument("--keys-dir", metavar="DIR",
                          help="CURVE keys from `mocap-hub keys`: only authorised nodes connect (default: none, "
                               "unauthenticated, warned)")
    security.add_argument("--protect-reads", action=argparse.BooleanOptionalAction, default=None,
                          help="require the token for reads and the WebSocket too (default off: only state changes)")
    security.add_argument("--cors-origins", metavar="ORIGINS",
                          help="comma-separated origins allowed by CORS (default none: CORS off)")
    parser.add_argument("--ports-file", metavar="FILE",
                        help=f'write {{"http": url, "zmq": endpoint, "pid": n}} here once listening (a line "{READY_PREFIX} ..." also goes to stdout)')
    parser.add_argument("--log-level", choices=("debug", "info", "warning", "error"), help="default info")
    outputs = parser.add_argument_group("outputs")
    outputs.add_argument("--vmc", dest="vmc_enabled", action=argparse.BooleanOptionalAction, default=None,
                         help="send the fused pose as VMC over OSC/UDP (default off)")
    outputs.add_argument("--vmc-host", metavar="HOST", help="VMC receiver host (default 127.0.0.1)")
    outputs.add_argument("--vmc-port", type=int, metavar="PORT", help="VMC receiver port (default 39539)")
    _add_engine_options(parser)
    parser.set_defaults(run=_serve)


def _flags(args: argparse.Namespace) -> dict[str, object]:
    return {name: getattr(args, name) for name in FIELDS if getattr(args, name, None) is not None}


def listening_socket(host: str, port: int, send_buffer_bytes: int | None = None) -> socket.socket:
    """The HTTP/WebSocket listening socket (port 0: the system picks one), set up as `serve` uses it.

    send_buffer_bytes: SO_SNDBUF, which accepted connections inherit (None: the system's default).
    """
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    # IPPROTO_TCP named, not 0: asyncio turns Nagle's algorithm off (TCP_NODELAY) only on sockets whose proto says
    # TCP, and an accepted socket takes the listener's. With proto 0 every WebSocket client's tick waited, now and
    # then, for the ACK of the one before (6-10 ms on loopback, about 1 message in 50).
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    # At most NOTSENT_LOWAT_BYTES unsent in the kernel per connection (accepted sockets inherit it): beyond that a
    # connection is not writable, its bytes wait in asyncio's buffer, and the skeleton stream skips ticks for it
    # (mocap_hub.ws). Without it the kernel's send buffer (autotuned to 4 MiB) took a stalled client's backlog,
    # which then got a minute of stale ticks instead of the newest.
    if hasattr(socket, "TCP_NOTSENT_LOWAT"):  # (Linux, macOS)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NOTSENT_LOWAT, NOTSENT_LOWAT_BYTES)
    if send_buffer_bytes is not None:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, send_buffer_bytes)
    try:
        sock.bind((host, port))
    except OSError:
        sock.close()
        raise
    sock.listen(1024)
    sock.set_inheritable(True)
    return sock


def _write_ports_file(path: str, info: dict[str, Any]) -> None:
    target = Path(path)
    tmp = target.with_name(target.name + ".tmp")
    tmp.write_text(json.dumps(info))
    os.replace(tmp, target)  # atomic: a reader never sees half a file


async def _serve_async(config: HubConfig) -> int:
    import uvicorn

    from mocap_hub.api import create_app

    try:
        sock = listening_socket(config.http_host, config.http_port)
    except OSError as exc:  # (a name that does not resolve, the port in use, not an address of this host)
        raise ConfigError(f"http_host/http_port {config.http_host}:{config.http_port}: cannot listen: {exc}") from None
    host, port = sock.getsockname()[:2]
    http_url = f"http://[{host}]:{port}" if ":" in host else f"http://{host}:{port}"

    def announce(hub: Any) -> None:
        info = {"http": http_url, "zmq": hub.ingest.endpoint, "pid": os.getpid()}
        if config.ports_file:
            _write_ports_file(config.ports_file, info)
        print(f"{READY_PREFIX} http={info['http']} zmq={info['zmq']}", flush=True)

    app = create_app(config, on_started=announce)
    server = uvicorn.Server(uvicorn.Config(app, log_config=None, access_log=False, lifespan="on",
                                           log_level=config.log_level, ws_max_size=config.max_request_bytes,
                                           ws_per_message_deflate=config.ws_compression))
    failures: list[BaseException] = []

    def failed(exc: BaseException) -> None:  # ingest or ticks died: exit non-zero, for systemd to restart the hub
        failures.append(exc)
        server.should_exit = True

    app.state.hub.on_failure.append(failed)
    try:
        await server.serve(sockets=[sock])
    finally:
        sock.close()
    if failures:
        log.critical("mocap-hub stopped: its tasks failed (%r)", failures[0])
        return 1
    return 0


def _preflight(config: HubConfig) -> None:
    """What would otherwise fail inside the server's start-up, with a traceback, as the reason (ConfigError): the
    ZeroMQ endpoint (bound once here and released), the VMC host, the ports file's folder, the recordings folder."""
    import zmq

    # A context of its own, terminated: term() waits until the listener is closed (closed alone, libzmq lets it
    # go later, and the hub's own bind just after failed "address in use" now and then: 18 times in 300)
    ctx = zmq.Context()
    probe: zmq.Socket[bytes] = ctx.socket(zmq.ROUTER)
    try:
        probe.bind(config.zmq_endpoint)
    except zmq.ZMQError as exc:
        raise ConfigError(f"zmq_endpoint {config.zmq_endpoint}: cannot bind: {exc.strerror}") from None
    finally:
        probe.close(linger=0)
        ctx.term()
    if config.vmc_enabled:
        try:
            socket.getaddrinfo(config.vmc_host, config.vmc_port, type=socket.SOCK_DGRAM)
        except OSError as exc:
            raise ConfigError(f"vmc_host {config.vmc_host!r}: {exc}") from None
    if config.ports_file and not Path(config.ports_file).resolve().parent.is_dir():
        raise ConfigError(f"ports_file {config.ports_file}: its folder does not exist")
    recordings = Path(config.recordings_dir)
    if recordings.exists() and not recordings.is_dir():
        raise ConfigError(f"recordings_dir {config.recordings_dir}: exists and is not a folder")


def _serve(args: argparse.Namespace) -> int:
    config = load_config(_flags(args), args.config)
    _preflight(config)
    configure_logging(config.log_level)
    if config.log_level.lower() != "debug":  # uvicorn logs every WebSocket open and close at INFO, as "error"
        logging.getLogger("uvicorn.error").setLevel(logging.WARNING)
    log.info("mocap-hub %s: zmq %s, http %s:%d, %g Hz", __version__, config.zmq_endpoint, config.http_host,
             config.http_port, config.output_rate_hz)
    return asyncio.run(_serve_async(config))


def _add_fuse(subcommands: Any) -> None:
    parser = subcommands.add_parser(
        "fuse", help="replay a recording's raw packets through the fusion engine offline",
        description="Replay the raw sensor packets of REC through the fusion engine with the recorded settings, "
                    "changed by the options given, at the recorded tick times (or a new --output-rate).")
    parser.add_argument("recording", metavar="REC", help="an MCAP recording made by the hub")
    _add_engine_options(parser)
    out = parser.add_mutually_exclusive_group(required=True)
    out.add_argument("--out", metavar="REC2", help="write a new recording: the same raw packets, the new fused output")
    out.add_argument("--json", action="store_true", help="print the fused skeleton messages as JSON lines on stdout")
    parser.set_defaults(run=_fuse)


def _fuse(args: argparse.Namespace) -> int:
    from mocap_hub.recording import fuse_recording

    options = {k: v for k, v in _flags(args).items() if k in
               ("output_rate_hz", "deadline_s", "merge_mode", "calibration_method", "calibration_path",
                "smoothing", "flip_repair", "ray_bias_mm", "potential_references")}
    if isinstance(options.get("potential_references"), str):
        options["potential_references"] = tuple(
            s.strip() for s in str(options["potential_references"]).split(",") if s.strip())
    load_config(options, None, {})  # the settings' ranges, as serve checks them (ConfigError: the reason)
    if args.out is not None and Path(args.out).exists():
        raise ConfigError(f"--out {args.out}: exists; fuse writes a new recording and never replaces a file")
    references = options.get("potential_references")
    if isinstance(references, tuple) and references:  # (an id not in the recording left every sensor uncalibrated, and no person, without a word)
        from mocap_hub.recording import RecordingReader

        sensors = RecordingReader(args.recording).sensor_ids()  # (a finished file's summary: no second read)
        unknown = sorted(set(references) - sensors)
        if unknown:
            raise ConfigError(f"--potential-references: {unknown} not in {args.recording}; its sensors: "
                              f"{sorted(sensors)}")
    ticks = fuse_recording(args.recording, options, out=args.out, json_lines=sys.stdout if args.json else None)
    log.info("fused %d ticks from %s", ticks, args.recording)
    return 0


def _add_export(subcommands: Any) -> None:
    parser = subcommands.add_parser(
        "export", help="export a recording to the JSON Lines import format (or BVH)",
        description="Export the sensor frames of a recording (rebuilt on the uniform skeleton, each sensor's own "
                    "frame) to the JSON Lines import format, or the fused skeleton to BVH.")
    parser.add_argument("recording", metavar="REC", help="an MCAP recording made by the hub")
    out = parser.add_mutually_exclusive_group(required=True)
    out.add_argument("--jsonl", metavar="FILE", help="JSON Lines import format (docs/), readable by replay:FILE")
    out.add_argument("--bvh", metavar="FILE", help="BVH of the fused skeleton (mocap_hub.outputs.bvh)")
    parser.add_argument("--person", type=int, metavar="ID",
                        help="with --bvh: the fused person to export (default: the first to appear)")
    parser.set_defaults(run=_export)


def _export(args: argparse.Namespace) -> int:
    if args.person is not None and not args.bvh:
        raise ConfigError("--person chooses the fused person of a --bvh export; --jsonl exports every sensor frame")
    if args.bvh:
        # BVH export belongs to mocap_hub.outputs.bvh: `export_bvh(recording_path, bvh_path) -> int` (frames).
        try:
            bvh = importlib.import_module("mocap_hub.outputs.bvh")
        except ModuleNotFoundError:
            print("mocap-hub export: BVH export is not available in this build (mocap_hub.outputs.bvh)",
                  file=sys.stderr)
            return 2
        frames = bvh.export_bvh(args.recording, args.bvh, person_id=args.person)
        log.info("wrote %d frames to %s", frames, args.bvh)
        return 0
    from mocap_hub.recording import export_jsonl

    frames = export_jsonl(args.recording, args.jsonl)
    log.info("wrote %d frames to %s", frames, args.jsonl)
    return 0


def _register_extensions(subcommands: Any) -> None:
    try:
        commands = importlib.import_module("mocap_hub.commands")
    except ModuleNotFoundError:
        return
    for module in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        extension = importlib.import_module(f"mocap_hub.commands.{module.name}")
        register = getattr(extension, "register", None)
        if callable(register):
            register(subcommands)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mocap-hub", description="The mocap-fusion hub: fuses skeletons from sensor nodes and serves them.")
    parser.add_argument("--version", action="version", version=f"mocap-hub {__version__}")
    subcommands = parser.add_subparsers(title="commands", metavar="COMMAND", required=True)
    _add_serve(subcommands)
    _add_fuse(subcommands)
    _add_export(subcommands)
    _register_extensions(subcommands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.run is not _serve:
        configure_logging(getattr(args, "log_level", None) or "info")
    try:
        return int(args.run(args) or 0)
    except MocapError as exc:  # the project's own refusals (a bad setting, a file not of its format): the reason
        print(f"mocap-hub: {exc}", file=sys.stderr)
        return 2
    except (FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError) as exc:
        print(f"mocap-hub: {exc}", file=sys.stderr)
        return 1
    except BrokenPipeError:  # `mocap-hub fuse --json | head`: the reader has what it wanted
        with contextlib.suppress(OSError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit
        return 0
    except KeyboardInterrupt:
        return 130
