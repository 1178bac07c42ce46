"""The lesson's worked examples, reproduced as the lesson writes them (`docs/lesson.md` maps each
section and problem to the code; the lesson is `seed/000_ec2b303228ac6711.txt`).

Where the lesson prints numbers they are asserted to the precision it prints; where it gives a
program but no output (the MATLAB and Mathematica sections), the program is run as written and
its output asserted to the precision of its own format (`%.3f`; Mathematica's 6 digits).
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl

import gensp_jax as gs
from gensp_jax.oracles import lqr

# ----------------------------------------------------------------------------- section 6: the Python lab

N_TASKS, A_VALUES, B, LAM, GAMMA, HORIZON = 5, np.linspace(0.8, 1.1, 5), 0.5, 0.1, 0.99, 50


def simulate_task(a, k, n_episodes=64):
    """The lab's `simulate_task`, as written (u = k x, r = -(x^2 + lam u^2), noise 0.01)."""
    returns = []
    for _ in range(n_episodes):
        x = np.random.randn()
        G = 0.0
        disc = 1.0
        for _ in range(HORIZON):
            u = k * x
            r = -(x**2 + LAM * u**2)
            G += disc * r
            disc *= GAMMA
            w = 0.01 * np.random.randn()
            x = a * x + B * u + w
        returns.append(G)
    return np.mean(returns)


def test_lab_family_is_the_lessons(scalar_spec):
    """`scalar_linear()` is the lab's family: a_i = linspace(0.8, 1.1, 5), b = 0.5, lam = 0.1,
    gamma = 0.99, horizon 50, x0 ~ N(0, 1), w ~ N(0, 0.01^2), rho uniform."""
    env, p = scalar_spec.env, scalar_spec.train.params
    assert (env.horizon, env.discount, env.obs_dim, env.act_dim) == (HORIZON, GAMMA, 1, 1)
    np.testing.assert_allclose(p.A[:, 0, 0], A_VALUES, rtol=1e-6)
    np.testing.assert_allclose(p.B[:, 0, 0], B)
    np.testing.assert_allclose(p.Q[:, 0, 0], 1.0)
    np.testing.assert_allclose(p.R[:, 0, 0], LAM, rtol=1e-6)
    np.testing.assert_allclose(p.noise_chol[:, 0, 0], 0.01, rtol=1e-6)
    np.testing.assert_allclose(p.init_chol[:, 0, 0], 1.0)
    np.testing.assert_allclose(scalar_spec.train.weights, 1 / N_TASKS)


def test_lab_simulate_task_agrees_with_the_exact_return(scalar_spec):
    """The lab's Monte Carlo return of u = k x equals `lqr.linear_policy_return` with K = -k
    (the sign convention u = -K x) within 4 standard errors, on every task."""
    np.random.seed(0)
    env = scalar_spec.env
    k = -1.2
    for i, a in enumerate(A_VALUES):
        batches = np.array([simulate_task(a, k, n_episodes=20) for _ in range(20)])
        exact = float(lqr.linear_policy_return(scalar_spec.train[i], jnp.full((1, 1), -k), env.discount, env.horizon))
        stderr = batches.std(ddof=1) / math.sqrt(len(batches))
        assert abs(batches.mean() - exact) < 4 * stderr, (i, batches.mean(), exact, stderr)


def test_lab_grid_search_is_scored_exactly(scalar_spec):
    """The lab's `tune_specialist` grid, linspace(-5, 0, 51), scored by the exact return: its
    best k is within one grid step (0.1) of the discounted DARE gain on every task. The lab scores
    each k by 32 independent episodes instead; the standard error of such a mean (about
    sqrt(2 / 32) |J|, x0^2 being chi-square with 1 degree of freedom) is more than five times
    the spread of the exact returns over k_best +- 0.3 (three grid steps either side), so its
    choice among them is noise. Hence
    `lqr.grid_search_gain` scores each k exactly."""
    env = scalar_spec.env
    ks = jnp.linspace(-5.0, 0.0, 51)
    for i in range(N_TASKS):
        task = scalar_spec.train[i]
        k_best, J_best = lqr.grid_search_gain(task, env.discount, env.horizon, ks)
        k_dare = -float(lqr.stationary_gain(task, env.discount)[0, 0])
        assert abs(float(k_best) - k_dare) <= 0.1 + 1e-6
        near = ks[jnp.abs(ks - k_best) <= 0.3 + 1e-6]
        J_near = jax.vmap(lambda k: lqr.linear_policy_return(task, -k.reshape(1, 1), env.discount, env.horizon))(near)
        spread = float(J_best - jnp.min(J_near))
        stderr_32 = math.sqrt(2 / 32) * abs(float(J_best))
        assert 5 * spread < stderr_32, (i, spread, stderr_32)


# ----------------------------------------------------------------------------- section 9: MATLAB

def matlab_study():
    """The MATLAB section's script, as written (scipy for `lqr` and `care`)."""
    N, Q, R = 4, np.eye(2), np.array([[0.1]])
    A, Bs = [], []
    for i in range(1, N + 1):
        wn = 2 + 0.5 * (i - 1)
        zeta = 0.4 + 0.1 * (i - 1)
        A.append(np.array([[0.0, 1.0], [-wn**2, -2 * zeta * wn]]))
        Bs.append(np.array([[0.0], [1.0]]))

    def lqr_(A_, B_):
        P = sl.solve_continuous_are(A_, B_, Q, R)
        return np.linalg.solve(R, B_.T @ P)

    def care_trace(A_, B_, K):  # P = care(A - B K, B, Q + K' R K, R); J = trace(P)
        return np.trace(sl.solve_continuous_are(A_ - B_ @ K, B_, Q + K.T @ R @ K, R))

    def cost(A_, B_, K):  # the true expected cost of u = -K x from x0 ~ N(0, I): Lyapunov
        Acl = A_ - B_ @ K
        return np.trace(sl.solve_continuous_lyapunov(Acl.T, -(Q + K.T @ R @ K)))

    K_spec = [lqr_(A[i], Bs[i]) for i in range(N)]
    K_gen = lqr_(sum(A) / N, sum(Bs) / N)
    return {
        "J_spec": np.array([care_trace(A[i], Bs[i], K_spec[i]) for i in range(N)]),
        "J_gen": np.array([care_trace(A[i], Bs[i], K_gen) for i in range(N)]),
        "cost_spec": np.array([cost(A[i], Bs[i], K_spec[i]) for i in range(N)]),
        "cost_gen": np.array([cost(A[i], Bs[i], K_gen) for i in range(N)]),
    }


def test_matlab_study_as_written():
    """The script prints `Avg specialist cost: 1.456` and `Avg generalist cost: 1.458`. Its
    `care(A - B K, B, Q + K'RK, R)` is not the cost of playing K (that is a Lyapunov equation):
    by the true cost every specialist beats the averaged-model gain (1.558 against 1.571 on
    average), by the script's proxy the generalist looks better on joints 1 and 2. (`joint2` holds
    the same joints, discretized by zero-order hold: `test_tasks.py`.)"""
    out = matlab_study()
    assert f"{out['J_spec'].mean():.3f}" == "1.456"
    assert f"{out['J_gen'].mean():.3f}" == "1.458"
    assert f"{out['cost_spec'].mean():.3f}" == "1.558"
    assert f"{out['cost_gen'].mean():.3f}" == "1.571"
    assert np.all(out["cost_spec"] <= out["cost_gen"])
    assert np.all(out["J_gen"][:2] < out["J_spec"][:2])


# ----------------------------------------------------------------------------- section 10: Mathematica

def test_care_scalar_gain_is_the_riccati_law():
    """K(a) = R^-1 B^T P with P the stabilizing root of 2 a p - p^2 b^2 / r + q = 0; for
    b = q = 1, r = 0.1 the exact law is k(a) = a + sqrt(a^2 + 10)."""
    a = np.linspace(-3.0, 3.0, 61)
    k = np.asarray(lqr.care_scalar_gain(a, 1.0, 1.0, 0.1))
    np.testing.assert_allclose(k, a + np.sqrt(a**2 + 10), rtol=1e-6)
    for b, q, r in ((1.0, 1.0, 0.1), (0.5, 2.0, 0.3), (-1.5, 1.0, 1.0)):
        k = np.asarray(lqr.care_scalar_gain(a, b, q, r), np.float64)
        p = r * k / b
        assert np.all(p > 0) and np.all(a - b * k < 0)  # P > 0, closed loop stable
        np.testing.assert_allclose(2 * a * p - p**2 * b**2 / r + q, 0.0, atol=2e-5 * (1 + np.max(p**2 * b**2 / r)))


def test_care_series_around_zero_as_printed():
    """`Series[k[a], {a, 0., 2}]` with b = q = 1, r = 0.1: 3.16228 + 1. a + 0.158114 a^2
    (sqrt(10) + a + a^2 / (2 sqrt(10))), to Mathematica's 6 printed digits; and the closed form
    sqrt(q / r) + a / b + sqrt(r / q) a^2 / (2 b^2) for other b > 0, q, r."""
    coefs = np.asarray(lqr.care_scalar_series_coefficients(0.0, 2, 1.0, 1.0, 0.1))
    assert [float(f"{c:.6g}") for c in coefs] == [3.16228, 1.0, 0.158114]
    np.testing.assert_allclose(coefs, [math.sqrt(10), 1.0, 1 / (2 * math.sqrt(10))], rtol=1e-6)
    for b, q, r in ((0.5, 2.0, 0.3), (2.0, 3.0, 0.5)):
        coefs = np.asarray(lqr.care_scalar_series_coefficients(0.0, 4, b, q, r))
        s = b * b * q / r
        closed = [math.sqrt(q / r), 1 / b, math.sqrt(r / q) / (2 * b * b), 0.0, -1 / (8 * b * s**1.5)]
        np.testing.assert_allclose(coefs, closed, rtol=2e-6, atol=1e-7)


def test_care_series_error_over_the_plot_range():
    """On the Plot's range a in [-0.5, 0.5]: the order-2 series (`kSeries`) and the first-order
    expansion (the comment's `kGen`) are worst at |a| = 0.5, by the closed form's remainders
    there (float64): |sqrt(a^2 + 10) - sqrt(10) - a^2 / (2 sqrt(10))| (~2.44e-4) and
    |sqrt(a^2 + 10) - sqrt(10)| (~3.93e-2)."""
    a = np.linspace(-0.5, 0.5, 101)
    exact = np.asarray(lqr.care_scalar_gain(a))
    root = math.sqrt(0.25 + 10)
    remainders = {2: abs(root - math.sqrt(10) - 0.25 / (2 * math.sqrt(10))), 1: abs(root - math.sqrt(10))}
    for order, worst in remainders.items():
        coefs = lqr.care_scalar_series_coefficients(0.0, order)
        err = np.abs(np.asarray(lqr.series_gain(coefs, a, 0.0)) - exact)
        assert abs(err.max() - worst) < 0.005 * worst + 2e-6, (order, err.max())
        assert np.argmax(err) in (0, len(a) - 1)


def test_care_gain_is_the_limit_of_the_discrete_gain():
    """The continuous law is the dt -> 0 limit of the discrete undiscounted LQR gain
    (`lqr.stationary_gain`) of the Euler-discretized system x' = (1 + a dt) x + b dt u, cost
    dt (q x^2 + r u^2): within 0.5% at dt = 1e-3, and closer than at dt = 1e-2."""
    a = np.array([-0.5, 0.0, 0.5], np.float32)
    exact = np.asarray(lqr.care_scalar_gain(a))

    def discrete(dt):
        one = jnp.ones((1, 1))
        def gain(a_):
            task = gs.LinearParams(A=one * (1 + a_ * dt), B=one * dt, Q=one * dt, R=one * 0.1 * dt,
                                   noise_chol=one * 0.0, init_chol=one)
            return lqr.stationary_gain(task, 1.0, iters=6000)[0, 0]
        return np.asarray(jax.jit(jax.vmap(gain))(jnp.asarray(a)))

    fine, coarse = np.abs(discrete(1e-3) / exact - 1), np.abs(discrete(1e-2) / exact - 1)
    assert np.all(fine < 5e-3) and np.all(fine < coarse), (fine, coarse)


# ----------------------------------------------------------------------------- section 2, problems 1-3, 5

def test_problem1_decomposition_on_the_lab(scalar_spec):
    """R(gen) = [J*_spec - sum rho J_i(spec)] + [sum rho (J_i(spec) - J_i(gen))], with the lab's
    exact returns: J* the Riccati optimum, the specialists' own DARE gains and the MATLAB-style
    averaged-model gain as the generalist. Regret >= 0 (section 2) for both."""
    env, fam = scalar_spec.env, scalar_spec.train
    g, H = env.discount, env.horizon
    ret = jax.vmap(lambda task, K: lqr.linear_policy_return(task, K, g, H))
    J_opt = np.asarray(gs.oracle_returns(scalar_spec), np.float64)
    K_spec = jax.vmap(lambda t: lqr.stationary_gain(t, g))(fam.params)
    K_avg = lqr.averaged_model_gain(fam.params, g, fam.weights)
    J_spec = np.asarray(ret(fam.params, K_spec), np.float64)
    J_gen = np.asarray(ret(fam.params, jnp.broadcast_to(K_avg, K_spec.shape)), np.float64)
    w = np.asarray(fam.weights, np.float64)
    gen = gs.summarize(J_gen, np.zeros(N_TASKS), w, J_opt)
    spec = gs.summarize(J_spec, np.zeros(N_TASKS), w, J_opt)
    d = gs.decomposition(w, J_opt, J_spec, J_gen)
    assert d["optimization_error_specialists"] + d["generalist_vs_specialists"] == pytest.approx(gen["regret"], abs=1e-12)
    assert d["optimization_error_specialists"] == pytest.approx(spec["regret"], abs=1e-12)
    assert gen["regret"] >= 0 and spec["regret"] >= 0 and d["generalist_vs_specialists"] > 0
    assert gen["mean"] == pytest.approx(w @ J_gen)  # J(pi) = sum_i rho(i) J_i(pi)


def test_section3_and_problem2_scaling_and_condition():
    """Section 3: with n_i = n / N a specialist's C sqrt(d / n_i) is C sqrt(d N / n). Problem 2:
    with A_i(gen) = A_i(spec) + Delta, the generalist's mean loss is lower exactly when
    Delta < C (sqrt(dN/n) - sqrt(d/n)); the threshold is 0 at N = 1 and grows with N."""
    rng = np.random.default_rng(0)
    C, d, n = 0.5, 97, 4096
    thresholds = []
    for N in (1, 2, 4, 8, 16, 32, 64):
        n_i = n / N
        assert C * math.sqrt(d / n_i) == pytest.approx(C * math.sqrt(d * N / n))
        threshold = C * (math.sqrt(d * N / n) - math.sqrt(d / n))
        thresholds.append(threshold)
        A_spec = rng.uniform(0, 0.1, N)
        rho = rng.dirichlet(np.ones(N))
        for delta in (0.5 * threshold, 2 * threshold + 1e-3):
            L_spec = rho @ (A_spec + C * math.sqrt(d * N / n))
            L_gen = rho @ (A_spec + delta + C * math.sqrt(d / n))
            assert (L_gen < L_spec) == (delta < threshold)
    assert thresholds[0] == 0 and np.all(np.diff(thresholds) > 0)


def test_problem3_bandit_regret_one_half():
    """r_1 = (1, 0), r_2 = (0, 1): a generalist without a descriptor playing (p, 1 - p) gets
    J = 1/2 for every p, specialists 1, so the regret is 1/2 whatever the data."""
    spec = gs.FAMILIES["bandit"]()
    fam, env = spec.train, spec.env
    r = np.asarray(fam.params.rewards)
    np.testing.assert_array_equal(r, [[1.0, 0.0], [0.0, 1.0]])
    J_star = np.asarray(jax.vmap(env.optimal_return)(fam.params))
    np.testing.assert_array_equal(J_star, [1.0, 1.0])
    w = np.asarray(fam.weights, np.float64)
    for p in np.linspace(0.0, 1.0, 11):
        J = r[:, 0] * p + r[:, 1] * (1 - p)
        assert w @ J == pytest.approx(0.5, abs=1e-12)
        assert gs.summarize(J, np.zeros(2), w, J_star)["regret"] == pytest.approx(0.5, abs=1e-12)
    # The same through the env: a context-free policy always pulling arm 0, then arm 1.
    for arm in (0, 1):
        G = gs.task_returns(env, lambda params, obs, tid, desc, t: jnp.int32(arm), None, fam,
                            jax.random.PRNGKey(0), 4, per_task_params=False)
        np.testing.assert_array_equal(np.asarray(G), np.asarray(r[:, arm])[:, None].repeat(4, 1))


def test_problem5_mean_and_worst_case_disagree():
    """Problem 5's situation: J(gen) > J(spec) but J_min(gen) < J_min(spec); the report gives
    both (`mean`, `worst`, `worst_task`), so a safety-critical deployment can read the worst."""
    J_opt = np.array([1.0, 1.0, 1.0, 1.0])
    w = np.full(4, 0.25)
    gen = gs.summarize(np.array([0.99, 0.98, 0.97, 0.30]), np.zeros(4), w, J_opt)
    spec = gs.summarize(np.array([0.70, 0.70, 0.70, 0.65]), np.zeros(4), w, J_opt)
    assert gen["mean"] > spec["mean"] and gen["worst"] < spec["worst"]
    assert gen["worst_task"] == 3 and gen["worst_task_regret"] == pytest.approx(0.70)
