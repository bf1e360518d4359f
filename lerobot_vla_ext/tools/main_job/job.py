"""The main job's stages for one output directory (docs/main_job.md):

    datasets   each suite's maker (MetaWorld and LIBERO-Object scripted experts, MVP's memory-cue task)
    train      lerobot-train of every run with the same data, steps and seed (CPU presets in configs/)
    eval       lerobot-eval of every checkpoint under every condition (one process per checkpoint)
    report     report.md, success.png, training.png, summary.json

Every stage writes under the output directory and is skipped when finished, so an interrupted job continues
from the last finished stage.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from lerobot_vla_ext.checks import ConfigError
from lerobot_vla_ext.io import write_json_atomic
from lerobot_vla_ext.maker_record import read_maker_record
from lerobot_vla_ext.tools.main_job import runner, trials
from lerobot_vla_ext.tools.main_job.eval_batch import ARGS, RESULT
from lerobot_vla_ext.tools.main_job.metrics import TRACKIO_FLAGS, read_training_metrics, store_dir
from lerobot_vla_ext.tools.main_job.report import (
    lerobot_release,
    machine_description,
    outcomes_digest,
    write_report,
)
from lerobot_vla_ext.tools.main_job.runs import (
    CONDITIONS,
    MODES,
    NOTES,
    PROCESS_START_S,
    RUNS,
    Condition,
    Run,
    Trial,
)
from lerobot_vla_ext.tools.main_job.suites import SUITES
from lerobot_vla_ext.tools.train_configs import config_dir

CONFIGS = config_dir()  # the packaged configs (lerobot_vla_ext/configs/), from a checkout or a wheel
class MainJob:
    def __init__(self, args: argparse.Namespace):
        self.args = args
        self.out = args.output_dir.resolve()
        self.runs = [RUNS[name] for name in args.runs]
        seeds = args.train_seeds
        self.trials = [
            Trial(run, seed, run.name if seed == args.seed else f"{run.name}-seed{seed}")
            for run in self.runs
            for seed in seeds
        ]
        self.conditions = [CONDITIONS[name] for name in args.conditions]
        self.check_train_flags()
        env_conditions = [c.name for c in self.conditions if any(flag.startswith("--env.") for flag in c.flags)]
        libero = [run.name for run in self.runs if run.dataset == "libero_object"]
        if libero and env_conditions and len(args.libero_tasks.split(",")) != 1:
            raise ConfigError(
                f"`--libero-tasks`={args.libero_tasks!r} with `--conditions` {env_conditions}: a perturbed LIBERO env "
                "runs one task per lerobot-eval on LeRobot 0.7 (lerobot_vla_ext/envs/libero.py), and the job "
                f"evaluates the tasks in one: run {libero} with one --libero-tasks, or with --conditions=clean."
            )
        self.datasets = list(dict.fromkeys(run.dataset for run in self.runs))
        self.started = time.monotonic()
        self.fitting = threading.Lock()
        self.imported = self.load_imports()
        self.stage, self.total = 0, len(self.datasets) + 2 * (len(self.trials) - len(self.imported)) + 1

    def announce(self, what: str) -> None:
        self.stage += 1
        elapsed = time.monotonic() - self.started
        print(f"[{self.stage}/{self.total}] {what}  (elapsed {elapsed / 60:.1f} min)", flush=True)

    def expected_seconds(self) -> float:
        """A rough wall time of what is left, from the suites' and runs' rates (measured on a 2-core CPU): made
        datasets, checkpointed steps, finished evaluations and imported trials cost nothing."""
        a = self.args
        data = sum(SUITES[d].data_seconds(a) for d in self.datasets if not self.dataset_root(d).exists())
        training = evaluation = 0.0
        for trial in self.trials:
            if trial.name in self.imported:
                continue
            run, suite, steps = trial.run, SUITES[trial.run.dataset], self.steps(trial.run)
            left = steps - min(steps, runner.steps_done(self.run_dir(trial) / "output" / "checkpoints"))
            if left:
                training += PROCESS_START_S + left * (suite.train_step_s or run.train_step_s)
            pending = [c for c in self.conditions if not (self.run_dir(trial) / "eval" / c.name / RESULT).exists()]
            episodes = self.eval_episodes(run) * suite.num_tasks(a)
            per_condition = 3 + episodes * (suite.episode_length(a) * suite.eval_step_s + suite.eval_reset_s)
            if pending:
                evaluation += PROCESS_START_S + len(pending) * per_condition
        return data + training / self.jobs(a.train_jobs) + evaluation / self.jobs(a.eval_jobs)

    def settings(self) -> dict:
        """What every trial of this job shares (the summary's "settings", without the experts' record)."""
        a = self.args
        return {key: getattr(a, key) for key in MODES["full"]} | {
            "image_size": a.image_size,
            "instructions_per_task": a.instructions_per_task,
            "seed": a.seed,
            "train_seeds": sorted({t.seed for t in self.trials}),
        }

    def run_entry(self, trial: Trial) -> dict:
        """The summary's record of a trial's spec (train_wall_s added by `summary`)."""
        run = trial.run
        return {"name": trial.name, "arm": run.name, "seed": trial.seed, "label": run.label, "dataset": run.dataset,
                "config": f"configs/{run.config}", "config_sha256": trials.config_sha256(run.config),
                "flags": [*run.flags, *self.train_flags(run)], "steps": self.steps(run), "base": run.base}  # fmt: skip

    def load_imports(self) -> dict[str, dict]:
        """The trials of this job finished in earlier jobs (--import-summary), `trials.imported_trials`."""
        conditions, by_name = [c.name for c in self.conditions], {trial.name: trial for trial in self.trials}
        return trials.imported_trials(self.args.import_summary, self.settings(), conditions, by_name, self.run_entry)

    def jobs(self, wanted: int) -> int:
        """Processes at once for --train-jobs / --eval-jobs: at most one per trial."""
        return max(1, min(wanted, len(self.trials)))

    # --- stages --------------------------------------------------------------------------------------------
    def dataset_root(self, dataset: str) -> Path:
        return self.out / "datasets" / dataset

    def make_dataset(self, dataset: str) -> dict:
        suite, root = SUITES[dataset], self.dataset_root(dataset)
        self.announce(f"dataset {dataset} -> {root}")
        wanted = suite.maker_options(self.args)
        if root.exists():
            made_with = {**suite.maker_defaults(), **read_maker_record(root)["options"]}
            if any(made_with.get(key) != value for key, value in wanted.items()):
                raise ValueError(
                    f"{root} was made with {made_with}, not {wanted}. Use another --output-dir or delete {root}."
                )
            print(f"    reusing {root}", flush=True)
        else:
            started = time.monotonic()
            suite.make(root, self.args)
            print(f"    made in {time.monotonic() - started:.0f} s", flush=True)
        record = read_maker_record(root)
        for task, stats in record.get("tasks", {}).items():
            print(f"    {task}: expert success {stats['successes']}/{stats['attempts']}", flush=True)
        suite.check_record(record, self.args)
        return record

    def run_dir(self, trial: Trial) -> Path:
        return self.out / "train" / trial.name

    def steps(self, run: Run) -> int:
        return SUITES[run.dataset].steps(self.args)

    def eval_episodes(self, run: Run) -> int:
        """lerobot-eval's --eval.n_episodes: episodes per task and condition."""
        return SUITES[run.dataset].eval_episodes(self.args)

    def train(self, trial: Trial) -> Path:
        """lerobot-train of `trial` (resumed when it has a checkpoint); the model its last checkpoint is
        evaluated with (runner.evaluated_model).
        With --train-jobs > 1 each lerobot-train computes on one thread (runner.ONE_THREAD)."""
        a, run, steps = self.args, trial.run, self.steps(trial.run)
        self.announce(f"train {trial.name} ({run.label}, seed {trial.seed}), {steps} steps")
        flags = [*run.flags, *self.train_flags(run)]
        if run.fast_tokenizer:  # pi0-FAST types: a FAST tokenizer fitted on this dataset at the run's chunk size
            flags.append(f"--policy.action_tokenizer_name={self.fast_tokenizer(run)}")
        spec = {"config": run.config, "flags": flags, "dataset": str(self.dataset_root(run.dataset)),
                "steps": steps, "seed": trial.seed, "save_freq": a.save_freq}  # fmt: skip
        flags = [
            f"--config_path={CONFIGS / run.config}",
            *spec["flags"],
            f"--dataset.repo_id=local/{run.dataset}",
            f"--dataset.root={self.dataset_root(run.dataset)}",
            f"--steps={steps}",
            f"--save_freq={min(steps, a.save_freq or max(1, steps // 4))}",
            f"--seed={trial.seed}",
            *TRACKIO_FLAGS,  # the report's curves come from these structured metrics (metrics.py)
        ]
        env = self.one_thread() if self.jobs(a.train_jobs) > 1 else {}
        return runner.train(self.run_dir(trial), spec, flags, trial.name, env=env)

    def fast_tokenizer(self, run: Run) -> Path:
        """The FAST tokenizer of `run`'s dataset at its config's chunk size (lerobot-vla-fast-tokenizer with the
        paper's settings), fitted once under fast_tokenizers/ and reused (the folder appears only when complete)."""
        chunk = int(self.policy_field(run, "chunk_size"))
        folder = self.out / "fast_tokenizers" / f"{run.dataset}_chunk{chunk}"
        with self.fitting:  # trials of pi0-FAST runs train at once: one of them fits it
            if not folder.is_dir():  # the fitter writes it through a staging folder
                command = [runner.console_script("lerobot-vla-fast-tokenizer"),
                           f"--dataset.root={self.dataset_root(run.dataset)}", f"--chunk_size={chunk}",
                           f"--output_dir={folder}"]  # fmt: skip
                runner.run_logged(command, self.out / "fast_tokenizers" / f"{folder.name}.log")
        return folder

    def train_flags(self, run: Run) -> list[str]:
        """The --train-flags `run` takes: all but `--policy.<field>` flags its policy type has no field for (an
        MVP-only flag is not given to a pi0.5 run of the same job; `check_train_flags` refuses one no run takes)."""
        return [flag for flag in self.args.train_flags if run.takes(flag)]

    def check_train_flags(self) -> None:
        """Refuse a --train-flags flag that no run's policy takes; name each run a flag skips."""
        for flag in self.args.train_flags:
            skipped = [run.name for run in self.runs if not run.takes(flag)]
            if len(skipped) == len(self.runs):
                raise ConfigError(f"`--train-flags` {flag!r}: no run of this job has that policy field "
                                  f"(runs: {', '.join(skipped)}).")  # fmt: skip
            if skipped:
                print(f"Note: --train-flags {flag} is not a field of {', '.join(skipped)}'s policy: not passed "
                      "to them.", flush=True)  # fmt: skip

    def policy_field(self, run: Run, field: str):
        """`policy.<field>` as `run` trains it: its config's value (None if the config has none), overridden
        by the run's flags and then --train-flags, as in lerobot-train (a later flag wins)."""
        value = run.policy_config().get(field)
        for flag in (*run.flags, *self.train_flags(run)):
            if flag.startswith(f"--policy.{field}="):
                text = flag.split("=", 1)[1]
                try:
                    value = json.loads(text)
                except json.JSONDecodeError:
                    value = text
        return value

    def resolution_notes(self) -> list[str]:
        """A note for each run whose model sees its cameras at another size than --image-size: the pi presets
        resize every image to their `policy.image_resolution` (64 x 64), so larger cameras alone change only
        the data and the simulator, not what the model is given."""
        notes = []
        for run in self.runs:
            size, resolution = SUITES[run.dataset].image_size(self.args), self.policy_field(run, "image_resolution")
            if size is not None and resolution is not None and list(resolution) != [size, size]:
                notes.append(
                    f"Note: {run.name} resizes the {size} px cameras to its policy.image_resolution "
                    f'{list(resolution)}; add --train-flags="--policy.image_resolution=[{size},{size}]" to train it '
                    f"at {size} px."
                )
        return notes

    @staticmethod
    def one_thread() -> dict[str, str]:
        """runner.ONE_THREAD without the variables the caller's environment sets."""
        return {k: v for k, v in runner.ONE_THREAD.items() if k not in os.environ}

    def eval_args(self, run: Run, checkpoint: Path, condition: Condition) -> list[str]:
        episodes = self.eval_episodes(run)
        return [
            f"--policy.path={checkpoint}",
            "--policy.device=cpu",
            *SUITES[run.dataset].env_flags(self.args),
            *condition.flags,
            f"--eval.n_episodes={episodes}",
            f"--eval.batch_size={min(episodes, 5)}",
            "--eval.use_async_envs=false",  # subprocess envs cost ~8 s to start; a few small envs step faster inline
            f"--seed={self.args.seed + 1000}",  # eval scenes differ from the training episodes' seeds
        ]

    def evaluate(self, trial: Trial, checkpoint: Path) -> dict[str, dict]:
        """Every condition's lerobot-eval of `trial` (one process, `eval_batch`); results. Every trial of every
        run is evaluated with the same env seeds."""
        self.announce(f"eval {trial.name}: {', '.join(c.name for c in self.conditions)}")
        eval_dir = self.run_dir(trial) / "eval"
        entries = [
            {"args": self.eval_args(trial.run, checkpoint, c), "output_dir": str(eval_dir / c.name),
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
            command = [sys.executable, "-m", "lerobot_vla_ext.tools.main_job.eval_batch", str(spec)]
            env = self.one_thread() if self.jobs(self.args.eval_jobs) > 1 else {}
            runner.run_logged(command, eval_dir / "eval_batch.log", env=env)
        results = {}
        for condition in self.conditions:
            info = json.loads((eval_dir / condition.name / RESULT).read_text())
            successes = [bool(s) for task in info["per_task"] for s in task["metrics"]["successes"]]
            results[condition.name] = {"successes": sum(successes), "episodes": len(successes), "outcomes": successes}
            print(f"    {trial.name}, {condition.label}: {100 * sum(successes) / len(successes):.0f} % "
                  f"({sum(successes)}/{len(successes)})", flush=True)  # fmt: skip
        return results

    def summary(self, results: dict, makers: dict, invocation_s: float) -> dict:
        a = self.args
        runs, curves = [], {}
        for trial in self.trials:
            if trial.name in self.imported:
                runs.append(self.imported[trial.name]["run"])
                curves[trial.name] = self.imported[trial.name]["curves"]
                continue
            record = self.run_dir(trial) / "train_stage.json"
            wall = json.loads(record.read_text())["wall_s"] if record.exists() else None
            runs.append(self.run_entry(trial) | {"train_wall_s": wall, "lerobot": lerobot_release()})
            curves[trial.name] = read_training_metrics(store_dir(self.run_dir(trial)))
        sources = dict.fromkeys(entry["source"] for entry in self.imported.values())
        imported = [{"source": source, "trials": [n for n, e in self.imported.items() if e["source"] == source],
                     "invocations": next(e["invocations"] for e in self.imported.values() if e["source"] == source)}
                    for source in sources]  # fmt: skip
        settings = self.settings()
        expert = {d: record.get("tasks", {"all": {"episodes": len(record.get("episodes", []))}})
                  for d, record in makers.items()}  # fmt: skip
        return {
            "title": "Main job: GF-VLA, SWOL and MVP against their bases",
            "mode": a.mode,
            "command": shlex.join(["lerobot-vla-main", *a.argv]),
            "wall_s": invocation_s,
            "machine": machine_description(),
            "settings": settings | {"expert": expert},
            "datasets": {
                d: {"title": SUITES[d].title, "description": SUITES[d].describe(self.args)} for d in self.datasets
            },
            "runs": runs,
            "conditions": [{"name": c.name, "label": c.label, "flags": list(c.flags)} for c in self.conditions],
            "results": results,
            "digests": {name: outcomes_digest(trial_results) for name, trial_results in results.items()},
            "curves": curves,
            "imported": imported,
            "notes": NOTES[a.mode],
        }

    def check_simulators(self) -> None:
        """Fail before the first stage, not hours into the job, when LIBERO is needed and not set up."""
        if "libero_object" not in self.datasets:
            return
        from lerobot_vla_ext.tools.libero_setup import check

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
              f"Expected wall time: about {expected / 60:.0f} min on a 2-core CPU (what is left, from rates measured "
              f"there; finished stages are skipped).", flush=True)  # fmt: skip
        for note in self.resolution_notes():
            print(note, flush=True)
        self.out.mkdir(parents=True, exist_ok=True)
        makers = {dataset: self.make_dataset(dataset) for dataset in self.datasets}
        # Each trial is evaluated as soon as it is trained, overlapping the trainings still running: at most
        # --train-jobs trainings and --eval-jobs evaluations, and max of the two processes, at once. A failure
        # lets the others finish.
        trainings, evaluations = threading.Semaphore(self.args.train_jobs), threading.Semaphore(self.args.eval_jobs)

        def train_and_evaluate(trial: Trial) -> dict[str, dict]:
            if trial.name in self.imported:
                print(f"    {trial.name}: imported from {self.imported[trial.name]['source']}", flush=True)
                return self.imported[trial.name]["results"]
            with trainings:
                checkpoint = self.train(trial)
            with evaluations:
                return self.evaluate(trial, checkpoint)

        with ThreadPoolExecutor(self.jobs(max(self.args.train_jobs, self.args.eval_jobs))) as pool:
            pending = {trial.name: pool.submit(train_and_evaluate, trial) for trial in self.trials}
        results = {name: future.result() for name, future in pending.items()}
        self.announce("report")
        summary = self.summary(results, makers, time.monotonic() - self.started)
        # Every finished invocation of this output folder, so a report rebuilt by a later invocation (stages
        # reused) still shows what the work took; an interrupted invocation's time is not recorded.
        record = self.out / "invocations.json"
        invocations = json.loads(record.read_text()) if record.exists() else []
        invocations.append({"command": summary["command"], "finished": time.strftime("%Y-%m-%d %H:%M:%S"),
                            "wall_s": summary["wall_s"]})  # fmt: skip
        write_json_atomic(record, invocations)
        summary["invocations"] = invocations
        results = trials.COMMITTED_RESULTS
        committed = sorted(results.glob("*/summary.json")) if results.is_dir() else []
        others = [path for path in committed if path.resolve() != (self.out / "summary.json").resolve()]
        imported = {(entry["source"], name) for name, entry in self.imported.items()}
        summary["twins"] = trials.twin_trials(summary, [*others, *self.args.import_summary], skip=imported)
        write_json_atomic(self.out / "summary.json", summary)
        report = write_report(self.out, summary)
        print(f"Report: {report} (wall time {summary['wall_s'] / 60:.1f} min)", flush=True)
        return report
