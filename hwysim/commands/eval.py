"""`hwysim eval`: closed-loop evaluation on the unseen track, the paper's Table 2 (SPEC section 7)."""
from __future__ import annotations

import json
import os
from pathlib import Path

from hwysim.commands.checks import check_model_inputs, require_at_least, split_checkpoint_value


def register(sub) -> None:
    p = sub.add_parser("eval", help="closed-loop evaluation of policies (the paper's Table 2)")
    p.add_argument("--checkpoint", action="append", default=[], metavar="[NAME=]PATH",
                   help="a trained model (repeatable: one row each, labelled NAME or by default "
                        "'<variant> (<run folder>/<file stem>)'; two rows with one label are refused)")
    p.add_argument("--policy", action="append", default=[],
                   help="built-in policies as reference rows, comma-separated or repeated: expert, keep-lane, mobil, "
                        "left-camper (default when no --checkpoint: expert)")
    p.add_argument("--densities", default="5,15,25", help="comma-separated vehicles/km, 0-60 (default: 5,15,25)")
    p.add_argument("--episodes", type=int, default=50, help="episodes per density (default: 50)")
    p.add_argument("--seed", type=int, default=0, help="seed; every policy drives the same episodes (default: 0)")
    p.add_argument("--track", default="eval", help="built-in track name or TOML file (default: eval)")
    p.add_argument("--max-steps", type=int, default=20_000, help="step budget per episode (default: 20000)")
    p.add_argument("--envs", type=int, default=150,
                   help="parallel environments (default: 150, the default protocol's 3 x 50 episodes in one batch)")
    p.add_argument("--decision-period", type=float, default=0.1, help="model decision period, s (default: 0.1)")
    p.add_argument("--device", default="cpu", help="torch device for models (default: cpu)")
    p.add_argument("--out", default="eval-results", help="directory for table.md and results.json")
    p.add_argument("--rrd", type=int, default=0, metavar="N",
                   help="also record the first N episodes of every policy and density as .rrd files")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


def parse_densities(text: str) -> list[float]:
    from hwysim.errors import ConfigError
    from hwysim.sim import check_density

    try:
        values = [float(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise ConfigError(f"--densities must be comma-separated numbers, got {text!r}") from None
    if not values:
        raise ConfigError("--densities needs at least one value")
    return [check_density(v, "--densities") for v in values]


def prepare_out(path: str) -> Path:
    from hwysim.errors import ConfigError

    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".write-test-{os.getpid()}"
        probe.write_text("")
        probe.unlink()
    except OSError as error:
        raise ConfigError(f"--out {path} is not writable ({error.strerror})") from None
    from hwysim.atomic import remove_stale_temporaries

    remove_stale_temporaries(out)  # what a killed evaluation left (.results.json.tmp-<host>-<pid>)
    return out


def write_atomic(path: Path, text: str) -> None:
    from hwysim.atomic import write_text_atomic

    write_text_atomic(path, text)


def run(args) -> int:
    from hwysim.errors import ConfigError
    from hwysim.evaluate import evaluate_policies, parse_policy_names, policy_rows
    from hwysim.track import load_track

    densities = parse_densities(args.densities)
    require_at_least(args, 1, "episodes", "envs", "max_steps")
    require_at_least(args, 0, "seed", "rrd")
    track = load_track(args.track)
    policies = parse_policy_names(args.policy) + list(args.checkpoint)
    if not policies:
        policies = ["expert"]
    paths = [split_checkpoint_value(value)[1] for value in args.checkpoint]
    for path in paths:
        if not Path(path).is_file():
            raise ConfigError(f"--checkpoint {path}: no such file")
    check_model_inputs(paths, args.device)  # every input is good before --out is created
    policy_rows(policies)  # and no two rows share a label (they would pool their episodes into one row)
    out = prepare_out(args.out)
    result = evaluate_policies(track, policies, densities, args.episodes, args.seed, args.max_steps, args.envs,
                               decision_period=args.decision_period, device=args.device,
                               rrd_dir=out / "recordings" if args.rrd else None, rrd_episodes=args.rrd,
                               progress=not args.no_progress)
    write_atomic(out / "results.json", json.dumps(result["json"], indent=1, sort_keys=True))
    write_atomic(out / "table.md", result["table"] + "\n")
    print(result["table"])
    print(f"\nper-episode figures: {out / 'results.json'}; table: {out / 'table.md'}")
    return 0
