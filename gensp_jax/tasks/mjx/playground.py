"""Any MuJoCo Playground environment as a family of N tasks (`family=playground`).

`playground(env="CartpoleBalance", vary={"body:pole.mass": [0.05, 0.5]}, ...)` loads the env
from Playground's registry (with MJX's JAX implementation, `impl: jax`, unless
`config_overrides` says otherwise: Playground's default `warp` needs a GPU) and makes N tasks
whose values of the named model quantities (`overrides`) differ. Each task's model is the env's
`_mjx_model` with those quantities written in, inside the traced step (`BraxTaskEnv` with
`model_attr="_mjx_model"`: a shallow copy of the env per traced call, nothing shared is
mutated), so vmapping over tasks batches the overridden fields only. The descriptor is the
overridden values. A dict observation (Playground's `{"state": ..., "privileged_state": ...}`)
is flattened: `obs_keys` (default: all keys, sorted) in order, the layout recorded in the
spec's `obs_layout` and the report.

Episodes run from reset for `horizon` steps (default: the env's `episode_length`); the env's
own `done` (or a non-finite observation) ends one early (absorbing). Actions reach the env as
the policy gives them: Playground's envs take controls in [-1, 1] and MuJoCo clips them to the
actuators' ranges, so a squashed policy (`trainer.tanh=true`) is the usual choice.

Offline: the DM Control suite envs ship their XML in Playground's wheel (all of them load here
but ReacherEasy/ReacherHard, whose MjSpec calls mujoco 3.17 lacks); the locomotion and
manipulation envs clone MuJoCo Menagerie with git at first use.

MuJoCo Playground is an optional extra (`pip install -e ".[playground]"`), imported on use.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import io
import math
from typing import Mapping

import jax

from gensp_jax.errors import ConfigError
from gensp_jax.tasks.linear import FamilySpec
from gensp_jax.tasks.mjx import overrides as ov
from gensp_jax.tasks.mjx.base import as_float32, host_arrays, physics_spec
from gensp_jax.tasks.mjx.brax_adapter import BraxTaskEnv

EXTRA = 'pip install -e ".[playground]"'


def registry():
    """`mujoco_playground.registry` (its import prints; kept out of our output), or a one-line
    `ConfigError` naming the extra."""
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            from mujoco_playground import registry as pg_registry
    except ImportError as e:
        raise ConfigError("family.name", f"playground needs MuJoCo Playground, an optional extra: {EXTRA} "
                          f"({type(e).__name__}: {e})") from None
    return pg_registry


def load_env(name: str, config_overrides: Mapping | None = None):
    """The Playground env `name` with `config_overrides` (`impl` defaults to `jax`); a bad name
    lists the envs, a failed load (an env needing MuJoCo Menagerie on a machine that cannot
    fetch it) is one line."""
    reg = registry()
    if name not in reg.ALL_ENVS:
        raise ConfigError("family.env", f"unknown Playground env {name!r}; allowed: {', '.join(reg.ALL_ENVS)}")
    overrides = {"impl": "jax", **dict(config_overrides or {})}
    try:
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            return reg.load(name, config_overrides=overrides)
    except Exception as e:  # noqa: BLE001 - Playground raises what its loaders raise
        from mujoco_playground._src import mjx_env

        hint = ("" if mjx_env.MENAGERIE_PATH.exists() else
                f"; its locomotion and manipulation envs need MuJoCo Menagerie, cloned with git into "
                f"{mjx_env.MENAGERIE_PATH} at first use")
        first = str(e).splitlines()[0] if str(e) else ""
        raise ConfigError("family.env", f"Playground could not load {name!r}: {type(e).__name__}: {first}{hint}") \
            from None


def obs_layout(obs, obs_keys) -> tuple[tuple[str, ...] | None, tuple, int]:
    """(the dict keys flattened, in order (None for an array observation), the layout
    `((key, shape), ...)`, the flat size) of an abstract observation."""
    if not isinstance(obs, Mapping):
        if obs_keys is not None:
            raise ConfigError("family.obs_keys", "the env's observation is an array, not a dict: leave it null")
        return None, (("obs", tuple(obs.shape)),), math.prod(obs.shape)
    keys = tuple(sorted(obs)) if obs_keys is None else tuple(obs_keys)
    missing = [k for k in keys if k not in obs]
    if missing or not keys:
        raise ConfigError("family.obs_keys", f"{missing or list(keys)!r}: the observation's keys are "
                          f"{', '.join(sorted(obs))}")
    layout = tuple((k, tuple(obs[k].shape)) for k in keys)
    return keys, layout, sum(math.prod(obs[k].shape) for k in keys)


def playground(
    env: str = "CartpoleBalance", n_tasks: int = 8, vary=None, horizon: int | None = None,
    gamma: float = 0.99, seed: int = 0, tasks=None, heldout_tasks=None, n_heldout: int = 8,
    obs_keys=None, config_overrides=None,
) -> FamilySpec:
    """N tasks of the Playground registry's env `env` (`load_env`), see `playground_spec`."""
    return playground_spec(load_env(env, config_overrides), f"playground:{env}", n_tasks, vary, horizon, gamma,
                           seed, tasks, heldout_tasks, n_heldout, obs_keys)


def playground_spec(pg_env, name: str, n_tasks: int = 8, vary=None, horizon: int | None = None,
                    gamma: float = 0.99, seed: int = 0, tasks=None, heldout_tasks=None, n_heldout: int = 8,
                    obs_keys=None) -> FamilySpec:
    """N tasks of a Playground `MjxEnv` object (one of the registry's, or your own subclass)
    differing in the quantities of `vary` (name -> `[low, high]`, names as in `overrides`; none:
    N copies of the env), drawn uniformly (seeded) or given as rows `tasks` / `heldout_tasks`
    (values in sorted-name order). Descriptor: the values. horizon: steps per episode (None:
    the env config's `episode_length`)."""
    vary = dict(vary or {})
    mj_model = pg_env.mj_model
    resolved = ov.resolve(mj_model, vary)
    train, held, ranges = ov.task_values(resolved, vary, n_tasks, seed, tasks, heldout_tasks, n_heldout)
    # The env's spaces from shapes alone (its `observation_size` traces reset anyway).
    abstract = jax.eval_shape(pg_env.reset, jax.random.PRNGKey(0))
    keys, layout, obs_dim = obs_layout(abstract.obs, obs_keys)
    steps = int(pg_env._config.episode_length if horizon is None else horizon)
    if steps < 1:
        raise ConfigError("family.horizon", f"must be a positive integer, got {steps!r}")
    pg_env = copy.copy(pg_env)
    with jax.ensure_compile_time_eval():
        pg_env._mjx_model = host_arrays(pg_env._mjx_model)  # traced steps embed it as constants
    parent = mj_model.body_parentid.copy()
    task_env = BraxTaskEnv(brax_env=pg_env, override=lambda model, task: ov.apply(model, resolved, task, parent),
                           obs_dim=obs_dim, act_dim=int(pg_env.action_size), horizon=steps,
                           discount=float(gamma), model_attr="_mjx_model", obs_keys=keys)
    spec = physics_spec(name, task_env, as_float32, [o.name for o in resolved], train, held, sample_ranges=ranges)
    return dataclasses.replace(spec, obs_layout=layout)
