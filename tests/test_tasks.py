"""Task families: the lesson's constants, exact discretization, env semantics, splits, descriptors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gensp_jax.tasks import FAMILIES, joint2, scalar_linear
from gensp_jax.tasks.joint import joint_continuous
from gensp_jax.tasks.linear import default_heldout

# float32 unit roundoff is 2^-24 ~ 6e-8; a float32 matrix exponential (Pade + squaring) of a
# matrix of norm < 1 is accurate to a few ulps of its O(1) entries (measured against float64
# scipy: <= 1.3e-7). 1e-6 is ~8 ulps of slack and still 5 orders below any formula error
# (e.g. dt vs dt/2, or forgetting the B integral, changes entries by >= 1e-2).
EXPM_ATOL = 1e-6

JOINT_DT = 0.05


def _joint_continuous_np(i):
    """The MATLAB formulas in float64: wn = 2 + 0.5 i, zeta = 0.4 + 0.1 i."""
    wn, zeta = 2.0 + 0.5 * i, 0.4 + 0.1 * i
    return np.array([[0.0, 1.0], [-wn**2, -2.0 * zeta * wn]]), np.array([[0.0], [1.0]])


def _expm_taylor(M, terms=30):
    """Truncated Taylor series of e^M in float64; for ||M|| <= 2 (inf-norm) the remainder is
    <= e^2 ||M||^terms / terms! < 1e-22."""
    out, term = np.eye(M.shape[0]), np.eye(M.shape[0])
    for k in range(1, terms):
        term = term @ M / k
        out = out + term
    return out


def _zoh_reference(i, dt, expm):
    A_c, B_c = _joint_continuous_np(i)
    M = np.zeros((3, 3))
    M[:2, :2], M[:2, 2:] = A_c, B_c
    E = expm(M * dt)
    return E[:2, :2], E[:2, 2:]


HELDOUT_JOINT_INDEX = np.array([-1.0, 0.5, 1.5, 2.5, 4.0])  # default_heldout(arange(4))


# ----------------------------------------------------------------------------- constants


def test_registry():
    assert FAMILIES["scalar_linear"] is scalar_linear and FAMILIES["joint2"] is joint2


def test_scalar_linear_defaults_match_lesson(scalar_spec):
    spec = scalar_spec
    env, fam = spec.env, spec.train
    assert (env.obs_dim, env.act_dim, env.horizon) == (1, 1, 50)
    assert env.discount == pytest.approx(0.99)
    assert fam.n_tasks == 5
    p = fam.params
    assert p.A.shape == p.B.shape == p.Q.shape == p.R.shape == (5, 1, 1)
    np.testing.assert_allclose(p.A[:, 0, 0], np.linspace(0.8, 1.1, 5), rtol=0, atol=1e-7)
    np.testing.assert_array_equal(p.B, np.float32(0.5))
    np.testing.assert_array_equal(p.Q, np.float32(1.0))
    np.testing.assert_array_equal(p.R, np.float32(0.1))
    np.testing.assert_array_equal(p.noise_chol, np.float32(0.01))
    np.testing.assert_array_equal(p.init_chol, np.float32(1.0))
    np.testing.assert_allclose(fam.weights, np.full(5, 0.2), atol=1e-7)
    np.testing.assert_array_equal(fam.task_ids, np.arange(5))
    assert fam.descriptor_names == ("a", "b")
    np.testing.assert_allclose(fam.raw_descriptor[:, 0], np.linspace(0.8, 1.1, 5), atol=1e-7)
    np.testing.assert_array_equal(fam.raw_descriptor[:, 1], np.float32(0.5))


def test_joint2_defaults_and_physical_parameters(joint_spec):
    env, fam = joint_spec.env, joint_spec.train
    assert (env.obs_dim, env.act_dim, env.horizon) == (2, 1, 200)
    assert env.discount == pytest.approx(0.995)
    assert fam.n_tasks == 4 and fam.descriptor_names == ("wn", "zeta")
    i = np.arange(4.0)
    np.testing.assert_allclose(fam.raw_descriptor, np.stack([2 + 0.5 * i, 0.4 + 0.1 * i], 1), atol=1e-6)
    np.testing.assert_allclose(joint_spec.heldout.raw_descriptor,
                               np.stack([2 + 0.5 * HELDOUT_JOINT_INDEX, 0.4 + 0.1 * HELDOUT_JOINT_INDEX], 1),
                               atol=1e-6)
    for j in range(4):
        A_c, B_c = joint_continuous(float(j))
        ref_A, ref_B = _joint_continuous_np(j)
        np.testing.assert_allclose(A_c, ref_A, atol=1e-6)
        np.testing.assert_array_equal(B_c, ref_B)
    # per-step cost = continuous cost * dt
    np.testing.assert_allclose(fam.params.Q, np.broadcast_to(np.eye(2) * JOINT_DT, (4, 2, 2)), rtol=1e-6)
    np.testing.assert_allclose(fam.params.R, np.full((4, 1, 1), 0.1 * JOINT_DT), rtol=1e-6)
    np.testing.assert_allclose(fam.params.noise_chol, np.broadcast_to(np.eye(2) * 0.01, (4, 2, 2)), rtol=1e-6)
    np.testing.assert_array_equal(fam.params.init_chol, np.broadcast_to(np.eye(2), (4, 2, 2)))


# ----------------------------------------------------------------------------- discretization


@pytest.mark.parametrize("split", ["train", "heldout"])
def test_joint2_zoh_matches_taylor_series(joint_spec, split):
    fam = getattr(joint_spec, split)
    idx = np.arange(4.0) if split == "train" else HELDOUT_JOINT_INDEX
    for j, i in enumerate(idx):
        A_c, B_c = _joint_continuous_np(i)
        M = np.zeros((3, 3))
        M[:2, :2], M[:2, 2:] = A_c, B_c
        assert np.abs(M * JOINT_DT).sum(1).max() <= 2.0  # the remainder bound of _expm_taylor applies
        A, B = _zoh_reference(i, JOINT_DT, _expm_taylor)
        np.testing.assert_allclose(fam.params.A[j], A, rtol=0, atol=EXPM_ATOL)
        np.testing.assert_allclose(fam.params.B[j], B, rtol=0, atol=EXPM_ATOL)


def test_joint2_zoh_matches_scipy_expm(joint_spec):
    linalg = pytest.importorskip("scipy.linalg")
    for j in range(4):
        A, B = _zoh_reference(j, JOINT_DT, linalg.expm)
        np.testing.assert_allclose(joint_spec.train.params.A[j], A, rtol=0, atol=EXPM_ATOL)
        np.testing.assert_allclose(joint_spec.train.params.B[j], B, rtol=0, atol=EXPM_ATOL)


def test_joint2_zoh_structure(joint_spec):
    """Two consequences of ZOH that do not go through a matrix exponential of the block matrix:
    spectral mapping eig(A) = exp(eig(A_c) dt), and B = A_c^-1 (A - I) B_c (A_c is invertible,
    det = wn^2 > 0)."""
    for j in range(4):
        A_c, B_c = _joint_continuous_np(j)
        A = np.asarray(joint_spec.train.params.A[j], np.float64)
        B = np.asarray(joint_spec.train.params.B[j], np.float64)
        ev = np.sort_complex(np.linalg.eigvals(A))
        ev_ref = np.sort_complex(np.exp(np.linalg.eigvals(A_c) * JOINT_DT))
        # eigenvalues of a 2x2 perturbed by ~1e-7 move by <= ~1e-7 / gap (gap >= 0.1 here)
        np.testing.assert_allclose(ev, ev_ref, atol=1e-5)
        np.testing.assert_allclose(B, np.linalg.solve(A_c, (A - np.eye(2)) @ B_c), atol=1e-5)


# ----------------------------------------------------------------------------- env semantics


def _one_step_program(env):
    """jit(vmap over tasks (vmap over episodes)) of reset, observe and one step with u = -0.5 x[0]."""

    def episode(task, key):
        k0, k1 = jax.random.split(key)
        x0 = env.reset(k0, task)
        obs = env.observe(task, x0)
        u = jnp.full((env.act_dim,), -0.5) * obs[0]
        x1, r, done = env.step(k1, task, x0, u)
        return x0, obs, u, x1, r, done

    per_task = jax.vmap(episode, in_axes=(None, 0))
    return jax.jit(jax.vmap(per_task, in_axes=(0, 0)))


@pytest.mark.parametrize("family", ["scalar", "joint"])
def test_env_reset_step_jit_vmap(scalar_spec, joint_spec, family):
    spec = scalar_spec if family == "scalar" else joint_spec
    env, fam = spec.env, spec.train
    n, e = fam.n_tasks, 512
    keys = jax.random.split(jax.random.PRNGKey(0), n * e).reshape(n, e, -1)
    x0, obs, u, x1, r, done = _one_step_program(env)(fam.params, keys)
    assert x0.shape == x1.shape == obs.shape == (n, e, env.obs_dim)
    assert u.shape == (n, e, env.act_dim)
    assert r.shape == done.shape == (n, e) and done.dtype == jnp.bool_
    assert not bool(done.any())  # fixed horizon: never terminates
    for v in (x0, x1, r):
        assert bool(jnp.all(jnp.isfinite(v)))
    np.testing.assert_array_equal(obs, x0)  # fully observed
    p = fam.params
    # reward = -(x'Qx + u'Ru) at the pre-step state
    r_ref = -(jnp.einsum("nei,nij,nej->ne", x0, p.Q, x0) + jnp.einsum("nei,nij,nej->ne", u, p.R, u))
    np.testing.assert_allclose(r, r_ref, rtol=1e-5, atol=1e-7)
    # x1 = A x0 + B u + noise_chol eps and x0 = init_chol eps0 with eps, eps0 ~ N(0, I).
    # Standardized samples: n*e*obs_dim >= 2560 draws; the sample std of m standard normals has
    # std ~ 1/sqrt(2m) <= 0.014, so [0.9, 1.1] is a > 7-sigma band; |mean| < 0.1 is > 5 sigma.
    noise = x1 - jnp.einsum("nij,nej->nei", p.A, x0) - jnp.einsum("nij,nej->nei", p.B, u)
    eps = jnp.linalg.solve(p.noise_chol[:, None], noise[..., None])[..., 0]
    eps0 = jnp.linalg.solve(p.init_chol[:, None], x0[..., None])[..., 0]
    for z in (eps, eps0):
        z = np.asarray(z, np.float64).ravel()
        assert abs(z.mean()) < 0.1 and 0.9 < z.std() < 1.1


# ----------------------------------------------------------------------------- splits


def _check_nearest(held_raw, train_raw, ids):
    """ids[m] is a nearest training task of held_raw[m] in training-normalized units
    (tie-aware: midpoints are equidistant from two tasks)."""
    mu, sd = train_raw.mean(0), train_raw.std(0)
    sd = np.where(sd > 1e-8, sd, 1.0)
    z, z_ref = (held_raw - mu) / sd, (train_raw - mu) / sd
    d = ((z[:, None, :] - z_ref[None]) ** 2).sum(-1)
    chosen = d[np.arange(len(ids)), ids]
    np.testing.assert_allclose(chosen, d.min(1), rtol=0, atol=1e-5)


def test_scalar_heldout_interpolation_and_extrapolation(scalar_spec):
    a_train = np.linspace(0.8, 1.1, 5)
    held = scalar_spec.heldout
    a_held = np.asarray(held.params.A[:, 0, 0], np.float64)
    step = a_train[1] - a_train[0]
    expected = np.concatenate([[a_train[0] - step], (a_train[1:] + a_train[:-1]) / 2, [a_train[-1] + step]])
    np.testing.assert_allclose(a_held, expected, atol=1e-6)
    interp = (a_held > a_train.min()) & (a_held < a_train.max())
    assert interp.sum() >= 1 and (a_held < a_train.min()).sum() >= 1 and (a_held > a_train.max()).sum() >= 1
    assert np.abs(a_held[:, None] - a_train[None]).min() > 1e-3  # no held-out task is a training task
    _check_nearest(np.asarray(held.raw_descriptor, np.float64),
                   np.asarray(scalar_spec.train.raw_descriptor, np.float64), np.asarray(held.task_ids))
    np.testing.assert_array_equal(held.task_ids[[0, -1]], [0, 4])  # extrapolation -> end tasks
    np.testing.assert_allclose(held.weights, np.full(6, 1 / 6), atol=1e-7)


def test_scalar_heldout_nearest_task_unambiguous():
    spec = scalar_linear(heldout_a=[0.79, 1.2, 0.93, 0.88])  # train a = .8 .875 .95 1.025 1.1
    np.testing.assert_array_equal(spec.heldout.task_ids, [0, 4, 2, 1])


def test_joint2_heldout_nearest_task(joint_spec):
    held = joint_spec.heldout
    idx = np.asarray(held.raw_descriptor[:, 0], np.float64) * 2 - 4  # wn = 2 + 0.5 i
    np.testing.assert_allclose(idx, HELDOUT_JOINT_INDEX, atol=1e-5)
    _check_nearest(np.asarray(held.raw_descriptor, np.float64),
                   np.asarray(joint_spec.train.raw_descriptor, np.float64), np.asarray(held.task_ids))
    np.testing.assert_array_equal(held.task_ids[[0, -1]], [0, 3])


def test_default_heldout_single_value():
    np.testing.assert_allclose(default_heldout(np.array([2.0])), [1.8, 2.2])


# ----------------------------------------------------------------------------- TaskFamily


def test_take_singletons_getitem(scalar_spec):
    fam = scalar_spec.train
    sub = fam.take([1, 3])
    assert sub.n_tasks == 2 and sub.params.A.shape == (2, 1, 1) and sub.descriptor.shape == (2, 2)
    np.testing.assert_array_equal(sub.task_ids, [1, 3])
    np.testing.assert_array_equal(sub.params.A, fam.params.A[jnp.array([1, 3])])
    np.testing.assert_array_equal(sub.descriptor, fam.descriptor[jnp.array([1, 3])])
    np.testing.assert_allclose(sub.weights, [0.5, 0.5], atol=1e-7)
    assert sub.descriptor_names == fam.descriptor_names
    one = fam.take(jnp.array([2]))
    assert one.n_tasks == 1 and float(one.weights[0]) == 1.0

    single = fam.singletons()
    assert single.params.A.shape == (5, 1, 1, 1) and single.params.R.shape == (5, 1, 1, 1)
    assert single.descriptor.shape == (5, 1, 2) and single.raw_descriptor.shape == (5, 1, 2)
    assert single.weights.shape == (5, 1) and single.task_ids.shape == (5, 1)
    np.testing.assert_array_equal(single.weights, 1.0)
    np.testing.assert_array_equal(single.task_ids, 0)
    for i in range(5):
        np.testing.assert_array_equal(single.params.A[i], fam.take([i]).params.A)

    task = fam[2]
    assert task.A.shape == (1, 1) and task.init_chol.shape == (1, 1)
    assert float(task.A[0, 0]) == pytest.approx(0.95, abs=1e-7)


def test_descriptor_normalization(scalar_spec, joint_spec):
    for spec in (scalar_spec, joint_spec):
        d = np.asarray(spec.train.descriptor, np.float64)
        raw = np.asarray(spec.train.raw_descriptor, np.float64)
        np.testing.assert_allclose(d.mean(0), 0.0, atol=1e-6)
        varying = raw.std(0) > 1e-8
        np.testing.assert_allclose(d.std(0)[varying], 1.0, atol=1e-5)
        np.testing.assert_allclose(d[:, ~varying], 0.0, atol=1e-6)  # constant column (b): scale 1
        # held-out tasks use the TRAINING statistics
        mu, sd = raw.mean(0), np.where(varying, raw.std(0), 1.0)
        held_raw = np.asarray(spec.heldout.raw_descriptor, np.float64)
        np.testing.assert_allclose(spec.heldout.descriptor, (held_raw - mu) / sd, atol=1e-5)
    assert np.isfinite(np.asarray(scalar_linear(n_tasks=1).train.descriptor)).all()  # N = 1 stays finite


# ----------------------------------------------------------------------------- rank promotion


def test_rank_promotion_clean_paths():
    """Family builders, the env, the oracles' recursions, the rollout and the policy net trace
    without implicit rank promotion (`lqr.series_gain` included)."""
    from gensp_jax.oracles import lqr
    from gensp_jax.policies.networks import PolicyNet
    from gensp_jax.train.rollout import family_returns, lane_tasks

    with jax.numpy_rank_promotion("raise"):
        spec = scalar_linear(horizon=5)  # (joint2 would recompile its expm under this config)
        fam, env = spec.train, spec.env
        jax.eval_shape(lambda p: jax.vmap(lambda t: lqr.riccati(t, 0.99, 5).J)(p), fam.params)
        ret = lambda t: lqr.linear_policy_return(t, jnp.ones((1, 1)), 0.99, 5)
        jax.eval_shape(jax.vmap(ret), fam.params)
        jax.eval_shape(lambda t: lqr.stationary_gain(t, 0.99, iters=3), fam[0])
        jax.eval_shape(lambda p: lqr.averaged_model_gain(p, 0.99), fam.params)
        for head in ("concat", "multihead", "film"):
            net = PolicyNet(act_dim=1, n_tasks=5, context="descriptor", head=head, head_hidden=(4,))
            params = jax.eval_shape(net.init, jax.random.PRNGKey(0), jnp.zeros(1), jnp.zeros((), jnp.int32),
                                    jnp.zeros(2))
            tasks = lane_tasks(jax.random.PRNGKey(0), fam, 10, "stratified")

            def returns(p, k, fam, net=net):
                act = lambda obs, tid, desc, t: net.apply(p, obs, tid, desc)
                return family_returns(env, act, fam, tasks, jax.random.split(k, 10))

            assert jax.eval_shape(returns, params, jax.random.PRNGKey(1), fam).shape == (10,)


def test_series_gain_rank_promotion_clean():
    from gensp_jax.oracles import lqr

    with jax.numpy_rank_promotion("raise"):
        lqr.series_gain(jnp.ones(3), jnp.ones(5), 0.5)
