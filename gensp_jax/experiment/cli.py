"""Entry points: `gensp-train` (Hydra) and `gensp-eval`, and the error handling every console
script shares (`guarded`).

`gensp-train` takes Hydra's own flags (`--help`, `--hydra-help`, `--cfg job|hydra|all`,
`--resolve`, `--package`, `--info`, `-m`, `--version`, `--shell-completion`) and overrides. A
single run composes with Hydra's compose API (fast; nothing is made before the config is
valid); `--help`, `--cfg`, `--info` and `-m` go through `hydra.main` once our checks passed,
so bad input stays one line whatever the flag. Every run directory keeps Hydra's record of
the invocation that last wrote it, `RUN_DIR/.hydra/` (config.yaml: the composed config,
unresolved; hydra.yaml; overrides.yaml): Hydra writes it for each job of a multirun, this
module for a single run (once the run has run: bad input touches nothing).

Exit statuses, the same for every console script:
- 0: done;
- 2: the invocation cannot go ahead as given: bad input (one line on stderr naming the field
  and what is allowed, before anything is built or compiled, nothing in the run directory
  touched), a path that cannot be written, a run directory another live process holds, a run
  directory whose checkpoints are all damaged, or an OS or memory error on the way (one line);
- 3: training diverged, or an evaluation came out non-finite (nothing non-finite is written);
- 128 + N: stopped by signal N (SIGINT 130, SIGTERM 143); `gensp-train` checkpoints first.
Under `-m` every job of a batch runs (Hydra's basic sweeper) and each one that fails says so in
one line naming the job (Hydra adds a line with the first failed job's overrides); the exit
status is the first failure's.
"""

from __future__ import annotations

import argparse
import copy
import functools
import os
import signal
import sys

import jax

from gensp_jax import sharding
from gensp_jax.configs import CONFIG_DIR, config_groups, search_dirs  # noqa: F401 (re-exported)
from gensp_jax.errors import ConfigError, NonFiniteState
from gensp_jax.experiment.composition import (  # noqa: F401 (compose, with_python_family: re-exported)
    _compose, _hydra_initialized, _job_config, _parsed, _set_runtime, check_group_overrides, compose, hydra_message,
    parse_overrides, resolved, with_python_family)
from gensp_jax.experiment.config import SPLITS
from gensp_jax.experiment.provenance import package_version
from gensp_jax.experiment.report import format_table
from gensp_jax.experiment.rundir import check_resumable, check_writable, write_files
from gensp_jax.experiment.run import evaluate_run, train

EXIT_BAD_INPUT = 2
EXIT_DIVERGED = 3
PROG = "gensp-train"
BASIC_SWEEPER = "hydra._internal.core_plugins.basic_sweeper.BasicSweeper"
# Hydra's flags that name another config source: ours are the package's, a user's own join
# with hydra.searchpath (one mechanism, which `check_group_overrides` also reads).
UNSUPPORTED_FLAGS = {"config_path": "--config-path", "config_name": "--config-name", "config_dir": "--config-dir",
                     "experimental_rerun": "--experimental-rerun"}


def error_line(message: str) -> str:
    """`error: message` with the line breaks in it (e.g. of a path) escaped: one line."""
    return "error: " + message.replace("\r", "\\r").replace("\n", "\\n")


def fail(message: str, status: int = EXIT_BAD_INPUT) -> None:
    """`error: message` as one line on stderr, exit."""
    print(error_line(message), file=sys.stderr)
    sys.exit(status)


class ArgumentParser(argparse.ArgumentParser):
    """argparse whose usage errors are one line and exit 2, like every other bad input
    (`-h` still prints the whole help)."""

    def error(self, message: str) -> None:
        fail(f"{self.prog}: {message} (see {self.prog} -h)")


def one_line(e: BaseException) -> str | None:
    """The one line an error of the environment deserves, or None for an error of ours (a bug:
    its traceback is worth more than a line)."""
    if isinstance(e, ConfigError):
        return str(e)
    if isinstance(e, OSError):
        where = f"{e.filename}: " if e.filename else ""
        return f"{where}{e.strerror or e}"
    text = str(e)
    if "No space left on device" in text:
        return "disk full: " + text.splitlines()[0][:300]
    if "RESOURCE_EXHAUSTED" in text or isinstance(e, MemoryError):
        first = text.splitlines()[0] if text else type(e).__name__
        return f"out of memory: {first[:300]}"
    if type(e).__module__.startswith(("omegaconf", "hydra", "yaml")):  # config syntax
        return hydra_message(e)
    return None


def guarded(main):
    """A console script's `main` with the exit statuses above: errors of the input or the
    environment as one line, never a traceback."""

    @functools.wraps(main)
    def run(*args, **kwargs):
        try:
            return main(*args, **kwargs)
        except NonFiniteState as e:
            fail(str(e), EXIT_DIVERGED)
        except KeyboardInterrupt:
            fail("interrupted; nothing half-written was left behind", 128 + signal.SIGINT)
        except Exception as e:  # noqa: BLE001 - sorted below: ours re-raised, the world's one line
            line = one_line(e)
            if line is None:
                raise
            fail(line)

    return run


# ----------------------------------------------------------------------------- the command line


def parse_command_line(argv: list[str]) -> argparse.Namespace:
    """Hydra's flags and the overrides, by Hydra's own parser (so `--help`, `--cfg`, `-m` ... mean
    what Hydra says), in any order; a usage error is one line."""
    import hydra
    from hydra._internal.utils import get_args_parser

    parser = get_args_parser()
    parser.prog = PROG
    parser.error = lambda message: fail(f"{PROG}: {message} (see {PROG} --help)")
    parser._option_string_actions["--version"].version = f"{PROG} {package_version()} (Hydra {hydra.__version__})"
    args = parser.parse_intermixed_args(argv)
    for field, flag in UNSUPPORTED_FLAGS.items():
        if getattr(args, field) is not None:
            fail(f"{PROG}: {flag} is not supported: the configs are the package's; a directory of your own joins "
                 "with hydra.searchpath=[file:///path/to/configs]")
    commands = [flag for flag, on in (("--run", args.run), ("--multirun", args.multirun), ("--cfg", args.cfg),
                                      ("--info", args.info is not None), ("--shell-completion", args.shell_completion))
                if on]
    if len(commands) > 1:
        fail(f"{PROG}: {' and '.join(commands)} do not go together (one of --run, --multirun, --cfg, --info, "
             "--shell-completion)")
    if args.resolve and not (args.cfg or args.help):
        fail(f"{PROG}: --resolve goes with --cfg or --help")
    return args


def hydra_flags(args: argparse.Namespace) -> list[str]:
    """The flags of a parsed command line, as `hydra.main` reads them (before the overrides)."""
    switches = (("--help", args.help), ("--hydra-help", args.hydra_help), ("--resolve", args.resolve),
                ("--multirun", args.multirun), ("--shell-completion", args.shell_completion))
    flags = [flag for flag, on in switches if on]
    flags += [f"--cfg={args.cfg}"] if args.cfg else []
    flags += [f"--package={args.package}"] if args.package else []
    flags += [f"--info={args.info}"] if args.info is not None else []
    return flags


# ----------------------------------------------------------------------------- running


def keep_record(run_dir: str, job_cfg) -> None:
    """Hydra's record of this invocation in `RUN_DIR/<hydra.output_subdir>` (`.hydra/`), as
    Hydra writes it for a job: config.yaml (the composed config, unresolved), hydra.yaml (Hydra's
    node; its runtime.output_dir the run directory), overrides.yaml. Each invocation that writes
    the run overwrites it (as Hydra does), so it tells the same invocation as report.json;
    `hydra.output_subdir=null` keeps none."""
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import OmegaConf, open_dict, read_write

    hydra_cfg = copy.deepcopy(HydraConfig.instance().cfg)
    subdir = hydra_cfg.hydra.output_subdir
    if subdir is None or not sharding.is_primary():
        return
    with read_write(hydra_cfg.hydra.runtime), open_dict(hydra_cfg.hydra.runtime):
        hydra_cfg.hydra.runtime.output_dir = os.path.abspath(run_dir)
    files = {"config.yaml": job_cfg, "hydra.yaml": hydra_cfg, "overrides.yaml": hydra_cfg.hydra.overrides.task}
    write_files(os.path.join(run_dir, str(subdir)), {k: OmegaConf.to_yaml(v).encode() for k, v in files.items()})


def train_job(job_cfg, record: bool = True) -> None:
    """Validate, train (or resume) and report one run of a composed config, Hydra's runtime set
    (the job's overrides are Hydra's). record: keep `.hydra/` in the run directory once the
    run has run (finished, interrupted or diverged; an invocation that was refused leaves the
    run as it was)."""
    from hydra.core.hydra_config import HydraConfig

    config, exp_cfg = resolved(job_cfg)
    try:
        report = train(exp_cfg, config, overrides=list(HydraConfig.get().overrides.task))
    except NonFiniteState:
        if record:
            keep_record(exp_cfg.run_dir, job_cfg)
        raise
    if record:
        keep_record(exp_cfg.run_dir, job_cfg)
    if report["status"] == "interrupted":
        sys.exit(128 + report["signal"])
    print(format_table(report))
    print(f"run directory: {exp_cfg.run_dir}")


def check_multirun(overrides: list[str]) -> None:
    """Every job of `gensp-train -m` composed and validated before Hydra starts (Hydra makes the
    sweep directory, and each job's, before it composes a job): bad input is one line and makes
    nothing. The jobs are the basic sweeper's: `hydra.sweeper.params`, then the command line (a
    later key replaces an earlier). Another sweeper picks its points as it goes: only its base
    config is checked. Two jobs may not share a run directory (the second would be refused, or
    resume the first)."""
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parsed = parse_overrides(overrides)
    for o in parsed:
        if o.is_hydra_override() and o.is_sweep_override():
            fail(f"{o.key_or_group}: a multirun cannot sweep Hydra's own config ({o.input_line})")
    hydra_args = [o.input_line for o in parsed if o.is_hydra_override()]
    task_args = [o.input_line for o in parsed if not o.is_hydra_override()]
    plain = [o.input_line for o in parsed if not o.is_hydra_override() and not o.is_sweep_override()]
    with _hydra_initialized():
        base = _compose(hydra_args + plain)  # the sweep's own config, as Hydra composes it
        jobs = [plain]
        if base.hydra.sweeper._target_ == BASIC_SWEEPER:
            params = [f"{k}={v}" for k, v in (base.hydra.sweeper.get("params") or {}).items()]
            parser = OverridesParser.create(config_loader=GlobalHydra.instance().config_loader())
            jobs = BasicSweeper.split_arguments(_parsed(parser, params + task_args), None)[0]
        seen: dict[str, int] = {}
        for num, job in enumerate(jobs):
            cfg = _compose(hydra_args + list(job))
            _set_runtime(cfg, "MULTIRUN", num)
            config, exp_cfg = resolved(_job_config(cfg))
            run_dir = os.path.abspath(exp_cfg.run_dir)
            if run_dir in seen:
                fail(f"run_dir: jobs {seen[run_dir]} and {num} of this multirun would share {exp_cfg.run_dir}; leave "
                     "run_dir out (each job then runs in hydra.sweep.dir/hydra.sweep.subdir; hydra.sweep.dir=DIR puts "
                     "them under DIR) or make it differ per job")
            seen[run_dir] = num
            check_writable(exp_cfg.run_dir, "run_dir")
            check_resumable(exp_cfg.run_dir, config)


def hand_over(args: argparse.Namespace, overrides: list[str], task=None) -> None:
    """`hydra.main` on this command line (it reads sys.argv), its errors raised to `guarded`
    (one line) instead of printed (Hydra's HYDRA_FULL_ERROR). task: Hydra's task function (none
    for the flags that only print)."""
    import hydra

    def print_only(cfg) -> None:
        raise AssertionError("a flag that prints ran a job")

    argv, full_error = sys.argv, os.environ.get("HYDRA_FULL_ERROR")
    sys.argv = [PROG, *hydra_flags(args), *overrides]
    os.environ["HYDRA_FULL_ERROR"] = "1"
    try:
        hydra.main(config_path=CONFIG_DIR, config_name="config", version_base="1.3")(task or print_only)()
    finally:
        sys.argv = argv
        if full_error is None:
            os.environ.pop("HYDRA_FULL_ERROR", None)
        else:
            os.environ["HYDRA_FULL_ERROR"] = full_error


class JobFailed(Exception):
    """A job of a multirun failed and said so in its one line; `status` is its exit status.
    Raised to Hydra, which runs the batch's other jobs and then raises the first failure (the
    launcher may have run the job in another process: the exception is all that comes back)."""

    def __init__(self, status: int):
        super().__init__(status)
        self.status = status


def multirun_job(cfg) -> None:
    """Hydra's task function under `-m`: one job; a failure is one line naming the job."""
    from hydra.core.hydra_config import HydraConfig

    runtime = HydraConfig.get()
    try:  # Hydra keeps `.hydra/` in the job's directory; a run_dir of the user's own gets its copy
        train_job(cfg, record=os.path.abspath(cfg.run_dir) != runtime.runtime.output_dir)
    except Exception as e:  # noqa: BLE001 - ours (a bug) re-raised: Hydra raises it after the batch
        line = str(e) if isinstance(e, NonFiniteState) else one_line(e)
        if line is None:
            raise
        print(error_line(f"job {runtime.job.num} ({runtime.runtime.output_dir}): {line}"), file=sys.stderr)
        raise JobFailed(EXIT_DIVERGED if isinstance(e, NonFiniteState) else EXIT_BAD_INPUT) from None


def multirun(args: argparse.Namespace, overrides: list[str]) -> None:
    """`gensp-train -m`: every job checked (`check_multirun`), then Hydra's sweeper and launcher
    run them, each in its own run directory (run_dir's default: the job's output directory,
    `hydra.sweep.dir/hydra.sweep.subdir`, where Hydra also keeps `.hydra/`). A job that fails
    says so in one line and the others still run; the exit status is the first failure's."""
    check_multirun(overrides)
    try:
        hand_over(args, overrides, multirun_job)
    except JobFailed as e:
        sys.exit(e.status)


@guarded
def train_main() -> None:
    """`gensp-train [experiment=NAME] [GROUP=OPTION ...] [KEY=VALUE ...] [run_dir=DIR]`: one run.
    `-m`: a Hydra multirun, one job per point of the sweep (`hydra/launcher=submitit_slurm` for
    SLURM); `--help`, `--cfg job|hydra|all`, `--info`, `--hydra-help` print and exit."""
    args = parse_command_line(sys.argv[1:])
    overrides = with_python_family(args.overrides)
    if args.shell_completion or args.hydra_help:  # Hydra's own business
        return hand_over(args, overrides)
    check_group_overrides(overrides, sweeps=args.multirun)
    if args.help or args.cfg or args.info is not None:  # Hydra's order: --help before -m
        resolved(compose(overrides))  # bad input is one line, as for a run
        return hand_over(args, overrides)
    if args.multirun:
        return multirun(args, overrides)
    train_job(compose(overrides))


def train_entry() -> None:
    """The `gensp-train` console script: `train_main`, then exit without the interpreter's
    teardown. By then everything the run writes is closed and on disk (checkpoints, metrics,
    report, plots); destroying the XLA client and every module would cost ~0.5 s on a small
    CPU, a tenth of the seed lab. Runs under jax.distributed keep the normal exit (its
    shutdown hook tells the coordinator)."""
    train_main()
    if not jax.distributed.is_initialized():
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)


@guarded
def eval_main(argv: list[str] | None = None) -> None:
    """`gensp-eval RUN_DIR [--split train|heldout] [--episodes K]`: the newest checkpoint that
    restores, evaluated, written to RUN_DIR/report_<split>.json."""
    parser = ArgumentParser(prog="gensp-eval", description=eval_main.__doc__)
    parser.add_argument("run_dir")
    parser.add_argument("--split", default="train", choices=SPLITS)
    parser.add_argument("--episodes", type=int, default=None, help="episodes per task")
    args = parser.parse_args(argv)
    if args.episodes is not None and args.episodes < 2:
        fail(f"--episodes: must be an integer >= 2 (a standard error needs two), got {args.episodes}")
    report = evaluate_run(args.run_dir, args.split, args.episodes)
    print(format_table(report))
    print(f"wrote {os.path.join(args.run_dir, f'report_{args.split}.json')}")
