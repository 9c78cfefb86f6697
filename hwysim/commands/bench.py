"""`hwysim bench`: speed, compile-time and health figures of the simulator."""
from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("bench", help="measure simulator speed, compile times and traffic health")
    p.add_argument("--json", action="store_true", help="print one JSON object (default: a readable table)")
    p.add_argument("--quick", action="store_true", help="smaller runs, same keys, about 30 s")
    p.add_argument("--track", default="train", help="built-in track name or TOML file (default: train)")
    p.set_defaults(run=run)


def run(args) -> int:
    # lazy: the suite pulls numba, torch and rerun, which `hwysim --help` and the other commands do without
    from hwysim.benchmarks.suite import format_results, run_benchmarks
    from hwysim.track import load_track

    load_track(args.track)  # validate before the long runs
    results = run_benchmarks(quick=args.quick, track_name=args.track)
    if args.json:
        print(format_results(results))
    else:
        width = max(len(k) for k in results)
        for key, value in results.items():
            shown = f"{value:,.3f}" if isinstance(value, float) else str(value)
            print(f"{key:<{width}}  {shown}")
    return 0
