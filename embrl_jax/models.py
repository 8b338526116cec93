"""Networks (flax.linen): learned dynamics and reward, ROR's LSTM, PPO's policy and value networks.

The learned transition (paper §V-D) is ``s' = s + net_phi(s, a) + v``,
``v ~ N(0, Q_phi)``, with ``Q_phi = L L^T`` and ``L`` lower triangular with a
positive diagonal (``exp`` of a free parameter). Together with a task's known
parts (``observation_fn``, ``observation_cov``, ``init_mean``, ``init_cov``)
it is a ``GaussianSSM`` (``dynamics_ssm``).

Sizes and initialization are our choices (the paper does not publish them):
two hidden layers of 64 tanh units — enough for the paper's low-dimensional
tasks, small enough for CPU training; the output layer starts at zero so the
initial model is the identity map ``s' = s`` (a neutral start for the first
E-step, where a random residual would drag the filter away from the data);
``Q_phi`` starts at ``init_noise * I`` (``EMConfig.init_noise``).

PPO's networks (``embrl_jax.ppo``; the paper publishes no PPO details):
separate policy and value MLPs with ``tanh`` hidden layers (default 2 x 64),
orthogonal initialization (``orthogonal_init``; gain sqrt 2 on hidden
layers, 0.01 on the policy mean head so the initial policy is nearly
centered, 1 on the value head) and zero biases. The policy is a diagonal
Gaussian (``action_distribution``, ``distrax``) with a state-dependent mean
and a state-independent log standard deviation. The architecture is read
back from the parameter shapes (``policy_net``, ``value_net``,
``input_dim``), so code that holds only the parameters needs no config.

Length: about 570 lines: the networks of every method share the MLP, its
initialization and the float type, so they stay in one module.
"""

from __future__ import annotations

import math
from typing import Any, Callable, NamedTuple, Sequence

import distrax
import flax.linen as nn
from flax import struct
import jax
import jax.numpy as jnp

from embrl_jax import checks
from embrl_jax.ssm import GaussianSSM

Params = Any  # a flax parameter pytree


def check_angle_dims(angle_dims, dim: int, where: str = "angle_dims") -> tuple[int, ...]:
    """``angle_dims`` as a sorted tuple of distinct ints in ``[0, dim)``; a clear error otherwise."""
    dims = tuple(angle_dims)
    if not all(checks.is_int(i) and 0 <= i < dim for i in dims) or len(set(dims)) != len(dims):
        raise ValueError(f"{where} must be distinct ints in [0, {dim}), got {angle_dims!r}")
    return tuple(sorted(int(i) for i in dims))


def embed_angles(x: jax.Array, angle_dims: tuple[int, ...]) -> jax.Array:
    """``x`` with each angle coordinate replaced by its ``(sin, cos)``: ``(..., D) -> (..., D + len(angle_dims))``.

    The other coordinates keep their order and come first, then the sines,
    then the cosines. A network of the embedding is ``2 pi``-periodic in each
    angle, so an unwrapped angle far from the data (a pole that spun round)
    looks like one near it. ``angle_dims = ()`` returns ``x`` itself.
    """
    if not angle_dims:
        return x
    angles = jnp.asarray(angle_dims)
    rest = jnp.asarray([i for i in range(x.shape[-1]) if i not in angle_dims], dtype=jnp.int32)
    theta = x[..., angles]
    return jnp.concatenate([x[..., rest], jnp.sin(theta), jnp.cos(theta)], axis=-1)


def float_dtype():
    """The default float type: float32, or float64 under ``jax_enable_x64``.

    Every network of the library creates its parameters in it (flax's
    ``param_dtype`` is float32 whatever the setting), so a float64 study is
    float64 throughout, parameters and optimizer states included.
    """
    return jnp.result_type(float)


class ResidualMLP(nn.Module):
    """``net(s, a)``: the predicted change of state; ``(D,), (A,) -> (D,)``.

    ``angle_dims``: coordinates of ``s`` the network sees as ``(sin, cos)``
    (``embed_angles``); ``()``, the default, feeds ``s`` as it is.
    """

    state_dim: int
    hidden: Sequence[int] = (64, 64)
    angle_dims: tuple[int, ...] = ()

    @nn.compact
    def __call__(self, state: jax.Array, action: jax.Array) -> jax.Array:
        x = jnp.concatenate([embed_angles(state, self.angle_dims), action], axis=-1)
        for width in self.hidden:
            x = jnp.tanh(nn.Dense(width, param_dtype=float_dtype())(x))
        return nn.Dense(self.state_dim, kernel_init=nn.initializers.zeros, param_dtype=float_dtype())(x)


class RewardMLP(nn.Module):
    """``r(s, a, s')`` for tasks whose reward the learner must learn; ``-> ()``."""

    hidden: Sequence[int] = (64, 64)

    @nn.compact
    def __call__(self, state: jax.Array, action: jax.Array, next_state: jax.Array) -> jax.Array:
        x = jnp.concatenate([state, action, next_state], axis=-1)
        for width in self.hidden:
            x = jnp.tanh(nn.Dense(width, param_dtype=float_dtype())(x))
        return nn.Dense(1, param_dtype=float_dtype())(x)[..., 0]


class DynamicsParams(struct.PyTreeNode):
    """Parameters of the learned transition (a pytree; ``angle_dims`` is static, not a leaf)."""

    net: Any  # flax variables of ResidualMLP, or the pytree of parameters of ``mean_fn``
    chol_raw: jax.Array  # (D, D): strict lower part is L's, diagonal is log diag(L)
    # The network's input coordinates embedded as (sin, cos) (``embed_angles``); part of the model's
    # structure, like the hidden widths, so every function of the parameters builds the same network.
    angle_dims: tuple[int, ...] = struct.field(pytree_node=False, default=())
    # A parametric mean map ``mean_fn(net, s, a) -> s'`` in place of the network (``parametric_dynamics``);
    # static, part of the model's structure. None: ``s + ResidualMLP(s, a)``.
    mean_fn: Callable | None = struct.field(pytree_node=False, default=None)

    def _replace(self, **changes) -> DynamicsParams:
        """``replace``, under the name it had while these parameters were a ``NamedTuple``."""
        return self.replace(**changes)


def init_dynamics(
    key: jax.Array,
    state_dim: int,
    action_dim: int,
    hidden: Sequence[int] = (64, 64),
    init_noise: float = 0.1,
    angle_dims: Sequence[int] = (),
) -> DynamicsParams:
    """Initial dynamics parameters: identity mean map, ``Q_phi = init_noise * I``.

    Args:
      key: PRNG key.
      state_dim: ``D``.
      action_dim: ``A``.
      hidden: hidden layer widths.
      init_noise: the initial ``Q_phi`` diagonal (a variance).
      angle_dims: state coordinates the network sees as ``(sin, cos)``.

    Returns:
      ``DynamicsParams``.
    """
    if init_noise <= 0:
        raise ValueError(f"init_noise must be positive, got {init_noise}")
    angle_dims = check_angle_dims(angle_dims, state_dim)
    net = ResidualMLP(state_dim, tuple(hidden), angle_dims).init(key, jnp.zeros(state_dim), jnp.zeros(action_dim))
    chol_raw = 0.5 * jnp.log(init_noise) * jnp.eye(state_dim)
    return DynamicsParams(net, chol_raw, angle_dims)


def parametric_dynamics(params: Any, mean_fn: Callable, state_dim: int, init_noise: float = 0.1) -> DynamicsParams:
    """Dynamics parameters of a user's transition model: ``f(s, a) = mean_fn(params, s, a)``, ``Q_phi = init_noise I``.

    ``params`` is any pytree of float arrays (a physical model's constants,
    say); ``mean_fn(params, state (D,), action (A,)) -> (D,)`` must be pure
    and differentiable in ``params``. EM then learns ``params`` and ``Q_phi``
    as it learns the network's (``em.em_init_parametric``).
    """
    if init_noise <= 0:
        raise ValueError(f"init_noise must be positive, got {init_noise}")
    if not callable(mean_fn):
        raise ValueError(f"mean_fn must be callable, got {type(mean_fn).__name__}")
    leaves = jax.tree.leaves(params)
    if not leaves or not all(jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating) for x in leaves):
        raise ValueError("params must be a non-empty pytree of float arrays")
    params = jax.tree.map(jnp.asarray, params)
    dtype = jnp.result_type(*leaves)
    chol_raw = 0.5 * jnp.log(jnp.asarray(init_noise, dtype)) * jnp.eye(state_dim, dtype=dtype)
    return DynamicsParams(params, chol_raw, (), mean_fn)


def noise_chol(params: DynamicsParams) -> jax.Array:
    """``L`` with ``Q_phi = L L^T``; ``(D, D)`` lower triangular, positive diagonal."""
    raw = params.chol_raw
    return jnp.tril(raw, -1) + jnp.diag(jnp.exp(jnp.diagonal(raw)))


def noise_cov(params: DynamicsParams) -> jax.Array:
    """``Q_phi``; ``(D, D)``."""
    chol = noise_chol(params)
    return chol @ chol.T


def scale_noise(params: DynamicsParams, scale: jax.Array) -> DynamicsParams:
    """``params`` with ``Q_phi`` multiplied by ``scale`` (``()``, positive): ``L`` by its square root."""
    raw = params.chol_raw
    half_log = 0.5 * jnp.log(jnp.asarray(scale, raw.dtype))
    lower = jnp.tril(raw, -1) * jnp.exp(half_log)
    return params.replace(chol_raw=lower + jnp.diag(jnp.diagonal(raw) + half_log))


def _hidden_widths(variables) -> tuple[int, ...]:
    """The hidden widths of an MLP, read off its (static) parameter shapes."""
    layers = variables["params"]
    return tuple(int(layers[f"Dense_{i}"]["kernel"].shape[-1]) for i in range(len(layers) - 1))


def transition_fn(params: DynamicsParams) -> Callable:
    """The mean map ``f_phi(s, a) = s + net_phi(s, a)`` (or ``mean_fn(net, s, a)``); ``(D,), (A,) -> (D,)``."""
    if params.mean_fn is not None:
        return lambda state, action: params.mean_fn(params.net, state, action)
    state_dim = params.chol_raw.shape[-1]
    module = ResidualMLP(state_dim, _hidden_widths(params.net), params.angle_dims)

    def f(state, action):
        return state + module.apply(params.net, state, action)

    return f


def dynamics_ssm(
    params: DynamicsParams,
    env,
    noise: jax.Array | None = None,
) -> GaussianSSM:
    """The learned model as a ``GaussianSSM`` with a task's known parts.

    Args:
      params: dynamics parameters.
      env: any object with ``observation_fn``, ``observation_cov``,
        ``init_mean``, ``init_cov`` (a task of the suite, or its
        ``true_ssm()``).
      noise: the transition covariance to use; default ``Q_phi`` (the
        filter's inflated ``Q_hat`` is passed here by the E-step).
      hidden: hidden layer widths (must match ``init_dynamics``).

    Returns:
      ``GaussianSSM``.
    """
    dtype = jnp.result_type(params.chol_raw)
    return GaussianSSM(
        transition_fn=transition_fn(params),
        observation_fn=env.observation_fn,
        transition_cov=noise_cov(params) if noise is None else noise,
        observation_cov=jnp.asarray(env.observation_cov, dtype),
        init_mean=jnp.asarray(env.init_mean, dtype),
        init_cov=jnp.asarray(env.init_cov, dtype),
    )


def init_reward(key: jax.Array, state_dim: int, action_dim: int, hidden: Sequence[int] = (64, 64)):
    """Initial reward-model variables for ``RewardMLP``."""
    s, a = jnp.zeros(state_dim), jnp.zeros(action_dim)
    return RewardMLP(tuple(hidden)).init(key, s, a, s)


def reward_fn(params) -> Callable:
    """The learned reward ``r(s, a, s') -> ()``."""
    module = RewardMLP(_hidden_widths(params))
    return lambda s, a, s_next: module.apply(params, s, a, s_next)


# ---------------------------------------------------------------------------
# ROR's recurrent observation model (paper §VII: OR with an LSTM in place of
# the feed-forward model).


class LSTMCarry(NamedTuple):
    """The LSTM's recurrent state after ``o_0..o_t`` and ``a_0..a_{t-1}``."""

    cell: jax.Array  # (H,) c_t
    hidden: jax.Array  # (H,) h_t


class RecurrentObservationModel(nn.Module):
    """ROR's model: an LSTM over the observation-action history and a one-step observation head.

    ``update(carry_{t-1}, a_{t-1}, o_t) -> carry_t`` feeds ``[a_{t-1}, o_t]``
    to an ``nn.OptimizedLSTMCell`` of ``cell_size`` units (``a_{-1} = 0`` and
    the zero carry at an episode's start); ``predict(carry_t, o_t, a_t)`` is
    the mean of ``o_{t+1}``, ``o_t + head([h_t, o_t], a_t)``, with ``head``
    OR's ``ResidualMLP`` (zero output layer). The head is OR's model with the
    LSTM output as an extra input, so the initial model is OR's initial
    identity map and ROR can represent everything OR can.
    """

    obs_dim: int
    cell_size: int = 64
    hidden: Sequence[int] = (64, 64)
    angle_dims: tuple[int, ...] = ()  # coordinates of o fed to the LSTM and the head as (sin, cos)

    def setup(self):
        self.cell = nn.OptimizedLSTMCell(self.cell_size, param_dtype=float_dtype())
        # The head's input is [h_t, o_t]: o's angles sit after the cell_size entries of h.
        self.head = ResidualMLP(self.obs_dim, tuple(self.hidden), tuple(self.cell_size + i for i in self.angle_dims))

    def update(self, carry: LSTMCarry, action: jax.Array, observation: jax.Array) -> LSTMCarry:
        """``carry_t`` from ``carry_{t-1}``, ``a_{t-1} (A,)`` and ``o_t (O,)``."""
        inputs = jnp.concatenate([action, embed_angles(observation, self.angle_dims)], axis=-1)
        (cell, hidden), _ = self.cell((carry.cell, carry.hidden), inputs)
        return LSTMCarry(cell, hidden)

    def predict(self, carry: LSTMCarry, observation: jax.Array, action: jax.Array) -> jax.Array:
        """The mean of ``o_{t+1}`` from ``carry_t``, ``o_t (O,)`` and ``a_t (A,)``; ``(O,)``."""
        return observation + self.head(jnp.concatenate([carry.hidden, observation], axis=-1), action)

    def __call__(self, carry: LSTMCarry, observation: jax.Array, action: jax.Array):
        """One prediction and the update with it (used to create all parameters)."""
        mean = self.predict(carry, observation, action)
        return self.update(carry, action, mean), mean


class RecurrentObservationFns(NamedTuple):
    """ROR's model as pure functions of one time step (holds callables: pass it by closure)."""

    zero_carry: LSTMCarry  # (H,) zeros, the carry before an episode's first observation
    no_action: jax.Array  # (A,) zeros, the a_{-1} consumed with o_0
    update: Callable[[LSTMCarry, jax.Array, jax.Array], LSTMCarry]  # carry_{t-1}, a_{t-1} (A,), o_t (O,) -> carry_t
    predict: Callable[[LSTMCarry, jax.Array, jax.Array], jax.Array]  # carry_t, o_t, a_t -> (O,) mean of o_{t+1}
    noise_std: jax.Array  # (O,) standard deviation of o_{t+1} around the mean


def init_recurrent_observation(
    key: jax.Array,
    obs_dim: int,
    action_dim: int,
    cell_size: int = 64,
    hidden: Sequence[int] = (64, 64),
    init_noise: float = 0.1,
    angle_dims: Sequence[int] = (),
) -> DynamicsParams:
    """Initial ROR model parameters: identity mean map, prediction noise ``init_noise * I``.

    The parameters reuse ``DynamicsParams`` so that they take the dynamics
    optimizer of every other method unchanged: ``net`` holds the
    ``RecurrentObservationModel`` variables, ``chol_raw`` the log standard
    deviations of the (diagonal) prediction noise on its diagonal; its
    off-diagonal entries stay zero (they get no gradient).

    Args:
      key: PRNG key.
      obs_dim: ``O``.
      action_dim: ``A``.
      cell_size: LSTM units ``H``.
      hidden: hidden widths of the observation head.
      init_noise: the initial prediction noise variance.
      angle_dims: observation coordinates the LSTM and the head see as ``(sin, cos)``.

    Returns:
      ``DynamicsParams``.
    """
    if init_noise <= 0:
        raise ValueError(f"init_noise must be positive, got {init_noise}")
    if not isinstance(cell_size, int) or cell_size <= 0:
        raise ValueError(f"cell_size must be a positive int, got {cell_size!r}")
    angle_dims = check_angle_dims(angle_dims, obs_dim)
    module = RecurrentObservationModel(obs_dim, cell_size, tuple(hidden), angle_dims)
    zero = LSTMCarry(jnp.zeros(cell_size), jnp.zeros(cell_size))
    net = module.init(key, zero, jnp.zeros(obs_dim), jnp.zeros(action_dim))
    return DynamicsParams(net, 0.5 * jnp.log(init_noise) * jnp.eye(obs_dim), angle_dims)


def recurrent_observation_fns(params: DynamicsParams) -> RecurrentObservationFns:
    """The ROR model of ``params`` as per-step functions (sizes read off the parameter shapes)."""
    layers = params.net["params"]
    cell_size = int(layers["cell"]["hi"]["kernel"].shape[-1])
    module = RecurrentObservationModel(
        params.chol_raw.shape[-1], cell_size, _hidden_widths({"params": layers["head"]}), params.angle_dims
    )
    dtype = jnp.result_type(params.chol_raw)
    obs_dim = params.chol_raw.shape[-1]
    action_dim = int(layers["cell"]["ii"]["kernel"].shape[0]) - obs_dim - len(params.angle_dims)

    def update(carry, action, observation):
        return module.apply(params.net, carry, action, observation, method=RecurrentObservationModel.update)

    def predict(carry, observation, action):
        return module.apply(params.net, carry, observation, action, method=RecurrentObservationModel.predict)

    zero = jnp.zeros(cell_size, dtype)
    return RecurrentObservationFns(
        zero_carry=LSTMCarry(zero, zero),
        no_action=jnp.zeros(action_dim, dtype),
        update=update,
        predict=predict,
        noise_std=jnp.exp(jnp.diagonal(params.chol_raw)),
    )


class RecurrentPass(NamedTuple):
    """The ROR model run along one recorded episode."""

    carries: LSTMCarry  # (T+1, H) each: carry_t after o_0..o_t
    observations: jax.Array  # (T+1, O) what the LSTM consumed: o_t, or its own prediction where o_t is missing
    means: jax.Array  # (T, O) one-step predictions of o_{t+1} from carry_t, o_t, a_t


def recurrent_pass(
    params: DynamicsParams, observations: jax.Array, actions: jax.Array, fill: jax.Array
) -> RecurrentPass:
    """Runs the ROR model over one episode from the zero carry (one ``lax.scan``).

    A missing observation (a row with any NaN) is replaced by the model's own
    prediction of it (``fill`` for a missing ``o_0``), so the LSTM consumes
    the same kind of input in training, inside the model MDP (its sampled
    predictions) and on the true system.

    Args:
      params: ROR parameters.
      observations: ``(T+1, O)``, NaN rows missing.
      actions: ``(T, A)``.
      fill: ``(O,)`` stand-in for a missing first observation (its mean).

    Returns:
      ``RecurrentPass``.
    """
    fns = recurrent_observation_fns(params)
    first = jnp.where(jnp.all(jnp.isfinite(observations[0])), observations[0], fill)
    carry0 = fns.update(fns.zero_carry, fns.no_action, first)

    def _step(carry, inputs):
        """Predicts ``o_{t+1}``, then consumes it (or the prediction where it is missing)."""
        lstm, observation = carry
        action, next_obs = inputs
        mean = fns.predict(lstm, observation, action)
        consumed = jnp.where(jnp.all(jnp.isfinite(next_obs)), next_obs, mean)
        lstm = fns.update(lstm, action, consumed)
        return (lstm, consumed), (lstm, consumed, mean)

    _, (carries, consumed, means) = jax.lax.scan(_step, (carry0, first), (actions, observations[1:]))
    carries = jax.tree.map(lambda x0, xs: jnp.concatenate([x0[None], xs]), carry0, carries)
    return RecurrentPass(carries, jnp.concatenate([first[None], consumed]), means)


# ---------------------------------------------------------------------------
# PPO's policy and value networks (embrl_jax.ppo trains them).


def orthogonal_init(scale: float = 1.0):
    """Orthogonal initializer for 2-D kernels, by Gram-Schmidt instead of LAPACK QR.

    Draws the same normal ``(max(n, m), min(n, m))`` matrix as
    ``flax.linen.initializers.orthogonal`` and returns the ``Q`` of its QR
    decomposition with a positive diagonal ``R`` (what flax returns after its
    sign correction), transposed when the kernel is wide, times ``scale``.
    Classical Gram-Schmidt with one re-orthogonalization pass, in plain jnp:
    flax's version calls LAPACK's ``orgqr``, whose batched kernel (the seeds
    of a vmapped ``train``) splits its batch over XLA's intra-op thread pool
    and waits for the parts; two such kernels running at once on a 2-core CPU
    held both pool threads and the run never finished.

    >>> import jax, jax.numpy as jnp
    >>> w = orthogonal_init(2.0)(jax.random.key(0), (3, 5))
    >>> bool(jnp.allclose(w @ w.T, 4.0 * jnp.eye(3), atol=1e-5))
    True
    """

    def init(key: jax.Array, shape, dtype=jnp.float32) -> jax.Array:
        if len(shape) != 2:
            raise ValueError(f"orthogonal_init needs a 2-D kernel shape, got {shape}")
        rows, cols = shape
        tall = (rows, cols) if rows >= cols else (cols, rows)
        a = jax.random.normal(key, tall, dtype)

        def _column(q, j):
            """Orthonormalizes column j against the columns already in q (zeros beyond j)."""
            v = a[:, j]
            for _ in range(2):
                v = v - q @ (q.T @ v)
            return q.at[:, j].set(v / jnp.linalg.norm(v)), None

        q, _ = jax.lax.scan(_column, jnp.zeros(tall, dtype), jnp.arange(tall[1]))
        q = q if rows >= cols else q.T
        return scale * q

    return init


def _dense(features: int, scale: float, name: str) -> nn.Dense:
    return nn.Dense(
        features, kernel_init=orthogonal_init(scale), bias_init=nn.initializers.zeros, name=name, param_dtype=float_dtype()
    )


_ANGLE_MARKER = "angle_"


def _angle_markers(module: nn.Module, angle_dims: tuple[int, ...]) -> None:
    """Declares each input angle coordinate ``i`` as a scalar parameter ``angle_<i>`` (always 0, never used).

    ``policy_net`` and ``value_net`` rebuild a network from its parameters
    alone (the widths from the kernels' shapes); these markers carry which
    inputs the network embeds as ``(sin, cos)`` the same way. Their gradient
    is zero, so no optimizer moves them.
    """
    for i in angle_dims:
        module.param(f"{_ANGLE_MARKER}{i}", nn.initializers.zeros, ())


def angle_dims_of(params: Params) -> tuple[int, ...]:
    """The input coordinates a policy or value network sees as ``(sin, cos)``, read off its markers."""
    layers = params["params"]
    return tuple(sorted(int(name[len(_ANGLE_MARKER):]) for name in layers if name.startswith(_ANGLE_MARKER)))


class GaussianPolicy(nn.Module):
    """Diagonal Gaussian policy: ``tanh`` MLP mean, state-independent log-std.

    ``__call__(observation (..., D)) -> (mean (..., A), log_std (A,))``.
    ``angle_dims``: coordinates of the observation the MLP sees as ``(sin,
    cos)`` (``embed_angles``), so the policy is ``2 pi``-periodic in them;
    ``()``, the default, feeds the observation as it is.
    """

    action_dim: int
    hidden_sizes: Sequence[int] = (64, 64)
    init_log_std: float = 0.0
    angle_dims: tuple[int, ...] = ()

    @nn.compact
    def __call__(self, observation: jax.Array) -> tuple[jax.Array, jax.Array]:
        _angle_markers(self, self.angle_dims)
        x = embed_angles(observation, tuple(self.angle_dims))
        for i, size in enumerate(self.hidden_sizes):
            x = jnp.tanh(_dense(size, math.sqrt(2.0), f"hidden_{i}")(x))
        mean = _dense(self.action_dim, 0.01, "mean")(x)
        log_std = self.param("log_std", nn.initializers.constant(self.init_log_std), (self.action_dim,))
        return mean, log_std


class ValueNetwork(nn.Module):
    """State-value function: ``tanh`` MLP, ``__call__(observation (..., D)) -> (...)``; ``angle_dims`` as the policy's."""

    hidden_sizes: Sequence[int] = (64, 64)
    angle_dims: tuple[int, ...] = ()

    @nn.compact
    def __call__(self, observation: jax.Array) -> jax.Array:
        _angle_markers(self, self.angle_dims)
        x = embed_angles(observation, tuple(self.angle_dims))
        for i, size in enumerate(self.hidden_sizes):
            x = jnp.tanh(_dense(size, math.sqrt(2.0), f"hidden_{i}")(x))
        return _dense(1, 1.0, "value")(x)[..., 0]


def _hidden_sizes(params: Params) -> tuple[int, ...]:
    """The hidden widths of a policy or value network, read off its ``hidden_i`` kernels."""
    layers = params["params"]
    count = sum(1 for name in layers if name.startswith("hidden_"))
    return tuple(int(layers[f"hidden_{i}"]["kernel"].shape[1]) for i in range(count))


def policy_net(policy_params: Params) -> GaussianPolicy:
    """The ``GaussianPolicy`` whose parameters these are (architecture read from the shapes)."""
    action_dim = int(policy_params["params"]["mean"]["kernel"].shape[1])
    return GaussianPolicy(
        action_dim=action_dim, hidden_sizes=_hidden_sizes(policy_params), angle_dims=angle_dims_of(policy_params)
    )


def value_net(value_params: Params) -> ValueNetwork:
    """The ``ValueNetwork`` whose parameters these are (architecture read from the shapes)."""
    return ValueNetwork(hidden_sizes=_hidden_sizes(value_params), angle_dims=angle_dims_of(value_params))


def input_dim(params: Params) -> int:
    """``D``, the size of the observation a policy or value network reads (before its angles' embedding)."""
    return int(params["params"]["hidden_0"]["kernel"].shape[0]) - len(angle_dims_of(params))


def action_distribution(mean: jax.Array, log_std: jax.Array) -> distrax.MultivariateNormalDiag:
    """The policy's diagonal Gaussian over ``u`` from ``mean (..., A)`` and ``log_std (A,)``."""
    # Broadcast explicitly: the (A,) log-std meets a (..., A) mean under rank-promotion="raise".
    return distrax.MultivariateNormalDiag(mean, jnp.exp(jnp.broadcast_to(log_std, mean.shape)))


def policy_distribution(policy_params: Params, observation: jax.Array) -> distrax.MultivariateNormalDiag:
    """``pi(. | observation (..., D))`` of the ``GaussianPolicy`` with these parameters."""
    mean, log_std = policy_net(policy_params).apply(policy_params, observation)
    return action_distribution(mean, log_std)
