"""Where a result came from: the source commit and the hardware (docs/architecture.md, "Measurement rules")."""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path

import torch


def git_commit() -> str:
    """``git rev-parse HEAD`` of the eva-lab source tree (``+dirty`` with uncommitted changes), else ``"unknown"``."""
    here = Path(__file__).resolve().parent
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
        status = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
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
