"""The world model W (paper Sec. 3.3): fast path == joint pass, c_t action-independence, gradients, input checks."""

from __future__ import annotations

import pytest
import torch

from eva_lab.config import WorldModelConfig, preset
from eva_lab.model.world_model import WorldModel

CONFIG = preset("tiny")
N, D_V = CONFIG.vision.num_tokens, CONFIG.vision.feature_dim
H, D_A = CONFIG.action.horizon, CONFIG.action.dim
B = 4


def _model(config=CONFIG, seed=0) -> WorldModel:
    torch.manual_seed(seed)
    return WorldModel(config).eval()


def _features(batch=B, seed=1, config=CONFIG) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(batch, config.vision.num_tokens, config.vision.feature_dim, generator=g)


def _actions(batch=B, seed=2, scale=1.0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return scale * torch.randn(batch, H, D_A, generator=g)


@pytest.mark.parametrize(
    "config",
    [CONFIG, CONFIG.replace(world_model=WorldModelConfig(dim=48, depth=3, heads=4, mlp_ratio=2.0))],
    ids=["tiny", "depth3-heads4"],
)
def test_fast_path_equals_joint_pass(config):
    wm = _model(config)
    features, actions = _features(config=config), _actions()
    with torch.no_grad():
        future, c_t = wm(features, actions)
        current = wm.encode_current(features)
        imagined = wm.imagine(current, actions)
    assert (current.c_t - c_t).abs().max() <= 1e-5
    assert (imagined - future).abs().max() <= 1e-5
    assert future.shape == (B, config.vision.num_tokens, config.vision.feature_dim)
    assert c_t.shape == (B, config.vision.num_tokens, config.world_model.dim)


def test_repeated_current_state_imagines_several_candidates_per_state():
    wm, features = _model(), _features(batch=2)
    candidates = _actions(batch=6)
    with torch.no_grad():
        imagined = wm.imagine(wm.encode_current(features).repeat_interleave(3), candidates)
        joint, _ = wm(features.repeat_interleave(3, 0), candidates)
    assert (imagined - joint).abs().max() <= 1e-5


def assert_c_t_action_invariant(wm: WorldModel, features: torch.Tensor) -> None:
    """c_t is bitwise the same for expert, zero, Gaussian and batch-shuffled action chunks."""
    expert = _actions(seed=7)
    chunks = {
        "expert": expert,
        "zero": wm.dummy_actions(features.shape[0]),
        "gaussian": _actions(seed=8),
        "gaussian-wide": _actions(seed=9, scale=10.0),
        "batch-shuffled": expert[torch.tensor([3, 0, 2, 1])],
    }
    with torch.no_grad():
        reference = wm(features, expert)[1]
        for name, actions in chunks.items():
            assert torch.equal(wm(features, actions)[1], reference), f"c_t changed under {name} actions"


def test_c_t_is_bitwise_independent_of_the_actions():
    assert_c_t_action_invariant(_model(), _features())


def test_a_leaky_mask_breaks_the_invariance_check():
    wm = _model()
    wm.mask = torch.ones_like(wm.mask)  # current tokens may now attend to actions and queries
    with pytest.raises(AssertionError, match="c_t changed"):
        assert_c_t_action_invariant(wm, _features())


def test_imagined_future_depends_on_the_actions():
    wm, features = _model(), _features()
    with torch.no_grad():
        a, _ = wm(features, _actions(seed=3))
        b, _ = wm(features, _actions(seed=4))
        zero, _ = wm(features, wm.dummy_actions(B))
    assert (a - b).abs().max() > 1e-4
    assert (a - zero).abs().max() > 1e-4


def _trained(loss: torch.Tensor, wm: WorldModel) -> set[str]:
    """Names of the parameters ``loss`` gives a non-zero gradient."""
    wm.zero_grad()
    loss.backward()
    return {name for name, p in wm.named_parameters() if p.grad is not None and bool(p.grad.abs().sum() > 0)}


DEPTHS = [CONFIG, CONFIG.replace(world_model=WorldModelConfig(dim=32, depth=1, heads=2, mlp_ratio=2.0))]


@pytest.mark.parametrize("config", DEPTHS, ids=["tiny", "depth1"])
def test_l_wm_alone_trains_every_parameter(config):
    """No parameter of W is left at its initialisation by Stage 1 (L_wm only; paper Sec. 3.3)."""
    wm = _model(config).train()
    future, _ = wm(_features(config=config), _actions())
    trained = _trained((future - torch.randn_like(future)).abs().mean(), wm)
    assert trained == {name for name, _ in wm.named_parameters()}


@pytest.mark.parametrize("config", DEPTHS, ids=["tiny", "depth1"])
def test_every_parameter_c_t_reads_is_trained_by_l_wm(config):
    """What a Stage 1 probe or the ``wm-frozen`` variant reads (c_t) depends only on L_wm-trained parameters."""
    wm = _model(config).train()
    features = _features(config=config)
    future, _ = wm(features, _actions())
    by_l_wm = _trained((future - torch.randn_like(future)).abs().mean(), wm)
    read_by_c_t = _trained(wm.encode_current(features).c_t.pow(2).mean(), wm)
    assert read_by_c_t and read_by_c_t <= by_l_wm


def test_dummy_actions_are_a_zero_chunk():
    wm = _model()
    dummy = wm.dummy_actions(3)
    assert dummy.shape == (3, H, D_A) and bool((dummy == 0).all())


NAN_FEATURES = _features(batch=2).index_put_(
    (torch.tensor(0), torch.tensor(1), torch.tensor(2)), torch.tensor(float("nan"))
)
INF_ACTIONS = _actions(batch=2).index_put_(
    (torch.tensor(1), torch.tensor(0), torch.tensor(0)), torch.tensor(float("inf"))
)


@pytest.mark.parametrize(
    "features, actions, match",
    [
        (torch.zeros(N, D_V), _actions(batch=2), r"features has shape \(32, 112\) \(rank 2\)"),
        (torch.zeros(2, N + 1, D_V), _actions(batch=2), "features has shape .*dimension 1 should be 32"),
        (torch.zeros(2, N, D_V - 1), _actions(batch=2), "features has shape .*dimension 2 should be 112"),
        (_features(batch=2), torch.zeros(2, H * D_A), "actions has shape .*rank 2"),
        (_features(batch=2), torch.zeros(2, H + 1, D_A), "actions has shape .*dimension 1 should be 8"),
        (_features(batch=2), torch.zeros(2, H, D_A + 3), "actions has shape .*dimension 2 should be 4"),
        (
            _features(batch=2),
            torch.zeros(2, H, D_A, dtype=torch.long),
            r"actions has dtype torch.int64; expected torch.float32",
        ),
        (_features(batch=2).double(), _actions(batch=2), r"features has dtype torch.float64; expected torch.float32"),
        (_features(batch=2), _actions(batch=2).double(), r"actions has dtype torch.float64; expected torch.float32"),
        (NAN_FEATURES, _actions(batch=2), r"features contains 1 NaN/inf"),
        (_features(batch=2), INF_ACTIONS, r"actions contains 1 NaN/inf"),
        (torch.zeros(0, N, D_V), torch.zeros(0, H, D_A), "features has an empty batch"),
        (_features(batch=2), _actions(batch=3), "batch sizes differ"),
    ],
    ids=[
        "features-rank",
        "features-tokens",
        "features-width",
        "actions-rank",
        "actions-horizon",
        "actions-dim",
        "actions-int",
        "features-float64",
        "actions-float64",
        "features-nan",
        "actions-inf",
        "empty-batch",
        "batch-mismatch",
    ],
)
def test_bad_inputs_raise_naming_the_tensor(features, actions, match):
    wm = _model()
    with pytest.raises(ValueError, match=match):
        wm(features, actions)


def test_fast_path_checks_its_inputs_too():
    wm = _model()
    with pytest.raises(ValueError, match="features has shape"):
        wm.encode_current(torch.zeros(2, N, D_V + 1))
    current = wm.encode_current(_features(batch=2))
    with pytest.raises(ValueError, match="actions has shape .*dimension 2 should be 4"):
        wm.imagine(current, torch.zeros(2, H, D_A + 1))
    with pytest.raises(ValueError, match="batch sizes differ"):
        wm.imagine(current, _actions(batch=3))


def test_half_precision_features_meet_the_float32_statistics_and_autocast_inputs_are_accepted():
    wm = _model()
    features, actions = _features(batch=2), _actions(batch=2)
    with torch.no_grad():
        reference = wm(features, actions)[0]
        assert torch.allclose(wm(features.half(), actions)[0], reference, atol=1e-2)  # promoted, as before
        with torch.autocast("cpu", dtype=torch.bfloat16):
            wm.imagine(wm.encode_current(features), actions.bfloat16())
    with pytest.raises(ValueError, match="actions has dtype torch.float16; expected torch.float32"):
        wm(features, actions.half())  # outside autocast a half chunk would reach a float32 matmul


def test_feature_statistics_standardise_the_input_and_map_the_prediction_back():
    from eva_lab.model.features import FeatureNorm

    torch.manual_seed(0)
    config = preset("tiny")
    wm = WorldModel(config).eval()
    d_v = config.vision.feature_dim
    frames = [torch.randn(5, config.vision.num_tokens, d_v) * 3 + 6 for _ in range(3)]
    wm.feature_norm.fit(frames)
    stacked = torch.cat(frames).reshape(-1, d_v)
    torch.testing.assert_close(wm.feature_norm.mean, stacked.mean(0), rtol=0, atol=1e-5)
    torch.testing.assert_close(wm.feature_norm.std, stacked.std(0, unbiased=False), rtol=0, atol=1e-5)
    x = frames[0][:2]
    torch.testing.assert_close(wm.feature_norm.unnormalize(wm.feature_norm.normalize(x)), x, rtol=0, atol=1e-5)
    with torch.no_grad():  # an untrained head predicts about the dataset mean, not zero
        future, _ = wm(x, torch.zeros(2, config.action.horizon, config.action.dim))
        assert (future.mean((0, 1)) - wm.feature_norm.mean).abs().max() < 0.5
    with pytest.raises(ValueError, match="channels"):
        FeatureNorm(d_v).fit([torch.zeros(2, d_v + 1)])
