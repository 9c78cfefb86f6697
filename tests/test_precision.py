"""`hwysim train --precision bf16` (planner/precision.py): end to end, deterministic, recorded, refused where the
CPU has no native bf16; attention stays float32 under autocast (planner/model.py, SwapBlock.attention)."""

import json

import pytest
import torch

from helpers import assert_one_line_error, in_process
from hwysim.cli import main
from planner.checkpoint import load_checkpoint
from planner.model import SwapBlock, make_config
from planner.precision import cpu_has_native_bf16

COMMON = ["--batch-size", "4", "--epochs", "1", "--limit-train-batches", "4", "--limit-val-batches", "1",
          "--log-every", "1", "--val-fraction", "0.25", "--no-progress", "--no-rerun", "--model", "swap_aux",
          "--seed", "3"]
needs_bf16 = pytest.mark.skipif(not cpu_has_native_bf16(), reason="this CPU has no native bf16")


def train_cli(*args) -> int:
    return main(["train", *[str(a) for a in args]])


@pytest.fixture(scope="module")
def bf16_runs(planner_tiny_dataset, tmp_path_factory):
    if not cpu_has_native_bf16():
        pytest.skip("this CPU has no native bf16")
    base = tmp_path_factory.mktemp("bf16")
    for name in ("a", "b"):
        assert train_cli("--data", planner_tiny_dataset, "--out", base / name, "--precision", "bf16", *COMMON) == 0
    # c: stopped after 2 steps, then resumed without --precision (the checkpoint's bf16)
    assert train_cli("--data", planner_tiny_dataset, "--out", base / "c", "--precision", "bf16", *COMMON,
                     "--max-steps", "2") == 0
    assert train_cli("--data", planner_tiny_dataset, "--out", base / "c", "--resume", *COMMON) == 0
    return base / "a", base / "b", base / "c"


@needs_bf16
def test_bf16_training_runs_and_records_its_precision(bf16_runs):
    run = load_checkpoint(bf16_runs[0] / "checkpoint.pt")
    assert run["train_config"]["precision"] == "bf16" and run["global_step"] == 4
    losses = run["curves"]["total"][:, 1]  # (steps,) training loss per step
    assert len(losses) == 4 and torch.all(torch.isfinite(losses))
    record = run["history"][-1]
    assert record["precision"] == "bf16" and record["val_loss_total"] is not None
    lines = [json.loads(line) for line in (bf16_runs[0] / "metrics.jsonl").read_text().splitlines()]
    assert [line["precision"] for line in lines] == ["bf16"]
    for value in run["model_state"].values():  # master weights stay float32
        assert not value.is_floating_point() or value.dtype == torch.float32


@needs_bf16
def test_bf16_training_is_deterministic(bf16_runs):
    a, b = (load_checkpoint(run / "checkpoint.pt") for run in bf16_runs[:2])
    for key in a["model_state"]:
        assert torch.equal(a["model_state"][key], b["model_state"][key]), key
    assert torch.equal(a["curves"]["total"], b["curves"]["total"])


@needs_bf16
def test_bf16_resume_is_exact(bf16_runs):
    a, c = load_checkpoint(bf16_runs[0] / "checkpoint.pt"), load_checkpoint(bf16_runs[2] / "checkpoint.pt")
    assert c["train_config"]["precision"] == "bf16" and c["global_step"] == a["global_step"] == 4
    for key in a["model_state"]:
        assert torch.equal(a["model_state"][key], c["model_state"][key]), key
    assert torch.equal(a["curves"]["total"], c["curves"]["total"])


@needs_bf16
def test_resume_keeps_the_checkpoint_precision(bf16_runs, planner_tiny_dataset, capsys):
    run = bf16_runs[0]
    before = (run / "checkpoint.pt").read_bytes()
    code = train_cli("--data", planner_tiny_dataset, "--out", run, "--resume", "--precision", "fp32", *COMMON)
    assert_one_line_error(in_process(code, capsys), "--precision bf16", prefix="hwysim train: error:")
    assert (run / "checkpoint.pt").read_bytes() == before


def test_bf16_refused_on_a_cpu_without_native_bf16(planner_tiny_dataset, tmp_path, capsys, monkeypatch):
    import planner.precision

    monkeypatch.setattr(planner.precision, "cpu_has_native_bf16", lambda: False)
    out = tmp_path / "run"
    code = train_cli("--data", planner_tiny_dataset, "--out", out, "--precision", "bf16", "--device", "cpu", *COMMON)
    assert_one_line_error(in_process(code, capsys), "no native bf16", prefix="hwysim train: error:")
    assert not out.exists()


def test_unknown_precision_is_refused(planner_tiny_dataset, tmp_path, capsys):
    for command in (["train", "--model", "mlp"], ["ablation"]):
        try:
            code = main([*command, "--data", str(planner_tiny_dataset), "--out", str(tmp_path / "x"),
                         "--precision", "fp16"])
        except SystemExit as stop:  # argparse
            code = stop.code
        assert_one_line_error(in_process(code, capsys), "--precision", "invalid choice")
        assert not (tmp_path / "x").exists()


@needs_bf16
def test_attention_runs_in_float32_under_autocast(monkeypatch):
    """Under bf16 autocast the attention kernel sees float32 q, k, v with autocast off, and the block's attention
    equals the fp32 attention of the same (bf16-rounded) projections."""
    seen = []
    original = torch.nn.functional.scaled_dot_product_attention

    def spy(q, k, v, **kwargs):
        seen.append((q.dtype, k.dtype, v.dtype, torch.is_autocast_enabled("cpu"), kwargs.get("dropout_p", 0.0)))
        return original(q, k, v, **kwargs)

    monkeypatch.setattr(torch.nn.functional, "scaled_dot_product_attention", spy)
    torch.manual_seed(0)
    block = SwapBlock(make_config("swap_aux", "paper"), "time").train()  # paper dropout 0.1: none on the weights
    seq = torch.randn(3, 6, 106)  # (B, L, W)
    valid = torch.ones(3, 6, dtype=torch.bool)
    valid[0, 4:] = False
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = block.attention(seq, valid)  # (B, L, W)
        qkv = block.qkv(seq)  # (B, L, 3 A) in bf16, as the block computed it
    assert seen[0] == (torch.float32, torch.float32, torch.float32, False, 0.0)
    B, L, H, A = 3, 6, block.n_heads, block.attn_dim
    q, k, v = qkv.float().view(B, L, 3, H, A // H).permute(2, 0, 3, 1, 4).unbind(0)
    scores = (q @ k.transpose(-1, -2)) / (A // H) ** 0.5  # (B, H, L, L) in float32
    scores = scores.masked_fill(~valid[:, None, None, :], float("-inf"))
    reference = (scores.softmax(-1) @ v).to(torch.bfloat16)  # (B, H, L, Dh)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        expected = block.proj(reference.transpose(1, 2).reshape(B, L, A))
    torch.testing.assert_close(y.float(), expected.float(), rtol=0, atol=1e-3)  # bf16 attention: 2e-3 off
    fp32 = block.attention(seq, valid)  # no autocast: the same within bf16 rounding
    torch.testing.assert_close(y.float(), fp32, rtol=0, atol=1e-2)
    assert torch.equal(fp32, block.attention(seq, valid))  # training mode, yet no dropout on the weights


@pytest.mark.parametrize("preset", ["small", "paper"])
def test_the_channels_last_layout_computes_the_same_function(preset):
    """prepare_model / prepare_inputs change the image encoder's memory layout only (both precisions use it)."""
    from planner.model import Planner
    from planner.precision import prepare_inputs, prepare_model

    torch.manual_seed(0)
    plain = Planner(make_config("swap_aux", preset)).double()
    laid_out = Planner(make_config("swap_aux", preset)).double()
    laid_out.load_state_dict(plain.state_dict())
    prepare_model(laid_out, torch.device("cpu"))
    conv = next(m for m in laid_out.image_encoder.modules() if isinstance(m, torch.nn.Conv2d))
    assert conv.weight.is_contiguous(memory_format=torch.channels_last) and not conv.weight.is_contiguous()
    if preset == "paper":  # on a CPU the ResNet's last two stages are NCHW (tests/test_resnet.py)
        assert laid_out.image_encoder.contiguous_from_stage == 2
    B = 3
    inputs = {"objects": torch.randn(B, 6, 106, dtype=torch.float64), "frame_mask": torch.ones(B, 6, dtype=torch.bool),
              "object_mask": torch.rand(B, 6, 20) > 0.3, "images": torch.rand(B, 6, 100, 50, dtype=torch.float64)}
    prepared = prepare_inputs(inputs)
    assert prepared["images"].is_contiguous(memory_format=torch.channels_last)
    assert prepared["objects"] is inputs["objects"] and inputs["images"].is_contiguous()  # the caller's dict kept
    plain.eval(), laid_out.eval()
    a, b = plain(**inputs), laid_out(**prepared)
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=1e-10, atol=1e-10)
