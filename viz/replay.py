"""Replay one episode of a collected dataset as an EpisodeTrace, from the stored columns (no simulation).

What the dataset holds, and so what the replay shows:
  * the ego tuple and pose, command, set speed, Travel Assist state and direction, events of every kept step;
  * the other vehicles only as the object list (up to 20 within 100 m, in the ego frame at each step): they are
    converted back to the world with the ego pose; their heading is the road tangent at their position and
    their width the lane-ID image's VEHICLE_WIDTH_M (the list has neither), their behaviour is unknown;
  * the expert's future points (future_xy, ego frame) as the yellow "predicted" points;
  * processing dropped the last 2.5 s of every episode and, in collision episodes, the 5 s before the collision:
    the replay ends there (a note in the event log says so, with the episode's end reason).
"""
from __future__ import annotations

import numpy as np

from hwysim.errors import ConfigError
from hwysim.geometry import frenet_to_world_batch, world_to_frenet_batch
from hwysim.params import SimParams
from hwysim.raster import DEFAULT_EGO_LENGTH_M, DEFAULT_EGO_WIDTH_M, VEHICLE_WIDTH_M
from hwysim.state import COLLISION_NAMES, DONE_COLLISION, DONE_NAMES
from viz import style
from viz.trace import EpisodeTrace


def dataset_episode_rows(ds, episode: int) -> np.ndarray:
    """Global sample rows of `episode` in the Dataset `ds` (ConfigError naming what the dataset holds)."""
    ids = np.asarray(ds.episodes["episode"])
    where = np.flatnonzero(ids == int(episode))
    if where.shape[0] == 0:
        held = np.sort(ids)
        shown = ", ".join(str(int(e)) for e in held[:10]) + (", ..." if held.shape[0] > 10 else "")
        raise ConfigError(f"episode {episode} is not in the dataset ({held.shape[0]} episodes: {shown})")
    k = int(where[0])
    start, samples = int(ds.episodes["start_row"][k]), int(ds.episodes["samples"][k])
    if samples == 0:
        raise ConfigError(f"episode {episode} has no samples in the dataset (all dropped by processing)")
    return np.arange(start, start + samples, dtype=np.int64)


def dataset_episode_trace(ds, episode: int, track, log_every: int = 1,
                          image_every: int = style.LANE_IMAGE_EVERY_STEPS) -> EpisodeTrace:
    rows = dataset_episode_rows(ds, episode)
    k = int(np.flatnonzero(np.asarray(ds.episodes["episode"]) == int(episode))[0])
    table = {name: ds.episodes[name][k] for name in ds.episodes}

    def column(name, dtype=np.float64):
        return ds.take(name, rows).astype(dtype)

    n = rows.shape[0]
    ex, ey, eh = column("ego_x"), column("ego_y"), column("ego_heading")
    scene_rows = np.arange(0, n, max(1, int(log_every)), dtype=np.int64)
    # objects: ego frame -> world, at the scene steps
    ox, oy = column("obj_x")[scene_rows], column("obj_y")[scene_rows]  # (S, K)
    valid = column("obj_lane_id", np.int64)[scene_rows] > 0
    c, s = np.cos(eh[scene_rows])[:, None], np.sin(eh[scene_rows])[:, None]
    wx = ex[scene_rows, None] + c * ox - s * oy
    wy = ey[scene_rows, None] + s * ox + c * oy
    heading = np.zeros_like(wx)
    if valid.any():
        arrays = track.arrays
        s_ref, d_ref = world_to_frenet_batch(arrays, np.ascontiguousarray(wx[valid]), np.ascontiguousarray(wy[valid]))
        heading[valid] = frenet_to_world_batch(arrays, s_ref, d_ref)[2]
    stride = max(1, round(image_every / max(1, int(log_every))))
    image_rows = scene_rows[::stride]
    done = int(table["done_reason"])
    notes = []
    if done == int(DONE_COLLISION):
        kind = int(table["collision_kind"])
        notes.append((n - 1, "WARN", f"dataset ends here: the episode ended in a collision "
                                     f"({COLLISION_NAMES[kind] if 0 <= kind < len(COLLISION_NAMES) else kind}); "
                                     f"processing dropped the 5 s before it and the last 2.5 s"))
    else:
        end = DONE_NAMES[done] if 0 <= done < len(DONE_NAMES) else str(done)
        notes.append((n - 1, "INFO", f"dataset ends here: processing dropped the last 2.5 s (episode end: {end})"))
    shape = wx.shape
    meta = {"source": "dataset", "dataset": str(ds.root), "episode": int(episode),
            "density_veh_per_km": round(float(table["density"]), 2),
            "behaviour_mix_slow_normal_fast": tuple(round(float(table[f"share_{b}"]), 3)
                                                    for b in ("slow", "normal", "fast")),
            "raw_steps": int(table["raw_steps"]), "samples": n, "log_every": int(log_every),
            "policy": "expert (dataset)", "episode_end": DONE_NAMES[done] if 0 <= done < len(DONE_NAMES) else done}
    return EpisodeTrace(
        episode=int(episode), dt=float(SimParams().dt), step=column("step", np.int64),
        ego_x=ex, ego_y=ey, ego_heading=eh, ego_speed=column("ego_speed"), speed_limit=column("speed_limit"),
        set_speed=column("set_speed"), ta_state=column("ta_state", np.int64), ta_dir=column("ta_dir", np.int64),
        command=column("command", np.int64), events=column("events", np.int64),
        collision_with=np.full(n, -1, np.int64), collision_kind=np.zeros(n, np.int64),
        scene_rows=scene_rows, veh_x=wx, veh_y=wy, veh_heading=heading,
        veh_length=column("obj_length")[scene_rows], veh_width=np.full(shape, VEHICLE_WIDTH_M),
        veh_class=np.full(shape, style.TRAFFIC_CLASS_UNKNOWN, np.int64), veh_valid=valid,
        future_xy=ds.take("future_xy", rows[scene_rows]).astype(np.float32), future_valid=np.ones(shape[0], bool),
        image_rows=image_rows, obj_x=column("obj_x")[image_rows], obj_y=column("obj_y")[image_rows],
        obj_length=column("obj_length")[image_rows], obj_valid=column("obj_lane_id", np.int64)[image_rows] > 0,
        ego_length=DEFAULT_EGO_LENGTH_M, ego_width=DEFAULT_EGO_WIDTH_M, done_reason=0, meta=meta, notes=notes)
