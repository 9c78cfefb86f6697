"""Every copyable example of examples/ runs, at small sizes, and prints what its docstring promises."""
from __future__ import annotations

import pytest

from helpers import load_example


def test_own_policy_prints_its_table_2_row_beside_the_experts(capsys):
    table = load_example("own_policy").main(["--episodes", "2", "--max-steps", "1000", "--envs", "4"])
    assert capsys.readouterr().out.strip() == table
    cells = [[cell.strip() for cell in row.split("|")[1:3]] for row in table.splitlines()[2:]]
    assert cells == [["expert", "15"], ["overtake-slow-cars", "15"], ["expert", "25"], ["overtake-slow-cars", "25"]]


def test_own_track_loads_validates_and_drives_the_toml_track(capsys):
    result = load_example("own_track").main(["--envs", "2", "--steps", "300"])
    out = capsys.readouterr().out
    assert result["track"] == "my_oval" and result["episodes"] == 2
    assert "my_oval" in out and "a broken copy is refused" in out
    assert "broken.toml" in result["error"] and "\n" not in result["error"]
    assert 10.0 < result["mean_speed_kmh"] < 100.0


def test_read_dataset_reads_numpy_memmaps_and_a_torch_loader(capsys):
    pytest.importorskip("torch")
    result = load_example("read_dataset").main(["--episodes", "2", "--steps-per-episode", "400"])
    assert result["samples"] > 0 and sum(result["label_counts"]) == result["samples"]
    shapes = result["batch_shapes"]
    batch = shapes["objects"][0]
    assert shapes["objects"] == (batch, 6, 106) and shapes["images"] == (batch, 6, 100, 50)
    assert shapes["lane_change"] == (batch, 5) and 0 < batch <= min(32, result["train_samples"])
