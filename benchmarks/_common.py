"""Helpers shared by the benchmark scripts: interleaved measurement and the machine line of a report."""

from __future__ import annotations

import statistics
from collections.abc import Callable

import numpy as np

from lerobot_vla_ext.io import write_text_atomic
from lerobot_vla_ext.tools.main_job.report import machine_description


def interleaved(cases: dict, measure: Callable, rounds: int) -> dict[str, float]:
    """Median per case over `rounds`; each round runs every case once, in a fresh random order."""
    results: dict[str, list[float]] = {name: [] for name in cases}
    order = np.random.default_rng(0)
    for _ in range(rounds):
        for name in order.permutation(list(cases)):
            results[name].append(measure(cases[name]))
    return {name: statistics.median(values) for name, values in results.items()}


def machine_line(rounds: int) -> str:
    return f"Machine: {machine_description()}. Median of {rounds} rounds, cases in random order each round."


def publish(lines: list[str], output) -> None:
    """Print the report and, when `output` is given, write it there atomically."""
    report = "\n".join(lines) + "\n"
    print(report)
    if output:
        write_text_atomic(output, report)
