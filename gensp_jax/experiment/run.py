"""The host loop: build from a validated config, train in jitted chunks, checkpoint, evaluate,
report. This module and the CLI are the only places with side effects (files, signals)."""

from __future__ import annotations

import contextlib
import functools
import dataclasses
import json
import os
import signal
import time

import jax
import jax.numpy as jnp
import numpy as np

from gensp_jax import evaluate as ev
from gensp_jax.experiment.config import ConfigError, ExperimentConfig, config_diff, training_identity
from gensp_jax.oracles import is_linear, linear_baselines, oracle_returns
from gensp_jax.population import PopulationState, make_chunk, make_population
from gensp_jax.tasks import FAMILIES, FamilySpec, TaskFamily
from gensp_jax.train.diffrollout import make_diffrollout
from gensp_jax.train.base import Trainer, policy_state

COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"


@dataclasses.dataclass(frozen=True)
class Experiment:
    """Everything a config builds: the family (with demonstrations attached for BC), the
    generalist's and one specialist's trainers, and the population trainer over both."""

    cfg: ExperimentConfig
    spec: FamilySpec
    train_family: TaskFamily
    generalist: Trainer
    specialist: Trainer   # one specialist; the population vmaps it
    trainer: Trainer      # both populations, one update per call
    demos_meta: dict | None = None

    def abstract_state(self):
        return jax.eval_shape(self.trainer.init, jax.random.PRNGKey(self.cfg.seed), self.train_family)


def build_trainers(cfg: ExperimentConfig, spec: FamilySpec) -> tuple[Trainer, Trainer]:
    """(generalist, one specialist) for the configured algorithm and budget."""
    from gensp_jax.train import bc, ppo

    env, n, b, name = spec.env, spec.train.n_tasks, cfg.budget, cfg.trainer_name
    if name == "diffrollout":
        if getattr(env, "n_actions", None):
            raise ConfigError("trainer.name", f"diffrollout backpropagates through the dynamics; {spec.name} "
                              "has discrete actions: use ppo, bc or bc_rl")
        weight = cfg.policy.head_penalty
        return (make_diffrollout(cfg.trainer, env, cfg.policy.build(env.act_dim, n), b.generalist_episodes, weight),
                make_diffrollout(cfg.trainer, env, cfg.policy.build(env.act_dim, n, specialist=True),
                                 b.specialist_episodes, weight))
    make = {"ppo": ppo.make_ppo, "bc_rl": bc.make_bc_rl}.get(name)
    try:
        if make is not None:
            return (make(cfg.trainer, env, cfg.policy, n, b.generalist_episodes),
                    make(cfg.trainer, env, cfg.policy, n, b.specialist_episodes, specialist=True))
        return bc.make_bc(cfg.trainer, env, cfg.policy, n), bc.make_bc(cfg.trainer, env, cfg.policy, n, True)
    except ValueError as e:  # shape constraints the schema cannot see (minibatches vs batch)
        field, _, message = str(e).partition(": ")
        raise ConfigError(field, message) from None


def attach_demos(cfg: ExperimentConfig, spec: FamilySpec):
    """The training family with the expert's demonstrations (BC, BC+RL), and their metadata."""
    from gensp_jax.train import bc

    t = cfg.trainer
    try:
        if t.dataset:
            demos, meta = bc.load_demos(t.dataset, spec.train.n_tasks)
        else:
            counts = bc.demos_counts(t.demos_per_task, spec.train.n_tasks, t.demos_total)
            policy_fn, params, expert = ev.oracle_expert(spec, spec.train)
            obs, actions = bc.record_expert(spec.env, policy_fn, params, spec.train, max(counts),
                                            jax.random.PRNGKey(t.data_seed))
            demos = bc.demos_from_episodes(obs, actions, counts)
            meta = {"family": spec.name, "n_tasks": spec.train.n_tasks, "obs_dim": spec.env.obs_dim,
                    "act_dim": spec.env.act_dim, "horizon": spec.env.horizon, "demos_per_task": counts,
                    "expert": expert, "data_seed": t.data_seed}
    except (ValueError, OSError) as e:
        field, _, message = str(e).partition(": ")
        raise ConfigError(field if message else "trainer.dataset", message or str(e)) from None
    return spec.train.replace(data=demos), meta


def build(cfg: ExperimentConfig) -> Experiment:
    try:
        spec = FAMILIES[cfg.family](**cfg.family_kwargs)
    except ValueError as e:  # e.g. reward tables of the wrong shape
        field, _, message = str(e).partition(": ")
        raise ConfigError(field if message else "family", message or str(e)) from None
    gen, one = build_trainers(cfg, spec)
    family, meta = spec.train, None
    if cfg.trainer_name in ("bc", "bc_rl"):
        family, meta = attach_demos(cfg, spec)
    return Experiment(cfg, spec, family, gen, one, make_population(gen, one), meta)


# ----------------------------------------------------------------------------- evaluation


def split_family(exp: Experiment, split: str) -> TaskFamily:
    return exp.spec.train if split == "train" else exp.spec.heldout


def evaluate_populations(exp: Experiment, state: PopulationState, split: str = "train",
                         episodes: int | None = None, seed: int | None = None) -> dict:
    """The report's evaluation part for `split`: oracle, both populations, decomposition,
    baselines. Specialists play held-out tasks with the nearest training task's specialist."""
    family = split_family(exp, split)
    episodes = exp.cfg.eval.episodes if episodes is None else episodes
    key = jax.random.PRNGKey(exp.cfg.eval.seed if seed is None else seed)
    env = exp.spec.env
    spec_states = jax.tree.map(lambda p: p[family.task_ids], policy_state(state.specialists))
    spec_family = family.replace(task_ids=jnp.zeros_like(family.task_ids))

    linear = is_linear(exp.spec)
    G_gen, G_spec, G_opt, J_opt, baselines = jax.device_get(_eval_jit(
        exp.generalist.act, exp.specialist.act, exp.spec.env, exp.spec.name, exp.spec.train, family,
        policy_state(state.generalist), spec_states, spec_family, key, episodes, linear))
    labels = list(range(family.n_tasks))
    w = np.asarray(family.weights, np.float64)
    if linear:
        oracle_kind = "lqr"
        est = lambda G: ev.per_task_estimates(G, G_opt, J_opt)
    elif hasattr(env, "optimal_return"):  # a closed-form optimum without a paired policy
        oracle_kind, est = "exact", ev.per_task_estimates
        J_opt = np.asarray(jax.vmap(env.optimal_return)(family.params), np.float64)
    else:  # no closed form: the trained specialists are the reference (issue 4's families)
        oracle_kind, est = "best_specialist", ev.per_task_estimates
        J_opt = est(G_spec)[0]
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
        "eval_episodes_per_task": episodes,
        "populations": {"generalist": ev.summarize(J_gen, se_gen, w, J_opt, labels),
                        "specialists": ev.summarize(J_spec, se_spec, w, J_opt, labels)},
        "decomposition": ev.decomposition(w, J_opt, J_spec, J_gen),
    }
    if linear:
        report["baselines"] = {name: ev.summarize(J, np.zeros_like(J), w, J_opt, labels)
                               for name, J in baselines.items()}
    return report


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3, 10, 11))
def _eval_jit(gen_act, spec_act, env, name, train, family, gen_state, spec_states, spec_family,
              key, episodes, linear):
    """All evaluation rollouts (common random numbers) and exact oracle values in one program."""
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
    """Counts XLA backend compiles inside the block: `with count_compiles() as n: ...; n[0]`."""
    counter = [0]

    def listener(event, duration, **kwargs):
        if event == COMPILE_EVENT:
            counter[0] += 1

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        yield counter
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)


def chunk_metrics(step: int, metrics) -> dict:
    """One metrics.jsonl line from a chunk's stacked metrics (means over the chunk)."""
    m = jax.device_get(metrics)
    gen, spec = m["generalist"], m["specialists"]
    return {
        "step": step,
        "generalist": {"loss": float(np.mean(gen["loss"])), "mean_return": float(np.mean(gen["mean_return"])),
                       "grad_norm": float(np.mean(gen["grad_norm"])), "nonfinite": int(np.sum(gen["nonfinite"]))},
        "specialists": {"loss": float(np.mean(spec["loss"])), "mean_return": float(np.mean(spec["mean_return"])),
                        "per_task_return": [float(x) for x in np.mean(spec["mean_return"], axis=0)],
                        "grad_norm": float(np.mean(spec["grad_norm"])),
                        "nonfinite": [int(x) for x in np.sum(spec["nonfinite"], axis=0)]},
    }


def read_metrics(run_dir: str, up_to_step: int | None = None) -> list[dict]:
    path = os.path.join(run_dir, "metrics.jsonl")
    if not os.path.exists(path):
        return []
    with open(path) as f:
        rows = [json.loads(line) for line in f if line.strip()]
    return [r for r in rows if up_to_step is None or r["step"] <= up_to_step]


def write_metrics(run_dir: str, rows: list[dict]) -> None:
    with open(os.path.join(run_dir, "metrics.jsonl"), "w") as f:
        for r in rows:
            f.write(json.dumps(r) + "\n")


def append_metrics(run_dir: str, row: dict) -> None:
    with open(os.path.join(run_dir, "metrics.jsonl"), "a") as f:
        f.write(json.dumps(row) + "\n")


def enable_compilation_cache(path: str | None) -> None:
    """JAX's persistent compilation cache: a rerun of the same program skips the XLA compile."""
    if path:
        jax.config.update("jax_compilation_cache_dir", os.path.expanduser(path))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def check_resumable(run_dir: str, config: dict) -> bool:
    """True if run_dir holds a run to resume; raises if it holds a different run."""
    path = os.path.join(run_dir, "config.json")
    if not os.path.exists(path):
        return False
    with open(path) as f:
        saved = json.load(f)
    diff = config_diff(training_identity(saved), training_identity(config))
    if diff:
        raise ConfigError("run_dir", f"{run_dir} holds a run with a different config (differs in: "
                          f"{', '.join(diff)}); choose a new run_dir")
    return True


def train(cfg: ExperimentConfig, config: dict, log=print) -> dict:
    """Train (or resume) the run in `cfg.run_dir`; returns the report (also written to disk).

    `config` is the resolved config as plain data: saved beside and inside the checkpoints.
    The report carries `"status": "interrupted"` if a signal stopped the run early.
    """
    t_start = time.perf_counter()
    run_dir = cfg.run_dir
    enable_compilation_cache(cfg.run.compilation_cache)
    from gensp_jax.experiment.checkpoint import Checkpointer

    exp = build(cfg)  # config errors the schema cannot see surface here, before any file is written
    resuming = check_resumable(run_dir, config)
    family = exp.train_family
    os.makedirs(run_dir, exist_ok=True)
    if exp.demos_meta is not None:
        from gensp_jax.train.bc import save_demos

        save_demos(os.path.join(run_dir, "demos.npz"), family.data, exp.demos_meta)
    ckpt = Checkpointer(run_dir, keep=cfg.run.keep_checkpoints)
    t0 = time.perf_counter()
    if resuming and ckpt.latest_step() is not None:
        state, step = ckpt.restore(exp.abstract_state(), config)
        if step % cfg.run.chunk_updates:
            raise ConfigError("run.chunk_updates", f"{cfg.run.chunk_updates} does not divide the checkpointed "
                              f"update {step}; resume with the chunk size the run was started with")
        log(f"resuming {run_dir} from update {step}")
    else:
        state, step = jax.jit(exp.trainer.init)(jax.random.PRNGKey(cfg.seed), family), 0
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump(config, f, indent=1)
    write_metrics(run_dir, read_metrics(run_dir, up_to_step=step))
    chunk = jax.jit(make_chunk(exp.trainer, cfg.run.chunk_updates), donate_argnums=0)
    chunk = chunk.lower(state, family).compile()  # the run's one training compile
    compile_s = time.perf_counter() - t0
    report = _loop(exp, state, step, chunk, ckpt, config, log)
    report["timing"].update(compile_s=compile_s, total_s=time.perf_counter() - t_start)
    if report["status"] == "finished":
        _write_report(run_dir, "report.json", report)
    return report


def _loop(exp: Experiment, state, step: int, chunk, ckpt, config: dict, log) -> dict:
    cfg, family = exp.cfg, exp.train_family
    n_chunks = cfg.trainer.updates // cfg.run.chunk_updates
    done_chunks = step // cfg.run.chunk_updates
    status = "finished"
    from tqdm import tqdm

    t0 = time.perf_counter()
    bar = tqdm(total=n_chunks, initial=done_chunks, disable=not cfg.run.progress, unit="chunk",
               desc=cfg.name, leave=False)
    with StopRequested().installed() as stop, count_compiles() as n_compiles:
        for c in range(done_chunks, n_chunks):
            state, metrics = chunk(state, family)
            step = (c + 1) * cfg.run.chunk_updates
            row = chunk_metrics(step, metrics)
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
    budget = cfg.budget.as_dict(cfg.trainer.updates, exp.spec.env.horizon)
    if cfg.trainer_name == "bc":  # no env interaction: the data budget is the demonstrations
        budget = {"mode": "demonstrations", "updates": cfg.trainer.updates, "env_steps_total": 0}
    if exp.demos_meta is not None:
        budget["demos_per_task"] = exp.demos_meta["demos_per_task"]
        budget["demo_records"] = int(np.sum(np.asarray(family.data.mask)))
    steps_per_update = budget["env_steps_total"] // cfg.trainer.updates
    steps_this_session = (step - done_chunks * cfg.run.chunk_updates) * steps_per_update
    # The chunk was compiled ahead of time (one compile); anything compiled inside the loop
    # (a retrace from a shape or dtype change) would show up here.
    timing = {"train_s": train_s, "env_steps": budget["env_steps_total"],
              "env_steps_per_s": steps_this_session / max(train_s, 1e-9),
              "n_train_compiles": 1 + n_compiles[0]}
    if status == "interrupted":
        return {"status": status, "signal": stop.signum, "step": step, "timing": timing}
    report = evaluate_populations(exp, state, "train")
    report.update(status=status, step=step, budget=budget, trainer=cfg.trainer_name, timing=timing)
    if cfg.run.plots:
        from gensp_jax.experiment import plots
        plots.write_all(cfg.run_dir, report, read_metrics(cfg.run_dir))
    return report


def _write_report(run_dir: str, name: str, report: dict) -> None:
    with open(os.path.join(run_dir, name), "w") as f:
        json.dump(report, f, indent=1)


def restore_run(run_dir: str):
    """(Experiment, state, step, config) of the latest checkpoint in a finished or stopped run."""
    from gensp_jax.experiment.checkpoint import Checkpointer
    from gensp_jax.experiment.config import validate

    path = os.path.join(run_dir, "config.json")
    if not os.path.exists(path):
        raise ConfigError("run_dir", f"{run_dir} holds no run (no config.json)")
    with open(path) as f:
        config = json.load(f)
    config["run_dir"] = run_dir
    exp = build(validate(config))
    ckpt = Checkpointer(run_dir, create=False)
    state, step = ckpt.restore(exp.abstract_state(), config)
    ckpt.close()
    return exp, state, step, config


def evaluate_run(run_dir: str, split: str = "train", episodes: int | None = None) -> dict:
    """`gensp-eval`: restore the latest checkpoint and write `report_<split>.json`."""
    exp, state, step, _ = restore_run(run_dir)
    report = evaluate_populations(exp, state, split, episodes)
    report.update(status="evaluated", step=step, trainer=exp.cfg.trainer_name)
    _write_report(run_dir, f"report_{split}.json", report)
    return report
