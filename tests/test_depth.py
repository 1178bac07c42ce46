"""Depth images by MJX ray casting (`tasks.mjx.depth`) and the `reacher_depth` family.

Every expected value is computed independently in float64 numpy from the scene's known geometry
(pinhole camera: -z forward, y up, row 0 on top, vertical fovy; ray-plane and ray-sphere
intersections in closed form). CPU compiles of MJX programs are the cost here, so each module
fixture compiles one program that several checks share, on tiny images.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
import yaml

from gensp_jax.errors import ConfigError
from gensp_jax.tasks import FAMILIES
from gensp_jax.tasks.embodiment import embodiment_groups, task_slice
from gensp_jax.tasks.mjx.base import device_arrays, mjx_module
from gensp_jax.tasks.mjx.depth import check_ray_geoms, depth_and_geoms, posed_data, ray_model
from gensp_jax.tasks.mjx.reacher import fingertip
from gensp_jax.tasks.mjx.reacher_depth import reacher_depth

# A tilted camera over a ground plane and a sphere on two slide joints (x, y): known geometry.
CAM_POS = np.array([0.0, -2.0, 2.0])
CAM_X, CAM_Y = np.array([1.0, 0.0, 0.0]), np.array([0.0, np.sqrt(0.5), np.sqrt(0.5)])
FOVY, WIDTH, HEIGHT, FAR = 60.0, 12, 8, 5.0  # non-square: the horizontal extent follows the aspect
SPHERE_C, SPHERE_R = np.array([0.3, 0.4, 0.5]), 0.45
SCENE = f"""<mujoco><worldbody>
  <geom name="ground" type="plane" size="0 0 1"/>
  <camera name="cam" pos="{' '.join(map(str, CAM_POS))}" xyaxes="{' '.join(map(str, np.r_[CAM_X, CAM_Y]))}"
          fovy="{FOVY}"/>
  <body name="ball" pos="{' '.join(map(str, SPHERE_C))}">
    <joint name="bx" type="slide" axis="1 0 0"/><joint name="by" type="slide" axis="0 1 0"/>
    <inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/><geom name="ball" type="sphere" size="{SPHERE_R}"/>
  </body></worldbody></mujoco>"""


def pinhole_rays(pos, x_axis, y_axis, fovy, width, height):
    """float64 (origin [3], unit directions [H W, 3], optical axis [3]) of a MuJoCo camera from its
    definition: pixel centres, row 0 on top, vertical fovy, horizontal extent from the aspect."""
    z_axis = np.cross(x_axis, y_axis)
    half_y = np.tan(np.deg2rad(fovy) / 2)
    u = (2 * (np.arange(width) + 0.5) / width - 1) * half_y * width / height
    v = (1 - 2 * (np.arange(height) + 0.5) / height) * half_y
    d = u[None, :, None] * x_axis + v[:, None, None] * y_axis - z_axis
    d = d.reshape(-1, 3)
    return pos, d / np.linalg.norm(d, axis=1, keepdims=True), -z_axis


def ray_sphere(o, d, c, r):
    """`[P]` distance along unit rays `d [P, 3]` from `o` to the sphere (inf on a miss)."""
    b = d @ (c - o)
    disc = b**2 - (c - o) @ (c - o) + r**2
    t = b - np.sqrt(np.maximum(disc, 0))
    return np.where((disc > 0) & (t > 0), t, np.inf)


def analytic_depth(o, d, forward, c, r, far, ground_z=0.0):
    """(planar depth [P] clipped to far, which [P]: 0 ground, 1 sphere, -1 miss) of a ground plane
    z = ground_z (seen from above) and a sphere."""
    t_plane = np.where(d[:, 2] < 0, (ground_z - o[2]) / np.where(d[:, 2] < 0, d[:, 2], -1), np.inf)
    t_sphere = ray_sphere(o, d, c, r)
    t = np.minimum(t_plane, t_sphere)
    which = np.where(np.isinf(t), -1, np.where(t_sphere < t_plane, 1, 0))
    return np.minimum(np.where(np.isinf(t), far, t * (d @ forward)), far), which


@pytest.fixture(scope="module")
def scene():
    """(image(qpos) -> (depth [H W], geom [H W]) jitted once, the mjx model, the analytic rays)."""
    mj = mujoco.MjModel.from_xml_string(SCENE)
    mjx = mjx_module()
    model, data = mjx.put_model(mj), mjx.make_data(mj)

    @jax.jit
    def image(qpos):
        return depth_and_geoms(model, posed_data(model, data, qpos), 0, WIDTH, HEIGHT, FAR)

    return image, model, data, pinhole_rays(CAM_POS, CAM_X, CAM_Y, FOVY, WIDTH, HEIGHT)


def test_depth_matches_analytic_scene(scene):
    """Every pixel: the planar depth of the plane or the sphere, whichever the pixel's ray meets
    first, to float32 accuracy (rel 1e-5: the distances are sums of O(1) float32 terms, ~1e-7
    each; the plane is always met here but far rows exceed `far` and read it, clipped)."""
    image, _, _, (o, d, forward) = scene
    depth, geom = (np.asarray(x) for x in image(jnp.zeros(2)))
    want, which = analytic_depth(o, d, forward, SPHERE_C, SPHERE_R, FAR)
    np.testing.assert_array_equal(geom, which)
    np.testing.assert_allclose(depth, want, rtol=1e-5)
    assert 0 < np.sum(which == 1) < which.size and np.sum(want >= FAR) > 0  # all three kinds of pixel occur
    # orientation: the sphere sits right of the camera's axis, so its pixels are in the right half
    assert np.all(np.nonzero(which.reshape(HEIGHT, WIDTH) == 1)[1] >= WIDTH // 2)


def test_moving_the_sphere_changes_exactly_its_pixels(scene):
    """Moving the sphere (its slide joints' qpos): the image changes on the pixels that see the
    sphere before or after and nowhere else (bit for bit), and the moved sphere's pixels read its
    new analytic depth."""
    image, _, _, (o, d, forward) = scene
    shift = np.array([-0.5, 0.3])
    a, b = (tuple(np.asarray(x) for x in image(jnp.asarray(q, jnp.float32))) for q in (np.zeros(2), shift))
    changed = a[0] != b[0]
    sphere_px = (a[1] == 1) | (b[1] == 1)
    np.testing.assert_array_equal(changed, sphere_px)
    want, which = analytic_depth(o, d, forward, SPHERE_C + np.r_[shift, 0.0], SPHERE_R, FAR)
    np.testing.assert_array_equal(b[1], which)
    np.testing.assert_allclose(b[0][which == 1], want[which == 1], rtol=1e-5)


def test_depth_gradient_wrt_sphere_position(scene):
    """d depth / d (sphere x, y) by reverse mode (the implicit-function derivative of
    `hit_distance`): finite on every pixel, and on the sphere's pixels well inside its outline
    (the ray passes within 0.87 r of the centre: sqrt(b^2 - |c - o|^2 + r^2) >= r / 2, where the
    float32 error of t, ~1e-7 t, is amplified by at most 2 r / sqrt(.)) it equals, pixel by pixel,
    the closed-form derivative of the ray-sphere distance (float64; rel 1e-4) and mjx.ray's own
    forward-mode derivative; the sum over those pixels equals central differences (h = 1e-2 m) up
    to their O(h^2) truncation and float32 rounding (bounds below)."""
    image, model, data, (o, d, forward) = scene
    mjx = mjx_module()
    q0 = jnp.zeros(2)
    jac = np.asarray(jax.jit(jax.jacrev(lambda q: image(q)[0]))(q0))
    assert np.all(np.isfinite(jac))
    co = SPHERE_C - o
    b = d @ co
    root = np.sqrt(np.maximum(b**2 - co @ co + SPHERE_R**2, 0.0))
    inner = (np.asarray(image(q0)[1]) == 1) & (root >= 0.5 * SPHERE_R)
    assert inner.sum() >= 3
    # closed form: t = b - sqrt(.), dt/dc = d - (b d - (c - o)) / sqrt(.); planar depth = t (d . forward)
    dm = d[inner]
    dt_dc = dm - (b[inner, None] * dm - co) / root[inner, None]
    want = ((dm @ forward)[:, None] * dt_dc)[:, :2]
    np.testing.assert_allclose(jac[inner], want, rtol=1e-4, atol=1e-6)
    np.testing.assert_array_equal(jac[np.asarray(image(q0)[1]) != 1], 0.0)  # the plane does not move

    def raw_planar(q):  # mjx.ray's own distance, differentiated forward (its reverse mode is NaN here)
        posed = posed_data(model, data, q)
        ray = lambda v: mjx.ray(ray_model(model), posed, posed.cam_xpos[0], v)[0]  # (no materials: see ray_model)
        dist = jax.vmap(ray)(jnp.asarray(dm, jnp.float32))
        return dist * jnp.asarray(dm @ forward, jnp.float32)

    np.testing.assert_allclose(np.asarray(jax.jit(jax.jacfwd(raw_planar))(q0)), want, rtol=1e-4, atol=1e-6)
    h = 1e-2
    total = lambda q: float(jnp.sum(jnp.where(inner, image(q)[0], 0.0)))
    fd = [(total(q0.at[i].set(h)) - total(q0.at[i].set(-h))) / (2 * h) for i in range(2)]
    # Error budget of fd: its O(h^2) truncation (that of the same central difference of the float64
    # closed form), plus float32 rounding of each depth: the quadratic's b^2 - |c - o|^2 + r^2
    # cancels ~2^-23 b^2 absolute, so t is off by ~2^-23 b^2 / root, on each side, / 2h.
    exact = lambda i, s: np.sum(analytic_depth(o, d, forward, SPHERE_C + s * h * np.eye(3)[i], SPHERE_R, FAR)[0][inner])
    truncation = np.abs([(exact(i, 1) - exact(i, -1)) / (2 * h) - want[:, i].sum() for i in range(2)])
    rounding = np.sum(2.0**-23 * b[inner] ** 2 / root[inner]) / h
    assert np.all(np.abs(jac[inner].sum(0) - fd) <= truncation + rounding), (jac[inner].sum(0), fd)


def test_unsupported_geoms_are_refused():
    """mjx.ray does not intersect cylinders: a depth camera refuses a model that shows one."""
    mj = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom type="cylinder" size="0.1 0.2"/>'
                                        '<camera name="c" pos="0 0 1"/></worldbody></mujoco>')
    with pytest.raises(ValueError, match="CYLINDER"):
        check_ray_geoms(mjx_module().put_model(mj))
    hidden = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom type="cylinder" size="0.1 0.2" '
                                            'rgba="1 1 1 0"/><camera name="c" pos="0 0 1"/></worldbody></mujoco>')
    check_ray_geoms(hidden)  # transparent: the rays skip it anyway
    check_ray_geoms(mj, geomgroup=(0, 1))  # its group 0 left out of the mask


# ----------------------------------------------------------------------------- the family

STEPS = 3


def rollout(env, steps):
    """jit(vmap over tasks (vmap over episodes)): (keys [N, E], tasks [N], actions [N, E, steps, A])
    -> (obs [N, E, steps + 1, obs_dim], reward, qpos [N, E, steps + 1, nq], qvel likewise)."""

    def episode(key, task, actions):
        state = env.reset(key, task)

        def step(s, a):
            s, r, _ = env.step(None, task, s, a)
            return s, (env.observe(task, s), r, s.qpos, s.qvel)

        _, (obs, r, q, v) = jax.lax.scan(step, state, actions)
        first = lambda x0, xs: jnp.concatenate([x0[None], xs])
        return first(env.observe(task, state), obs), r, first(state.qpos, q), first(state.qvel, v)

    return jax.jit(jax.vmap(jax.vmap(episode, in_axes=(0, None, 0)), in_axes=(0, 0, 0)))


@pytest.fixture(scope="module")
def family():
    """A 2-task, 2-link depth family (16x16), its tasks x episodes rollout compiled once, and
    one run of it (2 tasks x 3 episodes x 3 steps)."""
    spec = reacher_depth(n_tasks=2, n_heldout=2, horizon=STEPS, frame_skip=2)
    env, params = spec.env, jax.tree.map(jnp.asarray, spec.train.params)
    run = rollout(env, STEPS)
    keys = jax.random.split(jax.random.PRNGKey(0), 6).reshape(2, 3, -1)
    actions = jax.random.normal(jax.random.PRNGKey(1), (2, 3, STEPS, env.act_dim))
    return spec, run, (keys, params, actions), run(keys, params, actions)


def test_rollout_over_tasks_and_episodes_is_one_program(family):
    """One compiled program for every task and episode; a second call with other keys and
    actions reuses it. Observations are finite and of the declared size 3 k + H W."""
    spec, run, (keys, params, actions), (obs, r, _, _) = family
    run(keys + 1, params, actions * 0.5)
    assert run._cache_size() == 1
    assert spec.env.obs_dim == 3 * 2 + 16 * 16 and obs.shape == (2, 3, STEPS + 1, spec.env.obs_dim)
    assert bool(jnp.all(jnp.isfinite(obs))) and bool(jnp.all(jnp.isfinite(r)))
    assert spec.obs_layout == (("joints", (6,)), ("depth", (16, 16, 1)))
    assert spec.train.descriptor_names == ("length0", "length1", "mass0", "mass1")


def test_target_stays_put_and_is_drawn_in_range(family):
    """The target joints (qpos[k:k+2]) feel no force: over the rollout they do not move at all and
    their velocity stays 0 while the arm moves. Each episode draws its own target, at a radius
    within target_radius x the task's reach."""
    spec, _, (_, params, _), (_, _, q, v) = family
    q, v = np.asarray(q), np.asarray(v)
    np.testing.assert_array_equal(q[..., 2:], np.broadcast_to(q[:, :, :1, 2:], q[..., 2:].shape))
    np.testing.assert_array_equal(v[..., 2:], 0.0)
    assert np.all(np.abs(q[:, :, -1, :2] - q[:, :, 0, :2]) > 0)
    reach = np.asarray(params.lengths).sum(1)[:, None]
    radius = np.linalg.norm(q[:, :, 0, 2:], axis=-1) / reach
    assert np.all((radius >= 0.3 - 1e-6) & (radius <= 0.85 + 1e-6))
    assert len(np.unique(q[:, :, 0, 2].round(6))) == 6  # six episodes, six targets


def test_observation_is_joints_and_image_only(family):
    """Depth mode: [cos q, sin q, q_dot] of the arm joints alone (no target velocity), then the
    image / far in [0, 1], the ground at exactly its planar depth 2.5 m (a camera looking
    straight down); nothing else: no target coordinates. Reward: the reacher's, against the
    target in qpos."""
    spec, _, (_, params, actions), (obs, r, q, v) = family
    obs, q, v = np.asarray(obs), np.asarray(q), np.asarray(v)
    np.testing.assert_allclose(obs[..., :6], np.concatenate([np.cos(q[..., :2]), np.sin(q[..., :2]), v[..., :2]], -1),
                               rtol=1e-6, atol=1e-6)
    image = obs[..., 6:] * spec.env.far
    assert np.all((obs[..., 6:] >= 0) & (obs[..., 6:] <= 1))
    ground = np.isclose(image, 2.5, rtol=1e-5)
    assert ground.mean() > 0.8 and np.all(image[~ground] < 2.5)  # arm and target only ever rise above it
    lengths = np.asarray(params.lengths)[:, None, None, :]
    tip = np.stack([np.sum(lengths * np.cos(np.cumsum(q[..., 1:, :2], -1)), -1),
                    np.sum(lengths * np.sin(np.cumsum(q[..., 1:, :2], -1)), -1)], -1)
    dist = np.sqrt(np.sum((tip - q[..., 1:, 2:]) ** 2, -1) + 1e-4)
    effort = 0.01 * np.sum(np.tanh(np.asarray(actions)) ** 2, -1)
    np.testing.assert_allclose(r, -dist - effort, rtol=1e-5, atol=1e-6)


def test_target_mode_is_the_same_task_told_the_target():
    """observation="target": obs [cos q, sin q, q_dot, tip - target] (3 k + 2) of the same physics."""
    spec = reacher_depth(n_tasks=2, n_heldout=2, observation="target", horizon=STEPS)
    env, task = spec.env, spec.train[0]
    state = env.reset(jax.random.PRNGKey(3), task)
    obs = np.asarray(env.observe(task, state))
    assert env.obs_dim == obs.size == 8 and spec.obs_layout == (("joints", (6,)), ("target", (2,)))
    q = np.asarray(state.qpos)
    np.testing.assert_allclose(obs[6:], np.asarray(fingertip(q[:2], task.lengths)) - q[2:], rtol=1e-6)


def test_image_shows_the_target_where_it_is(family):
    """In the env's own scene (camera 2.5 m straight above the base, ground at z = 0, target sphere
    of radius 0.2 m centred 0.4 m up): moving the target changes the image exactly on the
    sphere's old and new pixels, and those read the sphere's analytic planar depth. At 16x16 the
    sphere covers a pixel centre wherever reset puts it (radius 0.2 m > pitch / sqrt(2) = 0.19 m
    at its height; 512 draws)."""
    spec = family[0]
    env, task = spec.env, spec.train[0]
    model = env.model_for(task)
    depth = jax.jit(jax.vmap(lambda q: depth_and_geoms(model, posed_data(model, device_arrays(env.template), q),
                                                       env.camera_id, env.width, env.height, env.far)))
    state = env.reset(jax.random.PRNGKey(0), task)
    before = state.qpos.at[:4].set(jnp.array([0.3, 0.9, 1.1, -0.6]))
    after = before.at[2:4].set(jnp.array([-0.9, 1.2]))
    drawn = jax.vmap(lambda key: env.reset(key, task).qpos)(jax.random.split(jax.random.PRNGKey(5), 510))
    images, geoms = (np.asarray(x) for x in depth(jnp.concatenate([before[None], after[None], drawn])))
    (da, db), (ga, gb) = images[:2], geoms[:2]
    sphere = 1 + env.n_links  # geom ids: ground, links, target
    np.testing.assert_array_equal(da != db, (ga == sphere) | (gb == sphere))
    o, d, forward = pinhole_rays(np.array([0.0, 0.0, 2.5]), np.eye(3)[0], np.eye(3)[1], 90.0, 16, 16)
    want, which = analytic_depth(o, d, forward, np.array([-0.9, 1.2, 0.4]), 0.2, env.far)
    np.testing.assert_array_equal(gb == sphere, which == 1)  # nothing rises above the sphere
    np.testing.assert_allclose(db[gb == sphere], want[gb == sphere], rtol=1e-5)
    assert np.all(np.sum(geoms == sphere, axis=1) >= 1)


def incidence(o, d, depth, forward, geom, qpos, lengths, axis_z, sphere_z):
    """`[P]` cosine between each pixel's ray and the surface normal at its hit (0 on the ground):
    links are capsules around the segments joint j -> joint j+1 at height axis_z, the target a
    sphere at (qpos[k:k+2], sphere_z). float64, from the known geometry."""
    k = len(lengths)
    p = o + (depth / (d @ forward))[:, None] * d
    phi = np.cumsum(qpos[:k])
    joints = np.stack([np.r_[0.0, np.cumsum(lengths * np.cos(phi))], np.r_[0.0, np.cumsum(lengths * np.sin(phi))],
                       np.full(k + 1, axis_z)], 1)
    cosine = np.zeros(len(d))
    for j in range(k):
        a, b = joints[j], joints[j + 1]
        s = np.clip((p - a) @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0)
        n = p - (a + s[:, None] * (b - a))
        cosine = np.where(geom == 1 + j, -np.sum(d * n, 1) / np.linalg.norm(n, axis=1), cosine)
    n = p - np.r_[qpos[k:k + 2], sphere_z]
    return np.where(geom == k + 1, -np.sum(d * n, 1) / np.linalg.norm(n, axis=1), cosine)


def test_gradients_through_steps_match_finite_differences():
    """d sum(depth over pixels well inside a link's or the target's surface, after 3 env steps of
    4 physics steps) / d (actions, target position), by reverse mode through MJX physics,
    kinematics and the rays, along random directions, against central differences (float32).
    "Well inside": the ray meets the surface at < 45 deg from its normal (cosine >= 0.7), so the
    depth is smooth there and a perturbation that moves the surface by << the radius keeps every
    pixel on its geom: h = 0.1 on the actions moves the arm by ~1e-3 m, h = 3e-3 m the target.
    Error budget of the differences: float32 ray-capsule/sphere rounding, ~2^-23 D^2 / (r cos)
    per depth (D = 2.5 m to the camera: the quadratic cancels ~2^-23 D^2), times 2 sides / 2h,
    summed over the pixels; plus rel 1e-3 for the O(h^2) truncation."""
    spec = reacher_depth(n_tasks=1, n_heldout=1, width=32, height=32, horizon=STEPS, frame_skip=4)
    env, task = spec.env, spec.train[0]
    k = env.n_links
    start = env.reset(jax.random.PRNGKey(0), task)
    start = start.replace(qpos=start.qpos.at[:4].set(jnp.array([0.4, 1.0, -1.0, -0.8])))
    model = env.model_for(task)
    radius, axis_z = float(env.mj_model.geom_size[1, 0]), float(env.mj_model.geom_pos[1, 2])
    sphere_r, sphere_z = float(env.mj_model.geom_size[k + 1, 0]), float(env.mj_model.body_pos[-1, 2])

    def masked_depth(actions, target, mask):
        """(sum of the final image's depth over `mask`, (depth, geom, qpos)): one program for the
        nominal image, the gradient and the differences."""
        state = start.replace(qpos=start.qpos.at[k:].set(target))
        state = jax.lax.scan(lambda s, a: (env.step(None, task, s, a)[0], None), state, actions)[0]
        depth, geom = depth_and_geoms(model, posed_data(model, device_arrays(env.template), state.qpos),
                                      env.camera_id, env.width, env.height, env.far)
        return jnp.sum(jnp.where(mask, depth, 0.0)), (depth, geom, state.qpos)

    run = jax.jit(jax.value_and_grad(masked_depth, argnums=(0, 1), has_aux=True))
    actions0, target0 = 0.5 * jax.random.normal(jax.random.PRNGKey(1), (STEPS, k)), start.qpos[k:]
    (_, aux), _ = run(actions0, target0, jnp.zeros(env.width * env.height, bool))
    depth, geom, qpos = (np.asarray(x, np.float64) for x in aux)
    o, d, forward = pinhole_rays(np.array([0.0, 0.0, 2.5]), np.eye(3)[0], np.eye(3)[1], 90.0, 32, 32)
    cosine = incidence(o, d, depth, forward, geom, qpos, np.asarray(task.lengths, np.float64), axis_z, sphere_z)
    links, ball = (geom >= 1) & (geom <= k) & (cosine >= 0.7), (geom == k + 1) & (cosine >= 0.7)
    assert links.sum() >= 3 and ball.sum() >= 3
    mask = jnp.asarray(links | ball)
    (_, aux), (ga, gt) = run(actions0, target0, mask)
    np.testing.assert_array_equal(aux[1], geom)
    assert bool(jnp.all(jnp.isfinite(ga))) and bool(jnp.all(jnp.isfinite(gt)))
    va, vt = jax.random.normal(jax.random.PRNGKey(2), actions0.shape), jnp.array([0.6, -0.8])

    def value(actions, target):
        depth, geom_h, _ = run(actions, target, mask)[0][1]
        np.testing.assert_array_equal(np.asarray(geom_h)[links | ball], geom[links | ball])  # same surfaces
        return np.sum(np.asarray(depth, np.float64)[links | ball])

    rounding = lambda px, r, h: px.sum() * 2.0**-23 * 2.5**2 / (r * 0.7) / h
    h = 0.1
    fd_a = (value(actions0 + h * va, target0) - value(actions0 - h * va, target0)) / (2 * h)
    slope_a = float(jnp.sum(ga * va))
    assert abs(slope_a - fd_a) <= rounding(links, radius, h) + 1e-3 * abs(fd_a), (slope_a, fd_a)
    h = 3e-3
    fd_t = (value(actions0, target0 + h * vt) - value(actions0, target0 - h * vt)) / (2 * h)
    slope_t = float(gt @ vt)
    assert abs(slope_t - fd_t) <= rounding(ball, sphere_r, h) + 1e-3 * abs(fd_t), (slope_t, fd_t)
    assert abs(slope_a) > 10 * rounding(links, radius, 0.1) and abs(slope_t) > 0.1  # not a vacuous match


def test_several_arms_build_and_step():
    """links=(2, 3): the 2- and 3-link arms in the 3-link spaces (9 joint slots, then the same
    image), each arm's group stepped with its padded env; descriptor [n_links, lengths, masses]."""
    spec = reacher_depth(n_tasks=2, n_heldout=2, links=(2, 3), horizon=1, frame_skip=1)
    assert spec.env.obs_dim == 9 + 256 and spec.env.act_dim == 3 and spec.train.groups == (1, 1)
    assert spec.obs_layout == (("joints", (9,)), ("depth", (16, 16, 1)))
    assert spec.train.descriptor_names == ("n_links", "length0", "length1", "length2", "mass0", "mass1", "mass2")
    np.testing.assert_array_equal(spec.train.raw_descriptor[:, 0], [2, 3])
    for g in embodiment_groups(spec.env, spec.train):
        task = jax.tree.map(lambda x: jnp.asarray(x)[0], task_slice(spec.train.params, g.start, g.stop))

        @jax.jit
        def first_step(key, task, action, env=g.env):
            state, r, done = env.step(None, task, env.reset(key, task), action)
            return state, r, done, env.observe(task, state)

        state, r, done, obs = first_step(jax.random.PRNGKey(0), task, jnp.ones(3))
        obs = np.asarray(obs)
        k = g.env.inner.n_links
        assert state.qpos.shape == (k + 2,) and np.isfinite(float(r)) and not bool(done)
        assert obs.shape == (265,) and np.all(obs[g.env.obs_mask == 0] == 0)
        assert np.all((obs[9:] > 0) & (obs[9:] <= 1))  # the image, in every arm's same slots


@pytest.mark.parametrize("kwargs, field", [
    ({"observation": "rgb"}, "family.observation"),
    ({"width": 4}, "family.width"),
    ({"height": 100}, "family.height"),
    ({"width": 16, "height": 32}, "family.width"),
    ({"links": (4,)}, "family.links"),
    ({"links": (2, 2)}, "family.links"),
    ({"lengths": (0.5, 1.5)}, "family.lengths"),
    ({"masses": (0.0, 1.0)}, "family.masses"),
    ({"target_radius": (0.3, 1.2)}, "family.target_radius"),
    ({"links": (2, 3), "n_tasks": 3}, "family.n_tasks"),
    ({"links": (2, 3), "tasks": [[0.8, 0.8, 1.0, 1.0]]}, "family.tasks"),
    ({"tasks": [[0.8, 0.8, 1.0]]}, "family.tasks"),
    ({"heldout_tasks": [[1.2, 0.8, 1.0, 1.0]]}, "family.heldout_tasks"),
])
def test_bad_config_names_the_field(kwargs, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        reacher_depth(**kwargs)


def test_shipped_config_validates_and_schema_checks_kinds():
    """configs/family/reacher_depth.yaml is the builder's keywords (the schema accepts it as is)
    and the schema refuses a value of the wrong kind, naming the field."""
    import os

    import gensp_jax
    from gensp_jax.experiment.config import validate

    path = os.path.join(os.path.dirname(gensp_jax.__file__), "configs", "family", "reacher_depth.yaml")
    with open(path) as f:
        family_cfg = yaml.safe_load(f)
    assert FAMILIES["reacher_depth"] is reacher_depth
    base = {"policy": {}, "trainer": {"name": "ppo"}, "budget": {"mode": "matched_per_task", "episodes_per_task": 2},
            "run_dir": "/tmp/x"}
    validate({**base, "family": family_cfg})
    with pytest.raises(ConfigError, match=r"family\.width"):
        validate({**base, "family": {**family_cfg, "width": "sixteen"}})
