"""Your own track: load a TOML file, let hwysim validate it, and drive a short batch of episodes on it.

    python examples/own_track.py [--track examples/tracks/my_track.toml] [--envs 4] [--steps 1000]

A track is a closed one-way loop of straights and circular arcs with speed-limit zones; hwysim/track.py's
docstring lists every key. `load_track` checks the file (keys, ranges, the loop closing on itself) and
raises TrackError with a one-line message naming the file and the key; `hwysim track FILE` does the same
from the command line. Every command that takes --track accepts the file's path too.
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from expert.rule_based import ExpertPolicy
from hwysim.eval_metrics import MetricsSink
from hwysim.observe import Observer
from hwysim.params import SimParams
from hwysim.rollout import EpisodeSpec, run_episodes
from hwysim.sim import DEFAULT_BEHAVIOUR_MIX, BatchSim
from hwysim.track import TrackError, load_track

MY_TRACK = Path(__file__).resolve().parent / "tracks" / "my_track.toml"


def show_validation(track_file: Path) -> str:
    """The one-line error of a broken copy of `track_file` (its first straight 10 m shorter: the loop no
    longer closes)."""
    broken = track_file.read_text().replace("length_m = 500.0", "length_m = 490.0", 1)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "broken.toml"
        path.write_text(broken)
        try:
            load_track(path)
        except TrackError as error:
            return str(error)
    raise AssertionError("the broken track loaded")


def drive(track, n_envs: int, steps: int, density: float, seed: int) -> list[dict]:
    """`n_envs` expert episodes of at most `steps` steps at `density` [veh/km]; one metrics row per episode
    (hwysim.eval_metrics: the columns of `hwysim eval`)."""
    sim = BatchSim(track, n_envs, max_density_per_km=density, params=SimParams(max_steps=steps))
    specs = [EpisodeSpec(episode=e, density=density, behaviour_mix=DEFAULT_BEHAVIOUR_MIX) for e in range(n_envs)]
    metrics = MetricsSink(sim, "expert")
    run_episodes(sim, Observer(sim), ExpertPolicy(sim), specs, seed, [metrics])
    return metrics.episodes


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--track", default=str(MY_TRACK), help="a track TOML file")
    parser.add_argument("--envs", type=int, default=4)
    parser.add_argument("--steps", type=int, default=1000, help="steps per episode at 50 Hz")
    parser.add_argument("--density", type=float, default=20.0, help="[veh/km]")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    track = load_track(args.track)  # validated: a bad file raises TrackError with a one-line message
    print(track.summary())
    error = show_validation(Path(args.track))
    print(f"a broken copy is refused: {error}")
    rows = drive(track, args.envs, args.steps, args.density, args.seed)
    speeds_kmh = np.array([r["mean_speed_mps"] for r in rows]) * 3.6
    collisions = sum(r["collision"] for r in rows)
    print(f"{len(rows)} expert episodes of {args.steps} steps at {args.density:g} veh/km on {track.name}: "
          f"mean ego speed {speeds_kmh.mean():.1f} km/h, {collisions} collisions")
    return {"track": track.name, "episodes": len(rows), "mean_speed_kmh": float(speeds_kmh.mean()),
            "collisions": int(collisions), "error": error}


if __name__ == "__main__":
    main()
