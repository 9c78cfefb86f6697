"""Collected data against the simulator: a dataset episode replayed from its (seed, episode) with the expert.

The replay runs the episode alone (collection ran 4 environments side by side) through the one rollout
loop and records, independently of the collector's sink, what the simulator and the expert did at each step.
Every stored column must equal the replay's at the same step (no step shifted), the stored events must be
those of the step that followed, consistent with the commands and the Travel Assist states, and a
ModelPolicy watching the replay must build exactly the training loader's inputs for the same rows.
"""

import numpy as np
import pytest
import torch

from expert.rule_based import ExpertPolicy
from hwysim.dataset.collect import episode_scenario
from hwysim.dataset.reader import Dataset
from hwysim.dataset.schema import END_STEPS, RAW_COLUMNS
from hwysim.observe import Observer
from hwysim.params import SimParams
from hwysim.rollout import EpisodeSpec, Sink, run_episodes
from hwysim.sim import BatchSim
from hwysim.state import (
    CMD_KEEP, EGO, EV_LC_FAILED, EV_LC_IGNORED, EV_LC_INTERRUPTED, EV_LC_REFUSED, EV_LC_REQUESTED, EV_LC_STARTED,
    EV_LC_SUCCESS, TA_FAILED, TA_INSTANTIATED, TA_INTERRUPTED, TA_NONE, TA_READY_TO_CHANGE, TA_START_MOVEMENT,
    TA_SUCCESS,
)
from helpers import track as load_track  # built once per session
from planner.data import INPUT_KEYS, PlannerData
from planner.normalise import Normaliser
from planner.policy import ModelPolicy

REPLAYED_EPISODE = 3  # in the second shard (the global row mapping is exercised too); it changes lanes


class StepRecorder(Sink):
    """Per step of environment 0, read from the simulator itself: the state before the step, the commands,
    and the events the step raised."""

    def __init__(self):
        self.before, self.events = [], []

    def before_step(self, sim, obs, cmd_lane, cmd_speed, running, steps):
        assert steps.tolist() == [len(self.before)]
        self.before.append({
            "ego_speed": float(sim.vehicles.v[0, EGO]),
            "lane_id": int(np.abs(sim.track.lane_offsets_m - sim.vehicles.d[0, EGO]).argmin()) + 1,  # under d
            "ego_moving_laterally": bool(sim.vehicles.lc_duration[0, EGO] > 0.0),
            "ta_state": int(sim.ego.ta_state[0]), "ta_dir": int(sim.ego.ta_dir[0]),
            "command": int(cmd_lane[0]), "set_speed": float(cmd_speed[0]),
            "obs": {name: np.array(getattr(obs, name)[0]) for name in RAW_COLUMNS if hasattr(obs, name)},
        })

    def after_step(self, sim, running, steps):
        self.events.append(int(sim.episodes.events[0]))


class InputRecorder(torch.nn.Module):
    """A stub planner: records the inputs of every decision and answers keep at the current speed."""

    def __init__(self):
        super().__init__()
        self.calls = []

    def forward(self, objects, frame_mask, object_mask, images):
        self.calls.append({"objects": objects.clone(), "frame_mask": frame_mask.clone(),
                           "object_mask": object_mask.clone(), "images": images.clone()})
        B = objects.shape[0]
        return {"lane_change": torch.zeros(B, 5, 4), "speed": torch.zeros(B, 5), "bezier": torch.zeros(B, 4, 2),
                "car_network": torch.zeros(B, 21, 21)}


class ExpertWatchedByModel:
    """The expert drives; a ModelPolicy with the stub model sees every observation (its commands unused)."""

    def __init__(self, expert, model_policy):
        self.expert, self.model_policy, self.decision_steps = expert, model_policy, []

    def reset(self, env_ids):
        self.expert.reset(env_ids)
        self.model_policy.reset(env_ids)

    def act(self, obs):
        if self.model_policy.steps_seen[0] % self.model_policy.decision_steps == 0:
            self.decision_steps.append(int(self.model_policy.steps_seen[0]))
        self.model_policy.act(obs)
        return self.expert.act(obs)


@pytest.fixture(scope="module")
def dataset(planner_tiny_dataset):
    return Dataset(planner_tiny_dataset)


@pytest.fixture(scope="module")
def normaliser(dataset):
    return Normaliser.fit(dataset, np.arange(len(dataset)))


@pytest.fixture(scope="module")
def replay(dataset, normaliser):
    cfg = dataset.config
    track = load_track(cfg["track"])
    params = SimParams()._replace(max_steps=cfg["steps_per_episode"])
    sim = BatchSim(track, 1, max_density_per_km=max(cfg["density_max"], 1.0), params=params)
    density, mix = episode_scenario(cfg["seed"], REPLAYED_EPISODE, cfg["density_min"], cfg["density_max"])
    recorder, stub = StepRecorder(), InputRecorder()
    policy = ExpertWatchedByModel(ExpertPolicy(sim), ModelPolicy(stub, normaliser, sim, decision_period=0.1))
    run_episodes(sim, Observer(sim), policy, [EpisodeSpec(REPLAYED_EPISODE, density, mix)], cfg["seed"], [recorder])
    return {"sim": sim, "track": track, "steps": recorder.before, "events": np.array(recorder.events),
            "stub": stub, "decision_steps": policy.decision_steps}


def episode_rows(dataset, episode):
    k = int(np.flatnonzero(dataset.episodes["episode"] == episode)[0])
    start, n = int(dataset.episodes["start_row"][k]), int(dataset.episodes["samples"][k])
    return np.arange(start, start + n), k


def test_replayed_episode_equals_the_stored_columns(dataset, replay):
    rows, k = episode_rows(dataset, REPLAYED_EPISODE)
    steps = replay["steps"]
    assert dataset.episodes["raw_steps"][k] == len(steps) == dataset.config["steps_per_episode"]
    assert rows.size == len(steps) - END_STEPS  # a timeout: only the last 2.5 s are dropped
    stored_steps = dataset.take("step", rows)
    assert np.array_equal(stored_steps, np.arange(rows.size))  # consecutive, from step 0: nothing shifted
    assert np.all(dataset.take("episode", rows) == REPLAYED_EPISODE)
    for name, (dtype, _, _) in RAW_COLUMNS.items():
        stored = dataset.take(name, rows)
        if name == "events":
            replayed = replay["events"][:rows.size]
        elif name in ("episode", "step"):
            continue
        elif name in steps[0]:
            replayed = np.array([s[name] for s in steps[:rows.size]])
        else:
            replayed = np.array([s["obs"][name] for s in steps[:rows.size]])
        replayed = replayed.astype(dtype)
        assert stored.shape == replayed.shape, name
        assert np.array_equal(stored, replayed), f"{name}: first difference at step " \
            f"{np.flatnonzero((stored != replayed).reshape(rows.size, -1).any(axis=1))[:1]}"
    commands = dataset.take("command", rows)
    assert (commands != CMD_KEEP).sum() >= 1  # the expert did request lane changes in this episode


def test_stored_events_are_consistent_with_commands_and_travel_assist_states(dataset):
    """Over every episode of the dataset: row t holds the state before step t, the command sent at t and the
    events step t raised, so the Travel Assist transition t -> t+1 explains every event bit of row t."""
    checked = {"requested": 0, "started": 0, "success": 0}
    for k in range(len(dataset.episodes["episode"])):
        start, n = int(dataset.episodes["start_row"][k]), int(dataset.episodes["samples"][k])
        rows = np.arange(start, start + n)
        state = dataset.take("ta_state", rows).astype(np.int64)
        cmd = dataset.take("command", rows).astype(np.int64)
        ev = dataset.take("events", rows).astype(np.int64)
        ta_dir = dataset.take("ta_dir", rows).astype(np.int64)
        now, nxt, c, e = state[:-1], state[1:], cmd[:-1], ev[:-1]

        def bit(b):
            return (e & int(b)) != 0

        asking = c != CMD_KEEP
        assert np.array_equal(bit(EV_LC_IGNORED), asking & (now != TA_NONE))
        assert np.array_equal(bit(EV_LC_REQUESTED) | bit(EV_LC_REFUSED), asking & (now == TA_NONE))
        assert np.array_equal(bit(EV_LC_REQUESTED), (now == TA_NONE) & (nxt == TA_INSTANTIATED))
        assert np.all(ta_dir[1:][bit(EV_LC_REQUESTED)] == c[bit(EV_LC_REQUESTED)])
        assert np.array_equal(bit(EV_LC_STARTED), (now == TA_READY_TO_CHANGE) & (nxt == TA_START_MOVEMENT))
        assert np.array_equal(bit(EV_LC_SUCCESS), (now == TA_START_MOVEMENT) & (nxt == TA_SUCCESS))
        assert np.array_equal(bit(EV_LC_INTERRUPTED), np.isin(now, [TA_READY_TO_CHANGE, TA_START_MOVEMENT])
                              & (nxt == TA_INTERRUPTED))
        assert np.array_equal(bit(EV_LC_FAILED), (now == TA_INTERRUPTED) & (nxt == TA_FAILED))
        checked["requested"] += int(bit(EV_LC_REQUESTED).sum())
        checked["started"] += int(bit(EV_LC_STARTED).sum())
        checked["success"] += int(bit(EV_LC_SUCCESS).sum())
    assert min(checked.values()) >= 1, checked  # the checks saw real lane changes


def test_model_policy_inputs_equal_the_training_loaders_for_the_same_rows(dataset, normaliser, replay):
    """ModelPolicy (closed loop, its own ring buffer and image reuse) and PlannerData (from the stored rows)
    must give the model bit-identical inputs for the same steps."""
    rows, _ = episode_rows(dataset, REPLAYED_EPISODE)
    calls, decided = replay["stub"].calls, replay["decision_steps"]
    assert decided[:3] == [0, 5, 10] and len(calls) == len(decided)
    pick = [i for i, t in enumerate(decided) if t < rows.size and (t % 25 == 0 or t < 20)]
    loader = PlannerData(dataset, rows, normaliser, replay["track"])
    batch = loader[[decided[i] for i in pick]]
    assert len(pick) > 20 and decided[pick[-1]] > 300  # past the 5 s history: every frame valid
    for key in INPUT_KEYS:
        closed_loop = torch.cat([calls[i][key] for i in pick])
        assert closed_loop.dtype == batch[key].dtype, key
        assert torch.equal(closed_loop, batch[key]), key
    assert batch["frame_mask"][0].tolist() == [True] + [False] * 5 and batch["frame_mask"][-1].all()
