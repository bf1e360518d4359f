"""Which trials are which: a trial's spec against an imported summary's (--import-summary), and the trials of a
table trained exactly as a trial of another committed table (one trained model, so not two measurements)."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

from lerobot_vla_ext.tools.main_job.report import read_summary
from lerobot_vla_ext.tools.main_job.runs import Trial
from lerobot_vla_ext.tools.train_configs import config_dir

SPEC_KEYS = ("arm", "seed", "config", "flags", "steps", "dataset")  # what makes an imported trial this job's
# Settings that do not change a trained model (evaluation, parallelism, the seeds of other trials, the record).
NOT_TRAINING = ("eval_episodes", "eval_episode_length", "libero_eval_episodes", "libero_episode_length", "train_jobs",
                "eval_jobs", "train_seeds", "expert")  # fmt: skip
# The committed tables of a checkout (docs/results/*/summary.json), against which a report names twin trials.
COMMITTED_RESULTS = Path(__file__).resolve().parents[3] / "docs" / "results"


def config_sha256(config: str) -> str:
    """The sha256 of a packaged config's content (`configs/<name>` in a summary's runs)."""
    from lerobot_vla_ext.io import sha256_file

    return sha256_file(config_dir() / Path(config).name)


def same_training(run: dict, settings: dict, other_run: dict, other_settings: dict) -> bool:
    """Whether two trials are the same trained model: config, flags, steps, data, seed and LeRobot release (the
    same spec trained on 0.6.1 and on 0.7.1 gave other models, docs/results/lerobot_0_7_cellpair.md); a data
    setting one summary predates is not compared."""
    keys = ("config", "flags", "steps", "dataset", "seed", "lerobot")
    if any(run.get(key) != other_run.get(key) for key in keys):
        return False
    common = [key for key in settings if key in other_settings and key not in NOT_TRAINING]
    return all(settings[key] == other_settings[key] for key in common)


def _shown(path) -> str:
    """A committed summary's path from the checkout's root (the same on every machine), others as given."""
    try:
        return str(Path(path).resolve().relative_to(COMMITTED_RESULTS.parents[1]))
    except ValueError:
        return str(path)


def twin_trials(summary: dict, others: list[Path], skip: set[tuple[str, str]] = frozenset()) -> list[dict]:
    """Trials of `summary` trained exactly as a trial of another summary (`same_training`): the same model, so
    their outcomes are not independent evidence. `skip`: (source, trial) pairs already imported from there."""
    skip = {(str(Path(source).resolve()), name) for source, name in skip}
    twins, seen = [], set()
    for path in others:
        resolved = str(Path(path).resolve())
        if resolved in seen:
            continue
        seen.add(resolved)
        try:
            other = json.loads(Path(path).read_text())
        except (OSError, ValueError):
            continue
        for mine in summary["runs"]:
            for run in other.get("runs", []):
                if (resolved, mine["name"]) not in skip and same_training(
                    mine, summary["settings"], run, other.get("settings", {})
                ):
                    twins.append({"trial": mine["name"], "source": _shown(path), "other": run["name"]})
    return twins


def imported_trials(paths: list[Path], settings: dict, conditions: list[str], trials: dict[str, Trial],
                    spec_of: Callable[[Trial], dict]) -> dict[str, dict]:  # fmt: skip
    """The trials of this job finished in earlier jobs (the summaries at `paths`): name -> {"run", "results",
    "curves", "source", "invocations"}. A trial is taken when its spec (`spec_of`) is the same and every one of
    `conditions` was evaluated; the summaries' settings (data, steps, seeds, evaluation) must be `settings`."""
    mine, wanted = settings, conditions
    imported: dict[str, dict] = {}
    for path in paths:
        summary = read_summary(path)
        theirs = summary["settings"]
        differ = sorted(k for k in mine if k != "train_seeds" and k in theirs and theirs[k] != mine[k])
        if differ:
            raise ValueError(f"--import-summary {path} was made with other settings: " + ", ".join(
                f"{k} {theirs[k]!r} (here {mine[k]!r})" for k in differ))  # fmt: skip
        for entry in summary["runs"]:
            trial = trials.get(entry["name"])
            if trial is None or entry["name"] in imported:
                continue
            spec = spec_of(trial)
            keys = [*SPEC_KEYS, *(["config_sha256"] if "config_sha256" in entry else [])]
            if "config_sha256" not in entry:
                print(f"    {trial.name}: {path} predates config digests; its config file's content is not "
                      "compared", flush=True)  # fmt: skip
            if changed := [k for k in keys if entry.get(k) != spec[k]]:
                listed = ", ".join(f"{k} {entry.get(k)!r} (here {spec[k]!r})" for k in changed)
                raise ValueError(f"--import-summary {path}: trial {trial.name} was trained with other {listed}.")
            results = summary["results"].get(trial.name, {})
            if missing := [c for c in wanted if c not in results]:
                print(f"    {trial.name}: not imported from {path} (no {', '.join(missing)})", flush=True)
                continue
            imported[trial.name] = {"run": entry, "results": {c: results[c] for c in wanted},
                                    "curves": summary.get("curves", {}).get(trial.name, []), "source": str(path),
                                    "invocations": summary.get("invocations", [])}  # fmt: skip
    return imported
