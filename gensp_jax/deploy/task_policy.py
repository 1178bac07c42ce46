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

A family whose observation has named parts (`FamilySpec.obs_layout`, e.g. joints and a depth
image) can be fed a dict of them, `policy.act({"joints": q, "depth": img}, ctx)`, flattened in
the layout's order (`flatten_observation`). An instruction policy (`policy.context=instruction`)
reads a task's sentence as token ids in the descriptor's place:
`policy.act(x, policy.instruction_context("reach the far target"))`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from gensp_jax.errors import ConfigError
from gensp_jax.tasks.base import descriptor_scaling
from gensp_jax.tasks.instructions import detokenize, tokenize
from gensp_jax.experiment.build import restore_run
from gensp_jax.policies.networks import normalized_layout
from gensp_jax.population import hybrid_trained
from gensp_jax.train.base import policy_state

KINDS = ("generalist", "specialists", "hybrid")
POLICIES = ("deployed",) + KINDS[:2] + ("hybrid",)  # hybrid: the hybrid population's heads on every task
DEPLOYMENT_FILE = "deployment.json"


@struct.dataclass
class Context:
    """task_id `[]` or `[B]` int32 (a training task's index); descriptor `[C]` or `[B, C]` raw
    (an instruction policy's: token ids `[L]` or `[B, L]`, `TaskPolicy.instruction_context`)."""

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
    obs_layout: tuple | None = None            # ((name, shape), ...): the observation's parts, in order
    vocabulary: tuple[str, ...] | None = None  # an instruction policy's words (token id = index, 0: padding)
    instruction_length: int = 0                # tokens per instruction (padded with 0)
    per_task: str = "specialist"               # what serves a routed task: its specialist, or its hybrid head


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

    def __repr__(self) -> str:  # the facts, not every parameter array
        lay = self.layout
        parts = ", ".join(f"{k} {list(v)}" for k, v in lay.obs_layout) if lay.obs_layout else f"obs [{lay.obs_dim}]"
        routed = int(np.sum(np.asarray(self.use_specialist)))
        return (f"TaskPolicy(kind={self.kind!r}, family={lay.family!r}, n_tasks={lay.n_tasks}, inputs: {parts}, "
                f"actions [{lay.n_actions or lay.act_dim}{' discrete' if lay.n_actions else ''}], "
                f"{routed} task(s) to the {lay.per_task})")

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
        if self.kind in ("specialists", "hybrid_heads"):  # every task to its per-task policy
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
        """The seed's `act(state, context) -> action`: state `[obs_dim]` or `[B, obs_dim]`, or a
        dict of the observation's parts keyed by `layout.obs_layout`'s names (each `shape` or
        `[B, *shape]`, see `flatten_observation`); context a `Context` (a task index or `[B]` of
        them with raw descriptors, broadcast against the batch) or an int (that training task,
        with its own descriptor)."""
        if isinstance(context, (int, np.integer)):
            context = self.context(int(context))
        if isinstance(state, Mapping):
            if self.layout.obs_layout is None:
                raise ValueError(f"state: a dict, but {self.layout.family}'s observation has no named parts; give "
                                 f"the flat observation [{self.layout.obs_dim}]")
            state = flatten_observation(state, self.layout.obs_layout)
        obs = jnp.asarray(state, jnp.float32)
        if obs.ndim not in (1, 2) or obs.shape[-1] != self.layout.obs_dim:
            raise ValueError(f"state: shape {tuple(obs.shape)}; expected [{self.layout.obs_dim}] or "
                             f"[B, {self.layout.obs_dim}]")
        batch = obs.shape[:-1]
        tid = jnp.broadcast_to(jnp.asarray(context.task_id, jnp.int32), batch)
        desc = jnp.broadcast_to(jnp.asarray(context.descriptor, jnp.float32),
                                batch + self.train_descriptor.shape[1:])
        self._check_task_ids(tid)
        self._check_tokens(desc)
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

    def _check_tokens(self, desc) -> None:
        """An instruction policy's descriptor must hold token ids of its vocabulary."""
        if self.layout.vocabulary is None or isinstance(desc, jax.core.Tracer):
            return
        d, v = np.asarray(desc), len(self.layout.vocabulary)
        if d.size and (np.any(d != np.round(d)) or d.min() < 0 or d.max() >= v):
            raise ValueError(f"context.descriptor: token ids must be integers 0..{v - 1} (instruction_context "
                             "tokenizes a sentence)")

    def instruction_context(self, text) -> Context:
        """Context of a task told in words (an instruction policy): `text` (a sentence, or a list
        of them for a batch) tokenized with the run's vocabulary (an unknown word: ValueError
        naming it); task_id the training task whose instruction shares the most words (what a
        hybrid routes by and a multihead picks its head by)."""
        lay = self.layout
        if lay.vocabulary is None:
            raise ValueError("instruction_context: this policy reads no instruction (policy.context is not "
                             "instruction); use context or context_from_descriptor")
        texts = [text] if isinstance(text, str) else list(text)
        tokens = np.stack([tokenize(t, lay.vocabulary, lay.instruction_length) for t in texts])
        tid = nearest_instruction(tokens, np.asarray(self.train_descriptor), len(lay.vocabulary))
        if isinstance(text, str):
            tokens, tid = tokens[0], tid[0]
        return Context(task_id=jnp.asarray(tid, jnp.int32), descriptor=jnp.asarray(tokens, jnp.float32))

    def context(self, task: int) -> Context:
        """Context of training task `task`: its index and raw descriptor."""
        if not 0 <= task < self.layout.n_tasks:
            raise ValueError(f"task: {task} out of range; allowed 0..{self.layout.n_tasks - 1}")
        return Context(task_id=jnp.int32(task), descriptor=self.train_descriptor[task])

    def context_from_descriptor(self, descriptor) -> Context:
        """Context of a robot known by its raw descriptor `[C]` or `[B, C]`: the nearest training
        task in the standardized descriptor space (how held-out tasks pick their specialist)."""
        if self.layout.vocabulary is not None:
            raise ValueError("context_from_descriptor: this policy's context is an instruction; use "
                             "instruction_context(text)")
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
        return self.replace(use_specialist=jnp.asarray(mask), kind=routing_kind(mask, self.layout.per_task))

    @classmethod
    def from_experiment(cls, exp, state, kind: str = "generalist", use_specialist=None) -> "TaskPolicy":
        """From a built `Experiment` and its `PopulationState` (`restore_run`). `kind` generalist
        or specialists routes every task to one population; `use_specialist [N]` routes per task;
        `dr_generalist` is the run's domain-randomization generalist in the generalist's place
        (context `none`: it reads neither task id nor descriptor); `hybrid` is the run's hybrid
        (the generalist's frozen encoder with a head per task) in the specialists' place, every
        task routed to its head."""
        if kind == "dr_generalist":
            if state.dr_generalist is None:
                raise ConfigError("kind", "dr_generalist, but this run trained none (populations.dr_generalist)")
            exp = dataclasses.replace(exp, generalist=exp.dr_generalist)
            state = state.replace(generalist=state.dr_generalist)
            kind = "generalist"
        per_task = "specialist"
        if kind == "hybrid":
            if not hybrid_trained(state):
                raise ConfigError("kind", "hybrid, but this run's hybrid has not trained yet (populations.hybrid: "
                                  "its heads train after trainer.updates; finish the run)" if state.hybrid is not None
                                  else "hybrid, but this run trained none (populations.hybrid)")
            exp = dataclasses.replace(exp, specialists=exp.hybrids)
            state = state.replace(specialists=state.hybrid)
            kind, per_task = "specialists", "hybrid"
        if kind not in KINDS[:2] and use_specialist is None:
            raise ConfigError("kind", f"unknown {kind!r}; allowed: generalist, specialists, dr_generalist, hybrid "
                              "(or give use_specialist)")
        family, env = exp.spec.train, exp.spec.env
        instructions = exp.spec.instructions if exp.cfg.policy.context == "instruction" else None
        if instructions is None:
            loc, scale = descriptor_scaling(family.raw_descriptor)
            check_descriptor_scaling(family, loc, scale)
            raw, names = family.raw_descriptor, tuple(family.descriptor_names)
        else:
            loc, scale, raw, names = instruction_descriptor(family, instructions)
        n = family.n_tasks
        layout = Layout(family=exp.spec.name, n_tasks=n, obs_dim=env.obs_dim, act_dim=env.act_dim,
                        n_actions=env.n_actions, descriptor_names=names, horizon=env.horizon, discount=env.discount,
                        obs_layout=normalized_layout(exp.spec.obs_layout),
                        vocabulary=None if instructions is None else tuple(instructions.vocabulary),
                        instruction_length=0 if instructions is None else int(instructions.length),
                        per_task=per_task)
        policy = cls(generalist=_drop_counters(policy_state(state.generalist)),
                     specialists=_drop_counters(policy_state(state.specialists)),
                     use_specialist=jnp.full((n,), kind == "specialists"),
                     descriptor_loc=jnp.asarray(loc, jnp.float32), descriptor_scale=jnp.asarray(scale, jnp.float32),
                     train_descriptor=jnp.asarray(raw, jnp.float32),
                     gen_act=exp.generalist.act, spec_act=exp.specialist.act, kind=kind, layout=layout)
        return policy.routed(np.full((n,), kind == "specialists") if use_specialist is None else use_specialist)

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
        use, per_task = plan_routing(plan)
        return cls.from_experiment(exp, state, "hybrid" if per_task == "hybrid" else "generalist", use_specialist=use)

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
        if lay.vocabulary is None:
            context = {"name": "descriptor", "shape": ["B", c], "dtype": "float32", "layout": names,
                       "units": "raw physical parameters; standardized inside the graph"}
            task_facts = lambda i: {n: float(v) for n, v in zip(names, np.asarray(self.train_descriptor[i]))}
        else:
            context = {"name": "instruction", "shape": ["B", lay.instruction_length], "dtype": "int32",
                       "meaning": "the task's instruction as token ids (see `instruction`)"}
            task_facts = lambda i: {"instruction": detokenize(np.asarray(self.train_descriptor[i]), lay.vocabulary)}
        return {
            "format": "gensp_jax.policy", "version": 1, "policy": self.kind, "family": lay.family,
            "n_tasks": lay.n_tasks, "horizon": lay.horizon, "discount": lay.discount,
            "inputs": obs_input_metadata(lay) + [
                {"name": "task_id", "shape": ["B"], "dtype": "int32",
                 "meaning": f"training task index 0..{lay.n_tasks - 1} (new robot: the nearest by descriptor)"},
                context,
            ],
            "outputs": [action],
            "obs_layout": None if lay.obs_layout is None else obs_parts(lay.obs_layout),
            "instruction": None if lay.vocabulary is None else {
                "vocabulary": list(lay.vocabulary), "length": lay.instruction_length, "pad_id": 0,
                "tokenize": "lower case; commas and full stops dropped; split at whitespace; each word's index in "
                            "vocabulary (an unknown word is an error); padded with 0 to length"},
            "normalization": {
                "descriptor": None if lay.vocabulary is not None else {  # token ids go in unscaled
                    "applied": "inside the graph: (descriptor - loc) / scale",
                    "loc": np.asarray(self.descriptor_loc).tolist(),
                    "scale": np.asarray(self.descriptor_scale).tolist()},
                "obs": {"generalist": obs_normalization(self.generalist),
                        "specialists": obs_normalization(self.specialists)},
            },
            "routing": {"use_specialist": use, "per_task_policy": lay.per_task,
                        "tasks": [{"task": i, "policy": lay.per_task if u else "generalist",
                                   **task_facts(i)} for i, u in enumerate(use)]},
        }


@jax.jit
def _apply(policy: TaskPolicy, obs, task_id, descriptor):
    return policy.apply(obs, task_id, descriptor)


# ----------------------------------------------------------------------------- observation parts


def has_image(obs_layout) -> bool:
    """Whether a layout `((name, shape), ...)` holds an image (a part of shape (H, W, C))."""
    return obs_layout is not None and any(len(shape) == 3 for _, shape in obs_layout)


def obs_parts(obs_layout) -> list[dict]:
    """Each part's name, shape, offset and size in the flat observation (an image's also
    `kind: image` and its `order`: row-major HWC, how it is flattened)."""
    out, offset = [], 0
    for name, shape in obs_layout:
        size = math.prod(shape)
        part = {"name": name, "shape": list(shape), "offset": offset, "size": size}
        if len(shape) == 3:
            part.update(kind="image", order="row-major HWC")
        out.append(part)
        offset += size
    return out


def obs_inputs(layout: Layout) -> tuple[tuple[str, tuple[int, ...]], ...]:
    """The exported graph's observation inputs, (name, shape past the batch axis) each: one per
    part of an observation holding an image (so an image is its own `[B, H, W, C]` input), else
    the flat `obs [B, obs_dim]`."""
    return tuple(layout.obs_layout) if has_image(layout.obs_layout) else (("obs", (layout.obs_dim,)),)


def obs_input_metadata(layout: Layout) -> list[dict]:
    """The `inputs` entries of the graph's observation inputs (`obs_inputs`)."""
    units = "raw observation as the env emits it"
    if not has_image(layout.obs_layout):
        entry = {"name": "obs", "shape": ["B", layout.obs_dim], "dtype": "float32",
                 "layout": [f"obs_{j}" for j in range(layout.obs_dim)], "units": units}
        if layout.obs_layout is not None:
            entry["parts"] = obs_parts(layout.obs_layout)
        return [entry]
    return [{**part, "shape": ["B", *part["shape"]], "dtype": "float32", "units": units}
            for part in obs_parts(layout.obs_layout)]


def flatten_observation(state: Mapping, obs_layout) -> jax.Array:
    """A dict of the observation's parts `{name: shape or [B, *shape]}` -> the flat observation
    `[obs_dim]` or `[B, obs_dim]` (parts in the layout's order, each flattened row-major).
    A missing or unknown key, a wrong shape or parts of different batches: ValueError."""
    names = [name for name, _ in obs_layout]
    missing = [n for n in names if n not in state]
    extra = [k for k in state if k not in names]
    if missing or extra:
        what = f"missing {missing[0]!r}" if missing else f"unknown key {extra[0]!r}"
        raise ValueError(f"state: {what}; the observation's parts are {', '.join(names)}")
    parts, batch = [], None
    for name, shape in obs_layout:
        x = jnp.asarray(state[name], jnp.float32)
        lead = x.shape[:max(x.ndim - len(shape), 0)]
        if tuple(x.shape[len(lead):]) != tuple(shape) or len(lead) > 1:
            raise ValueError(f"state[{name!r}]: shape {tuple(x.shape)}; expected {list(shape)} or [B, "
                             f"{', '.join(map(str, shape))}]")
        if batch is not None and lead != batch:
            raise ValueError(f"state[{name!r}]: batch {list(lead)}; the parts before it have {list(batch)}")
        batch = lead
        parts.append(x.reshape(lead + (-1,)))
    return jnp.concatenate(parts, axis=-1)


def split_observation(obs, obs_layout) -> tuple:
    """`flatten_observation`'s inverse on a batch: `[B, obs_dim]` -> `([B, *shape], ...)`."""
    out, offset = [], 0
    for _, shape in obs_layout:
        size = math.prod(shape)
        out.append(obs[:, offset:offset + size].reshape((obs.shape[0],) + tuple(shape)))
        offset += size
    return tuple(out)


# ----------------------------------------------------------------------------- instructions


def instruction_descriptor(family, instructions):
    """(loc, scale, token ids `[N, L]`, names) of an instruction policy's descriptor: the family's
    descriptor holds the training instructions' token ids (float32), fed as they are."""
    tokens = np.asarray(family.descriptor, np.float32)
    expected = np.asarray(instructions.tokens("train"), np.float32)
    if tokens.shape != expected.shape or not np.array_equal(tokens, expected):
        raise ConfigError("family.descriptor", f"an instruction policy's descriptor must be the training "
                          f"instructions' token ids {expected.shape} (InstructionSet.tokens('train')), got "
                          f"shape {tokens.shape}")
    length = tokens.shape[1]
    return (np.zeros(length, np.float32), np.ones(length, np.float32), tokens,
            tuple(f"token_{j}" for j in range(length)))


def nearest_instruction(tokens, reference, vocab_size: int) -> np.ndarray:
    """For token ids `[B, L]`: `[B]` the row of `reference [N, L]` whose bag of words is nearest
    (L1 over word counts, padding ignored; ties: the first)."""
    def counts(t):
        t = np.asarray(t, np.int64)
        rows = np.stack([np.bincount(r, minlength=vocab_size) for r in t.reshape(-1, t.shape[-1])])
        return rows[:, 1:]
    d = np.abs(counts(tokens)[:, None, :] - counts(reference)[None, :, :]).sum(-1)
    return np.argmin(d, axis=1).astype(np.int32)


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


def routing_kind(use_specialist, per_task: str = "specialist") -> str:
    """A routing's name: `generalist` (no task routed), `specialists` / `hybrid_heads` (every task
    to its specialist / hybrid head), `hybrid` (some)."""
    mask = np.asarray(use_specialist, bool)
    every = "specialists" if per_task == "specialist" else "hybrid_heads"
    return every if mask.all() else ("hybrid" if mask.any() else "generalist")


def plan_routing(plan: dict) -> tuple[list[bool], str]:
    """(use_specialist, per_task) of a `deployment.json` plan whose tasks go to the generalist and
    one kind of per-task policy (specialists or hybrid heads)."""
    chosen = plan.get("policy_per_task") or ["specialist" if u else "generalist" for u in plan["use_specialist"]]
    if "hybrid" in chosen and "specialist" in chosen:  # a TaskPolicy routes between two parameter sets
        raise ConfigError("policy", f"{DEPLOYMENT_FILE} routes tasks to specialists and to hybrid heads; load "
                          "generalist, specialists or hybrid, or route one of them per task")
    per_task = "hybrid" if "hybrid" in chosen else "specialist"
    return [c == per_task for c in chosen], per_task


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
    per_task = plan.get("policy_per_task") if ok else None
    ok = ok and (per_task is None or (isinstance(per_task, list) and len(per_task) == len(plan["use_specialist"])
                                      and all(p in ("generalist", "specialist", "hybrid") for p in per_task)
                                      and [p == "specialist" for p in per_task] == plan["use_specialist"]))
    if not ok:
        raise ConfigError("policy", f"{path} is not a routing plan (step, use_specialist); rerun gensp-compare {run_dir}")
    return plan
