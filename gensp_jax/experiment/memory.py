"""Will it fit? Lower bounds on the memory a run's training and evaluation programs hold at
once, checked against what the device has before anything is compiled.

Each bound counts only what the programs cannot avoid holding: every lane's env state, key and
the per-step values that the trajectory keeps (a differentiable rollout keeps each step's
state, observation, action and activations for the backward pass; PPO keeps its transitions);
all lanes of an update (training) or of a split (evaluation: every policy's episodes of every
task, one vmapped batch) are live together. XLA needs more than this, never less, so a run
refused here could not have run; a run that passes can still be too large.
"""

from __future__ import annotations

import os

import jax
import numpy as np

from gensp_jax.errors import ConfigError

FLOAT = 4  # bytes of a float32
KEY = 8    # bytes of a PRNG key (two uint32)


def available_bytes(device=None) -> int:
    """Free memory of `device` (default: the first): the allocator's limit less what is in use on
    an accelerator, the kernel's MemAvailable on a CPU."""
    device = device or jax.devices()[0]
    stats = device.memory_stats() if device.platform != "cpu" else None
    if stats and "bytes_limit" in stats:
        return int(stats["bytes_limit"] - stats.get("bytes_in_use", 0))
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES")


def tree_bytes(tree) -> int:
    return sum(int(np.prod(x.shape)) * np.dtype(x.dtype).itemsize for x in jax.tree.leaves(tree))


def lane_state_bytes(env, family) -> int:
    """Bytes of one lane's env state (traced abstractly from `env.reset` on the first task's
    shapes; for several embodiments, the largest member's)."""
    task = jax.tree.map(lambda p: jax.ShapeDtypeStruct(np.shape(p)[1:], np.asarray(p).dtype), family.params)
    key = jax.eval_shape(jax.random.PRNGKey, 0)  # abstract all the way: nothing is compiled
    members = env.members or (env,)  # several embodiments: the largest lane's state
    return max(tree_bytes(jax.eval_shape(m.reset, key, task)) for m in members)


def step_bytes(env, widths) -> int:
    """Per lane and step: observation, action, reward and the policy's activations."""
    return FLOAT * (env.obs_dim + env.act_dim + 1 + sum(widths))


def train_lower_bound(lanes: int, steps: int, state: int, per_step: int, keeps_dynamics: bool) -> int:
    """`lanes` lanes playing `steps` steps: their states and keys, plus each step's values (and,
    for a backward pass through the dynamics, each step's env state)."""
    return lanes * (state + KEY + steps * (per_step + (state if keeps_dynamics else 0)))


def eval_lower_bound(n_tasks: int, episodes: int, policies: int, state: int, per_step: int) -> int:
    """Every policy's `episodes` lanes of each task: state, key and one step's values each."""
    return n_tasks * episodes * policies * (state + KEY + per_step)


def gib(n: float) -> str:
    return f"{n / 2**30:.1f} GiB"


def check_fits(field: str, need: int, what: str, available: int | None = None) -> None:
    available = available_bytes() if available is None else available
    if need > available:
        raise ConfigError(field, f"{what} needs at least {gib(need)} at once (a lower bound), and "
                          f"{gib(available)} is free; make it smaller")


def policy_widths(policy) -> tuple[int, ...]:
    """Activation widths per sample (a cnn's conv maps counted as one value per channel: a lower bound)."""
    encoder = tuple(policy.cnn_channels) + tuple(policy.cnn_dense) if policy.encoder == "cnn" else tuple(policy.encoder)
    return encoder + tuple(policy.head_hidden) + tuple(policy.context_hidden) + (policy.context_dim,)


def check_training(cfg, spec, lane_steps: int, keeps_dynamics: bool, available: int | None = None) -> None:
    """Refuse a training config whose update cannot fit (`budget`, `family.n_tasks`)."""
    b = cfg.budget
    lanes = b.generalist_episodes * (2 if cfg.populations.dr_generalist else 1) + b.n_tasks * b.specialist_episodes
    need = train_lower_bound(lanes, lane_steps, lane_state_bytes(spec.env, spec.train),
                             step_bytes(spec.env, policy_widths(cfg.policy)), keeps_dynamics)
    check_fits("budget", need, f"one update of {lanes} episode lanes x {lane_steps} steps "
               f"(N={b.n_tasks} tasks)", available)


def check_evaluation(field: str, spec, family, episodes: int, linear: bool, policy, available: int | None = None,
                     dr_generalist: bool = False, hybrid: bool = False):
    """Refuse an evaluation of `episodes` per task of `family` that cannot fit."""
    # generalist, specialists (and the Riccati policy, the domain-randomization generalist, the hybrid)
    policies = 2 + int(linear) + int(dr_generalist) + int(hybrid)
    need = eval_lower_bound(family.n_tasks, episodes, policies, lane_state_bytes(spec.env, family),
                            step_bytes(spec.env, policy_widths(policy)))
    check_fits(field, need, f"evaluating {episodes} episodes x {family.n_tasks} tasks x {policies} policies",
               available)


def check_config_sizes(n_tasks: int, lanes: int, episodes: int, available: int | None = None) -> None:
    """Before a family is built (building one of 10^9 tasks is itself too big): one float per
    training lane, one key per evaluation lane, 64 floats per task; the largest term is named."""
    terms = [(lanes * FLOAT, "budget", f"{lanes} episode lanes an update"),
             (n_tasks * episodes * KEY, "eval.episodes", f"{episodes} evaluation episodes x {n_tasks} tasks"),
             (n_tasks * 64 * FLOAT, "family.n_tasks", f"N={n_tasks} tasks")]
    need, field, what = max(terms)
    check_fits(field, need, what, available)
