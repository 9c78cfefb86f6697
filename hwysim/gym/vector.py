"""`HighwayVectorEnv`: E highway environments stepped together in one BatchSim (Gymnasium's vector API).

    envs = HighwayVectorEnv(num_envs=256, config=EnvConfig(decision_period_s=0.1))
    obs, infos = envs.reset(seed=0)
    obs, rewards, terminated, truncated, infos = envs.step(envs.action_space.sample())

Autoreset (`metadata["autoreset_mode"]`, chosen with `autoreset_mode=`):
- NEXT_STEP (default, Gymnasium's): the step after an environment's episode ended resets it instead of
  stepping it: that step returns its first observation, reward 0, terminated = truncated = False.
- SAME_STEP: the step that ends an episode resets it at once and returns the new first observation;
  infos["final_obs"] (object array of observation dicts) and infos["final_info"] hold the last ones.
- DISABLED: ended environments stay ended until reset(options={"reset_mask": mask}).

Episode ids: reset(seed=s) starts episode i of seed s in environment i; environment i's k-th episode after
that is episode i + k E. reset() without a seed goes on with the next ids of the same seed. Episode (s, j)
is the same simulation whatever E, the thread count or the slot it runs in (hwysim.gym.core).
"""
from __future__ import annotations

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from hwysim.errors import ConfigError
from hwysim.gym.config import META_ACTIONS, EnvConfig
from hwysim.gym.core import HighwayCore, check_seed
from hwysim.gym.observation import observation_space, single
from hwysim.gym.render import rgb_frames

RENDER_MODES = ("rgb_array", "rerun")


def action_space(config: EnvConfig) -> spaces.Space:
    if config.action == "discrete":
        return spaces.Discrete(len(META_ACTIONS))
    return spaces.Box(low=-1.0, high=1.0, shape=(2,), dtype=np.float32)


def check_render_mode(render_mode) -> None:
    if render_mode is not None and render_mode not in RENDER_MODES:
        raise ConfigError(f"render_mode must be None or one of {', '.join(RENDER_MODES)}, got {render_mode!r}")


def _with_masks(info: dict) -> dict:
    """Gymnasium's vector info layout: every key also as '_key', a (E,) mask (all environments here). The masks
    are the rows of one array, allocated at once (one allocation per key cost more than the rest of this), each
    row its own memory."""
    out = {}
    if not info:
        return out
    masks = np.ones((len(info), next(iter(info.values())).shape[0]), bool)
    for row, (key, value) in enumerate(info.items()):
        out[key] = value
        out["_" + key] = masks[row]
    return out


class HighwayVectorEnv(VectorEnv):
    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 10, "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 16, config: EnvConfig | None = None, render_mode: str | None = None,
                 autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP):
        check_render_mode(render_mode)
        try:
            mode = AutoresetMode(autoreset_mode)
        except ValueError:
            raise ConfigError(f"autoreset_mode must be one of {[m.value for m in AutoresetMode]}, "
                              f"got {autoreset_mode!r}") from None
        self.config = config if config is not None else EnvConfig()
        self.core = HighwayCore(self.config, num_envs, render_mode)
        self.sim = self.core.sim
        self.num_envs = self.core.n_envs
        self.render_mode = render_mode
        self.autoreset_mode = mode
        self.metadata = {**type(self).metadata, "autoreset_mode": mode,
                         "render_fps": round(1.0 / self.config.decision_period_s)}
        self.single_observation_space = observation_space(self.config)
        self.single_action_space = action_space(self.config)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.episode_round = np.zeros(self.num_envs, np.int64)  # k: environment i runs episode i + k E
        self.needs_reset = np.zeros(self.num_envs, bool)
        self.base_seed = None

    def _episode_ids(self, envs) -> np.ndarray:
        return envs + self.episode_round[envs] * self.num_envs

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """seed: a non-negative int (or None: the next episodes of the current seed, a random one at first).
        options: {"reset_mask": (E,) bool} resets only those environments."""
        envs = np.arange(self.num_envs)
        if options and "reset_mask" in options:
            mask = np.asarray(options["reset_mask"], bool)
            if mask.shape != (self.num_envs,):
                raise ConfigError(f"reset_mask must be {self.num_envs} booleans, got shape {mask.shape}")
            envs = np.flatnonzero(mask)
        if seed is not None:
            seed = check_seed(seed)
            self._np_random, self._np_random_seed = seeding.np_random(seed)
            self.base_seed = seed
            self.episode_round[:] = 0
        elif self.base_seed is None:
            self.base_seed = int(self.np_random.integers(2 ** 31))
        else:
            self.episode_round[envs] += 1  # the next episodes of these environments
        self.core.reset_envs(envs, self._episode_ids(envs), self.base_seed)
        self.needs_reset[envs] = False
        self.core.observe()
        obs = self.core.build(envs, np.empty(0, np.int64))
        return obs, _with_masks(self.core.infos())

    def step(self, actions):
        core = self.core
        core.decode(actions)
        stepped, terms = core.advance()
        reward, terminated, truncated, terms = core.outcome(stepped, terms)
        ended = np.flatnonzero(terminated | truncated)
        started = np.empty(0, np.int64)
        if self.autoreset_mode == AutoresetMode.NEXT_STEP and self.needs_reset.any():
            started = np.flatnonzero(self.needs_reset)
            self._autoreset(started)
        core.observe()
        obs = core.build(started, stepped)
        infos = core.infos(terms)
        final = None
        if self.autoreset_mode == AutoresetMode.SAME_STEP and ended.size:
            final = {"obs": {e: single(obs, e) for e in ended}, "info": {k: v.copy() for k, v in infos.items()}}
            self._autoreset(ended)
            core.observe()
            fresh = core.build(ended, np.empty(0, np.int64))
            for key in obs:
                obs[key][ended] = fresh[key][ended]
            infos = core.infos(terms)
        elif self.autoreset_mode == AutoresetMode.NEXT_STEP:
            self.needs_reset[ended] = True
        infos = _with_masks(infos)
        if final is not None:
            final_obs = np.full(self.num_envs, None, dtype=object)
            for e, o in final["obs"].items():
                final_obs[e] = o
            mask = np.zeros(self.num_envs, bool)
            mask[ended] = True
            infos["final_obs"], infos["_final_obs"] = final_obs, mask
            infos["final_info"], infos["_final_info"] = _with_masks(final["info"]), mask.copy()
        return obs, reward, terminated, truncated, infos  # reward: a fresh (E,) float64 (HighwayCore.outcome)

    def _autoreset(self, envs) -> None:
        self.episode_round[envs] += 1
        self.core.reset_envs(envs, self._episode_ids(envs), self.base_seed)
        self.needs_reset[envs] = False

    def render(self):
        """rgb_array: a tuple of E frames (100 s, 50 s, 3) uint8 (s = config.render_scale); rerun: None."""
        if self.render_mode != "rgb_array":
            return None
        frames = rgb_frames(self.sim, self.core.obs, np.arange(self.num_envs), self.config.render_scale)
        return tuple(frames)

    def set_scene(self, env: int, **vehicles):
        """Start a hand-built scene in environment env (hwysim.sim.BatchSim.set_vehicles arguments)."""
        self.core.set_scene(env, **vehicles)
        self.needs_reset[env] = False
        self.core.observe()
        return self.core.build(np.array([env]), np.empty(0, np.int64))

    def close_extras(self, **kwargs) -> None:
        self.core.close()
