"""Closed-loop quality of the expert, through the one rollout loop (hwysim.rollout) and the evaluation metrics.

The expert drives the evaluation protocol's episodes (hwysim.eval_protocol.evaluation_specs: one lap or the step
budget) at each density; every figure is a per-episode mean of hwysim.eval_metrics.MetricsSink's figures:
  right passes      vehicles passed on the right above the congestion speed (per density: target <= 0.05)
  keep-right        share of time in the rightmost lane, and the keep-right violation share
  collisions        all, and the ego's fault (target 0)
  overtakes         left overtakes (hwysim.rules) per episode
"""
from __future__ import annotations

import numpy as np

from expert.rule_based import ExpertPolicy
from hwysim.eval_protocol import evaluation_specs
from hwysim.eval_metrics import MetricsSink
from hwysim.observe import Observer
from hwysim.params import SimParams
from hwysim.rollout import run_episodes
from hwysim.sim import BatchSim

QUALITY_DENSITIES = (5.0, 15.0, 25.0)  # [veh/km]


def expert_quality_rows(track, densities=QUALITY_DENSITIES, episodes: int = 30, n_envs: int = 50, seed: int = 0,
                        max_steps: int = 20_000) -> list[dict]:
    """MetricsSink's per-episode rows of the expert on `track`, `episodes` per density."""
    specs = evaluation_specs(densities, episodes)
    sim = BatchSim(track, min(n_envs, len(specs)), max_density_per_km=max(max(densities), 1.0),
                   params=SimParams(max_steps=max_steps))
    metrics = MetricsSink(sim, "expert")
    run_episodes(sim, Observer(sim), ExpertPolicy(sim), specs, seed, [metrics])
    return metrics.episodes


def expert_quality(track, densities=QUALITY_DENSITIES, episodes: int = 30, n_envs: int = 50, seed: int = 0,
                   max_steps: int = 20_000) -> dict:
    """Bench keys `expert_*` (module docstring); per-density right passes as expert_right_passes_per_episode_<D>."""
    rows = expert_quality_rows(track, densities, episodes, n_envs, seed, max_steps)
    return quality_figures(rows, densities, track.name)


def quality_figures(rows: list[dict], densities, track_name: str) -> dict:
    """The `expert_*` figures of MetricsSink rows (each row's "density" one of `densities`)."""

    def mean(key, subset=None):
        return float(np.mean([float(r[key]) for r in (rows if subset is None else subset)]))

    out = {"expert_episodes": len(rows), "expert_quality_densities": [float(d) for d in densities],
           "expert_quality_track": track_name}
    per_density = []
    for d in densities:
        subset = [r for r in rows if r["density"] == float(d)]
        value = mean("right_passes", subset)
        out[f"expert_right_passes_per_episode_{d:g}vpkm"] = value
        per_density.append(value)
    out["expert_right_passes_per_episode"] = max(per_density)  # the worst density (target <= 0.05 at each)
    out["expert_ego_fault_collisions_per_episode"] = mean("ego_fault")
    out["expert_collisions_per_episode"] = mean("collision")
    out["expert_overtakes_per_episode"] = mean("left_overtakes")
    out["expert_rightmost_lane_share"] = mean("rightmost_lane_share")
    out["expert_keep_right_violation_share"] = mean("keep_right_violation_share")
    out["expert_mean_abs_speed_diff_mps"] = mean("speed_diff_mps")
    return out
