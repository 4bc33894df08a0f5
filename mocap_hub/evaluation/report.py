"""What an evaluation looks like to a person: the terminal table of one run, its PNG plots (matplotlib, Agg
backend, no display needed), and the helpers the suite's markdown report is built from."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mocap_hub.evaluation.metrics import YawBins
from mocap_hub.evaluation.runner import Evaluation


def fmt(value: Any, unit: str = "", digits: int = 1) -> str:
    """A number for a table: '-' for None/NaN."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int | float):
        return f"{value:.{digits}f}{unit}"
    return str(value)


def _rows_simulation(s: dict[str, Any]) -> list[tuple[str, str]]:
    acc = s["accuracy"]
    rel = s["reliability"]
    rows = [
        ("run", f"{s['input']['rig']} / {s['input']['scenario']} / {s['input']['preset']} / seed {s['input']['seed']}"),
        ("engine", f"calibration {s['input']['engine']['calibration_method']}, merge {s['input']['engine']['merge_mode']}, "
                   f"flip repair {fmt(s['input']['engine']['flip_repair'])}, smoothing {fmt(s['input']['engine']['smoothing'])}, "
                   f"ray bias {fmt(s['input']['engine'].get('ray_bias_mm'), ' mm')}"),
        ("ticks / frames", f"{s['ticks']} / {s['frames']}"),
        ("reference sensor", str(s["reference_sensor"])),
    ]  # fmt: skip
    for name in ("fused", "reference_alone", "best_single"):
        a = acc[name]
        missing = a.get("missing_joints")
        rows.append((f"MPJPE {name}", f"{fmt(a['mpjpe_mm'], ' mm')}  PCK@10cm {fmt(a['pck_10cm'] * 100 if a['pck_10cm'] is not None else None, ' %')}"
                                      f"  joints missing {fmt(missing * 100 if missing is not None else None, ' %', 2)}"))
    groups = acc["fused"]["per_group_mm"]
    rows.append(("MPJPE fused per group", ", ".join(f"{k} {fmt(v)}" for k, v in groups.items()) + " mm"))
    rows.append(("face-on fused / reference", f"{fmt(rel['face_on_fused_mm'], ' mm')} / {fmt(rel['face_on_reference_mm'], ' mm')} "
                                              f"(ratio {fmt(rel['face_on_ratio'], '', 2)})"))  # fmt: skip
    for name in ("fused", "reference_alone"):
        r = rel[name]
        span = "360 deg" if r["full_circle"] else f"[{fmt(r['lo_deg'], '', 0)}, {fmt(r['hi_deg'], '', 0)}] deg"
        rows.append((f"reliability range {name}", f"{span} (+-{fmt(r['half_width_deg'], '', 0)}; bins <= {fmt(r['threshold_mm'], ' mm')})"))
    mir = s["mirrored_frame_rate"]
    rows.append(("mirrored frames fused / reference", f"{fmt(_pct(mir['fused']), ' %', 2)} / {fmt(_pct(mir['reference_alone']), ' %', 2)}"))
    rows.append(("jitter fused / truth", f"{fmt(s['jitter_mps2']['fused'], ' m/s2')} / {fmt(s['jitter_mps2']['truth'], ' m/s2')}"))
    rows.append(("bone-length std", fmt(s["bone_length_std_mm"], " mm", 2)))
    for sid, c in s["calibration"].items():
        tag = " (anchor)" if c["anchor"] else ""
        extra = f", re-lock {fmt(c.get('relock_s'), ' s', 2)}" if "moved_at_s" in c else ""
        rows.append((f"calibration {sid}{tag}",
                     f"{c['final_state']}, lock {fmt(c['time_to_lock_s'], ' s', 2)}, on target {fmt(c['time_to_target_s'], ' s', 2)}, "
                     f"final {fmt(c['final_rotation_error_deg'], ' deg', 2)} / {fmt(c['final_translation_error_mm'], ' mm')}{extra}"))  # fmt: skip
    for sid, p in s["paper_5_1"].items():
        rows.append((f"5.1 root-distance error {sid}",
                     f"B (true) {fmt(p['input_time_B']['mean_100_pct'], ' %', 2)}, C (runtime) {fmt(p['runtime_C']['mean_100_pct'], ' %', 2)} (100 frames)"))  # fmt: skip
    clock = s["clock"]
    rows.append(("alignment time error", f"p50 {fmt(clock['p50_ms'], ' ms', 3)}, p99 {fmt(clock['p99_ms'], ' ms', 3)}, max {fmt(clock['max_ms'], ' ms', 3)}"))
    rows.append(("person id swaps", str(s["id_swaps"])))
    if "extra_person_ticks" in s:  # (simulations only: a replay has no actor count)
        rows.append(("ticks with more persons than actors", str(s["extra_person_ticks"])))
    rows.extend(_rows_without_truth(s))
    return rows


def _pct(value: float | None) -> float | None:
    return None if value is None else value * 100.0


def _rows_without_truth(s: dict[str, Any]) -> list[tuple[str, str]]:
    w = s["without_truth"]
    rows = []
    for sid, a in w["agreement"].items():
        st = w["extrinsics_stability"][sid]
        rows.append((f"agreement {sid}", f"median {fmt(a['median_mm'], ' mm')}, left/right kept {fmt(_pct(a['left_right_consistent']), ' %')}, "
                                         f"extrinsics wander {fmt(st['rotation_std_deg'], ' deg', 3)} / {fmt(st['translation_std_mm'], ' mm')}"))  # fmt: skip
    total = s.get("cost_ms", {}).get("total")
    if total:
        rows.append(("cost per tick", f"p50 {fmt(total['p50_ms'], ' ms', 3)}, p99 {fmt(total['p99_ms'], ' ms', 3)}"))
    return rows


def _rows_replay(s: dict[str, Any]) -> list[tuple[str, str]]:
    w = s["without_truth"]
    rows = [
        ("replay", ", ".join(s["input"]["replay"])),
        ("ticks / frames", f"{s['ticks']} / {s['frames']}"),
        ("reference sensor", str(s["reference_sensor"])),
        ("person coverage", fmt(_pct(w["person_coverage"]), " %")),
        ("bone-length std / jitter", f"{fmt(w['bone_length_std_mm'], ' mm', 2)} / {fmt(w['jitter_mps2'], ' m/s2')}"),
    ]
    for sid, k in s.get("known_transform", {}).items():
        rows.append((f"known transform {sid}",
                     f"error at the last locked tick {fmt(k.get('last_locked_rotation_error_deg'), ' deg', 2)} / "
                     f"{fmt(k.get('last_locked_translation_error_mm'), ' mm')}, median while locked "
                     f"{fmt(k.get('median_locked_rotation_error_deg'), ' deg', 2)} / {fmt(k.get('median_locked_translation_error_mm'), ' mm')}, "
                     f"final ({k['final_state']}) {fmt(k['final_rotation_error_deg'], ' deg', 2)} / {fmt(k['final_translation_error_mm'], ' mm')}"))  # fmt: skip
    for sid, c in s["sensors"].items():
        rows.append((f"calibration {sid}", f"{c['state']}, residual {fmt(c['residual_mm'], ' mm')}"))
    return rows + _rows_without_truth(s)


def format_table(summary: dict[str, Any]) -> str:
    """The terminal table of one run."""
    rows = _rows_simulation(summary) if summary["kind"] == "simulation" else _rows_replay(summary)
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k.ljust(width)}  {v}" for k, v in rows)


# --- plots ------------------------------------------------------------------------------------------------------
def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_evaluation(evaluation: Evaluation, out_dir: str | Path, stem: str = "eval") -> list[Path]:
    """PNG plots of one run into out_dir; returns their paths (stem-yaw.png, stem-calibration.png, ...)."""
    plt = _pyplot()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    series = evaluation.series
    written: list[Path] = []
    if evaluation.summary["kind"] == "simulation":
        bins: dict[str, YawBins] = series["bins"]
        fig, ax = plt.subplots(figsize=(8, 4))
        for name, style in (("fused", "-o"), ("reference_alone", "-s"), ("best_single", "--")):
            b = bins[name]
            ax.plot(b.lo_deg + b.width_deg / 2, b.mpjpe_mm, style, label=name.replace("_", " "), markersize=3)
        ax.axhline(series["threshold_mm"], color="grey", linestyle=":", label="1.5 x face-on reference")
        ax.set_xlabel("actor yaw relative to the reference sensor (deg)")
        ax.set_ylabel("MPJPE (mm)")
        ax.set_xlim(-180, 180)
        ax.legend()
        ax.grid(alpha=0.3)
        written.append(_save(plt, fig, out / f"{stem}-yaw.png"))

        cal = series["calibration"]
        fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
        for k, sid in enumerate(series["sensor_ids"]):
            ax1.plot(series["t_s"], cal["rotation_deg"][:, k], label=sid)
            ax2.plot(series["t_s"], cal["translation_mm"][:, k], label=sid)
        ax1.set_ylabel("rotation error (deg)")
        ax2.set_ylabel("translation error (mm)")
        ax2.set_xlabel("time (s)")
        ax1.set_yscale("symlog", linthresh=0.1)
        ax2.set_yscale("symlog", linthresh=1.0)
        ax1.legend(ncol=4, fontsize=8)
        for a in (ax1, ax2):
            a.grid(alpha=0.3)
        written.append(_save(plt, fig, out / f"{stem}-calibration.png"))

        if series["paper_5_1"]:
            fig, ax = plt.subplots(figsize=(8, 4))
            for sid, bc in series["paper_5_1"].items():
                ax.plot(series["t_s"], bc[0], label=f"{sid} B: true extrinsics", linewidth=0.8)
                ax.plot(series["t_s"], bc[1], label=f"{sid} C: runtime calibration", linewidth=0.8)
            ax.set_xlabel("time (s)")
            ax.set_ylabel("joint-to-root distance error (%)")
            ax.legend(fontsize=8)
            ax.grid(alpha=0.3)
            written.append(_save(plt, fig, out / f"{stem}-paper-5-1.png"))

        fig, ax = plt.subplots(figsize=(8, 3.5))
        ax.plot(series["t_s"], series["fused_frame_mpjpe_mm"], label="fused", linewidth=0.8)
        ax.plot(series["t_s"], series["reference_frame_mpjpe_mm"], label="reference alone", linewidth=0.8)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("MPJPE (mm)")
        ax.legend()
        ax.grid(alpha=0.3)
        written.append(_save(plt, fig, out / f"{stem}-mpjpe.png"))
    else:
        world = series["world"]
        if len(world):
            fig, ax = plt.subplots(figsize=(8, 3.5))
            for k, sid in enumerate(series["sensor_ids"]):
                ax.plot(series["t_s"], world[:, k, :3, 3] * 1000.0, linewidth=0.8)
                ax.plot([], [], label=f"{sid} x, y, z")
            ax.set_xlabel("time (s)")
            ax.set_ylabel("estimated position (mm)")
            ax.legend(fontsize=8)
            ax.grid(alpha=0.3)
            written.append(_save(plt, fig, out / f"{stem}-extrinsics.png"))
    return written


def _save(plt: Any, fig: Any, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def finite_or_nan(value: Any) -> float:
    return float(value) if isinstance(value, int | float) and value is not None else float(np.nan)
