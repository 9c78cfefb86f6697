"""Planner data pipeline: samples, normalisation, masks, the episode split, class weights, sampler, metrics."""

import numpy as np
import pytest
import torch

from hwysim.dataset.reader import HISTORY_SPACING_STEPS, Dataset
from hwysim.errors import ConfigError
from helpers import track as load_track  # built once per session
from planner.data import EpochBatchSampler, PlannerData, class_counts, make_loader, split_episodes
from planner.losses import bezier_points, bezier_times, inverse_frequency_weights
from planner.metrics import MetricAccumulator, classification_metrics
from planner.normalise import N_FEATURES, Normaliser, feature_names, image_lut, lane_change_status

@pytest.fixture(scope="module")
def tiny(planner_tiny_dataset):
    ds = Dataset(planner_tiny_dataset)
    split = split_episodes(ds, 0.25)
    norm = Normaliser.fit(ds, split.train_rows)
    return ds, split, norm, load_track(ds.config["track"])


def test_shapes_and_dtypes(tiny):
    ds, split, norm, track = tiny
    data = PlannerData(ds, split.train_rows, norm, track)
    sample = data[300]
    expected = {"objects": ((6, 106), torch.float32), "frame_mask": ((6,), torch.bool),
                "object_mask": ((6, 20), torch.bool), "images": ((6, 100, 50), torch.float32),
                "lane_change": ((5,), torch.int64), "speed": ((5,), torch.float32),
                "future_points": ((5, 2), torch.float32), "car_network": ((21, 21), torch.float32),
                "car_network_mask": ((21, 21), torch.bool), "row": ((), torch.int64)}
    for key, (shape, dtype) in expected.items():
        assert tuple(sample[key].shape) == shape, key
        assert sample[key].dtype == dtype, key
    assert 0.0 <= float(sample["images"].min()) and float(sample["images"].max()) <= 1.0
    assert float(sample["images"].max()) > 0.0
    batch = data[np.arange(5)]
    assert tuple(batch["objects"].shape) == (5, 6, 106) and tuple(batch["images"].shape) == (5, 6, 100, 50)
    assert PlannerData(ds, split.train_rows, norm, track, image_dtype="uint8")[3]["images"].dtype == torch.uint8
    for value in batch.values():
        assert torch.all(torch.isfinite(value.float()))


def test_float32_images_come_in_channels_last_with_the_lookup_tables_values(tiny):
    """The CPU fp32 trainer's images: the image encoder's channels_last layout, made in the loader's one pass."""
    ds, split, norm, track = tiny
    idx = np.arange(0, 1200, 97)
    images = PlannerData(ds, split.train_rows, norm, track)[idx]["images"]  # (B, 6, 100, 50)
    raw = PlannerData(ds, split.train_rows, norm, track, image_dtype="uint8")[idx]["images"]
    assert images.dtype == torch.float32 and images.is_contiguous(memory_format=torch.channels_last)
    assert not images.is_contiguous()  # the layout, not a copy of it
    assert torch.equal(images, torch.from_numpy(norm.images(raw.numpy())))


def test_batched_path_equals_per_sample_path(tiny):
    ds, split, norm, track = tiny
    data = PlannerData(ds, split.train_rows, norm, track)
    idx = [0, 7, 480, 1000]
    batch = data[idx]
    for b, i in enumerate(idx):
        single = data[i]
        for key in batch:
            assert torch.equal(batch[key][b], single[key]), key
    loader = make_loader(data, EpochBatchSampler(len(data), 16, seed=3, limit=2))
    batches = list(loader)
    assert len(batches) == 2 and batches[0]["objects"].shape[0] == 16


def test_normalisation_applied_and_invertible(tiny):
    ds, split, norm, track = tiny
    data = PlannerData(ds, split.train_rows, norm, track)
    position = 400  # 400 samples into the first training episode: all 6 frames exist
    sample = data[position]
    row = int(sample["row"])
    assert bool(sample["frame_mask"].all())
    raw = sample["objects"].numpy() * norm.object_std + norm.object_mean  # (6, 106), invalid cells garbage
    for k in range(6):
        r = row - k * HISTORY_SPACING_STEPS
        assert raw[k, 0] == pytest.approx(float(ds.take("ego_speed", [r])[0]), abs=1e-3)
        assert raw[k, 1] == pytest.approx(float(ds.take("speed_limit", [r])[0]), abs=1e-3)
        assert raw[k, 2] == pytest.approx(float(ds.take("lane_id", [r])[0]), abs=1e-4)
        present = ds.take("obj_lane_id", [r])[0] > 0
        assert np.array_equal(sample["object_mask"][k].numpy(), present)
        for slot in np.flatnonzero(present):
            assert raw[k, 6 + 5 * slot + 1] == pytest.approx(float(ds.take("obj_x", [r])[0, slot]), abs=1e-3)
            assert raw[k, 6 + 5 * slot + 2] == pytest.approx(float(ds.take("obj_y", [r])[0, slot]), abs=1e-3)
    speed = sample["speed"].numpy() * norm.speed_std + norm.speed_mean  # default target: the expert's set speed
    start = int(ds.episode_start_of_row[row])
    last = start + int(ds.episodes["samples"][list(ds.episodes["start_row"]).index(start)]) - 1
    set_rows = [min(row + 25 * k, last) for k in range(5)]  # t, t+0.5 s, ... t+2.0 s, clamped to the episode
    assert set_rows[-1] == last  # this row is near its episode's end: the clamp is exercised
    np.testing.assert_allclose(speed, ds.take("set_speed", set_rows), atol=1e-3)
    future = PlannerData(ds, split.train_rows, norm, track, speed_target="future")[position]["speed"].numpy()
    np.testing.assert_allclose(future * norm.speed_std + norm.speed_mean, ds.take("future_speed", [row])[0],
                               atol=1e-3)
    np.testing.assert_allclose(sample["future_points"].numpy() * norm.points_scale, ds.take("future_xy", [row])[0],
                               atol=1e-3)
    # normalised features are O(1) on the training split; the scales are stored and round-trip exactly
    batch = data[np.arange(0, len(data), 7)]
    valid = batch["objects"] != 0
    assert float(batch["objects"][valid].abs().mean()) < 3.0
    again = Normaliser.from_dict(norm.to_dict())
    assert np.array_equal(again.object_mean, norm.object_mean) and np.array_equal(again.lut, norm.lut)
    assert len(norm.to_dict()["object_mean"]) == N_FEATURES == len(feature_names())
    # vehicle statistics are shared by the 20 slots
    assert np.all(norm.object_mean[6::5] == norm.object_mean[6])


def test_masks_absent_vehicles_and_frames_before_the_episode(tiny):
    ds, split, norm, track = tiny
    data = PlannerData(ds, split.train_rows, norm, track)
    starts = ds.episode_start_of_row[split.train_rows]
    first = int(np.flatnonzero(split.train_rows == starts)[0])  # an episode's first sample
    sample = data[first]
    assert sample["frame_mask"].tolist() == [True, False, False, False, False, False]
    assert torch.all(sample["objects"][1:] == 0) and torch.all(sample["images"][1:] == 0)
    assert not sample["object_mask"][1:].any()
    later = data[first + 2 * HISTORY_SPACING_STEPS]  # 2 s into the episode: frames t, t-1, t-2 exist
    assert later["frame_mask"].tolist() == [True, True, True, False, False, False]
    assert torch.all(later["images"][3:] == 0) and float(later["images"][2].max()) > 0
    # absent vehicle slots: masked, zero features, masked car-network rows
    batch = data[np.arange(0, len(data), 5)]
    absent = ~batch["object_mask"] & batch["frame_mask"][:, :, None]  # (B, 6, 20)
    assert absent.any(), "the tiny dataset should have empty object slots"
    vehicles = batch["objects"][:, :, 6:].reshape(-1, 6, 20, 5)
    assert torch.all(vehicles[absent] == 0)
    node_valid = batch["car_network_mask"][:, 0, :]  # (B, 21): ego row
    assert torch.equal(node_valid[:, 1:], batch["object_mask"][:, 0])
    assert torch.all(batch["car_network"][~batch["car_network_mask"]] == 0)


def test_lane_change_status_sign():
    assert lane_change_status(np.array([0, 3, 3, 2]), np.array([1, 1, 2, 0])).tolist() == [0.0, 3.0, -3.0, 0.0]
    lut = image_lut()
    assert lut[0] == 0 and lut[1] == pytest.approx(0.1) and lut[3] == pytest.approx(0.3)
    assert lut[254] == pytest.approx(0.8) and lut[255] == 1.0 and lut.min() >= 0 and lut.max() <= 1


def test_split_is_by_episode_and_deterministic(tiny):
    ds = tiny[0]
    split = split_episodes(ds, 0.25)
    again = split_episodes(ds, 0.25)
    assert np.array_equal(split.val_episodes, again.val_episodes)
    assert len(split.val_episodes) == 1 and len(split.train_episodes) == 3
    assert not set(split.val_episodes.tolist()) & set(split.train_episodes.tolist())
    episode = ds.column("episode")
    assert set(episode[split.val_rows].tolist()) == set(split.val_episodes.tolist())
    assert set(episode[split.train_rows].tolist()) == set(split.train_episodes.tolist())
    assert split.train_rows.size + split.val_rows.size == len(ds)
    assert not np.intersect1d(split.train_rows, split.val_rows).size
    none = split_episodes(ds, 0.0)
    assert none.val_rows.size == 0 and none.train_rows.size == len(ds)
    with pytest.raises(ConfigError):
        split_episodes(ds, 0.9)  # would leave no training episode
    with pytest.raises(ConfigError):
        split_episodes(ds, 1.5)


def test_class_weights_finite_and_larger_for_rarer_classes(tiny):
    ds, split, _, _ = tiny
    counts = class_counts(ds, split.train_rows)
    labels = ds.take("future_label", split.train_rows)
    assert np.array_equal(counts, np.bincount(labels.ravel().astype(np.int64), minlength=4))
    weights = inverse_frequency_weights(counts)
    assert torch.all(torch.isfinite(weights))
    present = np.flatnonzero(counts > 0)
    assert present.size >= 3
    for a in present:
        for b in present:
            if counts[a] < counts[b]:
                assert weights[a] > weights[b]


def test_sampler_deterministic_and_split_by_rank():
    s = EpochBatchSampler(103, 10, seed=5)
    s.set_epoch(2)
    first = [list(b) for b in s]
    s.set_epoch(2)
    assert [list(b) for b in s] == first
    s.set_epoch(3)
    assert [list(b) for b in s] != first
    assert sorted(i for b in first for i in b) == list(range(103))
    s.set_epoch(2, start_batch=4)
    assert [list(b) for b in s] == first[4:] and len(s) == len(first) - 4
    ranks = [EpochBatchSampler(103, 10, seed=5, rank=r, world_size=3) for r in range(3)]
    for r in ranks:
        r.set_epoch(2)
    lists = [[list(b) for b in r] for r in ranks]
    assert len({len(x) for x in lists}) == 1  # equal step counts for DDP
    covered = {i for x in lists for b in x for i in b}
    assert covered == set(range(103))
    assert lists[0][0] == first[0] and lists[1][0] == first[1]
    dropped = EpochBatchSampler(103, 10, seed=5, drop_last=True)
    assert all(len(b) == 10 for b in dropped) and len(dropped) == 10


def test_metrics_by_hand():
    confusion = torch.tensor([[8, 1, 0, 1], [1, 2, 0, 0], [0, 0, 0, 0], [0, 0, 1, 1]])
    m = classification_metrics(confusion, "lc")
    assert m["lc_accuracy"] == pytest.approx(11 / 15)
    assert m["lc_recall_keep"] == pytest.approx(0.8) and m["lc_recall_left"] == pytest.approx(2 / 3)
    assert m["lc_recall_right"] is None and m["lc_recall_transition"] == pytest.approx(0.5)
    assert m["lc_precision_keep"] == pytest.approx(8 / 9) and m["lc_precision_left"] == pytest.approx(2 / 3)
    assert m["lc_precision_right"] == 0.0 and m["lc_precision_transition"] == pytest.approx(0.5)
    f1 = [2 * 8 / (10 + 9), 2 * 2 / (3 + 3), 0.0, 2 * 1 / (2 + 2)]  # right: predicted once, never true
    assert m["lc_macro_f1"] == pytest.approx(sum(f1) / 4)


def test_metric_units_ade_fde_speed(tiny):
    norm = tiny[2]
    B = 3
    line = torch.tensor([[i * 10.0, 0.0] for i in range(1, 5)]).expand(B, 4, 2)  # C_k = (10 k, 0) m
    points = bezier_points(line, bezier_times(5))  # exactly on the curve: (8, 16, ..., 40) m
    targets = {"lane_change": torch.zeros(B, 5, dtype=torch.long),
               "speed": torch.as_tensor(norm.speed(np.full((B, 5), 20.0))),
               "future_points": torch.as_tensor(norm.points(points.numpy())),
               "car_network": torch.zeros(B, 21, 21), "car_network_mask": torch.zeros(B, 21, 21, dtype=torch.bool)}
    outputs = {"lane_change": torch.zeros(B, 5, 4), "speed": torch.as_tensor(norm.speed(np.full((B, 5), 21.5))),
               "bezier": torch.as_tensor(norm.points((line + torch.tensor([0.0, 3.0])).numpy())),
               "car_network": torch.zeros(B, 21, 21)}
    acc = MetricAccumulator(norm)
    acc.update(outputs, targets)
    m = acc.compute()
    # C1..C4 moved 3 m left, C0 fixed at the origin: the curve moves by 3 (1 - (1 - t)^4) to the left
    t = np.arange(1, 6) / 5
    assert m["ade"] == pytest.approx(float(np.mean(3 * (1 - (1 - t) ** 4))), abs=1e-3)
    assert m["fde"] == pytest.approx(3.0, abs=1e-3)
    assert m["speed_mae"] == pytest.approx(1.5, abs=1e-3) and m["speed0_mae"] == pytest.approx(1.5, abs=1e-3)
    assert m["lc_accuracy"] == 1.0 and m["lc0_accuracy"] == 1.0 and m["car_network_mae"] is None


def test_workers_give_the_same_batches(tiny):
    ds, split, norm, track = tiny
    data = PlannerData(ds, split.train_rows, norm, track)
    sampler = EpochBatchSampler(len(data), 8, seed=1, limit=3)
    sampler.set_epoch(4)
    serial = list(make_loader(data, sampler, workers=0))
    parallel = list(make_loader(data, sampler, workers=2))
    assert len(serial) == len(parallel) == 3
    for a, b in zip(serial, parallel):
        for key in a:
            assert torch.equal(a[key], b[key]), key
