"""Write one EpisodeTrace as one .rrd file, column-wise (`send_columns`), with the default blueprint inside.

(One file: it is the recording layout below, entity by entity; each entity's writer sits beside its line.)

Recording layout (entity paths; "static" = logged once, "T/S/I" = the trace's rates, see viz.trace):

    /info                               TextDocument, static: episode, track, policy, seed, density, end
    /scene/world                        Transform3D (S): world -> ego-centred view frame (the follow mechanism)
    /scene/world/road/{surface,edges,lane_lines,zones}   LineStrips2D, static (zones labelled "80 km/h")
    /scene/world/traffic                LineStrips2D (S): one filled capsule per vehicle (length x width, along its
                                        heading), class id = behaviour (AnnotationContext: slow/normal/fast colours)
    /scene/world/ego                    LineStrips2D (S): magenta capsule + white outline; label "ego: <TA state>"
    /scene/world/ego/future             Points2D (S): 5 predicted positions, yellow (only when predictions exist)
    /scene/world/ego/future_path        LineStrips2D (S): ego -> the 5 points, yellow
    /scene/world/ego/command            Arrows2D (S): LEFT / RIGHT arrow beside the ego while a command is fresh
    /scene/world/ego/travel_assist      Arrows2D (S): blinker at the ego's nose while Travel Assist is active
    /lane_image                         SegmentationImage (I, 5 Hz) rendered by hwysim.raster; AnnotationContext
    /timeseries/speed_kmh/{ego,limit,set_speed}          Scalars (T) [km/h]
    /timeseries/travel_assist/state     Scalars (T): TA state index 0..6
    /timeseries/travel_assist/command   Scalars at the steps with a LEFT (1) / RIGHT (2) command, as points
    /travel_assist                      StateChange at every Travel Assist transition (named states)
    /events                             TextLog at the steps where events happen (lane changes, collisions, lap)

Timelines: "step" (sequence) and "time" (duration, step x dt). Events raised by the step t -> t+1 are logged at
t+1 (the first step that shows their effect).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from hwysim.atomic import temp_name
from hwysim.state import (
    BEHAVIOUR_NAMES, CMD_LEFT, CMD_NAMES, CMD_RIGHT, COLLISION_NAMES, DONE_NAMES, EV_COLLISION, EV_LAP,
    EV_LC_FAILED, EV_LC_IGNORED, EV_LC_INTERRUPTED, EV_LC_REFUSED, EV_LC_REQUESTED, EV_LC_STARTED, EV_LC_SUCCESS,
    EV_TIMEOUT, TA_STATE_NAMES,
)
from viz import columns as col
from viz import style
from viz.trace import EpisodeTrace

APPLICATION_ID = "hwysim"
MPS_TO_KMH = 3.6


def episode_file_name(episode: int) -> str:
    return f"episode-{int(episode):05d}.rrd"


def write_episode_rrd(path, track, trace: EpisodeTrace, recording_id: str | None = None,
                      blueprint=None) -> Path:
    """Write `trace` to `path` (via a temporary name in the same folder, then an atomic rename).

    recording_id: a readable prefix (default: the file's stem); a random suffix keeps two recordings of the
    same episode apart (the viewer merges recordings that share an id)."""
    import uuid

    import rerun as rr  # lazy: rerun is optional (the viz extra)

    from viz.blueprint import default_blueprint

    path = Path(path)
    tmp = path.with_name(temp_name(path.name))  # .<name>.tmp-<host>-<pid>: removed by the next run if killed
    recording_id = f"{recording_id or path.stem}-{uuid.uuid4().hex[:8]}"
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
    try:
        rec.save(tmp, default_blueprint=blueprint if blueprint is not None else default_blueprint())
        _log_static(rec, track, trace)
        _log_scene(rec, trace)
        _log_lane_images(rec, track, trace)
        _log_series(rec, trace)
        _log_events(rec, trace)
        rec.flush()
    except BaseException:
        rec.disconnect()
        tmp.unlink(missing_ok=True)
        raise
    rec.disconnect()
    os.replace(tmp, path)
    return path


# ---------------------------------------------------------------------------------------------- helpers
def _times(trace: EpisodeTrace, rows=None) -> list:
    """The "step" and "time" index columns of the given rows (all rows by default)."""
    return _step_times(trace, trace.step if rows is None else trace.step[rows])


def _step_times(trace: EpisodeTrace, steps) -> list:
    import rerun as rr  # lazy: rerun is optional (the viz extra)

    steps = np.asarray(steps, np.int64)
    dt_ns = int(round(float(trace.dt) * 1e9))  # integer nanoseconds: step x 0.02 s exactly
    return [rr.TimeColumn("step", sequence=steps),
            rr.TimeColumn("time", duration=(steps * dt_ns).astype("timedelta64[ns]"))]


def _send(rec, entity: str, times: list, columns: list) -> None:
    rec.send_columns(entity, indexes=times, columns=columns)


def _rgba(packed: int) -> tuple[int, int, int, int]:
    return (packed >> 24) & 255, (packed >> 16) & 255, (packed >> 8) & 255, packed & 255


def _rotation(heading):
    h = np.asarray(heading, np.float64)
    return np.cos(h), np.sin(h)


def _capsules(x, y, heading, length, width):
    """(M, 2, 2) float32 end points of capsules: a line of radius width/2 whose rounded ends make the length."""
    from viz.capture import capsule_points

    def flat(a):
        return np.ascontiguousarray(np.broadcast_to(a, np.shape(x)), np.float64).reshape(-1)

    out = np.empty((flat(x).shape[0], 2, 2), np.float32)
    capsule_points(flat(x), flat(y), flat(heading), flat(length), flat(width), out)
    return out


def _outline(x, y, heading, length, width):
    """(M, 5, 2) closed rectangle outline."""
    c, s = _rotation(heading)
    corners = np.array([[0.5, 0.5], [0.5, -0.5], [-0.5, -0.5], [-0.5, 0.5], [0.5, 0.5]])  # (5, 2) x fwd, y left
    fx = corners[None, :, 0] * np.asarray(length)[..., None]
    fy = corners[None, :, 1] * np.asarray(width)[..., None]
    wx = x[:, None] + c[:, None] * fx - s[:, None] * fy
    wy = y[:, None] + s[:, None] * fx + c[:, None] * fy
    return np.stack([wx, wy], -1)


# ---------------------------------------------------------------------------------------------- static
_STATIC_CACHE: dict = {}


def _static_entities(track) -> list:
    """(entity, archetype) pairs that depend only on the track, built once per track (the road alone takes
    ~15 ms to convert)."""
    key = (id(track), track.name)
    if key not in _STATIC_CACHE:
        if len(_STATIC_CACHE) > 8:
            _STATIC_CACHE.clear()
        _STATIC_CACHE[key] = (track, _build_static_entities(track))  # the track is kept so its id stays unique
    return _STATIC_CACHE[key][1]


def _build_static_entities(track) -> list:
    import rerun as rr  # lazy: rerun is optional (the viz extra)

    from viz.road import road_entities

    out = road_entities(track)
    out.append(("scene/world/traffic", rr.AnnotationContext(
        [(k, name, _rgba(color)) for k, (name, color) in enumerate(zip(style.TRAFFIC_CLASS_NAMES,
                                                                            style.TRAFFIC_COLORS))])))
    out.append(("scene/world/traffic", rr.LineStrips2D.from_fields(show_labels=False, draw_order=20.0)))
    out.append(("scene/world/ego/future", rr.Points2D.from_fields(colors=style.FUTURE_COLOR,
                                                                  radii=style.FUTURE_POINT_RADIUS_M, draw_order=40.0)))
    out.append(("scene/world/ego/future_path", rr.LineStrips2D.from_fields(
        colors=style.FUTURE_COLOR, radii=style.FUTURE_LINE_RADIUS_M, draw_order=39.0)))
    out.append(("scene/world/ego/command", rr.Arrows2D.from_fields(colors=style.COMMAND_COLOR, radii=0.35,
                                                                   draw_order=35.0, show_labels=True)))
    out.append(("scene/world/ego/travel_assist", rr.Arrows2D.from_fields(radii=0.25, draw_order=35.0)))
    n_lanes = int(track.n_lanes)
    lane_classes = [(0, "off-road", (*style.OFF_ROAD_COLOR, 255))]
    for k in range(n_lanes):
        name = f"lane {k + 1}" + (" (rightmost)" if k == 0 else " (leftmost)" if k == n_lanes - 1 else "")
        lane_classes.append((k + 1, name, (*style.LANE_IMAGE_LANE_COLORS[k % 6], 255)))
    lane_classes += [(254, "ego", (*style.LANE_IMAGE_EGO_COLOR, 255)),
                     (255, "vehicle", (*style.LANE_IMAGE_VEHICLE_COLOR, 255))]
    out.append(("lane_image", rr.AnnotationContext(lane_classes)))
    out.append(("timeseries/speed_kmh/ego", rr.SeriesLines(names="ego speed", colors=[232, 51, 140], widths=2.0)))
    out.append(("timeseries/speed_kmh/limit", rr.SeriesLines(names="speed limit", colors=[255, 210, 77],
                                                             widths=2.0)))
    out.append(("timeseries/speed_kmh/set_speed", rr.SeriesLines(names="set speed (policy)", colors=[120, 160, 220],
                                                                 widths=1.0)))
    out.append(("timeseries/travel_assist/state", rr.SeriesLines(names="Travel Assist state", colors=[97, 175, 239],
                                                                 widths=2.0)))
    out.append(("timeseries/travel_assist/command", rr.SeriesPoints(names="command (1 left, 2 right)",
                                                                    colors=[61, 220, 132], marker_sizes=4.0)))
    out.append(("travel_assist", rr.StateConfiguration(values=list(TA_STATE_NAMES), labels=list(TA_STATE_NAMES),
                                                       colors=list(style.TA_COLORS))))
    return out


def _log_static(rec, track, trace: EpisodeTrace) -> None:
    import rerun as rr  # lazy: rerun is optional (the viz extra)

    for entity, archetype in _static_entities(track):
        rec.log(entity, archetype, static=True)
    if trace.fixed_slots:  # constant per slot for the whole episode: logged once (instances join by index)
        traffic = slice(1, None)
        rec.log("scene/world/traffic", rr.LineStrips2D.from_fields(
            radii=0.5 * style.CAPSULE_MARGIN * np.asarray(trace.veh_width[traffic], np.float32),
            class_ids=np.asarray(trace.veh_class[traffic], np.uint16)), static=True)
    rec.log("scene/world/ego", rr.LineStrips2D.from_fields(
        radii=[0.5 * style.CAPSULE_MARGIN * trace.ego_width, style.OUTLINE_RADIUS_M],
        colors=[style.EGO_COLOR, style.EGO_OUTLINE_COLOR], draw_order=30.0, show_labels=True), static=True)
    rec.log("info", rr.TextDocument(_info_markdown(track, trace), media_type="text/markdown"), static=True)


def _info_markdown(track, trace: EpisodeTrace) -> str:
    meta = dict(trace.meta)
    first, last = int(trace.step[0]), int(trace.step[-1])
    end = DONE_NAMES[trace.done_reason] if 0 <= trace.done_reason < len(DONE_NAMES) else str(trace.done_reason)
    lines = [f"# hwysim episode {trace.episode}", "",
             f"- track: `{track.name}` ({track.n_lanes} lanes, lap {track.ref_length_m:.0f} m)",
             f"- steps {first}..{last} ({(last - first) * trace.dt:.1f} s), top-down scene every "
             f"{meta.pop('log_every', 1)} step(s)",
             f"- end: {end if trace.done_reason else 'not recorded (the trace stops before the episode end)'}"]
    lines += [f"- {key}: {value}" for key, value in meta.items()]
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------- scene
def _log_scene(rec, trace: EpisodeTrace) -> None:
    import rerun as rr  # lazy: rerun is optional (the viz extra)

    rows = np.asarray(trace.scene_rows, np.int64)
    n_scene = rows.shape[0]
    if n_scene == 0:
        return
    times = _times(trace, rows)
    ex, ey, eh = (np.asarray(a, np.float64)[rows] for a in (trace.ego_x, trace.ego_y, trace.ego_heading))
    c, s = _rotation(eh)
    # follow: view = F Rot(-h) (p - e), F maps the ego frame (x fwd, y left) to the view (x right, y down)
    mat = np.zeros((n_scene, 3, 3))  # row-major M: view = M world + translation
    mat[:, 0, 0], mat[:, 0, 1], mat[:, 1, 0], mat[:, 1, 1], mat[:, 2, 2] = s, -c, -c, -s, 1.0
    translation = np.zeros((n_scene, 3))
    translation[:, 0] = -(s * ex - c * ey)
    translation[:, 1] = -(-c * ex - s * ey)
    ones = np.ones(n_scene)
    _send(rec, "scene/world", times, [
        col.ArrowColumn(rr.Transform3D.descriptor_translation(), col.fixed(translation, 3), ones),
        col.ArrowColumn(rr.Transform3D.descriptor_mat3x3(), col.fixed(mat.transpose(0, 2, 1).reshape(-1, 9), 9),
                        ones)])  # rerun stores 3x3 matrices column-major

    # traffic
    if trace.fixed_slots:
        x = trace.veh_x[:, 1:]
        n_traffic = x.shape[1]
        ends = _capsules(x, trace.veh_y[:, 1:], trace.veh_heading[:, 1:], trace.veh_length[None, 1:],
                         style.CAPSULE_MARGIN * trace.veh_width[None, 1:])
        lengths = np.full(n_scene, n_traffic)
        _send(rec, "scene/world/traffic", times,
              [col.ArrowColumn(rr.LineStrips2D.descriptor_strips(), col.strips(ends), lengths)])
    else:
        valid = trace.veh_valid
        lengths = valid.sum(axis=1)
        ends = _capsules(trace.veh_x[valid], trace.veh_y[valid], trace.veh_heading[valid], trace.veh_length[valid],
                         style.CAPSULE_MARGIN * trace.veh_width[valid])
        _send(rec, "scene/world/traffic", times, [
            col.ArrowColumn(rr.LineStrips2D.descriptor_strips(), col.strips(ends), lengths),
            col.ArrowColumn(rr.LineStrips2D.descriptor_radii(),
                            col.floats(0.5 * style.CAPSULE_MARGIN * trace.veh_width[valid]), lengths),
            col.ArrowColumn(rr.LineStrips2D.descriptor_class_ids(), col.class_ids(trace.veh_class[valid]), lengths)])

    # ego: capsule + outline (2 strips per scene step), label at Travel Assist changes
    length = np.full(n_scene, trace.ego_length)
    body = _capsules(ex, ey, eh, length, np.full(n_scene, style.CAPSULE_MARGIN * trace.ego_width))
    outline = _outline(ex, ey, eh, length, np.full(n_scene, trace.ego_width))
    points = np.concatenate([body, outline], axis=1).reshape(-1, 2)  # per step: 2 + 5 points
    counts = np.tile([2, 5], n_scene)
    _send(rec, "scene/world/ego", times,
          [col.ArrowColumn(rr.LineStrips2D.descriptor_strips(), col.strips(points, counts), np.full(n_scene, 2))])
    ta = np.asarray(trace.ta_state, np.int64)[rows]
    change = np.flatnonzero(np.r_[True, ta[1:] != ta[:-1]])
    labels = [f"ego: {TA_STATE_NAMES[int(v)]}" for v in ta[change]]
    _send(rec, "scene/world/ego", _times(trace, rows[change]),
          [col.ArrowColumn(rr.LineStrips2D.descriptor_labels(), col.texts(labels), np.ones(len(change)))])

    # predicted future points (ego frame at the step -> world)
    if trace.future_xy is not None and trace.future_valid is not None and np.any(trace.future_valid):
        fv = np.asarray(trace.future_valid, bool)
        fxy = np.asarray(trace.future_xy, np.float64)[fv]  # (V, 5, 2)
        cv, sv = c[fv, None], s[fv, None]
        wx = ex[fv, None] + cv * fxy[..., 0] - sv * fxy[..., 1]
        wy = ey[fv, None] + sv * fxy[..., 0] + cv * fxy[..., 1]
        world = np.stack([wx, wy], -1)  # (V, 5, 2)
        n_future = world.shape[1]
        lengths = np.where(fv, n_future, 0)
        _send(rec, "scene/world/ego/future", times,
              [col.ArrowColumn(rr.Points2D.descriptor_positions(), col.vec2(world.reshape(-1, 2)), lengths)])
        path = np.concatenate([np.stack([ex[fv], ey[fv]], -1)[:, None, :], world], axis=1)  # (V, 6, 2)
        _send(rec, "scene/world/ego/future_path", times,
              [col.ArrowColumn(rr.LineStrips2D.descriptor_strips(), col.strips(path), fv.astype(np.int64))])

    # lane-change command (held visible for COMMAND_HOLD_STEPS) and the Travel Assist blinker
    command = np.asarray(trace.command, np.int64)
    all_rows = np.arange(command.shape[0])
    last = np.maximum.accumulate(np.where(command != 0, all_rows, -1))
    held = last[rows]
    active = (held >= 0) & (rows - held < style.COMMAND_HOLD_STEPS)
    direction = np.where(active, command[np.maximum(held, 0)], 0)
    side = np.where(direction == int(CMD_LEFT), 1.0, -1.0)
    half_w = 0.5 * trace.ego_width + 0.4
    lx, ly = -s, c  # left unit vector
    on = active
    origins = np.stack([ex + side * half_w * lx, ey + side * half_w * ly], -1)[on]
    vectors = np.stack([side * style.COMMAND_ARROW_M * lx, side * style.COMMAND_ARROW_M * ly], -1)[on]
    labels = [CMD_NAMES[int(d)].upper() for d in direction[on]]
    lengths = on.astype(np.int64)
    _send(rec, "scene/world/ego/command", times, [
        col.ArrowColumn(rr.Arrows2D.descriptor_origins(), col.vec2(origins), lengths),
        col.ArrowColumn(rr.Arrows2D.descriptor_vectors(), col.vec2(vectors), lengths),
        col.ArrowColumn(rr.Arrows2D.descriptor_labels(), col.texts(labels), lengths)])
    ta_dir = np.asarray(trace.ta_dir, np.int64)[rows]
    blink = (ta != 0) & ((ta_dir == int(CMD_LEFT)) | (ta_dir == int(CMD_RIGHT)))
    side = np.where(ta_dir == int(CMD_LEFT), 1.0, -1.0)
    nose = 0.5 * trace.ego_length + 0.3
    origins = np.stack([ex + nose * c, ey + nose * s], -1)[blink]
    vectors = np.stack([side * 2.0 * lx, side * 2.0 * ly], -1)[blink]
    lengths = blink.astype(np.int64)
    _send(rec, "scene/world/ego/travel_assist", times, [
        col.ArrowColumn(rr.Arrows2D.descriptor_origins(), col.vec2(origins), lengths),
        col.ArrowColumn(rr.Arrows2D.descriptor_vectors(), col.vec2(vectors), lengths),
        col.ArrowColumn(rr.Arrows2D.descriptor_colors(),
                        col.colors(np.asarray(style.TA_COLORS, np.uint32)[ta[blink]]), lengths)])


# ---------------------------------------------------------------------------------------------- lane image
def _log_lane_images(rec, track, trace: EpisodeTrace) -> None:
    import pyarrow as pa
    import rerun as rr  # lazy: rerun is optional (the viz extra)

    from hwysim.raster import IMAGE_COLS, IMAGE_ROWS, render_lane_images

    rows = np.asarray(trace.image_rows, np.int64)
    if rows.shape[0] == 0 or trace.obj_x is None:
        return
    obj_x, obj_y = np.asarray(trace.obj_x, np.float64), np.asarray(trace.obj_y, np.float64)
    # the image spans x in [-20, 30] m, y in [-12.5, 12.5] m: farther objects cannot show (the raster would
    # still test every one of them against every image)
    near = np.asarray(trace.obj_valid, bool) & (np.abs(obj_x) < 45.0) & (np.abs(obj_y) < 25.0)
    images = render_lane_images(track, np.asarray(trace.ego_x, np.float64)[rows],
                                np.asarray(trace.ego_y, np.float64)[rows],
                                np.asarray(trace.ego_heading, np.float64)[rows], obj_x, obj_y,
                                np.asarray(trace.obj_length, np.float64), near,
                                ego_length=trace.ego_length, ego_width=trace.ego_width, threads=1)
    rec.log("lane_image", rr.SegmentationImage.from_fields(
        format=rr.components.ImageFormat(width=IMAGE_COLS, height=IMAGE_ROWS, channel_datatype="U8")), static=True)
    n = rows.shape[0]
    pixels = IMAGE_ROWS * IMAGE_COLS
    blob_type = pa.list_(pa.field("item", pa.uint8(), nullable=False))
    blobs = pa.ListArray.from_arrays(pa.array(np.arange(0, n * pixels + 1, pixels, dtype=np.int32)),
                                     pa.array(images.reshape(-1)), type=blob_type)
    _send(rec, "lane_image", _times(trace, rows),
          [col.ArrowColumn(rr.SegmentationImage.descriptor_buffer(), blobs, np.ones(n))])


# ---------------------------------------------------------------------------------------------- series
def _log_series(rec, trace: EpisodeTrace) -> None:
    import rerun as rr  # lazy: rerun is optional (the viz extra)

    times = _times(trace)
    ones = np.ones(len(trace))
    scalars = rr.Scalars.descriptor_scalars()
    for name, values in (("ego", trace.ego_speed), ("limit", trace.speed_limit), ("set_speed", trace.set_speed)):
        _send(rec, f"timeseries/speed_kmh/{name}", times,
              [col.ArrowColumn(scalars, col.doubles(np.asarray(values, np.float64) * MPS_TO_KMH), ones)])
    ta = np.asarray(trace.ta_state, np.int64)
    _send(rec, "timeseries/travel_assist/state", times, [col.ArrowColumn(scalars, col.doubles(ta), ones)])
    command = np.asarray(trace.command, np.int64)
    issued = np.flatnonzero(command != 0)
    if issued.shape[0]:
        _send(rec, "timeseries/travel_assist/command", _times(trace, issued),
              [col.ArrowColumn(scalars, col.doubles(command[issued]), np.ones(issued.shape[0]))])
    change = np.flatnonzero(np.r_[True, ta[1:] != ta[:-1]])
    _send(rec, "travel_assist", _times(trace, change),
          [col.ArrowColumn(rr.StateChange.descriptor_state(), col.texts(TA_STATE_NAMES[int(v)] for v in ta[change]),
                           np.ones(change.shape[0]))])


# ---------------------------------------------------------------------------------------------- events
def _direction(value) -> str:
    value = int(value)
    return CMD_NAMES[value] if 0 <= value < len(CMD_NAMES) else str(value)


def event_entries(trace: EpisodeTrace) -> list[tuple[int, str, str]]:
    """(step, level, text) of every event of the trace, in step order. An event raised by the step t -> t+1 (row
    r holds step t) is placed at t+1, the first step that shows its effect; notes at their row's step."""
    events = np.asarray(trace.events, np.int64)
    ta_state = np.asarray(trace.ta_state, np.int64)
    ta_dir = np.asarray(trace.ta_dir, np.int64)
    entries = []
    n = events.shape[0]
    for r in np.flatnonzero(events):
        bits = int(events[r])
        after = min(r + 1, n - 1)
        moving = _direction(ta_dir[r] if ta_dir[r] != 0 else ta_dir[after])
        if bits & int(EV_LC_REQUESTED):
            entries.append((r, "INFO", f"lane change requested: {_direction(trace.command[r])}"))
        if bits & int(EV_LC_REFUSED):
            entries.append((r, "DEBUG", f"lane change refused: no lane to the {_direction(trace.command[r])}"))
        if bits & int(EV_LC_IGNORED):
            entries.append((r, "DEBUG", f"lane change request {_direction(trace.command[r])} ignored "
                                        f"(Travel Assist busy: {TA_STATE_NAMES[int(ta_state[r])]})"))
        if bits & int(EV_LC_STARTED):
            entries.append((r, "INFO", f"lane change started: moving {moving}"))
        if bits & int(EV_LC_INTERRUPTED):
            entries.append((r, "WARN", f"lane change interrupted ({moving}): target lane unsafe, returning"))
        if bits & int(EV_LC_SUCCESS):
            entries.append((r, "INFO", f"lane change succeeded ({moving})"))
        if bits & int(EV_LC_FAILED):
            entries.append((r, "WARN", f"lane change failed ({moving})"))
        if bits & int(EV_COLLISION):
            kind = int(trace.collision_kind[r])
            kind_name = COLLISION_NAMES[kind] if 0 <= kind < len(COLLISION_NAMES) else str(kind)
            slot = int(trace.collision_with[r])
            who = f"slot {slot}"
            if trace.fixed_slots and 0 < slot < len(trace.veh_class):
                cls = int(trace.veh_class[slot])
                who += f" ({BEHAVIOUR_NAMES[cls] if 0 <= cls < len(BEHAVIOUR_NAMES) else 'unknown'})"
            entries.append((r, "ERROR", f"collision: {kind_name} with {who}"))
        if bits & int(EV_LAP):
            entries.append((r, "INFO", "lap completed"))
        if bits & int(EV_TIMEOUT):
            entries.append((r, "INFO", "step budget reached"))
    step = np.asarray(trace.step, np.int64)
    entries = [(int(step[r]) + 1, level, text) for r, level, text in entries]
    entries += [(int(step[r]), level, text) for r, level, text in trace.notes]
    if trace.done_reason:
        end = DONE_NAMES[trace.done_reason] if trace.done_reason < len(DONE_NAMES) else str(trace.done_reason)
        steps = int(step[-1] - step[0])  # rows 0..n hold the n steps' observations and the end state
        entries.append((int(step[-1]), "INFO", f"episode ended: {end} after {steps} steps ({steps * trace.dt:.1f} s)"))
    entries.sort(key=lambda e: e[0])
    return entries


def _log_events(rec, trace: EpisodeTrace) -> None:
    import rerun as rr  # lazy: rerun is optional (the viz extra)

    entries = event_entries(trace)
    if not entries:
        return
    steps = np.array([e[0] for e in entries], np.int64)
    ones = np.ones(steps.shape[0])
    _send(rec, "events", _step_times(trace, steps), [
        col.ArrowColumn(rr.TextLog.descriptor_text(), col.texts(e[2] for e in entries), ones),
        col.ArrowColumn(rr.TextLog.descriptor_level(), col.texts(e[1] for e in entries), ones)])
