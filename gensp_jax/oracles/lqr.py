"""Exact oracles for linear-Gaussian tasks (`gensp_jax.tasks.linear.LinearParams`).

Conventions: policy u_t = -K_t x_t; per-step reward r = -(x'Qx + u'Ru); return
sum_{t<H} gamma^t r_t; x0 ~ N(0, S0) with S0 = init_chol init_chol'; w ~ N(0, W) with
W = noise_chol noise_chol'. All functions take ONE task; vmap them over a family.

- `riccati`: finite-horizon discounted Riccati recursion, the optimal (time-varying, linear)
  policy among all policies, and J* in closed form including the noise term.
- `linear_policy_return`: the exact expected return of any linear feedback law, time-varying
  `[H, m, n]` or stationary `[m, n]`, by propagating the state covariance.
- `stationary_gain`: the discounted infinite-horizon (DARE) gain: the MATLAB section's `lqr`.
- `grid_search_gain`: the Python lab's brute-force search of a stationary scalar gain.
- `averaged_model_gain`: the MATLAB section's "generalist LQR" designed on the mean model.
- `series_gain_coefficients`: the Mathematica section's Taylor series of the optimal gain in a
  task parameter, computed with JAX forward-mode derivatives.
- `care_scalar_gain`, `care_scalar_series_coefficients`: the Mathematica section as written,
  the continuous-time scalar law K(a) = R^-1 B^T P (continuous algebraic Riccati equation) and
  its Taylor series around a0 (for b = q = 1, r = 0.1: a + sqrt(a^2 + 10)).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct

from gensp_jax.tasks.linear import LinearParams


@struct.dataclass
class RiccatiSolution:
    """P `[H+1, n, n]` and c `[H+1]`: V_t(x) = -(x'P_t x + c_t); K `[H, m, n]`: u_t = -K_t x_t;
    J: the optimal expected return from x0 ~ N(0, S0)."""

    P: jax.Array
    c: jax.Array
    K: jax.Array
    J: jax.Array


def _cov(chol: jax.Array) -> jax.Array:
    return chol @ chol.T


def _gain(task: LinearParams, P: jax.Array, gamma: float) -> jax.Array:
    """Greedy gain against cost-to-go matrix P: K = gamma (R + gamma B'PB)^-1 B'PA."""
    A, B, R = task.A, task.B, task.R
    return gamma * jnp.linalg.solve(R + gamma * B.T @ P @ B, B.T @ P @ A)


def _bellman(task: LinearParams, P: jax.Array, K: jax.Array, gamma: float) -> jax.Array:
    """Cost-to-go matrix of playing K now and then having cost-to-go P (Joseph form)."""
    Acl = task.A - task.B @ K
    return task.Q + K.T @ task.R @ K + gamma * Acl.T @ P @ Acl


def riccati(task: LinearParams, gamma: float, horizon: int) -> RiccatiSolution:
    """Backward recursion from P_H = 0, c_H = 0."""
    n = task.A.shape[0]
    W = _cov(task.noise_chol)

    def backward(carry, _):
        P, c = carry
        K = _gain(task, P, gamma)
        P_new = _bellman(task, P, K, gamma)
        c_new = gamma * (c + jnp.trace(P @ W))
        return (P_new, c_new), (P_new, c_new, K)

    init = (jnp.zeros((n, n), task.A.dtype), jnp.zeros((), task.A.dtype))
    _, (Ps, cs, Ks) = jax.lax.scan(backward, init, None, length=horizon)
    # scan ran t = H-1 .. 0; flip to time order and append the terminal P_H = 0, c_H = 0.
    P = jnp.concatenate([Ps[::-1], init[0][None]], axis=0)
    c = jnp.concatenate([cs[::-1], init[1][None]], axis=0)
    K = Ks[::-1]
    J = -(jnp.trace(P[0] @ _cov(task.init_chol)) + c[0])
    return RiccatiSolution(P=P, c=c, K=K, J=J)


def optimal_return(task: LinearParams, gamma: float, horizon: int) -> jax.Array:
    """J_i(pi_i*) `[]`: the exact optimum over all (also nonlinear) policies."""
    return riccati(task, gamma, horizon).J


def linear_policy_return(task: LinearParams, K: jax.Array, gamma: float, horizon: int) -> jax.Array:
    """Exact expected return `[]` of u_t = -K_t x_t; K is `[H, m, n]` or stationary `[m, n]`."""
    Ks = jnp.broadcast_to(K, (horizon,) + K.shape[-2:])
    W = _cov(task.noise_chol)

    def forward(carry, K_t):
        S, disc = carry
        r = -jnp.trace((task.Q + K_t.T @ task.R @ K_t) @ S)
        Acl = task.A - task.B @ K_t
        return (Acl @ S @ Acl.T + W, disc * gamma), disc * r

    init = (_cov(task.init_chol), jnp.ones((), task.A.dtype))
    _, rewards = jax.lax.scan(forward, init, Ks)
    return jnp.sum(rewards)


def stationary_gain(task: LinearParams, gamma: float, iters: int = 2000) -> jax.Array:
    """Discounted DARE gain `[m, n]` by value iteration from P = Q (differentiable; unstable
    open-loop tasks converge as long as (sqrt(gamma) A, B) is stabilizable)."""

    def body(_, P):
        return _bellman(task, P, _gain(task, P, gamma), gamma)

    P = jax.lax.fori_loop(0, iters, body, task.Q)
    return _gain(task, P, gamma)


def grid_search_gain(task: LinearParams, gamma: float, horizon: int, ks: jax.Array):
    """The lab's `tune_specialist` for a scalar task, scored exactly instead of by 32 noisy
    episodes: best u = k x over the grid `ks [G]`. Returns (k `[]`, its return `[]`)."""
    returns = jax.vmap(lambda k: linear_policy_return(task, -k.reshape(1, 1), gamma, horizon))(ks)
    best = jnp.argmax(returns)
    return ks[best], returns[best]


def averaged_model_gain(family_params: LinearParams, gamma: float, weights=None) -> jax.Array:
    """"Generalist LQR": the stationary gain `[m, n]` designed on the rho-weighted mean of the
    family's discrete (A, B, Q, R)."""
    n = family_params.A.shape[0]
    w = jnp.full((n,), 1.0 / n) if weights is None else weights
    mean = jax.tree.map(lambda p: jnp.tensordot(w, p, axes=1), family_params)
    return stationary_gain(mean, gamma)


def series_gain_coefficients(task_of, a0: float, order: int, gamma: float) -> jax.Array:
    """Taylor coefficients `[order + 1]` of the scalar optimal stationary gain k(a) (u = k x)
    around a0, where `task_of(a) -> LinearParams` builds the task with parameter a.

    k(a) ~= sum_j coef[j] (a - a0)^j; derivatives by nested `jax.jacfwd` through the
    value-iteration DARE solver (the Mathematica section does this symbolically).
    """
    k = lambda a: -stationary_gain(task_of(a), gamma)[0, 0]
    coefs, f = [], k
    for j in range(order + 1):
        coefs.append(f(jnp.asarray(a0, jnp.float32)) / math.factorial(j))
        f = jax.jacfwd(f)
    return jnp.stack(coefs)


def series_gain(coefs: jax.Array, a: jax.Array, a0: float) -> jax.Array:
    """Evaluate the series at `a` (any shape): the low-order descriptor-conditioned generalist."""
    a = jnp.asarray(a)
    powers = (a[..., None] - a0) ** jnp.arange(coefs.shape[0]).reshape((1,) * a.ndim + (-1,))
    return powers @ coefs


def care_scalar_gain(a, b: float = 1.0, q: float = 1.0, r: float = 0.1) -> jax.Array:
    """The Mathematica section's law: K(a) = R^-1 B^T P `[...]` (the shape of `a`) of the
    continuous-time scalar system x' = a x + b u with cost integral(q x^2 + r u^2), u = -K x.

    P is the stabilizing (positive) root of the algebraic Riccati equation
    2 a p - (b^2 / r) p^2 + q = 0, so K(a) = (a + sqrt(a^2 + b^2 q / r)) / b, and the closed loop
    a - b K(a) = -sqrt(a^2 + b^2 q / r) is stable; for b = q = 1, r = 0.1: K(a) = a + sqrt(a^2 + 10).
    Needs b != 0, q > 0, r > 0. Continuous time, undiscounted: not the discrete discounted gain
    of `stationary_gain` / `series_gain_coefficients`, which the linear families use.
    """
    a = jnp.asarray(a, jnp.result_type(float))
    p = r * (a + jnp.sqrt(a * a + b * b * q / r)) / (b * b)
    return b * p / r


def care_scalar_series_coefficients(a0: float = 0.0, order: int = 2, b: float = 1.0, q: float = 1.0,
                                    r: float = 0.1) -> jax.Array:
    """Taylor coefficients `[order + 1]` of `care_scalar_gain` around a0: the Mathematica
    section's `Series[k[a], {a, a0, order}]`, K(a) ~= sum_j coef[j] (a - a0)^j (evaluate with
    `series_gain(coefs, a, a0)`). Nested `jax.jacfwd` of the closed form; at a0 = 0 they are
    sqrt(q / r), 1 / b, sqrt(r / q) / (2 b^2), 0, ... (b > 0): for b = q = 1, r = 0.1,
    sqrt(10) + a + a^2 / (2 sqrt(10)).
    """
    f = lambda a: care_scalar_gain(a, b, q, r)
    coefs = []
    for j in range(order + 1):
        coefs.append(f(jnp.asarray(a0, jnp.result_type(float))) / math.factorial(j))
        f = jax.jacfwd(f)
    return jnp.stack(coefs)
