"""The vmapped sweep path against the same points run one after another.

Runs `gensp-sweep experiment=sweep_scalar_bc` (behavior cloning on the lab's family at a fixed
total budget of `--demos-total` demonstrations, N in `--n-tasks`, `--seeds` seeds) twice in
fresh directories: `--path auto` (the points share one compiled program) and `--path
sequential` (`train` per point, the Hydra-multirun equivalent without process start-up).
Both do the same work per point: record the demonstrations, train, evaluate the training and
the held-out tasks, checkpoint, write the run directory. JAX's persistent compilation cache is
off for both (every compile counted). Prints a table and writes
`benchmarks/results/sweep_<backend>.json`. Usage (from the repository root):

    python benchmarks/bench_sweep.py                       # the issue's sweep: 7 N x 3 seeds
    python benchmarks/bench_sweep.py --n-tasks 1,2,4 --seeds 2 --updates 50   # quick check
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..")))

import jax  # noqa: E402

from gensp_jax.experiment import sweep  # noqa: E402


def run_path(path: str, overrides: list[str], root: str) -> dict:
    sweep_dir = os.path.join(root, path)
    shutil.rmtree(sweep_dir, ignore_errors=True)
    lines = []
    t0 = time.perf_counter()
    summary = sweep.run_sweep(sweep_dir, overrides, path=path, log=lines.append, report=False)
    wall = time.perf_counter() - t0
    assert summary["status"] == "finished", summary
    regrets = {}
    for g in summary["groups"]:
        for name in g["points"]:
            with open(os.path.join(sweep_dir, name, "report.json")) as f:
                r = json.load(f)
            regrets[name] = {p: r["populations"][p]["regret"] for p in ("generalist", "specialists")}
    return {"path": path, "plan": summary["path"], "programs": len(summary["groups"]),
            "points": summary["n_points"], "wall_s": wall, "regrets": regrets,
            "phases": [x.strip() for x in lines if x.strip().startswith("group") and " point(s) in " in x]}


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n-tasks", default="1,2,4,8,16,32,64")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--updates", type=int, default=500)
    parser.add_argument("--demos-total", type=int, default=64)
    parser.add_argument("--eval-episodes", type=int, default=512)
    parser.add_argument("--paths", default="auto,sequential")
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    args = parser.parse_args()
    chunk = 100 if args.updates % 100 == 0 else args.updates
    overrides = ["experiment=sweep_scalar_bc", f"family.n_tasks={args.n_tasks}",
                 f"seed={','.join(str(s) for s in range(args.seeds))}", f"trainer.updates={args.updates}",
                 f"trainer.demos_total={args.demos_total}", f"eval.episodes={args.eval_episodes}",
                 f"run.chunk_updates={chunk}", "run.compilation_cache=null"]
    root = tempfile.mkdtemp(prefix="bench_sweep_")
    rows = [run_path(p, overrides, root) for p in args.paths.split(",")]
    shutil.rmtree(root, ignore_errors=True)
    by = {r["path"]: r for r in rows}
    backend, device = jax.default_backend(), jax.devices()[0].device_kind
    print(f"backend={backend} device={device} jax={jax.__version__}")
    print(f"{'path':>11} {'points':>6} {'programs':>8} {'wall s':>8} {'s/point':>8} {'speedup':>8}")
    base = by.get("sequential", rows[-1])["wall_s"]
    for r in rows:
        r["speedup_vs_sequential"] = base / r["wall_s"]
        print(f"{r['path']:>11} {r['points']:>6} {r['programs']:>8} {r['wall_s']:>8.1f} "
              f"{r['wall_s'] / r['points']:>8.2f} {r['speedup_vs_sequential']:>7.1f}x")
    for r in rows:
        print(f"  {r['path']}: {r['plan']}")
        for line in r["phases"]:
            print(f"    {line}")
    if "auto" in by and "sequential" in by:
        diff = max(abs(by["auto"]["regrets"][n][p] - by["sequential"]["regrets"][n][p])
                   / max(abs(by["sequential"]["regrets"][n][p]), 1e-12)
                   for n in by["auto"]["regrets"] for p in ("generalist", "specialists"))
        print(f"largest relative difference of a point's regret between the two paths: {diff:.2e}")
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"sweep_{backend}.json")
    with open(path, "w") as f:
        json.dump({"backend": backend, "device": device, "jax": jax.__version__, "host": platform.node(),
                   "cpu_count": os.cpu_count(), "overrides": overrides, "rows": rows}, f, indent=1)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
