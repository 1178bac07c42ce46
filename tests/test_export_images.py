"""TaskPolicy and the exported graphs of policies that see an image (`policy.encoder=cnn` on a
family whose `obs_layout` holds one) or read an instruction (`policy.context=instruction`):
dict observations, sentences as contexts, the layout in the metadata, and ONNX (onnxruntime)
and StableHLO parity with JAX with the image as its own `[B, H, W, C]` input.

The family is synthetic (linear dynamics over `[joints (3), depth (6x6x1)]`), the nets tiny,
the state random (every float leaf N(0, 0.5^2)), as in test_export.py."""

from __future__ import annotations

import dataclasses
import importlib.util
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gensp_jax.deploy import export as ex
from gensp_jax.deploy.task_policy import Context, TaskPolicy, flatten_observation
from gensp_jax.experiment.build import Experiment, build_trainers
from gensp_jax.experiment.config import validate
from gensp_jax.population import make_population
from gensp_jax.tasks.instructions import instruction_set

from test_cnn import image_spec
from test_export import random_state

HWC = (6, 6, 1)
CNN = {"encoder": "cnn", "cnn_channels": [2, 3], "cnn_kernels": [3, 3], "cnn_strides": [2, 2], "cnn_dense": [8],
       "head_hidden": [8], "context_dim": 4}
SLOTS = {"speed": ("slow", "fast"), "side": ("left", "right")}
ONNX = importlib.util.find_spec("onnxruntime") is not None and importlib.util.find_spec("jax2onnx") is not None
FORMATS = ex.FORMATS if ONNX else ("stablehlo",)


def instruction_spec():
    """`image_spec` whose tasks are told in words: the descriptor holds each task's token ids."""
    spec = image_spec(n_tasks=3)
    words_of = lambda raw: {"speed": "slow" if raw[0] < 0.85 else "fast", "side": "left" if raw[0] < 0.9 else "right"}
    raw = np.asarray(spec.train.raw_descriptor)
    inst = instruction_set(["reach {side} {speed}", "go {speed} to the {side}"], ["move to the {side}, {speed}"],
                           SLOTS, words_of, raw, raw)
    train = spec.train.replace(descriptor=inst.tokens("train").astype(np.float32))
    return dataclasses.replace(spec, train=train, heldout=train, instructions=inst)


def experiment(spec, policy: dict, trainer: dict) -> Experiment:
    cfg = validate({"family": {"name": "scalar_linear", "n_tasks": spec.train.n_tasks}, "policy": policy,
                    "trainer": {"updates": 2, **trainer}, "run": {"chunk_updates": 1}, "run_dir": "/tmp/unused",
                    "budget": {"mode": "matched_per_task", "episodes_per_task": 2}})
    gen, specialists = build_trainers(cfg, spec)
    return Experiment(cfg=cfg, spec=spec, train_family=spec.train, generalist=gen, specialists=specialists,
                      trainer=make_population(gen, specialists))


def hybrid(spec, policy, trainer, seed=0) -> TaskPolicy:
    exp = experiment(spec, policy, trainer)
    n = spec.train.n_tasks
    return TaskPolicy.from_experiment(exp, random_state(exp, seed), use_specialist=np.arange(n) % 2 == 1)


@pytest.fixture(scope="module")
def cnn_policy():
    return hybrid(image_spec(), {**CNN, "context": "descriptor", "context_hidden": [4]}, {"name": "diffrollout"})


@pytest.fixture(scope="module")
def instruction_policy():
    return hybrid(instruction_spec(), {**CNN, "context": "instruction", "context_hidden": [4]},
                  {"name": "ppo", "normalize_obs": True, "minibatches": 1, "epochs": 1})


def check_exports(policy, tmp_path) -> dict:
    meta = ex.export_policy(policy, str(tmp_path), FORMATS, batch=16, platforms=(jax.export.default_export_platform(),))
    for fmt in FORMATS:
        p = meta["artifacts"][fmt]["parity"]
        assert p["ok"] and p["max_scaled_error"] <= 1e-5, (fmt, p)
    return meta


def files_agree(policy, tmp_path, meta, seed=7):
    """The written files (not the in-memory graphs) run on fresh inputs and agree with JAX."""
    flat = ex.random_inputs(policy, jax.random.PRNGKey(seed), 5)
    ref = np.asarray(policy.apply(*map(jnp.asarray, flat)))
    graph = ex.graph_inputs(policy, *flat)
    exported, sidecar = ex.load_stablehlo(str(tmp_path / meta["artifacts"]["stablehlo"]["file"]))
    assert [i["name"] for i in sidecar["inputs"]] == ex.input_names(policy)
    outs = [np.asarray(exported.call(*graph))]
    if ONNX:
        session = ex.onnx_session(str(tmp_path / meta["artifacts"]["onnx"]["file"]))
        assert [(i.name, i.shape[1:]) for i in session.get_inputs()] == [
            (name, list(shape)) for name, shape, _ in ex.input_specs(policy)]
        outs.append(ex.run_onnx(session, *graph))
        stored = {p.key: p.value for p in __import__("onnx").load(str(tmp_path / meta["artifacts"]["onnx"]["file"]))
                  .metadata_props}
        assert json.loads(stored["gensp_jax"])["obs_layout"] == sidecar["obs_layout"]
    for out in outs:
        assert ex.parity(ref, out, 1e-5)["ok"]


# ----------------------------------------------------------------------------- acting


def test_dict_observation_equals_the_flat_one(cnn_policy):
    rng = np.random.default_rng(0)
    joints, depth = rng.standard_normal((4, 3)).astype(np.float32), rng.standard_normal((4,) + HWC).astype(np.float32)
    flat = np.concatenate([joints, depth.reshape(4, -1)], axis=1)
    ctx = Context(task_id=jnp.arange(4) % 2, descriptor=cnn_policy.train_descriptor[np.arange(4) % 2])
    np.testing.assert_array_equal(cnn_policy.act({"depth": depth, "joints": joints}, ctx), cnn_policy.act(flat, ctx))
    np.testing.assert_array_equal(cnn_policy.act({"joints": joints[1], "depth": depth[1]}, 1), cnn_policy.act(flat[1], 1))
    assert cnn_policy.layout.obs_layout == (("joints", (3,)), ("depth", HWC))


@pytest.mark.parametrize("state,match", [
    ({"joints": np.zeros(3)}, "state: missing 'depth'; the observation's parts are joints, depth"),
    ({"joints": np.zeros(3), "depth": np.zeros(HWC), "rgb": np.zeros(3)}, "state: unknown key 'rgb'"),
    ({"joints": np.zeros(3), "depth": np.zeros((6, 6))}, r"state\['depth'\]: shape \(6, 6\); expected \[6, 6, 1\]"),
    ({"joints": np.zeros(3), "depth": np.zeros((2, 3) + HWC)}, r"state\['depth'\]: shape \(2, 3, 6, 6, 1\)"),
    ({"joints": np.zeros((2, 3)), "depth": np.zeros((3,) + HWC)}, r"state\['depth'\]: batch \[3\]; the parts before"),
])
def test_dict_observation_errors(state, match):
    layout = (("joints", (3,)), ("depth", HWC))
    with pytest.raises(ValueError, match=match) as e:
        flatten_observation(state, layout)
    assert "\n" not in str(e.value)


def test_dict_observation_needs_a_layout(cnn_policy):
    flat_only = cnn_policy.replace(layout=dataclasses.replace(cnn_policy.layout, obs_layout=None))
    with pytest.raises(ValueError, match="has no named parts"):
        flat_only.act({"joints": np.zeros(3)}, 0)


def test_instruction_context_tokenizes_a_sentence(instruction_policy):
    pol, inst = instruction_policy, instruction_spec().instructions
    assert pol.layout.vocabulary == inst.vocabulary and pol.layout.instruction_length == inst.length
    obs = np.random.default_rng(1).standard_normal((3, pol.layout.obs_dim)).astype(np.float32)
    for i, sentence in enumerate(inst.train):
        ctx = pol.instruction_context(sentence)
        assert int(ctx.task_id) == i
        np.testing.assert_array_equal(pol.act(obs[i], ctx), pol.act(obs[i], i))
    batch = pol.instruction_context(list(inst.train))
    np.testing.assert_array_equal(np.asarray(batch.task_id), np.arange(3))
    # a batch of 3 and 3 single rows are different programs: float32 rounding apart
    np.testing.assert_allclose(pol.act(obs, batch), np.stack([pol.act(obs[i], i) for i in range(3)]), atol=1e-6)
    with pytest.raises(ValueError, match="use instruction_context"):
        pol.context_from_descriptor(np.zeros(inst.length))
    with pytest.raises(ValueError, match="unknown word 'up'"):
        pol.instruction_context("reach up fast")
    with pytest.raises(ValueError, match="context.descriptor: token ids must be integers"):
        pol.act(obs[0], Context(task_id=jnp.int32(0), descriptor=jnp.full(inst.length, 99.0)))


def test_metadata_says_where_the_image_and_the_words_are(instruction_policy):
    meta = instruction_policy.metadata()
    names = [i["name"] for i in meta["inputs"]]
    assert names == ["joints", "depth", "task_id", "instruction"]
    depth = meta["inputs"][1]
    assert depth["shape"] == ["B", 6, 6, 1] and depth["offset"] == 3 and depth["size"] == 36
    assert depth["kind"] == "image" and depth["order"] == "row-major HWC"
    assert meta["obs_layout"][1] == {k: v for k, v in depth.items() if k not in ("dtype", "units")} | {"shape": [6, 6, 1]}
    assert meta["inputs"][3]["dtype"] == "int32" and meta["instruction"]["vocabulary"][0] == "<pad>"
    assert [t["instruction"] for t in meta["routing"]["tasks"]] == list(instruction_spec().instructions.train)
    json.dumps(meta)


# ----------------------------------------------------------------------------- export


def test_cnn_policy_exports_with_the_image_as_its_own_input(cnn_policy, tmp_path):
    assert ex.input_names(cnn_policy) == ["joints", "depth", "task_id", "descriptor"]
    meta = check_exports(cnn_policy, tmp_path)
    assert meta["inputs"][1]["shape"] == ["B", *HWC]
    files_agree(cnn_policy, tmp_path, meta)


def test_instruction_policy_exports_with_token_ids(instruction_policy, tmp_path):
    meta = check_exports(instruction_policy, tmp_path)
    assert meta["normalization"]["obs"]["generalist"]["std"]  # PPO's normalizer over the pixels too
    assert meta["normalization"]["descriptor"] is None  # token ids are not standardized
    files_agree(instruction_policy, tmp_path, meta)
