"""`hwysim ablation`: the paper's Table 2 comparison, every variant x seed (planner/ablation.py has the details).

torch is imported only inside run(), so `hwysim --help` never loads it.
"""
from __future__ import annotations

import importlib.util
from pathlib import Path

from hwysim.commands.checks import require_at_least
from hwysim.commands.decision_flags import add_decision_flags, decision_settings
from hwysim.commands.eval import parse_densities
from hwysim.commands.train import CLASS_WEIGHTINGS, parse_sample_budgets
from hwysim.errors import ConfigError

VARIANTS = ("mlp", "transformer", "transformer_aux", "transformer_swap", "swap_aux")  # = planner.model.VARIANTS


def register(sub) -> None:
    p = sub.add_parser(
        "ablation", help="train every variant x seed with one budget, evaluate all on the Table 2 protocol",
        description="Trains every variant x seed on one dataset with the same number of samples seen (each a "
                    "plain `hwysim train` in OUT/runs/<variant>-seed<s>), evaluates every best.pt and the "
                    "built-in reference policies with `hwysim eval`, and writes OUT/table.md, offline.md, "
                    "results.json, curves.png and curves.rrd, and OUT/best_model (the best variant's checkpoint "
                    "and its model card). With --budgets, every run also keeps a snapshot at each budget, each "
                    "is evaluated the same way, and the reports add the learning curves. Finished steps are "
                    "skipped: run it again after a kill. With --out alone it only assembles a finished folder.")
    p.add_argument("--data", default=None, help="dataset directory (from hwysim collect); leave out to assemble")
    p.add_argument("--out", required=True, help="ablation folder")
    p.add_argument("--variants", default="all", help="comma-separated variants or all (default: all = "
                   + ",".join(VARIANTS) + ")")
    p.add_argument("--seeds", type=int, default=3, help="training seeds 0..N-1 per variant (default: 3)")
    p.add_argument("--preset", choices=("small", "paper"), default="small", help="model size (default: small)")
    p.add_argument("--samples", type=int, default=250_000, help="samples seen per run (default: 250000)")
    p.add_argument("--budgets", default=None, metavar="B1,B2,...",
                   help="learning curves: samples seen at which every run is evaluated, ascending (e.g. "
                        "250000,500000,1000000,2000000); one run per variant x seed trains to the largest (which "
                        "replaces --samples) and keeps a snapshot at each (default: none, only --samples)")
    p.add_argument("--batch-size", type=int, default=256, help="batch size of every run (default: 256)")
    p.add_argument("--lr", type=float, default=1e-4, help="Adam learning rate of every run (default: 1e-4)")
    p.add_argument("--bezier-weight", type=float, default=1.0,
                   help="coefficient of the Bezier loss of every run (hwysim train --bezier-weight; default: 1)")
    p.add_argument("--val-every", type=int, default=None,
                   help="steps between validations (default: a fifth of the run)")
    p.add_argument("--val-batches", type=int, default=16, help="batches per validation (default: 16)")
    p.add_argument("--workers", type=int, default=0, help="DataLoader workers of every run (default: 0)")
    p.add_argument("--speed-target", choices=("future", "set"), default="set",
                   help="speed head target of every run (hwysim train --speed-target; default: set)")
    p.add_argument("--speed-expectile", type=float, default=0.5, metavar="TAU",
                   help="asymmetry of every run's speed loss (hwysim train --speed-expectile; default: 0.5, "
                        "the MSE)")
    p.add_argument("--precision", choices=("fp32", "bf16"), default="fp32",
                   help="training precision of every run (hwysim train --precision; default: fp32)")
    p.add_argument("--class-weights", choices=CLASS_WEIGHTINGS, default="inverse-frequency",
                   help="weights of the lane-change cross-entropy of every run (hwysim train --class-weights; "
                        "none is the paper's; default: inverse-frequency)")
    p.add_argument("--episodes", type=int, default=50, help="evaluation episodes per density (default: 50)")
    p.add_argument("--densities", default="5,15,25", help="comma-separated vehicles/km (default: 5,15,25)")
    p.add_argument("--eval-seed", type=int, default=0, help="seed of the evaluation episodes (default: 0)")
    p.add_argument("--eval-envs", type=int, default=150,
                   help="parallel evaluation environments (default: 150)")
    p.add_argument("--eval-max-steps", type=int, default=20_000, help="step budget per episode (default: 20000)")
    p.add_argument("--track", default="eval", help="evaluation track (default: eval)")
    p.add_argument("--decision-period", type=float, default=0.1,
                   help="decision period of every model evaluation, s (hwysim eval --decision-period; default: 0.1)")
    add_decision_flags(p, skip=("decision_bias_from",))  # every model evaluation's layer (hwysim eval --decision-*)
    p.add_argument("--calibrate", action="store_true",
                   help="also `hwysim calibrate` every run's best.pt on the train track and evaluate it with that "
                        "bias: a '<variant> (calibrated)' row beside each variant's (adding it to a finished "
                        "folder runs only the new steps)")
    p.add_argument("--calibration-episodes", type=int, default=10,
                   help="episodes per density and candidate bias of each calibration (default: 10)")
    p.add_argument("--calibration-target", type=float, default=1.0, metavar="RATIO",
                   help="each calibration's target: lane changes / the expert's (hwysim calibrate --target-ratio; "
                        "default: 1.0)")
    p.add_argument("--print-commands", action="store_true",
                   help="print the per-run commands (train lines first, then evaluations) and run nothing")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(run=run)


def _variants(text: str) -> list[str]:
    if text.strip() == "all":
        return list(VARIANTS)
    names = [part.strip() for part in text.split(",") if part.strip()]
    unknown = [n for n in names if n not in VARIANTS]
    if unknown or not names:
        raise ConfigError(f"--variants {text!r}: unknown {', '.join(unknown) or 'empty list'}; allowed: all or "
                          f"a comma-separated list of {', '.join(VARIANTS)}")
    if len(set(names)) != len(names):
        raise ConfigError(f"--variants {text!r} names a variant twice")
    return names


def run(args) -> int:
    if importlib.util.find_spec("torch") is None:
        raise ConfigError("hwysim ablation needs torch: pip install -e '.[planner]'")
    require_at_least(args, 1, "seeds", "samples", "batch_size", "val_every", "val_batches", "episodes",
                     "eval_envs", "eval_max_steps", "calibration_episodes")
    require_at_least(args, 0, "workers", "eval_seed")
    from planner.train import check_loss_settings  # lazy: torch loads only when the command runs

    check_loss_settings(args.lr, args.bezier_weight, args.speed_expectile)
    from planner.ablation import AblationSettings, commands, load_or_store_settings, missing_steps, run_all  # lazy
    from planner.ablation_report import write_reports  # lazy, as above

    out = Path(args.out)
    given = None
    if args.data is not None:
        data = Path(args.data)
        if not (data / "manifest.json").is_file():
            raise ConfigError(f"--data {args.data}: not a dataset (no manifest.json)")
        given = AblationSettings(
            data=str(data.resolve()), variants=_variants(args.variants), seeds=args.seeds, preset=args.preset,
            samples=args.samples, batch_size=args.batch_size, lr=args.lr, bezier_weight=args.bezier_weight,
            val_every=args.val_every,
            val_batches=args.val_batches, workers=args.workers, speed_target=args.speed_target,
            precision=args.precision, speed_expectile=args.speed_expectile,
            episodes=args.episodes, densities=parse_densities(args.densities), eval_seed=args.eval_seed,
            eval_envs=args.eval_envs, eval_max_steps=args.eval_max_steps, track=args.track,
            class_weights=args.class_weights, decision_period=args.decision_period,
            decision=decision_settings(args).to_dict(),
            budgets=None if args.budgets is None else parse_sample_budgets(args.budgets, "--budgets"),
            calibrate=args.calibrate, calibration_episodes=args.calibration_episodes,
            calibration_target=args.calibration_target)
    elif args.print_commands:
        raise ConfigError("--print-commands needs --data (the commands train on it)")
    settings = load_or_store_settings(out, given)
    if args.print_commands:
        print("\n".join(commands(settings, out)))
        return 0
    if given is not None:
        run_all(settings, out, progress=not args.no_progress)
    missing = missing_steps(settings, out)
    if missing:
        raise ConfigError(f"{out}: not finished ({', '.join(missing[:6])}{' ...' if len(missing) > 6 else ''}); "
                          f"run the printed commands or pass --data to run them here")
    written = write_reports(settings, out)
    print((out / "table.md").read_text())
    print(f"ablation: {out / 'table.md'}, {out / 'offline.md'}, {out / 'results.json'}"
          + (f", {out / 'curves.png'}" if written["png"] else " (no curves.png: Pillow is not installed)")
          + (f", {out / 'curves.rrd'}" if written["rrd"] else " (no curves.rrd: rerun-sdk is not installed)")
          + f", {out / 'best_model'}")
    return 0
