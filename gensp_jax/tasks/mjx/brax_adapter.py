"""Any brax `Env` plus a parameter-override function -> a task family.

`BraxTaskEnv` wraps an (unwrapped) brax `PipelineEnv` whose physics backend is MJX. For each
task, `override(sys, task) -> sys` returns the task's `brax.System` (an `mjx.Model`) with
fields replaced from the task's params; the wrapped env's own `reset` / `step` then run on a
shallow copy of the brax env holding that system (`env_for`): a new object per traced call,
so no shared env is mutated while tracing (unlike brax's `DomainRandomizationVmapWrapper`,
which swaps `sys` on the shared env). Vmapping over tasks batches the overridden fields only.

Episodes end at the brax env's own termination (`state.done`, e.g. the hopper falling) or a
non-finite observation; the state is then absorbing (kept, reward 0, done stays True). The
horizon is ours (no brax `EpisodeWrapper`/auto-reset: every episode runs from reset).

`hopper` builds the contact-rich example: brax's MJX hopper with the torso mass and the
ground-contact friction varied per task.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import io
from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct

from gensp_jax.errors import ConfigError
from gensp_jax.tasks.base import Env
from gensp_jax.tasks.mjx.base import (
    as_float32, check_range, device_arrays, explicit_tasks, host_arrays, physics_spec, sample_tasks,
)


@struct.dataclass
class BraxTaskState:
    """The brax env's `State` (pipeline state, obs, reward, done, metrics, info) and alive `[]`."""

    inner: Any
    alive: jax.Array


def flat_obs(obs, keys: tuple[str, ...] | None) -> jax.Array:
    """An env's observation as one vector: an array flattened, a dict's `keys` entries flattened
    and concatenated in that order."""
    if keys is None:
        return jnp.reshape(obs, (-1,))
    return jnp.concatenate([jnp.reshape(obs[k], (-1,)) for k in keys])


@dataclasses.dataclass(frozen=True, eq=False)
class BraxTaskEnv(Env):
    """Env contract over a brax env (or a MuJoCo Playground env: the same `reset(key)` /
    `step(state, action)` over a state with `obs`, `reward`, `done`): `reset(key, task)`,
    `step(key, task, state, action)`, `observe(task, state)`; `override(model, task) -> model`
    gives a task's model, the env attribute `model_attr` holds it (brax: `sys`, Playground:
    `_mjx_model`). `obs_keys`: a dict observation's entries flattened in that order (None: the
    observation is an array). Continuous actions, one embodiment, no closed-form optimum
    (`Env`'s defaults)."""

    brax_env: Any
    override: Callable[[Any, Any], Any]
    obs_dim: int
    act_dim: int
    horizon: int
    discount: float
    model_attr: str = "sys"
    obs_keys: tuple[str, ...] | None = None

    def env_for(self, task):
        env = copy.copy(self.brax_env)
        setattr(env, self.model_attr, self.override(device_arrays(getattr(self.brax_env, self.model_attr)), task))
        return env

    def reset(self, key, task) -> BraxTaskState:
        return BraxTaskState(inner=self.env_for(task).reset(key), alive=jnp.ones((), bool))

    def step(self, key, task, state: BraxTaskState, action):
        del key  # brax envs draw their own noise from state.info["rng"]
        nxt = self.env_for(task).step(state.inner, action)
        finite = jnp.all(jnp.isfinite(flat_obs(nxt.obs, self.obs_keys)))
        alive = state.alive & (nxt.done < 0.5) & finite
        inner = jax.tree.map(lambda new, old: jnp.where(state.alive & finite, new, old), nxt, state.inner)
        reward = jnp.where(state.alive & finite, nxt.reward, 0.0)
        return BraxTaskState(inner=inner, alive=alive), reward, ~alive

    def observe(self, task, state: BraxTaskState):
        return flat_obs(state.inner.obs, self.obs_keys)


def brax_env(name: str, solver_iterations: int | None = None, ls_iterations: int | None = None, **kwargs):
    """`brax.envs.get_environment(name, backend="mjx", **kwargs)` (quiet import), its constraint
    solver capped at `solver_iterations` iterations of `ls_iterations` line-search steps each
    (None keeps the model's own; MuJoCo's defaults are 100 and 50).

    MJX runs both loops as `lax.while_loop`s that stop once the solver has converged. Under vmap
    a while loop runs until its slowest lane is done, so one lane against a joint limit makes
    every lane of the batch iterate: a trained policy that drives some carts to the rail's end
    slows the whole batch (docs/results.md). Low caps, as MuJoCo Playground's MJX models
    set (1-4 and 4-8), bound that cost; at a cap the solver may stop short of convergence, so the
    contact and limit forces may differ."""
    for field, value in (("solver_iterations", solver_iterations), ("ls_iterations", ls_iterations)):
        if value is not None and not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
            raise ConfigError(f"family.{field}", f"must be a positive integer or null, got {value!r}")
    with contextlib.redirect_stdout(io.StringIO()):
        from brax import envs
        env = envs.get_environment(name, backend="mjx", **kwargs)
    caps = {f"opt.{k}": v for k, v in (("iterations", solver_iterations), ("ls_iterations", ls_iterations))
            if v is not None}
    if caps:
        env.sys = env.sys.tree_replace(caps)
    return env


def brax_family(name: str, env, override, params_fn, names, train_raw, heldout_raw, horizon: int,
                gamma: float):
    """A `FamilySpec` of a brax env: raw task parameters `[N, C]` (the descriptor), `params_fn(raw)
    -> params [N, ...]` (what `override(sys, task)` reads). The env's system is copied to host
    arrays (see `MJXEnv.model`); each traced step turns them back into in-program constants."""
    # brax's `observation_size` runs `reset` eagerly (hundreds of small compiles: ~20 s on a
    # CPU); its shape needs no computation.
    obs_size = int(jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs.shape[-1])
    act_size = int(env.action_size)
    env = copy.copy(env)
    with jax.ensure_compile_time_eval():
        env.sys = host_arrays(env.sys)
    task_env = BraxTaskEnv(brax_env=env, override=override, obs_dim=obs_size, act_dim=act_size,
                           horizon=int(horizon), discount=float(gamma))
    return physics_spec(name, task_env, params_fn, names, train_raw, heldout_raw)


@struct.dataclass
class HopperParams:
    """torso_mass [] kg; friction [] sliding friction coefficient of every geom."""

    torso_mass: jax.Array
    friction: jax.Array


def hopper_override(torso: int):
    def override(sys, task: HopperParams):
        return sys.replace(
            body_mass=jnp.asarray(sys.body_mass).at[torso].set(task.torso_mass),
            geom_friction=jnp.asarray(sys.geom_friction).at[:, 0].set(task.friction))
    return override


def hopper(n_tasks: int = 8, torso_mass: tuple = (2.5, 5.0), friction: tuple = (0.6, 1.2),
           horizon: int = 200, gamma: float = 0.99, seed: int = 0, tasks=None, heldout_tasks=None,
           n_heldout: int = 8, solver_iterations: int | None = None, ls_iterations: int | None = None):
    """brax's MJX hopper with per-task torso mass (default model: 3.53 kg) and friction (0.9).
    Descriptor: [torso_mass, friction]. `solver_iterations`, `ls_iterations`: see `brax_env`."""
    import mujoco

    ranges = [check_range("torso_mass", torso_mass), check_range("friction", friction)]
    train = sample_tasks(ranges, n_tasks, seed) if tasks is None else explicit_tasks("tasks", tasks, 2)
    held = (sample_tasks(ranges, n_heldout, seed + 1) if heldout_tasks is None
            else explicit_tasks("heldout_tasks", heldout_tasks, 2))
    env = brax_env("hopper", solver_iterations, ls_iterations)
    torso = mujoco.mj_name2id(env.sys.mj_model, mujoco.mjtObj.mjOBJ_BODY, "torso")

    def params(raw):
        raw = as_float32(raw)
        return HopperParams(torso_mass=raw[:, 0], friction=raw[:, 1])

    return brax_family("hopper", env, hopper_override(torso), params, ("torso_mass", "friction"),
                       train, held, horizon, gamma)


@struct.dataclass
class PoleParams:
    """pole_mass [] kg of brax's inverted pendulum."""

    pole_mass: jax.Array


def inverted_pendulum(n_tasks: int = 4, pole_mass: tuple = (2.0, 8.0), horizon: int = 100,
                      gamma: float = 0.99, seed: int = 0, n_heldout: int = 4,
                      solver_iterations: int | None = None, ls_iterations: int | None = None):
    """brax's MJX inverted pendulum (cart-pole balance) with the pole mass varied (model: ~5 kg);
    the small brax example for the adapter (tests, quick checks) and the throughput benchmarks'
    env. Descriptor: [pole_mass]. `solver_iterations`, `ls_iterations`: see `brax_env` (the
    cart's rail has limits at +-1)."""
    import mujoco

    ranges = [check_range("pole_mass", pole_mass)]
    env = brax_env("inverted_pendulum", solver_iterations, ls_iterations)
    pole = mujoco.mj_name2id(env.sys.mj_model, mujoco.mjtObj.mjOBJ_BODY, "pole")

    def override(sys, task: PoleParams):
        return sys.replace(body_mass=jnp.asarray(sys.body_mass).at[pole].set(task.pole_mass))

    params = lambda raw: PoleParams(pole_mass=as_float32(raw)[:, 0])
    return brax_family("inverted_pendulum", env, override, params, ("pole_mass",),
                       sample_tasks(ranges, n_tasks, seed), sample_tasks(ranges, n_heldout, seed + 1),
                       horizon, gamma)
