"""`hwysim track NAME|FILE`: validate a track and print its summary (lengths, radii, zones)."""
from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("track", help="validate a track (built-in name or TOML file) and print its summary")
    p.add_argument("track", help="built-in name (train, eval) or path to a .toml track")
    p.set_defaults(run=run)


def run(args) -> int:
    from hwysim.track import load_track  # lazy: numba loads only when the command runs

    print(load_track(args.track).summary())
    return 0
