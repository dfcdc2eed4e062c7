"""Where a result came from: the processor is named by its model, not by its architecture."""

from __future__ import annotations

import builtins
import io
import os
import subprocess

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


def test_a_result_is_marked_dirty_for_a_changed_source_file_but_not_for_edited_documentation(tmp_path):
    def git(*args: str) -> None:
        subprocess.run(["git", *args], cwd=tmp_path, check=True, capture_output=True)

    git("init", "-q")
    (tmp_path / "docs").mkdir()
    for name in ("code.py", "README.md", "docs/guide.txt"):
        (tmp_path / name).write_text("one\n")
    git("add", ".")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "first")
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=tmp_path, capture_output=True, text=True).stdout.strip()
    (tmp_path / "README.md").write_text("two\n")
    (tmp_path / "docs" / "guide.txt").write_text("two\n")
    (tmp_path / "new.py").write_text("untracked\n")
    assert provenance.git_commit(tmp_path / "docs") == head
    (tmp_path / "code.py").write_text("two\n")
    assert provenance.git_commit(tmp_path / "docs") == head + "+dirty"
    assert provenance.git_commit(tmp_path / "missing") == "unknown"
