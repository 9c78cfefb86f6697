"""World poses of vehicles (x, y, heading) from their Frenet state, batched."""
from __future__ import annotations

import numpy as np
from numba import njit, prange

from hwysim.jit import hot_kernel
from hwysim.kinematics import lateral_speed
from hwysim.road import road_pose
from hwysim.state import EI_COUNT, F_D, F_S, F_V


@hot_kernel
def vehicle_pose(vf, vi, segs, cells, lane_offset, ref_length, i):
    """(x [m], y [m], heading [rad], unwrapped) of slot i; heading = lane tangent + yaw of the lateral motion."""
    x, y, tangent = road_pose(segs, cells, ref_length, vf[F_S, i], vf[F_D, i])
    v = vf[F_V, i]
    yaw = np.arctan2(lateral_speed(vf, vi, lane_offset, i), v) if v > 0.1 else 0.0
    return x, y, tangent + yaw


@njit(cache=True, parallel=True)
def vehicle_poses(vehicle_f, vehicle_i, env_i, segs, cells, lane_offset, ref_length, xs, ys, hs):
    """Fill xs, ys, hs (E, N) [m, m, rad] for every environment; unused slots stay 0."""
    for e in prange(env_i.shape[0]):
        for i in range(env_i[e, EI_COUNT]):
            xs[e, i], ys[e, i], hs[e, i] = vehicle_pose(vehicle_f[e], vehicle_i[e], segs, cells, lane_offset,
                                                        ref_length, i)
