"""Action distributions for the stochastic trainers (PPO, BC): pure functions of the network's
output. Written here rather than taken from brax: brax's `ParametricDistribution` has no
categorical, estimates the tanh-Gaussian's entropy by sampling, and has no action masks,
which the multi-embodiment families need (masked dimensions must not reach the loss or
entropy).

Gaussian: `out [..., 2 act_dim]` = (mean, log_std - log_std_offset) for a state-dependent std
(the offset sets the initial std of a network whose output starts near 0), or `out
[..., act_dim]` plus a learned `log_std [act_dim]` for a state-independent one. With `tanh`, the
sampled pre-activation u is squashed a = scale tanh(u); log-probs are of u with the change of
variables, entropies are of the Gaussian on u (a standard surrogate: the tanh term has no
closed form).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

LOG_2PI = math.log(2.0 * math.pi)


@dataclasses.dataclass(frozen=True)
class Gaussian:
    """Diagonal Gaussian over `act_dim` dims, optional tanh squashing to [-scale, scale]."""

    act_dim: int
    tanh: bool = False
    scale: float = 1.0
    min_log_std: float = -5.0
    max_log_std: float = 2.0
    log_std_offset: float = 0.0

    def split(self, out, log_std=None):
        mean = out[..., : self.act_dim]
        ls = (out[..., self.act_dim:] + self.log_std_offset if log_std is None
              else jnp.broadcast_to(log_std, mean.shape))
        return mean, jnp.clip(ls, self.min_log_std, self.max_log_std)

    def sample(self, key, out, log_std=None):
        """Pre-squash sample u `[..., act_dim]` (what log_prob takes)."""
        mean, ls = self.split(out, log_std)
        return mean + jnp.exp(ls) * jax.random.normal(key, mean.shape)

    def log_prob(self, out, u, log_std=None, mask=None):
        """`[...]` log-density of the pre-squash u (with the tanh Jacobian when squashing); dims
        where `mask` is 0 contribute nothing."""
        mean, ls = self.split(out, log_std)
        lp = -0.5 * ((u - mean) / jnp.exp(ls)) ** 2 - ls - 0.5 * LOG_2PI
        if self.tanh:  # log |d a / d u| = log scale + log(1 - tanh(u)^2), computed stably
            lp = lp - (math.log(self.scale) + 2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u)))
        return jnp.sum(lp if mask is None else lp * mask, axis=-1)

    def entropy(self, out, log_std=None, mask=None):
        _, ls = self.split(out, log_std)
        h = ls + 0.5 * (1.0 + LOG_2PI)
        return jnp.sum(h if mask is None else h * mask, axis=-1)

    def postprocess(self, u):
        """The action the env receives."""
        return self.scale * jnp.tanh(u) if self.tanh else u

    def mode(self, out, log_std=None):
        """Deterministic action: the (squashed) mean."""
        return self.postprocess(self.split(out, log_std)[0])


@dataclasses.dataclass(frozen=True)
class Categorical:
    """Categorical over `n` actions from logits `[..., n]`; actions are int32 `[...]`."""

    n: int

    def sample(self, key, logits, log_std=None):
        return jax.random.categorical(key, logits)

    def log_prob(self, logits, a, log_std=None, mask=None):
        logp = jax.nn.log_softmax(logits)
        return jnp.take_along_axis(logp, a[..., None].astype(jnp.int32), axis=-1)[..., 0]

    def entropy(self, logits, log_std=None, mask=None):
        logp = jax.nn.log_softmax(logits)
        return -jnp.sum(jnp.exp(logp) * logp, axis=-1)

    def postprocess(self, a):
        return a

    def mode(self, logits, log_std=None):
        return jnp.argmax(logits, axis=-1).astype(jnp.int32)
