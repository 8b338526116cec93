"""A compact DreamerV3 baseline (Hafner et al., 2023) for the task protocol of ``embrl_jax.task``.

Modules: ``ops`` (symlog, twohot, categorical latents, KL balancing,
lambda-returns, return normalization), ``optim`` (the official optimizer as
an ``optax.GradientTransformation``), ``networks`` (RSSM, encoder, heads,
actor, critic as pure functions of parameter dicts), ``agent`` (losses and
the update), ``trainer`` (``make_dreamer_trainer``: the whole loop as one
jittable, vmappable function) and ``config`` (``DreamerConfig``, our small
preset, and ``tiny_config`` for tests).
"""

from embrl_jax.dreamer.agent import (
    AgentState,
    LossInfo,
    Steps,
    WorldModelInfo,
    agent_init,
    loss_fn,
    open_loop_rewards,
    steps_from_episodes,
    update,
    world_model_loss,
)
from embrl_jax.dreamer.config import DreamerConfig, tiny_config
from embrl_jax.dreamer.ops import (
    PercentileNorm,
    kl_balance_losses,
    lambda_return,
    percentile_norm_init,
    percentile_norm_stats,
    percentile_norm_update,
    symexp,
    symexp_bins,
    symlog,
    twohot_encode,
    twohot_loss,
    twohot_mean,
)
from embrl_jax.dreamer.optim import DreamerOptState, dreamer_optimizer
from embrl_jax.dreamer.trainer import (
    DreamerState,
    DreamerTrainer,
    Episode,
    make_dreamer_trainer,
    actor_policy,
    rssm_filter,
    run_episode,
    sample_episodes,
    sample_steps,
    sampler,
)

__all__ = [
    "AgentState",
    "DreamerConfig",
    "DreamerOptState",
    "DreamerState",
    "DreamerTrainer",
    "Episode",
    "LossInfo",
    "PercentileNorm",
    "Steps",
    "WorldModelInfo",
    "agent_init",
    "dreamer_optimizer",
    "kl_balance_losses",
    "lambda_return",
    "loss_fn",
    "make_dreamer_trainer",
    "open_loop_rewards",
    "percentile_norm_init",
    "percentile_norm_stats",
    "percentile_norm_update",
    "actor_policy",
    "rssm_filter",
    "run_episode",
    "sample_episodes",
    "sample_steps",
    "sampler",
    "steps_from_episodes",
    "symexp",
    "symexp_bins",
    "symlog",
    "tiny_config",
    "twohot_encode",
    "twohot_loss",
    "twohot_mean",
    "update",
    "world_model_loss",
]
