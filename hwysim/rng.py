"""Counter-based random streams (splitmix64), one per environment.

Every random number is a pure function of (environment key, step, vehicle, purpose), so a trajectory
does not depend on the thread count, on the order environments are processed, or on which other
environments share the batch. numba's global RNG is never used in the simulator.
"""
from __future__ import annotations

import numpy as np

from hwysim.jit import hot_kernel

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_INV_2_53 = 1.0 / 9007199254740992.0  # 2**-53

# Purposes: distinct streams for distinct uses of randomness.
PURPOSE_SPAWN = np.int64(1)  # np.int64: no literal specialisation of the kernels
PURPOSE_CUT_IN = np.int64(2)  # lane-change decisions: abrupt, risky and competing cut-ins
PURPOSE_LANE_ANCHOR = np.int64(3)  # spawn: where lane k's row of vehicles starts (vehicle field = lane index)
PURPOSE_INCIDENT = np.int64(4)  # spawn: the episode's breakdown (vehicle field = 0)


@hot_kernel
def splitmix64(x):
    """One splitmix64 output for the uint64 state x."""
    z = np.uint64(x) + _GOLDEN
    z = (z ^ (z >> np.uint64(30))) * _MIX1
    z = (z ^ (z >> np.uint64(27))) * _MIX2
    return z ^ (z >> np.uint64(31))


@hot_kernel
def episode_key(seed, episode):
    """The stream key of one episode: a hash of (seed, episode), both non-negative integers."""
    return splitmix64(splitmix64(np.uint64(seed)) ^ np.uint64(episode))


@hot_kernel
def uniform01(key, step, vehicle, purpose, draw):
    """A float64 in [0, 1) for (key, step, vehicle, purpose, draw).

    Counter layout (bits): step << 28 | vehicle << 12 | purpose << 8 | draw, so up to 65,536 vehicles,
    16 purposes and 256 draws per (step, vehicle, purpose) stay distinct.
    """
    counter = (
        (np.uint64(step) << np.uint64(28))
        | (np.uint64(vehicle) << np.uint64(12))
        | (np.uint64(purpose) << np.uint64(8))
        | np.uint64(draw)
    )
    bits = splitmix64(np.uint64(key) ^ splitmix64(counter))
    return float(bits >> np.uint64(11)) * _INV_2_53


@hot_kernel
def normal01(key, step, vehicle, purpose, draw):
    """A standard normal deviate (Box-Muller on two counter draws: draw and draw + 1)."""
    u1 = uniform01(key, step, vehicle, purpose, draw)
    u2 = uniform01(key, step, vehicle, purpose, draw + np.int64(1))
    return np.sqrt(-2.0 * np.log(1.0 - u1)) * np.cos(2.0 * np.pi * u2)
