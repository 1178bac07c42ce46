"""The package's imports: no circles, nothing importing upward, and imports inside functions only
for the optional or heavy third-party packages named in `DEFERRED_IMPORTS`.

Pure `ast`: nothing is imported, so the whole check takes well under a second.

What counts as an edge `M -> T` (M the importing module, T a module of the package):
- `import gensp_jax.a.b` names `gensp_jax.a.b`; `from gensp_jax.a import b` names the submodule
  `gensp_jax.a.b` when there is one, else (`b` a name defined in it) `gensp_jax.a` itself, i.e.
  its `__init__`. Relative imports are resolved the same way. Imports at module level and inside
  functions both count (an import in a function is a circle waiting for its first call).
- Package `__init__`s (facades): importing `gensp_jax.a.b` also runs `gensp_jax/a/__init__`, so it
  is an edge to `gensp_jax.a` as well, unless M is inside `gensp_jax.a` already: a package's own
  modules run while its `__init__` imports them, so a child reaching a sibling through the
  package path (`from gensp_jax.oracles import lqr` in `oracles/baselines.py`) is no circle, and
  a facade may import its own children. A child importing a *name* from its own facade
  (`from gensp_jax.deploy import route` inside `deploy/`) names the `__init__` and is a circle.
- The top-level `gensp_jax/__init__` runs before any module of the package, so it is never an
  implicit edge. It is the top layer: `import gensp_jax` or `from gensp_jax import X` (X not a
  submodule) from inside the package is an upward import.

Layers (`LAYERS`, lowest first; a module's layer is the longest entry its name starts with, the
last entry holding `gensp_jax/__init__` alone; a new module in no layer fails until it is given
one): a module may import from its own layer and the layers below; inside a layer the cycle
check is the only rule. `importlib.import_module` / `__import__` calls fail too: this test
cannot see what they import.
"""

from __future__ import annotations

import ast
import dataclasses
import os
import textwrap

import pytest

PACKAGE = "gensp_jax"
PACKAGE_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), PACKAGE)

# Lowest first. Each entry: (module prefixes, what the layer holds and why it sits here).
LAYERS = (
    (("gensp_jax.errors",), "ConfigError, NonFiniteState, declared ranges: imports nothing of ours"),
    (("gensp_jax.configs",), "the YAML configs (package data) and their search path: nothing of ours"),
    (("gensp_jax.sharding",), "mesh, lane and state shardings; the trainers take a LaneSharding"),
    (("gensp_jax.tasks",), "environments and task families (errors only)"),
    (("gensp_jax.oracles",), "exact optimum (LQR) and the classical baselines of linear families"),
    (("gensp_jax.policies",), "networks, context kinds, action distributions"),
    (("gensp_jax.train",), "trainers on one population member: tasks, policies, sharding"),
    (("gensp_jax.population",), "generalist + specialists trained together (train.base)"),
    (("gensp_jax.evaluate",), "returns and their estimators (oracles, train.rollout)"),
    (("gensp_jax.sweep_vmap",), "sweep points in one program (population, evaluate, train)"),
    (("gensp_jax.experiment",), "runs and sweeps: config schema, host loop, run directories, reports, CLIs"),
    (("gensp_jax.deploy",), "finished runs compared, routed, acted with, exported (reads experiment/)"),
    (("gensp_jax.api",), "the notebook API: train / load -> Result (experiment/ and deploy/ under one call)"),
    (("gensp_jax",), "the top-level facade `gensp_jax/__init__` only: nothing inside imports it"),
)

# Third-party packages a function may import on use, each with why. Times: `python -X importtime
# -c "import gensp_jax; import X"` on the 2-core CPU box (`import gensp_jax` itself ~0.8-1.1 s,
# none of these in it). Everything else is imported at the top, the standard library included;
# so are tqdm (~5 ms), yaml (already loaded), jax.export and jax.experimental.multihost_utils (<1 ms).
DEFERRED_IMPORTS = {
    "matplotlib": "~0.35-0.55 s (pyplot); only where a plot is drawn, mostly in the plot worker process",
    "scipy.stats": "~0.7-0.9 s; only when a sweep study computes its t-intervals",
    "orbax.checkpoint": "~0.15-0.25 s; only when a run saves or restores a checkpoint",
    "mujoco": "mujoco ~0.1-0.2 s, mujoco.mjx ~0.55-0.8 s; only the physics families use it",
    "brax": "~0.6-1.0 s; only the brax families and PPO's observation normalizer use it",
    "hydra": "~0.11 s with omegaconf; only where a run's config is composed (gensp-train, gensp-sweep)",
    "omegaconf": "~0.04 s; only where a config is composed or the router's YAML read (router is in every import)",
    "jax2onnx": "optional (the export extra, installed --no-deps), ~0.6 s; only gensp-export --format onnx",
    "onnx": "optional (the export extra); only ONNX export, and its absence is reported, not fatal",
    "onnxruntime": "optional (the export extra), ~0.05 s; only the ONNX parity check",
    "mujoco_playground": "optional (the playground extra), ~2-3 s; only family=playground",
    "tensorboardX": "~0.3 s; only a run with logger=tensorboard (and tests reading its event files)",
    "wandb": "optional (the wandb extra), ~1 s; only a run with logger=wandb",
    "mediapy": "optional (the video extra); only where gensp-render writes a video file",
    "imageio_ffmpeg": "optional (the video extra); its bundled ffmpeg binary, only where an mp4 is written",
}
# Modules allowed to import by name at run time, each with why: what they import is a user's
# module, which no check of this package's source could see.
DYNAMIC_IMPORTS = {
    "gensp_jax/tasks/registry.py": "a user's family builder, `family._target_=module:function`",
}

FUNCTION_KINDS = (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)


@dataclasses.dataclass(frozen=True)
class Import:
    """One import statement of module `src`, resolved to `names` (what it imports, dotted)."""

    src: str
    path: str
    line: int
    in_function: bool
    text: str
    names: tuple[str, ...]


@dataclasses.dataclass(frozen=True)
class Edge:
    src: str
    dst: str
    via: Import
    implicit: bool  # the __init__ of a package on the way to what `via` names

    def where(self) -> str:
        level = "function-level" if self.via.in_function else "module-level"
        how = f" (runs {self.dst}'s __init__)" if self.implicit else ""
        return f"{self.via.path}:{self.via.line}: {level} `{self.via.text}`{how}"


def discover(package_dir: str, package: str) -> dict[str, str]:
    """{dotted module name: file path} of every .py file under `package_dir`."""
    out = {}
    base = os.path.dirname(package_dir)
    for root, dirs, files in os.walk(package_dir):
        dirs[:] = sorted(d for d in dirs if d != "__pycache__" and not d.startswith("."))
        for f in sorted(files):
            if f.endswith(".py"):
                rel = os.path.relpath(os.path.join(root, f), base)[:-3].split(os.sep)
                if rel[-1] == "__init__":
                    rel = rel[:-1]
                out[".".join(rel)] = os.path.join(root, f)
    assert package in out, f"{package_dir} has no __init__.py"
    return out


def _is_package(path: str) -> bool:
    return os.path.basename(path) == "__init__.py"


def parse_imports(modules: dict[str, str], display_root: str) -> list[Import]:
    """Every import statement of every module (module level and inside functions), plus
    `importlib.import_module` / `__import__` calls (recorded with names `("<dynamic>",)`)."""
    out = []
    for name, path in modules.items():
        with open(path, encoding="utf-8") as f:
            source = f.read()
        tree = ast.parse(source, filename=path)
        shown = os.path.relpath(path, display_root)
        package = name if _is_package(path) else name.rpartition(".")[0]

        def visit(node, in_function):
            for child in ast.iter_child_nodes(node):
                inner = in_function or isinstance(child, FUNCTION_KINDS)
                if isinstance(child, (ast.Import, ast.ImportFrom)):
                    text = ast.unparse(child)
                    if isinstance(child, ast.Import):
                        names = tuple(a.name for a in child.names)
                    else:
                        if child.level:
                            parts = package.split(".")
                            base = ".".join(parts[:len(parts) - child.level + 1])
                            mod = f"{base}.{child.module}" if child.module else base
                        else:
                            mod = child.module
                        names = tuple(f"{mod}:{a.name}" for a in child.names)  # resolved below
                    out.append(Import(name, shown, child.lineno, in_function, text, names))
                elif isinstance(child, ast.Call):
                    fn = child.func
                    called = fn.attr if isinstance(fn, ast.Attribute) else getattr(fn, "id", None)
                    if called in ("import_module", "__import__"):
                        out.append(Import(name, shown, child.lineno, in_function,
                                          " ".join(ast.unparse(child).split()), ("<dynamic>",)))
                visit(child, inner)

        visit(tree, False)
    return out


def targets(imp: Import, modules: dict[str, str], package: str) -> list[tuple[str, bool]]:
    """[(module of the package, implicit)] that running `imp` imports (see the module docstring)."""
    found = []
    for entry in imp.names:
        mod, colon, attr = entry.partition(":")
        if colon:  # from mod import attr: the submodule mod.attr if there is one, else mod itself
            name = f"{mod}.{attr}" if f"{mod}.{attr}" in modules else mod
        else:
            name = mod
        if name != package and not name.startswith(package + "."):
            continue
        while name not in modules and "." in name:  # a name no file defines: its nearest module
            name = name.rpartition(".")[0]
        found.append((name, False))
        parts = name.split(".")
        for k in range(2, len(parts)):  # the __init__s on the way, gensp_jax's own excluded
            pkg = ".".join(parts[:k])
            if not (imp.src == pkg or imp.src.startswith(pkg + ".")):
                found.append((pkg, True))
    return list(dict.fromkeys(found))


def build_graph(package_dir: str = PACKAGE_DIR, package: str = PACKAGE):
    """(modules, imports, edges) of the package at `package_dir`."""
    modules = discover(package_dir, package)
    imports = parse_imports(modules, os.path.dirname(package_dir))
    edges = [Edge(imp.src, dst, imp, implicit) for imp in imports
             for dst, implicit in targets(imp, modules, package)]
    return modules, imports, edges


# ----------------------------------------------------------------------------- checks


def strongly_connected(nodes, succ) -> list[list[str]]:
    """Tarjan's strongly connected components (iterative), each sorted."""
    index, low, on_stack, stack, out = {}, {}, set(), [], []
    counter = [0]
    for root in sorted(nodes):
        if root in index:
            continue
        work = [(root, iter(sorted(succ.get(root, ()))))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(succ.get(w, ())))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    out.append(sorted(comp))
    return out


def shortest_loop(start: str, members: set[str], succ: dict[str, set[str]]) -> list[str] | None:
    """The shortest import loop `[start, ..., start]` inside `members` (breadth first)."""
    prev, frontier = {}, [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(succ.get(v, ())):
                if w == start:
                    path = [v]
                    while path[-1] != start:
                        path.append(prev[path[-1]])
                    return path[::-1] + [start]
                if w in members and w not in prev:
                    prev[w] = v
                    nxt.append(w)
        frontier = nxt
    return None


def cycles(edges: list[Edge], shown: int = 5) -> list[str]:
    """One message per circle (a strongly connected component of several modules, or a module
    importing itself): its members and its shortest loops (up to `shown`), each hop's import."""
    by_pair: dict[tuple[str, str], list[Edge]] = {}
    for e in edges:
        by_pair.setdefault((e.src, e.dst), []).append(e)
    succ: dict[str, set[str]] = {}
    for s, d in by_pair:
        succ.setdefault(s, set()).add(d)
    nodes = set(succ) | {d for ds in succ.values() for d in ds}
    out = []
    for comp in strongly_connected(nodes, succ):
        if len(comp) == 1 and comp[0] not in succ.get(comp[0], ()):
            continue
        loops = {}
        for start in comp:
            loop = shortest_loop(start, set(comp), succ)
            k = loop.index(min(loop[:-1]))  # one rotation per loop
            loops.setdefault(tuple(loop[k:-1] + loop[:k + 1]), None)
        text = []
        for loop in sorted(loops, key=lambda lp: (len(lp), lp))[:shown]:
            text.append("  " + " -> ".join(loop))
            text += [f"    {a} -> {b}: " + "; ".join(e.where() for e in by_pair[(a, b)])
                     for a, b in zip(loop, loop[1:])]
        more = f" ({len(loops) - shown} more loops)" if len(loops) > shown else ""
        out.append(f"import circle of {len(comp)} module(s) {{{', '.join(comp)}}}{more}:\n" + "\n".join(text))
    return out


def layer_of(module: str, layers=LAYERS) -> int | None:
    """Index in `layers` of the longest prefix of `module` (the last layer, the facade, matches
    only the package itself); None when no layer holds it."""
    best, best_len = None, -1
    for i, (prefixes, _) in enumerate(layers):
        for p in prefixes:
            facade = i == len(layers) - 1
            hit = module == p if facade else (module == p or module.startswith(p + "."))
            if hit and len(p) > best_len:
                best, best_len = i, len(p)
    return best


def layer_name(i: int, layers=LAYERS) -> str:
    return "/".join(layers[i][0])


def upward(edges: list[Edge], layers=LAYERS) -> list[str]:
    """One message per import from a lower layer into a higher one."""
    out = []
    for e in edges:
        a, b = layer_of(e.src, layers), layer_of(e.dst, layers)
        if a is not None and b is not None and b > a:
            out.append(f"{e.where()}: upward import: {e.src} (layer {layer_name(a, layers)}) -> "
                       f"{e.dst} (layer {layer_name(b, layers)})")
    return sorted(set(out))


def unlayered(modules, layers=LAYERS) -> list[str]:
    return [f"{m} ({path}) is in no layer of LAYERS; add it where it belongs"
            for m, path in sorted(modules.items()) if layer_of(m, layers) is None]


def deferred(imports: list[Import], package: str = PACKAGE, allowed=DEFERRED_IMPORTS) -> list[str]:
    """One message per function-level import that `allowed` does not name (any module of the
    package, the standard library, jax, ...) and per dynamic import (`importlib.import_module`)."""
    out = []
    for imp in imports:
        if imp.names == ("<dynamic>",):
            if os.path.relpath(imp.path, os.path.dirname(PACKAGE_DIR)) in DYNAMIC_IMPORTS:
                continue
            out.append(f"{imp.path}:{imp.line}: dynamic import `{imp.text}`: import at the top instead "
                       "(this test cannot see what it imports)")
            continue
        if not imp.in_function:
            continue
        for entry in imp.names:
            mod, colon, attr = entry.partition(":")
            full = f"{mod}.{attr}" if colon else mod
            ours = mod == package or mod.startswith(package + ".")
            if not ours and any(full == a or full.startswith(a + ".") or mod == a or mod.startswith(a + ".")
                                for a in allowed):
                continue
            what = "a module of the package" if ours else f"{mod.split('.')[0]!r}, not in DEFERRED_IMPORTS"
            out.append(f"{imp.path}:{imp.line}: function-level import of {what}: `{imp.text}`; "
                       "import it at the top (restructure if that makes a circle)")
            break
    return out


def _report(problems: list[str], what: str) -> str:
    return f"{len(problems)} {what}:\n" + "\n".join(problems)


# ----------------------------------------------------------------------------- the package


@pytest.fixture(scope="module")
def graph():
    return build_graph()


RULES = {  # rule -> (what it reads of the graph, what a violation is called)
    "circles": (lambda g: cycles(g[2]), "import circle(s)"),
    "upward": (lambda g: upward(g[2]), "upward import(s) (see LAYERS)"),
    "layers": (lambda g: unlayered(g[0]), "module(s) without a layer"),
    "function_level": (lambda g: deferred(g[1]), "function-level import(s) (see DEFERRED_IMPORTS)"),
}


@pytest.mark.parametrize("rule", RULES)
def test_the_package_keeps_the_import_rules(graph, rule):
    check, what = RULES[rule]
    problems = check(graph)
    assert not problems, _report(problems, what)


def test_deferred_imports_are_third_party():
    for name, why in DEFERRED_IMPORTS.items():
        assert not (name == PACKAGE or name.startswith(PACKAGE + ".")), name
        assert why.strip(), f"{name}: say why it may be imported on use"


# ----------------------------------------------------------------------------- the checker itself


def _fake_package(tmp_path, files: dict[str, str]) -> str:
    root = tmp_path / "fakepkg"
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text))
    return str(root)


FAKE_LAYERS = (
    (("fakepkg.low",), "lowest"),
    (("fakepkg.sub",), "a subpackage with a facade"),
    (("fakepkg.mid",), "middle"),
    (("fakepkg.high",), "highest module"),
    (("fakepkg",), "facade"),
)


def test_checker_finds_circles_upward_and_function_level_imports(tmp_path):
    root = _fake_package(tmp_path, {
        "__init__.py": "from fakepkg.high import run\n",
        "low.py": "import json\n\nfrom fakepkg.mid import helper  # upward, and a circle with mid\n",
        "mid.py": "def helper():\n    from fakepkg import low  # function-level, closes the circle\n"
                  "    import matplotlib.pyplot\n    import sys\n",
        "high.py": "from . import mid\nfrom fakepkg.sub import child\n\ndef run():\n    pass\n",
        "sub/__init__.py": "from fakepkg.sub.child import VALUE\nfrom fakepkg.sub.other import OTHER\n",
        "sub/child.py": "VALUE = 1\n",
        "sub/other.py": "from fakepkg.sub import VALUE  # a name from its own facade: circle\nOTHER = 2\n",
        "sub/leaf.py": "from fakepkg.sub import child  # a sibling through the package path: no circle\n"
                       "from fakepkg import run  # the top-level facade: upward\n",
    })
    modules, imports, edges = build_graph(root, "fakepkg")
    assert sorted(modules) == ["fakepkg", "fakepkg.high", "fakepkg.low", "fakepkg.mid", "fakepkg.sub",
                               "fakepkg.sub.child", "fakepkg.sub.leaf", "fakepkg.sub.other"]
    pairs = {(e.src, e.dst, e.implicit) for e in edges}
    assert ("fakepkg.high", "fakepkg.mid", False) in pairs  # relative import resolved
    assert ("fakepkg.high", "fakepkg.sub.child", False) in pairs  # `from pkg import submodule`
    assert ("fakepkg.high", "fakepkg.sub", True) in pairs  # ... runs the subpackage's __init__
    assert ("fakepkg.sub.leaf", "fakepkg.sub.child", False) in pairs
    assert not any(e.src.startswith("fakepkg.sub.") and e.dst == "fakepkg.sub" and e.implicit for e in edges)
    assert ("fakepkg.sub.other", "fakepkg.sub", False) in pairs  # a name: the facade itself

    circles = cycles(edges)
    assert len(circles) == 2, circles
    low_mid = next(c for c in circles if "fakepkg.low" in c)
    assert "  fakepkg.low -> fakepkg.mid -> fakepkg.low\n" in low_mid
    assert "low.py:3: module-level" in low_mid and "mid.py:2: function-level" in low_mid
    facade = next(c for c in circles if "fakepkg.sub.other" in c)
    assert "{fakepkg.sub, fakepkg.sub.other}" in facade

    up = upward(edges, FAKE_LAYERS)
    assert any("low.py:3" in u and "fakepkg.low (layer fakepkg.low) -> fakepkg.mid (layer fakepkg.mid)" in u
               for u in up), up
    assert any("leaf.py:2" in u and "-> fakepkg (layer fakepkg)" in u for u in up), up
    assert not any("high.py" in u or "mid.py" in u for u in up), up  # downward or in-layer
    assert len(up) == 2, up

    fn = deferred(imports, "fakepkg", {"matplotlib": "heavy"})
    assert len(fn) == 2, fn
    assert any("mid.py:2: function-level import of a module of the package" in f for f in fn)
    assert any("mid.py:4" in f and "'sys', not in DEFERRED_IMPORTS" in f for f in fn)

    assert unlayered(modules, FAKE_LAYERS) == []
    assert unlayered({"fakepkg.new": "new.py"}, FAKE_LAYERS)  # the facade layer matches only itself


def test_checker_passes_a_clean_package(tmp_path):
    root = _fake_package(tmp_path, {
        "__init__.py": "from fakepkg.high import run\nfrom fakepkg.sub import VALUE\n",
        "low.py": "X = 1\n",
        "mid.py": "from fakepkg.low import X\n",
        "high.py": "from fakepkg import mid\n\ndef run():\n    import matplotlib\n",
        "sub/__init__.py": "from fakepkg.sub.child import VALUE\n",
        "sub/child.py": "from fakepkg.low import X\nVALUE = X\n",
    })
    modules, imports, edges = build_graph(root, "fakepkg")
    assert cycles(edges) == []
    assert upward(edges, FAKE_LAYERS) == []
    assert deferred(imports, "fakepkg", {"matplotlib": "heavy"}) == []
