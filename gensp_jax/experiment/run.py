"""The host loop: build from a validated config, train in jitted chunks, checkpoint, evaluate,
report. This module and the CLI are the only places with side effects (files, signals)."""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import os
import signal
import threading
import time
import warnings
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np

from gensp_jax import evaluate as ev
from gensp_jax import sharding
from gensp_jax.errors import ConfigError, NonFiniteState
from gensp_jax.experiment import memory
from gensp_jax.experiment.config import ExperimentConfig, config_diff, family_n_tasks, lane_steps, training_identity
from gensp_jax.experiment.rundir import RunLock, can_write, check_writable, created_dirs, write_text
from gensp_jax.oracles import is_linear, linear_baselines, oracle_returns
from gensp_jax.population import PopulationState, make_chunk, make_population, member_finite
from gensp_jax.tasks import FAMILIES, FamilySpec, TaskFamily
from gensp_jax.train.diffrollout import make_diffrollout
from gensp_jax.train.base import Trainer, policy_state

COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"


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

    @property
    def specialist(self) -> Trainer:
        """One specialist's trainer, for acting: every embodiment's specialist is the same network
        over the common spaces, so their `act` is one function."""
        return self.specialists[0]

    def abstract_state(self):
        return jax.eval_shape(self.trainer.init, jax.random.PRNGKey(self.cfg.seed), self.train_family)


def build_trainers(cfg: ExperimentConfig, spec: FamilySpec,
                   layout: sharding.Layout | None = None) -> tuple[Trainer, tuple[Trainer, ...]]:
    """(generalist, specialists: one specialist's trainer per embodiment) for the configured
    algorithm and budget; with a `layout`, their lane batches are sharded over its mesh."""
    from gensp_jax.train import bc, ppo

    env, n, b, name = spec.env, spec.train.n_tasks, cfg.budget, cfg.trainer_name
    members = getattr(env, "members", None) or (env,)  # several embodiments: a specialist env each
    lanes_gen, lanes_spec = ((layout.generalist_lanes, layout.specialist_lanes) if layout is not None
                             else (sharding.no_sharding, sharding.no_sharding))
    if name == "diffrollout":
        if getattr(env, "n_actions", None):
            raise ConfigError("trainer.name", f"diffrollout backpropagates through the dynamics; {spec.name} "
                              "has discrete actions: use ppo, bc or bc_rl")
        weight = cfg.policy.head_penalty
        return (make_diffrollout(cfg.trainer, env, cfg.policy.build(env.act_dim, n), b.generalist_episodes, weight,
                                 lanes_gen),
                tuple(make_diffrollout(cfg.trainer, m, cfg.policy.build(m.act_dim, n, specialist=True),
                                       b.specialist_episodes, weight, lanes_spec) for m in members))
    make = {"ppo": ppo.make_ppo, "bc_rl": bc.make_bc_rl}.get(name)
    if make is not None:  # shape constraints the schema cannot see (minibatches vs batch) raise ConfigError
        return (make(cfg.trainer, env, cfg.policy, n, b.generalist_episodes, shard_lanes=lanes_gen),
                tuple(make(cfg.trainer, m, cfg.policy, n, b.specialist_episodes, specialist=True,
                           shard_lanes=lanes_spec) for m in members))
    return (bc.make_bc(cfg.trainer, env, cfg.policy, n),
            tuple(bc.make_bc(cfg.trainer, m, cfg.policy, n, True) for m in members))
def attach_demos(cfg: ExperimentConfig, spec: FamilySpec):
    """The training family with the expert's demonstrations (BC, BC+RL), and their metadata."""
    from gensp_jax.train import bc

    t = cfg.trainer
    if t.dataset:
        demos, meta = bc.load_demos(t.dataset, spec.train.n_tasks)
    else:
        counts = bc.demos_counts(t.demos_per_task, spec.train.n_tasks, t.demos_total)
        if t.expert_run:
            policy_fn, params, expert, record_family = specialist_expert(t.expert_run, spec)
        else:
            (policy_fn, params, expert), record_family = ev.oracle_expert(spec, spec.train), spec.train
        obs, actions = bc.record_expert(spec.env, policy_fn, params, record_family, max(counts),
                                        jax.random.PRNGKey(t.data_seed))
        demos = bc.demos_from_episodes(obs, actions, counts)
        meta = {"family": spec.name, "n_tasks": spec.train.n_tasks, "obs_dim": spec.env.obs_dim,
                "act_dim": spec.env.act_dim, "horizon": spec.env.horizon, "demos_per_task": counts,
                "expert": expert, "data_seed": t.data_seed}
    return spec.train.replace(data=demos), meta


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
    reward table of the wrong shape); any other `ValueError` of a builder is about its values."""
    try:
        return FAMILIES[cfg.family](**cfg.family_kwargs)
    except ConfigError:
        raise
    except ValueError as e:
        raise ConfigError("family", str(e)) from None


def check_memory(cfg: ExperimentConfig, spec: FamilySpec | None = None, training: bool = True) -> None:
    """Refuse sizes that cannot fit the device: before the family is built (`spec` None: a bound
    from the config's numbers alone), then with the family's env (`memory`). `training=False`
    (a finished run restored for evaluation): the family's size alone; evaluations check their
    own episode counts."""
    b = cfg.budget
    lanes = b.generalist_episodes + b.n_tasks * b.specialist_episodes
    if spec is None:
        memory.check_config_sizes(family_n_tasks(cfg.family, cfg.family_kwargs), lanes if training else 0,
                                  cfg.eval.episodes if training else 0)
    elif training:
        if cfg.trainer_name != "bc":  # BC plays no episodes while it trains
            memory.check_training(cfg, spec, lane_steps(cfg.trainer, spec.env.horizon),
                                  keeps_dynamics=cfg.trainer_name == "diffrollout")
        memory.check_evaluation("eval.episodes", spec, spec.train, cfg.eval.episodes, is_linear(spec), cfg.policy)


def build(cfg: ExperimentConfig, for_training: bool = True) -> Experiment:
    """Everything `cfg` describes. `for_training=False` (a finished run restored for
    evaluation): no training-size check, and BC's demonstrations are not recorded or loaded."""
    check_memory(cfg, training=for_training)
    spec = build_family(cfg)
    check_memory(cfg, spec, training=for_training)
    layout = build_layout(cfg, spec)
    gen, specialists = build_trainers(cfg, spec, layout)
    family, meta = spec.train, None
    if cfg.trainer_name in ("bc", "bc_rl") and for_training:
        family, meta = attach_demos(cfg, spec)
    population = make_population(gen, specialists, spmd_axis_name=sharding.TASK_AXIS)
    return Experiment(cfg, spec, family, gen, specialists, population, meta, layout)


# ----------------------------------------------------------------------------- evaluation


def split_family(exp: Experiment, split: str) -> TaskFamily:
    return exp.spec.train if split == "train" else exp.spec.heldout


def evaluation_program(exp: Experiment, state, split: str = "train", episodes: int | None = None):
    """The evaluation rollouts of `split` (all policies, common random numbers, exact oracle
    values) compiled ahead of time for states shaped like `state` (arrays or ShapeDtypeStructs):
    `program(gen_state, specialists_state, key) -> (G_gen, G_spec, G_opt, J_opt, baselines)`.
    The host loop compiles it in a thread while training runs."""
    family = split_family(exp, split)
    episodes = exp.cfg.eval.episodes if episodes is None else episodes
    spec = exp.spec
    key = jax.eval_shape(jax.random.PRNGKey, 0)
    args = (spec.train, family, policy_state(state.generalist), policy_state(state.specialists), key)
    statics = (exp.generalist.act, exp.specialist.act, spec.env, spec.name)
    programs = program_cache(exp)
    if programs is None:
        compiled = _eval_jit.lower(*statics, *args, episodes, is_linear(spec)).compile()
    else:
        compiled = programs.compile(f"eval/{split}/{episodes}",
                                    lambda *a: _eval_jit(*statics, *a, episodes, is_linear(spec)), args)
    return lambda gen_state, spec_states, key: compiled(spec.train, family, gen_state, spec_states, key)


def program_cache(exp: Experiment):
    """The run's `ProgramCache` (`run.program_cache`), keyed by its config less `run_dir` and the
    host-side `run` settings. None when it is off, the run spans several devices or processes,
    or its family was registered in `FAMILIES` by code outside this package."""
    path = exp.cfg.run.program_cache
    if not path or jax.process_count() > 1 or (exp.layout is not None and exp.layout.n_devices > 1):
        return None
    if not FAMILIES[exp.cfg.family].__module__.startswith("gensp_jax."):
        return None  # a family registered from outside the package: its source is not in the key
    from gensp_jax.experiment.programs import ProgramCache

    context = {k: v for k, v in dataclasses.asdict(exp.cfg).items() if k not in ("run_dir", "run")}
    context["chunk_updates"] = exp.cfg.run.chunk_updates  # the rest of `run` is host-side only
    cap = exp.cfg.run.program_cache_max_mb
    return ProgramCache(path, context, max_bytes=None if cap is None else cap * 2**20)


def population_returns(exp: Experiment, state: PopulationState, split: str = "train",
                       episodes: int | None = None, seed: int | None = None, program=None) -> dict:
    """Raw evaluation returns on `split`, common random numbers for every policy: `generalist`,
    `specialists` `[N, E]` (held-out tasks: the nearest training task's specialist) and, on
    linear families, the Riccati policy's `optimal` `[N, E]` on the same episodes, the exact
    `oracle_J` `[N]` and the classical `baselines` (name -> `[N]`); None elsewhere.
    `program`: this split's `evaluation_program` if already compiled."""
    key = jax.random.PRNGKey(exp.cfg.eval.seed if seed is None else seed)
    # The evaluation runs on one device (several hosts: every process evaluates the whole state).
    state = jax.device_put(sharding.fully_addressable(state), jax.devices()[0])
    program = program or evaluation_program(exp, state, split, episodes)
    G_gen, G_spec, G_opt, J_opt, baselines = jax.device_get(
        program(policy_state(state.generalist), policy_state(state.specialists), key))
    return {"generalist": G_gen, "specialists": G_spec, "optimal": G_opt, "oracle_J": J_opt,
            "baselines": baselines}


def evaluate_populations(exp: Experiment, state: PopulationState, split: str = "train",
                         episodes: int | None = None, seed: int | None = None, program=None) -> dict:
    """The report's evaluation part for `split`: oracle, both populations, decomposition,
    baselines. Specialists play held-out tasks with the nearest training task's specialist.
    `program`: this split's `evaluation_program` if already compiled."""
    episodes = exp.cfg.eval.episodes if episodes is None else episodes
    G = population_returns(exp, state, split, episodes, seed, program)
    return report_from_returns(exp, split, G["generalist"], G["specialists"], G["optimal"], G["oracle_J"],
                               G["baselines"])


def report_from_returns(exp: Experiment, split: str, G_gen, G_spec, G_opt=None, J_opt=None,
                        baselines: dict | None = None) -> dict:
    """The report's evaluation part for `split` from the evaluation returns `[N, E]` of both
    populations (and, on linear families, the Riccati policy's `G_opt` on the same episodes with
    the exact `J_opt [N]`, and the classical `baselines`: name -> `[N]`). Shared by `gensp-train`,
    `gensp-eval` and the vmapped sweep path, so their report.json files agree."""
    family = split_family(exp, split)
    env = exp.spec.env
    linear = is_linear(exp.spec)
    labels = list(range(family.n_tasks))
    w = np.asarray(family.weights, np.float64)
    if linear:
        oracle_kind = "lqr"
        est = lambda G: ev.per_task_estimates(G, G_opt, J_opt)
    elif hasattr(env, "optimal_return"):  # a closed-form optimum without a paired policy
        oracle_kind, est = "exact", ev.per_task_estimates
        J_opt = jax.vmap(env.optimal_return)(family.params)
    else:  # no closed form: the trained specialists are the reference (issue 4's families)
        oracle_kind, est = "best_specialist", ev.per_task_estimates
        J_opt = est(G_spec)[0]
    J_opt = np.asarray(J_opt, np.float64)
    J_gen, se_gen = est(G_gen)
    J_spec, se_spec = est(G_spec)
    report = {
        "family": exp.spec.name, "split": split, "n_tasks": family.n_tasks,
        "tasks": [{"task": i, "nearest_train_task": int(family.task_ids[i]),
                   **{name: float(v) for name, v in zip(family.descriptor_names, family.raw_descriptor[i])}}
                  for i in labels],
        "oracle": oracle_kind, "oracle_J": [float(x) for x in J_opt],
        "oracle_mean": float(w @ J_opt),
        "estimator": ("control variate: exact J* + paired mean of (G - G_opt) on common random numbers"
                      if linear else "Monte Carlo mean"),
        "eval_episodes_per_task": int(np.shape(G_gen)[1]),
        "populations": {"generalist": ev.summarize(J_gen, se_gen, w, J_opt, labels),
                        "specialists": ev.summarize(J_spec, se_spec, w, J_opt, labels)},
        "decomposition": ev.decomposition(w, J_opt, J_spec, J_gen),
    }
    if family.groups is not None:  # several embodiments: is each one solved by the one generalist?
        report["embodiments"] = ev.embodiment_summaries(env.names, family.group_bounds(), w, J_opt, J_gen, J_spec)
    if baselines is not None:
        report["baselines"] = {name: ev.summarize(J, np.zeros_like(J), w, J_opt, labels)
                               for name, J in baselines.items()}
    return report


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3, 9, 10))
def _eval_jit(gen_act, spec_act, env, name, train, family, gen_state, specialists, key, episodes, linear):
    """All evaluation rollouts (common random numbers) and exact oracle values in one program.
    Task i is played by specialist `family.task_ids[i]` (the nearest training task on held-out
    splits), which sees task id 0: its context is none."""
    spec_states = jax.tree.map(lambda p: p[family.task_ids], specialists)
    spec_family = family.replace(task_ids=jnp.zeros_like(family.task_ids))
    G_gen = ev.task_returns(env, ev.trainer_policy_fn(gen_act), gen_state, family, key,
                            episodes, per_task_params=False)
    G_spec = ev.task_returns(env, ev.trainer_policy_fn(spec_act), spec_states, spec_family,
                             key, episodes, per_task_params=True)
    if not linear:
        return G_gen, G_spec, None, None, None
    G_opt = ev.task_returns(env, ev.riccati_policy_fn, ev.riccati_gains(env, family), family, key,
                            episodes, per_task_params=True)
    spec = FamilySpec(name, env, train, family)
    return G_gen, G_spec, G_opt, oracle_returns(spec, family), linear_baselines(spec, family)


# ----------------------------------------------------------------------------- host loop


class StopRequested:
    """SIGINT / SIGTERM set a flag; the loop checkpoints after the current chunk and stops."""

    def __init__(self):
        self.signum = None

    def __call__(self, signum, frame):
        self.signum = signum

    @contextlib.contextmanager
    def installed(self):
        previous = {s: signal.signal(s, self) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield self
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)


@contextlib.contextmanager
def count_compiles():
    """Counts this thread's XLA backend compiles inside the block: `with count_compiles() as n:
    ...; n[0]`."""
    counter = [0]
    thread = threading.get_ident()  # compiles of this thread only (evaluation compiles in its own)

    def listener(event, duration, **kwargs):
        if event == COMPILE_EVENT and threading.get_ident() == thread:
            counter[0] += 1

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        yield counter
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)


def _returns_mean(x, axis=None):
    """Mean of training returns over a chunk, skipping NaN (PPO with `unroll_length` reports NaN
    until a lane's first episode has finished); NaN where every entry is."""
    with warnings.catch_warnings():  # all-NaN slices: "Mean of empty slice"
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(x, axis=axis)


def chunk_metrics(step: int, metrics) -> dict:
    """One metrics.jsonl line from a chunk's stacked metrics (means over the chunk)."""
    m = jax.device_get(metrics)
    gen, spec = m["generalist"], m["specialists"]
    row = {
        "step": step,
        "generalist": {"loss": float(np.mean(gen["loss"])), "mean_return": float(_returns_mean(gen["mean_return"])),
                       "grad_norm": float(np.mean(gen["grad_norm"])), "nonfinite": int(np.sum(gen["nonfinite"]))},
        "specialists": {"loss": float(np.mean(spec["loss"])), "mean_return": float(_returns_mean(spec["mean_return"])),
                        "per_task_return": [float(x) for x in _returns_mean(spec["mean_return"], axis=0)],
                        "grad_norm": float(np.mean(spec["grad_norm"])),
                        "nonfinite": [int(x) for x in np.sum(spec["nonfinite"], axis=0)]},
    }
    if "param_norm" in gen:  # trainers that log it (differentiable rollouts)
        row["generalist"]["param_norm"] = float(np.mean(gen["param_norm"]))
        row["specialists"]["param_norm"] = float(np.mean(spec["param_norm"]))
    return row


def read_metrics(run_dir: str, up_to_step: int | None = None) -> list[dict]:
    """The rows of `metrics.jsonl` (up to `up_to_step`). A last line cut short (a kill while it
    was written) is dropped: the chunk it belonged to is not in any checkpoint either."""
    path = os.path.join(run_dir, "metrics.jsonl")
    if not os.path.exists(path):
        return []
    with open(path) as f:
        lines = [line for line in f if line.strip()]
    rows = []
    for i, line in enumerate(lines):
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            if i + 1 == len(lines):
                break
            raise ConfigError("run_dir", f"{path} line {i + 1} is not JSON; the metrics file is damaged") from None
        if not isinstance(row, dict) or not isinstance(row.get("step"), int):
            raise ConfigError("run_dir", f"{path} line {i + 1} is not a metrics row")
        rows.append(row)
    return [r for r in rows if up_to_step is None or r["step"] <= up_to_step]


def write_metrics(run_dir: str, rows: list[dict]) -> None:
    write_text(os.path.join(run_dir, "metrics.jsonl"), "".join(json.dumps(r) + "\n" for r in rows))


def append_metrics(run_dir: str, row: dict) -> None:
    with open(os.path.join(run_dir, "metrics.jsonl"), "a") as f:
        f.write(json.dumps(row) + "\n")


def enable_compilation_cache(path: str | None) -> None:
    """JAX's persistent compilation cache: a rerun of the same program skips the XLA compile."""
    if path:
        jax.config.update("jax_compilation_cache_dir", os.path.expanduser(path))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def read_config(run_dir: str) -> dict | None:
    """The run's stored `config.json` (None where there is none); a file that is not a JSON
    object is a one-line error."""
    path = os.path.join(run_dir, "config.json")
    if not os.path.isfile(path):
        return None
    try:
        with open(path) as f:
            config = json.load(f)
    except (ValueError, UnicodeDecodeError, RecursionError) as e:  # RecursionError: nested 10^5 deep
        raise ConfigError("run_dir", f"{path} is not valid JSON ({str(e)[:100]}); the run directory is damaged") from None
    if not isinstance(config, dict):
        raise ConfigError("run_dir", f"{path} holds no config object")
    return config


def check_resumable(run_dir: str, config: dict) -> bool:
    """True if run_dir holds a run to resume; raises if it holds a different run."""
    saved = read_config(run_dir)
    if saved is None:
        return False
    diff = config_diff(training_identity(saved), training_identity(config))
    if diff:
        raise ConfigError("run_dir", f"{run_dir} holds a run with a different config (differs in: "
                          f"{', '.join(diff)}); choose a new run_dir")
    return True


def train(cfg: ExperimentConfig, config: dict, log=print) -> dict:
    """Train (or resume) the run in `cfg.run_dir`; returns the report (also written to disk).

    `config` is the resolved config as plain data: saved beside and inside the checkpoints.
    The report carries `"status": "interrupted"` if a signal stopped the run early (during
    training or during the final evaluation; the last update is checkpointed either way).
    One process writes a run directory at a time (`rundir.RunLock`); a run directory this call
    made is removed again if the run fails before it finishes (not when it diverges: its
    metrics say how).
    """
    t_start = time.perf_counter()
    check_writable(cfg.run_dir, "run_dir")  # before anything is built or compiled
    enable_compilation_cache(cfg.run.compilation_cache)
    sharding.initialize_distributed(cfg.mesh)  # several hosts: before anything touches the devices
    from gensp_jax.experiment.plots import PlotWorker

    exp = build(cfg)  # config errors the schema cannot see surface here, before any file is written
    if not sharding.is_primary():  # only the primary process writes (and holds the lock)
        os.makedirs(cfg.run_dir, exist_ok=True)
        return _train(exp, config, log, t_start, PlotWorker())
    # A diverged run keeps its directory: its config and metrics say how it diverged.
    with created_dirs(cfg.run_dir, keep_on=(NonFiniteState,)), RunLock(cfg.run_dir):
        with contextlib.closing(PlotWorker().start() if cfg.run.plots else PlotWorker()) as plotter:
            return _train(exp, config, log, t_start, plotter)


def _initial_state(exp: Experiment, ckpt, config: dict, resuming: bool, programs, family, log):
    """(state, abstract state, update) to start from: the newest checkpoint that restores when
    resuming, else a fresh init."""
    cfg, layout = exp.cfg, exp.layout
    if resuming and ckpt.latest_step() is not None:
        abstract = exp.abstract_state()
        # Restored straight into this run's shardings, whatever the device count that wrote it.
        # A damaged newer checkpoint is reported, moved aside and skipped (the resumed run saves
        # those updates again).
        state, step = ckpt.restore(layout.abstract(abstract), config, quarantine=True)
        if step % cfg.run.chunk_updates:
            raise ConfigError("run.chunk_updates", f"{cfg.run.chunk_updates} does not divide the checkpointed "
                              f"update {step}; resume with the chunk size the run was started with")
        log(f"resuming {cfg.run_dir} from update {step}")
        return state, abstract, step
    key = layout.put(jax.random.PRNGKey(cfg.seed))
    if programs is None:
        abstract = exp.abstract_state()
        return layout.jit_init(exp.trainer.init, abstract)(key, family), abstract, 0
    init = programs.compile("init", exp.trainer.init, (key, family))  # a rerun of this config skips tracing
    return init(key, family), init.out_shapes, 0


def _train(exp: Experiment, config: dict, log, t_start: float, plotter) -> dict:
    # SIGINT / SIGTERM from here on (the compile included) stop after the next chunk, checkpointed.
    with StopRequested().installed() as stop:
        return _train_stoppable(exp, config, log, t_start, plotter, stop)


def _train_stoppable(exp: Experiment, config: dict, log, t_start: float, plotter, stop) -> dict:
    from gensp_jax.experiment.checkpoint import Checkpointer

    cfg, run_dir = exp.cfg, exp.cfg.run_dir
    resuming = check_resumable(run_dir, config)
    layout, primary = exp.layout, sharding.is_primary()
    family = layout.put(exp.train_family)  # replicated on every device of the mesh
    ckpt = Checkpointer(run_dir, keep=cfg.run.keep_checkpoints)
    if not resuming and ckpt.all_steps():
        raise ConfigError("run_dir", f"{run_dir} holds checkpoints but no config.json (a damaged run): put its "
                          "config.json back or choose another run_dir")
    if exp.demos_meta is not None and primary:
        from gensp_jax.train.bc import save_demos

        save_demos(os.path.join(run_dir, "demos.npz"), exp.train_family.data, exp.demos_meta,
                   exp.train_family.embodiment())
    t0 = time.perf_counter()
    programs = program_cache(exp)
    state, abstract, step = _initial_state(exp, ckpt, config, resuming, programs, family, log)
    if primary:
        rows = read_metrics(run_dir, up_to_step=step)
        write_text(os.path.join(run_dir, "config.json"), json.dumps(config, indent=1))
        write_metrics(run_dir, rows)
    # The run's one training compile.
    chunk_fn = make_chunk(exp.trainer, cfg.run.chunk_updates, finite=member_finite)
    if programs is None:
        chunk = layout.jit_chunk(chunk_fn, abstract).lower(state, family).compile()
    else:
        chunk = programs.compile(f"chunk/{cfg.run.chunk_updates}", chunk_fn, (state, family), donate_argnums=(0,))
    compile_s = time.perf_counter() - t0
    # Shapes only (one device, like the evaluation), taken before the loop donates the buffers.
    shapes = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, weak_type=x.weak_type), state)
    with ThreadPoolExecutor(1) as pool:
        program = pool.submit(evaluation_program, exp, shapes, "train")  # compiles while training runs
        report = _loop(exp, state, step, chunk, ckpt, config, log, family, plotter, program, stop)
    report["timing"].update(compile_s=compile_s, total_s=time.perf_counter() - t_start,
                            program_cache="off" if programs is None else chunk.status)
    if report["status"] == "finished" and primary:
        write_report(run_dir, "report.json", report)
    return report


def _loop(exp: Experiment, state, step: int, chunk, ckpt, config: dict, log, family: TaskFamily,
          plotter, program, stop: StopRequested) -> dict:
    cfg, primary = exp.cfg, sharding.is_primary()
    n_chunks = cfg.trainer.updates // cfg.run.chunk_updates
    done_chunks = step // cfg.run.chunk_updates
    status = "finished"
    from tqdm import tqdm

    t0 = time.perf_counter()
    bar = tqdm(total=n_chunks, initial=done_chunks, disable=not (cfg.run.progress and primary), unit="chunk",
               desc=cfg.name, leave=False)
    with count_compiles() as n_compiles:
        for c in range(done_chunks, n_chunks):
            state, metrics = chunk(state, family)
            step = (c + 1) * cfg.run.chunk_updates
            check_finite_chunk(metrics, step, ckpt)
            row = chunk_metrics(step, metrics)
            if primary:
                append_metrics(cfg.run_dir, row)
            bar.update(1)
            bar.set_postfix(gen=f"{row['generalist']['mean_return']:.4f}",
                            spec=f"{row['specialists']['mean_return']:.4f}")
            last = c + 1 == n_chunks
            if stop.signum is not None or last or (c + 1) % cfg.run.checkpoint_every_chunks == 0:
                ckpt.save(step, state, config)
            if stop.signum is not None and not last:
                status = "interrupted"
                log(f"\nsignal {stop.signum}: checkpointed update {step} in {cfg.run_dir}; "
                    "run the same command to resume")
                break
        jax.block_until_ready(state)
    bar.close()
    train_s = time.perf_counter() - t0
    ckpt.close()
    budget = stated_budget(exp)
    steps_per_update = budget["env_steps_total"] // cfg.trainer.updates
    steps_this_session = (step - done_chunks * cfg.run.chunk_updates) * steps_per_update
    # The chunk was compiled ahead of time (one compile); anything compiled inside the loop
    # (a retrace from a shape or dtype change) would show up here.
    timing = {"train_s": train_s, "env_steps": budget["env_steps_total"],
              "env_steps_per_s": steps_this_session / max(train_s, 1e-9),
              "n_train_compiles": 1 + n_compiles[0]}
    if status == "interrupted":
        return {"status": status, "signal": stop.signum, "step": step, "timing": timing}
    report = evaluate_populations(exp, state, "train", program=program.result())
    if stop.signum is not None:  # during the final evaluation: the last update is checkpointed
        log(f"\nsignal {stop.signum} during the final evaluation: update {step} is checkpointed in "
            f"{cfg.run_dir}; run the same command to evaluate it")
        return {"status": "interrupted", "signal": stop.signum, "step": step, "timing": timing}
    report.update(status=status, step=step, budget=budget, trainer=cfg.trainer_name, timing=timing)
    if cfg.run.plots and primary:
        try:
            plotter.submit(cfg.run_dir, report, read_metrics(cfg.run_dir))
        except RuntimeError as e:  # a broken plot must not cost the report
            log(f"warning: {e}")
    return report


def check_finite_chunk(metrics, step: int, ckpt) -> None:
    """Stop at the first chunk whose train state holds NaN or inf (`make_chunk`'s flags), naming
    the population members, before anything of it is logged or checkpointed."""
    flags = jax.device_get(metrics["finite"])
    bad = ([] if flags["generalist"] else ["generalist"]) + [
        f"specialist {i}" for i in np.flatnonzero(~np.asarray(flags["specialists"], bool))]
    if bad:
        last = ckpt.latest_step()
        kept = "no checkpoint was written" if last is None else f"the last checkpoint is update {last}"
        raise NonFiniteState(f"non-finite values at update {step} in: {', '.join(bad)}; not checkpointed ({kept})")


def stated_budget(exp: Experiment) -> dict:
    """The report's `budget`: the config's data budget over the run's updates (BC: the
    demonstrations, no env interaction), with the demonstrations' counts where there are any."""
    cfg = exp.cfg
    budget = cfg.budget.as_dict(cfg.trainer.updates, lane_steps(cfg.trainer, exp.spec.env.horizon))
    if cfg.trainer_name == "bc":
        budget = {"mode": "demonstrations", "updates": cfg.trainer.updates, "env_steps_total": 0}
    if exp.demos_meta is not None:
        budget["demos_per_task"] = exp.demos_meta["demos_per_task"]
        budget["demo_records"] = int(np.sum(np.asarray(exp.train_family.data.mask)))
    return budget


def nonfinite_entries(tree, prefix: str = "") -> list[str]:
    """Dotted keys of the floats in a report that are NaN or inf."""
    if isinstance(tree, float):
        return [] if np.isfinite(tree) else [prefix or "."]
    if isinstance(tree, dict):
        return [k for key, v in tree.items() for k in nonfinite_entries(v, f"{prefix}.{key}" if prefix else str(key))]
    if isinstance(tree, (list, tuple)):
        return [k for i, v in enumerate(tree) for k in nonfinite_entries(v, f"{prefix}[{i}]")]
    return []


def write_report(run_dir: str, name: str, report: dict) -> None:
    """`report` as `run_dir/name`, atomically, after checking every number in it is finite
    (a report of NaN is never written: `NonFiniteState`)."""
    bad = nonfinite_entries({k: v for k, v in report.items() if k != "timing"})
    if bad:
        raise NonFiniteState(f"the evaluation is not finite ({len(bad)} entries, e.g. {', '.join(bad[:3])}); "
                             f"{name} not written")
    write_text(os.path.join(run_dir, name), json.dumps(report, indent=1))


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
    from gensp_jax.experiment.config import validate

    if not os.path.isdir(run_dir):
        raise ConfigError("run_dir", f"{run_dir} is not a directory")
    config = read_config(run_dir)
    if config is None:
        raise ConfigError("run_dir", f"{run_dir} holds no run (no config.json)")
    stored = config.get("run") if isinstance(config.get("run"), dict) else {}
    config["run"] = {**{k: stored[k] for k in STORED_RUN_KEYS if k in stored}, **(run or {})}
    config["run_dir"] = run_dir
    config["mesh"] = dict(mesh or {"devices": 1})
    return build(validate(config), for_training=False), config


def restore_state(exp: Experiment, config: dict):
    """(state, step) of the newest checkpoint in `exp`'s run directory that restores."""
    from gensp_jax.experiment.checkpoint import Checkpointer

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


def evaluate_run(run_dir: str, split: str = "train", episodes: int | None = None) -> dict:
    """`gensp-eval`: restore the newest checkpoint that restores and write `report_<split>.json`.
    Everything that can refuse (the run's config, the write permission, the evaluation's size)
    is checked before the run's lock is taken and anything is restored or compiled."""
    why = can_write(run_dir) if os.path.isdir(run_dir) else None
    if why is not None:
        raise ConfigError("run_dir", f"cannot write report_{split}.json in {run_dir}: {why}")
    exp, config = load_experiment(run_dir)
    episodes = exp.cfg.eval.episodes if episodes is None else episodes
    memory.check_evaluation("--episodes", exp.spec, split_family(exp, split), episodes, is_linear(exp.spec),
                            exp.cfg.policy)
    with RunLock(run_dir):
        state, step = restore_state(exp, config)
        report = evaluate_populations(exp, state, split, episodes)
        report.update(status="evaluated", step=step, trainer=exp.cfg.trainer_name)
        write_report(run_dir, f"report_{split}.json", report)
    return report
