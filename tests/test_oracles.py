"""Exact oracles: Riccati / exact linear-policy returns vs Monte Carlo, optimality orderings,
independent float64 references (scalar recursion, closed-form scalar DARE, scipy DARE), the
Taylor series of the gain, and the evaluation estimators built on them."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gensp_jax import evaluate
from gensp_jax.oracles import linear_baselines, lqr, oracle_returns
from gensp_jax.tasks import joint2, scalar_linear
from gensp_jax.tasks.linear import scalar_params

# Two exact float32 evaluations of the same quantity (Riccati's backward J vs the forward
# covariance propagation of its own gains) agree to <= 5.3e-7 relative (measured on both families,
# train and held-out, ~ a few ulps of float32 accumulated over the horizon); 2e-6 is ~4x that.
EXACT_RTOL = 2e-6
# Monte Carlo: a fixed key makes each check deterministic; 4 standard errors is the 6e-5 two-sided
# Gaussian tail per task, so a correct implementation fails with < 1e-3 probability over keys.
N_SIGMA = 4.0
MC_EPISODES = 20_000
MC_HORIZON = 20


def _ret(fam, K, g, H):
    """Exact returns [N] of per-task gains K [N, (H,) m, n]."""
    return jax.vmap(lambda t, k: lqr.linear_policy_return(t, k, g, H))(fam.params, K)


def _grid_returns(fam, ks, g, H):
    """Exact returns [N, G] of the stationary laws u = k x for k in ks [G]."""
    one = lambda t, k: lqr.linear_policy_return(t, -k.reshape(1, 1), g, H)
    return jax.vmap(lambda t: jax.vmap(lambda k: one(t, k))(ks))(fam.params)


def _riccati(fam, g, H):
    return jax.vmap(lambda t: lqr.riccati(t, g, H))(fam.params)


# ----------------------------------------------------------------------------- Monte Carlo


@pytest.fixture(scope="module")
def mc_specs():
    return {"scalar": scalar_linear(horizon=MC_HORIZON), "joint": joint2(horizon=MC_HORIZON)}


@functools.lru_cache(maxsize=None)
def _gain_returns_fn(env):
    """Jitted `task_returns` of per-task time-varying gains K [N, H, m, n] (u_t = -K_t x_t); one
    compile per env, shared by the Riccati, stationary-gain and control-variate checks."""
    return jax.jit(functools.partial(evaluate.task_returns, env, evaluate.riccati_policy_fn,
                                     n_episodes=MC_EPISODES, per_task_params=True))


@pytest.fixture(scope="module")
def mc_runs(mc_specs):
    """Per family: exact J*, Riccati returns, a fixed stationary gain's exact return and its
    Monte Carlo returns on the SAME episodes (common random numbers)."""
    out = {}
    stationary = {"scalar": jnp.array([[0.8]]), "joint": jnp.array([[1.0, 0.5]])}
    for name, spec in mc_specs.items():
        env, fam = spec.env, spec.train
        g, H = env.discount, env.horizon
        sol = _riccati(fam, g, H)
        K_stat = jnp.broadcast_to(stationary[name], (fam.n_tasks,) + stationary[name].shape)
        run = _gain_returns_fn(env)
        key = jax.random.PRNGKey(7)
        G_opt = np.asarray(run(sol.K, fam, key), np.float64)
        K_tv = jnp.broadcast_to(K_stat[:, None], sol.K.shape)
        G_stat = np.asarray(run(K_tv, fam, key), np.float64)
        out[name] = dict(J=np.asarray(sol.J, np.float64), G_opt=G_opt, G_stat=G_stat,
                         J_stat=np.asarray(_ret(fam, K_stat, g, H), np.float64))  # stationary [m, n] path
    return out


@pytest.mark.parametrize("name", ["scalar", "joint"])
def test_riccati_J_matches_monte_carlo(mc_runs, name):
    r = mc_runs[name]
    mean, se = evaluate.per_task_estimates(r["G_opt"])
    assert r["G_opt"].shape == (len(r["J"]), MC_EPISODES)
    assert np.all(se < 0.02 * np.abs(r["J"]))  # the check can see a 8% error (4 se) or larger
    assert np.all(np.abs(mean - r["J"]) < N_SIGMA * se), (mean, r["J"], se)


@pytest.mark.parametrize("name", ["scalar", "joint"])
def test_linear_policy_return_matches_monte_carlo(mc_runs, name):
    r = mc_runs[name]
    mean, se = evaluate.per_task_estimates(r["G_stat"])
    assert np.all(se < 0.02 * np.abs(r["J_stat"]))
    assert np.all(np.abs(mean - r["J_stat"]) < N_SIGMA * se), (mean, r["J_stat"], se)
    assert np.all(r["J_stat"] < r["J"])  # the fixed gain is suboptimal


@pytest.mark.parametrize("name", ["scalar", "joint"])
def test_control_variate_estimate(mc_runs, name):
    """evaluate.py's paired estimator J* + mean(G - G_opt): unbiased (4 of its own stderr around
    the exact value) and tighter than plain Monte Carlo on the same episodes."""
    r = mc_runs[name]
    cv, cv_se = evaluate.per_task_estimates(r["G_stat"], r["G_opt"], r["J"])
    _, plain_se = evaluate.per_task_estimates(r["G_stat"])
    assert np.all(np.abs(cv - r["J_stat"]) < N_SIGMA * cv_se), (cv, r["J_stat"], cv_se)
    assert np.all(cv_se < plain_se)


# ----------------------------------------------------------------------------- exact identities


@pytest.mark.parametrize("family", ["scalar", "joint"])
def test_linear_policy_return_of_riccati_gains_is_J(scalar_spec, joint_spec, family):
    spec = scalar_spec if family == "scalar" else joint_spec
    g, H = spec.env.discount, spec.env.horizon
    for fam in (spec.train, spec.heldout):
        sol = _riccati(fam, g, H)
        assert sol.P.shape == (fam.n_tasks, H + 1) + fam.params.A.shape[1:]
        assert sol.K.shape == (fam.n_tasks, H) + fam.params.B.shape[-1:] + fam.params.A.shape[-1:]
        np.testing.assert_allclose(_ret(fam, sol.K, g, H), sol.J, rtol=EXACT_RTOL)
        np.testing.assert_allclose(oracle_returns(spec, fam), sol.J, rtol=0, atol=0)
        np.testing.assert_array_equal(sol.P[:, -1], 0.0)


def _scalar_riccati_np(a, b, lam, gamma, H, w_std, x0_std):
    """Finite-horizon discounted scalar Riccati in float64, written in the standard (non-Joseph)
    form p_t = 1 + g a^2 p - (g a b p)^2 / (lam + g b^2 p) from the Bellman equation
    V_t(x) = -(p_t x^2 + c_t), c_t = g (c_{t+1} + p_{t+1} w_std^2). Returns (J, k [H], p [H+1])."""
    p, c = 0.0, 0.0
    ks, ps = [], [0.0]
    for _ in range(H):
        den = lam + gamma * b * b * p
        k = gamma * a * b * p / den
        c = gamma * (c + p * w_std**2)
        p = 1.0 + gamma * a * a * p - (gamma * a * b * p) ** 2 / den
        ks.append(k)
        ps.append(p)
    return -(p * x0_std**2 + c), np.array(ks[::-1]), np.array(ps[::-1])


def test_riccati_matches_float64_scalar_recursion(scalar_spec):
    """Float32 Joseph-form recursion vs float64 standard form: the recursion contracts, so the
    float32 error stays at a few ulps instead of growing with H (measured <= 1.7e-7 relative on
    J, K_t and P_t, train and held-out); rtol 2e-6 is ~10x that."""
    g, H = scalar_spec.env.discount, scalar_spec.env.horizon
    for fam in (scalar_spec.train, scalar_spec.heldout):
        sol = _riccati(fam, g, H)
        for i in range(fam.n_tasks):
            a = float(fam.params.A[i, 0, 0])
            J, k, p = _scalar_riccati_np(a, 0.5, 0.1, 0.99, 50, 0.01, 1.0)
            np.testing.assert_allclose(float(sol.J[i]), J, rtol=2e-6)
            np.testing.assert_allclose(sol.K[i, :, 0, 0], k, rtol=2e-6, atol=1e-12)  # K_H-1 = 0
            np.testing.assert_allclose(sol.P[i, :, 0, 0], p, rtol=2e-6, atol=1e-12)  # P_H = 0


def _k_closed_form(a, b=0.5, lam=0.1, g=0.99):
    """The scalar discounted DARE p = 1 + g a^2 p - (g a b p)^2 / (lam + g b^2 p) rearranges to
    g b^2 p^2 + (lam - g b^2 - g a^2 lam) p - lam = 0; its positive root gives the gain of
    u = k x: k = -g a b p / (lam + g b^2 p). Works for complex a (used for Cauchy integrals)."""
    beta = lam - g * b * b - g * a * a * lam
    p = (-beta + np.sqrt(beta * beta + 4 * g * b * b * lam)) / (2 * g * b * b)
    return -g * a * b * p / (lam + g * b * b * p)


def test_stationary_gain_matches_closed_form(scalar_spec):
    for fam in (scalar_spec.train, scalar_spec.heldout):
        K = jax.vmap(lambda t: lqr.stationary_gain(t, 0.99))(fam.params)
        a = np.asarray(fam.params.A[:, 0, 0], np.float64)
        np.testing.assert_allclose(-K[:, 0, 0], _k_closed_form(a), rtol=1e-5)


def test_stationary_gain_matches_scipy_dare(joint_spec):
    """Discounted DARE = the standard DARE of (sqrt(g) A, sqrt(g) B, Q, R)."""
    linalg = pytest.importorskip("scipy.linalg")
    g = joint_spec.env.discount
    for fam in (joint_spec.train, joint_spec.heldout):
        K = jax.vmap(lambda t: lqr.stationary_gain(t, g))(fam.params)
        for j in range(fam.n_tasks):
            A, B, Q, R = (np.asarray(x[j], np.float64) for x in
                          (fam.params.A, fam.params.B, fam.params.Q, fam.params.R))
            A, B = np.sqrt(g) * A, np.sqrt(g) * B
            P = linalg.solve_discrete_are(A, B, Q, R)
            K_ref = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
            # measured float32 error <= 1.6e-6 on entries up to 2.6
            np.testing.assert_allclose(K[j], K_ref, rtol=1e-5, atol=1e-5)


# ----------------------------------------------------------------------------- optimality


@pytest.fixture(scope="module")
def scalar_baselines(scalar_spec):
    return {k: np.asarray(v, np.float64) for k, v in linear_baselines(scalar_spec, series_order=1).items()}


def test_baselines_shapes_and_keys(scalar_baselines, joint_spec):
    assert set(scalar_baselines) == {"riccati_optimal", "lqr_specialist", "lqr_averaged_model",
                                     "grid_search", "series_order1"}
    assert all(v.shape == (5,) and np.isfinite(v).all() for v in scalar_baselines.values())
    joint = linear_baselines(joint2(horizon=10))  # no scalar-only entries for a 2-D state
    assert set(joint) == {"riccati_optimal", "lqr_specialist", "lqr_averaged_model"}


def test_riccati_is_optimal(scalar_spec, scalar_baselines):
    """J* is the optimum over all policies: >= every stationary gain of the lab's grid (brute
    force, exact returns), >= each baseline, and >= random perturbations of its own time-varying
    gains. Slack EXACT_RTOL: the float32 noise of two exact evaluations (the smallest true gap
    here, lqr_specialist at H = 50, is 7.5e-6 relative, above the slack)."""
    g, H = scalar_spec.env.discount, scalar_spec.env.horizon
    ks = jnp.linspace(-5.0, 0.0, 51)
    for fam in (scalar_spec.train, scalar_spec.heldout):
        J = np.asarray(_riccati(fam, g, H).J, np.float64)
        slack = EXACT_RTOL * np.abs(J)
        grid = _grid_returns(fam, ks, g, H)
        assert grid.shape == (fam.n_tasks, 51)
        assert np.all(np.asarray(grid).max(1) <= J + slack)
        sol = _riccati(fam, g, H)
        noise = 0.05 * jax.random.normal(jax.random.PRNGKey(0), (32,) + sol.K.shape)
        perturbed = jax.vmap(lambda d: _ret(fam, sol.K + d, g, H))(noise)
        assert np.all(np.asarray(perturbed) <= J + slack)
    b = scalar_baselines
    for name, v in b.items():
        assert np.all(v <= b["riccati_optimal"] * (1 - EXACT_RTOL)), name  # J < 0: (1 - rtol) loosens


def test_grid_search_baseline_is_grid_argmax(scalar_spec, scalar_baselines):
    g, H = scalar_spec.env.discount, scalar_spec.env.horizon
    ks = jnp.linspace(-5.0, 0.0, 51)
    grid = _grid_returns(scalar_spec.train, ks, g, H)
    np.testing.assert_allclose(scalar_baselines["grid_search"], np.asarray(grid).max(1), rtol=1e-7)


def test_averaged_model_no_better_than_specialist(scalar_baselines, joint_spec):
    """The averaged-model gain is designed for the wrong model on every task but the one equal to
    the mean model; each task's own DARE gain is optimal among stationary gains for the
    infinite-horizon cost, and at these horizons within 1.4e-5 of the finite-horizon best, far
    below the averaged-model gaps (>= 5e-3 relative) except at the mean task where the two gains
    coincide up to float rounding, hence the 1e-6 relative slack."""
    b = scalar_baselines
    assert np.all(b["lqr_averaged_model"] <= b["lqr_specialist"] + 1e-6 * np.abs(b["lqr_specialist"]))
    bj = {k: np.asarray(v, np.float64) for k, v in linear_baselines(joint_spec).items()}
    assert np.all(bj["lqr_averaged_model"] <= bj["lqr_specialist"] + 1e-6 * np.abs(bj["lqr_specialist"]))
    assert np.all(bj["lqr_specialist"] <= bj["riccati_optimal"] * (1 - EXACT_RTOL))


def test_dare_gain_within_one_grid_spacing_of_grid_argmax(scalar_spec):
    """k_DARE and the grid argmax maximize nearly the same smooth concave-near-optimum return; the
    grid spacing is 5/50 = 0.1, so the argmax is within 0.1 of the true maximizer (measured DARE
    vs finite-H maximizer: < 1e-3)."""
    g, H = scalar_spec.env.discount, scalar_spec.env.horizon
    ks = jnp.linspace(-5.0, 0.0, 51)
    assert float(ks[1] - ks[0]) == pytest.approx(0.1)
    for fam in (scalar_spec.train, scalar_spec.heldout):
        k_grid, _ = jax.vmap(lambda t: lqr.grid_search_gain(t, g, H, ks))(fam.params)
        k_dare = -jax.vmap(lambda t: lqr.stationary_gain(t, g))(fam.params)[:, 0, 0]
        assert np.all(np.abs(np.asarray(k_grid) - np.asarray(k_dare)) <= 0.1 + 1e-6)


# ----------------------------------------------------------------------------- Taylor series


_P0 = jax.tree.map(lambda p: jnp.asarray(p[0]), scalar_params([0.8], 0.5, 0.1, 0.01, 1.0))


def _task_of(a):
    """The lab's task with parameter a (as linear_baselines builds it; traceable in a)."""
    return _P0.replace(A=jnp.reshape(a, (1, 1)))


def _taylor_closed_form(a0, n, r=0.1, m=256):
    """Taylor coefficients of the float64 closed-form k(a) by the Cauchy integral on |a - a0| = r
    (trapezoid rule: error ~ (r/R)^m for convergence radius R > r; checked stable vs r = 0.2)."""
    th = 2 * np.pi * np.arange(m) / m
    f = _k_closed_form(a0 + r * np.exp(1j * th))
    return np.array([np.mean(f * np.exp(-1j * j * th)).real / r**j for j in range(n)])


SERIES_A0 = 0.8  # the first training task; its c3 / c4 are not abnormally small (see below)
SERIES_ORDER = 3


@pytest.fixture(scope="module")
def series_coefs():
    # order 3 yields orders 0..3 at once: the coefficients are the prefix of a higher order's.
    return np.asarray(lqr.series_gain_coefficients(_task_of, SERIES_A0, SERIES_ORDER, 0.99), np.float64)


def test_series_coefficients(series_coefs):
    c = series_coefs
    assert c.shape == (SERIES_ORDER + 1,)
    # order 0: the exact gain at a0
    np.testing.assert_allclose(c[0], _k_closed_form(SERIES_A0), rtol=1e-5)
    # order 1: central finite difference of the exact (float64) gain; truncation h^2 k'''/6 ~ 1e-9
    h = 1e-4
    fd = (_k_closed_form(SERIES_A0 + h) - _k_closed_form(SERIES_A0 - h)) / (2 * h)
    np.testing.assert_allclose(c[1], fd, rtol=1e-5)
    # all orders vs the Cauchy-integral coefficients: float32 nested jacfwd through 2000 value
    # iterations, measured <= 6.4e-7 relative (c3); rtol 1e-5 is ~15x that
    exact = _taylor_closed_form(SERIES_A0, SERIES_ORDER + 1)
    np.testing.assert_allclose(c, exact, rtol=1e-5)


def test_series_error_shrinks_like_h_to_order_plus_one(series_coefs):
    """Truncation error of the order-p series at a0 + h is e(h) = |c_{p+1}| h^{p+1} |1 + rho h + ...|,
    rho = c_{p+2} / c_{p+1}. Halving h gives e(h)/e(h/2) = 2^{p+1} (1 + rho h)/(1 + rho h/2) + ...;
    with |rho h| <= 0.5 (asserted from the exact coefficients) that factor is within [0.67, 1.2], so
    [0.5, 1.6] x 2^{p+1} is a loose band; a wrong order gives a factor-2 miss. The errors at h/2
    (>= 4e-6) are > 10x float32 rounding of k ~ 1.2 (~1e-7 per operation)."""
    exact = _taylor_closed_form(SERIES_A0, SERIES_ORDER + 3)
    h = 0.2
    for p in range(1, SERIES_ORDER + 1):
        coefs = jnp.asarray(series_coefs[: p + 1], jnp.float32)
        assert abs(exact[p + 2] / exact[p + 1] * h) <= 0.5
        for sign in (1.0, -1.0):
            a = SERIES_A0 + sign * np.array([h, h / 2])
            approx = np.asarray(lqr.series_gain(coefs, jnp.asarray(a, jnp.float32), SERIES_A0), np.float64)
            err = np.abs(approx - _k_closed_form(a))
            assert err[1] > 10 * 1e-7 * 1.2
            ratio = err[0] / err[1]
            assert 0.5 * 2 ** (p + 1) <= ratio <= 1.6 * 2 ** (p + 1), (p, sign, ratio)


def test_series_gain_evaluates_polynomial():
    coefs = jnp.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(lqr.series_gain(coefs, jnp.array([1.5, 2.5]), 0.5), [6.0, 17.0], rtol=1e-6)
    assert lqr.series_gain(coefs, jnp.asarray(0.5), 0.5).shape == ()


# ----------------------------------------------------------------------------- summaries


def test_summarize_and_decomposition_identities():
    rng = np.random.default_rng(0)
    w = np.array([0.1, 0.2, 0.3, 0.4])
    J_opt = -1.0 - rng.random(4)
    J_spec = J_opt - 0.1 * rng.random(4)
    J_gen = J_spec - 0.1 * rng.random(4)
    s = evaluate.summarize(J_gen, np.full(4, 0.01), w, J_opt, task_labels=[10, 11, 12, 13])
    assert s["mean"] == pytest.approx(w @ J_gen)
    assert s["regret"] == pytest.approx(w @ (J_opt - J_gen))
    assert s["regret_rel"] == pytest.approx(s["regret"] / abs(w @ J_opt))
    assert s["worst"] == pytest.approx(J_gen.min()) and s["worst_task"] == 10 + int(np.argmin(J_gen))
    assert s["worst_task_regret"] == pytest.approx((J_opt - J_gen).max())
    assert s["mean_stderr"] == pytest.approx(0.01 * np.sqrt(np.sum(w**2)))
    d = evaluate.decomposition(w, J_opt, J_spec, J_gen)
    # Problem 1: regret(gen) = optimization error of specialists + generalist-vs-specialist gap
    assert d["optimization_error_specialists"] + d["generalist_vs_specialists"] == pytest.approx(s["regret"])
    assert d["optimization_error_specialists"] > 0 and d["generalist_vs_specialists"] > 0
