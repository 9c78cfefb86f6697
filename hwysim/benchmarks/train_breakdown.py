"""Where a planner training step's time goes on this CPU, part by part, and where a learned policy's decision's does.

    python -m hwysim.benchmarks.train_breakdown [--preset small] [--model swap_aux] [--batch-size 256]
                                                [--precision fp32] [--steps 5] [--data DIR]

Training step (`breakdown_train_step`): one step as `hwysim train --workers 0` runs it (planner/train_loop.py),
timed in parts with time.perf_counter and no change to the model:
    loader: image rendering    Dataset.images (6 lane-ID images per sample, one render call per batch)
    loader: image LUT + layout Normaliser.images_channels_last (uint8 -> float32 channels_last; fp32 on a CPU)
    loader: the rest           history rows, object features, targets and collation
    to tensors                 to_device: the inputs as the model reads them (bf16 images, channels_last)
    forward: image encoder     forward pre-/post-hooks on the image encoder
    forward: embed + torso     from the encoder's end to the final LayerNorm's start (the trunk for mlp)
    forward: neck + heads      the rest of the forward pass
    losses                     planner_loss
    backward: losses, heads, neck   from backward() to the gradient of the torso's output
    backward: torso            to the gradient of the first block's input (the trunk's for mlp)
    backward: image encoder    to the end of backward() (the embedding's few element-wise ops included)
    optimizer                  zero_grad, the learning rate and Adam's step
The parts are consecutive intervals of one clock (the loader's three nested in the loader's), so they sum to the
step's wall time; the Python between two timed calls and the hooks' own cost count to the part around them.
The backward boundaries are tensor hooks on the forward's intermediate outputs. On a CPU torch's autograd engine
runs one thread and, among the ready nodes, the one created last first, so the heads and the neck finish before
the torso starts and the torso before the image encoder (created first in the forward pass) starts: the three
backward parts partition the backward pass (a part that came out negative would show that this order did not
hold). Each part is the median over `steps` steps after `warmup`. "samples/s" is batch / median step (loader
included, as with --workers 0); "model samples/s" leaves the loader and the tensors out, as `hwysim bench`'s
train_samples_per_s_* keys do.

Decision (`breakdown_eval_decisions`): the small model deciding every step for 150 environments as
`hwysim bench`'s eval_policy_decisions_per_s_small runs it, with ModelPolicy's own steps timed by wrapping them on
the instance: storing the observation (and the decision layer's observation), rendering (frame 0 rendered, the 6
images gathered and normalised), the network's forward pass, the decision layer, and the rest (history gather,
object features and normalisation -> model inputs, outputs -> commands and Bezier points).
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from hwysim.benchmarks.host import cpu_model_name
from hwysim.benchmarks.training import _bench_data
from hwysim.benchmarks.workloads import EVAL_BENCH_ENVS, planner_fixture
from hwysim.dataset.reader import Dataset
from hwysim.errors import ConfigError
from hwysim.observe import Observer
from hwysim.sim import BatchSim
from hwysim.track import load_track
from planner.cpu_memory import keep_freed_memory
from planner.data import EpochBatchSampler, make_loader
from planner.losses import planner_loss
from planner.model import PRESETS, VARIANTS, Planner, make_config
from planner.normalise import Normaliser
from planner.policy import ModelPolicy
from planner.precision import PRECISIONS, check_precision, forward, prepare_model
from planner.train_loop import make_optimizer, to_device, training_image_dtype

__all__ = ["TRAIN_PARTS", "DECISION_PARTS", "breakdown_train_step", "breakdown_eval_decisions"]

# (key, label) of each part of a training step, in the step's order; the keys name `hwysim bench`'s
# train_step_ms_<key>_small_cpu figures
TRAIN_PARTS = (
    ("loader_render", "loader: image rendering"),
    ("loader_image_lut", "loader: image LUT + layout"),
    ("loader_rest", "loader: the rest"),
    ("to_tensors", "to tensors"),
    ("forward_image_encoder", "forward: image encoder"),
    ("forward_torso", "forward: embed + torso"),
    ("forward_heads", "forward: neck + heads"),
    ("losses", "losses"),
    ("backward_heads", "backward: losses, heads, neck"),
    ("backward_torso", "backward: torso"),
    ("backward_image_encoder", "backward: image encoder"),
    ("optimizer", "optimizer (zero_grad + Adam)"),
)
DECISION_PARTS = (
    ("store", "store observation"),
    ("inputs", "history -> model inputs, outputs"),
    ("render", "rendering + image gather"),
    ("forward", "forward"),
    ("decision", "decision layer"),
)


class _Timed:
    """Wraps a callable and adds each call's seconds to `seconds` (a list the caller empties per step)."""

    def __init__(self, fn):
        self.fn, self.seconds = fn, []

    def __call__(self, *args, **kwargs):
        t0 = time.perf_counter()
        try:
            return self.fn(*args, **kwargs)
        finally:
            self.seconds.append(time.perf_counter() - t0)

    def take(self) -> float:
        total, self.seconds = sum(self.seconds), []
        return total


class _StepMarks:
    """perf_counter timestamps at the boundaries of the model's forward and backward passes, from hooks."""

    def __init__(self, model: Planner):
        self.marks: dict[str, float] = {}
        self.handles = []
        is_mlp = model.cfg.variant == "mlp"
        encoder = model.image_encoder
        self.handles.append(encoder.register_forward_pre_hook(lambda m, a: self._mark("encoder_start")))
        self.handles.append(encoder.register_forward_hook(lambda m, a, o: self._mark("encoder_end")))
        # the torso's output: the final LayerNorm's input (the trunk's output, the heads' input, for mlp)
        if is_mlp:
            self.handles.append(model.trunk.register_forward_pre_hook(self._torso_input))
            self.handles.append(model.trunk.register_forward_hook(self._torso_output_module))
        else:
            self.handles.append(model.blocks[0].register_forward_pre_hook(self._torso_input))
            self.handles.append(model.final_norm.register_forward_pre_hook(self._torso_output))

    def _mark(self, name: str) -> None:
        self.marks[name] = time.perf_counter()

    def _grad_mark(self, name: str, tensor: torch.Tensor) -> None:
        if tensor.requires_grad:
            tensor.register_hook(lambda grad: self._mark(name))

    def _torso_input(self, module, args) -> None:
        self._grad_mark("backward_torso_end", args[0])

    def _torso_output(self, module, args) -> None:
        self._mark("torso_end")
        self._grad_mark("backward_heads_end", args[0])

    def _torso_output_module(self, module, args, output) -> None:
        self._torso_output(module, (output,))

    def remove(self) -> None:
        for handle in self.handles:
            handle.remove()


def breakdown_train_step(data_dir, preset: str = "small", variant: str = "swap_aux", batch_size: int = 256,
                         precision: str = "fp32", steps: int = 5, warmup: int = 2, seed: int = 0) -> dict:
    """Per-part seconds of `warmup + steps` CPU training steps (module docstring); medians of the last `steps`.

    Returns {"parts_s": {key: median s}, "per_step": [{key: s} per timed step], "step_s": median wall s,
    "step_walls_s": [...], "samples_per_s", "model_samples_per_s", "batch_size", ...}.
    """
    if preset not in PRESETS:
        raise ConfigError(f"unknown --preset {preset!r}; allowed: {', '.join(PRESETS)}")
    if variant not in VARIANTS:
        raise ConfigError(f"unknown --model {variant!r}; allowed: {', '.join(VARIANTS)}")
    if batch_size < 1 or steps < 1 or warmup < 0:
        raise ConfigError("--batch-size and --steps must be >= 1, --warmup >= 0")
    device = torch.device("cpu")
    check_precision(precision, device)
    keep_freed_memory()  # as `hwysim train` runs on a CPU
    data = _bench_data(data_dir, training_image_dtype(device, precision))
    if len(data) < batch_size:
        raise ConfigError(f"{data_dir}: {len(data)} samples, fewer than --batch-size {batch_size}")
    torch.manual_seed(seed)
    model = prepare_model(Planner(make_config(variant, preset)), device)
    model.train()
    optimizer = make_optimizer(model, 1e-4)
    weights = torch.ones(4)
    dataset, normaliser = data.dataset, data.normaliser
    render, lut = _Timed(dataset.images), _Timed(normaliser.images_channels_last)
    dataset.images, normaliser.images_channels_last = render, lut  # instance attributes: this run's objects only
    marks = _StepMarks(model)
    sampler = EpochBatchSampler(len(data), batch_size, seed=seed, drop_last=True)
    iterator, epoch = iter(make_loader(data, sampler)), 0
    per_step, walls = [], []
    try:
        for i in range(warmup + steps):
            marks.marks.clear()
            render.take(), lut.take()
            t0 = time.perf_counter()
            try:
                batch = next(iterator)
            except StopIteration:
                epoch += 1
                sampler.set_epoch(epoch)
                iterator = iter(make_loader(data, sampler))
                t0 = time.perf_counter()
                batch = next(iterator)
            t_loaded = time.perf_counter()
            inputs, targets = to_device(batch, device, normaliser, precision)
            t_forward = time.perf_counter()
            outputs = forward(model, inputs, precision, device)
            t_losses = time.perf_counter()
            losses = planner_loss(outputs, targets, variant, weights, normaliser.points_scale)
            t_zero = time.perf_counter()
            optimizer.zero_grad(set_to_none=True)
            t_backward = time.perf_counter()
            losses["total"].backward()
            t_step = time.perf_counter()
            for group in optimizer.param_groups:
                group["lr"] = 1e-4
            optimizer.step()
            t_end = time.perf_counter()
            m = marks.marks
            rendered, lutted = render.take(), lut.take()
            parts = {
                "loader_render": rendered,
                "loader_image_lut": lutted,
                "loader_rest": (t_loaded - t0) - rendered - lutted,
                "to_tensors": t_forward - t_loaded,
                "forward_image_encoder": m["encoder_end"] - m["encoder_start"],
                "forward_torso": m["torso_end"] - m["encoder_end"],
                "forward_heads": t_losses - m["torso_end"],
                "losses": t_zero - t_losses,
                "backward_heads": m["backward_heads_end"] - t_backward,
                "backward_torso": m["backward_torso_end"] - m["backward_heads_end"],
                "backward_image_encoder": t_step - m["backward_torso_end"],
                "optimizer": (t_backward - t_zero) + (t_end - t_step),
            }
            parts["forward_image_encoder"] += m["encoder_start"] - t_forward  # model(**inputs)'s input checks
            if i >= warmup:
                per_step.append(parts)
                walls.append(t_end - t0)
    finally:
        marks.remove()
        del dataset.images, normaliser.images_channels_last
    medians = {key: statistics.median(step[key] for step in per_step) for key, _ in TRAIN_PARTS}
    step_s = statistics.median(walls)
    model_s = statistics.median(sum(step[k] for k in step if not k.startswith(("loader", "to_tensors")))
                                for step in per_step)
    return {"preset": preset, "variant": variant, "precision": precision, "batch_size": batch_size,
            "steps": steps, "parts_s": medians, "per_step": per_step, "step_walls_s": walls, "step_s": step_s,
            "samples_per_s": batch_size / step_s, "model_samples_per_s": batch_size / model_s}


def breakdown_eval_decisions(model, normaliser, steps: int = 20, n_envs: int = EVAL_BENCH_ENVS,
                             warmup: int = 2) -> dict:
    """Per-part seconds of a ModelPolicy deciding every step for `n_envs` environments (module docstring).

    The same workload as hwysim/benchmarks/workloads.measure_eval_decisions_per_s. Returns {"parts_s": {key:
    median s per act() call}, "per_step": [...], "act_s": median s, "decisions_per_s"}.
    """
    sim = BatchSim(load_track("eval"), n_envs, max_density_per_km=15.0)
    sim.reset(np.arange(n_envs), 15.0)
    observer = Observer(sim)
    policy = ModelPolicy(model, normaliser, sim, decision_period=sim.params.dt)  # decide every step
    policy.reset(np.arange(n_envs))
    store, observe = _Timed(policy._store), _Timed(policy.decision.observe)
    render, network, decide = _Timed(policy._frame_images), _Timed(policy.network), _Timed(policy.decision.decide)
    policy._store, policy.decision.observe, policy._frame_images = store, observe, render
    policy.network, policy.decision.decide = network, decide
    per_step, acts = [], []
    for step in range(warmup + steps):
        obs = observer.observe()
        t0 = time.perf_counter()
        cmd_lane, cmd_speed = policy.act(obs)
        act_s = time.perf_counter() - t0
        parts = {"store": store.take() + observe.take(), "render": render.take(), "forward": network.take(),
                 "decision": decide.take()}
        # the rest of act(): in _decide between the timed calls (history gather, features, outputs)
        parts["inputs"] = act_s - sum(parts.values())
        if step >= warmup:
            per_step.append(parts)
            acts.append(act_s)
        sim.step(cmd_lane, cmd_speed)
    medians = {key: statistics.median(step[key] for step in per_step) for key, _ in DECISION_PARTS}
    act_s = statistics.median(acts)
    return {"n_envs": n_envs, "steps": steps, "parts_s": medians, "per_step": per_step, "act_walls_s": acts,
            "act_s": act_s, "decisions_per_s": n_envs / act_s}


def _table(title: str, labels, parts_s: dict, total_s: float, scale: float = 1e3, unit: str = "ms") -> str:
    width = max(len(label) for _, label in labels)
    lines = [title, f"{'part':<{width}}  {unit:>8}  {'%':>6}"]
    for key, label in labels:
        lines.append(f"{label:<{width}}  {parts_s[key] * scale:8.2f}  {100 * parts_s[key] / total_s:6.1f}")
    lines.append(f"{'sum of medians':<{width}}  {sum(parts_s.values()) * scale:8.2f}  "
                 f"{100 * sum(parts_s.values()) / total_s:6.1f}")
    lines.append(f"{'step (median wall)':<{width}}  {total_s * scale:8.2f}  {100.0:6.1f}")
    return "\n".join(lines)


def train_table(result: dict) -> str:
    title = (f"training step: {result['variant']} ({result['preset']} preset), batch {result['batch_size']}, "
             f"{result['precision']}, {torch.get_num_threads()} torch thread(s), median of {result['steps']} steps")
    return (_table(title, TRAIN_PARTS, result["parts_s"], result["step_s"])
            + f"\nsamples/s {result['samples_per_s']:,.0f} (loader included, --workers 0); model samples/s "
              f"{result['model_samples_per_s']:,.0f} (forward, losses, backward, optimizer)")


def decision_table(result: dict) -> str:
    title = (f"decisions: small swap_aux, {result['n_envs']} environments deciding every step, median of "
             f"{result['steps']} steps")
    return (_table(title, DECISION_PARTS, result["parts_s"], result["act_s"])
            + f"\ndecisions/s {result['decisions_per_s']:,.0f}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hwysim.benchmarks.train_breakdown", description=__doc__.split(
        "\n")[0])
    parser.add_argument("--preset", default="small", choices=PRESETS)
    parser.add_argument("--model", default="swap_aux", choices=VARIANTS)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--precision", default="fp32", choices=PRECISIONS)
    parser.add_argument("--steps", type=int, default=5, help="timed steps (after --warmup)")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--decision-steps", type=int, default=20, help="timed decision steps; 0: none")
    parser.add_argument("--data", type=Path, default=None,
                        help="a hwysim dataset; default: a small one collected into a temporary folder")
    args = parser.parse_args(argv)
    print(f"cpu: {cpu_model_name()}, torch {torch.__version__}, capability "
          f"{torch.backends.cpu.get_cpu_capability()}, {torch.get_num_threads()} thread(s)")
    try:
        with tempfile.TemporaryDirectory(prefix="hwysim-train-breakdown-") as tmp:
            data = args.data
            normaliser, model = None, None
            if data is None:
                data = Path(tmp) / "data"
                normaliser, model = planner_fixture(data)
            result = breakdown_train_step(data, args.preset, args.model, args.batch_size, args.precision,
                                          args.steps, args.warmup)
            print(train_table(result))
            if args.decision_steps > 0:
                if model is None:
                    dataset = Dataset(data)
                    normaliser = Normaliser.fit(dataset, np.arange(len(dataset)))
                    torch.manual_seed(0)
                    model = Planner(make_config("swap_aux", "small"))
                print()
                print(decision_table(breakdown_eval_decisions(model, normaliser, steps=args.decision_steps)))
    except ConfigError as error:
        print(f"train_breakdown: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
