"""The study's causal probes as units of work: activation patching, steering, the sanity check, gradient attribution.

After the tables' evaluations the study (:mod:`probes.study`) runs :mod:`probes.patching` (which block
output carries what the refined chunk and the imagination depend on; paper Sec. 3.3 and 3.5),
:mod:`probes.steering` (c_t moved along linear probe directions, open and closed loop),
:mod:`probes.sanity` (the cascading randomisation check of every map method) and
:mod:`probes.gradients` (integrated gradients and saliency of the refined chunk to the refiner's
inputs, Sec. 3.5), each one unit of kind ``causal`` (:class:`CausalUnit`) with the settings of
:data:`CAUSAL_SETTINGS`. A unit is done when ``probes/<probe>.json`` records the planned settings and was
made from the very checkpoint saves on disk (:func:`causal_status`), so a rerun skips it; a probe writes
its result once, at its end, so a killed study redoes only the probe in flight.

Cost (:func:`causal_estimate`). The held-out decisions these probes read are cached features passed
through the model, forward and backward, so their work is priced in seconds per training sample of
``stage3`` (``1 / samples_per_s`` of ``checkpoints/stage3.json``: the same model's forward and backward pass
on one sample, on the machine that trained it), which grows with the model's size as the training
steps' cost does; the closed-loop steering episodes are priced per simulator step in seconds per decision
(:attr:`probes.study_scale.Costs.decision_s`, which includes rendering and encoding the frame). The rates
come from the tiny test run (tiny preset, 64 px, reach-v3, 182 training samples/s, 0.147 s per decision;
one torch thread on a loaded 2-core AMD EPYC): every probe timed at two amounts of work (:func:`work`),
the slope between them divided by that run's seconds per sample (:data:`SAMPLES_PER_WORK`), the rest its
fixed seconds (:data:`FIXED_S`: loading, held-out frames, re-rendered starts, bootstrap), which do not
grow with the model; closed-loop steering at 0 and 1 start of 60 steps (the process's first episodes, the
agent and simulator started), divided by the seconds per decision (:data:`DECISIONS_PER_LOOP_STEP`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from eva_lab.model.checkpoint import valid_sidecar
from eva_lab.run import RunDir, read_json
from probes.engine import Status
from probes.study_scale import Costs

CAUSAL = ("patching", "steering", "sanity", "gradients")
"""The causal probes the study runs, in order (their report sections: ``reports/causal.py``)."""

CHECKPOINT = "stage3"
"""The checkpoint every causal probe reads."""

CAUSAL_SETTINGS: dict[str, dict[str, Any]] = {
    "patching": {"checkpoint": CHECKPOINT, "max_frames": 32, "seed": 0, "pairs": ""},
    "steering": {
        "checkpoint": CHECKPOINT,
        "max_frames": 16,
        "max_train_frames": 512,
        "seed": 0,
        "starts": 2,
        "max_steps": 60,
    },
    "sanity": {"checkpoint": CHECKPOINT, "max_frames": 16, "seed": 0, "steps": 16},
    "gradients": {"checkpoint": CHECKPOINT, "max_frames": 64, "seed": 0, "steps": 32},
}
"""Each probe's settings in the study (``pairs=""``: every pair kind that applies), sized so the four fit
10 minutes on the demo run (:func:`causal_estimate`); those of the probe commands' defaults."""

SAMPLES_PER_WORK = {"patching": 0.75, "steering": 7.2, "sanity": 1.11, "gradients": 0.25}
"""Training samples' worth of seconds per unit of work (:func:`work`), measured on the tiny run (module docstring)."""

FIXED_S = {"patching": 5.6, "steering": 4.8, "sanity": 2.5, "gradients": 0.5}
"""Seconds of each probe that do not grow with its work or the model (tiny run, module docstring)."""

DECISIONS_PER_LOOP_STEP = 0.32
"""Decisions' worth of seconds per simulator step of a closed-loop steering episode (tiny run)."""


@dataclass(frozen=True)
class CausalUnit:
    """One causal probe of the study: ``probe`` run with ``settings``; no table, reads no unit of the plan."""

    probe: str
    settings: dict[str, Any] = field(default_factory=dict)
    estimate_s: float = 0.0
    done: bool = False
    note: str = ""
    kind: str = "causal"
    table: str = ""
    after: tuple[str, ...] = ()

    @property
    def id(self) -> str:
        return f"causal {self.probe}"

    def to_dict(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "kind": self.kind,
            "probe": self.probe,
            "settings": self.settings,
            "estimate_s": self.estimate_s,
            "done_when_planned": self.done,
            "note": self.note,
        }


def causal_units() -> list[CausalUnit]:
    """The four causal probes with their study settings, in :data:`CAUSAL` order, not yet priced or marked."""
    return [CausalUnit(probe, dict(CAUSAL_SETTINGS[probe])) for probe in CAUSAL]


def work(probe: str, settings: dict[str, Any]) -> float:
    """A probe's units of work: frames times pair kinds (patching: every kind, as ``pairs=""`` asks), frames times
    IG steps (sanity, gradients), held-out plus training frames (steering's probe fit and steered decisions)."""
    frames = settings["max_frames"]
    if probe == "patching":
        from probes.patching import PAIRS

        return frames * (len(PAIRS) if not settings["pairs"] else len(settings["pairs"].split(",")))
    if probe == "steering":
        return frames + settings["max_train_frames"]
    return frames * settings["steps"]


def sample_s(sidecar: dict[str, Any]) -> float:
    """Seconds per training sample of the checkpoint (its sidecar's ``samples_per_s``)."""
    rate = sidecar.get("metadata", {}).get("samples_per_s")
    return 1.0 / rate if rate else 0.0


def causal_estimate(unit: CausalUnit, costs: Costs, sidecar: dict[str, Any]) -> float:
    """Expected seconds of the probe: its work at the run's seconds per sample, plus closed-loop steps per decision."""
    seconds = FIXED_S[unit.probe] + SAMPLES_PER_WORK[unit.probe] * work(unit.probe, unit.settings) * sample_s(sidecar)
    if unit.probe == "steering":
        episodes = 4 * unit.settings["starts"]  # two planar axes, both signs (probes/steering_loop.py)
        seconds += episodes * unit.settings["max_steps"] * DECISIONS_PER_LOOP_STEP * costs.decision_s
    return seconds


def made_from_these_checkpoints(run: RunDir, name: str) -> bool:
    """Whether ``probes/<name>.json`` records exactly the checkpoint saves now on disk (by ``checkpoint_id``)."""
    return bool(_current_record(run, name))


def _current_record(run: RunDir, name: str) -> dict[str, Any]:
    """``probes/<name>.json`` when it records exactly the checkpoint saves now on disk, else empty."""
    try:
        data = read_json(run.probe_result(name), f"result of `eva-lab probe {name}`")
        recorded = data["provenance"]["checkpoints"]
    except (ValueError, OSError, KeyError, TypeError):
        return {}
    current = bool(recorded) and all(
        isinstance(entry, dict)
        and entry.get("checkpoint_id") is not None
        and entry.get("checkpoint_id") == (valid_sidecar(run.checkpoint(checkpoint)) or {}).get("checkpoint_id")
        for checkpoint, entry in recorded.items()
    )
    return data if current else {}


def _recorded(planned: dict[str, Any], recorded: dict[str, Any]) -> bool:
    """Every planned setting the result records (at its top level or one level down) has the planned value."""
    nested = {k: v for group in recorded.values() if isinstance(group, dict) for k, v in group.items()}
    return all(recorded.get(key, nested.get(key, value)) == value for key, value in planned.items())


def causal_status(run: RunDir, unit: CausalUnit) -> Status:
    """Done when the probe's result holds the planned settings and was made from the checkpoint saves on disk."""
    data = _current_record(run, unit.probe)
    if not data:
        return Status(False)
    if not isinstance(data.get("settings"), dict) or not _recorded(unit.settings, data["settings"]):
        return Status(False, "replaces a result of other settings")
    return Status(True, "made from these checkpoints", {"result": str(run.probe_result(unit.probe))})


def run_causal(run: RunDir, unit: CausalUnit) -> dict[str, Any]:
    """Run the probe through its library with the unit's settings; where it wrote its result."""
    from probes import gradients, patching, sanity, steering

    modules = {"patching": patching, "steering": steering, "sanity": sanity, "gradients": gradients}
    _, path = modules[unit.probe].run_probe(run.root, **unit.settings)
    return {"result": str(path)}
