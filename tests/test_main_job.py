"""The main job: its report helpers, and an interrupted run that continues from the last finished stage."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import BIN
from scipy.stats import binomtest

from lerobot_vla_ext.checks import ConfigError
from lerobot_vla_ext.tools.main_job.cli import parse_args
from lerobot_vla_ext.tools.main_job.metrics import read_rows, store_dir
from lerobot_vla_ext.tools.main_job.report import wilson_interval, write_report
from lerobot_vla_ext.tools.main_job.runs import CONDITIONS, GATEFLOW_RUNS, LIBERO_RUNS, RUNS, Trial


@pytest.mark.parametrize(("k", "n"), [(0, 2), (1, 2), (3, 10), (10, 10), (17, 50)])
def test_wilson_interval_matches_scipy(k, n):
    reference = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    assert wilson_interval(k, n) == pytest.approx((reference.low, reference.high), abs=1e-9)


def test_report_tables_and_plots(tmp_path):
    runs = [dict(name=n, label=RUNS[n].label, dataset=RUNS[n].dataset, config=RUNS[n].config, flags=[], steps=4,
                 train_wall_s=1.0) for n in ("pi05", "gf_vla", "cue_mvp_k8")]  # fmt: skip
    conditions = [
        {"name": c, "label": CONDITIONS[c].label, "flags": list(CONDITIONS[c].flags)} for c in ("clean", "sine")
    ]
    summary = {
        "title": "t", "mode": "quick", "wall_s": 60.0, "machine": "m", "command": "c", "settings": {"steps": 4},
        "datasets": {"metaworld": {"title": "MetaWorld", "description": "d"},
                     "memory_cue": {"title": "Memory", "description": "d"}},
        "runs": runs, "conditions": conditions,
        "results": {"pi05": {"clean": {"successes": 3, "episodes": 10}, "sine": {"successes": 0, "episodes": 10}},
                    "gf_vla": {"clean": {"successes": 10, "episodes": 10}}},
        "curves": {"pi05": [{"step": 1.0, "loss": 2.0}],
                   "gf_vla": [{"step": 1.0, "loss": 1.0, "gateflow/gate_mean": 0.5}], "cue_mvp_k8": []},
    }  # fmt: skip
    report = write_report(tmp_path, summary).read_text()
    assert "| PI05 (base) | 30 % [11, 60] (3/10) | 0 % [0, 28] (0/10) |" in report
    assert "| GF-VLA | 100 % [72, 100] (10/10) | - |" in report  # a missing evaluation is shown as missing
    assert "### Memory" in report and (tmp_path / "success.png").stat().st_size > 0
    assert (tmp_path / "training.png").stat().st_size > 0


def test_libero_runs_evaluate_on_lerobots_libero_env_with_the_made_tasks(tmp_path):
    from lerobot_vla_ext.tools.main_job.job import MainJob

    runs = "--runs=" + ",".join(LIBERO_RUNS)
    with pytest.raises(
        ConfigError,
        match=r"`--libero-tasks`='0,2' with `--conditions` \['cosine', 'sine', "
        r"'cosine_sine', 'rotation'\]: a perturbed LIBERO env runs one task per lerobot-eval",
    ):
        MainJob(parse_args([runs, "--libero-tasks=0,2", f"--output-dir={tmp_path}"]))  # LeRobot 0.7's LIBERO
    one_task = MainJob(parse_args([runs, "--libero-tasks=3", f"--output-dir={tmp_path}"]))
    perturbed = one_task.eval_args(RUNS["libero_gf_vla"], tmp_path / "ckpt", CONDITIONS["cosine"])
    assert {"--env.task_ids=[3]", *CONDITIONS["cosine"].flags} <= set(perturbed)
    job = MainJob(parse_args([runs, "--libero-tasks=0,2", "--conditions=clean", f"--output-dir={tmp_path}"]))
    assert job.datasets == ["libero_object"] and job.expected_seconds() > 0
    flags = job.eval_args(RUNS["libero_gf_vla_random"], tmp_path / "ckpt", CONDITIONS["clean"])
    assert {"--env.type=vla_ext_libero", "--env.task=libero_object", "--env.task_ids=[0,2]", "--env.episode_length=280",
            "--eval.n_episodes=2"} <= set(flags)  # fmt: skip
    assert RUNS["libero_gf_vla_random"].flags == ("--policy.gate_mode=random",)
    assert RUNS["libero_gf_vla_layer0"].flags == RUNS["gf_vla_layer0"].flags == ("--policy.gate_layer=0",)
    # the LIBERO table has the MetaWorld table's five arms, in the same order
    assert [RUNS[run].flags for run in LIBERO_RUNS] == [RUNS[run].flags for run in GATEFLOW_RUNS]
    assert job.steps(RUNS["libero_pi05"]) == 1000 and job.steps(RUNS["pi05"]) == 2000  # their own step counts
    assert "--eval.n_episodes=20" in job.eval_args(RUNS["pi05"], tmp_path / "ckpt", CONDITIONS["sine"])


def test_lerobots_memory_pi05_is_paired_with_mvp_on_the_memory_task_at_mvps_reach(tmp_path):
    from lerobot_vla_ext.tools.main_job.job import MainJob

    job = MainJob(parse_args(["--runs=cue_mvp_k8,cue_pi05_mem", f"--output-dir={tmp_path}"]))
    ours, mvp = RUNS["cue_pi05_mem"], RUNS["cue_mvp_k8"]
    assert ours.base == "cue_mvp_k8" and job.policy_field(ours, "use_visual_memory") is True
    reach = (job.policy_field(ours, "memory_frames") - 1) * job.policy_field(ours, "memory_stride")
    assert reach == job.policy_field(mvp, "history_length")  # frames back, the 3-step cue included
    for field in ("chunk_size", "n_action_steps"):
        assert job.policy_field(ours, field) == job.policy_field(mvp, field), field
    assert job.resolution_notes() == []  # the 32 px cue cameras, unresized
    without = RUNS["cue_pi05"]  # the same pi0.5 without memory, paired with it
    assert without.base == "cue_pi05_mem" and set(ours.flags) - set(without.flags) == {
        "--policy.use_visual_memory=true", "--policy.memory_frames=3", "--policy.memory_stride=4",
        "--policy.memory_temporal_attention_every=1"}  # fmt: skip
    # MVP's --train-flags of its committed arms go to MVP alone, so those arms import into a job with a pi0.5 run
    pooled = MainJob(parse_args(["--runs=cue_mvp_k8,cue_pi05_mem", "--train-flags=--policy.pool_size=[4,4]",
                                 f"--output-dir={tmp_path}"]))  # fmt: skip
    assert pooled.run_entry(Trial(mvp, 0, "cue_mvp_k8"))["flags"] == ["--policy.history_length=8",
                                                                       "--policy.pool_size=[4,4]"]  # fmt: skip
    assert pooled.run_entry(Trial(ours, 0, "cue_pi05_mem"))["flags"] == list(ours.flags)
    with pytest.raises(ConfigError, match=r"`--train-flags` '--policy.pool_siz=\[4,4\]': no run of this job has"):
        MainJob(parse_args(["--runs=cue_mvp_k8", "--train-flags=--policy.pool_siz=[4,4]", f"--output-dir={tmp_path}"]))


def test_full_mode_compares_where_the_base_learns_and_libero_is_checked_first(tmp_path, monkeypatch):
    from lerobot_vla_ext.tools import libero_setup
    from lerobot_vla_ext.tools.main_job.job import MainJob

    full, quick = parse_args([]), parse_args(["--quick"])
    assert full.tasks == "button-press-v3" and (full.train_jobs, full.eval_jobs) == (2, 2)
    assert set(full.runs) == {"pi05", "gf_vla", "gf_vla_fixed", "gf_vla_random", "swol_pi05", "cue_mvp_k8",
                              "cue_mvp_k0", "cue_mvp_k8_noso3"}  # fmt: skip
    assert [r for r in quick.runs if RUNS[r].dataset == "libero_object"] == []  # LeRobot 0.7: no LIBERO conditions
    monkeypatch.setattr(libero_setup, "check", lambda: ["not installed: hf-libero"])
    job = MainJob(parse_args(["--runs=pi05,libero_gf_vla", "--conditions=clean", f"--output-dir={tmp_path / 'out'}"]))
    with pytest.raises(RuntimeError, match=r"\['libero_gf_vla'\] need LIBERO.*not installed: hf-libero.*setup"):
        job()
    assert not (tmp_path / "out").exists()  # nothing started
    MainJob(parse_args(["--runs=pi05", f"--output-dir={tmp_path / 'out'}"])).check_simulators()  # not needed


def test_eval_jobs_evaluate_checkpoints_at_once_each_on_one_thread(tmp_path, monkeypatch):
    from lerobot_vla_ext.tools.main_job import job as main_job
    from lerobot_vla_ext.tools.main_job import runner

    spans, envs = {}, {}

    def fake_eval_batch(command, log_path, progress="", env=None):  # what eval_batch leaves
        run = log_path.parent.parent.name
        envs[run], started = env, time.monotonic()
        time.sleep(0.5)
        for entry in json.loads(Path(command[-1]).read_text()):
            Path(entry["output_dir"]).mkdir(parents=True)
            (Path(entry["output_dir"]) / "args.json").write_text(json.dumps(entry["args"]))
            result = {"per_task": [{"metrics": {"successes": [run == "gf_vla", False]}}]}
            (Path(entry["output_dir"]) / "result.json").write_text(json.dumps(result))
        spans[run] = (started, time.monotonic())

    def fake_train(job, run):
        (job.run_dir(run) / "train.log").parent.mkdir(parents=True, exist_ok=True)
        (job.run_dir(run) / "train.log").write_text("")
        return tmp_path / run.name / "pretrained_model"

    monkeypatch.setattr(runner, "run_logged", fake_eval_batch)
    monkeypatch.setattr(main_job.MainJob, "make_dataset", lambda job, dataset: {})
    monkeypatch.setattr(main_job.MainJob, "train", fake_train)
    monkeypatch.setenv("MKL_NUM_THREADS", "3")  # the caller's setting is kept
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.delenv("LP_NUM_THREADS", raising=False)
    args = ["--runs=pi05,gf_vla,mvp_k8", "--conditions=clean,sine", "--eval-jobs=2", f"--output-dir={tmp_path}"]
    main_job.MainJob(parse_args(args))()

    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["results"]["gf_vla"] == {
        c: {"successes": 1, "episodes": 2, "outcomes": [True, False]} for c in ("clean", "sine")}  # fmt: skip
    assert summary["results"]["pi05"]["clean"] == {"successes": 0, "episodes": 2, "outcomes": [False, False]}
    assert set(summary["results"]) == {"pi05", "gf_vla", "mvp_k8"}
    report = (tmp_path / "report.md").read_text()  # paired on the same episodes: gf_vla solved one pi05 did not
    cell = "+50 pp [-48, +50] (1+ / 0-, p = 1.00, q = 1.00)"  # 1 gained of 2: the exact bounds of 1 in 1, halved
    assert f"| GF-VLA | PI05 (base) | {cell} | {cell} |" in report
    assert all(env == {"OMP_NUM_THREADS": "1", "LP_NUM_THREADS": "1"} for env in envs.values()), envs
    assert spans["gf_vla"][0] < spans["pi05"][1] and spans["pi05"][0] < spans["gf_vla"][1]  # overlapping
    assert spans["mvp_k8"][0] >= min(spans["pi05"][1], spans["gf_vla"][1])  # at most 2 at once
    main_job.MainJob(parse_args(args))()  # again: every stage reused, the report rebuilt; both invocations kept
    assert len(json.loads((tmp_path / "invocations.json").read_text())) == 2
    assert "2 finished invocations of this output folder took" in (tmp_path / "report.md").read_text()


def test_arguments_are_checked():
    args = parse_args(["--quick", "--runs=gf_vla,pi05", "--steps=7"])
    assert args.runs == ["gf_vla", "pi05"] and args.steps == 7 and args.eval_episodes == 2
    with pytest.raises(SystemExit):
        parse_args(["--runs=gf_vla,nope"])
    with pytest.raises(SystemExit):
        parse_args(["--quick", "--steps=0"])
    with pytest.raises(SystemExit):
        parse_args(["--libero-eval-episodes=0"])
    with pytest.raises(SystemExit):
        parse_args(["--eval-jobs=0"])


def test_libero_data_must_not_start_from_the_evaluations_initial_states(tmp_path):
    """The data takes LIBERO's initial states 49, 48, ... (one per attempt), lerobot-eval 0, 1, ...: a made or
    reused dataset that reaches the evaluation's states is refused, naming the flags."""
    from lerobot_vla_ext.maker_record import MAKER_RECORD
    from lerobot_vla_ext.tools.main_job.job import MainJob
    from lerobot_vla_ext.tools.main_job.suites import SUITES

    libero = SUITES["libero_object"]
    args = parse_args(["--libero-episodes-per-task=40", "--libero-attempts-per-episode=1", "--libero-eval-episodes=10"])
    assert libero.maker_options(args)["max_attempts_per_episode"] == 1
    assert parse_args([]).libero_attempts_per_episode == 2
    record = {"episodes": [{"task_id": 0, "init_state": 49 - n} for n in range(40)]}  # states 49 .. 10
    libero.check_record(record, args)
    record["episodes"].append({"task_id": 2, "init_state": 8})  # a task whose expert needed more attempts
    with pytest.raises(ValueError, match=r"--libero-eval-episodes 10 .* states 0-9.*\[8\].*at most 8 evaluation"):
        libero.check_record(record, args)
    with pytest.raises(SystemExit):
        parse_args(["--libero-attempts-per-episode=0"])
    # The job checks a reused dataset too (here one made for 40 episodes with one attempt each).
    job = MainJob(parse_args(["--runs=libero_pi05", "--conditions=clean", "--libero-tasks=0,2",
                              "--libero-episodes-per-task=40", "--libero-attempts-per-episode=1",
                              f"--output-dir={tmp_path}"]))  # fmt: skip
    root = job.dataset_root("libero_object")
    (root / MAKER_RECORD).parent.mkdir(parents=True)
    (root / MAKER_RECORD).write_text(json.dumps({"options": libero.maker_options(job.args), **record}))
    assert job.make_dataset("libero_object")["episodes"] == record["episodes"]  # 2 evaluation episodes: 0, 1
    job.args.libero_eval_episodes = 10
    with pytest.raises(ValueError, match="--libero-eval-episodes 10"):
        job.make_dataset("libero_object")


def test_libero_sampled_scenes_leave_every_fixed_state_to_the_evaluation(tmp_path):
    """Data from sampled placements (--libero-init-states=sampled: episodes with no fixed initial state) passes the
    check at 50 evaluation episodes; a dataset recorded before these options existed is reused as made with their
    defaults, and one made with another noise is refused."""
    from lerobot_vla_ext.maker_record import MAKER_RECORD
    from lerobot_vla_ext.tools.main_job.job import MainJob
    from lerobot_vla_ext.tools.main_job.suites import SUITES

    libero = SUITES["libero_object"]
    args = parse_args(["--libero-init-states=sampled", "--libero-action-noise=0.3", "--libero-eval-episodes=50"])
    assert {k: libero.maker_options(args)[k] for k in ("init_states", "action_noise")} == {
        "init_states": "sampled",
        "action_noise": 0.3,
    }
    sampled = [{"task_id": 0, "init_state": None, "placement_seed": n} for n in range(80)]
    libero.check_record({"episodes": sampled}, args)
    assert "placement sampler, noise injection std 0.3" in libero.describe(args)
    assert libero.describe(parse_args([])) == libero.description
    with pytest.raises(SystemExit):
        parse_args(["--libero-init-states=random"])

    job = MainJob(
        parse_args(["--runs=libero_pi05", "--conditions=clean", "--libero-tasks=0", f"--output-dir={tmp_path}"])
    )
    root = job.dataset_root("libero_object")
    (root / MAKER_RECORD).parent.mkdir(parents=True)
    older = {k: v for k, v in libero.maker_options(job.args).items() if k not in ("init_states", "action_noise")}
    record = {"episodes": [{"task_id": 0, "init_state": 49 - n} for n in range(10)]}
    (root / MAKER_RECORD).write_text(json.dumps({"options": older, **record}))
    assert job.make_dataset("libero_object")["episodes"] == record["episodes"]
    job.args.libero_action_noise = 0.3
    with pytest.raises(ValueError, match="was made with .*not .*'action_noise': 0.3"):
        job.make_dataset("libero_object")


@pytest.mark.slow
def test_interrupted_main_job_continues_from_the_last_finished_stage(tmp_path):
    out, steps = tmp_path / "main", 12  # a checkpoint every 2 steps: killed at the first, resumed to the end
    command = [
        str(BIN / "lerobot-vla-main"),
        "--quick",
        "--runs=gf_vla",
        "--conditions=clean,cosine",
        f"--steps={steps}",
        "--save-freq=2",
        f"--output-dir={out}",
        "--train-flags=--ema.type=constant --ema.decay=0.9",
    ]  # fmt: skip  (Table 4's EMA, LeRobot's)
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    state = out / "train" / "gf_vla" / "output" / "checkpoints" / "last" / "training_state" / "training_step.json"
    first = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    deadline = time.monotonic() + 300
    while not state.exists() and first.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)
    os.killpg(first.pid, signal.SIGKILL)  # the job and its lerobot-train, mid-training
    first.wait()
    interrupted_at = json.loads(state.read_text())["step"]
    assert 2 <= interrupted_at < steps
    maker_record = out / "datasets" / "metaworld" / "meta" / "vla_ext_maker.json"
    made_at = maker_record.stat().st_mtime_ns

    second = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)
    assert second.returncode == 0, second.stdout[-3000:] + second.stderr[-3000:]
    assert "reusing" in second.stdout.split("train gf_vla")[0]  # the dataset stage
    assert f"resuming from step {interrupted_at} (lerobot-train --resume=true)" in second.stdout
    assert maker_record.stat().st_mtime_ns == made_at
    assert json.loads(state.read_text())["step"] == steps
    summary = json.loads((out / "summary.json").read_text())
    # The curve, from the run's Trackio store: the resumed launch logged every step it ran, from the
    # checkpoint step on (resumed, not restarted), its rows replacing the interrupted launch's; every step
    # appears once. Rows the killed launch had not yet handed to disk are missing (SIGKILL stops Trackio's
    # writer too): a gap before the resume step, never a wrong or doubled step.
    logged_steps = [r["step"] for r in summary["curves"]["gf_vla"]]
    assert logged_steps == sorted(set(logged_steps)) and logged_steps[-1] == steps
    assert set(range(interrupted_at + 1, steps + 1)) <= set(logged_steps)
    logged = [step for step, metrics in read_rows(store_dir(out / "train" / "gf_vla")) if "train/loss" in metrics]
    resumed = list(range(interrupted_at + 1, steps + 1))
    assert logged[-len(resumed) :] == resumed  # the resumed launch, same store
    assert all(logged.count(step) <= 1 for step in range(1, interrupted_at + 1))  # not restarted from step 1
    assert set(summary["results"]["gf_vla"]) == {"clean", "cosine"}
    assert summary["results"]["gf_vla"]["clean"]["episodes"] == 2

    results = [out / "train" / "gf_vla" / "eval" / c / "result.json" for c in ("clean", "cosine")]
    finished_at = [path.stat().st_mtime_ns for path in results]
    third = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)
    assert third.returncode == 0, third.stdout[-3000:]
    reused = third.stdout.split("eval gf_vla")[0].split("train gf_vla")[1]
    assert "reusing" in reused and f"checkpoints/{steps:06d}/pretrained_model_ema" in reused  # the averaged weights
    assert "lerobot_vla_ext.tools.main_job.eval_batch" not in third.stdout  # nothing left to evaluate
    assert [path.stat().st_mtime_ns for path in results] == finished_at

    # Finished stages are reused only for the same settings: other steps or eval flags are an error, not a
    # silent reuse.
    more_steps = subprocess.run([*command, "--steps=41"], env=env, capture_output=True, text=True, timeout=600)
    assert more_steps.returncode != 0 and "was trained with" in more_steps.stderr
    more_episodes = subprocess.run([*command, "--eval-episodes=3"], env=env, capture_output=True, text=True,
                                   timeout=600)  # fmt: skip
    assert more_episodes.returncode != 0 and "was evaluated with" in more_episodes.stderr


@pytest.mark.slow
def test_a_failing_evaluation_fails_the_batch_and_leaves_no_result(tmp_path):
    entry = {"args": ["--policy.path=/nonexistent/pretrained_model", "--env.type=vla_ext_memory_cue"],
             "output_dir": str(tmp_path / "clean"), "log": str(tmp_path / "clean.log")}  # fmt: skip
    (tmp_path / "spec.json").write_text(json.dumps([entry]))
    command = [str(BIN / "python"), "-m", "lerobot_vla_ext.tools.main_job.eval_batch", str(tmp_path / "spec.json")]
    result = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert result.returncode != 0
    assert not (tmp_path / "clean" / "result.json").exists()
    assert "Traceback" in (tmp_path / "clean.log").read_text()  # the failure is in the entry's log


# lerobot-train with LeRobot's console line replaced by another format: what a LeRobot release that changes
# MetricsTracker.__str__ would print. sys.argv[1:] are lerobot-train's flags.
_OTHER_CONSOLE_FORMAT = (
    "import sys\n"
    "from lerobot.utils.logging_utils import MetricsTracker\n"
    "MetricsTracker.__str__ = lambda self: f'iteration {self.steps} | objective {self.metrics[\"loss\"].avg!r}'\n"
    "from lerobot.scripts.lerobot_train import main\n"
    "sys.argv[0] = 'lerobot-train'\n"
    "main()\n"
)


def test_training_curves_come_from_structured_metrics_whatever_the_console_prints(synthetic_dataset, tmp_path):
    from conftest import PI_TINY_FLAGS

    from lerobot_vla_ext.tools.main_job.metrics import PROJECT, TRACKIO_FLAGS, read_training_metrics, trackio_env

    output_dir = tmp_path / "train"
    flags = ["--policy.type=gf_vla", *PI_TINY_FLAGS, "--dataset.repo_id=local/synthetic",
             f"--dataset.root={synthetic_dataset.root}", "--steps=3", "--batch_size=2", "--num_workers=0",
             "--save_freq=3", "--log_freq=1", *TRACKIO_FLAGS, f"--output_dir={output_dir}"]  # fmt: skip
    env = {**os.environ, "HF_HUB_OFFLINE": "1", **trackio_env(tmp_path)}  # the store: tmp_path / "trackio"
    done = subprocess.run([sys.executable, "-c", _OTHER_CONSOLE_FORMAT, *flags], env=env, capture_output=True,
                          text=True, timeout=300, cwd=tmp_path)  # fmt: skip
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    console = done.stdout + done.stderr
    assert " step:" not in console
    printed = [float(v) for v in re.findall(r"iteration \d+ \| objective ([\d.e+-]+)", console)]

    curve = read_training_metrics(tmp_path / "trackio")
    assert [r["step"] for r in curve] == [1, 2, 3]
    assert [r["loss"] for r in curve] == pytest.approx(printed, rel=1e-6) and len(printed) == 3
    assert {"grad_norm", "lr", "gateflow/gate_mean", "gateflow/wasserstein"} <= set(curve[0])  # the policy's too

    # A store cut short (a copy or a disk that ended mid-file): whatever byte the file ends at, what is read is
    # a prefix of the curve and nothing raises; the whole file gives the whole curve.
    source = tmp_path / "trackio" / f"{PROJECT}.db"
    cut = tmp_path / "cut" / source.name
    cut.parent.mkdir(parents=True)
    for end in [*range(0, source.stat().st_size, 509), source.stat().st_size]:
        cut.write_bytes(source.read_bytes()[:end])
        kept = read_training_metrics(cut.parent)
        assert kept == curve[: len(kept)]
    assert kept == curve


def test_training_seeds_are_trials_of_one_arm_pooled_in_the_report(tmp_path):
    from lerobot_vla_ext.tools.main_job.job import MainJob

    args = parse_args(["--runs=pi05,gf_vla_layer0", "--train-seeds=0,3", "--train-flags=--policy.optimizer_lr=1e-4",
                       f"--output-dir={tmp_path}"])  # fmt: skip
    job = MainJob(args)
    assert [t.name for t in job.trials] == ["pi05", "pi05-seed3", "gf_vla_layer0", "gf_vla_layer0-seed3"]
    assert job.run_dir(job.trials[1]) == tmp_path.resolve() / "train" / "pi05-seed3"
    with pytest.raises(SystemExit):
        parse_args(["--train-seeds=0,0"])
    with pytest.raises(SystemExit):
        parse_args(["--train-flags=policy.lr=1"])

    def run(name, arm, seed):
        return dict(name=name, arm=arm, seed=seed, label=RUNS[arm].label, dataset="metaworld", config="c", flags=[],
                    steps=4, train_wall_s=1.0)  # fmt: skip

    summary = {
        "title": "t", "mode": "full", "wall_s": 60.0, "machine": "m", "command": "c", "settings": {},
        "datasets": {"metaworld": {"title": "MetaWorld", "description": "d"}},
        "runs": [run("pi05", "pi05", 0), run("pi05-seed3", "pi05", 3)],
        "conditions": [{"name": "clean", "label": "no perturbation", "flags": []}],
        "results": {"pi05": {"clean": {"successes": 9, "episodes": 10}},
                    "pi05-seed3": {"clean": {"successes": 1, "episodes": 10}}},
        "curves": {"pi05": [{"step": 1.0, "loss": 2.0}], "pi05-seed3": [{"step": 1.0, "loss": 3.0}]},
    }  # fmt: skip
    report = write_report(tmp_path, summary).read_text()
    assert "| PI05 (base) | 50 % [30, 70] (10/20) |" in report  # the two seeds' episodes pooled
    assert "| PI05 (base), seed 0 | 90 % [60, 98] (9/10) |" in report
    assert "| PI05 (base), seed 3 | 10 % [2, 40] (1/10) |" in report


def test_a_committed_summary_continues_in_a_new_folder_with_more_seeds(tmp_path, monkeypatch):
    """--import-summary: the seed-0 trials of a finished job are taken from its summary.json (as committed under
    docs/results/), only seed 1 is trained and evaluated, and the report pools both; other settings are refused."""
    from lerobot_vla_ext.tools.main_job import job as main_job
    from lerobot_vla_ext.tools.main_job import runner

    done = []

    def fake_eval_batch(command, log_path, progress="", env=None):
        trial = log_path.parent.parent.name
        for entry in json.loads(Path(command[-1]).read_text()):
            Path(entry["output_dir"]).mkdir(parents=True)
            (Path(entry["output_dir"]) / "args.json").write_text(json.dumps(entry["args"]))
            result = {"per_task": [{"metrics": {"successes": [trial.startswith("gf_vla"), trial.endswith("seed1")]}}]}
            (Path(entry["output_dir"]) / "result.json").write_text(json.dumps(result))

    def fake_train(job, trial):
        done.append(trial.name)
        return tmp_path / trial.name / "pretrained_model"

    monkeypatch.setattr(runner, "run_logged", fake_eval_batch)
    monkeypatch.setattr(main_job.MainJob, "make_dataset", lambda job, dataset: {})
    monkeypatch.setattr(main_job.MainJob, "train", fake_train)
    common = ["--runs=pi05,gf_vla", "--conditions=clean,sine", "--steps=40"]
    main_job.MainJob(parse_args([*common, f"--output-dir={tmp_path / 'first'}"]))()
    committed = tmp_path / "docs" / "summary.json"
    committed.parent.mkdir()
    committed.write_text((tmp_path / "first" / "summary.json").read_text())
    first = json.loads(committed.read_text())

    done.clear()
    later = [*common, "--train-seeds=0,1", f"--import-summary={committed}", f"--output-dir={tmp_path / 'later'}"]
    main_job.MainJob(parse_args(later))()
    assert sorted(done) == ["gf_vla-seed1", "pi05-seed1"]  # seed 0 was not trained again
    summary = json.loads((tmp_path / "later" / "summary.json").read_text())
    assert summary["results"]["gf_vla"] == first["results"]["gf_vla"]
    assert summary["results"]["pi05-seed1"]["clean"]["outcomes"] == [False, True]
    assert [run["name"] for run in summary["runs"]] == ["pi05", "pi05-seed1", "gf_vla", "gf_vla-seed1"]
    assert summary["imported"][0]["trials"] == ["pi05", "gf_vla"]
    report = (tmp_path / "later" / "report.md").read_text()
    assert f"Imported from `{committed}`" in report and "seed" in report

    with pytest.raises(ValueError, match=r"other settings: steps 40 \(here 50\)"):
        main_job.MainJob(parse_args(["--runs=pi05", "--steps=50", f"--import-summary={committed}",
                                     f"--output-dir={tmp_path / 'other'}"]))  # fmt: skip
    with pytest.raises(ValueError, match="trial pi05 was trained with other flags"):
        main_job.MainJob(parse_args([*common, "--train-flags=--policy.chunk_size=5", f"--import-summary={committed}",
                                     f"--output-dir={tmp_path / 'flags'}"]))  # fmt: skip
    edited = json.loads(committed.read_text())  # a preset whose content changed since the trial was trained
    edited["runs"][0]["config_sha256"] = "0" * 64
    (tmp_path / "docs" / "edited.json").write_text(json.dumps(edited))
    with pytest.raises(ValueError, match="trial pi05 was trained with other config_sha256"):
        main_job.MainJob(parse_args([*common, f"--import-summary={tmp_path / 'docs' / 'edited.json'}",
                                     f"--output-dir={tmp_path / 'content'}"]))  # fmt: skip


def test_a_report_names_the_trials_trained_exactly_as_in_a_committed_table(tmp_path, monkeypatch):
    """Same config, flags, steps, data and seed as a committed table's trial: the same model, said in the report
    and recorded in the summary, whatever the evaluation; another seed is not a twin."""
    from lerobot_vla_ext.tools.main_job import job as main_job
    from lerobot_vla_ext.tools.main_job import runner

    def fake_eval_batch(command, log_path, progress="", env=None):
        for entry in json.loads(Path(command[-1]).read_text()):
            Path(entry["output_dir"]).mkdir(parents=True)
            (Path(entry["output_dir"]) / "args.json").write_text(json.dumps(entry["args"]))
            (Path(entry["output_dir"]) / "result.json").write_text(json.dumps({"per_task": [{"metrics": {
                "successes": [True] * entry["args"]["eval.n_episodes"] if "eval.n_episodes" in entry["args"]
                else [True]}}]}))  # fmt: skip

    monkeypatch.setattr(runner, "run_logged", fake_eval_batch)
    monkeypatch.setattr(main_job.MainJob, "make_dataset", lambda job, dataset: {})
    monkeypatch.setattr(main_job.MainJob, "train", lambda job, trial: tmp_path / trial.name / "pretrained_model")
    monkeypatch.setattr(main_job.trials, "COMMITTED_RESULTS", tmp_path / "results")
    common = ["--runs=pi05,gf_vla", "--conditions=clean", "--steps=40"]
    main_job.MainJob(parse_args([*common, f"--output-dir={tmp_path / 'results' / 'table'}"]))()
    assert json.loads((tmp_path / "results" / "table" / "summary.json").read_text())["twins"] == []
    main_job.MainJob(parse_args([*common, "--eval-episodes=3", "--train-seeds=0,1",
                                 f"--output-dir={tmp_path / 'again'}"]))()  # fmt: skip
    twins = json.loads((tmp_path / "again" / "summary.json").read_text())["twins"]
    source = str((tmp_path / "results" / "table" / "summary.json").relative_to(tmp_path.parent))  # from the root
    assert twins == [{"trial": "pi05", "source": source, "other": "pi05"},
                     {"trial": "gf_vla", "source": source, "other": "gf_vla"}]  # fmt: skip
    report = (tmp_path / "again" / "report.md").read_text()
    assert "Trained exactly as in another table" in report and f"pi05 = `{source}` pi05" in report


def test_an_imported_summary_that_was_edited_or_is_not_one_is_refused_in_one_line(tmp_path):
    """The job records a digest of each trial's results; --import-summary checks it, and names the file and
    what is wrong for invalid JSON or a file that is no summary."""
    from lerobot_vla_ext.tools.main_job.report import outcomes_digest

    results = {"pi05": {"clean": {"successes": 1, "episodes": 2, "outcomes": [True, False]}}}
    summary = {"settings": {}, "runs": [], "results": results, "digests": {"pi05": outcomes_digest(results["pi05"])}}
    path = tmp_path / "summary.json"
    cases = [
        (dict(summary, results={"pi05": {"clean": {"successes": 2, "episodes": 2, "outcomes": [True, True]}}}),
         "the results of trial pi05 were edited since it was written"),
        ({key: value for key, value in summary.items() if key != "settings"}, "not a summary.json of lerobot-vla-main "
         "(no settings)"),
        ('{"settings": {},\n  "runs": [],, }', "not valid JSON (line 2, column 14"),
    ]  # fmt: skip
    for content, message in cases:
        path.write_text(content if isinstance(content, str) else json.dumps(content))
        command = [str(BIN / "lerobot-vla-main"), "--quick", "--runs=pi05", f"--import-summary={path}",
                   f"--output-dir={tmp_path / 'out'}"]  # fmt: skip
        done = subprocess.run(command, capture_output=True, text=True, timeout=300)
        assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr[-3000:]
        assert f"lerobot-vla-main: error: --import-summary {path}: {message}" in done.stderr, done.stderr


def test_pi0fast_runs_train_with_a_fast_tokenizer_the_job_fits_once(tmp_path, monkeypatch):
    from lerobot_vla_ext.tools.main_job import job as main_job
    from lerobot_vla_ext.tools.main_job import runner

    fits, trained = [], {}

    def fake_fit(command, log_path, progress="", env=None):  # what lerobot-vla-fast-tokenizer leaves
        out = Path(next(arg for arg in command if arg.startswith("--output_dir=")).split("=", 1)[1])
        out.mkdir(parents=True)
        (out / "fit_report.json").write_text("{}")
        fits.append(command)

    def fake_train(run_dir, spec, flags, name, env=None):
        trained[name] = flags
        return run_dir / "model"

    monkeypatch.setattr(runner, "run_logged", fake_fit)
    monkeypatch.setattr(runner, "train", fake_train)
    job = main_job.MainJob(
        parse_args(["--runs=pi0fast,swol_pi0fast,pi05", "--train-seeds=0,1", f"--output-dir={tmp_path}"])
    )
    for trial in job.trials:
        job.train(trial)
    folder = tmp_path.resolve() / "fast_tokenizers" / "metaworld_chunk10"
    assert len(fits) == 1 and "--chunk_size=10" in fits[0] and (folder / "fit_report.json").is_file()
    for name in ("pi0fast", "pi0fast-seed1", "swol_pi0fast", "swol_pi0fast-seed1"):
        assert f"--policy.action_tokenizer_name={folder}" in trained[name]
    assert not any(flag.startswith("--policy.action_tokenizer_name") for flag in trained["pi05"])


def test_paired_comparison_pairs_episodes_by_training_seed_and_tests_the_discordant_ones():
    from lerobot_vla_ext.tools.main_job.report import arms, paired_comparison

    base_s0, base_s1 = [True] * 5 + [False] * 5, [False] * 10
    arm_s0, arm_s1 = [True] * 10, [True] * 4 + [False] * 6  # 5 + 4 solved only by the arm, 0 only by the base
    runs = [
        dict(name=n, arm=a, seed=k, label=a, dataset="metaworld")
        for n, a, k in [
            ("pi05", "pi05", 0),
            ("pi05-seed1", "pi05", 1),
            ("gf_vla", "gf_vla", 0),
            ("gf_vla-seed1", "gf_vla", 1),
        ]
    ]
    results = {
        name: {"clean": {"outcomes": o, "successes": sum(o), "episodes": 10}}
        for name, o in [("pi05", base_s0), ("pi05-seed1", base_s1), ("gf_vla", arm_s0), ("gf_vla-seed1", arm_s1)]
    }
    summary = {"runs": runs, "results": results}  # fmt: skip
    base, arm = arms(summary)
    result = paired_comparison(summary, arm, base, "clean")
    assert (result["better"], result["worse"], result["pairs"]) == (9, 0, 20)
    assert result["p"] == pytest.approx(binomtest(0, 9, 0.5).pvalue) and result["p"] < 0.01
    assert paired_comparison(summary, arm, base, "sine") is None  # not evaluated there


@pytest.mark.parametrize("recorded", [True, False], ids=["base-recorded", "summary-without-base"])
def test_each_arm_is_compared_with_its_own_base_not_the_first_run(tmp_path, recorded):
    """A SWOL table trains two bases: SWOL on PI05 is paired with PI05, not with PI0 (the first run). Summaries
    written before the runs recorded their base fall back to RUNS."""
    from lerobot_vla_ext.tools.main_job.job import MainJob

    job = MainJob(parse_args(["--runs=pi0,swol_pi0,pi05,swol_pi05", f"--output-dir={tmp_path}"]))
    runs = [job.run_entry(trial) | {"train_wall_s": 1.0} for trial in job.trials]
    assert [run["base"] for run in runs] == [None, "pi0", None, "pi05"]
    if not recorded:
        runs = [{k: v for k, v in run.items() if k != "base"} for run in runs]
    outcomes = {"pi0": [False] * 10, "swol_pi0": [True] * 2 + [False] * 8, "pi05": [True] * 10,
                "swol_pi05": [True] * 7 + [False] * 3}  # fmt: skip
    summary = {
        "title": "t", "mode": "full", "wall_s": 60.0, "machine": "m", "command": "c", "settings": {},
        "datasets": {"metaworld": {"title": "MetaWorld", "description": "d"}}, "runs": runs,
        "conditions": [{"name": "clean", "label": "no perturbation", "flags": []}],
        "results": {n: {"clean": {"outcomes": o, "successes": sum(o), "episodes": 10}} for n, o in outcomes.items()},
        "curves": {},
    }  # fmt: skip
    report = write_report(tmp_path, summary).read_text()
    assert "| SWOL on PI0 | PI0 (base) | +20 pp [-14, +20] (2+ / 0-, p = 0.50, q = 0.50) |" in report
    assert "| SWOL on PI05 | PI05 (base) | -30 pp [-30, +12] (0+ / 3-, p = 0.25, q = 0.50) |" in report
    assert "| PI05 (base) | PI0 (base) |" not in report  # a base is not compared with the other base


def test_the_fast_tokenizer_is_fitted_at_the_chunk_size_the_run_trains_with(tmp_path, monkeypatch):
    from lerobot_vla_ext.tools.main_job import job as main_job
    from lerobot_vla_ext.tools.main_job import runner

    fits = []

    def fake_fit(command, log_path, progress="", env=None):
        Path(command[-1].split("=", 1)[1]).mkdir(parents=True)
        (Path(command[-1].split("=", 1)[1]) / "fit_report.json").write_text("{}")
        fits.append(command)

    monkeypatch.setattr(runner, "run_logged", fake_fit)
    flags = "--train-flags=--policy.chunk_size=5 --policy.n_action_steps=5"
    job = main_job.MainJob(parse_args(["--runs=pi0fast", flags, f"--output-dir={tmp_path}"]))
    assert job.fast_tokenizer(RUNS["pi0fast"]).name == "metaworld_chunk5" and "--chunk_size=5" in fits[0]


def test_a_tiny_p_value_is_not_printed_as_zero():
    from lerobot_vla_ext.tools.main_job.report import _paired_cell

    assert _paired_cell({"better": 12, "worse": 0, "pairs": 20, "p": 2 * 0.5**12}) == "+60 pp (12+ / 0-, p < 0.01)"
    assert _paired_cell({"better": 10, "worse": 2, "pairs": 20, "p": 0.0386}) == "+40 pp (10+ / 2-, p = 0.04)"


def test_paired_tables_state_their_tests_chance_rejections_q_values_and_excluded_effects(tmp_path):
    from lerobot_vla_ext.tools.main_job.report import bh_qvalues, chance_rejections, paired_interval

    # exact McNemar: 5 discordant pairs can never reach p < 0.05 (at best 2 / 2^5), 6 can, at 0 or 6 (2 / 2^6)
    assert chance_rejections([5]) == 0 and chance_rejections([5, 6]) == pytest.approx(2 / 64)
    # BH by hand: sorted 0.01, 0.03, 0.04 -> 0.01 * 3, min(0.03 * 3 / 2, 0.04), 0.04
    assert bh_qvalues([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.04, 0.04])
    # the interval of 10 gained / 2 lost in 20 pairs: the exact binomial bounds of the share won (0.6 of the
    # pairs are discordant), each leaving 2.5 % in its tail
    from scipy.stats import binom, binomtest

    low, high = paired_interval(10, 2, 20)
    share_low, share_high = (low / 0.6 + 1) / 2, (high / 0.6 + 1) / 2
    assert binom.sf(9, 12, share_low) == pytest.approx(0.025, rel=1e-4)  # P(>= 10 won) at the lower bound
    assert binom.cdf(10, 12, share_high) == pytest.approx(0.025, rel=1e-4)  # P(<= 10 won) at the upper bound
    for gained in range(13):  # it holds 0 exactly where the exact McNemar test is not significant
        low, high = paired_interval(gained, 12 - gained, 20)
        assert (low <= 0 <= high) == (binomtest(min(gained, 12 - gained), 12, 0.5).pvalue >= 0.05)

    runs = [dict(name=n, arm=n, label=RUNS[n].label, dataset="metaworld", config=RUNS[n].config, flags=[], steps=4,
                 base=RUNS[n].base, seed=0, lerobot="0.7.1") for n in ("pi05", "gf_vla")]  # fmt: skip
    outcomes = {"pi05": [True] * 4 + [False] * 16, "gf_vla": [True] * 10 + [False] * 10}  # 6 gained, 0 lost
    summary = {
        "title": "t", "mode": "quick", "wall_s": 1.0, "machine": "m", "command": "c", "settings": {},
        "datasets": {"metaworld": {"title": "MetaWorld", "description": "d"}}, "runs": runs,
        "conditions": [{"name": "clean", "label": "clean", "flags": []}],
        "results": {n: {"clean": {"successes": sum(o), "episodes": 20, "outcomes": o}} for n, o in outcomes.items()},
        "curves": {},
    }  # fmt: skip
    report = write_report(tmp_path, summary).read_text()
    assert "This table holds 1 paired tests; with their discordant counts, 0.0 of them would fall below" in report
    low, high = paired_interval(6, 0, 20)
    assert (
        f"| GF-VLA | PI05 (base) | +30 pp [{100 * low:+.0f}, {100 * high:+.0f}] (6+ / 0-, p = 0.03, q = 0.03) |"
        in report
    )
    assert "| 0.7.1 |" in report  # the release each trial ran on


def test_the_estimate_counts_only_what_is_left(tmp_path):
    from lerobot_vla_ext.tools.main_job import runner
    from lerobot_vla_ext.tools.main_job.eval_batch import RESULT
    from lerobot_vla_ext.tools.main_job.job import MainJob

    job = MainJob(parse_args(["--runs=pi05,gf_vla", "--conditions=clean,sine", f"--output-dir={tmp_path}"]))
    fresh = job.expected_seconds()
    job.dataset_root("metaworld").mkdir(parents=True)
    no_data = job.expected_seconds()
    assert 0 < no_data < fresh

    def checkpoint(trial, step):  # a complete checkpoint folder, as runner.checkpoint_step reads it
        folder = job.run_dir(trial) / "output" / "checkpoints" / f"{step:06d}"
        for name in runner.CHECKPOINT_FILES:
            (folder / name).parent.mkdir(parents=True, exist_ok=True)
            (folder / name).write_text(json.dumps({"step": step}) if name.endswith(".json") else "weights")

    checkpoint(job.trials[0], 1000)  # half of the 2,000 steps
    half_trained = job.expected_seconds()
    assert 0 < half_trained < no_data

    for trial in job.trials:
        checkpoint(trial, 2000)
        for condition in ("clean", "sine"):
            (job.run_dir(trial) / "eval" / condition).mkdir(parents=True)
            (job.run_dir(trial) / "eval" / condition / RESULT).write_text("{}")
    assert job.expected_seconds() == 0


def test_larger_cameras_than_the_presets_resolution_are_pointed_out(tmp_path):
    from lerobot_vla_ext.tools.main_job.job import MainJob

    def notes(*flags):
        runs = "--runs=pi05,libero_pi05,cue_mvp_k8"
        return MainJob(parse_args([runs, "--conditions=clean", *flags, f"--output-dir={tmp_path}"])).resolution_notes()

    assert notes() == []  # 64 px cameras, 64 px presets; the memory-cue cameras are fixed
    wide = notes("--image-size=128")
    assert [note.split()[1] for note in wide] == ["pi05", "libero_pi05"]
    assert 'add --train-flags="--policy.image_resolution=[128,128]"' in wide[0]
    assert notes("--image-size=128", "--train-flags=--policy.image_resolution=[128,128]") == []


def test_every_conditions_env_flags_parse_as_the_env_config():
    from dataclasses import make_dataclass

    import draccus
    from lerobot.envs.configs import EnvConfig

    import lerobot_vla_ext.envs  # noqa: F401  (registers the env types)

    EnvOnly = make_dataclass("EnvOnly", [("env", EnvConfig)])

    for condition in CONDITIONS.values():
        env_flags = [flag for flag in condition.flags if flag.startswith("--env.")]
        draccus.parse(EnvOnly, args=["--env.type=vla_ext_metaworld", *env_flags])
    half = draccus.parse(EnvOnly, args=["--env.type=vla_ext_metaworld", *CONDITIONS["cosine_sine_half"].flags]).env
    assert (half.perturbation.kind, half.perturbation.std, half.perturbation.mean) == ("cosine_sine", 0.25, 0.01)
