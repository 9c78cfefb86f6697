"""The planner network: SwapTransformer (Shamsoshoara et al., arXiv 2401.01425) and its four baselines.

One model definition, `Planner`, covers the five variants by name (`ModelConfig.variant`):

    mlp               flattened object history + image vector -> MLP              (no attention)
    transformer       attention over time only                                    (no aux losses)
    transformer_aux   attention over time only, aux heads trained                 (aux losses)
    transformer_swap  blocks alternate attention over time / over features        (no aux losses)
    swap_aux          the paper's SwapTransformer: swap blocks + aux heads        (aux losses)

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

Attention torso (transformer variants). The object history is kept as a 4-D token tensor
(B, T, N, D): every scalar feature is its own token, embedded with a per-feature weight
(FT-Transformer style: token = x * W_f), plus a learned time positional encoding (T, D) and a learned
feature positional encoding (N, D), added BEFORE the torso. Absent vehicles' cells and frames before
the episode start use a learned per-feature "missing" embedding instead of x * W_f, and are masked out
as attention keys (time attention ignores missing frames; feature attention ignores absent vehicles).
A time block attends over the T tokens independently for every (sample, feature); a feature block attends
over the N tokens independently for every (sample, frame). Each block permutes to its sequence layout,
attends, and permutes back, so the tensor between blocks is always (B, T, N, D) and always lines up with
the positional encoding it was built with. Swap variants alternate time, feature, time, ...; the
`transformer` variants use time blocks only (the paper's naive transformer is the same network without the
swap, which makes the ablation clean).

Image tokens (design choice). The image encoder sees the 6-frame stack as 6 channels and returns one
vector per sample. A linear layer maps it to `image_tokens` extra feature tokens PER FRAME,
(B, T, n_img, D) (distinct per frame: the encoder saw all frames and can unmix them), which are appended
to the object tokens: N = 106 + n_img. They get the same time and feature positional encodings. So every
token in the torso, object or image, is indexed (b, t, n), the locality of every block is exact (a time
block mixes only (b, *, n), a feature block only (b, t, *)), and the image reaches the object tokens through
feature attention in every feature block instead of only at the end.

Inference shortcut: in eval mode the leading time blocks skip the (sample, feature) columns that are absent
in every frame, whose output is the same for every sample (Planner.leading_time_blocks).

Readout. Only the newest frame's tokens are read out, so the last block computes only them (its time
attention uses frame 0 as the one query, all frames as keys). After the torso and a final LayerNorm the
tokens of the newest frame, (B, N, D), are reshaped to (B, N * D) (a plain reshape of a tensor whose last
two axes are (token, channel): no mixing of tokens across heads) and go through a shared linear "neck" to
the four head MLPs.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from planner.resnet import IMAGE_ENCODERS, make_image_encoder

VARIANTS = ("mlp", "transformer", "transformer_aux", "transformer_swap", "swap_aux")
PRESETS = ("paper", "small")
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
    image_tokens: int = 4  # extra feature tokens per frame made from the image vector
    # attention torso
    d_model: int = 64  # D, embedding width of every token
    n_heads: int = 8
    n_blocks: int = 5
    ff_dim: int = 256  # hidden width of each block's MLP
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
        for name in ("n_frames", "n_ego_features", "n_vehicles", "n_vehicle_features", "image_height",
                     "image_width", "d_model", "n_heads", "n_blocks", "ff_dim", "neck_dim", "head_hidden",
                     "mlp_hidden", "image_tokens", "n_future", "n_classes", "n_control_points"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"ModelConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.d_model % self.n_heads != 0:
            raise ValueError(f"ModelConfig.d_model ({self.d_model}) must be divisible by n_heads ({self.n_heads})")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"ModelConfig.dropout must be in [0, 1), got {self.dropout}")

    @property
    def n_features(self) -> int:  # F = 6 + 20 * 5 = 106 scalar object features per frame
        return self.n_ego_features + self.n_vehicles * self.n_vehicle_features

    @property
    def n_tokens(self) -> int:  # N = F + image tokens, tokens per frame in the torso
        return self.n_features + self.image_tokens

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


# Preset numbers. `paper`: the paper's code (ResNet-18 image encoder, 5 encoder blocks, 8 heads, hidden 64).
# `small`: CPU-friendly (SmallCNN 16/32/64/64, 3 blocks = time/feature/time for swap, 2 heads of 16, hidden
# 32; 2 heads rather than 4 of 8 dims: CPU attention with 8-dim heads was ~35 % slower at inference).
PRESET_SETTINGS = {
    "paper": dict(image_encoder="resnet18", image_tokens=4, d_model=64, n_heads=8, n_blocks=5, ff_dim=256,
                  dropout=0.1, neck_dim=256, head_hidden=128, mlp_hidden=512),
    "small": dict(image_encoder="small_cnn", cnn_channels=(16, 32, 64, 64), image_tokens=2, d_model=32,
                  n_heads=2, n_blocks=3, ff_dim=64, dropout=0.0, neck_dim=64, head_hidden=64, mlp_hidden=128),
}


def make_config(variant: str, preset: str = "paper", **overrides) -> ModelConfig:
    """Config of a named variant and preset; keyword overrides replace single fields."""
    _check_name("variant", variant, VARIANTS)
    _check_name("preset", preset, PRESETS)
    return ModelConfig(variant=variant, **{**PRESET_SETTINGS[preset], **overrides})


class SelfAttention(nn.Module):
    """Standard multi-head self-attention over the middle axis of (S, L, D) with a key-validity mask."""

    def __init__(self, d_model: int, n_heads: int, dropout: float):
        super().__init__()
        self.n_heads = n_heads
        self.qkv = nn.Linear(d_model, 3 * d_model)
        self.proj = nn.Linear(d_model, d_model)
        self.dropout = dropout

    def forward(self, x: torch.Tensor, key_valid: torch.Tensor, n_queries: int | None = None) -> torch.Tensor:
        # x: (S, L, D) S independent sequences of L tokens; key_valid: (S, L) bool, >= 1 True per row.
        # n_queries: only the first n_queries tokens of each sequence are queries (default: all L); the
        # result is then (S, n_queries, D), equal to the first n_queries rows of the full result.
        S, L, D = x.shape
        H = self.n_heads
        Q = L if n_queries is None else n_queries
        if Q == L:
            qkv = self.qkv(x).view(S, L, 3, H, D // H)  # (S, L, 3, H, Dh)
            q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # 3 x (S, H, L, Dh): heads split per token
        else:
            w, b = self.qkv.weight, self.qkv.bias  # (3D, D), (3D,): rows [q; k; v]
            q = F.linear(x[:, :Q], w[:D], b[:D]).view(S, Q, H, D // H).transpose(1, 2)  # (S, H, Q, Dh)
            kv = F.linear(x, w[D:], b[D:]).view(S, L, 2, H, D // H)  # (S, L, 2, H, Dh)
            k, v = kv.permute(2, 0, 3, 1, 4).unbind(0)  # 2 x (S, H, L, Dh)
        mask = key_valid[:, None, None, :]  # (S, 1, 1, L), True = may attend
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask,
                                           dropout_p=self.dropout if self.training else 0.0)  # (S, H, Q, Dh)
        y = y.transpose(1, 2).reshape(S, Q, D)  # (S, Q, D): heads concatenated back per token
        return self.proj(y)  # (S, Q, D)


class AttentionBlock(nn.Module):
    """Pre-LayerNorm transformer encoder block over one axis of the token tensor (B, T, N, D).

    axis="time":    for every (b, n), attend over the T tokens (b, *, n); missing frames are masked keys.
    axis="feature": for every (b, t), attend over the N tokens (b, t, *); absent vehicles are masked keys.
    Input and output are both (B, T, N, D).
    """

    def __init__(self, cfg: ModelConfig, axis: str):
        super().__init__()
        if axis not in ("time", "feature"):
            raise ValueError(f"unknown attention axis {axis!r}; allowed: time, feature")
        self.axis = axis
        self.norm1 = nn.LayerNorm(cfg.d_model)
        self.attn = SelfAttention(cfg.d_model, cfg.n_heads, cfg.dropout)
        self.norm2 = nn.LayerNorm(cfg.d_model)
        self.mlp = nn.Sequential(nn.Linear(cfg.d_model, cfg.ff_dim), nn.GELU(), nn.Linear(cfg.ff_dim, cfg.d_model))
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, x: torch.Tensor, frame_valid: torch.Tensor, token_valid: torch.Tensor,
                newest_only: bool = False) -> torch.Tensor:
        # x: (B, T, N, D); frame_valid: (B, T) bool; token_valid: (B, T, N) bool (feature-attention keys).
        # newest_only: compute only the output of frame 0, (B, 1, N, D) (all frames still serve as time keys);
        # the readout needs nothing else, so the last block skips 5/6 of its work.
        B, T, N, D = x.shape
        if self.axis == "time":
            seq = x.permute(0, 2, 1, 3).reshape(B * N, T, D)  # (B*N, T, D)
            key_valid = frame_valid[:, None, :].expand(B, N, T).reshape(B * N, T)  # (B*N, T)
            n_queries = 1 if newest_only else T
            seq = self.time_sequences(seq, key_valid, n_queries)  # (B*N, Q, D)
            return seq.reshape(B, N, n_queries, D).permute(0, 2, 1, 3)  # (B, Q, N, D)
        if newest_only:  # feature attention is per frame: frame 0 alone gives the same result
            x, token_valid, T = x[:, :1], token_valid[:, :1], 1
        seq = x.reshape(B * T, N, D)  # (B*T, N, D)
        key_valid = token_valid.reshape(B * T, N)  # (B*T, N)
        seq = seq + self.drop(self.attn(self.norm1(seq), key_valid))  # (B*T, N, D)
        seq = seq + self.drop(self.mlp(self.norm2(seq)))  # (B*T, N, D)
        return seq.reshape(B, T, N, D)  # (B, T, N, D)

    def time_sequences(self, seq: torch.Tensor, key_valid: torch.Tensor, n_queries: int) -> torch.Tensor:
        """A time block on S independent sequences: (S, T, D) tokens, (S, T) valid keys -> (S, n_queries, D)."""
        seq_q = seq[:, :n_queries] + self.drop(self.attn(self.norm1(seq), key_valid, n_queries))  # (S, Q, D)
        return seq_q + self.drop(self.mlp(self.norm2(seq_q)))  # (S, Q, D)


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
        T, Fo, N, D = cfg.n_frames, cfg.n_features, cfg.n_tokens, cfg.d_model
        self.image_encoder = make_image_encoder(cfg.image_encoder, cfg.n_frames, cfg.cnn_channels)
        image_dim = self.image_encoder.out_dim
        if cfg.variant == "mlp":
            trunk_in = T * Fo + T + T * cfg.n_vehicles + image_dim  # masked objects, frame mask, object mask, image
            self.trunk = nn.Sequential(
                nn.Linear(trunk_in, cfg.mlp_hidden), nn.GELU(), nn.Dropout(cfg.dropout),
                nn.Linear(cfg.mlp_hidden, cfg.mlp_hidden), nn.GELU(), nn.Dropout(cfg.dropout),
                nn.Linear(cfg.mlp_hidden, cfg.neck_dim), nn.GELU(),
            )
        else:
            self.value_weight = nn.Parameter(torch.empty(Fo, D))  # (F, D) per-feature scalar embedding
            self.missing = nn.Parameter(torch.empty(Fo, D))  # (F, D) embedding of absent cells
            self.time_pe = nn.Parameter(torch.empty(T, D))  # (T, D) time positional encoding
            self.feature_pe = nn.Parameter(torch.empty(N, D))  # (N, D) feature positional encoding
            for parameter in (self.value_weight, self.missing, self.time_pe, self.feature_pe):
                nn.init.normal_(parameter, std=0.02)
            self.image_proj = nn.Linear(image_dim, T * cfg.image_tokens * D)  # image vector -> tokens per frame
            self.blocks = nn.ModuleList(AttentionBlock(cfg, axis) for axis in cfg.block_axes)
            self.final_norm = nn.LayerNorm(D)
            self.neck = nn.Sequential(nn.Linear(N * D, cfg.neck_dim), nn.GELU(), nn.Dropout(cfg.dropout))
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

    def embed(self, objects, frame_mask, object_mask, images):
        """Inputs -> (tokens (B, T, N, D), frame_valid (B, T), key_valid (B, T, N)); PE is added here."""
        cfg = self.cfg
        B, T, Fo = objects.shape
        frame_mask = frame_mask.bool()
        cell_valid = self.token_validity(frame_mask, object_mask.bool())  # (B, T, F)
        objects = torch.where(cell_valid, objects, torch.zeros_like(objects))  # (B, T, F); NaN-safe in backward
        values = objects[..., None] * self.value_weight  # (B, T, F, D)
        tokens = torch.where(cell_valid[..., None], values, self.missing)  # (B, T, F, D)
        # feature-attention keys: ego cells always (so no row is empty), vehicle cells only where present
        key_valid = cell_valid.clone()  # (B, T, F)
        key_valid[:, :, : cfg.n_ego_features] = True
        image_vector = self.image_encoder(images)  # (B, image_dim)
        image_tokens = self.image_proj(image_vector).view(B, T, cfg.image_tokens, cfg.d_model)  # (B, T, n_img, D)
        tokens = torch.cat([tokens, image_tokens], dim=2)  # (B, T, N, D), N = F + n_img
        image_valid = torch.ones(B, T, cfg.image_tokens, dtype=torch.bool, device=objects.device)  # (B, T, n_img)
        key_valid = torch.cat([key_valid, image_valid], dim=2)  # (B, T, N)
        tokens = tokens + self.time_pe[None, :, None, :] + self.feature_pe[None, None, :, :]  # (B, T, N, D)
        return tokens, frame_mask, key_valid

    def absent_column_tokens(self) -> torch.Tensor:
        """(N, T, D): the tokens of feature n at every frame when its cell is absent in all of them (as embed
        builds them: the "missing" embedding plus both positional encodings; image columns are never absent)."""
        cfg = self.cfg
        missing = torch.cat([self.missing, self.missing.new_zeros(cfg.image_tokens, cfg.d_model)])  # (N, D)
        return missing[:, None, :] + self.time_pe[None, :, :] + self.feature_pe[:, None, :]  # (N, T, D)

    def leading_time_blocks(self, x, frame_valid, key_valid) -> tuple[torch.Tensor, int]:
        """Run the torso's leading time blocks, computing only the columns that can differ between samples.

        A time block mixes only the T tokens of one (sample, feature) column. A column whose cells are absent
        in all T frames of a sample whose T frames all exist holds the same tokens in every such sample, so
        its output is that of `absent_column_tokens` through the same blocks, computed once. Most vehicle
        slots are empty on a highway (3-5 of 20 are within 100 m at 15-25 veh/km), so this skips ~70 % of
        the first block. Inference only (with dropout the columns would differ). Returns (the tokens after
        those blocks, (B, T, N, D), or (B, 1, N, D) if they include the last block; how many blocks ran).
        """
        B, T, N, D = x.shape
        n_lead = 0
        while n_lead < len(self.blocks) and self.blocks[n_lead].axis == "time":
            n_lead += 1
        last = len(self.blocks) - 1
        live = key_valid.any(dim=1) | ~frame_valid.all(dim=1, keepdim=True)  # (B, N) columns to compute
        seq = x.transpose(1, 2)[live]  # (M, T, D) the live columns
        seq_keys = frame_valid[:, None, :].expand(B, N, T)[live]  # (M, T)
        absent = self.absent_column_tokens()  # (N, T, D)
        absent_keys = frame_valid.new_ones(N, T)  # (N, T)
        for index in range(n_lead):
            n_queries = 1 if index == last else T
            seq = self.blocks[index].time_sequences(seq, seq_keys, n_queries)  # (M, Q, D)
            absent = self.blocks[index].time_sequences(absent, absent_keys, n_queries)  # (N, Q, D)
        out = absent[None].expand(B, N, absent.shape[1], D).clone()  # (B, N, Q, D)
        out[live] = seq
        return out.transpose(1, 2), n_lead  # (B, Q, N, D)

    def encode(self, objects, frame_mask, object_mask, images, fold_absent: bool = True) -> torch.Tensor:
        """Inputs -> (B, neck_dim) shared representation for the heads.

        fold_absent: in eval mode, compute the leading time blocks only for the columns that are not absent
        throughout (see leading_time_blocks); False runs every column (the same result, for tests).
        """
        cfg = self.cfg
        B = objects.shape[0]
        if cfg.variant == "mlp":
            cell_valid = self.token_validity(frame_mask.bool(), object_mask.bool())  # (B, T, F)
            flat = torch.cat([
                torch.where(cell_valid, objects, torch.zeros_like(objects)).reshape(B, -1),  # (B, T*F), absent = 0
                frame_mask.float(),  # (B, T)
                object_mask.float().reshape(B, -1),  # (B, T*20)
                self.image_encoder(images),  # (B, image_dim)
            ], dim=1)
            return self.trunk(flat)  # (B, neck_dim)
        x, frame_valid, key_valid = self.embed(objects, frame_mask, object_mask, images)  # (B, T, N, D)
        last = len(self.blocks) - 1
        start = 0
        if fold_absent and not self.training and self.blocks[0].axis == "time":
            x, start = self.leading_time_blocks(x, frame_valid, key_valid)  # (B, T or 1, N, D)
        for index in range(start, len(self.blocks)):
            x = self.blocks[index](x, frame_valid, key_valid, newest_only=index == last)  # last: (B, 1, N, D)
        newest = self.final_norm(x[:, 0])  # (B, N, D): frame 0 (time t), always valid, has attended to the history
        return self.neck(newest.reshape(B, -1))  # (B, N*D) -> (B, neck_dim)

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
