"""Where a run's metrics rows go: `RUN_DIR/metrics.jsonl` always (the record plots and resume
read), TensorBoard and Weights & Biases when the `logger` group selects them.

Every logger takes the same flat rows (`loop.chunk_metrics`: `step`, `env_steps`, `wall_s`,
`updates_per_s`, `generalist/task_3/return`, ...) with the update count `step` as its step.
On resume from update S, the jsonl file is cut back to the rows up to S (`loop`), TensorBoard
purges the events after S from earlier event files (`purge_step`), and W&B continues the same
run (its id is kept in `RUN_DIR/wandb_run_id`); W&B cannot drop what it already holds, so the
rows the killed session logged after S stay there and the resumed session's rows for those
updates are ignored by W&B (its steps only increase). A resume is exact, so they are the same
numbers (but for `wall_s`).
"""

from __future__ import annotations

import contextlib
import importlib.util
import math
import os
import secrets

from gensp_jax.errors import ConfigError
from gensp_jax.experiment.config import ExperimentConfig, LoggerConfig
from gensp_jax.experiment.rundir import append_metrics, check_writable, write_text

WANDB_ID_FILE = "wandb_run_id"


def scalars(row: dict) -> dict:
    """The row's finite numbers other than its step (NaN: PPO before a lane's first finished
    episode; TensorBoard and W&B draw gaps for what is missing)."""
    return {k: float(v) for k, v in row.items()
            if k != "step" and isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)}


class JsonlLogger:
    """One JSON line a row, appended to `RUN_DIR/metrics.jsonl`."""

    def __init__(self, run_dir: str):
        self.run_dir = run_dir

    def log(self, row: dict) -> None:
        append_metrics(self.run_dir, row)

    def close(self, failed: bool = False) -> None:
        pass


class TensorBoardLogger:
    """tensorboardX event files in `dir` (default `RUN_DIR/tensorboard`), one scalar per key."""

    def __init__(self, logdir: str, resumed_step: int):
        from tensorboardX import SummaryWriter  # brax's dependency too; ~0.3 s to import

        # Events at updates > resumed_step from an earlier session are dropped by TensorBoard (a
        # run restarted from update 0 included). The suffix keeps two sessions' files apart
        # (their names hold the second they were opened).
        self.writer = SummaryWriter(logdir, purge_step=resumed_step + 1, filename_suffix=f".{resumed_step:012d}")

    def log(self, row: dict) -> None:
        for key, value in scalars(row).items():
            self.writer.add_scalar(key, value, global_step=row["step"])
        self.writer.flush()

    def close(self, failed: bool = False) -> None:
        self.writer.close()


class WandbLogger:
    """A Weights & Biases run per run directory (the same run again on resume), the composed
    config as its config, `env_steps` declared the x-axis of every metric."""

    def __init__(self, run_dir: str, name: str, cfg, config: dict):
        import wandb

        id_path = os.path.join(run_dir, WANDB_ID_FILE)
        run_id = secrets.token_hex(6)
        if os.path.exists(id_path):
            with open(id_path) as f:
                run_id = f.read().strip() or run_id
        write_text(id_path, run_id + "\n")
        try:
            self.run = wandb.init(project=cfg.project, entity=cfg.entity, group=cfg.group,
                                  tags=[str(t) for t in cfg.tags], mode=cfg.mode, dir=cfg.dir or run_dir, id=run_id,
                                  name=name, resume="allow", config=config, reinit="create_new")
        except Exception as e:  # noqa: BLE001 - W&B's own errors (no API key, no network): one line
            first = (str(e).strip().splitlines() or [type(e).__name__])[0]
            raise ConfigError("logger.wandb", f"W&B did not start: {first} (logger.wandb.mode=offline logs "
                              "without an account)") from None
        self.run.define_metric("env_steps")
        self.run.define_metric("*", step_metric="env_steps")

    def log(self, row: dict) -> None:
        self.run.log(scalars(row), step=row["step"])

    def close(self, failed: bool = False) -> None:
        self.run.finish(exit_code=1 if failed else 0)


class Loggers:
    """The loggers of one run directory, fed the same rows; `close` closes them all."""

    def __init__(self, loggers: list):
        self.loggers = loggers

    def log(self, row: dict) -> None:
        for logger in self.loggers:
            logger.log(row)

    def close(self, failed: bool = False) -> None:
        for logger in self.loggers:
            logger.close(failed)


def logger_dirs(cfg: ExperimentConfig) -> list[tuple[str, str]]:
    """(field, directory) of what the selected loggers write outside `metrics.jsonl`."""
    log_cfg, out = cfg.logger, []
    if log_cfg.tensorboard is not None and log_cfg.tensorboard.dir is not None:
        out.append(("logger.tensorboard.dir", os.path.expanduser(log_cfg.tensorboard.dir)))
    if log_cfg.wandb is not None and log_cfg.wandb.dir is not None:
        out.append(("logger.wandb.dir", os.path.expanduser(log_cfg.wandb.dir)))
    return out


def check_loggers(cfg: ExperimentConfig) -> None:
    """What can refuse a logger before anything is built: its package, its directories."""
    if cfg.logger.wandb is not None and importlib.util.find_spec("wandb") is None:
        raise ConfigError("logger.wandb", 'needs Weights & Biases: pip install -e ".[wandb]"')
    for field, path in logger_dirs(cfg):
        check_writable(path, field)


@contextlib.contextmanager
def run_loggers(points, exps, resumed_step: int, primary: bool = True):
    """Each point's `Loggers` (None off the primary process), closed when the block ends (as
    failed when it raised: W&B marks the run so)."""
    single = len(points) == 1
    opened = []
    try:
        for p, e in zip(points, exps):
            opened.append(open_loggers(e.cfg, p.config, resumed_step, None if single else p.name) if primary else None)
        yield opened
    except BaseException:
        for logger in opened:
            if logger is not None:
                logger.close(failed=True)
        raise
    for logger in opened:
        if logger is not None:
            logger.close()


def open_loggers(cfg: ExperimentConfig, config: dict, resumed_step: int, point: str | None = None) -> Loggers:
    """The loggers `cfg.logger` selects for `cfg.run_dir`, after a resume from `resumed_step`
    (0: a fresh run). `config`: the composed config (W&B records it). `point`: a sweep point's
    name (its W&B run's name, and its subdirectory of a `logger.tensorboard.dir` given)."""
    log_cfg: LoggerConfig = cfg.logger
    run_dir = cfg.run_dir
    out = [JsonlLogger(run_dir)]
    if log_cfg.tensorboard is not None:
        given = log_cfg.tensorboard.dir
        logdir = os.path.join(run_dir, "tensorboard") if given is None else os.path.join(given, point or "")
        out.append(TensorBoardLogger(os.path.expanduser(logdir), resumed_step))
    if log_cfg.wandb is not None:
        name = cfg.name if point is None else f"{cfg.name}/{point}"
        out.append(WandbLogger(run_dir, name, log_cfg.wandb, config))
    return Loggers(out)
