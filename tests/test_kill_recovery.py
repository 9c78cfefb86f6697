"""Fault injection (issue 11): SIGKILL at the worst moments, then recovery without user action.

A small driver runs the real CLI in a subprocess with one library call wrapped so that the process kills
itself (SIGKILL, as `kill -9`) at the chosen moment:
- `hwysim collect` inside its very first manifest write (the temporary exists, 0 bytes, nothing else);
- `hwysim train` inside a checkpoint save (the temporary holds the bytes, the rename never happens), at the
  first save (no checkpoint yet) and at the second (epoch 1's checkpoint is there);
- `hwysim train` half-way through writing a checkpoint's bytes (a checkpoint written in place, without a
  temporary and a rename, would be left truncated there).
Then the plain command (or --resume) runs in the same folder and must succeed, leave no temporary behind and
give what an uninterrupted run gives.
"""
from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from hwysim.cli import main

torch = pytest.importorskip("torch")

REPO = Path(__file__).resolve().parents[1]
DRIVER = r"""
import json, os, signal, sys
where, nth = sys.argv[1], int(sys.argv[2])
calls = [0]
if where == "manifest":
    real_dump = json.dump
    def dump(obj, handle, **kw):  # inside write_json_atomic, after open(): the temporary is empty
        if ".manifest.json.tmp-" in getattr(handle, "name", ""):
            calls[0] += 1
            if calls[0] == nth:
                os.kill(os.getpid(), signal.SIGKILL)
        return real_dump(obj, handle, **kw)
    json.dump = dump
elif where == "checkpoint-half":
    import io, torch
    real_save = torch.save
    def save(obj, f, *a, **k):  # inside a checkpoint save: half of the bytes are written, then the kill
        calls[0] += 1
        if calls[0] != nth:
            return real_save(obj, f, *a, **k)
        buffer = io.BytesIO()
        real_save(obj, buffer, *a, **k)
        f.write(buffer.getvalue()[: len(buffer.getvalue()) // 2])
        f.flush()
        os.fsync(f.fileno())
        os.kill(os.getpid(), signal.SIGKILL)
    torch.save = save
else:
    import torch
    real_save = torch.save
    def save(obj, f, *a, **k):  # inside save_checkpoint: the bytes are written, the rename not yet done
        real_save(obj, f, *a, **k)
        calls[0] += 1
        if calls[0] == nth:
            f.flush()
            os.kill(os.getpid(), signal.SIGKILL)
    torch.save = save
from hwysim.cli import main
sys.exit(main(sys.argv[3:]))
"""
COLLECT = ["collect", "--episodes", "2", "--steps-per-episode", "300", "--envs", "2", "--episodes-per-shard", "1",
           "--no-progress"]
TRAIN = ["train", "--model", "mlp", "--batch-size", "4", "--epochs", "2", "--limit-train-batches", "1",
         "--limit-val-batches", "0", "--val-fraction", "0.25", "--no-progress", "--no-rerun", "--device", "cpu"]


def killed_run(where: str, nth: int, argv: list[str]) -> subprocess.CompletedProcess:
    done = subprocess.run([sys.executable, "-c", DRIVER, where, str(nth), *map(str, argv)], cwd=REPO,
                          capture_output=True, text=True, timeout=300,
                          env={**os.environ, "NUMBA_NUM_THREADS": "1", "PYTHONPATH": str(REPO)})
    assert done.returncode == -signal.SIGKILL, (done.returncode, done.stderr)
    return done


def tree(root: Path) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def temporaries(root: Path) -> list[str]:
    return sorted(p.name for p in root.rglob("*") if ".tmp-" in p.name)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("kill") / "reference"
    assert main([*COLLECT, "--out", str(out)]) == 0
    return out


@pytest.mark.parametrize("resume", [False, True], ids=["fresh", "resume"])
def test_collect_killed_in_its_first_manifest_write_recovers(reference, tmp_path, resume, capsys):
    out = tmp_path / "data"
    killed_run("manifest", 1, [*COLLECT, "--out", out])
    left = sorted(out.iterdir())
    assert len(left) == 1 and left[0].name.startswith(".manifest.json.tmp-") and left[0].stat().st_size == 0
    # the folder holds only this program's dead temporary: it is an empty folder, for a fresh run and --resume
    assert main([*COLLECT, "--out", str(out), *(["--resume"] if resume else [])]) == 0, capsys.readouterr().err
    assert temporaries(out) == []
    assert tree(out) == tree(reference)


def test_train_killed_in_its_first_checkpoint_save_recovers(planner_tiny_dataset, tmp_path, capsys):
    run = tmp_path / "run"
    argv = [*TRAIN, "--data", planner_tiny_dataset, "--out", run]
    killed_run("checkpoint", 1, argv)
    assert [p.name for p in run.iterdir()] == [temporaries(run)[0]]  # only the dead temporary, with bytes
    # the first save of a run is RUN/best.pt (written before checkpoint.pt whenever validation improved)
    assert temporaries(run)[0].startswith(".best.pt.tmp-") and next(run.iterdir()).stat().st_size > 0
    assert main([str(a) for a in argv]) == 0, capsys.readouterr().err  # the same command again, no --resume
    assert temporaries(run) == []
    assert sorted(p.name for p in run.iterdir()) == ["best.pt", "checkpoint.pt", "metrics.jsonl"]


def test_train_killed_in_its_second_epochs_checkpoint_save_resumes(planner_tiny_dataset, tmp_path, capsys):
    argv = [*TRAIN, "--data", planner_tiny_dataset]
    full = tmp_path / "full"
    assert main([str(a) for a in [*argv, "--out", full]]) == 0
    run = tmp_path / "run"
    killed_run("checkpoint", 3, [*argv, "--out", run])  # saves 1 and 2: epoch 1's best.pt and checkpoint.pt
    assert len(temporaries(run)) == 1 and (run / "checkpoint.pt").is_file()  # epoch 1's checkpoint survived
    capsys.readouterr()
    assert main([str(a) for a in [*argv, "--out", run, "--resume"]]) == 0, capsys.readouterr().err
    assert temporaries(run) == []
    resumed = torch.load(run / "checkpoint.pt", weights_only=True)
    uninterrupted = torch.load(full / "checkpoint.pt", weights_only=True)
    assert resumed["global_step"] == uninterrupted["global_step"] == 2
    for key, value in uninterrupted["model_state"].items():
        assert torch.equal(resumed["model_state"][key], value), key


def test_the_same_line_with_resume_continues_a_run_killed_before_or_after_its_first_checkpoint(
        planner_tiny_dataset, tmp_path, capsys):
    """Guards the scheduler's recipe (hwysim ablation --print-commands prints every training line with --resume):
    a line run again after a kill between the run's first two saves (best.pt whole, checkpoint.pt not yet
    written) must start the run afresh, and the finished run must equal an uninterrupted one."""
    argv = [*TRAIN, "--data", planner_tiny_dataset, "--resume"]
    full = tmp_path / "full"
    assert main([str(a) for a in [*argv, "--out", full]]) == 0, capsys.readouterr().err  # --resume, nothing there
    run = tmp_path / "run"
    killed_run("checkpoint", 2, [*argv, "--out", run])  # save 1 (best.pt) done, killed inside checkpoint.pt's
    assert (run / "best.pt").is_file() and not (run / "checkpoint.pt").exists()
    capsys.readouterr()
    assert main([str(a) for a in [*argv, "--out", run]]) == 0, capsys.readouterr().err
    assert "starts from the beginning" in capsys.readouterr().out
    assert temporaries(run) == []
    resumed = torch.load(run / "checkpoint.pt", weights_only=True)
    uninterrupted = torch.load(full / "checkpoint.pt", weights_only=True)
    assert resumed["global_step"] == uninterrupted["global_step"]
    for key, value in uninterrupted["model_state"].items():
        assert torch.equal(resumed["model_state"][key], value), key


def test_train_killed_half_way_through_writing_a_checkpoint_leaves_the_last_one_whole(planner_tiny_dataset,
                                                                                       tmp_path, capsys):
    """Guards against a checkpoint written in place (no temporary + rename): killed with half of epoch 2's
    bytes written, RUN/best.pt and RUN/checkpoint.pt must both still load as the whole checkpoints of epoch 1
    (the half-written bytes are in a dead temporary), and --resume finishes the run. The kill tests above stop
    after the bytes are complete, where an in-place write is caught only by accident."""
    from planner.checkpoint import load_checkpoint

    run = tmp_path / "run"
    argv = [*TRAIN, "--data", planner_tiny_dataset, "--out", run]
    killed_run("checkpoint-half", 3, argv)  # saves 1 and 2 are epoch 1's best.pt and checkpoint.pt
    (half,) = temporaries(run)
    assert half.startswith((".best.pt.tmp-", ".checkpoint.pt.tmp-"))
    for name in ("best.pt", "checkpoint.pt"):
        assert load_checkpoint(run / name)["global_step"] == 1, name  # whole, and epoch 1's
    assert main([str(a) for a in [*argv, "--resume"]]) == 0, capsys.readouterr().err
    assert temporaries(run) == []
    assert load_checkpoint(run / "checkpoint.pt")["global_step"] == 2


def test_a_checkpoint_save_writes_only_a_temporary_and_renames_it(tmp_path, monkeypatch):
    """The same guard in-process: while torch.save writes, the bytes go to this process's temporary next to the
    checkpoint (hwysim.atomic.temp_name), and the checkpoint already there is untouched until the rename."""
    import planner.checkpoint as checkpoint
    from hwysim.atomic import temp_name

    path = tmp_path / "checkpoint.pt"
    checkpoint.save_checkpoint(path, {"global_step": 1})
    before = path.read_bytes()
    real_save = torch.save
    seen = []

    def save(obj, f, *a, **k):
        seen.append(Path(f.name).name)
        assert path.read_bytes() == before  # the old checkpoint stands while the new one is written
        real_save(obj, f, *a, **k)
        assert path.read_bytes() == before

    monkeypatch.setattr(checkpoint.torch, "save", save)
    checkpoint.save_checkpoint(path, {"global_step": 2})
    assert seen == [temp_name(path.name)]
    assert torch.load(path, weights_only=True)["global_step"] == 2 and temporaries(tmp_path) == []
