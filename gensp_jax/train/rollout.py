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
    play = episode_step(env, act, task, task_id, descriptor, window)

    def step(carry, inputs):
        carry, (_, _, _, reward, disc, _) = play(carry, inputs)
        return carry, disc * reward

    if remat:
        step = jax.checkpoint(step)
    init, xs = episode_start(env, task, key)
    _, rewards = jax.lax.scan(step, init, xs, unroll=unroll)
    return jnp.sum(rewards)


def episode_start(env: Env, task, key):
    """(the scan's initial carry (reset state, discount 1, alive 1), its inputs (per-step keys
    `[H, 2]`, times `[H]`)) of the episode `key` plays."""
    key_reset, key_steps = jax.random.split(key)
    init = (env.reset(key_reset, task), jnp.ones(()), jnp.ones(()))
    return init, (jax.random.split(key_steps, env.horizon), jnp.arange(env.horizon))


def episode_step(env: Env, act: ActFn, task, task_id, descriptor, window: int = 0) -> Callable:
    """One step of an episode, the body of its `lax.scan`: `((state, discount gamma^t, alive),
    (key_t, t)) -> (next carry, (next state, obs, action, reward (0 once the episode has ended),
    gamma^t, alive))`; `window` as `episode_return`'s."""

    def step(carry, inputs):
        key_t, t = inputs
        state, disc, alive = carry
        state = truncate_gradient(state, t, window)
        obs = env.observe(task, state)
        action = act(obs, task_id, descriptor, t)
        state, reward, done = env.step(key_t, task, state, action)
        return (state, disc * env.discount, alive * (1.0 - done)), (state, obs, action, reward * alive, disc, alive)

    return step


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


# ----------------------------------------------------------------------------- recorded episodes


class Trajectory(NamedTuple):
    """One episode as `episode_return` plays it, step by step (a batch of episodes: leading axes
    `[...]` before these).

    states: `record(state)` of the reset state and of the state after each step `[H + 1, ...]`.
    obs: `[H, obs_dim]` the observation each action answered; actions: `[H, act_dim]` (`[H]`
    int32 for discrete actions); rewards: `[H]` each step's reward as the return counts it (0
    once the episode has ended); weights: `[H]` its discount gamma^t in the return; alive: `[H]`
    1.0 while the episode runs at the start of step t.
    """

    states: object
    obs: jax.Array
    actions: jax.Array
    rewards: jax.Array
    weights: jax.Array
    alive: jax.Array

    def discounted_return(self) -> jax.Array:
        """`[...]`: the episode's discounted return, `episode_return`'s sum."""
        return jnp.sum(self.weights * self.rewards, axis=-1)

    def running_return(self) -> jax.Array:
        """`[..., H + 1]`: the discounted return collected before each recorded state (0 at the
        reset state, the episode's return after its last step), aligned with `states`."""
        partial = jnp.cumsum(self.weights * self.rewards, axis=-1)
        return jnp.concatenate([jnp.zeros_like(partial[..., :1]), partial], axis=-1)


def episode_trajectory(env: Env, act: ActFn, task, task_id, descriptor, key,
                       record: Callable | None = None) -> Trajectory:
    """The episode `episode_return(env, act, task, task_id, descriptor, key)` plays, recorded:
    the same keys (reset and per-step), the same actions and rewards, so its
    `discounted_return()` is that return. `record(state) -> pytree` picks what of each env state
    to keep (default: all of it; a physics env's pose is enough to render it)."""
    record = record or (lambda state: state)
    play = episode_step(env, act, task, task_id, descriptor)

    def step(carry, inputs):
        carry, (state, *out) = play(carry, inputs)
        return carry, (record(state), *out)

    init, xs = episode_start(env, task, key)
    _, (states, obs, actions, rewards, weights, alive) = jax.lax.scan(step, init, xs)
    states = jax.tree.map(lambda first, rest: jnp.concatenate([first[None], rest]), record(init[0]), states)
    return Trajectory(states, obs, actions, rewards, weights, alive)
