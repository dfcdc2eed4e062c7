"""On-policy correction data in seconds: the real mixed decision loop (``roll_episode``: DAgger's
mixture of the policy and the expert, every decision labelled by the expert) on a stand-in
environment, agent and expert, checked against the episode's own mixing draws."""

from __future__ import annotations

import numpy as np
import pytest

import eva_lab.data.onpolicy_mixing as mixing
from eva_lab.loop import DecisionSettings
from tests.stand_ins import SignAgent, StandInEnv

SEED, K, STEPS = 7, 4, 16
LABEL = 0.25


@pytest.fixture
def roll(monkeypatch):
    """``roll_episode`` of a never-solved stand-in episode, the expert labelling every state with +LABEL."""
    monkeypatch.setattr(mixing, "expert_chunk", lambda env, horizon: np.full((horizon, 4), LABEL, np.float32))

    def rolled(beta: float):
        env = StandInEnv("reach-v3", lambda seed, t, action: False, max_steps=STEPS)
        return mixing.roll_episode(SignAgent(0.5), env, SEED, DecisionSettings(mode="proposal", execute=K), beta)

    return rolled


@pytest.mark.parametrize("beta", [0.0, 0.5, 1.0])
def test_each_decision_executes_the_expert_exactly_when_its_draw_is_below_beta(roll, beta):
    demo = roll(beta)
    decisions = STEPS // K
    expert = [mixing.mixing_draw("reach-v3", SEED, i) < beta for i in range(decisions)]
    assert demo.labels.executed_expert.tolist() == expert
    assert demo.labels.steps.tolist() == list(range(0, STEPS, K))
    np.testing.assert_array_equal(demo.labels.expert_actions, np.full((decisions, 8, 4), LABEL, np.float32))
    executed = np.repeat([LABEL if e else -0.5 for e in expert], K)
    np.testing.assert_array_equal(demo.actions, np.repeat(executed[:, None], 4, axis=1))
    assert demo.length == STEPS and not demo.success and demo.seed == SEED
    np.testing.assert_array_equal(demo.images["agentview"][:, 0, 0, 0], np.arange(STEPS))  # frame t is o_t
