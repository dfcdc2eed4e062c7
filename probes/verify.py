"""``eva-lab probe verify``: does the refiner use what it imagines? (paper Sec. 3.5, 3.6).

The paper's branch ablation retrains models; this probe intervenes at test time instead, on the
same decisions and the same flow noise (``eva_lab.futures``), and asks the simulator what really
happens. Its parts, each a module of its own, all written into ``probes/verify.json`` (a request of
other settings into its own ``probes/verify-<key>.json``, its figures ``verify_<name>-<key>.png``,
:mod:`probes.requests`):

* ``closed_loop`` (here): closed-loop success of ``stage3`` with each future the refiner can read
  (``eva-lab eval --future F``: imagined, oracle, current, mean, shuffled) and of its proposal, on
  the paired test starts; per future the refinement size and its change against the default
  refinement, and the paired success difference against ``imagined``;
* ``interventions`` (``probes.interventions``): the same interventions offline, on the held-out
  demonstrations, with the masked L1 to the expert's chunk;
* ``consequence`` (``probes.consequence``): does the world model tell apart the consequences of
  different chunks, on held-out and on visited states;
* ``distributions`` and ``anatomy`` (``probes.anatomy``): imagination against reality on the
  closed-loop decisions of the default refiner (oracle queries that never disturb the episode),
  and the per-decision traces of the failed episodes with their worst decisions decoded;
* ``attribution`` (``probes.attribution``): where the refiner's proposal tokens and the world
  model's future queries put their attention.

Each part is stored as soon as it is done (atomically, with the settings and the checkpoint's
identity), so an interrupted probe resumes with the parts it lacks; the closed-loop cells are
evaluation results in ``eval/`` and resume episode by episode.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from eva_lab.config import EvaConfig
from eva_lab.eval.compare import compare
from eva_lab.eval.evaluate import EvalPlan, EvalRequest, EvalResult, check_request, execute_plan, plan_evaluation
from eva_lab.futures import FUTURES
from eva_lab.model.checkpoint import require_checkpoint
from eva_lab.run import RunDir
from eva_lab.stats.resampling import episode_means_interval
from eva_lab.validate import choice, device, non_negative_int, optional_positive_int, positive_int
from probes.common import FORMAT, open_run, provenance, save_figure, write_result
from probes.consequence import check_candidates
from probes.robustness import RobustnessSettings, Scale, choose_scale
from probes.verify_table import PROPOSAL

CHECKPOINT = "stage3"
"""The refiner whose Verify step is probed (its proposal is the frozen Stage 2 policy's)."""

PARTS = ("closed_loop", "interventions", "distributions", "consequence", "attribution")
"""The probe's parts, in the order they run (``distributions`` also writes ``anatomy`` and the visited states
that ``consequence`` revisits)."""


@dataclass(frozen=True)
class VerifySettings:
    """The probe's flags; ``None`` scales come from the run's clean evaluation (``probes.robustness.choose_scale``).

    ``max_frames`` bounds the held-out frames of the offline interventions, ``points`` and
    ``candidates`` the consequence-sensitivity states and chunks per state, ``attention_frames``
    the frames of the attention attribution; ``parts`` selects what runs; ``decoder_cache`` is the root
    of the decoder cache that draws the worst decisions (default: the user cache; never part of a result's identity).
    """

    futures: tuple[str, ...] = FUTURES
    episodes_per_task: int | None = None
    execute: int | None = None
    max_steps: int | None = None
    workers: int | None = None
    max_frames: int | None = 400
    points: int = 24
    candidates: int = 8
    attention_frames: int = 256
    parts: tuple[str, ...] = PARTS
    seed: int = 0
    device: str = "cpu"
    decoder_cache: Path | None = None

    def __post_init__(self) -> None:
        for name, options in (("futures", FUTURES), ("parts", PARTS)):
            values = getattr(self, name)
            if isinstance(values, str) or not values:
                raise ValueError(f"{name} must name at least one of {options}, got {values!r}")
            for value in values:
                choice(name[:-1], value, options)
            object.__setattr__(self, name, tuple(dict.fromkeys(values)))
        if "imagined" not in self.futures:
            raise ValueError(
                f"futures must include 'imagined' (every intervention is compared with it), got {self.futures}"
            )
        for name in ("episodes_per_task", "execute", "max_steps", "workers"):
            optional_positive_int(name, getattr(self, name), "the run's clean evaluation's")
        optional_positive_int("max_frames", self.max_frames, "every held-out frame")
        for name in ("points", "attention_frames"):
            positive_int(name, getattr(self, name))
        check_candidates(self.candidates)  # the consequence part's rule, before the closed-loop part runs
        non_negative_int("seed", self.seed)
        device("device", self.device)

    def to_dict(self) -> dict[str, Any]:
        """The flags as JSON values (the decoder cache as a string, None when the default)."""
        record = asdict(self)
        record["decoder_cache"] = None if self.decoder_cache is None else str(self.decoder_cache)
        return record

    def identity(self, part: str) -> dict[str, Any]:
        """The settings that make a stored part the same measurement (those the part reads)."""
        reads = {
            "closed_loop": ("futures", "episodes_per_task", "execute", "max_steps"),
            "interventions": ("max_frames", "seed"),
            "consequence": ("points", "candidates", "seed", "episodes_per_task", "execute", "max_steps"),
            "distributions": ("episodes_per_task", "execute", "max_steps"),
            "attribution": ("attention_frames", "seed"),
        }[part]
        return {name: list(v) if isinstance(v := getattr(self, name), tuple) else v for name in reads}


# -- closed loop ---------------------------------------------------------------------------------
def _scale(run: RunDir, settings: VerifySettings, sidecar: dict[str, Any]) -> Scale:
    steps = EvaConfig.from_dict(sidecar["config"]).policy.euler_steps
    scale_flags = RobustnessSettings(
        episodes_per_task=settings.episodes_per_task,
        execute=settings.execute,
        max_steps=settings.max_steps,
        device=settings.device,
    )
    return choose_scale(run, scale_flags, sidecar, steps)


def _request(scale: Scale, settings: VerifySettings, cell: str, workers: int) -> EvalRequest:
    return EvalRequest(
        checkpoint=CHECKPOINT,
        mode="proposal" if cell == PROPOSAL else "refined",
        episodes_per_task=scale.episodes_per_task,
        execute=scale.execute,
        max_steps=scale.max_steps,
        tasks=scale.tasks,
        workers=workers,
        device=settings.device,
        future="imagined" if cell == PROPOSAL else cell,
    )


def plan_closed_loop(run: RunDir, settings: VerifySettings) -> tuple[Scale, dict[str, EvalPlan]]:
    """Every closed-loop cell (the proposal, then each future) planned against the run before any rollout."""
    sidecar = require_checkpoint(
        run.checkpoint(CHECKPOINT),
        f"probe verify probes {CHECKPOINT}'s refiner; train it first (`eva-lab train --run {run.root} --stage 3`)",
    )
    scale = _scale(run, settings, sidecar)
    workers = settings.workers
    if workers is None:
        tasks = check_request(run, _request(scale, settings, PROPOSAL, 1))
        workers = max(1, min(2, len(tasks) * scale.episodes_per_task))
    cells = [PROPOSAL, *settings.futures]
    return scale, {cell: plan_evaluation(run, _request(scale, settings, cell, workers)) for cell in cells}


def episode_bootstrap(per_episode: Sequence[Sequence[float]], seed: int = 0) -> dict[str, Any]:
    """The pooled mean of per-decision values with its 95% interval over episodes
    (:func:`eva_lab.stats.resampling.episode_means_interval`); ``mean`` None with no recorded decision."""
    interval = episode_means_interval(per_episode, seed=seed)
    return {"mean": None, "n": 0, "clusters": 0} if interval is None else interval.to_dict()


def _closed_loop_row(cell: str, result: EvalResult, imagined: EvalResult | None, seed: int) -> dict[str, Any]:
    episodes = result.data["episodes"]
    row = {
        "future": cell,
        "file": f"eval/{result.path.name}",
        "success": result.overall["success"],
        "per_task": {task: data["success"] for task, data in result.per_task.items()},
        "refinement": episode_bootstrap([e.get("refinement", []) for e in episodes], seed=seed),
        "change": episode_bootstrap([e.get("change", []) for e in episodes], seed=seed),
        "median_latency_ms": result.overall["median_latency_ms"],
    }
    if imagined is not None and cell != "imagined":
        row["vs_imagined"] = compare(imagined.path, result.path).to_dict()["overall"]
    return row


def closed_loop(run: RunDir, settings: VerifySettings, progress: bool = True) -> dict[str, Any]:
    """Evaluate (or reuse) every closed-loop cell and return the part's record (scale, one row per cell)."""
    scale, cells = plan_closed_loop(run, settings)
    results: dict[str, EvalResult] = {}
    bar = tqdm(total=len(cells), desc="verify closed loop", unit="cell", disable=not progress)
    with bar:
        for cell, plan in cells.items():
            bar.set_postfix_str(cell)
            results[cell] = execute_plan(plan)
            bar.update(1)
    imagined = results["imagined"]
    return {
        "scale": asdict(scale),
        "rows": [_closed_loop_row(cell, result, imagined, settings.seed) for cell, result in results.items()],
        "seeds": imagined.data.get("provenance", {}).get("seeds"),
        "reused": sorted(cell for cell, result in results.items() if result.reused),
    }


# -- the probe -----------------------------------------------------------------------------------
@dataclass
class VerifyResult:
    """``probes/verify.json``: the settings, each part's record (``parts``), its wall time, figures, provenance."""

    settings: dict[str, Any]
    parts: dict[str, Any] = field(default_factory=dict)
    wall_s: dict[str, float] = field(default_factory=dict)
    figures: dict[str, str] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)
    complete: bool = False


def _stored(run: RunDir, checkpoint_id: str | None) -> dict[str, Any]:
    """The parts an earlier call stored for the same checkpoint save (``{}`` when none or another save)."""
    path = run.probe_result("verify")
    if not path.is_file():
        return {}
    from eva_lab.run import read_json

    data = read_json(path, "the verify probe's result")
    if not (isinstance(data, dict) and data.get("format") == FORMAT and isinstance(data.get("parts"), dict)):
        raise ValueError(f"{path} is not a verify probe result; delete it and rerun `eva-lab probe verify`")
    same = data.get("settings", {}).get("checkpoint_id") == checkpoint_id
    return data if same else {}


Part = Callable[[RunDir, VerifySettings, dict[str, Any], bool], dict[str, dict[str, Any]]]


def _parts() -> dict[str, Part]:
    from probes import verify_parts

    return {
        "closed_loop": lambda run, settings, done, progress: {"closed_loop": closed_loop(run, settings, progress)},
        "interventions": verify_parts.interventions,
        "consequence": verify_parts.consequence,
        "distributions": verify_parts.distributions,
        "attribution": verify_parts.attribution,
    }


def run_probe(
    run_dir: str | Path, settings: VerifySettings = VerifySettings(), progress: bool = True
) -> tuple[VerifyResult, Path]:
    """Run (or resume) every selected part for ``run_dir``'s ``stage3`` and write ``probes/verify.json``."""
    if not isinstance(settings, VerifySettings):
        raise ValueError(f"settings must be a VerifySettings, got {type(settings).__name__}")
    run, config = open_run(run_dir)
    sidecar = require_checkpoint(
        run.checkpoint(CHECKPOINT), f"train it first (`eva-lab train --run {run.root} --stage 3`)"
    )
    if not config.refiner.use_future:
        raise ValueError(
            f"{CHECKPOINT} of {run.root} has no future branch; probe verify needs a refiner that reads one"
        )
    stored = _stored(run, sidecar.get("checkpoint_id"))
    result = VerifyResult(
        settings={"checkpoint": CHECKPOINT, "checkpoint_id": sidecar.get("checkpoint_id"), **settings.to_dict()},
        provenance=provenance(run, config, {CHECKPOINT: sidecar}, settings.seed),
    )
    parts = _parts()
    for part in PARTS:  # every stored part still valid is kept, selected or not
        if stored.get("identities", {}).get(part) == settings.identity(part) and all(
            p in stored["parts"] for p in _writes(part)
        ):
            result.parts.update({p: stored["parts"][p] for p in _writes(part)})
            result.wall_s[part] = stored.get("wall_s", {}).get(part, 0.0)
    for part in settings.parts:
        if part in result.wall_s:
            continue
        started = time.perf_counter()
        result.parts.update(parts[part](run, settings, result.parts, progress))
        result.wall_s[part] = round(time.perf_counter() - started, 1)
        _write(run, result, settings)
    result.figures = _figures(run, result)
    result.complete = True
    return result, _write(run, result, settings)


def _writes(part: str) -> tuple[str, ...]:
    return ("distributions", "anatomy") if part == "distributions" else (part,)


def _write(run: RunDir, result: VerifyResult, settings: VerifySettings) -> Path:
    identities = {part: settings.identity(part) for part in PARTS if part in result.wall_s}
    return write_result(run, "verify", {**asdict(result), "identities": identities})


def _figures(run: RunDir, result: VerifyResult) -> dict[str, str]:
    """Draw every part's figure into ``probes/verify_<name>.png`` (``verify_<name>-<key>.png`` for a request of
    other settings, :meth:`eva_lab.run.RunDir.probe_figure`); returns name -> file name."""
    from probes import verify_parts

    figures = verify_parts.stored_figures(result.parts)
    for name, figure in verify_parts.figures(run, result.parts).items():
        path = save_figure(figure, run.probe_figure(f"verify_{name}"))
        figures[name] = path.name
    return figures
