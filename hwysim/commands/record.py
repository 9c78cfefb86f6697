"""`hwysim record`: Rerun recordings (.rrd, one per episode) of a policy driving, or of a dataset episode.

    hwysim record --policy expert --track eval --episodes 2 --density 15 --steps 3000 --seed 0 --out DIR
    hwysim record --policy expert --track eval --density 15 --episode ID --seed S --out DIR
                                      # replays evaluation episode ID (from `hwysim eval`'s results.json)
    hwysim record --dataset DIR --episode N --out DIR          # replay stored samples, no simulation

An evaluation episode is replayed bit for bit when policy, track, density, seed and --steps (eval's
--max-steps; 20,000 by default with --episode) are those of the `hwysim eval` run; `--json` prints each
episode's final_state_sha256, the fingerprint that eval's results.json holds for it.

Files: DIR/episode-00000.rrd ... (viz.writer documents the layout); open them with `hwysim view FILE`.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

from hwysim.atomic import remove_stale_temporaries
from hwysim.commands.checks import check_model_inputs, require_at_least
from hwysim.errors import ConfigError
from hwysim.eval_defaults import EVAL_STEPS  # default --steps with --episode ID: eval's --max-steps
from hwysim.commands.decision_flags import add_decision_flags, decision_settings

POLICIES = ("expert", "keep-lane", "mobil", "left-camper")  # hwysim.eval_protocol.BUILTIN_POLICIES
SIMULATION_DEFAULTS = {"policy": "expert", "track": "eval", "episodes": 1, "density": 15.0, "steps": 3000}
DEFAULT_LOG_EVERY = 5  # 10 Hz top-down scene: the recording stays under ~10% of the rollout (benchmarks/viz.py); 1 = 50 Hz


def register(sub) -> None:
    p = sub.add_parser("record", help="write Rerun recordings (.rrd) of a policy's episodes or of a dataset episode")
    p.add_argument("--out", required=True, help="folder for the .rrd files (created if missing)")
    p.add_argument("--policy", choices=POLICIES, default=None, help="policy to drive the ego (default: expert)")
    p.add_argument("--checkpoint", default=None, help="a trained model (from hwysim train) to drive the ego instead")
    p.add_argument("--decision-period", type=float, default=0.1, help="model decision period, s (default: 0.1)")
    add_decision_flags(p)
    p.add_argument("--device", default="cpu", help="torch device for a model (default: cpu)")
    p.add_argument("--track", default=None, help="built-in track name or TOML file (default: eval)")
    p.add_argument("--episodes", type=int, default=None, help="episodes to record (default: 1)")
    p.add_argument("--first-episode", type=int, default=0, help="id of the first episode (default: 0)")
    p.add_argument("--density", type=float, default=None, help="traffic density, vehicles/km, 0-60 (default: 15)")
    p.add_argument("--steps", type=int, default=None, help="step budget per episode, 20 ms each (default: 3000 = "
                                                           "60 s; an episode also ends on a collision or a lap)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    p.add_argument("--envs", type=int, default=None, help="parallel environments (default: min(episodes, 8))")
    p.add_argument("--log-every", type=int, default=None,
                   help=f"log the top-down scene every N steps (default: {DEFAULT_LOG_EVERY} = 10 Hz when simulating, "
                        f"1 = 50 Hz for a --dataset replay; 1 makes a simulated recording about 20%% slower); time "
                        f"series and events are logged every step")
    p.add_argument("--dataset", default=None, help="replay from this collected dataset instead of simulating")
    p.add_argument("--episode", type=int, default=None,
                   help="with --dataset: the dataset episode to replay; without: the one episode id to simulate "
                        "(e.g. an evaluation episode id from `hwysim eval`'s results.json; --steps then defaults "
                        f"to {EVAL_STEPS})")
    p.add_argument("--json", action="store_true", help="print the files written as one JSON object")
    p.set_defaults(run=run)


def build_policy(args, sim):
    """The policy that drives the ego: the expert (--policy expert) or a trained model (--checkpoint)."""
    if args.checkpoint is not None:
        from planner.policy import ModelPolicy  # torch only when a model drives

        return ModelPolicy.from_checkpoint(args.checkpoint, sim, decision_period=args.decision_period,
                                           device=args.device, decision=decision_settings(args))
    if args.policy == "expert":
        from expert.rule_based import ExpertPolicy  # lazy: numba only when the command runs

        return ExpertPolicy(sim)
    if args.policy in POLICIES:
        from expert.reference import ReferencePolicy  # lazy: numba only when the command runs

        return ReferencePolicy(sim, args.policy)
    raise ConfigError(f"--policy {args.policy!r} is not available; policies: {', '.join(POLICIES)}")


def check_out_dir(out) -> Path:
    """The --out folder, created; ConfigError when it cannot be written."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} exists and is not a folder")
    parent = out
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise ConfigError(f"--out {out} is not writable (no write permission in {parent})")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".hwysim-write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as error:
        raise ConfigError(f"--out {out} is not writable ({error.strerror or error.__class__.__name__})") from None
    remove_stale_temporaries(out)  # .rrd files a killed run left half-written
    return out


def _validate(args) -> None:
    from hwysim.sim import check_density  # lazy: numba only when the command runs

    simulation_flags = {"--policy": args.policy, "--checkpoint": args.checkpoint, "--track": args.track,
                        "--episodes": args.episodes, "--density": args.density, "--steps": args.steps}
    if args.policy is not None and args.checkpoint is not None:
        raise ConfigError("give either --policy or --checkpoint, not both")
    if args.checkpoint is not None and not Path(args.checkpoint).is_file():
        raise ConfigError(f"--checkpoint {args.checkpoint}: no such file")
    check_model_inputs(args.checkpoint, args.device)  # before --out is created
    if args.dataset is not None:
        simulation_flags = [flag for flag, value in simulation_flags.items() if value is not None]
        if simulation_flags:
            raise ConfigError(f"--dataset replays stored samples; {', '.join(simulation_flags)} cannot be combined "
                              f"with it")
        if args.episode is None:
            raise ConfigError("--dataset needs --episode N (the episode id to replay)")
        require_at_least(args, 0, "episode")
    elif args.episode is not None:
        require_at_least(args, 0, "episode")
        if args.episodes not in (None, 1) or args.first_episode != 0:
            raise ConfigError("--episode ID simulates that one episode; it cannot be combined with --episodes or "
                              "--first-episode")
        args.first_episode, args.episodes = args.episode, 1
        if args.steps is None:
            args.steps = EVAL_STEPS
    for flag, default in SIMULATION_DEFAULTS.items():
        if flag == "policy" and args.checkpoint is not None:
            continue
        if getattr(args, flag) is None:
            setattr(args, flag, default)
    if args.log_every is None:
        args.log_every = 1 if args.dataset is not None else DEFAULT_LOG_EVERY
    require_at_least(args, 1, "episodes", "steps", "envs", "log_every")
    require_at_least(args, 0, "first_episode", "seed")
    check_density(args.density, "--density")


def run(args) -> int:
    _validate(args)
    if args.dataset is not None:
        written = _replay(args)
    else:
        written = _simulate(args)
    if args.json:
        result = {"files": [str(p) for p in written], "episodes": getattr(args, "episode_summaries", [])}
        if args.checkpoint is not None:
            result["decision"] = decision_settings(args).to_dict()
        print(json.dumps(result))
    else:
        for path in written:
            print(f"record: wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")
        if written:
            print(f"record: open with `hwysim view {written[0]}`")
    return 0


def _simulate(args) -> list:
    # lazy: numba and rerun load only when the command runs (`hwysim --help` stays light)
    from hwysim.eval_metrics import final_state_sha256
    from hwysim.observe import Observer
    from hwysim.params import SimParams
    from hwysim.rollout import EpisodeSpec, Sink, run_episodes
    from hwysim.sim import DEFAULT_BEHAVIOUR_MIX, BatchSim
    from hwysim.track import load_track
    from viz.recording import PredictionFeed, RerunSink

    class Fingerprints(Sink):
        def episode_ended(self, sim, env, spec) -> None:
            summaries.append({"episode": spec.episode, "steps": int(sim.episodes.step[env]),
                              "final_state_sha256": final_state_sha256(sim, env)})

    track = load_track(args.track)
    out = check_out_dir(args.out)
    n_envs = args.envs or min(args.episodes, 8)
    params = SimParams(max_steps=args.steps)
    sim = BatchSim(track, n_envs, max_density_per_km=max(args.density, 1.0), params=params)
    specs = [EpisodeSpec(episode=args.first_episode + k, density=args.density, behaviour_mix=DEFAULT_BEHAVIOUR_MIX)
             for k in range(args.episodes)]
    sink = RerunSink(out, log_every=args.log_every, max_episodes=args.episodes,
                     meta={"policy": args.checkpoint or args.policy, "seed": args.seed, "track": track.name,
                           **({"decision": json.dumps(decision_settings(args).to_dict(), sort_keys=True)}
                              if args.checkpoint is not None else {})})
    policy = build_policy(args, sim)
    sinks = [PredictionFeed(policy, sink), sink] if hasattr(policy, "last_future_xy") else [sink]
    summaries: list[dict] = []
    args.episode_summaries = summaries
    sinks.append(Fingerprints())
    try:
        run_episodes(sim, Observer(sim), policy, specs, args.seed, sinks)
    finally:
        written = sink.close()
    return written


def _replay(args) -> list:
    # lazy: numba and rerun load only when the command runs
    from hwysim.dataset.reader import Dataset
    from hwysim.track import load_track
    from viz.replay import dataset_episode_trace
    from viz.writer import episode_file_name, write_episode_rrd

    ds = Dataset(args.dataset)
    track = load_track(ds.config["track"])
    trace = dataset_episode_trace(ds, args.episode, track, log_every=args.log_every)
    out = check_out_dir(args.out)
    rec_id = f"hwysim-dataset-{Path(args.dataset).resolve().name}-ep{args.episode:05d}"
    return [write_episode_rrd(out / episode_file_name(args.episode), track, trace, recording_id=rec_id)]
