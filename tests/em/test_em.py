"""EM model learning: system identification, gating, gated smoothing, plain-EM equivalence, vmap."""


import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from embrl_jax import em, metrics, models
from embrl_jax.elbo import gaussian_entropy
from embrl_jax.filters.kalman import extended_kalman_filter, extended_kalman_smoother
from tests import reference
from tests.compiling import optimized_jit
from tests.linear_task import A_TRUE, B_TRUE, LINEAR, linear_data, linear_env

def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="EMConfig.estimator must be one of"):
        em.EMConfig(estimator="ukf")
    with pytest.raises(ValueError, match="EMConfig.num_particles must be a positive int"):
        em.EMConfig(num_particles=0)
    with pytest.raises(ValueError, match="EMConfig.learning_rate must be positive"):
        em.EMConfig(learning_rate=-1.0)
    with pytest.raises(ValueError, match="EMConfig.noise_learning_rate must be positive"):
        em.EMConfig(noise_learning_rate=0.0)
    with pytest.raises(ValueError, match="EMConfig.weight_decay must be >= 0"):
        em.EMConfig(weight_decay=-0.1)
    with pytest.raises(ValueError, match="EMConfig.ess_threshold must be in"):
        em.EMConfig(ess_threshold=1.5)
    with pytest.raises(ValueError, match="EMConfig.gate_steps must be a non-negative int"):
        em.EMConfig(gate_steps=-2)
    with pytest.raises(ValueError, match="EMConfig.hidden"):
        em.EMConfig(hidden=())
    with pytest.raises(ValueError, match="EMConfig.entropy_estimator must be one of"):
        em.EMConfig(entropy_estimator="plug-in")


@pytest.mark.parametrize("m_step_samples", [None, 2])
def test_m_steps_reuse_the_e_steps_observation_terms(m_step_samples):
    """The observation model is known, so the gated M-steps add the E-step's per-path observation terms
    to Q instead of evaluating the task's observation density again (with landmark_nav's data
    association that is one assignment per path and time step, most of a step's cost). Counted at
    trace time: the whole model-learning step calls the density where its E-step does, and no more."""
    calls = []

    def counted():  # a new function each time: jax caches traces of the same one
        def log_prob(state, observation):
            calls.append(None)
            return -0.5 * jnp.sum((observation - state) ** 2)

        return log_prob

    env = linear_env(LINEAR)
    env.observation_log_prob = counted()
    config = em.EMConfig(num_particles=8, num_smoothed=4, m_steps=3, em_iterations=2, hidden=(4,),
                         m_step_samples=m_step_samples)
    _, batch = linear_data(0, 2, 5)
    state = em.em_init(jax.random.key(0), env, config)
    out = jax.eval_shape(lambda k, s: em.model_learning_step(k, s, batch, env, config), jax.random.key(1), state)
    per_step = len(calls)
    calls.clear()
    ssm = models.dynamics_ssm(state.dynamics, env)
    observations, actions, select = batch.observations[0], batch.actions[0], jnp.asarray(True)
    e_step = lambda k: em.e_step(k, ssm, ssm, observations, actions, config, select, counted())
    jax.eval_shape(e_step, jax.random.key(1))
    assert len(calls) > 0
    assert per_step == len(calls)
    assert out[0].dynamics.chol_raw.shape == state.dynamics.chol_raw.shape


@pytest.mark.slow
def test_ek_embrl_identifies_a_linear_gaussian_system():
    env = linear_env(LINEAR)
    states, batch = linear_data(0, 64, 50)
    config = em.EMConfig(estimator="ekf", learning_rate=1e-3, noise_offset=0.0, hidden=(16, 16))
    state = em.em_init(jax.random.key(0), env, config)

    @optimized_jit
    def learn(key, state):
        def _step(state, key):
            """One model-learning step on the whole data set."""
            return em.model_learning_step(key, state, batch, env, config)

        return jax.lax.scan(_step, state, jax.random.split(key, 40))

    state, infos = learn(jax.random.key(1), state)
    # One-step error on true states: the true model's is the noise variance (0.01).
    clean = np.einsum("ij,btj->bti", A_TRUE, states[:, :-1]) + np.einsum("ij,btj->bti", B_TRUE, np.asarray(batch.actions))
    noisy_err_true = float(np.mean((states[:, 1:] - clean) ** 2))

    @jax.jit
    def evaluate(start_dynamics, dynamics, states, clean):
        """Mean log-likelihoods (start, true, learned), one-step errors (noisy, clean) and Q's diagonal: one program."""

        def mean_log_lik(ssm):
            filter_one = lambda o, a: extended_kalman_filter(ssm, o, a).log_likelihood
            return jnp.mean(jax.vmap(filter_one)(batch.observations, batch.actions))

        lls = [mean_log_lik(models.dynamics_ssm(start_dynamics, env)), mean_log_lik(reference.to_ssm(LINEAR, jnp.float32)),
               mean_log_lik(models.dynamics_ssm(dynamics, env))]  # fmt: skip
        errors = [metrics.one_step_error(dynamics, states, batch.actions), metrics.one_step_error(dynamics, states, batch.actions, clean)]
        return lls, errors, jnp.diag(models.noise_cov(dynamics))

    start_dynamics = em.em_init(jax.random.key(0), env, config).dynamics
    (start, ll_true, ll_learned), (noisy_err, model_err), q_diag = jax.tree.map(
        np.asarray, evaluate(start_dynamics, state.dynamics, jnp.asarray(states, jnp.float32), jnp.asarray(clean, jnp.float32))
    )
    # EM climbs from far below to (at least) the true model's likelihood; a flexible
    # model may exceed it slightly on finite data. Measured after 40 steps: -42.40
    # against the true model's -43.02; one-step error on noisy states 1.057x the
    # true model's, on clean ones 7.3e-4; Q_phi diagonal (0.0092, 0.0117).
    assert start < ll_true - 10.0
    assert ll_learned > ll_true - 1.0, (start, ll_learned, ll_true)
    assert noisy_err < 1.3 * noisy_err_true, (noisy_err, noisy_err_true)
    assert model_err < 0.3 * float(np.mean(np.diag(LINEAR.Q)))
    assert np.all(q_diag > 0.5 * 0.01) and np.all(q_diag < 2.0 * 0.01), q_diag
    assert np.all(np.isfinite(np.asarray(infos.elbo_after)))


_GATE_CONFIG = dict(estimator="ekf", em_iterations=1, m_steps=10, learning_rate=0.3, hidden=(16, 16))


def _gating_run(gate, seed, batch):
    env = linear_env(LINEAR)
    config = em.EMConfig(gate_updates=gate, **_GATE_CONFIG)
    state = em.em_init(jax.random.key(seed), env, config)
    return em.model_learning_step(jax.random.key(seed + 100), state, batch, env, config)


# One seed after another (lax.map): tracing the vmapped step took 4.6 s against 1.0 s.
_gating_runs = jax.jit(lambda gate, seeds, batches: jax.lax.map(lambda x: _gating_run(gate, *x), (seeds, batches)),
                       static_argnums=0)


@pytest.mark.slow
def test_accepted_updates_never_lower_q():
    # One EM iteration: the posterior (and so its entropy) is fixed, and elbo_after -
    # elbo_before = Q(q, phi_final) - Q(q, phi_0), a chain of accepted updates. A step
    # size far too large for this problem makes ungated Adam lower Q.
    seeds = jnp.arange(6)
    batches = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[linear_data(int(i), 8, 20)[1] for i in seeds])
    _, gated = _gating_runs(True, seeds, batches)
    _, ungated = _gating_runs(False, seeds, batches)
    drop_gated = np.asarray(gated.elbo_after - gated.elbo_before)
    drop_ungated = np.asarray(ungated.elbo_after - ungated.elbo_before)
    assert np.all(drop_gated >= -1e-3 * np.abs(np.asarray(gated.elbo_before))), drop_gated  # float32 round-off
    assert np.any(drop_ungated < -1.0), "the property must be able to fail"
    assert np.all(np.asarray(ungated.accept_rate) == 1.0)
    assert np.any(np.asarray(gated.accept_rate) < 1.0)


_PLAIN = dict(
    estimator="ekf", em_iterations=2, m_steps=3, gate_updates=False, gate_smoothing=False, hidden=(8, 8),
    noise_offset=0.05, noise_offset_decay=0.5, noise_scale=4.0, noise_scale_decay=0.5,
)  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize("inflation, step", [("offset", 0), ("offset", 3), ("scale", 3)])
def test_gating_off_is_plain_em(inflation, step):
    env = linear_env(LINEAR)
    _, batch = linear_data(3, 4, 15)
    config = em.EMConfig(inflation=inflation, **_PLAIN)
    state = em.em_init(jax.random.key(0), env, config)._replace(step=jnp.asarray(step, jnp.int32))
    new_state, info = jax.jit(lambda s: em.model_learning_step(jax.random.key(1), s, batch, env, config))(state)
    # Plain EM written out: EKS with Q_hat, then Adam steps on -Q per time step
    # (one Adam for all parameters: with equal step sizes and no weight decay the
    # library's per-group Adam is the same elementwise update). Q_hat after k
    # model-learning steps: Q_phi + offset decay^k I, or (1 + (scale - 1) decay^k) Q_phi.
    optimizer = optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.learning_rate))
    horizon = batch.actions.shape[1]
    if inflation == "offset":
        inflate = lambda q: q + 0.05 * 0.5**step * jnp.eye(2)
    else:
        inflate = lambda q: (1.0 + 3.0 * 0.5**step) * q

    @jax.jit
    def posterior(p):
        ssm_hat = models.dynamics_ssm(p, env, noise=inflate(models.noise_cov(p)))
        return jax.vmap(lambda o, a: extended_kalman_smoother(ssm_hat, o, a))(batch.observations, batch.actions)

    @jax.jit
    def elbo(p, post):
        ssm = models.dynamics_ssm(p, env)
        q = jax.vmap(lambda m, o, a: em.expected_log_joint(ssm, m, o, a))(post, batch.observations, batch.actions)
        return jnp.mean(q + jax.vmap(gaussian_entropy)(post))

    @jax.jit
    def adam_step(p, opt_state, post):
        def loss(p):
            ssm = models.dynamics_ssm(p, env)
            q = jax.vmap(lambda m, o, a: em.expected_log_joint(ssm, m, o, a))(post, batch.observations, batch.actions)
            return -jnp.mean(q) / (horizon + 1)

        updates, opt_state = optimizer.update(jax.grad(loss)(p), opt_state, p)
        return optax.apply_updates(p, updates), opt_state

    params = state.dynamics
    opt_state = optimizer.init(params)
    for i in range(config.em_iterations):
        post = posterior(params)
        if i == 0:
            elbo_before = elbo(params, post)
        for _ in range(config.m_steps):
            params, opt_state = adam_step(params, opt_state, post)
    for got, want in zip(jax.tree_util.tree_leaves(new_state.dynamics), jax.tree_util.tree_leaves(params)):
        np.testing.assert_allclose(got, want, rtol=2e-4, atol=1e-6)
    # The ELBO of the first posterior depends strongly on Q_hat (the parameters less so).
    np.testing.assert_allclose(float(info.elbo_before), float(elbo_before), rtol=1e-5)
    np.testing.assert_allclose(float(info.elbo_after), float(elbo(params, post)), rtol=1e-5)
    assert float(info.accept_rate) == 1.0 and int(info.em_iterations_run) == 2


def test_gated_smoothing_prefers_filter_when_smoother_is_worse():
    true_ssm = reference.to_ssm(LINEAR, jnp.float32)
    _, batch = linear_data(4, 1, 20)
    obs, act = batch.observations[0], batch.actions[0]
    config = em.EMConfig(estimator="ekf")
    # A confidently wrong filter model: constant drift, tiny noise. Its smoother drags
    # the whole path along the wrong dynamics; the filter still follows the data.
    wrong = true_ssm._replace(transition_fn=lambda s, a: s + 0.8, transition_cov=1e-4 * jnp.eye(2))
    out = jax.jit(lambda o, a, sel: em.e_step(jax.random.key(0), wrong, true_ssm, o, a, config, sel))
    chosen = out(obs, act, jnp.asarray(True))
    assert not bool(chosen.used_smoothed)
    forced = out(obs, act, jnp.asarray(False))
    assert bool(forced.used_smoothed) and float(forced.elbo) < float(chosen.elbo)
    # With the right model the smoother is the exact posterior and wins.
    right = jax.jit(lambda o, a: em.e_step(jax.random.key(0), true_ssm, true_ssm, o, a, config, jnp.asarray(True)))
    assert bool(right(obs, act).used_smoothed)


@pytest.mark.slow
def test_model_learning_step_vmaps_over_seeds():
    env = linear_env(LINEAR)
    _, batch = linear_data(5, 4, 10)
    config = em.EMConfig(estimator="ekf", em_iterations=1, m_steps=2, hidden=(8, 8))

    def run(key):
        key_init, key_step = jax.random.split(key)
        state = em.em_init(key_init, env, config)
        return em.model_learning_step(key_step, state, batch, env, config)

    states, infos = jax.jit(jax.vmap(run))(jax.random.split(jax.random.key(0), 3))
    assert infos.elbo_after.shape == (3,)
    leaves = jax.tree_util.tree_leaves(states.dynamics)
    assert not np.allclose(leaves[0][0], leaves[0][1]), "different seeds give different models"
    single_state, single_info = jax.jit(run)(jax.random.split(jax.random.key(0), 3)[1])
    np.testing.assert_allclose(infos.elbo_after[1], single_info.elbo_after, rtol=1e-5)
