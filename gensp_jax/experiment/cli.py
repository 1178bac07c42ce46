"""Entry points: `gensp-train` (Hydra) and `gensp-eval`, and the error handling every console
script shares (`guarded`).

Exit statuses, the same for every console script:
- 0: done;
- 2: the invocation cannot go ahead as given: bad input (one line on stderr naming the field
  and what is allowed, before anything is built or compiled, nothing in the run directory
  touched), a path that cannot be written, a run directory another live process holds, a run
  directory whose checkpoints are all damaged, or an OS or memory error on the way (one line);
- 3: training diverged, or an evaluation came out non-finite (nothing non-finite is written);
- 128 + N: stopped by signal N (SIGINT 130, SIGTERM 143); `gensp-train` checkpoints first.
"""

from __future__ import annotations

import argparse
import functools
import os
import signal
import sys

import jax

from gensp_jax.configs import CONFIG_DIR, config_groups, search_dirs  # noqa: F401 (re-exported)
from gensp_jax.errors import ConfigError, NonFiniteState
from gensp_jax.experiment.config import SPLITS, pin_files, validate
from gensp_jax.experiment.report import format_table
from gensp_jax.experiment.run import evaluate_run, train

EXIT_BAD_INPUT = 2
EXIT_DIVERGED = 3
REQUIRED_GROUPS = ("family", "policy", "trainer")


def fail(message: str, status: int = EXIT_BAD_INPUT) -> None:
    """`error: message` as one line on stderr (line breaks in it, e.g. of a path, escaped), exit."""
    print("error: " + message.replace("\r", "\\r").replace("\n", "\\n"), file=sys.stderr)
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
        return text.splitlines()[0] if text else type(e).__name__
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


def check_group_overrides(args: list[str]) -> None:
    """`family=foo` for a missing option: one clear line instead of Hydra's multi-line error."""
    groups = config_groups(search_dirs(args))
    for arg in args:
        key, eq, value = arg.lstrip("+~").partition("=")
        if eq and key in REQUIRED_GROUPS and value == "null":
            fail(f"{key}: a run needs one; allowed: {', '.join(groups[key])}")
        if eq and key in groups and value not in groups[key] and value != "null":
            fail(f"{key}: unknown {value!r}; allowed: {', '.join(groups[key])}")


@guarded
def _train_task(cfg) -> None:
    from omegaconf import OmegaConf

    config = pin_files(OmegaConf.to_container(cfg, resolve=True))
    config.pop("hydra", None)
    exp_cfg = validate(config, allow_targets=True)  # the user's own command line
    report = train(exp_cfg, config)
    if report["status"] == "interrupted":
        sys.exit(128 + report["signal"])
    print(format_table(report))
    print(f"run directory: {exp_cfg.run_dir}")


def compose(overrides: list[str]):
    """The composed config of one run (Hydra's compose API), bad overrides as one line."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    try:
        with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
            return hydra_compose(config_name="config", overrides=overrides)
    except (HydraException, OmegaConfBaseException) as e:
        text = str(e).splitlines()[0]
        if text.startswith("Could not override '"):
            key = text.split("'")[1]
            group = key.split(".")[0]
            extra = " (a key of your own family's builder: +family.KEY=VALUE adds it)" if group == "family" else ""
            fail(f"{key}: unknown key; the keys of '{group}' are in {CONFIG_DIR}/{group}/*.yaml or config.yaml{extra}")
        fail(text)


def with_python_family(args: list[str]) -> list[str]:
    """`family._target_=module:function` without a `family=` choice starts from the empty family
    group `python` (not the default family, whose keys the user's builder does not take)."""
    keys = [a.lstrip("+~").partition("=")[0] for a in args]
    if "family._target_" in keys and "family" not in keys:
        return ["family=python"] + args
    return args


@guarded
def train_main() -> None:
    """`gensp-train experiment=NAME [key=value ...] run_dir=DIR`; with `-m`/`--multirun`,
    Hydra's launcher runs one job per point of the sweep (see `hydra/launcher` for SLURM)."""
    args = with_python_family(sys.argv[1:])
    sys.argv[1:] = args  # Hydra's multirun reads them from there
    check_group_overrides(args)
    if any(a in ("-m", "--multirun") or a.startswith("hydra/launcher") for a in args):
        import hydra

        main = hydra.main(config_path=CONFIG_DIR, config_name="config", version_base="1.3")(_train_task)
        main()
        return
    _train_task(compose(args))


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
