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
import hashlib
import itertools
import json
import os
import time
from typing import Mapping, Sequence

import jax
import numpy as np

from gensp_jax import evaluate as ev
from gensp_jax import sweep_vmap as sv
from gensp_jax.experiment import run as run_mod
from gensp_jax.experiment.config import ConfigError, ExperimentConfig, training_identity, validate

PATHS = ("auto", "sequential")
MAX_PAD_RATIO = 2.0  # records of the largest / smallest data budget padded into one program
GROUPS_DIR = "_groups"


@dataclasses.dataclass(frozen=True)
class SweepPoint:
    """One point: its name (its swept overrides, joined), resolved config and validated cfg."""

    name: str
    config: dict
    cfg: ExperimentConfig

    @property
    def run_dir(self) -> str:
        return self.cfg.run_dir


@dataclasses.dataclass
class Group:
    """Points trained by one compiled program. kind: `flat_bc` (N padded to n_max, flat
    demonstration records padded to n_records), `vmap` (identical shapes), `single` (one
    point: the ordinary `train`)."""

    points: list
    kind: str
    signature: dict
    n_max: int = 0
    n_records: int = 0

    @property
    def gid(self) -> str:
        names = "\n".join(sorted(p.name for p in self.points))
        return hashlib.sha1(names.encode()).hexdigest()[:10]


# ----------------------------------------------------------------------------- grid


def _hydra_compose(overrides: Sequence[str], return_hydra_config: bool = False):
    from hydra import compose, initialize_config_dir
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    from gensp_jax.configs import CONFIG_DIR

    try:
        with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
            return compose(config_name="config", overrides=list(overrides), return_hydra_config=return_hydra_config)
    except (HydraException, OmegaConfBaseException) as e:
        text = str(e).splitlines()[0]
        if text.startswith("Could not override '"):
            key = text.split("'")[1]
            raise ConfigError(key, f"unknown key; the keys of each group are in {CONFIG_DIR}/<group>/*.yaml or config.yaml") from None
        raise ConfigError("overrides", text) from None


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
    base = _hydra_compose(plain, return_hydra_config=True)
    params = {str(k): str(v) for k, v in (base.hydra.sweeper.get("params") or {}).items()}
    pinned = {o.split("=", 1)[0].lstrip("+~") for o in plain}
    params = {k: v for k, v in params.items() if k not in pinned}  # `key=value` pins a swept key
    params.update(cli_sweeps)
    return plain, params, str(base.name)


def make_points(sweep_dir: str, overrides: Sequence[str]) -> list[SweepPoint]:
    """Compose and validate every point (bad input fails here, before anything is built)."""
    from omegaconf import OmegaConf

    plain, params, _ = sweep_grid(overrides)
    points = []
    for combo in expand_grid(params):
        name = point_name(combo)
        run_dir = os.path.join(sweep_dir, name)
        quoted = run_dir.replace("\\", "\\\\").replace("'", "\\'")
        cfg = _hydra_compose(plain + list(combo) + [f"run_dir='{quoted}'"])
        config = OmegaConf.to_container(cfg, resolve=True)
        config.pop("hydra", None)
        points.append(SweepPoint(name, config, validate(config)))
    if len({p.name for p in points}) != len(points):
        raise ConfigError("hydra.sweeper.params", "two points share a name; each key may appear once")
    for p in points:
        run_mod.check_resumable(p.run_dir, p.config)
    return points


# ----------------------------------------------------------------------------- plan


def flat_bc_applies(cfg: ExperimentConfig) -> bool:
    """Full-batch BC whose network shapes do not depend on N (descriptor or no context)."""
    return (cfg.trainer_name == "bc" and cfg.trainer.batch_size == 0
            and cfg.policy.context in ("none", "descriptor") and cfg.policy.head != "multihead")


def demo_records(cfg: ExperimentConfig, spec) -> tuple[int, int]:
    """(total valid records, per-task padded length) of a BC point's demonstrations."""
    from gensp_jax.train import bc

    if cfg.trainer.dataset:
        demos, _ = bc.load_demos(cfg.trainer.dataset, spec.train.n_tasks)
        return int(np.sum(demos.mask)), int(demos.mask.shape[1])
    counts = bc.demos_counts(cfg.trainer.demos_per_task, spec.train.n_tasks, cfg.trainer.demos_total)
    return sum(counts) * spec.env.horizon, max(counts) * spec.env.horizon


def _task_shapes(tree) -> list:
    """The per-task shape of every leaf of a `[N, ...]` tree."""
    return [list(np.shape(x)[1:]) for x in jax.tree.leaves(tree)]


def signature(point: SweepPoint) -> tuple[dict, dict]:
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
    spec = run_mod.build_family(cfg)
    flat = flat_bc_applies(cfg)
    static = {**ident, "env": repr(spec.env), "family_name": cfg.family,
              "chunk_updates": cfg.run.chunk_updates, "eval": dataclasses.asdict(cfg.eval),
              "path": "flat_bc" if flat else "vmap",
              "task_params": _task_shapes(spec.train.params),
              "descriptor": list(spec.train.descriptor.shape[1:]),
              "embodiments": spec.train.groups}  # tasks per embodiment; None: one embodiment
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


def plan(points: Sequence[SweepPoint], path: str = "auto") -> list[Group]:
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
        if static["embodiments"] is not None:
            # Several embodiments step as separate batches per point; the point-vmapped
            # programs do not group lanes, so each such point is its own program.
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
    if not vm and any(g.signature["embodiments"] is not None for g in groups):
        return (f"sequential path: {n_points} points, one program each (a family of several "
                "embodiments is not vmapped over points)")
    if not vm:
        why = split_reasons(groups)
        return (f"sequential path: {n_points} points, one program each"
                + (f" (they differ in {', '.join(why)})" if why and len(groups) > 1 else ""))
    sizes = "+".join(str(len(g.points)) for g in groups)
    return (f"vmapped path: {n_points} points in {len(groups)} compiled programs ({sizes} points); "
            f"separate programs because they differ in: {', '.join(split_reasons(groups))}")


# ----------------------------------------------------------------------------- running


def is_finished(point: SweepPoint) -> bool:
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
    run_mod.enable_compilation_cache(points[0].cfg.run.compilation_cache)
    groups = plan(points, path)
    line = describe_plan(groups, path)
    log(line)
    os.makedirs(sweep_dir, exist_ok=True)
    summary = {"overrides": list(overrides), "path": line, "requested_path": path,
               "n_points": len(points), "groups": [
                   {"id": g.gid, "kind": g.kind, "n_max": g.n_max, "n_records": g.n_records,
                    "points": [p.name for p in g.points]} for g in groups]}
    with open(os.path.join(sweep_dir, "sweep.json"), "w") as f:
        json.dump(summary, f, indent=1)
    status = "finished"
    with run_mod.StopRequested().installed() as stop:
        for k, g in enumerate(groups):
            todo = [p for p in g.points if not is_finished(p)]
            if len(todo) < len(g.points):
                log(f"group {k + 1}/{len(groups)}: {len(g.points) - len(todo)} point(s) already finished, skipped")
            if not todo:
                continue
            if stop.signum is not None:
                status = "interrupted"
                break
            # Only the unfinished points train: a program of its own when some are done.
            g = g if len(todo) == len(g.points) else dataclasses.replace(
                g, points=todo, kind=g.kind if len(todo) > 1 else "single")
            log(f"group {k + 1}/{len(groups)} ({g.kind}): {len(todo)} point(s) to train")
            if g.kind == "single":
                status = _run_single(g.points[0], log)
            else:
                status = run_group(g, sweep_dir, stop, log)
            if status != "finished":
                break
    summary.update(status=status, wall_s=time.perf_counter() - t0)
    if status == "finished" and report:
        from gensp_jax.experiment import sweep_report

        study = sweep_report.write_study(sweep_dir)
        summary["study"] = {k: study[k] for k in ("fits", "problem2") if k in study}
    if status == "interrupted":
        log(f"stopped: finished points are kept; run the same command to resume {sweep_dir}")
    return summary


def _run_single(point: SweepPoint, log) -> str:
    rep = run_mod.train(point.cfg, point.config, log=log)
    if rep["status"] != "finished":
        return "interrupted"
    _write_heldout_alone(point)
    return "finished"


def _write_heldout_alone(point: SweepPoint) -> None:
    if run_mod.build_family(point.cfg).heldout.n_tasks:
        run_mod.evaluate_run(point.run_dir, "heldout")


def build_group(group: Group) -> list:
    """Each point's `Experiment`, with the expert's demonstrations (BC) of all points recorded
    in one program: on the padded families, as many episodes as the largest n_i, each point's
    own data seed; a point keeps its first N tasks and first n_i episodes, which are exactly
    the ones `run.build` records alone (the PRNG splits are prefix-consistent)."""
    specs = []
    for p in group.points:
        specs.append(run_mod.build_family(p.cfg))
    demos = [None] * len(specs)
    cfg0 = group.points[0].cfg
    if cfg0.trainer_name in ("bc", "bc_rl") and not any(p.cfg.trainer.dataset or p.cfg.trainer.expert_run
                                                         for p in group.points):
        demos = record_group_demos(group, specs)
    exps = []
    for p, spec, d in zip(group.points, specs, demos):
        gen, specialists = run_mod.build_trainers(p.cfg, spec)
        from gensp_jax.population import make_population

        if d is None and p.cfg.trainer_name in ("bc", "bc_rl"):
            family, meta = run_mod.attach_demos(p.cfg, spec)
        else:
            family, meta = (spec.train, None) if d is None else (spec.train.replace(data=d[0]), d[1])
        exps.append(run_mod.Experiment(p.cfg, spec, family, gen, specialists, make_population(gen, specialists), meta))
    return exps


def record_group_demos(group: Group, specs) -> list:
    """[(Demos, meta)] per point, recorded in one vmapped program (see `build_group`)."""
    from gensp_jax.oracles import is_linear
    from gensp_jax.train import bc

    counts = [bc.demos_counts(p.cfg.trainer.demos_per_task, s.train.n_tasks, p.cfg.trainer.demos_total)
              for p, s in zip(group.points, specs)]
    n_max = max(s.train.n_tasks for s in specs)
    e_max = max(max(c) for c in counts)
    spec0 = specs[0]
    families = sv.stack([sv.pad_family(s.train, n_max) for s in specs])
    keys = np.stack([np.asarray(jax.random.PRNGKey(p.cfg.trainer.data_seed)) for p in group.points])

    def one(family, key):
        policy_fn, params, _ = ev.oracle_expert(spec0, family)
        return bc.record_expert(spec0.env, policy_fn, params, family, e_max, key)

    obs, actions = jax.device_get(jax.jit(jax.vmap(one))(families, keys))
    expert = "riccati" if is_linear(spec0) else "optimal_action"
    out = []
    for i, (p, s, c) in enumerate(zip(group.points, specs, counts)):
        n, m = s.train.n_tasks, max(c)
        demos = bc.demos_from_episodes(obs[i, :n, :m], actions[i, :n, :m], c)
        meta = {"family": s.name, "n_tasks": n, "obs_dim": s.env.obs_dim, "act_dim": s.env.act_dim,
                "horizon": s.env.horizon, "demos_per_task": c, "expert": expert,
                "data_seed": p.cfg.trainer.data_seed}
        out.append((demos, meta))
    return out


def _group_inputs(group: Group, exps):
    """Stacked inputs of the group's program: states' keys, padded families, data, values."""
    flat = group.kind == "flat_bc"
    pad = lambda fam: sv.pad_family(fam.replace(data=None) if flat else fam, group.n_max)
    families = sv.stack([pad(e.train_family) for e in exps])
    data = sv.stack([sv.flatten_demos(e.train_family.data, group.n_records) for e in exps]) if flat else None
    values = sv.stack([sv.SweepValues.of(e.cfg.trainer) for e in exps])
    keys = np.stack([np.asarray(jax.random.PRNGKey(e.cfg.seed)) for e in exps])
    return keys, families, data, values


def _group_program(group: Group, rep):
    """(init, update) of the group's program, built from a representative Experiment."""
    cfg = rep.cfg
    if group.kind == "flat_bc":
        return sv.make_flat_bc(cfg.trainer, rep.spec.env, cfg.policy, group.n_max)

    def build_population(trainer_cfg):
        from gensp_jax.population import make_population

        gen, specialists = run_mod.build_trainers(dataclasses.replace(cfg, trainer=trainer_cfg), rep.spec)
        return make_population(gen, specialists)

    return rep.trainer.init, sv.make_population_update(build_population, cfg.trainer)


def _point_metrics(m, i: int, n_tasks: int) -> dict:
    return {"generalist": jax.tree.map(lambda x: x[i], m["generalist"]),
            "specialists": jax.tree.map(lambda x: x[i, :, :n_tasks], m["specialists"])}


def run_group(group: Group, sweep_dir: str, stop, log) -> str:
    """Train a group's points in one compiled program, evaluate them in another, and write each
    point's run directory. Returns "finished" or "interrupted"."""
    from gensp_jax.experiment.checkpoint import Checkpointer

    t_start = time.perf_counter()
    exps = build_group(group)
    build_s = time.perf_counter() - t_start
    rep = exps[0]
    cfg = rep.cfg
    keys, families, data, values = _group_inputs(group, exps)
    init, update = _group_program(group, rep)
    group_dir = os.path.join(sweep_dir, GROUPS_DIR, group.gid)
    group_config = {"points": [p.name for p in group.points], "signature": group.signature,
                    "n_max": group.n_max, "n_records": group.n_records}
    ckpt = Checkpointer(group_dir, keep=1)
    t0 = time.perf_counter()
    if ckpt.latest_step() is not None:
        abstract = jax.eval_shape(jax.vmap(init), keys, families)
        states, step = ckpt.restore(abstract, group_config, quarantine=True)
        log(f"resuming group {group.gid} from update {step}")
    else:
        states, step = jax.jit(jax.vmap(init))(keys, families), 0
    for p in group.points:
        os.makedirs(p.run_dir, exist_ok=True)
        with open(os.path.join(p.run_dir, "config.json"), "w") as f:
            json.dump(p.config, f, indent=1)
        run_mod.write_metrics(p.run_dir, run_mod.read_metrics(p.run_dir, up_to_step=step))
    k = cfg.run.chunk_updates
    chunk = jax.jit(sv.make_sweep_chunk(update, k), donate_argnums=0)
    chunk = chunk.lower(states, families, data, values).compile()
    compile_s = time.perf_counter() - t0
    n_chunks, done = cfg.trainer.updates // k, step // k
    t1 = time.perf_counter()
    with run_mod.count_compiles() as n_compiles:
        for c in range(done, n_chunks):
            states, metrics = chunk(states, families, data, values)
            step = (c + 1) * k
            m = jax.device_get(metrics)
            for i, (p, e) in enumerate(zip(group.points, exps)):
                run_mod.append_metrics(p.run_dir, run_mod.chunk_metrics(step, _point_metrics(m, i, e.train_family.n_tasks)))
            log(f"  group {group.gid}: update {step}/{cfg.trainer.updates}")
            last = c + 1 == n_chunks
            if stop.signum is not None or last or (c + 1) % cfg.run.checkpoint_every_chunks == 0:
                ckpt.save(step, states, group_config)
            if stop.signum is not None and not last:
                ckpt.close()
                log(f"signal {stop.signum}: checkpointed group {group.gid} at update {step}")
                return "interrupted"
        jax.block_until_ready(states)
    train_s = time.perf_counter() - t1
    ckpt.close()
    t2 = time.perf_counter()
    reports = evaluate_group(group, exps, states)
    eval_s = time.perf_counter() - t2
    timing = {"group": group.gid, "path": group.kind, "points_in_program": len(group.points),
              "group_build_s": build_s, "group_compile_s": compile_s, "group_train_s": train_s, "group_eval_s": eval_s,
              "n_train_compiles": 1 + n_compiles[0]}
    for i, (p, e) in enumerate(zip(group.points, exps)):
        if is_finished(p):
            continue
        write_point(p, e, unstack_state(states, i, e.train_family.n_tasks), step, reports[i], timing)
    log(f"  group {group.gid}: {len(group.points)} points in {time.perf_counter() - t_start:.1f} s "
        f"(build and demonstrations {build_s:.1f} s, init and compile {compile_s:.1f} s, train {train_s:.1f} s, "
        f"eval {eval_s:.1f} s, writing {time.perf_counter() - t_start - build_s - compile_s - train_s - eval_s:.1f} s)")
    return "finished"


def unstack_state(states, i: int, n_tasks: int):
    """Point i's `PopulationState` with its own N specialists (the standalone layout)."""
    return states.replace(generalist=sv.unstack(states.generalist, i),
                          specialists=sv.unstack(states.specialists, i, n_tasks))


# ----------------------------------------------------------------------------- evaluation


def _concat_families(a, b):
    cat = lambda x, y: np.concatenate([np.asarray(x), np.asarray(y)], axis=0)
    return a.replace(params=jax.tree.map(cat, a.params, b.params), descriptor=cat(a.descriptor, b.descriptor),
                     weights=cat(a.weights, b.weights), task_ids=cat(a.task_ids, b.task_ids),
                     raw_descriptor=cat(a.raw_descriptor, b.raw_descriptor), data=None)


def eval_layout(exps, n_max: int):
    """(families `[P, n_max + h_max]`: each point's padded training tasks then its padded
    held-out tasks, units, slices {(point, split): unit rows})."""
    h_max = max(e.spec.heldout.n_tasks for e in exps)
    fams, rows, point, task, spec, fold = [], {}, [], [], [], []
    for p, e in enumerate(exps):
        train = sv.pad_family(e.spec.train, n_max)
        held = sv.pad_family(e.spec.heldout, h_max)
        fams.append(_concat_families(train, held))
        for split, fam, offset in (("train", e.spec.train, 0), ("heldout", e.spec.heldout, n_max)):
            start = len(point)
            n = fam.n_tasks
            point += [p] * n
            task += list(range(offset, offset + n))
            spec += list(np.arange(n) if split == "train" else np.asarray(fam.task_ids))
            fold += list(range(n))
            rows[(p, split)] = slice(start, start + n)
    units = sv.EvalUnits(*(np.asarray(x, np.int32) for x in (point, task, spec, fold)))
    return sv.stack(fams), units, rows


def evaluate_group(group: Group, exps, states) -> list[dict]:
    """Both splits of every point in one program; -> per point {"train": report, "heldout": report}."""
    from gensp_jax.oracles import is_linear
    from gensp_jax.train.base import policy_state

    rep = exps[0]
    families, units, rows = eval_layout(exps, group.n_max)
    linear = is_linear(rep.spec)
    key = jax.random.PRNGKey(rep.cfg.eval.seed)
    fn = jax.jit(sv.unit_returns, static_argnums=(0, 1, 2, 8, 9))
    out = jax.device_get(fn(rep.spec.env, rep.generalist.act, rep.specialist.act,
                            policy_state(states.generalist), policy_state(states.specialists),
                            families, units, key, rep.cfg.eval.episodes, linear))
    reports = []
    for p, e in enumerate(exps):
        reports.append({split: run_mod.report_from_returns(e, split, *(x[rows[(p, split)]] for x in out))
                        for split in ("train", "heldout")})
    return reports


def write_point(point: SweepPoint, exp, state, step: int, reports: dict, timing: dict) -> None:
    """A point's run directory as `train` leaves it: checkpoint, demos, report(s), plots."""
    from gensp_jax.experiment.checkpoint import Checkpointer

    run_dir = point.run_dir
    if exp.demos_meta is not None:
        from gensp_jax.train.bc import save_demos

        save_demos(os.path.join(run_dir, "demos.npz"), exp.train_family.data, exp.demos_meta,
                   exp.train_family.embodiment())
    ckpt = Checkpointer(run_dir, keep=exp.cfg.run.keep_checkpoints)
    ckpt.save(step, state, point.config)
    ckpt.close()
    budget = run_mod.stated_budget(exp)
    share = 1.0 / timing["points_in_program"]
    t = {**timing, "train_s": timing["group_train_s"] * share, "compile_s": timing["group_compile_s"] * share,
         "env_steps": budget["env_steps_total"],
         "env_steps_per_s": budget["env_steps_total"] / max(timing["group_train_s"] * share, 1e-9),
         "note": "train_s and compile_s are the group's shared by its points"}
    train = {**reports["train"], "status": "finished", "step": step, "budget": budget,
             "trainer": exp.cfg.trainer_name, "timing": t, "sweep": {"group": timing["group"], "path": timing["path"]}}
    held = {**reports["heldout"], "status": "evaluated", "step": step, "trainer": exp.cfg.trainer_name}
    if exp.cfg.run.plots:
        from gensp_jax.experiment import plots

        plots.write_all(run_dir, train, run_mod.read_metrics(run_dir))
    run_mod.write_report(run_dir, "report_heldout.json", held)
    run_mod.write_report(run_dir, "report.json", train)  # last: its presence marks the point finished
