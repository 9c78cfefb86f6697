"""Travel Assist safety check on the strict side of its thresholds: twins that differ in one quantity.

The check (Ready-to-change, one step) needs bumper gaps >= ta_min_gap_front / _rear (5 m) and time to
collision >= ta_min_ttc (2 s), front and rear in the target lane. Every twin here puts that quantity just
below (4 m, 1.9 s) and just above (6 m, 2.1 s) the threshold, measured in the state the check reads, with
everything else equal. Scenes lie on the first straight of the train track (curvature 0), in an 80 km/h zone.
"""

import numpy as np
import pytest

from hwysim.params import SimParams
from hwysim.sim import BatchSim
from hwysim.state import (
    CMD_KEEP, CMD_LEFT, EV_LC_FAILED, EV_LC_INTERRUPTED, EV_LC_STARTED, EV_LC_SUCCESS, TA_READY_TO_CHANGE,
    TA_START_MOVEMENT,
)

P = SimParams(cut_in_share=0.0)
NEVER = 1.0e9  # [s] lane-change cooldown: traffic keeps its lane unless a test moves it
EGO_S, EGO_V = 300.0, 20.0  # [m], [m/s]
LIMIT = 80.0 / 3.6  # [m/s] the local limit
CAR_LENGTH = 4.5  # [m] set_vehicles' default
SIGNAL_STEPS = round(P.ta_signal_time / P.dt)
TRAVEL_TO_CHECK = (SIGNAL_STEPS + 1) * P.dt  # [s] from the request to the state the check reads


def half_lengths():
    return 0.5 * (P.ego_length + CAR_LENGTH)


def scene(track, car_s, car_v):
    """Ego in lane 0 at EGO_V with set speed EGO_V; one car in lane 1 at constant speed car_v."""
    sim = BatchSim(track, 1, max_density_per_km=5.0, params=P)
    sim.set_vehicles(0, s=[EGO_S, car_s], lane=[0, 1], v=[EGO_V, car_v], speed_factor=[1.0, car_v / LIMIT])
    sim.vehicles.lc_cooldown[0, 1:] = NEVER
    assert np.all(sim.vehicles.kappa[0, :2] == 0.0)
    return sim


def request_and_check(sim):
    """Request a left change and run through the safety check. Returns (gap [m], closing speed [m/s]) to the car
    in the state the check reads, and the events of the check step."""
    measured = None
    for t in range(SIGNAL_STEPS + 2):
        if int(sim.ego.ta_state[0]) == TA_READY_TO_CHANGE:  # this step runs the check on the current state
            veh = sim.vehicles
            ds = veh.s[0, 1] - veh.s[0, 0]
            measured = (abs(ds) - half_lengths(), (veh.v[0, 0] - veh.v[0, 1]) * np.sign(ds))
        sim.step(np.array([CMD_LEFT if t == 0 else CMD_KEEP]))
        if measured is not None:
            return measured[0], measured[1], int(sim.episodes.events[0])
    raise AssertionError("the Travel Assist never reached Ready-to-change")


def car_s_for(gap, ahead, car_v):
    """Initial s of the car so that the bumper gap is `gap` [m] when the check runs (both at constant speed)."""
    shift = (car_v - EGO_V) * TRAVEL_TO_CHECK
    return EGO_S + (1 if ahead else -1) * (gap + half_lengths()) - shift


@pytest.mark.parametrize("ahead", [True, False], ids=["front", "rear"])
@pytest.mark.parametrize("gap, safe", [(4.0, False), (6.0, True)])
def test_gap_twins(train_track, ahead, gap, safe):
    """Same speed (time to collision infinite): only the gap decides."""
    sim = scene(train_track, car_s_for(gap, ahead, EGO_V), EGO_V)
    measured_gap, closing, events = request_and_check(sim)
    assert measured_gap == pytest.approx(gap, abs=0.01) and abs(closing) < 1e-9
    assert bool(events & int(EV_LC_STARTED)) == safe
    assert bool(events & int(EV_LC_INTERRUPTED)) == (not safe)


@pytest.mark.parametrize("ahead", [True, False], ids=["front", "rear"])
@pytest.mark.parametrize("ttc, safe", [(1.9, False), (2.1, True)])
def test_time_to_collision_twins(train_track, ahead, ttc, safe):
    """A closing speed of 10 m/s with gaps of 19 m vs 21 m (both far above 5 m): only the TTC decides."""
    closing = 10.0
    car_v = EGO_V - closing if ahead else EGO_V + closing
    sim = scene(train_track, car_s_for(ttc * closing, ahead, car_v), car_v)
    measured_gap, measured_closing, events = request_and_check(sim)
    assert measured_closing == pytest.approx(closing, abs=1e-6)
    assert measured_gap / measured_closing == pytest.approx(ttc, abs=0.005)
    assert bool(events & int(EV_LC_STARTED)) == safe
    assert bool(events & int(EV_LC_INTERRUPTED)) == (not safe)


@pytest.mark.parametrize("progress, outcome", [(0.45, "failed"), (0.55, "success")])
def test_target_turning_unsafe_after_the_line_ends_in_success(train_track, progress, outcome):
    """The target lane turns unsafe during Start-movement: a car alongside-behind in lane 2 (3 m bumper gap,
    same speed) starts moving into lane 1. Before the ego crossed the lane line (45 % of its motion) that
    interrupts the change; after it (55 %) the change goes on and ends in Success, with no collision."""
    sim = BatchSim(train_track, 1, max_density_per_km=5.0, params=P)
    car_s = EGO_S - 3.0 - half_lengths()
    sim.set_vehicles(0, s=[EGO_S, car_s], lane=[0, 2], v=[EGO_V, EGO_V], speed_factor=[1.0, EGO_V / LIMIT])
    sim.vehicles.lc_cooldown[0, 1:] = NEVER
    events, moved_at = [], None
    for t in range(500):
        sim.step(np.array([CMD_LEFT if t == 0 else CMD_KEEP]))
        events.append(int(sim.episodes.events[0]))
        veh = sim.vehicles
        done = veh.lc_elapsed[0, 0] / max(veh.lc_duration[0, 0], 1e-12)
        if moved_at is None and sim.ego.ta_state[0] == TA_START_MOVEMENT and done >= progress - 1e-9:
            veh.lane[0, 1], veh.lane_from[0, 1] = 1, 2  # the car starts its own change into lane 1
            veh.lc_elapsed[0, 1], veh.lc_duration[0, 1] = 0.0, P.lane_change_duration
            moved_at = t
    events = np.array(events)
    assert moved_at is not None
    assert not sim.episodes.done[0]  # no collision either way
    if outcome == "failed":
        assert np.flatnonzero(events & int(EV_LC_INTERRUPTED)).tolist() == [moved_at + 1]
        assert (events & int(EV_LC_FAILED)).any() and not (events & int(EV_LC_SUCCESS)).any()
        assert sim.vehicles.lane[0, 0] == 0
    else:
        assert not (events & int(EV_LC_INTERRUPTED)).any() and not (events & int(EV_LC_FAILED)).any()
        assert (events & int(EV_LC_SUCCESS)).any()
        assert sim.vehicles.lane[0, 0] == 1
        assert sim.vehicles.lane[0, 1] == 1  # the car did move into the target lane, behind the ego


# ---------------------------------------------------------------- exactly at the thresholds
# Guards against a flipped comparison (`<=` for `<` in travel_assist.target_lane_is_safe): the twins above sit
# 1 m / 0.1 s away from the thresholds and cannot tell `>=` from `>`. The README states the check as
# "gaps >= 5 m and time to collision >= 2 s": a gap of exactly 5 m and a time to collision of exactly 2 s are
# safe, the next float below is not. Both vehicles 4 m long, on a straight (curvature 0), so that the gap the
# check computes, ds - 0.5 (4 + 4), and ta_min_ttc x closing speed are exact in floating point.
EXACT_LENGTH = 4.0  # [m] both vehicles


def check_with_exact_state(track, car_s, car_v):
    """Ego in lane 0, a car in lane 1 at car_s [m], car_v [m/s], both 4 m long. Request a left change; on the
    step that runs the safety check, set s and v to these exact values (the ego at EGO_S, EGO_V). Returns the
    events of that step."""
    sim = BatchSim(track, 1, max_density_per_km=5.0, params=P)
    sim.set_vehicles(0, s=[EGO_S, car_s], lane=[0, 1], v=[EGO_V, car_v], length=[EXACT_LENGTH] * 2,
                     speed_factor=[1.0, car_v / LIMIT])
    sim.vehicles.lc_cooldown[0, 1:] = NEVER
    for t in range(SIGNAL_STEPS + 2):
        veh = sim.vehicles
        if int(sim.ego.ta_state[0]) == TA_READY_TO_CHANGE:  # this step runs the check, before anything moves
            veh.s[0, 0], veh.v[0, 0] = EGO_S, EGO_V
            veh.s[0, 1], veh.v[0, 1] = car_s, car_v
            assert veh.kappa[0, 0] == 0.0
            sim.step(np.array([CMD_KEEP]))
            return int(sim.episodes.events[0])
        sim.step(np.array([CMD_LEFT if t == 0 else CMD_KEEP]))
    raise AssertionError("the Travel Assist never reached Ready-to-change")


def one_float_closer(x, to):
    return float(np.nextafter(x, to))


@pytest.mark.parametrize("ahead", [True, False], ids=["front", "rear"])
@pytest.mark.parametrize("exact", [True, False], ids=["exactly 5 m", "one float closer"])
def test_gap_exactly_at_the_threshold_is_safe(train_track, ahead, exact):
    assert P.ta_min_gap_front == P.ta_min_gap_rear == 5.0
    car_s = EGO_S + (9.0 if ahead else -9.0)  # 309 / 291 m: a 9 m reference distance, a 5 m bumper gap
    if not exact:
        car_s = one_float_closer(car_s, EGO_S)
    gap = abs(car_s - EGO_S) - EXACT_LENGTH  # exact in floating point (Sterbenz), as the check computes it
    assert (gap == 5.0) == exact and gap > 4.999
    events = check_with_exact_state(train_track, car_s, EGO_V)  # same speed: no time to collision
    assert bool(events & int(EV_LC_STARTED)) == exact
    assert bool(events & int(EV_LC_INTERRUPTED)) == (not exact)


@pytest.mark.parametrize("ahead", [True, False], ids=["front", "rear"])
@pytest.mark.parametrize("exact", [True, False], ids=["exactly 2 s", "one float faster"])
def test_time_to_collision_exactly_at_the_threshold_is_safe(train_track, ahead, exact):
    """Gap 10 m, closing speed 5 m/s: time to collision exactly 2 s (10 m >= 2 s x 5 m/s); with the car one
    float faster towards the ego, just below 2 s."""
    assert P.ta_min_ttc == 2.0
    car_s = EGO_S + (14.0 if ahead else -14.0)  # a 10 m bumper gap
    car_v = EGO_V - 5.0 if ahead else EGO_V + 5.0  # 15 / 25 m/s: closing at 5 m/s
    if not exact:
        car_v = one_float_closer(car_v, 0.0 if ahead else np.inf)
    closing = abs(car_v - EGO_V)  # exact, as the check computes it
    assert (closing == 5.0) == exact and closing < 5.001
    events = check_with_exact_state(train_track, car_s, car_v)
    assert bool(events & int(EV_LC_STARTED)) == exact
    assert bool(events & int(EV_LC_INTERRUPTED)) == (not exact)
