"""The gradient-attribution and sanity-check probes on the tiny trained run, and their report sections."""

from __future__ import annotations

import json

import numpy as np
import pytest

from probes.sanity import MAPS
from reports.build import build, to_markdown
from tests.fixtures_tiny_run import private_copy

FRAMES = 4


@pytest.fixture(scope="module")
def measured(tiny_run, tmp_path_factory):
    from probes.gradients import run_probe as gradients
    from probes.sanity import run_probe as sanity

    run = private_copy(tiny_run, tmp_path_factory.mktemp("causal") / "run")
    empty = to_markdown(build(run))
    _, gradients_path = gradients(run, max_frames=FRAMES, steps=8)
    _, sanity_path = sanity(run, max_frames=FRAMES, steps=4)
    return run, empty, json.loads(gradients_path.read_text()), json.loads(sanity_path.read_text())


def test_gradient_shares_are_fractions_of_one_and_integrated_gradients_complete(measured):
    _, _, gradients, _ = measured
    assert gradients["frames"]["frames"] == FRAMES and "held-out" in gradients["frames"]["source"]
    assert gradients["groups"] == ["current", "future", "proposal"]
    for method, shares in gradients["shares"].items():
        assert sum(shares[g]["mean"] for g in gradients["groups"]) == pytest.approx(1.0), method
        assert all(s["n"] == FRAMES for s in shares.values())
    assert gradients["completeness"]["max_relative_error"] < 0.05


def test_every_map_has_a_cascade_down_to_the_inputs_and_a_verdict(measured):
    _, _, _, sanity = measured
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
    run, empty, _, sanity = measured
    assert "eva-lab probe gradients --run" in empty and "eva-lab probe sanity --run" in empty
    markdown = to_markdown(build(run))
    for heading in ("Gradient attributions", "Cascading parameter randomisation", "Maps that do not change"):
        assert heading in markdown
    flagged_part = markdown.split("Maps that do not change")[1]
    for name in sanity["flagged"]:
        assert MAPS[name] in flagged_part
    assert ("No map stayed" in flagged_part) == (not sanity["flagged"])
