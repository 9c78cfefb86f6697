"""The ablation's best model, ready to ship: OUT/best_model/best.pt, model_card.md and model_card.json.

Selection (the rule the published ablation reads its winner by, docs/results/ablation.md): the variant with
the lowest time to finish, all its seeds' episodes pooled and averaged over the densities; a variant with an
ego-fault collision ranks after every variant without one. Within that variant, the seed whose own time to
finish, averaged over the densities, is lowest. Its best.pt is copied without the optimiser state and the
training curves (an empty optimiser state: it evaluates, it does not resume; torch weights_only-loadable,
no pickled objects).

The card says how the model was made and what it does, all read from the run: the dataset's `hwysim collect`
command (from its manifest), the `hwysim train` command, the validation record of best.pt, and the closed-loop
row of that seed's evaluation (per density, the mean per episode of every metric `hwysim eval` reported) with
the `hwysim eval` command that reproduces it on best_model/best.pt. model_card.json holds the same as data
(tests/model_card_check.py reruns the command and compares).

Shipping a model (the repository's models/small) copies such a folder and points its card's command there:

    python -m planner.model_card ABLATION/best_model models/small
"""
from __future__ import annotations

import argparse
import hashlib
import json
import shlex
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from hwysim.atomic import write_bytes_atomic, write_text_atomic
from planner.ablation import _decision_argv, _eval_common, run_name, runs_of, train_argv
from planner.checkpoint import save_checkpoint

BEST_MODEL_DIR = "best_model"
CARD_METRICS = ("time_to_finish_s", "speed_diff_mps", "left_overtake_ratio", "completed", "mean_speed_mps",
                "right_passes", "keep_right_violation_share", "collision", "ego_fault", "left_lane_changes",
                "right_lane_changes", "ta_failures")  # per-episode means, the columns of table.md
VALIDATION_KEYS = ("val_lc0_macro_f1", "val_lc_macro_f1", "val_lc0_precision_left", "val_lc0_precision_right",
                   "val_lc0_recall_left", "val_lc0_recall_right", "val_event_both_f1", "val_speed0_mae",
                   "val_speed_mae", "val_ade", "val_fde", "val_car_network_mae", "val_score")


def closed_loop_row(episodes: list[dict], densities) -> dict:
    """{density (str, "%g"): {metric: mean over the density's episodes}} of hwysim eval's per-episode rows."""
    row = {}
    for density in densities:
        rows = [r for r in episodes if float(r["density"]) == float(density)]
        means = {}
        for metric in CARD_METRICS:
            values = [float(r[metric]) for r in rows if r.get(metric) is not None]
            if any(metric in r for r in rows):
                means[metric] = float(np.mean(values)) if values else None
        means["episodes"] = len(rows)
        row[f"{float(density):g}"] = means
    return row


def _seed_time(episodes: list[dict], densities) -> float:
    """Time to finish averaged over the densities (each the mean of the density's finished episodes)."""
    row = closed_loop_row(episodes, densities)
    values = [row[f"{float(d):g}"].get("time_to_finish_s") for d in densities]
    return float(np.mean(values)) if values and None not in values else float("inf")


def select_best(settings, episodes: dict) -> tuple[str, int]:
    """(variant, seed) by the rule above; episodes: {(variant, seed): hwysim eval's per-episode rows}."""
    ranking = []
    for variant in settings.variants:
        pooled = [r for (v, _), eps in episodes.items() if v == variant for r in eps]
        ego_faults = sum(int(bool(r.get("ego_fault"))) for r in pooled)
        ranking.append((ego_faults > 0, _seed_time(pooled, settings.densities), variant))
    variant = min(ranking)[2]
    seeds = [s for v, s in runs_of(settings) if v == variant]
    seed = min(seeds, key=lambda s: (_seed_time(episodes[(variant, s)], settings.densities), s))
    return variant, seed


def shown_path(path) -> str:
    """`path` as a card shows it: relative to the working directory when it lies inside it (the ablation keeps
    its dataset's path absolute, so that it resumes from anywhere; a card is read on other machines)."""
    path = Path(path)
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def collect_command(data: Path) -> str:
    """The `hwysim collect` command of the dataset, rebuilt from its manifest's config."""
    config = json.loads((Path(data) / "manifest.json").read_text())["config"]
    argv = ["hwysim", "collect", "--out", shown_path(data)]
    for key in ("track", "episodes", "steps_per_episode", "seed", "density_min", "density_max",
                "episodes_per_shard", "augment_steps"):
        if key in config:
            argv += ["--" + key.replace("_", "-"), f"{config[key]:g}" if isinstance(config[key], float)
                     else str(config[key])]
    if config.get("label_signalling"):
        argv.append("--label-signalling")
    if config.get("policy"):
        argv += ["--policy", str(config["policy"]), "--beta", f"{config.get('beta', 0.0):g}"]
    return shlex.join(argv)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def write_best_model(settings, out: Path, episodes: dict) -> dict:
    """OUT/best_model/{best.pt, model_card.json, model_card.md} for select_best's run; returns the card."""
    variant, seed = select_best(settings, episodes)
    run = out / "runs" / run_name(variant, seed)
    folder = out / BEST_MODEL_DIR
    folder.mkdir(parents=True, exist_ok=True)
    payload = torch.load(run / "best.pt", weights_only=True, map_location="cpu")
    payload = {**payload, "optimizer_state": {}, "curves": {}}
    payload = {k: v for k, v in payload.items() if k not in ("kind", "format_version")}  # save_checkpoint adds them
    save_checkpoint(folder / "best.pt", payload)
    record = dict(payload["history"][-1])
    eval_argv = ["hwysim", "eval", "--checkpoint", str(folder / "best.pt"), "--out", "eval-best-model",
                 *_eval_common(settings), *_decision_argv(settings)]
    card = {
        "variant": variant, "seed": seed, "preset": settings.preset,
        "selection": "lowest time to finish of the ablation's variants (seeds pooled, mean over densities, no "
                     "ego-fault collision first), then its seed with the lowest time to finish",
        "checkpoint": {"file": "best.pt", "sha256": _sha256(folder / "best.pt"),
                       "bytes": (folder / "best.pt").stat().st_size, "step": int(payload["global_step"]),
                       "source": str(run / "best.pt")},
        "data_command": collect_command(Path(settings.data)),
        "train_command": shlex.join(["hwysim", *train_argv(replace(settings, data=shown_path(settings.data)), out,
                                                          variant, seed)]),
        "validation": {k: record.get(k) for k in VALIDATION_KEYS if k in record},
        "protocol": {"track": settings.track, "episodes": settings.episodes,
                     "densities": [float(d) for d in settings.densities], "seed": settings.eval_seed,
                     "max_steps": settings.eval_max_steps, "envs": settings.eval_envs,
                     "decision_period": float(settings.decision_period), "decision": dict(settings.decision)},
        "eval_command": shlex.join(eval_argv),
        "closed_loop": closed_loop_row(episodes[(variant, seed)], settings.densities),
    }
    write_text_atomic(folder / "model_card.json", json.dumps(card, indent=1, sort_keys=True) + "\n")
    write_text_atomic(folder / "model_card.md", card_md(card))
    return card


def _fmt(value, digits: int = 3) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def card_md(card: dict) -> str:
    densities = list(card["closed_loop"])
    lines = [f"# Model card: {card['variant']} ({card['preset']} preset), seed {card['seed']}", "",
             f"Selected as the {card['selection']}. `best.pt`: step {card['checkpoint']['step']}, "
             f"{card['checkpoint']['bytes']:,} bytes, sha256 `{card['checkpoint']['sha256']}` (no optimiser "
             f"state: it evaluates, it does not resume).", "",
             "## How it was made", "", "Data:", "", "```", card["data_command"], "```", "", "Training:", "",
             "```", card["train_command"], "```", "",
             "## Validation (the training's validation batches, best.pt's record)", "",
             "| metric | value |", "| --- | --- |"]
    lines += [f"| {key[len('val_'):]} | {_fmt(value)} |" for key, value in card["validation"].items()]
    protocol = card["protocol"]
    lines += ["", "## Closed loop", "",
              f"Track `{protocol['track']}`, {protocol['episodes']} episodes per density, seed {protocol['seed']}, "
              f"decision period {protocol['decision_period']:g} s, decision layer {protocol['decision']}; "
              "mean per episode. Reproduce:", "", "```", card["eval_command"], "```", ""]
    metrics = [m for m in CARD_METRICS if m in card["closed_loop"][densities[0]]]
    lines += ["| veh/km | " + " | ".join(metrics) + " |", "|" + " --- |" * (len(metrics) + 1)]
    for density in densities:
        row = card["closed_loop"][density]
        lines.append(f"| {density} | " + " | ".join(_fmt(row[m]) for m in metrics) + " |")
    return "\n".join(lines) + "\n"


def ship_best_model(source: Path, dest: Path) -> dict:
    """Copy SOURCE/{best.pt, model_card.json} (an ablation's best_model) to DEST and rewrite the card's
    `hwysim eval` command to evaluate DEST/best.pt (the card's figures and the checkpoint's bytes unchanged);
    writes DEST/model_card.md anew and returns the card. Refuses a source whose best.pt is not the card's."""
    source, dest = Path(source), Path(dest)
    card = json.loads((source / "model_card.json").read_text())
    data = (source / card["checkpoint"]["file"]).read_bytes()
    if hashlib.sha256(data).hexdigest() != card["checkpoint"]["sha256"]:
        raise ValueError(f"{source / card['checkpoint']['file']} is not the checkpoint its card describes "
                         "(sha256 differs)")
    argv = shlex.split(card["eval_command"])
    argv[argv.index("--checkpoint") + 1] = str(dest / card["checkpoint"]["file"])
    card["eval_command"] = shlex.join(argv)
    dest.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(dest / card["checkpoint"]["file"], data)
    write_text_atomic(dest / "model_card.json", json.dumps(card, indent=1, sort_keys=True) + "\n")
    write_text_atomic(dest / "model_card.md", card_md(card))
    return card


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m planner.model_card",
                                     description="Ship an ablation's best model: copy SOURCE (OUT/best_model) to "
                                                 "DEST with its card's eval command pointing at DEST/best.pt.")
    parser.add_argument("source", type=Path, help="an ablation's best_model folder")
    parser.add_argument("dest", type=Path, help="where to ship it (e.g. models/small)")
    args = parser.parse_args(argv)
    try:
        card = ship_best_model(args.source, args.dest)
    except KeyError as error:
        print(f"model_card: {args.source / 'model_card.json'} lacks the key {error}; is it an ablation's "
              "best_model folder?", file=sys.stderr)
        return 2
    except (OSError, ValueError) as error:
        print(f"model_card: {error}", file=sys.stderr)
        return 2
    print(f"shipped {card['variant']} seed {card['seed']} to {args.dest}; reproduce: {card['eval_command']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
