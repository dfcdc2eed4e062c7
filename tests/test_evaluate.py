"""The evaluation library and the eval command: result files, skip and resume, bad requests, paired comparison."""

from __future__ import annotations

import functools
import json
import math
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from eva_lab.envs import EVAL_SEED_OFFSET, VALIDATION_SEED_OFFSET, demo_seed  # noqa: E402
from eva_lab.eval.rollout import RolloutSettings, run_episodes, single_thread  # noqa: E402

ACTION_DIM = 4
VIEWS = ("agentview", "eye_in_hand")


@pytest.fixture(autouse=True)
def _wide_console(monkeypatch):
    """The commands' consoles print a line unwrapped: at 80 columns rich breaks a long message at a space
    (a path as long as pytest's temporary folders moves the break), and a test joins the lines again."""
    monkeypatch.setenv("COLUMNS", "1000")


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
    from eva_lab.eval.evaluate import checkpoint_name, result_name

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
    import eva_lab.eval.evaluate as library
    from eva_lab.eval.cli import evaluate
    from eva_lab.eval.compare import compare
    from eva_lab.stats.rates import wilson_interval

    common = dict(episodes_per_task=2, execute=8, max_steps=16)
    assert evaluate(tiny_run.root, mode="refined", **common) == 0
    refined_path = tiny_run.eval / "stage3_refined_s3_k8_t16_e2.json"  # S defaults to the checkpoint's 3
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
    result = compare(tiny_run.eval / "stage3_proposal_s3_k8_t16_e2.json", refined_path)
    assert result.overall.n == 2 and result.unpaired == 0 and list(result.per_task) == ["reach-v3"]
    assert (result.a["mode"], result.b["mode"]) == ("proposal", "refined")
    counts = result.overall
    assert counts.both + counts.only_a + counts.only_b + counts.neither == 2

    assert evaluate(tiny_run.root, mode="refined", split="validation", **common) == 0
    validation = json.loads((tiny_run.eval / "stage3_refined_s3_k8_t16_e2_validation.json").read_text())
    assert validation["settings"]["split"] == "validation" and refined["settings"]["split"] == "test"
    assert [e["seed"] for e in validation["episodes"]] == [VALIDATION_SEED_OFFSET, VALIDATION_SEED_OFFSET + 1]

    before = refined_path.stat().st_mtime_ns
    monkeypatch.setattr(
        library, "run_episodes", lambda *a, **k: pytest.fail("an up-to-date evaluation must not roll out again")
    )
    assert evaluate(tiny_run.root, mode="refined", **common) == 0
    assert refined_path.stat().st_mtime_ns == before


def test_interrupted_evaluate_resumes_without_redoing_finished_episodes(tiny_run, monkeypatch, capsys):
    import eva_lab.eval.evaluate as library
    from eva_lab.eval.cli import evaluate

    real, plans = library.run_episodes, []

    def interrupted(plan, *args, on_result, **kwargs):
        real(plan[:1], *args, on_result=on_result, **kwargs)
        raise KeyboardInterrupt

    common = dict(mode="refined", episodes_per_task=2, execute=8, max_steps=8)
    monkeypatch.setattr(library, "run_episodes", interrupted)
    with pytest.raises(KeyboardInterrupt):
        evaluate(tiny_run.root, **common)
    out = tiny_run.eval / "stage3_refined_s3_k8_t8_e2.json"
    partial = out.with_name(f".{out.name}.partial")
    assert not out.exists() and [e["episode"] for e in json.loads(partial.read_text())["episodes"]] == [0]
    monkeypatch.setattr(library, "run_episodes", lambda plan, *a, **k: plans.append(list(plan)) or real(plan, *a, **k))
    capsys.readouterr()
    assert evaluate(tiny_run.root, **common) == 0
    assert plans == [[("reach-v3", 1)]]  # only the episode the interruption lost
    assert "resuming stage3_refined_s3_k8_t8_e2.json with 1 of 2 episodes already done" in capsys.readouterr().out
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
    from eva_lab.eval.results import FORMAT

    episodes = [{"task": task, "seed": seed, "success": bool(ok)} for task, seed, ok in outcomes]
    settings = {"format": FORMAT, "checkpoint": "stage3", "mode": path.stem, "steps": 5, "execute": 8, "rounds": 1}
    path.write_text(json.dumps({"settings": settings, "episodes": episodes}))
    return path


def test_compare_pairs_episodes_by_task_and_seed(tmp_path):
    from eva_lab.eval.compare import EvalComparison, compare

    a = write_eval(
        tmp_path / "proposal.json", [("x", 1, 1), ("x", 2, 0), ("x", 3, 0), ("y", 1, 1), ("y", 2, 1), ("y", 9, 1)]
    )
    # same starts in another order, plus one start A never ran
    b = write_eval(
        tmp_path / "refined.json", [("y", 2, 0), ("y", 1, 1), ("x", 3, 1), ("x", 2, 1), ("x", 1, 1), ("z", 1, 0)]
    )
    result = compare(a, b)
    assert isinstance(result, EvalComparison)
    x, y = result.per_task["x"], result.per_task["y"]
    assert (x.n, x.both, x.only_a, x.only_b, x.neither) == (3, 1, 0, 2, 0)
    assert (y.n, y.both, y.only_a, y.only_b) == (2, 1, 1, 0)
    overall = result.overall
    assert (overall.n, overall.only_a, overall.only_b) == (5, 1, 2)
    assert overall.mcnemar_p == pytest.approx(1.0) and overall.difference == pytest.approx(0.2)
    assert result.unpaired == 2
    layout = result.to_dict()  # the layout the report and the ablation tables store
    assert set(layout) == {"a", "b", "unpaired", "per_task", "overall"}
    assert layout["per_task"]["x"] == x.to_dict() and layout["overall"]["a"]["n"] == 5
    assert layout["a"] == {
        "file": str(a),
        "checkpoint": "stage3",
        "mode": "proposal",
        "steps": 5,
        "execute": 8,
        "rounds": 1,
    }
    with pytest.raises(ValueError, match="share no"):
        compare(a, write_eval(tmp_path / "other.json", [("q", 1, 1)]))
    with pytest.raises(ValueError, match="is not an eva-lab evaluation"):
        compare(a, _plain_json(tmp_path))


def _plain_json(tmp_path):
    path = tmp_path / "plain.json"
    path.write_text(json.dumps({"settings": {"format": "something-else"}, "episodes": []}))
    return path


def test_paired_comparison_has_one_home_the_consumers_import():
    import eva_lab.demo
    import probes.ablate
    import reports.success
    from eva_lab.eval import cli
    from eva_lab.eval.compare import compare

    assert probes.ablate.compare is compare and reports.success.compare is compare
    assert "eva_lab.eval.compare import compare" in Path(eva_lab.demo.__file__).read_text()
    assert not hasattr(cli, "compare")  # the command module holds no library code


# -- the library and the command on top of it ---------------------------------------------------
def test_run_evaluation_returns_the_result_and_prints_nothing(tiny_run, capsys):
    from eva_lab.eval.evaluate import EvalRequest, EvalResult, result_name, run_evaluation

    request = EvalRequest(mode="proposal", episodes_per_task=1, execute=4, max_steps=8)
    result = run_evaluation(tiny_run.root, request)
    assert isinstance(result, EvalResult) and not result.reused and result.resumed_episodes == 0
    name = result_name("stage3", "proposal", 3, 4, max_steps=8, episodes_per_task=1)
    assert result.path == tiny_run.eval_result(name)
    assert result.data == json.loads(result.path.read_text())
    assert result.settings["mode"] == "proposal" and result.overall["success"]["n"] == 1
    assert list(result.per_task) == ["reach-v3"] and not tiny_run.eval_partial(result.path.name).exists()
    again = run_evaluation(tiny_run, request)  # a RunDir works as well as its path
    assert again.reused and again.path == result.path and again.data == result.data
    assert capsys.readouterr().out == ""


def test_eval_request_checks_its_values():
    from eva_lab.eval.evaluate import EvalRequest

    with pytest.raises(ValueError, match="execute must be a positive integer, got True"):
        EvalRequest(execute=True)
    for field, value in (("episodes_per_task", 0), ("workers", 0), ("rounds", 1.5), ("max_steps", 0)):
        with pytest.raises(ValueError, match=f"{field} must be an integer from 1 to .*, got {value!r}"):
            EvalRequest(**{field: value})
    with pytest.raises(ValueError, match="steps must be an integer from 0 to 1000 .*, got -1"):
        EvalRequest(steps=-1)
    with pytest.raises(ValueError, match="mode must be one of"):
        EvalRequest(mode="imagined")
    with pytest.raises(ValueError, match="split must be one of"):
        EvalRequest(split="train")


def test_eval_command_prints_the_table_and_what_it_wrote(tiny_run, capsys):
    from eva_lab.eval.cli import evaluate

    common = dict(mode="proposal", episodes_per_task=1, execute=2, max_steps=4)
    assert evaluate(tiny_run.root, **common) == 0
    out = capsys.readouterr().out
    assert "stage3 proposal S=3 K=2" in out and "median decision" in out and "overall" in out
    assert f"eval: wrote {tiny_run.eval / 'stage3_proposal_s3_k2_t4_e1.json'}" in out.replace("\n", "")
    assert evaluate(tiny_run.root, **common) == 0
    out = capsys.readouterr().out
    assert "up to date" in out and "median decision" in out and "eval: wrote" not in out


# -- reliability: kill and resume, unusable partial files, failures leave no result --------------
OUTCOME = ("task", "episode", "seed", "success", "steps", "decisions")
"""What makes two evaluations' episodes the same (timings differ from run to run)."""


def _outcomes(path):
    return [tuple(e[k] for k in OUTCOME) for e in json.loads(path.read_text())["episodes"]]


def _fresh_copy(run, destination):
    import shutil

    from eva_lab.run import RunDir

    copy = RunDir(shutil.copytree(run.root, destination))
    shutil.rmtree(copy.eval, ignore_errors=True)
    return copy


def _interrupt_after(library, monkeypatch, finished: int):
    """Make ``run_episodes`` raise KeyboardInterrupt (as Ctrl-C would) once ``finished`` episodes were saved."""
    real = library.run_episodes

    def killed(plan, *args, on_result, **kwargs):
        saved = []

        def save_then_maybe_die(result):
            on_result(result)
            saved.append(result)
            if len(saved) >= finished:
                raise KeyboardInterrupt

        return real(plan, *args, on_result=save_then_maybe_die, **kwargs)

    monkeypatch.setattr(library, "run_episodes", killed)
    return real


def test_killed_eval_rerun_with_the_same_command_equals_an_uninterrupted_one(tiny_run, tmp_path, monkeypatch, capsys):
    import eva_lab.eval.evaluate as library
    from eva_lab.cli import main

    argv = ["--episodes-per-task", "3", "--execute", "4", "--max-steps", "12", "--mode", "refined"]
    name = "stage3_refined_s3_k4_t12_e3.json"
    reference, killed = _fresh_copy(tiny_run, tmp_path / "reference"), _fresh_copy(tiny_run, tmp_path / "killed")
    assert main(["eval", "--run", str(reference.root), *argv]) == 0

    real = _interrupt_after(library, monkeypatch, finished=2)
    assert main(["eval", "--run", str(killed.root), *argv]) == 130  # the dispatcher's answer to Ctrl-C
    assert "run the same command again to resume" in capsys.readouterr().err
    assert not killed.eval_result(name).exists()  # no result a later step could take for a finished one
    assert len(json.loads(killed.eval_partial(name).read_text())["episodes"]) == 2

    monkeypatch.setattr(library, "run_episodes", real)
    assert main(["eval", "--run", str(killed.root), *argv]) == 0  # the same command: resumes by default
    out = capsys.readouterr().out.replace("\n", "")
    assert "resuming stage3_refined_s3_k4_t12_e3.json with 2 of 3 episodes already done" in out
    assert _outcomes(killed.eval_result(name)) == _outcomes(reference.eval_result(name))
    assert not killed.eval_partial(name).exists()
    result = json.loads(killed.eval_result(name).read_text())
    assert result["overall"]["success"] == json.loads(reference.eval_result(name).read_text())["overall"]["success"]


@pytest.mark.parametrize(
    ("content", "reason"),
    [
        ('{"settings": {"format": "eva-lab/eval/v1", "tas', "not valid JSON"),
        ("[1, 2]", "not a JSON object"),
        (None, "is not one of this evaluation's starts"),  # right settings, an episode from another start
    ],
)
def test_an_unusable_partial_file_is_set_aside_and_the_evaluation_starts_over(
    tiny_run, tmp_path, monkeypatch, capsys, content, reason
):
    from eva_lab.eval.cli import evaluate
    from eva_lab.eval.evaluate import EvalRequest, plan_evaluation

    run = _fresh_copy(tiny_run, tmp_path / "run")
    common = dict(mode="proposal", episodes_per_task=2, execute=4, max_steps=8)
    plan = plan_evaluation(run, EvalRequest(**common))
    if content is None:
        episode = {"task": "reach-v3", "episode": 0, "seed": 7, "success": True, "steps": 1, "decisions": 1}
        episode |= {"latency_ms": [], "phase_ms": {}, "wall_s": 0.0}
        content = json.dumps({"settings": plan.identity, "episodes": [episode]})
    plan.partial.parent.mkdir(parents=True, exist_ok=True)
    plan.partial.write_text(content)
    assert evaluate(run.root, **common) == 0
    out = capsys.readouterr().out.replace("\n", "")
    assert f"cannot resume from {plan.partial}" in out and reason in out and "starting the evaluation over" in out
    assert plan.set_aside.read_text() == content and not plan.partial.exists()
    reference = _fresh_copy(tiny_run, tmp_path / "reference")
    assert evaluate(reference.root, **common) == 0
    assert _outcomes(plan.path) == _outcomes(reference.eval_result(plan.path.name))


def test_eval_checks_the_runs_config_before_any_rollout(tiny_run, tmp_path, monkeypatch):
    import eva_lab.eval.evaluate as library
    from eva_lab.eval.evaluate import EvalRequest, run_evaluation

    run = _fresh_copy(tiny_run, tmp_path / "run")
    config = json.loads(run.config_path.read_text())
    config["world_model"]["depth"] += 1
    run.config_path.write_text(json.dumps(config))
    monkeypatch.setattr(library, "run_episodes", lambda *a, **k: pytest.fail("rolled out before the checks"))
    with pytest.raises(ValueError, match=r"does not match the run's config\.json \(world_model\.depth: checkpoint"):
        run_evaluation(run, EvalRequest(episodes_per_task=1, max_steps=4))
    assert not run.eval.exists()


def test_a_failed_eval_leaves_no_result_file_and_keeps_its_finished_episodes(tiny_run, tmp_path, monkeypatch):
    import eva_lab.eval.evaluate as library
    from eva_lab.eval.evaluate import EvalRequest, run_evaluation
    from reports.success import success_pair

    run = _fresh_copy(tiny_run, tmp_path / "run")
    real = library.run_episodes

    def crashes(plan, *args, on_result, **kwargs):
        real(plan[:1], *args, on_result=on_result, **kwargs)
        raise RuntimeError("EGL context lost")

    monkeypatch.setattr(library, "run_episodes", crashes)
    with pytest.raises(RuntimeError, match="EGL"):
        run_evaluation(run, EvalRequest(mode="proposal", episodes_per_task=2, execute=4, max_steps=8))
    assert [p.name for p in run.eval.iterdir()] == [".stage3_proposal_s3_k4_t8_e2.json.partial"]
    assert success_pair(run) is None  # the report finds no result


def test_eval_request_checks_device_names_and_limits_before_any_work():
    from eva_lab.eval.request import MAX_EPISODES_PER_TASK, EvalRequest, checkpoint_name

    with pytest.raises(ValueError, match="device must be a torch device .*, got 'bogus'"):
        EvalRequest(device="bogus")
    with pytest.raises(ValueError, match=f"from 1 to {MAX_EPISODES_PER_TASK}"):
        EvalRequest(episodes_per_task=MAX_EPISODES_PER_TASK + 1)
    for spec in ("../../x/stage3", "/etc/stage3", "stage3/..", ".."):
        with pytest.raises(ValueError, match="without path separators|must look like"):
            checkpoint_name(spec)
    with pytest.raises(ValueError, match="imagine_with must be .*, got '../x'"):
        EvalRequest(imagine_with="../x")
    assert EvalRequest(checkpoint="stage3:no-future", imagine_with="stage1").checkpoint == "stage3:no-future"


# -- perturbed evaluations: paired with the clean one, the clean result unchanged -----
def test_result_names_and_requests_of_perturbed_evaluations():
    from eva_lab.eval.evaluate import EvalRequest, result_name

    assert result_name("stage3", "refined", 5, 8, max_steps=200) == "stage3_refined_s5_k8_t200.json"
    assert result_name("stage3", "refined", 5, 8, max_steps=200, perturbation="camera:2") == (
        "stage3_refined_s5_k8_t200_p-camera2.json"
    )
    assert result_name("stage3", "proposal", 5, 8, split="validation", perturbation="light") == (
        "stage3_proposal_s5_k8_p-light1_validation.json"
    )
    assert result_name("stage3", "refined", 5, 8, perturbation="noise:3@7") == "stage3_refined_s5_k8_p-noise3-s7.json"
    assert EvalRequest(perturbation="camera").perturbation == "camera:1"  # one spelling, one result
    assert EvalRequest().perturbation == ""
    for spec, named in (("bogus", "'bogus'"), ("camera:4", "got 4"), ("camera:x", "'camera:x'"), (3, "got 3")):
        with pytest.raises(ValueError, match=named):
            EvalRequest(perturbation=spec)


def test_a_perturbed_eval_pairs_with_the_clean_one_and_leaves_it_as_it_was(tiny_run, tmp_path, monkeypatch):
    import eva_lab.eval.evaluate as library
    from eva_lab.eval.cli import evaluate
    from eva_lab.eval.compare import compare

    run = _fresh_copy(tiny_run, tmp_path / "run")
    common = dict(mode="proposal", episodes_per_task=2, execute=4, max_steps=8)
    assert evaluate(run.root, **common) == 0
    clean_path = run.eval_result("stage3_proposal_s3_k4_t8_e2.json")  # the clean name, as before
    clean_bytes = clean_path.read_bytes()
    clean = json.loads(clean_bytes)
    assert "perturbation" not in clean["settings"] and "perturbation" not in clean["provenance"]

    built = []
    real_make_env = library.make_env
    monkeypatch.setattr(library, "make_env", lambda *a, **k: built.append(k) or real_make_env(*a, **k))
    assert evaluate(run.root, perturb="camera", **common) == 0
    assert built and all(k["perturbation"] == "camera:1" for k in built)  # every env of the evaluation perturbed
    perturbed = json.loads(run.eval_result("stage3_proposal_s3_k4_t8_e2_p-camera1.json").read_text())
    assert perturbed["settings"] == {**clean["settings"], "perturbation": "camera:1"}
    assert [e["seed"] for e in perturbed["episodes"]] == [e["seed"] for e in clean["episodes"]]
    assert perturbed["provenance"]["perturbation"]["spec"] == "camera:1"
    assert clean_path.read_bytes() == clean_bytes
    paired = compare(clean_path, run.eval_result("stage3_proposal_s3_k4_t8_e2_p-camera1.json"))
    assert paired.unpaired == 0 and paired.overall.n == 2
    assert paired.b["perturbation"] == "camera:1" and "perturbation" not in paired.a

    built.clear()
    assert evaluate(run.root, **common) == 0  # the clean result is still up to date
    assert built == [] and clean_path.read_bytes() == clean_bytes


class _NoiseDrivenAgent:
    """A fake agent whose actions depend on the flow noise only; it records what each decision saw."""

    horizon, action_dim = 8, ACTION_DIM

    def __init__(self):
        self.seen = []

    def decide(self, observation, instruction, mode, steps, rounds, noise, refine, encoded, future=None):
        from types import SimpleNamespace

        self.seen.append(
            (noise.clone(), observation.state.copy(), {v: i.copy() for v, i in observation.images.items()})
        )
        return SimpleNamespace(actions=torch.tanh(noise[0]).numpy(), timings_ms={"total": 0.0})

    def encode_observation(self, observation):
        raise AssertionError("eval never asks for the encoding")


@pytest.mark.parametrize("perturbation", ["camera:2", "noise:2"])
def test_a_visual_perturbation_changes_the_images_and_nothing_else(tiny_run, tmp_path, monkeypatch, perturbation):
    """Same starts, same noise per decision, same states and outcomes; only the images the agent sees differ."""
    from eva_lab.agent import EvaAgent
    from eva_lab.eval.evaluate import EvalRequest, run_evaluation

    run = _fresh_copy(tiny_run, tmp_path / "run")
    agents = {}
    for spec in ("", perturbation):
        agents[spec] = _NoiseDrivenAgent()
        monkeypatch.setattr(EvaAgent, "from_run", staticmethod(lambda *a, agent=agents[spec], **k: agent))
        result = run_evaluation(run, EvalRequest(episodes_per_task=2, execute=4, max_steps=12, perturbation=spec))
        agents[spec].episodes = [{k: e[k] for k in OUTCOME} for e in result.data["episodes"]]
    clean, perturbed = agents[""], agents[perturbation]
    assert perturbed.episodes == clean.episodes and len(clean.seen) == 6  # 2 starts x 3 decisions
    for (noise, state, images), (noise_p, state_p, images_p) in zip(clean.seen, perturbed.seen, strict=True):
        torch.testing.assert_close(noise_p, noise, rtol=0, atol=0)
        np.testing.assert_array_equal(state_p, state)
        assert images_p.keys() == images.keys() and all(images_p[v].shape == images[v].shape for v in images)
    assert any(not np.array_equal(p[2][v], c[2][v]) for c, p in zip(clean.seen, perturbed.seen) for v in c[2])


def test_evaluating_a_subset_never_touches_the_full_result(tiny_run, tmp_path):
    """Fewer episodes, or another set of tasks, is another result; a duplicated task is the same request."""
    from eva_lab.eval.evaluate import EvalRequest, plan_evaluation, run_evaluation

    run = _fresh_copy(tiny_run, tmp_path / "run")
    common = dict(mode="proposal", execute=4, max_steps=4)
    full = run_evaluation(run, EvalRequest(episodes_per_task=2, **common))
    before = full.path.read_bytes()
    subset = run_evaluation(run, EvalRequest(episodes_per_task=1, **common))
    assert subset.path != full.path and full.path.read_bytes() == before
    assert subset.path.name == "stage3_proposal_s3_k4_t4_e1.json" and len(subset.data["episodes"]) == 1
    twice = run_evaluation(run, EvalRequest(episodes_per_task=2, tasks=("reach-v3", "reach-v3"), **common))
    assert twice.reused and twice.path == full.path and full.path.read_bytes() == before
    other = plan_evaluation(run, EvalRequest(episodes_per_task=2, tasks=("push-v3",), **common))
    assert "_tasks-" in other.path.name and other.path != full.path and other.existing is None


def test_a_stored_result_of_other_settings_is_refused_or_replaced_and_kept(tiny_run, tmp_path, capsys):
    """An old-style file under the name of another request is never replaced unasked; --overwrite keeps it beside."""
    from eva_lab.cli import main
    from eva_lab.eval.evaluate import EvalRequest, plan_evaluation, run_evaluation

    run = _fresh_copy(tiny_run, tmp_path / "run")
    common = dict(mode="proposal", execute=4, max_steps=4)
    subset = run_evaluation(run, EvalRequest(episodes_per_task=1, **common))
    request = EvalRequest(episodes_per_task=2, **common)
    target = run.eval_result("stage3_proposal_s3_k4_t4_e2.json")
    old = subset.path.read_text()
    target.write_text(old)  # as names without the episodes wrote it
    with pytest.raises(ValueError, match="other settings .*episodes_per_task: stored 1, asked 2.*--overwrite"):
        plan_evaluation(run, request)
    argv = ["eval", "--run", str(run.root), "--episodes-per-task", "2", "--execute", "4", "--max-steps", "4"]
    assert main([*argv, "--mode", "proposal"]) == 2 and target.read_text() == old
    capsys.readouterr()
    assert main([*argv, "--mode", "proposal", "--overwrite"]) == 0
    kept = [p for p in run.eval.iterdir() if p.name.startswith(f"{target.name}.replaced-")]
    assert len(kept) == 1 and kept[0].read_text() == old
    assert len(json.loads(target.read_text())["episodes"]) == 2
    assert "the old file is kept as" in capsys.readouterr().out.replace("\n", "")


def test_a_result_of_an_earlier_checkpoint_save_is_replaced_with_the_old_kept(tiny_run, tmp_path):
    from eva_lab.eval.evaluate import EvalRequest, plan_evaluation, run_evaluation

    run = _fresh_copy(tiny_run, tmp_path / "run")
    request = EvalRequest(mode="proposal", episodes_per_task=1, execute=4, max_steps=4)
    result = run_evaluation(run, request)
    stale = {**result.data, "settings": {**result.settings, "checkpoint_id": "an-earlier-save"}}
    result.path.write_text(json.dumps(stale))
    plan = plan_evaluation(run, request)
    assert plan.existing is None and plan.replaces == "it was computed with an earlier save of the checkpoint"
    again = run_evaluation(run, request)
    assert again.settings == result.settings
    kept = [p for p in run.eval.iterdir() if ".replaced-" in p.name]
    assert [json.loads(p.read_text())["settings"]["checkpoint_id"] for p in kept] == ["an-earlier-save"]


@pytest.mark.parametrize("damage", ["NaN", "Infinity", "-Infinity"])
def test_a_result_with_a_non_finite_number_is_refused_as_damaged(tiny_run, tmp_path, damage):
    from eva_lab.eval.evaluate import EvalRequest, load_result, run_evaluation

    run = _fresh_copy(tiny_run, tmp_path / "run")
    result = run_evaluation(run, EvalRequest(mode="proposal", episodes_per_task=1, execute=4, max_steps=4))
    text = result.path.read_text()
    result.path.write_text(text.replace('"mean_steps": ', f'"mean_steps": {damage}, "was": ', 1))
    with pytest.raises(ValueError, match=f"non-finite number {damage}.*damaged"):
        load_result(result.path)
    with pytest.raises(ValueError, match="non-finite"):
        run_evaluation(run, EvalRequest(mode="proposal", episodes_per_task=1, execute=4, max_steps=4))


def test_results_are_keyed_by_the_normalisation_statistics_they_were_computed_with(tiny_run, tmp_path):
    """Other ``normalization.json`` makes the stored result stale (replaced, kept) and its checkpoint stale too."""
    from eva_lab.config import EvaConfig
    from eva_lab.eval.evaluate import EvalRequest, plan_evaluation, run_evaluation
    from eva_lab.model.checkpoint import load_checkpoint, save_checkpoint
    from eva_lab.model.eva import Eva
    from eva_lab.train.load import inputs
    from eva_lab.train.variants import parse_variant

    run = _fresh_copy(tiny_run, tmp_path / "run")
    sidecar = json.loads(run.checkpoint("stage3").with_suffix(".json").read_text())
    config = EvaConfig.from_dict(sidecar["config"])
    eva = Eva(config)
    load_checkpoint(run.checkpoint("stage3"), eva)
    recorded = {**sidecar["metadata"], "inputs": inputs(run, parse_variant(3, ""))}  # as training records them
    save_checkpoint(run.checkpoint("stage3"), eva, config, recorded)
    request = EvalRequest(mode="proposal", episodes_per_task=1, execute=4, max_steps=4)
    result = run_evaluation(run, request)
    assert plan_evaluation(run, request).existing == result.data and not plan_evaluation(run, request).stale
    statistics = json.loads(run.normalization.read_text())
    run.normalization.write_text(json.dumps(statistics, indent=1))  # other bytes: another file
    plan = plan_evaluation(run, request)
    assert plan.existing is None and plan.replaces == "it was computed with other normalization.json"
    assert plan.stale.startswith("it was trained with normalization.json ") and result.path.is_file()
    legacy = {**result.data, "settings": {k: v for k, v in result.settings.items() if k != "normalization_id"}}
    result.path.write_text(json.dumps(legacy))  # written before results recorded it: read as computed with this one
    assert plan_evaluation(run, request).existing == legacy
