"""The main job's report: success rates with confidence intervals, training curves (read from LeRobot's
structured metrics, metrics.py), Markdown plus PNG plots (`write_report`)."""

from __future__ import annotations

import json
import math
import os
import platform
import time
from pathlib import Path

from lerobot_vla_ext.checks import require_extra
from lerobot_vla_ext.io import write_text_atomic
from lerobot_vla_ext.tools.main_job.runs import RUNS


def machine_description() -> str:
    """Host, CPU count, GPU (or none), torch and LeRobot versions, for reports and benchmarks."""
    import torch

    device = torch.cuda.get_device_name() if torch.cuda.is_available() else "no GPU used"
    return (
        f"{platform.node()} ({platform.machine()}, {os.cpu_count()} CPU cores, {device}), "
        f"torch {torch.__version__}, LeRobot {lerobot_release()}, {time.strftime('%Y-%m-%d')}"
    )


def lerobot_release() -> str:
    """The installed LeRobot's version (each trial of a summary records the one it ran on)."""
    from importlib.metadata import version

    return version("lerobot")


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95 % by default); (0, 1) when n = 0."""
    if not 0 <= successes <= n:
        raise ValueError(f"Need 0 <= successes <= n. Got successes={successes}, n={n}.")
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    center = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, center - half), min(1.0, center + half)


def arms(summary: dict) -> list[dict]:
    """The summary's runs grouped by arm (a run trained with several --train-seeds is one arm): [{"arm",
    "label", "dataset", "base", "trials": [run names]}] in the runs' order. A run without "arm" is its own arm;
    "base" is the arm it is compared with (a summary written before runs recorded it: the run's own in RUNS)."""
    grouped: dict[str, dict] = {}
    for run in summary["runs"]:
        arm = run.get("arm", run["name"])
        base = run["base"] if "base" in run else getattr(RUNS.get(arm), "base", None)
        grouped.setdefault(
            arm, {"arm": arm, "label": run["label"], "dataset": run["dataset"], "base": base, "trials": []}
        )
        grouped[arm]["trials"].append(run["name"])
    return list(grouped.values())


def pooled(summary: dict, trials: list[str], condition: str) -> dict | None:
    """Successes and episodes of `condition` summed over `trials`; None when none of them was evaluated."""
    found = [r for t in trials if (r := summary["results"].get(t, {}).get(condition)) is not None]
    if not found:
        return None
    return {"successes": sum(r["successes"] for r in found), "episodes": sum(r["episodes"] for r in found)}


def paired_comparison(summary: dict, arm: dict, base: dict, condition: str) -> dict | None:
    """`arm` against `base` on the same evaluation episodes (every trial of a condition runs the same env seeds,
    so episode i is the same initial state in both): the discordant pairs pooled over the training seeds both
    have, and the exact McNemar test (two-sided binomial test of the discordant pairs). None without outcomes."""
    from scipy.stats import binomtest

    seeds = {r["name"]: r.get("seed", 0) for r in summary["runs"]}
    base_by_seed = {seeds[t]: t for t in base["trials"]}
    better = worse = pairs = 0
    for trial in arm["trials"]:
        other = base_by_seed.get(seeds[trial])
        ours = summary["results"].get(trial, {}).get(condition, {}).get("outcomes")
        theirs = summary["results"].get(other, {}).get(condition, {}).get("outcomes") if other else None
        if ours is None or theirs is None or len(ours) != len(theirs):
            continue
        better += sum(a and not b for a, b in zip(ours, theirs, strict=True))
        worse += sum(b and not a for a, b in zip(ours, theirs, strict=True))
        pairs += len(ours)
    if not pairs:
        return None
    p_value = binomtest(min(better, worse), better + worse, 0.5).pvalue if better + worse else 1.0
    low, high = paired_interval(better, worse, pairs)
    return {"better": better, "worse": worse, "pairs": pairs, "p": p_value, "low": low, "high": high}


def paired_interval(better: int, worse: int, pairs: int, confidence: float = 0.95) -> tuple[float, float]:
    """The 95 % interval of a paired success-rate difference (better - worse) / pairs, the effects the data do
    not exclude: the exact (Clopper-Pearson) interval of the share of discordant pairs the run won, scaled by
    the discordant pairs' share of all pairs. It is the interval of the exact McNemar test (conditional on the
    discordant count), so it holds 0 exactly when that test's p >= 0.05. Its upper bound is the smallest gain a
    null cell excludes ("no effect above X"); with no discordant pair it is [0, 0]."""
    from scipy.stats import binomtest

    discordant = better + worse
    if not discordant:
        return 0.0, 0.0
    ci = binomtest(better, discordant, 0.5).proportion_ci(confidence_level=confidence, method="exact")
    share = discordant / pairs
    return share * (2 * ci.low - 1), share * (2 * ci.high - 1)


def chance_rejections(discordant: list[int], alpha: float = 0.05) -> float:
    """How many of the exact McNemar tests with these discordant counts would fall below `alpha` by chance, if
    no arm differed from its base: the sum over tests of P(p < alpha) under the null (a test with few
    discordant pairs can never reach it)."""
    from scipy.stats import binom, binomtest

    expected = 0.0
    for n in discordant:
        expected += sum(binom.pmf(k, n, 0.5) for k in range(n + 1) if binomtest(k, n, 0.5).pvalue < alpha)
    return expected


def bh_qvalues(p_values: list[float]) -> list[float]:
    """Benjamini-Hochberg q-values (scipy's `false_discovery_control`), in the order given."""
    from scipy.stats import false_discovery_control

    return [float(q) for q in false_discovery_control(p_values, method="bh")] if p_values else []


def _paired_cell(result: dict | None, q: float | None = None) -> str:
    if result is None:
        return "-"
    delta = 100 * (result["better"] - result["worse"]) / result["pairs"]
    p = "p < 0.01" if result["p"] < 0.005 else f"p = {result['p']:.2f}"  # never "p = 0.00"
    interval = f" [{100 * result['low']:+.0f}, {100 * result['high']:+.0f}]" if "low" in result else ""
    q_text = "" if q is None else f", q = {q:.2f}"
    return f"{delta:+.0f} pp{interval} ({result['better']}+ / {result['worse']}-, {p}{q_text})"


def _cell(result: dict | None) -> str:
    if result is None:
        return "-"
    k, n = result["successes"], result["episodes"]
    lo, hi = wilson_interval(k, n)
    return f"{100 * k / n:.0f} % [{100 * lo:.0f}, {100 * hi:.0f}] ({k}/{n})"


def _success_plot(summary: dict, path: Path) -> None:
    require_extra("matplotlib", "tools", "The report's plots")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    groups = list(dict.fromkeys(run["dataset"] for run in summary["runs"]))
    conditions = summary["conditions"]
    fig, axes = plt.subplots(1, len(groups), figsize=(6.5 * len(groups), 4), squeeze=False)
    for ax, group in zip(axes[0], groups, strict=True):
        runs = [arm for arm in arms(summary) if arm["dataset"] == group]
        width = 0.8 / len(runs)
        for i, run in enumerate(runs):
            rates, low, high = [], [], []
            for condition in conditions:
                result = pooled(summary, run["trials"], condition["name"])
                k, n = (result["successes"], result["episodes"]) if result else (0, 0)
                lo, hi = wilson_interval(k, n)
                rate = k / n if n else float("nan")
                rates.append(100 * rate)
                low.append(100 * max(0.0, rate - lo) if n else 0)  # max: rounding at k = 0 or k = n
                high.append(100 * max(0.0, hi - rate) if n else 0)
            x = np.arange(len(conditions)) + (i - (len(runs) - 1) / 2) * width
            ax.bar(x, rates, width, yerr=[low, high], capsize=2, label=run["label"])
        ax.set_xticks(np.arange(len(conditions)), [c["label"] for c in conditions], rotation=15)
        ax.set_ylim(0, 105)
        ax.set_ylabel("success rate (%), 95 % Wilson CI")
        ax.set_title(summary["datasets"][group]["title"])
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _training_plot(summary: dict, path: Path) -> None:
    require_extra("matplotlib", "tools", "The report's plots")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = summary["curves"]
    several = any(len(arm["trials"]) > 1 for arm in arms(summary))
    labels = {r["name"]: r["label"] + (f" (seed {r['seed']})" if several else "") for r in summary["runs"]}
    colors = {name: f"C{i}" for i, name in enumerate(curves)}  # one colour per run in every panel
    gated = {name: [r for r in records if "gateflow/gate_mean" in r] for name, records in curves.items()}
    swol = {name: [r for r in records if "swol_loss" in r] for name, records in curves.items()}
    panels = ["loss"] + [panel for panel, runs in (("gate", gated), ("swol", swol)) if any(runs.values())]
    fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 4), squeeze=False)
    ax = dict(zip(panels, axes[0], strict=True))
    for name, records in curves.items():
        color, label = colors[name], labels.get(name, name)
        if records:
            ax["loss"].plot([r["step"] for r in records], [r["loss"] for r in records], color=color, label=label)
        if gated[name]:
            steps = [r["step"] for r in gated[name]]
            ax["gate"].plot(steps, [r["gateflow/gate_mean"] for r in gated[name]], color=color,
                            label=f"{label}: gate mean")  # fmt: skip
            if "gateflow/gate_min" in gated[name][0]:
                low, high = ([r[f"gateflow/gate_{k}"] for r in gated[name]] for k in ("min", "max"))
                ax["gate"].fill_between(steps, low, high, color=color, alpha=0.2)
        if swol[name]:
            steps = [r["step"] for r in swol[name]]
            ax["swol"].plot(steps, [r["swol_loss"] for r in swol[name]], color=color,
                            label=f"{label}: SWOL loss (eq. 4)")  # fmt: skip
            ax["swol"].plot(steps, [r["base_loss"] for r in swol[name]], "--", color=color,
                            label=f"{label}: base (flow) loss")  # fmt: skip
    ax["loss"].set(title="training loss (mean over each log interval)", xlabel="step", yscale="log")
    if "gate" in ax:
        ax["gate"].set(title="GateFlow gate g = exp(-W/tau) (band: min-max)", xlabel="step")
    if "swol" in ax:
        ax["swol"].set(title="SWOL auxiliary loss", xlabel="step", yscale="log")
    for panel in ax.values():
        if panel.lines:
            panel.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _invocations_text(invocations: list[dict]) -> str:
    if len(invocations) < 2:
        return ""
    total = sum(entry["wall_s"] for entry in invocations) / 60
    return (f" (this invocation; {len(invocations)} finished invocations of this output folder took {total:.1f} min "
            f"in all: {', '.join(f'{entry['wall_s'] / 60:.1f}' for entry in invocations)} min)")  # fmt: skip


def _imported_lines(imported: list[dict]) -> list[str]:
    """Where the trials taken from earlier jobs (--import-summary) come from, and what those jobs took."""
    lines = []
    for entry in imported:
        wall = sum(invocation["wall_s"] for invocation in entry["invocations"]) / 60
        lines.append(f"Imported from `{entry['source']}` (finished invocations there: {wall:.1f} min): "
                     f"{', '.join(entry['trials'])}.")  # fmt: skip
    return lines


def _twin_lines(twins: list[dict]) -> list[str]:
    """The trials trained exactly as a trial of another table (job.twin_trials): one measurement, not two."""
    if not twins:
        return []
    pairs = "; ".join(f"{t['trial']} = `{t['source']}` {t['other']}" for t in twins)
    return [f"Trained exactly as in another table (same config, flags, steps, data, seed and LeRobot: the same "
            f"model, so not independent evidence; the evaluation episodes may differ): {pairs}."]  # fmt: skip


SUMMARY_KEYS = ("settings", "runs", "results")


def outcomes_digest(results: dict) -> str:
    """The sha256 of one trial's results (each condition's successes, episodes and per-episode outcomes) as
    canonical JSON: recorded in the summary's `digests`, checked when the summary is imported."""
    import hashlib

    return hashlib.sha256(json.dumps(results, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def read_summary(path: str | Path, flag: str = "--import-summary") -> dict:
    """A main job's summary.json, checked: one-line errors for a file that cannot be read, invalid JSON (line and
    column named), a file without `settings` / `runs` / `results`, and a trial whose results differ from the
    digest the job recorded ("edited since it was written"). Summaries written before digests existed (0.1.0)
    are read unchecked, and say so."""
    try:
        summary = json.loads(Path(path).read_text())
    except OSError as error:
        raise ValueError(f"{flag} {path}: cannot be read ({error.strerror or error}).") from None
    except ValueError as error:
        where = f"line {error.lineno}, column {error.colno}: {error.msg}" if hasattr(error, "lineno") else str(error)
        raise ValueError(f"{flag} {path}: not valid JSON ({where}).") from None
    missing = [key for key in SUMMARY_KEYS if key not in summary] if isinstance(summary, dict) else SUMMARY_KEYS
    if missing:
        raise ValueError(f"{flag} {path}: not a summary.json of lerobot-vla-main (no {', '.join(missing)}).")
    digests = summary.get("digests")
    if digests is None:
        print(f"    {path}: written without outcome digests (before 0.2.0); its outcomes are not checked", flush=True)
    for name, digest in (digests or {}).items():
        if outcomes_digest(summary["results"].get(name, {})) != digest:
            raise ValueError(
                f"{flag} {path}: the results of trial {name} were edited since it was written (their sha256 is not "
                "the one in `digests`); import an unedited copy or run it again."
            )
    return summary


def write_report(out_dir: str | Path, summary: dict) -> Path:
    """report.md, success.png and training.png in `out_dir` from the main job's summary; the report's path.

    summary: {"title", "mode", "wall_s", "machine", "settings": {..}, "datasets": {name: {"title", ...}},
    "runs": [{"name", "label", "dataset", "config", "flags", "steps"}], "conditions": [{"name", "label",
    "flags"}], "results": {run: {condition: {"successes", "episodes"}}}, "curves": {run: [records]}}.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    _success_plot(summary, out_dir / "success.png")
    _training_plot(summary, out_dir / "training.png")
    conditions = summary["conditions"]
    lines = [
        f"# {summary['title']}",
        "",
        f"Mode `{summary['mode']}`, wall time {summary['wall_s'] / 60:.1f} min on {summary['machine']}"
        + _invocations_text(summary.get("invocations", []))
        + ".",
        f"Command: `{summary['command']}`",
        *_imported_lines(summary.get("imported", [])),
        *_twin_lines(summary.get("twins", [])),
        "",
        "## Success rate",
        "",
        "lerobot-eval success rate, 95 % Wilson interval and episodes. Every run of a dataset was trained with "
        "the same data, steps and seeds; every evaluation of a condition used the same env seeds.",
        "",
    ]
    seeds = sorted({run.get("seed", 0) for run in summary["runs"]})
    if len(seeds) > 1:
        lines += [f"Each run was trained with seeds {', '.join(map(str, seeds))}; a cell pools their episodes "
                  "(the interval is the binomial one of the pooled episodes, so it leaves out the spread between "
                  "training seeds: see the per-seed table below).", ""]  # fmt: skip
    header = ["| run | " + " | ".join(c["label"] for c in conditions) + " |", "|---|" + "---:|" * len(conditions)]
    for group, info in summary["datasets"].items():
        runs = [arm for arm in arms(summary) if arm["dataset"] == group]
        if not runs:
            continue
        lines += [f"### {info['title']}", "", info["description"], "", *header]
        for run in runs:
            cells = [_cell(pooled(summary, run["trials"], c["name"])) for c in conditions]
            lines.append(f"| {run['label']} | " + " | ".join(cells) + " |")
        lines.append("")
        by_arm = {arm["arm"]: arm for arm in runs}
        pairs = [
            (run, by_arm[run["base"]])
            for run in runs
            if run["base"] in by_arm
            and any(paired_comparison(summary, run, by_arm[run["base"]], c["name"]) for c in conditions)
        ]
        if pairs:
            table = {(run["arm"], c["name"]): paired_comparison(summary, run, base, c["name"])
                     for run, base in pairs for c in conditions}  # fmt: skip
            tested = [key for key, result in table.items() if result is not None]
            q_values = dict(zip(tested, bh_qvalues([table[key]["p"] for key in tested]), strict=True))
            chance = chance_rejections([table[key]["better"] + table[key]["worse"] for key in tested])
            lines += [
                "Each run against its base on the same episodes: success-rate difference in points with its 95 % "
                "paired interval [low, high] (exact, conditional on the discordant pairs, as the McNemar test; a cell "
                "whose interval holds 0 reads \"no effect above high points\"), "
                "episodes only the run solved (+) / only its base solved (-), the exact McNemar p-value of those "
                "discordant pairs (two-sided) and its Benjamini-Hochberg q-value over this table's tests.", "",
                f"This table holds {len(tested)} paired tests; with their discordant counts, {chance:.1f} of them "
                "would fall below p = 0.05 by chance if no run differed from its base.", "",
                "| run | against | " + " | ".join(c["label"] for c in conditions) + " |",
                "|---|---|" + "---:|" * len(conditions),
            ]  # fmt: skip
            for run, base in pairs:
                cells = [_paired_cell(table[run["arm"], c["name"]], q_values.get((run["arm"], c["name"])))
                         for c in conditions]  # fmt: skip
                lines.append(f"| {run['label']} | {base['label']} | " + " | ".join(cells) + " |")
            lines.append("")
        if len(seeds) > 1:
            lines += ["Per training seed:", "", *header]
            for run in [r for r in summary["runs"] if r["dataset"] == group]:
                results = summary["results"].get(run["name"], {})
                cells = [_cell(results.get(c["name"])) for c in conditions]
                lines.append(f"| {run['label']}, seed {run.get('seed', 0)} | " + " | ".join(cells) + " |")
            lines.append("")
    lines += ["![success rates](success.png)", "", "## Training", ""]
    lines += ["| run | seed | dataset | steps | first logged loss | last logged loss | train wall time | LeRobot |",
              "|---|---:|---|---:|---:|---:|---:|---|"]  # fmt: skip
    for run in summary["runs"]:
        records = summary["curves"].get(run["name"], [])
        first, last = (f"{records[0]['loss']:.4f}", f"{records[-1]['loss']:.4f}") if records else ("-", "-")
        wall = run.get("train_wall_s")
        wall_text = f"{wall:.0f} s" if wall is not None else "-"
        release = run.get("lerobot", "not recorded")
        lines.append(f"| {run['label']} | {run.get('seed', '-')} | {run['dataset']} | {run['steps']} | {first} | "
                     f"{last} | {wall_text} | {release} |")  # fmt: skip
    lines += ["", "![training curves](training.png)", "", "## Conditions", ""]
    for condition in conditions:
        flags = " ".join(condition["flags"]) or "(no perturbation)"
        lines.append(f"- **{condition['label']}**: `{flags}`")
    lines += ["", "## Runs", ""]
    for run in {r.get("arm", r["name"]): r for r in summary["runs"]}.values():
        command = " ".join([f"--config_path={run['config']}", *run["flags"]])
        lines.append(f"- **{run['label']}**: `lerobot-train {command}` on the {run['dataset']} data")
    lines += ["", "## Settings", "", "```json"]
    lines += [json.dumps(summary["settings"], indent=2), "```", ""]
    if summary.get("notes"):
        lines += ["## Notes", "", *summary["notes"], ""]
    return write_text_atomic(out_dir / "report.md", "\n".join(lines))
