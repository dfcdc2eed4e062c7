"""Steering in closed loop: does moving c_t along the goal probe move where the robot goes?

Each start of the evaluation split (``eva_lab.envs.base.eval_seed``; never a training start) is
run twice through the decision loop (eva_lab/loop.py: decide -> execute K -> re-plan) for
``max_steps`` steps, with every decision's c_t moved by -dose and by +dose cm along one axis of
the goal probe (probes/steering.py: the least-norm offset, added at ``world_model.current_out``).
The response is the end effector's final position difference along that axis, in the
simulator, divided by the dose difference (cm per cm: 1 means the robot goes where the steered
goal is). Its mean over starts carries a 95% interval (each start its own cluster).
"""

from __future__ import annotations

import numpy as np
import torch

from eva_lab.envs.base import eval_seed
from eva_lab.model.hooks import patching
from eva_lab.stats.resampling import cluster_bootstrap
from eva_lab.validate import positive_int

DOSE = 4.0
N_BOOT = 2_000


def final_position(agent, env, seed: int, offset: torch.Tensor, max_steps: int) -> np.ndarray:
    """The end effector's position (cm) after one steered episode from ``seed`` (at most ``max_steps`` steps)."""
    from eva_lab.loop import DecisionLoop, DecisionSettings

    loop = DecisionLoop(agent, env, DecisionSettings(max_steps=max_steps))
    with patching(agent.model, {"world_model.current_out": lambda c_t: c_t + offset.to(c_t)}):
        loop.reset(seed)
        while not loop.finished:
            loop.step()
    return np.asarray(env.policy_observation[:3], dtype=np.float64) * 100.0


def closed_loop_slopes(
    run_dir, checkpoint: str, task: str, offsets: dict[str, np.ndarray], starts: int, max_steps: int, seed: int
) -> dict[str, dict[str, float]]:
    """Per axis, the mean final-position response (cm per cm) over ``starts`` evaluation starts (module docstring)."""
    from eva_lab.agent import EvaAgent
    from eva_lab.envs import make_env

    positive_int("starts", starts)
    positive_int("max_steps", max_steps)
    agent = EvaAgent.from_run(run_dir, checkpoint)
    env = make_env(task, resolution=agent.config.vision.resolution)
    shape = (agent.config.vision.num_tokens, agent.config.world_model.dim)
    try:
        slopes = {}
        for i, (axis, per_cm) in enumerate(offsets.items()):
            offset = torch.from_numpy(DOSE * per_cm).reshape(shape).float()
            responses = []
            for start in range(starts):
                moved = [final_position(agent, env, eval_seed(start), sign * offset, max_steps) for sign in (-1, 1)]
                responses.append((moved[1] - moved[0])[i] / (2 * DOSE))
            slopes[axis] = cluster_bootstrap(np.asarray(responses), None, N_BOOT, seed).to_dict()
        return slopes
    finally:
        env.close()
