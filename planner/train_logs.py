"""What `hwysim train` writes beside its checkpoints: RUN/metrics.jsonl and RUN/training.rrd (both atomic)."""
from __future__ import annotations

import json
import math
import os
from pathlib import Path

from hwysim.atomic import temp_name

__all__ = ["write_metrics_jsonl", "write_rerun"]


def _json_safe(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_metrics_jsonl(path: Path, history: list[dict]) -> None:
    tmp = path.with_name(temp_name(path.name))
    with open(tmp, "w") as handle:
        for record in history:
            handle.write(json.dumps({k: _json_safe(v) for k, v in record.items()}, sort_keys=True) + "\n")
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)


def write_rerun(path: Path, curves: dict, history: list[dict], recording_id: str) -> bool:
    """Training curves as Rerun scalars; False (and no file) when rerun-sdk is not installed."""
    try:
        import rerun as rr  # lazy: rerun is optional (the viz extra); without it no training.rrd
    except ImportError:
        return False
    tmp = path.with_name(temp_name(path.name))
    rec = rr.RecordingStream("hwysim-train", recording_id=recording_id)
    rec.save(str(tmp))
    for name, points in curves.items():
        if points:
            steps = [int(p[0]) for p in points]
            rec.send_columns(f"train/{name}", indexes=[rr.TimeColumn("step", sequence=steps)],
                             columns=rr.Scalars.columns(scalars=[float(p[1]) for p in points]))
    full = [r for r in history if not r.get("partial")]
    if history:  # epoch means of the training loss from whole epochs; validation from every record
        keys = sorted({k for r in history for k, v in r.items()
                       if (k.startswith("train_") or k.startswith("val_")) and isinstance(v, (int, float))
                       and not isinstance(v, bool)})
        for key in keys:
            pool = full if key.startswith("train_") else history
            rows = [r for r in pool if isinstance(r.get(key), (int, float)) and math.isfinite(r[key])]
            if not rows:
                continue
            entity = ("epoch/" + key[len("train_"):]) if key.startswith("train_") else "val/" + key[len("val_"):]
            rec.send_columns(entity, indexes=[rr.TimeColumn("step", sequence=[r["step"] for r in rows]),
                                              rr.TimeColumn("epoch", sequence=[r["epoch"] for r in rows])],
                             columns=rr.Scalars.columns(scalars=[float(r[key]) for r in rows]))
    rec.flush()
    rec.disconnect()
    os.replace(tmp, path)
    return True
