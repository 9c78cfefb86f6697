"""The lane-ID image renderer's numba kernels and the track's piece table (hwysim/raster.py is the interface).

(One file: the piece and candidate table columns below are shared by every kernel; numba compiles them together.)

How it is fast (5000 pixels per image; hwysim/benchmarks/raster.py measures images per second).
Per image, the ego's distance to every "piece" of the reference line is computed once (pieces = the track's
straights, and its arcs cut into pieces of at most 180 deg); only pieces within ``dmin + 2 * COVER_RADIUS_M``
of the ego can hold the nearest point of any pixel (triangle inequality; COVER_RADIUS_M bounds the pixel
and nearby object-centre distances from the ego), so the projection stays exact while looking at 1..3
pieces. For a piece, "the pixel projects inside it" (0 <= u <= length on a straight; between the start and
end radial lines on an arc piece) is a pair of affine inequalities in (r, c). Where one piece holds the
whole image (most images), each pixel needs only an affine lateral offset and a floor (straight), or its
squared distance to the arc centre compared with the squared radii of the lane edges (arc; no square root),
in loops that LLVM vectorises (unsigned column indices, so numba emits no negative-index wraparound;
float64 floors and int32 column counters, which AVX2 converts four at a time).
Rows crossed by a joint are split into the column intervals of the pieces; where intervals overlap or
leave a gap (only off the road's neighbourhood, or exactly on a joint line by rounding) each pixel takes
the nearest piece, or the exact clamped-end projection. Inner helpers take plain arrays and scalars (never
TrackArrays) and are compiled without the numba runtime (no reference counting per call).

Assumption for exactness against world_to_frenet: pixels are closer to the reference line than the radius
of the arcs near them (true for the built-in tracks: radii >= 120 m, image half-diagonal 32.5 m). Only
pixels lying exactly on a lane edge or a joint line (a set of measure zero, reached only through floating
point rounding) can differ from the per-pixel reference.

One image is drawn by `render_one` in four named steps: `candidate_pieces` (which pieces can hold the nearest
point of a pixel, and each one's affine in-range conditions), the lane layer (`fill_whole_image` when one piece
holds the whole image, else `fill_row_mixed` row by row), `draw_vehicles` and `draw_ego`.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from hwysim.lane_image import (
    EGO_COL, EGO_PIXEL, EGO_ROW, IMAGE_ROWS, METRES_PER_PIXEL, OFF_ROAD, VEHICLE_PIXEL, VEHICLE_WIDTH_M, X_TOP_M,
    Y_LEFT_M,
)

# Inner kernels: no numba runtime, so calls pass arrays without reference counting (they never allocate).
_hot = njit(cache=True, nogil=True, _nrt=False)

IMAGE_RADIUS_M = math.hypot(EGO_ROW * METRES_PER_PIXEL, EGO_COL * METRES_PER_PIXEL)  # 32.5 >= any pixel
COVER_RADIUS_M = IMAGE_RADIUS_M + 15.0  # [m] objects with centres this close use the per-image pieces
MAX_PIECE_ANGLE_RAD = math.pi  # arcs are cut into pieces of at most 180 deg (an arc piece's "inside" is
# then the intersection of two half-planes)
MAX_LANES = 6  # hwysim.track.LANES_RANGE[1]

# Piece table columns (float64 (P, N_PIECE_FIELDS)).
P_KIND = 0  # 0 straight, 1 arc
P_X0, P_Y0, P_C0, P_S0 = 1, 2, 3, 4  # start point [m], cos/sin of the start heading
P_X1, P_Y1, P_C1, P_S1 = 5, 6, 7, 8  # end point [m], cos/sin of the end heading
P_LEN = 9  # [m] reference length
P_CX, P_CY = 10, 11  # arc centre [m]
P_A0X, P_A0Y, P_A1X, P_A1Y = 12, 13, 14, 15  # unit radial vectors (centre -> start / end point)
P_SIGN = 16  # +1 left arc, -1 right arc
P_INVK = 17  # 1 / kappa [m] (signed)
P_SEG = 18  # index of the track segment the piece belongs to
P_T = 19  # 19..24: arc lane thresholds sign*rho_k^2 of the lower edge of lane k (k < n_lanes; -inf padding)
P_TOFF = 25  # sign*rho^2 of the outer left road edge: off-road beyond it
N_PIECE_FIELDS = 26

# Per-image candidate table columns (float64 (P, N_CAND_FIELDS)); every g is (value at (0,0), per row,
# per column) of an affine function of the pixel indices.
C_KIND = 0
C_GA = 1  # 1..3: first in-range condition, >= 0 inside
C_GB = 4  # 4..6: second in-range condition
C_E1 = 7  # 7..9: straight: lateral offset d; arc: vx (pixel - centre)
C_E2 = 10  # 10..12: arc: vy
C_INVK = 13
C_SIGN = 14
C_PIECE = 15
C_CLASS = 16  # 0 none of the image in range, 1 part, 2 all of it
N_CAND_FIELDS = 17

_MPP = float(METRES_PER_PIXEL)
_X_TOP = float(X_TOP_M)
_Y_LEFT = float(Y_LEFT_M)
_X_BOTTOM = float(X_TOP_M - (IMAGE_ROWS - 1) * METRES_PER_PIXEL)  # -19.75
_COVER = float(COVER_RADIUS_M)
_HALF_VEHICLE_W = 0.5 * VEHICLE_WIDTH_M
_OFF = np.uint8(OFF_ROAD)
_VEH = np.uint8(VEHICLE_PIXEL)
_EGO = np.uint8(EGO_PIXEL)


# ---- the track as pieces (built once per track, in Python) --------------------------------------------

def _pose_on_segment(x0, y0, h0, kappa, u):
    """(x, y, heading) at distance u along a segment (same chord form as hwysim.geometry)."""
    phi = kappa * u
    half = 0.5 * phi
    factor = math.sin(half) / half if abs(half) > 1e-9 else 1.0 - half * half / 6.0
    chord = u * factor
    return x0 + chord * math.cos(h0 + half), y0 + chord * math.sin(h0 + half), h0 + phi


def build_pieces(arrays) -> np.ndarray:
    """Piece table (P, N_PIECE_FIELDS) float64 of a TrackArrays: straights as they are, arcs cut into
    ceil(angle / 180 deg) equal pieces (cutting changes no distance to the reference line).

    Arc pieces also carry the lane thresholds of the pixel test, which needs no square root: with rho the
    distance to the arc centre, d = 1/kappa - sign * rho, so with the edge radius rho_k = sign * (1/kappa - e_k)
    (> 0: tracks keep 1 - kappa * e > 0.5 on every edge), "d >= e_k" is sign * rho^2 <= sign * rho_k^2, for
    the lane edges e_k = (k - 1/2) w, k = 0..n_lanes."""
    rows = []
    for i in range(arrays.seg_s0.shape[0]):
        kappa = float(arrays.seg_curvature[i])
        length = float(arrays.seg_length[i])
        x0, y0, h0 = float(arrays.seg_x0[i]), float(arrays.seg_y0[i]), float(arrays.seg_heading0[i])
        if kappa == 0.0:
            n_pieces = 1
        else:
            n_pieces = max(1, int(math.ceil(abs(kappa) * length / MAX_PIECE_ANGLE_RAD - 1e-9)))
        cx = x0 - math.sin(h0) / kappa if kappa != 0.0 else 0.0
        cy = y0 + math.cos(h0) / kappa if kappa != 0.0 else 0.0
        sign = 1.0 if kappa > 0.0 else -1.0
        for p in range(n_pieces):
            u_a = length * p / n_pieces
            u_b = length * (p + 1) / n_pieces
            xa, ya, ha = _pose_on_segment(x0, y0, h0, kappa, u_a)
            xb, yb, hb = _pose_on_segment(x0, y0, h0, kappa, u_b)
            row = np.zeros(N_PIECE_FIELDS)
            row[P_KIND] = 0.0 if kappa == 0.0 else 1.0
            row[P_X0], row[P_Y0], row[P_C0], row[P_S0] = xa, ya, math.cos(ha), math.sin(ha)
            row[P_X1], row[P_Y1], row[P_C1], row[P_S1] = xb, yb, math.cos(hb), math.sin(hb)
            row[P_LEN] = u_b - u_a
            if kappa != 0.0:
                row[P_CX], row[P_CY] = cx, cy
                # radial unit vector centre -> point: sign * (sin h, -cos h)
                row[P_A0X], row[P_A0Y] = sign * math.sin(ha), -sign * math.cos(ha)
                row[P_A1X], row[P_A1Y] = sign * math.sin(hb), -sign * math.cos(hb)
                row[P_SIGN] = sign
                row[P_INVK] = 1.0 / kappa
            row[P_SEG] = float(i)
            row[P_T:P_T + MAX_LANES] = -np.inf
            if kappa != 0.0:
                w = float(arrays.lane_width)
                n_lanes = int(arrays.n_lanes)
                for k in range(n_lanes + 1):
                    rho = sign * (1.0 / kappa - (k - 0.5) * w)  # [m] > 0
                    threshold = sign * rho * rho
                    if k < n_lanes:
                        row[P_T + k] = threshold
                    else:
                        row[P_TOFF] = threshold
            rows.append(row)
    table = np.ascontiguousarray(np.stack(rows), dtype=np.float64)
    table.setflags(write=False)
    return table


_PIECES_CACHE: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def track_pieces(arrays) -> np.ndarray:
    """The cached piece table of a TrackArrays (keyed by its seg_s0 array, which the cache keeps alive)."""
    key = id(arrays.seg_s0)
    hit = _PIECES_CACHE.get(key)
    if hit is not None and hit[0] is arrays.seg_s0:
        return hit[1]
    table = build_pieces(arrays)
    _PIECES_CACHE[key] = (arrays.seg_s0, table)
    return table


# ---- numba kernels (plain arrays and scalars only) ------------------------------------------------------

@_hot
def _project_piece(pc, p, x, y):
    """Exact nearest point of piece p to world (x, y): (inside, d [m], distance [m], tangent x, tangent y).

    inside: (x, y) projects inside the piece (then distance == |d|); else the nearer end point is used and d
    is the lateral component relative to that end's normal (as hwysim.geometry._project_on_segment).
    """
    if pc[p, P_KIND] == 0.0:
        tx = pc[p, P_C0]
        ty = pc[p, P_S0]
        rx = x - pc[p, P_X0]
        ry = y - pc[p, P_Y0]
        u = rx * tx + ry * ty
        d = -rx * ty + ry * tx
        if u >= 0.0 and u <= pc[p, P_LEN]:
            return True, d, abs(d), tx, ty
    else:
        sign = pc[p, P_SIGN]
        vx = x - pc[p, P_CX]
        vy = y - pc[p, P_CY]
        ga = sign * (pc[p, P_A0X] * vy - pc[p, P_A0Y] * vx)
        gb = sign * (vx * pc[p, P_A1Y] - vy * pc[p, P_A1X])
        if ga >= 0.0 and gb >= 0.0:
            rho = math.sqrt(vx * vx + vy * vy)
            d = pc[p, P_INVK] - sign * rho
            if rho > 0.0:
                return True, d, abs(d), -sign * vy / rho, sign * vx / rho
            return True, d, abs(d), pc[p, P_C0], pc[p, P_S0]
    xs = x - pc[p, P_X0]
    ys = y - pc[p, P_Y0]
    xe = x - pc[p, P_X1]
    ye = y - pc[p, P_Y1]
    dist_start = math.sqrt(xs * xs + ys * ys)
    dist_end = math.sqrt(xe * xe + ye * ye)
    if dist_start <= dist_end:
        c0 = pc[p, P_C0]
        s0 = pc[p, P_S0]
        return False, -xs * s0 + ys * c0, dist_start, c0, s0
    c1 = pc[p, P_C1]
    s1 = pc[p, P_S1]
    return False, -xe * s1 + ye * c1, dist_end, c1, s1


@_hot
def _nearest(pc, idx, n_idx, x, y):
    """Nearest of the pieces idx[:n_idx] (in index order, first on ties): (d [m], tangent x, tangent y)."""
    best = np.inf
    best_d = 0.0
    best_tx = 1.0
    best_ty = 0.0
    for k in range(n_idx):
        inside, d, dist, tx, ty = _project_piece(pc, idx[k], x, y)
        if dist < best:
            best = dist
            best_d = d
            best_tx = tx
            best_ty = ty
    return best_d, best_tx, best_ty


@_hot
def _column(c):
    """Column index c as a float64, through int32: AVX2 has no packed int64 -> float64 conversion, so `c * x`
    with an int64 c converts one column at a time; from int32 the loop stays vectorised. Exact for c < 2^31."""
    return np.float64(np.int32(c))


@_hot
def _lane_value(d, half_w, inv_w, left_edge, top_lane):
    """Pixel value of lateral offset d: lane_of_offset(d) + 1, or 0 off-road (branch-free).

    np.floor keeps the floor a float64 (math.floor's int64 result needs a float64 -> int64 conversion that
    AVX2 has only one value at a time; the values are the same)."""
    f = np.floor((d + half_w) * inv_w)
    if f > top_lane:
        f = top_lane
    v = f + 1.0
    if d < -half_w or d > left_edge:
        v = 0.0
    return v


@_hot
def _fill_straight(out, b, r, lo, hi, d_row, d_col, half_w, inv_w, left_edge, top_lane):
    """Lane values of columns lo..hi (>= 0) of row r from an affine lateral offset d_row + c * d_col.

    Unsigned column indices: numba then emits no negative-index wraparound, and LLVM vectorises."""
    for c in range(lo, hi + 1):
        d = d_row + _column(c) * d_col
        out[b, r, np.uint64(c)] = np.uint8(_lane_value(d, half_w, inv_w, left_edge, top_lane))


@_hot
def _fill_arc(out, b, r, lo, hi, vx_row, vx_col, vy_row, vy_col, sign, t0, t1, t2, t3, t4, t5, t_off):
    """Lane values on an arc piece by squared-radius thresholds (see build_pieces): no square root.

    Up to three lanes (both built-in tracks) t3..t5 are the -inf padding, below every finite q, so the loop
    compares with t0..t2 only: the same values, half the comparisons."""
    if t3 == -np.inf:
        for c in range(lo, hi + 1):
            vx = vx_row + _column(c) * vx_col
            vy = vy_row + _column(c) * vy_col
            q = sign * (vx * vx + vy * vy)
            v = (1 if q <= t0 else 0) + (1 if q <= t1 else 0) + (1 if q <= t2 else 0)
            if q < t_off:
                v = 0
            out[b, r, np.uint64(c)] = np.uint8(v)
        return
    for c in range(lo, hi + 1):
        vx = vx_row + _column(c) * vx_col
        vy = vy_row + _column(c) * vy_col
        q = sign * (vx * vx + vy * vy)
        v = ((1 if q <= t0 else 0) + (1 if q <= t1 else 0) + (1 if q <= t2 else 0)
             + (1 if q <= t3 else 0) + (1 if q <= t4 else 0) + (1 if q <= t5 else 0))
        if q < t_off:
            v = 0
        out[b, r, np.uint64(c)] = np.uint8(v)


@_hot
def _fill_interval(pc, cand, k, out, b, r, lo, hi, half_w, inv_w, left_edge, top_lane):
    """Lane values of columns lo..hi of row r, all projecting inside candidate k."""
    if cand[k, C_KIND] == 0.0:
        _fill_straight(out, b, r, lo, hi, cand[k, C_E1] + r * cand[k, C_E1 + 1], cand[k, C_E1 + 2],
                       half_w, inv_w, left_edge, top_lane)
    else:
        p = np.int64(cand[k, C_PIECE])
        _fill_arc(out, b, r, lo, hi, cand[k, C_E1] + r * cand[k, C_E1 + 1], cand[k, C_E1 + 2],
                  cand[k, C_E2] + r * cand[k, C_E2 + 1], cand[k, C_E2 + 2], cand[k, C_SIGN],
                  pc[p, P_T], pc[p, P_T + 1], pc[p, P_T + 2], pc[p, P_T + 3], pc[p, P_T + 4], pc[p, P_T + 5],
                  pc[p, P_TOFF])


@_hot
def _interval(g0, gr, gc, r, lo, hi):
    """Shrink [lo, hi] to the columns c with g0 + r*gr + c*gc >= 0."""
    g = g0 + r * gr
    if gc > 0.0:
        bound = -g / gc
        if bound > lo:
            lo = np.int64(math.ceil(min(bound, 1e6)))
    elif gc < 0.0:
        bound = -g / gc
        if bound < hi:
            hi = np.int64(math.floor(max(bound, -1e6)))
    elif g < 0.0:
        hi = lo - 1
    return lo, hi


@_hot
def _affine_class(g0, gr, gc, last_r, last_c):
    """0: g < 0 at all 4 corners, 2: g >= 0 at all 4 corners, 1: mixed."""
    n_in = 0
    for rr in (0.0, last_r):
        for cc in (0.0, last_c):
            if g0 + rr * gr + cc * gc >= 0.0:
                n_in += 1
    if n_in == 0:
        return 0
    if n_in == 4:
        return 2
    return 1


@_hot
def candidate_pieces(pc, ex, ey, p00x, p00y, drx, dry, dcx, dcy, last_r, last_c, cand_idx, cand, best):
    """Fill the candidate table with every piece that can hold the nearest point of a pixel or of a nearby
    object centre; returns (n_cand, n_partial, n_full, full_k): how many candidates, how many hold part of the
    image, how many all of it, and the last of those."""
    n_pieces = pc.shape[0]
    dmin = np.inf
    for p in range(n_pieces):
        inside, d, dist, tx, ty = _project_piece(pc, p, ex, ey)
        best[p] = dist
        if dist < dmin:
            dmin = dist
    limit = dmin + 2.0 * _COVER + 1e-6
    n_cand = 0
    n_partial = 0
    n_full = 0
    full_k = 0
    for p in range(n_pieces):
        if best[p] > limit:
            continue
        k = n_cand
        cand_idx[k] = p
        n_cand += 1
        cand[k, C_PIECE] = p
        if pc[p, P_KIND] == 0.0:
            tx = pc[p, P_C0]
            ty = pc[p, P_S0]
            qx = p00x - pc[p, P_X0]
            qy = p00y - pc[p, P_Y0]
            cand[k, C_KIND] = 0.0
            # u = (P - P0) . t ; in range: u >= 0 and length - u >= 0
            cand[k, C_GA] = qx * tx + qy * ty
            cand[k, C_GA + 1] = drx * tx + dry * ty
            cand[k, C_GA + 2] = dcx * tx + dcy * ty
            cand[k, C_GB] = pc[p, P_LEN] - cand[k, C_GA]
            cand[k, C_GB + 1] = -cand[k, C_GA + 1]
            cand[k, C_GB + 2] = -cand[k, C_GA + 2]
            # d = (P - P0) x t  (left positive)
            cand[k, C_E1] = -qx * ty + qy * tx
            cand[k, C_E1 + 1] = -drx * ty + dry * tx
            cand[k, C_E1 + 2] = -dcx * ty + dcy * tx
        else:
            sign = pc[p, P_SIGN]
            a0x = pc[p, P_A0X]
            a0y = pc[p, P_A0Y]
            a1x = pc[p, P_A1X]
            a1y = pc[p, P_A1Y]
            vx = p00x - pc[p, P_CX]
            vy = p00y - pc[p, P_CY]
            cand[k, C_KIND] = 1.0
            cand[k, C_GA] = sign * (a0x * vy - a0y * vx)
            cand[k, C_GA + 1] = sign * (a0x * dry - a0y * drx)
            cand[k, C_GA + 2] = sign * (a0x * dcy - a0y * dcx)
            cand[k, C_GB] = sign * (vx * a1y - vy * a1x)
            cand[k, C_GB + 1] = sign * (drx * a1y - dry * a1x)
            cand[k, C_GB + 2] = sign * (dcx * a1y - dcy * a1x)
            cand[k, C_E1] = vx
            cand[k, C_E1 + 1] = drx
            cand[k, C_E1 + 2] = dcx
            cand[k, C_E2] = vy
            cand[k, C_E2 + 1] = dry
            cand[k, C_E2 + 2] = dcy
            cand[k, C_INVK] = pc[p, P_INVK]
            cand[k, C_SIGN] = sign
        class_a = _affine_class(cand[k, C_GA], cand[k, C_GA + 1], cand[k, C_GA + 2], last_r, last_c)
        class_b = _affine_class(cand[k, C_GB], cand[k, C_GB + 1], cand[k, C_GB + 2], last_r, last_c)
        cls = min(class_a, class_b)
        if cls == 1:
            cls = 1 if (class_a > 0 and class_b > 0) else 0
        cand[k, C_CLASS] = cls
        if cls == 1:
            n_partial += 1
        elif cls == 2:
            n_full += 1
            full_k = k
    return n_cand, n_partial, n_full, full_k


@_hot
def fill_whole_image(pc, cand, k, out, b, half_w, inv_w, left_edge, top_lane):
    """The lane layer when candidate k holds the whole image."""
    n_rows = out.shape[1]
    n_cols = out.shape[2]
    if cand[k, C_KIND] == 0.0:
        for r in range(n_rows):
            _fill_straight(out, b, r, 0, n_cols - 1, cand[k, C_E1] + r * cand[k, C_E1 + 1],
                           cand[k, C_E1 + 2], half_w, inv_w, left_edge, top_lane)
    else:  # the piece's numbers read once per image, not per row through _fill_interval (faster)
        p = np.int64(cand[k, C_PIECE])
        vx0, vx_row, vx_col = cand[k, C_E1], cand[k, C_E1 + 1], cand[k, C_E1 + 2]
        vy0, vy_row, vy_col = cand[k, C_E2], cand[k, C_E2 + 1], cand[k, C_E2 + 2]
        sign, t_off = cand[k, C_SIGN], pc[p, P_TOFF]
        t0, t1, t2 = pc[p, P_T], pc[p, P_T + 1], pc[p, P_T + 2]
        t3, t4, t5 = pc[p, P_T + 3], pc[p, P_T + 4], pc[p, P_T + 5]
        for r in range(n_rows):
            _fill_arc(out, b, r, np.int64(0), n_cols - 1, vx0 + r * vx_row, vx_col, vy0 + r * vy_row, vy_col, sign,
                      t0, t1, t2, t3, t4, t5, t_off)


@_hot
def fill_row_mixed(pc, cand, n_cand, cand_idx, out, b, r, p00x, p00y, drx, dry, dcx, dcy, half_w, inv_w,
                   left_edge, top_lane, best, iv_k, iv_lo, iv_hi):
    """Row r of the lane layer when several pieces share the image: the column interval of each piece; where
    they are disjoint and cover the row, each fills its own; else the nearest piece per pixel, and the exact
    clamped projection for a pixel inside none."""
    n_cols = out.shape[2]
    n_iv = 0
    covered = 0
    for k in range(n_cand):
        if cand[k, C_CLASS] == 0.0:
            continue
        lo, hi = _interval(cand[k, C_GA], cand[k, C_GA + 1], cand[k, C_GA + 2], r, 0, n_cols - 1)
        lo, hi = _interval(cand[k, C_GB], cand[k, C_GB + 1], cand[k, C_GB + 2], r, lo, hi)
        if lo > hi:
            continue
        iv_k[n_iv] = k
        iv_lo[n_iv] = lo
        iv_hi[n_iv] = hi
        n_iv += 1
        covered += hi - lo + 1
    disjoint = covered == n_cols
    if disjoint:
        for i in range(n_iv):
            for j in range(i):
                if iv_lo[i] <= iv_hi[j] and iv_lo[j] <= iv_hi[i]:
                    disjoint = False
    if disjoint:
        for i in range(n_iv):
            _fill_interval(pc, cand, iv_k[i], out, b, r, iv_lo[i], iv_hi[i], half_w, inv_w, left_edge,
                           top_lane)
        return
    # overlaps or gaps: nearest piece per pixel
    for c in range(n_cols):
        best[c] = np.inf
    for i in range(n_iv):
        k = iv_k[i]
        lo = iv_lo[i]
        hi = iv_hi[i]
        if cand[k, C_KIND] == 0.0:
            d_row = cand[k, C_E1] + r * cand[k, C_E1 + 1]
            d_col = cand[k, C_E1 + 2]
            for c in range(lo, hi + 1):
                d = d_row + _column(c) * d_col
                ad = abs(d)
                if ad < best[c]:
                    best[c] = ad
                    out[b, r, c] = np.uint8(_lane_value(d, half_w, inv_w, left_edge, top_lane))
        else:
            vx_row = cand[k, C_E1] + r * cand[k, C_E1 + 1]
            vx_col = cand[k, C_E1 + 2]
            vy_row = cand[k, C_E2] + r * cand[k, C_E2 + 1]
            vy_col = cand[k, C_E2 + 2]
            invk = cand[k, C_INVK]
            sign = cand[k, C_SIGN]
            for c in range(lo, hi + 1):
                vx = vx_row + _column(c) * vx_col
                vy = vy_row + _column(c) * vy_col
                d = invk - sign * math.sqrt(vx * vx + vy * vy)
                ad = abs(d)
                if ad < best[c]:
                    best[c] = ad
                    out[b, r, c] = np.uint8(_lane_value(d, half_w, inv_w, left_edge, top_lane))
    for c in range(n_cols):
        if best[c] == np.inf:  # inside no candidate piece: exact clamped projection
            px = p00x + r * drx + c * dcx
            py = p00y + r * dry + c * dcy
            d, tx, ty = _nearest(pc, cand_idx, n_cand, px, py)
            out[b, r, c] = np.uint8(_lane_value(d, half_w, inv_w, left_edge, top_lane))


@_hot
def draw_vehicles(pc, ex, ey, ch, sh, ox, oy, olen, oval, b, out, all_idx, cand_idx, n_cand):
    """Every valid object of image b as a VEHICLE_PIXEL rectangle along the road tangent at its centre."""
    n_rows = out.shape[1]
    n_cols = out.shape[2]
    n_pieces = pc.shape[0]
    n_obj = ox.shape[1]
    for j in range(n_obj):
        if not oval[b, j]:
            continue
        cx_o = ox[b, j]
        cy_o = oy[b, j]
        length = olen[b, j]
        if not (math.isfinite(cx_o) and math.isfinite(cy_o) and length > 0.0 and math.isfinite(length)):
            continue
        half_l = 0.5 * length
        reach = math.sqrt(half_l * half_l + _HALF_VEHICLE_W * _HALF_VEHICLE_W)
        if cx_o - reach > _X_TOP or cx_o + reach < _X_BOTTOM or abs(cy_o) - reach > _Y_LEFT:
            continue
        wx = ex + cx_o * ch - cy_o * sh
        wy = ey + cx_o * sh + cy_o * ch
        if math.sqrt(cx_o * cx_o + cy_o * cy_o) <= _COVER:
            d, tx, ty = _nearest(pc, cand_idx, n_cand, wx, wy)
        else:
            d, tx, ty = _nearest(pc, all_idx, n_pieces, wx, wy)
        fx = tx * ch + ty * sh  # road tangent in the ego frame
        fy = -tx * sh + ty * ch
        # rows whose centre x can be inside: |x - cx_o| <= half_l |fx| + half_w |fy|
        ext_x = half_l * abs(fx) + _HALF_VEHICLE_W * abs(fy)
        r_lo = max(0, np.int64(math.floor((_X_TOP - (cx_o + ext_x)) / _MPP)))
        r_hi = min(n_rows - 1, np.int64(math.ceil((_X_TOP - (cx_o - ext_x)) / _MPP)))
        ext_y = half_l * abs(fy) + _HALF_VEHICLE_W * abs(fx)
        c_lo = max(0, np.int64(math.floor((_Y_LEFT - (cy_o + ext_y)) / _MPP)))
        c_hi = min(n_cols - 1, np.int64(math.ceil((_Y_LEFT - (cy_o - ext_y)) / _MPP)))
        for r in range(r_lo, r_hi + 1):
            qx = (_X_TOP - r * _MPP) - cx_o
            for c in range(c_lo, c_hi + 1):
                qy = (_Y_LEFT - c * _MPP) - cy_o
                along = qx * fx + qy * fy
                across = -qx * fy + qy * fx
                if abs(along) <= half_l and abs(across) <= _HALF_VEHICLE_W:
                    out[b, r, np.uint64(c)] = _VEH


@_hot
def draw_ego(out, b, ego_r0, ego_r1, ego_c0, ego_c1):
    for r in range(ego_r0, ego_r1 + 1):
        for c in range(ego_c0, ego_c1 + 1):
            out[b, r, np.uint64(c)] = _EGO


@_hot
def render_one(pc, lane_w, n_lanes, ex, ey, eh, ox, oy, olen, oval, b, ego_r0, ego_r1, ego_c0, ego_c1,
               out, all_idx, cand_idx, cand, best, iv_k, iv_lo, iv_hi):
    """Image b of the batch: the lane layer, the vehicles, the ego footprint (all-OFF_ROAD for a non-finite pose)."""
    n_rows = out.shape[1]
    n_cols = out.shape[2]
    if not (math.isfinite(ex) and math.isfinite(ey) and math.isfinite(eh)):
        for r in range(n_rows):
            for c in range(n_cols):
                out[b, r, c] = _OFF
        return
    half_w = 0.5 * lane_w
    inv_w = 1.0 / lane_w
    left_edge = (n_lanes - 0.5) * lane_w
    top_lane = float(n_lanes - 1)
    ch = math.cos(eh)
    sh = math.sin(eh)
    # pixel centre world position: P = P00 + r * (drx, dry) + c * (dcx, dcy)
    p00x = ex + _X_TOP * ch - _Y_LEFT * sh
    p00y = ey + _X_TOP * sh + _Y_LEFT * ch
    drx = -_MPP * ch
    dry = -_MPP * sh
    dcx = _MPP * sh
    dcy = -_MPP * ch
    n_cand, n_partial, n_full, full_k = candidate_pieces(pc, ex, ey, p00x, p00y, drx, dry, dcx, dcy,
                                                         float(n_rows - 1), float(n_cols - 1), cand_idx, cand,
                                                         best)
    if n_full == 1 and n_partial == 0:  # one piece holds the whole image
        fill_whole_image(pc, cand, full_k, out, b, half_w, inv_w, left_edge, top_lane)
    else:
        for r in range(n_rows):
            fill_row_mixed(pc, cand, n_cand, cand_idx, out, b, r, p00x, p00y, drx, dry, dcx, dcy, half_w, inv_w,
                           left_edge, top_lane, best, iv_k, iv_lo, iv_hi)
    draw_vehicles(pc, ex, ey, ch, sh, ox, oy, olen, oval, b, out, all_idx, cand_idx, n_cand)
    draw_ego(out, b, ego_r0, ego_r1, ego_c0, ego_c1)


@njit(cache=True, nogil=True)
def render_range(pc, lane_w, n_lanes, ego_x, ego_y, ego_h, obj_x, obj_y, obj_len, obj_valid,
                 ego_r0, ego_r1, ego_c0, ego_c1, out, start, stop):
    """Render images start..stop-1 of the batch into out (B, rows, cols) uint8."""
    n_pieces = pc.shape[0]
    all_idx = np.arange(n_pieces)
    cand_idx = np.empty(n_pieces, dtype=np.int64)
    cand = np.zeros((n_pieces, N_CAND_FIELDS), dtype=np.float64)
    best = np.empty(max(n_pieces, out.shape[2]), dtype=np.float64)
    iv_k = np.empty(n_pieces, dtype=np.int64)
    iv_lo = np.empty(n_pieces, dtype=np.int64)
    iv_hi = np.empty(n_pieces, dtype=np.int64)
    for b in range(start, stop):
        render_one(pc, lane_w, n_lanes, ego_x[b], ego_y[b], ego_h[b], obj_x, obj_y, obj_len, obj_valid, b,
                   ego_r0, ego_r1, ego_c0, ego_c1, out, all_idx, cand_idx, cand, best, iv_k, iv_lo, iv_hi)
