"""A persistent cache of traced programs: a rerun skips Python tracing and lowering.

JAX's persistent compilation cache already skips the XLA compile of a program it has seen, but
every run still traces the trainer in Python and lowers it to StableHLO first (about a second
for the seed lab on a 2-core CPU, a fifth of the whole run). `ProgramCache.compile` stores each
program as a `jax.export` artifact (serialized StableHLO) keyed by everything that determines
it: the source of this package, the versions of jax, jaxlib, flax, optax, numpy, mujoco, mjx
and brax, the backend and device kind, the jax flags and XLA_FLAGS that change numerics, a
caller-given context (the run's config less its host-side settings) and the avals and tree
structure of the arguments. A hit deserializes the
module and compiles it (a hit in the compilation cache too); a miss exports, stores and then
does the same, so both paths run the same executable and give bitwise the same results.

Single device only (the caller falls back to `jax.jit` on a mesh of several devices). Any
failure to export, store or read an entry falls back to tracing: the cache can make a run
faster, never wrong or broken. An entry is data, never code: the export is StableHLO and its
output structure is JSON (`tree_to_json`) whose node types are looked up among classes already
imported from a fixed set of packages, so a planted entry can at worst miss. With `max_bytes`, each store then removes the least recently
used entries (a hit counts as a use) until the directory's entries fit; every edit of the
package's source keys new entries, so without a cap the directory only grows.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import hashlib
import importlib.metadata
import json
import os
import sys
from typing import Any, Callable, Sequence

import jax
from jax.tree_util import default_registry  # the registry jax.tree.flatten uses

from gensp_jax.experiment.rundir import write_files

PACKAGE_DIR = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_VERSIONED = ("jax", "jaxlib", "flax", "optax", "numpy", "mujoco", "mujoco-mjx", "brax")
_FLAGS = ("jax_enable_x64", "jax_default_matmul_precision", "jax_numpy_rank_promotion",
          "jax_threefry_partitionable", "jax_default_prng_impl")


def source_digest(root: str = PACKAGE_DIR) -> str:
    """sha256 of every source and model file of the package (`.py`, `.xml`), paths included."""
    h = hashlib.sha256()
    for d, _, files in sorted(os.walk(root)):
        for name in sorted(files):
            if name.endswith((".py", ".xml")):
                path = os.path.join(d, name)
                h.update(os.path.relpath(path, root).encode())
                with open(path, "rb") as f:
                    h.update(f.read())
    return h.hexdigest()


@functools.cache
def _versions() -> dict:
    out = {}
    for name in _VERSIONED:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def environment() -> dict:
    """What, besides the source and the arguments, decides the program JAX traces and lowers."""
    device = jax.devices()[0]
    return {"versions": _versions(), "backend": jax.default_backend(), "device_kind": device.device_kind,
            "flags": {f: str(getattr(jax.config, f, None)) for f in _FLAGS},
            "xla_flags": os.environ.get("XLA_FLAGS", "")}


def _signature(args) -> str:
    """Tree structure and per-leaf (shape, dtype, weak_type) of `args` (arrays or
    ShapeDtypeStructs): what jit specializes on, besides static values."""
    leaves, tree = jax.tree.flatten(args)
    avals = [(tuple(x.shape), str(x.dtype), bool(getattr(x, "weak_type", False))) for x in leaves]
    return json.dumps([str(tree), avals])


def _shape_of(x) -> jax.ShapeDtypeStruct:
    return jax.ShapeDtypeStruct(x.shape, x.dtype, weak_type=getattr(x, "weak_type", False))


@dataclasses.dataclass(frozen=True)
class Program:
    """A compiled program called with the pytrees it was compiled for. `out_shapes` is its
    output as a tree of `ShapeDtypeStruct`s; `status` is how it was obtained: "hit" (read from
    the cache, no tracing), "miss" (traced, exported and stored), "off" (plain `jax.jit`) or
    "error: ..." (the cache failed; traced with plain `jax.jit`)."""

    call: Callable
    out_shapes: Any
    status: str = "off"

    def __call__(self, *args):
        return self.call(*args)


def compile_plain(fn: Callable, args: Sequence, donate_argnums: tuple[int, ...] = (), status: str = "off") -> Program:
    """`jax.jit(fn)` lowered and compiled for `args` (arrays or ShapeDtypeStructs), no cache."""
    compiled = jax.jit(fn, donate_argnums=donate_argnums).lower(*args).compile()
    return Program(compiled, jax.tree.map(_shape_of, compiled.out_info), status)


# The packages whose pytree node types an entry's output structure may name.
TRUSTED_PACKAGES = ("builtins", "collections", "gensp_jax", "jax", "jaxlib", "flax", "optax", "brax", "mujoco", "numpy")


def _type_name(t: type) -> str:
    return f"{t.__module__}:{t.__qualname__}"


def _trusted_type(name: str) -> type:
    """The class `module:qualname` names, if its module is already imported and belongs to a
    trusted package; found by walking module and class dictionaries (no import, no
    `__getattr__` hook runs)."""
    if name == "builtins:NoneType":  # the one node type `builtins` does not name
        return type(None)
    module, _, qualname = name.partition(":")
    if module.split(".")[0] not in TRUSTED_PACKAGES or module not in sys.modules:
        raise ValueError(f"untrusted type {name!r}")
    obj = sys.modules[module]
    for part in qualname.split("."):
        obj = vars(obj).get(part)
        if obj is None:
            raise ValueError(f"no type {name!r}")
    if not isinstance(obj, type):
        raise ValueError(f"{name!r} is not a type")
    return obj


def _aux_to_json(aux):
    if aux is None or isinstance(aux, (bool, int, float, str)):
        return aux
    if isinstance(aux, enum.Enum):
        return {"enum": _type_name(type(aux)), "name": aux.name}
    if isinstance(aux, (list, tuple)):
        return {"list" if isinstance(aux, list) else "tuple": [_aux_to_json(a) for a in aux]}
    raise TypeError(f"pytree node data of type {type(aux).__name__} has no JSON form")


def _aux_from_json(obj):
    if not isinstance(obj, dict):
        return obj
    if "enum" in obj:
        enum_type = _trusted_type(obj["enum"])
        if not issubclass(enum_type, enum.Enum):
            raise ValueError(f"{obj['enum']!r} is not an enum")
        return enum_type[obj["name"]]
    if "list" in obj:
        return [_aux_from_json(a) for a in obj["list"]]
    return tuple(_aux_from_json(a) for a in obj["tuple"])


def tree_to_json(tree: jax.tree_util.PyTreeDef):
    """A tree structure as plain JSON data: `null` for a leaf, else `[type, node data, children]`."""
    node = tree.node_data()
    if node is None:
        return None
    kind, aux = node
    return [_type_name(kind), _aux_to_json(aux), [tree_to_json(c) for c in tree.children()]]


def tree_from_json(obj) -> jax.tree_util.PyTreeDef:
    """The inverse of `tree_to_json`; raises on a type outside `TRUSTED_PACKAGES`."""
    if obj is None:
        return jax.tree.structure(0)
    name, aux, children = obj
    node = (_trusted_type(name), _aux_from_json(aux))
    return jax.tree_util.PyTreeDef.from_node_data_and_children(default_registry, node,
                                                                [tree_from_json(c) for c in children])


def _shapes_to_json(shapes) -> list:
    return [[list(s.shape), str(s.dtype), bool(s.weak_type)] for s in shapes]


def _shapes_from_json(obj) -> list:
    return [jax.ShapeDtypeStruct(tuple(shape), jax.numpy.dtype(dtype), weak_type=weak) for shape, dtype, weak in obj]


class ProgramCache:
    """`directory/<key>.bin` (the serialized export) beside `<key>.json` (the output's tree
    structure and leaf shapes, `tree_to_json`). `context`: plain data naming the program's configuration (it must determine
    every Python value the traced function closes over). `max_bytes`: the most the entries may
    hold together after a store (None: no limit); the entry just stored always stays."""

    def __init__(self, directory: str, context: Any, source: str | None = None, max_bytes: int | None = None):
        self.directory = os.path.expanduser(directory)
        self.max_bytes = max_bytes
        salt = {"source": source or source_digest(), "environment": environment(), "context": context}
        self._salt = json.dumps(salt, sort_keys=True, default=str)

    def key(self, name: str, args: Sequence) -> str:
        return hashlib.sha256(f"{name}\n{self._salt}\n{_signature(args)}".encode()).hexdigest()[:32]

    def compile(self, name: str, fn: Callable, args: Sequence, donate_argnums: tuple[int, ...] = ()) -> Program:
        """`fn(*args)` compiled, through the cache: the first call of a program exports and stores
        it, later ones (any process) skip the trace. `args`: arrays or ShapeDtypeStructs."""
        args = tuple(args)
        path = os.path.join(self.directory, self.key(name, args))
        try:
            entry = self._read(path)
            hit = entry is not None
            if hit:
                _touch(path + ".bin")  # its last use, for the eviction order
            else:
                entry = self._export(fn, args)
                self._write(path, *entry)
                self._evict(keep=path)
            return _compile_exported(*entry, args, donate_argnums, "hit" if hit else "miss")
        except Exception as e:  # noqa: BLE001 - an unusable cache must never cost the run
            return compile_plain(fn, args, donate_argnums, status=f"error: {type(e).__name__}: {e}"[:300])

    @staticmethod
    def _export(fn: Callable, args: tuple):
        leaves, in_tree = jax.tree.flatten(args)
        out = []

        def flat(*xs):
            out_leaves, tree = jax.tree.flatten(fn(*jax.tree.unflatten(in_tree, xs)))
            # The traced avals keep weak_type, which an export's out_avals drop.
            out.append((tree, [_shape_of(jax.typeof(x)) for x in out_leaves]))
            return out_leaves

        exported = jax.export.export(jax.jit(flat))(*(_shape_of(x) for x in leaves))
        return exported, out[-1]

    @staticmethod
    def _read(path: str):
        """The entry at `path`, or None (a miss, rewritten by the caller) where it is absent,
        damaged or names a type outside the trusted packages."""
        try:
            with open(path + ".bin", "rb") as f:
                blob = f.read()
            with open(path + ".json") as f:
                out = json.load(f)
            return (jax.export.deserialize(bytearray(blob)),
                    (tree_from_json(out["tree"]), _shapes_from_json(out["leaves"])))
        except Exception:  # noqa: BLE001 - whatever fails to parse is a damaged entry: a miss
            return None

    def _write(self, path: str, exported, out_tree) -> None:
        tree, shapes = out_tree
        structure = json.dumps({"tree": tree_to_json(tree), "leaves": _shapes_to_json(shapes)}).encode()
        name = os.path.basename(path)  # .json first, .bin last: a reader sees both or no .bin
        write_files(self.directory, {name + ".json": structure, name + ".bin": exported.serialize()})

    def _evict(self, keep: str) -> None:
        """Remove the least recently used entries (by their .bin's mtime) until the rest hold at
        most `max_bytes`, never `keep`. Races with other processes only make their reads miss."""
        if self.max_bytes is None:
            return
        entries = []
        for name in os.listdir(self.directory):
            if name.endswith(".bin"):
                base = os.path.join(self.directory, name[:-len(".bin")])
                try:
                    used, size = os.path.getmtime(base + ".bin"), os.path.getsize(base + ".bin")
                    size += os.path.getsize(base + ".json") if os.path.exists(base + ".json") else 0
                except OSError:  # removed meanwhile
                    continue
                entries.append((used, size, base))
        total = sum(size for _, size, _ in entries)
        for _, size, base in sorted(entries):
            if total <= self.max_bytes:
                break
            if base == keep:
                continue
            for suffix in (".bin", ".json"):  # .bin first: a reader never sees a .bin without its .json
                try:
                    os.remove(base + suffix)
                except OSError:
                    pass
            total -= size


def _touch(path: str) -> None:
    try:
        os.utime(path)
    except OSError:  # a read-only cache still serves hits
        pass


def _compile_exported(exported, out_tree, args: tuple, donate_argnums: tuple[int, ...], status: str) -> Program:
    tree, shapes = out_tree
    leaves = jax.tree.leaves(args)
    # Donation is per argument; the exported program takes the flat leaves.
    starts = [0]
    for a in args:
        starts.append(starts[-1] + len(jax.tree.leaves(a)))
    donated = tuple(i for a in donate_argnums for i in range(starts[a], starts[a + 1]))
    compiled = jax.jit(lambda *xs: exported.call(*xs), donate_argnums=donated).lower(
        *(_shape_of(x) for x in leaves)).compile()

    def call(*xs):
        return jax.tree.unflatten(tree, compiled(*jax.tree.leaves(xs)))

    return Program(call, jax.tree.unflatten(tree, shapes), status)
