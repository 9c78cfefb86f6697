"""`hwysim collect` and `hwysim stats` on the command line (docs/concepts/dataset.md): bad flags give one clear error line
and exit 2; the stats figures (the paper's Table 1 rows) agree with the manifest and the shard files."""

import json

import numpy as np
import pytest

from helpers import assert_one_line_error, hwysim
from hwysim.dataset.schema import LABEL_LEFT, LABEL_RIGHT


BAD_FLAGS = [
    (["--episodes", "-1"], "--episodes must be at least 1"),
    (["--episodes", "0"], "--episodes must be at least 1"),
    (["--density-min", "30", "--density-max", "10"], "--density-min (30) must not exceed --density-max (10)"),
    (["--track", "no-such-track"], "unknown track 'no-such-track'"),
    (["--density-max", "61"], "--density-max must be between 0 and 60"),
    (["--density-min", "-5"], "--density-min must be between 0 and 60"),
    (["--envs", "0"], "--envs must be at least 1"),
    (["--shard-index", "2", "--num-shards", "2"], "--shard-index"),
    (["--shard-index", "-1"], "--shard-index"),
    (["--num-shards", "0"], "--num-shards must be at least 1"),
    (["--steps-per-episode", "50"], "--steps-per-episode must be at least 200"),
    (["--episodes-per-shard", "0"], "--episodes-per-shard must be at least 1"),
    (["--seed", "-3"], "--seed must be non-negative"),
    (["--episodes", "many"], "invalid int value"),
    (["--density-max", "lots"], "invalid float value"),
]


@pytest.mark.parametrize("flags, message", BAD_FLAGS, ids=[" ".join(f) for f, _ in BAD_FLAGS])
def test_bad_flag_gives_one_line_and_exit_2(tmp_path, flags, message):
    out = tmp_path / "out"
    done = hwysim("collect", "--out", out, "--episodes", "2", "--steps-per-episode", "300", "--envs", "2",
                  "--no-progress", *flags)
    assert_one_line_error(done, message, prefix="hwysim collect: error: ")
    assert done.stdout == ""
    assert not out.exists()  # checked before anything is created


def test_missing_out_and_unknown_option():
    for args, message in ((["collect", "--episodes", "2"], "--out"), (["collect", "--out", "x", "--bogus"], "--bogus"),
                          (["stats"], "dir")):
        assert_one_line_error(hwysim(*args), message)


# --------------------------------------------------------------------------- stats
@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """3 episodes of 500 steps in 2 shards; seed 0 has left and right changes and several speed limits."""
    out = tmp_path_factory.mktemp("cli") / "data"
    done = hwysim("collect", "--out", out, "--episodes", "3", "--steps-per-episode", "500", "--seed", "0",
                  "--envs", "3", "--episodes-per-shard", "2", "--no-progress", "--json")
    assert done.returncode == 0, done.stderr
    return out, json.loads(done.stdout)


def direct_figures(root):
    """The Table 1 figures computed straight from manifest.json and the .npy files (no reader)."""
    manifest = json.loads((root / "manifest.json").read_text())
    names = [s["name"] for s in manifest["shards"]]

    def load(name):
        return np.concatenate([np.load(root / "shards" / shard / f"{name}.npy") for shard in names])

    label0 = load("future_label")[:, 0]
    speed = load("ego_speed")
    raw_steps = load("episodes.raw_steps")
    samples = load("episodes.samples")
    return manifest, {
        "episodes": len(load("episodes.episode")),
        "samples_raw": int(raw_steps.sum()),
        "samples_processed": len(load("step")),
        "samples_per_episode_raw": float(raw_steps.mean()),
        "samples_per_episode_processed": float(samples.mean()),
        "lane_change_commands_raw_left": int(load("episodes.raw_left_commands").sum()),
        "lane_change_commands_raw_right": int(load("episodes.raw_right_commands").sum()),
        "lane_change_samples_processed_left": int((label0 == LABEL_LEFT).sum()),
        "lane_change_samples_processed_right": int((label0 == LABEL_RIGHT).sum()),
        "transition_samples": int(load("ego_moving_laterally").sum()),  # the definition of a transition
        "speed_limits_kmh": sorted({int(round(float(v) * 3.6)) for v in load("speed_limit")}),
        "ego_speed_min_mps": float(speed.min()),
        "ego_speed_max_mps": float(speed.max()),
        "bytes": sum(p.stat().st_size for p in (root / "shards").rglob("*.npy")),
    }


def test_stats_json_agrees_with_manifest_and_files(dataset):
    root, summary = dataset
    done = hwysim("stats", root, "--json")
    assert done.returncode == 0, done.stderr
    stats = json.loads(done.stdout)
    manifest, direct = direct_figures(root)
    for key, value in direct.items():
        assert stats[key] == pytest.approx(value), key
    assert stats["episodes"] == manifest["totals"]["episodes"] == 3
    assert stats["samples_processed"] == manifest["totals"]["samples"] == summary["samples"]
    assert stats["samples_raw"] == summary["raw_steps"] == 3 * 500  # no collision in this dataset
    assert stats["samples_processed"] == 3 * (500 - 125)
    assert stats["bytes"] == manifest["totals"]["bytes"]
    assert stats["bytes_per_sample"] == pytest.approx(stats["bytes"] / stats["samples_processed"])
    # the dataset is not degenerate: the figures below really are checked
    assert stats["lane_change_commands_raw_left"] > 0 and stats["lane_change_commands_raw_right"] > 0
    assert stats["lane_change_samples_processed_left"] > 0 and stats["lane_change_samples_processed_right"] > 0
    assert stats["transition_samples"] > 0
    assert len(stats["speed_limits_kmh"]) >= 2
    assert set(stats["speed_limits_kmh"]) <= {30, 40, 50, 60, 70, 80}
    assert 0 <= stats["ego_speed_min_mps"] < stats["ego_speed_max_mps"] <= 80 / 3.6 + 1
    # augmentation makes more labelled samples than commands: up to 14 per command by default (the paper: 13.4)
    # (here two of the three commands come at step 0, where the window is clipped to the command's own step)
    assert stats["lane_change_samples_processed_left"] >= stats["lane_change_commands_raw_left"]
    assert stats["lane_change_samples_processed_right"] >= stats["lane_change_commands_raw_right"]
    commands = stats["lane_change_commands_raw_left"] + stats["lane_change_commands_raw_right"]
    labelled = stats["lane_change_samples_processed_left"] + stats["lane_change_samples_processed_right"]
    assert stats["labelled_step0_samples_per_command"] == pytest.approx(labelled / commands)
    # at most 14: fewer where a window is clipped at the start or a command lies in the dropped tail
    assert 0 < stats["labelled_step0_samples_per_command"] <= 14
    assert stats["augment_steps"] == 13 and not stats["label_signalling"]
    assert 5 <= stats["density_min_veh_per_km"] <= stats["density_max_veh_per_km"] <= 35
    assert stats["collision_episodes"] == 0


def table_rows(text):
    rows = {}
    for line in text.strip().splitlines()[2:]:
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        rows[cells[0]] = cells[1]
    return rows


def test_stats_prints_table1_rows(dataset):
    root, _ = dataset
    done = hwysim("stats", root)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.strip().splitlines()
    assert lines[0].startswith("| |") and set(lines[1].replace("|", "").split()) == {"---"}
    rows = table_rows(done.stdout)
    _, d = direct_figures(root)
    assert rows["Samples (raw / processed)"] == f"{d['samples_raw']:,} / {d['samples_processed']:,}" == "1,500 / 1,125"
    assert rows["Episodes (after processing)"] == f"{d['episodes']} ({d['episodes']})" == "3 (3)"
    assert rows["Samples per episode (raw / processed)"] == "500 / 375"
    assert rows["Lane-change commands, raw (left / right)"] == \
        f"{d['lane_change_commands_raw_left']} / {d['lane_change_commands_raw_right']}"
    assert rows["Lane-change samples after augmentation (left / right)"] == \
        f"{d['lane_change_samples_processed_left']:,} / {d['lane_change_samples_processed_right']:,}"
    assert rows["Transition samples"] == f"{d['transition_samples']:,}"
    assert rows["Speed-limit values (km/h)"] == ", ".join(str(v) for v in d["speed_limits_kmh"])
    assert rows["Ego speed range (m/s)"] == f"{d['ego_speed_min_mps']:.1f} - {d['ego_speed_max_mps']:.1f}"
    size = rows["Size (bytes; per sample)"]
    assert size.startswith(f"{d['bytes']:,};")
    assert "Density range (veh/km)" in rows and "Episodes ending in a collision" in rows
    # the paper's column is there for comparison
    assert "8,970,692 / 8,206,442" in done.stdout and "900 (834)" in done.stdout
    for quoted in ("10,000 / 9,839", "2,648 / 2,499", "35,859 / 33,260", "69,119 / 5,147 = 13.4"):
        assert quoted in done.stdout, quoted
    assert rows["Labelled step-0 samples per command"].endswith("(window 13 steps)")
    # --verify on an intact dataset prints the same table
    verified = hwysim("stats", root, "--verify")
    assert verified.returncode == 0 and verified.stdout == done.stdout


def test_stats_of_a_non_dataset_is_one_line(tmp_path):
    assert_one_line_error(hwysim("stats", tmp_path), "not a hwysim dataset", prefix="hwysim stats: error: ")
