"""The planner's training throughput on a GPU (bf16 autocast, DataLoader workers): one short run for a lent device.

    python -m hwysim.benchmarks.gpu_throughput [--device cuda] [--preset paper] [--workers 0,4,8] [--steps 300]
                                      [--batch 256] [--episodes 48] [--steps-per-episode 2000] [--out DIR]

1. Collects an expert dataset into OUT/data (--episodes x --steps-per-episode on the train track; 48 x 2000:
   about 94 k samples).
2. The optimiser step alone (hwysim.benchmarks.training.measure_train_samples_per_s, as `hwysim bench` measures it on
   the CPU): swap_aux of --preset, batch --batch (256), fp32 and bf16, median of 10 steps after 5 warm-up steps.
3. End to end, for each --workers W: `hwysim train`'s training loop (planner/train.train) with --precision bf16,
   batch --batch, --steps steps, validated every steps / 3 on 2 batches. Each of the three segments between
   validations reports its own samples/s (the loader's workers restart at each); the first holds the
   warm-up, so the figure is the median of the other two.

Prints one JSON object (also written to OUT/gpu_throughput.json): the device's name, the model-step figures and
the end-to-end figure per worker count. The paper's 8 x A100 trained at about 14 k samples/s in all. On a CPU
(--device cpu) the same script runs, slowly; the tests run it that way with the small preset.
"""
from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import numpy as np

import hwysim  # noqa: F401  (first: hwysim's OpenMP set-up before torch, as the CLI does)
import torch

from hwysim.atomic import write_text_atomic
from hwysim.benchmarks.training import measure_train_samples_per_s
from hwysim.dataset.collect import CollectConfig, collect
from hwysim.errors import ConfigError
from planner.precision import check_precision
from planner.train import TrainOptions, train

BATCH = 256  # the paper's per-device batch and `hwysim bench`'s


def collect_data(out: Path, episodes: int, steps_per_episode: int) -> int:
    summary = collect(out, CollectConfig(track="train", episodes=episodes, steps_per_episode=steps_per_episode,
                                         episodes_per_shard=max(1, episodes // 4)), n_envs=episodes, progress=False)
    return int(summary["samples"])


def model_step_rates(data: Path, preset: str, device: str, batch: int = BATCH) -> dict:
    """Samples/s of the optimiser step alone, fp32 and bf16 (None where bf16 is not native)."""
    rates = {}
    for precision in ("fp32", "bf16"):
        try:
            rates[precision] = measure_train_samples_per_s(data, preset, batch_size=batch, steps=10, warmup=5,
                                                           device=device, precision=precision)
        except ConfigError as error:
            rates[precision] = None
            rates[f"{precision}_refused"] = str(error)
    return rates


def end_to_end_rate(data: Path, out: Path, preset: str, device: str, workers: int, steps: int,
                    precision: str, batch: int = BATCH) -> dict:
    """`hwysim train`'s loop with `workers` loader processes: samples/s of each segment between validations."""
    segment = max(1, steps // 3)
    shutil.rmtree(out, ignore_errors=True)  # this script's own run folder from an earlier call
    started = time.perf_counter()
    summary = train(TrainOptions(data=str(data), out=str(out), model="swap_aux", preset=preset, epochs=1000,
                                 batch_size=batch, seed=0, workers=workers, max_steps=3 * segment,
                                 val_every=segment, limit_val_batches=2, precision=precision, device=device,
                                 progress=False, rerun=False))
    rates = [float(record["samples_per_s"]) for record in summary["history"]]
    steady = rates[1:] if len(rates) > 1 else rates
    return {"workers": workers, "precision": precision, "segment_samples_per_s": rates,
            "samples_per_s": float(np.median(steady)), "wall_s": time.perf_counter() - started}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m hwysim.benchmarks.gpu_throughput",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda", choices=("cuda", "cpu"), help="device (default: cuda)")
    parser.add_argument("--preset", default="paper", choices=("paper", "small"), help="model preset (default: paper)")
    parser.add_argument("--workers", default="0,4,8", help="comma-separated DataLoader worker counts (default: 0,4,8)")
    parser.add_argument("--steps", type=int, default=300, help="optimiser steps per end-to-end run (default: 300)")
    parser.add_argument("--batch", type=int, default=BATCH, help=f"samples per step (default: {BATCH})")
    parser.add_argument("--episodes", type=int, default=48, help="expert episodes to collect (default: 48)")
    parser.add_argument("--steps-per-episode", type=int, default=2000, help="steps per episode (default: 2000)")
    parser.add_argument("--out", default="gpu-throughput", help="output directory (default: gpu-throughput)")
    args = parser.parse_args(argv)
    try:
        workers = [int(w) for w in args.workers.split(",")]
    except ValueError:
        parser.error(f"--workers must be comma-separated whole numbers, got {args.workers!r}")
    if any(w < 0 for w in workers) or args.steps < 3 or args.batch < 2 or args.episodes < 2 \
            or args.steps_per_episode < 700:
        parser.error("--workers must be >= 0, --steps >= 3, --batch >= 2, --episodes >= 2 and "
                     "--steps-per-episode >= 700")
    if args.device == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda, but torch sees no CUDA device (use --device cpu)")
    out = Path(args.out)
    data = out / "data"
    if not (data / "manifest.json").is_file():
        collect_data(data, args.episodes, args.steps_per_episode)
    precision = "bf16"
    try:
        check_precision(precision, torch.device(args.device))
    except ConfigError:
        precision = "fp32"  # a device without native bf16: the end-to-end runs in fp32
    result = {
        "device": torch.cuda.get_device_name(0) if args.device == "cuda" else "cpu",
        "torch": str(torch.__version__), "preset": args.preset, "batch": args.batch,
        "model_step_samples_per_s": model_step_rates(data, args.preset, args.device, args.batch),
        "end_to_end": [end_to_end_rate(data, out / f"run-w{w}", args.preset, args.device, w, args.steps, precision,
                                       args.batch) for w in workers],
    }
    text = json.dumps(result, indent=1)
    write_text_atomic(out / "gpu_throughput.json", text + "\n")
    print(text)
    return result


if __name__ == "__main__":
    main()
