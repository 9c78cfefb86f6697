"""HighwayVectorEnv: spaces, autoreset modes, and reset(seed=) determinism against BatchSim run directly."""

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

from gymnasium.vector import AutoresetMode  # noqa: E402

from hwysim.gym import EnvConfig, HighwayEnv, HighwayVectorEnv  # noqa: E402
from hwysim.gym.core import episode_densities  # noqa: E402
from hwysim.observe import Observer  # noqa: E402
from hwysim.sim import BatchSim  # noqa: E402
from hwysim.state import CMD_KEEP  # noqa: E402
from hwysim.track import load_track  # noqa: E402

IDLE = 1


def test_spaces_are_batched_and_contain_the_observations():
    config = EnvConfig(observation=("ego", "objects", "lane_image", "history"), action="box")
    envs = HighwayVectorEnv(3, config)
    assert envs.observation_space["objects"].shape == (3, 20, 5)
    assert envs.observation_space["lane_image"].shape == (3, 100, 50)
    assert envs.observation_space["history_objects"].shape == (3, 6, 20, 5)
    assert envs.action_space.shape == (3, 2) and envs.single_action_space.shape == (2,)
    assert envs.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    obs, infos = envs.reset(seed=0)
    assert envs.observation_space.contains(obs)
    assert infos["episode_id"].tolist() == [0, 1, 2] and infos["_episode_id"].all()
    envs.action_space.seed(0)
    obs, rewards, terminated, truncated, infos = envs.step(envs.action_space.sample())
    assert envs.observation_space.contains(obs)
    assert rewards.shape == (3,) and terminated.dtype == bool and truncated.shape == (3,)
    assert set(infos) >= {"progress_m", "keep_right_s", "right_passes", "lane_changes", "done_reason"}
    # the object list is the simulator's, nearest first
    d = np.hypot(obs["objects"][..., 1], obs["objects"][..., 2])
    m = obs["objects_mask"].astype(bool)
    assert all(np.all(np.diff(d[e][m[e]]) >= -1e-4) for e in range(3))


def _run_to_budget(mode):
    """3 envs, 0.5 s episodes (5 decisions of 0.1 s): every episode is truncated at the 5th step."""
    envs = HighwayVectorEnv(3, EnvConfig(episode_s=0.5), autoreset_mode=mode)
    envs.reset(seed=4)
    for _ in range(4):
        _, _, terminated, truncated, _ = envs.step(np.full(3, IDLE))
        assert not terminated.any() and not truncated.any()
    return envs, envs.step(np.full(3, IDLE))


def _first_obs(episode, seed=4):
    env = HighwayEnv(EnvConfig(episode_s=0.5))
    obs, _ = env.reset(seed=seed, options={"episode": episode})
    return obs


def test_next_step_autoreset():
    envs, (obs, rewards, terminated, truncated, infos) = _run_to_budget(AutoresetMode.NEXT_STEP)
    assert truncated.all() and not terminated.any() and infos["sim_step"].tolist() == [25, 25, 25]
    obs, rewards, terminated, truncated, infos = envs.step(np.full(3, IDLE))  # the reset step
    assert rewards.tolist() == [0.0, 0.0, 0.0] and not terminated.any() and not truncated.any()
    assert infos["episode_id"].tolist() == [3, 4, 5] and infos["sim_step"].tolist() == [0, 0, 0]
    for e in range(3):  # environment e's second episode is episode e + E, the same as a single env's
        for key, value in _first_obs(e + 3).items():
            np.testing.assert_array_equal(obs[key][e], value)
    _, _, _, _, infos = envs.step(np.full(3, IDLE))
    assert infos["sim_step"].tolist() == [5, 5, 5]


def test_same_step_autoreset():
    envs, (obs, rewards, terminated, truncated, infos) = _run_to_budget(AutoresetMode.SAME_STEP)
    assert truncated.all() and infos["_final_obs"].all()
    assert infos["episode_id"].tolist() == [3, 4, 5] and infos["final_info"]["episode_id"].tolist() == [0, 1, 2]
    assert infos["final_info"]["sim_step"].tolist() == [25, 25, 25]
    for e in range(3):
        for key, value in _first_obs(e + 3).items():
            np.testing.assert_array_equal(obs[key][e], value)
        assert not np.array_equal(infos["final_obs"][e]["ego"], obs["ego"][e])
    assert np.all(rewards > 0)  # the reward of the step that ended the episode, not of the new one


def test_disabled_autoreset_and_reset_mask():
    envs, (_, _, _, truncated, _) = _run_to_budget(AutoresetMode.DISABLED)
    assert truncated.all()
    _, rewards, _, truncated, infos = envs.step(np.full(3, IDLE))
    assert rewards.tolist() == [0.0] * 3 and not truncated.any() and infos["sim_step"].tolist() == [25] * 3
    _, infos = envs.reset(options={"reset_mask": np.array([False, True, False])})
    assert infos["episode_id"].tolist() == [0, 4, 2] and infos["sim_step"].tolist() == [25, 0, 25]


def _direct_batchsim(episodes, seed, config, decisions):
    """BatchSim driven directly as the env drives it with IDLE (keep, set speed = the local limit)."""
    sim = BatchSim(load_track(config.track), len(episodes), max_density_per_km=config.density_max,
                   params=config.sim_params())
    densities = np.empty(len(episodes))
    episode_densities(np.uint64(seed), np.asarray(episodes, np.int64), config.density_min, config.density_max,
                      densities)
    sim.reset(episodes, densities, seed=seed)
    observer = Observer(sim)
    keep = np.full(sim.n_envs, CMD_KEEP)
    for _ in range(decisions):
        cmd_speed = np.maximum(observer.observe().speed_limit, 0.0)
        for _ in range(config.decision_steps):
            sim.step(keep, cmd_speed)
    return sim


def test_reset_seed_determinism_against_batchsim_and_across_batch_sizes():
    config = EnvConfig(density_min=10.0, density_max=30.0, decision_period_s=0.2)
    envs = HighwayVectorEnv(3, config)
    envs.reset(seed=7)
    for _ in range(40):  # 8 s
        envs.step(np.full(3, IDLE))
    direct = _direct_batchsim([0, 1, 2], 7, config, 40)
    for name, array in direct.snapshot().items():
        np.testing.assert_array_equal(envs.sim.snapshot()[name], array, err_msg=name)
    single = HighwayEnv(config)  # episode 2 alone, as environment 2 of 3 ran it
    single.reset(seed=7, options={"episode": 2})
    for _ in range(40):
        single.step(IDLE)
    for name in ("s", "d", "v", "lane"):
        count = int(single.sim.episodes.count[0])
        np.testing.assert_array_equal(getattr(single.sim.vehicles, name)[0, :count],
                                      getattr(envs.sim.vehicles, name)[2, :count], err_msg=name)
    # the same seed again: bit-identical; another seed: other traffic
    again = HighwayVectorEnv(3, config)
    obs_a, _ = again.reset(seed=7)
    obs_b, _ = HighwayVectorEnv(3, config).reset(seed=7)
    obs_c, _ = HighwayVectorEnv(3, config).reset(seed=8)
    np.testing.assert_array_equal(obs_a["objects"], obs_b["objects"])
    assert not np.array_equal(obs_a["objects"], obs_c["objects"])


def test_reset_without_seed_goes_on_with_the_next_episodes():
    envs = HighwayVectorEnv(2, EnvConfig())
    _, infos = envs.reset(seed=1)
    assert infos["episode_id"].tolist() == [0, 1]
    _, infos = envs.reset()
    assert infos["episode_id"].tolist() == [2, 3]
    single = HighwayEnv()
    single.reset(seed=1)
    _, info = single.reset()
    assert info["episode_id"] == 1


THREADS_SCRIPT = """
import numba
import numpy as np
from hwysim.gym import EnvConfig, HighwayVectorEnv

envs = HighwayVectorEnv(6, EnvConfig(action="box", observation=("ego", "objects", "lane_image"), episode_s=2.0))
obs, _ = envs.reset(seed=11)
envs.action_space.seed(0)
arrays = {{}}
for t in range(30):  # 3 s: every episode ends once (2 s budget) and is autoreset
    obs, reward, terminated, truncated, infos = envs.step(envs.action_space.sample())
    for key, value in obs.items():
        arrays[f"{{key}}_{{t}}"] = value
    arrays[f"reward_{{t}}"] = reward
np.savez({out!r}, threads=numba.config.NUMBA_NUM_THREADS, **arrays)
"""


@pytest.mark.slow
def test_identical_for_1_and_2_threads(tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    results = {}
    for threads in (1, 2):
        out = tmp_path / f"threads{threads}.npz"
        env = {**os.environ, "NUMBA_NUM_THREADS": str(threads), "PYTHONPATH": str(repo)}
        done = subprocess.run([sys.executable, "-c", THREADS_SCRIPT.format(out=str(out))], env=env, cwd=repo,
                              capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr[-3000:]
        with np.load(out) as data:
            results[threads] = {name: data[name] for name in data.files}
        assert int(results[threads].pop("threads")) == threads
    assert results[1].keys() == results[2].keys()
    for name in results[1]:
        np.testing.assert_array_equal(results[1][name], results[2][name], err_msg=name)


def test_hand_built_scene_inside_a_batch_and_rgb_frames():
    envs = HighwayVectorEnv(3, EnvConfig(render_scale=2), render_mode="rgb_array")
    envs.reset(seed=5)
    envs.set_scene(1, s=[100.0], lane=[2], v=[80 / 3.6])  # alone in the left lane, the right lanes free
    keep_right = 0.0
    for _ in range(10):  # 1 s
        _, _, _, _, infos = envs.step(np.full(3, IDLE))
        keep_right += infos["keep_right_s"][1]
    assert keep_right == pytest.approx(1.0)
    assert int(envs.sim.episodes.count[1]) == 1 and int(envs.sim.episodes.count[0]) > 1
    frames = envs.render()
    assert len(frames) == 3 and all(f.shape == (200, 100, 3) and f.dtype == np.uint8 for f in frames)


@pytest.mark.parametrize("mode", ["NextStep", "SameStep"])
def test_gymnasium_vector_wrappers_see_the_episodes(mode):
    from gymnasium.wrappers.vector import RecordEpisodeStatistics

    envs = RecordEpisodeStatistics(HighwayVectorEnv(3, EnvConfig(episode_s=0.5), autoreset_mode=mode))
    envs.reset(seed=0)
    total = np.zeros(3)
    for _ in range(5):
        _, rewards, _, _, infos = envs.step(np.full(3, IDLE))
        total += rewards
    assert infos["episode"]["l"].tolist() == [5, 5, 5]
    np.testing.assert_allclose(infos["episode"]["r"], total, rtol=1e-6)



@pytest.mark.parametrize("action", ["discrete", "box"])
def test_one_call_decision_is_the_per_step_form_bit_for_bit(action):
    """HighwayCore's fused decision (hwysim/gym/decision_kernel.py) against its one-call-per-step form (the
    recorder's): observations, rewards, terminations, infos and the simulator state over episodes that end
    (short episodes and NEXT_STEP autoresets), with lane changes asked for often."""
    from hwysim.state import EF_CMD_SPEED, EI_CMD_LANE, EI_EVENTS

    config = EnvConfig(action=action, episode_s=6.0, density_min=10.0, density_max=45.0)
    fused, plain = HighwayVectorEnv(5, config), HighwayVectorEnv(5, config)
    plain.core.fused = False
    fused.action_space.seed(3)
    for env in (fused, plain):
        env.reset(seed=11)
    unread = {"env_i": [EI_CMD_LANE, EI_EVENTS], "env_f": [EF_CMD_SPEED]}  # of finished environments only
    ends = 0
    for k in range(150):
        actions = fused.action_space.sample()
        (obs_a, rew_a, term_a, trunc_a, info_a), (obs_b, rew_b, term_b, trunc_b, info_b) = (
            fused.step(actions), plain.step(actions))
        assert rew_a.tobytes() == rew_b.tobytes(), k
        assert np.array_equal(term_a, term_b) and np.array_equal(trunc_a, trunc_b), k
        ends += int((term_a | trunc_a).sum())
        for key in obs_a:
            assert obs_a[key].tobytes() == obs_b[key].tobytes(), (k, key)
        for key in info_a:
            assert np.array_equal(info_a[key], info_b[key]), (k, key)
        state_a, state_b = fused.sim.snapshot(), plain.sim.snapshot()
        finished = fused.sim.episodes.done != 0
        for name, columns in unread.items():
            for state in (state_a, state_b):
                state[name][np.ix_(finished, columns)] = 0
        for name in state_a:
            assert state_a[name].tobytes() == state_b[name].tobytes(), (k, name)
    assert ends >= 5 and fused.core.steps_taken.max() == config.decision_steps
    fused.close()
    plain.close()
