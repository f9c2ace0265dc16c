"""The certificate checks find a violation planted in a deliberately broken critic."""

import numpy as np
import pytest

from avmc.envs.observation import ObservationLayout
from avmc.envs.reach import ReachEnv
from avmc.evaluation.fixed_gains import hand_tuned_action
from avmc.rl.certificate import check_certificate

LAYOUT = ObservationLayout(3)
POSITION, ERROR = LAYOUT.position(-1), LAYOUT.error(-1)
CENTER, SIGMA = np.array([0.35, 0.0, 0.45]), 0.05


def healthy(obs):
    return 100.0 * (obs[:, ERROR] ** 2).sum(1)


def broken(obs):  # a bump that rises toward CENTER: moving toward it violates the descent
    return healthy(obs) + 500.0 * np.exp(-((obs[:, POSITION] - CENTER) ** 2).sum(1) / SIGMA**2)


def cost(obs):
    return (obs[:, ERROR] ** 2).sum(1) / 0.09


def check(critic):
    action = hand_tuned_action(ReachEnv().gain_box).astype(np.float32)
    return check_certificate(lambda obs: action, critic, cost, {"configuration": "4-6-E"}, 0.1,
                             rollout_episodes=2, workspace_states=300, seed=0)


@pytest.mark.slow
def test_counterexample_search_finds_the_planted_violation():
    report, reference = check(broken), check(healthy)
    assert report.counterexamples and reference.counterexamples
    top = report.counterexamples[:5]
    for c in top:  # found where it was planted ...
        assert np.linalg.norm(np.array(c.end_effector_m) - CENTER) < 2 * SIGMA
    # ... and far stronger than anything the healthy critic shows
    assert top[0].violation > 10 * reference.counterexamples[0].violation
    assert report.n_workspace_states == 300 and 0.0 <= report.decrease_rate_workspace <= 1.0
