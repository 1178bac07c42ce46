"""The researcher's daily loop: flat metrics rows, TensorBoard and W&B loggers (resume
included), provenance in every report, and the notebook API (`gensp_jax.train` / `load`).

Tiny sizes: structure and exact identities are checked, not learning.
"""

from __future__ import annotations

import glob
import json
import os
import shutil
import struct
import subprocess
import sys

import numpy as np
import pytest

import gensp_jax
from gensp_jax.deploy.task_policy import TaskPolicy
from gensp_jax.errors import ConfigError
from gensp_jax.experiment.config import validate
from gensp_jax.experiment.loggers import check_loggers
from gensp_jax.experiment.provenance import REPORT_VERSION
from gensp_jax.experiment.run import evaluate_run
from gensp_jax.experiment.rundir import flat_row, read_metrics

TINY = ["family.horizon=6", "trainer.updates=4", "run.chunk_updates=2", "run.checkpoint_every_chunks=1",
        "eval.episodes=16", "run.progress=false", "run.plots=false", "budget.episodes_per_task=4"]
QUIET = dict(log=lambda *a: None)


@pytest.fixture(scope="module")
def caches(tmp_path_factory):
    d = tmp_path_factory.mktemp("caches")
    return [f"run.compilation_cache={d}/xla", f"run.program_cache={d}/programs"]


@pytest.fixture(scope="module")
def lab(tmp_path_factory, caches):
    """The seed lab, tiny, with TensorBoard: (run_dir, Result)."""
    run_dir = str(tmp_path_factory.mktemp("lab") / "run")
    return run_dir, gensp_jax.train(TINY + caches + ["logger=tensorboard"], run_dir=run_dir, **QUIET)


# ----------------------------------------------------------------------------- metrics rows


def test_metrics_rows_are_flat_with_steps_time_and_regret(lab):
    run_dir, result = lab
    report, rows = result.report, read_metrics(run_dir)
    n = report["n_tasks"]
    assert [r["step"] for r in rows] == [2, 4]
    per_update = report["budget"]["env_steps_total"] // report["budget"]["updates"]
    assert [r["env_steps"] for r in rows] == [2 * per_update, 4 * per_update]
    assert 0 < rows[0]["wall_s"] < rows[1]["wall_s"] and all(r["updates_per_s"] > 0 for r in rows)
    J = np.asarray(report["oracle_J"])  # the exact Riccati values of the training tasks
    for row in rows:
        assert all(not isinstance(v, dict) for v in row.values())
        for pop in ("generalist", "specialists"):
            ret = np.array([row[f"{pop}/task_{i}/return"] for i in range(n)])
            np.testing.assert_allclose([row[f"{pop}/task_{i}/regret"] for i in range(n)], J - ret, rtol=1e-12)
            assert row[f"{pop}/regret"] == pytest.approx(float(np.mean(J - ret)), rel=1e-9)  # uniform rho
            # Stratified lanes: every task has the same number, so the batch mean is the mean of the
            # per-task means (float32 sums in a different order).
            assert row[f"{pop}/mean_return"] == pytest.approx(float(np.mean(ret)), rel=1e-5)
        assert row["specialists/nonfinite"] == sum(row[f"specialists/task_{i}/nonfinite"] for i in range(n))


def test_rows_of_old_runs_are_read_flat():
    old = {"step": 2, "generalist": {"loss": 1.0, "mean_return": -1.0, "nonfinite": 0},
           "specialists": {"loss": 2.0, "per_task_return": [-1.5, -2.5], "nonfinite": [0, 1]}}
    assert flat_row(old) == {"step": 2, "generalist/loss": 1.0, "generalist/mean_return": -1.0,
                             "generalist/nonfinite": 0, "specialists/loss": 2.0, "specialists/task_0/return": -1.5,
                             "specialists/task_1/return": -2.5, "specialists/task_0/nonfinite": 0,
                             "specialists/task_1/nonfinite": 1, "specialists/nonfinite": 1}
    assert flat_row(flat_row(old)) == flat_row(old)


def test_pure_bc_rows_have_no_returns(tmp_path, caches):
    result = gensp_jax.train(TINY + caches + ["trainer=bc", "trainer.updates=4"], run_dir=str(tmp_path / "bc"), **QUIET)
    assert not any(k.endswith(("return", "regret")) for r in result.metrics for k in r)
    assert all(r["generalist/loss"] > 0 for r in result.metrics)


# ----------------------------------------------------------------------------- TensorBoard


def tf_events(path: str):
    """The `Event` protos of one TFRecord event file (8-byte length, 4-byte CRC, data, 4-byte CRC)."""
    from tensorboardX.proto import event_pb2

    out = []
    with open(path, "rb") as f:
        while header := f.read(8):
            (length,) = struct.unpack("<Q", header)
            f.read(4)
            event = event_pb2.Event()
            event.ParseFromString(f.read(length))
            f.read(4)
            out.append(event)
    return out


def tensorboard_scalars(logdir: str) -> dict:
    """{tag: {step: value}} as TensorBoard shows it: files in name order, a session's
    `SessionLog.START` at step S dropping what earlier files hold at steps >= S (purge)."""
    from tensorboardX.proto import event_pb2

    out: dict = {}
    for path in sorted(glob.glob(os.path.join(logdir, "events.out.tfevents.*"))):
        for e in tf_events(path):
            if e.HasField("session_log") and e.session_log.status == event_pb2.SessionLog.START:
                for series in out.values():
                    for s in [s for s in series if s >= e.step]:
                        del series[s]
            for v in e.summary.value:
                out.setdefault(v.tag, {})[e.step] = v.simple_value
    return out


def test_tensorboard_holds_every_row_and_is_purged_on_resume(lab, tmp_path, caches):
    run_dir, result = lab
    resumed = str(tmp_path / "resumed")
    shutil.copytree(run_dir, resumed)
    shutil.rmtree(os.path.join(resumed, "checkpoints", "4"))  # as if killed after update 3
    os.remove(os.path.join(resumed, "report.json"))
    with open(os.path.join(resumed, "metrics.jsonl"), "a") as f:  # a row the killed session wrote late
        f.write(json.dumps({"step": 5, "generalist/loss": 123.0}) + "\n")
    again = gensp_jax.train(TINY + caches + ["logger=tensorboard"], run_dir=resumed, **QUIET)
    assert again.report["populations"]["generalist"]["per_task"] == result.report["populations"]["generalist"]["per_task"]
    rows = read_metrics(resumed)  # update 2's row from the first session, 4's from the second
    assert rows[0] == read_metrics(run_dir)[0] and rows[1]["wall_s"] > rows[0]["wall_s"]
    for d in (run_dir, resumed):
        rows = read_metrics(d)
        assert [r["step"] for r in rows] == [2, 4]
        tb = tensorboard_scalars(os.path.join(d, "tensorboard"))
        n = result.report["n_tasks"]
        declared = {"env_steps", "wall_s", "updates_per_s", "generalist/regret", "specialists/mean_return",
                    *(f"generalist/task_{i}/return" for i in range(n))}
        assert declared <= set(tb)
        for key in set(rows[0]) - {"step"}:
            assert tb[key] == {r["step"]: pytest.approx(r[key], rel=1e-6) for r in rows}, key
    assert len(glob.glob(os.path.join(resumed, "tensorboard", "events.*"))) == 2  # one file a session


# ----------------------------------------------------------------------------- W&B


def test_wandb_offline_logs_every_row_and_resumes_the_same_run(tmp_path, caches, monkeypatch):
    pytest.importorskip("wandb")
    import wandb.sdk.wandb_run

    logged = []
    real_log = wandb.sdk.wandb_run.Run.log

    def spy(self, data, step=None, **kw):
        logged.append((self.id, step, dict(data)))
        return real_log(self, data, step=step, **kw)

    monkeypatch.setattr(wandb.sdk.wandb_run.Run, "log", spy)
    monkeypatch.setenv("WANDB_SILENT", "true")
    run_dir = tmp_path / "run"
    over = TINY + caches + ["logger=wandb", "logger.wandb.mode=offline"]
    result = gensp_jax.train(over, run_dir=str(run_dir), **QUIET)
    run_id = (run_dir / "wandb_run_id").read_text().strip()
    assert [(i, s) for i, s, _ in logged] == [(run_id, 2), (run_id, 4)]
    assert logged[1][2]["generalist/task_0/return"] == pytest.approx(result.metrics[1]["generalist/task_0/return"])
    assert glob.glob(str(run_dir / "wandb" / f"offline-run-*-{run_id}" / f"run-{run_id}.wandb"))
    shutil.rmtree(run_dir / "checkpoints" / "4")
    os.remove(run_dir / "report.json")
    gensp_jax.train(over, run_dir=str(run_dir), **QUIET)
    assert [(i, s) for i, s, _ in logged[2:]] == [(run_id, 4)]  # the same W&B run continues


def test_logger_config_errors_are_one_line(monkeypatch):
    config = gensp_jax.compose(["run_dir=/tmp/unused"])
    with pytest.raises(ConfigError, match=r"^logger\.mlflow: unknown logger; allowed: jsonl, tensorboard, wandb$"):
        validate({**config, "logger": {"mlflow": {}}})
    with pytest.raises(ConfigError, match=r"^logger\.wandb\.mode: unknown 'cloud'; allowed: online, offline, disabled$"):
        validate({**config, "logger": {"wandb": {"mode": "cloud"}}})
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "wandb" else real(name, *a))
    cfg = validate({**config, "logger": {"wandb": {}}})  # a stored config is data: it imports nothing
    with pytest.raises(ConfigError, match=r'^logger\.wandb: needs Weights & Biases: pip install -e "\.\[wandb\]"$'):
        check_loggers(cfg)


# ----------------------------------------------------------------------------- provenance


def test_every_report_carries_format_and_provenance(lab):
    run_dir, result = lab
    evaluate_run(run_dir, "heldout", 8)
    for name in ("report.json", "report_heldout.json"):
        with open(os.path.join(run_dir, name)) as f:
            report = json.load(f)
        assert (report["format"], report["version"]) == ("gensp_jax.report", REPORT_VERSION)
        p = report["provenance"]
        assert p["package_version"] == gensp_jax.__version__ != "0+unknown"  # installed (the README's install)
        assert set(p["versions"]) >= {"python", "jax", "jaxlib", "flax", "optax", "mujoco", "mujoco-mjx"}
        assert all(isinstance(v, str) for v in p["versions"].values())
        assert p["backend"] == "cpu" and p["device_kind"] and p["command"]
        assert p["git_commit"] is None or len(p["git_commit"]) == 40
    assert result.report["provenance"]["overrides"][:len(TINY)] == TINY


# ----------------------------------------------------------------------------- notebook API


def test_result_in_memory_is_the_run_directory(lab):
    run_dir, result = lab
    loaded = gensp_jax.load(run_dir)
    assert loaded.step == result.step == 4 and loaded.report == result.report
    assert loaded.metrics == result.metrics == read_metrics(run_dir)
    obs = np.linspace(-1, 1, 6, dtype=np.float32).reshape(6, 1)
    deployed = TaskPolicy.load(run_dir, "specialists")
    for task in range(result.report["n_tasks"]):
        np.testing.assert_array_equal(result.specialists.act(obs, task), deployed.act(obs, task))
        np.testing.assert_array_equal(result.generalist.act(obs[0], task), loaded.generalist.act(obs[0], task))
    fresh = result.evaluate("train")  # the same evaluation program, seed and episodes: the same numbers
    for pop in ("generalist", "specialists"):
        assert fresh["populations"][pop]["per_task"] == result.report["populations"][pop]["per_task"]
    steps, regret = result.curve("generalist/regret")
    assert list(steps) == [r["env_steps"] for r in result.metrics] and np.isfinite(regret).all()
    assert set(result.params) == {"generalist", "specialists"} and result.dr_generalist is None
    with pytest.raises(KeyError, match="not a metrics column"):
        result.curve("generalist/nope")


@pytest.mark.parametrize("trainer", ["ppo", pytest.param("bc_rl", marks=pytest.mark.slow)])
def test_train_returns_a_result_for_every_trainer(trainer, tmp_path, caches):
    """diffrollout (the lab fixture) and bc (above) are the others; bc_rl is PPO's learner with
    BC's term (in -m slow)."""
    result = gensp_jax.train(TINY + caches + [f"trainer={trainer}", "trainer.updates=4"],
                             run_dir=str(tmp_path / trainer), **QUIET)
    assert result.report["status"] == "finished" and result.report["trainer"] == trainer
    assert np.asarray(result.generalist.act(np.zeros(1, np.float32), 0)).shape == (1,)


def test_train_takes_a_mapping_or_a_composed_config_and_refuses_bad_input(tmp_path, caches):
    config = gensp_jax.compose(TINY + caches + [f"run_dir={tmp_path / 'a'}"])
    config["seed"] = 3
    assert gensp_jax.train(config, **QUIET).config["seed"] == 3
    typed = {"seed": 3, "family.horizon": 6, "trainer.updates": 4, "run.chunk_updates": 2,
             "run.checkpoint_every_chunks": 1, "eval.episodes": 16, "run.progress": False, "run.plots": False,
             "budget.episodes_per_task": 4, **dict(o.split("=", 1) for o in caches)}
    result = gensp_jax.train(typed, run_dir=str(tmp_path / "b"), **QUIET)
    assert result.report["populations"] == gensp_jax.load(str(tmp_path / "a")).report["populations"]
    with pytest.raises(ConfigError, match="^family: unknown 'nope'"):
        gensp_jax.train(["family=nope"], run_dir=str(tmp_path / "c"))
    with pytest.raises(ConfigError, match="^trainer.nope: unknown key"):
        gensp_jax.train(["trainer.nope=1"], run_dir=str(tmp_path / "c"))
    assert not (tmp_path / "c").exists()


@pytest.mark.slow  # ~90-120 s on 2 cores, most of it compiling the MJX pendulum's backpropagation
def test_quickstart_example_runs(tmp_path):
    """`examples/quickstart.py` as a script at 2% of its sizes: the seed lab, its regret plot
    and an MJX family's video, all written. (The default suite runs the README's notebook
    block, the same API on the seed lab.)"""
    from gensp_jax.experiment.render import frame_count

    env = {**os.environ, "QUICKSTART_SCALE": "0.02", "QUICKSTART_OUT": str(tmp_path), "MUJOCO_GL": "egl",
           "HOME": str(tmp_path / "home")}  # the default caches of a fresh machine, not this one's
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    proc = subprocess.run([sys.executable, os.path.join(root, "examples", "quickstart.py")], env=env, cwd=tmp_path,
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "generalist  mean J" in proc.stdout and (tmp_path / "seed_lab_regret.png").stat().st_size > 0
    import imageio_ffmpeg

    reader = imageio_ffmpeg.read_frames(str(tmp_path / "pendulum.mp4"))
    meta = next(reader)
    frames = np.stack([np.frombuffer(f, np.uint8) for f in reader]).astype(np.float32)
    horizon = gensp_jax.load(str(tmp_path / "pendulum")).experiment.spec.env.horizon
    assert len(frames) == frame_count(1, horizon) and meta["size"] == (4 * 240, 240)
    assert np.abs(frames[-1] - frames[0]).max() > 100  # the pendulums moved (not a still background)


def test_mapping_values_are_written_in_hydras_grammar():
    from hydra.core.override_parser.overrides_parser import OverridesParser

    from gensp_jax.api import overrides_of

    values = {"run_dir": "runs/a,b", "name": "it's", "x": "a\\", "y": "x\\'y", "s": "6", "n": 6, "f": 0.5,
              "inf": float("inf"), "b": False, "z": None, "l": [1, "x"], "d": {"a": 1, "b": [2.5]}}
    parsed = OverridesParser.create().parse_overrides(overrides_of(values))
    assert {o.key_or_group: o.value() for o in parsed} == values
    assert gensp_jax.compose(overrides_of({"experiment": "joint_lqr", "run_dir": "/tmp/x"}))["family"]["name"] == "joint2"
