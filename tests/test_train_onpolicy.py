"""Training on the states the policy visits and on grounded futures.

Toy sampler data as in ``test_samplers.py``: one token of width 2 whose value is [t, episode], 1-D
actions, H = 4, a fixed normaliser (mean 2, std 4). End to end: a tiny run through DemoWriter and
``encode_run`` with stand-in encoders (``test_train.py``): demonstrations show two visual modes
(features +p / -p, actions (+1, 0, 0, 0) / (-1, 0, 0, 0)); the on-policy episodes show a third state
(features ~ 0) that no demonstration contains, where the expert's label is (0, 1, 0, 0).
"""

from __future__ import annotations

import dataclasses
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import eva_lab.train.pipeline as pipeline
from eva_lab.config import ActionConfig, EvaConfig, TextConfig, VisionConfig, preset
from eva_lab.data.demos import Demo, DemoWriter
from eva_lab.data.episodes import Episode
from eva_lab.data.labels import DecisionLabels
from eva_lab.data.normalize import ActionNormalizer
from eva_lab.data.samplers import GroundedSampler, LabelledSampler, Sampler, make_sampler
from eva_lab.model.policy import FlowPolicy
from eva_lab.model.refiner import Refiner
from eva_lab.model.world_model import WorldModel
from eva_lab.run import RunDir
from eva_lab.train.distributed import DistContext
from eva_lab.train.load import load_eva, stale_inputs, stale_start
from eva_lab.train.pipeline import train_checkpoint, train_stage
from eva_lab.train.stages import RefinerObjective
from eva_lab.train.training_data import TrainingData, onpolicy_episodes
from eva_lab.train.variants import parse_variant
from probes.onpolicy import Unit
from probes.study import training_done
from tests.test_train import _FakeText, _FakeVision, make_run, tiny_config, weights

H = 4
NORM = ActionNormalizer(mean=np.array([2.0]), std=np.array([4.0]))
TOY = EvaConfig(
    name="toy",
    vision=VisionConfig(views=("v",), patches_per_view=1, feature_dim=2),
    text=TextConfig(dim=3, max_tokens=8),
    action=ActionConfig(dim=1, horizon=H, kind="delta"),
)


def toy_episode(index: int, actions: list[float], labels: DecisionLabels | None = None) -> Episode:
    """Frame t's single token is [t, index]."""
    T = len(actions)
    features = torch.stack([torch.arange(T, dtype=torch.float32), torch.full((T,), float(index))], dim=1)[:, None, :]
    tokens, mask = torch.ones(2, 3), torch.ones(2, dtype=torch.bool)
    return Episode(f"demo_{index}", "toy", "go", features, torch.tensor(actions)[:, None], tokens, mask, labels)


def toy_labels(steps: list[int], base: float) -> DecisionLabels:
    """Decision d's expert chunk is base + 10 d + h (h = 0..H-1): every value names its decision."""
    chunks = [[[base + 10 * d + h] for h in range(H)] for d in range(len(steps))]
    return DecisionLabels(np.array(steps), np.array(chunks, np.float32), np.zeros(len(steps), bool))


DEMOS = [toy_episode(0, [1.0, 2.0, 3.0, 4.0, 5.0]), toy_episode(1, [11.0, 12.0, 13.0, 14.0, 15.0, 16.0, 17.0])]
ONPOLICY = [
    toy_episode(2, [0.5] * 6, toy_labels([0, 3, 5], 100.0)),  # a decision at the last frame too
    toy_episode(3, [0.5] * 3, toy_labels([0, 1], 200.0)),
]
DEMO_SAMPLES, DECISIONS = 4 + 6, 3 + 2


# -- variants ------------------------------------------------------------------------------
def test_new_variants_have_canonical_names_and_leave_the_config_unchanged():
    config = preset("tiny")
    names = {
        (3, "onpolicy"): "stage3-onpolicy",
        (3, "future-true"): "stage3-future-true",
        (3, "future-mix+no-proposal"): "stage3-no-proposal+future-mix",
        (3, "onpolicy+wm-onpolicy"): "stage3-wm-onpolicy+onpolicy",
        (3, "onpolicy+no-future"): "stage3-no-future+onpolicy",
        (3, "wm-onpolicy"): "stage3-wm-onpolicy",
        (3, "finetune"): "stage3-finetune",
        (3, "finetune+onpolicy"): "stage3-onpolicy+finetune",
        (3, "finetune+wm-onpolicy"): "stage3-wm-onpolicy+finetune",
        (1, "onpolicy"): "stage1-onpolicy",
    }
    for (stage, text), name in names.items():
        assert parse_variant(stage, text).checkpoint_name == name
    for text in ("onpolicy", "future-true", "future-mix", "wm-onpolicy", "finetune"):
        assert parse_variant(3, text).apply(config) == config
    assert parse_variant(3, "future-true+finetune").init_checkpoint == "stage3"
    assert parse_variant(3, "future-true").init_checkpoint is None
    assert parse_variant(1, "onpolicy").apply(config) == config
    assert parse_variant(3, "wm-onpolicy").imagination_checkpoint == "stage1-onpolicy"
    assert parse_variant(3, "wm-stage1").imagination_checkpoint == "stage1"
    assert parse_variant(3, "onpolicy").imagination_checkpoint is None
    sources = {t: parse_variant(3, t).future_source for t in ("", "onpolicy", "future-true", "future-mix")}
    assert sources == {"": "imagined", "onpolicy": "imagined", "future-true": "true", "future-mix": "mix"}
    assert parse_variant(3, "future-mix").grounded and not parse_variant(3, "onpolicy").grounded


@pytest.mark.parametrize(
    ("stage", "text", "message"),
    [
        (3, "future-true+future-mix", "future-true feeds the refiner the true future always, future-mix half"),
        (3, "no-future+future-true", "future-true chooses the future the refiner reads, and no-future removes"),
        (3, "no-future+future-mix", "future-mix chooses the future"),
        (3, "onpolicy+future-true", "cached for the training demonstrations' frames only"),
        (3, "future-mix+onpolicy", "future-mix's true futures are cached"),
        (3, "wm-stage1+future-true", "wm-stage1 chooses the world model that imagines, but future-true reads"),
        (3, "wm-onpolicy+future-mix", "wm-onpolicy chooses the world model that imagines"),
        (3, "steps-1+future-true", "cached proposals sampled with the config's policy.euler_steps"),
        (3, "no-future+wm-onpolicy", "wm-onpolicy changes only the imagination, which no-future removes"),
        (3, "wm-stage1+wm-onpolicy", "both choose the world model that imagines"),
        (3, "no-future+finetune", "finetune starts from stage3's refiner, .* but no-future removes one of its"),
        (3, "finetune+no-proposal", r"but no-proposal removes one of its branches; .* \(drop finetune\)"),
        (1, "wm-frozen", "from: onpolicy .Stage 1 has no variants in the paper"),
        (1, "future-true", "unknown Stage 1 variant token 'future-true'"),
        (2, "onpolicy", "unknown Stage 2 variant token 'onpolicy'"),
    ],
)
def test_meaningless_variant_combinations_are_refused_saying_why(stage, text, message):
    with pytest.raises(ValueError, match=message):
        parse_variant(stage, text)


# -- samplers ------------------------------------------------------------------------------
# (episode, t[, n]) of two batches of 6 per stage, seed 11, drawn by the samplers of commit b39baa8
# before the on-policy samplers existed: the paper's samplers must keep drawing exactly these.
BEFORE = {
    1: [[(0, 1, 1), (1, 5, 1), (0, 0, 1), (1, 3, 1), (0, 3, 1), (1, 3, 3)],
        [(1, 4, 2), (0, 1, 3), (1, 4, 2), (0, 2, 1), (1, 4, 2), (1, 5, 1)]],
    2: [[(0, 1), (1, 5), (0, 0), (1, 3), (0, 3), (1, 3)], [(0, 1), (0, 0), (1, 3), (1, 3), (0, 2), (0, 0)]],
    3: [[(0, 1), (1, 5), (0, 0), (1, 3), (0, 3), (1, 3)], [(0, 1), (0, 0), (1, 3), (1, 3), (0, 2), (0, 0)]],
}  # fmt: skip


def _rows(batch: dict[str, torch.Tensor], stage: int) -> list[tuple[int, ...]]:
    columns = [batch["episode"], batch["t"]] + ([batch["horizon"]] if stage == 1 else [])
    return [tuple(int(x) for x in row) for row in zip(*columns)]


def test_demonstration_only_samplers_draw_exactly_what_they_drew_before():
    for stage, expected in BEFORE.items():
        sampler = make_sampler(stage, DEMOS, TOY, NORM, seed=11, labelled=())
        assert type(sampler) is Sampler
        assert [_rows(sampler.sample(6), stage) for _ in range(2)] == expected
    assert "labelled" not in make_sampler(3, DEMOS, TOY, NORM, seed=11).sample(4)


def test_a_labelled_sample_carries_its_decisions_normalised_expert_chunk_and_its_frames_features():
    sampler = make_sampler(3, DEMOS, TOY, NORM, seed=0, labelled=ONPOLICY)
    assert isinstance(sampler, LabelledSampler) and len(sampler) == DEMO_SAMPLES + DECISIONS
    batch = sampler.sample(400)
    labelled = batch["labelled"]
    assert labelled.any() and (~labelled).any()
    by_episode = {2: ONPOLICY[0], 3: ONPOLICY[1]}
    for i in labelled.nonzero().flatten().tolist():
        episode, t = int(batch["episode"][i]), int(batch["t"][i])
        labels = by_episode[episode].labels
        d = labels.steps.tolist().index(t)
        assert torch.equal(batch["current"][i], torch.tensor([[float(t), float(episode)]]))
        assert torch.equal(batch["actions"][i], NORM.normalize(torch.from_numpy(labels.expert_actions[d])))
        assert bool(batch["valid"][i].all())
    plain = Sampler(3, DEMOS, TOY, NORM, seed=0)
    for i in (~labelled).nonzero().flatten().tolist():
        episode, t = int(batch["episode"][i]), int(batch["t"][i])
        assert episode in (0, 1) and t <= DEMOS[episode].length - 2
        position = plain.data.positions(batch["episode"][i : i + 1], batch["t"][i : i + 1])
        chunk, valid = plain.data.chunk(position, torch.tensor([min(H, DEMOS[episode].length - t)]))
        assert torch.equal(batch["actions"][i], chunk[0]) and torch.equal(batch["valid"][i], valid[0])


def test_the_union_of_demonstration_samples_and_decisions_is_drawn_uniformly():
    batch = make_sampler(3, DEMOS, TOY, NORM, seed=1, labelled=ONPOLICY).sample(15000)
    entries = len(batch["t"])
    fraction = float(batch["labelled"].float().mean())
    assert abs(fraction - DECISIONS / (DEMO_SAMPLES + DECISIONS)) < 0.02  # 1/3; demos only would give 0
    counts = torch.unique(batch["episode"] * 100 + batch["t"], return_counts=True)[1]
    assert len(counts) == DEMO_SAMPLES + DECISIONS
    expected = entries / (DEMO_SAMPLES + DECISIONS)  # 1000 each, sd ~31
    assert int(counts.min()) > expected - 130 and int(counts.max()) < expected + 130


def test_samplers_refuse_on_policy_or_grounded_data_where_they_do_not_apply():
    with pytest.raises(ValueError, match="without labels: \\['demo_5'\\]"):
        make_sampler(3, DEMOS, TOY, NORM, seed=0, labelled=[toy_episode(5, [1.0, 2.0])])
    with pytest.raises(ValueError, match="labelled data are for the Stage 3 sampler only, got stage 1"):
        make_sampler(1, DEMOS, TOY, NORM, seed=0, labelled=ONPOLICY)
    with pytest.raises(ValueError, match="labelled and grounded data do not combine"):
        make_sampler(3, DEMOS, TOY, NORM, seed=0, labelled=ONPOLICY, grounded=FakeGrounded.for_episodes(DEMOS, TOY, 1))


# -- grounded futures ----------------------------------------------------------------------
@dataclass
class FakeGrounded:
    """Stands in for :class:`eva_lab.train.grounded.GroundedFutures`: random cached proposals and futures."""

    samples: int
    tensors: dict[str, tuple[torch.Tensor, torch.Tensor]]
    identity: str = "fake-grounded"
    calls: list[str] = field(default_factory=list)

    @classmethod
    def for_episodes(cls, episodes: list[Episode], config: EvaConfig, samples: int, seed: int = 0) -> FakeGrounded:
        g = torch.Generator().manual_seed(seed)
        action, vision = config.action, config.vision
        tensors = {
            e.key: (
                torch.randn(e.length, samples, action.horizon, action.dim, generator=g),
                torch.randn(e.length, samples, vision.num_tokens, vision.feature_dim, generator=g).half(),
            )
            for e in episodes
        }
        return cls(samples, tensors)

    def for_episode(self, key: str) -> tuple[torch.Tensor, torch.Tensor]:
        self.calls.append(key)
        return self.tensors[key]


def test_the_grounded_sampler_serves_each_frames_cached_proposal_and_its_true_future():
    grounded = FakeGrounded.for_episodes(DEMOS, TOY, samples=3)
    sampler = make_sampler(3, DEMOS, TOY, NORM, seed=2, grounded=grounded)
    assert isinstance(sampler, GroundedSampler) and sorted(grounded.calls) == ["demo_0", "demo_1"]
    batch = sampler.sample(300)
    assert set(batch["proposal_index"].tolist()) == {0, 1, 2}
    for i in range(len(batch["t"])):
        e, t, p = int(batch["episode"][i]), int(batch["t"][i]), int(batch["proposal_index"][i])
        proposals, futures = grounded.tensors[DEMOS[e].key]
        assert t <= DEMOS[e].length - 2
        assert torch.equal(batch["proposal"][i], proposals[t, p])
        assert torch.equal(batch["true_future"][i], futures[t, p].float())
    # P = 1 draws the very (episode, t) of the paper's Stage 3 sampler, with the same expert chunks
    one = make_sampler(3, DEMOS, TOY, NORM, seed=2, grounded=FakeGrounded.for_episodes(DEMOS, TOY, samples=1))
    grounded_batch, plain_batch = one.sample(64), Sampler(3, DEMOS, TOY, NORM, seed=2).sample(64)
    for key in ("episode", "t", "current", "actions", "valid"):
        assert torch.equal(grounded_batch[key], plain_batch[key])


def test_the_grounded_sampler_refuses_a_cache_that_does_not_fit_the_episodes():
    grounded = FakeGrounded.for_episodes(DEMOS, TOY, samples=2)
    proposals, futures = grounded.tensors["demo_1"]
    grounded.tensors["demo_1"] = (proposals[:-1], futures)
    with pytest.raises(
        ValueError, match=r"grounded proposals of episode 'demo_1' have shape \(6, 2, 4, 1\); expected \(7, 2, 4, 1\)"
    ):
        make_sampler(3, DEMOS, TOY, NORM, seed=0, grounded=grounded)


def _refiner_objective(source: str) -> tuple[RefinerObjective, list[tuple]]:
    """A tiny-preset Stage 3 objective reading ``source`` futures, and the list its refiner's inputs land in."""
    config = preset("tiny")
    torch.manual_seed(0)
    objective = RefinerObjective(
        config, WorldModel(config), FlowPolicy(config), Refiner(config), 2, future_source=source
    ).eval()
    seen: list[tuple] = []
    objective.refiner.register_forward_hook(lambda module, args, out: seen.append(args))
    return objective, seen


def _grounded_batch(config: EvaConfig, batch_size: int) -> dict[str, torch.Tensor]:
    episodes = [
        Episode(f"demo_{i}", "t", "go", torch.randn(10, config.vision.num_tokens, config.vision.feature_dim),
                torch.randn(10, config.action.dim), torch.randn(3, config.text.dim), torch.ones(3, dtype=torch.bool))
        for i in range(2)
    ]  # fmt: skip
    normalizer = ActionNormalizer.fit([e.actions for e in episodes])
    grounded = FakeGrounded.for_episodes(episodes, config, samples=2)
    return make_sampler(3, episodes, config, normalizer, seed=0, grounded=grounded).sample(batch_size)


def test_future_true_feeds_the_refiner_exactly_the_cached_future_and_proposal(monkeypatch):
    objective, seen = _refiner_objective("true")
    batch = _grounded_batch(objective.config, 8)
    monkeypatch.setattr(objective.policy, "sample", lambda *a, **k: pytest.fail("future-true samples no proposal"))
    loss, parts = objective(batch, torch.Generator().manual_seed(0))
    ((c_t, future, proposal),) = seen
    assert torch.equal(future, batch["true_future"]) and torch.equal(proposal, batch["proposal"])
    assert torch.equal(c_t, objective.world_model.encode_current(batch["current"]).c_t)
    assert torch.isfinite(loss) and set(parts) == {"refine"}


def test_future_mix_gives_each_sample_its_true_or_its_imagined_future_reproducibly():
    objective, seen = _refiner_objective("mix")
    batch = _grounded_batch(objective.config, 64)
    with torch.no_grad():
        state = objective.world_model.encode_current(batch["current"])
        imagined = objective.world_model.imagine(state, batch["proposal"])
    chosen = []
    for seed in (0, 0, 1):
        objective(batch, torch.Generator().manual_seed(seed))
        _, future, proposal = seen[-1]
        assert torch.equal(proposal, batch["proposal"])
        true_rows = (future == batch["true_future"]).flatten(1).all(1)
        imagined_rows = (future == imagined).flatten(1).all(1)
        assert bool((true_rows ^ imagined_rows).all())  # every sample reads exactly one of them
        chosen.append(true_rows)
    assert 16 < int(chosen[0].sum()) < 48  # both kinds, about half each
    assert torch.equal(chosen[0], chosen[1]) and not torch.equal(chosen[0], chosen[2])


def test_a_refiner_objective_refuses_an_unknown_future_source_and_an_imagination_model_with_true_futures():
    config = preset("tiny")
    modules = (config, WorldModel(config), FlowPolicy(config), Refiner(config), 2)
    with pytest.raises(ValueError, match="future_source must be one of"):
        RefinerObjective(*modules, future_source="oracle")
    with pytest.raises(ValueError, match="expected imagine_world_model=None"):
        RefinerObjective(*modules, WorldModel(config), future_source="true")


# -- end to end on a tiny run --------------------------------------------------------------
STAGE3_STEPS = 80
LABEL = np.array([0.0, 1.0, 0.0, 0.0], np.float32)
"""The expert's action in the on-policy state that no demonstration shows."""


def _patch_encoders(monkeypatch: pytest.MonkeyPatch, config: EvaConfig) -> None:
    """Stand-in encoders: a frame's pixel value v gives features (v / 127.5 - 1) * p."""
    from eva_lab.encoders import registry, vision

    pattern = torch.randn(
        config.vision.num_tokens, config.vision.feature_dim, generator=torch.Generator().manual_seed(5)
    )

    def encode_views(encoder, images, views, batch_size, resolution):
        level = torch.from_numpy(images[views[0]][:, 0, 0, 0].astype(np.float32)) / 127.5 - 1
        return level[:, None, None] * pattern

    monkeypatch.setattr(registry, "vision_encoder", lambda name, **kw: _FakeVision(config))
    monkeypatch.setattr(registry, "text_encoder", lambda name, **kw: _FakeText(config))
    monkeypatch.setattr(vision, "encode_views", encode_views)


def _demo(config: EvaConfig, seed: int, pixel: int, action: np.ndarray, length: int, labels=None) -> Demo:
    images = {view: np.full((length, 4, 4, 3), pixel, np.uint8) for view in config.vision.views}
    actions = np.tile(action.astype(np.float32), (length, 1))
    done = np.arange(length) == length - 1
    return Demo(f"demo_{seed}", actions, images, None, None, done, "two-mode", "act", seed, True, labels=labels)


def _encode(root: Path, demos: list[Demo], config: EvaConfig) -> None:
    from eva_lab.encoders.cache import encode_run

    with DemoWriter(RunDir(root).demos) as writer:
        for demo in demos:
            writer.add(demo)
    vision, text = config.vision, config.text
    encode_run(root, vision.encoder, text.encoder, resolution=vision.resolution, views=vision.views,
               max_tokens=text.max_tokens, progress=False)  # fmt: skip


def _onpolicy_demos(config: EvaConfig, count: int = 3, length: int = 12) -> list[Demo]:
    steps = np.arange(0, length, 2)
    labels = DecisionLabels(steps, np.tile(LABEL, (len(steps), config.action.horizon, 1)), steps % 4 == 0)
    executed = np.array([0.0, 0.3, 0.0, 0.0], np.float32)
    return [_demo(config, 400_000 + i, 128, executed, length, labels) for i in range(count)]


@pytest.fixture(scope="module")
def onpolicy_run(tmp_path_factory):
    """Stages 1-3 on two-mode demonstrations, then every on-policy checkpoint; the samplers each training used."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    config = tiny_config(
        lr=2e-3, min_lr=1e-4, warmup_steps=10, batch_size=16, stage1_steps=20, stage2_steps=60,
        stage3_steps=STAGE3_STEPS, log_every=10, checkpoint_every=1000,
    )  # fmt: skip
    samplers: dict[str, Sampler] = {}
    real_fit = pipeline.fit

    def recording_fit(objective, sampler, *args, desc, **kwargs):
        samplers[desc] = sampler
        return real_fit(objective, sampler, *args, desc=desc, **kwargs)

    try:
        with pytest.MonkeyPatch.context() as patch:
            _patch_encoders(patch, config)
            patch.setattr(pipeline, "fit", recording_fit)
            run = make_run(tmp_path_factory.mktemp("onpolicy") / "run", config)
            demos = [
                _demo(config, s, 255 if s % 2 == 0 else 0, np.array([1 - 2 * (s % 2), 0, 0, 0]), 12) for s in range(4)
            ]
            _encode(run.root, demos, config)
            for stage in (1, 2, 3):
                train_checkpoint(run.root, stage=stage, bf16=False)
            _encode(run.onpolicy.root, _onpolicy_demos(config), config)
            train_checkpoint(run.root, stage=3, variant="onpolicy", bf16=False)
            train_checkpoint(run.root, stage=1, variant="onpolicy", bf16=False)
            train_checkpoint(run.root, stage=3, variant="wm-onpolicy", bf16=False, steps=4)
    finally:
        torch.set_num_threads(before)
    return run, samplers


def _labelled_error(run: RunDir, name: str) -> float:
    """Masked L1 (all positions valid) of checkpoint ``name``'s refined chunks against the on-policy labels."""
    eva, _ = load_eva(run.root, name)
    normalizer = ActionNormalizer.load(run.normalization)
    episodes = onpolicy_episodes(run, run.config())
    errors = []
    for episode in episodes:
        steps = torch.from_numpy(episode.labels.steps)
        n = len(steps)
        text, mask = episode.text_tokens.float()[None].expand(n, -1, -1), episode.text_mask[None].expand(n, -1)
        decision = eva.act(episode.features[steps].float(), text, mask, generator=torch.Generator().manual_seed(0))
        target = normalizer.normalize(torch.from_numpy(episode.labels.expert_actions))
        errors.append((decision.refined - target).abs().mean())
    return float(torch.stack(errors).mean())


def test_stage3_onpolicy_learns_the_expert_labels_of_states_no_demonstration_shows(onpolicy_run):
    run, samplers = onpolicy_run
    offline, onpolicy = _labelled_error(run, "stage3"), _labelled_error(run, "stage3-onpolicy")
    assert onpolicy < 0.5 * offline, (onpolicy, offline)
    sampler = samplers["stage3-onpolicy"]
    assert isinstance(sampler, LabelledSampler) and (sampler.demo_samples, sampler.decisions) == (4 * 11, 3 * 6)
    meta = load_eva(run.root, "stage3-onpolicy")[1]["metadata"]
    assert (meta["onpolicy_episodes"], meta["onpolicy_decisions"], meta["episodes"]) == (3, 18, 4)
    assert "onpolicy_episodes" not in load_eva(run.root, "stage3")[1]["metadata"]
    for prefix in ("world_model.", "policy."):  # only the refiner learns
        stage2, trained = weights(run, "stage2", prefix), weights(run, "stage3-onpolicy", prefix)
        assert stage2.keys() == trained.keys() and all(torch.equal(stage2[k], trained[k]) for k in stage2)
    assert run.normalization.is_file() and ActionNormalizer.load(run.normalization).frames == 4 * 12


def test_stage1_onpolicy_fine_tunes_stage2s_world_model_on_demonstrations_and_visited_states(onpolicy_run):
    run, samplers = onpolicy_run
    config = run.config()
    variant = parse_variant(1, "onpolicy")
    objective = pipeline.build_objective(run, config, variant, config.train, [])
    stage2, tuned = weights(run, "stage2", "world_model."), weights(run, "stage1-onpolicy", "world_model.")
    start = objective.world_model.state_dict()
    assert all(torch.equal(start[k], stage2[k]) for k in stage2)  # the fine-tuning starts from stage2's weights
    assert any(not torch.equal(tuned[k], stage2[k]) for k in stage2 if not k.startswith("feature_norm."))
    assert all(torch.equal(tuned[k], stage2[k]) for k in stage2 if k.startswith("feature_norm."))
    sampler = samplers["stage1-onpolicy"]
    assert type(sampler) is Sampler and sampler.stage == 1 and len(sampler) == 4 * 11 + 3 * 11
    assert set(sampler.episode.tolist()) == set(range(7))  # every demonstration and every on-policy episode
    meta = load_eva(run.root, "stage1-onpolicy")[1]["metadata"]
    assert (meta["onpolicy_episodes"], meta["onpolicy_frames"]) == (3, 36)
    eva, _ = load_eva(run.root, "stage3", imagine_with="stage1-onpolicy")
    imagined = {k: v for k, v in eva.imagine_world_model.state_dict().items()}
    assert all(torch.equal(imagined[k], tuned[k]) for k in tuned)


def test_stage3_wm_onpolicy_imagines_with_stage1_onpolicy_and_needs_it_trained(onpolicy_run, tmp_path):
    run, _ = onpolicy_run
    eva, _ = load_eva(run.root, "stage3-wm-onpolicy")
    tuned, kept = (
        weights(run, "stage1-onpolicy", "world_model."),
        weights(run, "stage3-wm-onpolicy", "imagine_world_model."),
    )
    assert tuned.keys() == kept.keys() and all(torch.equal(tuned[k], kept[k]) for k in tuned)
    copy = RunDir(
        shutil.copytree(run.root, tmp_path / "run", ignore=shutil.ignore_patterns("stage1-onpolicy*", "stage3-wm*"))
    )
    with pytest.raises(ValueError, match=r"starts from checkpoint 'stage1-onpolicy'.*--stage 1 --variant onpolicy"):
        train_checkpoint(copy.root, stage=3, variant="wm-onpolicy", steps=2)


def test_a_finetune_starts_from_stage3s_refiner_records_that_save_and_needs_stage3(onpolicy_run, tmp_path):
    run, _ = onpolicy_run
    copy = RunDir(shutil.copytree(run.root, tmp_path / "run"))
    config = copy.config()
    stage3 = weights(copy, "stage3", "refiner.")
    tuned = pipeline.build_objective(copy, config, parse_variant(3, "onpolicy+finetune"), config.train, [])
    fresh = pipeline.build_objective(copy, config, parse_variant(3, "onpolicy"), config.train, [])
    start, scratch = tuned.refiner.state_dict(), fresh.refiner.state_dict()
    assert start.keys() == stage3.keys() and all(torch.equal(start[k], stage3[k]) for k in stage3)
    assert any(not torch.equal(scratch[k], stage3[k]) for k in stage3 if not k.startswith("feature_norm."))
    train_checkpoint(copy.root, stage=3, variant="finetune+onpolicy", steps=2, bf16=False)
    meta = load_eva(copy.root, "stage3-onpolicy+finetune")[1]["metadata"]
    saved = load_eva(copy.root, "stage3")[1]["checkpoint_id"]
    assert meta["init_from"] == {"checkpoint": "stage3", "checkpoint_id": saved} and meta["steps"] == 2
    assert "init_from" not in load_eva(copy.root, "stage3-onpolicy")[1]["metadata"]
    assert load_eva(copy.root, "stage1-onpolicy")[1]["metadata"]["init_from"]["checkpoint"] == "stage2"
    again = train_checkpoint(copy.root, stage=3, variant="finetune+onpolicy", steps=2, bf16=False)
    assert again.summary is None  # finished, from the current save of stage3: kept
    for path in copy.checkpoints.glob("stage3.*"):
        path.unlink()
    with pytest.raises(ValueError, match=r"stage3-finetune starts from checkpoint 'stage3'.*--stage 3"):
        train_checkpoint(copy.root, stage=3, variant="finetune", steps=2)
    assert not copy.checkpoint("stage3-finetune").exists()


def test_a_finetune_of_an_earlier_save_is_retrained_by_training_and_by_the_study(onpolicy_run, tmp_path):
    run, _ = onpolicy_run
    copy = RunDir(shutil.copytree(run.root, tmp_path / "run"))
    train_checkpoint(copy.root, stage=3, variant="finetune", steps=2, bf16=False)
    unit = Unit("train stage3-finetune", "onpolicy", "train", "stage3-finetune", steps=2)
    assert training_done(copy, unit) == (True, "trained")
    old = load_eva(copy.root, "stage3-finetune")[1]
    train_checkpoint(copy.root, stage=3, restart=True, steps=3, seed=5, bf16=False)  # a new save of stage3
    new = load_eva(copy.root, "stage3")[1]["checkpoint_id"]
    reason = stale_inputs(copy, parse_variant(3, "finetune"), old)
    was = old["metadata"]["init_from"]["checkpoint_id"]
    assert was != new and reason == f"it read save {was} of stage3, which is now save {new}"
    assert stale_start(copy, parse_variant(3, "finetune"), old) == (
        f"it was fine-tuned from save {was} of stage3, which is now save {new}"
    )
    assert training_done(copy, unit) == (False, f"retrained: {reason}")
    assert train_checkpoint(copy.root, stage=3, variant="finetune", steps=2, bf16=False).summary is not None
    assert load_eva(copy.root, "stage3-finetune")[1]["metadata"]["init_from"]["checkpoint_id"] == new
    assert training_done(copy, unit) == (True, "trained")


def test_missing_or_unencoded_onpolicy_data_is_a_clear_error(onpolicy_run, tmp_path):
    run, _ = onpolicy_run
    copy = RunDir(shutil.copytree(run.root, tmp_path / "run", ignore=shutil.ignore_patterns("onpolicy", "*onpolicy*")))
    config_text = copy.config_path.read_text()
    missing = r"do not exist; collect them with `eva-lab collect --run .* --on-policy stage3`, then encode them"
    for stage in (1, 3):
        with pytest.raises(ValueError, match=missing):
            train_checkpoint(copy.root, stage=stage, variant="onpolicy", steps=2)
    copy.onpolicy.root.mkdir()
    shutil.copy(run.onpolicy.demos, copy.onpolicy.demos)  # collected, never encoded
    with pytest.raises(
        ValueError, match=r"have no efficientnet-lite0 features at 64 px; encode them with `eva-lab encode --run"
    ):
        train_checkpoint(copy.root, stage=3, variant="onpolicy", steps=2)
    assert copy.config_path.read_text() == config_text
    assert not copy.checkpoint("stage3-onpolicy").exists()


def test_future_variants_train_through_ensure_grounded_and_record_it(onpolicy_run, tmp_path, monkeypatch):
    run, _ = onpolicy_run
    copy = RunDir(shutil.copytree(run.root, tmp_path / "run"))
    config = copy.config()
    episodes = pipeline.load_episodes(copy.root, config)
    fake = FakeGrounded.for_episodes(episodes, config, samples=2)
    asked = []

    def ensure_grounded(run_dir, samples=1, progress=True):
        asked.append((Path(run_dir), samples))
        return fake

    monkeypatch.setitem(sys.modules, "eva_lab.train.grounded", SimpleNamespace(ensure_grounded=ensure_grounded))
    train_checkpoint(copy.root, stage=3, variant="future-true", steps=4, bf16=False, grounded_samples=2)
    assert asked == [(copy.root, 2)]
    eva, sidecar = load_eva(copy.root, "stage3-future-true")
    meta = sidecar["metadata"]
    assert (meta["future_source"], meta["grounded_samples"], meta["grounded_identity"]) == ("true", 2, "fake-grounded")
    assert eva.refiner is not None and eva.imagine_world_model is None
    # train_stage takes the data as given, and refuses data the variant does not train on
    recipe = dataclasses.replace(config.train, stage3_steps=2)
    train_stage(copy, parse_variant(3, "future-mix"), recipe, episodes, DistContext(), data=TrainingData(grounded=fake))
    assert load_eva(copy.root, "stage3-future-mix")[1]["metadata"]["future_source"] == "mix"
    with pytest.raises(ValueError, match="'stage3' trains on no grounded futures, but they were given"):
        train_stage(copy, parse_variant(3, ""), recipe, episodes, DistContext(), data=TrainingData(grounded=fake))
    with pytest.raises(ValueError, match="'stage3-onpolicy' needs on-policy episodes, but they were not given"):
        train_stage(copy, parse_variant(3, "onpolicy"), recipe, episodes, DistContext(), data=TrainingData())
