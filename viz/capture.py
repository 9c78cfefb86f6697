"""Per-step capture of the recorded environments into preallocated buffers: one numba call per step.

Everything is read from the simulator's packed state after the step (so the sink needs no copies from the
observation): the command and set speed the step used and the events it raised go to row t, and the state
it produced (the observation of step t+1) to row t+1. Row 0 is captured at the episode start; an episode of
n steps has rows 0..n, row n being the state the episode ended in (for a collision: the overlap itself).
The ego pose is hwysim.poses.vehicle_pose of slot 0 and the limit hwysim.road.limit_ahead, exactly as
hwysim.observe computes them; nothing here changes the simulation.

Why a kernel: the same in numpy (a dozen fancy-index copies plus `BatchSim.world_poses()`, whose parallel
launch alone is ~20 us on 2 threads) costs ~25 us per step, against ~60-130 us for the rollout step itself.

Buffers, with R = rows (environments recorded at a time) and capacities C (steps), CS (scene steps):
    series (R, C, N_SERIES) float64   per step: SERIES_* columns below
    pose   (R, CS, 3, N)   float32   per scene step (t % log_every == 0): x, y, heading of slots 0..N-1
"""
from __future__ import annotations

import numpy as np
from numba import njit

from hwysim.poses import vehicle_pose
from hwysim.road import limit_ahead
from hwysim.state import (
    EF_CMD_SPEED, EGO, EI_CMD_LANE, EI_COLLISION_KIND, EI_COLLISION_WITH, EI_COUNT, EI_EVENTS, EI_TA_DIR,
    EI_TA_STATE, F_S, F_V,
)

SERIES_EGO_X, SERIES_EGO_Y, SERIES_EGO_HEADING = 0, 1, 2
SERIES_EGO_SPEED, SERIES_SPEED_LIMIT, SERIES_SET_SPEED = 3, 4, 5
SERIES_TA_STATE, SERIES_TA_DIR, SERIES_COMMAND = 6, 7, 8
SERIES_EVENTS, SERIES_COLLISION_WITH, SERIES_COLLISION_KIND = 9, 10, 11
N_SERIES = 12


@njit(cache=True)
def capture(vehicle_f, vehicle_i, env_f, env_i, segs, zones, cells, lane_offset, ref_length, envs, steps,
            row_of_env, log_every, after_step, series, pose):
    """For each recorded environment envs[q] (row_of_env >= 0) at step steps[q]:
    after_step: the command / set speed / events of step t into row t, then the current state into row t+1;
    otherwise (episode start): the current state into row t.
    Returns 0, or (writing nothing) the number of rows the buffers need when they are too short."""
    needed = 0
    for q in range(envs.shape[0]):
        if row_of_env[envs[q]] >= 0:
            last = steps[q] + (1 if after_step else 0)
            if last >= series.shape[1] or last // log_every >= pose.shape[1]:
                needed = max(needed, last + 1)
    if needed:
        return needed
    for q in range(envs.shape[0]):
        e = envs[q]
        r = row_of_env[e]
        if r < 0:
            continue
        t = steps[q]
        if after_step:
            out = series[r, t]
            out[SERIES_COMMAND] = env_i[e, EI_CMD_LANE]
            out[SERIES_SET_SPEED] = env_f[e, EF_CMD_SPEED]
            out[SERIES_EVENTS] = env_i[e, EI_EVENTS]
            out[SERIES_COLLISION_WITH] = env_i[e, EI_COLLISION_WITH]
            out[SERIES_COLLISION_KIND] = env_i[e, EI_COLLISION_KIND]
            t += 1
        vf, vi = vehicle_f[e], vehicle_i[e]
        out = series[r, t]
        x, y, h = vehicle_pose(vf, vi, segs, cells, lane_offset, ref_length, EGO)
        out[SERIES_EGO_X] = x
        out[SERIES_EGO_Y] = y
        out[SERIES_EGO_HEADING] = h
        out[SERIES_EGO_SPEED] = vf[F_V, EGO]
        limit, _, _ = limit_ahead(zones, cells, ref_length, vf[F_S, EGO])
        out[SERIES_SPEED_LIMIT] = limit
        out[SERIES_TA_STATE] = env_i[e, EI_TA_STATE]
        out[SERIES_TA_DIR] = env_i[e, EI_TA_DIR]
        if t % log_every == 0:
            k = t // log_every
            pose[r, k, 0, EGO] = x
            pose[r, k, 1, EGO] = y
            pose[r, k, 2, EGO] = h
            for i in range(1, env_i[e, EI_COUNT]):
                x, y, h = vehicle_pose(vf, vi, segs, cells, lane_offset, ref_length, i)
                pose[r, k, 0, i] = x
                pose[r, k, 1, i] = y
                pose[r, k, 2, i] = h
    return 0


@njit(cache=True, nogil=True)
def capsule_points(x, y, heading, length, width, out):
    """out (M, 2, 2) float32: end points of the capsule of each vehicle (M,): a line of radius width/2 along
    the heading whose rounded ends give the full length (at least 0.05 m of line)."""
    for m in range(x.shape[0]):
        half = 0.5 * (length[m] - width[m])
        if half < 0.05:
            half = 0.05
        dx = half * np.cos(heading[m])
        dy = half * np.sin(heading[m])
        out[m, 0, 0] = x[m] - dx
        out[m, 0, 1] = y[m] - dy
        out[m, 1, 0] = x[m] + dx
        out[m, 1, 1] = y[m] + dy
