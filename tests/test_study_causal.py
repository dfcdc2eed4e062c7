"""The study's causal probes as units: their settings switch, their estimates, when a stored result counts as done."""

from __future__ import annotations

from dataclasses import replace

import pytest

from eva_lab.run import RunDir
from probes.study_causal import (
    CAUSAL,
    CAUSAL_SETTINGS,
    DECISIONS_PER_LOOP_STEP,
    FIXED_S,
    SAMPLES_PER_WORK,
    _recorded,
    causal_estimate,
    causal_status,
    causal_units,
    work,
)
from probes.study_plan import StudySettings
from probes.study_scale import Costs

COSTS = Costs({2: 0.1, 3: 0.1}, {"proposal": 1.0, "refined": 1.0}, 0.2, {})


def _sidecar(samples_per_s: float) -> dict:
    return {"metadata": {"samples_per_s": samples_per_s}}


def test_the_four_causal_probes_are_units_with_the_study_settings_in_order():
    units = causal_units()
    assert [unit.id for unit in units] == [f"causal {probe}" for probe in CAUSAL]
    assert all(unit.kind == "causal" and not unit.after and not unit.table for unit in units)
    assert [unit.settings for unit in units] == [CAUSAL_SETTINGS[probe] for probe in CAUSAL]
    units[0].settings["max_frames"] = 1  # a unit's settings are its own copy
    assert CAUSAL_SETTINGS["patching"]["max_frames"] != 1


def test_the_causal_switch_is_recorded_only_when_the_probes_are_left_out():
    assert "causal" not in StudySettings().to_dict()  # the default study records what it always did
    assert StudySettings(causal=False).to_dict()["causal"] is False
    with pytest.raises(ValueError, match="causal must be True or False.*'no'"):
        StudySettings(causal="no")


def test_the_estimate_is_the_work_at_the_models_seconds_per_sample_plus_the_closed_loop_steps():
    for unit in causal_units():
        fast, slow = (causal_estimate(unit, COSTS, _sidecar(rate)) for rate in (100.0, 10.0))
        per_sample = SAMPLES_PER_WORK[unit.probe] * work(unit.probe, unit.settings)
        assert slow - fast == pytest.approx(per_sample * (1 / 10 - 1 / 100))  # a larger model: a longer probe
        doubled = replace(unit, settings={**unit.settings, "max_frames": 2 * unit.settings["max_frames"]})
        assert causal_estimate(doubled, COSTS, _sidecar(10.0)) > slow
        loop = 4 * unit.settings.get("starts", 0) * unit.settings.get("max_steps", 0) * DECISIONS_PER_LOOP_STEP * 0.2
        assert fast == pytest.approx(FIXED_S[unit.probe] + per_sample / 100 + loop)
    steering = next(unit for unit in causal_units() if unit.probe == "steering")
    no_loop = replace(steering, settings={**steering.settings, "starts": 0})
    assert causal_estimate(steering, COSTS, _sidecar(10.0)) - causal_estimate(no_loop, COSTS, _sidecar(10.0)) == (
        pytest.approx(4 * 2 * 60 * DECISIONS_PER_LOOP_STEP * 0.2)
    )


def test_a_stored_result_counts_only_when_it_records_the_planned_settings():
    planned = CAUSAL_SETTINGS["steering"]
    recorded = {"checkpoint": "stage3", "max_frames": 16, "seed": 0, "closed_loop": {"starts": 2, "max_steps": 60}}
    assert _recorded(planned, recorded)  # max_train_frames is not recorded: not compared
    assert not _recorded(planned, {**recorded, "closed_loop": {"starts": 1, "max_steps": 60}})
    assert not _recorded(planned, {**recorded, "max_frames": 8})
    assert _recorded(CAUSAL_SETTINGS["patching"], {**CAUSAL_SETTINGS["patching"], "n_boot": 10_000})


def test_a_run_without_the_probes_results_plans_every_causal_unit(tmp_path):
    run = RunDir(tmp_path / "run")
    assert not any(causal_status(run, unit).done for unit in causal_units())
