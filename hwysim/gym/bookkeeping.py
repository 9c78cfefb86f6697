"""The vector env's per-decision bookkeeping in numba: actions to commands, the reward and the episode ends, and
the observation rows.

Each was a dozen numpy calls on (E,) arrays, about 1 us apiece whatever E: at 64 environments and two threads
they were a sixth of a decision's time, beside the simulator's kernel. The kernels do the same arithmetic in
the same order per environment (the reward's terms added left to right, float64 rounded once to float32), so
the results are those of the numpy forms bit for bit (tests/test_gym_bookkeeping.py keeps those forms as
references).
"""
from __future__ import annotations

import numpy as np
from numba import njit

from hwysim.state import DONE_COLLISION, DONE_LAP, DONE_TIMEOUT, EGO, EGO_FAULT_KINDS, F_TRAVELLED

EGO_FAULT_A, EGO_FAULT_B = EGO_FAULT_KINDS  # the two collision kinds that are the ego's fault


@njit(cache=True)
def discrete_commands(actions, offset, limit, speed_step, lowest, highest, command_of, sign_of, cmd_lane,
                      cmd_speed):
    """Discrete actions (E,) int64 (0..4) -> cmd_lane (E,) CMD_* and cmd_speed (E,) [m/s], offset (E,) [m/s]
    (set speed - local limit, kept in [lowest, highest]) updated. Returns False, changing nothing, if an action
    lies outside 0..4."""
    n_actions = command_of.shape[0]
    for e in range(actions.shape[0]):
        if actions[e] < 0 or actions[e] >= n_actions:
            return False
    for e in range(actions.shape[0]):
        a = actions[e]
        x = offset[e] + sign_of[a] * speed_step
        x = lowest if x < lowest else x
        x = highest if x > highest else x
        offset[e] = x
        cmd_lane[e] = command_of[a]
        speed = limit[e] + x
        cmd_speed[e] = speed if speed > 0.0 else 0.0
    return True


@njit(cache=True)
def decision_outcome(vehicle_f, done, done_reason, collision_kind, stepped, travelled0, speed_error, keep_right,
                     right_passes, lane_changes, w_progress, w_speed_error, w_keep_right, w_right_pass,
                     w_lane_change, w_ego_fault, w_not_ego_fault, progress, reward, terminated, truncated):
    """The decision's progress (E,) [m], reward (E,), terminated and truncated (E,) bool, written in place;
    environments not in stepped (n,) int64 get zeros and False. travelled0 (E,) [m]: the ego's distance
    before the decision; the terms (E,) as RuleMeasures.terms gives them; w_*: config.rewards."""
    progress[:] = 0.0
    for k in range(stepped.shape[0]):
        e = stepped[k]
        progress[e] = vehicle_f[e, F_TRAVELLED, EGO] - travelled0[e]
    was = np.zeros(done.shape[0], np.bool_)
    for k in range(stepped.shape[0]):
        was[stepped[k]] = True
    for e in range(done.shape[0]):
        reason = done_reason[e]
        ended = was[e] and done[e] != 0
        collision = ended and reason == DONE_COLLISION
        fault = collision_kind[e] == EGO_FAULT_A or collision_kind[e] == EGO_FAULT_B
        r = w_progress * progress[e] - w_speed_error * speed_error[e] - w_keep_right * keep_right[e]
        r = r - w_right_pass * float(right_passes[e]) - w_lane_change * float(lane_changes[e])
        r = r - w_ego_fault * (1.0 if collision and fault else 0.0)
        reward[e] = r - w_not_ego_fault * (1.0 if collision and not fault else 0.0)
        terminated[e] = ended and (reason == DONE_COLLISION or reason == DONE_LAP)
        truncated[e] = ended and reason == DONE_TIMEOUT


@njit(cache=True)
def observation_rows(ego_speed, speed_limit, lane_id, left_available, right_available, ta_state, ta_dir, ta_time,
                     ego_x, ego_y, ego_heading, set_speed, obj_speed, obj_x, obj_y, obj_lane_id, obj_length,
                     obj_valid, ego, objects, mask):
    """ego (E, 12) float32 in EGO_FIELDS' order, objects (E, K, 5) float32 in OBJECT_FIELDS' order and mask
    (E, K) int8 from the simulator's Observation fields, written in place."""
    for e in range(ego.shape[0]):
        ego[e, 0] = ego_speed[e]
        ego[e, 1] = speed_limit[e]
        ego[e, 2] = float(lane_id[e])
        ego[e, 3] = 1.0 if left_available[e] else 0.0
        ego[e, 4] = 1.0 if right_available[e] else 0.0
        ego[e, 5] = float(ta_state[e])
        ego[e, 6] = float(ta_dir[e])
        ego[e, 7] = ta_time[e]
        ego[e, 8] = ego_x[e]
        ego[e, 9] = ego_y[e]
        ego[e, 10] = ego_heading[e]
        ego[e, 11] = set_speed[e]
        for q in range(objects.shape[1]):
            objects[e, q, 0] = obj_speed[e, q]
            objects[e, q, 1] = obj_x[e, q]
            objects[e, q, 2] = obj_y[e, q]
            objects[e, q, 3] = float(obj_lane_id[e, q])
            objects[e, q, 4] = obj_length[e, q]
            mask[e, q] = 1 if obj_valid[e, q] else 0
