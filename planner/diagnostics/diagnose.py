"""Why a trained planner misses the rules targets: two diagnostics behind the README's ablation analysis.

    python -m planner.diagnostics.diagnose right-passes --checkpoint RUN/best.pt [--density 25] [--episodes 50]
                                        [--seed 0] [--max-steps 20000]
    python -m planner.diagnostics.diagnose offline --checkpoint RUN/best.pt --data DATA [--val-batches 100]

right-passes  drives the model on `hwysim eval`'s episodes of one density (the same ids and seed) with the
              rule-based expert deciding beside it on the same states at every step (its decisions are not
              used), and prints, for every right pass (hwysim/rules.py), how far the model's set speed was
              above the expert's over the 5 s before it; then that excess over all steps. --checkpoint expert
              drives the expert itself (its excess is 0 by construction: a check of the diagnostic).
offline       the checkpoint's validation split, in the trainer's validation order: the step-0 lane-change
              confusion with per-class precision / recall / F1; how far the false left / right calls lie
              from the next command of that direction; macro-F1 when the decision subtracts t x log(class
              weight) from the log-probabilities (t = 0: the trainer's argmax, t = 1: the unweighted
              posterior); the step-0 set-speed error where the expert holds its no-passing-on-the-right cap
              (approximately: set speed >= 1 m/s below the limit and within 3 m/s of the slowest left-lane
              vehicle ahead within 100 m) against everywhere else.
"""
from __future__ import annotations

import argparse

import numpy as np

import hwysim  # noqa: F401  (first: hwysim's OpenMP set-up before torch, as the CLI does)
import torch

from expert.rule_based import ExpertPolicy
from hwysim.eval_protocol import evaluation_specs, make_policy
from hwysim.observe import Observer
from hwysim.params import SimParams
from hwysim.rollout import Sink, run_episodes
from hwysim.rules import C_RIGHT_PASSES, RuleCounter
from hwysim.sim import BatchSim
from hwysim.state import CMD_LEFT, CMD_RIGHT, EGO, F_V
from hwysim.track import load_track
from planner.checkpoint import load_planner
from planner.data import EpochBatchSampler, PlannerData, make_loader, split_episodes
from planner.metrics import CLASS_NAMES, classification_metrics
from planner.precision import forward
from planner.train import VAL_ORDER_SEED, _to_device, open_dataset, training_image_dtype

HISTORY_STEPS = 250  # 5 s at 50 Hz before a right pass
CAP_BELOW_LIMIT_MPS = 1.0
CAP_NEAR_LEFT_LEADER_MPS = 3.0
LEFT_LEADER_RANGE_M = 100.0


def right_passes(checkpoint: str, density: float, episodes: int, seed: int, max_steps: int = 20_000) -> dict:
    specs = evaluation_specs([density], episodes)
    sim = BatchSim(load_track("eval"), len(specs), max_density_per_km=max(density, 1.0),
                   params=SimParams(max_steps=max_steps))
    policy, label = make_policy(checkpoint, sim, 0.1, "cpu")

    class ShadowExpert(Sink):
        def __init__(self):
            self.rules, self.expert = RuleCounter(sim), ExpertPolicy(sim)
            self.excess = np.zeros((sim.n_envs, HISTORY_STEPS))  # [m/s] model - expert set speed, a ring
            self.seen = np.zeros(sim.n_envs, np.int64)
            self.passes: list[tuple[float, np.ndarray]] = []  # (ego speed [m/s], excess over the last 5 s)
            self.excess_sum, self.steps = 0.0, 0

        def episode_started(self, sim, env, spec):
            self.rules.start([env])
            self.expert.reset([env])
            self.seen[env] = 0

        def before_step(self, sim, obs, cmd_lane, cmd_speed, running, steps):
            _, expert_speed = self.expert.act()
            excess = cmd_speed[running] - expert_speed[running]
            self.excess[running, self.seen[running] % HISTORY_STEPS] = excess
            self.seen[running] += 1
            self.excess_sum += float(excess.sum())
            self.steps += running.size

        def after_step(self, sim, running, steps):
            before = self.rules.counts[:, C_RIGHT_PASSES].copy()
            self.rules.step(running)
            for env in np.flatnonzero(self.rules.counts[:, C_RIGHT_PASSES] > before):
                n = min(int(self.seen[env]), HISTORY_STEPS)
                order = (self.seen[env] - n + np.arange(n)) % HISTORY_STEPS
                self.passes.append((float(sim.state.vehicle_f[env, F_V, EGO]), self.excess[env, order].copy()))

    shadow = ShadowExpert()
    run_episodes(sim, Observer(sim), policy, specs, seed, [shadow])
    print(f"{label}, {density:g} veh/km, {episodes} episodes: {len(shadow.passes)} right passes "
          f"({len(shadow.passes) / episodes:.2f} per episode)")
    for speed, excess in shadow.passes:
        print(f"  ego {speed:5.1f} m/s   model - expert set speed over the 5 s before: mean {excess.mean():+.2f}, "
              f"max {excess.max():+.2f}, at the pass {excess[-1]:+.2f} m/s")
    if shadow.passes:
        print(f"  median of the means: {np.median([e.mean() for _, e in shadow.passes]):+.2f} m/s")
    mean_excess = shadow.excess_sum / max(shadow.steps, 1)
    print(f"  all steps: model - expert set speed {mean_excess:+.2f} m/s on average")
    return {"label": label, "passes": shadow.passes, "mean_excess_mps": mean_excess, "steps": shadow.steps}


def _next_command_steps(dataset, rows: np.ndarray, command: int) -> np.ndarray:
    """(n,) steps from each row to the next `command` of its episode (inf where none follows)."""
    episode, step = dataset.column("episode"), dataset.column("step")
    issued = np.flatnonzero(dataset.column("command") == command)  # rows in order; an episode's rows are contiguous
    if issued.size == 0:
        return np.full(rows.shape, np.inf)
    k = np.searchsorted(issued, rows, side="left")
    found = k < issued.size
    target = issued[np.minimum(k, issued.size - 1)]
    same = found & (episode[target] == episode[rows])
    return np.where(same, step[target].astype(np.float64) - step[rows], np.inf)


def offline(checkpoint: str, data: str, val_batches: int) -> dict:
    model, normaliser, ck = load_planner(checkpoint)
    settings = ck["train_config"]
    precision = settings.get("precision", "fp32")
    dataset = open_dataset(data)
    split = split_episodes(dataset, float(settings["val_fraction"]))
    if [int(e) for e in ck["split"]["val_episodes"]] != [int(e) for e in split.val_episodes]:
        raise SystemExit(f"{data} is not the dataset {checkpoint} was trained on (other validation episodes)")
    device = torch.device("cpu")
    val = PlannerData(dataset, split.val_rows, normaliser, load_track(dataset.config.get("track", "train")),
                      training_image_dtype(device, precision), settings.get("speed_target", "set"))
    sampler = EpochBatchSampler(len(val), 256, seed=VAL_ORDER_SEED, shuffle=True, pad=False, limit=val_batches)
    log_p, truth, speed_pred, speed_true, rows = [], [], [], [], []
    with torch.no_grad():
        for batch in make_loader(val, sampler):
            inputs, targets = _to_device(batch, device, normaliser, precision)
            out = forward(model, inputs, precision, device)
            log_p.append(torch.log_softmax(out["lane_change"][:, 0], dim=-1).numpy())  # (B, 4)
            truth.append(targets["lane_change"][:, 0].numpy())
            speed_pred.append(normaliser.speed_to_ms(out["speed"][:, 0]).numpy())  # (B,) [m/s]
            speed_true.append(normaliser.speed_to_ms(targets["speed"][:, 0]).numpy())
            rows.append(batch["row"].numpy())
    log_p, truth, rows = np.concatenate(log_p), np.concatenate(truth), np.concatenate(rows)
    set_speed = np.concatenate(speed_true)  # (n,) [m/s] the target: the expert's set speed (speed target "set")
    speed_error = np.concatenate(speed_pred) - set_speed  # (n,) [m/s]
    weights = np.asarray(ck["class_weights"], np.float64)
    C = len(CLASS_NAMES)

    def scores(pred):
        """(confusion (C, C), precision (C,), recall (C,), F1 (C,), macro-F1), from planner.metrics' definitions."""
        confusion = np.zeros((C, C), np.int64)
        np.add.at(confusion, (truth, pred), 1)
        m = classification_metrics(torch.from_numpy(confusion), "lc0")
        precision_c = np.array([m[f"lc0_precision_{name}"] or 0.0 for name in CLASS_NAMES])
        recall_c = np.array([m[f"lc0_recall_{name}"] or 0.0 for name in CLASS_NAMES])
        f1 = 2 * precision_c * recall_c / np.maximum(precision_c + recall_c, 1e-12)
        return confusion, precision_c, recall_c, f1, m["lc0_macro_f1"]

    pred = log_p.argmax(1)
    confusion, precision_c, recall_c, f1, macro = scores(pred)
    print(f"{checkpoint}: {truth.size:,} validation samples (step 0), rows = truth, columns = prediction")
    print("  (macro-F1 over the classes present in the targets or the predictions, as the trainer reports it)")
    print("            " + " ".join(f"{name:>10s}" for name in CLASS_NAMES) + "   precision  recall     F1")
    for c, name in enumerate(CLASS_NAMES):
        print(f"  {name:10s}" + " ".join(f"{v:10d}" for v in confusion[c])
              + f"   {precision_c[c]:9.3f} {recall_c[c]:7.3f} {f1[c]:6.3f}")
    print(f"  macro-F1 {macro:.3f}; keep samples called a change: {1 - recall_c[0]:.1%}")
    for c, command in ((1, CMD_LEFT), (2, CMD_RIGHT)):
        false_calls = rows[(pred == c) & (truth == 0)]
        if false_calls.size:
            ahead = _next_command_steps(dataset, false_calls, command) * SimParams().dt  # [s]
            print(f"  false {CLASS_NAMES[c]} calls: {false_calls.size:,}; the next {CLASS_NAMES[c]} command within "
                  + ", ".join(f"{s:g} s: {np.mean(ahead <= s):.0%}" for s in (0.5, 2, 5, 20)))
    print("  decision argmax(log p - t log w), t: macro-F1 (left F1, right F1)")
    for t in (0.0, 0.25, 0.5, 0.75, 1.0):
        _, _, _, f1_t, macro_t = scores((log_p - t * np.log(weights)).argmax(1))
        print(f"    {t:4.2f}: {macro_t:.3f} ({f1_t[1]:.3f}, {f1_t[2]:.3f})")
    limit = dataset.take("speed_limit", rows)
    lane = dataset.take("lane_id", rows)[:, None]
    ahead_left = ((dataset.take("obj_lane_id", rows) > lane) & (dataset.take("obj_x", rows) > 0)
                  & (dataset.take("obj_x", rows) < LEFT_LEADER_RANGE_M))  # (n, 20)
    slowest_left = np.where(ahead_left, dataset.take("obj_speed", rows), np.inf).min(1)  # (n,) [m/s]
    capped = ((set_speed < limit - CAP_BELOW_LIMIT_MPS) & (slowest_left < limit - CAP_BELOW_LIMIT_MPS)
              & (np.abs(set_speed - slowest_left) < CAP_NEAR_LEFT_LEADER_MPS))
    print("  step-0 set-speed error (model - target) [m/s]:")
    for name, mask in (("cap held", capped), ("elsewhere", ~capped)):
        e = speed_error[mask]
        if e.size:
            print(f"    {name:9s} {mask.mean():6.1%} of samples: mean {e.mean():+.2f}, MAE {np.abs(e).mean():.2f}, "
                  f"> +1 m/s on {np.mean(e > 1):.0%}")
    return {"confusion": confusion, "macro_f1": float(macro), "speed0_mae": float(np.abs(speed_error).mean()),
            "cap_held_share": float(capped.mean())}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m planner.diagnostics.diagnose", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="what", required=True)
    p = sub.add_parser("right-passes", help="closed loop, with the expert deciding beside the model")
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--density", type=float, default=25.0, help="veh/km (default 25)")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=0, help="hwysim eval's --seed (default 0)")
    p.add_argument("--max-steps", type=int, default=20_000, help="step budget per episode (default 20,000)")
    p = sub.add_parser("offline", help="the validation split: lane-change confusion and the set-speed bias")
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True, help="the dataset the checkpoint was trained on")
    p.add_argument("--val-batches", type=int, default=100, help="validation batches of 256 (default 100)")
    args = parser.parse_args(argv)
    if args.what == "right-passes":
        return right_passes(args.checkpoint, args.density, args.episodes, args.seed, args.max_steps)
    return offline(args.checkpoint, args.data, args.val_batches)


if __name__ == "__main__":
    main()
