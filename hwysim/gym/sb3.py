"""`HighwaySB3VecEnv`: hwysim's native batch as a Stable-Baselines3 `VecEnv` (optional extra `sb3`).

    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecMonitor
    from hwysim.gym import EnvConfig
    from hwysim.gym.sb3 import HighwaySB3VecEnv

    envs = VecMonitor(HighwaySB3VecEnv(num_envs=64, config=EnvConfig(decision_period_s=0.5)))
    PPO("MultiInputPolicy", envs).learn(100_000)

Why: `make_vec_env("hwysim/Highway-v0", n_envs=E)` gives SB3 E single environments, each with a BatchSim of
one environment, stepped one after another in Python. This adapter hands SB3 one `HighwayVectorEnv`, so the E
environments advance in one numba call per simulator step (the same idea as EnvPool's `VecAdapter`).

SB3's conventions, mapped onto Gymnasium's vector API:
- autoreset: SB3 resets an ended environment in the step that ended it and keeps the last observation in
  `infos[i]["terminal_observation"]`; the wrapped env runs in Gymnasium's SAME_STEP mode, which does exactly
  that (its `final_obs`).
- `dones = terminated | truncated`; `infos[i]["TimeLimit.truncated"]` is True when the step budget ended the
  episode and nothing else did, so SB3 bootstraps the value of a truncated episode.
- seeds: `seed(s)` (or `model.set_random_seed`) makes the next `reset()` start episode i of seed s in
  environment i, as `HighwayVectorEnv.reset(seed=s)`; SB3's per-environment seeds s + i are not needed, since
  one seed and the episode id already give every environment its own stream (hwysim.gym.vector).
- infos: one dict per environment with the wrapped env's info arrays at that index (episode_id, done_reason,
  collision_kind, ego_fault, the reward terms, ...), as plain Python scalars.
- get_attr / set_attr / env_method act on the one wrapped vector env and return its answer once per index.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

try:
    from stable_baselines3.common.vec_env.base_vec_env import VecEnv
except ImportError as exc:  # pragma: no cover - the extra is not installed
    raise ImportError('hwysim.gym.sb3 needs stable-baselines3 >= 2.4: pip install "hwysim[sb3]"') from exc

from hwysim.gym.config import EnvConfig
from hwysim.gym.vector import HighwayVectorEnv


def _indices(indices, n_envs: int) -> list[int]:
    if indices is None:
        return list(range(n_envs))
    if isinstance(indices, (int, np.integer)):
        return [int(indices)]
    return [int(i) for i in indices]


class HighwaySB3VecEnv(VecEnv):
    """E hwysim environments in one BatchSim, behind SB3's VecEnv interface (see the module docstring)."""

    def __init__(self, num_envs: int = 64, config: EnvConfig | None = None, render_mode: str | None = None):
        self.venv = HighwayVectorEnv(num_envs=num_envs, config=config, render_mode=render_mode,
                                     autoreset_mode="SameStep")
        super().__init__(self.venv.num_envs, self.venv.single_observation_space, self.venv.single_action_space)
        self._actions: np.ndarray | None = None

    # -- SB3's core interface ------------------------------------------------------------------------------
    def reset(self):
        seed = self._seeds[0]
        obs, infos = self.venv.reset(seed=seed)
        self.reset_infos = self._per_env(infos)
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self):
        if self._actions is None:
            raise RuntimeError("step_wait() without step_async()")
        obs, rewards, terminated, truncated, infos = self.venv.step(self._actions)
        self._actions = None
        dones = terminated | truncated
        per_env = self._per_env(infos)
        if dones.any():
            final_obs = infos["final_obs"]
            for e in np.flatnonzero(dones):
                per_env[e]["terminal_observation"] = final_obs[e]
                per_env[e]["TimeLimit.truncated"] = bool(truncated[e] and not terminated[e])
        return obs, rewards.astype(np.float32), dones, per_env

    def close(self) -> None:
        self.venv.close()

    def seed(self, seed: int | None = None) -> Sequence[None | int]:
        """The next reset() starts episode i of `seed` in environment i (None: the next episodes)."""
        self._seeds = [None if seed is None else seed + i for i in range(self.num_envs)]
        return self._seeds

    # -- attribute access ---------------------------------------------------------------------------------
    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        value = getattr(self.venv, attr_name)
        return [value for _ in _indices(indices, self.num_envs)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        setattr(self.venv, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        result = getattr(self.venv, method_name)(*method_args, **method_kwargs)
        return [result for _ in _indices(indices, self.num_envs)]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in _indices(indices, self.num_envs)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        frames = self.venv.render()
        return list(frames) if frames is not None else [None] * self.num_envs

    # -- helpers ------------------------------------------------------------------------------------------
    def _per_env(self, infos: dict) -> list[dict]:
        """Gymnasium's (E,)-array infos -> SB3's list of E dicts of Python scalars (masks and finals left out)."""
        arrays = {k: v for k, v in infos.items()
                  if not k.startswith("_") and k not in ("final_obs", "final_info") and isinstance(v, np.ndarray)}
        columns = {k: v.tolist() for k, v in arrays.items()}
        return [{k: column[e] for k, column in columns.items()} for e in range(self.num_envs)]
