"""Do the default diffrollout config's results hold across the lab's family space? (issue 28, item 7)

Draws a seeded random battery of families of the lab's form x' = a x + b u + w (`scalar_linear`:
a_i = linspace(a_min, a_max, N), r = -(x^2 + lam u^2)), trains the default run (`configs/config.yaml`:
seed_lab, diffrollout, lab_mlp) on each in one process, and checks the quality bar: mean regret
<= 1% and worst-task regret <= 1.5% (relative to |J*|, exact LQR oracle) for both populations.
Prints a table and writes `benchmarks/results/defaults_battery_<label>.json`. Usage:
    python benchmarks/defaults_battery.py [--seed 0] [--families 24] [--only 3,7]
        [--override policy.linear_skip=false --override trainer.updates=400] [--label NAME]

The battery's ranges (`draw_families`): N in 1..64 log-uniform (1 and 64 always drawn), horizon
uniform in 20..200, lam log-uniform in [0.01, 10], |b| log-uniform in [0.25, 2] with a random
sign; the a range's outer end has |a| uniform in [0.8, 1.25] with a random sign and its inner end
is uniform in [-|outer|, |outer|] (ranges of one sign or spanning 0, unstable tasks up to
|a| = 1.25). A draw whose open-loop growth max|a|^H exceeds `--max-growth` (1e16: a = 1.2 at
H = 200 is 7e15) has its horizon redrawn: the untrained policy's states reach x0 |a|^H, and from
a growth of about 1e19 the cost x^2 itself overflows float32 (3.4e38), so no float32 trainer can
start there. (Between 1e9 and 1e16 the gradient's squared norm overflows float32 while the
gradient does not; `train.base.clip_by_global_norm` clips those steps, where optax's clip
would zero them.) noise_std, x0_std, gamma stay the lab's (0.01, 1, 0.99).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import tempfile
import time

import numpy as np

A_OUTER_RANGE = (0.8, 1.25)  # the range's largest |a|
N_RANGE = (1, 64)
H_RANGE = (20, 200)
LAM_RANGE = (0.01, 10.0)
B_ABS_RANGE = (0.25, 2.0)
MAX_OPEN_LOOP_GROWTH = 1e16
MEAN_BAR, WORST_BAR = 0.01, 0.015
RUN_OVERRIDES = ["run.progress=false", "run.plots=false"]


def _log_uniform(rng, lo, hi):
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def draw_families(seed: int = 0, n: int = 24, max_growth: float = MAX_OPEN_LOOP_GROWTH) -> list[dict]:
    """`n` families of the lab's form drawn with `seed` (the ranges are the module docstring's)."""
    assert n >= 2
    rng = np.random.default_rng(seed)
    ns = [N_RANGE[0], N_RANGE[1]] + [int(round(_log_uniform(rng, *N_RANGE))) for _ in range(n - 2)]
    ns = [ns[i] for i in rng.permutation(n)]
    families = []
    for i, n_tasks in enumerate(ns):
        outer = float(rng.choice([-1.0, 1.0]) * rng.uniform(*A_OUTER_RANGE))
        inner = float(rng.uniform(-abs(outer), abs(outer)))
        a_lo, a_hi = sorted(round(v, 3) for v in (outer, inner))
        if n_tasks == 1:  # linspace(a_min, a_max, 1) is a_min: make it the range's outer end
            a_lo = a_hi = round(outer, 3)
        growth = max(abs(a_lo), abs(a_hi))
        while True:
            horizon = int(rng.integers(H_RANGE[0], H_RANGE[1] + 1))
            if horizon * math.log(max(growth, 1.0)) <= math.log(max_growth):
                break
        b = float(round(rng.choice([-1.0, 1.0]) * _log_uniform(rng, *B_ABS_RANGE), 3))
        lam = float(round(_log_uniform(rng, *LAM_RANGE), 4))
        families.append({"id": i, "n_tasks": n_tasks, "a_min": a_lo, "a_max": a_hi, "b": b, "lam": lam,
                         "horizon": horizon})
    return families


def family_overrides(fam: dict) -> list[str]:
    return [f"family.n_tasks={fam['n_tasks']}", f"family.a_min={fam['a_min']}", f"family.a_max={fam['a_max']}",
            f"family.b={fam['b']}", f"family.lam={fam['lam']}", f"family.horizon={fam['horizon']}"]


def passes(row: dict) -> bool:
    return all(row[f"{p}_regret_rel"] <= MEAN_BAR and row[f"{p}_worst_task_regret_rel"] <= WORST_BAR
               for p in ("generalist", "specialists"))


def run_family(fam: dict, overrides=(), run_dir: str | None = None, caches: dict | None = None) -> dict:
    """Train the default run (plus `overrides`) on `fam` in this process -> one table row.
    `caches`: {"compilation_cache", "program_cache"} paths (default: the run config's)."""
    from omegaconf import OmegaConf

    from gensp_jax.experiment import cli
    from gensp_jax.experiment.config import validate
    from gensp_jax.experiment.run import train

    with tempfile.TemporaryDirectory() as tmp:
        args = family_overrides(fam) + RUN_OVERRIDES + list(overrides) + [f"run_dir={run_dir or tmp + '/run'}"]
        args += [f"run.{k}={v}" for k, v in (caches or {}).items()]
        config = OmegaConf.to_container(cli.compose(args), resolve=True)
        config.pop("hydra", None)
        t0 = time.perf_counter()
        report = train(validate(config), config, log=lambda *a: None)
        wall = time.perf_counter() - t0
    row = {**fam, "status": report["status"], "wall_s": wall, "train_s": report["timing"]["train_s"],
           "oracle_mean": report["oracle_mean"]}
    for p in ("generalist", "specialists"):
        pop = report["populations"][p]
        row[f"{p}_regret_rel"] = pop["regret_rel"]
        row[f"{p}_worst_task_regret_rel"] = pop["worst_task_regret_rel"]
    row["pass"] = passes(row)
    return row


COLUMNS = [("id", "id", "{:>3}"), ("N", "n_tasks", "{:>3}"), ("a_min", "a_min", "{:>7.3f}"),
           ("a_max", "a_max", "{:>7.3f}"), ("b", "b", "{:>6.3f}"), ("lam", "lam", "{:>7.4f}"),
           ("H", "horizon", "{:>4}"), ("gen %", "gen", "{:>6.3f}"), ("gen worst %", "gen_w", "{:>11.3f}"),
           ("spec %", "spec", "{:>6.3f}"), ("spec worst %", "spec_w", "{:>12.3f}"), ("pass", "ok", "{:>4}"),
           ("wall s", "wall_s", "{:>6.1f}")]


def _display(r: dict) -> dict:
    return {**r, "gen": 100 * r["generalist_regret_rel"], "gen_w": 100 * r["generalist_worst_task_regret_rel"],
            "spec": 100 * r["specialists_regret_rel"], "spec_w": 100 * r["specialists_worst_task_regret_rel"],
            "ok": "yes" if r["pass"] else "NO"}


def _width(fmt):
    return int(fmt.split(">")[1].split(".")[0].rstrip("d}"))


def print_header():
    print(" ".join(h.rjust(_width(f)) for h, _, f in COLUMNS), flush=True)


def print_row(r: dict):
    r = _display(r)
    print(" ".join(f.format(r[k]) for _, k, f in COLUMNS), flush=True)


def summary(rows: list[dict]) -> dict:
    out = {"families": len(rows), "pass_all": sum(r["pass"] for r in rows)}
    for p in ("generalist", "specialists"):
        out[f"{p}_mean_pass"] = sum(r[f"{p}_regret_rel"] <= MEAN_BAR for r in rows)
        out[f"{p}_worst_pass"] = sum(r[f"{p}_worst_task_regret_rel"] <= WORST_BAR for r in rows)
        out[f"{p}_max_regret_rel"] = max(r[f"{p}_regret_rel"] for r in rows)
        out[f"{p}_max_worst_task_regret_rel"] = max(r[f"{p}_worst_task_regret_rel"] for r in rows)
    out["wall_s"] = sum(r["wall_s"] for r in rows)
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--families", type=int, default=24)
    parser.add_argument("--only", default="", help="comma list of family ids to run (default: all)")
    parser.add_argument("--override", action="append", default=[], help="a config override (repeatable)")
    parser.add_argument("--max-growth", type=float, default=MAX_OPEN_LOOP_GROWTH,
                        help="redraw a horizon whose open-loop growth max|a|^H exceeds this")
    parser.add_argument("--label", default="defaults", help="default: defaults (defaults_only with --only)")
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    args = parser.parse_args()
    import jax

    families = draw_families(args.seed, args.families, args.max_growth)
    if args.only:
        keep = {int(i) for i in args.only.split(",")}
        families = [f for f in families if f["id"] in keep]
        if args.label == "defaults":  # a subset never overwrites the full battery's file
            args.label = "defaults_only"
    backend, device = jax.default_backend(), jax.devices()[0].device_kind
    print(f"backend={backend} device={device} jax={jax.__version__} seed={args.seed} "
          f"overrides={args.override or 'none'}")
    print_header()
    rows = []
    for fam in families:
        rows.append(run_family(fam, args.override))
        print_row(rows[-1])
    s = summary(rows)
    print(f"pass {s['pass_all']}/{s['families']}; generalist mean<=1% {s['generalist_mean_pass']}, "
          f"worst<=1.5% {s['generalist_worst_pass']} (max {100 * s['generalist_max_regret_rel']:.3f}% / "
          f"{100 * s['generalist_max_worst_task_regret_rel']:.3f}%); specialists mean<=1% "
          f"{s['specialists_mean_pass']}, worst<=1.5% {s['specialists_worst_pass']} (max "
          f"{100 * s['specialists_max_regret_rel']:.3f}% / {100 * s['specialists_max_worst_task_regret_rel']:.3f}%); "
          f"wall {s['wall_s']:.0f} s")
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"defaults_battery_{args.label}.json")
    with open(path, "w") as f:
        json.dump({"backend": backend, "device": device, "jax": jax.__version__, "host": platform.node(),
                   "cpu_count": os.cpu_count(), "seed": args.seed, "overrides": args.override,
                   "ranges": {"a_outer_abs": A_OUTER_RANGE, "n_tasks": N_RANGE, "horizon": H_RANGE, "lam": LAM_RANGE,
                              "b_abs": B_ABS_RANGE, "max_open_loop_growth": args.max_growth},
                   "bars": {"mean": MEAN_BAR, "worst_task": WORST_BAR}, "summary": s, "rows": rows}, f, indent=1)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
