"""Exported policies (ONNX through onnxruntime, StableHLO through jax.export) agree with the JAX
policy on random inputs, for every policy architecture.

Architectures: the 4 contexts x 3 heads of `policies/networks.py`, each exported as a routed
hybrid (the generalist with that context and head, and its specialists: the same head with
context none), with the three action layers: deterministic (differentiable rollouts), Gaussian
mean (PPO) without and with PPO's observation normalizer. The default suite covers every
context x head once and every action layer with every context and every head (a Latin square:
layer = (context + head) mod 3), plus tanh-squashed state-dependent Gaussians, a shared critic
encoder and a categorical policy; `-m slow` runs the full product, and BC.

Parameters and normalizer statistics are random (not the initialization, whose zero FiLM
kernels and 0.01-scaled heads would hide wiring errors): every floating leaf of the state is
drawn N(0, 0.5^2); standard deviations are drawn positive.

Tolerance: 1e-5 on max|exported - jax| / max(1, |jax|) (the issue's float32 requirement);
float32 round-off of these small nets is ~1e-7. Discrete actions must match exactly.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from omegaconf import OmegaConf

from gensp_jax.deploy import export as ex
from gensp_jax.deploy.task_policy import Context, TaskPolicy
from gensp_jax.experiment import cli
from gensp_jax.experiment.config import validate
from gensp_jax.experiment.run import build
from gensp_jax.policies.networks import CONTEXTS, HEADS

LAYERS = {
    "deterministic": ["trainer=diffrollout"],
    "gaussian": ["trainer=ppo", "trainer.normalize_obs=false"],
    "gaussian_obs_norm": ["trainer=ppo", "trainer.normalize_obs=true"],
}
SMALL = ["policy.encoder=[8]", "policy.head_hidden=[8]", "policy.context_hidden=[4]"]
EXTRAS = {
    "tanh_state_dependent_shared": ["policy.context=descriptor", "policy.head=concat", "trainer=ppo",
                                    "trainer.tanh=true", "trainer.action_scale=2.0",
                                    "trainer.log_std=state_dependent", "trainer.share_encoder=true",
                                    "trainer.normalize_obs=true"],
    "categorical": ["experiment=bandit", "policy.context=one_hot", "policy.head=multihead"],
    "linear_skip_state_dependent": ["policy.context=descriptor", "policy.head=film", "policy.linear_skip=true",
                                    "trainer=ppo", "trainer.log_std=state_dependent"],
}


def latin_square():
    return [(c, h, list(LAYERS)[(i + j) % 3]) for i, c in enumerate(CONTEXTS) for j, h in enumerate(HEADS)]


def architecture_overrides(context, head, layer):
    return LAYERS[layer] + [f"policy.context={context}", f"policy.head={head}"]


def experiment(overrides, tmp="/tmp/unused_run_dir"):
    cfg = OmegaConf.to_container(cli.compose(list(overrides) + [f"run_dir={tmp}"]), resolve=True)
    return build(validate(cfg))


def random_state(exp, seed: int):
    """A population state of the experiment's shapes with random floating leaves (std leaves
    positive); integer leaves (counters) zero. Host RNG: a trace, no compile."""
    rng = np.random.default_rng(seed)
    leaves, treedef = jax.tree_util.tree_flatten_with_path(exp.abstract_state())
    out = []
    for path, leaf in leaves:
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            x = 0.5 * rng.standard_normal(leaf.shape)
            name = jax.tree_util.keystr(path).lower()
            if "std" in name and "log" not in name:
                x = np.abs(x) + 0.5
            out.append(jnp.asarray(x, leaf.dtype))
        else:
            out.append(jnp.zeros(leaf.shape, leaf.dtype))
    return jax.tree_util.tree_unflatten(treedef, out)


def hybrid_policy(overrides, seed=0):
    exp = experiment(SMALL + list(overrides))
    state = random_state(exp, seed)
    n = exp.spec.train.n_tasks
    return TaskPolicy.from_experiment(exp, state, use_specialist=np.arange(n) % 2 == 1)


def check_exports(policy, tmp_path):
    # Lowered for this machine's platform only (cpu here, cuda on a GPU): half the lowering work.
    meta = ex.export_policy(policy, str(tmp_path), batch=64, platforms=(jax.export.default_export_platform(),))
    for fmt in ex.FORMATS:
        p = meta["artifacts"][fmt]["parity"]
        assert p["ok"], (fmt, p)
        if "max_scaled_error" in p:
            assert p["max_scaled_error"] <= 1e-5, (fmt, p)
        else:
            assert p["mismatches"] == 0, (fmt, p)
    return meta


@pytest.mark.parametrize("context,head,layer", latin_square(), ids=lambda x: str(x))
def test_exports_agree_with_jax_latin_square(context, head, layer, tmp_path):
    policy = hybrid_policy(architecture_overrides(context, head, layer))
    meta = check_exports(policy, tmp_path)
    if layer == "gaussian_obs_norm":  # the normalizer's constants are in the graph and the metadata
        assert meta["normalization"]["obs"]["generalist"]["std"]


@pytest.mark.parametrize("name", sorted(EXTRAS))
def test_exports_agree_with_jax_extra_layers(name, tmp_path):
    policy = hybrid_policy(EXTRAS[name])
    meta = check_exports(policy, tmp_path)
    if name == "categorical":
        assert meta["outputs"][0]["dtype"] == "int32" and policy.layout.n_actions


@pytest.mark.slow
@pytest.mark.parametrize("context,head,layer", list(itertools.product(CONTEXTS, HEADS, LAYERS)),
                         ids=lambda x: str(x))
def test_exports_agree_with_jax_full_product(context, head, layer, tmp_path):
    check_exports(hybrid_policy(architecture_overrides(context, head, layer)), tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["generalist", "specialists"])
def test_exports_agree_with_jax_bc_and_pure_kinds(kind, tmp_path):
    exp = experiment(SMALL + ["trainer=bc", "trainer.demos_per_task=2", "policy.head=multihead"])
    policy = TaskPolicy.from_experiment(exp, random_state(exp, 3), kind)
    check_exports(policy, tmp_path)


def test_task_policy_batched_unbatched_and_per_sample_act():
    """TaskPolicy equals the trainers' one-sample `act` applied per sample with the family's own
    normalized descriptor (so batching, routing and descriptor standardization are right),
    batched or not; the gathered and the select-all specialist paths agree."""
    exp = experiment(SMALL + architecture_overrides("descriptor", "multihead", "gaussian_obs_norm"))
    state = random_state(exp, 1)
    fam = exp.spec.train
    route = np.arange(fam.n_tasks) % 2 == 0
    policy = TaskPolicy.from_experiment(exp, state, use_specialist=route)
    obs = 2.0 * jax.random.normal(jax.random.PRNGKey(2), (fam.n_tasks, exp.spec.env.obs_dim))
    from gensp_jax.train.base import policy_state

    gen_act, spec_act = jax.jit(exp.generalist.act), jax.jit(exp.specialist.act)
    expected = []
    for i in range(fam.n_tasks):
        if route[i]:
            s = jax.tree.map(lambda p: p[i], policy_state(state.specialists))
            expected.append(spec_act(s, obs[i], jnp.int32(0), fam.descriptor[i]))
        else:
            expected.append(gen_act(policy_state(state.generalist), obs[i], jnp.int32(i), fam.descriptor[i]))
    expected = np.stack(expected)
    batched = policy.act(obs, Context(task_id=jnp.arange(fam.n_tasks), descriptor=fam.raw_descriptor))
    one_by_one = np.stack([policy.act(obs[i], i) for i in range(fam.n_tasks)])
    select_all = jax.jit(lambda p, *x: p.apply(*x, gather=False))(
        policy, obs, jnp.arange(fam.n_tasks), jnp.asarray(fam.raw_descriptor))
    # float32: the descriptor is standardized in float32 here, in float64 by the family (~1e-7).
    np.testing.assert_allclose(batched, expected, atol=1e-5)
    np.testing.assert_allclose(one_by_one, expected, atol=1e-5)
    np.testing.assert_allclose(select_all, batched, atol=1e-6)
    near = policy.context_from_descriptor(fam.raw_descriptor + 1e-3)
    assert np.array_equal(np.asarray(near.task_id), np.arange(fam.n_tasks))
    with pytest.raises(ValueError, match="context.task_id"):
        policy.act(obs[0], Context(task_id=jnp.int32(fam.n_tasks), descriptor=fam.raw_descriptor[0]))
    with pytest.raises(ValueError, match="state: shape"):
        policy.act(np.zeros(exp.spec.env.obs_dim + 1), 0)
