"""Bad inputs of the measuring commands: ``eval``, ``probe ...``, ``report``, ``compare`` and the dispatcher.

Every case either fails before any work (flags, names, limits that follow from the run: H, the
evaluation frames, the episodes) or names the broken file and the command that remakes it.
Cases that break files work on ``paths.copy()``; the shared run is only read. ``probe
invariance --assert`` with a checkpoint missing exits 2 (nothing could be checked, like any
missing input); status 1 is kept for an invariance that was measured and found violated.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

from eva_lab.eval.compare import compare
from eva_lab.eval.request import EvalRequest
from eva_lab.eval.results import FORMAT as EVAL_FORMAT
from eva_lab.eval.results import result_name
from eva_lab.model.checkpoint import remove_checkpoint
from eva_lab.run import RunDir
from probes.common import FORMAT as PROBE_FORMAT
from reports.blocks import Report
from reports.inputs import figure
from tests.bad_inputs import Case, Paths

GARBAGE = '{"settings": {"format": "eva-lab/eval/v1", "checkp'
"""A truncated JSON file (a write cut short)."""

QUICK = ["--episodes-per-task", "1", "--max-steps", "1"]
"""An evaluation of one short episode (every eval case below fails before it starts)."""


def _eval(p: Paths, *extra: str, run: Path | None = None) -> list[str]:
    return ["eval", "--run", str(run or p.run), *QUICK, *extra]


def _copy_with(p: Paths, relative: str, content: str | bytes) -> Path:
    """A private copy of the run with ``relative`` overwritten by ``content``."""
    run = p.copy()
    target = run / relative
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_bytes(content if isinstance(content, bytes) else content.encode())
    return run


def _copied(p: Paths, relative: str) -> str:
    """The path ``relative`` will have in the copy (``Paths.copy`` puts it at ``tmp/run``)."""
    return str(p.tmp / "run" / relative)


QUICK_RESULT = "eval/" + result_name("stage3", "refined", 3, 8, max_steps=1, episodes_per_task=1)


def _other_result() -> str:
    """A result of 5 episodes per task under the name of the one-episode evaluation (as older names allowed)."""
    settings = {"format": EVAL_FORMAT, "checkpoint": "stage3", "mode": "refined", "steps": 3, "execute": 8}
    return json.dumps({"settings": {"episodes_per_task": 5, **settings, "rounds": 1}, "episodes": []})


def _contradicting_config(p: Paths) -> list[str]:
    run = p.copy()
    config = json.loads((run / "config.json").read_text())
    config["policy"]["dim"] = 48
    (run / "config.json").write_text(json.dumps(config))
    return _eval(p, run=run)


def _without(p: Paths, checkpoint: str) -> Path:
    run = p.copy()
    remove_checkpoint(RunDir(run).checkpoint(checkpoint))
    return run


def _probe_json(p: Paths, probe: str, **fields) -> list[str]:
    text = json.dumps({"format": PROBE_FORMAT, "probe": probe, **fields})
    return ["report", "--run", str(_copy_with(p, f"probes/{probe}.json", text))]


def _linked_figure(p: Paths) -> list[str]:
    argv = _probe_json(p, "heatmap", figure="heatmap.png")
    link = p.tmp / "run" / "probes" / "heatmap.png"
    link.unlink(missing_ok=True)
    os.symlink("/etc/passwd", link)
    return argv


def _linked_folder(p: Paths, folder: str) -> Path:
    """A copy of the run whose ``folder`` is a link to a folder outside it."""
    run, elsewhere = p.copy(), p.tmp / "elsewhere"
    elsewhere.mkdir()
    shutil.rmtree(run / folder, ignore_errors=True)
    os.symlink(elsewhere, run / folder)
    return run


def _not_a_png(p: Paths) -> None:
    run = RunDir(_copy_with(p, "probes/heatmap.png", "<html>not an image</html>"))
    figure(Report(run), run.probe_figure("heatmap"), "caption", "eva-lab probe heatmap --run R")


def _file(p: Paths, name: str, text: str) -> Path:
    path = p.tmp / name
    path.write_text(text)
    return path


def _eval_file(p: Paths, name: str) -> Path:
    episodes = [{"task": "reach-v3", "seed": 1_000_000, "success": True}]
    settings = {"format": EVAL_FORMAT, "checkpoint": "stage3", "mode": "refined", "steps": 3, "execute": 8}
    return _file(p, name, json.dumps({"settings": {**settings, "rounds": 1}, "episodes": episodes}))


def _tyro(case_id: str, names: tuple[str, ...], argv) -> Case:
    """A flag tyro rejects itself (its usage box spans several lines)."""
    return Case(case_id, names=names, argv=argv, one_line=False)


CASES = [
    # -- the dispatcher -----------------------------------------------------------------------
    Case("cli-unknown-command", names=("'evaluate'", "expected one of", "eval"), argv=lambda p: ["evaluate"]),
    Case(
        "cli-run-missing-folder",
        names=lambda p: (str(p.tmp / "nowhere"), "does not exist"),
        argv=lambda p: _eval(p, run=p.tmp / "nowhere"),
    ),
    Case(
        "cli-run-is-a-file",
        names=lambda p: (str(p.run / "config.json"), "is a file"),
        argv=lambda p: ["report", "--run", str(p.run / "config.json")],
    ),
    Case(
        "cli-report-run-missing-folder",
        names=lambda p: (str(p.tmp / "nowhere"), "does not exist"),
        argv=lambda p: ["report", "--run", str(p.tmp / "nowhere")],
    ),
    _tyro("cli-probe-unknown", ("bogus",), lambda p: ["probe", "bogus", "--run", str(p.run)]),
    # -- eval: names and specs ----------------------------------------------------------------
    Case(
        "eval-checkpoint-escapes",
        names=("'../../x/stage3'", "path separators"),
        argv=lambda p: _eval(p, "--checkpoint", "../../x/stage3"),
    ),
    Case(
        "eval-checkpoint-missing",
        names=("stage9.safetensors", "train it first", "stage3"),
        argv=lambda p: _eval(p, "--checkpoint", "stage9"),
    ),
    Case(
        "eval-checkpoint-bad-variant",
        names=("'bogus'", "no-future"),
        argv=lambda p: _eval(p, "--checkpoint", "stage3:bogus"),
    ),
    Case(
        "eval-checkpoint-bad-stage",
        names=("'stage7:no-future'", "stage<1|2|3>"),
        argv=lambda p: _eval(p, "--checkpoint", "stage7:no-future"),
    ),
    Case(
        "eval-imagine-with-escapes", names=("imagine_with", "'../x'"), argv=lambda p: _eval(p, "--imagine-with", "../x")
    ),
    Case("eval-checkpoint-api-escapes", names=("'a/b'",), call=lambda p: EvalRequest(checkpoint="a/b")),
    # -- eval: numbers, choices, device -------------------------------------------------------
    _tyro("eval-mode-bogus", ("'bogus'", "--mode"), lambda p: _eval(p, "--mode", "bogus")),
    _tyro("eval-split-train", ("'train'", "--split"), lambda p: _eval(p, "--split", "train")),
    Case(
        "eval-episodes-zero", names=("episodes_per_task", "got 0"), argv=lambda p: _eval(p, "--episodes-per-task", "0")
    ),
    Case(
        "eval-episodes-beyond-the-starts",
        names=("episodes_per_task must be an integer from 1 to 1000000", "2000000"),
        argv=lambda p: _eval(p, "--episodes-per-task", "2000000"),
    ),
    Case("eval-execute-zero", names=("execute", "got 0"), argv=lambda p: _eval(p, "--execute", "0")),
    Case("eval-execute-above-horizon", names=("K=99", "H=8"), argv=lambda p: _eval(p, "--execute", "99")),
    Case("eval-steps-negative", names=("steps", "got -1"), argv=lambda p: _eval(p, "--euler-steps", "-1")),
    Case("eval-rounds-zero", names=("rounds", "got 0"), argv=lambda p: _eval(p, "--rounds", "0")),
    Case(
        "eval-rounds-huge",
        names=("rounds must be an integer from 1 to 100 (MAX_ROUNDS)", "1000000000000"),
        argv=lambda p: _eval(p, "--rounds", "1000000000000"),
    ),
    Case(
        "eval-steps-huge",
        names=("steps must be an integer from 0 to 1000 (MAX_EULER_STEPS", "99999999999"),
        argv=lambda p: _eval(p, "--euler-steps", "99999999999"),
    ),
    Case(
        "eval-max-steps-huge",
        names=("max_steps must be an integer from 1 to 100000 (MAX_EPISODE_STEPS", "10000000"),
        argv=lambda p: ["eval", "--run", str(p.run), "--episodes-per-task", "1", "--max-steps", "10000000"],
    ),
    Case(
        "eval-workers-huge",
        names=("workers must be an integer from 1 to 1024 (MAX_WORKERS)", "100000"),
        argv=lambda p: _eval(p, "--workers", "100000"),
    ),
    Case("eval-workers-zero", names=("workers", "got 0"), argv=lambda p: _eval(p, "--workers", "0")),
    Case(
        "eval-workers-above-episodes",
        names=("workers must be at most the 1 episode", "got 3"),
        argv=lambda p: _eval(p, "--workers", "3"),
    ),
    Case("eval-max-steps-zero", names=("max_steps", "got 0"), argv=lambda p: _eval(p, "--max-steps", "0")),
    Case("eval-device-bogus", names=("'bogus'", "torch device"), argv=lambda p: _eval(p, "--device", "bogus")),
    Case("eval-unknown-task", names=("'bogus-v3'",), argv=lambda p: _eval(p, "--tasks", "bogus-v3")),
    Case(
        "eval-suite-and-tasks",
        names=("not both",),
        argv=lambda p: _eval(p, "--suite", "mt10", "--tasks", "reach-v3"),
    ),
    Case("eval-more-videos-than-episodes", names=("videos", "2"), argv=lambda p: _eval(p, "--videos", "2")),
    Case(
        "eval-video-size-tiny", names=("video_size", "4"), argv=lambda p: _eval(p, "--videos", "1", "--video-size", "4")
    ),
    # -- eval: files that contradict or are broken --------------------------------------------
    Case(
        "eval-config-contradicts-checkpoint",
        names=("policy.dim", "config.json", "48"),
        argv=_contradicting_config,
    ),
    Case(
        "eval-config-garbage",
        names=lambda p: (_copied(p, "config.json"),),
        argv=lambda p: _eval(p, run=_copy_with(p, "config.json", "{not json")),
    ),
    Case(
        "eval-result-garbage",
        names=lambda p: (_copied(p, QUICK_RESULT), "not valid JSON", "rerun"),
        argv=lambda p: _eval(p, run=_copy_with(p, QUICK_RESULT, GARBAGE)),
    ),
    Case(
        "eval-result-of-other-settings",
        names=lambda p: (_copied(p, QUICK_RESULT), "other settings", "episodes_per_task: stored 5, asked 1"),
        argv=lambda p: _eval(p, run=_copy_with(p, QUICK_RESULT, _other_result())),
    ),
    Case(
        "eval-result-non-finite",
        names=lambda p: (_copied(p, QUICK_RESULT), "non-finite number NaN", "damaged"),
        argv=lambda p: _eval(p, run=_copy_with(p, QUICK_RESULT, _other_result().replace("5", "NaN", 1))),
    ),
    Case(
        "eval-config-duplicate-key",
        names=lambda p: (_copied(p, "config.json"), "names the key 'name' twice"),
        argv=lambda p: _eval(p, run=_copy_with(p, "config.json", '{"name": "tiny", "name": "small"}')),
    ),
    Case(
        "eval-result-not-a-result",
        names=lambda p: (_copied(p, QUICK_RESULT), "not an eva-lab evaluation result"),
        argv=lambda p: _eval(p, run=_copy_with(p, QUICK_RESULT, "[1, 2, 3]")),
    ),
    Case(
        "eval-compare-not-a-result",
        names=lambda p: (str(p.tmp / "notes.json"), "not an eva-lab evaluation result"),
        call=lambda p: compare(_eval_file(p, "a.json"), _file(p, "notes.json", '{"settings": {"format": "x"}}')),
    ),
    Case(
        "eval-compare-garbage",
        names=lambda p: (str(p.tmp / "b.json"), "not valid JSON"),
        call=lambda p: compare(_eval_file(p, "a.json"), _file(p, "b.json", GARBAGE)),
    ),
    Case(
        "eval-compare-missing-file",
        names=lambda p: (str(p.tmp / "none.json"), "does not exist"),
        call=lambda p: compare(_eval_file(p, "a.json"), p.tmp / "none.json"),
    ),
    # -- probes -------------------------------------------------------------------------------
    Case(
        "probe-invariance-assert-checkpoint-missing",
        names=("--assert", "stage1 is missing"),
        argv=lambda p: ["probe", "invariance", "--run", str(_without(p, "stage1")), "--assert"],
    ),
    Case(
        "probe-invariance-checkpoint-escapes",
        names=("'../x'", "path separators"),
        argv=lambda p: ["probe", "invariance", "--run", str(p.run), "--checkpoints", "stage1", "../x"],
    ),
    Case(
        "probe-invariance-damaged-checkpoint",
        names=lambda p: (_copied(p, "checkpoints/stage2.safetensors"),),
        argv=lambda p: [
            "probe",
            "invariance",
            "--run",
            str(_copy_with(p, "checkpoints/stage2.safetensors", b"\x00" * 64)),
            "--checkpoints",
            "stage2",
        ],
    ),
    Case(
        "probe-invariance-seed-negative",
        names=("seed", "got -1"),
        argv=lambda p: ["probe", "invariance", "--run", str(p.run), "--seed", "-1"],
    ),
    Case(
        "probe-heatmap-frames-zero",
        names=("frames", "got 0"),
        argv=lambda p: ["probe", "heatmap", "--run", str(p.run), "--frames", "0"],
    ),
    Case(
        "probe-heatmap-frames-beyond-the-run",
        names=("evaluation frames", "got 100000"),
        argv=lambda p: ["probe", "heatmap", "--run", str(p.run), "--frames", "100000"],
    ),
    Case(
        "probe-heatmap-stage-escapes",
        names=("stage2", "'/etc/x'"),
        argv=lambda p: ["probe", "heatmap", "--run", str(p.run), "--stage2", "/etc/x"],
    ),
    Case(
        "probe-fidelity-max-frames-zero",
        names=("max_frames", "got 0"),
        argv=lambda p: ["probe", "fidelity", "--run", str(p.run), "--max-frames", "0"],
    ),
    Case(
        "probe-fidelity-examples-beyond-the-pairs",
        names=("examples must be at most the 4", "got 9"),
        argv=lambda p: ["probe", "fidelity", "--run", str(p.run), "--max-frames", "4", "--examples", "9"],
    ),
    _tyro(
        "probe-ablate-tables-bogus",
        ("'bogus'", "--tables"),
        lambda p: ["probe", "ablate", "--run", str(p.run), "--tables", "bogus"],
    ),
    Case(
        "probe-ablate-episodes-zero",
        names=("episodes_per_task", "got 0"),
        argv=lambda p: ["probe", "ablate", "--run", str(p.run), "--episodes-per-task", "0"],
    ),
    Case(
        "probe-ablate-timing-repeats-zero",
        names=("timing_repeats", "got 0"),
        argv=lambda p: ["probe", "ablate", "--run", str(p.run), "--tables", "steps", "--timing-repeats", "0"],
    ),
    Case(
        "probe-ablate-training-steps-zero",
        names=("steps", "got 0"),
        argv=lambda p: ["probe", "ablate", "--run", str(p.run), "--train-steps", "0"],
    ),
    Case(
        "probe-ablate-execute-above-horizon",
        names=("K=99", "H=8"),
        argv=lambda p: ["probe", "ablate", "--run", str(p.run), "--execute", "99"],
    ),
    Case(
        "probe-ablate-workers-above-episodes",
        names=("workers must be at most the 1 episode",),
        argv=lambda p: ["probe", "ablate", "--run", str(p.run), "--episodes-per-task", "1", "--workers", "2"],
    ),
    Case(
        "probe-ablate-device-bogus",
        names=("'bogus'", "torch device"),
        argv=lambda p: ["probe", "ablate", "--run", str(p.run), "--device", "bogus"],
    ),
    Case(
        "probe-ablate-json-garbage",
        names=lambda p: (_copied(p, "probes/ablate.json"), "not valid JSON"),
        argv=lambda p: ["probe", "ablate", "--run", str(_copy_with(p, "probes/ablate.json", GARBAGE))],
    ),
    Case(
        "probe-ablate-json-not-a-result",
        names=lambda p: (_copied(p, "probes/ablate.json"), "not an ablation result", "eval/ are reused"),
        argv=lambda p: ["probe", "ablate", "--run", str(_copy_with(p, "probes/ablate.json", '{"tables": []}'))],
    ),
    # -- report -------------------------------------------------------------------------------
    Case(
        "report-eval-json-garbage",
        names=lambda p: (_copied(p, "eval/stage3_refined_s3_k8.json"), "not valid JSON"),
        argv=lambda p: ["report", "--run", str(_copy_with(p, "eval/stage3_refined_s3_k8.json", GARBAGE))],
    ),
    Case(
        "report-eval-json-not-a-result",
        names=lambda p: (_copied(p, "eval/notes.json"), "not an eva-lab evaluation result"),
        argv=lambda p: ["report", "--run", str(_copy_with(p, "eval/notes.json", '{"settings": 1}'))],
    ),
    Case(
        "report-probe-json-garbage",
        names=lambda p: (_copied(p, "probes/invariance.json"), "not valid JSON"),
        argv=lambda p: ["report", "--run", str(_copy_with(p, "probes/invariance.json", '{"format": '))],
    ),
    Case(
        "report-probe-json-of-another-probe",
        names=lambda p: (_copied(p, "probes/invariance.json"), "not a result of the invariance probe"),
        argv=lambda p: ["report", "--run", str(_copy_with(p, "probes/invariance.json", '{"probe": "heatmap"}'))],
    ),
    Case(
        "report-probe-json-field-missing",
        names=lambda p: (_copied(p, "probes/invariance.json"), "'frames'", "eva-lab probe invariance"),
        argv=lambda p: _probe_json(p, "invariance"),
    ),
    Case(
        "report-figure-absolute-path",
        names=lambda p: (_copied(p, "probes/heatmap.json"), "'/etc/passwd'"),
        argv=lambda p: _probe_json(p, "heatmap", figure="/etc/passwd"),
    ),
    Case(
        "report-figure-outside-probes",
        names=lambda p: (_copied(p, "probes/fidelity.json"), "'../config.json'"),
        argv=lambda p: _probe_json(p, "fidelity", figure="../config.json"),
    ),
    Case(
        "report-figure-link-leaves-probes",
        names=("/etc/passwd", "outside"),
        argv=_linked_figure,
    ),
    Case(
        "report-probes-folder-links-outside",
        names=lambda p: (_copied(p, "probes"), "outside the run"),
        argv=lambda p: ["report", "--run", str(_linked_folder(p, "probes"))],
    ),
    *[
        Case(
            f"{folder}-folder-links-outside",
            names=lambda p, folder=folder: (_copied(p, folder), "outside the run"),
            argv=lambda p, folder=folder, argv=argv: [*argv[:2], str(_linked_folder(p, folder)), *argv[2:]],
        )
        for folder, argv in (
            ("checkpoints", ["train", "--run", "--stage", "3"]),
            ("features", ["encode", "--run"]),
            ("heldout", ["collect", "--run", "--tasks", "reach-v3", "--episodes-per-task", "1", "--held-out"]),
            ("onpolicy", ["collect", "--run", "--on-policy", "stage3", "--episodes-per-task", "1"]),
        )
    ],
    Case(
        "eval-folder-links-outside",
        names=lambda p: (_copied(p, "eval"), "outside the run"),
        argv=lambda p: _eval(p, run=_linked_folder(p, "eval")),
    ),
    Case(
        "report-figure-not-a-png",
        names=lambda p: (_copied(p, "probes/heatmap.png"), "not a PNG"),
        call=_not_a_png,
    ),
    Case(
        "eval-stage1-checkpoint",
        names=("'stage1'", "Stage 1", "Stage 2 or Stage 3"),
        argv=lambda p: _eval(p, "--checkpoint", "stage1", "--mode", "proposal"),
    ),
]
