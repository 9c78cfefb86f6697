"""`rgb_array` frames: the lane-ID raster (hwysim.raster) coloured and enlarged.

A frame is (100 * scale, 50 * scale, 3) uint8, forward up, the ego centred horizontally 10 px (x scale)
below the vertical centre, 0.5 m / scale per pixel: off-road green, lanes in alternating greys (lane 1, the
rightmost, darkest), other vehicles red, the ego EGO_RGB (blue).
"""
from __future__ import annotations

import numpy as np

from hwysim.raster import EGO_PIXEL, IMAGE_COLS, IMAGE_ROWS, OFF_ROAD, VEHICLE_PIXEL, render_lane_images

OFF_ROAD_RGB = (46, 92, 46)
LANE_RGB = ((90, 90, 90), (120, 120, 120))  # odd / even lane IDs
VEHICLE_RGB = (220, 50, 40)
EGO_RGB = (40, 110, 255)


def _palette() -> np.ndarray:
    lut = np.zeros((256, 3), np.uint8)
    for value in range(1, 254):
        lut[value] = LANE_RGB[(value - 1) % 2]
    lut[OFF_ROAD] = OFF_ROAD_RGB
    lut[VEHICLE_PIXEL] = VEHICLE_RGB
    lut[EGO_PIXEL] = EGO_RGB
    return lut


PALETTE = _palette()


def colour_frames(images: np.ndarray, scale: int) -> np.ndarray:
    """(B, 100, 50) uint8 lane-ID images -> (B, 100 * scale, 50 * scale, 3) uint8 RGB frames."""
    rgb = PALETTE[images]
    if scale > 1:
        rgb = np.repeat(np.repeat(rgb, scale, axis=1), scale, axis=2)
    return rgb


def rgb_frames(sim, obs, envs, scale: int) -> np.ndarray:
    """Frames of environments envs (B,) from the current Observation `obs` of the whole batch."""
    envs = np.asarray(envs, dtype=np.int64)
    images = render_lane_images(sim.track, obs.ego_x[envs], obs.ego_y[envs], obs.ego_heading[envs],
                                obs.obj_x[envs], obs.obj_y[envs], obs.obj_length[envs], obs.obj_valid[envs],
                                threads=1)
    return colour_frames(images, scale)


FRAME_SHAPE = (IMAGE_ROWS, IMAGE_COLS, 3)  # times the scale in the first two dimensions
