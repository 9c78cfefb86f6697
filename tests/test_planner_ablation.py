"""`hwysim ablation`: a tiny end-to-end run, killed mid-way and resumed; --print-commands runs as printed."""

import hashlib
import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hwysim.cli import main
from hwysim.eval_protocol import BUILTIN_POLICIES
from planner.ablation_report import bootstrap_interval
from planner.decision import DecisionSettings

TINY = ["--variants", "mlp,transformer", "--seeds", "2", "--samples", "8", "--batch-size", "4", "--val-batches", "1",
        "--episodes", "1", "--densities", "5,15,25", "--eval-max-steps", "250", "--eval-envs", "3", "--no-progress"]
RUNS = ("mlp-seed0", "mlp-seed1", "transformer-seed0", "transformer-seed1")


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def check_reports(out: Path) -> None:
    table = (out / "table.md").read_text()
    for name in ("mlp", "transformer", *BUILTIN_POLICIES):  # every built-in policy is a reference row
        assert f"| {name} |" in table, name
    assert "Speed diff (m/s) @ 25" in table and "Right passes @ 5" in table
    assert "Keep-right violation share @ 5" in table and "Mean speed (m/s) @ 15" in table
    assert "Left lane changes @ 5" in table and "Travel Assist failures @ 25" in table
    offline = (out / "offline.md").read_text()
    assert "| mlp |" in offline and "| transformer |" in offline and "macro-F1 (step 0)" in offline
    results = json.loads((out / "results.json").read_text())
    assert sorted(f"{r['variant']}-seed{r['seed']}" for r in results["runs"]) == sorted(RUNS)
    assert all(r["steps"] == 2 for r in results["runs"])
    keys = {(e["policy"], e["density"]) for e in results["summary"]}
    assert keys == {(p, d) for p in ("mlp", "transformer", *BUILTIN_POLICIES) for d in (5.0, 15.0, 25.0)}
    assert all(e["episodes"] == (1 if e["policy"] in BUILTIN_POLICIES else 2) for e in results["summary"])
    # the pooling of seeds is the ablation's own, and explicit (guards the pooled-checkpoint bug's other side):
    # each run's `hwysim eval` has a row label of its own, and the report pools a variant's seeds, naming them
    for run in RUNS:
        episodes = json.loads((out / "runs" / run / "eval" / "results.json").read_text())["episodes"]
        assert {r["policy"] for r in episodes} == {f"{run.split('-')[0]} ({run}/best)"}, run
    assert all(e["seeds"] == ([] if e["policy"] in BUILTIN_POLICIES else [0, 1]) for e in results["summary"])
    assert all(e[m]["n"] == e["episodes"] for e in results["summary"]
               for m in ("left_lane_changes", "right_lane_changes", "ta_failures"))
    assert (out / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "curves.rrd").read_bytes()[:4] == b"RRF2"


@pytest.mark.slow
def test_tiny_ablation_killed_and_resumed(planner_tiny_dataset, tmp_path):
    out = tmp_path / "ablation"
    cmd = [sys.executable, "-m", "hwysim.cli", "ablation", "--data", str(planner_tiny_dataset), "--out", str(out),
           *TINY]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    process = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env,
                               start_new_session=True)
    deadline = time.time() + 300
    try:  # kill it once the third run has started (so the first two are finished)
        while not (out / "runs" / RUNS[2]).exists():
            assert process.poll() is None, process.stderr.read().decode()[-2000:]
            assert time.time() < deadline, "the first two runs took over 300 s"
            time.sleep(0.05)
    finally:
        os.killpg(process.pid, signal.SIGKILL)
        process.wait()
    from planner.ablation import AblationSettings, run_finished

    settings = AblationSettings.from_dict(json.loads((out / "ablation.json").read_text()))
    done = [run for run in RUNS if run_finished(settings, out / "runs" / run)]
    assert done[:2] == list(RUNS[:2]) and len(done) < len(RUNS), done
    assert not (out / "table.md").exists()
    before = {run: digest(out / "runs" / run / "checkpoint.pt") for run in done[:2]}
    assert main(["ablation", "--data", str(planner_tiny_dataset), "--out", str(out), *TINY]) == 0
    for run, value in before.items():  # finished runs are not retrained
        assert digest(out / "runs" / run / "checkpoint.pt") == value, run
    check_reports(out)
    # assembling again from the folder alone gives the same table
    table = (out / "table.md").read_text()
    assert main(["ablation", "--out", str(out)]) == 0
    assert (out / "table.md").read_text() == table


@pytest.mark.slow
def test_print_commands_run_as_printed(planner_tiny_dataset, tmp_path, capsys):
    out = tmp_path / "printed"
    one_run = [*TINY, "--variants", "transformer", "--seeds", "1"]  # each line is a fresh process: keep it short
    assert main(["ablation", "--data", str(planner_tiny_dataset), "--out", str(out), *one_run,
                 "--print-commands"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1 + 1 + len(BUILTIN_POLICIES)  # train, eval, one eval per reference policy
    assert " train " in lines[0] and all(" eval " in line for line in lines[1:])
    assert not (out / "runs").exists()  # nothing run
    env = {**os.environ, "OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}

    def run_lines(batch):  # as a scheduler would: each line on its own in a shell, independent lines at once
        started = [(line, subprocess.Popen(line, shell=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                           text=True, env=env)) for line in batch]
        for line, process in started:
            _, stderr = process.communicate(timeout=300)
            assert process.returncode == 0, (line, stderr[-2000:])

    run_lines(lines[:1])  # the training first: the model's evaluation reads its checkpoint
    run_lines(lines[1:])  # then the evaluations, side by side
    assert main(["ablation", "--out", str(out)]) == 0
    results = json.loads((out / "results.json").read_text())
    assert [(r["variant"], r["seed"], r["steps"]) for r in results["runs"]] == [("transformer", 0, 2)]
    assert {e["policy"] for e in results["summary"]} == {"transformer", *BUILTIN_POLICIES}
    assert "| transformer |" in (out / "table.md").read_text()


def test_assembling_an_unfinished_folder_is_one_error_line(planner_tiny_dataset, tmp_path, capsys):
    out = tmp_path / "unfinished"
    assert main(["ablation", "--data", str(planner_tiny_dataset), "--out", str(out), *TINY,
                 "--print-commands"]) == 0
    capsys.readouterr()
    assert main(["ablation", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not finished (train mlp-seed0" in err[0]
    assert main(["ablation", "--out", str(tmp_path / "empty")]) == 2
    assert "holds no ablation" in capsys.readouterr().err
    # other settings for the same folder are refused, naming what changed; fewer seeds or variants too
    assert main(["ablation", "--data", str(planner_tiny_dataset), "--out", str(out), *TINY, "--seeds", "1",
                 "--print-commands"]) == 2
    assert "other settings (seeds)" in capsys.readouterr().err
    assert main(["ablation", "--data", str(planner_tiny_dataset), "--out", str(out), *TINY, "--variants", "mlp",
                 "--print-commands"]) == 2
    assert "other settings (variants)" in capsys.readouterr().err
    assert main(["ablation", "--data", str(planner_tiny_dataset), "--out", str(out), *TINY, "--variants",
                 "swap_aux,mlp", "--lr", "0.01", "--print-commands"]) == 2
    assert "other settings (lr, variants)" in capsys.readouterr().err
    assert json.loads((out / "ablation.json").read_text())["variants"] == ["mlp", "transformer"]  # left as it was


@pytest.mark.slow
def test_an_ablation_grows_by_variants_and_seeds_keeping_its_runs(planner_tiny_dataset, tmp_path, capsys):
    out = tmp_path / "grown"
    common = ["ablation", "--data", str(planner_tiny_dataset), "--out", str(out), *TINY]
    assert main([*common, "--variants", "mlp", "--seeds", "1"]) == 0
    capsys.readouterr()
    first = (out / "runs" / "mlp-seed0" / "best.pt").read_bytes()
    assert main([*common, "--variants", "mlp,transformer", "--seeds", "2"]) == 0
    settings = json.loads((out / "ablation.json").read_text())
    assert settings["variants"] == ["mlp", "transformer"] and settings["seeds"] == 2
    assert (out / "runs" / "mlp-seed0" / "best.pt").read_bytes() == first  # kept, not trained again
    assert sorted(p.name for p in (out / "runs").iterdir()) == sorted(RUNS)
    results = json.loads((out / "results.json").read_text())
    assert sorted((r["variant"], r["seed"]) for r in results["runs"]) == [
        ("mlp", 0), ("mlp", 1), ("transformer", 0), ("transformer", 1)]
    assert main(["ablation", "--out", str(out)]) == 0  # the grown folder assembles from its settings alone
    assert main(["ablation", "--data", str(planner_tiny_dataset), "--out", str(out), "--variants", "mlp,lstm"]) == 2
    assert "unknown lstm" in capsys.readouterr().err


def test_bootstrap_interval_over_seeds():
    assert bootstrap_interval([200.0]) is None
    low, high = bootstrap_interval([200.0, 210.0, 220.0])
    assert 200.0 <= low < 210.0 < high <= 220.0
    assert bootstrap_interval([5.0, 5.0]) == [5.0, 5.0]


def test_precision_reaches_every_train_command_and_old_settings_are_fp32(tmp_path):
    from dataclasses import asdict

    from planner.ablation import AblationSettings, train_argv

    settings = AblationSettings(data="d", variants=["mlp"], precision="bf16", densities=[5.0])
    argv = train_argv(settings, tmp_path, "mlp", 0)
    assert argv[argv.index("--precision") + 1] == "bf16"
    old = {k: v for k, v in asdict(settings).items() if k != "precision"}  # an ablation.json from before the flag
    assert AblationSettings.from_dict(old).precision == "fp32"


def test_speed_expectile_reaches_every_train_command_and_the_table_and_old_settings_are_the_mse(tmp_path):
    from dataclasses import asdict

    from planner.ablation import AblationSettings, train_argv
    from planner.ablation_report import table_md

    settings = AblationSettings(data="d", variants=["mlp"], speed_expectile=0.25, densities=[5.0])
    argv = train_argv(settings, tmp_path, "mlp", 0)
    assert float(argv[argv.index("--speed-expectile") + 1]) == 0.25
    empty = {"densities": [5.0], "summary": []}
    assert "speed loss expectile 0.25" in table_md(empty, settings)
    old = {k: v for k, v in asdict(settings).items() if k != "speed_expectile"}  # from before the flag
    assert AblationSettings.from_dict(old).speed_expectile == 0.5
    assert "expectile" not in table_md(empty, AblationSettings.from_dict(old))


def test_table_reports_lane_changes_and_travel_assist_failures_per_episode(tmp_path):
    """table_md prints lane changes and Travel Assist failures as mean ± std per episode at every density."""
    import planner.ablation_report as report
    from planner.ablation import AblationSettings

    settings = AblationSettings(data="d", variants=["mlp"], seeds=1, densities=[5.0, 25.0])

    def episode(density, left, right, failures):
        return {"density": density, "left_lane_changes": left, "right_lane_changes": right, "ta_failures": failures}

    by_seed = {None: [episode(5.0, 2, 1, 0), episode(5.0, 4, 3, 2), episode(25.0, 7, 0, 5)]}
    summary = []
    for density in (5.0, 25.0):
        entry = {"policy": "expert", "density": density}
        for metric, _, _ in report.LANE_CHANGE_METRICS:
            entry[metric] = report._stats([r[metric] for r in by_seed[None] if r["density"] == density])
        summary.append(entry)
    table = report.table_md({"densities": [5.0, 25.0], "summary": summary}, settings)
    header = next(line for line in table.splitlines() if "Left lane changes @ 5" in line)
    row = table.splitlines()[table.splitlines().index(header) + 2]
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells == ["expert", "3.0 ± 1.0", "7.0 ± 0.0", "2.0 ± 1.0", "0.0 ± 0.0", "1.0 ± 1.0", "5.0 ± 0.0"]
    assert "Travel Assist failures @ 25" in header
    no_columns = report.table_md({"densities": [5.0], "summary": [{"policy": "x", "density": 5.0}]}, settings)
    assert "Left lane changes" not in no_columns  # an `hwysim eval` without these columns gets no empty table


# ---------------------------------------------------------------------------------------------- learning curves
CURVES = [*TINY, "--budgets", "4,8", "--class-weights", "sqrt", "--decision-hold", "2"]  # steps 1 and 2 of batch 4


@pytest.mark.slow
def test_learning_curve_ablation_killed_and_resumed(planner_tiny_dataset, tmp_path):
    """Two budgets: one run per variant x seed with a snapshot at each, every snapshot evaluated; a kill
    mid-training and a lost evaluation are redone, nothing else; the best model's card matches the run."""
    import torch

    from model_card_check import assert_card_reproduces
    from planner.ablation import AblationSettings, run_finished

    out = tmp_path / "curves"
    cmd = [sys.executable, "-m", "hwysim.cli", "ablation", "--data", str(planner_tiny_dataset), "--out", str(out),
           *CURVES]
    process = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                               env={**os.environ, "OMP_NUM_THREADS": "1"}, start_new_session=True)
    deadline = time.time() + 300
    try:  # kill it once the second run has started (so the first is finished with both snapshots)
        while not (out / "runs" / RUNS[1]).exists():
            assert process.poll() is None, process.stderr.read().decode()[-2000:]
            assert time.time() < deadline, "the first run took over 300 s"
            time.sleep(0.02)
    finally:
        os.killpg(process.pid, signal.SIGKILL)
        process.wait()
    settings = AblationSettings.from_dict(json.loads((out / "ablation.json").read_text()))
    assert settings.budgets == [4, 8] and settings.samples == 8 and settings.class_weights == "sqrt"
    assert settings.decision["hold"] == 2
    first = out / "runs" / RUNS[0]
    assert run_finished(settings, first)
    kept = {p.name: digest(p) for p in [first / "checkpoint.pt", *sorted((first / "snapshots").iterdir())]}
    assert sorted(kept) == ["checkpoint.pt", "samples-4.pt", "samples-8.pt"]
    assert main(["ablation", "--data", str(planner_tiny_dataset), "--out", str(out), *CURVES]) == 0
    for name, value in kept.items():  # the finished run is not retrained
        assert digest(first / ("snapshots" if name.startswith("samples") else "") / name) == value, name
    for run in RUNS:  # every snapshot is the run's checkpoint at its budget; the last one is the run's end
        folder = out / "runs" / run
        steps = [torch.load(folder / "snapshots" / f"samples-{b}.pt", weights_only=True)["global_step"]
                 for b in (4, 8)]
        assert steps == [1, 2], run
        final = torch.load(folder / "checkpoint.pt", weights_only=True)
        last = torch.load(folder / "snapshots" / "samples-8.pt", weights_only=True)
        assert all(torch.equal(final["model_state"][k], last["model_state"][k]) for k in final["model_state"])
        for budget in (4, 8):
            evaluated = json.loads((folder / f"eval-samples-{budget}" / "results.json").read_text())
            assert evaluated["config"]["decision"]["hold"] == 2
    check_reports(out)
    results = json.loads((out / "results.json").read_text())
    assert results["settings"]["budgets"] == [4, 8] and results["settings"]["class_weights"] == "sqrt"
    points = {(p["variant"], p["budget"], p["density"]): p for p in results["learning_curve"]}
    assert set(points) == {(v, b, d) for v in ("mlp", "transformer") for b in (4, 8) for d in (5.0, 15.0, 25.0)}
    assert all(p["episodes"] == 2 and p["seeds"] == [0, 1] for p in points.values())
    table = (out / "table.md").read_text()
    assert "class weights sqrt, decision layer hold 2" in table
    assert "| Variant | Samples seen | Time to finish (s) @ 5 |" in table
    assert "| mlp | 4 |" in table and "| transformer | 8 |" in table
    # a lost evaluation is redone, the others are not
    lost = out / "runs" / RUNS[3] / "eval-samples-4"
    others = {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*/eval*/results.json") if p.parent != lost}
    shutil.rmtree(lost)
    assert main(["ablation", "--data", str(planner_tiny_dataset), "--out", str(out), *CURVES]) == 0
    assert (lost / "results.json").is_file()
    assert all(p.stat().st_mtime_ns == mtime for p, mtime in others.items())
    # the best model: the card against the run it came from, and reproduced by hwysim eval
    card = json.loads((out / "best_model" / "model_card.json").read_text())
    assert results["best_model"]["variant"] == card["variant"]
    source = out / "runs" / f"{card['variant']}-seed{card['seed']}"
    episodes = json.loads((source / "eval" / "results.json").read_text())["episodes"]
    for density, figures in card["closed_loop"].items():
        rows = [r for r in episodes if r["density"] == float(density)]
        assert figures["episodes"] == len(rows) == 1
        assert figures["speed_diff_mps"] == pytest.approx(sum(r["speed_diff_mps"] for r in rows) / len(rows))
        assert figures["ta_failures"] == pytest.approx(sum(r["ta_failures"] for r in rows) / len(rows))
    best = torch.load(source / "best.pt", weights_only=True)
    shipped = torch.load(out / "best_model" / "best.pt", weights_only=True)  # no pickled objects
    assert all(torch.equal(best["model_state"][k], shipped["model_state"][k]) for k in best["model_state"])
    assert shipped["optimizer_state"] == {} and card["checkpoint"]["step"] == best["global_step"]
    assert card["validation"]["val_score"] == pytest.approx(best["history"][-1]["val_score"])
    assert f"--model {card['variant']}" in card["train_command"] and "--class-weights sqrt" in card["train_command"]
    assert card["data_command"].startswith(f"hwysim collect --out {planner_tiny_dataset}")
    assert "--episodes 4" in card["data_command"]
    markdown = (out / "best_model" / "model_card.md").read_text()
    assert card["train_command"] in markdown and card["eval_command"] in markdown
    # shipped elsewhere (as models/small is): the same bytes and figures, the command pointing at the copy,
    # and that command reproduces the row
    from planner.model_card import main as ship

    shipped_dir = tmp_path / "shipped"
    assert ship([str(out / "best_model"), str(shipped_dir)]) == 0
    shipped_card = json.loads((shipped_dir / "model_card.json").read_text())
    assert (shipped_dir / "best.pt").read_bytes() == (out / "best_model" / "best.pt").read_bytes()
    assert shipped_card["eval_command"] == card["eval_command"].replace(str(out / "best_model" / "best.pt"),
                                                                        str(shipped_dir / "best.pt"))
    assert {k: v for k, v in shipped_card.items() if k != "eval_command"} == \
        {k: v for k, v in card.items() if k != "eval_command"}
    assert shipped_card["eval_command"] in (shipped_dir / "model_card.md").read_text()
    assert_card_reproduces(shipped_dir / "best.pt", shipped_card, tmp_path / "card-eval")


@pytest.mark.slow
def test_snapshots_are_the_uninterrupted_run(planner_tiny_dataset, tmp_path):
    """train --snapshot-samples trains in stages with --resume: the end is the plain run's, each snapshot the
    plain run stopped at its budget; a checkpoint past a missing snapshot is refused."""
    import torch

    common = ["train", "--data", str(planner_tiny_dataset), "--model", "mlp", "--batch-size", "4",
              "--limit-val-batches", "1", "--no-progress", "--no-rerun"]
    assert main([*common, "--out", str(tmp_path / "staged"), "--snapshot-samples", "4,12"]) == 0
    assert main([*common, "--out", str(tmp_path / "plain1"), "--max-steps", "1"]) == 0
    assert main([*common, "--out", str(tmp_path / "plain3"), "--max-steps", "3"]) == 0

    def weights(path):
        return torch.load(path, weights_only=True)["model_state"]

    def same(a, b):
        return all(torch.equal(a[k], b[k]) for k in a)

    assert same(weights(tmp_path / "staged" / "snapshots" / "samples-4.pt"), weights(tmp_path / "plain1" / "checkpoint.pt"))
    assert same(weights(tmp_path / "staged" / "checkpoint.pt"), weights(tmp_path / "plain3" / "checkpoint.pt"))
    assert torch.load(tmp_path / "staged" / "snapshots" / "samples-12.pt", weights_only=True)["global_step"] == 3
    assert main([*common, "--out", str(tmp_path / "plain3"), "--resume", "--snapshot-samples", "4,12"]) == 2
    assert main([*common, "--out", str(tmp_path / "x"), "--snapshot-samples", "12,4"]) == 2


def test_learning_curve_options_are_settings_and_reach_every_command(planner_tiny_dataset, tmp_path, capsys):
    out = tmp_path / "printed"
    assert main(["ablation", "--data", str(planner_tiny_dataset), "--out", str(out), *CURVES,
                 "--decision-cooldown", "3", "--print-commands"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    trains = [line for line in lines if " train " in line]
    evals = [line for line in lines if " eval " in line and "--checkpoint" in line]
    assert len(trains) == 4 and len(evals) == 4 + 4 * 2  # best.pt of every run, then every snapshot
    assert all("--snapshot-samples 4,8" in line and "--max-steps 2" in line and "--class-weights sqrt" in line
               for line in trains)
    assert all("--decision-hold 2" in line and "--decision-cooldown 3.0" in line for line in evals)
    assert sum("snapshots/samples-4.pt" in line for line in evals) == 4
    assert len(lines) == len(trains) + len(evals) + len(BUILTIN_POLICIES)
    for changed, named in ((["--budgets", "4,16"], "budgets, samples"), (["--class-weights", "none"], "class_weights"),
                           (["--decision-hold", "3"], "decision")):
        argv = [*CURVES, "--decision-cooldown", "3", *changed]
        assert main(["ablation", "--data", str(planner_tiny_dataset), "--out", str(out), *argv,
                     "--print-commands"]) == 2
        assert f"other settings ({named})" in capsys.readouterr().err
    assert main(["ablation", "--data", str(planner_tiny_dataset), "--out", str(out), *TINY, "--budgets", "8,4"]) == 2
    assert "ascending" in capsys.readouterr().err


def test_old_settings_are_the_single_budget_ablation_they_ran():
    from dataclasses import asdict

    from planner.ablation import AblationSettings, budgets_of

    new = AblationSettings(data="d", variants=["mlp"], densities=[5.0])
    old = {k: v for k, v in asdict(new).items() if k not in ("class_weights", "decision", "decision_period",
                                                               "budgets")}
    settings = AblationSettings.from_dict(old)  # an ablation.json from before the flags
    assert {**asdict(settings), "decision": None} == {**asdict(new), "decision": None} and budgets_of(settings) == []
    # its models ran the argmax (the decision layer came later); a new ablation gets the layer's defaults
    assert settings.class_weights == "inverse-frequency" and settings.decision_settings.is_plain_argmax
    assert new.decision_settings == DecisionSettings()


def test_curve_table_from_hand_made_episodes():
    from planner.ablation_curves import curve_entry, curve_table_md

    def episode(density, time_s, left, right, failures):
        return {"density": density, "time_to_finish_s": time_s, "left_lane_changes": left,
                "right_lane_changes": right, "ta_failures": failures}

    two_seeds = {0: [episode(5.0, 200.0, 1, 1, 0), episode(5.0, 202.0, 3, 1, 2)],  # seed means 201, 3, 1
                 1: [episode(5.0, 211.0, 4, 2, 1), episode(5.0, None, 2, 2, 1)]}  # 211 (one finished), 5, 1
    one_seed = {0: [episode(5.0, 190.0, 0, 0, 0)]}
    points = [curve_entry("mlp", 250_000, 5.0, two_seeds), curve_entry("mlp", 1_000_000, 5.0, one_seed)]
    assert points[0]["time_to_finish_s"]["seed_means"] == [201.0, 211.0]
    assert points[0]["lane_changes"]["seed_means"] == [3.0, 5.0] and points[0]["episodes"] == 4
    table = curve_table_md(points, [5.0]).splitlines()
    assert table[2] == "| Variant | Samples seen | Time to finish (s) @ 5 | Lane changes (L+R) / episode @ 5 | " \
                       "TA failures / episode @ 5 |"
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in table[4:]]
    assert rows == [["mlp", "250,000", "206.0 [201.0, 211.0]", "4.0 [3.0, 5.0]", "1.00 [1.00, 1.00]"],
                    ["mlp", "1,000,000", "190.0", "0.0", "0.00"]]  # one seed: no interval


def test_shipping_a_model_whose_bytes_are_not_its_cards_is_refused_in_one_line(tmp_path, capsys):
    """Guards against shipping a best.pt that was retrained or edited after its card was written."""
    import hashlib

    from planner.model_card import main as ship

    source = tmp_path / "best_model"
    source.mkdir()
    (source / "best.pt").write_bytes(b"retrained")
    card = {"checkpoint": {"file": "best.pt", "sha256": hashlib.sha256(b"original").hexdigest()},
            "eval_command": "hwysim eval --checkpoint best_model/best.pt"}
    (source / "model_card.json").write_text(json.dumps(card))
    assert ship([str(source), str(tmp_path / "dest")]) == 2
    err = capsys.readouterr().err
    assert "is not the checkpoint its card describes" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "dest").exists()  # nothing half-shipped


def test_best_model_selection_rule():
    from planner.ablation import AblationSettings
    from planner.model_card import select_best

    settings = AblationSettings(data="d", variants=["mlp", "swap_aux", "transformer"], seeds=2, densities=[5.0, 25.0])

    def runs(times, ego_fault=0):
        return [{"density": d, "time_to_finish_s": t, "ego_fault": ego_fault} for d, t in zip((5.0, 25.0), times)]

    episodes = {("mlp", 0): runs((210, 230)), ("mlp", 1): runs((212, 232)),
                ("swap_aux", 0): runs((200, 220), ego_fault=1), ("swap_aux", 1): runs((200, 220)),  # fastest, a fault
                ("transformer", 0): runs((209, 231)), ("transformer", 1): runs((205, 225))}
    assert select_best(settings, episodes) == ("transformer", 1)
    episodes[("swap_aux", 0)] = runs((200, 220))
    assert select_best(settings, episodes) == ("swap_aux", 0)  # a tie between seeds: the lower one


def test_a_cards_paths_are_relative_to_the_working_directory_when_inside_it(tmp_path, monkeypatch):
    """The ablation keeps --data absolute (it resumes from anywhere); a card is read on other machines."""
    from planner.model_card import shown_path

    (tmp_path / "work" / "data400").mkdir(parents=True)
    monkeypatch.chdir(tmp_path / "work")
    assert shown_path(tmp_path / "work" / "data400") == "data400"
    assert shown_path("data400") == "data400"
    assert shown_path(tmp_path / "elsewhere") == str(tmp_path / "elsewhere")


def test_a_folder_begun_before_the_gap_check_resumes_with_it_off(planner_tiny_dataset, tmp_path, capsys):
    out = tmp_path / "abl"
    argv = ["ablation", "--data", str(planner_tiny_dataset), "--out", str(out), *TINY, "--print-commands"]
    assert main(argv) == 0
    stored = json.loads((out / "ablation.json").read_text())
    for later in ("gap_check", "min_interval_s"):  # as an ablation.json written before those parts existed
        del stored["decision"][later]
    (out / "ablation.json").write_text(json.dumps(stored))
    capsys.readouterr()
    assert main(argv) == 2
    assert "other settings (decision)" in capsys.readouterr().err
    assert main([*argv, "--no-decision-gap-check"]) == 0
    assert "--no-decision-gap-check" in capsys.readouterr().out  # its evaluations run the layer it began with


@pytest.mark.slow
def test_calibrate_adds_a_calibrated_row_per_variant_to_a_finished_folder(planner_tiny_dataset, tmp_path, capsys):
    from hwysim.cli import build_parser
    from hwysim.commands.decision_flags import decision_settings

    out = tmp_path / "calibrated"
    common = ["ablation", "--data", str(planner_tiny_dataset), "--out", str(out), *TINY, "--variants", "mlp",
              "--seeds", "1"]
    assert main(common) == 0
    first = (out / "runs" / "mlp-seed0" / "best.pt").read_bytes()
    capsys.readouterr()
    calibrate_flags = ["--calibrate", "--calibration-episodes", "1", "--calibration-target", "1.3"]
    assert main([*common, *calibrate_flags, "--print-commands"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    calibrate_line = next(line for line in lines if " calibrate " in line)
    eval_line = next(line for line in lines if "--decision-bias-from" in line)
    assert "--track train" in calibrate_line and "--episodes 1" in calibrate_line
    assert "--target-ratio 1.3" in calibrate_line
    assert "--decision-bias-left" not in calibrate_line  # the bias is what it searches
    parsed = build_parser().parse_args(shlex.split(calibrate_line)[3:])
    stored = json.loads((out / "ablation.json").read_text())
    assert decision_settings(parsed).to_dict() == {**stored["decision"], "bias_left": 0.0, "bias_right": 0.0}
    assert main([*common, *calibrate_flags]) == 0  # the same folder, grown
    assert (out / "runs" / "mlp-seed0" / "best.pt").read_bytes() == first  # not trained again
    calibration = json.loads((out / "runs" / "mlp-seed0" / "calibration" / "calibration.json").read_text())
    evaluated = json.loads((out / "runs" / "mlp-seed0" / "eval-calibrated" / "results.json").read_text())
    assert calibration["target_ratio"] == 1.3
    assert evaluated["config"]["decision"]["bias_left"] == calibration["bias"]
    assert evaluated["config"]["decision"]["hold"] == stored["decision"]["hold"]
    parsed_eval = build_parser().parse_args(shlex.split(eval_line)[3:])
    assert decision_settings(parsed_eval).to_dict() == evaluated["config"]["decision"]  # the printed line is it
    assert "| mlp (calibrated) |" in (out / "table.md").read_text()
    results = json.loads((out / "results.json").read_text())
    assert results["runs"][0]["calibrated_bias"] == calibration["bias"]
    assert results["settings"]["calibrate"] is True
    assert main([*common, "--print-commands"]) == 2  # dropping the calibration again is another ablation
    assert "other settings (calibrate, calibration_episodes, calibration_target)" in capsys.readouterr().err
