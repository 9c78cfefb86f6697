"""Travel Assist (the ego's lane-change controller, docs/concepts/ego-and-travel-assist.md) on scripted scenarios.

    None -> Instantiated (signal ta_signal_time) -> Ready-to-change (safety check) -> Start-movement
    -> Success -> None;  unsafe -> Interrupted (back to the lane) -> Failed -> None.

The lane command is an input held by the simulator, so every test sends the request on one step and
CMD_KEEP afterwards (unless it tests repeated requests). Traffic keeps its lane (long cooldown).
"""

import numpy as np
import pytest

from hwysim.params import SimParams
from hwysim.sim import BatchSim
from hwysim.state import (
    CMD_KEEP, CMD_LEFT, CMD_RIGHT, EV_LC_FAILED, EV_LC_IGNORED, EV_LC_INTERRUPTED, EV_LC_REFUSED,
    EV_LC_REQUESTED, EV_LC_STARTED, EV_LC_SUCCESS, TA_FAILED, TA_INSTANTIATED, TA_INTERRUPTED, TA_NONE,
    TA_READY_TO_CHANGE, TA_START_MOVEMENT, TA_STATE_NAMES, TA_SUCCESS,
)

P = SimParams(cut_in_share=0.0)
NEVER = 1.0e9


def make(track, s, lane, v, **kwargs):
    sim = BatchSim(track, 1, params=P)
    sim.set_vehicles(0, s=s, lane=lane, v=v, **kwargs)
    sim.vehicles.lc_cooldown[0, 1:] = NEVER
    return sim


def drive(sim, n, commands=None, on_step=None):
    """Step n times; commands: {step index: CMD_*} (CMD_KEEP elsewhere). Returns per-step records."""
    commands = commands or {}
    rec = {"state": [], "events": [], "d": [], "lane": [], "target": [], "dir": []}
    for t in range(n):
        sim.step(np.array([commands.get(t, CMD_KEEP)]))
        rec["state"].append(int(sim.ego.ta_state[0]))
        rec["events"].append(int(sim.episodes.events[0]))
        rec["d"].append(float(sim.vehicles.d[0, 0]))
        rec["lane"].append(int(sim.vehicles.lane[0, 0]))
        rec["target"].append(int(sim.ego.ta_target_lane[0]))
        rec["dir"].append(int(sim.ego.ta_dir[0]))
        if on_step is not None:
            on_step(t, sim)
    return {k: np.array(v) for k, v in rec.items()}


def runs(states):
    """Run-length encoding [(state, steps), ...] of a state sequence."""
    out = []
    for s in states:
        if out and out[-1][0] == s:
            out[-1][1] += 1
        else:
            out.append([s, 1])
    return [(TA_STATE_NAMES[s], n) for s, n in out]


def steps_with(rec, bit):
    return np.nonzero(rec["events"] & int(bit))[0].tolist()


# ---------------------------------------------------------------- the happy path and timing

def test_clear_lane_gives_success_centred_in_the_new_lane_then_none(train_track):
    sim = make(train_track, s=[100.0], lane=[0], v=[20.0])
    rec = drive(sim, 400, {0: CMD_LEFT})
    offsets = train_track.lane_offsets_m
    signal = round(P.ta_signal_time / P.dt)
    move = round(P.ta_move_time / P.dt)
    hold = round(P.ta_result_hold / P.dt)
    assert runs(rec["state"]) == [("instantiated", signal), ("ready_to_change", 1), ("start_movement", move),
                                  ("success", hold), ("none", 400 - signal - 1 - move - hold)]
    assert steps_with(rec, EV_LC_REQUESTED) == [0]
    assert steps_with(rec, EV_LC_STARTED) == [signal + 1]  # the step after Ready-to-change
    assert len(steps_with(rec, EV_LC_SUCCESS)) == 1
    assert steps_with(rec, EV_LC_INTERRUPTED) == steps_with(rec, EV_LC_FAILED) == []
    success = np.nonzero(rec["state"] == TA_SUCCESS)[0]
    assert abs(rec["d"][success[0]] - offsets[1]) < 0.01  # centred in the new lane at Success
    assert np.all(np.abs(rec["d"][success[0]:] - offsets[1]) < 0.01)  # and stays there
    assert rec["lane"][-1] == 1 and rec["dir"][-1] == CMD_KEEP
    # a real lateral motion: monotone, over the move time, no jump
    d = rec["d"]
    assert np.all(np.diff(d) >= 0.0)
    assert np.abs(np.diff(d)).max() < 0.05
    moving = np.nonzero(np.diff(d) > 0.0)[0]
    assert (moving[-1] - moving[0] + 2) * P.dt == pytest.approx(P.ta_move_time, abs=2 * P.dt)


def test_instantiated_lasts_the_signal_time(train_track):
    for signal_time in (0.5, 1.0, 2.0):
        p = P._replace(ta_signal_time=signal_time)
        sim = BatchSim(train_track, 1, params=p)
        sim.set_vehicles(0, s=[100.0], lane=[1], v=[20.0])
        rec = drive(sim, 200, {0: CMD_RIGHT})
        n = int((rec["state"] == TA_INSTANTIATED).sum())
        assert abs(n * p.dt - signal_time) <= p.dt + 1e-9, (signal_time, n)
        assert rec["state"][n] == TA_READY_TO_CHANGE
        assert np.all(rec["d"][:n + 1] == train_track.lane_offsets_m[1])  # no lateral motion while signalling


# ---------------------------------------------------------------- requests that are not accepted

def test_requests_outside_none_are_ignored(train_track):
    sim = make(train_track, s=[100.0], lane=[1], v=[20.0])
    # request left; then right while Instantiated, left while moving, right during Success
    rec = drive(sim, 320, {0: CMD_LEFT, 10: CMD_RIGHT, 100: CMD_LEFT, 262: CMD_RIGHT})
    assert rec["state"][9] == TA_INSTANTIATED
    for t, state in ((10, TA_INSTANTIATED), (100, TA_START_MOVEMENT), (262, TA_SUCCESS)):
        assert rec["state"][t - 1] == state, TA_STATE_NAMES[rec["state"][t - 1]]
        assert rec["events"][t] & int(EV_LC_IGNORED)
        assert not rec["events"][t] & int(EV_LC_REQUESTED)
        assert rec["state"][t] == state  # state unchanged by the request
        assert rec["target"][t] == 2 and rec["dir"][t] == CMD_LEFT  # the change in progress is kept
    assert steps_with(rec, EV_LC_IGNORED) == [10, 100, 262]
    assert steps_with(rec, EV_LC_REQUESTED) == [0]
    assert rec["lane"][-1] == 2 and rec["state"][-1] == TA_NONE  # the first request went through


def test_a_held_request_is_ignored_until_none_then_accepted_again(train_track):
    """A request held on every step: accepted once, ignored through the whole change, accepted again on the
    first step the Travel Assist is back in None (a second change, to lane 2)."""
    sim = make(train_track, s=[100.0], lane=[0], v=[20.0])
    n = 400
    rec = drive(sim, n, {t: CMD_LEFT for t in range(n)})
    back_in_none = int(np.nonzero(rec["state"] == TA_NONE)[0][0])  # the first change's hold ended here
    assert rec["lane"][back_in_none] == 1
    assert steps_with(rec, EV_LC_REQUESTED) == [0, back_in_none + 1]
    assert steps_with(rec, EV_LC_IGNORED) == [t for t in range(1, n) if t != back_in_none + 1]
    assert rec["state"][back_in_none + 1] == TA_INSTANTIATED and rec["target"][back_in_none + 1] == 2
    assert rec["lane"][-1] == 2  # the second change went through as well


@pytest.mark.parametrize("lane, cmd", [(0, CMD_RIGHT), (2, CMD_LEFT)])
def test_request_toward_a_missing_lane_is_refused(train_track, lane, cmd):
    sim = make(train_track, s=[100.0], lane=[lane], v=[20.0])
    rec = drive(sim, 100, {0: cmd})
    assert rec["events"][0] & int(EV_LC_REFUSED)
    assert not rec["events"][0] & int(EV_LC_REQUESTED)
    assert np.all(rec["state"] == TA_NONE)
    assert np.all(rec["d"] == train_track.lane_offsets_m[lane])
    assert np.all(rec["dir"] == CMD_KEEP)
    assert steps_with(rec, EV_LC_REFUSED) == [0]


# ---------------------------------------------------------------- unsafe target lanes

def test_blocked_target_lane_interrupted_failed_none_ego_stays_centred(train_track):
    # a car alongside the ego in the target lane, at the same speed
    sim = make(train_track, s=[100.0, 100.0], lane=[0, 1], v=[20.0, 20.0], speed_factor=[1.0, 0.9])
    rec = drive(sim, 200, {0: CMD_LEFT})
    signal = round(P.ta_signal_time / P.dt)
    hold = round(P.ta_result_hold / P.dt)
    assert runs(rec["state"]) == [("instantiated", signal), ("ready_to_change", 1), ("interrupted", 1),
                                  ("failed", hold), ("none", 200 - signal - 2 - hold)]
    assert steps_with(rec, EV_LC_INTERRUPTED) == [signal + 1]
    assert steps_with(rec, EV_LC_FAILED) == [signal + 2]
    assert steps_with(rec, EV_LC_STARTED) == steps_with(rec, EV_LC_SUCCESS) == []
    assert np.all(rec["d"] == train_track.lane_offsets_m[0])  # never left the lane centre
    assert np.all(rec["lane"] == 0)
    assert not sim.episodes.done[0]


@pytest.mark.parametrize("where", ["ahead", "behind"])
def test_close_or_fast_closing_neighbour_makes_the_target_unsafe(train_track, where):
    """Safety check = gaps AND time to collision: a car in the target lane with enough gap but closing fast
    (a stopped car ahead, or a fast car from behind) fails the check."""
    ego_v = 20.0
    if where == "ahead":  # at the check: gap about 25 m to a standing car, TTC about 1.25 s < 2 s
        sim = make(train_track, s=[100.0, 100.0 + ego_v * P.ta_signal_time + 30.0], lane=[0, 1], v=[ego_v, 0.0],
                   speed_factor=[1.0, 0.0])
    else:  # at the check: a car about 15 m behind closing at 15 m/s, TTC about 1 s < 2 s
        sim = make(train_track, s=[100.0, 100.0 - 30.0 - 5.0 * P.ta_signal_time], lane=[0, 1], v=[ego_v, 35.0],
                   speed_factor=[1.0, 35.0 / 22.3])
    rec = drive(sim, 100, {0: CMD_LEFT})
    assert TA_START_MOVEMENT not in rec["state"]
    assert TA_INTERRUPTED in rec["state"] and TA_FAILED in rec["state"]
    assert np.all(rec["d"] == 0.0)


def test_target_lane_turning_unsafe_during_start_movement_sends_the_ego_back(train_track):
    """Ego in lane 0 moves to lane 1; a car alongside in lane 2 starts to move into lane 1 (scripted) while
    the ego is still before the lane line: Interrupted, the ego moves back, Failed, None."""
    sim = make(train_track, s=[100.0, 101.0], lane=[0, 2], v=[20.0, 20.0], speed_factor=[1.0, 0.9])
    offsets = train_track.lane_offsets_m
    cut_at = {}
    moving_steps = [0]

    def cut_in(t, sim):
        moving_steps[0] += int(sim.ego.ta_state[0] == TA_START_MOVEMENT)
        if not cut_at and moving_steps[0] == 60:  # 1.2 s into the 4 s move (30 %, d about 16 % of the way)
            veh = sim.vehicles
            veh.lane[0, 1], veh.lane_from[0, 1] = 1, 2
            veh.lc_elapsed[0, 1], veh.lc_duration[0, 1] = 0.0, P.lane_change_duration
            cut_at["t"] = t

    rec = drive(sim, 400, {0: CMD_LEFT}, on_step=cut_in)
    t_cut = cut_at["t"]
    names = runs(rec["state"])
    assert [n for n, _ in names] == ["instantiated", "ready_to_change", "start_movement", "interrupted", "failed",
                                     "none"]
    assert steps_with(rec, EV_LC_INTERRUPTED) == [t_cut + 1]
    assert len(steps_with(rec, EV_LC_FAILED)) == 1 and steps_with(rec, EV_LC_SUCCESS) == []
    d = rec["d"]
    peak = d.argmax()
    assert offsets[0] + 0.3 < d[peak] < 0.5 * (offsets[0] + offsets[1])  # moved, but never crossed the line
    assert peak in (t_cut, t_cut + 1)
    back = d[peak:]
    assert np.all(np.diff(back) <= 0.0) and np.abs(np.diff(d)).max() < 0.05  # smoothly back
    interrupted = np.nonzero(rec["state"] == TA_INTERRUPTED)[0]
    # the return takes as long as the way out (the motion is reversed)
    assert len(interrupted) == pytest.approx(t_cut - np.nonzero(rec["state"] == TA_START_MOVEMENT)[0][0] + 1, abs=2)
    failed = np.nonzero(rec["state"] == TA_FAILED)[0]
    assert np.all(d[failed[0]:] == offsets[0])  # centred in its own lane again
    assert rec["lane"][-1] == 0 and rec["state"][-1] == TA_NONE
    assert not sim.episodes.done[0]


# ---------------------------------------------------------------- all seven states

def test_every_state_is_reached_in_one_scripted_run(train_track):
    # ego in lane 1; a car alongside in lane 2 blocks a left change; lane 0 is free
    sim = make(train_track, s=[100.0, 100.0], lane=[1, 2], v=[20.0, 20.0], speed_factor=[1.0, 0.9])
    rec = drive(sim, 500, {0: CMD_LEFT, 150: CMD_RIGHT})
    seen = set(rec["state"].tolist()) | {TA_NONE}
    assert seen == {TA_NONE, TA_INSTANTIATED, TA_READY_TO_CHANGE, TA_START_MOVEMENT, TA_INTERRUPTED, TA_SUCCESS,
                    TA_FAILED}
    assert rec["state"][149] == TA_NONE  # the first attempt (left) failed and ended before the second
    assert TA_FAILED in rec["state"][:150] and TA_SUCCESS in rec["state"][150:]
    assert rec["lane"][-1] == 0 and rec["state"][-1] == TA_NONE
    assert abs(rec["d"][-1] - train_track.lane_offsets_m[0]) < 0.01
