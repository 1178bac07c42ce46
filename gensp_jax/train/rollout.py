"""Episode rollouts as pure functions: `lax.scan` over time, vmapped over lanes.

Every lane owns a key; the same lane keys give the same initial states and noise whatever the
policy (common random numbers), which `evaluate.py` uses for paired comparisons.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from gensp_jax.errors import ConfigError
from gensp_jax.tasks.base import Env, TaskFamily
from gensp_jax.tasks.embodiment import concat_groups, embodiment_groups

# act(obs [obs_dim], task_id [], descriptor [C], t []) -> action [act_dim]; learned policies
# ignore t, the time-varying Riccati oracle reads its gain K_t.
ActFn = Callable[[jax.Array, jax.Array, jax.Array, jax.Array], jax.Array]


def truncate_gradient(state, t, window: int):
    """`state` with its gradient stopped at the start of every `window`-step window (t % window
    == 0, t > 0): truncated backpropagation through time. window 0 keeps the full gradient."""
    if not window:
        return state
    cut = (t % window == 0) & (t > 0)
    return jax.tree.map(lambda x: jnp.where(cut, jax.lax.stop_gradient(x), x)
                        if jnp.issubdtype(x.dtype, jnp.inexact) else x, state)


def episode_return(env: Env, act: ActFn, task, task_id, descriptor, key, remat: bool = False,
                   unroll: int = 1, window: int = 0) -> jax.Array:
    """Discounted return `[]` of one episode; differentiable in whatever `act` closes over.

    remat: recompute each step's activations in the backward pass instead of storing them
    (`jax.checkpoint` of the step): less memory traffic for wide batches, more FLOPs.
    unroll: time steps per loop iteration (`lax.scan(unroll=)`): fewer loop trips and kernel
    launches on a GPU, longer compiles.
    window: truncated backpropagation: no gradient flows through the state across the start of
    each `window`-step window (0: through the whole episode). Chaotic dynamics (a swinging
    pendulum) have exploding gradients over long horizons; short windows keep them usable.
    """
    key_reset, key_steps = jax.random.split(key)
    state = env.reset(key_reset, task)

    def step(carry, inputs):
        key_t, t = inputs
        state, disc, alive = carry
        state = truncate_gradient(state, t, window)
        action = act(env.observe(task, state), task_id, descriptor, t)
        state, reward, done = env.step(key_t, task, state, action)
        ret = disc * reward * alive
        return (state, disc * env.discount, alive * (1.0 - done)), ret

    init = (state, jnp.ones(()), jnp.ones(()))
    if remat:
        step = jax.checkpoint(step)
    xs = (jax.random.split(key_steps, env.horizon), jnp.arange(env.horizon))
    _, rewards = jax.lax.scan(step, init, xs, unroll=unroll)
    return jnp.sum(rewards)


class LaneGroup(NamedTuple):
    """The lanes `[lane_start, lane_stop)` of a batch that play one embodiment's tasks
    `[task_start, task_stop)` with its env (`tasks.embodiment`)."""

    index: int
    env: Env
    task_start: int
    task_stop: int
    lane_start: int
    lane_stop: int


def lane_groups(env: Env, family: TaskFamily, n_lanes: int) -> tuple[LaneGroup, ...]:
    """How `n_lanes` lanes split over the family's embodiment groups: in proportion to their task
    counts, in group order (one group of all lanes for an ordinary env)."""
    groups = embodiment_groups(env, family)
    if len(groups) == 1:
        g = groups[0]
        return (LaneGroup(g.index, g.env, g.start, g.stop, 0, n_lanes),)
    n, out, lane = family.n_tasks, [], 0
    for g in groups:
        share = n_lanes * (g.stop - g.start)
        if share % n:
            raise ConfigError("budget", f"{n_lanes} episodes per update do not split over the embodiments in "
                             f"proportion to their task counts {family.groups}; use a multiple of {n}")
        out.append(LaneGroup(g.index, g.env, g.start, g.stop, lane, lane + share // n))
        lane += share // n
    return tuple(out)


def lane_tasks(key, family: TaskFamily, n_lanes: int, sampling: str, env: Env | None = None) -> jax.Array:
    """`[n_lanes]` task index per lane: `stratified` gives task i floor or ceil of n_lanes * rho_i
    lanes in a fixed order (uniform rho, N dividing n_lanes: n_lanes / N each), `random` draws
    i ~ rho independently. With an `env` of several embodiments, each group's lanes
    (`lane_groups`) draw from its own tasks (rho renormalized within the group)."""
    groups = lane_groups(env, family, n_lanes) if env is not None else ()
    if len(groups) <= 1:
        return _lane_tasks(key, family, n_lanes, sampling)
    return jnp.concatenate([g.task_start + _lane_tasks(jax.random.fold_in(key, g.index),
                                                       family.take(np.arange(g.task_start, g.task_stop)),
                                                       g.lane_stop - g.lane_start, sampling) for g in groups])


def _lane_tasks(key, family: TaskFamily, n_lanes: int, sampling: str) -> jax.Array:
    n = family.n_tasks
    if sampling == "stratified":
        edges = jnp.cumsum(jnp.asarray(family.weights)) * n_lanes
        return jnp.minimum(jnp.searchsorted(edges, jnp.arange(n_lanes) + 0.5, side="right"), n - 1)
    return jax.random.choice(key, n, (n_lanes,), p=family.weights)


def family_returns(env: Env, act: ActFn, family: TaskFamily, tasks: jax.Array, keys,
                   remat: bool = False, unroll: int = 1, window: int = 0) -> jax.Array:
    """`[L]` returns of lanes playing `tasks [L]` (indices into `family`, laid out by
    `lane_tasks(..., env)`) with `keys [L]`; each embodiment group is its own vmapped batch."""

    def group_returns(g: LaneGroup):
        lanes = slice(g.lane_start, g.lane_stop)
        lane_params = jax.tree.map(lambda p: jnp.asarray(p)[tasks[lanes]], family.params)
        run = jax.vmap(lambda task, tid, desc, k: episode_return(g.env, act, task, tid, desc, k, remat, unroll,
                                                                 window))
        return run(lane_params, jnp.asarray(family.task_ids)[tasks[lanes]], jnp.asarray(family.descriptor)[tasks[lanes]],
                   keys[lanes])

    return concat_groups([group_returns(g) for g in lane_groups(env, family, tasks.shape[0])])
