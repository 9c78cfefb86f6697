"""The PPO example runs end to end for a few hundred environment steps and writes its curve and summary."""

import csv
import json

import pytest

from helpers import load_example

pytest.importorskip("gymnasium")
pytest.importorskip("torch")


def test_ppo_example_smoke(tmp_path):
    summary = load_example("train_ppo").main(["--iterations", "3", "--envs", "8", "--rollout", "16",
                                              "--eval-episodes", "4", "--episode-s", "10", "--eval-every", "2",
                                              "--out", str(tmp_path)])
    rows = list(csv.DictReader(open(tmp_path / "curve.csv")))
    assert [int(r["env_steps"]) for r in rows] == [128, 256, 384]  # 3 iterations x 8 envs x 16 decisions
    assert rows[1]["eval_return"] and rows[2]["eval_return"]
    saved = json.loads((tmp_path / "summary.json").read_text())
    for policy in ("random", "keep_lane", "ppo"):
        assert saved[policy]["episodes"] == 4 and saved[policy]["mean"] == summary[policy]["mean"]
    assert (tmp_path / "policy.pt").stat().st_size > 0
