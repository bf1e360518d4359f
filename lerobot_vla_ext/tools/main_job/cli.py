"""`lerobot-vla-main`: the three methods trained and evaluated against their bases, side by side, in one command.

    datasets   lerobot-vla-data makers: MetaWorld and LIBERO-Object scripted experts, MVP's memory-cue task
    train      lerobot-train of every run with the same data, steps and seed (CPU presets in configs/):
               PI05 vs GF-VLA vs SWOL-PI05 and MVP K=8 vs K=0 on MetaWorld; PI05 vs GF-VLA (transport, fixed
               and random gates) on LIBERO-Object; MVP K=8 vs K=0 on the memory task
    eval       lerobot-eval of every checkpoint without perturbation and with each perturbation kind
               (cosine, sine, cosine+sine observation signals; the per-episode action-frame rotation)
    report     report.md, success.png (95 % Wilson intervals), training.png (loss, GateFlow's gate, SWOL
               loss), summary.json

Every stage writes under --output-dir and is skipped when finished, so an interrupted run continues from
the last finished stage: datasets and finished checkpoints are reused, an unfinished training resumes from
its last checkpoint through `lerobot-train --resume=true`, finished evaluations are kept.

    scripts/main.sh --quick     # every stage at smoke size: about 10 minutes on a 2-core CPU
    scripts/main.sh             # the full comparison (prints its expected time first)
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
from pathlib import Path

from lerobot_vla_ext.cli import LeRobotArgumentParser, run_cli
from lerobot_vla_ext.io import exclusive
from lerobot_vla_ext.tools.main_job.job import MainJob
from lerobot_vla_ext.tools.main_job.runner import ENV_DEFAULTS
from lerobot_vla_ext.tools.main_job.runs import (
    CONDITIONS,
    DEFAULT_CONDITIONS,
    DEFAULT_RUNS,
    GATEFLOW_RUNS,
    LIBERO_RUNS,
    LIBERO_TASKS,
    MODES,
    RUNS,
)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = LeRobotArgumentParser(
        prog="lerobot-vla-main", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help=f"Smoke-size run of every stage: {MODES['quick']}.")
    parser.add_argument(
        "--output-dir", type=Path, default=None, help="Default: outputs/main (quick: outputs/main-quick)."
    )
    parser.add_argument(
        "--runs",
        help=f"Comma list of {sorted(RUNS)} (full: {','.join(DEFAULT_RUNS['full'])}; quick: "
        f"{','.join(DEFAULT_RUNS['quick'])}; GateFlow's MetaWorld table: {','.join(GATEFLOW_RUNS)}; its LIBERO "
        f"table: {','.join(LIBERO_RUNS)}).",
    )
    parser.add_argument(
        "--conditions",
        default=",".join(DEFAULT_CONDITIONS),
        help=f"Comma list of evaluation conditions among {sorted(CONDITIONS)} (default: %(default)s; the "
        "*_refine_t05 ones set a GF-VLA flag and are for gf_vla runs only).",
    )
    parser.add_argument("--tasks", help=f"MetaWorld task(s) or group (full: {MODES['full']['tasks']}).")
    parser.add_argument("--episodes-per-task", type=int, help="MetaWorld expert episodes per task.")
    parser.add_argument(
        "--instructions-per-task",
        type=int,
        default=1,
        help="MetaWorld paraphrased instructions per task (lerobot-vla-data metaworld --instructions_per_task; > 1 "
        "for lerobot-vla-probe's held-out-instruction split); evaluation shows LeRobot's description (default: "
        "%(default)s).",
    )
    parser.add_argument(
        "--image-size",
        type=int,
        default=64,
        help="MetaWorld and LIBERO square camera size of the data and the evaluation (default: %(default)s). The pi "
        "presets resize images to their policy.image_resolution (64 x 64): to train at another size, add "
        '--train-flags="--policy.image_resolution=[S,S]" (the job prints a note when they differ).',
    )
    parser.add_argument("--steps", type=int, help=f"MetaWorld runs' training steps (full: {MODES['full']['steps']}).")
    parser.add_argument("--cue-episodes", type=int, help="Memory-task expert episodes.")
    parser.add_argument("--cue-steps", type=int, help="Training steps of the memory-task runs.")
    parser.add_argument("--eval-episodes", type=int, help="lerobot-eval episodes per task and condition.")
    parser.add_argument("--eval-episode-length", type=int, help="MetaWorld evaluation step limit.")
    parser.add_argument("--libero-tasks", help=f"LIBERO-Object task ids of the libero_* runs (full: {LIBERO_TASKS}).")
    parser.add_argument("--libero-episodes-per-task", type=int, help="LIBERO-Object expert episodes per task.")
    parser.add_argument(
        "--libero-attempts-per-episode",
        type=int,
        help="The LIBERO expert's attempts per kept episode (lerobot-vla-data libero --max_attempts_per_episode; "
        "full: 2). The data takes LIBERO's initial states 49, 48, ... and the evaluation 0, 1, ...; episodes per "
        "task x attempts must stay <= 50, and the job refuses data whose states reach the evaluation's.",
    )
    parser.add_argument(
        "--libero-init-states",
        choices=("fixed", "sampled"),
        default="fixed",
        help="Scenes of the LIBERO data (lerobot-vla-data libero --init_states): 'fixed', LIBERO's initial states "
        "49, 48, ...; 'sampled', new placements from LIBERO's sampler, so the evaluation may use all 50 fixed "
        "states (default: %(default)s).",
    )
    parser.add_argument(
        "--libero-action-noise",
        type=float,
        default=0.0,
        help="Noise std on the LIBERO expert's executed translation, the clean action recorded (lerobot-vla-data "
        "libero --action_noise; default: %(default)s).",
    )
    parser.add_argument("--libero-steps", type=int, help="Training steps of the LIBERO runs (full: 1000).")
    parser.add_argument(
        "--libero-eval-episodes", type=int, help="lerobot-eval episodes per LIBERO task and condition (full: 2)."
    )
    parser.add_argument("--libero-episode-length", type=int, help="LIBERO evaluation step limit (full: 280).")
    parser.add_argument("--save-freq", type=int, default=0, help="Checkpoint interval (default: steps / 4).")
    parser.add_argument(
        "--eval-jobs",
        type=int,
        help="Checkpoints evaluated at once, each process on one thread when > 1 (full: 2, quick: 1). The "
        "simulators step on one core, so about one job per core.",
    )
    parser.add_argument("--seed", type=int, default=0, help="Seed of data, training and eval (default: %(default)s).")
    parser.add_argument(
        "--train-seeds",
        help="Comma list of training seeds: every run is trained once per seed on the same data and evaluated "
        "with the same env seeds; the report pools each run's seeds (default: --seed). Trainings with --seed keep "
        "their folder train/<run>, the others are train/<run>-seed<k>.",
    )
    parser.add_argument(
        "--train-flags",
        default="",
        help='lerobot-train flags added to every run after its own, e.g. "--policy.pool_size=[4,4]" (recorded '
        "in each run's spec: a finished run is reused only with the same flags). A --policy.<field> flag goes to "
        "the runs whose policy type has that field (the job names the others); one no run has is refused.",
    )
    parser.add_argument(
        "--train-jobs",
        type=int,
        help="Trainings at once, each lerobot-train on one thread when > 1 (full: 2, quick: 1).",
    )
    parser.add_argument(
        "--import-summary",
        action="append",
        type=Path,
        default=[],
        help="A finished job's summary.json (e.g. a table committed under docs/results/; repeatable): its trials "
        "that this job would run, with the same spec, settings and conditions, are taken from it instead of being "
        "trained and evaluated again, so a table can be continued (more seeds) in a later session.",
    )
    parser.add_config_path()
    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    args.mode = "quick" if args.quick else "full"
    if args.runs is None:
        args.runs = ",".join(DEFAULT_RUNS[args.mode])
    for key, value in MODES[args.mode].items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    if args.output_dir is None:
        args.output_dir = Path("outputs/main-quick" if args.quick else "outputs/main")
    for name, valid in (("runs", RUNS), ("conditions", CONDITIONS)):
        chosen = [item for item in getattr(args, name).split(",") if item]
        unknown = [item for item in chosen if item not in valid]
        if unknown or not chosen:
            parser.error(f"--{name} got {getattr(args, name)!r}; choose from {sorted(valid)}.")
        setattr(args, name, chosen)
    for name in [key for key, value in MODES["full"].items() if isinstance(value, int)]:
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.image_size < 16 or args.save_freq < 0:
        parser.error(f"--image-size must be >= 16 and --save-freq >= 0; got {args.image_size}, {args.save_freq}")
    try:
        seeds = [int(seed) for seed in (args.train_seeds or str(args.seed)).split(",") if seed.strip()]
    except ValueError:
        seeds = []
    if not seeds or len(set(seeds)) != len(seeds):
        parser.error(f"--train-seeds must be a comma list of distinct integers, e.g. 0,1; got {args.train_seeds!r}")
    args.train_seeds = seeds
    args.train_flags = shlex.split(args.train_flags)
    if not all(flag.startswith("--") for flag in args.train_flags):
        parser.error(f"--train-flags must be lerobot-train flags (--name=value ...); got {args.train_flags}")
    if args.instructions_per_task < 1:
        parser.error(f"--instructions-per-task must be >= 1, got {args.instructions_per_task}")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    for key, value in ENV_DEFAULTS.items():  # before the dataset makers import MuJoCo; inherited by every stage
        os.environ.setdefault(key, value)

    def run() -> int:
        with exclusive(args.output_dir, "lerobot-vla-main", "--output-dir"):  # one job per folder at a time
            MainJob(args)()
        return 0

    return run_cli("lerobot-vla-main", run)


if __name__ == "__main__":
    sys.exit(main())
