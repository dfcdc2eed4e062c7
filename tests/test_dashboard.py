"""The dashboard's pieces without a browser: scene conversion, session stepping, replay, binding."""

from __future__ import annotations

import functools
import inspect
import json
import os
import re
import socket
import threading
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pytest
import torch
import viser

from dashboards.bench import random_run
from dashboards.cli import dashboard, remote_binding_error
from dashboards.episodes import ee_path
from dashboards.ports import ensure_bindable
from dashboards.scene import MujocoScene, drawable_geoms
from dashboards.session import Session
from eva_lab.cli import main
from eva_lab.data.demos import Demo, DemoWriter
from eva_lab.envs import Observation, make_env
from eva_lab.envs.metaworld_env import expert
from eva_lab.loop import DecisionSettings
from probes import patch_norm

ALL_TYPES_XML = """
<mujoco>
  <asset>
    <mesh name="tetra" vertex="0 0 0  1 0 0  0 1 0  0 0 1"/>
  </asset>
  <worldbody>
    <geom name="plane" type="plane" size="1 1 0.1"/>
    <body name="moving" pos="0 0 1">
      <freejoint/>
      <geom name="sphere" type="sphere" size="0.1"/>
      <geom name="capsule" type="capsule" size="0.05 0.2" pos="0.3 0 0"/>
      <geom name="ellipsoid" type="ellipsoid" size="0.1 0.2 0.3" pos="0 0.3 0"/>
      <geom name="cylinder" type="cylinder" size="0.05 0.1" pos="0 0 0.3"/>
      <geom name="box" type="box" size="0.1 0.1 0.1" pos="0.3 0.3 0"/>
      <geom name="mesh" type="mesh" mesh="tetra" pos="-0.3 0 0"/>
      <geom name="collision_only" type="box" size="0.1 0.1 0.1" group="3"/>
      <geom name="transparent" type="sphere" size="0.1" rgba="1 0 0 0"/>
    </body>
  </worldbody>
</mujoco>
"""

HANDLE_TYPES = {
    "plane": viser.BoxHandle,
    "sphere": viser.IcosphereHandle,
    "capsule": viser.MeshHandle,
    "ellipsoid": viser.IcosphereHandle,
    "cylinder": viser.CylinderHandle,
    "box": viser.BoxHandle,
    "mesh": viser.MeshHandle,
}


@pytest.fixture(scope="module")
def server():
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield server
    server.stop()


@pytest.fixture(scope="module")
def agent(tmp_path_factory):
    from eva_lab.agent import EvaAgent

    return EvaAgent.from_run(random_run(tmp_path_factory.mktemp("run") / "tiny", "tiny"))


def session_for(agent, task="reach-v3", max_steps=20, **settings) -> Session:
    return Session(
        agent,
        task,
        seed=3,
        settings=DecisionSettings(**settings),
        env_factory=functools.partial(make_env, max_steps=max_steps),
    )


# -- scene --------------------------------------------------------------------------------
def test_every_geom_type_becomes_one_viser_node(server):
    model = mujoco.MjModel.from_xml_string(ALL_TYPES_XML)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    scene = MujocoScene.build(server.scene, model, data, root="/types")
    names = {model.geom(g).name: handle for g, handle in scene.geoms.items()}
    assert set(names) == set(HANDLE_TYPES)
    for name, handle in names.items():
        assert isinstance(handle, HANDLE_TYPES[name]), name
    scene.remove()


@pytest.mark.parametrize("task", ["reach-v3", "window-open-v3", "peg-unplug-side-v3"])
def test_metaworld_scene_draws_every_drawable_geom(server, task):
    with make_env(task, resolution=32) as env:
        env.reset(0)
        model = env.model
        drawable = drawable_geoms(model)
        scene = MujocoScene.build(server.scene, model, env.data, root=f"/{task}")
        assert len(scene.geoms) == len(drawable) > 0
        assert set(scene.frames) == {int(model.geom_bodyid[g]) for g in drawable}
        shown = {mujoco.mjtGeom(int(model.geom_type[g])).name for g in drawable}
        assert {"mjGEOM_PLANE", "mjGEOM_BOX", "mjGEOM_MESH", "mjGEOM_CYLINDER"} <= shown
        assert "mjGEOM_CAPSULE" in shown or task != "window-open-v3"
        assert "mjGEOM_SPHERE" in shown or task != "peg-unplug-side-v3"

        for _ in range(3):
            env.step(np.array([1.0, 0.0, 1.0, 1.0]))
        assert scene.update(env.data) > 0
        for body, frame in scene.frames.items():
            np.testing.assert_allclose(frame.position, env.data.xpos[body], atol=1e-6)
        assert scene.update(env.data) == 0  # nothing moved since
        scene.remove()


# -- pure helpers ---------------------------------------------------------------------------
def test_ee_path_integrates_clipped_scaled_deltas():
    start = np.array([0.0, 0.6, 0.2])
    actions = np.array([[1.0, 0.0, 0.0, 1.0], [3.0, -1.0, 0.5, 0.0]])
    path = ee_path(start, actions, scale=0.01)
    np.testing.assert_allclose(path, [[0.0, 0.6, 0.2], [0.01, 0.6, 0.2], [0.02, 0.59, 0.205]])


def test_the_dashboard_overlay_is_the_patch_norm_probes_map(agent):
    session = session_for(agent, execute=4)
    try:
        session.step()
        frame = session.frame
        vision = agent.config.vision
        features = agent.encode([frame.observation])[0]
        for kind, tokens in (("features", features), ("c_t", agent.current_tokens(features))):
            scores = patch_norm.patch_activation(tokens, len(vision.views), vision.grid_size)
            np.testing.assert_array_equal(session.patch_scores(frame, kind), scores)
            overlaid = session.heatmap(frame, kind)
            assert set(overlaid) == set(vision.views)
            for i, view in enumerate(vision.views):
                expected = np.round(patch_norm.overlay(frame.images[view], scores[i]) * 255.0).astype(np.uint8)
                np.testing.assert_array_equal(overlaid[view], expected)
        assert not np.array_equal(session.heatmap(frame, "features")[vision.views[0]], frame.images[vision.views[0]])
    finally:
        session.close()


# -- session -------------------------------------------------------------------------------
def test_session_executes_k_actions_per_decision(agent):
    session = session_for(agent, max_steps=20, execute=8)
    try:
        first = session.step()
        assert session.settings.refine is True  # the refiner always runs, so its chunk can be shown
        assert (first.index, first.step, first.executed_steps) == (0, 0, 8)
        assert len(session.live.frames) == 9 and session.decisions_made == 1
        assert set(first.chunks) == {"proposal", "refined"} and first.executed == "refined"
        horizon, dim = agent.config.action.horizon, agent.config.action.dim
        assert first.chunks["proposal"].shape == (horizon, dim)
        assert first.refinement_size > 0 and first.consequence_error >= 0 and first.persistence_error >= 0
        np.testing.assert_allclose(session.live.frames[0].ee_pos, first.ee_start)

        session.update_settings(execute=3, mode="proposal")
        second = session.step()
        assert (second.step, second.executed_steps, second.executed) == (8, 3, "proposal")
        assert set(second.chunks) == {"proposal", "refined"}  # the refined chunk is shown, not executed
        assert len(session.live.frames) == 12

        session.update_settings(execute=8)
        third = session.step()
        assert (third.step, third.executed_steps) == (11, 8)
        fourth = session.step()  # only one step left before max_steps=20
        assert (fourth.step, fourth.executed_steps, session.ended) == (19, 1, True)
        assert session.step() is None and session.decisions_made == 4
        assert [d.index for d in session.live.decisions] == [0, 1, 2, 3]
    finally:
        session.close()


def test_consequence_error_compares_the_executed_prefix_with_the_observed_frame(agent):
    session = session_for(agent, execute=3)
    try:
        record = session.step()
        model = agent.model
        raw = np.asarray(record.chunks["refined"], np.float32)
        padded = agent.normalizer.normalize(raw).copy()
        padded[3:] = agent.normalizer.normalize(np.zeros_like(raw[0]))  # delta actions: a raw zero is stationary
        prefix = torch.from_numpy(padded)[None]
        with torch.no_grad():
            imagined = model.imaginer.imagine(model.imaginer.encode_current(record.features[None]), prefix)[0]
            last = session.live.frames[-1]
            observed = agent.encode([Observation(images=last.images, ee_pos=last.ee_pos, state=last.state)])[0]
        torch.testing.assert_close(record.imagined["refined"], imagined)
        assert record.consequence_error == pytest.approx(float(((imagined - observed) ** 2).mean()), rel=1e-5)
        assert record.persistence_error == pytest.approx(float(((record.features - observed) ** 2).mean()), rel=1e-5)
    finally:
        session.close()


def test_live_decisions_draw_the_evaluations_flow_noise(agent):
    from eva_lab.eval.rollout import decision_noise

    session = session_for(agent, execute=4)
    try:
        session.step()
        second = session.step()
        horizon, dim = agent.config.action.horizon, agent.config.action.dim
        tokens = agent.instruction_tokens(session.live.instruction)[None]
        with torch.no_grad():
            decision = agent.model.act(
                second.features[None],
                tokens,
                torch.ones(tokens.shape[:2], dtype=torch.bool),
                noise=decision_noise("reach-v3", 3, 1, horizon, dim),
            )
        np.testing.assert_allclose(
            second.chunks["proposal"], agent.normalizer.unnormalize(decision.proposal[0].numpy()), rtol=1e-5, atol=1e-6
        )
    finally:
        session.close()


def test_frames_between_decisions_are_rendered_only_when_replayed(agent):
    session = session_for(agent, execute=4)
    try:
        session.step()
        frames = session.live.frames
        assert [f.images is None for f in frames] == [False, True, True, True, False]
        session.start_replay(session.replay_sources()[0])
        frame = session.seek(2)
        with make_env("reach-v3", resolution=agent.config.vision.resolution) as env:
            env.reset(3)
            expected = env.set_state(frame.state).images
        assert all(np.array_equal(frame.images[v], expected[v]) for v in expected)
    finally:
        session.close()


def test_replay_restores_stored_states_without_touching_the_live_episode(agent):
    session = session_for(agent, execute=4)
    try:
        session.step()
        session.step()
        live_state = session.env.get_state()
        episode = session.start_replay(session.replay_sources()[0])
        assert episode is session.live and session.frame.step == 0
        frame = session.seek(5)
        assert session.cursor == 5 and frame is episode.frames[5]
        np.testing.assert_allclose(session.view_env.ee_pos, frame.ee_pos, atol=1e-9)
        assert episode.decision_at(5).step == 4
        assert session.seek(10_000).step == len(episode.frames) - 1  # clamped to the timeline
        np.testing.assert_array_equal(session.env.get_state(), live_state)
        session.step()  # stepping leaves the replay and continues the live episode
        assert session.replay is None and session.live.frames[-1].step == 12
    finally:
        session.close()


def test_demo_replay_draws_the_expert_chunk_next_to_the_agents(agent, tmp_path):
    demos = tmp_path / "demos.h5"
    steps = 14
    with make_env("reach-v3", resolution=agent.config.vision.resolution) as env:
        policy = expert("reach-v3")
        observation = env.reset(7)
        frames, actions = [observation], []
        for _ in range(steps - 1):
            actions.append(policy(env))
            frames.append(env.step(actions[-1]).observation)
        actions.append(policy(env))
    with DemoWriter(demos) as writer:
        writer.add(
            Demo(
                key="",
                actions=np.array(actions, np.float32),
                images={v: np.stack([f.images[v] for f in frames]) for v in frames[0].images},
                ee_pos=np.stack([f.ee_pos for f in frames]),
                states=np.stack([f.state for f in frames]),
                dones=np.arange(steps) == steps - 1,
                task="reach-v3",
                instruction="reach the goal",
                seed=7,
                success=False,
            )
        )
    session = Session(agent, "reach-v3", settings=DecisionSettings(execute=4), demos=demos)
    try:
        assert "demo:demo_0" in session.replay_sources()
        episode = session.start_replay("demo:demo_0")
        assert len(episode.frames) == steps
        session.seek(6)
        np.testing.assert_allclose(session.view_env.ee_pos, episode.frames[6].ee_pos, atol=1e-9)
        np.testing.assert_array_equal(session.frame.images["agentview"], frames[6].images["agentview"])
        record = episode.decision_at(6)
        horizon = agent.config.action.horizon
        assert record.step == 4 and record.executed == "expert" and record.executed_steps == 4
        np.testing.assert_allclose(
            record.chunks["expert"][: min(horizon, steps - 4)], np.array(actions)[4 : 4 + horizon]
        )
        assert {"proposal", "refined", "expert"} <= set(record.imagined) and record.consequence_error is not None
    finally:
        session.close()


# -- perturbation ---------------------------------------------------------------------------
def test_the_perturbation_control_changes_what_the_next_decision_sees_not_the_state(agent):
    from eva_lab.envs.perturb import Perturbation

    session = session_for(agent, execute=4)
    try:
        session.step()
        state, clean = session.env.get_state(), session.loop.current_observation()
        assert session.clean_images() is None  # nothing to compare with while clean
        assert session.set_perturbation("light:2") == Perturbation("light", 2)
        seen = session.loop.current_observation()
        assert np.array_equal(seen.state, state) and np.array_equal(session.env.get_state(), state)
        assert any(not np.array_equal(seen.images[v], clean.images[v]) for v in clean.images)
        for view, image in session.clean_images().items():  # the clean view of the same state
            np.testing.assert_array_equal(image, clean.images[view])
        assert session.live.frames[-1].images is seen.images and session.live.perturbation_at(4) is not None
        record = session.step()  # the next decision is made on the perturbed observation
        torch.testing.assert_close(record.features, agent.encode([seen])[0].cpu())
        assert (record.step, len(session.live.decisions)) == (4, 2)

        first = session.live
        session.set_perturbation("robot:1")  # it changes the start: the episode restarts from its seed
        assert session.live is not first and len(session.live.frames) == 1 and session.live.seed == first.seed
        assert "under robot:1" in session.live.name and first in session.episodes
        session.set_perturbation(None)
        assert session.perturbation is None and session.live.perturbation_at(0) is None
    finally:
        session.close()


def test_a_replayed_perturbed_episode_renders_its_frames_through_the_perturbation(agent):
    session = session_for(agent, execute=4, max_steps=8)
    session.set_perturbation("light:1")
    try:
        session.step()
        live = session.live
        assert live.frames[2].images is None  # not rendered while live
        session.start_replay(live.name)
        frame = session.seek(2)
        with make_env("reach-v3", resolution=agent.config.vision.resolution, perturbation="light:1") as env:
            env.reset(3)
            expected = env.set_state(frame.state).images
        for view in expected:
            np.testing.assert_array_equal(frame.images[view], expected[view])
    finally:
        session.close()


# -- binding --------------------------------------------------------------------------------
def test_dashboard_binds_loopback_unless_remote_is_allowed(tmp_path, capsys):
    assert inspect.signature(dashboard).parameters["host"].default == "127.0.0.1"
    assert inspect.signature(dashboard).parameters["allow_remote"].default is False
    for host in ("127.0.0.1", "localhost", "::1", "127.0.0.2"):
        assert remote_binding_error(host, allow_remote=False) is None
    for host in ("0.0.0.0", "192.168.1.20", "::", "example.org"):
        assert "--allow-remote" in remote_binding_error(host, allow_remote=False)
        assert remote_binding_error(host, allow_remote=True) is None
    assert dashboard(tmp_path, host="0.0.0.0") == 2  # refused before anything is loaded
    assert "--allow-remote" in capsys.readouterr().err


@pytest.fixture()
def held_port():
    """A port this test listens on (127.0.0.1 only), as another program serving on it would."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        sock.listen()
        yield sock.getsockname()[1]


def no_new_threads(before: set[threading.Thread]) -> bool:
    """Whether every thread started since ``before`` has ended (waits a moment for them to wind down)."""
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        if not [t for t in threading.enumerate() if t not in before and t.is_alive()]:
            return True
        time.sleep(0.05)
    return False


def test_ports_outside_the_tcp_range_are_refused_before_anything_starts():
    for port in (-1, 65536, 70000, True, 80.0):
        with pytest.raises(ValueError, match=r"--port must be an integer in 0\.\.65535"):
            ensure_bindable("127.0.0.1", port)
    assert ensure_bindable("127.0.0.1", 0) == 0


def test_a_port_in_use_is_an_error_never_another_port(tmp_path, held_port, capsys):
    with pytest.raises(ValueError, match=f"--port {held_port} is already in use on 127.0.0.1"):
        ensure_bindable("127.0.0.1", held_port)
    before = set(threading.enumerate())
    run = random_run(tmp_path / "tiny", "tiny")
    assert main(["dashboard", "--run", str(run), "--port", str(held_port)]) == 2  # returns: it never waits
    assert f"--port {held_port} is already in use" in capsys.readouterr().err
    assert no_new_threads(before)


def test_a_port_taken_while_loading_stops_everything_that_was_started(tmp_path, held_port, monkeypatch):
    from dashboards import app as app_module

    monkeypatch.setattr(app_module, "ensure_bindable", lambda host, port: port)  # the port is taken after the test
    before = set(threading.enumerate())
    out = tmp_path / "watched.rrd"
    with pytest.raises(ValueError, match=f"--port {held_port} is already in use.*would serve on"):
        app_module.start(random_run(tmp_path / "tiny", "tiny"), task="reach-v3", port=held_port, record=out)
    assert no_new_threads(before)  # viser's server, the worker and the play loop are all stopped
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tiny"]  # and the recording is discarded


def test_bad_dashboard_inputs_are_refused_before_the_agent_loads(tmp_path, monkeypatch):
    from dashboards import app as app_module
    from dashboards import session as session_module

    def work(*args, **kwargs):
        raise AssertionError("the agent was loaded before the inputs were checked")

    monkeypatch.setattr(session_module, "load_agent", work)
    run = random_run(tmp_path / "tiny", "tiny")
    refused = {
        "K=9 exceeds the chunk horizon H=8": {"settings": DecisionSettings(execute=9)},
        "device must be a torch device": {"device": "bogus"},
        "unknown Meta-World task 'bogus'": {"task": "bogus"},
        "seed must be an integer >= 0": {"seed": -3},
        "is a directory": {"record": tmp_path},
        "must name a rerun recording ending in .rrd": {"record": tmp_path / "x.mp4"},
        "0..65535": {"port": 65536},
        "stage1.safetensors": {"checkpoint": "stage1"},
    }
    for message, options in refused.items():
        with pytest.raises(ValueError, match=re.escape(message)):
            app_module.start(run, **{"port": 0, **options})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tiny"]


def test_a_run_without_a_policy_checkpoint_says_what_to_train(tmp_path):
    from dashboards.checks import checkpoint_name

    run = random_run(tmp_path / "tiny", "tiny")
    (run / "checkpoints" / "stage3.safetensors").unlink()
    with pytest.raises(ValueError, match=r"no stage3 or stage2 checkpoint .*eva-lab train --run .* --stage 2"):
        checkpoint_name(run)


# -- the app's controls, without a browser ---------------------------------------------------
def test_dashboard_controls_drive_the_shared_session(tmp_path):
    from dashboards.app import LIVE, enlarge, start

    app = start(random_run(tmp_path / "tiny", "tiny"), task="reach-v3", seed=5, port=0, max_steps=60)

    def idle():
        app.worker.submit(lambda: None).result()

    try:
        session = app.session
        app.controls.k.value = 4  # the slider's callback changes the next decision's K
        idle()
        assert session.settings.execute == 4 and app.advance().executed_steps == 4
        assert app.decision.oracle.value is False and session.decisions_made == 1
        record = session.live.decisions[-1]  # no branch of the simulator while the oracle plot is off
        assert record.true_future is None and record.oracle_error is None
        app.decision.oracle.value = True
        idle()
        record = app.advance()
        assert record.true_future is not None and np.isfinite(record.oracle_error)
        assert record.timings_ms["step"] >= record.timings_ms["execute"] + record.timings_ms["measure"]
        app.decision.oracle.value = False
        idle()
        assert app.advance().oracle_error is None
        app.cameras.overlay.value = "encoder features"  # the camera panel shows the patch-norm probe's overlay
        idle()
        assert app.error is None
        app.cameras.overlay.value = "none"

        app._set_playing(True)
        deadline = time.monotonic() + 120
        while session.decisions_made < 3 and time.monotonic() < deadline:
            time.sleep(0.05)
        app._set_playing(False)
        time.sleep(0.3)  # longer than the play loop's poll: a tick it had begun is now queued
        idle()
        made = session.decisions_made
        assert made >= 3 and app.controls.play_button.label == "Play"
        time.sleep(0.5)
        idle()
        assert session.decisions_made == made  # paused

        app.controls.source.value = session.live.name
        idle()
        assert session.replay is session.live and app.controls.timeline.disabled is False
        app.controls.timeline.value = 6
        idle()
        assert session.cursor == 6 and session.frame.step == 6
        app.controls.source.value = LIVE
        idle()
        assert session.replay is None and app.error is None

        app.controls.perturb_category.value = "noise"  # the perturbation control applies at once
        idle()
        assert str(session.perturbation) == "noise:1" and app.error is None
        app.controls.perturb_level.value = 3
        idle()
        assert str(session.perturbation) == "noise:3" and "noise:3" in app.controls.perturb_note.content
        shown, alone = app.cameras.views[agent_view(session)].image, enlarge(session.frame.images[agent_view(session)])
        assert shown.shape[1] == 2 * alone.shape[1] + 2  # what the agent sees | the same state, clean
        app.controls.perturb_category.value = "none"
        idle()
        assert session.perturbation is None and app.error is None
    finally:
        app.close()


def agent_view(session) -> str:
    return session.agent.config.vision.views[0]


def test_bench_returns_its_measurements_and_main_prints_them(tmp_path, capsys, monkeypatch):
    from dashboards import bench as bench_module

    result = bench_module.bench(preset="tiny", decisions=2, warmup=1, k=4, browser=False)
    assert isinstance(result, bench_module.DashboardBench) and capsys.readouterr().out == ""
    assert result.k == 4 and result.decisions_per_s > 0 and result.browser_clients == 0
    assert {"dashboard_step", "encode", "total", "execute", "measure", "step", "redraw"} <= set(result.median_ms)
    assert 0 < result.median_ms["redraw_cpu"] < result.median_ms["worker_cpu"]  # the worker also decided
    assert result.oracle is False and result.median_ms["step"] < result.median_ms["dashboard_step"]
    monkeypatch.setattr(bench_module, "bench", lambda *args: result)
    assert bench_module.main(preset="tiny") == 0
    assert json.loads(capsys.readouterr().out) == json.loads(json.dumps(result.to_dict()))
    assert result.commit != "" and set(result.median_ms) <= set(bench_module.PHASES)

    before = {**result.to_dict(), "decisions_per_s": 1.25, "commit": "0ld0ld0"}
    (tmp_path / "before.json").write_text(json.dumps(before))
    page_path = tmp_path / "speed.md"
    assert bench_module.main(preset="tiny", baseline=tmp_path / "before.json", write=page_path) == 0
    page = page_path.read_text()
    assert f"| decisions/s | 1.25 | {result.decisions_per_s:.2f} |" in page and "(`0ld0ld0`)" in page
    assert f"| redraw ms: {bench_module.PHASES['redraw']} | {result.median_ms['redraw']:.1f} |" in page
    capsys.readouterr()
    (tmp_path / "broken.json").write_text("{")
    assert bench_module.main(baseline=tmp_path / "broken.json", write=tmp_path / "other.md") == 2
    assert "--baseline" in capsys.readouterr().err and not (tmp_path / "other.md").exists()


# -- the Verify step's future control ----------------------------------------------------
@pytest.fixture(scope="module")
def trained_agent(tiny_run):
    from eva_lab.agent import EvaAgent

    return EvaAgent.from_run(tiny_run)


def no_future_run(root) -> object:
    """A random-initialised tiny run whose Stage 3 checkpoint is the refiner without a future branch ("no-future")."""
    import dataclasses

    from eva_lab.config import preset
    from eva_lab.data.normalize import ActionNormalizer
    from eva_lab.model.checkpoint import save_checkpoint
    from eva_lab.model.eva import Eva
    from eva_lab.run import RunDir

    base = preset("tiny")
    config = dataclasses.replace(base, refiner=dataclasses.replace(base.refiner, use_future=False))
    run = RunDir(root)
    run.ensure_config(config=base)
    dim = config.action.dim
    ActionNormalizer(mean=np.zeros(dim), std=np.full(dim, 0.5)).save(run.normalization)
    metadata = {"stage": 3, "variant": "no-future", "step": 0, "steps": 0}
    save_checkpoint(run.checkpoint("stage3"), Eva(config), config, metadata=metadata)
    return run.root


def run_session(agent, run, future, max_steps=12, **options):
    """Every decision of one episode of a session that executes the proposal while the refiner reads ``future``."""
    from dashboards.session import session_on

    settings = DecisionSettings(mode="proposal", execute=4, refine=True, future=future)
    session = session_on(agent, run, "reach-v3", 3, settings, max_steps, **options)
    try:
        while not session.ended:
            session.step()
        return session.live
    finally:
        session.close()


def test_a_substituted_future_changes_the_refinement_not_the_proposal(trained_agent, tiny_run):
    imagined = run_session(trained_agent, tiny_run, "imagined")
    assert len(imagined.decisions) == 3
    assert all(d.substitution_change is None and d.settings.future == "imagined" for d in imagined.decisions)
    for future in ("oracle", "current", "mean"):
        episode = run_session(trained_agent, tiny_run, future)
        assert len(episode.decisions) == len(imagined.decisions), future
        for ours, theirs in zip(episode.decisions, imagined.decisions):
            np.testing.assert_array_equal(ours.chunks["proposal"], theirs.chunks["proposal"])
            assert ours.settings.future == future and ours.substitution_change > 0, future
            assert not np.array_equal(ours.chunks["refined"], theirs.chunks["refined"]), future
            assert ours.oracle_error == pytest.approx(theirs.oracle_error, rel=1e-5), future


def test_the_oracle_error_compares_the_proposals_imagination_with_its_true_consequence(trained_agent, tiny_run):
    from eva_lab.futures import feature_mse

    first = run_session(trained_agent, tiny_run, "imagined").decisions[0]
    assert np.isfinite(first.oracle_error) and np.isfinite(first.oracle_persistence)
    assert first.oracle_error == float(feature_mse(first.proposal_future, first.true_future))
    assert first.oracle_persistence == float(feature_mse(first.features, first.true_future))
    horizon = trained_agent.config.action.horizon
    expected = trained_agent.imagine_prefix(first.features, [first.chunks["proposal"]], horizon)[0]
    torch.testing.assert_close(first.proposal_future, expected, rtol=1e-4, atol=1e-5)
    with make_env("reach-v3", resolution=trained_agent.config.vision.resolution) as env:
        env.reset(3)  # the first decision is made at the start: execute its whole proposal here
        low, high = env.action_bounds
        for action in np.clip(first.chunks["proposal"], low, high):
            env.step(action)
        truth = trained_agent.encode_observation(env.observe()).features
    torch.testing.assert_close(first.true_future, truth)


def test_querying_the_oracle_leaves_the_live_episode_alone(agent, tmp_path):
    run = random_run(tmp_path / "tiny", "tiny")
    plain = run_session(agent, run, "imagined", max_steps=20, query_oracle=False)
    queried = run_session(agent, run, "imagined", max_steps=20)
    assert all(d.true_future is None and d.oracle_error is None for d in plain.decisions)
    assert all(d.true_future is not None and d.oracle_error is not None for d in queried.decisions)
    assert len(plain.frames) == len(queried.frames) == 21
    for ours, theirs in zip(queried.frames, plain.frames):
        np.testing.assert_array_equal(ours.state, theirs.state)
    for ours, theirs in zip(queried.decisions, plain.decisions):
        for name in ("proposal", "refined"):
            np.testing.assert_array_equal(ours.chunks[name], theirs.chunks[name])


def test_a_demonstrations_decisions_read_the_imagination_and_have_no_oracle(trained_agent, tiny_run):
    from dashboards.session import session_on

    settings = DecisionSettings(execute=4, future="current")
    session = session_on(trained_agent, tiny_run, "reach-v3", 3, settings, max_steps=12)
    try:
        episode = session.start_replay(session.replay_sources()[-1])
        record = episode.decision_at(0)
        assert record.settings.future == "imagined" and session.settings.future == "current"
        assert record.oracle_error is None and record.true_future is None and record.substitution_change is None
    finally:
        session.close()


def test_the_difference_image_is_grey_where_the_decoded_futures_agree():
    from dashboards.futures import amplified_difference

    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (8, 8, 3), dtype=np.uint8)
    same = amplified_difference(image, image.copy(), 8.0)
    assert np.all(same.image == 0.5) and same.max_abs == 0.0 and np.all(same.to_uint8() == 128)
    other = np.clip(image.astype(int) + rng.integers(-3, 4, image.shape), 0, 255).astype(np.uint8)
    assert np.all(amplified_difference(image, other, 0.0).image == 0.5)
    gained = amplified_difference(image, other, 8.0)
    delta = (other.astype(float) - image) / 255.0
    np.testing.assert_allclose(gained.image, np.clip(0.5 + 8.0 * delta, 0.0, 1.0))
    assert gained.max_abs == pytest.approx(np.abs(delta).max()) and gained.max_abs > 0
    with pytest.raises(ValueError, match="gain must be a finite number >= 0"):
        amplified_difference(image, other, -1.0)


def test_a_future_the_agent_cannot_use_is_refused_and_the_control_is_off(tmp_path):
    from dashboards.app import start
    from dashboards.recorder import record_rollouts
    from eva_lab.agent import EvaAgent

    run = no_future_run(tmp_path / "nofuture")
    session = session_for(EvaAgent.from_run(run), execute=4)
    try:
        assert not session.can_substitute
        with pytest.raises(ValueError, match="refiner without a future branch; expected future='imagined'"):
            session.update_settings(future="oracle")
        assert session.settings.future == "imagined"
    finally:
        session.close()
    with pytest.raises(ValueError, match=r"without a future branch \(a 'no-future' variant\)"):
        record_rollouts(run, tmp_path / "x.rrd", task="reach-v3", settings=DecisionSettings(future="oracle"))
    assert not (tmp_path / "x.rrd").exists()

    app = start(run, task="reach-v3", port=0, max_steps=12)
    try:
        assert app.controls.future.disabled and "without a future branch" in app.controls.future_note.content
        app.controls.future.value = "oracle"  # what a tab could still send
        for _ in range(3):
            app.worker.submit(lambda: None).result()
        assert app.error is None and app.session.settings.future == "imagined"
        assert app.controls.future.value == "imagined"
        assert "**refused**" in app.controls.future_note.content
        app.decision.oracle.value = True  # the oracle plot switched on: the oracle's error is measured all the same
        app.worker.submit(lambda: None).result()
        assert app.advance().oracle_error is not None
    finally:
        app.close()


def test_the_future_control_and_the_difference_image_in_the_app(tiny_run):
    from dashboards.app import start

    app = start(tiny_run, task="reach-v3", port=0, max_steps=12)

    def idle():
        for _ in range(2):
            app.worker.submit(lambda: None).result()

    try:
        session = app.session
        app.controls.rounds.value = 3
        app.controls.future.value = "current"
        idle()
        assert (session.settings.future, session.settings.rounds) == ("current", 1) and app.controls.rounds.disabled
        record = app.advance()
        assert record.settings.future == "current" and record.substitution_change is not None
        assert app.error is None and "max |Δ|" in app.imagination.difference_caption.content
        view = agent_view(session)
        assert app.imagination.differences[view].visible
        app.imagination.gain.value = 0.0
        idle()
        assert np.all(app.imagination.differences[view].image == 128)  # no gain: every pixel is mid-grey
        app.controls.future.value = "imagined"
        idle()
        assert (session.settings.future, session.settings.rounds) == ("imagined", 3)
        assert app.controls.rounds.disabled is False
        assert app.error is None
    finally:
        app.close()


def test_the_imagination_tab_shows_both_amplified_differences_of_the_decoded_futures(tiny_run):
    """Refined minus proposal, and observed minus the executed chunk's imagination (both decoded)."""
    from dashboards.app import DISPLAY_SIZE, enlarge, start
    from dashboards.futures import amplified_difference, decode_decision

    app = start(tiny_run, task="reach-v3", port=0, max_steps=12)
    try:
        app.imagination.gain.value = 8.0
        for _ in range(2):
            app.worker.submit(lambda: None).result()
        record = app.advance()
        view, gain = agent_view(app.session), 8.0
        decoded = decode_decision(app.decoder, record, app.config.vision.views)
        assert decoded.observed is not None and {"proposal", "refined"} <= set(decoded.imagined)
        refined = amplified_difference(decoded.imagined["proposal"][view], decoded.imagined["refined"][view], gain)
        observed = amplified_difference(decoded.imagined[record.executed][view], decoded.observed[view], gain)
        tab = app.imagination
        assert app.error is None and tab.differences[view].visible and tab.observed_differences[view].visible
        np.testing.assert_array_equal(tab.differences[view].image, enlarge(refined.to_uint8(), DISPLAY_SIZE // 2))
        np.testing.assert_array_equal(
            app.imagination.observed_differences[view].image, enlarge(observed.to_uint8(), DISPLAY_SIZE // 2)
        )
        caption = app.imagination.observed_caption.content
        assert f"observed − imagined · {record.executed}" in caption and f"{view} {observed.max_abs:.4f}" in caption
        assert observed.max_abs > 0, "the world model's imagination differs from what was observed"
    finally:
        app.close()


# -- the dream mode ------------------------------------------------------------------------
def test_a_dream_leaves_the_live_episode_and_its_next_decision_alone(trained_agent, tiny_run):
    from dashboards.session import session_on

    settings = DecisionSettings(execute=4)
    dreaming, plain = (session_on(trained_agent, tiny_run, "reach-v3", 3, settings, max_steps=20) for _ in range(2))
    try:
        for session in (dreaming, plain):
            session.step()
        state, frames = dreaming.env.get_state().copy(), len(dreaming.live.frames)
        rollout = dreaming.dream(3)
        assert [d.r for d in rollout.rounds] == [1, 2, 3] and dreaming.can_dream
        assert torch.equal(rollout.start, dreaming.loop.current_encoding().features)
        np.testing.assert_array_equal(dreaming.env.get_state(), state)  # bit for bit
        assert len(dreaming.live.frames) == frames and dreaming.decisions_made == 1
        ours, theirs = dreaming.step(), plain.step()
        for name in ("proposal", "refined"):
            np.testing.assert_array_equal(ours.chunks[name], theirs.chunks[name])
        np.testing.assert_array_equal(dreaming.live.frames[-1].state, plain.live.frames[-1].state)
        assert ours.oracle_error == theirs.oracle_error
    finally:
        dreaming.close()
        plain.close()


def test_the_dream_button_fills_the_dream_tab(tiny_run):
    from dashboards.app import DISPLAY_SIZE, start

    app = start(tiny_run, task="reach-v3", port=0, max_steps=12)
    try:
        session = app.session
        app.advance()
        state = session.env.get_state().copy()
        app.controls.dream_chunks.value = 2
        app.worker.submit(lambda: None).result()
        rollout = app.dream()
        assert len(rollout.rounds) == 2 and app.error is None
        np.testing.assert_array_equal(session.env.get_state(), state)
        cell = DISPLAY_SIZE // 2
        view = agent_view(session)
        image = app.dream_tab.images[view].image
        assert app.dream_tab.images[view].visible
        assert image.shape[:2] == (2 * cell + 2, 2 * cell + 2)  # r rows, 2 columns
        last = rollout.rounds[-1].true_images[view]
        np.testing.assert_array_equal(
            image[-cell:, -cell:], last.repeat(cell // last.shape[0], 0).repeat(cell // last.shape[1], 1)
        )
        assert "decoded dream | simulator" in app.dream_tab.caption.content
        assert all(f"{d.latent_error:.4f} | {d.copy_error:.4f}" in app.dream_tab.errors.content for d in rollout.rounds)
        np.testing.assert_array_equal(app.dream_tab.plot.data[0], [1.0, 2.0])
        np.testing.assert_array_equal(app.dream_tab.plot.data[2], [d.copy_error for d in rollout.rounds])
        app.decoder = None  # without a decoder: the simulator's frames and the errors, and a note
        app.worker.submit(app.draw_dream).result()
        assert app.dream_tab.images[view].image.shape[:2] == (2 * cell + 2, cell)
        assert "decoder not trained" in app.dream_tab.caption.content
        k = session.settings.execute
        assert app.advance().step == k and app.error is None  # the live episode goes on from where it was
    finally:
        app.close()
