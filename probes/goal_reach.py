"""Where does the hand go? Reach episodes of a checkpoint in closed loop: where the end effector ends against
where the goal is.

A policy that reads the goal ends its reach episodes at the goal: across episodes, the final hand position
regressed on the goal position has a slope near 1 on each axis (the scripted expert, the reference, is at 1).
A policy that does not read it ends near where its training goals are on average: a slope near 0, and a final
distance from the goal near the goals' own spread. In between, a slope below 1 measures how much of a goal's
offset from the mean goal the policy follows. The starts are those of ``eva-lab eval`` on the split (validation
by default, never a training start) with the evaluation's flow noise, run by the one decision loop
(``eva_lab.loop``, paper Sec. 3.6: decide, execute K, re-plan); an episode ends at success or at the time
limit, as in the evaluation. Every interval is a 95% percentile bootstrap over episodes. ``--task
button-press-topdown-v3`` asks the same of the button (its position is the target, as in
:mod:`probes.goal_probe`): does the hand end over the button, whether or not it pressed it?

    python -m probes.goal_reach --run runs/demo --checkpoint stage2 --starts 40 --out docs/case-study/goal-reach
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from eva_lab.envs.base import eval_seed
from eva_lab.stats.resampling import cluster_indices, resampled_interval
from eva_lab.validate import positive_int
from probes.goal_probe import TARGETS

TASK = "reach-v3"
"""The task by default; any task of :data:`probes.goal_probe.TARGETS` (button-press-topdown's button too)."""
AXES = ("x", "y", "z")
N_BOOT = 2_000
FIXED_M2 = 1e-8
"""Mean squared spread (m^2, i.e. 0.1 mm RMS) below which the target does not move along an axis (button-press-
topdown's button is always at one height): that axis's slope is undefined, shown as a dash."""


def _endpoint(env: Any, seed: int, goal: np.ndarray, success: bool) -> dict[str, Any]:
    """An episode's record: its seed, the goal, the hand's final position (metres) and its success."""
    final = np.asarray(env.policy_observation[:3], dtype=np.float64)
    return {"seed": seed, "goal": goal.tolist(), "final": final.tolist(), "success": bool(success)}


def _goal(env: Any) -> np.ndarray:
    """The task's target (reach's goal, button-press-topdown's button) at the episode's start, from Meta-World's
    goal-observable state vector (``policy_observation``; the hand is its first three numbers)."""
    low, high = TARGETS[env.task][1]
    return np.asarray(env.policy_observation[low:high], dtype=np.float64).copy()


def policy_endpoints(
    run: Path, checkpoint: str, mode: str, starts: int, split: str, execute: int, max_steps: int, task: str = TASK
) -> list[dict[str, Any]]:
    """Per start of ``split``: the goal, the hand's final position and the success of ``checkpoint`` (``mode``)."""
    from eva_lab.agent import EvaAgent
    from eva_lab.envs import make_env
    from eva_lab.loop import DecisionLoop, DecisionSettings

    agent = EvaAgent.from_run(run, checkpoint)
    env = make_env(task, resolution=agent.config.vision.resolution)
    loop = DecisionLoop(agent, env, DecisionSettings(mode=mode, execute=execute, max_steps=max_steps))
    try:
        episodes = []
        for seed in (eval_seed(i, split) for i in range(starts)):
            loop.reset(seed)
            goal = _goal(env)
            while not loop.finished:
                loop.step()
            episodes.append(_endpoint(env, seed, goal, loop.success))
        return episodes
    finally:
        env.close()


def expert_endpoints(starts: int, split: str, max_steps: int, task: str = TASK) -> list[dict[str, Any]]:
    """The same for Meta-World's scripted expert of ``task`` (the reference: it reads the target from the state)."""
    from eva_lab.envs.metaworld_env import MetaWorldEnv, expert

    env, policy = MetaWorldEnv(task, resolution=16, max_steps=max_steps), expert(task)
    try:
        episodes = []
        for seed in (eval_seed(i, split) for i in range(starts)):
            env.reset(seed)
            goal, success, done = _goal(env), False, False
            while not (success or done):
                _, success, done = env.step(policy(env), observe=False)
            episodes.append(_endpoint(env, seed, goal, success))
        return episodes
    finally:
        env.close()


def tracking(episodes: Sequence[dict[str, Any]], n_boot: int = N_BOOT, seed: int = 0) -> dict[str, Any]:
    """Per axis the least-squares slope of the final hand position on the goal; the final distances from the goal
    and from the goals' mean (cm); the success rate; each with its 95% interval over episodes."""
    goals = np.asarray([e["goal"] for e in episodes])
    finals = np.asarray([e["final"] for e in episodes])
    n = len(episodes)
    if n < 3:
        raise ValueError(f"tracking needs at least 3 episodes to fit a slope, got {n}")
    successes = np.asarray([e["success"] for e in episodes], dtype=np.float64)

    def statistics(idx: np.ndarray) -> np.ndarray:
        g, f = goals[idx], finals[idx]
        centred = g - g.mean(axis=0)
        spread = (centred**2).sum(axis=0)
        moves = spread > FIXED_M2 * len(idx)  # an axis the target never moves along has no slope
        slopes = (centred * (f - f.mean(axis=0))).sum(axis=0) / np.where(moves, spread, np.nan)
        to_goal = 100 * np.linalg.norm(f - g, axis=1).mean()
        to_mean = 100 * np.linalg.norm(f - g.mean(axis=0), axis=1).mean()
        return np.array([*slopes, to_goal, to_mean, successes[idx].mean()])

    point = statistics(np.arange(n))
    boot = np.array([statistics(idx) for idx in cluster_indices(np.arange(n), n_boot, seed)])
    names = [f"slope {axis}" for axis in AXES] + ["final distance to goal cm", "final distance to mean goal cm"]
    result: dict[str, Any] = {}
    for k, name in enumerate([*names, "success"]):
        drawn = boot[:, k][np.isfinite(boot[:, k])]
        defined = np.isfinite(point[k]) and drawn.size > 0
        result[name] = resampled_interval(point[k], drawn, n, n).to_dict() if defined else None
    result["goal spread cm"] = float(100 * np.linalg.norm(goals - goals.mean(axis=0), axis=1).mean())
    result["episodes"] = n
    return result


def policy_entry(entry: str, run: Path) -> tuple[Path, str, str]:
    """``[RUN@]CHECKPOINT[:MODE]`` as (run, checkpoint, mode): RUN defaults to ``run``, MODE to ``proposal``."""
    target, _, mode = entry.partition(":")
    where, at, checkpoint = target.rpartition("@")
    if not checkpoint or (at and not where) or mode not in ("", "proposal", "refined"):
        raise ValueError(
            f"--checkpoint {entry!r} is not [RUN@]CHECKPOINT[:MODE] with MODE proposal or refined, e.g. stage2 or "
            "runs/other@stage2:proposal"
        )
    return (Path(where) if at else run), checkpoint, mode or "proposal"


def _arguments(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m probes.goal_reach", description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", type=Path, required=True)
    parser.add_argument(
        "--checkpoint", action="append", default=[], help="[RUN@]CHECKPOINT[:MODE], once per policy (default stage2)"
    )
    parser.add_argument("--task", default=TASK, choices=sorted(TARGETS))
    parser.add_argument("--starts", type=int, default=40)
    parser.add_argument("--split", choices=("validation", "test"), default="validation")
    parser.add_argument("--execute", type=int, default=8)
    parser.add_argument("--max-steps", type=int, default=200)
    parser.add_argument("--out", type=Path, required=True, help="folder for goal-reach.json")
    parser.add_argument("--document", type=Path, help="Markdown file whose generated block gets the table")
    parser.add_argument("--block", default="goal-reach")
    return parser.parse_args(argv)


def table(results: dict[str, dict[str, Any]]) -> str:
    from eva_lab.stats.formatting import interval_text

    headers = ["policy", "episodes", "success", *(f"slope {a} [95%]" for a in AXES)]
    headers += ["final distance to target cm", "to the targets' mean cm", "targets' spread cm"]
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    for name, r in results.items():
        cells = [f"`{name}`", str(r["episodes"]), interval_text(r["success"], 2)]
        cells += [interval_text(r[f"slope {a}"], 2) for a in AXES]
        cells += [
            interval_text(r["final distance to goal cm"], 1),
            interval_text(r["final distance to mean goal cm"], 1),
        ]
        lines.append("| " + " | ".join([*cells, f"{r['goal spread cm']:.1f}"]) + " |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Roll out every policy (and the expert) on the same reach starts; write OUT/goal-reach.json and the table."""
    from eva_lab.provenance import git_commit, hardware
    from eva_lab.run import atomic_write_json
    from probes.goal_probe_table import checked_document, splice

    args = _arguments(argv)
    start = time.time()
    try:
        positive_int("starts", args.starts)
        if args.document is not None:
            checked_document(args.document, args.block)
        policies = {entry: policy_entry(entry, args.run) for entry in args.checkpoint or ["stage2"]}
        results = {"expert": tracking(expert_endpoints(args.starts, args.split, args.max_steps, args.task))}
        for entry, (run, checkpoint, mode) in policies.items():
            episodes = policy_endpoints(
                run, checkpoint, mode, args.starts, args.split, args.execute, args.max_steps, args.task
            )
            results[entry] = {**tracking(episodes), "endpoints": episodes}
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    now = time.time()
    provenance = {"commit": git_commit(), "machine": hardware(), "minutes": (now - start) / 60}
    provenance["date"] = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(now))
    settings = {"run": str(args.run), "task": args.task, "split": args.split, "starts": args.starts}
    settings["execute"] = args.execute
    settings |= {"max_steps": args.max_steps, "n_boot": N_BOOT}
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(
        args.out / "goal-reach.json", {"settings": settings, "results": results, "provenance": provenance}
    )
    text = table(results)
    print(text)
    if args.document is not None:
        first = eval_seed(0, args.split)
        how = (
            f"{args.task}, the first {args.starts} {args.split} starts (seeds {first} to {first + args.starts - 1}), "
            f"the evaluation's flow noise, K = {args.execute}, T = {args.max_steps}, of `{args.run}`; slope: the "
            "final hand position regressed on the target (reach's goal, button-press-topdown's button) across "
            "episodes, per axis (1: the hand ends where the target is, 0: it ignores the target); distances: "
            f"mean over episodes; 95% intervals from {N_BOOT} resamples of episodes."
        )
        foot = f"Commit `{provenance['commit']}`, {provenance['machine']}; wall time {provenance['minutes']:.1f} min; "
        splice(args.document, "\n\n".join([text, how, foot + f"generated {provenance['date']}."]), args.block)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
