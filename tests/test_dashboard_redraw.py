"""The dashboard sends only what changed, renders nothing for display alone that changes a decision, and names a
decoder below its target."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
import torch
import viser

from dashboards.bench import random_run
from dashboards.redraw import Sent, same


class Recorded:
    """A stand-in handle that keeps every value assigned to it."""

    def __init__(self) -> None:
        object.__setattr__(self, "assigned", [])

    def __setattr__(self, name, value) -> None:
        self.assigned.append((name, value))


def test_a_handle_is_sent_a_value_only_when_it_differs_from_the_last_one_sent():
    sent, handle, image = Sent(), Recorded(), np.zeros((4, 4, 3), np.uint8)
    assert sent.set(handle, "image", image)
    assert not sent.set(handle, "image", image.copy())  # equal content, another array
    image[0, 0, 0] = 1  # the caller changes its buffer in place after sending it: that is a change
    assert sent.set(handle, "image", image)
    assert sent.set(handle, "image", image.astype(np.float32))  # same numbers, another dtype
    data = (np.arange(3.0), np.ones(3))
    assert sent.set(handle, "data", data) and not sent.set(handle, "data", (np.arange(3.0), np.ones(3)))
    assert sent.set(handle, "data", (np.arange(3.0), np.array([1.0, 1.0, 2.0])))
    assert sent.set(handle, "content", "a") and not sent.set(handle, "content", "a")
    other = Recorded()
    assert sent.set(other, "content", "a")  # the last value is per handle
    sent.forget(handle, "content")
    assert sent.set(handle, "content", "a")
    assert [name for name, _ in handle.assigned] == ["image", "image", "image", "data", "data", "content", "content"]
    assert (sent.sent, sent.skipped) == (8, 3)
    assert not same(np.zeros(2), (0.0, 0.0)) and not same((1,), [1]) and same({"a": np.ones(2)}, {"a": np.ones(2)})


def test_a_growing_path_keeps_its_node_shape_until_it_outgrows_a_power_of_two():
    from dashboards.scene import path_segments

    shapes = []
    for length in range(1, 19):
        path = np.arange(3.0 * length).reshape(length, 3)
        segments = path_segments(path)
        drawn = max(length - 1, 1)
        expected = np.stack([path[:-1], path[1:]], axis=1) if length > 1 else np.repeat(path[:, None], 2, axis=1)
        np.testing.assert_array_equal(segments[:drawn], expected)
        assert np.all(segments[drawn:] == path[-1])  # the padding is the last point: nothing drawn
        shapes.append(len(segments))
    assert shapes == [1, 1, 2, 4, 4, 8, 8, 8, 8, 16, 16, 16, 16, 16, 16, 16, 16, 32]


def test_an_unchanged_image_is_not_encoded_again(monkeypatch):
    from viser import _gui_handles

    encoded = []
    real = _gui_handles._encode_image_binary
    monkeypatch.setattr(_gui_handles, "_encode_image_binary", lambda *a, **k: encoded.append(1) or real(*a, **k))
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        handle = server.gui.add_image(np.zeros((8, 8, 3), np.uint8), format="png")
        encoded.clear()
        sent, frame = Sent(), np.full((8, 8, 3), 7, np.uint8)
        for _ in range(3):
            sent.set(handle, "image", frame.copy())
        assert len(encoded) == 1 and np.array_equal(handle.image, frame)
        sent.set(handle, "image", frame + 1)
        assert len(encoded) == 2 and np.array_equal(handle.image, frame + 1)
    finally:
        server.stop()


def test_a_redraw_with_nothing_changed_sends_nothing_and_a_decision_sends_its_frame(tmp_path):
    from dashboards.app import enlarge, start

    app = start(random_run(tmp_path / "tiny", "tiny"), task="reach-v3", seed=5, port=0, max_steps=40)
    try:
        app.advance()
        sent, skipped = app.sent.sent, app.sent.skipped
        app.worker.submit(app.render).result()
        assert app.sent.sent == sent and app.sent.skipped > skipped  # every image, plot, text and path skipped
        nodes = dict(app.scene.nodes)
        app.advance()
        assert app.sent.sent > sent and app.error is None
        view = app.config.vision.views[0]
        np.testing.assert_array_equal(app.cameras.views[view].image, enlarge(app.session.frame.images[view]))
        assert app.scene.nodes["/paths/proposal"] is nodes["/paths/proposal"]  # a chunk's path moved in place
        np.testing.assert_allclose(
            app.scene.nodes["/paths/proposal"].points[0, 0], app.session.live.decisions[-1].ee_start, atol=1e-6
        )
    finally:
        app.close()


def record_values(record) -> list:
    """Everything a decision record holds that the agent decided or measured (not its timings)."""
    tensors = [record.features, record.observed, *record.imagined.values()]
    return [
        record.step,
        record.executed,
        record.executed_steps,
        {name: chunk.tobytes() for name, chunk in record.chunks.items()},
        [t.numpy().tobytes() for t in tensors],
        (record.refinement_size, record.consequence_error, record.persistence_error, record.oracle_error),
    ]


def test_the_display_only_views_leave_every_decision_bitwise_as_it_was(tmp_path):
    """The heatmap, the clean view and repeated redraws shown or not: the same decisions, bit for bit."""
    from dashboards.app import start
    from dashboards.session import session_on
    from eva_lab.agent import EvaAgent
    from eva_lab.loop import DecisionSettings

    run = random_run(tmp_path / "tiny", "tiny")
    settings = DecisionSettings(execute=4)
    app = start(run, task="reach-v3", seed=5, port=0, max_steps=40, settings=settings, perturbation="noise:2")
    plain = session_on(
        EvaAgent.from_run(run), run, "reach-v3", 5, settings, max_steps=40, perturbation="noise:2", query_oracle=False
    )
    try:
        app.cameras.overlay.value = "c_t"
        app.worker.submit(lambda: None).result()
        shown = []
        for _ in range(3):
            shown.append(app.advance())
            app.imagination.gain.value = float(len(shown))  # another redraw of the same decision
            app.worker.submit(lambda: None).result()
        view = app.config.vision.views[0]
        assert app.cameras.views[view].image.shape[1] > app.session.frame.images[view].shape[1] * 2  # clean view shown
        assert app.error is None
        for ours in shown:
            assert record_values(ours) == record_values(plain.step())
        live = app.session
        expected = live.agent.current_tokens(live.agent.encode_observation(live.frame.observation).features)
        assert torch.equal(live.frame_tokens(live.frame, "c_t"), expected)  # the heatmap read the decision's input
    finally:
        app.close()
        plain.close()


def save_cached_decoder(root, run, ssim: float):
    """A cached decoder for ``run``'s key written directly (no training), with held-out SSIM ``ssim``."""
    from decoders import DecoderKey, FeatureDecoder
    from decoders.cache import CacheEntry
    from decoders.model import ARCHITECTURE
    from eva_lab.model.checkpoint import save_checkpoint
    from eva_lab.run import RunDir

    config = RunDir(run).config()
    key = DecoderKey.of(config)
    metadata = {"architecture": ARCHITECTURE, "width": 8, "depth": 1, "steps": 1, "key": key.to_dict()}
    metadata["held_out"] = {"l1": 0.5, "ssim": ssim, "ssim_per_view": dict.fromkeys(key.views, ssim), "frames": 2}
    metadata.update(seconds=2.0, render_seconds=40.0)
    save_checkpoint(CacheEntry(root, key).decoder, FeatureDecoder(config, width=8, depth=1), config, metadata)


@pytest.mark.parametrize("ssim", [0.2, 0.95])
def test_a_decoder_below_its_target_is_named_once_with_the_command_that_trains_it_on(tmp_path, ssim):
    from dashboards.app import start
    from dashboards.cli import start_lines
    from decoders.cache import TARGET_SSIM, run_shortfall

    run, cache = random_run(tmp_path / "tiny", "tiny"), tmp_path / "cache"
    save_cached_decoder(cache, run, ssim)
    app = start(run, task="reach-v3", port=0, max_steps=20, decoder_cache=cache)
    try:
        assert app.decoder is not None
        below = ssim < TARGET_SSIM
        assert app.decoder_note == run_shortfall(run, cache) and (app.decoder_note is not None) == below
        app.advance()
        status = app.controls.status.content
        assert status.count("eva-lab decoder train") == (1 if below else 0)
        lines = start_lines(app, run)
        assert lines[0].startswith("eva-lab dashboard: http://") and len(lines) == (2 if below else 1)
        if below:
            assert f"SSIM {ssim:.3f}" in lines[1] and "eva-lab decoder train" in lines[1]
    finally:
        app.close()
