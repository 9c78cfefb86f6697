"""Observations of the ego, batched (docs/concepts/observations.md): the ego tuple and the object list.

Ego tuple per environment: speed, local speed limit, lane ID, left / right lane available, Travel Assist
state and direction, and the ego's global pose. Object list: up to N_OBJECTS traffic vehicles whose
centres lie within OBJECT_RANGE_M (Euclidean) of the ego's centre, nearest first, each with its speed,
position in the ego frame (x forward, y left), lane ID and length, padded and masked.

Lane IDs are lane index + 1 of the lane under the vehicle's centre (1 = rightmost); 0 would be off-road.

A vehicle farther from the ego along the reference line than the track's `arc_cutoff_m` cannot be within
range, so its world position is never computed (the same observation, without a pose and its trigonometry
for every vehicle of the lap).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit, prange

from hwysim.jit import hot_kernel
from hwysim.poses import vehicle_pose
from hwysim.road import limit_ahead, road_position
from hwysim.state import EF_TA_TIME, EGO, EI_COUNT, EI_TA_DIR, EI_TA_STATE, F_D, F_LENGTH, F_S, F_V

N_OBJECTS = 20
OBJECT_RANGE_M = 100.0  # [m]
CUTOFF_SAMPLE_M = 1.0  # [m] spacing of the reference-line samples behind arc_cutoff_m


class Observation(NamedTuple):
    """Observations of E environments (filled in place by `observe`).

    ego_speed:        (E,) float64 [m/s]
    speed_limit:      (E,) float64 [m/s] limit of the zone the ego is in
    lane_id:          (E,) int64   lane under the ego's centre, 1 = rightmost
    left_available:   (E,) bool    a lane exists to the left of lane_id
    right_available:  (E,) bool    a lane exists to the right of lane_id
    ta_state:         (E,) int64   Travel Assist state (TA_*)
    ta_dir:           (E,) int64   Travel Assist direction (CMD_*)
    ta_time:          (E,) float64 [s] time in the Travel Assist state
    ego_x, ego_y:     (E,) float64 [m] world position
    ego_heading:      (E,) float64 [rad] world heading (lane tangent + lane-change yaw, unwrapped)
    obj_speed:        (E, K) float64 [m/s]      K = N_OBJECTS, nearest first
    obj_x, obj_y:     (E, K) float64 [m]        position in the ego frame, x forward, y left
    obj_lane_id:      (E, K) int64
    obj_length:       (E, K) float64 [m]
    obj_valid:        (E, K) bool
    obj_slot:         (E, K) int64   simulator slot of the object (-1 where invalid)
    obj_distance:     (E, K) float64 [m] Euclidean distance to the ego
    """

    ego_speed: np.ndarray
    speed_limit: np.ndarray
    lane_id: np.ndarray
    left_available: np.ndarray
    right_available: np.ndarray
    ta_state: np.ndarray
    ta_dir: np.ndarray
    ta_time: np.ndarray
    ego_x: np.ndarray
    ego_y: np.ndarray
    ego_heading: np.ndarray
    obj_speed: np.ndarray
    obj_x: np.ndarray
    obj_y: np.ndarray
    obj_lane_id: np.ndarray
    obj_length: np.ndarray
    obj_valid: np.ndarray
    obj_slot: np.ndarray
    obj_distance: np.ndarray


def allocate_observation(n_envs: int, n_objects: int = N_OBJECTS) -> Observation:
    e, k = n_envs, n_objects
    return Observation(
        ego_speed=np.zeros(e), speed_limit=np.zeros(e), lane_id=np.zeros(e, np.int64),
        left_available=np.zeros(e, np.bool_), right_available=np.zeros(e, np.bool_),
        ta_state=np.zeros(e, np.int64), ta_dir=np.zeros(e, np.int64), ta_time=np.zeros(e),
        ego_x=np.zeros(e), ego_y=np.zeros(e), ego_heading=np.zeros(e),
        obj_speed=np.zeros((e, k)), obj_x=np.zeros((e, k)), obj_y=np.zeros((e, k)),
        obj_lane_id=np.zeros((e, k), np.int64), obj_length=np.zeros((e, k)), obj_valid=np.zeros((e, k), np.bool_),
        obj_slot=np.full((e, k), -1, np.int64), obj_distance=np.zeros((e, k)),
    )


@hot_kernel
def lane_under(lane_offset, lane_width, d):
    """Lane index whose span contains offset d [m], clamped to the road (vehicles never leave it)."""
    k = int(np.floor((d - lane_offset[0]) / lane_width + 0.5))
    if k < 0:
        return 0
    if k >= lane_offset.shape[0]:
        return lane_offset.shape[0] - 1
    return k


@njit(cache=True)
def _reference_samples(segs, cells, ref_length, spacing_m):
    """(x, y) [m] of the reference line (d = 0) at s = 0, spacing_m, 2 spacing_m, ... < ref_length: two (n,)."""
    n = int(np.ceil(ref_length / spacing_m))
    xs, ys = np.zeros(n), np.zeros(n)
    for k in range(n):
        xs[k], ys[k] = road_position(segs, cells, ref_length, k * spacing_m, 0.0)
    return xs, ys


@njit(cache=True)
def _max_close_separation(xs, ys, spacing_m, ref_length, within_m):
    """The largest arc separation [m] (around the loop the shorter way) of two samples no farther apart than
    within_m [m] in the plane."""
    n = xs.shape[0]
    within2 = within_m * within_m
    best = 0.0
    for i in range(n):
        for j in range(i + 1, n):
            separation = (j - i) * spacing_m
            if ref_length - separation < separation:
                separation = ref_length - separation
            if separation > best:
                dx, dy = xs[j] - xs[i], ys[j] - ys[i]
                if dx * dx + dy * dy <= within2:
                    best = separation
    return best


_CUTOFFS: dict = {}  # (road's segs bytes, ref_length, range_m, d_max) -> arc_cutoff_m (a few ms per track)


def arc_cutoff_m(road, range_m: float, lane_width: float) -> float:
    """Reference arc separation [m] beyond which two vehicles on this road are farther apart than range_m.

    A point of the road is its reference point c(s) moved |d| <= d_max = the outermost lane centre + half a lane
    along the normal. Two vehicles within range_m of each other have reference points within range_m + 2 d_max;
    the nearest samples to those (spacing h, so at most h/2 of arc away, and a chord is no longer than its arc)
    are within range_m + 2 d_max + h, and their separation differs from the vehicles' by at most h. So no pair
    farther apart than (the largest separation of such sample pairs) + h along the reference line is in range.
    On a track that comes back near itself the cutoff is large (up to half a lap) and prunes little; it is
    never wrong.
    """
    d_max = float(np.max(np.abs(road.lane_offset))) + 0.5 * lane_width
    key = (road.segs.tobytes(), road.ref_length, float(range_m), d_max)
    if key not in _CUTOFFS:
        xs, ys = _reference_samples(road.segs, road.cells, road.ref_length, CUTOFF_SAMPLE_M)
        within = range_m + 2.0 * d_max + CUTOFF_SAMPLE_M
        best = _max_close_separation(xs, ys, CUTOFF_SAMPLE_M, road.ref_length, within)
        _CUTOFFS[key] = best + CUTOFF_SAMPLE_M
    return _CUTOFFS[key]


@hot_kernel
def observe_env(vf, vi, ef, ei, segs, zones, cells, lane_offset, lane_width, ref_length, range_m, cutoff_m,
                ego_row, obj_rows, obj_int_rows, obj_valid, e):
    """Fill observation row e. ego_row: (8,) float scratch results; obj_rows (5, K) float: speed, x, y,
    length, distance; obj_int_rows (2, K) int: lane id, slot; obj_valid (K,) bool. Distances ascend.
    cutoff_m [m]: arc_cutoff_m for range_m (vehicles farther along the reference line are skipped)."""
    n_objects = obj_valid.shape[0]
    count = ei[EI_COUNT]
    ex, ey, eh = vehicle_pose(vf, vi, segs, cells, lane_offset, ref_length, EGO)
    cos_h = np.cos(eh)
    sin_h = np.sin(eh)
    ego_row[0] = ex
    ego_row[1] = ey
    ego_row[2] = eh
    limit, _, _ = limit_ahead(zones, cells, ref_length, vf[0, EGO])
    ego_row[3] = limit
    ego_row[4] = lane_under(lane_offset, lane_width, vf[F_D, EGO]) + 1
    n_found = 0
    distances = obj_rows[4]
    s_ego = vf[F_S, EGO]
    for i in range(1, count):
        separation = abs(vf[F_S, i] - s_ego)
        if ref_length - separation < separation:
            separation = ref_length - separation
        if separation > cutoff_m:  # out of range (arc_cutoff_m), whatever its offset
            continue
        x, y = road_position(segs, cells, ref_length, vf[F_S, i], vf[F_D, i])
        dx = x - ex
        dy = y - ey
        dist = np.sqrt(dx * dx + dy * dy)
        if dist > range_m:
            continue
        if n_found == n_objects and dist >= distances[n_objects - 1]:
            continue
        # insert keeping distances ascending (ties: lower slot first, since slots arrive in order)
        q = n_found if n_found < n_objects else n_objects - 1
        while q > 0 and distances[q - 1] > dist:
            if q < n_objects:
                for row in range(5):
                    obj_rows[row, q] = obj_rows[row, q - 1]
                obj_int_rows[0, q] = obj_int_rows[0, q - 1]
                obj_int_rows[1, q] = obj_int_rows[1, q - 1]
            q -= 1
        obj_rows[0, q] = vf[F_V, i]
        obj_rows[1, q] = cos_h * dx + sin_h * dy
        obj_rows[2, q] = -sin_h * dx + cos_h * dy
        obj_rows[3, q] = vf[F_LENGTH, i]
        obj_rows[4, q] = dist
        obj_int_rows[0, q] = lane_under(lane_offset, lane_width, vf[F_D, i]) + 1
        obj_int_rows[1, q] = i
        if n_found < n_objects:
            n_found += 1
    for q in range(n_objects):
        obj_valid[q] = q < n_found
        if q >= n_found:
            for row in range(5):
                obj_rows[row, q] = 0.0
            obj_int_rows[0, q] = 0
            obj_int_rows[1, q] = -1


@njit(cache=True, parallel=True)
def observe_batch(vehicle_f, vehicle_i, env_f, env_i, segs, zones, cells, lane_offset, lane_width, ref_length,
                  range_m, cutoff_m, ego_f, obj_f, obj_i, obj_valid):
    """ego_f (E, 8) float; obj_f (E, 5, K) float [speed, x, y, length, distance]; obj_i (E, 2, K) int
    [lane id, slot]; obj_valid (E, K) bool. See observe() for the named result."""
    for e in prange(env_i.shape[0]):
        observe_env(vehicle_f[e], vehicle_i[e], env_f[e], env_i[e], segs, zones, cells, lane_offset, lane_width,
                    ref_length, range_m, cutoff_m, ego_f[e], obj_f[e], obj_i[e], obj_valid[e], e)


class Observer:
    """Computes the Observation of a BatchSim after each step; buffers are reused (copy what you keep)."""

    def __init__(self, sim, n_objects: int = N_OBJECTS, range_m: float = OBJECT_RANGE_M):
        self.sim = sim
        self.range_m = float(range_m)
        self.cutoff_m = arc_cutoff_m(sim.road, self.range_m, float(sim.arrays.lane_width))  # [m]
        e = sim.n_envs
        self._ego_f = np.zeros((e, 8))
        self._obj_f = np.zeros((e, 5, n_objects))
        self._obj_i = np.zeros((e, 2, n_objects), np.int64)
        self.obs = allocate_observation(e, n_objects)

    def observe(self) -> Observation:
        sim, r, o = self.sim, self.sim.road, self.obs
        observe_batch(sim.state.vehicle_f, sim.state.vehicle_i, sim.state.env_f, sim.state.env_i, r.segs, r.zones,
                      r.cells, r.lane_offset, float(sim.arrays.lane_width), r.ref_length, self.range_m,
                      self.cutoff_m, self._ego_f, self._obj_f, self._obj_i, o.obj_valid)
        n_lanes = sim.track.n_lanes
        o.ego_speed[:] = sim.vehicles.v[:, EGO]
        o.ego_x[:] = self._ego_f[:, 0]
        o.ego_y[:] = self._ego_f[:, 1]
        o.ego_heading[:] = self._ego_f[:, 2]
        o.speed_limit[:] = self._ego_f[:, 3]
        o.lane_id[:] = self._ego_f[:, 4]
        o.left_available[:] = o.lane_id < n_lanes
        o.right_available[:] = o.lane_id > 1
        o.ta_state[:] = sim.state.env_i[:, EI_TA_STATE]
        o.ta_dir[:] = sim.state.env_i[:, EI_TA_DIR]
        o.ta_time[:] = sim.state.env_f[:, EF_TA_TIME]
        o.obj_speed[:] = self._obj_f[:, 0]
        o.obj_x[:] = self._obj_f[:, 1]
        o.obj_y[:] = self._obj_f[:, 2]
        o.obj_length[:] = self._obj_f[:, 3]
        o.obj_distance[:] = self._obj_f[:, 4]
        o.obj_lane_id[:] = self._obj_i[:, 0]
        o.obj_slot[:] = self._obj_i[:, 1]
        return o
