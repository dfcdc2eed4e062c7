"""Fixtures shared by every test module, and the two test tiers.

Tiers. A test belongs to the fast tier (``make test``, plain ``pytest``) unless it uses something
slow; then it is marked ``slow`` and runs only in ``make test-all`` (``pytest -m slow`` runs just
the slow tier). What a test uses decides, never a list of test names
(:func:`pytest_collection_modifyitems` applies the marker at collection):

* a fixture in :data:`SLOW_FIXTURES`, requested directly or through another fixture: a trained run
  (the session-wide tiny run of real collect, encode and training, the studies' and the demo's runs);
* a callable in :data:`SLOW_CALLS` named in the test's own code: real MuJoCo episodes, the real
  collection and the recorder's rollouts, a spawned process or the browser (only the test's own
  code is read: a fixture that stands a fake in for MuJoCo, and hands the test the function to
  call, keeps it fast);
* an explicit ``@pytest.mark.slow`` where a test does heavy work through a helper neither rule sees
  (worker pools, long runs).

The fast tier keeps a test of every feature on fakes and tiny stand-ins (models at the tiny preset
with random weights, a fake env and agent, synthetic run directories, probes on synthetic data).
"""

from __future__ import annotations

import types

import pytest
import torch

from tests.fixtures_tiny_run import tiny_run  # noqa: F401  (the session-wide tiny trained run)

SLOW_FIXTURES: dict[str, str] = {
    "tiny_run": "the tiny trained run: real collect, encode and stages 1-3",
    "two_mode_run": "trains stages 1-3 on the two-mode data set",
    "onpolicy_run": "trains stages 1-3 and every on-policy checkpoint",
    "quick_run": "a whole quick demo",
}

SLOW_CALLS: dict[str, str] = {
    "make_env": "renders MuJoCo episodes",
    "MetaWorldEnv": "renders MuJoCo episodes",
    "LiberoEnv": "renders MuJoCo episodes",
    "collect": "collects expert episodes in MuJoCo",
    "collect_demos": "collects expert episodes in MuJoCo",
    "record": "records rolled-out episodes",
    "record_rollouts": "records rolled-out episodes",
    "subprocess": "spawns processes",
    "launch_chromium": "drives a browser",
}


def names_used(code: types.CodeType) -> set[str]:
    """Every global and attribute name ``code`` reads, its nested functions and comprehensions included."""
    names = set(code.co_names)
    for constant in code.co_consts:
        if isinstance(constant, types.CodeType):
            names |= names_used(constant)
    return names


def slow_reason(item: pytest.Item) -> str | None:
    """Why ``item`` belongs to the slow tier by what it uses, or ``None`` when nothing it uses is slow."""
    for name in item.fixturenames:
        if name in SLOW_FIXTURES:
            return f"uses {name}: {SLOW_FIXTURES[name]}"
    function = getattr(item, "function", None)
    called = names_used(function.__code__) & SLOW_CALLS.keys() if function is not None else set()
    return f"calls {min(called)}: {SLOW_CALLS[min(called)]}" if called else None


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Mark ``slow`` every test that uses a slow fixture or calls a slow entry point (runs before ``-m``)."""
    for item in items:
        reason = slow_reason(item)
        if reason is not None and item.get_closest_marker("slow") is None:
            item.add_marker(pytest.mark.slow(reason=reason))


@pytest.fixture(autouse=True, scope="session")
def isolated_decoder_cache(tmp_path_factory):
    """No test reads or writes the user's decoder cache (``decoders.cache``): every test sees its own."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("EVA_LAB_DECODER_CACHE", str(tmp_path_factory.mktemp("decoder-cache")))
        yield


@pytest.fixture(autouse=True)
def one_thread():
    """Tiny models on a shared 2-core machine run fastest, and steadiest, on one torch thread
    (two OpenMP threads stall badly whenever another process holds a core)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
