"""How fast this machine runs the image encoder's convolutions in training, one by one: a bound on training speed.

    python -m hwysim.benchmarks.conv_timing [--preset paper] [--batch 256] [--repeats 3]

For each convolution of the preset's image encoder, in the memory layout `hwysim train` gives it on a CPU
(planner/precision.prepare_model) and with the input shape it sees in a training step (images of 6 x 100 x 50),
it times forward + backward as training runs them: the weight gradient always, the input gradient for every
convolution but the first (the images need none), with freed memory kept in the process as `hwysim train` keeps
it (planner/cpu_memory.py). Each row is the median of `repeats` calls after 2 warm-up
calls, fp32, in this process's torch threads. The table ends with the sum over all convolutions, the
training rate they alone would allow (batch / sum: every other part of the step free), and a large fp32 matrix
multiply (--matmul-size, 4096^3) as the machine's practical peak.

FLOPs: 2 per multiply-add; forward = 2 x B x H_out x W_out x C_out x C_in x k_h x k_w, the input gradient and
the weight gradient as much again each. The forward FLOPs summed over the rows are the encoder's forward FLOPs
(hwysim/benchmarks/flops.py counts the same).
"""
from __future__ import annotations

import argparse

import torch
import torch.nn as nn

from hwysim.benchmarks.host import measure_sgemm_gflops
from hwysim.benchmarks.timing import median_seconds
from planner.cpu_memory import keep_freed_memory
from planner.model import PRESETS, Planner, make_config
from planner.precision import prepare_model

IMAGE_SHAPE = (6, 100, 50)  # history frames, rows, columns of the lane-ID image stack


def _conv_inputs(encoder: nn.Module, images: torch.Tensor) -> list[tuple[nn.Conv2d, torch.Tensor, tuple]]:
    """(conv, its input as a training step sees it (layout kept), its output shape) for every Conv2d, in call order."""
    seen = []

    def hook(module, args, output):
        seen.append((module, args[0].detach().clone(memory_format=torch.preserve_format), tuple(output.shape)))

    handles = [m.register_forward_hook(hook) for m in encoder.modules() if isinstance(m, nn.Conv2d)]
    try:
        with torch.no_grad():
            encoder(images)
    finally:
        for handle in handles:
            handle.remove()
    return seen


def conv_forward_flops(conv: nn.Conv2d, output_shape: tuple) -> int:
    """2 x B x H_out x W_out x C_out x (C_in / groups) x k_h x k_w."""
    b, c_out, h, w = output_shape
    k_h, k_w = conv.kernel_size
    return 2 * b * h * w * c_out * (conv.in_channels // conv.groups) * k_h * k_w


def time_convolutions(preset: str = "paper", batch: int = 256, repeats: int = 3, seed: int = 0,
                      matmul_size: int = 4096) -> dict:
    """{"rows": [...], "total_s", "total_flops", "forward_flops", "bound_samples_per_s", "matmul_gflops", ...}.

    Each row: {"input", "out_channels", "kernel", "stride", "layout", "seconds", "flops", "gflops"}; "flops"
    counts forward + backward (the input gradient left out for the first convolution).
    """
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; allowed: {', '.join(PRESETS)}")
    keep_freed_memory()  # as `hwysim train` runs on a CPU: fresh buffers reuse freed pages (planner/cpu_memory.py)
    torch.manual_seed(seed)
    device = torch.device("cpu")
    encoder = prepare_model(Planner(make_config("swap_aux", preset)), device).image_encoder.train()
    images = torch.rand(batch, *IMAGE_SHAPE).contiguous(memory_format=torch.channels_last)  # as fp32 CPU ships it
    rows = []
    total_s = total_flops = forward_flops = 0
    for index, (conv, x, output_shape) in enumerate(_conv_inputs(encoder, images)):
        x = x.requires_grad_(index > 0)  # the first convolution reads the images, which need no gradient
        with torch.no_grad():
            grad = torch.ones_like(conv(x))  # the output's shape and memory layout, as autograd hands it back

        def step():
            conv(x).backward(grad)

        seconds = median_seconds(step, repeats, warmup=2)
        forward = conv_forward_flops(conv, output_shape)
        flops = forward * (3 if index > 0 else 2)
        layout = "NHWC" if x.is_contiguous(memory_format=torch.channels_last) and not x.is_contiguous() else "NCHW"
        rows.append({"input": tuple(x.shape), "out_channels": conv.out_channels, "kernel": conv.kernel_size[0],
                     "stride": conv.stride[0], "layout": layout, "seconds": seconds, "flops": flops,
                     "gflops": flops / seconds / 1e9})
        total_s += seconds
        total_flops += flops
        forward_flops += forward
    return {"rows": rows, "total_s": total_s, "total_flops": total_flops, "forward_flops": forward_flops,
            "bound_samples_per_s": batch / total_s if total_s > 0 else float("inf"),
            "matmul_gflops": measure_sgemm_gflops(matmul_size, repeats), "matmul_size": matmul_size, "batch": batch,
            "preset": preset, "threads": torch.get_num_threads()}


def table(result: dict) -> str:
    lines = [f"{result['preset']} preset image encoder, batch {result['batch']}, fp32, {result['threads']} torch "
             "thread(s), forward + backward per convolution:", "",
             "| input (B, C, H, W) | C_out | kernel / stride | layout | ms | GFLOP/s |", "|---|---:|---|---|---:|---:|"]
    for row in result["rows"]:
        lines.append(f"| {row['input']} | {row['out_channels']} | {row['kernel']} / {row['stride']} | {row['layout']} "
                     f"| {row['seconds'] * 1e3:.1f} | {row['gflops']:.0f} |")
    lines += ["", f"all convolutions: {result['total_s'] * 1e3:.0f} ms per batch, "
                  f"{result['total_flops'] / result['total_s'] / 1e9:.0f} GFLOP/s, "
                  f"{result['forward_flops'] / result['batch'] / 1e6:.0f} forward MFLOPs per sample",
              f"training rate the convolutions alone allow: {result['bound_samples_per_s']:.1f} samples/s",
              f"fp32 matrix multiply {result['matmul_size']}^3: {result['matmul_gflops']:.0f} GFLOP/s"]
    return "\n".join(lines)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m hwysim.benchmarks.conv_timing",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="paper", choices=PRESETS, help="model preset (default: paper)")
    parser.add_argument("--batch", type=int, default=256, help="batch size (default: 256, the training default)")
    parser.add_argument("--repeats", type=int, default=3, help="timed calls per convolution (default: 3)")
    parser.add_argument("--matmul-size", type=int, default=4096,
                        help="N of the N x N x N reference matrix multiply (default: 4096)")
    args = parser.parse_args(argv)
    if args.batch < 1 or args.repeats < 1 or args.matmul_size < 1:
        parser.error("--batch, --repeats and --matmul-size must be at least 1")
    result = time_convolutions(args.preset, args.batch, args.repeats, matmul_size=args.matmul_size)
    print(table(result))
    return result


if __name__ == "__main__":
    main()
