"""The decision layer's gap check: the expert's safety condition, read off the ego's object list.

The expert (expert/rule_based.py) requests a change only when the ego's lane and the target lane both have
bumper gaps of at least safe_gap_front (8 m) to their front vehicle and safe_gap_rear (6 m) to their rear
vehicle, and a time to collision of at least ttc (3 s) to both where they close in. Those margins exceed the
Travel Assist's own check (5 m, 5 m, 2 s, done after 1 s of signalling), which is why the expert is almost
never refused. A learned model cannot see them exactly in its normalised inputs, so with the check on
(`--decision-gap-check`) the decision layer holds back a change the model votes for until the same condition
holds on what the ego observes: its speed, lane and object list (hwysim.observe; positions of vehicle centres
in the ego frame, x forward, nearest first, within 100 m). The thresholds are the expert's (ExpertParams);
nothing of the simulator's state beyond the observation is read.
"""
from __future__ import annotations

import numpy as np

from expert.rule_based import ExpertParams
from hwysim.state import CMD_LEFT

NOBODY_GAP_M = np.inf  # no vehicle seen in that direction


def nearest_gaps(lane: np.ndarray, obj_x, obj_speed, obj_lane_id, obj_length, obj_valid, ego_length: float):
    """Bumper gaps [m] and speeds [m/s] of the nearest front and rear vehicle in lane `lane` (B,) lane IDs.

    obj_* (B, K) the object list of B environments. Returns (gap_front, v_front, gap_rear, v_rear), each (B,);
    a gap is inf (and its speed 0) where nobody is seen, negative where a vehicle overlaps the ego
    lengthwise (alongside: unsafe either way)."""
    in_lane = obj_valid & (obj_lane_id == lane[:, None])  # (B, K)
    half = 0.5 * (ego_length + obj_length)  # (B, K) centre distance at which the bumpers touch [m]
    front = in_lane & (obj_x >= 0.0)
    rear = in_lane & (obj_x < 0.0)
    gap_f = np.where(front, obj_x - half, NOBODY_GAP_M)  # (B, K)
    gap_r = np.where(rear, -obj_x - half, NOBODY_GAP_M)
    rows = np.arange(lane.shape[0])
    i_f, i_r = gap_f.argmin(axis=1), gap_r.argmin(axis=1)  # (B,) nearest by bumper gap
    gap_front, gap_rear = gap_f[rows, i_f], gap_r[rows, i_r]
    v_front = np.where(np.isfinite(gap_front), obj_speed[rows, i_f], 0.0)
    v_rear = np.where(np.isfinite(gap_rear), obj_speed[rows, i_r], 0.0)
    return gap_front, v_front, gap_rear, v_rear


def lane_is_safe(v_ego, gap_front, v_front, gap_rear, v_rear, params: ExpertParams) -> np.ndarray:
    """(B,) bool: expert.rule_based.lane_is_safe on arrays (the same comparisons, an absent vehicle safe)."""
    safe = (gap_front >= params.safe_gap_front) & (gap_rear >= params.safe_gap_rear)
    safe &= ~((v_ego > v_front) & (gap_front < params.ttc * (v_ego - v_front)))
    safe &= ~((v_rear > v_ego) & (gap_rear < params.ttc * (v_rear - v_ego)))
    return safe


def change_is_clear(command: np.ndarray, obs, envs: np.ndarray, ego_length: float,
                    params: ExpertParams = ExpertParams()) -> np.ndarray:
    """(B,) bool: the expert's safety condition for a change in direction command (B,) CMD_LEFT / CMD_RIGHT
    of environments envs (B,), from their observation `obs` (hwysim.observe.Observation, all E environments).

    Both the ego's lane and the target lane must be safe, as for the expert; a target lane that does not
    exist is left to the Travel Assist (it refuses it at once, and the cool-down follows)."""
    lane = obs.lane_id[envs]
    target = np.where(command == CMD_LEFT, lane + 1, lane - 1)
    objects = (obs.obj_x[envs], obs.obj_speed[envs], obs.obj_lane_id[envs], obs.obj_length[envs],
               obs.obj_valid[envs])
    v_ego = obs.ego_speed[envs]
    clear = np.ones(envs.shape[0], bool)
    for checked in (lane, target):
        clear &= lane_is_safe(v_ego, *nearest_gaps(checked, *objects, ego_length), params)
    return clear
