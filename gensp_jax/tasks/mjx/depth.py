"""Depth images by MJX ray casting, pure and traceable: jittable, vmappable over tasks and
episodes, differentiable.

A pinhole depth camera is a MuJoCo `<camera>`: it looks along its frame's -z axis with +y up and
+x right, `fovy` is the vertical field of view (degrees), the horizontal one follows from the
image's aspect ratio `width / height` (MuJoCo's convention). Pixel (row i, column j) looks through
its centre; row 0 is the TOP of the image, column 0 its left. A pixel's value is the planar
depth (m): the hit point's distance along the camera's optical axis, what a depth camera (and
MuJoCo's depth buffer, linearized) reports, not the Euclidean distance along the ray. Misses
read `far`, and every value is clipped to [0, far].

`mujoco.mjx.ray` does the hit test: one call per pixel (vmapped), against every visible geom of
the model (`geom_rgba` alpha > 0) that `geomgroup` keeps, static geoms included. It handles
planes, spheres, capsules, ellipsoids, boxes and meshes (every triangle, costly); heightfields,
cylinders and SDF geoms are NOT seen (rays pass through them): `check_ray_geoms` refuses a model
that holds visible ones (when its `geom_rgba` is a traced per-task value, as under a family's
model overrides, whoever built the model checks its host copy: the families do at construction). Its `vec` need not be a unit vector (the distance comes in units of
|vec|); we pass unit directions, so `ray` returns the Euclidean distance and the planar depth is
that times the cosine of the pixel's angle to the optical axis. The cost is
`H W x ngeom` ray-primitive tests per image (here 256 x 4 or 5).

Gradients. `mjx.ray`'s reverse-mode derivative is NaN as soon as any ray misses a sphere,
capsule or ellipsoid (`sqrt(max(disc, 0))` at disc < 0 under a `where`: 0 x inf), which every
image has. So the distance's value is `ray`'s, but its derivative comes from the implicit
function theorem on the hit geom's surface: with f(x) = 0 the surface (in the geom's frame) and
the hit x = o + t v, dt = -(df at fixed t) / (df/dt), written as one Newton step
t = t0 + c - stop_gradient(c), c = -f(o + t0 v) / stop_gradient(df/dt) (`hit_distance`): the
value is exactly `ray`'s t0, the derivative the exact one of the smooth surface, with respect to
the geoms' poses (hence qpos through `mjx.kinematics`), their sizes and the camera's pose. Mesh
hits carry no gradient (zero). Which geom a pixel sees is discrete: silhouette edges (a pixel
switching from the sphere to the ground) have no derivative, as in any rasterizer.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from gensp_jax.tasks.mjx.base import mjx_module

# mjtGeom values `mjx.ray` intersects (plane, sphere, capsule, ellipsoid, box, mesh).
RAY_GEOMS = {int(mujoco.mjtGeom.mjGEOM_PLANE): "plane", int(mujoco.mjtGeom.mjGEOM_SPHERE): "sphere",
             int(mujoco.mjtGeom.mjGEOM_CAPSULE): "capsule", int(mujoco.mjtGeom.mjGEOM_ELLIPSOID): "ellipsoid",
             int(mujoco.mjtGeom.mjGEOM_BOX): "box", int(mujoco.mjtGeom.mjGEOM_MESH): "mesh"}
_TINY = 1e-12  # squared-norm floor of `safe_norm` (m^2): keeps sqrt's derivative finite at 0


def camera_index(mj_model, name: str) -> int:
    """The id of the camera `name` of a `mujoco.MjModel`."""
    i = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, name)
    if i < 0:
        raise ValueError(f"model has no camera {name!r}")
    return int(i)


def geom_filter(model, geomgroup: tuple = ()) -> np.ndarray:
    """`[ngeom]` bool: the geoms `mjx.ray` may hit under `geomgroup` (static: from the model's
    host fields; the alpha test on `geom_rgba` happens inside `ray`)."""
    keep = np.ones(len(model.geom_type), bool)
    if geomgroup:
        mask, group = np.asarray(geomgroup, bool), np.asarray(model.geom_group)
        inside = (group >= 0) & (group < len(mask))  # a group the mask does not name is left out
        keep &= inside & mask[np.clip(group, 0, len(mask) - 1)]
    return keep


def check_ray_geoms(model, geomgroup: tuple = ()) -> None:
    """Raise `ValueError` if a geom the rays may hit is of a type `mjx.ray` ignores (heightfield,
    cylinder, SDF): the image would silently look through it."""
    visible = np.asarray(model.geom_rgba)[:, 3] > 0  # `ray` skips transparent geoms itself
    types = np.asarray(model.geom_type)[geom_filter(model, geomgroup) & visible]
    bad = sorted({int(t) for t in types} - set(RAY_GEOMS))
    if bad:
        names = [mujoco.mjtGeom(t).name for t in bad]
        raise ValueError(f"depth camera: mjx.ray does not intersect geoms of type {names}; remove them, "
                         "hide them (rgba alpha 0) or leave their group out of geomgroup")


def ray_model(model):
    """`model` ready for `mjx.ray`: a model without materials gets one dummy material row (MJX
    3.17's `ray` indexes `mat_rgba[geom_matid]` even when no geom has a material, which fails on
    the empty `[0, 4]` array; `geom_matid` = -1 never reads the row)."""
    if model.mat_rgba.shape[0] == 0:
        return model.replace(mat_rgba=jnp.ones((1, 4), jnp.float32))
    return model


def posed_data(model, data, qpos: jax.Array):
    """`data` at `qpos [nq]` with its kinematics: body, geom, site (`mjx.kinematics`) and camera
    (`mjx.camlight`) poses, what the rays need. Velocities and forces are not computed."""
    mjx = mjx_module()
    return mjx.camlight(model, mjx.kinematics(model, data.replace(qpos=qpos)))


def pixel_directions(fovy_deg, width: int, height: int) -> jax.Array:
    """`[H W, 3]` unit ray directions in the camera frame (x right, y up, looking along -z), one
    per pixel centre, row-major from the top-left pixel. `fovy_deg`: vertical field of view."""
    half_y = jnp.tan(0.5 * jnp.deg2rad(fovy_deg))
    half_x = half_y * width / height
    cols = (2.0 * (np.arange(width) + 0.5) / width - 1.0).astype(np.float32)   # -1 left .. 1 right
    rows = (1.0 - 2.0 * (np.arange(height) + 0.5) / height).astype(np.float32)  # 1 top .. -1 bottom
    x = jnp.broadcast_to(half_x * cols[None, :], (height, width))
    y = jnp.broadcast_to(half_y * rows[:, None], (height, width))
    d = jnp.stack([x, y, -jnp.ones((height, width))], -1).reshape(-1, 3)
    return d / jnp.linalg.norm(d, axis=-1, keepdims=True)


def camera_rays(model, data, camera_id: int, width: int, height: int) -> tuple[jax.Array, jax.Array]:
    """(origin `[3]` m, directions `[H W, 3]` unit, world frame) of the camera `camera_id` of a
    posed `data` (`posed_data`): pixel centres row-major from the top-left."""
    rot = data.cam_xmat[camera_id]  # columns: the camera's x, y, z axes in the world
    local = pixel_directions(model.cam_fovy[camera_id], width, height)
    return data.cam_xpos[camera_id], local @ rot.T


def safe_norm(x: jax.Array) -> jax.Array:
    """|x| with a finite derivative everywhere (the norm is floored at 1e-6 m)."""
    return jnp.sqrt(jnp.maximum(jnp.sum(x * x), _TINY))


def surface_function(geom_type: jax.Array, size: jax.Array, p: jax.Array, types: tuple[int, ...]) -> jax.Array:
    """`[]` an implicit function of a geom's surface at the point `p [3]` of its own frame: 0 on
    the surface, smooth near it. `geom_type []` (traced) picks among the branches of `types`
    (the model's ray-casted geom types, static); `size [3]` is MuJoCo's geom size. Meshes: 0
    (no gradient). Plane: z; sphere / capsule: distance to the centre / the segment minus the
    radius; ellipsoid: |p / size| - 1; box: the largest face's signed distance."""
    safe_size = jnp.where(size > 0, size, 1.0)
    branches = {
        "plane": lambda: p[2],
        "sphere": lambda: safe_norm(p) - size[0],
        "capsule": lambda: safe_norm(p - jnp.stack([0.0, 0.0, jnp.clip(p[2], -size[1], size[1])])) - size[0],
        "ellipsoid": lambda: safe_norm(p / safe_size) - 1.0,
        "box": lambda: jnp.max(jnp.abs(p) - size),
        "mesh": lambda: jnp.zeros((), p.dtype),
    }
    values = [branches[RAY_GEOMS[t]]() for t in types]
    return jnp.select([geom_type == t for t in types], values, 0.0)


def hit_distance(model, data, origin, direction, dist, geomid, types: tuple[int, ...]) -> jax.Array:
    """`[]` ray distance (m along the unit `direction [3]` from `origin [3]`) of `mjx.ray`'s hit
    (`dist []`, `geomid []`, -1 on a miss): its value exactly, its derivative by the implicit
    function theorem on the hit geom's surface (module docstring); 0 with no derivative on a
    miss."""
    hit = geomid >= 0
    g = jnp.maximum(geomid, 0)
    t0 = jax.lax.stop_gradient(jnp.where(hit, dist, 0.0))
    rot, pos = data.geom_xmat[g], data.geom_xpos[g]
    geom_type = jnp.asarray(np.asarray(model.geom_type))[g]
    f = lambda t: surface_function(geom_type, model.geom_size[g], rot.T @ (origin + t * direction - pos), types)
    value, slope = jax.jvp(f, (t0,), (jnp.ones_like(t0),))  # f at the hit, df/dt along the ray
    slope = jax.lax.stop_gradient(slope)
    correction = -value / jnp.where(jnp.abs(slope) > 1e-9, slope, 1.0)
    return t0 + jnp.where(hit, correction - jax.lax.stop_gradient(correction), 0.0)


def depth_and_geoms(model, data, camera_id: int, width: int, height: int, far: float,
                    geomgroup: tuple = ()) -> tuple[jax.Array, jax.Array]:
    """(planar depth `[H W]` m in [0, far], misses at `far`; hit geom id `[H W]` int32, -1 on a
    miss) of the camera `camera_id` of a posed `data` (`posed_data`), pixels row-major from the
    top-left. `geomgroup`: `mjx.ray`'s group mask (empty: every group)."""
    if not isinstance(model.geom_rgba, jax.core.Tracer):  # traced: the family checked its host model
        check_ray_geoms(model, geomgroup)
    mjx = mjx_module()
    model = ray_model(model)
    types = tuple(sorted({int(t) for t in np.asarray(model.geom_type)[geom_filter(model, geomgroup)]}))
    origin, directions = camera_rays(model, data, camera_id, width, height)
    forward = -data.cam_xmat[camera_id][:, 2]  # the optical axis, world frame

    def pixel(direction):
        dist, geomid = mjx.ray(model, data, origin, direction, geomgroup)
        t = hit_distance(model, data, origin, direction, dist, geomid, types)
        planar = jnp.where(geomid >= 0, t * (direction @ forward), far)
        return jnp.clip(planar, 0.0, far), geomid

    return jax.vmap(pixel)(directions)


def depth_image(model, data, camera_id: int, width: int, height: int, far: float,
                geomgroup: tuple = ()) -> jax.Array:
    """`[H, W, 1]` float32 planar depth image (m, in [0, far], misses at `far`, row 0 the top)
    of the camera `camera_id` of a posed `data` (`posed_data`); see `depth_and_geoms`."""
    depth, _ = depth_and_geoms(model, data, camera_id, width, height, far, geomgroup)
    return depth.reshape(height, width, 1).astype(jnp.float32)
