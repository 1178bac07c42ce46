"""Deployment: compare finished runs, route each task to the generalist or its specialist, act
through the seed's `TaskPolicy` interface, export to ONNX and StableHLO.

- `compare`: `evaluate_runs`, `compare.compare` (paired bootstrap intervals), `run_compare` (gensp-compare).
- `router`: `RouterConfig`, `task_facts`, `route`, `load_router_config` (deployment.json); the
  estimates both modules use (`TaskSet`, `Estimate`, `interval`, `describe`).
- `task_policy`: `TaskPolicy`, `Context`.
- `export`: `export_policy`, `to_onnx`, `to_stablehlo`, `load_stablehlo` (gensp-export).
"""

from gensp_jax.deploy.compare import evaluate_runs, run_compare
from gensp_jax.deploy.export import export_policy, load_stablehlo, to_onnx, to_stablehlo
from gensp_jax.deploy.router import Estimate, RouterConfig, TaskSet, load_router_config, route, task_facts
from gensp_jax.deploy.task_policy import Context, TaskPolicy

__all__ = [
    "Estimate", "TaskSet", "evaluate_runs", "run_compare", "export_policy", "load_stablehlo",
    "to_onnx", "to_stablehlo", "RouterConfig", "load_router_config", "route", "task_facts", "Context",
    "TaskPolicy",
]
