"""Plain-array road lookups for the simulator's hot path.

The geometry kernels in hwysim.geometry take a TrackArrays NamedTuple; passing a NamedTuple of arrays to a
numba function costs ~300 ns per call (each member is reference-counted), about 30x the lookup itself. The
step kernel therefore gets the few tables it needs as plain arrays, built here once per track. The lookups
are the same as geometry.segment_at / zone_at (tests compare them).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from hwysim.jit import hot_kernel
from hwysim.geometry import CELL_M
from hwysim.track import TrackArrays

# columns of RoadTables.segs / .zones / .cells
SEG_S0, SEG_KAPPA, SEG_X0, SEG_Y0, SEG_HEADING0 = 0, 1, 2, 3, 4
ZONE_S0, ZONE_LIMIT = 0, 1
CELL_SEGMENT, CELL_ZONE = 0, 1


class RoadTables(NamedTuple):
    """What the step kernel knows of the road; kernels receive the members as separate arguments.

    segs:        (S, 5) float64  [segment start s [m], signed curvature [1/m], start x [m], start y [m],
                                  start heading [rad]]
    zones:       (Z, 2) float64  [zone start s [m], speed limit [m/s]]
    cells:       (C, 2) int64    [segment, zone] containing s = c * CELL_M
    lane_offset: (L,) float64 [m] lateral offset of each lane centre
    ref_length:  float [m]       reference lap length
    """

    segs: np.ndarray
    zones: np.ndarray
    cells: np.ndarray
    lane_offset: np.ndarray
    ref_length: float


def road_tables(arrays: TrackArrays) -> RoadTables:
    return RoadTables(
        segs=np.ascontiguousarray(np.stack([arrays.seg_s0, arrays.seg_curvature, arrays.seg_x0, arrays.seg_y0,
                                            arrays.seg_heading0], axis=1), np.float64),
        zones=np.ascontiguousarray(np.stack([arrays.zone_s0, arrays.zone_limit], axis=1), np.float64),
        cells=np.ascontiguousarray(np.stack([arrays.cell_segment, arrays.cell_zone], axis=1), np.int64),
        lane_offset=np.ascontiguousarray(arrays.lane_offset, np.float64),
        ref_length=float(arrays.ref_length),
    )


@hot_kernel
def _cell(cells, ref_length, s):
    c = int(s / CELL_M)
    if c < 0:
        c = 0
    if c >= cells.shape[0]:
        c = cells.shape[0] - 1
    return c


@hot_kernel
def segment_index(segs, cells, ref_length, s):
    """Segment containing s in [0, ref_length)."""
    g = cells[_cell(cells, ref_length, s), CELL_SEGMENT]
    while g + 1 < segs.shape[0] and s >= segs[g + 1, SEG_S0]:
        g += 1
    return g


@hot_kernel
def kappa_at(segs, cells, ref_length, s):
    """Reference curvature [1/m] at s in [0, ref_length)."""
    return segs[segment_index(segs, cells, ref_length, s), SEG_KAPPA]


@hot_kernel
def limit_ahead(zones, cells, ref_length, s):
    """(limit here [m/s], reference distance to the next zone start [m], the next zone's limit [m/s])."""
    z = cells[_cell(cells, ref_length, s), CELL_ZONE]
    while z + 1 < zones.shape[0] and s >= zones[z + 1, ZONE_S0]:
        z += 1
    if z + 1 < zones.shape[0]:
        return zones[z, ZONE_LIMIT], zones[z + 1, ZONE_S0] - s, zones[z + 1, ZONE_LIMIT]
    return zones[z, ZONE_LIMIT], ref_length - s, zones[0, ZONE_LIMIT]


@hot_kernel
def road_pose(segs, cells, ref_length, s, d):
    """(x [m], y [m], tangent heading [rad], unwrapped) of the point at arc length s, offset d.

    Same chord form as hwysim.geometry (exact on straights and arcs, finite as kappa -> 0).
    """
    g = segment_index(segs, cells, ref_length, s)
    u = s - segs[g, SEG_S0]
    phi = segs[g, SEG_KAPPA] * u
    half = 0.5 * phi
    chord = u * (math.sin(half) / half if abs(half) > 1e-9 else 1.0 - half * half / 6.0)
    h0 = segs[g, SEG_HEADING0]
    heading = h0 + phi
    x = segs[g, SEG_X0] + chord * math.cos(h0 + half) - d * math.sin(heading)
    y = segs[g, SEG_Y0] + chord * math.sin(h0 + half) + d * math.cos(heading)
    return x, y, heading
