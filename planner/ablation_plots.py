"""Training curves of every ablation run: a PNG (drawn with Pillow) and a Rerun recording.

curves.png: two panels side by side, the training loss (log10 of the total, every logged step) and the
validation score (step-0 macro-F1 - 0.1 x step-0 speed MAE [m/s]) against the optimiser step; one colour per
variant, one line per seed. With learning-curve points (planner/ablation_curves.py), below them one row of
panels per closed-loop metric (time to finish, lane changes, Travel Assist failures per episode) and one
column per density: each variant's mean over seeds against samples seen (log10 x axis), with its 95 %
bootstrap interval over seeds as a vertical bar at every budget. Pillow is optional: without it no PNG is
written (the function returns False).
curves.rrd: entities <variant>/seed<s>/train/<loss piece> and <variant>/seed<s>/val/<metric> on the `step`
timeline; without rerun-sdk no file (False).
"""
from __future__ import annotations

import math
import os
from pathlib import Path

from hwysim.atomic import temp_name
from planner.ablation_curves import CURVE_METRICS, budget_label

COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
           (227, 119, 194), (127, 127, 127)]
VAL_KEYS = ("val_score", "val_lc0_macro_f1", "val_speed0_mae", "val_loss_total")
PANEL_W, PANEL_H, MARGIN = 520, 360, 56


def _series(run: dict) -> tuple[list, list]:
    """(loss points [(step, log10 total)], score points [(step, score)]) of one run."""
    loss = [(s, math.log10(v)) for s, v in run["curves"].get("total", []) if v is not None and v > 0]
    score = [(r["step"], r["val_score"]) for r in run["history"]
             if isinstance(r.get("val_score"), (int, float)) and math.isfinite(r["val_score"])]
    return loss, score


def _panel(draw, left: int, top: int, title: str, lines: list, font) -> None:
    """Axes, ticks and the polylines [(colour, points)] in a panel whose top-left corner is (left, top)."""
    x0, y0, x1, y1 = left + MARGIN, top + 30, left + PANEL_W - 16, top + PANEL_H - 36
    draw.rectangle([x0, y0, x1, y1], outline=(0, 0, 0))
    draw.text((x0, top + 8), title, fill=(0, 0, 0), font=font)
    points = [p for _, pts in lines for p in pts]
    if not points:
        draw.text((x0 + 10, y0 + 10), "no data", fill=(0, 0, 0), font=font)
        return
    xs, ys = [p[0] for p in points], [p[1] for p in points]
    xmin, xmax = min(xs), max(xs) if max(xs) > min(xs) else min(xs) + 1
    ymin, ymax = min(ys), max(ys) if max(ys) > min(ys) else min(ys) + 1
    to_px = lambda x, y: (x0 + (x - xmin) / (xmax - xmin) * (x1 - x0),  # noqa: E731
                          y1 - (y - ymin) / (ymax - ymin) * (y1 - y0))
    for k in range(5):
        fy = ymin + k / 4 * (ymax - ymin)
        fx = xmin + k / 4 * (xmax - xmin)
        _, py = to_px(xmin, fy)
        px, _ = to_px(fx, ymin)
        draw.line([x0 - 4, py, x0, py], fill=(0, 0, 0))
        draw.text((left + 4, py - 6), f"{fy:.2f}", fill=(0, 0, 0), font=font)
        draw.line([px, y1, px, y1 + 4], fill=(0, 0, 0))
        draw.text((px - 12, y1 + 8), f"{fx:.0f}", fill=(0, 0, 0), font=font)
    draw.text(((x0 + x1) // 2 - 12, y1 + 20), "step", fill=(0, 0, 0), font=font)
    for colour, pts in lines:
        pixels = [to_px(x, y) for x, y in sorted(pts)]
        if len(pixels) == 1:
            px, py = pixels[0]
            draw.ellipse([px - 2, py - 2, px + 2, py + 2], fill=colour)
        elif pixels:
            draw.line(pixels, fill=colour, width=2)


def _curve_panel(draw, left: int, top: int, title: str, series: list, font) -> None:
    """A learning-curve panel: series [(colour, [(samples, mean, interval or None)])], log10 x axis."""
    x0, y0, x1, y1 = left + MARGIN, top + 30, left + PANEL_W - 16, top + PANEL_H - 36
    draw.rectangle([x0, y0, x1, y1], outline=(0, 0, 0))
    draw.text((x0, top + 8), title, fill=(0, 0, 0), font=font)
    points = [p for _, pts in series for p in pts if p[1] is not None]
    if not points:
        draw.text((x0 + 10, y0 + 10), "no data", fill=(0, 0, 0), font=font)
        return
    budgets = sorted({p[0] for p in points})
    xs = [math.log10(b) for b in budgets]
    ys = [p[1] for p in points] + [v for p in points if p[2] for v in p[2]]
    xmin, xmax = min(xs) - 0.05, max(xs) + 0.05
    ymin, ymax = min(ys), max(ys) if max(ys) > min(ys) else min(ys) + 1
    pad = 0.05 * (ymax - ymin)
    ymin, ymax = ymin - pad, ymax + pad
    to_px = lambda x, y: (x0 + (math.log10(x) - xmin) / (xmax - xmin) * (x1 - x0),  # noqa: E731
                          y1 - (y - ymin) / (ymax - ymin) * (y1 - y0))
    for k in range(5):
        fy = ymin + k / 4 * (ymax - ymin)
        _, py = to_px(budgets[0], fy)
        draw.line([x0 - 4, py, x0, py], fill=(0, 0, 0))
        draw.text((left + 4, py - 6), f"{fy:.2f}", fill=(0, 0, 0), font=font)
    for budget in budgets:
        px, _ = to_px(budget, ymin)
        draw.line([px, y1, px, y1 + 4], fill=(0, 0, 0))
        draw.text((px - 14, y1 + 8), budget_label(budget), fill=(0, 0, 0), font=font)
    draw.text(((x0 + x1) // 2 - 60, y1 + 20), "samples seen (log scale)", fill=(0, 0, 0), font=font)
    for colour, pts in series:
        pts = sorted(p for p in pts if p[1] is not None)
        pixels = [to_px(b, m) for b, m, _ in pts]
        for (b, _, interval), (px, py) in zip(pts, pixels):
            draw.ellipse([px - 3, py - 3, px + 3, py + 3], fill=colour)
            if interval:
                _, low = to_px(b, interval[0])
                _, high = to_px(b, interval[1])
                draw.line([px, low, px, high], fill=colour, width=1)
                draw.line([px - 4, low, px + 4, low], fill=colour)
                draw.line([px - 4, high, px + 4, high], fill=colour)
        if len(pixels) > 1:
            draw.line(pixels, fill=colour, width=2)


def write_curves_png(path: Path, runs: list[dict], curve_points: list | None = None, densities=()) -> bool:
    try:
        from PIL import Image, ImageDraw, ImageFont
    except ImportError:
        return False
    curve_points = curve_points or []
    variants = list(dict.fromkeys(r["variant"] for r in runs))
    colour = {v: COLOURS[i % len(COLOURS)] for i, v in enumerate(variants)}
    legend_h = 20 * len(variants) + 10
    curve_rows = len(CURVE_METRICS) if curve_points else 0
    width = max(2, len(densities) if curve_points else 2) * PANEL_W
    image = Image.new("RGB", (width, PANEL_H * (1 + curve_rows) + legend_h), (255, 255, 255))
    draw = ImageDraw.Draw(image)
    font = ImageFont.load_default()
    loss_lines, score_lines = [], []
    for run in runs:
        loss, score = _series(run)
        loss_lines.append((colour[run["variant"]], loss))
        score_lines.append((colour[run["variant"]], score))
    _panel(draw, 0, 0, "training loss, log10(total)", loss_lines, font)
    _panel(draw, PANEL_W, 0, "validation score: macro-F1(step 0) - 0.1 x speed MAE", score_lines, font)
    for row, (metric, label, _) in enumerate(CURVE_METRICS[:curve_rows]):
        for column, density in enumerate(densities):
            series = []
            for variant in variants:
                pts = [(p["budget"], p[metric]["mean"], p[metric].get("ci95_over_seeds")) for p in curve_points
                       if p["variant"] == variant and p["density"] == float(density)]
                series.append((colour[variant], pts))
            _curve_panel(draw, column * PANEL_W, PANEL_H * (1 + row), f"{label} @ {density:g} veh/km",
                         series, font)
    for i, variant in enumerate(variants):
        y = PANEL_H * (1 + curve_rows) + 5 + 20 * i
        draw.line([MARGIN, y + 6, MARGIN + 30, y + 6], fill=colour[variant], width=3)
        seeds = sum(1 for r in runs if r["variant"] == variant)
        draw.text((MARGIN + 38, y), f"{variant} ({seeds} seed(s))", fill=(0, 0, 0), font=font)
    tmp = path.with_name(temp_name(path.name))
    image.save(tmp, format="PNG")
    os.replace(tmp, path)
    return True


def write_curves_rrd(path: Path, runs: list[dict]) -> bool:
    try:
        import rerun as rr  # lazy: rerun is optional (the viz extra)
    except ImportError:
        return False
    tmp = path.with_name(temp_name(path.name))
    rec = rr.RecordingStream("hwysim-ablation")
    rec.save(str(tmp))
    for run in runs:
        base = f"{run['variant']}/seed{run['seed']}"
        for name, points in run["curves"].items():
            if points:
                rec.send_columns(f"{base}/train/{name}",
                                 indexes=[rr.TimeColumn("step", sequence=[int(p[0]) for p in points])],
                                 columns=rr.Scalars.columns(scalars=[float(p[1]) for p in points]))
        for key in VAL_KEYS:
            rows = [r for r in run["history"] if isinstance(r.get(key), (int, float)) and math.isfinite(r[key])]
            if rows:
                rec.send_columns(f"{base}/val/{key[len('val_'):]}",
                                 indexes=[rr.TimeColumn("step", sequence=[int(r["step"]) for r in rows])],
                                 columns=rr.Scalars.columns(scalars=[float(r[key]) for r in rows]))
    rec.flush()
    rec.disconnect()
    os.replace(tmp, path)
    return True
