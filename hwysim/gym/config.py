"""`EnvConfig`: every setting of the Gymnasium environments, one frozen dataclass, checked on construction.

    HighwayEnv(EnvConfig(observation=("ego", "objects", "lane_image"), action="discrete", decision_period_s=0.1))

Observation keys (`observation`):
    "ego"                  (12,) float32: EGO_FIELDS below
    "objects"              (20, 5) float32 object list (OBJECT_FIELDS, nearest first) and "objects_mask" (20,) int8
    "lane_image"           (100, 50) uint8 lane-ID image (hwysim.raster), the current frame
    "history"              the planner's 6-frame history at 1 s spacing, newest first: "history_ego" (6, 12),
                           "history_objects" (6, 20, 5), "history_objects_mask" (6, 20) int8 and
                           "history_valid" (6,) int8 (0 before the episode start; such frames are zeros)
    "history_lane_images"  (6, 100, 50) uint8, the lane-ID images of those frames
The history keys need 1 s to be a whole number of decision periods (0.1, 0.2, 0.5 or 1.0 s).

Actions (`action`):
    "discrete"  Discrete(5), highway-env's meta-actions LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER. The set
                speed is the local limit + an offset [m/s]; FASTER / SLOWER move the offset by `speed_step_mps`
                within [-max_below_limit_mps, +max_above_limit_mps]; the offset is 0 at reset.
    "box"       Box([-1, -1], [1, 1]): a[0] the Travel Assist command (<= -1/3 right, >= 1/3 left, else keep),
                a[1] the set speed = local limit + a[1] * box_speed_range_mps, clipped to >= 0.
A lane command is sent once, at the first 20 ms step of the decision period (keep for the others), as the
planner does; the Travel Assist ignores it while a change is in progress.

Rewards (`RewardWeights`): each weight is the non-negative size of a term whose sign is fixed (see
hwysim.gym.rewards); a negative weight is a ConfigError.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

from hwysim.errors import ConfigError
from hwysim.params import SimParams

OBSERVATION_KEYS = ("ego", "objects", "lane_image", "history", "history_lane_images")
ACTION_KINDS = ("discrete", "box")
EGO_FIELDS = ("speed_mps", "speed_limit_mps", "lane_id", "left_available", "right_available", "ta_state",
              "ta_dir", "ta_time_s", "x_m", "y_m", "heading_rad", "set_speed_mps")
OBJECT_FIELDS = ("speed_mps", "x_m", "y_m", "lane_id", "length_m")  # x forward, y left, ego frame
META_ACTIONS = ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER")
HISTORY_FRAMES = 6
HISTORY_SPACING_S = 1.0
SIM_DT_S = SimParams._field_defaults["dt"]  # [s] the simulator's step: 50 Hz, whatever the decision period


@dataclass(frozen=True)
class RewardWeights:
    """Weights of the reward terms, per decision step (hwysim.gym.rewards gives the formulas)."""

    progress: float = 0.01  # [1/m] x metres driven along the road
    speed_error: float = 0.02  # [1/(m/s * s)] x time integral of |v - limit|
    keep_right: float = 0.1  # [1/s] x seconds of keep-right violation
    right_pass: float = 0.5  # [-] x vehicles passed on the right above the congestion speed
    lane_change: float = 0.05  # [-] x lane changes started
    collision_ego_fault: float = 10.0  # [-] once, at a collision the ego caused
    collision_not_ego_fault: float = 2.0  # [-] once, at a collision another vehicle caused


@dataclass(frozen=True)
class EnvConfig:
    track: str = "train"  # built-in track name or a track TOML file
    density_min: float = 5.0  # [veh/km] each episode's density is uniform in [min, max], drawn from (seed, id)
    density_max: float = 25.0  # [veh/km]
    decision_period_s: float = 0.1  # [s] one env step; a multiple of 20 ms in [0.1, 1]
    episode_s: float = 400.0  # [s] step budget (truncation), the simulator's 20,000 steps by default
    observation: tuple = ("ego", "objects")
    action: str = "discrete"
    speed_step_mps: float = 2.0  # [m/s] FASTER / SLOWER
    max_above_limit_mps: float = 4.0  # [m/s]
    max_below_limit_mps: float = 20.0  # [m/s]
    box_speed_range_mps: float = 10.0  # [m/s]
    rewards: RewardWeights = field(default_factory=RewardWeights)
    render_scale: int = 4  # rgb_array frames are (100 * scale, 50 * scale, 3)
    rerun_dir: str = "hwysim-gym-rrd"  # render_mode="rerun": one .rrd per episode here
    rerun_max_episodes: int = 16  # episodes recorded at most (rerun)

    def __post_init__(self):
        if isinstance(self.observation, list):  # a list is accepted; stored as a tuple (the config is hashable)
            object.__setattr__(self, "observation", tuple(self.observation))
        validate_config(self)

    @property
    def decision_steps(self) -> int:
        """Simulator steps per env step."""
        return int(round(self.decision_period_s / SIM_DT_S))

    @property
    def max_steps(self) -> int:
        return int(round(self.episode_s / SIM_DT_S))

    def sim_params(self) -> SimParams:
        return SimParams(max_steps=self.max_steps)


def _number(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{name} must be a finite number, got {value!r}")
    return float(value)


def validate_config(c: EnvConfig) -> None:
    """Raise ConfigError (one line naming the setting and what is allowed) for a bad configuration."""
    keys = c.observation
    if isinstance(keys, str) or not isinstance(keys, (tuple, list)) or not keys:
        raise ConfigError(f"observation must be a non-empty tuple of keys from {OBSERVATION_KEYS}, got {keys!r}")
    for key in keys:
        if key not in OBSERVATION_KEYS:
            raise ConfigError(f"unknown observation key {key!r}; allowed: {', '.join(OBSERVATION_KEYS)}")
    if len(set(keys)) != len(keys):
        raise ConfigError(f"observation keys must not repeat, got {keys!r}")
    if c.action not in ACTION_KINDS:
        raise ConfigError(f"action must be one of {', '.join(ACTION_KINDS)}, got {c.action!r}")
    period = _number("decision_period_s", c.decision_period_s)
    steps = period / SIM_DT_S
    if abs(steps - round(steps)) > 1e-9 * max(1.0, steps):
        raise ConfigError(f"decision_period_s must be a multiple of the simulator step {SIM_DT_S:g} s, got {period:g}")
    if not 0.1 - 1e-12 <= period <= 1.0 + 1e-12:
        raise ConfigError(f"decision_period_s must lie in [0.1, 1] s, got {period:g}")
    if any(k.startswith("history") for k in keys):
        frame_steps = round(HISTORY_SPACING_S / SIM_DT_S)
        if frame_steps % int(round(steps)) != 0:
            raise ConfigError(f"history observations need 1 s to be a whole number of decision periods "
                              f"(0.1, 0.2, 0.5 or 1 s), got decision_period_s={period:g}")
    lo, hi = _number("density_min", c.density_min), _number("density_max", c.density_max)
    if not 0.0 <= lo <= hi <= 60.0:
        raise ConfigError(f"densities must satisfy 0 <= density_min <= density_max <= 60 veh/km, got {lo:g}, {hi:g}")
    if _number("episode_s", c.episode_s) < period:
        raise ConfigError(f"episode_s must be at least one decision period ({period:g} s), got {c.episode_s:g}")
    for name in ("speed_step_mps", "max_above_limit_mps", "max_below_limit_mps", "box_speed_range_mps"):
        if _number(name, getattr(c, name)) < 0.0:
            raise ConfigError(f"{name} must be >= 0 m/s, got {getattr(c, name)}")
    if not isinstance(c.rewards, RewardWeights):
        raise ConfigError(f"rewards must be a RewardWeights, got {type(c.rewards).__name__}")
    for f in fields(RewardWeights):
        value = _number(f"rewards.{f.name}", getattr(c.rewards, f.name))
        if value < 0.0:
            raise ConfigError(f"rewards.{f.name} must be >= 0 (it is the size of a term whose sign is fixed), "
                              f"got {value:g}")
    if isinstance(c.render_scale, bool) or not isinstance(c.render_scale, int) or not 1 <= c.render_scale <= 16:
        raise ConfigError(f"render_scale must be an integer in [1, 16], got {c.render_scale!r}")
    if isinstance(c.rerun_max_episodes, bool) or not isinstance(c.rerun_max_episodes, int) or c.rerun_max_episodes < 0:
        raise ConfigError(f"rerun_max_episodes must be a non-negative integer, got {c.rerun_max_episodes!r}")
    if not isinstance(c.track, str) or not c.track:
        raise ConfigError(f"track must be a track name or a TOML file path, got {c.track!r}")
