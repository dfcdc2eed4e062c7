"""Measurements of a trained ω-EVA run (paper Sec. 4.3 and App. A), one module per probe.

``invariance`` (c_t under different action inputs), ``heatmap`` (patch-norm maps and their
activation mass on robot and objects), ``fidelity`` (decoded imagined futures against the real
future), ``ablate`` (the ablation tables, trained and evaluated). Each writes a typed result as
JSON under ``runs/NAME/probes/`` plus its figure; ``reports`` only reads those files.

Each probe module's ``run_probe`` is the library entry point: it measures, writes its files and
returns ``(typed result, JSON path)`` without printing; ``probes.cli`` holds the ``eva-lab probe``
commands that print those results (docs/architecture.md, "Commands and entry points").
"""

import eva_lab  # noqa: F401  (first: sets MUJOCO_GL before a module here imports mujoco)
