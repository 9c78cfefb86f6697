"""The decision layer's right-pass cap: the expert's set-speed rule against passing on the right, read off the
ego's object list.

The expert (expert/rule_based.py, right_pass_cap) never sets a speed that would pass the nearest leader of a
lane to its left while faster than the congestion speed (the European rule, 60 km/h): it may close in on such a
leader at pass_decel (1 m/s2) until a bumper gap of pass_gap (3 m), the gap read ahead by the ACC's lag
(1 / acc_speed_gain s) while closing in, and then holds the leader's speed. A learned model's set speed does
not keep that rule exactly (its right passes per episode exceed the expert's), so with the cap on
(`--decision-right-pass-cap`) the policy's set speed is the smaller of the model's and this cap.

The same arithmetic as the expert's kernel on what the ego observes (hwysim.observe: speed, lane under the
ego's centre, object list of vehicle centres in the ego frame within 100 m), with two differences: the gap is
the ego frame's longitudinal distance, where the expert's is the arc length along the left lane scaled by the
curvature (the same on straights; tests/test_right_pass_cap.py measures the agreement on both tracks), and a
lane is the lane under a vehicle's centre.
"""
from __future__ import annotations

import numpy as np

from expert.rule_based import ExpertParams
from planner.gap_check import nearest_gaps

NO_CAP_MPS = np.inf  # no leader to the left within the sensor range


def right_pass_cap(obs, envs: np.ndarray, ego_length: float, n_lanes: int, congestion_speed: float,
                   lag_s: float, params: ExpertParams = ExpertParams()) -> np.ndarray:
    """(B,) [m/s] the highest set speed that passes none of the nearest leaders of the lanes to the ego's left,
    for environments envs (B,) of observation `obs` (all E environments); never below the congestion speed less
    params.congestion_margin (in congestion, lanes flow independently). lag_s = 1 / the ACC's speed gain."""
    objects = (obs.obj_x[envs], obs.obj_speed[envs], obs.obj_lane_id[envs], obs.obj_length[envs],
               obs.obj_valid[envs])
    lane = obs.lane_id[envs]  # (B,) 1 = rightmost
    v_ego = obs.ego_speed[envs]
    cap = np.full(envs.shape[0], NO_CAP_MPS)
    for k in range(1, n_lanes):
        gap, v_left, _, _ = nearest_gaps(lane + k, *objects, ego_length)  # lanes beyond the road: nobody
        seen = gap <= params.sensor_range
        closing = v_ego - v_left
        x = gap - params.pass_gap - np.where(closing > 0.0, closing * lag_s, 0.0)
        allowed = np.where(x >= 0.0, v_left + np.sqrt(2.0 * params.pass_decel * np.maximum(x, 0.0)),
                           v_left + x / lag_s)  # too close: fall back
        cap = np.where(seen & (allowed < cap), allowed, cap)
    return np.maximum(cap, congestion_speed - params.congestion_margin)
