"""The one evaluation program and the report built from it.

`evaluation_program` compiles every policy's evaluation rollouts of one split (common random
numbers, the oracle's exact values, the classical baselines) for a point axis: one point (a
run) or P points of a sweep group stacked on a leading axis (families padded to the group's
largest N with weight-0 ghost tasks). `report_from_returns` turns one point's returns into
its `report.json` part, whoever trained it.
"""

from __future__ import annotations

import functools
import json
import os

import jax
import numpy as np

from gensp_jax import evaluate as ev
from gensp_jax import sharding
from gensp_jax import sweep_vmap as sv
from gensp_jax.errors import NonFiniteState
from gensp_jax.experiment.build import Experiment, program_cache
from gensp_jax.experiment.config import hybrid_updates, lane_steps
from gensp_jax.experiment.rundir import write_text
from gensp_jax.oracles import linear_baselines, oracle_returns
from gensp_jax.population import hybrid_trained
from gensp_jax.tasks import FamilySpec, TaskFamily
from gensp_jax.train.base import policy_state


def split_family(exp: Experiment, split: str) -> TaskFamily:
    return exp.spec.train if split == "train" else exp.spec.heldout


def _returns(gen_act, spec_act, dr_act, hybrid_act, env, name, oracle, episodes, train, family, gen_state,
             specialists, dr_state, hybrid_state, key, n_train=None):
    """All evaluation rollouts of one point (common random numbers) and its exact oracle values:
    (G_gen, G_spec, G_opt, J_opt, baselines, G_dr, G_hybrid). Task i is played by specialist
    `family.task_ids[i]` (the nearest training task on held-out splits), which sees task id 0:
    its context is none, and so by that task's hybrid head (`hybrid_act`, None: not trained);
    the domain-randomization generalist (`dr_act`, None: not trained) on the same episodes.
    n_train: the point's real training tasks when `train` is padded (a sweep group); None: all
    of them."""
    per_task = lambda act, states: ev.task_returns(env, ev.trainer_policy_fn(act), *ev.specialists_on(family, states),
                                                   key, episodes, per_task_params=True)
    G_gen = ev.task_returns(env, ev.trainer_policy_fn(gen_act), gen_state, family, key,
                            episodes, per_task_params=False)
    G_spec = per_task(spec_act, specialists)
    G_dr = None if dr_act is None else ev.task_returns(env, ev.trainer_policy_fn(dr_act), dr_state, family, key,
                                                       episodes, per_task_params=False)
    G_hybrid = None if hybrid_act is None else per_task(hybrid_act, hybrid_state)
    if oracle != "lqr":
        return G_gen, G_spec, None, None, None, G_dr, G_hybrid
    G_opt = ev.task_returns(env, ev.riccati_policy_fn, ev.riccati_gains(env, family), family, key,
                            episodes, per_task_params=True)
    spec = FamilySpec(name, env, train, family)
    return (G_gen, G_spec, G_opt, oracle_returns(spec, family), linear_baselines(spec, family, n_train=n_train),
            G_dr, G_hybrid)


def _point_families(exps, split: str):
    """(training families, `split`'s families, real training tasks) stacked over the points,
    padded to the largest N of each."""
    pad = lambda fams: sv.stack([sv.pad_family(f.replace(data=None), max(g.n_tasks for g in fams)) for f in fams])
    train = pad([e.spec.train for e in exps])
    family = train if split == "train" else pad([split_family(e, split) for e in exps])
    return train, family, np.array([e.spec.train.n_tasks for e in exps], np.int32)


def evaluation_program(exps, state, split: str = "train", episodes: int | None = None):
    """The evaluation of `split` compiled ahead of time for population states shaped like
    `state` (arrays or ShapeDtypeStructs): `program(state, key) -> (G_gen, G_spec, G_opt, J_opt,
    baselines, G_dr, G_hybrid)` (see `_returns`). `exps`: one `Experiment` (`state` unstacked) or a sweep group's list of them
    (`state` stacked `[P, ...]`, outputs `[P, N_max, ...]`; `point_returns` takes point i's).
    One point runs through the run's program cache; the host loop compiles it in a thread
    while training runs."""
    single = isinstance(exps, Experiment)
    exp = exps if single else exps[0]
    episodes = exp.cfg.eval.episodes if episodes is None else episodes
    dr_act = None if exp.dr_generalist is None else exp.dr_generalist.act
    hybrid_act = None if exp.hybrid is None else exp.hybrid.act
    statics = (exp.generalist.act, exp.specialist.act, dr_act, hybrid_act, exp.spec.env, exp.spec.name,
               ev.oracle_kind(exp.spec), episodes)
    fn = functools.partial(_returns, *statics)
    key = jax.eval_shape(jax.random.PRNGKey, 0)
    states = lambda s: (policy_state(s.generalist), policy_state(s.specialists), policy_state(s.dr_generalist),
                        policy_state(s.hybrid))
    if single:
        args = (exp.spec.train, split_family(exp, split), *states(state), key)
        programs = program_cache(exp)
        compiled = (jax.jit(fn).lower(*args).compile() if programs is None
                    else programs.compile(f"eval/{split}/{episodes}", fn, args))
        return lambda s, k: compiled(exp.spec.train, split_family(exp, split), *states(s), k)
    train, family, n_train = _point_families(exps, split)
    over_points = jax.vmap(fn, in_axes=(0, 0, 0, 0, 0, 0, None, 0))
    compiled = jax.jit(over_points).lower(train, family, *states(state), key, n_train).compile()
    return lambda s, k: compiled(train, family, *states(s), k, n_train)


def point_returns(returns, i: int, n_tasks: int):
    """Point i's returns (its first `n_tasks` tasks) of a group's evaluation program."""
    return jax.tree.map(lambda x: x[i, :n_tasks], returns)


def evaluate_points(exps, state, split: str, program) -> list[dict]:
    """Each point's report part for `split` from its compiled `evaluation_program`: one
    `Experiment` (`evaluate_populations`) or a group's list of them (state stacked)."""
    if isinstance(exps, Experiment):
        return [evaluate_populations(exps, state, split, program=program)]
    out = jax.device_get(program(state, jax.random.PRNGKey(exps[0].cfg.eval.seed)))
    return [report_from_returns(e, split, *point_returns(out, i, split_family(e, split).n_tasks))
            for i, e in enumerate(exps)]


def population_returns(exp: Experiment, state, split: str = "train", episodes: int | None = None,
                       seed: int | None = None, program=None) -> dict:
    """Raw evaluation returns on `split`, common random numbers for every policy: `generalist`,
    `specialists` `[N, E]` (held-out tasks: the nearest training task's specialist) and, on
    linear families, the Riccati policy's `optimal` `[N, E]` on the same episodes, the exact
    `oracle_J` `[N]` and the classical `baselines` (name -> `[N]`); None elsewhere; the
    domain-randomization generalist's `dr_generalist` and the hybrid's `hybrid` `[N, E]` where they
    were trained (the hybrid: once its heads have, after the first phase), else None. `program`: this split's `evaluation_program` if already compiled."""
    key = jax.random.PRNGKey(exp.cfg.eval.seed if seed is None else seed)
    # The evaluation runs on one device (several hosts: every process evaluates the whole state).
    state = jax.device_put(sharding.fully_addressable(state), jax.devices()[0])
    program = program or evaluation_program(exp, state, split, episodes)
    G_gen, G_spec, G_opt, J_opt, baselines, G_dr, G_hybrid = jax.device_get(program(state, key))
    if state.hybrid is not None and not hybrid_trained(state):
        G_hybrid = None  # a checkpoint of the first phase: the heads have not trained yet
    return {"generalist": G_gen, "specialists": G_spec, "optimal": G_opt, "oracle_J": J_opt,
            "baselines": baselines, "dr_generalist": G_dr, "hybrid": G_hybrid}


def evaluate_populations(exp: Experiment, state, split: str = "train", episodes: int | None = None,
                         seed: int | None = None, program=None) -> dict:
    """The report's evaluation part for `split` (`population_returns`, then `report_from_returns`)."""
    G = population_returns(exp, state, split, episodes, seed, program)
    return report_from_returns(exp, split, G["generalist"], G["specialists"], G["optimal"], G["oracle_J"],
                               G["baselines"], G["dr_generalist"], G["hybrid"])


def report_from_returns(exp: Experiment, split: str, G_gen, G_spec, G_opt=None, J_opt=None,
                        baselines: dict | None = None, G_dr=None, G_hybrid=None) -> dict:
    """The report's evaluation part for `split` from the evaluation returns `[N, E]` of both
    populations (and, on linear families, the Riccati policy's `G_opt` on the same episodes with
    the exact `J_opt [N]`, and the classical `baselines`: name -> `[N]`; the domain-randomization
    generalist's `G_dr`, with `context_gain`: what the generalist's context is worth beyond it;
    the hybrid's `G_hybrid`)."""
    family = split_family(exp, split)
    env = exp.spec.env
    oracle, J_opt = ev.oracle_values(exp.spec, family, J_opt)
    labels = list(range(family.n_tasks))
    w = np.asarray(family.weights, np.float64)
    # lqr: control variates on the paired optimal policy; exact: a closed form without a paired
    # policy; best_specialist (no closed form): the trained specialists are the reference.
    est = (lambda G: ev.per_task_estimates(G, G_opt, J_opt)) if oracle == "lqr" else ev.per_task_estimates
    J_opt = est(G_spec)[0] if J_opt is None else J_opt
    J_opt = np.asarray(J_opt, np.float64)
    J_gen, se_gen = est(G_gen)
    J_spec, se_spec = est(G_spec)
    report = {
        "family": exp.spec.name, "split": split, "n_tasks": family.n_tasks,
        "tasks": [{"task": i, "nearest_train_task": int(family.task_ids[i]),
                   **{name: float(v) for name, v in zip(family.descriptor_names, family.raw_descriptor[i])}}
                  for i in labels],
        "oracle": oracle, "oracle_J": [float(x) for x in J_opt],
        "oracle_mean": float(w @ J_opt),
        "estimator": ("control variate: exact J* + paired mean of (G - G_opt) on common random numbers"
                      if oracle == "lqr" else "Monte Carlo mean"),
        "eval_episodes_per_task": int(np.shape(G_gen)[1]),
        "populations": {"generalist": ev.summarize(J_gen, se_gen, w, J_opt, labels),
                        "specialists": ev.summarize(J_spec, se_spec, w, J_opt, labels)},
        "decomposition": ev.decomposition(w, J_opt, J_spec, J_gen),
    }
    if family.groups is not None:  # several embodiments: is each one solved by the one generalist?
        report["embodiments"] = ev.embodiment_summaries(env.names, family.group_bounds(), w, J_opt, J_gen, J_spec)
    if baselines is not None:
        report["baselines"] = {name: ev.summarize(J, np.zeros_like(J), w, J_opt, labels)
                               for name, J in baselines.items()}
    if G_dr is not None:
        J_dr, se_dr = est(G_dr)
        report["populations"]["dr_generalist"] = ev.summarize(J_dr, se_dr, w, J_opt, labels)
        report["context_gain"] = ev.paired_gain(np.asarray(G_gen, np.float64) - np.asarray(G_dr, np.float64), w)
    if G_hybrid is not None:
        J_h, se_h = est(G_hybrid)
        report["populations"]["hybrid"] = ev.summarize(J_h, se_h, w, J_opt, labels)
    if exp.spec.instructions is not None and exp.cfg.policy.context == "instruction":
        texts = exp.spec.instructions.train if split == "train" else exp.spec.instructions.heldout
        for row, text in zip(report["tasks"], texts):
            row["instruction"] = text
    if exp.spec.obs_layout is not None:
        report["obs_layout"] = [{"key": k, "shape": list(shape)} for k, shape in exp.spec.obs_layout]
    return report


def stated_budget(exp: Experiment) -> dict:
    """The report's `budget`: the config's data budget over the run's updates (BC: the
    demonstrations, no env interaction), with the demonstrations' counts where there are any."""
    cfg = exp.cfg
    steps = lane_steps(cfg.trainer, exp.spec.env.horizon)
    budget = cfg.budget.as_dict(cfg.trainer.updates, steps)
    if cfg.populations.dr_generalist:  # as many episodes as the generalist, outside the matched pair
        budget["env_steps_dr_generalist"] = budget["env_steps_generalist"]
        budget["env_steps_total"] += budget["env_steps_dr_generalist"]
    hybrid = hybrid_updates(cfg)
    if hybrid:  # the specialists' episodes per update, for the heads' own updates
        budget["updates_hybrid"] = hybrid
        budget["env_steps_hybrid"] = hybrid * cfg.budget.n_tasks * cfg.budget.specialist_episodes * steps
        budget["env_steps_total"] += budget["env_steps_hybrid"]
    if cfg.trainer_name == "bc":
        budget = {"mode": "demonstrations", "updates": cfg.trainer.updates, "env_steps_total": 0}
        if hybrid:
            budget["updates_hybrid"] = hybrid
    if exp.demos_meta is not None:
        budget["demos_per_task"] = exp.demos_meta["demos_per_task"]
        budget["demo_records"] = int(np.sum(np.asarray(exp.train_family.data.mask)))
    return budget


def nonfinite_entries(tree, prefix: str = "") -> list[str]:
    """Dotted keys of the floats in a report that are NaN or inf."""
    if isinstance(tree, float):
        return [] if np.isfinite(tree) else [prefix or "."]
    if isinstance(tree, dict):
        return [k for key, v in tree.items() for k in nonfinite_entries(v, f"{prefix}.{key}" if prefix else str(key))]
    if isinstance(tree, (list, tuple)):
        return [k for i, v in enumerate(tree) for k in nonfinite_entries(v, f"{prefix}[{i}]")]
    return []


def write_report(run_dir: str, name: str, report: dict) -> None:
    """`report` as `run_dir/name`, atomically, after checking every number in it is finite
    (a report of NaN is never written: `NonFiniteState`)."""
    bad = nonfinite_entries({k: v for k, v in report.items() if k != "timing"})
    if bad:
        raise NonFiniteState(f"the evaluation is not finite ({len(bad)} entries, e.g. {', '.join(bad[:3])}); "
                             f"{name} not written")
    write_text(os.path.join(run_dir, name), json.dumps(report, indent=1))
