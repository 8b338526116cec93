"""DreamerV3's losses and its update: world model, imagination, actor-critic, replay value.

One update minimizes, with one optimizer over all parameters (as the
official agent does; stop-gradients keep the parts apart)::

    rec + rew + con + dyn + 0.1 rep              (world model, on replayed sequences)
    + policy + value                             (on imagined trajectories)
    + 0.3 repval                                 (critic on the replayed sequences)

Data come as ``Steps``: step ``t`` of a sequence holds the observation
``o_t``, the action taken *before* it (``prev_action``, zero at an episode's
start) and the reward received on arriving at it (``r_{t-1}`` in ``docs/design.md``'s
convention, zero at the start), plus ``is_first``/``is_last``/``is_terminal``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from embrl_jax.dreamer import networks as nets
from embrl_jax.dreamer import ops
from embrl_jax.dreamer.config import DreamerConfig
from embrl_jax.dreamer.optim import dreamer_optimizer

sg = jax.lax.stop_gradient


class Steps(NamedTuple):
    """A batch of replayed sequences (``B`` sequences of ``L`` steps)."""

    observation: jax.Array  # (B, L, O) o_t
    prev_action: jax.Array  # (B, L, A) a_{t-1} in [-1, 1] (ignored where is_first)
    reward: jax.Array  # (B, L) reward on arriving at step t
    is_first: jax.Array  # (B, L) bool, the state restarts here
    is_last: jax.Array  # (B, L) bool, the episode ends here (truncation or termination)
    is_terminal: jax.Array  # (B, L) bool, the episode terminates here


class LossInfo(NamedTuple):
    """Diagnostics of one loss evaluation (scalars, batch means; world-model terms as ``WorldModelInfo``)."""

    world_model_loss: jax.Array  # scaled rec + rew + con + dyn + rep
    rec: jax.Array
    rew: jax.Array
    con: jax.Array
    dyn: jax.Array
    rep: jax.Array
    policy: jax.Array
    value: jax.Array
    repval: jax.Array
    imagined_return: jax.Array  # mean lambda-return R_0 from the imagination starts
    entropy: jax.Array  # mean policy entropy on imagined states
    policy_std: jax.Array  # the policy's mean standard deviation on imagined states


class AgentState(NamedTuple):
    """The learned parts of DreamerV3."""

    params: nets.Params  # all networks (see ``networks.init_params``)
    slow_value: nets.Params  # EMA copy of params["val"] (the slow critic)
    opt_state: optax.OptState
    retnorm: ops.PercentileNorm


def observe(
    key: jax.Array, params: nets.Params, steps: Steps, config: DreamerConfig
) -> tuple[nets.Latent, jax.Array, jax.Array]:
    """Runs the filter (posterior) over replayed sequences from the zero state.

    Returns:
      ``(latents (B, L, ...), posterior logits (B, L, S, C), tokens (B, L, units))``.
    """
    tokens = nets.encode(params, steps.observation)
    batch = steps.observation.shape[0]
    length = steps.observation.shape[1]

    def _step(latent, inputs):
        """One posterior step at time t (time-major inputs)."""
        key_t, action, token, first = inputs
        latent, logits = nets.observe_step(key_t, params, latent, action, token, first, config)
        return latent, (latent, logits)

    swap = lambda x: jnp.swapaxes(x, 0, 1)  # noqa: E731
    xs = (
        jax.random.split(key, length),
        swap(steps.prev_action),
        swap(tokens),
        swap(steps.is_first),
    )
    _, (latents, logits) = jax.lax.scan(_step, nets.initial_latent(config, (batch,)), xs)
    return jax.tree.map(swap, latents), swap(logits), tokens


class WorldModelInfo(NamedTuple):
    """The world model's loss terms (scalars, batch means, unscaled except the total)."""

    world_model_loss: jax.Array  # scaled rec + rew + con + dyn + rep
    rec: jax.Array
    rew: jax.Array
    con: jax.Array
    dyn: jax.Array
    rep: jax.Array


def world_model_loss(
    params: nets.Params, key: jax.Array, steps: Steps, config: DreamerConfig
) -> tuple[jax.Array, tuple[nets.Latent, WorldModelInfo]]:
    """The world model's loss ``rec + rew + con + dyn + 0.1 rep`` (batch means).

    Per step: ``rec = sum_o (dec - symlog(o))^2`` (NaN entries of ``o``
    excluded), ``rew`` the twohot cross-entropy of the reward, ``con`` the
    Bernoulli log-loss of ``(1 - is_terminal)(1 - 1/horizon)``, ``dyn`` and
    ``rep`` from ``ops.kl_balance_losses``; every head sees the posterior
    feature with gradients into the RSSM.

    Args:
      params: all parameters.
      key: PRNG key of the posterior samples.
      steps: the batch ``(B, L)``.
      config: settings.

    Returns:
      ``(loss (), (posterior latents (B, L, ...), WorldModelInfo))``.
    """
    c = config
    bins = ops.symexp_bins(c.bins)
    latents, post_logits, _ = observe(key, params, steps, c)
    feat = nets.features(latents)
    prior = nets.prior_logits(params, latents.deter, c)
    dyn, rep = ops.kl_balance_losses(post_logits, prior, c.free_nats, c.unimix)
    target = ops.symlog(steps.observation)
    seen = ~jnp.isnan(target)
    err = jnp.where(seen, nets.decode(params, feat) - jnp.where(seen, target, 0.0), 0.0)
    rec = jnp.sum(err**2, -1)
    rew = ops.twohot_loss(nets.reward_logits(params, feat), steps.reward, bins)
    con_target = (1.0 - steps.is_terminal.astype(feat.dtype)) * c.discount
    con_logit = nets.cont_logit(params, feat)
    con = -(con_target * jax.nn.log_sigmoid(con_logit) + (1.0 - con_target) * jax.nn.log_sigmoid(-con_logit))
    loss = (
        c.scale_rec * rec.mean()
        + c.scale_rew * rew.mean()
        + c.scale_con * con.mean()
        + c.scale_dyn * dyn.mean()
        + c.scale_rep * rep.mean()
    )
    info = WorldModelInfo(loss, rec.mean(), rew.mean(), con.mean(), dyn.mean(), rep.mean())
    return loss, (latents, info)


def open_loop_rewards(
    key: jax.Array, params: nets.Params, steps: Steps, context: int, config: DreamerConfig
) -> jax.Array:
    """Rewards predicted open loop: filter ``context`` steps, then run the prior on the recorded actions.

    Args:
      key: PRNG key.
      params: all parameters.
      steps: ``(B, L)`` sequences; ``steps.prev_action[:, t]`` is the action leading to step ``t``.
      context: ``1 <= context < L`` observed steps.
      config: settings.

    Returns:
      ``(B, L - context)`` predicted rewards (twohot means) for steps ``context..L-1``.
    """
    key_obs, key_img = jax.random.split(key)
    head = jax.tree.map(lambda x: x[:, :context], steps)
    latents, _, _ = observe(key_obs, params, head, config)
    last = jax.tree.map(lambda x: x[:, -1], latents)
    actions = jnp.swapaxes(steps.prev_action[:, context:], 0, 1)

    def _step(latent, inputs):
        """A prior step on the recorded action."""
        key_t, action = inputs
        latent, _ = nets.imagine_step(key_t, params, latent, action, config)
        return latent, latent

    keys = jax.random.split(key_img, actions.shape[0])
    _, imagined = jax.lax.scan(_step, last, (keys, actions))
    feat = nets.features(imagined)
    rewards = ops.twohot_mean(nets.reward_logits(params, feat), ops.symexp_bins(config.bins))
    return jnp.swapaxes(rewards, 0, 1)



def imagine(
    key: jax.Array, params: nets.Params, start: nets.Latent, horizon: int, config: DreamerConfig
) -> tuple[nets.Latent, jax.Array]:
    """Rolls the prior forward under the actor from ``N`` start states.

    The actor sees stop-gradient features; its actions are sampled.

    Args:
      key: PRNG key.
      params: all parameters.
      start: ``(N, ...)`` start states.
      horizon: ``H`` imagined steps.
      config: the sizes.

    Returns:
      ``(latents (N, H+1, ...), actions (N, H+1, A))``: the start state
      followed by ``H`` imagined ones, and the action taken in each (the last
      one is sampled but not executed).
    """

    def _act(key_a, latent):
        mean, std = nets.policy_dist(params, sg(nets.features(latent)), config)
        return mean + std * jax.random.normal(key_a, mean.shape, mean.dtype)

    def _step(latent, key_t):
        """Acts in ``latent`` and steps the prior."""
        key_act, key_dyn = jax.random.split(key_t)
        action = _act(key_act, latent)
        nxt, _ = nets.imagine_step(key_dyn, params, latent, action, config)
        return nxt, (nxt, action)

    key_steps, key_last = jax.random.split(key)
    last, (latents, actions) = jax.lax.scan(_step, start, jax.random.split(key_steps, horizon))
    last_action = _act(key_last, last)
    swap = lambda x: jnp.swapaxes(x, 0, 1)  # noqa: E731
    latents = jax.tree.map(lambda s, x: jnp.concatenate([s[:, None], swap(x)], 1), start, latents)
    actions = jnp.concatenate([swap(actions), last_action[:, None]], 1)
    return latents, actions


def loss_fn(
    params: nets.Params,
    slow_value: nets.Params,
    retnorm: ops.PercentileNorm,
    key: jax.Array,
    steps: Steps,
    config: DreamerConfig,
) -> tuple[jax.Array, tuple[ops.PercentileNorm, LossInfo]]:
    """The total DreamerV3 loss on one batch and the updated return normalizer.

    World model: ``world_model_loss``.

    Actor-critic: from every posterior state (stop-gradient) the actor
    imagines ``H = imag_length`` steps; with predicted rewards ``r``,
    continuation ``c`` and critic ``v`` the returns are
    ``R = lambda_return(0, 1 - c, r, v, 1, lambda)`` (the discount lives in
    ``c``), weights ``w = cumprod(c)``, advantages ``(R - v) / max(1, P95 - P5)``
    (EMAs of percentiles of ``R``). ``policy = -w (log pi(a) sg(adv) + actent
    H[pi])`` (REINFORCE, as the official agent for every action space),
    ``value = w (CE(v, sg(R)) + slowreg CE(v, sg(v_slow)))``.

    Replay value: on the replayed sequence, returns
    ``lambda_return(is_last, is_terminal, reward, R_0, 1 - 1/horizon, lambda)``
    bootstrapped from each step's imagined ``R_0`` train the critic (with
    gradients into the world model), weighted by ``1 - is_last``.

    Args:
      params: all parameters (differentiated).
      slow_value: the slow critic's parameters.
      retnorm: the return normalizer before this batch.
      key: PRNG key.
      steps: the batch ``(B, L)``.
      config: settings.

    Returns:
      ``(loss (), (retnorm', LossInfo))``.
    """
    c = config
    bins = ops.symexp_bins(c.bins)
    key_obs, key_img = jax.random.split(key)
    batch, length = steps.reward.shape
    wm_loss, (latents, wm_info) = world_model_loss(params, key_obs, steps, c)
    feat = nets.features(latents)

    # Imagination from every posterior state.
    start = jax.tree.map(lambda x: sg(x.reshape((batch * length,) + x.shape[2:])), latents)
    img_latents, img_actions = imagine(key_img, params, start, c.imag_length, c)
    img_feat = sg(nets.features(img_latents))
    img_rew = ops.twohot_mean(nets.reward_logits(params, img_feat), bins)
    img_con = jax.nn.sigmoid(nets.cont_logit(params, img_feat))
    val_logits = nets.value_logits(params["val"], img_feat)
    val = ops.twohot_mean(val_logits, bins)
    slow_val = ops.twohot_mean(nets.value_logits(slow_value, img_feat), bins)
    weight = sg(jnp.cumprod(img_con, 1))[:, :-1]
    ret = ops.lambda_return(jnp.zeros_like(img_con), 1.0 - img_con, img_rew, val, 1.0, c.lam)
    retnorm = ops.percentile_norm_update(retnorm, ret, c.retnorm_rate, c.perc_low, c.perc_high)
    _, scale = ops.percentile_norm_stats(retnorm, c.retnorm_limit)
    adv = sg((ret - val[:, :-1]) / scale)
    mean, std = nets.policy_dist(params, img_feat, c)
    logpi = ops.normal_log_prob(sg(img_actions), mean, std)[:, :-1]
    entropy = ops.normal_entropy(std)[:, :-1]
    policy = -weight * (logpi * adv + c.actent * entropy)
    value = weight * (
        ops.twohot_loss(val_logits[:, :-1], sg(ret), bins)
        + c.slowreg * ops.twohot_loss(val_logits[:, :-1], sg(slow_val[:, :-1]), bins)
    )

    # Critic on the replayed sequences, bootstrapped from the imagined returns.
    boot = sg(ret[:, 0]).reshape(batch, length)
    rep_logits = nets.value_logits(params["val"], feat)
    rep_slow = ops.twohot_mean(nets.value_logits(slow_value, feat), bins)
    rep_ret = ops.lambda_return(steps.is_last, steps.is_terminal, steps.reward, boot, c.discount, c.lam)
    rep_weight = (1.0 - steps.is_last.astype(feat.dtype))[:, :-1]
    repval = rep_weight * (
        ops.twohot_loss(rep_logits[:, :-1], sg(rep_ret), bins)
        + c.slowreg * ops.twohot_loss(rep_logits[:, :-1], sg(rep_slow[:, :-1]), bins)
    )

    loss = wm_loss + c.scale_policy * policy.mean() + c.scale_value * value.mean() + c.scale_repval * repval.mean()
    info = LossInfo(
        **wm_info._asdict(),
        policy=policy.mean(),
        value=value.mean(),
        repval=repval.mean(),
        imagined_return=ret[:, 0].mean(),
        entropy=entropy.mean(),
        policy_std=std[:, :-1].mean(),
    )
    return loss, (retnorm, info)


def make_optimizer(config: DreamerConfig) -> optax.GradientTransformation:
    """``optim.dreamer_optimizer`` with the config's settings."""
    return dreamer_optimizer(config.learning_rate, config.agc, config.eps, config.beta1, config.beta2, config.warmup)


def agent_init(key: jax.Array, config: DreamerConfig, obs_dim: int, action_dim: int) -> AgentState:
    """Fresh parameters, the slow critic as their copy, optimizer and normalizer state."""
    params = nets.init_params(key, config, obs_dim, action_dim)
    slow_value = jax.tree.map(jnp.array, params["val"])
    return AgentState(params, slow_value, make_optimizer(config).init(params), ops.percentile_norm_init())


def update(key: jax.Array, state: AgentState, steps: Steps, config: DreamerConfig) -> tuple[AgentState, LossInfo]:
    """One gradient step on ``loss_fn``, then the slow critic's EMA step (rate ``slow_rate``)."""
    grads, (retnorm, info) = jax.grad(loss_fn, has_aux=True)(
        state.params, state.slow_value, state.retnorm, key, steps, config
    )
    updates, opt_state = make_optimizer(config).update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    rate = config.slow_rate
    slow_value = jax.tree.map(lambda fast, slow: rate * fast + (1.0 - rate) * slow, params["val"], state.slow_value)
    return AgentState(params, slow_value, opt_state, retnorm), info


def steps_from_episodes(
    observations: jax.Array, actions: jax.Array, rewards: jax.Array
) -> Steps:
    """Converts episodes in ``docs/design.md``'s layout into ``Steps`` of ``T + 1`` steps each.

    Args:
      observations: ``(..., T+1, O)``.
      actions: ``(..., T, A)`` in ``[-1, 1]``.
      rewards: ``(..., T)``, ``r_t = r(s_t, a_t, s_{t+1})``.

    Returns:
      ``Steps`` with leaves ``(..., T+1, ...)``: ``prev_action`` and
      ``reward`` shifted by one step with a zero first entry; ``is_first``
      at step 0, ``is_last`` at step ``T``, never terminal.
    """
    length = observations.shape[-2]
    pad_action = jnp.zeros(actions.shape[:-2] + (1,) + actions.shape[-1:], actions.dtype)
    pad_reward = jnp.zeros(rewards.shape[:-1] + (1,), rewards.dtype)
    index = np.arange(length)
    flags = jnp.broadcast_to(jnp.asarray(index == 0), rewards.shape[:-1] + (length,))
    last = jnp.broadcast_to(jnp.asarray(index == length - 1), rewards.shape[:-1] + (length,))
    return Steps(
        observation=observations,
        prev_action=jnp.concatenate([pad_action, actions], -2),
        reward=jnp.concatenate([pad_reward, rewards], -1),
        is_first=flags,
        is_last=last,
        is_terminal=jnp.zeros_like(last),
    )
