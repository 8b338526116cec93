"""Shared test configurations: the smallest ``TrainConfig`` that runs every part of Algorithm 1, and its flags."""

from embrl_jax import em, ppo
from embrl_jax.cli import flags
from embrl_jax.train import TrainConfig

# Two outer steps on 2 trajectories, 16 particles and 8-unit networks: compiles and runs in seconds,
# learns nothing. Tests of the loop's mechanics (shapes, determinism, resume, flags) use it.
TINY = TrainConfig(
    num_outer_steps=2,
    trajectories_per_step=2,
    buffer_capacity=4,
    batch_size=2,
    model_steps=1,
    eval_episodes=2,
    execution_particles=16,
    em=em.EMConfig(num_particles=16, num_smoothed=4, em_iterations=1, m_steps=2, hidden=(8, 8)),
    ppo=ppo.PPOConfig(num_envs=4, rollout_length=8, num_updates=2, num_epochs=1, num_minibatches=2, hidden_sizes=(8,)),
)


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
