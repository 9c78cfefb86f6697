"""`hwysim ablation`: every variant x seed trained on one dataset with one budget, then the Table 2 protocol;
with --budgets, also the learning curves (every run evaluated at several numbers of samples seen).

    hwysim ablation --data DATA --out DIR [--variants all] [--seeds 3] [--preset small] [--samples N] ...
    hwysim ablation --data DATA --out DIR --budgets 250000,500000,1000000,2000000 ...   # learning curves
    hwysim ablation --data DATA --out DIR --print-commands    # per-run commands for a scheduler, nothing run
    hwysim ablation --out DIR                                 # only assemble (every run trained and evaluated)

Layout of DIR (every step is what a plain `hwysim` command does; this driver calls the same functions in this
process, planner.train.train and hwysim.eval_protocol.evaluate_into, with the settings the printed argv give):
    ablation.json                  the settings (written first; later calls with --out alone read them)
    runs/<variant>-seed<s>/        `hwysim train --max-steps ceil(samples / batch) ...`: checkpoint.pt, best.pt, ...
    runs/<variant>-seed<s>/eval/   `hwysim eval --checkpoint .../best.pt ...`: results.json, table.md
    with --budgets B1,...,Bn (samples seen; --samples is then Bn):
    runs/<variant>-seed<s>/snapshots/samples-<B>.pt    the same run's checkpoint after B samples (`hwysim train
                                   --snapshot-samples B1,...,Bn`: one run per variant x seed, trained to Bn in
                                   stages with its exact resume; planner/train_snapshots.py)
    runs/<variant>-seed<s>/eval-samples-<B>/   `hwysim eval --checkpoint .../snapshots/samples-<B>.pt ...`
    with --calibrate:
    runs/<variant>-seed<s>/calibration/      `hwysim calibrate --checkpoint .../best.pt --track train ...`:
                                   calibration.json, table.md (the bias that brings its lane changes to the
                                   expert's on the training track; planner/calibration.py)
    runs/<variant>-seed<s>/eval-calibrated/  `hwysim eval --checkpoint .../best.pt --decision-bias-from
                                   .../calibration/calibration.json ...`
    reference/<policy>/            `hwysim eval --policy <policy> ...` for every built-in policy of `hwysim eval`
    table.md, offline.md, results.json, curves.png, curves.rrd   (planner/ablation_report.py)
    best_model/                    the best variant's best seed: best.pt without the optimiser state, and
                                   model_card.md / model_card.json (planner/model_card.py)
    timing.json                    wall seconds of every step this driver ran

Every training run gets --class-weights, every evaluation of a model the --decision-period and --decision-*
flags (the decision layer, planner/decision.py); all of them are in ablation.json.

Resume. A run is finished when its checkpoint.pt has reached the step budget (and, with --budgets, every
snapshot exists); an unfinished one continues with `--resume` (exact, planner/train.py); a folder without
checkpoint.pt starts afresh. An evaluation is finished
when its results.json exists. So a killed ablation, started again with the same command, redoes only what
was not finished. The same command with more --variants or --seeds (every other setting the same) grows the
folder: its finished runs are kept and only the new ones trained and evaluated.
"""
from __future__ import annotations

import json
import math
import shlex
import shutil
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from types import SimpleNamespace

import torch
from tqdm import tqdm

from hwysim.atomic import remove_stale_temporaries, write_text_atomic
from hwysim.commands.decision_flags import decision_argv
from hwysim.commands.estimates import ESTIMATES
from hwysim.errors import ConfigError
from hwysim.eval_protocol import BUILTIN_POLICIES, evaluate_into
from hwysim.track import load_track
from planner.decision import DecisionSettings
from planner.train import TrainOptions, train
from planner.train_snapshots import snapshot_path, train_with_snapshots

SETTINGS_NAME = "ablation.json"
TIMING_NAME = "timing.json"
CALIBRATION_TRACK = "train"  # --calibrate: where the bias is tuned (never the evaluation track)
ALL_VARIANTS = ("mlp", "transformer", "transformer_aux", "transformer_swap", "swap_aux")  # planner.model.VARIANTS


def reference_policies() -> list[str]:
    """The built-in policies of `hwysim eval --policy` (hwysim.eval_protocol.BUILTIN_POLICIES), each a reference row."""
    return list(BUILTIN_POLICIES)


@dataclass
class AblationSettings:
    data: str
    variants: list
    seeds: int = 3
    preset: str = "small"
    samples: int = 250_000  # samples seen per run (every run the same)
    batch_size: int = 256
    lr: float = 1e-4
    bezier_weight: float = 1.0
    val_every: int | None = None  # None: 5 validations per run
    val_batches: int = 16  # validation batches per validation (16 x 256 = 4,096 samples)
    workers: int = 0
    speed_target: str = "set"
    precision: str = "fp32"  # hwysim train --precision (an ablation.json from before the flag is fp32)
    speed_expectile: float = 0.5  # hwysim train --speed-expectile (before the flag: 0.5, the MSE)
    episodes: int = 50  # per density
    densities: list = None
    eval_seed: int = 0
    eval_envs: int = 150
    eval_max_steps: int = 20_000
    track: str = "eval"
    class_weights: str = "inverse-frequency"  # hwysim train --class-weights (an ablation.json from before the
    # flag was trained with this, the trainer's default then)
    decision_period: float = 0.1  # [s] hwysim eval --decision-period of every model evaluation
    decision: dict = None  # planner.decision.DecisionSettings fields (hwysim eval --decision-*); None: defaults
    budgets: list = None  # samples seen at which every run is evaluated (learning curves); None: only --samples
    calibrate: bool = False  # hwysim ablation --calibrate: each best.pt also calibrated (planner/calibration.py)
    calibration_episodes: int = 10  # per density and candidate bias, on CALIBRATION_TRACK
    calibration_target: float = 1.0  # hwysim calibrate --target-ratio: lane changes / the expert's to reach

    def __post_init__(self) -> None:
        # every field filled in: a new ablation's defaults, or a stored one's parts (those added later: off)
        stored = self.decision
        self.decision = (DecisionSettings.from_dict(stored) if stored else DecisionSettings()).to_dict()
        if self.budgets is not None:
            self.budgets = [int(b) for b in self.budgets]
            self.samples = max(self.budgets)  # the runs train to the largest budget

    @property
    def max_steps(self) -> int:
        return int(math.ceil(self.samples / self.batch_size))

    @property
    def decision_settings(self) -> DecisionSettings:
        return DecisionSettings(**self.decision)

    @property
    def validation_every(self) -> int:
        return self.val_every or max(1, self.max_steps // 5)

    @classmethod
    def from_dict(cls, data: dict) -> "AblationSettings":
        if "decision" not in data:  # an ablation.json from before the decision layer: its models ran the argmax
            data = {**data, "decision": DecisionSettings.argmax().to_dict()}
        return cls(**data)


def run_name(variant: str, seed: int) -> str:
    return f"{variant}-seed{seed}"


def runs_of(settings: AblationSettings) -> list[tuple[str, int]]:
    return [(variant, seed) for variant in settings.variants for seed in range(settings.seeds)]


def train_argv(settings: AblationSettings, out: Path, variant: str, seed: int, resume: bool = False) -> list[str]:
    argv = ["train", "--data", settings.data, "--out", str(out / "runs" / run_name(variant, seed)),
            "--model", variant, "--preset", settings.preset, "--seed", str(seed),
            "--batch-size", str(settings.batch_size), "--lr", repr(float(settings.lr)),
            "--bezier-weight", repr(float(settings.bezier_weight)),
            "--max-steps", str(settings.max_steps),
            "--epochs", "1000000", "--val-every", str(settings.validation_every),
            "--limit-val-batches", str(settings.val_batches), "--workers", str(settings.workers),
            "--speed-target", settings.speed_target, "--speed-expectile", repr(float(settings.speed_expectile)),
            "--precision", settings.precision, "--class-weights", settings.class_weights, "--no-progress"]
    if settings.budgets is not None:
        argv += ["--snapshot-samples", ",".join(str(b) for b in settings.budgets)]
    return argv + (["--resume"] if resume else [])


def train_options(settings: AblationSettings, out: Path, variant: str, seed: int, resume: bool = False) -> TrainOptions:
    """What `hwysim train` builds from train_argv(settings, out, variant, seed, resume); the other options keep
    the command's defaults."""
    return TrainOptions(
        data=settings.data, out=str(out / "runs" / run_name(variant, seed)), model=variant, preset=settings.preset,
        seed=seed, batch_size=settings.batch_size, lr=float(settings.lr), bezier_weight=float(settings.bezier_weight),
        max_steps=settings.max_steps, epochs=1_000_000, val_every=settings.validation_every,
        limit_val_batches=settings.val_batches, workers=settings.workers, speed_target=settings.speed_target,
        speed_expectile=float(settings.speed_expectile), precision=settings.precision,
        class_weights=settings.class_weights, progress=False, resume="auto" if resume else None)


def _train(settings: AblationSettings, out: Path, variant: str, seed: int, resume: bool) -> None:
    """One run, as `hwysim train` with train_argv runs it (its memory estimate first)."""
    ESTIMATES["train"](SimpleNamespace(batch_size=settings.batch_size, workers=settings.workers))
    options = train_options(settings, out, variant, seed, resume)
    if settings.budgets is None:
        train(options)
    else:
        train_with_snapshots(options, settings.budgets)


def _calibrate(settings: AblationSettings, out: Path, variant: str, seed: int) -> None:
    """`hwysim calibrate` with calibrate_argv's settings (planner/calibration.py), in this process."""
    from planner.calibration import calibrate_bias, write_calibration

    base = replace(settings.decision_settings, bias_left=0.0, bias_right=0.0)
    result = calibrate_bias(load_track(CALIBRATION_TRACK), str(out / "runs" / run_name(variant, seed) / "best.pt"),
                            base, settings.densities, settings.calibration_episodes, settings.eval_seed,
                            target_ratio=float(settings.calibration_target),
                            decision_period=float(settings.decision_period))
    write_calibration(calibration_folder(out, variant, seed), result, float(settings.decision_period))


def _evaluate(settings: AblationSettings, folder: Path, policy: str, progress: bool, bias: float | None = None) -> None:
    """`hwysim eval --policy POLICY --out FOLDER` (or --checkpoint PATH) with the settings' protocol (its episode
    count and memory estimate first); bias: both change-logit biases instead of the settings' (a calibration's)."""
    densities = ",".join(f"{d:g}" for d in settings.densities)
    ESTIMATES["eval"](SimpleNamespace(episodes=settings.episodes, densities=densities, track=settings.track,
                                      envs=settings.eval_envs))
    evaluate_into(folder, load_track(settings.track), [policy], settings.densities, settings.episodes,
                  settings.eval_seed, settings.eval_max_steps, settings.eval_envs,
                  decision_period=float(settings.decision_period), progress=progress,
                  decision=settings.decision_settings if bias is None else
                  replace(settings.decision_settings, bias_left=bias, bias_right=bias))


def _eval_common(settings: AblationSettings) -> list[str]:
    return ["--episodes", str(settings.episodes), "--densities", ",".join(f"{d:g}" for d in settings.densities),
            "--seed", str(settings.eval_seed), "--envs", str(settings.eval_envs), "--max-steps",
            str(settings.eval_max_steps), "--track", settings.track]


def _decision_argv(settings: AblationSettings) -> list[str]:
    """--decision-period and every --decision-* flag with the settings' value (hwysim/commands/decision_flags.py)."""
    return ["--decision-period", repr(float(settings.decision_period)), *decision_argv(settings.decision)]


def eval_argv(settings: AblationSettings, out: Path, variant: str, seed: int, progress: bool = False) -> list[str]:
    run = out / "runs" / run_name(variant, seed)
    argv = ["eval", "--checkpoint", str(run / "best.pt"), "--out", str(run / "eval"), *_eval_common(settings),
            *_decision_argv(settings)]
    return argv + ([] if progress else ["--no-progress"])


def budgets_of(settings: AblationSettings) -> list[int]:
    """The learning curve's budgets (samples seen); empty for a single-budget ablation."""
    return list(settings.budgets or [])


def curve_eval_folder(out: Path, variant: str, seed: int, budget: int) -> Path:
    return out / "runs" / run_name(variant, seed) / f"eval-samples-{int(budget)}"


def curve_eval_argv(settings: AblationSettings, out: Path, variant: str, seed: int, budget: int,
                    progress: bool = False) -> list[str]:
    """`hwysim eval` of the run's snapshot after `budget` samples, on the same protocol and decision layer."""
    run = out / "runs" / run_name(variant, seed)
    argv = ["eval", "--checkpoint", str(snapshot_path(run, budget)), "--out",
            str(curve_eval_folder(out, variant, seed, budget)), *_eval_common(settings), *_decision_argv(settings)]
    return argv + ([] if progress else ["--no-progress"])


def calibration_folder(out: Path, variant: str, seed: int) -> Path:
    return out / "runs" / run_name(variant, seed) / "calibration"


def calibrated_eval_folder(out: Path, variant: str, seed: int) -> Path:
    return out / "runs" / run_name(variant, seed) / "eval-calibrated"


def calibrate_argv(settings: AblationSettings, out: Path, variant: str, seed: int) -> list[str]:
    """`hwysim calibrate` of the run's best.pt on CALIBRATION_TRACK with the settings' densities, seed, decision
    period and decision layer (its bias is what is searched)."""
    run = out / "runs" / run_name(variant, seed)
    layer = list(decision_argv(settings.decision))
    for flag in ("--decision-bias-left", "--decision-bias-right"):  # searched, not given
        at = layer.index(flag)
        del layer[at:at + 2]
    return ["calibrate", "--checkpoint", str(run / "best.pt"), "--out", str(calibration_folder(out, variant, seed)),
            "--track", CALIBRATION_TRACK, "--densities", ",".join(f"{d:g}" for d in settings.densities),
            "--episodes", str(settings.calibration_episodes), "--seed", str(settings.eval_seed),
            "--target-ratio", repr(float(settings.calibration_target)),
            "--decision-period", repr(float(settings.decision_period)), *layer, "--no-progress"]


def calibrated_eval_argv(settings: AblationSettings, out: Path, variant: str, seed: int,
                         progress: bool = False) -> list[str]:
    """`hwysim eval` of the run's best.pt with the bias its calibration found (the rest of the layer as the
    settings say)."""
    run = out / "runs" / run_name(variant, seed)
    calibration = calibration_folder(out, variant, seed) / "calibration.json"
    argv = ["eval", "--checkpoint", str(run / "best.pt"), "--out", str(calibrated_eval_folder(out, variant, seed)),
            *_eval_common(settings), *_decision_argv(settings), "--decision-bias-from", str(calibration)]
    return argv + ([] if progress else ["--no-progress"])


def calibration_of(out: Path, variant: str, seed: int) -> dict:
    return json.loads((calibration_folder(out, variant, seed) / "calibration.json").read_text())


def reference_argv(settings: AblationSettings, out: Path, policy: str, progress: bool = False) -> list[str]:
    argv = ["eval", "--policy", policy, "--out", str(out / "reference" / policy), *_eval_common(settings)]
    return argv + ([] if progress else ["--no-progress"])


def run_finished(settings: AblationSettings, run: Path) -> bool:
    """True when run/checkpoint.pt has reached the step budget (and best.pt exists)."""
    if not (run / "checkpoint.pt").is_file() or not (run / "best.pt").is_file():
        return False
    try:
        step = int(torch.load(run / "checkpoint.pt", weights_only=True, map_location="cpu")["global_step"])
    except Exception:  # unreadable: train --resume reports it properly
        return False
    return step >= settings.max_steps and all(snapshot_path(run, b).is_file() for b in budgets_of(settings))


def eval_finished(folder: Path) -> bool:
    return (folder / "results.json").is_file()


def calibration_finished(folder: Path) -> bool:
    return (folder / "calibration.json").is_file()


def commands(settings: AblationSettings, out: Path) -> list[str]:
    """Shell lines: every train command (with --budgets: to the largest budget, keeping a snapshot at each), then
    every evaluation of a best.pt, then (with --budgets) one per snapshot (each needs its run's train line
    first), then (with --calibrate) every calibration and the evaluation with its bias, then the reference
    policies."""
    prog = [sys.executable, "-m", "hwysim.cli"]
    # --resume: a printed line run again after a kill continues its run (or starts it, if it never checkpointed)
    lines = [shlex.join(prog + train_argv(settings, out, v, s, resume=True)) for v, s in runs_of(settings)]
    lines += [shlex.join(prog + eval_argv(settings, out, v, s)) for v, s in runs_of(settings)]
    lines += [shlex.join(prog + curve_eval_argv(settings, out, v, s, b))
              for v, s in runs_of(settings) for b in budgets_of(settings)]
    if settings.calibrate:  # each eval line needs its calibrate line first
        lines += [shlex.join(prog + calibrate_argv(settings, out, v, s)) for v, s in runs_of(settings)]
        lines += [shlex.join(prog + calibrated_eval_argv(settings, out, v, s)) for v, s in runs_of(settings)]
    lines += [shlex.join(prog + reference_argv(settings, out, p)) for p in reference_policies()]
    return lines


# ---------------------------------------------------------------------------------------------- settings on disk
def _write_json(path: Path, data) -> None:
    write_text_atomic(path, json.dumps(data, indent=1, sort_keys=True) + "\n")


def _only_grows(stored: AblationSettings, given: AblationSettings, changed: list[str]) -> bool:
    """True when `given` only adds variants, seeds or the calibration to `stored`: every stored run (variant x
    seed) and evaluation stays one of its own with the same settings, so what the folder holds is kept and only
    the new steps run."""
    calibration_new = not stored.calibrate  # its episode count means nothing until the calibration is added
    allowed = {"variants", "seeds", "calibrate"} | ({"calibration_episodes", "calibration_target"}
                                                    if calibration_new else set())
    return (set(changed) <= allowed and set(stored.variants) <= set(given.variants)
            and given.seeds >= stored.seeds and given.calibrate >= stored.calibrate)


def load_or_store_settings(out: Path, given: AblationSettings | None) -> AblationSettings:
    """The folder's settings: stored on the first call; a later call must give the same ones (or none), or the
    same with variants or seeds added (an ablation grown a variant at a time: the full grid over several days)."""
    path = out / SETTINGS_NAME
    remove_stale_temporaries(out)  # what a killed ablation of this host left half-written
    stored = None
    if path.is_file():
        try:
            stored = AblationSettings.from_dict(json.loads(path.read_text()))
        except (ValueError, TypeError) as error:
            raise ConfigError(f"{path}: unreadable ablation settings ({error})") from None
    if given is None:
        if stored is None:
            raise ConfigError(f"--out {out} holds no ablation ({SETTINGS_NAME} missing); pass --data to start one")
        return stored
    if stored is not None and asdict(stored) != asdict(given):
        changed = sorted(k for k in asdict(given) if asdict(given)[k] != asdict(stored)[k])
        if not _only_grows(stored, given, changed):
            raise ConfigError(f"--out {out} holds an ablation with other settings ({', '.join(changed)}); use "
                              f"another --out or the same flags (more --variants or --seeds, or --calibrate, may be "
                              f"added)")
    out.mkdir(parents=True, exist_ok=True)
    _write_json(path, asdict(given))
    return given


# ---------------------------------------------------------------------------------------------- running
def _timed(timing: dict, key: str, out: Path, fn) -> None:
    t0 = time.perf_counter()
    fn()
    timing[key] = timing.get(key, 0.0) + time.perf_counter() - t0
    _write_json(out / TIMING_NAME, timing)


def run_all(settings: AblationSettings, out: Path, progress: bool = True) -> dict:
    """Train and evaluate whatever is not finished (in the order of `commands`); returns the timing dict."""
    timing = json.loads((out / TIMING_NAME).read_text()) if (out / TIMING_NAME).is_file() else {}
    references = reference_policies()
    steps = [("train", v, s) for v, s in runs_of(settings)] + [("eval", v, s) for v, s in runs_of(settings)]
    steps += [("curve", (v, b), s) for v, s in runs_of(settings) for b in budgets_of(settings)]
    if settings.calibrate:
        steps += [(kind, v, s) for kind in ("calibrate", "calibrated") for v, s in runs_of(settings)]
    steps += [("reference", p, None) for p in references]
    bar = None
    if progress:
        bar = tqdm(total=len(steps), unit="step", desc="ablation", dynamic_ncols=True, file=sys.stderr)
    for kind, name, seed in steps:
        if bar is not None:
            label = name if kind != "curve" else f"{name[0]} at {name[1]:,} samples"
            bar.set_postfix_str(f"{kind} {label}" + ("" if seed is None else f" seed {seed}"))
        if kind == "train":
            run = out / "runs" / run_name(name, seed)
            if not run_finished(settings, run):
                resume = (run / "checkpoint.pt").is_file()
                if not resume and run.exists():
                    shutil.rmtree(run)  # killed before its first checkpoint: nothing to keep
                _timed(timing, f"train/{run.name}", out, lambda: _train(settings, out, name, seed, resume))
        elif kind == "eval":
            run = out / "runs" / run_name(name, seed)
            if not eval_finished(run / "eval"):
                _timed(timing, f"eval/{run.name}", out,
                       lambda: _evaluate(settings, run / "eval", str(run / "best.pt"), progress))
        elif kind == "curve":
            variant, budget = name
            folder = curve_eval_folder(out, variant, seed, budget)
            if not eval_finished(folder):
                snapshot = snapshot_path(out / "runs" / run_name(variant, seed), budget)
                _timed(timing, f"eval/{run_name(variant, seed)}/samples-{budget}", out,
                       lambda: _evaluate(settings, folder, str(snapshot), progress))
        elif kind == "calibrate":
            if not calibration_finished(calibration_folder(out, name, seed)):
                _timed(timing, f"calibrate/{run_name(name, seed)}", out,
                       lambda: _calibrate(settings, out, name, seed))
        elif kind == "calibrated":
            folder = calibrated_eval_folder(out, name, seed)
            if not eval_finished(folder):
                bias = float(calibration_of(out, name, seed)["bias"])
                _timed(timing, f"eval-calibrated/{run_name(name, seed)}", out,
                       lambda: _evaluate(settings, folder, str(out / "runs" / run_name(name, seed) / "best.pt"),
                                         progress, bias=bias))
        elif not eval_finished(out / "reference" / name):
            _timed(timing, f"reference/{name}", out,
                   lambda: _evaluate(settings, out / "reference" / name, name, progress))
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    return timing


def missing_steps(settings: AblationSettings, out: Path) -> list[str]:
    """What assembling needs but is not there (unfinished runs or evaluations)."""
    missing = []
    for variant, seed in runs_of(settings):
        run = out / "runs" / run_name(variant, seed)
        if not run_finished(settings, run):
            missing.append(f"train {run.name}")
        elif not eval_finished(run / "eval"):
            missing.append(f"eval {run.name}")
        else:
            missing += [f"eval {run.name} at {b} samples" for b in budgets_of(settings)
                        if not eval_finished(curve_eval_folder(out, variant, seed, b))]
            if settings.calibrate and not calibration_finished(calibration_folder(out, variant, seed)):
                missing.append(f"calibrate {run.name}")
            elif settings.calibrate and not eval_finished(calibrated_eval_folder(out, variant, seed)):
                missing.append(f"eval {run.name} calibrated")
    missing += [f"reference {p}" for p in reference_policies() if not eval_finished(out / "reference" / p)]
    return missing
