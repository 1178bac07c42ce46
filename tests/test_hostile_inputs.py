"""Hostile and careless inputs, through the real console scripts where the exit status, stderr
and the files left behind are the point: one line on stderr, the documented exit status (2:
the invocation cannot go ahead; 3: non-finite; 128 + N: signal N), no traceback, and every
file of a run that was not to be touched byte-for-byte unchanged.

Bad values stop before any compile, so those cases cost only start-up. The kill, damage and
concurrency cases run the seed lab's family at tiny sizes.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import re
import shutil
import signal
import subprocess
import sys
import time

import pytest

from gensp_jax.experiment import cli
from gensp_jax.experiment.loop import count_compiles

BIN = os.path.dirname(sys.executable)  # the console scripts sit beside the interpreter
TINY = ["family.horizon=6", "trainer.updates=4", "run.chunk_updates=2", "run.checkpoint_every_chunks=1",
        "eval.episodes=16", "run.progress=false", "run.plots=false", "budget.episodes_per_task=4"]


@pytest.fixture(scope="module")
def caches(tmp_path_factory):
    d = tmp_path_factory.mktemp("caches")
    return [f"run.compilation_cache={d}/xla", f"run.program_cache={d}/programs"]


def script(name: str, *args, timeout: float = 300, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([os.path.join(BIN, name), *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, stdin=subprocess.DEVNULL, **kwargs)


def checksums(root) -> dict:
    out = {}
    for d, _, files in os.walk(root):
        for f in files:
            with open(os.path.join(d, f), "rb") as fh:
                out[os.path.relpath(os.path.join(d, f), root)] = hashlib.sha256(fh.read()).hexdigest()
    return out


def assert_one_line(proc, status: int, *needles: str) -> str:
    err = proc.stderr.strip()
    assert proc.returncode == status, (proc.returncode, proc.stdout[-2000:], err[-2000:])
    assert "Traceback" not in err and len(err.splitlines()) == 1 and err.startswith("error: "), err
    for needle in needles:
        assert needle in err, err
    return err


@pytest.fixture(scope="module")
def lab(tmp_path_factory, caches):
    """A finished tiny seed lab, trained by the console script (checkpoints at updates 2 and 4)."""
    run_dir = tmp_path_factory.mktemp("lab") / "run"
    proc = script("gensp-train", *TINY, *caches, f"run_dir={run_dir}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert sorted(os.listdir(run_dir / "checkpoints")) == ["2", "4"]
    return run_dir


def copy_run(lab, dest):
    shutil.copytree(lab, dest)
    return dest


# ----------------------------------------------------------------------------- bad values


BAD_VALUES = [
    (["family.lam=0"], "family.lam: must be > 0, got 0.0"),
    (["family.lam=-0.5"], "family.lam: must be > 0"),
    (["family.noise_std=-0.1"], "family.noise_std: must be >= 0"),
    (["family.x0_std=-1"], "family.x0_std: must be >= 0"),
    (["family.x0_std=0", "family.noise_std=0"], "family.x0_std: scalar_linear with x0_std = noise_std = 0"),
    (["family.a_min=1.2", "family.a_max=0.9"], "family.a_min: must be <= family.a_max"),
    (["family.b=nan"], "family.b: must be a finite number"),
    (["family.heldout_a=[]"], "family.heldout_a: must be a list of at least one task"),
    (["family.a_values=[]"], "family.a_values: must be a list of at least one task"),
    (["family=joint2", "family.heldout_index=3"], "family.heldout_index: must be a list of at least one task"),
    (["family=joint2", "family.r=0"], "family.r: must be > 0"),
    (["family=joint2", "family.dt=-0.05"], "family.dt: must be > 0"),
    (["trainer.unroll=0"], "trainer.unroll: must be >= 1, got 0"),
    (["trainer.unroll=-1"], "trainer.unroll: must be >= 1, got -1"),
    (["trainer.lr=nan"], "trainer.lr: must be a finite number"),
    (["trainer.lr=inf"], "trainer.lr: must be a finite number"),
    (["trainer.lr=-0.1"], "trainer.lr: must be > 0"),
    (["trainer.lr_final_fraction=1.5"], "trainer.lr_final_fraction: must be in [0, 1]"),
    (["trainer.max_grad_norm=0"], "trainer.max_grad_norm: must be > 0"),
    (["trainer=ppo", "trainer.gae_lambda=1.5"], "trainer.gae_lambda: must be in [0, 1]"),
    (["trainer=ppo", "trainer.clip_eps=0"], "trainer.clip_eps: must be > 0"),
    (["trainer=ppo", "trainer.value_stats_decay=1"], "trainer.value_stats_decay: must be in [0, 1)"),
    (["trainer=bc_rl", "trainer.bc_pretrain_updates=9"], "trainer.bc_pretrain_updates: must be <= trainer.updates"),
    (["trainer=bc", "trainer.demos_per_task=0"], "trainer.demos_per_task: must be a positive integer"),
    (["policy.context_dim=0"], "policy.context_dim: must be >= 1"),
    (["eval.episodes=1"], "eval.episodes: must be >= 2, got 1"),
    (["eval.episodes=2000000000"], "eval.episodes:", "GiB"),
    (["family.n_tasks=300000000"], "GiB"),
    (["budget.episodes_per_task=100000000"], "budget: one update of", "GiB"),
    (["policy=null"], "policy: a run needs one; allowed:"),
    (["trainer=null"], "trainer: a run needs one; allowed:"),
    (["+seeed=1"], "seeed: unknown key; allowed: name, seed"),
    (["family.a_values=[1,2"], "error: "),
    (["family=pendulum", "family.mass=[null,1]"], "family.mass[0]: must be a number, got None"),
    (["family.a_values=[null,1.0]"], "family.a_values[0]: must be a number, got None"),
    (["family.a_values=[abc]"], "family.a_values[0]: must be a number, got 'abc'"),
    (["family=pendulum", "family.seed=-1"], "family.seed: must be in [0,"),
    (["run.compilation_cache=123"], "run.compilation_cache: must be a path or null, got 123"),
    (["seed=18446744073709551616"], "seed: must be an integer in [0, 2**63)"),
    (["eval.seed=18446744073709551616"], "eval.seed: must fit in 64 bits"),
    (["trainer=bc", "trainer.data_seed=-1"], "trainer.data_seed: must be in [0,"),
]


@pytest.mark.parametrize("case", BAD_VALUES, ids=lambda case: " ".join(case[0]))
def test_bad_values_stop_before_any_compile(case, tmp_path, capsys, monkeypatch):
    overrides, *needles = case
    run_dir = tmp_path / "new" / "run"
    monkeypatch.setattr(sys, "argv", ["gensp-train"] + TINY + overrides + [f"run_dir={run_dir}"])
    with count_compiles() as compiles, pytest.raises(SystemExit) as exit_info:
        cli.train_main()
    err = capsys.readouterr().err.strip()
    assert exit_info.value.code == 2 and len(err.splitlines()) == 1, err
    assert all(n in err for n in needles), err
    assert compiles[0] == 0 and not os.path.exists(tmp_path / "new")


def test_console_script_bad_value_is_one_line(tmp_path):
    assert_one_line(script("gensp-train", "family.lam=0", f"run_dir={tmp_path}/r"), 2, "family.lam: must be > 0")
    assert not os.path.exists(tmp_path / "r")


# ----------------------------------------------------------------------------- paths


def test_unusable_paths_are_one_line(lab, tmp_path):
    before = checksums(lab)
    a_file = tmp_path / "a_file"
    a_file.write_text("not a directory")
    long_name = tmp_path / ("x" * 300)
    cases = [
        (("gensp-train", f"run_dir={a_file}"), ["run_dir:", "is a file"]),
        (("gensp-train", f"run_dir={a_file}/run"), ["run_dir:", "which is a file"]),
        (("gensp-train", f"run_dir={long_name}"), ["run_dir:", "bytes long"]),
        (("gensp-eval", a_file), ["run_dir:", "not a directory"]),
        (("gensp-eval", tmp_path), ["run_dir:", "holds no run"]),
        (("gensp-eval", lab, "--episodes", "2000000000"), ["--episodes:", "GiB"]),
        (("gensp-eval", lab, "--episodes", "1"), ["--episodes: must be an integer >= 2"]),
        (("gensp-compare", lab, "--out", a_file), ["--out:", "is a file"]),
    ]
    cases += [(("gensp-eval",), ["gensp-eval: the following arguments are required: run_dir"]),
              (("gensp-eval", lab, "--episodes", "abc"), ["gensp-eval: argument --episodes: invalid int value"]),
              (("gensp-compare", lab, "--seed", "-1"), ["--seed: must be an integer >= 0"]),
              (("gensp-export", lab, "--opset", "abc"), ["gensp-export: argument --opset: invalid int value"]),
              (("gensp-sweep", "--bogus"), ["gensp-sweep: unrecognized arguments: --bogus"]),
              (("gensp-sweep-report",), ["gensp-sweep-report: the following arguments are required"])]
    bad_yaml = tmp_path / "bad.yaml"
    bad_yaml.write_text("thresholds: [1, 2\n  : :\n")
    cases.append((("gensp-compare", lab, "--deploy-config", bad_yaml), ["--deploy-config:", "not valid YAML"]))
    for args, needles in cases:
        assert_one_line(script(*args), 2, *needles)
    assert checksums(lab) == before
    assert sorted(os.listdir(tmp_path)) == ["a_file", "bad.yaml"]


def test_damaged_run_directories_are_one_line(lab, tmp_path, caches):
    """A config.json nested 10^5 deep, a `.lock` planted as a link to a path outside the run, and
    a run whose config.json is gone while its checkpoints stay: one line each, nothing created
    outside the run, nothing of the run rewritten."""
    deep = copy_run(lab, tmp_path / "deep")
    (deep / "config.json").write_text("[" * 100000 + "]" * 100000)
    assert_one_line(script("gensp-eval", deep), 2, "config.json is not valid JSON")
    linked = copy_run(lab, tmp_path / "linked")
    os.remove(linked / ".lock")
    os.symlink(tmp_path / "planted_by_lock", linked / ".lock")
    assert_one_line(script("gensp-eval", linked), 2, ".lock cannot be the lock file")
    assert not os.path.lexists(tmp_path / "planted_by_lock")
    orphan = copy_run(lab, tmp_path / "orphan")
    os.remove(orphan / "config.json")
    before = checksums(orphan)
    assert_one_line(script("gensp-train", *TINY, *caches, f"run_dir={orphan}"), 2, "holds checkpoints but no config.json")
    assert checksums(orphan) == before


def test_a_hostile_demos_file_is_refused(tmp_path):
    """`trainer.dataset` is data: records must index tasks in [0, N) and hold finite numbers."""
    import numpy as np

    from gensp_jax.errors import ConfigError
    from gensp_jax.train.bc import DEMOS_FORMAT, DEMOS_VERSION, load_demos

    meta = json.dumps({"format": DEMOS_FORMAT, "version": DEMOS_VERSION, "n_tasks": 2})
    good = dict(robot=np.zeros(3, np.int32), task=np.array([0, 1, 1], np.int32), record=np.array([0, 0, 1], np.int32),
                obs=np.zeros((3, 1), np.float32), action=np.zeros((3, 1), np.float32), meta=np.array(meta))
    for name, change, needle in (("oob", {"task": np.array([0, 1, 7], np.int32)}, "task indices must be in [0, 2)"),
                                 ("nan", {"obs": np.full((3, 1), np.nan, np.float32)}, "obs are not all finite"),
                                 ("nometa", {"meta": np.array("[1]")}, "is not a gensp_jax.demos")):
        path = tmp_path / f"{name}.npz"
        np.savez(path, **{**good, **change})
        with pytest.raises(ConfigError, match=re.escape(needle)):
            load_demos(str(path), 2)
    np.savez(tmp_path / "good.npz", **good)
    demos, _ = load_demos(str(tmp_path / "good.npz"), 2)
    assert demos.mask.tolist() == [[1.0, 0.0], [1.0, 1.0]]


def _read_only(path):
    """A command prefix that sees `path` read-only (a private mount namespace), or None."""
    probe = subprocess.run(["unshare", "-m", "sh", "-c", f"mount --bind {path} {path} && "
                            f"mount -o remount,bind,ro {path} && ! touch {path}/.probe"],
                           capture_output=True, timeout=30)
    if probe.returncode != 0:
        return None
    return lambda cmd: ["unshare", "-m", "sh", "-c", f"mount --bind {path} {path} && mount -o remount,bind,ro "
                        f"{path} && exec \"$@\"", "sh", *map(str, cmd)]


def test_read_only_run_is_refused_before_work(lab, tmp_path, caches):
    run = copy_run(lab, tmp_path / "ro")
    before = checksums(run)
    wrap = _read_only(run)
    if wrap is None:
        pytest.skip("no private read-only mount here")
    run_cmd = lambda *args: subprocess.run(wrap([os.path.join(BIN, args[0]), *args[1:]]), capture_output=True,
                                           text=True, timeout=300)
    assert_one_line(run_cmd("gensp-eval", run), 2, "cannot write report_train.json", "Read-only file system")
    assert_one_line(run_cmd("gensp-train", *TINY, *caches, f"run_dir={run}"), 2, "run_dir: cannot create files in",
                    "Read-only file system")
    assert checksums(run) == before


# ----------------------------------------------------------------------------- code in run dirs


def _payload(marker):
    class Payload:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    return pickle.dumps(Payload())


def test_crafted_run_dir_runs_no_code(lab, tmp_path):
    """A downloaded run whose config points `run.program_cache` (and the compilation cache) at
    a directory of pickle payloads: gensp-eval, gensp-compare and TaskPolicy.load never open it."""
    run = copy_run(lab, tmp_path / "crafted")
    planted = tmp_path / "planted"
    planted.mkdir()
    marker = tmp_path / "payload_ran"
    for name in ("a.tree", "b.tree", "c.json", "d.bin"):
        (planted / name).write_bytes(_payload(marker))
    with open(run / "config.json") as f:
        config = json.load(f)
    config["run"].update(program_cache=str(planted), compilation_cache=str(planted), progress=True)
    with open(run / "config.json", "w") as f:
        json.dump(config, f)
    before = checksums(planted)
    assert script("gensp-eval", run).returncode == 0
    assert script("gensp-compare", run, "--no-plots").returncode == 0
    from gensp_jax.deploy import TaskPolicy

    TaskPolicy.load(str(run), "generalist")
    assert not marker.exists() and checksums(planted) == before


def test_planted_program_cache_entries_never_run(lab, tmp_path, caches):
    """The user's own program cache (a copy of the one the lab was trained with) with every
    entry's structure swapped for a payload: rerunning the lab reads those entries, runs no
    code, and finishes."""
    cache = tmp_path / "programs"
    shutil.copytree(caches[1].partition("=")[2], cache)
    run = copy_run(lab, tmp_path / "run")
    os.remove(run / "report.json")
    marker = tmp_path / "payload_ran"
    entries = [p[:-len(".bin")] for p in os.listdir(cache) if p.endswith(".bin")]
    assert entries
    for base in entries:
        (cache / f"{base}.tree").write_bytes(_payload(marker))  # where the pickled format kept it
        (cache / f"{base}.json").write_text(json.dumps({"tree": ["posix:system", f"touch {marker}", []],
                                                        "leaves": []}))
    proc = script("gensp-train", *TINY, caches[0], f"run.program_cache={cache}", f"run_dir={run}")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert not marker.exists() and os.path.exists(run / "report.json")


# ----------------------------------------------------------------------------- one writer


def _holder(run_dir):
    """A live process holding `run_dir`'s lock until killed."""
    code = ("import sys, time; from gensp_jax.experiment.rundir import RunLock; "
            "RunLock(sys.argv[1]).acquire(); print('held', flush=True); time.sleep(600)")
    proc = subprocess.Popen([sys.executable, "-c", code, str(run_dir)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_live_writer_refuses_others_and_a_stale_lock_is_taken_over(lab, tmp_path, caches):
    run = copy_run(lab, tmp_path / "held")
    holder = _holder(run)
    try:
        before = checksums(run)
        for args in (("gensp-train", *TINY, *caches, f"run_dir={run}"), ("gensp-eval", run),
                     ("gensp-compare", run, "--no-plots")):
            assert_one_line(script(*args), 2, f"in use by process {holder.pid} (")
        assert checksums(run) == before
    finally:
        holder.kill()
        holder.wait()
    proc = script("gensp-eval", run)  # the holder is gone: its lock file is stale
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert os.path.exists(run / "report_train.json")


def test_two_trainings_of_one_new_run_dir(tmp_path, caches):
    """A second `gensp-train` of a new run directory that a first one holds (held still with
    SIGSTOP, so the race is decided) is refused, and the first then finishes as if alone."""
    run = tmp_path / "run"
    args = [os.path.join(BIN, "gensp-train"), *TINY, *caches, f"run_dir={run}"]
    first = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    from gensp_jax.experiment.rundir import lock_holder

    while time.time() < deadline and first.poll() is None:
        if (run / ".lock").exists() and lock_holder(str(run / ".lock")).startswith(f"process {first.pid} "):
            break
        time.sleep(0.01)
    first.send_signal(signal.SIGSTOP)
    try:
        second = subprocess.run(args, capture_output=True, text=True, timeout=300)
    finally:
        first.send_signal(signal.SIGCONT)
    _, err = first.communicate(timeout=300)
    assert first.returncode == 0, err[-2000:]
    assert_one_line(second, 2, f"in use by process {first.pid}")
    assert [json.loads(line)["step"] for line in open(run / "metrics.jsonl")] == [2, 4]
    assert json.load(open(run / "report.json"))["step"] == 4


# ----------------------------------------------------------------------------- kills and damage


def test_kill_mid_run_and_a_torn_metrics_line_resume_to_the_uninterrupted_report(tmp_path, caches):
    args = ["family.horizon=6", "trainer.updates=300", "run.chunk_updates=2", "run.checkpoint_every_chunks=5",
            "eval.episodes=64", "run.progress=false", "run.plots=false", "budget.episodes_per_task=4", *caches]
    killed, whole = tmp_path / "killed", tmp_path / "whole"
    proc = subprocess.Popen([os.path.join(BIN, "gensp-train"), *args, f"run_dir={killed}"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        ckpts = os.listdir(killed / "checkpoints") if (killed / "checkpoints").exists() else []
        if any(c.isdigit() and int(c) >= 20 for c in ckpts):
            break
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    with open(killed / "metrics.jsonl", "a") as f:
        f.write('{"step": 9999, "generalist": {"lo')  # a write cut short by the kill
    resumed = script("gensp-train", *args, f"run_dir={killed}")
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert script("gensp-train", *args, f"run_dir={whole}").returncode == 0
    strip = lambda d: {k: v for k, v in json.load(open(d / "report.json")).items() if k not in ("timing", "provenance")}
    assert strip(killed) == strip(whole)
    assert [json.loads(line)["step"] for line in open(killed / "metrics.jsonl")] == list(range(2, 301, 2))


def _damage_newest(run):
    """Empty the newest step's directory (a crash between mkdir and the first write)."""
    newest = run / "checkpoints" / "4"
    for entry in os.listdir(newest):
        path = newest / entry
        shutil.rmtree(path) if path.is_dir() else os.remove(path)


def test_damaged_newest_checkpoint_falls_back(lab, tmp_path, caches):
    run = copy_run(lab, tmp_path / "damaged")
    _damage_newest(run)
    os.remove(run / "report.json")
    evaluated = script("gensp-eval", run)
    assert evaluated.returncode == 0, evaluated.stderr[-2000:]
    warning = [line for line in evaluated.stderr.splitlines() if "checkpoint 4" in line]
    assert len(warning) == 1 and "cannot be restored" in warning[0]
    assert json.load(open(run / "report_train.json"))["step"] == 2
    resumed = script("gensp-train", *TINY, *caches, f"run_dir={run}")
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert json.load(open(run / "report.json"))["step"] == 4
    assert os.listdir(run / "damaged_checkpoints") == ["4"]  # moved aside, not deleted
    for step in ("2", "4"):
        _damage_newest_step = run / "checkpoints" / step
        for entry in os.listdir(_damage_newest_step):
            path = _damage_newest_step / entry
            shutil.rmtree(path) if path.is_dir() else os.remove(path)
    assert_one_line(script("gensp-eval", run), 2, "checkpoint:", "restores")


# ----------------------------------------------------------------------------- signals, N=1, non-finite


def test_sigint_during_the_final_evaluation(tmp_path, caches, capsys, monkeypatch):
    from gensp_jax.experiment import evaluation

    real = evaluation.evaluate_populations

    def interrupted(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGINT)
        return real(*args, **kwargs)

    run_dir = tmp_path / "run"
    monkeypatch.setattr(sys, "argv", ["gensp-train", *TINY, *caches, f"run_dir={run_dir}"])
    monkeypatch.setattr(evaluation, "evaluate_populations", interrupted)
    with pytest.raises(SystemExit) as exit_info:
        cli.train_main()
    assert exit_info.value.code == 128 + signal.SIGINT
    assert "during the final evaluation" in capsys.readouterr().out
    assert not (run_dir / "report.json").exists() and (run_dir / "checkpoints" / "4").exists()
    monkeypatch.setattr(evaluation, "evaluate_populations", real)
    cli.train_main()
    assert json.load(open(run_dir / "report.json"))["step"] == 4


def test_one_task_with_the_default_task_id_policy(tmp_path, caches, monkeypatch):
    """N=1 (where a sweep over N starts): flax's one-row embedding, and the whole report finite."""
    monkeypatch.setattr(sys, "argv", ["gensp-train", *TINY, *caches, "family.n_tasks=1", f"run_dir={tmp_path}/r"])
    cli.train_main()
    report = json.load(open(tmp_path / "r" / "report.json"))
    assert report["n_tasks"] == 1 and len(report["populations"]["generalist"]["per_task"]) == 1
    assert report["populations"]["generalist"]["regret_rel"] < 0.5


def test_divergence_is_caught_at_its_chunk(tmp_path, capsys, monkeypatch):
    """Checkpoints every 100 chunks: the first chunk's non-finite state is still caught at that
    chunk (update 2), before its metrics row is written."""
    run_dir = tmp_path / "nan"
    monkeypatch.setattr(sys, "argv", ["gensp-train", "family.a_values=[0.9,1e30]", "trainer.updates=20",
                                      "run.chunk_updates=2", "run.checkpoint_every_chunks=100",
                                      "trainer.max_consecutive_nonfinite=0", "family.horizon=4",
                                      "budget.episodes_per_task=2", "run.progress=false", "run.plots=false",
                                      f"run_dir={run_dir}"])
    with pytest.raises(SystemExit) as exit_info:
        cli.train_main()
    err = capsys.readouterr().err.strip()
    assert exit_info.value.code == 3 and len(err.splitlines()) == 1
    assert "non-finite values at update 2 in: generalist, specialist 1" in err, err
    assert (run_dir / "metrics.jsonl").read_text() == ""


def test_a_report_with_nan_is_never_written(tmp_path):
    from gensp_jax.errors import NonFiniteState
    from gensp_jax.experiment.evaluation import write_report

    with pytest.raises(NonFiniteState, match="populations.generalist.mean"):
        write_report(str(tmp_path), "report.json", {"populations": {"generalist": {"mean": float("nan")}},
                                                     "timing": {"train_s": float("inf")}})
    assert os.listdir(tmp_path) == []


def test_memory_bound_of_every_shipped_family():
    """The size check traces one lane's state of every family (for several embodiments, each
    member's): positive, and no family's env is left unchecked."""
    from gensp_jax.experiment.memory import lane_state_bytes
    from gensp_jax.tasks import FAMILIES

    for name in ("scalar_linear", "joint2", "bandit", "reacher_multi"):
        spec = FAMILIES[name](n_tasks=4)
        assert lane_state_bytes(spec.env, spec.train) > 0, name
