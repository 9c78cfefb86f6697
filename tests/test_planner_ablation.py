"""`hwysim ablation`: a tiny end-to-end run, killed mid-way and resumed; --print-commands runs as printed."""

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hwysim.cli import main
from hwysim.eval_protocol import BUILTIN_POLICIES
from planner.ablation_report import bootstrap_interval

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
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    for line in lines:  # as a scheduler would: each line on its own in a shell
        done = subprocess.run(line, shell=True, capture_output=True, text=True, env=env, timeout=300)
        assert done.returncode == 0, (line, done.stderr[-2000:])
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
    # other settings for the same folder are refused, naming what changed
    assert main(["ablation", "--data", str(planner_tiny_dataset), "--out", str(out), *TINY, "--seeds", "3",
                 "--print-commands"]) == 2
    assert "other settings (seeds)" in capsys.readouterr().err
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
