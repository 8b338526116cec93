"""Experiments that reproduce the README's results (see experiments/README.md)."""

import argparse
import os
import subprocess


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
