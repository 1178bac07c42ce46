"""Linear-Gaussian task families: x' = A x + B u + w, r = -(x'Qx + u'Ru).

`LinearGaussianEnv` is the dynamics of one task; `scalar_linear` builds the lesson's Python-lab
family (section 6). `joint.py` builds the MATLAB section's second-order joints on the same env.
Both have exact oracles in `gensp_jax.oracles.lqr`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from gensp_jax.tasks.base import Env, TaskFamily, make_family, nearest_task


@struct.dataclass
class LinearParams:
    """One task (or `[N]` of them). Shapes for state dim n, action dim m.

    A `[n, n]`, B `[n, m]`, Q `[n, n]`, R `[m, m]`: dynamics and per-step cost;
    noise_chol `[n, n]`: w = noise_chol @ eps, eps ~ N(0, I); init_chol `[n, n]`: x0 likewise.
    """

    A: jax.Array
    B: jax.Array
    Q: jax.Array
    R: jax.Array
    noise_chol: jax.Array
    init_chol: jax.Array


@dataclasses.dataclass(frozen=True)
class LinearGaussianEnv(Env):
    """Fixed-horizon linear-Gaussian regulation; state is x `[n]`, fully observed. Continuous
    actions, one embodiment; its optimum is `oracles.lqr`'s (no `optimal_return` here)."""

    obs_dim: int
    act_dim: int
    horizon: int
    discount: float

    def reset(self, key: jax.Array, task: LinearParams) -> jax.Array:
        return task.init_chol @ jax.random.normal(key, (self.obs_dim,))

    def step(self, key: jax.Array, task: LinearParams, x: jax.Array, u: jax.Array):
        reward = -(x @ task.Q @ x + u @ task.R @ u)
        w = task.noise_chol @ jax.random.normal(key, (self.obs_dim,))
        x_next = task.A @ x + task.B @ u + w
        return x_next, reward, jnp.zeros((), bool)

    def observe(self, task: LinearParams, x: jax.Array) -> jax.Array:
        del task
        return x


@dataclasses.dataclass(frozen=True)
class FamilySpec:
    """What a family builder returns: the env and the train / held-out task families, and
    (where the family declares one) `sample_task(key) -> one task's params` drawn from its
    continuous task distribution (a domain-randomization generalist's, `uniform` over the
    training tasks' ranges); None where it has none (`train_distribution: tasks` still works:
    a draw of one of the N training tasks)."""

    name: str
    env: LinearGaussianEnv
    train: TaskFamily
    heldout: TaskFamily
    sample_task: Callable[[jax.Array], Any] | None = None
    # The observation's parts in order, ((name, shape), ...): flattened dict observations, and
    # images (a shape (H, W, C), row-major) that a `policy.encoder=cnn` reads; None: one vector.
    obs_layout: tuple | None = None
    instructions: Any = None  # a `tasks.instructions.InstructionSet` (policy.context=instruction), or None


def scalar_params(a, b, lam, noise_std, x0_std) -> LinearParams:
    """`[N]`-stacked scalar tasks from `a [N]` and shared scalars."""
    a = np.asarray(a, np.float32)
    n = a.shape[0]
    full = lambda v: np.full((n, 1, 1), v, np.float32)
    return LinearParams(
        A=a[:, None, None], B=full(b), Q=full(1.0), R=full(lam),
        noise_chol=full(noise_std), init_chol=full(x0_std),
    )


def default_heldout(values: np.ndarray) -> np.ndarray:
    """Midpoints between consecutive training values (interpolation) and one step beyond each end
    (extrapolation); with one training value, +-10% of it."""
    values = np.sort(np.asarray(values, np.float64))
    if values.size == 1:
        v = float(values[0])
        return np.array([v - 0.1 * abs(v or 1.0), v + 0.1 * abs(v or 1.0)])
    step = float(np.min(np.diff(values)))
    mids = 0.5 * (values[1:] + values[:-1])
    return np.concatenate([[values[0] - step], mids, [values[-1] + step]])


def scalar_linear(
    n_tasks: int = 5, a_min: float = 0.8, a_max: float = 1.1, b: float = 0.5, lam: float = 0.1,
    gamma: float = 0.99, horizon: int = 50, noise_std: float = 0.01, x0_std: float = 1.0,
    a_values=None, heldout_a=None,
) -> FamilySpec:
    """The lab's family: x' = a_i x + b u + w, r = -(x^2 + lam u^2), a_i = linspace(a_min, a_max, N).

    `a_values` (a list) overrides the linspace; `heldout_a` overrides `default_heldout`.
    Descriptor: [a, b].
    """
    a = np.linspace(a_min, a_max, n_tasks) if a_values is None else np.asarray(a_values, float)
    a_held = default_heldout(a) if heldout_a is None else np.asarray(heldout_a, float)
    env = LinearGaussianEnv(obs_dim=1, act_dim=1, horizon=int(horizon), discount=float(gamma))

    def family(values, reference, ids):
        raw = np.stack([values, np.full(len(values), b)], axis=1)
        ref = np.stack([reference, np.full(len(reference), b)], axis=1)
        ids = nearest_task(raw, ref) if ids is None else ids
        return make_family(scalar_params(values, b, lam, noise_std, x0_std), raw, ref, ids, ("a", "b"))

    train = family(a, a, np.arange(len(a)))
    heldout = family(a_held, a, None)
    return FamilySpec("scalar_linear", env, train, heldout)
