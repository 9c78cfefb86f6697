"""Columns of a processed sample (one 20 ms step of the expert), with dtype and per-sample shape.

Stored columnar: one .npy file per column per shard (memory-mappable, no pickle). K = 20 objects,
F = 5 future times. Lane IDs are lane index + 1 (1 = rightmost); an object slot with obj_lane_id == 0 is
padding (the validity mask is obj_lane_id > 0).
"""
from __future__ import annotations

import numpy as np

SCHEMA_VERSION = 1
N_OBJECTS = 20
N_FUTURE = 5
STEPS_PER_FUTURE = 25  # 0.5 s at 50 Hz
AUGMENT_STEPS = 13  # steps before a command that carry its label (0.26 s); see dataset/process.py
PRE_COLLISION_STEPS = 250  # 5 s dropped before a collision
END_STEPS = 125  # 2.5 s dropped at the end (the longest future)

# Lane-change classes of the labels
LABEL_KEEP = 0
LABEL_LEFT = 1
LABEL_RIGHT = 2
LABEL_TRANSITION = 3
LABEL_NAMES = ("keep", "left", "right", "transition")

# name: (dtype, per-sample shape, meaning)
RAW_COLUMNS = {
    "episode": (np.int64, (), "episode id"),
    "step": (np.int32, (), "step index within the episode"),
    "ego_speed": (np.float32, (), "[m/s]"),
    "speed_limit": (np.float32, (), "[m/s] local limit"),
    "lane_id": (np.int8, (), "lane under the ego, 1 = rightmost"),
    "left_available": (np.bool_, (), "a lane exists to the left"),
    "right_available": (np.bool_, (), "a lane exists to the right"),
    "ta_state": (np.int8, (), "Travel Assist state TA_*"),
    "ta_dir": (np.int8, (), "Travel Assist direction CMD_*"),
    "ego_moving_laterally": (np.bool_, (), "the Travel Assist moves the ego between lanes"),
    "ego_x": (np.float64, (), "[m] world"),
    "ego_y": (np.float64, (), "[m] world"),
    "ego_heading": (np.float32, (), "[rad] world"),
    "command": (np.int8, (), "expert command CMD_* (keep / left / right)"),
    "set_speed": (np.float32, (), "[m/s] expert speed set-point"),
    "events": (np.int16, (), "EV_* bits of the step that followed"),
    "obj_speed": (np.float32, (N_OBJECTS,), "[m/s]"),
    "obj_x": (np.float32, (N_OBJECTS,), "[m] ego frame, forward"),
    "obj_y": (np.float32, (N_OBJECTS,), "[m] ego frame, left"),
    "obj_lane_id": (np.int8, (N_OBJECTS,), "0 = no object"),
    "obj_length": (np.float32, (N_OBJECTS,), "[m]"),
}
PROCESSED_COLUMNS = {
    "future_xy": (np.float32, (N_FUTURE, 2), "[m] ego position at t+0.5..2.5 s in the ego frame at t"),
    "future_speed": (np.float32, (N_FUTURE,), "[m/s] ego speed at t+0.5..2.5 s"),
    "future_label": (np.int8, (N_FUTURE,), "lane-change class at t, t+0.5..2.0 s"),
}
COLUMNS = {**RAW_COLUMNS, **PROCESSED_COLUMNS}

# Per-episode table of a shard (one row per episode)
EPISODE_COLUMNS = {
    "episode": np.int64,
    "density": np.float64,  # [veh/km]
    "share_slow": np.float64,
    "share_normal": np.float64,
    "share_fast": np.float64,
    "start_row": np.int64,  # first sample of the episode in the shard
    "samples": np.int64,  # processed samples kept
    "raw_steps": np.int64,  # steps recorded before processing
    "raw_left_commands": np.int64,
    "raw_right_commands": np.int64,
    "done_reason": np.int64,  # DONE_*
    "collision_kind": np.int64,  # COLLISION_*
}


def bytes_per_sample() -> int:
    return int(sum(np.dtype(dtype).itemsize * int(np.prod(shape)) for dtype, shape, _ in COLUMNS.values()))
