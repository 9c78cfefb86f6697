"""The one rollout loop: collect, eval and record all run here, with a policy and sinks plugged in.

    obs = observer.observe()                      # ego tuple + object list of every environment
    cmd_lane, cmd_speed = policy.act(obs)         # ExpertPolicy (expert/) or ModelPolicy (planner/)
    sink.before_step(sim, obs, cmd_lane, cmd_speed, running, steps)
    sim.step(cmd_lane, cmd_speed)
    sink.after_step(sim, running, steps)          # events of the step just taken
    sink.episode_ended(sim, env, spec)            # for every environment whose episode ended

An environment whose episode ends starts the next queued episode; when the queue is empty it idles (the
kernel skips finished environments). This module never imports expert, planner or viz.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from hwysim.cpu import numba_thread_tuner
from hwysim.observe import Observer, Observation
from hwysim.sim import BatchSim


@dataclass(frozen=True)
class EpisodeSpec:
    """One episode to run: its id (with the seed, it fixes every random draw), traffic, and a caller's tag."""

    episode: int
    density: float  # [veh/km]
    behaviour_mix: tuple[float, float, float]  # slow, normal, fast shares
    tag: Any = None


class Policy(Protocol):
    def reset(self, env_ids: np.ndarray) -> None: ...

    def act(self, obs: Observation) -> tuple[np.ndarray, np.ndarray]: ...  # (E,) CMD_*, (E,) [m/s]


class Sink:
    """Receives every step and episode of a rollout; override what you need."""

    def episode_started(self, sim: BatchSim, env: int, spec: EpisodeSpec) -> None:
        pass

    def before_step(self, sim: BatchSim, obs: Observation, cmd_lane: np.ndarray, cmd_speed: np.ndarray,
                    running: np.ndarray, steps: np.ndarray) -> None:
        pass

    def after_step(self, sim: BatchSim, running: np.ndarray, steps: np.ndarray) -> None:
        pass

    def episode_ended(self, sim: BatchSim, env: int, spec: EpisodeSpec) -> None:
        pass


def run_episodes(sim: BatchSim, observer: Observer, policy: Policy, specs: list[EpisodeSpec], seed: int,
                 sinks: list[Sink]) -> None:
    """Run every episode of `specs` on the environments of `sim` (in order, as environments free up)."""
    env_spec: list[EpisodeSpec | None] = [None] * sim.n_envs
    queue = list(specs)
    queue.reverse()  # pop() from the end takes them in order

    def start(envs) -> None:
        for e in envs:
            env_spec[e] = queue.pop() if queue else None
        started = [e for e in envs if env_spec[e] is not None]
        if not started:
            return
        ids = np.array(started, dtype=np.int64)
        chosen = [env_spec[e] for e in started]
        sim.reset([s.episode for s in chosen], [s.density for s in chosen], seed=seed, env_ids=ids,
                  behaviour_mix=np.array([s.behaviour_mix for s in chosen]))
        policy.reset(ids)
        for e, spec in zip(started, chosen):
            for sink in sinks:
                sink.episode_started(sim, e, spec)

    start(range(sim.n_envs))
    tuner = numba_thread_tuner()  # numba's thread count, chosen by measured speed (hwysim/cpu.py)
    try:
        while any(spec is not None for spec in env_spec):
            running = np.flatnonzero(sim.episodes.done == 0)
            steps = sim.episodes.step[running].copy()
            obs = observer.observe()
            cmd_lane, cmd_speed = policy.act(obs)
            for sink in sinks:
                sink.before_step(sim, obs, cmd_lane, cmd_speed, running, steps)
            sim.step(cmd_lane, cmd_speed)
            for sink in sinks:
                sink.after_step(sim, running, steps)
            ended = [int(e) for e in running[sim.episodes.done[running] != 0]]
            for e in ended:
                for sink in sinks:
                    sink.episode_ended(sim, e, env_spec[e])
            if ended:
                start(ended)
            tuner.tick(running.size)
    finally:  # numba's thread count back as found, even if a policy or sink raised
        tuner.close()
