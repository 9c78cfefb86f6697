"""`python -m hwysim.benchmarks.conv_timing`: every convolution of the encoder, in its training layout, with the right FLOPs."""
from __future__ import annotations

import math

import pytest
import torch

from hwysim.benchmarks.conv_timing import main, table, time_convolutions
from hwysim.benchmarks.flops import model_costs


@pytest.mark.parametrize("preset", ["small", "paper"])
def test_rows_cover_every_convolution_and_their_forward_flops_match_the_flop_counter(preset):
    result = time_convolutions(preset, batch=2, repeats=1, matmul_size=256)
    from planner.model import Planner, make_config

    encoder = Planner(make_config("swap_aux", preset)).image_encoder
    assert len(result["rows"]) == sum(isinstance(m, torch.nn.Conv2d) for m in encoder.modules())
    # the hook's formula and torch's FlopCounterMode (hwysim/benchmarks/flops.py) count the same forward FLOPs
    assert result["forward_flops"] / 2 == model_costs("swap_aux", preset)["image_flops"]
    assert result["rows"][0]["input"] == (2, 6, 100, 50)
    for row in result["rows"]:
        assert row["seconds"] > 0 and math.isfinite(row["gflops"]) and row["gflops"] > 0
    assert math.isclose(result["total_s"], sum(r["seconds"] for r in result["rows"]))
    assert math.isclose(result["bound_samples_per_s"], 2 / result["total_s"])
    assert "samples/s" in table(result)


def test_paper_rows_use_the_cpu_layout_and_count_the_input_gradient_after_the_stem():
    result = time_convolutions("paper", batch=2, repeats=1, matmul_size=256)
    layouts = [row["layout"] for row in result["rows"]]
    # planner/resnet.py, ResNet18.use_cpu_layout: stem and stages 1-2 in channels_last, stages 3-4 in NCHW
    assert layouts == ["NHWC"] * 10 + ["NCHW"] * 10
    stem, second = result["rows"][0], result["rows"][1]
    stem_forward = 2 * 2 * 50 * 25 * 64 * 6 * 7 * 7  # B x H_out x W_out x C_out x C_in x 7 x 7 x 2
    assert stem["flops"] == 2 * stem_forward  # forward + weight gradient: the images need no gradient
    second_forward = 2 * 2 * 25 * 13 * 64 * 64 * 3 * 3
    assert second["flops"] == 3 * second_forward  # forward + input gradient + weight gradient


def test_the_command_line_prints_the_table_and_refuses_a_zero_batch(capsys):
    result = main(["--preset", "small", "--batch", "2", "--repeats", "1", "--matmul-size", "256"])
    printed = capsys.readouterr().out
    assert "training rate the convolutions alone allow" in printed and len(result["rows"]) >= 1
    assert "matrix multiply 256^3" in printed and result["matmul_gflops"] > 0
    with pytest.raises(SystemExit) as exit_info:
        main(["--batch", "0"])
    assert exit_info.value.code == 2
    assert "--batch, --repeats and --matmul-size must be at least 1" in capsys.readouterr().err
