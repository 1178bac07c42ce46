"""Entry points: `gensp-train` (Hydra) and `gensp-eval`.

Bad input stops here, before anything is built or compiled: one line on stderr naming the
field and what is allowed, exit status 2, nothing in the run directory touched.
"""

from __future__ import annotations

import argparse
import os
import sys

CONFIG_DIR = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", "configs"))
EXIT_BAD_INPUT = 2
EXIT_DIVERGED = 3


def fail(message: str) -> None:
    print(f"error: {message}", file=sys.stderr)
    sys.exit(EXIT_BAD_INPUT)


def config_groups() -> dict[str, list[str]]:
    """Config groups under `configs/` and their options (file names without .yaml)."""
    groups = {}
    for group in sorted(os.listdir(CONFIG_DIR)):
        path = os.path.join(CONFIG_DIR, group)
        if os.path.isdir(path):
            groups[group] = sorted(f[:-5] for f in os.listdir(path) if f.endswith(".yaml"))
    return groups


def check_group_overrides(args: list[str]) -> None:
    """`family=foo` for a missing option: one clear line instead of Hydra's multi-line error."""
    groups = config_groups()
    for arg in args:
        key, eq, value = arg.lstrip("+~").partition("=")
        if eq and key in groups and value not in groups[key] and value != "null":
            fail(f"{key}: unknown {value!r}; allowed: {', '.join(groups[key])}")


def _train_task(cfg) -> None:
    from omegaconf import OmegaConf

    from gensp_jax.experiment.config import ConfigError, validate
    from gensp_jax.experiment.report import format_table
    from gensp_jax.experiment.run import train

    from gensp_jax.experiment.checkpoint import NonFiniteState

    try:
        config = OmegaConf.to_container(cfg, resolve=True)
        config.pop("hydra", None)
        exp_cfg = validate(config)
        report = train(exp_cfg, config)
    except ConfigError as e:
        fail(str(e))
    except NonFiniteState as e:  # training diverged: say who, keep the last good checkpoint
        print(f"error: {e}", file=sys.stderr)
        sys.exit(EXIT_DIVERGED)
    except Exception as e:  # OmegaConf interpolation / type errors are bad input too
        if type(e).__module__.startswith("omegaconf"):
            fail(str(e).splitlines()[0])
        raise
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
            fail(f"{key}: unknown key; the keys of '{group}' are in configs/{group}/*.yaml or config.yaml")
        fail(text)


def train_main() -> None:
    """`gensp-train experiment=NAME [key=value ...] run_dir=DIR`; with `-m`/`--multirun`,
    Hydra's launcher runs one job per point of the sweep (see `hydra/launcher` for SLURM)."""
    args = sys.argv[1:]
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
    import jax

    if not jax.distributed.is_initialized():
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)


def eval_main(argv: list[str] | None = None) -> None:
    """`gensp-eval RUN_DIR [--split train|heldout] [--episodes K]`."""
    from gensp_jax.experiment.config import SPLITS, ConfigError

    parser = argparse.ArgumentParser(prog="gensp-eval", description=eval_main.__doc__)
    parser.add_argument("run_dir")
    parser.add_argument("--split", default="train", choices=SPLITS)
    parser.add_argument("--episodes", type=int, default=None, help="episodes per task")
    args = parser.parse_args(argv)
    if args.episodes is not None and args.episodes <= 0:
        fail(f"--episodes: must be a positive integer, got {args.episodes}")
    from gensp_jax.experiment.report import format_table
    from gensp_jax.experiment.run import evaluate_run

    try:
        report = evaluate_run(args.run_dir, args.split, args.episodes)
    except ConfigError as e:
        fail(str(e))
    print(format_table(report))
    print(f"wrote {os.path.join(args.run_dir, f'report_{args.split}.json')}")
