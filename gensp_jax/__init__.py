"""gensp_jax: generalist vs specialist policies on task families, measured in JAX.

In a notebook (`gensp_jax.api`):

    result = gensp_jax.train(["experiment=seed_lab"])   # -> Result, in memory (and its run dir)
    result.generalist.act(obs, 3); result.report; result.curve("generalist/regret")
    result = gensp_jax.load("runs/...")                 # a finished run

`gensp_jax.train` is both that function (calling the module runs `api.train`) and the package
of trainers (`gensp_jax.train.diffrollout`, ...).

Public API (shapes in each docstring):
- tasks: `scalar_linear`, `joint2` -> `FamilySpec(env, train, heldout)`; `TaskFamily`,
  `LinearGaussianEnv`, `LinearParams`, `FAMILIES`; several embodiments in one family:
  `PaddedEnv` (one embodiment in common `[obs_dim]` / `[act_dim]` spaces), `EmbodimentEnv`.
- policies: `PolicyNet`, `PolicyConfig`, `head_penalty`.
- training: `make_diffrollout`, `DiffRolloutConfig`, `TrainState`, `Trainer`;
  `make_population`, `vmap_trainer`, `make_chunk`, `PopulationState`; optimizers:
  `make_optimizer` (clip + Adam), `skip_nonfinite` (skips steps with non-finite gradients).
- oracles: `lqr` (Riccati, exact linear-policy returns, DARE, series gain), `linear_baselines`,
  `oracle_returns`.
- evaluation: `task_returns`, `per_task_estimates`, `summarize`, `decomposition`.
- deployment (`gensp_jax.deploy`): `TaskPolicy` (`act(state [obs_dim] or [B, obs_dim], Context)`),
  `Context`, `RouterConfig`, `route`, `export_policy` (ONNX / StableHLO with parity checks).
- scale-out (`gensp_jax.sharding`): `MeshConfig`, `make_layout` -> `Layout` (the `tasks x
  episodes` mesh, state shardings, `jit_init` / `jit_chunk`), `LaneSharding`.
- errors (`gensp_jax.errors`): `ConfigError(field, message)` for bad input, `NonFiniteState`
  for a train state or evaluation gone NaN.
- sweeps in one program (`sweep_vmap`): `pad_family`, `SweepValues`, `make_sweep_chunk`;
  behavior cloning of both populations on flat records: `make_flat_bc`, `flatten_demos`,
  `FlatDemos`.
"""

import sys as _sys
import types as _types

from gensp_jax import api
from gensp_jax.api import Result, compose, load
from gensp_jax.deploy import Context, RouterConfig, TaskPolicy, export_policy, route
from gensp_jax.errors import ConfigError, NonFiniteState
from gensp_jax.experiment import provenance as _provenance
from gensp_jax.evaluate import decomposition, per_task_estimates, summarize, task_returns
from gensp_jax.oracles import linear_baselines, lqr, oracle_returns
from gensp_jax.policies.networks import PolicyConfig, PolicyNet, head_penalty
from gensp_jax.population import PopulationState, make_chunk, make_flat_bc, make_population, vmap_trainer
from gensp_jax.sharding import LaneSharding, Layout, MeshConfig, make_layout
from gensp_jax.tasks import FAMILIES, FamilySpec, LinearGaussianEnv, LinearParams, TaskFamily, joint2, scalar_linear
from gensp_jax.tasks.embodiment import EmbodimentEnv, PaddedEnv
from gensp_jax.train.base import Trainer, TrainState, make_optimizer, skip_nonfinite
from gensp_jax.train.diffrollout import DiffRolloutConfig, make_diffrollout
from gensp_jax.sweep_vmap import SweepValues, make_sweep_chunk, pad_family
from gensp_jax.train.bc import FlatDemos, flatten_demos



class _TrainPackage(_types.ModuleType):
    """The `gensp_jax.train` package, callable: `gensp_jax.train(overrides) -> Result`."""

    def __call__(self, config_or_overrides=None, **kwargs):
        return api.train(config_or_overrides, **kwargs)


_sys.modules[__name__ + ".train"].__class__ = _TrainPackage
_TrainPackage.__call__.__doc__ = api.train.__doc__

__version__ = _provenance.package_version() or "0+unknown"  # "0+unknown": a source tree, not installed

__all__ = [
    "train", "load", "compose", "Result", "api",
    "FAMILIES", "FamilySpec", "LinearGaussianEnv", "LinearParams", "TaskFamily", "joint2", "EmbodimentEnv", "PaddedEnv",
    "scalar_linear", "PolicyConfig", "PolicyNet", "head_penalty", "PopulationState", "make_chunk",
    "make_population", "vmap_trainer", "Trainer", "TrainState", "make_optimizer", "skip_nonfinite", "DiffRolloutConfig",
    "make_diffrollout", "lqr", "linear_baselines", "oracle_returns", "decomposition",
    "per_task_estimates", "summarize", "task_returns", "Context", "RouterConfig", "TaskPolicy",
    "export_policy", "route",
    "LaneSharding", "Layout", "MeshConfig", "make_layout",
    "FlatDemos", "SweepValues", "flatten_demos", "make_flat_bc", "make_sweep_chunk",
    "pad_family", "ConfigError", "NonFiniteState",
]
