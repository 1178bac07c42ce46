"""`gensp-export RUN_DIR --format onnx|stablehlo|all`: a run's policy as files that run outside
Python, each checked against the JAX policy at export time.

- ONNX through jax2onnx (a maintained JAX -> ONNX converter), run back through onnxruntime on
  random inputs before the file is written; `metadata_props["gensp_jax"]` holds the layout.
- StableHLO: a serialized `jax.export` artifact (lowered for cpu and cuda by default), run back
  through `jax.export.deserialize(...).call` the same way.

Both graphs take `obs [B, obs_dim] float32`, `task_id [B] int32`, `descriptor [B, C] float32`
(raw values: the descriptor's standardization and PPO's observation normalization are inside)
and return `action [B, act_dim] float32` (`[B] int32` for discrete actions); B is symbolic. A
`policy_<kind>.json` beside them records the layout, normalization constants, routing and the
parity check (max error against JAX, the tolerance, the inputs' sizes).

jax2onnx is installed without its declared dependencies (`pip install --no-deps
jax2onnx==0.17.1`): its metadata pins orbax-checkpoint<0.11.37, which conflicts with ours, while
at run time it needs only onnx, onnx-ir and onnxruntime (our `export` extra).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

from gensp_jax.deploy.task_policy import POLICIES, TaskPolicy
from gensp_jax.experiment.config import ConfigError

FORMATS = ("onnx", "stablehlo")
INPUT_NAMES = ("obs", "task_id", "descriptor")
OUTPUT_NAMES = ("action",)
DEFAULT_OPSET = 21
DEFAULT_PLATFORMS = ("cpu", "cuda")
TOLERANCE = 1e-5
EXIT_PARITY = 4


class ParityError(RuntimeError):
    """An exported graph disagrees with the JAX policy beyond the tolerance."""


def policy_fn(policy: TaskPolicy, gather: bool = True):
    """`(obs [B, obs_dim], task_id [B], descriptor [B, C]) -> action`: the policy's arrays become
    constants of the exported graph (`gather`: see `TaskPolicy.apply`)."""
    return lambda obs, task_id, descriptor: policy.apply(obs, task_id, descriptor, gather)


def random_inputs(policy: TaskPolicy, key: jax.Array, batch: int) -> tuple[np.ndarray, ...]:
    """Random float32 observations N(0, 2^2), task ids uniform over the tasks, and descriptors
    spread like the family's (loc + scale * N(0, 1))."""
    k_obs, k_tid, k_desc = jax.random.split(key, 3)
    lay = policy.layout
    c = policy.train_descriptor.shape[1]
    obs = 2.0 * jax.random.normal(k_obs, (batch, lay.obs_dim))
    tid = jax.random.randint(k_tid, (batch,), 0, lay.n_tasks, jnp.int32)
    desc = policy.descriptor_loc + policy.descriptor_scale * jax.random.normal(k_desc, (batch, c))
    return tuple(np.asarray(x) for x in (obs, tid, desc.astype(jnp.float32)))


def parity(reference: np.ndarray, exported: np.ndarray, tolerance: float) -> dict:
    """Agreement of an exported graph's outputs with JAX's: continuous actions within
    `tolerance * max(1, |reference|)` (float32 rounding is relative), discrete ones equal."""
    ref, out = np.asarray(reference), np.asarray(exported)
    if out.shape != ref.shape:
        return {"ok": False, "reason": f"output shape {out.shape}, expected {ref.shape}"}
    if np.issubdtype(ref.dtype, np.integer):
        mismatches = int(np.sum(ref != out))
        return {"ok": mismatches == 0, "mismatches": mismatches, "n": int(ref.size)}
    err = np.abs(out.astype(np.float64) - ref.astype(np.float64))
    scaled = float(np.max(err / np.maximum(1.0, np.abs(ref)), initial=0.0))
    return {"ok": bool(scaled <= tolerance), "max_abs_error": float(np.max(err, initial=0.0)),
            "max_scaled_error": scaled, "tolerance": tolerance, "n": int(ref.size)}


def check(name: str, result: dict) -> dict:
    if not result["ok"]:
        raise ParityError(f"{name}: exported graph disagrees with the JAX policy: {result}")
    return result


# ----------------------------------------------------------------------------- ONNX


@contextlib.contextmanager
def _quiet_jax2onnx():
    """jax2onnx imports every plugin it ships and logs a warning with a traceback for each whose
    optional library (equinox, dm-pix...) is absent, and onnx_ir warns about untyped shape
    constants it leaves out of the file; our graphs need none of them."""
    loggers = [logging.getLogger(name) for name in ("jax2onnx", "onnx_ir")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.ERROR)
    try:
        yield
    finally:
        for lg, level in zip(loggers, levels):
            lg.setLevel(level)


def _jax2onnx():
    try:
        with _quiet_jax2onnx():
            import jax2onnx
    except ImportError:
        raise ConfigError("--format", "onnx needs jax2onnx: pip install 'gensp_jax[export]' and "
                          "pip install --no-deps 'jax2onnx==0.17.1'") from None
    return jax2onnx


def to_onnx(policy: TaskPolicy, opset: int = DEFAULT_OPSET):
    """The policy as an `onnx.ModelProto` (batch dimension symbolic, named inputs and output)."""
    j2o = _jax2onnx()
    c = policy.train_descriptor.shape[1]
    specs = [jax.ShapeDtypeStruct(("B", policy.layout.obs_dim), jnp.float32),
             jax.ShapeDtypeStruct(("B",), jnp.int32), jax.ShapeDtypeStruct(("B", c), jnp.float32)]
    with _quiet_jax2onnx():
        return j2o.to_onnx(policy_fn(policy, gather=False), specs, model_name=f"gensp_{policy.kind}", opset=opset,
                           input_names=list(INPUT_NAMES), output_names=list(OUTPUT_NAMES))


def onnx_session(model_or_path):
    """An onnxruntime CPU session of a ModelProto or a file."""
    import onnxruntime as ort

    src = model_or_path if isinstance(model_or_path, str) else model_or_path.SerializeToString()
    return ort.InferenceSession(src, providers=["CPUExecutionProvider"])


def run_onnx(session, obs, task_id, descriptor) -> np.ndarray:
    feeds = dict(zip(INPUT_NAMES, (np.asarray(obs, np.float32), np.asarray(task_id, np.int32),
                                   np.asarray(descriptor, np.float32))))
    return session.run(list(OUTPUT_NAMES), feeds)[0]


def onnx_parity(model, inputs, reference, tolerance: float) -> dict:
    """Run the model through onnxruntime on the batch `inputs` and on its first row alone, and
    compare with the JAX policy's `reference` outputs."""
    session = onnx_session(model)
    first = tuple(x[:1] for x in inputs)
    return merge_parity([parity(reference, run_onnx(session, *inputs), tolerance),
                         parity(reference[:1], run_onnx(session, *first), tolerance)],
                        [len(inputs[0]), 1])


def write_onnx(model, path: str, metadata: dict) -> None:
    import onnx

    entry = model.metadata_props.add()
    entry.key, entry.value = "gensp_jax", json.dumps(metadata)
    onnx.save_model(model, path)


# ----------------------------------------------------------------------------- StableHLO


def to_stablehlo(policy: TaskPolicy, platforms=DEFAULT_PLATFORMS):
    """`jax.export.Exported` of the policy, batch dimension symbolic, for `platforms`."""
    from jax import export

    batch, = export.symbolic_shape("B")
    c = policy.train_descriptor.shape[1]
    specs = (jax.ShapeDtypeStruct((batch, policy.layout.obs_dim), jnp.float32),
             jax.ShapeDtypeStruct((batch,), jnp.int32), jax.ShapeDtypeStruct((batch, c), jnp.float32))
    return export.export(jax.jit(policy_fn(policy)), platforms=tuple(platforms))(*specs)


def load_stablehlo(path: str):
    """(`jax.export.Exported`, metadata) of a `.stablehlo` file and the JSON beside it; call it
    as `jax.jit(exported.call)(obs, task_id, descriptor)` (unjitted, every call re-traces)."""
    from jax import export

    with open(path, "rb") as f:
        exported = export.deserialize(bytearray(f.read()))
    meta_path = os.path.splitext(path)[0] + ".json"
    meta = None
    if os.path.exists(meta_path):
        with open(meta_path) as f:
            meta = json.load(f)
    return exported, meta


def stablehlo_parity(blob: bytes, inputs, reference, tolerance: float) -> dict:
    """Deserialize the artifact, call it on the batch `inputs`, compare with `reference`."""
    from jax import export

    exported = export.deserialize(bytearray(blob))
    return merge_parity([parity(reference, np.asarray(exported.call(*inputs)), tolerance)], [len(inputs[0])])


def merge_parity(results: list[dict], batches: list[int]) -> dict:
    ok = all(r["ok"] for r in results)
    out = {"ok": ok, "batch_sizes": batches}
    for key in ("max_abs_error", "max_scaled_error", "mismatches"):
        vals = [r[key] for r in results if key in r]
        if vals:
            out[key] = max(vals)
    out.update({k: results[0][k] for k in ("tolerance",) if k in results[0]})
    if not ok:
        out["failures"] = [r for r in results if not r["ok"]]
    return out


# ----------------------------------------------------------------------------- both


def export_policy(policy: TaskPolicy, out_dir: str, formats=FORMATS, opset: int = DEFAULT_OPSET,
                  platforms=DEFAULT_PLATFORMS, tolerance: float = TOLERANCE, batch: int = 256,
                  seed: int = 0, source: dict | None = None) -> dict:
    """Write `policy_<kind>.{onnx,stablehlo,json}` into `out_dir` after checking each graph on
    random inputs (batches of `batch` and 1). Raises `ParityError` (nothing written) on a
    disagreement. Returns the metadata written to the JSON."""
    for f in formats:
        if f not in FORMATS:
            raise ConfigError("--format", f"unknown {f!r}; allowed: {', '.join(FORMATS)}, all")
    from gensp_jax.deploy.task_policy import _apply

    inputs = random_inputs(policy, jax.random.PRNGKey(seed), batch)
    reference = np.asarray(_apply(policy, *inputs))  # what TaskPolicy.act computes
    meta = {**policy.metadata(), "source": source or {}, "artifacts": {}}
    files = {}
    if "onnx" in formats:
        model = to_onnx(policy, opset)
        result = check("onnx", onnx_parity(model, inputs, reference, tolerance))
        meta["artifacts"]["onnx"] = {"file": f"policy_{policy.kind}.onnx", "opset": opset,
                                     "converter": f"jax2onnx {_version('jax2onnx')}",
                                     "checked_with": f"onnxruntime {_version('onnxruntime')}",
                                     "parity": result}
        files["onnx"] = model
    if "stablehlo" in formats:
        exported = to_stablehlo(policy, platforms)
        blob = exported.serialize()
        result = check("stablehlo", stablehlo_parity(blob, inputs, reference, tolerance))
        meta["artifacts"]["stablehlo"] = {"file": f"policy_{policy.kind}.stablehlo", "platforms": list(platforms),
                                          "jax": jax.__version__, "parity": result,
                                          "load": "jax.jit(jax.export.deserialize(bytearray(open(f, 'rb')"
                                                  ".read())).call)(obs, task_id, descriptor)"}
        files["stablehlo"] = blob
    os.makedirs(out_dir, exist_ok=True)
    if "onnx" in files:
        write_onnx(files["onnx"], os.path.join(out_dir, meta["artifacts"]["onnx"]["file"]),
                   {k: v for k, v in meta.items() if k != "artifacts"})
    if "stablehlo" in files:
        with open(os.path.join(out_dir, meta["artifacts"]["stablehlo"]["file"]), "wb") as f:
            f.write(files["stablehlo"])
    with open(os.path.join(out_dir, f"policy_{policy.kind}.json"), "w") as f:
        json.dump(meta, f, indent=1)
    return meta


def _version(package: str) -> str:
    from importlib.metadata import version

    return version(package)


# ----------------------------------------------------------------------------- CLI


def main(argv: list[str] | None = None) -> None:
    """`gensp-export RUN_DIR [--format onnx|stablehlo|all] [--policy deployed|generalist|specialists]
    [--out DIR] [--opset N] [--platforms cpu,cuda]`."""
    from gensp_jax.experiment.cli import fail

    parser = argparse.ArgumentParser(prog="gensp-export", description=main.__doc__)
    parser.add_argument("run_dir")
    parser.add_argument("--format", default="all", choices=FORMATS + ("all",))
    parser.add_argument("--policy", default="deployed", choices=POLICIES,
                        help="deployed: the routed plan of RUN_DIR/deployment.json (gensp-compare)")
    parser.add_argument("--out", default=None, help="output directory (default RUN_DIR/export)")
    parser.add_argument("--opset", type=int, default=DEFAULT_OPSET)
    parser.add_argument("--platforms", default=",".join(DEFAULT_PLATFORMS), help="StableHLO lowering platforms")
    parser.add_argument("--tolerance", type=float, default=TOLERANCE)
    args = parser.parse_args(argv)
    if args.opset < 13:
        fail(f"--opset: must be >= 13, got {args.opset}")
    platforms = tuple(p for p in args.platforms.split(",") if p)
    bad = [p for p in platforms if p not in ("cpu", "cuda", "rocm", "tpu")]
    if bad or not platforms:
        fail(f"--platforms: unknown {','.join(bad) or args.platforms!r}; allowed: cpu, cuda, rocm, tpu")
    formats = FORMATS if args.format == "all" else (args.format,)
    out = args.out or os.path.join(args.run_dir, "export")
    try:
        policy = TaskPolicy.load(args.run_dir, args.policy)
        meta = export_policy(policy, out, formats, args.opset, platforms, args.tolerance,
                             source={"run_dir": os.path.abspath(args.run_dir), "policy": args.policy})
    except ConfigError as e:
        fail(str(e))
    except ParityError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(EXIT_PARITY)
    for fmt, art in meta["artifacts"].items():
        p = art["parity"]
        err = p.get("max_scaled_error", p.get("mismatches"))
        print(f"{fmt:<9} {os.path.join(out, art['file'])}  parity vs JAX: {err:.2e} "
              f"(batches {p['batch_sizes']}, tolerance {args.tolerance:g})")
    print(f"metadata  {os.path.join(out, f'policy_{policy.kind}.json')}")
