"""`hwysim bench`: the simulator's speed, compile times and traffic health, as one JSON object.

Figures (medians over repeats after warm-up, so that a shared, noisy machine moves them less):
  sim_vehicle_updates_per_s   vehicles advanced per second, 256 envs x ~100 vehicles, 3 lanes, lane changes on,
                              20 ms steps, 10 steps per `BatchSim.step` call (n_substeps=10, the ego command held)
  sim_env_steps_per_s         environment-steps per second in the same run
  sim_vehicle_updates_per_s_one_step_calls   the same with one call per step, as a policy loop steps it
                              (slower mainly because each environment's ~20 KB of state leaves L1 between calls)
  compile_cold_s              fresh process, empty numba cache: import + first reset/step/poses
  compile_cached_s            fresh process, warm numba cache: the same
  traffic_collisions_per_1e6_vehicle_steps   traffic-with-traffic collisions at 35 veh/km, cut-ins, risky
                              cut-ins, competition and incidents on (all default params; the ego keeps its lane)
  traffic_right_pass_share_above_60kmh   share of traffic-on-traffic passes of vehicles faster than 60 km/h that
                              happen on the right (hwysim.traffic_stats.count_passes), 25 veh/km, after 20 s
  non_ego_fault_collision_episode_share   share of full expert episodes (one lap) at 25 and 35 veh/km that end
                              in a collision that is not the ego's fault (cut_in, rear_ended)
  congested_episode_share_top_density   share of those episodes at 35 veh/km with the ego below 20 km/h for
                              at least 10 s in a row
  collect_samples_per_s       `hwysim collect` end to end (expert, records, processing, shards), after compile
  dataset_bytes_per_sample    bytes on disk per processed sample
  raster_images_per_s_per_core   lane-ID images rendered per second on one thread (hwysim/benchmarks/raster.py)
  expert_*                    the expert's closed-loop quality on the bench track at 5 / 15 / 25 veh/km, evaluation
                              episodes (one lap; --quick: 3000 steps), through the rollout loop and the evaluation
                              metrics (expert.quality): right passes per episode per density
                              (expert_right_passes_per_episode_<D>vpkm, their maximum as
                              expert_right_passes_per_episode), keep-right share and violation share,
                              (ego-fault) collisions, overtakes, speed difference
  loader_samples_per_s_per_worker   planner batches (6-frame history + 6 rendered images per sample), one worker
  train_samples_per_s_small_cpu   optimiser steps (forward + backward + Adam) of small swap_aux, batch 256 (the
                              training default), on this CPU, batches prepared beforehand (target >= 5,000 on
                              AVX-512/AMX, >= 2,000 on AVX2)
  train_samples_per_s_paper_cpu   the same for the paper preset (ResNet-18), batch 256 too (target >= 150)
  train_samples_per_s_small_cpu_bf16 / train_samples_per_s_paper_cpu_bf16   the same two with
                              `hwysim train --precision bf16` (bf16 autocast, fp32 attention and loss; planner/
                              precision.py); left out, with a note on stderr, on a CPU without native bf16
  train_step_ms_<part>_small_cpu   one training step of small swap_aux, batch 256, fp32, split into its parts
                              (hwysim/benchmarks/train_breakdown.py: loader_render, loader_image_lut, loader_rest,
                              to_tensors, forward_image_encoder, forward_torso, forward_heads, losses, backward_heads,
                              backward_torso, backward_image_encoder, optimizer), median ms per part over the steps;
                              train_step_ms_total_small_cpu the median step (loader included, as --workers 0)
  eval_decision_ms_<part>_small   the same for one decision step of 150 environments (store, inputs, render,
                              forward, decision; eval_decision_ms_total_small the median act() call)
  eval_policy_decisions_per_s_small  small swap_aux decisions (history, 6 images, forward) per second, batched
                              over 150 environments deciding every step, as `hwysim eval` batches its default
                              protocol (target >= 5,000); `_50_envs`: the same over 50 (eval's batch before)
  eval_episodes_per_min_expert       full expert episodes on the eval track at 15 veh/km per minute
  rrd_logging_overhead_fraction      share of rollout time spent recording .rrd files (benchmarks/viz.py), small planner
                                     deciding every 0.1 s (`hwysim eval --rrd`, `hwysim record --checkpoint`)
  rrd_logging_overhead_fraction_expert   the same with the expert, the cheapest policy: the worst case
  gym_vector_env_steps_per_s / gym_vector_vehicle_updates_per_s / gym_single_env_steps_per_s
                              the Gymnasium environments (hwysim/benchmarks/gym.py; only with the `gym` extra)
  sim_ns_per_vehicle_* / gym_overhead_ns_per_env_*   where a step's time goes, stage by stage, and the vector
                              env's own work per decision, part by part (hwysim/benchmarks/kernels.py)
  *_contended, *_contended_fraction, collect_two_shards_*   beside a busy process / two shards (contended.py)
  host_*, host_*_planner, host_*_end   the machine's own speed on fixed workloads (hwysim/benchmarks/host.py) at
                              the start, just before the planner's keys and at the end: the host's phase, so that
                              two runs' figures can be compared
  host_cpu_*, *_version        what the run ran on: the CPU's model name and vector instruction set, native bf16,
                              the CPUs this process may use, and the torch, numba and numpy versions (host.py)
"""
from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numba
import numpy as np

from expert.quality import expert_quality
from expert.rule_based import ExpertPolicy
from hwysim.benchmarks.contended import measure_contended
from hwysim.benchmarks.host import machine_info, measure_host
from hwysim.benchmarks.kernels import benchmark_sim
from hwysim.benchmarks.raster import measure_raster_images_per_s
from hwysim.benchmarks.sim_rate import BENCH_ENVS, count_vehicle_steps, measure_step_rate
from hwysim.benchmarks.train_breakdown import breakdown_eval_decisions, breakdown_train_step
from hwysim.benchmarks.training import measure_loader_samples_per_s_per_worker, measure_train_samples_per_s
from hwysim.benchmarks.viz import measure_rrd_logging_overhead
from hwysim.benchmarks.workloads import collect_config, measure_collect, measure_eval_decisions_per_s, planner_fixture
from hwysim.observe import Observer
from hwysim.params import SimParams
from hwysim.rollout import EpisodeSpec, run_episodes
from hwysim.sim import DEFAULT_BEHAVIOUR_MIX, BatchSim
from hwysim.state import DONE_COLLISION, EGO_FAULT_KINDS
from hwysim.track import load_track
from hwysim.traffic_stats import CONGESTED_TIME, EpisodeStats, PassCounter
from planner.policy import ModelPolicy
from planner.precision import cpu_has_native_bf16

def measure_traffic_collisions(track_name: str = "train", n_envs: int = 32, steps: int = 3000,
                               density: float = 35.0, seed: int = 1) -> dict:
    """Traffic-with-traffic collisions per 1e6 vehicle-steps at `density` with the default cut-in share."""
    track = load_track(track_name)
    params = SimParams()
    sim = BatchSim(track, n_envs, max_density_per_km=density, params=params)
    sim.reset(np.arange(n_envs), np.full(n_envs, density), seed=seed)
    vehicle_steps = 0
    collisions = 0
    for _ in range(steps):
        before = sim.episodes.step.copy()
        sim.step()
        vehicle_steps += count_vehicle_steps(sim, before)
        finished = np.flatnonzero(sim.episodes.done)
        if finished.size:  # keep every environment running: fresh episodes where the ego's ended
            collisions += int(sim.episodes.traffic_collisions[finished].sum())
            sim.reset(sim.episodes.episode[finished] + n_envs, density, seed=seed, env_ids=finished)
    collisions += int(sim.episodes.traffic_collisions.sum())
    return {
        "traffic_collisions_per_1e6_vehicle_steps": collisions / vehicle_steps * 1e6,
        "traffic_collision_vehicle_steps": vehicle_steps,
        "cut_in_share": params.cut_in_share,
    }


def measure_right_pass_share(track_name: str = "train", n_envs: int = 32, steps: int = 3000, density: float = 25.0,
                             warmup_steps: int = 1000, seed: int = 2) -> dict:
    """traffic_right_pass_share_above_60kmh over `steps` steps after a warm-up (the spawn puts cars side by side
    at their desired speeds; the first seconds sort them out)."""
    sim = BatchSim(load_track(track_name), n_envs, max_density_per_km=density)
    sim.reset(np.arange(n_envs), density, seed=seed)
    keep = np.zeros(n_envs, np.int64)
    sim.step(keep, n_substeps=warmup_steps)
    counter = PassCounter(sim)
    for _ in range(steps):
        counter.before_step()
        sim.step(keep)
        counter.after_step()
    totals = counter.totals.sum(axis=0)
    return {"traffic_right_pass_share_above_60kmh": counter.right_share_above(),
            "traffic_passes_above_60kmh": int(totals[0] + totals[1]),
            "traffic_right_pass_share_all_speeds": float(totals[3] / max(totals[2] + totals[3], 1))}


def measure_risk_and_congestion(track_name: str = "train", n_episodes: int = 150, densities=(25.0, 35.0),
                                n_envs: int = 50, seed: int = 0) -> dict:
    """Full expert episodes (rollout loop, expert.rule_based) at each density: collisions not the ego's fault,
    congestion of the ego, Travel Assist interruptions."""
    specs = [EpisodeSpec(episode=e, density=d, behaviour_mix=DEFAULT_BEHAVIOUR_MIX)
             for d in densities for e in range(n_episodes)]
    sim = BatchSim(load_track(track_name), min(n_envs, len(specs)), max_density_per_km=max(densities))
    stats = EpisodeStats(sim)
    run_episodes(sim, Observer(sim), ExpertPolicy(sim), specs, seed, [stats])
    rows = stats.rows
    non_ego = [r["done_reason"] == DONE_COLLISION and r["collision_kind"] not in EGO_FAULT_KINDS for r in rows]
    top = [r for r in rows if r["density"] == max(densities)]
    results = {
        "non_ego_fault_collision_episode_share": float(np.mean(non_ego)),
        "congested_episode_share_top_density": float(np.mean([r["longest_slow_s"] >= CONGESTED_TIME for r in top])),
        "risk_episodes": len(rows),
        "ta_interrupted_per_episode": float(np.mean([r["interrupted"] for r in rows])),
        "ta_failed_per_episode": float(np.mean([r["failed"] for r in rows])),
        "risk_traffic_collisions": int(sum(r["traffic_collisions"] for r in rows)),
        "risk_ego_fault_collision_episode_share": float(np.mean(
            [r["done_reason"] == DONE_COLLISION and r["collision_kind"] in EGO_FAULT_KINDS for r in rows])),
        "risk_ego_min_speed_kmh": float(min(r["min_speed"] for r in rows) * 3.6),
    }
    for d in densities:
        here = [x for x, r in zip(non_ego, rows) if r["density"] == d]
        results[f"non_ego_fault_collision_episode_share_{d:g}"] = float(np.mean(here))
    return results


_COMPILE_PROBE = """
import time
t0 = time.perf_counter()
import numpy as np
from hwysim.sim import BatchSim
from hwysim.track import load_track
sim = BatchSim(load_track("train"), 2)
sim.reset(np.arange(2), np.full(2, 20.0), seed=0)
sim.step()
sim.world_poses()
print(time.perf_counter() - t0)
"""


def _probe_seconds(cache_dir: str) -> float:
    env = {**os.environ, "NUMBA_CACHE_DIR": cache_dir}
    out = subprocess.run([sys.executable, "-c", _COMPILE_PROBE], env=env, check=True, capture_output=True,
                         text=True)
    return float(out.stdout.strip().splitlines()[-1])


def measure_compile_times(cached_repeats: int = 3) -> dict:
    """Cold (empty numba cache) and cached start of every simulator kernel, in fresh processes (the cached one
    the median of `cached_repeats`)."""
    with tempfile.TemporaryDirectory(prefix="hwysim-numba-cache-") as cache_dir:
        cold = _probe_seconds(cache_dir)
        cached = statistics.median(_probe_seconds(cache_dir) for _ in range(cached_repeats))
    return {"compile_cold_s": cold, "compile_cached_s": cached}


def measure_planner(quick: bool) -> dict:
    """Loader, training and decision throughput of the planner on a small temporary dataset (needs torch)."""
    results = {}
    with tempfile.TemporaryDirectory(prefix="hwysim-bench-planner-") as tmp:
        data = Path(tmp) / "data"
        normaliser, model = planner_fixture(data)
        results["loader_samples_per_s_per_worker"] = measure_loader_samples_per_s_per_worker(
            data, batch_size=256, batches=3 if quick else 10)
        # warm-up: oneDNN builds its kernels for each new shape and precision in the first steps (with one
        # warm-up step the paper preset's bf16 figure read 96 samples/s, against 135-144 from the third step on)
        warmup = 1 if quick else 3
        paper_batch = 64 if quick else 256  # --quick: a ResNet-18 step of 256 samples alone takes ~10 s on 2 cores
        results["train_samples_per_s_small_cpu"] = measure_train_samples_per_s(
            data, "small", batch_size=256, steps=3 if quick else 6, warmup=warmup)
        results["train_samples_per_s_paper_cpu"] = measure_train_samples_per_s(
            data, "paper", batch_size=paper_batch, steps=1 if quick else 4, warmup=warmup)
        step = breakdown_train_step(data, "small", "swap_aux", batch_size=256, steps=3 if quick else 6, warmup=warmup)
        results.update({f"train_step_ms_{key}_small_cpu": 1e3 * value for key, value in step["parts_s"].items()})
        results["train_step_ms_total_small_cpu"] = 1e3 * step["step_s"]
        if cpu_has_native_bf16():
            results["train_samples_per_s_small_cpu_bf16"] = measure_train_samples_per_s(
                data, "small", batch_size=256, steps=3 if quick else 6, warmup=warmup, precision="bf16")
            results["train_samples_per_s_paper_cpu_bf16"] = measure_train_samples_per_s(
                data, "paper", batch_size=paper_batch, steps=1 if quick else 4, warmup=warmup, precision="bf16")
        else:
            print("bench: this CPU has no native bf16 (AVX512-BF16/AMX): no train_*_cpu_bf16 keys", file=sys.stderr)
    results["eval_policy_decisions_per_s_small"] = measure_eval_decisions_per_s(model, normaliser,
                                                                                 steps=12 if quick else 40)
    decision = breakdown_eval_decisions(model, normaliser, steps=12 if quick else 40)
    results.update({f"eval_decision_ms_{key}_small": 1e3 * value for key, value in decision["parts_s"].items()})
    results["eval_decision_ms_total_small"] = 1e3 * decision["act_s"]
    results["eval_policy_decisions_per_s_small_50_envs"] = measure_eval_decisions_per_s(
        model, normaliser, steps=12 if quick else 40, n_envs=50)
    results["rrd_logging_overhead_fraction"] = _rrd_overhead(
        repeats=1 if quick else 5, steps=300 if quick else 3000,
        make_policy=lambda s: ModelPolicy(model, normaliser, s, decision_period=0.1))
    return results


def measure_expert_episodes_per_min(n_episodes: int = 50, density: float = 15.0) -> dict:
    """Full expert episodes (one lap or 20,000 steps) on the eval track per minute, after compile."""
    track = load_track("eval")
    specs = [EpisodeSpec(episode=e, density=density, behaviour_mix=DEFAULT_BEHAVIOUR_MIX) for e in range(n_episodes)]
    sim = BatchSim(track, n_episodes, max_density_per_km=density)
    t0 = time.perf_counter()
    run_episodes(sim, Observer(sim), ExpertPolicy(sim), specs, 0, [])
    return {"eval_episodes_per_min_expert": n_episodes / (time.perf_counter() - t0) * 60.0}


def run_benchmarks(quick: bool = False, track_name: str = "train") -> dict:
    results = {"quick": quick, "threads": int(numba.config.NUMBA_NUM_THREADS), "track": track_name,
               "envs": BENCH_ENVS}
    results.update(machine_info())  # what the figures ran on: the CPU's kind changes what they mean
    results.update(measure_host())
    results.update(measure_compile_times(cached_repeats=1 if quick else 3))
    steps, repeats = (100, 3) if quick else (300, 7)
    fused = measure_step_rate(track_name, steps=steps, repeats=repeats, steps_per_call=10)
    single = measure_step_rate(track_name, steps=steps, repeats=repeats, steps_per_call=1)
    results["sim_vehicle_updates_per_s"] = fused["updates_per_s"]
    results["sim_env_steps_per_s"] = fused["env_steps_per_s"]
    results["sim_vehicle_updates_per_s_one_step_calls"] = single["updates_per_s"]
    results["vehicles_per_env"] = fused["vehicles_per_env"]
    results.update(benchmark_sim(rounds=30 if quick else 150, track_name=track_name))
    if quick:
        results.update(measure_traffic_collisions(track_name, n_envs=16, steps=1000))
        results.update(measure_right_pass_share(track_name, n_envs=16, steps=1500))
        results.update(measure_risk_and_congestion(track_name, n_episodes=8, n_envs=16))
        results.update(measure_collect(track_name, **collect_config(quick)))
        results["raster_images_per_s_per_core"] = measure_raster_images_per_s(n_images=1024, repeats=3)
        results.update(expert_quality(load_track(track_name), episodes=4, n_envs=12, max_steps=3000))
        results.update(measure_expert_episodes_per_min(n_episodes=10))
        results.update(measure_host("_planner"))
        results.update(measure_planner(quick=True))
        results["rrd_logging_overhead_fraction_expert"] = _rrd_overhead(repeats=1, steps=1000)
    else:
        results.update(measure_traffic_collisions(track_name, n_envs=64, steps=5000))
        results.update(measure_right_pass_share(track_name))
        results.update(measure_risk_and_congestion(track_name))
        results.update(measure_collect(track_name, **collect_config(quick)))
        results["raster_images_per_s_per_core"] = measure_raster_images_per_s(n_images=4096, repeats=7)
        results.update(expert_quality(load_track(track_name), episodes=30, n_envs=45, max_steps=20_000))
        results.update(measure_expert_episodes_per_min(n_episodes=50))
        results.update(measure_host("_planner"))
        results.update(measure_planner(quick=False))
        results["rrd_logging_overhead_fraction_expert"] = _rrd_overhead(repeats=7)
    try:  # lazy: the Gymnasium environments need the optional `gym` extra; the bench runs without them
        from hwysim.benchmarks.gym import measure_gym
    except ImportError:
        measure_gym = None
    if measure_gym is not None:
        results.update(measure_gym(quick=quick, track_name=track_name))
        from hwysim.benchmarks.gym_overhead import benchmark_gym
        results.update(benchmark_gym(decisions=20 if quick else 60, repeats=3 if quick else 5, track_name=track_name))
    results.update(measure_contended(results, quick, track_name))  # it starts a busy process beside this one
    results.update(measure_host("_end"))  # after the busy process has stopped
    return results


def _rrd_overhead(repeats: int, steps: int = 3000, make_policy=None) -> float:
    return measure_rrd_logging_overhead(repeats=repeats, steps=steps, make_policy=make_policy)


def format_results(results: dict) -> str:
    return json.dumps(results, sort_keys=True)
