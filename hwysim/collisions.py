"""Footprint overlap in road coordinates: each vehicle is a length x width rectangle along its lane.

Only vehicles close in the s-order are compared (never all pairs): for vehicle i we walk forward through
the order while the reference distance could still allow an overlap.
"""
from __future__ import annotations


from hwysim.jit import hot_kernel
from hwysim.state import (
    COLLISION_CUT_IN, COLLISION_EGO_LANE_CHANGE, COLLISION_EGO_REAR_END, COLLISION_NONE, COLLISION_REAR_ENDED,
    EGO, F_D, F_KAPPA, F_LC_COOLDOWN, F_LC_DURATION, F_LENGTH, F_S, F_WIDTH, I_COLLIDED, I_LANE, I_LANE_FROM,
    I_ORDER,
)

MIN_LANE_SCALE = 0.5  # tracks are validated so that 1 - kappa * d > 0.5 everywhere on the road
MAX_VEHICLE_LENGTH = 20.0  # [m] bound used to stop the forward walk


@hot_kernel
def footprints_overlap(vf, ref_length, i, j):
    """True if the road-frame rectangles of slots i and j overlap."""
    lateral = abs(vf[F_D, i] - vf[F_D, j])
    if lateral >= 0.5 * (vf[F_WIDTH, i] + vf[F_WIDTH, j]):
        return False
    ds = vf[F_S, j] - vf[F_S, i]
    if ds < 0.0:
        ds += ref_length
    if ds > 0.5 * ref_length:  # j is in fact behind i
        ds = ref_length - ds
    scale = 1.0 - vf[F_KAPPA, i] * 0.5 * (vf[F_D, i] + vf[F_D, j])
    return ds * scale < 0.5 * (vf[F_LENGTH, i] + vf[F_LENGTH, j])


@hot_kernel
def ego_collision_kind(vf, vi, ref_length, j, recent_cooldown, full_cooldown):
    """How the ego and slot j collided (COLLISION_*); the first two kinds are the ego's fault.

    A vehicle moving laterally into the ego's lane cut in; so did one ahead of the ego that began a lane change
    into the ego's lane less than params.cut_in_fault_time ago (its lane-change cooldown in (recent_cooldown,
    full_cooldown], recent_cooldown = lane_change_cooldown - cut_in_fault_time, full_cooldown =
    lane_change_cooldown), the ego not changing lanes: the ego got no
    fair time to open the gap. The ego moving into the other's lane changed lanes into it; otherwise whoever
    is behind ran into the one ahead.
    """
    if vf[F_LC_DURATION, j] > 0.0 and vi[I_LANE, j] != vi[I_LANE_FROM, j] and (
            vi[I_LANE, j] == vi[I_LANE, EGO] or vi[I_LANE, j] == vi[I_LANE_FROM, EGO]):
        return COLLISION_CUT_IN
    ego_changing = vf[F_LC_DURATION, EGO] > 0.0 and vi[I_LANE, EGO] != vi[I_LANE_FROM, EGO]
    if ego_changing and (vi[I_LANE, EGO] == vi[I_LANE, j] or vi[I_LANE, EGO] == vi[I_LANE_FROM, j]):
        return COLLISION_EGO_LANE_CHANGE
    ds = vf[F_S, j] - vf[F_S, EGO]
    if ds > 0.5 * ref_length:
        ds -= ref_length
    elif ds < -0.5 * ref_length:
        ds += ref_length
    cooldown = vf[F_LC_COOLDOWN, j]
    if ds > 0.0 and not ego_changing and recent_cooldown < cooldown <= full_cooldown and \
            vi[I_LANE, j] == vi[I_LANE, EGO]:
        return COLLISION_CUT_IN
    return COLLISION_EGO_REAR_END if ds > 0.0 else COLLISION_REAR_ENDED


@hot_kernel
def detect_collisions(vf, vi, ref_length, count, recent_cooldown, full_cooldown):
    """Check every close pair once. Returns (slot the ego hit or -1, its COLLISION_* kind, new traffic collisions).

    A traffic pair whose vehicles were both already counted is not counted again. recent_cooldown and
    full_cooldown [s]: see ego_collision_kind.
    """
    ego_other = -1
    ego_kind = COLLISION_NONE
    new_traffic = 0
    order = vi[I_ORDER]
    for r in range(count):
        i = order[r]
        reach = (0.5 * (vf[F_LENGTH, i] + MAX_VEHICLE_LENGTH)) / MIN_LANE_SCALE
        for step in range(1, count):
            rr = r + step
            if rr >= count:
                rr -= count
            j = order[rr]
            ds = vf[F_S, j] - vf[F_S, i]
            if ds < 0.0:
                ds += ref_length
            if ds > reach:
                break
            if not footprints_overlap(vf, ref_length, i, j):
                continue
            if i == EGO or j == EGO:
                if ego_other < 0:
                    ego_other = j if i == EGO else i
                    ego_kind = ego_collision_kind(vf, vi, ref_length, ego_other, recent_cooldown,
                                                 full_cooldown)
            elif vi[I_COLLIDED, i] == 0 or vi[I_COLLIDED, j] == 0:
                vi[I_COLLIDED, i] = 1
                vi[I_COLLIDED, j] = 1
                new_traffic += 1
    return ego_other, ego_kind, new_traffic
