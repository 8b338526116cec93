"""DreamerV3's networks as pure functions of parameter dicts.

Every layer is ``Linear -> RMSNorm -> SiLU``; weights are drawn from a normal
truncated at two standard deviations and scaled to unit variance per fan-in
(``1.1368 / sqrt(fan_in)``), times the layer's output scale; biases start at
zero. Output layers of the reward head and critic have output scale 0 (they
start by predicting 0), the policy's 0.01. The parameters are nested dicts of
arrays (a pytree orbax can store); ``init_params`` builds all of them:

* ``enc``: ``symlog(o)`` -> MLP -> tokens;
* ``rssm``: the block-GRU core, the posterior (``deter, tokens -> logits``)
  and the prior (``deter -> logits``), latents ``(S, C)``;
* ``dec``, ``rew``, ``con``: heads on the feature ``[deter, flat(stoch)]``
  (symlog-MSE mean, twohot logits, Bernoulli logit);
* ``pol``, ``val``: the actor (raw mean and std, see ``ops.bounded_normal``)
  and the critic (twohot logits).

The RSSM core follows the official one: ``deter``, ``stoch`` and the action
(divided by ``max(1, |a|)``) are each embedded by a layer of ``hidden``
units; the embedding is appended to each of ``G = blocks`` slices of
``deter``; a block-diagonal layer (``G`` blocks) and a block-diagonal GRU
update with gates ``r = sigmoid``, ``c = tanh(r * c)``,
``u = sigmoid(u - 1)`` give ``deter' = u c + (1 - u) deter``.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from embrl_jax.dreamer import ops
from embrl_jax.dreamer.config import DreamerConfig

Params = dict[str, Any]
_NORM_EPS = 1e-4
_TRUNC_SCALE = 1.1368  # the standard deviation of N(0, 1) truncated to [-2, 2] is 1 / 1.1368


class Latent(NamedTuple):
    """An RSSM state; leading axes ``(...)`` of any shape."""

    deter: jax.Array  # (..., D) the deterministic (GRU) state
    stoch: jax.Array  # (..., S, C) one-hot samples of the categorical latents


def _linear_init(key: jax.Array, fan_in: int, units: int, outscale: float = 1.0) -> Params:
    kernel = jax.random.truncated_normal(key, -2.0, 2.0, (fan_in, units))
    return {"kernel": kernel * (_TRUNC_SCALE / fan_in**0.5 * outscale), "bias": jnp.zeros(units)}


def _bias(bias: jax.Array, x: jax.Array) -> jax.Array:
    return bias.reshape((1,) * (x.ndim - 1) + bias.shape)


def _linear(params: Params, x: jax.Array) -> jax.Array:
    x = x @ params["kernel"]
    return x + _bias(params["bias"], x)


def _block_linear_init(key: jax.Array, fan_in: int, units: int, blocks: int) -> Params:
    # The official initializer's fan-in of a (G, I/G, O/G) kernel is I.
    shape = (blocks, fan_in // blocks, units // blocks)
    kernel = jax.random.truncated_normal(key, -2.0, 2.0, shape)
    return {"kernel": kernel * (_TRUNC_SCALE / fan_in**0.5), "bias": jnp.zeros(units)}


def _block_linear(params: Params, x: jax.Array) -> jax.Array:
    """Block-diagonal ``(..., G I) -> (..., G O)``: block ``g`` of the input feeds block ``g`` of the output."""
    blocks, size_in, size_out = params["kernel"].shape
    x = x.reshape(x.shape[:-1] + (blocks, size_in))
    x = jnp.einsum("...gi,gio->...go", x, params["kernel"])
    x = x.reshape(x.shape[:-2] + (blocks * size_out,))
    return x + _bias(params["bias"], x)


def _layer_init(key: jax.Array, fan_in: int, units: int) -> Params:
    return {"linear": _linear_init(key, fan_in, units), "scale": jnp.ones(units)}


def rms_norm(x: jax.Array, scale: jax.Array) -> jax.Array:
    """``x / sqrt(mean(x^2) + 1e-4) * scale`` over the last axis."""
    return x * jax.lax.rsqrt(jnp.mean(x**2, -1, keepdims=True) + _NORM_EPS) * _bias(scale, x)


def _layer(params: Params, x: jax.Array) -> jax.Array:
    return jax.nn.silu(rms_norm(_linear(params["linear"], x), params["scale"]))


def _mlp_init(key: jax.Array, fan_in: int, units: int, layers: int) -> Params:
    keys = jax.random.split(key, layers)
    return {f"layer{i}": _layer_init(keys[i], fan_in if i == 0 else units, units) for i in range(layers)}


def _mlp(params: Params, x: jax.Array) -> jax.Array:
    for i in range(len(params)):
        x = _layer(params[f"layer{i}"], x)
    return x


def _head_init(key: jax.Array, fan_in: int, units: int, layers: int, outputs: int, outscale: float) -> Params:
    key_mlp, key_out = jax.random.split(key)
    return {"mlp": _mlp_init(key_mlp, fan_in, units, layers), "out": _linear_init(key_out, units, outputs, outscale)}


def _head(params: Params, x: jax.Array) -> jax.Array:
    return _linear(params["out"], _mlp(params["mlp"], x))


def feature_size(config: DreamerConfig) -> int:
    """``D + S C``, the size of ``features``."""
    return config.deter + config.stoch * config.classes


def init_params(key: jax.Array, config: DreamerConfig, obs_dim: int, action_dim: int) -> Params:
    """All parameters of the world model, actor and critic.

    Args:
      key: PRNG key.
      config: the sizes.
      obs_dim: ``O``.
      action_dim: ``A``.

    Returns:
      a nested dict with the entries ``enc, rssm, dec, rew, con, pol, val``.
    """
    c = config
    keys = iter(jax.random.split(key, 16))
    feat = feature_size(c)
    latent = c.stoch * c.classes
    rssm = {
        "in_deter": _layer_init(next(keys), c.deter, c.hidden),
        "in_stoch": _layer_init(next(keys), latent, c.hidden),
        "in_action": _layer_init(next(keys), action_dim, c.hidden),
        "hid": {
            "linear": _block_linear_init(next(keys), c.deter + c.blocks * 3 * c.hidden, c.deter, c.blocks),
            "scale": jnp.ones(c.deter),
        },
        "gru": _block_linear_init(next(keys), c.deter, 3 * c.deter, c.blocks),
        "obs": _layer_init(next(keys), c.deter + c.units, c.hidden),
        "obs_logits": _linear_init(next(keys), c.hidden, latent),
        "prior": _mlp_init(next(keys), c.deter, c.hidden, 2),
        "prior_logits": _linear_init(next(keys), c.hidden, latent),
    }
    key_mean, key_std = jax.random.split(next(keys))
    return {
        "enc": _mlp_init(next(keys), obs_dim, c.units, c.encoder_layers),
        "rssm": rssm,
        "dec": _head_init(next(keys), feat, c.units, c.decoder_layers, obs_dim, 1.0),
        "rew": _head_init(next(keys), feat, c.units, c.reward_layers, c.bins, 0.0),
        "con": _head_init(next(keys), feat, c.units, c.cont_layers, 1, 1.0),
        "pol": {
            "mlp": _mlp_init(next(keys), feat, c.units, c.policy_layers),
            "mean": _linear_init(key_mean, c.units, action_dim, c.policy_outscale),
            "std": _linear_init(key_std, c.units, action_dim, c.policy_outscale),
        },
        "val": _head_init(next(keys), feat, c.units, c.value_layers, c.bins, 0.0),
    }


def encode(params: Params, observation: jax.Array) -> jax.Array:
    """Tokens of observations: ``MLP(symlog(o))``; ``(..., O) -> (..., units)``.

    Missing entries (NaN) enter as 0.
    """
    observation = jnp.where(jnp.isnan(observation), 0.0, observation)
    return _mlp(params["enc"], ops.symlog(observation))


def features(latent: Latent) -> jax.Array:
    """``[deter, flat(stoch)]``; ``(..., D + S C)``."""
    stoch = latent.stoch.reshape(latent.stoch.shape[:-2] + (-1,))
    return jnp.concatenate([latent.deter, stoch], -1)


def initial_latent(config: DreamerConfig, batch_shape: tuple[int, ...] = ()) -> Latent:
    """The zero state ``(deter 0, stoch 0)`` the RSSM starts episodes from."""
    return Latent(
        jnp.zeros(batch_shape + (config.deter,)), jnp.zeros(batch_shape + (config.stoch, config.classes))
    )


def _core(params: Params, latent: Latent, action: jax.Array) -> jax.Array:
    """The block-GRU step ``deter' = GRU(deter, stoch, a)``; ``(..., D)``."""
    p = params["rssm"]
    deter = latent.deter
    blocks = p["gru"]["kernel"].shape[0]
    stoch = latent.stoch.reshape(latent.stoch.shape[:-2] + (-1,))
    action = action / ops.sg(jnp.maximum(1.0, jnp.abs(action)))
    embed = jnp.concatenate(
        [_layer(p["in_deter"], deter), _layer(p["in_stoch"], stoch), _layer(p["in_action"], action)], -1
    )
    batch = deter.shape[:-1]
    embed = jnp.broadcast_to(embed[..., None, :], batch + (blocks, embed.shape[-1]))
    grouped = deter.reshape(batch + (blocks, -1))
    x = jnp.concatenate([grouped, embed], -1).reshape(batch + (-1,))
    x = jax.nn.silu(rms_norm(_block_linear(p["hid"]["linear"], x), p["hid"]["scale"]))
    gates = _block_linear(p["gru"], x).reshape(batch + (blocks, -1))
    reset, cand, update = [g.reshape(batch + (-1,)) for g in jnp.split(gates, 3, -1)]
    reset = jax.nn.sigmoid(reset)
    cand = jnp.tanh(reset * cand)
    update = jax.nn.sigmoid(update - 1.0)
    return update * cand + (1.0 - update) * deter


def _logits(params: Params, x: jax.Array, config: DreamerConfig) -> jax.Array:
    x = _linear(params, x)
    return x.reshape(x.shape[:-1] + (config.stoch, config.classes))


def prior_logits(params: Params, deter: jax.Array, config: DreamerConfig) -> jax.Array:
    """The prior's logits ``p(z | deter)``; ``(..., D) -> (..., S, C)``."""
    return _logits(params["rssm"]["prior_logits"], _mlp(params["rssm"]["prior"], deter), config)


def observe_step(
    key: jax.Array,
    params: Params,
    latent: Latent,
    action: jax.Array,
    tokens: jax.Array,
    is_first: jax.Array,
    config: DreamerConfig,
) -> tuple[Latent, jax.Array]:
    """One filter step: ``deter' = GRU(latent, a)``, ``z' ~ q(z | deter', tokens)``.

    Where ``is_first`` the previous state and action are replaced by zeros,
    so that the state restarts inside a sequence.

    Args:
      key: PRNG key of the sample.
      params: all parameters.
      latent: the previous state, leading axes ``(...)``.
      action: ``(..., A)`` the previous action.
      tokens: ``(..., units)`` the encoded observation.
      is_first: ``(...)`` bool.
      config: the sizes.

    Returns:
      ``(latent', posterior logits (..., S, C))``; ``stoch`` is a
      straight-through one-hot sample of the unimix posterior.
    """
    keep = ~is_first
    latent = Latent(latent.deter * keep[..., None], latent.stoch * keep[..., None, None])
    action = action * keep[..., None]
    deter = _core(params, latent, action)
    x = _layer(params["rssm"]["obs"], jnp.concatenate([deter, tokens], -1))
    logits = _logits(params["rssm"]["obs_logits"], x, config)
    stoch = ops.sample_onehot(key, ops.unimix_logits(logits, config.unimix))
    return Latent(deter, stoch), logits


def imagine_step(
    key: jax.Array, params: Params, latent: Latent, action: jax.Array, config: DreamerConfig
) -> tuple[Latent, jax.Array]:
    """One prior step: ``deter' = GRU(latent, a)``, ``z' ~ p(z | deter')``; returns ``(latent', prior logits)``."""
    deter = _core(params, latent, action)
    logits = prior_logits(params, deter, config)
    stoch = ops.sample_onehot(key, ops.unimix_logits(logits, config.unimix))
    return Latent(deter, stoch), logits


def decode(params: Params, feat: jax.Array) -> jax.Array:
    """The decoder's prediction of ``symlog(o)``; ``(..., F) -> (..., O)``."""
    return _head(params["dec"], feat)


def reward_logits(params: Params, feat: jax.Array) -> jax.Array:
    """Twohot logits of the reward received on arriving at the state; ``(..., F) -> (..., K)``."""
    return _head(params["rew"], feat)


def cont_logit(params: Params, feat: jax.Array) -> jax.Array:
    """Bernoulli logit of continuing (times the discount); ``(..., F) -> (...)``."""
    return _head(params["con"], feat)[..., 0]


def value_logits(value_params: Params, feat: jax.Array) -> jax.Array:
    """Twohot logits of the critic; ``value_params`` is ``params["val"]`` or its slow copy."""
    return _head(value_params, feat)


def policy_dist(params: Params, feat: jax.Array, config: DreamerConfig) -> tuple[jax.Array, jax.Array]:
    """The actor's ``(mean, std)``, each ``(..., A)``, in the normalized action space ``[-1, 1]``."""
    p = params["pol"]
    x = _mlp(p["mlp"], feat)
    return ops.bounded_normal(_linear(p["mean"], x), _linear(p["std"], x), config.min_std, config.max_std)
