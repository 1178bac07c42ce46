"""gensp-render: videos of a trained MJX run (frame count, size, fps), the linear families' plot,
the returns shown equal to the evaluation's, and bad input refused with one line, nothing written.

Two tiny runs through the real entry point (`run.train`): an MJX pendulum trained by behaviour
cloning on a small recorded dataset (its training program has no physics in it, so the run
compiles only the evaluation's rollouts), and the lab's linear family by differentiable
rollouts with the domain-randomization generalist beside the two populations.
"""

from __future__ import annotations

import json
import os
import shutil
import sys

import numpy as np
import pytest

from gensp_jax.experiment import render
from gensp_jax.experiment.build import restore_run
from gensp_jax.experiment.cli import compose
from gensp_jax.experiment.config import validate
from gensp_jax.experiment.run import train
from gensp_jax.train import bc

HORIZON = 6
COMMON = ["trainer.updates=2", "run.chunk_updates=2", "budget.episodes_per_task=2", "eval.episodes=2",
          "run.progress=false", "run.plots=false", "run.program_cache=null", "run.compilation_cache=null",
          f"family.horizon={HORIZON}", "family.n_tasks=2"]


@pytest.fixture(autouse=True)
def offscreen_gl(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "egl")


def train_run(run_dir: str, overrides: list[str]) -> dict:
    from omegaconf import OmegaConf

    config = OmegaConf.to_container(compose(overrides + COMMON + [f"run_dir={run_dir}"]), resolve=True)
    return train(validate(config), config, log=lambda *a: None)


@pytest.fixture(scope="module")
def xla_cache(tmp_path_factory):
    return str(tmp_path_factory.mktemp("render_xla"))


@pytest.fixture(scope="module")
def pendulum_run(tmp_path_factory):
    """A pendulum run (N = 2, H = 6, one physics step per env step: 100 fps) cloned from 8
    random records per task."""
    root = tmp_path_factory.mktemp("pendulum")
    rng = np.random.default_rng(0)
    demos = bc.Demos(obs=rng.normal(size=(2, 8, 3)).astype(np.float32),
                     action=rng.normal(size=(2, 8, 1)).astype(np.float32), mask=np.ones((2, 8), np.float32))
    dataset = str(root / "demos.npz")
    bc.save_demos(dataset, demos, {"family": "pendulum", "n_tasks": 2, "obs_dim": 3, "act_dim": 1,
                                   "horizon": HORIZON, "demos_per_task": [1, 1], "expert": "random"})
    run_dir = str(root / "run")
    report = train_run(run_dir, ["experiment=pendulum", "trainer=bc", "~trainer.window", f"trainer.dataset={dataset}",
                                 "family.frame_skip=1", "family.n_heldout=2"])
    return run_dir, report


@pytest.fixture(scope="module")
def linear_run(tmp_path_factory):
    run_dir = str(tmp_path_factory.mktemp("linear") / "run")
    return run_dir, train_run(run_dir, ["experiment=seed_lab", "populations.dr_generalist=true"])


def read_mp4(path: str):
    """(frames `[F, H, W, 3]`, fps) through imageio-ffmpeg's own ffmpeg binary."""
    import imageio_ffmpeg

    reader = imageio_ffmpeg.read_frames(path)
    meta = next(reader)
    w, h = meta["size"]
    frames = np.stack([np.frombuffer(f, np.uint8).reshape(h, w, 3) for f in reader])
    return frames, meta["fps"]


def files_under(path: str) -> dict[str, bytes | None]:
    """Every directory (None) and file (its bytes) under `path`."""
    out = {}
    for root, dirs, names in os.walk(path):
        out.update({os.path.join(root, d): None for d in dirs})
        for n in names:
            with open(os.path.join(root, n), "rb") as f:
                out[os.path.join(root, n)] = f.read()
    return out


def test_mp4_has_a_frame_per_state_and_a_tile_per_task(pendulum_run, xla_cache, capsys):
    """Default output RUN_DIR/videos/generalist.mp4: K (H + 1) frames (each episode's reset state,
    then one per step) at the env's control rate, tasks side by side at --width x --height."""
    run_dir, _ = pendulum_run
    render.main([run_dir, "--tasks", "0,1", "--episodes", "2", "--width", "64", "--height", "48",
                 "--compilation-cache", xla_cache])
    path = os.path.join(run_dir, "videos", "generalist.mp4")
    assert capsys.readouterr().out.strip() == f"wrote {os.path.abspath(path)}"
    frames, fps = read_mp4(path)
    assert frames.shape == (render.frame_count(2, HORIZON), 48, 2 * 64, 3) == (14, 48, 128, 3)
    assert fps == pytest.approx(100.0)  # 1 / (timestep 0.01 s x frame_skip 1)
    assert not any(n.endswith(".tmp.mp4") for n in os.listdir(os.path.dirname(path)))


def test_gif_stacks_populations_on_heldout_tasks(pendulum_run, xla_cache, tmp_path):
    from PIL import Image

    run_dir, _ = pendulum_run
    out = str(tmp_path / "clips" / "both.gif")
    render.main([run_dir, "--population", "generalist,specialists", "--split", "heldout", "--episodes", "2",
                 "--width", "120", "--height", "120", "--out", out, "--compilation-cache", xla_cache])
    with Image.open(out) as gif:  # a gif merges identical frames: the captioned step counter tells them apart
        assert gif.n_frames == render.frame_count(2, HORIZON)
        assert gif.size == (2 * 120, 2 * 120)  # two held-out tasks across, two populations down
        gif.seek(gif.n_frames - 1)
        assert gif.info["duration"] == 10  # ms: 100 fps


def test_returns_shown_are_the_evaluations(pendulum_run, xla_cache):
    """The discounted returns of the played episodes are the ones the run's own evaluation
    averaged (report.json: the mean of eval.episodes = 2 episodes per task, same keys), and the
    overlay's running return ends at them; render_frames needs no file and no mediapy."""
    run_dir, report = pendulum_run
    exp, state, step, _ = restore_run(run_dir)
    assert step == 2
    video = render.render_frames(exp, state, ("generalist", "specialists"), (0, 1), episodes=2, width=32, height=32)
    assert video.frames.shape == (render.frame_count(2, HORIZON), 2 * 32, 2 * 32, 3)
    assert video.frames.dtype == np.uint8 and video.fps == pytest.approx(100.0)
    for p, name in enumerate(("generalist", "specialists")):
        J = [t["J"] for t in report["populations"][name]["per_task"]]
        np.testing.assert_allclose(video.playback.returns[p].mean(-1), J, rtol=1e-5, atol=1e-5)
        for traj, G in zip(video.playback.trajectories[p], video.playback.returns[p]):
            np.testing.assert_allclose(np.asarray(traj.running_return())[:, -1], G, rtol=1e-6)
            assert traj.obs.shape == (2, HORIZON, 3) and traj.states.qpos.shape == (2, HORIZON + 1, 1)


def test_task_models_carry_the_tasks_physics(pendulum_run):
    """Each task's host MjModel has the task's mass, damping and centre of mass, and its rod is
    drawn at the task's length (stretched about the new centre of mass)."""
    run_dir, _ = pendulum_run
    exp, _ = render.load_experiment(run_dir)
    view = render.physics_view(exp.spec.env)
    family = exp.spec.train
    models = render.task_models(view, family.params)
    pole = 1
    for i, model in enumerate(models):
        task = family[i]
        assert model.body_mass[pole] == pytest.approx(float(task.mass))
        assert model.dof_damping[0] == pytest.approx(float(task.damping))
        np.testing.assert_allclose(model.body_ipos[pole], [0, 0, 0.5 * float(task.length)], rtol=1e-6)
        np.testing.assert_allclose(model.geom_pos[0], model.body_ipos[pole], rtol=1e-6)
        assert 2 * model.geom_size[0, 1] == pytest.approx(float(task.length), rel=1e-6)
    assert view.mj_model.body_mass[pole] == 1.0  # the shared model is untouched


def test_reacher_models_place_links_and_target():
    """A reacher task's host model hangs each link at the previous one's end, its rods and tip at
    the task's lengths, and its target is the marker; reacher_multi has a view per arm."""
    from gensp_jax.tasks import reacher, reacher_multi

    spec = reacher(n_tasks=2, n_links=2)
    view = render.physics_view(spec.env)
    for i, model in enumerate(render.task_models(view, spec.train.params)):
        task = spec.train[i]
        l0, l1 = (float(x) for x in task.lengths)
        np.testing.assert_allclose(model.body_pos[2], [l0, 0, 0], rtol=1e-6)  # link1 at link0's end
        np.testing.assert_allclose(model.site_pos[0], [l1, 0, 0], rtol=1e-6)  # the tip
        np.testing.assert_allclose(2 * model.geom_size[:, 1], [l0, l1], rtol=1e-6)
        np.testing.assert_allclose(view.markers(task), [[*np.asarray(task.target), 0.0]], rtol=1e-6)
    views = render.family_views(reacher_multi(n_tasks=4).env)
    assert [v.mj_model.njnt for v in views] == [2, 3]


def test_linear_run_plots_against_riccati(linear_run, xla_cache):
    """A linear family gets a PNG of state and action trajectories; the Riccati policy plays the
    same episodes as the evaluation's paired optimal policy: J* + mean(G - G_opt) is the report's
    control-variate estimate for each population, the domain-randomization generalist included."""
    run_dir, report = linear_run
    render.main([run_dir, "--population", "generalist,dr_generalist", "--episodes", "2",
                 "--compilation-cache", xla_cache])
    path = os.path.join(run_dir, "videos", "generalist-dr_generalist.png")
    with open(path, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    exp, state, _, _ = restore_run(run_dir)
    fig, playback, optimal = render.render_linear(exp, state, ("generalist", "specialists", "dr_generalist"),
                                                  (0, 1), episodes=2)
    assert len(fig.axes) == 2 * 2  # x and u for each task
    G_opt = optimal.returns[0]
    for p, name in enumerate(playback.populations):
        J = [t["J"] for t in report["populations"][name]["per_task"]]
        estimate = np.asarray(report["oracle_J"]) + (playback.returns[p] - G_opt).mean(-1)
        np.testing.assert_allclose(estimate, J, rtol=1e-5, atol=1e-6)


def bandit_run(tmp_path) -> str:
    """A run directory holding a bandit run's config and no checkpoint."""
    from omegaconf import OmegaConf

    run_dir = tmp_path / "bandit"
    run_dir.mkdir()
    config = OmegaConf.to_container(compose(["experiment=bandit", f"run_dir={run_dir}"]), resolve=True)
    (run_dir / "config.json").write_text(json.dumps(config))
    return str(run_dir)


BAD = [
    (["--tasks", "0,2"], "--tasks: task 2 does not exist; the train split has tasks 0-1"),
    (["--tasks", "0,x"], "--tasks: must be a comma list of task indices"),
    (["--population", "dr_generalist"], "trained no dr_generalist"),
    (["--population", "generalist,oracle"], "--population: unknown 'oracle'; allowed: generalist, specialists"),
    (["--episodes", "0"], "--episodes: must be an integer >= 1"),
    (["--width", "15"], "--width: must be an even number of pixels"),
    (["--out", "OUT/clip.avi"], "allowed: .mp4, .gif"),
    (["--out", "OUT/clip.png"], "this run renders as a video"),
    (["--out", "FILE/clip.mp4"], "FILE is a file, not a directory"),
    (["--camera", "top"], "--camera: the model has no camera 'top'; allowed: auto"),
    (["--split", "test"], "invalid choice"),
]


@pytest.mark.parametrize("args, expect", BAD)
def test_bad_input_is_one_line_and_writes_nothing(pendulum_run, tmp_path, capsys, args, expect):
    run_dir, _ = pendulum_run
    (tmp_path / "FILE").write_text("a file")
    where = lambda a: a.replace("OUT", str(tmp_path / "out")).replace("FILE", str(tmp_path / "FILE"))
    args, expect = [where(a) for a in args], where(expect)
    before = files_under(run_dir), files_under(str(tmp_path))
    with pytest.raises(SystemExit) as e:
        render.main([run_dir] + args)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and expect in err, err
    assert (files_under(run_dir), files_under(str(tmp_path))) == before


def test_runs_without_a_video_refuse_with_one_line(pendulum_run, tmp_path, capsys, monkeypatch):
    """No checkpoint, a bandit family (nothing to render), mp4 without the video extra, an
    unknown OpenGL backend: exit 2, one line, nothing written."""
    run_dir, _ = pendulum_run
    empty = tmp_path / "empty"
    empty.mkdir()
    shutil.copy(os.path.join(run_dir, "config.json"), empty / "config.json")
    cases = [([str(empty)], "no checkpoint"), ([bandit_run(tmp_path)], "nothing to render"),
             ([str(tmp_path / "missing")], "is not a directory")]
    for argv, expect in cases:
        before = files_under(str(tmp_path))
        with pytest.raises(SystemExit) as e:
            render.main(argv)
        err = capsys.readouterr().err
        assert e.value.code == 2 and err.count("\n") == 1 and expect in err, err
        assert files_under(str(tmp_path)) == before
    before = files_under(run_dir)
    with monkeypatch.context() as m:
        m.setitem(sys.modules, "mediapy", None)  # `import mediapy` raises ImportError
        with pytest.raises(SystemExit) as e:
            render.main([run_dir])
    err = capsys.readouterr().err
    assert e.value.code == 2 and 'pip install -e ".[video]"' in err and err.count("\n") == 1
    monkeypatch.setenv("MUJOCO_GL", "vulkan")
    with pytest.raises(SystemExit) as e:
        render.main([run_dir, "--out", str(tmp_path / "clip.gif")])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "MUJOCO_GL: unknown OpenGL backend 'vulkan'; allowed: egl, osmesa, glfw" in err
    assert files_under(run_dir) == before and not os.path.exists(tmp_path / "clip.gif")


def test_plane_normal_points_the_camera_square_on():
    """The fitted camera looks along a planar robot's hinge axis: from the side at a pendulum
    (world x to the right), from above at a reacher."""
    import mujoco

    from gensp_jax.tasks.mjx.base import load_mj_model

    for xml, normal, view in (("pendulum.xml", [0, 1, 0], [0, 1, 0]), ("reacher2.xml", [0, 0, 1], [0, 0, -1]),
                              ("cartpole.xml", [0, 1, 0], [0, 1, 0])):
        model = load_mj_model(xml)
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        n = render.plane_normal(model, data)
        np.testing.assert_allclose(np.abs(n), normal, atol=1e-9)
        np.testing.assert_allclose(render.view_direction(n), view, atol=1e-9)
