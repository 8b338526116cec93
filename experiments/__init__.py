"""Experiments that reproduce the README's results (see experiments/README.md)."""

import argparse
import dataclasses
import os
import subprocess
import sys


def positive_int(text: str) -> int:
    """An ``argparse`` type: an integer ``>= 1``."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def commit() -> str | None:
    """``git describe --always --dirty`` of the code that runs, or None outside a git checkout."""
    here = os.path.dirname(os.path.abspath(__file__))
    try:
        done = subprocess.run(["git", "describe", "--always", "--dirty"], cwd=here, capture_output=True, text=True)
    except OSError:
        return None
    return (done.stdout.strip() or None) if done.returncode == 0 else None


def command_line(script: str, argv: list[str] | None = None) -> str:
    """The command as run, for a results folder's record: ``python -m experiments.<script>`` and its arguments.

    ``argv``: the arguments (``sys.argv[1:]`` when None).
    """
    return " ".join([f"python -m experiments.{script}", *(sys.argv[1:] if argv is None else argv)])


def parse_settings(pairs: list[str]) -> dict:
    """``--set`` values, ``["em.m_step_samples=8", ...]`` -> ``{"em.m_step_samples": 8}``, typed by the fields' annotations.

    The names are the ``TrainConfig`` settings of ``embrl train``'s flags
    (``method`` and ``em.estimator`` excepted: the method sets them). Exits
    with a message naming the pair when a name is unknown or a value does
    not parse.
    """
    from embrl_jax.cli import flags

    hints, out = {".".join(s.path): s.hint for s in flags.settings()}, {}
    for pair in pairs:
        name, sep, text = pair.partition("=")
        if not sep or name not in hints or name in ("method", "em.estimator"):
            raise SystemExit(f"--set {pair!r}: expected FIELD=VALUE with a TrainConfig field such as em.m_step_samples")
        try:
            out[name] = flags.parse_value(text, hints[name])
        except ValueError as err:
            raise SystemExit(f"--set {pair!r}: {err}") from None
    return out


def with_settings(config, settings: dict, context: str = "--set"):
    """``config`` (a ``TrainConfig``) with ``settings`` (``{"batch_size": 8, "em.weight_decay": 3.0}``) replaced.

    A dotted name changes a field of the nested config (``em``, ``ppo``,
    ``dreamer``). Exits with ``context`` and the config's own message when a
    value is invalid.
    """
    top = {k: v for k, v in settings.items() if "." not in k}
    try:
        nested = {}
        for name in {k.split(".")[0] for k in settings if "." in k}:
            inner = {k.split(".", 1)[1]: v for k, v in settings.items() if k.startswith(name + ".")}
            nested[name] = dataclasses.replace(getattr(config, name), **inner)
        return dataclasses.replace(config, **top, **nested)
    except ValueError as err:
        raise SystemExit(f"{context}: {err}") from None
