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


class ObservationBuffers(NamedTuple):
    """What observe_batch writes, laid out so that every Observation field is a contiguous view of it (the
    observation needs no copy after the kernel). E environments, K objects.

    ego_f:     (6, E) float64   [x [m], y [m], heading [rad], speed limit [m/s], speed [m/s], Travel Assist
                                time in its state [s]]
    ego_i:     (3, E) int64     [lane id under the ego (1 = rightmost), Travel Assist state, direction]
    ego_b:     (2, E) bool      [a lane to the left, a lane to the right]
    obj_f:     (5, E, K) float64 [speed [m/s], x [m], y [m], length [m], distance [m]]
    obj_i:     (2, E, K) int64   [lane id, slot (-1 where invalid)]
    obj_valid: (E, K) bool
    """

    ego_f: np.ndarray
    ego_i: np.ndarray
    ego_b: np.ndarray
    obj_f: np.ndarray
    obj_i: np.ndarray
    obj_valid: np.ndarray


def allocate_observation(n_envs: int, n_objects: int = N_OBJECTS) -> tuple:
    """(Observation, ObservationBuffers): the buffers the kernel fills and an Observation whose fields are views
    of them (filled in place)."""
    e, k = n_envs, n_objects
    b = ObservationBuffers(ego_f=np.zeros((6, e)), ego_i=np.zeros((3, e), np.int64), ego_b=np.zeros((2, e), np.bool_),
                           obj_f=np.zeros((5, e, k)), obj_i=np.zeros((2, e, k), np.int64),
                           obj_valid=np.zeros((e, k), np.bool_))
    b.obj_i[1] = -1
    obs = Observation(
        ego_speed=b.ego_f[4], speed_limit=b.ego_f[3], lane_id=b.ego_i[0], left_available=b.ego_b[0],
        right_available=b.ego_b[1], ta_state=b.ego_i[1], ta_dir=b.ego_i[2], ta_time=b.ego_f[5],
        ego_x=b.ego_f[0], ego_y=b.ego_f[1], ego_heading=b.ego_f[2],
        obj_speed=b.obj_f[0], obj_x=b.obj_f[1], obj_y=b.obj_f[2], obj_lane_id=b.obj_i[0], obj_length=b.obj_f[3],
        obj_valid=b.obj_valid, obj_slot=b.obj_i[1], obj_distance=b.obj_f[4],
    )
    return obs, b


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
                ego_f, ego_i, ego_b, obj_f, obj_i, obj_valid, e):
    """Fill observation row e of ObservationBuffers' arrays (ego_f, ego_i, ego_b, obj_f, obj_i, obj_valid).
    Distances ascend. cutoff_m [m]: arc_cutoff_m for range_m (vehicles farther along the reference line are
    skipped)."""
    n_objects = obj_valid.shape[1]
    count = ei[EI_COUNT]
    ex, ey, eh = vehicle_pose(vf, vi, segs, cells, lane_offset, ref_length, EGO)
    cos_h = np.cos(eh)
    sin_h = np.sin(eh)
    ego_f[0, e] = ex
    ego_f[1, e] = ey
    ego_f[2, e] = eh
    limit, _, _ = limit_ahead(zones, cells, ref_length, vf[0, EGO])
    ego_f[3, e] = limit
    ego_f[4, e] = vf[F_V, EGO]
    ego_f[5, e] = ef[EF_TA_TIME]
    lane_id = lane_under(lane_offset, lane_width, vf[F_D, EGO]) + 1
    ego_i[0, e] = lane_id
    ego_i[1, e] = ei[EI_TA_STATE]
    ego_i[2, e] = ei[EI_TA_DIR]
    ego_b[0, e] = lane_id < lane_offset.shape[0]  # lane ids 1..n_lanes
    ego_b[1, e] = lane_id > 1
    n_found = 0
    distances = obj_f[4, e]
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
                    obj_f[row, e, q] = obj_f[row, e, q - 1]
                obj_i[0, e, q] = obj_i[0, e, q - 1]
                obj_i[1, e, q] = obj_i[1, e, q - 1]
            q -= 1
        obj_f[0, e, q] = vf[F_V, i]
        obj_f[1, e, q] = cos_h * dx + sin_h * dy
        obj_f[2, e, q] = -sin_h * dx + cos_h * dy
        obj_f[3, e, q] = vf[F_LENGTH, i]
        obj_f[4, e, q] = dist
        obj_i[0, e, q] = lane_under(lane_offset, lane_width, vf[F_D, i]) + 1
        obj_i[1, e, q] = i
        if n_found < n_objects:
            n_found += 1
    for q in range(n_objects):
        obj_valid[e, q] = q < n_found
        if q >= n_found:
            for row in range(5):
                obj_f[row, e, q] = 0.0
            obj_i[0, e, q] = 0
            obj_i[1, e, q] = -1


@njit(cache=True, parallel=True)
def observe_batch(vehicle_f, vehicle_i, env_f, env_i, segs, zones, cells, lane_offset, lane_width, ref_length,
                  range_m, cutoff_m, ego_f, ego_i, ego_b, obj_f, obj_i, obj_valid):
    """Every environment's row of ObservationBuffers' arrays. See observe() for the named result."""
    for e in prange(env_i.shape[0]):
        observe_env(vehicle_f[e], vehicle_i[e], env_f[e], env_i[e], segs, zones, cells, lane_offset, lane_width,
                    ref_length, range_m, cutoff_m, ego_f, ego_i, ego_b, obj_f, obj_i, obj_valid, e)


class Observer:
    """Computes the Observation of a BatchSim after each step; buffers are reused (copy what you keep)."""

    def __init__(self, sim, n_objects: int = N_OBJECTS, range_m: float = OBJECT_RANGE_M):
        self.sim = sim
        self.range_m = float(range_m)
        self.cutoff_m = arc_cutoff_m(sim.road, self.range_m, float(sim.arrays.lane_width))  # [m]
        self.obs, self.buffers = allocate_observation(sim.n_envs, n_objects)

    def observe(self) -> Observation:
        sim, r, b = self.sim, self.sim.road, self.buffers
        observe_batch(sim.state.vehicle_f, sim.state.vehicle_i, sim.state.env_f, sim.state.env_i, r.segs, r.zones,
                      r.cells, r.lane_offset, float(sim.arrays.lane_width), r.ref_length, self.range_m,
                      self.cutoff_m, b.ego_f, b.ego_i, b.ego_b, b.obj_f, b.obj_i, b.obj_valid)
        return self.obs
