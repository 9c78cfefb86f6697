"""Numba kernels over a track's arrays (see ``hwysim.track.TrackArrays``).

All kernels are ``@njit(cache=True)`` and take a ``TrackArrays`` named tuple plus plain float/int
arguments. They work unchanged with ``NUMBA_DISABLE_JIT=1``.

Conventions (SI units):
    s  [m]   arc length along the reference line (centre of lane 0, the rightmost lane), wrapped into
             [0, ref_length).
    d  [m]   lateral offset from the reference line, positive to the LEFT of the driving direction.
             Lane k's centre is at d = k * lane_width.
    kappa [1/m] signed curvature of the reference line, positive = left turn. A point at offset d moves
             ds_lane = (1 - kappa * d) * ds_ref.
    world    x east, y north [m]; heading [rad] counter-clockwise from +x, returned in [-pi, pi).
             The left normal of heading h is (-sin h, cos h).

Segment pose (exact for straights and arcs; the chord form is the same as
x = x0 + (sin h - sin h0)/kappa, y = y0 - (cos h - cos h0)/kappa, but stays finite for kappa -> 0):
    u = s - seg_s0, phi = kappa*u, chord = u * sin(phi/2)/(phi/2)
    x = x0 + chord*cos(h0 + phi/2), y = y0 + chord*sin(h0 + phi/2), h = h0 + phi
    then add d * (-sin h, cos h).
"""

import math

import numpy as np
from numba import njit

CELL_M = 1.0  # [m] cell size of the O(1) lookup tables cell_segment / cell_zone

TWO_PI = 2.0 * math.pi


@njit(cache=True)
def wrap_angle(angle):
    """Wrap an angle [rad] into [-pi, pi)."""
    a = (angle + math.pi) - math.floor((angle + math.pi) / TWO_PI) * TWO_PI
    if a >= TWO_PI:
        a -= TWO_PI
    if a < 0.0:
        a = 0.0
    return a - math.pi


@njit(cache=True)
def wrap_s(track, s):
    """Wrap a reference arc length s [m] into [0, ref_length)."""
    length = track.ref_length
    w = s - math.floor(s / length) * length
    if w >= length:
        w -= length
    if w < 0.0:
        w = 0.0
    return w


@njit(cache=True)
def segment_at(track, s):
    """Index of the segment containing reference arc length s [m] (wrapped first). O(1) via cell_segment."""
    w = wrap_s(track, s)
    cell = int(w / CELL_M)
    n_cells = track.cell_segment.shape[0]
    if cell >= n_cells:
        cell = n_cells - 1
    i = track.cell_segment[cell]
    n_seg = track.seg_s0.shape[0]
    while i < n_seg - 1 and w >= track.seg_s0[i + 1]:
        i += 1
    return i


@njit(cache=True)
def curvature_at(track, s):
    """Signed curvature [1/m] of the reference line at s [m] (+ = left turn)."""
    return track.seg_curvature[segment_at(track, s)]


@njit(cache=True)
def lane_scale(track, s, d):
    """ds_lane / ds_ref = 1 - kappa(s) * d at reference arc length s [m] and lateral offset d [m]."""
    return 1.0 - curvature_at(track, s) * d


@njit(cache=True)
def zone_at(track, s):
    """Index of the speed zone containing reference arc length s [m] (wrapped first). O(1) via cell_zone."""
    w = wrap_s(track, s)
    cell = int(w / CELL_M)
    n_cells = track.cell_zone.shape[0]
    if cell >= n_cells:
        cell = n_cells - 1
    z = track.cell_zone[cell]
    n_zones = track.zone_s0.shape[0]
    while z < n_zones - 1 and w >= track.zone_s0[z + 1]:
        z += 1
    return z


@njit(cache=True)
def speed_limit_at(track, s):
    """Speed limit [m/s] at reference arc length s [m]."""
    return track.zone_limit[zone_at(track, s)]


@njit(cache=True)
def next_zone_start_distance(track, s):
    """(distance [m] along the REFERENCE line from s to the next zone start ahead, that zone's limit [m/s]).

    The next zone start is strictly ahead (distance in (0, ref_length]); after the last zone it is zone 0
    at the lap line. With a single zone this is the distance to the lap line and the same limit.
    Multiply by lane_scale for an (approximate) in-lane distance.
    """
    w = wrap_s(track, s)
    z = zone_at(track, w)
    n_zones = track.zone_s0.shape[0]
    if z + 1 < n_zones:
        return track.zone_s0[z + 1] - w, track.zone_limit[z + 1]
    return track.ref_length - w, track.zone_limit[0]


@njit(cache=True)
def _segment_pose(track, i, u, d):
    """World pose of the point at distance u [m] along segment i (reference) and lateral offset d [m]."""
    kappa = track.seg_curvature[i]
    h0 = track.seg_heading0[i]
    phi = kappa * u  # [rad] heading change along the segment
    half = 0.5 * phi
    if abs(half) > 1e-9:
        chord_factor = math.sin(half) / half
    else:
        chord_factor = 1.0 - half * half / 6.0
    chord = u * chord_factor  # [m]
    mid = h0 + half
    heading = h0 + phi
    x = track.seg_x0[i] + chord * math.cos(mid) - d * math.sin(heading)
    y = track.seg_y0[i] + chord * math.sin(mid) + d * math.cos(heading)
    return x, y, heading


@njit(cache=True)
def frenet_to_world(track, s, d):
    """(x [m], y [m], heading [rad] in [-pi, pi)) of the point at reference arc length s and offset d [m].

    The heading is the tangent heading of the reference line at s (lanes are parallel curves, so it is
    also the lane tangent there).
    """
    w = wrap_s(track, s)
    i = segment_at(track, w)
    x, y, heading = _segment_pose(track, i, w - track.seg_s0[i], d)
    return x, y, wrap_angle(heading)


@njit(cache=True)
def _project_on_segment(track, i, px, py):
    """Nearest point of segment i to (px, py): returns (u [m] along segment, d [m] signed, distance [m]).

    Inside the segment's projection range distance == |d|; outside it the point is clamped to the
    nearer end and d is the lateral component relative to that end's normal.
    """
    kappa = track.seg_curvature[i]
    length = track.seg_length[i]
    x0 = track.seg_x0[i]
    y0 = track.seg_y0[i]
    h0 = track.seg_heading0[i]
    if kappa == 0.0:
        tx = math.cos(h0)
        ty = math.sin(h0)
        rx = px - x0
        ry = py - y0
        u = rx * tx + ry * ty
        d = -rx * ty + ry * tx
        if u >= 0.0 and u <= length:
            return u, d, abs(d)
    else:
        sign = 1.0 if kappa > 0.0 else -1.0
        cx = x0 - math.sin(h0) / kappa  # arc centre
        cy = y0 + math.cos(h0) / kappa
        vx = px - cx
        vy = py - cy
        rho = math.sqrt(vx * vx + vy * vy)
        heading = math.atan2(vy, vx) + sign * 0.5 * math.pi
        travelled = sign * (heading - h0)  # [rad] angle travelled along the arc, wrapped to [0, 2 pi)
        travelled = travelled - math.floor(travelled / TWO_PI) * TWO_PI
        span = abs(kappa) * length
        if travelled <= span:
            d = 1.0 / kappa - sign * rho
            return travelled / abs(kappa), d, abs(d)
    # Outside the projection range: clamp to the nearer end point.
    xs, ys, hs = _segment_pose(track, i, 0.0, 0.0)
    xe, ye, he = _segment_pose(track, i, length, 0.0)
    dist_start = math.hypot(px - xs, py - ys)
    dist_end = math.hypot(px - xe, py - ye)
    if dist_start <= dist_end:
        d = -(px - xs) * math.sin(hs) + (py - ys) * math.cos(hs)
        return 0.0, d, dist_start
    d = -(px - xe) * math.sin(he) + (py - ye) * math.cos(he)
    return length, d, dist_end


@njit(cache=True)
def world_to_frenet(track, x, y):
    """(s [m] in [0, ref_length), d [m]) of world point (x, y) [m]: projection on the nearest segment.

    Every segment is tried (straight: dot products; arc: polar coordinates about its centre); the one whose
    nearest point is closest wins (inside its range that distance is |d|), the first one on ties.
    """
    best_dist = np.inf
    best_s = 0.0
    best_d = 0.0
    for i in range(track.seg_s0.shape[0]):
        u, d, dist = _project_on_segment(track, i, x, y)
        if dist < best_dist:
            best_dist = dist
            best_s = track.seg_s0[i] + u
            best_d = d
    return wrap_s(track, best_s), best_d


@njit(cache=True)
def lane_of_offset(track, d):
    """Index of the lane whose span [offset_k - w/2, offset_k + w/2) contains d [m]; -1 if off-road.

    The outer left edge ((n_lanes - 0.5) * w) belongs to the leftmost lane.
    """
    w = track.lane_width
    lane = int(math.floor((d + 0.5 * w) / w))
    if lane == track.n_lanes and d <= (track.n_lanes - 0.5) * w:
        lane = track.n_lanes - 1
    if lane < 0 or lane >= track.n_lanes:
        return -1
    return lane


@njit(cache=True)
def frenet_to_world_batch(track, s, d):
    """Vectorised frenet_to_world. s, d: (n,) float64 [m] -> x, y, heading: (n,) float64 [m, m, rad]."""
    n = s.shape[0]
    x = np.empty(n, dtype=np.float64)
    y = np.empty(n, dtype=np.float64)
    heading = np.empty(n, dtype=np.float64)
    for j in range(n):
        x[j], y[j], heading[j] = frenet_to_world(track, s[j], d[j])
    return x, y, heading


@njit(cache=True)
def frenet_to_world_2d(track, s, d):
    """frenet_to_world over a batch. s, d: (E, N) float64 [m] -> x, y, heading: (E, N) float64."""
    n_env, n_veh = s.shape
    x = np.empty((n_env, n_veh), dtype=np.float64)
    y = np.empty((n_env, n_veh), dtype=np.float64)
    heading = np.empty((n_env, n_veh), dtype=np.float64)
    for e in range(n_env):
        for j in range(n_veh):
            x[e, j], y[e, j], heading[e, j] = frenet_to_world(track, s[e, j], d[e, j])
    return x, y, heading


@njit(cache=True)
def world_to_frenet_batch(track, x, y):
    """Vectorised world_to_frenet. x, y: (n,) float64 [m] -> s, d: (n,) float64 [m]."""
    n = x.shape[0]
    s = np.empty(n, dtype=np.float64)
    d = np.empty(n, dtype=np.float64)
    for j in range(n):
        s[j], d[j] = world_to_frenet(track, x[j], y[j])
    return s, d
