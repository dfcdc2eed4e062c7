"""``eva-lab bench``: time one Envision-Verify-Act decision, naive versus fast path (paper Sec. 4.3).

The paper's Table "Proposal denoising steps" reports per-decision inference time; this command
measures the same quantity for a random-initialised model of a preset, per phase, as medians
over repeated decisions after warm-up (docs/architecture.md, "Measurement rules"). Random weights time
the same arithmetic as trained ones.

:func:`benchmark_decision` measures and returns a :class:`BenchResult` (printing nothing);
:func:`bench`, the command, prints it as a table or one JSON object.
"""

from __future__ import annotations

import dataclasses
import json as jsonlib
import statistics
from dataclasses import dataclass
from typing import Any, Literal

import torch

from eva_lab.config import EvaConfig
from eva_lab.config import preset as load_preset
from eva_lab.model.eva import PHASES, Decision, Eva
from eva_lab.provenance import device_name
from eva_lab.validate import device as check_device
from eva_lab.validate import non_negative_int, positive_int

ACTION_TOLERANCE = 1e-5
"""Largest |fast - naive| difference of the executed actions still counted as the same actions."""

MEMORY_HEADROOM = 1.5
"""Free memory needed per byte of parameters: weights plus activations and allocator slack."""


def _parameter_bytes(config: EvaConfig) -> int:
    """Bytes of float32 parameters of ``Eva(config)``, counted on the meta device (no allocation)."""
    with torch.device("meta"):
        model = Eva(config)
    return sum(p.numel() for p in model.parameters()) * 4


def _available_bytes(device: torch.device) -> int | None:
    if device.type == "cuda":
        return torch.cuda.mem_get_info(device)[0]
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def _inputs(
    config: EvaConfig, batch: int, device: torch.device, generator: torch.Generator
) -> tuple[torch.Tensor, ...]:
    """Random features, text with some padding, and one fixed initial noise for both paths."""
    vision, text, action = config.vision, config.text, config.action
    features = torch.randn(batch, vision.num_tokens, vision.feature_dim, generator=generator)
    tokens = torch.randn(batch, text.max_tokens, text.dim, generator=generator)
    mask = torch.arange(text.max_tokens)[None, :] < max(1, (2 * text.max_tokens) // 3)
    noise = torch.randn(batch, action.horizon, action.dim, generator=generator)
    return tuple(t.to(device) for t in (features, tokens, mask.expand(batch, -1).contiguous(), noise))


@dataclass(frozen=True)
class BenchResult:
    """One benchmark: the setting, per-phase medians of both paths and whether they agree."""

    preset: str
    parameters: int
    batch: int
    steps: int
    repeats: int
    warmup: int
    threads: int
    device: str
    torch: str
    naive_ms: dict[str, float]
    fast_ms: dict[str, float]
    speedup: float
    max_abs_diff: float
    same_actions: bool

    def to_dict(self) -> dict[str, Any]:
        """The result as the JSON object ``eva-lab bench --json`` prints (fields in this order)."""
        return dataclasses.asdict(self)


class NotEnoughMemory(RuntimeError):
    """The preset's model would not fit in the memory free on the device."""


def _medians(decisions: list[Decision]) -> dict[str, float]:
    return {phase: statistics.median(d.timings_ms[phase] for d in decisions) for phase in PHASES}


def _check_memory(preset: str, config: EvaConfig, device: torch.device) -> None:
    need, free = int(_parameter_bytes(config) * MEMORY_HEADROOM), _available_bytes(device)
    if free is not None and need > free:
        raise NotEnoughMemory(
            f"preset {preset!r} needs about {need / 2**30:.1f} GiB on {device} but only {free / 2**30:.1f} GiB is free"
        )


def _time_decisions(
    config: EvaConfig, device: torch.device, steps: int, batch: int, repeats: int, warmup: int, threads: int
) -> tuple[Eva, list[Decision], list[Decision]]:
    """Warm up, then alternate naive and fast decisions on one fixed input; torch threads restored after."""
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        generator = torch.Generator().manual_seed(0)
        torch.manual_seed(0)
        model = Eva(config).to(device).eval()
        features, text, mask, noise = _inputs(config, batch, device, generator)

        def decide(fast: bool) -> Decision:
            return model.act(features, text, mask, steps=steps, noise=noise, fast=fast)

        for _ in range(warmup):
            decide(False)
            decide(True)
        naive_runs, fast_runs = [], []
        for _ in range(repeats):
            naive_runs.append(decide(False))
            fast_runs.append(decide(True))
    finally:
        torch.set_num_threads(previous_threads)
    return model, naive_runs, fast_runs


def benchmark_decision(
    preset: str = "small",
    steps: int | None = None,
    batch: int = 1,
    repeats: int = 30,
    warmup: int = 5,
    threads: int = 1,
    device: str = "cpu",
) -> BenchResult:
    """Time one decision of a random-initialised ``preset`` model, naive versus fast path; prints nothing.

    ``steps`` is S (default: the preset's own). ``NotEnoughMemory`` if the model would not fit on
    ``device``; ``ValueError`` for a bad argument.
    """
    if steps is not None:
        non_negative_int("steps", steps)
    positive_int("batch", batch)
    positive_int("repeats", repeats)
    non_negative_int("warmup", warmup)
    positive_int("threads", threads)
    target = torch.device(check_device("device", device))
    config = load_preset(preset)
    steps = config.policy.euler_steps if steps is None else steps
    _check_memory(preset, config, target)
    model, naive_runs, fast_runs = _time_decisions(config, target, steps, batch, repeats, warmup, threads)
    naive_ms, fast_ms = _medians(naive_runs), _medians(fast_runs)
    max_abs_diff = float((naive_runs[-1].executed - fast_runs[-1].executed).abs().max())
    return BenchResult(
        preset=preset,
        parameters=sum(p.numel() for p in model.parameters()),
        batch=batch,
        steps=steps,
        repeats=repeats,
        warmup=warmup,
        threads=threads,
        device=device_name(target),
        torch=torch.__version__,
        naive_ms=naive_ms,
        fast_ms=fast_ms,
        speedup=naive_ms["total"] / fast_ms["total"],
        max_abs_diff=max_abs_diff,
        same_actions=max_abs_diff <= ACTION_TOLERANCE,
    )


def _print_table(result: BenchResult) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"eva-lab bench: one decision, preset {result.preset} (median ms over {result.repeats} runs)")
    table.add_column("phase")
    table.add_column("naive ms", justify="right")
    table.add_column("fast ms", justify="right")
    table.add_column("naive / fast", justify="right")
    for phase in PHASES:
        naive, fast = result.naive_ms[phase], result.fast_ms[phase]
        ratio = f"{naive / fast:.2f}x" if fast > 0 else "-"
        table.add_row(phase, f"{naive:.2f}", f"{fast:.2f}", ratio)
    console = Console()
    console.print(table)
    console.print(
        f"{result.parameters / 1e6:.2f}M parameters, batch {result.batch}, S={result.steps} Euler steps, "
        f"{result.threads} thread(s) on {result.device}; total speed-up {result.speedup:.2f}x"
    )
    verdict = "same actions" if result.same_actions else "DIFFERENT ACTIONS"
    console.print(
        f"fast vs naive, same noise: max |diff| = {result.max_abs_diff:.2e} ({verdict}, tolerance {ACTION_TOLERANCE:g})"
    )


def _print_train_table(result) -> None:
    from rich.console import Console
    from rich.table import Table

    title = f"eva-lab bench --train: Stage {result.stage} update, preset {result.preset} (ms per update)"
    table = Table(title=title)
    table.add_column("phase")
    table.add_column("ms", justify="right")
    table.add_column("share", justify="right")
    total = sum(v for k, v in result.phase_ms.items() if k != "python")
    for phase, ms in result.phase_ms.items():
        table.add_row(phase, f"{ms:.2f}", f"{ms / total:.0%}" if total > 0 else "-")
    console = Console()
    console.print(table)
    console.print(
        f"{result.samples_per_s:.1f} samples/s (median update {result.update_ms:.1f} ms, batch {result.batch}, "
        f"bf16 {result.bf16}), {result.trainable / 1e6:.2f}M of {result.parameters / 1e6:.2f}M parameters "
        f"trained, {result.threads} thread(s) on {result.device}; python is the part of the phases above "
        "that no operator accounts for"
    )


def _bench_training(preset: str, stage: int, repeats: int, warmup: int, threads: int, batch: int, json: bool) -> int:
    from eva_lab.train.profile import profile_training

    result = profile_training(stage, preset, repeats, warmup, threads, batch if batch > 1 else None)
    if json:
        print(jsonlib.dumps(result.to_dict()))
    else:
        _print_train_table(result)
    return 0


def bench(
    preset: Literal["tiny", "small", "paper"] = "small",
    euler_steps: int | None = None,
    batch: int = 1,
    repeats: int = 30,
    warmup: int = 5,
    threads: int = 1,
    json: bool = False,
    device: str = "cpu",
    train: bool = False,
    stage: Literal[1, 2, 3] = 1,
) -> int:
    """Time one ω-EVA decision per phase, naive path versus fast path (cached keys and values).

    With ``--train``: profile ``repeats`` training updates of ``--stage`` instead (samples/s and
    the time per phase: data, forward, backward, clip, optimizer and Python overhead), with
    the preset's training batch unless ``--batch`` is above 1; CPU only.

    The naive path runs two full world-model passes and recomputes K/V at each Euler step; the
    fast path runs the current branch once and caches its K/V.

    Builds a random-initialised model of the preset, runs warm-up decisions, then alternates
    naive and fast decisions and reports per-phase medians, the total speed-up and whether
    both paths give the same actions for the same noise. Exit status: 0 if they do, 1 if they
    do not, 2 if the model does not fit in memory.

    Args:
        preset: model size (tiny, small or paper; paper is ~1.2B parameters and slow on a CPU).
        euler_steps: S, Euler steps of the flow policy (default: the preset's own).
        batch: decisions computed together.
        repeats: timed decisions per path.
        warmup: untimed decisions per path first.
        threads: torch intra-op threads (torch.set_num_threads).
        json: print one JSON object instead of a table.
        device: torch device to run on (cpu, cuda, cuda:1, ...).
        train: profile training updates of ``stage`` instead of timing decisions.
        stage: the training stage ``--train`` profiles (1 world model, 2 policy, 3 refiner).
    """
    if train:
        return _bench_training(preset, stage, repeats, warmup, threads, batch, json)
    try:
        result = benchmark_decision(preset, euler_steps, batch, repeats, warmup, threads, device)
    except NotEnoughMemory as err:
        print(jsonlib.dumps({"preset": preset, "error": str(err)}) if json else f"eva-lab bench: {err}")
        return 2
    if json:
        print(jsonlib.dumps(result.to_dict()))
    else:
        _print_table(result)
    return 0 if result.same_actions else 1
