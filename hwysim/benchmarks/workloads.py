"""The workloads `hwysim bench` measures both quietly (suite.py) and beside a busy process (contended.py): the
collection job, and a small dataset with a fresh small planner deciding on the eval track."""
from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from hwysim.dataset.collect import CollectConfig, collect
from hwysim.dataset.reader import Dataset
from hwysim.dataset.storage import read_manifest
from hwysim.observe import Observer
from hwysim.sim import BatchSim
from hwysim.track import load_track
from planner.model import Planner, make_config
from planner.normalise import Normaliser
from planner.policy import ModelPolicy


def collect_config(quick: bool) -> dict:
    """The bench's collection job, quick or full: the quiet and the contended figure (contended.py) use it."""
    return dict(episodes=32, steps_per_episode=1000, n_envs=32) if quick else \
        dict(episodes=128, steps_per_episode=2000, n_envs=64)


def measure_collect(track_name: str = "train", episodes: int = 128, steps_per_episode: int = 2000,
                    n_envs: int = 64) -> dict:
    """collect_samples_per_s and dataset_bytes_per_sample of a collection into a temporary directory."""
    with tempfile.TemporaryDirectory(prefix="hwysim-bench-collect-") as tmp:
        collect(f"{tmp}/warm", CollectConfig(track=track_name, episodes=2, steps_per_episode=300),
                n_envs=2, progress=False)  # compile outside the timing
        config = CollectConfig(track=track_name, episodes=episodes, steps_per_episode=steps_per_episode,
                               episodes_per_shard=max(1, episodes // 4))
        summary = collect(f"{tmp}/data", config, n_envs=n_envs, progress=False)
        totals = read_manifest(Path(tmp) / "data")["totals"]
    return {"collect_samples_per_s": summary["samples_per_s"],
            "dataset_bytes_per_sample": totals["bytes"] / max(totals["samples"], 1),
            "collect_samples": summary["samples"]}


EVAL_BENCH_ENVS = 150  # `hwysim eval --envs` default: the 3 x 50 episodes of the default protocol in one batch


def measure_eval_decisions_per_s(model, normaliser, steps: int, n_envs: int = EVAL_BENCH_ENVS) -> float:
    """Decisions per second of `model` deciding every step for `n_envs` environments at 15 veh/km on the eval
    track (median over the steps after two warm-up ones)."""
    sim = BatchSim(load_track("eval"), n_envs, max_density_per_km=15.0)
    sim.reset(np.arange(n_envs), 15.0)
    observer = Observer(sim)
    policy = ModelPolicy(model, normaliser, sim, decision_period=sim.params.dt)  # decide every step
    policy.reset(np.arange(n_envs))
    timings = []
    for step in range(steps):
        obs = observer.observe()
        t0 = time.perf_counter()
        cmd_lane, cmd_speed = policy.act(obs)
        if step >= 2:
            timings.append(time.perf_counter() - t0)
        sim.step(cmd_lane, cmd_speed)
    return n_envs / statistics.median(timings)


def planner_fixture(data: Path):
    """Collect a small dataset into `data`; its normaliser and a fresh small swap_aux model (seeded)."""
    collect(data, CollectConfig(episodes=4, steps_per_episode=1500, episodes_per_shard=2), n_envs=4, progress=False)
    ds = Dataset(data)
    normaliser = Normaliser.fit(ds, np.arange(len(ds)))
    torch.manual_seed(0)
    return normaliser, Planner(make_config("swap_aux", "small"))
