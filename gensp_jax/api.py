"""The notebook API: one call trains a run, one loads a finished one, both give a `Result`.

    import gensp_jax
    result = gensp_jax.train(["experiment=seed_lab", "trainer.updates=100"])
    result.report["populations"]["generalist"]["regret"]
    u = result.generalist.act(obs, 3)            # task 3's action for obs [obs_dim] or [B, obs_dim]
    steps, regret = result.curve("generalist/regret")
    result = gensp_jax.load("runs/seed_lab/20261222-101500")

`train` goes through the same path as `gensp-train` (the same config composition and checks,
the same run directory, checkpoints, metrics and report), then restores the run's last
checkpoint into memory: a `Result` is what `load` gives for that run directory.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any, Mapping, Sequence

import numpy as np

from gensp_jax.deploy.task_policy import TaskPolicy
from gensp_jax.population import hybrid_trained
from gensp_jax.errors import ConfigError
from gensp_jax.experiment import render, run
from gensp_jax.experiment.build import Experiment, restore_run
from gensp_jax.experiment import composition
from gensp_jax.experiment.config import pin_files, validate
from gensp_jax.experiment.evaluation import evaluate_populations
from gensp_jax.experiment.rundir import read_metrics
from gensp_jax.population import POPULATIONS, PopulationState


@dataclasses.dataclass(frozen=True)
class Result:
    """A run in memory: its directory, composed `config`, `report` (None before one was
    written), the `metrics` rows (flat keys, one a chunk), the restored `state` at update
    `step`, the built `experiment`, and each population as a `TaskPolicy`:
    `generalist.act(obs, task)`, `specialists.act(obs, task)` (task i's specialist), and the
    `dr_generalist` and the `hybrid` (task i's head on the frozen generalist encoder) where the
    run trained them (else None)."""

    run_dir: str
    config: dict
    report: dict | None
    metrics: list
    step: int
    state: PopulationState
    experiment: Experiment
    generalist: TaskPolicy
    specialists: TaskPolicy
    dr_generalist: TaskPolicy | None
    hybrid: TaskPolicy | None = None

    @property
    def params(self) -> dict:
        """Each trained population's network parameters (the specialists' leaves `[N, ...]`)."""
        return {name: getattr(self.state, name).params for name in POPULATIONS
                if getattr(self.state, name) is not None}

    def curve(self, key: str, x: str = "env_steps") -> tuple[np.ndarray, np.ndarray]:
        """(x, y) arrays of one metrics column over the chunks, e.g. `curve("generalist/regret")`
        or `curve("specialists/task_2/return", x="step")`; NaN where a row lacks it."""
        if not any(key in r for r in self.metrics):
            names = sorted({k for r in self.metrics for k in r})
            raise KeyError(f"{key!r} is not a metrics column of this run; it has: {', '.join(names)}")
        xs = np.array([r.get(x, np.nan) for r in self.metrics], np.float64)
        return xs, np.array([r.get(key, np.nan) for r in self.metrics], np.float64)

    def evaluate(self, split: str = "train", episodes: int | None = None) -> dict:
        """A fresh evaluation of the restored populations (the report's numbers for the same
        split and episodes), in memory; nothing is written."""
        return evaluate_populations(self.experiment, self.state, split, episodes)

    def render(self, **kwargs) -> str:
        """`gensp-render` of this run (`experiment.render.render_run`'s keywords); the path written."""
        return render.render_run(self.run_dir, **kwargs)


def overrides_of(config_or_overrides) -> list[str]:
    """Hydra override strings from `["key=value", ...]`, one string, or a mapping of dotted keys
    to values (`{"trainer.updates": 100, "experiment": "seed_lab"}`)."""
    if config_or_overrides is None:
        return []
    if isinstance(config_or_overrides, str):
        return [config_or_overrides]
    if isinstance(config_or_overrides, Mapping):
        return [f"{k}={composition.hydra_value(v)}" for k, v in config_or_overrides.items()]
    if isinstance(config_or_overrides, Sequence) and all(isinstance(o, str) for o in config_or_overrides):
        return list(config_or_overrides)
    raise ConfigError("config_or_overrides", "must be override strings ['key=value', ...], a mapping of dotted "
                      f"keys to values, or a composed config; got {type(config_or_overrides).__name__}")


def is_composed(config) -> bool:
    """A whole composed config (the groups present), not overrides."""
    return isinstance(config, Mapping) and all(isinstance(config.get(g), Mapping) for g in ("family", "trainer"))


def train(config_or_overrides: Any = None, *, run_dir: str | None = None, log=print) -> Result:
    """Train (or resume) a run, as `gensp-train` would, and return it in memory.

    config_or_overrides: Hydra overrides (`["experiment=seed_lab", "seed=3"]`, a mapping of
    dotted keys to values) composed onto the package's configs, or a whole composed config
    (`compose(...)`'s, edited; its `run_dir` was fixed when it was composed: give `run_dir` for
    a second run of an edited copy). run_dir: where the run lives (default: the config's
    `run_dir`, `runs/<name>/<time>`); an existing run of the same config is resumed. Bad
    input raises `ConfigError` before anything is built or written."""
    if is_composed(config_or_overrides):
        config, overrides = dict(config_or_overrides), None
    else:
        overrides = overrides_of(config_or_overrides)
        config = compose(overrides)
    if run_dir is not None:
        config["run_dir"] = run_dir
    config = pin_files(config)
    cfg = validate(config, allow_targets=True)  # the caller's own config
    report = run.train(cfg, config, log=log, overrides=overrides)
    result = load(cfg.run_dir)
    return dataclasses.replace(result, report=report) if result.report is None else result


def compose(overrides: Sequence[str] = ()) -> dict:
    """The composed config of `overrides` as plain data (interpolations resolved, files pinned),
    what `train` runs; edit it and pass it to `train`."""
    overrides = composition.with_python_family(list(overrides))
    composition.check_group_overrides(overrides, sweeps=False)
    return composition.resolved(composition.compose(overrides))[0]


def load(run_dir: str) -> Result:
    """A run directory's newest checkpoint that restores, in memory, with its report and
    metrics. The directory is data: its config is validated and chooses no code to import."""
    exp, state, step, config = restore_run(run_dir)
    path = os.path.join(run_dir, "report.json")
    report = None
    if os.path.exists(path):
        with open(path) as f:
            report = json.load(f)
    policy = lambda kind: TaskPolicy.from_experiment(exp, state, kind)
    return Result(run_dir=run_dir, config=config, report=report, metrics=read_metrics(run_dir), step=step,
                  state=state, experiment=exp, generalist=policy("generalist"), specialists=policy("specialists"),
                  dr_generalist=None if state.dr_generalist is None else policy("dr_generalist"),
                  hybrid=policy("hybrid") if hybrid_trained(state) else None)
