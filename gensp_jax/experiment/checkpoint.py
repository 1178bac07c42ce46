"""Orbax checkpoints of the full train state plus the resolved config, for exact resume."""

from __future__ import annotations

import os

import jax
import numpy as np

from gensp_jax.experiment.config import ConfigError, config_diff, training_identity
from gensp_jax.sharding import fully_addressable
from gensp_jax.train.base import without_rollout


def _ocp():
    import orbax.checkpoint as ocp  # imported on use: it is the slowest import of the stack
    return ocp


class NonFiniteState(FloatingPointError):
    """The train state holds NaN or inf: it is never written into a checkpoint."""


def all_finite(tree) -> bool:
    """True when every floating leaf of `tree` is finite (host check, once per save)."""
    leaves = [np.asarray(x) for x in jax.tree.leaves(tree)]
    return all(np.all(np.isfinite(x)) for x in leaves if np.issubdtype(x.dtype, np.floating))


def nonfinite_members(state) -> list[str]:
    """Which population members hold non-finite values: "generalist", "specialist 3", ..."""
    out = [] if all_finite(state.generalist) else ["generalist"]
    bad = np.zeros((), bool)
    for x in jax.tree.leaves(state.specialists):
        x = np.asarray(x)
        if np.issubdtype(x.dtype, np.floating) and x.ndim:
            bad = bad | ~np.all(np.isfinite(x.reshape(x.shape[0], -1)), axis=1)
    return out + [f"specialist {i}" for i in np.flatnonzero(bad)]


def _state_handler(ocp):
    """The train state's pytree handler: each array shard is written by one replica. (orbax's
    default on CPU splits replicated arrays across replicas, compiling a slice per leaf and
    device at the first save; for states this small there is nothing to win.)"""
    th = ocp.type_handlers
    scalar = th.ScalarHandler()
    registry = th.create_type_handler_registry(
        (jax.Array, th.ArrayHandler(use_replica_parallel=False)), (np.ndarray, th.NumpyHandler()),
        (np.number, scalar), (int, scalar), (float, scalar))
    return ocp.PyTreeCheckpointHandler(type_handler_registry=registry)


def restore_targets(abstract_state):
    """Leaves as `ShapeDtypeStruct`s with a sharding (the first device where none is given)."""
    first = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=getattr(x, "sharding", None) or first),
                        abstract_state)


class Checkpointer:
    """`run_dir/checkpoints/<step>/{state,config}`, the newest `keep` kept."""

    def __init__(self, run_dir: str, keep: int = 2, create: bool = True):
        ocp = _ocp()
        self.directory = os.path.abspath(os.path.join(run_dir, "checkpoints"))
        options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=create)
        handlers = {"state": _state_handler(ocp), "config": ocp.JsonCheckpointHandler()}
        self._manager = ocp.CheckpointManager(self.directory, options=options, item_handlers=handlers)

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def save(self, step: int, state, config: dict) -> None:
        """Save (asynchronously; sharded arrays are written shard by shard); refuses a state
        with non-finite values (outside the carried rollout's env states)."""
        readable = fully_addressable(without_rollout(state))  # several hosts: the check sees every shard
        if not all_finite(readable):
            last = self.latest_step()
            kept = "no checkpoint was written" if last is None else f"the last checkpoint is update {last}"
            raise NonFiniteState(f"non-finite values at update {step} in: {', '.join(nonfinite_members(readable))}; "
                                 f"not checkpointed ({kept})")
        ocp = _ocp()
        self._manager.save(step, args=ocp.args.Composite(
            state=ocp.args.PyTreeSave(state), config=ocp.args.JsonSave(config)), force=True)

    def saved_config(self, step: int | None = None) -> dict:
        ocp = _ocp()
        step = self.latest_step() if step is None else step
        out = self._manager.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore()))
        return dict(out["config"])

    def restore(self, abstract_state, config: dict, step: int | None = None):
        """Restore `step` (default latest) into the structure of `abstract_state`, after checking
        that the checkpoint was written by a run with the same training config. Leaves of
        `abstract_state` that carry a `sharding` (`Layout.abstract`) are restored into it, on any
        number of devices."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise ConfigError("checkpoint", f"no checkpoint in {self.directory}")
        saved = self.saved_config(step)
        diff = config_diff(training_identity(saved), training_identity(config))
        if diff:
            raise ConfigError("checkpoint", f"{self.directory} was written by a different config "
                              f"(differs in: {', '.join(diff)}); use a new run_dir")
        ocp = _ocp()
        targets = restore_targets(abstract_state)
        out = self._manager.restore(step, args=ocp.args.Composite(state=ocp.args.PyTreeRestore(
            targets, restore_args=ocp.checkpoint_utils.construct_restore_args(targets))))
        return out["state"], step

    def wait(self) -> None:
        self._manager.wait_until_finished()

    def close(self) -> None:
        self._manager.wait_until_finished()
        self._manager.close()
