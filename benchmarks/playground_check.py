"""Our PPO against Playground's reference PPO on MuJoCo Playground's CartpoleBalance, and an
N = 8 study of the generalist, the domain-randomization generalist and the specialists there.

    python benchmarks/playground_check.py reference --seeds 0 1 2     # N = 1, both PPOs, one evaluator
    python benchmarks/playground_check.py study                       # N = 8, the router's decision

`reference`: at N = 1 (no variation) gensp-train's PPO (`family=playground`) and brax's PPO with
Playground's published DM Control hyperparameters (`playground_reference.py`, with its CPU
overrides of the batch) train at the same env-step budget; both policies are then scored by
the ONE evaluator of `playground_reference.evaluate_policy` (undiscounted return over the env's
full 1000-step episodes, deterministic actions, the same 128 episodes for every policy).
Ours maps Playground's recipe onto our PPO: 256 lanes (brax: 256 envs), segments of 200
steps per update (one of brax's iterations plays 8 unrolls of 30 = 240 steps per env; ours
must divide the 1000-step episode; 2,764,800 steps are 54 updates exactly), 16 epochs of 8 minibatches, lr 1e-3 constant, entropy 0.01, reward x10,
discount 0.995, GAE 0.95, clip 0.3, observation normalization, advantages normalized per
batch, tanh-squashed Gaussian with a state-dependent std, silu nets. Both of our populations
train (at N = 1 the generalist and the one specialist see the same task); the wall time is
gensp-train's whole run, both populations and its evaluation compile included.

`study`: N = 8 CartpoleBalance tasks with per-task cart mass, pole mass and motor gear, the
contextual generalist (descriptor), the DR generalist (`populations.dr_generalist`, uniform
over the tasks' ranges) and 8 specialists; then `gensp-compare` on the run for the router's
decision. Results: `benchmarks/results/playground_check.json` (reference) and
`benchmarks/results/playground_study.json` (study); docs/results.md holds the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import playground_reference as ref  # noqa: E402  (the reference half, beside this file)

from gensp_jax.deploy.task_policy import TaskPolicy  # noqa: E402
from gensp_jax.experiment.config import validate  # noqa: E402
from gensp_jax.experiment.report import format_table  # noqa: E402
from gensp_jax.experiment.run import train  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(ROOT, "benchmarks", "results")
LANES, SEGMENT = 256, 200


def chunk_of(updates: int, at_most: int = 20) -> int:
    """The largest divisor of `updates` up to `at_most` (every chunk runs the same program)."""
    return max(d for d in range(1, at_most + 1) if updates % d == 0)


def ppo_trainer(updates: int, unroll: int) -> dict:
    """Playground's DM Control recipe in our PPO's terms (see the module docstring)."""
    return {"name": "ppo", "updates": updates, "unroll_length": unroll, "epochs": 16, "minibatches": 8,
            "lr": 1e-3, "lr_schedule": "constant", "ent_coef": 0.01, "reward_scale": 10.0, "gae_lambda": 0.95,
            "clip_eps": 0.3, "max_grad_norm": 1e6, "normalize_obs": True, "normalize_value": False,
            "advantage_norm": "batch", "critic_time": False, "tanh": True, "log_std": "state_dependent",
            "init_log_std": 0.0}


def config(run_dir: str, seed: int, family: dict, trainer: dict, episodes_per_task: int, chunk: int,
           policy: dict, eval_episodes: int, dr: bool = False) -> dict:
    return {"name": "playground_check", "seed": seed, "run_dir": run_dir, "family": family, "policy": policy,
            "trainer": trainer, "budget": {"mode": "matched_per_task", "episodes_per_task": episodes_per_task},
            "populations": {"dr_generalist": dr},
            "run": {"chunk_updates": chunk, "progress": False, "plots": False, "program_cache": None},
            "eval": {"episodes": eval_episodes}}


def reference_check(args) -> dict:
    brax_cfg = ref.reference_config(args.env, args.timesteps, **ref.CPU_OVERRIDES)
    brax_steps = ref.brax_env_steps(brax_cfg)["training"]
    updates = int(np.ceil(brax_steps / (LANES * SEGMENT)))
    env = ref.load_env(args.env)
    stored = None
    if args.reference_json:
        with open(args.reference_json) as f:
            done = json.load(f)
        if (done["num_timesteps"], done["episodes"], done["eval_seed"]) != (args.timesteps, args.episodes, args.eval_seed):
            raise SystemExit(f"{args.reference_json} was trained at another budget or scored on other episodes")
        stored = {r["seed"]: r for r in done["runs"]}
    rows = []
    for seed in args.seeds:
        run_dir = os.path.join(args.work, f"ours_{seed}")
        cfg = config(run_dir, seed, {"name": "playground", "env": args.env, "n_tasks": 1, "n_heldout": 1,
                                     "gamma": 0.995}, ppo_trainer(updates, SEGMENT), LANES, chunk_of(updates),
                     {"encoder": [32, 32, 32], "head_hidden": [32], "activation": "silu", "context": "none"}, 16)
        t0 = time.perf_counter()
        report = train(validate(cfg), cfg, log=lambda *a: None)
        wall = time.perf_counter() - t0
        ours = {}
        for pop in ("generalist", "specialists"):
            tp = TaskPolicy.load(run_dir, pop)
            mean, se, _ = ref.evaluate_policy(env, lambda obs, key, tp=tp: tp.act(obs, 0), args.episodes,
                                              args.eval_seed)
            ours[pop] = {"return_mean": mean, "return_se": se}
        env_steps = updates * LANES * SEGMENT
        if args.ours_only:
            mean = se = ref_wall = float("nan")
            metrics = {"env_steps": 0}
        elif stored is not None:  # the reference trained before, by playground_reference.py
            theirs = stored[seed]
            mean, se, ref_wall, metrics = theirs["return_mean"], theirs["return_se"], theirs["wall_s"], theirs
        else:
            make_policy, params, ref_wall, metrics = ref.train_reference(args.env, args.timesteps, seed,
                                                                         **ref.CPU_OVERRIDES)
            mean, se, _ = ref.evaluate_policy(env, ref.reference_policy(make_policy, params), args.episodes,
                                              args.eval_seed)
        row = {"seed": seed, "ours": ours, "ours_wall_s": wall, "ours_env_steps_per_population": env_steps,
               "ours_timing": report["timing"], "reference": {"return_mean": mean, "return_se": se},
               "reference_wall_s": ref_wall, "reference_env_steps": metrics["env_steps"]}
        rows.append(row)
        print(f"seed {seed}: ours generalist {ours['generalist']['return_mean']:.1f} +- "
              f"{ours['generalist']['return_se']:.1f}, specialist {ours['specialists']['return_mean']:.1f} +- "
              f"{ours['specialists']['return_se']:.1f} ({env_steps} steps each, {wall:.0f} s); reference "
              f"{mean:.1f} +- {se:.1f} ({metrics['env_steps']} steps, {ref_wall:.0f} s)", flush=True)
    mean_of = lambda key: float(np.mean([key(r) for r in rows]))
    summary = {"env": args.env, "episodes": args.episodes, "eval_seed": args.eval_seed, "rows": rows,
               "ours_generalist_mean": mean_of(lambda r: r["ours"]["generalist"]["return_mean"]),
               "ours_specialists_mean": mean_of(lambda r: r["ours"]["specialists"]["return_mean"]),
               "reference_mean": mean_of(lambda r: r["reference"]["return_mean"]),
               "brax_config": brax_cfg, "ours_trainer": ppo_trainer(updates, SEGMENT)}
    summary["gap_rel"] = summary["ours_generalist_mean"] / summary["reference_mean"] - 1
    print(f"mean over seeds: ours {summary['ours_generalist_mean']:.1f} (generalist), "
          f"{summary['ours_specialists_mean']:.1f} (specialists); reference {summary['reference_mean']:.1f}; "
          f"gap {summary['gap_rel']:+.2%}")
    return summary


def study(args) -> dict:
    vary = {"body:cart.mass": [0.5, 3.0], "body:pole_1.mass": [0.05, 0.5], "actuator:slide.gear": [3.0, 10.0]}
    run_dir = os.path.join(args.work, "study")
    cfg = config(run_dir, 0, {"name": "playground", "env": args.env, "n_tasks": 8, "n_heldout": 4, "vary": vary,
                              "horizon": args.horizon, "gamma": 0.995},
                 ppo_trainer(args.updates, args.horizon // 4), args.episodes_per_task, chunk_of(args.updates),
                 {"encoder": [32, 32, 32], "head_hidden": [32], "activation": "silu", "context": "descriptor"},
                 args.episodes, dr=True)
    t0 = time.perf_counter()
    report = train(validate(cfg), cfg, log=lambda *a: None)
    wall = time.perf_counter() - t0
    print(format_table(report))
    out = subprocess.run([os.path.join(os.path.dirname(sys.executable), "gensp-compare"), run_dir, "--no-plots"],
                         capture_output=True, text=True)
    print(out.stdout[-4000:], out.stderr[-2000:])
    deployment = json.load(open(os.path.join(run_dir, "deployment.json"))) if out.returncode == 0 else None
    return {"config": cfg, "wall_s": wall, "report": report, "compare_stdout": out.stdout,
            "deployment": deployment}


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("what", choices=("reference", "study"))
    parser.add_argument("--env", default="CartpoleBalance")
    parser.add_argument("--timesteps", type=int, default=2_764_800, help="brax's num_timesteps (reference)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--episodes", type=int, default=128, help="evaluation episodes (per task)")
    parser.add_argument("--eval-seed", type=int, default=0)
    parser.add_argument("--ours-only", action="store_true", help="reference: train and score ours alone")
    parser.add_argument("--reference-json", default=None,
                        help="reference: the runs of `playground_reference.py` at the same budget, not retrained")
    parser.add_argument("--horizon", type=int, default=200, help="study: steps per episode")
    parser.add_argument("--updates", type=int, default=80, help="study: PPO updates")
    parser.add_argument("--episodes-per-task", type=int, default=32, help="study: lanes per task")
    parser.add_argument("--work", default=None, help="run directories (default: a new one under /tmp)")
    args = parser.parse_args()
    args.work = args.work or os.path.join("/tmp", f"playground_check_{time.strftime('%Y%m%d-%H%M%S')}")
    os.makedirs(RESULTS, exist_ok=True)
    result = reference_check(args) if args.what == "reference" else study(args)
    path = os.path.join(RESULTS, f"playground_{'check' if args.what == 'reference' else 'study'}.json")
    with open(path, "w") as f:
        json.dump(result, f, indent=1, default=str)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
