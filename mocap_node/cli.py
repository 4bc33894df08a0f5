"""`mocap-node`: the sensor host's command line (also `python -m mocap_node`). Logging is configured here only.

    mocap-node run --source sim:arc3/1 --hub tcp://HOST:PORT [--config FILE] [--log-level LEVEL] [...]
    mocap-node sources

Every `run` flag comes from a NodeConfig setting (mocap_node.config), with the same help text; each can also be
set as MOCAP_NODE_<NAME> in the environment or as a key of the TOML file given with --config (or
MOCAP_NODE_CONFIG). Precedence: flag > environment > file > default.
"""

from __future__ import annotations

import os

# One BLAS thread unless the environment says otherwise (as mocap-hub): the node's arrays are a few dozen joints,
# and BLAS threads would only compete with the sensor loop. Set before numpy is first imported.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import asyncio
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

import mocap_node
from mocap_node.config import ENV_PREFIX, SETTINGS, NodeConfig, env_name, load_config
from shared.errors import ConfigError, MocapError

log = logging.getLogger(__name__)

CONFIG_ENV = ENV_PREFIX + "CONFIG"
EXIT_OK, EXIT_FAILURE, EXIT_USAGE = 0, 1, 2


def _add_setting_flags(parser: argparse.ArgumentParser) -> None:
    defaults = NodeConfig()
    for setting in SETTINGS:
        flag = "--" + setting.name.replace("_", "-")
        default = getattr(defaults, setting.name)
        shown = "the host name" if setting.name == "node_id" else ("unset" if default is None else default)
        parser.add_argument(
            flag,
            dest=setting.name,
            default=None,  # None = not given, so the environment and the file can supply it
            metavar=setting.metadata["metavar"] or None,
            help=f"{setting.metadata['help']} [env {env_name(setting.name)}; default: {shown}]",
        )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mocap-node",
        description="The mocap-fusion node agent: reads one depth sensor's skeletons and streams angle-set "
        "packets to the hub over ZeroMQ.",
        epilog="Settings: flag > MOCAP_NODE_<NAME> environment variable > --config TOML file > default.",
    )
    parser.add_argument("--version", action="version", version=f"mocap-node {mocap_node.__version__}")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    run = commands.add_parser(
        "run",
        help="stream one sensor to the hub until SIGTERM/SIGINT",
        description="Read one sensor, run the per-sensor pipeline and stream FRAMEs to the hub. Starts while "
        "the hub is absent and reconnects by itself; stops cleanly within 2 s on SIGTERM or SIGINT, sending BYE.",
        epilog="Each setting is also MOCAP_NODE_<NAME> in the environment or <name> = value in the TOML file. "
        "Precedence: flag > environment > file > default.",
    )
    run.add_argument(
        "--config",
        type=Path,
        metavar="FILE",
        help=f"TOML file of settings (keys as the flags, with underscores) [env {CONFIG_ENV}]",
    )
    _add_setting_flags(run)
    commands.add_parser(
        "sources",
        help="list the kinds of source and whether this host can open them",
        description="List every kind of skeleton source with whether it is usable on this host, and why not.",
    )
    return parser


def configure_logging(level: str) -> None:
    """Log to stderr (journald collects it under systemd), one line per record."""
    logging.basicConfig(
        stream=sys.stderr,
        level=getattr(logging, level.upper(), logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        force=True,
    )


def _run(args: argparse.Namespace) -> int:
    flags = {s.name: getattr(args, s.name) for s in SETTINGS}
    config_file = args.config or (Path(os.environ[CONFIG_ENV]) if os.environ.get(CONFIG_ENV) else None)
    try:
        config = load_config(flags, os.environ, config_file)
    except MocapError as exc:
        configure_logging("INFO")
        log.error("%s", exc)
        return EXIT_USAGE
    configure_logging(config.log_level)
    from mocap_node.agent import run_node

    try:
        asyncio.run(run_node(config))
    except ConfigError as exc:
        log.error("%s", exc)
        return EXIT_USAGE
    except MocapError as exc:  # e.g. SensorUnavailable: the message says what to check
        log.error("%s", exc)
        return EXIT_FAILURE
    except ExceptionGroup as group:  # a task of the agent failed: the sensor vanished, a socket error, ...
        for failure in group.exceptions:
            trace = None if isinstance(failure, MocapError) else failure  # project errors explain themselves
            log.error("%s: %s", type(failure).__name__, failure, exc_info=trace)
        return EXIT_FAILURE
    except KeyboardInterrupt:  # a SIGINT before the handlers were installed
        return EXIT_OK
    return EXIT_OK


def _sources() -> int:
    from mocap_node.sources.registry import available_sources

    rows = available_sources()
    width = max((len(r.name) for r in rows), default=4)
    for row in rows:
        mark = "yes" if row.available else "no "
        print(f"{row.name:<{width}}  {mark}  {row.detail}")
    return EXIT_OK


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "run":
        return _run(args)
    return _sources()


if __name__ == "__main__":
    sys.exit(main())
