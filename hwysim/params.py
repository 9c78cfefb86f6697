"""Simulator parameters: every physical constant in one frozen, numba-friendly NamedTuple.

`SimParams` is passed as-is into the numba kernels (a NamedTuple of scalars is a value type there),
so each field is a plain float or int with its unit in the comment. Defaults follow the usual
IDM/MOBIL literature (Treiber & Kesting) and the paper's public code where it says something.
"""
from __future__ import annotations

from typing import NamedTuple


class SimParams(NamedTuple):
    dt: float = 0.02  # [s] step, 50 Hz like the paper's simulator
    max_steps: int = 20_000  # [steps] episode budget (400 s)

    # --- IDM car following (traffic) ---
    idm_accel: float = 1.5  # [m/s2] maximum acceleration a
    idm_comfort_brake: float = 2.0  # [m/s2] comfortable deceleration b
    idm_min_gap: float = 2.0  # [m] jam distance s0 (bumper to bumper)
    idm_delta: float = 4.0  # [-] free-road exponent (only 4 is used: evaluated as x*x*x*x)
    max_brake: float = 9.0  # [m/s2] physical braking limit of every vehicle
    zone_lookahead_brake: float = 1.0  # [m/s2] deceleration used to meet a lower limit at a zone start
    congestion_speed: float = 60.0 / 3.6  # [m/s] European rule: no passing on the right above this speed
    # (of the leader in the left lane); at or below it lanes flow independently

    # --- incidents: a broken-down vehicle (the bottleneck that makes queues at high density) ---
    incident_share: float = 0.35  # [-] share of episodes in which one traffic vehicle breaks down
    incident_start_max: float = 60.0  # [s] it breaks down at a time uniform in [0, incident_start_max]
    incident_duration_min: float = 60.0  # [s] and stands still (hazard lights) for a uniform duration
    incident_duration_max: float = 180.0  # [s]   in [incident_duration_min, incident_duration_max]
    incident_zone: float = 250.0  # [m] traffic this far behind it, in every lane, slows down (rubbernecking)
    incident_pass_speed: float = 30.0 / 3.6  # [m/s] desired-speed cap in the incident zone

    # --- behaviours: desired speed = factor x local limit, factor ~ N(base, spread) ---
    factor_slow: float = 0.70  # [-]
    factor_normal: float = 0.88  # [-]
    factor_fast: float = 1.05  # [-]
    factor_spread: float = 0.04  # [-] standard deviation, clipped at +/- 2 sigma
    time_gap_slow: float = 1.8  # [s] IDM time headway T
    time_gap_normal: float = 1.5  # [s]
    time_gap_fast: float = 1.1  # [s]
    truck_share: float = 0.10  # [-] share of traffic that are trucks (always `slow`)

    # --- MOBIL lane changes (traffic) ---
    decision_period: float = 0.5  # [s] each vehicle reconsiders its lane this often (staggered by index)
    mobil_politeness: float = 0.2  # [-] p
    mobil_threshold: float = 0.2  # [m/s2] incentive threshold
    mobil_keep_right_bias: float = 0.3  # [m/s2] added against left changes and for right changes
    mobil_safe_brake: float = 3.0  # [m/s2] largest deceleration a change may impose on the new follower
    mobil_min_gap: float = 3.0  # [m] bumper-to-bumper gap needed front and rear
    lane_change_duration: float = 3.5  # [s] lateral motion of a normal traffic lane change
    lane_change_cooldown: float = 6.0  # [s] minimum time between two changes of one vehicle

    # --- abrupt cut-ins (a share of traffic lane-change decisions) ---
    cut_in_share: float = 0.05  # [-] probability that a decision uses the abrupt rules below
    cut_in_safe_brake: float = 6.0  # [m/s2]
    cut_in_min_gap: float = 1.0  # [m]
    cut_in_duration: float = 1.5  # [s]

    # --- risk for the ego (hwysim.mobil): risky cut-ins in front of it, competition for its target lane ---
    risky_cut_in_share: float = 0.008  # [-] probability that an eligible decision cuts in just ahead of the ego
    risky_cut_in_max_gap: float = 8.0  # [m] eligible when the ego is at most this bumper gap behind
    risky_cut_in_duration: float = 1.0  # [s] lateral motion of a risky cut-in (late and fast)
    cut_in_fault_time: float = 3.0  # [s] a collision this soon after a vehicle began moving into the ego's
    # lane counts as that vehicle's cut-in (not the ego's fault), even once its lateral motion is over
    competition_share: float = 0.30  # [-] probability that a decision near the ego takes the ego's target lane
    competition_range: float = 30.0  # [m] reference distance from the ego within which traffic competes

    # --- ego ACC (longitudinal) ---
    acc_time_gap: float = 1.5  # [s]
    acc_min_gap: float = 3.0  # [m]
    acc_max_accel: float = 2.0  # [m/s2]
    acc_comfort_brake: float = 3.0  # [m/s2] used to reach a lower set speed
    acc_max_brake: float = 8.0  # [m/s2] hard braking when the gap demands it
    acc_speed_gain: float = 0.5  # [1/s] speed-error gain
    ego_length: float = 4.7  # [m]
    ego_width: float = 1.85  # [m]

    # --- Travel Assist (ego lane changes) ---
    ta_signal_time: float = 1.0  # [s] signalling in Instantiated before the safety check
    ta_move_time: float = 4.0  # [s] lateral motion of the ego
    ta_result_hold: float = 0.5  # [s] Success / Failed stay visible before None
    ta_min_gap_front: float = 5.0  # [m] target-lane leader gap (bumper to bumper)
    ta_min_gap_rear: float = 5.0  # [m] target-lane follower gap
    ta_min_ttc: float = 2.0  # [s] time to collision front and rear in the target lane


def validate_params(params: SimParams) -> None:
    """Raise ValueError (one line) for physically meaningless settings."""
    for name, value in params._asdict().items():
        if name == "max_steps":
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"max_steps must be a positive integer, got {value!r}")
            continue
        if not isinstance(value, (int, float)) or value != value:
            raise ValueError(f"{name} must be a number, got {value!r}")
        if name in ("cut_in_share", "truck_share", "mobil_politeness", "factor_spread", "mobil_keep_right_bias",
                    "incident_share", "risky_cut_in_share", "competition_share"):
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {value}")
        elif value <= 0.0:
            raise ValueError(f"{name} must be > 0, got {value}")
    if params.incident_duration_max < params.incident_duration_min:
        raise ValueError(f"incident_duration_max must be >= incident_duration_min ({params.incident_duration_min}), "
                         f"got {params.incident_duration_max}")
    if params.cut_in_fault_time >= params.lane_change_cooldown:
        raise ValueError(f"cut_in_fault_time must be < lane_change_cooldown ({params.lane_change_cooldown} s), "
                         f"got {params.cut_in_fault_time}")
    if params.decision_period < params.dt:
        raise ValueError(f"decision_period must be >= dt ({params.dt} s), got {params.decision_period}")
