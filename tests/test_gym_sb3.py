"""`HighwaySB3VecEnv` (hwysim.gym.sb3): SB3's VecEnv conventions over the native batch, checked against
`HighwayVectorEnv` in SAME_STEP mode step for step, and SB3's PPO learning on it (examples/train_sb3_ppo.py)."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from hwysim.gym import EnvConfig, HighwayVectorEnv  # noqa: E402
from hwysim.gym.sb3 import HighwaySB3VecEnv  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
# 2 s episodes at 0.5 s decisions: every environment is truncated at its 4th step, then autoreset
CONFIG = EnvConfig(decision_period_s=0.5, episode_s=2.0, density_min=15.0, density_max=25.0)
N_ENVS = 6


@pytest.fixture(autouse=True)
def sb3_logs_in_tmp_path(tmp_path, monkeypatch):
    """SB3's learn() makes a log folder under the system temp folder unless SB3_LOGDIR names one: keep the
    suite's runs (in process and in the example's subprocess, which inherits the variable) inside tmp_path."""
    monkeypatch.setenv("SB3_LOGDIR", str(tmp_path / "sb3_logs"))


def _actions(rng, n_steps):
    return rng.integers(0, 5, size=(n_steps, N_ENVS))


def test_steps_match_the_vector_env_in_same_step_mode_with_terminal_observations():
    """Guards against an adapter that returns the post-reset observation without the final one, loses the
    truncation flag (SB3 would then not bootstrap a truncated episode) or reorders environments."""
    actions = _actions(np.random.default_rng(1), 10)
    sb3 = HighwaySB3VecEnv(N_ENVS, CONFIG)
    ref = HighwayVectorEnv(N_ENVS, CONFIG, autoreset_mode="SameStep")
    sb3.seed(0)  # seed 0 is a seed, not "none"
    obs = sb3.reset()
    ref_obs, _ = ref.reset(seed=0)
    for key in ref_obs:
        np.testing.assert_array_equal(obs[key], ref_obs[key])
    truncations = 0
    for step_actions in actions:
        sb3.step_async(step_actions)
        obs, rewards, dones, infos = sb3.step_wait()
        ref_obs, ref_rewards, terminated, truncated, ref_infos = ref.step(step_actions)
        assert isinstance(infos, list) and len(infos) == N_ENVS
        np.testing.assert_array_equal(dones, terminated | truncated)
        np.testing.assert_allclose(rewards, ref_rewards.astype(np.float32))
        for key in ref_obs:
            np.testing.assert_array_equal(obs[key], ref_obs[key])
        for e in range(N_ENVS):
            assert infos[e]["episode_id"] == ref_infos["episode_id"][e]
            if dones[e]:
                assert infos[e]["TimeLimit.truncated"] == bool(truncated[e] and not terminated[e])
                for key, value in ref_infos["final_obs"][e].items():
                    np.testing.assert_array_equal(infos[e]["terminal_observation"][key], value)
                truncations += int(infos[e]["TimeLimit.truncated"])
            else:
                assert "terminal_observation" not in infos[e]
    assert truncations >= N_ENVS  # every environment reached the 2 s budget at least once


def test_seed_gives_the_same_episodes_and_another_seed_other_ones():
    def first_observation(seed):
        envs = HighwaySB3VecEnv(N_ENVS, CONFIG)
        envs.seed(seed)
        return envs.reset()["objects"]

    np.testing.assert_array_equal(first_observation(0), first_observation(0))
    assert not np.array_equal(first_observation(0), first_observation(1))


def test_attribute_access_answers_once_per_index():
    envs = HighwaySB3VecEnv(N_ENVS, CONFIG)
    assert envs.get_attr("num_envs") == [N_ENVS] * N_ENVS
    assert envs.get_attr("render_mode", indices=[0, 2]) == [None, None]
    assert envs.env_is_wrapped(object) == [False] * N_ENVS
    assert envs.render_mode is None


def test_ppo_learns_on_the_native_batch_and_monitor_sees_its_episodes():
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecMonitor

    envs = VecMonitor(HighwaySB3VecEnv(N_ENVS, CONFIG))
    model = PPO("MultiInputPolicy", envs, n_steps=8, batch_size=24, n_epochs=1, seed=0, device="cpu")
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(total_timesteps=8 * N_ENVS * 2)
    assert model.num_timesteps == 8 * N_ENVS * 2
    assert len(model.ep_info_buffer) >= N_ENVS  # VecMonitor saw the truncated episodes end
    assert any(not np.array_equal(a, b.detach()) for a, b in zip(before, model.policy.parameters()))


def test_the_sb3_example_trains_and_compares_both_paths(tmp_path):
    out = tmp_path / "policy.pt"
    result = subprocess.run([sys.executable, str(ROOT / "examples" / "train_sb3_ppo.py"), "--envs", "4",
                             "--timesteps", "64", "--n-steps", "8", "--compare", "--out", str(out)],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert "native HighwaySB3VecEnv x 4" in result.stdout and "wrapped make_vec_env x 4" in result.stdout
    assert "native / wrapped" in result.stdout
    import torch

    state = torch.load(out, weights_only=True)
    assert state and all(hasattr(v, "shape") for v in state.values())
