"""Which training data makes the better policy: one checkpoint of other runs against the same checkpoint of a
baseline run, paired start by start, per training seed and pooled over the seeds.

Each run holds its own demonstrations (``eva-lab collect``, e.g. more episodes of a task with
``--task-episodes reach-v3=100``), trained with the same stages, steps and seeds as the baseline, and every
checkpoint evaluated by ``eva-lab eval`` with the same settings on the same split: so run and baseline meet on
the same seeded starts with the same flow noise (paper Sec. 3.6; docs/architecture.md, "Measurement rules"),
and the difference between them is the data's. Seed 0 is the checkpoint itself, seed j its ``-seed-j``
replicate (``eva-lab train --variant seed-j``), and run and baseline are paired seed by seed. The statistics are
:func:`eva_lab.eval.seeds.compare_seeds`': per seed the paired difference with the exact McNemar p, pooled the
hierarchical bootstrap over seeds, then starts (per task too). This module reads evaluation files; it trains and
evaluates nothing (``docs/case-study.sh`` runs those steps).

    python -m probes.run_compare --baseline runs/demo --run "reach x4=runs/fix-reach100" --split validation \\
        --out docs/case-study/data-validation
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from eva_lab.eval.results import result_name
from eva_lab.eval.seeds import compare_seeds
from eva_lab.run import RunDir, atomic_write_json, read_json
from eva_lab.stats.formatting import interval_text, p_text

EVALUATION = {"mode": "proposal", "steps": 5, "execute": 8, "max_steps": 200}
"""The demo's evaluation settings (``eva-lab demo``): the Stage 2 proposal, S = 5, K = 8, T = 200."""


def checkpoint_of(checkpoint: str, seed: int) -> str:
    """The checkpoint of training seed ``seed``: ``checkpoint`` for seed 0, ``checkpoint-seed-j`` for seed j."""
    return checkpoint if seed == 0 else f"{checkpoint}-seed-{seed}"


def evaluation_file(run: Path, checkpoint: str, seed: int, split: str) -> Path:
    """The evaluation of ``checkpoint``'s seed ``seed`` in ``run`` on ``split``; ``ValueError`` naming the command
    that writes it when it is missing."""
    name = result_name(checkpoint_of(checkpoint, seed), split=split, **EVALUATION)
    path = RunDir(run).eval_result(name)
    if not path.is_file():
        e = EVALUATION
        raise ValueError(
            f"{path} does not exist; evaluate it first: eva-lab eval --run {run} --checkpoint "
            f"{checkpoint_of(checkpoint, seed)} --mode {e['mode']} --split {split} --execute {e['execute']} "
            f"--max-steps {e['max_steps']}"
        )
    return path


def demonstrations(run: Path) -> dict[str, int]:
    """The training demonstrations of each task in ``run`` (its ``collect.json``); ``ValueError`` without one."""
    summary = RunDir(run).collect_summary
    if not summary.is_file():
        raise ValueError(f"{summary} does not exist; {run} is not a run with collected demonstrations")
    return {task: stats["episodes"] for task, stats in read_json(summary)["per_task"].items()}


def parse_runs(entries: Sequence[str]) -> dict[str, tuple[Path, str | None]]:
    """``LABEL=RUN`` or ``LABEL=RUN@CHECKPOINT`` entries as {label: (run, checkpoint or None)}; ``ValueError``
    naming a malformed or repeated entry."""
    runs: dict[str, tuple[Path, str | None]] = {}
    for entry in entries:
        label, sep, target = entry.partition("=")
        run, at, checkpoint = target.partition("@")
        if not sep or not label.strip() or not run or (at and not checkpoint):
            raise ValueError(
                f"--run {entry!r} is not LABEL=RUN or LABEL=RUN@CHECKPOINT, e.g. 'all x4=runs/more' or "
                "'raw features=runs/demo@stage2-raw-features'"
            )
        if label in runs:
            raise ValueError(f"--run names the label {label!r} twice; give each run its own label")
        runs[label] = (Path(run), checkpoint or None)
    return runs


def compare_runs(
    baseline: Path,
    runs: dict[str, tuple[Path, str | None]],
    checkpoint: str,
    seeds: Sequence[int],
    split: str,
    n_boot: int = 10_000,
) -> dict[str, Any]:
    """Every run's checkpoint (its own, else ``checkpoint``) against the baseline's ``checkpoint`` on ``split``,
    seed by seed and pooled (the module docstring); every file checked before any statistic is computed."""
    if not runs:
        raise ValueError("compare_runs needs at least one run to set against the baseline, got none")
    files = {
        label: [
            (evaluation_file(baseline, checkpoint, s, split), evaluation_file(run, own or checkpoint, s, split))
            for s in seeds
        ]
        for label, (run, own) in runs.items()
    }
    labels = [f"seed {s}" for s in seeds]
    result: dict[str, Any] = {
        "baseline": {"run": str(baseline), "demonstrations": demonstrations(baseline)},
        "settings": {"checkpoint": checkpoint, "seeds": list(seeds), "split": split, "n_boot": n_boot, **EVALUATION},
        "runs": {},
    }
    for label, pairs in files.items():
        comparison = compare_seeds(pairs, labels, n_boot=n_boot).to_dict()
        run, own = runs[label]
        entry = {"run": str(run), "checkpoint": own or checkpoint, "demonstrations": demonstrations(run)}
        result["runs"][label] = {**entry, **comparison}
    return result


def _demos_text(own: dict[str, int], baseline: dict[str, int]) -> str:
    """The run's demonstrations where they differ from the baseline's: ``reach-v3 100`` (or ``as the baseline``)."""
    changed = [f"{task.removesuffix('-v3')} {count}" for task, count in own.items() if baseline.get(task) != count]
    return ", ".join(changed) if changed else "as the baseline"


def markdown_table(result: dict[str, Any]) -> str:
    """One row per run: its data, seeds, starts, both rates, the pooled difference, its p and each task's."""
    tasks = sorted(result["baseline"]["demonstrations"])
    headers = ["run", "checkpoint", "demonstrations", "seeds", "starts", "baseline", "run's", "difference [95%]", "p"]
    headers += [f"{task.removesuffix('-v3')}" for task in tasks]
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    for label, row in result["runs"].items():
        cells = [
            label,
            f"`{row['checkpoint']}`",
            _demos_text(row["demonstrations"], result["baseline"]["demonstrations"]),
            str(len(row["seeds"])),
            str(row["starts"]),
            interval_text(row["rate_a"], 3),
            interval_text(row["rate_b"], 3),
            interval_text(row["pooled"], 3, sign=True),
            p_text(row["p"]),
        ]
        cells += [interval_text(row["per_task"][task]["pooled"], 2, sign=True) for task in tasks]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def seed_rows(result: dict[str, Any]) -> str:
    """Per run and seed: both rates, the paired counts and the exact McNemar p (the test each seed's verdict
    rests on)."""
    lines = ["| run | seed | baseline | run's | only baseline / only run | McNemar p |", "|---|---|---|---|---|---|"]
    for label, row in result["runs"].items():
        for seed in row["seeds"]:
            o = seed["overall"]
            lines.append(
                f"| {label} | {seed['label']} | {o['a']['rate']:.3f} | {o['b']['rate']:.3f} | "
                f"{o['only_a']} / {o['only_b']} | {p_text(o['mcnemar_p'])} |"
            )
    return "\n".join(lines)


def draw(result: dict[str, Any]) -> Any:
    """Each run's difference from the baseline per task and overall, with its 95% interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted(result["baseline"]["demonstrations"])
    names = [*(task.removesuffix("-v3") for task in tasks), "overall"]
    figure, axis = plt.subplots(figsize=(6.4, 2.8))
    width = 0.8 / len(result["runs"])
    for k, (label, row) in enumerate(result["runs"].items()):
        cells = [row["per_task"][task]["pooled"] for task in tasks] + [row["pooled"]]
        xs = [i - 0.4 + width * (k + 0.5) for i in range(len(cells))]
        points = [100 * c["mean"] for c in cells]
        bars = [[100 * (c["mean"] - c["low"]) for c in cells], [100 * (c["high"] - c["mean"]) for c in cells]]
        axis.errorbar(
            xs,
            points,
            yerr=bars,
            fmt="o",
            capsize=3,
            label=f"{label} ({len(row['seeds'])} seed{'s' * (len(row['seeds']) > 1)})",
        )
    axis.axhline(0.0, color="black", linewidth=0.6)
    axis.set_xticks(range(len(names)), names, fontsize=8)
    axis.set_ylabel("success difference, points")
    axis.set_title(
        f"each run against the baseline's {result['settings']['checkpoint']}, {result['settings']['split']} starts"
    )
    axis.legend(fontsize=7)
    figure.tight_layout()
    return figure


def seeds_text(seeds: Sequence[int]) -> str:
    """``seed 0`` or ``seeds 0, 1 and 2, paired seed by seed``."""
    if len(seeds) == 1:
        return f"seed {seeds[0]}"
    return f"seeds {', '.join(map(str, seeds[:-1]))} and {seeds[-1]}, paired seed by seed"


def block_text(result: dict[str, Any], provenance: dict[str, Any], figure: str) -> str:
    """The document's generated block: both tables, how they were measured, the provenance and the figure."""
    s = result["settings"]
    return "\n".join(
        [
            markdown_table(result),
            "",
            seed_rows(result),
            "",
            f"Each run's checkpoint (its column) against `{result['baseline']['run']}`'s `{s['checkpoint']}` "
            f"({s['mode']}, S = {s['steps']}, K = {s['execute']}, T = {s['max_steps']}) on the same {s['split']} "
            f"starts with the same flow noise; training {seeds_text(s['seeds'])}. Difference: the run's success "
            "minus the baseline's, pooled by a hierarchical bootstrap over seeds, then starts "
            f"({s['n_boot']} resamples), per task over that task's starts; p: the bootstrap's two-sided p, and per "
            "seed the exact McNemar p of the discordant starts (the test a verdict rests on). "
            "Demonstrations: the run's where they differ from the baseline's "
            f"({_demos_text(result['baseline']['demonstrations'], {})} there).",
            "",
            f"Commit `{provenance['commit']}`, {provenance['machine']}; generated {provenance['date']}.",
            "",
            f"![run-compare]({figure})",
        ]
    )


def _arguments(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m probes.run_compare", description=__doc__.split("\n\n")[0])
    parser.add_argument("--baseline", type=Path, required=True, help="the run the others are set against")
    parser.add_argument("--run", action="append", default=[], help="LABEL=RUN, once per run (required)")
    parser.add_argument("--checkpoint", default="stage2", help="the checkpoint compared (default stage2)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="training seeds (0: the checkpoint)")
    parser.add_argument("--split", choices=("validation", "test"), default="validation")
    parser.add_argument("--n-boot", type=int, default=10_000)
    parser.add_argument("--out", type=Path, required=True, help="folder for run-compare.json and its PNG")
    parser.add_argument("--document", type=Path, help="Markdown file whose generated block gets the tables")
    parser.add_argument("--block", default="data", help="name of the document's generated block (default data)")
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    """Compare; write ``OUT/run-compare.json``, ``OUT/run-compare.png`` and (``--document``) its block."""
    from eva_lab.provenance import git_commit, hardware
    from probes.common import save_figure
    from probes.goal_probe_table import checked_document, splice

    args = _arguments(argv)
    try:
        if args.document is not None:
            checked_document(args.document, args.block)
        result = compare_runs(args.baseline, parse_runs(args.run), args.checkpoint, args.seeds, args.split, args.n_boot)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    figure = save_figure(draw(result), args.out / "run-compare.png")
    provenance = {"commit": git_commit(), "machine": hardware(), "date": time.strftime("%Y-%m-%d %H:%M UTC")}
    atomic_write_json(args.out / "run-compare.json", {**result, "provenance": provenance})
    print(markdown_table(result))
    if args.document is not None:
        relative = str(figure.resolve().relative_to(args.document.resolve().parent))
        splice(args.document, block_text(result, provenance, relative), args.block)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
