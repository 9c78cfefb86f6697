"""Expert rollouts -> raw per-step records -> processed samples -> shards (docs/concepts/dataset.md; the storage:
docs/reference/formats.md).

With `policy` (a planner checkpoint) the collection is one DAgger round (Ross, Gordon and Bagnell, AISTATS
2011): the model drives and the expert labels. Per episode, the expert drives with probability `beta` (a
draw from (seed, episode), so an episode's driver never depends on the machine or the shard), the model
otherwise. Whoever drives, every step stores the EXPERT's command and set speed on the state reached (the
`command` and `set_speed` columns, hence future_label and the "set" speed target), asked of an expert that
runs beside the driver on every step; the trajectory columns (poses, future_xy, future_speed, Travel Assist
states, the lateral-motion TRANSITION label) are those of the car as driven. The mixture is per episode, not
per decision: a per-step coin at 50 Hz would hand the car back and forth within one lane change, and the
model's 5 s input history would hold states neither policy alone reaches. The manifest's config records
the policy file, its SHA-256, beta and the model's decision layer (the `hwysim eval` flags; drive it as it
will be evaluated).

Episodes are cut into work units of `episodes_per_shard`; unit u becomes shard u, written atomically, so a
killed run loses at most the units in progress and `--resume` redoes exactly those. Machines split the work
with shard_index / num_shards (unit u belongs to index u % num_shards). Every episode is a pure function of
(seed, episode id): its density and behaviour mix are drawn from the pair, the simulator's streams too.
"""
from __future__ import annotations

import time
import hashlib
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from hwysim.atomic import is_dead_temporary
from hwysim.dataset.integrity import check_shard
from hwysim.dataset.process import process_episode
from hwysim.dataset.schema import AUGMENT_STEPS, EPISODE_COLUMNS, RAW_COLUMNS
from hwysim.dataset.storage import (
    MANIFEST, DatasetError, completed_shards, create_manifest, manifest_temporary_prefix, read_manifest,
    remove_stale_temporaries, shard_name, write_manifest, write_shard,
)
from hwysim.errors import ConfigError
from hwysim.limits import (
    MAX_ENVS, MAX_EPISODES, MAX_SEED, MAX_STEPS_PER_EPISODE, collect_bytes, format_bytes, memory_limit_bytes, sim_bytes,
)
from hwysim.observe import Observer
from hwysim.rollout import EpisodeSpec, Sink, run_episodes
from hwysim.params import SimParams
from hwysim.sim import MAX_DENSITY_PER_KM, BatchSim
from hwysim.state import CMD_LEFT, CMD_RIGHT, DONE_COLLISION, EGO
from hwysim.track import load_track


@dataclass(frozen=True)
class CollectConfig:
    track: str = "train"
    episodes: int = 64
    steps_per_episode: int = 10_000
    seed: int = 0
    density_min: float = 5.0  # [veh/km]
    density_max: float = 35.0  # [veh/km]
    episodes_per_shard: int = 16
    augment_steps: int = AUGMENT_STEPS  # steps before a command that carry its label (dataset/process.py)
    label_signalling: bool = False  # also label the steps while the Travel Assist signals the change
    policy: str | None = None  # a planner checkpoint that drives (DAgger); None: the expert drives
    policy_sha256: str | None = None  # of the policy file (filled in by collect)
    beta: float = 0.0  # with policy: probability that the expert drives an episode
    decision_period: float = 0.1  # [s] with policy: the model's decision period
    decision: dict | None = None  # with policy: planner.decision.DecisionSettings fields; None: plain argmax

    def validate(self) -> None:
        if not 1 <= self.episodes <= MAX_EPISODES:
            raise ConfigError(f"--episodes must be at least 1 and at most {MAX_EPISODES:,}, got {self.episodes}")
        if not 200 <= self.steps_per_episode <= MAX_STEPS_PER_EPISODE:
            raise ConfigError(f"--steps-per-episode must be at least 200 (4 s) and at most "
                              f"{MAX_STEPS_PER_EPISODE:,}, got {self.steps_per_episode}")
        if not 0 <= self.seed <= MAX_SEED:
            raise ConfigError(f"--seed must be non-negative (at most 2**63 - 1), got {self.seed}")
        if not 0 <= self.augment_steps <= 500:
            raise ConfigError(f"--augment-steps must be between 0 and 500, got {self.augment_steps}")
        for name in ("density_min", "density_max"):
            value = getattr(self, name)
            if not 0.0 <= value <= MAX_DENSITY_PER_KM:
                raise ConfigError(f"--{name.replace('_', '-')} must be between 0 and {MAX_DENSITY_PER_KM:g} "
                                  f"vehicles/km, got {value:g}")
        if self.density_min > self.density_max:
            raise ConfigError(f"--density-min ({self.density_min:g}) must not exceed --density-max "
                              f"({self.density_max:g})")
        if not 0.0 <= self.beta <= 1.0:
            raise ConfigError(f"--beta must be between 0 and 1, got {self.beta:g}")
        if self.policy is None and self.beta != 0.0:
            raise ConfigError("--beta needs --policy (the expert drives every episode without a model)")
        if not 1 <= self.episodes_per_shard <= MAX_EPISODES:
            raise ConfigError(f"--episodes-per-shard must be at least 1, got {self.episodes_per_shard}")

    @property
    def n_units(self) -> int:
        return -(-self.episodes // self.episodes_per_shard)

    def unit_episodes(self, unit: int) -> range:
        return range(unit * self.episodes_per_shard, min((unit + 1) * self.episodes_per_shard, self.episodes))


def expert_drives(seed: int, episode: int, beta: float) -> bool:
    """Whether the expert drives an episode of a DAgger collection: a draw with probability beta from
    (seed, episode)."""
    return bool(np.random.default_rng([seed, episode, 0xDA66E7]).random() < beta)


def episode_scenario(seed: int, episode: int, density_min: float, density_max: float):
    """(density [veh/km], (slow, normal, fast) shares) of an episode: a pure function of (seed, episode)."""
    rng = np.random.default_rng([seed, episode, 0x5CE7A210])
    density = float(rng.uniform(density_min, density_max))
    slow = float(rng.uniform(0.1, 0.5))
    fast = float(rng.uniform(0.1, 0.35))
    return density, (slow, 1.0 - slow - fast, fast)


class EpisodeRecorder:
    """Raw columns of every environment's current episode: (E, max_steps, ...) buffers filled step by step."""

    def __init__(self, n_envs: int, max_steps: int):
        self.buffers = {name: np.zeros((n_envs, max_steps) + shape, dtype)
                        for name, (dtype, shape, _) in RAW_COLUMNS.items()}

    def record(self, envs: np.ndarray, steps: np.ndarray, values: dict) -> None:
        for name, value in values.items():
            self.buffers[name][envs, steps] = value

    def episode(self, env: int, n_steps: int) -> dict[str, np.ndarray]:
        return {name: buffer[env, :n_steps] for name, buffer in self.buffers.items()}


def _foreign_entries(out: Path) -> list[str]:
    """What in `out` is not part of a dataset being created: all but this host's dead temporaries, any
    process's temporary of the first manifest (a shard started at the same moment, on any host, writing it)."""
    prefix = manifest_temporary_prefix()
    return sorted(p.name for p in out.iterdir()
                  if not is_dead_temporary(p) and not p.name.startswith(prefix))


def prepare_output(out: Path, config: CollectConfig, resume: bool, shard_index: int = 0,
                   num_shards: int = 1) -> list[str]:
    """Create or check the output directory; returns the shards already complete.

    Without resume, refuse only when this machine's share (units u % num_shards == shard_index) already has
    shards: the other machines' shards in a shared --out are no reason to ask for --resume.

    Shards started together into one fresh --out (a scheduler's job array) race to create the dataset: the
    first manifest is created exclusively (storage.create_manifest), and while it is being written its
    temporary is no reason to call the folder foreign; whoever did not create it checks the one that stands.
    """
    config_dict = asdict(config)
    if not (out / MANIFEST).exists():
        if out.exists() and not out.is_dir():
            raise DatasetError(f"--out {out} exists and is not a folder")
        # listed first, then the manifest looked for again: a creator writes its manifest before anything else,
        # so what a shard started at the same moment wrote meanwhile comes with a manifest
        if out.exists() and _foreign_entries(out) and not (out / MANIFEST).exists():
            raise DatasetError(f"{out} is not empty and holds no hwysim dataset; choose another --out")
        remove_stale_temporaries(out)  # a run killed inside its first manifest write left only these
        out.mkdir(parents=True, exist_ok=True)
        if create_manifest(out, config_dict):
            return []
    manifest = read_manifest(out)
    stored = {**asdict(CollectConfig()), **manifest["config"]}  # keys added since: their defaults
    if stored != config_dict:
        differing = sorted(k for k in config_dict if stored.get(k) != config_dict[k])
        raise DatasetError(f"{out} holds a different dataset (differs in: {', '.join(differing)}); "
                           f"choose another --out")
    done = completed_shards(out)
    for name in done:  # a damaged shard is named with its remedy, not built upon
        try:
            check_shard(out, name)
        except DatasetError as error:
            raise DatasetError(f"{error}; delete {out / 'shards' / name} and run again with --resume to "
                               f"collect it anew") from None
    mine = {shard_name(u) for u in range(config.n_units) if u % num_shards == shard_index}
    own_done = [name for name in done if name in mine]
    if own_done and not resume:
        raise DatasetError(f"{out} already holds {len(own_done)} shard(s) of this dataset; pass --resume "
                           f"to continue it")
    remove_stale_temporaries(out)  # what killed runs of this host left half-written
    return done


def collect(out, config: CollectConfig, n_envs: int = 64, shard_index: int = 0, num_shards: int = 1,
            resume: bool = False, progress: bool = True, params: SimParams | None = None) -> dict:
    """Run the collection (this machine's share of it) and return a summary."""
    from expert.rule_based import ExpertPolicy  # hwysim core never imports expert at module level

    config.validate()
    if config.policy is not None:
        config = replace(config, policy_sha256=_file_sha256(config.policy))
    if not 1 <= n_envs <= MAX_ENVS:
        raise ConfigError(f"--envs must be at least 1 and at most {MAX_ENVS:,}, got {n_envs}")
    if not (num_shards >= 1 and 0 <= shard_index < num_shards):
        raise ConfigError(f"--shard-index must be in [0, --num-shards - 1], got {shard_index} of {num_shards}")
    track = load_track(config.track)
    n_held = min(n_envs, config.episodes)
    estimate = sim_bytes(n_held, config.density_max, track.ref_length_m) + collect_bytes(
        n_held, min(config.episodes_per_shard, config.episodes), config.steps_per_episode)
    if estimate > memory_limit_bytes():
        raise ConfigError(f"--envs {n_envs} x --steps-per-episode {config.steps_per_episode:,} needs about "
                          f"{format_bytes(estimate)} of memory, over the limit of {format_bytes(memory_limit_bytes())}"
                          f" (hwysim/limits.py); use fewer environments or shorter episodes")
    out = Path(out)
    done = set(prepare_output(out, config, resume, shard_index, num_shards))
    units = [u for u in range(config.n_units) if u % num_shards == shard_index and shard_name(u) not in done]
    queue = [(u, ep) for u in units for ep in config.unit_episodes(u)]
    pending = {u: len(config.unit_episodes(u)) for u in units}
    summary = {"out": str(out), "units_skipped": len(done), "units_written": 0, "samples": 0, "raw_steps": 0}
    if not queue:
        write_manifest(out, asdict(config))
        return summary

    params = (params or SimParams())._replace(max_steps=config.steps_per_episode)
    n_envs = min(n_envs, len(queue))
    sim = BatchSim(track, n_envs, max_density_per_km=max(config.density_max, 1.0), params=params)
    specs = []
    for unit, episode in queue:
        density, mix = episode_scenario(config.seed, episode, config.density_min, config.density_max)
        specs.append(EpisodeSpec(episode=episode, density=density, behaviour_mix=mix, tag=unit))
    if config.policy is None:
        policy, labeller = ExpertPolicy(sim), None
    else:
        policy = labeller = DaggerPolicy(sim, config)
    sink = DatasetSink(out, config, n_envs, pending, summary, _progress_bar(progress, len(queue)), labeller)
    run_episodes(sim, Observer(sim), policy, specs, config.seed, [sink])
    sink.close()
    return summary


class DaggerPolicy:
    """The driver of a DAgger collection: the model, or the expert in the episodes expert_drives picks; the
    expert is asked every step either way, and its commands are the labels (label_lane, label_speed)."""

    def __init__(self, sim, config: CollectConfig):
        from expert.rule_based import ExpertPolicy
        from planner.policy import ModelPolicy  # torch only for a DAgger collection

        self.sim, self.seed, self.beta = sim, config.seed, config.beta
        self.expert = ExpertPolicy(sim)
        from planner.decision import DecisionSettings

        decision = DecisionSettings.from_dict(config.decision) if config.decision else None
        self.model = ModelPolicy.from_checkpoint(config.policy, sim, decision_period=config.decision_period,
                                                 decision=decision)
        self.by_expert = np.zeros(sim.n_envs, bool)  # (E,) who drives each environment's episode
        self.cmd_lane = np.zeros(sim.n_envs, np.int64)
        self.cmd_speed = np.zeros(sim.n_envs)

    def reset(self, env_ids) -> None:
        self.expert.reset(env_ids)
        self.model.reset(env_ids)
        for e in np.asarray(env_ids).ravel():
            self.by_expert[e] = expert_drives(self.seed, int(self.sim.episodes.episode[e]), self.beta)

    def act(self, obs):
        label_lane, label_speed = self.expert.act(obs)
        model_lane, model_speed = self.model.act(obs)
        self.label_lane, self.label_speed = label_lane, label_speed
        np.copyto(self.cmd_lane, np.where(self.by_expert, label_lane, model_lane))
        np.copyto(self.cmd_speed, np.where(self.by_expert, label_speed, model_speed))
        return self.cmd_lane, self.cmd_speed


class DatasetSink(Sink):
    """Records the raw columns of every step, processes each finished episode, writes complete units.

    labeller: None (the commands that drive are the labels) or a DaggerPolicy, whose expert's label_lane /
    label_speed of the step are stored as `command` / `set_speed` instead."""

    def __init__(self, out: Path, config: CollectConfig, n_envs: int, pending: dict, summary: dict, bar,
                 labeller=None):
        self.out, self.config, self.pending, self.summary, self.bar = out, config, pending, summary, bar
        self.labeller = labeller
        self.recorder = EpisodeRecorder(n_envs, config.steps_per_episode)
        self.finished: dict[int, list] = {unit: [] for unit in pending}
        self.t0 = time.perf_counter()

    def before_step(self, sim, obs, cmd_lane, cmd_speed, running, steps) -> None:
        if self.labeller is not None:
            cmd_lane, cmd_speed = self.labeller.label_lane, self.labeller.label_speed
        self.recorder.record(running, steps, {
            "episode": sim.episodes.episode[running], "step": steps, "ego_speed": obs.ego_speed[running],
            "speed_limit": obs.speed_limit[running], "lane_id": obs.lane_id[running],
            "left_available": obs.left_available[running], "right_available": obs.right_available[running],
            "ta_state": obs.ta_state[running], "ta_dir": obs.ta_dir[running],
            "ego_moving_laterally": sim.vehicles.lc_duration[running, EGO] > 0.0,
            "ego_x": obs.ego_x[running], "ego_y": obs.ego_y[running], "ego_heading": obs.ego_heading[running],
            "command": cmd_lane[running], "set_speed": cmd_speed[running],
            "obj_speed": obs.obj_speed[running], "obj_x": obs.obj_x[running], "obj_y": obs.obj_y[running],
            "obj_lane_id": obs.obj_lane_id[running], "obj_length": obs.obj_length[running],
        })

    def after_step(self, sim, running, steps) -> None:
        self.recorder.buffers["events"][running, steps] = sim.episodes.events[running]

    def episode_ended(self, sim, env, spec) -> None:
        n_raw = int(sim.episodes.step[env])
        raw = self.recorder.episode(env, n_raw)
        samples = process_episode(raw, bool(sim.episodes.done_reason[env] == DONE_COLLISION),
                                  augment_steps=self.config.augment_steps,
                                  label_signalling=self.config.label_signalling)
        mix = spec.behaviour_mix
        info = {"episode": spec.episode, "density": spec.density, "share_slow": mix[0], "share_normal": mix[1],
                "share_fast": mix[2], "samples": samples["step"].shape[0], "raw_steps": n_raw,
                "raw_left_commands": int((raw["command"] == CMD_LEFT).sum()),
                "raw_right_commands": int((raw["command"] == CMD_RIGHT).sum()),
                "done_reason": int(sim.episodes.done_reason[env]),
                "collision_kind": int(sim.episodes.collision_kind[env])}
        unit = spec.tag
        self.finished[unit].append((info, samples))
        self.summary["samples"] += info["samples"]
        self.summary["raw_steps"] += n_raw
        self.pending[unit] -= 1
        if self.pending[unit] == 0:
            _write_unit(self.out, unit, self.finished.pop(unit))
            write_manifest(self.out, asdict(self.config))
            self.summary["units_written"] += 1
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix(samples_per_s=f"{self.summary['samples'] / (time.perf_counter() - self.t0):,.0f}")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        self.summary["seconds"] = time.perf_counter() - self.t0
        self.summary["samples_per_s"] = self.summary["samples"] / self.summary["seconds"]


def _write_unit(out: Path, unit: int, episodes: list) -> None:
    episodes.sort(key=lambda item: item[0]["episode"])  # deterministic order whatever finished first
    columns = {name: np.concatenate([samples[name] for _, samples in episodes]) for name in episodes[0][1]}
    table = {name: np.zeros(len(episodes), dtype) for name, dtype in EPISODE_COLUMNS.items()}
    row = 0
    for k, (info, _) in enumerate(episodes):
        for name in EPISODE_COLUMNS:
            if name != "start_row":
                table[name][k] = info[name]
        table["start_row"][k] = row
        row += info["samples"]
    write_shard(out, unit, columns, table)


def _file_sha256(path) -> str:
    from hwysim.commands.checks import check_model_inputs

    check_model_inputs(str(path), "cpu", flag="--policy")  # a readable planner checkpoint, else one error line
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _progress_bar(enabled: bool, total: int):
    if not enabled:
        return None
    return tqdm(total=total, unit="episode", desc="collect", dynamic_ncols=True)
