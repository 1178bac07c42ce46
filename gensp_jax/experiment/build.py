"""The one factory: a validated config (or a sweep group's configs, or a run directory's stored
config) -> the family, its trainers, the population over both, the demonstrations and the
device layout. No files are written here."""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np

from gensp_jax import evaluate as ev
from gensp_jax import sharding
from gensp_jax import sweep_vmap as sv
from gensp_jax.errors import ConfigError
from gensp_jax.experiment import memory
from gensp_jax.experiment.checkpoint import Checkpointer
from gensp_jax.experiment.config import ExperimentConfig, hybrid_updates, lane_steps, main_updates, validate
from gensp_jax.experiment.programs import ProgramCache
from gensp_jax.experiment.rundir import read_config
from gensp_jax.oracles import is_linear
from gensp_jax.population import make_population
from gensp_jax.tasks import FamilySpec, TaskFamily, family_builder
from gensp_jax.tasks.instructions import with_instruction_context
from gensp_jax.tasks.randomized import randomized, training_tasks_sampler
from gensp_jax.tasks.registry import is_ours
from gensp_jax.train import bc, ppo
from gensp_jax.train.base import Trainer, policy_state
from gensp_jax.train.diffrollout import make_diffrollout

DEMO_TRAINERS = ("bc", "bc_rl")
EXTERNAL_FAMILIES = ("mjcf", "playground")  # built from files or packages outside this package


@dataclasses.dataclass(frozen=True)
class Experiment:
    """Everything a config builds: the family (with demonstrations attached for BC), the
    generalist's trainer, the specialists' trainers (one specialist's, per embodiment) and the
    population trainer over both."""

    cfg: ExperimentConfig
    spec: FamilySpec
    train_family: TaskFamily
    generalist: Trainer
    specialists: tuple[Trainer, ...]  # one specialist per embodiment; the population vmaps each
    trainer: Trainer      # both populations, one update per call
    demos_meta: dict | None = None
    layout: sharding.Layout | None = None  # the device mesh and the state's shardings on it
    dr_generalist: Trainer | None = None   # the domain-randomization generalist (populations.dr_generalist)
    hybrids: tuple[Trainer, ...] | None = None  # the hybrid's heads, one per embodiment (populations.hybrid)

    @property
    def specialist(self) -> Trainer:
        """One specialist's trainer, for acting: every embodiment's specialist is the same network
        over the common spaces, so their `act` is one function."""
        return self.specialists[0]

    @property
    def hybrid(self) -> Trainer | None:
        """One hybrid head's trainer, for acting (one function over every embodiment, as
        `specialist`); None without a hybrid."""
        return None if self.hybrids is None else self.hybrids[0]

    def abstract_state(self):
        return jax.eval_shape(self.trainer.init, jax.random.PRNGKey(self.cfg.seed), self.train_family)


def build_trainer(cfg: ExperimentConfig, spec: FamilySpec, env, specialist: bool,
                  lanes=sharding.no_sharding) -> Trainer:
    """One member's trainer for the configured algorithm and budget: the generalist's over
    `env` (all tasks, with context), or one specialist's (`specialist`: the specialists'
    episodes, no context) over `env`, one of `spec.env`'s embodiments; `lanes` shards its lane
    batch. The policy is bound to the family's facts first (`PolicyConfig.bind`: its
    observation layout, its vocabulary)."""
    policy = cfg.policy.bind(spec)
    n, b, name = spec.train.n_tasks, cfg.budget, cfg.trainer_name
    episodes = b.specialist_episodes if specialist else b.generalist_episodes
    if name == "diffrollout":
        if env.n_actions:
            raise ConfigError("trainer.name", f"diffrollout backpropagates through the dynamics; {spec.name} "
                              "has discrete actions: use ppo, bc or bc_rl")
        return make_diffrollout(cfg.trainer, env, policy.build(env.act_dim, n, specialist=specialist), episodes,
                                policy.head_penalty, lanes)
    make = {"ppo": ppo.make_ppo, "bc_rl": bc.make_bc_rl}.get(name)
    if make is not None:  # shape constraints the schema cannot see (minibatches vs batch) raise ConfigError
        return make(cfg.trainer, env, policy, n, episodes, specialist=specialist, shard_lanes=lanes)
    return bc.make_bc(cfg.trainer, env, policy, n, specialist)


def specialist_trainers(cfg: ExperimentConfig, spec: FamilySpec,
                        layout: sharding.Layout | None = None) -> tuple[Trainer, ...]:
    """One specialist's trainer per embodiment of `spec.env` (one without several)."""
    lanes = sharding.no_sharding if layout is None else layout.specialist_lanes
    return tuple(build_trainer(cfg, spec, m, True, lanes) for m in (spec.env.members or (spec.env,)))


def build_trainers(cfg: ExperimentConfig, spec: FamilySpec,
                   layout: sharding.Layout | None = None) -> tuple[Trainer, tuple[Trainer, ...]]:
    """(generalist, specialists: one specialist's trainer per embodiment) for the configured
    algorithm and budget (`build_trainer`); with a `layout`, their lane batches are sharded over
    its mesh."""
    lanes = sharding.no_sharding if layout is None else layout.generalist_lanes
    return build_trainer(cfg, spec, spec.env, False, lanes), specialist_trainers(cfg, spec, layout)


def build_dr_generalist(cfg: ExperimentConfig, spec: FamilySpec, layout: sharding.Layout | None = None):
    """The domain-randomization generalist's trainer (`populations.dr_generalist`): the
    generalist's algorithm and budget, context `none`, each episode on a task drawn from
    `family.train_distribution`; None when not asked for."""
    if not cfg.populations.dr_generalist:
        return None
    field = "populations.dr_generalist"
    if spec.env.members is not None:
        raise ConfigError(field, f"{spec.name} holds several embodiments; a task distribution over them is "
                         "no domain randomization")
    if cfg.trainer_name in DEMO_TRAINERS:
        raise ConfigError(field, f"{cfg.trainer_name} clones an expert's demonstrations of the N tasks; the "
                         "domain-randomization generalist trains by interaction: use diffrollout or ppo")
    if cfg.train_distribution == "uniform":
        if spec.sample_task is None:
            raise ConfigError("family.train_distribution", f"{spec.name} declares no continuous task distribution; "
                             "use tasks (one of the N training tasks per episode)")
        sample = spec.sample_task
    else:
        sample = training_tasks_sampler(spec.train)
    # Told nothing of the task: no context, and one head (a multihead's would be picked by the
    # lane's task index, which under randomization says nothing of the task played).
    head = "concat" if cfg.policy.head == "multihead" else cfg.policy.head
    dr_cfg = dataclasses.replace(cfg, policy=dataclasses.replace(cfg.policy, context="none", head=head))
    lanes = sharding.no_sharding if layout is None else layout.generalist_lanes
    dr_spec = dataclasses.replace(spec, env=randomized(spec.env, sample))
    return build_trainer(dr_cfg, dr_spec, dr_spec.env, False, lanes)


def build_hybrid(cfg: ExperimentConfig, spec: FamilySpec, layout: sharding.Layout | None = None):
    """The hybrid's heads' trainers (`populations.hybrid`), one per embodiment: the specialists'
    algorithm and budget for `hybrid_updates` updates, on a policy whose shared encoder is frozen
    (its gradients stopped; `population.graft_encoder` writes the trained generalist's into it);
    None when not asked for."""
    if not cfg.populations.hybrid:
        return None
    if not cfg.policy.encoder:
        raise ConfigError("populations.hybrid", "freezes the generalist's shared encoder, and policy.encoder is "
                          "empty: give it widths (policy.encoder=[64]) or cnn")
    trainer = dataclasses.replace(cfg.trainer, updates=hybrid_updates(cfg))
    if getattr(trainer, "bc_pretrain_updates", 0) > trainer.updates:
        raise ConfigError("populations.hybrid_updates", f"{trainer.updates} is fewer than "
                          f"trainer.bc_pretrain_updates={trainer.bc_pretrain_updates}")
    heads_cfg = dataclasses.replace(cfg, trainer=trainer, policy=dataclasses.replace(cfg.policy, freeze_encoder=True))
    return specialist_trainers(heads_cfg, spec, layout)


# ----------------------------------------------------------------------------- demonstrations


def demos_meta(spec: FamilySpec, counts: list[int], expert: str, data_seed: int) -> dict:
    """The metadata saved beside recorded demonstrations (`demos.npz`)."""
    return {"family": spec.name, "n_tasks": spec.train.n_tasks, "obs_dim": spec.env.obs_dim,
            "act_dim": spec.env.act_dim, "horizon": spec.env.horizon, "demos_per_task": counts,
            "expert": expert, "data_seed": data_seed}


def _counts(cfg: ExperimentConfig, spec: FamilySpec) -> list[int]:
    return bc.demos_counts(cfg.trainer.demos_per_task, spec.train.n_tasks, cfg.trainer.demos_total)


def attach_demos(cfg: ExperimentConfig, spec: FamilySpec):
    """(the training family with the expert's demonstrations (BC, BC+RL), their metadata)."""
    t = cfg.trainer
    if t.dataset:
        demos, meta = bc.load_demos(t.dataset, spec.train.n_tasks)
        return spec.train.replace(data=demos), meta
    counts = _counts(cfg, spec)
    if t.expert_run:
        policy_fn, params, expert, record_family = specialist_expert(t.expert_run, spec)
    else:
        (policy_fn, params, expert), record_family = ev.oracle_expert(spec, spec.train), spec.train
    obs, actions = bc.record_expert(spec.env, policy_fn, params, record_family, max(counts),
                                    jax.random.PRNGKey(t.data_seed))
    demos = bc.demos_from_episodes(obs, actions, counts)
    return spec.train.replace(data=demos), demos_meta(spec, counts, expert, t.data_seed)


def attach_group_demos(cfgs, specs) -> list:
    """`attach_demos` of every point of a sweep group, the exact experts' demonstrations of all
    points recorded in one program: on the families padded to the largest N, as many episodes
    as the largest n_i, each point's own data seed; a point keeps its first N tasks and first
    n_i episodes, the ones `attach_demos` records alone (the PRNG splits are prefix-consistent)."""
    if any(c.trainer.dataset or c.trainer.expert_run for c in cfgs):
        return [attach_demos(c, s) for c, s in zip(cfgs, specs)]
    counts = [_counts(c, s) for c, s in zip(cfgs, specs)]
    n_max = max(s.train.n_tasks for s in specs)
    e_max = max(max(c) for c in counts)
    spec0 = specs[0]
    families = sv.stack([sv.pad_family(s.train, n_max) for s in specs])
    keys = np.stack([np.asarray(jax.random.PRNGKey(c.trainer.data_seed)) for c in cfgs])

    def one(family, key):
        policy_fn, params, _ = ev.oracle_expert(spec0, family)
        return bc.record_expert(spec0.env, policy_fn, params, family, e_max, key)

    obs, actions = jax.device_get(jax.jit(jax.vmap(one))(families, keys))
    expert = ev.expert_name(spec0)
    out = []
    for i, (c, s, n_i) in enumerate(zip(cfgs, specs, counts)):
        n, m = s.train.n_tasks, max(n_i)
        demos = bc.demos_from_episodes(obs[i, :n, :m], actions[i, :n, :m], n_i)
        out.append((s.train.replace(data=demos), demos_meta(s, n_i, expert, c.trainer.data_seed)))
    return out


def specialist_expert(run_dir: str, spec: FamilySpec):
    """(policy_fn, stacked specialist states `[N]`, expert name, family to record on) from the
    latest checkpoint of a finished run on the same training tasks: the expert of families
    without an exact one. Specialists see task id 0 (their context is none)."""
    try:
        exp, state, step, _ = restore_run(run_dir)
    except ConfigError as e:
        raise ConfigError("trainer.expert_run", e.message) from None
    theirs, ours = exp.spec.train, spec.train
    same = (exp.spec.name == spec.name and theirs.n_tasks == ours.n_tasks and all(
        np.allclose(np.asarray(a), np.asarray(b)) for a, b in zip(jax.tree.leaves(theirs.params),
                                                                   jax.tree.leaves(ours.params))))
    if not same:
        raise ConfigError("trainer.expert_run", f"{run_dir} trained {exp.spec.name} with N={theirs.n_tasks} on "
                         f"other task parameters; it must be a run on this family's training tasks")
    family = ours.replace(task_ids=jnp.zeros_like(ours.task_ids))
    return (ev.trainer_policy_fn(exp.specialist.act), policy_state(state.specialists),
            f"specialists of {os.path.abspath(run_dir)} (update {step})", family)


# ----------------------------------------------------------------------------- building


def build_layout(cfg: ExperimentConfig, spec: FamilySpec) -> sharding.Layout:
    """The configured mesh, after checking that every sharded axis divides by its devices."""
    layout = sharding.make_layout(cfg.mesh, spec.train.n_tasks)
    if cfg.trainer_name != "bc":  # BC has no episode batch: only its specialists are split
        field = "budget.episodes_per_task" if cfg.budget.mode == "matched_per_task" else "budget.episodes_per_update"
        sharding.check_divisible(layout, cfg.budget.generalist_episodes, cfg.budget.specialist_episodes, field,
                                 lane_steps(cfg.trainer, spec.env.horizon), getattr(cfg.trainer, "minibatches", None))
    return layout


def build_family(cfg: ExperimentConfig) -> FamilySpec:
    """The configured family. Its builder raises `ConfigError` for values it alone can judge (a
    reward table of the wrong shape); any other `ValueError` of a builder is about its values.
    With `policy.context=instruction` the families' descriptors are the tasks' instruction
    tokens (`tasks.instructions.with_instruction_context`)."""
    try:
        spec = family_builder(cfg.family, allow_targets=True)(**cfg.family_kwargs)  # `cfg` is validated
    except ConfigError:
        raise
    except ValueError as e:
        raise ConfigError("family", str(e)) from None
    if cfg.policy.context != "instruction":
        return spec
    if spec.instructions is None:
        raise ConfigError("policy.context", f"instruction: family {spec.name} declares no task instructions "
                          "(families that do: reacher_depth)")
    return with_instruction_context(spec)


def check_memory(cfg: ExperimentConfig, spec: FamilySpec | None = None, training: bool = True) -> None:
    """Refuse sizes that cannot fit the device: before the family is built (`spec` None: a bound
    from the config's numbers alone), then with the family's env (`memory`). `training=False`
    (a finished run restored for evaluation): the family's size alone; evaluations check their
    own episode counts."""
    b = cfg.budget
    lanes = b.generalist_episodes + b.n_tasks * b.specialist_episodes
    if spec is None:
        memory.check_config_sizes(b.n_tasks, lanes if training else 0,
                                  cfg.eval.episodes if training else 0)
    elif training:
        if cfg.trainer_name != "bc":  # BC plays no episodes while it trains
            memory.check_training(cfg, spec, lane_steps(cfg.trainer, spec.env.horizon),
                                  keeps_dynamics=cfg.trainer_name == "diffrollout")
        memory.check_evaluation("eval.episodes", spec, spec.train, cfg.eval.episodes, is_linear(spec), cfg.policy,
                                dr_generalist=cfg.populations.dr_generalist,
                                hybrid=cfg.populations.hybrid)


def build(cfg: ExperimentConfig, for_training: bool = True, demos: bool = True) -> Experiment:
    """Everything `cfg` describes. `for_training=False` (a finished run restored for
    evaluation): no training-size check, and BC's demonstrations are not recorded or loaded;
    `demos=False`: the caller attaches them (`build_points`)."""
    check_memory(cfg, training=for_training)
    spec = build_family(cfg)
    if spec.train.n_tasks != cfg.budget.n_tasks:
        raise ConfigError("family.n_tasks", f"the builder {cfg.family!r} returned {spec.train.n_tasks} training tasks, "
                         f"the config says {cfg.budget.n_tasks}: a builder makes the n_tasks it is given")
    check_memory(cfg, spec, training=for_training)
    layout = build_layout(cfg, spec)
    gen, specialists = build_trainers(cfg, spec, layout)
    dr = build_dr_generalist(cfg, spec, layout)
    hybrids = build_hybrid(cfg, spec, layout)
    family, meta = spec.train, None
    if cfg.trainer_name in DEMO_TRAINERS and for_training and demos:
        family, meta = attach_demos(cfg, spec)
    population = make_population(gen, specialists, spmd_axis_name=sharding.TASK_AXIS, dr_generalist=dr,
                                 hybrid=hybrids, main_updates=main_updates(cfg))
    return Experiment(cfg, spec, family, gen, specialists, population, meta, layout, dr, hybrids)


def build_points(cfgs) -> list[Experiment]:
    """Each point's `Experiment` (one point: `build`); the demonstrations of a group of several
    are recorded together (`attach_group_demos`)."""
    if len(cfgs) == 1:
        return [build(cfgs[0])]
    exps = [build(c, demos=False) for c in cfgs]
    if cfgs[0].trainer_name not in DEMO_TRAINERS:
        return exps
    attached = attach_group_demos(cfgs, [e.spec for e in exps])
    return [dataclasses.replace(e, train_family=f, demos_meta=m) for e, (f, m) in zip(exps, attached)]


def program_cache(exp: Experiment) -> ProgramCache | None:
    """The run's `ProgramCache` (`run.program_cache`), keyed by its config less `run_dir` and the
    host-side `run` settings. None when it is off, the run spans several devices or processes,
    or its family is defined outside this package's code (a user's MJCF file, a Playground env,
    a registered or `_target_` builder): the key covers this package's source only."""
    path = exp.cfg.run.program_cache
    if not path or jax.process_count() > 1 or (exp.layout is not None and exp.layout.n_devices > 1):
        return None
    if not is_ours(family_builder(exp.cfg.family, allow_targets=True)) or exp.cfg.family in EXTERNAL_FAMILIES:
        return None
    context = {k: v for k, v in dataclasses.asdict(exp.cfg).items() if k not in ("run_dir", "run")}
    context["chunk_updates"] = exp.cfg.run.chunk_updates  # the rest of `run` is host-side only
    cap = exp.cfg.run.program_cache_max_mb
    return ProgramCache(path, context, max_bytes=None if cap is None else cap * 2**20)


# ----------------------------------------------------------------------------- from a run directory

# The one `run` setting a stored config keeps when a run is restored: it is part of the run's
# identity (checkpoint steps are multiples of it). Everything else under `run` (caches, paths,
# progress, plots) belongs to the host of the invocation, never to the run directory.
STORED_RUN_KEYS = ("chunk_updates",)


def load_experiment(run_dir: str, mesh: dict | None = None, run: dict | None = None) -> tuple[Experiment, dict]:
    """(Experiment, config) of a run directory's stored config, built and not yet restored. The
    run directory is data: its config is validated like any input, and none of its host-side
    `run` settings are taken (`STORED_RUN_KEYS`); BC's demonstrations are not re-recorded.

    mesh: the `mesh` group to restore onto (default: one device, whatever the run trained on;
    orbax reshards the checkpoint into it). run: this host's `run` settings (default: the
    schema's defaults: no program or compilation cache)."""
    if not os.path.isdir(run_dir):
        raise ConfigError("run_dir", f"{run_dir} is not a directory")
    config = read_config(run_dir)
    if config is None:
        raise ConfigError("run_dir", f"{run_dir} holds no run (no config.json)")
    stored = config.get("run") if isinstance(config.get("run"), dict) else {}
    config["run"] = {**{k: stored[k] for k in STORED_RUN_KEYS if k in stored}, **(run or {})}
    config["run_dir"] = run_dir
    config["mesh"] = dict(mesh or {"devices": 1})
    return build(validate(config, allow_targets=False), for_training=False), config


def restore_state(exp: Experiment, config: dict):
    """(state, step) of the newest checkpoint in `exp`'s run directory that restores."""
    ckpt = Checkpointer(exp.cfg.run_dir, create=False)
    try:
        return ckpt.restore(exp.layout.abstract(exp.abstract_state()), config)
    finally:
        ckpt.close()


def restore_run(run_dir: str, mesh: dict | None = None, run: dict | None = None):
    """(Experiment, state, step, config) of the newest checkpoint that restores in a finished or
    stopped run (`load_experiment`, then `restore_state`)."""
    exp, config = load_experiment(run_dir, mesh, run)
    state, step = restore_state(exp, config)
    return exp, state, step, config
