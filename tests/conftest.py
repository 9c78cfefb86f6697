"""Shared fixtures: the built-in tracks and a tiny planner dataset, built once per test session (the shared
helper functions are in tests/helpers.py)."""

import pytest

from helpers import track


@pytest.fixture(scope="session")
def train_track():
    return track("train")


@pytest.fixture(scope="session")
def eval_track():
    return track("eval")


@pytest.fixture(scope="session")
def planner_tiny_dataset(tmp_path_factory):
    """4 episodes x 600 steps of expert data (475 samples each, 2 shards) for the planner tests."""
    from hwysim.dataset.collect import CollectConfig, collect

    root = tmp_path_factory.mktemp("planner_tiny_dataset")
    collect(root, CollectConfig(episodes=4, steps_per_episode=600, seed=0, episodes_per_shard=2), n_envs=4,
            progress=False)
    return root


@pytest.fixture(scope="session")
def planner_tiny_checkpoint(planner_tiny_dataset, tmp_path_factory):
    """An mlp (small preset) trained for 2 steps of 8 samples on planner_tiny_dataset: RUN/best.pt."""
    from hwysim.cli import main

    run = tmp_path_factory.mktemp("planner_tiny_run")
    assert main(["train", "--data", str(planner_tiny_dataset), "--out", str(run), "--model", "mlp", "--max-steps",
                 "2", "--batch-size", "8", "--limit-val-batches", "1", "--val-fraction", "0.25", "--no-progress",
                 "--no-rerun"]) == 0
    return run / "best.pt"
