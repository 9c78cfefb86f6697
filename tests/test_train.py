"""`hwysim train`: determinism, exact resume, checkpoints and bad input (DDP under torchrun: test_ddp_sync.py)."""

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from helpers import assert_one_line_error, hwysim, in_process, track
from hwysim.cli import main
from planner.checkpoint import load_checkpoint, load_planner
from planner.data import PlannerData, split_episodes
from planner.model import VARIANTS, ModelConfig

# 2 epochs of 2 batches of 4 samples: 4 optimiser steps; validation on 2 batches
COMMON = ["--batch-size", "4", "--epochs", "2", "--limit-train-batches", "2", "--limit-val-batches", "2",
          "--log-every", "1", "--val-fraction", "0.25", "--no-progress"]
LOSS_KEYS = ("train_loss_total", "train_loss_lane_change", "train_loss_speed", "train_loss_bezier",
             "train_loss_car_network", "val_loss_total", "val_lc_accuracy", "val_ade")


@pytest.fixture(scope="module")
def data_dir(planner_tiny_dataset):
    return planner_tiny_dataset


def train_cli(*args) -> int:
    return main(["train", *[str(a) for a in args]])


@pytest.fixture(scope="module")
def runs(data_dir, tmp_path_factory):
    """An uninterrupted swap_aux run, and the same run stopped by --max-steps 3 (mid epoch 2) and resumed."""
    base = tmp_path_factory.mktemp("runs")
    full, interrupted = base / "full", base / "interrupted"
    assert train_cli("--data", data_dir, "--out", full, "--model", "swap_aux", "--seed", "7", *COMMON) == 0
    assert train_cli("--data", data_dir, "--out", interrupted, "--model", "swap_aux", "--seed", "7", *COMMON,
                     "--max-steps", "3") == 0
    stopped = load_checkpoint(interrupted / "checkpoint.pt")
    assert train_cli("--data", data_dir, "--out", interrupted, "--model", "swap_aux", *COMMON, "--resume") == 0
    return full, interrupted, stopped


def complete(history):
    return [r for r in history if not r["partial"]]


def test_same_seed_same_first_epoch_losses(runs):
    full, _, stopped = runs
    a = complete(load_checkpoint(full / "checkpoint.pt")["history"])[0]
    b = complete(stopped["history"])[0]  # the second run's first epoch, computed independently
    for key in LOSS_KEYS:
        assert a[key] == b[key], key
    assert stopped["global_step"] == 3 and stopped["epoch"] == 1 and stopped["batch_in_epoch"] == 1
    assert stopped["history"][-1]["partial"] is True


def test_seed_0_is_a_seed_like_any_other(data_dir, tmp_path):
    """Guards against --seed 0 handled as "no seed" (`if seed:` before seeding torch, numpy and python): two runs
    with --seed 0 in one process end with identical weights (unseeded, the second run would start from the RNG
    state the first left)."""
    states = []
    for k in range(2):
        assert train_cli("--data", data_dir, "--out", tmp_path / f"run{k}", "--model", "mlp", "--seed", "0",
                         *COMMON, "--max-steps", "1", "--no-rerun") == 0
        states.append(load_checkpoint(tmp_path / f"run{k}" / "checkpoint.pt")["model_state"])
    assert states[0].keys() == states[1].keys()
    for key in states[0]:
        assert torch.equal(states[0][key], states[1][key]), key


def test_interrupted_and_resumed_run_matches_uninterrupted(runs):
    full, interrupted, _ = runs
    a, b = load_checkpoint(full / "checkpoint.pt"), load_checkpoint(interrupted / "checkpoint.pt")
    assert a["global_step"] == b["global_step"] == 4 and a["epoch"] == b["epoch"] == 2
    assert a["model_state"].keys() == b["model_state"].keys()
    for key in a["model_state"]:
        assert torch.equal(a["model_state"][key], b["model_state"][key]), key
    for x, y in zip(complete(a["history"]), complete(b["history"]), strict=True):
        for key in LOSS_KEYS:
            assert x[key] == y[key], key
    assert torch.equal(a["curves"]["total"], b["curves"]["total"])
    assert torch.equal(a["optimizer_state"]["state"][0]["exp_avg"], b["optimizer_state"]["state"][0]["exp_avg"])


def test_checkpoint_loads_weights_only_and_carries_everything(runs, data_dir):
    full = runs[0]
    raw = torch.load(full / "checkpoint.pt", weights_only=True)
    config = ModelConfig.from_dict(raw["model_config"])
    assert config.variant == "swap_aux" and config.image_encoder == "small_cnn" and raw["preset"] == "small"
    norm = raw["normalisation"]
    assert len(norm["object_mean"]) == 106 and len(norm["image_lut"]) == 256 and norm["speed_std"] > 0
    assert len(raw["class_weights"]) == 4 and torch.all(torch.isfinite(raw["class_weights"]))
    assert raw["dataset"]["schema_version"] == 1 and raw["dataset"]["totals"]["episodes"] == 4
    assert len(raw["split"]["val_episodes"]) == 1
    assert [r["epoch"] for r in raw["history"]] == [1, 2]
    assert raw["history"][-1]["val_lc_accuracy"] is not None and raw["history"][-1]["val_ade"] > 0
    assert raw["train_config"]["seed"] == 7 and raw["train_config"]["lr"] == 1e-4
    assert tuple(raw["optimizer_state"]["param_groups"][0]["betas"]) == (0.5, 0.999)  # the paper's Adam
    assert raw["train_config"]["speed_target"] == "set"  # the default
    lines = [json.loads(line) for line in (full / "metrics.jsonl").read_text().splitlines()]
    assert [line["epoch"] for line in lines] == [1, 2]
    assert lines[-1]["train_loss_total"] == raw["history"][-1]["train_loss_total"]
    assert (full / "training.rrd").read_bytes()[:4] == b"RRF2"  # a Rerun recording
    assert sorted(p.name for p in full.iterdir()) == ["best.pt", "checkpoint.pt", "metrics.jsonl", "training.rrd"]
    # inference: the checkpoint alone rebuilds the model and its normalisation
    model, normaliser, _ = load_planner(full / "checkpoint.pt")
    from hwysim.dataset.reader import Dataset

    ds = Dataset(data_dir)
    data = PlannerData(ds, split_episodes(ds, 0.25).val_rows, normaliser, track("train"))
    batch = data[[0, 1]]
    with torch.no_grad():
        out = model(batch["objects"], batch["frame_mask"], batch["object_mask"], batch["images"])
    assert tuple(out["lane_change"].shape) == (2, 5, 4)


def test_best_checkpoint_holds_the_best_validation_score(runs):
    from planner.metrics import selection_score

    full = runs[0]
    last = load_checkpoint(full / "checkpoint.pt")
    best = load_checkpoint(full / "best.pt")
    scores = [r["val_score"] for r in last["history"]]
    assert all(s == selection_score(r) and s is not None for s, r in zip(scores, last["history"]))
    winner = last["history"][scores.index(max(scores))]
    assert best["global_step"] == winner["step"] == last["best"]["step"]
    assert best["best"]["score"] == max(scores) == last["best"]["score"]
    assert best["history"][-1]["val_score"] == max(scores)


def test_val_every_validates_mid_epoch_without_changing_training(runs, data_dir, tmp_path):
    out = tmp_path / "val_every"
    assert train_cli("--data", data_dir, "--out", out, "--model", "swap_aux", "--seed", "7", *COMMON,
                     "--val-every", "1") == 0
    run = load_checkpoint(out / "checkpoint.pt")
    assert [(r["step"], r["partial"]) for r in run["history"]] == [(1, True), (2, False), (3, True), (4, False)]
    assert all(r["val_lc_accuracy"] is not None for r in run["history"])
    full = load_checkpoint(runs[0] / "checkpoint.pt")  # the same run validated once per epoch
    for key in full["model_state"]:
        assert torch.equal(full["model_state"][key], run["model_state"][key]), key


def test_class_weighting_is_stored_logged_and_kept_on_resume(runs, data_dir, tmp_path):
    from planner.losses import class_weights_for

    default = load_checkpoint(runs[0] / "checkpoint.pt")
    assert default["train_config"]["class_weights"] == "inverse-frequency"
    out = tmp_path / "sqrt"
    assert train_cli("--data", data_dir, "--out", out, "--model", "mlp", "--class-weights", "sqrt", *COMMON,
                     "--max-steps", "1") == 0
    assert train_cli("--data", data_dir, "--out", out, "--model", "mlp", *COMMON, "--resume") == 0
    run = load_checkpoint(out / "checkpoint.pt")
    assert run["train_config"]["class_weights"] == "sqrt" and run["global_step"] == 4
    assert torch.equal(run["class_weights"], class_weights_for(run["class_counts"], "sqrt"))
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert len(records) >= 2 and all(r["class_weights"] == "sqrt" for r in records)
    unweighted = tmp_path / "none"
    assert train_cli("--data", data_dir, "--out", unweighted, "--model", "mlp", "--class-weights", "none", *COMMON,
                     "--max-steps", "1") == 0
    assert torch.equal(load_checkpoint(unweighted / "checkpoint.pt")["class_weights"], torch.ones(4))


def test_validation_reports_event_metrics_over_whole_episodes_only(data_dir, tmp_path):
    import numpy as np

    from hwysim.dataset.reader import Dataset
    from planner.event_metrics import EVENT_KEYS

    out = tmp_path / "events"
    assert train_cli("--data", data_dir, "--out", out, "--model", "mlp", "--batch-size", "64", "--max-steps", "1",
                     "--val-fraction", "0.25", "--no-progress", "--no-rerun") == 0
    record = load_checkpoint(out / "checkpoint.pt")["history"][-1]
    assert all(f"val_{key}" in record for key in EVENT_KEYS)
    ds = Dataset(data_dir)
    val_rows = split_episodes(ds, 0.25).val_rows
    commands = ds.take("command", val_rows)
    assert record["val_event_both_expert"] == int(np.count_nonzero(commands)) > 0
    assert record["val_event_both_predicted"] >= 0
    partial = load_checkpoint(runs_dir_of(data_dir, tmp_path) / "checkpoint.pt")["history"][-1]
    assert partial["val_event_both_expert"] is None  # --limit-val-batches: a subset of the samples


def runs_dir_of(data_dir, tmp_path):
    out = tmp_path / "limited"
    assert train_cli("--data", data_dir, "--out", out, "--model", "mlp", *COMMON, "--max-steps", "1") == 0
    return out


def test_training_on_two_datasets_sees_both(data_dir, tmp_path):
    import numpy as np

    from hwysim.dataset.collect import CollectConfig, collect
    from hwysim.dataset.multi import EPISODE_ID_STRIDE, MultiDataset
    from hwysim.dataset.reader import Dataset
    from planner.data import class_counts

    second = tmp_path / "second"
    collect(second, CollectConfig(episodes=2, steps_per_episode=600, seed=5, episodes_per_shard=2), n_envs=2,
            progress=False)
    out = tmp_path / "both"
    args = ["--data", data_dir, "--data", second, "--out", out, "--model", "mlp", "--batch-size", "8",
            "--limit-train-batches", "2", "--limit-val-batches", "1", "--val-fraction", "0.35", "--no-progress",
            "--no-rerun"]
    assert train_cli(*args, "--max-steps", "1") == 0
    assert train_cli(*args, "--max-steps", "2", "--resume") == 0  # the same two datasets resume
    run = load_checkpoint(out / "checkpoint.pt")
    episodes = sorted(run["split"]["train_episodes"] + run["split"]["val_episodes"])
    assert episodes == [0, 1, 2, 3, EPISODE_ID_STRIDE, EPISODE_ID_STRIDE + 1] and run["global_step"] == 2
    one, two = Dataset(data_dir), Dataset(second)
    both = MultiDataset([one, two])
    assert len(both) == len(one) + len(two)
    assert np.array_equal(both.take("ego_x", np.arange(len(one), len(both))), two.column("ego_x"))
    assert np.array_equal(both.column("episode")[len(one):], two.column("episode") + EPISODE_ID_STRIDE)
    split = split_episodes(both, 0.35)
    assert run["class_counts"] == class_counts(both, split.train_rows).tolist()
    history, valid = both.history_rows(np.array([len(one), len(one) + 60]))  # no history crosses datasets
    assert np.array_equal(valid[0], [True] + [False] * 5) and history.min() >= len(one)
    single = tmp_path / "single"
    assert train_cli("--data", second, "--out", single, "--model", "mlp", "--batch-size", "8", "--max-steps", "1",
                     "--limit-val-batches", "1", "--val-fraction", "0.5", "--no-progress", "--no-rerun") == 0
    assert load_checkpoint(single / "checkpoint.pt")["dataset"]["config"]["seed"] == 5  # one --data: as before


def test_set_speed_targets_follow_the_expert_set_speed(data_dir, tmp_path):
    import numpy as np

    from hwysim.dataset.reader import Dataset
    from planner.data import set_speed_targets

    ds = Dataset(data_dir)
    start, count = int(ds.episodes["start_row"][1]), int(ds.episodes["samples"][1])
    rows = np.array([start, start + 30, start + count - 60, start + count - 1])
    targets = set_speed_targets(ds, rows)  # (4, 5)
    set_speed = ds.take("set_speed", np.arange(start, start + count))  # the episode's set speeds
    local = rows - start
    expected = set_speed[np.minimum(local[:, None] + 25 * np.arange(5), count - 1)]
    assert np.array_equal(targets, expected)
    assert np.all(targets[3] == set_speed[-1])  # the last sample: its own set speed throughout
    assert np.array_equal(targets[0], set_speed[[0, 25, 50, 75, 100]])
    out = tmp_path / "set"
    assert train_cli("--data", data_dir, "--out", out, "--model", "mlp", *COMMON, "--speed-target", "future",
                     "--max-steps", "1") == 0
    assert load_checkpoint(out / "checkpoint.pt")["train_config"]["speed_target"] == "future"


# DDP under torchrun (one checkpoint by rank 0, synchronised weights): tests/test_ddp_sync.py


# ---------------------------------------------------------------------------------------------- bad input
def snapshot(folder: Path) -> dict:
    if not folder.exists():
        return {}
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


@pytest.fixture(scope="module")
def bad_inputs(runs, data_dir, tmp_path_factory):
    """Broken copies of the dataset and the run."""
    base = tmp_path_factory.mktemp("bad")
    corrupt = base / "corrupt"
    shutil.copytree(data_dir, corrupt)
    column = corrupt / "shards" / "shard-00001" / "obj_x.npy"
    column.write_bytes(column.read_bytes()[: column.stat().st_size // 2])
    garbage = base / "garbage"
    shutil.copytree(data_dir, garbage)
    (garbage / "manifest.json").write_text("{ not json")
    schema = base / "schema"
    shutil.copytree(data_dir, schema)
    manifest = json.loads((schema / "manifest.json").read_text())
    manifest["schema_version"] = 99
    (schema / "manifest.json").write_text(json.dumps(manifest))
    truncated_run = base / "truncated_run"
    shutil.copytree(runs[0], truncated_run)
    ckpt = truncated_run / "checkpoint.pt"
    ckpt.write_bytes(ckpt.read_bytes()[: ckpt.stat().st_size // 2])
    old_schema_run = base / "old_schema_run"
    shutil.copytree(runs[0], old_schema_run)
    payload = torch.load(old_schema_run / "checkpoint.pt", weights_only=True)
    payload["dataset"]["schema_version"] = 0
    torch.save(payload, old_schema_run / "checkpoint.pt")
    return {"corrupt": corrupt, "garbage": garbage, "schema": schema, "truncated_run": truncated_run,
            "old_schema_run": old_schema_run, "missing": base / "no-such-dataset"}


CASES = {
    # name: (args builder(data, run, bad) -> argv, fragment of the error line)
    "missing data dir": (lambda d, r, b: ["--data", b["missing"], "--out", r, "--model", "swap_aux", "--resume"],
                         "no such dataset directory"),
    "corrupt column file": (lambda d, r, b: ["--data", b["corrupt"], "--out", r, "--model", "swap_aux", "--resume"],
                            "obj_x.npy"),
    "garbage manifest": (lambda d, r, b: ["--data", b["garbage"], "--out", r, "--model", "swap_aux", "--resume"],
                         "unreadable manifest"),
    "other schema version": (lambda d, r, b: ["--data", b["schema"], "--out", r, "--model", "swap_aux", "--resume"],
                             "schema version 99"),
    "unknown model": (lambda d, r, b: ["--data", d, "--out", r, "--model", "swap_transformer", "--resume"],
                      "invalid choice"),
    "resume other variant": (lambda d, r, b: ["--data", d, "--out", r, "--model", "mlp", "--resume"],
                             "checkpoint of model 'swap_aux'"),
    "truncated checkpoint": (lambda d, r, b: ["--data", d, "--out", b["truncated_run"], "--model", "swap_aux",
                                              "--resume"], "unreadable or truncated checkpoint"),
    "checkpoint of another schema": (lambda d, r, b: ["--data", d, "--out", b["old_schema_run"], "--model",
                                                      "swap_aux", "--resume"], "schema version 0"),
    "existing run without resume": (lambda d, r, b: ["--data", d, "--out", r, "--model", "swap_aux"],
                                    "already holds a training run"),
    "resume with another seed": (lambda d, r, b: ["--data", d, "--out", r, "--model", "swap_aux", "--resume",
                                                  "--seed", "8"], "--seed 7"),
    "resume with another speed target": (lambda d, r, b: ["--data", d, "--out", r, "--model", "swap_aux",
                                                          "--resume", "--speed-target", "future"],
                                         "--speed-target set"),
    "resume with another precision": (lambda d, r, b: ["--data", d, "--out", r, "--model", "swap_aux", "--resume",
                                                       "--precision", "bf16"], "--precision fp32"),
    "unknown precision": (lambda d, r, b: ["--data", d, "--out", r, "--model", "swap_aux", "--precision", "fp16"],
                          "invalid choice"),
    "negative Bezier weight": (lambda d, r, b: ["--data", d, "--out", r, "--model", "swap_aux", "--bezier-weight",
                                                "-1"], "--bezier-weight must be a non-negative number"),
    "speed expectile of 1": (lambda d, r, b: ["--data", d, "--out", r, "--model", "swap_aux", "--speed-expectile",
                                              "1"], "--speed-expectile must be in (0, 1)"),
    "resume with another speed expectile": (lambda d, r, b: ["--data", d, "--out", r, "--model", "swap_aux",
                                                             "--resume", "--speed-expectile", "0.3"],
                                            "--speed-expectile 0.5"),
    "unknown class weighting": (lambda d, r, b: ["--data", d, "--out", r, "--model", "swap_aux", "--class-weights",
                                                 "log"], "invalid choice"),
    "resume with another class weighting": (lambda d, r, b: ["--data", d, "--out", r, "--model", "swap_aux",
                                                             "--resume", "--class-weights", "none"],
                                            "--class-weights inverse-frequency"),
    "unknown speed target": (lambda d, r, b: ["--data", d, "--out", r, "--model", "swap_aux", "--speed-target",
                                              "limit"], "invalid choice"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_one_error_line_exit_2_nothing_touched(case, runs, data_dir, bad_inputs, capsys):
    build, fragment = CASES[case]
    argv = [str(a) for a in build(data_dir, runs[0], bad_inputs)] + COMMON
    out = Path(argv[argv.index("--out") + 1])
    before = snapshot(out)
    try:
        code = main(["train", *argv])
    except SystemExit as exit_:  # argparse
        code = exit_.code
    assert_one_line_error(in_process(code, capsys), fragment, prefix="hwysim train: error:")
    assert snapshot(out) == before


def test_bad_input_in_a_real_process_no_traceback_nothing_created(bad_inputs, tmp_path):
    out = tmp_path / "never-created"
    for data in (bad_inputs["missing"], bad_inputs["corrupt"]):
        assert_one_line_error(hwysim("train", "--data", data, "--out", out, "--model", "mlp", timeout=120),
                              prefix="hwysim train: error:")
        assert not out.exists()


def test_cli_stays_torch_free_and_lists_every_variant():
    from hwysim.commands import train as command

    assert command.VARIANTS == VARIANTS
    code = "import sys, hwysim.cli; hwysim.cli.build_parser(); print('torch' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.stdout.strip() == "False", done.stderr


def test_rng_states_survive_a_weights_only_round_trip(tmp_path):
    import random

    import numpy as np

    from planner.checkpoint import rng_state, save_checkpoint, set_rng_state

    torch.manual_seed(3)
    np.random.seed(3)
    random.seed(3)
    save_checkpoint(tmp_path / "rng.pt", {"rng": rng_state()})
    first = (torch.rand(3), np.random.rand(3), random.random())
    set_rng_state(torch.load(tmp_path / "rng.pt", weights_only=True)["rng"])
    again = (torch.rand(3), np.random.rand(3), random.random())
    assert torch.equal(first[0], again[0]) and np.array_equal(first[1], again[1]) and first[2] == again[2]
    assert [p.name for p in tmp_path.iterdir()] == ["rng.pt"]  # no temporary file left
