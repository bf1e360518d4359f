"""Paraphrased instructions for MetaWorld tasks, so that a probe can be tested on instructions it never saw.

The SWOL paper's semantic probe (appendix C.1) is tested on unseen, paraphrased instructions; with one
instruction per task the task label sits in the language tokens themselves, and any layer reads it. Each task
below has hand-written paraphrases that change the content words, not only a frame around them (the first is
LeRobot's own description, the one `lerobot-eval` shows). `lerobot-vla-data metaworld --instructions-per-task
n` labels episode k of a task with paraphrase k mod n; the maker record stores each episode's index.
"""

from __future__ import annotations

PARAPHRASES: dict[str, tuple[str, ...]] = {
    "reach-v3": ("Reach a goal position", "Move the gripper to the target spot",
                 "Bring the hand over to the marked point", "Go to the destination"),
    "push-v3": ("Push the puck to a goal", "Slide the disc over to the target", "Shove the round block onto the mark",
                "Nudge the hockey piece to its spot"),
    "button-press-v3": ("Press a button", "Push the switch down", "Hit the plunger", "Tap the key in front of you"),
    "drawer-open-v3": ("Open a drawer", "Pull the drawer out", "Slide the cabinet tray toward you",
                       "Draw the compartment open"),
    "drawer-close-v3": ("Push and close a drawer", "Shut the drawer", "Slide the tray back in",
                        "Close the compartment"),
    "door-open-v3": ("Open a door with a revolving joint", "Swing the door open", "Pull the hinged panel wide",
                     "Rotate the door on its hinge"),
    "window-open-v3": ("Push and open a window", "Slide the window open", "Move the pane aside",
                       "Open the sliding sash"),
    "window-close-v3": ("Push and close a window", "Slide the window shut", "Move the pane back",
                        "Close the sliding sash"),
    "pick-place-v3": ("Pick and place a puck to a goal", "Lift the disc and set it on the target",
                      "Grab the round block and drop it at the mark", "Carry the hockey piece to its spot"),
    "peg-insert-side-v3": ("Insert a peg sideways", "Slide the pin into the hole from the side",
                           "Push the rod into the socket horizontally", "Fit the stick into the opening"),
}  # fmt: skip


def instruction(task: str, episode: int, count: int) -> tuple[str | None, int]:
    """(text, index) of the instruction of a task's `episode`-th episode when it uses `count` paraphrases
    (text None for count 1: the env's description)."""
    if count == 1:
        return None, 0  # the env's own description
    if task not in PARAPHRASES or len(PARAPHRASES[task]) < count:
        have = len(PARAPHRASES.get(task, ()))
        raise ValueError(
            f"`--instructions-per-task` {count}: task {task!r} has {have} paraphrases in "
            f"lerobot_vla_ext/data/instructions.py (tasks with {count}: "
            f"{sorted(t for t, p in PARAPHRASES.items() if len(p) >= count)})."
        )
    index = episode % count
    return PARAPHRASES[task][index], index
