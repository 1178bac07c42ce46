"""The deployment router: per task, the generalist or its specialist, and the criterion that
decided (the lesson's problem 4 decision flow with problem 5's worst-case criterion first).

Per task i, with bootstrap intervals of J_i for both populations of one run:

1. worst_case_floor (problem 5): a task with a return floor keeps only policies whose return
   meets it (the interval's lower bound on safety-critical tasks, the estimate elsewhere); if
   just one meets it, that one serves the task; if neither, the higher one, flagged.
2. data_scarcity (problem 4, "is data limited?"): fewer than `min_specialist_data` episodes or
   demonstrations for the task's specialist: the generalist serves it (transfer helps).
3. dynamics_similarity (problem 4, "are dynamics similar?"): a task whose descriptor is far from
   every other task (distance to the nearest one over the family's median nearest-task
   distance > `max_dissimilarity`) gets its specialist, unless the measured specialist is worse
   than the generalist by more than `max_regret_rel`.
4. mean_regret: the generalist keeps the task while (J_spec - J_gen) / |J_ref| <= `max_regret_rel`
   (lower bounds on safety-critical tasks); otherwise the specialist.

The plan is `generalist` (every task), `specialists` (every task) or `hybrid`: the generalist
backbone with specialists for the tasks that fail its criteria. Pure functions on arrays; the
CLI (`gensp-compare`) writes the result as `deployment.json` in the run directory.

The estimates it decides on are defined here too (`TaskSet`, `Estimate`, `interval`,
`describe`): `compare.py` computes them and imports them from here.
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Any

import numpy as np
import yaml

from gensp_jax.configs import CONFIG_DIR
from gensp_jax.errors import ConfigError

CRITERIA = ("worst_case_floor", "data_scarcity", "dynamics_similarity", "mean_regret")
PLANS = ("generalist", "specialists", "hybrid", "hybrid_heads")  # hybrid: the generalist on some tasks
STATISTICS = ("mean", "worst", "q10")
# Beside the Hydra groups, not one of them: the router's config is not part of a training run's.
DEFAULTS_PATH = os.path.join(CONFIG_DIR, "deploy.yaml")


# ----------------------------------------------------------------------------- estimates


@dataclasses.dataclass(frozen=True)
class TaskSet:
    """What every compared run is evaluated on. `optimal` `[N, E]` (the Riccati policy's returns
    on the same episodes) and `oracle_J` `[N]` are set for linear families; `oracle_J` alone for
    families with a closed-form optimum (`oracle: exact`); neither for the rest."""

    family: str
    split: str
    weights: np.ndarray
    tasks: list
    episodes: int
    eval_seed: int
    oracle: str
    oracle_J: np.ndarray | None = None
    optimal: np.ndarray | None = None

    @property
    def n_tasks(self) -> int:
        return len(self.weights)

    @property
    def estimator(self) -> str:
        if self.optimal is not None:
            return "control variate: exact J* + paired mean of (G - G_opt) on common random numbers"
        return "Monte Carlo mean on common random numbers"


@dataclasses.dataclass(frozen=True)
class Estimate:
    """A population's per-task returns: point estimates `J [N]` and bootstrap replicates
    `replicates [B, N]` (rows resampled alike across runs: pair them by row)."""

    J: np.ndarray
    replicates: np.ndarray


def statistic(J: np.ndarray, weights: np.ndarray, name: str) -> np.ndarray:
    """`mean` (rho-weighted), `worst` (min over tasks) or `q10` of `J [..., N]` -> `[...]`."""
    if name == "mean":
        return J @ weights
    if name == "worst":
        return J.min(axis=-1)
    if name == "q10":
        return np.quantile(J, 0.1, axis=-1)
    raise ValueError(f"statistic: unknown {name!r}; allowed: {', '.join(STATISTICS)}")


def interval(point: float, replicates: np.ndarray, confidence: float) -> dict:
    """{"J", "lo", "hi"}: the point estimate and the percentile interval of its replicates."""
    tail = 0.5 * (1.0 - confidence)
    lo, hi = np.quantile(replicates, [tail, 1.0 - tail])
    return {"J": float(point), "lo": float(lo), "hi": float(hi)}


def describe(est: Estimate, ts: TaskSet, confidence: float) -> dict:
    """Per-task intervals and the mean / worst / q10 summaries (plus regret on exact oracles)."""
    w = np.asarray(ts.weights, np.float64)
    out = {"per_task": [{"task": i, **interval(est.J[i], est.replicates[:, i], confidence)}
                        for i in range(ts.n_tasks)]}
    for name in STATISTICS:
        out[name] = interval(statistic(est.J, w, name), statistic(est.replicates, w, name), confidence)
    out["worst_task"] = int(np.argmin(est.J))
    if ts.oracle_J is not None:
        J_star = float(w @ ts.oracle_J)
        out["regret"] = interval(J_star - w @ est.J, J_star - est.replicates @ w, confidence)
    return out


# ----------------------------------------------------------------------------- config


@dataclasses.dataclass(frozen=True)
class RouterConfig:
    """Thresholds (documented in `gensp_jax/configs/deploy.yaml`, the same defaults) and the
    per-task facts: `floor`, `safety`, `data` are one value for all tasks or one per task."""

    max_regret_rel: float = 0.05
    min_specialist_data: float = 20
    max_dissimilarity: float = 3.0
    confidence: float = 0.95
    floor: Any = None
    safety: Any = False
    data: Any = None


@dataclasses.dataclass(frozen=True)
class TaskFacts:
    """Per-task facts `[N]`: floor (nan: none), safety flag, data available to the specialist."""

    floor: np.ndarray
    safety: np.ndarray
    data: np.ndarray


def _per_task(field: str, value, n: int, check, allowed: str, default) -> list:
    """`value` (one value, or a list of `n`) as `n` entries; None entries become `default`, the
    others must pass `check`."""
    values = list(value) if isinstance(value, (list, tuple)) else [value] * n
    if len(values) != n:
        raise ConfigError(f"deploy.{field}", f"{len(values)} values for {n} tasks; give one value or one per task")
    for v in values:
        if v is not None and not check(v):
            raise ConfigError(f"deploy.{field}", f"{v!r} is not allowed; expected {allowed}")
    return [default if v is None else v for v in values]


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def task_facts(cfg: RouterConfig, n_tasks: int, default_data) -> TaskFacts:
    """Validated facts for `n_tasks` tasks; `data` entries left null take `default_data [N]`
    (what the run's specialists trained on)."""
    floor = _per_task("floor", cfg.floor, n_tasks, _number, "a number or null", math.nan)
    safety = _per_task("safety", cfg.safety, n_tasks, lambda v: isinstance(v, bool), "true or false", False)
    data = _per_task("data", cfg.data, n_tasks, lambda v: _number(v) and v >= 0, "a number >= 0 or null", None)
    data = [d if v is None else v for v, d in zip(data, default_data)]
    return TaskFacts(floor=np.asarray(floor, np.float64), safety=np.asarray(safety, bool),
                     data=np.asarray(data, np.float64))


def validate_router_config(values: dict) -> RouterConfig:
    """A `RouterConfig` from a plain dict (the YAML and its overrides), one-line errors."""
    fields = {f.name: f for f in dataclasses.fields(RouterConfig)}
    for key in values:
        if key not in fields:
            raise ConfigError(f"deploy.{key}", f"unknown key; allowed: {', '.join(fields)}")
    cfg = RouterConfig(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in values.items()})
    for key in ("max_regret_rel", "min_specialist_data", "max_dissimilarity"):
        v = getattr(cfg, key)
        if not _number(v) or v < 0:
            raise ConfigError(f"deploy.{key}", f"must be a number >= 0, got {v!r}")
    if not _number(cfg.confidence) or not 0.0 < cfg.confidence < 1.0:
        raise ConfigError("deploy.confidence", f"must be in (0, 1), got {cfg.confidence!r}")
    return cfg


def load_router_config(overrides: list[str] = (), path: str | None = None) -> RouterConfig:
    """Defaults from `gensp_jax/configs/deploy.yaml`, then the YAML at `path`, then dotted
    `overrides` (`deploy.KEY=VALUE` or `KEY=VALUE`, values parsed as YAML)."""
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    try:
        cfg = OmegaConf.load(DEFAULTS_PATH)
        if path is not None:
            if not os.path.exists(path):
                raise ConfigError("--deploy-config", f"no file {path}")
            cfg = OmegaConf.merge(cfg, OmegaConf.load(path))
        dotlist = [o[len("deploy."):] if o.startswith("deploy.") else o for o in overrides]
        cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist(dotlist))
        values = OmegaConf.to_container(cfg, resolve=True)
    except OmegaConfBaseException as e:
        raise ConfigError("deploy", str(e).splitlines()[0]) from None
    except RecursionError:
        raise ConfigError("--deploy-config", f"{path} is nested too deeply to be a router config") from None
    except yaml.YAMLError as e:  # a malformed --deploy-config
        raise ConfigError("--deploy-config", f"{path} is not valid YAML: {str(e).splitlines()[0]}") from None
    return validate_router_config(values)


# ----------------------------------------------------------------------------- criteria


def dissimilarity(descriptor: np.ndarray) -> np.ndarray:
    """`[N]` distance of each task's (normalized) descriptor `[N, C]` to its nearest other task,
    over the median of those distances: ~1 on an evenly spread family, large for an outlier.
    One task: 0. A median of 0 (duplicated tasks): 0 for duplicates, inf for the rest."""
    z = np.asarray(descriptor, np.float64)
    n = z.shape[0]
    if n < 2:
        return np.zeros(n)
    d = np.sqrt(((z[:, None, :] - z[None, :, :]) ** 2).sum(-1))
    np.fill_diagonal(d, np.inf)
    nearest = d.min(axis=1)
    med = np.median(nearest)
    if med <= 0:
        return np.where(nearest > 0, np.inf, 0.0)
    return nearest / med


def relative_regret(j_gen: float, j_spec: float, j_ref: float) -> float:
    """(J_spec - J_gen) / |J_ref|: how much the generalist loses against the specialist."""
    return (j_spec - j_gen) / max(abs(j_ref), 1e-12)


def decide_task(gen: dict, spec: dict, j_ref: float, floor: float, safety: bool, data: float,
                ratio: float, cfg: RouterConfig) -> dict:
    """{"policy": "generalist" | "specialist", "criterion", "reason", "meets_floor"} for one task.
    `gen`, `spec`: {"J", "lo", "hi"}; safety-critical tasks are read at their lower bounds."""
    stat = "lo" if safety else "J"
    what = "lower bound" if safety else "estimate"
    g, s = gen[stat], spec[stat]
    regret = relative_regret(g, s, j_ref)
    out = lambda policy, criterion, reason, meets=None: {
        "policy": policy, "criterion": criterion, "reason": reason, "meets_floor": meets}
    if not math.isnan(floor):
        g_ok, s_ok = g >= floor, s >= floor
        if not g_ok and s_ok:
            return out("specialist", "worst_case_floor", f"the generalist's {what} {g:.5g} is below the floor "
                       f"{floor:.5g}; the specialist's {s:.5g} meets it", True)
        if g_ok and not s_ok:
            return out("generalist", "worst_case_floor", f"the specialist's {what} {s:.5g} is below the floor "
                       f"{floor:.5g}; the generalist's {g:.5g} meets it", True)
        if not g_ok:
            best = "generalist" if g >= s else "specialist"
            return out(best, "worst_case_floor", f"no policy meets the floor {floor:.5g} (generalist {g:.5g}, "
                       f"specialist {s:.5g}); the {best} is the higher", False)
    meets = None if math.isnan(floor) else True
    if data < cfg.min_specialist_data:
        return out("generalist", "data_scarcity", f"{data:.6g} episodes/demonstrations for a specialist < "
                   f"min_specialist_data {cfg.min_specialist_data:.6g}: the generalist (transfer) serves it", meets)
    if ratio > cfg.max_dissimilarity:
        if -regret > cfg.max_regret_rel:
            return out("generalist", "mean_regret", f"dynamics unlike the rest (dissimilarity {ratio:.3g} > "
                       f"{cfg.max_dissimilarity:.3g}) but the specialist is worse by {-regret:.2%} > "
                       f"max_regret_rel {cfg.max_regret_rel:.2%}", meets)
        return out("specialist", "dynamics_similarity", f"descriptor {ratio:.3g}x the family's median distance "
                   f"from its nearest task > max_dissimilarity {cfg.max_dissimilarity:.3g}: dynamics unlike "
                   "the rest", meets)
    if regret > cfg.max_regret_rel:
        return out("specialist", "mean_regret", f"the generalist's regret against the specialist ({what}s) "
                   f"{regret:.2%} > max_regret_rel {cfg.max_regret_rel:.2%}", meets)
    return out("generalist", "mean_regret", f"the generalist's regret against the specialist ({what}s) "
               f"{regret:.2%} <= max_regret_rel {cfg.max_regret_rel:.2%}: one policy serves it", meets)


def consider_hybrid(d: dict, h: dict, s: dict, j_ref: float, floor: float, safety: bool, cfg: RouterConfig) -> dict:
    """A task that `decide_task` gave its specialist may go to its hybrid head instead (the trained
    generalist's frozen encoder with a per-task head, `populations.hybrid`: one perception model
    for every task): when the head is within `max_regret_rel` of the specialist and meets the
    task's floor; `h`, `s`: {"J", "lo", "hi"}, read at the lower bounds on safety-critical tasks.
    `route` takes the heads only where every such task of the plan passes."""
    stat = "lo" if safety else "J"
    if d["policy"] != "specialist" or (not math.isnan(floor) and h[stat] < floor):
        return d
    loss = relative_regret(h[stat], s[stat], j_ref)
    if loss > cfg.max_regret_rel:
        return d
    return {**d, "policy": "hybrid", "reason": d["reason"] + f"; the hybrid head (the generalist's frozen encoder) "
            f"is within {loss:.2%} <= max_regret_rel {cfg.max_regret_rel:.2%} of the specialist: it serves the "
            "task on the shared perception"}


def route(gen: Estimate, spec: Estimate, ts: TaskSet, descriptor: np.ndarray, facts: TaskFacts,
          cfg: RouterConfig, hybrid: Estimate | None = None) -> dict:
    """The deployment plan of one run: per-task decisions with expected returns and intervals,
    and the mean / worst / q10 of the plan against all-generalist and all-specialists (and the
    all-hybrid-heads plan where the run trained the hybrid: `consider_hybrid` per task)."""
    c = cfg.confidence
    ratio = dissimilarity(descriptor)
    ref = (ts.oracle_J if ts.oracle_J is not None else np.maximum(gen.J, spec.J))
    tasks, heads = [], []
    for i in range(ts.n_tasks):
        g = interval(gen.J[i], gen.replicates[:, i], c)
        s = interval(spec.J[i], spec.replicates[:, i], c)
        floor, safety = float(facts.floor[i]), bool(facts.safety[i])
        d = decide_task(g, s, float(ref[i]), floor, safety, float(facts.data[i]), float(ratio[i]), cfg)
        h = None if hybrid is None else interval(hybrid.J[i], hybrid.replicates[:, i], c)
        with_head = d if h is None else consider_hybrid(d, h, s, float(ref[i]), floor, safety, cfg)
        tasks.append({**{k: v for k, v in ts.tasks[i].items() if k != "nearest_train_task"}, **d,
                      "generalist": g, "specialist": s, **({} if h is None else {"hybrid": h}),
                      "reference_J": float(ref[i]), "regret_rel": relative_regret(g["J"], s["J"], float(ref[i])),
                      "dissimilarity": float(ratio[i]),
                      "facts": {"floor": None if math.isnan(facts.floor[i]) else float(facts.floor[i]),
                                "safety": bool(facts.safety[i]), "data": float(facts.data[i])}})
        heads.append(with_head)
    # One kind of per-task policy per plan (a deployment holds two parameter sets): the hybrid's
    # heads where every task that needs its own policy is served by its head, else the specialists.
    routed = [t["policy"] == "specialist" for t in tasks]
    if any(routed) and all(h["policy"] == "hybrid" for h, r in zip(heads, routed) if r):
        tasks = [{**t, **h} for t, h in zip(tasks, heads)]
    for t in tasks:
        t["expected_return"] = t[t["policy"]]
    chosen = np.asarray([t["policy"] for t in tasks])
    options = {"generalist": gen, "specialist": spec, **({} if hybrid is None else {"hybrid": hybrid})}
    idx, tasks_axis = _index(chosen, options), np.arange(ts.n_tasks)
    reps = np.stack([e.replicates for e in options.values()])  # [K, B, N]
    plan = Estimate(J=np.stack([e.J for e in options.values()])[idx, tasks_axis],
                    replicates=reps[idx[None, :], np.arange(reps.shape[1])[:, None], tasks_axis[None, :]])
    kind = ("generalist" if (chosen == "generalist").all() else "specialists" if (chosen == "specialist").all()
            else "hybrid_heads" if (chosen == "hybrid").all() else "hybrid")
    rows = [("plan", plan), ("generalist", gen), ("specialists", spec)] + ([] if hybrid is None else [("hybrid", hybrid)])
    described = {name: describe(e, ts, c) for name, e in rows}
    summary = {name: {k: d[k] for k in ("mean", "worst", "q10")} for name, d in described.items()}
    return {"plan": kind, "summary": plan_sentence(kind, tasks), "use_specialist": (chosen == "specialist").tolist(),
            "policy_per_task": chosen.tolist(), "tasks": tasks, "expected": summary,
            "thresholds": {k: getattr(cfg, k) for k in ("max_regret_rel", "min_specialist_data",
                                                        "max_dissimilarity", "confidence")},
            "reference": ts.oracle if ts.oracle_J is not None else "better of the two populations"}


def _index(chosen: np.ndarray, options: dict) -> np.ndarray:
    """`[N]` index of each task's chosen policy among `options`' keys."""
    names = list(options)
    return np.asarray([names.index(c) for c in chosen], np.int64)


def plan_sentence(kind: str, tasks: list[dict]) -> str:
    """One line a person reads first."""
    if kind == "generalist":
        return "generalist on every task"
    if kind == "specialists":
        return "specialists on every task"
    if kind == "hybrid_heads":
        return "hybrid heads (the generalist's frozen encoder, a head per task) on every task"
    parts = []
    for policy, label in (("specialist", "specialists"), ("hybrid", "hybrid heads")):
        mine = [t for t in tasks if t["policy"] == policy]
        if mine:
            parts.append(f"{label} on " + ", ".join(f"task {t['task']} ({t['criterion']})" for t in mine))
    return "hybrid: generalist backbone, " + "; ".join(parts)
