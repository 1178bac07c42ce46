"""`gensp-train` and `gensp-eval`: a run is a group of one point (`loop.train_points`), built by
the one factory (`build`) and evaluated by the one evaluation program (`evaluation`)."""

from __future__ import annotations

import contextlib
import os
import time

from gensp_jax import sharding
from gensp_jax.errors import ConfigError
from gensp_jax.experiment import memory
from gensp_jax.experiment.build import build, load_experiment, restore_state
from gensp_jax.experiment.config import ExperimentConfig
from gensp_jax.experiment.evaluation import evaluate_populations, split_family, write_report
from gensp_jax.experiment.loggers import check_loggers
from gensp_jax.experiment.loop import Group, Point, StopRequested, enable_compilation_cache, train_points, writing
from gensp_jax.experiment.plots import PlotWorker
from gensp_jax.experiment.provenance import provenance, stamped
from gensp_jax.experiment.rundir import RunLock, can_write, check_writable
from gensp_jax.oracles import is_linear


def train(cfg: ExperimentConfig, config: dict, log=print, overrides: list[str] | None = None) -> dict:
    """Train (or resume) the run in `cfg.run_dir`; returns the report (also written to disk).

    `overrides`: the command line's config overrides (Hydra's), recorded in the report's
    provenance.

    `config` is the resolved config as plain data: saved beside and inside the checkpoints.
    The report carries `"status": "interrupted"` if a signal stopped the run early (during
    training or during the final evaluation; the last update is checkpointed either way).
    One process writes a run directory at a time (`rundir.RunLock`); a run directory this call
    made is removed again if the run fails before it finishes (not when it diverges: its
    metrics say how).
    """
    t_start = time.perf_counter()
    check_writable(cfg.run_dir, "run_dir")  # before anything is built or compiled
    check_loggers(cfg)
    enable_compilation_cache(cfg.run.compilation_cache)
    sharding.initialize_distributed(cfg.mesh)  # several hosts: before anything touches the devices
    exp = build(cfg)  # config errors the schema cannot see surface here, before any file is written
    group = Group([Point(cfg.name, config, cfg)])
    prov = provenance(overrides)
    if not sharding.is_primary():  # only the primary process writes (and holds the lock)
        os.makedirs(cfg.run_dir, exist_ok=True)
        return _train(group, exp, log, PlotWorker(), t_start, prov)
    with writing(group.points), contextlib.closing(PlotWorker().start() if cfg.run.plots else PlotWorker()) as plots:
        return _train(group, exp, log, plots, t_start, prov)


def _train(group: Group, exp, log, plotter, t_start: float, prov: dict) -> dict:
    # SIGINT / SIGTERM from here on (the compile included) stop after the next chunk, checkpointed.
    with StopRequested().installed() as stop:
        return train_points(group, [exp], stop=stop, log=log, plotter=plotter, t_start=t_start, provenance=prov)[0]


def evaluate_run(run_dir: str, split: str = "train", episodes: int | None = None) -> dict:
    """`gensp-eval`: restore the newest checkpoint that restores and write `report_<split>.json`.
    Everything that can refuse (the run's config, the write permission, the evaluation's size)
    is checked before the run's lock is taken and anything is restored or compiled."""
    why = can_write(run_dir) if os.path.isdir(run_dir) else None
    if why is not None:
        raise ConfigError("run_dir", f"cannot write report_{split}.json in {run_dir}: {why}")
    exp, config = load_experiment(run_dir)
    episodes = exp.cfg.eval.episodes if episodes is None else episodes
    memory.check_evaluation("--episodes", exp.spec, split_family(exp, split), episodes, is_linear(exp.spec),
                            exp.cfg.policy, dr_generalist=exp.cfg.populations.dr_generalist,
                            hybrid=exp.cfg.populations.hybrid)
    with RunLock(run_dir):
        state, step = restore_state(exp, config)
        report = evaluate_populations(exp, state, split, episodes)
        report.update(status="evaluated", step=step, trainer=exp.cfg.trainer_name)
        report = stamped(report, provenance())
        write_report(run_dir, f"report_{split}.json", report)
    return report
