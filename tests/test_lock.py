"""One writer per run: a second writing command refuses naming the holder; the lock dies with its holder."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap

import pytest

from eva_lab.cli import main
from eva_lab.lock import LOCK_NAME, RunLocked, run_lock

HOLD = textwrap.dedent(
    """
    import sys
    from eva_lab.lock import run_lock
    with run_lock(sys.argv[1], ["eva-lab", "train", "--run", sys.argv[1]]):
        print("held", flush=True)
        sys.stdin.read()
    """
)


@pytest.fixture
def holder(tmp_path):
    """A second process holding the lock of run ``tmp_path / "run"`` until its stdin closes."""
    run = tmp_path / "run"
    run.mkdir()
    child = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(run)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    assert child.stdout.readline() == "held\n"
    yield run, child
    if child.poll() is None:
        child.kill()
    child.wait()


def test_a_second_writer_refuses_naming_the_holder(holder, capsys):
    run, child = holder
    assert main(["collect", "--run", str(run), "--tasks", "reach", "--episodes-per-task", "1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"is being written by pid {child.pid} (`eva-lab train --run {run}`" in err
    assert main(["probe", "linear", f"--run={run}"]) == 2
    assert f"pid {child.pid}" in capsys.readouterr().err
    with pytest.raises(RunLocked, match=f"pid {child.pid}"):
        with run_lock(run, ["eva-lab", "eval"]):
            pass

    child.stdin.close()
    assert child.wait(timeout=30) == 0
    assert not (run / LOCK_NAME).exists(), "the holder removes the lock file as it ends"
    with run_lock(run, ["eva-lab", "eval"]):
        assert (run / LOCK_NAME).is_file()


def test_a_killed_holder_leaves_no_lock(holder):
    run, child = holder
    os.kill(child.pid, signal.SIGKILL)
    child.wait(timeout=30)
    assert (run / LOCK_NAME).is_file(), "a crash leaves the file, not the lock"
    with run_lock(run, ["eva-lab", "train"]):
        assert f'"pid": {os.getpid()}' in (run / LOCK_NAME).read_text()


def test_readers_other_ranks_and_new_runs_take_no_lock(holder, tmp_path, capsys, monkeypatch):
    run, child = holder
    main(["plan", "--run", str(run)])
    assert "being written" not in capsys.readouterr().err
    monkeypatch.setenv("RANK", "1")
    main(["train", "--run", str(run), "--stage", "0"])
    assert "being written" not in capsys.readouterr().err
    monkeypatch.delenv("RANK")
    new = tmp_path / "new"
    main(["train", "--run", str(new), "--stage", "0"])
    assert "being written" not in capsys.readouterr().err and not (new / LOCK_NAME).exists()


def test_a_process_holding_the_lock_holds_it_once(tmp_path):
    with run_lock(tmp_path, ["eva-lab", "demo"]):
        with run_lock(tmp_path, ["eva-lab", "train"]):
            assert "eva-lab demo" in (tmp_path / LOCK_NAME).read_text()
        assert (tmp_path / LOCK_NAME).is_file(), "the inner use leaves the outer lock in place"
    assert not (tmp_path / LOCK_NAME).exists()
