"""Closed-loop evaluation: receding-horizon execution, paired seeds and noise, workers, the eval file."""

from __future__ import annotations

import functools
import json
import math
import os
from types import SimpleNamespace

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from eva_lab.envs import EVAL_SEED_OFFSET, VALIDATION_SEED_OFFSET, Observation, Step, demo_seed  # noqa: E402
from eva_lab.eval.rollout import RolloutSettings, decision_noise, episode_plan, run_episode, run_episodes, single_thread  # noqa: E402

# Spawned worker processes import this module to unpickle the fakes below, so the heavy
# imports (model, encoders, transformers, Meta-World) happen inside the tests that need them.

HORIZON, ACTION_DIM = 8, 4
VIEWS = ("agentview", "eye_in_hand")


# -- fakes (module level, so spawned worker processes can unpickle them) ----------------------
class FakeEnv:
    """Succeeds once the executed x-actions sum past ``goal``; records every reset and step."""

    def __init__(self, task: str, goal: float = 2.0, max_steps: int = 24):
        self.task, self.instruction, self.max_steps, self.goal = task, f"solve {task}", max_steps, goal
        self.action_bounds = (-np.ones(ACTION_DIM, np.float32), np.ones(ACTION_DIM, np.float32))
        self.seeds, self.actions, self.t, self.progress, self.closed, self.observed = [], [], 0, 0.0, False, 0

    def _obs(self) -> Observation:
        return Observation(images={}, ee_pos=np.zeros(3), state=np.array([float(self.t)]))

    def reset(self, seed: int) -> Observation:
        self.seeds.append(seed)
        self.t, self.progress = 0, 0.0
        return self._obs()

    def step(self, action: np.ndarray, observe: bool = True) -> Step:
        self.t += 1
        self.actions.append(np.array(action))
        self.progress += float(action[0])
        self.observed += int(observe)
        return Step(self._obs() if observe else None, self.progress > self.goal, self.t >= self.max_steps)

    def close(self) -> None:
        self.closed = True


class FakeAgent:
    """Returns 3 x the given noise (so clipping shows), halved in refined mode; records each call."""

    horizon, action_dim = HORIZON, ACTION_DIM

    def __init__(self) -> None:
        self.calls: list[tuple[int, torch.Tensor, str]] = []

    def decide(self, observation, instruction, mode, steps, rounds, noise):
        self.calls.append((int(observation.state[0]), noise.clone(), mode))
        chunk = 3.0 * noise[0].numpy() * (0.5 if mode == "refined" else 1.0)
        return SimpleNamespace(actions=chunk, timings_ms={"total": 1.0})


def episode_outcomes(results):
    return [(r.task, r.episode, r.seed, r.success, r.steps, r.decisions) for r in results]


# -- receding-horizon execution ---------------------------------------------------------------
def test_executes_exactly_k_clipped_actions_between_decisions():
    env, agent = FakeEnv("a", goal=1e9, max_steps=20), FakeAgent()
    result = run_episode(agent, env, 0, RolloutSettings(mode="proposal", execute=8, trace=True))
    assert [t for t, _, _ in agent.calls] == [0, 8, 16]  # re-plans after every K = 8 steps
    assert (result.steps, result.decisions, result.success) == (20, 3, False)
    assert [len(d["executed"]) for d in result.trace] == [8, 8, 4]  # the last prefix is cut by the limit
    for j, (_, noise, _) in enumerate(agent.calls):
        expected = np.clip(3.0 * noise[0].numpy(), -1.0, 1.0)
        n = len(result.trace[j]["executed"])
        np.testing.assert_allclose(np.array(env.actions[8 * j : 8 * j + n]), expected[:n], rtol=1e-6)
    assert np.abs(np.array(env.actions)).max() <= 1.0 and len(result.latency_ms) == 3
    assert result.phase_ms == {"total": [1.0, 1.0, 1.0]}  # the agent's own per-phase timings, per decision
    assert env.observed == 3  # images are rendered only where the next decision reads them


def test_episode_stops_at_success_and_respects_max_steps_override():
    env, agent = FakeEnv("a", goal=-1e9), FakeAgent()  # any first step succeeds
    result = run_episode(agent, env, 3, RolloutSettings(execute=4))
    assert (result.success, result.steps, result.decisions, result.seed) == (True, 1, 1, EVAL_SEED_OFFSET + 3)
    env, agent = FakeEnv("a", goal=1e9, max_steps=100), FakeAgent()
    result = run_episode(agent, env, 0, RolloutSettings(execute=4, max_steps=10))
    assert (result.steps, result.decisions) == (10, 3)
    with pytest.raises(ValueError, match="exceeds the chunk horizon"):
        run_episode(FakeAgent(), FakeEnv("a"), 0, RolloutSettings(execute=HORIZON + 1))


def test_settings_are_validated():
    with pytest.raises(ValueError, match="mode must be one of"):
        RolloutSettings(mode="imagined")
    with pytest.raises(ValueError, match="execute must be a positive integer"):
        RolloutSettings(execute=0)
    with pytest.raises(ValueError, match="split must be one of"):
        RolloutSettings(split="train")


# -- pairing and held-out seeds ---------------------------------------------------------------
def test_both_modes_see_the_same_held_out_starts_and_the_same_noise():
    runs = {}
    for mode in ("proposal", "refined"):
        agent, envs = FakeAgent(), {}

        def env_factory(task, envs=envs):
            envs[task] = FakeEnv(task, goal=1e9, max_steps=16)
            return envs[task]

        results = run_episodes(
            episode_plan(["a", "b"], 3),
            RolloutSettings(mode=mode, execute=8),
            lambda agent=agent: agent,
            env_factory,
            progress=False,
        )
        runs[mode] = (agent.calls, {t: e.seeds for t, e in envs.items()}, results)
        assert all(env.closed for env in envs.values())
    (calls_p, seeds_p, res_p), (calls_r, seeds_r, res_r) = runs["proposal"], runs["refined"]
    assert seeds_p == seeds_r == {t: [EVAL_SEED_OFFSET + i for i in range(3)] for t in ("a", "b")}
    assert len(calls_p) == len(calls_r) == 2 * 3 * 2
    for (t_p, noise_p, _), (t_r, noise_r, _) in zip(calls_p, calls_r):
        assert t_p == t_r and torch.equal(noise_p, noise_r)
    distinct = {tuple(noise.flatten().tolist()) for _, noise, _ in calls_p}
    assert len(distinct) == len(calls_p)  # a fresh draw per (task, episode, decision)
    assert torch.equal(calls_p[0][1], decision_noise("a", EVAL_SEED_OFFSET, 0, HORIZON, ACTION_DIM))
    assert [r.seed for r in res_p] == [r.seed for r in res_r]


def test_evaluation_seeds_are_disjoint_from_demonstration_seeds():
    env, agent = FakeEnv("a", goal=1e9, max_steps=8), FakeAgent()
    seeds = {run_episode(agent, env, i, RolloutSettings()).seed for i in range(50)}
    assert min(seeds) == EVAL_SEED_OFFSET
    assert max(demo_seed(i) for i in (0, 1, EVAL_SEED_OFFSET - 1)) < min(seeds)
    with pytest.raises(ValueError):
        demo_seed(EVAL_SEED_OFFSET)  # the demonstration range ends where evaluation starts


def test_validation_split_uses_its_own_starts_and_noise():
    agent = FakeAgent()
    results = {
        split: run_episode(agent, FakeEnv("a", goal=1e9, max_steps=8), 2, RolloutSettings(split=split))
        for split in ("test", "validation")
    }
    assert (results["test"].seed, results["validation"].seed) == (EVAL_SEED_OFFSET + 2, VALIDATION_SEED_OFFSET + 2)
    (_, noise_test, _), (_, noise_val, _) = agent.calls
    assert torch.equal(noise_val, decision_noise("a", VALIDATION_SEED_OFFSET + 2, 0, HORIZON, ACTION_DIM))
    assert not torch.equal(noise_test, noise_val)


def test_two_workers_give_the_same_episodes_as_one():
    settings = RolloutSettings(mode="proposal", execute=4, trace=True)
    env_factory = functools.partial(FakeEnv, goal=1.5, max_steps=24)
    plan = episode_plan(["a", "b"], 4)
    one = run_episodes(plan, settings, FakeAgent, env_factory, workers=1, progress=False)
    reported = []
    two = run_episodes(plan, settings, FakeAgent, env_factory, workers=2, on_result=reported.append, progress=False)
    assert episode_outcomes(one) == episode_outcomes(two)
    assert [[d["executed"] for d in r.trace] for r in one] == [[d["executed"] for d in r.trace] for r in two]
    assert len({r.success for r in one}) == 2  # the fake task is solved on some starts and not others
    assert sorted(episode_outcomes(reported)) == sorted(episode_outcomes(two))  # each reported as it finished


# -- the eval command -------------------------------------------------------------------------
def make_run(root, demo_seeds=(0, 1), stage=3):
    """A run of the tiny preset: random-init checkpoint, normaliser, two 64 px reach demos."""
    from eva_lab.config import preset
    from eva_lab.data.demos import Demo, DemoWriter
    from eva_lab.data.normalize import ActionNormalizer
    from eva_lab.model.checkpoint import save_checkpoint
    from eva_lab.model.eva import Eva
    from eva_lab.model.policy import FlowPolicy
    from eva_lab.model.world_model import WorldModel
    from eva_lab.run import RunDir

    config = preset("tiny")
    run = RunDir(root)
    run.ensure_config(config=config)
    ActionNormalizer(mean=np.zeros(ACTION_DIM), std=np.full(ACTION_DIM, 0.5)).save(run.normalization)
    torch.manual_seed(0)
    eva = Eva(config) if stage == 3 else Eva.from_modules(config, WorldModel(config), FlowPolicy(config))
    save_checkpoint(
        run.checkpoint(f"stage{stage}"), eva, config, {"stage": stage, "variant": "", "step": 1, "steps": 1}
    )
    with DemoWriter(run.demos, attrs={"env": "metaworld", "resolution": 64}) as writer:
        for seed in demo_seeds:
            images = {v: np.zeros((2, 64, 64, 3), np.uint8) for v in VIEWS}
            writer.add(
                Demo(
                    key="",
                    actions=np.zeros((2, 4), np.float32),
                    images=images,
                    ee_pos=None,
                    states=None,
                    dones=np.array([False, True]),
                    task="reach-v3",
                    instruction="reach",
                    seed=demo_seed(seed),
                    success=True,
                )
            )
    return run


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    with single_thread():
        yield make_run(tmp_path_factory.mktemp("eval") / "run")


def test_checkpoint_names_and_result_names():
    from eva_lab.eval.cli import checkpoint_name, result_name

    assert checkpoint_name("stage3") == "stage3"
    assert checkpoint_name("stage3:no-future") == "stage3-no-future"
    assert checkpoint_name("stage3:wm-stage1+steps-1") == "stage3-steps-1+wm-stage1"  # canonical order
    with pytest.raises(ValueError, match="unknown Stage 3 variant token 'bogus'"):
        checkpoint_name("stage3:bogus")
    with pytest.raises(ValueError, match="stage<1|2|3>"):
        checkpoint_name("final:no-future")
    assert result_name("stage3", "refined", 5, 8) == "stage3_refined_s5_k8.json"
    assert (
        result_name("stage3-no-future", "proposal", 1, 4, rounds=2, max_steps=80)
        == "stage3-no-future_proposal_s1_k4_r2_t80.json"
    )
    assert (
        result_name("stage3", "refined", 5, 8, max_steps=80, split="validation")
        == "stage3_refined_s5_k8_t80_validation.json"
    )


def test_evaluate_writes_paired_results_and_skips_when_up_to_date(tiny_run, monkeypatch):
    from eva_lab.eval import cli
    from eva_lab.eval.cli import compare, evaluate
    from eva_lab.eval.stats import wilson_interval

    common = dict(episodes_per_task=2, execute=8, max_steps=16)
    assert evaluate(tiny_run.root, mode="refined", **common) == 0
    refined_path = tiny_run.eval / "stage3_refined_s3_k8_t16.json"  # S defaults to the checkpoint's 3
    refined = json.loads(refined_path.read_text())
    assert refined["settings"]["tasks"] == ["reach-v3"]  # default: the tasks of the run's demos
    assert refined["settings"]["env_resolution"] == 64
    row = refined["per_task"]["reach-v3"]
    assert set(row["success"]) == {"n", "successes", "rate", "low", "high"} and row["success"]["n"] == 2
    assert (row["success"]["low"], row["success"]["high"]) == pytest.approx(
        wilson_interval(row["success"]["successes"], 2)
    )
    assert refined["overall"]["success"]["n"] == 2 and row["median_latency_ms"] > 0
    assert set(row["median_phase_ms"]) == {"encode", "current", "proposal", "imagination", "refinement", "total"}
    assert [e["seed"] for e in refined["episodes"]] == [EVAL_SEED_OFFSET, EVAL_SEED_OFFSET + 1]
    for e in refined["episodes"]:
        assert (
            e["steps"] <= 16 and e["decisions"] == math.ceil(e["steps"] / 8) and len(e["latency_ms"]) == e["decisions"]
        )

    assert evaluate(tiny_run.root, mode="proposal", **common) == 0
    result = compare(tiny_run.eval / "stage3_proposal_s3_k8_t16.json", refined_path)
    assert result["overall"]["n"] == 2 and result["unpaired"] == 0 and list(result["per_task"]) == ["reach-v3"]
    assert (result["a"]["mode"], result["b"]["mode"]) == ("proposal", "refined")
    counts = result["overall"]
    assert counts["both"] + counts["only_a"] + counts["only_b"] + counts["neither"] == 2

    assert evaluate(tiny_run.root, mode="refined", split="validation", **common) == 0
    validation = json.loads((tiny_run.eval / "stage3_refined_s3_k8_t16_validation.json").read_text())
    assert validation["settings"]["split"] == "validation" and refined["settings"]["split"] == "test"
    assert [e["seed"] for e in validation["episodes"]] == [VALIDATION_SEED_OFFSET, VALIDATION_SEED_OFFSET + 1]

    before = refined_path.stat().st_mtime_ns
    monkeypatch.setattr(
        cli, "run_episodes", lambda *a, **k: pytest.fail("an up-to-date evaluation must not roll out again")
    )
    assert evaluate(tiny_run.root, mode="refined", **common) == 0
    assert refined_path.stat().st_mtime_ns == before


def test_interrupted_evaluate_resumes_without_redoing_finished_episodes(tiny_run, monkeypatch):
    from eva_lab.eval import cli
    from eva_lab.eval.cli import evaluate

    real, plans = cli.run_episodes, []

    def interrupted(plan, *args, on_result, **kwargs):
        real(plan[:1], *args, on_result=on_result, **kwargs)
        raise KeyboardInterrupt

    common = dict(mode="refined", episodes_per_task=2, execute=8, max_steps=8)
    monkeypatch.setattr(cli, "run_episodes", interrupted)
    with pytest.raises(KeyboardInterrupt):
        evaluate(tiny_run.root, **common)
    out = tiny_run.eval / "stage3_refined_s3_k8_t8.json"
    partial = out.with_name(f".{out.name}.partial")
    assert not out.exists() and [e["episode"] for e in json.loads(partial.read_text())["episodes"]] == [0]
    monkeypatch.setattr(cli, "run_episodes", lambda plan, *a, **k: plans.append(list(plan)) or real(plan, *a, **k))
    assert evaluate(tiny_run.root, **common) == 0
    assert plans == [[("reach-v3", 1)]]  # only the episode the interruption lost
    assert [e["episode"] for e in json.loads(out.read_text())["episodes"]] == [0, 1] and not partial.exists()


def test_real_rollout_pairs_proposals_and_replans_every_k_steps(tiny_run):
    """Reach-v3 with the tiny random-init model: same start + same noise -> same first proposal."""
    from eva_lab.agent import EvaAgent
    from eva_lab.envs import make_env

    proposals, times = {}, {}
    for mode in ("proposal", "refined"):
        events = []
        with single_thread():
            run_episodes(
                [("reach-v3", 0)],
                RolloutSettings(mode=mode, execute=4, max_steps=12),
                lambda: EvaAgent.from_run(tiny_run.root),
                functools.partial(make_env, resolution=64, max_steps=12),
                observer=events.append,
                progress=False,
            )
        proposals[mode] = events[0].decision.decision.proposal
        times[mode] = [(e.t, len(e.executed), len(e.observations)) for e in events]
        assert events[0].observation.images["agentview"].shape == (64, 64, 3)
    torch.testing.assert_close(proposals["proposal"], proposals["refined"], rtol=0, atol=0)
    assert times["proposal"] == times["refined"] == [(0, 4, 4), (4, 4, 4), (8, 4, 4)]


def test_evaluate_refuses_bad_requests(tiny_run, tmp_path):
    from eva_lab.data.demos import Demo, DemoWriter
    from eva_lab.eval.cli import evaluate

    with pytest.raises(ValueError, match="stage3-no-future"):
        evaluate(tiny_run.root, checkpoint="stage3:no-future", episodes_per_task=1)
    with pytest.raises(ValueError, match="not both"):
        evaluate(tiny_run.root, suite="mt-easy", tasks=("reach-v3",), episodes_per_task=1)
    stage2 = make_run(tmp_path / "stage2", stage=2)
    with pytest.raises(ValueError, match="needs a Stage 3 checkpoint"):
        evaluate(stage2.root, checkpoint="stage2", mode="refined", episodes_per_task=1)
    leaky = make_run(tmp_path / "leaky", demo_seeds=())
    with DemoWriter(leaky.demos) as writer:
        images = {v: np.zeros((1, 64, 64, 3), np.uint8) for v in VIEWS}
        writer.add(
            Demo(
                key="",
                actions=np.zeros((1, 4), np.float32),
                images=images,
                ee_pos=None,
                states=None,
                dones=np.array([True]),
                task="reach-v3",
                instruction="reach",
                seed=EVAL_SEED_OFFSET,
                success=True,
            )
        )
    with pytest.raises(ValueError, match="would not be held out"):
        evaluate(leaky.root, episodes_per_task=1)


def write_eval(path, outcomes):
    from eva_lab.eval.cli import FORMAT

    episodes = [{"task": task, "seed": seed, "success": bool(ok)} for task, seed, ok in outcomes]
    settings = {"format": FORMAT, "checkpoint": "stage3", "mode": path.stem, "steps": 5, "execute": 8, "rounds": 1}
    path.write_text(json.dumps({"settings": settings, "episodes": episodes}))
    return path


def test_compare_pairs_episodes_by_task_and_seed(tmp_path):
    from eva_lab.eval.cli import compare

    a = write_eval(
        tmp_path / "proposal.json", [("x", 1, 1), ("x", 2, 0), ("x", 3, 0), ("y", 1, 1), ("y", 2, 1), ("y", 9, 1)]
    )
    # same starts in another order, plus one start A never ran
    b = write_eval(
        tmp_path / "refined.json", [("y", 2, 0), ("y", 1, 1), ("x", 3, 1), ("x", 2, 1), ("x", 1, 1), ("z", 1, 0)]
    )
    result = compare(a, b, n_boot=500)
    x, y = result["per_task"]["x"], result["per_task"]["y"]
    assert (x["n"], x["both"], x["only_a"], x["only_b"], x["neither"]) == (3, 1, 0, 2, 0)
    assert (y["n"], y["both"], y["only_a"], y["only_b"]) == (2, 1, 1, 0)
    overall = result["overall"]
    assert (overall["n"], overall["only_a"], overall["only_b"]) == (5, 1, 2)
    assert overall["mcnemar_p"] == pytest.approx(1.0) and overall["difference"] == pytest.approx(0.2)
    assert result["unpaired"] == 2
    with pytest.raises(ValueError, match="share no"):
        compare(a, write_eval(tmp_path / "other.json", [("q", 1, 1)]))
