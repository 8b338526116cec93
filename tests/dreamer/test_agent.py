"""The loss: which parameters each term trains (the official stop-gradients)."""

import jax
import pytest
import jax.numpy as jnp
import numpy as np

from embrl_jax.dreamer import agent, networks, ops, tiny_config

_WORLD_MODEL = ("enc", "rssm", "dec", "rew", "con")

pytestmark = pytest.mark.slow  # the full suite runs it; the fast tier (-m 'not slow') does not


def _batch(rng, batch, length, obs_dim, action_dim):
    first = np.zeros((batch, length), bool)
    first[:, 0] = True
    first[0, length // 2] = True
    last = np.roll(first, -1, axis=1)
    return agent.Steps(
        observation=jnp.asarray(rng.normal(size=(batch, length, obs_dim)), jnp.float32),
        prev_action=jnp.asarray(rng.uniform(-1, 1, size=(batch, length, action_dim)), jnp.float32),
        reward=jnp.asarray(rng.normal(size=(batch, length)), jnp.float32),
        is_first=jnp.asarray(first),
        is_last=jnp.asarray(last),
        is_terminal=jnp.zeros((batch, length), bool),
    )


def test_each_loss_term_trains_only_its_parts():
    # Non-zero reward and critic outputs, so that every path carries a gradient.
    config = tiny_config(bins=7)
    key_params, key_loss = jax.random.split(jax.random.PRNGKey(0))
    steps = _batch(np.random.default_rng(0), 2, 5, 2, 1)

    @jax.jit
    def _term_grads(key_params, key_loss):
        params = networks.init_params(key_params, config, 2, 1)
        params["rew"]["out"]["kernel"] = 0.3 * jnp.ones_like(params["rew"]["out"]["kernel"])
        params["val"]["out"]["kernel"] = 0.3 * jnp.ones_like(params["val"]["out"]["kernel"])
        slow = jax.tree.map(lambda x: 0.5 * x, params["val"])

        def _terms(params):
            _, (_, info) = agent.loss_fn(params, slow, ops.percentile_norm_init(), key_loss, steps, config)
            return jnp.stack([info.world_model_loss, info.policy, info.value, info.repval])

        grads = jax.jacrev(_terms)(params)
        # The largest gradient entry of each term (axis 0) in each part.
        largest = lambda sub: jnp.stack([jnp.abs(g).reshape(4, -1).max(-1) for g in jax.tree.leaves(sub)]).max(0)  # noqa: E731
        return {name: largest(sub) for name, sub in grads.items()}

    size = {name: np.asarray(value) for name, value in _term_grads(key_params, key_loss).items()}
    world_model, policy, value, repval = 0, 1, 2, 3
    # The world-model loss trains the world model only.
    for name in _WORLD_MODEL:
        assert size[name][world_model] > 0, name
    assert size["pol"][world_model] == 0 and size["val"][world_model] == 0
    # The actor loss trains the actor only (imagined states are stop-gradient).
    assert size["pol"][policy] > 0
    assert all(size[name][policy] == 0 for name in _WORLD_MODEL + ("val",))
    # The imagination critic loss trains the critic only.
    assert size["val"][value] > 0
    assert all(size[name][value] == 0 for name in _WORLD_MODEL + ("pol",))
    # The replay critic loss trains the critic and, through the posterior, the encoder and RSSM.
    for name in ("val", "enc", "rssm"):
        assert size[name][repval] > 0, name
    assert all(size[name][repval] == 0 for name in ("pol", "dec", "rew", "con"))
