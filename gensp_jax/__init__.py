"""gensp_jax: generalist vs specialist policies on task families, measured in JAX.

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

from gensp_jax.deploy import Context, RouterConfig, TaskPolicy, export_policy, route
from gensp_jax.errors import ConfigError, NonFiniteState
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

__all__ = [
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
