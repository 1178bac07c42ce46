"""The MATLAB section's second-order joints (section 9), discretized exactly.

Task i (i = 0..N-1, possibly fractional for held-out tasks): wn = 2 + 0.5 i, zeta = 0.4 + 0.1 i,
A_c = [[0, 1], [-wn^2, -2 zeta wn]], B_c = [0, 1]^T, continuous cost x'Qx + u'Ru with Q = I,
R = 0.1. Zero-order hold at step dt gives A = e^{A_c dt}, B = int_0^dt e^{A_c s} ds B_c; the
per-step cost is the continuous cost times dt (a Riemann sum of the cost integral).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from gensp_jax.tasks.base import make_family, nearest_task
from gensp_jax.tasks.linear import FamilySpec, LinearGaussianEnv, LinearParams, default_heldout


def joint_continuous(index) -> tuple[jax.Array, jax.Array]:
    """Continuous-time (A_c `[2, 2]`, B_c `[2, 1]`) of joint `index`."""
    wn = 2.0 + 0.5 * index
    zeta = 0.4 + 0.1 * index
    A = jnp.array([[0.0, 1.0], [-(wn**2), -2.0 * zeta * wn]], jnp.float32)
    B = jnp.array([[0.0], [1.0]], jnp.float32)
    return A, B


def zoh(A_c: jax.Array, B_c: jax.Array, dt: float) -> tuple[jax.Array, jax.Array]:
    """Exact zero-order-hold discretization via the block matrix exponential."""
    n, m = B_c.shape
    M = jnp.zeros((n + m, n + m), A_c.dtype).at[:n, :n].set(A_c).at[:n, n:].set(B_c)
    E = jax.scipy.linalg.expm(M * dt)
    return E[:n, :n], E[:n, n:]


def joint_params(indices, dt, q, r, noise_std, x0_std) -> LinearParams:
    """`[N]`-stacked discretized joints for `indices [N]`."""
    idx = jnp.asarray(indices, jnp.float32)
    A_c, B_c = jax.vmap(joint_continuous)(idx)
    A, B = jax.vmap(zoh, in_axes=(0, 0, None))(A_c, B_c, dt)
    n = idx.shape[0]
    eye = jnp.broadcast_to(jnp.eye(2, dtype=jnp.float32), (n, 2, 2))
    return LinearParams(
        A=A, B=B, Q=eye * (q * dt), R=jnp.full((n, 1, 1), r * dt, jnp.float32),
        noise_chol=eye * noise_std, init_chol=eye * x0_std,
    )


def joint2(
    n_tasks: int = 4, dt: float = 0.05, horizon: int = 200, gamma: float = 0.995, q: float = 1.0,
    r: float = 0.1, noise_std: float = 0.01, x0_std: float = 1.0, heldout_index=None,
) -> FamilySpec:
    """N second-order joints with the MATLAB formulas; descriptor [wn, zeta]."""
    idx = np.arange(n_tasks, dtype=np.float64)
    held = default_heldout(idx) if heldout_index is None else np.asarray(heldout_index, float)
    env = LinearGaussianEnv(obs_dim=2, act_dim=1, horizon=int(horizon), discount=float(gamma))

    def raw(indices):
        i = np.asarray(indices, np.float64)
        return np.stack([2.0 + 0.5 * i, 0.4 + 0.1 * i], axis=1)

    ref = raw(idx)

    def family(indices, ids):
        d = raw(indices)
        ids = nearest_task(d, ref) if ids is None else ids
        return make_family(joint_params(indices, dt, q, r, noise_std, x0_std), d, ref, ids, ("wn", "zeta"))

    return FamilySpec("joint2", env, family(idx, np.arange(n_tasks)), family(held, None))
