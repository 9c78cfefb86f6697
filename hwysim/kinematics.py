"""Per-vehicle quantities refreshed after every move: curvature, desired speed, lateral offset."""
from __future__ import annotations

import numpy as np

from hwysim.jit import hot_kernel
from hwysim.geometry import CELL_M
from hwysim.road import kappa_at, limit_ahead
from hwysim.state import (
    BEHAVIOUR_EGO, EF_CMD_SPEED, F_KAPPA, F_LC_DURATION, F_LC_ELAPSED, F_S, F_SPEED_FACTOR, F_V_DESIRED,
    I_BEHAVIOUR, I_LANE, I_LANE_FROM,
)
from hwysim.track import TrackArrays


ZONE_MARGIN_M = 20.0  # [m] a lower zone limit is planned to be reached this far before the zone start
PLAIN_SLACK = 1.0  # [m2/s2] in a plain cell the lookahead's root is at least sqrt(limit^2 + this): clear of rounding


@hot_kernel
def smoothstep5(p):
    """Quintic smoothstep 10p^3 - 15p^4 + 6p^5: zero lateral speed and acceleration at both ends.

    Symmetric, smoothstep5(1 - p) = 1 - smoothstep5(p), so a lane change can be reversed mid-way.
    """
    if p <= 0.0:
        return 0.0
    if p >= 1.0:
        return 1.0
    return p * p * p * (10.0 + p * (-15.0 + 6.0 * p))


@hot_kernel
def smoothstep5_rate(p):
    """d smoothstep5 / dp = 30 p^2 (1 - p)^2."""
    if p <= 0.0 or p >= 1.0:
        return 0.0
    q = p * (1.0 - p)
    return 30.0 * q * q


@hot_kernel
def limit_with_lookahead(zones, cells, ref_length, lookahead_brake, s):
    """Local speed limit [m/s], lowered ahead of a lower-limit zone so it is met at the zone start.

    v_allowed = min(limit here, sqrt(limit_next^2 + 2 b max(d - margin, 0))) with b = lookahead_brake [m/s2],
    d the reference distance to the next zone start and margin = ZONE_MARGIN_M, so the lower speed is reached
    a little before the sign. Written without a branch: when the next limit is not lower, the root is at least
    limit_next >= limit here (sqrt(x^2) = |x| in IEEE arithmetic), so the min is the limit here, exactly as if
    the lookahead were skipped. A branch on "next limit lower" goes one way for some vehicles and the other way
    for others, in no order the branch predictor learns over many environments; its mispredictions cost far
    more than the root (hwysim.benchmarks.kernels, stage kinematics).
    """
    limit_here, distance, limit_next = limit_ahead(zones, cells, ref_length, s)
    allowed = np.sqrt(limit_next * limit_next + 2.0 * lookahead_brake * max(distance - ZONE_MARGIN_M, 0.0))
    return min(limit_here, allowed)


def plain_cells(arrays: TrackArrays, lookahead_brake: float) -> np.ndarray:
    """(C,) int16: 1 for a cell [c, c + 1) * CELL_M that lies inside one segment and one zone and where
    limit_with_lookahead (lookahead_brake [m/s2]) is the zone's limit all along, else 0.

    In a plain cell the step reads the curvature and the limit straight from the cell's segment and zone
    (hwysim.step.move_all) instead of searching them and taking the lookahead's root, with the same values bit
    for bit: segment_index and limit_ahead stop at the cell's own segment and zone, and the root is at least
    sqrt(limit^2 + PLAIN_SLACK) there (at the cell's end, the nearest point to the next zone), so the min is
    the limit; or the next limit is not lower, and the root is at least that limit (sqrt(x^2) = |x|).
    """
    n_cells = arrays.cell_segment.shape[0]
    cell_end = (np.arange(n_cells) + 1.0) * CELL_M  # [m]
    segment, zone = arrays.cell_segment.astype(np.int64), arrays.cell_zone.astype(np.int64)
    segment_end = np.append(arrays.seg_s0[1:], np.inf)[segment]  # [m] the next segment's start
    last_zone = zone + 1 >= arrays.zone_s0.shape[0]
    zone_end = np.append(arrays.zone_s0[1:], np.inf)[zone]
    limit = arrays.zone_limit[zone]  # [m/s]
    limit_next = arrays.zone_limit[np.where(last_zone, 0, zone + 1)]  # the zone after the lap's last is zone 0
    distance = np.where(last_zone, arrays.ref_length, zone_end) - cell_end  # [m] the least within the cell
    root_squared = limit_next * limit_next + 2.0 * lookahead_brake * np.maximum(distance - ZONE_MARGIN_M, 0.0)
    no_lookahead = (limit_next >= limit) | (root_squared >= limit * limit + PLAIN_SLACK)
    return ((segment_end >= cell_end) & (zone_end >= cell_end) & no_lookahead).astype(np.int16)


@hot_kernel
def refresh_vehicle(vf, vi, ef, segs, zones, cells, ref_length, lookahead_brake, i):
    """Curvature at slot i and its desired speed (the ego's is its ACC set speed, ef[EF_CMD_SPEED]).
    hwysim.step.move_all reads a traffic vehicle's in a plain cell (plain_cells) without it: the same values."""
    s = vf[F_S, i]
    vf[F_KAPPA, i] = kappa_at(segs, cells, ref_length, s)
    if vi[I_BEHAVIOUR, i] == BEHAVIOUR_EGO:
        vf[F_V_DESIRED, i] = ef[EF_CMD_SPEED] if ef[EF_CMD_SPEED] > 0.0 else 0.0
    else:
        vf[F_V_DESIRED, i] = vf[F_SPEED_FACTOR, i] * limit_with_lookahead(zones, cells, ref_length,
                                                                        lookahead_brake, s)


@hot_kernel
def lateral_offset(vf, vi, lane_offset, i):
    """Lateral offset [m] of slot i from its lane-change state (the lane centre when not changing)."""
    target = lane_offset[vi[I_LANE, i]]
    duration = vf[F_LC_DURATION, i]
    if duration <= 0.0:
        return target
    origin = lane_offset[vi[I_LANE_FROM, i]]
    return origin + (target - origin) * smoothstep5(vf[F_LC_ELAPSED, i] / duration)


@hot_kernel
def lateral_speed(vf, vi, lane_offset, i):
    """d(d)/dt [m/s] of slot i (0 when not changing lanes)."""
    duration = vf[F_LC_DURATION, i]
    if duration <= 0.0:
        return 0.0
    delta = lane_offset[vi[I_LANE, i]] - lane_offset[vi[I_LANE_FROM, i]]
    return delta * smoothstep5_rate(vf[F_LC_ELAPSED, i] / duration) / duration
