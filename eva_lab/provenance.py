"""Where a result came from: the source commit and the hardware (docs/architecture.md, "Measurement rules")."""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path

import torch

PROSE = (":(top,exclude)docs", ":(top,exclude,glob)**/*.md")
"""Paths whose edits cannot change a result (the documentation), left out of the ``+dirty`` check."""


def git_commit(source: Path | None = None) -> str:
    """``git rev-parse HEAD`` of the eva-lab source tree (or of ``source``'s repository), ``+dirty`` when a tracked
    file other than the documentation (:data:`PROSE`) has uncommitted changes; ``"unknown"`` outside git."""
    here = Path(__file__).resolve().parent if source is None else Path(source)
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
        status = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no", "--", ":(top)", *PROSE],
            cwd=here,
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return (head + ("+dirty" if status.strip() else "")) if head else "unknown"


def cpu_model() -> str:
    """The processor's model name (``model name`` of /proc/cpuinfo, e.g. "AMD EPYC"), else its architecture.

    Two machines of one architecture train about 3x apart, so a timing names the model, not ``x86_64``."""
    try:
        with open("/proc/cpuinfo") as f:
            names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
    except OSError:
        names = []
    return names[0] if names else platform.processor() or platform.machine()


def hardware() -> str:
    """The machine in words: the processor's model, CPU count, and the CUDA device when one is visible."""
    text = f"{cpu_model()}, {os.cpu_count()} CPUs"
    return text + (f", {torch.cuda.get_device_name()}" if torch.cuda.is_available() else "")


def device_name(device: torch.device) -> str:
    """Named hardware of one device for a timing (docs/architecture.md, "Measurement rules")."""
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"cpu: {cpu_model()}"
