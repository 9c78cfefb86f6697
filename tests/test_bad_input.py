"""Bad input across every command (issue 11), table-driven: each case must give exit status 2, one line on
stderr naming the culprit, no traceback, and nothing created or changed under --out.

Classes: sizes nobody can allocate, an --out that cannot be written, output created before the input is
known to be good, integrity checks that trust the wrong file, and flags whose meaning is not checked.
The cases run in-process through hwysim.cli.main (argparse's exit is caught); a few go through a real
subprocess to prove the real exit path.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hwysim.cli import main

REPO = Path(__file__).resolve().parents[1]
STRAIGHT_1E12 = """name = "huge"
lanes = 3
lane_width_m = 3.75
[[segment]]
kind = "straight"
length_m = 1e12
[[segment]]
kind = "arc"
radius_m = 250.0
angle_deg = 180.0
[[segment]]
kind = "straight"
length_m = 1e12
[[segment]]
kind = "arc"
radius_m = 250.0
angle_deg = 180.0
[[zone]]
start_m = 0.0
limit_kmh = 80
"""


# ---------------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def inputs(planner_tiny_dataset, tmp_path_factory):
    """Broken copies of a small dataset, a garbage checkpoint, a file where a folder belongs, a huge track."""
    base = tmp_path_factory.mktemp("bad_input")
    data = planner_tiny_dataset

    def copy(name):
        target = base / name
        shutil.copytree(data, target)
        return target

    truncated = copy("truncated")  # a column that `hwysim stats` never reads, cut in half
    column = truncated / "shards" / "shard-00001" / "obj_length.npy"
    column.write_bytes(column.read_bytes()[: column.stat().st_size // 2])
    totals = copy("edited_totals")  # someone edited the totals of manifest.json
    manifest = json.loads((totals / "manifest.json").read_text())
    manifest["totals"]["samples"] += 1000
    (totals / "manifest.json").write_text(json.dumps(manifest))
    entry = copy("edited_entry")  # ... or one shard's entry, keeping the totals consistent
    manifest = json.loads((entry / "manifest.json").read_text())
    manifest["shards"][0]["episodes"] += 1
    manifest["totals"]["episodes"] += 1
    (entry / "manifest.json").write_text(json.dumps(manifest))
    forged = copy("forged")  # an edited episode table whose checksum was updated too: only --verify sees it
    shard = forged / "shards" / "shard-00000"
    raw_steps = np.load(shard / "episodes.raw_steps.npy")
    raw_steps[0] += 7
    np.save(shard / "episodes.raw_steps.npy", raw_steps)
    meta = json.loads((shard / "shard.json").read_text())
    from hwysim.dataset.storage import file_sha256

    meta["files"]["episodes.raw_steps.npy"]["sha256"] = file_sha256(shard / "episodes.raw_steps.npy")
    (shard / "shard.json").write_text(json.dumps(meta))
    incomplete = copy("incomplete")  # a manifest without its config
    manifest = json.loads((incomplete / "manifest.json").read_text())
    del manifest["config"]
    (incomplete / "manifest.json").write_text(json.dumps(manifest))
    lost = copy("lost_shard")  # a shard folder the manifest lists is gone
    shutil.rmtree(lost / "shards" / "shard-00001")
    garbage_ckpt = base / "garbage.pt"
    garbage_ckpt.write_bytes(b"not a checkpoint at all" * 10)
    blocker = base / "a-file"
    blocker.write_text("x")
    huge = base / "huge.toml"
    huge.write_text(STRAIGHT_1E12)
    return {"data": data, "truncated": truncated, "totals": totals, "entry": entry, "forged": forged,
            "incomplete": incomplete, "lost": lost,
            "ckpt": garbage_ckpt, "file": blocker, "huge": huge, "model": REPO / "models" / "small" / "best.pt"}


# ---------------------------------------------------------------------------------------------- the table
# (id, argv with {out} {data} {truncated} ... placeholders, fragment of the error line, environment)
GB_1 = {"HWYSIM_MEMORY_LIMIT_GB": "1"}
CASES = [
    # 1. sizes: a documented maximum, or an estimate against the memory limit
    ("simulate envs 1e9", "simulate --envs 1000000000", "--envs must be at most 65,536", {}),
    ("simulate envs memory", "simulate --envs 65536 --density 60", "--envs 65536 at --density 60", GB_1),
    ("simulate steps 1e9", "simulate --steps 1000000000", "--steps must be at most 1,000,000", {}),
    ("simulate huge track", "simulate --track {huge}", "at most 100,000 m", {}),
    ("track huge", "track {huge}", "the reference lap is 2,000,000,001,571 m long", {}),
    ("collect steps 1e9", "collect --out {out} --steps-per-episode 1000000000",
     "--steps-per-episode must be at most 1,000,000", {}),
    ("collect episodes 1e12", "collect --out {out} --episodes 1000000000000", "--episodes must be at most", {}),
    ("collect memory", "collect --out {out} --envs 1000 --episodes 1000 --steps-per-episode 100000",
     "--envs 1000 x --steps-per-episode 100,000 needs about", GB_1),
    ("collect huge track", "collect --out {out} --track {huge}", "huge.toml", {}),
    ("eval episodes 1e12", "eval --out {out} --episodes 1000000000000", "--episodes must be at most", {}),
    ("eval episodes x densities", "eval --out {out} --episodes 400000", "400,000 x 3 densities", {}),
    ("eval max-steps 1e9", "eval --out {out} --max-steps 1000000000", "--max-steps must be at most", {}),
    ("eval envs memory", "eval --out {out} --envs 60000", "--envs 60000 on track eval needs about", GB_1),
    ("record steps 1e9", "record --out {out} --steps 1000000000", "--steps must be at most", {}),
    ("record envs 1e6", "record --out {out} --envs 1000000", "--envs must be at most", {}),
    ("record memory", "record --out {out} --episodes 8 --steps 1000000 --log-every 1 --density 60",
     "--envs 8 x --steps 1,000,000 (--log-every 1) on track eval needs about", GB_1),
    ("train batch 1e6", "train --data {data} --out {out} --model mlp --batch-size 1000000",
     "--batch-size must be at most 65,536", {}),
    ("train batch memory", "train --data {data} --out {out} --model mlp --batch-size 60000 --workers 8",
     "--batch-size 60000 with --workers 8 needs about", GB_1),
    ("train workers", "train --data {data} --out {out} --model mlp --workers 100000", "--workers must be at most",
     {}),
    ("seed 2**64", "collect --out {out} --seed 18446744073709551616", "--seed must be at most", {}),
    # 2. an --out that cannot be written: an existing file, below a file, a read-only place
    ("collect out is a file", "collect --out {file}", "--out {file} exists and is not a folder", {}),
    ("eval out is a file", "eval --out {file}", "exists and is not a folder", {}),
    ("record out below a file", "record --out {file}/sub", "is not writable", {}),
    ("train out is a file", "train --data {data} --out {file} --model mlp", "exists and is not a folder", {}),
    ("train out below a file", "train --data {data} --out {file}/run --model mlp", "is not writable", {}),
    ("demo out is a file", "demo --out {file}", "exists and is not a folder", {}),
    ("eval out read-only", "eval --out /proc/hwysim-no", "--out /proc/hwysim-no is not writable", {}),
    ("collect out read-only", "collect --out /proc/hwysim-no/data", "is not writable", {}),
    # 3. output only once every input is known to be good
    ("eval bad checkpoint", "eval --out {out} --checkpoint {ckpt}", "unreadable or truncated checkpoint", {}),
    ("eval missing checkpoint", "eval --out {out} --checkpoint {out}/none.pt", "no such file", {}),
    ("record bad checkpoint", "record --out {out} --checkpoint {ckpt}", "unreadable or truncated checkpoint", {}),
    ("train bad dataset", "train --data {truncated} --out {out} --model mlp", "obj_length.npy", {}),
    ("collect bad track", "collect --out {out} --track nowhere", "unknown track 'nowhere'", {}),
    ("collect resume onto a truncated shard", "collect --out {truncated} --episodes 4 --steps-per-episode 600 "
     "--episodes-per-shard 2 --seed 0 --resume", "obj_length.npy has", {}),
    # 4. integrity: every reader runs the same structural check; --verify checks what stats prints
    ("stats truncated column", "stats {truncated}", "shard-00001: file obj_length.npy has", {}),
    ("stats verify truncated", "stats {truncated} --verify", "obj_length.npy", {}),
    ("stats edited totals", "stats {totals}", "totals samples", {}),
    ("stats verify edited totals", "stats {totals} --verify", "edited or corrupt manifest", {}),
    ("stats edited shard entry", "stats {entry}", "manifest.json says episodes", {}),
    ("train edited totals", "train --data {totals} --out {out} --model mlp", "totals samples", {}),
    ("record edited totals", "record --out {out} --dataset {totals} --episode 0", "totals samples", {}),
    ("stats verify forged table", "stats {forged} --verify", "do not follow from its", {}),
    ("stats incomplete manifest", "stats {incomplete}", "incomplete manifest (no config", {}),
    ("stats lost shard", "stats {lost}", "shard-00001/shard.json: unreadable shard metadata", {}),
    ("train lost shard", "train --data {lost} --out {out} --model mlp", "shard-00001/shard.json", {}),
    # 5. flags whose meaning is checked: ranges with NaN, choices naming the flag
    ("eval decision period 0", "eval --out {out} --decision-period 0", "--decision-period must be between 0.02", {}),
    ("eval decision period -1", "eval --out {out} --decision-period -1", "--decision-period", {}),
    ("eval decision period nan", "eval --out {out} --decision-period nan", "got nan", {}),
    ("record decision period inf", "record --out {out} --decision-period inf", "--decision-period", {}),
    ("eval device bogus", "eval --out {out} --device bogus", "--device 'bogus' is not a device; allowed: cpu", {}),
    ("record device bogus", "record --out {out} --device gpu0", "--device 'gpu0'", {}),
    ("train device bogus", "train --data {data} --out {out} --model mlp --device tpu", "--device", {}),
    ("eval densities nan", "eval --out {out} --densities 5,nan", "--densities", {}),
    ("simulate density nan", "simulate --density nan", "--density must be between 0 and 60", {}),
    ("simulate cut-in nan", "simulate --cut-in-share nan", "--cut-in-share must be between 0 and 1", {}),
    ("simulate cut-in 2", "simulate --cut-in-share 2", "--cut-in-share", {}),
    ("record density nan", "record --out {out} --density nan", "--density", {}),
    ("collect density-min nan", "collect --out {out} --density-min nan", "--density-min", {}),
    ("collect density-max inf", "collect --out {out} --density-max inf", "--density-max", {}),
    ("collect augment -1", "collect --out {out} --augment-steps -1", "--augment-steps must be non-negative", {}),
    ("train lr nan", "train --data {data} --out {out} --model mlp --lr nan", "--lr", {}),
    ("train lr 0", "train --data {data} --out {out} --model mlp --lr 0", "--lr", {}),
    ("train val fraction nan", "train --data {data} --out {out} --model mlp --val-fraction nan",
     "--val-fraction", {}),
    ("train val fraction 1", "train --data {data} --out {out} --model mlp --val-fraction 1", "--val-fraction", {}),
    ("train precision fp16", "train --data {data} --out {out} --model mlp --precision fp16", "--precision", {}),
    ("ablation precision fp16", "ablation --data {data} --out {out} --precision fp16", "--precision", {}),
    ("ablation Bezier weight -1", "ablation --data {data} --out {out} --bezier-weight -1",
     "--bezier-weight must be a non-negative number", {}),
    ("ablation speed expectile 0", "ablation --data {data} --out {out} --speed-expectile 0",
     "--speed-expectile must be in (0, 1)", {}),
    ("eval rrd -1", "eval --out {out} --rrd -1", "--rrd must be non-negative", {}),
    ("collect num-shards 0", "collect --out {out} --num-shards 0", "--num-shards must be at least 1", {}),
    ("eval episodes not int", "eval --out {out} --episodes 1e3", "invalid int value", {}),
    ("calibrate on the eval track", "calibrate --out {out} --checkpoint {model} --track eval",
     "--track eval: the bias is tuned where the evaluation track is never seen", {}),
    ("calibrate min bias 0", "calibrate --out {out} --checkpoint {model} --min-bias 0",
     "--min-bias must be a number in [-50, 0), got 0", {}),
    ("calibrate target ratio nan", "calibrate --out {out} --checkpoint {model} --target-ratio nan",
     "--target-ratio", {}),
    ("calibrate max bias -1", "calibrate --out {out} --checkpoint {model} --max-bias -1",
     "--max-bias must be between 0 and 50, got -1", {}),
    ("calibrate rounds 0", "calibrate --out {out} --checkpoint {model} --rounds 0",
     "--rounds must be at least 1", {}),
    ("calibrate hold list not integers", "calibrate --out {out} --checkpoint {model} --decision-hold 5,x",
     "not an integer or comma-separated integers: '5,x'", {}),
    ("calibrate hold given twice", "calibrate --out {out} --checkpoint {model} --decision-hold 5,5",
     "a hold given twice", {}),
    ("calibrate hold 0 in a list", "calibrate --out {out} --checkpoint {model} --decision-hold 0,15",
     "--decision-hold must be at least 1, got 0", {}),
    ("calibrate bad checkpoint", "calibrate --out {out} --checkpoint {ckpt}", "unreadable or truncated checkpoint",
     {}),
    ("calibrate missing checkpoint", "calibrate --out {out} --checkpoint {out}/none.pt", "no such file", {}),
    ("eval bias from a missing file", "eval --out {out} --decision-bias-from {out}/none.json", "no such file", {}),
    ("eval bias from a checkpoint", "eval --out {out} --decision-bias-from {ckpt}",
     "not a `hwysim calibrate` result", {}),
    ("eval bias from beside a bias", "eval --out {out} --decision-bias-from {ckpt} --decision-bias-left -1",
     "--decision-bias-from sets both biases", {}),
    ("ablation calibration episodes 0", "ablation --data {data} --out {out} --calibrate --calibration-episodes 0",
     "--calibration-episodes must be at least 1", {}),
    ("ablation bias from", "ablation --data {data} --out {out} --decision-bias-from {ckpt}",
     "unrecognized arguments: --decision-bias-from", {}),
    ("calibrate bias flag", "calibrate --out {out} --checkpoint {model} --decision-bias-left -1",
     "unrecognized arguments: --decision-bias-left", {}),
]
SUBPROCESS = {"eval decision period nan", "stats truncated column", "collect out is a file",
              "train out below a file"}


def snapshot(path: Path) -> dict | str | None:
    """A file's hash, or every path under a folder with its hash (None: nothing there)."""
    if not path.exists():
        return None
    if path.is_file():
        return hashlib.sha256(path.read_bytes()).hexdigest()
    return {str(p.relative_to(path)): (hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir")
            for p in sorted(path.rglob("*"))}


def fill(argv: str, inputs: dict, out: Path) -> list[str]:
    return argv.format(out=out, **{k: str(v) for k, v in inputs.items()}).split()


def watched(inputs: dict, out: Path) -> dict:
    """What a bad command must leave as it was: --out and every input."""
    return {name: snapshot(Path(path)) for name, path in [("out", out), *inputs.items()]}


def check_one_line(code, err: str, out_text: str, command: str, fragment: str) -> None:
    assert code == 2, (code, err)
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"hwysim {command}: error: ") or lines[0].startswith("hwysim: error: "), lines[0]
    assert fragment in lines[0], (fragment, lines[0])
    assert out_text == "", out_text


@pytest.mark.parametrize("case", [c for c in CASES if c[0] not in SUBPROCESS], ids=lambda c: c[0])
def test_bad_input_in_process(case, inputs, tmp_path, capsys, monkeypatch):
    name, argv, fragment, env = case
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    out = tmp_path / "out"
    args = fill(argv, inputs, out)
    fragment = fragment.format(**{k: str(v) for k, v in inputs.items()})
    before = watched(inputs, out)
    capsys.readouterr()
    try:
        code = main(args)
    except SystemExit as stop:  # argparse
        code = stop.code
    captured = capsys.readouterr()
    check_one_line(code, captured.err, captured.out, args[0], fragment)
    assert watched(inputs, out) == before  # nothing created or changed
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # not even a probe file next to --out


@pytest.mark.parametrize("case", [c for c in CASES if c[0] in SUBPROCESS], ids=lambda c: c[0])
def test_bad_input_real_exit_path(case, inputs, tmp_path):
    name, argv, fragment, env = case
    out = tmp_path / "out"
    args = fill(argv, inputs, out)
    fragment = fragment.format(**{k: str(v) for k, v in inputs.items()})
    before = watched(inputs, out)
    done = subprocess.run([sys.executable, "-m", "hwysim.cli", *args], cwd=REPO, capture_output=True, text=True,
                          env={**os.environ, "NUMBA_NUM_THREADS": "1", **env}, timeout=120)
    check_one_line(done.returncode, done.stderr, done.stdout, args[0], fragment)
    assert watched(inputs, out) == before


def test_each_class_has_several_cases():
    """Issue 11's classes, each with several cases of its own (the table's comments name them)."""
    ids = [c[0] for c in CASES]
    assert sum(("1e" in i or "memory" in i or "huge" in i or "2**64" in i) for i in ids) >= 10
    assert sum("out" in i for i in ids) >= 6
    assert sum(i.startswith("stats") for i in ids) >= 8
    assert sum(("decision" in i or "device" in i or "nan" in i) for i in ids) >= 10


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write into any folder")
def test_out_in_a_folder_without_write_permission(tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        for argv in (["eval", "--out", str(locked)], ["collect", "--out", str(locked / "data")],
                     ["record", "--out", str(locked / "rec")]):
            code = main(argv)
            captured = capsys.readouterr()
            check_one_line(code, captured.err, captured.out, argv[0], "is not writable")
            assert list(locked.iterdir()) == []
    finally:
        locked.chmod(0o700)


def test_cuda_device_that_torch_does_not_have(inputs, tmp_path, capsys):
    """--device cuda / cuda:N is refused before --out exists when torch has no such device (a model needs it)."""
    torch = pytest.importorskip("torch")
    count = torch.cuda.device_count() if torch.cuda.is_available() else 0
    device = f"cuda:{count}"  # one past the last device: absent on every machine
    out = tmp_path / "out"
    for command in ("eval", "record"):
        code = main([command, "--out", str(out), "--checkpoint", str(inputs["ckpt"]), "--device", device])
        captured = capsys.readouterr()
        check_one_line(code, captured.err, captured.out, command, f"--device {device}: torch sees {count} CUDA")
        assert not out.exists()
