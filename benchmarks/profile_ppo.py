"""Where one PPO update's time goes on this device: timed parts and a device-kernel profile.

The setting of `bench_mjx.py`'s PPO table (a brax-adapter family, N tasks, `--lanes` parallel
episodes of `--horizon` steps: half to the generalist, half split over N specialists). Each
row is one jitted program, timed as the median of `--repeats` calls after a warm-up. A rollout
row's program returns the whole `Rollout` (trajectory, last values, carry): returning only its
returns would let XLA drop the critic and the trajectory's writes as dead code (on this CPU,
N=4 and 64 lanes, `pop rollout` compiled to 40 dot and custom-call ops instead of 125).

  raw         the env alone over all lanes: a vmapped scan of `horizon` steps, random actions;
              it returns the rewards only, so XLA drops what no later reward reads (the
              adapter's freeze of most state leaves: `loop_ops.py`)
  raw states  the same returning the end states too, as a rollout that carries them must
  reset       the env's reset of all lanes (the physics of restarting their episodes; its
              env-steps/s column counts lanes reset): against raw / horizon, a step of them
  collect     our rollout over all lanes: policy, critic, sampling, obs normalization, env
  gen         one PPO update of the generalist alone (lanes / 2)
  gen 1 step  the same with epochs = minibatches = 1: its rollout plus one gradient step
  spec        one PPO update of the N vmapped specialists (lanes / 2N each)
  population  one update of both, as `bench_mjx.py` times it
  pop rollout the rollout of that update alone (`population.collect_together`: both populations'
              policies, one env step over all lanes per time step); population - pop rollout
              is the learning
  learn together / learn apart
              that update's learning alone, from one recorded joint rollout: both
              populations' minibatch steps in one loop (`population.learn_together`, what the
              population update runs), or the generalist's `learn` then the specialists'
              (timed last, after any trained rows)
  replay      the env alone on the states our policy visits: one whole episode of every lane
              is played with the generalist's policy (not timed), keeping each step's env state,
              action and keys; the timed program is a scan of `horizon` env steps, each from the
              recorded states of that step (no policy, no learning). It is the physics cost of
              the state distribution that training sees, which `raw`'s random actions need not be.

`--train-to R`: after those rows, the population trains (chunks of 5 updates, at most
`--train-budget` s) until the generalist's training return reaches R; then `collect`,
`replay`, `population` and `pop rollout` are timed again at the trained state (rows "... trained").

`--profile DIR`: a jax.profiler trace of one population update, then a table of device time
per kernel name (top 20), the device-busy fraction of the traced span and the kernel count.

  python benchmarks/profile_ppo.py --lanes 4096 --n-tasks 16 --profile $OUT/trace
  CPU check: python benchmarks/profile_ppo.py --lanes 64 --n-tasks 2 --horizon 20 --repeats 1
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from bench_mjx import POLICY, ppo_config, solver_kwargs  # the same network and PPO settings as bench_mjx
from gensp_jax import make_chunk, make_population, vmap_trainer
from gensp_jax.population import collect_together, learn_together
from gensp_jax.sharding import no_sharding
from gensp_jax.tasks import FAMILIES
from gensp_jax.train.ppo import Collector, make_networks, make_ppo, split_keys
from gensp_jax.train.rollout import lane_groups


def timed(fn, args, repeats: int) -> tuple[float, float]:
    """(compile s, median s per call) of `jax.jit(fn)(*args)`, always on the same arguments."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    return compile_s, median_time(compiled, args, repeats)


def median_time(compiled, args, repeats: int) -> float:
    """Median s per call of the compiled program on `args`, after one warm-up call."""
    out = jax.block_until_ready(compiled(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    del out
    return statistics.median(times)


def record(collector: Collector, params, aux, family, key):
    """One whole episode of every lane under the policy `params`: (the lanes' Lanes, the env
    state before each step `[T, L, ...]`, the env action `[T, L, A]`, the env keys `[T, L]`)."""
    (g,) = lane_groups(collector.env, family, collector.episodes)
    seg = collector.open((g,), family, key, None)
    (lanes,), (state0,) = seg.lanes, seg.states

    def step(state, inputs):
        key_t, t = inputs
        raw_obs = jax.vmap(g.env.observe)(lanes.lane, state)
        act = collector.decide(g, 1, no_sharding, params, aux, lanes, raw_obs, key_t, t)
        u = collector.dist.postprocess(act.u)
        nxt, _, _ = jax.vmap(g.env.step)(act.env_keys, lanes.lane, state, u)
        return nxt, (state, u, act.env_keys)

    _, (states, actions, keys) = jax.lax.scan(step, state0, collector.step_inputs(seg.key_steps, seg.t0))
    return lanes, states, actions, keys


def replay(env, lanes, states, actions, keys):
    """`horizon` vmapped env steps, step t from the recorded `states[t]` with `actions[t]`: the
    sum of the rewards (so that no step is dead code)."""
    def step(total, x):
        state, u, k = x
        _, reward, _ = jax.vmap(env.step)(k, lanes.lane, state, u)
        return total + jnp.sum(reward), None

    return jax.lax.scan(step, jnp.zeros(()), (states, actions, keys))[0]


def replay_part(collector: Collector, params, aux, family, key):
    """`replay`'s (fn, args, env steps) for the states that `params`' policy visits."""
    recorded = jax.block_until_ready(jax.jit(record, static_argnums=0)(collector, params, aux, family, key))
    return (lambda *r: replay(collector.env, *r)), recorded, collector.episodes * collector.env.horizon


def parts(spec, lanes: int, n: int, epochs: int, minibatches: int, unroll_length: int = 0):
    """(the population trainer, a function of a population state that gives the rows to time
    again at its parameters, the rows): each row name -> (fn, args, env steps per call), or a
    function that makes it (`replay` records its episodes first)."""
    env, fam, key = spec.env, spec.train, jax.random.PRNGKey(0)
    cfg = ppo_config(epochs, minibatches, 1000, unroll_length)
    per_task = lanes // (2 * n)
    T = env.horizon

    tasks = jax.tree.map(lambda p: jnp.asarray(p)[jnp.arange(lanes) % n], fam.params)  # raw's and reset's

    def raw(key, keep_states: bool = False):
        def episode(k, task):
            def step(s, k):
                s, r, _ = env.step(k, task, s, jax.random.normal(k, (env.act_dim,)))
                return s, r
            end, rewards = jax.lax.scan(step, env.reset(k, task), jax.random.split(k, T))
            return (end, jnp.sum(rewards)) if keep_states else jnp.sum(rewards)

        return jax.vmap(episode)(jax.random.split(key, lanes), tasks)

    def reset(key):
        return jax.vmap(env.reset)(jax.random.split(key, lanes), tasks)

    _, apply, dist = make_networks(POLICY, env, n, False, cfg)
    gen_half = make_ppo(cfg, env, POLICY, n, n * per_task)
    state = gen_half.init(key, fam)
    collector = Collector(env, apply, dist, lanes, cfg)
    carry = collector.fresh(fam, key) if unroll_length else None
    L = collector.length  # steps per lane per update
    one_step = make_ppo(ppo_config(1, 1, 1000, unroll_length), env, POLICY, n, n * per_task)
    spec_one = make_ppo(cfg, env, POLICY, n, per_task, specialist=True)
    specs = vmap_trainer(spec_one)
    spec_state = specs.init(jax.random.split(key, n), fam.singletons())
    pop = make_population(gen_half, spec_one)
    pop_state = pop.init(key, fam)
    whole = Collector(env, apply, dist, lanes, ppo_config(epochs, minibatches, 1000))

    def pop_rollout(pop_state, fam):
        """Both populations' rollout of `pop.update(pop_state, fam)`: their `Rollout`s."""
        gen, specs = pop_state.generalist, pop_state.specialists
        return collect_together(gen_half.parts.collector, spec_one.parts.collector, gen, specs, fam,
                                split_keys(gen)[1], jax.vmap(split_keys)(specs)[:, 1])

    def learn_part(together: bool):
        """`learn together` / `learn apart`'s (fn, args, env steps), on one recorded joint rollout."""
        gen, specs = pop_state.generalist, pop_state.specialists
        keys_g, keys_s = split_keys(gen), jax.vmap(split_keys)(specs)
        collected = jax.block_until_ready(jax.jit(lambda g, s, f: collect_together(
            gen_half.parts.collector, spec_one.parts.collector, g, s, f, keys_g[1], keys_s[:, 1]))(gen, specs, fam))

        def learn(g, s, f, cg, cs):
            if together:
                return learn_together(gen_half.parts.learning, spec_one.parts.learning, g, s, f, cg, cs,
                                      keys_g, keys_s)
            return (gen_half.parts.learning.learn(g, f, cg, keys_g),
                    jax.vmap(spec_one.parts.learning.learn)(s, f.singletons(), cs, keys_s))
        return learn, (gen, specs, fam, *collected), 2 * n * per_task * L

    def at(pop_state):
        gen = pop_state.generalist
        return {"collect": (collector.collect,
                            (gen.params, gen.aux, fam, key, None if carry is None else widen(gen.rollout)), lanes * L),
                "replay": lambda: replay_part(whole, gen.params, gen.aux, fam, key),
                "population": (pop.update, (pop_state, fam), 2 * n * per_task * L),
                "pop rollout": (pop_rollout, (pop_state, fam), 2 * n * per_task * L)}

    def widen(rollout):
        """The trained generalist's carry has its own lanes; the collect row plays `lanes`."""
        return carry if rollout is None else jax.tree.map(
            lambda x: jnp.concatenate([x, x]) if jnp.ndim(x) else x, rollout)

    return pop, at, {
        "raw": (raw, (key,), lanes * T),
        "raw states": (lambda k: raw(k, keep_states=True), (key,), lanes * T),
        "reset": (reset, (key,), lanes),
        "collect": (collector.collect,
                    (state.params, state.aux, fam, key, carry), lanes * L),
        "gen": (gen_half.update, (state, fam), n * per_task * L),
        "gen 1 step": (one_step.update, (one_step.init(key, fam), fam), n * per_task * L),
        "spec": (specs.update, (spec_state, fam.singletons()), n * per_task * L),
        "population": (pop.update, (pop_state, fam), 2 * n * per_task * L),
        "pop rollout": (pop_rollout, (pop_state, fam), 2 * n * per_task * L),
        "replay": lambda: replay_part(whole, state.params, state.aux, fam, key),
        "learn together": lambda: learn_part(True),
        "learn apart": lambda: learn_part(False),
    }


def train_to(pop, state, family, threshold: float, budget: float, updates: int = 5) -> dict:
    """Chunks of `updates` population updates until the generalist's training return reaches
    `threshold` or `budget` seconds pass: {state, return, updates, s}."""
    chunk = jax.jit(make_chunk(pop, updates))
    t0, done, ret = time.perf_counter(), 0, float("nan")
    while time.perf_counter() - t0 < budget:
        state, metrics = chunk(state, family)
        done, ret = done + updates, float(np.asarray(metrics["generalist"]["mean_return"])[-1])
        if ret >= threshold:
            break
    return {"state": state, "return": ret, "updates": done, "s": time.perf_counter() - t0}


def kernel_table(trace_dir: str, top: int = 20) -> dict:
    """Device kernels of the newest perfetto trace under `trace_dir`: time per name, busy span."""
    files = sorted(glob.glob(os.path.join(trace_dir, "**", "perfetto_trace.json.gz"), recursive=True),
                   key=os.path.getmtime)
    if not files:
        return {"error": "no perfetto_trace.json.gz written"}
    with gzip.open(files[-1], "rt") as f:
        trace = json.load(f)
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    names = {e["pid"]: e.get("args", {}).get("name", "") for e in events
             if e.get("ph") == "M" and e.get("name") == "process_name"}
    device = {pid for pid, name in names.items() if "GPU" in name or "TPU" in name}
    kernels = [e for e in events if e.get("ph") == "X" and e.get("pid") in device and "dur" in e]
    if not kernels:
        return {"error": f"no device events (processes: {sorted(set(names.values()))[:6]})"}
    per_name = collections.Counter()
    count = collections.Counter()
    for e in kernels:
        per_name[e["name"]] += e["dur"]
        count[e["name"]] += 1
    spans = sorted((e["ts"], e["ts"] + e["dur"]) for e in kernels)
    busy, (lo, hi) = 0.0, spans[0]
    for a, b in spans[1:]:
        if a > hi:
            busy, lo, hi = busy + hi - lo, a, b
        else:
            hi = max(hi, b)
    busy += hi - lo
    wall = spans[-1][1] - spans[0][0]
    return {"kernels": len(kernels), "busy_us": busy, "span_us": wall,
            "top": [(name, us, count[name]) for name, us in per_name.most_common(top)]}


def setting_arguments(p: argparse.ArgumentParser, minibatches: int, unroll_length: int):
    """The PPO setting's arguments (bench_mjx's: a family, N tasks, lanes split half to the
    generalist, half over the N specialists), with these defaults; and --out."""
    p.add_argument("--env", default="inverted_pendulum")
    p.add_argument("--n-tasks", type=int, default=16)
    p.add_argument("--lanes", type=int, default=4096)
    p.add_argument("--horizon", type=int, default=200)
    p.add_argument("--epochs", type=int, default=4)
    p.add_argument("--minibatches", type=int, default=minibatches, help="per update")
    p.add_argument("--unroll-length", type=int, default=unroll_length,
                   help="steps per lane per update (0: whole episodes); raw stays whole episodes")
    p.add_argument("--solver", default="", help="I,LS: the env's MJX solver caps (default: the model's own)")
    p.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))


def setting_family(args):
    """The setting's `FamilySpec` from `setting_arguments`' values."""
    return FAMILIES[args.env](n_tasks=args.n_tasks, horizon=args.horizon, gamma=1.0,
                              **solver_kwargs(args.env, args.solver))


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    setting_arguments(p, minibatches=80, unroll_length=0)  # bench_mjx's defaults for ours (docs/results.md's tables: 8, 20)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--only", default="", help="comma list of rows to run (default: all)")
    p.add_argument("--train-to", type=float, default=0.0,
                   help="train to this generalist return, then time collect, replay, population and pop rollout again")
    p.add_argument("--train-budget", type=float, default=60.0, help="seconds of training at most")
    p.add_argument("--profile", default="", help="trace one population update into this directory")
    args = p.parse_args()
    print(f"backend={jax.default_backend()} device={jax.devices()[0].device_kind} jax={jax.__version__}")
    spec = setting_family(args)
    pop, at, table = parts(spec, args.lanes, args.n_tasks, args.epochs, args.minibatches, args.unroll_length)
    only = set(filter(None, args.only.split(","))) or set(table)
    rows = []
    print(f"{'part':>20} {'compile s':>9} {'ms/call':>9} {'env-steps/s':>12}", flush=True)

    def run_rows(table, suffix=""):
        for name, entry in table.items():
            if name not in only:
                continue
            fn, fargs, steps = entry() if callable(entry) else entry
            compile_s, t = timed(fn, fargs, args.repeats)
            rows.append({"part": name + suffix, "compile_s": compile_s, "s_per_call": t, "env_steps": steps,
                         "env_steps_per_s": steps / t})
            print(f"{name + suffix:>20} {compile_s:>9.1f} {1e3 * t:>9.1f} {steps / t:>12.3g}", flush=True)

    learning = {k: v for k, v in table.items() if k.startswith("learn")}  # last: a run cut short keeps the rest
    run_rows({k: v for k, v in table.items() if k not in learning})
    trained = None
    if args.train_to:
        trained = train_to(pop, table["population"][1][0], spec.train, args.train_to, args.train_budget)
        print(f"trained: return {trained['return']:.1f} after {trained['updates']} updates, {trained['s']:.1f} s",
              flush=True)
        run_rows(at(trained.pop("state")), " trained")
    run_rows(learning)
    result = {"backend": jax.default_backend(), "device": jax.devices()[0].device_kind, "args": vars(args),
              "rows": rows, "trained": trained}
    if args.profile:
        fn, fargs, _ = table["population"]
        compiled = jax.jit(fn).lower(*fargs).compile()
        jax.block_until_ready(compiled(*fargs))
        with jax.profiler.trace(args.profile, create_perfetto_trace=True):
            jax.block_until_ready(compiled(*fargs))
        kt = kernel_table(args.profile)
        result["profile"] = kt
        if "error" in kt:
            print("profile:", kt["error"])
        else:
            print(f"profile: {kt['kernels']} kernels, device busy {kt['busy_us'] / 1e3:.1f} of "
                  f"{kt['span_us'] / 1e3:.1f} ms")
            for name, us, c in kt["top"]:
                print(f"{us / 1e3:>9.2f} ms {c:>7} x  {name[:90]}")
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"profile_ppo_{jax.default_backend()}.json")
    with open(path, "w") as f:
        json.dump(result, f, indent=1)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
