"""One decision of the Gymnasium environments in one numba call: the simulator's steps and the reward's
per-step terms, environment by environment.

HighwayCore.advance's plain form calls, per 20 ms step, BatchSim.step (step_batch: every environment), then
hwysim.rules' kernel and the gym's speed / lane-change term for the environments that were running: three
Python-to-numba calls and three parallel regions per step, each walking every environment's arrays again.
`advance_decision` does the same per environment inside one parallel loop: for each of the decision's steps
while the episode runs, the Travel Assist command (at the first step only, keep after), step_env, then
rules_step_env and speed_and_lane_change_env on the state it left, so an environment's arrays are walked while
they are still in cache, and a decision costs one call.

The same functions in the same order per environment, and environments are independent, so the state, the
counts and the terms are those of the plain form bit for bit (tests/test_gym_vector.py compares the two over
whole episodes). The plain form stays for recording, whose sink runs in Python after every step. What differs
is what nothing reads: the command fields of environments that were not running (the plain form writes every
environment's command before each step; a reset rewrites them), and the EV_* bits left in env_i of an
environment that ended within the decision (the plain form's later steps zero them; the decision's bits are
in `events` either way).
"""
from __future__ import annotations

from numba import njit, prange

from hwysim.gym.rules_reward import speed_and_lane_change_env
from hwysim.rules import rules_step_env
from hwysim.state import CMD_KEEP, EF_CMD_SPEED, EI_CMD_LANE, EI_DONE, EI_EVENTS
from hwysim.step import step_env


@njit(cache=True, parallel=True)
def advance_decision(vehicle_f, vehicle_i, env_f, env_i, keys, segs, zones, cells, lane_offset, ref_length, params,
                     decision_steps, n_steps, cmd_lane, cmd_speed, prev_delta, seen_step, followed_lane, longest,
                     congestion_speed, follow_range, horizon, rear_gap, rear_ttc, counts, dt, acc, events,
                     steps_taken, lane_last, leader, gap, left_leader, left_gap):
    """Up to n_steps steps of every running environment (environments in parallel).

    cmd_lane (E,) CMD_* sent at the first step (CMD_KEEP after), cmd_speed (E,) [m/s] the ACC set speed;
    prev_delta, seen_step, followed_lane, longest, counts: hwysim.rules.RuleCounter's arrays, acc (E, N_TERMS) the gym's
    terms, both accumulated; events (E,) int64 |= each step's EV_* bits; steps_taken (E,) int64 = the steps run
    (0 for an environment whose episode had ended); lane_last ... left_gap: step_batch's scratch
    (BatchSim.scratch)."""
    for e in prange(env_i.shape[0]):
        ei = env_i[e]
        taken = 0
        if ei[EI_DONE] == 0:
            vf, vi, ef = vehicle_f[e], vehicle_i[e], env_f[e]
            for k in range(n_steps):
                if ei[EI_DONE] != 0:
                    break
                ei[EI_CMD_LANE] = cmd_lane[e] if k == 0 else CMD_KEEP
                ef[EF_CMD_SPEED] = cmd_speed[e]
                ei[EI_EVENTS] = 0
                step_env(vf, vi, ef, ei, keys[e], segs, zones, cells, lane_offset, ref_length, params,
                         decision_steps, lane_last[e], leader[e], gap[e], left_leader[e], left_gap[e])
                taken += 1
                rules_step_env(vf, vi, ei, lane_offset, ref_length, prev_delta[e], seen_step[e], followed_lane[e],
                               longest[e], congestion_speed, follow_range, horizon, rear_gap, rear_ttc, counts[e])
                speed_and_lane_change_env(vf, ei, zones, cells, ref_length, dt, acc[e])
                events[e] |= ei[EI_EVENTS]
        else:
            ei[EI_EVENTS] = 0  # as step_batch leaves a finished environment
        steps_taken[e] = taken
