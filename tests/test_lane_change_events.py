"""Lane-change event matching (hwysim/lane_change_events.py) and the offline event metrics, counted by hand."""

import numpy as np
import pytest

from hwysim.lane_change_events import add_episode, empty_counts, event_scores, match_events, onsets
from planner.event_metrics import event_counts

L, R, K = 1, 2, 0


def test_each_expert_event_matches_at_most_one_prediction():
    assert match_events([10, 12], [11], 1.5) == 1  # two calls around one expert command: one hit
    assert match_events([10], [11, 12], 1.5) == 1
    assert match_events([0, 5, 20], [4, 6, 40], 1.0) == 1  # 5 takes 4 or 6; 0 and 20 have nothing in reach
    assert match_events([5, 6], [4, 7], 1.0) == 2  # greedy in time order: 5-4, 6-7
    assert match_events([], [3], 1.0) == 0 and match_events([3], [], 1.0) == 0
    assert match_events([10], [11], 1.0) == 1 and match_events([10], [11.01], 1.0) == 0  # the window is closed


def test_scores_of_a_hand_counted_episode():
    counts = empty_counts()
    # left: calls at 1, 5, 9 s, expert at 1.5, 9.9 s -> 2 hits of 3 calls, 2 expert; right: 1 call, no expert
    add_episode(counts, {"left": [1.0, 5.0, 9.0], "right": [3.0]}, {"left": [1.5, 9.9], "right": []}, 1.0)
    scores = event_scores(counts)
    assert scores["left_precision"] == pytest.approx(2 / 3) and scores["left_recall"] == 1.0
    assert scores["left_f1"] == pytest.approx(0.8)
    assert scores["right_precision"] == 0.0 and scores["right_recall"] is None and scores["right_f1"] is None
    assert (scores["both_hits"], scores["both_predicted"], scores["both_expert"]) == (2, 4, 2)
    assert scores["both_precision"] == 0.5 and scores["both_recall"] == 1.0
    assert scores["both_f1"] == pytest.approx(2 / 3)


def test_onsets_of_runs_break_at_gaps_and_direction_changes():
    steps = np.array([0, 1, 2, 3, 5, 6, 7, 8, 9])
    commands = np.array([L, L, K, L, L, L, R, L, L])
    assert onsets(steps, commands, L).tolist() == [0, 3, 5, 8]  # 5: the step 4 sample is missing
    assert onsets(steps, commands, R).tolist() == [7]


def test_offline_events_per_episode_never_match_across_episodes():
    # episode 7: a run of left predictions at steps 100-112, the expert's left command at step 113 (a hit)
    # and a right prediction at step 300 with no expert command (a false call); episode 8: the expert's right
    # command at step 0 and a right prediction at step 400 (too late); the samples come shuffled
    episodes = np.array([7] * 14 + [7] + [8] * 2)
    steps = np.array(list(range(100, 114)) + [300] + [0, 400])
    predicted = np.array([L] * 13 + [K] + [R] + [K, R])
    expert = np.array([K] * 13 + [L] + [K] + [R, K])
    shuffled = np.random.default_rng(0).permutation(episodes.size)  # any order
    counts = event_counts(episodes[shuffled], steps[shuffled], predicted[shuffled], expert[shuffled])
    assert counts["left"] == {"hits": 1, "predicted": 1, "expert": 1}
    assert counts["right"] == {"hits": 0, "predicted": 2, "expert": 1}


def test_closed_loop_agreement_of_the_expert_with_itself_is_perfect(train_track):
    from expert.reference import ReferencePolicy
    from expert.rule_based import ExpertPolicy
    from hwysim.agreement import ExpertAgreementSink, agreement_summary
    from hwysim.eval_protocol import evaluation_specs
    from hwysim.observe import Observer
    from hwysim.params import SimParams
    from hwysim.rollout import run_episodes
    from hwysim.sim import BatchSim

    specs = evaluation_specs([25.0], 2)
    results = {}
    for name in ("expert", "keep-lane"):
        sim = BatchSim(train_track, 2, max_density_per_km=25.0, params=SimParams(max_steps=3000))
        policy = ExpertPolicy(sim) if name == "expert" else ReferencePolicy(sim, "keep-lane")
        sink = ExpertAgreementSink(sim)
        run_episodes(sim, Observer(sim), policy, specs, 0, [sink])
        rows = [{"policy": name, "density": 25.0, **sink.rows[s.episode]} for s in specs]
        results[name] = agreement_summary(rows)[0]
    expert = results["expert"]
    assert expert["both_expert"] > 0 and expert["both_hits"] == expert["both_predicted"] == expert["both_expert"]
    assert expert["both_f1"] == 1.0
    keep = results["keep-lane"]  # never requests: no prediction, so no precision, recall 0
    assert keep["both_predicted"] == 0 and keep["both_expert"] > 0
    assert keep["both_precision"] is None and keep["both_recall"] == 0.0
