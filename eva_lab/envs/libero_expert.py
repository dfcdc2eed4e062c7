"""A scripted expert for LIBERO's pick-and-place tasks, from the simulator's object and fixture poses.

LIBERO ships human demonstrations only, on a hub this toolkit may not reach; its simulator, though,
exposes every object's pose, so a short state machine can place an object in a receptacle the way
the paper's demonstrations do (Sec. 4, LIBERO-Object): hover above the object, descend to its
centre, close the gripper, lift, carry above the receptacle, release. :class:`PickPlaceExpert` reads
the phase from the state alone (the gripper's opening and where the object is), so it can take
over any state of an episode, as on-policy labelling asks. Actions are LIBERO's 7-d OSC deltas in
[-1, 1]; the hand keeps its start orientation (top-down), which suits the suite's upright objects.
"""

from __future__ import annotations

import mujoco
import numpy as np

from eva_lab.envs.libero_env import LiberoEnv, parse_task

VISUAL_GROUP = 1
"""robosuite's visual geoms; their bounding boxes give an object's centre and height."""
GAIN = 10.0
"""Action per metre of position error (an action of 1 asks the OSC controller for 5 cm)."""
HOVER = 0.10
"""Height above the object's centre the hand approaches from, in metres."""
CARRY = 0.28
"""Height (world z) the object is carried at."""
RELEASE_ABOVE = 0.10
"""Height above the receptacle's top the object is released from."""
ALIGN = 0.012
"""Horizontal distance within which the hand counts as over its target, in metres."""
NEAR = 0.012
"""Distance within which the hand counts as at a position, in metres."""
REACH = 0.035
"""How far below an object's top the fingertips go before the palm would touch it: tall objects are grasped there."""
HELD = 0.04
"""An object within this distance of a closed hand is held."""
OPEN_WIDTH = 0.07
"""Finger opening (metres, both fingers) above which the gripper counts as open."""
STILL = 0.02
"""Finger speed (m/s) below which a closing gripper has settled on the object."""
OPEN, CLOSE = -1.0, 1.0


def _visual_box(model: mujoco.MjModel, data: mujoco.MjData, body: int) -> tuple[np.ndarray, float]:
    """World centre and top of the visual geoms of ``body`` and its children."""
    geoms = [
        g
        for g in range(model.ngeom)
        if model.geom_group[g] == VISUAL_GROUP
        and body in (model.geom_bodyid[g], model.body_parentid[model.geom_bodyid[g]])
    ]
    if not geoms:
        raise ValueError(f"body {model.body(body).name!r} has no visual geoms to locate it by")
    centres = [data.geom_xpos[g] + data.geom_xmat[g].reshape(3, 3) @ model.geom_aabb[g][:3] for g in geoms]
    tops = [c[2] + np.abs(data.geom_xmat[g].reshape(3, 3))[2] @ model.geom_aabb[g][3:] for g, c in zip(geoms, centres)]
    return np.mean(centres, axis=0), float(max(tops))


class PickPlaceExpert:
    """Places ``env``'s object of interest in its receptacle (LIBERO-Object: ``pick X and place it in the basket``).

    Call it with the environment to get the next action; it keeps no memory between calls.
    """

    def __call__(self, env: LiberoEnv) -> np.ndarray:
        obj, receptacle = env.objects_of_interest
        model, data = env.model, env.data
        centre, height = _visual_box(model, data, model.body(obj).id)
        centre[2] = max(centre[2], height - REACH)
        target, top = _visual_box(model, data, model.body(receptacle).id)
        hand = env.ee_pos
        width, speed = env.gripper_opening
        closed = width < OPEN_WIDTH
        if closed and np.linalg.norm(centre - hand) < HELD:
            if speed > STILL:
                return self._act(hand, hand, CLOSE)
            above = np.array([target[0], target[1], max(CARRY, top + RELEASE_ABOVE)])
            if np.linalg.norm((above - hand)[:2]) < ALIGN:
                return self._act(hand, above, OPEN)
            if hand[2] < above[2] - 2 * NEAR:
                return self._act(hand, np.array([hand[0], hand[1], above[2]]), CLOSE)
            return self._act(hand, above, CLOSE)
        if np.linalg.norm((centre - hand)[:2]) > ALIGN:
            hover = np.array([centre[0], centre[1], max(hand[2], centre[2] + HOVER)])
            return self._act(hand, hover, OPEN)
        if hand[2] - centre[2] > NEAR:
            return self._act(hand, centre, OPEN)
        return self._act(hand, centre, CLOSE)

    @staticmethod
    def _act(hand: np.ndarray, goal: np.ndarray, gripper: float) -> np.ndarray:
        move = np.clip(GAIN * (goal - hand), -1.0, 1.0)
        return np.array([*move, 0.0, 0.0, 0.0, gripper], dtype=np.float64)


EXPERT_SUITES = ("libero_object",)
"""LIBERO suites whose every task :class:`PickPlaceExpert` solves (LIBERO-Object: 80/80 of the init states tried)."""


def expert_for(task: str) -> PickPlaceExpert:
    """The scripted expert of LIBERO ``task`` (``"libero:libero_object/..."``); ``ValueError`` for other suites."""
    suite, _ = parse_task(task)
    if suite not in EXPERT_SUITES:
        raise ValueError(
            f"no scripted expert for {task!r}: the pick-and-place expert covers the LIBERO suites {list(EXPERT_SUITES)}"
        )
    return PickPlaceExpert()
