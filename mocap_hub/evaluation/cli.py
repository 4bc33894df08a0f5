"""`mocap-hub eval`: run the fusion engine offline and report how well it did (docs/evaluation.md).

    mocap-hub eval --rig arc3 --scenario turntable --preset typical --seed 0
    mocap-hub eval --rig ring4 --scenario sensor_moved --calibration paper --json out.json --plot plots/
    mocap-hub eval --replay mocap_node/data/kinectmultitrack.jsonl.gz --json -
    mocap-hub eval --suite docs/report

Registered by mocap_hub.commands.eval; heavy imports happen in `run`, so `mocap-hub --help` stays fast.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

SCENARIO_CHOICES = ("static", "turntable", "walk", "walk_figure8", "occlusion", "sensor_moved", "two_people",
                    "clock_skew")  # fmt: skip


def _seconds(low_exclusive: bool) -> Any:
    def parse(text: str) -> float:
        value = float(text)
        if not math.isfinite(value) or value < 0 or (low_exclusive and value == 0):
            raise argparse.ArgumentTypeError(
                f"{text!r} is not a {'positive' if low_exclusive else 'non-negative'} number of seconds")
        return value

    return parse


def _seed(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: a seed is an integer >= 0")
    return value


#: the simulation group's and the engine group's flags: (dest, default), filled by register()
_SIMULATION_ONLY: dict[str, tuple[str, Any]] = {}
_ENGINE: dict[str, tuple[str, Any]] = {}


def _ignored(args: argparse.Namespace) -> list[str]:
    """The flags given that this run does not use: simulation flags with --replay or --suite (the suite runs its
    own rigs, seeds and settings), engine and output flags with --suite, --max-duration without --replay."""
    def given(flags: dict[str, tuple[str, Any]]) -> list[str]:
        # (a --no- form given shows as such: --flip-repair's False is --no-flip-repair)
        return [flag.replace("--", "--no-", 1) if getattr(args, dest) is False and default is True else flag
                for flag, (dest, default) in flags.items() if getattr(args, dest) != default]

    ignored = []
    if args.replay or args.suite:
        ignored += given(_SIMULATION_ONLY)
    if args.suite:
        ignored += given(_ENGINE) + ["--replay"] * bool(args.replay)
        ignored += [flag for flag, value in (("--json", args.json), ("--plot", args.plot)) if value]
    if args.max_duration_s is not None and (args.suite or not args.replay):
        ignored.append("--max-duration")
    return ignored


def _ray_bias(text: str) -> float:
    value = float(text)
    if not 0 <= value <= 200:  # (NaN fails too)
        raise argparse.ArgumentTypeError(f"{text!r}: the ray bias is in [0, 200] mm")
    return value


def register(subcommands: Any) -> argparse.ArgumentParser:
    parser = subcommands.add_parser(
        "eval", help="evaluate the fusion engine offline: simulator with ground truth, replays, the default suite",
        description="Run the fusion engine offline on a simulated room (accuracy against ground truth) or on replay "
                    "files (agreement metrics without ground truth), and report a table, JSON and plots. "
                    "Deterministic for a seed (except the cost_ms figures, which are timings). "
                    "--suite DIR runs the default set and writes a markdown report with plots into DIR.")
    sim = parser.add_argument_group("simulation")
    sim.add_argument("--rig", default="arc3", help="rig preset name (arc3, ring4, pair30, ...) or TOML file (default arc3)")
    sim.add_argument("--scenario", default="turntable", choices=SCENARIO_CHOICES, help="default turntable")
    sim.add_argument("--motion", default="default",
                     help="'default' (the bundled CMU clip 131_01), 'procedural' or a CMU BVH file")
    sim.add_argument("--preset", default="typical", help="sensor error preset: typical, ideal, ... (default typical)")
    sim.add_argument("--seed", type=_seed, default=0, help="all randomness (default 0)")
    sim.add_argument("--duration", dest="duration_s", type=_seconds(True), metavar="S",
                     help="seconds of room time (default: per scenario, e.g. 26 for turntable; docs/evaluation.md)")
    sim.add_argument("--settle", dest="settle_s", type=_seconds(False), default=2.0, metavar="S",
                     help="ticks before this many seconds are left out of the accuracy figures (default 2)")
    sim.add_argument("--encode", action="store_true", help="send every frame through the wire encoding and back")
    parser.add_argument("--replay", nargs="+", metavar="FILE",
                        help="instead of simulating: JSON Lines import files (.jsonl/.jsonl.gz), NTU .skeleton files "
                             "(one per sensor) or one hub recording (.mcap); no ground truth")
    parser.add_argument("--max-duration", dest="max_duration_s", type=_seconds(True), metavar="S",
                        help="replay at most this many seconds of the files")
    # What each kind of run ignores, to say so when given (the flag, and its value when not given).
    _SIMULATION_ONLY.update({f"--{a.option_strings[0][2:]}": (a.dest, a.default) for a in sim._group_actions})
    engine = parser.add_argument_group("engine")
    engine.add_argument("--calibration", choices=("robust", "paper"), default="robust", help="default robust")
    engine.add_argument("--merge", choices=("weighted", "table"), default="weighted", help="default weighted")
    engine.add_argument("--flip-repair", action=argparse.BooleanOptionalAction, default=True, help="default on")
    engine.add_argument("--smoothing", action=argparse.BooleanOptionalAction, default=False, help="default off")
    engine.add_argument("--ray-bias-mm", type=_ray_bias, metavar="MM",
                        help="joints moved back this far along each sensor's viewing ray (default: the preset's "
                             "bias along the ray, typical 20 and ideal 0; 20, the hub's default, for replays)")
    engine.add_argument("--potential-references", metavar="IDS", default="",
                        help="comma-separated sensor ids that may be the reference (default: every sensor)")
    _ENGINE.update({f"--{a.option_strings[0][2:]}": (a.dest, a.default) for a in engine._group_actions})
    out = parser.add_argument_group("output")
    out.add_argument("--json", nargs="?", const="-", metavar="FILE",
                     help="write the result as JSON to FILE, or to stdout with no FILE or '-' (the table then goes "
                          "to stderr)")
    out.add_argument("--plot", metavar="DIR", help="write PNG plots into DIR")
    out.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                     help="progress bar on stderr (default: when stderr is a terminal)")
    out.add_argument("--suite", metavar="DIR", help="run the default suite and write its report and plots into DIR")
    out.add_argument("--log-level", choices=("debug", "info", "warning", "error"), default="warning",
                     help="engine log messages on stderr (default warning)")
    parser.set_defaults(run=run)
    return parser


def run(args: argparse.Namespace) -> int:
    from mocap_hub.config import HubConfig
    from mocap_hub.evaluation.report import format_table, plot_evaluation
    from mocap_hub.evaluation.runner import (
        SimulationSpec,
        engine_config,
        run_replay,
        run_simulation,
        simulated_ray_bias_mm,
    )

    progress = sys.stderr.isatty() if args.progress is None else bool(args.progress)
    # Where the results go, checked before a run of minutes: a folder that is a file, a JSON file in no folder.
    for folder, flag in ((args.suite, "--suite"), (args.plot, "--plot")):
        if folder and Path(folder).exists() and not Path(folder).is_dir():
            print(f"mocap-hub eval: {flag} {folder}: exists and is not a folder", file=sys.stderr)
            return 2
    if args.json and args.json != "-" and (Path(args.json).is_dir() or not Path(args.json).parent.is_dir()):
        print(f"mocap-hub eval: --json {args.json}: not a file in an existing folder", file=sys.stderr)
        return 2
    if args.duration_s is not None and args.settle_s >= args.duration_s:  # (allowed: a quick look at the output)
        print(f"mocap-hub eval: --settle {args.settle_s:g} leaves nothing of --duration {args.duration_s:g}: "
              f"the accuracy figures will be empty", file=sys.stderr)
    ignored = _ignored(args)
    if ignored:
        kind = "the suite" if args.suite else ("a replay" if args.replay else "a simulation")
        print(f"mocap-hub eval: {', '.join(ignored)} not used by {kind}", file=sys.stderr)
    if args.suite:
        from mocap_hub.evaluation.suite import run_suite

        report = run_suite(args.suite, progress=progress)
        print(f"mocap-hub eval: suite report written to {report}", file=sys.stderr)
        return 0
    references = tuple(s.strip() for s in args.potential_references.split(",") if s.strip())
    try:
        if references and not args.replay:  # (a replay's sensors are known once read; its run checks there)
            from mocap_node.sim import load_rig

            ids = [sensor.sensor_id for sensor in load_rig(args.rig).sensors]
            unknown = sorted(set(references) - set(ids))
            if unknown:
                raise ValueError(f"--potential-references: {unknown} not in rig {args.rig}; its sensors: {ids}")
        ray_bias_mm = args.ray_bias_mm
        if ray_bias_mm is None:
            ray_bias_mm = HubConfig.ray_bias_mm if args.replay else simulated_ray_bias_mm(args.rig, args.preset)
        config = engine_config(args.calibration, args.merge, args.flip_repair, args.smoothing, references, ray_bias_mm)
        if args.replay:
            # a hub recording keeps the ray bias it was made with unless --ray-bias-mm says otherwise
            keep = () if args.ray_bias_mm is not None else ("ray_bias_mm",)
            evaluation = run_replay(args.replay, config, progress=progress, max_duration_s=args.max_duration_s,
                                    keep_recorded=keep)
        else:
            spec = SimulationSpec(rig=args.rig, scenario=args.scenario, preset=args.preset, seed=args.seed,
                                  motion=args.motion, duration_s=args.duration_s, settle_s=args.settle_s,
                                  encode=args.encode)  # fmt: skip
            evaluation = run_simulation(spec, config, progress=progress)
    except ValueError as error:
        print(f"mocap-hub eval: {error}", file=sys.stderr)
        return 2
    table_stream = sys.stderr if args.json == "-" else sys.stdout
    print(format_table(evaluation.summary), file=table_stream)
    if args.json:
        text = json.dumps(evaluation.summary, indent=2, allow_nan=False)
        if args.json == "-":
            print(text)
        else:
            with open(args.json, "w", encoding="utf-8") as handle:
                handle.write(text + "\n")
    if args.plot:
        for path in plot_evaluation(evaluation, args.plot):
            print(f"plot: {path}", file=table_stream)
    return 0
