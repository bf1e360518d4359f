"""Scripted LIBERO expert: success, episode length and wall time per task of each suite.

    python benchmarks/libero_expert.py --suites libero_object,libero_spatial,libero_goal --init-states 49 \
        --output benchmarks/results/libero_expert.md

Tasks whose BDDL goal is not one pick-and-place are listed with their goal, not attempted. Needs the `libero`
extra and `lerobot-vla-libero setup` (scripts/setup.sh does both).
"""

from __future__ import annotations

import argparse
import time

from _common import publish

from lerobot_vla_ext.data.libero import make_env, pick_and_place, rollout
from lerobot_vla_ext.tools.main_job.report import machine_description


def sweep(suite: str, task_id: int, init_states: list[int], image_size: int, max_steps: int) -> str:
    started = time.perf_counter()
    env = make_env(suite, task_id, image_size, max_steps)
    env.init_state_id = init_states[0]
    env.reset(seed=init_states[0])  # the first reset builds the MuJoCo model
    build_s = time.perf_counter() - started
    try:
        relation = pick_and_place(env._env.env)[2]  # noqa: SLF001
    except ValueError:
        goal = env._env.env.parsed_problem["goal_state"]  # noqa: SLF001
        env.close()
        return f"| {task_id} | {env.task_description} | not one pick-and-place: `{goal}` | | | |"
    successes, lengths, seconds = 0, [], []
    for init_state in init_states:
        started = time.perf_counter()
        success, length = rollout(env, init_state, max_steps)
        seconds.append(time.perf_counter() - started)
        successes += success
        lengths.append(length)
    env.close()
    return (
        f"| {task_id} | {env.task_description} | {relation} | {successes}/{len(init_states)} | "
        f"{', '.join(map(str, lengths))} | {sum(seconds) / len(seconds):.1f} (build {build_s:.0f}) |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suites", default="libero_object,libero_spatial,libero_goal")
    parser.add_argument("--task-ids", default="0,1,2,3,4,5,6,7,8,9")
    parser.add_argument("--init-states", default="49", help="Comma list of LIBERO initial-state ids.")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--max-steps", type=int, default=400)
    parser.add_argument("--output", default=None)
    args = parser.parse_args()
    init_states = [int(i) for i in args.init_states.split(",")]
    lines = [
        f"# Scripted LIBERO expert, initial states {init_states}",
        "",
        f"Machine: {machine_description()}. Cameras {args.image_size}x{args.image_size}, "
        f"{args.max_steps}-step limit, LIBERO's own success check.",
    ]
    for suite in args.suites.split(","):
        lines += ["", f"## {suite}", "", "| task | instruction | goal | success | steps | s per episode |",
                  "|---:|---|---|---:|---|---:|"]  # fmt: skip
        for task_id in [int(i) for i in args.task_ids.split(",")]:
            lines.append(sweep(suite, task_id, init_states, args.image_size, args.max_steps))
            print(lines[-1], flush=True)
    publish(lines, args.output)


if __name__ == "__main__":
    main()
