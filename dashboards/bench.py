"""Dashboard frame rate: decisions per second while a browser watches (a benchmark, not a test).

    .venv/bin/python -m dashboards.bench --preset small --execute 8

serves the dashboard on a free loopback port, opens it in headless Debian chromium (Playwright),
and times ``decisions`` single steps after ``warmup`` ones: each step is one full decision
(encode both views, propose, imagine, refine), K environment steps with their renders, the
with ``--consequence`` (its plot switched on) the consequence-error measurement, with ``--oracle``
(its plot switched on) the oracle's true consequence (the proposal's H steps in a branch of the
simulator, rendered and encoded), and the redraw sent to the browser; both plots are off by default,
as the dashboard starts. The phases are the model's (``current`` .. ``total``), ``encode``, ``execute`` (the K
steps, the render and encoding of o_{t+K} -- the next decision's input, whose time is that
decision's ``encode`` -- and, when on, the oracle's branch), ``measure`` (the consequence errors),
``step`` (the whole session step) and ``redraw`` (the rest of the dashboard step), all wall times,
and the CPU milliseconds of the dashboard's worker thread for the whole step (``worker_cpu``) and
for the redraw alone (``redraw_cpu``), which a loaded machine changes much less. Without
``--run`` it times a random-initialised model of ``--preset`` (random weights time the same
arithmetic as trained ones; the decoder is absent, as on a run without one). Prints one JSON
object: decisions/s, the median milliseconds per phase, the CPU seconds this process spent
per decision (torch, MuJoCo's software renderer and the server together), the CPU cores the
browser (chromium and its Playwright driver, a process of their own) used while stepping and for
``IDLE_S`` seconds before with no decision (software WebGL draws the page in a loop of its own, so
on a machine of few cores it takes CPU from the decisions whatever they send), the load average
before and after (the machine may be shared), the machine and the commit measured.

``--baseline FILE`` reads an earlier run's printed JSON and ``--write PATH`` writes both side by side,
phase by phase, as a generated Markdown page (docs/dashboard-speed.md):

    .venv/bin/python -m dashboards.bench --preset small --execute 8 > before.json   # at the old commit
    .venv/bin/python -m dashboards.bench --preset small --execute 8 --baseline before.json \
        --write docs/dashboard-speed.md
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from eva_lab.run import atomic_write_text
from eva_lab.validate import positive_int

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
"""Headless chromium with software WebGL and no network chatter."""

IDLE_S = 5.0
"""Seconds the browser's CPU is measured with no decision, before the timed steps (its own drawing loop)."""


def launch_chromium(playwright):
    """Debian chromium driven by Playwright (never a downloaded browser)."""
    if not Path(CHROMIUM).is_file():
        raise FileNotFoundError(
            f"no chromium at {CHROMIUM}; install Debian's package with `apt-get install -y chromium`"
        )
    return playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)


def cpu_name() -> str:
    """The processor's model name (from /proc/cpuinfo where there is one)."""
    try:
        with open("/proc/cpuinfo") as info:
            for line in info:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def commit_measured() -> str:
    """The short commit of the checkout this module runs from ("unknown" outside a git checkout)."""
    try:
        done = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=Path(__file__).resolve().parent, capture_output=True, text=True
        )
    except OSError:
        return "unknown"
    return done.stdout.strip() if done.returncode == 0 and done.stdout.strip() else "unknown"


def random_run(root: Path, preset: str = "small", seed: int = 0, views: tuple[str, ...] | None = None) -> Path:
    """A run directory holding a random-initialised Stage 3 ``Eva`` of ``preset`` (for timing and tests).

    ``views``: the camera views the model reads (None: the preset's). Writes ``config.json``,
    ``normalization.json`` (zero mean, unit-half spread per action dimension) and
    ``checkpoints/stage3.safetensors`` in the training checkpoint format.
    """
    from dataclasses import replace

    import torch

    from eva_lab.config import preset as load_preset
    from eva_lab.data.normalize import ActionNormalizer
    from eva_lab.model.checkpoint import save_checkpoint
    from eva_lab.model.eva import Eva
    from eva_lab.run import RunDir

    run = RunDir(Path(root))
    config = load_preset(preset)
    if views is not None:
        config = replace(config, vision=replace(config.vision, views=tuple(views)))
    config = run.ensure_config(config=config)
    ActionNormalizer(mean=np.zeros(config.action.dim), std=np.full(config.action.dim, 0.5)).save(run.normalization)
    torch.manual_seed(seed)
    save_checkpoint(
        run.checkpoint("stage3"), Eva(config), config, metadata={"stage": 3, "variant": "", "step": 0, "steps": 0}
    )
    return run.root


@dataclass(frozen=True)
class DashboardBench:
    """What :func:`bench` measured (see the module docstring); :meth:`to_dict` is the printed JSON."""

    decisions_per_s: float
    k: int
    oracle: bool
    model: str
    browser_clients: int
    process_cpu_s_per_decision: float
    load_average_1min: list[float]
    median_ms: dict[str, float]
    machine: dict[str, object]
    commit: str = "unknown"
    consequence: bool = False
    browser_cores: float | None = None
    browser_idle_cores: float | None = None

    def to_dict(self) -> dict:
        return asdict(self)


@contextmanager
def watching(app, browser: bool) -> Iterator[None]:
    """Inside the block a headless chromium tab shows ``app`` (nothing when ``browser`` is False)."""
    if not browser:
        yield
        return
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        chromium = launch_chromium(playwright)
        try:
            page = chromium.new_page(viewport={"width": 1400, "height": 900})
            page.goto(app.url)
            page.wait_for_selector("canvas", timeout=120_000)
            deadline = time.time() + 30
            while not app.server.get_clients() and time.time() < deadline:
                time.sleep(0.1)
            yield
        finally:
            chromium.close()


@dataclass
class _Timing:
    steps_ms: list[float] = field(default_factory=list)
    phases: dict[str, list[float]] = field(default_factory=dict)
    elapsed_s: float = 0.0
    cpu_s: float = 0.0
    browser_cpu_s: float | None = None
    load_before: float = 0.0


def descendants_cpu_s() -> float | None:
    """CPU seconds (user + system) spent so far by this process's living descendants: the browser and its driver.

    Read from Linux's ``/proc``; None where there is none.
    """
    proc = Path("/proc")
    if not (proc / str(os.getpid()) / "stat").is_file():
        return None
    parents: dict[int, int] = {}
    spent: dict[int, float] = {}
    for entry in proc.iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:  # it exited meanwhile
            continue
        pid = int(entry.name)
        parents[pid], spent[pid] = int(fields[1]), (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    total, frontier = 0.0, [os.getpid()]
    while frontier:
        children = [pid for pid, parent in parents.items() if parent in frontier]
        total += sum(spent[pid] for pid in children)
        frontier = children
    return total


@contextmanager
def redraw_cpu(app) -> Iterator[list[float]]:
    """Inside the block each redraw of ``app`` appends the CPU milliseconds its thread spent drawing."""
    spent: list[float] = []
    render = app.render

    def timed() -> None:
        start = time.thread_time()
        render()
        spent.append((time.thread_time() - start) * 1e3)

    app.render = timed
    try:
        yield spent
    finally:
        del app.render  # the class's method again


def time_steps(app, decisions: int, warmup: int) -> _Timing:
    """Time ``decisions`` single steps of ``app`` after ``warmup`` untimed ones (wall and the worker's CPU)."""
    timing = _Timing()
    worker_clock = app.worker.submit(lambda: time.pthread_getcpuclockid(threading.get_ident())).result()
    with redraw_cpu(app) as redraws:
        for i in range(warmup + decisions):
            if i == warmup:
                start, start_cpu, timing.load_before = time.perf_counter(), time.process_time(), os.getloadavg()[0]
                start_browser = descendants_cpu_s()
            tick, tick_cpu, drawn = time.perf_counter(), time.clock_gettime(worker_clock), len(redraws)
            record = app.advance()
            if record is None:  # the episode had ended and this tick started the next one
                record = app.advance()
            if i >= warmup:
                ms = (time.perf_counter() - tick) * 1e3
                timing.steps_ms.append(ms)
                phases = {
                    **record.timings_ms,
                    "redraw": ms - record.timings_ms["step"],
                    "worker_cpu": (time.clock_gettime(worker_clock) - tick_cpu) * 1e3,
                    "redraw_cpu": sum(redraws[drawn:]),
                }
                for name, phase_ms in phases.items():
                    timing.phases.setdefault(name, []).append(phase_ms)
    timing.elapsed_s, timing.cpu_s = time.perf_counter() - start, time.process_time() - start_cpu
    browser = descendants_cpu_s()
    if browser is not None and start_browser is not None:
        timing.browser_cpu_s = browser - start_browser
    return timing


def idle_cores(seconds: float = IDLE_S) -> float | None:
    """The CPU cores this process's descendants (the browser) use over ``seconds`` of no decision (None: unknown)."""
    before, start = descendants_cpu_s(), time.perf_counter()
    time.sleep(seconds)
    after = descendants_cpu_s()
    return None if before is None or after is None else (after - before) / (time.perf_counter() - start)


def bench(
    run: Path | None = None,
    preset: str = "small",
    task: str = "reach-v3",
    decisions: int = 40,
    warmup: int = 5,
    k: int = 8,
    browser: bool = True,
    oracle: bool = False,
    consequence: bool = False,
) -> DashboardBench:
    """Time ``decisions`` dashboard steps at execution prefix ``k`` (see the module docstring)."""
    import torch

    from dashboards.app import start
    from eva_lab.loop import DecisionSettings

    positive_int("decisions", decisions)
    model = str(run) if run is not None else f"random-init {preset}"
    with tempfile.TemporaryDirectory(prefix="eva-dashboard-bench-") as scratch:
        run = Path(run) if run is not None else random_run(Path(scratch) / preset, preset)
        app = start(run, task=task, port=0, settings=DecisionSettings(execute=k))
        app.decision.oracle.value = app.session.query_oracle = oracle
        app.decision.consequence.value = app.session.measure_consequence = consequence
        try:
            with watching(app, browser):
                idle = idle_cores() if browser else None
                timing = time_steps(app, decisions, warmup)
                clients = len(app.server.get_clients())
        finally:
            app.close()
    return DashboardBench(
        decisions_per_s=decisions / timing.elapsed_s,
        k=k,
        oracle=oracle,
        model=model,
        browser_clients=clients,
        process_cpu_s_per_decision=timing.cpu_s / decisions,
        load_average_1min=[timing.load_before, os.getloadavg()[0]],
        median_ms={
            "dashboard_step": statistics.median(timing.steps_ms),
            **{name: statistics.median(v) for name, v in timing.phases.items()},
        },
        machine={"cpu": cpu_name(), "torch_threads": torch.get_num_threads(), "cpus": os.cpu_count()},
        commit=commit_measured(),
        consequence=consequence,
        browser_cores=None if timing.browser_cpu_s is None or not browser else timing.browser_cpu_s / timing.elapsed_s,
        browser_idle_cores=idle,
    )


TARGET_DECISIONS_PER_S = 20.0
"""The dashboard's speed target with one browser tab watching (decisions per second at K = 8)."""

PHASES = {
    "dashboard_step": "the whole dashboard step",
    "step": "the session's step (decide, execute, measure)",
    "encode": "encoding o_t (timed when o_t was observed: the previous decision's execute)",
    "current": "c_t from the features",
    "proposal": "the Stage 2 proposal",
    "imagination": "imagining the proposal",
    "refinement": "the refiner",
    "total": "the model's decision",
    "execute": "K environment steps, rendering and encoding o_{t+K}, the oracle's branch when on",
    "measure": "the consequence errors of the executed prefix (when their plot is on)",
    "redraw": "the dashboard's redraw (what is sent to the browser)",
    "worker_cpu": "CPU of the dashboard's worker thread for the whole step (decision and redraw)",
    "redraw_cpu": "CPU of the worker thread drawing (the redraw alone)",
}
"""The phases of :func:`bench`'s medians, in the order the speed page lists them."""


def or_dash(value: float | None) -> str:
    """A measured value for the speed page, two decimals (a dash where it was not measured)."""
    return "–" if value is None else f"{value:.2f}"


def speed_page(after: dict, before: dict | None, command: str) -> str:
    """A Markdown page of ``after`` (a :meth:`DashboardBench.to_dict`) next to ``before``, phase by phase."""
    runs = ([("before", before)] if before is not None else []) + [("after", after)]
    head = " | ".join(f"{name} (`{run.get('commit', 'unknown')}`)" for name, run in runs)
    machine = after["machine"]
    rows = [
        "| decisions/s | " + " | ".join(f"{run['decisions_per_s']:.2f}" for _, run in runs) + " |",
        "| process CPU s per decision | "
        + " | ".join(f"{run['process_cpu_s_per_decision']:.3f}" for _, run in runs)
        + " |",
        "| CPU-bound decisions/s: 1 / process CPU s per decision (one unshared core) | "
        + " | ".join(f"{1 / run['process_cpu_s_per_decision']:.1f}" for _, run in runs)
        + " |",
        "| browser CPU while stepping, in cores: the chromium tab and its driver (CPU s / wall s) | "
        + " | ".join(or_dash(run.get("browser_cores")) for _, run in runs)
        + " |",
        f"| browser CPU with no decision ({IDLE_S:g} s before stepping), in cores | "
        + " | ".join(or_dash(run.get("browser_idle_cores")) for _, run in runs)
        + " |",
        "| load average (1 min), before -> after | "
        + " | ".join("{:.2f} -> {:.2f}".format(*run["load_average_1min"]) for _, run in runs)
        + " |",
    ]
    rows.append(
        "| redraw share of the dashboard step | "
        + " | ".join(
            f"{100 * run['median_ms']['redraw'] / run['median_ms']['dashboard_step']:.1f} %" for _, run in runs
        )
        + " |"
    )
    for phase, meaning in PHASES.items():
        cells = [f"{run['median_ms'][phase]:.1f}" if phase in run["median_ms"] else "–" for _, run in runs]
        rows.append(f"| {phase} ms: {meaning} | " + " | ".join(cells) + " |")
    return "\n".join(
        [
            "# Dashboard speed",
            "",
            f"Generated by `{command}`; do not edit by hand. Model: {after['model']}, K = {after['k']}, "
            f"consequence plot {'on' if after.get('consequence') else 'off'}, "
            f"oracle {'on' if after['oracle'] else 'off'}, {after['browser_clients']} headless chromium tab(s). "
            f"Machine: {machine['cpu']}, {machine['cpus']} CPUs, {machine['torch_threads']} torch thread(s), shared "
            "with other work (its load average is in the table): wall times of unchanged code differ with the load, "
            "so compare a phase's share of the step and the CPU seconds across columns. "
            f"Target: {TARGET_DECISIONS_PER_S:g} decisions/s.",
            "",
            "| median per decision | " + head + " |",
            "|---|" + "---|" * len(runs),
            *rows,
            "",
        ]
    )


def read_baseline(path: Path) -> dict:
    """An earlier run's printed JSON; ``ValueError`` naming the file when it is not one."""
    try:
        baseline = json.loads(Path(path).read_text())
    except (OSError, ValueError) as err:
        message = f"--baseline {path} is not a bench's printed JSON ({err}); expected `dashboards.bench` output"
        raise ValueError(message) from None
    if not isinstance(baseline, dict) or not {"decisions_per_s", "median_ms", "load_average_1min"} <= set(baseline):
        raise ValueError(
            f"--baseline {path} holds no decisions_per_s, median_ms and load_average_1min; "
            "expected `dashboards.bench` output"
        )
    return baseline


def main(
    run: Path | None = None,
    preset: str = "small",
    task: str = "reach-v3",
    decisions: int = 40,
    warmup: int = 5,
    execute: int = 8,
    browser: bool = True,
    oracle: bool = False,
    consequence: bool = False,
    baseline: Path | None = None,
    write: Path | None = None,
) -> int:
    """Measure the dashboard's decisions per second at K = ``execute`` and print them as JSON (``--consequence``,
    ``--oracle``: that plot switched on); ``--write PATH`` also writes them, next to ``--baseline FILE``'s, as a
    Markdown page."""
    try:
        before = read_baseline(baseline) if baseline is not None else None
    except ValueError as err:
        print(f"dashboards.bench: {err}", file=sys.stderr)
        return 2
    result = bench(run, preset, task, decisions, warmup, execute, browser, oracle, consequence).to_dict()
    print(json.dumps(result, indent=2))
    if write is not None:
        command = f"python -m dashboards.bench --preset {preset} --execute {execute}"
        command += (" --oracle" if oracle else "") + (" --consequence" if consequence else "")
        command += (f" --baseline {Path(baseline).name}" if baseline is not None else "") + f" --write {write}"
        atomic_write_text(Path(write), speed_page(result, before, command))
    return 0


if __name__ == "__main__":
    import tyro

    raise SystemExit(tyro.cli(main))
