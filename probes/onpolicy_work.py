"""The on-policy study's work: whether each kind of unit is done, and doing it.

A :class:`Work` answers both for a unit of an :class:`probes.onpolicy_plan.OnPolicyPlan`;
:class:`Library` is the real work (the on-policy, grounded-future, training, evaluation and
exposure libraries); a caller (a test) may pass another.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

from eva_lab.eval.evaluate import plan_evaluation, run_evaluation
from eva_lab.model.checkpoint import valid_sidecar
from eva_lab.run import RunDir
from probes.ablate import checkpoint_sidecar
from probes.engine import Status
from probes.onpolicy_plan import GROUNDED_COST, OnPolicyPlan, Unit
from probes.study import training_done


class Work(Protocol):
    """What each kind of unit does: whether it is done (``record``: its entry in an earlier ``onpolicy.json``)
    and doing it (``restart``: a training's data changed, start it over)."""

    def status(self, plan: OnPolicyPlan, unit: Unit, record: dict[str, Any]) -> Status: ...

    def run(self, plan: OnPolicyPlan, unit: Unit, restart: bool, progress: bool) -> dict[str, Any] | None: ...


def _relative(run: RunDir, path: Path) -> str:
    return str(Path(path).relative_to(run.root))


def _measured_saves(run: RunDir, result: dict[str, Any]) -> bool:
    """Whether an exposure result was measured with the checkpoint saves now on disk."""
    recorded = result.get("provenance", {}).get("checkpoints", {})
    return bool(recorded) and all(
        entry.get("checkpoint_id") is not None
        and entry.get("checkpoint_id") == (valid_sidecar(run.checkpoint(name)) or {}).get("checkpoint_id")
        for name, entry in recorded.items()
    )


class Library:
    """The real work: the on-policy, grounded-future, training, evaluation and exposure libraries."""

    def status(self, plan: OnPolicyPlan, unit: Unit, record: dict[str, Any]) -> Status:
        """A training is done when finished with the planned steps, an evaluation when its up-to-date file is
        on disk; a collection, an encoding, grounded futures and an exposure -- whose libraries cache their own
        outputs -- when ``record`` says done with the same identity (a collection's file still there, an exposure
        measured with the checkpoint saves now on disk)."""
        run = plan.run
        if unit.kind == "train":
            done, note = training_done(run, unit)
            return Status(done, note, self._trained(run, unit) if done else None)
        if unit.kind == "eval":
            evaluation = plan_evaluation(run, plan.eval_request(unit))
            if evaluation.existing is not None:
                return Status(True, "reused", {"file": _relative(run, evaluation.path)})
            resumes = f"resumes {evaluation.resumed_episodes} finished episodes" if evaluation.finished else ""
            return Status(False, resumes)
        same = record.get("status") in ("ran", "skipped") and record.get("identity") == plan.identity(unit)
        result = record.get("result")
        if same and unit.kind == "collect":
            same = run.onpolicy.demos.is_file()
        if same and unit.kind == "exposure":
            same = isinstance(result, dict) and _measured_saves(run, result)
        return Status(True, "recorded as done", result) if same else Status(False)

    @staticmethod
    def _trained(run: RunDir, unit: Unit) -> dict[str, Any]:
        sidecar = checkpoint_sidecar(run, unit.checkpoint)
        return {"steps": sidecar["metadata"]["steps"], "checkpoint_id": sidecar.get("checkpoint_id")}

    def run(self, plan: OnPolicyPlan, unit: Unit, restart: bool, progress: bool) -> dict[str, Any] | None:
        run, s, scale = plan.run, plan.settings, plan.scale.settings
        if unit.kind == "collect":
            from eva_lab.data.onpolicy import collect_onpolicy

            summary = collect_onpolicy(
                run.root,
                checkpoint=s.checkpoint,
                episodes_per_task=s.episodes_per_task,
                beta=s.beta,
                seed=s.seed,
                max_steps=scale.max_steps,
                execute=scale.execute,
                workers=min(scale.workers, s.episodes_per_task * plan.tasks),
                progress=progress,
            )
            return summary.to_dict()
        if unit.kind == "encode":
            from eva_lab.encoders.cache import encode_features

            encode_features(run.root)
            return None
        if unit.kind == "grounded":
            from eva_lab.train.grounded import ensure_grounded

            meta = ensure_grounded(run.root, samples=s.samples, progress=progress, workers=scale.workers).meta
            return {key: meta[key] for key in GROUNDED_COST}
        if unit.kind == "train":
            from eva_lab.train.pipeline import train_checkpoint

            cell = unit.cell
            train_checkpoint(
                run.root,
                stage=cell.stage,
                variant=cell.variant,
                steps=unit.steps,
                restart=restart,
                grounded_samples=s.samples,  # the future-* variants read the P proposals the grounded unit cached
                replace=True,  # the plan announced a finished checkpoint of other steps as replaced
            )
            return self._trained(run, unit)
        if unit.kind == "eval":
            result = run_evaluation(run, plan.eval_request(unit))
            return {"file": _relative(run, result.path)}
        from probes.exposure import measure_exposure

        measured = measure_exposure(
            run.root,
            checkpoint=unit.checkpoint,
            frames=s.frames,
            visited=s.visited,
            episodes_per_task=scale.episodes_per_task,
            max_steps=scale.max_steps,
            seed=s.seed,
            progress=progress,
            imagine_with=unit.imagine_with,
        )
        return {key: value for key, value in measured.to_dict().items() if key != "episodes"} | {
            "episodes": len(measured.episodes)
        }
