"""Where the vector env's CPU time goes, function by function, with Linux `perf`.

perf samples numba's machine code as anonymous memory ("[JIT]"), without names. A perf map
(/tmp/perf-<pid>.map: start, size and name of each function) gives them theirs. This module compiles the
project's kernels in a fresh numba cache (kernels loaded from the cache keep no names, so a child process
with an empty cache folder does the work), runs `HighwayVectorEnv` for a while, writes the map once the
kernels are compiled, and prints the process id for perf to attach to:

    python -m hwysim.benchmarks.perf_map --envs 256 --seconds 60 &    # prints "perf map ready: pid N"
    perf record -e cpu-clock -F 4000 -p N -o perf.data -- sleep 20
    perf report -i perf.data --sort sym --stdio

A function LLVM inlined into its caller is counted in the caller; one that shows up on its own is a real
call (which is how the NamedTuple copies behind hwysim.jit.inlined_kernel were found). Samples in libgomp are
the other OpenMP thread waiting for work (spinning while the main thread runs Python between decisions).
"""
from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time


CHILD_FLAG = "HWYSIM_PERF_MAP_CHILD"


def compiled_functions(dispatchers) -> list[tuple[int, str]]:
    """(address, name) of every function numba compiled in this process for the given dispatchers, sorted by
    address; names shortened to the Python function's dotted name (numba's mangling cut off)."""
    found = {}
    for dispatcher in dispatchers:
        for result in dispatcher.overloads.values():
            library = result.library
            for function in library._final_module.functions:  # empty for code loaded from the cache
                if function.is_declaration:
                    continue
                address = library.get_pointer_to_function(function.name)
                if address:
                    found[address] = short_name(function.name)
    return sorted(found.items())


def short_name(mangled: str) -> str:
    """'_ZN6hwysim9neighbors6resortB3v18B...' -> 'hwysim.neighbors.resort'; numba's wrappers keep their prefix
    ('cpython.', 'cfunc.'), a parallel loop's body reads '<dynamic>.__numba_parfor_gufunc_0x...'; other forms
    are returned unchanged."""
    prefix, _, rest = mangled.rpartition("_ZN")
    if not rest or not rest[0].isdigit():
        return mangled
    body = rest
    parts = []
    while body and body[0].isdigit():
        digits = re.match(r"\d+", body).group()
        n = int(digits)
        parts.append(body[len(digits):len(digits) + n])
        body = body[len(digits) + n:]
    return prefix + ".".join(parts).replace("_3cdynamic_3e", "<dynamic>") if parts else mangled


def write_perf_map(functions: list[tuple[int, str]], path: str) -> None:
    """perf's map format, a line per function: start and size in hex, name. A function's size is taken up to
    the next function's start (at most 1 MiB; the last one 4 kB)."""
    lines = []
    for k, (address, name) in enumerate(functions):
        following = functions[k + 1][0] if k + 1 < len(functions) else address + 4096
        size = following - address if 0 < following - address < (1 << 20) else 4096
        lines.append(f"{address:x} {size:x} {name}\n")
    with open(path, "w") as out:
        out.writelines(lines)


def project_dispatchers() -> list:
    from numba.core.registry import CPUDispatcher

    seen = {}
    for name, module in list(sys.modules.items()):
        if name.split(".")[0] in ("hwysim", "planner", "expert"):
            for value in vars(module).values():
                if isinstance(value, CPUDispatcher):
                    seen[id(value)] = value
    return list(seen.values())


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m hwysim.benchmarks.perf_map", description=__doc__.split("\n")[0])
    parser.add_argument("--envs", type=int, default=256)
    parser.add_argument("--seconds", type=float, default=60.0, help="how long the env runs after the map is written")
    args = parser.parse_args(argv)
    if os.environ.get(CHILD_FLAG) is None:  # numba reads its cache folder at import: a child with an empty one
        with tempfile.TemporaryDirectory(prefix="hwysim-perf-map-") as cache:
            env = {**os.environ, "NUMBA_CACHE_DIR": cache, CHILD_FLAG: "1"}
            forwarded = sys.argv[1:] if argv is None else list(argv)
            code = subprocess.run([sys.executable, "-m", "hwysim.benchmarks.perf_map", *forwarded], env=env).returncode
        raise SystemExit(code)
    import numpy as np

    from hwysim.benchmarks.gym import _config
    from hwysim.gym import HighwayVectorEnv

    envs = HighwayVectorEnv(args.envs, _config("train"))
    envs.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = [rng.integers(0, 5, args.envs) for _ in range(64)]
    for k in range(20):  # compiles every kernel of the env's path
        envs.step(actions[k % 64])
    functions = compiled_functions(project_dispatchers())
    write_perf_map(functions, f"/tmp/perf-{os.getpid()}.map")
    print(f"perf map ready: pid {os.getpid()} ({len(functions)} functions)", flush=True)
    t0, k = time.perf_counter(), 0
    while time.perf_counter() - t0 < args.seconds:
        envs.step(actions[k % 64])
        k += 1
    print(f"{k} decisions of {args.envs} envs in {time.perf_counter() - t0:.1f} s", flush=True)


if __name__ == "__main__":
    main()
