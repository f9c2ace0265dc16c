"""The evaluator: deterministic on held-out scenarios, traces consistent with the metrics."""

import numpy as np

from avmc.evaluation.evaluate import evaluate
from avmc.evaluation.fixed_gains import constant_policy, hand_tuned_action


def _hand_tuned(env):
    return constant_policy(hand_tuned_action(env.gain_box))


def test_evaluation_is_deterministic_and_seeded():
    a = evaluate(_hand_tuned, {"configuration": "E"}, 3, seed=5, policy_needs_env=True)
    b = evaluate(_hand_tuned, {"configuration": "E"}, 3, seed=5, policy_needs_env=True)
    c = evaluate(_hand_tuned, {"configuration": "E"}, 3, seed=6, policy_needs_env=True)
    assert a.summary == b.summary
    assert a.summary.episode_return != c.summary.episode_return


def test_traces_match_episode_metrics():
    result = evaluate(_hand_tuned, {"configuration": "4-6-E"}, 2, seed=0, policy_needs_env=True)
    for trace, episode in zip(result.traces, result.episodes, strict=True):
        assert trace.error_m[-1] == episode.final_error_m
        assert trace.reward.sum() == episode.episode_return
        assert trace.force_rep_n.max() == episode.peak_force_n
        # constant hand-tuned gains: Kp 300, Kd 40, alpha 0.3, beta 0.5 at every step
        np.testing.assert_allclose(trace.gains[0], [300, 300, 300, 40, 40, 40, 0.3, 0.5])
        np.testing.assert_allclose(trace.gains, np.broadcast_to(trace.gains[0], trace.gains.shape))
    assert result.action_names == ["Kp_4", "Kp_6", "Kp_E", "Kd_4", "Kd_6", "Kd_E", "alpha", "beta"]
