"""Training precision (`hwysim train --precision fp32|bf16`): the autocast context and the memory layout.

    fp32  every op in float32 (the default).
    bf16  forward pass under torch.autocast(device, dtype=bfloat16): matrix products and convolutions
          run in bfloat16 (on CPU through oneDNN, with AMX or AVX512-BF16 where the CPU has them), while
          weights, gradients and Adam's state stay float32 (autocast casts copies) and the loss terms are
          computed in float32 from the outputs cast back (`forward`). Scaled dot-product attention runs
          in float32 under autocast too (planner/model.py, SwapBlock.attention). bf16 has the range of fp32,
          so no loss scaling is needed.

The image encoder's weights and its input images are in channels_last memory format, in both precisions
(oneDNN's convolutions prefer NHWC, above all the small preset's 4x4 patchify stem over 6 input channels:
the small preset trains about a quarter faster in channels_last, `hwysim bench` key
train_samples_per_s_small_cpu). The paper preset's ResNet runs its last two stages in NCHW on a CPU
(ResNet18.use_cpu_layout), where oneDNN's NHWC convolutions are slow on small maps. The trainer hands the CPU its images already in channels_last: fp32 as float32 from the loader
(Normaliser.images_channels_last), bf16 as uint8 turned into bf16 channels_last in the training process
(Normaliser.images_torch), so neither the layout copy nor autocast's cast happens there. The layout changes
no value a checkpoint stores (a checkpoint loads into either layout).

bf16 is refused (ConfigError, exit 2) on a CPU without native bf16 instructions (AVX512-BF16 or AMX-BF16):
there oneDNN would emulate bf16 (conversions around fp32 arithmetic), so it would bring no speed. On CUDA it
needs a GPU with bf16 (Ampere or newer).
"""
from __future__ import annotations

import contextlib

import torch
import torch.nn as nn

from hwysim.errors import ConfigError
from planner.resnet import ResNet18

PRECISIONS = ("fp32", "bf16")


def cpu_has_native_bf16() -> bool:
    """True when this CPU has bf16 dot-product instructions (AVX512-BF16 or AMX-BF16), as torch reports them."""
    checks = [getattr(torch.cpu, name, None) for name in ("_is_avx512_bf16_supported", "_is_amx_tile_supported")]
    return any(check is not None and bool(check()) for check in checks)


def check_precision(precision: str, device: torch.device) -> None:
    """ConfigError unless `precision` is known and `device` runs it natively."""
    if precision not in PRECISIONS:
        raise ConfigError(f"unknown --precision {precision!r}; allowed: {', '.join(PRECISIONS)}")
    if precision != "bf16":
        return
    if device.type == "cpu" and not cpu_has_native_bf16():
        raise ConfigError("--precision bf16: this CPU has no native bf16 instructions (AVX512-BF16 or AMX-BF16), "
                          "so bf16 would only be emulated; use --precision fp32")
    if device.type == "cuda" and not torch.cuda.is_bf16_supported():
        raise ConfigError(f"--precision bf16: {torch.cuda.get_device_name(device)} has no bf16 support; use "
                          f"--precision fp32")


def autocast(precision: str, device: torch.device):
    """The context of a forward pass: bf16 autocast on `device`'s type, or nothing for fp32."""
    if precision == "bf16":
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def prepare_model(model: nn.Module, device: torch.device) -> nn.Module:
    """Put the image encoder's weights in channels_last, the layout of both precisions (in place; values
    unchanged); on a CPU the ResNet's last two stages in NCHW instead (`ResNet18.use_cpu_layout`)."""
    if device.type == "cpu" and isinstance(model.image_encoder, ResNet18):
        model.image_encoder.use_cpu_layout()
    else:
        model.image_encoder.to(memory_format=torch.channels_last)
    return model


def prepare_inputs(inputs: dict) -> dict:
    """The images (B, T, H, W) in channels_last (the T frames are the encoder's channels); no copy when they
    already are (the trainer's CPU images, Normaliser.images_torch)."""
    inputs = dict(inputs)
    inputs["images"] = inputs["images"].contiguous(memory_format=torch.channels_last)
    return inputs


def forward(model: nn.Module, inputs: dict, precision: str, device: torch.device) -> dict:
    """model(**inputs) under `precision`'s autocast, outputs as float32 (autocast leaves the heads' outputs in
    bf16) for the loss and the metrics: the one forward pass of training, validation and the bench."""
    with autocast(precision, device):
        outputs = model(**inputs)
    return {key: value.float() for key, value in outputs.items()}
