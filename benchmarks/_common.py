"""Helpers shared by the benchmark scripts: interleaved measurement and the machine line of a report."""

from __future__ import annotations

import os
import platform
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch


def interleaved(cases: dict, measure: Callable, rounds: int) -> dict[str, float]:
    """Median per case over `rounds`; each round runs every case once, in a fresh random order."""
    results: dict[str, list[float]] = {name: [] for name in cases}
    order = np.random.default_rng(0)
    for _ in range(rounds):
        for name in order.permutation(list(cases)):
            results[name].append(measure(cases[name]))
    return {name: statistics.median(values) for name, values in results.items()}


def machine_line(rounds: int) -> str:
    device = torch.cuda.get_device_name() if torch.cuda.is_available() else "no GPU used"
    return (
        f"Machine: {platform.node()} ({platform.machine()}, {os.cpu_count()} CPU cores, {device}),"
        f" torch {torch.__version__}, {time.strftime('%Y-%m-%d')}. "
        f"Median of {rounds} rounds, cases in random order each round."
    )


def publish(lines: list[str], output) -> None:
    """Print the report and, when `output` is given, write it there atomically."""
    report = "\n".join(lines) + "\n"
    print(report)
    if output:
        output.parent.mkdir(parents=True, exist_ok=True)
        tmp = output.with_suffix(".tmp")
        tmp.write_text(report)
        tmp.replace(output)
