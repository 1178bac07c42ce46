"""Orbax checkpoints of the full train state plus the resolved config, for exact resume.

`run_dir/checkpoints/<step>/` holds three items: `state` (the pytree), `config` (the resolved
config, JSON) and `integrity` (JSON: sha256 digests of the state's bytes and of the config,
taken at save). A restore tries the newest step first and falls back past damaged ones
(truncated or flipped data, missing files, an empty step directory): see `Checkpointer.restore`.
"""

from __future__ import annotations

import gc
import hashlib
import inspect
import json
import logging
import os
import re
import shutil
import sys

import jax
import numpy as np
from jax.experimental import multihost_utils

from gensp_jax.errors import ConfigError, NonFiniteState
from gensp_jax.experiment.config import config_diff, training_identity
from gensp_jax.sharding import fully_addressable, is_primary
from gensp_jax.train.base import without_rollout

INTEGRITY_FORMAT = 1
QUARANTINE = "damaged_checkpoints"  # beside `checkpoints/` in the run directory
# Errors that say nothing about the files: they propagate instead of marking a step damaged.
_NOT_DAMAGE = (MemoryError, jax.errors.JaxRuntimeError)


def _ocp():
    import orbax.checkpoint as ocp  # imported on use: it is the slowest import of the stack
    return ocp


class DamagedCheckpoint(Exception):
    """One step directory cannot be restored; the message is the one-line reason."""


def all_finite(tree) -> bool:
    """True when every floating leaf of `tree` is finite (host check, once per save)."""
    leaves = [np.asarray(x) for x in jax.tree.leaves(tree)]
    return all(np.all(np.isfinite(x)) for x in leaves if np.issubdtype(x.dtype, np.floating))


def nonfinite_members(state) -> list[str]:
    """Which population members hold non-finite values: "generalist", "specialist 3", ...,
    "dr_generalist", "hybrid head 2"."""
    out = [] if all_finite(state.generalist) else ["generalist"]
    dr, hybrid = getattr(state, "dr_generalist", None), getattr(state, "hybrid", None)
    return out + [f"specialist {i}" for i in _nonfinite_tasks(state.specialists)] + (
        [] if dr is None or all_finite(dr) else ["dr_generalist"]) + (
        [] if hybrid is None else [f"hybrid head {i}" for i in _nonfinite_tasks(hybrid)])


def _nonfinite_tasks(per_task) -> np.ndarray:
    """Indices i of the per-task states (leaves `[N, ...]`) holding a NaN or an inf."""
    bad = np.zeros((), bool)
    for x in jax.tree.leaves(per_task):
        x = np.asarray(x)
        if np.issubdtype(x.dtype, np.floating) and x.ndim:
            bad = bad | ~np.all(np.isfinite(x.reshape(x.shape[0], -1)), axis=1)
    return np.flatnonzero(bad)


def state_digest(tree) -> str:
    """sha256 over every leaf's dtype, shape and bytes, in tree order. `tree` must be readable
    by this process (`fully_addressable`); each leaf is copied to the host once."""
    h = hashlib.sha256()
    for x in jax.tree.leaves(tree):
        x = np.asarray(x)
        h.update(f"{x.dtype}{x.shape};".encode())
        h.update(np.ascontiguousarray(x).reshape(-1).view(np.uint8))
    return h.hexdigest()


def config_digest(config: dict) -> str:
    """sha256 of the config as the checkpoint stores it (JSON, keys sorted)."""
    canonical = json.dumps(json.loads(json.dumps(config)), sort_keys=True)
    return hashlib.sha256(canonical.encode()).hexdigest()


def leaf_signature(tree) -> list:
    """[dtype, shape] of every leaf, in tree order (arrays or `ShapeDtypeStruct`s)."""
    return [[str(x.dtype), list(x.shape)] for x in jax.tree.leaves(tree)]


def integrity_record(readable_state, config: dict) -> dict:
    """The `integrity` item saved beside `state` and `config`: the digests, and the leaves'
    dtypes and shapes (checked against the target before any array is read: orbax would cast
    a leaf of another dtype silently)."""
    return {"format": INTEGRITY_FORMAT, "sha256": state_digest(readable_state),
            "config_sha256": config_digest(config), "leaves": leaf_signature(readable_state)}


def check_signature(saved: list, targets) -> None:
    """DamagedCheckpoint naming the first leaf whose saved dtype or shape is not the target's."""
    paths = jax.tree_util.tree_leaves_with_path(targets)
    if len(saved) != len(paths):
        raise DamagedCheckpoint(f"the state has {len(saved)} leaves on disk, {len(paths)} expected")
    for (dtype, shape), (path, t) in zip(saved, paths):
        if dtype != str(t.dtype) or list(shape) != list(t.shape):
            raise DamagedCheckpoint(f"state{jax.tree_util.keystr(path)} is {dtype}{list(shape)} on disk, "
                                    f"{t.dtype}{list(t.shape)} expected")


def damage_reason(e: BaseException, limit: int = 240) -> str:
    """The innermost cause of `e` in one line, without tensorstore's spec dumps and file names
    (the line that reports it names the step directory)."""
    while e.__cause__ is not None:
        e = e.__cause__
    text = e.args[0] if isinstance(e, KeyError) and e.args and isinstance(e.args[0], str) else str(e)
    text = text.split(" [tensorstore_spec")[0].split(" See full TensorStore details")[0]
    text = re.sub(r' in OCDBT database at local file "[^"]*"', "", text)
    text = " ".join(text.split()) or type(e).__name__
    if isinstance(e, (KeyError, json.JSONDecodeError, OSError)):
        text = f"{type(e).__name__}: {text}"
    return text if len(text) <= limit else text[:limit - 3] + "..."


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


def _size(x) -> int:
    return int(np.prod(x.shape))


def storable(state):
    """`state` as orbax can write it: orbax refuses arrays of size 0 (a carried rollout of an
    MJX model without actuated contacts holds `act: [L, 0]`), so each is stored as one zero of
    its dtype; `unstored` gives the empty arrays back."""
    return jax.tree.map(lambda x: np.zeros((1,), x.dtype) if _size(x) == 0 else x, state)


def stored_targets(targets):
    """The restore targets of a `storable` state: a size-0 leaf is its one-element stand-in."""
    first = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    return jax.tree.map(lambda t: jax.ShapeDtypeStruct((1,), t.dtype, sharding=first) if _size(t) == 0 else t, targets)


def unstored(restored, targets):
    """The restored state with each size-0 leaf of `targets` made again, on its sharding."""
    return jax.tree.map(lambda x, t: jax.device_put(np.zeros(t.shape, t.dtype), t.sharding) if _size(t) == 0 else x,
                        restored, targets)


def restore_targets(abstract_state):
    """Leaves as `ShapeDtypeStruct`s with a sharding (the first device where none is given)."""
    first = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=getattr(x, "sharding", None) or first),
                        abstract_state)


def _print_stderr(line: str) -> None:
    print(line, file=sys.stderr)


def _is_orbax_leftover(unraisable) -> bool:
    """What orbax leaves behind after a failed read: the other reads' coroutines, collected
    later with their exceptions, and tensorstore callbacks into the closed event loop."""
    exc, obj = unraisable.exc_value, unraisable.object
    if isinstance(exc, RuntimeError) and str(exc) == "Event loop is closed":
        return True
    return inspect.iscoroutine(obj) and "orbax" in obj.cr_code.co_filename


class _LeftoverFilter:
    """Keeps orbax's leftovers of a failed restore (each a multi-line traceback through
    `sys.unraisablehook`, some printed from tensorstore's threads after the restore returned)
    off stderr, so that a damaged step costs one line. Installed at the first failed step and
    removed by `Checkpointer.close`; anything else goes on to the hook it replaced."""

    def __init__(self):
        self._previous = None
        self._installed = False

    def install(self) -> None:
        if not self._installed:
            self._previous, self._installed = sys.unraisablehook, True
            sys.unraisablehook = self._hook

    def _hook(self, unraisable) -> None:
        if not _is_orbax_leftover(unraisable):
            (self._previous or sys.__unraisablehook__)(unraisable)

    def flush(self) -> None:
        """Collect the failed reads' coroutines now, while the filter is on."""
        if self._installed:
            gc.collect()

    def remove(self) -> None:
        if not self._installed:
            return
        self.flush()
        if sys.unraisablehook == self._hook:  # else a hook installed since holds this one: it forwards
            sys.unraisablehook = self._previous
        self._installed = False


def _free_path(path: str) -> str:
    """`path`, or `path.1`, `path.2`, ... where it is taken: a quarantine never overwrites."""
    out, i = path, 0
    while os.path.lexists(out):
        i += 1
        out = f"{path}.{i}"
    return out


def _sync_processes(name: str) -> None:
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices(name)


class Checkpointer:
    """`run_dir/checkpoints/<step>/{state,config,integrity}`, the newest `keep` kept.

    orbax 0.12 lists every directory of `checkpoints/` whose name is an integer, whatever it
    holds (an empty one, one of garbage, one without `_CHECKPOINT_METADATA`); files, other names
    and unfinished `*.orbax-checkpoint-tmp-*` directories are not listed. Constructing it and
    `latest_step` read no array data, so they do not fail on damage: `restore` tells.
    """

    def __init__(self, run_dir: str, keep: int = 2, create: bool = True):
        ocp = _ocp()
        self.run_dir = os.path.abspath(run_dir)
        self.directory = os.path.join(self.run_dir, "checkpoints")
        # A writer (create) clears the unfinished `*.orbax-checkpoint-tmp-*` saves a kill left;
        # a reader leaves the directory as it is.
        options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=create, cleanup_tmp_directories=create)
        handlers = {"state": _state_handler(ocp), "config": ocp.JsonCheckpointHandler(),
                    "integrity": ocp.JsonCheckpointHandler()}
        # orbax logs through absl a failed write of its background save threads (a full disk) as
        # multi-line errors before `wait` raises it, and a warning for each listed step without
        # readable `_CHECKPOINT_METADATA` (it holds only timestamps); the caller reports the one
        # error that matters in one line, `restore` each unrestorable step in one line.
        self._quieted = {name: logging.getLogger(name).level for name in ("absl", "asyncio")}
        for name in self._quieted:
            logging.getLogger(name).setLevel(logging.CRITICAL)
        self._manager = ocp.CheckpointManager(self.directory, options=options, item_handlers=handlers)
        self._leftovers = _LeftoverFilter()

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def all_steps(self) -> list[int]:
        """Every listed step, oldest first (damaged ones included until quarantined)."""
        return sorted(self._manager.all_steps())

    def step_dir(self, step: int) -> str:
        return os.path.join(self.directory, str(step))

    def save(self, step: int, state, config: dict) -> None:
        """Save (asynchronously; sharded arrays are written shard by shard) with the state's
        digest; refuses a state with non-finite values (outside the carried rollout's env
        states). The digest covers the whole state, rollout included."""
        readable = fully_addressable(state)  # several hosts: the check and digest see every shard
        if not all_finite(without_rollout(readable)):
            last = self.latest_step()
            kept = "no checkpoint was written" if last is None else f"the last checkpoint is update {last}"
            raise NonFiniteState(f"non-finite values at update {step} in: "
                                 f"{', '.join(nonfinite_members(without_rollout(readable)))}; "
                                 f"not checkpointed ({kept})")
        ocp = _ocp()
        self._manager.save(step, args=ocp.args.Composite(
            state=ocp.args.PyTreeSave(storable(state)), config=ocp.args.JsonSave(config),
            integrity=ocp.args.JsonSave(integrity_record(readable, config))), force=True)

    def _read_json(self, step: int, item: str):
        ocp = _ocp()
        try:
            return self._manager.restore(step, args=ocp.args.Composite(**{item: ocp.args.JsonRestore()}))[item]
        except _NOT_DAMAGE:
            raise
        except Exception as e:
            raise DamagedCheckpoint(f"{item}: {damage_reason(e)}") from e

    def saved_config(self, step: int | None = None) -> dict:
        """The config saved in `step` (default latest); DamagedCheckpoint where it cannot be read."""
        step = self.latest_step() if step is None else step
        saved = self._read_json(step, "config")
        if not isinstance(saved, dict):
            raise DamagedCheckpoint(f"config: {type(saved).__name__} where a JSON object was saved")
        return dict(saved)

    def _integrity(self, step: int) -> dict | None:
        """The step's integrity record; None for a checkpoint written before there was one."""
        if not os.path.isdir(os.path.join(self.step_dir(step), "integrity")):
            return None
        record = self._read_json(step, "integrity")
        if not (isinstance(record, dict) and record.get("format") == INTEGRITY_FORMAT
                and isinstance(record.get("sha256"), str) and isinstance(record.get("config_sha256"), str)
                and isinstance(record.get("leaves"), list)):
            raise DamagedCheckpoint(f"integrity: not a format-{INTEGRITY_FORMAT} record")
        return record

    def _restore_state(self, step: int, targets):
        ocp = _ocp()
        stored = stored_targets(targets)
        try:
            out = self._manager.restore(step, args=ocp.args.Composite(state=ocp.args.PyTreeRestore(
                stored, restore_args=ocp.checkpoint_utils.construct_restore_args(stored))))
        except _NOT_DAMAGE:
            raise
        except Exception as e:
            raise DamagedCheckpoint(f"state: {damage_reason(e)}") from e
        return unstored(out["state"], targets)

    def restore_step(self, step: int, abstract_state, config: dict):
        """The state of `step`, verified, or DamagedCheckpoint with the reason. ConfigError
        (not damage) when the step's config, read intact, is a different training config."""
        saved = self.saved_config(step)
        integrity = self._integrity(step)
        if integrity is not None and integrity["config_sha256"] != config_digest(saved):
            raise DamagedCheckpoint("config digest mismatch")
        diff = config_diff(training_identity(saved), training_identity(config))
        if diff:
            raise ConfigError("checkpoint", f"{self.directory} was written by a different config "
                              f"(differs in: {', '.join(diff)}); use a new run_dir")
        targets = restore_targets(abstract_state)
        if integrity is not None:
            check_signature(integrity["leaves"], targets)
        state = self._restore_state(step, targets)
        if integrity is not None and integrity["sha256"] != state_digest(fully_addressable(state)):
            raise DamagedCheckpoint("state digest mismatch")
        return state

    def restore(self, abstract_state, config: dict, step: int | None = None, *, log=_print_stderr,
                quarantine: bool = False):
        """(state, step): the newest step that restores (or exactly `step`), into the structure
        of `abstract_state`, after checking that it was written by a run with the same training
        config. Leaves of `abstract_state` that carry a `sharding` (`Layout.abstract`) are
        restored into it, on any number of devices.

        A step that cannot be restored (unreadable or missing items, an empty directory, a
        state or config whose sha256 is not the one saved with it, a leaf of another shape or
        dtype) is skipped for the next older one, and once one restores, each skipped step is
        reported through `log` (default: stderr) in one line:
        `warning: checkpoint 3 in DIR cannot be restored (REASON); restored 2 instead`.
        A checkpoint written before the integrity item existed is accepted unverified (orbax
        may restore flipped bytes of its arrays silently).

        quarantine: move each skipped step's directory to `run_dir/damaged_checkpoints/<step>`
        (never deleting it; the line says where it went) so that the resumed run can save those
        steps again; for training only (evaluation leaves the run directory as it is).

        ConfigError when no step restores (`no checkpoint in DIR restores (3 tried; newest: 3:
        REASON)`, nothing logged or moved), when there is no checkpoint, when `step` is given and
        does not restore, and at once, without falling back, when a step's intact config is
        another training config.
        """
        steps = self.all_steps()[::-1] if step is None else [step]
        if not steps:
            raise ConfigError("checkpoint", f"no checkpoint in {self.directory}")
        skipped = []
        for s in steps:
            try:
                state = self.restore_step(s, abstract_state, config)
            except DamagedCheckpoint as e:
                self._leftovers.install()
                skipped.append((s, str(e)))
                continue
            self._leftovers.flush()
            self._report_skipped(skipped, s, log, quarantine)
            return state, s
        self._leftovers.flush()
        newest, reason = skipped[0]
        if step is not None:
            raise ConfigError("checkpoint", f"checkpoint {step} in {self.directory} cannot be restored ({reason})")
        raise ConfigError("checkpoint", f"no checkpoint in {self.directory} restores "
                          f"({len(skipped)} tried; newest: {newest}: {reason})")

    def _report_skipped(self, skipped, restored: int, log, quarantine: bool) -> None:
        for s, reason in skipped:
            where = f"; moved it to {self._quarantine(s)}" if quarantine else ""
            log(f"warning: checkpoint {s} in {self.directory} cannot be restored ({reason}){where}; "
                f"restored {restored} instead")
        if skipped and quarantine:
            _sync_processes("gensp_checkpoint_quarantine")
            self._manager.reload()

    def _quarantine(self, step: int) -> str:
        """Move `step`'s directory to `run_dir/damaged_checkpoints/<step>` (`<step>.1`, ... where
        taken); returns where it went. One process moves it; `_report_skipped` reloads the manager."""
        dest = os.path.join(self.run_dir, QUARANTINE, str(step))
        if not is_primary():
            return dest
        dest = _free_path(dest)
        try:
            os.makedirs(os.path.dirname(dest), exist_ok=True)
            shutil.move(self.step_dir(step), dest)
        except OSError as e:
            raise ConfigError("checkpoint", f"checkpoint {step} in {self.directory} cannot be restored and "
                              f"cannot be moved to {dest} ({damage_reason(e)}); move it away by hand") from e
        return dest

    def wait(self) -> None:
        self._manager.wait_until_finished()

    def close(self) -> None:
        try:
            self._manager.wait_until_finished()
            self._manager.close()
        finally:
            self._leftovers.remove()
            for name, level in self._quieted.items():
                logging.getLogger(name).setLevel(level)
