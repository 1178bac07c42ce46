"""Orbax checkpoints of the full train state plus the resolved config, for exact resume."""

from __future__ import annotations

import os

import jax
import numpy as np

from gensp_jax.experiment.config import ConfigError, config_diff, training_identity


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


class Checkpointer:
    """`run_dir/checkpoints/<step>/{state,config}`, the newest `keep` kept."""

    def __init__(self, run_dir: str, keep: int = 2, create: bool = True):
        ocp = _ocp()
        self.directory = os.path.abspath(os.path.join(run_dir, "checkpoints"))
        options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=create)
        self._manager = ocp.CheckpointManager(self.directory, options=options)

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def save(self, step: int, state, config: dict) -> None:
        """Save (asynchronously); refuses a state with non-finite values."""
        if not all_finite(state):
            last = self.latest_step()
            kept = "no checkpoint was written" if last is None else f"the last checkpoint is update {last}"
            raise NonFiniteState(f"non-finite values at update {step} in: {', '.join(nonfinite_members(state))}; "
                                 f"not checkpointed ({kept})")
        ocp = _ocp()
        self._manager.save(step, args=ocp.args.Composite(
            state=ocp.args.StandardSave(state), config=ocp.args.JsonSave(config)), force=True)

    def saved_config(self, step: int | None = None) -> dict:
        ocp = _ocp()
        step = self.latest_step() if step is None else step
        out = self._manager.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore()))
        return dict(out["config"])

    def restore(self, abstract_state, config: dict, step: int | None = None):
        """Restore `step` (default latest) into the structure of `abstract_state`, after checking
        that the checkpoint was written by a run with the same training config."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise ConfigError("checkpoint", f"no checkpoint in {self.directory}")
        saved = self.saved_config(step)
        diff = config_diff(training_identity(saved), training_identity(config))
        if diff:
            raise ConfigError("checkpoint", f"{self.directory} was written by a different config "
                              f"(differs in: {', '.join(diff)}); use a new run_dir")
        ocp = _ocp()
        out = self._manager.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract_state)))
        return out["state"], step

    def wait(self) -> None:
        self._manager.wait_until_finished()

    def close(self) -> None:
        self._manager.wait_until_finished()
        self._manager.close()
