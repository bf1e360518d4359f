"""Running the main job's commands: console scripts of this environment, logged subprocesses, and
lerobot-train started fresh or resumed from its last checkpoint."""

from __future__ import annotations

import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

from lerobot_vla_ext.io import write_json_atomic
from lerobot_vla_ext.tools.main_job.report import START_MARKER

# Off-screen rendering and no hub or wandb, unless the caller's environment says otherwise.
ENV_DEFAULTS = {"MUJOCO_GL": "osmesa", "PYOPENGL_PLATFORM": "osmesa", "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
# With --eval-jobs > 1, each evaluation process computes on one thread (torch / OpenMP, MKL, Mesa's llvmpipe
# renderer) unless the caller's environment says otherwise: processes sharing cores with several threads
# each fight over them (docs/main_job.md).
ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "LP_NUM_THREADS": "1"}


def console_script(name: str) -> str:
    """The console script `name` of this Python environment (lerobot-train, ...)."""
    beside = Path(sys.executable).with_name(name)
    found = str(beside) if beside.exists() else shutil.which(name)
    if found is None:
        raise FileNotFoundError(f"`{name}` is not installed beside {sys.executable}; install the project first.")
    return found


def run_logged(command: list[str], log_path: Path, progress: str = "", env: dict[str, str] | None = None) -> None:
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


def train(run_dir: Path, spec: dict, flags: list[str], name: str) -> Path:
    """lerobot-train in `run_dir` with `flags` (fresh) or resumed from its last checkpoint; returns the last
    checkpoint's pretrained_model. `spec` records the settings: a run is continued or reused only for the
    same spec (steps included), and a folder that never reached a checkpoint is started again."""
    train_dir, steps = run_dir / "output", spec["steps"]
    log, record, spec_path = run_dir / "train.log", run_dir / "train_stage.json", run_dir / "run_spec.json"
    last = train_dir / "checkpoints" / "last"
    state = last / "training_state" / "training_step.json"
    done = json.loads(state.read_text())["step"] if state.exists() else 0
    if done and json.loads(spec_path.read_text()) != spec:
        raise ValueError(
            f"{run_dir} was trained with {spec_path.read_text().strip()}, not {spec}. Use another "
            f"--output-dir or delete {run_dir}."
        )
    if done >= steps:
        print(f"    reusing {last / 'pretrained_model'}", flush=True)
        return last / "pretrained_model"
    log_freq = max(1, steps // 50)
    if done:
        print(f"    resuming from step {done} (lerobot-train --resume=true)", flush=True)
        command = [console_script("lerobot-train"), f"--config_path={last / 'pretrained_model' / 'train_config.json'}",
                   "--resume=true"]  # fmt: skip
    else:
        if run_dir.exists():  # started but never reached its first checkpoint: nothing to resume
            shutil.rmtree(run_dir)
        write_json_atomic(spec_path, spec)
        command = [console_script("lerobot-train"), *flags, f"--log_freq={log_freq}", f"--output_dir={train_dir}"]
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as handle:
        handle.write(START_MARKER.format(step=done, log_freq=log_freq) + "\n")
    started = time.monotonic()
    run_logged(command, log, progress=f"train {name}")
    previous = json.loads(record.read_text())["wall_s"] if record.exists() else 0.0
    write_json_atomic(record, {"steps": steps, "wall_s": previous + time.monotonic() - started})
    return last / "pretrained_model"
