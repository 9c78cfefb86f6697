"""Observation spaces and batched observation arrays of the Gymnasium environments (keys: hwysim.gym.config).

`ObservationBuilder` turns the simulator's Observation (hwysim.observe) into a dict of E-batched arrays:
    ego (E, 12) float32, objects (E, 20, 5) float32, objects_mask (E, 20) int8, lane_image (E, 100, 50) uint8,
    history_ego (E, 6, 12), history_objects (E, 6, 20, 5), history_objects_mask (E, 6, 20), history_valid (E, 6),
    history_lane_images (E, 6, 100, 50)
(only the configured keys). The history is a ring of the observations at past decisions: frame k (newest
first) is the observation k seconds ago, which was a decision instant since 1 s is a whole number of
decision periods; frames before the episode start are zeros with history_valid 0.
"""
from __future__ import annotations

import numpy as np
from gymnasium import spaces

from hwysim.gym.bookkeeping import observation_rows
from hwysim.gym.config import EGO_FIELDS, HISTORY_FRAMES, HISTORY_SPACING_S, OBJECT_FIELDS, SIM_DT_S, EnvConfig
from hwysim.observe import N_OBJECTS
from hwysim.raster import IMAGE_COLS, IMAGE_ROWS, render_lane_images

N_EGO = len(EGO_FIELDS)
N_OBJ_FIELDS = len(OBJECT_FIELDS)


FLOAT_BOUND = 1.0e6  # float features are raw physical values (m, m/s, rad, codes), all far inside +/- 1e6


def _box(shape, dtype=np.float32, low=-FLOAT_BOUND, high=FLOAT_BOUND):
    return spaces.Box(low=low, high=high, shape=shape, dtype=dtype)


def observation_space(config: EnvConfig) -> spaces.Dict:
    """The single-environment observation space."""
    keys = config.observation
    out = {}
    if "ego" in keys:
        out["ego"] = _box((N_EGO,))
    if "objects" in keys:
        out["objects"] = _box((N_OBJECTS, N_OBJ_FIELDS))
        out["objects_mask"] = spaces.MultiBinary(N_OBJECTS)
    if "lane_image" in keys:
        out["lane_image"] = _box((IMAGE_ROWS, IMAGE_COLS), np.uint8, 0, 255)
    if "history" in keys:
        out["history_ego"] = _box((HISTORY_FRAMES, N_EGO))
        out["history_objects"] = _box((HISTORY_FRAMES, N_OBJECTS, N_OBJ_FIELDS))
        out["history_objects_mask"] = spaces.MultiBinary((HISTORY_FRAMES, N_OBJECTS))
        out["history_valid"] = spaces.MultiBinary(HISTORY_FRAMES)
    if "history_lane_images" in keys:
        out["history_lane_images"] = _box((HISTORY_FRAMES, IMAGE_ROWS, IMAGE_COLS), np.uint8, 0, 255)
    return spaces.Dict(out)


def observation_arrays(obs, set_speed: np.ndarray) -> tuple:
    """Fresh (ego (E, 12) float32 in the order of EGO_FIELDS, objects (E, 20, 5) float32 in the order of
    OBJECT_FIELDS (absent slots zeros), objects_mask (E, 20) int8) from the simulator's Observation."""
    e, k = obs.ego_speed.shape[0], obs.obj_valid.shape[1]
    ego, objects, mask = np.empty((e, N_EGO), np.float32), np.empty((e, k, N_OBJ_FIELDS), np.float32), \
        np.empty((e, k), np.int8)
    observation_rows(obs.ego_speed, obs.speed_limit, obs.lane_id, obs.left_available, obs.right_available,
                     obs.ta_state, obs.ta_dir, obs.ta_time, obs.ego_x, obs.ego_y, obs.ego_heading,
                     np.ascontiguousarray(set_speed, np.float64), obs.obj_speed, obs.obj_x, obs.obj_y,
                     obs.obj_lane_id, obs.obj_length, obs.obj_valid, ego, objects, mask)
    return ego, objects, mask


class ObservationBuilder:
    def __init__(self, config: EnvConfig, sim):
        self.keys = config.observation
        self.sim = sim
        e = sim.n_envs
        self.want_images = "lane_image" in self.keys or "history_lane_images" in self.keys
        self.history = "history" in self.keys or "history_lane_images" in self.keys
        if self.history:
            self.frame_every = int(round(HISTORY_SPACING_S / SIM_DT_S)) // config.decision_steps  # decisions
            self.ring = (HISTORY_FRAMES - 1) * self.frame_every + 1
            self.decisions = np.zeros(e, np.int64)  # decisions since the episode start
            self.ring_ego = np.zeros((e, self.ring, N_EGO), np.float32)
            self.ring_obj = np.zeros((e, self.ring, N_OBJECTS, N_OBJ_FIELDS), np.float32)
            self.ring_mask = np.zeros((e, self.ring, N_OBJECTS), np.int8)
            if "history_lane_images" in self.keys:
                self.ring_img = np.zeros((e, self.ring, IMAGE_ROWS, IMAGE_COLS), np.uint8)

    def images(self, obs) -> np.ndarray:
        """(E, 100, 50) uint8 lane-ID images of the current observation."""
        return render_lane_images(self.sim.track, obs.ego_x, obs.ego_y, obs.ego_heading, obs.obj_x, obs.obj_y,
                                  obs.obj_length, obs.obj_valid)

    def build(self, obs, set_speed: np.ndarray, started: np.ndarray, stepped: np.ndarray) -> dict:
        """The batched observation dict. started: (n,) environments whose episode just started (history
        cleared); stepped: (m,) environments that took a decision step (history advanced)."""
        ego, objects, mask = observation_arrays(obs, set_speed)
        image = self.images(obs) if self.want_images else None
        out = {}
        if "ego" in self.keys:
            out["ego"] = ego
        if "objects" in self.keys:
            out["objects"] = objects
            out["objects_mask"] = mask
        if "lane_image" in self.keys:
            out["lane_image"] = image
        if self.history:
            self._store(ego, objects, mask, image, started, stepped)
            out.update(self._frames())
        return out

    def _store(self, ego, objects, mask, image, started, stepped) -> None:
        self.decisions[stepped] += 1
        self.decisions[started] = 0
        slot = self.decisions % self.ring
        envs = np.arange(self.sim.n_envs)
        self.ring_ego[envs, slot] = ego
        self.ring_obj[envs, slot] = objects
        self.ring_mask[envs, slot] = mask
        if "history_lane_images" in self.keys:
            self.ring_img[envs, slot] = image

    def _frames(self) -> dict:
        back = self.frame_every * np.arange(HISTORY_FRAMES)  # (6,) decisions ago
        index = self.decisions[:, None] - back[None, :]  # (E, 6)
        valid = index >= 0
        slots = index % self.ring
        envs = np.arange(self.sim.n_envs)[:, None]
        out = {"history_ego": self.ring_ego[envs, slots], "history_objects": self.ring_obj[envs, slots],
               "history_objects_mask": self.ring_mask[envs, slots]}
        if "history_lane_images" in self.keys:
            out["history_lane_images"] = self.ring_img[envs, slots]
        for value in out.values():
            value[~valid] = 0
        if "history" in self.keys:
            out["history_valid"] = valid.astype(np.int8)
        else:
            del out["history_ego"], out["history_objects"], out["history_objects_mask"]
        return out


def single(batch: dict, e: int) -> dict:
    """Row e of a batched observation dict (copies)."""
    return {key: value[e].copy() for key, value in batch.items()}
