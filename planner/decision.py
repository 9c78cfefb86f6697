"""The learned planner's decision layer: from the model's step-0 lane-change logits to the Travel Assist request.

Plain argmax asks for a change whenever one decision's argmax says so; a model trained with class weights
then flails (it signals, is refused, signals again). This layer sits between the logits and the request,
inside ModelPolicy, so eval, record and collect use the same rule. At every decision of an environment:

    1. logit adjustment   z' = z + bias - tau * log(prior)    (Menon et al., "Long-tail learning via logit
                          adjustment", ICLR 2021). bias = (0, bias_left, bias_right, 0) per class (keep, left,
                          right, transition); prior = the class frequencies of the model's training labels
                          (the checkpoint's class_counts, all 5 future steps). tau > 0 lowers the rare
                          classes (a model trained unweighted, corrected for the prior, has tau = 1 the
                          balanced choice); tau < 0 raises them.
    2. vote               threshold == 0: the argmax of z' (transition -> keep).
                          threshold > 0: left or right, whichever has the higher probability softmax(z')
                          averaged over the environment's last `hold` decisions, when that mean is at least
                          threshold (keep otherwise, and before `hold` decisions were made).
    3. hysteresis         with threshold == 0, a change is requested only when the vote was the same
                          direction at the last `hold` consecutive decisions. After a request the run (and
                          the probability window) starts afresh, so the next request needs `hold` new votes.
    4. cool-down          no change is requested for cooldown_s seconds after the observation last showed the
                          Travel Assist Interrupted or Failed (the change was refused by its safety check), or
                          after a request toward a lane the observation marks missing (refused outright). The
                          vote keeps counting; the request waits.
    5. interval           no change is requested within min_interval_s seconds of the previous request (the
                          expert's own rule: ExpertParams.min_time_between_changes, 10 s). The expert's timer is
                          not in the model's inputs, yet it decides when many of the expert's changes come.
    6. gap check          with gap_check on, a change is requested only when the ego's lane and the target lane
                          pass the expert's safety condition on the ego's object list (planner/gap_check.py).
                          Parts 4-6 hold a ready vote back; it is sent at the first decision they all allow.
    7. right-pass cap     with right_pass_cap on, the set speed is at most the expert's no-passing-on-the-right
                          cap on the object list (planner/right_pass_cap.py; ModelPolicy applies it).

Defaults: hold 5 decisions, a 3 s cool-down, the gap check and the right-pass cap, nothing else (chosen in
closed loop on the training track against the plain argmax and other settings: docs/results/decisions.md).
DecisionSettings.argmax() (bias 0, tau 0, hold 1, threshold 0, cool-down 0, no interval, gap check or cap) is the
paper's plain argmax bit for bit: no arithmetic touches the logits, every vote is sent at once and nothing
blocks. All state is per environment and reset at episode start (`reset`). Times are counted in simulator steps
since the episode start (the policy's clock).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from hwysim.state import CMD_KEEP, CMD_LEFT, CMD_RIGHT, TA_FAILED, TA_INTERRUPTED

LABEL_TO_COMMAND = np.array([CMD_KEEP, CMD_LEFT, CMD_RIGHT, CMD_KEEP])  # keep, left, right, transition -> keep
N_CLASSES = 4


ADDED_LATER_OFF = {"min_interval_s": 0.0, "gap_check": False, "right_pass_cap": False}  # parts added after settings were first stored


@dataclass(frozen=True)
class DecisionSettings:
    bias_left: float = 0.0  # added to the left logit
    bias_right: float = 0.0  # added to the right logit
    prior_tau: float = 0.0  # tau of the logit adjustment: tau * log(prior) is subtracted
    hold: int = 5  # decisions in a row (threshold 0) or the probability window (threshold > 0)
    threshold: float = 0.0  # 0: argmax votes; in (0, 1]: windowed mean probability of a change
    cooldown_s: float = 3.0  # [s] no request after a refused or failed one
    min_interval_s: float = 0.0  # [s] no request within this of the previous request
    gap_check: bool = True  # request only when the expert's safety condition holds on the object list
    right_pass_cap: bool = True  # cap the set speed by the expert's no-passing-on-the-right rule

    @classmethod
    def argmax(cls) -> "DecisionSettings":
        """The paper's rule: every decision's argmax is the request (no hold, no cool-down, no gap check)."""
        return cls(hold=1, cooldown_s=0.0, gap_check=False, right_pass_cap=False)

    @classmethod
    def from_dict(cls, stored: dict) -> "DecisionSettings":
        """Settings stored with results (results.json, ablation.json, a manifest): a part added after they were
        written is off there (it did not exist), not at today's default."""
        return cls(**{**ADDED_LATER_OFF, **stored})

    def validate(self) -> None:
        """ValueError (one line) on a setting outside its range; the CLI checks the same in checks.py."""
        for name in ("bias_left", "bias_right", "prior_tau", "threshold", "cooldown_s", "min_interval_s"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"decision {name} must be finite, got {getattr(self, name)}")
        if int(self.hold) != self.hold or self.hold < 1:
            raise ValueError(f"decision hold must be an integer >= 1, got {self.hold}")
        if not 0.0 <= self.threshold <= 1.0:
            raise ValueError(f"decision threshold must be in [0, 1], got {self.threshold}")
        if self.cooldown_s < 0.0:
            raise ValueError(f"decision cool-down must be >= 0 s, got {self.cooldown_s}")
        if self.min_interval_s < 0.0:
            raise ValueError(f"decision min interval must be >= 0 s, got {self.min_interval_s}")
        if not isinstance(self.gap_check, (bool, np.bool_)):
            raise ValueError(f"decision gap_check must be true or false, got {self.gap_check!r}")

    @property
    def is_plain_argmax(self) -> bool:
        return self == DecisionSettings.argmax()

    def to_dict(self) -> dict:
        return asdict(self)


def logit_offset(settings: DecisionSettings, class_counts=None) -> np.ndarray | None:
    """(4,) float32 added to the logits: bias - tau * log(prior); None when it is all zero (plain argmax).

    class_counts: (4,) training label counts (prior = counts / sum); needed only when prior_tau != 0. A class
    without samples gets the smallest nonzero prior (log 0 would be infinite)."""
    offset = np.array([0.0, settings.bias_left, settings.bias_right, 0.0])
    if settings.prior_tau != 0.0:
        if class_counts is None:
            raise ValueError("decision prior_tau needs the training class counts (the checkpoint's class_counts)")
        counts = np.asarray(class_counts, np.float64)
        if counts.shape != (N_CLASSES,) or counts.sum() <= 0 or np.any(counts < 0):
            raise ValueError(f"class counts must be 4 non-negative numbers with a positive sum, got {counts}")
        prior = counts / counts.sum()
        prior = np.where(prior > 0, prior, prior[prior > 0].min())
        offset -= settings.prior_tau * np.log(prior)
    if not np.any(offset):
        return None
    return offset.astype(np.float32)


def softmax(logits: np.ndarray) -> np.ndarray:
    z = logits.astype(np.float64)
    z = np.exp(z - z.max(axis=-1, keepdims=True))
    return z / z.sum(axis=-1, keepdims=True)


class DecisionLayer:
    """Per-environment decision state of E environments; `decide` turns step-0 logits into commands."""

    def __init__(self, n_envs: int, settings: DecisionSettings | None = None, class_counts=None, dt: float = 0.02):
        self.settings = settings if settings is not None else DecisionSettings()
        self.settings.validate()
        self.offset = logit_offset(self.settings, class_counts)  # (4,) or None
        self.hold = int(self.settings.hold)
        self.cooldown_steps = int(round(self.settings.cooldown_s / dt))
        self.interval_steps = int(round(self.settings.min_interval_s / dt))
        self.run_command = np.zeros(n_envs, np.int64)  # CMD_* of the current run of votes
        self.run_length = np.zeros(n_envs, np.int64)  # consecutive decisions with that vote
        self.window = np.zeros((n_envs, self.hold, 2))  # last `hold` p(left), p(right) (threshold mode)
        self.window_filled = np.zeros(n_envs, np.int64)  # decisions in the window since the last reset
        self.blocked_until = np.zeros(n_envs, np.int64)  # step (since the episode start) the cool-down ends
        self.next_request_at = np.zeros(n_envs, np.int64)  # step the min interval after the last request ends

    def reset(self, env_ids) -> None:
        self.run_command[env_ids] = CMD_KEEP
        self.run_length[env_ids] = 0
        self.window[env_ids] = 0.0
        self.window_filled[env_ids] = 0
        self.blocked_until[env_ids] = 0
        self.next_request_at[env_ids] = 0

    def observe(self, envs: np.ndarray, ta_state: np.ndarray, steps: np.ndarray) -> None:
        """Every step, for the running environments: the Travel Assist state they observe, (B,) TA_*, at their
        steps since the episode start (B,); Interrupted or Failed (re)starts the cool-down."""
        if self.cooldown_steps == 0:
            return
        refused = (ta_state == TA_INTERRUPTED) | (ta_state == TA_FAILED)
        self.blocked_until[envs[refused]] = steps[refused] + self.cooldown_steps

    def decide(self, envs: np.ndarray, logits: np.ndarray, steps: np.ndarray, left_available: np.ndarray,
               right_available: np.ndarray, is_clear=None) -> np.ndarray:
        """(B,) CMD_* requests of the deciding environments envs (B,) from their step-0 logits (B, 4), at their
        steps since the episode start (B,); left/right_available (B,) bool from their observation.

        is_clear: with gap_check on, a function (B,) CMD_* -> (B,) bool, the gap check of those directions in
        these environments (ModelPolicy passes planner.gap_check.change_is_clear on the observation)."""
        logits = np.asarray(logits)
        if self.offset is not None:
            logits = logits + self.offset
        if self.settings.threshold > 0.0:
            vote = self._threshold_vote(envs, softmax(logits))
        else:
            vote = LABEL_TO_COMMAND[logits.argmax(axis=-1)]
        same = vote == self.run_command[envs]
        self.run_length[envs] = np.where(same, self.run_length[envs] + 1, 1)
        self.run_command[envs] = vote
        ready = (vote != CMD_KEEP) & (self.run_length[envs] >= (1 if self.settings.threshold > 0 else self.hold))
        allowed = ready & (steps >= self.blocked_until[envs]) & (steps >= self.next_request_at[envs])
        if self.settings.gap_check and allowed.any():
            if is_clear is None:
                raise ValueError("decision gap_check needs is_clear (the observation's gap check)")
            allowed &= is_clear(vote)
        request = np.where(allowed, vote, CMD_KEEP)
        sent = envs[request != CMD_KEEP]
        self.next_request_at[sent] = steps[request != CMD_KEEP] + self.interval_steps
        self.run_length[sent] = 0  # the next request needs fresh votes
        self.window_filled[sent] = 0
        if self.cooldown_steps:
            missing = ((request == CMD_LEFT) & ~left_available) | ((request == CMD_RIGHT) & ~right_available)
            self.blocked_until[envs[missing]] = steps[missing] + self.cooldown_steps
        return request.astype(np.int64)

    def _threshold_vote(self, envs: np.ndarray, probabilities: np.ndarray) -> np.ndarray:
        """Left or right where its mean probability over the last `hold` decisions reaches the threshold."""
        slot = self.window_filled[envs] % self.hold
        self.window[envs, slot] = probabilities[:, 1:3]
        self.window_filled[envs] += 1
        full = self.window_filled[envs] >= self.hold
        mean = self.window[envs].mean(axis=1)  # (B, 2) p(left), p(right)
        best = np.where(mean[:, 0] >= mean[:, 1], CMD_LEFT, CMD_RIGHT)
        passes = full & (mean.max(axis=1) >= self.settings.threshold)
        return np.where(passes, best, CMD_KEEP)
