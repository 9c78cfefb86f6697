"""The vector env's bookkeeping kernels (hwysim/gym/bookkeeping.py) against the numpy forms they replaced, kept
here as references: on random inputs bit for bit, and over whole episodes of the vector env (rewards, ends and
observation arrays equal to the references' on the env's own state after every decision)."""

import numpy as np
import pytest

from hwysim.gym import HighwayVectorEnv
from hwysim.gym.bookkeeping import decision_outcome, discrete_commands
from hwysim.gym.config import EnvConfig, RewardWeights
from hwysim.gym.core import DISCRETE_COMMAND, DISCRETE_OFFSET_SIGN
from hwysim.state import (
    COLLISION_CUT_IN, COLLISION_EGO_LANE_CHANGE, COLLISION_EGO_REAR_END, COLLISION_NONE, COLLISION_REAR_ENDED,
    DONE_COLLISION, DONE_LAP, DONE_RUNNING, DONE_TIMEOUT, EGO, EGO_FAULT_KINDS, F_TRAVELLED,
)


# ---------------------------------------------------------------- the numpy forms
def ref_commands(actions, offset, limit, step, lowest, highest):
    offset = np.clip(offset + DISCRETE_OFFSET_SIGN[actions] * step, lowest, highest)
    return DISCRETE_COMMAND[actions], np.maximum(limit + offset, 0.0), offset


def ref_outcome(vehicle_f, done, reason, kind, stepped, travelled0, terms, w: RewardWeights):
    e = done.shape[0]
    was = np.zeros(e, bool)
    was[stepped] = True
    progress = np.where(was, vehicle_f[:, F_TRAVELLED, EGO] - travelled0, 0.0)
    ended = was & (done != 0)
    collision = ended & (reason == DONE_COLLISION)
    fault = np.isin(kind, EGO_FAULT_KINDS)
    reward = (w.progress * progress - w.speed_error * terms["speed_error_m"] - w.keep_right * terms["keep_right_s"]
              - w.right_pass * terms["right_passes"] - w.lane_change * terms["lane_changes"]
              - w.collision_ego_fault * (collision & fault) - w.collision_not_ego_fault * (collision & ~fault))
    terminated = ended & ((reason == DONE_COLLISION) | (reason == DONE_LAP))
    truncated = ended & (reason == DONE_TIMEOUT)
    return progress, reward, terminated, truncated


def ref_rows(obs, set_speed):
    ego = np.stack([obs.ego_speed, obs.speed_limit, obs.lane_id, obs.left_available, obs.right_available,
                    obs.ta_state, obs.ta_dir, obs.ta_time, obs.ego_x, obs.ego_y, obs.ego_heading, set_speed],
                   axis=1).astype(np.float32)
    objects = np.stack([obs.obj_speed, obs.obj_x, obs.obj_y, obs.obj_lane_id, obs.obj_length],
                       axis=2).astype(np.float32)
    return ego, objects, obs.obj_valid.astype(np.int8)


def _outcome(vehicle_f, done, reason, kind, stepped, travelled0, terms, w):
    e = done.shape[0]
    out = np.empty(e), np.empty(e), np.empty(e, bool), np.empty(e, bool)
    decision_outcome(vehicle_f, done, reason, kind, stepped, travelled0, terms["speed_error_m"],
                     terms["keep_right_s"], terms["right_passes"], terms["lane_changes"], w.progress, w.speed_error,
                     w.keep_right, w.right_pass, w.lane_change, w.collision_ego_fault, w.collision_not_ego_fault,
                     *out)
    return out


def _equal_bits(a, b):
    a, b = np.asarray(a), np.asarray(b)
    assert a.dtype == b.dtype and a.shape == b.shape
    assert a.tobytes() == b.tobytes()


# ---------------------------------------------------------------- random inputs
def test_discrete_commands_equal_the_numpy_form_and_refuse_bad_actions():
    rng = np.random.default_rng(0)
    for _ in range(50):
        e = int(rng.integers(1, 40))
        actions = rng.integers(0, 5, e)
        offset = rng.uniform(-12.0, 6.0, e)
        limit = rng.choice([0.0, 13.9, 27.8, 36.1], e)
        step, lowest, highest = float(rng.choice([0.5, 2.0, 5.0])), -10.0, float(rng.choice([0.0, 3.0]))
        lane, speed, new_offset = ref_commands(actions, offset, limit, step, lowest, highest)
        cmd_lane, cmd_speed, offset_k = np.zeros(e, np.int64), np.zeros(e), offset.copy()
        assert discrete_commands(actions, offset_k, limit, step, lowest, highest, DISCRETE_COMMAND,
                                 DISCRETE_OFFSET_SIGN, cmd_lane, cmd_speed)
        _equal_bits(cmd_lane, lane)
        _equal_bits(cmd_speed, speed)
        _equal_bits(offset_k, new_offset)
    for bad in (-1, 5):
        actions = np.array([1, bad, 3])
        offset, lane, speed = np.ones(3), np.full(3, 7, np.int64), np.full(3, 9.0)
        assert not discrete_commands(actions, offset, np.ones(3), 1.0, -5.0, 5.0, DISCRETE_COMMAND,
                                     DISCRETE_OFFSET_SIGN, lane, speed)
        assert (offset == 1.0).all() and (lane == 7).all() and (speed == 9.0).all()  # nothing changed


@pytest.mark.parametrize("weights", [RewardWeights(), RewardWeights(progress=0.3, speed_error=0.02, keep_right=0.7,
                                                                    right_pass=1.5, lane_change=0.25,
                                                                    collision_ego_fault=4.0,
                                                                    collision_not_ego_fault=0.5)])
def test_decision_outcome_equals_the_numpy_form(weights):
    rng = np.random.default_rng(1)
    kinds = np.array([COLLISION_NONE, COLLISION_CUT_IN, COLLISION_EGO_LANE_CHANGE, COLLISION_EGO_REAR_END,
                      COLLISION_REAR_ENDED])
    for _ in range(50):
        e = int(rng.integers(1, 40))
        vehicle_f = rng.uniform(0.0, 5000.0, (e, F_TRAVELLED + 1, 3))
        done = rng.integers(0, 2, e)
        reason = np.where(done != 0, rng.choice([DONE_COLLISION, DONE_LAP, DONE_TIMEOUT], e), DONE_RUNNING)
        kind = rng.choice(kinds, e)
        stepped = np.sort(rng.choice(e, int(rng.integers(0, e + 1)), replace=False)).astype(np.int64)
        travelled0 = vehicle_f[:, F_TRAVELLED, EGO] - rng.uniform(0.0, 4.0, e)
        terms = {"speed_error_m": rng.uniform(0.0, 3.0, e), "keep_right_s": rng.integers(0, 6, e) * 0.02,
                 "right_passes": rng.integers(0, 3, e), "lane_changes": rng.integers(0, 2, e)}
        for got, want in zip(_outcome(vehicle_f, done, reason, kind, stepped, travelled0, terms, weights),
                             ref_outcome(vehicle_f, done, reason, kind, stepped, travelled0, terms, weights)):
            _equal_bits(got, want)


# ---------------------------------------------------------------- whole episodes
def test_vector_env_bookkeeping_equals_the_numpy_forms_over_episodes():
    """Short episodes (some end by the step budget, some by a lap or a collision at the densities drawn), the
    numpy forms applied to the env's own state after each decision."""
    n = 6
    envs = HighwayVectorEnv(n, EnvConfig(density_min=10.0, density_max=40.0, episode_s=20.0))
    core = envs.core
    seen = {"ended": 0, "objects": 0}
    captured = {}
    outcome = core.outcome

    def outcome_spy(stepped, terms):
        captured["before"] = (core.sim.state.vehicle_f.copy(), core.travelled0.copy(), np.array(stepped),
                              {k: v.copy() for k, v in terms.items()})
        return outcome(stepped, terms)
    core.outcome = outcome_spy
    rng = np.random.default_rng(3)
    envs.reset(seed=4)
    for _ in range(260):
        offset0 = core.offset.copy()
        limit = core.obs.speed_limit.copy()
        resetting = envs.needs_reset.copy()  # reset at this step's start (their actions are not used)
        actions = rng.integers(0, 5, n)
        obs, reward, terminated, truncated, _ = envs.step(actions)
        lane, _, new_offset = ref_commands(actions, offset0, limit, core.config.speed_step_mps,
                                           -core.config.max_below_limit_mps, core.config.max_above_limit_mps)
        _equal_bits(core.cmd_lane[~resetting], lane[~resetting])
        _equal_bits(core.offset[~resetting], new_offset[~resetting])
        vehicle_f, travelled0, stepped, terms = captured["before"]
        ep = core.sim.episodes
        progress, ref_reward, ref_term, ref_trunc = ref_outcome(vehicle_f, ep.done, ep.done_reason,
                                                                ep.collision_kind, stepped, travelled0, terms,
                                                                core.config.rewards)
        if stepped.size and np.any(ref_term | ref_trunc):
            seen["ended"] += 1
        _equal_bits(reward, ref_reward)
        _equal_bits(terminated, ref_term)
        _equal_bits(truncated, ref_trunc)
        ego, objects, mask = ref_rows(core.obs, core.cmd_speed)
        _equal_bits(obs["ego"], ego)
        _equal_bits(obs["objects"], objects)
        _equal_bits(obs["objects_mask"], mask)
        seen["objects"] += int(mask.sum() > 0)
    assert seen["ended"] > 0 and seen["objects"] > 0
    envs.close()
