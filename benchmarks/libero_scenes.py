"""How much LIBERO's scenes differ: per object, the spread of its position over LIBERO's fixed initial states
and over scenes drawn by LIBERO's placement sampler (`lerobot-vla-data libero --init-states sampled`).

    python benchmarks/libero_scenes.py --suite libero_object --task-id 0 --scenes 20 \
        --output benchmarks/results/libero_scenes.md

Positions are read after LeRobot's `LiberoEnv.reset` (fixed states 0 .. scenes - 1; sampler seeds the same).
Needs the `libero` extra and `lerobot-vla-libero setup` (scripts/setup.sh does both).
"""

from __future__ import annotations

import argparse

import numpy as np
from _common import publish

from lerobot_vla_ext.data.libero import make_env
from lerobot_vla_ext.tools.main_job.report import machine_description


def positions(suite: str, task_id: int, scenes: int, sampled: bool) -> tuple[list[str], str, np.ndarray]:
    """(object names, the task's instruction, (scenes, objects, 2) horizontal positions in cm)."""
    env = make_env(suite, task_id, 32, 10, sampled=sampled)
    rows = []
    for scene in range(scenes):
        if not sampled:
            env.init_state_id = scene
        env.reset(seed=scene)
        states = env._env.env.object_states_dict  # noqa: SLF001
        names = sorted(states)
        # copies: after a soft reset the simulator's arrays are the same buffers as before it
        rows.append([np.array(states[name].get_geom_state()["pos"][:2]) * 100 for name in names])
    description = env.task_description
    env.close()
    return names, description, np.array(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", default="libero_object")
    parser.add_argument("--task-id", type=int, default=0)
    parser.add_argument("--scenes", type=int, default=20)
    parser.add_argument("--output", default=None)
    args = parser.parse_args()
    names, description, fixed = positions(args.suite, args.task_id, args.scenes, sampled=False)
    _, _, sampled = positions(args.suite, args.task_id, args.scenes, sampled=True)
    lines = [
        f"# LIBERO scene spread: {args.suite} task {args.task_id} ({description!r})",
        "",
        f"Machine: {machine_description()}. Per object, the standard deviation (cm, x and y) of its position over "
        f"{args.scenes} scenes: LIBERO's fixed initial states 0-{args.scenes - 1}, and the placement sampler's "
        f"seeds 0-{args.scenes - 1}.",
        "",
        "| object | fixed: std x, y | sampled: std x, y | fixed: mean x, y | sampled: mean x, y |",
        "|---|---|---|---|---|",
    ]
    for i, name in enumerate(names):
        cells = [
            ", ".join(f"{v:.2f}" for v in stat)
            for stat in (fixed[:, i].std(0), sampled[:, i].std(0), fixed[:, i].mean(0), sampled[:, i].mean(0))
        ]
        lines.append(f"| {name} | {' | '.join(cells)} |")
    for label, values in (("fixed", fixed), ("sampled", sampled)):
        lines.append(f"\nLargest range of any object ({label}): {(values.max(0) - values.min(0)).max():.2f} cm.")
    publish(lines, args.output)


if __name__ == "__main__":
    main()
