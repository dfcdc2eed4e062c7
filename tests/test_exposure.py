"""The exposure gap probe: demonstration frames against expert-labelled visited states."""

from __future__ import annotations

import functools
import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from eva_lab.agent import raw_actions
from eva_lab.envs import make_env
from eva_lab.envs.metaworld_env import expert
from eva_lab.eval.evaluate import EvalRequest, plan_evaluation
from eva_lab.eval.rollout import run_episodes, single_thread
from eva_lab.run import RunDir
from probes import exposure as X
from probes import exposure_cache as XC
from probes import exposure_states as XS
from probes import exposure_stats as XT
from probes.common import write_result
from probes.exposure_tables import exposure_reading, motion_reading, motion_rows, paired_reading, paired_rows
from probes.interventions import BATCH, decide_frames, load_refining_agent, masked_l1, true_outcomes
from reports.blocks import Heading, Missing, Report, TableBlock
from reports.exposure import exposure_section
from tests.fixtures_tiny_run import private_copy

MAX_STEPS = 24
SCALE = dict(frames=6, visited=2, episodes_per_task=1, max_steps=MAX_STEPS, progress=False)


@pytest.fixture(scope="module")
def measured(tiny_run, tmp_path_factory):
    """A private tiny run, its visits (1 episode, 24 steps), the written probe result and its paired twin."""
    run = private_copy(tiny_run, tmp_path_factory.mktemp("exposure") / "run")
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        visits = XS.visit(RunDir(run), "stage3", 1, MAX_STEPS, False)
        result, path = X.run_probe(run, **SCALE)
        paired = X.measure_exposure(run, **SCALE, imagine_with="stage1")
    finally:
        torch.set_num_threads(before)
    return run, visits, result, path, paired


@pytest.fixture(scope="module")
def cached(measured):
    """The states the probe cached, read back as :func:`probes.exposure_cache.measure_states` reads them."""
    run, *_ = measured
    rundir = RunDir(run)
    return XC.measure_states(rundir, rundir.config(), "stage3", 6, 2, 1, MAX_STEPS, 0, False)


def test_an_expert_label_is_the_scripted_expert_replayed_from_a_fresh_env(measured):
    _, visits, *_ = measured
    assert len(visits.decisions) >= 2
    point = visits.decisions[-1].point  # a state the policy reached, not the start
    assert point.t > 0
    horizon = visits.agent.horizon
    label = XS.expert_labels([point], horizon, visits.resolution, False)[0]
    env = make_env(point.task, resolution=visits.resolution)
    try:
        env.reset(point.seed)
        env.set_state(point.state)
        policy, replayed = expert(point.task), []
        for _ in range(horizon):
            replayed.append(policy(env))
            env.step(replayed[-1], observe=False)
    finally:
        env.close()
    np.testing.assert_array_equal(label, np.stack(replayed).astype(np.float32))


def test_labelling_leaves_the_rollouts_as_a_plain_evaluation(measured):
    run, visits, result, *_ = measured
    plan = plan_evaluation(RunDir(run), EvalRequest(episodes_per_task=1, max_steps=MAX_STEPS))
    env_factory = functools.partial(make_env, resolution=visits.resolution, max_steps=MAX_STEPS)
    plain = run_episodes(plan.episodes, plan.settings, lambda: visits.agent, env_factory, progress=False)
    expected = [{"success": e.success, "steps": e.steps, "decisions": e.decisions} for e in plain]
    assert [{k: e[k] for k in ("success", "steps", "decisions")} for e in result.episodes] == expected
    assert result.settings["decisions"] == sum(e.decisions for e in plain) == len(visits.decisions)


def test_targets_are_valid_and_score_zero_against_themselves(measured):
    run, visits, *_ = measured
    from probes.common import evaluation_episodes, open_run

    rundir, config = open_run(run)
    episodes, _ = evaluation_episodes(rundir, config)
    demo, decided = XS.demonstration_states(visits.agent, rundir, episodes, 5, 0, False)
    assert decided.noise.shape == demo.proposal.shape and decided.batch == BATCH and decided.steps is None
    seen = XS.visited_states(visits.agent, visits.decisions[:3], visits.resolution, False)
    for states in (demo, seen):
        assert torch.all(masked_l1(states.target, states.target, states.valid) == 0)
        values = states.values()
        np.testing.assert_allclose(values["gain"], values["proposal_l1"] - values["refined_l1"])
        assert np.all(values["proposal_l1"] > 0)  # the proposal is not the expert's chunk
    assert bool(seen.valid.all())
    labels = XS.expert_labels([d.point for d in visits.decisions[:3]], visits.agent.horizon, visits.resolution, False)
    np.testing.assert_allclose(seen.target.numpy(), visits.agent.normalizer.normalize(labels), rtol=1e-6)


def test_the_probe_runs_end_to_end_and_the_report_shows_it(measured):
    run, _, result, path, paired = measured
    data = json.loads(path.read_text())
    assert data["probe"] == "exposure" and [r["task"] for r in data["rows"]] == ["reach-v3", "all"]
    overall = data["rows"][-1]
    assert overall["visited"]["states"] == 2 and overall["demonstration"]["states"] == 6
    gap = overall["gap"]["gain"]
    assert gap["mean"] == pytest.approx(overall["visited"]["gain"]["mean"] - overall["demonstration"]["gain"]["mean"])
    assert gap["low"] <= gap["mean"] <= gap["high"]
    report = Report(RunDir(run))
    exposure_section(report)
    assert [type(b) for b in report.blocks] == [Heading, TableBlock, TableBlock]
    table, motion = report.blocks[1:]
    assert len(table.rows) == 3 * len(data["rows"]) and table.reading == exposure_reading(data)
    assert table.reading.startswith("On visited states the refiner's gain is")
    # the moved / still split: every task, source and half, with the counts of the probe's motion split
    assert len(motion.rows) == 2 * len(XS.SOURCES) * len(data["rows"]) and motion.reading == motion_reading(data)
    counts = {(r[1], r[2].split()[0]): r[3] for r in motion.rows if r[0] == "all"}
    for source in XS.SOURCES:
        for half in XT.MOTIONS:
            part = overall[source]["motion"][half]
            assert counts[source, half] == ("0 (0)" if part is None else f"{part['states']} ({part['episodes']})")
    assert "1.0 cm" in motion.caption and motion.reading.startswith("On demonstration states the hand moved")
    write_result(RunDir(run), "exposure", paired)
    report = Report(RunDir(run))
    exposure_section(report)
    assert [type(b) for b in report.blocks] == [Heading, TableBlock, TableBlock, TableBlock]
    stored = json.loads(path.read_text())
    assert report.blocks[3].reading == paired_reading(stored) and "stage1" in report.blocks[3].caption
    assert len(report.blocks[3].rows) == 3 * len(XS.SOURCES) * len(stored["rows"])


def test_the_report_says_what_to_run_when_the_probe_is_missing(tiny_run, tmp_path):
    run = private_copy(tiny_run, tmp_path / "run")
    (run / "probes" / "exposure.json").unlink(missing_ok=True)
    report = Report(RunDir(run))
    exposure_section(report)
    assert [type(b) for b in report.blocks] == [Heading, Missing]


def test_not_distinguishable_exactly_when_the_gap_interval_contains_zero():
    def stats(low, high):
        return {"mean": (low + high) / 2, "low": low, "high": high, "n": 7, "clusters": 3}

    def row(gain_gap):
        part = {q: stats(0.1, 0.2) for q in XS.QUANTITIES}
        return {"rows": [{"task": "all", "visited": part, "demonstration": part, "gap": part | {"gain": gain_gap}}]}

    assert "not distinguishable at n = 7" in exposure_reading(row(stats(-0.1, 0.2))).split(" Visited minus")[0]
    assert "not distinguishable" not in exposure_reading(row(stats(0.05, 0.2))).split(" Visited minus")[0]


@pytest.mark.parametrize("field", [{"frames": 0}, {"visited": 0}, {"seed": -1}, {"checkpoint": "../x"}])
def test_bad_input_is_refused(tiny_run, field):
    with pytest.raises(ValueError):
        X.measure_exposure(tiny_run, progress=False, **field)


def _synthetic(source: str, displacement: list[float], keys: list[str]) -> XS.SourceStates:
    """``len(keys)`` states of one task whose proposal L1 grows with the index and whose refinement halves it."""
    n, horizon, dim, tokens = len(keys), 2, 1, 3
    target = torch.zeros(n, horizon, dim)
    proposal = torch.arange(1, n + 1, dtype=torch.float32)[:, None, None].expand(n, horizon, dim).clone()
    return XS.SourceStates(
        source=source,
        tasks=["reach-v3"] * n,
        keys=keys,
        proposal=proposal,
        refined=proposal / 2,
        target=target,
        valid=torch.ones(n, horizon, dtype=torch.bool),
        imagined=torch.ones(n, tokens, 1),
        true=torch.zeros(n, tokens, 1),
        current=torch.zeros(n, tokens, 1),
        displacement=np.asarray(displacement),
    )


def test_the_motion_split_summarises_moved_and_still_states_apart():
    threshold = XT.MOVED_THRESHOLD_M
    visited = _synthetic("visited", [0.0, threshold, 0.5 * threshold, 0.2], ["a", "a", "b", "b"])
    demo = _synthetic("demonstration", [0.1, 0.1], ["d", "e"])
    row = XT.exposure_table(demo, visited, seed=0)[-1]
    motion = row["visited"]["motion"]
    assert motion["threshold_m"] == threshold
    assert motion["moved"]["states"] == 2 and motion["still"]["states"] == 2  # the threshold itself counts as moved
    # proposal L1 of state i is i + 1: moved = states 1 and 3, still = states 0 and 2
    assert motion["moved"]["proposal_l1"]["mean"] == pytest.approx(3.0)
    assert motion["still"]["proposal_l1"]["mean"] == pytest.approx(2.0)
    assert motion["still"]["gain"]["mean"] == pytest.approx(1.0)
    assert motion["displacement_m"]["mean"] == pytest.approx((1.5 * threshold + 0.2) / 4)
    demo_motion = row["demonstration"]["motion"]
    assert demo_motion["still"] is None and demo_motion["moved"]["states"] == 2
    higher = XT.exposure_table(demo, visited, seed=0, threshold=1.0)[-1]["visited"]["motion"]
    assert higher["moved"] is None and higher["still"]["states"] == 4


def test_a_true_outcome_is_the_replayed_chunk_and_its_hand_displacement(measured):
    _, visits, *_ = measured
    decision = visits.decisions[-1]
    proposal = raw_actions(visits.agent.normalizer, decision.proposal[None], single=False)
    outcome = true_outcomes(visits.agent, [decision.point], proposal, visits.resolution, False)
    env = make_env(decision.point.task, resolution=visits.resolution)
    try:
        env.reset(decision.point.seed)
        env.set_state(decision.point.state)
        start = np.array(env.ee_pos)
        low, high = env.action_bounds
        for i, action in enumerate(np.clip(proposal[0].astype(np.float64), low, high)):
            step = env.step(action, observe=i == len(proposal[0]) - 1)
        end = step.observation
    finally:
        env.close()
    assert outcome.displacement[0] == pytest.approx(float(np.linalg.norm(end.ee_pos - start)))
    torch.testing.assert_close(outcome.features, visits.agent.encode_observation([end]).features)


def test_the_probe_records_the_motion_split_of_every_source(measured):
    _, _, result, *_ = measured
    overall = result.rows[-1]
    for source in XS.SOURCES:
        motion = overall[source]["motion"]
        halves = [motion[m]["states"] for m in XT.MOTIONS if motion[m] is not None]
        assert sum(halves) == overall[source]["states"]
    assert result.settings["moved_threshold_m"] == XT.MOVED_THRESHOLD_M and result.settings["imagine_with"] is None


def test_the_paired_measurement_reads_the_cached_states_and_differs_only_where_the_world_model_acts(measured):
    _, _, result, _, paired = measured
    assert result.settings["states"] == "measured: probes/exposure_states/stage3.safetensors"
    assert paired.settings["states"] == "reused: probes/exposure_states/stage3.safetensors"
    assert paired.timing["rollout_s"] == 0.0 and paired.episodes == result.episodes  # no second rollout
    assert paired.rows == result.rows and result.paired is None  # the very states, measured the same way
    assert paired.paired["imagine_with"] == "stage1" and paired.settings["imagine_with"] == "stage1"
    assert set(paired.provenance["checkpoints"]) == {"stage3", "stage1"}
    for row, twin in zip(paired.rows, paired.paired["rows"]):
        assert twin["task"] == row["task"]
        for source in XS.SOURCES:
            difference, after = twin[source]["difference"], twin[source]["after"]
            for same in ("proposal_l1", "copy_error"):  # same proposal, same current features: exactly zero
                assert (difference[same]["mean"], difference[same]["low"], difference[same]["high"]) == (0.0, 0.0, 0.0)
                assert after[same]["mean"] == row[source][same]["mean"]
            assert difference["imagination_error"]["mean"] == pytest.approx(
                after["imagination_error"]["mean"] - row[source]["imagination_error"]["mean"]
            )
            assert difference["imagination_error"]["mean"] != 0.0  # another world model imagines
            assert difference["states"] == row[source]["states"]


def test_a_redecision_keeps_the_rollouts_proposals_bit_for_bit_and_changes_the_imagination(measured, cached):
    run, *_ = measured
    other, _ = load_refining_agent(run, "stage3", imagine_with="stage1")
    for source, states in cached.sources.items():
        decided = cached.decided[source]
        again = XS.redecide(other, states, decided)
        with single_thread():
            made = decide_frames(other, states.current, decided.instructions, decided.noise, None, decided.batch,
                                 decided.steps)  # fmt: skip
        assert torch.equal(made.proposal, states.proposal), source  # the rollout's (batch 1) or the frames' proposal
        assert torch.equal(again.imagined, made.imagined) and torch.equal(again.refined, made.refined)
        assert not torch.allclose(again.imagined, states.imagined)
        for kept in ("proposal", "target", "valid", "true", "current"):
            assert torch.equal(getattr(again, kept), getattr(states, kept)), kept
        other_noise = XS.Decided(decided.instructions, decided.noise + 1.0, decided.steps, decided.batch)
        with pytest.raises(ValueError, match="did not give the same proposals"):
            XS.redecide(other, states, other_noise)
    with make_env("reach-v3") as env:  # what the decision loop decided from
        assert cached.decided["visited"].instructions == [env.instruction] * len(cached.visited.keys)
    assert cached.decided["visited"].batch == 1


def test_the_states_cache_holds_what_was_measured_and_only_under_its_identity(measured, cached):
    run, visits, *_ = measured
    path = XC.states_path(RunDir(run), "stage3")
    assert cached.reused and cached.settings["decisions"] == len(visits.decisions)
    chosen = XS.evenly(visits.decisions, 2)
    assert cached.visited.keys == [d.point.key for d in chosen]
    assert torch.equal(cached.visited.proposal, torch.stack([d.proposal for d in chosen]))  # the rollout's own
    assert torch.equal(cached.decided["visited"].noise, torch.stack([d.noise for d in chosen]))
    assert XC.read_states(path, cached.identity | {"seed": 1}) is None  # another identity is measured anew
    broken = path.with_name("broken.safetensors")
    broken.write_bytes(b"not a safetensors file")
    assert XC.read_states(broken, cached.identity) is None
    assert XC.read_states(path.with_name("absent.safetensors"), cached.identity) is None
    again = XC.read_states(path, cached.identity)
    for source, states in again.sources.items():
        for name in XS.TENSORS:
            assert torch.equal(getattr(states, name), getattr(cached.sources[source], name)), (source, name)
        np.testing.assert_array_equal(states.displacement, cached.sources[source].displacement)


def test_the_paired_table_gives_the_paired_difference_of_the_same_states():
    threshold = XT.MOVED_THRESHOLD_M
    visited = _synthetic("visited", [0.0, threshold, 0.5 * threshold, 0.2], ["a", "a", "b", "b"])
    demo = _synthetic("demonstration", [0.1, 0.1], ["d", "e"])
    # the other world model imagines 2 instead of 1 (MSE to the true 0: 1 -> 4) and the refined chunk is a quarter
    # of the proposal instead of a half, so state i's gain (proposal L1 i + 1) grows by (i + 1) / 4
    after = [replace(s, imagined=2 * s.imagined, refined=s.proposal / 4) for s in (demo, visited)]
    rows = XT.paired_table((demo, visited), tuple(after), seed=0)
    assert [r["task"] for r in rows] == ["reach-v3", "all"]
    overall = rows[-1]["visited"]
    difference = overall["difference"]
    assert difference["imagination_error"]["mean"] == pytest.approx(3.0)  # MSE 1 -> 4
    assert difference["proposal_l1"]["mean"] == 0.0 and difference["copy_error"]["mean"] == 0.0
    assert difference["gain"]["mean"] == pytest.approx((1 + 2 + 3 + 4) / 4 / 4)
    assert overall["after"]["refined_l1"]["mean"] == pytest.approx((1 + 2 + 3 + 4) / 4 / 4)
    # moved = states 1 and 3 (proposal L1 2 and 4), still = states 0 and 2 (1 and 3)
    assert difference["motion"]["moved"]["gain"]["mean"] == pytest.approx((2 + 4) / 2 / 4)
    assert difference["motion"]["still"]["gain"]["mean"] == pytest.approx((1 + 3) / 2 / 4)
    assert difference["motion"]["still"]["states"] == 2
    assert rows[-1]["demonstration"]["difference"]["motion"]["still"] is None
    with pytest.raises(ValueError, match="same states"):
        XT.paired_table((demo, visited), (demo, replace(visited, keys=["a", "b", "b", "b"])), seed=0)


def test_the_motion_and_paired_tables_show_an_empty_half_as_such():
    visited = _synthetic("visited", [0.2, 0.2], ["a", "b"])
    demo = _synthetic("demonstration", [0.0, 0.0], ["d", "e"])
    settings = {"moved_threshold_m": XT.MOVED_THRESHOLD_M}
    data = {"rows": XT.exposure_table(demo, visited, 0), "settings": settings}
    headers, rows = motion_rows(data)
    assert len(headers) == len(rows[0]) == 9
    still_visited = [r for r in rows if r[:2] == ["all", "visited"] and r[2].startswith("still")][0]
    assert still_visited[3:] == ["0 (0)", *["—"] * len(XS.QUANTITIES)]
    assert "there is no still state" in motion_reading(data).split("On visited")[1]
    data["paired"] = {
        "imagine_with": "stage1",
        "rows": XT.paired_table((demo, visited), (demo, visited), 0),
    }
    headers, rows = paired_rows(data)
    assert headers[5] == "imagination error: stage1 WM" and len(rows) == 3 * 2 * 2
    difference = [r for r in rows if r[:3] == ["all", "visited", "all"]][0][6]
    assert difference == "+0.0000 [+0.0000, +0.0000]"
    assert "the paired change is not distinguishable" in paired_reading(data)


@pytest.mark.parametrize(
    "field", [{"imagine_with": "../x"}, {"imagine_with": "nope"}, {"moved_threshold": 0.0}, {"moved_threshold": "1"}]
)
def test_bad_imagination_or_threshold_is_refused(tiny_run, field):
    with pytest.raises(ValueError):
        X.measure_exposure(tiny_run, progress=False, **field)
