"""`mocap-hub eval --suite DIR`: the default set of evaluation runs, and its markdown report with plots.

The set is a chosen subset of rigs (arc3, ring4, pair30) x scenarios (turntable, walk, occlusion, sensor moved,
two people, clock skew) x presets (typical, ideal) x calibration (robust, paper) x merge (weighted, table): every
target of issue 7 gets the runs that check it, and the methods are compared on the runs where they differ, so
the whole suite takes a few minutes on a 2-core machine rather than the full cross product's half hour. Plus the
KinectMultiTrack replay (two real Kinect v2, a known transform on the side one).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from mocap_hub.config import HubConfig
from mocap_hub.evaluation.report import fmt, markdown_table, plot_evaluation
from mocap_hub.evaluation.runner import (
    Evaluation,
    SimulationSpec,
    engine_config,
    run_replay,
    run_simulation,
    simulated_ray_bias_mm,
)

REGENERATE = ".venv/bin/python -m mocap_hub eval --suite docs/report"
SEED = 1


@dataclass(frozen=True)
class SuiteRun:
    """One run of the suite. key: a short unique name, also the stem of its plots."""

    key: str
    rig: str
    scenario: str
    preset: str = "typical"
    calibration: str = "robust"
    merge: str = "weighted"
    flip_repair: bool = True
    plots: bool = False
    duration_s: float | None = None
    potential_references: tuple[str, ...] = ()

    @property
    def spec(self) -> SimulationSpec:
        return SimulationSpec(rig=self.rig, scenario=self.scenario, preset=self.preset, seed=SEED,
                              duration_s=self.duration_s)


def default_runs() -> list[SuiteRun]:
    runs = []
    for rig in ("arc3", "ring4"):
        for preset in ("typical", "ideal"):
            for calibration in ("robust", "paper"):
                plots = preset == "typical" and calibration == "robust"
                runs.append(SuiteRun(f"{rig}-turntable-{preset}-{calibration}", rig, "turntable", preset, calibration,
                                     plots=plots))  # fmt: skip
        runs.append(SuiteRun(f"{rig}-turntable-typical-robust-table", rig, "turntable", merge="table"))
    runs.append(SuiteRun("arc3-turntable-typical-robust-noflip", "arc3", "turntable", flip_repair=False))
    runs.append(SuiteRun("pair30-turntable-typical-robust", "pair30", "turntable", plots=True))
    for rig in ("arc3", "ring4"):
        runs.append(SuiteRun(f"{rig}-walk-typical-robust", rig, "walk"))
        for calibration in ("robust", "paper"):
            runs.append(SuiteRun(f"{rig}-sensor_moved-typical-{calibration}", rig, "sensor_moved",
                                 calibration=calibration, plots=calibration == "robust"))  # fmt: skip
    # the scenario bumps sensor 2, arc3's front sensor and so its world anchor; with k1 as the only potential
    # reference, the bumped sensor is an ordinary one
    runs.append(SuiteRun("arc3-sensor_moved-typical-robust-refk1", "arc3", "sensor_moved", potential_references=("k1",)))
    runs.append(SuiteRun("arc3-occlusion-typical-robust", "arc3", "occlusion"))
    runs.append(SuiteRun("ring4-two_people-typical-robust", "ring4", "two_people"))
    runs.append(SuiteRun("pair30-two_people-typical-robust", "pair30", "two_people"))
    runs.append(SuiteRun("arc3-clock_skew-typical-robust", "arc3", "clock_skew"))
    # robustness: typical's noise and bias doubled, always mirrored beyond 100 deg (no target; SENSORS.md)
    for rig in ("arc3", "ring4"):
        runs.append(SuiteRun(f"{rig}-turntable-harsh-robust", rig, "turntable", "harsh"))
    return runs


def kinectmultitrack_path() -> Path:
    return Path(str(resources.files("mocap_node.data").joinpath("kinectmultitrack.jsonl.gz")))


def run_suite(out_dir: str | Path, progress: bool = False, runs: list[SuiteRun] | None = None,
              replay: bool = True, log: Callable[[str], None] | None = None) -> Path:  # fmt: skip
    """Run the suite, write DIR/README.md (the report), DIR/suite.json (every run's summary) and DIR/*.png."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    results: dict[str, Evaluation] = {}
    chosen = default_runs() if runs is None else runs
    iterator: Any = chosen
    if progress:
        from tqdm import tqdm

        iterator = tqdm(chosen, desc="suite", unit="run")
    for run in iterator:
        config = engine_config(run.calibration, run.merge, run.flip_repair,
                               potential_references=run.potential_references,
                               ray_bias_mm=simulated_ray_bias_mm(run.rig, run.preset))
        results[run.key] = run_simulation(run.spec, config)
        if run.plots:
            plot_evaluation(results[run.key], out, run.key)
        if log:
            log(f"{run.key}: {time.perf_counter() - started:.0f} s")
    kmt: Evaluation | None = None
    if replay:
        kmt = run_replay([kinectmultitrack_path()], engine_config(potential_references=("kmt_front",),
                                                                   ray_bias_mm=HubConfig.ray_bias_mm))
        plot_evaluation(kmt, out, "kinectmultitrack")
    elapsed = time.perf_counter() - started
    summaries = {k: v.summary for k, v in results.items()}
    if kmt is not None:
        summaries["kinectmultitrack"] = kmt.summary
    (out / "suite.json").write_text(json.dumps(summaries, indent=1, allow_nan=False) + "\n")
    report = out / "README.md"
    report.write_text(render_report(chosen, results, kmt, elapsed))
    return report


# --- the report -------------------------------------------------------------------------------------------------
def provenance() -> str:
    """Which code produced the figures: the git commit, and whether the hub's code differed from it."""
    import subprocess

    root = Path(__file__).resolve().parents[2]
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True,
                                timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "mocap_hub", "shared", "mocap_node"], cwd=root,
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "Code: unknown (not a git checkout)."
    state = " with uncommitted changes to the code" if dirty else ""
    return f"Code: commit {commit}{state}."


def _worst(values: list[Any]) -> float:
    """The largest of values, NaN (never met) if any is missing."""
    clean = [float(v) if v is not None else math.nan for v in values]
    if not clean or any(math.isnan(v) for v in clean):
        return math.nan
    return max(clean)


def _non_anchor(summary: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in summary["calibration"].items() if not v["anchor"]}


def _target(rows: list[list[str]], target: str, run: str, measured: str, met: bool | None) -> None:
    verdict = "not checked" if met is None else ("**met**" if met else "**not met**")
    rows.append([target, run, measured, verdict])


def _issue7_targets(results: dict[str, Evaluation]) -> list[list[str]]:
    rows: list[list[str]] = []
    s = {k: v.summary for k, v in results.items()}

    for preset, (max_deg, max_mm) in (("typical", (1.0, 50.0)), ("ideal", (0.05, 1.0))):
        for rig in ("arc3", "ring4"):
            for method in ("robust", "paper"):
                key = f"{rig}-turntable-{preset}-{method}"
                if key not in s:
                    continue
                cal = _non_anchor(s[key])
                t = _worst([c["time_to_target_s"] for c in cal.values()])
                deg = _worst([c["max_rotation_error_after_2s_deg"] for c in cal.values()])
                mm = _worst([c["max_translation_error_after_2s_mm"] for c in cal.values()])
                met = t <= 2.0 and deg <= max_deg and mm <= max_mm if method == "robust" else None
                label = (f"calibration ({preset}): <= {max_deg} deg and <= {max_mm:g} mm within 2 s, and held"
                         + ("" if method == "robust" else " (paper: reported beside)"))  # fmt: skip
                # (the sensors with a common view: the others are placed through them)
                fits = [f for c in cal.values() if (f := c.get("batch_fit_2s") or {}).get("rotation_error_deg") is not None]
                bound = (f"; an oracle batch fit of the first 2 s: worst {fmt(_worst([f.get('rotation_error_deg') for f in fits]), ' deg', 3)}"
                         f" / {fmt(_worst([f.get('translation_error_mm') for f in fits]), ' mm', 1)}"
                         if method == "robust" else "")  # fmt: skip
                _target(rows, label, key, f"on target after {fmt(t, ' s', 2)}; worst from 2 s {fmt(deg, ' deg', 3)} / "
                                          f"{fmt(mm, ' mm', 1)}{bound}", met)  # fmt: skip
    for rig, suffix in (("arc3", ""), ("arc3", "-refk1"), ("ring4", "")):
        for method in ("robust", "paper"):
            key = f"{rig}-sensor_moved-typical-{method}{suffix}"
            if key not in s:
                continue
            moved = [c for c in s[key]["calibration"].values() if "moved_at_s" in c]
            relock = _worst([c.get("relock_s") for c in moved])
            who = ", ".join(f"{sid}{' (the anchor)' if c['anchor'] else ''}" for sid, c in s[key]["calibration"].items()
                            if "moved_at_s" in c)  # fmt: skip
            oracle = ""
            if method == "robust":
                fits = [c["batch_fit_after_move"] for c in moved if c.get("batch_fit_after_move")]
                oracle = "".join(f"; an oracle batch fit of the 3 s after the bump: {_batch_fit_cell(f)} (onto {f['partner']})"
                                 for f in fits)  # fmt: skip
            _target(rows, "moved 0.5 m and turned 15 deg: re-locks within 3 s" + ("" if method == "robust" else " (paper)"),
                    key, f"{who}: re-lock (on target and held) after {fmt(relock, ' s', 2)}{oracle}",
                    relock <= 3.0 if method == "robust" else None)  # fmt: skip
    for rig, need, label in (("arc3", 110.0, "arc3 at least +-110 deg"), ("ring4", 180.0, "ring4 the full 360 deg")):
        key = f"{rig}-turntable-typical-robust"
        if key not in s:
            continue
        rel = s[key]["reliability"]
        f, r = rel["fused"], rel["reference_alone"]
        span = "360 deg" if f["full_circle"] else f"[{fmt(f['lo_deg'], '', 0)}, {fmt(f['hi_deg'], '', 0)}] deg (+-{fmt(f['half_width_deg'], '', 0)})"
        ref_span = "360" if r["full_circle"] else f"+-{fmt(r['half_width_deg'], '', 0)}"
        _target(rows, f"reliability range: {label}", key,
                f"fused {span}; reference alone {ref_span} deg; bins <= {fmt(rel['threshold_mm'], ' mm')}",
                f["half_width_deg"] >= need)  # fmt: skip
        _target(rows, "face-on: fused MPJPE <= 0.8 x the single sensor's", key,
                f"{fmt(rel['face_on_fused_mm'], ' mm')} vs {fmt(rel['face_on_reference_mm'], ' mm')} "
                f"(ratio {fmt(rel['face_on_ratio'], '', 2)})",
                rel["face_on_ratio"] is not None and rel["face_on_ratio"] <= 0.8)  # fmt: skip
        mirrored = s[key]["mirrored_frame_rate"]["fused_frames"]
        _target(rows, "flip repair: no output frame with the left hand nearer the true right hand", key,
                f"{mirrored} mirrored output frames of {s[key]['ticks']}", mirrored == 0)
    key = "ring4-two_people-typical-robust"
    if key in s:
        _target(rows, "two actors crossing paths in ring4: ids never swap", key, f"{s[key]['id_swaps']} swaps",
                s[key]["id_swaps"] == 0)
    key = "arc3-clock_skew-typical-robust"
    if key in s:
        c = s[key]["clock"]
        _target(rows, "clocks +-0.5 s, 50 ppm: aligned within 1 ms of the true capture time after 5 s", key,
                f"max {fmt(c['max_ms'], ' ms', 3)}, p99 {fmt(c['p99_ms'], ' ms', 3)} over {c['samples']} skeletons",
                c["max_ms"] is not None and c["max_ms"] <= 1.0)  # fmt: skip
    key = "arc3-turntable-typical-robust"
    if key in s and s[key]["cost_ms"]:
        total = s[key]["cost_ms"]["total"]
        _target(rows, "cost per tick p99 <= 0.5 ms for 3 sensors (a benchmark's target)", key,
                f"p50 {fmt(total['p50_ms'], ' ms', 3)}, p99 {fmt(total['p99_ms'], ' ms', 3)} inside eval (shared 2-core "
                f"machine; the engine's own benchmark is the reference)", total["p99_ms"] <= 0.5)  # fmt: skip
    _target(rows, "cost per tick p99 <= 1.5 ms for 32 sensors", "-", "the suite runs no 32-sensor rig: see the engine "
            "benchmark", None)  # fmt: skip
    return rows


def _accuracy_rows(runs: list[SuiteRun], results: dict[str, Evaluation]) -> list[list[str]]:
    rows = []
    for run in runs:
        s = results[run.key].summary
        a, rel = s["accuracy"], s["reliability"]
        f, r = rel["fused"], rel["reference_alone"]
        rows.append([
            run.key, fmt(a["fused"]["mpjpe_mm"]), fmt(a["reference_alone"]["mpjpe_mm"]), fmt(a["best_single"]["mpjpe_mm"]),
            fmt(a["fused"]["pck_10cm"] * 100 if a["fused"]["pck_10cm"] is not None else None, "", 1),
            fmt(rel["face_on_ratio"], "", 2),
            "360" if f["full_circle"] else f"+-{fmt(f['half_width_deg'], '', 0)}",
            "360" if r["full_circle"] else f"+-{fmt(r['half_width_deg'], '', 0)}",
            str(s["mirrored_frame_rate"]["fused_frames"]),
            fmt(s["jitter_mps2"]["fused"]), fmt(s["bone_length_std_mm"], "", 2), str(s["id_swaps"]),
            str(s["extra_person_ticks"]),
        ])  # fmt: skip
    return rows


def _calibration_rows(runs: list[SuiteRun], results: dict[str, Evaluation]) -> list[list[str]]:
    rows = []
    for run in runs:
        s = results[run.key].summary
        for sid, c in _non_anchor(s).items():
            rows.append([
                run.key, sid, c["final_state"] or "-", fmt(c["time_to_lock_s"], "", 2), fmt(c["time_to_target_s"], "", 2),
                fmt(c["max_rotation_error_after_2s_deg"], "", 3), fmt(c["max_translation_error_after_2s_mm"], "", 1),
                fmt(c["final_rotation_error_deg"], "", 3), fmt(c["final_translation_error_mm"], "", 1),
                fmt(c.get("relock_s"), "", 2) if "moved_at_s" in c else "",
                _batch_fit_cell(c.get("batch_fit_2s")),
                _batch_fit_cell(c.get("batch_fit_after_move")),
            ])  # fmt: skip
    return rows


def _batch_fit_cell(fit: dict[str, Any] | None) -> str:
    if not fit:
        return ""
    if fit.get("rotation_error_deg") is None:
        return "no common view"  # (or nothing to fit in it)
    return f"{fmt(fit['rotation_error_deg'], '', 3)} / {fmt(fit['translation_error_mm'], '', 1)}"


def _paper_rows(runs: list[SuiteRun], results: dict[str, Evaluation]) -> list[list[str]]:
    rows = []
    for run in runs:
        if run.scenario != "turntable" or run.merge != "weighted" or not run.flip_repair:
            continue
        s = results[run.key].summary
        for sid, p in s["paper_5_1"].items():
            rows.append([run.key, sid, fmt(p["input_time_B"]["mean_100_pct"], "", 2), fmt(p["runtime_C"]["mean_100_pct"], "", 2),
                         fmt(p["input_time_B"]["vs_truth_mean_100_pct"], "", 2), fmt(p["runtime_C"]["vs_truth_mean_100_pct"], "", 2),
                         fmt(p["from_s"], "", 2)])  # fmt: skip
    return rows


def _agreement_rows(name: str, s: dict[str, Any]) -> list[list[str]]:
    w = s["without_truth"]
    rows = []
    for sid, a in w["agreement"].items():
        st = w["extrinsics_stability"][sid]
        lr = a["left_right_consistent"]
        rows.append([name, sid, fmt(a["median_mm"]), fmt(lr * 100 if lr is not None else None, "", 1),
                     fmt(st["rotation_std_deg"], "", 3), fmt(st["translation_std_mm"], "", 1),
                     fmt(w["bone_length_std_mm"], "", 2), fmt(w["jitter_mps2"], "", 1)])  # fmt: skip
    return rows


def _cost_rows(runs: list[SuiteRun], results: dict[str, Evaluation]) -> list[list[str]]:
    rows = []
    for run in runs:
        if run.scenario != "turntable" or run.preset != "typical" or run.calibration != "robust" or not run.flip_repair:
            continue
        cost = results[run.key].summary["cost_ms"]
        rows.append([run.key] + [f"{fmt(cost[k]['p50_ms'], '', 3)} / {fmt(cost[k]['p99_ms'], '', 3)}" for k in cost])
    return rows


def _headline(results: dict[str, Evaluation], kmt: Evaluation | None) -> list[str]:
    """A few sentences of the main figures (for the README's accuracy section)."""
    lines = []
    for rig in ("arc3", "ring4"):
        key = f"{rig}-turntable-typical-robust"
        if key not in results:
            continue
        s = results[key].summary
        a, rel = s["accuracy"], s["reliability"]
        f, r = rel["fused"], rel["reference_alone"]
        fused_range = "360" if f["full_circle"] else f"+-{fmt(f['half_width_deg'], '', 0)}"
        ref_range = "360" if r["full_circle"] else f"+-{fmt(r['half_width_deg'], '', 0)}"
        lines.append(
            f"- {rig}, actor on a turntable, typical sensor errors: fused MPJPE {fmt(a['fused']['mpjpe_mm'], ' mm')} "
            f"(PCK@10cm {fmt((a['fused']['pck_10cm'] or 0) * 100, ' %')}) against {fmt(a['reference_alone']['mpjpe_mm'], ' mm')} "
            f"for the reference sensor alone and {fmt(a['best_single']['mpjpe_mm'], ' mm')} for the best single sensor "
            f"per frame (an oracle); reliable over {fused_range} deg of yaw fused, {ref_range} deg for one sensor "
            f"(the paper: 80 and 30); {s['mirrored_frame_rate']['fused_frames']} mirrored output frames.")
    for preset in ("ideal", "typical"):
        key = f"arc3-turntable-{preset}-robust"
        if key in results:
            cal = _non_anchor(results[key].summary)
            lines.append(f"- arc3 runtime calibration ({preset}, robust), worst sensor: final "
                         f"{fmt(_worst([c['final_rotation_error_deg'] for c in cal.values()]), ' deg', 3)} / "
                         f"{fmt(_worst([c['final_translation_error_mm'] for c in cal.values()]), ' mm', 1)}, first locked after "
                         f"{fmt(_worst([c['time_to_lock_s'] for c in cal.values()]), ' s', 1)}.")  # fmt: skip
    if kmt is not None:
        for sid, k in kmt.summary["known_transform"].items():
            lines.append(f"- KinectMultiTrack (two real Kinect v2): {sid}'s recovered transform is "
                         f"{fmt(k.get('median_locked_rotation_error_deg'), ' deg', 1)} / {fmt(k.get('median_locked_translation_error_mm'), ' mm', 0)} "
                         f"from the known one (median while locked); a rigid fit of the recorded skeletons themselves is "
                         f"{fmt(k.get('skeleton_fit_vs_known', {}).get('rotation_error_deg'), ' deg', 1)} / "
                         f"{fmt(k.get('skeleton_fit_vs_known', {}).get('translation_error_mm'), ' mm', 0)} from it.")  # fmt: skip
    return lines


def render_report(runs: list[SuiteRun], results: dict[str, Evaluation], kmt: Evaluation | None, elapsed_s: float) -> str:
    from mocap_hub.engine import STAGES

    parts = [
        "# Evaluation report: the fusion engine on the simulator and on a real two-Kinect recording",
        "",
        "Regenerate (from the repository root, about 1.5 minutes on 2 cores):",
        "",
        f"    {REGENERATE}",
        "",
        f"Seed {SEED} for every simulated run; every figure except the costs is deterministic for the seed. "
        f"This run took {elapsed_s:.0f} s of wall time (the machine's 2 cores are shared). {provenance()} Metrics and JSON keys: [docs/evaluation.md](../evaluation.md); every "
        "run's full summary: [suite.json](suite.json).",
        "",
        "Run names are `rig-scenario-preset-calibration[-merge/-noflip]`; merge is weighted unless the name says "
        "`table`. The reference sensor is the engine's world anchor (its first reference). The engine takes out "
        "the trackers' bias along the viewing ray as much as the preset has (typical 20 mm, ideal 0; the real "
        "recording the hub's default, 20 mm). Single sensors are scored alone: their own skeleton (ray bias taken "
        "out likewise) through their true extrinsics, without flip repair; \"best single\" is an oracle choosing "
        "the sensor with the lowest error in each frame. Accuracy figures leave out the first 2 s.",
        "",
        "## Headline figures",
        "",
        *_headline(results, kmt),
        "",
        "## Issue 7's targets",
        "",
        markdown_table(["target", "run", "measured", "verdict"], _issue7_targets(results)),
        "",
        "## Accuracy against ground truth",
        "",
        "MPJPE in mm (fused, reference sensor alone, best single sensor per frame), PCK at 10 cm of the fused result "
        "in %, the face-on ratio fused / reference, the reliability range (fused and reference alone: every 10 deg yaw "
        "bin at most 1.5 x the reference's face-on MPJPE and no mirrored frame), mirrored fused frames, jitter "
        "(mean joint acceleration, m/s^2; the true motion's is about 8), bone-length std (mm), person id swaps, ticks "
        "with more fused persons than actors (ghosts).",
        "",
        markdown_table(["run", "fused", "ref", "best", "PCK", "face-on", "range fused", "range ref", "mirrored",
                        "jitter", "bone std", "id swaps", "ghosts"], _accuracy_rows(runs, results)),
        "",
        "The paper's modelling test (5.3), the largest actor yaw at which tracking stays reliable, is the half "
        "width of these ranges: the paper reports 30 deg for one sensor and 80 deg for its fused rig.",
        "",
        "## Calibration",
        "",
        "Per non-anchor sensor: final state, time to the first LOCKED state (s), time until the error reaches the "
        "target (typical 1 deg / 50 mm, ideal 0.05 deg / 1 mm) and holds to the end (s), the worst error from 2 s on "
        "(deg / mm; 3 s after a bump spared), the final error, after a bump the re-lock time (s), and what the first "
        "2 s of data allow: one rigid fit (Kabsch) of every joint the sensor and the anchor both track in those 2 s, "
        "from the views whose labels are right (the ground truth says which are mirrored, which the engine must find "
        "out), its error in deg / mm ('no common view': never an unmirrored view of an actor at the same time as "
        "the anchor; the engine places such a sensor through the others), and for a sensor bumped the same fit of "
        "the 3 s after the bump onto the unmoved sensor with the most joints in common. The fits weigh every "
        "joint alike, side views and guesses too: a reference for what those seconds hold, not a bound (a fit "
        "weighting each joint by its expected error could do better).",
        "",
        markdown_table(["run", "sensor", "state", "lock", "on target", "worst deg", "worst mm", "final deg",
                        "final mm", "re-lock", "batch fit 2 s", "batch fit 3 s after bump"],
                       _calibration_rows(runs, results)),
        "",
        "## The paper's metric (5.1)",
        "",
        "Percent error of the joint-to-root distances of a child sensor's skeleton synced into the reference's frame "
        "with the true extrinsics (B, the paper's input-time calibration) and with the runtime calibration (C), "
        "against the reference sensor's skeleton (as the paper) and against the true skeleton; the mean over the "
        "first 100 frames from the time C exists (from s).",
        "",
        markdown_table(["run", "child", "B vs ref %", "C vs ref %", "B vs truth %", "C vs truth %", "from s"],
                       _paper_rows(runs, results)),
        "",
    ]
    if kmt is not None:
        s = kmt.summary
        known = s["known_transform"]
        parts += [
            "## KinectMultiTrack: two real Kinect v2, a known transform on the side one",
            "",
            "`mocap_node/data/kinectmultitrack.jsonl.gz` replayed through the engine with `kmt_front` as the "
            "reference (`mocap-hub eval --replay mocap_node/data/kinectmultitrack.jsonl.gz --potential-references "
            "kmt_front`). The converter moved `kmt_side` by a known rigid transform (yaw -40 deg, pitch 5 deg, "
            "(1.2, 0.1, 0.8) m); the recorder's own registration of the two skeletons was already rough (median "
            "12 cm apart), so the known transform is the truth only up to that. Recovered vs known, in the "
            "reference's frame:",
            "",
            markdown_table(["sensor", "final state", "locked %", "last locked deg / mm", "median locked deg / mm",
                            "final deg / mm", "skeleton fit vs known deg / mm", "engine vs skeleton fit deg / mm"],
                           [[sid, k["final_state"] or "-", fmt((k["locked_fraction"] or 0) * 100, "", 1),
                             f"{fmt(k.get('last_locked_rotation_error_deg'), '', 2)} / {fmt(k.get('last_locked_translation_error_mm'), '', 0)}",
                             f"{fmt(k.get('median_locked_rotation_error_deg'), '', 2)} / {fmt(k.get('median_locked_translation_error_mm'), '', 0)}",
                             f"{fmt(k['final_rotation_error_deg'], '', 2)} / {fmt(k['final_translation_error_mm'], '', 0)}",
                             f"{fmt(k.get('skeleton_fit_vs_known', {}).get('rotation_error_deg'), '', 2)} / "
                             f"{fmt(k.get('skeleton_fit_vs_known', {}).get('translation_error_mm'), '', 0)}",
                             f"{fmt(k.get('engine_vs_skeleton_fit', {}).get('median_locked_rotation_error_deg'), '', 2)} / "
                             f"{fmt(k.get('engine_vs_skeleton_fit', {}).get('median_locked_translation_error_mm'), '', 0)}"]
                            for sid, k in known.items()]),
            "",
            "\"Skeleton fit\" is an oracle for what the data supports: one rigid fit (Kabsch, refitted without the "
            "worst 20 % of joints) of the side Kinect's tracked joints onto the front one's over every paired frame "
            "of the file. Where it is far from the known transform, the recorded skeletons themselves disagree with "
            "it (the recorder's rough registration), and no calibration from these skeletons can recover it better.",
            "",
            "A rotation error about the person moves the sensor's estimated origin by the error times the distance "
            "(about 2 m here), so the translation error at the sensor is large even where the skeletons agree.",
            "",
            "![extrinsics over time](kinectmultitrack-extrinsics.png)",
            "",
        ]
    agreement = [r for run in runs if run.scenario == "turntable" and run.calibration == "robust" and run.preset == "typical"
                 and run.merge == "weighted" and run.flip_repair for r in _agreement_rows(run.key, results[run.key].summary)]  # fmt: skip
    if kmt is not None:
        agreement += _agreement_rows("kinectmultitrack", kmt.summary)
    parts += [
        "## Without ground truth",
        "",
        "Agreement: median distance of each sensor's (flip-repaired) joints to the fused skeleton (mm); left/right "
        "kept: how often its left/right fits the fused skeleton's better than swapped (%); the wander of its "
        "estimated extrinsics once locked (RMS deg / mm); the fused skeleton's bone-length std (mm) and jitter.",
        "",
        markdown_table(["run", "sensor", "agreement mm", "left/right %", "wander deg", "wander mm", "bone std",
                        "jitter"], agreement),
        "",
        "## Cost per stage (ms, p50 / p99 per tick, inside eval on a shared 2-core machine)",
        "",
        markdown_table(["run", *STAGES], _cost_rows(runs, results)),
        "",
        "## Plots",
        "",
    ]
    for run in runs:
        if run.plots:
            parts += [f"### {run.key}", ""]
            for kind, title in (("yaw", "MPJPE per 10 deg yaw bin"), ("calibration", "calibration error over time"),
                                ("paper-5-1", "the paper's 5.1 metric per frame"), ("mpjpe", "MPJPE per frame")):  # fmt: skip
                parts += [f"![{title}]({run.key}-{kind}.png)", ""]
    return "\n".join(parts)
