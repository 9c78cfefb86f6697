"""The Travel Assist lane-change controller of the ego (docs/concepts/ego-and-travel-assist.md), one environment at a time.

    None --request (lane exists)--> Instantiated --signal ta_signal_time--> Ready-to-change
    Ready-to-change --target lane safe--> Start-movement --lateral motion done--> Success --hold--> None
    Ready-to-change --unsafe--> Interrupted --> Failed --hold--> None
    Start-movement --target lane unsafe before the ego crossed the lane line--> Interrupted
        (the ego moves back to its lane) --back in lane--> Failed --hold--> None

Requests outside None are ignored (EV_LC_IGNORED); a request toward a missing lane is refused
(EV_LC_REFUSED) and the state stays None. Ready-to-change lasts one step (the safety check).
"""
from __future__ import annotations


from hwysim.jit import hot_kernel, inlined_kernel
from hwysim.neighbors import find_follower, find_leader
from hwysim.state import (
    CMD_KEEP, CMD_LEFT, EF_TA_TIME, EGO, EI_CMD_LANE, EI_TA_DIR, EI_TA_ORIGIN, EI_TA_STATE, EI_TA_TARGET,
    EV_LC_FAILED, EV_LC_IGNORED, EV_LC_INTERRUPTED, EV_LC_REFUSED, EV_LC_REQUESTED, EV_LC_STARTED,
    EV_LC_SUCCESS, F_LC_DURATION, F_LC_ELAPSED, F_V, I_LANE, I_LANE_FROM, TA_FAILED, TA_INSTANTIATED,
    TA_INTERRUPTED, TA_NONE, TA_READY_TO_CHANGE, TA_START_MOVEMENT, TA_SUCCESS,
)


@hot_kernel
def target_lane_is_safe(vf, vi, lane_offset, ref_length, params, count, target):
    """Travel Assist safety check of lane `target`: bumper gaps and time to collision, front and rear."""
    v_ego = vf[F_V, EGO]
    leader, gap_front, v_front = find_leader(vf, vi, lane_offset, ref_length, count, EGO, target)
    if leader >= 0:
        if gap_front < params.ta_min_gap_front:
            return False
        closing = v_ego - v_front
        if closing > 0.0 and gap_front < params.ta_min_ttc * closing:
            return False
    follower, gap_rear, v_rear = find_follower(vf, vi, lane_offset, ref_length, count, EGO, target)
    if follower >= 0:
        if gap_rear < params.ta_min_gap_rear:
            return False
        closing = v_rear - v_ego
        if closing > 0.0 and gap_rear < params.ta_min_ttc * closing:
            return False
    return True


@hot_kernel
def lateral_progress(vf, i):
    """Fraction [0, 1] of the lateral motion of slot i already done (0 when not changing lanes)."""
    if vf[F_LC_DURATION, i] <= 0.0:
        return 0.0
    p = vf[F_LC_ELAPSED, i] / vf[F_LC_DURATION, i]
    return 1.0 if p > 1.0 else p


@inlined_kernel
def travel_assist_step(vf, vi, ef, ei, lane_offset, ref_length, params, count):
    """Advance the Travel Assist of one environment by one step; returns the EV_* bits it raised.

    Called before the vehicles move, so a lateral motion it starts or reverses applies this step.
    """
    events = 0
    cmd = ei[EI_CMD_LANE]
    state = ei[EI_TA_STATE]
    ef[EF_TA_TIME] += params.dt
    if cmd != CMD_KEEP and state != TA_NONE:
        events |= EV_LC_IGNORED
    new_state = state

    if state == TA_NONE:
        if cmd != CMD_KEEP:
            lane = vi[I_LANE, EGO]
            target = lane + 1 if cmd == CMD_LEFT else lane - 1
            if 0 <= target < lane_offset.shape[0]:
                ei[EI_TA_DIR] = cmd
                ei[EI_TA_ORIGIN] = lane
                ei[EI_TA_TARGET] = target
                new_state = TA_INSTANTIATED
                events |= EV_LC_REQUESTED
            else:
                events |= EV_LC_REFUSED
    elif state == TA_INSTANTIATED:
        if ef[EF_TA_TIME] >= params.ta_signal_time - 1e-9:
            new_state = TA_READY_TO_CHANGE
    elif state == TA_READY_TO_CHANGE:
        target = ei[EI_TA_TARGET]
        if target_lane_is_safe(vf, vi, lane_offset, ref_length, params, count, target):
            vi[I_LANE_FROM, EGO] = vi[I_LANE, EGO]
            vi[I_LANE, EGO] = target
            vf[F_LC_ELAPSED, EGO] = 0.0
            vf[F_LC_DURATION, EGO] = params.ta_move_time
            new_state = TA_START_MOVEMENT
            events |= EV_LC_STARTED
        else:
            new_state = TA_INTERRUPTED
            events |= EV_LC_INTERRUPTED
    elif state == TA_START_MOVEMENT:
        if vf[F_LC_DURATION, EGO] <= 0.0:  # the lateral motion finished last step
            new_state = TA_SUCCESS
            events |= EV_LC_SUCCESS
        elif lateral_progress(vf, EGO) < 0.5 and not target_lane_is_safe(
                vf, vi, lane_offset, ref_length, params, count, ei[EI_TA_TARGET]):
            # abort before crossing the lane line: reverse the motion, keeping d continuous
            p = lateral_progress(vf, EGO)
            vi[I_LANE, EGO] = ei[EI_TA_ORIGIN]
            vi[I_LANE_FROM, EGO] = ei[EI_TA_TARGET]
            vf[F_LC_ELAPSED, EGO] = (1.0 - p) * vf[F_LC_DURATION, EGO]
            new_state = TA_INTERRUPTED
            events |= EV_LC_INTERRUPTED
    elif state == TA_INTERRUPTED:
        if vf[F_LC_DURATION, EGO] <= 0.0:  # back in the origin lane (or never left it)
            new_state = TA_FAILED
            events |= EV_LC_FAILED
    elif state == TA_SUCCESS or state == TA_FAILED:
        if ef[EF_TA_TIME] >= params.ta_result_hold - 1e-9:
            ei[EI_TA_DIR] = CMD_KEEP
            new_state = TA_NONE

    if new_state != state:
        ei[EI_TA_STATE] = new_state
        ef[EF_TA_TIME] = 0.0
    return events
