"""What a joint limit costs a vmapped MJX batch, and what capping the constraint solver changes.

MJX's constraint solver and its line search are `lax.while_loop`s that stop at convergence.
Under vmap a while loop runs until its slowest lane is done, so a few lanes against a joint
limit make every lane of the batch iterate. On brax's inverted pendulum (the throughput
benchmarks' env; the cart's rail has limits at +-1), for each solver setting (`--solvers`,
"I,LS" pairs, after "default": the model's own, MuJoCo's 100 iterations of 50 line-search steps):

1. step: ms per jitted, vmapped env step (no force) of `--lanes` lanes from the reset states,
   with `k` of them moved to the rail's end (x = 0.999, moving outward at 2 m/s), k in
   `--at-limit`; and the largest |qpos|, |qvel| difference of the stepped states from the
   default solver's.
2. rollout: ms per jitted scan of `--steps` steps of our family's env (its termination: the
   pole past 0.2 rad ends the episode, the state is then absorbing) under the random actions of
   `bench_mjx.py`'s raw rate (standard normal); the fraction of live lane-steps at |x| > 0.99;
   the largest state difference from the default solver's over the steps where both are live,
   and the fraction of lane-steps where one has terminated and the other not.

  python benchmarks/bench_solver.py            (this CPU: 512 lanes)
  GPU: python benchmarks/bench_solver.py --lanes 4096
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from gensp_jax.tasks.mjx.brax_adapter import inverted_pendulum

RESULTS = os.path.join(os.path.dirname(__file__), "results")


def median_ms(fn, args, repeats: int) -> float:
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def caps(setting: str) -> dict:
    if setting == "default":
        return {}
    iterations, ls = (int(v) for v in setting.split(","))
    return {"solver_iterations": iterations, "ls_iterations": ls}


def at_limit(states, k: int):
    """The brax states with lanes `:k` at the rail's end, moving outward."""
    pipe = states.pipeline_state
    pipe = pipe.replace(qpos=pipe.qpos.at[:k, 0].set(0.999), qvel=pipe.qvel.at[:k, 0].set(2.0))
    return states.replace(pipeline_state=pipe)


def step_rows(env, family, lanes: int, ks, repeats: int):
    """{k: (ms, qpos [L, 2], qvel [L, 2])} of one vmapped brax step from `k` lanes at the limit."""
    env_k = env.env_for(jax.tree.map(lambda p: p[0], family.params))  # the first task's system
    states0 = jax.jit(jax.vmap(env_k.reset))(jax.random.split(jax.random.PRNGKey(0), lanes))
    step = jax.jit(jax.vmap(env_k.step))
    action = jnp.zeros((lanes, env.act_dim))
    rows = {}
    for k in ks:
        states = at_limit(states0, k)
        ms = median_ms(step, (states, action), repeats)
        nxt = step(states, action).pipeline_state
        rows[k] = (ms, np.asarray(nxt.qpos), np.asarray(nxt.qvel))
    return rows


def rollout(env, family, lanes: int, steps: int, repeats: int):
    """(ms, qpos [T, L, 2], qvel [T, L, 2], alive [T, L]) of `steps` steps of the family's env."""
    tasks = jax.tree.map(lambda p: jnp.asarray(p)[jnp.arange(lanes) % family.n_tasks], family.params)
    pushes = jax.random.normal(jax.random.PRNGKey(1), (steps, lanes, env.act_dim))

    def run(keys, tasks, pushes):
        state = jax.vmap(env.reset)(keys, tasks)

        def step(state, u):
            state, _, _ = jax.vmap(env.step)(keys, tasks, state, u)
            pipe = state.inner.pipeline_state
            return state, (pipe.qpos, pipe.qvel, state.alive)

        return jax.lax.scan(step, state, pushes)[1]

    fn = jax.jit(run)
    args = (jax.random.split(jax.random.PRNGKey(0), lanes), tasks, pushes)
    ms = median_ms(fn, args, repeats)
    return (ms, *(np.asarray(x) for x in fn(*args)))


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--lanes", type=int, default=512)
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--solvers", default="2,5 1,4", help="I,LS pairs, space-separated (the model's own always runs first)")
    p.add_argument("--at-limit", default="", help="lane counts at the rail's end (default: 0,1,lanes/16,lanes)")
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--out", default=RESULTS)
    args = p.parse_args()
    settings = ["default"] + [x for x in args.solvers.split() if x != "default"]
    ks = [int(k) for k in args.at_limit.split(",")] if args.at_limit else [0, 1, args.lanes // 16, args.lanes]
    print(f"backend={jax.default_backend()} device={jax.devices()[0].device_kind} jax={jax.__version__}")
    steps, rolls = {}, {}
    for s in settings:
        spec = inverted_pendulum(n_tasks=4, horizon=args.steps, **caps(s))
        steps[s] = step_rows(spec.env, spec.train, args.lanes, ks, args.repeats)
        rolls[s] = rollout(spec.env, spec.train, args.lanes, args.steps, args.repeats)
    rows = []
    print(f"{'solver':>8} {'at limit':>8} {'ms/step':>8} {'max|dq|':>9} {'max|dv|':>9}")
    for s in settings:
        for k in ks:
            ms, q, v = steps[s][k]
            _, q0, v0 = steps["default"][k]
            row = {"part": "step", "solver": s, "lanes": args.lanes, "at_limit": k, "ms": ms,
                   "max_dq": float(np.abs(q - q0).max()), "max_dv": float(np.abs(v - v0).max())}
            rows.append(row)
            print(f"{s:>8} {k:>8} {ms:>8.2f} {row['max_dq']:>9.2e} {row['max_dv']:>9.2e}")
    print(f"{'solver':>8} {'ms/' + str(args.steps):>9} {'at |x|>.99':>10} {'max|dq|':>9} {'max|dv|':>9} {'ended apart':>11}")
    _, q0, v0, a0 = rolls["default"]
    for s in settings:
        ms, q, v, alive = rolls[s]
        both = alive & a0
        row = {"part": "rollout", "solver": s, "lanes": args.lanes, "steps": args.steps, "ms": ms,
               "at_limit_frac": float(np.mean(np.abs(q[..., 0])[alive] > 0.99)),
               "max_dq": float(np.abs(q - q0)[both].max()), "max_dv": float(np.abs(v - v0)[both].max()),
               "ended_apart_frac": float(np.mean(alive != a0))}
        rows.append(row)
        print(f"{s:>8} {ms:>9.1f} {row['at_limit_frac']:>10.3f} {row['max_dq']:>9.2e} {row['max_dv']:>9.2e} "
              f"{row['ended_apart_frac']:>11.4f}")
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"solver_{jax.default_backend()}.json")
    with open(path, "w") as f:
        json.dump({"backend": jax.default_backend(), "device": jax.devices()[0].device_kind,
                   "jax": jax.__version__, "rows": rows}, f, indent=1)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
