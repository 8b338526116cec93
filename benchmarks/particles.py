"""Particle filter + backward-simulation smoother: embrl_jax vs `particles` vs cuthbert.

One linear-Gaussian model (D = 4 states, O = 2 observations, A = 1 action),
B trajectories of T steps simulated once with NumPy; every library runs a
bootstrap particle filter with N particles and systematic resampling at every
step, then draws M smoothed trajectories with the exact O(N M) backward
kernel (FFBSi):

* embrl_jax: ``bootstrap_particle_filter`` + ``backward_simulation_smoother``,
  ``jax.jit(jax.vmap(...))`` over the B trajectories.
* cuthbert: ``cuthbert.smc.particle_filter`` + ``cuthbert.smc.backward_sampler``
  with ``cuthbertlib.smc.smoothing.exact_sampling``, the same jit + vmap.
  Its filter applies no potential at the initial state, so ``o_0`` is
  assimilated through one extra leading step from a dummy state that draws
  ``s_0 ~ N(mu0, Sigma0)``; the model is then identical.
* particles (N. Chopin; NumPy): ``SMC(Bootstrap(...), resampling="systematic",
  ESSrmin=1, store_history=True)`` + ``hist.backward_sampling_ON2(M)``, one
  trajectory at a time (it has no batching); it runs on a subset of the B
  trajectories per repeat, and its time is reported per trajectory.

Compile time (lower + compile) is reported separately; run times are medians
of interleaved repeats of the compiled functions, with ``block_until_ready``;
the script asserts every library returns M paths of shape (T+1, D) per
trajectory and prints each one's mean log-likelihood error against the exact
Kalman value as a check that the models agree (one run per trajectory, so
the means scatter by ~0.2 around a bias of about minus half the variance).
Prints a markdown table.

Usage::

    pip install cuthbert==0.1.1                  # brings cuthbertlib and numba
    pip install joblib scikit-learn scipy        # the dependencies of particles
    pip install --no-deps particles==0.4         # declares numpy<2, but runs under numpy 2
    python benchmarks/particles.py [--repeats 5] [--particles-trajectories 2]

(``python -m benchmarks.particles`` from the repository root works too.)
"""

from __future__ import annotations

import argparse
import functools
import itertools
import os
import sys

# Run as a script, this file's folder would come first on sys.path and its name
# would shadow the `particles` library: put the repository root there instead.
_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [os.path.dirname(_HERE)] + [p for p in sys.path if os.path.abspath(p or os.curdir) != _HERE]

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.timing import block, compile_seconds, interleaved_medians, machine  # noqa: E402
from embrl_jax import GaussianSSM  # noqa: E402
from embrl_jax.filters.particle import backward_simulation_smoother, bootstrap_particle_filter  # noqa: E402


class Model:
    """A stable random linear-Gaussian model, shared by all three libraries (float64 NumPy)."""

    def __init__(self, rng: np.random.Generator, dim: int = 4, obs_dim: int = 2, action_dim: int = 1):
        a = rng.normal(size=(dim, dim))
        self.A = 0.95 * a / np.max(np.abs(np.linalg.eigvals(a)))
        self.B = rng.normal(size=(dim, action_dim))
        self.c = 0.1 * rng.normal(size=dim)
        self.C = rng.normal(size=(obs_dim, dim))
        self.d = 0.1 * rng.normal(size=obs_dim)
        self.Q = 0.05 * np.eye(dim)
        self.R = 0.3 * np.eye(obs_dim)
        self.m0 = np.zeros(dim)
        self.P0 = np.eye(dim)

    def simulate(self, rng, actions):
        s = rng.multivariate_normal(self.m0, self.P0)
        states = [s]
        for a in actions:
            s = self.A @ s + self.B @ a + self.c + rng.multivariate_normal(np.zeros(len(s)), self.Q)
            states.append(s)
        states = np.array(states)
        obs = states @ self.C.T + self.d + rng.multivariate_normal(np.zeros(len(self.d)), self.R, size=len(states))
        return states, obs


# ---------------------------------------------------------------------------
# embrl_jax


def make_embrl(model: Model, num_particles: int, num_samples: int, dtype):
    A, B, c, C, d = (jnp.asarray(x, dtype) for x in (model.A, model.B, model.c, model.C, model.d))
    ssm = GaussianSSM(
        transition_fn=lambda s, a: A @ s + B @ a + c,
        observation_fn=lambda s: C @ s + d,
        transition_cov=jnp.asarray(model.Q, dtype),
        observation_cov=jnp.asarray(model.R, dtype),
        init_mean=jnp.asarray(model.m0, dtype),
        init_cov=jnp.asarray(model.P0, dtype),
    )

    def one(key, observations, actions):
        key_filter, key_smoother = jax.random.split(key)
        result = bootstrap_particle_filter(key_filter, ssm, observations, actions, num_particles)
        paths = backward_simulation_smoother(key_smoother, ssm, result, actions, num_samples)
        return result.log_likelihood, paths

    return jax.jit(jax.vmap(one))


# ---------------------------------------------------------------------------
# cuthbert


def make_cuthbert(model: Model, num_particles: int, num_samples: int, dtype):
    import cuthbert
    from cuthbert.smc import backward_sampler, particle_filter
    from cuthbertlib.resampling import multinomial, systematic
    from cuthbertlib.smc.smoothing import exact_sampling

    A, B, c, C, d, m0 = (jnp.asarray(x, dtype) for x in (model.A, model.B, model.c, model.C, model.d, model.m0))
    chol_q = jnp.asarray(np.linalg.cholesky(model.Q), dtype)
    chol_0 = jnp.asarray(np.linalg.cholesky(model.P0), dtype)
    inv_chol_q = jnp.asarray(np.linalg.inv(np.linalg.cholesky(model.Q)), dtype)
    inv_chol_0 = jnp.asarray(np.linalg.inv(np.linalg.cholesky(model.P0)), dtype)
    inv_chol_r = jnp.asarray(np.linalg.inv(np.linalg.cholesky(model.R)), dtype)
    dim = model.A.shape[0]

    def _gauss(z, inv_chol):
        # Constant terms dropped: the filter's log-likelihood gets them back below.
        w = inv_chol @ z
        return -0.5 * jnp.dot(w, w)

    def init_sample(key):
        del key
        return jnp.zeros(dim, dtype)  # dummy s_{-1}; the first step draws s_0

    def propagate_sample(key, state, inputs):
        action, _, first = inputs
        eps = jax.random.normal(key, (dim,), dtype)
        return jnp.where(first, m0 + chol_0 @ eps, A @ state + B @ action + c + chol_q @ eps)

    def log_potential(state_prev, state, inputs):
        del state_prev
        _, observation, _ = inputs
        return _gauss(observation - C @ state - d, inv_chol_r)

    def log_transition(state_prev, state, inputs):
        action, _, first = inputs
        return jnp.where(
            first,
            _gauss(state - m0, inv_chol_0),
            _gauss(state - (A @ state_prev + B @ action + c), inv_chol_q),
        )

    filter_obj = particle_filter.build_filter(
        init_sample, propagate_sample, log_potential, num_particles, systematic.resampling
    )
    smoother_obj = backward_sampler.build_smoother(
        log_transition, exact_sampling.simulate, multinomial.resampling, num_samples
    )
    obs_dim = model.R.shape[0]
    log_norm = -0.5 * (obs_dim * np.log(2 * np.pi) + np.linalg.slogdet(model.R)[1])

    def one(key, observations, actions):
        key_init, key_filter, key_smoother = jax.random.split(key, 3)
        steps = observations.shape[0]
        inputs = (
            jnp.concatenate([jnp.zeros_like(actions[:1]), actions]),
            observations,
            jnp.arange(steps) == 0,
        )
        init = filter_obj.init_prepare(key=key_init)
        states = cuthbert.filter(filter_obj, inputs, init, key=key_filter)
        smoothed = cuthbert.smoother(smoother_obj, states, key=key_smoother)
        log_lik = states.log_normalizing_constant[-1] + steps * log_norm
        paths = jnp.swapaxes(smoothed.particles[1:], 0, 1)  # drop the dummy s_{-1}
        return log_lik, paths

    return jax.jit(jax.vmap(one))


# ---------------------------------------------------------------------------
# particles (NumPy)


def make_particles(model: Model, num_particles: int, num_samples: int):
    import particles
    from particles import distributions as dists
    from particles import state_space_models as ssms

    def run(observations, actions):
        class LinearGauss(ssms.StateSpaceModel):
            def PX0(self):
                return dists.MvNormal(loc=model.m0, cov=model.P0)

            def PX(self, t, xp):
                return dists.MvNormal(loc=xp @ model.A.T + model.B @ actions[t - 1] + model.c, cov=model.Q)

            def PY(self, t, xp, x):
                return dists.MvNormal(loc=x @ model.C.T + model.d, cov=model.R)

        fk = ssms.Bootstrap(ssm=LinearGauss(), data=list(observations))
        smc = particles.SMC(fk=fk, N=num_particles, resampling="systematic", ESSrmin=1.0, store_history=True)
        smc.run()
        paths = smc.hist.backward_sampling_ON2(num_samples)  # list of T+1 arrays (M, D)
        return smc.logLt, np.swapaxes(np.array(paths), 0, 1)

    return run


def kalman_log_likelihood(model: Model, observations, actions) -> float:
    m, P, ll = model.m0, model.P0, 0.0
    for t, y in enumerate(observations):
        if t:
            m = model.A @ m + model.B @ actions[t - 1] + model.c
            P = model.A @ P @ model.A.T + model.Q
        S = model.C @ P @ model.C.T + model.R
        r = y - model.C @ m - model.d
        ll += -0.5 * (r @ np.linalg.solve(S, r) + np.linalg.slogdet(2 * np.pi * S)[1])
        K = P @ model.C.T @ np.linalg.inv(S)
        m, P = m + K @ r, P - K @ model.C @ P
    return ll


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-particles", type=int, default=1000)
    parser.add_argument("--num-samples", type=int, default=100)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--particles-trajectories", type=int, default=2,
                        help="trajectories the NumPy library runs per repeat (it is sequential)")
    parser.add_argument("--float64", action="store_true")
    parser.add_argument("--skip-particles", action="store_true")
    parser.add_argument("--skip-cuthbert", action="store_true")
    args = parser.parse_args()
    if args.float64:
        jax.config.update("jax_enable_x64", True)
    dtype = jnp.float64 if args.float64 else jnp.float32

    rng = np.random.default_rng(0)
    model = Model(rng)
    actions = rng.normal(size=(args.batch, args.steps, 1))
    observations = np.stack([model.simulate(rng, a)[1] for a in actions])
    exact = np.array([kalman_log_likelihood(model, o, a) for o, a in zip(observations, actions)])
    inputs = (jax.random.split(jax.random.key(0), args.batch), jnp.asarray(observations, dtype),
              jnp.asarray(actions, dtype))

    jitted = {"embrl_jax": make_embrl(model, args.num_particles, args.num_samples, dtype)}
    if not args.skip_cuthbert:
        jitted["cuthbert"] = make_cuthbert(model, args.num_particles, args.num_samples, dtype)
    compile_s, fns, log_lik_error = {}, {}, {}
    for name, fn in jitted.items():
        compile_s[name], compiled = compile_seconds(fn, *inputs)
        log_lik, paths = block(compiled(*inputs))
        assert paths.shape == (args.batch, args.num_samples, args.steps + 1, 4), (name, paths.shape)
        log_lik_error[name] = float(np.mean(np.asarray(log_lik) - exact))
        fns[name] = functools.partial(compiled, *inputs)
    per_call = {name: args.batch for name in fns}
    if not args.skip_particles:
        numpy_run = make_particles(model, args.num_particles, args.num_samples)
        order = itertools.cycle(range(args.batch))
        errors = []

        def run_numpy():
            for _ in range(args.particles_trajectories):
                b = next(order)
                log_lik, paths = numpy_run(observations[b], actions[b])
                assert paths.shape == (args.num_samples, args.steps + 1, 4), paths.shape
                errors.append(log_lik - exact[b])

        fns["particles"] = run_numpy
        per_call["particles"] = args.particles_trajectories

    medians = interleaved_medians(fns, args.repeats)
    if not args.skip_particles:
        log_lik_error["particles"] = float(np.mean(errors))
    per_traj = {name: medians[name] / per_call[name] for name in fns}
    ours = per_traj["embrl_jax"]
    notes = {
        "embrl_jax": "PF + exact FFBSi, jit(vmap) over B",
        "cuthbert": "PF + exact backward sampling, jit(vmap) over B; o_0 through one extra dummy step",
        "particles": f"PF + backward_sampling_ON2 (exact), one trajectory at a time ({args.particles_trajectories} "
                     "per repeat)",
    }
    print(
        f"\nT={args.steps}, D=4, O=2, N={args.num_particles}, M={args.num_samples}, B={args.batch}, "
        f"{jnp.dtype(dtype).name}, median of {args.repeats} interleaved repeats; {machine()}\n"
    )
    print("| library | per trajectory (ms) | time / embrl_jax | compile (s) | mean log p^ - exact | what runs |")
    print("|---|---|---|---|---|---|")
    for name, t in per_traj.items():
        comp = f"{compile_s[name]:.1f}" if name in compile_s else "-"
        print(f"| {name} | {1e3 * t:.1f} | {t / ours:.1f}x | {comp} | {log_lik_error[name]:+.3f} | {notes[name]} |")


if __name__ == "__main__":
    main()
