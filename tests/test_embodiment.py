"""Several embodiments in one family: each group stepped as its own vmapped batch.

The reference is a family where grouping is NOT needed: linear systems of state size 1 and 2,
both written in the padded 2-dim space (zeros in the missing rows and columns), so one plain
`LinearGaussianEnv` plays every task in one batch. The grouped path plays the same tasks with
per-embodiment envs that only see their own dims (`PaddedEnv` over `FirstDims`), as an MJX
family must. Every number (returns, trained params, the specialists) must agree.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gensp_jax.evaluate import task_returns
from gensp_jax.policies.networks import PolicyConfig
from gensp_jax.population import make_chunk, make_population
from gensp_jax.tasks import FAMILIES
from gensp_jax.tasks.mjx.mjcf import MJCFEnv
from gensp_jax.tasks.base import Env, make_family
from gensp_jax.tasks.mjx.brax_adapter import BraxTaskEnv
from gensp_jax.tasks.embodiment import EmbodimentEnv, PaddedEnv, embodiment_groups
from gensp_jax.tasks.linear import LinearGaussianEnv, LinearParams
from gensp_jax.train.diffrollout import DiffRolloutConfig, make_diffrollout
from gensp_jax.train.rollout import family_returns, lane_groups, lane_tasks

H, GAMMA, D = 8, 0.95, 2  # horizon, discount, padded state size


@dataclasses.dataclass(frozen=True, eq=False)
class FirstDims:
    """The padded linear system restricted to its first k state and action dims: what a
    k-dim embodiment's own env computes (noise drawn at the padded size, its first k entries)."""

    k: int
    horizon: int = H
    discount: float = GAMMA

    obs_dim = property(lambda self: self.k)
    act_dim = property(lambda self: self.k)

    def reset(self, key, task):
        return (task.init_chol @ jax.random.normal(key, (D,)))[: self.k]

    def step(self, key, task, x, u):
        k = self.k
        reward = -(x @ task.Q[:k, :k] @ x + u @ task.R[:k, :k] @ u)
        w = (task.noise_chol @ jax.random.normal(key, (D,)))[:k]
        return task.A[:k, :k] @ x + task.B[:k, :k] @ u + w, reward, jnp.zeros((), bool)

    def observe(self, task, x):
        return x


def padded_params(n_per: int) -> LinearParams:
    """n_per tasks of state size 1 (padded) then n_per of size 2, every matrix `[2, 2]`."""
    a = np.linspace(0.8, 1.1, 2 * n_per)
    A, B, Q, R, noise, init = (np.zeros((2 * n_per, D, D), np.float32) for _ in range(6))
    for i in range(2 * n_per):
        k = 1 if i < n_per else 2
        A[i, :k, :k] = a[i] * np.eye(k) + (0.1 * np.array([[0, 1], [-1, 0]]) if k == 2 else 0.0)
        B[i, :k, :k], Q[i, :k, :k], R[i, :k, :k] = 0.5 * np.eye(k), np.eye(k), 0.1 * np.eye(k)
        noise[i, :k, :k], init[i, :k, :k] = 0.1 * np.eye(k), np.eye(k)
    return LinearParams(A=A, B=B, Q=Q, R=R, noise_chol=noise, init_chol=init)


@pytest.fixture(scope="module")
def setup():
    n_per = 2
    members = tuple(PaddedEnv(FirstDims(k), obs_dim=D, act_dim=D, obs_index=tuple(range(k)), name=f"dim{k}")
                    for k in (1, 2))
    grouped_env = EmbodimentEnv(members)
    raw = np.stack([np.repeat([1.0, 2.0], n_per), np.linspace(0.8, 1.1, 2 * n_per)], 1)
    plain = make_family(padded_params(n_per), raw, raw, np.arange(2 * n_per), ("dims", "a"))
    grouped = plain.replace(groups=(n_per, n_per), act_mask=np.stack([m.act_mask for m in members for _ in range(n_per)]))
    reference_env = LinearGaussianEnv(obs_dim=D, act_dim=D, horizon=H, discount=GAMMA)
    return grouped_env, grouped, reference_env, plain


def test_padded_env_embeds_and_ignores_padded_actions(setup):
    env, family, _, _ = setup
    small, task = env.members[0], family[0]
    x = small.reset(jax.random.PRNGKey(0), task)
    np.testing.assert_array_equal(small.observe(task, x), jnp.array([x[0], 0.0]))
    np.testing.assert_array_equal(small.obs_mask, [1.0, 0.0])
    np.testing.assert_array_equal(small.act_mask, [1.0, 0.0])
    step = jax.jit(lambda u: small.step(jax.random.PRNGKey(1), task, x, u)[:2])
    a, b = step(jnp.array([0.3, 0.0])), step(jnp.array([0.3, -7.0]))
    np.testing.assert_array_equal(a[0], b[0])
    assert float(a[1]) == float(b[1])
    with pytest.raises(TypeError, match="embodiment_groups"):
        env.step(None, task, x, jnp.zeros(2))
    with pytest.raises(ValueError, match="obs_index"):
        PaddedEnv(FirstDims(2), obs_dim=2, act_dim=2, obs_index=(0, 0))


def test_every_env_declares_its_capabilities():
    """Env capabilities are declared on the `Env` protocol, never probed: every family's env
    (the brax adapter's by its class: building one imports brax) is an `Env` and says whether its
    actions are discrete, whether it is a family of several embodiments and whether it has a
    closed-form optimum; only the bandit has discrete actions and an optimum, only the
    several-embodiment reacher members."""
    assert Env in BraxTaskEnv.__mro__
    assert (BraxTaskEnv.n_actions, BraxTaskEnv.members, BraxTaskEnv.optimal_return, BraxTaskEnv.optimal_action) == \
        (None,) * 4
    assert Env in MJCFEnv.__mro__ and MJCFEnv.members is None and MJCFEnv.n_actions is None
    for name, build in FAMILIES.items():
        if name in ("hopper", "inverted_pendulum", "mjcf", "playground"):  # by class; they need a model
            continue
        spec = build()
        env, task = spec.env, spec.train[0]
        assert Env in type(env).__mro__, name
        if name == "bandit":
            assert env.n_actions == 2 and env.members is None
            assert float(env.optimal_return(task)) == 1.0 and int(env.optimal_action(task)) == 0
            continue
        assert (env.n_actions, env.optimal_return, env.optimal_action) == (None,) * 3, name
        if name == "reacher_multi":
            assert [type(m) for m in env.members] == [PaddedEnv] * 2
            assert all(m.members is None and m.n_actions is None for m in env.members)
        else:
            assert env.members is None, name


def test_groups_and_lane_layout(setup):
    env, family, _, _ = setup
    assert [(g.env.name, g.start, g.stop) for g in embodiment_groups(env, family)] == [("dim1", 0, 2), ("dim2", 2, 4)]
    groups = lane_groups(env, family, 12)
    assert [(g.lane_start, g.lane_stop) for g in groups] == [(0, 6), (6, 12)]
    for sampling in ("stratified", "random"):
        tasks = np.asarray(lane_tasks(jax.random.PRNGKey(3), family, 12, sampling, env))
        assert np.all(tasks[:6] < 2) and np.all(tasks[6:] >= 2), sampling
    # A sub-family keeps its embodiment: tasks of the second group only.
    sub = family.take(np.array([2, 3]))
    assert sub.groups == (0, 2) and [g.env.name for g in embodiment_groups(env, sub)] == ["dim2"]
    with pytest.raises(ValueError, match="ordered by embodiment"):
        family.take(np.array([3, 0]))
    with pytest.raises(ValueError, match="budget"):
        lane_groups(env, family, 5)  # 5 lanes do not split 2:2 over 4 tasks


def test_grouped_returns_equal_one_batch(setup):
    """Rollouts and evaluation: grouped per-embodiment batches == one padded batch."""
    env, family, ref_env, plain = setup
    policy = lambda p, obs, tid, desc, t: -p * obs
    gains = jnp.linspace(0.5, 1.5, family.n_tasks)[:, None]
    act = lambda obs, tid, desc, t: -0.7 * obs

    @jax.jit
    def both(key):
        tasks, keys = lane_tasks(key, family, 8, "stratified", env), jax.random.split(key, 8)
        return [(task_returns(e, policy, gains, f, key, 16, per_task_params=True),
                 family_returns(e, act, f, tasks, keys)) for e, f in ((env, family), (ref_env, plain))]

    (G, R), (G_ref, R_ref) = both(jax.random.PRNGKey(7))
    np.testing.assert_allclose(G, G_ref, rtol=1e-6)
    np.testing.assert_allclose(R, R_ref, rtol=1e-6)


def test_grouped_population_trains_like_one_batch(setup):
    """Differentiable rollouts, generalist and specialists (one specialist trainer per
    embodiment, each group vmapped): the same parameters as training on the one padded batch."""
    env, family, ref_env, plain = setup
    cfg = DiffRolloutConfig(updates=2, lr=0.01)
    policy = PolicyConfig(context="descriptor", head_hidden=(8,), context_dim=4, context_hidden=())
    n = family.n_tasks

    def population(e, members):
        gen = make_diffrollout(cfg, e, policy.build(D, n), 8)
        spec = tuple(make_diffrollout(cfg, m, policy.build(D, n, specialist=True), 4) for m in members)
        return make_population(gen, spec if len(spec) > 1 else spec[0])

    results = []
    for pop, fam in ((population(env, env.members), family), (population(ref_env, (ref_env,)), plain)):
        state, metrics = jax.jit(lambda k, f: make_chunk(pop, 2)(pop.init(k, f), f))(jax.random.PRNGKey(0), fam)
        results.append((state, metrics))
    (s, m), (s_ref, m_ref) = results
    for a, b in zip(jax.tree.leaves((s.generalist.params, s.specialists.params)),
                    jax.tree.leaves((s_ref.generalist.params, s_ref.specialists.params))):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    assert m["specialists"]["mean_return"].shape == (2, n)


def test_grouped_ppo_keeps_padded_actions_out(setup):
    """PPO's collection on a family of two embodiments: lanes grouped by embodiment, padded
    action dims exactly 0 in the transitions (they never reach the physics nor the loss)."""
    from gensp_jax.train.ppo import Collector, PPOConfig, make_networks, make_ppo

    env, family, _, _ = setup
    cfg = PPOConfig(minibatches=2, epochs=1)
    policy = PolicyConfig(head_hidden=(8,))
    init, apply, dist = make_networks(policy, env, family.n_tasks, False, cfg)
    params = init(jax.random.PRNGKey(0), jnp.zeros(D), jnp.zeros((), jnp.int32), family.descriptor[0])
    ppo = make_ppo(cfg, env, policy, family.n_tasks, 8)
    aux = jax.jit(ppo.init)(jax.random.PRNGKey(0), family).aux
    collect = jax.jit(Collector(env, apply, dist, 8, cfg).collect)
    traj, tasks, returns = collect(params, aux, family, jax.random.PRNGKey(2))[:3]
    assert traj.action.shape == (H, 8, D) and returns.shape == (8,)
    assert np.all(np.asarray(tasks)[:4] < 2) and np.all(np.asarray(tasks)[4:] >= 2)
    assert np.all(np.asarray(traj.action)[:, :4, 1] == 0.0) and np.all(np.asarray(traj.action)[:, 4:, 1] != 0.0)
    assert np.all(np.asarray(traj.obs)[:, :4, 1] == 0.0)


@pytest.mark.slow
def test_grouped_ppo_population_runs(setup):
    """PPO generalist + one specialist trainer per embodiment: a chunk runs, finite."""
    from gensp_jax.train.ppo import PPOConfig, make_ppo

    env, family, _, _ = setup
    cfg, policy = PPOConfig(minibatches=2, epochs=1), PolicyConfig(head_hidden=(8,))
    ppo = make_ppo(cfg, env, policy, family.n_tasks, 8)
    spec = tuple(make_ppo(cfg, m, policy, family.n_tasks, 4, specialist=True) for m in env.members)
    pop = make_population(ppo, spec)
    _, metrics = jax.jit(lambda k, f: make_chunk(pop, 2)(pop.init(k, f), f))(jax.random.PRNGKey(0), family)
    for pop in ("generalist", "specialists"):  # both arms' specialist groups trained, finite
        assert bool(jnp.all(jnp.isfinite(metrics[pop]["loss"]))) and bool(jnp.all(jnp.isfinite(metrics[pop]["mean_return"])))
