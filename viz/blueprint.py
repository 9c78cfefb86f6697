"""The default blueprint of a recording (stored in the .rrd itself by `RecordingStream.save(default_blueprint=)`).

    +---------------------------+-------+-------------------------------+
    |                           |       | Ego speed vs limit [km/h]     |
    |  Top-down, follows the    | Lane- | Travel Assist state (index)   |
    |  ego (forward is up)      | ID    | Travel Assist (named states)  |
    |                           | image | Events | Episode (tabs)       |
    +---------------------------+-------+-------------------------------+

Follow mechanism: the 2D view's origin is /scene; everything in the world is logged under /scene/world, and
/scene/world carries a per-scene-step Transform3D (world -> ego-centred view frame, see viz.writer). The
view's VisualBounds2D is fixed around the view-frame origin, so the ego stays put (and points up) while
the road and traffic move.
"""
from __future__ import annotations

from viz import style

TIMELINE = "time"  # the duration timeline [s]; "step" holds the same data by step index
SERIES_WINDOW_S = 30.0  # time-series views show the last 30 s before the time cursor (and 5 s after)


def default_blueprint(play_state: str | None = None):
    """The layout above. play_state "following" opens at the end of the recording (used for screenshots);
    None leaves the viewer's default (it plays from the start)."""
    import rerun.blueprint as rrb  # lazy: rerun is optional (the viz extra)

    window = rrb.VisibleTimeRange(TIMELINE, start=rrb.TimeRangeBoundary.cursor_relative(seconds=-SERIES_WINDOW_S),
                                  end=rrb.TimeRangeBoundary.cursor_relative(seconds=5.0))
    top_down = rrb.Spatial2DView(
        name="Top-down (follows the ego, forward up)", origin="/scene",
        visual_bounds=rrb.VisualBounds2D(x_range=list(style.FOLLOW_VIEW_X_M), y_range=list(style.FOLLOW_VIEW_Y_M)),
        background=[18, 20, 24])
    speed = rrb.TimeSeriesView(name="Ego speed (magenta) vs limit (yellow), set speed (blue) [km/h]",
                               origin="/timeseries/speed_kmh", time_ranges=window,
                               plot_legend=rrb.PlotLegend(visible=False))
    ta_plot = rrb.TimeSeriesView(
        name="Travel Assist state: 0 none 1 instantiated 2 ready 3 moving 4 interrupted 5 success 6 failed; "
             "green: command 1 left 2 right", origin="/timeseries/travel_assist", time_ranges=window,
        axis_y=rrb.ScalarAxis(range=(-0.5, 6.5)), plot_legend=rrb.PlotLegend(visible=False))
    ta_states = rrb.StateTimelineView(name="Travel Assist state (named)", origin="/travel_assist",
                                      time_ranges=window)
    lane_image = rrb.Spatial2DView(name="Lane-ID image (5 Hz)", origin="/lane_image")
    events = rrb.TextLogView(name="Events", origin="/events")
    info = rrb.TextDocumentView(name="Episode", origin="/info")
    return rrb.Blueprint(
        rrb.Horizontal(
            top_down, lane_image,
            rrb.Vertical(speed, ta_plot, ta_states, rrb.Tabs(events, info), row_shares=[3, 3, 2, 4]),
            column_shares=[5, 1.1, 4]),
        rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline=TIMELINE, play_state=play_state),
    )
