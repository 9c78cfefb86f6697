"""`HighwayEnv`: one highway environment (Gymnasium's Env API), registered as "hwysim/Highway-v0".

    env = gymnasium.make("hwysim/Highway-v0", config=EnvConfig(), render_mode="rgb_array")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

Episode ids: reset(seed=s) starts episode 0 of seed s; each later reset() without a seed starts the next id
(1, 2, ...); reset(options={"episode": j}) starts episode j (and the next resets j + 1, ...). The same
(seed, episode id) is the same simulation as in HighwayVectorEnv and in BatchSim (hwysim.gym.core).
"""
from __future__ import annotations

import gymnasium
import numpy as np
from gymnasium.utils import seeding

from hwysim.errors import ConfigError
from hwysim.gym.config import EnvConfig
from hwysim.gym.core import HighwayCore, check_seed
from hwysim.gym.observation import observation_space, single
from hwysim.gym.render import rgb_frames
from hwysim.gym.vector import RENDER_MODES, action_space, check_render_mode


def _scalars(info: dict) -> dict:
    return {key: value[0].item() for key, value in info.items()}


class HighwayEnv(gymnasium.Env):
    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 10}

    def __init__(self, config: EnvConfig | None = None, render_mode: str | None = None):
        check_render_mode(render_mode)
        self.config = config if config is not None else EnvConfig()
        self.core = HighwayCore(self.config, 1, render_mode)
        self.sim = self.core.sim
        self.render_mode = render_mode
        self.metadata = {**type(self).metadata, "render_fps": round(1.0 / self.config.decision_period_s)}
        self.observation_space = observation_space(self.config)
        self.action_space = action_space(self.config)
        self.base_seed = None
        self.next_episode = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """options: {"episode": id} to start that episode; {"density": veh/km} to override its density."""
        if seed is not None:
            seed = check_seed(seed)
            self._np_random, self._np_random_seed = seeding.np_random(seed)
            self.base_seed = seed
            self.next_episode = 0
        elif self.base_seed is None:
            self.base_seed = int(self.np_random.integers(2 ** 31))
        options = options or {}
        unknown = set(options) - {"episode", "density"}
        if unknown:
            raise ConfigError(f"unknown reset option(s) {sorted(unknown)}; allowed: episode, density")
        if "episode" in options:
            self.next_episode = int(options["episode"])
        densities = None if "density" not in options else [float(options["density"])]
        self.core.reset_envs(np.zeros(1, np.int64), [self.next_episode], self.base_seed, densities)
        self.next_episode += 1
        self.core.observe()
        obs = self.core.build(np.zeros(1, np.int64), np.empty(0, np.int64))
        return single(obs, 0), _scalars(self.core.infos())

    def step(self, action):
        core = self.core
        core.decode(np.asarray(action)[None])
        stepped, terms = core.advance()
        reward, terminated, truncated, terms = core.outcome(stepped, terms)
        core.observe()
        obs = core.build(np.empty(0, np.int64), stepped)
        return single(obs, 0), float(reward[0]), bool(terminated[0]), bool(truncated[0]), _scalars(core.infos(terms))

    def render(self):
        """rgb_array: (100 s, 50 s, 3) uint8 with s = config.render_scale, the ego in EGO_RGB; rerun: None."""
        if self.render_mode != "rgb_array":
            return None
        return rgb_frames(self.sim, self.core.obs, np.zeros(1, np.int64), self.config.render_scale)[0]

    def set_scene(self, **vehicles):
        """Start a hand-built scene (hwysim.sim.BatchSim.set_vehicles arguments, env 0); returns the obs."""
        self.core.set_scene(0, **vehicles)
        self.core.observe()
        return single(self.core.build(np.zeros(1, np.int64), np.empty(0, np.int64)), 0)

    def close(self):
        self.core.close()
        super().close()
