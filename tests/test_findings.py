"""The run's own readings restated across training seeds: verdicts, the Holm families, old results refused."""

from __future__ import annotations

import pytest

from eva_lab.eval.findings import VERDICTS, seed_findings
from reports.replicate import findings_block, findings_reading


def _paired(difference: float, p: float) -> dict:
    return {"difference": difference, "low": difference - 0.1, "high": difference + 0.1, "mcnemar_p": p}


def _comparison(one: dict[str, tuple[float, float]], across: dict[str, tuple[float, float]], seeds: list) -> dict:
    """``one`` / ``across``: key (``overall`` or a task) -> (difference, p) on seed 0 / pooled over seeds;
    ``seeds``: the other seeds' overall differences."""
    tasks = [k for k in one if k != "overall"]
    own = {"label": "seed 0", "overall": _paired(*one["overall"]), "per_task": {t: _paired(*one[t]) for t in tasks}}
    others = [
        {"label": f"seed {i + 1}", "overall": _paired(d, 0.5), "per_task": {t: _paired(d, 0.5) for t in tasks}}
        for i, d in enumerate(seeds)
    ]

    def pooled(key):
        d, p = across[key]
        return {"pooled": {"mean": d, "low": d - 0.05, "high": d + 0.05}, "p": p}

    return {
        "a": "Stage 2 proposal",
        "b": "Stage 3",
        "seeds": [own, *others],
        **pooled("overall"),
        "per_task": {t: pooled(t) for t in tasks},
    }


def test_each_reading_gets_the_verdict_of_its_two_adjusted_tests():
    one = {"overall": (-0.09, 0.065), "door": (-0.25, 0.01), "reach": (-0.05, 1.0), "drawer": (0.2, 0.001)}
    across = {"overall": (-0.06, 0.004), "door": (-0.2, 0.001), "reach": (0.0, 1.0), "drawer": (0.01, 0.6)}
    rows = seed_findings({"Stage 3 vs Stage 2 proposal": _comparison(one, across, [-0.1, -0.05, 0.0, 0.02])})
    verdicts = {row["task"]: row["verdict"] for row in rows}
    assert verdicts == {None: "only across seeds", "door": "holds", "drawer": "does not hold", "reach": "neither"}
    assert set(verdicts.values()) == set(VERDICTS)
    overall, door = rows[0], next(r for r in rows if r["task"] == "door")
    assert overall["family"] == 1 and overall["across"]["p_holm"] == 0.004  # alone: nothing to adjust
    assert door["family"] == 3 and door["one_seed"]["p_holm"] == pytest.approx(0.02)  # Holm over the 3 tasks: 2nd of 3
    assert door["across"]["p_holm"] == pytest.approx(0.003)
    assert overall["across"]["same_sign"] == 3 and overall["across"]["seeds"] == 5  # seed 0 and the two below 0


def test_a_difference_of_opposite_sign_across_seeds_does_not_hold():
    rows = seed_findings({"x": _comparison({"overall": (0.2, 0.001)}, {"overall": (-0.1, 0.001)}, [-0.2])})
    assert rows[0]["verdict"] == "does not hold"


def test_the_report_restates_every_finding_and_counts_them():
    one = {"overall": (-0.09, 0.065), "door": (-0.25, 0.01), "reach": (-0.05, 1.0)}
    across = {"overall": (-0.06, 0.2), "door": (-0.2, 0.001), "reach": (0.0, 1.0)}
    findings = seed_findings({"Stage 3 vs Stage 2 proposal": _comparison(one, across, [-0.1])})
    block = findings_block({"findings": findings, "provenance": {}, "comparisons": {"x": {"starts": 80}}})
    assert "n = 80 starts x 2 seeds" in block.caption
    assert [row[1] for row in block.rows] == ["overall", "door", "reach"]
    assert block.rows[1][-1] == "holds" and "Holm" in block.rows[1][2] and "Holm" not in block.rows[0][2]
    reading = findings_reading(findings)
    assert reading.startswith("of 1 difference(s) distinguishable on the run's own seed, 1 hold across 2")
    assert "Stage 3 vs Stage 2 proposal door" in reading and "2 of 3 readings" in reading
    none = seed_findings({"x": _comparison({"overall": (0.1, 0.5)}, {"overall": (0.1, 0.001)}, [0.1])})
    assert findings_reading(none).startswith("no difference is distinguishable on the run's own seed")
    assert "only across seeds: x overall" in findings_reading(none)


def test_a_comparison_written_without_pooled_tasks_is_refused_naming_the_command():
    old = _comparison({"overall": (0.1, 0.5)}, {"overall": (0.1, 0.5)}, [])
    del old["per_task"]
    with pytest.raises(ValueError, match="run `eva-lab replicate` again"):
        seed_findings({"Stage 3 vs Stage 2 proposal": old})


def test_a_call_that_trains_nothing_keeps_the_earlier_calls_times(tmp_path):
    import json

    from eva_lab.run import RunDir
    from probes.replicate import earlier_calls
    from reports.replicate import calls_text

    run = RunDir(tmp_path / "run")
    run.probes.mkdir(parents=True)
    assert earlier_calls(run) == []
    path = run.probe_result("replicate")
    made = {"created": "2026-12-22T13:00:00+00:00", "hardware": "AMD EPYC, 2 CPUs", "commit": "abc"}
    legacy = {
        "settings": {"stage": 2, "seeds": 3},
        "trained": ["stage2-seed-1"],
        "wall_s": {"train": 600.0, "evaluate": 60.0},
        "provenance": made,
    }
    path.write_text(json.dumps(legacy))
    (call,) = earlier_calls(run)  # written before calls were recorded: its one call
    assert call["trained"] == ["stage2-seed-1"] and call["machine"] == "AMD EPYC, 2 CPUs" and call["stage"] == 2
    path.write_text(json.dumps({**legacy, "calls": [call, {**call, "trained": []}]}))
    assert [len(c["trained"]) for c in earlier_calls(run)] == [1, 0]
    said = calls_text(earlier_calls(run))
    assert said.startswith("probes/replicate.json records 2 call(s) that trained and evaluated: 11.0 min, 1 trained")
    path.write_text("{not json")
    assert earlier_calls(run) == [] and calls_text([]) == ""
