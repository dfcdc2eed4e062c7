"""Bad inputs of the Verify step's test-time futures and the attention attribution probe.

A future the refiner cannot read (a proposal-only decision, several rounds, a refiner without a
future branch, references that were not built, a substitute of the wrong shape) is refused before
any rollout; the attribution probe refuses its arguments before it loads a model.
"""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch

from tests.bad_inputs import Case, Paths

FAST = (pytest.mark.timeout(120),)


def _settings(**options):
    from eva_lab.loop import DecisionSettings

    return DecisionSettings(**options)


def _loop_without_references(future: str):
    from eva_lab.loop import DecisionLoop, DecisionSettings

    return DecisionLoop(SimpleNamespace(horizon=8, action_dim=4), None, DecisionSettings(future=future))


def _request(**options):
    from eva_lab.eval.evaluate import EvalRequest

    return EvalRequest(**options)


def _references(mean_shape, bank_shape):
    from eva_lab.futures import FutureReferences

    return FutureReferences(mean=torch.zeros(mean_shape), bank=torch.zeros(bank_shape), description={})


def _mean_future(n: int):
    from eva_lab.futures import mean_future

    return mean_future([], n)


def _consequence(chunk_shape):
    from eva_lab.envs import make_env
    from eva_lab.futures import true_consequence

    with make_env("reach-v3", resolution=64) as env:
        env.reset(1_000_000)
        return true_consequence(env, torch.zeros(chunk_shape).numpy())


def _act(paths: Paths, future_for):
    from eva_lab.train.load import load_eva

    model = load_eva(paths.run)[0]
    n, d_v = model.config.vision.num_tokens, model.config.vision.feature_dim
    return model.act(
        torch.zeros(1, n, d_v),
        torch.zeros(1, 2, model.config.text.dim),
        torch.ones(1, 2, dtype=torch.bool),
        future_for=future_for,
    )


def _attribution(paths: Paths, **options):
    from probes.attribution import measure_attribution

    return measure_attribution(paths.run, progress=False, **options)


CASES = [
    Case(
        "future-settings-proposal-mode",
        names=("future='oracle'", "mode='proposal'"),
        call=lambda p: _settings(future="oracle", mode="proposal"),
    ),
    Case(
        "future-settings-two-rounds",
        names=("future='mean'", "rounds=1, got 2"),
        call=lambda p: _settings(future="mean", rounds=2),
    ),
    Case(
        "future-settings-unknown", names=("future", "'perfect'", "oracle"), call=lambda p: _settings(future="perfect")
    ),
    Case(
        "future-loop-without-references",
        names=("future='shuffled'", "reference_futures"),
        call=lambda p: _loop_without_references("shuffled"),
    ),
    Case("future-request-unknown", names=("future", "'bogus'", "imagined"), call=lambda p: _request(future="bogus")),
    Case(
        "future-request-proposal-mode",
        names=("future='current'", "mode='refined'", "mode='proposal'"),
        call=lambda p: _request(future="current", mode="proposal"),
    ),
    Case(
        "future-eval-cli-proposal-mode",
        names=("future='oracle'", "mode='refined'"),
        argv=lambda p: [
            "eval",
            "--run",
            str(p.run),
            "--episodes-per-task",
            "1",
            "--future",
            "oracle",
            "--mode",
            "proposal",
        ],
        marks=FAST,
    ),
    Case(
        "future-references-shapes",
        names=("(4, 3)", "(2, 4, 5)"),
        call=lambda p: _references((4, 3), (2, 4, 5)),
    ),
    Case("future-mean-horizon-zero", names=("n", "0"), call=lambda p: _mean_future(0)),
    Case("future-mean-no-long-demo", names=("longer than 16 steps",), call=lambda p: _mean_future(16)),
    Case(
        "future-consequence-chunk-shape", names=("d_a=4", "(16, 3)"), call=lambda p: _consequence((16, 3)), marks=FAST
    ),
    Case(
        "future-for-wrong-shape",
        names=("future_for", "(1, 32, 112)", "(32, 112)"),
        call=lambda p: _act(p, lambda proposal, imagined: imagined[0]),
        marks=FAST,
    ),
    Case("future-for-not-callable", names=("future_for", "3"), call=lambda p: _act(p, 3), marks=FAST),
    Case("attribution-frames-zero", names=("max_frames", "0"), call=lambda p: _attribution(p, max_frames=0)),
    Case("attribution-seed-negative", names=("seed", "-1"), call=lambda p: _attribution(p, seed=-1)),
    Case(
        "attribution-checkpoint-escapes",
        names=("checkpoint", "'a/b'"),
        call=lambda p: _attribution(p, checkpoint="a/b"),
    ),
    Case(
        "attribution-stage2-has-no-refiner",
        names=("'stage2'", "no refiner"),
        call=lambda p: _attribution(p, checkpoint="stage2"),
        marks=FAST,
    ),
]
