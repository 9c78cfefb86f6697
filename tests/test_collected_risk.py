"""Risk in COLLECTED data: scripted scenes (those of test_sim_highway_rules.py, on the train track) run through
the real collection sink (hwysim.dataset.collect.DatasetSink: raw columns, process_episode, shard and manifest
writes) and read back from disk with hwysim.dataset.reader.Dataset and `hwysim stats --json`.

- an unavoidable risky cut-in ends the episode in a `cut_in` collision, not the ego's fault; the stored samples
  stop so that nothing of the 5 s before the collision step is in the data, the episode table records the
  collision, and `hwysim stats` counts the collision episode;
- a vehicle entering the ego's target lane during its change: the stored ta_state column goes Interrupted,
  then Failed, and the stored events (those of the step that followed) say the same.

The ego is driven by a scripted policy (a command per step, a fixed set speed), so each scene is certain; a
test-side Sink reads what the simulator did at every step (not through the DatasetSink) to check the stored
columns against.
"""

import json

import numpy as np
import pytest

from hwysim.cli import main as hwysim_main
from hwysim.dataset.collect import CollectConfig, DatasetSink, prepare_output
from hwysim.dataset.reader import Dataset
from hwysim.dataset.schema import END_STEPS, N_FUTURE, PRE_COLLISION_STEPS, STEPS_PER_FUTURE
from hwysim.params import SimParams
from hwysim.rollout import EpisodeSpec, Sink
from hwysim.sim import BatchSim
from hwysim.state import (
    CMD_LEFT, COLLISION_CUT_IN, DONE_COLLISION, DONE_TIMEOUT, EGO, EGO_FAULT_KINDS, EV_COLLISION,
    EV_LC_FAILED, EV_LC_INTERRUPTED, EV_LC_REQUESTED, EV_LC_STARTED, EV_LC_SUCCESS, TA_FAILED, TA_INSTANTIATED,
    TA_INTERRUPTED, TA_READY_TO_CHANGE, TA_START_MOVEMENT, TA_SUCCESS,
)
from helpers import ScriptedEgo, run_scripted

QUIET = SimParams(cut_in_share=0.0, risky_cut_in_share=0.0, competition_share=0.0, incident_share=0.0)
NEVER = 1.0e9  # [s] a lane-change cooldown that never runs out in a test
LIMIT_80 = 80.0 / 3.6  # [m/s] the train track's limit on its first straight (s = 0 .. 700 m)


class Truth(Sink):
    """What the simulator did, step by step in environment 0: ego pose before each step, TA state, events."""

    def __init__(self):
        self.x, self.y, self.ta_state, self.events = [], [], [], []

    def before_step(self, sim, obs, cmd_lane, cmd_speed, running, steps):
        assert steps.tolist() == [len(self.x)]
        self.x.append(float(obs.ego_x[0]))
        self.y.append(float(obs.ego_y[0]))
        self.ta_state.append(int(sim.ego.ta_state[0]))

    def after_step(self, sim, running, steps):
        self.events.append(int(sim.episodes.events[0]))


def collect_scene(root, sim, policy, vehicles, prepare=None):
    """One scripted episode (id 0) written by the collector's own sink into dataset `root`; returns
    (Dataset read back from disk with verify=True, Truth)."""
    config = CollectConfig(episodes=1, steps_per_episode=sim.params.max_steps, seed=0, density_min=0.0,
                           density_max=0.0, episodes_per_shard=1)
    prepare_output(root, config, resume=False)
    summary = {"out": str(root), "units_skipped": 0, "units_written": 0, "samples": 0, "raw_steps": 0}
    sink = DatasetSink(root, config, 1, {0: 1}, summary, bar=None)
    truth = Truth()
    spec = EpisodeSpec(episode=0, density=0.0, behaviour_mix=(0.3, 0.5, 0.2), tag=0)
    run_scripted(sim, policy, [truth, sink], vehicles, spec=spec, prepare=prepare)
    sink.close()
    assert summary["units_written"] == 1
    return Dataset(root, verify=True), truth


def stats_json(root, capsys) -> dict:
    capsys.readouterr()
    assert hwysim_main(["stats", str(root), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


# ---------------------------------------------------------------- an unavoidable cut-in, collected

def late_cut_in(train_track):
    """test_sim_highway_rules.cut_in_scene, 10.5 s into the episode (so that samples remain after the trim).

    Lane 0: a car (desired 18 m/s) stuck at 12 m/s behind a 12 m/s car; its lane-change cooldown runs out at
    10.4 s, and with risky_cut_in_share = 1 its first decision after that (step 524) cuts in front of the ego,
    which closes at 10 m/s in lane 1 (set speed 22 m/s) from about 2 m bumper gap: it needs 6.25 m at 8 m/s2."""
    sim = BatchSim(train_track, 1, params=QUIET._replace(risky_cut_in_share=1.0, max_steps=2000))
    vehicles = dict(s=[138.0, 250.0, 276.5], lane=[1, 0, 0], v=[22.0, 12.0, 12.0],
                    speed_factor=[1.0, 18.0 / LIMIT_80, 12.0 / LIMIT_80], ego_set_speed=22.0)

    def prepare(sim, env):
        sim.vehicles.lc_cooldown[env, 1] = 10.4  # [s]
        sim.vehicles.lc_cooldown[env, 2] = NEVER

    return sim, ScriptedEgo(22.0), vehicles, prepare


def test_an_unavoidable_cut_in_is_stored_as_a_non_ego_fault_collision_with_its_5_s_trimmed(
        train_track, tmp_path, capsys):
    sim, policy, vehicles, prepare = late_cut_in(train_track)
    ds, truth = collect_scene(tmp_path / "data", sim, policy, vehicles, prepare)
    assert sim.episodes.done_reason[0] == DONE_COLLISION and sim.episodes.collision_with[0] == 1

    collision_step = len(truth.events) - 1  # the step whose simulation found the overlap: the episode's last
    assert truth.events[collision_step] & EV_COLLISION
    assert not any(e & EV_COLLISION for e in truth.events[:collision_step])
    assert 500 < collision_step < 600  # the cut-in decision at step 524

    # the episode table records the collision, with its kind: a cut-in, not the ego's fault
    ep = ds.episodes
    assert ep["episode"].tolist() == [0]
    assert int(ep["done_reason"][0]) == DONE_COLLISION
    assert int(ep["collision_kind"][0]) == COLLISION_CUT_IN
    assert int(ep["collision_kind"][0]) not in EGO_FAULT_KINDS
    assert int(ep["raw_steps"][0]) == collision_step + 1

    # the stored samples: steps 0 .. collision - 5 s - 2.5 s, so their futures end exactly 5 s before it
    steps = ds.column("step")
    last = collision_step - PRE_COLLISION_STEPS - END_STEPS
    assert steps.tolist() == list(range(last + 1))
    assert int(ep["samples"][0]) == len(ds) == last + 1
    assert last + N_FUTURE * STEPS_PER_FUTURE == collision_step - PRE_COLLISION_STEPS
    heading = float(ds.column("ego_heading")[-1])
    dx = truth.x[collision_step - PRE_COLLISION_STEPS] - truth.x[last]
    dy = truth.y[collision_step - PRE_COLLISION_STEPS] - truth.y[last]
    forward = np.cos(heading) * dx + np.sin(heading) * dy
    left = -np.sin(heading) * dx + np.cos(heading) * dy
    assert ds.column("future_xy")[-1, -1] == pytest.approx([forward, left], abs=1e-3)  # [m]
    assert np.all(ds.column("ego_speed") > 20.0)  # nothing of the hard braking (8 m/s2) before the crash

    # `hwysim stats` shows the collision episode
    stats = stats_json(tmp_path / "data", capsys)
    assert stats["episodes"] == 1 and stats["collision_episodes"] == 1
    assert stats["samples_raw"] == collision_step + 1 and stats["samples_processed"] == last + 1


# ---------------------------------------------------------------- an interrupted change, collected

def test_an_interrupted_lane_change_is_stored_as_interrupted_then_failed(train_track, tmp_path):
    """test_sim_highway_rules' competition scene: the ego (lane 0) commands left at step 0; a car alongside in
    lane 2 (competition_share 1, no keep-right bias) takes lane 1 while the ego signals."""
    params = QUIET._replace(competition_share=1.0, mobil_keep_right_bias=0.0, max_steps=500)
    sim = BatchSim(train_track, 1, params=params)
    vehicles = dict(s=[100.0, 104.0], lane=[0, 2], v=[20.0, 20.0], speed_factor=[1.0, 20.0 / LIMIT_80])
    ds, truth = collect_scene(tmp_path / "data", sim, ScriptedEgo(20.0, {0: CMD_LEFT}), vehicles)
    assert sim.episodes.done_reason[0] == DONE_TIMEOUT
    ep = ds.episodes
    assert int(ep["done_reason"][0]) == DONE_TIMEOUT and int(ep["raw_left_commands"][0]) == 1
    assert len(ds) == 500 - END_STEPS

    state = ds.column("ta_state").astype(np.int64)
    events = ds.column("events").astype(np.int64)
    assert state.tolist() == truth.ta_state[:len(ds)] and events.tolist() == truth.events[:len(ds)]
    assert ds.column("command")[0] == CMD_LEFT and ds.column("lane_id").tolist() == [1] * len(ds)

    # the stored states: signalling (Instantiated, Ready-to-change), then Interrupted, then Failed; never
    # moving, never a success
    interrupted = np.flatnonzero(state == TA_INTERRUPTED)
    failed = np.flatnonzero(state == TA_FAILED)
    assert interrupted.size and failed.size
    assert interrupted[0] > 1 and set(state[1:interrupted[0]].tolist()) <= {TA_INSTANTIATED, TA_READY_TO_CHANGE}
    assert state[1] == TA_INSTANTIATED
    assert failed[0] > interrupted[-1]
    assert TA_START_MOVEMENT not in state and TA_SUCCESS not in state

    # the stored events (of the step that followed each sample) agree: one request at step 0, one
    # interruption on the step into Interrupted, one failure on the step into Failed, no start, no success
    def steps_with(bit):
        return np.flatnonzero(events & bit).tolist()

    assert steps_with(EV_LC_REQUESTED) == [0]
    assert steps_with(EV_LC_INTERRUPTED) == [int(interrupted[0]) - 1]
    assert steps_with(EV_LC_FAILED) == [int(failed[0]) - 1]
    assert steps_with(EV_LC_STARTED) == [] and steps_with(EV_LC_SUCCESS) == []
    assert int(sim.vehicles.lane[0, EGO]) == 0
