"""The heatmap and ablation probes on a trained tiny run, and the pieces they are built from."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from eva_lab.cli import main
from probes.heatmap import OBJECT, ROBOT, SCENE, body_classes, pick_frames, shares
from probes.patch_norm import patch_activation
from tests.fixtures_tiny_run import private_copy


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


def test_heatmap_figure_draws_the_one_patch_norm_overlay():
    import probes.heatmap as heatmap
    from probes import patch_norm

    for copy in ("normalised", "upsample", "_overlay"):
        assert not hasattr(heatmap, copy), f"probes.heatmap keeps its own {copy}"
    g = np.random.default_rng(0)
    image = g.integers(0, 256, size=(16, 16, 3), dtype=np.uint8)
    scores = g.random((4, 4))
    classes = np.full((16, 16), SCENE, dtype=np.int8)
    panel = heatmap.Panel("demo_0", 3, "agentview", image, classes, {"raw": scores}, {"raw": 0.5}, 0.25)
    figure = heatmap.draw_figure([panel], ["raw"], {"raw": "raw features"}, "title")
    drawn = np.asarray(figure.axes[2].images[0].get_array())
    assert np.array_equal(drawn, patch_norm.overlay(image, scores))


def test_save_figure_writes_atomically_and_leaves_nothing_behind_on_failure(tmp_path):
    from matplotlib.figure import Figure

    from probes.common import save_figure

    figure = Figure(figsize=(1, 1))
    figure.subplots().plot([0, 1], [1, 0])
    path = save_figure(figure, tmp_path / "probes" / "x.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in path.parent.iterdir()] == ["x.png"]

    class Broken:
        def savefig(self, target, **kwargs):
            Path(target).write_bytes(b"half a png")
            raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        save_figure(Broken(), path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"  # the old figure survives
    assert [p.name for p in path.parent.iterdir()] == ["x.png"]


@pytest.mark.parametrize(
    ("arguments", "field"),
    [
        ({"frames": 0}, "frames"),
        ({"frames": 100_000}, "frames"),  # more than the run's evaluation frames: refused, not quietly capped
        ({"figure_frames": True}, "figure_frames"),
        ({"stage1": ""}, "stage1"),
        ({"stage2": "../stage2"}, "stage2"),
    ],
)
def test_heatmap_probe_names_the_bad_argument_and_its_value(tiny_run, arguments, field):
    from probes.heatmap import run_probe

    value = next(iter(arguments.values()))
    with pytest.raises(ValueError, match=rf"^{field} must be .*, got {value!r}$"):
        run_probe(tiny_run, **arguments)


def test_heatmap_library_returns_its_result_and_prints_nothing(tiny_run, tmp_path, capsys):
    from eva_lab.run import RunDir
    from probes.heatmap import HeatmapResult, run_probe

    run = private_copy(tiny_run, tmp_path / "run")
    shutil.rmtree(RunDir(run).probes, ignore_errors=True)
    result, path = run_probe(run, frames=2, figure_frames=1, stage2="missing")
    assert capsys.readouterr() == ("", "")
    assert isinstance(result, HeatmapResult) and path == RunDir(run).probe_result("heatmap")
    assert [r.representation for r in result.representations] == ["raw", "stage1"]
    assert result.missing_checkpoints == ["missing"] and len(result.measured) == 2
    assert json.loads(path.read_text())["measured"] == [vars(frame) for frame in result.measured]
    assert sorted(p.name for p in path.parent.iterdir()) == ["heatmap.json", "heatmap.png"]


def test_heatmap_probe_measures_mass_on_robot_and_objects_of_re_rendered_frames(tiny_run, capsys):
    assert main(["probe", "heatmap", "--run", str(tiny_run), "--frames", "4", "--figure-frames", "1"]) == 0
    printed = capsys.readouterr().out
    assert "activation mass on robot + objects (8 images)" in printed and "probe heatmap: wrote" in printed
    result = json.loads((tiny_run / "probes" / "heatmap.json").read_text())
    assert result["frames"]["source"].startswith("held-out demonstrations (heldout/")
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


# -- the frames every probe measures: the held-out set, or a plainly labelled fallback -------------
def _training_and_heldout(run: Path):
    from eva_lab.data.demos import DemoFile
    from eva_lab.run import RunDir

    rundir = RunDir(run)
    with DemoFile(rundir.demos) as training, DemoFile(rundir.heldout.demos) as heldout:
        return list(training), list(heldout)


def test_the_probes_measure_the_held_out_set_that_no_model_trained_on(tiny_run):
    from eva_lab.envs import EVAL_SEED_OFFSET, HELDOUT_SEED_OFFSET
    from eva_lab.run import RunDir
    from probes.common import evaluation_demos, evaluation_episodes

    run = RunDir(tiny_run)
    training, heldout = _training_and_heldout(tiny_run)
    assert evaluation_demos(run) == evaluation_demos(tiny_run) == run.heldout.demos
    episodes, source = evaluation_episodes(run, run.config())
    assert source == f"held-out demonstrations (heldout/, seeds {HELDOUT_SEED_OFFSET}+; no model trained on them)"
    assert [e.key for e in episodes] == [d.key for d in heldout] and len(heldout) >= 1
    for episode, demo in zip(episodes, heldout):
        assert torch.equal(episode.actions, torch.from_numpy(demo.actions))
        assert HELDOUT_SEED_OFFSET <= demo.seed < EVAL_SEED_OFFSET
    assert {d.seed for d in heldout}.isdisjoint(d.seed for d in training)


def test_without_a_held_out_set_the_probes_say_the_models_trained_on_their_frames(tiny_run, tmp_path):
    from eva_lab.run import RunDir
    from probes.common import evaluation_demos, evaluation_episodes

    run = RunDir(private_copy(tiny_run, tmp_path / "run"))
    shutil.rmtree(run.heldout.root)
    assert evaluation_demos(run) == run.demos
    episodes, source = evaluation_episodes(run, run.config())
    training, _ = _training_and_heldout(tiny_run)
    assert [e.key for e in episodes] == [d.key for d in training]  # fewer than ten: all of them
    assert "the world model, policy, refiner and decoder trained on these frames" in source
    assert f"`eva-lab collect --run {run.root} --held-out ...` then `eva-lab encode --run {run.root}`" in source


def test_a_held_out_set_that_is_not_encoded_or_not_from_held_out_seeds_is_refused(tiny_run, tmp_path):
    from eva_lab.run import RunDir
    from probes.common import evaluation_episodes

    run = RunDir(private_copy(tiny_run, tmp_path / "run"))
    shutil.rmtree(run.heldout.features)
    with pytest.raises(
        ValueError, match=rf"held-out demonstrations .* no features .*; run `eva-lab encode --run {run.root}`"
    ):
        evaluation_episodes(run, run.config())
    shutil.copyfile(run.demos, run.heldout.demos)  # training episodes posing as held-out ones
    with pytest.raises(ValueError, match=r"started from seed 0, outside the held-out range \[500000, 1000000\)"):
        evaluation_episodes(run, run.config())


def test_the_heatmap_reads_its_images_and_states_from_the_held_out_file(tiny_run):
    from eva_lab.data.demos import DemoFile
    from eva_lab.run import RunDir
    from probes import heatmap

    plan = heatmap.plan_probe(tiny_run, frames=2, figure_frames=2, stage1="stage1", stage2="stage2")
    with torch.no_grad():
        measured = heatmap.measure(plan)
    assert len(measured.panels) == 2 * len(plan.config.vision.views)
    with DemoFile(RunDir(tiny_run).heldout.demos) as demos:
        for panel in measured.panels:
            assert np.array_equal(panel.image, demos.read_images(panel.demo_key, panel.view, panel.t))
    assert max(measured.render_diffs) < 1.0  # each frame re-rendered from its own stored state


def test_the_decoder_trains_on_the_training_demonstrations_only(tiny_run):
    from decoders.train import load_frames
    from eva_lab.run import RunDir

    run = RunDir(tiny_run)
    train, held = load_frames(run, run.config())
    training, _ = _training_and_heldout(tiny_run)
    assert len(train) + len(held) == sum(d.length for d in training)


def test_a_fallback_to_training_frames_is_named_as_such_where_frames_are_shown():
    from probes.common import evaluation_keys, frames_word, heldout_source

    assert frames_word(heldout_source()) == "held-out"
    for keys in (["a", "b"], [f"demo{i}" for i in range(12)]):
        assert frames_word(evaluation_keys(keys)[1]) == "training (no held-out set)"
