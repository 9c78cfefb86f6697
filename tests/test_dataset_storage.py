"""Dataset storage (docs/concepts/dataset.md): deterministic, atomically written shards; resume after an interruption;
checksums that name the bad shard; refusal of a wrong --out; splitting across machines (shard index/count).

All runs go through the `hwysim collect` command line in subprocesses, on one small dataset definition
(4 episodes of 400 steps, one episode per shard), compared with one clean reference run.
(One file: every test compares against that one reference run, built once for the module.)
"""

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from helpers import REPO, hwysim
from helpers import assert_one_line_error as one_line_error
from hwysim.dataset.multi import MultiDataset
from hwysim.dataset.reader import Dataset
from hwysim.dataset.schema import COLUMNS, EPISODE_COLUMNS
from hwysim.dataset.storage import DatasetError, verify_shard

DATASET = ["--episodes", "4", "--steps-per-episode", "400", "--seed", "21", "--episodes-per-shard", "1"]
N_SHARDS = 4
SHARD_NAMES = [f"shard-{u:05d}" for u in range(N_SHARDS)]
FILES_PER_SHARD = len(COLUMNS) + len(EPISODE_COLUMNS) + 1  # columns, episode table, shard.json


def collect(out, *extra, envs=2, threads=1, dataset=DATASET):
    return hwysim("collect", "--out", out, *dataset, "--envs", envs, "--no-progress", "--json", *extra,
                  threads=threads)


def collected(out, *extra, **kw):
    done = collect(out, *extra, **kw)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def dataset_files(root):
    """{relative path: bytes} of the manifest and every file of every complete shard folder."""
    root = Path(root)
    files = {"manifest.json": (root / "manifest.json").read_bytes()}
    for folder in sorted((root / "shards").glob("shard-*")):
        for path in sorted(folder.iterdir()):
            files[str(path.relative_to(root))] = path.read_bytes()
    return files


def assert_same_dataset(a, b):
    fa, fb = dataset_files(a), dataset_files(b)
    assert sorted(fa) == sorted(fb)
    differing = [name for name in fa if fa[name] != fb[name]]
    assert not differing, f"files differ: {differing[:10]}"


def stat_of(root):
    return {str(p.relative_to(root)): (p.stat().st_mtime_ns, p.stat().st_ino, p.stat().st_size)
            for p in sorted(Path(root).rglob("*"))}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The clean, uninterrupted run: NUMBA_NUM_THREADS=1, 2 environments."""
    out = tmp_path_factory.mktemp("storage") / "reference"
    summary = collected(out)
    assert summary["units_written"] == N_SHARDS and summary["units_skipped"] == 0
    assert sorted(p.name for p in (out / "shards").iterdir()) == SHARD_NAMES  # no temporary folders left
    files = dataset_files(out)
    assert len(files) == 1 + N_SHARDS * FILES_PER_SHARD
    assert sum(name.endswith(".npy") for name in files) == N_SHARDS * (FILES_PER_SHARD - 1)
    ds = Dataset(out, verify=True)
    assert ds.shard_names == SHARD_NAMES and len(ds) == summary["samples"] > 0
    assert ds.manifest["totals"]["episodes"] == 4
    return out


def copy_of(reference, tmp_path, name="copy"):
    out = tmp_path / name
    shutil.copytree(reference, out)  # copy2: sizes, bytes and modification times kept
    return out


def test_take_equals_the_concatenated_column_at_any_rows(reference):
    """Dataset.take groups the rows by shard (and reuses the grouping while the rows repeat): the values of
    column[rows] for rows across all four shards, in any order and shape, repeated, after other rows."""
    ds = Dataset(reference)
    rng = np.random.default_rng(0)
    columns = {name: np.concatenate([np.asarray(np.load(reference / "shards" / shard / f"{name}.npy"))
                                     for shard in SHARD_NAMES]) for name in ("ego_x", "obj_y", "future_label")}
    shard_start = np.cumsum([0] + [len(np.load(reference / "shards" / s / "ego_x.npy")) for s in SHARD_NAMES])
    edges = np.concatenate([shard_start[1:-1] - 1, shard_start[1:-1]])  # the last and first row of each joint
    for rows in (rng.integers(0, len(ds), (64, 6)), rng.integers(0, len(ds), (64, 6)), edges, edges[::-1],
                 np.zeros(0, np.int64), np.full(5, len(ds) - 1)):
        for name, column in columns.items():
            got = ds.take(name, rows)
            assert got.shape == rows.shape + column.shape[1:]
            np.testing.assert_array_equal(got, column[rows])
    both = MultiDataset([ds, Dataset(reference)])  # the same grouping by dataset, then by shard within each
    twice = np.concatenate([columns["obj_y"], columns["obj_y"]])
    joint = np.array([len(ds) - 1, len(ds)])  # the last row of the first dataset, the first of the second
    for rows in (rng.integers(0, len(both), (64, 6)), rng.integers(0, len(both), (64, 6)), joint):
        np.testing.assert_array_equal(both.take("obj_y", rows), twice[rows])


# --------------------------------------------------------------------------- determinism
def test_same_seed_same_bytes_for_1_and_2_threads(reference, tmp_path):
    out = tmp_path / "threads2"
    summary = collected(out, threads=2, envs=3)  # other thread count, other batch
    assert summary["units_written"] == N_SHARDS
    assert_same_dataset(reference, out)


THREAD_VARIABLES = ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "HWYSIM_ADAPTIVE_THREADS", "OMP_WAIT_POLICY")

# Every step of the rollout alternates numba's count between 1 and 2 (the tuner's hook, hwysim/rollout.py).
_FLIPPING = """
import sys, numba
import hwysim.rollout as rollout

class Flip:
    def __init__(self):
        self.counts = set()
        self.threads = 2
    def tick(self, work):
        self.threads = 3 - self.threads
        numba.set_num_threads(self.threads)
        self.counts.add(self.threads)
    def close(self):
        print("thread counts used:", sorted(self.counts), file=sys.stderr)

rollout.numba_thread_tuner = Flip
from hwysim.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_same_bytes_under_the_default_thread_choice(reference, tmp_path):
    """No thread variable set: the tuner picks numba's count by measured speed (hwysim/cpu.py)."""
    env = {k: v for k, v in os.environ.items() if k not in THREAD_VARIABLES}
    out = tmp_path / "default"
    done = subprocess.run([sys.executable, "-m", "hwysim.cli", "collect", "--out", str(out), *DATASET, "--envs", "2",
                           "--no-progress", "--json"], env=env, cwd=REPO, capture_output=True, text=True,
                          timeout=180)
    assert done.returncode == 0, done.stderr
    assert_same_dataset(reference, out)


def test_same_bytes_when_the_thread_count_changes_every_step(reference, tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in THREAD_VARIABLES}
    env["NUMBA_NUM_THREADS"] = "2"
    out = tmp_path / "flipping"
    done = subprocess.run([sys.executable, "-c", _FLIPPING, "collect", "--out", str(out), *DATASET, "--envs", "3",
                           "--no-progress", "--json"], env=env, cwd=REPO, capture_output=True, text=True,
                          timeout=180)
    assert done.returncode == 0, done.stderr
    assert "thread counts used: [1, 2]" in done.stderr
    assert_same_dataset(reference, out)


def test_another_seed_gives_other_data(reference, tmp_path):
    other = [*DATASET]
    other[other.index("--seed") + 1] = "22"
    other[other.index("--episodes") + 1] = "1"
    out = tmp_path / "seed22"
    collected(out, dataset=other)
    a = (reference / "shards" / "shard-00000" / "ego_x.npy").read_bytes()
    b = (out / "shards" / "shard-00000" / "ego_x.npy").read_bytes()
    assert a != b


# --------------------------------------------------------------------------- resume
def test_resume_after_a_lost_unit_equals_the_clean_run(reference, tmp_path):
    """A kill before unit 2 was renamed into place leaves no shard-00002 (or only a temporary folder): the
    shard is written whole in a temporary folder and renamed, and every unit is a pure function of
    (seed, episodes), so deleting a completed shard is the same state as a kill before it completed."""
    out = copy_of(reference, tmp_path)
    before = stat_of(out)
    shutil.rmtree(out / "shards" / "shard-00002")
    # a unit of a killed process of this host, written up to its shard.json but not renamed into place
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    host = socket.gethostname()
    leftover = out / "shards" / f".shard-00002.tmp-{host}-{dead.pid}"
    shutil.copytree(reference / "shards" / "shard-00002", leftover)
    (leftover / "ego_x.npy").write_bytes(b"\x93NUMPY half")
    # temporaries of a live process here and of another machine sharing --out are not ours to remove
    alive = out / "shards" / f".shard-00003.tmp-{host}-{os.getpid()}"
    elsewhere = out / f".manifest.json.tmp-other-{host}-{dead.pid}"
    alive.mkdir()
    elsewhere.write_text("{")
    # without --resume the existing dataset is refused
    one_line_error(collect(out), "--resume")
    summary = collected(out, "--resume", envs=3)
    assert summary["units_written"] == 1 and summary["units_skipped"] == N_SHARDS - 1
    assert_same_dataset(reference, out)
    assert not leftover.exists() and alive.exists() and elsewhere.exists()
    # the other shards were not rewritten
    after = stat_of(out)
    for name, info in before.items():
        if name.startswith("shards/shard-") and not name.startswith("shards/shard-00002"):
            assert after[name] == info, name
    ds = Dataset(out, verify=True)  # the leftover temporary folder is no shard
    assert ds.shard_names == SHARD_NAMES


def test_resume_after_a_real_kill_equals_the_clean_run(reference, tmp_path):
    """SIGKILL the collection as soon as its first shard appears (one environment: units finish one after
    another), then --resume."""
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "hwysim.cli", "collect", "--out", str(out), *DATASET, "--envs", "1",
           "--no-progress"]
    proc = subprocess.Popen(cmd, cwd=REPO, env={**os.environ, "NUMBA_NUM_THREADS": "1"},
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    try:
        while not (out / "shards" / "shard-00000").exists() and proc.poll() is None:
            assert time.monotonic() < deadline, "no shard appeared"
            time.sleep(0.002)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    interrupted = proc.returncode == -signal.SIGKILL
    complete = sorted(p.name for p in (out / "shards").glob("shard-*"))
    assert complete and complete[0] == "shard-00000", proc.stderr.read()
    # what is on disk is consistent: every complete shard verifies, the manifest lists only complete shards
    for name in complete:
        verify_shard(out, name)
    manifest = json.loads((out / "manifest.json").read_text())
    assert {s["name"] for s in manifest["shards"]} <= set(complete)
    if manifest["shards"]:
        Dataset(out, verify=True)
    else:  # killed between the rename of shard 0 and the manifest update
        with pytest.raises(DatasetError, match="no completed shards"):
            Dataset(out)
    summary = collected(out, "--resume")
    assert summary["units_skipped"] == len(complete)
    assert summary["units_written"] == N_SHARDS - len(complete)
    assert_same_dataset(reference, out)
    if not interrupted or len(complete) == N_SHARDS:
        pytest.skip("the run finished before it could be killed; the resumed dataset was still checked")


def test_resume_of_a_complete_dataset_writes_nothing(reference, tmp_path):
    out = copy_of(reference, tmp_path)
    before = stat_of(out)
    summary = collected(out, "--resume")
    assert summary["units_written"] == 0 and summary["units_skipped"] == N_SHARDS and summary["samples"] == 0
    after = stat_of(out)
    shard_files = {k: v for k, v in before.items() if k != "manifest.json"}
    assert {k: v for k, v in after.items() if k != "manifest.json"} == shard_files
    assert_same_dataset(reference, out)  # the manifest has the same bytes too


# --------------------------------------------------------------------------- corruption
def test_flipped_byte_is_reported_with_the_shard(reference, tmp_path):
    out = copy_of(reference, tmp_path)
    path = out / "shards" / "shard-00001" / "ego_speed.npy"
    data = bytearray(path.read_bytes())
    data[-3] ^= 0x01  # inside the array data, the size is unchanged
    path.write_bytes(bytes(data))
    Dataset(out)  # opening without verification does not read every byte
    with pytest.raises(DatasetError, match="shard-00001.*ego_speed.npy"):
        Dataset(out, verify=True)
    one_line_error(hwysim("stats", out, "--verify"), "shard-00001", "ego_speed.npy")
    # the other shards are fine
    for name in ("shard-00000", "shard-00002", "shard-00003"):
        verify_shard(out, name)


def test_truncated_file_is_reported_with_the_shard(reference, tmp_path):
    out = copy_of(reference, tmp_path)
    path = out / "shards" / "shard-00002" / "ego_speed.npy"
    path.write_bytes(path.read_bytes()[:-100])
    with pytest.raises(DatasetError, match="shard-00002.*ego_speed.npy"):
        Dataset(out, verify=True)
    one_line_error(hwysim("stats", out, "--verify"), "shard-00002", "ego_speed.npy")
    # without --verify, reading the column fails just as clearly (stats reads ego_speed)
    with pytest.raises(DatasetError, match="shard-00002.*ego_speed.npy"):
        Dataset(out).column("ego_speed")
    one_line_error(hwysim("stats", out), "shard-00002", "ego_speed.npy")


def test_missing_files_are_reported_with_the_shard(reference, tmp_path):
    out = copy_of(reference, tmp_path)
    (out / "shards" / "shard-00003" / "future_xy.npy").unlink()
    with pytest.raises(DatasetError, match="shard-00003.*future_xy.npy.*missing"):
        Dataset(out, verify=True)
    one_line_error(hwysim("stats", out, "--verify"), "shard-00003", "future_xy.npy")
    with pytest.raises(DatasetError, match="shard-00003.*future_xy.npy"):
        Dataset(out).column("future_xy")
    (out / "shards" / "shard-00001" / "shard.json").unlink()
    with pytest.raises(DatasetError, match="shard-00001"):
        Dataset(out)
    one_line_error(hwysim("stats", out), "shard-00001", "shard.json")


def test_manifest_of_another_schema_version_is_refused(reference, tmp_path):
    out = copy_of(reference, tmp_path)
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["schema_version"] = 99
    (out / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DatasetError, match="schema version 99.*version 1"):
        Dataset(out)
    one_line_error(hwysim("stats", out), "schema version 99")
    one_line_error(collect(out, "--resume"), "schema version 99")


# --------------------------------------------------------------------------- --out
def test_out_with_another_dataset_is_refused(reference, tmp_path):
    out = copy_of(reference, tmp_path)
    before = stat_of(out)
    other = [*DATASET]
    other[other.index("--seed") + 1] = "5"
    line = one_line_error(collect(out, "--resume", dataset=other), "different dataset", "seed")
    assert "episodes" not in line.split("differs in:")[1]
    one_line_error(collect(out, "--steps-per-episode", "500"), "different dataset", "steps_per_episode")
    assert stat_of(out) == before  # nothing written


def test_non_dataset_directory_is_refused(tmp_path):
    out = tmp_path / "notes"
    out.mkdir()
    (out / "todo.txt").write_text("not a dataset\n")
    one_line_error(collect(out), "not empty", "no hwysim dataset")
    one_line_error(collect(out, "--resume"), "not empty")
    assert sorted(p.name for p in out.iterdir()) == ["todo.txt"]
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "manifest.json").write_text("{not json")
    one_line_error(collect(bad, "--resume"), "manifest")
    one_line_error(hwysim("stats", tmp_path / "nothing-here"), "not a hwysim dataset")


def test_rerun_without_resume_is_refused(reference, tmp_path):
    out = copy_of(reference, tmp_path)
    before = stat_of(out)
    one_line_error(collect(out), "already holds 4 shard(s)", "--resume")
    assert stat_of(out) == before


# --------------------------------------------------------------------------- splitting across machines
def test_two_machines_make_the_same_dataset(reference, tmp_path):
    out = tmp_path / "split"
    first = collected(out, "--num-shards", "2", "--shard-index", "0")
    assert first["units_written"] == 2
    assert sorted(p.name for p in (out / "shards").iterdir()) == ["shard-00000", "shard-00002"]
    assert [s["name"] for s in Dataset(out, verify=True).manifest["shards"]] == ["shard-00000", "shard-00002"]
    # the second machine starts after the first finished; other machines' shards need no --resume
    second = collected(out, "--num-shards", "2", "--shard-index", "1", envs=1)
    assert second["units_written"] == 2 and second["units_skipped"] == 2
    assert first["samples"] + second["samples"] == len(Dataset(reference))
    assert_same_dataset(reference, out)
    # a machine whose own shards are there is refused without --resume, and has nothing to do with it
    one_line_error(collect(out, "--num-shards", "2", "--shard-index", "1"), "--resume")
    again = collected(out, "--num-shards", "2", "--shard-index", "0", "--resume")
    assert again["units_written"] == 0
    assert_same_dataset(reference, out)


# --------------------------------------------------------------------------- shards started at the same moment
# Guards against the shard start-up race: `hwysim collect --shard-index i --num-shards N` processes started
# together into one fresh --out (a scheduler's job array) refused with "not empty and holds no hwysim dataset"
# when they saw the first manifest's temporary, written by another of them; and two shards finishing together
# could leave a manifest that lists only one of them.

STARTER = r"""
import sys, time
from pathlib import Path
from hwysim.cli import main
import hwysim.dataset.collect, expert.rule_based  # imported before the start, so that all start together
ready, go = Path(sys.argv[1]), Path(sys.argv[2])
ready.write_text("")
while not go.exists():
    time.sleep(0.0005)
sys.exit(main(sys.argv[3:]))
"""


def test_shards_started_at_the_same_moment_all_do_their_share(reference, tmp_path):
    out, gate = tmp_path / "together", tmp_path / "gate"
    gate.mkdir()
    env = {**os.environ, "NUMBA_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    processes = [subprocess.Popen(
        [sys.executable, "-c", STARTER, str(gate / f"ready-{i}"), str(gate / "go"), "collect", "--out", str(out),
         *DATASET, "--envs", "1", "--no-progress", "--shard-index", str(i), "--num-shards", str(N_SHARDS)],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(N_SHARDS)]
    try:
        deadline = time.monotonic() + 120
        while len(list(gate.glob("ready-*"))) < N_SHARDS:  # every process imported and waiting at the barrier
            assert all(p.poll() is None for p in processes), [p.communicate() for p in processes]
            assert time.monotonic() < deadline, "the shard processes did not start"
            time.sleep(0.01)
        (gate / "go").write_text("")  # released at one instant
        results = [p.communicate(timeout=300) for p in processes]
    finally:
        for p in processes:
            if p.poll() is None:
                p.kill()
    assert [p.returncode for p in processes] == [0] * N_SHARDS, [err for _, err in results]
    assert_same_dataset(reference, out)  # every shard, and the manifest byte for byte that of one process
    verified = hwysim("stats", out, "--verify", "--json")
    assert verified.returncode == 0, verified.stderr
    assert temp_names(out) == []


def temp_names(root):
    return sorted(p.name for p in Path(root).rglob("*") if ".tmp-" in p.name)


def _config():
    from hwysim.dataset.collect import CollectConfig

    return CollectConfig(episodes=4, steps_per_episode=400, seed=21, episodes_per_shard=1)


def test_prepare_output_beside_another_shards_first_manifest_being_written(tmp_path):
    """Deterministic half of the race above: the folder holds another live process's temporary of the first
    manifest (here of another host, as on a shared file system): the dataset is being created, not foreign."""
    from hwysim.dataset.collect import prepare_output

    out = tmp_path / "data"
    out.mkdir()
    writing = out / ".manifest.json.tmp-another-host-4242"
    writing.write_text("")
    assert prepare_output(out, _config(), resume=False, shard_index=1, num_shards=4) == []
    assert json.loads((out / "manifest.json").read_text())["totals"]["shards"] == 0
    assert writing.exists()  # another host's temporary is never removed here
    # a folder with anything else in it is still foreign
    other = tmp_path / "other"
    other.mkdir()
    (other / ".results.json.tmp-another-host-4242").write_text("")
    with pytest.raises(DatasetError, match="not empty"):
        prepare_output(other, _config(), resume=False)


def test_the_first_manifest_is_created_once(tmp_path):
    """Two shards creating the dataset at once: the second creation leaves the first manifest standing, and
    prepare_output then checks the config against it (another dataset is refused, the same one joins)."""
    from dataclasses import asdict, replace

    from hwysim.dataset.collect import prepare_output
    from hwysim.dataset.storage import create_manifest

    out = tmp_path / "data"
    out.mkdir()
    assert create_manifest(out, asdict(_config())) is True
    first = (out / "manifest.json").read_bytes()
    assert create_manifest(out, asdict(replace(_config(), seed=5))) is False
    assert (out / "manifest.json").read_bytes() == first and temp_names(out) == []
    assert prepare_output(out, _config(), resume=False, shard_index=2, num_shards=4) == []
    with pytest.raises(DatasetError, match="different dataset"):
        prepare_output(out, replace(_config(), seed=5), resume=False, shard_index=3, num_shards=4)


def test_a_manifest_written_while_another_shard_finishes_lists_both(reference, tmp_path, monkeypatch):
    """One process lists the shards and writes the manifest; in between another process renames its shard into
    place (simulated inside the write). The manifest must end up listing that shard too."""
    from dataclasses import asdict

    import hwysim.dataset.storage as storage

    out = tmp_path / "data"
    (out / "shards").mkdir(parents=True)
    shutil.copytree(reference / "shards" / SHARD_NAMES[0], out / "shards" / SHARD_NAMES[0])
    real_write = storage.write_json_atomic
    calls = []

    def write_then_another_shard_lands(path, data):
        real_write(path, data)
        calls.append(path)
        if len(calls) == 1:  # the other process's shard appears right after this process's write
            shutil.copytree(reference / "shards" / SHARD_NAMES[1], out / "shards" / SHARD_NAMES[1])

    monkeypatch.setattr(storage, "write_json_atomic", write_then_another_shard_lands)
    storage.write_manifest(out, asdict(_config()))
    listed = [s["name"] for s in json.loads((out / "manifest.json").read_text())["shards"]]
    assert listed == SHARD_NAMES[:2]
