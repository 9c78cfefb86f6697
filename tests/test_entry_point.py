"""The simulator's step through its machine-code entry (hwysim.jit.EntryCache): the same state as through the
numba dispatcher, a fresh lookup when an object that fixes the argument types is replaced, arguments of other
types refused rather than reinterpreted, and the plain-Python path (NUMBA_DISABLE_JIT=1) unchanged."""

import os
import subprocess
import sys

import numpy as np
import pytest

import hwysim.jit
from hwysim.gym import HighwayVectorEnv
from hwysim.gym.config import EnvConfig
from hwysim.jit import entry_point
from hwysim.sim import BatchSim
from hwysim.step import step_batch


def _started(track, n_envs=4, seed=5):
    sim = BatchSim(track, n_envs, max_density_per_km=35.0)
    sim.reset(np.arange(n_envs), np.array([8.0, 15.0, 25.0, 35.0])[:n_envs], seed=seed)
    return sim


def test_step_through_the_entry_equals_the_dispatcher(train_track):
    via_entry, via_dispatcher = _started(train_track), _started(train_track)
    for k in range(300):
        n_substeps = 1 + k % 3
        via_entry.step(n_substeps=n_substeps)
        step_batch(*via_dispatcher._kernel_args(), via_dispatcher.decision_steps, np.int64(n_substeps),
                   *via_dispatcher.scratch)
    for name, array in via_entry.snapshot().items():
        np.testing.assert_array_equal(array, via_dispatcher.snapshot()[name], err_msg=name)


def test_entry_looked_up_once_and_again_when_an_owner_is_replaced(train_track, monkeypatch):
    lookups = []
    real = hwysim.jit.entry_point

    def counting(dispatcher, args):
        lookups.append(dispatcher.py_func.__name__)
        return real(dispatcher, args)
    monkeypatch.setattr(hwysim.jit, "entry_point", counting)
    sim, reference = _started(train_track), _started(train_track)
    for _ in range(20):
        sim.step()
        reference.step()
    assert lookups == ["step_batch", "step_batch"]  # one per simulator, not one per step
    # road tables of other dtypes (int64 cells, as a benchmark might pass): a new entry, the same motion
    sim.road = sim.road._replace(cells=sim.road.cells.astype(np.int64))
    for _ in range(20):
        sim.step()
        reference.step()
    assert lookups == ["step_batch"] * 3
    np.testing.assert_array_equal(sim.state.vehicle_f, reference.state.vehicle_f)
    sim.params = sim.params._replace(idm_accel=sim.params.idm_accel)  # an equal copy: looked up again
    sim.step()
    assert lookups == ["step_batch"] * 4


def test_entry_refuses_arguments_of_other_types(train_track):
    sim = _started(train_track, n_envs=2)
    args = (*sim._kernel_args(), sim.decision_steps, np.int64(1), *sim.scratch)
    entry = entry_point(step_batch, args)
    before = sim.snapshot()
    wrong = (sim.state.vehicle_f.astype(np.float32), *args[1:])
    with pytest.raises(TypeError):
        entry(*wrong)
    for name, array in sim.snapshot().items():
        np.testing.assert_array_equal(array, before[name], err_msg=name)


def test_vector_env_decision_through_its_entry_matches_the_per_step_form():
    fused, per_step = (HighwayVectorEnv(3, EnvConfig(density_min=15.0, density_max=25.0)) for _ in range(2))
    per_step.core.fused = False
    rng = np.random.default_rng(0)
    obs_a, _ = fused.reset(seed=2)
    obs_b, _ = per_step.reset(seed=2)
    for _ in range(40):
        actions = rng.integers(0, 5, 3)
        obs_a, reward_a, *_ = fused.step(actions)
        obs_b, reward_b, *_ = per_step.step(actions)
        np.testing.assert_array_equal(reward_a, reward_b)
    for key in obs_a:
        np.testing.assert_array_equal(obs_a[key], obs_b[key], err_msg=key)
    fused.close()
    per_step.close()


def _steps_and_decisions(track) -> dict:
    """40 steps of a 2-environment simulator and 8 decisions of a 2-environment vector env: their states and
    rewards (run here, and in a NUMBA_DISABLE_JIT=1 subprocess by _NOJIT_SCRIPT)."""
    sim = BatchSim(track, 2, max_density_per_km=8.0)
    sim.reset(np.arange(2), np.array([5.0, 8.0]), seed=3)
    for _ in range(40):
        sim.step()
    envs = HighwayVectorEnv(2, EnvConfig(density_min=5.0, density_max=8.0))
    envs.reset(seed=1)
    rewards = [envs.step(np.array([k % 5, (k + 2) % 5]))[1] for k in range(8)]
    envs.close()
    return {"vehicle_f": sim.state.vehicle_f, "env_vehicle_f": envs.sim.state.vehicle_f,
            "rewards": np.array(rewards)}


_NOJIT_SCRIPT = """
import sys
import numba
import numpy as np
from hwysim.step import step_batch
from hwysim.track import load_track
assert numba.config.DISABLE_JIT and not hasattr(step_batch, "signatures")  # plain Python
sys.path.insert(0, sys.argv[2])
from test_entry_point import _steps_and_decisions
np.savez(sys.argv[1], **_steps_and_decisions(load_track("train")))
"""


def test_the_pure_python_path_still_steps(tmp_path, train_track):
    """NUMBA_DISABLE_JIT=1 (debugging in plain Python): the step and the vector env's decision have no entry to
    look up and are called as the functions they are, with the compiled path's results."""
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    tests = os.path.dirname(os.path.abspath(__file__))
    env["PYTHONPATH"] = os.path.dirname(tests) + os.pathsep + env.get("PYTHONPATH", "")
    subprocess.run([sys.executable, "-c", _NOJIT_SCRIPT, str(tmp_path / "out.npz"), tests], check=True, env=env,
                   timeout=300)
    plain = np.load(tmp_path / "out.npz")
    for name, compiled in _steps_and_decisions(train_track).items():
        np.testing.assert_array_equal(plain[name], compiled, err_msg=name)
