"""`measure_rrd_logging_overhead`: the share of a recorded rollout's time that the recording costs.

The same expert rollout (same track, seed, episodes, environments) runs with and without a RerunSink; both
are timed end to end, the recorded one including `sink.close()` (every .rrd written). After one warm-up of
each, the runs come in back-to-back pairs (with, without), so that a pair sees one machine state (a shared
machine's speed drifts over minutes); the figure is the median over the pairs of

    fraction_i = (t_with_i - t_without_i) / t_with_i

i.e. the part of the recorded run's wall time spent recording (0.10 = a tenth). The default case is the
documented `hwysim record` example: 2 episodes of 3000 steps at 15 veh/km on `eval`, 2 environments, every
episode recorded, the top-down scene every 5 steps (10 Hz; time series and events every step, lane-ID images
at 5 Hz). The policy is the expert unless `make_policy` gives another.

`hwysim bench` reports two cases: rrd_logging_overhead_fraction with the small planner deciding every 0.1 s
(what `hwysim eval --rrd` and `hwysim record --checkpoint` record), and rrd_logging_overhead_fraction_expert
with the expert, the cheapest policy (~17 us per environment-step), so the worst case: recording costs about
5-9 us per environment-step plus ~15 ms per file whatever the policy.
"""
from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time

from expert.rule_based import ExpertPolicy
from hwysim.observe import Observer
from hwysim.params import SimParams
from hwysim.rollout import EpisodeSpec, run_episodes
from hwysim.sim import DEFAULT_BEHAVIOUR_MIX, BatchSim
from hwysim.track import load_track
from viz.recording import RerunSink


def _rollout(track, n_envs: int, episodes: int, steps: int, density: float, seed: int, sink, make_policy) -> float:
    sim = BatchSim(track, n_envs, max_density_per_km=max(density, 1.0), params=SimParams(max_steps=steps))
    specs = [EpisodeSpec(episode=e, density=density, behaviour_mix=DEFAULT_BEHAVIOUR_MIX) for e in range(episodes)]
    t0 = time.perf_counter()
    run_episodes(sim, Observer(sim), make_policy(sim), specs, seed, [sink] if sink is not None else [])
    if sink is not None:
        sink.close()
    return time.perf_counter() - t0


def measure_rrd_logging_overhead(track_name: str = "eval", episodes: int = 2, steps: int = 3000,
                                 density: float = 15.0, n_envs: int | None = None, log_every: int = 5,
                                 repeats: int = 5, seed: int = 0, make_policy=None,
                                 details: dict | None = None) -> float:
    """Fraction of the recorded rollout's wall time spent recording (see the module docstring).

    make_policy: sim -> policy (default: the expert). details: an optional dict that receives the medians
    (seconds) and the per-run times.
    """
    if make_policy is None:
        make_policy = ExpertPolicy

    track = load_track(track_name)
    n_envs = n_envs or min(episodes, 8)
    with_sink, without = [], []
    with tempfile.TemporaryDirectory(prefix="hwysim-bench-rrd-") as tmp:
        def recorded() -> float:
            return _rollout(track, n_envs, episodes, steps, density, seed,
                            RerunSink(tmp, log_every=log_every, max_episodes=episodes), make_policy)

        def plain() -> float:
            return _rollout(track, n_envs, episodes, steps, density, seed, None, make_policy)

        plain()
        recorded()  # warm-up: numba compiles / loads, rerun and pyarrow import
        for _ in range(repeats):
            with_sink.append(recorded())
            without.append(plain())
    fractions = [(w - b) / w for w, b in zip(with_sink, without)]
    if details is not None:
        details.update(with_s=statistics.median(with_sink), without_s=statistics.median(without),
                       with_runs=with_sink, without_runs=without, pair_fractions=fractions,
                       env_steps=episodes * steps, log_every=log_every, n_envs=n_envs)
    return max(0.0, statistics.median(fractions))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m hwysim.benchmarks.viz",
                                     description="rrd logging overhead of `hwysim record`")
    parser.add_argument("--log-every", type=int, default=5)
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--envs", type=int, default=None)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    info: dict = {}
    fraction = measure_rrd_logging_overhead(episodes=args.episodes, steps=args.steps, n_envs=args.envs,
                                            log_every=args.log_every, repeats=args.repeats, details=info)
    print(json.dumps({"rrd_logging_overhead_fraction": round(fraction, 4),
                      "pair_fractions": [round(f, 3) for f in info["pair_fractions"]],
                      **{k: (round(v, 4) if isinstance(v, float) else v) for k, v in info.items()
                         if not k.endswith("_runs") and k != "pair_fractions"}}))
