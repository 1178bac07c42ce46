"""The cnn encoder (an image located in the observation by the family's `obs_layout`), the
instruction context encoder, and binding a policy config to its family (`PolicyConfig.bind`):
shapes, which inputs reach which path, PPO's critic time feature beside an image, and the
errors raised before anything compiles.

Nets are tiny (2-3 channels, 6x6 images) and every apply is jitted once per shape."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gensp_jax.errors import ConfigError
from gensp_jax.experiment.build import build_trainers
from gensp_jax.experiment.config import _policy, validate
from gensp_jax.policies.networks import CONTEXTS, ContextEncoder, PolicyConfig, PolicyNet, image_slot, split_image
from gensp_jax.tasks import scalar_linear
from gensp_jax.tasks.base import make_family
from gensp_jax.tasks.linear import FamilySpec, LinearGaussianEnv, LinearParams
from gensp_jax.train.ppo import PPOConfig, make_ppo
from gensp_jax.train.ppo.networks import make_networks

ACT, DESC = 2, 2
CNN = dict(encoder="cnn", cnn_channels=(2, 3), cnn_kernels=(3, 3), cnn_strides=(2, 1), cnn_dense=(8,))


def image_spec(k: int = 3, hwc=(6, 6, 1), n_tasks: int = 2, horizon: int = 4) -> FamilySpec:
    """A synthetic linear family whose observation is `[joints (k), image (H*W*C) row-major]`
    and says so in its `obs_layout` (the shape `reacher_depth` will have)."""
    d = k + int(np.prod(hwc))
    env = LinearGaussianEnv(obs_dim=d, act_dim=ACT, horizon=horizon, discount=0.9)
    a = np.linspace(0.8, 0.95, n_tasks)
    rng = np.random.default_rng(0)
    eye = np.eye(d, dtype=np.float32)
    params = LinearParams(A=a[:, None, None].astype(np.float32) * eye,
                          B=np.broadcast_to(0.3 * rng.standard_normal((d, ACT)), (n_tasks, d, ACT)).astype(np.float32),
                          Q=np.broadcast_to(0.01 * eye, (n_tasks, d, d)), R=np.broadcast_to(np.eye(ACT), (n_tasks, ACT, ACT)),
                          noise_chol=np.broadcast_to(0.01 * eye, (n_tasks, d, d)),
                          init_chol=np.broadcast_to(0.5 * eye, (n_tasks, d, d)))
    raw = np.stack([a, np.full(n_tasks, 0.3)], axis=1)
    family = make_family(jax.tree.map(np.asarray, params), raw, raw, np.arange(n_tasks), ("a", "b"))
    return FamilySpec("image_linear", env, family, family, obs_layout=(("joints", (k,)), ("depth", tuple(hwc))))


def cnn_net(image, context="descriptor", **kw):
    return PolicyNet(act_dim=ACT, n_tasks=2, context=context, context_dim=3, context_hidden=(4,), head_hidden=(5,),
                     image=image, **{**CNN, **kw})


@functools.lru_cache(maxsize=None)
def _jit(fn):
    return jax.jit(fn)


def jittered(params, seed=1, scale=0.3):
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda x: np.asarray(x) + scale * rng.standard_normal(x.shape).astype(np.float32), params)


def init(net, obs_dim, desc_dim=DESC, seed=0):
    return jittered(_jit(net.init)(jax.random.PRNGKey(seed), np.zeros(obs_dim, np.float32), np.zeros((), np.int32),
                                   np.zeros(desc_dim, np.float32)))


# ----------------------------------------------------------------------------- image layout


def test_image_slot_locates_the_one_image():
    assert image_slot(None) is None and image_slot((("obs", (5,)),)) is None
    assert image_slot((("joints", (3,)), ("depth", (16, 16, 1)))) == (3, 16, 16, 1)
    assert image_slot((("a", (2, 2)), ("rgb", (4, 5, 3)), ("b", (1,)))) == (4, 4, 5, 3)
    with pytest.raises(ValueError, match="2 images"):
        image_slot((("left", (4, 4, 1)), ("right", (4, 4, 1))))


def test_split_image_is_row_major_hwc_and_keeps_the_rest_in_order():
    offset, h, w, c = image = (2, 3, 4, 2)
    obs = np.arange(2 + h * w * c + 3, dtype=np.float32)
    pixels, state = split_image(jnp.asarray(obs), image)
    assert pixels.shape == (1, h, w, c)
    r, col, ch = 1, 2, 1
    assert float(pixels[0, r, col, ch]) == offset + (r * w + col) * c + ch
    np.testing.assert_array_equal(state, np.r_[obs[:2], obs[-3:]])


@pytest.mark.parametrize("hwc", [(6, 6, 1), (5, 7, 2)])
def test_cnn_output_shapes_for_any_leading_batch(hwc):
    k = 3
    image = (k, *hwc)
    d = k + int(np.prod(hwc))
    net = cnn_net(image)
    params = init(net, d)
    for batch in [(), (4,), (2, 3)]:
        obs, tid, desc = np.zeros(batch + (d,), np.float32), np.zeros(batch, np.int32), np.zeros(batch + (DESC,))
        assert jax.eval_shape(net.apply, params, obs, tid, desc).shape == batch + (ACT,)
    # numbers, not only shapes: [2, 3] leading dims == the same rows as one batch of 6
    rng = np.random.default_rng(3)
    obs, desc = rng.standard_normal((2, 3, d)).astype(np.float32), rng.standard_normal((2, 3, DESC)).astype(np.float32)
    tid = np.zeros((2, 3), np.int32)
    out = _jit(net.apply)(params, obs, tid, desc)
    flat = _jit(net.apply)(params, obs.reshape(6, d), tid.reshape(6), desc.reshape(6, DESC))
    np.testing.assert_allclose(np.asarray(out).reshape(6, ACT), flat, rtol=1e-5, atol=1e-6)


def test_pixels_reach_the_convs_and_the_rest_the_state_path():
    """The image between two state parts: with the conv kernels and biases zeroed no pixel
    changes the output while every state entry still does (they bypass the convs); with them
    every pixel region does."""
    layout = (("a", (2,)), ("img", (4, 4, 1)), ("b", (3,)))
    image = image_slot(layout)
    d = 2 + 16 + 3
    net = cnn_net(image, cnn_strides=(1, 1))
    params = init(net, d)
    apply = _jit(net.apply)
    rng = np.random.default_rng(4)
    obs = rng.standard_normal((1, d)).astype(np.float32)
    tid, desc = np.zeros(1, np.int32), np.zeros((1, DESC), np.float32)
    nudged = lambda j: obs + 0.5 * np.eye(d, dtype=np.float32)[j]
    pixel_slots, state_slots = range(2, 18), [0, 1, 18, 19, 20]

    def moves(p, j):
        return float(np.max(np.abs(apply(p, nudged(j), tid, desc) - apply(p, obs, tid, desc)))) > 1e-6

    assert all(moves(params, j) for j in [2, 9, 17]), "pixels must change the output"
    assert all(moves(params, j) for j in state_slots)
    enc = params["params"]["encoder"]
    blind = {"params": {**params["params"], "encoder": {
        **enc, **{name: jax.tree.map(np.zeros_like, enc[name]) for name in enc if name.startswith("conv_")}}}}
    assert not any(moves(blind, j) for j in pixel_slots)
    assert all(moves(blind, j) for j in state_slots)


def test_cnn_needs_its_image():
    net = PolicyNet(act_dim=ACT, **CNN)
    with pytest.raises(ConfigError, match="policy.encoder.*bind"):
        jax.eval_shape(net.init, jax.random.PRNGKey(0), jnp.zeros(8), jnp.zeros((), jnp.int32), jnp.zeros(2))


# ----------------------------------------------------------------------------- binding


def test_bind_holds_the_family_facts_and_builds_the_image_in():
    spec = image_spec()
    pol = PolicyConfig(context="descriptor", **CNN).bind(spec)
    assert pol.obs_layout == (("joints", (3,)), ("depth", (6, 6, 1))) and pol.vocab_size == 0
    assert pol.build(ACT, 2).image == (3, 6, 6, 1)
    assert PolicyConfig(encoder=(8,)).bind(spec).build(ACT, 2).image is None  # an MLP reads the flat vector
    assert hash(pol) is not None  # still a hashable config (sweep reports cache on it)


def _cfg(policy: dict, trainer="diffrollout"):
    return validate({"family": {"name": "scalar_linear", "n_tasks": 2}, "policy": policy,
                     "trainer": {"name": trainer, "updates": 2}, "run": {"chunk_updates": 1},
                     "budget": {"mode": "matched_per_task", "episodes_per_task": 2}, "run_dir": "/tmp/unused"})


def test_bind_errors_before_anything_is_built():
    spec = scalar_linear(n_tasks=2)
    with pytest.raises(ConfigError, match=r"^policy.encoder: cnn reads an image observation; family scalar_linear"):
        build_trainers(_cfg({"encoder": "cnn"}), spec)
    with pytest.raises(ConfigError, match=r"^policy.context: instruction .*scalar_linear"):
        build_trainers(_cfg({"context": "instruction"}), spec)
    two = dataclasses.replace(image_spec(), obs_layout=(("l", (2, 2, 1)), ("r", (2, 2, 1))))
    with pytest.raises(ConfigError, match="policy.encoder: cnn reads one image"):
        PolicyConfig(**CNN).bind(two)
    short = dataclasses.replace(image_spec(), obs_layout=(("depth", (6, 6, 1)),))
    with pytest.raises(ConfigError, match="covers 36 entries, its observation has 39"):
        PolicyConfig(**CNN).bind(short)


@pytest.mark.parametrize("values,match", [
    ({"obs_layout": [["depth", [4, 4, 1]]]}, "policy.obs_layout: unknown key"),
    ({"vocab_size": 12}, "policy.vocab_size: unknown key"),
    ({"encoder": "mlp"}, "policy.encoder: must be a list of positive integers"),
    ({"encoder": [8, 0]}, "policy.encoder: must be a list of positive integers"),
    ({"encoder": "cnn", "cnn_kernels": [3]}, "policy.cnn_kernels: 1 entries; policy.cnn_channels has 2"),
    ({"cnn_strides": [2, 0]}, "policy.cnn_strides: must be a list of at least one positive integer"),
    ({"cnn_dense": [-1]}, "policy.cnn_dense: must be a positive integer"),
])
def test_policy_schema_refuses(values, match):
    with pytest.raises(ConfigError, match=match) as e:
        _policy(values)
    assert "\n" not in str(e.value)
    if "unknown key" in match:
        assert "obs_layout" not in str(e.value).split("allowed:")[1]


def test_policy_schema_accepts_cnn_and_widths_and_the_yaml_files(tmp_path):
    from omegaconf import OmegaConf

    from gensp_jax.experiment import cli

    assert _policy({"encoder": "cnn"}).encoder == "cnn" and _policy({"encoder": [4, 8]}).encoder == (4, 8)
    assert "instruction" in CONTEXTS
    for name, context in [("depth_cnn", "descriptor"), ("instruction_cnn", "instruction")]:
        composed = OmegaConf.to_container(cli.compose([f"policy={name}", f"run_dir={tmp_path}"]), resolve=True)
        pol = validate(composed).policy
        assert pol.encoder == "cnn" and pol.context == context and pol.obs_layout is None


# ----------------------------------------------------------------------------- PPO's critic time


def test_ppo_critic_reads_time_beside_the_image():
    """PPO's separate critic appends the episode's elapsed fraction after the observation; with
    a cnn it is part of the state path (after the image), and it changes the value only."""
    spec = image_spec()
    pol = PolicyConfig(context="descriptor", context_dim=3, head_hidden=(5,), **CNN).bind(spec)
    cfg = PPOConfig(updates=1, epochs=1, minibatches=1, critic_time=True, share_encoder=False)
    trainer = make_ppo(cfg, spec.env, pol, 2, 2)
    state = jax.eval_shape(trainer.init, jax.random.PRNGKey(0), spec.train)
    # [conv features 3x3x3 = 27, joints 3] for the actor; the critic's state path also has the time
    dense = lambda net: state.params[net]["params"]["encoder"]["dense"]["Dense_0"]["kernel"].shape
    assert dense("actor") == (27 + 3, 8) and dense("critic") == (27 + 3 + 1, 8)
    init_net, apply, _ = make_networks(pol, spec.env, 2, False, cfg)
    d = spec.env.obs_dim
    params = jittered(_jit(init_net)(jax.random.PRNGKey(1), np.zeros(d, np.float32), np.zeros((), np.int32),
                                     np.asarray(spec.train.descriptor[0])))
    obs = np.random.default_rng(5).standard_normal((3, d)).astype(np.float32)
    tid, desc = np.zeros(3, np.int32), np.repeat(np.asarray(spec.train.descriptor[:1]), 3, 0)
    run = _jit(lambda p, t: apply(p, obs, tid, desc, t))
    (a0, v0), (a1, v1) = run(params, jnp.full(3, 0.1)), run(params, jnp.full(3, 0.7))
    assert v0.shape == (3,) and np.all(np.abs(np.asarray(v1) - np.asarray(v0)) > 1e-6)
    np.testing.assert_array_equal(a0, a1)
    new, metrics = _jit(trainer.update)(_jit(trainer.init)(jax.random.PRNGKey(0), spec.train), spec.train)
    assert np.isfinite(float(metrics["loss"]))


# ----------------------------------------------------------------------------- instruction encoder

VOCAB, LENGTH = 7, 5


def _instruction_encoder(hidden=()):
    enc = ContextEncoder("instruction", n_tasks=1, dim=4, hidden=hidden, vocab_size=VOCAB)
    tokens = np.zeros((LENGTH,), np.float32)
    params = jittered(_jit(enc.init)(jax.random.PRNGKey(0), np.zeros((), np.int32), tokens))
    return params, _jit(lambda p, t: enc.apply(p, np.zeros(t.shape[:-1], np.int32), t))


def test_instruction_embedding_from_the_vocabulary():
    params, _ = _instruction_encoder()
    assert params["params"]["embed"]["embedding"].shape == (VOCAB, 4)
    net = PolicyNet(act_dim=ACT, encoder=(4,), context="instruction", context_dim=4, vocab_size=VOCAB)
    shapes = jax.eval_shape(net.init, jax.random.PRNGKey(0), jnp.zeros(3), jnp.zeros((), jnp.int32),
                            jnp.zeros(LENGTH))
    assert shapes["params"]["context"]["embed"]["embedding"].shape == (VOCAB, 4)
    with pytest.raises(ConfigError, match="policy.context: instruction needs the family's vocabulary"):
        jax.eval_shape(dataclasses.replace(net, vocab_size=0).init, jax.random.PRNGKey(0), jnp.zeros(3),
                       jnp.zeros((), jnp.int32), jnp.zeros(LENGTH))


@pytest.mark.parametrize("hidden", [(), (6,)])
def test_instruction_mean_pool_ignores_padding_and_order(hidden):
    params, z = _instruction_encoder(hidden)
    sentences = np.array([[3, 1, 4, 0, 0], [4, 3, 1, 0, 0], [1, 4, 3, 0, 0], [3, 1, 4, 0, 0]], np.float32)
    out = np.asarray(z(params, sentences))
    np.testing.assert_allclose(out[1:], np.broadcast_to(out[0], (3, 4)), rtol=1e-6, atol=1e-6)  # permutations
    # more padding (a longer buffer) changes nothing; padding inside the sentence neither
    longer = np.asarray(_jit(lambda p, t: ContextEncoder("instruction", 1, 4, hidden, vocab_size=VOCAB).apply(
        p, np.zeros(t.shape[:-1], np.int32), t))(params, np.array([[3, 0, 1, 4, 0, 0, 0, 0]], np.float32)))
    np.testing.assert_allclose(longer[0], out[0], rtol=1e-6, atol=1e-6)
    # an all-padding row: zeros through the pool (no NaN), the MLP's value of zeros after it
    empty = np.asarray(z(params, np.zeros((1, LENGTH), np.float32)))
    assert np.isfinite(empty).all()
    if not hidden:
        np.testing.assert_array_equal(empty, 0.0)
    # the words matter
    assert np.max(np.abs(np.asarray(z(params, np.array([[3, 1, 5, 0, 0]], np.float32))) - out[0])) > 1e-4
