"""The hybrid population (`populations.hybrid`): the trained generalist's shared encoder frozen,
per-task heads trained on its features after the first phase, in the same program."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gensp_jax import api
from gensp_jax.errors import ConfigError
from gensp_jax.experiment.build import build, build_trainers
from gensp_jax.experiment.config import validate
from gensp_jax.policies.networks import MLP
from gensp_jax.population import HYBRID_KEY, make_chunk, member_finite, vmap_trainer
from gensp_jax.tasks.base import Env

SMALL = ["experiment=seed_lab", "family.n_tasks=3", "policy.encoder=[8]", "policy.linear_skip=false",
         "trainer.updates=6", "run.chunk_updates=6", "budget.episodes_per_task=8", "eval.episodes=64"]
HYBRID = ["populations.hybrid=true", "populations.hybrid_updates=6"]


def config(overrides, tmp_path):
    return validate(api.compose(overrides + [f"run_dir={tmp_path / 'run'}"]))


@dataclasses.dataclass(frozen=True, eq=False)
class FeatureEnv(Env):
    """`inner` observed through a fixed feature map: `observe = encode(inner.observe)`."""

    inner: object
    encode: object
    obs_dim: int
    act_dim: int
    horizon: int
    discount: float

    def reset(self, key, task):
        return self.inner.reset(key, task)

    def step(self, key, task, state, action):
        return self.inner.step(key, task, state, action)

    def observe(self, task, state):
        return self.encode(self.inner.observe(task, state))


def run_chunks(exp, n_chunks):
    chunk = jax.jit(make_chunk(exp.trainer, exp.cfg.run.chunk_updates, finite=member_finite))
    state = exp.trainer.init(jax.random.PRNGKey(exp.cfg.seed), exp.train_family)
    states = [state]
    for _ in range(n_chunks):
        state, metrics = chunk(state, exp.train_family)
        states.append(state)
    return states, metrics


def equal(a, b):
    return all(jax.tree.leaves(jax.tree.map(lambda x, y: bool(np.array_equal(x, y)), a, b)))


@pytest.fixture(scope="module")
def phases(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("hybrid")
    exp = build(config(SMALL + HYBRID, tmp))
    states, _ = run_chunks(exp, 2)
    plain_states, _ = run_chunks(build(config(SMALL, tmp)), 1)
    return exp, states, plain_states


def test_first_phase_is_the_run_without_a_hybrid_and_the_heads_wait(phases):
    exp, (init, first, second), (_, plain) = phases
    assert int(first.generalist.step) == 6 and int(first.hybrid.step[0]) == 0
    assert equal(first.generalist.params, plain.generalist.params)
    assert equal(first.specialists.params, plain.specialists.params)
    assert equal(first.hybrid.params, init.hybrid.params)


def test_an_untrained_hybrid_is_no_population(phases, tmp_path):
    from gensp_jax.experiment.evaluation import population_returns

    exp, (init, first, second), _ = phases
    assert population_returns(exp, first, episodes=8)["hybrid"] is None  # the first phase's checkpoint
    assert population_returns(exp, second, episodes=8)["hybrid"].shape == (3, 8)


def test_an_untrained_hybrid_is_refused_for_deployment_and_videos(phases):
    from gensp_jax.deploy.task_policy import TaskPolicy
    from gensp_jax.experiment.render import check_trained

    exp, (init, first, second), _ = phases
    with pytest.raises(ConfigError, match="has not trained yet") as e:
        TaskPolicy.from_experiment(exp, first, "hybrid")
    assert e.value.field == "kind"
    with pytest.raises(ConfigError, match="before its hybrid's heads trained") as e:
        check_trained(exp, first, ("generalist", "hybrid"))
    assert e.value.field == "--population"
    check_trained(exp, first, ("generalist", "specialists"))
    check_trained(exp, second, ("hybrid",))
    assert TaskPolicy.from_experiment(exp, second, "hybrid").kind == "hybrid_heads"


def test_second_phase_trains_only_the_heads_on_the_frozen_generalist_encoder(phases):
    exp, (init, first, second), _ = phases
    assert equal(second.generalist, first.generalist) and equal(second.specialists, first.specialists)
    assert np.all(np.asarray(second.hybrid.step) == 6)
    enc = second.generalist.params["params"]["encoder"]
    for i in range(3):
        assert equal(jax.tree.map(lambda x: x[i], second.hybrid.params["params"]["encoder"]), enc)
    assert not equal(second.hybrid.params["params"]["head"], first.hybrid.params["params"]["head"])


def test_hybrid_heads_equal_specialists_trained_on_frozen_features_alone(phases):
    exp, (_, first, second), _ = phases
    cfg, spec = exp.cfg, exp.spec
    widths = tuple(cfg.policy.encoder)
    enc_params = {"params": first.generalist.params["params"]["encoder"]}
    encode = lambda obs: MLP(widths, cfg.policy.activation).apply(enc_params, obs)
    env = spec.env
    features = FeatureEnv(env, encode, widths[-1], env.act_dim, env.horizon, env.discount)
    alone_cfg = dataclasses.replace(cfg, trainer=dataclasses.replace(cfg.trainer, updates=6),
                                    policy=dataclasses.replace(cfg.policy, encoder=()),
                                    populations=dataclasses.replace(cfg.populations, hybrid=False))
    _, (alone,) = build_trainers(alone_cfg, dataclasses.replace(spec, env=features))
    alone = vmap_trainer(alone)
    keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(cfg.seed), HYBRID_KEY), 3)
    singles = exp.train_family.singletons()
    state = alone.init(keys, singles)
    update = jax.jit(alone.update)
    for _ in range(6):
        state, _ = update(state, singles)
    ours, theirs = second.hybrid.params["params"]["head"], state.params["params"]["head"]
    for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(theirs)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-5, atol=1e-6)
    assert not equal(first.hybrid.params["params"]["head"], second.hybrid.params["params"]["head"])


def test_a_hybrid_run_reports_a_third_population_its_data_and_phase_rows(tmp_path):
    overrides = SMALL + HYBRID + ["run.progress=false", "run.plots=false"]
    result = api.train(overrides, run_dir=str(tmp_path / "run"), log=lambda *a: None)
    report = result.report
    hyb = report["populations"]["hybrid"]
    assert len(hyb["per_task"]) == 3 and np.isfinite(hyb["mean"])
    b = report["budget"]
    assert b["updates_hybrid"] == 6
    assert b["env_steps_hybrid"] == b["env_steps_specialists"]  # the specialists' budget, per update and in all
    assert b["env_steps_total"] == b["env_steps_generalist"] + b["env_steps_specialists"] + b["env_steps_hybrid"]
    rows = [json.loads(line) for line in open(tmp_path / "run" / "metrics.jsonl")]
    assert [r["step"] for r in rows] == [6, 12]
    assert "generalist/mean_return" in rows[0] and "hybrid/mean_return" not in rows[0]
    assert "hybrid/mean_return" in rows[1] and "generalist/mean_return" not in rows[1]
    assert rows[1]["env_steps"] == b["env_steps_total"]
    assert report["timing"]["n_train_compiles"] == 1
    assert result.hybrid is not None and result.hybrid.kind == "hybrid_heads"
    assert "kind='hybrid_heads'" in repr(result.hybrid) and len(repr(result.hybrid)) < 300  # facts, no arrays
    obs = jnp.full((result.experiment.spec.env.obs_dim,), 0.3)
    assert result.hybrid.act(obs, 1).shape == (result.experiment.spec.env.act_dim,)
    # A deployment plan that gives tasks 1 and 2 their hybrid heads loads as that routing.
    from gensp_jax.deploy.task_policy import TaskPolicy

    run_dir = tmp_path / "run"
    plan = {"step": result.step, "use_specialist": [False] * 3, "policy_per_task": ["generalist", "hybrid", "hybrid"]}
    (run_dir / "deployment.json").write_text(json.dumps(plan))
    routed = TaskPolicy.load(str(run_dir))
    assert routed.kind == "hybrid" and routed.layout.per_task == "hybrid"
    np.testing.assert_array_equal(routed.act(obs, 1), result.hybrid.act(obs, 1))
    np.testing.assert_array_equal(routed.act(obs, 0), result.generalist.act(obs, 0))
    (run_dir / "deployment.json").write_text(json.dumps({**plan, "use_specialist": [False, True, False],
                                                         "policy_per_task": ["generalist", "specialist", "hybrid"]}))
    with pytest.raises(ConfigError, match="specialists and to hybrid heads"):
        TaskPolicy.load(str(run_dir))


@pytest.mark.parametrize("extra, field", [
    (["populations.hybrid=true", "populations.hybrid_updates=0"], "populations.hybrid_updates"),
    (["populations.hybrid=true", "populations.hybrid_updates=4"], "run.chunk_updates"),
    (["populations.hybrid=true", "policy.encoder=[]"], "populations.hybrid"),
])
def test_bad_hybrid_settings_are_one_line_errors(tmp_path, extra, field):
    with pytest.raises(ConfigError) as e:
        build(config(SMALL + extra, tmp_path))
    assert e.value.field == field


def test_the_router_gives_a_task_its_hybrid_head_where_the_head_serves_as_well_as_the_specialist():
    from gensp_jax.deploy import router
    from gensp_jax.deploy.router import Estimate, TaskSet

    n, b = 3, 50
    rng = np.random.default_rng(0)
    est = lambda J: Estimate(J=np.asarray(J, float), replicates=np.asarray(J, float) + 1e-3 * rng.standard_normal((b, n)))
    ts = TaskSet(family="f", split="train", weights=np.full(n, 1 / n), tasks=[{"task": i} for i in range(n)],
                 episodes=10, eval_seed=0, oracle="best_specialist")
    gen, spec = est([-1.0, -2.0, -2.0]), est([-1.0, -1.0, -1.0])   # the generalist fails tasks 1 and 2
    cfg = router.validate_router_config({"max_regret_rel": 0.05})
    facts = router.task_facts(cfg, n, [1000] * n)
    route = lambda hyb: router.route(gen, spec, ts, np.zeros((n, 1)), facts, cfg, hybrid=hyb)
    both = route(est([-1.5, -1.02, -1.03]))  # its heads serve tasks 1 and 2 as well (2%, 3% < 5%)
    assert both["policy_per_task"] == ["generalist", "hybrid", "hybrid"] and both["plan"] == "hybrid"
    assert both["use_specialist"] == [False, False, False]
    assert both["expected"]["plan"]["mean"]["J"] == pytest.approx(np.mean([-1.0, -1.02, -1.03]))
    one = route(est([-1.5, -1.02, -1.6]))    # task 2's head does not: one kind of per-task policy, the specialists
    assert one["policy_per_task"] == ["generalist", "specialist", "specialist"]
    assert one["use_specialist"] == [False, True, True]
    assert route(None)["policy_per_task"] == ["generalist", "specialist", "specialist"]
    every = router.route(est([-2.0] * 3), spec, ts, np.zeros((n, 1)), facts, cfg, hybrid=est([-1.01] * 3))
    assert every["plan"] == "hybrid_heads" and every["policy_per_task"] == ["hybrid"] * 3
