"""Shared timing helpers for the benchmarks: compile time apart, medians of interleaved repeats."""

from __future__ import annotations

import os
import platform
import time

import jax
import numpy as np


def block(tree):
    """Waits for every array in ``tree``."""
    return jax.tree.map(lambda x: x.block_until_ready() if hasattr(x, "block_until_ready") else x, tree)


def compile_seconds(jitted, *args) -> tuple[float, object]:
    """Seconds to lower and compile ``jitted`` for ``args``; returns the compiled callable too."""
    start = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    return time.perf_counter() - start, compiled


def interleaved_medians(fns: dict, repeats: int) -> dict:
    """Median wall seconds of each zero-argument callable, run in turn ``repeats`` times."""
    times = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            block(fn())
            times[name].append(time.perf_counter() - start)
    return {name: float(np.median(ts)) for name, ts in times.items()}


def machine() -> str:
    """One line describing where the numbers came from."""
    device = jax.devices()[0]
    return (
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"jax {jax.__version__} on {device.platform}"
    )
