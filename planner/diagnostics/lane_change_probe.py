"""How far step-0 lane-change macro-F1 can go from one frame of the planner's inputs: the probe behind the
README's analysis of the macro-F1 target.

    python -m planner.diagnostics.lane_change_probe --data DATA [--features raw|lanes|lanes+timer] [--steps 24000]
                                         [--batch-size 1024] [--train-every 4] [--val-every 2] [--seed 0]

It trains a plain MLP classifier on the step-0 lane-change label of `hwysim train`'s split of DATA (the same
validation episodes at --val-fraction 0.1, the same macro-F1 of planner/metrics.py) with inverse-frequency
class weights as the trainer's, counted on the probe's own training samples' step-0 labels (on the README's
abl/data400: keep / left / right / transition 0.31 / 40.80 / 41.23 / 1.41; the trainer's, over all 5 future
steps of every training sample: 0.31 / 40.73 / 41.52 / 1.41). The classifier has 3 hidden layers (512, 512,
256, GELU) and is trained by Adam (lr 1e-3, cosine decay to 0 over --steps) on batches of --batch-size drawn
with replacement from every --train-every-th training sample. Four times during training it prints the
macro-F1 on every --val-every-th validation sample, at the argmax (what the trainer reports) and at
argmax(log p - t log w) for t = 0.5 and 0.75 (planner/diagnostics/diagnose.py offline's decision sweep).

Features, all of the current frame (t) only, each standardised on the training samples:
  raw          the planner's 106 object-list features (planner/normalise.py: the ego tuple and the 20 nearest
               vehicles' speed, x, y, lane ID, length)
  lanes        the same object list summarised per lane: for the lanes r = -1 (right), 0 (own), +1 (left), +2
               relative to the ego's, the nearest vehicle ahead (x > 0) and behind (x <= 0): its distance from
               the ego's centre to its near bumper [m] (100 m when absent), its speed [m/s] (the limit ahead /
               0 behind when absent), and whether it is there; then the ego tuple (speed, limit, lane ID, left /
               right lane available, Travel Assist status)
  lanes+timer  lanes plus the one input of the expert the planner never has: the time since the expert's
               previous command [s], capped at 12 s (its lane changes wait min_time_between_changes = 10 s)
All three also get the Travel Assist status (planner/normalise.py's lane_change_status) of the 5 history
frames t-1 ... t-5 s, as the planner sees it (0 before the episode start).

Deterministic by --seed (torch with 2 threads).
"""
from __future__ import annotations

import argparse
import time

import numpy as np

import hwysim  # noqa: F401  (first: hwysim's OpenMP set-up before torch, as the CLI does)
import torch

from expert.rule_based import ExpertParams
from hwysim.errors import ConfigError
from planner.data import split_episodes
from planner.metrics import classification_metrics
from planner.normalise import OBJECT_COLUMNS, lane_change_status, object_features
from planner.torch_threads import restore_mkl_thread_choice
from planner.train import open_dataset

RELATIVE_LANES = (-1, 0, 1, 2)  # right, own, left, second left
ABSENT_DISTANCE_M = 100.0  # the object list's range
TIMER_CAP_S = 12.0
HISTORY_FRAMES = 5  # t-1 ... t-5 s
HISTORY_SPACING_STEPS = 50  # 1 s at 50 Hz
STEP_S = 0.02
DECISION_OFFSETS = (0.0, 0.5, 0.75)  # t in argmax(log p - t log w)
VAL_FRACTION = 0.1  # hwysim train's default


def lane_neighbours(lane_id, obj_lane_id, obj_x, obj_speed, obj_length, speed_limit) -> np.ndarray:
    """(n, 6 x len(RELATIVE_LANES)) float32: per relative lane [ahead distance m, ahead speed m/s, behind distance m,
    behind speed m/s, ahead present, behind present] of the nearest vehicle ahead and behind (module docstring).

    lane_id (n,), speed_limit (n,); obj_* (n, K) from the object list (obj_lane_id 0 = no object)."""
    n = lane_id.shape[0]
    rows = np.arange(n)
    lane = lane_id.astype(np.int64)[:, None]  # (n, 1)
    object_lane = obj_lane_id.astype(np.int64)  # (n, K)
    out = []
    for r in RELATIVE_LANES:
        in_lane = (object_lane == lane + r) & (object_lane > 0)  # (n, K)
        ahead, behind = in_lane & (obj_x > 0), in_lane & (obj_x <= 0)
        k_ahead = np.where(ahead, obj_x, np.inf).argmin(1)  # (n,) nearest ahead
        k_behind = np.where(behind, -obj_x, np.inf).argmin(1)
        has_ahead, has_behind = ahead.any(1), behind.any(1)
        out += [np.where(has_ahead, obj_x[rows, k_ahead] - 0.5 * obj_length[rows, k_ahead], ABSENT_DISTANCE_M),
                np.where(has_ahead, obj_speed[rows, k_ahead], speed_limit),
                np.where(has_behind, -obj_x[rows, k_behind] - 0.5 * obj_length[rows, k_behind], ABSENT_DISTANCE_M),
                np.where(has_behind, obj_speed[rows, k_behind], 0.0),
                has_ahead, has_behind]
    return np.stack(out, axis=1).astype(np.float32)


def steps_since_previous_command(episode, step, command, rows) -> np.ndarray:
    """(n,) float64 steps from the previous command (left or right) of each row's episode to the row; inf where
    none came before. A command at the row itself does not count (the expert's timer when it decides there)."""
    issued = np.flatnonzero(command != 0)  # rows in order; an episode's rows are contiguous
    k = np.searchsorted(issued, rows, side="left") - 1
    previous = issued[np.maximum(k, 0)]
    same = (k >= 0) & (episode[previous] == episode[rows])
    return np.where(same, (step[rows] - step[previous]).astype(np.float64), np.inf)


def history_status(dataset, rows) -> np.ndarray:
    """(n, 5) float32 Travel Assist status at t-1 ... t-5 s (0 where that frame is before the episode start)."""

    episode = dataset.column("episode")
    out = np.zeros((rows.size, HISTORY_FRAMES), np.float32)
    for k in range(1, HISTORY_FRAMES + 1):
        earlier = np.maximum(rows - HISTORY_SPACING_STEPS * k, 0)
        inside = (rows - HISTORY_SPACING_STEPS * k >= 0) & (episode[earlier] == episode[rows])
        status = lane_change_status(dataset.take("ta_state", earlier), dataset.take("ta_dir", earlier))
        out[:, k - 1] = np.where(inside, status, 0.0)
    return out


def probe_features(dataset, rows, features: str) -> np.ndarray:
    """(n, F) float32 inputs of the probe for dataset rows (module docstring)."""

    columns = {name: dataset.take(name, rows) for name in OBJECT_COLUMNS}
    parts = [history_status(dataset, rows)]
    if features == "raw":
        parts.insert(0, object_features(columns)[0])
    else:
        ego = np.stack([columns["ego_speed"], columns["speed_limit"], columns["lane_id"], columns["left_available"],
                        columns["right_available"], lane_change_status(columns["ta_state"], columns["ta_dir"])],
                       axis=1).astype(np.float32)
        parts += [ego, lane_neighbours(columns["lane_id"], columns["obj_lane_id"], columns["obj_x"],
                                       columns["obj_speed"], columns["obj_length"], columns["speed_limit"])]
        if features == "lanes+timer":
            steps = steps_since_previous_command(dataset.column("episode"), dataset.column("step"),
                                                 dataset.column("command"), rows)
            parts.append(np.minimum(steps * STEP_S, TIMER_CAP_S)[:, None].astype(np.float32))
    return np.concatenate(parts, axis=1)


def probe(data: str, features: str = "lanes", steps: int = 24_000, batch_size: int = 1024, train_every: int = 4,
          val_every: int = 2, seed: int = 0, reports: int = 4) -> dict:

    torch.set_num_threads(2)
    restore_mkl_thread_choice()  # MKL picks its threads per call again (planner/torch_threads.py)
    torch.manual_seed(seed)
    started = time.perf_counter()
    dataset = open_dataset(data)
    split = split_episodes(dataset, VAL_FRACTION)
    train_rows, val_rows = split.train_rows[::train_every], split.val_rows[::val_every]
    x_train, x_val = probe_features(dataset, train_rows, features), probe_features(dataset, val_rows, features)
    mean, std = x_train.mean(0), x_train.std(0) + 1e-6
    x_train = torch.from_numpy((x_train - mean) / std)  # (N, F)
    x_val = torch.from_numpy((x_val - mean) / std)
    y_train = torch.from_numpy(dataset.take("future_label", train_rows)[:, 0].astype(np.int64))  # (N,)
    y_val = torch.from_numpy(dataset.take("future_label", val_rows)[:, 0].astype(np.int64))
    counts = torch.bincount(y_train, minlength=4).double()
    weights = (counts.sum() / (4 * counts.clamp(min=1))).float()  # inverse frequency (module docstring)
    print(f"{features}: {x_train.shape[1]} features, {len(x_train):,} training / {len(x_val):,} validation samples, "
          f"class weights {', '.join(f'{w:.2f}' for w in weights.tolist())}", flush=True)
    width = x_train.shape[1]
    net = torch.nn.Sequential(torch.nn.Linear(width, 512), torch.nn.GELU(), torch.nn.Linear(512, 512),
                              torch.nn.GELU(), torch.nn.Linear(512, 256), torch.nn.GELU(), torch.nn.Linear(256, 4))
    optimiser = torch.optim.Adam(net.parameters(), lr=1e-3)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, steps)
    generator = torch.Generator().manual_seed(seed)

    def evaluate() -> dict:
        with torch.no_grad():
            log_p = torch.cat([torch.log_softmax(net(x_val[i:i + 65536]), -1) for i in range(0, len(x_val), 65536)])
        out = {}
        for t in DECISION_OFFSETS:
            pred = (log_p - t * torch.log(weights)).argmax(1)
            m = classification_metrics(torch.bincount(y_val * 4 + pred, minlength=16).view(4, 4), "lc0")
            out[t] = {key: m[f"lc0_{key}"] or 0.0 for key in ("macro_f1", "precision_left", "recall_left",
                                                             "precision_right", "recall_right")}
        return out

    history = []
    for step in range(1, steps + 1):
        index = torch.randint(0, len(x_train), (batch_size,), generator=generator)
        loss = torch.nn.functional.cross_entropy(net(x_train[index]), y_train[index], weight=weights)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        schedule.step()
        if step % max(1, steps // reports) == 0 or step == steps:
            scores = evaluate()
            history.append({"step": step, "samples_seen": step * batch_size, "scores": scores})
            print(f"  step {step:,} ({step * batch_size / 1e6:.1f} M samples seen): "
                  + "; ".join(f"t {t:g}: macro-F1 {s['macro_f1']:.3f} (P/R left {s['precision_left']:.3f} / "
                              f"{s['recall_left']:.3f}, right {s['precision_right']:.3f} / {s['recall_right']:.3f})"
                              for t, s in scores.items()) + f"  [{time.perf_counter() - started:.0f} s]", flush=True)
    return {"features": features, "n_features": width, "history": history}


def cooldown_bound_share(data: str) -> dict:
    """Share of the expert's commands (after a first one in the episode) issued within 5 steps after its
    10 s wait between changes ran out: their timing is the expert's hidden timer's."""

    dataset = open_dataset(data)
    episode, step, command = dataset.column("episode"), dataset.column("step"), dataset.column("command")
    issued = np.flatnonzero(command != 0)
    since = steps_since_previous_command(episode, step, command, issued)
    wait = ExpertParams().min_time_between_changes / STEP_S
    after = np.isfinite(since)
    bound = after & (since <= wait + 5)
    return {"commands": int(issued.size), "with_previous": int(after.sum()), "cooldown_bound": int(bound.sum()),
            "left_bound": int((bound & (command[issued] == 1)).sum()), "left": int((command[issued] == 1).sum())}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m planner.diagnostics.lane_change_probe",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--features", choices=("raw", "lanes", "lanes+timer"), default="lanes")
    parser.add_argument("--steps", type=int, default=24_000)
    parser.add_argument("--batch-size", type=int, default=1024)
    parser.add_argument("--train-every", type=int, default=4)
    parser.add_argument("--val-every", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    for name in ("steps", "batch_size", "train_every", "val_every"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be at least 1, got {getattr(args, name)}")

    try:
        share = cooldown_bound_share(args.data)
    except ConfigError as error:  # no such dataset, a damaged one: one line, exit 2, as the CLI does
        parser.exit(2, f"{parser.prog}: error: {error}\n")
    print(f"{args.data}: {share['commands']:,} commands; of the {share['with_previous']:,} after a first one, "
          f"{share['cooldown_bound']:,} ({share['cooldown_bound'] / max(share['with_previous'], 1):.0%}) within 5 "
          f"steps of the expert's 10 s wait running out ({share['left_bound']:,} of the {share['left']:,} left "
          f"commands)", flush=True)
    result = probe(args.data, args.features, args.steps, args.batch_size, args.train_every, args.val_every,
                   args.seed)
    result["cooldown"] = share
    return result


if __name__ == "__main__":
    main()
