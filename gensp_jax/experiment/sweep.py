"""Sweeps over N, seeds, the data budget n and any other config key: expand, plan, run, resume.

A sweep is a Hydra grid: `hydra.sweeper.params` of a `gensp_jax/configs/experiment/sweep_*.yaml` (the
same file `gensp-train -m` reads, so Hydra's launchers, submitit for SLURM included, run it
point by point with no code change), plus any `key=a,b,c` given on the command line. Every
point is a complete run directory `SWEEP_DIR/<key=value,...>/` (config.json, metrics.jsonl,
checkpoints/, report.json, report_heldout.json), whichever path trained it.

`plan` puts points that share every static fact into one group (`sweep_vmap`): a group trains
as ONE compiled program vmapped over its points; points that differ in a shape or a loop
length (`trainer.updates`, the number of episodes, a one-hot context's N...) go to separate
groups, and the plan says which keys split them. Behavior cloning on the full batch with a
descriptor (or no) context pads N to the group's N_max and holds the demonstrations as flat
records, so a sweep over N and seeds at a fixed total budget is one program.

Resume: a point with a finished report.json is never redone (the unfinished points of a group
train as a program of their own); a group interrupted mid-way (SIGINT/SIGTERM) checkpoints
its stacked state in `SWEEP_DIR/_groups/<id>/` (id: a hash of its points) and resumes there.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import time
from typing import Mapping, Sequence

import jax
import numpy as np

from gensp_jax import sweep_vmap as sv
from gensp_jax.errors import ConfigError
from gensp_jax.experiment import sweep_report
from gensp_jax.experiment.build import build_family, build_points
from gensp_jax.experiment.composition import _compose, _hydra_initialized, compose, hydra_value, resolved
from gensp_jax.experiment.config import ExperimentConfig, training_identity
from gensp_jax.experiment.loggers import check_loggers
from gensp_jax.experiment.loop import Group, Point, StopRequested, enable_compilation_cache, train_points, writing
from gensp_jax.experiment.plots import PlotWorker
from gensp_jax.experiment.provenance import provenance
from gensp_jax.experiment.rundir import check_resumable, write_text
from gensp_jax.train import bc

PATHS = ("auto", "sequential")
MAX_PAD_RATIO = 2.0  # records of the largest / smallest data budget padded into one program
GROUPS_DIR = "_groups"


# ----------------------------------------------------------------------------- grid


def split_overrides(overrides: Sequence[str]) -> tuple[list[str], dict[str, str]]:
    """(plain overrides, {key: sweep string}) of command-line overrides, with Hydra's grammar
    (`seed=0,1,2`, `lr=range(1,4)`, `x=choice(a,b)`)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    try:
        parsed = OverridesParser.create().parse_overrides(list(overrides))
    except Exception as e:  # hydra's OverrideParseException
        raise ConfigError("overrides", str(e).splitlines()[0]) from None
    plain, sweeps = [], {}
    for text, o in zip(overrides, parsed):
        if o.is_sweep_override():
            sweeps[o.get_key_element()] = text.split("=", 1)[1]
        else:
            plain.append(text)
    return plain, sweeps


def expand_grid(params: Mapping[str, str]) -> list[tuple[str, ...]]:
    """The cartesian product of `{key: "a,b,c"}` as override tuples, in Hydra's order (the
    first key varies slowest), as Hydra's basic sweeper expands `hydra.sweeper.params`."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parser = OverridesParser.create()
    axes = []
    for key, value in params.items():
        o = parser.parse_override(f"{key}={value}")
        values = list(o.sweep_string_iterator()) if o.is_sweep_override() else [o.get_value_element_as_str()]
        axes.append([f"{o.get_key_element()}={v}" for v in values])
    return list(itertools.product(*axes))


def point_name(overrides: Sequence[str]) -> str:
    """Directory name of a point: its swept overrides sorted by key (Hydra's override_dirname)."""
    return ",".join(sorted(overrides)).replace("/", "_") or "point"


def sweep_grid(overrides: Sequence[str]) -> tuple[list[str], dict[str, str], str]:
    """(plain overrides, grid {key: values}, experiment name) of a sweep command line: the
    config's `hydra.sweeper.params`, less the keys the command line pins (`key=value`), plus
    the command line's own sweeps (`key=a,b`), which replace the config's for the same key."""
    plain, cli_sweeps = split_overrides(overrides)
    with _hydra_initialized():
        base = _compose(plain)  # with Hydra's node: the sweeper's params
    params = {str(k): str(v) for k, v in (base.hydra.sweeper.get("params") or {}).items()}
    pinned = {o.split("=", 1)[0].lstrip("+~") for o in plain}
    params = {k: v for k, v in params.items() if k not in pinned}  # `key=value` pins a swept key
    params.update(cli_sweeps)
    return plain, params, str(base.name)


def make_points(sweep_dir: str, overrides: Sequence[str]) -> list[Point]:
    """Compose and validate every point (bad input fails here, before anything is built)."""
    plain, params, _ = sweep_grid(overrides)
    points = []
    for combo in expand_grid(params):
        name = point_name(combo)
        run_dir = hydra_value(os.path.join(sweep_dir, name))
        config, cfg = resolved(compose(plain + list(combo) + [f"run_dir={run_dir}"]))  # the command line's
        points.append(Point(name, config, cfg))
    if len({p.name for p in points}) != len(points):
        raise ConfigError("hydra.sweeper.params", "two points share a name; each key may appear once")
    for p in points:
        check_resumable(p.run_dir, p.config)
    return points


# ----------------------------------------------------------------------------- plan


def flat_bc_applies(cfg: ExperimentConfig, spec) -> bool:
    """Full-batch BC of one embodiment whose network shapes do not depend on N (descriptor or no
    context): `population.make_flat_bc` has one specialist trainer and no action masks."""
    return (cfg.trainer_name == "bc" and cfg.trainer.batch_size == 0 and not cfg.policy.shapes_depend_on_n()
            and spec.train.groups is None)


def demo_records(cfg: ExperimentConfig, spec) -> tuple[int, int]:
    """(total valid records, per-task padded length) of a BC point's demonstrations."""
    if cfg.trainer.dataset:
        demos, _ = bc.load_demos(cfg.trainer.dataset, spec.train.n_tasks)
        return int(np.sum(demos.mask)), int(demos.mask.shape[1])
    counts = bc.demos_counts(cfg.trainer.demos_per_task, spec.train.n_tasks, cfg.trainer.demos_total)
    return sum(counts) * spec.env.horizon, max(counts) * spec.env.horizon


def _task_shapes(tree) -> list:
    """The per-task shape of every leaf of a `[N, ...]` tree."""
    return [list(np.shape(x)[1:]) for x in jax.tree.leaves(tree)]


def signature(point: Point) -> tuple[dict, dict]:
    """(static facts, traced facts) of a point. Points with equal static facts can share one
    program; the traced facts (seed, optimizer values, family data, and for flat BC also N and
    the demonstrations) are what the program takes as arguments."""
    cfg = point.cfg
    ident = json.loads(json.dumps(training_identity(point.config)))
    traced = {"seed": ident.pop("seed", None), "family": ident.pop("family", None)}
    trainer = ident["trainer"]
    for key in sv.TRACED_TRAINER_FIELDS + ("data_seed", "demos_per_task", "demos_total", "dataset"):
        if key in trainer:
            traced[f"trainer.{key}"] = trainer.pop(key)
    spec = build_family(cfg)
    flat = flat_bc_applies(cfg, spec)
    static = {**ident, "env": repr(spec.env), "family_name": cfg.family,
              "chunk_updates": cfg.run.chunk_updates, "eval": dataclasses.asdict(cfg.eval),
              "path": "flat_bc" if flat else "vmap",
              "task_params": _task_shapes(spec.train.params),
              "descriptor": list(spec.train.descriptor.shape[1:]),
              "embodiments": spec.train.groups,  # tasks per embodiment; None: one embodiment
              "heldout": spec.heldout.n_tasks > 0}  # a group evaluates its held-out split if it has one
    if not flat:
        static["n_tasks"] = spec.train.n_tasks
    if cfg.trainer_name in ("bc", "bc_rl"):
        records, per_task = demo_records(cfg, spec)
        traced["records"] = records
        if not flat:
            static["demos_per_task_padded"] = per_task
    traced["n_tasks"] = spec.train.n_tasks
    return static, traced


def _split_by_records(points, traced) -> list[list]:
    """Greedy runs of points (sorted by record count) whose largest / smallest <= MAX_PAD_RATIO."""
    order = sorted(points, key=lambda p: traced[p.name]["records"])
    runs, current = [], []
    for p in order:
        if current and traced[p.name]["records"] > MAX_PAD_RATIO * traced[current[0].name]["records"]:
            runs.append(current)
            current = []
        current.append(p)
    return runs + [current]


def plan(points: Sequence[Point], path: str = "auto") -> list[Group]:
    """Groups of points, each one compiled program (see the module docstring)."""
    if path not in PATHS:
        raise ConfigError("--path", f"unknown {path!r}; allowed: {', '.join(PATHS)}")
    sigs = {p.name: signature(p) for p in points}
    if path == "sequential":
        return [Group([p], "single", sigs[p.name][0]) for p in points]
    by_static: dict[str, list] = {}
    for p in points:
        by_static.setdefault(json.dumps(sigs[p.name][0], sort_keys=True), []).append(p)
    traced = {name: t for name, (_, t) in sigs.items()}
    groups = []
    for key, members in by_static.items():
        static = json.loads(key)
        if any(p.cfg.mesh.devices != 1 or p.cfg.mesh.distributed or p.cfg.populations.dr_generalist
               or p.cfg.populations.hybrid for p in members):
            # a run sharded over devices is a program of its own; so is one with a
            # domain-randomization generalist or a hybrid (the vmapped group program trains the two)
            runs = [[p] for p in members]
        elif static["path"] == "flat_bc":
            runs = _split_by_records(members, traced)
        else:
            runs = [members]
        for run in runs:
            kind = static["path"] if len(run) > 1 else "single"
            n_max = max(traced[p.name]["n_tasks"] for p in run)
            records = max(traced[p.name].get("records", 0) for p in run)
            groups.append(Group(run, kind, static, n_max, records))
    return groups


def split_reasons(groups: Sequence[Group]) -> list[str]:
    """The static keys whose values differ between groups (why they are separate programs)."""
    if len(groups) < 2:
        return []
    flat = [dict(_flatten(g.signature)) for g in groups]
    keys = sorted(set().union(*flat))
    out = [k for k in keys if len({json.dumps(f.get(k), sort_keys=True) for f in flat}) > 1]
    if not out:
        out = ["data budgets more than %gx apart (padding would waste compute)" % MAX_PAD_RATIO]
    return out


def _flatten(d, prefix=""):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _flatten(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


def describe_plan(groups: Sequence[Group], requested: str = "auto") -> str:
    """One line: which path the sweep takes and why."""
    n_points = sum(len(g.points) for g in groups)
    vm = [g for g in groups if g.kind != "single"]
    if len(groups) == 1 and vm:
        head = f"vmapped path: {n_points} points in ONE compiled program ({vm[0].kind}"
        head += f", N padded to {vm[0].n_max})" if vm[0].kind == "flat_bc" else ")"
        return head
    if requested == "sequential":
        return f"sequential path (requested): {n_points} points, one program each"
    if not vm:
        why = split_reasons(groups)
        return (f"sequential path: {n_points} points, one program each"
                + (f" (they differ in {', '.join(why)})" if why and len(groups) > 1 else ""))
    sizes = "+".join(str(len(g.points)) for g in groups)
    return (f"vmapped path: {n_points} points in {len(groups)} compiled programs ({sizes} points); "
            f"separate programs because they differ in: {', '.join(split_reasons(groups))}")


# ----------------------------------------------------------------------------- running


def is_finished(point: Point) -> bool:
    path = os.path.join(point.run_dir, "report.json")
    if not os.path.exists(path):
        return False
    with open(path) as f:
        return json.load(f).get("status") == "finished"


def run_sweep(sweep_dir: str, overrides: Sequence[str], path: str = "auto", log=print,
              report: bool = True) -> dict:
    """Run (or resume) the sweep into `sweep_dir`; returns {"status", "path", "groups", ...}.
    Writes `sweep.json` (the plan) and, when every point is finished, the study
    (`sweep_report.json` and plots, `sweep_report.write_study`)."""
    t0 = time.perf_counter()
    points = make_points(sweep_dir, overrides)
    for p in points:
        check_loggers(p.cfg)
    enable_compilation_cache(points[0].cfg.run.compilation_cache)
    groups = plan(points, path)
    line = describe_plan(groups, path)
    log(line)
    os.makedirs(sweep_dir, exist_ok=True)
    prov = provenance(list(overrides))
    summary = {"overrides": list(overrides), "path": line, "requested_path": path,
               "n_points": len(points), "groups": [
                   {"id": g.gid, "kind": g.kind, "n_max": g.n_max, "n_records": g.n_records,
                    "points": [p.name for p in g.points]} for g in groups]}
    write_text(os.path.join(sweep_dir, "sweep.json"), json.dumps(summary, indent=1))
    status = "finished"
    with StopRequested().installed() as stop:
        for k, g in enumerate(groups):
            todo = [p for p in g.points if not is_finished(p)]
            if len(todo) < len(g.points):
                log(f"group {k + 1}/{len(groups)}: {len(g.points) - len(todo)} point(s) already finished, skipped")
            if not todo:
                continue
            if stop.signum is not None:
                status = "interrupted"
                break
            # Only the unfinished points train: a program of their own when some are done.
            g = g if len(todo) == len(g.points) else dataclasses.replace(
                g, points=todo, kind=g.kind if len(todo) > 1 else "single")
            log(f"group {k + 1}/{len(groups)} ({g.kind}): {len(todo)} point(s) to train")
            status = run_group(g, sweep_dir, stop, log, prov)
            if status != "finished":
                break
    summary.update(status=status, wall_s=time.perf_counter() - t0)
    if status == "finished" and report:
        trusted = frozenset(p.cfg.family for p in points if ":" in p.cfg.family)  # this command line's own
        study = sweep_report.write_study(sweep_dir, trusted=trusted)
        summary["study"] = {k: study[k] for k in ("fits", "problem2") if k in study}
    if status == "interrupted":
        log(f"stopped: finished points are kept; run the same command to resume {sweep_dir}")
    return summary


def run_group(group: Group, sweep_dir: str, stop, log, prov: dict | None = None) -> str:
    """Train a group's points (`loop.train_points`: one compiled program), evaluate both splits
    and write each point's run directory (`prov`: the reports' provenance). Returns "finished"
    or "interrupted"."""
    t_start = time.perf_counter()
    exps = build_points([p.cfg for p in group.points])
    build_s = time.perf_counter() - t_start
    splits = ("train", "heldout") if all(e.spec.heldout.n_tasks for e in exps) else ("train",)
    with writing(group.points):
        reports = train_points(group, exps, stop=stop, log=log, plotter=PlotWorker(), splits=splits,
                               state_dir=os.path.join(sweep_dir, GROUPS_DIR, group.gid),
                               label=f"group {group.gid}", t_start=t_start, provenance=prov)
    if reports[0]["status"] != "finished":
        return "interrupted"
    t = reports[0]["timing"]
    log(f"  group {group.gid}: {len(group.points)} point(s) in {time.perf_counter() - t_start:.1f} s (build and "
        f"demonstrations {build_s:.1f} s, init and compile {t['compile_s']:.1f} s, train {t['train_s']:.1f} s, "
        f"evaluation {t['eval_s']:.1f} s, writing {time.perf_counter() - t_start - t['total_s']:.1f} s)")
    return "finished"
