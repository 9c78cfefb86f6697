"""`hwysim demo --quick`: the README's main job end to end (collect -> train -> eval -> .rrd)."""
from __future__ import annotations

import json

import pytest

from helpers import assert_one_line_error, hwysim


@pytest.mark.slow
def test_demo_quick_runs_end_to_end(tmp_path):
    out = tmp_path / "demo"
    result = hwysim("demo", "--quick", "--out", out, threads=None, timeout=900)  # threads as a user runs it
    assert result.returncode == 0, result.stderr[-2000:]
    assert "| Policy |" in result.stdout and "Everything is in" in result.stdout
    assert (out / "data" / "manifest.json").is_file()
    assert (out / "run" / "checkpoint.pt").is_file()
    table = (out / "eval" / "table.md").read_text()
    assert "expert" in table and "swap_aux" in table
    assert table.strip() in result.stdout  # the table the demo prints is the one it writes
    rows = json.loads((out / "eval" / "results.json").read_text())["episodes"]
    assert len(rows) == 6  # 2 policies x 3 densities x 1 episode
    # --quick: 600-step episodes, too short for a lap; they end by the step budget or a collision
    for row in rows:
        assert not row["completed"] and (row["collision"] or row["steps"] == 600), row
    expert = [row for row in rows if row["policy"] == "expert"]
    assert len(expert) == 3 and not any(row["collision"] for row in expert)
    assert sorted(row["density"] for row in expert) == [5.0, 15.0, 25.0]
    assert len(list((out / "eval" / "recordings").rglob("*.rrd"))) == 6

    assert_one_line_error(hwysim("demo", "--quick", "--out", out, timeout=60), "--overwrite")
