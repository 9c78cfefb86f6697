"""Tracks: closed one-way multi-lane loops built from straights and circular arcs.

(One file: the TOML format below and its validation are one contract, kept beside the Track they build.)

Conventions (SI units inside; km/h only in TOML, as ``limit_kmh``):
    * The reference line is the centre of lane 0. Lane 0 is the RIGHTMOST lane, lane n_lanes-1 the
      leftmost (right-hand traffic). Lane k's centre is at lateral offset d = k * lane_width [m]; d is
      positive to the LEFT of the driving direction; lane k spans d in [k*w - w/2, k*w + w/2].
    * s [m] is the arc length along the reference line, in [0, ref_length). Signed curvature kappa [1/m]
      is positive for a left turn. A point at offset d moves ds_lane = (1 - kappa*d) ds_ref, so lane k is
      sum(length * (1 - kappa * k*w)) long: on a left-turning loop the left (inner) lanes are shorter.
    * World frame: x east, y north [m]; heading [rad] counter-clockwise from +x.

TOML format (one file per track; every key below is required unless marked optional):

    name = "train"                # non-empty string
    lanes = 3                     # integer 1..6
    lane_width_m = 3.75           # 2.5..5.0 [m]
    start_x_m = 0.0               # optional, world x of s = 0 [m] (default 0)
    start_y_m = 0.0               # optional, world y of s = 0 [m] (default 0)
    start_heading_deg = 0.0       # optional, heading at s = 0 [deg, CCW from east] (default 0)

    [[segment]]                   # segments in driving order, at least one
    kind = "straight"
    length_m = 900.0              # > 0 [m]

    [[segment]]
    kind = "arc"
    radius_m = 250.0              # > 0 [m] on the reference line, and > 2 * the farthest lane edge on
                                  # the inner side, so that 1 - kappa*d > 0.5 on every lane edge
    angle_deg = 90.0              # non-zero, |angle| <= 360; + = left turn, - = right turn

    [[zone]]                      # speed-limit zones, at least one, in increasing start_m
    start_m = 0.0                 # on the reference line (lane 0 centre) [m]; first zone at 0,
                                  # strictly increasing, < reference lap length
    limit_kmh = 80                # one of 30, 40, 50, 60, 70, 80 [km/h]

The loop must close: total turning of +/-360 deg (within 1e-6 rad), the end point within 0.05 m of the
start point and the end heading equal to the start heading (mod 360 deg). The reference lap is at most
MAX_LAP_LENGTH_M = 100 km long (it sizes the simulator's per-metre lookup and its vehicle slots).
Angles are degrees in TOML, radians inside. Built-in tracks live in ``hwysim/tracks/<name>.toml``.
"""

from __future__ import annotations

import math
import tomllib
import typing
from dataclasses import dataclass
from functools import cached_property
from importlib import resources
from pathlib import Path

import numpy as np

from hwysim.geometry import CELL_M

SPEED_LIMITS_KMH = (30, 40, 50, 60, 70, 80)  # allowed zone limits [km/h]
KMH_TO_MPS = 1.0 / 3.6

LANES_RANGE = (1, 6)
LANE_WIDTH_RANGE_M = (2.5, 5.0)
MIN_LANE_SCALE = 0.5  # every lane edge must keep 1 - kappa*d above this
TURNING_TOL_RAD = 1e-6
CLOSURE_TOL_M = 0.05
MAX_ARC_ANGLE_DEG = 360.0
MAX_LAP_LENGTH_M = 100_000.0  # [m] longest reference lap (the built-in tracks: 3.4-3.5 km); sizes the simulator

_TOP_KEYS_REQUIRED = ("name", "lanes", "lane_width_m", "segment", "zone")
_TOP_KEYS_OPTIONAL = ("start_x_m", "start_y_m", "start_heading_deg")
_SEGMENT_KEYS = {"straight": ("kind", "length_m"), "arc": ("kind", "radius_m", "angle_deg")}
_ZONE_KEYS = ("start_m", "limit_kmh")


class TrackError(ValueError):
    """A track file or dict is invalid. The message is one line naming the source, the field, the bad value
    and what is allowed."""


class TrackArrays(typing.NamedTuple):
    """Flat arrays of a track, passed straight into the numba kernels of ``hwysim.geometry``.

    S = number of segments, Z = number of speed zones, L = number of lanes,
    C = ceil(ref_length / CELL_M) lookup cells (CELL_M = 1 m). Arrays are C-contiguous and read-only.

    seg_s0:        (S,) float64 [m]   start of each segment on the reference line; seg_s0[0] == 0
    seg_length:    (S,) float64 [m]   reference length of each segment
    seg_curvature: (S,) float64 [1/m] signed curvature, + = left turn, 0 = straight
    seg_x0:        (S,) float64 [m]   world x of the segment start (reference line)
    seg_y0:        (S,) float64 [m]   world y of the segment start
    seg_heading0:  (S,) float64 [rad] heading at the segment start, in [-pi, pi)
    cell_segment:  (C,) int32         index of the segment containing s = c * CELL_M
    zone_s0:       (Z,) float64 [m]   zone starts on the reference line, zone_s0[0] == 0, increasing
    zone_limit:    (Z,) float64 [m/s] speed limit of each zone
    cell_zone:     (C,) int32         index of the zone containing s = c * CELL_M
    lane_offset:   (L,) float64 [m]   lateral offset of each lane centre, k * lane_width (0 = rightmost)
    lane_length:   (L,) float64 [m]   lap length of each lane centre line
    ref_length:    float [m]          reference lap length (lane 0 centre)
    lane_width:    float [m]
    n_lanes:       int
    """

    seg_s0: np.ndarray
    seg_length: np.ndarray
    seg_curvature: np.ndarray
    seg_x0: np.ndarray
    seg_y0: np.ndarray
    seg_heading0: np.ndarray
    cell_segment: np.ndarray
    zone_s0: np.ndarray
    zone_limit: np.ndarray
    cell_zone: np.ndarray
    lane_offset: np.ndarray
    lane_length: np.ndarray
    ref_length: float
    lane_width: float
    n_lanes: int


@dataclass(frozen=True)
class Segment:
    """A piece of the reference line: kind "straight" (curvature 0) or "arc" (constant curvature)."""

    kind: str  # "straight" | "arc"
    length_m: float  # [m] reference length, > 0
    curvature_per_m: float  # [1/m] signed, + = left turn; 0 for straights

    @property
    def radius_m(self) -> float:
        """[m] reference radius (inf for straights)."""
        return math.inf if self.curvature_per_m == 0.0 else 1.0 / abs(self.curvature_per_m)

    @property
    def angle_rad(self) -> float:
        """[rad] signed heading change over the segment (+ = left)."""
        return self.length_m * self.curvature_per_m


@dataclass(frozen=True)
class SpeedZone:
    """The speed limit from start_m (on the reference line) up to the next zone's start."""

    start_m: float  # [m]
    limit_kmh: int  # one of SPEED_LIMITS_KMH

    @property
    def limit_mps(self) -> float:
        return self.limit_kmh * KMH_TO_MPS


def _wrap_angle(angle: float) -> float:
    """Wrap an angle [rad] into [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def _advance(x: float, y: float, heading: float, length: float, kappa: float) -> tuple[float, float, float]:
    """Pose after driving `length` [m] along a segment of curvature `kappa` [1/m] (exact chord form)."""
    phi = kappa * length
    half = 0.5 * phi
    chord = length * (math.sin(half) / half if abs(half) > 1e-9 else 1.0 - half * half / 6.0)
    return x + chord * math.cos(heading + half), y + chord * math.sin(heading + half), heading + phi


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class Track:
    """A validated closed loop. Build it with ``load_track`` / ``track_from_dict`` (which validate)."""

    name: str
    n_lanes: int
    lane_width_m: float
    segments: tuple[Segment, ...]
    zones: tuple[SpeedZone, ...]
    start_x_m: float = 0.0
    start_y_m: float = 0.0
    start_heading_rad: float = 0.0

    # ---- derived quantities -------------------------------------------------------------------
    @property
    def ref_length_m(self) -> float:
        """[m] reference lap length (lane 0 centre)."""
        return float(sum(seg.length_m for seg in self.segments))

    @property
    def lane_offsets_m(self) -> np.ndarray:
        """(L,) float64 [m] lane centre offsets k * lane_width."""
        return self.arrays.lane_offset

    @property
    def lane_lengths_m(self) -> np.ndarray:
        """(L,) float64 [m] lap length of each lane centre line."""
        return self.arrays.lane_length

    @property
    def min_radius_m(self) -> float:
        """[m] smallest reference radius of any arc (inf if none)."""
        return min((seg.radius_m for seg in self.segments), default=math.inf)

    @property
    def has_right_turns(self) -> bool:
        return any(seg.curvature_per_m < 0.0 for seg in self.segments)

    @property
    def lap_time_at_limits_s(self) -> float:
        """[s] time for one reference lap driven exactly at the limits (no acceleration phases)."""
        starts = [z.start_m for z in self.zones] + [self.ref_length_m]
        return float(sum((starts[i + 1] - starts[i]) / z.limit_mps for i, z in enumerate(self.zones)))

    @cached_property
    def arrays(self) -> TrackArrays:
        """The flat arrays for the numba kernels, built once per Track."""
        n_seg = len(self.segments)
        seg_length = np.array([seg.length_m for seg in self.segments], dtype=np.float64)  # (S,) [m]
        seg_curvature = np.array([seg.curvature_per_m for seg in self.segments], dtype=np.float64)  # (S,)
        seg_s0 = np.zeros(n_seg, dtype=np.float64)  # (S,) [m]
        seg_s0[1:] = np.cumsum(seg_length)[:-1]
        seg_x0 = np.empty(n_seg, dtype=np.float64)
        seg_y0 = np.empty(n_seg, dtype=np.float64)
        seg_heading0 = np.empty(n_seg, dtype=np.float64)
        x, y, heading = float(self.start_x_m), float(self.start_y_m), float(self.start_heading_rad)
        for i, seg in enumerate(self.segments):
            seg_x0[i], seg_y0[i], seg_heading0[i] = x, y, _wrap_angle(heading)
            x, y, heading = _advance(x, y, heading, seg.length_m, seg.curvature_per_m)
        ref_length = float(seg_length.sum())

        n_cells = max(1, int(math.ceil(ref_length / CELL_M)))
        cell_s = np.arange(n_cells, dtype=np.float64) * CELL_M  # (C,) [m]
        cell_segment = (np.searchsorted(seg_s0, cell_s, side="right") - 1).astype(np.int32)

        zone_s0 = np.array([z.start_m for z in self.zones], dtype=np.float64)  # (Z,) [m]
        zone_limit = np.array([z.limit_kmh * KMH_TO_MPS for z in self.zones], dtype=np.float64)  # (Z,)
        cell_zone = (np.searchsorted(zone_s0, cell_s, side="right") - 1).astype(np.int32)

        lane_offset = np.arange(self.n_lanes, dtype=np.float64) * float(self.lane_width_m)  # (L,) [m]
        lane_length = (seg_length[None, :] * (1.0 - seg_curvature[None, :] * lane_offset[:, None])).sum(axis=1)

        return TrackArrays(
            seg_s0=_readonly(seg_s0),
            seg_length=_readonly(seg_length),
            seg_curvature=_readonly(seg_curvature),
            seg_x0=_readonly(seg_x0),
            seg_y0=_readonly(seg_y0),
            seg_heading0=_readonly(seg_heading0),
            cell_segment=_readonly(cell_segment),
            zone_s0=_readonly(zone_s0),
            zone_limit=_readonly(zone_limit),
            cell_zone=_readonly(cell_zone),
            lane_offset=_readonly(lane_offset),
            lane_length=_readonly(lane_length.astype(np.float64)),
            ref_length=ref_length,
            lane_width=float(self.lane_width_m),
            n_lanes=int(self.n_lanes),
        )

    def end_pose(self) -> tuple[float, float, float]:
        """(x [m], y [m], unwrapped heading [rad]) after one reference lap, for closure checks."""
        x, y, heading = float(self.start_x_m), float(self.start_y_m), float(self.start_heading_rad)
        for seg in self.segments:
            x, y, heading = _advance(x, y, heading, seg.length_m, seg.curvature_per_m)
        return x, y, heading

    def speed_limit_mps(self, s):
        """Speed limit [m/s] at reference arc length s [m] (scalar or array; wrapped into the lap)."""
        s_arr = np.asarray(s, dtype=np.float64)
        length = self.ref_length_m
        wrapped = np.mod(s_arr, length)
        wrapped = np.where(wrapped >= length, wrapped - length, wrapped)
        zone_s0 = self.arrays.zone_s0
        idx = np.clip(np.searchsorted(zone_s0, wrapped, side="right") - 1, 0, len(zone_s0) - 1)
        limits = self.arrays.zone_limit[idx]
        return float(limits) if limits.ndim == 0 else limits

    def summary(self) -> str:
        """Multi-line human-readable summary."""
        lane_lengths = ", ".join(f"{k}: {length:.1f} m" for k, length in enumerate(self.lane_lengths_m))
        turns = ", ".join(
            f"{'straight' if seg.kind == 'straight' else ('left' if seg.curvature_per_m > 0 else 'right')} "
            + (f"{seg.length_m:.1f} m" if seg.kind == "straight" else
               f"R{seg.radius_m:.0f} m {math.degrees(seg.angle_rad):+.0f} deg")
            for seg in self.segments
        )
        starts = [z.start_m for z in self.zones] + [self.ref_length_m]
        zones = ", ".join(
            f"{z.start_m:.0f}-{starts[i + 1]:.0f} m: {z.limit_kmh} km/h" for i, z in enumerate(self.zones)
        )
        lines = [
            f"track {self.name!r}",
            f"  lanes: {self.n_lanes} x {self.lane_width_m:.2f} m (lane 0 = rightmost)",
            f"  reference lap: {self.ref_length_m:.1f} m",
            f"  lane lap lengths: {lane_lengths}",
            f"  min radius: {self.min_radius_m:.1f} m" + ("" if self.has_right_turns else " (left turns only)"),
            f"  segments ({len(self.segments)}): {turns}",
            f"  zones ({len(self.zones)}): {zones}",
            f"  lap time at the limits (lane 0): {self.lap_time_at_limits_s:.1f} s",
        ]
        return "\n".join(lines)


# ---- loading and validation -------------------------------------------------------------------

def _tracks_dir():
    return resources.files("hwysim") / "tracks"


def builtin_track_names() -> tuple[str, ...]:
    """Names of the built-in tracks (files hwysim/tracks/<name>.toml), sorted."""
    return tuple(sorted(p.name[: -len(".toml")] for p in _tracks_dir().iterdir() if p.name.endswith(".toml")))


def load_track(name_or_path: str) -> Track:
    """Load a built-in track by name ("train", "eval") or a track TOML file by path; validated."""
    name_or_path = str(name_or_path)
    names = builtin_track_names()
    if name_or_path in names:
        resource = _tracks_dir() / f"{name_or_path}.toml"
        return _track_from_bytes(resource.read_bytes(), f"built-in track '{name_or_path}' ({resource.name})")
    path = Path(name_or_path)
    if path.is_file():
        return _track_from_bytes(path.read_bytes(), str(path))
    raise TrackError(
        f"unknown track {name_or_path!r}: not a built-in track name (built-in: {', '.join(names)}) "
        f"and no such file"
    )


def _track_from_bytes(raw: bytes, source: str) -> Track:
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise TrackError(f"{source}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise TrackError(f"{source}: TOML syntax error: {_one_line(str(exc))}") from None
    return track_from_dict(data, source)


def _one_line(text: str) -> str:
    return " ".join(text.split())


def _fail(source: str, where: str, message: str) -> typing.NoReturn:
    raise TrackError(_one_line(f"{source}: {where}{message}"))


def _check_keys(source: str, where: str, table: dict, required: tuple, optional: tuple = ()) -> None:
    allowed = tuple(required) + tuple(optional)
    for key in table:
        if key not in allowed:
            _fail(source, where, f"unknown key {key!r}; allowed keys: {', '.join(allowed)}")
    for key in required:
        if key not in table:
            _fail(source, where, f"missing key {key!r}; required keys: {', '.join(required)}")


def _number(source: str, where: str, key: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        _fail(source, where, f"{key} = {value!r} is invalid; allowed: a finite number")
    return float(value)


def _radius_limit_m(n_lanes: int, lane_width: float, left_turn: bool) -> float:
    """Smallest allowed reference radius [m]: > 2 * the lane-edge offset on the inner side of the turn."""
    inner_edge = (n_lanes - 0.5) * lane_width if left_turn else 0.5 * lane_width  # [m] |d| of the inner edge
    return inner_edge / (1.0 - MIN_LANE_SCALE)


def track_from_dict(data: dict, source: str) -> Track:
    """Validate a parsed track table (the TOML format in this module's docstring) and build a Track.

    `source` names the origin (file name) in error messages. Raises TrackError with a one-line message.
    """
    if not isinstance(data, dict):
        _fail(source, "", f"expected a table of track keys, got {type(data).__name__}")
    _check_keys(source, "", data, _TOP_KEYS_REQUIRED, _TOP_KEYS_OPTIONAL)

    name = data["name"]
    if not isinstance(name, str) or not name.strip():
        _fail(source, "", f"name = {name!r} is invalid; allowed: a non-empty string")

    lanes = data["lanes"]
    lo, hi = LANES_RANGE
    if isinstance(lanes, bool) or not isinstance(lanes, int) or not lo <= lanes <= hi:
        _fail(source, "", f"lanes = {lanes!r} is invalid; allowed: an integer {lo}..{hi}")

    lane_width = _number(source, "", "lane_width_m", data["lane_width_m"])
    lo_w, hi_w = LANE_WIDTH_RANGE_M
    if not lo_w <= lane_width <= hi_w:
        _fail(source, "", f"lane_width_m = {lane_width!r} is invalid; allowed: {lo_w}..{hi_w} m")

    start_x = _number(source, "", "start_x_m", data.get("start_x_m", 0.0))
    start_y = _number(source, "", "start_y_m", data.get("start_y_m", 0.0))
    start_heading = math.radians(_number(source, "", "start_heading_deg", data.get("start_heading_deg", 0.0)))

    segments = _parse_segments(data["segment"], source, lanes, lane_width)
    ref_length = sum(seg.length_m for seg in segments)
    if ref_length > MAX_LAP_LENGTH_M:
        _fail(source, "", f"the reference lap is {ref_length:,.0f} m long; allowed: at most {MAX_LAP_LENGTH_M:,.0f} m "
                          f"(the documented maximum: it sizes the simulator's arrays)")
    zones = _parse_zones(data["zone"], source, ref_length)

    track = Track(
        name=name.strip(),
        n_lanes=lanes,
        lane_width_m=lane_width,
        segments=segments,
        zones=zones,
        start_x_m=start_x,
        start_y_m=start_y,
        start_heading_rad=start_heading,
    )
    _check_closure(track, source)
    return track


def _parse_segments(raw, source: str, lanes: int, lane_width: float) -> tuple[Segment, ...]:
    if not isinstance(raw, list) or not raw or not all(isinstance(t, dict) for t in raw):
        _fail(source, "", "segment must be a non-empty array of tables ([[segment]] blocks)")
    segments = []
    for index, table in enumerate(raw, start=1):
        where = f"[[segment]] #{index}: "
        kind = table.get("kind")
        if kind not in _SEGMENT_KEYS:
            _fail(source, where, f"kind = {kind!r} is invalid; allowed: 'straight', 'arc'")
        _check_keys(source, where, table, _SEGMENT_KEYS[kind])
        if kind == "straight":
            length = _number(source, where, "length_m", table["length_m"])
            if length <= 0.0:
                _fail(source, where, f"length_m = {length!r} is invalid; allowed: > 0 m")
            segments.append(Segment("straight", length, 0.0))
            continue
        radius = _number(source, where, "radius_m", table["radius_m"])
        angle_deg = _number(source, where, "angle_deg", table["angle_deg"])
        if radius <= 0.0:
            _fail(source, where, f"radius_m = {radius!r} is invalid; allowed: > 0 m")
        if angle_deg == 0.0 or abs(angle_deg) > MAX_ARC_ANGLE_DEG:
            _fail(source, where, f"angle_deg = {angle_deg!r} is invalid; allowed: non-zero, "
                                 f"-{MAX_ARC_ANGLE_DEG:.0f}..{MAX_ARC_ANGLE_DEG:.0f} (+ left, - right)")
        left = angle_deg > 0.0
        min_radius = _radius_limit_m(lanes, lane_width, left)
        if radius <= min_radius:
            _fail(source, where, f"radius_m = {radius!r} is too small for {lanes} lanes x {lane_width} m on a "
                                 f"{'left' if left else 'right'} turn; allowed: > {min_radius:.3f} m "
                                 f"(1 - kappa*d must stay > {MIN_LANE_SCALE} on every lane edge)")
        angle = math.radians(angle_deg)
        segments.append(Segment("arc", radius * abs(angle), math.copysign(1.0 / radius, angle)))
    return tuple(segments)


def _parse_zones(raw, source: str, ref_length: float) -> tuple[SpeedZone, ...]:
    if not isinstance(raw, list) or not raw or not all(isinstance(t, dict) for t in raw):
        _fail(source, "", "zone must be a non-empty array of tables ([[zone]] blocks)")
    zones = []
    allowed = ", ".join(str(v) for v in SPEED_LIMITS_KMH)
    for index, table in enumerate(raw, start=1):
        where = f"[[zone]] #{index}: "
        _check_keys(source, where, table, _ZONE_KEYS)
        start = _number(source, where, "start_m", table["start_m"])
        limit = table["limit_kmh"]
        if isinstance(limit, bool) or not isinstance(limit, (int, float)) or limit not in SPEED_LIMITS_KMH:
            _fail(source, where, f"limit_kmh = {limit!r} is invalid; allowed: one of {allowed} km/h")
        if index == 1 and start != 0.0:
            _fail(source, where, f"start_m = {start!r} is invalid; allowed: the first zone starts at 0.0 m")
        if zones and start <= zones[-1].start_m:
            _fail(source, where, f"start_m = {start!r} is invalid; allowed: > {zones[-1].start_m!r} m "
                                 f"(zone starts must be strictly increasing)")
        if start >= ref_length:
            _fail(source, where, f"start_m = {start!r} is invalid; allowed: < {ref_length:.3f} m "
                                 f"(the reference lap length)")
        zones.append(SpeedZone(start, int(limit)))
    return tuple(zones)


def _check_closure(track: Track, source: str) -> None:
    turning = sum(seg.angle_rad for seg in track.segments)  # [rad]
    if abs(abs(turning) - 2.0 * math.pi) > TURNING_TOL_RAD:
        _fail(source, "", f"loop does not close: total turning of the segments (sum of angle_deg) is "
                          f"{math.degrees(turning):.6f} deg; allowed: +360 or -360 deg (within 1e-6 rad)")
    x, y, heading = track.end_pose()
    gap = math.hypot(x - track.start_x_m, y - track.start_y_m)
    if gap > CLOSURE_TOL_M:
        _fail(source, "", f"loop does not close: the end point is {gap:.3f} m from the start point "
                          f"(dx = {x - track.start_x_m:.3f} m, dy = {y - track.start_y_m:.3f} m); "
                          f"allowed gap: <= {CLOSURE_TOL_M} m (check the segment lengths)")
    heading_gap = abs(_wrap_angle(heading - track.start_heading_rad))
    if heading_gap > TURNING_TOL_RAD:
        _fail(source, "", f"loop does not close: end heading differs from the start heading by "
                          f"{math.degrees(heading_gap):.6f} deg; allowed: 0 (mod 360)")
