"""English instructions for Meta-World tasks: several paraphrases per task.

The last `HELD_OUT` paraphrases of every task are never written into collected data; evaluation
can use them to test whether a policy follows paraphrases it has not seen.
"""

from __future__ import annotations

import numpy as np

HELD_OUT = 2

_PARAPHRASES: dict[str, list[str]] = {
    "reach-v3": [
        "reach the red goal marker",
        "move the gripper to the goal",
        "touch the target point with the gripper",
        "bring the end effector to the marked spot",
        "go to the red dot",
    ],
    "push-v3": [
        "push the puck to the goal",
        "slide the puck onto the green marker",
        "shove the red puck to the target",
        "move the puck along the table to the goal spot",
        "nudge the puck until it reaches the marker",
    ],
    "pick-place-v3": [
        "pick up the puck and place it at the goal",
        "grasp the puck and put it on the blue marker",
        "lift the puck and move it to the target",
        "take the puck and set it down at the goal point",
        "pick the red puck and drop it at the marker",
    ],
    "door-open-v3": [
        "open the door",
        "swing the door open",
        "pull the door open by its handle",
        "open the safe door",
        "grab the handle and open the door",
    ],
    "drawer-open-v3": [
        "open the drawer",
        "pull the drawer out",
        "slide the drawer open",
        "pull the green drawer open",
        "grab the drawer handle and pull",
    ],
    "drawer-close-v3": [
        "close the drawer",
        "push the drawer shut",
        "slide the drawer closed",
        "push the green drawer in",
        "shut the open drawer",
    ],
    "button-press-topdown-v3": [
        "press the button from the top",
        "push the red button down",
        "press down on the button",
        "hit the button from above",
        "push the button into its box",
    ],
    "peg-insert-side-v3": [
        "insert the peg into the hole",
        "put the peg into the side hole",
        "pick up the peg and slide it into the box",
        "grasp the green peg and insert it sideways",
        "fit the peg into the hole in the red box",
    ],
    "window-open-v3": [
        "open the window",
        "slide the window open",
        "push the window sash to open it",
        "move the window to the open position",
        "slide the window pane aside to open it",
    ],
    "window-close-v3": [
        "close the window",
        "slide the window shut",
        "push the window sash closed",
        "move the window to the closed position",
        "slide the window pane back to close it",
    ],
}


def _generic(task: str) -> list[str]:
    words = task.removesuffix("-v3").replace("-", " ")
    return [f"{words}", f"do the {words} task", f"please {words}", f"{words} now", f"complete: {words}"]


def paraphrases(task: str) -> list[str]:
    return _PARAPHRASES.get(task) or _generic(task)


def training_instructions(task: str) -> list[str]:
    return paraphrases(task)[:-HELD_OUT]


def held_out_instructions(task: str) -> list[str]:
    return paraphrases(task)[-HELD_OUT:]


def sample_instruction(task: str, rng: np.random.Generator) -> str:
    options = training_instructions(task)
    return options[int(rng.integers(len(options)))]
