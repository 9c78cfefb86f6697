"""Lane-ID image renderer (docs/concepts/observations.md): a pure, batched function of (track, ego pose, object list).

Image (one per ego): ``(IMAGE_ROWS, IMAGE_COLS) = (100, 50)`` uint8, ``METRES_PER_PIXEL = 0.5`` m, forward
is up, left of the ego is left in the image.

Pixel geometry (exact convention). Pixel (r, c) is the unit square [r, r+1) x [c, c+1) of the continuous
image plane; the ego's reference point (the centre of its footprint) sits at the continuous point
(EGO_ROW, EGO_COL) = (60.0, 25.0), i.e. the corner shared by pixels (59, 24), (59, 25), (60, 24), (60, 25):
horizontally centred (25 columns on either side) and 10 px below the vertical centre (row 50). Pixel
CENTRES are at half-pixel offsets, so in the ego frame (x forward, y left, metres)

    x_fwd(r) = (EGO_ROW - r - 0.5) * METRES_PER_PIXEL    row 0: +29.75 m ... row 99: -19.75 m
    y_left(c) = (EGO_COL - c - 0.5) * METRES_PER_PIXEL   col 0: +12.25 m ... col 49: -12.25 m

and the image covers exactly x in [-20, +30] m, y in [-12.5, +12.5] m. Everything a pixel shows is
decided by its centre (no anti-aliasing): a pixel is "inside" a shape iff its centre is.

Pixel values:
    OFF_ROAD = 0           no lane under the pixel centre
    k + 1 (1..n_lanes)     lane k under the pixel centre (lane 0 = rightmost, so value 1 = rightmost lane)
    VEHICLE_PIXEL = 255    another vehicle (drawn over the lanes)
    EGO_PIXEL = 254        the ego's own footprint (drawn last, over everything)

Lane layer: the lane under a pixel is ``lane_of_offset(d)`` of ``(s, d) = world_to_frenet(pixel centre)``
(hwysim.geometry): the projection on the nearest point of the reference line, lane k spanning
d in [(k - 1/2) w, (k + 1/2) w) and the outer left edge belonging to the leftmost lane.

Vehicles: each valid object is a rectangle centred on (obj_x, obj_y) (ego frame), VEHICLE_WIDTH_M = 2.0 m
wide (the object list has no width), obj_length long, oriented along the road tangent at the object's
position (the tangent of the reference line at world_to_frenet(object centre).s), expressed relative to
the ego heading. Later objects overwrite earlier ones (all with the same value, so the order is moot).
Objects with obj_valid False, a non-finite position or a length <= 0 are not drawn.

Ego: the axis-aligned rectangle |x_fwd| <= ego_length/2, |y_left| <= ego_width/2 (pixel centres), EGO_PIXEL.
With the defaults (4.7 m x 1.85 m) that is rows 55..64 x cols 23..26 (10 x 4 px). ego_length <= 0 or
ego_width <= 0 draws no ego footprint (useful to see the lane under the ego).

A non-finite ego pose gives an all-OFF_ROAD image (plus nothing else).

How it is fast: hwysim/raster_kernels.py (the track cut into pieces, affine per-pixel tests, one kernel per
batch range). The image's constants live in hwysim/lane_image.py and are importable from here.
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np

from hwysim.lane_image import (  # noqa: F401  (the image's constants, importable from hwysim.raster)
    DEFAULT_EGO_LENGTH_M, DEFAULT_EGO_WIDTH_M, EGO_COL, EGO_PIXEL, EGO_ROW, IMAGE_COLS, IMAGE_ROWS, METRES_PER_PIXEL,
    OFF_ROAD, VEHICLE_PIXEL, VEHICLE_WIDTH_M, X_TOP_M, Y_LEFT_M, ego_footprint_box, pixel_centres_ego_frame,
)
from hwysim.raster_kernels import render_range, track_pieces
from hwysim.threads import run_ranges


def _track_arrays(track):
    arrays = getattr(track, "arrays", track)  # Track or TrackArrays
    if not hasattr(arrays, "seg_s0"):
        raise TypeError(f"track must be a hwysim.track.Track or TrackArrays, got {type(track).__name__}")
    return arrays


def render_lane_images(track, ego_x, ego_y, ego_heading, obj_x, obj_y, obj_length, obj_valid, out=None,
                       ego_length: float = DEFAULT_EGO_LENGTH_M, ego_width: float = DEFAULT_EGO_WIDTH_M,
                       threads: int | None = None) -> np.ndarray:
    """Render B lane-ID images (see the module docstring for the exact geometry and pixel values).

    track:        hwysim.track.Track or its TrackArrays
    ego_x, ego_y: (B,) float64 [m] world position of the ego centre; ego_heading: (B,) [rad] CCW from +x
    obj_x, obj_y: (B, K) float64 [m] centres of the other vehicles in the EGO frame (x forward, y left)
    obj_length:   (B, K) float64 [m]; obj_valid: (B, K) bool (False: slot not drawn)
    out:          optional (B, IMAGE_ROWS, IMAGE_COLS) uint8 C-contiguous array to write into
    ego_length, ego_width: [m] the ego footprint drawn with EGO_PIXEL (<= 0: not drawn)
    threads:      number of threads (default: numba's thread count); the result does not depend on it
    returns       (B, IMAGE_ROWS, IMAGE_COLS) uint8 (out, when given)
    """
    arrays = _track_arrays(track)
    ego_x = np.ascontiguousarray(ego_x, dtype=np.float64).reshape(-1)
    ego_y = np.ascontiguousarray(ego_y, dtype=np.float64).reshape(-1)
    ego_heading = np.ascontiguousarray(ego_heading, dtype=np.float64).reshape(-1)
    n = ego_x.shape[0]
    if ego_y.shape[0] != n or ego_heading.shape[0] != n:
        raise ValueError(f"ego_x, ego_y, ego_heading must all be (B,): got {ego_x.shape[0]}, "
                         f"{ego_y.shape[0]}, {ego_heading.shape[0]}")
    obj_x = np.ascontiguousarray(obj_x, dtype=np.float64)
    obj_y = np.ascontiguousarray(obj_y, dtype=np.float64)
    obj_length = np.ascontiguousarray(obj_length, dtype=np.float64)
    obj_valid = np.ascontiguousarray(obj_valid, dtype=np.bool_)
    if obj_x.ndim != 2 or obj_x.shape[0] != n:
        raise ValueError(f"obj_x must be (B, K) with B = {n}, got {obj_x.shape}")
    for name, a in (("obj_y", obj_y), ("obj_length", obj_length), ("obj_valid", obj_valid)):
        if a.shape != obj_x.shape:
            raise ValueError(f"{name} must have the shape of obj_x {obj_x.shape}, got {a.shape}")
    shape = (n, IMAGE_ROWS, IMAGE_COLS)
    if out is None:
        out = np.empty(shape, dtype=np.uint8)
    elif out.shape != shape or out.dtype != np.uint8 or not out.flags.c_contiguous or not out.flags.writeable:
        raise ValueError(f"out must be a writeable C-contiguous uint8 array of shape {shape}, "
                         f"got {out.dtype} {out.shape}")
    if n == 0:
        return out
    r0, r1, c0, c1 = ego_footprint_box(float(ego_length), float(ego_width))
    args = (track_pieces(arrays), float(arrays.lane_width), np.int64(arrays.n_lanes), ego_x, ego_y,
            ego_heading, obj_x, obj_y, obj_length, obj_valid, np.int64(r0), np.int64(r1), np.int64(c0),
            np.int64(c1), out)
    if threads is None:
        run_ranges(render_range, n, *args)
    elif threads <= 1 or n == 1:
        render_range(*args, np.int64(0), np.int64(n))
    else:
        bounds = [n * t // threads for t in range(threads + 1)]
        with ThreadPoolExecutor(max_workers=threads - 1) as pool:
            futures = [pool.submit(render_range, *args, np.int64(bounds[t]), np.int64(bounds[t + 1]))
                       for t in range(1, threads)]
            render_range(*args, np.int64(bounds[0]), np.int64(bounds[1]))
            for future in futures:
                future.result()
    return out
