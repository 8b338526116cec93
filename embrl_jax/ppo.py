"""Proximal policy optimization inside a given MDP (paper §V-E).

EMBRL trains its policy with PPO (Schulman et al., 2017) in the learned MDP
``s_0 ~ N(mu0, Sigma0)``, ``s' ~ N(s + net_phi(s, a), Q_phi)``. This module
only sees an MDP as pure functions (``ModelMDP``, in ``embrl_jax.mdp``), so
the same code trains in a learned model, in a true-state simulator, or in a
test's toy system. The policy and value networks are in ``embrl_jax.models``.

The algorithm, per update (``ppo_train`` runs ``num_updates`` of them as one
``lax.scan``)::

    rollout   N parallel episodes for K steps under pi_theta (``collect_rollout``)
    GAE       delta_t = r_t + gamma (1 - d_t) V(s_{t+1}) - V(s_t)
              A_t     = delta_t + gamma lambda (1 - d_t) A_{t+1},  R_t = A_t + V(s_t)
    SGD       epochs x minibatches of the clipped objective (``ppo_update``)
              L = -E[min(rho A, clip(rho, 1 - eps, 1 + eps) A)]          rho = pi / pi_old
                  + c_v E[max((V - R)^2, (V_old + clip(V - V_old, -eps_v, eps_v) - R)^2)] / 2
                  - c_e E[H(pi)]
              gradients clipped to a global norm, then Adam.

Choices (ours; the paper publishes no PPO details):

* **Episodes.** Every rollout has a fixed length ``K = rollout_length`` and
  episodes reset automatically inside it: an environment whose episode ends
  (``terminal_fn(s')`` or ``horizon`` steps) restarts from ``init_fn`` on the
  next step, so episodes span rollouts and updates. A terminal state ends the
  return (no bootstrap). The horizon is a time limit, not part of the state the
  policy sees, so an episode cut by it bootstraps with the value of the state
  it reached: that step's reward gains ``gamma V(s_{t+1})`` and ``d_t = 1``
  stops GAE from crossing into the next episode. Environments restart at every
  ``ppo_train`` call (the model changes between EMBRL's calls anyway).
* **Actions.** The policy is a diagonal Gaussian (``distrax``,
  ``models.GaussianPolicy``) with a state-dependent mean and a state-independent log standard deviation, in the
  MDP's action units. A sampled action ``u`` is *clipped* to ``[action_low,
  action_high]`` before it reaches ``step_fn`` and ``reward_fn``; the
  log-probability and the entropy are those of the unclipped ``u``. This is
  consistent: the policy is a distribution over ``u`` and the clip belongs to
  the environment, so the likelihood-ratio gradient is exact (no tanh Jacobian
  to correct). The deterministic action is the clipped mean.
* **Networks.** Separate policy and value MLPs (``models.GaussianPolicy``,
  ``models.ValueNetwork``; sizes and initialization in ``embrl_jax.models``).
  The architecture is read back from the parameter shapes, so
  ``policy_action`` and ``evaluate`` need no config.
* **Observations.** The policy sees the MDP state. With
  ``normalize_observations`` the state is standardized by running mean and
  variance (``RunningStats``) and clipped to ``+-10``. A rollout and the SGD on
  it use the same statistics (so the first importance ratio is exactly 1); the
  statistics absorb the rollout's states after the SGD. Statistics that have
  seen no data (``count == 0``) are the identity, which is how a policy trained
  without normalization reads its states. It is off by default: the tasks'
  states are O(1) physical quantities, and on heavy-tailed state
  distributions (a fallen pendulum spinning, its unwrapped angle growing) the
  running variance squashes the region that matters; on pendulum balancing
  PPO learned with it off and failed to learn in 400k steps with it on.
* **Value clipping** has its own ``value_clip_eps`` in return units: with
  rewards O(1) per step, returns are O(10-100), and the ratio's 0.2 would let
  the critic move by 0.2 per update (on pendulum balancing this alone stalled
  learning).
* **Advantages** are standardized per minibatch; the learning rate can decay
  linearly over one ``ppo_train`` call (``anneal_lr``), a schedule that
  restarts with every warm-started call.

A ``ModelMDP`` holds callables: it travels into jitted code by closure, and
a learned model builds it inside the jitted function (``embrl_jax.mdp`` shows
how). Library functions never call ``jax.jit``; ``ppo_train`` is pure and
contains no Python control flow on traced values, so it jits end to end and
vmaps over seeds (``jax.vmap`` over ``key`` and ``state``).

``PPOConfig`` (defined in ``embrl_jax.config``) and ``orthogonal_init``
(``embrl_jax.models``) are re-exported here, where the package's users have
reached them.

Length: about 830 lines, one algorithm in sections that build on each other
(observation normalizer, containers, GAE and losses, rollout and update,
training and evaluation); each part is a public function tested on its
own, and the loop needs all of them.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.typing import ArrayLike

from embrl_jax import checks, models
from embrl_jax.config import PPOConfig
from embrl_jax.mdp import EnvState, ModelMDP, check_mdp, clip_action, env_reset
from embrl_jax.models import orthogonal_init

__all__ = [
    "LossInfo",
    "PPOConfig",
    "PPOInfo",
    "PPOParams",
    "PPOState",
    "RunningStats",
    "Transition",
    "UpdateBatch",
    "action_bound_loss",
    "collect_rollout",
    "episode_returns",
    "evaluate",
    "floor_log_std",
    "gae",
    "normalize_observation",
    "orthogonal_init",
    "policy_action",
    "policy_loss",
    "ppo_init",
    "ppo_loss",
    "ppo_train",
    "ppo_update",
    "running_stats_init",
    "running_stats_update",
    "value_loss",
]

_OBS_CLIP = 10.0  # normalized observations beyond 10 std are outliers; clipping keeps the MLP inputs bounded
_VAR_EPS = 1e-8  # keeps a constant state coordinate (zero variance) from dividing by zero
_ADV_EPS = 1e-8  # same for a minibatch of identical advantages
_ADAM_EPS = 1e-5  # the usual PPO choice; 1e-8 lets tiny second moments blow up late updates

Params = models.Params  # a flax parameter pytree


# ---------------------------------------------------------------------------
# Observation normalization
# ---------------------------------------------------------------------------


class RunningStats(NamedTuple):
    """Running mean and (population) variance of the states the policy has seen."""

    mean: jax.Array  # (D,)
    var: jax.Array  # (D,)
    count: jax.Array  # () number of states absorbed; 0 means "identity normalization"


def running_stats_init(dim: int, dtype=None) -> RunningStats:
    """Statistics that have seen nothing: ``mean 0``, ``var 1``, ``count 0`` (the identity).

    Args:
      dim: ``D``.
      dtype: float dtype; the default float type when ``None``.
    """
    dtype = jnp.zeros(()).dtype if dtype is None else dtype
    return RunningStats(jnp.zeros(dim, dtype), jnp.ones(dim, dtype), jnp.zeros((), dtype))


def running_stats_update(stats: RunningStats, batch: ArrayLike) -> RunningStats:
    """Merges a batch into the running statistics (Chan et al.'s parallel update).

    With ``n_a`` states seen so far and a batch of ``n_b`` with mean ``m_b``
    and variance ``v_b``, ``delta = m_b - m_a``::

        m   = m_a + delta n_b / n
        v   = (v_a n_a + v_b n_b + delta^2 n_a n_b / n) / n,   n = n_a + n_b

    which equals the mean and variance of all states seen, exactly (up to
    rounding), whatever the batch sizes. From ``count == 0`` the result is the
    batch's own statistics.

    Args:
      stats: the running statistics, ``D`` features.
      batch: ``(..., D)`` states; all leading axes are pooled.

    Returns:
      the updated ``RunningStats``.
    """
    batch = jnp.asarray(batch, stats.mean.dtype)
    dim = stats.mean.shape[0]
    if batch.ndim < 1 or batch.shape[-1] != dim:
        raise ValueError(f"batch must have shape (..., {dim}) to match the statistics, got {batch.shape}")
    flat = batch.reshape(-1, dim)
    n_b = jnp.asarray(flat.shape[0], stats.count.dtype)
    mean_b = jnp.mean(flat, axis=0)
    var_b = jnp.var(flat, axis=0)
    n = stats.count + n_b
    delta = mean_b - stats.mean
    mean = stats.mean + delta * (n_b / n)
    m2 = stats.var * stats.count + var_b * n_b + delta**2 * (stats.count * n_b / n)
    return RunningStats(mean, m2 / n, n)


def normalize_observation(stats: RunningStats, observation: ArrayLike) -> jax.Array:
    """Standardizes states: ``clip((x - mean) / sqrt(var + 1e-8), -10, 10)``; identity at ``count == 0``.

    Args:
      stats: running statistics, ``D`` features.
      observation: ``(..., D)``.

    Returns:
      ``(..., D)``.
    """
    observation = jnp.asarray(observation)
    mean = jnp.broadcast_to(stats.mean, observation.shape)
    std = jnp.broadcast_to(jnp.sqrt(stats.var + _VAR_EPS), observation.shape)
    scaled = jnp.clip((observation - mean) / std, -_OBS_CLIP, _OBS_CLIP)
    return jnp.where(stats.count > 0, scaled.astype(observation.dtype), observation)


# ---------------------------------------------------------------------------
# State and diagnostics
# ---------------------------------------------------------------------------


class PPOParams(NamedTuple):
    """Trainable parameters."""

    policy: Params  # models.GaussianPolicy variables
    value: Params  # models.ValueNetwork variables


class PPOState(NamedTuple):
    """Everything PPO carries between updates and between ``ppo_train`` calls (warm start)."""

    params: PPOParams
    opt_state: optax.OptState  # Adam state (after global-norm clipping), same structure as params
    normalizer: RunningStats  # (D,) state statistics the policy's inputs are standardized with


class Transition(NamedTuple):
    """A rollout of ``N`` episodes for ``K`` steps, time-major."""

    states: jax.Array  # (K, N, D) raw states s_t the policy acted on
    actions: jax.Array  # (K, N, A) unclipped Gaussian samples u_t (the MDP saw clip(u_t))
    log_probs: jax.Array  # (K, N) log pi(u_t | s_t) at collection
    values: jax.Array  # (K, N) V(s_t) at collection
    rewards: jax.Array  # (K, N) r(s_t, clip(u_t), s_{t+1})
    dones: jax.Array  # (K, N) bool, the episode ended at s_{t+1} (terminal or horizon)
    bootstrap_values: jax.Array  # (K, N) V(s_{t+1}) where the horizon cut a non-terminal episode, else 0
    episode_returns: jax.Array  # (K, N) return of the episode that ended here, else 0


class UpdateBatch(NamedTuple):
    """Flattened rollout data for the SGD phase (``M = K * N`` samples)."""

    observations: jax.Array  # (M, D) normalized policy inputs
    actions: jax.Array  # (M, A) unclipped actions
    log_probs: jax.Array  # (M,) behaviour log-probabilities
    values: jax.Array  # (M,) behaviour values
    advantages: jax.Array  # (M,) GAE advantages
    returns: jax.Array  # (M,) value targets, advantages + values


class LossInfo(NamedTuple):
    """Diagnostics of one gradient step (or their mean over an SGD phase)."""

    total_loss: jax.Array  # ()
    policy_loss: jax.Array  # ()
    value_loss: jax.Array  # ()
    entropy: jax.Array  # () mean policy entropy (nats)
    approx_kl: jax.Array  # () E[(rho - 1) - log rho], KL(pi_old || pi) estimate
    clip_fraction: jax.Array  # () fraction of samples with |rho - 1| > clip_eps
    bound_loss: jax.Array  # () mean squared excess of the policy mean beyond the action bounds (action_bound_loss)


class PPOInfo(NamedTuple):
    """Per-update diagnostics of ``ppo_train``; each field ``(num_updates,)``."""

    episode_return: jax.Array  # mean undiscounted return of episodes that ended in the rollout; NaN if none did
    num_episodes: jax.Array  # episodes that ended in the rollout
    total_loss: jax.Array
    policy_loss: jax.Array
    value_loss: jax.Array
    entropy: jax.Array
    approx_kl: jax.Array
    clip_fraction: jax.Array
    bound_loss: jax.Array


# ---------------------------------------------------------------------------
# GAE and losses
# ---------------------------------------------------------------------------


def gae(
    rewards: ArrayLike, values: ArrayLike, dones: ArrayLike, gamma: float, lam: float
) -> tuple[jax.Array, jax.Array]:
    """Generalized advantage estimation (Schulman et al., 2016), one reverse ``lax.scan``.

    ``d_t = 1`` means the episode ended at ``s_{t+1}``: nothing beyond it is
    bootstrapped or propagated. (An episode cut by a time limit bootstraps by
    adding ``gamma V(s_{t+1})`` to ``r_t`` before calling this.)::

        delta_t = r_t + gamma (1 - d_t) V_{t+1} - V_t
        A_t     = delta_t + gamma lam (1 - d_t) A_{t+1},     A_T = 0
        R_t     = A_t + V_t

    Args:
      rewards: ``[T, B]``.
      values: ``[T+1, B]``, ``V(s_0..s_T)``; ``values[T]`` bootstraps the last step.
      dones: ``[T, B]`` bool or 0/1.
      gamma: discount.
      lam: GAE lambda.

    Returns:
      ``(advantages [T, B], returns [T, B])``.

    >>> import jax.numpy as jnp
    >>> adv, ret = gae(jnp.ones((2, 1)), jnp.zeros((3, 1)), jnp.array([[False], [True]]), 0.5, 1.0)
    >>> adv[:, 0].tolist()
    [1.5, 1.0]
    """
    values = jnp.asarray(values)
    dtype = jnp.result_type(rewards, values)
    rewards = jnp.asarray(rewards, dtype)
    values = values.astype(dtype)
    if rewards.ndim != 2 or values.shape != (rewards.shape[0] + 1, rewards.shape[1]):
        raise ValueError(
            f"gae expects rewards [T, B] and values [T+1, B], got {rewards.shape} and {values.shape}"
        )
    if np.shape(dones) != rewards.shape:
        raise ValueError(f"dones must have the shape of rewards {rewards.shape}, got {np.shape(dones)}")
    not_done = 1.0 - jnp.asarray(dones).astype(dtype)
    deltas = rewards + gamma * not_done * values[1:] - values[:-1]

    def _step(next_advantage, inputs):
        """A_t from A_{t+1}."""
        delta, mask = inputs
        advantage = delta + gamma * lam * mask * next_advantage
        return advantage, advantage

    _, advantages = jax.lax.scan(_step, jnp.zeros_like(deltas[0]), (deltas, not_done), reverse=True)
    return advantages, advantages + values[:-1]


def policy_loss(log_probs: ArrayLike, old_log_probs: ArrayLike, advantages: ArrayLike, clip_eps: float) -> jax.Array:
    """PPO's clipped surrogate, negated for minimization.

    ``L = -mean(min(rho A, clip(rho, 1 - eps, 1 + eps) A))``, ``rho = exp(log pi - log pi_old)``.

    Args:
      log_probs: ``[M]`` log-probabilities under the current policy.
      old_log_probs: ``[M]`` under the behaviour policy.
      advantages: ``[M]``.
      clip_eps: ``eps``.

    Returns:
      ``()``.

    >>> import jax.numpy as jnp
    >>> round(float(policy_loss(jnp.log(jnp.array([1.5])), jnp.zeros(1), jnp.ones(1), 0.2)), 6)  # clipped at 1.2
    -1.2
    """
    ratio = jnp.exp(jnp.asarray(log_probs) - jnp.asarray(old_log_probs))
    advantages = jnp.asarray(advantages)
    unclipped = ratio * advantages
    clipped = jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * advantages
    return -jnp.mean(jnp.minimum(unclipped, clipped))


def value_loss(values: ArrayLike, old_values: ArrayLike, returns: ArrayLike, clip_eps: float) -> jax.Array:
    """Clipped value loss: ``mean(max((V - R)^2, (V_old + clip(V - V_old, -eps, eps) - R)^2)) / 2``.

    Args:
      values: ``[M]`` current predictions.
      old_values: ``[M]`` predictions at collection.
      returns: ``[M]`` targets.
      clip_eps: ``eps``, in the units of the values.

    Returns:
      ``()``.
    """
    values = jnp.asarray(values)
    old_values = jnp.asarray(old_values)
    returns = jnp.asarray(returns)
    clipped = old_values + jnp.clip(values - old_values, -clip_eps, clip_eps)
    return 0.5 * jnp.mean(jnp.maximum((values - returns) ** 2, (clipped - returns) ** 2))


def action_bound_loss(mean: ArrayLike, action_low: ArrayLike, action_high: ArrayLike) -> jax.Array:
    """Mean squared excess of the policy mean beyond the action box, in half-widths of the box.

    ``E_batch[ sum_a (relu(mu_a - high_a)^2 + relu(low_a - mu_a)^2) / h_a^2 ]``
    with ``h = (high - low) / 2``. Zero while the mean lies inside the box.
    A sampled action is clipped to the box, so once the mean has left it by
    a few standard deviations every sample is clipped to the same bound, the
    advantages no longer depend on the sample, and the clipped objective
    gives the mean no gradient back: PPO stalls there. This penalty is the
    gradient back (rl_games' ``bounds_loss``; here with no soft margin).

    Args:
      mean: ``(M, A)`` policy means.
      action_low: ``(A,)``.
      action_high: ``(A,)``.

    Returns:
      ``()``.

    >>> import jax.numpy as jnp
    >>> round(float(action_bound_loss(jnp.array([[0.5], [2.0], [-3.0]]), jnp.array([-1.0]), jnp.array([1.0]))), 4)
    1.6667
    """
    mean = jnp.asarray(mean)
    low = jnp.broadcast_to(jnp.asarray(action_low, mean.dtype), mean.shape)
    high = jnp.broadcast_to(jnp.asarray(action_high, mean.dtype), mean.shape)
    half = jnp.maximum((high - low) / 2.0, jnp.finfo(mean.dtype).tiny)
    excess = (jax.nn.relu(mean - high) + jax.nn.relu(low - mean)) / half
    return jnp.mean(jnp.sum(excess**2, axis=-1))


def ppo_loss(
    params: PPOParams,
    batch: UpdateBatch,
    config: PPOConfig,
    action_bounds: tuple[ArrayLike, ArrayLike] | None = None,
) -> tuple[jax.Array, LossInfo]:
    """The total PPO loss of one minibatch: policy + ``vf_coef`` value - ``ent_coef`` entropy + ``action_bound_coef`` bound.

    Args:
      params: current parameters.
      batch: one minibatch, leading axis ``M``.
      config: coefficients and ``clip_eps``.
      action_bounds: ``(action_low (A,), action_high (A,))`` of the MDP, for
        ``action_bound_loss``; None leaves the bound term out (it reads 0).

    Returns:
      ``(loss (), LossInfo)``.
    """
    dist = models.policy_distribution(params.policy, batch.observations)
    log_probs = dist.log_prob(batch.actions)
    values = models.value_net(params.value).apply(params.value, batch.observations)
    advantages = batch.advantages
    if config.normalize_advantages:
        advantages = (advantages - jnp.mean(advantages)) / (jnp.std(advantages) + _ADV_EPS)
    pg = policy_loss(log_probs, batch.log_probs, advantages, config.clip_eps)
    vl = value_loss(values, batch.values, batch.returns, config.value_clip_eps)
    entropy = jnp.mean(dist.entropy())
    if action_bounds is None:
        bound = jnp.zeros((), pg.dtype)
    else:
        bound = action_bound_loss(dist.mean(), *action_bounds)
    total = pg + config.vf_coef * vl - config.ent_coef * entropy
    if config.action_bound_coef > 0:
        total = total + config.action_bound_coef * bound
    log_ratio = log_probs - batch.log_probs
    ratio = jnp.exp(log_ratio)
    info = LossInfo(
        total_loss=total,
        policy_loss=pg,
        value_loss=vl,
        entropy=entropy,
        approx_kl=jax.lax.stop_gradient(jnp.mean((ratio - 1.0) - log_ratio)),
        clip_fraction=jax.lax.stop_gradient(jnp.mean((jnp.abs(ratio - 1.0) > config.clip_eps).astype(ratio.dtype))),
        bound_loss=jax.lax.stop_gradient(bound),
    )
    return total, info


# ---------------------------------------------------------------------------
# Rollout and update
# ---------------------------------------------------------------------------


def collect_rollout(
    key: jax.Array,
    params: PPOParams,
    normalizer: RunningStats,
    env_state: EnvState,
    mdp: ModelMDP,
    num_steps: int,
) -> tuple[EnvState, Transition]:
    """Runs the stochastic policy in ``N`` parallel episodes for ``K`` steps (one ``lax.scan``).

    Each step samples ``u_t ~ pi(. | normalize(s_t))``, applies
    ``a_t = clip(u_t, action_low, action_high)``, samples ``s_{t+1} =
    step_fn(., s_t, a_t)`` and ``r_t = reward_fn(s_t, a_t, s_{t+1})``. An
    episode ends when ``terminal_fn(s_{t+1})`` or after ``mdp.horizon`` steps;
    its environment then restarts from ``init_fn`` for step ``t + 1``.

    Args:
      key: PRNG key.
      params: policy and value parameters.
      normalizer: statistics the states are standardized with (unchanged here).
      env_state: ``N`` episodes in progress.
      mdp: the MDP.
      num_steps: ``K``.

    Returns:
      ``(env_state after K steps, Transition with [K, N] leading axes)``.
    """
    num_envs = env_state.states.shape[0]
    policy_net = models.policy_net(params.policy)
    value_net = models.value_net(params.value)
    low = jnp.asarray(mdp.action_low)
    high = jnp.asarray(mdp.action_high)

    def _step(carry: EnvState, key_t):
        """One action in every environment, with automatic reset."""
        key_action, key_step, key_reset = jax.random.split(key_t, 3)
        observations = normalize_observation(normalizer, carry.states)
        dist = models.action_distribution(*policy_net.apply(params.policy, observations))
        actions = dist.sample(seed=key_action).astype(carry.states.dtype)
        log_probs = dist.log_prob(actions)
        values = value_net.apply(params.value, observations)
        env_actions = clip_action(actions, low, high)
        next_states = jax.vmap(mdp.step_fn)(jax.random.split(key_step, num_envs), carry.states, env_actions)
        rewards = jax.vmap(mdp.reward_fn)(carry.states, env_actions, next_states).astype(carry.returns.dtype)
        terminated = jax.vmap(mdp.terminal_fn)(next_states).astype(bool)
        steps = carry.steps + 1
        truncated = (steps >= mdp.horizon) & ~terminated
        dones = terminated | truncated
        next_values = value_net.apply(params.value, normalize_observation(normalizer, next_states))
        returns = carry.returns + rewards
        reset_states = jax.vmap(mdp.init_fn)(jax.random.split(key_reset, num_envs))
        new_carry = EnvState(
            states=jnp.where(dones[:, None], reset_states.astype(next_states.dtype), next_states),
            steps=jnp.where(dones, 0, steps),
            returns=jnp.where(dones, 0.0, returns),
        )
        transition = Transition(
            states=carry.states,
            actions=actions,
            log_probs=log_probs,
            values=values,
            rewards=rewards,
            dones=dones,
            bootstrap_values=jnp.where(truncated, next_values, 0.0),
            episode_returns=jnp.where(dones, returns, 0.0),
        )
        return new_carry, transition

    return jax.lax.scan(_step, env_state, jax.random.split(key, num_steps))


def floor_log_std(params: PPOParams, min_log_std: float | None) -> PPOParams:
    """``params`` with the policy's log-std raised to ``min_log_std`` (``PPOConfig.min_log_std``; None: as it is).

    A projection after each gradient step: whatever the gradient, the
    policy's standard deviation stays at least ``exp(min_log_std)``.
    """
    if min_log_std is None:
        return params

    def floor(path, leaf):
        named = getattr(path[-1], "key", None) == "log_std"
        return jnp.maximum(leaf, jnp.asarray(min_log_std, leaf.dtype)) if named else leaf

    return params._replace(policy=jax.tree_util.tree_map_with_path(floor, params.policy))


def _optimizer(config: PPOConfig) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.learning_rate, eps=_ADAM_EPS))


class _SGDCarry(NamedTuple):
    params: PPOParams
    opt_state: optax.OptState


def ppo_update(
    key: jax.Array,
    params: PPOParams,
    opt_state: optax.OptState,
    batch: UpdateBatch,
    config: PPOConfig,
    lr_scale: ArrayLike = 1.0,
    action_bounds: tuple[ArrayLike, ArrayLike] | None = None,
) -> tuple[PPOParams, optax.OptState, LossInfo]:
    """The SGD phase: ``num_epochs`` shuffled passes of ``num_minibatches`` steps (nested ``lax.scan``).

    Args:
      key: PRNG key for the per-epoch permutations.
      params: parameters before the phase.
      opt_state: optimizer state of ``params``.
      batch: ``M = config.batch_size`` samples.
      config: hyperparameters.
      lr_scale: ``()`` multiplier of the learning rate (Adam's step is linear
        in it), for annealing.
      action_bounds: ``(action_low, action_high)`` for the loss's bound term
        (``ppo_loss``); None: no bound term.

    Returns:
      ``(params, opt_state, LossInfo)``, the info averaged over all steps.
    """
    size = batch.advantages.shape[0]
    if size % config.num_minibatches:
        raise ValueError(f"batch size {size} is not divisible by num_minibatches {config.num_minibatches}")
    optimizer = _optimizer(config)
    grad_fn = jax.grad(ppo_loss, has_aux=True)

    def _epoch(carry: _SGDCarry, key_permute):
        """One pass over the batch in random minibatches."""
        permutation = jax.random.permutation(key_permute, size)
        minibatches = jax.tree.map(
            lambda x: x[permutation].reshape((config.num_minibatches, -1) + x.shape[1:]), batch
        )

        def _minibatch(carry: _SGDCarry, minibatch: UpdateBatch):
            """One clipped gradient step."""
            grads, info = grad_fn(carry.params, minibatch, config, action_bounds)
            updates, opt_state = optimizer.update(grads, carry.opt_state, carry.params)
            updates = jax.tree.map(lambda u: (lr_scale * u).astype(u.dtype), updates)
            params = floor_log_std(optax.apply_updates(carry.params, updates), config.min_log_std)
            return _SGDCarry(params, opt_state), info

        return jax.lax.scan(_minibatch, carry, minibatches)

    carry, infos = jax.lax.scan(_epoch, _SGDCarry(params, opt_state), jax.random.split(key, config.num_epochs))
    return carry.params, carry.opt_state, jax.tree.map(jnp.mean, infos)


# ---------------------------------------------------------------------------
# Entry points
# ---------------------------------------------------------------------------


def ppo_init(
    key: jax.Array, config: PPOConfig, obs_dim: int, action_dim: int, angle_dims: Sequence[int] = ()
) -> PPOState:
    """Fresh policy and value networks, optimizer state and identity normalizer.

    Args:
      key: PRNG key.
      config: hyperparameters (``hidden_sizes``, ``init_log_std``,
        ``angle_features`` and the optimizer are used).
      obs_dim: ``D``, the size of the states the policy reads.
      action_dim: ``A``.
      angle_dims: the coordinates of those states that are angles; with
        ``config.angle_features`` both networks see them as ``(sin, cos)``.

    Returns:
      a ``PPOState``.

    Raises:
      ValueError: bad sizes or ``angle_dims``, or angle features together with
        ``normalize_observations`` (which would standardize the angles first).

    >>> import jax
    >>> state = ppo_init(jax.random.key(0), PPOConfig(), obs_dim=2, action_dim=1)
    >>> state.params.policy["params"]["log_std"].shape
    (1,)
    """
    for name, value in (("obs_dim", obs_dim), ("action_dim", action_dim)):
        checks.positive_int(name, value)
    angles = models.check_angle_dims(angle_dims, obs_dim) if config.angle_features else ()
    if angles and config.normalize_observations:
        raise ValueError(
            "PPOConfig.angle_features with normalize_observations would standardize the angle coordinates "
            f"{angles} before their (sin, cos); turn one of them off"
        )
    key_policy, key_value = jax.random.split(key)
    dummy = jnp.zeros((obs_dim,))
    policy_module = models.GaussianPolicy(action_dim, tuple(config.hidden_sizes), config.init_log_std, angles)
    policy = policy_module.init(key_policy, dummy)
    value = models.ValueNetwork(tuple(config.hidden_sizes), angles).init(key_value, dummy)
    params = PPOParams(policy, value)
    return PPOState(params, _optimizer(config).init(params), running_stats_init(obs_dim))


def _update_batch(
    params: PPOParams, normalizer: RunningStats, traj: Transition, env: EnvState, config: PPOConfig
) -> UpdateBatch:
    """GAE on a rollout (with the time-limit bootstrap), flattened to ``M = K * N`` samples."""
    observations = normalize_observation(normalizer, traj.states)
    last_values = models.value_net(params.value).apply(params.value, normalize_observation(normalizer, env.states))
    values = jnp.concatenate([traj.values, last_values[None]], axis=0)
    rewards = traj.rewards + config.gamma * traj.bootstrap_values
    advantages, returns = gae(rewards, values, traj.dones, config.gamma, config.gae_lambda)

    def _flat(x):
        return x.reshape((config.batch_size,) + x.shape[2:])

    return UpdateBatch(
        observations=_flat(observations),
        actions=_flat(traj.actions),
        log_probs=_flat(traj.log_probs),
        values=_flat(traj.values),
        advantages=_flat(advantages),
        returns=_flat(returns),
    )


class _TrainCarry(NamedTuple):
    ppo: PPOState
    env: EnvState


def ppo_train(key: jax.Array, state: PPOState, mdp: ModelMDP, config: PPOConfig) -> tuple[PPOState, PPOInfo]:
    """Runs ``config.num_updates`` PPO updates in ``mdp`` as one ``lax.scan``.

    Each update collects a rollout (``collect_rollout``), computes GAE on it
    (with the time-limit bootstrap described in the module docstring), runs
    the SGD phase (``ppo_update``) and then merges the rollout's states into
    the normalizer (when ``normalize_observations``). Warm start by passing the
    ``PPOState`` of a previous call; the episodes restart.

    Args:
      key: PRNG key.
      state: initial or previous ``PPOState``.
      mdp: the MDP (by closure when jitting, see the module docstring).
      config: hyperparameters (static).

    Returns:
      ``(final PPOState, PPOInfo with (num_updates,) fields)``.

    Raises:
      ValueError: at trace time, when ``mdp`` does not fit the policy's shapes.
    """
    state_dim = models.input_dim(state.params.policy)
    action_dim = int(state.params.policy["params"]["mean"]["kernel"].shape[1])
    check_mdp(mdp, state_dim, action_dim)
    if state.normalizer.mean.shape != (state_dim,):
        raise ValueError(
            f"state.normalizer has {state.normalizer.mean.shape} features, the policy reads ({state_dim},)"
        )
    key_reset, key_updates = jax.random.split(key)
    env_state = env_reset(key_reset, mdp, config.num_envs)

    def _update_step(carry: _TrainCarry, inputs):
        """Rollout, GAE, SGD, normalizer."""
        key_update, index = inputs
        key_rollout, key_sgd = jax.random.split(key_update)
        ppo = carry.ppo
        env, traj = collect_rollout(key_rollout, ppo.params, ppo.normalizer, carry.env, mdp, config.rollout_length)
        batch = _update_batch(ppo.params, ppo.normalizer, traj, env, config)
        lr_scale = 1.0 - index / config.num_updates if config.anneal_lr else jnp.ones(())
        params, opt_state, loss = ppo_update(
            key_sgd, ppo.params, ppo.opt_state, batch, config, lr_scale, (mdp.action_low, mdp.action_high)
        )
        normalizer = ppo.normalizer
        if config.normalize_observations:
            normalizer = running_stats_update(normalizer, traj.states)
        episodes = jnp.sum(traj.dones)
        episode_return = jnp.where(
            episodes > 0, jnp.sum(traj.episode_returns) / jnp.maximum(episodes, 1), jnp.nan
        )
        info = PPOInfo(episode_return, episodes, *loss)
        return _TrainCarry(PPOState(params, opt_state, normalizer), env), info

    steps = (jax.random.split(key_updates, config.num_updates), jnp.arange(config.num_updates))
    carry, infos = jax.lax.scan(_update_step, _TrainCarry(state, env_state), steps)
    return carry.ppo, infos


def policy_action(
    params_or_state: PPOState | PPOParams,
    observation: ArrayLike,
    key: jax.Array | None = None,
    deterministic: bool = True,
    *,
    action_low: ArrayLike | None = None,
    action_high: ArrayLike | None = None,
) -> jax.Array:
    """The policy's action for a state (in EMBRL, the filter's belief mean).

    A ``PPOState`` standardizes the observation with its normalizer first; a
    bare ``PPOParams`` uses the observation as given (right only for a policy
    trained without ``normalize_observations``).

    Args:
      params_or_state: a ``PPOState`` or ``PPOParams``.
      observation: ``(..., D)``.
      key: PRNG key, required when ``deterministic`` is False.
      deterministic: return the Gaussian mean instead of a sample.
      action_low: ``(A,)``; with ``action_high``, clip the action into the
        bounds as the MDP does. Without them the action is unclipped (tasks
        clip it themselves).
      action_high: ``(A,)``.

    Returns:
      ``(..., A)``.

    >>> import jax, jax.numpy as jnp
    >>> state = ppo_init(jax.random.key(0), PPOConfig(), obs_dim=2, action_dim=1)
    >>> policy_action(state, jnp.zeros(2)).shape
    (1,)
    """
    if isinstance(params_or_state, PPOState):
        params = params_or_state.params
    elif isinstance(params_or_state, PPOParams):
        params = params_or_state
    else:
        raise ValueError(f"params_or_state must be a PPOState or PPOParams, got {type(params_or_state).__name__}")
    observation = jnp.asarray(observation)
    dim = models.input_dim(params.policy)
    if observation.ndim < 1 or observation.shape[-1] != dim:
        raise ValueError(f"observation must have shape (..., {dim}), got {observation.shape}")
    if isinstance(params_or_state, PPOState):
        observation = normalize_observation(params_or_state.normalizer, observation)
    mean, log_std = models.policy_net(params.policy).apply(params.policy, observation)
    if deterministic:
        action = mean
    else:
        if key is None:
            raise ValueError("policy_action needs a key when deterministic=False")
        action = models.action_distribution(mean, log_std).sample(seed=key).astype(mean.dtype)
    if (action_low is None) != (action_high is None):
        raise ValueError("give both action_low and action_high, or neither")
    if action_low is not None:
        action = clip_action(action, action_low, action_high)
    return action


def episode_returns(
    key: jax.Array, state: PPOState, mdp: ModelMDP, num_episodes: int, deterministic: bool = True
) -> jax.Array:
    """Undiscounted returns of ``num_episodes`` full episodes of the policy in ``mdp`` (one ``lax.scan``).

    Episodes run ``mdp.horizon`` steps; rewards after a terminal state are
    not counted.

    Args:
      key: PRNG key.
      state: the policy.
      mdp: the MDP.
      num_episodes: ``E``, run in parallel.
      deterministic: act with the Gaussian mean (else sample).

    Returns:
      ``(E,)``.
    """
    checks.positive_int("num_episodes", num_episodes)
    state_dim = models.input_dim(state.params.policy)
    action_dim = int(state.params.policy["params"]["mean"]["kernel"].shape[1])
    check_mdp(mdp, state_dim, action_dim)
    key_init, key_steps = jax.random.split(key)
    env = env_reset(key_init, mdp, num_episodes)
    alive = jnp.ones(num_episodes, bool)

    def _step(carry, key_t):
        """One action in every episode still running."""
        states, alive, returns = carry
        key_action, key_step = jax.random.split(key_t)
        actions = policy_action(
            state,
            states,
            key_action,
            deterministic,
            action_low=mdp.action_low,
            action_high=mdp.action_high,
        ).astype(states.dtype)
        next_states = jax.vmap(mdp.step_fn)(jax.random.split(key_step, num_episodes), states, actions)
        rewards = jax.vmap(mdp.reward_fn)(states, actions, next_states).astype(returns.dtype)
        returns = returns + jnp.where(alive, rewards, 0.0)
        alive = alive & ~jax.vmap(mdp.terminal_fn)(next_states).astype(bool)
        return (next_states, alive, returns), None

    (_, _, returns), _ = jax.lax.scan(
        _step, (env.states, alive, env.returns), jax.random.split(key_steps, mdp.horizon)
    )
    return returns


def evaluate(
    key: jax.Array, state: PPOState, mdp: ModelMDP, num_episodes: int, deterministic: bool = True
) -> jax.Array:
    """Mean undiscounted return of the policy over ``num_episodes`` episodes in ``mdp``; ``()``.

    See ``episode_returns`` for the arguments.
    """
    return jnp.mean(episode_returns(key, state, mdp, num_episodes, deterministic))
