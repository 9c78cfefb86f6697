"""`BatchSim`: E environments x N vehicles on one track, stepped by numba kernels.

    sim = BatchSim(load_track("train"), n_envs=64)
    sim.reset(episodes=np.arange(64), densities=np.full(64, 20.0), seed=0)
    while not sim.episodes.done.all():
        sim.step(cmd_lane, cmd_speed)          # (E,) int CMD_*, (E,) float [m/s]

State: `sim.vehicles` (VehicleArrays, (E, N) views), `sim.ego` (EgoArrays, (E,)), `sim.episodes`
(EpisodeArrays, (E,)); see hwysim.state for every field, unit and code. The views share memory with the
packed arrays in `sim.state`, which the kernels use.
"""
from __future__ import annotations

import numpy as np

from hwysim.errors import ConfigError
from hwysim.jit import EntryCache
from hwysim.kinematics import plain_cells, refresh_vehicle
from hwysim.neighbors import resort
from hwysim.params import SimParams, validate_params
from hwysim.poses import vehicle_poses
from hwysim.road import road_tables
from hwysim.spawn import spawn_batch
from hwysim.state import (
    BEHAVIOUR_EGO, BEHAVIOUR_NORMAL, DONE_RUNNING, allocate, ego_views, episode_views, vehicle_views,
)
from hwysim.step import leader_scratch, step_batch
from hwysim.track import Track

MAX_DENSITY_PER_KM = 60.0  # [veh/km] upper bound accepted anywhere
DEFAULT_BEHAVIOUR_MIX = (0.3, 0.5, 0.2)  # shares of slow / normal / fast traffic


def check_density(density: float, what: str = "density") -> float:
    d = float(density)
    if not (0.0 <= d <= MAX_DENSITY_PER_KM):
        raise ConfigError(f"{what} must be between 0 and {MAX_DENSITY_PER_KM:g} vehicles/km, got {density}")
    return d


def check_behaviour_mix(mix) -> tuple[float, float, float]:
    shares = tuple(float(x) for x in mix)
    if len(shares) != 3 or not all(x >= 0.0 for x in shares) or not abs(sum(shares) - 1.0) <= 1e-6:  # NaN fails
        raise ConfigError(f"behaviour mix must be three non-negative shares (slow, normal, fast) summing to 1, "
                          f"got {tuple(mix)}")
    return shares


class BatchSim:
    def __init__(self, track: Track, n_envs: int, max_density_per_km: float = 35.0,
                 params: SimParams | None = None):
        if isinstance(n_envs, bool) or int(n_envs) != n_envs or n_envs < 1:
            raise ConfigError(f"number of environments must be a positive integer, got {n_envs}")
        check_density(max_density_per_km, "max density")
        self.track = track
        self.arrays = track.arrays
        self.params = params if params is not None else SimParams()  # also builds self.road, decision_steps
        self.n_envs = int(n_envs)
        self.max_density_per_km = float(max_density_per_km)
        self.capacity = int(np.floor(max_density_per_km * track.ref_length_m / 1000.0 + 0.5)) + 1
        self.state = allocate(self.n_envs, self.capacity)
        self.scratch = leader_scratch(self.n_envs, self.road.lane_offset.shape[0], self.capacity)
        self.vehicles = vehicle_views(self.state)
        self.ego = ego_views(self.state)
        self.episodes = episode_views(self.state)
        self._step_batch = EntryCache(step_batch)

    @property
    def params(self) -> SimParams:
        return self._params

    @params.setter
    def params(self, params: SimParams) -> None:
        """Validated and stored with its float fields as floats (numba types a NamedTuple by its field types: an
        int given for a float field, SimParams(cut_in_share=0), would compile a second copy of every kernel,
        ~5 s each time); what derives from it is rebuilt: the road tables, whose plain cells depend on
        zone_lookahead_brake, and decision_steps."""
        validate_params(params)
        self._params = SimParams(**{name: value if name == "max_steps" else float(value)
                                    for name, value in params._asdict().items()})
        self.road = road_tables(self.arrays, plain_cells(self.arrays, self._params.zone_lookahead_brake))
        self.decision_steps = np.int64(max(1, int(round(self._params.decision_period / self._params.dt))))

    def kernel_owners(self) -> tuple:
        """The objects whose identity fixes the types of the kernels' arguments (hwysim.jit.EntryCache)."""
        return self.state, self.road, self.params, self.scratch, self.decision_steps

    def _kernel_args(self):
        p, r = self.state, self.road
        return (p.vehicle_f, p.vehicle_i, p.env_f, p.env_i, p.key, r.segs, r.zones, r.cells, r.lane_offset,
                r.ref_length, self.params)

    # ------------------------------------------------------------------ episodes
    def reset(self, episodes, densities, seed: int = 0, env_ids=None, behaviour_mix=DEFAULT_BEHAVIOUR_MIX):
        """Start episodes (n,) at densities (n,) [veh/km] in env_ids (n,) (default: all environments).

        behaviour_mix: one (slow, normal, fast) triple for all, or an (n, 3) array. The same
        (seed, episode, density, mix) always gives the same episode, whatever the environment slot.
        """
        env_ids = np.arange(self.n_envs) if env_ids is None else np.asarray(env_ids, dtype=np.int64)
        n = env_ids.shape[0]
        if n and (env_ids.min() < 0 or env_ids.max() >= self.n_envs):
            raise ConfigError(f"env_ids must lie in [0, {self.n_envs - 1}]")
        if isinstance(seed, bool) or int(seed) != seed or seed < 0:
            raise ConfigError(f"seed must be a non-negative integer, got {seed}")
        episodes = self._per_env(episodes, n, "episodes")
        if not np.all(np.isfinite(episodes) & (episodes == np.floor(episodes)) & (episodes >= 0)):
            raise ConfigError("episode ids must be non-negative integers")
        episodes = episodes.astype(np.int64)
        densities = self._per_env(densities, n, "densities")
        for d in densities:
            check_density(d)
            if d > self.max_density_per_km + 1e-9:
                raise ConfigError(f"density {d:g} veh/km exceeds this simulator's max density "
                                  f"{self.max_density_per_km:g} (set max_density_per_km)")
        try:
            mix = np.asarray(behaviour_mix, dtype=np.float64)
        except (TypeError, ValueError):
            raise ConfigError(f"behaviour mix must be numbers (slow, normal, fast), got {behaviour_mix!r}") from None
        if mix.ndim == 1:
            check_behaviour_mix(behaviour_mix)  # before broadcasting: a wrong length is a ConfigError too
            mix = np.broadcast_to(mix, (n, 3))
        if mix.shape != (n, 3):  # the kernel reads one row per environment reset
            raise ConfigError(f"behaviour mix must be one (slow, normal, fast) triple or an array of shape ({n}, 3), "
                              f"got shape {mix.shape}")
        for row in mix:
            check_behaviour_mix(row)
        spawn_batch(*self._kernel_args(), env_ids, np.uint64(seed), episodes, densities,
                    mix[:, 0].copy(), mix[:, 1].copy())  # writable copies: a read-only view (n = 1) recompiles

    @staticmethod
    def _per_env(values, n: int, what: str) -> np.ndarray:
        """values as a float64 (n,) array: a scalar is repeated; another length is a ConfigError."""
        try:
            array = np.asarray(values, dtype=np.float64)
        except (TypeError, ValueError):
            raise ConfigError(f"{what} must be numbers, got {values!r}") from None
        if array.ndim == 0:
            return np.full(n, float(array))
        if array.shape != (n,):
            raise ConfigError(f"{what} must be a number or {n} numbers (one per reset environment), "
                              f"got shape {array.shape}")
        return array.copy()

    def step(self, cmd_lane=None, cmd_speed=None, n_substeps: int = 1):
        """Advance all running environments; cmd_lane (E,) CMD_*, cmd_speed (E,) [m/s] (None: keep as is)."""
        if cmd_lane is not None:
            self.ego.cmd_lane[:] = cmd_lane
        if cmd_speed is not None:
            self.ego.cmd_speed[:] = cmd_speed
        self._step_batch(self.kernel_owners(),
                         (*self._kernel_args(), self.decision_steps, np.int64(n_substeps), *self.scratch))

    # ------------------------------------------------------------------ views
    @property
    def valid(self) -> np.ndarray:
        """(E, N) bool: slot in use."""
        return np.arange(self.capacity)[None, :] < self.episodes.count[:, None]

    def world_poses(self):
        """x, y, heading of every slot, each (E, N) [m, m, rad] (heading not wrapped); unused slots are 0."""
        shape = (self.n_envs, self.capacity)
        xs, ys, hs = np.zeros(shape), np.zeros(shape), np.zeros(shape)
        r = self.road
        vehicle_poses(self.state.vehicle_f, self.state.vehicle_i, self.state.env_i, r.segs, r.cells, r.lane_offset,
                      r.ref_length, xs, ys, hs)
        return xs, ys, hs

    def snapshot(self) -> dict[str, np.ndarray]:
        """Copies of the packed state arrays (for comparisons)."""
        return {name: array.copy() for name, array in self.state._asdict().items()}

    # ------------------------------------------------------------------ scripted scenarios
    def set_vehicles(self, env: int, s, lane, v, length=None, width=None, speed_factor=None,
                     behaviour=None, time_gap=None, ego_set_speed=None):
        """Place vehicles by hand in environment `env` (slot 0 = the ego) and start a fresh episode there.

        All arrays are (n,) with n <= capacity; s [m] reference arc length, lane index, v [m/s].
        Traffic defaults: length 4.5 m, width 1.8 m, `normal`, speed_factor 1.0, time gap 1.5 s.
        The ego's ACC set speed defaults to its initial speed.
        """
        s = np.atleast_1d(np.asarray(s, np.float64))
        n = s.shape[0]
        if not 1 <= n <= self.capacity:
            raise ConfigError(f"between 1 and {self.capacity} vehicles fit this simulator, got {n}")

        def column(values, default, dtype=np.float64):
            return np.broadcast_to(np.asarray(default if values is None else values, dtype), (n,)).copy()

        p = self.params
        lane = column(lane, 0, np.int64)
        if lane.min() < 0 or lane.max() >= self.track.n_lanes:
            raise ConfigError(f"lanes must lie in [0, {self.track.n_lanes - 1}]")
        lengths = column(length, 4.5)
        widths = column(width, 1.8)
        if length is None:
            lengths[0] = p.ego_length
        if width is None:
            widths[0] = p.ego_width
        behaviours = column(behaviour, BEHAVIOUR_NORMAL, np.int64)
        behaviours[0] = BEHAVIOUR_EGO
        time_gaps = column(time_gap, 1.5)
        time_gaps[0] = p.acc_time_gap
        veh, e = self.vehicles, env
        self.state.vehicle_f[e] = 0.0
        self.state.vehicle_i[e] = 0
        veh.s[e, :n] = np.mod(s, self.track.ref_length_m)
        veh.lane[e, :n] = lane
        veh.lane_from[e, :n] = lane
        veh.d[e, :n] = self.arrays.lane_offset[lane]
        veh.v[e, :n] = column(v, 0.0)
        veh.length[e, :n] = lengths
        veh.width[e, :n] = widths
        veh.behaviour[e, :n] = behaviours
        veh.speed_factor[e, :n] = column(speed_factor, 1.0)
        veh.time_gap[e, :n] = time_gaps
        veh.order[e, :] = np.arange(self.capacity)
        self.state.env_i[e] = 0
        self.state.env_f[e] = 0.0
        ep = self.episodes
        ep.count[e] = n
        ep.done_reason[e] = DONE_RUNNING
        ep.collision_with[e] = -1
        self.ego.cmd_speed[e] = veh.v[e, 0] if ego_set_speed is None else ego_set_speed
        self.ego.ta_origin_lane[e] = lane[0]
        self.ego.ta_target_lane[e] = lane[0]
        vf, vi, ef = self.state.vehicle_f[e], self.state.vehicle_i[e], self.state.env_f[e]
        resort(vf, vi, np.int64(n))
        r = self.road
        for i in range(n):
            refresh_vehicle(vf, vi, ef, r.segs, r.zones, r.cells, r.ref_length, p.zone_lookahead_brake,
                            np.int64(i))
