"""Is reach's goal limited by how many distinct goals the probe sees? Two tests of the goal probe.

The goal probe (:mod:`probes.goal_probe`) reads reach's goal from the frozen encoder's raw features (the
representation the policy reads, paper Sec. 3.2 "Input representation") much better from 80 episodes than
from 30. A goal is constant within an episode, so more episodes there meant more frames *and* more distinct
goals. These tests hold the data size fixed and vary the goals:

* ``episodes``: ``E`` scripted-expert episodes of reach with ``D`` distinct goals (the starts of the first
  ``D`` demonstration seeds, dealt in turn: :func:`repeated_goals`), for several ``D``. An episode that
  repeats a goal repeats its start (goal and object) but not its path: the expert's actions get Gaussian
  noise drawn for (goal, repeat), so every episode is its own trajectory. Each ``D``'s episodes are probed
  twice, by the goal probe's cross-validation (principal components, ridge penalty and weights fitted
  without the held-out frames): folds of *episodes* (a held-out episode's goal may be in the fit, when
  ``D < E``) and folds of *goals* (no goal of the held-out frames is in the fit: does the read-out
  generalise to goals it never saw, and does that rise with ``D``?). Intervals resample the split's unit:
  episodes, or goals.
* ``starts``: the first frame of ``N`` seeded starts (the hand at its fixed start, not yet moved), for
  several ``N``: there only the drawn goal can say where the goal is, so R^2 above the floor there is the
  encoder seeing the sphere, not the arm reading it. One frame per start needs no rollout, so ``N`` can be
  large where a collection of episodes could not.

Both re-render under the goal probe's conditions (``128``, ``128x0`` goal hidden, ``128x3``) and keep a
random-feature floor. ``python -m probes.goal_count --help``.
"""

from __future__ import annotations

import argparse
import sys
import time
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from eva_lab.encoders.registry import vision_encoder
from eva_lab.encoders.vision import encode_views
from eva_lab.envs import make_env
from eva_lab.envs.base import demo_seed
from eva_lab.envs.metaworld_env import expert
from eva_lab.run import atomic_write_json
from eva_lab.validate import int_at_least, positive_int
from probes.goal_probe import (
    CONTROL,
    ENCODER,
    GOAL_SITE,
    TARGETS,
    VIEWS,
    Condition,
    crossvalidated_predictions,
    draw_goal,
    parse_condition,
    random_floor,
    rendered_states,
    scored,
)

TASK = "reach-v3"
SPLITS = ("episodes", "goals")
"""The cross-validation units: held-out episodes (their goal may be fitted on) and held-out goals (never)."""


def repeated_goals(distinct: int, episodes: int) -> np.ndarray:
    """The goal of each of ``episodes`` episodes: goals ``0 .. distinct - 1`` dealt in turn, so every one of them
    is used, ``episodes // distinct`` times or once more."""
    positive_int("distinct goals", distinct)
    positive_int("episodes", episodes)
    if distinct > episodes:
        raise ValueError(f"{distinct} distinct goals need at least as many episodes, got {episodes}")
    return np.arange(episodes) % distinct


def episode_plan(counts: Sequence[int], episodes: int) -> list[tuple[int, int]]:
    """Every (goal, repeat) some count of distinct goals needs: count ``D``'s ``i``-th episode is the
    ``i // D``-th repeat of goal ``i % D``, so the counts share their episodes (each rolled out once)."""
    plan = {(int(g), i // d) for d in counts for i, g in enumerate(repeated_goals(d, episodes))}
    return sorted(plan)


def noisy_rollout(env: Any, policy: Any, goal: int, repeat: int, noise: float) -> tuple[np.ndarray, np.ndarray, bool]:
    """The states and policy observations of the expert's episode from the start of ``demo_seed(goal)``, its
    actions with Gaussian noise (standard deviation ``noise``) drawn for (goal, repeat), until success or the time
    limit; and whether it succeeded. Nothing is rendered (:class:`_Renderers` renders the probed states)."""
    env.reset(demo_seed(goal))
    rng = np.random.default_rng([goal, repeat, zlib.crc32(env.task.encode())])
    low, high = env.action_bounds
    states, observations, success = [], [], False
    for _ in range(env.max_steps):
        states.append(env.get_state())
        observations.append(np.array(env.policy_observation, dtype=np.float64))
        action = np.clip(policy(env) + rng.normal(0.0, noise, size=low.shape), low, high)
        _, success, done = env.step(action.astype(np.float32), observe=False)
        if success or done:
            break
    return np.stack(states), np.stack(observations), bool(success)


@dataclass
class GoalFrames:
    """Probed frames: features per condition ``(F, D)``, goal and end-effector (cm), episode and goal of each."""

    features: dict[str, torch.Tensor]
    goal_cm: np.ndarray
    ee_cm: np.ndarray
    episode: np.ndarray
    goal: np.ndarray
    succeeded: int = 0


class _Renderers:
    """One environment per condition, reset once and its goal drawn as the condition says; it renders stored
    states only (restoring a state restores the goal site's position, so no reset per episode is needed)."""

    def __init__(self, conditions: Sequence[Condition]) -> None:
        self.conditions = list(conditions)
        self.envs = [make_env(TASK, resolution=c.resolution) for c in self.conditions]
        for condition, env in zip(self.conditions, self.envs):
            env.reset(demo_seed(0))
            if condition.goal_scale != 1.0:
                draw_goal(env, env.model.site_size[env.model.site(GOAL_SITE).id].copy(), condition.goal_scale)
        self.encoder = vision_encoder(ENCODER)

    def features(self, states: np.ndarray) -> dict[str, torch.Tensor]:
        """Each condition's features of ``states``, ``(len(states), D)``."""
        out = {}
        for condition, env in zip(self.conditions, self.envs):
            images, _ = rendered_states(env, states, condition.resolution)
            out[condition.name] = encode_views(self.encoder, images, VIEWS).flatten(1)
        return out

    def close(self) -> None:
        for env in self.envs:
            env.close()


def _gathered(parts: list[tuple[dict[str, torch.Tensor], np.ndarray, int, int]], succeeded: int) -> GoalFrames:
    """Per-episode (features, policy observations, episode, goal) joined into one :class:`GoalFrames`."""
    observations = np.concatenate([obs for _, obs, _, _ in parts])
    (g0, g1), (e0, e1) = TARGETS[TASK][1], CONTROL[1]
    return GoalFrames(
        {name: torch.cat([f[name] for f, _, _, _ in parts]) for name in parts[0][0]},
        observations[:, g0:g1] * 100.0,
        observations[:, e0:e1] * 100.0,
        np.concatenate([np.full(len(obs), e) for _, obs, e, _ in parts]),
        np.concatenate([np.full(len(obs), g) for _, obs, _, g in parts]),
        succeeded,
    )


def episode_frames(
    plan: Sequence[tuple[int, int]], conditions: Sequence[Condition], stride: int, noise: float
) -> GoalFrames:
    """Every ``stride``-th state of each planned (goal, repeat) episode (episode ``i`` is ``plan[i]``)."""
    renderers = _Renderers(conditions)
    env, policy = make_env(TASK, resolution=conditions[0].resolution), expert(TASK)
    parts, succeeded = [], 0
    try:
        for i, (goal, repeat) in enumerate(plan):
            states, observations, success = noisy_rollout(env, policy, goal, repeat, noise)
            parts.append((renderers.features(states[::stride]), observations[::stride], i, goal))
            succeeded += success
    finally:
        env.close()
        renderers.close()
    return _gathered(parts, succeeded)


def start_frames(goals: int, conditions: Sequence[Condition]) -> GoalFrames:
    """The first frame of the starts of ``demo_seed(0 .. goals - 1)``, one episode (and goal) each."""
    renderers = _Renderers(conditions)
    env, parts = make_env(TASK, resolution=conditions[0].resolution), []
    try:
        for goal in range(goals):
            env.reset(demo_seed(goal))
            observation = np.array(env.policy_observation, dtype=np.float64)[None]
            parts.append((renderers.features(env.get_state()[None]), observation, goal, goal))
    finally:
        env.close()
        renderers.close()
    return _gathered(parts, 0)


def subset(frames: GoalFrames, keep: np.ndarray) -> GoalFrames:
    """The frames where ``keep`` (a boolean mask over frames) holds."""
    return GoalFrames(
        {name: x[torch.from_numpy(keep)] for name, x in frames.features.items()},
        frames.goal_cm[keep],
        frames.ee_cm[keep],
        frames.episode[keep],
        frames.goal[keep],
        frames.succeeded,
    )


def split_predictions(
    x: torch.Tensor, ys: Sequence[np.ndarray], frames: GoalFrames, split: str, settings: dict[str, Any]
) -> tuple[list[np.ndarray], np.ndarray]:
    """Out-of-fold predictions of each of ``ys`` from ``x`` (:func:`probes.goal_probe.crossvalidated_predictions`)
    with folds of ``split``'s unit, and that unit per frame: episodes, or goals (then no goal of a held-out frame
    is in its fit, not even from another episode)."""
    if split not in SPLITS:
        raise ValueError(f"split {split!r}: expected one of {SPLITS}")
    groups = frames.episode if split == "episodes" else frames.goal
    args = (settings["folds"], settings["components"], settings["seed"])
    return crossvalidated_predictions(x, list(ys), groups, *args), groups


def split_scores(frames: GoalFrames, condition: str, split: str, settings: dict[str, Any]) -> dict[str, Any]:
    """Goal and end-effector scores (raw features and the random floor) under ``split``'s cross-validation, the
    interval resampling the same unit."""
    floor = random_floor(len(frames.episode), settings["components"], settings["seed"])
    ys = {"goal": frames.goal_cm, "end-effector": frames.ee_cm}
    out: dict[str, Any] = {label: {} for label in ys}
    for rep, x in (("raw", frames.features[condition]), ("random", floor)):
        predictions, groups = split_predictions(x, ys.values(), frames, split, settings)
        for (label, y), prediction in zip(ys.items(), predictions):
            out[label][rep] = scored(y, prediction, groups, settings["n_boot"], settings["seed"])
    return out


def checked_settings(folds: int, components: int, seed: int, n_boot: int, **more: Any) -> dict[str, Any]:
    """The probe's settings, each checked before any work."""
    return {
        "folds": int_at_least("folds", folds, 2, "at least 2 folds"),
        "components": positive_int("components", components),
        "seed": seed,
        "n_boot": positive_int("n_boot", n_boot),
        **more,
    }


def _enough_for_folds(count: int, folds: int, what: str) -> None:
    """Held out one fold of ``count`` groups, the rest must still split into an inner cross-validation."""
    if count - -(-count // folds) < 2:
        raise ValueError(
            f"{count} {what} are too few for {folds}-fold cross-validation: a fit without one fold must keep at "
            "least 2 of them for its inner cross-validation"
        )


def _spread(y: np.ndarray) -> float:
    """RMS distance (cm) of ``y`` from its mean: the RMSE of R^2 = 0."""
    return float(np.sqrt(((y - y.mean(axis=0)) ** 2).sum(axis=1).mean()))


def count_study(
    episodes: int, counts: Sequence[int], conditions: Sequence[Condition], stride: int, noise: float, **probe: Any
) -> dict[str, Any]:
    """``scores[condition][D][split]`` (:func:`split_scores`) of ``episodes`` episodes with ``D`` distinct goals,
    for every ``D`` of ``counts``; ``spread[D]`` the goals' spread (cm); the rollouts' count and successes."""
    if noise < 0 or not np.isfinite(noise):
        raise ValueError(f"noise {noise!r}: expected a finite standard deviation >= 0")
    settings = checked_settings(**probe, stride=positive_int("stride", stride), noise=float(noise), episodes=episodes)
    for count in counts:
        repeated_goals(count, episodes)
        _enough_for_folds(count, settings["folds"], "distinct goals")
    plan = episode_plan(counts, episodes)
    frames = episode_frames(plan, conditions, stride, noise)
    index = {pair: i for i, pair in enumerate(plan)}
    scores: dict[str, Any] = {c.name: {} for c in conditions}
    spread = {}
    for count in counts:
        wanted = [index[(int(g), i // count)] for i, g in enumerate(repeated_goals(count, episodes))]
        part = subset(frames, np.isin(frames.episode, wanted))
        spread[str(count)] = _spread(part.goal_cm)
        for condition in conditions:
            scores[condition.name][str(count)] = {s: split_scores(part, condition.name, s, settings) for s in SPLITS}
    rolled = {"episodes": len(plan), "succeeded": frames.succeeded, "frames": len(frames.episode)}
    return {"scores": scores, "spread": spread, "rollouts": rolled, "settings": settings}


def starts_study(counts: Sequence[int], conditions: Sequence[Condition], **probe: Any) -> dict[str, Any]:
    """``scores[condition][N]``: the goal from the first frames of ``N`` seeded starts (held-out goals), for every
    ``N`` of ``counts``; ``spread[N]`` the goals' spread (cm)."""
    settings = checked_settings(**probe)
    for count in counts:
        _enough_for_folds(count, settings["folds"], "starts")
    frames = start_frames(max(counts), conditions)
    scores: dict[str, Any] = {c.name: {} for c in conditions}
    spread = {}
    for count in counts:
        part = subset(frames, frames.goal < count)
        spread[str(count)] = _spread(part.goal_cm)
        for condition in conditions:
            scores[condition.name][str(count)] = split_scores(part, condition.name, "goals", settings)["goal"]
    return {"scores": scores, "spread": spread, "settings": settings}


# -- the command ----------------------------------------------------------------------------------
def _arguments(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m probes.goal_count",
        description="Reach's goal in the frozen features at a fixed number of episodes with fewer or more distinct "
        "goals (episodes), and from the first frames of many starts (starts).",
    )
    commands = parser.add_subparsers(dest="test", required=True)
    episodes = commands.add_parser("episodes", help="EPISODES episodes with D distinct goals, for each D of DISTINCT")
    episodes.add_argument("--episodes", type=int, default=80)
    episodes.add_argument("--distinct", type=int, nargs="+", default=[10, 20, 40, 80])
    episodes.add_argument("--stride", type=int, default=10, help="probe every STRIDE-th state of an episode")
    episodes.add_argument("--noise", type=float, default=0.3, help="the expert's action noise (standard deviation)")
    starts = commands.add_parser("starts", help="the first frames of N seeded starts, for each N of GOALS")
    starts.add_argument("--goals", type=int, nargs="+", default=[50, 100, 200, 400])
    for command in (episodes, starts):
        command.add_argument("--out", type=Path, required=True, help="folder for the JSON result and its PNG")
        command.add_argument("--conditions", nargs="+", default=["128", "128x0"], help="as probes.goal_probe's")
        command.add_argument("--folds", type=int, default=5)
        command.add_argument("--components", type=int, default=128)
        command.add_argument("--seed", type=int, default=0)
        command.add_argument("--n-boot", type=int, default=2000)
        command.add_argument("--document", type=Path, help="Markdown file whose generated block gets the table")
        command.add_argument(
            "--block", help="name of the document's generated block to fill (default: goal-count or starts)"
        )
    return parser.parse_args(argv)


def _check_document(document: Path, block: str) -> None:
    """``document`` holds the generated block ``block``'s markers (checked before any work)."""
    from probes.goal_probe_table import checked_document

    try:
        checked_document(document, block)
    except ValueError as err:
        raise ValueError(f"--block {block}: {err}") from None


def _measured(args: argparse.Namespace, block: str) -> dict[str, Any]:
    conditions = [parse_condition(c) for c in args.conditions]
    if args.document is not None:
        _check_document(args.document, block)
    probe = {"folds": args.folds, "components": args.components, "seed": args.seed, "n_boot": args.n_boot}
    if args.test == "episodes":
        return count_study(args.episodes, args.distinct, conditions, args.stride, args.noise, **probe)
    return starts_study(args.goals, conditions, **probe)


def main(argv: Sequence[str] | None = None) -> int:
    """Run one test; write ``OUT/goal-count.json`` or ``OUT/first-frames.json``, its PNG and (``--document``) its
    generated block (``--block``, by default ``goal-count`` or ``starts``)."""
    from eva_lab.provenance import git_commit, hardware
    from probes.common import save_figure
    from probes.goal_count_table import count_text, draw_curves, starts_text
    from probes.goal_probe_table import splice

    args = _arguments(argv)
    name, block = ("goal-count", "goal-count") if args.test == "episodes" else ("first-frames", "starts")
    block = args.block or block
    start = time.time()
    try:
        result = _measured(args, block)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    splits = SPLITS if args.test == "episodes" else ("",)
    figure = save_figure(draw_curves(result, splits), args.out / f"{name}.png")
    now = time.time()
    provenance = {
        "commit": git_commit(),
        "machine": hardware(),
        "minutes": (now - start) / 60,
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(now)),
    }
    atomic_write_json(args.out / f"{name}.json", {**result, "provenance": provenance})
    if args.document is not None:
        relative = str(figure.resolve().relative_to(args.document.resolve().parent))
        text = (count_text if args.test == "episodes" else starts_text)(result, provenance, relative)
        splice(args.document, text, block)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
