"""The paper's Table 1 rows for a collected dataset (`hwysim stats`; docs/concepts/dataset.md)."""
from __future__ import annotations

import numpy as np

from hwysim.dataset.reader import Dataset
from hwysim.dataset.schema import LABEL_LEFT, LABEL_RIGHT, LABEL_TRANSITION

PAPER_TABLE1 = {  # the OSHA dataset of the paper (its Table 1; docs/concepts/dataset.md), quoted exactly
    "samples_raw": 8_970_692, "samples_processed": 8_206_442, "episodes": 900, "episodes_processed": 834,
    "samples_per_episode_raw": 10_000, "samples_per_episode_processed": 9_839,
    "lane_change_commands_raw": 5_147, "lane_change_commands_processed": 69_119,
    "lane_change_commands_raw_left": 2_648, "lane_change_commands_raw_right": 2_499,
    "lane_change_samples_processed_left": 35_859, "lane_change_samples_processed_right": 33_260,
    "transition_samples": 1_468_115, "bytes": 96e9,
}
# 69,119 / 5,147 = 13.4 labelled (left or right) step-0 samples per raw command
PAPER_LABELLED_PER_COMMAND = PAPER_TABLE1["lane_change_commands_processed"] / PAPER_TABLE1["lane_change_commands_raw"]


def dataset_stats(ds: Dataset) -> dict:
    ep = ds.episodes
    labels = ds.column("future_label")[:, 0]
    limits_kmh = sorted({int(round(v * 3.6)) for v in np.unique(ds.column("speed_limit"))})
    speed = ds.column("ego_speed")
    total_bytes = int(ds.manifest["totals"]["bytes"])
    samples = len(ds)
    commands = int(ep["raw_left_commands"].sum() + ep["raw_right_commands"].sum())
    labelled = int(((labels == LABEL_LEFT) | (labels == LABEL_RIGHT)).sum())
    return {
        "episodes": int(ep["episode"].shape[0]),
        "episodes_processed": int((ep["samples"] > 0).sum()),  # with samples left after processing
        "samples_raw": int(ep["raw_steps"].sum()),
        "samples_processed": samples,
        "samples_per_episode_raw": float(ep["raw_steps"].mean()),
        "samples_per_episode_processed": float(ep["samples"].mean()),
        "lane_change_commands_raw_left": int(ep["raw_left_commands"].sum()),
        "lane_change_commands_raw_right": int(ep["raw_right_commands"].sum()),
        "lane_change_samples_processed_left": int((labels == LABEL_LEFT).sum()),
        "lane_change_samples_processed_right": int((labels == LABEL_RIGHT).sum()),
        "labelled_step0_samples_per_command": labelled / commands if commands else 0.0,
        "augment_steps": int(ds.config.get("augment_steps", 20)),
        "label_signalling": bool(ds.config.get("label_signalling", True)),
        "transition_samples": int((labels == LABEL_TRANSITION).sum()),
        "speed_limits_kmh": limits_kmh,
        "ego_speed_min_mps": float(speed.min()),
        "ego_speed_max_mps": float(speed.max()),
        "density_min_veh_per_km": float(ep["density"].min()),
        "density_max_veh_per_km": float(ep["density"].max()),
        "collision_episodes": int((ep["done_reason"] == 1).sum()),
        "bytes": total_bytes,
        "bytes_per_sample": total_bytes / max(samples, 1),
    }


def format_table(stats: dict) -> str:
    """Markdown table: our figures beside the paper's where it has them."""
    p = PAPER_TABLE1
    rows = [
        ("Samples (raw / processed)", f"{stats['samples_raw']:,} / {stats['samples_processed']:,}",
         f"{p['samples_raw']:,} / {p['samples_processed']:,}"),
        ("Episodes (after processing)", f"{stats['episodes']:,} ({stats['episodes_processed']:,})",
         f"{p['episodes']:,} ({p['episodes_processed']:,})"),
        ("Samples per episode (raw / processed)",
         f"{stats['samples_per_episode_raw']:,.0f} / {stats['samples_per_episode_processed']:,.0f}",
         f"{p['samples_per_episode_raw']:,} / {p['samples_per_episode_processed']:,}"),
        ("Lane-change commands, raw (left / right)",
         f"{stats['lane_change_commands_raw_left']:,} / {stats['lane_change_commands_raw_right']:,}",
         f"{p['lane_change_commands_raw_left']:,} / {p['lane_change_commands_raw_right']:,}"),
        ("Lane-change samples after augmentation (left / right)",
         f"{stats['lane_change_samples_processed_left']:,} / {stats['lane_change_samples_processed_right']:,}",
         f"{p['lane_change_samples_processed_left']:,} / {p['lane_change_samples_processed_right']:,}"),
        ("Labelled step-0 samples per command",
         f"{stats['labelled_step0_samples_per_command']:.1f} (window {stats['augment_steps']} steps"
         f"{' + signalling' if stats['label_signalling'] else ''})",
         f"{p['lane_change_commands_processed']:,} / {p['lane_change_commands_raw']:,} = "
         f"{PAPER_LABELLED_PER_COMMAND:.1f}"),
        ("Transition samples", f"{stats['transition_samples']:,}", f"{p['transition_samples']:,}"),
        ("Speed-limit values (km/h)", ", ".join(str(v) for v in stats["speed_limits_kmh"]), "30-80"),
        ("Ego speed range (m/s)", f"{stats['ego_speed_min_mps']:.1f} - {stats['ego_speed_max_mps']:.1f}", ""),
        ("Density range (veh/km)",
         f"{stats['density_min_veh_per_km']:.1f} - {stats['density_max_veh_per_km']:.1f}", "5-35"),
        ("Episodes ending in a collision", f"{stats['collision_episodes']:,}", ""),
        ("Size (bytes; per sample)", f"{stats['bytes']:,}; {stats['bytes_per_sample']:,.0f}",
         f"{p['bytes']:,.0f}; {p['bytes'] / p['samples_processed']:,.0f}"),
    ]
    lines = ["| | hwysim | paper (OSHA) |", "| --- | --- | --- |"]
    lines += [f"| {name} | {ours} | {theirs} |" for name, ours, theirs in rows]
    return "\n".join(lines)
