"""Task families. `FAMILIES` maps a config name to its builder (keyword arguments = config)."""

from gensp_jax.tasks.bandit import BanditEnv, BanditParams, bandit
from gensp_jax.tasks.base import Env, TaskFamily, nearest_task, normalize_descriptor
from gensp_jax.tasks.joint import joint2
from gensp_jax.tasks.linear import FamilySpec, LinearGaussianEnv, LinearParams, scalar_linear
from gensp_jax.tasks.mjx import cartpole, pendulum, reacher, reacher_multi
from gensp_jax.tasks.mjx.brax_adapter import hopper, inverted_pendulum

FAMILIES = {"scalar_linear": scalar_linear, "joint2": joint2, "bandit": bandit,
            "pendulum": pendulum, "cartpole": cartpole, "reacher": reacher, "reacher_multi": reacher_multi,
            "hopper": hopper, "inverted_pendulum": inverted_pendulum}

__all__ = [
    "Env", "TaskFamily", "FamilySpec", "LinearGaussianEnv", "LinearParams", "FAMILIES",
    "scalar_linear", "joint2", "bandit", "BanditEnv", "BanditParams", "nearest_task",
    "normalize_descriptor", "pendulum", "cartpole", "reacher", "reacher_multi",
    "hopper", "inverted_pendulum",
]
