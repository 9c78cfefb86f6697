"""Offline metrics of the planner (docs/concepts/training.md), accumulated over batches and reducible across DDP ranks.

Lane change (classes 0 keep, 1 left, 2 right, 3 transition; prediction = argmax of the logits). Reported
twice: over ALL 5 future steps (keys `lc_*`) and at future step 0 only (keys `lc0_*`, the step the closed-loop
policy acts on):
    accuracy          correct / total
    macro_f1          mean F1 over the classes that occur in the targets or the predictions (a class present
                      in neither is left out; a class present in one only has F1 0)
    recall_<class>    per-class recall; None where the class has no target sample
    precision_<class> per-class precision; None where the class is never predicted
Regression, in SI units (the normaliser is inverted first):
    speed_mae         mean |v_pred - v| [m/s] over the 5 future speeds; speed0_mae at step 0 only
    ade / fde         the predicted Bezier curve (C0 = origin, C1..C4 predicted) evaluated at the 5 future
                      times t_i = i / 5 vs future_xy [m]: mean Euclidean distance over the 5 points (ADE) and
                      at the last point, +2.5 s (FDE)
    car_network_mae   mean |d_pred - d| [m] over the masked (both nodes exist) entries of the 21 x 21 matrix
Also the mean validation loss pieces (`loss_*`, with the training class weights) when given, and with
`events=(dataset, rows)` the lane-change event metrics of planner/event_metrics.py (`event_*`) once the rows
seen are exactly `rows` (None otherwise: a subset cuts the runs of predictions into pieces).
"""
from __future__ import annotations

import math

import torch
import torch.distributed as dist

from planner.losses import bezier_points, bezier_times

CLASS_NAMES = ("keep", "left", "right", "transition")


class MetricAccumulator:
    """Sums over batches in one float64 vector (so DDP ranks can all_reduce it), then `compute()`."""

    def __init__(self, normaliser, n_classes: int = 4, loss_keys=("lane_change", "speed", "bezier", "car_network",
                                                                    "total"), events=None):
        self.normaliser = normaliser
        self.C = n_classes
        self.loss_keys = tuple(loss_keys)
        # layout: confusion all steps (C*C), confusion step 0 (C*C), then the scalar sums below, then losses
        self.scalars = ("speed_abs", "speed_n", "speed0_abs", "speed0_n", "ade_sum", "fde_sum", "points_n",
                        "cn_abs", "cn_n", "loss_n")
        self.loss_seen: set[str] = set()
        self.events = events  # (hwysim Dataset, (n,) rows) or None
        self.event_rows: list = []  # (B,) rows and (B,) step-0 predicted classes of every update
        self.event_classes: list = []
        self.state = torch.zeros(2 * n_classes * n_classes + len(self.scalars) + len(self.loss_keys),
                                 dtype=torch.float64)

    def _slot(self, name: str) -> int:
        return 2 * self.C * self.C + self.scalars.index(name)

    @torch.no_grad()
    def update(self, outputs: dict, targets: dict, losses: dict | None = None, rows=None) -> None:
        """outputs: the model's dict; targets: the loader's batch (normalised targets, on any device); rows: the
        batch's dataset rows (B,) (for the event metrics)."""
        C, norm = self.C, self.normaliser
        add = torch.zeros_like(self.state)
        pred = outputs["lane_change"].argmax(-1).cpu()  # (B, 5)
        true = targets["lane_change"].cpu().long()  # (B, 5)
        conf = torch.bincount((true * C + pred).reshape(-1), minlength=C * C)[: C * C].double()
        conf0 = torch.bincount(true[:, 0] * C + pred[:, 0], minlength=C * C)[: C * C].double()
        if self.events is not None and rows is not None:
            self.event_rows.append(torch.as_tensor(rows).cpu().numpy())
            self.event_classes.append(pred[:, 0].numpy())
        add[: C * C] = conf
        add[C * C: 2 * C * C] = conf0
        speed_err = (norm.speed_to_ms(outputs["speed"].double()) - norm.speed_to_ms(targets["speed"].double())).abs()
        add[self._slot("speed_abs")] = speed_err.sum().cpu()
        add[self._slot("speed_n")] = speed_err.numel()
        add[self._slot("speed0_abs")] = speed_err[:, 0].sum().cpu()
        add[self._slot("speed0_n")] = speed_err.shape[0]
        control = norm.points_to_m(outputs["bezier"].double())  # (B, 4, 2) [m]
        points = norm.points_to_m(targets["future_points"].double())  # (B, 5, 2) [m]
        curve = bezier_points(control, bezier_times(points.shape[1]))  # (B, 5, 2) [m]
        dist = torch.linalg.vector_norm(curve - points, dim=-1)  # (B, 5)
        add[self._slot("ade_sum")] = dist.mean(dim=1).sum().cpu()
        add[self._slot("fde_sum")] = dist[:, -1].sum().cpu()
        add[self._slot("points_n")] = dist.shape[0]
        mask = targets["car_network_mask"].bool()
        cn_err = (norm.car_network_to_m(outputs["car_network"].double())
                  - norm.car_network_to_m(targets["car_network"].double())).abs()
        add[self._slot("cn_abs")] = torch.where(mask, cn_err, torch.zeros_like(cn_err)).sum().cpu()
        add[self._slot("cn_n")] = mask.sum().cpu()
        if losses is not None:
            n = true.shape[0]
            add[self._slot("loss_n")] = n
            base = 2 * C * C + len(self.scalars)
            for k, key in enumerate(self.loss_keys):
                if key in losses:
                    add[base + k] = float(losses[key]) * n
                    self.loss_seen.add(key)
        self.state += add

    def all_reduce(self) -> None:
        """Sum the state over the DDP ranks (no-op without an initialised process group)."""
        if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
            state = self.state.cuda() if dist.get_backend() == "nccl" else self.state.clone()
            dist.all_reduce(state)
            self.state = state.cpu().double()

    def compute(self) -> dict:
        C = self.C
        s = self.state
        out = {}
        for prefix, conf in (("lc", s[: C * C]), ("lc0", s[C * C: 2 * C * C])):
            out.update(classification_metrics(conf.view(C, C), prefix))

        def ratio(a, b):
            denominator = float(s[self._slot(b)])
            return float(s[self._slot(a)]) / denominator if denominator > 0 else None

        out["speed_mae"] = ratio("speed_abs", "speed_n")
        out["speed0_mae"] = ratio("speed0_abs", "speed0_n")
        out["ade"] = ratio("ade_sum", "points_n")
        out["fde"] = ratio("fde_sum", "points_n")
        out["car_network_mae"] = ratio("cn_abs", "cn_n")
        n = float(s[self._slot("loss_n")])
        if n > 0:
            base = 2 * C * C + len(self.scalars)
            for k, key in enumerate(self.loss_keys):
                if key in self.loss_seen:
                    out[f"loss_{key}"] = float(s[base + k]) / n
        out["samples"] = int(float(s[self._slot("points_n")]))
        if self.events is not None:
            out.update(self._event_metrics())
        return out

    def _event_metrics(self) -> dict:
        import numpy as np

        from planner.decision import LABEL_TO_COMMAND
        from planner.event_metrics import EVENT_KEYS, offline_event_metrics

        dataset, wanted = self.events
        rows = np.concatenate(self.event_rows) if self.event_rows else np.zeros(0, np.int64)
        if rows.size == 0 or not np.array_equal(np.sort(rows), np.sort(np.asarray(wanted))):
            return {key: None for key in EVENT_KEYS}
        return offline_event_metrics(dataset, rows, LABEL_TO_COMMAND[np.concatenate(self.event_classes)])


def classification_metrics(confusion: torch.Tensor, prefix: str = "lc") -> dict:
    """Accuracy, macro-F1, per-class recall and precision from a (C, C) confusion matrix (rows = truth, cols =
    prediction)."""
    confusion = confusion.double()
    total = float(confusion.sum())
    tp = confusion.diag()
    support = confusion.sum(dim=1)
    predicted = confusion.sum(dim=0)
    out = {f"{prefix}_accuracy": float(tp.sum()) / total if total > 0 else None}
    f1s = []
    for c in range(confusion.shape[0]):
        name = CLASS_NAMES[c] if c < len(CLASS_NAMES) else str(c)
        out[f"{prefix}_recall_{name}"] = float(tp[c] / support[c]) if support[c] > 0 else None
        out[f"{prefix}_precision_{name}"] = float(tp[c] / predicted[c]) if predicted[c] > 0 else None
        if support[c] > 0 or predicted[c] > 0:
            f1s.append(float(2 * tp[c] / (support[c] + predicted[c])))
    out[f"{prefix}_macro_f1"] = sum(f1s) / len(f1s) if f1s else None
    return out


SELECTION_SPEED_WEIGHT = 0.1  # per m/s: 1 m/s of step-0 speed error costs as much as 0.1 of step-0 macro-F1


def selection_score(record: dict) -> float | None:
    """Score of a validation record for picking best.pt (higher is better): step-0 lane-change macro-F1 minus
    0.1 x step-0 speed MAE [m/s] (the two outputs the closed-loop policy acts on); None without validation."""
    f1, mae = record.get("val_lc0_macro_f1"), record.get("val_speed0_mae")
    if not (is_finite_number(f1) and is_finite_number(mae)):
        return None
    return float(f1) - SELECTION_SPEED_WEIGHT * float(mae)


def is_finite_number(value) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value)
