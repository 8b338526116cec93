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


def names() -> tuple[str, ...]:
    """The registered task names, in registration order."""
    return tuple(_REGISTRY)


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
    if name not in _REGISTRY:
        raise ValueError(f"unknown task {name!r}; known tasks: {', '.join(names())}")
    cls = _REGISTRY[name]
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
    "make",
    "names",
]
