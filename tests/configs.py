"""Shared test configurations: the smallest ``TrainConfig`` that runs every part of Algorithm 1, and its flags."""

from embrl_jax.cli import flags
from embrl_jax.train import TrainConfig

# TINY: two outer steps on 2 trajectories, 16 particles and 8-unit networks; compiles and runs in
# seconds and learns nothing. Tests of the loop's mechanics (shapes, determinism, resume, flags) use
# it. It is defined with the fixed-seed fingerprint of every method (experiments/fingerprint.py).
from experiments.fingerprint import TINY


def changed_settings(config: TrainConfig = TINY) -> list[tuple]:
    """``(flags setting, formatted value)`` where ``config`` differs from the default (method, outer steps left out)."""
    changed = []
    for s in flags.settings():
        value = config
        for part in s.path:
            value = getattr(value, part)
        if s.path not in (("method",), ("num_outer_steps",), ("em", "estimator")) and value != s.default:
            changed.append((s, flags.format_value(value)))
    return changed


def tiny_argv(config: TrainConfig = TINY) -> list[str]:
    """Flags that turn the default TrainConfig into ``config`` (method and outer steps left out)."""
    return [part for s, value in changed_settings(config) for part in (s.flag, value)]
