"""Where a result came from: the processor is named by its model, not by its architecture."""

from __future__ import annotations

import builtins
import io
import os

import torch

import eva_lab.provenance as provenance


def test_the_machine_is_named_by_the_processors_model_and_falls_back_to_its_architecture(monkeypatch):
    real_open = builtins.open
    cpuinfo = "processor\t: 0\nmodel name\t: AMD EPYC 7B13\nprocessor\t: 1\nmodel name\t: AMD EPYC 7B13\n"

    def fake_open(path, *args, **kwargs):
        return io.StringIO(cpuinfo) if str(path) == "/proc/cpuinfo" else real_open(path, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", fake_open)
    assert provenance.cpu_model() == "AMD EPYC 7B13"
    assert provenance.hardware().startswith(f"AMD EPYC 7B13, {os.cpu_count()} CPUs")
    assert provenance.device_name(torch.device("cpu")) == "cpu: AMD EPYC 7B13"
    cpuinfo = "processor\t: 0\n"  # no model name (some ARM machines)
    assert provenance.cpu_model() == (provenance.platform.processor() or provenance.platform.machine())
