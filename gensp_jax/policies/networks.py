"""The one policy class: shared encoder f_phi(obs) + context encoder + control head g_omega.

Section 4/5 of the lesson: pi(a | s, c) = g_omega(f_phi(s), z_c). A generalist is one
parameter set of `PolicyNet` with a context; specialists are the same module with context
"none" and one task, parameters stacked on a leading `[N]` axis (see `population.py`).
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from gensp_jax.errors import ConfigError, bounded

CONTEXTS = ("none", "task_id", "one_hot", "descriptor")
HEADS = ("concat", "multihead", "film")
ACTIVATIONS = {"tanh": nn.tanh, "relu": nn.relu, "gelu": nn.gelu, "silu": nn.silu}


class MLP(nn.Module):
    """Dense layers `hidden` with `activation` between them; `out` (if set) is a last linear layer."""

    hidden: Sequence[int]
    activation: str = "tanh"
    out: int | None = None
    out_scale: float = 1.0

    @nn.compact
    def __call__(self, x):
        act = ACTIVATIONS[self.activation]
        for width in self.hidden:
            x = act(nn.Dense(width)(x))
        if self.out is not None:
            init = nn.initializers.variance_scaling(self.out_scale, "fan_in", "truncated_normal")
            x = nn.Dense(self.out, kernel_init=init)(x)
        return x


class ContextEncoder(nn.Module):
    """z_c from the task's id and descriptor. `none` gives a `[0]` vector.

    task_id: learned embedding `[n_tasks, dim]` (the lab's nn.Embedding); one_hot: the raw
    indicator `[n_tasks]`; descriptor: an MLP of the normalized descriptor to `[dim]`.
    """

    kind: str
    n_tasks: int
    dim: int
    hidden: Sequence[int] = ()
    activation: str = "tanh"

    @nn.compact
    def __call__(self, task_id, descriptor):
        if self.kind == "none":
            return jnp.zeros(task_id.shape + (0,), jnp.float32)
        if self.kind == "task_id":
            embed = nn.Embed(self.n_tasks, self.dim, name="embed")
            if self.n_tasks == 1:  # flax broadcasts its one row to task_id.shape + (dim,), which
                return embed(task_id[..., None])[..., 0, :]  # fails for a scalar id: give it a trailing axis
            return embed(task_id)
        if self.kind == "one_hot":
            return jax.nn.one_hot(task_id, self.n_tasks)
        if self.kind == "descriptor":
            return MLP(tuple(self.hidden), self.activation, out=self.dim, name="mlp")(descriptor)
        raise ConfigError("policy.context", f"unknown {self.kind!r}; allowed: {', '.join(CONTEXTS)}")


class PolicyNet(nn.Module):
    """`(obs [..., obs_dim], task_id [...] int, descriptor [..., C]) -> out [..., act_dim]`
    (and, with `value_head`, also a value `[...]` from a second head on the same encoder).

    `out` is the action of a deterministic policy, or a distribution's parameters (means,
    log-stds, logits) for the stochastic ones in `distributions.py`. Heads: `concat` feeds
    [f(s), z_c] to an MLP (the lab's generalist); `multihead` puts one linear head w_i per task
    on the shared features (penalized by Omega(w_i) = ||w_i||^2, see `head_penalty`), z_c
    concatenated to the features when a context is set; `film` modulates the features with a
    scale and shift predicted from z_c, then an MLP.

    `skip_dim > 0` adds a linear feedback path to the action, `out[..., :skip_dim] += obs @ W(z_c)` with
    `W(z_c) = W_0 + D(z_c)` (`[obs_dim, skip_dim]`, `D` linear in z_c, both initialized at 0): a
    context-dependent gain that no saturating activation can flatten. Linear-Gaussian tasks
    have linear optimal laws u = -K_i x whose gains differ by task, so with it the net represents
    every task's optimum exactly; on others it is a residual linear policy under the MLP. It
    feeds the action (Gaussian means, logits), not log-stds nor a value head.
    """

    act_dim: int
    n_tasks: int = 1
    encoder: Sequence[int] = ()
    context: str = "none"
    context_dim: int = 4
    context_hidden: Sequence[int] = ()
    head: str = "concat"
    head_hidden: Sequence[int] = (32,)
    activation: str = "tanh"
    value_head: bool = False
    out_scale: float = 1.0   # variance scale of the last layer's init (PPO's actors start small)
    skip_dim: int = 0        # linear skip into the first `skip_dim` outputs (0: none)

    @nn.compact
    def __call__(self, obs, task_id, descriptor):
        feats = MLP(tuple(self.encoder), self.activation, name="encoder")(obs)
        z = ContextEncoder(self.context, self.n_tasks, self.context_dim, tuple(self.context_hidden),
                           self.activation, name="context")(task_id, descriptor)
        out = self._head("", feats, z, task_id, self.act_dim)
        if self.skip_dim:
            skip = self._skip(obs, z)
            out = out + jnp.pad(skip, [(0, 0)] * (skip.ndim - 1) + [(0, self.act_dim - self.skip_dim)])
        if self.value_head:
            return out, self._head("value_", feats, z, task_id, 1)[..., 0]
        return out

    def _skip(self, obs, z):
        """`obs @ (W_0 + D(z))`: `[..., obs_dim] -> [..., skip_dim]`."""
        obs_dim, out_dim = obs.shape[-1], self.skip_dim
        w0 = self.param("skip_w", nn.initializers.zeros, (obs_dim, out_dim))
        w = jnp.broadcast_to(w0, z.shape[:-1] + (obs_dim, out_dim))
        if z.shape[-1]:
            dw = nn.Dense(obs_dim * out_dim, kernel_init=nn.initializers.zeros, use_bias=False,
                          name="skip_gain")(z)
            w = w + dw.reshape(z.shape[:-1] + (obs_dim, out_dim))
        return jnp.einsum("...o,...oa->...a", obs, w)

    def _scale(self, prefix):
        return 1.0 if prefix else self.out_scale

    def _head(self, prefix, feats, z, task_id, out_dim):
        if self.head == "concat":
            return MLP(tuple(self.head_hidden), self.activation, out=out_dim, out_scale=self._scale(prefix),
                       name=f"{prefix}head")(jnp.concatenate([feats, z], axis=-1))
        if self.head == "film":
            if z.shape[-1]:
                width = feats.shape[-1]
                film = nn.Dense(2 * width, kernel_init=nn.initializers.zeros, name=f"{prefix}film")(z)
                scale, shift = jnp.split(film, 2, axis=-1)
                feats = feats * (1.0 + scale) + shift
            return MLP(tuple(self.head_hidden), self.activation, out=out_dim, out_scale=self._scale(prefix),
                       name=f"{prefix}head")(feats)
        if self.head == "multihead":
            h = MLP(tuple(self.head_hidden), self.activation,
                    name=f"{prefix}trunk")(jnp.concatenate([feats, z], axis=-1))
            w = self.param(f"{prefix}heads_w", nn.initializers.variance_scaling(
                self._scale(prefix), "fan_in", "truncated_normal", batch_axis=(0,)),
                (self.n_tasks, h.shape[-1], out_dim))
            b = self.param(f"{prefix}heads_b", nn.initializers.zeros, (self.n_tasks, out_dim))
            return jnp.einsum("...f,...fa->...a", h, jnp.asarray(w)[task_id]) + jnp.asarray(b)[task_id]
        raise ConfigError("policy.head", f"unknown {self.head!r}; allowed: {', '.join(HEADS)}")


def head_penalty(params) -> jax.Array:
    """Omega = sum_i ||w_i||^2 over the multihead's per-task action heads (0 for other heads),
    wherever they sit in `params` (a policy's params, or a dict holding them)."""
    flat = jax.tree_util.tree_flatten_with_path(params)[0]
    sq = [jnp.sum(leaf ** 2) for path, leaf in flat
          if getattr(path[-1], "key", None) == "heads_w"]
    return sum(sq, jnp.zeros(()))


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    """Validated `policy` config group (see `gensp_jax/configs/policy/*.yaml`)."""

    encoder: tuple[int, ...] = ()
    context: str = "task_id"
    context_dim: int = bounded(4, ge=1)
    context_hidden: tuple[int, ...] = ()
    head: str = "concat"
    head_hidden: tuple[int, ...] = (32,)
    activation: str = "tanh"
    head_penalty: float = bounded(0.0, ge=0)
    linear_skip: bool = False

    def shapes_depend_on_n(self) -> bool:
        """Whether the generalist's parameter shapes depend on the number of tasks N (a task-id
        embedding table, a one-hot input, one head per task): decided here only; a sweep pads
        N to its largest only where they do not."""
        return self.context in ("task_id", "one_hot") or self.head == "multihead"

    def build(self, act_dim: int, n_tasks: int, specialist: bool = False,
              value_head: bool = False, out_scale: float = 1.0, critic: bool = False,
              skip_dim: int | None = None) -> PolicyNet:
        """The generalist's net, or (specialist=True) the same net with context none, one task.
        With `linear_skip`, the skip feeds the first `skip_dim` outputs (default all `act_dim`);
        `critic=True` builds a value net of the same architecture (no skip)."""
        return PolicyNet(
            act_dim=act_dim, n_tasks=1 if specialist else n_tasks, encoder=self.encoder,
            context="none" if specialist else self.context, context_dim=self.context_dim,
            context_hidden=self.context_hidden, head=self.head, head_hidden=self.head_hidden,
            activation=self.activation, value_head=value_head, out_scale=out_scale,
            skip_dim=0 if critic or not self.linear_skip else (act_dim if skip_dim is None else skip_dim),
        )
