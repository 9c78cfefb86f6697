"""Defaults of the evaluation protocol that the CLI's light modules share (no numba, no torch here)."""
from __future__ import annotations

EVAL_STEPS = 20_000  # [steps of 20 ms] an evaluation episode's budget: `hwysim eval --max-steps`'s default,
# and `hwysim record --episode ID`'s default --steps, so that it replays the evaluated episode
