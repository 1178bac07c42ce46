"""Scale-out on the 4 virtual CPU devices of conftest: sharded training equals unsharded training
to float tolerance (both trainers, both populations), the work is really split, checkpoints
cross device counts, and a mesh that does not fit is one clear line before anything is built.

Sizes are tiny (N=4 tasks, horizon 6, 4 episodes per task): the compiles dominate, so each
program is compiled once per module and shared (with `train()` too, through the compile cache).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest
from jax.sharding import PartitionSpec as P

from gensp_jax import make_chunk
from gensp_jax import sharding as sh
from gensp_jax.experiment import cli
from gensp_jax.experiment.checkpoint import Checkpointer
from gensp_jax.experiment.config import ConfigError, validate
from gensp_jax.experiment.build import build, restore_run
from gensp_jax.experiment.loop import enable_compilation_cache
from gensp_jax.experiment.run import train

TINY = ["family.horizon=6", "family.n_tasks=4", "trainer.updates=4", "run.chunk_updates=2",
        "run.checkpoint_every_chunks=1", "eval.episodes=16", "run.progress=false", "run.plots=false",
        "budget.episodes_per_task=4", "policy.encoder=[16]"]
N = 4
MESHES = {"1x1": ["mesh.devices=1"], "2x2": ["mesh.devices=4", "mesh.tasks=2"]}
# PPO with 2 minibatches: 48 samples for the generalist (12 a device), 12 per specialist (6 a device);
# one network for actor and critic, the smaller program.
# PPO plays segments of 3 steps, so its env states carry between updates (lane-split on the mesh).
TRAINERS = {"diffrollout": [], "ppo": ["trainer=ppo", "trainer.epochs=1", "trainer.minibatches=2",
                                       "trainer.share_encoder=true", "trainer.unroll_length=3"]}


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    """A persistent compile cache shared by the fixture and `train()`: the run on the 2x2 mesh
    compiles the very chunk the fixture compiled, so it reads it from the cache."""
    return str(tmp_path_factory.mktemp("xla_cache_sharding"))


def compose(overrides, run_dir, cache_dir=None):
    from omegaconf import OmegaConf

    cache = [f"run.compilation_cache={cache_dir}"] if cache_dir else ["run.compilation_cache=null"]
    config = OmegaConf.to_container(cli.compose(list(overrides) + cache + [f"run_dir={run_dir}"]), resolve=True)
    return validate(config), config


class Trained:
    """One chunk of training on one mesh, built and jitted exactly as `train()` does."""

    def __init__(self, overrides, cache_dir):
        cfg, _ = compose(overrides, "unused", cache_dir)
        enable_compilation_cache(cfg.run.compilation_cache)
        exp = build(cfg)
        self.layout = layout = exp.layout
        self.family = layout.put(exp.train_family)
        self.abstract = exp.abstract_state()
        state = layout.jit_init(exp.trainer.init, self.abstract)(layout.put(jax.random.PRNGKey(cfg.seed)), self.family)
        self.chunk = layout.jit_chunk(make_chunk(exp.trainer, cfg.run.chunk_updates), self.abstract).lower(
            state, self.family).compile()
        self.state, self.metrics = self.chunk(state, self.family)  # `state` is donated
        self.host_state = jax.device_get(self.state)

    def fresh_state(self, host_state=None):
        """A device copy of a host state, laid out on this mesh (the chunk donates its input)."""
        host = self.host_state if host_state is None else host_state
        return self.layout.put(host, self.layout.state_shardings(self.abstract))


# PPO's sharded path (lanes, per-step keys, minibatch axis) costs ~25 s of compiles on a 2-core
# CPU: it runs under `-m slow`; the default suite checks the diffrollout trainer.
@pytest.fixture(scope="module", params=["diffrollout", pytest.param("ppo", marks=pytest.mark.slow)])
def trained(request, cache_dir):
    algo = request.param
    return algo, {m: Trained(TINY + TRAINERS[algo] + o, cache_dir) for m, o in MESHES.items()}


def max_rel_diff(a, b) -> float:
    """max |a - b| / (|a| + |b| + 1e-3) over every leaf: the scale-free float-rounding gap."""
    def gap(x, y):
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        return float(np.max(np.abs(x - y) / (np.abs(x) + np.abs(y) + 1e-3), initial=0.0))

    return max(jax.tree.leaves(jax.tree.map(gap, jax.device_get(a), jax.device_get(b))))


# The 4-device run sums lanes in another order (per-device partial sums + all-reduce), so the runs
# differ by float32 rounding only. Measured max gaps after 2 updates: 3e-6 (diffrollout), 1e-5
# (PPO; 8e-5 with a separate critic: per-task advantage normalization and Adam on tiny gradients
# amplify rounding). A wrong reduction (a missing or doubled all-reduce, lanes dropped or
# duplicated) is off by O(1e-1) or more.
TOLERANCE = {"diffrollout": 2e-5, "ppo": 5e-4}


def test_sharded_training_equals_unsharded(trained):
    algo, runs = trained
    one, four = runs["1x1"], runs["2x2"]
    tol = TOLERANCE[algo]
    for pop in ("generalist", "specialists"):
        assert max_rel_diff(one.metrics[pop], four.metrics[pop]) < tol, (algo, pop)
        assert max_rel_diff(getattr(one.state, pop), getattr(four.state, pop)) < tol, (algo, pop)
    # The integer parts agree exactly.
    assert np.array_equal(jax.device_get(one.state.specialists.step), jax.device_get(four.state.specialists.step))


def test_state_is_laid_out_on_the_mesh(trained):
    algo, runs = trained
    four = runs["2x2"]
    gen, spec = four.state.generalist, four.state.specialists
    for leaf in jax.tree.leaves(gen.replace(rollout=None)):  # parameters replicated on all 4 devices
        assert leaf.sharding.is_fully_replicated and len(leaf.sharding.device_set) == 4
    for leaf in jax.tree.leaves(spec.replace(rollout=None)):  # [N] split over the 2 task-rows of the mesh
        assert leaf.sharding.spec == P(sh.TASK_AXIS)
        assert leaf.addressable_shards[0].data.shape[0] == N // 2
    # PPO's carried episodes, split by lanes: the generalist's N x 4 over all 4 devices, each
    # specialist's 4 over the 2 devices of its row.
    assert (gen.rollout is None) == (spec.rollout is None) == (algo == "diffrollout")
    for leaf in jax.tree.leaves(gen.rollout):
        assert leaf.sharding.spec == P(sh.AXES) and leaf.addressable_shards[0].data.shape[0] == N * 4 // 4
    for leaf in jax.tree.leaves(spec.rollout):
        assert leaf.sharding.spec == P(sh.TASK_AXIS, sh.EPISODE_AXIS)
        assert leaf.addressable_shards[0].data.shape[:2] == (N // 2, 4 // 2)
    for leaf in jax.tree.leaves(four.metrics):
        assert leaf.sharding.is_fully_replicated


def test_work_is_split_and_gradients_reduced(trained):
    algo, runs = trained
    hlo = runs["2x2"].chunk.as_text()
    # The generalist's gradient is a mean over lanes on 4 devices: XLA reduces it with all-reduce.
    assert "all-reduce" in hlo
    assert "all-reduce" not in runs["1x1"].chunk.as_text()
    # Per-device FLOPs: the lane work (rollouts, backprop) is split 4 ways; what stays
    # replicated (Adam on the generalist's parameters, the minibatch gather) is small. Ideal 0.25.
    flops = {m: r.chunk.cost_analysis()["flops"] for m, r in runs.items()}
    assert flops["2x2"] < 0.5 * flops["1x1"], (algo, flops)


def test_checkpoint_restores_across_device_counts(trained, tmp_path):
    algo, runs = trained
    if algo != "diffrollout":
        pytest.skip("the checkpoint path does not depend on the trainer; one is enough")
    config = {"trainer": {"name": algo}}
    for src, dst in (("2x2", "1x1"), ("1x1", "2x2")):
        ckpt = Checkpointer(str(tmp_path / src))
        ckpt.save(2, runs[src].state, config)  # written shard by shard from src's devices
        ckpt.close()
        target = runs[dst]
        ckpt = Checkpointer(str(tmp_path / src), create=False)
        restored, step = ckpt.restore(target.layout.abstract(target.abstract), config)
        ckpt.close()
        assert step == 2
        want = target.layout.state_shardings(target.abstract)
        assert jax.tree.all(jax.tree.map(lambda x, s: x.sharding.is_equivalent_to(s, x.ndim), restored, want)), (src, dst)
        # The values are the saved ones, bit for bit.
        assert jax.tree.all(jax.tree.map(np.array_equal, jax.device_get(restored), runs[src].host_state))
        # Training resumed on the other device count continues like the original, to rounding.
        resumed, _ = target.chunk(restored, target.family)
        continued, _ = runs[src].chunk(runs[src].fresh_state(), runs[src].family)
        assert max_rel_diff(resumed, continued) < TOLERANCE[algo], (src, dst)


def test_train_on_a_mesh_compiles_once_and_restores_on_one_device(trained, tmp_path, cache_dir):
    algo, runs = trained
    if algo != "diffrollout":
        pytest.skip("train() builds every trainer the same way; one is enough")
    run_dir = str(tmp_path / "run")
    report = train(*compose(TINY + MESHES["2x2"], run_dir, cache_dir), log=lambda *a: None)
    assert report["timing"]["n_train_compiles"] == 1  # checkpoint saves of sharded arrays compile nothing
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        rows = [json.loads(line) for line in f]
    assert [r["step"] for r in rows] == [2, 4]
    # The first chunk of the run is the fixture's chunk on the same mesh.
    gen = jax.device_get(runs["2x2"].metrics["generalist"]["mean_return"])
    assert rows[0]["generalist/mean_return"] == pytest.approx(float(np.mean(gen)), rel=1e-6)
    exp, state, step, _ = restore_run(run_dir)  # default: onto one device
    assert step == 4 and exp.layout.n_devices == 1
    assert all(len(x.sharding.device_set) == 1 for x in jax.tree.leaves(state))
    for pop in ("generalist", "specialists"):
        assert np.isfinite(report["populations"][pop]["mean"])


@pytest.mark.parametrize("overrides, field", [
    (["mesh.devices=8"], "mesh.devices"),                                   # 4 visible
    (["mesh.devices=4", "mesh.tasks=3"], "mesh.tasks"),                     # 3 does not divide 4
    (["mesh.devices=4", "mesh.tasks=4"], "mesh.tasks"),                     # 4 does not divide N=5
    (["mesh.devices=4", "budget.episodes_per_task=3"], "budget.episodes_per_task"),  # 15 lanes on 4
    (["mesh.devices=4", "family.n_tasks=4", "mesh.tasks=2", "budget.episodes_per_task=3"],
     "budget.episodes_per_task"),                                            # 3 lanes on 2 devices
    (["mesh.devices=4", "budget.mode=matched_total", "budget.episodes_per_update=10"],
     "budget.episodes_per_update"),
    (["mesh.devices=4", "trainer=ppo", "trainer.minibatches=8", "budget.episodes_per_task=4"],
     "trainer.minibatches"),                                                 # 6 x 20 / 8 = 15 samples on 4
    (["mesh.devices=all", "mesh.tasks=0"], "mesh.tasks"),
    (["mesh.devices=many"], "mesh.devices"),
    (["mesh.devices=2", "+mesh.shape=2"], "mesh.shape"),
])
def test_mesh_that_does_not_fit_is_one_line_before_anything_runs(overrides, field, tmp_path):
    run_dir = tmp_path / "run"
    with pytest.raises(ConfigError) as e:
        train(*compose(["family.horizon=6"] + overrides, str(run_dir)),
              log=lambda *a: None)
    assert e.value.field == field and "\n" not in str(e.value)
    assert not run_dir.exists()  # raised while building: no file written, nothing compiled


def test_default_mesh_is_one_device():
    exp_cfg, _ = compose([], "unused")
    assert exp_cfg.mesh == sh.MeshConfig()
    layout = sh.make_layout(exp_cfg.mesh, 5)
    assert (layout.tasks, layout.episodes) == (1, 1)
    assert sh.make_layout(sh.MeshConfig(devices="all"), 6).mesh.shape == {"tasks": 2, "episodes": 2}  # gcd(6, 4)


@pytest.mark.slow
def test_checkpoint_from_four_devices_evaluates_in_a_one_device_process(tmp_path):
    run_dir = str(tmp_path / "run")
    report = train(*compose(TINY + MESHES["2x2"], run_dir), log=lambda *a: None)
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=1"}
    code = ("import jax, json, sys; from gensp_jax.experiment.run import evaluate_run; "
            "assert len(jax.devices()) == 1; r = evaluate_run(sys.argv[1]); "
            "print(json.dumps({p: r['populations'][p]['mean'] for p in r['populations']}))")
    out = subprocess.run([sys.executable, "-c", code, run_dir], env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    means = json.loads(out.stdout.strip().splitlines()[-1])
    for pop, mean in means.items():  # the same state evaluated on 1 device: rounding-level gap
        assert mean == pytest.approx(report["populations"][pop]["mean"], rel=1e-5, abs=1e-6)
