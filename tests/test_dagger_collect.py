"""DAgger collection (hwysim collect --policy): the model drives, the expert's decisions are the labels."""

import hashlib

import numpy as np
import pytest

from helpers import assert_one_line_error, hwysim
from hwysim.dataset.collect import CollectConfig, collect, episode_scenario, expert_drives
from hwysim.dataset.reader import Dataset

BASE = dict(episodes=2, steps_per_episode=600, seed=0, episodes_per_shard=2)


@pytest.fixture(scope="module")
def datasets(planner_tiny_checkpoint, tmp_path_factory):
    root = tmp_path_factory.mktemp("dagger")
    paths = {"expert": root / "expert", "model": root / "model", "beta1": root / "beta1"}
    collect(paths["expert"], CollectConfig(**BASE), n_envs=2, progress=False)
    collect(paths["model"], CollectConfig(**BASE, policy=str(planner_tiny_checkpoint)), n_envs=2, progress=False)
    collect(paths["beta1"], CollectConfig(**BASE, policy=str(planner_tiny_checkpoint), beta=1.0), n_envs=2,
            progress=False)
    return {name: Dataset(path) for name, path in paths.items()}


def test_the_manifest_records_which_policy_drove(datasets, planner_tiny_checkpoint):
    config = datasets["model"].config
    assert config["policy"] == str(planner_tiny_checkpoint) and config["beta"] == 0.0
    assert config["policy_sha256"] == hashlib.sha256(planner_tiny_checkpoint.read_bytes()).hexdigest()
    assert datasets["expert"].config["policy"] is None


def test_model_driven_trajectories_differ_from_the_experts(datasets):
    expert, model = datasets["expert"], datasets["model"]
    assert not np.array_equal(expert.column("ego_x")[:400], model.column("ego_x")[:400])


def test_with_beta_1_the_expert_drives_and_the_data_is_the_expert_collection(datasets):
    for name in ("command", "set_speed", "ego_x", "future_label", "ta_state"):
        assert np.array_equal(datasets["expert"].column(name), datasets["beta1"].column(name)), name


def test_labels_are_the_experts_decisions_on_the_states_the_model_reached(datasets, planner_tiny_checkpoint,
                                                                          train_track):
    """Drive the same episodes with the model alone and ask an independent expert on every state."""
    from expert.rule_based import ExpertPolicy
    from hwysim.observe import Observer
    from hwysim.params import SimParams
    from hwysim.rollout import EpisodeSpec, Sink, run_episodes
    from hwysim.sim import BatchSim
    from planner.policy import ModelPolicy

    sim = BatchSim(train_track, 2, max_density_per_km=35.0, params=SimParams(max_steps=600))
    specs = []
    for episode in range(2):
        density, mix = episode_scenario(0, episode, 5.0, 35.0)
        specs.append(EpisodeSpec(episode=episode, density=density, behaviour_mix=mix))
    shadow = ExpertPolicy(sim)
    seen = {}  # (episode, step) -> (expert command, expert set speed, model command)

    class Ask(Sink):
        def episode_started(self, sim, env, spec):
            shadow.reset(np.array([env]))

        def before_step(self, sim, obs, cmd_lane, cmd_speed, running, steps):
            lane, speed = shadow.act(obs)
            for k, env in enumerate(running):
                seen[(int(sim.episodes.episode[env]), int(steps[k]))] = (int(lane[env]), float(speed[env]),
                                                                        int(cmd_lane[env]))

    run_episodes(sim, Observer(sim), ModelPolicy.from_checkpoint(planner_tiny_checkpoint, sim), specs, 0, [Ask()])
    ds = datasets["model"]
    keys = list(zip(ds.column("episode").tolist(), ds.column("step").tolist()))
    assert len(keys) > 0
    assert ds.column("command").tolist() == [seen[k][0] for k in keys]
    assert np.array_equal(ds.column("set_speed"), np.array([seen[k][1] for k in keys], np.float32))
    assert any(seen[k][2] != seen[k][0] for k in keys)  # the model's own calls are not what was stored


def test_the_episode_driver_is_a_draw_of_seed_and_episode():
    draws = [expert_drives(0, episode, 0.3) for episode in range(2000)]
    assert draws == [expert_drives(0, episode, 0.3) for episode in range(2000)]
    assert 0.25 < np.mean(draws) < 0.35
    assert not any(expert_drives(0, e, 0.0) for e in range(100)) and all(expert_drives(0, e, 1.0) for e in range(100))


def test_bad_dagger_flags_are_one_line(tmp_path, planner_tiny_checkpoint):
    assert_one_line_error(hwysim("collect", "--out", tmp_path / "a", "--beta", "0.5"), "--beta needs --policy")
    assert_one_line_error(hwysim("collect", "--out", tmp_path / "b", "--policy", str(planner_tiny_checkpoint),
                                 "--beta", "1.5"), "--beta")
    assert_one_line_error(hwysim("collect", "--out", tmp_path / "c", "--policy", tmp_path / "missing.pt"), "--policy")
    assert not any((tmp_path / name).exists() for name in "abc")


def test_the_cli_records_the_models_decision_layer(planner_tiny_checkpoint, tmp_path):
    from hwysim.cli import main
    from planner.decision import DecisionSettings

    out = tmp_path / "dagger"
    assert main(["collect", "--out", str(out), "--policy", str(planner_tiny_checkpoint), "--beta", "0.25",
                 "--episodes", "1", "--steps-per-episode", "300", "--envs", "1", "--decision-hold", "3",
                 "--no-progress"]) == 0
    config = Dataset(out).config
    assert config["beta"] == 0.25 and config["decision"] == {**DecisionSettings().to_dict(), "hold": 3}
