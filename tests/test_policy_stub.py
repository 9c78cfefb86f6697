"""ModelPolicy with a stub model of fixed outputs: how model outputs become commands, and when it decides.

Four environments decide together, so the stub's batch row k is environment k: its lane-change argmax at
future step 0 is class k (keep, left, right, transition) and its speed at step 0 is SPEEDS[k] m/s. Later
future steps say something else, so reading the wrong step shows. The decision layer is set to the plain
argmax (the paper's rule), so that every decision's class is its command.
"""

import numpy as np
import pytest
import torch

from hwysim.observe import Observer
from hwysim.sim import BatchSim
from hwysim.state import CMD_KEEP, CMD_LEFT, CMD_RIGHT
from planner.decision import DecisionSettings
from planner.normalise import Normaliser, N_FEATURES
from planner.policy import ModelPolicy

SPEEDS = np.array([-4.0, 0.0, 12.5, 31.0])  # [m/s] step-0 speed of env k; the first must be clamped to 0
NORMALISER = Normaliser(np.zeros(N_FEATURES), np.ones(N_FEATURES), speed_mean=20.0, speed_std=5.0,
                        points_scale=[10.0, 2.0], car_network_mean=30.0, car_network_std=10.0)


class FixedOutputs(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.batch_sizes = []

    def forward(self, objects, frame_mask, object_mask, images):
        B = objects.shape[0]
        self.batch_sizes.append(B)
        logits = torch.zeros(B, 5, 4)
        logits[:, :, 1] = 5.0  # left everywhere ...
        logits[torch.arange(B), 0, torch.arange(B) % 4] = 10.0  # ... except step 0: class k for row k
        speed = torch.full((B, 5), 99.0)
        speed[:, 0] = torch.as_tensor((SPEEDS[np.arange(B) % 4] - 20.0) / 5.0, dtype=torch.float32)  # normalised
        return {"lane_change": logits, "speed": speed, "bezier": torch.zeros(B, 4, 2),
                "car_network": torch.zeros(B, 21, 21)}


@pytest.fixture(scope="module")
def rollout(train_track):
    n, steps = 4, 23
    sim = BatchSim(train_track, n)
    sim.reset(np.arange(n), 5.0, seed=1)
    model = FixedOutputs()
    policy = ModelPolicy(model, NORMALISER, sim, decision_period=0.1, decision=DecisionSettings.argmax())
    policy.reset(np.arange(n))
    initial_speed = sim.ego.cmd_speed.copy()
    observer = Observer(sim)
    lanes, speeds = [], []
    for _ in range(steps):
        cmd_lane, cmd_speed = policy.act(observer.observe())
        lanes.append(cmd_lane.copy())
        speeds.append(cmd_speed.copy())
        sim.step(cmd_lane, cmd_speed)
    return {"lanes": np.array(lanes), "speeds": np.array(speeds), "model": model, "initial_speed": initial_speed,
            "policy": policy}


def test_argmax_at_step_0_becomes_the_command_transition_becomes_keep(rollout):
    lanes = rollout["lanes"]  # (steps, 4)
    assert lanes[0].tolist() == [CMD_KEEP, CMD_LEFT, CMD_RIGHT, CMD_KEEP]


def test_set_speed_is_the_step_0_speed_in_m_s_clamped_at_zero(rollout):
    assert rollout["speeds"][0] == pytest.approx(np.maximum(SPEEDS, 0.0), abs=1e-5)


def test_decisions_only_at_decision_steps(rollout):
    """Every 5 steps (0.1 s) all four environments decide; the lane command is sent only then (keep in
    between) and the set speed is held."""
    lanes, speeds, model = rollout["lanes"], rollout["speeds"], rollout["model"]
    decision = np.arange(len(lanes)) % 5 == 0
    assert model.batch_sizes == [4] * int(decision.sum())
    assert np.all(lanes[decision] == lanes[0])
    assert np.all(lanes[~decision] == CMD_KEEP)
    assert np.all(speeds == speeds[0])
    assert rollout["policy"].decision_steps == 5


def test_decision_steps_count_from_each_episode_start(train_track):
    """An environment reset at step 7 decides at its own steps 0, 5, ... (steps 7, 12, ... of the run)."""
    n = 4
    sim = BatchSim(train_track, n)
    sim.reset(np.arange(n), 5.0, seed=1)
    model = FixedOutputs()
    policy = ModelPolicy(model, NORMALISER, sim, decision_period=0.1, decision=DecisionSettings.argmax())
    policy.reset(np.arange(n))
    observer = Observer(sim)
    for t in range(18):
        if t == 7:
            sim.reset([9], [5.0], seed=1, env_ids=[2])
            policy.reset(np.array([2]))
        policy.act(observer.observe())
        sim.step(policy.cmd_lane, policy.cmd_speed)
    assert model.batch_sizes == [4, 4, 1, 3, 1, 3, 1]  # steps 0, 5, 7, 10, 12, 15, 17
