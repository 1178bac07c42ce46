"""Scale-out over a device mesh with JAX's own sharding: no home-made distribution.

The mesh has two named axes, `("tasks", "episodes")`, of sizes `tasks x episodes = devices`:

- generalist: parameters and optimizer state replicated; its episode (lane) batch is sharded
  over *both* axes (all devices). The gradient is a mean over lanes, so under `jit` XLA turns
  it into per-device partial sums plus an all-reduce: the reduction across devices is XLA's.
- specialists: every leaf of their state leads with `[N]`; that axis is sharded over `tasks`,
  and each specialist's own lanes over `episodes`. The vmap over specialists carries
  `spmd_axis_name="tasks"` so the lane constraints inside it name both axes.

The trainers stay single-device code: they take a `LaneSharding` (`shard_lanes`), a
`with_sharding_constraint` at the lane axis of the arrays that create the episode batch, and
`jit` gets the state's `NamedSharding`s from the outside (`Layout.jit_chunk`). On one device the
mesh is `1 x 1` and the path is the same. Multi-host: `initialize_distributed` calls
`jax.distributed.initialize()` when `mesh.distributed` is on; `jax.devices()` is then every
process's devices and the mesh spans hosts.

Checkpoints are orbax saves of the sharded arrays; `Layout.abstract` gives restore targets with
this layout's shardings, so a checkpoint written on 4 devices restores on 1 and back.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import NamedSharding, PartitionSpec as P

from gensp_jax.errors import ConfigError

AXES = ("tasks", "episodes")
TASK_AXIS, EPISODE_AXIS = AXES



@dataclasses.dataclass(frozen=True)
class MeshConfig:
    """Validated `mesh` group.

    devices: devices in the mesh: an int k (the first k of `jax.devices()`) or "all".
    tasks: mesh size along the specialists' task axis, a divisor of `devices`, or "auto"
      (gcd(n_tasks, devices): as many devices on the task axis as divide N, the rest on episodes).
    distributed: call `jax.distributed.initialize(coordinator_address, num_processes,
      process_id)` first (multi-host; None arguments are auto-detected, e.g. under SLURM).
    """

    devices: Any = 1
    tasks: Any = "auto"
    distributed: bool = False
    coordinator_address: str | None = None
    num_processes: int | None = None
    process_id: int | None = None


def _int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def mesh_config(values) -> MeshConfig:
    """The `mesh` config group (a mapping) -> `MeshConfig`; a bad value raises ConfigError."""
    fields = {f.name for f in dataclasses.fields(MeshConfig)}
    for key in values:
        if key not in fields:
            raise ConfigError(f"mesh.{key}", f"unknown key; allowed: {', '.join(sorted(fields))}")
    cfg = MeshConfig(**values)
    if not ((_int(cfg.devices) and cfg.devices > 0) or cfg.devices == "all"):
        raise ConfigError("mesh.devices", f"must be a positive integer or 'all', got {cfg.devices!r}")
    if not ((_int(cfg.tasks) and cfg.tasks > 0) or cfg.tasks == "auto"):
        raise ConfigError("mesh.tasks", f"must be a positive integer or 'auto', got {cfg.tasks!r}")
    if not isinstance(cfg.distributed, bool):
        raise ConfigError("mesh.distributed", f"must be true or false, got {cfg.distributed!r}")
    for key in ("num_processes", "process_id"):
        v = getattr(cfg, key)
        if v is not None and not (_int(v) and v >= 0):
            raise ConfigError(f"mesh.{key}", f"must be null or an integer >= 0, got {v!r}")
    if cfg.coordinator_address is not None and not isinstance(cfg.coordinator_address, str):
        raise ConfigError("mesh.coordinator_address", f"must be null or 'host:port', got {cfg.coordinator_address!r}")
    return cfg


def initialize_distributed(cfg: MeshConfig) -> None:
    """`jax.distributed.initialize()` if `cfg.distributed` (once per process, before any other
    JAX call touches the devices); a no-op on one host."""
    if not cfg.distributed:
        return
    if jax.distributed.is_initialized():
        return
    jax.distributed.initialize(coordinator_address=cfg.coordinator_address,
                               num_processes=cfg.num_processes, process_id=cfg.process_id)


@dataclasses.dataclass(frozen=True)
class LaneSharding:
    """`shard(tree, axis=0)`: `with_sharding_constraint` of every leaf's dimension `axis` (its
    lanes) over the mesh axes `axes`. Hashable, so trainers can close over it statically."""

    mesh: Any
    axes: tuple[str, ...]

    def spec(self, axis: int) -> P:
        return P(*([None] * axis), self.axes)

    def __call__(self, tree, axis: int = 0):
        sharding = NamedSharding(self.mesh, self.spec(axis))
        return jax.tree.map(lambda x: jax.lax.with_sharding_constraint(x, sharding), tree)


def no_sharding(tree, axis: int = 0):
    """The `shard_lanes` of a trainer built without a mesh."""
    return tree


def is_unsharded(shard) -> bool:
    """Whether a `shard_lanes` leaves every lane on one device (no mesh, or a mesh of one)."""
    return shard is no_sharding or (isinstance(shard, LaneSharding) and shard.mesh.size == 1)


@dataclasses.dataclass(frozen=True)
class Layout:
    """A mesh and where each part of the population state lives on it."""

    mesh: Any

    @property
    def n_devices(self) -> int:
        return int(self.mesh.devices.size)

    @property
    def tasks(self) -> int:
        return int(self.mesh.shape[TASK_AXIS])

    @property
    def episodes(self) -> int:
        return int(self.mesh.shape[EPISODE_AXIS])

    @property
    def replicated(self) -> NamedSharding:
        return NamedSharding(self.mesh, P())

    @property
    def generalist_lanes(self) -> LaneSharding:
        """The generalist's lanes: over every device of the mesh."""
        return LaneSharding(self.mesh, AXES)

    @property
    def specialist_lanes(self) -> LaneSharding:
        """One specialist's lanes: over `episodes` (the vmap adds `tasks` in front)."""
        return LaneSharding(self.mesh, (EPISODE_AXIS,))

    def state_shardings(self, abstract_state):
        """`NamedSharding`s of a `PopulationState` (or its `eval_shape`): the generalists
        replicated, every specialist leaf split along its leading `[N]` over `tasks`. A carried
        rollout (PPO's `trainer.unroll_length`: env states and per-lane records) is split by
        lanes as the collector plays them: the generalist's `[L, ...]` over every device, the
        specialists' `[N, L, ...]` also over `episodes`; a lane count that does not divide
        those devices (a group of a several-embodiment family) leaves its lanes whole."""
        dr, hybrid = abstract_state.dr_generalist, abstract_state.hybrid
        return abstract_state.replace(generalist=self.generalist_shardings(abstract_state.generalist),
                                      specialists=self.per_task_shardings(abstract_state.specialists),
                                      dr_generalist=None if dr is None else self.generalist_shardings(dr),
                                      hybrid=None if hybrid is None else self.per_task_shardings(hybrid))

    def per_task_shardings(self, state):
        """Per-task states (the specialists', the hybrid's heads): leaves `[N, ...]` over `tasks`,
        a carried rollout's lanes also over `episodes`."""
        tasks = NamedSharding(self.mesh, P(TASK_AXIS))
        out = jax.tree.map(lambda x: tasks if np.ndim(x) else self.replicated, state)
        if state.rollout is not None:
            out = out.replace(rollout=jax.tree.map(
                lambda x: self.lanes_split(x, (TASK_AXIS,), (EPISODE_AXIS,)), state.rollout))
        return out

    def generalist_shardings(self, state):
        """A generalist's state (the contextual or the domain-randomization one) replicated, its
        carried rollout's lanes over every device."""
        out = jax.tree.map(lambda _: self.replicated, state)
        if state.rollout is not None:
            out = out.replace(rollout=jax.tree.map(lambda x: self.lanes_split(x, (), AXES), state.rollout))
        return out

    def lanes_split(self, x, lead: tuple, lane_axes: tuple) -> NamedSharding:
        """`x`'s leading dims split over the mesh axes `lead`, then its lanes (the next dim) over
        `lane_axes` if they divide it."""
        devices = int(np.prod([self.mesh.shape[a] for a in lane_axes]))
        split = np.ndim(x) > len(lead) and np.shape(x)[len(lead)] % devices == 0
        return NamedSharding(self.mesh, P(*lead, lane_axes) if split else P(*lead))

    def abstract(self, abstract_state):
        """`abstract_state` with this layout's shardings: orbax restore targets."""
        return jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s),
                            abstract_state, self.state_shardings(abstract_state))

    def put(self, tree, shardings=None):
        """`tree` (host or single-device arrays, the same on every process) onto the mesh, with
        `shardings` (a matching tree or one sharding; default replicated)."""
        shardings = self.replicated if shardings is None else shardings
        if jax.process_count() == 1:
            return jax.device_put(tree, shardings)
        if isinstance(shardings, jax.sharding.Sharding):
            shardings = jax.tree.map(lambda _: shardings, tree)

        def global_array(x, s):
            x = np.asarray(x)
            return jax.make_array_from_callback(x.shape, s, lambda index: x[index])

        return jax.tree.map(global_array, tree, shardings)

    def jit_init(self, init, abstract_state):
        """`init(key, family)` jitted to produce the state already laid out on the mesh."""
        return jax.jit(init, in_shardings=(self.replicated, self.replicated),
                       out_shardings=self.state_shardings(abstract_state))

    def jit_chunk(self, chunk, abstract_state, donate: bool = True):
        """`chunk(state, family) -> (state, metrics)` jitted with the state sharded as
        `state_shardings`, the family replicated in, the (small) metrics replicated out."""
        shardings = self.state_shardings(abstract_state)
        return jax.jit(chunk, in_shardings=(shardings, self.replicated),
                       out_shardings=(shardings, self.replicated), donate_argnums=0 if donate else ())


def make_layout(cfg: MeshConfig, n_tasks: int, devices=None) -> Layout:
    """The `tasks x episodes` mesh of `cfg` over `devices` (default `jax.devices()`).
    Raises ConfigError when the devices asked for are not there or `tasks` does not fit."""
    devices = list(jax.devices() if devices is None else devices)
    n = len(devices) if cfg.devices == "all" else cfg.devices
    if n > len(devices):
        raise ConfigError("mesh.devices", f"{n} devices asked for, {len(devices)} visible "
                            f"({devices[0].platform}); use at most {len(devices)} or 'all'")
    tasks = math.gcd(n_tasks, n) if cfg.tasks == "auto" else cfg.tasks
    if n % tasks:
        raise ConfigError("mesh.tasks", f"{tasks} does not divide mesh.devices={n}; "
                            f"allowed: a divisor of {n} or 'auto'")
    if n_tasks % tasks:
        raise ConfigError("mesh.tasks", f"{tasks} does not divide n_tasks={n_tasks} (the specialists "
                            f"are split over it); allowed: a common divisor of {n} and {n_tasks}, or 'auto'")
    auto = (jax.sharding.AxisType.Auto,) * len(AXES)
    mesh = jax.make_mesh((tasks, n // tasks), AXES, axis_types=auto, devices=devices[:n])
    return Layout(mesh)


def check_divisible(layout: Layout, generalist_lanes: int, specialist_lanes: int, field: str,
                    horizon: int | None = None, minibatches: int | None = None) -> None:
    """Every sharded axis must divide by its devices, checked before anything is compiled.

    generalist_lanes / specialist_lanes: episodes per update of the generalist / of one
    specialist; `field` names the config key that sets them. With `minibatches` (PPO) the
    minibatches of `horizon x lanes / minibatches` samples are sharded the same way.
    """
    n, e = layout.n_devices, layout.episodes
    hint = "or change mesh.devices / mesh.tasks"
    if generalist_lanes % n:
        raise ConfigError(field, f"the generalist's {generalist_lanes} episodes per update do not split over "
                            f"the mesh's {n} devices; use a multiple of {n} episodes, {hint}")
    if specialist_lanes % e:
        raise ConfigError(field, f"each specialist's {specialist_lanes} episodes per update do not split over "
                            f"the mesh's episodes axis of {e} devices (mesh {layout.tasks} tasks x {e} episodes); "
                            f"use a multiple of {e}, {hint}")
    if minibatches is None:
        return
    for who, lanes, d in (("generalist", generalist_lanes, n), ("specialist", specialist_lanes, e)):
        size = horizon * lanes // minibatches
        if size % d:
            raise ConfigError("trainer.minibatches", f"{minibatches} minibatches give the {who} {size} samples each, "
                                f"which do not split over {d} devices; choose minibatches so that "
                                f"horizon x episodes / minibatches is a multiple of {d}")


def fully_addressable(tree):
    """`tree` readable by this process (`np.asarray`): as is on one host, all-gathered to host
    arrays across processes on several."""
    if jax.process_count() == 1:
        return tree
    return multihost_utils.process_allgather(tree, tiled=True)


def is_primary() -> bool:
    """The process that writes the run's files (metrics, reports, plots)."""
    return jax.process_index() == 0
