"""Train Stable-Baselines3's PPO on hwysim's native batch, and time it against SB3's usual wrapped path.

    pip install -e ".[sb3]"
    python examples/train_sb3_ppo.py --envs 64 --timesteps 200000 --out sb3-policy.pt  # train, save the policy
    python examples/train_sb3_ppo.py --envs 64 --timesteps 16384 --compare             # env-steps/s, both paths

The native path is `HighwaySB3VecEnv` (hwysim.gym.sb3): one BatchSim steps all E environments together.
The wrapped path is what SB3 users write by default, `make_vec_env("hwysim/Highway-v0", n_envs=E)`: E
single environments in a DummyVecEnv, stepped one after another. Both train the same PPO (SB3's defaults but
`n_steps`, so that one rollout is n_steps x E decisions) on the same environment configuration: ego tuple +
object list, discrete meta-actions, one decision every 0.5 s, 60 s episodes. `--compare` prints env-steps/s
of `learn()` (PPO's updates included) for each path and their ratio. `--out` saves the policy's torch state
dict (load it with torch.load(path, weights_only=True) into `PPO(...).policy`), not SB3's zip, which pickles
parts of the model.
"""
from __future__ import annotations

import argparse
import time

import gymnasium
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecMonitor

import hwysim.gym  # noqa: F401  (registers hwysim/Highway-v0)
from hwysim.gym import EnvConfig
from hwysim.gym.sb3 import HighwaySB3VecEnv

CONFIG = EnvConfig(observation=("ego", "objects"), action="discrete", decision_period_s=0.5, episode_s=60.0)


def native_envs(n_envs: int):
    return VecMonitor(HighwaySB3VecEnv(num_envs=n_envs, config=CONFIG))


def wrapped_envs(n_envs: int):
    return make_vec_env(lambda: gymnasium.make("hwysim/Highway-v0", config=CONFIG), n_envs=n_envs)


def learn(envs, timesteps: int, n_steps: int, seed: int) -> tuple[PPO, float]:
    """PPO on `envs` for `timesteps` decisions; returns the model and env-steps/s of learn()."""
    model = PPO("MultiInputPolicy", envs, n_steps=n_steps, batch_size=min(256, n_steps * envs.num_envs),
                seed=seed, verbose=0, device="cpu")
    start = time.perf_counter()
    model.learn(total_timesteps=timesteps)
    return model, model.num_timesteps / (time.perf_counter() - start)


def mean_return(model: PPO) -> float:
    returns = [info["r"] for info in model.ep_info_buffer]
    return sum(returns) / len(returns) if returns else float("nan")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, default=64, help="environments (default 64)")
    parser.add_argument("--timesteps", type=int, default=200_000, help="decisions to learn from (default 200k)")
    parser.add_argument("--n-steps", type=int, default=64, help="PPO rollout length per environment (default 64)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="save the trained policy's state dict here (a .pt file)")
    parser.add_argument("--compare", action="store_true", help="also time the wrapped make_vec_env path")
    args = parser.parse_args(argv)

    envs = native_envs(args.envs)
    model, native_rate = learn(envs, args.timesteps, args.n_steps, args.seed)
    print(f"native HighwaySB3VecEnv x {args.envs}: {native_rate:,.0f} env-steps/s, "
          f"{model.num_timesteps} decisions, mean episode return {mean_return(model):.2f}")
    if args.out:
        torch.save(model.policy.state_dict(), args.out)
        print(f"policy state dict saved to {args.out}")
    envs.close()
    if args.compare:
        wrapped = wrapped_envs(args.envs)
        wrapped_model, wrapped_rate = learn(wrapped, args.timesteps, args.n_steps, args.seed)
        print(f"wrapped make_vec_env x {args.envs}: {wrapped_rate:,.0f} env-steps/s, "
              f"{wrapped_model.num_timesteps} decisions, mean episode return {mean_return(wrapped_model):.2f}")
        print(f"native / wrapped: {native_rate / wrapped_rate:.1f}x")
        wrapped.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
