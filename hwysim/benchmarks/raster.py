"""Benchmark of the lane-ID image renderer (hwysim.raster), single thread.

    python -m hwysim.benchmarks.raster [--images 4096] [--repeats 7]     (also part of `hwysim bench`)

prints one JSON line {"raster_images_per_s_per_core": ..., ...}. The batch holds realistic scenes: half on the
`train`, half on the `eval` track, ego at a uniform random s in a random lane (lateral jitter sd 0.3 m, 10 %
anywhere across the road as if changing lanes, heading jitter sd 0.03 rad), 20 object slots with 5..20 valid
vehicles at random lanes within +-100 m along the road (lengths 4-5 m, 10 % trucks of 12-16 m), given in the
ego frame as the observation's object list is. The figure is the median over `repeats` timed renders after
one warm-up (which also compiles).

"""
from __future__ import annotations

import argparse
import json

import numpy as np

from hwysim import raster
from hwysim.benchmarks.timing import median_seconds
from hwysim.geometry import frenet_to_world_batch
from hwysim.track import load_track

N_OBJECTS = 20


def sample_scenes(track, n_images: int, n_objects: int = N_OBJECTS, seed: int = 0) -> dict:
    """Realistic ego poses and object lists on `track` (a Track); arrays as render_lane_images takes them."""
    rng = np.random.default_rng(seed)
    a = track.arrays
    w = a.lane_width
    lanes = a.n_lanes
    s = rng.uniform(0.0, a.ref_length, n_images)
    d = rng.integers(0, lanes, n_images) * w + rng.normal(0.0, 0.3, n_images)
    changing = rng.random(n_images) < 0.1
    d[changing] = rng.uniform(-0.3 * w, (lanes - 0.7) * w, int(changing.sum()))
    ex, ey, eh = frenet_to_world_batch(a, s, d)
    eh = eh + rng.normal(0.0, 0.03, n_images)

    os_ = (s[:, None] + rng.uniform(-100.0, 100.0, (n_images, n_objects))) % a.ref_length
    od = rng.integers(0, lanes, (n_images, n_objects)) * w + rng.normal(0.0, 0.2, (n_images, n_objects))
    wx, wy, _ = frenet_to_world_batch(a, os_.ravel(), od.ravel())
    wx = wx.reshape(n_images, n_objects) - ex[:, None]
    wy = wy.reshape(n_images, n_objects) - ey[:, None]
    c, sn = np.cos(eh)[:, None], np.sin(eh)[:, None]
    obj_x = wx * c + wy * sn
    obj_y = -wx * sn + wy * c
    length = rng.uniform(4.0, 5.0, (n_images, n_objects))
    truck = rng.random((n_images, n_objects)) < 0.1
    length[truck] = rng.uniform(12.0, 16.0, int(truck.sum()))
    # nearest first, like the observation's object list, and a random number of valid slots
    order = np.argsort(np.hypot(obj_x, obj_y), axis=1)
    obj_x = np.take_along_axis(obj_x, order, 1)
    obj_y = np.take_along_axis(obj_y, order, 1)
    length = np.take_along_axis(length, order, 1)
    n_valid = rng.integers(5, n_objects + 1, n_images)
    valid = np.arange(n_objects)[None, :] < n_valid[:, None]
    obj_x[~valid] = 0.0
    obj_y[~valid] = 0.0
    length[~valid] = 0.0
    return dict(ego_x=ex, ego_y=ey, ego_heading=eh, obj_x=obj_x, obj_y=obj_y, obj_length=length,
                obj_valid=valid)


def measure_raster_images_per_s(n_images: int = 4096, repeats: int = 7, seed: int = 0) -> float:
    """Images per second on ONE thread (median of `repeats` renders of a realistic batch, after warm-up)."""
    half = n_images // 2
    batches = []
    for name, count in (("train", half), ("eval", n_images - half)):
        track = load_track(name)
        batches.append((track, sample_scenes(track, count, seed=seed), np.empty(
            (count, raster.IMAGE_ROWS, raster.IMAGE_COLS), dtype=np.uint8)))
    def render_all():
        for track, scenes, out in batches:
            raster.render_lane_images(track, out=out, threads=1, **scenes)

    return n_images / median_seconds(render_all, repeats)  # one warm-up call: compile / load the cache


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m hwysim.benchmarks.raster", description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=4096)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args(argv)
    rate = measure_raster_images_per_s(args.images, args.repeats)
    print(json.dumps({"raster_images_per_s_per_core": round(rate, 1), "n_images": args.images,
                      "repeats": args.repeats, "threads": 1}))


if __name__ == "__main__":
    main()
