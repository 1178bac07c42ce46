"""The experiment layer end to end: configs, CLI, run directory, resume, bad input, compiles.

Runs use tiny sizes (horizon 5-8, a few updates, few eval episodes): what is checked is
structure and exactness (resume equals uninterrupted to the bit, one compile), not learning.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import pytest

from gensp_jax.configs import config_groups
from gensp_jax.experiment import cli
from gensp_jax.experiment.config import ConfigError, validate
from gensp_jax.experiment.build import build
from gensp_jax.experiment.loop import count_compiles
from gensp_jax.experiment.run import evaluate_run, train

TINY_NO_HORIZON = ["trainer.updates=4", "run.chunk_updates=2", "run.checkpoint_every_chunks=1",
        "eval.episodes=16", "run.progress=false", "run.plots=false", "budget.episodes_per_task=4"]
TINY = ["family.horizon=6"] + TINY_NO_HORIZON


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory):
    return str(tmp_path_factory.mktemp("xla_cache"))


def compose(overrides, run_dir, cache_dir):
    overrides = list(overrides) + [f"run_dir={run_dir}", f"run.compilation_cache={cache_dir}"]
    if not any(o.startswith("run.program_cache=") for o in overrides):  # this session's programs
        overrides.append(f"run.program_cache={cache_dir}_programs")
    cfg = cli.compose(overrides)
    from omegaconf import OmegaConf

    config = OmegaConf.to_container(cfg, resolve=True)
    return validate(config), config


def run_inprocess(overrides, run_dir, cache_dir):
    exp_cfg, config = compose(overrides, run_dir, cache_dir)
    return train(exp_cfg, config, log=lambda *a: None)


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory, cache_dir):
    run_dir = str(tmp_path_factory.mktemp("runs") / "lab")
    report = run_inprocess(TINY + ["run.plots=true"], run_dir, cache_dir)
    return run_dir, report


def snapshot(run_dir):
    out = {}
    for root, _, files in os.walk(run_dir):
        for f in files:
            p = os.path.join(root, f)
            with open(p, "rb") as fh:
                out[p] = fh.read()
    return out


def test_run_directory_and_report_schema(finished_run):
    run_dir, report = finished_run
    for name in ("config.json", "metrics.jsonl", "report.json", "learning_curves.png", "per_task_train.png"):
        assert os.path.exists(os.path.join(run_dir, name)), name
    with open(os.path.join(run_dir, "report.json")) as f:
        saved = json.load(f)
    assert saved["family"] == "scalar_linear" and saved["n_tasks"] == 5 and saved["oracle"] == "lqr"
    assert len(saved["oracle_J"]) == 5
    for pop in ("generalist", "specialists"):
        p = saved["populations"][pop]
        assert [t["task"] for t in p["per_task"]] == list(range(5))
        assert set(p) >= {"per_task", "mean", "worst", "q10", "regret", "regret_rel"}
        assert p["worst"] <= p["q10"] <= p["mean"] + 1e-12
        # regret = J*_spec - J(pi) by definition, and J* is optimal over all policies.
        assert p["regret"] == pytest.approx(saved["oracle_mean"] - p["mean"])
    d = saved["decomposition"]
    # Problem 1: the two terms add up to the generalist's regret exactly.
    assert d["optimization_error_specialists"] + d["generalist_vs_specialists"] == pytest.approx(
        saved["populations"]["generalist"]["regret"], abs=1e-9)
    assert set(saved["timing"]) >= {"compile_s", "train_s", "total_s", "env_steps"}
    # env steps: updates x (N e + N e) episodes x horizon.
    assert saved["timing"]["env_steps"] == 4 * (5 * 4 + 5 * 4) * 6
    rows = [json.loads(line) for line in open(os.path.join(run_dir, "metrics.jsonl"))]
    assert [r["step"] for r in rows] == [2, 4]
    assert os.listdir(os.path.join(run_dir, "checkpoints"))


def test_one_compile_per_run(finished_run):
    assert finished_run[1]["timing"]["n_train_compiles"] == 1


def test_program_cache_rerun_equals_traced_run(finished_run, tmp_path, cache_dir):
    """A rerun that reads its traced programs from the cache (`finished_run` stored them; plots
    and progress are host-side, not part of the key) reports what a traced run does."""
    first = json.load(open(os.path.join(finished_run[0], "report.json")))
    hit = run_inprocess(TINY, str(tmp_path / "hit"), cache_dir)
    traced = run_inprocess(TINY + ["run.program_cache=null"], str(tmp_path / "traced"), cache_dir)
    assert [r["timing"]["program_cache"] for r in (hit, traced)] == ["hit", "off"]
    assert first["timing"]["program_cache"] in ("miss", "hit")
    for r in (first, hit, traced):
        del r["timing"], r["provenance"]
    assert hit == traced and first == traced


def test_compile_counter_sees_recompiles():
    f = jax.jit(lambda x: x * 2)
    x3, x4 = jnp.ones(3), jnp.ones(4)
    with count_compiles() as n:
        f(x3)
        f(x3)
        f(x4)
    assert n[0] == 2


def test_eval_cli_heldout(finished_run, capsys):
    run_dir, _ = finished_run
    cli.eval_main([run_dir, "--split", "heldout", "--episodes", "8"])
    assert "heldout split" in capsys.readouterr().out
    with open(os.path.join(run_dir, "report_heldout.json")) as f:
        rep = json.load(f)
    assert rep["split"] == "heldout" and rep["n_tasks"] == 6 and rep["eval_episodes_per_task"] == 8
    a = [t["a"] for t in rep["tasks"]]
    assert min(a) < 0.8 and max(a) > 1.1  # extrapolation on both sides
    assert [t["nearest_train_task"] for t in rep["tasks"]][-1] == 4


def test_eval_restores_same_numbers(finished_run):
    run_dir, report = finished_run
    again = evaluate_run(run_dir, "train")
    for pop in ("generalist", "specialists"):
        assert again["populations"][pop]["mean"] == pytest.approx(report["populations"][pop]["mean"], abs=1e-6)


# PPO's options off their defaults, on segments of episodes: run, then resumed mid-episode, by
# `test_ppo_segments_resume_mid_episode_equals_uninterrupted`.
PPO_SEGMENTS = ["trainer=ppo", "trainer.share_encoder=true", "trainer.log_std=state_dependent", "trainer.tanh=true",
                "trainer.normalize_obs=true", "trainer.minibatches=2", "policy=multihead", "policy.linear_skip=true",
                "trainer.unroll_length=2"]


@pytest.mark.parametrize("overrides", [  # experiment=seed_lab, the default, is `finished_run`
    ["experiment=joint_lqr"],
    # The other policy files: test_every_policy_config_acts (multihead in PPO_SEGMENTS).
    ["policy=film", "budget.mode=matched_total", "budget.episodes_per_update=10", "trainer.task_sampling=random",
     "trainer.lr_schedule=constant"],
    ["experiment=seed_lab_ppo", "trainer.minibatches=2"],   # trainer=ppo's own keys at their defaults (descriptor policy, linear skip)
    ["trainer=bc", "trainer.demos_per_task=[1,2,3,4,5]"],
    ["trainer=bc_rl", "trainer.minibatches=2", "trainer.demos_per_task=2", "trainer.bc_pretrain_updates=2"],
    ["experiment=bandit", "trainer.minibatches=1"],
])
def test_every_config_runs(overrides, tmp_path, cache_dir):
    tiny = TINY_NO_HORIZON if "experiment=bandit" in overrides else TINY
    report = run_inprocess(overrides + tiny, str(tmp_path / "run"), cache_dir)
    for pop in ("generalist", "specialists"):
        assert jnp.isfinite(report["populations"][pop]["mean"])
    assert report["timing"]["n_train_compiles"] == 1
    assert report["timing"]["program_cache"] in ("miss", "hit")  # every trainer's chunk exports


def test_bc_from_trained_specialists(finished_run, tmp_path, cache_dir):
    """trainer.expert_run: the demonstrations are the finished run's specialists playing their
    own tasks, so every recorded action is that specialist's deterministic action on its obs."""
    import numpy as np

    from gensp_jax.experiment.build import restore_run
    from gensp_jax.train.bc import load_demos

    expert_dir, _ = finished_run
    run_dir = str(tmp_path / "bc")
    report = run_inprocess(TINY + ["trainer=bc", "trainer.demos_per_task=2", f"trainer.expert_run={expert_dir}"],
                           run_dir, cache_dir)
    demos, meta = load_demos(os.path.join(run_dir, "demos.npz"))
    assert meta["expert"].startswith("specialists of") and report["budget"]["demos_per_task"] == [2] * 5
    exp, state, _, _ = restore_run(expert_dir)
    for i in range(5):
        one = jax.tree.map(lambda p: p[i], state.specialists)
        want = exp.specialist.act(one, demos.obs[i],
                                  np.zeros(demos.obs.shape[1], np.int32), exp.train_family.descriptor[i])
        np.testing.assert_allclose(demos.action[i], want, rtol=1e-5, atol=1e-6)


def test_bc_expert_run_must_match_the_family(finished_run, tmp_path, capsys, monkeypatch):
    expert_dir, _ = finished_run
    run_dir = str(tmp_path / "bc")
    args = TINY + ["trainer=bc", "family.n_tasks=3", f"trainer.expert_run={expert_dir}", f"run_dir={run_dir}"]
    monkeypatch.setattr(sys, "argv", ["gensp-train"] + args)
    with pytest.raises(SystemExit) as e:
        cli.train_main()
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: trainer.expert_run:") and "N=5" in err[0]


def test_config_groups_cover_all_files():
    groups = config_groups()
    assert set(groups) == {"family", "policy", "trainer", "experiment", "logger"}
    assert groups["logger"] == ["jsonl", "tensorboard", "wandb"]
    assert {"seed_lab", "joint_lqr"} <= set(groups["experiment"])


@pytest.mark.parametrize("name", config_groups()["experiment"])
def test_every_experiment_config_validates(name, tmp_path):
    """Every experiment file composes into a valid config (the physics ones train in the slow
    tests and docs/results.md; the linear ones also run in test_every_config_runs)."""
    exp_cfg, config = compose([f"experiment={name}"], str(tmp_path / "run"), str(tmp_path / "cache"))
    assert exp_cfg.name == name == config["name"]


def test_another_trainers_keys_are_named_with_the_fix(tmp_path):
    """An experiment written for PPO under trainer=diffrollout: every PPO key named at once, and
    dropping them as the message says gives a valid config."""
    with pytest.raises(ConfigError) as e:
        compose(["experiment=reacher_depth", "trainer=diffrollout"], str(tmp_path / "a"), str(tmp_path / "c"))
    assert e.value.field == "trainer.minibatches"
    drop = [w for w in (w.strip("()") for w in e.value.message.split()) if w.startswith("~trainer.")]
    assert drop == ["~trainer.minibatches", "~trainer.init_log_std", "~trainer.share_encoder"]
    exp_cfg, _ = compose(["experiment=reacher_depth", "trainer=diffrollout"] + drop,
                         str(tmp_path / "b"), str(tmp_path / "c"))
    assert exp_cfg.trainer_name == "diffrollout"


@pytest.mark.parametrize("name", cli.config_groups()["policy"])
def test_every_policy_config_acts(name, tmp_path):
    """Every policy file composes into the PolicyConfig it says, whose generalist and specialist
    nets act on the lab's family with finite actions of the declared shape, the generalist's
    depending on the task exactly when it has a context (PolicyNet's combinations themselves
    are in test_policies.py)."""
    import numpy as np
    import yaml

    exp_cfg, _ = compose([f"policy={name}"], str(tmp_path / "run"), str(tmp_path / "cache"))
    with open(os.path.join(cli.CONFIG_DIR, "policy", f"{name}.yaml")) as f:
        declared = yaml.safe_load(f)
    pol = exp_cfg.policy
    assert {k: getattr(pol, k) for k in declared} == {k: tuple(v) if isinstance(v, list) else v
                                                      for k, v in declared.items()}
    n, obs_dim, act_dim = 5, 1, 1  # the lab's scalar joints
    obs = np.ones((n, obs_dim), np.float32)
    tid, desc = np.arange(n, dtype=np.int32), np.linspace(-1, 1, n, dtype=np.float32)[:, None]
    if pol.encoder == "cnn" or pol.context == "instruction":  # they read a family's image / sentences
        from gensp_jax.errors import ConfigError
        from gensp_jax.tasks import family_builder, scalar_linear
        from gensp_jax.tasks.instructions import with_instruction_context

        with pytest.raises(ConfigError):
            pol.bind(scalar_linear(n_tasks=n))
        spec = family_builder("reacher_depth")(n_tasks=n, n_heldout=2)
        spec = with_instruction_context(spec) if pol.context == "instruction" else spec
        pol = pol.bind(spec)
        obs_dim, act_dim = spec.env.obs_dim, spec.env.act_dim
        obs = np.repeat(np.random.default_rng(0).uniform(size=(1, obs_dim)).astype(np.float32), n, axis=0)
        desc = np.asarray(spec.train.descriptor[:n])
    for specialist in (False, True):
        net = pol.build(act_dim, n, specialist=specialist)
        params = jax.jit(net.init)(jax.random.PRNGKey(0), obs[0], tid[0], desc[0])
        params = jax.tree.map(lambda x: x + 0.1, params)  # zero-initialized parts active
        act = np.asarray(jax.jit(jax.vmap(net.apply, (None, 0, 0, 0)))(params, obs, tid, desc))
        assert act.shape == (n, act_dim) and np.isfinite(act).all()
        varies = not np.allclose(act, act[0])
        assert varies == (not specialist and (pol.context != "none" or pol.head == "multihead")), (specialist, act)


BAD = [
    (["family=foo"], "family: unknown 'foo'; allowed: bandit, cartpole, hopper, joint2, mjcf, pendulum, playground, python, reacher, reacher_depth, reacher_multi, scalar_linear"),
    (["policy=nope"], "policy: unknown 'nope'"),
    (["trainer=nope"], "trainer: unknown 'nope'"),
    (["family.n_tasks=0"], "family.n_tasks: must be a positive integer"),
    (["family.horizon=0"], "family.horizon: must be a positive integer"),
    (["budget.mode=matched_total", "budget.episodes_per_update=7"], "budget.episodes_per_update: 7 does not divide"),
    (["trainer.name=sgd"], "trainer.name: unknown 'sgd'; allowed: diffrollout, ppo, bc, bc_rl"),
    (["policy.context=text"], "policy.context: unknown 'text'"),
    (["trainer.lr=fast"], "trainer.lr: must be a number"),
    (["family.mass=1"], "family.mass: unknown key"),
    (["run.program_cache_max_mb=0"], "run.program_cache_max_mb: must be a positive integer"),
    (["trainer=ppo", "trainer.unroll_length=4"], "trainer.unroll_length: 4 must be 0 (whole episodes) or divide "
                                                  "the horizon 6"),
    (["trainer=ppo", "trainer.unroll_length=-2"], "trainer.unroll_length: must be >= 0, got -2"),
    (["family.n_tasks=3"], "run_dir:"),  # the finished run was N=5: a mismatched run is refused
]


@pytest.mark.parametrize("overrides,message", BAD)
def test_bad_input_one_line_no_damage(overrides, message, finished_run, capsys, monkeypatch):
    run_dir, _ = finished_run
    before = snapshot(run_dir)
    monkeypatch.setattr(sys, "argv", ["gensp-train"] + TINY + overrides + [f"run_dir={run_dir}"])
    with pytest.raises(SystemExit) as exit_info:
        cli.train_main()
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err, err
    assert snapshot(run_dir) == before


def test_discrete_family_needs_a_sampling_trainer(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["gensp-train", "family=bandit", "trainer=diffrollout", f"run_dir={tmp_path}/b"])
    with pytest.raises(SystemExit) as exit_info:
        cli.train_main()
    assert exit_info.value.code == 2
    assert "trainer.name: diffrollout backpropagates through the dynamics" in capsys.readouterr().err
    assert not os.path.exists(tmp_path / "b" / "config.json")


def test_family_builder_errors_are_config_errors(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["gensp-train", "family=bandit", "trainer=ppo", "family.reward_tables=[[1,0]]",
                                      f"run_dir={tmp_path}/b"])
    with pytest.raises(SystemExit) as exit_info:
        cli.train_main()
    assert exit_info.value.code == 2
    assert "family.reward_tables: shape (1, 2), expected (2, 2)" in capsys.readouterr().err


def test_bad_input_subprocess_has_no_traceback(tmp_path):
    proc = subprocess.run([sys.executable, "-c", "from gensp_jax.experiment.cli import train_main; train_main()",
                           "family.n_tasks=-1", f"run_dir={tmp_path}/x"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and proc.stderr.strip().count("\n") == 0
    assert not os.path.exists(tmp_path / "x" / "config.json")


def test_missing_checkpoint_is_a_clear_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.eval_main([str(tmp_path)])
    assert exit_info.value.code == 2
    assert "run_dir:" in capsys.readouterr().err


def test_validate_rejects_without_building():
    with pytest.raises(ConfigError, match="run.chunk_updates"):
        validate({"family": {"name": "scalar_linear"}, "policy": {}, "trainer": {"name": "diffrollout", "updates": 10},
                  "budget": {"mode": "matched_per_task", "episodes_per_task": 2}, "run": {"chunk_updates": 3},
                  "run_dir": "x"})


def _train_cmd(run_dir, cache_dir, updates):
    return [sys.executable, "-c", "from gensp_jax.experiment.cli import train_main; train_main()",
            "family.horizon=8", f"trainer.updates={updates}", "run.chunk_updates=10",
            "run.checkpoint_every_chunks=1000", "eval.episodes=64", "run.progress=false", "run.plots=false",
            "budget.episodes_per_task=8", f"run.compilation_cache={cache_dir}", f"run_dir={run_dir}"]


def test_sigterm_checkpoints_and_resume_equals_uninterrupted(tmp_path, cache_dir):
    updates = 3000
    stopped, straight = tmp_path / "stopped", tmp_path / "straight"
    proc = subprocess.Popen(_train_cmd(stopped, cache_dir, updates), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    metrics = stopped / "metrics.jsonl"
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        if metrics.exists() and len(metrics.read_text().splitlines()) >= 2:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=240)
    assert proc.returncode == 128 + signal.SIGTERM, out
    assert "checkpointed update" in out
    steps = [int(s) for s in os.listdir(stopped / "checkpoints")]
    assert steps and max(steps) < updates and not (stopped / "report.json").exists()

    resumed = subprocess.run(_train_cmd(stopped, cache_dir, updates), capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert f"resuming {stopped} from update {max(steps)}" in resumed.stdout
    full = subprocess.run(_train_cmd(straight, cache_dir, updates), capture_output=True, text=True, timeout=300)
    assert full.returncode == 0, full.stderr
    a = json.loads((stopped / "report.json").read_text())
    b = json.loads((straight / "report.json").read_text())
    for pop in ("generalist", "specialists"):
        assert a["populations"][pop]["per_task"] == b["populations"][pop]["per_task"]
    rows = [json.loads(line) for line in metrics.read_text().splitlines()]
    assert [r["step"] for r in rows] == list(range(10, updates + 1, 10))


def test_ppo_segments_resume_mid_episode_equals_uninterrupted(tmp_path, cache_dir):
    """PPO with `unroll_length`: the lanes' env states are checkpointed with the rest, so a run
    resumed mid-episode (update 2 of 4: step 4 of 6) ends as the uninterrupted run, to the bit."""
    over = PPO_SEGMENTS + TINY
    run_dir = tmp_path / "run"
    straight = run_inprocess(over, str(run_dir), cache_dir)
    assert straight["budget"]["env_steps_total"] == 4 * 2 * 5 * 4 * 2  # updates x lanes x steps
    assert straight["timing"]["n_train_compiles"] == 1
    assert sorted(int(s) for s in os.listdir(run_dir / "checkpoints")) == [2, 4]
    shutil.rmtree(run_dir / "checkpoints" / "4")
    os.remove(run_dir / "report.json")
    lines = []
    resumed = train(*compose(over, str(run_dir), cache_dir), log=lambda *a: lines.append(" ".join(map(str, a))))
    assert f"resuming {run_dir} from update 2" in lines
    assert resumed["timing"]["program_cache"] == "hit"  # the same program, from the program cache
    for pop in ("generalist", "specialists"):
        assert jnp.isfinite(straight["populations"][pop]["mean"])
        assert resumed["populations"][pop]["per_task"] == straight["populations"][pop]["per_task"]


@pytest.mark.parametrize("overrides", [[], PPO_SEGMENTS,
                                       ["trainer=bc_rl", "trainer.minibatches=2", "trainer.demos_per_task=2"]],
                         ids=["diffrollout", "ppo", "bc_rl"])
def test_initial_state_is_strongly_typed_as_a_restored_one(overrides, tmp_path, cache_dir):
    """Every leaf of a run's initial state is strongly typed, as orbax restores a checkpoint:
    otherwise a resumed run is another jit signature (PPO's obs statistics' `std_eps` and its
    episodes' `last_return` were weak) and traces its chunk again. Tracing only, no compile."""
    exp_cfg, _ = compose(overrides + TINY, str(tmp_path / "run"), cache_dir)
    weak = [jax.tree_util.keystr(p) for p, x in jax.tree_util.tree_leaves_with_path(build(exp_cfg).abstract_state())
            if x.weak_type]
    assert weak == []


def test_nonfinite_state_is_named_and_never_checkpointed(tmp_path, capsys, monkeypatch):
    """An overflowing task (a = 1e30): that specialist and the generalist (which trains on every
    task) go non-finite once skip_nonfinite gives up; the run stops with one line, exit 3,
    and no checkpoint of the bad state exists."""
    run_dir = tmp_path / "nan"
    monkeypatch.setattr(sys, "argv", ["gensp-train", "family.a_values=[0.9,1e30]", "trainer.updates=40",
                                      "run.chunk_updates=20", "trainer.max_consecutive_nonfinite=2",
                                      "family.horizon=4", "budget.episodes_per_task=2", "run.progress=false",
                                      f"run_dir={run_dir}"])
    with pytest.raises(SystemExit) as exit_info:
        cli.train_main()
    assert exit_info.value.code == 3
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "generalist" in err and "specialist 1" in err and "specialist 0" not in err
    assert not os.path.exists(run_dir / "checkpoints") or not os.listdir(run_dir / "checkpoints")


def test_a_users_config_directory_joins_the_search_path(tmp_path, monkeypatch, cache_dir):
    """`hydra.searchpath=[file://DIR]`: an experiment of the user's own (in DIR/experiment/) is a
    known option, composes over the package's groups and trains."""
    (tmp_path / "mine" / "experiment").mkdir(parents=True)
    (tmp_path / "mine" / "experiment" / "three_tasks.yaml").write_text(
        "# @package _global_\nname: three_tasks\nfamily:\n  n_tasks: 3\n")
    run_dir = tmp_path / "run"
    monkeypatch.setattr(sys, "argv", ["gensp-train", f"hydra.searchpath=[file://{tmp_path / 'mine'}]",
                                      "experiment=three_tasks", *TINY, f"run.compilation_cache={cache_dir}",
                                      f"run_dir={run_dir}"])
    cli.train_main()
    report = json.load(open(run_dir / "report.json"))
    assert report["n_tasks"] == 3 and json.load(open(run_dir / "config.json"))["name"] == "three_tasks"
    assert "three_tasks" in cli.config_groups(cli.search_dirs([f"hydra.searchpath=[{tmp_path / 'mine'}]"]))["experiment"]
