"""Where the test suite's time goes: a pytest plugin that records JAX's compile events per test.

    python -m pytest -q -p benchmarks.suite_profile      # writes suite-profile/<worker>.tsv
    python -m benchmarks.suite_profile [suite-profile]   # the summary and the costliest tests

Each worker (pytest-xdist's, or the one process) appends, per test, its wall
seconds, XLA's backend compile seconds (split at 1 s: the few large programs
against the many small ones), the seconds spent tracing to a jaxpr and
lowering to MLIR, and how many compilations the persistent cache served;
each large program's function name and seconds go to ``<worker>.programs``,
so the summary can list the programs that several tests compile again.
The numbers come from ``jax.monitoring``'s duration and event listeners, so
nothing in the tests changes. ``EMBRL_SUITE_PROFILE`` names another folder.
Subprocesses (the command's end-to-end tests) count as wall time only.
"""

from __future__ import annotations

import collections
import glob
import os
import sys
import time

FOLDER_VARIABLE = "EMBRL_SUITE_PROFILE"
_LARGE = 1.0  # seconds: a compilation at least this long counts as a large program

_current = ["<collection>"]
_totals: dict = collections.defaultdict(lambda: collections.defaultdict(float))
_programs: list = []  # (test, function name, seconds) of each large compilation


def _on_duration(event: str, duration: float, **kwargs) -> None:
    record = _totals[_current[0]]
    name = event.rsplit("/", 1)[-1]
    if name == "backend_compile_duration":
        size = "large" if duration >= _LARGE else "small"
        record[f"compile_{size}"] += duration
        record[f"count_{size}"] += 1
        if size == "large":
            _programs.append((_current[0], kwargs.get("fun_name", "?"), duration))
    elif name in ("jaxpr_trace_duration", "jaxpr_to_mlir_module_duration"):
        record["trace_lower"] += duration


def _on_event(event: str, **kwargs) -> None:
    if event.endswith("/cache_hits"):
        _totals[_current[0]]["cache_hits"] += 1


def pytest_configure(config) -> None:
    import jax

    jax.monitoring.register_event_duration_secs_listener(_on_duration)
    jax.monitoring.register_event_listener(_on_event)


def pytest_runtest_protocol(item, nextitem):
    _current[0] = item.nodeid
    _totals[item.nodeid]["start"] = time.perf_counter()


def pytest_runtest_logfinish(nodeid, location) -> None:
    record = _totals[nodeid]
    record["wall"] += time.perf_counter() - record.pop("start", time.perf_counter())


def pytest_sessionfinish(session) -> None:
    folder = os.environ.get(FOLDER_VARIABLE, "suite-profile")
    os.makedirs(folder, exist_ok=True)
    worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
    with open(os.path.join(folder, f"{worker}.tsv"), "w") as f:
        for test, record in _totals.items():
            for key, value in record.items():
                f.write(f"{test}\t{key}\t{value:.3f}\n")
    with open(os.path.join(folder, f"{worker}.programs"), "w") as f:
        for test, name, seconds in _programs:
            f.write(f"{test}\t{name}\t{seconds:.3f}\n")


COLUMNS = ("wall", "compile_large", "count_large", "compile_small", "count_small", "trace_lower", "cache_hits")


def read(folder: str) -> dict[str, dict[str, float]]:
    """Test id -> column -> value, summed over the workers' files in ``folder``."""
    out: dict = collections.defaultdict(lambda: dict.fromkeys(COLUMNS, 0.0))
    for path in glob.glob(os.path.join(folder, "*.tsv")):
        with open(path) as f:
            for line in f:
                test, key, value = line.rstrip("\n").split("\t")
                if key in COLUMNS:
                    out[test][key] += float(value)
    return dict(out)


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    folder = argv[0] if argv else os.environ.get(FOLDER_VARIABLE, "suite-profile")
    tests = read(folder)
    if not tests:
        raise SystemExit(f"no profile in {folder}: run python -m pytest -p benchmarks.suite_profile first")
    total = {c: sum(t[c] for t in tests.values()) for c in COLUMNS}
    print(
        f"{len(tests)} entries; worker-seconds in tests {total['wall']:.0f}: compile {total['compile_large']:.0f} "
        f"in {total['count_large']:.0f} programs of >= {_LARGE:g} s and {total['compile_small']:.0f} in "
        f"{total['count_small']:.0f} smaller ones, tracing and lowering {total['trace_lower']:.0f}, the rest "
        f"{total['wall'] - total['compile_large'] - total['compile_small'] - total['trace_lower']:.0f}; "
        f"{total['cache_hits']:.0f} compilations from the persistent cache\n"
    )
    print("| test | wall (s) | large compiles (s, count) | small compiles (s, count) | trace + lower (s) |")
    print("|---|---|---|---|---|")
    for name, t in sorted(tests.items(), key=lambda kv: -kv[1]["wall"])[:40]:
        print(
            f"| {name} | {t['wall']:.1f} | {t['compile_large']:.1f}, {t['count_large']:.0f} | "
            f"{t['compile_small']:.1f}, {t['count_small']:.0f} | {t['trace_lower']:.1f} |"
        )
    programs = read_programs(folder)
    if programs:
        print("\n| large program (function name) | compilations | seconds | test files |")
        print("|---|---|---|---|")
        for name, (count, seconds, files) in sorted(programs.items(), key=lambda kv: -kv[1][1])[:25]:
            print(f"| {name} | {count} | {seconds:.1f} | {', '.join(sorted(files))} |")


def read_programs(folder: str) -> dict[str, tuple[int, float, set]]:
    """Function name -> (large compilations, their seconds, the test files that compiled it)."""
    count: dict = collections.Counter()
    seconds: dict = collections.defaultdict(float)
    files: dict = collections.defaultdict(set)
    for path in glob.glob(os.path.join(folder, "*.programs")):
        with open(path) as f:
            for line in f:
                test, name, value = line.rstrip("\n").split("\t")
                count[name] += 1
                seconds[name] += float(value)
                files[name].add(test.split("::")[0])
    return {name: (count[name], seconds[name], files[name]) for name in count}


if __name__ == "__main__":
    main()
