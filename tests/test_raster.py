"""Lane-ID image renderer (hwysim.raster) vs a slow per-pixel reference, plus known pixels.

Reference: for every pixel centre, geometry.world_to_frenet on its world position and geometry.lane_of_offset;
vehicles as point-in-rotated-rectangle with the heading of the reference line at world_to_frenet(object).s;
the ego as an axis-aligned rectangle. Tolerance: at most MAX_DIFF_PER_IMAGE pixels per image may differ,
and only where the pixel centre lies on a lane edge, a segment joint line or a rectangle side up to
floating-point rounding (the renderer computes the same quantities with different but equally exact
arithmetic); this is checked by requiring every differing pixel to take a value that the reference has
in its 3x3 neighbourhood. In practice (random poses) no pixel differs.
"""
import math
import os
import subprocess
import sys
from functools import lru_cache

import numpy as np
import pytest

from hwysim import geometry as geo
from hwysim import raster
from hwysim.raster import (
    EGO_COL, EGO_PIXEL, EGO_ROW, IMAGE_COLS, IMAGE_ROWS, METRES_PER_PIXEL, OFF_ROAD, VEHICLE_PIXEL,
    VEHICLE_WIDTH_M, render_lane_images,
)
from hwysim.track import track_from_dict

from helpers import track

MAX_DIFF_PER_IMAGE = 3
K = 20


def get_track(name: str):
    """train, eval, clockwise (tests/helpers.py, each built once per session: clockwise is a right-turning loop
    with tight 180 deg arcs, R 100 m, cut into two pieces, and an S-bump of 30/-60/30 deg) or five_lanes."""
    return five_lane_track() if name == "five_lanes" else track(name)


# Five lanes: the arcs' lane thresholds t3, t4 are real, not the -inf padding of three lanes or fewer, so the
# renderer's general arc loop is compared with the reference too (the built-in tracks take its 3-lane loop).
FIVE_LANES = {
    "name": "five_lanes", "lanes": 5, "lane_width_m": 3.5, "start_x_m": 0.0, "start_y_m": 0.0,
    "start_heading_deg": 0.0,
    "segment": [{"kind": "straight", "length_m": 400.0}, {"kind": "arc", "radius_m": 150.0, "angle_deg": 180.0},
                {"kind": "straight", "length_m": 400.0}, {"kind": "arc", "radius_m": 150.0, "angle_deg": 180.0}],
    "zone": [{"start_m": 0.0, "limit_kmh": 80}],
}


@lru_cache(maxsize=1)
def five_lane_track():
    return track_from_dict(FIVE_LANES, "five lanes (test)")


# ---- slow reference ---------------------------------------------------------------------------------------

def ref_pixel_centres():
    rows = np.arange(IMAGE_ROWS)
    cols = np.arange(IMAGE_COLS)
    x_fwd = (EGO_ROW - rows - 0.5) * METRES_PER_PIXEL
    y_left = (EGO_COL - cols - 0.5) * METRES_PER_PIXEL
    return x_fwd, y_left


def ref_image(track, ex, ey, eh, ox, oy, olen, oval, ego_length=4.7, ego_width=1.85):
    a = track.arrays
    x_fwd, y_left = ref_pixel_centres()
    c, s = math.cos(eh), math.sin(eh)
    img = np.zeros((IMAGE_ROWS, IMAGE_COLS), dtype=np.uint8)
    for r in range(IMAGE_ROWS):
        for col in range(IMAGE_COLS):
            px = ex + x_fwd[r] * c - y_left[col] * s
            py = ey + x_fwd[r] * s + y_left[col] * c
            _, d = geo.world_to_frenet(a, px, py)
            lane = geo.lane_of_offset(a, d)
            img[r, col] = OFF_ROAD if lane < 0 else lane + 1
    xx, yy = np.meshgrid(x_fwd, y_left, indexing="ij")
    for j in range(len(ox)):
        if not oval[j] or not olen[j] > 0:
            continue
        wx = ex + ox[j] * c - oy[j] * s
        wy = ey + ox[j] * s + oy[j] * c
        s_obj, _ = geo.world_to_frenet(a, wx, wy)
        _, _, road_heading = geo.frenet_to_world(a, s_obj, 0.0)
        rel = road_heading - eh
        fx, fy = math.cos(rel), math.sin(rel)
        qx, qy = xx - ox[j], yy - oy[j]
        inside = (np.abs(qx * fx + qy * fy) <= 0.5 * olen[j]) & (np.abs(-qx * fy + qy * fx) <= 0.5 * VEHICLE_WIDTH_M)
        img[inside] = VEHICLE_PIXEL
    ego = (np.abs(xx) <= 0.5 * ego_length) & (np.abs(yy) <= 0.5 * ego_width)
    img[ego] = EGO_PIXEL
    return img


def assert_matches_reference(img, ref, label):
    diff = np.argwhere(img != ref)
    assert len(diff) <= MAX_DIFF_PER_IMAGE, f"{label}: {len(diff)} pixels differ, first {diff[:5].tolist()}"
    for r, c in diff:
        window = ref[max(r - 1, 0):r + 2, max(c - 1, 0):c + 2]
        assert img[r, c] in window, f"{label}: pixel {(r, c)} = {img[r, c]} is not a boundary value of {window}"


# ---- scenes -----------------------------------------------------------------------------------------------

def objects_near(track, rng, s_ego, ex, ey, eh, n_valid, spread=40.0):
    """K object slots: n_valid vehicles at random lanes within +-spread m along the road (ego frame)."""
    a = track.arrays
    s = (s_ego + rng.uniform(-spread, spread, K)) % a.ref_length
    d = rng.integers(0, a.n_lanes, K) * a.lane_width + rng.normal(0, 0.5, K)
    wx, wy, _ = geo.frenet_to_world_batch(a, s, d)
    c, sn = math.cos(eh), math.sin(eh)
    ox = (wx - ex) * c + (wy - ey) * sn
    oy = -(wx - ex) * sn + (wy - ey) * c
    olen = rng.uniform(3.5, 16.0, K)
    oval = np.arange(K) < n_valid
    ox[~oval] = np.nan  # invalid slots may hold garbage
    return ox, oy, olen, oval


def scene_poses(track, rng, n_random):
    """Reference arc lengths: random, every joint +-0.5 / 10 m, the lap seam, arc middles."""
    a = track.arrays
    s = list(rng.uniform(0, a.ref_length, n_random))
    for s0 in a.seg_s0:
        s += [s0 - 10.0, s0 - 0.5, s0 + 0.3, s0 + 12.0]
    s += [0.0, a.ref_length - 0.2, 1e-9, a.ref_length - 25.0]
    for i in np.nonzero(a.seg_curvature != 0.0)[0]:
        s.append(a.seg_s0[i] + 0.5 * a.seg_length[i])
    return np.mod(np.array(s), a.ref_length)


def make_batch(track, rng, n_random):
    a = track.arrays
    s = scene_poses(track, rng, n_random)
    n = len(s)
    d = rng.uniform(-3.0, (a.n_lanes - 1) * a.lane_width + 3.0, n)
    ex, ey, eh = geo.frenet_to_world_batch(a, s, d)
    eh = eh + rng.normal(0.0, 0.05, n)
    eh[::7] += rng.uniform(-math.pi, math.pi, len(eh[::7]))  # some far-off headings (general path)
    ox = np.zeros((n, K))
    oy = np.zeros((n, K))
    olen = np.zeros((n, K))
    oval = np.zeros((n, K), dtype=bool)
    for b in range(n):
        ox[b], oy[b], olen[b], oval[b] = objects_near(track, rng, s[b], ex[b], ey[b], eh[b], rng.integers(0, K + 1))
    return ex, ey, eh, ox, oy, olen, oval


@pytest.mark.parametrize("name", ["train", "eval", "clockwise", "five_lanes"])
def test_matches_per_pixel_reference(name):
    track = get_track(name)
    rng = np.random.default_rng({"train": 1, "eval": 2, "clockwise": 3, "five_lanes": 4}[name])
    ex, ey, eh, ox, oy, olen, oval = make_batch(track, rng, 6)
    imgs = render_lane_images(track, ex, ey, eh, ox, oy, olen, oval)
    assert imgs.shape == (len(ex), IMAGE_ROWS, IMAGE_COLS) and imgs.dtype == np.uint8
    total_diff = 0
    for b in range(len(ex)):
        ref = ref_image(track, ex[b], ey[b], eh[b], ox[b], oy[b], olen[b], oval[b])
        assert_matches_reference(imgs[b], ref, f"{name} image {b}")
        total_diff += int((imgs[b] != ref).sum())
    assert total_diff <= 5
    assert (imgs == VEHICLE_PIXEL).any() and (imgs == 1).any() and (imgs == OFF_ROAD).any()


def test_off_road_ego_and_odd_sizes():
    track = get_track("eval")
    a = track.arrays
    ex, ey, eh = geo.frenet_to_world_batch(a, np.array([500.0, 1200.0, 3000.0]), np.array([-25.0, 30.0, -6.0]))
    eh = eh + np.array([0.0, 1.0, 2.5])
    ox = np.array([[0.0, 5.0, -3.0], [12.0, 0.0, 0.0], [-15.0, 3.0, 0.0]])
    oy = np.array([[0.0, 2.0, -1.0], [-4.0, 0.0, 0.0], [6.0, 1.0, 0.0]])
    olen = np.array([[30.0, 4.0, 0.0], [8.0, -1.0, 4.0], [5.0, 4.5, 1.0]])
    oval = np.ones((3, 3), dtype=bool)
    imgs = render_lane_images(track, ex, ey, eh, ox, oy, olen, oval, ego_length=6.0, ego_width=0.0)
    for b in range(3):
        ref = ref_image(track, ex[b], ey[b], eh[b], ox[b], oy[b], olen[b], oval[b], 6.0, 0.0)
        assert_matches_reference(imgs[b], ref, f"odd image {b}")
    assert not (imgs == EGO_PIXEL).any()


# ---- known pixels -----------------------------------------------------------------------------------------

def render_at(track, s, lane, objects=(), heading_offset=0.0, **kw):
    """One image with the ego on lane `lane` centre at s, aligned with the road; objects: (x, y, length)."""
    a = track.arrays
    ex, ey, eh = geo.frenet_to_world(a, s, lane * a.lane_width)
    ox = np.zeros((1, K))
    oy = np.zeros((1, K))
    olen = np.zeros((1, K))
    oval = np.zeros((1, K), dtype=bool)
    for j, (x, y, length) in enumerate(objects):
        ox[0, j], oy[0, j], olen[0, j], oval[0, j] = x, y, length, True
    img = render_lane_images(track, np.array([ex]), np.array([ey]), np.array([eh + heading_offset]),
                             ox, oy, olen, oval, **kw)
    return img[0]


def test_pixel_geometry_constants():
    x_fwd, y_left = raster.pixel_centres_ego_frame()
    assert x_fwd[0] == 29.75 and x_fwd[-1] == -19.75 and x_fwd[EGO_ROW] == -0.25 and x_fwd[EGO_ROW - 1] == 0.25
    assert y_left[0] == 12.25 and y_left[-1] == -12.25 and y_left[EGO_COL] == -0.25
    assert raster.ego_footprint_box() == (55, 64, 23, 26)
    assert raster.ego_footprint_box(0.0, 1.85) == (0, -1, 0, -1)


def test_ego_lane_and_footprint_on_straight():
    track = get_track("train")  # s = 300: middle of the 750 m southern straight
    for lane in range(3):
        img = render_at(track, 300.0, lane)
        assert (img[55:65, 23:27] == EGO_PIXEL).all()
        assert (img == EGO_PIXEL).sum() == 40
        # the lane under the ego, just outside its footprint and with the footprint switched off
        for r, c in [(54, 25), (65, 24), (60, 22), (59, 27)]:
            assert img[r, c] == lane + 1
        bare = render_at(track, 300.0, lane, ego_length=0.0)
        assert (bare[55:65, 23:27] == lane + 1).all()
        assert not (bare == EGO_PIXEL).any()
        # straight road aligned with the image: every row identical
        assert (bare == bare[0]).all()


def test_off_road_edges():
    track = get_track("train")
    right = render_at(track, 300.0, 0, ego_length=0.0)
    # lane 0 centre at y = 0: road edge at y = -1.875 m -> columns 29.. are off-road (y_left <= -2.25)
    assert (right[:, 29:] == OFF_ROAD).all()
    assert (right[:, 25:29] == 1).all()
    assert (right[:, 0] == OFF_ROAD).all()  # y = 12.25 > 9.375 (left edge of lane 2)
    left = render_at(track, 300.0, 2, ego_length=0.0)
    # leftmost lane centre at y = 0: left edge at y = +1.875 m -> columns ..20 off-road
    assert (left[:, :21] == OFF_ROAD).all()
    assert (left[:, 21:25] == 3).all()
    assert (left[:, -1] == OFF_ROAD).all()  # y = -12.25 < -9.375


def boundary_col(row, lane_value):
    """First (leftmost) column holding lane_value in the row."""
    return int(np.nonzero(row == lane_value)[0][0])


def test_curves_bend_the_lanes():
    train = get_track("train")  # first arc: left, R 250 m, s = 750 .. 1142.7
    img = render_at(train, 946.0, 1, ego_length=0.0)
    low, top = boundary_col(img[EGO_ROW], 2), boundary_col(img[0], 2)
    # lane 1 left edge (y = 1.875 m at the ego) is about x^2 / (2 R) = 29.75^2 / 488 = 1.8 m further left
    assert top <= low - 3, (top, low)
    eval_track = get_track("eval")  # right arc R 150 m, s = 827.0 .. 984.1
    img = render_at(eval_track, 905.0, 1, ego_length=0.0)
    low, top = boundary_col(img[EGO_ROW], 2), boundary_col(img[0], 2)
    assert top >= low + 4, (top, low)
    # and the lanes stay monotonic across each row (no lane jumps) on both curves
    for row in img:
        on_road = row[row != OFF_ROAD]
        assert (np.diff(on_road.astype(int)) <= 0).all()


def test_vehicle_ahead_in_same_lane():
    track = get_track("train")
    img = render_at(track, 300.0, 1, objects=[(10.0, 0.0, 4.6)])
    # |x - 10| <= 2.3 -> rows 35..44; |y| <= 1.0 -> cols 23..26
    veh = np.argwhere(img == VEHICLE_PIXEL)
    assert veh[:, 0].min() == 35 and veh[:, 0].max() == 44
    assert veh[:, 1].min() == 23 and veh[:, 1].max() == 26
    assert len(veh) == 40
    assert img[34, 25] == 2 and img[45, 25] == 2 and img[40, 22] == 2 and img[40, 27] == 2


def test_vehicle_on_curve_is_rotated():
    track = get_track("eval")  # left arc R 120 m, s = 1104.1 .. 1355.4
    a = track.arrays
    s_ego = 1150.0
    ex, ey, eh = geo.frenet_to_world(a, s_ego, a.lane_width)
    s_obj = s_ego + 22.0
    wx, wy, oh = geo.frenet_to_world(a, s_obj, a.lane_width)
    c, sn = math.cos(eh), math.sin(eh)
    ox, oy = (wx - ex) * c + (wy - ey) * sn, -(wx - ex) * sn + (wy - ey) * c
    img = render_at(track, s_ego, 1, objects=[(ox, oy, 8.0)])
    veh = np.argwhere(img == VEHICLE_PIXEL)
    rows, cols = veh[:, 0], veh[:, 1]
    bbox = (rows.max() - rows.min() + 1) * (cols.max() - cols.min() + 1)
    assert len(veh) < 0.8 * bbox  # not an axis-aligned rectangle
    # heading ~ +0.18 rad relative to the ego (left curve): the front (top rows) lies further left
    mid = 0.5 * (rows.min() + rows.max())
    front_cols = cols[rows < mid].mean()  # front half centroid: (L/4) sin(0.18) = 0.36 m = 0.7 px left
    rear_cols = cols[rows > mid].mean()
    assert front_cols < rear_cols - 0.8, (front_cols, rear_cols)
    assert geo.wrap_angle(oh - eh) == pytest.approx(22.0 / 120.0, abs=1e-9)  # kappa * ds on the reference line
    ref = ref_image(track, ex, ey, eh, [ox], [oy], [8.0], [True])
    assert_matches_reference(img, ref, "rotated vehicle")


# ---- purity and code paths --------------------------------------------------------------------------------

def test_pure_deterministic_and_batch_independent():
    track = get_track("eval")
    rng = np.random.default_rng(7)
    ex, ey, eh, ox, oy, olen, oval = make_batch(track, rng, 20)
    first = render_lane_images(track, ex, ey, eh, ox, oy, olen, oval, threads=1)
    again = render_lane_images(track.arrays, ex, ey, eh, ox, oy, olen, oval, threads=2)
    out = np.full_like(first, 77)
    into = render_lane_images(track, ex, ey, eh, ox, oy, olen, oval, out=out)
    assert into is out
    np.testing.assert_array_equal(first, again)
    np.testing.assert_array_equal(first, out)
    part = render_lane_images(track, ex[5:9], ey[5:9], eh[5:9], ox[5:9], oy[5:9], olen[5:9], oval[5:9])
    np.testing.assert_array_equal(first[5:9], part)
    assert render_lane_images(track, ex[:0], ey[:0], eh[:0], ox[:0], oy[:0], olen[:0], oval[:0]).shape == (0, 100, 50)


def test_invalid_objects_not_drawn():
    track = get_track("train")
    drawn = render_at(track, 300.0, 1, objects=[(10.0, 0.0, 4.6), (-8.0, 3.6, 5.0)])
    assert (drawn == VEHICLE_PIXEL).sum() == 80
    a = track.arrays
    ex, ey, eh = geo.frenet_to_world(a, 300.0, a.lane_width)
    ox = np.array([[10.0, -8.0]])
    oy = np.array([[0.0, 3.6]])
    olen = np.array([[4.6, 5.0]])
    img = render_lane_images(track, [ex], [ey], [eh], ox, oy, olen, np.array([[False, False]]))
    assert not (img == VEHICLE_PIXEL).any()
    bare = render_at(track, 300.0, 1)
    np.testing.assert_array_equal(img[0], bare)
    img = render_lane_images(track, [ex], [ey], [eh], ox, oy, olen, np.array([[False, True]]))
    assert (img == VEHICLE_PIXEL).sum() == 40


def test_bad_inputs():
    track = get_track("train")
    with pytest.raises(ValueError):
        render_lane_images(track, [0.0], [0.0], [0.0], np.zeros((2, K)), np.zeros((2, K)), np.zeros((2, K)),
                           np.zeros((2, K), bool))
    with pytest.raises(ValueError):
        render_lane_images(track, [0.0], [0.0], [0.0], np.zeros((1, K)), np.zeros((1, K)), np.zeros((1, K)),
                           np.zeros((1, K), bool), out=np.zeros((1, 100, 50), np.int32))
    img = render_lane_images(track, [np.nan], [0.0], [0.0], np.zeros((1, K)), np.zeros((1, K)),
                             np.zeros((1, K)), np.zeros((1, K), bool))
    assert (img == OFF_ROAD).all()


_NOJIT_SCRIPT = """
import sys
import numba
import numpy as np
from hwysim import raster_kernels
from hwysim.raster import render_lane_images
assert numba.config.DISABLE_JIT and not hasattr(raster_kernels.render_one, "signatures")  # plain Python
from hwysim.track import load_track
args = np.load(sys.argv[1])
track = load_track(str(args["track"]))
img = render_lane_images(track, args["ex"], args["ey"], args["eh"], args["ox"], args["oy"], args["olen"],
                         args["oval"])
np.save(sys.argv[2], img)
"""


def test_no_jit_python_path_gives_the_same_images(tmp_path):
    track = get_track("eval")
    rng = np.random.default_rng(11)
    ex, ey, eh, ox, oy, olen, oval = make_batch(track, rng, 1)
    pick = np.array([0, 1, 3, len(ex) - 2])  # a random pose, a joint, a general-path heading, the seam
    pick = np.unique(np.append(pick, 7))
    args = dict(track="eval", ex=ex[pick], ey=ey[pick], eh=eh[pick], ox=ox[pick], oy=oy[pick],
                olen=olen[pick], oval=oval[pick])
    np.savez(tmp_path / "args.npz", **args)
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    subprocess.run([sys.executable, "-c", _NOJIT_SCRIPT, str(tmp_path / "args.npz"), str(tmp_path / "img.npy")],
                   check=True, env=env, timeout=120)
    plain = np.load(tmp_path / "img.npy")
    jitted = render_lane_images(track, ex[pick], ey[pick], eh[pick], ox[pick], oy[pick], olen[pick], oval[pick])
    np.testing.assert_array_equal(plain, jitted)
