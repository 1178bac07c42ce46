"""Entry points: `gensp-sweep` (run or resume a sweep) and `gensp-sweep-report` (rebuild its study).

Bad input stops before anything is built or compiled: one line on stderr, exit status 2 (the
exit statuses of `cli.guarded`).
"""

from __future__ import annotations

import os
import sys

from gensp_jax.errors import ConfigError
from gensp_jax.experiment import sweep
from gensp_jax.experiment.cli import ArgumentParser, check_group_overrides, fail, guarded, with_python_family
from gensp_jax.experiment.sweep_report import write_study


@guarded
def sweep_main(argv: list[str] | None = None) -> None:
    """`gensp-sweep experiment=sweep_NAME [key=a,b,c ...] [key=value ...] [--dir SWEEP_DIR]
    [--path auto|sequential] [--dry-run]`: every point of the grid (the config's
    `hydra.sweeper.params` and the command line's `key=a,b,c`) in `SWEEP_DIR/<point>/`.
    `auto` trains points that differ only in traced values (seeds, learning rates, N by
    padding, the data budget by masking) in one compiled program and says so; `sequential`
    runs them one after another. Running the same command again resumes."""
    parser = ArgumentParser(prog="gensp-sweep", description=sweep_main.__doc__)
    parser.add_argument("overrides", nargs="*")
    parser.add_argument("--dir", default=None, help="sweep directory (default sweeps/<name>)")
    parser.add_argument("--path", default="auto", help="auto | sequential")
    parser.add_argument("--dry-run", action="store_true", help="print the plan and exit")
    args = parser.parse_args(argv)
    plain, sweeps = sweep.split_overrides(with_python_family(args.overrides))
    swept = [o for key, grid in sweeps.items() for (o,) in sweep.expand_grid({key: grid})]
    check_group_overrides(plain + swept)  # e.g. policy=film,nope: one line naming the option
    if args.path not in sweep.PATHS:
        raise ConfigError("--path", f"unknown {args.path!r}; allowed: {', '.join(sweep.PATHS)}")
    sweep_dir = args.dir or os.path.join("sweeps", sweep.sweep_grid(args.overrides)[2])
    if args.dry_run:
        groups = sweep.plan(sweep.make_points(sweep_dir, args.overrides), args.path)
        print(sweep.describe_plan(groups, args.path))
        for g in groups:
            print(f"  {g.kind:>7} {len(g.points):>3} point(s): {', '.join(p.name for p in g.points)}")
        return
    summary = sweep.run_sweep(sweep_dir, args.overrides, args.path)
    if summary["status"] != "finished":
        sys.exit(128 + 15)
    print(f"sweep directory: {sweep_dir} ({summary['wall_s']:.1f} s)")


@guarded
def sweep_report_main(argv: list[str] | None = None) -> None:
    """`gensp-sweep-report SWEEP_DIR [--heldout] [--no-plots]`: rebuild `sweep_report.json` and
    the plots from the finished points in SWEEP_DIR (any path: vmapped, sequential, or
    `gensp-train -m` with a Hydra launcher)."""
    parser = ArgumentParser(prog="gensp-sweep-report", description=sweep_report_main.__doc__)
    parser.add_argument("sweep_dir")
    parser.add_argument("--heldout", action="store_true",
                        help="first evaluate the held-out split of points without report_heldout.json")
    parser.add_argument("--no-plots", action="store_true")
    args = parser.parse_args(argv)
    if not os.path.isdir(args.sweep_dir):
        fail(f"SWEEP_DIR: {args.sweep_dir} is not a directory")
    write_study(args.sweep_dir, heldout=args.heldout, plots=not args.no_plots)
    print(f"wrote {os.path.join(args.sweep_dir, 'sweep_report.json')}")
