"""Deployment latency: one routed hybrid policy (generalist + N specialists) per size, exported
with the parity check, then timed per call at batch 1 (a control loop) and batch B:

- jax: `TaskPolicy.act` (jit, on the default backend);
- stablehlo: the deserialized `jax.export` artifact's `call` (default backend);
- onnx: onnxruntime's CPU session of the jax2onnx file (skipped if onnx/jax2onnx are absent).

    python benchmarks/bench_deploy.py --sizes 32,256 --n-tasks 8 --batch 1024

Prints a table and writes benchmarks/results/deploy_<backend>.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..")))

import jax  # noqa: E402
import numpy as np  # noqa: E402


def build_policy(width: int, n_tasks: int, seed: int):
    from omegaconf import OmegaConf

    from gensp_jax.deploy import TaskPolicy
    from gensp_jax.experiment import cli
    from gensp_jax.experiment.config import validate
    from gensp_jax.experiment.build import build

    overrides = [f"family.n_tasks={n_tasks}", f"policy.encoder=[{width}]", f"policy.head_hidden=[{width}]",
                 "policy.context=task_id", "policy.head=multihead", "run_dir=/tmp/unused"]
    exp = build(validate(OmegaConf.to_container(cli.compose(overrides), resolve=True)))
    state = jax.jit(exp.trainer.init)(jax.random.PRNGKey(seed), exp.train_family)
    return TaskPolicy.from_experiment(exp, state, use_specialist=np.arange(n_tasks) % 2 == 1)


def median_time(fn, repeats: int) -> float:
    fn()  # warm-up (compile)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench_size(width: int, n_tasks: int, batch: int, repeats: int, onnx_ok: bool) -> dict:
    from gensp_jax.deploy import export as ex
    from gensp_jax.deploy.task_policy import Context

    policy = build_policy(width, n_tasks, seed=0)
    formats = ex.FORMATS if onnx_ok else ("stablehlo",)
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        meta = ex.export_policy(policy, out, formats, platforms=(jax.export.default_export_platform(),))
        export_s = time.perf_counter() - t0
        exported, _ = ex.load_stablehlo(os.path.join(out, meta["artifacts"]["stablehlo"]["file"]))
        call = jax.jit(exported.call)
        session = ex.onnx_session(os.path.join(out, meta["artifacts"]["onnx"]["file"])) if onnx_ok else None
        onnx_bytes = os.path.getsize(os.path.join(out, meta["artifacts"]["onnx"]["file"])) if onnx_ok else None
    row = {"width": width, "n_tasks": n_tasks, "batch": batch, "export_s": export_s, "onnx_bytes": onnx_bytes,
           "parity": {f: meta["artifacts"][f]["parity"].get("max_scaled_error") for f in formats}}
    for b in (1, batch):
        inputs = ex.random_inputs(policy, jax.random.PRNGKey(b), b)
        dev = [jax.device_put(x) for x in inputs]
        ctx = Context(task_id=dev[1], descriptor=dev[2])
        row[f"jax_us_b{b}"] = 1e6 * median_time(lambda: jax.block_until_ready(policy.act(dev[0], ctx)), repeats)
        row[f"stablehlo_us_b{b}"] = 1e6 * median_time(lambda: jax.block_until_ready(call(*dev)), repeats)
        if session is not None:
            row[f"onnx_us_b{b}"] = 1e6 * median_time(lambda: ex.run_onnx(session, *inputs), repeats)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="32,256", help="hidden widths (comma-separated)")
    parser.add_argument("--n-tasks", type=int, default=8)
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    args = parser.parse_args()
    try:
        import jax2onnx  # noqa: F401
        import onnxruntime  # noqa: F401
        onnx_ok = True
    except ImportError:
        onnx_ok = False
        print("onnx/jax2onnx not installed: ONNX columns skipped")
    rows = [bench_size(int(w), args.n_tasks, args.batch, args.repeats, onnx_ok) for w in args.sizes.split(",")]
    backend, device = jax.default_backend(), jax.devices()[0].device_kind
    print(f"backend={backend} device={device} jax={jax.__version__} (latency: median us per call)")
    cols = ["width", "n_tasks", "export_s"] + [f"{k}_us_b{b}" for b in (1, args.batch)
                                               for k in ("jax", "stablehlo", "onnx") if onnx_ok or k != "onnx"]
    print(" ".join(f"{c:>16}" for c in cols))
    for r in rows:
        print(" ".join(f"{r[c]:>16.4g}" if isinstance(r[c], float) else f"{r[c]:>16}" for c in cols))
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"deploy_{backend}.json")
    with open(path, "w") as f:
        json.dump({"backend": backend, "device": device, "jax": jax.__version__, "host": platform.node(),
                   "cpu_count": os.cpu_count(), "rows": rows}, f, indent=1)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
