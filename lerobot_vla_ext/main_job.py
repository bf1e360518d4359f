"""The main job: make MetaWorld demonstrations, train a policy with lerobot-train, evaluate it with
lerobot-eval in the matching simulator, and print the success rate.

Stages write under `--output-dir` and are skipped when already finished, so an interrupted run continues:
    dataset/            lerobot-vla-data metaworld (scripted experts)
    train/              lerobot-train --config_path=configs/act_metaworld_cpu.json (resumed with --resume)
    eval/eval_info.json lerobot-eval --env.type=vla_ext_metaworld at the dataset's resolution and camera
    summary.json        what was run and the success rates

    scripts/main.sh                 # default: 10-20 minutes on a 2-core CPU
    scripts/main.sh --quick         # a 1-2 minute smoke run of every stage
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from lerobot_vla_ext.data.metaworld import MetaworldMakerConfig, make_metaworld_dataset
from lerobot_vla_ext.data.writer import read_maker_record
from lerobot_vla_ext.envs.metaworld import resolve_tasks

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_TRAIN_CONFIG = REPO_ROOT / "configs" / "act_metaworld_cpu.json"
QUICK = {"episodes_per_task": 2, "steps": 10, "eval_episodes": 1, "eval_episode_length": 10}


def _cli(name: str) -> str:
    """The console script `name` of this Python environment (lerobot-train, lerobot-eval)."""
    beside = Path(sys.executable).with_name(name)
    found = str(beside) if beside.exists() else shutil.which(name)
    if found is None:
        raise FileNotFoundError(f"`{name}` is not installed beside {sys.executable}; install the project first.")
    return found


def _run(command: list[str], log_path: Path) -> None:
    print(f"$ {' '.join(command)}\n  (log: {log_path})", flush=True)
    env = {"MUJOCO_GL": "osmesa", "PYOPENGL_PLATFORM": "osmesa", **os.environ}
    with open(log_path, "a") as log:
        process = subprocess.run(command, stdout=log, stderr=subprocess.STDOUT, env=env, check=False)
    if process.returncode != 0:
        tail = "".join(log_path.read_text().splitlines(keepends=True)[-30:])
        raise RuntimeError(
            f"{command[0]} failed with exit code {process.returncode}; last lines of {log_path}:\n{tail}"
        )


def make_dataset_stage(args: argparse.Namespace, root: Path) -> None:
    cfg = MetaworldMakerConfig(
        root=root,
        tasks=args.tasks,
        episodes_per_task=args.episodes_per_task,
        image_height=args.image_size,
        image_width=args.image_size,
        seed=args.seed,
    )
    if root.exists():
        made_with = read_maker_record(root)["options"]
        wanted = {"tasks": args.tasks, "episodes_per_task": args.episodes_per_task, "image_height": args.image_size}
        if any(made_with[key] != value for key, value in wanted.items()):
            raise ValueError(
                f"{root} was made with {made_with}, not {wanted}. Use another --output-dir or delete {root}."
            )
        print(f"[dataset] reusing {root}")
        return
    print(f"[dataset] {args.episodes_per_task} expert episodes per task for {args.tasks} -> {root}", flush=True)
    make_metaworld_dataset(cfg)
    record = read_maker_record(root)
    for task, stats in record["tasks"].items():
        print(f"[dataset]   {task}: expert success {stats['successes']}/{stats['attempts']}")


def train_stage(args: argparse.Namespace, dataset_root: Path, train_dir: Path) -> Path:
    checkpoint = train_dir / "checkpoints" / "last" / "pretrained_model"
    state = train_dir / "checkpoints" / "last" / "training_state" / "training_step.json"
    if state.exists() and json.loads(state.read_text())["step"] >= args.steps:
        print(f"[train] reusing {checkpoint}")
        return checkpoint
    if state.exists():
        print(f"[train] resuming {train_dir}", flush=True)
        command = [_cli("lerobot-train"), f"--config_path={checkpoint / 'train_config.json'}", "--resume=true"]
    else:
        if train_dir.exists():
            shutil.rmtree(train_dir)  # started but never reached its first checkpoint: nothing to resume
        command = [
            _cli("lerobot-train"),
            f"--config_path={args.train_config}",
            "--dataset.repo_id=local/metaworld",
            f"--dataset.root={dataset_root}",
            f"--steps={args.steps}",
            f"--save_freq={min(args.steps, 1000)}",
            f"--seed={args.seed}",
            f"--output_dir={train_dir}",
        ]
    _run(command, train_dir.parent / "train.log")
    return checkpoint


def eval_stage(args: argparse.Namespace, checkpoint: Path, eval_dir: Path) -> dict:
    info_path = eval_dir / "eval_info.json"
    if not info_path.exists():
        if eval_dir.exists():
            shutil.rmtree(eval_dir)
        command = [
            _cli("lerobot-eval"),
            f"--policy.path={checkpoint}",
            "--policy.device=cpu",
            "--env.type=vla_ext_metaworld",
            f"--env.task={args.tasks}",
            f"--env.observation_height={args.image_size}",
            f"--env.observation_width={args.image_size}",
            f"--env.episode_length={args.eval_episode_length}",
            f"--eval.n_episodes={args.eval_episodes}",
            f"--eval.batch_size={min(args.eval_episodes, 5)}",
            f"--seed={args.seed + 1000}",  # eval scenes differ from the training episodes' seeds
            f"--output_dir={eval_dir}",
        ]
        _run(command, eval_dir.parent / "eval.log")
    return json.loads(info_path.read_text())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="lerobot-vla-main", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--output-dir", type=Path, default=Path("outputs/main"), help="Where every stage writes.")
    parser.add_argument("--tasks", default="button-press-v3", help="MetaWorld task(s) or group (default: %(default)s).")
    parser.add_argument(
        "--episodes-per-task", type=int, default=30, help="Expert episodes per task (default: %(default)s)."
    )
    parser.add_argument(
        "--image-size", type=int, default=64, help="Square image size in pixels (default: %(default)s)."
    )
    parser.add_argument("--steps", type=int, default=2500, help="Training steps (default: %(default)s).")
    parser.add_argument("--eval-episodes", type=int, default=10, help="Eval episodes per task (default: %(default)s).")
    parser.add_argument("--eval-episode-length", type=int, default=200, help="Eval step limit (default: %(default)s).")
    parser.add_argument("--seed", type=int, default=0, help="Seed of data, training and eval (default: %(default)s).")
    parser.add_argument("--train-config", type=Path, default=DEFAULT_TRAIN_CONFIG, help="lerobot-train config file.")
    parser.add_argument("--quick", action="store_true", help=f"Smoke run of every stage: {QUICK}.")
    args = parser.parse_args(argv)
    if args.quick:
        vars(args).update(QUICK)
        if args.output_dir == Path("outputs/main"):
            args.output_dir = Path("outputs/main-quick")
    for name in ("episodes_per_task", "steps", "eval_episodes", "eval_episode_length"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")

    started = time.perf_counter()
    out = args.output_dir.resolve()
    out.mkdir(parents=True, exist_ok=True)
    make_dataset_stage(args, out / "dataset")
    checkpoint = train_stage(args, out / "dataset", out / "train")
    info = eval_stage(args, checkpoint, out / "eval")

    task_names = resolve_tasks(args.tasks)
    per_task = {
        task_names[entry["task_id"]]: 100.0 * sum(entry["metrics"]["successes"]) / len(entry["metrics"]["successes"])
        for entry in info["per_task"]
    }
    overall = info["overall"]
    summary = {
        "tasks": args.tasks,
        "policy": str(args.train_config),
        "steps": args.steps,
        "eval_episodes": overall["n_episodes"],
        "success_rate_pct": overall["pc_success"],
        "per_task_success_rate_pct": per_task,
        "checkpoint": str(checkpoint),
        "wall_s": round(time.perf_counter() - started, 1),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    for task, rate in per_task.items():
        print(f"  {task}: {rate:.1f}%")
    print(
        f"\nSuccess rate ({overall['n_episodes']} lerobot-eval episodes on {args.tasks}): {overall['pc_success']:.1f}%"
    )
    print(f"Summary: {out / 'summary.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
