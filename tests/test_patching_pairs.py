"""The patching probe's pair kinds (probes/patching.py, probes/patching_pairs.py) on the tiny model and fakes."""

from __future__ import annotations

import json

import mujoco
import numpy as np
import pytest
import torch

from eva_lab.config import preset
from eva_lab.data.episodes import Episode
from eva_lab.envs import make_env
from eva_lab.model.eva import Eva
from eva_lab.model.hooks import run_with_cache, run_with_patches
from probes.decisions import HeldOutDecisions, decide
from probes.patching import (
    MODULES,
    PAIRS,
    _future_runs,
    _start_runs,
    block_outputs,
    check_pairs,
    draw_patching,
    measure_patching,
    partner,
    patching_reading,
    patching_rows,
    restored_fraction,
)
from probes.patching_pairs import OBJECT_OFFSET, Inputs, PairNotApplicable, moved_object_state, task_partner

CONFIG = preset("tiny")
FRAMES = 3

SCENE = """<mujoco><worldbody>
<body name="distractor0" pos="-0.2 0 0.02"><freejoint name="distractor0"/><geom size="0.02"/></body>
<body name="hand" pos="0 0 0.2"><joint name="slide" type="slide" axis="1 0 0"/><geom size="0.02"/></body>
<body name="plate" pos="0.2 0 0.02"><freejoint name="plate"/><geom size="0.03"/></body>
<body name="obj" pos="0.1 0 0.02"><freejoint name="obj"/><geom size="0.02"/></body>
</worldbody></mujoco>"""
STATE = mujoco.mjtState.mjSTATE_INTEGRATION


class SceneEnv:
    """A MuJoCo scene with the env's state protocol (a hand on a slide, free objects), without rendering."""

    task = "scene"

    def __init__(self, xml: str = SCENE, objects_of_interest: tuple[str, ...] = ()) -> None:
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(self.model)
        if objects_of_interest:
            self.objects_of_interest = objects_of_interest

    def get_state(self) -> np.ndarray:
        state = np.empty(mujoco.mj_stateSize(self.model, STATE))
        mujoco.mj_getState(self.model, self.data, state, STATE)
        return state

    def set_state(self, state: np.ndarray) -> None:
        mujoco.mj_setState(self.model, self.data, state, STATE)
        mujoco.mj_forward(self.model, self.data)


def _start(env: SceneEnv) -> np.ndarray:
    env.data.qpos[:] += np.random.default_rng(0).normal(0, 0.01, env.model.nq)
    env.data.qvel[:] = np.random.default_rng(1).normal(0, 0.1, env.model.nv)
    return env.get_state()


def _qpos(env: SceneEnv, state: np.ndarray) -> np.ndarray:
    env.set_state(state)
    return env.data.qpos.copy(), env.data.qvel.copy()


@pytest.mark.parametrize(("interest", "body"), [((), "plate"), (("obj",), "obj")])
def test_the_object_pair_moves_the_task_object_only(interest, body):
    env = SceneEnv(objects_of_interest=interest)
    state = _start(env)
    moved = moved_object_state(env, state)
    (qpos, qvel), (qpos_b, qvel_b) = _qpos(env, state), _qpos(env, moved)
    address = env.model.jnt_qposadr[env.model.joint(body).id]
    np.testing.assert_allclose(qpos_b[address : address + 3] - qpos[address : address + 3], OBJECT_OFFSET, atol=1e-12)
    others = np.ones(len(qpos), dtype=bool)
    others[address : address + 3] = False
    assert np.array_equal(qpos_b[others], qpos[others])  # the robot, the distractor and the orientation: A's
    assert np.array_equal(qvel_b, qvel)
    hand = env.model.jnt_qposadr[env.model.joint("slide").id]
    assert qpos_b[hand] == qpos[hand]


def test_a_scene_without_a_free_object_has_no_object_pair():
    env = SceneEnv(SCENE.replace('<freejoint name="plate"/>', "").replace('<freejoint name="obj"/>', ""))
    with pytest.raises(PairNotApplicable, match="task 'scene' has no free object"):
        moved_object_state(env, env.get_state())


@pytest.fixture(scope="module")
def eva() -> Eva:
    torch.manual_seed(0)
    return Eva(CONFIG).eval()


def _episode(index: int, task: str, words: int) -> Episode:
    g = torch.Generator().manual_seed(index)
    features = torch.randn(FRAMES, CONFIG.vision.num_tokens, CONFIG.vision.feature_dim, generator=g)
    return Episode(
        key=f"demo_{index}",
        task=task,
        instruction=f"{task} {index}",
        features=features.half(),
        actions=torch.randn(FRAMES, CONFIG.action.dim, generator=g),
        text_tokens=torch.randn(words, CONFIG.text.dim, generator=g).half(),
        text_mask=torch.ones(words, dtype=torch.bool),
    )


def _held(eva: Eva, tasks: tuple[str, ...]) -> HeldOutDecisions:
    episodes = [_episode(i, task, 4 + i) for i, task in enumerate(tasks)]
    g = torch.Generator().manual_seed(3)
    batches = [
        decide(
            eva,
            episodes,
            [(i, t) for t in range(FRAMES)],
            torch.randn(FRAMES, CONFIG.action.horizon, CONFIG.action.dim, generator=g),
        )
        for i in range(len(episodes))
    ]
    frames = {"source": "held-out", "keys": [e.key for e in episodes], "frames": FRAMES * len(episodes)}
    return HeldOutDecisions(eva, batches, frames, {"seed": 0}, episodes)


def test_the_task_pair_reads_another_tasks_instruction_at_the_same_frame(eva):
    held = _held(eva, ("reach-v3", "reach-v3", "push-v3"))
    tasks = [held.sources[b.episodes[0]].task for b in held.batches]
    for index, a in enumerate(held.batches):
        b = task_partner(held.batches, tasks, index)
        other = next(s for s in held.sources if torch.equal(s.text_tokens.float(), b.text[0]))
        assert other.task != tasks[index]
        assert torch.equal(b.features, a.features) and torch.equal(b.noise, a.noise)
        assert b.text.shape[0] == a.text.shape[0] and not torch.equal(b.mask, a.mask)
    with pytest.raises(PairNotApplicable, match="all of task 'reach-v3'"):
        task_partner(held.batches[:2], tasks[:2], 0)


def _object_like(a) -> tuple[Inputs, Inputs]:
    moved = a.features.clone()
    moved[:, :4] += 1.0  # a few tokens change, as where the object was and is
    return Inputs(a.features, a.text, a.mask, a.noise, a.episodes), Inputs(moved, a.text, a.mask, a.noise, a.episodes)


def _pairs_of_every_kind(eva: Eva, held: HeldOutDecisions):
    tasks = [held.sources[b.episodes[0]].task for b in held.batches]
    a = held.batches[0]
    everything = block_outputs(eva, MODULES)
    return {
        "start": (_start_runs(eva, a, partner(held.batches, 0)), everything),
        "future": (_future_runs(eva, a), block_outputs(eva, ("refiner",))),
        "object": (_start_runs(eva, *_object_like(a)), everything),
        "task": (_start_runs(eva, a, task_partner(held.batches, tasks, 0)), everything),
    }


def test_patching_every_hook_of_the_sweep_restores_all_of_each_difference(eva):
    held = _held(eva, ("reach-v3", "push-v3"))
    with torch.no_grad():
        for kind, ((run_a, run_b), names) in _pairs_of_every_kind(eva, held).items():
            clean_a, cache_a = run_with_cache(eva, run_a, names)
            clean_b = run_b()
            patched = run_with_patches(eva, run_b, cache_a)
            for output in clean_a:
                assert not torch.equal(clean_a[output], clean_b[output]), (kind, output)
                np.testing.assert_allclose(restored_fraction(patched[output], clean_a[output], clean_b[output]), 1.0)
                assert torch.equal(patched[output], clean_a[output]), (kind, output)
            refiner = {n: v for n, v in cache_a.items() if n.startswith("refiner.")}
            only_refiner = run_with_patches(eva, run_b, refiner)["refined"]  # the refined chunk is the refiner's
            np.testing.assert_allclose(restored_fraction(only_refiner, clean_a["refined"], clean_b["refined"]), 1.0)


def test_pairs_are_checked_and_put_in_order():
    assert check_pairs("task, start") == ("start", "task")
    assert check_pairs("") == () and check_pairs(list(PAIRS)) == PAIRS
    with pytest.raises(ValueError, match="pair kind 'objects' is not one of start, future, object, task"):
        check_pairs("start,objects")


@pytest.fixture
def faked(eva, monkeypatch):
    """measure_patching on held-out decisions of the tiny model of ``tasks``, and object pairs from moved tokens
    that leave out the tasks of ``left_out``."""
    import probes.decisions
    import probes.patching

    def held_out(tasks, left_out=None):
        held = _held(eva, tasks)
        monkeypatch.setattr(probes.decisions, "held_out_decisions", lambda *_: held)
        pairs = [_object_like(b) for b in held.batches]
        monkeypatch.setattr(probes.patching, "object_pairs", lambda *_: (pairs, dict(left_out or {})))

    return held_out


def test_every_kind_that_applies_is_measured_and_the_others_named(faked, tmp_path):
    faked(("reach-v3", "push-v3"))
    data = measure_patching(tmp_path, max_frames=6).__dict__
    assert list(data["pairs"]) == list(PAIRS) and data["skipped"] == {}
    for kind in ("start", "object", "task"):
        last = f"refiner.blocks.{CONFIG.refiner.depth - 1}.out.proposal"
        assert data["pairs"][kind][last]["refined"]["mean"] == pytest.approx(1.0)
        assert data["pairs"][kind][last]["refined"]["clusters"] == 2
    text_free = data["pairs"]["task"]["world_model.blocks.0.out.current"]
    assert text_free["refined"]["mean"] == pytest.approx(0.0, abs=1e-12)  # the instruction enters at the policy
    reading = patching_reading(data)
    assert reading.startswith("For another start") and "; with the task object moved, " in reading
    assert "; with another task's instruction, " in reading
    rows = patching_rows(data)[1]
    assert list(dict.fromkeys(row[0] for row in rows)) == list(PAIRS)
    assert patching_rows(json.loads(json.dumps(data, sort_keys=True)))[1] == rows  # as read back from disk
    assert len([ax for ax in draw_patching(data).axes if ax.images]) == 3 * 3 + 1

    faked(("reach-v3", "reach-v3"))
    one_task = measure_patching(tmp_path, max_frames=6)
    assert "task" not in one_task.pairs and "needs two tasks" in one_task.skipped["task"]
    assert "no task pairs (" in patching_reading(one_task.__dict__)
    with pytest.raises(ValueError, match="pair kind 'task' does not apply: .*needs two tasks"):
        measure_patching(tmp_path, max_frames=6, pairs="start,task")
    assert list(measure_patching(tmp_path, max_frames=6, pairs="object").pairs) == ["object"]

    faked(("reach-v3", "push-v3"), {"door-open-v3": "task 'door-open-v3' has no free object to move"})
    partial = measure_patching(tmp_path, max_frames=6, pairs="object")
    assert partial.left_out == {"object": {"door-open-v3": "task 'door-open-v3' has no free object to move"}}
    assert "the object pairs leave out door-open-v3 (task 'door-open-v3' has no free" in patching_reading(
        partial.__dict__
    )


def test_the_object_pair_renders_the_start_and_the_moved_object_in_meta_world():
    from probes.patching_pairs import _rendered

    views = ("agentview", "eye_in_hand")
    with make_env("pick-place-v3", resolution=32) as env:
        start = env.reset(3)
        moved = moved_object_state(env, start.state)
        hand = env.set_state(moved).ee_pos
        assert np.array_equal(hand, start.ee_pos) and np.flatnonzero(moved != start.state).size == 1
    with make_env("drawer-open-v3", resolution=32) as env:
        drawer = env.reset(3).state
    starts = [("a", "pick-place-v3", start.state), ("b", "drawer-open-v3", drawer)]
    drawn, left_out = _rendered(starts, 32, views)
    assert list(drawn) == ["pick-place-v3"] and "drawer-open-v3" in left_out["drawer-open-v3"]
    clean, shifted = drawn["pick-place-v3"]
    for view in views:
        assert np.array_equal(clean[view][0], start.images[view])
        assert not np.array_equal(shifted[view][0], clean[view][0])
