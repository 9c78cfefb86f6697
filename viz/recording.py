"""`RerunSink`: records rollout episodes, one .rrd per episode (plug it into hwysim.rollout.run_episodes).

    sink = RerunSink("recordings/", max_episodes=4, meta={"policy": "expert", "seed": 0})
    run_episodes(sim, Observer(sim), policy, specs, seed=0, sinks=[sink])
    written = sink.close()                  # waits for the writer threads: [Path(".../episode-00000.rrd"), ...]

Per step (after it) one numba call (viz.capture) copies, for the recorded environments only, the command and
set speed the step used, its events, and the ego pose, speed, limit and Travel Assist state and direction
it produced; every `log_every`-th step also the world pose of every vehicle slot. A policy with predictions
calls `sink.set_predictions(future_xy)` (E, 5, 2) [m, ego frame] after act, before the step; they are kept
at that step if it is a scene step. At the end of an episode the buffers become an EpisodeTrace (lane-ID
images every `image_every` steps are rendered from the recorded poses, as hwysim.raster draws the object
list), handed to a writer thread that writes it with viz.writer (column-wise, to a temporary name, then
renamed) as OUT/episode-00012.rrd. Call `close()` at the end: it waits for the files and re-raises a
writer's error.

Only the first `max_episodes` episodes that start (optionally only those in `episodes`) are recorded; the
others cost a skipped row per step. Memory: min(E, max_episodes) rows x the longest episode x (N vehicle
slots x 12 B per scene step + 96 B per step), e.g. 16 rows x 20,000 steps x 85 slots = 330 MB at most.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from hwysim.rollout import Sink
from viz import capture
from viz import style
from viz.trace import EpisodeTrace

N_FUTURE = 5
DEFAULT_MAX_EPISODES = 16
MAX_PENDING_WRITES = 2  # episodes handed to the writer threads and not yet written
WRITER_THREADS = 2  # episodes that end together are written side by side (rerun encodes in native threads)


class RerunSink(Sink):
    def __init__(self, out_dir, log_every: int = 1, max_episodes: int | None = DEFAULT_MAX_EPISODES,
                 episodes=None, image_every: int = style.LANE_IMAGE_EVERY_STEPS, meta: dict | None = None,
                 write: bool = True, background: bool = True, keep_traces: bool = False):
        if int(log_every) < 1:
            raise ValueError(f"log_every must be at least 1, got {log_every}")
        if int(image_every) < 1:
            raise ValueError(f"image_every must be at least 1, got {image_every}")
        if max_episodes is not None and int(max_episodes) < 0:
            raise ValueError(f"max_episodes must be non-negative, got {max_episodes}")
        self.out_dir = Path(out_dir)
        self.log_every = int(log_every)
        self.image_every = int(image_every)
        self.max_episodes = None if max_episodes is None else int(max_episodes)
        self.episodes = None if episodes is None else {int(e) for e in episodes}
        self.meta = dict(meta or {})
        self.write = write  # False: build the traces only (kept in self.traces), e.g. for tests
        self.keep_traces = keep_traces or not write  # also keep the written traces in self.traces
        self.background = background  # write the files on a worker thread (overlaps with the rollout)
        self.written: list[Path] = []
        self._executor = None
        self._futures: list = []
        self.traces: list[EpisodeTrace] = []
        self.n_started = 0
        self._sim = None
        self._pending_predictions = None

    # ------------------------------------------------------------------ buffers
    def _setup(self, sim) -> None:
        self._sim = sim
        r, p = sim.road, sim.state
        self._state_args = (p.vehicle_f, p.vehicle_i, p.env_f, p.env_i, r.segs, r.zones, r.cells, r.lane_offset,
                            r.ref_length)
        e = sim.n_envs
        rows = e if self.max_episodes is None else max(1, min(e, self.max_episodes))
        self.row_of_env = np.full(e, -1, np.int64)
        self.free_rows = list(range(rows - 1, -1, -1))
        self.info: dict[int, dict] = {}
        self.capacity = 0
        self.n_rows = rows
        self.series = np.zeros((rows, 0, capture.N_SERIES))
        self.pose = np.zeros((rows, 0, 3, sim.capacity), np.float32)
        self.future = None
        self.future_valid = None
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self._grow(2)

    def _grow(self, needed_rows: int) -> None:
        """Make room for rows < needed_rows (double, capped at the episode budget + the end row)."""
        limit = int(self._sim.params.max_steps) + 1
        capacity = max(needed_rows, min(max(2 * self.capacity, 1024), limit))

        def grown(old, length, fill=0):
            new = np.full((old.shape[0], length) + old.shape[2:], fill, old.dtype)
            new[:, :old.shape[1]] = old
            return new

        self.series = grown(self.series, capacity)
        self.pose = grown(self.pose, math.ceil(capacity / self.log_every))
        if self.future is not None:
            self.future = grown(self.future, self.pose.shape[1])
            self.future_valid = grown(self.future_valid, self.pose.shape[1])
        self.capacity = capacity

    def _capture(self, envs, steps, after_step: bool) -> None:
        needed = capture.capture(*self._state_args, envs, steps, self.row_of_env, self.log_every, after_step,
                                 self.series, self.pose)
        if needed:  # rare: the buffers grow, then the same call writes
            self._grow(int(needed))
            capture.capture(*self._state_args, envs, steps, self.row_of_env, self.log_every, after_step, self.series,
                            self.pose)

    # ------------------------------------------------------------------ Sink interface
    def episode_started(self, sim, env, spec) -> None:
        if self._sim is not sim:
            self._setup(sim)
        self.row_of_env[env] = -1
        wanted = self.episodes is None or int(spec.episode) in self.episodes
        if not wanted or (self.max_episodes is not None and self.n_started >= self.max_episodes):
            return
        if not self.free_rows:  # more recorded episodes at once than rows (cannot happen with the cap)
            return
        self.n_started += 1
        row = self.free_rows.pop()
        self.row_of_env[env] = row
        count = int(sim.episodes.count[env])
        v = sim.vehicles
        self.info[env] = {
            "spec": spec, "row": row, "count": count,
            "length": v.length[env, :count].copy(), "width": v.width[env, :count].copy(),
            "behaviour": v.behaviour[env, :count].copy(),
        }
        self.series[row] = 0.0
        if self.future_valid is not None:
            self.future_valid[row] = False
        self._capture(np.array([env], np.int64), np.zeros(1, np.int64), False)

    def set_predictions(self, future_xy) -> None:
        """(E, 5, 2) [m] predicted future ego positions in the ego frame, for the coming step only."""
        self._pending_predictions = np.asarray(future_xy, dtype=np.float32)

    def before_step(self, sim, obs, cmd_lane, cmd_speed, running, steps) -> None:
        if self._pending_predictions is not None:
            if self._sim is sim and running.shape[0]:
                self._store_predictions(running, steps)
            self._pending_predictions = None

    def _store_predictions(self, running, steps) -> None:
        future = self._pending_predictions
        if future.shape != (self._sim.n_envs, N_FUTURE, 2):
            raise ValueError(f"set_predictions expects (E, {N_FUTURE}, 2) = ({self._sim.n_envs}, {N_FUTURE}, 2), "
                             f"got {future.shape}")
        if steps.max() + 2 > self.capacity:
            self._grow(int(steps.max()) + 2)
        if self.future is None:
            self.future = np.zeros((self.n_rows, self.pose.shape[1], N_FUTURE, 2), np.float32)
            self.future_valid = np.zeros((self.n_rows, self.pose.shape[1]), bool)
        rows = self.row_of_env[running]
        sel = (rows >= 0) & (steps % self.log_every == 0) & np.isfinite(future[running]).all(axis=(1, 2))
        k = steps[sel] // self.log_every
        self.future[rows[sel], k] = future[running[sel]]
        self.future_valid[rows[sel], k] = True

    def after_step(self, sim, running, steps) -> None:
        if sim is self._sim:
            self._capture(running, steps, True)

    def episode_ended(self, sim, env, spec) -> None:
        if self._sim is not sim or self.row_of_env[env] < 0:
            return
        info = self.info.pop(env)
        row = info["row"]
        self.row_of_env[env] = -1
        n = int(sim.episodes.step[env])
        trace = self._trace(sim, env, info, n)
        self.free_rows.append(row)
        if self.keep_traces:
            self.traces.append(trace)
        if not self.write:
            return
        from viz.writer import episode_file_name, write_episode_rrd

        meta = trace.meta
        rec_id = (f"hwysim-{sim.track.name}-{meta.get('policy', 'policy')}-seed{meta.get('seed', 'x')}-"
                  f"ep{int(spec.episode):05d}")
        args = (self.out_dir / episode_file_name(spec.episode), sim.track, trace, rec_id)
        if not self.background:
            self.written.append(write_episode_rrd(*args))
            return
        if self._executor is None:
            from concurrent.futures import ThreadPoolExecutor

            self._executor = ThreadPoolExecutor(max_workers=WRITER_THREADS, thread_name_prefix="hwysim-rrd-writer")
        while len([f for f in self._futures if not f.done()]) >= MAX_PENDING_WRITES:  # bound the memory held
            next(f for f in self._futures if not f.done()).result()
        self._futures.append(self._executor.submit(write_episode_rrd, *args))
        self._collect(wait=False)

    def _collect(self, wait: bool) -> None:
        """Move finished writes into self.written (re-raising a writer's error)."""
        keep = []
        for future in self._futures:
            if wait or future.done():
                self.written.append(future.result())
            else:
                keep.append(future)
        self._futures = keep

    def close(self) -> list[Path]:
        """Wait for the files still being written; returns every file written, in episode order."""
        try:
            self._collect(wait=True)
        finally:
            if self._executor is not None:
                self._executor.shutdown(wait=True)
                self._executor = None
        self.written.sort()
        return self.written

    # ------------------------------------------------------------------ trace
    def _trace(self, sim, env, info, n: int) -> EpisodeTrace:
        """Rows 0..n: the observation before each of the n steps, and the state the episode ended in."""
        row, count, spec = info["row"], info["count"], info["spec"]
        rows = n + 1
        series = self.series[row, :rows].copy()
        c = capture
        series[n, c.SERIES_SET_SPEED] = series[n - 1, c.SERIES_SET_SPEED] if n else 0.0  # no step after the end
        series[n, [c.SERIES_COMMAND, c.SERIES_EVENTS, c.SERIES_COLLISION_KIND]] = 0
        series[n, c.SERIES_COLLISION_WITH] = -1
        scene_rows = np.arange(0, rows, self.log_every, dtype=np.int64)
        n_scene = scene_rows.shape[0]
        pose = self.pose[row, :n_scene, :, :count].astype(np.float64)
        behaviour = info["behaviour"].astype(np.int64)
        future = future_valid = None
        if self.future is not None and self.future_valid[row, :n_scene].any():
            future = self.future[row, :n_scene].copy()
            future_valid = self.future_valid[row, :n_scene].copy()
        # lane-ID images: every image_every steps (at scene steps), from the recorded poses of all traffic
        stride = max(1, round(self.image_every / self.log_every))
        image_scene = np.arange(0, n_scene, stride)
        ex, ey, eh = (pose[image_scene, k, :1] for k in range(3))
        dx, dy = pose[image_scene, 0, 1:] - ex, pose[image_scene, 1, 1:] - ey
        cos_h, sin_h = np.cos(eh), np.sin(eh)
        obj_x, obj_y = cos_h * dx + sin_h * dy, -sin_h * dx + cos_h * dy
        mix = tuple(round(float(x), 3) for x in spec.behaviour_mix)
        meta = {"source": "sim", "episode": int(spec.episode), "density_veh_per_km": round(float(spec.density), 2),
                "behaviour_mix_slow_normal_fast": mix, "vehicles": count, "log_every": self.log_every,
                "lane_image_every": int(stride * self.log_every), **self.meta}
        return EpisodeTrace(
            episode=int(spec.episode), dt=float(sim.params.dt), step=np.arange(rows, dtype=np.int64),
            ego_x=series[:, c.SERIES_EGO_X], ego_y=series[:, c.SERIES_EGO_Y],
            ego_heading=series[:, c.SERIES_EGO_HEADING], ego_speed=series[:, c.SERIES_EGO_SPEED],
            speed_limit=series[:, c.SERIES_SPEED_LIMIT], set_speed=series[:, c.SERIES_SET_SPEED],
            ta_state=series[:, c.SERIES_TA_STATE].astype(np.int64), ta_dir=series[:, c.SERIES_TA_DIR].astype(np.int64),
            command=series[:, c.SERIES_COMMAND].astype(np.int64), events=series[:, c.SERIES_EVENTS].astype(np.int64),
            collision_with=series[:, c.SERIES_COLLISION_WITH].astype(np.int64),
            collision_kind=series[:, c.SERIES_COLLISION_KIND].astype(np.int64),
            scene_rows=scene_rows, veh_x=pose[:, 0], veh_y=pose[:, 1], veh_heading=pose[:, 2],
            veh_length=info["length"], veh_width=info["width"], veh_class=np.where(behaviour >= 0, behaviour, 0),
            future_xy=future, future_valid=future_valid,
            image_rows=scene_rows[image_scene], obj_x=obj_x, obj_y=obj_y,
            obj_length=np.broadcast_to(info["length"][1:], obj_x.shape), obj_valid=np.ones(obj_x.shape, bool),
            ego_length=float(info["length"][0]), ego_width=float(info["width"][0]),
            done_reason=int(sim.episodes.done_reason[env]), meta=meta)


class PredictionFeed(Sink):
    """Hands a policy's predicted future points (`policy.last_future_xy`, (E, 5, 2) [m, ego frame], set by
    its `act`) to a RerunSink before each step. Put it before the RerunSink in the list of sinks."""

    def __init__(self, policy, recorder: RerunSink):
        self.policy, self.recorder = policy, recorder

    def before_step(self, sim, obs, cmd_lane, cmd_speed, running, steps) -> None:
        self.recorder.set_predictions(self.policy.last_future_xy)
