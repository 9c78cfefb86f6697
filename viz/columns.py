"""Zero-copy Arrow columns for `RecordingStream.send_columns`.

rerun's `Archetype.columns(...)` converts through per-component Python batches (~13 ms for 100k line strips);
building the Arrow arrays straight from numpy is ~0.2 ms. A column is a list array whose row r holds the
instances logged at time r; `lengths` (R,) gives the instance count of every row (0 = nothing at that time).
"""
from __future__ import annotations

import numpy as np
import pyarrow as pa

_F32 = pa.field("item", pa.float32(), nullable=False)
VEC2 = pa.list_(_F32, 2)  # rerun's Vec2D / Position2D
STRIP2 = pa.list_(pa.field("item", VEC2, nullable=False))  # rerun's LineStrip2D


class ArrowColumn:
    """A component column (the `ComponentColumnLike` interface send_columns reads)."""

    def __init__(self, descriptor, values: pa.Array, lengths):
        lengths = np.asarray(lengths, dtype=np.int64)
        offsets = np.zeros(lengths.shape[0] + 1, np.int32)
        np.cumsum(lengths, out=offsets[1:])
        if offsets[-1] != len(values):
            raise ValueError(f"{descriptor}: lengths sum to {offsets[-1]}, but there are {len(values)} instances")
        self.descriptor = descriptor
        self.array = pa.ListArray.from_arrays(pa.array(offsets), values)

    def component_descriptor(self):
        return self.descriptor

    def as_arrow_array(self) -> pa.Array:
        return self.array


def vec2(points) -> pa.Array:
    """(M, 2) -> M Vec2D."""
    flat = np.ascontiguousarray(points, dtype=np.float32).reshape(-1)
    return pa.FixedSizeListArray.from_arrays(pa.array(flat), type=VEC2)


def fixed(values, size: int) -> pa.Array:
    """(M, size) -> M fixed-size float32 lists (rerun's Vec3D: size 3, Mat3x3: size 9, column-major)."""
    flat = np.ascontiguousarray(values, dtype=np.float32).reshape(-1)
    return pa.FixedSizeListArray.from_arrays(pa.array(flat), type=pa.list_(_F32, size))


def strips(points, counts=None) -> pa.Array:
    """(M, P, 2) -> M line strips of P points each; or (Q, 2) points cut into strips of `counts` (M,) points."""
    points = np.ascontiguousarray(points, dtype=np.float32)
    if counts is None:
        m, p = points.shape[0], points.shape[1]
        offsets = np.arange(0, m * p + 1, p, dtype=np.int32)
        points = points.reshape(-1, 2)
    else:
        offsets = np.zeros(len(counts) + 1, np.int32)
        np.cumsum(counts, out=offsets[1:])
    return pa.ListArray.from_arrays(pa.array(offsets), vec2(points), type=STRIP2)


def floats(values) -> pa.Array:
    return pa.array(np.ascontiguousarray(values, dtype=np.float32).reshape(-1))


def doubles(values) -> pa.Array:
    return pa.array(np.ascontiguousarray(values, dtype=np.float64).reshape(-1))


def colors(values) -> pa.Array:
    return pa.array(np.ascontiguousarray(values, dtype=np.uint32).reshape(-1))


def class_ids(values) -> pa.Array:
    return pa.array(np.ascontiguousarray(values, dtype=np.uint16).reshape(-1))


def texts(values) -> pa.Array:
    return pa.array(list(values), type=pa.utf8())
