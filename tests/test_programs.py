"""The traced-program cache (`jax.export`): a hit runs the same computation as plain `jax.jit`
(bitwise: the same StableHLO compiled by the same XLA), keys separate what must not share a
program, and a broken entry falls back to tracing instead of failing the run."""

from __future__ import annotations

import glob
import os

import jax
import jax.numpy as jnp
import numpy as np

from gensp_jax.experiment.programs import ProgramCache, compile_plain


def step(state, xs):
    """A small stand-in for a training chunk: a pytree state (with a weak-typed scalar counter)
    updated by a scan over `xs`, plus per-step metrics."""

    def body(s, x):
        w = s["w"] - 0.1 * jnp.tanh(s["w"] * x)
        return {"w": w, "n": s["n"] + 1}, {"loss": jnp.sum(w ** 2), "x": x}

    return jax.lax.scan(body, state, xs)


def fresh_state():
    return {"w": jnp.linspace(-1.0, 1.0, 6, dtype=jnp.float32).reshape(2, 3), "n": jnp.asarray(0) + 0}


XS = jnp.arange(4, dtype=jnp.float32)[:, None, None] * 0.3 + 0.1


def leaves_equal(a, b):
    return jax.tree.structure(a) == jax.tree.structure(b) and all(
        np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def run_twice(program):
    state, m1 = program(fresh_state(), XS)
    state, m2 = program(state, XS)  # its own outputs fed back, as the host loop does
    return state, (m1, m2)


def test_miss_then_hit_equal_plain_jit(tmp_path):
    reference = run_twice(compile_plain(step, (fresh_state(), XS)))
    miss = ProgramCache(str(tmp_path), {"lr": 0.1}).compile("step", step, (fresh_state(), XS), donate_argnums=(0,))
    assert miss.status == "miss" and len(glob.glob(str(tmp_path / "*.bin"))) == 1
    hit = ProgramCache(str(tmp_path), {"lr": 0.1}).compile("step", step, (fresh_state(), XS), donate_argnums=(0,))
    assert hit.status == "hit"
    assert leaves_equal(run_twice(miss), reference) and leaves_equal(run_twice(hit), reference)
    # The output structure and avals (weak types included) are those jax.eval_shape traces.
    expected = jax.eval_shape(step, fresh_state(), XS)
    assert jax.tree.structure(hit.out_shapes) == jax.tree.structure(expected)
    for got, want in zip(jax.tree.leaves(hit.out_shapes), jax.tree.leaves(expected)):
        assert (got.shape, got.dtype, got.weak_type) == (want.shape, want.dtype, want.weak_type)
    # Donation reaches the flat program: the donated state's buffers are consumed.
    state = fresh_state()
    hit(state, XS)
    assert state["w"].is_deleted() and not XS.is_deleted()


def test_keys_separate_context_name_and_shapes(tmp_path):
    d = str(tmp_path)
    args = (fresh_state(), XS)
    cache = ProgramCache(d, {"lr": 0.1})
    keys = {cache.key("step", args), cache.key("other", args), ProgramCache(d, {"lr": 0.2}).key("step", args),
            ProgramCache(d, {"lr": 0.1}, source="edited").key("step", args),
            cache.key("step", (fresh_state(), XS[:3])),
            cache.key("step", ({"w": args[0]["w"], "n": jnp.asarray(0, jnp.int32)}, XS))}  # not weak
    assert len(keys) == 6
    assert ProgramCache(d, {"lr": 0.1}).key("step", args) == cache.key("step", args)  # stable


def test_broken_entry_falls_back_to_tracing(tmp_path):
    reference = run_twice(compile_plain(step, (fresh_state(), XS)))
    cache = ProgramCache(str(tmp_path), {})
    cache.compile("step", step, (fresh_state(), XS))
    (path,) = glob.glob(str(tmp_path / "*.bin"))
    with open(path, "wb") as f:
        f.write(b"not a serialized export")
    program = ProgramCache(str(tmp_path), {}).compile("step", step, (fresh_state(), XS))
    assert program.status.startswith("error: ")
    assert leaves_equal(run_twice(program), reference)
    # A missing .tree beside a .bin is a miss, not an error.
    os.remove(path[:-4] + ".tree")
    assert ProgramCache(str(tmp_path), {}).compile("step", step, (fresh_state(), XS)).status == "miss"


def test_cap_evicts_the_least_recently_used_and_keeps_the_new_entry(tmp_path):
    """`max_bytes`: after a store, the oldest-used entries go until the rest fit; a hit is a use."""
    d = str(tmp_path)
    programs = [(fresh_state(), XS[:k]) for k in (1, 2, 3, 4)]  # four scan lengths: four entries
    base = lambda args: os.path.join(d, ProgramCache(d, {}).key("step", args))

    def store(args, when):
        program = ProgramCache(d, {}, max_bytes=cap).compile("step", step, args)
        os.utime(base(args) + ".bin", (when, when))
        return program.status

    def kept():
        stored = {os.path.basename(p)[:-4] for p in glob.glob(os.path.join(d, "*.bin"))}
        return [i for i, a in enumerate(programs) if os.path.basename(base(a)) in stored]

    cap = None
    assert [store(a, when) for a, when in zip(programs[:3], (100, 200, 300))] == ["miss"] * 3
    sizes = [os.path.getsize(base(a) + ".bin") + os.path.getsize(base(a) + ".tree") for a in programs[:3]]
    cap = sizes[1] + sizes[2] + max(sizes) // 2  # room for two entries of these, not three
    assert store(programs[0], 400) == "hit"  # the oldest entry used again: now the newest
    assert store(programs[3], 500) == "miss"  # stored, then the least recently used evicted
    assert kept() == [0, 3] and len(glob.glob(os.path.join(d, "*.tree"))) == 2
    # An entry larger than the cap alone still stays: the run that stored it uses it.
    cap = 1
    assert store(programs[1], 600) == "miss"
    assert kept() == [1]
