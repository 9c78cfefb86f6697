"""A model card's closed-loop row, reproduced: `hwysim eval --checkpoint CKPT` on the card's protocol settings.

Used by test_planner_ablation.py (the card an ablation writes) and test_shipped_model.py (models/small).
"""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from hwysim.cli import main
from hwysim.commands.decision_flags import decision_argv
from planner.decision import DecisionSettings
from planner.model_card import closed_loop_row


def card_eval_argv(card: dict, checkpoint: Path, out: Path) -> list[str]:
    """The `hwysim eval` arguments of the card's protocol, on `checkpoint`, writing to `out`."""
    protocol = card["protocol"]
    decision = protocol["decision"]
    return ["eval", "--checkpoint", str(checkpoint), "--out", str(out), "--episodes", str(protocol["episodes"]),
            "--densities", ",".join(f"{d:g}" for d in protocol["densities"]), "--seed", str(protocol["seed"]),
            "--envs", str(protocol["envs"]), "--max-steps", str(protocol["max_steps"]), "--track",
            protocol["track"], "--decision-period", repr(float(protocol["decision_period"])),
            *decision_argv(DecisionSettings.from_dict(decision).to_dict()), "--no-progress"]


def assert_card_reproduces(checkpoint: Path, card: dict, out: Path) -> None:
    """Evaluate `checkpoint` as the card says and compare every figure of its closed-loop row."""
    assert main(card_eval_argv(card, checkpoint, out)) == 0
    episodes = json.loads((out / "results.json").read_text())["episodes"]
    row = closed_loop_row(episodes, card["protocol"]["densities"])
    assert row.keys() == card["closed_loop"].keys()
    for density, figures in card["closed_loop"].items():
        for metric, value in figures.items():
            got = row[density][metric]
            if value is None:
                assert got is None, (density, metric, got)
            else:
                assert got == pytest.approx(value, rel=1e-9, abs=1e-9), (density, metric, got, value)
