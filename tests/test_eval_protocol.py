"""The `hwysim eval` protocol end to end: the same episodes for every policy, one row per checkpoint, replays."""
from __future__ import annotations

import json

import numpy as np
import pytest

from helpers import assert_one_line_error, hwysim
from hwysim.sim import BatchSim


def test_eval_expert_protocol_is_reproducible(tmp_path):
    figures = []
    for k in range(2):
        out = tmp_path / f"run{k}"
        result = hwysim("eval", "--policy", "expert", "--episodes", "2", "--max-steps", "1500", "--out", str(out),
                        "--no-progress")
        assert result.returncode == 0, result.stderr
        assert "| expert | 5 |" in result.stdout and "| expert | 25 |" in result.stdout
        assert (out / "table.md").read_text().startswith("| Policy |")
        data = json.loads((out / "results.json").read_text())
        assert len(data["episodes"]) == 6 and data["config"]["track"] == "eval"
        figures.append([{k: v for k, v in row.items()} for row in data["episodes"]])
    assert figures[0] == figures[1]


@pytest.mark.parametrize("args, fragment", [
    (("--densities", "5,70"), "densities"),
    (("--densities", "a,b"), "densities"),
    (("--track", "nowhere"), "nowhere"),
    (("--episodes", "0"), "episodes"),
    (("--policy", "expert,tailgater"), "tailgater"),
    (("--checkpoint", "/nonexistent/model.pt"), "checkpoint"),
    (("--out", "/proc/hwysim-cannot-write"), "not writable"),
])
def test_eval_bad_input_is_one_line(args, fragment):
    assert_one_line_error(hwysim("eval", *args, "--no-progress"), fragment)


@pytest.mark.slow
def test_eval_of_a_trained_checkpoint_beside_the_expert(planner_tiny_dataset, tmp_path, capsys):
    """A tiny trained model drives closed loop through the same protocol as the expert (rows for both); the
    commands run in this process (the CLI's own process contract is tested elsewhere)."""
    from hwysim.cli import main

    run = tmp_path / "run"
    assert main(["train", "--data", str(planner_tiny_dataset), "--out", str(run), "--model", "swap_aux", "--preset",
                 "small", "--epochs", "1", "--max-steps", "3", "--batch-size", "16", "--val-fraction", "0.5",
                 "--limit-val-batches", "4", "--no-progress", "--no-rerun"]) == 0, capsys.readouterr().err
    out = tmp_path / "eval"
    assert main(["eval", "--checkpoint", str(run / "checkpoint.pt"), "--policy", "expert", "--episodes", "1",
                 "--densities", "15", "--max-steps", "400", "--out", str(out), "--no-progress"]) == 0, \
        capsys.readouterr().err
    rows = json.loads((out / "results.json").read_text())["episodes"]
    assert sorted(r["policy"].split(" ")[0] for r in rows) == ["expert", "swap_aux"]
    assert all(r["steps"] > 0 for r in rows)


def test_expert_ranks_ahead_of_the_left_camper_at_every_density(eval_track):
    """Table 2's new columns reward keeping right and real overtakes: at 5, 15 and 25 veh/km (3 laps each) the
    expert has fewer keep-right violations and a higher left overtake ratio than the left-lane camper, and
    passes (nearly) nobody on the right."""
    from hwysim.eval_protocol import evaluate_policies

    result = evaluate_policies(eval_track, ["expert", "left-camper"], [5.0, 15.0, 25.0], 3, 0, 20_000, 18,
                               progress=False)
    summary = {(e["policy"], e["density"]): e for e in result["json"]["summary"]}
    for density in (5.0, 15.0, 25.0):
        expert, camper = summary[("expert", density)], summary[("left-camper", density)]
        assert expert["keep_right_violation_share"]["mean"] < camper["keep_right_violation_share"]["mean"], density
        assert expert["left_overtake_ratio"]["mean"] > camper["left_overtake_ratio"]["mean"], density
        assert expert["right_passes"]["mean"] <= 1 / 3, density  # at most one in the three episodes
        assert expert["collision"]["mean"] == 0.0


# ---------------------------------------------------------------- episodes named by what names them

def test_evaluation_episode_ids_depend_on_the_density_value_only():
    from hwysim.eval_protocol import evaluation_episode_id, evaluation_specs

    alone = [s.episode for s in evaluation_specs([15.0], 4)]
    among = [s.episode for s in evaluation_specs([5.0, 15.0, 25.0], 4) if s.density == 15.0]
    assert alone == among == [evaluation_episode_id(15.0, k) for k in range(4)]
    every = [s.episode for s in evaluation_specs([5.0, 15.0, 25.0, 15.5], 4)]
    assert len(set(every)) == len(every)  # no two episodes of a run share an id


def _spawn_is_capacity_independent(track) -> bool:
    """Whether BatchSim gives the same episode whatever its capacity."""
    states = []
    for max_density in (15.0, 25.0):
        sim = BatchSim(track, 1, max_density_per_km=max_density)
        sim.reset([7], [15.0], seed=0)
        count = int(sim.episodes.count[0])
        states.append(sim.state.vehicle_f[0][:, :count].copy())
    return states[0].shape == states[1].shape and np.array_equal(states[0], states[1])


def _eval_rows(out, *args):
    """`hwysim eval` of the expert in this process (a fresh process gives the same rows: the record test)."""
    from hwysim.cli import main

    assert main(["eval", "--policy", "expert", "--episodes", "2", "--max-steps", "1000", "--out", str(out),
                 "--no-progress", *args]) == 0
    return json.loads((out / "results.json").read_text())


def test_eval_of_one_density_drives_the_episodes_of_that_density_in_a_list(tmp_path, eval_track):
    """`--densities 15` sizes its simulator for 15 veh/km, `--densities 5,15,25` for 25: the 15 veh/km episodes
    must be the same. Guards against spawning that depends on the batch capacity (this test once skipped
    itself when it did, the very property it guards; now that is a failure)."""
    assert _spawn_is_capacity_independent(eval_track), "an episode depends on the simulator's capacity"
    alone = _eval_rows(tmp_path / "alone", "--densities", "15")["episodes"]
    among = [r for r in _eval_rows(tmp_path / "among", "--densities", "5,15,25")["episodes"] if r["density"] == 15.0]
    assert alone == among


@pytest.mark.parametrize("policy", ["expert", pytest.param("mobil", marks=pytest.mark.slow)])
def test_record_replays_an_evaluation_episode_bit_for_bit(tmp_path, policy):
    """`hwysim record --episode ID` with eval's policy, track, density, seed and step budget drives the very
    episode that `hwysim eval` drove (same final state fingerprint), whichever environment slot eval used.
    One density, so that both simulators have the same capacity before spawn.py's capacity fix."""
    from hwysim.cli import main

    # eval in this process, record in a fresh one: the fingerprint does not depend on the process either
    assert main(["eval", "--policy", policy, "--densities", "15", "--episodes", "3", "--max-steps", "1000",
                 "--seed", "4", "--out", str(tmp_path / "eval"), "--no-progress"]) == 0
    data = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert data["config"]["episode_ids"]["15"] == [r["episode"] for r in data["episodes"] if r["policy"] == policy]
    row = data["episodes"][-1]
    recorded = hwysim("record", "--policy", policy, "--track", "eval", "--density", "15", "--episode",
                      str(row["episode"]), "--seed", "4", "--steps", "1000", "--json", "--out", str(tmp_path / "rec"))
    assert recorded.returncode == 0, recorded.stderr
    (episode,) = json.loads(recorded.stdout)["episodes"]
    assert episode == {"episode": row["episode"], "steps": row["steps"],
                       "final_state_sha256": row["final_state_sha256"]}
    other = data["episodes"][0]
    assert other["final_state_sha256"] != row["final_state_sha256"]  # the fingerprint tells episodes apart


# ---------------------------------------------------------------- one row per checkpoint
# Guards against the pooled-checkpoint bug: `hwysim eval --checkpoint A/best.pt --checkpoint B/best.pt` with two
# checkpoints of one variant labelled both rows "mlp (best)", and the table and results.json pooled their
# episodes into one row.

TINY_TRAIN = ["--model", "mlp", "--batch-size", "4", "--epochs", "1", "--limit-train-batches", "1",
              "--limit-val-batches", "1", "--val-fraction", "0.25", "--no-progress", "--no-rerun", "--device", "cpu"]
TINY_EVAL = ["--episodes", "1", "--densities", "5", "--max-steps", "200", "--envs", "1", "--no-progress"]


@pytest.fixture(scope="module")
def two_mlp_runs(planner_tiny_dataset, tmp_path_factory):
    """Two one-step mlp runs (seeds 0 and 1) of one variant: runA/best.pt and runB/best.pt."""
    from hwysim.cli import main

    base = tmp_path_factory.mktemp("two_runs")
    for name, seed in (("runA", 0), ("runB", 1)):
        assert main(["train", "--data", str(planner_tiny_dataset), "--out", str(base / name), "--seed", str(seed),
                     *TINY_TRAIN]) == 0
    return base / "runA" / "best.pt", base / "runB" / "best.pt"


def _eval_in_process(out, *args) -> tuple[dict, str]:
    from hwysim.cli import main

    assert main(["eval", *map(str, args), "--out", str(out), *TINY_EVAL]) == 0
    return json.loads((out / "results.json").read_text()), (out / "table.md").read_text()


def test_two_checkpoints_of_one_variant_get_two_rows_labelled_by_their_run(two_mlp_runs, tmp_path, capsys):
    a, b = two_mlp_runs
    data, table = _eval_in_process(tmp_path / "eval", "--checkpoint", a, "--checkpoint", b)
    labels = ["mlp (runA/best)", "mlp (runB/best)"]
    assert [r["policy"] for r in data["episodes"]] == labels  # one episode each, never pooled
    assert sorted((e["policy"], e["episodes"]) for e in data["summary"]) == [(label, 1) for label in labels]
    assert data["config"]["labels"] == labels and data["config"]["policies"] == [str(a), str(b)]
    for label in labels:
        assert table.count(f"| {label} | 5 |") == 1, table
    # the two runs are different models: their rows are different episodes' figures, not copies
    assert data["episodes"][0]["final_state_sha256"] != data["episodes"][1]["final_state_sha256"]


def test_explicit_checkpoint_names_label_the_rows(two_mlp_runs, tmp_path, capsys):
    a, b = two_mlp_runs
    data, table = _eval_in_process(tmp_path / "eval", "--checkpoint", f"first={a}", "--checkpoint", f"second={b}",
                                   "--policy", "expert")
    assert [e["policy"] for e in data["summary"]] == ["expert", "first", "second"]
    assert "| first | 5 |" in table and "| second | 5 |" in table and "| expert | 5 |" in table


@pytest.mark.parametrize("values, label", [
    (["same={a}", "same={b}"], "same"),  # one explicit name twice
    (["{a}", "{a}"], "mlp (runA/best)"),  # one file twice
    (["expert={a}"], "expert"),  # a name of a built-in row (--policy expert)
])
def test_two_rows_with_one_label_are_refused_naming_them(two_mlp_runs, tmp_path, values, label, capsys):
    from helpers import in_process
    from hwysim.cli import main

    a, b = two_mlp_runs
    args = [x for v in values for x in ("--checkpoint", v.format(a=a, b=b))]
    code = main(["eval", *args, "--policy", "expert", "--out", str(tmp_path / "eval"), *TINY_EVAL])
    line = assert_one_line_error(in_process(code, capsys), repr(label), "NAME=PATH")
    assert str(a) in line
    assert not (tmp_path / "eval").exists()  # refused before --out is created
