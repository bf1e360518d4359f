"""A battery of bad inputs and faults, each asserting its outcome: a clear message naming the flag, nothing
lost, nothing half-written. Kills are real signals. The CLI runs are marked slow where they train."""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import draccus
import lerobot_policy_vla_ext  # noqa: F401  (registers the types)
import pytest
from conftest import BIN, MVP_TINY, PI_TINY_FLAGS, make_synthetic_config, writer_running
from lerobot.configs import PreTrainedConfig

from lerobot_vla_ext.checks import ConfigError
from lerobot_vla_ext.data import make_synthetic_dataset
from lerobot_vla_ext.io import atomic_path, fingerprint, write_text_atomic
from lerobot_vla_ext.maker_record import MAKER_RECORD
from lerobot_vla_ext.methods.perturbation import PerturbationConfig
from lerobot_vla_ext.tools.main_job import runner

ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}


def _cli(command: list[str], cwd: Path | None = None, timeout: int = 300) -> subprocess.CompletedProcess:
    return subprocess.run(command, cwd=cwd, env=ENV, capture_output=True, text=True, timeout=timeout)


# --- bad values: refused by their own message, the flag spelled as typed --------------------------------------


@dataclass
class _PolicyOnly:
    policy: PreTrainedConfig


BAD_POLICY_VALUES = [
    ("gf_vla", "--policy.temperature=nan", r"`--policy.temperature` must be a finite number > 0. Got nan"),
    ("gf_vla", "--policy.temperature=0", r"`--policy.temperature` must be a finite number > 0. Got 0"),
    ("gf_vla", "--policy.gamma=-0.4", r"`--policy.gamma` must be a finite number >= 0. Got -0.4"),
    ("gf_vla", "--policy.gamma=inf", r"`--policy.gamma` must be a finite number >= 0. Got inf"),
    ("gf_vla", "--policy.gate_mode=always", r"`--policy.gate_mode` must be one of .* Got 'always'"),
    ("gf_vla", "--policy.gate_layer=7", r"`--policy.gate_layer \(for 'gemma_tiny', 2 layers\)` must be an integer"),
    ("gf_vla", "--policy.num_inference_steps=0", r"`--policy.num_inference_steps` must be an integer >= 1"),
    ("gf_vla", "--policy.paligemma_size=gemma_7b", r"`--policy.paligemma_size` must be one of"),
    ("gf_vla", "--policy.optimizer_lr=nan", r"`--policy.optimizer_lr` must be a finite number > 0. Got nan"),
    ("swol_pi0", "--policy.swol_weight=nan", r"`--policy.swol_weight` must be a finite number >= 0. Got nan"),
    ("swol_pi0", "--policy.swol_target_layer=9", r"`--policy.swol_target_layer \(for 'gemma_tiny', 2 layers\)`"),
    ("swol_pi0", "--policy.swol_future_offset=0", r"`--policy.swol_future_offset \(or null\)` must be an integer >= 1"),
    ("mvp", "--policy.chunk_size=0", r"`--policy.chunk_size` must be an integer >= 1. Got 0"),
    ("mvp", "--policy.num_inference_steps=0", r"`--policy.num_inference_steps` must be an integer >= 1"),
    ("mvp", "--policy.history_length=100000", r"`--policy.history_length` must be an integer in \[0, 1024\]"),
    ("mvp", "--policy.cfg_scale=nan", r"`--policy.cfg_scale \(1 = no guidance\)` must be a finite number >= 1"),
    ("mvp", "--policy.so3_max_angle_deg=270", r"`--policy.so3_max_angle_deg` must be a finite number in \[0, 180\]"),
    ("mvp", "--policy.vision_backbones=cnn_tiny", r"got the letters .* give a list, e.g. --policy.vision_backbones="),
    ("mvp", "--policy.language_model=llama_huge", r"`--policy.language_model` 'llama_huge' is neither a hub name"),
]


@pytest.mark.parametrize(
    ("policy_type", "flag", "message"), BAD_POLICY_VALUES, ids=[f for _, f, _ in BAD_POLICY_VALUES]
)
def test_bad_policy_values_are_refused_by_their_own_message(policy_type, flag, message):
    tiny = PI_TINY_FLAGS if policy_type != "mvp" else [f for f in MVP_TINY if not f.startswith("--policy.type")]
    if policy_type == "swol_pi0" and "target_layer" not in flag:
        tiny = [*tiny, "--policy.swol_target_layer=1"]
    with pytest.raises(Exception) as caught:  # draccus wraps it; our message must survive the wrapping
        draccus.parse(_PolicyOnly, args=[f"--policy.type={policy_type}", *tiny, flag])
    assert re.search(message, str(caught.value)), str(caught.value)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"std": math.nan}, r"`--env.perturbation.std` must be a finite number >= 0. Got nan"),
        ({"std": -1.0}, r"`--env.perturbation.std` must be a finite number >= 0"),
        ({"mean": math.inf}, r"`--env.perturbation.mean` must be a finite number. Got inf"),
        ({"kind": "square"}, r"`--env.perturbation.kind` must be one of"),
    ],
)
def test_bad_perturbation_values_name_the_env_flag(kwargs, message):
    with pytest.raises(ConfigError, match=message):
        PerturbationConfig(**kwargs)


def test_a_layout_of_the_right_size_but_the_wrong_meaning_is_refused():
    config = PreTrainedConfig.get_choice_class("mvp")(action_layout="xyz_rpy_gripper")
    rotvec = {"action": {"names": ["dx", "dy", "dz", "drx", "dry", "drz", "gripper"]}}
    with pytest.raises(ConfigError, match=r"reads dims 3..5 as rpy, but the dataset's action names .* are rotvec"):
        config.set_dataset_feature_metadata(rotvec)
    config.set_dataset_feature_metadata({"action": {"names": ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "g"]}})
    config.set_dataset_feature_metadata({"action": {"names": [f"a{i}" for i in range(7)]}})  # says nothing: kept


def test_swol_refuses_a_future_offset_no_sample_reaches():
    from lerobot_policy_vla_ext.swol.swol_common import check_future_frames

    config = PreTrainedConfig.get_choice_class("swol_pi0")(
        paligemma_size="gemma_tiny", action_expert_size="gemma_tiny_expert", vision_variant="siglip_tiny",
        swol_target_layer=1, chunk_size=200, n_action_steps=50,
    )  # fmt: skip
    with pytest.raises(ConfigError, match=r"gives c = 200, but the longest of the dataset's 3 episodes has 60 frames"):
        check_future_frames(config, [40, 60, 50])
    check_future_frames(config, [40, 260, 50])  # some samples reach t + c: trains (with a warning)


@pytest.mark.slow
def test_our_messages_reach_the_user_under_lerobot_train(tmp_path):
    """LeRobot's parser used to print only "Couldn't instantiate class GFVLAConfig"; ours names the flag."""
    result = _cli([str(BIN / "lerobot-train"), "--policy.type=gf_vla", *PI_TINY_FLAGS, "--policy.temperature=nan",
                   "--dataset.repo_id=local/x", f"--dataset.root={tmp_path}"])  # fmt: skip
    assert result.returncode != 0
    assert "`--policy.temperature` must be a finite number > 0. Got nan" in result.stdout + result.stderr


@pytest.mark.slow
def test_swol_with_no_reachable_future_frame_fails_under_lerobot_train(tmp_path):
    dataset = make_synthetic_dataset(make_synthetic_config(tmp_path / "data"))  # episodes of 5-8 frames
    result = _cli([str(BIN / "lerobot-train"), "--policy.type=swol_pi0", *PI_TINY_FLAGS, "--policy.swol_target_layer=1",
                   "--policy.chunk_size=20", "--policy.n_action_steps=5", "--dataset.repo_id=local/synthetic",
                   f"--dataset.root={dataset.root}", "--steps=2", "--batch_size=2", "--num_workers=0",
                   "--trackio.enable=false", f"--output_dir={tmp_path / 'out'}"])  # fmt: skip
    assert result.returncode != 0
    assert "no sample has a frame at t + c" in result.stdout + result.stderr


# --- nothing a user made is lost -------------------------------------------------------------------------------


def _fake_checkpoint(checkpoints: Path, step: int, complete: bool = True) -> Path:
    folder = checkpoints / f"{step:06d}"
    for name in runner.CHECKPOINT_FILES:
        if complete or "training_state" not in name:
            (folder / name).parent.mkdir(parents=True, exist_ok=True)
            (folder / name).write_text(json.dumps({"step": step}) if name.endswith(".json") else "weights")
    return folder


def _finished_run(tmp_path: Path, steps: int = 4) -> tuple[Path, dict]:
    run_dir, spec = tmp_path / "run", {"steps": steps, "config": "x.json"}
    checkpoints = run_dir / "output" / "checkpoints"
    _fake_checkpoint(checkpoints, 2)
    newest = _fake_checkpoint(checkpoints, steps)
    (checkpoints / "last").symlink_to(newest.name)
    (run_dir / "run_spec.json").write_text(json.dumps(spec))
    (run_dir / "train.log").write_text("the log\n")
    return run_dir, spec


def test_a_finished_run_without_its_last_link_is_reused_and_the_link_repaired(tmp_path, monkeypatch):
    run_dir, spec = _finished_run(tmp_path)
    (run_dir / "output" / "checkpoints" / "last").unlink()  # a kill between LeRobot's unlink and symlink
    monkeypatch.setattr(runner, "run_logged", lambda *a, **k: pytest.fail("retrained a finished run"))
    model = runner.train(run_dir, spec, [], "run")
    assert model == run_dir / "output" / "checkpoints" / "000004" / "pretrained_model"
    assert os.readlink(run_dir / "output" / "checkpoints" / "last") == "000004"
    assert (run_dir / "train.log").read_text() == "the log\n" and (model / "model.safetensors").is_file()


def test_an_incomplete_newest_checkpoint_resumes_from_the_complete_one(tmp_path, monkeypatch):
    run_dir, spec = _finished_run(tmp_path, steps=4)
    checkpoints = run_dir / "output" / "checkpoints"
    _fake_checkpoint(checkpoints, 6, complete=False)  # killed while LeRobot wrote its training state
    commands = []
    monkeypatch.setattr(runner, "run_logged", lambda command, *a, **k: commands.append(command))
    with pytest.raises(RuntimeError, match="ended without a complete checkpoint at step 8"):
        _resume(run_dir, spec, 8)  # the fake lerobot-train writes no checkpoint
    assert (
        commands and f"--config_path={checkpoints / '000004' / 'pretrained_model' / 'train_config.json'}" in commands[0]
    )
    assert (checkpoints / "000002").is_dir() and (checkpoints / "000006").is_dir()  # nothing deleted


def _resume(run_dir: Path, spec: dict, steps: int) -> Path:
    (run_dir / "run_spec.json").write_text(json.dumps({**spec, "steps": steps}))
    return runner.train(run_dir, {**spec, "steps": steps}, [], "run")


def test_a_run_of_other_settings_is_refused_not_deleted(tmp_path):
    run_dir, spec = _finished_run(tmp_path)
    with pytest.raises(ValueError, match="was trained with"):
        runner.train(run_dir, {**spec, "steps": 5}, [], "run")
    assert (run_dir / "output" / "checkpoints" / "000004" / "pretrained_model").is_dir()


@pytest.mark.parametrize("what", ["folder_with_files", "plain_file", "working_folder", "foreign_dataset"])
def test_overwrite_replaces_only_a_dataset_of_ours(tmp_path, monkeypatch, what):
    target = tmp_path / "target"
    if what == "folder_with_files":
        target.mkdir()
        (target / "thesis.tex").write_text("years of work")
    elif what == "plain_file":
        target.write_text("a file")
    elif what == "working_folder":
        target.mkdir()
        (target / "notes.txt").write_text("keep")
        monkeypatch.chdir(target)
        target = Path(".")
    else:
        (target / "meta").mkdir(parents=True)
        (target / "meta" / "info.json").write_text("{}")  # a LeRobot dataset, but not made by our makers
    before = sorted(p.name for p in tmp_path.rglob("*"))
    with pytest.raises(FileExistsError, match="Refusing to replace"):
        make_synthetic_dataset(make_synthetic_config(target, overwrite=True))
    assert sorted(p.name for p in tmp_path.rglob("*")) == before  # nothing deleted, nothing left behind


def test_overwrite_replaces_our_own_dataset(tmp_path):
    root = tmp_path / "data"
    make_synthetic_dataset(make_synthetic_config(root, num_episodes=2))
    make_synthetic_dataset(make_synthetic_config(root, num_episodes=3, overwrite=True))
    assert json.loads((root / MAKER_RECORD).read_text())["options"]["num_episodes"] == 3


def test_a_second_maker_on_the_same_root_fails_clearly(tmp_path):
    root = tmp_path / "data"
    with writer_running(root, "maker") as pid:  # a live maker holds the root
        with pytest.raises(FileExistsError, match=rf"Another maker \(pid {pid}\) is writing"):
            make_synthetic_dataset(make_synthetic_config(root))
        assert not root.exists()
    (tmp_path / ".data.lock").write_text(str(os.getpid()))  # a lock file a killed writer left: nothing holds it
    make_synthetic_dataset(make_synthetic_config(root))
    assert not (tmp_path / ".data.lock").exists()


def test_simultaneous_takeovers_of_a_left_lock_have_one_winner_each_time(tmp_path):
    """150 rounds of 4 writers racing for a lock file a killed writer left: never two holders at once."""
    import threading

    from lerobot_vla_ext.io import exclusive

    target, state, guard = tmp_path / "out", {"holding": 0, "most": 0, "won": 0}, threading.Lock()

    def take(start: threading.Barrier) -> None:
        start.wait()
        try:
            with exclusive(target, "writer", "--out"):
                with guard:
                    state["holding"] += 1
                    state["most"], state["won"] = max(state["most"], state["holding"]), state["won"] + 1
                time.sleep(0.002)
                with guard:
                    state["holding"] -= 1
        except FileExistsError:
            pass

    for _ in range(150):
        (tmp_path / ".out.lock").write_text("999999999")  # left behind by a writer that is gone
        start = threading.Barrier(4)
        threads = [threading.Thread(target=take, args=(start,)) for _ in range(4)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
    assert state["most"] == 1 and state["won"] >= 150


LAUNCHER = """import subprocess, sys, os
from lerobot_vla_ext.io import exclusive
with exclusive(sys.argv[1], "lerobot-train", "--output_dir") as lock:
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"], pass_fds=(lock.fd,),
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    lock.add_writer(child.pid)
    print(child.pid, flush=True)
    os._exit(0)  # killed: no release
"""


def test_a_lock_stays_held_while_a_child_given_it_still_writes(tmp_path):
    """A main job killed mid-training: the lerobot-train it launched holds the lock it was given, so a rerun
    refuses, naming that live writer, until it is gone."""
    from lerobot_vla_ext.io import exclusive

    target = tmp_path / "output"
    done = subprocess.run([sys.executable, "-c", LAUNCHER, str(target)], capture_output=True, text=True, timeout=60)
    child = int(done.stdout.split()[0])
    try:
        with pytest.raises(FileExistsError, match=rf"Another lerobot-train \(pid {child}\) is writing"):
            with exclusive(target, "lerobot-train", "--output_dir"):
                pass
    finally:
        os.kill(child, signal.SIGKILL)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            os.kill(child, 0)
            time.sleep(0.1)
        except ProcessLookupError:
            break
    with exclusive(target, "lerobot-train", "--output_dir"):
        pass


def test_lerobot_train_dies_with_the_main_job_that_launched_it(tmp_path):
    """`kill -9` of the main job used to leave its lerobot-train running; the child now dies with it (Linux)."""
    child_code = "import os, time; print(os.getpid(), flush=True); time.sleep(120)"
    launcher = ("import sys, pathlib; from lerobot_vla_ext.tools.main_job.runner import run_logged; "
                f"run_logged([sys.executable, '-c', {child_code!r}], pathlib.Path(sys.argv[1]))")  # fmt: skip
    log = tmp_path / "train.log"
    job = subprocess.Popen([sys.executable, "-c", launcher, str(log)], stdout=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while (not log.exists() or not log.read_text().strip()) and time.monotonic() < deadline:
        time.sleep(0.1)
    child = int(log.read_text().split()[0])
    job.kill()
    job.wait()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            os.kill(child, 0)
        except ProcessLookupError:
            return
        time.sleep(0.1)
    os.kill(child, signal.SIGKILL)
    pytest.fail(f"lerobot-train's stand-in (pid {child}) outlived the job that launched it")


def test_a_replaced_folder_comes_back_when_the_new_one_cannot_be_put_in_place(tmp_path, monkeypatch):
    from lerobot_vla_ext import io

    target = tmp_path / "out"
    target.mkdir()
    (target / "model.txt").write_text("finished")
    real_replace, calls = os.replace, []

    def failing_second_rename(src, dst):  # the old folder moves aside, then the new one fails to move in
        calls.append(Path(dst).name)
        if len(calls) == 2:
            raise OSError(28, "No space left on device")
        real_replace(src, dst)

    monkeypatch.setattr(io.os, "replace", failing_second_rename)
    with pytest.raises(OSError, match="No space left"):
        with io.staged_folder(target, "tool", "--out", overwrite=True) as staged:
            staged.mkdir()
            (staged / "model.txt").write_text("new")
    assert (target / "model.txt").read_text() == "finished" and sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_a_second_main_job_on_one_output_dir_stops_at_once(tmp_path):
    out = tmp_path / "main"
    with writer_running(out, "lerobot-vla-main") as pid:
        done = subprocess.run([str(BIN / "lerobot-vla-main"), "--quick", f"--output-dir={out}"], env=ENV,
                              capture_output=True, text=True, timeout=300)  # fmt: skip
    assert done.returncode == 2, done.stderr[-2000:]
    assert f"lerobot-vla-main: error: Another lerobot-vla-main (pid {pid}) is writing {out}" in done.stderr
    assert not out.exists()


def test_the_main_job_launches_lerobot_train_under_a_lock_on_its_output_dir(tmp_path, monkeypatch):
    """LeRobot's own check that --output_dir is new races; the main job never starts a second lerobot-train on
    a folder one of ours is training in."""
    from lerobot_vla_ext.io import exclusive

    launched = []

    def fake_lerobot_train(command, log_path, progress="", env=None, lock=None):
        out = Path(next(arg for arg in command if arg.startswith("--output_dir=")).split("=", 1)[1])
        with pytest.raises(FileExistsError, match=rf"Another lerobot-train \(pid {os.getpid()}\) is writing"):
            with exclusive(out, "lerobot-train", "--output_dir"):
                pass
        launched.append(out)

    monkeypatch.setattr(runner, "run_logged", fake_lerobot_train)
    with pytest.raises(RuntimeError, match="ended without a complete checkpoint"):
        runner.train(tmp_path / "run", {"steps": 2}, ["--steps=2"], "run")
    assert launched == [tmp_path / "run" / "output"] and not (tmp_path / "run" / ".output.lock").exists()


@pytest.mark.slow
def test_a_killed_maker_leaves_nothing_that_loads_and_the_next_run_cleans_up(tmp_path):
    root = tmp_path / "data"
    command = [str(BIN / "lerobot-vla-data"), "synthetic", "--root", str(root), "--num-episodes", "400",
               "--image-height", "16", "--image-width", "16"]  # fmt: skip
    maker = subprocess.Popen(command, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while not list(tmp_path.glob(".data.*.partial/data/meta")) and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(1.0)  # well inside writing episodes
    maker.send_signal(signal.SIGKILL)
    maker.wait()
    assert not root.exists() and list(tmp_path.glob(".data.*.partial"))  # nothing at root, its staging left
    result = _cli([*command[:4], "--num-episodes", "2", *command[6:]])
    assert result.returncode == 0, result.stderr
    assert root.is_dir() and not list(tmp_path.glob(".data.*"))  # the killed run's staging and lock are gone


def test_atomic_writes_leave_nothing_half_written(tmp_path):
    target = tmp_path / "report.md"
    write_text_atomic(target, "old")
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("crash mid-write")
    assert target.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["report.md"]
    folder = tmp_path / "a_folder"
    folder.mkdir()
    with pytest.raises(IsADirectoryError):
        write_text_atomic(folder, "x")  # the destination is a folder: refused, no temporary file left
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_folder", "report.md"]


def test_fingerprints_follow_content_not_paths(tmp_path):
    root = tmp_path / "data"
    make_synthetic_dataset(make_synthetic_config(root, num_episodes=2, seed=0))
    first = fingerprint(root)
    assert fingerprint(root) == first
    make_synthetic_dataset(make_synthetic_config(root, num_episodes=2, seed=1, overwrite=True))  # remade in place
    assert fingerprint(root) != first


# --- expected errors of our CLIs: one line, exit code 2, no traceback ----------------------------------------

CLI_ERRORS = [
    (
        ["lerobot-vla-probe", "--policy.path=/nonexistent/ckpt", "--dataset.root=/nonexistent/data"],
        "`--policy.path` /nonexistent/ckpt: no such folder here (a path is never looked up on the hub",
    ),
    (  # ./corrupt is a folder here: corrupt/model is a path (a typo), not the hub repo of a user "corrupt"
        ["lerobot-vla-replay", "--policy.path=corrupt/model", "--dataset.root={data}"],
        "`--policy.path` corrupt/model: no such folder here",
    ),
    (
        ["lerobot-vla-replay", "--policy.path=owner/model", "--dataset.root={data}"],
        "`--policy.path` owner/model: not a local folder, and the hub repo could not be read (the hub is off "
        "(HF_HUB_OFFLINE=1) and it is not in the hub cache)",
    ),
    (
        ["lerobot-vla-probe", "--policy.path=owner/model", "--dataset.root=/nonexistent/data"],
        "`--dataset.root` /nonexistent/data is not a folder",
    ),
    (
        ["lerobot-vla-attention", "--policy.path=owner/model", "--dataset.root={corrupt}"],  # checked before the hub
        "meta/info.json is not valid JSON",
    ),
    (
        ["lerobot-vla-attention", "--policy.path=./not_here", "--dataset.root={data}"],
        "`--policy.path` ./not_here: no such folder here",
    ),
    (
        ["lerobot-vla-attention", "--policy.path=x/y", "--dataset.root={data}", "--output={data}"],
        "`--output` {data} is a folder",
    ),
    (["lerobot-vla-data", "synthetic", "--root", ".", "--overwrite"], "Refusing to replace"),
    (["lerobot-vla-data", "synthetic", "--root", "{data}"], "already exists. Pass overwrite=True"),
]


@pytest.mark.parametrize(("command", "message"), CLI_ERRORS, ids=[" ".join(c[:2]) for c, _ in CLI_ERRORS])
def test_cli_errors_are_one_line_without_a_traceback(command, message, tmp_path, synthetic_dataset):
    corrupt = tmp_path / "corrupt"
    (corrupt / "meta").mkdir(parents=True)
    (corrupt / "meta" / "info.json").write_text("{ not json")
    paths = {"corrupt": str(corrupt), "data": str(synthetic_dataset.root)}
    command = [part.format(**paths) for part in command]
    result = _cli([str(BIN / command[0]), *command[1:]], cwd=tmp_path)
    assert result.returncode == 2, result.stdout + result.stderr
    assert "Traceback" not in result.stderr and message.format(**paths) in result.stderr, result.stderr
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr


@pytest.fixture(scope="module")
def small_checkpoint(tmp_path_factory, synthetic_dataset):
    from conftest import save_pi_checkpoint

    return save_pi_checkpoint("vla_ext_pi05", synthetic_dataset, tmp_path_factory.mktemp("ckpt") / "pi05")


def _truncate(folder: Path) -> None:
    """Half the weights, in a checkpoint without our card (whose sha256 record would report the change first)."""
    (folder / "README.md").unlink()
    weights = folder / "model.safetensors"
    with open(weights, "r+b") as handle:
        handle.truncate(weights.stat().st_size // 2)


def _overwrite_4kib(folder: Path) -> None:
    weights = folder / "model.safetensors"
    with open(weights, "r+b") as handle:
        handle.seek(weights.stat().st_size // 2)
        handle.write(bytes(range(256)) * 16)


def _remote_code_step(folder: Path) -> None:
    """A foreign processor config naming LeRobot's action tokenizer step with a hub repo and remote code."""
    config = json.loads((folder / "policy_preprocessor.json").read_text())
    config["steps"].append({"registry_name": "action_tokenizer_processor",
                            "config": {"tokenizer_name": "someone/fast", "trust_remote_code": True}})  # fmt: skip
    (folder / "policy_preprocessor.json").write_text(json.dumps(config))


DAMAGE = {
    "truncated weights": (_truncate, "model.safetensors is not a readable safetensors file"),
    "4 KiB of weights overwritten": (_overwrite_4kib, "model.safetensors was edited since it was written"),
    "no processor json": (lambda f: (f / "policy_preprocessor.json").unlink(), "'policy_preprocessor.json' not found"),
    "remote code step": (_remote_code_step, "Step 'action_tokenizer_processor' needs custom code"),
}


@pytest.mark.parametrize("damage", sorted(DAMAGE))
def test_a_damaged_or_foreign_checkpoint_is_refused_in_one_line(damage, small_checkpoint, synthetic_dataset, tmp_path):
    """Each through the installed lerobot-vla-replay (loading as lerobot-eval does): exit 2, one line naming
    what is wrong. The remote-code step is refused by LeRobot 0.7.1's own pipeline loader (callers must consent
    with trust_remote_code, which no tool of ours passes)."""
    import shutil

    spoil, message = DAMAGE[damage]
    folder = tmp_path / "checkpoint"
    shutil.copytree(small_checkpoint, folder)
    spoil(folder)
    result = _cli([str(BIN / "lerobot-vla-replay"), f"--policy.path={folder}",
                   f"--dataset.root={synthetic_dataset.root}"], cwd=tmp_path)  # fmt: skip
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr[-3000:]
    errors = [line for line in result.stderr.splitlines() if line.startswith("lerobot-vla-replay: error:")]
    assert len(errors) == 1 and message in errors[0], result.stderr[-3000:]


@pytest.mark.parametrize("tool", ["lerobot-vla-replay", "lerobot-vla-attention", "lerobot-vla-probe"])
def test_a_dataset_of_other_dimensions_is_refused_naming_both_shapes(tool, small_checkpoint, synthetic_dataset,
                                                                    tmp_path_factory, tmp_path):  # fmt: skip
    other = tmp_path_factory.getbasetemp() / "wider_state"
    if not other.exists():
        make_synthetic_dataset(make_synthetic_config(other, state_dim=11, min_length=8, max_length=10))
    checkpoint, extra = small_checkpoint, []
    if tool == "lerobot-vla-attention":  # MVP's analysis
        from conftest import MVP_TINY_OPTIONS, save_checkpoint
        from lerobot.policies.factory import make_policy_config

        mvp = make_policy_config("mvp", **MVP_TINY_OPTIONS, action_layout="xyz_rotvec_gripper")
        checkpoint = save_checkpoint(mvp, synthetic_dataset, tmp_path / "mvp")
        extra = [f"--output={tmp_path / 'a.json'}"]
    elif tool == "lerobot-vla-probe":
        extra = [f"--output_dir={tmp_path / 'probe'}"]
    result = _cli([str(BIN / tool), f"--policy.path={checkpoint}", f"--dataset.root={other}", *extra], cwd=tmp_path)
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr[-3000:]
    errors = [line for line in result.stderr.splitlines() if line.startswith(f"{tool}: error:")]
    assert len(errors) == 1 and "was trained on `observation.state` of shape (8,), the dataset" in errors[0], errors
    assert "has (11,)" in errors[0]


def test_an_unchanged_checkpoint_loads_and_its_card_records_its_weights(small_checkpoint):
    from lerobot_vla_ext.cards import recorded_model_sha256
    from lerobot_vla_ext.io import sha256_file
    from lerobot_vla_ext.tools.loading import load_checkpoint

    assert recorded_model_sha256(small_checkpoint) == sha256_file(small_checkpoint / "model.safetensors")
    assert load_checkpoint(small_checkpoint)[0].type == "vla_ext_pi05"


def test_hub_names_offline_or_unreachable_and_missing_folders_are_named(tmp_path, monkeypatch):
    import httpx
    from huggingface_hub import constants

    from lerobot_vla_ext.backbones.fast_tokenizer import load_action_tokenizer
    from lerobot_vla_ext.cli import resolve_checkpoint

    with pytest.raises(ConfigError, match=r"`--policy.action_tokenizer_name` ./fast: no such folder here"):
        load_action_tokenizer("./fast")  # before: looked up as a hub repo
    with pytest.raises(ConfigError, match=r"`--policy.action_tokenizer_name` owner/fast: .*the hub is off"):
        load_action_tokenizer("owner/fast")

    def unreachable(*args, **kwargs):
        raise httpx.ConnectError("[Errno -3] Temporary failure in name resolution")

    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", False)
    monkeypatch.setattr("huggingface_hub.snapshot_download", unreachable)
    with pytest.raises(ConfigError, match=r"`--policy.path` owner/model: .*cannot be reached \(ConnectError\)"):
        resolve_checkpoint("owner/model")


def test_lerobot_train_prints_our_config_errors_in_one_line(tmp_path, synthetic_dataset):
    """Under LeRobot's own CLIs the plugin turns our ConfigErrors into one line (other errors keep LeRobot's
    traceback); here a path-like --policy.pretrained_path that does not exist, never looked up on the hub."""
    (tmp_path / "outputs").mkdir()
    result = _cli([str(BIN / "lerobot-train"), "--policy.type=vla_ext_pi05", "--policy.pretrained_path=outputs/model",
                   "--dataset.repo_id=local/data", f"--dataset.root={synthetic_dataset.root}", "--steps=1",
                   "--policy.push_to_hub=false", f"--output_dir={tmp_path / 'run'}", *PI_TINY_FLAGS],
                  cwd=tmp_path)  # fmt: skip
    assert result.returncode != 0 and "Traceback" not in result.stderr, result.stderr[-3000:]
    assert "lerobot-train: error: `--policy.pretrained_path` outputs/model: no such folder here" in result.stderr
    (tmp_path / "train.json").write_text('{"steps": 3,\n "policy": {,}}')  # LeRobot's parser: a bare JSONDecodeError
    result = _cli([str(BIN / "lerobot-train"), "--config_path=train.json"], cwd=tmp_path)
    assert result.returncode != 0 and "Traceback" not in result.stderr, result.stderr[-3000:]
    assert "lerobot-train: error: --config_path train.json: not valid JSON (line 2, column 13" in result.stderr


def test_hub_backbones_and_tokenizers_offline_are_named_by_their_flag():
    from lerobot_vla_ext.backbones.mvp_encoders import build_language_model
    from lerobot_vla_ext.backbones.tokenizers import action_side_tokenizer, make_tokenizer_step

    with pytest.raises(ConfigError, match=r"`--policy.language_model` someone/llama: not a local folder, and the "
                                          r"hub repo could not be read \(the hub is off"):  # fmt: skip
        build_language_model("someone/llama")
    with pytest.raises(ConfigError, match=r"`--policy.text_tokenizer_name` someone/tok: .*the hub is off"):
        action_side_tokenizer("someone/tok")
    flags = "`--policy.tokenizer_name / --policy.text_tokenizer_name`"
    with pytest.raises(ConfigError, match=rf"{flags} someone/tok: not a local folder, and the hub repo could not"):
        make_tokenizer_step("someone/tok", max_length=8)


def test_fast_tokenizer_fit_on_a_dataset_without_stats_is_one_line(synthetic_dataset, tmp_path, capsys):
    import shutil

    from lerobot_vla_ext.tools.fast_tokenizer_cli import main

    root = tmp_path / "data"
    shutil.copytree(synthetic_dataset.root, root)
    (root / "meta" / "stats.json").unlink()
    assert main([f"--dataset.root={root}", "--chunk_size=4", f"--output_dir={tmp_path / 'fast'}"]) == 2
    assert (
        "has no action statistics (meta/stats.json), which --normalization QUANTILES needs" in capsys.readouterr().err
    )
    assert not (tmp_path / "fast").exists()


READ_ONLY_CASES = {
    "data": (["lerobot-vla-data", "synthetic", "--root", "{ro}/data", "--num-episodes", "2"], "--root {ro}/data"),
    "fast tokenizer": (
        ["lerobot-vla-fast-tokenizer", "--dataset.root={data}", "--chunk_size=4", "--output_dir={ro}/fast"],
        "--output_dir {ro}/fast",
    ),  # fmt: skip
    "main job": (["lerobot-vla-main", "--quick", "--output-dir={ro}/main"], "--output-dir {ro}/main"),
    "replay output": (
        ["lerobot-vla-replay", "--policy.path={checkpoint}", "--dataset.root={data}", "--output={ro}/replay.json"],
        "`--output` {ro}/replay.json",
    ),  # fmt: skip
}


@pytest.mark.parametrize("case", sorted(READ_ONLY_CASES))
def test_a_read_only_folder_is_one_line_for_an_unprivileged_user(case, tmp_path, synthetic_dataset, small_checkpoint):
    """Run as user nobody when the tests run as root (who writes anywhere), keeping only the right to read and
    search every folder (CAP_DAC_READ_SEARCH: the interpreter may live under /root), never to write."""
    import shutil

    command, named = READ_ONLY_CASES[case]
    ro, home = tmp_path / "ro", tmp_path / "home"
    ro.mkdir(mode=0o555)
    ro.chmod(0o555)
    home.mkdir()
    home.chmod(0o777)
    prefix = []
    if os.geteuid() == 0:
        if shutil.which("setpriv") is None:
            pytest.skip("running as root without setpriv: nothing here can be made read-only")
        prefix = ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", "--inh-caps=+dac_read_search",
                  "--ambient-caps=+dac_read_search"]  # fmt: skip
    paths = {"ro": ro, "data": synthetic_dataset.root, "checkpoint": small_checkpoint}
    command = [part.format(**paths) for part in command]
    env = {**ENV, "HOME": str(home), "HF_HOME": str(home / "hf"), "TRACKIO_DIR": str(home / "trackio")}
    result = subprocess.run([*prefix, str(BIN / command[0]), *command[1:]], env=env, cwd=home, capture_output=True,
                            text=True, timeout=300)  # fmt: skip
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr[-3000:]
    errors = [line for line in result.stderr.splitlines() if ": error: " in line]
    wanted = f"{named.format(**paths)}: cannot write there ({ro} is not writable by this user)"
    assert len(errors) == 1 and wanted in errors[0], errors
    assert list(ro.iterdir()) == []


def test_libero_check_is_not_ready_when_its_config_points_at_another_installation(tmp_path, monkeypatch):
    """A LIBERO config written by another environment (its own hf-libero and assets) is not this one's."""
    import yaml

    from lerobot_vla_ext.tools import libero_setup

    if libero_setup.hf_libero_package() is None or libero_setup.installed_assets() is None:
        if os.environ.get("VLA_EXT_REQUIRE_LIBERO"):  # scripts/test.sh installs the extra: it must run there
            pytest.fail("the `libero` extra is not installed")
        pytest.skip("needs the `libero` extra")
    package = libero_setup.hf_libero_package()
    config = tmp_path / "config.yaml"
    monkeypatch.setenv("LIBERO_CONFIG_PATH", str(tmp_path))
    ours = libero_setup.wanted_config(package)
    config.write_text(yaml.safe_dump(ours))
    assert not [p for p in libero_setup.check() if "another installation" in p]
    other = tmp_path / "other_env" / "libero"
    for sub in ("bddl_files", "init_files"):
        (other / sub).mkdir(parents=True)
    config.write_text(yaml.safe_dump(libero_setup.wanted_config(other)))
    problems = libero_setup.check()
    assert any("points at another installation" in p and str(other) in p for p in problems), problems


def test_a_full_disk_ends_the_maker_in_one_line_and_leaves_nothing(tmp_path, monkeypatch, capsys):
    """ENOSPC while an episode is written (injected where LeRobot saves episodes): one line, exit code 2,
    nothing at --root and no staging folder left."""
    import errno

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_vla_ext.data.cli import main as data_cli

    def full_disk(self, *args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(LeRobotDataset, "save_episode", full_disk)
    root = tmp_path / "data"
    code = data_cli(["synthetic", "--root", str(root), "--num-episodes", "2", "--image-height", "16",
                     "--image-width", "16"])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and "No space left on device" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1, err
    assert not root.exists() and not list(tmp_path.glob(".data.*"))


def test_a_finished_run_whose_training_state_was_deleted_is_reused_not_retrained(tmp_path, monkeypatch):
    """Users delete `training_state/` to save disk: the final model is finished work, evaluated as it is."""
    import shutil

    run_dir, spec = _finished_run(tmp_path)
    checkpoints = run_dir / "output" / "checkpoints"
    for step in ("000002", "000004"):
        shutil.rmtree(checkpoints / step / "training_state")
    monkeypatch.setattr(runner, "run_logged", lambda *a, **k: pytest.fail("retrained a finished run"))
    model = runner.train(run_dir, spec, [], "run")
    assert model == checkpoints / "000004" / "pretrained_model" and (model / "model.safetensors").is_file()


def test_models_without_a_resumable_state_before_the_final_step_are_never_deleted(tmp_path, monkeypatch):
    import shutil

    run_dir, spec = _finished_run(tmp_path, steps=4)
    checkpoints = run_dir / "output" / "checkpoints"
    for step in ("000002", "000004"):
        shutil.rmtree(checkpoints / step / "training_state")
    monkeypatch.setattr(runner, "run_logged", lambda *a, **k: pytest.fail("trained over the models"))
    with pytest.raises(RuntimeError, match=r"holds trained models \(steps \[2, 4\]\).*nothing was deleted"):
        _resume(run_dir, spec, 8)  # more steps asked: the models cannot be resumed
    assert all((checkpoints / s / "pretrained_model" / "model.safetensors").is_file() for s in ("000002", "000004"))


@pytest.mark.parametrize("policy_type", ["vla_ext_pi05", "gf_vla"])
def test_a_chunk_longer_than_every_episode_is_refused(synthetic_dataset, policy_type):
    """--policy.chunk_size=500 on short episodes used to train on targets of almost nothing but padding."""
    from conftest import make_pi_config
    from lerobot.policies.factory import make_policy

    from lerobot_vla_ext.checks import ConfigError

    longest = max(int(n) for n in synthetic_dataset.meta.episodes["length"])
    config = make_pi_config(policy_type, chunk_size=500, n_action_steps=10, input_features={}, output_features={})
    with pytest.raises(ConfigError, match=rf"--policy.chunk_size=500 is longer than every episode .*{longest} frames"):
        make_policy(config, ds_meta=synthetic_dataset.meta)
    fits = make_pi_config(policy_type, chunk_size=longest, n_action_steps=1, input_features={}, output_features={})
    make_policy(fits, ds_meta=synthetic_dataset.meta)


@pytest.mark.parametrize("umask", [0o022, 0o077])
def test_written_files_get_the_mode_the_umask_gives(umask, tmp_path):
    """Our atomic writes (a dataset's maker record, a checkpoint's card, summaries) get the mode any file of this
    user gets: 0644 under umask 022, so another user's lerobot-train reads a shared dataset."""
    import stat

    from lerobot_vla_ext.io import write_json_atomic, write_text_atomic
    from lerobot_vla_ext.maker_record import write_maker_record

    previous = os.umask(umask)
    try:
        written = [write_json_atomic(tmp_path / "summary.json", {"a": 1}),
                   write_text_atomic(tmp_path / "README.md", "x"),
                   write_maker_record(tmp_path / "data", {"episodes": []})]  # fmt: skip
    finally:
        os.umask(previous)
    for path in written:
        assert stat.S_IMODE(Path(path).stat().st_mode) == 0o666 & ~umask, path


def test_a_dataset_with_non_finite_statistics_is_refused_before_training(synthetic_dataset):
    """NaN actions in the data used to train to rc 0 with a NaN loss at every step and save NaN weights; LeRobot's
    statistics of such data are NaN, and the policy refuses them at once, naming the feature."""
    import copy

    from conftest import make_pi_config
    from lerobot.policies.factory import make_policy

    from lerobot_vla_ext.checks import ConfigError

    meta = copy.copy(synthetic_dataset.meta)
    meta.stats = copy.deepcopy(synthetic_dataset.meta.stats)
    meta.stats["action"]["mean"] = meta.stats["action"]["mean"] * float("nan")
    config = make_pi_config("vla_ext_pi05", input_features={}, output_features={})
    with pytest.raises(ConfigError, match=r"statistics of `action` hold non-finite values \(mean: "):
        make_policy(config, ds_meta=meta)


@pytest.mark.parametrize("policy_type", ["vla_ext_pi05", "gf_vla", "swol_pi05"])
def test_training_stops_at_the_first_non_finite_loss_naming_the_batch(policy_type):
    """A NaN in a batch used to train on, writing NaN into every weight (125 of 133 tensors of the saved
    checkpoint); the first non-finite loss now stops training before the optimizer step."""
    from conftest import make_pi_batch, make_pi_config
    from lerobot.policies.factory import get_policy_class

    policy = get_policy_class(policy_type)(make_pi_config(policy_type))
    policy.train()
    batch = make_pi_batch()
    if policy_type.startswith("swol"):
        batch.update({f"swol_future.{k}": v for k, v in batch.items() if k.startswith("observation.")})
    policy.forward(batch)  # a finite batch: training goes on
    batch["action"] = batch["action"].clone()
    batch["action"][0, 0, 0] = float("nan")
    with pytest.raises(FloatingPointError, match=rf"`{policy_type}`: the training loss is nan at training batch 2 "):
        policy.forward(batch)
