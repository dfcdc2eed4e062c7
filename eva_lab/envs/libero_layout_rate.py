"""``python -m eva_lab.envs.libero_layout_rate``: the scripted expert on LIBERO's ``layout`` starts, per level.

For each level of ``layout`` on LIBERO (LIBERO-PRO's moved objects, :mod:`eva_lab.envs.libero_pro`)
the pick-and-place expert (:mod:`eva_lab.envs.libero_expert`) runs from the first ``starts`` seeds of
each of ``tasks`` of LIBERO-Object, as ``make_env(task, perturbation="layout:L")`` builds them; it
writes ``out`` (docs/libero-layout-expert.json): per level the expert's success rate (n, 95% Wilson
interval), each episode's variant, steps and the deepest contact of the settled start (metres of
interpenetration), the commit and the machine. Collection under ``layout`` needs the expert to
solve most starts, and the levels leave out the variants it cannot (``LAYOUT_VARIANTS``).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from eva_lab.envs.libero_expert import PickPlaceExpert
from eva_lab.envs.libero_pro import layout_variant
from eva_lab.envs.make import make_env
from eva_lab.envs.perturb import LEVELS, Perturbation
from eva_lab.provenance import git_commit, hardware
from eva_lab.run import atomic_write_json
from eva_lab.stats.rates import SuccessRate
from eva_lab.validate import positive_int

OUT = Path("docs/libero-layout-expert.json")


def _episode(env, expert: PickPlaceExpert, seed: int) -> dict:
    """The expert from start ``seed`` of ``env`` (a ``layout`` env), without rendering."""
    env.reset(seed)
    data = env.data
    deepest = -min([data.contact[i].dist for i in range(data.ncon)] + [0.0])
    steps, success = env.max_steps, False
    for t in range(env.max_steps):
        _, success, done = env.step(expert(env), observe=False)
        if success or done:
            steps = t + 1
            break
    return {"success": bool(success), "steps": steps, "deepest_contact_m": float(deepest)}


def measure(tasks: tuple[str, ...], starts: int) -> dict:
    """Every level's episodes and success rate (module docstring)."""
    expert, levels = PickPlaceExpert(), {}
    for level in LEVELS:
        spec, episodes = Perturbation("layout", level), []
        for task in tasks:
            with make_env(f"libero:libero_object/{task}", 32, perturbation=spec) as env:
                for seed in range(starts):
                    rng = np.random.default_rng([6, level, 0, seed])  # PerturbedEnv's draw for this start
                    variant = layout_variant(level, rng)
                    episodes.append({"task": env.task, "seed": seed, "variant": variant, **_episode(env, expert, seed)})
        rate = SuccessRate.of([e["success"] for e in episodes])
        levels[str(level)] = {"expert_success": rate.to_dict(), "episodes": episodes}
    return levels


def main(tasks: tuple[str, ...] = ("0", "1", "2"), starts: int = 3, out: Path = OUT) -> int:
    """Run the expert on ``starts`` layout starts of each task at every level and write ``out``.

    Args:
        tasks: LIBERO-Object task ids (the demo's are 0, 1 and 2).
        starts: seeds 0 .. starts-1 of each task (the evaluation's first starts).
        out: the JSON file written.
    """
    positive_int("starts", starts)
    began = time.perf_counter()
    levels = measure(tuple(tasks), starts)
    atomic_write_json(
        Path(out),
        {
            "what": "the scripted pick-and-place expert from LIBERO's layout starts (LIBERO-PRO's moved objects)",
            "command": f"python -m eva_lab.envs.libero_layout_rate --tasks {' '.join(tasks)} --starts {starts}",
            "levels": levels,
            "wall_s": time.perf_counter() - began,
            "commit": git_commit(),
            "hardware": hardware(),
        },
    )
    for level, row in levels.items():
        r = row["expert_success"]
        print(f"layout:{level}: {r['successes']}/{r['n']} [{100 * r['low']:.0f}, {100 * r['high']:.0f}]%")
    return 0


if __name__ == "__main__":
    import tyro

    raise SystemExit(tyro.cli(main))
