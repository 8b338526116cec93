"""Experiments that reproduce the README's results (see experiments/README.md)."""

import argparse


def positive_int(text: str) -> int:
    """An ``argparse`` type: an integer ``>= 1``."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value
