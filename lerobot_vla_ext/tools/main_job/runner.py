"""Running the main job's commands: console scripts of this environment, logged subprocesses, and
lerobot-train started fresh or resumed from its last checkpoint."""

from __future__ import annotations

import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

from lerobot_vla_ext.io import Lock, exclusive, write_json_atomic
from lerobot_vla_ext.tools.main_job.metrics import trackio_env

# Off-screen rendering and no hub, unless the caller's environment says otherwise.
ENV_DEFAULTS = {"MUJOCO_GL": "osmesa", "PYOPENGL_PLATFORM": "osmesa", "HF_HUB_OFFLINE": "1"}
# With --eval-jobs > 1, each evaluation process computes on one thread (torch / OpenMP, MKL, Mesa's llvmpipe
# renderer) unless the caller's environment says otherwise: processes sharing cores with several threads
# each fight over them (docs/main_job.md).
ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "LP_NUM_THREADS": "1"}
# The line written into a run's train.log before each lerobot-train launch, for whoever reads the log (the
# report's curves come from the structured metrics, metrics.py).
START_MARKER = "[lerobot-vla-main] lerobot-train from step {step}, log_freq {log_freq}"


def console_script(name: str) -> str:
    """The console script `name` of this Python environment (lerobot-train, ...)."""
    beside = Path(sys.executable).with_name(name)
    found = str(beside) if beside.exists() else shutil.which(name)
    if found is None:
        raise FileNotFoundError(f"`{name}` is not installed beside {sys.executable}; install the project first.")
    return found


def _death_signal():
    """The child's pre-exec hook on Linux: SIGKILL when the thread that launched it dies (`PR_SET_PDEATHSIG`), so a
    killed main job leaves no lerobot-train writing in its folders. libc is resolved here, in the parent: the
    hook itself only makes the one C call, as a pre-exec hook in a threaded program must."""
    if sys.platform != "linux":
        return None
    import ctypes

    prctl = ctypes.CDLL(None, use_errno=True).prctl
    return lambda: prctl(1, signal.SIGKILL)  # 1 = PR_SET_PDEATHSIG (linux/prctl.h)


DIE_WITH_PARENT = _death_signal()


def run_logged(command: list[str], log_path: Path, progress: str = "", env: dict[str, str] | None = None,
               lock: Lock | None = None) -> None:  # fmt: skip
    """Run `command` with its output appended to `log_path`; raise with the log's tail if it fails.
    While it runs, the last logged training step is printed every 30 s (`progress`). `env` is added to
    this process's environment. The child dies with this process (Linux), and holds `lock` with it."""
    print(f"    $ {shlex.join(command)}\n      log: {log_path}", flush=True)
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "a") as log:
        process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env={**os.environ, **(env or {})},
                                   pass_fds=(lock.fd,) if lock else (),
                                   preexec_fn=DIE_WITH_PARENT)  # fmt: skip
        if lock is not None:
            lock.add_writer(process.pid)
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


CHECKPOINT_FILES = ("pretrained_model/config.json", "pretrained_model/model.safetensors",
                    "pretrained_model/train_config.json", "training_state/training_step.json",
                    "training_state/optimizer_state.safetensors", "training_state/optimizer_param_groups.json",
                    "training_state/rng_state.safetensors")  # fmt: skip


def checkpoint_step(folder: Path) -> int | None:
    """The step of a complete LeRobot checkpoint folder (every file a resume reads is there and its JSON
    parses), None for anything else (a folder LeRobot was killed while writing, a stray file)."""
    if folder.name == "last" or not folder.is_dir() or any(not (folder / f).is_file() for f in CHECKPOINT_FILES):
        return None
    try:
        for extra in ("training_state/scheduler_state.json", "pretrained_model/train_config.json"):
            if (folder / extra).is_file():
                json.loads((folder / extra).read_text())
        return int(json.loads((folder / "training_state/training_step.json").read_text())["step"])
    except (ValueError, KeyError, TypeError):
        return None


def steps_done(checkpoints: Path) -> int:
    """The step of the newest complete checkpoint under `checkpoints`, 0 without one (reads only)."""
    return max((step for folder in checkpoints.glob("*") if (step := checkpoint_step(folder)) is not None), default=0)


def newest_checkpoint(checkpoints: Path) -> tuple[int, Path] | None:
    """(step, folder) of the newest complete checkpoint, read from the folders themselves: LeRobot's `last`
    link is only a pointer, and a kill between its unlink and symlink (or a copy that drops links) loses it.
    A missing, broken or stale `last` is repaired to point at that checkpoint."""
    found = [
        (step, folder) for folder in sorted(checkpoints.glob("*")) if (step := checkpoint_step(folder)) is not None
    ]
    if not found:
        return None
    step, folder = max(found)
    last = checkpoints / "last"
    if not last.is_symlink() or last.resolve() != folder.resolve():
        tmp = checkpoints / f".last.{os.getpid()}.tmp"
        tmp.unlink(missing_ok=True)
        tmp.symlink_to(folder.name)  # relative, as LeRobot's update_last_checkpoint writes it
        os.replace(tmp, last)
        print(f"    repaired {last} -> {folder.name}", flush=True)
    return step, folder


MODEL_FILES = ("pretrained_model/config.json", "pretrained_model/model.safetensors",
               "pretrained_model/train_config.json")  # fmt: skip


def trained_models(checkpoints: Path) -> dict[int, Path]:
    """{step: checkpoint folder} of every checkpoint whose `pretrained_model` is complete, training state or
    not (a user may delete `training_state/` to save disk: the model itself is still finished work)."""
    found = {}
    for folder in checkpoints.glob("*"):
        if folder.name.isdigit() and folder.is_dir() and all((folder / f).is_file() for f in MODEL_FILES):
            found[int(folder.name)] = folder
    return found


def evaluated_model(checkpoint: Path) -> Path:
    """The model a checkpoint is evaluated with: `pretrained_model_ema` when it was trained with LeRobot's
    `--ema` (the averaged weights, as lerobot-train evaluates and pushes them), else `pretrained_model`."""
    averaged = checkpoint / "pretrained_model_ema"
    return averaged if (averaged / "model.safetensors").is_file() else checkpoint / "pretrained_model"


def train(run_dir: Path, spec: dict, flags: list[str], name: str, env: dict[str, str] | None = None) -> Path:
    """lerobot-train in `run_dir` with `flags` (fresh) or resumed from its last checkpoint (`env` added to its
    environment); returns the last checkpoint's model to evaluate (`evaluated_model`). `spec` records the
    settings: a run is continued or reused only for the same spec (steps included), and a folder that never
    reached a checkpoint is started again."""
    train_dir, steps = run_dir / "output", spec["steps"]
    log, record, spec_path = run_dir / "train.log", run_dir / "train_stage.json", run_dir / "run_spec.json"
    newest = newest_checkpoint(train_dir / "checkpoints")
    done, checkpoint = newest if newest else (0, None)
    if done and json.loads(spec_path.read_text()) != spec:
        raise ValueError(
            f"{run_dir} was trained with {spec_path.read_text().strip()}, not {spec}. Use another "
            f"--output-dir or delete {run_dir}."
        )
    if done >= steps:
        print(f"    reusing {evaluated_model(checkpoint)}", flush=True)
        return evaluated_model(checkpoint)
    models = trained_models(train_dir / "checkpoints")
    if steps in models and spec_path.is_file() and json.loads(spec_path.read_text()) == spec:
        # finished (its final model is complete) though its training state is gone: nothing to resume, nothing
        # to train again
        print(f"    reusing {evaluated_model(models[steps])} (its training_state/ is gone)", flush=True)
        return evaluated_model(models[steps])
    log_freq = max(1, steps // 50)
    if done:
        print(f"    resuming from step {done} (lerobot-train --resume=true)", flush=True)
        config = checkpoint / "pretrained_model" / "train_config.json"
        command = [console_script("lerobot-train"), f"--config_path={config}", "--resume=true"]
    else:
        if models:  # trained models without the state a resume needs: never deleted
            raise RuntimeError(
                f"{train_dir} holds trained models (steps {sorted(models)}) but no checkpoint lerobot-train can "
                f"resume (training_state/ missing) and none at the final step {steps}; nothing was deleted. Move "
                f"or delete {train_dir} to train this run again."
            )
        if train_dir.exists():  # started but no model saved: nothing to resume (train.log is kept)
            shutil.rmtree(train_dir)
        write_json_atomic(spec_path, spec)
        command = [console_script("lerobot-train"), *flags, f"--log_freq={log_freq}", f"--output_dir={train_dir}"]
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as handle:
        handle.write(START_MARKER.format(step=done, log_freq=log_freq) + "\n")
    started = time.monotonic()
    # lerobot-train's own check that --output_dir is new races (two runs on one folder both pass it): nothing we
    # launch shares a folder with a running lerobot-train of ours
    with exclusive(train_dir, "lerobot-train", "--output_dir") as lock:  # held by lerobot-train as well
        run_logged(command, log, progress=f"train {name}", env={**(env or {}), **trackio_env(run_dir)}, lock=lock)
    previous = json.loads(record.read_text())["wall_s"] if record.exists() else 0.0
    write_json_atomic(record, {"steps": steps, "wall_s": previous + time.monotonic() - started})
    newest = newest_checkpoint(train_dir / "checkpoints")
    if newest is None or newest[0] < steps:
        raise RuntimeError(f"lerobot-train ended without a complete checkpoint at step {steps} in {train_dir}.")
    return evaluated_model(newest[1])
