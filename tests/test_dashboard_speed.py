"""The dashboard's decision step spends nothing on what no one looks at, and decides the same bit for bit.

The executed prefix's consequence is measured only when asked (``Session.measure_consequence``, or a
first read) and is the same measured then or now; the environments render only the views the agent
reads; the Per decision tab's switch decides what the step measures. Fast: a fake scene stands in
for MuJoCo; the app-level test runs the real one.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import contextlib
import time

import numpy as np
import pytest
import torch

from dashboards.bench import random_run
from dashboards.session import Session
from eva_lab.envs import Observation, Step
from eva_lab.loop import DecisionSettings


class FakeScene:
    """A point that moves by the actions' first three components, drawn as images that depend on where it is.

    ``rendered`` counts the images drawn per view; ``views`` are the ones it was built to render.
    """

    max_steps, action_dim = 40, 4

    def __init__(self, task: str, resolution: int = 64, views=("agentview", "eye_in_hand"), **_) -> None:
        self.task, self.instruction, self.resolution, self.views = task, f"solve {task}", resolution, tuple(views)
        self.action_bounds = (-np.ones(4, np.float32), np.ones(4, np.float32))
        self.position, self.t = np.zeros(3), 0
        self.rendered = dict.fromkeys(("agentview", "eye_in_hand"), 0)

    @property
    def ee_pos(self) -> np.ndarray:
        return self.position.copy()

    def get_state(self) -> np.ndarray:
        return np.concatenate([self.position, [self.t]])

    def render(self) -> dict[str, np.ndarray]:
        images = {}
        for i, view in enumerate(self.views):
            self.rendered[view] += 1
            grid = np.linspace(0, 1, self.resolution)[:, None, None] * (1 + i)
            images[view] = ((np.sin(grid * 7 + self.position) + 1) * 127).astype(np.uint8)
        return images

    def observe(self) -> Observation:
        return Observation(images=self.render(), ee_pos=self.ee_pos, state=self.get_state())

    def reset(self, seed: int) -> Observation:
        self.position, self.t = np.full(3, 0.01 * seed), 0
        return self.observe()

    def step(self, action, observe: bool = True) -> Step:
        self.position, self.t = self.position + np.asarray(action[:3]), self.t + 1
        return Step(self.observe() if observe else None, False, self.t >= self.max_steps)

    @contextlib.contextmanager
    def branch(self):
        raise NotImplementedError("a fake scene has no simulator to branch")
        yield

    def close(self) -> None:
        pass


@pytest.fixture(scope="module")
def agent(tmp_path_factory):
    from eva_lab.agent import EvaAgent

    return EvaAgent.from_run(random_run(tmp_path_factory.mktemp("run") / "tiny", "tiny"))


def fake_session(agent, measure: bool, built: list | None = None) -> Session:
    def factory(task, **options):
        scene = FakeScene(task, **options)
        if built is not None:
            built.append(scene)
        return scene

    settings = DecisionSettings(execute=4)
    return Session(agent, "reach-v3", seed=3, settings=settings, env_factory=factory, measure_consequence=measure)


def counting(agent, monkeypatch) -> list[int]:
    """The number of chunks of each ``agent.imagine_prefix`` call from now on."""
    calls: list[int] = []
    original = agent.imagine_prefix
    monkeypatch.setattr(
        agent, "imagine_prefix", lambda f, chunks, keep: calls.append(len(chunks)) or original(f, chunks, keep)
    )
    return calls


def test_an_unmeasured_step_decides_the_same_and_measures_the_same_values_when_asked(agent, monkeypatch):
    eager, lazy = fake_session(agent, measure=True), fake_session(agent, measure=False)
    calls = counting(agent, monkeypatch)
    made = [eager.step() for _ in range(3)]
    assert calls == [2, 2, 2]  # proposal and refined chunk, each decision
    calls.clear()
    deferred = [lazy.step() for _ in range(3)]
    assert calls == [] and not any(record.consequence.measured for record in deferred)
    for a, b in zip(made, deferred):
        assert {name: c.tobytes() for name, c in a.chunks.items()} == {
            name: c.tobytes() for name, c in b.chunks.items()
        }
        assert torch.equal(a.features, b.features) and torch.equal(a.observed, b.observed)
        assert a.refinement_size == b.refinement_size and a.timings_ms.keys() == b.timings_ms.keys()
    for a, b in zip(made, deferred):  # asked for now, the deferred measure is the eager one, bit for bit
        assert (b.consequence_error, b.persistence_error) == (a.consequence_error, a.persistence_error)
        assert b.imagined.keys() == a.imagined.keys() == {"proposal", "refined"}
        assert all(torch.equal(a.imagined[name], b.imagined[name]) for name in a.imagined)
        assert b.consequence.measured and b.consequence_error is not None
    assert calls == [2, 2, 2]  # measured once each, then kept
    _ = [b.consequence_error for b in deferred]
    assert calls == [2, 2, 2]
    np.testing.assert_array_equal(eager.live.frames[-1].ee_pos, lazy.live.frames[-1].ee_pos)


def test_a_camera_the_agent_does_not_read_is_never_rendered(tmp_path):
    from eva_lab.agent import EvaAgent

    one_view = EvaAgent.from_run(random_run(tmp_path / "one", "tiny", views=("agentview",)))
    built: list[FakeScene] = []
    session = fake_session(one_view, measure=True, built=built)
    for _ in range(2):
        session.step()
    scene = built[-1]
    assert scene.views == ("agentview",) and scene.rendered["eye_in_hand"] == 0
    assert scene.rendered["agentview"] == 3  # o_0 and the last frame of each prefix
    assert set(session.live.frames[-1].images) == {"agentview"}


def test_the_consequence_switch_decides_what_the_dashboards_step_measures(tmp_path, monkeypatch):
    from dashboards.app import start

    app = start(random_run(tmp_path / "tiny", "tiny"), task="reach-v3", seed=5, port=0, max_steps=40)
    try:
        assert app.decision.consequence.value is False and app.session.measure_consequence is False
        calls = counting(app.session.agent, monkeypatch)
        first = app.advance()
        assert calls == [] and not first.consequence.measured
        assert "consequence error – (no-change –)" in app.controls.status.content
        assert list(app.decision.plot.data[2]) == [0.0]  # a switched-off series is zeros
        app.decision.consequence.value = True  # switched on: the next redraw measures what it plots
        app.worker.submit(app.render).result()
        assert calls == [2] and list(app.decision.plot.data[2]) == [first.consequence_error]
        second = app.advance()
        assert second.consequence.measured and calls == [2, 2]
        assert second.timings_ms["measure"] > 0 and f"{second.consequence_error:.4f}" in app.controls.status.content
    finally:
        app.close()


def test_the_speed_page_puts_the_cpu_bound_rate_and_the_switches_beside_the_wall_rate():
    from dashboards.bench import PHASES, speed_page

    def measured(rate: float, cpu_s: float, commit: str, **switches) -> dict:
        machine = {"cpu": "AMD EPYC", "cpus": 2, "torch_threads": 1}
        return {
            "decisions_per_s": rate,
            "k": 8,
            "oracle": False,
            "model": "random-init small",
            "browser_clients": 1,
            "process_cpu_s_per_decision": cpu_s,
            "load_average_1min": [3.5, 4.0],
            "median_ms": {**dict.fromkeys(PHASES, 1.0), "dashboard_step": 100.0, "redraw": 10.0},
            "machine": machine,
            "commit": commit,
            **switches,
        }

    after = measured(8.0, 0.1, "new", consequence=True, browser_cores=0.3, browser_idle_cores=0.25)
    page = speed_page(after, measured(5.0, 0.125, "old"), "python -m bench")
    assert "| CPU-bound decisions/s: 1 / process CPU s per decision (one unshared core) | 8.0 | 10.0 |" in page
    assert (
        "(CPU s / wall s) | – | 0.30 |" in page
        and "with no decision (5 s before stepping), in cores | – | 0.25 |" in page
    )
    assert "consequence plot on, oracle off" in page and "| before (`old`) | after (`new`) |" in page
    assert "consequence plot off" in speed_page(measured(8.0, 0.1, "new"), None, "python -m bench")


def _spin_then_wait(go, spun, release) -> None:
    go.wait(30)
    end = time.process_time() + 0.5
    while time.process_time() < end:
        pass
    spun.set()
    release.wait(30)


def test_the_browsers_cpu_is_read_from_this_processs_living_descendants():
    import multiprocessing

    from dashboards.bench import descendants_cpu_s

    context = multiprocessing.get_context("spawn")
    go, spun, release = context.Event(), context.Event(), context.Event()
    child = context.Process(target=_spin_then_wait, args=(go, spun, release))
    child.start()
    try:
        before = descendants_cpu_s()
        go.set()
        assert spun.wait(60)
        assert descendants_cpu_s() - before >= 0.4  # the child's half second of CPU, while it lives
    finally:
        go.set()
        release.set()
        child.join(30)
