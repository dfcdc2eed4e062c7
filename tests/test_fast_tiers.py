"""The test tiers: a test is slow exactly when it uses a slow fixture or calls a slow entry point itself."""

from __future__ import annotations

from types import SimpleNamespace

from tests.conftest import SLOW_CALLS, SLOW_FIXTURES, names_used, slow_reason


def item(function=None, fixtures=("tmp_path",)) -> SimpleNamespace:
    return SimpleNamespace(fixturenames=list(fixtures), function=function)


def uses_the_env_in_a_comprehension():
    return [make_env(task) for task in ("reach-v3",)]  # noqa: F821  (never called: only its code is read)


def fakes_everything(stand_in_collect):
    return stand_in_collect("run")


def test_a_slow_fixture_anywhere_among_the_requested_ones_makes_a_test_slow():
    for name in SLOW_FIXTURES:
        assert slow_reason(item(fixtures=("tmp_path", name))).startswith(f"uses {name}:")
    assert slow_reason(item(fakes_everything, ("stand_in_collect", "monkeypatch"))) is None


def test_a_slow_entry_point_named_in_the_tests_own_code_makes_it_slow():
    assert "make_env" in names_used(uses_the_env_in_a_comprehension.__code__)
    assert slow_reason(item(uses_the_env_in_a_comprehension)) == f"calls make_env: {SLOW_CALLS['make_env']}"
    assert slow_reason(item(None)) is None  # a test without a function of its own (a doctest)
