"""Assembling an ablation folder (planner/ablation.py) into table.md, offline.md, results.json and the curves.

table.md    the paper's Table 2 layout: one row per variant (all seeds' episodes pooled: mean ± std over
            episodes and seeds), with --calibrate one more per variant, "<variant> (calibrated)" (each seed's
            best.pt with the bias its calibration found; the biases in results.json's runs), and one per
            reference policy; speed difference, time to finish and left
            overtake ratio at every density; time to finish also with a 95 % bootstrap interval over seeds
            (10,000 resamples of the per-seed means, seeded); then the rules columns (completion, right
            passes, keep-right violations where `hwysim eval` reports them, collisions with ego fault); then
            left and right lane changes and Travel Assist failures per episode (docs/concepts/evaluation.md).
offline.md  the validation metrics of each run's best.pt record (the validation batches its training used),
            mean ± std over seeds: step-0 and all-step lane-change macro-F1, step-0 recall per class and
            precision of left and right (n/a for runs from before the precision existed), speed MAE,
            ADE / FDE and car-network MAE (trained only in the aux variants).
            With --budgets, then the learning-curve table (planner/ablation_curves.py): per variant and
            samples seen, time to finish, lane changes and Travel Assist failures per episode at every density,
            mean over seeds [95 % bootstrap interval over seeds].
results.json  settings, per run (best record, timing), per variant and density the statistics above; with
            --budgets, "learning_curve": every (variant, budget, density) point; "best_model": the card.
curves.png  training loss and validation score of every run, and with --budgets the learning curves against
            samples seen (log x; Pillow; skipped with a note without it).
curves.rrd  the training curves as one Rerun recording, entity <variant>/seed<s>/... (skipped without rerun-sdk).
best_model/ the best variant's checkpoint and model card (planner/model_card.py).
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from hwysim.atomic import write_text_atomic
from planner.ablation import (
    TIMING_NAME, calibrated_eval_folder, calibration_of, reference_policies, run_name, runs_of,
)
from planner.ablation_curves import collect_curves, curve_table_md
from planner.ablation_plots import write_curves_png, write_curves_rrd
from planner.bootstrap import bootstrap_interval
from planner.decision import DecisionSettings
from planner.model_card import write_best_model

MAIN_METRICS = (("speed_diff_mps", "Speed diff (m/s)", 2), ("time_to_finish_s", "Time to finish (s)", 1),
                ("left_overtake_ratio", "Left overtake ratio", 3))
RULE_METRICS = (("completed", "Completed", None), ("mean_speed_mps", "Mean speed (m/s)", 2),
                ("right_passes", "Right passes", 2),
                ("keep_right_violation_share", "Keep-right violation share", 3), ("collision", "Collisions", None),
                ("ego_fault", "Ego fault", None))
LANE_CHANGE_METRICS = (("left_lane_changes", "Left lane changes", 1), ("right_lane_changes", "Right lane changes", 1),
                       ("ta_failures", "Travel Assist failures", 1))  # per episode
OFFLINE_METRICS = (("val_lc0_macro_f1", "macro-F1 (step 0)", 3), ("val_lc_macro_f1", "macro-F1 (5 steps)", 3),
                   ("val_lc0_recall_keep", "recall keep", 3), ("val_lc0_recall_left", "recall left", 3),
                   ("val_lc0_recall_right", "recall right", 3), ("val_lc0_recall_transition", "recall transition", 3),
                   ("val_lc0_precision_left", "precision left", 3), ("val_lc0_precision_right", "precision right", 3),
                   ("val_speed0_mae", "speed MAE step 0 (m/s)", 2), ("val_speed_mae", "speed MAE (m/s)", 2),
                   ("val_ade", "ADE (m)", 2), ("val_fde", "FDE (m)", 2),
                   ("val_car_network_mae", "car-network MAE (m)", 2))


def calibrated_label(variant: str) -> str:
    """The table row of a variant's runs evaluated with their calibrated biases (ablation --calibrate)."""
    return f"{variant} (calibrated)"


def _stats(values) -> dict:
    values = np.asarray([v for v in values if v is not None], np.float64)
    return {"mean": float(values.mean()) if values.size else None,
            "std": float(values.std()) if values.size else None, "n": int(values.size)}


def _episodes(path: Path) -> list[dict]:
    return json.loads((path / "results.json").read_text())["episodes"]


def _checkpoint(path: Path) -> dict:
    return torch.load(path, weights_only=True, map_location="cpu")


def collect(settings, out: Path) -> dict:
    """Everything the reports need, as plain JSON-able data."""
    densities = [float(d) for d in settings.densities]
    timing = json.loads((out / TIMING_NAME).read_text()) if (out / TIMING_NAME).is_file() else {}
    runs, rows = [], {}
    for variant, seed in runs_of(settings):
        folder = out / "runs" / run_name(variant, seed)
        best = _checkpoint(folder / "best.pt")
        last = _checkpoint(folder / "checkpoint.pt")
        record = dict(best["history"][-1])
        runs.append({"variant": variant, "seed": seed, "best_step": int(best["global_step"]),
                     "steps": int(last["global_step"]), "best_record": record,
                     "train_seconds": timing.get(f"train/{folder.name}"),
                     "eval_seconds": timing.get(f"eval/{folder.name}"),
                     "history": [dict(r) for r in last["history"]],
                     "curves": {k: v.tolist() for k, v in last.get("curves", {}).items()}})
        rows.setdefault(variant, {})[seed] = _episodes(folder / "eval")
    if settings.calibrate:  # each best.pt again with its calibrated bias: a row per variant after the variants'
        for (variant, seed), run in zip(runs_of(settings), runs):
            run["calibrated_bias"] = float(calibration_of(out, variant, seed)["bias"])
            rows.setdefault(calibrated_label(variant), {})[seed] = _episodes(
                calibrated_eval_folder(out, variant, seed))
    for policy in reference_policies():
        rows.setdefault(policy, {})[None] = _episodes(out / "reference" / policy)
    summary = []
    for name, by_seed in rows.items():
        for density in densities:
            entry = {"policy": name, "density": density, "seeds": [s for s in by_seed if s is not None]}
            for metric, _, _ in MAIN_METRICS + RULE_METRICS + LANE_CHANGE_METRICS:
                pooled = [r.get(metric) for eps in by_seed.values() for r in eps if r["density"] == density]
                if not any(metric in r for eps in by_seed.values() for r in eps):
                    continue  # a column this `hwysim eval` does not report
                entry[metric] = _stats([float(v) if v is not None else None for v in pooled])
                per_seed = [_stats([r.get(metric) for r in eps if r["density"] == density])["mean"]
                            for s, eps in by_seed.items() if s is not None]
                entry[metric]["seed_means"] = per_seed
                if metric == "time_to_finish_s":
                    entry[metric]["ci95_over_seeds"] = bootstrap_interval(per_seed)
            entry["episodes"] = sum(1 for eps in by_seed.values() for r in eps if r["density"] == density)
            summary.append(entry)
    episodes = {(v, s): eps for v, by_seed in rows.items() for s, eps in by_seed.items() if s is not None}
    return {"densities": densities, "runs": runs, "summary": summary, "timing": timing, "episodes": episodes,
            "learning_curve": collect_curves(settings, out)}


def _cell(stat: dict | None, digits, percent: bool = False) -> str:
    if stat is None or stat["mean"] is None:
        return "n/a"
    if percent:
        return f"{stat['mean']:.0%}"
    return f"{stat['mean']:.{digits}f} ± {stat['std']:.{digits}f}"


def _expectile_note(settings) -> str:
    """", speed loss expectile 0.25" where the runs did not train on the MSE (0.5), else nothing."""
    tau = float(settings.speed_expectile)
    return "" if tau == 0.5 else f", speed loss expectile {tau:g}"


def _training_and_decision_note(settings) -> str:
    """", class weights X" and, where not the defaults, the models' decision period and decision layer."""
    note = f", class weights {settings.class_weights}"
    if float(settings.decision_period) != 0.1:
        note += f", decision period {float(settings.decision_period):g} s"
    changed = {k: v for k, v in settings.decision.items() if v != getattr(DecisionSettings(), k)}
    if changed:
        note += ", decision layer " + ", ".join(f"{k} {v:g}" for k, v in changed.items())
    return note


def table_md(data: dict, settings) -> str:
    densities = data["densities"]
    by_key = {(e["policy"], e["density"]): e for e in data["summary"]}
    names = list(dict.fromkeys(e["policy"] for e in data["summary"]))
    d_text = " / ".join(f"{d:g}" for d in densities)
    lines = [f"Closed loop on `{settings.track}`, {settings.episodes} episodes per density ({d_text} veh/km), "
             f"{settings.seeds} training seed(s) per variant ({settings.preset} preset, {settings.samples:,} samples "
             f"seen per run{_expectile_note(settings)}{_training_and_decision_note(settings)}); "
             f"mean ± std over episodes and seeds; "
             f"[95 % bootstrap interval over seeds].", ""]
    header = ["Policy"] + [f"{label} @ {d:g}" for _, label, _ in MAIN_METRICS for d in densities]
    lines += ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    for name in names:
        cells = [name]
        for metric, _, digits in MAIN_METRICS:
            for d in densities:
                stat = by_key.get((name, d), {}).get(metric)
                text = _cell(stat, digits)
                if metric == "time_to_finish_s" and stat and stat.get("ci95_over_seeds"):
                    low, high = stat["ci95_over_seeds"]
                    text += f" [{low:.1f}, {high:.1f}]"
                cells.append(text)
        lines.append("| " + " | ".join(cells) + " |")
    for metrics in (RULE_METRICS, LANE_CHANGE_METRICS):
        lines += _per_density_table(data["summary"], by_key, names, densities, metrics)
    if data.get("learning_curve"):
        lines += ["", curve_table_md(data["learning_curve"], densities).rstrip("\n")]
    return "\n".join(lines) + "\n"


def _per_density_table(summary, by_key, names, densities, metrics) -> list[str]:
    """A blank line and one table of `metrics` at every density, with the columns `hwysim eval` reported."""
    present = [m for m in metrics if any(m[0] in e for e in summary)]
    if not present:
        return []
    header = ["Policy"] + [f"{label} @ {d:g}" for _, label, _ in present for d in densities]
    lines = ["", "| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    for name in names:
        cells = [name]
        for metric, _, digits in present:
            for d in densities:
                stat = by_key.get((name, d), {}).get(metric)
                if metric in ("collision", "ego_fault"):  # counts over all episodes
                    cells.append("n/a" if stat is None else f"{round(stat['mean'] * stat['n'])}")
                else:
                    cells.append(_cell(stat, digits, percent=metric == "completed"))
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def offline_md(data: dict) -> str:
    variants = list(dict.fromkeys(r["variant"] for r in data["runs"]))
    header = ["Variant"] + [label for _, label, _ in OFFLINE_METRICS]
    lines = ["Validation metrics of each run's best.pt (its training's validation batches), mean ± std over seeds.",
             "", "| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    for variant in variants:
        records = [r["best_record"] for r in data["runs"] if r["variant"] == variant]
        cells = [variant]
        for key, _, digits in OFFLINE_METRICS:
            stat = _stats([rec.get(key) for rec in records])
            cells.append(_cell(stat, digits))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _write_text(path: Path, text: str) -> None:
    write_text_atomic(path, text)


def write_reports(settings, out: Path) -> dict:
    """Write table.md, offline.md, results.json, curves.png and curves.rrd; returns {"png": bool, "rrd": bool}."""
    data = collect(settings, out)
    card = write_best_model(settings, out, data["episodes"])
    _write_text(out / "table.md", table_md(data, settings))
    _write_text(out / "offline.md", offline_md(data))
    results = {"settings": asdict(settings), "summary": data["summary"], "timing": data["timing"],
               "runs": [{k: v for k, v in r.items() if k not in ("history", "curves")} for r in data["runs"]],
               "best_model": card}
    if data["learning_curve"]:
        results["learning_curve"] = data["learning_curve"]
    _write_text(out / "results.json", json.dumps(_finite(results), indent=1, sort_keys=True) + "\n")
    return {"png": write_curves_png(out / "curves.png", data["runs"], data["learning_curve"], data["densities"]),
            "rrd": write_curves_rrd(out / "curves.rrd", data["runs"])}


def _finite(value):
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value
