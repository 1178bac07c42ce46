"""Differentiable-rollout training: gradients vs finite differences, the trainer's loss, vmapped
specialists == solo training, stratified lanes, and the non-finite guard."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from gensp_jax import evaluate
from gensp_jax.oracles import lqr
from gensp_jax.policies.networks import PolicyConfig
from gensp_jax.population import make_chunk, make_population, vmap_trainer
from gensp_jax.tasks import scalar_linear
from gensp_jax.train.base import skip_nonfinite
from gensp_jax.train.diffrollout import DiffRolloutConfig, make_diffrollout
from gensp_jax.train.rollout import family_returns, lane_tasks

HORIZON = 10
EPISODES = 10  # a multiple of N = 5: stratified lanes give 2 per task
CHUNK = 3


@pytest.fixture(scope="module")
def spec():
    return scalar_linear(horizon=HORIZON)


@pytest.fixture(scope="module")
def cfg():
    return DiffRolloutConfig(updates=20, lr=1e-2, lr_schedule="constant")


@pytest.fixture(scope="module")
def generalist(spec, cfg):
    """Generalist net (task_id embedding, concat head) and its jitted trainer functions."""
    net = PolicyConfig(context="task_id", head="concat", head_hidden=(8,)).build(1, spec.train.n_tasks)
    trainer = make_diffrollout(cfg, spec.env, net, EPISODES)
    return net, trainer, jax.jit(trainer.update)


def _loss(net, env, family, params, key):
    """The generalist loss re-created from the public pieces, with make_diffrollout's key use."""
    key_tasks, key_lanes = jax.random.split(key)
    tasks = lane_tasks(key_tasks, family, EPISODES, "stratified")
    act = lambda obs, tid, desc, t: net.apply(params, obs, tid, desc)
    return -jnp.mean(family_returns(env, act, family, tasks, jax.random.split(key_lanes, EPISODES)))


@pytest.fixture(scope="module")
def loss_and_grad(spec, generalist):
    """jit(value_and_grad) of the re-created loss in (params, family, key); the family is a jit
    ARGUMENT, as in the trainer (its leaves may be host numpy arrays). Compiled once per dtype."""
    net = generalist[0]
    return jax.jit(jax.value_and_grad(lambda p, fam, key: _loss(net, spec.env, fam, p, key)))


def _tree_dot(a, b):
    return sum(jnp.vdot(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def _tree_axpy(alpha, x, y):
    return jax.tree.map(lambda u, v: v + alpha * u, x, y)


def _max_abs_diff(a, b):
    return max(float(jnp.max(jnp.abs(x - y))) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


# ----------------------------------------------------------------------------- gradients


def test_update_reports_the_rollout_loss_and_its_gradient(spec, generalist, loss_and_grad):
    _, trainer, update = generalist
    state = trainer.init(jax.random.PRNGKey(0), spec.train)
    new_state, metrics = update(state, spec.train)
    _, key_loss = jax.random.split(state.key)
    loss, grads = loss_and_grad(state.params, spec.train, key_loss)
    np.testing.assert_allclose(metrics["loss"], loss, rtol=1e-6)
    np.testing.assert_allclose(metrics["mean_return"], -loss, rtol=1e-6)
    np.testing.assert_allclose(metrics["grad_norm"], optax.tree.norm(grads), rtol=1e-5)
    assert float(metrics["nonfinite"]) == 0.0 and int(new_state.step) == 1
    assert _max_abs_diff(new_state.params, state.params) > 0


def test_rollout_gradient_matches_finite_differences_float32(spec, generalist, loss_and_grad):
    """Central differences in float32 at eps = 1e-3 along unit directions: rounding of the loss
    (f ~ 42 at this init, ulp 4e-6, a few ulps of accumulated error) over 2 eps is ~1e-2
    absolute against |grad| ~ 190, i.e. ~5e-5 relative; truncation eps^2 |f'''| / 6 is smaller
    (at eps = 1e-2 it measured 1.4e-4). Measured at 1e-3: <= 2.6e-5; the bound 2e-3 |grad| is
    ~40x that (1e-2 was the brief's suggestion). The error is scaled by |grad| (the scale of
    every directional derivative), so a nearly orthogonal random direction cannot make the
    check vacuous or flaky."""
    trainer = generalist[1]
    params = trainer.init(jax.random.PRNGKey(1), spec.train).params
    key = jax.random.PRNGKey(2)
    f = lambda p: loss_and_grad(p, spec.train, key)[0]
    g = loss_and_grad(params, spec.train, key)[1]
    g_norm = float(optax.tree.norm(g))
    assert g_norm > 1.0  # a non-degenerate gradient at init (measured ~190)
    leaves, treedef = jax.tree.flatten(params)
    ks = jax.random.split(jax.random.PRNGKey(3), len(leaves))
    rand = jax.tree.unflatten(treedef, [jax.random.normal(k, x.shape) for k, x in zip(ks, leaves)])
    eps = 1e-3
    for v in (jax.tree.map(lambda x: x / g_norm, g), rand):
        v = jax.tree.map(lambda x, n=float(optax.tree.norm(v)): x / n, v)
        fd = (float(f(_tree_axpy(eps, v, params))) - float(f(_tree_axpy(-eps, v, params)))) / (2 * eps)
        assert abs(fd - float(_tree_dot(g, v))) < 2e-3 * g_norm, (fd, float(_tree_dot(g, v)), g_norm)


def test_rollout_gradient_matches_finite_differences_float64(spec, generalist, loss_and_grad):
    """Same check in float64 (locally enabled): truncation ~ eps^2 = 1e-10 and rounding
    ~ 1e-16 / eps = 1e-11 at eps = 1e-5, so relative agreement 1e-6 is ~4 orders of slack."""
    trainer = generalist[1]
    with jax.enable_x64(True):
        params = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64),
                              trainer.init(jax.random.PRNGKey(1), spec.train).params)
        to64 = lambda x: jnp.asarray(x, jnp.float64)
        fam = spec.train.replace(params=jax.tree.map(to64, spec.train.params),
                                 descriptor=jnp.asarray(spec.train.descriptor, jnp.float64))
        key = jax.random.PRNGKey(2)
        f = lambda p: loss_and_grad(p, fam, key)[0]
        g = loss_and_grad(params, fam, key)[1]
        assert jax.tree.leaves(g)[0].dtype == jnp.float64
        g_norm = float(optax.tree.norm(g))
        leaves, treedef = jax.tree.flatten(params)
        ks = jax.random.split(jax.random.PRNGKey(3), len(leaves))
        v = jax.tree.unflatten(treedef, [jax.random.normal(k, x.shape, jnp.float64)
                                         for k, x in zip(ks, leaves)])
        v = jax.tree.map(lambda x, n=float(optax.tree.norm(v)): x / n, v)
        eps = 1e-5
        fd = (float(f(_tree_axpy(eps, v, params))) - float(f(_tree_axpy(-eps, v, params)))) / (2 * eps)
        assert abs(fd - float(_tree_dot(g, v))) < 1e-6 * g_norm, (fd, float(_tree_dot(g, v)), g_norm)


def test_remat_and_unroll_do_not_change_loss_or_gradient(spec, generalist, loss_and_grad):
    """`remat` (recompute activations in the backward pass) and `unroll` (steps per scan trip)
    are performance knobs: same math, so loss and gradient agree to float32 rounding."""
    net, trainer, _ = generalist
    params = trainer.init(jax.random.PRNGKey(1), spec.train).params
    key = jax.random.PRNGKey(2)

    def loss_fast(p, fam, key):
        key_tasks, key_lanes = jax.random.split(key)
        tasks = lane_tasks(key_tasks, fam, EPISODES, "stratified")
        act = lambda obs, tid, desc, t: net.apply(p, obs, tid, desc)
        return -jnp.mean(family_returns(spec.env, act, fam, tasks, jax.random.split(key_lanes, EPISODES),
                                        remat=True, unroll=2))

    loss_ref, g_ref = loss_and_grad(params, spec.train, key)
    loss, g = jax.jit(jax.value_and_grad(loss_fast))(params, spec.train, key)
    np.testing.assert_allclose(loss, loss_ref, rtol=1e-6)
    assert _max_abs_diff(g, g_ref) < 1e-5 * float(optax.tree.norm(g_ref))


# ----------------------------------------------------------------------------- specialists


@pytest.fixture(scope="module")
def specialists(spec, cfg):
    """The specialist trainer (context none, one task), its vmapped chunk (jitted once)."""
    net = PolicyConfig(context="task_id", head="concat", head_hidden=(8,)).build(1, spec.train.n_tasks,
                                                                               specialist=True)
    trainer = make_diffrollout(cfg, spec.env, net, 4)
    vt = vmap_trainer(trainer)
    return trainer, vt, jax.jit(make_chunk(vt, CHUNK))


def test_vmapped_specialists_equal_solo_training(spec, specialists):
    trainer, vt, chunk_v = specialists
    fam = spec.train
    n = fam.n_tasks
    keys = jax.random.split(jax.random.PRNGKey(5), n)
    init = vt.init(keys, fam.singletons())
    state_v, metrics_v = chunk_v(init, fam.singletons())
    assert metrics_v["loss"].shape == (CHUNK, n) and int(state_v.step[0]) == CHUNK
    chunk_solo = jax.jit(make_chunk(trainer, CHUNK))  # one compile: every take([i]) has one shape
    for i in range(n):
        sub = fam.take([i])
        state_i, metrics_i = chunk_solo(trainer.init(keys[i], sub), sub)
        # measured agreement ~1e-7 (vmapped vs unbatched float32 kernels); atol 1e-5
        assert _max_abs_diff(jax.tree.map(lambda x: x[i], state_v.params), state_i.params) < 1e-5
        np.testing.assert_allclose(metrics_v["loss"][:, i], metrics_i["loss"], rtol=1e-5)
    # non-vacuous: training moved the params, and the specialists are different nets
    assert _max_abs_diff(state_v.params, init.params) > 1e-3
    first = jax.tree.map(lambda x: x[0], state_v.params)
    second = jax.tree.map(lambda x: x[1], state_v.params)
    assert _max_abs_diff(first, second) > 1e-3


# ----------------------------------------------------------------------------- lane sampling


def test_stratified_lanes_equal_counts(spec):
    fam = spec.train
    for n_lanes in (5, 10, 40):
        tasks = np.asarray(lane_tasks(jax.random.PRNGKey(0), fam, n_lanes, "stratified"))
        assert tasks.shape == (n_lanes,)
        np.testing.assert_array_equal(np.bincount(tasks, minlength=5), n_lanes // 5)
    # key-independent, and follows rho when rho is not uniform
    sub = fam.take([0, 1, 2]).replace(weights=jnp.array([0.5, 0.25, 0.25]))
    counts = [np.bincount(np.asarray(lane_tasks(jax.random.PRNGKey(s), sub, 8, "stratified")), minlength=3)
              for s in range(3)]
    for c in counts:
        np.testing.assert_array_equal(c, [4, 2, 2])


def test_stratified_lanes_balanced_when_not_divisible(spec):
    """Each task should get floor or ceil of n_lanes * rho_i lanes (at most 1 off the ideal)."""
    fam = spec.train
    for n_lanes in (3, 7, 8, 12):
        tasks = lane_tasks(jax.random.PRNGKey(0), fam, n_lanes, "stratified")
        c = np.bincount(np.asarray(tasks), minlength=5)
        assert c.sum() == n_lanes and np.all(np.abs(c - n_lanes * 0.2) < 1)


def test_random_lanes_follow_rho(spec):
    """i ~ rho: with 20000 lanes each count is Binomial(20000, rho_i), std <= 71; 5 std = 355."""
    sub = spec.train.take([0, 1, 2]).replace(weights=jnp.array([0.5, 0.3, 0.2]))
    c = np.bincount(np.asarray(lane_tasks(jax.random.PRNGKey(0), sub, 20_000, "random")), minlength=3)
    assert np.all(np.abs(c - 20_000 * np.array([0.5, 0.3, 0.2])) < 355), c


# ----------------------------------------------------------------------------- non-finite guard


def _nan_family(fam, task=0):
    A = np.array(fam.params.A, np.float32, copy=True)
    A[task] = np.nan
    return fam.replace(params=fam.params.replace(A=A))


def test_nonfinite_update_is_skipped(spec, generalist):
    _, trainer, update = generalist
    state = trainer.init(jax.random.PRNGKey(0), spec.train)
    bad, metrics = update(state, _nan_family(spec.train))
    assert np.isnan(float(metrics["loss"])) and float(metrics["nonfinite"]) == 1.0
    assert _max_abs_diff(bad.params, state.params) == 0.0  # exactly unchanged
    assert int(bad.opt_state.total_notfinite) == 1
    # the next finite update proceeds normally from the untouched params
    good, metrics = update(bad, spec.train)
    assert float(metrics["nonfinite"]) == 0.0 and np.isfinite(float(metrics["loss"]))
    assert _max_abs_diff(good.params, bad.params) > 0
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(good.params))


def test_skip_nonfinite_is_apply_if_finite_without_a_conditional():
    """Our skip keeps optax.apply_if_finite's rule and state: over steps with NaN gradients,
    including more in a row than allowed (then the NaN step applies), params and optimizer
    states equal optax's exactly. (That it leaves no conditional in an update:
    test_algorithms' test_ppo_takes_an_optimizer_and_its_default_update_has_no_cond.)"""
    inner = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(1e-2))
    ours, theirs = skip_nonfinite(inner, 2), optax.apply_if_finite(inner, 2)
    params = {"w": jnp.linspace(-1.0, 1.0, 6).reshape(3, 2), "b": jnp.zeros(2)}
    a = b = params
    sa, sb = ours.init(params), theirs.init(params)
    assert jax.tree.structure(sa) == jax.tree.structure(sb)
    for i in range(8):
        g = jax.tree.map(lambda x: (x + 0.5) * (i + 1.0) * 0.3, params)
        if i in (2, 4, 5, 6):  # one skipped step, then three in a row: the third applies
            g["w"] = g["w"].at[0, 0].set(jnp.nan)
        ua, sa = jax.jit(ours.update)(g, sa, a)
        ub, sb = jax.jit(theirs.update)(g, sb, b)
        a, b = optax.apply_updates(a, ua), optax.apply_updates(b, ub)
        for x, y in zip(jax.tree.leaves((a, sa)), jax.tree.leaves((b, sb))):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert int(sa.total_notfinite) == 4 and int(sa.notfinite_count) == 0
    assert np.isnan(np.asarray(a["w"])).any()  # the step past the limit applied


def test_nonfinite_specialist_does_not_affect_others(spec, specialists):
    """Vmapped specialists: each has its own guard; a NaN task freezes only its specialist."""
    _, vt, chunk_v = specialists
    fam = _nan_family(spec.train, task=2)
    init = vt.init(jax.random.split(jax.random.PRNGKey(5), 5), fam.singletons())
    state, metrics = chunk_v(init, fam.singletons())
    np.testing.assert_array_equal(metrics["nonfinite"][:, 2], 1.0)
    np.testing.assert_array_equal(np.delete(np.asarray(metrics["nonfinite"]), 2, axis=1), 0.0)
    pick = lambda t, i: jax.tree.map(lambda x: x[i], t)
    assert _max_abs_diff(pick(state.params, 2), pick(init.params, 2)) == 0.0
    for i in (0, 1, 3, 4):
        assert _max_abs_diff(pick(state.params, i), pick(init.params, i)) > 0


# ----------------------------------------------------------------------------- end to end


@pytest.mark.slow
def test_training_approaches_the_riccati_optimum():
    """300 updates of the population (generalist with a task_id context, and specialists) on
    the lab's family at H = 20. Untrained, the relative regret is 4x to 100x |J*|; measured after
    training <= 1.3% (generalist) and <= 0.8% (specialists), so 3% leaves > 2x margin for seeds
    and platforms. J* is the optimum over all policies, so the control-variate estimate may not
    exceed it by more than 4 of its standard errors."""
    spec = scalar_linear(horizon=20)
    fam = spec.train
    cfg = DiffRolloutConfig(updates=300, lr=1e-2)
    pc = PolicyConfig(context="task_id", head="concat", head_hidden=(16,))
    gen = make_diffrollout(cfg, spec.env, pc.build(1, 5), 40)
    spe = make_diffrollout(cfg, spec.env, pc.build(1, 5, specialist=True), 8)
    pop = make_population(gen, spe)
    state = pop.init(jax.random.PRNGKey(0), fam)
    chunk = jax.jit(make_chunk(pop, 50))
    for _ in range(6):
        state, metrics = chunk(state, fam)
    assert float(jnp.max(metrics["generalist"]["nonfinite"])) == 0.0
    J = np.asarray(jax.vmap(lambda t: lqr.optimal_return(t, spec.env.discount, spec.env.horizon))(fam.params))
    key = jax.random.PRNGKey(9)
    G_opt = evaluate.task_returns(spec.env, evaluate.riccati_policy_fn, evaluate.riccati_gains(spec.env, fam),
                                  fam, key, 2000, True)
    for trainer, st, per_task in ((gen, state.generalist, False), (spe, state.specialists, True)):
        policy = evaluate.trainer_policy_fn(trainer.act)
        G = evaluate.task_returns(spec.env, policy, st, fam, key, 2000, per_task)
        J_hat, se = evaluate.per_task_estimates(G, G_opt, J)
        regret = (J - J_hat) / np.abs(J)
        assert np.all(regret < 0.03), regret
        assert np.all(J_hat <= J + 4 * se), (J_hat, J, se)


def test_global_norm_clip_survives_an_overflowing_norm():
    """Finite gradients whose squared norm overflows float32 (an unstable task's first
    rollouts): clipped to norm max_norm along their own direction (float64 reference), where
    optax's clip zeroes them; a step with a representable norm is optax's to the bit."""
    import optax

    from gensp_jax.train.base import clip_by_global_norm

    big = {"a": jnp.array([1e20, -2e20, 3.0], jnp.float32), "b": jnp.array([[4e19]], jnp.float32)}
    out, _ = clip_by_global_norm(0.5).update(big, optax.EmptyState())
    flat = np.concatenate([np.asarray(x, np.float64).ravel() for x in jax.tree.leaves(big)])
    want = 0.5 * flat / np.linalg.norm(flat)
    np.testing.assert_allclose(np.concatenate([np.asarray(x).ravel() for x in jax.tree.leaves(out)]), want,
                               rtol=1e-6)
    assert not np.any(np.concatenate([np.asarray(x).ravel() for x in
                                      jax.tree.leaves(optax.clip_by_global_norm(0.5).update(big, None)[0])]))
    small = {"a": jnp.array([0.3, -2.0, 3.0]), "b": jnp.array([[4.0]])}
    ours, theirs = clip_by_global_norm(1.0).update(small, None)[0], optax.clip_by_global_norm(1.0).update(small, None)[0]
    assert all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(ours), jax.tree.leaves(theirs)))
