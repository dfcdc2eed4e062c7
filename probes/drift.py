"""Representation drift under perturbations (the "why" behind the robustness table).

For the same simulator state rendered clean and perturbed, how far does each representation move
-- the raw encoder features I_c, the Stage 1 c_t and the Stage 2 (co-trained) c_t -- and what does
the move do to the imagination and to where the representation concentrates?

Frames. The heatmap probe's frames (:mod:`probes.heatmap`): the run's evaluation demonstrations
(:func:`probes.common.evaluation_episodes`: the held-out set ``heldout/`` that no model trained on,
when collected; their states and images are read from :func:`probes.common.evaluation_demos`),
``frames`` of them evenly spaced
(:func:`probes.heatmap.pick_frames`), here among the frames with a full chunk of H expert actions
ahead (t + H <= T - 1), so that every frame also has its expert chunk and its observed future.

Visual categories (camera, light, background, noise). Each frame's stored MuJoCo state is restored
in ``make_env(task, perturbation=Perturbation(category, level, seed))`` (the
:class:`~eva_lab.envs.perturb.PerturbedEnv` that ``eva-lab eval --perturb`` runs in, reset first
with the demonstration's seed, which draws that episode's perturbation parameters) and rendered
perturbed (``env.set_state(state).images``) and clean (``env.inner.render()``, checked to equal a
plain env's render: ``checks.clean_render_equals_plain_env``); both are encoded by the run's frozen
encoder at its training resolution. Per frame and representation:

* cosine -- cosine similarity of the flattened tokens, clean vs perturbed (1: unchanged), computed
  as 1 - ||u - v||^2 / 2 of the unit vectors (exact for identical inputs, accurate near 1);
* L1 -- mean |perturbed - clean| per element; relative L1 -- L1 / mean |clean|, which compares
  representations of different scales;
* imagination, per world model -- W(I, a_{t:t+H}) imagined from the clean and from the perturbed
  features, each compared (mean |.|, the Stage 1 loss) with the clean encoded o_{t+H} rendered
  from the stored state; copy-current (I itself as the prediction of o_{t+H}) is the baseline;
* localisation -- the activation mass s_p = ||z_p||_2 on robot + objects
  (:func:`probes.heatmap.shares`, each image segmented under its own camera), clean vs
  perturbed, averaged over the views of a frame.

Physical categories (robot, layout) change the start, not a stored state, so they are measured
on fresh starts: ``frames`` starts (the run's tasks in turn, the i-th start of a task from
``eval_seed(i)``), the clean start ``reset(seed)`` against the perturbed start from the same
seed. Raw features, c_t and localisation as above; the imagination is not applicable (a perturbed
start has no expert chunk and no observed future).

Language changes no image, so the features and c_t are not applicable: the text tokens
T_e = E_l(l) of the training instruction and of each held-out phrasing
(:func:`eva_lab.envs.perturb.language_variants`) through the run's text encoder are compared by
the cosine of their mean-pooled tokens (``cosine``: the phrasings the level draws from;
``cosine_all``: every held-out phrasing).

Every mean carries a percentile bootstrap interval that resamples episodes: the stored frames of one
demonstration together, each fresh start or phrasing on its own (:func:`eva_lab.stats.resampling.cluster_bootstrap`);
every clean -> perturbed change is paired (:func:`eva_lab.stats.resampling.paired_mean_difference`).
The probe runs in three steps: plan (:func:`probes.drift_plan.plan_probe`), compute
(:func:`probes.drift_measure.measure`, on the frames and renders of :mod:`probes.drift_render`)
and write (:func:`write_probe`: ``probes/drift.json`` and ``probes/drift.png``, drawn by
:mod:`probes.drift_table`, which also holds the command's table and the reading).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from eva_lab.envs.perturb import CATEGORIES
from probes.common import FrameSource, provenance, save_figure, short_commit, write_result
from probes.drift_measure import measure
from probes.drift_plan import LABELS, MEASURED_ON, N_BOOT, CategoryDrift, DriftPlan, DriftResult, plan_probe
from probes.drift_table import draw_figure
from probes.heatmap import FrameRef

SETTINGS_TEXT = {
    "cosine": "1 - ||u - v||^2 / 2 of the unit-normalised flattened tokens, clean vs perturbed",
    "l1": "mean |perturbed - clean| per element; relative_l1 divides by mean |clean|",
    "imagination": "mean |W(I, a_t:t+H) - E(clean o_t+H)| of the expert chunk, from the clean and the perturbed I",
    "copy_current": "mean |I - E(clean o_t+H)|: the current features taken as the prediction",
    "localisation": "activation mass on robot + objects (probes.heatmap.shares), mean over the views of a sample",
    "intervals": f"percentile bootstrap over samples, {N_BOOT} resamples, 95%; changes paired",
}


def write_probe(plan: DriftPlan, categories: list[CategoryDrift], measured: list[FrameRef]) -> tuple[DriftResult, Path]:
    """Draw ``probes/drift.png`` and write ``probes/drift.json``; returns the result and the JSON path."""
    run, config = plan.run, plan.config
    made_by = provenance(run, config, plan.sidecars, plan.seed)
    figure_path = run.probe_figure("drift")
    title = (
        f"representation drift, level {plan.level} | run {run.name} | preset {config.name} | {config.vision.encoder} "
        f"| {len(measured)} frames | commit {short_commit(made_by['commit'])}"
    )
    save_figure(draw_figure(categories, title), figure_path)
    result = DriftResult(
        frames=FrameSource(
            plan.source + f"; {len(measured)} frames evenly spaced among those with H expert actions ahead",
            tuple(e.key for e in plan.episodes),
            len(measured),
        ).to_dict(),
        measured=measured,
        level=plan.level,
        categories=categories,
        missing_checkpoints=plan.missing,
        figure=figure_path.name,
        settings={**SETTINGS_TEXT, "seed": plan.seed, "labels": LABELS, "measured_on": MEASURED_ON},
        provenance=made_by,
    )
    return result, write_result(run, "drift", result)


def run_probe(
    run: Path,
    categories: Sequence[str] = CATEGORIES,
    level: int = 1,
    frames: int = 24,
    stage1: str = "stage1",
    stage2: str = "stage2",
    seed: int = 0,
) -> tuple[DriftResult, Path]:
    """Representation drift of every category at ``level``; writes ``probes/drift.json`` and ``probes/drift.png``.

    ``seed`` picks the perturbations' draw and the bootstrap's. Plan (:func:`plan_probe`), compute
    (:func:`measure`), write (:func:`write_probe`); prints nothing.
    """
    plan = plan_probe(run, categories, level, frames, stage1, stage2, seed)
    categories_measured, measured = measure(plan)
    return write_probe(plan, categories_measured, measured)
