"""The ``eva-lab`` command and ``eva-lab info`` (parameter counts as in paper Sec. 4.1)."""

from __future__ import annotations

import inspect
import json
import re
import subprocess
import sys
from importlib.metadata import EntryPoint
from pathlib import Path

import pytest

from eva_lab.cli import commands, main
from eva_lab.config import EvaConfig, preset
from eva_lab.model.summary import parameter_breakdown, parameter_report

PAPER_STAGE2, PAPER_STAGE3 = 0.8e9, 1.2e9
"""Paper Sec. 4.1: "approximately 0.8B" (Stage 2 stack) and "approximately 1.2B" (with the refiner)."""


def test_console_script_help_lists_the_commands():
    script = Path(sys.executable).with_name("eva-lab")
    assert script.exists(), "console script missing: run `.venv/bin/pip install -e . --no-deps -q`"
    result = subprocess.run([str(script), "--help"], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    for name in ("info", "train", "eval", "probe", "report", "demo"):
        assert f"  {name} " in result.stdout


def test_module_help_and_no_arguments_print_the_usage(capsys):
    result = subprocess.run(
        [sys.executable, "-m", "eva_lab.cli", "--help"], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0 and "usage: eva-lab COMMAND" in result.stdout
    assert main([]) == 0
    assert capsys.readouterr().out == result.stdout
    assert "eva_lab.model.summary:info" not in result.stdout  # what a command does, not where it lives
    assert "info" in commands()


def _loaded_lines(name: str) -> dict[str, str]:
    """The reference: each command's (or sub-command's) first docstring line, from the imported object."""
    from eva_lab.cli import member

    target = commands()[name].load()
    group = isinstance(target, dict)
    members = [(sub, member(name, sub, f)) for sub, f in target.items()] if group else [(None, target)]
    return {" ".join(filter(None, (name, sub))): inspect.getdoc(f).splitlines()[0] for sub, f in members}


def test_a_named_probe_loads_alone_and_the_groups_help_loads_every_probe():
    script = (
        "import sys\n"
        "from eva_lab.cli import main\n"
        "try:\n"
        "    main(['probe', *sys.argv[1:], '--help'])\n"
        "except SystemExit:\n"
        "    pass\n"
        "print([m in sys.modules for m in ('probes.dream', 'probes.onpolicy')])\n"
    )
    for args, loaded in ((["heatmap"], False), ([], True)):
        result = subprocess.run([sys.executable, "-c", script, *args], capture_output=True, text=True, timeout=300)
        assert result.returncode == 0, result.stderr
        assert result.stdout.splitlines()[-1] == str([loaded, loaded])


def test_help_gives_each_command_its_docstrings_first_line_grouped_in_the_users_order():
    from eva_lab.usage import GROUPS, OTHER, describe, usage

    available = commands()
    page = usage(available)
    groups = [line[:-1] for line in page.splitlines() if line and not line.startswith((" ", "usage", "Run "))]
    assert groups == [group for group, names in GROUPS if any(name in available for name in names)]
    assert OTHER not in groups  # every command of the project has its step
    for name in available:
        lines = describe(available[name])
        assert lines == _loaded_lines(name)  # read from the source without importing = the imported docstring
        for command, line in lines.items():
            assert line.endswith((".", "?")), f"{command}: the first docstring line is not a whole sentence"
            assert f"  {command:<18} {line}" in page


def test_help_imports_no_command_module():
    code = (
        "import sys; from eva_lab.cli import main; main(['--help']); "
        "print(sorted(m for m in ('torch', 'probes.cli', 'mujoco', 'tyro') if m in sys.modules))"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.splitlines()[-1] == "[]"


def test_another_packages_command_is_listed_under_other_with_its_docstring(monkeypatch, capsys):
    import eva_lab.cli
    from eva_lab.cli import GROUP

    mine = EntryPoint(name="mine", value="json:dumps", group=GROUP)
    monkeypatch.setattr(eva_lab.cli, "commands", lambda: {"mine": mine, "info": commands()["info"]})
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert out.index("start:") < out.index("other:")
    assert f"  {'mine':<18} {inspect.getdoc(json.dumps).splitlines()[0]}" in out.split("other:")[1]


def test_unknown_command_exits_2_with_one_line_naming_the_known_ones(capsys):
    import eva_lab.cli

    assert main(["nope"]) == 2
    err = capsys.readouterr().err
    assert re.fullmatch(r"eva-lab: unknown command 'nope'; expected one of: .*info.*\n", err)
    with pytest.raises(eva_lab.cli.UnknownCommand, match="'nope'"):  # the library call raises a ValueError
        eva_lab.cli.run("nope", [])


def _info_json(capsys, name: str) -> dict:
    assert main(["info", "--preset", name, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_info_json_adds_up(capsys):
    out = _info_json(capsys, "tiny")
    assert out["preset"] == "tiny" and EvaConfig.from_dict(out["config"]) == preset("tiny")
    params = out["params"]
    assert params["stage2_total"] == params["vision_encoder"] + params["world_model"] + params["policy"]
    assert params["stage3_total"] == params["stage2_total"] + params["refiner"]
    assert out["trainable"]["vision_encoder"] == 0
    assert out["trainable"]["stage3"] == params["refiner"] == out["trainable"]["refiner"]
    assert out["trainable"]["stage2"] == params["world_model"] + params["policy"]
    assert "text encoder excluded" in out["counting"]


def test_per_part_and_per_block_counts_add_up():
    config = preset("tiny")
    modules = parameter_report(config)["modules"]
    for name, depth in (
        ("world_model", config.world_model.depth),
        ("policy", config.policy.depth),
        ("refiner", config.refiner.depth),
    ):
        report = modules[name]
        assert sum(report["parts"].values()) == report["total"]
        assert len(report["blocks"]) == depth
        assert sum(b["total"] for b in report["blocks"]) == report["parts"]["blocks"]
        for block in report["blocks"]:
            assert sum(block["parts"].values()) == block["total"]
    blocks = modules["world_model"]["blocks"]
    # The last world-model block's action branch is context-only (norm + K/V projection).
    assert blocks[-1]["parts"]["branches.action"] < blocks[0]["parts"]["branches.action"]
    assert modules["vision_encoder"]["name"] == "efficientnet-lite0"


def test_paper_preset_matches_the_papers_parameter_counts():
    params = parameter_breakdown(preset("paper"))
    assert abs(params["stage2_total"] / PAPER_STAGE2 - 1) <= 0.15, params
    assert abs(params["stage3_total"] / PAPER_STAGE3 - 1) <= 0.15, params
    # DINOv3 ViT-S/16: about 21.6M parameters (the "21M" of the DINOv3 model card).
    assert 21_000_000 < params["vision_encoder"] < 22_000_000


def test_info_table_and_bad_preset(capsys):
    assert main(["info", "--preset", "tiny"]) == 0
    out = capsys.readouterr().out
    totals = parameter_breakdown(preset("tiny"))
    assert "stage3_total" in out and f"{totals['stage3_total']:,}" in out
    assert main(["info", "--preset", "huge"]) == 2
    assert "unknown preset 'huge'" in capsys.readouterr().err


def test_a_command_that_rejects_its_input_exits_2_with_one_line(tmp_path, capsys, monkeypatch):
    import eva_lab.cli

    assert main(["eval", "--run", str(tmp_path / "none"), "--episodes-per-task", "1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"eva-lab eval: run directory {tmp_path / 'none'} does not exist") and err.count("\n") == 1
    assert main(["eval", "--run", str(tmp_path), "--episodes-per-task", "1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("eva-lab eval: no checkpoint at ") and "holds none" in err and err.count("\n") == 1

    def missing_file(name, args):
        raise FileNotFoundError(f"{tmp_path / 'demos.h5'} does not exist")

    monkeypatch.setattr(eva_lab.cli, "run", missing_file)
    assert main(["collect", "--run", str(tmp_path)]) == 2
    assert capsys.readouterr().err == f"eva-lab collect: {tmp_path / 'demos.h5'} does not exist\n"
