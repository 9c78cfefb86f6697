"""Batched simulator state: struct-of-arrays for E environments x N vehicle slots.

Storage is four packed arrays so that the numba kernels get a handful of plain arrays (a NamedTuple of
arrays costs ~300 ns per kernel call in reference counting, see hwysim.road):

    vehicle_f (E, NF, N) float64, vehicle_i (E, NI, N) int64, env_f (E, NEF) float64, env_i (E, NEI) int64

Row r of vehicle_f[e] is one field of every vehicle of environment e (field indices F_*, I_*, EF_*, EI_*
below). Python code reads them through the named views `VehicleArrays` (E, N), `EgoArrays` (E,) and
`EpisodeArrays` (E,), which share memory with the packed arrays. Vehicle slot 0 of every environment is
the ego; slots 1..count-1 are traffic; slots >= count are unused.

Integer codes are np.int64 scalars, not Python ints: numba compiles a separate specialisation of a kernel
for every Python-int literal passed as an argument.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

EGO = np.int64(0)  # the ego's vehicle slot in every environment

# --- vehicle float fields: rows of vehicle_f[e] ---
F_S = np.int64(0)  # [m] reference-line arc length of the centre, in [0, ref_length)
F_D = np.int64(1)  # [m] lateral offset of the centre from the reference line (left +)
F_V = np.int64(2)  # [m/s] speed along the lane
F_ACCEL = np.int64(3)  # [m/s2] acceleration applied in the last step
F_LC_ELAPSED = np.int64(4)  # [s] time since the lateral motion started
F_LC_DURATION = np.int64(5)  # [s] duration of the lateral motion; 0 when not changing lanes
F_LC_COOLDOWN = np.int64(6)  # [s] time until the vehicle may decide another lane change
F_LENGTH = np.int64(7)  # [m]
F_WIDTH = np.int64(8)  # [m]
F_SPEED_FACTOR = np.int64(9)  # [-] desired speed / local limit
F_TIME_GAP = np.int64(10)  # [s] IDM time headway
F_TRAVELLED = np.int64(11)  # [m] reference-line distance driven since reset (unwrapped)
F_KAPPA = np.int64(12)  # [1/m] reference curvature at s
F_V_DESIRED = np.int64(13)  # [m/s] desired speed (traffic: factor x limit with look-ahead; ego: ACC set speed)
N_VEHICLE_F = 14
# --- vehicle integer fields: rows of vehicle_i[e] ---
I_LANE = np.int64(0)  # lane index (0 = rightmost); the target lane during a lane change
I_LANE_FROM = np.int64(1)  # origin lane during a lane change, == lane otherwise
I_BEHAVIOUR = np.int64(2)  # BEHAVIOUR_*
I_COLLIDED = np.int64(3)  # 1 once a traffic vehicle was counted in a traffic collision
I_ORDER = np.int64(4)  # order[r] = slot of the r-th vehicle by increasing s (r < count)
I_RANK = np.int64(5)  # rank[i] = position of slot i in order
N_VEHICLE_I = 6
# --- per-environment float fields: columns of env_f ---
EF_CMD_SPEED = np.int64(0)  # input: [m/s] ACC set speed
EF_TA_TIME = np.int64(1)  # [s] time in the current Travel Assist state
EF_DENSITY = np.int64(2)  # [veh/km] traffic density requested at reset
EF_INCIDENT_START = np.int64(3)  # [s] episode time at which the incident vehicle breaks down
EF_INCIDENT_END = np.int64(4)  # [s] episode time at which it drives on again
N_ENV_F = 5
# --- per-environment integer fields: columns of env_i ---
EI_CMD_LANE = np.int64(0)  # input: CMD_KEEP / CMD_LEFT / CMD_RIGHT
EI_TA_STATE = np.int64(1)  # TA_*
EI_TA_DIR = np.int64(2)  # CMD_LEFT / CMD_RIGHT of the change in progress, CMD_KEEP in None
EI_TA_ORIGIN = np.int64(3)  # lane the change started from
EI_TA_TARGET = np.int64(4)  # lane the change goes to
EI_EPISODE = np.int64(5)  # episode id
EI_COUNT = np.int64(6)  # vehicle slots in use (ego included)
EI_STEP = np.int64(7)  # steps since reset
EI_DONE = np.int64(8)  # 1 once the episode has ended (the kernel then leaves the environment alone)
EI_DONE_REASON = np.int64(9)  # DONE_*
EI_EVENTS = np.int64(10)  # EV_* bits raised in the last step
EI_COLLISION_WITH = np.int64(11)  # slot the ego collided with, -1 if none
EI_COLLISION_KIND = np.int64(12)  # COLLISION_*
EI_TRAFFIC_COLLISIONS = np.int64(13)  # traffic-with-traffic collisions so far (health figure; should be 0)
EI_INCIDENT_SLOT = np.int64(14)  # traffic slot that breaks down in this episode; 0 (the ego's slot) = none
N_ENV_I = 15

# Behaviours (vehicle behaviour)
BEHAVIOUR_EGO = np.int64(-1)
BEHAVIOUR_SLOW = np.int64(0)
BEHAVIOUR_NORMAL = np.int64(1)
BEHAVIOUR_FAST = np.int64(2)
BEHAVIOUR_NAMES = ("slow", "normal", "fast")

# Lane-change commands (ego cmd_lane) and Travel Assist directions (ego ta_dir)
CMD_KEEP = np.int64(0)
CMD_LEFT = np.int64(1)
CMD_RIGHT = np.int64(2)
CMD_NAMES = ("keep", "left", "right")

# Travel Assist states (ego ta_state), docs/concepts/ego-and-travel-assist.md
TA_NONE = np.int64(0)
TA_INSTANTIATED = np.int64(1)
TA_READY_TO_CHANGE = np.int64(2)
TA_START_MOVEMENT = np.int64(3)
TA_INTERRUPTED = np.int64(4)
TA_SUCCESS = np.int64(5)
TA_FAILED = np.int64(6)
TA_STATE_NAMES = ("none", "instantiated", "ready_to_change", "start_movement", "interrupted", "success", "failed")

# Per-step event bits (episode events)
EV_LC_REQUESTED = np.int64(1)  # a request was accepted: None -> Instantiated
EV_LC_REFUSED = np.int64(2)  # a request toward a lane that does not exist
EV_LC_IGNORED = np.int64(4)  # a request outside the None state
EV_LC_STARTED = np.int64(8)  # Ready-to-change -> Start-movement
EV_LC_INTERRUPTED = np.int64(16)
EV_LC_SUCCESS = np.int64(32)
EV_LC_FAILED = np.int64(64)
EV_COLLISION = np.int64(128)
EV_LAP = np.int64(256)
EV_TIMEOUT = np.int64(512)
EVENT_NAMES = {
    int(EV_LC_REQUESTED): "lane_change_requested",
    int(EV_LC_REFUSED): "lane_change_refused",
    int(EV_LC_IGNORED): "lane_change_ignored",
    int(EV_LC_STARTED): "lane_change_started",
    int(EV_LC_INTERRUPTED): "lane_change_interrupted",
    int(EV_LC_SUCCESS): "lane_change_succeeded",
    int(EV_LC_FAILED): "lane_change_failed",
    int(EV_COLLISION): "collision",
    int(EV_LAP): "lap_completed",
    int(EV_TIMEOUT): "step_budget_reached",
}

# Episode end reasons (episode done_reason)
DONE_RUNNING = np.int64(0)
DONE_COLLISION = np.int64(1)
DONE_LAP = np.int64(2)
DONE_TIMEOUT = np.int64(3)
DONE_NAMES = ("running", "collision", "lap", "timeout")

# Ego collision kinds (episode collision_kind); the first two are the ego's fault
COLLISION_NONE = np.int64(0)
COLLISION_EGO_REAR_END = np.int64(1)  # the ego ran into a vehicle ahead of it
COLLISION_EGO_LANE_CHANGE = np.int64(2)  # the ego moved laterally into a vehicle
COLLISION_CUT_IN = np.int64(3)  # a vehicle changing lanes moved into the ego
COLLISION_REAR_ENDED = np.int64(4)  # a vehicle behind ran into the ego
COLLISION_NAMES = ("none", "ego_rear_end", "ego_lane_change", "cut_in", "rear_ended")
EGO_FAULT_KINDS = (int(COLLISION_EGO_REAR_END), int(COLLISION_EGO_LANE_CHANGE))


class VehicleArrays(NamedTuple):
    """Named (E, N) views of vehicle_f / vehicle_i; units and meaning as the F_* / I_* fields above."""

    s: np.ndarray
    d: np.ndarray
    v: np.ndarray
    accel: np.ndarray
    lc_elapsed: np.ndarray
    lc_duration: np.ndarray
    lc_cooldown: np.ndarray
    length: np.ndarray
    width: np.ndarray
    speed_factor: np.ndarray
    time_gap: np.ndarray
    travelled: np.ndarray
    kappa: np.ndarray
    v_desired: np.ndarray
    lane: np.ndarray
    lane_from: np.ndarray
    behaviour: np.ndarray
    collided: np.ndarray
    order: np.ndarray
    rank: np.ndarray


class EgoArrays(NamedTuple):
    """Named (E,) views of the ego's command and Travel Assist state (EF_* / EI_* fields above)."""

    cmd_lane: np.ndarray
    cmd_speed: np.ndarray
    ta_state: np.ndarray
    ta_dir: np.ndarray
    ta_time: np.ndarray
    ta_origin_lane: np.ndarray
    ta_target_lane: np.ndarray


class EpisodeArrays(NamedTuple):
    """Named (E,) views of the episode bookkeeping (EI_* / EF_* fields above); key is (E,) uint64."""

    key: np.ndarray
    episode: np.ndarray
    count: np.ndarray
    step: np.ndarray
    done: np.ndarray
    done_reason: np.ndarray
    events: np.ndarray
    collision_with: np.ndarray
    collision_kind: np.ndarray
    traffic_collisions: np.ndarray
    density: np.ndarray
    incident_slot: np.ndarray
    incident_start: np.ndarray
    incident_end: np.ndarray


class PackedState(NamedTuple):
    """The storage behind the views. key: (E,) uint64 random-stream key, a hash of (seed, episode)."""

    vehicle_f: np.ndarray
    vehicle_i: np.ndarray
    env_f: np.ndarray
    env_i: np.ndarray
    key: np.ndarray


def allocate(n_envs: int, capacity: int) -> PackedState:
    vehicle_i = np.zeros((n_envs, N_VEHICLE_I, capacity), np.int64)
    vehicle_i[:, I_ORDER, :] = np.arange(capacity)
    vehicle_i[:, I_RANK, :] = np.arange(capacity)
    env_i = np.zeros((n_envs, N_ENV_I), np.int64)
    env_i[:, EI_DONE] = 1
    env_i[:, EI_COLLISION_WITH] = -1
    return PackedState(
        vehicle_f=np.zeros((n_envs, N_VEHICLE_F, capacity), np.float64),
        vehicle_i=vehicle_i,
        env_f=np.zeros((n_envs, N_ENV_F), np.float64),
        env_i=env_i,
        key=np.zeros(n_envs, np.uint64),
    )


def vehicle_views(p: PackedState) -> VehicleArrays:
    f, i = p.vehicle_f, p.vehicle_i
    return VehicleArrays(
        s=f[:, F_S], d=f[:, F_D], v=f[:, F_V], accel=f[:, F_ACCEL], lc_elapsed=f[:, F_LC_ELAPSED],
        lc_duration=f[:, F_LC_DURATION], lc_cooldown=f[:, F_LC_COOLDOWN], length=f[:, F_LENGTH],
        width=f[:, F_WIDTH], speed_factor=f[:, F_SPEED_FACTOR], time_gap=f[:, F_TIME_GAP],
        travelled=f[:, F_TRAVELLED], kappa=f[:, F_KAPPA], v_desired=f[:, F_V_DESIRED],
        lane=i[:, I_LANE], lane_from=i[:, I_LANE_FROM], behaviour=i[:, I_BEHAVIOUR], collided=i[:, I_COLLIDED],
        order=i[:, I_ORDER], rank=i[:, I_RANK],
    )


def ego_views(p: PackedState) -> EgoArrays:
    f, i = p.env_f, p.env_i
    return EgoArrays(
        cmd_lane=i[:, EI_CMD_LANE], cmd_speed=f[:, EF_CMD_SPEED], ta_state=i[:, EI_TA_STATE],
        ta_dir=i[:, EI_TA_DIR], ta_time=f[:, EF_TA_TIME], ta_origin_lane=i[:, EI_TA_ORIGIN],
        ta_target_lane=i[:, EI_TA_TARGET],
    )


def episode_views(p: PackedState) -> EpisodeArrays:
    f, i = p.env_f, p.env_i
    return EpisodeArrays(
        key=p.key, episode=i[:, EI_EPISODE], count=i[:, EI_COUNT], step=i[:, EI_STEP], done=i[:, EI_DONE],
        done_reason=i[:, EI_DONE_REASON], events=i[:, EI_EVENTS], collision_with=i[:, EI_COLLISION_WITH],
        collision_kind=i[:, EI_COLLISION_KIND], traffic_collisions=i[:, EI_TRAFFIC_COLLISIONS],
        density=f[:, EF_DENSITY], incident_slot=i[:, EI_INCIDENT_SLOT], incident_start=f[:, EF_INCIDENT_START],
        incident_end=f[:, EF_INCIDENT_END],
    )
