"""What a lane-ID image is: its size, scale and pixel values, and where the pixel centres and the ego's footprint
lie in the ego frame (hwysim/raster.py documents the geometry; hwysim/raster_kernels.py renders it).
"""
from __future__ import annotations

import numpy as np

IMAGE_ROWS = 100
IMAGE_COLS = 50
METRES_PER_PIXEL = 0.5  # [m]
EGO_ROW = 60  # continuous row coordinate of the ego centre (10 px below the vertical centre, row 50)
EGO_COL = 25  # continuous column coordinate of the ego centre (horizontal centre of 50 columns)
OFF_ROAD = 0
VEHICLE_PIXEL = 255
EGO_PIXEL = 254
VEHICLE_WIDTH_M = 2.0  # [m] width of every drawn object (the object list carries no width)
DEFAULT_EGO_LENGTH_M = 4.7
DEFAULT_EGO_WIDTH_M = 1.85

# Extent of the pixel centres in the ego frame [m].
X_TOP_M = (EGO_ROW - 0.5) * METRES_PER_PIXEL  # x_fwd of row 0 centre: 29.75
Y_LEFT_M = (EGO_COL - 0.5) * METRES_PER_PIXEL  # y_left of col 0 centre: 12.25

def pixel_centres_ego_frame() -> tuple[np.ndarray, np.ndarray]:
    """(x_fwd (IMAGE_ROWS,), y_left (IMAGE_COLS,)) [m]: ego-frame coordinates of the pixel centres."""
    rows = np.arange(IMAGE_ROWS, dtype=np.float64)
    cols = np.arange(IMAGE_COLS, dtype=np.float64)
    return X_TOP_M - rows * METRES_PER_PIXEL, Y_LEFT_M - cols * METRES_PER_PIXEL


def ego_footprint_box(ego_length: float = DEFAULT_EGO_LENGTH_M,
                      ego_width: float = DEFAULT_EGO_WIDTH_M) -> tuple[int, int, int, int]:
    """(row0, row1, col0, col1), inclusive, of the EGO_PIXEL rectangle; row1 < row0 when it is empty."""
    x_fwd, y_left = pixel_centres_ego_frame()
    rows = np.nonzero(np.abs(x_fwd) <= 0.5 * ego_length)[0] if ego_length > 0 else np.empty(0, np.int64)
    cols = np.nonzero(np.abs(y_left) <= 0.5 * ego_width)[0] if ego_width > 0 else np.empty(0, np.int64)
    if rows.size == 0 or cols.size == 0:
        return 0, -1, 0, -1
    return int(rows[0]), int(rows[-1]), int(cols[0]), int(cols[-1])
