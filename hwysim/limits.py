"""Documented maxima of every size a user can ask for, and memory estimates checked before allocating.

A value above a maximum, or a run whose estimated memory is above the memory limit, is refused with one
line that names the flag, the estimate and the limit (hwysim/commands/checks.py gives the CLI's messages).

    MAX_ENVS                 65,536 parallel environments
    MAX_EPISODES             1,000,000 episodes in one collection or evaluation (the paper: 900)
    MAX_STEPS_PER_EPISODE    1,000,000 steps of 20 ms = 20,000 s (the paper: 10,000 = 200 s)
    MAX_SEED                 2**63 - 1 (seeds are hashed as unsigned 64-bit counters)
    MAX_EPISODE_ID           2**62 (episode ids are int64; ids are offset by at most MAX_EPISODES)
    MAX_BATCH_SIZE           65,536 samples per training batch
    MAX_WORKERS              256 DataLoader workers
    memory limit             HWYSIM_MEMORY_LIMIT_GB if set, else 80 % of the machine's physical memory

The estimates count the big arrays only (simulator state, collection buffers, training batches), so they
are lower bounds; they exist to refuse what cannot fit, not to budget what can.
"""
from __future__ import annotations

import os

MAX_ENVS = 65_536
MAX_EPISODES = 1_000_000
MAX_STEPS_PER_EPISODE = 1_000_000
MAX_SEED = 2 ** 63 - 1
MAX_EPISODE_ID = 2 ** 62
MAX_BATCH_SIZE = 65_536
MAX_WORKERS = 256
MAX_SHARDS = 1_000_000
MAX_EPOCHS = 1_000_000

SIM_BYTES_PER_SLOT = 256  # packed vehicle state (20 float64/int64 fields = 160 B) plus scratch, measured ~168 B
SIM_BYTES_PER_ENV = 4096  # per-environment state and the observer's object list (measured ~2.5 kB)
TRAIN_BYTES_PER_SAMPLE = 6 * 100 * 50 * 4 + 6 * 20 * 8 * 4  # 6 float32 lane images + the object history
MEMORY_LIMIT_ENV = "HWYSIM_MEMORY_LIMIT_GB"


def memory_limit_bytes() -> int:
    """[B] the most memory one run may plan to use (see the module docstring)."""
    text = os.environ.get(MEMORY_LIMIT_ENV)
    if text:
        try:
            value = float(text)
        except ValueError:
            value = float("nan")
        if value > 0:  # NaN and non-positive values fall back to the default
            return int(value * 2 ** 30)
    try:
        physical = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        physical = 16 * 2 ** 30
    return int(0.8 * physical)


def sim_capacity(max_density_per_km: float, ref_length_m: float) -> int:
    """Vehicle slots per environment of a BatchSim (the formula of BatchSim.__init__)."""
    return int(max_density_per_km * ref_length_m / 1000.0 + 0.5) + 1


def sim_bytes(n_envs: int, max_density_per_km: float, ref_length_m: float) -> int:
    """[B] estimated memory of a BatchSim and its Observer."""
    capacity = sim_capacity(max(max_density_per_km, 1.0), ref_length_m)
    return int(n_envs) * (capacity * SIM_BYTES_PER_SLOT + SIM_BYTES_PER_ENV)


def collect_bytes(n_envs: int, episodes_per_shard: int, steps_per_episode: int) -> int:
    """[B] estimated memory of a collection's buffers: the raw (E, steps) columns of every environment plus
    the processed samples of the work units in progress (about one unit per batch of environments)."""
    from hwysim.dataset.schema import bytes_per_sample  # lazy: numpy, which `hwysim --help` needs not

    episodes_held = int(n_envs) + int(episodes_per_shard)
    return episodes_held * int(steps_per_episode) * bytes_per_sample()


def record_bytes(n_envs: int, steps: int, log_every: int, max_density_per_km: float, ref_length_m: float) -> int:
    """[B] estimated memory of `hwysim record`'s buffers at the end of an episode of `steps` steps: the scene
    (x, y, heading float32 of every slot, every log_every steps) and 12 float64 time series every step
    (viz/recording.py), per environment."""
    capacity = sim_capacity(max(max_density_per_km, 1.0), ref_length_m)
    per_env = -(-int(steps) // max(int(log_every), 1)) * 3 * 4 * capacity + int(steps) * 12 * 8
    return int(n_envs) * per_env


def train_bytes(batch_size: int, workers: int) -> int:
    """[B] estimated memory of the training batches in flight (main process + 2 prefetched per worker)."""
    return int(batch_size) * TRAIN_BYTES_PER_SAMPLE * (1 + 2 * int(workers))


def format_bytes(n: float) -> str:
    for unit, size in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6)):
        if n >= size:
            return f"{n / size:,.1f} {unit}"
    return f"{n / 1e3:,.1f} kB"
