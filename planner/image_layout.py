"""Lane-ID image kernels: a 256-entry lookup table applied to uint8 images in one pass, in the layout the
planner's image encoder reads (channels_last) and, for the learned policy's decisions, gathered from a ring of
stored images. What the table holds is planner/normalise.py's (image_lut); this file only moves pixels.
"""
from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def apply_lut(src, lut, dst):  # (n,) uint8, (256,) float32, (n,) float32
    for i in range(src.size):
        dst[i] = lut[src[i]]


def lut_channels_last(images_uint8: np.ndarray, lut: np.ndarray) -> np.ndarray:
    """(B, T, H, W) uint8 -> (B, H, W, T) lut[pixel] in lut's dtype, in one pass."""
    src = np.ascontiguousarray(images_uint8, dtype=np.uint8)
    B, T, H, W = src.shape
    out = np.empty((B, H, W, T), lut.dtype)
    apply_lut_channels_last(src, lut, out)
    return out


@numba.njit(cache=True, nogil=True)
def apply_lut_channels_last(src, lut, dst):  # (B, T, H, W) uint8, (256,) float32 or int16, (B, H, W, T) as lut
    # per image row: each frame's row read in order, written at stride T into the row's (W, T) block (which
    # stays in cache), rather than T frames read at once for each pixel
    for b in range(src.shape[0]):
        for r in range(src.shape[2]):
            for t in range(src.shape[1]):
                for c in range(src.shape[3]):
                    dst[b, r, c, t] = lut[src[b, t, r, c]]


@numba.njit(cache=True, nogil=True)
def gather_images(ring, rows, slots, valid, lut, dst):
    """dst[b, k] = lut[ring[rows[b], slots[b, k]]] where valid[b, k], else lut[0] (the value of an all-zero
    image, as the training loader gives a frame before the episode start): one pass, gather and LUT fused.

    ring (E, S, H, W) uint8 images; rows (B,) int64; slots (B, K) int64; valid (B, K) bool;
    lut (256,) float32; dst (B, K, H, W) float32 (what the learned policy's decision gathers: 6 history
    images per deciding environment, each stored once in the ring). Serial: called between torch's parallel
    regions: a numba prange region here waits on torch's spinning threads and runs many times slower.
    """
    n_images = slots.shape[0] * slots.shape[1]
    for i in range(n_images):
        b, k = i // slots.shape[1], i % slots.shape[1]
        out = dst[b, k]
        if not valid[b, k]:
            out[:] = lut[0]
            continue
        src = ring[rows[b], slots[b, k]]
        for r in range(src.shape[0]):
            for c in range(src.shape[1]):
                out[r, c] = lut[src[r, c]]
