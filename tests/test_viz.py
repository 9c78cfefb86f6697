"""Rerun recordings (docs/concepts/recordings.md): one .rrd per episode, read back with rerun.chunk.RrdReader.

The recordings are checked through what a viewer would load: entity paths, per-step rows, the stored default
blueprint and the event log; the follow-the-ego transform is checked numerically; `hwysim record` (simulation
and dataset replay) and `hwysim view` are run on the command line, bad input included.
"""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

from helpers import REPO, assert_one_line_error, hwysim, in_process, track  # noqa: E402
from hwysim.cli import main as hwysim_main  # noqa: E402
from hwysim.observe import Observer  # noqa: E402
from hwysim.params import SimParams  # noqa: E402
from hwysim.rollout import EpisodeSpec, run_episodes  # noqa: E402
from hwysim.sim import BatchSim  # noqa: E402
from hwysim.state import EV_LC_REQUESTED, EV_LC_STARTED, EV_LC_SUCCESS, TA_STATE_NAMES  # noqa: E402
STEPS = 1000  # per episode: the expert changes lanes within it at 25 veh/km
LOG_EVERY = 2
N_FUTURE = 5


# ---------------------------------------------------------------------------------------------- helpers
def rows(path, entity: str, component: str, static: bool = False) -> tuple[np.ndarray, list]:
    """(steps (R,), values (R,) lists) of one component of one entity, every chunk, sorted by step."""
    steps, values = [], []
    for chunk in RrdReader(path).stream().filter(content=entity, components=component).to_chunks():
        if chunk.entity_path != entity or chunk.is_static != static:
            continue
        batch = chunk.to_record_batch()
        batch = batch.select([c for c in ("step", component) if c in batch.schema.names]).to_pydict()
        values.extend(batch[component])
        steps.extend(batch["step"] if not static else [None] * len(batch[component]))
    if static:
        return np.array([]), values
    order = np.argsort(steps, kind="stable")
    return np.asarray(steps)[order], [values[k] for k in order]


def entity_paths(path) -> set:
    return {chunk.entity_path for chunk in RrdReader(path).stream().to_chunks()}


class PredictingExpert:
    """The expert plus made-up predictions (straight ahead at 5, 10, ... 25 m), handed to the recorder the way
    a model policy's predictions are: set_predictions before the step."""

    def __init__(self, sim, sink):
        from expert.rule_based import ExpertPolicy

        self.expert, self.sink = ExpertPolicy(sim), sink
        self.future = np.zeros((sim.n_envs, N_FUTURE, 2), np.float32)
        self.future[:, :, 0] = 5.0 * np.arange(1, N_FUTURE + 1)
        self.future[:, :, 1] = 0.5

    def reset(self, env_ids):
        self.expert.reset(env_ids)

    def act(self, obs):
        command = self.expert.act(obs)
        self.sink.set_predictions(self.future)
        return command


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """Two expert episodes on `eval` (25 veh/km, 1000 steps, scene every 2 steps) with predictions."""
    from viz.recording import RerunSink

    out = tmp_path_factory.mktemp("rrd")
    sim = BatchSim(track("eval"), 2, max_density_per_km=25.0, params=SimParams(max_steps=STEPS))
    sink = RerunSink(out, log_every=LOG_EVERY, max_episodes=2, keep_traces=True, meta={"policy": "test", "seed": 0})
    specs = [EpisodeSpec(episode=e, density=25.0, behaviour_mix=(0.3, 0.5, 0.2)) for e in (3, 4)]
    run_episodes(sim, Observer(sim), PredictingExpert(sim, sink), specs, seed=0, sinks=[sink])
    written = sink.close()
    traces = {t.episode: t for t in sink.traces}
    return out, written, traces


# ---------------------------------------------------------------------------------------------- recordings
def test_one_recording_per_episode(recorded):
    out, written, traces = recorded
    assert sorted(p.name for p in written) == ["episode-00003.rrd", "episode-00004.rrd"]
    assert sorted(p.name for p in out.iterdir()) == ["episode-00003.rrd", "episode-00004.rrd"]  # no temp files
    for path in written:
        (recording,) = RrdReader(path).recordings()
        assert recording.application_id == "hwysim"
        assert {"/scene/world", "/scene/world/ego", "/scene/world/traffic", "/scene/world/ego/future",
                "/scene/world/road/edges", "/scene/world/road/zones", "/lane_image", "/timeseries/speed_kmh/ego",
                "/timeseries/speed_kmh/limit", "/timeseries/travel_assist/state", "/travel_assist", "/events",
                "/info"} <= entity_paths(path)


def test_ego_and_vehicles_on_every_logged_step(recorded):
    _, written, traces = recorded
    for path in written:
        trace = traces[int(path.stem.split("-")[1])]
        n_steps = int(trace.step[-1])  # rows 0..n: the observations and the end state
        scene_steps = np.arange(0, n_steps + 1, LOG_EVERY)
        steps, ego = rows(path, "/scene/world/ego", "LineStrips2D:strips")
        np.testing.assert_array_equal(steps, scene_steps)
        assert all(len(strips) == 2 for strips in ego)  # body capsule + outline
        steps, traffic = rows(path, "/scene/world/traffic", "LineStrips2D:strips")
        np.testing.assert_array_equal(steps, scene_steps)
        n_traffic = trace.veh_x.shape[1] - 1
        assert n_traffic > 10 and all(len(strips) == n_traffic for strips in traffic)
        _, (radii,) = rows(path, "/scene/world/traffic", "LineStrips2D:radii", static=True)
        _, (classes,) = rows(path, "/scene/world/traffic", "LineStrips2D:class_ids", static=True)
        assert len(radii) == len(classes) == n_traffic and set(classes) <= {0, 1, 2}  # behaviour colours
        # a capsule's end points straddle the vehicle's recorded world centre
        k = len(scene_steps) // 2
        ends = np.array(traffic[k], dtype=np.float64)  # (N-1, 2, 2)
        np.testing.assert_allclose(ends.mean(axis=1)[:, 0], trace.veh_x[k, 1:], atol=1e-2)
        np.testing.assert_allclose(ends.mean(axis=1)[:, 1], trace.veh_y[k, 1:], atol=1e-2)


def test_follow_transform_puts_the_ego_at_the_origin_facing_up(recorded):
    _, written, traces = recorded
    path = written[0]
    trace = traces[3]
    steps, translation = rows(path, "/scene/world", "Transform3D:translation")
    _, mat = rows(path, "/scene/world", "Transform3D:mat3x3")
    for k in (0, len(steps) // 3, len(steps) - 1):
        row = int(steps[k])
        m = np.array(mat[k][0], np.float64).reshape(3, 3).T  # rerun stores 3x3 matrices column-major
        t = np.array(translation[k][0], np.float64)
        x, y, h = trace.ego_x[row], trace.ego_y[row], trace.ego_heading[row]

        def view(px, py):
            return (m @ np.array([px, py, 0.0]) + t)[:2]

        np.testing.assert_allclose(view(x, y), [0.0, 0.0], atol=1e-2)
        np.testing.assert_allclose(view(x + 10 * np.cos(h), y + 10 * np.sin(h)), [0.0, -10.0], atol=1e-2)  # up
        np.testing.assert_allclose(view(x - 10 * np.sin(h), y + 10 * np.cos(h)), [-10.0, 0.0], atol=1e-2)  # left


def test_five_future_points_per_logged_step_in_the_world_frame(recorded):
    _, written, traces = recorded
    path, trace = written[0], traces[3]
    steps, points = rows(path, "/scene/world/ego/future", "Points2D:positions")
    n_steps = int(trace.step[-1])
    # predictions are given before every step, so every scene step but the end state (no step after it) has them
    np.testing.assert_array_equal(steps, np.arange(0, n_steps + 1, LOG_EVERY))
    assert all(len(p) == N_FUTURE for p in points[:-1]) and len(points[-1]) in (0, N_FUTURE)
    k = 7
    row = int(steps[k])
    h = trace.ego_heading[row]
    ahead = 5.0 * np.arange(1, N_FUTURE + 1)
    expected_x = trace.ego_x[row] + np.cos(h) * ahead - np.sin(h) * 0.5
    expected_y = trace.ego_y[row] + np.sin(h) * ahead + np.cos(h) * 0.5
    np.testing.assert_allclose(np.array(points[k])[:, 0], expected_x, atol=1e-2)
    np.testing.assert_allclose(np.array(points[k])[:, 1], expected_y, atol=1e-2)


def test_travel_assist_state_speed_and_limit_every_step(recorded):
    _, written, traces = recorded
    path, trace = written[0], traces[3]
    n_rows = len(trace)
    steps, state = rows(path, "/timeseries/travel_assist/state", "Scalars:scalars")
    np.testing.assert_array_equal(steps, np.arange(n_rows))
    values = np.array([v[0] for v in state])
    np.testing.assert_array_equal(values, trace.ta_state)
    assert set(values) <= set(range(len(TA_STATE_NAMES)))
    _, names = rows(path, "/travel_assist", "StateChange:state")
    assert names and {n[0] for n in names} <= set(TA_STATE_NAMES)
    for series, expected in (("ego", trace.ego_speed), ("limit", trace.speed_limit)):
        steps, values = rows(path, f"/timeseries/speed_kmh/{series}", "Scalars:scalars")
        assert len(steps) == n_rows
        np.testing.assert_allclose([v[0] for v in values], 3.6 * np.asarray(expected), rtol=1e-6)
    steps, images = rows(path, "/lane_image", "SegmentationImage:buffer")
    assert len(steps) >= n_rows // 10 and all(len(image[0]) == 100 * 50 for image in images)


def test_blueprint_is_stored_in_the_file(recorded):
    _, written, _ = recorded
    reader = RrdReader(written[0])
    (blueprint,) = reader.blueprints()
    chunks = reader.stream(store=blueprint).to_chunks()
    origins = set()
    bounds = False
    for chunk in chunks:
        names = chunk.to_record_batch().schema.names
        if "ViewBlueprint:space_origin" in names:
            batch = chunk.to_record_batch().select(["ViewBlueprint:space_origin"]).to_pydict()
            origins.update(o for v in batch["ViewBlueprint:space_origin"] for o in v)
        bounds |= "VisualBounds2D:range" in names
    assert {"/scene", "/lane_image", "/timeseries/speed_kmh", "/timeseries/travel_assist", "/events"} <= origins
    assert bounds  # the followed top-down view's fixed visual bounds


def test_event_log_has_the_lane_changes(recorded):
    _, written, traces = recorded
    total = 0
    for path in written:
        trace = traces[int(path.stem.split("-")[1])]
        steps, texts = rows(path, "/events", "TextLog:text")
        log = {(int(s), t[0]) for s, t in zip(steps, texts)}
        for bit, text in ((EV_LC_REQUESTED, "lane change requested"), (EV_LC_STARTED, "lane change started"),
                          (EV_LC_SUCCESS, "lane change succeeded")):
            for r in np.flatnonzero(trace.events & int(bit)):
                total += 1
                assert any(s == trace.step[r] + 1 and t.startswith(text) for s, t in log), (path, r, text)
        assert any(t.startswith("episode ended: timeout") for _, t in log)
    assert total >= 3  # the scenario has lane changes (requested, started and succeeded at least once)


def test_event_texts_for_every_kind():
    from hwysim.state import (
        CMD_LEFT, COLLISION_CUT_IN, DONE_COLLISION, EV_COLLISION, EV_LAP, EV_LC_FAILED, EV_LC_IGNORED,
        EV_LC_INTERRUPTED,
    )
    from viz.trace import EpisodeTrace
    from viz.writer import event_entries

    n = 7  # 6 steps and the end state (row 6)
    events = np.array([EV_LC_REQUESTED, EV_LC_IGNORED, EV_LC_INTERRUPTED, EV_LC_FAILED, EV_LAP, EV_COLLISION, 0])
    z = np.zeros(n)
    trace = EpisodeTrace(
        episode=0, dt=0.02, step=np.arange(n), ego_x=z, ego_y=z, ego_heading=z, ego_speed=z, speed_limit=z,
        set_speed=z, ta_state=np.array([0, 1, 4, 6, 0, 0, 0]), ta_dir=np.full(n, CMD_LEFT),
        command=np.full(n, CMD_LEFT), events=events.astype(np.int64), collision_with=np.array([-1] * 5 + [7, -1]),
        collision_kind=np.array([0] * 5 + [COLLISION_CUT_IN, 0]), scene_rows=np.arange(n), veh_x=np.zeros((n, 8)),
        veh_y=np.zeros((n, 8)), veh_heading=np.zeros((n, 8)), veh_length=np.full(8, 4.5), veh_width=np.full(8, 1.8),
        veh_class=np.array([0, 0, 0, 0, 0, 0, 0, 2]), done_reason=int(DONE_COLLISION))
    entries = event_entries(trace)
    texts = [t for _, _, t in entries]
    assert texts[0] == "lane change requested: left" and entries[0][0] == 1  # raised by step 0 -> 1
    assert "lane change request left ignored (Travel Assist busy: instantiated)" in texts
    assert any(t.startswith("lane change interrupted (left)") for t in texts)
    assert "lane change failed (left)" in texts and "lap completed" in texts
    assert "collision: cut_in with slot 7 (fast)" in texts
    assert ("ERROR" in {level for _, level, t in entries if t.startswith("collision")})
    assert texts[-1] == "episode ended: collision after 6 steps (0.1 s)" and entries[-1][0] == 6


def test_core_does_not_import_viz_or_rerun():
    code = ("import sys, hwysim.cli, hwysim.rollout, hwysim.sim; hwysim.cli.build_parser(); "
            "bad = [m for m in sys.modules if m == 'rerun' or m.startswith('viz')]; assert not bad, bad")
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr


# ---------------------------------------------------------------------------------------------- command line
def test_record_expert_smoke(tmp_path):
    out = tmp_path / "rec"
    done = hwysim("record", "--policy", "expert", "--track", "eval", "--episodes", "1", "--density", "15",
                  "--steps", "300", "--seed", "0", "--out", out)
    assert done.returncode == 0, done.stderr
    (path,) = out.iterdir()
    assert path.name == "episode-00000.rrd" and path.name in done.stdout
    steps, ego = rows(path, "/scene/world/ego", "LineStrips2D:strips")
    np.testing.assert_array_equal(steps, np.arange(0, 301, 5))  # the default: the scene at 10 Hz
    steps, speed = rows(path, "/timeseries/speed_kmh/ego", "Scalars:scalars")
    np.testing.assert_array_equal(steps, np.arange(301))  # series every step
    steps, _ = rows(path, "/scene/world/ego/future", "Points2D:positions")
    assert len(steps) == 0  # the expert has no predictions


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    from hwysim.dataset.collect import CollectConfig, collect

    root = tmp_path_factory.mktemp("data") / "ds"
    collect(root, CollectConfig(track="train", episodes=2, steps_per_episode=400, episodes_per_shard=2), n_envs=2,
            progress=False)
    return root


def test_record_replays_a_dataset_episode(tiny_dataset, tmp_path):
    from hwysim.dataset.reader import Dataset

    ds = Dataset(tiny_dataset)
    k = int(np.flatnonzero(ds.episodes["episode"] == 1)[0])
    start, samples = int(ds.episodes["start_row"][k]), int(ds.episodes["samples"][k])
    out = tmp_path / "replay"
    assert hwysim_main(["record", "--dataset", str(tiny_dataset), "--episode", "1", "--out", str(out)]) == 0
    (path,) = out.iterdir()
    assert path.name == "episode-00001.rrd"
    data = np.arange(start, start + samples)
    steps, ego = rows(path, "/scene/world/ego", "LineStrips2D:strips")
    np.testing.assert_array_equal(steps, ds.take("step", data))
    steps, points = rows(path, "/scene/world/ego/future", "Points2D:positions")
    assert len(steps) == samples and all(len(p) == N_FUTURE for p in points)  # the stored future_xy
    # the other vehicles: the object list (ego frame) converted back to the world
    steps, traffic = rows(path, "/scene/world/traffic", "LineStrips2D:strips")
    r = samples // 2
    row = data[r]
    valid = ds.take("obj_lane_id", row) > 0
    ex, ey, h = ds.take("ego_x", row), ds.take("ego_y", row), float(ds.take("ego_heading", row))
    ox, oy = ds.take("obj_x", row)[valid], ds.take("obj_y", row)[valid]
    centres = np.array(traffic[r], np.float64).mean(axis=1)
    assert centres.shape == (valid.sum(), 2)
    np.testing.assert_allclose(centres[:, 0], ex + np.cos(h) * ox - np.sin(h) * oy, atol=1e-2)
    np.testing.assert_allclose(centres[:, 1], ey + np.sin(h) * ox + np.cos(h) * oy, atol=1e-2)
    _, texts = rows(path, "/events", "TextLog:text")
    assert any(t[0].startswith("dataset ends here") for t in texts)


def _bad_record_cases(tmp_path, dataset):
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    return [
        (["--track", "no-such-track"], "unknown track 'no-such-track'"),
        (["--density", "61"], "--density must be between 0 and 60"),
        (["--density", "-1"], "--density must be between 0 and 60"),
        (["--dataset", str(tmp_path / "missing"), "--episode", "0"], "not a hwysim dataset"),
        (["--dataset", str(dataset), "--episode", "9"], "episode 9 is not in the dataset"),
        (["--dataset", str(dataset)], "--dataset needs --episode"),
        (["--out-override", str(blocker / "sub")], "is not writable"),
        (["--out-override", str(blocker)], "exists and is not a folder"),
        (["--episodes", "0"], "--episodes must be at least 1"),
        (["--log-every", "0"], "--log-every must be at least 1"),
    ]


def test_record_bad_input_one_line_exit_2(tiny_dataset, tmp_path, capsys):
    for flags, message in _bad_record_cases(tmp_path, tiny_dataset):
        out = tmp_path / "out"
        if flags[0] == "--out-override":
            out, flags = Path(flags[1]), []
        code = hwysim_main(["record", "--out", str(out), "--steps", "200", *flags]
                           if "--dataset" not in flags else ["record", "--out", str(out), *flags])
        captured = in_process(code, capsys)
        assert_one_line_error(captured, message, prefix="hwysim record: error: ")
        assert captured.stdout == ""
        assert not (tmp_path / "out").exists()  # nothing created


def test_record_bad_flag_on_the_command_line(tmp_path):
    assert_one_line_error(hwysim("record", "--out", tmp_path / "o", "--policy", "nope"), "invalid choice")


def test_view_bad_input_and_no_display(recorded, tmp_path, capsys):
    _, written, _ = recorded
    not_rrd = tmp_path / "x.rrd"
    not_rrd.write_text("hello")
    cases = [(tmp_path / "missing.rrd", "no such file"), (not_rrd, "not a Rerun recording")]
    for path, message in cases:
        assert_one_line_error(in_process(hwysim_main(["view", str(path)]), capsys), message,
                              prefix="hwysim view: error: ")
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    done = subprocess.run([sys.executable, "-m", "hwysim.cli", "view", str(written[0])], env=env, cwd=REPO,
                          capture_output=True, text=True, timeout=60)
    assert_one_line_error(done, "no display")
