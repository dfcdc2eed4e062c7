"""EvaAgent: frozen encoders + normaliser + Eva as one deployable policy (paper Sec. 3.6)."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch

from eva_lab.agent import Encoded, EvaAgent, frozen_encoders, policy_sidecar
from eva_lab.config import preset
from eva_lab.data.normalize import ActionNormalizer
from eva_lab.encoders import encode_views
from eva_lab.envs import Observation
from eva_lab.eval.rollout import single_thread
from eva_lab.model.checkpoint import save_checkpoint
from eva_lab.model.eva import Eva
from eva_lab.run import RunDir

CONFIG = preset("tiny")
NORMALIZER = ActionNormalizer(mean=np.array([0.1, -0.2, 0.0, 0.5]), std=np.array([0.5, 0.25, 2.0, 1.0]))


def random_observation(seed: int, size: int = 64) -> Observation:
    rng = np.random.default_rng(seed)
    images = {view: rng.integers(0, 256, size=(size, size, 3), dtype=np.uint8) for view in CONFIG.vision.views}
    return Observation(images=images, ee_pos=np.zeros(3), state=np.zeros(1))


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    with single_thread():  # two shared CPU cores: intra-op threads only contend
        yield


@pytest.fixture(scope="module")
def encoders():
    return frozen_encoders(CONFIG.vision.encoder, CONFIG.text.encoder)


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return Eva(CONFIG).eval()


@pytest.fixture()
def agent(model, encoders):
    return EvaAgent(CONFIG, model, encoders[0], encoders[1], NORMALIZER)


def noise(batch: int, seed: int = 0) -> torch.Tensor:
    return torch.randn((batch, CONFIG.action.horizon, CONFIG.action.dim), generator=torch.Generator().manual_seed(seed))


def test_decide_returns_raw_chunk_features_and_decision(agent, encoders):
    obs = random_observation(0)
    out = agent.decide(obs, "reach the goal", mode="refined", noise=noise(1))
    assert out.actions.shape == (CONFIG.action.horizon, CONFIG.action.dim) and out.actions.dtype == np.float32
    np.testing.assert_allclose(
        out.actions, NORMALIZER.unnormalize(out.decision.executed[0].numpy()), rtol=1e-5, atol=1e-6
    )
    expected = encode_views(encoders[0], {v: obs.images[v][None] for v in CONFIG.vision.views}, CONFIG.vision.views)
    assert out.features.shape == (CONFIG.vision.num_tokens, CONFIG.vision.feature_dim)
    torch.testing.assert_close(out.features, expected[0])
    assert out.encode_ms > 0
    assert set(out.decision.timings_ms) >= {"current", "proposal", "imagination", "refinement", "total"}


def test_modes_execute_proposal_or_refinement_from_the_same_noise(agent):
    obs = random_observation(1)
    proposal = agent.decide(obs, "reach the goal", mode="proposal", noise=noise(1, 5))
    refined = agent.decide(obs, "reach the goal", mode="refined", noise=noise(1, 5))
    torch.testing.assert_close(proposal.decision.proposal, refined.decision.proposal)
    np.testing.assert_allclose(
        proposal.actions, NORMALIZER.unnormalize(refined.decision.proposal[0].numpy()), rtol=1e-5, atol=1e-6
    )
    assert not np.allclose(proposal.actions, refined.actions)
    again = agent.decide(obs, "reach the goal", mode="refined", noise=noise(1, 5))
    np.testing.assert_array_equal(again.actions, refined.actions)


def test_text_tokens_are_encoded_once_per_instruction(agent, monkeypatch):
    calls = []
    original = agent.text.encode
    monkeypatch.setattr(
        agent.text, "encode", lambda texts, max_tokens: calls.append(list(texts)) or original(texts, max_tokens)
    )
    for seed in range(3):
        agent.decide(random_observation(seed), "open the drawer", mode="proposal", noise=noise(1, seed))
    agent.decide(random_observation(0), "press the button", mode="proposal", noise=noise(1))
    assert calls == [["open the drawer"], ["press the button"]]
    tokens = agent.instruction_tokens("open the drawer")
    assert tokens.ndim == 2 and tokens.shape[1] == CONFIG.text.dim and tokens.shape[0] <= CONFIG.text.max_tokens


def test_batched_decision_matches_single_decisions(agent):
    observations = [random_observation(2), random_observation(3)]
    instructions = ["reach the goal", "close the drawer with the gripper quickly"]  # different token lengths
    batch_noise = noise(2, 9)
    batched = agent.decide(observations, instructions, mode="refined", noise=batch_noise)
    assert batched.actions.shape == (2, CONFIG.action.horizon, CONFIG.action.dim)
    assert batched.features.shape == (2, CONFIG.vision.num_tokens, CONFIG.vision.feature_dim)
    for i, (obs, text) in enumerate(zip(observations, instructions)):
        single = agent.decide(obs, text, mode="refined", noise=batch_noise[i : i + 1])
        np.testing.assert_allclose(batched.actions[i], single.actions, rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="2 instructions for 3 observations"):
        agent.decide(observations + observations[:1], instructions, noise=noise(3))


def test_from_run_loads_the_checkpoint_normaliser_and_encoders(tmp_path, model, agent):
    run = RunDir(tmp_path / "run")
    run.ensure_config(config=CONFIG)
    NORMALIZER.save(run.normalization)
    save_checkpoint(
        run.checkpoint("stage3"), model, CONFIG, {"stage": 3, "variant": "", "step": 1, "steps": 1, "proposal_steps": 3}
    )
    loaded = EvaAgent.from_run(run.root, "stage3")
    assert (loaded.vision.name, loaded.text.name) == (CONFIG.vision.encoder, CONFIG.text.encoder)
    assert loaded.vision is agent.vision and loaded.text is agent.text  # built once per process
    obs = random_observation(4)
    np.testing.assert_array_equal(
        loaded.decide(obs, "reach the goal", noise=noise(1, 2)).actions,
        agent.decide(obs, "reach the goal", noise=noise(1, 2)).actions,
    )


def test_agent_refuses_a_normaliser_of_another_action_dimension(model, encoders):
    with pytest.raises(ValueError, match="d_a=3"):
        EvaAgent(CONFIG, model, encoders[0], encoders[1], ActionNormalizer(mean=np.zeros(3), std=np.ones(3)))


def test_deciding_from_encoded_features_equals_deciding_from_the_observation(agent):
    obs = [random_observation(5), random_observation(6)]
    encoded = agent.encode_observation(obs[0])
    assert encoded.features.shape == (CONFIG.vision.num_tokens, CONFIG.vision.feature_dim) and encoded.ms > 0
    direct = agent.decide(obs[0], "reach the goal", noise=noise(1, 3))
    reused = agent.decide(obs[0], "reach the goal", noise=noise(1, 3), encoded=encoded)
    np.testing.assert_array_equal(reused.actions, direct.actions)
    torch.testing.assert_close(reused.features, direct.features, rtol=0, atol=0)
    assert reused.encode_ms == encoded.ms
    batch = agent.decide(obs, "reach the goal", noise=noise(2, 4), encoded=agent.encode_observation(obs))
    np.testing.assert_array_equal(batch.actions, agent.decide(obs, "reach the goal", noise=noise(2, 4)).actions)
    with pytest.raises(ValueError, match="encoded features have shape"):
        agent.decide(obs, "reach the goal", noise=noise(2), encoded=encoded)


def test_a_refined_proposal_decision_executes_the_proposal_and_keeps_the_refined_chunk(agent):
    obs = random_observation(7)
    shown = agent.decide(obs, "reach the goal", mode="proposal", refine=True, rounds=2, noise=noise(1, 8))
    refined = agent.decide(obs, "reach the goal", mode="refined", rounds=2, noise=noise(1, 8))
    plain = agent.decide(obs, "reach the goal", mode="proposal", noise=noise(1, 8))
    np.testing.assert_array_equal(shown.actions, plain.actions)
    np.testing.assert_array_equal(shown.actions, shown.proposal_actions)
    np.testing.assert_array_equal(shown.refined_actions, refined.actions)
    assert plain.refined_actions is None and refined.refined_actions is not None


def test_imagine_prefix_pads_the_executed_prefix_with_the_stationary_action(agent, model, encoders):
    import dataclasses

    chunk = np.linspace(-1, 1, CONFIG.action.horizon * CONFIG.action.dim, dtype=np.float32).reshape(
        CONFIG.action.horizon, CONFIG.action.dim
    )
    padded = agent.prefix_chunk(chunk, keep=3).numpy()
    np.testing.assert_array_equal(padded[:3], NORMALIZER.normalize(chunk[:3]))
    np.testing.assert_array_equal(
        padded[3:], np.broadcast_to(NORMALIZER.stationary("delta", chunk[2]), padded[3:].shape)
    )
    absolute = dataclasses.replace(CONFIG, action=dataclasses.replace(CONFIG.action, kind="absolute"))
    holding = EvaAgent(absolute, model, encoders[0], encoders[1], NORMALIZER).prefix_chunk(chunk, keep=3).numpy()
    np.testing.assert_array_equal(holding[3:], np.broadcast_to(NORMALIZER.normalize(chunk[2]), holding[3:].shape))
    with pytest.raises(ValueError, match="keep must be an integer"):
        agent.prefix_chunk(chunk, keep=0)

    features = agent.encode_observation(random_observation(9)).features
    futures = agent.imagine_prefix(features, [chunk, -chunk], keep=3)
    assert futures.shape == (2, CONFIG.vision.num_tokens, CONFIG.vision.feature_dim)
    with torch.no_grad():
        state = model.imaginer.encode_current(features[None])
        expected = model.imaginer.imagine(state, agent.prefix_chunk(-chunk, 3)[None])[0]
    torch.testing.assert_close(futures[1], expected)


def test_bad_observations_are_refused_naming_the_view_and_what_was_expected(agent):
    good = random_observation(7)
    other = {view: image for view, image in good.images.items() if view != "eye_in_hand"}
    float_image = {**good.images, "agentview": good.images["agentview"] / 255.0}
    gray = {**good.images, "agentview": good.images["agentview"][..., 0]}
    refused = {
        "lacks the view(s) ['eye_in_hand']": Observation(other, good.ee_pos, good.state),
        "images['agentview'] must be a uint8 (H, W, 3) image, got an array of dtype float64": Observation(
            float_image, good.ee_pos, good.state
        ),
        "shape (64, 64)": Observation(gray, good.ee_pos, good.state),
        "images must map view names to images, got NoneType": Observation(None, good.ee_pos, good.state),
        "expected an eva_lab.envs.Observation or a sequence of them, got dict": good.images,
    }
    for message, observation in refused.items():
        with pytest.raises(ValueError, match=re.escape(message)):
            agent.decide(observation, "reach the goal", noise=noise(1))
        with pytest.raises(ValueError, match=re.escape(message)):
            agent.encode_observation(observation)
    small = random_observation(8, size=32)
    with pytest.raises(ValueError, match="images of one batch must share one size"):
        agent.decide([good, small], "reach the goal", noise=noise(2))


def test_bad_decision_options_are_refused_before_the_model_runs(agent):
    obs, horizon, dim = random_observation(9), CONFIG.action.horizon, CONFIG.action.dim
    refused = {
        f"noise has shape (1, 3, {dim})": {"noise": torch.zeros(1, 3, dim)},
        "noise must be a float32 torch.Tensor of shape (B, H=8, d_a=4), got ndarray": {"noise": np.zeros((1, 8, 4))},
        "got dtype torch.float64": {"noise": torch.zeros(1, horizon, dim, dtype=torch.float64)},
        "generator must be a torch.Generator or None, got int": {"generator": 5},
        "encoded must be what encode_observation returns": {"encoded": torch.zeros(3)},
        "refine must be true or false, got 'yes'": {"mode": "proposal", "refine": "yes"},
        "mode must be one of": {"mode": "bogus"},
        "steps must be an integer >= 0": {"steps": -1},
        "rounds must be a positive integer": {"rounds": 0},
    }
    for message, options in refused.items():
        with pytest.raises(ValueError, match=re.escape(message)):
            agent.decide(obs, "reach the goal", **options)
    with pytest.raises(ValueError, match="instruction must be a string or a sequence of strings, got 5"):
        agent.decide(obs, 5)
    features = agent.encode_observation(obs).features
    with pytest.raises(ValueError, match="encoded features have shape"):
        agent.decide(obs, "reach the goal", encoded=Encoded(features.double(), 1.0))
    with pytest.raises(ValueError, match=re.escape("a chunk must have shape (H=8, d_a=4), got (8, 5)")):
        agent.prefix_chunk(np.zeros((horizon, 5)), 2)
    with pytest.raises(ValueError, match="a chunk must hold finite actions"):
        agent.prefix_chunk(np.full((horizon, dim), np.nan), 2)
    with pytest.raises(ValueError, match="features must be float32"):
        agent.imagine_prefix(features.double(), [np.zeros((horizon, dim))], 2)
    with pytest.raises(ValueError, match=re.escape("tensor of shape (N, d_v)=(32, 112), got shape (5, 7)")):
        agent.current_tokens(torch.zeros(5, 7))


def test_from_run_refuses_a_bogus_device_and_a_checkpoint_without_a_policy(tmp_path, model):
    run = RunDir(tmp_path / "run")
    run.ensure_config(config=CONFIG)
    NORMALIZER.save(run.normalization)
    meta = {"stage": 1, "variant": "", "step": 1, "steps": 1}
    save_checkpoint(run.checkpoint("stage1"), torch.nn.ModuleDict({"world_model": model.world_model}), CONFIG, meta)
    with pytest.raises(ValueError, match="device must be a torch device such as 'cpu' or 'cuda', got 'bogus'"):
        EvaAgent.from_run(run.root, "stage1", device="bogus")
    with pytest.raises(ValueError, match=r"'stage1' .* not a Stage 2 or 3 policy .*eva-lab train --run .* --stage 2"):
        EvaAgent.from_run(run.root, "stage1")
    with pytest.raises(ValueError, match="not a Stage 2 or 3 policy"):
        policy_sidecar(run.root, "stage1")
