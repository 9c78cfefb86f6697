"""ModelPolicy: the inputs it builds in closed loop, its lane-image reuse, and reproducibility."""

import numpy as np
import pytest
import torch

from hwysim.dataset.reader import Dataset
from hwysim.observe import Observer
from hwysim.sim import BatchSim
from planner.model import Planner, make_config
from planner.normalise import Normaliser
from planner.policy import FRAME_STEPS, N_FRAMES, ModelPolicy


class CheckedPolicy(ModelPolicy):
    """Compares every decision's 6 normalised images with rendering all 6 frames afresh and normalising them."""

    checked = 0
    reused = 0

    def _frame_images(self, envs, t, frame_valid, columns):
        images = super()._frame_images(envs, t, frame_valid, columns)
        fresh = self._render(columns, list(range(N_FRAMES)))
        fresh[~frame_valid] = 0
        assert images.dtype == np.float32
        assert np.array_equal(images, self.normaliser.images(fresh))
        self.checked += 1
        self.reused += int(frame_valid[:, 1:].sum())
        return images


@pytest.fixture(scope="module")
def normaliser(planner_tiny_dataset):
    ds = Dataset(planner_tiny_dataset)
    return Normaliser.fit(ds, np.arange(len(ds)))


def drive(track, normaliser, decision_period, steps, n_envs=3, policy_class=ModelPolicy):
    torch.manual_seed(0)
    model = Planner(make_config("swap_aux", "small"))
    sim = BatchSim(track, n_envs, max_density_per_km=25.0)
    sim.reset(np.arange(n_envs), np.array([5.0, 15.0, 25.0])[:n_envs], seed=3)
    policy = policy_class(model, normaliser, sim, decision_period=decision_period)
    policy.reset(np.arange(n_envs))
    observer = Observer(sim)
    speeds = []
    for _ in range(steps):
        cmd_lane, cmd_speed = policy.act(observer.observe())
        speeds.append(cmd_speed.copy())
        sim.step(cmd_lane, cmd_speed)
    return policy, sim, np.array(speeds)


def test_reused_lane_images_equal_fresh_renders(eval_track, normaliser):
    # 320 steps: past the 5 s history, so the image ring has wrapped around
    policy, _, _ = drive(eval_track, normaliser, 0.1, 320, policy_class=CheckedPolicy)
    assert FRAME_STEPS % policy.decision_steps == 0 and policy.image_ring is not None
    assert policy.checked == 64 and policy.reused > 0


def test_a_decision_period_off_the_frame_grid_renders_every_frame(eval_track, normaliser):
    policy, _, _ = drive(eval_track, normaliser, 0.3, 160, policy_class=CheckedPolicy)  # 15 steps: 50 % 15 != 0
    assert policy.image_ring is None and policy.checked == 11


def test_closed_loop_commands_are_reproducible(eval_track, normaliser):
    _, sim_a, speeds_a = drive(eval_track, normaliser, 0.1, 120)
    _, sim_b, speeds_b = drive(eval_track, normaliser, 0.1, 120)
    assert np.array_equal(speeds_a, speeds_b)
    assert np.array_equal(sim_a.state.vehicle_f, sim_b.state.vehicle_f)
    # the set speed is held between decisions (every 5 steps)
    assert np.array_equal(speeds_a[1:5], np.repeat(speeds_a[:1], 4, axis=0))
