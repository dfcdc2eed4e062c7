"""The Verify step's test-time futures: oracle, interventions, the copied simulator, eval.

One tiny trained run (reach-v3, 64 px); the decision loops of every future run once per module
on one seeded start for a few decisions and are shared between the tests.
"""

from __future__ import annotations

import dataclasses
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from eva_lab.data.episodes import Episode  # noqa: E402
from eva_lab.envs import make_env  # noqa: E402
from eva_lab.eval.evaluate import EvalRequest, result_name, run_evaluation  # noqa: E402
from eva_lab.futures import FUTURES, FutureReferences, mean_future, refinement_size  # noqa: E402
from eva_lab.loop import DecisionLoop, DecisionSettings, noise_seed  # noqa: E402
from eva_lab.model.eva import Eva  # noqa: E402
from tests.fixtures_tiny_run import private_copy  # noqa: E402

TASK, SEED, RESOLUTION = "reach-v3", 1_000_000, 64
MAX_STEPS = 32
"""Four decisions of K = 8 per episode: enough to see executed chunks diverge, cheap enough to run six times."""


def _episode(agent, env, references, future: str, query_oracle: bool = False) -> list:
    loop = DecisionLoop(
        agent,
        env,
        DecisionSettings(future=future, max_steps=MAX_STEPS),
        references=references,
        query_oracle=query_oracle,
    )
    loop.reset(SEED)
    events = []
    while not loop.finished:
        events.append(loop.step())
    return events


@pytest.fixture(scope="module")
def world(tiny_run):
    """The agent, its references, and one episode per future (the imagined one with and without oracle queries)."""
    from eva_lab.agent import EvaAgent
    from eva_lab.futures import reference_futures

    before = torch.get_num_threads()
    torch.set_num_threads(1)  # module fixtures run before conftest's per-test one_thread
    try:
        agent = EvaAgent.from_run(tiny_run)
        references = reference_futures(tiny_run, agent)
        with make_env(TASK, resolution=RESOLUTION) as env:
            episodes = {future: _episode(agent, env, references, future) for future in FUTURES}
            queried = _episode(agent, env, references, "imagined", query_oracle=True)
            instruction = env.instruction
    finally:
        torch.set_num_threads(before)
    return {
        "agent": agent,
        "references": references,
        "episodes": episodes,
        "queried": queried,
        "instruction": instruction,
    }


def _replay(events: list, chunk: np.ndarray):
    """A fresh environment reset to the seed, the events' executed actions, then ``chunk`` clipped: the last step."""
    env = make_env(TASK, resolution=RESOLUTION)
    env.reset(SEED)
    for event in events:
        for action in event.executed:
            env.step(action, observe=False)
    low, high = env.action_bounds
    actions = np.clip(chunk, low, high)
    for i, action in enumerate(actions):
        step = env.step(action, observe=i == len(actions) - 1)
    env.close()
    return step.observation


# -- the oracle --------------------------------------------------------------------------------
def test_the_oracle_future_is_the_encoded_frame_of_a_fresh_replay(world):
    queried, agent = world["queried"], world["agent"]
    assert len(queried) >= 3
    for j in (0, 2):
        event = queried[j]
        observation = _replay(queried[:j], event.decision.proposal_actions)
        for view, image in observation.images.items():
            assert np.array_equal(event.true_consequence.images[view], image)
        assert torch.equal(agent.encode_observation(observation).features, event.true_future)


def test_under_the_oracle_the_refiner_reads_the_true_future(world):
    for event in world["episodes"]["oracle"]:
        assert event.true_future is not None
        assert torch.equal(event.decision.decision.future[0], event.true_future)


# -- interventions never change the proposal ---------------------------------------------------------
def test_an_intervention_never_changes_the_proposal_or_the_default_refinement(world):
    base = world["episodes"]["imagined"]
    for future in FUTURES:
        events = world["episodes"][future]
        compared = 0
        for mine, theirs in zip(events, base):
            assert torch.equal(mine.noise, theirs.noise)
            assert np.array_equal(mine.decision.proposal_actions, theirs.decision.proposal_actions)
            if future == "imagined":
                assert mine.decision.decision.default_refined is None
            else:
                assert torch.equal(mine.decision.decision.default_refined, theirs.decision.decision.refined)
                assert mine.decision.substitution_change is not None
            compared += 1
            if not np.array_equal(mine.executed, theirs.executed):
                break  # later decisions start from other states
        assert compared >= 1, future


def test_each_intervention_hands_the_refiner_its_own_future(world):
    references = world["references"]
    for future, expected in (
        ("current", lambda event: event.decision.features),
        ("mean", lambda event: references.mean),
        ("shuffled", lambda event: references.shuffled(noise_seed(TASK, SEED, event.index))),
    ):
        for event in world["episodes"][future]:
            read = event.decision.decision.future[0]
            assert torch.equal(read, expected(event)), future
            assert not torch.equal(read, event.decision.decision.proposal_future[0]), future


# -- the copied simulator never disturbs the episode -------------------------------------------------
def test_oracle_queries_leave_the_episode_as_it_was(world):
    plain, queried = world["episodes"]["imagined"], world["queried"]
    assert len(plain) == len(queried)
    assert all(e.true_future is None for e in plain) and all(e.true_future is not None for e in queried)
    for a, b in zip(plain, queried):
        assert np.array_equal(a.executed, b.executed)
        assert (a.success, a.done, a.t) == (b.success, b.done, b.t)
        for x, y in zip(a.observations, b.observations):
            assert np.array_equal(x.state, y.state)
            assert all(np.array_equal(x.images[v], y.images[v]) for v in x.images)


def test_a_branch_past_the_time_limit_restores_the_episode_bit_for_bit():
    limit = 12
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(limit + 16, 4))
    branched, control = (make_env(TASK, resolution=RESOLUTION, max_steps=limit) for _ in range(2))
    for env in (branched, control):
        env.reset(SEED)
        for action in actions[: limit - 2]:
            assert not env.step(action, observe=False).done
    before = branched.get_state()
    with branched.branch():
        for action in actions[limit - 2 : limit + 14]:  # 16 actions, 14 of them past the limit
            branched.step(action, observe=False)
        assert not np.array_equal(branched.get_state(), before)
    assert np.array_equal(branched.get_state(), before)
    for i in (limit - 2, limit - 1):
        ours, theirs = branched.step(actions[i]), control.step(actions[i])
        assert (ours.success, ours.done) == (theirs.success, theirs.done) == (False, i == limit - 1)
        assert np.array_equal(ours.observation.state, theirs.observation.state)
        assert all(np.array_equal(ours.observation.images[v], theirs.observation.images[v]) for v in branched.views)
    with pytest.raises(RuntimeError, match="max_steps"):
        branched.step(actions[limit])
    branched.close()
    control.close()


# -- Eva.act(future_for=...) -------------------------------------------------------------------------
def _inputs(world):
    agent = world["agent"]
    event = world["episodes"]["imagined"][1]
    tokens = agent.instruction_tokens(world["instruction"])[None]
    mask = torch.ones(tokens.shape[:2], dtype=torch.bool)
    return event.decision.features[None], tokens, mask, event.noise


def test_future_for_is_what_the_refiner_reads(world):
    model = world["agent"].model
    features, tokens, mask, noise = _inputs(world)
    default = model.act(features, tokens, mask, noise=noise)
    same = model.act(features, tokens, mask, noise=noise, future_for=lambda proposal, imagined: imagined.clone())
    assert torch.equal(same.refined, default.refined) and torch.equal(same.default_refined, default.refined)
    assert same.substituted and not default.substituted
    assert "future" in same.timings_ms and "future" not in default.timings_ms
    shifted = model.act(features, tokens, mask, noise=noise, future_for=lambda proposal, imagined: imagined + 1.0)
    assert torch.equal(shifted.proposal, default.proposal)
    assert torch.equal(shifted.default_refined, default.refined)
    assert torch.equal(shifted.future, default.proposal_future + 1.0)
    assert not torch.equal(shifted.refined, default.refined)
    assert torch.equal(shifted.executed, shifted.refined)


def test_future_for_is_refused_where_no_refiner_reads_the_future(world):
    model = world["agent"].model
    features, tokens, mask, noise = _inputs(world)
    same = lambda proposal, imagined: imagined  # noqa: E731
    with pytest.raises(ValueError, match="does not refine"):
        model.act(features, tokens, mask, noise=noise, mode="proposal", future_for=same)
    with pytest.raises(ValueError, match="rounds=1, not 2"):
        model.act(features, tokens, mask, noise=noise, rounds=2, future_for=same)
    with pytest.raises(ValueError, match=r"shape \(1, 32, 112\), got \(32, 112\)"):
        model.act(features, tokens, mask, noise=noise, future_for=lambda proposal, imagined: imagined[0])
    with pytest.raises(ValueError, match="got int"):
        model.act(features, tokens, mask, noise=noise, future_for=lambda proposal, imagined: 3)
    config = model.config
    blind = Eva(dataclasses.replace(config, refiner=dataclasses.replace(config.refiner, use_future=False)))
    with pytest.raises(ValueError, match="no future branch"):
        blind.act(features, tokens, mask, noise=noise, future_for=same)


def test_settings_and_requests_refuse_futures_they_cannot_use(world):
    with pytest.raises(ValueError, match="future='oracle'.*mode='proposal'"):
        DecisionSettings(future="oracle", mode="proposal")
    with pytest.raises(ValueError, match="rounds=1, got 2"):
        DecisionSettings(future="current", rounds=2)
    assert DecisionSettings(future="oracle", mode="proposal", refine=True).refines
    env = make_env(TASK, resolution=RESOLUTION)
    for future in ("mean", "shuffled"):
        with pytest.raises(ValueError, match=f"future='{future}' reads the run's reference futures"):
            DecisionLoop(world["agent"], env, DecisionSettings(future=future))
    env.close()
    with pytest.raises(ValueError, match="'bogus'"):
        EvalRequest(future="bogus")
    with pytest.raises(ValueError, match="mode='refined' and rounds=1"):
        EvalRequest(future="oracle", mode="proposal")


# -- eval ------------------------------------------------------------------------------------------
def test_eval_under_a_future_writes_its_own_file_and_reuses_it(tiny_run, tmp_path):
    run = private_copy(tiny_run, tmp_path / "run")
    request = EvalRequest(future="current", episodes_per_task=1, max_steps=16)
    first = run_evaluation(run, request)
    assert first.path.name.endswith("_f-current.json") and not first.reused
    assert first.data["settings"]["future"] == "current"
    (episode,) = first.data["episodes"]
    assert len(episode["change"]) == episode["decisions"] >= 1
    assert all(c >= 0 for c in episode["change"]) and any(c > 0 for c in episode["change"])
    assert len(episode["refinement"]) == episode["decisions"]
    second = run_evaluation(run, request)
    assert second.reused and second.path == first.path and second.data == first.data


def test_result_names_mark_a_substituted_future_only():
    assert result_name("stage3", "refined", 10, 8, future="oracle") == "stage3_refined_s10_k8_f-oracle.json"
    assert result_name("stage3", "refined", 10, 8) == "stage3_refined_s10_k8.json"
    assert result_name("stage3", "refined", 10, 8, future="imagined") == "stage3_refined_s10_k8.json"


# -- the references and the measures -----------------------------------------------------------------
def _demo(key: str, features: torch.Tensor) -> Episode:
    return Episode(
        key=key,
        task=TASK,
        instruction="reach",
        features=features,
        actions=torch.zeros(features.shape[0], 4),
        text_tokens=torch.zeros(1, 3),
        text_mask=torch.ones(1, dtype=torch.bool),
    )


def test_the_mean_future_weights_every_future_frame_once():
    a = torch.arange(3 * 2 * 2, dtype=torch.float32).reshape(3, 2, 2)
    b = -torch.arange(5 * 2 * 2, dtype=torch.float32).reshape(5, 2, 2)
    short = _demo("short", torch.ones(2, 2, 2))  # no frame 2 steps ahead: contributes nothing
    mean = mean_future([_demo("a", a), _demo("b", b), short], 2)
    expected = torch.cat([a[2:], b[2:]]).mean(dim=0)
    assert mean.shape == (2, 2) and torch.allclose(mean, expected)
    with pytest.raises(ValueError, match="longer than 5 steps"):
        mean_future([_demo("a", a), _demo("b", b)], 5)
    with pytest.raises(ValueError, match="n"):
        mean_future([_demo("a", a)], 0)


def test_the_shuffled_future_is_the_bank_entry_of_the_key_mod_m():
    bank = torch.randn(5, 3, 2)
    references = FutureReferences(mean=torch.zeros(3, 2), bank=bank, description={})
    for key in (0, 4, 5, 12, 2**62 + 1):
        assert torch.equal(references.shuffled(key), bank[key % 5])
    with pytest.raises(ValueError, match=r"\(3, 2\) and \(5, 3, 3\)"):
        FutureReferences(mean=torch.zeros(3, 2), bank=torch.zeros(5, 3, 3), description={})


def test_refinement_size_is_the_l2_norm_over_each_whole_chunk():
    proposal = torch.zeros(2, 2, 2)
    refined = torch.tensor([[[3.0, 0.0], [0.0, 4.0]], [[1.0, 1.0], [1.0, 1.0]]])
    assert torch.equal(refinement_size(refined, proposal), torch.tensor([5.0, 2.0]))
    assert torch.equal(refinement_size(proposal, proposal), torch.zeros(2))
