"""Sweeps: padding and masking, the vmapped path against points run alone, resume, the study.

Tiny sizes (horizon 6, 4 updates, 16 eval episodes): what is checked is exactness and
structure, not learning. One module-scoped sweep is shared by the tests that read it.
"""

from __future__ import annotations

import json
import os
import signal

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gensp_jax import evaluate as ev
from gensp_jax import sweep_vmap as sv
from gensp_jax.experiment import sweep, sweep_report
from gensp_jax.experiment.config import ConfigError, validate
from gensp_jax.experiment.build import restore_run
from gensp_jax.experiment.run import train
from gensp_jax.policies.networks import PolicyConfig
from gensp_jax.population import make_flat_bc
from gensp_jax.tasks import scalar_linear
from gensp_jax.train import bc
from gensp_jax.train.rollout import family_returns, lane_tasks

TINY = ["experiment=sweep_scalar_bc", "family.horizon=6", "trainer.updates=4", "run.chunk_updates=2",
        "eval.episodes=16", "trainer.demos_total=6", "run.progress=false"]
GRID = ["family.n_tasks=1,3", "seed=0,1"]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return str(tmp_path_factory.mktemp("sweep_xla_cache"))


@pytest.fixture(scope="module")
def finished_sweep(tmp_path_factory, cache):
    sweep_dir = str(tmp_path_factory.mktemp("sweeps") / "tiny")
    lines = []
    summary = sweep.run_sweep(sweep_dir, TINY + GRID + [f"run.compilation_cache={cache}"], log=lines.append)
    return sweep_dir, summary, lines


# ----------------------------------------------------------------------------- padding and masking


def _policy_params(net, spec, key):
    init = jax.jit(lambda k, desc: net.init(k, jnp.zeros((1,)), jnp.zeros((), jnp.int32), desc))
    return init(key, jnp.asarray(spec.train.descriptor[0]))


def _rollouts(spec, net, params):
    """(stratified lanes, their returns, per-task eval returns, Riccati gains) on a family."""

    def run(family):
        n = spec.train.n_tasks
        act = lambda obs, tid, desc, t: net.apply(params, obs, tid, desc)
        lanes = lane_tasks(jax.random.PRNGKey(1), family, 4 * n, "stratified")
        G_lanes = family_returns(spec.env, act, family, lanes, jax.random.split(jax.random.PRNGKey(2), 4 * n))
        G_eval = ev.task_returns(spec.env, lambda p, o, tid, d, t: net.apply(p, o, tid, d), params, family,
                                 jax.random.PRNGKey(3), 8, per_task_params=False)
        return lanes, G_lanes, G_eval, ev.riccati_gains(spec.env, family)

    return run


@pytest.mark.parametrize("n_tasks", [1, 3])
def test_padded_family_gives_the_unpadded_returns(n_tasks):
    """Ghost tasks (weight 0) change nothing for the first N tasks: the training lanes, the
    lanes' returns, per-task evaluation, the oracle's gains, and (N=3) both BC losses on flat
    records. Every N of the sweep fixture is also checked end to end by its reports."""
    spec = scalar_linear(n_tasks=n_tasks, horizon=6)
    fam, n_max = spec.train, 4
    padded = sv.pad_family(fam, n_max)
    assert padded.n_tasks == n_max and float(jnp.sum(padded.weights)) == pytest.approx(1.0)
    assert np.all(np.asarray(padded.weights)[n_tasks:] == 0)
    policy = PolicyConfig(context="descriptor", context_hidden=(8,), head_hidden=(8,))
    net = policy.build(1, n_max)
    params = _policy_params(net, spec, jax.random.PRNGKey(0))
    run = _rollouts(spec, net, params)
    both = jax.jit(lambda a, b: (run(a), run(b)))
    (lanes, G_lanes, G_eval, K), (lanes_p, G_lanes_p, G_eval_p, K_p) = both(fam, padded)
    # The same computation per task and lane: equal up to float32 vectorization (<= 1 ulp-ish).
    assert np.array_equal(lanes, lanes_p)
    np.testing.assert_allclose(G_lanes_p, G_lanes, rtol=1e-6)
    np.testing.assert_allclose(G_eval_p[:n_tasks], G_eval, rtol=1e-6)
    np.testing.assert_allclose(K_p[:n_tasks], K, rtol=1e-6)

    if n_tasks == 1:
        return  # the BC part below compiles three trainers: once (N=3) is enough for the budget
    # BC: the flat padded records give the dense layout's generalist loss and each specialist's.
    counts = [2 + i for i in range(n_tasks)]
    policy_fn, gains, _ = ev.oracle_expert(spec, fam)
    obs, actions = bc.record_expert(spec.env, policy_fn, gains, fam, max(counts), jax.random.PRNGKey(4))
    demos = bc.demos_from_episodes(obs, actions, counts)
    flat = bc.flatten_demos(demos, sum(counts) * 6 + 7)  # 7 padding records
    cfg = bc.BCConfig(updates=1)
    init, update = make_flat_bc(cfg, spec.env, policy, n_max)
    gen = bc.make_bc(cfg, spec.env, policy, n_max)
    one = bc.make_bc(cfg, spec.env, policy, n_max, specialist=True)

    @jax.jit
    def losses(key):
        state = init(key, padded)
        _, m = update(state, padded, flat, sv.SweepValues.of(cfg))
        _, m_gen = gen.update(state.generalist, fam.replace(data=demos))
        spec_state = jax.tree.map(lambda x: x[:n_tasks], state.specialists)
        _, m_spec = jax.vmap(one.update)(spec_state, fam.replace(data=demos).singletons())
        return m, m_gen, m_spec

    m, m_gen, m_spec = losses(jax.random.PRNGKey(5))
    # float32 sums of <= 100 records in a different order: relative error well below 1e-5.
    np.testing.assert_allclose(m["generalist"]["loss"], m_gen["loss"], rtol=1e-5)
    np.testing.assert_allclose(m["specialists"]["loss"][:n_tasks], m_spec["loss"], rtol=1e-5)
    np.testing.assert_allclose(m["specialists"]["grad_norm"][:n_tasks], m_spec["grad_norm"], rtol=1e-4)
    assert np.all(np.asarray(m["specialists"]["loss"])[n_tasks:] == 0)  # ghosts see no record


# ----------------------------------------------------------------------------- the vmapped path


def test_sweep_takes_the_vmapped_path_and_says_so(finished_sweep):
    sweep_dir, summary, lines = finished_sweep
    assert summary["status"] == "finished"
    assert lines[0] == "vmapped path: 4 points in ONE compiled program (flat_bc, N padded to 3)"
    with open(os.path.join(sweep_dir, "sweep.json")) as f:
        plan = json.load(f)
    assert len(plan["groups"]) == 1 and plan["groups"][0]["kind"] == "flat_bc"
    for name in plan["groups"][0]["points"]:
        with open(os.path.join(sweep_dir, name, "report.json")) as f:
            rep = json.load(f)
        assert rep["status"] == "finished" and rep["sweep"]["path"] == "flat_bc"
        assert rep["timing"]["n_train_compiles"] == 1
        # Fixed total budget: n = 6 demonstrations whatever N, n_i = n / N.
        assert sum(rep["budget"]["demos_per_task"]) == 6
        assert rep["budget"]["demos_per_task"] == [6 // rep["n_tasks"]] * rep["n_tasks"]
        assert os.path.exists(os.path.join(sweep_dir, name, "report_heldout.json"))


def test_vmapped_point_equals_the_point_run_alone(finished_sweep, tmp_path, cache):
    """The point (N=3, seed=1) trained inside the sweep's program and by `train` alone."""
    sweep_dir, _, _ = finished_sweep
    name = "family.n_tasks=3,seed=1"
    points = sweep.make_points(sweep_dir, TINY + ["family.n_tasks=3", "seed=1", f"run.compilation_cache={cache}"])
    alone_dir = str(tmp_path / "alone")
    config = dict(points[0].config, run_dir=alone_dir)
    alone = train(validate(config), config, log=lambda *a: None)
    with open(os.path.join(sweep_dir, name, "report.json")) as f:
        inside = json.load(f)
    for pop in ("generalist", "specialists"):
        J_in = [t["J"] for t in inside["populations"][pop]["per_task"]]
        J_alone = [t["J"] for t in alone["populations"][pop]["per_task"]]
        # Same data, keys and updates; only float32 summation order differs (~1e-7 relative).
        np.testing.assert_allclose(J_in, J_alone, rtol=1e-5)
    _, s_in, step_in, _ = restore_run(os.path.join(sweep_dir, name))
    _, s_alone, step_alone, _ = restore_run(alone_dir)
    assert step_in == step_alone == 4
    # 4 Adam steps of lr 3e-3 each move a weight by up to ~1e-2; summation-order noise stays < 1e-5.
    for a, b in zip(jax.tree.leaves(s_in.generalist.params) + jax.tree.leaves(s_in.specialists.params),
                    jax.tree.leaves(s_alone.generalist.params) + jax.tree.leaves(s_alone.specialists.params)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5)


def test_sweep_resumes_without_redoing_finished_points(finished_sweep, tmp_path, cache):
    """The finished sweep grown by a seed: its 4 finished points are skipped (files untouched)
    and only the 2 new ones train, as one program. SIGTERM after that program's first chunk;
    the rerun resumes it from its checkpoint (update 2, not 0) and finishes it."""
    import shutil

    ref_dir, _, _ = finished_sweep
    args = TINY + ["family.n_tasks=1,3", "seed=0,1,2", f"run.compilation_cache={cache}"]
    sweep_dir = str(tmp_path / "grown")
    shutil.copytree(ref_dir, sweep_dir, ignore=shutil.ignore_patterns("_groups", "*.png", "sweep_*.json"))
    done = [n for n in os.listdir(ref_dir) if n.startswith("family.")]
    stamp = {n: os.stat(os.path.join(sweep_dir, n, "report.json")).st_mtime_ns for n in done}

    def stop_after_first_chunk(line):
        if "update 2/4" in line:
            os.kill(os.getpid(), signal.SIGTERM)

    first = sweep.run_sweep(sweep_dir, args, log=stop_after_first_chunk, report=False)
    assert first["status"] == "interrupted"
    new = ["family.n_tasks=1,seed=2", "family.n_tasks=3,seed=2"]
    assert not any(os.path.exists(os.path.join(sweep_dir, n, "report.json")) for n in new)
    lines = []
    second = sweep.run_sweep(sweep_dir, args, log=lines.append, report=False)
    assert second["status"] == "finished"
    assert "group 1/1: 4 point(s) already finished, skipped" in lines
    assert "group 1/1 (flat_bc): 2 point(s) to train" in lines
    assert any(x.startswith("resuming group") and x.endswith("from update 2") for x in lines)
    assert not any("update 2/4" in x for x in lines)  # the first chunk is not trained again
    assert stamp == {n: os.stat(os.path.join(sweep_dir, n, "report.json")).st_mtime_ns for n in done}
    for name in new:
        with open(os.path.join(sweep_dir, name, "report.json")) as f:
            assert json.load(f)["status"] == "finished"
        with open(os.path.join(sweep_dir, name, "metrics.jsonl")) as f:
            assert [json.loads(x)["step"] for x in f] == [2, 4]


def test_study_report_and_plots(finished_sweep):
    sweep_dir, _, _ = finished_sweep
    for name in ("sweep_report.json", "regret_vs_N.png", "regret_vs_n.png", "worst_vs_mean.png", "heldout_vs_param.png"):
        assert os.path.exists(os.path.join(sweep_dir, name)), name
    with open(os.path.join(sweep_dir, "sweep_report.json")) as f:
        study = json.load(f)
    assert study["n_points"] == 4 and {c["N"] for c in study["cells"]} == {1, 3}
    for p in study["points"]:
        assert p["n"] == 6 and p["n_per_task"] == 6 / p["N"] and p["d_specialist"] > 0
        for pop in ("generalist", "specialists"):
            assert set(p["populations"][pop]) >= {"mean", "worst", "q10", "regret"}
    assert {"Delta", "C", "points"} <= set(study["problem2"])
    regions = {t["region"] for h in study["heldout"] for t in h["tasks"]}
    assert regions == {"interpolation", "extrapolation"}


# ----------------------------------------------------------------------------- plan and fits (no compile)


def test_plan_splits_only_on_static_facts(tmp_path):
    base = ["experiment=sweep_scalar_bc", "family.horizon=6", "seed=0"]
    pts = sweep.make_points(str(tmp_path), base + ["family.n_tasks=2,4", "trainer.lr=0.001,0.003"])
    groups = sweep.plan(pts)
    assert len(groups) == 1 and groups[0].kind == "flat_bc" and groups[0].n_max == 4
    # A one-hot context's input width is N: one program per N, and the plan says why.
    pts = sweep.make_points(str(tmp_path), base + ["policy=one_hot", "family.n_tasks=2,4", "seed=0,1"])
    assert len(pts) == 4
    groups = sweep.plan(pts)
    assert [g.kind for g in groups] == ["vmap", "vmap"] and "n_tasks" in sweep.split_reasons(groups)
    # Data budgets 16x apart are not padded into one program.
    pts = sweep.make_points(str(tmp_path), base + ["family.n_tasks=2", "trainer.demos_total=4,64"])
    assert len(sweep.plan(pts)) == 2
    assert len(sweep.plan(pts, "sequential")) == 2 and sweep.plan(pts, "sequential")[0].kind == "single"
    with pytest.raises(ConfigError, match="trainer.demos_total"):
        sweep.plan(sweep.make_points(str(tmp_path), base + ["family.n_tasks=3", "trainer.demos_total=64"]))
    # Several embodiments: their points are vmapped like any others (numbers: the two tests at the end).
    pts = sweep.make_points(str(tmp_path), ["experiment=reacher_multi", "family.n_tasks=4", "seed=0,1"])
    assert [g.kind for g in sweep.plan(pts)] == ["vmap"]
    # ...but not flat BC, which has one specialist trainer and no action masks.
    pts = sweep.make_points(str(tmp_path), ["experiment=reacher_multi", "family.n_tasks=4", "trainer=bc",
                                            "policy=descriptor_mlp", "~trainer.window", "seed=0,1"])
    assert [g.kind for g in sweep.plan(pts)] == ["vmap"]


def test_grid_follows_hydra_order():
    assert sweep.expand_grid({"a": "1,2", "b": "x,y"}) == [("a=1", "b=x"), ("a=1", "b=y"), ("a=2", "b=x"), ("a=2", "b=y")]
    assert sweep.expand_grid({"a": "range(0,3)"}) == [("a=0",), ("a=1",), ("a=2",)]
    assert sweep.split_overrides(["x=1", "y=1,2"]) == (["x=1"], {"y": "1,2"})


def test_fits_recover_the_lessons_model():
    """Regrets generated exactly by R_spec = A_s + C sqrt(dN/n), R_gen = A_g + C sqrt(d/n):
    the joint fit returns A_s, A_g, C, and the condition predicts every winner."""
    d, C, A_s, A_g = 10.0, 0.3, 0.01, 0.05
    cells = []
    for N in (1, 2, 4, 8, 16, 32):
        for n in (100.0, 400.0):
            reg = {"specialists": A_s + C * np.sqrt(d * N / n), "generalist": A_g + C * np.sqrt(d / n)}
            cells.append({"N": N, "n": n, "d_specialist": d, **{p: {"regret": {"mean": v, "se": 1e-6}} for p, v in reg.items()}})
    q = sweep_report.problem2(cells)
    assert q["C"] == pytest.approx(C) and q["Delta"] == pytest.approx(A_g - A_s)
    assert q["agreement_rate"] == 1.0 and q["decided_points"] == len(cells)
    # Through the origin, pure sqrt data gives C back with R^2 = 1 and the power law's exponents.
    pure = [dict(c, specialists={"regret": {"mean": C * np.sqrt(d * c["N"] / c["n"])}},
                 generalist={"regret": {"mean": 2 * C * np.sqrt(d / c["n"])}}) for c in cells]
    fits = sweep_report.fit_scalings(pure)
    assert fits["specialists"]["C"] == pytest.approx(C) and fits["specialists"]["r2"] == pytest.approx(1.0)
    assert fits["generalist"]["C"] == pytest.approx(2 * C)
    assert fits["specialists"]["power_law"]["alpha_N"] == pytest.approx(0.5)
    assert fits["specialists"]["power_law"]["alpha_n"] == pytest.approx(-0.5)
    assert fits["generalist"]["power_law"]["alpha_N"] == pytest.approx(0.0, abs=1e-9)


def test_seed_stats_use_student_t():
    """The 95% half-width over k seeds is t_{0.975, k-1} * s / sqrt(k); the quantiles are
    checked against the printed table (4.303 for 2 dof, 2.042 for 30)."""
    seed_stats = sweep_report.seed_stats
    s = seed_stats([1.0, 2.0, 3.0])  # mean 2, std 1
    assert s["mean"] == 2.0 and s["std"] == pytest.approx(1.0)
    assert s["ci95"] == pytest.approx(4.303 / np.sqrt(3), rel=1e-4)
    x = np.arange(31.0)
    assert seed_stats(x)["ci95"] == pytest.approx(2.042 * x.std(ddof=1) / np.sqrt(31), rel=1e-3)
    assert seed_stats([5.0])["ci95"] == 0.0


# ----------------------------------------------------------------------------- several embodiments


from test_embodiment import setup  # noqa: E402,F401 (the fixture: a family of two embodiments)


def test_several_embodiments_vmap_over_points(setup):
    """A family of two embodiments (each group its own batch) in the point-vmapped evaluation
    program: two seeds' populations evaluated as one program give each seed's returns alone
    (training under the point vmap: `test_several_embodiments_sweep_end_to_end`, slow)."""
    import functools

    from gensp_jax.experiment.evaluation import _returns
    from gensp_jax.population import make_population
    from gensp_jax.train.base import policy_state
    from gensp_jax.train.diffrollout import DiffRolloutConfig, make_diffrollout

    env, family, _, _ = setup
    n, d = family.n_tasks, env.obs_dim
    policy = PolicyConfig(context="descriptor", head_hidden=(8,), context_dim=4, context_hidden=())
    gen = make_diffrollout(DiffRolloutConfig(), env, policy.build(d, n), 8)
    specs = tuple(make_diffrollout(DiffRolloutConfig(), m, policy.build(d, n, specialist=True), 4) for m in env.members)
    pop = make_population(gen, specs)
    keys = np.stack([np.asarray(jax.random.PRNGKey(s)) for s in (0, 1)])
    evaluate = functools.partial(_returns, gen.act, specs[0].act, None, None, env, "two_embodiments", "best_specialist",
                                 8)
    key = jax.random.PRNGKey(3)

    def one(k, fam):
        state = pop.init(k, fam)
        return evaluate(fam, fam, policy_state(state.generalist), policy_state(state.specialists), None, None, key)

    stacked, alone = jax.jit(lambda ks, fams: (jax.vmap(one)(ks, fams), [one(k, family) for k in ks]))(
        keys, sv.stack([family, family]))
    for i in range(2):  # the same computation per point; only float32 vectorization order may differ
        for a, b in zip(jax.tree.leaves(jax.tree.map(lambda x: x[i], stacked)), jax.tree.leaves(alone[i])):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    assert not np.allclose(stacked[0][0], stacked[0][1])  # the two seeds' generalists differ


@pytest.mark.slow
def test_several_embodiments_sweep_end_to_end(tmp_path):
    """gensp-sweep over two seeds of the 2-link + 3-link reacher family: one vmapped program,
    each point's report (per-arm means, held-out split) as the point trained alone gives it."""
    tiny = ["experiment=reacher_multi", "family.n_tasks=4", "family.n_heldout=2", "family.horizon=5",
            "family.frame_skip=1", "trainer.updates=2", "run.chunk_updates=2", "budget.episodes_per_task=2",
            "eval.episodes=4", "run.plots=false", "run.progress=false", "run.program_cache=null",
            "trainer=ppo", "trainer.minibatches=2", "~trainer.window"]  # PPO: the quicker compile
    sweep_dir = str(tmp_path / "multi")
    lines = []
    summary = sweep.run_sweep(sweep_dir, tiny + ["seed=0,1"], log=lines.append, report=False)
    assert summary["status"] == "finished" and lines[0] == "vmapped path: 2 points in ONE compiled program (vmap)"
    points = sweep.make_points(sweep_dir, tiny + ["seed=1"])
    config = dict(points[0].config, run_dir=str(tmp_path / "alone"))
    alone = train(validate(config), config, log=lambda *a: None)
    with open(os.path.join(sweep_dir, "seed=1", "report.json")) as f:
        inside = json.load(f)
    assert [e["tasks"] for e in inside["embodiments"]] == [[0, 1], [2, 3]]
    for pop in ("generalist", "specialists"):
        np.testing.assert_allclose([t["J"] for t in inside["populations"][pop]["per_task"]],
                                   [t["J"] for t in alone["populations"][pop]["per_task"]], rtol=1e-5)
    with open(os.path.join(sweep_dir, "seed=1", "report_heldout.json")) as f:
        assert [e["tasks"] for e in json.load(f)["embodiments"]] == [[0], [1]]
