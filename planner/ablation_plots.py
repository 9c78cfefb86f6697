"""Training curves of every ablation run: a PNG (drawn with Pillow) and a Rerun recording.

curves.png: two panels side by side, the training loss (log10 of the total, every logged step) and the
validation score (step-0 macro-F1 - 0.1 x step-0 speed MAE [m/s]) against the optimiser step; one colour per
variant, one line per seed. Pillow is optional: without it no PNG is written (the function returns False).
curves.rrd: entities <variant>/seed<s>/train/<loss piece> and <variant>/seed<s>/val/<metric> on the `step`
timeline; without rerun-sdk no file (False).
"""
from __future__ import annotations

import math
import os
from pathlib import Path

from hwysim.atomic import temp_name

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


def write_curves_png(path: Path, runs: list[dict]) -> bool:
    try:
        from PIL import Image, ImageDraw, ImageFont
    except ImportError:
        return False
    variants = list(dict.fromkeys(r["variant"] for r in runs))
    colour = {v: COLOURS[i % len(COLOURS)] for i, v in enumerate(variants)}
    legend_h = 20 * len(variants) + 10
    image = Image.new("RGB", (2 * PANEL_W, PANEL_H + legend_h), (255, 255, 255))
    draw = ImageDraw.Draw(image)
    font = ImageFont.load_default()
    loss_lines, score_lines = [], []
    for run in runs:
        loss, score = _series(run)
        loss_lines.append((colour[run["variant"]], loss))
        score_lines.append((colour[run["variant"]], score))
    _panel(draw, 0, 0, "training loss, log10(total)", loss_lines, font)
    _panel(draw, PANEL_W, 0, "validation score: macro-F1(step 0) - 0.1 x speed MAE", score_lines, font)
    for i, variant in enumerate(variants):
        y = PANEL_H + 5 + 20 * i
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
