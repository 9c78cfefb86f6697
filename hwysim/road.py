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

from hwysim.errors import ConfigError
from hwysim.jit import hot_kernel
from hwysim.geometry import CELL_M
from hwysim.track import TrackArrays

# columns of RoadTables.segs / .zones / .cells
SEG_S0, SEG_KAPPA, SEG_X0, SEG_Y0, SEG_HEADING0, SEG_COS0, SEG_SIN0, SEG_CX, SEG_CY = 0, 1, 2, 3, 4, 5, 6, 7, 8
ZONE_S0, ZONE_LIMIT = 0, 1
CELL_SEGMENT, CELL_ZONE, CELL_PLAIN = 0, 1, 2


class RoadTables(NamedTuple):
    """What the step kernel knows of the road; kernels receive the members as separate arguments.

    segs:        (S, 9) float64  [segment start s [m], signed curvature [1/m], start x [m], start y [m],
                                  start heading [rad], its cos, its sin, arc centre x [m], arc centre y [m]
                                  (the centre columns are 0 on straights)]
    zones:       (Z, 2) float64  [zone start s [m], speed limit [m/s]]
    cells:       (C, 3) int16    [segment, zone] containing s = c * CELL_M, and 1 where the cell is plain
                                  (hwysim.kinematics.plain_cells: its curvature and desired speed need no
                                  search), else 0
                                  (int16: the table of a 3.5 km track is 21 kB and stays in the L1 cache
                                  beside an environment's state; as int64 it took 55 kB for two columns)
    lane_offset: (L,) float64 [m] lateral offset of each lane centre
    ref_length:  float [m]       reference lap length
    """

    segs: np.ndarray
    zones: np.ndarray
    cells: np.ndarray
    lane_offset: np.ndarray
    ref_length: float


def road_tables(arrays: TrackArrays, plain: np.ndarray | None = None) -> RoadTables:
    """The step's tables of a track. plain (C,) int16: the CELL_PLAIN column (hwysim.kinematics.plain_cells, for
    the simulator's zone_lookahead_brake); None: no cell plain (every look-up searches; tables for look-ups
    only, or the reference the plain cells are tested against)."""
    if plain is None:
        plain = np.zeros(arrays.cell_segment.shape[0], np.int16)
    kappa = arrays.seg_curvature
    cos0, sin0 = np.cos(arrays.seg_heading0), np.sin(arrays.seg_heading0)
    arc = kappa != 0.0
    radius = np.divide(1.0, kappa, out=np.zeros_like(kappa), where=arc)  # signed [m]
    centre_x = np.where(arc, arrays.seg_x0 - radius * sin0, 0.0)
    centre_y = np.where(arc, arrays.seg_y0 + radius * cos0, 0.0)
    if max(kappa.shape[0], arrays.zone_s0.shape[0]) > np.iinfo(np.int16).max:
        raise ConfigError(f"a track may have at most {np.iinfo(np.int16).max} segments and as many speed zones, "
                          f"got {kappa.shape[0]} and {arrays.zone_s0.shape[0]}")
    return RoadTables(
        segs=np.ascontiguousarray(np.stack([arrays.seg_s0, kappa, arrays.seg_x0, arrays.seg_y0,
                                            arrays.seg_heading0, cos0, sin0, centre_x, centre_y], axis=1),
                                  np.float64),
        zones=np.ascontiguousarray(np.stack([arrays.zone_s0, arrays.zone_limit], axis=1), np.float64),
        cells=np.ascontiguousarray(np.stack([arrays.cell_segment, arrays.cell_zone,
                                             plain], axis=1), np.int16),
        lane_offset=np.ascontiguousarray(arrays.lane_offset, np.float64),
        ref_length=float(arrays.ref_length),
    )


@hot_kernel
def cell_index(cells, ref_length, s):
    """The row of `cells` holding s [m] in [0, ref_length): the cell [c, c + 1) * CELL_M (clamped to the table)."""
    c = int(s / CELL_M)
    if c < 0:
        c = 0
    if c >= cells.shape[0]:
        c = cells.shape[0] - 1
    return c


@hot_kernel
def segment_index(segs, cells, ref_length, s):
    """Segment containing s in [0, ref_length)."""
    g = cells[cell_index(cells, ref_length, s), CELL_SEGMENT]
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
    z = cells[cell_index(cells, ref_length, s), CELL_ZONE]
    while z + 1 < zones.shape[0] and s >= zones[z + 1, ZONE_S0]:
        z += 1
    if z + 1 < zones.shape[0]:
        return zones[z, ZONE_LIMIT], zones[z + 1, ZONE_S0] - s, zones[z + 1, ZONE_LIMIT]
    return zones[z, ZONE_LIMIT], ref_length - s, zones[0, ZONE_LIMIT]


@hot_kernel
def road_pose(segs, cells, ref_length, s, d):
    """(x [m], y [m], tangent heading [rad], unwrapped) of the point at arc length s, offset d.

    Straight: p0 + u t0 + d n0 with the stored cos/sin of the start heading (no trigonometry). Arc of signed
    radius R = 1/kappa about its centre c: heading h = h0 + kappa u, p = c + (R - d) (sin h, -cos h).
    Equal to hwysim.geometry.frenet_to_world (tests compare them).
    """
    g = segment_index(segs, cells, ref_length, s)
    u = s - segs[g, SEG_S0]
    kappa = segs[g, SEG_KAPPA]
    if kappa == 0.0:
        c0 = segs[g, SEG_COS0]
        s0 = segs[g, SEG_SIN0]
        return segs[g, SEG_X0] + u * c0 - d * s0, segs[g, SEG_Y0] + u * s0 + d * c0, segs[g, SEG_HEADING0]
    heading = segs[g, SEG_HEADING0] + kappa * u
    arm = 1.0 / kappa - d
    return segs[g, SEG_CX] + arm * math.sin(heading), segs[g, SEG_CY] - arm * math.cos(heading), heading


@hot_kernel
def road_position(segs, cells, ref_length, s, d):
    """(x [m], y [m]) of road_pose."""
    x, y, _ = road_pose(segs, cells, ref_length, s, d)
    return x, y
