"""Differentiable-rollout trainer throughput: generalist + vmapped specialists in one program.

Prints a table and writes `benchmarks/results/diffrollout_<backend>.json`.
Env steps count each simulated step once (its forward and backward pass together), summed over
both populations. Usage:
    python benchmarks/bench_diffrollout.py [--sizes lab,large] [--updates K] [--repeats R]
"""

from __future__ import annotations

import argparse
import os

import jax
from timing import report, time_population

from gensp_jax import DiffRolloutConfig, PolicyConfig, make_diffrollout, make_population, scalar_linear

SIZES = {  # name: (n_tasks, episodes per task per update)
    "lab": (5, 32),
    "large": (64, 4096),
}


def bench(n_tasks: int, episodes: int, updates: int, repeats: int, remat: bool = False, unroll: int = 1) -> dict:
    spec = scalar_linear(n_tasks=n_tasks)
    policy = PolicyConfig(context="task_id")
    cfg = DiffRolloutConfig(updates=updates * (repeats + 1), remat=remat, unroll=unroll)
    gen = make_diffrollout(cfg, spec.env, policy.build(1, n_tasks), n_tasks * episodes)
    sp = make_diffrollout(cfg, spec.env, policy.build(1, n_tasks, specialist=True), episodes)
    pop = make_population(gen, sp)
    timing = time_population(pop, spec.train, updates, repeats)
    t = timing["seconds_per_call"]
    steps = updates * 2 * n_tasks * episodes * spec.env.horizon  # both populations
    return {"n_tasks": n_tasks, "episodes_per_task": episodes, "horizon": spec.env.horizon,
            "updates_per_call": updates, "compile_s": timing["compile_s"], "seconds_per_update": t / updates,
            "env_steps_per_update": steps // updates, "env_steps_per_s": steps / t,
            "remat": remat, "unroll": unroll, "times_s": timing["times_s"]}


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sizes", default="lab,large")
    parser.add_argument("--updates", type=int, default=0, help="updates per timed call (0: per size default)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--remat", default="0", help="comma list of 0/1: store or recompute step activations")
    parser.add_argument("--unroll", default="1", help="comma list of scan unroll factors")
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    args = parser.parse_args()
    backend = jax.default_backend()
    rows = []
    for name in args.sizes.split(","):
        for remat in args.remat.split(","):
            for unroll in args.unroll.split(","):
                n, e = SIZES[name]
                updates = args.updates or (50 if name == "lab" else (20 if backend == "gpu" else 2))
                r = bench(n, e, updates, args.repeats, remat=remat == "1", unroll=int(unroll))
                rows.append({"size": name, **r})
    report("diffrollout", rows, args.out, extra_columns=[("remat", "remat", "{:>5}"), ("unroll", "unroll", "{:>6}")])

if __name__ == "__main__":
    main()
