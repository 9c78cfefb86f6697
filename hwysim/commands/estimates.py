"""The memory a command would allocate (simulator state, collection buffers, recordings, training batches),
estimated from its flags and checked against limits.memory_limit_bytes() before the command runs.

check_args (hwysim/commands/checks.py) calls ESTIMATES[command](args) after the flag rules. Nothing here
imports numba or torch: the estimates come from hwysim/limits.py's formulas.
"""
from __future__ import annotations

from types import SimpleNamespace

from hwysim import limits
from hwysim.errors import ConfigError
from hwysim.eval_defaults import EVAL_STEPS

DENSITY_MAX = 60.0  # [veh/km] = hwysim.sim.MAX_DENSITY_PER_KM (not imported: that pulls in numba)


def check_estimate(what: str, estimate_bytes: int, advice: str = "use fewer environments or shorter episodes") -> None:
    """ConfigError naming `what` (the flags), the estimate and the limit when the estimate is over it."""
    limit = limits.memory_limit_bytes()
    if estimate_bytes > limit:
        raise ConfigError(f"{what} needs about {limits.format_bytes(estimate_bytes)} of memory, over the limit of "
                          f"{limits.format_bytes(limit)} (80 % of this machine's memory, or "
                          f"{limits.MEMORY_LIMIT_ENV}); {advice}")


def _track_length_m(name) -> float:
    from hwysim.track import load_track  # lazy: hwysim.track loads numba (geometry kernels); `hwysim --help` must not

    return load_track(name).ref_length_m


def _estimate_simulate(args) -> None:
    length = _track_length_m(args.track)
    check_estimate(f"--envs {args.envs} at --density {args.density:g} on track {args.track}",
                   limits.sim_bytes(args.envs, args.density, length))


def _estimate_collect(args) -> None:
    length = _track_length_m(args.track)
    envs = min(args.envs, args.episodes)
    check_estimate(f"--envs {args.envs} x --steps-per-episode {args.steps_per_episode:,}",
                   limits.sim_bytes(envs, args.density_max, length)
                   + limits.collect_bytes(envs, min(args.episodes_per_shard, args.episodes), args.steps_per_episode))


def _estimate_eval(args) -> None:
    n_densities = max(1, len([part for part in str(getattr(args, "densities", "") or "").split(",") if part.strip()]))
    if args.episodes * n_densities > limits.MAX_EPISODES:
        raise ConfigError(f"--episodes {args.episodes:,} x {n_densities} densities is {args.episodes * n_densities:,} "
                          f"episodes, over the documented maximum of {limits.MAX_EPISODES:,}")
    length = _track_length_m(args.track)
    check_estimate(f"--envs {args.envs} on track {args.track}", limits.sim_bytes(args.envs, DENSITY_MAX, length))


def _estimate_calibrate(args) -> None:
    """Every episode of a candidate at once: episodes x densities environments on the calibration track."""
    n_densities = max(1, len([part for part in str(args.densities or "").split(",") if part.strip()]))
    _estimate_eval(SimpleNamespace(episodes=args.episodes, densities=args.densities, track=args.track,
                                   envs=args.episodes * n_densities))


def _estimate_record(args) -> None:
    if getattr(args, "dataset", None) is not None:
        return
    track = getattr(args, "track", None) or "eval"  # record's defaults (commands/record.py)
    density = getattr(args, "density", None)
    density = 15.0 if density is None else density
    steps = getattr(args, "steps", None)
    if not steps:  # record's defaults: eval's step budget for one evaluation episode (--episode ID), else 3000
        steps = EVAL_STEPS if getattr(args, "episode", None) is not None else 3000
    episodes = getattr(args, "episodes", None) or 1
    envs = getattr(args, "envs", None) or min(episodes, 8)
    log_every = getattr(args, "log_every", None) or 5
    length = _track_length_m(track)
    check_estimate(f"--envs {envs} x --steps {steps:,} (--log-every {log_every}) on track {track}",
                   limits.sim_bytes(envs, density, length)
                   + limits.record_bytes(envs, steps, log_every, density, length),
                   "use fewer environments, fewer --steps or a larger --log-every")


def _estimate_train(args) -> None:
    batch = args.batch_size or 256
    check_estimate(f"--batch-size {batch} with --workers {args.workers}", limits.train_bytes(batch, args.workers),
                   "use a smaller --batch-size or fewer --workers")


ESTIMATES = {"simulate": _estimate_simulate, "collect": _estimate_collect, "eval": _estimate_eval,
             "calibrate": _estimate_calibrate,
             "record": _estimate_record, "train": _estimate_train}
