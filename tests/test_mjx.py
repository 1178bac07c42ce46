"""MJX physics families: structure under jit + vmap, physics of the overrides, gradients.

CPU compile of MJX programs is expensive, so every family compiles ONE rollout function
(module fixture) that the structural and physical checks share; the gradient check compiles
one value_and_grad.
"""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gensp_jax.experiment.config import ConfigError, validate
from gensp_jax.tasks import FAMILIES
from gensp_jax.tasks.embodiment import embodiment_groups, task_slice
from gensp_jax.tasks.mjx import cartpole, pendulum, reacher, reacher_multi
from gensp_jax.tasks.mjx.base import mjx_module
from gensp_jax.tasks.mjx.reacher import fingertip

G = 9.81
STEPS = 120  # pendulum rollouts: 4.8 s at 0.04 s a step, >= 2 small-angle periods of L <= 1.5 m


def rollout(env, steps):
    """jit(vmap) rollout of `steps` steps under given actions: (keys [L], lane params, actions
    [L, steps, act_dim]) -> (obs [L, steps+1, obs_dim], reward, done [L, steps], qpos [L, steps])."""

    def one(key, task, actions):
        state = env.reset(key, task)

        def step(state, a):
            nxt, r, d = env.step(None, task, state, a)
            return nxt, (env.observe(task, nxt), r, d, nxt.qpos)

        _, (obs, r, d, q) = jax.lax.scan(step, state, actions)
        return jnp.concatenate([env.observe(task, state)[None], obs]), r, d, q

    return jax.jit(jax.vmap(one))


@pytest.fixture(scope="module")
def pend():
    """A 4-task pendulum with zero damping and lengths 0.5..1.5 (and one damped task), its
    rollout compiled once for STEPS steps."""
    spec = pendulum(tasks=[[1.0, 0.5, 0.0], [1.0, 1.5, 0.0], [0.5, 1.0, 0.0], [1.0, 1.0, 0.3]], start="down")
    return spec, rollout(spec.env, STEPS)


@pytest.fixture(scope="module")
def small_families():
    """(label, env, lane params, rollout compiled once) of cart-pole, the 2-link reacher and the
    two arms of the multi-embodiment reacher (its 2-link and 3-link groups, each its own padded
    env and batch), N=2 per env, 5-step rollouts."""
    multi = reacher_multi(n_tasks=4, horizon=5, frame_skip=1, n_heldout=2)
    entries = [(s.name, s.env, s.train.params) for s in (cartpole(n_tasks=2, horizon=5, frame_skip=1),
                                                         reacher(n_tasks=2, horizon=5, frame_skip=1))]
    entries += [(f"reacher_multi/{g.env.name}", g.env, task_slice(multi.train.params, g.start, g.stop))
                for g in embodiment_groups(multi.env, multi.train)]
    return [(label, env, jax.tree.map(jnp.asarray, params), rollout(env, env.horizon))
            for label, env, params in entries]


def test_registered_physics_families_validate():
    for name, n in (("pendulum", 3), ("cartpole", 3), ("reacher", 3), ("reacher_multi", 4)):
        assert name in FAMILIES
        spec = FAMILIES[name](n_tasks=n)
        fam = spec.train
        assert fam.descriptor.shape == (n, len(fam.descriptor_names))
        assert np.all(np.isfinite(fam.descriptor)) and spec.heldout.task_ids.max() < n
    multi = FAMILIES["reacher_multi"](n_tasks=4, n_heldout=4)
    assert multi.train.groups == (2, 2) and multi.heldout.groups == (2, 2)
    # Held-out tasks fall back to a specialist of their own arm.
    assert list(multi.heldout.task_ids[:2] // 2) == [0, 0] and list(multi.heldout.task_ids[2:] // 2) == [1, 1]
    np.testing.assert_array_equal(multi.train.act_mask, [[1, 1, 0], [1, 1, 0], [1, 1, 1], [1, 1, 1]])


def test_families_reset_and_step_under_jit_vmap(pend, small_families):
    """Every family: finite observations of the declared shape, finite rewards, no termination."""
    pend_spec, pend_run = pend
    entries = [("pendulum", pend_spec.env, jax.tree.map(jnp.asarray, pend_spec.train.params), pend_run)]
    for label, env, params, run in entries + small_families:
        n = jax.tree.leaves(params)[0].shape[0]
        steps = STEPS if label == "pendulum" else env.horizon
        keys = jax.random.split(jax.random.PRNGKey(0), n)
        actions = jax.random.normal(jax.random.PRNGKey(1), (n, steps, env.act_dim))
        obs, r, d, _ = run(keys, params, actions)
        assert obs.shape == (n, steps + 1, env.obs_dim), label
        assert r.shape == d.shape == (n, steps)
        assert bool(jnp.all(jnp.isfinite(obs))) and bool(jnp.all(jnp.isfinite(r))), label
        assert not bool(jnp.any(d)), label
        if hasattr(env, "obs_mask"):  # a padded arm: nothing outside its own slots
            assert bool(jnp.all(obs[..., env.obs_mask == 0] == 0.0)), label


def test_padded_link_has_no_effect_on_physics(small_families):
    """The 2-link arm in the 3-link spaces: whatever the third action entry AND whatever its
    zero-padded third link's length and mass (the ReacherEnv must read only its own links),
    the same trajectory and rewards, bit for bit."""
    label, env, params, run = small_families[2]
    assert label == "reacher_multi/reacher2" and env.act_dim == 3
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    actions = jax.random.normal(jax.random.PRNGKey(1), (2, env.horizon, 3))
    other = params.replace(lengths=params.lengths.at[:, 2].set(0.9), masses=params.masses.at[:, 2].set(2.0))
    a, b = run(keys, params, actions.at[..., 2].set(0.0)), run(keys, other, actions.at[..., 2].set(5.0))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)


def small_angle_period(qpos, dt):
    """Mean period of oscillations of qpos about pi from its upward zero crossings
    (linearly interpolated)."""
    x = np.asarray(qpos) - np.pi
    i = np.nonzero((x[:-1] < 0) & (x[1:] >= 0))[0]
    t = (i + x[i] / (x[i] - x[i + 1])) * dt  # crossing time
    return np.mean(np.diff(t))


def test_pendulum_period_matches_physical_pendulum(pend):
    """Free small oscillations (0.1 rad, no torque) of a uniform rod: T = 2 pi sqrt(2 L / (3 g))
    (I_pivot = m L^2 / 3, centre of mass at L / 2). Euler at 0.01 s has O(dt) phase error:
    1% tolerance is the measured error (~0.2%) with margin. The period does not depend on mass."""
    spec, run = pend
    env = spec.env
    keys = jax.random.split(jax.random.PRNGKey(2), 4)
    _, _, _, q = run(keys, jax.tree.map(jnp.asarray, spec.train.params), jnp.zeros((4, STEPS, 1)))
    q = np.asarray(q[..., 0])
    periods = [small_angle_period(q[i], env.dt) for i in range(3)]
    for L, T in zip([0.5, 1.5, 1.0], periods):
        expected = 2 * np.pi * np.sqrt(2 * L / (3 * G))
        assert abs(T - expected) / expected < 0.01, (L, T, expected)
    assert periods[1] > periods[0] * 1.6  # sqrt(3) longer for the 3x longer rod
    # damping 0.3 N m s: the amplitude decays; undamped it is kept (within 2% over 4.8 s)
    amp = lambda x, sl: np.max(np.abs(x[sl] - np.pi))
    assert amp(q[3], slice(-30, None)) < 0.7 * amp(q[3], slice(0, 30))
    assert amp(q[2], slice(-30, None)) > 0.98 * amp(q[2], slice(0, 30))


def test_pendulum_mass_scales_torque_response(pend):
    """From rest at the bottom, a constant torque tau gives theta_ddot = tau / (m L^2 / 3): half
    the mass, twice the angle after a short time (first 3 steps, small displacement; 5%)."""
    spec, run = pend
    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    actions = jnp.zeros((4, STEPS, 1)).at[:, :3].set(0.5)
    _, _, _, q0 = run(keys, jax.tree.map(jnp.asarray, spec.train.params), jnp.zeros((4, STEPS, 1)))
    _, _, _, q1 = run(keys, jax.tree.map(jnp.asarray, spec.train.params), actions)
    delta = np.asarray(q1 - q0)[:, 2, 0]  # same initial state: the torque's effect alone
    # task 2 (m=0.5, L=1) vs the damped task 3 (m=1, L=1: damping's effect after 0.12 s is small)
    assert 1.85 < delta[2] / delta[3] < 2.15
    # task 0 (m=1, L=0.5) vs task 1 (m=1, L=1.5): inertia ratio 9
    assert 8.0 < delta[0] / delta[1] < 10.0


def test_reacher_overrides_match_mjx_kinematics(small_families):
    """The overridden link lengths move MJX's own fingertip site to the closed-form tip."""
    mjx = mjx_module()
    label, padded, params, _ = small_families[3]  # the 3-link arm: two overridden child offsets and the tip site
    env = padded.inner
    q = jnp.array([0.3, -0.7, 1.1])
    site = jax.jit(jax.vmap(lambda task: mjx.kinematics(
        env.model_for(task), env.template.replace(qpos=q)).site_xpos[0, :2]))
    tips = jax.vmap(lambda task: fingertip(q, task.lengths))(params)
    np.testing.assert_allclose(site(params), tips, atol=1e-5)


def test_gradients_through_mjx_match_finite_differences():
    """d return / d (actions, pole length) through 3 cart-pole physics steps vs central
    differences (the same compiled function evaluates both). float32, eps 1e-2 on a smooth
    3-step map: 3% relative agreement (measured ~0.5%)."""
    spec = cartpole(n_tasks=1, horizon=3, frame_skip=1)
    env, task = spec.env, spec.train[0]
    key = jax.random.PRNGKey(4)

    def ret(actions, length):
        t = task.replace(pole_length=length)
        state = env.reset(key, t)

        def step(s, a):
            s, r, _ = env.step(None, t, s, a)
            return s, r

        return jnp.sum(jax.lax.scan(step, state, actions)[1])

    actions = 0.3 * jax.random.normal(key, (3, 1))
    length = jnp.asarray(task.pole_length)
    value_and_grad = jax.jit(jax.value_and_grad(ret, argnums=(0, 1)))
    _, (g_a, g_l) = value_and_grad(actions, length)
    eps, fd = 1e-2, []
    for d_a, d_l in [(jnp.eye(3)[i][:, None], 0.0) for i in range(3)] + [(jnp.zeros((3, 1)), 1.0)]:
        plus = value_and_grad(actions + eps * d_a, length + eps * d_l)[0]
        minus = value_and_grad(actions - eps * d_a, length - eps * d_l)[0]
        fd.append((plus - minus) / (2 * eps))
    analytic = jnp.concatenate([g_a[:, 0], g_l[None]])
    np.testing.assert_allclose(jnp.stack(fd), analytic, rtol=3e-2, atol=1e-3 * float(jnp.max(jnp.abs(analytic))))
    assert float(jnp.abs(g_l)) > 0  # the override is differentiable


def test_bad_physics_config_is_one_line():
    base = {"family": {"name": "pendulum", "mass": [2.0, 1.0]}, "policy": {}, "trainer": {"name": "ppo"},
            "budget": {"mode": "matched_per_task", "episodes_per_task": 2}, "run_dir": "/tmp/x"}
    from gensp_jax.experiment.build import build

    with pytest.raises(ConfigError, match="family.mass"):
        build(validate(base))
    with pytest.raises(ConfigError, match="family.start"):
        build(validate({**base, "family": {"name": "cartpole", "start": "sideways"}}))
    with pytest.raises(ConfigError, match="family.n_links"):
        build(validate({**base, "family": {"name": "reacher", "n_links": 4}}))
    with pytest.raises(ConfigError, match="family.solver_iterations: must be a positive integer"):
        build(validate({**base, "family": {"name": "hopper", "solver_iterations": 0}}))


@pytest.mark.parametrize("state_dependent", [False, True])
def test_masked_action_dims_have_no_effect_on_ppo_loss(state_dependent):
    """Padded action dims (act_mask 0): whatever the sampled value or the network's output there
    (mean, and log std when the std is an output), the PPO loss, its gradient and the entropy
    are unchanged (multi-embodiment families)."""
    from gensp_jax.policies.distributions import Gaussian
    from gensp_jax.train.ppo import PPOConfig, ppo_loss

    dist, cfg = Gaussian(3, log_std_offset=-0.5 if state_dependent else 0.0), PPOConfig(ent_coef=0.1)
    mask = jnp.array([[1.0, 1.0, 0.0]] * 4)
    key_o, key_a = jax.random.split(jax.random.PRNGKey(5))
    base_out = jax.random.normal(key_o, (4, 6 if state_dependent else 3))

    def apply(params, obs, tid, desc, time):
        return params["out"] + 0.0 * obs[:, :1], jnp.zeros(obs.shape[0])

    def loss(pad_out, pad_action):
        if state_dependent:  # columns 2 and 5: the padded dim's mean and log std
            params = {"out": base_out.at[:, 2].set(pad_out).at[:, 5].set(3.0 * pad_out)}
        else:
            params = {"out": base_out.at[:, 2].set(pad_out), "log_std": jnp.array([-0.5, -0.5, 3.0 * pad_out[0]])}
        action = jax.random.normal(key_a, (4, 3)).at[:, 2].set(pad_action)
        batch = {"obs": jnp.ones((4, 2)), "task_id": jnp.zeros(4, jnp.int32), "descriptor": jnp.zeros((4, 1)),
                 "action": action, "log_prob": jnp.full(4, -2.0), "advantage": jnp.array([1.0, -1.0, 0.5, 0.2]),
                 "target": jnp.zeros(4), "act_mask": mask}
        value, stats = ppo_loss(dist, apply, params, batch, cfg)
        return value, stats["entropy"]

    (l0, h0), (l1, h1) = loss(jnp.zeros(4), jnp.zeros(4)), loss(jnp.full(4, 0.7), jnp.full(4, -3.0))
    np.testing.assert_allclose([l0, h0], [l1, h1], rtol=1e-6)
    g = jax.grad(lambda p: loss(p, jnp.zeros(4))[0])(jnp.zeros(4))
    assert float(jnp.max(jnp.abs(g))) == 0.0


def test_brax_solver_caps_reach_the_model_and_keep_a_limit_step():
    """`solver_iterations` / `ls_iterations` set the MJX model's solver caps (the family's too)
    and reject non-positive values. With one active limit row the constraint cost is quadratic
    along the Newton direction, so one Newton iteration with a line search lands on the
    converged answer: a step with the cart pushed into the rail's end matches MuJoCo's default
    100 / 50 to f32 rounding."""
    from gensp_jax.tasks.mjx.brax_adapter import brax_env, inverted_pendulum

    default, capped = brax_env("inverted_pendulum"), brax_env("inverted_pendulum", 1, 4)
    assert (default.sys.opt.iterations, default.sys.opt.ls_iterations) == (100, 50)
    assert (capped.sys.opt.iterations, capped.sys.opt.ls_iterations) == (1, 4)
    fam_env = inverted_pendulum(n_tasks=2, solver_iterations=2).env.brax_env
    assert (fam_env.sys.opt.iterations, fam_env.sys.opt.ls_iterations) == (2, 50)
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="family.solver_iterations: must be a positive integer"):
            brax_env("inverted_pendulum", bad)

    def limit_step(env):
        state = env.reset(jax.random.PRNGKey(0))
        pipe = state.pipeline_state
        state = state.replace(pipeline_state=pipe.replace(qpos=pipe.qpos.at[0].set(0.999),
                                                          qvel=pipe.qvel.at[0].set(2.0)))
        nxt = env.step(state, jnp.array([1.0])).pipeline_state
        return nxt.qpos, nxt.qvel

    (q0, v0), (q1, v1) = (jax.tree.map(np.asarray, jax.jit(lambda: limit_step(e))()) for e in (default, capped))

    assert q0[0] > 1.0  # the limit is active (soft: the cart sinks into it)
    np.testing.assert_allclose(q1, q0, atol=1e-5)
    np.testing.assert_allclose(v1, v0, atol=1e-4)


@pytest.mark.slow
def test_brax_adapter_wraps_brax_env_and_trains():
    """brax's MJX inverted pendulum with the pole mass per task: PPO (generalist + specialists)
    runs a few updates; returns are finite, episodes terminate (the pole falls) and training
    raises the generalist's return (random pole-balancing lasts a few steps)."""
    from gensp_jax.policies.networks import PolicyConfig
    from gensp_jax.population import make_chunk, make_population
    from gensp_jax.tasks.mjx.brax_adapter import inverted_pendulum
    from gensp_jax.train.ppo import Collector, PPOConfig, make_networks, make_ppo

    spec = inverted_pendulum(n_tasks=2, horizon=30)
    env, fam = spec.env, spec.train
    assert (env.obs_dim, env.act_dim) == (4, 1)
    cfg = PPOConfig(updates=8, minibatches=2, epochs=2, lr=3e-3)
    policy = PolicyConfig(context="descriptor", head_hidden=(32,))
    pop = make_population(make_ppo(cfg, env, policy, 2, 32), make_ppo(cfg, env, policy, 2, 16, specialist=True))
    state = jax.jit(pop.init)(jax.random.PRNGKey(0), fam)
    # Termination reaches the trainer: with the initial policy the pole falls before the horizon
    # in some lanes, which are then invalid and earn nothing.
    _, apply, dist = make_networks(policy, env, 2, False, cfg)
    traj = jax.jit(Collector(env, apply, dist, 32, cfg).collect)(
        state.generalist.params, state.generalist.aux, fam, jax.random.PRNGKey(1)).traj
    valid, reward = np.asarray(traj.valid), np.asarray(traj.reward)
    assert valid[-1].mean() < 1.0  # some poles fell before the horizon
    assert np.all(reward[valid == 0] == 0.0)  # pins the collector's reward * alive
    chunk = jax.jit(make_chunk(pop, 8))
    state, metrics = chunk(state, fam)
    gen = np.asarray(metrics["generalist"]["mean_return"])
    assert np.all(np.isfinite(gen)) and np.all(np.isfinite(np.asarray(metrics["specialists"]["mean_return"])))
    assert int(state.generalist.step) == 8
    assert gen[-3:].mean() > gen[:3].mean()


@pytest.mark.slow
@pytest.mark.parametrize("trainer", ["diffrollout", "ppo"])
def test_reacher_multi_end_to_end(trainer, tmp_path):
    """gensp-train on the 2-link + 3-link reacher family: one train compile, a report with each
    arm's means, and the held-out evaluation (each task's specialist of its own arm)."""
    from omegaconf import OmegaConf

    from gensp_jax.experiment.cli import compose
    from gensp_jax.experiment.run import evaluate_run, train

    run_dir = str(tmp_path / "run")
    overrides = ["experiment=reacher_multi", f"trainer={trainer}", "family.n_tasks=4", "family.n_heldout=2",
                 "family.horizon=5", "family.frame_skip=1", "trainer.updates=4", "run.chunk_updates=2",
                 "budget.episodes_per_task=2", "eval.episodes=4", "run.plots=false", "run.progress=false"]
    if trainer == "ppo":  # the experiment's diffrollout window is no PPO key
        overrides += ["trainer.minibatches=2", "~trainer.window"]
    config = OmegaConf.to_container(compose(overrides + [f"run_dir={run_dir}"]), resolve=True)
    report = train(validate(config), config, log=lambda *a: None)
    assert report["timing"]["n_train_compiles"] == 1
    assert report["timing"]["program_cache"] in ("miss", "hit")  # the grouped MJX programs export
    arms = report["embodiments"]
    assert [(e["embodiment"], e["tasks"]) for e in arms] == [("reacher2", [0, 1]), ("reacher3", [2, 3])]
    assert all(np.isfinite(e["generalist_mean"]) and np.isfinite(e["specialists_mean"]) for e in arms)
    held = evaluate_run(run_dir, "heldout", episodes=4)
    assert [t["nearest_train_task"] // 2 for t in held["tasks"]] == [0, 1]
    assert [e["tasks"] for e in held["embodiments"]] == [[0], [1]]
