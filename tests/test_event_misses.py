"""Where the offline event F1 is lost (planner/diagnostics/event_misses.py): each reason on a hand-built episode,
and the per-event matching it rests on (hwysim.lane_change_events.matched)."""
import numpy as np

from hwysim.lane_change_events import match_events, matched
from planner.diagnostics.event_misses import classify, summary

K, L, R = 0, 1, 2
N = 3000  # steps of the episode (60 s)


def _episode(predicted_runs: dict, expert: dict) -> dict:
    """One episode of N steps; rows = steps. predicted_runs {start step: (command, length)}, expert {step: command}."""
    predicted = np.full(N, K)
    for start, (command, length) in predicted_runs.items():
        predicted[start:start + length] = command
    commands = np.full(N, K)
    for step, command in expert.items():
        commands[step] = command
    steps = np.arange(N)
    return {"rows": steps, "steps": steps, "predicted": predicted, "expert": commands}


def _context(flags: dict):
    """flags {row: reason} for busy / slow / no_lane / unsafe."""
    def context(rows, command):
        return {key: np.array([flags.get(int(r)) == key for r in rows]) for key in ("busy", "slow", "no_lane", "unsafe")}
    return context


def test_every_reason_on_a_hand_built_episode():
    episode = _episode(
        predicted_runs={90: (L, 20),     # hit: the expert's left at 100 lies within +-1 s of the onset
                        300: (L, 5),     # 4 s after that left, same direction: timing
                        450: (R, 3),     # 7 s after the expert's last command, Travel Assist busy: busy
                        500: (R, 3),     # 8 s after it, idle: the expert's 10 s timer
                        700: (R, 3),     # slow
                        760: (R, 3),     # no lane
                        820: (R, 3),     # unsafe
                        880: (R, 3),     # none of the expert's vetoes: tactics
                        2030: (L, 5),    # the opposite direction, 0.6 s after the expert's right at 2000
                        2700: (L, 5)},   # 4 s after the expert's left at 2500: timing for both
        expert={100: L, 2000: R, 2500: L, 1500: R})
    counts = classify([episode], _context({450: "busy", 700: "slow", 760: "no_lane", 820: "unsafe"}))
    assert counts["hits"] == {"left": 1, "right": 0}
    assert counts["predicted"] == {"left": 4, "right": 6} and counts["expert"] == {"left": 2, "right": 2}
    # left: 300 and 2700 timing; 2030 comes 0.6 s after the expert's right at 2000, inside its 10 s wait
    assert counts["false_alarms"]["left"] == {"timing": 2, "busy": 0, "timer": 1, "slow": 0, "no lane": 0,
                                              "unsafe": 0, "tactics": 0}
    assert counts["false_alarms"]["right"] == {"timing": 0, "busy": 1, "timer": 1, "slow": 1, "no lane": 1,
                                               "unsafe": 1, "tactics": 1}
    assert counts["misses"]["left"] == {"timing": 1, "opposite": 0, "none": 0}  # 2500: the call at 2700
    assert counts["misses"]["right"] == {"timing": 0, "opposite": 1, "none": 1}  # 2000: left at 2030; 1500: none
    assert counts["timing_offsets_s"] == [4.0, 4.0]  # 300 after 100, 2700 after 2500
    shares = summary(counts)
    assert shares["timing_early_share"] == 0.0 and shares["timing_offset_quartiles_s"] == [4.0, 4.0, 4.0]
    assert shares["false_alarms"]["timer"] == 2 and sum(shares["false_alarms"].values()) == 9
    assert abs(sum(shares["false_alarm_share"].values()) - 1.0) < 1e-12


def test_matched_flags_agree_with_the_hit_count():
    rng = np.random.default_rng(0)
    for _ in range(200):
        predicted, expert = rng.integers(0, 60, rng.integers(0, 8)), rng.integers(0, 60, rng.integers(0, 8))
        p_hit, e_hit = matched(predicted, expert, 3.0)
        assert p_hit.sum() == e_hit.sum() == match_events(predicted, expert, 3.0)
        p, e = np.sort(predicted), np.sort(expert)
        for k in np.flatnonzero(p_hit):  # every flagged prediction has an expert event in its window
            assert np.any(np.abs(e - p[k]) <= 3.0)


def test_cli_on_the_validation_split(planner_tiny_checkpoint, planner_tiny_dataset, tmp_path, capsys):
    import json

    from planner.diagnostics.event_misses import main

    out = tmp_path / "misses.json"
    assert main(["--checkpoint", str(planner_tiny_checkpoint), "--data", str(planner_tiny_dataset), "--bias", "8",
                 "--out", str(out)]) == 0  # a large bias: the untrained model calls changes everywhere
    result = json.loads(out.read_text())
    counts = result["counts"]
    hits, predicted, expert = (sum(counts[k].values()) for k in ("hits", "predicted", "expert"))
    assert predicted > 0
    assert sum(result["false_alarms"].values()) == predicted - hits
    assert sum(result["misses"].values()) == expert - hits
    assert set(result["event_f1"]) == {"1", "2", "5"}
    assert "false alarms" in capsys.readouterr().out
    assert main(["--checkpoint", str(planner_tiny_checkpoint), "--data", str(planner_tiny_dataset),
                 "--near", "0.5"]) == 2
    assert "--near" in capsys.readouterr().err
