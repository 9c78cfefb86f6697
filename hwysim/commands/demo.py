"""`hwysim demo`: the whole pipeline on a laptop: collect -> train -> eval -> Rerun recordings.

Default settings take a few minutes on 2 cores (`--quick`: about a minute, for CI). Everything lands in
--out: data/ (the dataset), run/ (checkpoint, metrics.jsonl, training.rrd), eval/ (table.md, results.json,
recordings/*.rrd).
"""
from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

from hwysim.atomic import is_effectively_empty, write_text_atomic
from hwysim.commands.checks import require_at_least
from hwysim.errors import ConfigError

SETTINGS = {
    # collection: episodes x steps on the train track; training: optimiser steps of `batch` samples (small preset);
    # evaluation: episodes per density on the unseen eval track, step budget, recordings per policy/density.
    # The default is the smallest run whose model drives about as fast as the expert on the eval track (time to
    # finish per density; the demo's table prints both rows): fewer episodes give too few distinct scenes to learn
    # from, fewer or smaller steps an undertrained model. 4 evaluation episodes per density run as one wave of
    # environments and scatter less than 2. Figures: docs/results/performance.md.
    "default": dict(episodes=96, steps_per_episode=3000, train_steps=400, batch=256, eval_episodes=4,
                    eval_max_steps=20_000, rrd=1),
    "quick": dict(episodes=4, steps_per_episode=800, train_steps=4, batch=64, eval_episodes=1, eval_max_steps=600,
                  rrd=1),
}


def register(sub) -> None:
    p = sub.add_parser("demo", help="collect -> train -> eval -> .rrd recordings, end to end with defaults")
    p.add_argument("--out", default="hwysim-demo", help="output directory (default: hwysim-demo)")
    p.add_argument("--quick", action="store_true", help="the smallest settings (about a minute)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    p.add_argument("--seed", type=int, default=0, help="seed (default: 0)")
    p.set_defaults(run=run)


def run(args) -> int:
    settings = SETTINGS["quick" if args.quick else "default"]
    out = Path(args.out)
    if out.exists() and not is_effectively_empty(out):
        if not args.overwrite:
            raise ConfigError(f"--out {out} exists and is not empty; pass --overwrite or choose another --out")
        shutil.rmtree(out)
    require_at_least(args, 0, "seed")
    started = time.perf_counter()

    print(f"[1/3] collect: {settings['episodes']} expert episodes x {settings['steps_per_episode']} steps "
          f"on the train track", flush=True)
    from hwysim.dataset.collect import CollectConfig, collect  # lazy: numba, torch and rerun load only now

    config = CollectConfig(track="train", episodes=settings["episodes"],
                           steps_per_episode=settings["steps_per_episode"], seed=args.seed,
                           episodes_per_shard=max(1, settings["episodes"] // 4))  # 4 shards
    summary = collect(out / "data", config, n_envs=settings["episodes"], progress=True)
    print(f"      {summary['samples']:,} samples at {summary['samples_per_s']:,.0f} samples/s", flush=True)

    print(f"[2/3] train: the small SwapTransformer (swap_aux), {settings['train_steps']} steps of batch "
          f"{settings['batch']}", flush=True)
    from planner.train import TrainOptions, train  # lazy, as above

    train(TrainOptions(data=str(out / "data"), out=str(out / "run"), model="swap_aux", preset="small",
                       epochs=1000, batch_size=settings["batch"], lr=1e-3, seed=args.seed,
                       max_steps=settings["train_steps"],
                       val_fraction=0.15, device="cpu", limit_val_batches=8))

    print(f"[3/3] eval: the model and the expert, {settings['eval_episodes']} episode(s) per density on the "
          f"unseen eval track", flush=True)
    from hwysim.eval_protocol import evaluate_policies  # lazy, as above
    from hwysim.track import load_track

    eval_dir = out / "eval"
    eval_dir.mkdir(parents=True, exist_ok=True)
    result = evaluate_policies(load_track("eval"), [str(out / "run" / "checkpoint.pt"), "expert"], [5.0, 15.0, 25.0],
                               settings["eval_episodes"], args.seed, settings["eval_max_steps"],
                               n_envs=2 * 3 * settings["eval_episodes"],  # 2 policies x 3 densities: one wave
                               rrd_dir=eval_dir / "recordings", rrd_episodes=settings["rrd"])
    write_text_atomic(eval_dir / "results.json", json.dumps(result["json"], indent=1, sort_keys=True))
    write_text_atomic(eval_dir / "table.md", result["table"] + "\n")
    print()
    print(result["table"])
    recordings = sorted((eval_dir / "recordings").rglob("*.rrd"))
    print(f"\ndone in {time.perf_counter() - started:.0f} s. Everything is in {out}/:")
    print(f"  dataset         {out / 'data'}   (hwysim stats {out / 'data'})")
    print(f"  model           {out / 'run' / 'checkpoint.pt'}   curves: {out / 'run' / 'training.rrd'}")
    print(f"  evaluation      {eval_dir / 'table.md'}, {eval_dir / 'results.json'}")
    print(f"  recordings      {len(recordings)} file(s) in {eval_dir / 'recordings'}   "
          f"(hwysim view {recordings[0] if recordings else 'FILE.rrd'})")
    return 0
