"""The on-policy study: plan, skip, resume, budgets, tables, readings and the report section.

The plan and its execution run on a private copy of the tiny run with a fake :class:`probes.onpolicy_work.Work`
(no collection, no training): each unit returns a synthetic result (an evaluation file, an exposure
result), so the tables and the report section are built from known numbers.
"""

from __future__ import annotations

import copy
import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from eva_lab.eval.results import FORMAT
from eva_lab.run import RunDir, atomic_write_json
from eva_lab.stats.rates import SuccessRate
from probes import exposure_states as XS
from probes import exposure_stats as XT
from probes import onpolicy as O
from probes import onpolicy_plan as OP
from probes import onpolicy_tables as OT
from probes import onpolicy_work as OW
from probes.engine import Status
from reports.blocks import Heading, Missing, Paragraph, Report, TableBlock
from reports.onpolicy import (
    TITLES,
    cost_text,
    exposure_reading,
    grid_reading,
    onpolicy_section,
    success_reading,
    world_model_reading,
)
from tests.fixtures_tiny_run import private_copy

SCALE = dict(eval_episodes_per_task=1, execute=8, max_steps=24, workers=1)
SETTINGS = OP.OnPolicySettings(**SCALE, training_fraction=0.34)
N = 20

PLAN = [
    "collect onpolicy", "encode onpolicy", "train stage3-finetune", "train stage3-onpolicy+finetune",
    "eval stage3 proposal test", "eval stage3 refined test", "eval stage3-finetune refined test",
    "eval stage3-onpolicy+finetune refined test",
    "eval stage3 proposal validation", "eval stage3 refined validation", "eval stage3-finetune refined validation",
    "eval stage3-onpolicy+finetune refined validation",
    "exposure stage3", "exposure stage3-onpolicy+finetune",
    "grounded futures", "train stage3-future-true+finetune", "train stage3-future-mix+finetune",
    "eval stage3-finetune refined future-oracle test", "eval stage3-future-true+finetune refined test",
    "eval stage3-future-true+finetune refined future-oracle test", "eval stage3-future-mix+finetune refined test",
    "eval stage3-future-mix+finetune refined future-oracle test",
    "train stage1-onpolicy", "exposure stage3 wm-stage1-onpolicy", "eval stage3 refined wm-stage1-onpolicy test",
    "train stage3-wm-onpolicy+finetune", "eval stage3-wm-onpolicy+finetune refined test",
    "exposure stage3-wm-onpolicy+finetune",
]  # fmt: skip
"""Every unit of the default study, in the order it runs."""


def write_eval(run: RunDir, name: str, solved: int, mode: str = "refined", refinement: float = 0.5) -> str:
    """A synthetic evaluation of ``N`` starts whose first ``solved`` succeed; its path relative to the run."""
    outcomes = [i < solved for i in range(N)]
    episodes = [
        {"task": "reach-v3", "seed": 1_000_000 + i, "success": ok, "refinement": [] if mode == "proposal" else
         [refinement] * 2} for i, ok in enumerate(outcomes)
    ]  # fmt: skip
    settings = {"format": FORMAT, "checkpoint": name, "mode": mode, "steps": 3, "execute": 8, "rounds": 1}
    data = {"settings": settings, "episodes": episodes, "overall": {"success": SuccessRate.of(outcomes).to_dict()}}
    file = name.replace(" ", "_") + ".json"
    atomic_write_json(run.eval_result(file), data)
    return f"eval/{file}"


def _states(source: str, gains: list[float], displacement: list[float]) -> XS.SourceStates:
    """States whose proposal L1 is 1 and whose refined L1 is 1 - gain; imagination error 1, copy-current 0."""
    n = len(gains)
    proposal = torch.ones(n, 2, 1)
    return XS.SourceStates(
        source, ["reach-v3"] * n, [f"{source}{i % 2}" for i in range(n)], proposal,
        proposal - torch.tensor(gains, dtype=torch.float32)[:, None, None], torch.zeros(n, 2, 1),
        torch.ones(n, 2, dtype=torch.bool), torch.ones(n, 3, 1), torch.zeros(n, 3, 1), torch.zeros(n, 3, 1),
        np.asarray(displacement),
    )  # fmt: skip


def exposure_result(visited_gain: float, imagine_with: str = "") -> dict:
    """A synthetic exposure result: demonstration gain 0.3, ``visited_gain`` on four visited states (two moved).

    With ``imagine_with`` also the paired re-decision: the other world model imagines 0.5 on the two still
    visited states (imagination error 1 -> 0.25) and 2 on the two moved ones (1 -> 4), the refined chunks kept.
    """
    demo = _states("demonstration", [0.3] * 4, [0.1] * 4)
    visited = _states("visited", [visited_gain] * 4, [0.0, 0.0, 0.1, 0.1])
    scale = {"decisions": 9, "visited": 4, "frames": 4, "moved_threshold_m": XT.MOVED_THRESHOLD_M}
    result = {"rows": XT.exposure_table(demo, visited, 0), "paired": None, "settings": scale}
    if imagine_with:
        imagined = torch.tensor([0.5, 0.5, 2.0, 2.0])[:, None, None].expand(4, 3, 1)
        rows = XT.paired_table((demo, visited), (demo, replace(visited, imagined=imagined)), 0)
        result["paired"] = {"imagine_with": imagine_with, "rows": rows}
    return result | {"settings": scale | {"imagine_with": imagine_with or None}}


GROUNDED = {"frames": 3, "samples": 2, "futures": 6, "seconds": 1.5, "seconds_per_future": 0.25, "machine": "cpu",
            "seconds_by_phase": {"proposals": 0.5, "simulation": 0.5, "encoding": 0.5}}  # fmt: skip
"""A synthetic cost of the grounded futures (``eva_lab.train.grounded``'s ``meta.json`` fields the study keeps)."""

SOLVED = {"eval stage3 proposal": 10, "eval stage3 refined": 12, "eval stage3-finetune refined": 13,
          "eval stage3-onpolicy+finetune refined": 19, "eval stage3 refined wm-stage1-onpolicy": 14}  # fmt: skip
"""Successes of each evaluation (by id without its split); every other evaluation solves 12."""


class FakeWork:
    """Done when it ran (in any call); each unit's result synthetic; sees the record before every unit."""

    def __init__(self, run: RunDir):
        self.run_dir, self.finished, self.calls, self.seen = run, set(), [], []
        self.onpolicy_gain = 0.2

    def result(self, unit: OP.Unit) -> dict | None:
        if unit.kind == "eval":
            key = unit.id.rsplit(" ", 1)[0]
            return {"file": write_eval(self.run_dir, unit.id, SOLVED.get(key, 12), unit.mode)}
        if unit.kind == "exposure":
            return exposure_result(self.onpolicy_gain if unit.checkpoint == OP.ONPOLICY else 0.05, unit.imagine_with)
        return GROUNDED if unit.kind == "grounded" else None

    def status(self, plan, unit, record):
        return Status(unit.id in self.finished, "", self.result(unit) if unit.id in self.finished else None)

    def run(self, plan, unit, restart, progress):
        record = json.loads(plan.run.probe_result("onpolicy").read_text())
        self.seen.append(sorted(uid for uid, r in record["units"].items() if r["status"] == "ran"))
        self.calls.append((unit.id, restart))
        self.finished.add(unit.id)
        return self.result(unit)


@pytest.fixture(scope="module")
def studied(tiny_run, tmp_path_factory):
    """A private tiny run after one whole (fake) study, its fake work and the result."""
    run = RunDir(private_copy(tiny_run, tmp_path_factory.mktemp("onpolicy") / "run"))
    work = FakeWork(run)
    return run, work, O.run_onpolicy_study(run.root, SETTINGS, progress=False, work=work)


def test_every_unit_runs_once_in_plan_order_and_the_record_is_rewritten_after_each(studied):
    run, work, result = studied
    assert [unit.id for unit in result.plan.units] == PLAN
    assert [uid for uid, _ in work.calls] == PLAN and result.ran == PLAN
    assert work.seen == [sorted(PLAN[:i]) for i in range(len(PLAN))]  # the record on disk before each unit
    record = json.loads(run.probe_result("onpolicy").read_text())
    assert record["complete"] and record["probe"] == "onpolicy" and [u["id"] for u in record["plan"]] == PLAN
    assert sorted(record["units"]) == sorted(PLAN)
    assert all(r["status"] == "ran" and r["work_s"] == r["wall_s"] >= 0 for r in record["units"].values())
    assert record["training_steps"] == dict.fromkeys(OP.VARIANTS, 1)
    assert set(OP.VARIANTS) == {uid.split(" ", 1)[1] for uid in PLAN if uid.startswith("train ")}
    assert record["settings"]["finetune_fraction"] == OP.FINETUNE_FRACTION == 0.25
    assert record["evaluation"]["episodes_per_task"] == 1 and record["evaluation"]["max_steps"] == 24


def test_budgets_are_the_studys_and_sum_the_parts_work(studied):
    run, _, result = studied
    record = json.loads(run.probe_result("onpolicy").read_text())
    budgets, parts = record["budgets"], record["parts"]
    assert {name: b["budget_s"] for name, b in budgets.items()} == {"onpolicy": 1200.0, "grounded+world_model": 1800.0}
    assert budgets["grounded+world_model"]["parts"] == ["grounded", "world_model"]
    assert budgets["grounded+world_model"]["work_s"] == pytest.approx(
        parts["grounded"]["work_s"] + parts["world_model"]["work_s"]
    )
    assert [parts[p]["units"] for p in OP.PARTS] == [14, 8, 6]
    assert all(b["complete"] and b["within"] for b in budgets.values())


def test_a_second_call_skips_every_unit_and_keeps_the_tables(studied):
    run, work, first = studied
    calls = len(work.calls)
    again = O.run_onpolicy_study(run.root, SETTINGS, progress=False, work=work)
    assert len(work.calls) == calls and not again.ran and again.skipped == PLAN
    assert again.tables == first.tables and set(again.tables) == set(TITLES)


def test_what_reads_a_unit_that_runs_is_redone_and_a_training_then_restarts(studied):
    run, work, _ = studied
    work.finished -= {"collect onpolicy", "train stage3-future-true+finetune"}
    plan = O.plan_onpolicy(run.root, SETTINGS, work)
    notes = {unit.id: unit.note for unit in plan.pending}
    assert notes["encode onpolicy"] == "after collect onpolicy"
    assert notes["train stage3-onpolicy+finetune"] == notes["train stage1-onpolicy"] == "after encode onpolicy"
    assert notes["eval stage3-wm-onpolicy+finetune refined test"] == "after train stage3-wm-onpolicy+finetune"
    assert "eval stage3 refined test" not in notes and "grounded futures" not in notes
    assert "train stage3-finetune" not in notes  # the control reads no on-policy data
    before = len(work.calls)
    O.run_onpolicy_study(run.root, SETTINGS, progress=False, work=work)
    restarts = dict(work.calls[before:])
    assert list(restarts) == [unit.id for unit in plan.pending]
    assert all(restarts[f"train {name}"] for name in (OP.ONPOLICY, OP.WORLD_MODEL, OP.WM_REFINER))
    assert restarts["train stage3-future-true+finetune"] is False  # its grounded futures did not change: it resumes


def test_the_library_trusts_a_record_only_with_the_same_identity_and_its_outputs(studied):
    run, work, _ = studied
    plan = O.plan_onpolicy(run.root, SETTINGS, work)
    units = {unit.id: unit for unit in plan.units}
    library, collect = OW.Library(), units["collect onpolicy"]
    record = {"status": "ran", "identity": plan.identity(collect), "result": {"episodes": 4}}
    assert not library.status(plan, collect, record).done  # no RUN/onpolicy/demos.h5
    run.onpolicy.demos.parent.mkdir(parents=True, exist_ok=True)
    run.onpolicy.demos.write_bytes(b"")
    assert library.status(plan, collect, record) == Status(True, "recorded as done", {"episodes": 4})
    other = O.plan_onpolicy(run.root, OP.OnPolicySettings(**SCALE, beta=0.25), work)
    assert not library.status(other, collect, record).done  # another mixing rule: collect again
    exposure = units["exposure stage3"]
    measured = {"provenance": {"checkpoints": {"stage3": {"checkpoint_id": plan.sidecars["stage3"]["checkpoint_id"]}}}}
    record = {"status": "ran", "identity": plan.identity(exposure), "result": measured}
    assert library.status(plan, exposure, record).done
    stale = {"provenance": {"checkpoints": {"stage3": {"checkpoint_id": "an earlier save"}}}}
    assert not library.status(plan, exposure, record | {"result": stale}).done
    assert not library.status(plan, units["train stage3-onpolicy+finetune"], {}).done  # never trained
    assert not library.status(plan, units["eval stage3 proposal validation"], {}).done  # never evaluated


def test_the_world_models_fine_tune_trains_a_share_and_its_paired_exposure_reads_the_plain_ones(studied):
    steps = OP.variant_steps({"stage1": 1000, "stage3": 800}, 0.5)
    assert steps == {OP.WORLD_MODEL: 125} | dict.fromkeys(
        (OP.CONTROL, OP.ONPOLICY, OP.FUTURE_TRUE, OP.FUTURE_MIX, OP.WM_REFINER), 100
    )
    run, _, _ = studied
    work = FakeWork(run)
    work.finished = set(PLAN) - {"exposure stage3"}
    plan = O.plan_onpolicy(run.root, SETTINGS, work)
    units = {unit.id: unit for unit in plan.units}
    paired = units["exposure stage3 wm-stage1-onpolicy"]
    assert paired.after == ("train stage1-onpolicy", "exposure stage3") and paired.note == "after exposure stage3"
    assert paired.estimate_s == pytest.approx(plan.costs.decision_s * (SETTINGS.frames + SETTINGS.visited))
    assert paired.estimate_s < units["exposure stage3"].estimate_s  # no rollout, no label, no true future
    assert units["exposure stage3-wm-onpolicy+finetune"].after == ("train stage3-wm-onpolicy+finetune",)


@pytest.mark.parametrize(
    "bad",
    [{"beta": 1.5}, {"training_fraction": 0.0}, {"parts": ("nope",)}, {"parts": ()}, {"samples": 0},
     {"validation": 1}, {"checkpoint": "../x"}, {"episodes_per_task": 0}, {"eval_episodes_per_task": 0},
     {"frames": 0}, {"seed": -1}],
)  # fmt: skip
def test_bad_settings_are_refused(bad):
    with pytest.raises(ValueError):
        OP.OnPolicySettings(**bad)


def test_the_plan_refuses_what_the_run_cannot_evaluate(studied):
    run, work, _ = studied
    with pytest.raises(ValueError, match="OnPolicySettings"):
        O.plan_onpolicy(run.root, {"beta": 0.5}, work)
    with pytest.raises(ValueError, match="exceeds the chunk horizon"):
        O.plan_onpolicy(run.root, OP.OnPolicySettings(**{**SCALE, "execute": 99}), work)


def test_the_tables_hold_the_paired_numbers_of_their_evaluations(studied):
    _, _, result = studied
    success = result.tables["success"]
    assert success["splits"] == ["test", "validation"]
    proposal, offline, control, onpolicy = (row["test"] for row in success["rows"])
    assert [c["success"]["successes"] for c in (proposal, offline, control, onpolicy)] == [10, 12, 13, 19]
    assert onpolicy["vs"]["stage3"]["difference"] == pytest.approx(7 / N)
    assert onpolicy["vs"]["stage3"]["mcnemar_p"] == pytest.approx(2 * 0.5**7)
    assert onpolicy["vs"]["control"]["difference"] == pytest.approx(6 / N) and "control" not in control["vs"]
    assert offline["vs"]["proposal"]["difference"] == pytest.approx(2 / N) and "stage3" not in offline["vs"]
    assert onpolicy["refinement"]["mean"] == pytest.approx(0.5) and proposal["refinement"]["mean"] is None
    grid = result.tables["grid"]
    assert [row["checkpoint"] for row in grid["rows"]] == [OP.CONTROL, OP.FUTURE_TRUE, OP.FUTURE_MIX]
    assert grid["rows"][0]["cells"]["imagined"]["file"] == control["file"] and grid["cost"] == GROUNDED
    assert grid["rows"][1]["cells"]["imagined"]["vs"]["control"]["difference"] == pytest.approx(-1 / N)
    assert grid["rows"][1]["cells"]["oracle"]["vs"]["imagined"]["difference"] == 0.0
    assert grid["rows"][0]["cells"]["imagined"]["vs"]["stage3"]["difference"] == pytest.approx(1 / N)
    wm = result.tables["world_model"]
    assert [(r["kind"], r["checkpoint"], r["imagine_with"]) for r in wm["rows"]] == [
        ("before", OP.OFFLINE, ""), ("after", OP.OFFLINE, OP.WORLD_MODEL), ("difference", OP.OFFLINE, OP.WORLD_MODEL),
        ("retrained", OP.WM_REFINER, ""),
    ]  # fmt: skip
    before, after, difference, retrained = (row["visited"] for row in wm["rows"])
    assert before["motion"]["still"]["states"] == difference["motion"]["still"]["states"] == 2
    assert before["imagination_error"]["mean"] == pytest.approx(1.0)
    assert after["motion"]["still"]["imagination_error"]["mean"] == pytest.approx(0.25)
    assert after["motion"]["moved"]["imagination_error"]["mean"] == pytest.approx(4.0)
    assert difference["motion"]["still"]["imagination_error"]["mean"] == pytest.approx(-0.75)
    assert difference["motion"]["moved"]["imagination_error"]["mean"] == pytest.approx(3.0)
    assert difference["imagination_error"]["mean"] == pytest.approx((2 * -0.75 + 2 * 3.0) / 4)
    assert difference["gain"]["mean"] == 0.0 and difference["copy_error"]["high"] == 0.0  # the refined chunks kept
    assert retrained["gain"]["mean"] == pytest.approx(0.05) and wm["retrained_scale"]["imagine_with"] is None
    swap = wm["rows"][1]["success"]
    assert swap["success"]["successes"] == 14 and wm["rows"][2]["paired_success"] == swap["vs"]["stage3"]
    assert swap["vs"]["stage3"]["difference"] == pytest.approx(2 / N) and wm["rows"][2]["success"] is None
    assert wm["rows"][3]["success"]["vs"]["control"]["difference"] == pytest.approx(-1 / N)
    assert wm["scale"]["imagine_with"] == OP.WORLD_MODEL
    gaps = [row["gap"]["gain"]["mean"] for row in result.tables["exposure"]["rows"]]
    assert gaps == pytest.approx([0.05 - 0.3, 0.2 - 0.3])


def test_the_readings_follow_the_numbers(studied):
    run, _, result = studied
    table = copy.deepcopy(result.tables["success"])
    read = success_reading(table)
    assert (
        read.startswith("On the test starts Stage 3 fine-tuned with on-policy data solves 95.0% (n = 20): +30.0 points")
        and "against the control fine-tuned on its own data" in read
    )
    assert (
        "+35.0 points" in read
        and ", distinguishable (Holm-adjusted p = " in read.split("against the offline Stage 3")[1].split(" and ")[0]
    )
    against = {name: table["rows"][i]["test"]["file"] for i, name in enumerate(("proposal", "stage3", "control"))}
    table["rows"][3]["test"] = OT.eval_cell(run, write_eval(run, "worse", 11), against)
    changed = success_reading(table)
    assert changed != read and "-10.0 points" in changed and "-5.0 points" in changed
    assert "not distinguishable at n = 20" in changed
    exposure = exposure_reading(result.tables["exposure"])
    assert exposure.startswith("The offline refiner's exposure gap") and "+0.2000" in exposure
    wm = world_model_reading(result.tables["world_model"])
    assert wm.startswith("On the same 4 visited states (2 episodes) the on-policy world model's imagination error is")
    assert "on still states the change is -0.7500" in wm and "on moved states the change is +3.0000" in wm
    assert "The refinement gain's paired change is not distinguishable at n = 4" in wm
    assert "In closed loop, imagining with it: +10.0 points" in wm
    assert "the refiner fine-tuned with it: -5.0 points" in wm and "against the control" in wm
    cost = cost_text(GROUNDED)
    assert cost.startswith("Grounded futures: 6 (3 frames x 2 proposal sample(s)) in 2 s") and "250.0 ms" in cost
    grid = grid_reading(result.tables["grid"])
    assert grid.startswith("Fine-tuned on true futures, imagining at test time: 60.0% (n = 20), -5.0 points")
    assert "The control (imagined futures) with the oracle future: -5.0 points" in grid and grid.endswith(cost)


def test_the_report_section_renders_the_stored_study(studied):
    run, _, result = studied
    report = Report(run)
    onpolicy_section(report)
    kinds = [type(block) for block in report.blocks]
    assert kinds == [Heading, Paragraph, TableBlock, TableBlock, TableBlock, TableBlock]
    assert report.blocks[1].text.startswith("Budgets (this machine): onpolicy:")
    tables = report.blocks[2:]
    assert [t.caption.split(". ")[0] for t in tables] == list(TITLES.values())
    assert tables[0].reading == success_reading(result.tables["success"]) and len(tables[0].rows) == 4
    assert "80% power" in tables[0].caption  # its power, from its n and discordance
    assert all(t.reading for t in tables) and not report.missing
    world_model = tables[3]
    assert [row[0] for row in world_model.rows] == [label for _, label, _, _ in OT.WM_ROWS]
    assert [row[1] for row in world_model.rows] == ["2 / 2"] * 4  # moved / still: the same states in the paired rows
    difference = world_model.rows[2]
    assert difference[world_model.headers.index("imagination error still")] == "-0.7500 [-0.7500, -0.7500]"
    assert difference[-4:-2] == ["-", "-"] and difference[-2].startswith("+10.0") and difference[-1] == "-"
    assert world_model.rows[3][-1].startswith("-5.0")  # the fine-tuned refiner against the control
    assert "moved: >= 1.0 cm" in world_model.caption and "paired" in world_model.caption


def test_the_report_says_not_run_without_the_study_and_missing_for_an_unfinished_part(tiny_run, tmp_path):
    run = RunDir(private_copy(tiny_run, tmp_path / "run"))
    report = Report(run)
    onpolicy_section(report)
    assert [type(b) for b in report.blocks] == [Heading, Paragraph] and not report.missing
    assert report.blocks[1].text == f"not run: eva-lab probe onpolicy --run {run.root}"
    work = FakeWork(run)
    O.run_onpolicy_study(run.root, OP.OnPolicySettings(**SCALE, parts=("onpolicy",)), progress=False, work=work)
    report = Report(run)
    onpolicy_section(report)
    assert [m.command.rsplit(" ", 1)[-1] for m in report.missing] == ["grounded", "world_model"]
    assert [type(b) for b in report.blocks] == [Heading, Paragraph, TableBlock, TableBlock, Missing, Missing]
    assert "grounded+world_model: 0.0 min of 30.0 min (within; not finished)" in report.blocks[1].text
    later = O.run_onpolicy_study(run.root, OP.OnPolicySettings(**SCALE, parts=("grounded",)), progress=False, work=work)
    assert set(later.tables) == {"success", "exposure", "grid"}  # the first call's tables are kept
    assert later.ran[0] == "grounded futures" and "collect onpolicy" in later.skipped


def test_a_selected_part_runs_the_units_it_reads_and_nothing_of_the_others(studied):
    run, _, _ = studied
    plan = O.plan_onpolicy(run.root, OP.OnPolicySettings(**SCALE, parts=("world_model",)), FakeWork(run))
    part = {unit.id: unit.part for unit in plan.units}
    assert [uid for uid in PLAN if part[uid] == "world_model"] == [
        "collect onpolicy", "encode onpolicy", "train stage3-finetune", "eval stage3 proposal test",
        "eval stage3 refined test", "eval stage3-finetune refined test", "exposure stage3", *PLAN[-6:],
    ]  # fmt: skip
    assert [unit.id for unit in plan.pending] == [uid for uid in PLAN if part[uid] == "world_model"]
    assert {u.note for u in plan.units if u.part == "grounded"} == {"part grounded not selected"}


@pytest.mark.slow
def test_the_whole_study_runs_on_the_tiny_run_and_a_second_call_skips_it(tiny_run, tmp_path):
    run = RunDir(private_copy(tiny_run, tmp_path / "run"))
    settings = OP.OnPolicySettings(
        **SCALE, episodes_per_task=1, training_fraction=0.34, frames=4, visited=2, validation=False
    )
    result = O.run_onpolicy_study(run.root, settings, progress=False)
    assert result.ran == [unit.id for unit in result.plan.units] and set(result.tables) == set(TITLES)
    assert json.loads((run.onpolicy.root / "collect.json").read_text())["episodes"] == 1
    stage3 = json.loads(run.checkpoint("stage3").with_suffix(".json").read_text())["checkpoint_id"]
    for name in OP.VARIANTS:
        meta = json.loads(run.checkpoint(name).with_suffix(".json").read_text())["metadata"]
        assert meta["steps"] == 1 and meta["init_from"]["checkpoint"] == (
            "stage2" if name == OP.WORLD_MODEL else "stage3"
        )
        assert name == OP.WORLD_MODEL or meta["init_from"]["checkpoint_id"] == stage3
    success = result.tables["success"]["rows"]
    assert all(row["test"]["success"]["n"] == 1 for row in success)
    assert result.tables["grid"]["cost"]["futures"] > 0
    paired = result.units["exposure stage3 wm-stage1-onpolicy"]["result"]
    assert paired["settings"]["states"].startswith("reused") and paired["timing"]["rollout_s"] == 0.0
    assert paired["rows"] == result.units["exposure stage3"]["result"]["rows"]  # the same states, measured once
    assert [row["kind"] for row in result.tables["world_model"]["rows"]] == [kind for kind, *_ in OT.WM_ROWS]
    report = Report(run)
    onpolicy_section(report)
    assert not report.missing and sum(isinstance(b, TableBlock) for b in report.blocks) == 4
    again = O.run_onpolicy_study(run.root, settings, progress=False)
    assert not again.ran and again.tables == result.tables


def test_a_killed_study_leaves_every_finished_unit_recorded_and_resumes_from_the_next(tiny_run, tmp_path):
    run = RunDir(private_copy(tiny_run, tmp_path / "run"))
    work = FakeWork(run)
    killing = work.run

    def run_until_the_fourth(plan, unit, restart, progress):
        if len(work.calls) == 3:
            raise KeyboardInterrupt
        return killing(plan, unit, restart, progress)

    work.run = run_until_the_fourth
    with pytest.raises(KeyboardInterrupt):
        O.run_onpolicy_study(run.root, SETTINGS, progress=False, work=work)
    record = json.loads(run.probe_result("onpolicy").read_text())
    assert not record["complete"]
    assert sorted(uid for uid, r in record["units"].items() if r["status"] == "ran") == sorted(PLAN[:3])
    assert record["budgets"]["onpolicy"]["complete"] is False
    work.run = killing
    resumed = O.run_onpolicy_study(run.root, SETTINGS, progress=False, work=work)
    assert resumed.skipped == PLAN[:3] and resumed.ran == PLAN[3:]
