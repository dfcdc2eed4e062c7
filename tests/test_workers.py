"""Clean output: GL contexts closed at exit, rollout workers deaf to Ctrl-C and ended with their pool."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import signal  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import textwrap  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from multiprocessing import get_context  # noqa: E402

import pytest  # noqa: E402

from eva_lab.data.workers import init_rollout_worker, process_pool  # noqa: E402


def _interrupt_self() -> str:
    os.kill(os.getpid(), signal.SIGINT)
    time.sleep(0.2)
    return "still here"


def _pid_then_sleep() -> int:
    time.sleep(120)
    return os.getpid()


def test_a_worker_ignores_ctrl_c():
    with process_pool(1, get_context("spawn"), init_rollout_worker) as pool:
        assert pool.submit(_interrupt_self).result(timeout=60) == "still here"


def test_an_interrupted_pool_ends_its_workers_at_once():
    start = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        with process_pool(2, get_context("spawn"), init_rollout_worker) as pool:
            futures = [pool.submit(_pid_then_sleep) for _ in range(3)]
            time.sleep(3)
            processes = list(pool._processes.values())
            raise KeyboardInterrupt
    assert time.monotonic() - start < 60, "the running calls were not waited for"
    assert processes and not any(p.is_alive() for p in processes)
    assert all(f.done() for f in futures)


def test_an_env_left_open_closes_its_gl_context_at_exit():
    script = textwrap.dedent(
        """
        from eva_lab.envs.metaworld_env import MetaWorldEnv
        env = MetaWorldEnv("reach-v3", resolution=16)
        env.reset(seed=0)
        env.observe()
        """
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "Exception ignored" not in done.stderr and "Traceback" not in done.stderr


def _collect(run, episodes: int) -> list[str]:
    return [sys.executable, "-m", "eva_lab.cli", "collect", "--run", str(run), "--tasks", "reach"] + [
        "--episodes-per-task",
        str(episodes),
        "--resolution",
        "32",
        "--workers",
        "2",
        "--settle-steps",
        "0",
    ]


@pytest.mark.slow
def test_a_collect_in_workers_and_its_interruption_print_no_traceback(tmp_path):
    done = subprocess.run(_collect(tmp_path / "run", 2), capture_output=True, text=True, timeout=600)
    assert done.returncode == 0 and "Exception ignored" not in done.stderr and "Traceback" not in done.stderr

    # far more episodes than 15 s collect on an idle machine (40 could all finish before the interrupt)
    child = subprocess.Popen(_collect(tmp_path / "run", 400), stderr=subprocess.PIPE, text=True, start_new_session=True)
    time.sleep(15)
    assert child.poll() is None, "the collection ended before it was interrupted"
    os.killpg(child.pid, signal.SIGINT)  # what Ctrl-C does: the whole process group
    err = child.communicate(timeout=120)[1]
    assert child.returncode == 130
    lines = [line for line in err.splitlines() if line.strip() and not line.startswith("collect:")]
    assert lines == ["eva-lab collect: interrupted; run the same command again to resume"], err


@pytest.mark.slow
def test_a_study_interrupted_in_its_rollout_workers_prints_one_line(tiny_run, tmp_path):
    from tests.fixtures_tiny_run import private_copy

    run = private_copy(tiny_run, tmp_path / "run")
    flags = ["--tables", "steps", "--episodes-per-task", "2", "--workers", "2", "--max-steps", "60", "--execute", "8"]
    flags += ["--training-fraction", "0.34", "--timing-repeats", "2", "--probes"]
    child = subprocess.Popen(
        [sys.executable, "-m", "eva_lab.cli", "study", "--run", str(run), *flags],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    seen: list[str] = []
    reader = threading.Thread(target=lambda: seen.extend(child.stderr), daemon=True)
    reader.start()
    deadline = time.monotonic() + 300
    while not any("(2 workers)" in line for line in seen) and child.poll() is None and time.monotonic() < deadline:
        time.sleep(0.5)
    time.sleep(3)  # the workers are rolling out
    assert child.poll() is None, "".join(seen)
    os.killpg(child.pid, signal.SIGINT)
    assert child.wait(timeout=120) == 130
    reader.join(timeout=30)
    err = "".join(seen)
    assert "(2 workers)" in err and "Traceback" not in err and "KeyboardInterrupt" not in err, err
    assert "Exception ignored" not in err
    assert err.strip().splitlines()[-1] == "eva-lab study: interrupted; run the same command again to resume"
