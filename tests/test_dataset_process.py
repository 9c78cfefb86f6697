"""Dataset processing (docs/concepts/dataset.md): future points / speeds / labels of one episode (synthetic raw episodes
built by hand, no simulator), and the derived inputs of the reader (history rows, car network, images) on a
small real dataset.

(One file: every test here checks one function, hwysim.dataset.process, and the reader's view of its output.)"""

import shutil

import numpy as np
import pytest

from helpers import wrap_angle
from hwysim.dataset.collect import CollectConfig, collect
from hwysim.dataset.process import kept_steps, process_episode, step_labels
from hwysim.dataset.reader import HISTORY_FRAMES, HISTORY_SPACING_STEPS, Dataset
from hwysim.dataset.schema import (
    AUGMENT_STEPS, END_STEPS, LABEL_KEEP, LABEL_LEFT, LABEL_RIGHT, LABEL_TRANSITION, N_FUTURE, N_OBJECTS,
    PRE_COLLISION_STEPS, PROCESSED_COLUMNS, RAW_COLUMNS, STEPS_PER_FUTURE,
)
from hwysim.raster import IMAGE_COLS, IMAGE_ROWS, render_lane_images
from hwysim.state import (
    CMD_KEEP, CMD_LEFT, CMD_RIGHT, TA_FAILED, TA_INSTANTIATED, TA_INTERRUPTED, TA_NONE, TA_READY_TO_CHANGE,
    TA_START_MOVEMENT, TA_SUCCESS,
)

DT = 0.02  # [s] one step


def test_schema_constants_match_the_spec():
    # 50 Hz: futures every 0.5 s, augmentation 13 steps (14 labelled per command), 5 s before a collision,
    # the last 2.5 s
    assert STEPS_PER_FUTURE * DT == pytest.approx(0.5)
    assert AUGMENT_STEPS == 13
    assert PRE_COLLISION_STEPS * DT == pytest.approx(5.0)
    assert END_STEPS * DT == pytest.approx(2.5)
    assert END_STEPS == STEPS_PER_FUTURE * N_FUTURE  # the longest future fits exactly
    assert (LABEL_KEEP, LABEL_LEFT, LABEL_RIGHT, LABEL_TRANSITION) == (0, 1, 2, 3)


# --------------------------------------------------------------------------- synthetic episodes
def raw_episode(n, x=None, y=None, heading=None, speed=None, command=None, ta_state=None, ta_dir=None,
                moving=None, episode=7):
    """All RAW_COLUMNS for n steps of one episode; unspecified columns are zero (objects absent)."""
    raw = {name: np.zeros((n,) + shape, dtype) for name, (dtype, shape, _) in RAW_COLUMNS.items()}
    raw["episode"][:] = episode
    raw["step"][:] = np.arange(n)
    for name, value in (("ego_x", x), ("ego_y", y), ("ego_heading", heading), ("ego_speed", speed),
                        ("command", command), ("ta_state", ta_state), ("ta_dir", ta_dir),
                        ("ego_moving_laterally", moving)):
        if value is not None:
            raw[name][:] = value
    return raw


def arc_episode(n, radius, speed, turn, x0=100.0, y0=-50.0, heading0=2.5):
    """Constant-speed drive along a circular arc (turn=+1 left, -1 right, 0 straight) from pose
    (x0, y0, heading0); heading wrapped to (-pi, pi] like the simulator's."""
    s = speed * DT * np.arange(n)  # [m] travelled
    if turn == 0:
        heading = np.full(n, heading0)
        x = x0 + s * np.cos(heading0)
        y = y0 + s * np.sin(heading0)
    else:
        phi = turn * s / radius  # heading change
        heading = heading0 + phi
        # centre of the circle to the left (turn > 0) or right (turn < 0) of the start pose
        cx = x0 - turn * radius * np.sin(heading0)
        cy = y0 + turn * radius * np.cos(heading0)
        x = cx + turn * radius * np.sin(heading)
        y = cy - turn * radius * np.cos(heading)
    heading = wrap_angle(heading)
    return raw_episode(n, x=x, y=y, heading=heading, speed=np.full(n, speed))


def direct_future_xy(raw, n):
    """Reference: loop over t and i, rotate the world displacement by -heading_t."""
    out = np.zeros((n, N_FUTURE, 2))
    for t in range(n):
        h = float(raw["ego_heading"][t])
        for i in range(N_FUTURE):
            k = t + STEPS_PER_FUTURE * (i + 1)
            dx = raw["ego_x"][k] - raw["ego_x"][t]
            dy = raw["ego_y"][k] - raw["ego_y"][t]
            out[t, i] = (np.cos(h) * dx + np.sin(h) * dy, -np.sin(h) * dx + np.cos(h) * dy)
    return out


@pytest.mark.parametrize("turn", [1, -1])
def test_future_points_on_a_circular_arc(turn):
    radius, speed, n_raw = 150.0, 20.0, 700
    raw = arc_episode(n_raw, radius, speed, turn)
    out = process_episode(raw, collided=False)
    n = n_raw - END_STEPS
    assert out["future_xy"].shape == (n, N_FUTURE, 2) and out["future_xy"].dtype == np.float32
    # closed form: after an arc of angle a = v dt k / R, the point is (R sin a, +-R (1 - cos a)) in the ego frame
    k = STEPS_PER_FUTURE * np.arange(1, N_FUTURE + 1)
    a = speed * DT * k / radius
    expected = np.stack([radius * np.sin(a), turn * radius * (1.0 - np.cos(a))], axis=-1)  # (F, 2)
    np.testing.assert_allclose(out["future_xy"], np.broadcast_to(expected, out["future_xy"].shape), atol=2e-3)
    # left arc: every point to the left (y > 0), right arc: to the right; all ahead (x > 0)
    assert np.all(turn * out["future_xy"][:, :, 1] > 0)
    assert np.all(out["future_xy"][:, :, 0] > 0)
    # distances are chord lengths 2 R sin(a / 2), growing with the horizon
    np.testing.assert_allclose(np.linalg.norm(out["future_xy"], axis=-1),
                               np.broadcast_to(2 * radius * np.sin(a / 2), (n, N_FUTURE)), atol=2e-3)
    assert np.all(np.diff(np.linalg.norm(out["future_xy"], axis=-1), axis=1) > 0)
    # and the same as a direct computation, step by step
    np.testing.assert_allclose(out["future_xy"], direct_future_xy(raw, n), atol=1e-3)


def test_future_points_on_a_straight_and_a_curvy_path():
    speed, n_raw = 15.0, 500
    raw = arc_episode(n_raw, 0.0, speed, 0, heading0=-2.0)
    out = process_episode(raw, collided=False)
    k = STEPS_PER_FUTURE * np.arange(1, N_FUTURE + 1)
    np.testing.assert_allclose(out["future_xy"][:, :, 0], np.broadcast_to(speed * DT * k, (n_raw - END_STEPS, 5)),
                               atol=1e-3)
    np.testing.assert_allclose(out["future_xy"][:, :, 1], 0.0, atol=1e-3)

    # a path of varying curvature (S-bends) and varying speed, heading crossing +-pi
    n_raw = 900
    rng = np.random.default_rng(5)
    v = 10.0 + 8.0 * np.sin(np.arange(n_raw) / 90.0) ** 2
    kappa = 0.02 * np.sin(np.arange(n_raw) / 140.0)  # [1/m]
    heading = np.pi - 0.3 + np.cumsum(v * DT * kappa)
    x = 3.0 + np.cumsum(v * DT * np.cos(heading))
    y = -7.0 + np.cumsum(v * DT * np.sin(heading))
    raw = raw_episode(n_raw, x=x, y=y, heading=wrap_angle(heading), speed=v)
    raw["obj_x"][:] = rng.normal(size=raw["obj_x"].shape)  # carried through unchanged
    out = process_episode(raw, collided=False)
    n = n_raw - END_STEPS
    np.testing.assert_allclose(out["future_xy"], direct_future_xy(raw, n), atol=1e-3)
    assert np.abs(out["future_xy"][:, :, 1]).max() > 1.0  # really curved
    # future speeds: exactly the speeds 25, 50, ... 125 steps ahead
    for i in range(N_FUTURE):
        np.testing.assert_array_equal(out["future_speed"][:, i], raw["ego_speed"][STEPS_PER_FUTURE * (i + 1):][:n])
    assert out["future_speed"].dtype == np.float32
    np.testing.assert_array_equal(out["obj_x"], raw["obj_x"][:n])
    # every column of the schema, with its dtype and shape
    for name, (dtype, shape, _) in {**RAW_COLUMNS, **PROCESSED_COLUMNS}.items():
        assert out[name].dtype == dtype and out[name].shape == (n,) + shape, name


# --------------------------------------------------------------------------- labels
def reference_labels(command, ta_state, ta_dir, moving, augment_steps=AUGMENT_STEPS, label_signalling=False):
    """label_t by the definition, one step at a time."""
    n = command.shape[0]
    labels = np.full(n, LABEL_KEEP)
    for t in range(n):
        if moving[t]:
            labels[t] = LABEL_TRANSITION
            continue
        window = command[t:t + augment_steps + 1]
        signalling = label_signalling and ta_state[t] in (TA_INSTANTIATED, TA_READY_TO_CHANGE)
        if (window == CMD_RIGHT).any() or (signalling and ta_dir[t] == CMD_RIGHT):
            labels[t] = LABEL_RIGHT
        elif (window == CMD_LEFT).any() or (signalling and ta_dir[t] == CMD_LEFT):
            labels[t] = LABEL_LEFT
    return labels


def controller_episode(n=1200):
    """A hand-written Travel Assist history: a left change, an interrupted right change, a command at step 5,
    and a command ignored during a lateral move."""
    command = np.full(n, CMD_KEEP)
    ta_state = np.full(n, TA_NONE)
    ta_dir = np.full(n, CMD_KEEP)
    moving = np.zeros(n, bool)
    # left: command at 300, signalling 301..360, lateral move 361..500, success 501..510
    command[300] = CMD_LEFT
    ta_state[301:341], ta_dir[301:341] = TA_INSTANTIATED, CMD_LEFT
    ta_state[341:361], ta_dir[341:361] = TA_READY_TO_CHANGE, CMD_LEFT
    ta_state[361:501], ta_dir[361:501], moving[361:501] = TA_START_MOVEMENT, CMD_LEFT, True
    ta_state[501:511], ta_dir[501:511] = TA_SUCCESS, CMD_LEFT
    command[450] = CMD_RIGHT  # ignored by the controller (moving): the step stays a transition
    # right: command at 700, signalling 701..760, interrupted (moving back) 761..800, failed 801..810
    command[700] = CMD_RIGHT
    ta_state[701:761], ta_dir[701:761] = TA_INSTANTIATED, CMD_RIGHT
    ta_state[761:781], ta_dir[761:781], moving[761:781] = TA_INTERRUPTED, CMD_RIGHT, True
    ta_state[781:801], ta_dir[781:801] = TA_INTERRUPTED, CMD_RIGHT  # interrupted, not moving: keep
    ta_state[801:811], ta_dir[801:811] = TA_FAILED, CMD_RIGHT
    command[5] = CMD_LEFT  # near the episode start: the window is clipped at 0
    command[1000] = CMD_RIGHT  # a request that was not accepted (no signalling follows)
    return command, ta_state, ta_dir, moving


def test_step_labels_follow_the_controller_states():
    """The wording of docs/concepts/dataset.md: 20 steps before a command and the signalling steps carry its label."""
    command, ta_state, ta_dir, moving = controller_episode()
    window = 20
    labels = step_labels(command.astype(np.int8), ta_state.astype(np.int8), ta_dir.astype(np.int8), moving,
                         augment_steps=window, label_signalling=True)
    assert labels.dtype == np.int8
    np.testing.assert_array_equal(labels, reference_labels(command, ta_state, ta_dir, moving, window, True))
    # the augmentation window [c - 20, c] and nothing before it
    assert np.all(labels[300 - window:301] == LABEL_LEFT)
    assert labels[300 - window - 1] == LABEL_KEEP
    assert np.all(labels[700 - window:701] == LABEL_RIGHT) and labels[700 - window - 1] == LABEL_KEEP
    assert np.all(labels[1000 - window:1001] == LABEL_RIGHT)
    assert labels[1000 - window - 1] == LABEL_KEEP and labels[1001] == LABEL_KEEP
    assert np.all(labels[0:6] == LABEL_LEFT) and labels[6] == LABEL_KEEP
    # Instantiated / Ready-to-change carry the direction being signalled
    assert np.all(labels[301:361] == LABEL_LEFT)
    assert np.all(labels[701:761] == LABEL_RIGHT)
    # the lateral motion (also the return of an interrupted change) is a transition, whatever is commanded
    assert np.all(labels[361:501] == LABEL_TRANSITION)
    assert labels[450] == LABEL_TRANSITION
    assert np.all(labels[761:781] == LABEL_TRANSITION)
    assert labels[360] == LABEL_LEFT and labels[501] == LABEL_KEEP
    # Success, Failed and a resting Interrupted are keep
    assert np.all(labels[501:511] == LABEL_KEEP)
    assert np.all(labels[781:811] == LABEL_KEEP)
    # elsewhere keep
    assert np.count_nonzero(labels == LABEL_TRANSITION) == moving.sum()
    assert np.all(labels[1100:] == LABEL_KEEP)


def test_future_labels_are_the_labels_25_steps_apart():
    command, ta_state, ta_dir, moving = controller_episode()
    n_raw = command.shape[0]
    raw = raw_episode(n_raw, command=command, ta_state=ta_state, ta_dir=ta_dir, moving=moving)
    labels = reference_labels(command, ta_state, ta_dir, moving)
    out = process_episode(raw, collided=False)
    n = n_raw - END_STEPS
    assert out["future_label"].shape == (n, N_FUTURE) and out["future_label"].dtype == np.int8
    for t in range(n):
        for i in range(N_FUTURE):
            assert out["future_label"][t, i] == labels[t + STEPS_PER_FUTURE * i], (t, i)
    # e.g. 2.0 s before the command at 300 the last future label already says left
    assert out["future_label"][300 - 100, N_FUTURE - 1] == LABEL_LEFT
    assert out["future_label"][300 - 100, 0] == LABEL_KEEP


def test_default_augmentation_labels_14_step0_samples_per_command():
    """The default window (the paper's 69,119 / 5,147 = 13.4 labelled samples per command, a little less than 14
    because some commands come at an episode's start): the command's step and the 13 before it, nothing while
    the controller signals. Hand-built: two accepted commands (left at 300,
    right at 700), one refused (right at 1000), one ignored during a lateral move (450), one at step 5."""
    command, ta_state, ta_dir, moving = controller_episode()
    raw = raw_episode(command.shape[0], command=command, ta_state=ta_state, ta_dir=ta_dir, moving=moving)
    label0 = process_episode(raw, collided=False)["future_label"][:, 0]
    np.testing.assert_array_equal(label0, reference_labels(command, ta_state, ta_dir, moving)[:label0.shape[0]])
    assert np.all(label0[300 - 13:301] == LABEL_LEFT) and label0[300 - 14] == LABEL_KEEP
    assert np.all(label0[301:361] == LABEL_KEEP)  # signalling: keep by default
    assert np.all(label0[700 - 13:701] == LABEL_RIGHT) and label0[700 - 14] == LABEL_KEEP
    assert np.all(label0[1000 - 13:1001] == LABEL_RIGHT) and label0[1001] == LABEL_KEEP
    assert np.all(label0[0:6] == LABEL_LEFT) and label0[6] == LABEL_KEEP  # clipped at the episode start
    # 14 labelled step-0 samples per full command (left 300, right 700 and 1000), 6 for the clipped one; the
    # command at 450 is inside a transition and labels 450 - 361 = 89 > 13 steps of it: none of its own
    assert int((label0 == LABEL_LEFT).sum()) == 14 + 6
    assert int((label0 == LABEL_RIGHT).sum()) == 14 + 14
    # a wider window and the signalling steps are parameters: docs/concepts/dataset.md gives 20 + 1 + 60 per command
    wide = process_episode(raw, collided=False, augment_steps=20, label_signalling=True)["future_label"][:, 0]
    assert int((wide[280:361] == LABEL_LEFT).sum()) == 21 + 60
    with pytest.raises(ValueError, match="augment_steps"):
        step_labels(command, ta_state, ta_dir, moving, augment_steps=-1)


# --------------------------------------------------------------------------- dropped steps
def test_kept_steps():
    assert kept_steps(1000, False) == 1000 - END_STEPS == 875
    assert kept_steps(1000, True) == 1000 - PRE_COLLISION_STEPS - END_STEPS == 625
    assert kept_steps(END_STEPS, False) == 0 and kept_steps(END_STEPS + 1, False) == 1
    assert kept_steps(PRE_COLLISION_STEPS + END_STEPS, True) == 0
    assert kept_steps(PRE_COLLISION_STEPS + END_STEPS + 1, True) == 1
    assert kept_steps(100, True) == 0 and kept_steps(10, False) == 0


@pytest.mark.parametrize("n_raw", [1000, 376, 375, 200])
def test_collision_episode_never_sees_the_dropped_steps(n_raw):
    keep_until = n_raw - PRE_COLLISION_STEPS  # steps keep_until .. n_raw - 1 are the 5 s before the collision
    speed = np.arange(n_raw, dtype=np.float64)  # speed = step index: identifies the future step exactly
    x = np.arange(n_raw, dtype=np.float64)
    command = np.full(n_raw, CMD_KEEP)
    moving = np.zeros(n_raw, bool)
    if keep_until > 0:
        # poison the dropped steps: a teleport, a huge speed, a lane change
        speed[keep_until:] = 1e4
        x[keep_until:] = 1e6
        command[keep_until] = CMD_LEFT
        moving[keep_until + 1:] = True
    raw = raw_episode(n_raw, x=x, y=np.zeros(n_raw), heading=np.zeros(n_raw), speed=speed, command=command,
                      moving=moving)
    out = process_episode(raw, collided=True)
    n = kept_steps(n_raw, True)
    assert n == max(0, n_raw - PRE_COLLISION_STEPS - END_STEPS)
    for name in RAW_COLUMNS:
        assert out[name].shape[0] == n
        np.testing.assert_array_equal(out[name], raw[name][:n])
    assert out["future_xy"].shape == (n, N_FUTURE, 2)
    if n == 0:
        return
    np.testing.assert_array_equal(out["step"], np.arange(n))
    assert out["future_speed"].max() < keep_until  # never the poisoned 1e4
    assert out["future_speed"][-1, -1] == keep_until - 1  # the last kept future is the step just before
    assert np.abs(out["future_xy"]).max() < keep_until
    assert np.all(out["future_label"] == LABEL_KEEP)
    # the same episode without a collision keeps all but the last 2.5 s, and then sees the last step
    clean = raw_episode(n_raw, x=np.arange(n_raw, dtype=float), speed=np.arange(n_raw, dtype=float))
    out = process_episode(clean, collided=False)
    assert out["step"].shape[0] == n_raw - END_STEPS
    assert out["future_speed"][-1, -1] == n_raw - 1


# --------------------------------------------------------------------------- reader on a real dataset
@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    """3 episodes of 400 steps, 2 episodes per shard: episode boundaries inside a shard and between shards."""
    root = tmp_path_factory.mktemp("process") / "data"
    config = CollectConfig(episodes=3, steps_per_episode=400, seed=4, episodes_per_shard=2)
    collect(root, config, n_envs=3, progress=False)
    return root


def test_history_rows_stay_inside_the_episode(small_dataset):
    ds = Dataset(small_dataset)
    assert len(ds.shard_names) == 2
    episode, step = ds.column("episode"), ds.column("step")
    n = len(ds)
    assert n == ds.episodes["samples"].sum() and len(np.unique(episode)) == 3
    # no collision in this fixture: every episode keeps 400 - 125 steps (the checks below rely on it)
    assert ds.episodes["samples"].tolist() == [400 - END_STEPS] * 3
    rows = np.arange(n)
    history, valid = ds.history_rows(rows)
    assert history.shape == valid.shape == (n, HISTORY_FRAMES) and valid.dtype == bool
    assert HISTORY_SPACING_STEPS == 50
    candidate = rows[:, None] - HISTORY_SPACING_STEPS * np.arange(HISTORY_FRAMES)[None, :]
    inside = candidate >= 0
    clipped = np.where(inside, candidate, 0)
    expected_valid = inside & (episode[clipped] == episode[rows][:, None])
    np.testing.assert_array_equal(valid, expected_valid)
    np.testing.assert_array_equal(history[valid], candidate[valid])
    # valid frames are the same episode, exactly 1 s, 2 s, ... earlier
    np.testing.assert_array_equal(episode[history], np.broadcast_to(episode[:, None], history.shape))
    np.testing.assert_array_equal((step[:, None] - step[history])[valid],
                                  (HISTORY_SPACING_STEPS * np.arange(HISTORY_FRAMES))[None, :].repeat(n, 0)[valid])
    # invalid frames point at a real row of the same episode (to be masked), and exist exactly before step 50k
    np.testing.assert_array_equal(valid, step[:, None] >= HISTORY_SPACING_STEPS * np.arange(HISTORY_FRAMES))
    assert np.all((history >= 0) & (history < n))
    # the first sample of every episode has only itself; both boundaries (inside and between shards) are seen
    starts = ds.episodes["start_row"]
    assert starts.tolist() == [0, int(ds.episodes["samples"][0]), int(ds.episodes["samples"][:2].sum())]
    for start in starts[1:]:
        assert valid[start].tolist() == [True] + [False] * (HISTORY_FRAMES - 1)
        assert valid[start - 1].all()  # the last sample of the previous episode (>= 250 steps long)
    # a subset of rows in arbitrary order gives the same answer
    pick = np.array([n - 1, 0, starts[2] + 260, starts[1] + 49, starts[1] + 50])
    sub_h, sub_v = ds.history_rows(pick)
    np.testing.assert_array_equal(sub_h, history[pick])
    np.testing.assert_array_equal(sub_v, valid[pick])
    assert sub_v[3].tolist() == [True] + [False] * 5 and sub_v[4].tolist() == [True, True] + [False] * 4
    # take() across shards equals the concatenated column
    np.testing.assert_array_equal(ds.take("ego_x", history), ds.column("ego_x")[history])


def direct_car_network(obj_x, obj_y, obj_lane_id):
    b = obj_x.shape[0]
    dist = np.zeros((b, N_OBJECTS + 1, N_OBJECTS + 1))
    mask = np.zeros((b, N_OBJECTS + 1, N_OBJECTS + 1), bool)
    for k in range(b):
        nodes = [(0.0, 0.0, True)] + [(float(obj_x[k, j]), float(obj_y[k, j]), obj_lane_id[k, j] > 0)
                                      for j in range(N_OBJECTS)]
        for i, (xi, yi, pi) in enumerate(nodes):
            for j, (xj, yj, pj) in enumerate(nodes):
                if pi and pj:
                    mask[k, i, j] = True
                    dist[k, i, j] = np.hypot(xi - xj, yi - yj)
    return dist, mask


def test_car_network_distances_and_mask(small_dataset, tmp_path):
    ds = Dataset(small_dataset)
    rows = np.arange(0, len(ds), 37)
    dist, mask = ds.car_network(rows)
    assert dist.shape == mask.shape == (rows.shape[0], N_OBJECTS + 1, N_OBJECTS + 1)
    assert dist.dtype == np.float32 and mask.dtype == bool
    lane = ds.take("obj_lane_id", rows)
    assert (lane > 0).any() and (lane == 0).any()  # both present and absent objects in the sample
    ref_dist, ref_mask = direct_car_network(ds.take("obj_x", rows), ds.take("obj_y", rows), lane)
    np.testing.assert_array_equal(mask, ref_mask)
    np.testing.assert_allclose(dist, ref_dist, rtol=1e-5, atol=1e-4)
    np.testing.assert_array_equal(dist, np.swapaxes(dist, 1, 2))
    assert np.all(np.diagonal(dist, axis1=1, axis2=2) == 0)
    assert mask[:, 0, 0].all() and np.all(dist[~mask] == 0)
    # the mask ignores absent objects whatever their slots hold: garbage in them changes nothing
    copy = tmp_path / "garbage"
    shutil.copytree(small_dataset, copy)
    for shard in ds.shard_names:
        folder = copy / "shards" / shard
        lane_id = np.load(folder / "obj_lane_id.npy")
        for name in ("obj_x", "obj_y"):
            values = np.load(folder / f"{name}.npy")
            values[lane_id == 0] = 1e6
            np.save(folder / f"{name}.npy", values)
    dist2, mask2 = Dataset(copy).car_network(rows)
    np.testing.assert_array_equal(mask2, mask)
    np.testing.assert_array_equal(dist2, dist)


def test_images_of_the_history(small_dataset, train_track):
    ds = Dataset(small_dataset)
    starts = ds.episodes["start_row"]
    rows = np.array([starts[1], starts[1] + 120, starts[0] + 270, starts[2] + 10])
    images = ds.images(rows, train_track)
    assert images.shape == (rows.shape[0], HISTORY_FRAMES, IMAGE_ROWS, IMAGE_COLS) == (4, 6, 100, 50)
    assert images.dtype == np.uint8
    history, valid = ds.history_rows(rows)
    assert (~valid).any() and valid.sum() > rows.shape[0]
    assert np.all(images[~valid] == 0)
    assert all(images[b, k].any() for b, k in zip(*np.nonzero(valid)))  # lanes under a valid frame
    # each valid frame is the image of its own row, rendered directly from the stored pose and objects
    flat = history[valid]
    direct = render_lane_images(
        train_track, ds.take("ego_x", flat), ds.take("ego_y", flat), ds.take("ego_heading", flat),
        ds.take("obj_x", flat), ds.take("obj_y", flat), ds.take("obj_length", flat),
        ds.take("obj_lane_id", flat) > 0, threads=1)
    np.testing.assert_array_equal(images[valid], direct)
    # frames of different times differ (the ego moved), and out= is filled
    assert not np.array_equal(images[2, 0], images[2, 5])
    out = np.full(images.shape, 255, np.uint8)
    assert ds.images(rows, train_track, out=out) is out
    np.testing.assert_array_equal(out, images)
