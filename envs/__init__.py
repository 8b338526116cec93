"""The task suite: true POMDPs as pure JAX step functions.

Each task is a frozen dataclass of its constants implementing
``embrl_jax.task.POMDP``; ``make(name, **overrides)`` builds one with some
constants changed, ``names()`` lists the registered tasks.

>>> import envs
>>> env = envs.make("pendulum", obs_noise=0.5)
>>> env.obs_noise, env.state_dim, env.horizon
(0.5, 2, 100)

``rk4`` and ``body_velocity_step`` are the integrators the tasks share
(public for experiments that rebuild a task's kinematics). The brax adapters
(``envs.brax_interop``) are imported on demand, so this package does not load
brax.
"""

from __future__ import annotations

import dataclasses
import importlib

from envs._base import body_velocity_step, rk4
from envs.diff_drive import DiffDrive
from envs.landmark_nav import LandmarkNav
from envs.lidar_nav import LidarNav
from envs.nonlinear_nav import NonlinearNav
from envs.occluded_cartpole import OccludedCartpole
from envs.pendulum import Pendulum
from envs.two_link_arm import TwoLinkArm

_REGISTRY: dict[str, type] = {
    "pendulum": Pendulum,
    "nonlinear_nav": NonlinearNav,
    "diff_drive": DiffDrive,
    "lidar_nav": LidarNav,
    "two_link_arm": TwoLinkArm,
    "occluded_cartpole": OccludedCartpole,
    "landmark_nav": LandmarkNav,
}


# Tasks built on brax (``envs.brax_interop``, which imports brax when one is made): name -> class path.
_BRAX: dict[str, str] = {
    # brax's inverted pendulum with its velocities hidden; episodes end when the pole falls.
    "brax_inverted_pendulum": "envs.brax_interop:BraxInvertedPendulum",
}


def names() -> tuple[str, ...]:
    """The registered native task names, in registration order (the brax tasks: ``brax_names``)."""
    return tuple(_REGISTRY)


def brax_names() -> tuple[str, ...]:
    """The registered tasks built on brax; ``make`` builds them too (it imports brax then)."""
    return tuple(_BRAX)


def _task_class(name: str) -> type:
    """The task class registered as ``name`` (importing a brax task's module)."""
    if name in _BRAX:
        module, attribute = _BRAX[name].split(":")
        return getattr(importlib.import_module(module), attribute)
    return _REGISTRY[name]


def make(name: str, **overrides):
    """Builds the task ``name`` with some of its constants overridden.

    Args:
      name: one of ``names()``.
      **overrides: new values for fields of the task's dataclass (e.g.
        ``obs_noise=0.5``, ``horizon=20``); validated by the task.

    Returns:
      the task, an immutable object implementing ``embrl_jax.task.POMDP``.

    Raises:
      ValueError: for an unknown name (listing the known ones), an unknown
        override (listing the task's constants) or an invalid value.
    """
    if name not in _REGISTRY and name not in _BRAX:
        raise ValueError(f"unknown task {name!r}; known tasks: {', '.join(names() + brax_names())}")
    cls = _task_class(name)
    fields = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(overrides) - set(fields))
    if unknown:
        raise ValueError(f"unknown override(s) {unknown} for task {name!r}; its constants are: {', '.join(fields)}")
    return cls(**overrides)


__all__ = [
    "body_velocity_step",
    "rk4",
    "DiffDrive",
    "LandmarkNav",
    "LidarNav",
    "NonlinearNav",
    "OccludedCartpole",
    "Pendulum",
    "TwoLinkArm",
    "brax_names",
    "make",
    "names",
]
