"""The gradient-attribution and sanity-check probes on the tiny trained run, and their report sections."""

from __future__ import annotations

import json

import numpy as np
import pytest

from probes.sanity import MAPS
from reports.build import build
from reports.render import to_markdown
from tests.fixtures_tiny_run import private_copy

FRAMES = 4


@pytest.fixture(scope="module")
def measured(tiny_run, tmp_path_factory):
    from probes.gradients import run_probe as gradients
    from probes.patching import run_probe as patching
    from probes.sanity import run_probe as sanity
    from probes.steering import run_probe as steering

    run = private_copy(tiny_run, tmp_path_factory.mktemp("causal") / "run")
    empty = to_markdown(build(run))
    _, gradients_path = gradients(run, max_frames=FRAMES, steps=8)
    _, sanity_path = sanity(run, max_frames=FRAMES, steps=4)
    _, patching_path = patching(run, max_frames=FRAMES)
    _, steering_path = steering(run, max_frames=FRAMES, max_train_frames=64, starts=1, max_steps=8)
    results = (gradients_path, sanity_path, patching_path, steering_path)
    return run, empty, *(json.loads(path.read_text()) for path in results)


def test_gradient_shares_are_fractions_of_one_and_integrated_gradients_complete(measured):
    _, _, gradients, _, _, _ = measured
    assert gradients["frames"]["frames"] == FRAMES and "held-out" in gradients["frames"]["source"]
    assert gradients["groups"] == ["current", "future", "proposal"]
    for method, shares in gradients["shares"].items():
        assert sum(shares[g]["mean"] for g in gradients["groups"]) == pytest.approx(1.0), method
        assert all(s["n"] == FRAMES for s in shares.values())
    assert gradients["completeness"]["max_relative_error"] < 0.05


def test_every_map_has_a_cascade_down_to_the_inputs_and_a_verdict(measured):
    _, _, _, sanity, _, _ = measured
    assert set(sanity["checks"]) == {"patch_norm", "attention", "integrated_gradients", "saliency"}
    for name, check in sanity["checks"].items():
        modules = [s["module"] for s in check["stages"]]
        assert modules[-1].endswith(("proj_vision", "proj_proposal")), name
        assert check["verdict"] in ("fails", "passes", "undecided")
        assert all(-1.0 - 1e-9 <= s["correlation"]["mean"] <= 1.0 + 1e-9 for s in check["stages"])
    assert sorted(sanity["flagged"]) == sorted(n for n, c in sanity["checks"].items() if c["verdict"] == "fails")
    # Re-drawing the refiner's output head changes neither what its last block attends to nor anything before it.
    assert sanity["checks"]["attention"]["stages"][0]["correlation"]["mean"] == pytest.approx(1.0)
    assert np.isfinite(sanity["encoder_control"]["mean"])


def test_the_report_lists_missing_results_then_their_tables(measured):
    run, empty, _, sanity, _, _ = measured
    for probe in ("gradients", "sanity", "patching", "steering"):
        assert f"eva-lab probe {probe} --run" in empty
    markdown = to_markdown(build(run))
    headings = ("Activation patching", "Steering c_t", "Gradient attributions", "Cascading parameter randomisation")
    assert (run / "probes" / "patching.png").is_file() and "patching.png" in markdown
    for heading in (*headings, "Maps that do not change"):
        assert heading in markdown
    flagged_part = markdown.split("Maps that do not change")[1]
    for name in sanity["flagged"]:
        assert MAPS[name] in flagged_part
    assert ("No map stayed" in flagged_part) == (not sanity["flagged"])


def test_patching_the_last_block_restores_its_output_for_every_pair(measured):
    _, _, _, _, patching, _ = measured
    start, future = patching["pairs"]["start"], patching["pairs"]["future"]
    last = max(int(n.split(".")[2]) for n in start if n.startswith("refiner."))
    assert start[f"refiner.blocks.{last}.out.proposal"]["refined"]["mean"] == pytest.approx(1.0)
    assert future[f"refiner.blocks.{last}.out.proposal"]["refined"]["mean"] == pytest.approx(1.0)
    assert all(n.startswith("refiner.") for n in future)
    futures = [n for n in start if n.startswith("world_model.") and n.endswith(".future")]
    imagination = max(futures, key=lambda n: int(n.split(".")[2]))
    assert start[imagination]["imagined"]["mean"] == pytest.approx(1.0)


def test_steering_has_every_axis_of_every_fitted_probe_with_its_control(measured):
    *_, steering = measured
    assert steering["quantities"] and steering["train_frames"] == 64
    for part in steering["quantities"].values():
        assert set(part["axes"]) == {"x", "y", "z"} and part["offset_norm_per_cm"] > 0
        for slopes in part["axes"].values():
            assert set(slopes) == {"proposal", "refined", "random_proposal", "random_refined"}
            assert slopes["refined"]["n"] == FRAMES * (len(steering["settings"]["doses_cm"]) - 1)
    closed = steering["quantities"]["goal"]["closed_loop"]
    assert set(closed) == {"x", "y"} and all(s["n"] == 1 and np.isfinite(s["mean"]) for s in closed.values())
