"""The planner network: SwapTransformer (Shamsoshoara et al., arXiv 2401.01425) and its four baselines.

(One file: the five variants are one model whose parts switch by name; split, the switches would be spread out.)

One model definition, `Planner`, covers the five variants by name (`ModelConfig.variant`):

    mlp               flattened object history + image vector -> MLP                  (no attention)
    transformer       time blocks only: attention over the T frame tokens            (no aux losses)
    transformer_aux   time blocks only, aux heads trained                             (aux losses)
    transformer_swap  blocks alternate time / feature attention (the paper's swap)    (no aux losses)
    swap_aux          the paper's SwapTransformer: swap blocks + aux heads            (aux losses)

All variants output the same dict; the aux heads exist in every variant (so every checkpoint has one
layout) but their losses are only counted for aux variants (see `uses_aux` and planner/losses.py). So in
non-aux variants the aux heads get no gradient: under DDP use find_unused_parameters=not uses_aux(variant).

Inputs (already normalised by the data loader; shapes with B batch, T = 6 frames, newest first):
    objects      (B, T, F=106) float32  per frame: 6 ego features (speed, speed limit, lane id, left
                                        available, right available, lane-change status), then 20 vehicles
                                        x 5 features (speed, x, y, lane id, length), vehicle-major:
                                        vehicle k feature j is column 6 + 5 k + j.
    frame_mask   (B, T) bool            True where the frame exists; frame 0 must be valid.
    object_mask  (B, T, 20) bool        True where the vehicle slot holds a vehicle.
    images       (B, T, 100, 50) float  lane-ID images scaled to [0, 1]; the T frames are the T input
                                        channels of the image encoder (the paper's choice).
Outputs:
    lane_change  (B, 5, 4) logits       5 future steps x {keep, left, right, transition}
    speed        (B, 5)                 future speeds (in the loader's normalised speed unit)
    bezier       (B, 4, 2)              control points C1..C4 of a quartic Bezier curve (C0 = origin)
    car_network  (B, 21, 21)            pairwise distances ego + 20 vehicles (order as in the target)

Attention torso (the paper's layout, its code's bugs fixed). The object history stays ONE (B, T, F) tensor
of scalars between blocks; there is no per-scalar embedding.
  - Embedding: cells that hold no value (absent vehicles, frames before the episode start) are replaced by
    a learned per-feature "missing" value (F,), then a learned positional table P (T, F) is added BEFORE
    the torso: row P[t] is frame t's time encoding (a vector of width F, the width of a frame token) and
    column P[:, f] is feature f's encoding (width T, the width of a feature token), so one table is both
    the time and the feature positional encoding, and it lines up with whichever layout a block uses.
  - Time block: the T frame tokens of width F. Pre-LayerNorm over F, q/k/v = Linear(F, 3 A) (the
    block's own projection to the attention width A; paper preset A = 512, 8 heads of 64), heads split
    with a view + permute to (B, H, T, A/H), scaled dot-product attention over the T frames (frames
    before the episode start are masked keys), heads merged back, Linear(A, F), residual; then a
    per-token FFN F -> 4 F -> F, residual. Features of a frame meet in every projection (a frame token
    carries all 106 of them); frames meet only through attention.
  - Feature block: the same on the transpose (B, F, T): F feature tokens of width T (each feature's 6-frame
    history), q/k/v = Linear(T, 3 A), attention over the 106 features (vehicle slots absent in every frame
    are masked keys; the ego features never are), Linear(A, T), residual, FFN T -> 4 T -> T, residual, and
    transposed back. Time steps of one feature meet in the projections; features meet only through
    attention. Its tokens (T = 6) are narrower than a head (A / H = 64 or 32), so it computes the same
    attention through the token width (`SwapBlock.attention_through_token_width`): 7 / (A / H) of the
    products, and no (B, F, 3 A) projection in memory.
  Every block returns (B, T, F), so the orientation after the torso is the readout's for any number of
  blocks, and the positional table always matches the tensor it was added to.
  Deviation from the paper's layers, for CPU speed: no dropout on the attention weights (dropout acts on
  the residual branches, `SwapBlock.drop`, and in the neck). Attention-weight dropout forces torch's
  slow math kernel on CPU with a (B, H, L, L) Bernoulli mask; without it the fused (flash) kernel runs.
  Attention also runs in float32 under bf16 autocast (--precision bf16, planner/precision.py): q, k and v
  are cast to float32 with autocast disabled (a feature block's whole attention, projections included, is
  float32: its products are small), because the CPU's bf16 flash-attention backward is many times slower
  than its fp32 one. Neither change adds or renames a weight, so older checkpoints still load (they
  were trained with attention-weight dropout, which inference never used).

Image (as in the paper's figure: a CNN encoder beside the attention module). The image encoder sees the
6-frame stack as 6 channels and returns one vector per sample, (B, image_dim); it joins the torso output at
the readout.

Readout. After a final LayerNorm over F, the whole torso output (B, T, F) is flattened to (B, T*F) (636
values; the older frames have attended to the newest and vice versa), concatenated with the image vector
and mapped by a shared linear "neck" to the four head MLPs. The `mlp` variant replaces the torso and neck by
an MLP on the flattened inputs and the image vector.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from planner.resnet import IMAGE_ENCODERS, SMALL_CNN_STEMS, make_image_encoder

VARIANTS = ("mlp", "transformer", "transformer_aux", "transformer_swap", "swap_aux")
PRESETS = ("paper", "small")
# the width SwapBlock.attention_through_token_width pads its queries, keys and values to a multiple of (zeros)
ATTENTION_WIDTH_MULTIPLE = 16
AUX_VARIANTS = ("transformer_aux", "swap_aux")
SWAP_VARIANTS = ("transformer_swap", "swap_aux")


def uses_aux(variant: str) -> bool:
    """True for the variants whose loss includes the Bezier and car-network terms."""
    _check_name("variant", variant, VARIANTS)
    return variant in AUX_VARIANTS


def uses_swap(variant: str) -> bool:
    """True for the variants whose torso alternates time and feature attention."""
    _check_name("variant", variant, VARIANTS)
    return variant in SWAP_VARIANTS


def _check_name(kind: str, name: str, allowed: tuple[str, ...]) -> None:
    if name not in allowed:
        raise ValueError(f"unknown {kind} {name!r}; allowed: {', '.join(allowed)}")


@dataclass(frozen=True)
class ModelConfig:
    """Everything needed to rebuild a Planner; JSON-serialisable via to_dict/from_dict.

    Defaults are the `paper` preset of the SwapTransformer (`swap_aux`).
    """

    variant: str = "swap_aux"
    # input layout (fixed by the data interface)
    n_frames: int = 6  # T: history frames at 1 s spacing, newest first
    n_ego_features: int = 6
    n_vehicles: int = 20
    n_vehicle_features: int = 5
    image_height: int = 100
    image_width: int = 50
    # image encoder
    image_encoder: str = "resnet18"  # one of IMAGE_ENCODERS
    cnn_channels: tuple[int, ...] = (16, 32, 64, 64)  # SmallCNN only
    cnn_stem: str = "conv3x3"  # SmallCNN only: "conv3x3" (checkpoints before it existed) or "patch4"
    # attention torso
    attn_dim: int = 512  # A: width of q, k and v in every block (the paper's 512)
    n_heads: int = 8  # heads of A / n_heads each
    n_blocks: int = 5
    ff_mult: int = 4  # each block's per-token FFN: token width W -> ff_mult * W -> W (106 -> 424, 6 -> 24)
    dropout: float = 0.1
    # readout and heads
    neck_dim: int = 256
    head_hidden: int = 128
    mlp_hidden: int = 512  # `mlp` variant trunk width
    # outputs
    n_future: int = 5
    n_classes: int = 4
    n_control_points: int = 4  # C1..C4 of the quartic Bezier curve

    def __post_init__(self):
        _check_name("variant", self.variant, VARIANTS)
        _check_name("image encoder", self.image_encoder, IMAGE_ENCODERS)
        _check_name("SmallCNN stem", self.cnn_stem, SMALL_CNN_STEMS)
        for name in ("n_frames", "n_ego_features", "n_vehicles", "n_vehicle_features", "image_height",
                     "image_width", "attn_dim", "n_heads", "n_blocks", "ff_mult", "neck_dim", "head_hidden",
                     "mlp_hidden", "n_future", "n_classes", "n_control_points"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"ModelConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.attn_dim % self.n_heads != 0:
            raise ValueError(f"ModelConfig.attn_dim ({self.attn_dim}) must be divisible by n_heads ({self.n_heads})")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"ModelConfig.dropout must be in [0, 1), got {self.dropout}")

    @property
    def n_features(self) -> int:  # F = 6 + 20 * 5 = 106 scalar object features per frame
        return self.n_ego_features + self.n_vehicles * self.n_vehicle_features

    @property
    def n_nodes(self) -> int:  # 21 car-network nodes: ego + 20 vehicles
        return self.n_vehicles + 1

    @property
    def block_axes(self) -> tuple[str, ...]:
        """Attention axis of each encoder block: swap variants alternate, others attend over time only."""
        if self.variant == "mlp":
            return ()
        if uses_swap(self.variant):
            return tuple("time" if i % 2 == 0 else "feature" for i in range(self.n_blocks))
        return ("time",) * self.n_blocks

    def to_dict(self) -> dict:
        data = dataclasses.asdict(self)
        data["cnn_channels"] = list(self.cnn_channels)
        return data

    @classmethod
    def from_dict(cls, data: dict) -> "ModelConfig":
        known = {field.name for field in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown ModelConfig keys {unknown}; allowed: {', '.join(sorted(known))}")
        data = dict(data)
        if "cnn_channels" in data:
            data["cnn_channels"] = tuple(int(c) for c in data["cnn_channels"])
        return cls(**data)


# Preset numbers. `paper`: the paper's (ResNet-18 image encoder, 5 encoder blocks, q/k/v 512 wide, 8 heads).
# `small`: CPU-friendly (SmallCNN with a 4x4 patchify stem and 16/32/32 channels: 1.7x the encoder's training
# throughput of the 3x3-stem 8/16/32/32 before it, itself 1.6x that of 16/32/64/64; 3 blocks = time/feature/time
# for swap; q/k/v 64 wide in 2 heads).
PRESET_SETTINGS = {
    "paper": dict(image_encoder="resnet18", attn_dim=512, n_heads=8, n_blocks=5, ff_mult=4, dropout=0.1,
                  neck_dim=256, head_hidden=128, mlp_hidden=512),
    "small": dict(image_encoder="small_cnn", cnn_channels=(16, 32, 32), cnn_stem="patch4", attn_dim=64, n_heads=2,
                  n_blocks=3, ff_mult=4, dropout=0.0, neck_dim=128, head_hidden=64, mlp_hidden=256),
}


def make_config(variant: str, preset: str = "paper", **overrides) -> ModelConfig:
    """Config of a named variant and preset; keyword overrides replace single fields."""
    _check_name("variant", variant, VARIANTS)
    _check_name("preset", preset, PRESETS)
    return ModelConfig(variant=variant, **{**PRESET_SETTINGS[preset], **overrides})


class SwapBlock(nn.Module):
    """One pre-LayerNorm transformer encoder block over one layout of the (B, T, F) tensor.

    axis="time":    tokens are the T frames, each of width F; keys masked by frame_valid (B, T).
    axis="feature": tokens are the F features, each of width T (the transpose); keys masked by
                    feature_valid (B, F).
    Input and output are both (B, T, F).
    """

    def __init__(self, cfg: ModelConfig, axis: str):
        super().__init__()
        if axis not in ("time", "feature"):
            raise ValueError(f"unknown attention axis {axis!r}; allowed: time, feature")
        self.axis, self.cfg = axis, cfg
        width = cfg.n_features if axis == "time" else cfg.n_frames  # W: token width
        self.n_heads, self.attn_dim = cfg.n_heads, cfg.attn_dim
        self.norm1 = nn.LayerNorm(width)
        self.qkv = nn.Linear(width, 3 * cfg.attn_dim)  # the block's own projection W -> 3 A
        self.proj = nn.Linear(cfg.attn_dim, width)  # A -> W, back to the token width
        self.norm2 = nn.LayerNorm(width)
        hidden = cfg.ff_mult * width  # the usual 4 x the token width (a fixed 128 made the feature blocks' FFN
        # weight gradients, 6 x 128 matrices summed over 27 k tokens per batch, a top cost in the profile)
        self.ffn = nn.Sequential(nn.Linear(width, hidden), nn.GELU(), nn.Linear(hidden, width))
        self.drop = nn.Dropout(cfg.dropout)
        # feature blocks: tokens narrower than a head, so attention is computed through the token width
        self.through_token_width = width + 1 < cfg.attn_dim // cfg.n_heads

    def attention(self, seq: torch.Tensor, key_valid: torch.Tensor) -> torch.Tensor:
        """Multi-head self-attention: seq (B, L, W) tokens, key_valid (B, L) bool -> (B, L, W)."""
        if self.through_token_width:
            return self.attention_through_token_width(seq, key_valid)
        return self.attention_through_heads(seq, key_valid)

    def attention_through_heads(self, seq: torch.Tensor, key_valid: torch.Tensor) -> torch.Tensor:
        """The textbook form: project to q, k, v (B, H, L, Dh) each, attend, merge heads, project back."""
        B, L, _ = seq.shape
        H, A = self.n_heads, self.attn_dim
        qkv = self.qkv(seq).view(B, L, 3, H, A // H)  # (B, L, 3, H, Dh)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # 3 x (B, H, L, Dh): heads split per token
        with torch.autocast(device_type=seq.device.type, enabled=False):  # fp32 attention, also under bf16
            dtype = self.qkv.weight.dtype  # float32 (the weights' own dtype)
            y = F.scaled_dot_product_attention(q.to(dtype), k.to(dtype), v.to(dtype),
                                               attn_mask=key_valid[:, None, None, :])  # (B, H, L, Dh) float32
        y = y.to(qkv.dtype)  # back to the projection's dtype (bf16 under autocast)
        return self.proj(y.transpose(1, 2).reshape(B, L, A))  # (B, L, A) heads merged per token -> (B, L, W)

    def attention_through_token_width(self, seq: torch.Tensor, key_valid: torch.Tensor) -> torch.Tensor:
        """The same attention, with the same weights, computed in the token width W + 1 instead of Dh.

        With x = [seq, 1] (B, L, W + 1) and each head's projections written with their bias as one more
        column, Wq_h, Wk_h, Wv_h (Dh, W + 1), and Wo_h (W, Dh) the head's columns of the output projection:
            q_h k_h^T = x (Wq_h^T Wk_h) x^T = (x M_h) x^T          M_h = Wq_h^T Wk_h   (W + 1, W + 1)
            out = sum_h softmax(q_h k_h^T / sqrt(Dh)) v_h Wo_h^T + b_o
                = sum_h softmax((x M_h) x^T / sqrt(Dh)) x N_h + b_o     N_h = Wv_h^T Wo_h^T (W + 1, W)
        So one attention per head runs with queries x M_h, keys and values x, all (B, H, L, W + 1), and the
        (B, L, 3 A) projection never exists. Exact (up to rounding) for any W; cheaper when W + 1 < Dh,
        which is the feature block (W = T = 6 against Dh = 32 or 64): 7 / Dh of the products and memory (the
        attention itself runs padded to a width of 16, below, which the CPU kernel runs faster than 7).
        """
        B, L, W = seq.shape
        H, Dh = self.n_heads, self.attn_dim // self.n_heads
        with torch.autocast(device_type=seq.device.type, enabled=False):  # float32, also under bf16 autocast
            dtype = self.qkv.weight.dtype  # float32 (the weights' own dtype)
            x = torch.cat([seq.to(dtype), seq.new_ones(B, L, 1, dtype=dtype)], dim=-1)  # (B, L, W + 1)
            weights = torch.cat([self.qkv.weight, self.qkv.bias[:, None]], dim=1)  # (3 A, W + 1)
            wq, wk, wv = weights.view(3, H, Dh, W + 1).unbind(0)  # 3 x (H, Dh, W + 1)
            wo = self.proj.weight.view(W, H, Dh).permute(1, 2, 0)  # (H, Dh, W): wo[h, d, w] = Wo[w, h Dh + d]
            m = wq.transpose(1, 2) @ wk  # (H, W + 1, W + 1)
            n = wv.transpose(1, 2) @ wo  # (H, W + 1, W)
            query = torch.einsum("blk,hkj->bhlj", x, m)  # (B, H, L, W + 1)
            # Every head attends to the same keys and values, x, under the same mask, so the H heads' queries
            # are one sequence of H L queries: the same outputs bit for bit, and no (B, H, L, W + 1) copy of
            # x whose gradient must be summed back over the heads. (x's gradient is now summed in another order,
            # within 5e-7, so swap-variant training no longer retraces runs made before this form.) The CPU flash kernel also runs the longer
            # query sequence faster: paper sizes (B 256, H 8, L 106), forward + backward, 105.5 -> 76.4 ms.
            # Queries, keys and values padded with zero columns to a multiple of ATTENTION_WIDTH_MULTIPLE: the
            # zeros add nothing to q k^T and give zero output columns, which are cut off; the CPU flash kernel runs
            # a head width of 16 about twice as fast as one of 7 (forward + backward, B 256, 212 queries, 106 keys).
            pad = -(W + 1) % ATTENTION_WIDTH_MULTIPLE
            key = F.pad(x, (0, pad))[:, None]  # (B, 1, L, P), keys and values; P = W + 1 + pad
            z = F.scaled_dot_product_attention(F.pad(query.reshape(B, 1, H * L, W + 1), (0, pad)), key, key,
                                               attn_mask=key_valid[:, None, None, :],
                                               scale=Dh ** -0.5)  # (B, 1, H L, P)
            z = z[..., :W + 1].reshape(B, H, L, W + 1)  # (B, H, L, W + 1)
            return torch.einsum("bhlk,hkw->blw", z, n) + self.proj.bias  # (B, L, W)

    def forward(self, x: torch.Tensor, frame_valid: torch.Tensor, feature_valid: torch.Tensor) -> torch.Tensor:
        # x: (B, T, F); frame_valid: (B, T) bool; feature_valid: (B, F) bool
        if self.axis == "time":
            seq, key_valid = x, frame_valid  # (B, T, F): T tokens of width F
        else:
            seq, key_valid = x.transpose(1, 2), feature_valid  # (B, F, T): F tokens of width T
        seq = seq + self.drop(self.attention(self.norm1(seq), key_valid))  # (B, L, W)
        seq = seq + self.drop(self.ffn(self.norm2(seq)))  # (B, L, W)
        return seq if self.axis == "time" else seq.transpose(1, 2)  # (B, T, F)


class Head(nn.Module):
    """Two-layer MLP head: (B, neck_dim) -> (B, out_dim)."""

    def __init__(self, in_dim: int, hidden: int, out_dim: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(in_dim, hidden), nn.GELU(), nn.Linear(hidden, out_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, in_dim)
        return self.net(x)  # (B, out_dim)


class Planner(nn.Module):
    """All five planner variants; see the module docstring for the architecture and the I/O shapes."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        T, Fo = cfg.n_frames, cfg.n_features
        self.image_encoder = make_image_encoder(cfg.image_encoder, cfg.n_frames, cfg.cnn_channels, cfg.cnn_stem)
        image_dim = self.image_encoder.out_dim
        if cfg.variant == "mlp":
            trunk_in = T * Fo + T + T * cfg.n_vehicles + image_dim  # masked objects, frame mask, object mask, image
            self.trunk = nn.Sequential(
                nn.Linear(trunk_in, cfg.mlp_hidden), nn.GELU(), nn.Dropout(cfg.dropout),
                nn.Linear(cfg.mlp_hidden, cfg.mlp_hidden), nn.GELU(), nn.Dropout(cfg.dropout),
                nn.Linear(cfg.mlp_hidden, cfg.neck_dim), nn.GELU(),
            )
        else:
            self.missing = nn.Parameter(torch.zeros(Fo))  # (F,) value of cells that hold no value
            self.position = nn.Parameter(0.02 * torch.randn(T, Fo))  # (T, F) time (rows) + feature (cols) PE
            self.blocks = nn.ModuleList(SwapBlock(cfg, axis) for axis in cfg.block_axes)
            self.final_norm = nn.LayerNorm(Fo)
            self.neck = nn.Sequential(nn.Linear(T * Fo + image_dim, cfg.neck_dim), nn.GELU(), nn.Dropout(cfg.dropout))
        self.lane_change_head = Head(cfg.neck_dim, cfg.head_hidden, cfg.n_future * cfg.n_classes)
        self.speed_head = Head(cfg.neck_dim, cfg.head_hidden, cfg.n_future)
        self.bezier_head = Head(cfg.neck_dim, cfg.head_hidden, cfg.n_control_points * 2)
        self.car_network_head = Head(cfg.neck_dim, cfg.head_hidden, cfg.n_nodes * cfg.n_nodes)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def aux_head_parameters(self) -> list[nn.Parameter]:
        """Parameters used only by the auxiliary outputs (Bezier, car network)."""
        return list(self.bezier_head.parameters()) + list(self.car_network_head.parameters())

    def check_inputs(self, objects, frame_mask, object_mask, images) -> None:
        cfg = self.cfg
        B = objects.shape[0]
        expected = {
            "objects": (objects, (B, cfg.n_frames, cfg.n_features)),
            "frame_mask": (frame_mask, (B, cfg.n_frames)),
            "object_mask": (object_mask, (B, cfg.n_frames, cfg.n_vehicles)),
            "images": (images, (B, cfg.n_frames, cfg.image_height, cfg.image_width)),
        }
        for name, (tensor, shape) in expected.items():
            if tuple(tensor.shape) != shape:
                raise ValueError(f"{name} has shape {tuple(tensor.shape)}, expected {shape}")

    def token_validity(self, frame_mask: torch.Tensor, object_mask: torch.Tensor) -> torch.Tensor:
        """(B, T) and (B, T, 20) bool -> (B, T, F) bool: which object cells hold real values."""
        cfg = self.cfg
        B, T = frame_mask.shape
        ego_valid = frame_mask[:, :, None].expand(B, T, cfg.n_ego_features)  # (B, T, 6)
        vehicle_valid = (object_mask & frame_mask[:, :, None])[:, :, :, None]  # (B, T, 20, 1)
        vehicle_valid = vehicle_valid.expand(B, T, cfg.n_vehicles, cfg.n_vehicle_features)  # (B, T, 20, 5)
        return torch.cat([ego_valid, vehicle_valid.reshape(B, T, -1)], dim=2)  # (B, T, F)

    def embed(self, objects, frame_mask, object_mask):
        """Inputs -> (x (B, T, F) with the positional table added, frame_valid (B, T), feature_valid (B, F))."""
        cfg = self.cfg
        frame_valid = frame_mask.bool()  # (B, T)
        cell_valid = self.token_validity(frame_valid, object_mask.bool())  # (B, T, F)
        x = torch.where(cell_valid, objects, self.missing)  # (B, T, F); NaN-safe: absent cells never read
        feature_valid = cell_valid.any(dim=1)  # (B, F): a feature token with a value in some frame
        feature_valid[:, : cfg.n_ego_features] = True  # ego tokens always (no row of keys is empty)
        return x + self.position, frame_valid, feature_valid  # (B, T, F)

    def torso(self, x, frame_valid, feature_valid) -> torch.Tensor:
        """(B, T, F) -> (B, T, F) through every block."""
        for block in self.blocks:
            x = block(x, frame_valid, feature_valid)  # (B, T, F)
        return x

    def encode(self, objects, frame_mask, object_mask, images) -> torch.Tensor:
        """Inputs -> (B, neck_dim) shared representation for the heads."""
        B = objects.shape[0]
        image_vector = self.image_encoder(images)  # (B, image_dim)
        if self.cfg.variant == "mlp":
            cell_valid = self.token_validity(frame_mask.bool(), object_mask.bool())  # (B, T, F)
            flat = torch.cat([
                torch.where(cell_valid, objects, torch.zeros_like(objects)).reshape(B, -1),  # (B, T*F), absent = 0
                frame_mask.float(),  # (B, T)
                object_mask.float().reshape(B, -1),  # (B, T*20)
                image_vector,  # (B, image_dim)
            ], dim=1)
            return self.trunk(flat)  # (B, neck_dim)
        x = self.torso(*self.embed(objects, frame_mask, object_mask))  # (B, T, F)
        flat = torch.cat([self.final_norm(x).reshape(B, -1), image_vector], dim=1)  # (B, T*F + image_dim)
        return self.neck(flat)  # (B, neck_dim)

    def forward(self, objects, frame_mask, object_mask, images) -> dict[str, torch.Tensor]:
        self.check_inputs(objects, frame_mask, object_mask, images)
        cfg = self.cfg
        B = objects.shape[0]
        h = self.encode(objects, frame_mask, object_mask, images)  # (B, neck_dim)
        car_network = self.car_network_head(h).view(B, cfg.n_nodes, cfg.n_nodes)  # (B, 21, 21)
        return {
            "lane_change": self.lane_change_head(h).view(B, cfg.n_future, cfg.n_classes),  # (B, 5, 4) logits
            "speed": self.speed_head(h),  # (B, 5)
            "bezier": self.bezier_head(h).view(B, cfg.n_control_points, 2),  # (B, 4, 2) C1..C4
            "car_network": 0.5 * (car_network + car_network.transpose(1, 2)),  # (B, 21, 21), symmetric
        }
