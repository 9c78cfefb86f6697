"""The shipped model (models/small/best.pt with its model_card.json): `hwysim eval` on the card's protocol
reproduces the card's closed-loop row. Skipped while the repository ships no model."""

import hashlib
import json
from pathlib import Path

import pytest
import torch

from model_card_check import assert_card_reproduces

MODEL = Path(__file__).resolve().parent.parent / "models" / "small"


@pytest.mark.slow
@pytest.mark.skipif(not (MODEL / "best.pt").is_file(),
                    reason="no model is shipped yet (models/small/best.pt is absent; `hwysim ablation` writes "
                           "one to OUT/best_model)")
def test_shipped_model_reproduces_its_card(tmp_path):
    card = json.loads((MODEL / "model_card.json").read_text())
    payload = torch.load(MODEL / "best.pt", weights_only=True, map_location="cpu")  # no pickled objects
    assert payload["model_config"]["variant"] == card["variant"]
    assert hashlib.sha256((MODEL / "best.pt").read_bytes()).hexdigest() == card["checkpoint"]["sha256"]
    assert_card_reproduces(MODEL / "best.pt", card, tmp_path / "eval")
