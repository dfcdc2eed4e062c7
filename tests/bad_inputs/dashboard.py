"""Bad inputs of the dashboard, the recorder, the decision loop and the agent.

Every dashboard case fails before a server, a thread or a file is started, so each one is fast;
a case that would hang is cut by its timeout mark and fails.
"""

from __future__ import annotations

import functools
import shutil
import socket
import weakref
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from eva_lab.envs import Observation
from eva_lab.loop import DecisionLoop, DecisionSettings
from eva_lab.run import RunDir
from tests.bad_inputs import Case, Paths

FAST = (pytest.mark.timeout(120),)


def _held_port(paths: Paths) -> int:
    """A port on 127.0.0.1 that this test listens on until ``paths`` goes away (loopback only)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.bind(("127.0.0.1", 0))
    sock.listen()
    weakref.finalize(paths, sock.close)
    paths.held_port = sock.getsockname()[1]
    return paths.held_port


def _horizon(paths: Paths) -> int:
    return RunDir(paths.run).config().action.horizon


def _without_policy(paths: Paths) -> str:
    """A run with a config but no Stage 2 or 3 checkpoint."""
    run = paths.tmp / "untrained"
    run.mkdir()
    shutil.copy(RunDir(paths.run).config_path, run / "config.json")
    return str(run)


def dashboard(*flags: str):
    return lambda p: ["dashboard", "--run", str(p.run), *flags]


def record(*flags: str, out: str = "x.rrd"):
    return lambda p: ["record", "--run", str(p.run), "--out", str(p.tmp / out), *flags]


def _from_run(paths: Paths, checkpoint: str = "stage3", device: str = "cpu"):
    from eva_lab.agent import EvaAgent

    return EvaAgent.from_run(paths.run, checkpoint, device=device)


@functools.cache
def _agent(run: str):
    return _from_run(Paths(tmp=None, run=run))


def _observation(paths: Paths, **images) -> Observation:
    views = RunDir(paths.run).config().vision.views
    blank = {view: np.zeros((64, 64, 3), np.uint8) for view in views}
    return Observation(images={**blank, **images}, ee_pos=np.zeros(3), state=np.zeros(1))


def _decide(paths: Paths, observation: Observation | None = None, **options):
    return _agent(str(paths.run)).decide(observation or _observation(paths), "reach the goal", **options)


STUB_AGENT = SimpleNamespace(horizon=8, action_dim=4)


DASHBOARD = [
    Case("dash-port-negative", names=("-1", "0..65535"), argv=dashboard("--port", "-1"), marks=FAST),
    Case("dash-port-too-large", names=("70000", "0..65535"), argv=dashboard("--port", "70000"), marks=FAST),
    Case(
        "dash-port-in-use",
        names=lambda p: (f"--port {p.held_port}", "already in use"),
        argv=lambda p: dashboard("--port", str(_held_port(p)))(p),
        marks=FAST,
    ),
    Case("dash-host-remote", names=("0.0.0.0", "--allow-remote"), argv=dashboard("--host", "0.0.0.0"), marks=FAST),
    Case("dash-device-bogus", names=("'bogus'", "torch device"), argv=dashboard("--device", "bogus"), marks=FAST),
    Case(
        "dash-k-over-horizon",
        names=lambda p: ("K=99", f"H={_horizon(p)}"),
        argv=dashboard("--execute", "99"),
        marks=FAST,
    ),
    Case(
        "dash-record-directory",
        names=lambda p: (str(p.tmp), "is a directory"),
        argv=lambda p: dashboard("--record", str(p.tmp))(p),
        marks=FAST,
    ),
    Case(
        "dash-checkpoint-stage1", names=("'stage1'", "--stage 2"), argv=dashboard("--checkpoint", "stage1"), marks=FAST
    ),
    Case("dash-checkpoint-separator", names=("'a/b'",), argv=dashboard("--checkpoint", "a/b"), marks=FAST),
    Case(
        "dash-no-policy-checkpoint",
        names=("no stage3 or stage2 checkpoint", "--stage 2"),
        argv=lambda p: ["dashboard", "--run", _without_policy(p)],
        marks=FAST,
    ),
]

RECORD = [
    Case("record-out-directory", names=("is a directory",), argv=record(out="."), marks=FAST),
    Case(
        "record-out-missing-folder",
        names=("/nonexistent", "does not exist"),
        argv=lambda p: ["record", "--run", str(p.run), "--out", "/nonexistent/x.rrd"],
        marks=FAST,
    ),
    Case("record-out-suffix", names=("x.txt", ".rrd"), argv=record(out="x.txt"), marks=FAST),
    Case(
        "record-k-over-horizon",
        names=lambda p: ("K=99", f"H={_horizon(p)}"),
        argv=record("--execute", "99"),
        marks=FAST,
    ),
    Case("record-episodes-zero", names=("episodes", "got 0"), argv=record("--episodes", "0"), marks=FAST),
    Case("record-seed-negative", names=("seed", "-1"), argv=record("--start-seed", "-1"), marks=FAST),
    Case("record-device-bogus", names=("'bogus'",), argv=record("--device", "bogus"), marks=FAST),
    Case("record-checkpoint-missing", names=("stage9", "--stage 2"), argv=record("--checkpoint", "stage9"), marks=FAST),
    Case("record-checkpoint-escapes", names=("'../x'",), argv=record("--checkpoint", "../x"), marks=FAST),
    Case("record-task-unknown", names=("'bogus'", "Meta-World task"), argv=record("--task", "bogus"), marks=FAST),
    Case("record-max-steps-zero", names=("max_steps", "got 0"), argv=record("--max-steps", "0"), marks=FAST),
    Case(
        "record-proposal-under-another-future",
        names=("future='mean'", "chunk='refined'", "got chunk='proposal'"),
        argv=record("--chunk", "proposal", "--future", "mean"),
        marks=FAST,
    ),
    Case(
        "record-rounds-under-another-future",
        names=("future='oracle'", "rounds=1", "rounds=2"),
        argv=record("--rounds", "2", "--future", "oracle"),
        marks=FAST,
    ),
]

LOOP = [
    Case("loop-settings-execute-zero", names=("execute", "got 0"), call=lambda p: DecisionSettings(execute=0)),
    Case("loop-settings-mode", names=("mode", "'bogus'"), call=lambda p: DecisionSettings(mode="bogus")),
    Case(
        "loop-settings-rounds-without-refiner",
        names=("rounds=2", "refine=True"),
        call=lambda p: DecisionSettings(mode="proposal", rounds=2),
    ),
    Case(
        "loop-k-over-horizon",
        names=("K=99", "H=8"),
        call=lambda p: DecisionLoop(STUB_AGENT, None, DecisionSettings(execute=99)),
    ),
    Case(
        "loop-settings-not-settings",
        names=("DecisionSettings", "dict"),
        call=lambda p: DecisionLoop(STUB_AGENT, None, {"execute": 4}),
    ),
    Case(
        "loop-seed-negative",
        names=("seed", "-1"),
        call=lambda p: DecisionLoop(STUB_AGENT, None, DecisionSettings(execute=4)).reset(-1),
    ),
    Case(
        "loop-agent-missing-view",
        names=("'eye_in_hand'", "lacks the view"),
        call=lambda p: _decide(p, Observation({"agentview": np.zeros((64, 64, 3), np.uint8)}, np.zeros(3), None)),
        marks=FAST,
    ),
    Case(
        "loop-agent-image-dtype",
        names=("'agentview'", "float64", "uint8 (H, W, 3)"),
        call=lambda p: _decide(p, _observation(p, agentview=np.zeros((64, 64, 3)))),
        marks=FAST,
    ),
    Case(
        "loop-agent-image-shape",
        names=("'agentview'", "(64, 64)", "uint8 (H, W, 3)"),
        call=lambda p: _decide(p, _observation(p, agentview=np.zeros((64, 64), np.uint8))),
        marks=FAST,
    ),
    Case(
        "loop-agent-noise-shape",
        names=("noise", "(1, 3, 4)"),
        call=lambda p: _decide(p, noise=torch.zeros(1, 3, 4)),
        marks=FAST,
    ),
    Case(
        "loop-agent-noise-dtype",
        names=("noise", "float64"),
        call=lambda p: _decide(p, noise=torch.zeros(1, 8, 4, dtype=torch.float64)),
        marks=FAST,
    ),
    Case("loop-agent-not-an-observation", names=("Observation", "str"), call=lambda p: _decide(p, "o_t"), marks=FAST),
    Case(
        "loop-agent-prefix-over-horizon",
        names=("keep", "H=8", "9"),
        call=lambda p: _agent(str(p.run)).prefix_chunk(np.zeros((8, 4)), 9),
        marks=FAST,
    ),
    Case(
        "loop-agent-device-bogus",
        names=("'bogus'", "torch device"),
        call=lambda p: _from_run(p, device="bogus"),
    ),
    Case(
        "loop-agent-stage1",
        names=("'stage1'", "Stage 2 or 3", "--stage 2"),
        call=lambda p: _from_run(p, "stage1"),
        marks=FAST,
    ),
]

CASES = DASHBOARD + RECORD + LOOP
