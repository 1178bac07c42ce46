"""PPO, behavior cloning and BC+RL: hand-checked pieces and structural equalities."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from gensp_jax import PolicyConfig, make_population, scalar_linear, vmap_trainer
from gensp_jax import evaluate as ev
from gensp_jax.oracles import lqr
from gensp_jax.policies.distributions import Categorical, Gaussian
from gensp_jax.tasks.bandit import bandit as make_bandit
from gensp_jax.train import bc
from gensp_jax.train.ppo import PPOConfig, compute_gae, make_ppo, normalize_advantages, ppo_loss

DEFAULT_CODEGEN = {"xla_backend_optimization_level": 3}  # XLA's default


def test_gae_hand_computed():
    # T=3, one lane, gamma=0.9, lambda=0.5, episode ends at t=2 (done), so V_3 is ignored.
    r = jnp.array([[1.0], [2.0], [3.0]])
    v = jnp.array([[0.5], [1.0], [1.5]])
    d = jnp.array([[0.0], [0.0], [1.0]])
    adv, target = compute_gae(r, v, d, jnp.array([100.0]), 0.9, 0.5)
    # deltas: d2 = 3 - 1.5 = 1.5; d1 = 2 + 0.9*1.5 - 1.0 = 2.35; d0 = 1 + 0.9*1.0 - 0.5 = 1.4
    # A2 = 1.5; A1 = 2.35 + 0.45*1.5 = 3.025; A0 = 1.4 + 0.45*3.025 = 2.76125
    np.testing.assert_allclose(adv[:, 0], [2.76125, 3.025, 1.5], rtol=1e-6)
    np.testing.assert_allclose(target[:, 0], [3.26125, 4.025, 3.0], rtol=1e-6)
    # Without done, the last step bootstraps from last_value: A2 = 3 + 0.9*100 - 1.5.
    adv2, _ = compute_gae(r, v, jnp.zeros_like(d), jnp.array([100.0]), 0.9, 0.5)
    assert float(adv2[2, 0]) == pytest.approx(91.5)


def test_ppo_clipped_loss_matches_direct_formula():
    dist = Gaussian(1)
    rng = np.random.default_rng(0)
    B = 64
    mean_new = rng.normal(size=(B, 1)).astype(np.float32)
    batch = {"obs": jnp.asarray(mean_new), "task_id": jnp.zeros(B, jnp.int32), "descriptor": jnp.zeros((B, 1)),
             "action": jnp.asarray(rng.normal(size=(B, 1)), jnp.float32),
             "log_prob": jnp.asarray(rng.normal(size=B) - 1.5, jnp.float32),
             "advantage": jnp.asarray(rng.normal(size=B), jnp.float32),
             "target": jnp.asarray(rng.normal(size=B), jnp.float32)}
    value = jnp.asarray(rng.normal(size=B), jnp.float32)
    apply = lambda p, obs, tid, desc, time=None: (obs, value)  # the "network" returns the obs as its mean
    params = {"log_std": jnp.array([-0.3])}
    cfg = PPOConfig(clip_eps=0.2, vf_coef=0.5, ent_coef=0.01)
    loss, stats = ppo_loss(dist, apply, params, batch, cfg)
    # Direct formula in float64.
    s = np.exp(-0.3)
    a, m = np.asarray(batch["action"], np.float64)[:, 0], mean_new[:, 0].astype(np.float64)
    logp = -0.5 * ((a - m) / s) ** 2 - np.log(s) - 0.5 * np.log(2 * np.pi)
    ratio = np.exp(logp - np.asarray(batch["log_prob"], np.float64))
    A = np.asarray(batch["advantage"], np.float64)
    pl = -np.mean(np.minimum(ratio * A, np.clip(ratio, 0.8, 1.2) * A))
    vl = 0.5 * np.mean((np.asarray(value, np.float64) - np.asarray(batch["target"], np.float64)) ** 2)
    ent = np.log(s) + 0.5 * (1 + np.log(2 * np.pi))
    assert float(stats["policy_loss"]) == pytest.approx(pl, rel=1e-5)
    assert float(stats["value_loss"]) == pytest.approx(vl, rel=1e-5)
    assert float(loss) == pytest.approx(pl + 0.5 * vl - 0.01 * ent, rel=1e-5)
    assert 0.0 < float(stats["clip_frac"]) < 1.0  # the data exercises both branches of the clip


def test_tanh_gaussian_log_prob_is_change_of_variables():
    dist = Gaussian(1, tanh=True, scale=2.0)
    out, u = jnp.array([[0.3]]), jnp.array([[0.7]])
    base = Gaussian(1).log_prob(out, u, jnp.array([0.1]))
    a_prime = 2.0 * (1 - np.tanh(0.7) ** 2)  # d a / d u
    assert float(dist.log_prob(out, u, jnp.array([0.1]))[0]) == pytest.approx(float(base[0]) - np.log(a_prime), rel=1e-5)


@pytest.mark.parametrize("log_std", ["state_independent", "state_dependent"])
def test_init_log_std_sets_the_initial_std_of_either_parametrization(log_std):
    """The actor's last layer starts at variance scale 0.01 over tanh features (|h| <= 1), so a
    state-dependent log-std output starts within std 0.1 of 0 and the offset puts it at
    init_log_std, like the state-independent parameter (without it, it would start at 0)."""
    from gensp_jax.train.ppo import make_networks

    spec = scalar_linear(n_tasks=2, horizon=5)
    cfg = PPOConfig(log_std=log_std, init_log_std=-0.7)
    init, apply, dist = make_networks(PolicyConfig(context="descriptor", head_hidden=(16,)), spec.env, 2, False, cfg)
    params = init(jax.random.PRNGKey(0), jnp.zeros((1,)), jnp.zeros((), jnp.int32), spec.train.descriptor[0])
    obs = jax.random.normal(jax.random.PRNGKey(1), (32, 1))
    out, _ = apply(params, obs, jnp.zeros(32, jnp.int32), jnp.broadcast_to(spec.train.descriptor[0], (32,) + spec.train.descriptor.shape[1:]))
    _, ls = dist.split(out, params.get("log_std"))
    assert float(jnp.max(jnp.abs(ls + 0.7))) < 0.3          # 3 sigma
    assert float(jnp.abs(jnp.mean(ls) + 0.7)) < 0.1


def test_per_task_advantage_normalization():
    adv = jnp.array([[1.0, 100.0, 3.0, 300.0]])  # lanes 0, 2 are task 0; lanes 1, 3 task 1
    out = normalize_advantages(adv, jnp.array([0, 1, 0, 1]), 2, "per_task")
    np.testing.assert_allclose(out[0], [-1, -1, 1, 1], atol=1e-5)


def _probe_cfg(**kw):
    return PPOConfig(updates=60, epochs=4, minibatches=1, lr=1e-2, normalize_value=False, **kw)


def test_probe_env_value_is_learned():
    """Constant reward 1, one step: the critic must learn V = 1 (no value normalization)."""
    spec = make_bandit(n_tasks=1, n_arms=2, reward_tables=[[1.0, 1.0]])
    trainer = make_ppo(_probe_cfg(), spec.env, PolicyConfig(context="none", head_hidden=(8,)), 1, 64)
    state = trainer.init(jax.random.PRNGKey(0), spec.train)
    step = jax.jit(trainer.update)
    for _ in range(60):
        state, metrics = step(state, spec.train)
    from gensp_jax.train.ppo import make_networks

    _, apply, _ = make_networks(PolicyConfig(context="none", head_hidden=(8,)), spec.env, 1, False, _probe_cfg())
    _, value = apply(state.params, jnp.zeros((1,)), jnp.zeros((), jnp.int32), spec.train.descriptor[0])
    assert float(value) == pytest.approx(1.0, abs=0.02)  # Adam at lr 1e-2 on a constant target
    assert float(metrics["mean_return"]) == 1.0


def test_vmapped_ppo_specialists_equal_solo_runs():
    spec = scalar_linear(n_tasks=3, horizon=5)
    cfg = PPOConfig(updates=3, epochs=2, minibatches=2)
    one = make_ppo(cfg, spec.env, PolicyConfig(context="none", head_hidden=(8,)), 3, 8, specialist=True)
    many = vmap_trainer(one)
    keys = jax.random.split(jax.random.PRNGKey(3), 3)
    fam = spec.train
    state = many.init(keys, fam.singletons())
    for _ in range(3):
        state, _ = jax.jit(many.update)(state, fam.singletons())
    for i in range(3):
        solo = one.init(keys[i], fam.take(jnp.array([i])).replace(task_ids=jnp.zeros(1, jnp.int32)))
        for _ in range(3):
            solo, _ = jax.jit(one.update)(solo, fam.take(jnp.array([i])).replace(task_ids=jnp.zeros(1, jnp.int32)))
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a[i], b, atol=2e-5), state.params, solo.params)


def test_ppo_takes_an_optimizer_and_its_default_update_has_no_cond():
    """`make_ppo(optimizer=...)` swaps the transformation: optax.apply_if_finite over the same
    clip + Adam gives the default's update (to float32 rounding), but its lowered update holds
    a conditional (`stablehlo.case`, in every minibatch step), which the default
    (`skip_nonfinite`) leaves out of the PPO update on whole episodes. (With segments one
    conditional per update stays: the restart of ended lanes in `Collector.close`.)"""
    spec = scalar_linear(n_tasks=3, horizon=5)
    cfg = PPOConfig(updates=3, epochs=2, minibatches=2, lr_schedule="constant")
    pol = PolicyConfig(context="descriptor", head_hidden=(8,))
    inner = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.lr))
    ours = make_ppo(cfg, spec.env, pol, 3, 8)
    theirs = make_ppo(cfg, spec.env, pol, 3, 8, optimizer=optax.apply_if_finite(inner, cfg.max_consecutive_nonfinite))
    state = ours.init(jax.random.PRNGKey(0), spec.train)
    (a, ma), (b, mb) = jax.jit(ours.update)(state, spec.train), jax.jit(theirs.update)(state, spec.train)
    jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-7), (a, ma), (b, mb))
    conditionals = lambda t: jax.jit(t.update).lower(state, spec.train).as_text().count("stablehlo.case")
    assert conditionals(theirs) > 0 and conditionals(ours) == 0


class _CountingEnv:
    """An env that counts how often its `step` is traced (the rollout's physics calls)."""

    def __init__(self, env):
        self._env, self.traced_steps = env, 0

    def __getattr__(self, name):
        return getattr(self._env, name)

    def step(self, *args):
        self.traced_steps += 1
        return self._env.step(*args)


@pytest.mark.parametrize("unroll_length", [0, 3])
def test_ppo_population_steps_both_populations_in_one_env_call(unroll_length):
    """The generalist's and the specialists' lanes are played in one rollout, one env.step per
    time step for both (`population.collect_together`), and their minibatch steps run in one loop
    (`population.learn_together`); the result is the two separate updates': the generalist
    bitwise, the vmapped specialists to float32 reassociation (~1e-7 relative measured: XLA
    batches their policy and env arithmetic differently). With segments of episodes, over an
    episode's two segments and the next one's first (restart included), each population's
    restart behind its own `cond`."""
    spec = scalar_linear(n_tasks=3, horizon=6)
    env = _CountingEnv(spec.env)
    cfg = PPOConfig(updates=3, epochs=2, minibatches=2, unroll_length=unroll_length)
    pol = PolicyConfig(context="descriptor", head_hidden=(8,))
    gen, one = make_ppo(cfg, env, pol, 3, 12), make_ppo(cfg, env, pol, 3, 4, specialist=True)
    together, apart = make_population(gen, one), make_population(gen._replace(parts=None), one)
    fam = spec.train
    state = together.init(jax.random.PRNGKey(0), fam)
    # At XLA's default LLVM level, not the suite's -O0 (conftest): bitwise is a claim about the
    # programs users run; at -O0 the two programs round the generalist differently (4 ulps measured).
    run_together = jax.jit(together.update).lower(state, fam).compile(compiler_options=DEFAULT_CODEGEN)
    assert env.traced_steps == 1  # one scan body, one env.step for both populations
    run_apart = jax.jit(apart.update).lower(state, fam).compile(compiler_options=DEFAULT_CODEGEN)
    assert env.traced_steps == 3
    a = b = state
    for _ in range(1 if unroll_length == 0 else 3):
        (a, ma), (b, mb) = run_together(a, fam), run_apart(b, fam)
        jax.tree.map(np.testing.assert_array_equal, (a.generalist, ma["generalist"]), (b.generalist, mb["generalist"]))
        jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-7),
                     (a.specialists, ma["specialists"]), (b.specialists, mb["specialists"]))
    epoch_loops = lambda t: sum(e.primitive.name == "scan" and e.params["length"] == cfg.epochs
                                for e in jax.make_jaxpr(t.update)(state, fam).jaxpr.eqns)
    assert (epoch_loops(together), epoch_loops(apart)) == (1, 2)  # (the horizon is 6, no other loop of 2)
    # Segments: each population's restart of its ended episodes behind its own cond; the
    # specialists' is not vmapped into a select, which would reset their lanes every update.
    conds = sum(e.primitive.name == "cond" for e in jax.make_jaxpr(together.update)(state, fam).jaxpr.eqns)
    assert conds == (0 if unroll_length == 0 else 2)
    # Specialists with other loop lengths still share the rollout, and learn in their own loop.
    other = make_ppo(dataclasses.replace(cfg, minibatches=4), env, pol, 3, 4, specialist=True)
    assert epoch_loops(make_population(gen, other)) == 2


def _subjaxprs(eqn):
    for v in eqn.params.values():
        for x in (v if isinstance(v, (tuple, list)) else (v,)):
            if hasattr(x, "eqns"):
                yield x
            elif hasattr(x, "jaxpr") and hasattr(x.jaxpr, "eqns"):
                yield x.jaxpr


def _count(jaxpr, names=("dot_general",)) -> int:
    """Equations of the primitives `names` (default: matrix products) in `jaxpr`, nested jaxprs included."""
    return sum((e.primitive.name in names) + sum(_count(s, names) for s in _subjaxprs(e)) for e in jaxpr.eqns)


def _count_in_loop(fn, args, length: int, names=("dot_general",)) -> int:
    """`_count` in the body of `fn`'s (first) scan of length `length`."""
    def find(jaxpr):
        for eqn in jaxpr.eqns:
            if eqn.primitive.name == "scan" and eqn.params["length"] == length:
                return eqn.params["jaxpr"].jaxpr
            for sub in _subjaxprs(eqn):
                if (found := find(sub)) is not None:
                    return found

    return _count(find(jax.make_jaxpr(fn)(*args).jaxpr), names)


class _WideStateEnv:
    """An env whose state carries `extra` more leaves beside its own, as an MJX state carries
    its many fields."""

    def __init__(self, env, extra: int):
        self._env, self.extra = env, extra

    def __getattr__(self, name):
        return getattr(self._env, name)

    def reset(self, key, task):
        return self._env.reset(key, task), tuple(jnp.zeros(()) for _ in range(self.extra))

    def step(self, key, task, state, action):
        inner, reward, done = self._env.step(key, task, state[0], action)
        return (inner, tuple(x + 1.0 for x in state[1])), reward, done

    def observe(self, task, state):
        return self._env.observe(task, state[0])


def test_ppo_population_rollout_keeps_all_lanes_env_states_one_batch():
    """`collect_together` carries the env states of both populations' lanes as one batch
    through its loop: the loop's concatenations and slices do not grow with the state's leaves
    (split per population at each step, every leaf was a concatenation and two slices per step,
    each a kernel of its own on a GPU)."""
    spec = scalar_linear(n_tasks=3, horizon=8)
    cfg = PPOConfig(updates=3, epochs=2, minibatches=2, unroll_length=4)
    pol = PolicyConfig(context="descriptor", head_hidden=(8,))
    counts = []
    for extra in (0, 5):
        env = _WideStateEnv(spec.env, extra)
        pop = make_population(make_ppo(cfg, env, pol, 3, 12), make_ppo(cfg, env, pol, 3, 4, specialist=True))
        state = pop.init(jax.random.PRNGKey(0), spec.train)
        counts.append(_count_in_loop(pop.update, (state, spec.train), cfg.unroll_length, ("concatenate", "slice")))
    assert counts[0] == counts[1]


@pytest.mark.parametrize("unroll_length", [0, 3])
def test_ppo_rollout_evaluates_the_critic_once_after_its_steps(unroll_length):
    """A separate critic is evaluated on all the rollout's observations after its last step
    (`Collector.values`), not at each step: the values are the critic's of each step's
    observation at that step's episode time, in return units (the value statistics of one
    update, so not the identity), and the rollout's loop holds the actor's and the env's matrix
    products only."""
    from gensp_jax.train.ppo import Collector

    spec = scalar_linear(n_tasks=3, horizon=6)
    cfg = PPOConfig(unroll_length=unroll_length)
    trainer = make_ppo(cfg, spec.env, PolicyConfig(context="descriptor", head_hidden=(8,)), 3, 12)
    fam = spec.train
    state, _ = jax.jit(trainer.update)(trainer.init(jax.random.PRNGKey(0), fam), fam)
    assert float(jnp.abs(state.aux.value.mean).max()) > 1e-3  # the denormalization is not the identity
    collector: Collector = trainer.parts.collector
    args = (state.params, state.aux, fam, jax.random.PRNGKey(1), state.rollout)
    rollout = jax.jit(collector.collect)(*args)
    T, L = rollout.traj.reward.shape
    tid, desc = fam.task_ids[rollout.tasks], fam.descriptor[rollout.tasks]
    times = jnp.broadcast_to(rollout.times.reshape(T, -1), (T, L))
    for t in range(T):
        _, v = collector.apply(state.params, rollout.traj.obs[t], tid, desc, times[t])
        np.testing.assert_allclose(rollout.traj.value[t], collector.value(state.aux, v, rollout.tasks),
                                   rtol=1e-6, atol=1e-6)  # float32 rounding of products of other batch shapes
    # The loop's matrix products: the actor's, and the env's (the joints' matrix dynamics).
    env, keys = spec.env, jax.random.split(jax.random.PRNGKey(2), L)
    lane = jax.tree.map(lambda p: jnp.asarray(p)[rollout.tasks], fam.params)
    env_state = jax.vmap(env.reset)(keys, lane)
    step = lambda k, s, u: jax.vmap(env.step)(k, lane, s, u)
    env_dots = (_count(jax.make_jaxpr(step)(keys, env_state, rollout.traj.action[0]).jaxpr)
                + _count(jax.make_jaxpr(jax.vmap(env.observe))(lane, env_state).jaxpr))
    actor_dots = _count(jax.make_jaxpr(lambda p, o: collector.apply(p, o, tid, desc, value=False)[0])(
        state.params, rollout.traj.obs[0]).jaxpr)
    assert actor_dots > 0 and _count_in_loop(collector.collect, args, T) == actor_dots + env_dots


def test_ppo_segments_carry_episodes_and_bootstrap_from_the_critic():
    """`unroll_length` 2 of a horizon of 6: each update plays the next 2 steps of the lanes'
    episodes. A segment starts where the last one stopped, its GAE bootstraps from the critic's
    value of that state (the next segment's first value, same params), the third segment ends
    the episode (terminal, nothing bootstrapped) and restarts it, and the reported return is the
    whole episode's discounted return (NaN before)."""
    spec = scalar_linear(n_tasks=3, horizon=6)
    env, fam = spec.env, spec.train
    cfg = PPOConfig(updates=3, epochs=1, minibatches=1, unroll_length=2)
    trainer = make_ppo(cfg, env, PolicyConfig(context="descriptor", head_hidden=(8,)), 3, 6)
    state = trainer.init(jax.random.PRNGKey(0), fam)
    collect = jax.jit(trainer.parts.collector.collect)
    rolls, carry = [], state.rollout
    assert np.all(np.asarray(carry.t) == 0) and carry.states[0].shape[0] == 6
    for key in jax.random.split(jax.random.PRNGKey(1), 4):
        rolls.append(collect(state.params, state.aux, fam, key, carry))
        carry = rolls[-1].carry
    lane = jax.tree.map(lambda p: p[rolls[0].tasks], fam.params)
    for first, then in zip(rolls[:2], rolls[1:3]):
        np.testing.assert_array_equal(then.traj.raw_obs[0], jax.vmap(env.observe)(lane, first.carry.states[0]))
        np.testing.assert_allclose(first.last_value, then.traj.value[0], rtol=1e-6)
        assert not np.any(np.asarray(first.traj.done[-1]))
    assert [np.unique(r.carry.t).tolist() for r in rolls] == [[2], [4], [0], [2]]
    assert [np.unique(r.carry.episodes).tolist() for r in rolls] == [[0], [0], [1], [1]]
    np.testing.assert_allclose(rolls[1].times, np.broadcast_to([[2 / 6], [3 / 6]], (2, 6)))
    np.testing.assert_allclose(rolls[3].times, np.broadcast_to([[0.0], [1 / 6]], (2, 6)))
    end = rolls[2]
    assert np.all(np.asarray(end.traj.done[-1])) and np.all(np.asarray(end.last_value) == 0.0)
    rewards = np.concatenate([np.asarray(r.traj.reward) for r in rolls[:3]])           # [6, L]
    discounted = (env.discount ** np.arange(6))[:, None] * rewards
    assert np.all(np.isnan(np.asarray(rolls[0].returns)))                             # none finished yet
    np.testing.assert_allclose(rolls[1].carry.ret, discounted[:4].sum(0), rtol=1e-5)  # so far
    np.testing.assert_allclose(end.returns, discounted.sum(0), rtol=1e-5)              # the episode's
    np.testing.assert_allclose(rolls[3].returns, end.returns)                          # until the next ends


class _FallingEnv:
    """The scalar joint, except that tasks with a > 1 terminate at their third step (the state
    counts steps): episodes that end before the horizon."""

    def __init__(self, env):
        self._env = env

    def __getattr__(self, name):
        return getattr(self._env, name)

    def reset(self, key, task):
        return self._env.reset(key, task), jnp.zeros((), jnp.int32)

    def step(self, key, task, state, action):
        x, k = state
        x, reward, done = self._env.step(key, task, x, action)
        return (x, k + 1), reward, done | ((k + 1 >= 3) & (task.A[0, 0] > 1.0))

    def observe(self, task, state):
        return self._env.observe(task, state[0])


def test_ppo_segments_restart_terminated_lanes_at_the_next_segment():
    """A lane whose episode terminated restarts at the end of that segment, not at the horizon:
    its step count restarts at 0 while the other lanes go on, and its return is the terminated
    episode's."""
    spec = scalar_linear(n_tasks=3, horizon=6)   # a = 0.8, 0.95, 1.1: task 2 falls at step 3
    env, fam = _FallingEnv(spec.env), spec.train
    cfg = PPOConfig(updates=3, epochs=1, minibatches=1, unroll_length=2)
    trainer = make_ppo(cfg, env, PolicyConfig(context="descriptor", head_hidden=(8,)), 3, 6)
    state = trainer.init(jax.random.PRNGKey(0), fam)
    collect = jax.jit(trainer.parts.collector.collect)
    rolls, carry = [], state.rollout
    for key in jax.random.split(jax.random.PRNGKey(1), 3):
        rolls.append(collect(state.params, state.aux, fam, key, carry))
        carry = rolls[-1].carry
    falls = np.asarray(rolls[0].tasks) == 2
    assert falls.sum() == 2 and np.all(np.asarray(rolls[1].traj.valid)[1, falls] == 0)  # fell at step 2
    after = rolls[1].carry
    np.testing.assert_array_equal(after.t, np.where(falls, 0, 4))
    np.testing.assert_array_equal(after.episodes, falls.astype(int))
    np.testing.assert_array_equal(after.alive, np.ones(6))
    assert np.all(np.asarray(rolls[1].last_value)[falls] == 0.0)
    rewards = np.concatenate([np.asarray(r.traj.reward) for r in rolls[:2]])           # [4, L]
    discounted = ((env.discount ** np.arange(4))[:, None] * rewards)[:, falls].sum(0)
    np.testing.assert_allclose(np.asarray(after.last_return)[falls], discounted, rtol=1e-5)
    assert np.all(np.isnan(np.asarray(after.last_return)[~falls]))
    np.testing.assert_allclose(rolls[2].times[:, falls], [[0.0, 0.0], [1 / 6, 1 / 6]])
    np.testing.assert_allclose(rolls[2].times[:, ~falls], np.broadcast_to([[4 / 6], [5 / 6]], (2, 4)))


def test_bc_recovers_linear_expert_from_noiseless_data():
    """A stationary LQR expert u = -K x, recorded without process noise, is recovered exactly by
    a linear Gaussian policy (no hidden layer): the NLL's mean term is least squares."""
    spec = scalar_linear(n_tasks=2, horizon=10, noise_std=0.0)
    fam = spec.train
    K = jax.vmap(lambda t: lqr.stationary_gain(t, spec.env.discount))(fam.params)  # [2, 1, 1]
    expert = lambda k, obs, tid, desc, t: -k @ obs
    obs, actions = bc.record_expert(spec.env, expert, K, fam, 4, jax.random.PRNGKey(0))
    demos = bc.demos_from_episodes(obs, actions, [4, 4])
    cfg = bc.BCConfig(updates=600, lr=3e-2, lr_schedule="cosine", lr_final_fraction=1e-3, init_log_std=0.0)
    trainer = bc.make_bc(cfg, spec.env, PolicyConfig(context="none", head_hidden=()), 2, specialist=True)
    one = fam.take(jnp.array([1])).replace(data=jax.tree.map(lambda d: d[1:2], demos),
                                           task_ids=jnp.zeros(1, jnp.int32))
    state = trainer.init(jax.random.PRNGKey(1), one)
    step = jax.jit(trainer.update)
    for _ in range(600):
        state, m = step(state, one)
    w = state.params["actor"]["params"]["head"]["Dense_0"]
    assert float(w["kernel"][0, 0]) == pytest.approx(-float(K[1, 0, 0]), abs=1e-3)
    assert abs(float(w["bias"][0])) < 1e-3


def test_demos_round_trip(tmp_path):
    spec = scalar_linear(n_tasks=3, horizon=4)
    policy_fn, params, name = ev.oracle_expert(spec, spec.train)
    obs, actions = bc.record_expert(spec.env, policy_fn, params, spec.train, 3, jax.random.PRNGKey(0))
    demos = bc.demos_from_episodes(obs, actions, [1, 3, 2])
    path = str(tmp_path / "demos.npz")
    bc.save_demos(path, demos, {"family": "scalar_linear", "n_tasks": 3, "expert": name})
    loaded, meta = bc.load_demos(path, n_tasks=3)
    assert meta["format"] == bc.DEMOS_FORMAT and meta["version"] == bc.DEMOS_VERSION
    assert np.asarray(loaded.mask).sum(1).tolist() == [4, 12, 8]  # n_i episodes x horizon 4
    m = np.asarray(demos.mask) > 0
    np.testing.assert_array_equal(np.asarray(loaded.obs)[m], np.asarray(demos.obs)[m])
    np.testing.assert_array_equal(np.asarray(loaded.action)[m], np.asarray(demos.action)[m])
    with pytest.raises(ValueError, match="trainer.dataset"):
        bc.load_demos(path, n_tasks=4)


def test_bc_rl_alpha_schedule():
    term = bc.BCTerm(bc.BCRLConfig(updates=10, alpha_start=0.0, alpha_end=1.0, bc_pretrain_updates=2), None, None)
    assert [float(term.alpha(s)) for s in (0, 1, 2, 6, 10)] == pytest.approx([0, 0, 0, 0.5, 1.0])


def test_categorical_mode_and_entropy():
    d = Categorical(3)
    logits = jnp.log(jnp.array([0.2, 0.5, 0.3]))
    assert int(d.mode(logits)) == 1
    assert float(d.entropy(logits)) == pytest.approx(-(0.2 * np.log(0.2) + 0.5 * np.log(0.5) + 0.3 * np.log(0.3)), rel=1e-5)
    assert float(d.log_prob(logits, jnp.array(2))) == pytest.approx(np.log(0.3), rel=1e-5)
