"""gensp-compare and the router on real (tiny) runs, and the router's decision flow on
hand-made estimates.

The family (constructed for the must-hold checks): scalar_linear with a = [0.95, 0.975, 1.0,
1.025] plus one extreme task a = 0.3. A generalist told nothing about the task (policy
no_context) must use one feedback law for all five; the best single linear gain gives regrets of
0.7-2.7% on the four similar tasks and 30% on the extreme one (exact LQR returns of linear
policies), so its mean return is within ~6% of the optimum while the extreme task's return
(-1.33) misses a floor of 1.1 J*_4 = -1.13 that its specialist (J*_4 = -1.027) meets.

Runs (one compiled training program for all three: same shapes and constant learning rate, so
`trainer.updates` only changes the number of chunks; the persistent compile cache serves it):
A0, A1 (same config, seeds 0 and 1, 300 updates) and B0 (seed 0, 10 updates: far from
converged, a config that differs by more than the evaluation noise).
"""

from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gensp_jax.deploy import compare as cmp
from gensp_jax.deploy import export as ex
from gensp_jax.deploy import router
from gensp_jax.deploy.task_policy import TaskPolicy
from gensp_jax.experiment import cli
from gensp_jax.experiment.config import ConfigError, validate
from gensp_jax.experiment.run import train

A_VALUES = [0.95, 0.975, 1.0, 1.025, 0.3]
COMMON = [f"family.a_values=[{','.join(map(str, A_VALUES))}]", "family.horizon=10", "policy=no_context",
          "trainer.lr_schedule=constant", "run.chunk_updates=10", "eval.episodes=128", "run.progress=false",
          "run.plots=false", "budget.episodes_per_task=16"]
FLOOR_4 = 1.1 * -1.0267  # 1.1 J*_4 (J*_4 = -1.0267, LQR; checked against the report below)


def _train(overrides, run_dir, cache_dir):
    from omegaconf import OmegaConf

    cfg = cli.compose(list(overrides) + [f"run_dir={run_dir}", f"run.compilation_cache={cache_dir}"])
    config = OmegaConf.to_container(cfg, resolve=True)
    return train(validate(config), config, log=lambda *a: None)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("deploy_runs")
    cache = str(tmp_path_factory.mktemp("deploy_xla"))
    dirs = {}
    for name, extra in (("A0", ["seed=0", "trainer.updates=300"]), ("A1", ["seed=1", "trainer.updates=300"]),
                        ("B0", ["seed=0", "trainer.updates=10"])):
        dirs[name] = str(root / name)
        report = _train(COMMON + extra, dirs[name], cache)
        assert report["status"] == "finished"
    return dirs


@pytest.fixture(scope="module")
def compared(runs, tmp_path_factory):
    out = str(tmp_path_factory.mktemp("compare_out"))
    report, plans = cmp.run_compare([runs["A0"], runs["A1"], runs["B0"]], out, n_boot=500,
                                    deploy_overrides=[f"deploy.floor=[null,null,null,null,{FLOOR_4}]"])
    return report, plans, out


def _pair(report, a, b, pop="generalist"):
    for p in report["pairs"]:
        if (p["a"]["entry"], p["b"]["entry"], p["a"]["population"], p["b"]["population"]) == (a, b, pop, pop):
            return p
    raise KeyError((a, b, pop))


def test_compare_same_config_overlaps_and_different_config_separates(compared):
    report, _, out = compared
    for name in ("compare.json", "per_task.png", "summary.png"):
        assert os.path.exists(os.path.join(out, name))
    assert report["oracle"] == "lqr" and report["groups"][0]["runs"] == ["A0", "A1"]
    assert report["groups"][1]["differs_in"] == ["trainer.updates"]
    for pop in ("generalist", "specialists"):
        same = _pair(report, "A0", "A1", pop)
        # Same config, different seeds: the marginal intervals of mean / worst / q10 overlap and
        # the paired difference of the mean is not separated from 0.
        for stat in cmp.STATISTICS:
            assert same[stat]["intervals_overlap"], (pop, stat, same[stat])
        # Common random numbers: the paired interval of the difference is narrower than either
        # run's own interval (it can resolve seed-to-seed differences the marginals cannot).
        d = same["mean"]["difference"]
        for run in ("A0", "A1"):
            m = report["entries"][run][pop]["mean"]
            assert d["hi"] - d["lo"] < m["hi"] - m["lo"], (pop, d, m)
        # 10 updates instead of 300: worse by more than the noise, for both populations.
        diff = _pair(report, "A0", "B0", pop)
        assert diff["mean"]["difference"]["separated"] and diff["mean"]["difference"]["lo"] > 0
        assert not diff["mean"]["intervals_overlap"], (pop, diff["mean"])
    group = report["entries"]["A0+A1"]["generalist"]["mean"]
    for run in ("A0", "A1"):  # the two-seed interval holds both seeds' estimates
        assert group["lo"] <= report["entries"][run]["generalist"]["mean"]["J"] <= group["hi"]
    e = report["entries"]["A0"]["specialists"]
    assert e["worst"]["J"] <= e["q10"]["J"] <= e["mean"]["J"]
    with open(os.path.join(out, "compare.json")) as f:
        assert json.load(f)["entries"].keys() == report["entries"].keys()


def test_router_specialist_where_the_generalist_fails_the_floor(compared, runs):
    report, plans, _ = compared
    plan = plans["A0"]
    gen = report["entries"]["A0"]["generalist"]
    oracle_mean = float(np.mean(report["oracle_J"]))
    # The construction holds on the trained run: good mean (within 10% of the optimum), the
    # extreme task below its floor, its specialist above it.
    assert gen["mean"]["J"] > 1.1 * oracle_mean
    assert gen["per_task"][4]["hi"] < FLOOR_4 < report["entries"]["A0"]["specialists"]["per_task"][4]["lo"]
    assert plan["plan"] == "hybrid" and plan["use_specialist"] == [False, False, False, False, True]
    t4 = plan["tasks"][4]
    assert t4["policy"] == "specialist" and t4["criterion"] == "worst_case_floor" and t4["meets_floor"]
    assert "below the floor" in t4["reason"]
    for t in plan["tasks"][:4]:
        assert t["policy"] == "generalist" and t["criterion"] == "mean_regret", t
    assert "task 4 (worst_case_floor)" in plan["summary"]
    # The plan's expected mean is the hybrid's: above the generalist's, with an interval.
    p = plan["expected"]["plan"]["mean"]
    assert p["lo"] <= p["J"] <= p["hi"] and p["J"] > plan["expected"]["generalist"]["mean"]["J"]
    with open(os.path.join(runs["A0"], "deployment.json")) as f:
        assert json.load(f)["use_specialist"] == plan["use_specialist"]


def test_router_without_floor_still_routes_the_outlier_by_dissimilarity(compared):
    """No floor: task 4's descriptor (a = 0.3) is ~26x farther from its nearest task than the
    family's median, so problem 4's similarity question sends it to its specialist."""
    report, _, _ = compared
    ts_like = _taskset(report)
    est = {p: _estimate(report, "A0", p) for p in ("generalist", "specialists")}
    cfg = router.RouterConfig()
    from gensp_jax.tasks.base import normalize_descriptor

    raw = np.stack([A_VALUES, [0.5] * 5], axis=1)
    desc = normalize_descriptor(raw, raw)
    plan = router.route(est["generalist"], est["specialists"], ts_like, desc,
                        router.task_facts(cfg, 5, [4800] * 5), cfg)
    assert plan["tasks"][4]["criterion"] == "dynamics_similarity" and plan["tasks"][4]["policy"] == "specialist"
    assert plan["tasks"][4]["dissimilarity"] > 10


def _estimate(report, entry, pop):
    """Estimate with degenerate replicates at the interval ends (enough for the router)."""
    t = report["entries"][entry][pop]["per_task"]
    J = np.array([x["J"] for x in t])
    reps = np.stack([[x["lo"] for x in t], J, [x["hi"] for x in t]])
    return cmp.Estimate(J=J, replicates=reps)


def _taskset(report, oracle=True):
    n = report["n_tasks"]
    return cmp.TaskSet(family="scalar_linear", split="train", weights=np.full(n, 1.0 / n), tasks=report["tasks"],
                       episodes=3, eval_seed=0, oracle="lqr",
                       oracle_J=np.asarray(report["oracle_J"]) if oracle else None)


@pytest.fixture(scope="module")
def deployed(runs, compared):
    return TaskPolicy.load(runs["A0"])


def test_task_policy_load_follows_deployment(runs, deployed):
    policy = deployed
    assert policy.kind == "hybrid" and np.asarray(policy.use_specialist).tolist() == [False] * 4 + [True]
    x = np.array([0.7], np.float32)
    exp_gen, exp_spec = policy.routed([False] * 5), policy.routed([True] * 5)
    assert (exp_gen.kind, exp_spec.kind) == ("generalist", "specialists")
    # The hybrid is the specialist on task 4 and the generalist elsewhere (float32 round-off).
    np.testing.assert_allclose(policy.act(x, 4), exp_spec.act(x, 4), atol=1e-6)
    np.testing.assert_allclose(policy.act(x, 1), exp_gen.act(x, 1), atol=1e-6)
    assert not np.allclose(exp_gen.act(x, 4), exp_spec.act(x, 4), atol=1e-3)
    with pytest.raises(ConfigError, match="deployment.json"):
        TaskPolicy.load(runs["B0"] + "_missing")


def test_gensp_export_cli_on_a_routed_run(runs, deployed, tmp_path, capsys):

    ex.main([runs["A0"], "--out", str(tmp_path), "--platforms", jax.export.default_export_platform()])
    printed = capsys.readouterr().out
    assert "policy_hybrid.onnx" in printed and "policy_hybrid.stablehlo" in printed
    with open(tmp_path / "policy_hybrid.json") as f:
        meta = json.load(f)
    assert meta["routing"]["use_specialist"] == [False] * 4 + [True]
    assert [i["name"] for i in meta["inputs"]] == ["obs", "task_id", "descriptor"]
    assert meta["inputs"][2]["layout"] == ["a", "b"]
    for fmt in ("onnx", "stablehlo"):
        assert meta["artifacts"][fmt]["parity"]["max_scaled_error"] <= 1e-5
    # The files on disk (not just the graphs checked at export) run and agree on fresh inputs.
    check_files_reload(deployed, tmp_path, meta)
    with pytest.raises(SystemExit) as e:
        ex.main([runs["A0"], "--platforms", "gpu"])
    assert e.value.code == cli.EXIT_BAD_INPUT


def check_files_reload(policy, tmp_path, meta):
    """The files on disk (not just the in-memory graphs) run and agree on fresh inputs."""
    import onnx

    inputs = ex.random_inputs(policy, jax.random.PRNGKey(7), 5)
    ref = np.asarray(policy.apply(*map(jnp.asarray, inputs)))
    onnx_file = str(tmp_path / meta["artifacts"]["onnx"]["file"])
    out_onnx = ex.run_onnx(ex.onnx_session(onnx_file), *inputs)
    exported, sidecar = ex.load_stablehlo(str(tmp_path / meta["artifacts"]["stablehlo"]["file"]))
    out_hlo = np.asarray(exported.call(*inputs))
    for out in (out_onnx, out_hlo):
        assert ex.parity(ref, out, 1e-5)["ok"]
    stored = {p.key: p.value for p in onnx.load(onnx_file).metadata_props}
    assert '"routing"' in stored["gensp_jax"] and sidecar["policy"] == policy.kind


# ----------------------------------------------------------------------------- decision flow


def _est(J_gen, J_spec, width=0.01):
    mk = lambda J: cmp.Estimate(J=np.asarray(J, float), replicates=np.stack(
        [np.asarray(J) - width, np.asarray(J), np.asarray(J) + width]))
    return mk(J_gen), mk(J_spec)


def _ts(n, oracle_J):
    return cmp.TaskSet(family="f", split="train", weights=np.full(n, 1.0 / n),
                       tasks=[{"task": i} for i in range(n)], episodes=3, eval_seed=0, oracle="lqr",
                       oracle_J=np.asarray(oracle_J, float))


def test_decision_flow_each_criterion():
    """Hand-made estimates, one task per branch of the flow (J* = -1 everywhere)."""
    desc = np.array([[0.0], [0.1], [0.2], [0.3], [0.4], [5.0]])   # task 5 an outlier
    gen, spec = _est([-1.02, -1.20, -1.20, -1.04, -1.30, -1.01], [-1.00, -1.00, -1.00, -1.00, -1.25, -1.30])
    cfg = router.RouterConfig(floor=(None, -1.1, None, None, -1.1, None), data=(None, None, 5, None, None, None),
                              safety=(False, False, False, True, False, False))
    facts = router.task_facts(cfg, 6, [1000] * 6)
    plan = router.route(gen, spec, _ts(6, [-1.0] * 6), desc, facts, cfg)
    got = [(t["policy"], t["criterion"]) for t in plan["tasks"]]
    assert got == [
        ("generalist", "mean_regret"),           # 2% <= 5%
        ("specialist", "worst_case_floor"),      # generalist below the floor, specialist above
        ("generalist", "data_scarcity"),         # 5 episodes < 20
        ("generalist", "mean_regret"),           # safety: lower bounds -1.05 vs -1.01: 4% <= 5%
        ("specialist", "worst_case_floor"),      # neither meets -1.1: the higher (-1.25)
        ("generalist", "mean_regret"),           # outlier, but its specialist is 29% worse
    ]
    assert plan["tasks"][4]["meets_floor"] is False and plan["plan"] == "hybrid"
    # Safety-critical: decided at the lower bounds; a wider generalist interval fails where the
    # estimate alone would pass.
    wide_gen, tight_spec = _est([-1.04], [-1.0], width=0.0)
    wide_gen = cmp.Estimate(J=wide_gen.J, replicates=np.array([[-1.2], [-1.04], [-0.9]]))
    for safety, expected in ((False, "generalist"), (True, "specialist")):
        c = router.RouterConfig(safety=safety)
        p = router.route(wide_gen, tight_spec, _ts(1, [-1.0]), np.zeros((1, 1)), router.task_facts(c, 1, [100]), c)
        assert p["tasks"][0]["policy"] == expected, (safety, p["tasks"][0])


def test_dissimilarity_and_facts_validation():
    even = np.arange(5.0)[:, None]
    np.testing.assert_allclose(router.dissimilarity(even), 1.0)
    outlier = np.array([[0.0], [1.0], [2.0], [3.0], [30.0]])
    assert router.dissimilarity(outlier)[4] == pytest.approx(27.0)
    assert router.dissimilarity(np.zeros((1, 2))).tolist() == [0.0]
    with pytest.raises(ConfigError, match="deploy.floor: 2 values for 3 tasks"):
        router.task_facts(router.RouterConfig(floor=(1.0, 2.0)), 3, [1, 1, 1])
    with pytest.raises(ConfigError, match="deploy.safety"):
        router.task_facts(router.RouterConfig(safety="yes"), 3, [1, 1, 1])
    with pytest.raises(ConfigError, match="deploy.max_regret_rel"):
        router.load_router_config(["deploy.max_regret_rel=-1"])
    with pytest.raises(ConfigError, match="deploy.floors: unknown key"):
        router.load_router_config(["deploy.floors=[1]"])
    facts = router.task_facts(router.RouterConfig(floor=-2.0, data=(None, 3)), 2, [10, 10])
    assert facts.floor.tolist() == [-2.0, -2.0] and facts.data.tolist() == [10.0, 3.0]


def test_defaults_file_matches_router_config():
    """configs/deploy.yaml documents the defaults; it must say what the code does."""
    assert router.load_router_config() == router.RouterConfig()


def test_compare_refuses_runs_of_different_families(tmp_path):
    for name, a in (("x", "[1.0,1.1]"), ("y", "[1.0,1.2]")):
        os.makedirs(tmp_path / name)
        with open(tmp_path / name / "config.json", "w") as f:
            json.dump({"family": {"name": "scalar_linear", "a_values": a}}, f)
    with pytest.raises(ConfigError, match="different families"):
        cmp.evaluate_runs([str(tmp_path / "x"), str(tmp_path / "y")])
    with pytest.raises(SystemExit):
        cmp.main([str(tmp_path / "x"), "--bootstrap", "1"])
