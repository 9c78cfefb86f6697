"""Throughput on a machine that is doing something else too, for `hwysim bench`.

Keys (each `_fraction` is the contended figure over the quiet one, measured the same way in the same run):
  collect_samples_per_s_contended (+ _fraction)   `measure_collect` beside one busy single-threaded process
                                                  (`python -c "while True: pass"`, started and stopped here);
                                                  the quiet figure is the bench's collect_samples_per_s
  train_samples_per_s_small_cpu_contended (+ _fraction)   small swap_aux optimiser steps, batch 64, beside it
  eval_policy_decisions_per_s_small_contended (+ _fraction)   small swap_aux decisions of 50 environments
  collect_one_process_samples_per_s    one `collect` process alone (warm numba cache, start-up excluded)
  collect_two_shards_samples_per_s     two processes side by side (--shard-index 0/1 --num-shards 2 of the same
                                       job): samples of both / (last end - first start)
  collect_two_shards_fraction          the two together over the one alone (target >= 0.9 on a quiet machine)

`python -m hwysim.benchmarks.contended [--quick]` prints these keys alone as JSON (measuring the quiet collection
figure itself). Steady state: compilation and imports happen before the timed parts, and the competitor runs
for half a second before them.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

from hwysim.benchmarks.training import measure_train_samples_per_s
from hwysim.benchmarks.workloads import collect_config, measure_collect, measure_eval_decisions_per_s, planner_fixture

BUSY_LOOP = "while True: pass"


@contextmanager
def busy_competitor(settle_s: float = 0.5):
    """One busy single-threaded process beside this one, for the duration of the block."""
    proc = subprocess.Popen([sys.executable, "-c", BUSY_LOOP], stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        time.sleep(settle_s)
        yield proc
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


_SHARD_PROCESS = """
import json, os, sys, time
from pathlib import Path
from hwysim.dataset.collect import CollectConfig, collect
out, ready, go = sys.argv[1:4]
index, num, episodes, steps, envs = map(int, sys.argv[4:9])
collect(out + "-warm", CollectConfig(episodes=2, steps_per_episode=300), n_envs=2, progress=False)
Path(ready).touch()
while not os.path.exists(go):
    time.sleep(0.002)
t0 = time.time()
config = CollectConfig(episodes=episodes, steps_per_episode=steps, episodes_per_shard=max(1, episodes // 8))
summary = collect(out, config, n_envs=envs, shard_index=index, num_shards=num, progress=False)
print(json.dumps({"t0": t0, "t1": time.time(), "samples": summary["samples"]}))
"""


def measure_side_by_side(n_processes: int, episodes: int, steps_per_episode: int, n_envs: int,
                         timeout_s: float = 600.0) -> float:
    """Total samples/s of `n_processes` collect processes, shards i of n, started together after warm-up."""
    with tempfile.TemporaryDirectory(prefix="hwysim-bench-shards-") as tmp:
        go = Path(tmp) / "go"
        procs, readies = [], []
        for i in range(n_processes):
            ready = Path(tmp) / f"ready-{i}"
            readies.append(ready)
            args = [f"{tmp}/data-{i}", str(ready), str(go), i, n_processes, episodes, steps_per_episode, n_envs]
            procs.append(subprocess.Popen([sys.executable, "-c", _SHARD_PROCESS, *map(str, args)],
                                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
        try:
            deadline = time.monotonic() + timeout_s
            while not all(r.exists() for r in readies):
                if any(p.poll() not in (None, 0) for p in procs) or time.monotonic() > deadline:
                    raise RuntimeError("a collect process of the side-by-side bench failed: "
                                       + " | ".join((p.stderr.read() if p.poll() else "")[-300:] for p in procs))
                time.sleep(0.01)
            go.touch()
            outputs = [p.communicate(timeout=timeout_s) for p in procs]
        finally:
            for p in procs:
                if p.poll() is None:
                    p.kill()
                    p.wait()
        runs = []
        for p, (stdout, stderr) in zip(procs, outputs):
            if p.returncode != 0:
                raise RuntimeError(f"a collect process of the side-by-side bench failed: {stderr[-300:]}")
            runs.append(json.loads(stdout.strip().splitlines()[-1]))
    span = max(r["t1"] for r in runs) - min(r["t0"] for r in runs)
    return sum(r["samples"] for r in runs) / span


def measure_contended(results: dict, quick: bool, track_name: str = "train") -> dict:
    """The contended keys and their fractions; `results` may hold the bench's quiet collect_samples_per_s."""
    config = collect_config(quick)
    out = {}
    quiet_collect = (results.get("collect_samples_per_s")
                     or measure_collect(track_name, **config)["collect_samples_per_s"])
    with busy_competitor():
        out["collect_samples_per_s_contended"] = measure_collect(track_name, **config)["collect_samples_per_s"]
    out["collect_samples_per_s_contended_fraction"] = out["collect_samples_per_s_contended"] / quiet_collect

    train_steps, eval_steps = (4, 12) if quick else (8, 40)
    with tempfile.TemporaryDirectory(prefix="hwysim-bench-contended-") as tmp:
        data = Path(tmp) / "data"
        normaliser, model = planner_fixture(data)
        quiet = {"train": measure_train_samples_per_s(data, "small", batch_size=64, steps=train_steps),
                 "eval": measure_eval_decisions_per_s(model, normaliser, eval_steps)}
        with busy_competitor():
            busy = {"train": measure_train_samples_per_s(data, "small", batch_size=64, steps=train_steps),
                    "eval": measure_eval_decisions_per_s(model, normaliser, eval_steps)}
    for name, key in (("train", "train_samples_per_s_small_cpu"), ("eval", "eval_policy_decisions_per_s_small")):
        out[f"{key}_contended"] = busy[name]
        out[f"{key}_contended_fraction"] = busy[name] / quiet[name]

    shards = dict(episodes=32, steps_per_episode=1000, n_envs=32) if quick else \
        dict(episodes=64, steps_per_episode=4000, n_envs=32)  # one process: ~32 k / ~256 k samples
    out["collect_one_process_samples_per_s"] = measure_side_by_side(1, **shards)
    out["collect_two_shards_samples_per_s"] = measure_side_by_side(2, **shards)
    out["collect_two_shards_fraction"] = (out["collect_two_shards_samples_per_s"]
                                          / out["collect_one_process_samples_per_s"])
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hwysim.benchmarks.contended",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args(argv)
    results = {"quick": args.quick, "cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
               else os.cpu_count()}
    results.update(measure_contended({}, args.quick))
    print(json.dumps(results, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
