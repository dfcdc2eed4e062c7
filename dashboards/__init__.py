"""The live viser dashboard and the rerun recorder.

    eva-lab dashboard --run runs/demo                  # http://127.0.0.1:8080
    eva-lab record --run runs/demo --episodes 3 --out rollouts.rrd
    python -m dashboards.bench --preset small --execute 8  # decisions/s with a browser watching

Modules: ``session`` (the rollout every tab watches, driving ``eva_lab.loop.DecisionLoop``), with
``episodes`` (its frames and decisions), ``replay`` and ``checks`` (a request checked before anything
loads); ``app`` (the dashboard, composing ``controls``, the 3D ``scene`` and one module per tab:
``cameras_tab``, ``imagination_tab``, ``dream_tab``, ``actions_tab``, ``decision_tab``), ``redraw``
(only what changed is sent), ``display`` (image layout); ``recorder`` (the same streams into a
``.rrd``), ``futures`` (decoded imaginations), ``video``, ``cli``, ``bench``. Patch-norm overlays come
from ``probes.patch_norm``.
"""

import eva_lab  # noqa: F401  (first: sets MUJOCO_GL before a module here imports mujoco)
