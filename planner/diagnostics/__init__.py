"""Research diagnostics of a trained planner, run by hand (`python -m planner.diagnostics.<name>`).

    diagnose            right passes against a shadow expert; offline metrics and decision sweeps on a dataset
    lane_change_probe   how much of the lane-change decision the object list's features carry
"""
