"""The learning half of one population PPO update, under optimizer and loop variants.

`profile_ppo.py`'s `learn together` row: both populations' epochs x minibatches steps
(`population.learn_together`) on one recorded joint rollout of `bench_mjx.py`'s PPO setting (a
brax-adapter family, N tasks, `--lanes` lanes: half to the generalist, half split over the N
specialists). On a GPU these steps are small kernels, so their count and any host round-trip
set the time. Each variant is one jitted program, the median of `--repeats` calls:

  cond     clip + Adam under `optax.apply_if_finite`, whose `lax.cond` is an XLA conditional
           in each of the generalist's steps (the vmapped specialists' becomes a select);
           each step is the generalist's, then the specialists' (vmapped)
  loop     the library's optimizer (`base.make_optimizer`: the same rule as a `jnp.where` per
           leaf, `base.skip_nonfinite`), steps as in cond
  flat     loop, with clip + Adam on the parameters flattened into one vector (`optax.flatten`)

each with the minibatch scan unrolled by every factor in `--unrolls`. All variants start from
the same parameters and rollout; the table gives the largest parameter difference to the first.
`--profile DIR`: a jax.profiler trace of each program: its device kernels and busy time.

  python benchmarks/bench_learn.py --lanes 4096 --n-tasks 16 --solver 2,5 --profile $OUT/trace
  this CPU: python benchmarks/bench_learn.py --lanes 512 --n-tasks 4 --solver 2,5 --unrolls 1 --repeats 7
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

import jax
import numpy as np
import optax

from bench_mjx import POLICY, ppo_config
from gensp_jax import make_population
from gensp_jax.population import collect_together, learn_together
from gensp_jax.train.base import skip_nonfinite
from gensp_jax.train.ppo import make_ppo, split_keys
from profile_ppo import kernel_table, median_time, setting_arguments, setting_family

VARIANTS = ("cond", "loop", "flat")


def optimizer(variant: str, cfg) -> optax.GradientTransformation | None:
    """The variant's optimizer: None (`base.make_optimizer`'s, the setting's clip + constant-rate
    Adam), or that chain under another non-finite skip (cond) or flattened (flat)."""
    if variant == "loop":
        return None
    inner = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.lr))
    if variant == "cond":
        return optax.apply_if_finite(inner, cfg.max_consecutive_nonfinite)
    return skip_nonfinite(optax.flatten(inner), cfg.max_consecutive_nonfinite)


def trainers(spec, lanes: int, n: int, cfg, variant: str):
    """The generalist's and one specialist's PPO trainers on the variant's optimizer."""
    per_task = lanes // (2 * n)
    opt = optimizer(variant, cfg)
    return (make_ppo(cfg, spec.env, POLICY, n, n * per_task, optimizer=opt),
            make_ppo(cfg, spec.env, POLICY, n, per_task, specialist=True, optimizer=opt))


def initial_state(gen, one, family):
    """The population's initial state (the same parameters and keys for every variant)."""
    return jax.jit(make_population(gen, one).init)(jax.random.PRNGKey(0), family)


def joint_rollout(gen, one, state, family):
    """The initial population's joint rollout: what every program learns from (the optimizer
    takes no part in it, so it is recorded once)."""
    g, s = state.generalist, state.specialists
    play = lambda g, s, f: collect_together(gen.parts.collector, one.parts.collector, g, s, f, split_keys(g)[1],
                                            jax.vmap(split_keys)(s)[:, 1])
    return jax.block_until_ready(jax.jit(play)(g, s, family))


def learn_program(gen, one, unroll: int):
    """`learn_together` of the two trainers' learning, the minibatch scan unrolled by `unroll`:
    fn(generalist, specialists, family, collected_gen, collected_spec) -> (both params, metrics)."""
    learn_g, learn_s = (dataclasses.replace(t.parts.learning, unroll=unroll) for t in (gen, one))

    def learn(g, s, f, cg, cs):
        (g, mg), (s, ms) = learn_together(learn_g, learn_s, g, s, f, cg, cs, split_keys(g), jax.vmap(split_keys)(s))
        return (g.params, s.params), (mg, ms)

    return learn


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    setting_arguments(p, minibatches=8, unroll_length=20)
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--unrolls", default="1,8", help="comma list of the minibatch scan's unroll factors")
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--profile", default="", help="trace each program into a directory under this one")
    args = p.parse_args()
    print(f"backend={jax.default_backend()} device={jax.devices()[0].device_kind} jax={jax.__version__}")
    spec, n = setting_family(args), args.n_tasks
    cfg = ppo_config(args.epochs, args.minibatches, 1000, args.unroll_length)
    steps = 2 * n * (args.lanes // (2 * n)) * (cfg.unroll_length or spec.env.horizon)  # env steps per update
    first_gen, first_one = trainers(spec, args.lanes, n, cfg, "loop")
    collected = joint_rollout(first_gen, first_one, initial_state(first_gen, first_one, spec.train), spec.train)
    rows, first = [], None
    print(f"{'variant':>8} {'unroll':>6} {'compile s':>9} {'ms/call':>8} {'env-steps/s':>11} {'max |dparam|':>12}"
          f" {'kernels':>8} {'busy ms':>8}", flush=True)
    for variant in args.variants.split(","):
        gen, one = trainers(spec, args.lanes, n, cfg, variant)
        state = initial_state(gen, one, spec.train)
        fargs = (state.generalist, state.specialists, spec.train, *collected)
        for unroll in map(int, args.unrolls.split(",")):
            t0 = time.perf_counter()
            compiled = jax.jit(learn_program(gen, one, unroll)).lower(*fargs).compile()
            compile_s = time.perf_counter() - t0
            t = median_time(compiled, fargs, args.repeats)
            params = jax.block_until_ready(compiled(*fargs))[0]
            first = params if first is None else first
            diff = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
                       for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(first)))
            row = {"variant": variant, "unroll": unroll, "compile_s": compile_s, "s_per_call": t, "env_steps": steps,
                   "env_steps_per_s": steps / t, "max_abs_param_diff": diff}
            if args.profile:
                trace_dir = os.path.join(args.profile, f"{variant}_{unroll}")
                with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
                    jax.block_until_ready(compiled(*fargs))
                kt = kernel_table(trace_dir, top=8)
                row["profile"] = kt
            kt = row.get("profile", {})
            print(f"{variant:>8} {unroll:>6} {compile_s:>9.1f} {1e3 * t:>8.2f} {steps / t:>11.3g} {diff:>12.2g}"
                  f" {kt.get('kernels', '-'):>8} {kt.get('busy_us', float('nan')) / 1e3:>8.2f}", flush=True)
            rows.append(row)
    for row in rows:
        for name, us, count in row.get("profile", {}).get("top", []):
            print(f"{row['variant']:>8} {row['unroll']:>2} {us / 1e3:>8.2f} ms {count:>6} x  {name[:80]}")
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"learn_{jax.default_backend()}.json")
    with open(path, "w") as f:
        json.dump({"backend": jax.default_backend(), "device": jax.devices()[0].device_kind,
                   "jax": jax.__version__, "args": vars(args), "rows": rows}, f, indent=1)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
