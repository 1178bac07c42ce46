"""The lesson's classical baselines for a linear-Gaussian family, each scored exactly per task."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from gensp_jax.oracles import lqr
from gensp_jax.tasks.linear import FamilySpec, LinearParams


def is_linear(spec: FamilySpec) -> bool:
    """True when the family has exact LQR oracles."""
    return isinstance(spec.train.params, LinearParams)


def oracle_returns(spec: FamilySpec, family=None) -> jax.Array:
    """J_i(pi_i*) `[N]` from the finite-horizon discounted Riccati recursion."""
    env, fam = spec.env, spec.train if family is None else family
    f = jax.vmap(functools.partial(lqr.optimal_return, gamma=env.discount, horizon=env.horizon))
    return f(fam.params)


def linear_baselines(spec: FamilySpec, family=None, series_order: int = 2, n_train=None) -> dict[str, jax.Array]:
    """Per-task exact returns `[N]` of the lesson's linear designs on `family` (default: train).
    Pure and traceable: jit it (or call it inside a jitted evaluation).

    - riccati_optimal: the time-varying optimum (the oracle itself);
    - lqr_specialist: each task's own stationary discounted LQR gain (MATLAB `K_spec{i}`);
    - lqr_averaged_model: one gain designed on the training tasks' mean model (MATLAB `K_gen`);
    - grid_search (scalar families): the lab's stationary k on linspace(-5, 0, 51);
    - series_order{k} (scalar families): the Taylor series of k(a) around the training mean a0,
      a descriptor-conditioned generalist of order k (order 1 and `series_order`).

    n_train: the real training tasks when `spec.train` is padded with weight-0 ghost tasks (a
    sweep group's evaluation; traced), so the series' a0 is their mean; None: all tasks.
    """
    env = spec.env
    fam = spec.train if family is None else family
    g, H = env.discount, env.horizon
    ret = jax.vmap(lambda task, K: lqr.linear_policy_return(task, K, g, H))
    K_spec = jax.vmap(lambda t: lqr.stationary_gain(t, g))(fam.params)
    K_avg = lqr.averaged_model_gain(spec.train.params, g, spec.train.weights)
    n = fam.n_tasks
    out = {
        "riccati_optimal": jax.vmap(lambda t: lqr.optimal_return(t, g, H))(fam.params),
        "lqr_specialist": ret(fam.params, K_spec),
        "lqr_averaged_model": ret(fam.params, jnp.broadcast_to(K_avg, (n,) + K_avg.shape)),
    }
    if env.obs_dim == 1 and env.act_dim == 1:
        ks = jnp.linspace(-5.0, 0.0, 51)
        out["grid_search"] = jax.vmap(lambda t: lqr.grid_search_gain(t, g, H, ks)[1])(fam.params)
        a = fam.params.A[:, 0, 0]
        a_train = spec.train.params.A[:, 0, 0]
        a0 = jnp.mean(a_train, where=None if n_train is None else jnp.arange(a_train.shape[0]) < n_train)
        p0 = spec.train[0]

        def task_of(a_):
            return p0.replace(A=jnp.reshape(a_, (1, 1)))

        for order in sorted({1, series_order}):
            coefs = lqr.series_gain_coefficients(task_of, a0, order, g)
            k = lqr.series_gain(coefs, a, a0)
            out[f"series_order{order}"] = ret(fam.params, -k[:, None, None])
    return out
