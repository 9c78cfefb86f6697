"""Training loss of the planner (paper eq. CE_LC, MSE_V, L_BZ, MSE_CN, total loss).

    total = CE(lane change) + MSE(speed) [+ L_BZ + masked MSE(car network), aux variants only]

The speed term is the MSE (the paper's) or, with speed_expectile != 0.5, an asymmetric squared error (speed_loss).

Targets (dict of tensors, B samples):
    lane_change       (B, 5) int64   class per future step: 0 keep, 1 left, 2 right, 3 transition
    speed             (B, 5) float   future speeds, same normalisation as the model's speed output
    future_points     (B, 5, 2) float ego positions at +0.5 ... +2.5 s in the ego frame at t
    car_network       (B, 21, 21) float  pairwise distances (ego + 20 vehicles)
    car_network_mask  (B, 21, 21) bool   True where both vehicles exist
The last three are only read for aux variants (`uses_aux`).

Bezier term. The quartic curve B(t) has C0 = (0, 0) (the ego now, t = 0) and the predicted C1..C4. The 5 future
points at +0.5, +1.0, ..., +2.5 s are compared with B(t_i) at t_i = i / 5, i = 1..5 (uniform in time, the last
point at t = 1). Each point is weighted by w_i = exp(1 / (K - i)) - 1 with i = 0..4 indexing the points and
K = 5 (the number of points): w = (e^0.2 - 1, e^0.25 - 1, e^(1/3) - 1, e^0.5 - 1, e - 1)
  ~= (0.221, 0.284, 0.396, 0.649, 1.718), finite and increasing, so farther points weigh more. The weights are
not normalised. L_BZ = mean over samples, points and both coordinates of w_i * (B(t_i) - p_i)^2, in METRES
(square metres), as the paper's: the loader's per-axis scaled points and the predicted control points are
multiplied back by the normaliser's points_scale (sx, sy) [m] first (a Bezier curve commutes with a per-axis
scaling). Without that, 1 m of lateral error would cost (sx / sy)^2 ~ 330 times 1 m of longitudinal error.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from planner.model import uses_aux

__all__ = [
    "uses_aux", "bezier_times", "bezier_weights", "bezier_points", "lane_change_loss", "speed_loss",
    "bezier_loss", "car_network_loss", "car_network_mask", "inverse_frequency_weights", "CLASS_WEIGHTINGS", "class_weights_for", "planner_loss",
]

BEZIER_K = 5  # K in w_i = exp(1 / (K - i)) - 1, i = 0..n-1: K = n = 5 points (bezier_weights' default)


def bezier_times(n: int = 5) -> torch.Tensor:
    """Curve parameters of the n future points: t_i = i / n for i = 1..n, shape (n,)."""
    return torch.arange(1, n + 1, dtype=torch.float32) / n


def bezier_weights(n: int = 5, K: float | None = None) -> torch.Tensor:
    """Per-point weights w_i = exp(1 / (K - i)) - 1, i = 0..n-1, shape (n,); K defaults to n.

    K must exceed n - 1 so that every weight is finite and positive; they then increase with i.
    """
    K = float(n if K is None else K)
    if K <= n - 1:
        raise ValueError(f"bezier_weights needs K > n - 1 = {n - 1} for finite weights, got K={K}")
    i = torch.arange(n, dtype=torch.float64)
    return (torch.exp(1.0 / (K - i)) - 1.0).float()


def bezier_points(control: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Evaluate the Bezier curve with C0 = origin and control = C1..Cd at parameters t (Bernstein form).

    control: (B, d, 2) control points C1..Cd (d = 4: quartic); t: (n,) in [0, 1]. Returns (B, n, 2).
    B(t) = sum_k comb(d, k) (1 - t)^(d - k) t^k C_k, k = 0..d.
    """
    B, d, _ = control.shape
    t = t.to(dtype=control.dtype, device=control.device)
    points = torch.cat([control.new_zeros(B, 1, 2), control], dim=1)  # (B, d+1, 2): C0..Cd
    k = torch.arange(d + 1, dtype=control.dtype, device=control.device)  # (d+1,)
    binom = torch.tensor([math.comb(d, j) for j in range(d + 1)], dtype=control.dtype, device=control.device)
    basis = binom * t[:, None] ** k * (1 - t[:, None]) ** (d - k)  # (n, d+1) Bernstein polynomials
    return torch.einsum("nk,bkc->bnc", basis, points)  # (B, n, 2)


def lane_change_loss(logits: torch.Tensor, labels: torch.Tensor, class_weights: torch.Tensor | None = None) -> torch.Tensor:
    """Cross-entropy over all future steps: logits (B, S, C), labels (B, S) int64 -> scalar.

    Mean over B*S terms; with class_weights (C,), the weighted mean sum(w_y * ce) / sum(w_y) (PyTorch's).
    """
    C = logits.shape[-1]
    weight = None if class_weights is None else class_weights.to(logits)
    return F.cross_entropy(logits.reshape(-1, C), labels.reshape(-1).long(), weight=weight)


def speed_loss(predicted: torch.Tensor, target: torch.Tensor, expectile: float = 0.5) -> torch.Tensor:
    """Asymmetric squared error over samples and future steps: (B, S), (B, S) -> scalar.

    Each squared error is weighted 2 (1 - expectile) where the prediction lies above the target and 2 expectile
    where it lies below (expectile regression, Newey & Powell 1987): the model then learns the conditional
    `expectile` of the target instead of its mean. expectile = 0.5 (the default) is the MSE exactly, the
    paper's; below 0.5, a set speed that is too high costs more than one too low by (1 - expectile) /
    expectile, so where the inputs leave it unsure whether a cap holds the model errs towards the lower speed.
    """
    target = target.to(predicted)
    if expectile == 0.5:
        return F.mse_loss(predicted, target)
    error = predicted - target  # (B, S)
    weight = torch.where(error > 0, 2.0 * (1.0 - expectile), 2.0 * expectile)
    return (weight * error * error).mean()


def bezier_loss(control: torch.Tensor, future_points: torch.Tensor, weights: torch.Tensor | None = None,
                points_scale=None) -> torch.Tensor:
    """L_BZ: control (B, 4, 2), future_points (B, n, 2) -> scalar (see module docstring).

    points_scale: (2,) metres per unit of both inputs (the normaliser's points_scale); None: already metres.
    """
    n = future_points.shape[1]
    weights = bezier_weights(n) if weights is None else weights  # K = n = 5
    if points_scale is not None:
        scale = torch.as_tensor(points_scale, dtype=control.dtype, device=control.device)  # (2,) [m / unit]
        control, future_points = control * scale, future_points.to(control) * scale  # [m]
    curve = bezier_points(control, bezier_times(n))  # (B, n, 2)
    squared = (curve - future_points.to(curve)) ** 2  # (B, n, 2)
    return (squared * weights.to(curve)[None, :, None]).mean()


def car_network_loss(predicted: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Masked MSE: mean of (pred - target)^2 over entries with mask True; 0 when none is True.

    predicted, target, mask: (B, 21, 21). Masked-out target entries are never read (they may be NaN).
    """
    mask = mask.bool()
    diff = torch.where(mask, predicted - target.to(predicted), torch.zeros_like(predicted))  # (B, 21, 21)
    return (diff ** 2).sum() / mask.sum().clamp(min=1)


def car_network_mask(node_valid: torch.Tensor) -> torch.Tensor:
    """(B, 21) bool node validity (ego and vehicles, in the target's order) -> (B, 21, 21) pair mask."""
    node_valid = node_valid.bool()
    return node_valid[:, :, None] & node_valid[:, None, :]


def inverse_frequency_weights(counts) -> torch.Tensor:
    """Class weights n_total / (C * n_c) from per-class sample counts (C,); empty classes get weight 0."""
    counts = torch.as_tensor(counts, dtype=torch.float64)
    C = counts.numel()
    weights = torch.where(counts > 0, counts.sum() / (C * counts.clamp(min=1)), torch.zeros_like(counts))
    return weights.float()


CLASS_WEIGHTINGS = ("none", "inverse-frequency", "sqrt")  # hwysim train --class-weights


def class_weights_for(counts, weighting: str) -> torch.Tensor:
    """(C,) float32 cross-entropy class weights of a weighting choice, from per-class sample counts (C,):

        none               1 for every class: the plain mean cross-entropy, the paper's (its code's
                           unweighted nn.CrossEntropyLoss)
        inverse-frequency  n_total / (C n_c) (inverse_frequency_weights): every class weighs the same in total
        sqrt               sqrt(n_total / (C n_c)): half way, on a log scale, between the two
    A class without samples gets weight 0 under inverse-frequency and sqrt (it never occurs as a target).
    """
    if weighting == "none":
        return torch.ones(torch.as_tensor(counts).numel(), dtype=torch.float32)
    if weighting == "inverse-frequency":
        return inverse_frequency_weights(counts)
    if weighting == "sqrt":
        return inverse_frequency_weights(counts).double().sqrt().float()
    raise ValueError(f"unknown class weighting {weighting!r}; allowed: {', '.join(CLASS_WEIGHTINGS)}")


def planner_loss(outputs: dict, targets: dict, variant: str, class_weights: torch.Tensor | None = None,
                 points_scale=None, bezier_weight: float = 1.0, speed_expectile: float = 0.5) -> dict:
    """Loss pieces and their sum (the paper's total: all coefficients 1).

    points_scale: (2,) [m] the normaliser's points scale, so that L_BZ is in metres (None: points in metres).
    bezier_weight: coefficient of L_BZ in the total (the pieces are reported unweighted).
    speed_expectile: the speed term's asymmetry (speed_loss; 0.5: the MSE, the paper's).

    Returns {"lane_change", "speed", "total"} and, for aux variants only, also {"bezier", "car_network"};
    for non-aux variants the aux outputs are not used at all (no gradient reaches the aux heads).
    """
    pieces = {
        "lane_change": lane_change_loss(outputs["lane_change"], targets["lane_change"], class_weights),
        "speed": speed_loss(outputs["speed"], targets["speed"], speed_expectile),
    }
    if uses_aux(variant):
        pieces["bezier"] = bezier_loss(outputs["bezier"], targets["future_points"], points_scale=points_scale)
        pieces["car_network"] = car_network_loss(outputs["car_network"], targets["car_network"],
                                                 targets["car_network_mask"])
    pieces["total"] = sum(value * (bezier_weight if key == "bezier" else 1.0) for key, value in pieces.items())
    return pieces
