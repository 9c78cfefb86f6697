"""`HighwayCore`: E environments in one BatchSim behind Gymnasium's step semantics (both env classes use it).

One env step = one decision: the actions become the Travel Assist command (sent at the first 20 ms step only)
and the ACC set speed, then the simulator runs `config.decision_steps` steps of 20 ms and after each step
hwysim.gym.rules_reward adds that step's terms, all in one numba call (hwysim/gym/decision_kernel.py; with a
recorder, one call per step and the recorder after each). Finished environments are left alone by the
kernel, so an environment that ends early in a decision simply stops there.

Reward of a decision step (weights w = config.rewards, all >= 0):
    r =   w.progress   * progress_m            metres driven along the road (reference line) in the step
        - w.speed_error * speed_error_m        integral of |v - local limit| dt over the step [m/s * s]
        - w.keep_right * keep_right_s          seconds of keep-right violation (hwysim.rules, as Table 2)
        - w.right_pass * right_passes          vehicles passed on the right above the congestion speed (same)
        - w.lane_change * lane_changes         Travel Assist lane changes started (the ego began to move)
        - w.collision_ego_fault                once, if the step ended in a collision the ego caused
        - w.collision_not_ego_fault            once, if it ended in a collision another vehicle caused
terminated: collision or a completed lap; truncated: the step budget (config.episode_s) ran out.

Seeds and episode ids: an episode is the simulator's (seed, episode id) pair (hwysim.sim: bit-identical
whatever the batch and thread count); its density is uniform in [density_min, density_max], drawn from a
hash of (seed, id). `reset_envs(envs, ids)` starts the given ids; the env classes pick the ids.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from hwysim.cpu import numba_thread_tuner
from hwysim.errors import ConfigError
from hwysim.gym.bookkeeping import decision_outcome, discrete_commands
from hwysim.gym.config import EnvConfig
from hwysim.gym.decision_kernel import advance_decision
from hwysim.gym.observation import ObservationBuilder
from hwysim.gym.rules_reward import RuleMeasures
from hwysim.jit import EntryCache
from hwysim.observe import Observer
from hwysim.rng import episode_key, splitmix64
from hwysim.rollout import EpisodeSpec
from hwysim.rules import FOLLOW_RANGE_M, KEEP_RIGHT_HORIZON_S, KEEP_RIGHT_REAR_GAP_M, KEEP_RIGHT_REAR_TTC_S
from hwysim.sim import DEFAULT_BEHAVIOUR_MIX, BatchSim
from hwysim.state import (
    CMD_KEEP, CMD_LEFT, CMD_RIGHT, DONE_COLLISION, EGO_FAULT_KINDS,
)
from hwysim.track import TrackError, load_track

DISCRETE_COMMAND = np.array([CMD_LEFT, CMD_KEEP, CMD_RIGHT, CMD_KEEP, CMD_KEEP], np.int64)  # META_ACTIONS order
DISCRETE_OFFSET_SIGN = np.array([0.0, 0.0, 0.0, 1.0, -1.0])
BOX_LANE_THRESHOLD = 1.0 / 3.0
DENSITY_SALT = np.uint64(0x6779_6D5F_6465_6E73)  # "gym_dens": the density stream of an episode key
RRD_LOG_EVERY = 5  # rerun: scenes at 10 Hz, time series every step (as hwysim eval / record)
INFO_TERMS = ("progress_m", "speed_error_m", "keep_right_s", "right_passes", "lane_changes")


@njit(cache=True)
def episode_densities(seed, episodes, lo, hi, out):
    """out[k] = lo + (hi - lo) u, u in [0, 1) a hash of (seed, episodes[k])."""
    for k in range(episodes.shape[0]):
        bits = splitmix64(episode_key(seed, episodes[k]) ^ DENSITY_SALT)
        out[k] = lo + (hi - lo) * (float(bits >> np.uint64(11)) * (1.0 / 9007199254740992.0))


def _ego_fault(kind: np.ndarray) -> np.ndarray:
    """(E,) bool: the collision kind is one of the ego's fault (EGO_FAULT_KINDS)."""
    fault = kind == EGO_FAULT_KINDS[0]
    for k in EGO_FAULT_KINDS[1:]:
        fault |= kind == k
    return fault


def check_seed(seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0 or seed >= 2 ** 63:
        raise ConfigError(f"seed must be a non-negative integer below 2**63, got {seed!r}")
    return int(seed)


class HighwayCore:
    def __init__(self, config: EnvConfig, n_envs: int, render_mode: str | None = None):
        if not isinstance(config, EnvConfig):
            raise ConfigError(f"config must be a hwysim.gym.EnvConfig, got {type(config).__name__}")
        try:
            track = load_track(config.track)
        except TrackError as exc:
            raise ConfigError(str(exc)) from None
        self.config = config
        self.sim = BatchSim(track, n_envs, max_density_per_km=max(config.density_max, 1.0),
                            params=config.sim_params())
        e = self.sim.n_envs
        self.n_envs = e
        self.observer = Observer(self.sim)
        self.rules = RuleMeasures(self.sim)
        self.builder = ObservationBuilder(config, self.sim)
        self.offset = np.zeros(e)  # [m/s] discrete actions: set speed - local limit
        self.cmd_lane = np.zeros(e, np.int64)
        self.cmd_speed = np.zeros(e)
        self.keep = np.full(e, CMD_KEEP, np.int64)
        self.events = np.zeros(e, np.int64)
        self.steps_taken = np.zeros(e, np.int64)  # simulator steps of each environment in the last decision
        self.fused = True  # advance in one numba call (False: one call per step, the recorder's form)
        self._advance_decision = EntryCache(advance_decision)
        self.seed = 0
        self.specs: list[EpisodeSpec | None] = [None] * e
        self.obs = None  # the simulator's Observation after the last reset / step
        self.recorder = None
        if render_mode == "rerun":
            from viz.recording import RerunSink  # lazy: rerun (the viz extra) only when recording

            self.recorder = RerunSink(config.rerun_dir, log_every=RRD_LOG_EVERY,
                                      max_episodes=config.rerun_max_episodes, meta={"policy": "gym"})
        self.recording = np.zeros(e, bool)  # an episode the recorder has seen start and not end
        # numba's thread count chosen by measured speed, as in the rollout loop (hwysim/cpu.py): ticked once
        # per decision with the environment-steps it took, so the caller's own time between decisions counts too
        self.tuner = numba_thread_tuner()

    # ------------------------------------------------------------------ episodes
    def reset_envs(self, envs, episodes, seed: int, densities=None) -> None:
        envs = np.asarray(envs, np.int64)
        episodes = np.asarray(episodes, np.int64)
        if densities is None:
            densities = np.empty(envs.shape[0])
            episode_densities(np.uint64(seed), episodes, float(self.config.density_min),
                              float(self.config.density_max), densities)
        self._end_recordings(envs)
        self.seed = seed
        self.sim.reset(episodes, densities, seed=seed, env_ids=envs)
        self._started(envs, episodes, densities)

    def _started(self, envs, episodes, densities) -> None:
        self.offset[envs] = 0.0
        self.cmd_speed[envs] = self.sim.ego.cmd_speed[envs]
        self.rules.start(envs)
        for e, ep, d in zip(envs, episodes, densities):
            self.specs[e] = EpisodeSpec(episode=int(ep), density=float(d), behaviour_mix=DEFAULT_BEHAVIOUR_MIX)
        if self.recorder is not None:
            self.recorder.meta["seed"] = self.seed
            for e in envs:
                self.recorder.episode_started(self.sim, int(e), self.specs[e])
                self.recording[e] = True

    def set_scene(self, env: int, **vehicles) -> None:
        """A hand-built scene in environment env (BatchSim.set_vehicles arguments); then observe()."""
        self._end_recordings(np.array([env]))
        self.sim.set_vehicles(env, **vehicles)
        self._started(np.array([env], np.int64), [int(self.sim.episodes.episode[env])], [0.0])

    def _end_recordings(self, envs) -> None:
        if self.recorder is None:
            return
        for e in envs:
            if self.recording[e]:
                self.recorder.episode_ended(self.sim, int(e), self.specs[e])
                self.recording[e] = False

    def close(self) -> None:
        self.tuner.close()
        if self.recorder is not None:
            self._end_recordings(np.flatnonzero(self.recording))
            self.recorder.close()

    # ------------------------------------------------------------------ actions
    def decode(self, actions) -> None:
        """Actions of all environments -> self.cmd_lane (E,) and self.cmd_speed (E,) [m/s]."""
        c, e = self.config, self.n_envs
        limit = self.obs.speed_limit
        if c.action == "discrete":
            a = np.asarray(actions)
            if a.shape != (e,) or not np.issubdtype(a.dtype, np.integer) or not discrete_commands(
                    a.astype(np.int64, copy=False), self.offset, limit, float(c.speed_step_mps),
                    -float(c.max_below_limit_mps), float(c.max_above_limit_mps), DISCRETE_COMMAND,
                    DISCRETE_OFFSET_SIGN, self.cmd_lane, self.cmd_speed):
                raise ConfigError(f"discrete actions must be {e} integers in 0..4 (LANE_LEFT, IDLE, LANE_RIGHT, "
                                  f"FASTER, SLOWER), got {np.asarray(actions)!r}")
        else:
            a = np.asarray(actions, dtype=np.float64)
            if a.shape != (e, 2) or not np.isfinite(a).all():
                raise ConfigError(f"box actions must be finite, of shape ({e}, 2) (lane command, set speed), "
                                  f"got shape {a.shape}")
            a = np.clip(a, -1.0, 1.0)
            self.cmd_lane[:] = np.where(a[:, 0] >= BOX_LANE_THRESHOLD, CMD_LEFT,
                                        np.where(a[:, 0] <= -BOX_LANE_THRESHOLD, CMD_RIGHT, CMD_KEEP))
            self.cmd_speed[:] = np.maximum(limit + a[:, 1] * c.box_speed_range_mps, 0.0)

    # ------------------------------------------------------------------ stepping
    def advance(self) -> tuple[np.ndarray, dict]:
        """One decision for the running environments with self.cmd_lane / cmd_speed.
        Returns (stepped (n,) the environments that were running, their reward terms: RuleMeasures.terms())."""
        sim, ep = self.sim, self.sim.episodes
        self.rules.clear()
        self.events[:] = 0
        stepped = np.flatnonzero(ep.done == 0)
        self.travelled0 = sim.vehicles.travelled[:, 0].copy()
        if self.recorder is None and self.fused:
            self._advance_fused()
        else:
            self._advance_per_step(stepped)
        return stepped, self.rules.terms()

    def _advance_fused(self) -> None:
        """The decision in one call (hwysim/gym/decision_kernel.py): the same state and terms as _advance_per_step."""
        sim, rules = self.sim, self.rules.rules
        self._advance_decision(
            (*sim.kernel_owners(), self.rules, rules),
            (*sim._kernel_args(), sim.decision_steps, np.int64(self.config.decision_steps), self.cmd_lane,
             self.cmd_speed, rules.prev_delta, rules.seen_step, rules.followed_lane, rules.longest,
             rules.congestion_speed, FOLLOW_RANGE_M, KEEP_RIGHT_HORIZON_S, KEEP_RIGHT_REAR_GAP_M,
             KEEP_RIGHT_REAR_TTC_S, rules.counts,
             self.rules.dt, self.rules.acc, self.events, self.steps_taken, *sim.scratch))
        self.tuner.tick(int(self.steps_taken.sum()))

    def _advance_per_step(self, stepped: np.ndarray) -> None:
        """The decision one simulator step per call, the rule terms and the recorder after each step."""
        sim, ep = self.sim, self.sim.episodes
        running = stepped
        env_steps = 0
        for k in range(self.config.decision_steps):
            if k:
                running = np.flatnonzero(ep.done == 0)
                if running.size == 0:
                    break
            steps = ep.step[running].copy() if self.recorder is not None else None
            sim.step(self.cmd_lane if k == 0 else self.keep, self.cmd_speed)
            env_steps += running.size
            self.rules.after_step(running)
            self.events[running] |= ep.events[running]
            if self.recorder is not None:
                self.recorder.after_step(sim, running, steps)
        self.tuner.tick(env_steps)

    def observe(self):
        self.obs = self.observer.observe()
        return self.obs

    def outcome(self, stepped: np.ndarray, terms: dict):
        """(reward (E,), terminated (E,), truncated (E,), terms dict of (E,)) of the decision just advanced;
        environments not in `stepped` get zeros and False."""
        sim, ep, w = self.sim, self.sim.episodes, self.config.rewards
        e = self.n_envs
        progress, reward = np.empty(e), np.empty(e)
        terminated, truncated = np.empty(e, bool), np.empty(e, bool)
        decision_outcome(sim.state.vehicle_f, ep.done, ep.done_reason, ep.collision_kind,
                         np.asarray(stepped, np.int64), self.travelled0, terms["speed_error_m"],
                         terms["keep_right_s"], terms["right_passes"], terms["lane_changes"], float(w.progress),
                         float(w.speed_error), float(w.keep_right), float(w.right_pass), float(w.lane_change),
                         float(w.collision_ego_fault), float(w.collision_not_ego_fault), progress, reward,
                         terminated, truncated)
        terms = dict(progress_m=progress, **terms)
        if self.recorder is not None:
            self._end_recordings(np.flatnonzero(terminated | truncated))
        return reward, terminated, truncated, terms

    def build(self, started, stepped) -> dict:
        return self.builder.build(self.obs, self.cmd_speed, np.asarray(started, np.int64),
                                  np.asarray(stepped, np.int64))

    def infos(self, terms: dict | None = None) -> dict:
        """Per-environment info arrays (E,)."""
        ep = self.sim.episodes
        out = {"episode_id": ep.episode.copy(), "sim_step": ep.step.copy(), "done_reason": ep.done_reason.copy(),
               "collision_kind": ep.collision_kind.copy(), "events": self.events.copy(),
               "ego_fault": (ep.done_reason == DONE_COLLISION) & _ego_fault(ep.collision_kind)}
        if terms is not None:
            out.update(terms)
        return out

