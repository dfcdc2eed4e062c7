"""Training seeds as replicates: the seed tokens, seeded training (different, reproducible, resumable), the
pooled comparison across seeds, ``eva-lab replicate`` end to end on the tiny run, and ``eva-lab plan``."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from test_resume import _assert_same_checkpoint, _config, _kill_at, _train
from test_train import dynamics_episodes, make_run

from eva_lab.eval.results import FORMAT
from eva_lab.eval.seeds import compare_seeds
from eva_lab.run import RunDir
from eva_lab.stats.power import required_starts
from eva_lab.stats.resampling import hierarchical_bootstrap, hierarchical_p, variance_decomposition
from eva_lab.train.replicate import found_replicates, replicates
from eva_lab.train.variants import parse_variant
from probes.common import write_result
from probes.plan import HEADLINE, plan_comparison
from tests.fixtures_tiny_run import STAGE_STEPS, private_copy


# -- names and refusals ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("stage", "text", "name", "upstream"),
    [
        (3, "seed-2", "stage3-seed-2", "stage2"),
        (3, "stage2-seed-1+seed-1", "stage3-seed-1+stage2-seed-1", "stage2-seed-1"),
        (3, "seed-1+no-future", "stage3-no-future+seed-1", "stage2"),
        (2, "seed-3", "stage2-seed-3", "stage1"),
        (2, "seed-1+wm-frozen", "stage2-wm-frozen+seed-1", "stage1"),
    ],
)
def test_seed_tokens_give_canonical_checkpoint_names_and_upstreams(stage, text, name, upstream):
    variant = parse_variant(stage, text)
    assert variant.checkpoint_name == name
    assert variant.upstream_checkpoint == upstream
    assert parse_variant(stage, variant.name) == variant  # the canonical spelling parses back to itself
    assert variant.replicate.seed is None and variant.replicate.stage2_seed is None


@pytest.mark.parametrize(
    ("stage", "text", "names"),
    [
        (3, "seed-0", "seed-0"),
        (3, "stage2-seed-0", "stage2-seed-0"),
        (1, "seed-1", "seed-1"),
        (2, "stage2-seed-1", "stage2-seed-1"),
        (3, "seed-1+seed-2", "seed"),
        (3, "wm-onpolicy+stage2-seed-1", "wm-onpolicy"),
        (3, "future-true+stage2-seed-2", "stage2-seed-2"),
    ],
)
def test_seed_tokens_that_name_no_replicate_are_refused_with_the_token(stage, text, names):
    with pytest.raises(ValueError, match=names):
        parse_variant(stage, text)


def test_training_seeds_differ_per_replicate_and_keep_the_recipe_seed_without_one():
    seeds = {parse_variant(3, t).training_seed(7) for t in ("seed-1", "seed-2", "seed-1+stage2-seed-1")}
    assert len(seeds) == 3 and 7 not in seeds
    assert parse_variant(3, "stage2-seed-1").training_seed(7) == 7 == parse_variant(3, "").training_seed(7)
    assert parse_variant(3, "seed-1").training_seed(7) == parse_variant(3, "seed-1").training_seed(7)


def test_replicates_name_stage3_seeds_on_the_run_stage2_and_stage2_seeds_with_their_own_stage3():
    stage3 = replicates(3, 3, ("", "no-future"))
    assert [r.checkpoints for r in stage3] == [
        ["stage2", "stage3", "stage3-no-future"],
        ["stage2", "stage3-seed-1", "stage3-no-future+seed-1"],
        ["stage2", "stage3-seed-2", "stage3-no-future+seed-2"],
    ]
    stage2 = replicates(2, 2)
    assert [r.checkpoints for r in stage2] == [["stage2", "stage3"], ["stage2-seed-1", "stage3-seed-1+stage2-seed-1"]]
    for bad, match in (((3, 0), "seeds"), ((1, 2), "stage"), ((3, 2, ("seed-1",)), "must not name a seed")):
        with pytest.raises(ValueError, match=match):
            replicates(*bad)


# -- seeded training ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def seeded_runs(tmp_path_factory):
    """Two synthetic runs with stages 1 and 2, and the episodes (12 steps a stage, a saved state every 4)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        config = _config()
        episodes = dynamics_episodes(config)
        runs = [make_run(tmp_path_factory.mktemp("seeded") / name, config) for name in ("a", "b")]
        for run in runs:
            for stage in (1, 2):
                _train(run, stage, episodes)
    finally:
        torch.set_num_threads(before)
    return runs, episodes


def _sidecar(run: RunDir, name: str) -> dict:
    return json.loads(run.checkpoint(name).with_suffix(".json").read_text())


def _refiner(run: RunDir, name: str) -> dict[str, torch.Tensor]:
    return {k: v for k, v in load_file(str(run.checkpoint(name))).items() if k.startswith("refiner.")}


def test_two_seeds_train_different_weights_and_one_seed_twice_the_same_bits(seeded_runs):
    (a, b), episodes = seeded_runs
    for name in ("seed-1", "seed-2"):
        _train(a, 3, episodes, name)
    _train(a, 3, episodes)
    _train(b, 3, episodes, "seed-1")
    _assert_same_checkpoint(a, b, "stage3-seed-1")  # the same seed in another run: bit for bit
    one, two, zero = (_refiner(a, n) for n in ("stage3-seed-1", "stage3-seed-2", "stage3"))
    assert one.keys() == two.keys() == zero.keys() and one
    assert any(not torch.equal(one[k], two[k]) for k in one) and any(not torch.equal(one[k], zero[k]) for k in one)
    meta, stage2_id = _sidecar(a, "stage3-seed-2")["metadata"], _sidecar(a, "stage2")["checkpoint_id"]
    assert meta["replicate"] == 2 and meta["seed"] == parse_variant(3, "seed-2").training_seed(a.config().train.seed)
    assert meta["inputs"]["stage2"] == stage2_id  # the save of the Stage 2 it trained on


def test_a_stage2_seed_trains_its_own_stage3_on_itself(seeded_runs):
    (a, _), episodes = seeded_runs
    _train(a, 2, episodes, "seed-1")
    _train(a, 3, episodes, "seed-1+stage2-seed-1")
    stage2 = load_file(str(a.checkpoint("stage2-seed-1")))
    stage3 = load_file(str(a.checkpoint("stage3-seed-1+stage2-seed-1")))
    assert all(torch.equal(stage2[k], stage3[k]) for k in stage2)  # W and pi frozen from stage2-seed-1
    original = load_file(str(a.checkpoint("stage2")))
    assert any(not torch.equal(stage2[k], original[k]) for k in stage2 if k.startswith("policy."))
    inputs = _sidecar(a, "stage3-seed-1+stage2-seed-1")["metadata"]["inputs"]
    assert "stage2" not in inputs and inputs["stage2-seed-1"] == _sidecar(a, "stage2-seed-1")["checkpoint_id"]


def test_a_killed_seed_training_resumes_to_the_uninterrupted_weights(seeded_runs, monkeypatch):
    (a, b), episodes = seeded_runs
    _train(a, 3, episodes, "seed-3")
    _kill_at(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        _train(b, 3, episodes, "seed-3")
    assert b.resume_state("stage3-seed-3").is_file()
    _train(b, 3, episodes, "seed-3")
    _assert_same_checkpoint(a, b, "stage3-seed-3")


def test_found_replicates_are_the_finished_current_ones_and_drop_one_trained_on_a_replaced_save(seeded_runs):
    (a, _), episodes = seeded_runs
    seeds = [(r.stage2_seed, r.stage3_seed) for r in found_replicates(a.root)]
    assert seeds == [(0, 0), (0, 1), (0, 2), (0, 3), (1, 1)]
    assert [r.stage2_seed for r in found_replicates(a.root, ("", "no-future"))] == []  # no no-future trained
    _train(a, 2, episodes, "seed-1", restart=True)  # a new save of stage2-seed-1: its Stage 3 is stale
    assert [(r.stage2_seed, r.stage3_seed) for r in found_replicates(a.root)] == seeds[:-1]


# -- the pooled comparison --------------------------------------------------------------------------
def _result(path: Path, outcomes: list[int], checkpoint: str) -> Path:
    settings = {"format": FORMAT, "checkpoint": checkpoint, "mode": "refined", "steps": 1, "execute": 8, "rounds": 1}
    episodes = [{"task": "reach-v3", "seed": 1_000_000 + i, "success": bool(o)} for i, o in enumerate(outcomes)]
    path.write_text(json.dumps({"settings": settings, "episodes": episodes}))
    return path


def test_compare_seeds_pools_the_per_seed_differences_hierarchically(tmp_path):
    rng = np.random.default_rng(0)
    pairs, diffs = [], []
    for seed, rate in enumerate((0.2, 0.5, 0.8)):
        a, b = rng.random(40) < 0.3, rng.random(40) < rate
        pairs.append((_result(tmp_path / f"a{seed}.json", a, "x"), _result(tmp_path / f"b{seed}.json", b, "y")))
        diffs.append(b.astype(int) - a.astype(int))
    result = compare_seeds(pairs, n_boot=2_000)
    assert result.starts == 40 and len(result.seeds) == 3
    assert result.pooled == hierarchical_bootstrap(diffs, n_boot=2_000)
    assert result.variance == variance_decomposition(diffs)
    for row, d in zip(result.seeds, diffs, strict=True):
        assert row.overall.difference == pytest.approx(d.mean())
    narrow = compare_seeds(pairs[:1], n_boot=2_000)  # one seed: no seed term, no decomposition
    assert narrow.variance is None and narrow.pooled.clusters == 1
    single = [(_result(tmp_path / f"{i}a.json", [i], "x"), _result(tmp_path / f"{i}b.json", [1], "y")) for i in (0, 1)]
    one_start = compare_seeds(single, n_boot=200)  # one start per seed: no episode term, no decomposition
    assert one_start.variance is None and one_start.pooled.clusters == 2 and one_start.pooled.point == 0.5


def test_compare_seeds_pools_each_task_over_its_own_starts(tmp_path):
    def result(path: Path, outcomes: dict[str, list[int]], checkpoint: str) -> Path:
        episodes = [
            {"task": task, "seed": 1_000_000 + i, "success": bool(o)}
            for task, values in outcomes.items()
            for i, o in enumerate(values)
        ]
        settings = {"format": FORMAT, "checkpoint": checkpoint, "mode": "refined", "steps": 1, "execute": 8}
        path.write_text(json.dumps({"settings": {**settings, "rounds": 1}, "episodes": episodes}))
        return path

    a = {"door": [1, 1, 1, 1, 1, 1], "reach": [0, 1, 0, 1, 0, 0]}
    lower = {"door": [0, 0, 0, 1, 0, 0], "reach": [0, 1, 0, 1, 0, 0]}  # worse on door, the same on reach
    pairs = [(result(tmp_path / f"a{k}.json", a, "x"), result(tmp_path / f"b{k}.json", lower, "y")) for k in (0, 1)]
    pooled = compare_seeds(pairs, n_boot=2_000)
    door, reach = pooled.per_task["door"], pooled.per_task["reach"]
    assert door[0].point == pytest.approx(-5 / 6) and door[0].n == 12 and door[1] < 0.05
    assert reach[0].point == 0.0 and reach[1] == 1.0
    assert pooled.pooled.point == pytest.approx(-5 / 12) and pooled.p == hierarchical_p(
        [np.array([-1, -1, -1, 0, -1, -1, 0, 0, 0, 0, 0, 0])] * 2, n_boot=2_000
    )
    stored = pooled.to_dict()
    assert stored["per_task"]["door"]["pooled"]["mean"] == door[0].point and stored["p"] == pooled.p


def test_compare_seeds_refuses_seeds_on_other_starts(tmp_path):
    pairs = [(_result(tmp_path / "a0.json", [1, 0, 1], "x"), _result(tmp_path / "b0.json", [1, 1, 1], "y"))]
    pairs.append((_result(tmp_path / "a1.json", [1, 0], "x"), _result(tmp_path / "b1.json", [1, 1], "y")))
    with pytest.raises(ValueError, match="same tasks and seeded starts"):
        compare_seeds(pairs)


# -- eva-lab replicate end to end on the tiny run -----------------------------------------------------
SCALE = dict(episodes_per_task=2, execute=8, max_steps=8, workers=1)


@pytest.fixture(scope="module")
def replicated(tiny_run, tmp_path_factory):
    """A private copy of the tiny run with one Stage 3 seed and one Stage 2 seed replicated (one torch thread);
    its ``stage3-no-future`` was trained before, for fewer steps than ``stage3`` (as a shortened study would)."""
    from eva_lab.train.pipeline import train_checkpoint
    from probes.replicate import ReplicateSettings, run_replicates

    run = private_copy(tiny_run, tmp_path_factory.mktemp("replicate") / "run")
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        train_checkpoint(run, 3, "no-future", steps=STAGE_STEPS - 1, batch_size=8, bf16=False)
        first = run_replicates(run, ReplicateSettings(stage=3, seeds=2, **SCALE), progress=False)
        second = run_replicates(run, ReplicateSettings(stage=2, seeds=2, **SCALE), progress=False)
    finally:
        torch.set_num_threads(before)
    return run, first, second


def test_replicate_trains_the_seeds_and_pools_every_replicate_on_disk(replicated):
    run, first, second = replicated
    assert first.trained == ["stage3-seed-1", "stage3-no-future+seed-1"]
    steps = {n: _sidecar(RunDir(run), n)["metadata"]["steps"] for n in second.trained + first.trained}
    assert steps["stage3-no-future+seed-1"] == steps["stage3-no-future+seed-1+stage2-seed-1"] == STAGE_STEPS - 1
    assert steps["stage3-seed-1"] == steps["stage2-seed-1"] == STAGE_STEPS  # each seed repeats its seed 0's recipe
    assert second.trained == ["stage2-seed-1", "stage3-seed-1+stage2-seed-1", "stage3-no-future+seed-1+stage2-seed-1"]
    assert [(r["stage2_seed"], r["stage3_seed"]) for r in second.replicates] == [(0, 0), (0, 1), (1, 1)]
    data = json.loads((run / "probes" / "replicate.json").read_text())
    headline, no_future = (
        data["comparisons"]["Stage 3 vs Stage 2 (no refiner)"],
        data["comparisons"]["w/o imagined future vs Stage 3"],
    )
    files = [r["files"] for r in data["replicates"]]
    assert [row["a"]["file"] for row in headline["seeds"]] == [f["Stage 2 (no refiner)"] for f in files]
    assert [row["b"]["file"] for row in no_future["seeds"]] == [f["w/o imagined future"] for f in files]
    assert files[0]["Stage 2 (no refiner)"] == files[1]["Stage 2 (no refiner)"]  # Stage 3 seeds share Stage 2
    assert headline["starts"] == SCALE["episodes_per_task"] and headline["family"] == 6
    per_seed = [row["overall"]["difference"] for row in headline["seeds"]]
    assert headline["pooled"]["mean"] == pytest.approx(np.mean(per_seed))
    assert headline["variance"] is not None and headline["pooled"]["clusters"] == 3
    for row in headline["seeds"]:  # every seed on the same starts
        assert [e["seed"] for e in json.loads(Path(row["b"]["file"]).read_text())["episodes"]] == [1_000_000, 1_000_001]


def test_a_second_replicate_call_trains_and_evaluates_nothing_and_the_report_has_the_section(replicated, monkeypatch):
    import eva_lab.train.pipeline as pipeline
    from probes.replicate import ReplicateSettings, run_replicates
    from reports.build import write_report

    run, _, second = replicated
    stamps = {p: p.stat().st_mtime_ns for p in [*(run / "eval").glob("*.json"), *(run / "checkpoints").glob("*")]}
    monkeypatch.setattr(pipeline, "train_stage", lambda *a, **k: pytest.fail("a finished replicate was retrained"))
    again = run_replicates(run, ReplicateSettings(stage=2, seeds=2, **SCALE), progress=False)
    assert again.trained == [] and again.comparisons == second.comparisons
    assert stamps == {p: p.stat().st_mtime_ns for p in stamps}
    report = write_report(run).markdown.read_text()
    section = report[report.index("## Across training seeds") :]
    assert (
        "pooled over 3 seeds" in section
        and "of the spread of the per-start differences is the training seed" in section
    )
    findings = section[section.index("### Which findings of one seed hold across seeds") :]
    rows = [line for line in findings.splitlines() if line.startswith("| Stage 3 vs ") or line.startswith("| w/o ")]
    assert len(rows) == len(second.comparisons) * 2  # overall and the tiny run's one task, per comparison
    assert "Reading: " in findings and "readings are distinguishable on neither" in findings
    assert found_replicates(run, ("", "no-future"))[2].stage3["no-future"] == "stage3-no-future+seed-1+stage2-seed-1"


# -- eva-lab plan ---------------------------------------------------------------------------------
def _replicated_record(root: Path, discordant: list[int], n: int, seed_variance: float | None) -> Path:
    run = RunDir(root)
    run.ensure_config("tiny")
    seeds = [
        {
            "label": f"seed {i}",
            "overall": {"only_a": 0, "only_b": d, "n": n},
            "per_task": {"reach-v3": {}, "push-v3": {}},
        }
        for i, d in enumerate(discordant)
    ]
    variance = (
        None if seed_variance is None else {"seed_variance": seed_variance, "episode_variance": 0.1, "seed_share": 0.1}
    )
    write_result(run, "replicate", {"comparisons": {HEADLINE: {"seeds": seeds, "variance": variance}}})
    return root


def test_plan_with_seed_variance_needs_required_starts_of_what_the_seed_term_leaves(tmp_path):
    run = _replicated_record(tmp_path / "run", [12, 8], 80, 0.0015)
    result = plan_comparison(run, mde=0.1, max_seeds=4)
    assert result.discordance == pytest.approx(20 / 160) and result.seed_variance == 0.0015
    z2 = (1.959963984540054 + 0.8416212335729143) ** 2
    assert [o.seeds for o in result.options] == [2, 3, 4]  # z^2 s^2 / 1 > mde^2: one seed never suffices
    for option in result.options:
        total = required_starts(math.sqrt(0.1**2 - z2 * 0.0015 / option.seeds), 20 / 160)
        assert option.per_task == math.ceil(math.ceil(total / option.seeds) / 2)
        assert option.starts_per_seed == 2 * option.per_task


def test_plan_without_seed_variance_is_one_seed_of_required_starts_and_says_it_is_unknown(tmp_path):
    run = _replicated_record(tmp_path / "run", [10], 100, None)
    result = plan_comparison(run, mde=0.05)
    assert [o.seeds for o in result.options] == [1]
    assert result.options[0].per_task == math.ceil(required_starts(0.05, 0.1) / 2)
    assert result.seed_variance is None and "eva-lab replicate" in result.seed_source
    with pytest.raises(ValueError, match="mde 0.2"):
        plan_comparison(run, mde=0.2)


# -- the report's reading -------------------------------------------------------------------------
def _comparison(differences: list[float], low: float, high: float, p_holm: float = 0.5) -> dict:
    seeds = [{"overall": {"difference": d, "low": d - 0.1, "high": d + 0.1}, "p_holm": p_holm} for d in differences]
    pooled = {"mean": float(np.mean(differences)), "low": low, "high": high}
    return {"pooled": pooled, "seeds": seeds, "family": 2 * len(seeds), "variance": {"seed_share": 0.25}}


def test_the_reading_calls_a_pooled_difference_only_when_its_hierarchical_interval_excludes_zero():
    from reports.replicate import replicate_reading

    held = replicate_reading("Stage 3 vs Stage 2", _comparison([0.2, 0.15, -0.05], 0.01, 0.3, p_holm=0.01))
    assert held.startswith("Stage 3 vs Stage 2: +10.0 points, distinguishable across 3 training seeds")
    assert "per seed B is higher in 2, lower in 1, equal in 0; 2 alone distinguishable (Holm-adjusted over 6" in held
    assert "25% of the spread of the per-start differences is the training seed, 75% the episodes" in held
    covered = replicate_reading("x", _comparison([0.2, -0.2], -0.1, 0.1))
    assert "not distinguishable across 2 training seeds" in covered and "0 alone distinguishable" in covered
    one = replicate_reading("x", {**_comparison([0.1], -0.2, 0.4), "variance": None})
    assert "needs two or more seeds" in one


def test_the_comparisons_pair_each_replicate_rows_and_holm_adjust_over_every_per_seed_comparison(tmp_path):
    from eva_lab.stats.multiplicity import holm
    from probes.replicate import replicate_comparisons

    rng = np.random.default_rng(1)
    labels = ("Stage 2 (no refiner)", "Stage 3", "w/o imagined future")
    files = [
        {
            label: str(_result(tmp_path / f"{seed}-{i}.json", rng.random(30) < 0.3 + 0.2 * i, label))
            for i, label in enumerate(labels)
        }
        for seed in range(3)
    ]
    out = replicate_comparisons(files, replicates(3, 3, ("", "no-future")), ("no-future",), n_boot=500)
    assert list(out) == ["Stage 3 vs Stage 2 (no refiner)", "w/o imagined future vs Stage 3"]
    headline, no_future = out.values()
    assert [row["a"]["file"] for row in headline["seeds"]] == [f["Stage 2 (no refiner)"] for f in files]
    assert [row["b"]["file"] for row in no_future["seeds"]] == [f["w/o imagined future"] for f in files]
    rows = headline["seeds"] + no_future["seeds"]
    assert [row["p_holm"] for row in rows] == holm([row["overall"]["mcnemar_p"] for row in rows])
    assert headline["family"] == no_future["family"] == 6
    assert [row["label"] for row in headline["seeds"]] == [r.label for r in replicates(3, 3)]


@pytest.mark.parametrize(
    "bad, named",
    [({"workers": 0}, "workers"), ({"episodes_per_task": -1}, "episodes_per_task"), ({"n_boot": 0}, "n_boot"),
     ({"device": "tpu"}, "device")],
)  # fmt: skip
def test_replicate_settings_refuse_a_bad_scale_naming_it(bad, named):
    from probes.replicate import ReplicateSettings

    with pytest.raises(ValueError, match=named):
        ReplicateSettings(**bad)
