"""`gensp-compare RUN_DIR...`: finished runs evaluated on the same tasks and episodes, with
bootstrap confidence intervals, per-task tables, plots, and each run's deployment plan.

Every run is restored from its latest checkpoint and evaluated with ONE evaluation key, so
episode e of task i has the same initial state and noise for every policy of every run (common
random numbers). On linear families the estimator is the control variate of `evaluate.py`
(exact J*_i plus the paired mean of G - G_opt); elsewhere the plain mean.

Intervals are percentile bootstrap intervals. Episodes are resampled per task with indices
shared by all runs (the pairing of common random numbers survives resampling, so differences
between runs get paired intervals); runs whose training config differs only in `seed` form a
group, resampled over seeds first, then episodes (a two-stage bootstrap: the group's interval
covers seed-to-seed variation, a single run's only the evaluation noise).

The statistics of a population: per-task J_i, the rho-weighted mean, the worst task, the 10%
quantile over tasks (and the regret of the mean where an exact oracle exists). Their types and
`describe` live in `router.py`, which decides on them; this module estimates and reports.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import sys

import numpy as np

from gensp_jax import evaluate as ev
from gensp_jax.deploy import router
from gensp_jax.deploy.router import STATISTICS, Estimate, TaskSet, describe, interval, statistic
from gensp_jax.errors import ConfigError
from gensp_jax.experiment import memory
from gensp_jax.experiment.cli import ArgumentParser, fail, guarded
from gensp_jax.experiment.config import SPLITS, config_diff, tasks_of, training_identity
from gensp_jax.experiment.build import restore_run
from gensp_jax.experiment.plots import _plt
from gensp_jax.experiment.evaluation import population_returns, split_family
from gensp_jax.experiment.rundir import RunLock, can_write, check_writable, created_dirs, read_config, write_json
from gensp_jax.oracles import is_linear
from gensp_jax.tasks.base import normalize_descriptor

POPULATIONS = ("generalist", "specialists")


@dataclasses.dataclass(frozen=True)
class RunEvaluation:
    """One run's returns `G [N, E]` per population on the `TaskSet`, and what identifies it."""

    run_dir: str
    name: str
    step: int
    seed: int
    config: dict
    returns: dict
    data_per_task: list


# ----------------------------------------------------------------------------- statistics


def centered(ts: TaskSet, G: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(offset `[N]`, D `[N, E]`) with J_i = offset_i + mean_e D_ie: the control variate
    (J*_i, G - G_opt) on linear families, (0, G) elsewhere."""
    G = np.asarray(G, np.float64)
    if ts.optimal is None:
        return np.zeros(G.shape[0]), G
    return np.asarray(ts.oracle_J, np.float64), G - np.asarray(ts.optimal, np.float64)


def episode_indices(n_tasks: int, episodes: int, n_boot: int, seed: int):
    """Yields `(i, idx [B, E])`: task i's bootstrap resamples of its episodes, the same for every
    run (seeded by (seed, i)), so replicate b of two runs is paired."""
    for i in range(n_tasks):
        rng = np.random.default_rng([seed, i])
        yield i, rng.integers(0, episodes, size=(n_boot, episodes), dtype=np.int32)


def estimate_all(ts: TaskSet, runs: list[RunEvaluation], n_boot: int, seed: int) -> dict:
    """{(run name, population): Estimate} over every run and population, episode resamples
    shared (paired) across all of them."""
    parts = {(r.name, pop): centered(ts, G) for r in runs for pop, G in r.returns.items() if G is not None}
    reps = {k: np.empty((n_boot, ts.n_tasks)) for k in parts}
    for i, idx in episode_indices(ts.n_tasks, ts.episodes, n_boot, seed):
        for k, (offset, D) in parts.items():
            reps[k][:, i] = offset[i] + D[i][idx].mean(axis=1)
    return {k: Estimate(J=off + D.mean(axis=1), replicates=reps[k]) for k, (off, D) in parts.items()}


def group_estimate(members: list[Estimate], seed: int) -> Estimate:
    """Two-stage bootstrap of runs that differ only in their training seed: replicate b draws S
    of the S seeds with replacement and averages their episode replicates b. One member: itself."""
    if len(members) == 1:
        return members[0]
    S, B = len(members), members[0].replicates.shape[0]
    stacked = np.stack([m.replicates for m in members])                     # [S, B, N]
    draws = np.random.default_rng([seed, 1 << 20]).integers(0, S, size=(B, S))
    reps = stacked[draws, np.arange(B)[:, None]].mean(axis=1)               # [B, N]
    return Estimate(J=np.mean([m.J for m in members], axis=0), replicates=reps)


def difference(a: Estimate, b: Estimate, weights, name: str, confidence: float) -> dict:
    """Paired interval of statistic(a) - statistic(b) (rows of the replicates are paired)."""
    w = np.asarray(weights, np.float64)
    d = interval(statistic(a.J, w, name) - statistic(b.J, w, name),
                 statistic(a.replicates, w, name) - statistic(b.replicates, w, name), confidence)
    return {**d, "separated": bool(d["lo"] > 0 or d["hi"] < 0)}


def overlap(x: dict, y: dict) -> bool:
    return bool(x["lo"] <= y["hi"] and y["lo"] <= x["hi"])


# ----------------------------------------------------------------------------- grouping


def group_key(config: dict) -> str:
    """Runs with equal training configs up to `seed` share a key."""
    ident = {k: v for k, v in training_identity(config).items() if k != "seed"}
    return json.dumps(ident, sort_keys=True, default=str)


def group_runs(runs: list[RunEvaluation]) -> list[dict]:
    """[{"name", "runs": [names], "seeds", "differs_in": [dotted keys]}] in first-seen order;
    `differs_in` lists the config keys that set this group apart from the first group."""
    groups: dict[str, list[RunEvaluation]] = {}
    for r in runs:
        groups.setdefault(group_key(r.config), []).append(r)
    first = training_identity(runs[0].config)
    out = []
    for members in groups.values():
        ident = training_identity(members[0].config)
        differs = [k for k in config_diff(first, ident) if k != "seed"]
        out.append({"name": "+".join(m.name for m in members), "runs": [m.name for m in members],
                    "seeds": [m.seed for m in members], "differs_in": differs})
    return out


def compare(ts: TaskSet, runs: list[RunEvaluation], n_boot: int = 1000, confidence: float = 0.95,
            seed: int = 0) -> tuple[dict, dict]:
    """The comparison report and the estimates behind it ({(entry, population): Estimate},
    entries being run names and, for groups of several seeds, group names)."""
    if not 0.0 < confidence < 1.0:
        raise ConfigError("confidence", f"must be in (0, 1), got {confidence!r}")
    est = estimate_all(ts, runs, n_boot, seed)
    groups = group_runs(runs)
    for g in groups:
        if len(g["runs"]) > 1:
            for pop in POPULATIONS:
                est[(g["name"], pop)] = group_estimate([est[(r, pop)] for r in g["runs"]], seed)
    entries = [r.name for r in runs] + [g["name"] for g in groups if len(g["runs"]) > 1]
    report = {
        "family": ts.family, "split": ts.split, "n_tasks": ts.n_tasks, "tasks": ts.tasks,
        "episodes_per_task": ts.episodes, "eval_seed": ts.eval_seed, "estimator": ts.estimator,
        "oracle": ts.oracle, "oracle_J": None if ts.oracle_J is None else [float(x) for x in ts.oracle_J],
        "bootstrap": {"replicates": n_boot, "confidence": confidence, "seed": seed,
                      "method": "percentile; episodes resampled per task with indices shared by all "
                                "runs (paired); groups: seeds resampled, then episodes"},
        "runs": [{"name": r.name, "run_dir": r.run_dir, "step": r.step, "seed": r.seed} for r in runs],
        "groups": groups,
        "entries": {e: {pop: describe(est[(e, pop)], ts, confidence) for pop in POPULATIONS + ("hybrid",)
                        if (e, pop) in est} for e in entries},
        "pairs": pairs(entries, est, ts, confidence),
    }
    return report, est


def pairs(entries: list[str], est: dict, ts: TaskSet, confidence: float) -> list[dict]:
    """The comparisons that decide: each population across every two entries, and generalist vs
    specialists within each entry. Per statistic: the paired difference a - b with its interval,
    whether that interval excludes 0 (`separated`), and whether the marginal intervals overlap."""
    keys = [((a, p), (b, p)) for p in POPULATIONS for i, a in enumerate(entries) for b in entries[i + 1:]]
    keys += [((e, POPULATIONS[0]), (e, POPULATIONS[1])) for e in entries]
    w = np.asarray(ts.weights, np.float64)
    out = []
    for a, b in keys:
        row = {"a": {"entry": a[0], "population": a[1]}, "b": {"entry": b[0], "population": b[1]}}
        for name in STATISTICS:
            ia, ib = (interval(statistic(est[k].J, w, name), statistic(est[k].replicates, w, name), confidence)
                      for k in (a, b))
            row[name] = {"difference": difference(est[a], est[b], w, name, confidence),
                         "intervals_overlap": overlap(ia, ib)}
        out.append(row)
    return out


# ----------------------------------------------------------------------------- restoring runs


def data_per_task(exp) -> list:
    """Data each task's specialist trained on: demonstrations (bc) or episodes (the RL trainers)."""
    n = exp.spec.train.n_tasks
    if exp.cfg.trainer_name == "bc" and exp.demos_meta is not None:
        return [int(x) for x in exp.demos_meta["demos_per_task"]]
    return [int(exp.cfg.budget.specialist_episodes * exp.cfg.trainer.updates)] * n


def unique_names(run_dirs: list[str]) -> list[str]:
    """Short display names: the directory's base name, its parent prepended where they clash."""
    names = [os.path.basename(os.path.normpath(d)) for d in run_dirs]
    if len(set(names)) == len(names):
        return names
    return [os.path.relpath(os.path.normpath(d)) for d in run_dirs]


def task_set(exp, G: dict, split: str, episodes: int, eval_seed: int) -> TaskSet:
    """The TaskSet of a restored experiment from its `population_returns`."""
    family = split_family(exp, split)
    tasks = [{"task": i, "nearest_train_task": int(family.task_ids[i]),
              **{n: float(v) for n, v in zip(family.descriptor_names, family.raw_descriptor[i])}}
             for i in range(family.n_tasks)]
    oracle, oracle_J = ev.oracle_values(exp.spec, family, G["oracle_J"])
    oracle_J = None if oracle_J is None else np.asarray(oracle_J, np.float64)
    optimal = None if G["optimal"] is None else np.asarray(G["optimal"])
    return TaskSet(family=exp.spec.name, split=split, weights=np.asarray(family.weights, np.float64),
                   tasks=tasks, episodes=episodes, eval_seed=eval_seed, oracle=oracle,
                   oracle_J=oracle_J, optimal=optimal)


def check_same_tasks(configs: list[dict], names: list[str]) -> None:
    """Every run must have been trained on the same family (the same tasks get evaluated)."""
    for cfg, name in zip(configs[1:], names[1:]):
        family = lambda c: tasks_of(c["family"]) if isinstance(c.get("family"), dict) else c.get("family")
        diff = config_diff({"family": family(configs[0])}, {"family": family(cfg)})
        if diff:
            raise ConfigError("run_dir", f"{name} and {names[0]} were trained on different families "
                              f"(differ in: {', '.join(diff)}); gensp-compare evaluates all runs on the same tasks")


def evaluate_runs(run_dirs: list[str], split: str = "train", episodes: int | None = None,
                  eval_seed: int | None = None) -> tuple[TaskSet, list[RunEvaluation], list]:
    """Restore every run's latest checkpoint (the `gensp-eval` path) and evaluate it on the same
    tasks with the same key. Defaults (episodes, key) come from the first run's config. Returns
    the TaskSet, the evaluations and the restored (Experiment, state) pairs."""
    if not run_dirs:
        raise ConfigError("run_dir", "give at least one run directory")
    names = unique_names(run_dirs)
    configs = []
    for d in run_dirs:  # every input checked before anything is built
        config = read_config(d) if os.path.isdir(d) else None
        if config is None:
            raise ConfigError("run_dir", f"{d} holds no run (no config.json)")
        configs.append(config)
    check_same_tasks(configs, names)
    first = configs[0].get("eval") if isinstance(configs[0].get("eval"), dict) else {}
    episodes = first.get("episodes", 4096) if episodes is None else episodes
    eval_seed = first.get("seed", 1234) if eval_seed is None else eval_seed
    for field, v in (("eval.episodes", episodes), ("eval.seed", eval_seed)):
        if not isinstance(v, int) or isinstance(v, bool) or v < (2 if field == "eval.episodes" else 0):
            raise ConfigError(field, f"{names[0]}'s config holds {v!r}; give --episodes (an integer > 1)")
    ts, runs, restored = None, [], []
    for run_dir, name in zip(run_dirs, names):
        exp, state, step, config = restore_run(run_dir)
        memory.check_evaluation("--episodes", exp.spec, split_family(exp, split), episodes, is_linear(exp.spec),
                                exp.cfg.policy, dr_generalist=exp.cfg.populations.dr_generalist,
                                hybrid=exp.cfg.populations.hybrid)
        G = population_returns(exp, state, split, episodes, eval_seed)
        if ts is None:
            ts = task_set(exp, G, split, episodes, eval_seed)
        elif split_family(exp, split).n_tasks != ts.n_tasks:  # an instruction run's held-out paraphrases
            raise ConfigError("run_dir", f"{name}'s {split} split has {split_family(exp, split).n_tasks} tasks, "
                              f"{names[0]}'s {ts.n_tasks}; compare the runs on the train split")
        runs.append(RunEvaluation(run_dir=run_dir, name=name, step=step, seed=int(config.get("seed", 0)),
                                  config=config, data_per_task=data_per_task(exp),
                                  returns={p: np.asarray(G[p]) for p in POPULATIONS + ("hybrid",)
                                           if G[p] is not None}))
        restored.append((exp, state))
    return ts, runs, restored


# ----------------------------------------------------------------------------- deployment plans


def physical_descriptor(exp) -> np.ndarray:
    """`[N, C]` the training tasks' standardized physical parameters (the router's similarity
    measure), whatever context the policy reads: an instruction policy's descriptor holds its
    tokens, so its raw parameters are standardized here."""
    family = exp.spec.train
    if exp.cfg.policy.context == "instruction":
        return normalize_descriptor(family.raw_descriptor, family.raw_descriptor)
    return np.asarray(family.descriptor)


def plan_run(ts: TaskSet, run: RunEvaluation, est: dict, descriptor: np.ndarray, router_cfg) -> dict:
    """The router's plan for one run's generalist and specialists (`deployment.json`)."""
    if ts.split != "train":
        raise ConfigError("--split", "deployment plans route the training tasks; use --split train")
    facts = router.task_facts(router_cfg, ts.n_tasks, run.data_per_task)
    plan = router.route(est[(run.name, "generalist")], est[(run.name, "specialists")], ts, descriptor,
                        facts, router_cfg, hybrid=est.get((run.name, "hybrid")))
    return {"format": "gensp_jax.deployment", "version": 1, "run_dir": os.path.abspath(run.run_dir),
            "step": run.step, "family": ts.family, "estimator": ts.estimator,
            "episodes_per_task": ts.episodes, **plan}


# ----------------------------------------------------------------------------- tables and plots


def _cell(x: dict) -> str:
    return f"{x['J']:.5f} [{x['lo']:.5f}, {x['hi']:.5f}]"


def format_table(report: dict, plans: dict | None = None) -> str:
    """Per population, a block: tasks x entries, J with its interval (and J*), then the mean /
    worst / q10 rows (the hybrid's block where some entry trained one, "-" for the others); then
    the paired differences of the mean, and each run's deployment plan."""
    b = report["bootstrap"]
    out = [f"{report['family']} ({report['split']}, N={report['n_tasks']}, {report['episodes_per_task']} episodes "
           f"per task, {b['confidence']:.0%} intervals from {b['replicates']} bootstrap replicates): "
           f"{report['estimator']}"]
    entries, n, oracle = list(report["entries"]), report["n_tasks"], report["oracle_J"]
    hybrid = any("hybrid" in report["entries"][e] for e in entries)
    for pop in POPULATIONS + (("hybrid",) if hybrid else ()):
        cell = lambda e, pick: _cell(pick(report["entries"][e][pop])) if pop in report["entries"][e] else "-"
        head = [pop] + entries + (["J*"] if oracle else [])
        rows = [[str(i)] + [cell(e, lambda x: x["per_task"][i]) for e in entries]
                + ([f"{oracle[i]:.5f}"] if oracle else []) for i in range(n)]
        rows += [[name] + [cell(e, lambda x: x[name]) for e in entries] + ([""] if oracle else [])
                 for name in STATISTICS]
        widths = [max(len(r[c]) for r in rows + [head]) for c in range(len(head))]
        line = lambda r: "  ".join(x.rjust(w) for x, w in zip(r, widths))
        rule = line(["-" * w for w in widths])
        out += ["", line(head), rule] + [line(r) for r in rows[:n]] + [rule] + [line(r) for r in rows[n:]]
    out.append("")
    for g in report["groups"]:
        if len(g["runs"]) > 1:
            out.append(f"group {g['name']}: seeds {g['seeds']} (intervals over seeds and episodes)")
    for p in report["pairs"]:
        d, a, bb = p["mean"]["difference"], p["a"], p["b"]
        verdict = "separated" if d["separated"] else "not separated"
        out.append(f"mean {a['entry']}/{a['population']} - {bb['entry']}/{bb['population']} = "
                   f"{d['J']:+.5f} [{d['lo']:+.5f}, {d['hi']:+.5f}] ({verdict})")
    for name, plan in (plans or {}).items():
        out.append(f"deployment {name}: {plan['summary']}")
        for t in plan["tasks"]:
            e = t["expected_return"]
            out.append(f"  task {t['task']}: {t['policy']:<10} {t['criterion']:<19} J {_cell(e)}  {t['reason']}")
    return "\n".join(out)


def plot_per_task(path: str, report: dict) -> None:
    """Per-task J_i of every entry and population with its interval, J* as black marks."""
    plt = _plt()
    cols = [(e, p) for e in report["entries"] for p in POPULATIONS]
    n = report["n_tasks"]
    fig, ax = plt.subplots(figsize=(max(6, 0.9 * n + 3), 4.2), dpi=100)
    width = 0.8 / len(cols)
    x = np.arange(n)
    for k, (e, p) in enumerate(cols):
        t = report["entries"][e][p]["per_task"]
        J = np.array([r["J"] for r in t])
        err = np.array([[r["J"] - r["lo"] for r in t], [r["hi"] - r["J"] for r in t]])
        ax.errorbar(x - 0.4 + (k + 0.5) * width, J, yerr=np.maximum(err, 0), fmt="o", ms=4, capsize=3,
                    label=f"{e} / {p}")
    if report["oracle_J"]:
        ax.scatter(x, report["oracle_J"], marker="_", s=400, color="k", label=f"J* ({report['oracle']})", zorder=3)
    ax.set_xticks(x, [str(i) for i in range(n)])
    ax.set_xlabel("task")
    ax.set_ylabel("J_i (discounted return)")
    ax.set_title(f"{report['family']} ({report['split']}): per-task returns, "
                 f"{report['bootstrap']['confidence']:.0%} intervals")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_summary(path: str, report: dict) -> None:
    """Mean, worst task and 10% quantile of every entry and population with intervals."""
    plt = _plt()
    cols = [(e, p) for e in report["entries"] for p in POPULATIONS]
    fig, axes = plt.subplots(1, len(STATISTICS), figsize=(4 * len(STATISTICS), 0.45 * len(cols) + 1.8), dpi=100,
                             sharey=True)
    y = np.arange(len(cols))
    for ax, name in zip(axes, STATISTICS):
        vals = [report["entries"][e][p][name] for e, p in cols]
        J = np.array([v["J"] for v in vals])
        err = np.maximum(np.array([[v["J"] - v["lo"] for v in vals], [v["hi"] - v["J"] for v in vals]]), 0)
        ax.errorbar(J, y, xerr=err, fmt="o", capsize=3)
        ax.set_title(name)
        ax.set_xlabel("J")
    axes[0].set_yticks(y, [f"{e} / {p}" for e, p in cols])
    fig.suptitle(f"{report['family']}: summaries with {report['bootstrap']['confidence']:.0%} intervals")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# ----------------------------------------------------------------------------- CLI


def run_compare(run_dirs: list[str], out_dir: str | None = None, split: str = "train",
                episodes: int | None = None, n_boot: int = 1000, confidence: float | None = None,
                seed: int = 0, deploy_overrides: list[str] = (), deploy_config: str | None = None,
                plots: bool = True) -> tuple[dict, dict]:
    """`gensp-compare` without the argument parsing: evaluate, compare, route every run (on
    the training split), write `compare.json` and plots to `out_dir` and each run's
    `deployment.json` into its run directory. Returns (report, {run name: plan})."""
    router_cfg = router.load_router_config(list(deploy_overrides), deploy_config)  # bad input before any work
    confidence = router_cfg.confidence if confidence is None else confidence
    router_cfg = dataclasses.replace(router_cfg, confidence=confidence)
    out_dir = out_dir or os.path.join(run_dirs[0] if run_dirs else ".", "compare")
    check_writable(out_dir, "--out")
    writes_plans = split == "train"  # each run's deployment.json
    for d in run_dirs if writes_plans else ():
        why = can_write(d) if os.path.isdir(d) else None
        if why is not None:
            raise ConfigError("run_dir", f"cannot write deployment.json in {d}: {why}")
    with contextlib.ExitStack() as held:  # no run is trained or evaluated while it is compared
        for d in sorted({os.path.abspath(d) for d in run_dirs if os.path.isdir(d)}) if writes_plans else ():
            held.enter_context(RunLock(d))
        ts, runs, restored = evaluate_runs(run_dirs, split, episodes)
        report, est = compare(ts, runs, n_boot, confidence, seed)
        plans = {}
        if writes_plans:
            for run, (exp, _) in zip(runs, restored):
                plans[run.name] = plan_run(ts, run, est, physical_descriptor(exp), router_cfg)
            for run in runs:
                write_json(os.path.join(run.run_dir, "deployment.json"), plans[run.name])
            report["deployment"] = {name: {"plan": p["plan"], "summary": p["summary"]} for name, p in plans.items()}
    with created_dirs(out_dir):
        write_json(os.path.join(out_dir, "compare.json"), report)
        if plots:
            plot_per_task(os.path.join(out_dir, "per_task.png"), report)
            plot_summary(os.path.join(out_dir, "summary.png"), report)
    return report, plans


def main(argv: list[str] | None = None) -> None:
    """`gensp-compare RUN_DIR... [--out DIR] [--split train|heldout] [--episodes K] [--bootstrap B]
    [--confidence C] [--deploy-config FILE] [deploy.KEY=VALUE ...]`."""
    parser = ArgumentParser(prog="gensp-compare", description=main.__doc__)
    parser.add_argument("args", nargs="+", metavar="RUN_DIR | deploy.KEY=VALUE")
    parser.add_argument("--out", default=None, help="output directory (default FIRST_RUN/compare)")
    parser.add_argument("--split", default="train", choices=SPLITS)
    parser.add_argument("--episodes", type=int, default=None, help="episodes per task (default: the first run's)")
    parser.add_argument("--bootstrap", type=int, default=1000, help="bootstrap replicates")
    parser.add_argument("--confidence", type=float, default=None, help="interval level (default deploy.confidence)")
    parser.add_argument("--seed", type=int, default=0, help="bootstrap seed")
    parser.add_argument("--deploy-config", default=None, help="YAML with router thresholds and per-task facts")
    parser.add_argument("--no-plots", action="store_true")
    args = parser.parse_intermixed_args(argv)
    run_dirs = [a for a in args.args if "=" not in a]
    overrides = [a for a in args.args if "=" in a]
    for name, v in (("--episodes", args.episodes), ("--bootstrap", args.bootstrap)):
        if v is not None and v <= 1:
            fail(f"{name}: must be an integer > 1, got {v}")
    if args.seed < 0:
        fail(f"--seed: must be an integer >= 0, got {args.seed}")
    if args.confidence is not None and not 0.0 < args.confidence < 1.0:
        fail(f"--confidence: must be in (0, 1), got {args.confidence}")
    report, plans = guarded(run_compare)(run_dirs, args.out, args.split, args.episodes, args.bootstrap,
                                         args.confidence, args.seed, overrides, args.deploy_config, not args.no_plots)
    print(format_table(report, plans))
    out = args.out or os.path.join(run_dirs[0], "compare")
    print(f"wrote {os.path.join(out, 'compare.json')}" + ("" if args.no_plots else ", per_task.png, summary.png"))
    for name, run in zip(plans, report["runs"]):
        print(f"wrote {os.path.join(run['run_dir'], 'deployment.json')}")
    sys.stdout.flush()
