"""`TaskPolicy`: the lesson's deployment interface (section 8, `double[] act(double[] state,
double[] context)`) for a trained run's generalist, its specialists, or a routed hybrid.

    policy = TaskPolicy.load("runs/lab")                 # the routed plan of deployment.json
    u = policy.act(x, policy.context(3))                 # x [obs_dim] -> action [act_dim]
    U = policy.act(X, Context(task_id=ids, descriptor=D))  # X [B, obs_dim] -> [B, act_dim]

The context is what the robot knows about its task: the index of the training task it runs
(for a new robot, the nearest training task by descriptor: `context_from_descriptor`) and the
task's raw descriptor (physical parameters, in the units of the family's `descriptor_names`).
The policy normalizes the descriptor itself, and PPO's observation normalizer is part of its
acting function, so callers feed raw observations and raw descriptors; `apply` is the batched
pure function that `export.py` serializes.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from gensp_jax.errors import ConfigError
from gensp_jax.tasks.base import descriptor_scaling
from gensp_jax.experiment.build import restore_run
from gensp_jax.train.base import policy_state

KINDS = ("generalist", "specialists", "hybrid")
POLICIES = ("deployed",) + KINDS[:2]
DEPLOYMENT_FILE = "deployment.json"


@struct.dataclass
class Context:
    """task_id `[]` or `[B]` int32 (a training task's index); descriptor `[C]` or `[B, C]` raw."""

    task_id: jax.Array
    descriptor: jax.Array


@dataclasses.dataclass(frozen=True)
class Layout:
    """Static facts a caller needs to feed the policy (and that export metadata records)."""

    family: str
    n_tasks: int
    obs_dim: int
    act_dim: int
    n_actions: int | None
    descriptor_names: tuple[str, ...]
    horizon: int
    discount: float


@struct.dataclass
class TaskPolicy:
    """Generalist and specialists of one run plus the routing between them.

    generalist: the generalist's acting state (params, aux); specialists: the same, leaves
    `[N, ...]`; use_specialist `[N]` bool: which training tasks the specialist serves (all False
    for `kind="generalist"`, all True for `"specialists"`); descriptor_loc/scale `[C]`: the
    family's descriptor standardization; train_descriptor `[N, C]` raw descriptors of the tasks.
    """

    generalist: Any
    specialists: Any
    use_specialist: jax.Array
    descriptor_loc: jax.Array
    descriptor_scale: jax.Array
    train_descriptor: jax.Array
    gen_act: Callable = struct.field(pytree_node=False)
    spec_act: Callable = struct.field(pytree_node=False)
    kind: str = struct.field(pytree_node=False)
    layout: Layout = struct.field(pytree_node=False)

    # ------------------------------------------------------------------ acting

    def apply(self, obs: jax.Array, task_id: jax.Array, descriptor: jax.Array,
              gather: bool = True) -> jax.Array:
        """Batched and pure: obs `[B, obs_dim]`, task_id `[B]` int32, descriptor `[B, C]` raw ->
        actions `[B, act_dim]` (`[B]` int32 for discrete actions).

        gather: each sample runs its own task's specialist (parameters gathered per sample,
        vmapped); False runs every specialist on the whole batch and selects (an unrolled loop
        over the N tasks, no vmap: what the ONNX converter needs, as it cannot batch flax
        layers). The same numbers either way."""
        desc = (descriptor - self.descriptor_loc) / self.descriptor_scale
        if self.kind == "generalist":
            return self._generalist(obs, task_id, desc)
        spec = self._specialist if gather else self._specialist_select
        if self.kind == "specialists":
            return spec(obs, task_id, desc)
        a_gen, a_spec = self._generalist(obs, task_id, desc), spec(obs, task_id, desc)
        return jnp.where(_expand(self.use_specialist[task_id], a_gen), a_spec, a_gen)

    def _generalist(self, obs, task_id, desc):
        # `Trainer.act` is written for one sample; PolicyNet and the distributions broadcast
        # over leading axes, so one call serves the batch (tests check it equals a vmap).
        return self.gen_act(self.generalist, obs, task_id, desc)

    def _specialist(self, obs, task_id, desc):
        mine = jax.tree.map(lambda p: p[task_id], self.specialists)
        return jax.vmap(self.spec_act)(mine, obs, jnp.zeros_like(task_id), desc)

    def _specialist_select(self, obs, task_id, desc):
        zeros = jnp.zeros_like(task_id)
        out = None
        for i in range(self.layout.n_tasks):
            a_i = self.spec_act(jax.tree.map(lambda p: p[i], self.specialists), obs, zeros, desc)
            out = a_i if out is None else jnp.where(_expand(task_id == i, a_i), a_i, out)
        return out

    def act(self, state, context) -> jax.Array:
        """The seed's `act(state, context) -> action`: state `[obs_dim]` or `[B, obs_dim]`;
        context a `Context` (a task index or `[B]` of them with raw descriptors, broadcast
        against the batch) or an int (that training task, with its own descriptor)."""
        if isinstance(context, (int, np.integer)):
            context = self.context(int(context))
        obs = jnp.asarray(state, jnp.float32)
        if obs.ndim not in (1, 2) or obs.shape[-1] != self.layout.obs_dim:
            raise ValueError(f"state: shape {tuple(obs.shape)}; expected [{self.layout.obs_dim}] or "
                             f"[B, {self.layout.obs_dim}]")
        batch = obs.shape[:-1]
        tid = jnp.broadcast_to(jnp.asarray(context.task_id, jnp.int32), batch)
        desc = jnp.broadcast_to(jnp.asarray(context.descriptor, jnp.float32),
                                batch + self.train_descriptor.shape[1:])
        self._check_task_ids(tid)
        if not batch:
            return _apply(self, obs[None], tid[None], desc[None])[0]
        return _apply(self, obs, tid, desc)

    def _check_task_ids(self, tid) -> None:
        if isinstance(tid, jax.core.Tracer):
            return
        t = np.asarray(tid)
        if t.size and (t.min() < 0 or t.max() >= self.layout.n_tasks):
            raise ValueError(f"context.task_id: {t.min()}..{t.max()} out of range; allowed 0..{self.layout.n_tasks - 1} "
                             "(a new robot: context_from_descriptor picks the nearest training task)")

    def context(self, task: int) -> Context:
        """Context of training task `task`: its index and raw descriptor."""
        if not 0 <= task < self.layout.n_tasks:
            raise ValueError(f"task: {task} out of range; allowed 0..{self.layout.n_tasks - 1}")
        return Context(task_id=jnp.int32(task), descriptor=self.train_descriptor[task])

    def context_from_descriptor(self, descriptor) -> Context:
        """Context of a robot known by its raw descriptor `[C]` or `[B, C]`: the nearest training
        task in the standardized descriptor space (how held-out tasks pick their specialist)."""
        raw = jnp.asarray(descriptor, jnp.float32)
        z = (raw - self.descriptor_loc) / self.descriptor_scale
        z_ref = (self.train_descriptor - self.descriptor_loc) / self.descriptor_scale
        d = jnp.sum((z[..., None, :] - z_ref) ** 2, axis=-1)
        return Context(task_id=jnp.argmin(d, axis=-1).astype(jnp.int32), descriptor=raw)

    # ------------------------------------------------------------------ building

    def routed(self, use_specialist) -> "TaskPolicy":
        """The same policies with another routing `[N]` bool (the kind follows from it)."""
        mask = np.asarray(use_specialist, bool)
        if mask.shape != (self.layout.n_tasks,):
            raise ValueError(f"use_specialist: shape {mask.shape}; expected ({self.layout.n_tasks},)")
        kind = "specialists" if mask.all() else ("hybrid" if mask.any() else "generalist")
        return self.replace(use_specialist=jnp.asarray(mask), kind=kind)

    @classmethod
    def from_experiment(cls, exp, state, kind: str = "generalist", use_specialist=None) -> "TaskPolicy":
        """From a built `Experiment` and its `PopulationState` (`restore_run`). `kind` generalist
        or specialists routes every task to one population; `use_specialist [N]` routes per task;
        `dr_generalist` is the run's domain-randomization generalist in the generalist's place
        (context `none`: it reads neither task id nor descriptor)."""
        if kind == "dr_generalist":
            if state.dr_generalist is None:
                raise ValueError("kind: dr_generalist, but this run trained none (populations.dr_generalist)")
            exp = dataclasses.replace(exp, generalist=exp.dr_generalist)
            state = state.replace(generalist=state.dr_generalist)
            kind = "generalist"
        if kind not in KINDS[:2] and use_specialist is None:
            raise ValueError(f"kind: unknown {kind!r}; allowed: generalist, specialists, dr_generalist (or give "
                             "use_specialist)")
        family, env = exp.spec.train, exp.spec.env
        loc, scale = descriptor_scaling(family.raw_descriptor)
        check_descriptor_scaling(family, loc, scale)
        n = family.n_tasks
        layout = Layout(family=exp.spec.name, n_tasks=n, obs_dim=env.obs_dim, act_dim=env.act_dim,
                        n_actions=env.n_actions, descriptor_names=tuple(family.descriptor_names),
                        horizon=env.horizon, discount=env.discount)
        policy = cls(generalist=_drop_counters(policy_state(state.generalist)),
                     specialists=_drop_counters(policy_state(state.specialists)),
                     use_specialist=jnp.full((n,), kind == "specialists"),
                     descriptor_loc=jnp.asarray(loc, jnp.float32), descriptor_scale=jnp.asarray(scale, jnp.float32),
                     train_descriptor=jnp.asarray(family.raw_descriptor, jnp.float32),
                     gen_act=exp.generalist.act, spec_act=exp.specialist.act, kind=kind, layout=layout)
        return policy if use_specialist is None else policy.routed(use_specialist)

    @classmethod
    def load(cls, run_dir: str, policy: str = "deployed") -> "TaskPolicy":
        """One call from a run directory (data only: nothing in it runs): restore its newest
        checkpoint that restores; `deployed` routes as its
        `deployment.json` says (written by `gensp-compare`), `generalist`/`specialists` use one
        population everywhere."""
        if policy not in POLICIES:
            raise ConfigError("policy", f"unknown {policy!r}; allowed: {', '.join(POLICIES)}")
        plan = read_deployment(run_dir) if policy == "deployed" else None
        exp, state, step, _ = restore_run(run_dir)
        if plan is None:
            return cls.from_experiment(exp, state, policy)
        if plan["step"] != step or len(plan["use_specialist"]) != exp.spec.train.n_tasks:
            raise ConfigError("policy", f"{os.path.join(run_dir, DEPLOYMENT_FILE)} routes update {plan['step']} "
                              f"({len(plan['use_specialist'])} tasks) but the newest checkpoint is update {step} "
                              f"({exp.spec.train.n_tasks} tasks); rerun gensp-compare {run_dir}")
        return cls.from_experiment(exp, state, use_specialist=plan["use_specialist"])

    # ------------------------------------------------------------------ description

    def metadata(self) -> dict:
        """JSON-ready description of inputs, outputs, normalization and routing (what a C++ or
        ROS 2 node needs to feed the exported graph)."""
        lay = self.layout
        c = int(self.train_descriptor.shape[1])
        names = list(lay.descriptor_names) or [f"descriptor_{j}" for j in range(c)]
        action = ({"name": "action", "shape": ["B"], "dtype": "int32", "kind": "discrete",
                   "n_actions": lay.n_actions} if lay.n_actions else
                  {"name": "action", "shape": ["B", lay.act_dim], "dtype": "float32", "kind": "continuous"})
        use = np.asarray(self.use_specialist).tolist()
        return {
            "format": "gensp_jax.policy", "version": 1, "policy": self.kind, "family": lay.family,
            "n_tasks": lay.n_tasks, "horizon": lay.horizon, "discount": lay.discount,
            "inputs": [
                {"name": "obs", "shape": ["B", lay.obs_dim], "dtype": "float32",
                 "layout": [f"obs_{j}" for j in range(lay.obs_dim)], "units": "raw observation as the env emits it"},
                {"name": "task_id", "shape": ["B"], "dtype": "int32",
                 "meaning": f"training task index 0..{lay.n_tasks - 1} (new robot: the nearest by descriptor)"},
                {"name": "descriptor", "shape": ["B", c], "dtype": "float32", "layout": names,
                 "units": "raw physical parameters; standardized inside the graph"},
            ],
            "outputs": [action],
            "normalization": {
                "descriptor": {"applied": "inside the graph: (descriptor - loc) / scale",
                               "loc": np.asarray(self.descriptor_loc).tolist(),
                               "scale": np.asarray(self.descriptor_scale).tolist()},
                "obs": {"generalist": obs_normalization(self.generalist),
                        "specialists": obs_normalization(self.specialists)},
            },
            "routing": {"use_specialist": use,
                        "tasks": [{"task": i, "policy": "specialist" if u else "generalist",
                                   **{n: float(v) for n, v in zip(names, np.asarray(self.train_descriptor[i]))}}
                                  for i, u in enumerate(use)]},
        }


@jax.jit
def _apply(policy: TaskPolicy, obs, task_id, descriptor):
    return policy.apply(obs, task_id, descriptor)


def _expand(mask, like):
    """`[B]` mask broadcastable against actions `like` (`[B]` or `[B, act_dim]`)."""
    return mask.reshape(mask.shape + (1,) * (like.ndim - mask.ndim))


def _drop_counters(state):
    """Acting needs params and aux; the PRNG key and step counter are training state."""
    return state.replace(key=None, step=None)


def obs_normalization(state) -> dict | None:
    """PPO's observation statistics (applied inside the graph) or None: `(obs - mean) / std`,
    clipped to +-10; `[N, obs_dim]` for specialists."""
    stats = getattr(getattr(state, "aux", None), "obs", None)
    if stats is None:
        return None
    return {"applied": "inside the graph: clip((obs - mean) / std, -10, 10)",
            "mean": np.asarray(stats.mean).tolist(), "std": np.asarray(stats.std).tolist()}


def check_descriptor_scaling(family, loc, scale) -> None:
    """The family's descriptor must be the standardized raw descriptor (`normalize_descriptor`):
    deployment re-derives it from raw values."""
    z = (np.asarray(family.raw_descriptor, np.float64) - loc) / scale
    err = float(np.max(np.abs(z - np.asarray(family.descriptor, np.float64)), initial=0.0))
    if err > 1e-4:
        raise ConfigError("family.descriptor", f"not the standardized raw descriptor (max deviation {err:.3g}); "
                         "TaskPolicy needs the family's normalize_descriptor map")


def read_deployment(run_dir: str) -> dict:
    """The routing plan `gensp-compare` wrote (`step`, `use_specialist`), checked as data."""
    path = os.path.join(run_dir, DEPLOYMENT_FILE)
    if not os.path.exists(path):
        raise ConfigError("policy", f"{run_dir} has no {DEPLOYMENT_FILE}; run gensp-compare {run_dir} to "
                          "route it, or choose generalist or specialists")
    try:
        with open(path) as f:
            plan = json.load(f)
    except (ValueError, UnicodeDecodeError, RecursionError):
        plan = None
    ok = (isinstance(plan, dict) and isinstance(plan.get("step"), int) and isinstance(plan.get("use_specialist"), list)
          and all(isinstance(u, bool) for u in plan["use_specialist"]))
    if not ok:
        raise ConfigError("policy", f"{path} is not a routing plan (step, use_specialist); rerun gensp-compare {run_dir}")
    return plan
