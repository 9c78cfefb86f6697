"""A clockwise test loop for the geometry and raster tests: right turns (negative curvature, total turning
-360 deg), a symmetric bump (+30, -60, +30 deg) on the return straight, two speed zones and a start pose away
from the origin. The built-in tracks turn left; this one checks that nothing assumes the direction of a turn.
"""
from functools import lru_cache

from hwysim.track import Track, track_from_dict

CLOCKWISE = {
    "name": "clockwise",
    "lanes": 2,
    "lane_width_m": 3.5,
    "start_x_m": 10.0,
    "start_y_m": -20.0,
    "start_heading_deg": 30.0,
    "segment": [
        {"kind": "straight", "length_m": 800.0},
        {"kind": "arc", "radius_m": 100.0, "angle_deg": -180.0},
        {"kind": "straight", "length_m": 100.0},
        {"kind": "arc", "radius_m": 200.0, "angle_deg": 30.0},
        {"kind": "arc", "radius_m": 200.0, "angle_deg": -60.0},
        {"kind": "arc", "radius_m": 200.0, "angle_deg": 30.0},
        {"kind": "straight", "length_m": 300.0},
        {"kind": "arc", "radius_m": 100.0, "angle_deg": -180.0},
    ],
    "zone": [{"start_m": 0.0, "limit_kmh": 50}, {"start_m": 500.0, "limit_kmh": 80}],
}


@lru_cache(maxsize=1)
def clockwise_track() -> Track:
    return track_from_dict(CLOCKWISE, "clockwise (test)")
