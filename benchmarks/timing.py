"""Shared timing helpers for the benchmarks: compile time apart, medians of interleaved repeats."""

from __future__ import annotations

import importlib.metadata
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


_PACKAGES = ("jaxlib", "flax", "optax", "numpy")
"""Packages besides jax whose versions can change a run's numbers."""


def _cpu() -> str:
    """The CPU's model name, family and model numbers and widest x86 vector extension, from ``/proc/cpuinfo``.

    The numbers tell apart CPUs that share a name and an extension (the
    same code gave other Table 3 returns on two AMD EPYC hosts, both with
    avx512f). Empty where there is no ``/proc/cpuinfo``.
    """
    try:
        with open("/proc/cpuinfo") as f:
            first = f.read().split("\n\n")[0]  # the first processor's block
    except OSError:
        return ""
    fields = {}
    for line in first.splitlines():
        key, _, value = line.partition(":")
        fields[key.strip()] = value.strip()
    name = fields.get("model name", "")
    flags = fields.get("flags", "").split()
    widest = next((f for f in ("avx512f", "avx2", "avx") if f in flags), None)
    family = f"family {fields['cpu family']} model {fields['model']}" if "cpu family" in fields and "model" in fields else None
    return ", ".join(part for part in (name, family, widest) if part)


def machine() -> str:
    """One line describing where the numbers came from, with the accelerator's name where there is one.

    XLA:CPU compiles for the host's instruction set, and the other packages'
    versions move rounding too, so both are part of it: the same code run in
    two environments that differ in either can give other numbers.
    """
    device = jax.devices()[0]
    cpu = _cpu()
    versions = ", ".join(f"{name} {importlib.metadata.version(name)}" for name in _PACKAGES)
    line = (
        f"{platform.processor() or platform.machine()}{f' ({cpu})' if cpu else ''}, {os.cpu_count()} cores, "
        f"jax {jax.__version__} on {device.platform} ({versions})"
    )
    return line if device.platform == "cpu" else f"{line}, {device.device_kind}"
