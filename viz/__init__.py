"""Rerun recordings of hwysim episodes (docs/concepts/recordings.md). Nothing here simulates; rerun is imported lazily.

    viz.recording.RerunSink     rollout sink: one .rrd per episode (hwysim.rollout.run_episodes)
    viz.replay                  a collected dataset's episode as a recording, from the stored columns
    viz.writer                  EpisodeTrace -> .rrd (column-wise); documents the entity layout
    viz.blueprint               the default blueprint (stored in each .rrd)
    viz.screenshot              headless viewer screenshots (docs/recording.png)
"""
