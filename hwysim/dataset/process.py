"""Processing of one recorded episode into training samples (docs/concepts/dataset.md), plain numpy.

    raw steps t = 0 .. T-1 (the observation at t, the expert's command at t, then the simulator step)
    collision episodes: the last PRE_COLLISION_STEPS (5 s) before the collision are dropped
    then the last END_STEPS (2.5 s) of what remains, so every future below lies inside the kept episode
    future_xy[t, i]    = R(-heading_t) (p_{t+25(i+1)} - p_t), i = 0..4   (ego frame at t: x forward, y left)
    future_speed[t, i] = v_{t+25(i+1)}
    future_label[t, i] = label_{t+25 i}, i = 0..4   (t, t+0.5 s, ... t+2.0 s)
    label_t = TRANSITION while the Travel Assist moves the ego laterally; else the direction of a command
              issued at t or within `augment_steps` steps after t (and, with label_signalling, of the change
              being signalled: Instantiated / Ready-to-change); else KEEP.

Augmentation window. The paper turns 5,147 raw commands into 69,119 labelled samples, 13.4 per command. The
default, augment_steps = AUGMENT_STEPS = 13 without the signalling steps, labels the command's step and the
13 before it (0.26 s): 14 per command, fewer for a command at the episode start (the expert often commands
at step 0) or in the dropped tail, so 13.3 per command over 32 episodes of the paper's 10,000 steps.
The paper's wording (about 20 steps before the command plus the 1 s of signalling; docs/concepts/dataset.md)
is augment_steps = 20, label_signalling = True: 70.5 per command over the same episodes. Both are `hwysim collect` flags (--augment-steps,
--label-signalling) and are stored in the dataset's manifest.
"""
from __future__ import annotations

import numpy as np

from hwysim.dataset.schema import (
    AUGMENT_STEPS, END_STEPS, LABEL_KEEP, LABEL_LEFT, LABEL_RIGHT, LABEL_TRANSITION, N_FUTURE,
    PRE_COLLISION_STEPS, STEPS_PER_FUTURE,
)
from hwysim.state import CMD_LEFT, CMD_RIGHT, TA_INSTANTIATED, TA_READY_TO_CHANGE


def step_labels(command: np.ndarray, ta_state: np.ndarray, ta_dir: np.ndarray, moving_laterally: np.ndarray,
                augment_steps: int = AUGMENT_STEPS, label_signalling: bool = False) -> np.ndarray:
    """(T,) int8 lane-change class of every raw step (see the module docstring)."""
    if augment_steps < 0:
        raise ValueError(f"augment_steps must be non-negative, got {augment_steps}")
    n = command.shape[0]
    labels = np.full(n, LABEL_KEEP, np.int8)
    for direction, label in ((CMD_LEFT, LABEL_LEFT), (CMD_RIGHT, LABEL_RIGHT)):
        issued = np.flatnonzero(command == direction)
        for t in issued:  # a handful per episode
            labels[max(0, t - augment_steps):t + 1] = label
        if label_signalling:
            signalling = ((ta_state == TA_INSTANTIATED) | (ta_state == TA_READY_TO_CHANGE)) & (ta_dir == direction)
            labels[signalling] = label
    labels[moving_laterally] = LABEL_TRANSITION
    return labels


def kept_steps(n_raw: int, collided: bool) -> int:
    """Number of leading raw steps kept as samples."""
    end = n_raw - PRE_COLLISION_STEPS if collided else n_raw
    return max(0, end - END_STEPS)


def process_episode(raw: dict[str, np.ndarray], collided: bool, augment_steps: int = AUGMENT_STEPS,
                    label_signalling: bool = False) -> dict[str, np.ndarray]:
    """Samples of one episode: the raw columns of the kept steps plus future_xy / future_speed / future_label.

    raw: each RAW_COLUMNS column for steps 0..T-1 of one episode, in step order. augment_steps,
    label_signalling: the augmentation window (module docstring).
    """
    n_raw = raw["step"].shape[0]
    n = kept_steps(n_raw, collided)
    out = {name: column[:n].copy() for name, column in raw.items()}
    t = np.arange(n)
    offsets = STEPS_PER_FUTURE * np.arange(1, N_FUTURE + 1)  # (F,) steps ahead
    future = t[:, None] + offsets[None, :]  # (n, F)
    heading = raw["ego_heading"][:n].astype(np.float64)[:, None]  # (n, 1)
    dx = raw["ego_x"][future] - raw["ego_x"][:n, None]  # (n, F) [m] world
    dy = raw["ego_y"][future] - raw["ego_y"][:n, None]
    cos_h, sin_h = np.cos(heading), np.sin(heading)
    future_xy = np.empty((n, N_FUTURE, 2), np.float32)
    future_xy[:, :, 0] = cos_h * dx + sin_h * dy  # forward
    future_xy[:, :, 1] = -sin_h * dx + cos_h * dy  # left
    out["future_xy"] = future_xy
    out["future_speed"] = raw["ego_speed"][future].astype(np.float32)
    labels = step_labels(raw["command"], raw["ta_state"], raw["ta_dir"], raw["ego_moving_laterally"],
                         augment_steps, label_signalling)
    label_times = t[:, None] + STEPS_PER_FUTURE * np.arange(N_FUTURE)[None, :]  # (n, F): t, t+0.5 s, ...
    out["future_label"] = labels[label_times]
    return out
