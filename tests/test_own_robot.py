"""Bring your own robot: an MJCF file, a MuJoCo Playground env and a Python family as task
families, and the domain-randomization generalist beside the two populations.

The physics checks are measurements against something we did not write: a mass on a spring's
period against 2 pi sqrt(m / k), and every override against MuJoCo's own C engine stepping the
model with the same field edited."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from gensp_jax.errors import ConfigError
from gensp_jax.experiment.config import training_identity, validate
from gensp_jax.tasks import family_builder, scalar_linear
from gensp_jax.tasks.mjx.mjcf import mjcf
from gensp_jax.tasks.randomized import randomized

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.dirname(sys.executable)

# A block on a spring along x (no gravity along the slide), released from x = 0.1 (keyframe).
SPRING = """
<mujoco model="spring">
  <option timestep="0.002" integrator="RK4"/>
  <worldbody>
    <body name="block">
      <joint name="slide" type="slide" axis="1 0 0" stiffness="10"/>
      <geom type="sphere" size="0.05" mass="1" contype="0" conaffinity="0"/>
      <site name="tip"/>
    </body>
    <site name="goal" pos="0.3 0 0"/>
  </worldbody>
  <actuator><motor name="push" joint="slide" gear="1" ctrllimited="true" ctrlrange="-1 1"/></actuator>
  <keyframe><key name="released" qpos="0.1"/></keyframe>
</mujoco>
"""

# A two-link planar arm under gravity: every overridable quantity changes its motion.
ARM = """
<mujoco model="arm">
  <option timestep="0.005"/>
  <worldbody>
    <body name="upper_arm" pos="0 0 1">
      <joint name="shoulder" type="hinge" axis="0 1 0" damping="0.1" armature="0.01"/>
      <geom type="capsule" fromto="0 0 0 0.4 0 0" size="0.03" mass="1" contype="0" conaffinity="0"/>
      <body name="forearm" pos="0.4 0 0">
        <joint name="elbow" type="hinge" axis="0 1 0" damping="0.05" stiffness="0.5"/>
        <geom name="forearm" type="capsule" fromto="0 0 0 0.3 0 0" size="0.025" mass="0.5"
              contype="0" conaffinity="0"/>
        <site name="tip" pos="0.3 0 0"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="shoulder" joint="shoulder" gear="2" ctrllimited="true" ctrlrange="-1 1"/>
    <motor name="elbow" joint="elbow" gear="1"/>
  </actuator>
  <sensor><jointpos name="elbow_angle" joint="elbow"/></sensor>
</mujoco>
"""
ARM_VARY = {"body:forearm.mass": [0.2, 1.0], "body:forearm.pos_x": [0.3, 0.5], "joint:shoulder.damping": [0.0, 0.5],
            "joint:shoulder.armature": [0.0, 0.05], "joint:elbow.stiffness": [0.0, 2.0],
            "actuator:shoulder.gear": [1.0, 3.0], "geom:forearm.friction": [0.5, 1.5]}


def write(tmp_path, name: str, text: str) -> str:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return str(path)


def rollout(env, task, steps: int, action, state=None):
    """`steps` steps of one episode from reset (or `state`) under a constant action, jitted."""
    def run(task):
        s = env.reset(jax.random.PRNGKey(0), task) if state is None else state

        def body(s, _):
            s, r, d = env.step(jax.random.PRNGKey(1), task, s, action)
            return s, (s, r, d)

        return jax.lax.scan(body, s, None, steps)[1]

    return jax.jit(run)(task)


def test_spring_period_follows_mass_and_stiffness(tmp_path):
    """Per-task body mass and joint stiffness change the physics as it says: a block of mass m
    on a spring of stiffness k oscillates with period 2 pi sqrt(m / k); the descriptor is the
    overridden values, in sorted-name order."""
    rows = [[0.5, 5.0], [2.0, 5.0], [1.0, 20.0]]
    spec = mjcf(write(tmp_path, "spring.xml", SPRING), vary={"joint:slide.stiffness": [1, 30], "body:block.mass": [0.1, 3]},
                tasks=rows, heldout_tasks=[[1.0, 10.0]], reward={"control": {}}, observe=["qpos", "qvel", "site:tip"],
                init_noise=0.0, keyframe="released", horizon=10)
    assert spec.train.descriptor_names == ("body:block.mass", "joint:slide.stiffness")
    np.testing.assert_array_equal(spec.train.raw_descriptor, np.asarray(rows, np.float32))
    dt, steps = 0.002, 3000
    for i, (m, k) in enumerate(rows):
        states, _, done = rollout(spec.env, spec.train[i], steps, jnp.zeros(1))
        x = np.asarray(states.data.qpos[:, 0])
        assert x[0] == pytest.approx(0.1, abs=0.02) and not np.any(done)
        crossings = np.flatnonzero(np.diff(np.sign(x)) != 0)
        period = 2 * np.mean(np.diff(crossings)) * dt
        # crossings are located to one timestep: the mean half-period to within dt
        assert period == pytest.approx(2 * np.pi * np.sqrt(m / k), abs=2 * dt), (m, k)


def arm_task(spec, values: dict) -> jax.Array:
    return jnp.asarray([values[n] for n in spec.train.descriptor_names], jnp.float32)


def edited_mujoco(mj_model, values: dict):
    """A copy of `mj_model` with the quantities set as MuJoCo's C API would: the fields edited,
    a mass's inertia scaled along, then `mj_setConst` for the derived constants."""
    m = mj_model.__copy__()
    fore, shoulder, elbow = m.body("forearm").id, m.joint("shoulder").id, m.joint("elbow").id
    m.body_inertia[fore] *= values["body:forearm.mass"] / m.body_mass[fore]
    m.body_mass[fore] = values["body:forearm.mass"]
    m.body_pos[fore, 0] = values["body:forearm.pos_x"]
    m.dof_damping[m.jnt_dofadr[shoulder]] = values["joint:shoulder.damping"]
    m.dof_armature[m.jnt_dofadr[shoulder]] = values["joint:shoulder.armature"]
    m.jnt_stiffness[elbow] = values["joint:elbow.stiffness"]
    m.actuator_gear[m.actuator("shoulder").id, 0] = values["actuator:shoulder.gear"]
    m.geom_friction[m.geom("forearm").id, 0] = values["geom:forearm.friction"]
    data = mujoco.MjData(m)
    mujoco.mj_setConst(m, data)
    return m, data


def test_mjcf_overrides_step_as_mujoco_steps_the_edited_model(tmp_path):
    """Each task's traced model equals the base model edited in MuJoCo's C API: its fields, and
    the motion it produces (qpos, qvel, the site and the sensor after 40 steps under a constant
    action), to float32 precision; the task's ctrl is the tanh-squashed action in range."""
    values = {"body:forearm.mass": 0.8, "body:forearm.pos_x": 0.5, "joint:shoulder.damping": 0.4,
              "joint:shoulder.armature": 0.03, "joint:elbow.stiffness": 1.5, "actuator:shoulder.gear": 3.0,
              "geom:forearm.friction": 1.2}
    spec = mjcf(write(tmp_path, "arm.xml", ARM), vary=ARM_VARY, n_tasks=2, reward={"reach": {"site": "tip",
                "target": [0.5, 0.0, 1.0]}, "upright": {"body": "forearm", "axis": [1, 0, 0]}, "track": {
                "joint": "elbow", "target": 0.3}, "control": {"weight": 0.1}},
                observe=["qpos", "qvel", "site:tip", "sensor:elbow_angle"], init_noise=0.0)
    env, task = spec.env, arm_task(spec, values)
    m, d = edited_mujoco(env.mj_model, values)
    model = env.model_for(task)
    for field in ("body_mass", "body_inertia", "body_pos", "dof_damping", "dof_armature", "jnt_stiffness",
                  "actuator_gear", "geom_friction", "body_subtreemass"):
        np.testing.assert_allclose(np.asarray(getattr(model, field)), getattr(m, field), rtol=1e-6, err_msg=field)
    action = jnp.asarray([0.7, -2.0], jnp.float32)
    states, rewards, _ = rollout(env, task, 40, action)
    d.ctrl[:] = [np.tanh(0.7), -2.0]  # the limited actuator squashed, the unlimited one raw
    for _ in range(40):
        mujoco.mj_step(m, d)
    last = jax.tree.map(lambda x: x[-1], states)
    np.testing.assert_allclose(np.asarray(last.data.qpos), d.qpos, atol=2e-4)
    np.testing.assert_allclose(np.asarray(last.data.qvel), d.qvel, atol=2e-3)
    obs = np.asarray(env.observe(task, last))
    np.testing.assert_allclose(obs, np.concatenate([d.qpos, d.qvel, d.site_xpos[0], d.sensordata]), atol=2e-3)
    R = d.xmat[m.body("forearm").id].reshape(3, 3)
    expected = (-np.sqrt(np.sum((d.site_xpos[0] - [0.5, 0.0, 1.0]) ** 2) + 1e-4) + R[2, 0]
                - (d.qpos[1] - 0.3) ** 2 - 0.1 * np.sum(d.ctrl**2))
    assert float(rewards[-1]) == pytest.approx(expected, abs=2e-3)
    # the base model is what a task without overrides steps: a task's values differ from it
    base = rollout(env, arm_task(spec, {o.name: o.base for o in env.overrides}), 40, action)[0]
    assert not np.allclose(np.asarray(base.data.qpos[-1]), np.asarray(last.data.qpos))


def test_mjcf_family_under_vmap_is_finite_and_descriptors_are_the_values(tmp_path):
    """Reset/step under jit + vmap over tasks and episodes: shapes and finiteness; drawn values
    lie in their ranges; `sample_task` draws inside the box the training tasks span."""
    spec = mjcf(write(tmp_path, "arm.xml", ARM), vary=ARM_VARY, n_tasks=5, n_heldout=3, seed=3,
                reward={"control": {}}, observe=["qpos", "qvel", "site:tip"], horizon=15)
    env, fam = spec.env, spec.train
    raw = np.asarray(fam.raw_descriptor)
    assert raw.shape == (5, 7) and spec.heldout.raw_descriptor.shape == (3, 7)
    lo, hi = (np.array([ARM_VARY[n][j] for n in fam.descriptor_names]) for j in (0, 1))
    assert np.all(raw >= lo - 1e-6) and np.all(raw <= hi + 1e-6)
    np.testing.assert_array_equal(np.asarray(fam.params), raw)

    def play(key, task):
        s = env.reset(key, task)
        def body(s, k):
            s, r, d = env.step(k, task, s, jax.random.normal(k, (env.act_dim,)))
            return s, (env.observe(task, s), r, d)
        return jax.lax.scan(body, s, jax.random.split(key, env.horizon))[1]

    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    obs, r, d = jax.jit(jax.vmap(jax.vmap(play, (0, None)), (None, 0)))(keys, fam.params)
    assert obs.shape == (5, 2, 15, env.obs_dim) == (5, 2, 15, 2 + 2 + 3) and r.shape == d.shape == (5, 2, 15)
    assert np.all(np.isfinite(obs)) and np.all(np.isfinite(r))
    # the DR generalist's distribution: uniform over the declared ranges (wider than the 5 tasks)
    draws = np.asarray(jax.vmap(spec.sample_task)(jax.random.split(jax.random.PRNGKey(1), 256)))
    assert np.all(draws >= lo - 1e-6) and np.all(draws <= hi + 1e-6)
    # 256 draws leave a 5% margin of a range empty with probability 0.95^256 < 2e-6
    assert np.all(draws.min(0) < lo + 0.05 * (hi - lo)) and np.all(draws.max(0) > hi - 0.05 * (hi - lo))


@pytest.mark.parametrize("field, value, expect", [
    ("vary", {"body:forearm_typo.mass": [1, 2]}, "its bodies: world, upper_arm, forearm"),
    ("vary", {"joint:elbow.gear": [1, 2]}, "allowed: damping, armature, frictionloss, stiffness"),
    ("vary", {"limb:elbow.mass": [1, 2]}, "unknown kind 'limb'"),
    ("vary", {"body:forearm.mass": [2, 1]}, "low <= high"),
    ("vary", {"body:forearm.mass": [0, 1]}, "must be > 0"),
    ("vary", {"body:forearm.mass": [1, 2], "body.forearm.mass": [1, 2]}, "names the same quantity"),
    ("vary", {"joint:elbow.frictionloss": [0.1, 0.2]}, "has no friction loss in the model"),
    ("reward", {"reach_target": {}}, "allowed: reach, track, upright, control"),
    ("reward", {"reach": {"site": "fingertip", "target": [0, 0, 0]}}, "its sites: tip"),
    ("reward", {"track": {"joint": "elbow"}}, "needs joint, target"),
    ("observe", ["qpos", "site:nose"], "its sites: tip"),
    ("observe", ["qacc"], "allowed: qpos, qvel"),
    ("xml", "missing.xml", "no such file"),
])
def test_bad_mjcf_config_is_one_line(tmp_path, field, value, expect):
    kwargs = {"xml": write(tmp_path, "arm.xml", ARM), "reward": {"control": {}}, "n_tasks": 2}
    kwargs[field] = str(tmp_path / value) if field == "xml" else value
    with pytest.raises(ConfigError) as e:
        mjcf(**kwargs)
    assert expect in str(e.value) and "\n" not in str(e.value)


def gensp(*args, cwd, env=None, timeout=600):
    return subprocess.run([os.path.join(BIN, args[0]), *args[1:]], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, **(env or {})})


def test_bad_names_from_the_command_line_exit_2_and_write_nothing(tmp_path):
    """A bad element name, a bad reward term, a missing extra: one line on stderr, exit 2, no
    run directory."""
    write(tmp_path, "arm.xml", ARM)
    common = ["family=mjcf", "family.xml=arm.xml", "run.progress=false"]
    cases = [
        (["family.vary={body.forarm.mass:[0.5,1.0]}", "family.reward={control:{}}"], "no body named 'forarm'"),
        (["family.reward={reach_to:{site:tip}}"], "unknown reward term; allowed: reach, track, upright, control"),
    ]
    for i, (extra, expect) in enumerate(cases):
        run_dir = tmp_path / f"run{i}"
        out = gensp("gensp-train", *common, *extra, f"run_dir={run_dir}", cwd=tmp_path)
        assert out.returncode == 2, out.stderr
        assert expect in out.stderr and len(out.stderr.strip().splitlines()) == 1, out.stderr
        assert not run_dir.exists()
    # MuJoCo Playground missing: a stand-in package that fails to import, first on the path
    fake = tmp_path / "no_playground" / "mujoco_playground"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("raise ImportError('No module named mujoco_playground')\n")
    out = gensp("gensp-train", "family=playground", f"run_dir={tmp_path / 'run_pg'}", cwd=tmp_path,
                env={"PYTHONPATH": str(fake.parent)})
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert 'pip install -e ".[playground]"' in out.stderr
    assert not (tmp_path / "run_pg").exists()


# ----------------------------------------------------------------------------- Playground

def test_playground_family_steps_as_mujoco_steps_the_edited_model():
    """A Playground env as a family: per-task pole masses (descriptor = the values) stepped
    under jit + vmap, each task's motion equal to MuJoCo's C engine on Playground's own model
    with the pole's mass edited; a heavier pole moves differently."""
    pytest.importorskip("mujoco_playground")
    from gensp_jax.tasks.mjx.playground import playground

    rows = [[0.1], [1.0]]
    spec = playground("CartpoleBalance", vary={"body:pole_1.mass": [0.05, 1.0]}, tasks=rows, heldout_tasks=[[0.5]],
                      horizon=30)
    env = spec.env
    assert spec.name == "playground:CartpoleBalance" and spec.obs_layout == (("obs", (5,)),)
    assert (env.obs_dim, env.act_dim, env.horizon) == (5, 1, 30)
    np.testing.assert_array_equal(spec.train.raw_descriptor, np.asarray(rows, np.float32))
    action = jnp.asarray([0.5])

    def play(task):
        s = env.reset(jax.random.PRNGKey(0), task)
        def body(s, _):
            s, r, d = env.step(None, task, s, action)
            return s, (env.observe(task, s), r, d)
        return s, jax.lax.scan(body, s, None, env.horizon)

    start, (last, (obs, r, d)) = jax.jit(jax.vmap(play))(spec.train.params)
    assert obs.shape == (2, 30, 5) and np.all(np.isfinite(obs)) and not np.any(np.asarray(d))
    pg_env = env.brax_env
    for i, (mass,) in enumerate(rows):
        m = pg_env.mj_model.__copy__()
        pole = m.body("pole_1").id
        m.body_inertia[pole] *= mass / m.body_mass[pole]
        m.body_mass[pole] = mass
        data = mujoco.MjData(m)
        mujoco.mj_setConst(m, data)
        data.qpos[:], data.qvel[:] = np.asarray(start.inner.data.qpos[i]), np.asarray(start.inner.data.qvel[i])
        data.ctrl[:] = 0.5
        for _ in range(30 * pg_env.n_substeps):
            mujoco.mj_step(m, data)
        np.testing.assert_allclose(np.asarray(last.inner.data.qpos[i]), data.qpos, atol=1e-4)
    assert abs(float(last.inner.data.qpos[0, 1] - last.inner.data.qpos[1, 1])) > 1e-3


def test_playground_dict_observations_are_flattened_with_their_layout():
    """A Playground-style env of the user's own (an `MjxEnv` subclass) with a dict observation:
    the chosen keys flattened in order, the layout recorded; a missing key is one line."""
    pytest.importorskip("mujoco_playground")
    from mujoco_playground._src import mjx_env
    from ml_collections import config_dict
    from mujoco import mjx
    from gensp_jax.tasks.mjx.playground import playground_spec

    class Pendulum(mjx_env.MjxEnv):
        def __init__(self):
            super().__init__(config_dict.create(ctrl_dt=0.01, sim_dt=0.01, episode_length=20))
            self._mj_model = mujoco.MjModel.from_xml_string(
                "<mujoco><worldbody><body name='pole'><joint name='hinge' type='hinge' axis='0 1 0'/>"
                "<geom type='capsule' fromto='0 0 0 0 0 -0.5' size='0.02' mass='1'/></body></worldbody>"
                "<actuator><motor joint='hinge' ctrllimited='true' ctrlrange='-1 1'/></actuator></mujoco>")
            self._mjx_model = mjx.put_model(self._mj_model)

        def reset(self, rng):
            data = mjx.forward(self.mjx_model, mjx.make_data(self._mj_model).replace(qpos=jnp.array([0.3])))
            return mjx_env.State(data, self._obs(data), jnp.zeros(()), jnp.zeros(()), {}, {"rng": rng})

        def step(self, state, action):
            data = mjx_env.step(self.mjx_model, state.data, action, self.n_substeps)
            return state.replace(data=data, obs=self._obs(data), reward=-data.qpos[0] ** 2)

        def _obs(self, data):
            return {"state": jnp.concatenate([data.qpos, data.qvel]), "privileged_state": data.xpos.reshape(-1)}

        xml_path = action_size = mj_model = mjx_model = None  # the abstract properties, below

    Pendulum.action_size = property(lambda self: 1)
    Pendulum.mj_model = property(lambda self: self._mj_model)
    Pendulum.mjx_model = property(lambda self: self._mjx_model)
    Pendulum.xml_path = property(lambda self: "")
    spec = playground_spec(Pendulum(), "mine", n_tasks=2, vary={"joint:hinge.damping": [0.0, 1.0]},
                           obs_keys=["state", "privileged_state"])
    assert spec.obs_layout == (("state", (2,)), ("privileged_state", (6,))) and spec.env.obs_dim == 8
    s = spec.env.reset(jax.random.PRNGKey(0), spec.train[0])
    obs = spec.env.observe(spec.train[0], s)
    np.testing.assert_array_equal(obs, jnp.concatenate([s.inner.obs["state"], s.inner.obs["privileged_state"]]))
    assert playground_spec(Pendulum(), "mine", n_tasks=2).env.obs_dim == 8  # default: all keys (sorted)
    with pytest.raises(ConfigError, match="the observation's keys are privileged_state, state"):
        playground_spec(Pendulum(), "mine", n_tasks=2, obs_keys=["pixels"])


# ----------------------------------------------------------------------------- Python families

def test_python_family_target_entry_point_and_run_directories(tmp_path):
    """`family._target_=module:function` trains a user's family from the command line; a run
    directory's stored `_target_` is not imported (gensp-eval: one line, exit 2) until an entry
    point of group gensp_jax.families names it; `family.name=<entry point>` then names it too."""
    (tmp_path / "my_family.py").write_text(textwrap.dedent("""
        import numpy as np
        from gensp_jax.tasks import scalar_linear

        def make_family(n_tasks: int = 3, spread: float = 0.1):
            return scalar_linear(a_values=list(0.9 + spread * np.linspace(-1, 1, n_tasks)), horizon=10)
    """))
    env = {"PYTHONPATH": str(tmp_path)}
    run_dir = tmp_path / "run"
    out = gensp("gensp-train", "family._target_=my_family:make_family", "+family.spread=0.2", "trainer.updates=4",
                "run.chunk_updates=2", "eval.episodes=8", "run.progress=false", "run.plots=false", f"run_dir={run_dir}",
                cwd=tmp_path, env=env)
    assert out.returncode == 0, out.stderr
    report = json.loads((run_dir / "report.json").read_text())
    assert [t["a"] for t in report["tasks"]] == pytest.approx([0.7, 0.9, 1.1])
    out = gensp("gensp-eval", str(run_dir), "--episodes", "8", cwd=tmp_path, env=env)
    assert out.returncode == 2 and "never chooses code to import" in out.stderr, out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and not (run_dir / "report_train.json").exists()
    # A distribution that registers the builder (what `pip install` of the user's package writes)
    dist = tmp_path / "my_family-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: my-family\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[gensp_jax.families]\nmy_robot = my_family:make_family\n")
    out = gensp("gensp-eval", str(run_dir), "--episodes", "8", cwd=tmp_path, env=env)
    assert out.returncode == 0, out.stderr
    sys.path.insert(0, str(tmp_path))
    try:
        cfg = validate({**json.loads((run_dir / "config.json").read_text()),
                        "family": {"name": "my_robot", "spread": 0.2}})
        assert family_builder(cfg.family).__module__ == "my_family" and cfg.budget.n_tasks == 3
        with pytest.raises(ConfigError, match="unknown 'my_robo'; allowed: .*my_robot"):
            family_builder("my_robo")
    finally:
        sys.path.remove(str(tmp_path))
        sys.modules.pop("my_family", None)


def test_target_errors_are_one_line():
    for target, expect in (("no_such_module_xyz:f", "cannot import 'no_such_module_xyz'"),
                           ("gensp_jax.tasks:no_such_builder", "has no 'no_such_builder'")):
        with pytest.raises(ConfigError, match=expect):
            validate({"family": {"_target_": target}, "policy": {}, "trainer": {"name": "diffrollout"},
                      "budget": {"mode": "matched_per_task", "episodes_per_task": 4}, "run_dir": "x"},
                     allow_targets=True)


# ----------------------------------------------------------------------------- domain randomization

def test_randomized_env_draws_a_task_per_episode():
    """Each episode plays the task its reset drew (every step of it), whatever task it is given."""
    spec = scalar_linear(a_values=[0.8, 1.0, 1.2], horizon=5)
    lo, hi = 0.8, 1.2
    sample = lambda key: jax.tree.map(lambda p: p[0], spec.train.params).replace(
        A=jax.random.uniform(key, (1, 1), minval=lo, maxval=hi))
    env = randomized(spec.env, sample)
    given = spec.train[0]
    states = jax.vmap(env.reset, (0, None))(jax.random.split(jax.random.PRNGKey(0), 64), given)
    drawn = np.asarray(states.task.A[:, 0, 0])
    assert np.all((drawn >= lo) & (drawn <= hi)) and np.unique(drawn).size == 64
    s0 = jax.tree.map(lambda x: x[0], states)
    action = jnp.asarray([0.1])
    nxt, r, _ = env.step(jax.random.PRNGKey(1), given, s0, action)
    inner, r_inner, _ = spec.env.step(jax.random.PRNGKey(1), s0.task, s0.inner, action)
    np.testing.assert_array_equal(nxt.inner, inner)
    assert float(r) == float(r_inner) and nxt.task.A[0, 0] == s0.task.A[0, 0]
    np.testing.assert_array_equal(env.observe(given, nxt), spec.env.observe(s0.task, inner))


def lab_config(run_dir, **populations):
    return {"name": "dr", "seed": 0, "run_dir": str(run_dir),
            "family": {"name": "scalar_linear", "a_values": [0.8, 0.95, 1.1], "horizon": 10,
                       "train_distribution": "tasks"},
            "policy": {"context": "task_id", "encoder": [16]},
            "trainer": {"name": "diffrollout", "updates": 4},
            "budget": {"mode": "matched_per_task", "episodes_per_task": 8},
            "populations": populations, "run": {"chunk_updates": 2, "progress": False, "plots": False},
            "eval": {"episodes": 16}}


def test_dr_generalist_beside_the_two_populations(tmp_path):
    """`populations.dr_generalist`: a third member in the same run and report, the two
    populations' numbers those of the run without it (its key is folded in, its update comes
    after theirs), its `context_gain` the paired difference of the two generalists' returns,
    and a run without the key resumable by a config with it off."""
    from gensp_jax.experiment.run import evaluate_run, train

    reports = {}
    for dr in (False, True):
        config = lab_config(tmp_path / str(dr), dr_generalist=dr)
        reports[dr] = train(validate(config), config)
    off, on = reports[False], reports[True]
    for pop in ("generalist", "specialists"):
        assert on["populations"][pop] == off["populations"][pop], pop
    assert "dr_generalist" not in off["populations"] and "context_gain" not in off
    gen, dr = on["populations"]["generalist"], on["populations"]["dr_generalist"]
    gain = on["context_gain"]
    for i, t in enumerate(gain["per_task"]):
        assert t["gain"] == pytest.approx(gen["per_task"][i]["J"] - dr["per_task"][i]["J"], abs=1e-9)
    assert gain["mean"] == pytest.approx(gen["mean"] - dr["mean"], abs=1e-9)
    assert on["budget"]["env_steps_dr_generalist"] == on["budget"]["env_steps_generalist"]
    rows = [json.loads(line) for line in (tmp_path / "True" / "metrics.jsonl").read_text().splitlines()]
    assert all("dr_generalist/mean_return" in r for r in rows)
    assert not any(k.startswith("dr_generalist/") for line in (tmp_path / "False" / "metrics.jsonl").read_text().splitlines()
                   for k in json.loads(line))
    held = evaluate_run(str(tmp_path / "True"), "heldout", 8)  # restored from its checkpoint
    assert len(held["populations"]["dr_generalist"]["per_task"]) == 4 and "context_gain" in held
    old = {k: v for k, v in lab_config("x").items() if k != "populations"}
    assert training_identity(old) == training_identity({**old, "populations": {"dr_generalist": False}})
    assert training_identity(old) != training_identity({**old, "populations": {"dr_generalist": True}})


def test_dr_generalist_config_errors():
    base = lab_config("x", dr_generalist=True)
    from gensp_jax.experiment.build import build

    for change, expect in (({"family": {"name": "scalar_linear", "train_distribution": "uniform"}},
                            "declares no continuous task distribution"),
                           ({"family": {"name": "pendulum", "train_distribution": "box"}}, "allowed: uniform, tasks"),
                           ({"family": {"name": "reacher_multi"}}, "several embodiments")):
        with pytest.raises(ConfigError, match=expect):
            build(validate({**base, **change}))


def test_dr_generalist_is_one_context_free_policy():
    """Under a multihead policy too, the DR generalist is one head told nothing of the task: its
    action does not depend on the task index or the descriptor it is given."""
    from gensp_jax.experiment.build import build

    cfg = lab_config("x", dr_generalist=True)
    cfg["policy"] = {"context": "descriptor", "head": "multihead", "head_hidden": [8]}
    exp = build(validate(cfg))
    state = exp.trainer.init(jax.random.PRNGKey(0), exp.train_family)
    obs = jnp.ones((exp.spec.env.obs_dim,))
    fam = exp.train_family
    acts = [exp.dr_generalist.act(state.dr_generalist, obs, fam.task_ids[i], fam.descriptor[i]) for i in range(3)]
    gens = [exp.generalist.act(state.generalist, obs, fam.task_ids[i], fam.descriptor[i]) for i in range(3)]
    assert all(np.array_equal(acts[0], a) for a in acts[1:])
    assert not all(np.array_equal(gens[0], g) for g in gens[1:])  # the contextual one's heads differ


def test_mjcf_file_is_pinned_by_path_and_digest(tmp_path, monkeypatch):
    """gensp-train stores the MJCF file's absolute path and sha256; a changed file is refused."""
    from gensp_jax.experiment.config import pin_files

    monkeypatch.chdir(tmp_path)
    write(tmp_path, "arm.xml", ARM)
    pinned = pin_files({"family": {"name": "mjcf", "xml": "arm.xml"}})["family"]
    assert pinned["xml"] == str(tmp_path / "arm.xml") and len(pinned["xml_sha256"]) == 64
    kwargs = {"xml": pinned["xml"], "reward": {"control": {}}, "n_tasks": 2, "xml_sha256": pinned["xml_sha256"]}
    mjcf(**kwargs)
    (tmp_path / "arm.xml").write_text(ARM.replace('damping="0.1"', 'damping="0.2"'))
    with pytest.raises(ConfigError, match="has changed since this config was written"):
        mjcf(**kwargs)
