"""Running the evaluation protocol: every policy on the same episodes of every density."""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

from tqdm import tqdm

from expert.reference import ReferencePolicy
from expert.rule_based import ExpertPolicy
from hwysim.agreement import ExpertAgreementSink, agreement_summary
from hwysim.atomic import remove_stale_temporaries, write_text_atomic
from hwysim.eval_defaults import split_checkpoint_value
from hwysim.errors import ConfigError
from hwysim.eval_metrics import MetricsSink, format_table, summarise
from hwysim.observe import Observer
from hwysim.params import SimParams
from hwysim.rollout import EpisodeSpec, Sink, run_episodes
from hwysim.sim import DEFAULT_BEHAVIOUR_MIX, BatchSim

POLICY_EXPERT = "expert"
BUILTIN_POLICIES = ("expert", "keep-lane", "mobil", "left-camper")  # expert.rule_based, expert.reference
EPISODES_PER_DENSITY_MAX = 1_000_000  # episode ids of one density are density_id + 0 .. this - 1
RRD_LOG_EVERY = 5  # top-down scene at 10 Hz in recordings (time series every step), as `hwysim record`


def evaluation_episode_id(density: float, k: int) -> int:
    """Id of the k-th evaluation episode at `density` [veh/km]: round(100 density) x 1,000,000 + k.

    It depends on the density's value only (to 0.01 veh/km), never on the other densities of the run, so
    `hwysim eval --densities 15` drives the same episodes as the 15 veh/km of `--densities 5,15,25`, and
    `hwysim record --density 15 --episode ID` replays one of them.
    """
    if not 0 <= k < EPISODES_PER_DENSITY_MAX:
        raise ConfigError(f"at most {EPISODES_PER_DENSITY_MAX} evaluation episodes per density, got index {k}")
    return int(round(100.0 * float(density))) * EPISODES_PER_DENSITY_MAX + int(k)


def evaluation_specs(densities, episodes: int) -> list[EpisodeSpec]:
    """Episodes 0 .. episodes - 1 of every density (ids from evaluation_episode_id): the same for every policy."""
    return [EpisodeSpec(episode=evaluation_episode_id(d, e), density=float(d), behaviour_mix=DEFAULT_BEHAVIOUR_MIX)
            for d in densities for e in range(episodes)]


def parse_policy_names(values: list[str]) -> list[str]:
    """Built-in policy names from repeatable, comma-separated --policy values, in order, without repeats."""
    names: list[str] = []
    for value in values:
        for name in value.split(","):
            name = name.strip()
            if not name:
                continue
            if name not in BUILTIN_POLICIES:
                raise ConfigError(f"--policy {name!r} is not a built-in policy; choose from "
                                  f"{', '.join(BUILTIN_POLICIES)}")
            if name not in names:
                names.append(name)
    return names


def policy_rows(policies: list[str]) -> list[tuple[str, str]]:
    """(row label, source) of every policy: a built-in name labels itself; a checkpoint (PATH or NAME=PATH) is
    labelled NAME, or checkpoint_label. Every row of the table is one policy: two policies with one label would
    pool their episodes into one row, so that is refused with a ConfigError naming both."""
    rows: list[tuple[str, str]] = []
    for value in policies:
        if value in BUILTIN_POLICIES:
            rows.append((value, value))
            continue
        name, path = split_checkpoint_value(value)
        if name is None:
            from planner.checkpoint import checkpoint_label, load_checkpoint  # torch only when a model is evaluated

            name = checkpoint_label(path, load_checkpoint(path)["model_config"].get("variant", "model"))
        rows.append((name, path))
    seen: dict[str, str] = {}
    for label, source in rows:
        if label in seen:
            raise ConfigError(f"two policies have the row label {label!r} ({seen[label]} and {source}); name "
                              f"them apart with --checkpoint NAME=PATH")
        seen[label] = source
    return rows


def make_policy(name: str, sim, decision_period: float, device: str, decision=None, label: str | None = None):
    """(policy, label): a built-in policy (BUILTIN_POLICIES), or a model loaded from a checkpoint file (labelled
    `label`, default planner.checkpoint.checkpoint_label; with the decision layer's
    planner.decision.DecisionSettings, None: the plain argmax)."""
    if name == POLICY_EXPERT:
        return ExpertPolicy(sim), POLICY_EXPERT
    if name in BUILTIN_POLICIES:
        return ReferencePolicy(sim, name), name
    from planner.policy import ModelPolicy  # torch only when a model is evaluated

    policy = ModelPolicy.from_checkpoint(name, sim, decision_period=decision_period, device=device,
                                         decision=decision, label=label)
    return policy, policy.label


def _decision_dict(decision) -> dict:
    """The decision layer's settings as stored in results.json (the defaults when none was given)."""
    if decision is None:
        from planner.decision import DecisionSettings

        decision = DecisionSettings()
    return decision.to_dict()


def _file_label(label: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in label).strip("_")


class _Progress(Sink):
    def __init__(self, bar):
        self.bar = bar

    def episode_ended(self, sim, env, spec) -> None:
        self.bar.update(1)


def evaluate_policies(track, policies: list[str], densities, episodes: int, seed: int, max_steps: int,
                      n_envs: int, decision_period: float = 0.1, device: str = "cpu", rrd_dir=None,
                      rrd_episodes: int = 0, progress: bool = True, decision=None) -> dict:
    """Every policy (a built-in name, a checkpoint PATH or NAME=PATH) on the same episodes: one table row per
    policy and density, each row labelled as policy_rows says (never two policies in one row); decision: the
    models' planner.decision.DecisionSettings (None: the plain argmax), stored in the config."""
    rows_of = policy_rows(policies)
    specs = evaluation_specs(densities, episodes)
    params = SimParams(max_steps=max_steps)
    rows: list[dict] = []
    timings = {}
    bar = None
    if progress:
        bar = tqdm(total=len(specs) * len(policies), unit="episode", desc="eval", dynamic_ncols=True)
    for label, source in rows_of:
        sim = BatchSim(track, min(n_envs, len(specs)), max_density_per_km=max(max(densities), 1.0), params=params)
        policy, label = make_policy(source, sim, decision_period, device, decision, label)
        metrics = MetricsSink(sim, label)
        sinks: list[Sink] = [metrics]
        agreement = None if source in BUILTIN_POLICIES else ExpertAgreementSink(sim)  # a model's calls vs the expert's
        if agreement is not None:
            sinks.append(agreement)
        recorder = None
        if rrd_dir is not None and rrd_episodes > 0:
            from viz.recording import PredictionFeed, RerunSink  # lazy: rerun (the viz extra) only with --rrd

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
        if agreement is not None:
            for row in metrics.episodes:
                row.update(agreement.rows[row["episode"]])
        rows += metrics.episodes
    if bar is not None:
        bar.close()
    summary = summarise(rows)
    config = {"track": track.name, "densities": list(densities), "episodes_per_density": episodes, "seed": seed,
              "max_steps": max_steps, "policies": [source for _, source in rows_of],
              "labels": [label for label, _ in rows_of], "decision_period_s": decision_period,
              "decision": _decision_dict(decision),
              "episode_ids": {f"{d:g}": [s.episode for s in specs if s.density == float(d)] for d in densities},
              "replay": "hwysim record --policy POLICY --track TRACK --density D --episode ID --seed SEED "
                        "--steps MAX_STEPS drives the same episode (final_state_sha256 is printed by --json)"}
    return {"table": format_table(summary),
            "json": {"config": config, "summary": summary, "agreement": agreement_summary(rows), "episodes": rows,
                     "seconds": timings}}


def prepare_out(path) -> Path:
    """The evaluation's --out folder, created and probed for writing; what a killed evaluation left half-written
    there (.results.json.tmp-<host>-<pid>) is removed."""
    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".write-test-{os.getpid()}"
        probe.write_text("")
        probe.unlink()
    except OSError as error:
        raise ConfigError(f"--out {path} is not writable ({error.strerror})") from None
    remove_stale_temporaries(out)
    return out


def evaluate_into(out, track, policies: list[str], densities, episodes: int, seed: int, max_steps: int, n_envs: int,
                  decision_period: float = 0.1, device: str = "cpu", decision=None, rrd: int = 0,
                  progress: bool = True) -> dict:
    """`hwysim eval`: evaluate_policies, then OUT/results.json and OUT/table.md written and the table printed."""
    out = prepare_out(out)
    result = evaluate_policies(track, policies, densities, episodes, seed, max_steps, n_envs,
                               decision_period=decision_period, device=device, decision=decision,
                               rrd_dir=out / "recordings" if rrd else None, rrd_episodes=rrd, progress=progress)
    write_text_atomic(out / "results.json", json.dumps(result["json"], indent=1, sort_keys=True))
    write_text_atomic(out / "table.md", result["table"] + "\n")
    print(result["table"])
    print(f"\nper-episode figures: {out / 'results.json'}; table: {out / 'table.md'}")
    return result
