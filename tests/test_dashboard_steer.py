"""The Patch/Steer tab's computation: a decision re-run steered or patched, on the tiny random model."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest
import torch

from dashboards.bench import random_run
from dashboards.episodes import Episode
from dashboards.session import Session
from dashboards.steering_view import (
    axis_of,
    chunk_change,
    decision_inputs,
    direction_names,
    patch_points,
    patched_decision,
    steered_decision,
)
from eva_lab.envs.make import make_env
from eva_lab.loop import DecisionSettings


@pytest.fixture(scope="module")
def decided(tmp_path_factory):
    """An agent and a session that made three decisions (refined mode, so both chunks exist), on the one torch
    thread the tests re-run them on (conftest's ``one_thread`` is per test and starts after a module fixture):
    a reduction split over two threads rounds differently, and the identities below are bitwise."""
    from eva_lab.agent import EvaAgent

    threads = torch.get_num_threads()
    torch.set_num_threads(1)

    agent = EvaAgent.from_run(random_run(tmp_path_factory.mktemp("run") / "tiny", "tiny"))
    session = Session(
        agent,
        "reach-v3",
        seed=3,
        settings=DecisionSettings(execute=4),
        env_factory=functools.partial(make_env, max_steps=20),
    )
    for _ in range(3):
        session.step()
    yield agent, session
    session.close()
    torch.set_num_threads(threads)


def inputs_of(agent, session, index):
    config = agent.config.action
    return decision_inputs(session.live, session.live.decisions[index], config.horizon, config.dim)


def c_t_size(agent) -> int:
    return agent.config.vision.num_tokens * agent.model.config.world_model.dim


def test_steering_by_zero_reproduces_the_decision_bitwise(decided):
    agent, session = decided
    record = session.live.decisions[1]
    again = steered_decision(agent, inputs_of(agent, session, 1), np.zeros(c_t_size(agent)))
    assert set(again.chunks) == set(record.chunks) == {"proposal", "refined"}
    for name, chunk in record.chunks.items():
        assert again.chunks[name].tobytes() == chunk.tobytes()


def test_steering_moves_the_chunks_and_a_wrong_sized_offset_is_refused(decided):
    agent, session = decided
    inputs = inputs_of(agent, session, 1)
    offset = np.random.default_rng(0).standard_normal(c_t_size(agent)) * 5.0
    moved = steered_decision(agent, inputs, offset)
    change = chunk_change(session.live.decisions[1].chunks, moved.chunks)
    assert change["proposal"] > 0 and change["refined"] > 0
    with pytest.raises(ValueError, match="c_t's"):
        steered_decision(agent, inputs, np.zeros(7))


def test_patching_a_decision_from_itself_changes_nothing_and_from_another_it_does(decided):
    agent, session = decided
    record, inputs = session.live.decisions[2], inputs_of(agent, session, 2)
    hooks = patch_points(agent.model)
    assert "world_model.current_out" in hooks and not any(h.endswith("attn_weights") for h in hooks)
    for hook in ("world_model.current_out", hooks[-1]):
        same = patched_decision(agent, inputs, inputs, hook)
        assert all(same.chunks[name].tobytes() == chunk.tobytes() for name, chunk in record.chunks.items())
    donor = patched_decision(agent, inputs, inputs_of(agent, session, 0), "world_model.current_out")
    assert chunk_change(record.chunks, donor.chunks)["refined"] > 0
    with pytest.raises(ValueError, match="no activation to patch"):
        patched_decision(agent, inputs, inputs, "world_model.blocks.0.attn_weights")


def test_a_donor_whose_hook_fired_fewer_times_is_refused(decided):
    agent, session = decided
    inputs = inputs_of(agent, session, 2)
    euler = agent.model.config.policy.euler_steps
    donor = dataclasses.replace(inputs, settings=dataclasses.replace(inputs.settings, steps=euler - 1))
    with pytest.raises(ValueError, match="fired"):
        patched_decision(agent, inputs, donor, "policy.blocks.0.out")


def test_steering_a_demonstrations_decision_by_zero_reproduces_it(decided):
    """A demonstration's decision draws its noise for its step, not its index (dashboards.replay)."""
    agent, session = decided
    live = session.live
    demo = Episode("demo", live.task, live.instruction, live.seed, frames=live.frames)
    demo.expert = np.zeros((len(live.frames), agent.config.action.dim), np.float32)
    record = session._demo_decision(demo, 4)
    demo.decisions.append(record)
    config = agent.config.action
    again = steered_decision(
        agent, decision_inputs(demo, record, config.horizon, config.dim), np.zeros(c_t_size(agent))
    )
    for name in ("proposal", "refined"):
        assert again.chunks[name].tobytes() == record.chunks[name].tobytes()


def test_a_decision_of_another_episode_has_no_inputs_here(decided):
    agent, session = decided
    other = session.live.decisions[0]
    session.live.decisions.remove(other)
    try:
        with pytest.raises(ValueError, match="is not one of episode"):
            decision_inputs(session.live, other, agent.config.action.horizon, agent.config.action.dim)
    finally:
        session.live.decisions.insert(0, other)


def test_every_direction_names_an_action_axis():
    names = direction_names()
    assert len(names) == 9 and {axis_of(n) for n in names} == {0, 1, 2}


def test_the_panel_draws_the_steered_and_patched_chunks_only_when_its_controls_change(tmp_path):
    from dashboards.app import start

    app = start(random_run(tmp_path / "tiny", "tiny"), task="reach-v3", seed=5, port=0, max_steps=40)
    offset = np.random.default_rng(1).standard_normal(c_t_size(app.session.agent))
    app.steer._directions = {name: offset for name in direction_names()}  # stands in for the fitted probes
    try:
        app.advance()
        app.advance()
        tab = app.steer
        assert not tab.nodes and "Amount 0" in tab.steer_line.content
        tab.amount.value = 2.0
        tab.hook.value = "world_model.current_out"
        app.worker.submit(lambda: None).result()
        assert app.error is None and {"/steer/proposal", "/steer/refined", "/patch/chunk"} <= set(tab.nodes)
        assert "first action moved along x" in tab.steer_line.content
        assert "from decision 0 into decision 1" in tab.patch_line.content
        record = app.session.live.decisions[-1]
        steered = steered_decision(app.session.agent, inputs_of(app.session.agent, app.session, 1), 2.0 * offset)
        np.testing.assert_allclose(
            tab.nodes["/steer/refined"].points[0, 1] - record.ee_start,
            np.clip(steered.chunks["refined"][0, :3], -1, 1) * app.session.live.action_scale,
            atol=1e-6,
        )
        shown = tab._shown
        app.worker.submit(app.render).result()
        assert tab._shown is shown  # nothing changed: nothing re-run
        tab.donor.value = 5
        app.worker.submit(lambda: None).result()
        assert "refused" in tab.patch_line.content and "/patch/chunk" not in tab.nodes
    finally:
        app.close()


def test_the_fitted_directions_are_offsets_of_c_t_one_per_axis(tiny_run):
    from dashboards.steering_view import fit_directions
    from eva_lab.agent import EvaAgent

    agent = EvaAgent.from_run(tiny_run)
    directions = fit_directions(tiny_run, agent.model.world_model, max_train_frames=64)
    assert directions and set(directions) <= set(direction_names())
    size = c_t_size(agent)
    assert all(offset.shape == (size,) and np.isfinite(offset).all() for offset in directions.values())
    for quantity in {name.rsplit(" ", 1)[0] for name in directions}:
        axes = np.stack([directions[f"{quantity} {axis}"] for axis in "xyz"])
        assert np.linalg.matrix_rank(axes) == 3  # one probe's three axes are three independent directions of c_t
