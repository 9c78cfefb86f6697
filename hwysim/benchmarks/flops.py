"""Parameters and forward FLOPs per sample of every planner variant and preset.

    python -m hwysim.benchmarks.flops            # Markdown table (the one in the README)

FLOPs are counted by torch.utils.flop_counter.FlopCounterMode on one forward pass of a batch of 8 in eval
mode, divided by 8: matrix multiplies, convolutions and attention, 2 FLOPs per multiply-add (norms,
activations and element-wise work are not counted). The counter does not see inside CPU
scaled_dot_product_attention, so its two products are added by formula: 4 L^2 D FLOPs per block and sample
(L tokens: T = 6 for a time block, F = 106 for a feature block; D = A, the q/k/v width, for a time block, and
D = H (T + 1) for a feature block, which attends through its token width: planner/model.py,
SwapBlock.attention_through_token_width). These are the FLOPs of the model's arithmetic: the CPU kernel runs
the feature attention on queries, keys and values padded with zero columns to a width of 16 per head
(ATTENTION_WIDTH_MULTIPLE, faster there than 7), so it executes 16/7 of the counted products; those on the
zero columns are not counted. The textbook form of the same feature attention would take 4 F^2 A + its
(B, F, 3 A) projection. "torso" is the attention blocks alone (the object history), "image" the image encoder
alone.
"""
from __future__ import annotations

import torch
from torch.utils.flop_counter import FlopCounterMode

from planner.model import PRESETS, VARIANTS, Planner, make_config

BATCH = 8


def _inputs(cfg, batch: int = BATCH):
    """Valid random inputs at the real sizes: (objects, frame_mask, object_mask, images)."""
    g = torch.Generator().manual_seed(0)
    T, F, V = cfg.n_frames, cfg.n_features, cfg.n_vehicles
    return (torch.randn(batch, T, F, generator=g), torch.ones(batch, T, dtype=torch.bool),
            torch.ones(batch, T, V, dtype=torch.bool),
            torch.rand(batch, T, cfg.image_height, cfg.image_width, generator=g))


def _count(fn) -> int:
    counter = FlopCounterMode(display=False)
    with counter, torch.no_grad():
        fn()
    return int(counter.get_total_flops())


def attention_products_flops(block) -> int:
    """FLOPs per sample of one block's two attention products (scores and weighted values), 4 L^2 D."""
    cfg = block.cfg
    tokens, width = (cfg.n_frames, cfg.n_features) if block.axis == "time" else (cfg.n_features, cfg.n_frames)
    depth = cfg.n_heads * (width + 1) if block.through_token_width else cfg.attn_dim
    return 4 * tokens ** 2 * depth


def model_costs(variant: str, preset: str) -> dict:
    """{"parameters", "forward_flops", "torso_flops", "image_flops"} per sample for one variant and preset."""
    torch.manual_seed(0)
    model = Planner(make_config(variant, preset)).eval()
    inputs = _inputs(model.cfg)
    total = _count(lambda: model(*inputs))
    image = _count(lambda: model.image_encoder(inputs[3]))
    torso = 0
    if variant != "mlp":
        embedded = model.embed(*inputs[:3])
        torso = _count(lambda: model.torso(*embedded))
        attention = sum(attention_products_flops(block) for block in model.blocks)
        torso += attention * BATCH
        total += attention * BATCH
    return {"parameters": model.num_parameters(), "forward_flops": total // BATCH,
            "torso_flops": torso // BATCH, "image_flops": image // BATCH}


def table() -> str:
    lines = ["| preset | variant | parameters | forward FLOPs / sample | of which torso | of which image |",
             "|---|---|---:|---:|---:|---:|"]
    for preset in PRESETS:
        for variant in VARIANTS:
            c = model_costs(variant, preset)
            lines.append(f"| {preset} | {variant} | {c['parameters']:,} | {c['forward_flops'] / 1e6:,.2f} M | "
                         f"{c['torso_flops'] / 1e6:,.2f} M | {c['image_flops'] / 1e6:,.2f} M |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(table())
