"""Train a PPO agent on hwysim's native vector environment and compare it with random and keep-lane driving.

    python examples/train_ppo.py --minutes 15 --out ppo-run          # the full run (2 cores: ~15 min)
    python examples/train_ppo.py --iterations 2 --envs 8 --rollout 16 --eval-episodes 4 --out /tmp/x   # smoke

A compact PPO in torch (clipped objective, GAE, one MLP actor and one MLP critic, learning rate annealed
to 0 over the budget of iterations or minutes, whichever runs out first): no well-kept RL library
takes Gymnasium's native VectorEnv as it is (stable-baselines3 wants its own VecEnv of single envs).
Environment: HighwayVectorEnv, discrete meta-actions, ego tuple + object list, one decision every 0.5 s,
60 s episodes at 5-25 veh/km, SAME_STEP autoreset (a truncated episode is bootstrapped from its final
observation's value). Evaluation: the same `--eval-episodes` held-out episodes (seed 10,000 + seed) for the
three policies (mean return and each reward term per episode); random = uniform meta-actions, keep-lane = IDLE (set speed at the limit, never a lane
change), PPO = the greedy action.

Writes OUT/curve.csv (iteration, env steps, seconds, mean training return of the episodes ended in the
iteration, held-out PPO return where evaluated), OUT/summary.json and OUT/policy.pt (torch state dicts,
load with torch.load(weights_only=True)).
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from hwysim.gym import EnvConfig, HighwayVectorEnv

IDLE = 1
N_ACTIONS = 5
EVAL_SEED_OFFSET = 10_000
TERMS = ("progress_m", "speed_error_m", "keep_right_s", "right_passes", "lane_changes")  # reward terms (infos)
# ego tuple fields used (EGO_FIELDS minus the track-specific world pose) and their scales
EGO_USED = np.array([0, 1, 2, 3, 4, 5, 6, 7, 11])
EGO_SCALE = np.array([30.0, 30.0, 3.0, 1.0, 1.0, 6.0, 2.0, 5.0, 30.0], np.float32)
OBJ_SCALE = np.array([30.0, 100.0, 10.0, 3.0, 10.0], np.float32)  # speed, x, y, lane id, length
N_FEATURES = len(EGO_USED) + 20 * 5 + 20


def features(obs: dict) -> torch.Tensor:
    """(E, N_FEATURES) float32: scaled ego fields, object list relative to the ego's speed and lane, mask."""
    ego = obs["ego"][:, EGO_USED] / EGO_SCALE
    objects = obs["objects"].copy()
    objects[..., 0] -= obs["ego"][:, None, 0]  # relative speed
    objects[..., 3] -= obs["ego"][:, None, 2]  # relative lane
    mask = obs["objects_mask"].astype(np.float32)
    objects = objects / OBJ_SCALE * mask[..., None]
    return torch.from_numpy(np.concatenate([ego, objects.reshape(len(ego), -1), mask], axis=1).astype(np.float32))


def mlp(out: int, hidden: int = 128) -> nn.Sequential:
    return nn.Sequential(nn.Linear(N_FEATURES, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(),
                         nn.Linear(hidden, out))


def make_envs(n: int, args, mode: str) -> HighwayVectorEnv:
    config = EnvConfig(decision_period_s=args.decision_period, episode_s=args.episode_s, density_min=5.0,
                       density_max=25.0)
    return HighwayVectorEnv(n, config, autoreset_mode=mode)


def evaluate(args, act) -> dict:
    """Mean and std of the episode return over the held-out episodes; act(obs) -> (E,) actions."""
    envs = make_envs(args.eval_episodes, args, "Disabled")
    obs, _ = envs.reset(seed=EVAL_SEED_OFFSET + args.seed)
    returns = np.zeros(envs.num_envs)
    terms = {key: np.zeros(envs.num_envs) for key in TERMS}
    done = np.zeros(envs.num_envs, bool)
    collisions = 0
    while not done.all():
        obs, reward, terminated, truncated, infos = envs.step(act(obs))
        returns += np.where(done, 0.0, reward)
        for key in TERMS:
            terms[key] += np.where(done, 0.0, infos[key])
        collisions += int((terminated & ~done & (infos["collision_kind"] > 0)).sum())
        done |= terminated | truncated
    envs.close()
    return {"mean": float(returns.mean()), "std": float(returns.std()), "episodes": int(returns.size),
            "collisions": collisions, **{f"{key}_per_episode": float(v.mean()) for key, v in terms.items()}}


def baselines(args) -> dict:
    rng = np.random.default_rng(args.seed)
    return {"random": evaluate(args, lambda obs: rng.integers(0, N_ACTIONS, len(obs["ego"]))),
            "keep_lane": evaluate(args, lambda obs: np.full(len(obs["ego"]), IDLE))}


def train(args) -> dict:
    torch.manual_seed(args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    actor, critic = mlp(N_ACTIONS), mlp(1)
    optimiser = torch.optim.Adam(list(actor.parameters()) + list(critic.parameters()), lr=args.lr)
    envs = make_envs(args.envs, args, "SameStep")
    obs, _ = envs.reset(seed=args.seed)
    x = features(obs)
    e, t_len = args.envs, args.rollout
    episode_return = np.zeros(e)
    rows, start, env_steps = [], time.perf_counter(), 0

    def greedy(o):
        with torch.no_grad():
            return actor(features(o)).argmax(dim=1).numpy()

    for iteration in range(1, args.iterations + 1):
        xs = torch.zeros(t_len, e, N_FEATURES)
        actions = torch.zeros(t_len, e, dtype=torch.long)
        logps, values, rewards, dones = (torch.zeros(t_len, e) for _ in range(4))
        finished = []
        for t in range(t_len):
            with torch.no_grad():
                dist = torch.distributions.Categorical(logits=actor(x))
                a = dist.sample()
                xs[t], actions[t], logps[t], values[t] = x, a, dist.log_prob(a), critic(x)[:, 0]
            obs, reward, terminated, truncated, infos = envs.step(a.numpy())
            reward = reward.copy()
            episode_return += reward
            if truncated.any():  # bootstrap a cut-off episode from its final observation
                ids = np.flatnonzero(truncated)
                final = {k: np.stack([infos["final_obs"][i][k] for i in ids]) for k in obs}
                with torch.no_grad():
                    reward[ids] += args.gamma * critic(features(final))[:, 0].numpy()
            ended = terminated | truncated
            finished += episode_return[ended].tolist()
            episode_return[ended] = 0.0
            rewards[t], dones[t] = torch.from_numpy(reward).float(), torch.from_numpy(ended).float()
            x = features(obs)
        env_steps += t_len * e
        progress = max(iteration / args.iterations, (time.perf_counter() - start) / (60.0 * args.minutes))
        for group in optimiser.param_groups:  # learning rate annealed linearly to 0 over the budget
            group["lr"] = args.lr * max(1.0 - progress, 0.0)
        with torch.no_grad():
            next_value = critic(x)[:, 0]
        advantages = torch.zeros(t_len, e)
        gae = torch.zeros(e)
        for t in reversed(range(t_len)):
            nxt = next_value if t == t_len - 1 else values[t + 1]
            delta = rewards[t] + args.gamma * nxt * (1 - dones[t]) - values[t]
            gae = delta + args.gamma * args.lam * (1 - dones[t]) * gae
            advantages[t] = gae
        returns = (advantages + values).reshape(-1)
        flat_x, flat_a, flat_logp = xs.reshape(-1, N_FEATURES), actions.reshape(-1), logps.reshape(-1)
        flat_adv = advantages.reshape(-1)
        flat_adv = (flat_adv - flat_adv.mean()) / (flat_adv.std() + 1e-8)
        n = flat_x.shape[0]
        for _ in range(args.epochs):
            for idx in torch.randperm(n).split(max(1, n // args.minibatches)):
                dist = torch.distributions.Categorical(logits=actor(flat_x[idx]))
                ratio = torch.exp(dist.log_prob(flat_a[idx]) - flat_logp[idx])
                adv = flat_adv[idx]
                policy_loss = -torch.min(ratio * adv, ratio.clamp(1 - args.clip, 1 + args.clip) * adv).mean()
                value_loss = 0.5 * (critic(flat_x[idx])[:, 0] - returns[idx]).pow(2).mean()
                loss = policy_loss + args.value_coef * value_loss - args.entropy_coef * dist.entropy().mean()
                optimiser.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(list(actor.parameters()) + list(critic.parameters()), 0.5)
                optimiser.step()
        elapsed = time.perf_counter() - start
        last = iteration == args.iterations or elapsed > 60.0 * args.minutes
        held_out = evaluate(args, greedy)["mean"] if (iteration % args.eval_every == 0 or last) else None
        rows.append({"iteration": iteration, "env_steps": env_steps, "seconds": round(elapsed, 1),
                     "train_return": float(np.mean(finished)) if finished else None, "eval_return": held_out})
        print(json.dumps(rows[-1]), flush=True)
        if last:
            break
    envs.close()
    _write_csv(out / "curve.csv", rows)
    tmp = out / "policy.pt.tmp"
    torch.save({"actor": actor.state_dict(), "critic": critic.state_dict()}, tmp)
    os.replace(tmp, out / "policy.pt")
    final = evaluate(args, greedy)
    return {"ppo": final, "env_steps": env_steps, "train_seconds": rows[-1]["seconds"], "iterations": len(rows)}


def _write_csv(path: Path, rows: list[dict]) -> None:
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="ppo-run")
    p.add_argument("--minutes", type=float, default=15.0, help="wall-clock training budget")
    p.add_argument("--iterations", type=int, default=10_000)
    p.add_argument("--envs", type=int, default=64)
    p.add_argument("--rollout", type=int, default=64, help="decisions per environment per iteration")
    p.add_argument("--decision-period", type=float, default=0.5)
    p.add_argument("--episode-s", type=float, default=60.0)
    p.add_argument("--eval-episodes", type=int, default=32)
    p.add_argument("--eval-every", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--lam", type=float, default=0.95)
    p.add_argument("--clip", type=float, default=0.2)
    p.add_argument("--epochs", type=int, default=4)
    p.add_argument("--minibatches", type=int, default=4)
    p.add_argument("--value-coef", type=float, default=0.5)
    p.add_argument("--entropy-coef", type=float, default=0.01)
    return p.parse_args(argv)


def main(argv=None) -> dict:
    args = parse(argv)
    summary = {**baselines(args)}
    print(json.dumps({"baselines": summary}), flush=True)
    summary.update(train(args))
    summary["config"] = vars(args)
    path = Path(args.out) / "summary.json"
    path.with_suffix(".tmp").write_text(json.dumps(summary, indent=2))
    os.replace(path.with_suffix(".tmp"), path)
    print(json.dumps({k: summary[k] for k in ("random", "keep_lane", "ppo", "env_steps")}), flush=True)
    return summary


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
