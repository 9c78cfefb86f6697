"""The static top-down road of a track: surface, edges, dashed lane lines, and the speed zones (a band along
both edges coloured by the zone's limit, and a yellow line labelled "70 km/h" across the road at its start).

Pure geometry (numpy arrays in world metres) from hwysim.geometry; `road_entities` makes the static entities
under /scene/world/road.
"""
from __future__ import annotations

import numpy as np

from hwysim.geometry import frenet_to_world_batch
from viz import style


def _line(arrays, s, d: float) -> np.ndarray:
    """(n, 2) world points of the offset-d line at reference arc lengths s (n,)."""
    x, y, _ = frenet_to_world_batch(arrays, np.ascontiguousarray(s, np.float64), np.full(len(s), float(d)))
    return np.stack([x, y], axis=1)


def _samples(arrays, start: float, end: float) -> np.ndarray:
    """Arc lengths in [start, end] that draw the road exactly enough: the ends of every straight (a straight
    needs no more), and arcs cut every ROAD_ARC_STEP_DEG of turning (sagitta < 1 cm for radii >= 120 m)."""
    s0 = np.asarray(arrays.seg_s0)
    s1 = s0 + np.asarray(arrays.seg_length)
    points = [np.array([start, end])]
    for a, b, kappa in zip(s0, s1, np.asarray(arrays.seg_curvature)):
        lo, hi = max(a, start), min(b, end)
        if hi <= lo:
            continue
        if kappa == 0.0:
            points.append(np.array([lo, hi]))
        else:
            n = max(2, int(np.ceil(np.degrees(abs(kappa) * (hi - lo)) / style.ROAD_ARC_STEP_DEG)) + 1)
            points.append(np.linspace(lo, hi, n))
    return np.unique(np.concatenate(points))


def road_geometry(track) -> dict:
    """Line strips of the road (lists of (n, 2) arrays) and zone marks, in world coordinates."""
    arrays = track.arrays
    w, n_lanes, length = float(arrays.lane_width), int(arrays.n_lanes), float(arrays.ref_length)
    right, left = -0.5 * w, (n_lanes - 0.5) * w
    s_all = _samples(arrays, 0.0, length)
    surface = [_line(arrays, s_all, 0.5 * (left + right))]  # one strip: no caps inside the loop
    edges = [_line(arrays, s_all, right), _line(arrays, s_all, left)]
    zone_start = list(arrays.zone_s0) + [length]
    kerbs, kerb_rgb = [], []
    for z, zone in enumerate(track.zones):
        s_zone = _samples(arrays, zone_start[z], zone_start[z + 1])
        rgb = style.ZONE_KERB_COLORS_KMH.get(int(zone.limit_kmh), (200, 200, 200))
        for d in (right - style.ZONE_KERB_OFFSET_M, left + style.ZONE_KERB_OFFSET_M):
            kerbs.append(_line(arrays, s_zone, d))
            kerb_rgb.append(rgb)
    dash, gap = style.LANE_DASH_M
    starts = np.arange(0.0, length - dash, dash + gap)
    lane_lines = []
    for k in range(n_lanes - 1):
        d = (k + 0.5) * w
        a, b = _line(arrays, starts, d), _line(arrays, starts + dash, d)
        lane_lines.extend(np.stack([a, b], axis=1))  # one 2-point strip per dash
    marks, labels = [], []
    for z in track.zones:
        s0 = np.array([z.start_m, z.start_m])
        x, y, _ = frenet_to_world_batch(arrays, s0, np.array([right, left]))
        marks.append(np.stack([x, y], axis=1))
        labels.append(f"{z.limit_kmh} km/h")
    return {"surface": surface, "surface_half_width": 0.5 * (left - right), "edges": edges, "kerbs": kerbs,
            "kerb_rgb": kerb_rgb, "lane_lines": lane_lines, "zone_marks": marks, "zone_labels": labels}


def road_entities(track, root: str = "scene/world/road") -> list:
    """(entity, archetype) pairs of the static road, to log with static=True."""
    import rerun as rr  # lazy: rerun is optional (the viz extra)

    g = road_geometry(track)
    out = [(f"{root}/surface", rr.LineStrips2D(g["surface"], radii=g["surface_half_width"],
                                               colors=style.ROAD_SURFACE_COLOR, draw_order=0.0)),
           (f"{root}/zone_kerbs", rr.LineStrips2D(g["kerbs"], radii=style.ZONE_KERB_RADIUS_M,
                                                  colors=np.array(g["kerb_rgb"], np.uint8), draw_order=0.5)),
           (f"{root}/edges", rr.LineStrips2D(g["edges"], radii=style.EDGE_RADIUS_M, colors=style.ROAD_EDGE_COLOR,
                                             draw_order=1.0))]
    if g["lane_lines"]:
        out.append((f"{root}/lane_lines", rr.LineStrips2D(g["lane_lines"], radii=style.LANE_LINE_RADIUS_M,
                                                          colors=style.LANE_LINE_COLOR, draw_order=1.0)))
    out.append((f"{root}/zones", rr.LineStrips2D(g["zone_marks"], radii=0.25, colors=style.ZONE_MARK_COLOR,
                                                 labels=g["zone_labels"], show_labels=True, draw_order=2.0)))
    return out
