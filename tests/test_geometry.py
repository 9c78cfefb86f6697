"""Numba geometry kernels vs slow, obvious pure-Python / numpy references."""

import math

import numpy as np
import pytest

from hwysim import geometry as geo

from helpers import track as shared_track
from helpers import wrap_angle


@pytest.fixture(scope="module", params=["train", "eval", "clockwise"])  # clockwise: right turns (helpers.py)
def track(request):
    return shared_track(request.param)


# ---- slow references ------------------------------------------------------------------------------

def ref_segment_index(a, s):
    s = s % a.ref_length
    index = 0
    for i in range(len(a.seg_s0)):
        if s >= a.seg_s0[i]:
            index = i
    return index


def ref_zone_index(a, s):
    s = s % a.ref_length
    index = 0
    for z in range(len(a.zone_s0)):
        if s >= a.zone_s0[z]:
            index = z
    return index


def ref_heading(a, s, track):
    """Heading as the integral of curvature: h(s) = h_start + sum_i kappa_i * clip(s - s0_i, 0, len_i)."""
    s = np.asarray(s, dtype=np.float64)
    covered = np.clip(s[..., None] - a.seg_s0, 0.0, a.seg_length)  # (..., S)
    return track.start_heading_rad + (covered * a.seg_curvature).sum(axis=-1)


class IntegratedReference:
    """Reference line integrated numerically (trapezoid rule on a fine grid) from the curvature alone."""

    def __init__(self, track, ds=0.05):
        a = track.arrays
        self.track, self.a, self.ds = track, a, ds
        self.s = np.arange(0.0, a.ref_length + ds, ds)  # (G,) [m]
        h = ref_heading(a, self.s, track)
        steps = 0.5 * ds * (np.cos(h[1:]) + np.cos(h[:-1])), 0.5 * ds * (np.sin(h[1:]) + np.sin(h[:-1]))
        self.x = track.start_x_m + np.concatenate([[0.0], np.cumsum(steps[0])])
        self.y = track.start_y_m + np.concatenate([[0.0], np.cumsum(steps[1])])
        self.h = h

    def pose(self, s, d):
        s = s % self.a.ref_length
        j = int(s // self.ds)
        rest = s - self.s[j]
        h_j, h_s = self.h[j], float(ref_heading(self.a, s, self.track))
        x = self.x[j] + 0.5 * rest * (math.cos(h_j) + math.cos(h_s))
        y = self.y[j] + 0.5 * rest * (math.sin(h_j) + math.sin(h_s))
        return x - d * math.sin(h_s), y + d * math.cos(h_s), h_s


def angle_diff(a, b):
    return abs(wrap_angle(a - b))


def cyclic_diff(s1, s2, length):
    diff = abs(s1 - s2) % length
    return min(diff, length - diff)


def road_d(a, rng, n, margin=0.0):
    lo = -0.5 * a.lane_width - margin
    hi = (a.n_lanes - 0.5) * a.lane_width + margin
    return rng.uniform(lo, hi, n)


# ---- tests ------------------------------------------------------------------------------------------

def test_wrap_s_and_segment_and_zone_lookup_match_linear_scans(track):
    a = track.arrays
    rng = np.random.default_rng(1)
    values = np.concatenate([rng.uniform(-3 * a.ref_length, 3 * a.ref_length, 300), a.seg_s0 + 1e-7,
                             a.zone_s0 + 1e-7, [0.0, a.ref_length, -a.ref_length, 2.5 * a.ref_length]])
    for s in values:
        w = geo.wrap_s(a, s)
        assert 0.0 <= w < a.ref_length
        assert cyclic_diff(w, s, a.ref_length) < 1e-7
        i = geo.segment_at(a, s)
        assert i == ref_segment_index(a, s)
        assert geo.curvature_at(a, s) == a.seg_curvature[i]
        z = geo.zone_at(a, s)
        assert z == ref_zone_index(a, s)
        assert geo.speed_limit_at(a, s) == a.zone_limit[z]
        assert geo.speed_limit_at(a, s) == pytest.approx(track.speed_limit_mps(s))


def test_lane_scale_is_one_minus_kappa_d(track):
    a = track.arrays
    rng = np.random.default_rng(2)
    for s, d in zip(rng.uniform(0, a.ref_length, 100), road_d(a, rng, 100)):
        kappa = a.seg_curvature[ref_segment_index(a, s)]
        assert geo.lane_scale(a, s, d) == pytest.approx(1.0 - kappa * d, abs=1e-15)
        assert geo.lane_scale(a, s, d) > 0.5


def test_next_zone_start_distance_matches_scan(track):
    a = track.arrays
    rng = np.random.default_rng(3)
    for s in np.concatenate([rng.uniform(0, a.ref_length, 200), a.zone_s0]):
        ahead = [(z0 - s, lim) for z0, lim in zip(a.zone_s0, a.zone_limit) if z0 > s]
        expected = ahead[0] if ahead else (a.ref_length - s, a.zone_limit[0])
        dist, limit = geo.next_zone_start_distance(a, s)
        assert dist == pytest.approx(expected[0], abs=1e-9)
        assert limit == expected[1]
        assert 0.0 < dist <= a.ref_length


def test_lane_of_offset_matches_scan(track):
    a = track.arrays
    rng = np.random.default_rng(4)
    w = a.lane_width
    for d in np.concatenate([road_d(a, rng, 200, margin=3.0), a.lane_offset + 0.49 * w, a.lane_offset - 0.5 * w]):
        inside = [k for k in range(a.n_lanes) if a.lane_offset[k] - w / 2 <= d < a.lane_offset[k] + w / 2]
        assert geo.lane_of_offset(a, d) == (inside[0] if inside else -1)
    assert geo.lane_of_offset(a, (a.n_lanes - 0.5) * w) == a.n_lanes - 1  # outer left edge is on the road
    assert geo.lane_of_offset(a, -0.5 * w - 1e-9) == -1


def test_frenet_to_world_matches_numerical_integration(track):
    a = track.arrays
    ref = IntegratedReference(track)
    rng = np.random.default_rng(5)
    s_values = np.concatenate([rng.uniform(0, a.ref_length, 150), a.seg_s0, [a.ref_length - 1e-6]])
    d_values = road_d(a, rng, len(s_values), margin=2.0)
    for s, d in zip(s_values, d_values):
        x, y, h = geo.frenet_to_world(a, s, d)
        rx, ry, rh = ref.pose(s, d)
        assert math.hypot(x - rx, y - ry) < 1e-3, (s, d)
        assert angle_diff(h, rh) < 1e-9
        assert -math.pi <= h < math.pi


def test_batch_variants_match_scalar_kernels(track):
    a = track.arrays
    rng = np.random.default_rng(6)
    s = rng.uniform(-a.ref_length, 2 * a.ref_length, (4, 7))
    d = road_d(a, rng, 28).reshape(4, 7)
    x2, y2, h2 = geo.frenet_to_world_2d(a, s, d)
    x1, y1, h1 = geo.frenet_to_world_batch(a, s.ravel(), d.ravel())
    assert x2.shape == (4, 7) and x1.dtype == np.float64
    np.testing.assert_array_equal(x2.ravel(), x1)
    np.testing.assert_array_equal(h2.ravel(), h1)
    for j in range(28):
        assert (x1[j], y1[j], h1[j]) == geo.frenet_to_world(a, s.ravel()[j], d.ravel()[j])
    sb, db = geo.world_to_frenet_batch(a, x1, y1)
    for j in range(28):
        assert (sb[j], db[j]) == geo.world_to_frenet(a, x1[j], y1[j])


def test_world_to_frenet_round_trip(track):
    a = track.arrays
    rng = np.random.default_rng(7)
    s_values = np.concatenate([rng.uniform(0, a.ref_length, 300), a.seg_s0 + 1e-3, a.seg_s0 - 1e-3])
    d_values = road_d(a, rng, len(s_values), margin=1.0)
    for s, d in zip(s_values, d_values):
        x, y, _ = geo.frenet_to_world(a, s, d)
        s_back, d_back = geo.world_to_frenet(a, x, y)
        assert 0.0 <= s_back < a.ref_length
        assert cyclic_diff(s_back, s, a.ref_length) < 1e-6, (s, d, s_back, d_back)
        assert d_back == pytest.approx(d, abs=1e-6)


def test_world_to_frenet_matches_brute_force_nearest_point(track):
    a = track.arrays
    ref = IntegratedReference(track)
    rng = np.random.default_rng(8)
    n = 120
    s = rng.uniform(0, a.ref_length, n)
    x, y, _ = geo.frenet_to_world_batch(a, s, road_d(a, rng, n))
    x += rng.uniform(-4, 4, n)  # points around the road, not only on lane centres
    y += rng.uniform(-4, 4, n)
    for px, py in zip(x, y):
        dist2 = (ref.x - px) ** 2 + (ref.y - py) ** 2
        j = int(np.argmin(dist2))
        s_bf, dist_bf = ref.s[j], math.sqrt(dist2[j])
        side = -(px - ref.x[j]) * math.sin(ref.h[j]) + (py - ref.y[j]) * math.cos(ref.h[j])
        s_k, d_k = geo.world_to_frenet(a, px, py)
        assert cyclic_diff(s_k, s_bf, a.ref_length) < 0.1
        assert abs(abs(d_k) - dist_bf) < 0.03
        if abs(side) > 0.05:
            assert np.sign(d_k) == np.sign(side)


def test_world_to_frenet_is_finite_everywhere(track):
    a = track.arrays
    rng = np.random.default_rng(9)
    points = list(rng.uniform(-3000, 3000, (50, 2)))
    for i in range(len(a.seg_s0)):  # arc centres (polar singularity)
        if a.seg_curvature[i] != 0.0:
            k, h0 = a.seg_curvature[i], a.seg_heading0[i]
            points.append((a.seg_x0[i] - math.sin(h0) / k, a.seg_y0[i] + math.cos(h0) / k))
    for px, py in points:
        s, d = geo.world_to_frenet(a, px, py)
        assert math.isfinite(s) and math.isfinite(d) and 0.0 <= s < a.ref_length


def test_lane_lengths_match_integrated_lane_polylines(track):
    a = track.arrays
    s = np.arange(0.0, a.ref_length, 0.25)
    for k in range(a.n_lanes):
        x, y, _ = geo.frenet_to_world_batch(a, s, np.full_like(s, a.lane_offset[k]))
        x = np.append(x, x[0])
        y = np.append(y, y[0])
        polyline = np.hypot(np.diff(x), np.diff(y)).sum()
        assert polyline == pytest.approx(a.lane_length[k], rel=1e-4)
    expected = (a.seg_length * (1 - a.seg_curvature * a.lane_offset[:, None])).sum(axis=1)
    np.testing.assert_allclose(a.lane_length, expected, rtol=1e-12)


def test_heading_follows_the_tangent(track):
    a = track.arrays
    rng = np.random.default_rng(10)
    eps = 1e-3
    for s, d in zip(rng.uniform(0, a.ref_length, 100), road_d(a, rng, 100)):
        xa, ya, _ = geo.frenet_to_world(a, s - eps, d)
        xb, yb, _ = geo.frenet_to_world(a, s + eps, d)
        _, _, h = geo.frenet_to_world(a, s, d)
        assert angle_diff(math.atan2(yb - ya, xb - xa), h) < 1e-5
        # lane points move by (1 - kappa d) ds
        assert math.hypot(xb - xa, yb - ya) / (2 * eps) == pytest.approx(geo.lane_scale(a, s, d), rel=1e-5)


def test_left_offset_is_inside_a_left_arc_and_outside_a_right_arc(track):
    a = track.arrays
    for i in range(len(a.seg_s0)):
        k = a.seg_curvature[i]
        if k == 0.0:
            continue
        h0 = a.seg_heading0[i]
        cx, cy = a.seg_x0[i] - math.sin(h0) / k, a.seg_y0[i] + math.cos(h0) / k
        s_mid = a.seg_s0[i] + 0.5 * a.seg_length[i]
        x0, y0, _ = geo.frenet_to_world(a, s_mid, 0.0)
        x1, y1, _ = geo.frenet_to_world(a, s_mid, a.lane_width)
        r0, r1 = math.hypot(x0 - cx, y0 - cy), math.hypot(x1 - cx, y1 - cy)
        assert r0 == pytest.approx(1 / abs(k), abs=1e-6)
        assert r1 == pytest.approx(r0 - math.copysign(a.lane_width, k), abs=1e-6)
