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


def test_broken_entry_falls_back_to_tracing_and_heals(tmp_path):
    reference = run_twice(compile_plain(step, (fresh_state(), XS)))
    cache = ProgramCache(str(tmp_path), {})
    cache.compile("step", step, (fresh_state(), XS))
    (path,) = glob.glob(str(tmp_path / "*.bin"))
    with open(path, "wb") as f:
        f.write(b"not a serialized export")
    program = ProgramCache(str(tmp_path), {}).compile("step", step, (fresh_state(), XS))
    assert program.status == "miss"  # a damaged entry is traced again and written anew
    assert leaves_equal(run_twice(program), reference)
    assert ProgramCache(str(tmp_path), {}).compile("step", step, (fresh_state(), XS)).status == "hit"
    # A missing .json beside a .bin is a miss, not an error.
    os.remove(path[:-4] + ".json")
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
    sizes = [os.path.getsize(base(a) + ".bin") + os.path.getsize(base(a) + ".json") for a in programs[:3]]
    cap = sizes[1] + sizes[2] + max(sizes) // 2  # room for two entries of these, not three
    assert store(programs[0], 400) == "hit"  # the oldest entry used again: now the newest
    assert store(programs[3], 500) == "miss"  # stored, then the least recently used evicted
    assert kept() == [0, 3] and len(glob.glob(os.path.join(d, "*.json"))) == 2
    # An entry larger than the cap alone still stays: the run that stored it uses it.
    cap = 1
    assert store(programs[1], 600) == "miss"
    assert kept() == [1]


def test_planted_entries_never_run_code(tmp_path):
    """An entry is data: a pickle payload where the old format kept its `.tree`, and a `.json`
    naming a callable outside the trusted packages, both planted under the real key, never run
    (the first is never opened, the second is refused) and the program still computes the same."""
    reference = run_twice(compile_plain(step, (fresh_state(), XS)))
    cache = ProgramCache(str(tmp_path), {})
    cache.compile("step", step, (fresh_state(), XS))
    base = os.path.join(str(tmp_path), cache.key("step", (fresh_state(), XS)))
    marker = tmp_path / "payload_ran"

    class Payload:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    import json
    import pickle

    with open(base + ".tree", "wb") as f:
        pickle.dump(Payload(), f)
    assert ProgramCache(str(tmp_path), {}).compile("step", step, (fresh_state(), XS)).status == "hit"
    with open(base + ".json") as f:
        entry = json.load(f)
    entry["tree"] = ["posix:system", f"touch {marker}", []]
    with open(base + ".json", "w") as f:
        json.dump(entry, f)
    program = ProgramCache(str(tmp_path), {}).compile("step", step, (fresh_state(), XS))
    assert program.status == "miss"  # refused like a damaged entry, and written anew
    assert leaves_equal(run_twice(program), reference)
    assert not marker.exists()
    assert ProgramCache(str(tmp_path), {}).compile("step", step, (fresh_state(), XS)).status == "hit"


def test_tree_json_round_trip_of_train_states(scalar_spec):
    """Every node type of a real population state (flax dataclasses, optax named tuples, dicts,
    None) survives `tree_to_json` -> JSON text -> `tree_from_json`."""
    import json

    from gensp_jax.experiment.programs import tree_from_json, tree_to_json
    from gensp_jax.policies.networks import PolicyConfig
    from gensp_jax.population import make_population
    from gensp_jax.train.diffrollout import DiffRolloutConfig, make_diffrollout

    env, n = scalar_spec.env, scalar_spec.train.n_tasks
    policy = PolicyConfig()
    make = lambda specialist, episodes: make_diffrollout(DiffRolloutConfig(updates=2), env,
                                                         policy.build(env.act_dim, n, specialist=specialist), episodes)
    trainer = make_population(make(False, 8), make(True, 2))
    state = jax.eval_shape(trainer.init, jax.random.PRNGKey(0), scalar_spec.train)
    tree = jax.tree.structure(state)
    assert tree_from_json(json.loads(json.dumps(tree_to_json(tree)))) == tree
