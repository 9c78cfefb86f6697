"""`EpisodeTrace`: everything one recording shows, as numpy arrays (filled by RerunSink or a dataset replay).

Three rates, each with its own index into the per-step arrays:

    T  steps      every simulated step of the episode (time series, events, commands)
    S  scene      the steps whose top-down scene is logged (every `log_every`-th step)
    I  image      the steps whose lane-ID image is logged (every LANE_IMAGE_EVERY_STEPS-th step, 5 Hz)

Vehicles come in one of two layouts:
    fixed slots   (the simulator) veh_* (S, N) poses of slots 0..N-1 (slot 0 = ego, all valid all episode);
                  veh_length / veh_width / veh_class (N,) constant for the episode
    object lists  (a dataset replay) veh_* (S, K) with veh_valid (S, K); veh_length / veh_width / veh_class
                  (S, K); the ego's pose is ego_x / ego_y / ego_heading only (no slot 0 in veh_*)
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class EpisodeTrace:
    episode: int
    dt: float  # [s] step length
    # ---- per step (T,) ----
    step: np.ndarray  # int64 step index in the episode
    ego_x: np.ndarray  # [m] world
    ego_y: np.ndarray  # [m] world
    ego_heading: np.ndarray  # [rad] world, CCW from +x
    ego_speed: np.ndarray  # [m/s]
    speed_limit: np.ndarray  # [m/s] local limit
    set_speed: np.ndarray  # [m/s] the policy's speed set-point
    ta_state: np.ndarray  # TA_*
    ta_dir: np.ndarray  # CMD_* of the change in progress
    command: np.ndarray  # CMD_* lane-change command issued at the step
    events: np.ndarray  # EV_* bits raised by the step (the step that followed the observation)
    collision_with: np.ndarray  # slot the ego collided with at the step, -1 if none
    collision_kind: np.ndarray  # COLLISION_*
    # ---- scene steps (S,) ----
    scene_rows: np.ndarray  # int64 (S,) rows into the per-step arrays
    veh_x: np.ndarray  # (S, N|K) [m] world centres
    veh_y: np.ndarray
    veh_heading: np.ndarray  # (S, N|K) [rad]
    veh_length: np.ndarray  # (N,) fixed slots, (S, K) object lists [m]
    veh_width: np.ndarray  # (N,) or (S, K) [m]
    veh_class: np.ndarray  # (N,) or (S, K) traffic class id (behaviour code, 3 = unknown)
    veh_valid: np.ndarray | None = None  # None: fixed slots; (S, K) bool: object lists
    future_xy: np.ndarray | None = None  # (S, 5, 2) [m] predicted ego positions in the ego frame at the step
    future_valid: np.ndarray | None = None  # (S,) bool: predictions given at that scene step
    # ---- image steps (I,) ----
    image_rows: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    obj_x: np.ndarray | None = None  # (I, K) [m] ego frame, forward
    obj_y: np.ndarray | None = None  # (I, K) [m] ego frame, left
    obj_length: np.ndarray | None = None  # (I, K) [m]
    obj_valid: np.ndarray | None = None  # (I, K) bool
    ego_length: float = 4.7  # [m]
    ego_width: float = 1.85  # [m]
    # ---- episode ----
    done_reason: int = 0  # DONE_* (0: the trace ends without an end, e.g. a cut dataset episode)
    meta: dict = field(default_factory=dict)  # shown in /info: track, seed, policy, density, mix, ...
    notes: list = field(default_factory=list)  # extra (row, level, text) entries for the event log

    @property
    def fixed_slots(self) -> bool:
        return self.veh_valid is None

    def __len__(self) -> int:
        return int(self.step.shape[0])
