"""MJX families on one device: raw step throughput, our PPO against brax's PPO, time to a return.

Three tables in one call (each also in `benchmarks/results/mjx_*_<backend>.json`):
1. raw: env steps/s of each family's jitted, vmapped `lax.scan` of `--steps` steps with random
   actions at each lane count of `--lanes` (physics steps/s = env steps/s x frame_skip).
2. ppo: our PPO (generalist + N vmapped specialists in one program, N = `--n-tasks`) on the brax
   adapter's family of `--ppo-env` against `brax.training.agents.ppo.train` on the same brax env
   with the same number of parallel envs (our lanes, both populations), episode length and
   minibatch size in samples. By default ours also plays `--unroll` steps of each lane per
   update, bootstrapped, like brax (`--ours-unroll`; 0: whole episodes, then ours takes
   horizon / unroll times brax's minibatches per update: 80 at the defaults).
   env-steps/s for ours: the median timed jitted chunk after an ahead-of-time compile; for
   brax: the median rate between consecutive progress callbacks (steady state: the first
   intervals hold the compile of its training step; each holds one of its evals).
3. threshold: env steps, and wall-clock seconds from the first timed chunk / brax's first
   progress call (brax's includes its training compile), until the generalist's training
   return (undiscounted: the family runs with gamma 1) / brax's eval return first reaches
   `--threshold`.

brax's trainers call `jax.device_put_replicated`, removed in jax 0.10 (google/brax#671):
`brax_shim()` re-adds it through `jax.device_put` with a `NamedSharding`.

CPU check: python benchmarks/bench_mjx.py --lanes 64 --steps 20 --families pendulum --n-tasks 2 \
  --ppo-lanes 64 --ppo-updates 2 --brax-timesteps 20000
GPU: python benchmarks/bench_mjx.py   (defaults: 4096,32768 lanes; N=16; inverted_pendulum)
"""

from __future__ import annotations

import argparse
import inspect
import json
import os
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from gensp_jax import PolicyConfig, make_chunk, make_population
from gensp_jax.tasks import FAMILIES
from gensp_jax.tasks.embodiment import task_slice
from gensp_jax.train.rollout import lane_groups, lane_tasks
from gensp_jax.train.ppo import PPOConfig, make_ppo
from timing import time_call  # benchmarks/ is the script's directory

RESULTS = os.path.join(os.path.dirname(__file__), "results")


def solver_kwargs(name: str, solver: str) -> dict:
    """`--solver I,LS` as the family's MJX solver caps (brax-adapter families; our own models
    run without constraints, so they take none): {} when unset or not taken."""
    if not solver or "solver_iterations" not in inspect.signature(FAMILIES[name]).parameters:
        return {}
    iterations, ls = (int(v) for v in solver.split(","))
    return {"solver_iterations": iterations, "ls_iterations": ls}


def raw_throughput(name: str, lanes: int, steps: int, repeats: int, solver: str = "") -> dict:
    """A family of several embodiments (`reacher_multi`) steps each arm's lanes as its own batch."""
    spec = FAMILIES[name](n_tasks=8, **solver_kwargs(name, solver))
    env, family = spec.env, spec.train
    groups = lane_groups(env, family, lanes)

    def run(keys, tasks):
        def one(env_g):
            def episode(key, task):
                state = env_g.reset(key, task)

                def step(s, k):
                    s, r, _ = env_g.step(k, task, s, jax.random.normal(k, (env_g.act_dim,)))
                    return s, r

                return jnp.sum(jax.lax.scan(step, state, jax.random.split(key, steps))[1])
            return episode

        return jnp.concatenate([jax.vmap(one(g.env))(keys[g.lane_start:g.lane_stop],
                                                     task_slice(tasks, g.lane_start, g.lane_stop)) for g in groups])

    idx = lane_tasks(jax.random.PRNGKey(0), family, lanes, "stratified", env)
    tasks = jax.tree.map(lambda p: jnp.asarray(p)[idx], family.params)
    keys = jax.random.split(jax.random.PRNGKey(0), lanes)
    timed = time_call(jax.jit(run), keys, tasks, repeats=repeats)
    t = timed["seconds_per_call"]
    frame_skip = getattr(getattr(groups[0].env, "inner", groups[0].env), "frame_skip", 1)
    return {"family": name, "lanes": lanes, "steps": steps, "solver": solver_kwargs(name, solver),
            "compile_s": timed["compile_s"],
            "env_steps_per_s": lanes * steps / t, "physics_steps_per_s": lanes * steps * frame_skip / t}


def ours_unroll(args) -> int:
    """Steps per lane per update of ours: `--ours-unroll`, default brax's `--unroll`; 0: whole
    episodes."""
    return args.unroll if args.ours_unroll is None else args.ours_unroll


def ours_minibatches(args) -> int:
    """As many minibatches as give brax's minibatch size (`lanes / minibatches` envs x `unroll`
    steps), unless `--ours-minibatches` is set."""
    steps = ours_unroll(args) or args.horizon
    return args.ours_minibatches or steps * args.minibatches // args.unroll


# Our PPO's network and settings here (and in profile_ppo.py).
POLICY = PolicyConfig(context="descriptor", context_hidden=(32,), context_dim=16, head_hidden=(64, 64))


def ppo_config(epochs: int, minibatches: int, updates: int, unroll_length: int = 0) -> PPOConfig:
    return PPOConfig(updates=updates, unroll_length=unroll_length, epochs=epochs, minibatches=minibatches, lr=3e-4,
                     normalize_obs=True, lr_schedule="constant")


def ours(args, spec) -> dict:
    """Our PPO: throughput of timed chunks, then chunks until the threshold (or the budget)."""
    env, fam, n = spec.env, spec.train, spec.train.n_tasks
    per_task = args.ppo_lanes // (2 * n)  # half the lanes to the generalist, half to the specialists
    cfg = ppo_config(args.epochs, ours_minibatches(args), args.ppo_updates * 1000, ours_unroll(args))
    pop = make_population(make_ppo(cfg, env, POLICY, n, n * per_task),
                          make_ppo(cfg, env, POLICY, n, per_task, specialist=True))
    state = jax.jit(pop.init)(jax.random.PRNGKey(args.seed), fam)
    t0 = time.perf_counter()
    chunk = jax.jit(make_chunk(pop, args.ppo_updates), donate_argnums=0).lower(state, fam).compile()
    compile_s = time.perf_counter() - t0
    steps_per_call = args.ppo_updates * 2 * n * per_task * (cfg.unroll_length or env.horizon)
    t_start, times, reached, curve = time.perf_counter(), [], None, []
    while time.perf_counter() - t_start < args.time_budget:
        t0 = time.perf_counter()
        state, metrics = chunk(state, fam)
        ret = float(np.asarray(metrics["generalist"]["mean_return"])[-1])
        times.append(time.perf_counter() - t0)
        curve.append((len(times) * steps_per_call, time.perf_counter() - t_start, ret))
        if reached is None and ret >= args.threshold:
            reached = time.perf_counter() - t_start
            if len(times) >= 3:
                break
    t = statistics.median(times[1:] or times)
    steps = next((s for s, _, r in curve if r >= args.threshold), None)
    return {"trainer": "ours (gen + spec)", "lanes": 2 * n * per_task, "n_tasks": n, "compile_s": compile_s,
            "unroll_length": cfg.unroll_length, "minibatches": cfg.minibatches,
            "env_steps_per_s": steps_per_call / t, "time_to_threshold_s": reached, "steps_to_threshold": steps,
            "curve": curve}


def brax_shim():
    """Re-add `jax.device_put_replicated` (removed in jax 0.10) for brax's trainers."""
    if hasattr(jax, "device_put_replicated"):
        return
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    def device_put_replicated(x, devices):
        sharding = NamedSharding(Mesh(np.asarray(devices), ("d",)), PartitionSpec("d"))
        return jax.tree.map(lambda a: jax.device_put(jnp.stack([jnp.asarray(a)] * len(devices)), sharding), x)

    jax.device_put_replicated = device_put_replicated


def brax_ppo(args, name: str, horizon: int) -> dict:
    brax_shim()
    import contextlib
    import io

    from gensp_jax.tasks.mjx.brax_adapter import brax_env

    with contextlib.redirect_stdout(io.StringIO()):
        from brax.training.agents.ppo import train as ppo
    caps = solver_kwargs(name, args.solver)
    env = brax_env(name, caps.get("solver_iterations"), caps.get("ls_iterations"))
    marks = []

    def progress(step, metrics):
        marks.append((int(step), time.perf_counter(), float(metrics.get("eval/episode_reward", np.nan))))

    lanes = args.ppo_lanes
    t0 = time.perf_counter()
    ppo.train(environment=env, num_timesteps=args.brax_timesteps, episode_length=horizon, num_envs=lanes,
              batch_size=lanes // args.minibatches, num_minibatches=args.minibatches, unroll_length=args.unroll,
              num_updates_per_batch=args.epochs, learning_rate=3e-4, discounting=0.99, normalize_observations=True,
              num_evals=args.brax_evals, num_eval_envs=128, seed=args.seed, progress_fn=progress)
    total = time.perf_counter() - t0
    (s0, t_first, _), (s1, t_last, _) = marks[0], marks[-1]
    # Steady state: the median rate between consecutive progress calls. The first intervals also
    # hold the compile of brax's training step (its first call comes after the first eval).
    rates = [(b[0] - a[0]) / max(b[1] - a[1], 1e-9) for a, b in zip(marks, marks[1:])]
    reached = next(((s, t - t_first) for s, t, r in marks if r >= args.threshold), (None, None))
    return {"trainer": "brax ppo", "lanes": lanes, "n_tasks": 1, "compile_s": marks[1][1] - t0 if len(marks) > 1 else None,
            "env_steps_per_s": statistics.median(rates), "env_steps_per_s_incl_compile": (s1 - s0) / max(t_last - t_first, 1e-9),
            "time_to_threshold_s": reached[1], "steps_to_threshold": reached[0],
            "total_s": total, "curve": [(s, t - t_first, r) for s, t, r in marks]}


def write(name: str, payload: dict, out: str, quiet: bool = False):
    os.makedirs(out, exist_ok=True)
    path = os.path.join(out, f"mjx_{name}_{jax.default_backend()}.json")
    with open(path, "w") as f:
        json.dump({"backend": jax.default_backend(), "device": jax.devices()[0].device_kind,
                   "jax": jax.__version__, **payload}, f, indent=1)
    if not quiet:
        print(f"wrote {path}")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--families", default="pendulum,cartpole,reacher,reacher_multi,hopper")
    p.add_argument("--lanes", default="4096,32768")
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--ppo-env", default="inverted_pendulum", help="a brax env registered in FAMILIES")
    p.add_argument("--n-tasks", type=int, default=16)
    p.add_argument("--ppo-lanes", type=int, default=4096, help="parallel episodes per update, both populations")
    p.add_argument("--horizon", type=int, default=200)
    p.add_argument("--ppo-updates", type=int, default=5, help="updates per timed chunk")
    p.add_argument("--epochs", type=int, default=4)
    p.add_argument("--minibatches", type=int, default=8, help="brax's num_minibatches")
    p.add_argument("--ours-minibatches", type=int, default=0,
                   help="ours; 0: brax's minibatch size in samples (steps per lane x minibatches / unroll)")
    p.add_argument("--ours-unroll", type=int, default=None,
                   help="ours' steps per lane per update (default: --unroll; 0: whole episodes)")
    p.add_argument("--unroll", type=int, default=20, help="brax's unroll_length")
    p.add_argument("--threshold", type=float, default=150.0)
    p.add_argument("--seed", type=int, default=0, help="the PRNG seed of ours' and brax's training")
    p.add_argument("--time-budget", type=float, default=90.0, help="seconds of our training for the threshold")
    p.add_argument("--brax-timesteps", type=int, default=5_000_000)
    p.add_argument("--brax-evals", type=int, default=10)
    p.add_argument("--solver", default="", help="I,LS: MJX solver caps of brax-adapter families, for raw, ours and "
                   "brax alike (default: the model's own, 100,50)")
    p.add_argument("--skip", default="", help="comma list of parts to skip: raw,ours,brax")
    p.add_argument("--out", default=RESULTS)
    args = p.parse_args()
    skip = set(filter(None, args.skip.split(",")))
    print(f"backend={jax.default_backend()} device={jax.devices()[0].device_kind} jax={jax.__version__}")
    if "raw" not in skip:
        rows = []
        print(f"{'family':>18} {'lanes':>6} {'compile s':>9} {'env-steps/s':>12} {'phys-steps/s':>12}")
        for f in args.families.split(","):
            for n in args.lanes.split(","):
                r = raw_throughput(f, int(n), args.steps, args.repeats, args.solver)
                rows.append(r)
                print(f"{r['family']:>18} {r['lanes']:>6} {r['compile_s']:>9.1f} {r['env_steps_per_s']:>12.3g} "
                      f"{r['physics_steps_per_s']:>12.3g}", flush=True)
                write("raw", {"rows": rows}, args.out, quiet=True)  # a run cut short keeps its rows
        write("raw", {"rows": rows}, args.out)
    rows = []
    ppo_payload = lambda rows: {"ppo_env": args.ppo_env, "horizon": args.horizon, "threshold": args.threshold,
                                "seed": args.seed, "solver": solver_kwargs(args.ppo_env, args.solver), "rows": rows}
    if "ours" not in skip:
        spec = FAMILIES[args.ppo_env](n_tasks=args.n_tasks, horizon=args.horizon, gamma=1.0,
                                      **solver_kwargs(args.ppo_env, args.solver))
        rows.append(ours(args, spec))
        write("ppo", ppo_payload(rows), args.out, quiet=True)  # kept if brax's run is cut short
    if "brax" not in skip:
        rows.append(brax_ppo(args, args.ppo_env, args.horizon))
    if rows:
        print(f"{'trainer':>18} {'lanes':>6} {'N':>3} {'compile s':>9} {'env-steps/s':>12} "
              f"{'t->' + str(args.threshold):>11} {'steps->':>9}")
        for r in rows:
            t, n_steps = r["time_to_threshold_s"], r["steps_to_threshold"]
            print(f"{r['trainer']:>18} {r['lanes']:>6} {r['n_tasks']:>3} {r['compile_s'] or 0:>9.1f} "
                  f"{r['env_steps_per_s']:>12.3g} {('%.1f s' % t) if t is not None else 'not reached':>11} "
                  f"{('%.3g' % n_steps) if n_steps is not None else '-':>9}")
        write("ppo", ppo_payload(rows), args.out)


if __name__ == "__main__":
    main()
