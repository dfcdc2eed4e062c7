"""The fidelity section's readings: computed from the table's own numbers.

The reading functions are pure (data -> str), so these tests build ``fidelity.json``'s data by
hand and check that the numbers in each line follow the data and that a verdict follows its
interval ("not distinguishable" exactly when it contains 0). The rendering of a real result is
tested in ``tests/test_fidelity.py`` (it needs the probe's output).
"""

from __future__ import annotations

import copy

import pytest

from eva_lab.stats.formatting import significant_text
from reports.fidelity import change_reading, fidelity_reading, horizon_reading


def paired(mean: float, low: float, high: float, n: int = 40) -> dict:
    """A paired mean difference as ``eva_lab.stats.resampling.paired_mean_difference`` stores it."""
    return {"mean": mean, "low": low, "high": high, "n": n, "n_boot": 1000, "confidence": 0.95}


def condition(name: str, ssim: float, l1: float | None) -> dict:
    return {"condition": name, "label": name, "ssim": ssim, "latent_l1": l1, "latent_cosine": None}


def horizon_row(n: int, gt: float, copy_l1: float, low: float, high: float) -> dict:
    return {
        "n": n,
        "frames": 40,
        "latent_l1": {"gt_action": gt, "copy_current": copy_l1, "mean_future": 3.0},
        "latent_cosine": {"gt_action": 0.9, "copy_current": 0.8, "mean_future": 0.85},
        "gt_minus_copy": {"latent_l1": paired(gt - copy_l1, low, high), "latent_cosine": paired(0.1, 0.05, 0.15)},
    }


@pytest.fixture
def data() -> dict:
    return {
        "horizon": 16,
        "conditions": [
            condition("ceiling", 0.81, None),
            condition("copy_current", 0.69, 3.01),
            condition("mean_future", 0.66, 2.80),
            condition("gt_action", 0.72, 2.36),
            condition("stage2_proposal", 0.71, 2.40),
            condition("stage3_refined", 0.715, 2.395),
        ],
        "gt_action_vs_references": {
            "copy_current": {"latent_l1": paired(-0.65, -0.70, -0.60), "ssim": paired(0.03, -0.01, 0.07)},
            "mean_future": {"latent_l1": paired(-0.44, -0.50, -0.38), "ssim": paired(0.06, 0.04, 0.08)},
        },
        "stage2_to_stage3": {
            "ssim": paired(0.005, 0.001, 0.009),
            "latent_l1": paired(-0.007, -0.02, 0.006),
            "latent_cosine": paired(-0.002, -0.003, -0.001),
        },
        "by_horizon": {
            "rows": [
                horizon_row(1, 1.40, 1.30, 0.05, 0.15),
                horizon_row(4, 2.00, 2.01, -0.04, 0.02),
                horizon_row(8, 2.20, 2.60, -0.45, -0.35),
                horizon_row(16, 2.36, 3.01, -0.70, -0.60),
            ]
        },
    }


def test_significant_text_keeps_three_significant_digits_of_the_largest_value():
    assert significant_text(paired(-0.65, -0.7, -0.6)) == "-0.650 [-0.700, -0.600]"
    assert significant_text(paired(3.48, 3.4, 3.58)) == "+3.48 [+3.40, +3.58]"
    assert significant_text(paired(0.000156, 0.000117, 0.000195)) == "+0.000156 [+0.000117, +0.000195]"


def test_the_main_reading_compares_gt_action_with_both_references_by_their_intervals(data):
    line = fidelity_reading(data)
    assert line.startswith("GT-action imagination of o_t+16: latent L1 2.36 against copy-current 3.01")
    assert "(-0.650 [-0.700, -0.600], imagination closer)" in line
    assert "mean future 2.8 (-0.440 [-0.500, -0.380], imagination closer)" in line
    assert (
        "decoded SSIM 0.72 against copy-current 0.69 (+0.0300 [-0.0100, +0.0700], not distinguishable at n = 40)"
        in line
    )
    assert line.endswith("decoder ceiling 0.81.")
    worse = copy.deepcopy(data)
    worse["conditions"][3]["latent_l1"] = 3.50
    worse["gt_action_vs_references"]["copy_current"]["latent_l1"] = paired(0.49, 0.40, 0.58)
    changed = fidelity_reading(worse)
    assert "latent L1 3.5 against copy-current 3.01 (+0.490 [+0.400, +0.580], imagination farther)" in changed


def test_the_change_reading_names_the_closer_stage_only_where_the_interval_excludes_zero(data):
    line = change_reading(data)
    assert "SSIM +0.00500 [+0.00100, +0.00900] (Stage 3 closer to o_t+H)" in line
    assert "latent L1 -0.0070 [-0.0200, +0.0060] (not distinguishable at n = 40)" in line
    assert "latent cosine -0.00200 [-0.00300, -0.00100] (Stage 2 closer to o_t+H)" in line
    data["stage2_to_stage3"]["latent_l1"] = paired(-0.015, -0.02, -0.01)
    assert "latent L1 -0.0150 [-0.0200, -0.0100] (Stage 3 closer to o_t+H)" in change_reading(data)


def test_the_horizon_reading_says_at_which_n_imagination_beats_copying(data):
    line = horizon_reading(data)
    assert "n = 1: 1.4 against 1.3 (+0.100 [+0.050, +0.150])" in line
    assert "n = 16: 2.36 against 3.01 (-0.650 [-0.700, -0.600])" in line
    assert "imagination beats copying at n = 8, 16; copying is closer at n = 1; not distinguishable at n = 4" in line
    assert line.endswith("(40 frames at every n).")
    for row in data["by_horizon"]["rows"]:
        row["gt_minus_copy"]["latent_l1"] = paired(0.2, 0.1, 0.3, n=12)
    line = horizon_reading(data)
    assert "copying is closer at n = 1, 4, 8, 16 (12 frames at every n)." in line
    assert "beats" not in line and "not distinguishable" not in line
