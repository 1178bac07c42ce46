"""The one host loop: train a group of points (one point: a run; several: a sweep group stacked
on a leading point axis) in jitted chunks, with progress, signals, checkpoints, resume and a
finiteness check per chunk, then evaluate every point and write its run directory. This
module and the CLIs are the only places with side effects (files, signals)."""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import json
import os
import signal
import threading
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

import jax
import numpy as np
from tqdm import tqdm

from gensp_jax import evaluate as ev
from gensp_jax import sharding
from gensp_jax import sweep_vmap as sv
from gensp_jax.errors import ConfigError, NonFiniteState
from gensp_jax.experiment.build import Experiment, build_trainers, program_cache
from gensp_jax.experiment.checkpoint import Checkpointer
from gensp_jax.experiment.config import ExperimentConfig, hybrid_updates, main_updates, total_updates
from gensp_jax.experiment.evaluation import evaluate_points, evaluation_program, stated_budget, write_report
from gensp_jax.experiment.loggers import run_loggers
from gensp_jax.experiment.provenance import provenance as provenance_of
from gensp_jax.experiment.provenance import stamped
from gensp_jax.experiment.rundir import RunLock, check_resumable, created_dirs, read_metrics, write_metrics, write_text
from gensp_jax.oracles import oracle_returns
from gensp_jax.population import make_chunk, make_flat_bc, make_population, member_finite
from gensp_jax.train import bc

COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"


@dataclasses.dataclass(frozen=True)
class Point:
    """One run: its name (a sweep point's swept overrides, joined), resolved config and
    validated cfg."""

    name: str
    config: dict
    cfg: ExperimentConfig

    @property
    def run_dir(self) -> str:
        return self.cfg.run_dir


@dataclasses.dataclass
class Group:
    """Points trained by one compiled program. kind: `single` (one point, the program a run
    compiles alone), `vmap` (identical shapes, vmapped over points), `flat_bc` (N padded to
    n_max, flat demonstration records padded to n_records)."""

    points: list
    kind: str = "single"
    signature: dict | None = None
    n_max: int = 0
    n_records: int = 0

    @property
    def gid(self) -> str:
        names = "\n".join(sorted(p.name for p in self.points))
        return hashlib.sha1(names.encode()).hexdigest()[:10]


class StopRequested:
    """SIGINT / SIGTERM set a flag; the loop checkpoints after the current chunk and stops."""

    def __init__(self):
        self.signum = None

    def __call__(self, signum, frame):
        self.signum = signum

    @contextlib.contextmanager
    def installed(self):
        previous = {s: signal.signal(s, self) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield self
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)


@contextlib.contextmanager
def count_compiles():
    """Counts this thread's XLA backend compiles inside the block: `with count_compiles() as n:
    ...; n[0]`."""
    counter = [0]
    thread = threading.get_ident()  # compiles of this thread only (evaluation compiles in its own)

    def listener(event, duration, **kwargs):
        if event == COMPILE_EVENT and threading.get_ident() == thread:
            counter[0] += 1

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        yield counter
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)


def enable_compilation_cache(path: str | None) -> None:
    """JAX's persistent compilation cache: a rerun of the same program skips the XLA compile."""
    if path:
        jax.config.update("jax_compilation_cache_dir", os.path.expanduser(path))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


# ----------------------------------------------------------------------------- metrics


def _returns_mean(x, axis=None):
    """Mean of training returns over a chunk, skipping NaN (PPO with `unroll_length` reports NaN
    until a lane's first episode has finished); NaN where every entry is."""
    with warnings.catch_warnings():  # all-NaN slices: "Mean of empty slice"
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(x, axis=axis)


@dataclasses.dataclass(frozen=True)
class RowContext:
    """What turns a chunk's metrics into a metrics row: the env steps of one update (all
    populations), and the family's exact oracle `J* [N]` with the task weights rho `[N]` (None
    without one: no regret columns)."""

    env_steps_per_update: int
    oracle_J: np.ndarray | None
    weights: np.ndarray
    main_updates: int | None = None   # updates of the first phase; None: no hybrid's phase after it
    hybrid_steps_per_update: int = 0  # the hybrid's env steps per update of the second phase

    def in_hybrid_phase(self, step: int) -> bool:
        """Whether the chunk ending at update `step` trained the hybrid's heads (chunks never span
        the two phases)."""
        return self.main_updates is not None and step > self.main_updates

    def env_steps(self, step: int) -> int:
        """Env steps of every population after `step` updates (both phases)."""
        if not self.in_hybrid_phase(step):
            return step * self.env_steps_per_update
        return self.main_updates * self.env_steps_per_update + (step - self.main_updates) * self.hybrid_steps_per_update


def row_context(exp: Experiment) -> RowContext:
    spec, family = exp.spec, exp.train_family
    kind, J = ev.oracle_values(spec, family, oracle_returns(spec, family) if ev.oracle_kind(spec) == "lqr" else None)
    budget = stated_budget(exp)
    weights = np.asarray(family.weights, np.float64)
    hybrid = hybrid_updates(exp.cfg)
    first_phase = budget["env_steps_total"] - budget.get("env_steps_hybrid", 0)
    return RowContext(env_steps_per_update=first_phase // main_updates(exp.cfg),
                      oracle_J=None if J is None else np.asarray(jax.device_get(J), np.float64),
                      weights=weights / weights.sum(), main_updates=main_updates(exp.cfg) if hybrid else None,
                      hybrid_steps_per_update=budget.get("env_steps_hybrid", 0) // hybrid if hybrid else 0)


def _population_row(name: str, m: dict, ctx: RowContext, per_task) -> dict:
    """`name/loss`, `name/grad_norm`, `name/nonfinite`, `name/param_norm`; where the
    trainer reports returns (pure BC has none),
    `name/mean_return` and, given `per_task [N]` returns, `name/task_i/return`; with an oracle,
    `name/regret` (rho-weighted over the tasks, like the report's) and `name/task_i/regret`."""
    row = {f"{name}/loss": float(np.mean(m["loss"])), f"{name}/grad_norm": float(np.mean(m["grad_norm"]))}
    if "param_norm" in m:  # trainers that log it (differentiable rollouts)
        row[f"{name}/param_norm"] = float(np.mean(m["param_norm"]))
    if "mean_return" not in m:
        return row
    row[f"{name}/mean_return"] = float(_returns_mean(m["mean_return"]))
    if per_task is None:
        return row
    row.update({f"{name}/task_{i}/return": float(r) for i, r in enumerate(per_task)})
    if ctx.oracle_J is not None:
        regret = ctx.oracle_J - per_task
        seen = np.isfinite(regret)
        row[f"{name}/regret"] = float(np.sum((ctx.weights * regret)[seen]) / np.sum(ctx.weights[seen])) if seen.any() \
            else float("nan")
        row.update({f"{name}/task_{i}/regret": float(r) for i, r in enumerate(regret)})
    return row


def chunk_metrics(step: int, metrics, ctx: RowContext, wall_s: float, chunk_s: float, chunk_updates: int) -> dict:
    """One metrics row of flat keys from a chunk's stacked metrics (means over the chunk):
    `step` (updates done), `env_steps` (all populations'), `wall_s` (training seconds since the
    run started, over resumes), `updates_per_s` (this chunk's), then per population
    (`_population_row`): the generalist's per-task returns from its batch, each specialist's
    its own, the DR generalist's mean only (it plays drawn tasks). A chunk of the hybrid's phase
    (after `ctx.main_updates`) has the hybrid's heads' rows only, like the specialists'."""
    row = {"step": step, "env_steps": ctx.env_steps(step), "wall_s": wall_s,
           "updates_per_s": chunk_updates / max(chunk_s, 1e-9)}
    if ctx.in_hybrid_phase(step):
        return {**row, **_per_task_rows("hybrid", metrics["hybrid"], ctx)}
    gen, spec = metrics["generalist"], metrics["specialists"]
    gen_tasks = _returns_mean(gen["task_return"], axis=0) if "task_return" in gen else None
    row.update(_population_row("generalist", gen, ctx, gen_tasks))
    row["generalist/nonfinite"] = int(np.sum(gen["nonfinite"]))
    row.update(_per_task_rows("specialists", spec, ctx))
    dr = metrics.get("dr_generalist")
    if dr is not None:
        row.update(_population_row("dr_generalist", dr, ctx, None))
        row["dr_generalist/nonfinite"] = int(np.sum(dr["nonfinite"]))
    return row


def _per_task_rows(name: str, m: dict, ctx: RowContext) -> dict:
    """The rows of a population of per-task members (the specialists, the hybrid's heads), each
    playing its own task: their returns per task, and their non-finite steps."""
    per_task = _returns_mean(m["mean_return"], axis=0) if "mean_return" in m else None
    row = _population_row(name, m, ctx, per_task)
    nonfinite = np.sum(m["nonfinite"], axis=0)
    row[f"{name}/nonfinite"] = int(np.sum(nonfinite))
    row.update({f"{name}/task_{i}/nonfinite": int(x) for i, x in enumerate(nonfinite)})
    return row


def point_metrics(metrics, i: int, n_tasks: int) -> dict:
    """Point i's chunk metrics (its first `n_tasks` specialists) from a group's `[P, ...]` ones."""
    spec = lambda x: x[i, ..., :n_tasks]
    spec_metrics = {k: v for k, v in metrics["specialists"].items() if k != "task_return"}  # each plays one task
    gen = jax.tree.map(lambda x: x[i], metrics["generalist"])
    if "task_return" in gen:  # [k, N_max] of a padded family
        gen = {**gen, "task_return": gen["task_return"][..., :n_tasks]}
    return {"generalist": gen,
            "specialists": jax.tree.map(spec, spec_metrics),
            "finite": {"generalist": metrics["finite"]["generalist"][i],
                       "specialists": spec(metrics["finite"]["specialists"])}}


def check_finite_chunk(per_point: list, names: list, step: int, ckpt) -> None:
    """Stop at the first chunk whose train state holds NaN or inf (`member_finite`'s flags),
    naming the population members (and, in a group, the points), before anything of it is
    logged or checkpointed."""
    bad = []
    for m, name in zip(per_point, names):
        flags = m["finite"]
        where = ([] if flags["generalist"] else ["generalist"]) + [
            f"specialist {i}" for i in np.flatnonzero(~np.asarray(flags["specialists"], bool))] + (
            [] if flags.get("dr_generalist", True) else ["dr_generalist"]) + [
            f"hybrid head {i}" for i in np.flatnonzero(~np.asarray(flags.get("hybrid", True), bool).reshape(-1))]
        bad += [w if name is None else f"{name}: {w}" for w in where]
    if bad:
        last = ckpt.latest_step()
        kept = "no checkpoint was written" if last is None else f"the last checkpoint is update {last}"
        raise NonFiniteState(f"non-finite values at update {step} in: {', '.join(bad)}; not checkpointed ({kept})")


# ----------------------------------------------------------------------------- the program


@dataclasses.dataclass(frozen=True)
class Program:
    """A group's training program. `fresh()`: the initial state; `target()`: the abstract state
    a checkpoint restores into; `compile(state)`: the chunk, `chunk(state, *inputs)
    -> (state, metrics)`; `inputs`: the chunk's other arguments; `status`: the program cache's."""

    fresh: Callable
    target: Callable
    compile: Callable
    inputs: tuple
    checkpoint_config: dict
    status: Callable = lambda chunk: "off"


def single_program(exp: Experiment, point: Point) -> Program:
    """One point: the population trainer's chunk on the run's device layout, through the
    program cache (a rerun of the same config skips tracing)."""
    cfg, layout = exp.cfg, exp.layout
    family = layout.put(exp.train_family)  # replicated on every device of the mesh
    programs = program_cache(exp)
    chunk_fn = make_chunk(exp.trainer, cfg.run.chunk_updates, finite=member_finite)
    abstract = functools.cache(exp.abstract_state)  # traced once, for the init, the chunk and a restore

    def fresh():
        key = layout.put(jax.random.PRNGKey(cfg.seed))
        if programs is None:
            return layout.jit_init(exp.trainer.init, abstract())(key, family)
        return programs.compile("init", exp.trainer.init, (key, family))(key, family)  # a rerun skips tracing

    def compile_chunk(state):
        if programs is None:
            return layout.jit_chunk(chunk_fn, abstract()).lower(state, family).compile()
        return programs.compile(f"chunk/{cfg.run.chunk_updates}", chunk_fn, (state, family), donate_argnums=(0,))

    return Program(fresh, lambda: layout.abstract(abstract()), compile_chunk, (family,), point.config,
                   status=lambda chunk: "off" if programs is None else chunk.status)


def group_program(group: Group, exps: list) -> Program:
    """Several points: one program vmapped over them, their seeds, padded families, flat
    demonstrations (flat BC) and optimizer values as stacked arguments."""
    rep = exps[0]
    cfg = rep.cfg
    flat = group.kind == "flat_bc"
    pad = lambda fam: sv.pad_family(fam.replace(data=None) if flat else fam, group.n_max)
    families = sv.stack([pad(e.train_family) for e in exps])
    data = sv.stack([bc.flatten_demos(e.train_family.data, group.n_records) for e in exps]) if flat else None
    values = sv.stack([sv.SweepValues.of(e.cfg.trainer) for e in exps])
    keys = np.stack([np.asarray(jax.random.PRNGKey(e.cfg.seed)) for e in exps])
    if flat:
        init, update = make_flat_bc(cfg.trainer, rep.spec.env, cfg.policy.bind(rep.spec), group.n_max)
    else:
        def population(trainer_cfg):
            return make_population(*build_trainers(dataclasses.replace(cfg, trainer=trainer_cfg), rep.spec))

        init, update = rep.trainer.init, sv.make_population_update(population, cfg.trainer)
    chunk_fn = sv.make_sweep_chunk(update, cfg.run.chunk_updates, finite=member_finite)
    inputs = (families, data, values)
    return Program(fresh=lambda: jax.jit(jax.vmap(init))(keys, families),
                   target=lambda: jax.eval_shape(jax.vmap(init), keys, families),
                   compile=lambda state: jax.jit(chunk_fn, donate_argnums=0).lower(state, *inputs).compile(),
                   inputs=inputs,
                   checkpoint_config={"points": [p.name for p in group.points], "signature": group.signature,
                                      "n_max": group.n_max, "n_records": group.n_records})


# ----------------------------------------------------------------------------- the loop


@contextlib.contextmanager
def writing(points):
    """Every point's run directory made and locked (`rundir.RunLock`: one writer at a time); the
    directories this call made are removed again if the block fails (not when a run diverges:
    its config and metrics say how)."""
    with contextlib.ExitStack() as stack:
        for p in points:
            stack.enter_context(created_dirs(p.run_dir, keep_on=(NonFiniteState,)))
            stack.enter_context(RunLock(p.run_dir))
        yield


def train_points(group: Group, exps: list, *, stop: StopRequested, log=print, plotter=None,
                 splits=("train",), state_dir: str | None = None, label: str | None = None,
                 t_start: float | None = None, provenance: dict | None = None) -> list[dict]:
    """Train (or resume) a group's points and write their run directories; returns each
    point's report (`"status": "interrupted"` if a signal stopped the group early, during
    training or the final evaluation: the last update is checkpointed either way).

    One point checkpoints in its run directory; a group of several checkpoints its stacked
    state in `state_dir` and each point's own state in its run directory when it finishes.
    `splits`: the splits evaluated (`report.json`; `report_heldout.json`). `label`: log a line
    per chunk under this name (sweeps). `provenance`: the reports' (`provenance.provenance`;
    default: this process's, without overrides)."""
    t_start = time.perf_counter() if t_start is None else t_start
    prov = provenance_of() if provenance is None else provenance
    points, single = group.points, len(group.points) == 1
    primary = sharding.is_primary()
    rep = exps[0]
    cfg, k = rep.cfg, rep.cfg.run.chunk_updates
    resuming = [check_resumable(p.run_dir, p.config) for p in points]
    where = points[0].run_dir if single else state_dir
    ckpt = Checkpointer(where, keep=cfg.run.keep_checkpoints if single else 1)
    if single and not resuming[0] and ckpt.all_steps():
        raise ConfigError("run_dir", f"{where} holds checkpoints but no config.json (a damaged run): put its "
                          "config.json back or choose another run_dir")
    for p, e in zip(points, exps):
        if e.demos_meta is not None and primary:
            bc.save_demos(os.path.join(p.run_dir, "demos.npz"), e.train_family.data, e.demos_meta,
                          e.train_family.embodiment())
    t0 = time.perf_counter()
    program = single_program(rep, points[0]) if single else group_program(group, exps)
    if ckpt.latest_step() is not None and (resuming[0] or not single):
        # Restored straight into this run's shardings, whatever the device count that wrote it.
        # A damaged newer checkpoint is reported, moved aside and skipped (the resumed run saves
        # those updates again).
        state, step = ckpt.restore(program.target(), program.checkpoint_config, quarantine=True)
        if step % k:
            raise ConfigError("run.chunk_updates", f"{k} does not divide the checkpointed update {step}; resume "
                              "with the chunk size the run was started with")
        log(f"resuming {where if single else 'group ' + group.gid} from update {step}")
    else:
        state, step = program.fresh(), 0
    wall_s = [0.0] * len(points)  # training seconds before this session (the last kept row's)
    if primary:
        for j, p in enumerate(points):
            os.makedirs(p.run_dir, exist_ok=True)
            rows = read_metrics(p.run_dir, up_to_step=step)
            write_text(os.path.join(p.run_dir, "config.json"), json.dumps(p.config, indent=1))
            write_metrics(p.run_dir, rows)
            wall_s[j] = float(rows[-1].get("wall_s", 0.0)) if rows else 0.0
    with run_loggers(points, exps, step, primary) as loggers:  # before the compile: a refusal costs none
        chunk = program.compile(state)  # the group's one training compile
        compile_s = time.perf_counter() - t0
        # Shapes only (one device, like the evaluation), taken before the loop donates the buffers.
        shapes = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, weak_type=x.weak_type), state)
        with ThreadPoolExecutor(1) as pool:  # the evaluation compiles while training runs
            evals = {s: pool.submit(evaluation_program, rep if single else exps, shapes, s) for s in splits}
            try:
                state, step, done, train_s, n_compiles = _loop(group, exps, state, step, chunk, program, ckpt, stop,
                                                               log, label, loggers, wall_s)
            finally:
                ckpt.close()
            steps = sum(row_context(e).env_steps(step) - row_context(e).env_steps(done) for e in exps)
            timing = {"train_s": train_s, "compile_s": compile_s, "env_steps_per_s": steps / max(train_s, 1e-9),
                      "n_train_compiles": 1 + n_compiles, "program_cache": program.status(chunk),
                      "points_in_program": len(points)}
            interrupted = lambda: [{"status": "interrupted", "signal": stop.signum, "step": step,
                                    "timing": timing}] * len(points)
            if stop.signum is not None and step < total_updates(cfg):
                log(f"\nsignal {stop.signum}: checkpointed update {step} in {where}; run the same command to resume")
                return interrupted()
            t_eval = time.perf_counter()
            reports = {s: evaluate_points(rep if single else exps, state, s, evals[s].result()) for s in splits}
            timing["eval_s"] = time.perf_counter() - t_eval  # with any wait for its compile
        if stop.signum is not None:
            log(f"\nsignal {stop.signum} during the final evaluation: update {step} is checkpointed in {where}; "
                "run the same command to evaluate it")
            return interrupted()
    timing["total_s"] = time.perf_counter() - t_start
    out = []
    for i, (p, e) in enumerate(zip(points, exps)):
        out.append(_write_point(p, e, state if single else sv.unstack_state(state, i, e.train_family.n_tasks),
                                step, {s: r[i] for s, r in reports.items()}, timing, single, plotter, log,
                                None if single else {"group": group.gid, "path": group.kind}, prov))
    return out


def _loop(group: Group, exps: list, state, step: int, chunk, program: Program, ckpt, stop, log, label, loggers,
          wall_s: list):
    """The chunks from `step` on, each point's metrics row to its `loggers` (`wall_s`: its
    training seconds before this session): -> (state, step, first update of this session,
    train seconds, compiles inside the loop)."""
    points, single = group.points, len(group.points) == 1
    cfg, k = exps[0].cfg, exps[0].cfg.run.chunk_updates
    primary = sharding.is_primary()
    n_chunks, done = total_updates(cfg) // k, step // k
    names = [None] if single else [p.name for p in points]
    contexts = [row_context(e) for e in exps]
    t0 = t_chunk = time.perf_counter()
    bar = tqdm(total=n_chunks, initial=done, disable=not (cfg.run.progress and primary), unit="chunk",
               desc=cfg.name if single else label, leave=False)
    with count_compiles() as n_compiles:
        for c in range(done, n_chunks):
            state, metrics = chunk(state, *program.inputs)
            step = (c + 1) * k
            m = jax.device_get(metrics)
            per_point = [m] if single else [point_metrics(m, i, e.train_family.n_tasks) for i, e in enumerate(exps)]
            check_finite_chunk(per_point, names, step, ckpt)
            now = time.perf_counter()
            rows = [chunk_metrics(step, pm, ctx, w + now - t0, now - t_chunk, k)
                    for pm, ctx, w in zip(per_point, contexts, wall_s)]
            t_chunk = now
            if primary:
                for logger, row in zip(loggers, rows):
                    logger.log(row)
            bar.update(1)
            bar.set_postfix(progress_postfix(rows[0]))
            if label is not None:
                log(f"  {label}: update {step}/{total_updates(cfg)}")
            last = c + 1 == n_chunks
            if stop.signum is not None or last or (c + 1) % cfg.run.checkpoint_every_chunks == 0:
                ckpt.save(step, state, program.checkpoint_config)
            if stop.signum is not None and not last:
                break
        jax.block_until_ready(state)
    bar.close()
    return state, step, done * k, time.perf_counter() - t0, n_compiles[0]


def progress_postfix(row: dict) -> dict:
    """The progress bar's numbers of a metrics row: each population's mean training return (its
    loss where it reports none), e.g. `{"gen": "-1.2345", "spec": "-1.1000"}`."""
    out = {}
    for name, short in (("generalist", "gen"), ("specialists", "spec"), ("hybrid", "hybrid")):
        for key in ("mean_return", "loss"):
            if f"{name}/{key}" in row:
                out[short] = f"{row[f'{name}/{key}']:.4f}"
                break
    return out


def _write_point(point: Point, exp: Experiment, state, step: int, reports: dict, timing: dict, single: bool,
                 plotter, log, sweep: dict | None, prov: dict) -> dict:
    """A finished point's run directory: its own checkpoint (a group's point), reports, plots."""
    if not sharding.is_primary():
        return {**reports["train"], "status": "finished", "step": step, "timing": timing}
    if not single:
        ckpt = Checkpointer(point.run_dir, keep=exp.cfg.run.keep_checkpoints)
        ckpt.save(step, state, point.config)
        ckpt.close()
    budget = stated_budget(exp)
    report = {**reports["train"], "status": "finished", "step": step, "budget": budget,
              "trainer": exp.cfg.trainer_name, "timing": {**timing, "env_steps": budget["env_steps_total"]}}
    report = stamped(report, prov)
    if sweep is not None:
        report["sweep"] = sweep
    if "heldout" in reports:
        held = stamped({**reports["heldout"], "status": "evaluated", "step": step, "trainer": exp.cfg.trainer_name},
                       prov)
        write_report(point.run_dir, "report_heldout.json", held)
    if exp.cfg.run.plots and plotter is not None:
        try:
            plotter.submit(point.run_dir, report, read_metrics(point.run_dir))
        except RuntimeError as e:  # a broken plot must not cost the report
            log(f"warning: {e}")
    write_report(point.run_dir, "report.json", report)  # last: its presence marks the point finished
    return report
