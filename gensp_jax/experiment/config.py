"""The experiment config schema: one validation pass from the composed (Hydra) dict to frozen,
typed objects, before anything is built or compiled.

Every error is a `ConfigError` whose message is one line naming the field and what is allowed.
The validated `ExperimentConfig` is never mutated; derived numbers live in `Budget`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import inspect
import os
from typing import Any, Mapping

from gensp_jax.errors import ConfigError, bounded, check_finite_tree, check_range, field_range
from gensp_jax.policies.networks import ACTIVATIONS, CNN, CONTEXTS, HEADS, PolicyConfig, is_internal
from gensp_jax.sharding import MeshConfig, mesh_config
from gensp_jax.tasks import PARAMETER_RANGES, TASK_LISTS, TRAIN_DISTRIBUTIONS, family_builder
from gensp_jax.train.bc import BCConfig, BCRLConfig
from gensp_jax.train.diffrollout import SAMPLINGS, SCHEDULES, DiffRolloutConfig
from gensp_jax.train.ppo import ADV_NORMS, LOG_STDS, PPOConfig

TRAINERS = {"diffrollout": DiffRolloutConfig, "ppo": PPOConfig, "bc": BCConfig, "bc_rl": BCRLConfig}
BUDGET_MODES = ("matched_per_task", "matched_total")
TOP_LEVEL_KEYS = ("name", "seed", "run_dir", "family", "policy", "trainer", "budget", "populations", "run", "eval",
                  "mesh", "logger", "hydra")
SPLITS = ("train", "heldout")


@dataclasses.dataclass(frozen=True)
class Budget:
    """The stated, matched data budget per update.

    mode: matched_per_task (each specialist gets as many episodes of its task as the
    generalist sees of that task) or matched_total (the generalist's episodes per update are
    split across the N tasks; each specialist gets 1/N of them). Either way both populations
    run the same number of env steps per update.
    """

    mode: str
    generalist_episodes: int
    specialist_episodes: int
    n_tasks: int

    def as_dict(self, updates: int, lane_steps: int) -> dict:
        """The stated budget of `updates` updates in which each episode lane plays `lane_steps`
        env steps (the function `lane_steps` of the trainer config)."""
        per_update = self.generalist_episodes + self.n_tasks * self.specialist_episodes
        return {
            "mode": self.mode,
            "generalist_episodes_per_update": self.generalist_episodes,
            "specialist_episodes_per_update": self.specialist_episodes,
            "generalist_episodes_per_task_per_update": self.generalist_episodes / self.n_tasks,
            "updates": updates,
            "env_steps_per_lane_per_update": lane_steps,
            "env_steps_generalist": updates * self.generalist_episodes * lane_steps,
            "env_steps_specialists": updates * self.n_tasks * self.specialist_episodes * lane_steps,
            "env_steps_total": updates * per_update * lane_steps,
        }


@dataclasses.dataclass(frozen=True)
class RunConfig:
    chunk_updates: int = 20
    checkpoint_every_chunks: int = 5
    keep_checkpoints: int = 2
    progress: bool = True
    plots: bool = True
    compilation_cache: str | None = None
    program_cache: str | None = None
    program_cache_max_mb: int | None = None  # None: no limit


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    episodes: int = bounded(4096, ge=2)  # per task; a standard error needs two
    seed: int = bounded(1234, ge=0, lt=2**63)


@dataclasses.dataclass(frozen=True)
class PopulationsConfig:
    """What is trained beside the contextual generalist and the N specialists.

    dr_generalist: the field's usual generalist as a baseline: context `none`, each episode on
    task parameters drawn from `family.train_distribution`, as many episodes per update as the
    generalist; evaluated on the same tasks, in the same report.
    hybrid: the lesson's deployment hybrid as a third population: the trained generalist's
    shared encoder f_phi frozen, a per-task head (a specialist's head, vmapped over the tasks)
    trained on its features by the same trainer and budget as the specialists, for
    `hybrid_updates` updates (None: trainer.updates) after the first phase, in the same
    program."""

    dr_generalist: bool = False
    hybrid: bool = False
    hybrid_updates: int | None = None  # None: trainer.updates


def main_updates(cfg: "ExperimentConfig") -> int:
    """Updates of the first phase: the generalist, the specialists (and the DR generalist)."""
    return cfg.trainer.updates


def total_updates(cfg: "ExperimentConfig") -> int:
    """A run's updates: the first phase's, then the hybrid's heads' (`populations.hybrid`)."""
    return cfg.trainer.updates + hybrid_updates(cfg)


def hybrid_updates(cfg: "ExperimentConfig") -> int:
    """Updates of the hybrid's per-task heads after the generalist has trained (0: no hybrid)."""
    p = cfg.populations
    if not p.hybrid:
        return 0
    return cfg.trainer.updates if p.hybrid_updates is None else p.hybrid_updates


@dataclasses.dataclass(frozen=True)
class TensorBoardConfig:
    dir: str | None = None  # None: RUN_DIR/tensorboard


WANDB_MODES = ("online", "offline", "disabled")


@dataclasses.dataclass(frozen=True)
class WandbConfig:
    project: str = "gensp_jax"
    entity: str | None = None
    group: str | None = None
    tags: tuple = ()
    mode: str = "online"
    dir: str | None = None  # None: RUN_DIR


@dataclasses.dataclass(frozen=True)
class LoggerConfig:
    """Where each chunk's metrics row goes besides `RUN_DIR/metrics.jsonl` (always written: plots
    and resume read it): TensorBoard, Weights & Biases (None: not used). Host-only: not part of
    a run's training identity."""

    tensorboard: TensorBoardConfig | None = None
    wandb: WandbConfig | None = None


def _logger(values) -> LoggerConfig:
    """The `logger` group: keys `jsonl`, `tensorboard`, `wandb` (one per selected option:
    `logger=[tensorboard,wandb]`)."""
    if values is None:
        return LoggerConfig()
    if not isinstance(values, Mapping):
        raise ConfigError("logger", f"must be a mapping of loggers, got {values!r}")
    allowed = ("jsonl", "tensorboard", "wandb")
    for key in values:
        if key not in allowed:
            raise ConfigError(f"logger.{key}", f"unknown logger; allowed: {', '.join(allowed)}")
    sub = lambda cls, key: None if key not in values else _dataclass_from(cls, f"logger.{key}", values[key] or {},
                                                                          skip=())
    out = LoggerConfig(tensorboard=sub(TensorBoardConfig, "tensorboard"), wandb=sub(WandbConfig, "wandb"))
    if out.wandb is not None:
        _choice("logger.wandb.mode", out.wandb.mode, WANDB_MODES)
    return out


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    name: str
    seed: int
    run_dir: str
    family: str
    family_kwargs: Mapping[str, Any]
    policy: PolicyConfig
    trainer_name: str
    trainer: DiffRolloutConfig | PPOConfig | BCConfig | BCRLConfig
    budget: Budget
    run: RunConfig
    eval: EvalConfig
    mesh: MeshConfig = MeshConfig()
    populations: PopulationsConfig = PopulationsConfig()
    train_distribution: str = "uniform"
    logger: LoggerConfig = LoggerConfig()


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _positive_int(field: str, v) -> int:
    if not _is_int(v) or v <= 0:
        raise ConfigError(field, f"must be a positive integer, got {v!r}")
    return v


def _choice(field: str, v, allowed) -> str:
    if v not in allowed:
        raise ConfigError(field, f"unknown {v!r}; allowed: {', '.join(allowed)}")
    return v


def _check_type(field: str, value, default):
    """`value` must have the kind of `default` (a number for a float, a list for a tuple...);
    a `None` default accepts anything. Returns the value with lists turned into tuples."""
    if default is None:
        return tuple(value) if isinstance(value, list) else value
    if isinstance(value, int) and not isinstance(value, bool) and not -2**63 <= value < 2**63:
        raise ConfigError(field, f"must fit in 64 bits, got {value!r}")
    if isinstance(default, bool):
        ok, kind = isinstance(value, bool), "true or false"
    elif isinstance(default, int):
        ok, kind = _is_int(value), "an integer"
    elif isinstance(default, float):
        ok, kind = isinstance(value, (int, float)) and not isinstance(value, bool), "a number"
    elif isinstance(default, str):
        ok, kind = isinstance(value, str), "a string"
    elif isinstance(default, tuple):
        ok, kind = isinstance(value, (list, tuple)), "a list"
    else:
        ok, kind = True, ""
    if not ok:
        raise ConfigError(field, f"must be {kind}, got {value!r}")
    if isinstance(default, float):
        return float(check_range(field, value))
    return tuple(value) if isinstance(value, list) else value


def _dataclass_from(cls, group: str, values: Mapping, skip=("name",)):
    """Build `cls` from `values`, rejecting unknown keys and values of the wrong kind (fields
    marked internal, set by code alone, are unknown keys here)."""
    fields = {f.name: f for f in dataclasses.fields(cls) if not is_internal(f)}
    kwargs = {}
    for key, v in values.items():
        if key in skip:
            continue
        if key not in fields:
            raise ConfigError(f"{group}.{key}", f"unknown key; allowed: {', '.join(fields)}")
        untyped = fields[key].type in ("object", "Any")  # e.g. an int or a per-task list
        if fields[key].type == "str | None" and not (v is None or isinstance(v, str)):
            raise ConfigError(f"{group}.{key}", f"must be a path or null, got {v!r}")
        kwargs[key] = (tuple(v) if isinstance(v, list) else v) if untyped else _check_type(
            f"{group}.{key}", v, fields[key].default)
        allowed = field_range(fields[key])
        if allowed is not None and kwargs[key] is not None:
            check_range(f"{group}.{key}", kwargs[key], allowed)
    return cls(**kwargs)


def _builder_params(name: str, allow_targets: bool = False):
    """The keyword parameters of the family builder `name` names (None: it takes any keyword)."""
    builder = family_builder(name, allow_targets)
    params = inspect.signature(builder).parameters
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return None
    return params


def _family(values: Mapping, allow_targets: bool = False) -> tuple[str, dict, str]:
    """(the family's name or `module:function` target, the builder's keywords, the training
    distribution of a domain-randomization generalist)."""
    values = dict(values)
    target, name = values.pop("_target_", None), values.pop("name", None)
    if target is not None and name is not None:
        raise ConfigError("family._target_", f"names a Python family beside family.name={name!r}: give one "
                          "(gensp-train family._target_=... starts from the empty family group `python`)")
    if target is not None:
        if not isinstance(target, str) or ":" not in target:
            raise ConfigError("family._target_", f"must be 'module:function', got {target!r}")
        name = target
    if not isinstance(name, str):
        raise ConfigError("family.name", "missing; give a family (family=NAME) or family._target_=module:function")
    params = _builder_params(name, allow_targets)
    distribution = _choice("family.train_distribution", values.pop("train_distribution", "uniform"),
                           TRAIN_DISTRIBUTIONS)
    if params is not None and "n_tasks" not in params and "tasks" not in params:
        raise ConfigError("family", f"the builder {name!r} takes no n_tasks keyword: a family builder takes n_tasks "
                          "(the number of training tasks)")
    for key, v in values.items():
        if params is not None and key not in params:
            raise ConfigError(f"family.{key}", f"unknown key for {name}; allowed: {', '.join(params)}")
        default = params[key].default if params is not None else None
        values[key] = _check_type(f"family.{key}", v, None if default is inspect.Parameter.empty else default)
        if isinstance(default, tuple) and default and all(isinstance(x, str) for x in default):
            if not all(isinstance(x, str) for x in values[key]):  # a list of names (mjcf's observe)
                raise ConfigError(f"family.{key}", f"must be a list of names, got {list(values[key])!r}")
        else:
            check_finite_tree(f"family.{key}", values[key])
        if key in PARAMETER_RANGES and values[key] is not None:
            check_range(f"family.{key}", values[key], PARAMETER_RANGES[key])
        if key in TASK_LISTS and values[key] is not None and (not isinstance(values[key], (list, tuple))
                                                              or len(values[key]) == 0):
            raise ConfigError(f"family.{key}", f"must be a list of at least one task (null: the default), "
                              f"got {values[key]!r}")
    for key in ("n_tasks", "horizon"):
        if values.get(key) is not None:
            _positive_int(f"family.{key}", values[key])
    gamma = values.get("gamma")
    if gamma is not None and not (0.0 < float(gamma) <= 1.0):
        raise ConfigError("family.gamma", f"must be in (0, 1], got {gamma!r}")
    _family_consistency(name, params or {}, values)
    return name, values, distribution


def _family_consistency(name: str, params, values: Mapping) -> None:
    """Checks across a family's keywords: ordered ranges, and linear families whose optimum is
    not identically zero (a relative regret divides by it)."""
    get = lambda key: values.get(key, params[key].default if key in params else None)
    if "a_min" in params and get("a_values") is None and not get("a_min") <= get("a_max"):
        raise ConfigError("family.a_min", f"must be <= family.a_max={get('a_max')!r}, got {get('a_min')!r}")
    if "x0_std" in params and "noise_std" in params and get("x0_std") == 0 and get("noise_std") == 0:
        raise ConfigError("family.x0_std", f"{name} with x0_std = noise_std = 0 never leaves x = 0 (every "
                          "return is 0): give one of them a value > 0")


def _encoder(v):
    """`policy.encoder`: a list of positive MLP widths (a tuple) or exactly "cnn"."""
    if v == CNN:
        return CNN
    if isinstance(v, (list, tuple)) and all(_is_int(w) and w > 0 for w in v):
        return tuple(v)
    raise ConfigError("policy.encoder", f"must be a list of positive integers (MLP widths) or \"{CNN}\", got {v!r}")


def _cnn_sizes(policy: PolicyConfig) -> None:
    """The conv stack's lists: one channel count, kernel and stride per convolution."""
    n = len(policy.cnn_channels)
    for key in ("cnn_channels", "cnn_kernels", "cnn_strides"):
        sizes = getattr(policy, key)
        if not sizes or not all(_is_int(v) and v > 0 for v in sizes):
            raise ConfigError(f"policy.{key}", f"must be a list of at least one positive integer, got {list(sizes)!r}")
        if len(sizes) != n:
            raise ConfigError(f"policy.{key}", f"{len(sizes)} entries; policy.cnn_channels has {n} (one per "
                              "convolution)")
    for width in policy.cnn_dense:
        _positive_int("policy.cnn_dense", width)


def _policy(values: Mapping) -> PolicyConfig:
    values = dict(values)
    encoder = _encoder(values.pop("encoder", ()))
    policy = dataclasses.replace(_dataclass_from(PolicyConfig, "policy", values), encoder=encoder)
    _choice("policy.context", policy.context, CONTEXTS)
    _choice("policy.head", policy.head, HEADS)
    _choice("policy.activation", policy.activation, tuple(ACTIVATIONS))
    for key in ("head_hidden", "context_hidden"):
        for width in getattr(policy, key):
            _positive_int(f"policy.{key}", width)
    _cnn_sizes(policy)
    return policy


def _foreign_trainer_keys(name: str, values: Mapping) -> None:
    """Refuse, naming them all, keys of another trainer's schema: what an experiment written for
    that trainer sets when `trainer=` picks another (`experiment=reacher_ppo trainer=diffrollout`)."""
    own = {f.name for f in dataclasses.fields(TRAINERS[name])}
    foreign = [k for k in values if k != "name" and k not in own
               and any(k in {f.name for f in dataclasses.fields(cls)} for cls in TRAINERS.values())]
    if foreign:
        drop = " ".join(f"~trainer.{k}" for k in foreign)
        raise ConfigError(f"trainer.{foreign[0]}", f"{', '.join(foreign)}: not keys of trainer {name} (another "
                          f"trainer's, set by the experiment's trainer block?): drop them ({drop}) or choose an "
                          f"experiment for {name}")


def _trainer(values: Mapping):
    name = _choice("trainer.name", values.get("name"), tuple(TRAINERS))
    _foreign_trainer_keys(name, values)
    trainer = _dataclass_from(TRAINERS[name], "trainer", values)  # with each field's declared range
    has = lambda key: hasattr(trainer, key)
    choices = {"lr_schedule": SCHEDULES, "task_sampling": SAMPLINGS, "log_std": LOG_STDS,
               "advantage_norm": ADV_NORMS}
    for key, allowed in choices.items():
        if has(key):
            _choice(f"trainer.{key}", getattr(trainer, key), allowed)
    if has("bc_pretrain_updates") and trainer.bc_pretrain_updates > trainer.updates:
        raise ConfigError("trainer.bc_pretrain_updates",
                          f"must be <= trainer.updates={trainer.updates}, got {trainer.bc_pretrain_updates!r}")
    if has("demos_per_task"):
        counts = trainer.demos_per_task
        if not all(_is_int(c) and c >= 1 for c in (counts if isinstance(counts, tuple) else (counts,))):
            raise ConfigError("trainer.demos_per_task", f"must be a positive integer or a list of them, got {counts!r}")
    return name, trainer


def _check_hybrid(populations: PopulationsConfig, trainer, run: RunConfig) -> None:
    if populations.hybrid and populations.hybrid_updates is not None:
        _positive_int("populations.hybrid_updates", populations.hybrid_updates)
        if populations.hybrid_updates % run.chunk_updates:
            raise ConfigError("run.chunk_updates", f"{run.chunk_updates} must divide populations.hybrid_updates="
                              f"{populations.hybrid_updates} (a chunk never spans the two phases)")
    if populations.hybrid and getattr(trainer, "normalize_obs", False):
        raise ConfigError("populations.hybrid", "the frozen encoder reads observations through the generalist's "
                          "normalizer, which trainer.normalize_obs=true keeps updating: set it false")


def lane_steps(trainer, horizon: int) -> int:
    """Env steps each episode lane plays per update: the trainer's `unroll_length` (PPO), else the
    whole horizon."""
    return getattr(trainer, "unroll_length", 0) or horizon


def _budget(values: Mapping, n_tasks: int) -> Budget:
    mode = _choice("budget.mode", values.get("mode"), BUDGET_MODES)
    allowed = ("mode", "episodes_per_task", "episodes_per_update")
    for key in values:
        if key not in allowed:
            raise ConfigError(f"budget.{key}", f"unknown key; allowed: {', '.join(allowed)}")
    if mode == "matched_per_task":
        e = _positive_int("budget.episodes_per_task", values.get("episodes_per_task"))
        return Budget(mode, n_tasks * e, e, n_tasks)
    total = _positive_int("budget.episodes_per_update", values.get("episodes_per_update"))
    if total % n_tasks:
        raise ConfigError("budget.episodes_per_update",
                          f"{total} does not divide among n_tasks={n_tasks}; use a multiple of {n_tasks}")
    return Budget(mode, total, total // n_tasks, n_tasks)


def family_n_tasks(name: str, kwargs: Mapping, allow_targets: bool = False) -> int:
    """N of a family config without building it (explicit value lists win over n_tasks)."""
    for key in ("a_values", "tasks"):
        if kwargs.get(key) is not None:
            return len(kwargs[key])
    if "n_tasks" in kwargs:
        return int(kwargs["n_tasks"])
    params = _builder_params(name, allow_targets) or {}
    default = params["n_tasks"].default if "n_tasks" in params else inspect.Parameter.empty
    if not _is_int(default):
        raise ConfigError("family.n_tasks", f"the builder {name!r} has no default n_tasks: give family.n_tasks")
    return default


def validate(cfg: Mapping, allow_targets: bool = False) -> ExperimentConfig:
    """The composed config (a plain dict, interpolations resolved) -> `ExperimentConfig`.
    allow_targets: the config is the user's own, given on this command line, so its
    `family._target_` may name any `module:function`; else (a config read from a run directory,
    the default) only one a registered entry point names (`tasks.registry`)."""
    for key in cfg:
        if key not in TOP_LEVEL_KEYS:
            raise ConfigError(str(key), f"unknown key; allowed: {', '.join(TOP_LEVEL_KEYS)}")
    for group in ("family", "policy", "trainer", "budget"):
        if not isinstance(cfg.get(group), Mapping):
            raise ConfigError(group, "missing config group")
    family, family_kwargs, distribution = _family(cfg["family"], allow_targets)
    n_tasks = family_n_tasks(family, family_kwargs, allow_targets)
    populations = _dataclass_from(PopulationsConfig, "populations", cfg.get("populations") or {}, skip=())
    _positive_int("family.n_tasks", n_tasks)
    trainer_name, trainer = _trainer(cfg["trainer"])
    run = _dataclass_from(RunConfig, "run", cfg.get("run", {}), skip=())
    _positive_int("run.chunk_updates", run.chunk_updates)
    _positive_int("run.checkpoint_every_chunks", run.checkpoint_every_chunks)
    _positive_int("run.keep_checkpoints", run.keep_checkpoints)
    if run.program_cache_max_mb is not None:
        _positive_int("run.program_cache_max_mb", run.program_cache_max_mb)
    if trainer.updates % run.chunk_updates:
        raise ConfigError("run.chunk_updates", f"{run.chunk_updates} must divide trainer.updates="
                          f"{trainer.updates} (every chunk runs the same compiled program)")
    _check_hybrid(populations, trainer, run)
    evaluation = _dataclass_from(EvalConfig, "eval", cfg.get("eval", {}), skip=())
    seed = cfg.get("seed", 0)
    if not _is_int(seed) or not 0 <= seed < 2**63:
        raise ConfigError("seed", f"must be an integer in [0, 2**63), got {seed!r}")
    run_dir = cfg.get("run_dir")
    if not isinstance(run_dir, str) or not run_dir:
        raise ConfigError("run_dir", f"must be a directory path, got {run_dir!r}")
    return ExperimentConfig(
        name=str(cfg.get("name", "experiment")), seed=seed, run_dir=run_dir, family=family,
        family_kwargs=family_kwargs, policy=_policy(cfg["policy"]), trainer_name=trainer_name,
        trainer=trainer, budget=_budget(cfg["budget"], n_tasks), run=run, eval=evaluation,
        mesh=mesh_config(cfg.get("mesh") or {}), populations=populations, train_distribution=distribution,
        logger=_logger(cfg.get("logger")),
    )


def file_sha256(path: str) -> str:
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def pin_files(config: Mapping) -> dict:
    """A composed config with the inputs that live in files pinned (`family=mjcf`'s `xml` made
    absolute and its contents' sha256 recorded as `xml_sha256`), so its run directory restores
    the same model from any working directory and a changed file is refused (the builder checks
    the digest; a resume sees it differ)."""
    config = dict(config)
    family = config.get("family")
    if isinstance(family, Mapping) and family.get("name") == "mjcf" and isinstance(family.get("xml"), str):
        family = {**family, "xml": os.path.abspath(os.path.expanduser(family["xml"]))}
        if family.get("xml_sha256") is None and os.path.isfile(family["xml"]):
            family["xml_sha256"] = file_sha256(family["xml"])
        config["family"] = family
    return config


# Keys whose change does not change the numbers a resumed run produces (a different mesh
# changes them only to float rounding: the order of the cross-device sums).
RESUMABLE_KEYS = ("run_dir", "run", "eval", "name", "hydra", "mesh", "logger")


def training_identity(cfg: Mapping) -> dict:
    """The part of a config that must match for a checkpoint to be resumed or restored (a run
    written before `populations` or one of its keys existed trained none of those members, so
    missing keys read as their defaults; without a DR generalist, `family.train_distribution` is
    unused)."""
    out = {k: v for k, v in cfg.items() if k not in RESUMABLE_KEYS}
    default = dataclasses.asdict(PopulationsConfig())
    pops = out.get("populations")
    if pops is None or (isinstance(pops, Mapping) and {**default, **pops} == default):
        out.pop("populations", None)  # written before a member existed, or every member at its default
    elif isinstance(pops, Mapping):
        out["populations"] = {**default, **pops}
    dr = isinstance(pops, Mapping) and bool(pops.get("dr_generalist"))
    if not dr and isinstance(out.get("family"), Mapping):  # no DR generalist: unused
        out["family"] = tasks_of(out["family"])
    return out


def tasks_of(family: Mapping) -> dict:
    """A family config less what does not change its tasks (`train_distribution`: what a DR
    generalist draws from)."""
    return {k: v for k, v in family.items() if k != "train_distribution"}


def config_diff(a: Mapping, b: Mapping, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two nested dicts."""
    out = []
    for key in sorted(set(a) | set(b)):
        va, vb = a.get(key), b.get(key)
        if isinstance(va, Mapping) and isinstance(vb, Mapping):
            out += config_diff(va, vb, f"{prefix}{key}.")
        elif va != vb:
            out.append(f"{prefix}{key}")
    return out
