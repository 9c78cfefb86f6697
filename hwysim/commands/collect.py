"""`hwysim collect`: expert rollouts into a sharded, resumable imitation dataset."""
from __future__ import annotations

import json

from hwysim.dataset.schema import AUGMENT_STEPS
from hwysim.commands.decision_flags import add_decision_flags, decision_settings


def register(sub) -> None:
    p = sub.add_parser("collect", help="collect an imitation dataset with the rule-based expert")
    p.add_argument("--out", required=True, help="dataset directory (created; must be empty or this dataset)")
    p.add_argument("--episodes", type=int, default=64, help="episodes in the whole dataset (default: 64)")
    p.add_argument("--steps-per-episode", type=int, default=10_000, help="step budget per episode (default: "
                                                                         "10000 = 200 s, the paper's)")
    p.add_argument("--seed", type=int, default=0, help="dataset seed (default: 0)")
    p.add_argument("--envs", type=int, default=64, help="parallel environments (default: 64)")
    p.add_argument("--density-min", type=float, default=5.0, help="vehicles/km (default: 5)")
    p.add_argument("--density-max", type=float, default=35.0, help="vehicles/km (default: 35)")
    p.add_argument("--track", default="train", help="built-in track name or TOML file (default: train)")
    p.add_argument("--episodes-per-shard", type=int, default=16, help="episodes per shard (default: 16)")
    p.add_argument("--shard-index", type=int, default=0, help="this machine's index (default: 0)")
    p.add_argument("--num-shards", type=int, default=1, help="machines sharing the work (default: 1)")
    p.add_argument("--augment-steps", type=int, default=AUGMENT_STEPS,
                   help="steps before a command that carry its label (default: 13: 13.3 labelled samples per "
                        "command over 10,000-step episodes, the paper's 69,119 / 5,147 = 13.4; dataset/process.py)")
    p.add_argument("--label-signalling", action="store_true",
                   help="also label the steps while the Travel Assist signals the change (the paper's wording; "
                        "docs/concepts/dataset.md)")
    p.add_argument("--policy", default=None, metavar="CHECKPOINT",
                   help="DAgger: this trained model (RUN/best.pt) drives while the expert's command and set speed "
                        "on the states it reaches are stored as labels (default: the expert drives)")
    p.add_argument("--beta", type=float, default=0.0,
                   help="with --policy: probability that the expert drives an episode instead (default: 0)")
    p.add_argument("--decision-period", type=float, default=0.1,
                   help="with --policy: the model's decision period, s (default: 0.1)")
    add_decision_flags(p)  # with --policy: the model's decision layer
    p.add_argument("--resume", action="store_true", help="continue an interrupted collection in --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(run=run)


def run(args) -> int:
    from hwysim.dataset.collect import CollectConfig, collect  # lazy: numba loads only when the command runs

    config = CollectConfig(track=args.track, episodes=args.episodes, steps_per_episode=args.steps_per_episode,
                           seed=args.seed, density_min=args.density_min, density_max=args.density_max,
                           episodes_per_shard=args.episodes_per_shard, augment_steps=args.augment_steps,
                           label_signalling=args.label_signalling, policy=args.policy, beta=args.beta,
                           decision_period=args.decision_period,
                           decision=decision_settings(args).to_dict() if args.policy is not None else None)
    summary = collect(args.out, config, n_envs=args.envs, shard_index=args.shard_index,
                      num_shards=args.num_shards, resume=args.resume, progress=not args.no_progress)
    if args.json:
        print(json.dumps(summary, sort_keys=True))
    else:
        print(f"collect: {summary['samples']:,} samples from {summary['raw_steps']:,} raw steps, "
              f"{summary['units_written']} shard(s) written, {summary['units_skipped']} already there -> "
              f"{summary['out']}")
    return 0
