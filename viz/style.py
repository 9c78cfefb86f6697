"""Colours, sizes and rates of the recordings (no rerun import: plain numbers, so tests can use them too).

Colours are 0xRRGGBBAA (rerun's packed RGBA).
"""
from __future__ import annotations

from hwysim.state import BEHAVIOUR_NAMES, TA_STATE_NAMES

# --- vehicles, by behaviour (class ids of /scene/world/traffic; 3 = unknown, used by dataset replays) ---
TRAFFIC_CLASS_UNKNOWN = 3
TRAFFIC_CLASS_NAMES = (*BEHAVIOUR_NAMES, "unknown")  # class id = behaviour code (0 slow, 1 normal, 2 fast)
TRAFFIC_COLORS = (
    0x4A90D9FF,  # slow: blue
    0x9AA5B1FF,  # normal: grey
    0xF08A24FF,  # fast: orange
    0xB8B8B8FF,  # unknown (dataset replay: the object list has no behaviour)
)
EGO_COLOR = 0xE8338CFF  # magenta body
EGO_OUTLINE_COLOR = 0xFFFFFFFF  # white outline, so the ego stands out
FUTURE_COLOR = 0xFFE11AFF  # predicted future points: yellow
COMMAND_COLOR = 0x3DDC84FF  # lane-change command arrow: green
CAPSULE_MARGIN = 0.92  # drawn width / true width (a little gap between touching vehicles)
OUTLINE_RADIUS_M = 0.12  # [m]
FUTURE_POINT_RADIUS_M = 0.45  # [m]
FUTURE_LINE_RADIUS_M = 0.10  # [m]
COMMAND_ARROW_M = 3.5  # [m] arrow length
COMMAND_HOLD_STEPS = 25  # a one-step command stays visible this long (0.5 s at 50 Hz)

# --- Travel Assist states: StateConfiguration colours, one per TA_* ---
TA_COLORS = (
    0x5C6370FF,  # none: grey
    0x61AFEFFF,  # instantiated: light blue (signalling)
    0xE5C07BFF,  # ready_to_change: yellow (safety check)
    0x3DDC84FF,  # start_movement: green
    0xE06C75FF,  # interrupted: red
    0x98C379FF,  # success: light green
    0xBE5046FF,  # failed: dark red
)
assert len(TA_COLORS) == len(TA_STATE_NAMES)

# --- road ---
ROAD_SURFACE_COLOR = (52, 58, 66)  # asphalt
ROAD_EDGE_COLOR = 0xF2F2F2FF  # solid white road edges
LANE_LINE_COLOR = 0xD0D0D0FF  # dashed white lane lines
ZONE_KERB_COLORS_KMH = {  # a coloured band along both road edges shows each zone's limit [km/h] -> RGB
    30: (220, 60, 60), 40: (235, 130, 50), 50: (230, 200, 60), 60: (110, 190, 90), 70: (60, 170, 190),
    80: (90, 120, 230),
}
ZONE_KERB_RADIUS_M = 0.35  # [m]
ZONE_KERB_OFFSET_M = 0.75  # [m] outside the road edge
ZONE_MARK_COLOR = 0xFFD24DFF  # transverse line + label at each speed-zone start
ROAD_ARC_STEP_DEG = 1.5  # [deg] arcs are drawn as chords of this much turning (straights: their two ends)
LANE_DASH_M = (3.0, 9.0)  # [m] dash, gap of the lane lines
EDGE_RADIUS_M = 0.12  # [m]
LANE_LINE_RADIUS_M = 0.08  # [m]

# --- lane-ID image (hwysim.raster values) ---
LANE_IMAGE_EVERY_STEPS = 10  # 5 Hz at 50 Hz: a 100x50 image every 10 steps (5 kB each)
OFF_ROAD_COLOR = (20, 20, 20)
LANE_IMAGE_LANE_COLORS = ((70, 110, 160), (70, 150, 110), (160, 130, 70), (140, 80, 150), (80, 150, 160),
                          (150, 90, 90))
LANE_IMAGE_EGO_COLOR = (232, 51, 140)
LANE_IMAGE_VEHICLE_COLOR = (250, 250, 250)

# --- view ---
FOLLOW_VIEW_X_M = (-20.0, 20.0)  # [m] left/right of the ego in the followed view (screen x = -ego-frame y)
FOLLOW_VIEW_Y_M = (-50.0, 18.0)  # [m] screen y = -forward: 50 m ahead, 18 m behind
