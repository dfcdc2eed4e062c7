"""``eva-lab probe verify`` end to end on the tiny run: every part, the report, resume."""

from __future__ import annotations

import json

import numpy as np
import pytest

from eva_lab.futures import FUTURES
from eva_lab.run import RunDir
from probes.verify import PARTS, VerifySettings, episode_bootstrap, run_probe
from probes.verify_table import closed_loop_reading
from tests.fixtures_tiny_run import private_copy

SMALL = VerifySettings(episodes_per_task=1, max_steps=16, max_frames=12, points=2, candidates=4, attention_frames=6)


@pytest.fixture(scope="module")
def probed(tiny_run, tmp_path_factory):
    run = private_copy(tiny_run, tmp_path_factory.mktemp("verify") / "run")
    result, path = run_probe(run, SMALL, progress=False)
    return run, result, path


def test_every_part_is_stored_with_its_figures(probed):
    run, result, path = probed
    data = json.loads(path.read_text())
    assert data["complete"] and set(data["parts"]) == {*PARTS, "anatomy"}
    assert set(data["identities"]) == set(PARTS)
    for name in result.figures.values():
        assert (RunDir(run).probes / name).read_bytes()[:4] == b"\x89PNG"


def test_closed_loop_rows_pair_every_future_with_the_imagined_one(probed):
    run, result, _ = probed
    rows = {row["future"]: row for row in result.parts["closed_loop"]["rows"]}
    assert set(rows) == {"proposal", *FUTURES}
    seeds = {
        future: [e["seed"] for e in json.loads((run / row["file"]).read_text())["episodes"]]
        for future, row in rows.items()
    }
    assert len({tuple(s) for s in seeds.values()}) == 1  # the same starts in every cell
    assert rows["imagined"]["change"]["mean"] is None  # the default refinement is not compared with itself
    for future in FUTURES[1:]:
        assert rows[future]["vs_imagined"]["n"] == rows[future]["success"]["n"]
        assert rows[future]["change"]["n"] == rows[future]["refinement"]["n"] > 0


def test_the_traced_rollout_ends_like_the_evaluation(probed):
    _, result, _ = probed
    check = result.parts["anatomy"]["success_check"]
    assert check["compared"] == 1 and check["equal"] is True and check["mismatches"] == []
    assert len(result.parts["distributions"]["visited_states"]) == SMALL.points // 2
    sources = {s["source"] for s in result.parts["consequence"]["sources"]}
    assert sources == {"held-out demonstration", "rollout"}


def test_a_second_call_reuses_every_part(probed):
    run, result, _ = probed
    before = {p.name: p.stat().st_mtime_ns for p in RunDir(run).eval.glob("*.json")}
    again, _ = run_probe(run, SMALL, progress=False)
    assert again.parts == json.loads(json.dumps(result.parts)) and again.wall_s == result.wall_s
    assert {p.name: p.stat().st_mtime_ns for p in RunDir(run).eval.glob("*.json")} == before


def test_a_changed_setting_reruns_only_the_parts_that_read_it(probed):
    run, result, _ = probed
    changed = VerifySettings(**{**SMALL.__dict__, "attention_frames": 4, "parts": ("attribution",)})
    again, _ = run_probe(run, changed, progress=False)
    assert again.parts["attribution"]["frames"]["frames"] == 4
    assert again.parts["interventions"] == json.loads(json.dumps(result.parts["interventions"]))


def test_the_report_has_a_table_with_a_reading_for_every_part(probed):
    from reports.blocks import Report, TableBlock
    from reports.verify import verify_section

    run, _, _ = probed
    report = Report(RunDir(run))
    verify_section(report)
    tables = [block for block in report.blocks if isinstance(block, TableBlock)]
    assert len(tables) == len(PARTS) + 1 and all(table.reading for table in tables)
    assert not report.missing


def test_episode_bootstrap_pools_decisions_and_resamples_episodes():
    stats = episode_bootstrap([[1.0, 1.0, 1.0], [4.0]])
    assert stats["mean"] == pytest.approx(7 / 4) and stats["n"] == 4 and stats["clusters"] == 2
    assert stats["low"] == pytest.approx(1.0) and stats["high"] == pytest.approx(4.0)
    assert episode_bootstrap([[], []])["mean"] is None


def test_the_closed_loop_reading_follows_the_holm_adjusted_exact_test():
    rate = {"rate": 0.5, "n": 10, "low": 0.2, "high": 0.8}
    paired = {"difference": 0.2, "low": 0.1, "high": 0.3, "n": 10, "mcnemar_p": 0.01}
    rows = [
        {"future": "imagined", "success": rate, "change": {"mean": None}},
        {"future": "oracle", "success": rate, "vs_imagined": paired, "change": {"mean": np.float64(0.5)}},
        {"future": "current", "success": rate, "vs_imagined": {**paired, "mcnemar_p": 0.3}, "change": {"mean": 0.1}},
    ]
    reading = closed_loop_reading({"rows": rows})
    assert "against it (exact p, Holm-adjusted over 2 comparisons)" in reading
    assert "oracle +20.0 [+10.0, +30.0] points" in reading and "current not distinguishable at n = 10" in reading
    rows[1]["vs_imagined"] = {**paired, "mcnemar_p": 0.03}  # 0.06 after Holm over the two futures
    assert "oracle not distinguishable at n = 10" in closed_loop_reading({"rows": rows})


def test_a_request_of_other_settings_draws_its_own_verify_figures(tmp_path, monkeypatch):
    from types import SimpleNamespace

    from matplotlib.figure import Figure

    from eva_lab.run import probe_result_file
    from probes import anatomy, verify, verify_parts

    run = RunDir(tmp_path / "run")
    run.probes.mkdir(parents=True)
    report_figures = {name: run.probes / f"verify_{name}.png" for name in ("consequence", "worst")}
    for path in report_figures.values():
        path.write_bytes(b"the report's figure")
    monkeypatch.setattr(verify_parts, "figures", lambda run, parts: {"consequence": Figure()})
    monkeypatch.setattr(anatomy, "draw_worst", lambda traces, decoder: Figure())
    monkeypatch.setattr("decoders.train.load_decoder", lambda run, cache: object())
    key = "0123456789"
    with probe_result_file("verify", f"verify-{key}.json"):
        worst = verify_parts._draw_worst(run, SimpleNamespace(decoder=True), None)
        result = verify.VerifyResult(settings={}, parts={"anatomy": {"worst_figure": worst}})
        figures = verify._figures(run, result)
    assert figures == {"worst": f"verify_worst-{key}.png", "consequence": f"verify_consequence-{key}.png"}
    assert all((run.probes / name).read_bytes()[:4] == b"\x89PNG" for name in figures.values())
    assert all(path.read_bytes() == b"the report's figure" for path in report_figures.values())
