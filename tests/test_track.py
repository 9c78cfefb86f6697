"""Track loading, validation and the built-in tracks."""

import math

import numpy as np
import pytest

from hwysim import geometry as geo
from hwysim.track import (
    SPEED_LIMITS_KMH,
    Segment,
    SpeedZone,
    Track,
    TrackArrays,
    TrackError,
    builtin_track_names,
    load_track,
    track_from_dict,
)

# A small valid track: a 200 m x (2 R) rounded rectangle with R = 100 m, 2 lanes.
VALID_TOML = """\
name = "mini"
lanes = 2
lane_width_m = 3.5

[[segment]]
kind = "straight"
length_m = 200.0

[[segment]]
kind = "arc"
radius_m = 100.0
angle_deg = 180.0

[[segment]]
kind = "straight"
length_m = 200.0

[[segment]]
kind = "arc"
radius_m = 100.0
angle_deg = 180.0

[[zone]]
start_m = 0.0
limit_kmh = 60

[[zone]]
start_m = 300.0
limit_kmh = 40
"""


def _write(tmp_path, text, name="bad.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


# ---- built-in tracks --------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def builtins():
    return {name: load_track(name) for name in ("train", "eval")}


def test_builtin_names():
    assert set(builtin_track_names()) >= {"train", "eval"}


@pytest.mark.parametrize("name", ["train", "eval"])
def test_builtin_track_basics(builtins, name):
    track = builtins[name]
    assert isinstance(track, Track)
    assert track.name == name
    assert track.n_lanes == 3 and track.lane_width_m == 3.75
    assert 3000.0 <= track.ref_length_m <= 5000.0
    assert all(z.limit_kmh in SPEED_LIMITS_KMH for z in track.zones)
    assert 150.0 <= track.lap_time_at_limits_s <= 230.0  # "about three minutes" at the limits
    # closes: the end pose equals the start pose, and the kernels are continuous across s = 0
    x, y, heading = track.end_pose()
    assert math.hypot(x - track.start_x_m, y - track.start_y_m) < 1e-6
    assert abs(math.remainder(heading - track.start_heading_rad, 2 * math.pi)) < 1e-9
    a = track.arrays
    for d in a.lane_offset:
        p_end = geo.frenet_to_world(a, a.ref_length - 1e-9, d)
        p_start = geo.frenet_to_world(a, 0.0, d)
        assert math.hypot(p_end[0] - p_start[0], p_end[1] - p_start[1]) < 1e-6
    # the radius rule holds for every lane edge
    edges = np.array([-0.5 * a.lane_width, (a.n_lanes - 0.5) * a.lane_width])
    assert np.all(1.0 - a.seg_curvature[:, None] * edges[None, :] > 0.5)


def test_train_covers_all_limits_mostly_fast(builtins):
    track = builtins["train"]
    assert {z.limit_kmh for z in track.zones} == set(SPEED_LIMITS_KMH)
    starts = [z.start_m for z in track.zones] + [track.ref_length_m]
    fast = sum(starts[i + 1] - starts[i] for i, z in enumerate(track.zones) if z.limit_kmh >= 60)
    assert fast > 0.75 * track.ref_length_m


def test_eval_differs_from_train(builtins):
    train, evaluation = builtins["train"], builtins["eval"]
    assert not train.has_right_turns
    assert evaluation.has_right_turns
    assert evaluation.min_radius_m < train.min_radius_m
    assert evaluation.segments != train.segments
    assert [z.start_m for z in evaluation.zones] != [z.start_m for z in train.zones]


def test_inner_lanes_of_left_loop_are_shorter(builtins):
    lengths = builtins["train"].lane_lengths_m
    assert lengths[0] == pytest.approx(builtins["train"].ref_length_m)
    assert np.all(np.diff(lengths) < 0)
    # a left-turning loop turns +2 pi: lane k is 2 pi * offset_k shorter
    np.testing.assert_allclose(lengths[0] - lengths, 2 * np.pi * builtins["train"].lane_offsets_m, atol=1e-9)


@pytest.mark.parametrize("name", ["train", "eval"])
def test_builtin_does_not_self_intersect(builtins, name):
    """Reference points more than 150 m apart along the loop are farther apart than two road widths."""
    a = builtins[name].arrays
    s = np.arange(0.0, a.ref_length, 2.0)
    x, y, _ = geo.frenet_to_world_batch(a, s, np.zeros_like(s))
    dist = np.hypot(x[:, None] - x[None, :], y[:, None] - y[None, :])
    along = np.abs(s[:, None] - s[None, :])
    along = np.minimum(along, a.ref_length - along)
    far_apart = along > 150.0
    road_width = a.n_lanes * a.lane_width
    assert dist[far_apart].min() > 2.0 * road_width + 5.0
    # and every lane-edge point maps back to itself (no other part of the road is nearer)
    for d in (-0.5 * a.lane_width, (a.n_lanes - 0.5) * a.lane_width):
        xe, ye, _ = geo.frenet_to_world_batch(a, s, np.full_like(s, d))
        s_back, d_back = geo.world_to_frenet_batch(a, xe, ye)
        diff = np.abs(s_back - s)
        assert np.all(np.minimum(diff, a.ref_length - diff) < 1e-6)
        np.testing.assert_allclose(d_back, d, atol=1e-6)


def test_arrays_layout_and_caching(builtins):
    track = builtins["eval"]
    a = track.arrays
    assert isinstance(a, TrackArrays)
    assert track.arrays is a  # built once
    n_seg, n_zone = len(track.segments), len(track.zones)
    for name in ("seg_s0", "seg_length", "seg_curvature", "seg_x0", "seg_y0", "seg_heading0"):
        arr = getattr(a, name)
        assert arr.dtype == np.float64 and arr.shape == (n_seg,) and not arr.flags.writeable
    assert a.zone_s0.dtype == np.float64 and a.zone_s0.shape == (n_zone,) and a.zone_s0[0] == 0.0
    assert a.zone_limit.dtype == np.float64 and np.all(np.diff(a.zone_s0) > 0)
    n_cells = math.ceil(a.ref_length / geo.CELL_M)
    assert a.cell_segment.dtype == np.int32 and a.cell_segment.shape == (n_cells,)
    assert a.cell_zone.dtype == np.int32 and a.cell_zone.shape == (n_cells,)
    assert a.lane_offset.shape == (3,) and a.lane_length.shape == (3,)
    np.testing.assert_allclose(a.lane_offset, [0.0, 3.75, 7.5])
    assert isinstance(a.ref_length, float) and isinstance(a.lane_width, float) and isinstance(a.n_lanes, int)
    assert a.seg_s0[0] == 0.0 and a.seg_s0[-1] + a.seg_length[-1] == pytest.approx(a.ref_length)


def test_speed_limit_mps_vectorised(builtins):
    track = builtins["train"]
    s = np.array([0.0, 699.9, 700.0, 2350.0, track.ref_length_m + 10.0, -1.0])
    expected = np.array([80, 80, 70, 30, 80, 70]) / 3.6
    np.testing.assert_allclose(track.speed_limit_mps(s), expected)
    assert isinstance(track.speed_limit_mps(2350.0), float)


def test_summary_mentions_the_key_numbers(builtins):
    text = builtins["eval"].summary()
    assert "eval" in text and "3 x 3.75 m" in text and "min radius: 120.0 m" in text
    assert "km/h" in text and len(text.splitlines()) >= 5


# ---- loading ----------------------------------------------------------------------------------------

def test_load_valid_file_and_dataclasses(tmp_path):
    track = load_track(str(_write(tmp_path, VALID_TOML, "mini.toml")))
    assert track.name == "mini" and track.n_lanes == 2
    assert track.segments[1] == Segment("arc", 100.0 * math.pi, 0.01)
    assert track.zones == (SpeedZone(0.0, 60), SpeedZone(300.0, 40))
    assert track.ref_length_m == pytest.approx(400.0 + 200.0 * math.pi)
    assert track.min_radius_m == 100.0


def test_unknown_name_lists_builtins():
    with pytest.raises(TrackError) as info:
        load_track("no_such_track")
    message = str(info.value)
    assert "no_such_track" in message and "train" in message and "eval" in message
    assert "\n" not in message


def test_track_error_is_value_error():
    assert issubclass(TrackError, ValueError)


BAD_CASES = {
    # name: (how to change VALID_TOML, words the message must contain)
    "syntax": (lambda t: t.replace('lanes = 2', 'lanes = = 2'), ["bad.toml", "syntax"]),
    "unknown_key": (lambda t: t.replace('lanes = 2', 'lanes = 2\ncolour = "red"'), ["colour", "unknown"]),
    "unknown_segment_key": (lambda t: t.replace('angle_deg = 180.0', 'angle_deg = 180.0\nbank_deg = 3.0', 1),
                            ["bank_deg", "segment"]),
    "missing_key": (lambda t: t.replace('lane_width_m = 3.5\n', ''), ["lane_width_m", "missing"]),
    "missing_segment_key": (lambda t: t.replace('radius_m = 100.0\n', '', 1), ["radius_m", "missing"]),
    "zero_lanes": (lambda t: t.replace('lanes = 2', 'lanes = 0'), ["lanes", "0", "1..6"]),
    "seven_lanes": (lambda t: t.replace('lanes = 2', 'lanes = 7'), ["lanes", "7"]),
    "narrow_lanes": (lambda t: t.replace('lane_width_m = 3.5', 'lane_width_m = 2.0'), ["lane_width_m", "2.5"]),
    "bad_kind": (lambda t: t.replace('kind = "arc"', 'kind = "spiral"', 1), ["kind", "spiral"]),
    "negative_length": (lambda t: t.replace('length_m = 200.0', 'length_m = -200.0', 1), ["length_m", "-200"]),
    "negative_radius": (lambda t: t.replace('radius_m = 100.0', 'radius_m = -100.0', 1), ["radius_m", "-100"]),
    "too_small_radius": (
        lambda t: t.replace('radius_m = 100.0', 'radius_m = 10.0').replace('length_m = 200.0', 'length_m = 20.0'),
        ["radius_m", "10.0", "10.500"]),  # 2 lanes x 3.5 m, left turn: > 2 * 5.25 m
    "zero_angle": (lambda t: t.replace('angle_deg = 180.0', 'angle_deg = 0.0', 1), ["angle_deg"]),
    "wrong_turning": (lambda t: t.replace('angle_deg = 180.0', 'angle_deg = 170.0', 1), ["turning", "350"]),
    "not_closed": (lambda t: t.replace('length_m = 200.0', 'length_m = 212.5', 1), ["close", "12.500 m"]),
    "limit_55": (lambda t: t.replace('limit_kmh = 40', 'limit_kmh = 55'), ["limit_kmh", "55", "30, 40"]),
    "zones_not_increasing": (lambda t: t.replace('start_m = 300.0', 'start_m = 0.0'), ["start_m", "increasing"]),
    "first_zone_not_at_zero": (lambda t: t.replace('start_m = 0.0', 'start_m = 5.0'), ["start_m", "0.0"]),
    "zone_beyond_lap": (lambda t: t.replace('start_m = 300.0', 'start_m = 5000.0'), ["start_m", "lap"]),
    "no_zones": (lambda t: t[: t.index("[[zone]]")], ["zone", "missing"]),
    "lanes_not_int": (lambda t: t.replace('lanes = 2', 'lanes = "two"'), ["lanes", "two"]),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_toml_raises_one_line_track_error(tmp_path, case):
    change, words = BAD_CASES[case]
    text = change(VALID_TOML)
    assert text != VALID_TOML
    path = _write(tmp_path, text)
    with pytest.raises(TrackError) as info:
        load_track(str(path))
    message = str(info.value)
    assert "\n" not in message, message
    assert "bad.toml" in message, message
    for word in words:
        assert word in message, (word, message)


def test_dict_errors_name_the_source():
    with pytest.raises(TrackError, match="my-dict"):
        track_from_dict({"name": "x"}, "my-dict")
    with pytest.raises(TrackError, match="lanes"):
        track_from_dict({"name": "x", "lanes": True, "lane_width_m": 3.5, "segment": [], "zone": []}, "my-dict")
