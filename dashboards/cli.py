"""``eva-lab dashboard`` and ``eva-lab record`` (contributed through the eva_lab.commands entry points).

Thin wrappers: :func:`dashboards.app.start` serves the dashboard and
:func:`dashboards.recorder.record_rollouts` writes a recording; these functions parse, print and
wait (docs/architecture.md, "Commands and entry points").
"""

from __future__ import annotations

import ipaddress
import sys
import threading
from pathlib import Path
from typing import Literal

from eva_lab.futures import Future


def remote_binding_error(host: str, allow_remote: bool) -> str | None:
    """Why ``host`` may not be bound, or None: loopback always, anything else only with ``allow_remote``."""
    if allow_remote or host == "localhost":
        return None
    try:
        if ipaddress.ip_address(host).is_loopback:
            return None
    except ValueError:
        pass
    return f"--host {host} would serve the dashboard beyond this machine; pass --allow-remote as well to bind it anyway"


def start_lines(app, run: Path) -> list[str]:
    """What ``eva-lab dashboard`` prints once it serves: the URL, and the decoder's shortfall when it has one."""
    lines = [f"eva-lab dashboard: {app.url}  (run {run}, Ctrl-C to stop)"]
    if app.decoder_note is not None:
        lines.append(f"eva-lab dashboard: {app.decoder_note}")
    return lines


def dashboard(
    run: Path,
    task: str = "",
    start_seed: int = 1_000_000,
    host: str = "127.0.0.1",
    port: int = 8080,
    allow_remote: bool = False,
    record: Path | None = None,
    checkpoint: str = "",
    execute: int = 8,
    max_steps: int | None = None,
    device: str = "cpu",
    perturb: str = "",
    future: Future = "imagined",
    decoder_cache: Path | None = None,
) -> int:
    """Serve the live ω-EVA dashboard of run RUN in the browser (viser) and print its URL.

    Args:
        run: Run directory with a config, normalization.json and a stage2/stage3 checkpoint.
        task: Task to start on (default: the task of the run's first demonstration, else reach-v3).
        start_seed: Start seed of the first episode (default: the first evaluation start, eval_seed(0);
            demonstrations use seeds below it).
        host: Address to bind; loopback by default, anything else needs --allow-remote.
        port: Port to bind (0 picks a free one).
        allow_remote: Allow binding a non-loopback --host (anyone who can reach it can drive the robot).
        record: Also save what is watched (live decisions) to this rerun .rrd file.
        checkpoint: Checkpoint name (default: stage3, else stage2).
        execute: K, actions executed of each chunk before the next decision (at first; the dashboard changes it live).
        max_steps: Cut episodes after this many steps (default: the task's own limit).
        device: Torch device the agent runs on (cpu, cuda, cuda:1, ...).
        perturb: Start under the perturbation CATEGORY[:LEVEL] (camera, robot, language, light, background,
            noise, layout; level 1-3, default 1), as `eva-lab eval --perturb` applies it; the dashboard's
            Perturbation controls change it live.
        future: The future the refiner reads at first (see `eva-lab record --future`); the dashboard's
            "Refiner reads" control changes it live.
        decoder_cache: Root of the decoder cache whose decoder draws the imagined futures (overrides
            $EVA_LAB_DECODER_CACHE; default ~/.cache/eva-lab/decoders); a run's own decoder comes first.
    """
    error = remote_binding_error(host, allow_remote)
    if error is not None:
        print(f"eva-lab dashboard: {error}", file=sys.stderr)
        return 2
    from dashboards.app import start
    from eva_lab.loop import DecisionSettings

    settings, perturbation = DecisionSettings(execute=execute, future=future), perturb or None
    app = start(
        run, task, start_seed, host, port, record, checkpoint, settings, max_steps, device, perturbation, decoder_cache
    )
    try:
        for line in start_lines(app, run):
            print(line, flush=True)
        threading.Event().wait()
    except KeyboardInterrupt:
        pass
    finally:
        app.close()
    return 0


def record(
    run: Path,
    episodes: int = 1,
    out: Path = Path("recording.rrd"),
    task: str = "",
    start_seed: int = 1_000_000,
    checkpoint: str = "",
    execute: int = 8,
    euler_steps: int | None = None,
    chunk: Literal["refined", "proposal"] = "refined",
    rounds: int = 1,
    max_steps: int | None = None,
    device: str = "cpu",
    perturb: str = "",
    future: Future = "imagined",
    decoder_cache: Path | None = None,
    mp4: Path | None = None,
) -> int:
    """Roll out EPISODES episodes of run RUN and write the dashboard's streams to a rerun recording.

    Args:
        run: Run directory with a config, normalization.json and a stage2/stage3 checkpoint.
        episodes: Number of episodes, from start seeds START_SEED, START_SEED + 1, ...
        out: The .rrd file to write.
        task: Task (default: the task of the run's first demonstration, else reach-v3).
        start_seed: Start seed of the first episode (default: eval_seed(0), as `eva-lab eval` starts).
        checkpoint: Checkpoint name (default: stage3, else stage2).
        execute: K, actions executed of each chunk before the next decision.
        euler_steps: S, Euler steps of the proposal (default: the run's config).
        chunk: Execute the refined chunk or the Stage 2 proposal.
        rounds: Imagine -> refine rounds per decision.
        max_steps: Cut episodes after this many steps (default: the task's own limit).
        device: Torch device the agent runs on (cpu, cuda, cuda:1, ...).
        perturb: Roll out under the perturbation CATEGORY[:LEVEL] (camera, robot, language, light, background,
            noise, layout; level 1-3, default 1) exactly as `eva-lab eval --perturb` does: episode i from
            eval_seed(i) is that evaluation's episode i.
        future: The future the refiner reads: the world model's imagination (the paper), the proposal's true
            consequence from a branch of the simulator (oracle), the current features, the training
            demonstrations' mean future, or another decision's imagination (shuffled); all but imagined need
            one round of a refiner with a future branch.
        decoder_cache: Root of the decoder cache whose decoder draws the imagined futures (overrides
            $EVA_LAB_DECODER_CACHE; default ~/.cache/eva-lab/decoders); a run's own decoder comes first.
        mp4: An existing folder that also receives every episode as TASK_SEED.mp4, drawn like `eva-lab eval
            --videos` (camera views, patch-norm map, decoded imagination beside the real frame H steps later).
    """
    from dashboards.recorder import record_rollouts
    from eva_lab.futures import check_executed_future
    from eva_lab.loop import DecisionSettings

    check_executed_future(future, chunk, rounds, mode_flag="chunk")  # as eval refuses it
    settings = DecisionSettings(
        mode=chunk, execute=execute, steps=euler_steps, rounds=rounds, refine=True, future=future
    )
    done = record_rollouts(
        run,
        out,
        episodes,
        task,
        start_seed,
        checkpoint,
        settings,
        max_steps,
        device,
        perturb or None,
        decoder_cache,
        mp4,
    )
    under = f" under {done.perturbation}" if done.perturbation else ""
    print(
        f"eva-lab record: {done.episodes} episode(s){under}, {done.decisions} decisions, "
        f"{done.successes} successful, refiner reading the {done.future} future -> {out}"
    )
    for video in done.videos:
        print(f"eva-lab record: wrote {video}")
    return 0
