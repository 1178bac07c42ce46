"""Evaluation: per-task returns with standard errors, summaries, regret and its decomposition.

Episodes use common random numbers: episode e of task i gets the same initial state and noise
for every policy evaluated with the same key. For linear-Gaussian families this gives a
control-variate estimator: J_i(pi) = J_i* (exact, Riccati) + mean_e[G_pi - G_opt], whose standard
error is that of the paired difference: orders of magnitude below the plain Monte Carlo one.
"""

from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from gensp_jax.errors import ConfigError
from gensp_jax.oracles import is_linear, lqr
from gensp_jax.tasks.base import Env, TaskFamily
from gensp_jax.tasks.embodiment import vmap_over_tasks
from gensp_jax.train.rollout import episode_return

# policy_fn(params, obs, task_id, descriptor, t) -> action
PolicyFn = Callable


def task_returns(env: Env, policy_fn: PolicyFn, params, family: TaskFamily, key: jax.Array,
                 n_episodes: int, per_task_params: bool, episode: Callable = episode_return,
                 indices=None) -> jax.Array:
    """Returns `[N, n_episodes]`; task i's episodes use keys split from fold_in(key, i).

    per_task_params: params lead with `[N]` (specialists, per-task gains) instead of being
    shared by all tasks (generalist). Each embodiment group (`tasks.embodiment`) is its own
    vmapped batch. episode: `episode(env, act, task, task_id, descriptor, key)` of one episode
    (default its return; `rollout.episode_trajectory` records it), its output `[N,
    n_episodes, ...]`. indices `[N]`: the tasks' indices in the family they were taken from,
    which their keys fold in (default 0..N-1), so a subset plays the same episodes.
    """
    n = family.n_tasks
    indices = jnp.arange(n) if indices is None else jnp.asarray(indices)
    keys = jax.vmap(lambda i: jax.random.split(jax.random.fold_in(key, i), n_episodes))(indices)

    def one_task(env_g):
        def run(p, task, tid, desc, task_keys):
            act = lambda obs, tid_, desc_, t: policy_fn(p, obs, tid_, desc_, t)
            return jax.vmap(lambda k: episode(env_g, act, task, tid, desc, k))(task_keys)
        return run if per_task_params else lambda *rest: run(params, *rest)

    per_task = (family.params, family.task_ids, family.descriptor, keys)
    return vmap_over_tasks(env, family, one_task, *((params,) + per_task if per_task_params else per_task))


def trainer_policy_fn(act) -> PolicyFn:
    """PolicyFn of a `Trainer.act` (params are a policy `TrainState`; ignores t)."""
    return lambda state, obs, tid, desc, t: act(state, obs, tid, desc)


def specialists_on(family: TaskFamily, specialists):
    """(the specialists' parameters per task of `family`, leaves `[N_family, ...]`: task i is
    played by specialist `family.task_ids[i]`, the nearest training task's on held-out splits;
    `family` as they see it: task id 0, their context is none)."""
    return (jax.tree.map(lambda p: p[family.task_ids], specialists),
            family.replace(task_ids=jnp.zeros_like(family.task_ids)))


def riccati_policy_fn(params, obs, tid, desc, t):
    """PolicyFn of the time-varying Riccati gains: params are `K [H, m, n]` of one task."""
    del tid, desc
    return -params[t] @ obs


def riccati_gains(env: Env, family: TaskFamily) -> jax.Array:
    """`[N, H, m, n]` optimal gains of each task."""
    solve = functools.partial(lqr.riccati, gamma=env.discount, horizon=env.horizon)
    return jax.vmap(lambda task: solve(task).K)(family.params)


def per_task_estimates(G: np.ndarray, G_ref: np.ndarray | None = None,
                       J_ref: np.ndarray | None = None):
    """(J `[N]`, stderr `[N]`) from returns `G [N, E]`; with a paired reference (its returns on
    the same episodes `G_ref [N, E]` and exact values `J_ref [N]`), the control-variate estimate."""
    G = np.asarray(G, np.float64)
    e = G.shape[1]
    if G_ref is None:
        return G.mean(1), G.std(1, ddof=1) / np.sqrt(e)
    D = G - np.asarray(G_ref, np.float64)
    return np.asarray(J_ref, np.float64) + D.mean(1), D.std(1, ddof=1) / np.sqrt(e)


def summarize(J: np.ndarray, stderr: np.ndarray, weights: np.ndarray, oracle_J: np.ndarray,
              task_labels=None) -> dict:
    """Population summary: per-task J, rho-weighted mean, worst task, 10% quantile (over tasks),
    regret J*_spec - J(pi) absolute and relative to |J*_spec|, and the worst per-task regret."""
    J, w, oracle_J = (np.asarray(x, np.float64) for x in (J, weights, oracle_J))
    mean = float(w @ J)
    oracle_mean = float(w @ oracle_J)
    regret = oracle_mean - mean
    task_regret = oracle_J - J
    labels = list(range(len(J))) if task_labels is None else list(task_labels)
    worst_regret_task = int(np.argmax(task_regret))
    return {
        "per_task": [{"task": int(labels[i]), "J": float(J[i]), "J_stderr": float(stderr[i]),
                      "regret": float(task_regret[i])} for i in range(len(J))],
        "mean": mean,
        "mean_stderr": float(np.sqrt(np.sum((w * stderr) ** 2))),
        "worst": float(np.min(J)),
        "worst_task": int(labels[int(np.argmin(J))]),
        "q10": float(np.quantile(J, 0.1)),
        "regret": regret,
        "regret_rel": regret / abs(oracle_mean),
        "worst_task_regret": float(task_regret[worst_regret_task]),
        "worst_task_regret_rel": float(task_regret[worst_regret_task] / abs(oracle_J[worst_regret_task])),
        "worst_regret_task": int(labels[worst_regret_task]),
    }


def paired_gain(D: np.ndarray, weights) -> dict:
    """What one policy gains over another from their returns' paired differences `D [N, E]`
    (the same episodes: common random numbers): per task the mean and its standard error, the
    rho-weighted mean with its standard error, and the tasks where the gain is more than two
    standard errors from 0 either way."""
    D, w = np.asarray(D, np.float64), np.asarray(weights, np.float64)
    mean, se = D.mean(1), D.std(1, ddof=1) / np.sqrt(D.shape[1])
    return {"per_task": [{"task": i, "gain": float(m), "stderr": float(s)} for i, (m, s) in enumerate(zip(mean, se))],
            "mean": float(w @ mean), "mean_stderr": float(np.sqrt(np.sum((w * se) ** 2))),
            "tasks_better": [int(i) for i in np.flatnonzero(mean > 2 * se)],
            "tasks_worse": [int(i) for i in np.flatnonzero(mean < -2 * se)]}


def decomposition(weights, oracle_J, J_spec, J_gen) -> dict:
    """Problem 1: R(gen) = [J*_spec - sum rho J_i(spec)] + [sum rho (J_i(spec) - J_i(gen))]."""
    w = np.asarray(weights, np.float64)
    return {
        "optimization_error_specialists": float(w @ (np.asarray(oracle_J) - np.asarray(J_spec))),
        "generalist_vs_specialists": float(w @ (np.asarray(J_spec) - np.asarray(J_gen))),
    }


def embodiment_summaries(names, bounds, weights, oracle_J, J_gen, J_spec) -> list[dict]:
    """Per embodiment group (`names [G]`, task `bounds [(start, stop)]`): the rho-weighted mean
    return of the generalist and of the specialists over its tasks (rho renormalized within the
    group), the oracle's, their regrets and the generalist's gap to the specialists relative to
    |specialists|: the report's answer to "does one generalist solve every embodiment?"."""
    out = []
    for name, (a, b) in zip(names, bounds):
        if b <= a:
            continue
        w = np.asarray(weights, np.float64)[a:b]
        w = w / w.sum()
        m = lambda J: float(w @ np.asarray(J, np.float64)[a:b])
        gen, spec, opt = m(J_gen), m(J_spec), m(oracle_J)
        out.append({"embodiment": name, "tasks": list(range(a, b)), "generalist_mean": gen, "specialists_mean": spec,
                    "oracle_mean": opt, "generalist_regret": opt - gen, "specialists_regret": opt - spec,
                    "generalist_vs_specialists_rel": (spec - gen) / max(abs(spec), 1e-12)})
    return out


def oracle_kind(spec) -> str:
    """The family's oracle, decided here only: `lqr` (linear-Gaussian: exact Riccati values and
    a paired optimal policy), `exact` (the env's closed-form `optimal_return`), or
    `best_specialist` (no closed form: the trained specialists are the reference)."""
    if is_linear(spec):
        return "lqr"
    return "exact" if spec.env.optimal_return is not None else "best_specialist"


def oracle_values(spec, family: TaskFamily, J_lqr=None):
    """(oracle kind, exact J* `[N]` of `family` or None): the Riccati values `J_lqr` the
    evaluation program computed (`lqr`), the env's closed form (`exact`), none (`best_specialist`)."""
    kind = oracle_kind(spec)
    if kind == "lqr":
        return kind, J_lqr
    return kind, (jax.vmap(spec.env.optimal_return)(family.params) if kind == "exact" else None)


def expert_name(spec) -> str:
    """The family's exact expert for demonstrations: the Riccati-optimal policy of linear
    families, the env's `optimal_action` (bandits); `ConfigError` where there is none."""
    if oracle_kind(spec) == "lqr":
        return "riccati"
    if spec.env.optimal_action is not None:
        return "optimal_action"
    raise ConfigError("trainer.expert_run", f"{spec.name} has no exact expert; name a finished run whose "
                     "trained specialists record the demonstrations (or give trainer.dataset)")


def oracle_expert(spec, family: TaskFamily):
    """(policy_fn, per-task params, name) of the family's exact expert (`expert_name`) on `family`."""
    name = expert_name(spec)
    if name == "riccati":
        return riccati_policy_fn, riccati_gains(spec.env, family), name
    return (lambda a, obs, tid, desc, t: a), jax.vmap(spec.env.optimal_action)(family.params), name
