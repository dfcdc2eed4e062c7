"""One-line language instructions for the 50 Meta-World v3 tasks.

Meta-World has no language annotations; these are our own, one short imperative sentence per
task, written so that tasks sharing a scene (press vs. pull, open vs. close, top-down vs. side)
are told apart by their words alone.
"""

from __future__ import annotations

INSTRUCTIONS: dict[str, str] = {
    "assembly-v3": "Pick up the ring nut and fit it over the peg.",
    "basketball-v3": "Pick up the ball and dunk it through the hoop.",
    "bin-picking-v3": "Move the puck from the left bin into the right bin.",
    "box-close-v3": "Pick up the lid and put it on the box.",
    "button-press-topdown-v3": "Press the button down from above.",
    "button-press-topdown-wall-v3": "Reach past the wall and press the button down from above.",
    "button-press-v3": "Push the button on the front of the box.",
    "button-press-wall-v3": "Reach around the wall and push the button on the front of the box.",
    "coffee-button-v3": "Press the button on the coffee machine.",
    "coffee-pull-v3": "Pull the mug out from under the coffee machine.",
    "coffee-push-v3": "Slide the mug under the coffee machine's spout.",
    "dial-turn-v3": "Turn the dial around to the goal mark.",
    "disassemble-v3": "Lift the ring nut up and off the peg.",
    "door-close-v3": "Swing the open door shut.",
    "door-lock-v3": "Turn the door's lock knob down to lock it.",
    "door-open-v3": "Pull the door open by its handle.",
    "door-unlock-v3": "Turn the door's lock knob up to unlock it.",
    "drawer-close-v3": "Push the drawer closed.",
    "drawer-open-v3": "Pull the drawer open by its handle.",
    "faucet-close-v3": "Turn the faucet handle to close the tap.",
    "faucet-open-v3": "Turn the faucet handle to open the tap.",
    "hammer-v3": "Pick up the hammer and drive the nail into the wall.",
    "hand-insert-v3": "Put the gripper down into the hole in the table.",
    "handle-press-side-v3": "Press the side handle down.",
    "handle-press-v3": "Press the handle in front of you down.",
    "handle-pull-side-v3": "Pull the side handle up.",
    "handle-pull-v3": "Pull the handle in front of you up.",
    "lever-pull-v3": "Pull the lever up until it stands upright.",
    "peg-insert-side-v3": "Pick up the peg and push it sideways into the hole.",
    "peg-unplug-side-v3": "Pull the peg sideways out of its socket.",
    "pick-out-of-hole-v3": "Lift the puck out of the hole and up to the goal.",
    "pick-place-v3": "Pick up the puck and place it at the goal.",
    "pick-place-wall-v3": "Pick up the puck, carry it over the wall and place it at the goal.",
    "plate-slide-back-side-v3": "Slide the plate sideways out of the cabinet.",
    "plate-slide-back-v3": "Slide the plate out of the cabinet towards you.",
    "plate-slide-side-v3": "Slide the plate sideways into the cabinet.",
    "plate-slide-v3": "Slide the plate forward into the cabinet.",
    "push-back-v3": "Pull the puck back towards you to the goal.",
    "push-v3": "Push the puck across the table to the goal.",
    "push-wall-v3": "Push the puck around the wall to the goal.",
    "reach-v3": "Move the gripper to the goal position.",
    "reach-wall-v3": "Reach over the wall to the goal position.",
    "shelf-place-v3": "Pick up the puck and put it on the shelf.",
    "soccer-v3": "Push the ball into the soccer goal.",
    "stick-pull-v3": "Grab the stick and use it to pull the thermos to the goal.",
    "stick-push-v3": "Grab the stick and use it to push the thermos to the goal.",
    "sweep-into-v3": "Sweep the puck into the hole in the table.",
    "sweep-v3": "Sweep the puck off the edge of the table.",
    "window-close-v3": "Slide the window closed.",
    "window-open-v3": "Slide the window open.",
}


def instruction(task: str) -> str:
    """The instruction for a Meta-World task (``"reach-v3"`` or ``"reach"``)."""
    name = task if task.endswith("-v3") else f"{task}-v3"
    if name not in INSTRUCTIONS:
        raise ValueError(
            f"no instruction for task {task!r}; expected one of the 50 Meta-World v3 tasks, e.g. 'reach-v3'"
        )
    return INSTRUCTIONS[name]
