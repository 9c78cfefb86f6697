"""expert/quality.py's figures (the bench's expert_* keys) against an independent count on scripted scenes.

Guards against figures that are computed from the wrong column, averaged over the wrong rows or mapped to the
wrong key: until this test only the keys' presence was checked. Two scripted episodes through the real rollout
loop with the expert and MetricsSink, labelled with two densities:
  A (5 veh/km)   the ego behind a 12 m/s car in the right lane: the expert goes left, passes it, returns right
                 (one left overtake, no right pass, no collision)
  B (15 veh/km)  the ego standing in the right lane, a car from behind at 30 m/s with 1 m/s2 brakes runs into
                 it (a collision, not the ego's fault)
A trace sink counts, from the simulator's state alone: the passes and on which side, the steps with the ego's
centre nearer the rightmost lane's centre than the next lane's, the mean |speed - limit| and the collision.
"""
import numpy as np
import pytest

from expert.quality import quality_figures
from expert.rule_based import ExpertPolicy
from helpers import run_scripted
from hwysim.eval_metrics import MetricsSink
from hwysim.params import SimParams
from hwysim.rollout import EpisodeSpec, Sink
from hwysim.sim import BatchSim
from hwysim.state import DONE_COLLISION, EGO_FAULT_KINDS

LIMIT = 80 / 3.6  # [m/s] the train track's first straight


class Trace(Sink):
    """Independent per-episode counts from the state (environment 0, traffic in slot 1)."""

    def __init__(self):
        self.episodes = []

    def episode_started(self, sim, env, spec):
        self.speed_diffs, self.rightmost, self.ahead, self.lane_at_pass = [], [], [], []

    def before_step(self, sim, obs, cmd_lane, cmd_speed, running, steps):
        veh, offsets = sim.vehicles, sim.arrays.lane_offset
        self.speed_diffs.append(abs(float(veh.v[0, 0]) - float(obs.speed_limit[0])))
        d = float(veh.d[0, 0])
        self.rightmost.append(abs(d - offsets[0]) < abs(d - offsets[1]))

    def after_step(self, sim, running, steps):
        veh = sim.vehicles
        if int(sim.episodes.count[0]) > 1:
            self.ahead.append(bool(veh.s[0, 0] > veh.s[0, 1]))
            self.lane_at_pass.append((int(veh.lane[0, 0]), int(veh.lane[0, 1])))

    def episode_ended(self, sim, env, spec):
        passes_left = passes_right = 0
        for k in range(1, len(self.ahead)):
            if self.ahead[k] and not self.ahead[k - 1]:  # the ego got ahead of the car at step k
                ego_lane, car_lane = self.lane_at_pass[k]
                passes_left += ego_lane > car_lane
                passes_right += ego_lane < car_lane
        kind = int(sim.episodes.collision_kind[0])
        self.episodes.append({
            "density": spec.density, "passes_left": passes_left, "passes_right": passes_right,
            "rightmost_share": float(np.mean(self.rightmost)), "speed_diff": float(np.mean(self.speed_diffs)),
            "collision": bool(sim.episodes.done_reason[0] == DONE_COLLISION),
            "ego_fault": bool(sim.episodes.done_reason[0] == DONE_COLLISION and kind in EGO_FAULT_KINDS)})


def test_expert_quality_figures_match_an_independent_count(train_track):
    params = SimParams(cut_in_share=0.0, risky_cut_in_share=0.0, competition_share=0.0, incident_share=0.0,
                       max_brake=1.0, max_steps=2500)
    sim = BatchSim(train_track, 1, max_density_per_km=15.0, params=params)
    metrics, trace = MetricsSink(sim, "expert"), Trace()

    def traffic_keeps_its_lane(sim, env):
        sim.vehicles.lc_cooldown[env, 1:] = 1.0e9

    mix = (0.3, 0.5, 0.2)
    run_scripted(sim, ExpertPolicy(sim), [metrics, trace],
                 dict(s=[100.0, 160.0], lane=[0, 0], v=[20.0, 12.0], speed_factor=[1.0, 12.0 / LIMIT]),
                 spec=EpisodeSpec(episode=0, density=5.0, behaviour_mix=mix), prepare=traffic_keeps_its_lane)
    run_scripted(sim, ExpertPolicy(sim), [metrics, trace],
                 dict(s=[100.0, 93.0], lane=[0, 0], v=[0.0, 30.0], speed_factor=[1.0, 1.5], ego_set_speed=0.0),
                 spec=EpisodeSpec(episode=1, density=15.0, behaviour_mix=mix), prepare=traffic_keeps_its_lane)
    a, b = trace.episodes
    assert (a["passes_left"], a["passes_right"], a["collision"]) == (1, 0, False)  # the scenes are as described
    assert 0.5 < a["rightmost_share"] < 1.0  # left for the pass, back right afterwards
    assert (b["passes_left"], b["passes_right"], b["collision"], b["ego_fault"]) == (0, 0, True, False)

    figures = quality_figures(metrics.episodes, (5.0, 15.0), train_track.name)
    assert figures["expert_episodes"] == 2
    assert figures["expert_overtakes_per_episode"] == pytest.approx((a["passes_left"] + b["passes_left"]) / 2)
    assert figures["expert_right_passes_per_episode_5vpkm"] == a["passes_right"] == 0
    assert figures["expert_right_passes_per_episode_15vpkm"] == b["passes_right"] == 0
    assert figures["expert_right_passes_per_episode"] == 0
    assert figures["expert_collisions_per_episode"] == pytest.approx(0.5)
    assert figures["expert_ego_fault_collisions_per_episode"] == 0.0
    assert figures["expert_rightmost_lane_share"] == pytest.approx(
        (a["rightmost_share"] + b["rightmost_share"]) / 2, abs=1e-12)
    assert figures["expert_mean_abs_speed_diff_mps"] == pytest.approx((a["speed_diff"] + b["speed_diff"]) / 2,
                                                                      rel=1e-9)
