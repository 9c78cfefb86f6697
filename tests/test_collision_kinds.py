"""The two lane-change collision kinds, scripted on hand-built states: they decide "ego at fault" in Table 2.

Each scene is a lateral motion already under way (set by hand) into a car alongside. The car is placed so
that, without the lane-change rule, the longitudinal rule would give the other answer (the ego slightly
ahead of the car it changes into: "rear-ended"; the cutting car slightly ahead of the ego: "ego rear-end").
"""

import numpy as np
import pytest

from hwysim.params import SimParams
from hwysim.sim import BatchSim
from hwysim.state import (
    CMD_LEFT, COLLISION_CUT_IN, COLLISION_EGO_LANE_CHANGE, DONE_COLLISION, EGO_FAULT_KINDS, EV_COLLISION,
    TA_START_MOVEMENT,
)

P = SimParams(cut_in_share=0.0)
NEVER = 1.0e9  # [s] lane-change cooldown: traffic never decides a change of its own


def scene(track, s, lane, v):
    sim = BatchSim(track, 1, max_density_per_km=5.0, params=P)
    sim.set_vehicles(0, s=s, lane=lane, v=v)
    sim.vehicles.lc_cooldown[0, 1:] = NEVER
    return sim


def start_lateral_motion(sim, slot, to_lane, duration, progress):
    """Slot `slot` is `progress` (fraction) of the way through a `duration` [s] lateral motion to `to_lane`."""
    veh = sim.vehicles
    veh.lane_from[0, slot] = veh.lane[0, slot]
    veh.lane[0, slot] = to_lane
    veh.lc_duration[0, slot] = duration
    veh.lc_elapsed[0, slot] = progress * duration


def run_until_done(sim, steps):
    for t in range(steps):
        sim.step()
        if sim.episodes.done[0]:
            return t
    return None


@pytest.mark.parametrize("car_s", [98.0, 30.0])
def test_ego_changing_lanes_into_a_car_is_ego_lane_change_and_the_egos_fault(train_track, car_s):
    """The Travel Assist is past the lane line (60 %, no more abort) moving the ego from lane 0 to 1; a car in
    lane 1 alongside (2 m behind) is hit. The twin with the car 70 m behind has no collision."""
    sim = scene(train_track, s=[100.0, car_s], lane=[0, 1], v=[20.0, 20.0])
    start_lateral_motion(sim, 0, 1, P.ta_move_time, 0.6)
    ego = sim.ego
    ego.ta_state[0], ego.ta_dir[0], ego.ta_origin_lane[0], ego.ta_target_lane[0] = TA_START_MOVEMENT, CMD_LEFT, 0, 1
    t = run_until_done(sim, 20)
    ep = sim.episodes
    if car_s < 90.0:
        assert t is None and ep.done_reason[0] == 0
        return
    assert t is not None and t < 5
    assert ep.done_reason[0] == DONE_COLLISION and ep.events[0] & int(EV_COLLISION)
    assert ep.collision_with[0] == 1
    assert ep.collision_kind[0] == COLLISION_EGO_LANE_CHANGE
    assert int(ep.collision_kind[0]) in EGO_FAULT_KINDS


@pytest.mark.parametrize("car_s", [102.0, 180.0])
def test_car_moving_into_the_ego_is_cut_in_and_not_the_egos_fault(train_track, car_s):
    """A car in lane 1, 2 m ahead of the ego in lane 0, is 60 % through an abrupt cut-in into lane 0 and hits
    the ego. The twin with the car 80 m ahead cuts in without a collision."""
    sim = scene(train_track, s=[100.0, car_s], lane=[0, 1], v=[20.0, 20.0])
    start_lateral_motion(sim, 1, 0, P.cut_in_duration, 0.6)
    t = run_until_done(sim, 20)
    ep = sim.episodes
    if car_s > 110.0:
        assert t is None and ep.done_reason[0] == 0
        return
    assert t is not None and t < 5
    assert ep.done_reason[0] == DONE_COLLISION and ep.events[0] & int(EV_COLLISION)
    assert ep.collision_with[0] == 1
    assert ep.collision_kind[0] == COLLISION_CUT_IN
    assert int(ep.collision_kind[0]) not in EGO_FAULT_KINDS
    assert np.isclose(sim.vehicles.lc_duration[0, 1], P.cut_in_duration)  # still cutting in when it hit


@pytest.mark.parametrize("car_s", [102.0, 98.0], ids=["car 2 m ahead", "car 2 m behind"])
def test_ego_lane_change_meeting_a_cut_in_into_the_same_lane_is_the_cut_in(train_track, car_s):
    """Both vehicles move sideways at once, into one lane: the ego (Travel Assist, 60 % of its way from lane 0
    to lane 1, past the line, no abort) and a car alongside in lane 2, 60 % through a cut-in into lane 1 (lane
    competition makes exactly this). They meet in lane 1 while both still move: the kind is cut_in, not the
    ego's fault, whether the car is slightly ahead or behind.

    Guards against the order of the kind checks in hwysim/collisions.ego_collision_kind: with the ego's
    lane-change check first, this collision would be ego_lane_change, the ego's fault; every one-sided scene
    above gives the same kind in either order."""
    sim = scene(train_track, s=[100.0, car_s], lane=[0, 2], v=[20.0, 20.0])
    start_lateral_motion(sim, 0, 1, P.ta_move_time, 0.6)
    ego = sim.ego
    ego.ta_state[0], ego.ta_dir[0], ego.ta_origin_lane[0], ego.ta_target_lane[0] = TA_START_MOVEMENT, CMD_LEFT, 0, 1
    start_lateral_motion(sim, 1, 1, P.cut_in_duration, 0.6)
    t = run_until_done(sim, 50)
    ep, veh = sim.episodes, sim.vehicles
    assert t is not None and ep.done_reason[0] == DONE_COLLISION and ep.collision_with[0] == 1
    # both were still moving sideways into lane 1 when they touched
    assert veh.lc_duration[0, 0] > 0.0 and (veh.lane_from[0, 0], veh.lane[0, 0]) == (0, 1)
    assert veh.lc_duration[0, 1] > 0.0 and (veh.lane_from[0, 1], veh.lane[0, 1]) == (2, 1)
    assert ep.collision_kind[0] == COLLISION_CUT_IN
    assert int(ep.collision_kind[0]) not in EGO_FAULT_KINDS
