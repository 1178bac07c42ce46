"""Task families. `FAMILIES` maps a config name to its builder (keyword arguments = config);
`family_builder` also finds other packages' registered families and a user's `module:function`
(`tasks.registry`)."""

from gensp_jax.errors import Range
from gensp_jax.tasks.bandit import BanditEnv, BanditParams, bandit
from gensp_jax.tasks.base import Env, TaskFamily, nearest_task, normalize_descriptor
from gensp_jax.tasks.joint import joint2
from gensp_jax.tasks.linear import FamilySpec, LinearGaussianEnv, LinearParams, scalar_linear
from gensp_jax.tasks.mjx import cartpole, pendulum, reacher, reacher_multi
from gensp_jax.tasks.mjx.brax_adapter import hopper, inverted_pendulum
from gensp_jax.tasks.mjx.mjcf import mjcf
from gensp_jax.tasks.mjx.playground import playground
from gensp_jax.tasks.mjx.reacher_depth import reacher_depth
from gensp_jax.tasks import registry

FAMILIES = {"scalar_linear": scalar_linear, "joint2": joint2, "bandit": bandit,
            "pendulum": pendulum, "cartpole": cartpole, "reacher": reacher, "reacher_multi": reacher_multi,
            "reacher_depth": reacher_depth,
            "hopper": hopper, "inverted_pendulum": inverted_pendulum, "mjcf": mjcf, "playground": playground}
# What a domain-randomization generalist trains on (`family.train_distribution`, a key of every
# family): `uniform` over the box the training tasks span (families with `sample_task`), or
# `tasks`: one of the N training tasks, drawn per episode by rho (every family).
TRAIN_DISTRIBUTIONS = ("uniform", "tasks")


def family_builder(name: str, allow_targets: bool = False):
    """The builder a family config's name (or `_target_`) stands for (`registry.family_builder`)."""
    return registry.family_builder(name, FAMILIES, allow_targets)

# What the scalar keywords of the family builders allow (a name means the same in every family
# that takes it), checked by the config schema before a family is built. Cost weights are > 0:
# with lam = 0 the Riccati recursion divides by zero, with lam < 0 its "optimum" is no optimum.
PARAMETER_RANGES = {
    "lam": Range(gt=0), "r": Range(gt=0), "q": Range(gt=0), "noise_std": Range(ge=0), "x0_std": Range(ge=0),
    "dt": Range(gt=0), "frame_skip": Range(ge=1), "n_heldout": Range(ge=1), "n_arms": Range(ge=1),
    "init_noise": Range(ge=0),
    "seed": Range(ge=0, lt=2**63),
}
# Keywords holding explicit task lists: when given, at least one entry.
TASK_LISTS = ("a_values", "heldout_a", "heldout_index", "tasks", "heldout_tasks", "reward_tables")

__all__ = [
    "Env", "TaskFamily", "FamilySpec", "LinearGaussianEnv", "LinearParams", "FAMILIES",
    "scalar_linear", "joint2", "bandit", "BanditEnv", "BanditParams", "nearest_task",
    "normalize_descriptor", "pendulum", "cartpole", "reacher", "reacher_multi", "reacher_depth",
    "hopper", "inverted_pendulum", "mjcf", "playground", "family_builder", "TRAIN_DISTRIBUTIONS",
    "PARAMETER_RANGES", "TASK_LISTS",
]
