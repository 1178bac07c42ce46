"""PolicyNet: every context x head combination, what each output depends on, multihead isolation,
the head penalty, and the specialist build."""

import functools
import itertools

import jax
import numpy as np
import pytest

from gensp_jax.policies.networks import CONTEXTS, HEADS, PolicyConfig, PolicyNet, head_penalty

OBS, DESC, ACT, N_TASKS = 3, 2, 2, 3
BATCH = 4  # every test uses this batch, so each net compiles for two input shapes only


@functools.lru_cache(maxsize=None)
def _net(context, head, n_tasks=N_TASKS):
    return PolicyNet(act_dim=ACT, n_tasks=n_tasks, encoder=(6,), context=context, context_dim=4,
                     context_hidden=(5,), head=head, head_hidden=(7,))


# Jitted init / apply: eager flax dispatch compiles every op for every new shape (~0.5-1 s per
# call on a 2-core CPU); one jit per net and input shape is ~0.08 s.
@functools.lru_cache(maxsize=None)
def _jit_init(net):
    return jax.jit(net.init)


@functools.lru_cache(maxsize=None)
def _jit_apply(net):
    return jax.jit(net.apply)


def _init(net, seed=0):
    return _jit_init(net)(jax.random.PRNGKey(seed), np.zeros(OBS, np.float32), np.zeros((), np.int32),
                          np.zeros(DESC, np.float32))


def _jitter(params, seed=1, scale=0.3):
    """Perturb every leaf, so zero-initialized parts (FiLM kernel, head biases) are active."""
    rng = np.random.default_rng(seed)
    noise = lambda x: scale * rng.standard_normal(x.shape).astype(np.float32)
    return jax.tree.map(lambda x: np.asarray(x) + noise(x), params)


def _inputs(batch, seed=2):
    rng = np.random.default_rng(seed)
    # host numpy: eager jnp ops would each compile for every new shape
    return (rng.standard_normal(batch + (OBS,)).astype(np.float32),
            rng.integers(0, N_TASKS, batch).astype(np.int32),
            rng.standard_normal(batch + (DESC,)).astype(np.float32))


def _apply(net, *args):
    """Jitted apply, returned as host numpy."""
    return np.asarray(_jit_apply(net)(*args))


# instruction reads token ids of a family's vocabulary: tests/test_cnn.py, tests/test_export_images.py
VECTOR_CONTEXTS = tuple(c for c in CONTEXTS if c != "instruction")
COMBOS = list(itertools.product(VECTOR_CONTEXTS, HEADS))


def test_all_combinations_listed():
    assert set(CONTEXTS) == {"none", "task_id", "one_hot", "descriptor", "instruction"}
    assert set(HEADS) == {"concat", "multihead", "film"}


def test_which_parameter_shapes_depend_on_n():
    """`shapes_depend_on_n` (what lets a sweep pad N) says exactly which nets' shapes change with N."""
    shapes = lambda net: [x.shape for x in jax.tree.leaves(jax.eval_shape(
        net.init, jax.random.PRNGKey(0), np.zeros(OBS, np.float32), np.zeros((), np.int32), np.zeros(DESC, np.float32)))]
    for context, head in COMBOS:
        cfg = PolicyConfig(encoder=(6,), context=context, context_dim=4, context_hidden=(5,), head=head, head_hidden=(7,))
        assert (shapes(cfg.build(ACT, 2)) != shapes(cfg.build(ACT, 3))) == cfg.shapes_depend_on_n(), (context, head)


@pytest.mark.parametrize("context,head", COMBOS)
def test_shapes_batched_and_unbatched(context, head):
    net = _net(context, head)
    params = _jitter(_init(net))
    obs, tid, desc = _inputs((BATCH,))
    out = _apply(net, params, obs, tid, desc)
    assert out.shape == (BATCH, ACT) and out.dtype == np.float32 and np.isfinite(out).all()
    # the module's own broadcasting over a leading axis == the unbatched call on each row
    rows = np.stack([_apply(net, params, obs[r], tid[r], desc[r]) for r in range(BATCH)])
    assert rows.shape == (BATCH, ACT)
    np.testing.assert_allclose(out, rows, rtol=1e-5, atol=1e-6)
    # any number of leading axes (shape only: no extra compile)
    obs2, tid2, desc2 = _inputs((2, 3))
    assert jax.eval_shape(net.apply, params, obs2, tid2, desc2).shape == (2, 3, ACT)


@pytest.mark.parametrize("context,head", COMBOS)
def test_output_depends_on_exactly_the_right_inputs(context, head):
    """task_id reaches the output through a task_id / one_hot context or the multihead's
    per-task heads; the descriptor only through a descriptor context. Everything else must be
    ignored exactly (bitwise)."""
    net = _net(context, head)
    params = _jitter(_init(net))
    obs, _, desc = _inputs((BATCH,))
    tid = np.arange(BATCH, dtype=np.int32) % N_TASKS
    base = _apply(net, params, obs, tid, desc)
    other_tid = _apply(net, params, obs, ((tid + 1) % N_TASKS).astype(np.int32), desc)
    other_desc = _apply(net, params, obs, tid, desc + 1.0)
    uses_tid = context in ("task_id", "one_hot") or head == "multihead"
    uses_desc = context == "descriptor"
    if uses_tid:
        assert float(np.min(np.max(np.abs(other_tid - base), axis=-1))) > 1e-4  # every row moves
    else:
        np.testing.assert_array_equal(other_tid, base)
    if uses_desc:
        assert float(np.min(np.max(np.abs(other_desc - base), axis=-1))) > 1e-4
    else:
        np.testing.assert_array_equal(other_desc, base)
    assert float(np.max(np.abs(_apply(net, params, obs + 1.0, tid, desc) - base))) > 1e-4


def test_film_is_identity_at_init():
    """The FiLM kernel starts at zero, so at init the context cannot change the output."""
    net = _net("task_id", "film")
    params = _init(net)
    obs, _, desc = _inputs((BATCH,))
    tid = np.arange(BATCH, dtype=np.int32) % N_TASKS
    other = ((tid + 1) % N_TASKS).astype(np.int32)
    np.testing.assert_array_equal(_apply(net, params, obs, tid, desc), _apply(net, params, obs, other, desc))


@pytest.mark.parametrize("context", VECTOR_CONTEXTS)
def test_multihead_heads_are_isolated(context):
    net = _net(context, "multihead")
    params = _jitter(_init(net))
    assert params["params"]["heads_w"].shape == (N_TASKS, 7, ACT)
    assert params["params"]["heads_b"].shape == (N_TASKS, ACT)
    obs, _, desc = _inputs((BATCH,))
    tid = np.arange(BATCH, dtype=np.int32) % N_TASKS  # every task appears
    base = _apply(net, params, obs, tid, desc)
    for i in range(N_TASKS):
        p = jax.tree.map(np.copy, params)
        p["params"]["heads_w"][i] += 1.0
        p["params"]["heads_b"][i] += 1.0
        out = _apply(net, p, obs, tid, desc)
        mine = np.asarray(tid == i)
        assert float(np.min(np.max(np.abs(out[mine] - base[mine]), axis=-1))) > 1e-3
        np.testing.assert_array_equal(out[~mine], base[~mine])


def test_head_penalty():
    params = _jitter(_init(_net("one_hot", "multihead")))
    w = np.asarray(params["params"]["heads_w"], np.float64)
    expected = float(np.sum(w**2))
    assert expected > 0
    np.testing.assert_allclose(head_penalty(params), expected, rtol=1e-6)
    np.testing.assert_allclose(head_penalty(params["params"]), expected, rtol=1e-6)  # unwrapped too
    # differentiable, with gradient 2 w on the heads and 0 elsewhere
    g = jax.grad(head_penalty)(params)
    np.testing.assert_allclose(g["params"]["heads_w"], 2 * w, rtol=1e-6)
    assert all(float(np.max(np.abs(x))) == 0.0 for k, v in g["params"].items() if k != "heads_w"
               for x in jax.tree.leaves(v))
    for head in ("concat", "film"):
        assert float(head_penalty(_init(_net("one_hot", head)))) == 0.0


@pytest.mark.parametrize("head", HEADS)
@pytest.mark.parametrize("context", ["task_id", "one_hot", "descriptor"])
def test_specialist_build_ignores_task_id_and_descriptor(context, head):
    cfg = PolicyConfig(encoder=(6,), context=context, context_dim=4, context_hidden=(5,), head=head,
                       head_hidden=(7,))
    net = cfg.build(ACT, n_tasks=5, specialist=True)
    assert net.context == "none" and net.n_tasks == 1 and net.head == head
    gen = cfg.build(ACT, n_tasks=5)
    assert gen.context == context and gen.n_tasks == 5
    params = _jitter(_init(net))
    assert not jax.tree.leaves(params["params"].get("context", {}))  # no context parameters
    obs, _, desc = _inputs((BATCH,))
    base = _apply(net, params, obs, np.zeros(BATCH, np.int32), desc)
    # Evaluation passes each task's own id (here up to 3) to its specialist: the single head is
    # used for any id (a multihead specialist relies on JAX clamping the out-of-range gather).
    ids = np.arange(BATCH, dtype=np.int32)
    np.testing.assert_array_equal(_apply(net, params, obs, ids, desc + 5.0), base)


@pytest.mark.parametrize("head", HEADS)
def test_value_head(head):
    """value_head=True: (action [..., act_dim], value [...]) from a second head of the same type;
    the head penalty counts only the action heads' w_i."""
    net = PolicyNet(act_dim=ACT, n_tasks=N_TASKS, encoder=(6,), context="task_id", head=head,
                    head_hidden=(7,), value_head=True)
    params = _jitter(_init(net))
    obs, tid, desc = _inputs((BATCH,))
    out, value = _jit_apply(net)(params, obs, tid, desc)
    assert out.shape == (BATCH, ACT) and value.shape == (BATCH,)
    p = params["params"]
    if head == "multihead":
        assert p["value_heads_w"].shape == (N_TASKS, 7, 1)
        np.testing.assert_allclose(head_penalty(params), np.sum(np.asarray(p["heads_w"], np.float64) ** 2),
                                   rtol=1e-6)
    else:
        assert float(head_penalty(params)) == 0.0


def test_unknown_context_or_head_raises():
    with pytest.raises(ValueError, match="policy.context"):
        _init(_net("bogus", "concat"))
    with pytest.raises(ValueError, match="policy.head"):
        _init(_net("none", "bogus"))


@pytest.mark.parametrize("context", ["none", "descriptor"])
def test_linear_skip_is_a_context_dependent_gain(context):
    """skip_dim: out[:, :skip_dim] = head(...) + obs @ (W_0 + D z_c), the other outputs (e.g.
    state-dependent log-stds) untouched; W_0 = D = 0 at init, so it starts as the plain net."""
    kw = dict(act_dim=ACT + 1, n_tasks=N_TASKS, encoder=(6,), context=context, context_dim=4,
              context_hidden=(5,), head="concat", head_hidden=(7,))
    plain, skip = PolicyNet(**kw), PolicyNet(**kw, skip_dim=ACT)
    obs, tid, desc = _inputs((BATCH,))
    without_skip = lambda p: {"params": {k: v for k, v in p["params"].items() if not k.startswith("skip")}}
    params = _init(skip)
    np.testing.assert_array_equal(_apply(skip, params, obs, tid, desc),
                                  _apply(plain, without_skip(params), obs, tid, desc))
    params = _jitter(params)
    p = params["params"]
    base = _apply(plain, without_skip(params), obs, tid, desc)
    out, inter = jax.jit(lambda *a: skip.apply(params, *a, capture_intermediates=True))(obs, tid, desc)
    z = np.asarray(inter["intermediates"]["context"]["__call__"][0], np.float64)    # [B, dim z]
    w = np.asarray(p["skip_w"], np.float64)[None] + (
        (z @ np.asarray(p["skip_gain"]["kernel"], np.float64)).reshape(BATCH, OBS, ACT)
        if context != "none" else 0.0)
    assert ("skip_gain" in p) == (context != "none")
    # the two nets compile to different programs: equal up to float32 rounding (a few ulps)
    np.testing.assert_allclose(np.asarray(out)[:, ACT:], base[:, ACT:], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(out)[:, :ACT] - base[:, :ACT], np.einsum("bo,boa->ba", obs, w),
                               rtol=1e-5, atol=1e-5)


def test_linear_skip_build():
    """PolicyConfig(linear_skip=True) feeds the action outputs; a critic build has no skip."""
    cfg = PolicyConfig(context="descriptor", linear_skip=True)
    assert cfg.build(ACT, N_TASKS).skip_dim == ACT
    assert cfg.build(2 * ACT, N_TASKS, skip_dim=ACT).skip_dim == ACT
    assert cfg.build(1, N_TASKS, critic=True).skip_dim == 0
    assert PolicyConfig().build(ACT, N_TASKS).skip_dim == 0
