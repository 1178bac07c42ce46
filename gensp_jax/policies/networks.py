"""The one policy class: shared encoder f_phi(obs) + context encoder + control head g_omega.

Section 4/5 of the lesson: pi(a | s, c) = g_omega(f_phi(s), z_c). A generalist is one
parameter set of `PolicyNet` with a context; specialists are the same module with context
"none" and one task, parameters stacked on a leading `[N]` axis (see `population.py`).

f_phi is an MLP of the flat observation, or (`encoder="cnn"`) a conv stack of the image the
family's `obs_layout` locates in it (`image_slot`) beside the rest of the observation. z_c may
also be read from a task's instruction: token ids in the descriptor's place
(`context="instruction"`, `tasks.instructions`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from gensp_jax.errors import ConfigError, bounded

CONTEXTS = ("none", "task_id", "one_hot", "descriptor", "instruction")
CNN = "cnn"  # the one encoder given by name; any other encoder is a list of MLP widths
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
    indicator `[n_tasks]`; descriptor: an MLP of the normalized descriptor to `[dim]`;
    instruction: the descriptor holds token ids `[..., L]` (float32 of integers), embedded
    `[vocab_size, dim]` and mean-pooled over the non-padding tokens (`mean_pool`), then (with
    `hidden`) an MLP to `[dim]`.
    """

    kind: str
    n_tasks: int
    dim: int
    hidden: Sequence[int] = ()
    activation: str = "tanh"
    vocab_size: int = 0  # instruction: the vocabulary's size, padding (id 0) included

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
        if self.kind == "instruction":
            return self._instruction(descriptor)
        raise ConfigError("policy.context", f"unknown {self.kind!r}; allowed: {', '.join(CONTEXTS)}")

    def _instruction(self, descriptor):
        """Token ids `[..., L]` -> `[..., dim]`."""
        if self.vocab_size < 2:
            raise ConfigError("policy.context", f"instruction needs the family's vocabulary (vocab_size "
                              f"{self.vocab_size}); build the policy from PolicyConfig.bind(spec)")
        tokens = descriptor.astype(jnp.int32)
        z = mean_pool(nn.Embed(self.vocab_size, self.dim, name="embed")(tokens), tokens != 0)
        if self.hidden:
            z = MLP(tuple(self.hidden), self.activation, out=self.dim, name="mlp")(z)
        return z


def mean_pool(x, mask):
    """Mean of `x [..., L, D]` over the positions where `mask [..., L]` is True -> `[..., D]`;
    zeros where none is (an all-padding instruction)."""
    w = mask.astype(x.dtype)[..., None]
    return jnp.sum(x * w, axis=-2) / jnp.maximum(jnp.sum(w, axis=-2), 1.0)


def image_slot(obs_layout) -> tuple[int, int, int, int] | None:
    """(offset, H, W, C) of the image in a flat observation laid out as `obs_layout`
    (`((name, shape), ...)`, each part flattened row-major after the ones before it; an image is
    a part of shape (H, W, C)); None without a layout or an image. Several images: ValueError."""
    if obs_layout is None:
        return None
    offset, found = 0, []
    for name, shape in obs_layout:
        shape = tuple(int(d) for d in shape)
        if len(shape) == 3:
            found.append((name, (offset,) + shape))
        offset += math.prod(shape)
    if len(found) > 1:
        raise ValueError(f"obs_layout: {len(found)} images ({', '.join(n for n, _ in found)}); a policy reads one")
    return found[0][1] if found else None


def split_image(obs, image):
    """A flat observation `[..., D]` -> (pixels `[-1, H, W, C]` (the leading dims merged), state
    `[..., D - H*W*C]`: everything outside the image's slice, in order) for `image` =
    (offset, H, W, C)."""
    offset, h, w, c = image
    end = offset + h * w * c
    if obs.shape[-1] < end:
        raise ValueError(f"obs: {obs.shape[-1]} entries; the image ({h}x{w}x{c} at {offset}) needs {end}")
    pixels = obs[..., offset:end].reshape((-1, h, w, c))
    return pixels, jnp.concatenate([obs[..., :offset], obs[..., end:]], axis=-1)


class CNNEncoder(nn.Module):
    """f_phi of an image observation: `obs [..., D] -> [..., dense[-1]]` (`[..., conv features +
    state]` without `dense`).

    The image slice (`image` = (offset, H, W, C), see `image_slot`) goes through `channels`
    convolutions (square `kernels`, `strides`, SAME padding, `activation` after each), is
    flattened and concatenated with the rest of the observation (anything a caller appends
    after the family's observation included, e.g. PPO critic's time), then an MLP `dense`."""

    image: tuple[int, int, int, int]
    channels: Sequence[int] = (16, 32)
    kernels: Sequence[int] = (3, 3)
    strides: Sequence[int] = (2, 2)
    dense: Sequence[int] = (64,)
    activation: str = "tanh"

    @nn.compact
    def __call__(self, obs):
        act = ACTIVATIONS[self.activation]
        pixels, state = split_image(obs, self.image)
        x = pixels
        for i, (width, k, s) in enumerate(zip(self.channels, self.kernels, self.strides)):
            x = act(nn.Conv(width, (k, k), strides=(s, s), padding="SAME", name=f"conv_{i}")(x))
        x = x.reshape(obs.shape[:-1] + (-1,))
        return MLP(tuple(self.dense), self.activation, name="dense")(jnp.concatenate([x, state], axis=-1))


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
    image: tuple[int, int, int, int] | None = None  # (offset, H, W, C) of the image a cnn reads
    cnn_channels: Sequence[int] = (16, 32)
    cnn_kernels: Sequence[int] = (3, 3)
    cnn_strides: Sequence[int] = (2, 2)
    cnn_dense: Sequence[int] = (64,)
    vocab_size: int = 0
    freeze_encoder: bool = False  # the encoder's params read through stop_gradient (the hybrid's heads)

    @nn.compact
    def __call__(self, obs, task_id, descriptor):
        feats = self._encoder()(obs)
        z = ContextEncoder(self.context, self.n_tasks, self.context_dim, tuple(self.context_hidden),
                           self.activation, self.vocab_size, name="context")(task_id, descriptor)
        out = self._head("", feats, z, task_id, self.act_dim)
        if self.skip_dim:
            skip = self._skip(obs, z)
            out = out + jnp.pad(skip, [(0, 0)] * (skip.ndim - 1) + [(0, self.act_dim - self.skip_dim)])
        if self.value_head:
            return out, self._head("value_", feats, z, task_id, 1)[..., 0]
        return out

    def _encoder(self) -> nn.Module:
        """f_phi: the MLP of `encoder`'s widths, or the `CNNEncoder` of the image. With
        `freeze_encoder` its params are read through `stop_gradient`: no gradient reaches them,
        while gradients still flow through the features to the observation (a differentiable
        rollout's path through the dynamics)."""
        if self.encoder != CNN:
            cls, args = MLP, (tuple(self.encoder), self.activation)
        elif self.image is None:
            raise ConfigError("policy.encoder", "cnn needs the image's place in the observation (PolicyNet.image); "
                              "build the policy from PolicyConfig.bind(spec)")
        else:
            cls, args = CNNEncoder, (tuple(self.image), tuple(self.cnn_channels), tuple(self.cnn_kernels),
                                     tuple(self.cnn_strides), tuple(self.cnn_dense), self.activation)
        if self.freeze_encoder:
            cls = nn.map_variables(cls, "params", trans_in_fn=jax.lax.stop_gradient, init=True)
        return cls(*args, name="encoder")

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


def internal(default):
    """A config dataclass field that holds a fact of the family, set by code (`PolicyConfig.bind`),
    never by a user: the config schema refuses it as an unknown key."""
    return dataclasses.field(default=default, metadata={"internal": True})


def is_internal(field: dataclasses.Field) -> bool:
    return bool(field.metadata.get("internal"))


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    """Validated `policy` config group (see `gensp_jax/configs/policy/*.yaml`).

    encoder: MLP widths, or "cnn" (the `cnn_*` conv stack of the family's image observation);
    `obs_layout` and `vocab_size` are the family's (`bind`), not config keys."""

    encoder: tuple[int, ...] | str = ()
    context: str = "task_id"
    context_dim: int = bounded(4, ge=1)
    context_hidden: tuple[int, ...] = ()
    head: str = "concat"
    head_hidden: tuple[int, ...] = (32,)
    activation: str = "tanh"
    head_penalty: float = bounded(0.0, ge=0)
    linear_skip: bool = False
    cnn_channels: tuple[int, ...] = (16, 32)  # output channels of each convolution
    cnn_kernels: tuple[int, ...] = (3, 3)     # square kernel size of each
    cnn_strides: tuple[int, ...] = (2, 2)     # stride of each
    cnn_dense: tuple[int, ...] = (64,)        # MLP widths on [conv features, rest of the observation]
    obs_layout: tuple | None = internal(None)
    vocab_size: int = internal(0)
    freeze_encoder: bool = internal(False)  # the hybrid's heads: the actor's encoder takes no gradient

    def shapes_depend_on_n(self) -> bool:
        """Whether the generalist's parameter shapes depend on the number of tasks N (a task-id
        embedding table, a one-hot input, one head per task): decided here only; a sweep pads
        N to its largest only where they do not."""
        return self.context in ("task_id", "one_hot") or self.head == "multihead"

    def bind(self, spec) -> "PolicyConfig":
        """A copy holding the facts of family `spec` (a `FamilySpec`) that the net's shapes need:
        its `obs_layout` (where a cnn's image lies) and its vocabulary's size (an instruction
        context's embedding). Raises `ConfigError` for a cnn without an image in the layout, an
        instruction context without instructions, or a layout that is not the observation's."""
        layout = normalized_layout(spec.obs_layout)
        if self.encoder == CNN:
            _check_image(spec.name, layout, spec.env.obs_dim)
        instructions = getattr(spec, "instructions", None)
        if self.context == "instruction" and instructions is None:
            raise ConfigError("policy.context", f"instruction reads each task's instruction; family {spec.name} "
                              "declares none (use task_id, one_hot, descriptor or none)")
        vocab = 0 if instructions is None else len(instructions.vocabulary)
        return dataclasses.replace(self, obs_layout=layout, vocab_size=vocab)

    def build(self, act_dim: int, n_tasks: int, specialist: bool = False,
              value_head: bool = False, out_scale: float = 1.0, critic: bool = False,
              skip_dim: int | None = None) -> PolicyNet:
        """The generalist's net, or (specialist=True) the same net with context none, one task.
        With `linear_skip`, the skip feeds the first `skip_dim` outputs (default all `act_dim`);
        `critic=True` builds a value net of the same architecture (no skip, and its encoder trains
        even under `freeze_encoder`, which freezes the actor's only). A cnn encoder or an
        instruction context needs the family's facts: build from `bind(spec)`."""
        return PolicyNet(
            act_dim=act_dim, n_tasks=1 if specialist else n_tasks, encoder=self.encoder,
            context="none" if specialist else self.context, context_dim=self.context_dim,
            context_hidden=self.context_hidden, head=self.head, head_hidden=self.head_hidden,
            activation=self.activation, value_head=value_head, out_scale=out_scale,
            skip_dim=0 if critic or not self.linear_skip else (act_dim if skip_dim is None else skip_dim),
            image=image_slot(self.obs_layout) if self.encoder == CNN else None, cnn_channels=self.cnn_channels,
            cnn_kernels=self.cnn_kernels, cnn_strides=self.cnn_strides, cnn_dense=self.cnn_dense,
            vocab_size=self.vocab_size, freeze_encoder=self.freeze_encoder and not critic,
        )


def normalized_layout(obs_layout) -> tuple | None:
    """`((name, shape), ...)` as hashable tuples of a str and ints (None stays None)."""
    if obs_layout is None:
        return None
    return tuple((str(name), tuple(int(d) for d in shape)) for name, shape in obs_layout)


def _check_image(family: str, layout, obs_dim: int) -> None:
    """A cnn's family must lay out exactly one image within its observation (ConfigError)."""
    try:
        image = image_slot(layout)
    except ValueError as e:
        raise ConfigError("policy.encoder", f"cnn reads one image; family {family}: {e}") from None
    if image is None:
        parts = "a flat vector" if layout is None else ", ".join(f"{k} {list(v)}" for k, v in layout)
        raise ConfigError("policy.encoder", f"cnn reads an image observation; family {family}'s observation "
                          f"has none ({parts}): give MLP widths (policy.encoder=[64]) or a family with images "
                          "(reacher_depth)")
    size = sum(math.prod(shape) for _, shape in layout)
    if size != obs_dim:
        raise ConfigError("family", f"{family}: its obs_layout {layout} covers {size} entries, its observation "
                          f"has {obs_dim}")
