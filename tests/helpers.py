"""Helpers shared by the test files (pytest puts tests/ on sys.path, so `from helpers import ...` works).

    hwysim(*args)                        the CLI in a subprocess: NUMBA_NUM_THREADS=1, cwd = the repository
    assert_one_line_error(proc, *words)  exit 2, one stderr line, no traceback, every word in it
    in_process(code, capsys)             hwysim.cli.main's result in the shape assert_one_line_error takes
    wrap_angle(a)                        angles (scalar or array) wrapped to [-pi, pi)
    track(name)                          a built-in track or the clockwise test loop, loaded once per session
    run_scripted(sim, policy, sinks, vehicles, prepare=None)  one hand-placed scene through the rollout loop
    load_example(name)                   examples/<name>.py imported as a module (examples/ is not a package)
"""
from __future__ import annotations

import importlib.util
import math
import os
import subprocess
import sys
from functools import lru_cache
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def hwysim(*args, threads: int | None = 1, env: dict | None = None, timeout: float = 300, cwd=REPO):
    """Run `python -m hwysim.cli ARGS` (arguments str()-ed); returns the CompletedProcess (text output).

    threads: NUMBA_NUM_THREADS of the child (None: inherited, for end-to-end runs timed as a user runs them);
    env: extra variables for the child."""
    env = {**os.environ, **({} if threads is None else {"NUMBA_NUM_THREADS": str(threads)}), **(env or {})}
    return subprocess.run([sys.executable, "-m", "hwysim.cli", *map(str, args)], env=env, cwd=cwd,
                          capture_output=True, text=True, timeout=timeout)


def assert_one_line_error(proc, *words, prefix: str | None = None) -> str:
    """The project's bad-input contract: exit status 2, exactly one line on stderr, no traceback, every word
    in that line (and the line starting with `prefix`, e.g. "hwysim collect: error: "). Returns the line.

    proc: a subprocess.CompletedProcess, or `in_process(code, capsys)` for hwysim.cli.main called in-process.
    """
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    if prefix is not None:
        assert lines[0].startswith(prefix), (prefix, lines[0])
    for word in words:
        assert word in lines[0], (word, lines[0])
    return lines[0]


def in_process(code: int, capsys) -> subprocess.CompletedProcess:
    """The exit code of hwysim.cli.main and what it printed (capsys), shaped like a finished subprocess."""
    captured = capsys.readouterr()
    return subprocess.CompletedProcess(["hwysim"], code, captured.out, captured.err)


def wrap_angle(angle):
    """Angle(s) [rad] wrapped to [-pi, pi): a float for a float, an array for an array."""
    wrapped = np.remainder(np.asarray(angle, dtype=np.float64) + math.pi, 2.0 * math.pi) - math.pi
    return float(wrapped) if np.ndim(wrapped) == 0 else wrapped


@lru_cache(maxsize=None)
def track(name: str):
    """`train`, `eval` (hwysim.track.load_track) or `clockwise` (tests/clockwise_track.py), built once."""
    if name == "clockwise":
        from clockwise_track import clockwise_track

        return clockwise_track()
    from hwysim.track import load_track

    return load_track(name)


class _PlaceScene:
    """Wraps a policy: every episode start in environment 0 is replaced by the hand-placed scene."""

    def __init__(self, sim, policy, vehicles: dict, prepare=None):
        self.sim, self.policy, self.vehicles, self.prepare = sim, policy, vehicles, prepare

    def reset(self, env_ids) -> None:
        for e in env_ids:
            self.sim.set_vehicles(int(e), **self.vehicles)
            if self.prepare is not None:
                self.prepare(self.sim, int(e))
        self.policy.reset(env_ids)

    def act(self, obs):
        return self.policy.act(obs)


class ScriptedEgo:
    """The ego's lane commands by step of the episode (CMD_KEEP otherwise) at a fixed ACC set speed [m/s]; one
    environment (a policy for run_scripted)."""

    def __init__(self, set_speed: float, commands: dict | None = None):
        self.set_speed, self.commands, self.t = set_speed, commands or {}, 0

    def reset(self, env_ids) -> None:
        self.t = 0

    def act(self, obs):
        from hwysim.state import CMD_KEEP

        command = self.commands.get(self.t, CMD_KEEP)
        self.t += 1
        return np.array([command], np.int64), np.array([self.set_speed], np.float64)


def run_scripted(sim, policy, sinks, vehicles: dict, spec=None, prepare=None) -> None:
    """One episode in environment 0 of `sim` (n_envs = 1) through hwysim.rollout.run_episodes, its vehicles
    placed by hand (`vehicles`: the keyword arguments of BatchSim.set_vehicles). It ends as any episode does
    (collision, lap, or sim.params.max_steps). prepare(sim, env), if given, runs right after the placement
    (e.g. to set a vehicle's lane-change cooldown)."""
    from hwysim.observe import Observer
    from hwysim.rollout import EpisodeSpec, run_episodes

    assert sim.n_envs == 1
    spec = spec or EpisodeSpec(episode=0, density=0.0, behaviour_mix=(0.3, 0.5, 0.2))
    run_episodes(sim, Observer(sim), _PlaceScene(sim, policy, vehicles, prepare), [spec], 0, sinks)


def load_example(name: str):
    """examples/<name>.py, imported afresh as the module `name`."""
    spec = importlib.util.spec_from_file_location(name, REPO / "examples" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
