"""The shipped model, models/small (best.pt with model_card.json and model_card.md, written by
`python -m planner.model_card ABLATION/best_model models/small`).

What CI checks here: the files are the card's (sha256, size, variant, step), the checkpoint loads without pickle
into the model class its config names, the card's commands point at the shipped file, and the model drives
closed loop on the evaluation track with the card's decision layer. The card's full row (150 one-lap
episodes, about 2 minutes) is reproduced by the card's `hwysim eval` command; it matches to float rounding only
on the CPU kind the card names (the model's float sums differ between AVX2, AVX-512 and AMX kernels, and a
closed loop carries such a difference into the trajectory; docs/results/ablation.md names the CPU), and
tests/test_planner_ablation.py proves the card's reproduction exactly on the machine that made it.
"""

import hashlib
import json
import shlex
from pathlib import Path

import torch

from hwysim.cli import main
from model_card_check import card_eval_argv
from planner.checkpoint import load_planner

MODEL = Path(__file__).resolve().parent.parent / "models" / "small"
CARD = json.loads((MODEL / "model_card.json").read_text())


def test_the_files_are_the_cards_and_load_without_pickle():
    """Guards against a best.pt replaced without its card, a card whose commands point elsewhere, and a
    checkpoint that needs pickled objects or no longer fits the model class."""
    assert hashlib.sha256((MODEL / "best.pt").read_bytes()).hexdigest() == CARD["checkpoint"]["sha256"]
    assert (MODEL / "best.pt").stat().st_size == CARD["checkpoint"]["bytes"]
    payload = torch.load(MODEL / "best.pt", weights_only=True, map_location="cpu")  # no pickled objects
    assert payload["model_config"]["variant"] == CARD["variant"] and payload["optimizer_state"] == {}
    assert payload["global_step"] == CARD["checkpoint"]["step"]
    model, normaliser, _ = load_planner(MODEL / "best.pt", map_location="cpu")  # strict state-dict load
    assert model.cfg.variant == CARD["variant"]
    eval_argv = shlex.split(CARD["eval_command"])
    assert eval_argv[:2] == ["hwysim", "eval"]
    assert eval_argv[eval_argv.index("--checkpoint") + 1] == "models/small/best.pt"
    assert CARD["eval_command"] in (MODEL / "model_card.md").read_text()
    assert CARD["protocol"]["track"] == "eval" and CARD["protocol"]["episodes"] == 50


def test_the_cards_eval_command_spells_out_its_whole_decision_layer():
    """Guards against a card whose command leans on today's defaults: when a default changes (the gap check was
    turned on after this card was made), the command must still run the layer that made its row."""
    from hwysim.cli import build_parser
    from hwysim.commands.decision_flags import FLAGS, decision_settings
    from planner.decision import DecisionSettings

    stored = CARD["protocol"]["decision"]
    assert set(stored) == set(DecisionSettings().to_dict())  # every part named
    args = build_parser().parse_args(shlex.split(CARD["eval_command"])[1:])
    assert decision_settings(args) == DecisionSettings(**stored)
    argv = shlex.split(CARD["eval_command"])
    for dest in FLAGS:  # each flag given explicitly, so that no default decides it
        flag = "--" + dest.replace("_", "-")
        assert flag in argv or "--no-" + flag[2:] in argv, flag


def test_it_drives_the_evaluation_track_with_its_cards_decision_layer(tmp_path):
    """One episode per density of the card's protocol, cut to 3,000 steps (60 s): the model changes lanes
    and causes no ego-fault collision (guards against shipping a model that never asks for a change, as the
    paper's unweighted loss gives at these budgets, or one that crashes)."""
    argv = card_eval_argv(CARD, MODEL / "best.pt", tmp_path / "eval")  # the card's protocol and decision layer
    argv[argv.index("--episodes") + 1] = "1"
    argv[argv.index("--max-steps") + 1] = "3000"
    assert main(argv) == 0
    rows = json.loads((tmp_path / "eval" / "results.json").read_text())["episodes"]
    assert len(rows) == len(CARD["protocol"]["densities"])
    assert sum(r["left_lane_changes"] + r["right_lane_changes"] for r in rows) > 0
    assert all(not r["ego_fault"] for r in rows)
