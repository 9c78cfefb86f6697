"""The decision-layer flags shared by `hwysim eval`, `hwysim record`, `hwysim collect --policy` and
`hwysim calibrate` (all but the bias, which it searches).

They set planner.decision.DecisionSettings (what each part does is documented there) and default to its
defaults.
`--decision-hold 1 --decision-cooldown 0 --no-decision-gap-check --no-decision-right-pass-cap` is the paper's
plain argmax of the step-0 lane-change logits and the model's own set speed. The values are range-checked in
checks.py (RULES) like every flag, and stored with the results that used them.
"""
from __future__ import annotations

import argparse

FLAGS = {  # dest: (DecisionSettings field, type, default, help)
    "decision_bias_left": ("bias_left", float, 0.0, "added to the model's left logit before the vote (default: 0)"),
    "decision_bias_right": ("bias_right", float, 0.0, "added to the right logit before the vote (default: 0)"),
    "decision_prior_tau": ("prior_tau", float, 0.0,
                           "logit adjustment: subtract TAU x log(training label prior) from the logits (default: 0)"),
    "decision_hold": ("hold", int, 5, "a change is requested only after K consecutive decisions vote for it; with "
                                      "--decision-threshold, the window of the mean probability (default: 5; "
                                      "1 with --decision-cooldown 0 --no-decision-gap-check: the paper's plain "
                                      "argmax)"),
    "decision_threshold": ("threshold", float, 0.0,
                           "vote left/right when its probability averaged over the last --decision-hold decisions "
                           "reaches P, instead of the argmax (default: 0 = argmax)"),
    "decision_cooldown": ("cooldown_s", float, 3.0, "no change request for S seconds after the Travel Assist "
                                                    "refused or aborted one (default: 3)"),
    "decision_min_interval": ("min_interval_s", float, 0.0, "no change request within S seconds of the previous "
                                                            "one; the expert waits 10 (default: 0)"),
    "decision_gap_check": ("gap_check", bool, True, "request a change only when the ego's lane and the target "
                                                    "lane pass the expert's gap and time-to-collision check on "
                                                    "the object list (default: on; --no-decision-gap-check "
                                                    "with --decision-hold 1 --decision-cooldown 0: the paper's "
                                                    "plain argmax)"),
    "decision_right_pass_cap": ("right_pass_cap", bool, True,
                                "cap the set speed by the expert's no-passing-on-the-right rule on the object "
                                "list (default: on; --no-decision-right-pass-cap: the model's own set speed, "
                                "as in the paper)"),
}
METAVARS = {"decision_hold": "K", "decision_threshold": "P", "decision_cooldown": "S", "decision_prior_tau": "TAU",
            "decision_min_interval": "S"}


BIAS_FROM_HELP = ("both change-logit biases from a `hwysim calibrate` result (its calibration.json's bias) "
                  "instead of --decision-bias-left / --decision-bias-right")


def add_decision_flags(p, skip: tuple = ()) -> None:
    """Every flag of FLAGS and --decision-bias-from but those whose dest is in `skip` (a command that sets that
    part itself)."""
    for dest, (_, kind, default, text) in FLAGS.items():
        if dest in skip:
            continue
        flag = "--" + dest.replace("_", "-")
        if kind is bool:  # --decision-gap-check / --no-decision-gap-check, and the same for the cap
            p.add_argument(flag, dest=dest, action=argparse.BooleanOptionalAction, default=default, help=text)
        else:
            p.add_argument(flag, dest=dest, type=kind, default=default, metavar=METAVARS.get(dest, "B"), help=text)
    if "decision_bias_from" not in skip:
        p.add_argument("--decision-bias-from", dest="decision_bias_from", default=None,
                       metavar="CALIBRATION.json", help=BIAS_FROM_HELP)


def calibrated_bias(path) -> tuple[float, dict | None]:
    """(bias, the calibrated layer's settings dict or None) of a `hwysim calibrate` result file; ConfigError
    naming the file and what is wrong."""
    import json
    import math
    from pathlib import Path

    from hwysim.errors import ConfigError

    try:
        result = json.loads(Path(path).read_text())
        bias = result["bias"]
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise ConfigError(f"--decision-bias-from {path}: not a `hwysim calibrate` result "
                          f"({type(error).__name__}: {error})") from None
    if isinstance(bias, bool) or not isinstance(bias, (int, float)) or not math.isfinite(bias):
        raise ConfigError(f"--decision-bias-from {path}: its bias must be a finite number, got {bias!r}")
    decision = result.get("decision")
    return float(bias), decision if isinstance(decision, dict) else None


def check_same_layer(path, calibrated: dict | None, values: dict) -> None:
    """ConfigError when the layer given on the command line differs from the one the bias was calibrated with
    (a bias found with hold 15 does not give the calibrated rate with hold 5): the first differing part, with
    its flag and both values."""
    from hwysim.errors import ConfigError

    if calibrated is None:
        return
    for dest, (field, kind, _, _) in FLAGS.items():
        if field in ("bias_left", "bias_right") or field not in calibrated:
            continue
        if kind(calibrated[field]) != kind(values[field]):
            flag = "--" + dest.replace("_", "-")
            raise ConfigError(f"--decision-bias-from {path}: calibrated with {flag} {calibrated[field]}, this "
                              f"command has {values[field]}; give the calibrated layer's flags (its eval_flags) "
                              f"or the bias itself with --decision-bias-left / --decision-bias-right")


def decision_argv(decision: dict) -> list[str]:
    """Every --decision-* flag with the value of `decision` (DecisionSettings.to_dict()), so that a command
    built from it runs that layer whatever today's defaults are."""
    argv = []
    for dest, (field, kind, _, _) in FLAGS.items():
        flag = dest.replace("_", "-")
        if kind is bool:  # --decision-gap-check / --no-decision-gap-check
            argv.append(("--" if decision[field] else "--no-") + flag)
        else:
            argv += ["--" + flag, str(kind(decision[field]))]
    return argv


def decision_settings(args):
    """The DecisionSettings of the parsed flags, a skipped flag at its default (numpy only: no torch is imported);
    with --decision-bias-from, both biases from that file (refused beside a non-zero --decision-bias-*, or when
    the other flags are not the layer it was calibrated with)."""
    from hwysim.errors import ConfigError
    from planner.decision import DecisionSettings

    values = {field: getattr(args, dest, default) for dest, (field, _, default, _) in FLAGS.items()}
    source = getattr(args, "decision_bias_from", None)
    if source is not None:
        if values["bias_left"] != 0.0 or values["bias_right"] != 0.0:
            raise ConfigError("--decision-bias-from sets both biases; leave out --decision-bias-left and "
                              "--decision-bias-right (or give them as 0)")
        bias, calibrated = calibrated_bias(source)
        check_same_layer(source, calibrated, values)
        values["bias_left"] = values["bias_right"] = bias
    return DecisionSettings(**values)
