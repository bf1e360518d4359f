"""The main job: the three methods trained and evaluated against their bases, side by side, in one command.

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
import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from lerobot_vla_ext.data.writer import read_maker_record
from lerobot_vla_ext.envs.metaworld import resolve_tasks
from lerobot_vla_ext.eval_batch import ARGS, RESULT
from lerobot_vla_ext.io import write_json_atomic
from lerobot_vla_ext.report import START_MARKER, machine_description, parse_train_log, write_report

REPO_ROOT = Path(__file__).resolve().parent.parent
CONFIGS = REPO_ROOT / "configs"


@dataclass(frozen=True)
class Run:
    """One lerobot-train run: a config of configs/ plus flags, on one of the job's datasets."""

    name: str
    label: str
    config: str
    dataset: str  # "metaworld" | "libero_object" | "memory_cue"
    flags: tuple[str, ...] = ()


@dataclass(frozen=True)
class Condition:
    """One evaluation setting: lerobot-eval flags added to every run's evaluation."""

    name: str
    label: str
    flags: tuple[str, ...] = ()


MVP_CPU = "mvp_memory_cue_cpu.json"  # MVP's CPU preset (cnn_tiny + llama_mini, DiT 64 x 2)
RUNS = {
    run.name: run
    for run in [
        Run("pi05", "PI05 (base)", "vla_ext_pi05_tiny_cpu.json", "metaworld"),
        Run("gf_vla", "GF-VLA", "gf_vla_tiny_cpu.json", "metaworld"),
        Run("swol_pi05", "SWOL on PI05", "swol_pi05_tiny_cpu.json", "metaworld"),
        Run("pi0", "PI0 (base)", "vla_ext_pi0_tiny_cpu.json", "metaworld"),
        Run("swol_pi0", "SWOL on PI0", "swol_pi0_tiny_cpu.json", "metaworld"),
        Run("mvp_k8", "MVP K=8", MVP_CPU, "metaworld", ("--policy.history_length=8",)),
        Run("mvp_k0", "MVP K=0 (no memory)", MVP_CPU, "metaworld", ("--policy.history_length=0",)),
        Run("libero_pi05", "PI05 (base)", "vla_ext_pi05_tiny_cpu.json", "libero_object"),
        Run("libero_gf_vla", "GF-VLA", "gf_vla_tiny_cpu.json", "libero_object"),
        Run(
            "libero_gf_vla_fixed",
            "GF-VLA, fixed gate 0.5",
            "gf_vla_tiny_cpu.json",
            "libero_object",
            ("--policy.gate_mode=fixed",),
        ),
        Run(
            "libero_gf_vla_random",
            "GF-VLA, random gate",
            "gf_vla_tiny_cpu.json",
            "libero_object",
            ("--policy.gate_mode=random",),
        ),
        Run("cue_mvp_k8", "MVP K=8 (memory task)", MVP_CPU, "memory_cue", ("--policy.history_length=8",)),
        Run("cue_mvp_k0", "MVP K=0 (memory task)", MVP_CPU, "memory_cue", ("--policy.history_length=0",)),
    ]
}
CORE_RUNS = ("pi05", "gf_vla", "swol_pi05", "mvp_k8", "mvp_k0", "cue_mvp_k8", "cue_mvp_k0")
# GateFlow's Tables 1-2 at small scale: --runs=libero_pi05,libero_gf_vla,libero_gf_vla_fixed,libero_gf_vla_random
LIBERO_RUNS = ("libero_pi05", "libero_gf_vla", "libero_gf_vla_fixed", "libero_gf_vla_random")
# The full mode runs everything; the quick mode checks the LIBERO stages with one run (each LIBERO env build and
# evaluation costs ~10 s more than MetaWorld's here, and the quick mode must stay a smoke test).
DEFAULT_RUNS = {"quick": (*CORE_RUNS, "libero_gf_vla"), "full": (*CORE_RUNS, *LIBERO_RUNS)}
CONDITIONS = {
    condition.name: condition
    for condition in [
        Condition("clean", "no perturbation"),
        Condition("cosine", "cosine", ("--env.perturbation.kind=cosine",)),
        Condition("sine", "sine", ("--env.perturbation.kind=sine",)),
        Condition("cosine_sine", "cosine+sine", ("--env.perturbation.kind=cosine_sine",)),
        Condition("rotation", "action rotation z +-45", ("--env.action_rotation.mode=z",)),
    ]
}
DATASETS = {
    "metaworld": {
        "title": "MetaWorld",
        "description": "Scripted-expert demonstrations made locally (`lerobot-vla-data metaworld`), evaluated with "
        "`lerobot-eval --env.type=vla_ext_metaworld` at the dataset's resolution.",
    },
    "libero_object": {
        "title": "LIBERO-Object",
        "description": "Scripted-expert demonstrations made locally (`lerobot-vla-data libero`, initial states "
        "49, 48, ...), evaluated with `lerobot-eval --env.type=vla_ext_libero --env.task=libero_object` on "
        "LIBERO's initial states 0, 1, ... (disjoint from the data's).",
    },
    "memory_cue": {
        "title": "Memory cue task",
        "description": "MVP's memory-dependent task (`lerobot-vla-data memory_cue`, `--env.type=vla_ext_memory_cue`): "
        "the goal is shown for the first steps only, so a Markovian policy can do no better than guessing.",
    },
}
# LIBERO-Object tasks of the LIBERO runs: all but 1 (cream cheese), which the scripted expert cannot lift
# (docs/results/libero_expert.md). 280 steps is LeRobot's episode limit for libero_object.
LIBERO_TASKS = "0,2,3,4,5,6,7,8,9"
MODES = {
    "quick": dict(tasks="reach-v3", episodes_per_task=4, steps=20, cue_episodes=20, cue_steps=20,
                  eval_episodes=2, eval_episode_length=30, libero_tasks="0", libero_episodes_per_task=1,
                  libero_steps=20, libero_eval_episodes=2, libero_episode_length=30),
    # LIBERO: 1,000 steps and 2 evaluation episodes per task and condition, because one 280-step LIBERO episode
    # costs ~42 s on a 2-core CPU (9 tasks x 2 episodes x 5 conditions x 4 runs ~ 4 h of evaluation already)
    "full": dict(tasks="reach-v3,push-v3,button-press-v3", episodes_per_task=30, steps=3000, cue_episodes=200,
                 cue_steps=1500, eval_episodes=10, eval_episode_length=150, libero_tasks=LIBERO_TASKS,
                 libero_episodes_per_task=10, libero_steps=1000, libero_eval_episodes=2, libero_episode_length=280),
}  # fmt: skip
CUE_IMAGE_SIZE = 32  # the memory-cue env's default resolution, which its evaluation uses

# Rates measured on a 2-core CPU (the quick run of docs/results/main_quick): seconds per training step at the
# configs' batch size 16, per evaluated episode step (inference, rendering and video included), per expert
# episode, and per process start.
SECONDS = {"train_step": {"pi05": 0.2, "gf_vla": 0.25, "swol_pi05": 0.3, "pi0": 0.2, "swol_pi0": 0.25, "mvp": 0.2,
                          "libero": 0.45},
           "eval_step": {"metaworld": 0.06, "memory_cue": 0.01, "libero_object": 0.14},
           "eval_reset": {"metaworld": 0.0, "memory_cue": 0.0, "libero_object": 3.0},  # LIBERO rebuilds its model
           "expert_episode": {"metaworld": 2.5, "libero_object": 25.0}, "process": 15.0}  # fmt: skip


def _cli(name: str) -> str:
    """The console script `name` of this Python environment (lerobot-train, ...)."""
    beside = Path(sys.executable).with_name(name)
    found = str(beside) if beside.exists() else shutil.which(name)
    if found is None:
        raise FileNotFoundError(f"`{name}` is not installed beside {sys.executable}; install the project first.")
    return found


# Off-screen rendering and no hub or wandb, unless the caller's environment says otherwise.
ENV_DEFAULTS = {"MUJOCO_GL": "osmesa", "PYOPENGL_PLATFORM": "osmesa", "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
# With --eval-jobs > 1, each evaluation process computes on one thread (torch / OpenMP, MKL, Mesa's llvmpipe
# renderer) unless the caller's environment says otherwise: processes sharing cores with several threads
# each fight over them (docs/main_job.md).
ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "LP_NUM_THREADS": "1"}


def _run(command: list[str], log_path: Path, progress: str = "", env: dict[str, str] | None = None) -> None:
    """Run `command` with its output appended to `log_path`; raise with the log's tail if it fails.
    While it runs, the last logged training step is printed every 30 s (`progress`). `env` is added to
    this process's environment."""
    print(f"    $ {shlex.join(command)}\n      log: {log_path}", flush=True)
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "a") as log:
        process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env={**os.environ, **(env or {})})
        last_report = time.monotonic()
        while process.poll() is None:
            time.sleep(1)
            if progress and time.monotonic() - last_report > 30:
                last_report = time.monotonic()
                lines = [line for line in log_path.read_text(errors="replace").splitlines() if " step:" in line]
                if lines:
                    fields = " ".join(f for f in lines[-1].split() if f.startswith(("step:", "loss:")))
                    print(f"      {progress}: {fields}", flush=True)
    if process.returncode != 0:
        tail = "".join(log_path.read_text(errors="replace").splitlines(keepends=True)[-30:])
        raise RuntimeError(f"{command[0]} failed with exit code {process.returncode}; end of {log_path}:\n{tail}")


class MainJob:
    """The stages of one output directory (see the module docstring)."""

    def __init__(self, args: argparse.Namespace):
        self.args = args
        self.out = args.output_dir.resolve()
        self.runs = [RUNS[name] for name in args.runs]
        self.conditions = [CONDITIONS[name] for name in args.conditions]
        self.datasets = list(dict.fromkeys(run.dataset for run in self.runs))
        self.started = time.monotonic()
        self.stage, self.total = 0, len(self.datasets) + 2 * len(self.runs) + 1

    # --- progress ------------------------------------------------------------------------------------------
    def announce(self, what: str) -> None:
        self.stage += 1
        elapsed = time.monotonic() - self.started
        print(f"[{self.stage}/{self.total}] {what}  (elapsed {elapsed / 60:.1f} min)", flush=True)

    def expected_seconds(self) -> float:
        """A rough wall time from the rates in SECONDS (measured on a 2-core CPU)."""
        a, rate = self.args, SECONDS
        n_tasks = {"metaworld": len(resolve_tasks(a.tasks)), "libero_object": len(a.libero_tasks.split(",")),
                   "memory_cue": 1}  # fmt: skip
        length = {"metaworld": a.eval_episode_length, "libero_object": a.libero_episode_length, "memory_cue": 40}
        total, evaluation = 0.0, 0.0
        if "metaworld" in self.datasets:  # ~30 % failed attempts
            total += n_tasks["metaworld"] * a.episodes_per_task * rate["expert_episode"]["metaworld"] * 1.3
        if "libero_object" in self.datasets:
            total += n_tasks["libero_object"] * a.libero_episodes_per_task * rate["expert_episode"]["libero_object"]
        for run in self.runs:
            family = "mvp" if run.config == MVP_CPU else "libero" if run.dataset == "libero_object" else run.name
            total += rate["process"] + self.steps(run) * rate["train_step"][family]
            episodes = self.eval_episodes(run) * n_tasks[run.dataset]
            episode = length[run.dataset] * rate["eval_step"][run.dataset] + rate["eval_reset"][run.dataset]
            per_condition = 3 + episodes * episode
            evaluation += rate["process"] + len(self.conditions) * per_condition
        return total + evaluation / min(a.eval_jobs, len(self.runs))

    # --- stages --------------------------------------------------------------------------------------------
    def dataset_root(self, dataset: str) -> Path:
        return self.out / "datasets" / dataset

    def make_dataset(self, dataset: str) -> dict:
        a, root = self.args, self.dataset_root(dataset)
        self.announce(f"dataset {dataset} -> {root}")
        if dataset == "metaworld":
            from lerobot_vla_ext.data.metaworld import MetaworldMakerConfig, make_metaworld_dataset

            wanted = {"tasks": a.tasks, "episodes_per_task": a.episodes_per_task, "image_height": a.image_size,
                      "image_width": a.image_size, "seed": a.seed}  # fmt: skip

            def make():
                make_metaworld_dataset(MetaworldMakerConfig(root=root, **wanted))
        elif dataset == "libero_object":
            from lerobot_vla_ext.data.libero import LiberoMakerConfig, make_libero_dataset

            wanted = {"task_ids": a.libero_tasks, "episodes_per_task": a.libero_episodes_per_task,
                      "image_size": a.image_size}  # fmt: skip

            def make():
                make_libero_dataset(LiberoMakerConfig(root=root, **wanted))
        else:
            from lerobot_vla_ext.data.memory_cue import MemoryCueMakerConfig, make_memory_cue_dataset

            wanted = {"episodes": a.cue_episodes, "image_size": CUE_IMAGE_SIZE, "seed": a.seed}

            def make():
                make_memory_cue_dataset(MemoryCueMakerConfig(root=root, **wanted))

        if root.exists():
            made_with = read_maker_record(root)["options"]
            if any(made_with[key] != value for key, value in wanted.items()):
                raise ValueError(
                    f"{root} was made with {made_with}, not {wanted}. Use another --output-dir or delete {root}."
                )
            print(f"    reusing {root}", flush=True)
        else:
            started = time.monotonic()
            make()
            print(f"    made in {time.monotonic() - started:.0f} s", flush=True)
        record = read_maker_record(root)
        for task, stats in record.get("tasks", {}).items():
            print(f"    {task}: expert success {stats['successes']}/{stats['attempts']}", flush=True)
        return record

    def run_dir(self, run: Run) -> Path:
        return self.out / "train" / run.name

    def steps(self, run: Run) -> int:
        return {"memory_cue": self.args.cue_steps, "libero_object": self.args.libero_steps}.get(
            run.dataset, self.args.steps
        )

    def eval_episodes(self, run: Run) -> int:
        """lerobot-eval's --eval.n_episodes: episodes per task and condition."""
        return self.args.libero_eval_episodes if run.dataset == "libero_object" else self.args.eval_episodes

    def train(self, run: Run) -> Path:
        """lerobot-train of `run` (resumed when it has a checkpoint); its last checkpoint's pretrained_model."""
        a, train_dir, steps = self.args, self.run_dir(run) / "output", self.steps(run)
        log, record = self.run_dir(run) / "train.log", self.run_dir(run) / "train_stage.json"
        last = train_dir / "checkpoints" / "last"
        self.announce(f"train {run.name} ({run.label}), {steps} steps")
        state = last / "training_state" / "training_step.json"
        done = json.loads(state.read_text())["step"] if state.exists() else 0
        spec_path = self.run_dir(run) / "run_spec.json"
        spec = {"config": run.config, "flags": list(run.flags), "dataset": str(self.dataset_root(run.dataset)),
                "steps": steps, "seed": a.seed, "save_freq": a.save_freq}  # fmt: skip
        if done and json.loads(spec_path.read_text()) != spec:
            raise ValueError(
                f"{self.run_dir(run)} was trained with {spec_path.read_text().strip()}, not {spec}. Use another "
                f"--output-dir or delete {self.run_dir(run)}."
            )
        if done >= steps:
            print(f"    reusing {last / 'pretrained_model'}", flush=True)
            return last / "pretrained_model"
        log_freq = max(1, steps // 50)
        if done:
            print(f"    resuming from step {done} (lerobot-train --resume=true)", flush=True)
            command = [_cli("lerobot-train"), f"--config_path={last / 'pretrained_model' / 'train_config.json'}",
                       "--resume=true"]  # fmt: skip
        else:
            if self.run_dir(run).exists():  # started but never reached its first checkpoint: nothing to resume
                shutil.rmtree(self.run_dir(run))
            write_json_atomic(spec_path, spec)
            command = [
                _cli("lerobot-train"),
                f"--config_path={CONFIGS / run.config}",
                *run.flags,
                f"--dataset.repo_id=local/{run.dataset}",
                f"--dataset.root={self.dataset_root(run.dataset)}",
                f"--steps={steps}",
                f"--save_freq={min(steps, a.save_freq or max(1, steps // 4))}",
                f"--log_freq={log_freq}",
                f"--seed={a.seed}",
                "--wandb.enable=false",
                f"--output_dir={train_dir}",
            ]
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "a") as handle:
            handle.write(START_MARKER.format(step=done, log_freq=log_freq) + "\n")
        started = time.monotonic()
        _run(command, log, progress=f"train {run.name}")
        previous = json.loads(record.read_text())["wall_s"] if record.exists() else 0.0
        write_json_atomic(record, {"steps": steps, "wall_s": previous + time.monotonic() - started})
        return last / "pretrained_model"

    def eval_args(self, run: Run, checkpoint: Path, condition: Condition) -> list[str]:
        a, episodes = self.args, self.eval_episodes(run)
        if run.dataset == "metaworld":
            size = a.image_size
            env = ["--env.type=vla_ext_metaworld", f"--env.task={a.tasks}", f"--env.observation_height={size}",
                   f"--env.observation_width={size}", f"--env.episode_length={a.eval_episode_length}"]  # fmt: skip
        elif run.dataset == "libero_object":
            size = a.image_size
            env = ["--env.type=vla_ext_libero", "--env.task=libero_object", f"--env.task_ids=[{a.libero_tasks}]",
                   f"--env.observation_height={size}", f"--env.observation_width={size}",
                   f"--env.episode_length={a.libero_episode_length}"]  # fmt: skip
        else:
            env = ["--env.type=vla_ext_memory_cue", f"--env.observation_height={CUE_IMAGE_SIZE}",
                   f"--env.observation_width={CUE_IMAGE_SIZE}"]  # fmt: skip
        return [
            f"--policy.path={checkpoint}",
            "--policy.device=cpu",
            *env,
            *condition.flags,
            f"--eval.n_episodes={episodes}",
            f"--eval.batch_size={min(episodes, 5)}",
            "--eval.use_async_envs=false",  # subprocess envs cost ~8 s to start; a few small envs step faster inline
            f"--seed={a.seed + 1000}",  # eval scenes differ from the training episodes' seeds
        ]

    def evaluate(self, run: Run, checkpoint: Path) -> dict[str, dict]:
        """Every condition's lerobot-eval of `run` (one process, `lerobot_vla_ext.eval_batch`); results."""
        self.announce(f"eval {run.name}: {', '.join(c.name for c in self.conditions)}")
        eval_dir = self.run_dir(run) / "eval"
        entries = [
            {"args": self.eval_args(run, checkpoint, c), "output_dir": str(eval_dir / c.name),
             "log": str(eval_dir / f"{c.name}.log")}
            for c in self.conditions
        ]  # fmt: skip
        for entry in entries:  # a kept result must come from the same lerobot-eval flags
            used = Path(entry["output_dir"]) / ARGS
            if (Path(entry["output_dir"]) / RESULT).exists() and json.loads(used.read_text()) != entry["args"]:
                raise ValueError(
                    f"{entry['output_dir']} was evaluated with {json.loads(used.read_text())}, not "
                    f"{entry['args']}. Use another --output-dir or delete it."
                )
        pending = [e for e in entries if not (Path(e["output_dir"]) / RESULT).exists()]
        if pending:
            spec = write_json_atomic(eval_dir / "spec.json", pending)
            threads = {k: v for k, v in ONE_THREAD.items() if k not in os.environ} if self.args.eval_jobs > 1 else {}
            command = [sys.executable, "-m", "lerobot_vla_ext.eval_batch", str(spec)]
            _run(command, eval_dir / "eval_batch.log", env=threads)
        results = {}
        for condition in self.conditions:
            info = json.loads((eval_dir / condition.name / RESULT).read_text())
            successes = [bool(s) for task in info["per_task"] for s in task["metrics"]["successes"]]
            results[condition.name] = {"successes": sum(successes), "episodes": len(successes)}
            print(f"    {run.name}, {condition.label}: {100 * sum(successes) / len(successes):.0f} % "
                  f"({sum(successes)}/{len(successes)})", flush=True)  # fmt: skip
        return results

    def summary(self, results: dict, makers: dict, invocation_s: float) -> dict:
        a = self.args
        runs = []
        for run in self.runs:
            record = self.run_dir(run) / "train_stage.json"
            runs.append({
                "name": run.name, "label": run.label, "dataset": run.dataset, "config": f"configs/{run.config}",
                "flags": list(run.flags), "steps": self.steps(run),
                "train_wall_s": json.loads(record.read_text())["wall_s"] if record.exists() else None,
            })  # fmt: skip
        settings = {key: getattr(a, key) for key in MODES["full"]} | {"image_size": a.image_size, "seed": a.seed}
        expert = {d: record.get("tasks", {"all": {"episodes": len(record.get("episodes", []))}})
                  for d, record in makers.items()}  # fmt: skip
        return {
            "title": "Main job: GF-VLA, SWOL and MVP against their bases",
            "mode": a.mode,
            "command": shlex.join(["lerobot-vla-main", *a.argv]),
            "wall_s": invocation_s,
            "machine": machine_description(),
            "settings": settings | {"expert": expert},
            "datasets": {d: DATASETS[d] for d in self.datasets},
            "runs": runs,
            "conditions": [{"name": c.name, "label": c.label, "flags": list(c.flags)} for c in self.conditions],
            "results": results,
            "curves": {run.name: parse_train_log(self.run_dir(run) / "train.log") for run in self.runs},
            "notes": NOTES[a.mode],
        }

    def check_simulators(self) -> None:
        """Fail before the first stage, not hours into the job, when LIBERO is needed and not set up."""
        if "libero_object" not in self.datasets:
            return
        from lerobot_vla_ext.libero_setup import check

        if problems := check():
            libero = [run.name for run in self.runs if run.dataset == "libero_object"]
            raise RuntimeError(
                f"the runs {libero} need LIBERO offline, which is not set up: {'; '.join(problems)}. Run "
                "`lerobot-vla-libero setup` (docs/libero.md), or choose --runs without them."
            )

    def __call__(self) -> Path:
        self.check_simulators()
        expected = self.expected_seconds()
        print(f"Main job ({self.args.mode} mode) -> {self.out}\n"
              f"Expected wall time: about {expected / 60:.0f} min on a 2-core CPU (from rates measured there; "
              f"stages already finished are skipped).", flush=True)  # fmt: skip
        self.out.mkdir(parents=True, exist_ok=True)
        makers = {dataset: self.make_dataset(dataset) for dataset in self.datasets}
        checkpoints = {run.name: self.train(run) for run in self.runs}
        with ThreadPoolExecutor(self.args.eval_jobs) as pool:  # a failed evaluation lets the others finish
            pending = {run.name: pool.submit(self.evaluate, run, checkpoints[run.name]) for run in self.runs}
        results = {name: future.result() for name, future in pending.items()}
        self.announce("report")
        summary = self.summary(results, makers, time.monotonic() - self.started)
        write_json_atomic(self.out / "summary.json", summary)
        report = write_report(self.out, summary)
        print(f"Report: {report} (wall time {summary['wall_s'] / 60:.1f} min)", flush=True)
        return report


NOTES = {
    "quick": [
        "Quick mode checks that every stage runs: 20 training steps and 2 evaluation episodes per condition "
        "cannot separate the methods, and its success rates say nothing about them. Use the full mode (or "
        "larger --steps / --eval-episodes) for a comparison.",
    ],
    "full": [
        "Tiny CPU presets (configs/*_tiny_cpu.json, configs/mvp_memory_cue_cpu.json) trained from scratch: these "
        "numbers compare the methods at this scale only, not the papers' pretrained-VLA settings (configs/"
        "gf_vla_libero.json, configs/swol_pi0_paper.json, configs/mvp_finetune_paper.json).",
    ],
}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="lerobot-vla-main", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help=f"Smoke-size run of every stage: {MODES['quick']}.")
    parser.add_argument(
        "--output-dir", type=Path, default=None, help="Default: outputs/main (quick: outputs/main-quick)."
    )
    parser.add_argument(
        "--runs",
        help=f"Comma list of {sorted(RUNS)} (full: {','.join(DEFAULT_RUNS['full'])}; quick: the same with "
        f"libero_gf_vla as the only LIBERO run; GateFlow's LIBERO table: {','.join(LIBERO_RUNS)}).",
    )
    parser.add_argument(
        "--conditions", default=",".join(CONDITIONS), help="Comma list of evaluation conditions (default: %(default)s)."
    )
    parser.add_argument("--tasks", help=f"MetaWorld task(s) or group (full: {MODES['full']['tasks']}).")
    parser.add_argument("--episodes-per-task", type=int, help="MetaWorld expert episodes per task.")
    parser.add_argument(
        "--image-size", type=int, default=64, help="MetaWorld and LIBERO square image size (default: %(default)s)."
    )
    parser.add_argument("--steps", type=int, help="Training steps of the MetaWorld runs (full: 3000).")
    parser.add_argument("--cue-episodes", type=int, help="Memory-task expert episodes.")
    parser.add_argument("--cue-steps", type=int, help="Training steps of the memory-task runs.")
    parser.add_argument("--eval-episodes", type=int, help="lerobot-eval episodes per task and condition.")
    parser.add_argument("--eval-episode-length", type=int, help="MetaWorld evaluation step limit.")
    parser.add_argument("--libero-tasks", help=f"LIBERO-Object task ids of the libero_* runs (full: {LIBERO_TASKS}).")
    parser.add_argument("--libero-episodes-per-task", type=int, help="LIBERO-Object expert episodes per task.")
    parser.add_argument("--libero-steps", type=int, help="Training steps of the LIBERO runs (full: 1000).")
    parser.add_argument(
        "--libero-eval-episodes", type=int, help="lerobot-eval episodes per LIBERO task and condition (full: 2)."
    )
    parser.add_argument("--libero-episode-length", type=int, help="LIBERO evaluation step limit (full: 280).")
    parser.add_argument("--save-freq", type=int, default=0, help="Checkpoint interval (default: steps / 4).")
    parser.add_argument(
        "--eval-jobs",
        type=int,
        default=1,
        help="Checkpoints evaluated at once, each process on one thread when > 1 (default: %(default)s). The "
        "simulators step on one core, so about one job per core.",
    )
    parser.add_argument("--seed", type=int, default=0, help="Seed of data, training and eval (default: %(default)s).")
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
    if args.image_size < 16 or args.save_freq < 0 or args.eval_jobs < 1:
        parser.error(f"--image-size must be >= 16, --save-freq >= 0 and --eval-jobs >= 1; got {args.image_size}, "
                     f"{args.save_freq}, {args.eval_jobs}")  # fmt: skip
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    for key, value in ENV_DEFAULTS.items():  # before the dataset makers import MuJoCo; inherited by every stage
        os.environ.setdefault(key, value)
    try:
        MainJob(args)()
    except (ValueError, RuntimeError, FileNotFoundError) as error:
        print(f"lerobot-vla-main: error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
