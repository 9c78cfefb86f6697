"""`hwysim simulate`: run traffic with a lane-keeping ego (ACC at the local limit) and print a summary."""
from __future__ import annotations

import json

from hwysim.commands.checks import require_at_least
from hwysim.errors import ConfigError


def register(sub) -> None:
    p = sub.add_parser("simulate", help="run the simulator with a lane-keeping ego and print a summary")
    p.add_argument("--track", default="train", help="built-in track name or TOML file (default: train)")
    p.add_argument("--envs", type=int, default=16, help="parallel environments (default: 16)")
    p.add_argument("--density", type=float, default=20.0, help="traffic density, vehicles/km, 0-60 (default: 20)")
    p.add_argument("--steps", type=int, default=2000, help="20 ms steps to run (default: 2000)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    p.add_argument("--cut-in-share", type=float, default=None, help="share of abrupt traffic lane changes, 0-1")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(run=run)


def run(args) -> int:
    import numpy as np  # lazy: numpy and numba load only when the command runs (`hwysim --help` stays light)

    from hwysim.geometry import speed_limit_at
    from hwysim.params import SimParams
    from hwysim.sim import BatchSim, check_density
    from hwysim.state import DONE_NAMES
    from hwysim.track import load_track

    require_at_least(args, 1, "envs", "steps")
    require_at_least(args, 0, "seed")
    check_density(args.density, "--density")
    params = SimParams()
    if args.cut_in_share is not None:
        if not 0.0 <= args.cut_in_share <= 1.0:
            raise ConfigError(f"--cut-in-share must be between 0 and 1, got {args.cut_in_share}")
        params = params._replace(cut_in_share=args.cut_in_share)
    track = load_track(args.track)
    sim = BatchSim(track, args.envs, max_density_per_km=max(args.density, 1.0), params=params)
    sim.reset(np.arange(args.envs), np.full(args.envs, args.density), seed=args.seed)
    lane_changes = 0
    ego_speed_sum = 0.0
    ego_speed_count = 0
    valid = sim.valid
    for _ in range(args.steps):
        running = sim.episodes.done == 0
        if not running.any():
            break
        sim.ego.cmd_speed[:] = [speed_limit_at(sim.arrays, s) for s in sim.vehicles.s[:, 0]]
        changing_before = sim.vehicles.lc_duration > 0.0
        sim.step()
        lane_changes += int(((sim.vehicles.lc_duration > 0.0) & ~changing_before & valid).sum())
        ego_speed_sum += float(sim.vehicles.v[running, 0].sum())
        ego_speed_count += int(running.sum())
    reasons = {name: int((sim.episodes.done_reason == code).sum()) for code, name in enumerate(DONE_NAMES)}
    summary = {
        "track": track.name, "envs": args.envs, "density_veh_per_km": args.density,
        "vehicles_per_env": float(sim.episodes.count.mean()), "steps": int(sim.episodes.step.max()),
        "episode_ends": reasons, "traffic_lane_changes": lane_changes,
        "traffic_collisions": int(sim.episodes.traffic_collisions.sum()),
        "ego_mean_speed_mps": ego_speed_sum / max(ego_speed_count, 1),
    }
    if args.json:
        print(json.dumps(summary, sort_keys=True))
    else:
        for key, value in summary.items():
            print(f"{key:<22}  {value}")
    return 0
