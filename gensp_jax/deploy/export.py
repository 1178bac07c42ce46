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

An observation holding an image (`FamilySpec.obs_layout` with a part of shape (H, W, C)) is fed
as one input per part instead of `obs`, named by the layout (`joints [B, 6]`, `depth [B, H, W,
C]`), flattened and concatenated inside the graph; an instruction policy takes `instruction [B,
L] int32` token ids in the descriptor's place (`input_names`; the metadata's `inputs` list
them in order with each part's offset in the flat observation, and the vocabulary). The parity
check feeds the same random inputs split that way.

Writing: every file is staged as a hidden temp file in the output directory and `os.replace`d
into place once all are staged (the metadata JSON last), so a reader never sees a half-written
artifact; existing artifacts are refused unless `--force`; output directories that did not
exist are created only once the graphs have passed their checks, and removed again if writing
fails. Bad flags, an unusable `--out` and existing artifacts are refused before the run is
loaded or anything compiled: one line `error: ...`, exit status 2.

jax2onnx is installed without its declared dependencies (`pip install --no-deps
jax2onnx==0.17.1`): its metadata pins orbax-checkpoint<0.11.37, which conflicts with ours, while
at run time it needs only onnx, onnx-ir and onnxruntime (our `export` extra).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.metadata
import importlib.util
import json
import logging
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
from jax import export as jax_export

from gensp_jax.deploy.task_policy import (POLICIES, TaskPolicy, _apply, has_image, obs_inputs, plan_routing,
                                         read_deployment, routing_kind, split_observation)
from gensp_jax.errors import ConfigError
from gensp_jax.experiment.cli import ArgumentParser, fail, guarded
from gensp_jax.experiment.rundir import check_writable, path_limits, temp_path, write_files

FORMATS = ("onnx", "stablehlo")
INPUT_NAMES = ("obs", "task_id", "descriptor")
OUTPUT_NAMES = ("action",)
DEFAULT_OPSET = 21
# ONNX opsets jax2onnx 0.17.1 converts our policies to (found by converting every policy
# architecture of tests/test_export.py at each opset and running it in onnxruntime): below 13
# its graphs are invalid (opset 13's Squeeze with the axes as an input; lower still, Einsum,
# Slice, Less and Cast nodes that opset lacks); 13 and up all agree with JAX. The highest is the
# installed onnx package's `onnx.defs.onnx_opset_version()` (28 for onnx 1.23, which onnxruntime
# 1.32 also runs; 29 it refuses); see `opset_range()`.
MIN_OPSET = 13
PLATFORMS = ("cpu", "cuda", "rocm", "tpu")  # what jax.export lowers for
DEFAULT_PLATFORMS = ("cpu", "cuda")
TOLERANCE = 1e-5
EXIT_PARITY = 4


class ParityError(RuntimeError):
    """An exported graph disagrees with the JAX policy beyond the tolerance."""


def input_specs(policy: TaskPolicy) -> tuple[tuple[str, tuple[int, ...], type], ...]:
    """The graph's inputs in order, (name, shape past the batch axis, dtype) each: the observation
    (`obs`, or one input per part of an observation holding an image: `task_policy.obs_inputs`),
    `task_id`, and `descriptor` (`instruction`, int32 token ids, for an instruction policy)."""
    lay = policy.layout
    c = int(policy.train_descriptor.shape[1])
    context = (("instruction", (c,), np.int32) if lay.vocabulary is not None else ("descriptor", (c,), np.float32))
    specs = tuple((name, tuple(shape), np.float32) for name, shape in obs_inputs(lay))
    specs += (("task_id", (), np.int32), context)
    names = [name for name, _, _ in specs]
    clash = [n for n in dict.fromkeys(names) if names.count(n) > 1 or n in OUTPUT_NAMES]
    if clash:
        raise ConfigError("family.obs_layout", f"its part {clash[0]!r} has the name of another input or output "
                          f"of the exported graph ({', '.join(INPUT_NAMES[1:] + ('instruction',) + OUTPUT_NAMES)})")
    return specs


def input_names(policy: TaskPolicy) -> list[str]:
    return [name for name, _, _ in input_specs(policy)]


def graph_inputs(policy: TaskPolicy, obs, task_id, descriptor) -> tuple[np.ndarray, ...]:
    """`TaskPolicy.apply`'s batch `(obs [B, obs_dim], task_id [B], descriptor [B, C])` as the
    graph's inputs (`input_specs`: the observation split into its parts where it holds an image,
    an instruction's token ids as int32)."""
    lay = policy.layout
    obs = np.asarray(obs, np.float32)
    parts = split_observation(obs, lay.obs_layout) if has_image(lay.obs_layout) else (obs,)
    context = np.asarray(descriptor, np.int32 if lay.vocabulary is not None else np.float32)
    return (*parts, np.asarray(task_id, np.int32), context)


def policy_fn(policy: TaskPolicy, gather: bool = True):
    """`(*graph inputs) -> action` (`input_specs`: obs [B, obs_dim] or its parts, task_id [B],
    descriptor [B, C] or instruction [B, L]): the policy's arrays become constants of the
    exported graph (`gather`: see `TaskPolicy.apply`)."""
    n_obs = len(obs_inputs(policy.layout))
    image = has_image(policy.layout.obs_layout)

    def fn(*inputs):
        parts, task_id, context = inputs[:n_obs], inputs[n_obs], inputs[n_obs + 1]
        obs = jnp.concatenate([p.reshape((p.shape[0], math.prod(p.shape[1:]))) for p in parts],
                              axis=-1) if image else parts[0]
        return policy.apply(obs, task_id, context.astype(jnp.float32), gather)

    return fn


def random_inputs(policy: TaskPolicy, key: jax.Array, batch: int) -> tuple[np.ndarray, ...]:
    """`TaskPolicy.apply`'s inputs at random: float32 observations N(0, 2^2) (images included),
    task ids uniform over the tasks, and descriptors spread like the family's (loc + scale *
    N(0, 1)); an instruction policy's: random sentences (token ids uniform over the words, each
    row 0..L words long, then padding)."""
    k_obs, k_tid, k_desc = jax.random.split(key, 3)
    lay = policy.layout
    c = policy.train_descriptor.shape[1]
    obs = 2.0 * jax.random.normal(k_obs, (batch, lay.obs_dim))
    tid = jax.random.randint(k_tid, (batch,), 0, lay.n_tasks, jnp.int32)
    if lay.vocabulary is not None:
        desc = random_tokens(k_desc, batch, c, len(lay.vocabulary))
    else:
        desc = policy.descriptor_loc + policy.descriptor_scale * jax.random.normal(k_desc, (batch, c))
    return tuple(np.asarray(x) for x in (obs, tid, desc.astype(jnp.float32)))


def random_tokens(key: jax.Array, batch: int, length: int, vocab_size: int) -> jax.Array:
    """`[batch, length]` int32: each row `n ~ U{0..length}` word ids in 1..vocab_size-1, then 0s."""
    k_ids, k_len = jax.random.split(key)
    ids = jax.random.randint(k_ids, (batch, length), 1, vocab_size, jnp.int32)
    n = jax.random.randint(k_len, (batch, 1), 0, length + 1)
    return jnp.where(jnp.arange(length) < n, ids, 0)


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
    specs = [jax.ShapeDtypeStruct(("B",) + shape, dtype) for _, shape, dtype in input_specs(policy)]
    with _quiet_jax2onnx():
        return j2o.to_onnx(policy_fn(policy, gather=False), specs, model_name=f"gensp_{policy.kind}", opset=opset,
                           input_names=input_names(policy), output_names=list(OUTPUT_NAMES))


def onnx_session(model_or_path):
    """An onnxruntime CPU session of a ModelProto or a file."""
    import onnxruntime as ort

    src = model_or_path if isinstance(model_or_path, str) else model_or_path.SerializeToString()
    return ort.InferenceSession(src, providers=["CPUExecutionProvider"])


ONNX_DTYPES = {"tensor(float)": np.float32, "tensor(int32)": np.int32}


def run_onnx(session, *inputs) -> np.ndarray:
    """The session's action on the graph's inputs in order (`graph_inputs`; without an image or
    an instruction: obs, task_id, descriptor)."""
    specs = session.get_inputs()
    if len(inputs) != len(specs):
        raise ValueError(f"run_onnx: {len(inputs)} inputs; the graph takes {len(specs)} "
                         f"({', '.join(i.name for i in specs)})")
    feeds = {i.name: np.asarray(x, ONNX_DTYPES[i.type]) for i, x in zip(specs, inputs)}
    return session.run(list(OUTPUT_NAMES), feeds)[0]


def onnx_parity(model, inputs, reference, tolerance: float) -> dict:
    """Run the model through onnxruntime on the batch `inputs` and on its first row alone, and
    compare with the JAX policy's `reference` outputs."""
    session = onnx_session(model)
    first = tuple(x[:1] for x in inputs)
    return merge_parity([parity(reference, run_onnx(session, *inputs), tolerance),
                         parity(reference[:1], run_onnx(session, *first), tolerance)],
                        [len(inputs[0]), 1])


def onnx_bytes(model, metadata: dict) -> bytes:
    """The serialized model with `metadata` as `metadata_props["gensp_jax"]` (added to `model`)."""
    entry = model.metadata_props.add()
    entry.key, entry.value = "gensp_jax", json.dumps(metadata)
    return model.SerializeToString()


def opset_range() -> tuple[int, int | None]:
    """(lowest, highest) ONNX opset `--opset` accepts: MIN_OPSET (jax2onnx 0.17.1) and the
    installed onnx package's newest (None when onnx is not installed)."""
    try:
        from onnx.defs import onnx_opset_version
    except ImportError:
        return MIN_OPSET, None
    return MIN_OPSET, int(onnx_opset_version())


# ----------------------------------------------------------------------------- StableHLO


def to_stablehlo(policy: TaskPolicy, platforms=DEFAULT_PLATFORMS):
    """`jax.export.Exported` of the policy, batch dimension symbolic, for `platforms`. With an
    image, specialists run select-all (`TaskPolicy.apply(gather=False)`): a conv of per-sample
    gathered kernels is one of B feature groups, which jax.export cannot lower for a symbolic B."""
    batch, = jax_export.symbolic_shape("B")
    specs = tuple(jax.ShapeDtypeStruct((batch,) + shape, dtype) for _, shape, dtype in input_specs(policy))
    gather = not has_image(policy.layout.obs_layout)
    return jax_export.export(jax.jit(policy_fn(policy, gather)), platforms=tuple(platforms))(*specs)


def load_stablehlo(path: str):
    """(`jax.export.Exported`, metadata) of a `.stablehlo` file and the JSON beside it; call it
    as `jax.jit(exported.call)(obs, task_id, descriptor)` (the metadata's `inputs` in order:
    `graph_inputs`; unjitted, every call re-traces)."""
    with open(path, "rb") as f:
        exported = jax_export.deserialize(bytearray(f.read()))
    meta_path = os.path.splitext(path)[0] + ".json"
    meta = None
    if os.path.exists(meta_path):
        with open(meta_path) as f:
            meta = json.load(f)
    return exported, meta


def stablehlo_parity(blob: bytes, inputs, reference, tolerance: float) -> dict:
    """Deserialize the artifact, call it on the batch `inputs`, compare with `reference`."""
    exported = jax_export.deserialize(bytearray(blob))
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


def artifact_names(kind: str, formats=FORMATS) -> list[str]:
    """The files `export_policy` writes for a policy of `kind` and `formats`, metadata last."""
    return [f"policy_{kind}.{f}" for f in FORMATS if f in formats] + [f"policy_{kind}.json"]


def export_policy(policy: TaskPolicy, out_dir: str, formats=FORMATS, opset: int = DEFAULT_OPSET,
                  platforms=DEFAULT_PLATFORMS, tolerance: float = TOLERANCE, batch: int = 256,
                  seed: int = 0, source: dict | None = None, force: bool = False) -> dict:
    """Write `policy_<kind>.{onnx,stablehlo,json}` into `out_dir` after checking each graph on
    random inputs (batches of `batch` and 1). Returns the metadata written to the JSON.

    Before anything is compiled, `check_out` refuses (ConfigError) an unusable `out_dir` and,
    unless `force`, any of these files that already exists. Raises `ParityError` on a
    disagreement and OSError (its filename the artifact's) when writing fails; either way
    nothing is written and directories this call would have created are not left behind."""
    for f in formats:
        if f not in FORMATS:
            raise ConfigError("--format", f"unknown {f!r}; allowed: {', '.join(FORMATS)}, all")
    names = artifact_names(policy.kind, formats)
    check_out(out_dir, names, force)
    flat = random_inputs(policy, jax.random.PRNGKey(seed), batch)
    reference = np.asarray(_apply(policy, *flat))  # what TaskPolicy.act computes
    inputs = graph_inputs(policy, *flat)  # the same, as the graphs take them (an image's own input)
    meta = {**policy.metadata(), "source": source or {}, "artifacts": {}}
    blobs = {}
    if "onnx" in formats:
        model = to_onnx(policy, opset)
        result = check("onnx", onnx_parity(model, inputs, reference, tolerance))
        meta["artifacts"]["onnx"] = {"file": f"policy_{policy.kind}.onnx", "opset": opset,
                                     "converter": f"jax2onnx {_version('jax2onnx')}",
                                     "checked_with": f"onnxruntime {_version('onnxruntime')}",
                                     "parity": result}
        blobs[meta["artifacts"]["onnx"]["file"]] = onnx_bytes(
            model, {k: v for k, v in meta.items() if k != "artifacts"})
    if "stablehlo" in formats:
        exported = to_stablehlo(policy, platforms)
        blob = exported.serialize()
        result = check("stablehlo", stablehlo_parity(blob, inputs, reference, tolerance))
        meta["artifacts"]["stablehlo"] = {"file": f"policy_{policy.kind}.stablehlo", "platforms": list(platforms),
                                          "jax": jax.__version__, "parity": result,
                                          "load": "jax.jit(jax.export.deserialize(bytearray(open(f, 'rb')"
                                                  f".read())).call)({', '.join(input_names(policy))})"}
        blobs[meta["artifacts"]["stablehlo"]["file"]] = bytes(blob)
    blobs[f"policy_{policy.kind}.json"] = json.dumps(meta, indent=1).encode()
    assert list(blobs) == names, (list(blobs), names)
    write_files(out_dir, blobs, overwrite=force)
    return meta


# ----------------------------------------------------------------------------- files


def check_out(out_dir: str, names: list[str], force: bool = False) -> None:
    """Refuse (ConfigError naming --out or the file) an output directory the artifacts `names`
    cannot be written into, before anything is compiled (`rundir.check_writable`: a file at or
    above `out_dir`, a name or path longer than the file system allows, a directory this
    process cannot create files in, or create); the temp files' paths too long; and, unless
    `force`, any of `names` that already exists (a directory there is refused even with
    `force`)."""
    check_writable(out_dir, "--out")
    path = os.path.abspath(out_dir)
    _, path_max = path_limits(path)
    longest = max(len(os.fsencode(temp_path(os.path.join(path, n))))
                  for n in list(names) or artifact_names("specialists"))
    if longest >= path_max:
        raise ConfigError("--out", f"{out_dir[:60]}...: too long (its files' paths would be {longest} bytes; this "
                          f"file system allows {path_max - 1})")
    for n in names if os.path.isdir(path) else ():
        target = os.path.join(path, n)
        if os.path.lexists(target) and not os.path.isfile(target):
            raise ConfigError("--out", f"{target} exists and is not a file")
        if os.path.lexists(target) and not force:
            raise ConfigError("--out", f"{target} exists; pass --force to overwrite it")


def _version(package: str) -> str:
    return importlib.metadata.version(package)


# ----------------------------------------------------------------------------- CLI


def _expected_kind(run_dir: str, policy: str) -> str | None:
    """The kind `TaskPolicy.load(run_dir, policy)` will give, from the flags and deployment.json
    alone (no restore); None where that file cannot tell (the load then reports it)."""
    if policy != "deployed":
        return routing_kind([True], "hybrid") if policy == "hybrid" else policy
    try:
        use, per_task = plan_routing(read_deployment(run_dir))
    except ConfigError:
        raise
    except (ValueError, KeyError, TypeError, OSError):
        return None
    return routing_kind(use, per_task) if use else None


def check_flags(tolerance: float, opset: int, platforms: str, formats) -> tuple[str, ...]:
    """Refuse (ConfigError naming the flag and what it accepts) a tolerance that is not a finite
    number > 0, an opset outside `opset_range()`, platforms jax.export does not lower for.
    Returns the platforms as a tuple (duplicates dropped)."""
    if not (math.isfinite(tolerance) and tolerance > 0):
        raise ConfigError("--tolerance", f"must be a finite number > 0, got {tolerance!r}")
    lo, hi = opset_range()
    if "onnx" in formats and (hi is None or importlib.util.find_spec("jax2onnx") is None):
        raise ConfigError("--format", "onnx needs jax2onnx: pip install 'gensp_jax[export]' and "
                          "pip install --no-deps 'jax2onnx==0.17.1'")
    if opset < lo or (hi is not None and opset > hi):
        allowed = f"{lo}..{hi} (jax2onnx 0.17.1, onnx {_version('onnx')})" if hi is not None else f">= {lo}"
        raise ConfigError("--opset", f"must be within {allowed}, got {opset}")
    names = [p.strip() for p in platforms.split(",")]
    allowed = f"allowed: a comma-separated list of {', '.join(PLATFORMS)}"
    if "" in names:
        raise ConfigError("--platforms", f"{platforms!r} has an empty entry; {allowed}")
    bad = [p for p in names if p not in PLATFORMS]
    if bad:
        raise ConfigError("--platforms", f"unknown {', '.join(map(repr, bad))}; {allowed}")
    return tuple(dict.fromkeys(names))


def _export(args, formats, out: str) -> tuple[str, dict]:
    """The checks, then the export, of `main`'s parsed arguments: (the policy's kind, metadata)."""
    platforms = check_flags(args.tolerance, args.opset, args.platforms, formats)
    kind = _expected_kind(args.run_dir, args.policy)
    check_out(out, artifact_names(kind, formats) if kind else [], args.force)
    try:
        policy = TaskPolicy.load(args.run_dir, args.policy)
    except ConfigError as e:  # a population this run has not (yet) trained
        raise (ConfigError("--policy", e.message) if e.field == "kind" else e) from None
    return policy.kind, export_policy(policy, out, formats, args.opset, platforms, args.tolerance, force=args.force,
                                      source={"run_dir": os.path.abspath(args.run_dir), "policy": args.policy})


def main(argv: list[str] | None = None) -> None:
    """`gensp-export RUN_DIR [--format onnx|stablehlo|all] [--policy deployed|generalist|specialists|hybrid]
    [--out DIR] [--force] [--opset N] [--platforms cpu,cuda] [--tolerance T]`: write
    DIR/policy_<kind>.{onnx,stablehlo,json} (DIR default RUN_DIR/export).

    Checked before the run is loaded or anything compiled (each refusal: one line `error: ...`
    on stderr, exit status 2, nothing written): the flags' values; --out (not an existing file,
    no name or path longer than the file system allows, a directory this process can create
    files in, or create); the files to write (refused if any exists, unless --force). Missing
    directories of --out are created only when the checked graphs are written, and removed
    again if that fails. Every file is written to a temp file beside it and renamed into place,
    the metadata JSON last. Exit status: 0 written; 2 bad input, an unusable --out, existing
    files without --force, or a write error (`error: PATH: reason`, temp files removed); 4 an
    exported graph disagrees with the JAX policy beyond --tolerance (nothing written)."""
    lo, hi = opset_range()
    parser = ArgumentParser(prog="gensp-export", description=main.__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dir")
    parser.add_argument("--format", default="all", choices=FORMATS + ("all",))
    parser.add_argument("--policy", default="deployed", choices=POLICIES,
                        help="deployed: the routed plan of RUN_DIR/deployment.json (gensp-compare); hybrid: the "
                             "hybrid population's heads (populations.hybrid) on every task")
    parser.add_argument("--out", default=None,
                        help="output directory (default RUN_DIR/export); created (with its parents) when writing")
    parser.add_argument("--force", action="store_true",
                        help="overwrite existing policy_<kind>.* files (default: refuse, exit 2)")
    parser.add_argument("--opset", type=int, default=DEFAULT_OPSET,
                        help=f"ONNX opset, {lo}..{hi if hi is not None else '(onnx not installed)'} "
                             f"(default {DEFAULT_OPSET})")
    parser.add_argument("--platforms", default=",".join(DEFAULT_PLATFORMS),
                        help=f"StableHLO lowering platforms, comma-separated from {', '.join(PLATFORMS)} "
                             f"(default {','.join(DEFAULT_PLATFORMS)})")
    parser.add_argument("--tolerance", type=float, default=TOLERANCE,
                        help=f"parity bound on |exported - jax| / max(1, |jax|), a finite number > 0 "
                             f"(default {TOLERANCE:g})")
    args = parser.parse_args(argv)
    formats = FORMATS if args.format == "all" else (args.format,)
    if args.out is not None and not args.out.strip():
        fail("--out: empty; give a directory (default RUN_DIR/export)")
    out = args.out if args.out is not None else os.path.join(args.run_dir, "export")
    try:  # guarded: bad input, OS errors (disk full...: temp files are gone) and signals, one line
        kind, meta = guarded(_export)(args, formats, out)
    except ParityError as e:
        fail(str(e), EXIT_PARITY)
    for fmt, art in meta["artifacts"].items():
        p = art["parity"]
        err = p.get("max_scaled_error", p.get("mismatches"))
        print(f"{fmt:<9} {os.path.join(out, art['file'])}  parity vs JAX: {err:.2e} "
              f"(batches {p['batch_sizes']}, tolerance {args.tolerance:g})")
    print(f"metadata  {os.path.join(out, f'policy_{kind}.json')}")
