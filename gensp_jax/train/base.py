"""Trainer contract shared by every algorithm: pure `init` / `update` on a typed `TrainState`."""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from gensp_jax.tasks.base import Env, TaskFamily


@struct.dataclass
class TrainState:
    """Everything an update reads and writes, so a checkpoint of it resumes exactly.

    params: the policy's (flax) params; opt_state: optax state; key: `[2]` uint32 PRNG key;
    step: `[]` int32 updates done.
    """

    params: Any
    opt_state: Any
    key: jax.Array
    step: jax.Array


class Trainer(NamedTuple):
    """`init(key, family) -> TrainState`; `update(state, family) -> (state, metrics dict)`."""

    init: Callable[[jax.Array, TaskFamily], TrainState]
    update: Callable[[TrainState, TaskFamily], tuple[TrainState, dict]]


def init_policy_params(net: nn.Module, key, env: Env, family: TaskFamily):
    """Initialize `net` on one dummy observation of the family's shapes."""
    obs = jnp.zeros((env.obs_dim,), jnp.float32)
    return net.init(key, obs, jnp.zeros((), jnp.int32), family.descriptor[0])
