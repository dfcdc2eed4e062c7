"""The heatmap and ablation probes on a trained tiny run, and the pieces they are built from."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from eva_lab.cli import main
from probes.heatmap import OBJECT, ROBOT, SCENE, body_classes, patch_activation, pick_frames, shares


def test_patch_activation_is_the_l2_norm_in_view_major_row_major_order():
    tokens = torch.zeros(2 * 2 * 2, 3)
    tokens[1] = torch.tensor([3.0, 4.0, 0.0])  # view 0, row 0, column 1
    tokens[6, 2] = -2.0  # view 1, row 1, column 0
    scores = patch_activation(tokens, views=2, grid=2)
    assert scores[0, 0, 1] == 5.0 and scores[1, 1, 0] == 2.0 and scores.sum() == 7.0
    with pytest.raises(ValueError, match="tokens must have shape"):
        patch_activation(tokens[:7], views=2, grid=2)


def test_shares_compare_activation_mass_with_the_area_a_uniform_map_would_get():
    classes = np.full((8, 8), SCENE, dtype=np.int8)
    classes[:4, :4] = ROBOT  # the top-left patch of a 2x2 grid
    classes[4:, 4:6] = OBJECT  # half of the bottom-right patch
    uniform = shares(np.ones((2, 2)), classes)
    assert uniform["robot_mass"] == pytest.approx(uniform["robot_area"]) == pytest.approx(0.25)
    assert uniform["objects_mass"] == pytest.approx(0.125) and uniform["interaction_area"] == pytest.approx(0.375)
    focused = shares(np.array([[9.0, 1.0], [0.0, 0.0]]), classes)
    assert focused["robot_mass"] == pytest.approx(0.9) and focused["objects_mass"] == 0.0
    assert focused["robot_top10_precision"] == 1.0  # the single most active patch is all robot


def test_pick_frames_spreads_over_all_episodes():
    assert pick_frames([3, 5], 3) == [(0, 0), (1, 1), (1, 4)]  # positions 0, 4, 7 of the 8 frames
    assert len(pick_frames([2], 10)) == 2


def test_segmentation_classes_tell_robot_objects_and_scene_apart():
    from eva_lab.envs import make_env

    with make_env("reach-v3", resolution=32) as env:
        model = env.model
        classes = {model.body(b).name: int(c) for b, c in enumerate(body_classes(model))}
    assert classes["hand"] == classes["rightpad"] == classes["right_l3"] == ROBOT
    assert classes["obj"] == OBJECT
    assert classes["tablelink"] == classes["world"] == classes["RetainingWall"] == SCENE


def test_heatmap_probe_measures_mass_on_robot_and_objects_of_re_rendered_frames(tiny_run):
    assert main(["probe", "heatmap", "--run", str(tiny_run), "--frames", "4", "--figure-frames", "1"]) == 0
    result = json.loads((tiny_run / "probes" / "heatmap.json").read_text())
    assert [r["representation"] for r in result["representations"]] == ["raw", "stage1", "stage2"]
    assert result["frames"]["frames"] == 4 and result["settings"]["images"] == 8
    assert result["render_check"]["mean_abs_pixel_diff_max"] < 1.0  # masks come from the very frames shown
    areas = {r["overall"]["interaction_area"] for r in result["representations"]}
    assert len(areas) == 1 and 0 < areas.pop() < 1  # one segmentation, whatever the representation
    for rep in result["representations"]:
        overall = rep["overall"]
        assert overall["robot_area"] > 0 and overall["objects_area"] > 0
        assert 0 <= overall["interaction_mass"] <= 1
        assert overall["interaction_mass"] == pytest.approx(overall["robot_mass"] + overall["objects_mass"])
        assert set(rep["per_view"]) == {"agentview", "eye_in_hand"}
    assert (tiny_run / "probes" / "heatmap.png").stat().st_size > 10_000


def test_load_eva_can_imagine_with_the_stage1_world_model(tiny_run):
    from eva_lab.train.load import load_eva

    eva, _ = load_eva(tiny_run, "stage3")
    swapped, _ = load_eva(tiny_run, "stage3", imagine_with="stage1")
    stage1, _ = load_eva(tiny_run, "stage1")
    for mine, theirs in zip(swapped.imaginer.state_dict().values(), stage1.world_model.state_dict().values()):
        assert torch.equal(mine, theirs)
    for mine, theirs in zip(swapped.world_model.state_dict().values(), eva.world_model.state_dict().values()):
        assert torch.equal(mine, theirs)  # c_t still comes from the co-trained world model
    config = eva.config
    g = torch.Generator().manual_seed(0)
    features = torch.randn(2, config.vision.num_tokens, config.vision.feature_dim, generator=g)
    text, mask = torch.randn(2, 3, config.text.dim, generator=g), torch.ones(2, 3, dtype=torch.bool)
    noise = torch.randn(2, config.action.horizon, config.action.dim, generator=g)
    a, b = eva.act(features, text, mask, noise=noise), swapped.act(features, text, mask, noise=noise)
    assert torch.equal(a.proposal, b.proposal)
    assert not torch.allclose(a.proposal_future, b.proposal_future)
