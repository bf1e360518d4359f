"""Helpers shared by the benchmark scripts: interleaved measurement, every round's figures and the machine line.

A measurement keeps every round. A case is reported as its median and the range of its rounds; a ratio as the
ratio of the two medians and the range of the per-round ratios (both cases of a round ran back to back, in a
fresh random order), "within noise" when that range reaches across 1.0.
"""

from __future__ import annotations

import os
import resource
import statistics
import time
from collections.abc import Callable, Sequence

import numpy as np

from lerobot_vla_ext.io import write_text_atomic
from lerobot_vla_ext.tools.main_job.report import machine_description

Rounds = dict[str, list[float]]


def _cpu_seconds() -> tuple[float, float, float, float] | None:
    """(wall clock, every CPU's busy seconds, the steal time (the CPUs given to the hypervisor's other
    guests), this process's and its children's CPU seconds); None where /proc/stat is missing (not Linux)."""
    try:
        with open("/proc/stat") as stat:
            ticks = [int(value) for value in stat.readline().split()[1:9]]
    except OSError:
        return None
    user, nice, system, _idle, _iowait, irq, softirq, steal = ticks
    per_second = os.sysconf("SC_CLK_TCK")
    own = sum(
        getattr(resource.getrusage(who), field)
        for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)
        for field in ("ru_utime", "ru_stime")
    )
    return time.monotonic(), (user + nice + system + irq + softirq) / per_second, steal / per_second, own


START = _cpu_seconds()  # when the benchmark's process started


def others_line() -> str:
    """How busy the machine was with anything but this benchmark since it started: the CPU time every other
    process used, and the time the hypervisor gave the VM's CPUs to other guests (steal)."""
    now = _cpu_seconds()
    if START is None or now is None:
        return "Other processes' CPU time: not measured (no /proc/stat)."
    wall = now[0] - START[0]
    others = max(0.0, (now[1] - START[1]) - (now[3] - START[3]))
    steal = now[2] - START[2]
    return (
        f"While it ran ({wall / 60:.1f} min), every other process together used {others:.0f} CPU-seconds "
        f"({100 * others / wall:.1f} % of one core) and steal time was {steal:.0f} s."
    )


def interleaved(cases: dict, measure: Callable, rounds: int, warm_up: bool = True) -> Rounds:
    """Every round's value per case, in round order; each round runs every case once, in a fresh random order.
    With `warm_up`, each case is measured once first and the value dropped (first-call costs: allocator,
    one-off initialisation)."""
    if warm_up:
        for case in cases.values():
            measure(case)
    results: Rounds = {name: [] for name in cases}
    order = np.random.default_rng(0)
    for _ in range(rounds):
        for name in order.permutation(list(cases)):
            results[name].append(measure(cases[name]))
    return results


def medians(results: Rounds) -> dict[str, float]:
    return {name: statistics.median(values) for name, values in results.items()}


def round_ratios(top: Sequence[float], bottom: Sequence[float]) -> list[float]:
    """Each round's ratio top / bottom (the two were measured in the same round)."""
    return [t / b for t, b in zip(top, bottom, strict=True)]


def within_noise(ratios: Sequence[float]) -> bool:
    """Whether the per-round ratios reach across 1.0 (some rounds above, some at or below)."""
    return min(ratios) <= 1.0 <= max(ratios)


def ratio_cell(top: Sequence[float], bottom: Sequence[float], digits: int = 3) -> str:
    """`1.105 (1.091-1.120)`: the ratio of the medians, the range of the round ratios, and "within noise" when
    that range includes 1.0."""
    if top is bottom:
        return "1 (reference)"
    ratios = round_ratios(top, bottom)
    value = statistics.median(top) / statistics.median(bottom)
    cell = f"{value:.{digits}f} ({min(ratios):.{digits}f}-{max(ratios):.{digits}f})"
    return cell + ", within noise" if within_noise(ratios) else cell


def value_cell(values: Sequence[float], scale: float = 1e3, unit: str = "ms", digits: int = 1) -> str:
    """`28.8 ms (28.1-29.9)`: the median and the range of the rounds."""
    low, mid, high = (scale * v for v in (min(values), statistics.median(values), max(values)))
    return f"{mid:.{digits}f}{' ' + unit if unit else ''} ({low:.{digits}f}-{high:.{digits}f})"


def rounds_table(title: str, results: Rounds, scale: float = 1e3, unit: str = "ms", digits: int = 1) -> list[str]:
    """Markdown lines: every round's value per case, in the order the rounds ran."""
    count = max(len(values) for values in results.values())
    return [
        f"{title} ({unit}, in the order the rounds ran):",
        "",
        "| case | " + " | ".join(f"round {i + 1}" for i in range(count)) + " |",
        "|---|" + "---:|" * count,
        *(
            f"| {name} | " + " | ".join(f"{scale * value:.{digits}f}" for value in values) + " |"
            for name, values in results.items()
        ),
        "",
    ]


def machine_line(rounds: int) -> str:
    """The machine, how busy it was with anything else (call it after measuring), and how to read the figures."""
    return (
        f"Machine: {machine_description()}. {others_line()} Median of {rounds} rounds, cases in random order each "
        "round (each case run once untimed first); in brackets the range over the rounds, and for a ratio the "
        'range of the per-round ratios ("within noise" where it includes 1.0).'
    )


def publish(lines: list[str], output) -> None:
    """Print the report and, when `output` is given, write it there atomically."""
    report = "\n".join(lines) + "\n"
    print(report)
    if output:
        write_text_atomic(output, report)
