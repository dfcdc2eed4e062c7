"""Training resumes by default: a killed and rerun training ends bit for bit where an uninterrupted one ends (fp32).

Each stage is trained twice on the same tiny synthetic run: once straight through, and once
killed (``KeyboardInterrupt`` from the training step, as Ctrl-C would) after a training state
was saved, then rerun with exactly the same call. Model weights, optimizer moments, schedule
step and the sampler and flow-noise generators all have to come back for the final
checkpoints to match. The ``eva-lab train`` command is killed and rerun the same way. A
damaged saved state, or one saved under other settings, is refused with the reason;
``restart=True`` starts over.
"""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file, save_file
from test_train import dynamics_episodes, encode_two_mode_run, make_run, read_log, tiny_config

import eva_lab.train.loop as loop
import eva_lab.train.pipeline as pipeline
from eva_lab.cli import main
from eva_lab.train.distributed import DistContext
from eva_lab.train.variants import parse_variant

KILL_AT = 7  # the step whose update is interrupted; the last training state is from step 4


def _config(**changes):
    settings = dict(
        bf16=False,
        batch_size=8,
        warmup_steps=3,
        stage1_steps=12,
        stage2_steps=12,
        stage3_steps=12,
        checkpoint_every=4,
        log_every=2,
    )
    return tiny_config(**(settings | changes))


def _train(run, stage, episodes, variant="", restart=False):
    recipe = run.config().train
    return pipeline.train_stage(run, parse_variant(stage, variant), recipe, episodes, DistContext(), restart=restart)


def _kill_at(monkeypatch, step: int = KILL_AT) -> None:
    """Make the training step that would reach ``step`` raise ``KeyboardInterrupt`` (once)."""
    real = loop._Trainer.update

    def update(self, metrics):
        if self.step + 1 == step:
            monkeypatch.setattr(loop._Trainer, "update", real)
            raise KeyboardInterrupt
        real(self, metrics)

    monkeypatch.setattr(loop._Trainer, "update", update)


def _assert_same_checkpoint(a, b, name: str) -> None:
    expected, got = load_file(str(a.checkpoint(name))), load_file(str(b.checkpoint(name)))
    assert expected.keys() == got.keys() and expected
    for key in expected:
        assert torch.equal(expected[key], got[key]), key


@pytest.mark.parametrize("stage", [1, 2, 3])
def test_a_killed_training_rerun_by_the_same_call_ends_bitwise_like_an_uninterrupted_one(tmp_path, monkeypatch, stage):
    config = _config()
    episodes = dynamics_episodes(config, count=3, length=12)
    straight, killed = make_run(tmp_path / "straight", config), make_run(tmp_path / "killed", config)
    for earlier in range(1, stage):  # identical predecessors in both runs
        _train(straight, earlier, episodes)
        _train(killed, earlier, episodes)
    _train(straight, stage, episodes)

    _kill_at(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        _train(killed, stage, episodes)
    name = parse_variant(stage, "").checkpoint_name
    state = killed.resume_state(name)
    assert state.exists() and load_file(str(state))  # the step-4 training state
    assert [r["step"] for r in read_log(killed, name)] == [2, 4, 6]

    summary = _train(killed, stage, episodes)  # the same call again: resumes from step 4
    assert summary.step == 12 and not state.exists()
    _assert_same_checkpoint(straight, killed, name)
    # Steps logged after the saved state and before the kill are replaced, not duplicated.
    assert [r["step"] for r in read_log(killed, name)] == [2, 4, 6, 8, 10, 12]
    assert [r["loss"] for r in read_log(killed, name)] == [r["loss"] for r in read_log(straight, name)]


def test_the_train_command_killed_and_rerun_resumes_and_matches_an_uninterrupted_run(tmp_path, monkeypatch, capsys):
    config = _config()
    straight, killed = make_run(tmp_path / "straight", config), make_run(tmp_path / "killed", config)
    for run in (straight, killed):
        encode_two_mode_run(run, config, monkeypatch)
    for stage in (1, 2):
        flags = ["--stage", str(stage), "--device", "cpu"]  # bitwise equality is promised per machine and device
        assert main(["train", "--run", str(straight.root), *flags]) == 0
        argv = ["train", "--run", str(killed.root), *flags]
        _kill_at(monkeypatch)
        assert main(argv) == 130
        assert "interrupted; run the same command again to resume" in capsys.readouterr().err
        assert main(argv) == 0
        assert f"stage{stage}: resuming from step 4" in capsys.readouterr().out
        _assert_same_checkpoint(straight, killed, f"stage{stage}")
        assert not killed.resume_state(f"stage{stage}").exists()


def test_a_state_save_cut_short_counts_as_no_state_and_the_rerun_still_matches(tmp_path, monkeypatch):
    config = _config(stage1_steps=8)
    episodes = dynamics_episodes(config, count=3, length=12)
    straight, killed = make_run(tmp_path / "straight", config), make_run(tmp_path / "killed", config)
    _train(straight, 1, episodes)
    _kill_at(monkeypatch, 6)
    with pytest.raises(KeyboardInterrupt):
        _train(killed, 1, episodes)
    state = killed.resume_state("stage1")
    state.with_suffix(".json").unlink()  # as if killed between the first save's two renames
    assert _train(killed, 1, episodes).step == 8  # from step 0
    _assert_same_checkpoint(straight, killed, "stage1")


def _killed_run(tmp_path, monkeypatch, config):
    episodes = dynamics_episodes(config, count=3, length=12)
    run = make_run(tmp_path / "run", config)
    _kill_at(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        _train(run, 1, episodes)
    return run, episodes, run.resume_state("stage1")


def test_restart_discards_the_saved_state_and_starts_from_step_0(tmp_path, monkeypatch):
    run, episodes, state = _killed_run(tmp_path, monkeypatch, _config())
    _kill_at(monkeypatch, 3)
    with pytest.raises(KeyboardInterrupt):
        _train(run, 1, episodes, restart=True)  # removes the stale state before the first step
    assert not state.exists() and [r["step"] for r in read_log(run, "stage1")] == [2]
    assert _train(run, 1, episodes).step == 12


def test_a_damaged_saved_state_is_refused_with_the_reason_and_restart_recovers(tmp_path, monkeypatch):
    run, episodes, state = _killed_run(tmp_path, monkeypatch, _config())
    tensors = load_file(str(state))
    header = json.loads(state.read_bytes()[8 : 8 + int.from_bytes(state.read_bytes()[:8], "little")])
    noisy = {k: torch.randn_like(v) if v.is_floating_point() else v for k, v in tensors.items()}
    save_file(noisy, str(state), metadata=header["__metadata__"])  # same ids, other (finite) numbers
    with pytest.raises(ValueError, match=r"stage1\.resume\.safetensors: tensors do not match the hash.*--restart"):
        _train(run, 1, episodes)
    state.write_bytes(state.read_bytes()[:100])
    with pytest.raises(ValueError, match=r"not a readable safetensors file.*start this stage over with --restart"):
        _train(run, 1, episodes)
    assert _train(run, 1, episodes, restart=True).step == 12


def test_a_state_saved_under_other_settings_is_refused_naming_them(tmp_path, monkeypatch):
    run, episodes, _ = _killed_run(tmp_path, monkeypatch, _config())
    other = _config(batch_size=4).train
    with pytest.raises(ValueError, match="batch_size=8 but this run has batch_size=4"):
        pipeline.train_stage(run, parse_variant(1, ""), other, episodes, DistContext())
    changed = _config(lr=5e-4).train
    with pytest.raises(ValueError, match=r"other settings \(config\.train\.lr: saved 0\.0001, now 0\.0005\)"):
        pipeline.train_stage(run, parse_variant(1, ""), changed, episodes, DistContext())
    assert _train(run, 1, episodes).step == 12
