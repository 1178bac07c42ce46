"""Depth-image observations on one device: what ray casting costs inside the traced step.

For the `reacher_depth` family (same physics in both rows: MJX steps of the k-link arm with its
target on slide joints), env steps/s of a jitted, vmapped `lax.scan` of `--steps` steps with
random actions, observing every step (as a policy would), at each lane count of `--lanes`:
`observation=depth` at each image size of `--sizes` (H = W pixels; the rays are cast against
the ground, the k links and the target: 2 + k geoms) against `observation=target` (the same task
told the target: no image). rays/s = env steps/s x H x W. Timed after an ahead-of-time compile
and one warm-up call, blocking on the result; the median of `--repeats` calls. Lanes play the
family's tasks round-robin. Writes `benchmarks/results/depth_<backend>.json`.

CPU check: python benchmarks/bench_depth.py --lanes 32,128 --steps 25 --sizes 16,32 --repeats 5   (~70 s)
GPU: python benchmarks/bench_depth.py   (defaults: 1024,8192 lanes; 16x16 and 32x32 images; 50 steps)
"""

from __future__ import annotations

import argparse
import json
import os

import jax
import jax.numpy as jnp

from gensp_jax.tasks import FAMILIES
from timing import time_call  # benchmarks/ is the script's directory

RESULTS = os.path.join(os.path.dirname(__file__), "results")


def scan_program(env, steps: int):
    """`run(keys [L], tasks [L]) -> [L]` summed observations and rewards of `steps` steps per lane
    under N(0, 1) actions (the sums keep the observations computed)."""

    def episode(key, task):
        state = env.reset(key, task)

        def step(carry, k):
            s, acc = carry
            s, r, _ = env.step(k, task, s, jax.random.normal(k, (env.act_dim,)))
            return (s, acc + r + jnp.sum(env.observe(task, s))), None

        return jax.lax.scan(step, (state, jnp.zeros(())), jax.random.split(key, steps))[0][1]

    return jax.vmap(episode)


def throughput(links: int, observation: str, size: int, lanes: int, steps: int, repeats: int) -> dict:
    """One row: compile seconds, env steps/s and rays/s (0 without an image)."""
    spec = FAMILIES["reacher_depth"](n_tasks=8, links=(links,), observation=observation, width=size, height=size)
    env, family = spec.env, spec.train
    idx = jnp.arange(lanes) % family.n_tasks
    tasks = jax.tree.map(lambda p: jnp.asarray(p)[idx], family.params)
    keys = jax.random.split(jax.random.PRNGKey(0), lanes)
    timed = time_call(jax.jit(scan_program(env, steps)), keys, tasks, repeats=repeats)
    rate = lanes * steps / timed["seconds_per_call"]
    pixels = size * size if observation == "depth" else 0
    return {"links": links, "observation": observation, "image": f"{size}x{size}" if pixels else "-",
            "lanes": lanes, "steps": steps, "frame_skip": env.frame_skip, "compile_s": timed["compile_s"],
            "env_steps_per_s": rate, "rays_per_s": rate * pixels, "times_s": timed["times_s"]}


def write(rows: list, out: str, quiet: bool = False):
    os.makedirs(out, exist_ok=True)
    path = os.path.join(out, f"depth_{jax.default_backend()}.json")
    with open(path, "w") as f:
        json.dump({"backend": jax.default_backend(), "device": jax.devices()[0].device_kind,
                   "jax": jax.__version__, "rows": rows}, f, indent=1)
    if not quiet:
        print(f"wrote {path}")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--lanes", default="1024,8192")
    p.add_argument("--sizes", default="16,32", help="depth image sizes H = W, pixels (16..64)")
    p.add_argument("--links", type=int, default=2, choices=(2, 3))
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--out", default=RESULTS)
    args = p.parse_args()
    print(f"backend={jax.default_backend()} device={jax.devices()[0].device_kind} jax={jax.__version__}")
    print(f"{'observation':>11} {'image':>6} {'lanes':>6} {'compile s':>9} {'env-steps/s':>12} {'rays/s':>10} "
          f"{'vs target':>9}")
    rows = []
    for lanes in (int(n) for n in args.lanes.split(",")):
        base = throughput(args.links, "target", 16, lanes, args.steps, args.repeats)
        cases = [base] + [throughput(args.links, "depth", int(s), lanes, args.steps, args.repeats)
                          for s in args.sizes.split(",")]
        for r in cases:
            r["slowdown_vs_target"] = base["env_steps_per_s"] / r["env_steps_per_s"]
            rows.append(r)
            print(f"{r['observation']:>11} {r['image']:>6} {r['lanes']:>6} {r['compile_s']:>9.1f} "
                  f"{r['env_steps_per_s']:>12.3g} {r['rays_per_s']:>10.3g} {r['slowdown_vs_target']:>8.1f}x",
                  flush=True)
            write(rows, args.out, quiet=True)  # a run cut short keeps its rows
    write(rows, args.out)


if __name__ == "__main__":
    main()
