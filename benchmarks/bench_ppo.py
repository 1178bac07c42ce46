"""PPO training throughput: generalist + vmapped specialists in one program.

Prints a table and writes `benchmarks/results/ppo_<backend>.json`. Env steps are the steps
collected (both populations); each update also runs `epochs x minibatches` gradient steps over
them. Usage: python benchmarks/bench_ppo.py [--sizes lab,large] [--updates K] [--repeats R]
"""

from __future__ import annotations

import argparse
import os

import jax
from timing import report, time_population

from gensp_jax import PolicyConfig, make_population, scalar_linear
from gensp_jax.train.ppo import PPOConfig, make_ppo

SIZES = {"lab": (5, 64), "large": (64, 4096)}  # name: (n_tasks, episodes per task per update)


def bench(n_tasks: int, episodes: int, updates: int, repeats: int, minibatches: int) -> dict:
    spec = scalar_linear(n_tasks=n_tasks)
    policy = PolicyConfig(context="task_id", head_hidden=(64, 64))
    cfg = PPOConfig(updates=updates * (repeats + 1), minibatches=minibatches)
    pop = make_population(make_ppo(cfg, spec.env, policy, n_tasks, n_tasks * episodes),
                          make_ppo(cfg, spec.env, policy, n_tasks, episodes, specialist=True))
    timing = time_population(pop, spec.train, updates, repeats)
    t = timing["seconds_per_call"]
    steps = updates * 2 * n_tasks * episodes * spec.env.horizon  # both populations
    return {"n_tasks": n_tasks, "episodes_per_task": episodes, "horizon": spec.env.horizon,
            "epochs": cfg.epochs, "minibatches": minibatches, "updates_per_call": updates,
            "compile_s": timing["compile_s"], "seconds_per_update": t / updates, "env_steps_per_s": steps / t,
            "times_s": timing["times_s"]}


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sizes", default="lab,large")
    parser.add_argument("--updates", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--minibatches", type=int, default=4)
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    args = parser.parse_args()
    backend = jax.default_backend()
    rows = []
    for name in args.sizes.split(","):
        n, e = SIZES[name]
        updates = args.updates or (20 if name == "lab" else (5 if backend == "gpu" else 1))
        rows.append({"size": name, **bench(n, e, updates, args.repeats, args.minibatches)})
    report("ppo", rows, args.out)

if __name__ == "__main__":
    main()
