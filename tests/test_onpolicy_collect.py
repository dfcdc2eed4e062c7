"""On-policy correction data: exact expert labels, an undisturbed episode,
DAgger's mixture, seed ranges, resume, encoding and bad inputs, on the tiny trained run."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from eva_lab.agent import EvaAgent  # noqa: E402
from eva_lab.config import EvaConfig  # noqa: E402
from eva_lab.data import onpolicy_pool  # noqa: E402
from eva_lab.data.collect import collect, collect_demos  # noqa: E402
from eva_lab.data.demos import DemoFile  # noqa: E402
from eva_lab.data.episodes import load_episodes  # noqa: E402
from eva_lab.data.expert_rollout import rollout  # noqa: E402
from eva_lab.data.onpolicy import collect_onpolicy  # noqa: E402
from eva_lab.data.onpolicy_mixing import mixing_draw  # noqa: E402
from eva_lab.encoders.cache import encode_features, onpolicy_features  # noqa: E402
from eva_lab.envs import (  # noqa: E402
    EVAL_SEED_OFFSET,
    HELDOUT_SEED_OFFSET,
    ONPOLICY_SEED_OFFSET,
    VALIDATION_SEED_OFFSET,
    demo_seed,
    eval_seed,
    heldout_seed,
    onpolicy_seed,
)
from eva_lab.envs.metaworld_env import MetaWorldEnv, expert  # noqa: E402
from eva_lab.loop import DecisionLoop, DecisionSettings  # noqa: E402
from eva_lab.run import RunDir  # noqa: E402
from tests.fixtures_tiny_run import private_copy  # noqa: E402

TASK = "reach-v3"
MAX_STEPS, EXECUTE, RESOLUTION = 20, 4, 64  # 5 decisions of K = 4 per episode; the tiny run renders 64 px
LOOP = {"max_steps": MAX_STEPS, "execute": EXECUTE}
SETTINGS = {**LOOP, "progress": False}


def collected(tiny_run, tmp_path_factory, name: str, **kwargs) -> RunDir:
    """A private copy of the tiny run with on-policy episodes of its stage3 checkpoint."""
    run = private_copy(tiny_run, tmp_path_factory.mktemp(name) / "run")
    collect_onpolicy(run, "stage3", **{**SETTINGS, **kwargs})
    return RunDir(run)


@pytest.fixture(scope="module")
def mixed(tiny_run, tmp_path_factory) -> RunDir:
    return collected(tiny_run, tmp_path_factory, "mixed", episodes_per_task=2, beta=0.5)


def stored(run: RunDir) -> list:
    with DemoFile(run.onpolicy.demos) as f:
        return list(f)


def replayed(seed: int, actions: np.ndarray) -> MetaWorldEnv:
    """A fresh environment reset to ``seed`` that executed ``actions`` (no time limit in the way)."""
    env = MetaWorldEnv(TASK, resolution=RESOLUTION, max_steps=10_000)
    env.reset(seed)
    for action in actions:
        env.step(action, observe=False)
    return env


def test_every_label_is_the_scripted_experts_chunk_from_the_replayed_state(mixed):
    policy, horizon = expert(TASK), 8  # the tiny preset's H
    for demo in stored(mixed):
        assert demo.labels.horizon == horizon and list(demo.labels.steps) == list(range(0, demo.length, EXECUTE))
        for d, t in enumerate(demo.labels.steps):
            env = replayed(demo.seed, demo.actions[:t])
            np.testing.assert_array_equal(env.get_state(), demo.states[t])  # frame t is o_t, undisturbed
            chunk = []
            for _ in range(horizon):
                chunk.append(policy(env))
                env.step(chunk[-1], observe=False)
            env.close()
            np.testing.assert_array_equal(np.stack(chunk), demo.labels.expert_actions[d])


def test_every_frame_is_the_observation_its_action_was_chosen_from(mixed):
    demo = stored(mixed)[0]
    env = MetaWorldEnv(TASK, resolution=RESOLUTION, max_steps=MAX_STEPS)
    obs = env.reset(demo.seed)
    for t, action in enumerate(demo.actions):
        for view in env.views:
            np.testing.assert_array_equal(obs.images[view], demo.images[view][t])
        np.testing.assert_array_equal(obs.ee_pos, demo.ee_pos[t])
        obs, success, done = env.step(action)
    env.close()
    assert done and demo.length == MAX_STEPS and demo.dones[-1] and not demo.dones[:-1].any()
    assert demo.success is bool(success)


def test_the_mixture_executes_the_expert_exactly_on_its_seeded_draws(mixed):
    demos = stored(mixed)
    for demo in demos:
        draws = [mixing_draw(TASK, demo.seed, j) < 0.5 for j in range(len(demo.labels))]
        np.testing.assert_array_equal(demo.labels.executed_expert, draws)
        for d, t in enumerate(demo.labels.steps):
            prefix = demo.actions[t : t + EXECUTE]
            assert np.array_equal(prefix, demo.labels.expert_actions[d][: len(prefix)]) == draws[d]
    assert {True, False} <= {bool(e) for demo in demos for e in demo.labels.executed_expert}


def test_with_beta_zero_the_episode_is_the_plain_decision_loops_bit_for_bit(tiny_run, tmp_path_factory):
    run = collected(tiny_run, tmp_path_factory, "pure", episodes_per_task=1, beta=0.0)
    (demo,) = stored(run)
    assert not demo.labels.executed_expert.any()
    assert not np.array_equal(demo.actions[:EXECUTE], demo.labels.expert_actions[0][:EXECUTE])  # labels were taken

    agent = EvaAgent.from_run(run.root, "stage3")
    env = MetaWorldEnv(TASK, resolution=RESOLUTION, max_steps=MAX_STEPS)
    loop = DecisionLoop(agent, env, DecisionSettings(mode="refined", **LOOP), keep_states=True)
    states, actions = [loop.reset(onpolicy_seed(0)).state], []
    while not loop.finished:
        event = loop.step()
        actions.append(event.executed)
        states += [f.state if f.observation is None else f.observation.state for f in event.frames]
    env.close()
    np.testing.assert_array_equal(np.concatenate(actions), demo.actions)
    np.testing.assert_array_equal(np.stack(states[:-1]), demo.states)


def test_with_beta_one_only_the_expert_acts_and_it_is_the_scripted_rollout(tiny_run, tmp_path_factory):
    run = collected(tiny_run, tmp_path_factory, "expert", episodes_per_task=1, beta=1.0)
    (demo,) = stored(run)
    assert demo.labels.executed_expert.all()
    chunks = np.concatenate([chunk[:EXECUTE] for chunk in demo.labels.expert_actions])
    np.testing.assert_array_equal(demo.actions, chunks[: demo.length])
    with MetaWorldEnv(TASK, resolution=RESOLUTION, max_steps=MAX_STEPS) as env:
        scripted = rollout(env, expert(TASK), demo.seed)
    np.testing.assert_array_equal(demo.actions, scripted.actions[: demo.length])
    np.testing.assert_array_equal(demo.states, scripted.states[: demo.length])


def test_onpolicy_seeds_are_their_own_range_and_collections_refuse_to_cross_it(mixed, tmp_path):
    assert [d.seed for d in stored(mixed)] == [ONPOLICY_SEED_OFFSET, ONPOLICY_SEED_OFFSET + 1]
    first, last = onpolicy_seed(0), onpolicy_seed(HELDOUT_SEED_OFFSET - ONPOLICY_SEED_OFFSET - 1)
    assert demo_seed(ONPOLICY_SEED_OFFSET - 1) < first == ONPOLICY_SEED_OFFSET and last < heldout_seed(0)
    assert HELDOUT_SEED_OFFSET < EVAL_SEED_OFFSET == eval_seed(0) < VALIDATION_SEED_OFFSET == eval_seed(0, "validation")
    with pytest.raises(ValueError, match="on-policy seeds start at ONPOLICY_SEED_OFFSET=400000"):
        demo_seed(ONPOLICY_SEED_OFFSET)
    with pytest.raises(ValueError, match=r"on-policy seed index must be an integer in \[0, 100000\)"):
        onpolicy_seed(HELDOUT_SEED_OFFSET - ONPOLICY_SEED_OFFSET)
    with pytest.raises(ValueError, match="needs on-policy seeds up to 500000, but the held-out seeds start"):
        collect_onpolicy(mixed.root, "stage3", episodes_per_task=2, seed=99_999)
    with pytest.raises(ValueError, match=r"needs demonstration seeds up to 400001 .* ONPOLICY_SEED_OFFSET=400000"):
        collect_demos(tmp_path / "new", tasks=(TASK,), episodes_per_task=1, seed=ONPOLICY_SEED_OFFSET - 2)
    assert not (tmp_path / "new").exists()


def test_an_interrupted_collection_resumes_to_the_uninterrupted_episodes_which_encode_with_labels(
    mixed, tiny_run, tmp_path, monkeypatch, capsys
):
    run = RunDir(private_copy(tiny_run, tmp_path / "run"))
    assert collect(run.root, on_policy="stage3", episodes_per_task=1, max_steps=MAX_STEPS, execute=EXECUTE) == 0
    assert capsys.readouterr().out.startswith("collect --on-policy stage3: 1 episodes (0 succeeded), 5 decisions")

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(onpolicy_pool, "roll_episode", interrupted)
    with pytest.raises(KeyboardInterrupt):
        collect_onpolicy(run.root, "stage3", episodes_per_task=2, **SETTINGS)
    monkeypatch.undo()
    summary = collect_onpolicy(run.root, "stage3", episodes_per_task=2, **SETTINGS)
    assert summary.new_episodes == 1 and summary.episodes == 2 and summary.decisions == 10
    assert summary.expert_fraction == pytest.approx(np.mean([d.labels.executed_expert for d in stored(mixed)]))
    for got, want in zip(stored(run), stored(mixed), strict=True):
        assert (got.seed, got.success) == (want.seed, want.success)
        for field in ("actions", "states", "ee_pos", "dones"):
            np.testing.assert_array_equal(getattr(got, field), getattr(want, field))
        for view in want.images:
            np.testing.assert_array_equal(got.images[view], want.images[view])
        np.testing.assert_array_equal(got.labels.expert_actions, want.labels.expert_actions)
        np.testing.assert_array_equal(got.labels.executed_expert, want.labels.executed_expert)

    cache = encode_features(run.root)
    assert onpolicy_features(run.root, cache).demo_keys() == ["demo_0", "demo_1"]
    config = EvaConfig.from_dict(run.config().to_dict())
    episodes = load_episodes(run.onpolicy.root, config)
    for episode, demo in zip(episodes, stored(run), strict=True):
        assert episode.features.shape[0] == demo.length and episode.labels is not None
        np.testing.assert_array_equal(episode.labels.expert_actions, demo.labels.expert_actions)
        np.testing.assert_array_equal(episode.actions.numpy(), demo.actions)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"beta": 1.5}, r"beta must be a probability in \[0, 1\], got 1.5"),
        ({"beta": -0.1}, r"beta must be a probability in \[0, 1\], got -0.1"),
        ({"checkpoint": "stage9"}, "no checkpoint at .*stage9.safetensors"),
        ({"checkpoint": "stage1"}, "'stage1' .* is not a Stage 2 or 3 policy"),
        ({"checkpoint": "../stage3"}, "on_policy must be a checkpoint name"),
        ({"execute": 9}, "execute K=9 exceeds the chunk horizon H=8"),
        ({"episodes_per_task": 0}, "episodes_per_task must be a positive integer, got 0"),
        ({"demos": False}, "demos.h5 does not exist: on-policy collection rolls out the run's own tasks"),
    ],
)
def test_bad_inputs_are_refused_before_anything_is_written(tiny_run, tmp_path, kwargs, message):
    run = RunDir(private_copy(tiny_run, tmp_path / "run"))
    if not kwargs.pop("demos", True):
        run.demos.unlink()
    arguments = {"checkpoint": "stage3", **kwargs}
    with pytest.raises(ValueError, match=message):
        collect_onpolicy(run.root, **arguments, progress=False)
    assert not run.onpolicy.root.exists()


def test_the_command_refuses_flags_of_the_other_kind_of_collection(tiny_run, tmp_path):
    run = RunDir(private_copy(tiny_run, tmp_path / "run"))
    with pytest.raises(ValueError, match="--held-out, --resolution do not apply to --on-policy stage3"):
        collect(run.root, on_policy="stage3", resolution=64, held_out=True)
    with pytest.raises(
        ValueError, match="--beta applies to on-policy collection only; add --on-policy CHECKPOINT or drop it"
    ):
        collect(run.root, tasks=(TASK,), beta=0.2)
    with pytest.raises(ValueError, match="run directory .*missing does not exist"):
        collect(tmp_path / "missing", on_policy="stage3")
    assert not run.onpolicy.root.exists() and not (tmp_path / "missing").exists()
