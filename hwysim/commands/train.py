"""`hwysim train`: train a planner variant on a collected dataset (planner/train.py has the details).

torch is imported only inside run(), so `hwysim --help` and the other subcommands never load it.
Under DDP: python -m torch.distributed.run --nproc_per_node N -m hwysim.cli train ... (same flags).
"""
from __future__ import annotations

import importlib.util

from hwysim.errors import ConfigError

VARIANTS = ("mlp", "transformer", "transformer_aux", "transformer_swap", "swap_aux")  # = planner.model.VARIANTS
PRESETS = ("paper", "small")  # = planner.model.PRESETS
PRECISIONS = ("fp32", "bf16")  # = planner.precision.PRECISIONS
CLASS_WEIGHTINGS = ("none", "inverse-frequency", "sqrt")  # = planner.losses.CLASS_WEIGHTINGS


def register(sub) -> None:
    p = sub.add_parser(
        "train", help="train the SwapTransformer or a baseline on a dataset (needs torch)",
        description="Train one planner variant. Parameters and forward FLOPs per sample of every variant and "
                    "preset: python -m hwysim.benchmarks.flops (the table is in the README, section The planner).",
        epilog="Writes RUN/checkpoint.pt (latest), RUN/best.pt (best validation score: step-0 macro-F1 - 0.1 x "
               "step-0 speed MAE in m/s), RUN/metrics.jsonl and RUN/training.rrd.")
    p.add_argument("--data", required=True, action="append",
                   help="dataset directory (from hwysim collect); repeat it to train on several as one (e.g. the "
                        "expert's data and DAgger rounds: episodes keep distinct ids, the validation split stays "
                        "by episode)")
    p.add_argument("--out", required=True, help="run directory: checkpoint.pt, metrics.jsonl, training.rrd")
    p.add_argument("--model", required=True, choices=VARIANTS, help="variant: " + ", ".join(VARIANTS))
    p.add_argument("--preset", choices=PRESETS, default=None,
                   help="model size: small (CPU) or paper (default: small; on --resume the checkpoint's)")
    p.add_argument("--epochs", type=int, default=10, help="total epochs of the run (default: 10)")
    p.add_argument("--batch-size", type=int, default=None, help="samples per batch and process (default: 256)")
    p.add_argument("--lr", type=float, default=None, help="Adam learning rate (default: 1e-4)")
    p.add_argument("--lr-schedule", choices=("constant", "cosine"), default=None,
                   help="constant, or cosine: the learning rate decays from --lr to 0 over the run (--max-steps, "
                        "else every batch of --epochs) (default: constant; on --resume the checkpoint's)")
    p.add_argument("--lr-decay-steps", type=int, default=None, metavar="STEPS",
                   help="length of the cosine in optimiser steps (default: --max-steps, else every batch of "
                        "--epochs; fixed when the run starts, on --resume the checkpoint's)")
    p.add_argument("--seed", type=int, default=None, help="seed of the model init and batch order (default: 0)")
    p.add_argument("--workers", type=int, default=0, help="DataLoader worker processes (default: 0)")
    p.add_argument("--val-fraction", type=float, default=None,
                   help="share of EPISODES held out for validation (default: 0.1)")
    p.add_argument("--max-steps", type=int, default=None, help="stop after this many optimiser steps in total")
    p.add_argument("--val-every", type=int, default=None, metavar="STEPS",
                   help="also validate and checkpoint every STEPS optimiser steps (default: once per epoch)")
    p.add_argument("--bezier-weight", type=float, default=None,
                   help="coefficient of the Bezier loss (in m^2) in the total of aux variants (default: 1, the "
                        "paper's; on --resume the checkpoint's)")
    p.add_argument("--speed-target", choices=("future", "set"), default=None,
                   help="what the speed head learns: set = the expert's set speed at t..t+2.0 s (what the "
                        "policy feeds back as the set speed), future = the ego's realised speed at +0.5..2.5 s "
                        "(the paper's) (default: set; on --resume the checkpoint's)")
    p.add_argument("--speed-expectile", type=float, default=None, metavar="TAU",
                   help="asymmetry of the speed loss, in (0, 1): a speed above the target weighs 2 (1 - TAU), "
                        "one below 2 TAU; 0.5 is the MSE, the paper's; below 0.5 the set speed errs low where "
                        "the model is unsure (default: 0.5; on --resume the checkpoint's)")
    p.add_argument("--class-weights", choices=CLASS_WEIGHTINGS, default=None,
                   help="weights of the lane-change cross-entropy: none (the paper's unweighted loss), "
                        "inverse-frequency (n / (C n_c) from the training split's labels) or sqrt (its square "
                        "root) (default: inverse-frequency; on --resume the checkpoint's)")
    p.add_argument("--precision", choices=PRECISIONS, default=None,
                   help="fp32, or bf16: forward pass under bf16 autocast (attention and the loss in fp32), "
                        "weights and Adam in fp32; needs a CPU with AVX512-BF16/AMX or a bf16 GPU (default: "
                        "fp32; on --resume the checkpoint's, which a resume cannot change)")
    p.add_argument("--snapshot-samples", default=None, metavar="B1,B2,...",
                   help="also keep RUN/snapshots/samples-<B>.pt, the checkpoint after B samples seen, for every B "
                        "(trains in stages with --resume, exactly the uninterrupted run; --max-steps defaults to "
                        "the largest B's steps; planner/train_snapshots.py)")
    p.add_argument("--resume", nargs="?", const="auto", default=None, metavar="CHECKPOINT",
                   help="continue a run (default checkpoint: OUT/checkpoint.pt; while OUT holds none yet, the run starts "
                        "from the beginning, so a scheduler can rerun the same line after a kill)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto", help="default: auto")
    p.add_argument("--limit-train-batches", type=int, default=None, help="at most N batches per epoch and process")
    p.add_argument("--limit-val-batches", type=int, default=None, help="at most N validation batches per process")
    p.add_argument("--log-every", type=int, default=10, help="steps between points of the loss curves (default 10)")
    p.add_argument("--verify", action="store_true", help="check every dataset file's checksum first")
    p.add_argument("--no-rerun", action="store_true", help="do not write training.rrd")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


def run(args) -> int:
    if importlib.util.find_spec("torch") is None:
        raise ConfigError("hwysim train needs torch: pip install -e '.[planner]'")
    from planner.train import TrainOptions, train  # lazy: torch loads only when the command runs

    options = TrainOptions(
        data=args.data, out=args.out, model=args.model, preset=args.preset, epochs=args.epochs,
        batch_size=args.batch_size, lr=args.lr, lr_schedule=args.lr_schedule, lr_decay_steps=args.lr_decay_steps,
        seed=args.seed, workers=args.workers, max_steps=args.max_steps,
        val_fraction=args.val_fraction, resume=args.resume, device=args.device, val_every=args.val_every,
        speed_target=args.speed_target, bezier_weight=args.bezier_weight, precision=args.precision,
        speed_expectile=args.speed_expectile, class_weights=args.class_weights,
        limit_train_batches=args.limit_train_batches, limit_val_batches=args.limit_val_batches,
        log_every=args.log_every, progress=not args.no_progress, verify=args.verify, rerun=not args.no_rerun)
    if args.snapshot_samples is None:
        train(options)
        return 0
    from planner.train_snapshots import train_with_snapshots  # lazy, as above

    train_with_snapshots(options, parse_sample_budgets(args.snapshot_samples, "--snapshot-samples"))
    return 0


def parse_sample_budgets(text: str, flag: str) -> list[int]:
    """Comma-separated positive sample counts, ascending and distinct ("250000,500000")."""
    try:
        values = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise ConfigError(f"{flag} must be comma-separated whole numbers of samples, got {text!r}") from None
    if not values or min(values) < 1:
        raise ConfigError(f"{flag} needs positive sample counts, got {text!r}")
    if values != sorted(set(values)):
        raise ConfigError(f"{flag} {text!r}: give each budget once, in ascending order")
    return values
