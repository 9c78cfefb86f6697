"""Running the evaluation protocol: every policy on the same episodes of every density."""
from __future__ import annotations

import time

from hwysim.evaluation import MetricsSink, format_table, summarise
from hwysim.observe import Observer
from hwysim.params import SimParams
from hwysim.rollout import EpisodeSpec, Sink, run_episodes
from hwysim.sim import DEFAULT_BEHAVIOUR_MIX, BatchSim

POLICY_EXPERT = "expert"
RRD_LOG_EVERY = 5  # top-down scene at 10 Hz in recordings (time series every step), as `hwysim record`


def evaluation_specs(densities, episodes: int) -> list[EpisodeSpec]:
    """Episode e of density d has id 1000 * density_index + e: the same for every policy."""
    return [EpisodeSpec(episode=1000 * k + e, density=float(d), behaviour_mix=DEFAULT_BEHAVIOUR_MIX)
            for k, d in enumerate(densities) for e in range(episodes)]


def make_policy(name: str, sim, decision_period: float, device: str):
    """(policy, label): the expert, or a model loaded from a checkpoint file."""
    if name == POLICY_EXPERT:
        from expert.rule_based import ExpertPolicy

        return ExpertPolicy(sim), POLICY_EXPERT
    from planner.policy import ModelPolicy  # torch only when a model is evaluated

    policy = ModelPolicy.from_checkpoint(name, sim, decision_period=decision_period, device=device)
    return policy, policy.label


def _file_label(label: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in label).strip("_")


class _Progress(Sink):
    def __init__(self, bar):
        self.bar = bar

    def episode_ended(self, sim, env, spec) -> None:
        self.bar.update(1)


def evaluate_policies(track, policies: list[str], densities, episodes: int, seed: int, max_steps: int,
                      n_envs: int, decision_period: float = 0.1, device: str = "cpu", rrd_dir=None,
                      rrd_episodes: int = 0, progress: bool = True) -> dict:
    specs = evaluation_specs(densities, episodes)
    params = SimParams(max_steps=max_steps)
    rows: list[dict] = []
    timings = {}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(specs) * len(policies), unit="episode", desc="eval", dynamic_ncols=True)
    for name in policies:
        sim = BatchSim(track, min(n_envs, len(specs)), max_density_per_km=max(max(densities), 1.0), params=params)
        policy, label = make_policy(name, sim, decision_period, device)
        metrics = MetricsSink(sim, label)
        sinks: list[Sink] = [metrics]
        recorder = None
        if rrd_dir is not None and rrd_episodes > 0:
            from viz.recording import PredictionFeed, RerunSink

            recorded = [s.episode for k in range(len(densities))
                        for s in specs[k * episodes:k * episodes + rrd_episodes]]
            recorder = RerunSink(rrd_dir / _file_label(label), log_every=RRD_LOG_EVERY, max_episodes=None,
                                 episodes=recorded, meta={"policy": label, "seed": seed, "track": track.name})
            if hasattr(policy, "last_future_xy"):
                sinks.append(PredictionFeed(policy, recorder))
            sinks.append(recorder)
        if bar is not None:
            sinks.append(_Progress(bar))
        t0 = time.perf_counter()
        run_episodes(sim, Observer(sim), policy, specs, seed, sinks)
        if recorder is not None:
            recorder.close()  # waits for the files still being written
        timings[label] = time.perf_counter() - t0
        rows += metrics.episodes
    if bar is not None:
        bar.close()
    summary = summarise(rows)
    config = {"track": track.name, "densities": list(densities), "episodes_per_density": episodes, "seed": seed,
              "max_steps": max_steps, "policies": policies, "decision_period_s": decision_period}
    return {"table": format_table(summary),
            "json": {"config": config, "summary": summary, "episodes": rows, "seconds": timings}}
