"""Representation drift: every category and representation on the tiny run, zero drift for clean vs clean."""

from __future__ import annotations

import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402
from rich.console import Console  # noqa: E402

from eva_lab.envs.perturb import CATEGORIES, PHYSICAL, VISUAL  # noqa: E402
from probes import drift, drift_measure, drift_plan, drift_render, drift_table  # noqa: E402
from reports.blocks import FigureBlock, Heading, Missing, Paragraph, Report, TableBlock  # noqa: E402
from reports.drift import category_reading, drift_section  # noqa: E402
from tests.fixtures_tiny_run import private_copy  # noqa: E402

FRAMES = 4


class Unperturbed:
    """A "perturbation" that changes nothing: every call goes to the clean env it wraps."""

    def __init__(self, env, perturbation):
        self.inner, self.perturbation = env, perturbation

    def __getattr__(self, name):
        return getattr(self.inner, name)


@pytest.fixture(scope="module")
def measured(tiny_run, tmp_path_factory):
    """The probe on a private copy of the tiny run: (run, result, JSON path)."""
    run = private_copy(tiny_run, tmp_path_factory.mktemp("drift") / "run")
    result, path = drift.run_probe(run, frames=FRAMES)
    return run, result, path


def test_token_drift_is_exact_for_identical_tokens_and_scale_free_in_cosine():
    a = torch.randn(3, 5, 7)
    same = drift_measure.token_drift(a, a.clone())
    assert np.all(same["cosine"] == 1.0) and np.all(same["l1"] == 0.0) and np.all(same["relative_l1"] == 0.0)
    scaled = drift_measure.token_drift(a, 3.0 * a)
    np.testing.assert_allclose(scaled["cosine"], 1.0, atol=1e-12)
    np.testing.assert_allclose(scaled["relative_l1"], 2.0, rtol=1e-6)  # 3a is rounded to float32
    np.testing.assert_allclose(drift_measure.token_drift(a, -a)["cosine"], -1.0, atol=1e-12)
    b = torch.randn(3, 5, 7)
    expected = torch.nn.functional.cosine_similarity(a.double().flatten(1), b.double().flatten(1)).numpy()
    np.testing.assert_allclose(drift_measure.token_drift(a, b)["cosine"], expected, atol=1e-12)


def test_drift_writes_every_category_and_every_representation(measured):
    run, result, path = measured
    data = json.loads(path.read_text())
    assert (data["format"], data["probe"], data["level"]) == ("eva-lab/probe/v1", "drift", 1)
    assert [c["category"] for c in data["categories"]] == list(CATEGORIES)
    assert data["frames"]["frames"] == FRAMES == len(data["measured"])
    assert data["frames"]["source"].startswith("held-out demonstrations (heldout/")
    assert data["provenance"]["run"] == run.name and data["missing_checkpoints"] == []
    for c in data["categories"]:
        if c["category"] == "language":
            assert c["representations"] == {} and set(c["not_applicable"]) >= {"representations", "imagination"}
            assert c["text"]["cosine_all"]["n"] == len(c["text"]["variants"]) >= 5
            assert c["text"]["cosine"]["n"] == c["samples"] == sum(v["at_level"] for v in c["text"]["variants"]) > 0
            assert all(v["variant"] != v["training"] and v["cosine"] < 1.0 for v in c["text"]["variants"])
            continue
        assert list(c["representations"]) == list(drift_plan.REPRESENTATIONS) == list(c["localisation"])
        for stats in c["representations"].values():
            assert set(stats) == {"cosine", "l1", "relative_l1"}
            assert stats["cosine"]["low"] <= stats["cosine"]["mean"] <= stats["cosine"]["high"]
            assert stats["cosine"]["n"] == c["samples"] == FRAMES
        if c["category"] in VISUAL:
            assert list(c["imagination"]) == list(drift_plan.WORLD_MODELS)
            assert c["checks"]["clean_render_equals_plain_env"] is True
            assert c["representations"]["raw"]["cosine"]["mean"] < 1.0  # the perturbation changed the pixels
            row = c["imagination"]["stage2"]
            assert row["change"]["mean"] == pytest.approx(row["perturbed"]["mean"] - row["clean"]["mean"], abs=1e-9)
        else:
            assert c["category"] in PHYSICAL and c["imagination"] == {} and "imagination" in c["not_applicable"]
    assert (run / "probes" / data["figure"]).read_bytes().startswith(b"\x89PNG")


def test_clean_against_clean_gives_exactly_zero_drift(tiny_run, tmp_path, monkeypatch):
    def unperturbed(task, resolution, perturbation):
        return Unperturbed(drift_render.make_env(task, resolution), perturbation)

    monkeypatch.setattr(drift_render, "perturbed_env", unperturbed)
    run = private_copy(tiny_run, tmp_path / "run")
    result, _ = drift.run_probe(run, categories=("light", "robot"), frames=3)
    for category in result.categories:
        for stats in category.representations.values():
            assert (stats["cosine"]["mean"], stats["l1"]["mean"], stats["relative_l1"]["mean"]) == (1.0, 0.0, 0.0)
        for row in category.localisation.values():
            assert row["change"]["mean"] == 0.0 and row["clean"]["mean"] == row["perturbed"]["mean"]
        for row in category.imagination.values():
            assert row["change"]["mean"] == 0.0
            assert row["copy_current_clean"]["mean"] == row["copy_current_perturbed"]["mean"]
    assert [c.category for c in result.categories] == ["robot", "light"]  # CATEGORIES order


def test_the_table_and_the_reading_come_from_the_numbers(measured):
    _, result, _ = measured
    console = Console(record=True, width=200)
    console.print(drift_table.drift_table(result))
    text = console.export_text()
    assert all(c.perturbation in text for c in result.categories)
    worst = min(
        (c for c in result.categories if c.representations), key=lambda c: c.representations["raw"]["cosine"]["mean"]
    )
    line = drift_table.reading_line(result.categories)
    assert f"under {worst.perturbation} (cos {worst.representations['raw']['cosine']['mean']:.4f})" in line
    assert line == drift_table.reading_line(json.loads(json.dumps([vars(c) for c in result.categories])))


def test_the_report_section_has_a_table_per_category_the_figure_and_the_reading(measured):
    run, result, _ = measured
    from eva_lab.run import RunDir

    report = Report(RunDir(run))
    drift_section(report)
    kinds = [type(block) for block in report.blocks]
    assert kinds[0] is Heading and kinds.count(TableBlock) == len(CATEGORIES) and kinds.count(FigureBlock) == 1
    assert report.missing == []
    paragraph = next(b for b in report.blocks if isinstance(b, Paragraph))
    assert paragraph.text == f"Reading: {drift_table.reading_line(result.categories)}"
    tables = [b for b in report.blocks if isinstance(b, TableBlock)]
    assert [t.rows[0][0] for t in tables if t.headers[0] == "representation"] == ["raw features"] * (
        len(CATEGORIES) - 1
    )
    assert all(f"run {run.name}" in t.caption for t in tables)
    categories = json.loads(run.joinpath("probes", "drift.json").read_text())["categories"]
    assert [t.reading for t in tables] == [category_reading(c) for c in categories]  # one per table, from its rows
    assert all(t.reading.startswith(f"{c['perturbation']}: ") for t, c in zip(tables, categories))


def test_the_report_section_says_what_to_run_when_the_probe_is_missing(tiny_run, tmp_path):
    from eva_lab.run import RunDir

    run = private_copy(tiny_run, tmp_path / "run")
    (run / "probes" / "drift.json").unlink(missing_ok=True)
    report = Report(RunDir(run))
    drift_section(report)
    assert [type(b) for b in report.blocks] == [Heading, Missing]
    assert report.missing[0].command == f"eva-lab probe drift --run {run}"


def test_the_stored_frames_are_the_held_out_set_s_states(tiny_run):
    from eva_lab.data.demos import DemoFile
    from eva_lab.run import RunDir

    plan = drift_plan.plan_probe(tiny_run, ("light",), 1, 2, "stage1", "stage2", 0)
    frames, _ = drift_render.stored_frames(plan)
    with DemoFile(RunDir(tiny_run).heldout.demos) as demos:
        for frame in frames:
            demo = demos.read(frame.ref.demo_key, images=False)
            assert frame.seed == demo.seed and np.array_equal(frame.state, demo.states[frame.ref.t])
