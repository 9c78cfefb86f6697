"""Calibrating a model's lane-change rate in closed loop: the bias on its change logits that brings its lane
changes to the expert's, found on a training track (never the evaluation track).

    hwysim calibrate --checkpoint RUN/best.pt --out DIR [--track train] [--episodes 10] [--target-ratio 1.0]

Why closed loop: the decision layer's bias (planner/decision.py, part 1) sets how often a model asks for a
change, and the rate that results depends on the model (a bias of -1 brings one model to the expert's rate and
halves another's). Offline, on the expert's recorded states, a request changes nothing, so the model asks again
and again and the rate says little; in closed loop a granted request changes what the model sees next.

The search. The same episodes (hwysim.eval_protocol, the `hwysim eval` protocol on the given track) are driven by
the expert once and by the model under each candidate bias b (the same b on the left and the right logit, every
other part of the layer as given). The ratio r(b) = the model's lane changes (left + right, all densities
pooled) / the expert's rises with b. If r(0) > target, the search keeps a bracket [low, high] with
r(low) <= target < r(high), starting from [min_bias, 0], and halves it `rounds` times; the answer is the
bracket's low end, the largest bias measured to meet the target. If even r(min_bias) > target, min_bias is the
answer and `reached` is False. If r(0) <= target, b = 0 unless max_bias > 0 (`--max-bias`; default 0, so a bias
never raises the rate): then the same halving over [0, max_bias] finds the largest bias measured to stay at or
under the target (max_bias itself if r(max_bias) <= target), for a layer whose rate is below the target at
b = 0 (a long hold can put it there). Every candidate's figures are kept, so
the trade-off (failed requests, time to finish, right passes) is in the result, not only the rate.

Several holds (`--decision-hold 5,15`): the hold sets when a call is sent (a model that calls early wants a
longer one: docs/results/decisions.md), and its best value differs between models. Each hold is calibrated as
above on the same episodes (the expert is driven once), and the hold kept is the one whose calibrated bias
has the lowest time to finish relative to the expert's at its worst density (the largest ratio of the two
over the densities: the evaluation's target is at most the expert's time at every density), among those that
reached the target (all of them if none did); equal ratios go to fewer failed requests. The result is the
kept hold's, with every hold's search under "holds".
"""
from __future__ import annotations

from dataclasses import replace

from hwysim.errors import ConfigError
from hwysim.eval_protocol import evaluate_policies

MEASURES = ("lane_changes", "ta_failures", "time_to_finish_s", "right_passes", "keep_right_violation_share",
            "completed", "ego_fault")


def _per_density(result: dict, label: str) -> dict:
    """{density: {measure: episodes' mean}} of one policy row set of evaluate_policies' JSON."""
    rows = {}
    for s in result["summary"]:
        if s["policy"] != label:
            continue
        mean = {key: (None if s[key]["mean"] is None else float(s[key]["mean"]))
                for key in ("left_lane_changes", "right_lane_changes", *MEASURES[1:])}
        rows[f"{s['density']:g}"] = {"lane_changes": mean["left_lane_changes"] + mean["right_lane_changes"],
                                     **{k: mean[k] for k in MEASURES[1:]}}
    return rows


def mean_over_densities(per_density: dict, measure: str) -> float | None:
    """One measure per episode averaged over the densities (every density has the same episode count); None if
    a density has none (time to finish where no episode finished)."""
    values = [row[measure] for row in per_density.values()]
    return None if any(v is None for v in values) else sum(values) / len(values)


def pooled_lane_changes(per_density: dict) -> float:
    """Lane changes per episode averaged over the densities."""
    return mean_over_densities(per_density, "lane_changes")


class Calibration:
    """Runs the episodes once per policy; `measure(bias)` is one candidate (cached by bias)."""

    def __init__(self, track, checkpoint: str, base, densities, episodes: int, seed: int, max_steps: int,
                 decision_period: float = 0.1, expert: dict | None = None):
        """expert: the expert's {density: measures} on these episodes when already driven (another hold)."""
        self.track, self.checkpoint, self.base = track, checkpoint, base
        self.densities, self.episodes, self.seed, self.max_steps = list(densities), episodes, seed, max_steps
        self.decision_period = decision_period
        self.n_envs = len(self.densities) * episodes  # every episode at once
        self.expert = _per_density(self._run("expert", None), "expert") if expert is None else expert
        self.expert_lane_changes = pooled_lane_changes(self.expert)
        if self.expert_lane_changes <= 0.0:
            raise ConfigError(f"the expert changed no lane in these {self.n_envs} episode(s) on {track.name}: "
                              f"no rate to match; use more episodes, longer ones or higher densities")
        self.candidates: dict[float, dict] = {}

    def _run(self, policy: str, decision) -> dict:
        return evaluate_policies(self.track, [policy], self.densities, self.episodes, self.seed, self.max_steps,
                                 self.n_envs, decision_period=self.decision_period, decision=decision,
                                 progress=False)["json"]

    def measure(self, bias: float) -> dict:
        bias = float(bias)
        if bias not in self.candidates:
            settings = replace(self.base, bias_left=bias, bias_right=bias)
            result = self._run(f"model={self.checkpoint}", settings)
            per_density = _per_density(result, "model")
            lane_changes = pooled_lane_changes(per_density)
            ratio = lane_changes / self.expert_lane_changes
            self.candidates[bias] = {"bias": bias, "lane_changes": lane_changes, "ratio": ratio,
                                     "densities": per_density}
        return self.candidates[bias]


def search_bias(ratio_at, target_ratio: float = 1.0, min_bias: float = -3.0, rounds: int = 5,
                max_bias: float = 0.0) -> tuple[float, bool]:
    """(bias, reached) of the module docstring's search; ratio_at(bias) -> the model's lane changes / the expert's.
    Measures 0 first, then min_bias (or max_bias, when the rate at 0 is at or under the target and max_bias > 0),
    then `rounds` midpoints of the bracket."""
    if not min_bias < 0.0:
        raise ValueError(f"min_bias must be negative, got {min_bias}")
    if max_bias < 0.0:
        raise ValueError(f"max_bias must be non-negative, got {max_bias}")
    if ratio_at(0.0) <= target_ratio:
        if max_bias == 0.0:
            return 0.0, True
        if ratio_at(max_bias) <= target_ratio:
            return max_bias, True
        low, high = 0.0, max_bias
    elif ratio_at(min_bias) > target_ratio:
        return min_bias, False
    else:
        low, high = min_bias, 0.0  # ratio_at(low) <= target < ratio_at(high)
    for _ in range(rounds):
        middle = 0.5 * (low + high)
        if ratio_at(middle) <= target_ratio:
            low = middle
        else:
            high = middle
    return low, True


def calibrate_bias(track, checkpoint: str, base, densities, episodes: int, seed: int = 0, max_steps: int = 20_000,
                   target_ratio: float = 1.0, min_bias: float = -3.0, rounds: int = 5,
                   decision_period: float = 0.1, on_candidate=None, expert: dict | None = None,
                   max_bias: float = 0.0) -> dict:
    """search_bias on closed-loop episodes; returns the JSON-ready result (chosen bias, every candidate, the
    expert's figures). base: the planner.decision.DecisionSettings whose bias is searched; on_candidate(row)
    is called after each candidate (progress); expert: a previous result's `result["expert"]["densities"]` on
    the same episodes, so the expert is not driven again."""
    run = Calibration(track, checkpoint, base, densities, episodes, seed, max_steps, decision_period, expert)

    def ratio_at(bias: float) -> float:
        row = run.measure(bias)
        if on_candidate is not None:
            on_candidate(row)
        return row["ratio"]

    chosen, reached = search_bias(ratio_at, target_ratio, min_bias, rounds, max_bias)
    return {"checkpoint": checkpoint, "track": track.name, "densities": run.densities,
            "episodes_per_density": episodes, "seed": seed, "max_steps": max_steps,
            "decision_period_s": decision_period, "target_ratio": target_ratio, "min_bias": min_bias,
            "max_bias": max_bias, "rounds": rounds, "base_decision": base.to_dict(),
            "expert": {"lane_changes": run.expert_lane_changes, "densities": run.expert},
            "candidates": sorted(run.candidates.values(), key=lambda row: row["bias"]),
            "bias": chosen, "reached": reached,
            "decision": replace(base, bias_left=chosen, bias_right=chosen).to_dict()}


def _worst_time_ratio(densities: dict, expert: dict) -> float | None:
    """max over densities of the model's time to finish / the expert's (None where either has none)."""
    ratios = []
    for density, row in densities.items():
        mine, theirs = row["time_to_finish_s"], expert[density]["time_to_finish_s"]
        if mine is None or not theirs:
            return None
        ratios.append(mine / theirs)
    return max(ratios)


def hold_summary(result: dict) -> dict:
    """One hold's calibration in a line: its hold, bias, whether the target was reached, and the chosen
    candidate's ratio, worst-density time ratio to the expert, time to finish [s] and failed requests per
    episode (densities' means)."""
    chosen = next(c for c in result["candidates"] if c["bias"] == result["bias"])
    return {"hold": int(result["decision"]["hold"]), "bias": result["bias"], "reached": result["reached"],
            "ratio": chosen["ratio"],
            "worst_time_ratio": _worst_time_ratio(chosen["densities"], result["expert"]["densities"]),
            "time_to_finish_s": mean_over_densities(chosen["densities"], "time_to_finish_s"),
            "ta_failures": mean_over_densities(chosen["densities"], "ta_failures")}


def choose_hold(summaries: list[dict]) -> int:
    """The index of the hold kept (module docstring): among those that reached the target (all if none did),
    the lowest worst-density time ratio to the expert, then the fewest failed requests, then the first given."""
    def worst_if_none(value):
        return float("inf") if value is None else value

    pool = [k for k, s in enumerate(summaries) if s["reached"]] or list(range(len(summaries)))
    return min(pool, key=lambda k: (worst_if_none(summaries[k]["worst_time_ratio"]),
                                    worst_if_none(summaries[k]["ta_failures"]), k))


def calibrate_holds(track, checkpoint: str, base, holds, densities, episodes: int, seed: int = 0,
                    max_steps: int = 20_000, target_ratio: float = 1.0, min_bias: float = -3.0, rounds: int = 5,
                    decision_period: float = 0.1, on_candidate=None, max_bias: float = 0.0) -> dict:
    """calibrate_bias for each hold in `holds` (base's hold replaced), the expert driven once; returns the kept
    hold's result (choose_hold) with "holds": every hold's result, and "hold_summaries" in the order given.
    One hold: calibrate_bias's result unchanged."""
    holds = [int(h) for h in holds]
    if not holds or len(set(holds)) != len(holds):
        raise ValueError(f"holds must be distinct and at least one, got {holds}")
    results, expert = [], None
    for hold in holds:
        result = calibrate_bias(track, checkpoint, replace(base, hold=hold), densities, episodes, seed, max_steps,
                                target_ratio, min_bias, rounds, decision_period,
                                None if on_candidate is None else (lambda row, h=hold: on_candidate(row, h)), expert,
                                max_bias)
        expert = result["expert"]["densities"]
        results.append(result)
    if len(results) == 1:
        return results[0]
    summaries = [hold_summary(r) for r in results]
    kept = choose_hold(summaries)
    return {**results[kept], "holds": [{k: v for k, v in r.items() if k != "expert"} for r in results],
            "hold_summaries": summaries,
            "hold_rule": "among the holds that reached the target, the lowest worst-density ratio of time to "
                         "finish to the expert's, then fewer failed requests"}


def _number(value, fmt: str) -> str:
    return "-" if value is None else fmt.format(value)


def format_table(result: dict) -> str:
    """Markdown: the expert's row and one row per candidate bias, per density."""
    lines = ["| policy | bias | density (veh/km) | lane changes / ep | ratio to expert (pooled) | failed requests / ep "
             "| time to finish (s) | right passes / ep | keep-right violation share | ego-fault collisions / ep |",
             "|---|---|---|---|---|---|---|---|---|---|"]

    def add(name, bias, ratio, densities):
        for density, row in sorted(densities.items(), key=lambda item: float(item[0])):
            lines.append(f"| {name} | {bias} | {density} | {row['lane_changes']:.2f} | {ratio} | "
                         f"{row['ta_failures']:.2f} | {_number(row['time_to_finish_s'], '{:.1f}')} | "
                         f"{row['right_passes']:.2f} | {row['keep_right_violation_share']:.3f} | "
                         f"{row['ego_fault']:.2f} |")

    add("expert", "-", "1.00", result["expert"]["densities"])
    kept = int(result["decision"]["hold"])
    for run in result.get("holds", [result]):
        hold = int(run["decision"]["hold"])
        name = "model" if "holds" not in result else f"model, hold {hold}"
        for candidate in run["candidates"]:
            mark = " (chosen)" if candidate["bias"] == run["bias"] and hold == kept else ""
            add(name, f"{candidate['bias']:g}{mark}", f"{candidate['ratio']:.2f}", candidate["densities"])
    if "hold_summaries" in result:
        lines += ["", "| hold | bias | target reached | ratio to expert | time to finish / expert's, worst density "
                      "| time to finish (s, densities' mean) | failed requests / ep |",
                  "|---|---|---|---|---|---|---|"]
        for s in result["hold_summaries"]:
            mark = " (kept)" if s["hold"] == kept else ""
            lines.append(f"| {s['hold']}{mark} | {s['bias']:g} | {'yes' if s['reached'] else 'no'} | "
                         f"{s['ratio']:.2f} | {_number(s['worst_time_ratio'], '{:.3f}')} | "
                         f"{_number(s['time_to_finish_s'], '{:.1f}')} | "
                         f"{_number(s['ta_failures'], '{:.2f}')} |")
    return "\n".join(lines)


def write_calibration(out, result: dict, decision_period: float) -> str:
    """OUT/calibration.json (with the eval flags of the calibrated layer under "eval_flags") and OUT/table.md,
    each written atomically; returns the table."""
    import json
    import shlex
    from pathlib import Path

    from hwysim.atomic import write_text_atomic
    from hwysim.commands.decision_flags import decision_argv

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    result["eval_flags"] = shlex.join(["--decision-period", repr(float(decision_period)),
                                       *decision_argv(result["decision"])])
    table = format_table(result)
    write_text_atomic(out / "table.md", table + "\n")
    write_text_atomic(out / "calibration.json", json.dumps(result, indent=1) + "\n")  # last: marks it finished
    return table
