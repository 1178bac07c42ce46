"""Reference PPO on MuJoCo Playground: brax's PPO with Playground's published hyperparameters.

This is the "reference" half of a check of gensp_jax's PPO against Playground's own recipe on
`CartpoleBalance` at the same env-step budget. It provides:

* `load_env`: the Playground env on MJX's JAX implementation (runs on CPU; the default "warp"
  implementation needs a GPU).
* `train_reference`: `brax.training.agents.ppo.train.train` with
  `dm_control_suite_params.brax_ppo_config(env_name)`, wrapped the way Playground's
  `learning/train_jax_ppo.py` does (`wrap_env_fn=wrapper.wrap_for_brax_training`).
* `reference_policy`: brax's deterministic policy as `policy_fn(obs, key) -> action`.
* `evaluate_policy`: one evaluator for both sides (undiscounted return over full episodes).
* `brax_env_steps`: the number of env steps brax plays for a given `num_timesteps`.

brax counts `num_timesteps` in training env steps (each `action_repeat` physics step counts)
and rounds it up to whole epochs: it runs `max(num_evals - 1, 1) * max(num_resets_per_eval, 1)`
epochs of `ceil(num_timesteps / (that * S))` PPO iterations, where one iteration plays
`S = batch_size * num_minibatches * unroll_length * action_repeat` steps. Its periodic evals
play `num_eval_envs * episode_length` more steps each, not counted in `num_timesteps`.

CPU budget (main()): Playground's config (num_envs 2048, batch_size 1024, num_minibatches 32,
num_evals 10, num_resets_per_eval 10) plays at least 90 iterations of 983,040 steps (88.5M
steps; its num_timesteps of 60M rounds up to that), far past a CPU budget of minutes;
`CPU_OVERRIDES` shrinks the iteration. Training is bound by SGD, not physics: every sample goes
16 times (num_updates_per_batch) through the 5x256 value MLP, so on 2 CPU cores brax plays
~2,000-3,600 env steps/s whatever the batch size (MJX's CartpoleBalance alone steps ~580k/s).
Measured on CartpoleBalance (seed 0, CPU_OVERRIDES; evaluate_policy's return over 128
episodes): 614,400 steps (~4.5 min) leave it at 234 +- 1, below the untrained policy's ~280;
2,764,800 steps (~21 min) gives 312 +- 3 (learning has just begun); a 4,976,640-step run (~24
min) had brax's eval at ~985-1000 from 2.76M to 3.87M steps, then collapsed to 357 +- 2 at the
end. The default budget fits a few CPU minutes; a good return needs a few million steps.

Usage: python benchmarks/playground_reference.py --timesteps 552960 --seeds 0 1 2
"""

from __future__ import annotations

import argparse
import functools
import inspect
import json
import math
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

# Changed from Playground's config to fit a CPU budget; every other hyperparameter (learning
# rate, discount, entropy cost, unroll length, 16 updates per batch, reward scaling, networks,
# observation normalisation, num_evals) stays as Playground publishes it.
CPU_OVERRIDES = {
    # One PPO iteration plays batch_size * num_minibatches * unroll_length steps: Playground's
    # 1024 * 32 * 30 = 983,040 takes 5-8 min on 2 CPU cores (measured: 17-30 s per 61,440),
    # and its 90 epochs (below) would make 88.5M steps the smallest budget. 256 * 8 * 30 =
    # 61,440 steps per iteration, 256 envs each playing 8 unrolls of 30 steps per iteration
    # (Playground: 2048 envs, 16 unrolls).
    "num_envs": 256,
    "batch_size": 256,
    "num_minibatches": 8,
    # Playground resets every env 10 times between evals, i.e. brax runs
    # (num_evals - 1) * num_resets_per_eval = 90 epochs of >= 1 iteration each; 0 runs one
    # epoch per eval (9 epochs), so budgets come in steps of 9 * 61,440 = 552,960.
    "num_resets_per_eval": 0,
}


def install_jax_compat() -> None:
    """Re-add `jax.device_put_replicated` for brax's trainers when jax lacks it (jax >= 0.10).

    brax (`ppo/train.py`, `pmap.bcast_local_devices`) calls
    `jax.device_put_replicated(tree, devices)` and feeds the result to `jax.pmap`: every leaf
    gets a new leading axis of length `len(devices)`, one copy per device (google/brax#671).
    This rebuilds that with `jax.device_put` and a `NamedSharding` splitting the new axis over
    a 1-D mesh of `devices`. A no-op where jax still has the function.
    """
    if hasattr(jax, "device_put_replicated"):
        return
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    def device_put_replicated(tree: Any, devices: list) -> Any:
        sharding = NamedSharding(Mesh(np.asarray(devices), ("devices",)), PartitionSpec("devices"))

        def put(leaf):
            leaf = jnp.asarray(leaf)
            return jax.device_put(jnp.broadcast_to(leaf, (len(devices),) + leaf.shape), sharding)

        return jax.tree.map(put, tree)

    jax.device_put_replicated = device_put_replicated


def load_env(name: str = "CartpoleBalance", episode_length: int | None = None):
    """The Playground env `name` on MJX's JAX implementation.

    `episode_length` overrides the env config's (Playground envs never truncate themselves: the
    training wrapper and `evaluate_policy` read the config's `episode_length`). `njmax` and
    `naconmax` size Warp's buffers only; MJX's JAX implementation ignores them.
    """
    from mujoco_playground import registry

    overrides: dict[str, Any] = {"impl": "jax"}
    if episode_length is not None:
        overrides["episode_length"] = int(episode_length)
    return registry.load(name, config_overrides=overrides)


def episode_length_of(env) -> int:
    """The episode length (control steps) in a Playground env's config."""
    return int(env.unwrapped._config.episode_length)


def reference_config(env_name: str, num_timesteps: int, **overrides) -> dict:
    """Playground's published brax PPO config for `env_name`, with `num_timesteps` and `overrides`."""
    from brax.training.agents.ppo import train as ppo
    from mujoco_playground.config import dm_control_suite_params

    config = dm_control_suite_params.brax_ppo_config(env_name).to_dict()
    unknown = set(overrides) - set(inspect.signature(ppo.train).parameters)
    if unknown:
        raise ValueError(f"not arguments of brax's ppo.train: {sorted(unknown)}")
    config.update(num_timesteps=int(num_timesteps), **overrides)
    return config


def brax_env_steps(config: dict) -> dict:
    """Env steps brax's PPO plays under `config` (its `ppo.train` keyword arguments).

    Returns `training` (what brax reports as its final `env_steps`, the `num_timesteps`
    rounded up to whole epochs), `per_iteration`, `granularity` (the steps of one iteration in
    every epoch: budgets are whole multiples of it) and `eval` (the steps of brax's own evals).
    """
    per_iteration = (config["batch_size"] * config["num_minibatches"] * config["unroll_length"]
                     * config["action_repeat"])
    epochs = max(config["num_evals"] - 1, 1) * max(config.get("num_resets_per_eval", 0), 1)
    granularity = epochs * per_iteration
    training = math.ceil(config["num_timesteps"] / granularity) * granularity
    evals = (int(config["num_evals"] > 1) + max(config["num_evals"] - 1, 1)) if config["num_evals"] > 0 else 0
    eval_episode = config["episode_length"] // config["action_repeat"] * config["action_repeat"]
    eval_steps = evals * config.get("num_eval_envs", 128) * eval_episode
    return {"training": training, "per_iteration": per_iteration, "granularity": granularity,
            "eval": eval_steps if config.get("run_evals", True) else 0}


def train_reference(env_name: str, num_timesteps: int, seed: int, **overrides):
    """Train brax's PPO on Playground's `env_name` with Playground's published hyperparameters.

    Only `num_timesteps` and the keys in `overrides` (e.g. `CPU_OVERRIDES`) differ from
    `brax_ppo_config(env_name)`. Returns `(make_policy, params, wall_s, metrics)`: brax's
    `make_policy` and inference params, the wall time of `ppo.train` (compiles and brax's
    periodic evals included) and a dict with the config used, the overrides, the env steps
    brax played and brax's own last eval metrics.
    """
    install_jax_compat()
    from brax.training.agents.ppo import train as ppo
    from mujoco_playground import wrapper

    config = reference_config(env_name, num_timesteps, **overrides)
    if config["num_envs"] > config["batch_size"] * config["num_minibatches"]:
        raise ValueError("num_envs must be <= batch_size * num_minibatches (brax plays "
                         "batch_size * num_minibatches // num_envs unrolls per iteration)")
    env = load_env(env_name, config["episode_length"])
    eval_env = load_env(env_name, config["episode_length"])
    progress: list[tuple[int, dict]] = []

    def progress_fn(step, step_metrics):
        progress.append((int(step), {k: float(v) for k, v in step_metrics.items()}))

    t0 = time.perf_counter()
    make_policy, params, _ = ppo.train(environment=env, eval_env=eval_env, seed=seed,
                                       wrap_env_fn=wrapper.wrap_for_brax_training,
                                       progress_fn=progress_fn, **config)
    jax.block_until_ready(params)
    wall_s = time.perf_counter() - t0

    last_step, last = progress[-1] if progress else (0, {})
    metrics = {
        "env_name": env_name, "seed": seed, "config": config,
        "overrides": {"num_timesteps": int(num_timesteps), **overrides},
        "env_steps": last_step, "env_steps_expected": brax_env_steps(config),
        "brax_eval_episode_reward": last.get("eval/episode_reward"),
        "brax_training_walltime_s": last.get("training/walltime"),
        "brax_training_sps": last.get("training/sps"),
        "curve": [(step, m.get("eval/episode_reward")) for step, m in progress],
        "wall_s": wall_s,
    }
    return make_policy, params, wall_s, metrics


def reference_policy(make_policy, params) -> Callable:
    """brax's deterministic policy as `policy_fn(obs [obs_dim], key) -> action [act_dim]`."""
    policy = make_policy(params, deterministic=True)
    return lambda obs, key: policy(obs, key)[0]


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def _returns(env, policy_fn: Callable, episodes: int, seed: jax.Array) -> jax.Array:
    horizon = episode_length_of(env)
    reset_keys, policy_keys = jax.random.split(jax.random.PRNGKey(seed))
    state = jax.vmap(env.reset)(jax.random.split(reset_keys, episodes))
    keys = jax.random.split(policy_keys, (horizon, episodes))

    def step(carry, step_keys):
        state, total, alive = carry
        action = jax.vmap(policy_fn)(state.obs, step_keys)
        state = jax.vmap(env.step)(state, action)
        total = total + jnp.where(alive, state.reward, 0.0)
        alive = alive & (state.done == 0)
        return (state, total, alive), None

    init = (state, jnp.zeros(episodes), jnp.ones(episodes, dtype=bool))
    (_, total, _), _ = jax.lax.scan(step, init, keys)
    return total


def evaluate_policy(env, policy_fn: Callable, episodes: int, seed: int):
    """Undiscounted return of `policy_fn` on `env` over `episodes` full episodes.

    `env` is an unwrapped Playground env (`load_env`); `policy_fn(obs [obs_dim], key) -> action
    [act_dim]` should be deterministic. Each episode starts from `env.reset` and runs the env
    config's `episode_length` control steps (vmapped over episodes, `lax.scan` over time,
    jitted); rewards after the first `done` are not counted. Returns
    `(mean, standard error, per-episode returns as np.ndarray)`.
    """
    per_episode = np.asarray(_returns(env, policy_fn, int(episodes), jnp.uint32(seed)), dtype=np.float64)
    stderr = per_episode.std(ddof=1) / np.sqrt(len(per_episode)) if len(per_episode) > 1 else 0.0
    return float(per_episode.mean()), float(stderr), per_episode


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="CartpoleBalance")
    parser.add_argument("--timesteps", type=int, default=552_960)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--episodes", type=int, default=128)
    parser.add_argument("--eval-seed", type=int, default=0,
                        help="seed of evaluate_policy's resets: every run is scored on the same episodes")
    parser.add_argument("--published-config", action="store_true",
                        help="train with Playground's config as published (no CPU_OVERRIDES)")
    parser.add_argument("--out", default="benchmarks/results/playground_reference.json")
    args = parser.parse_args()

    overrides = {} if args.published_config else CPU_OVERRIDES
    env = load_env(args.env)
    runs = []
    print(f"{'seed':>4}  {'return (mean ± se)':>20}  {'brax eval':>9}  {'wall s':>7}  {'env steps':>10}")
    for seed in args.seeds:
        make_policy, params, wall_s, metrics = train_reference(args.env, args.timesteps, seed, **overrides)
        mean, se, per_episode = evaluate_policy(env, reference_policy(make_policy, params), args.episodes,
                                             args.eval_seed)
        metrics.update(return_mean=mean, return_se=se, returns=per_episode.tolist(), episodes=args.episodes)
        runs.append(metrics)
        print(f"{seed:>4}  {mean:>11.1f} ± {se:<6.1f}  {metrics['brax_eval_episode_reward'] or float('nan'):>9.1f}"
              f"  {wall_s:>7.1f}  {metrics['env_steps']:>10d}", flush=True)
        print("      brax eval curve (env steps: return): "
              + ", ".join(f"{step}: {ret:.0f}" for step, ret in metrics["curve"] if ret is not None), flush=True)

    means = np.array([r["return_mean"] for r in runs])
    summary = {"env_name": args.env, "num_timesteps": args.timesteps, "episodes": args.episodes,
               "eval_seed": args.eval_seed,
               "episode_length": episode_length_of(env), "overrides": overrides,
               "return_mean_over_seeds": float(means.mean()),
               "return_se_over_seeds": float(means.std(ddof=1) / np.sqrt(len(means))) if len(means) > 1 else 0.0,
               "wall_s_mean": float(np.mean([r["wall_s"] for r in runs])),
               "jax_version": jax.__version__, "backend": jax.default_backend(), "runs": runs}
    print(f"mean over seeds: {summary['return_mean_over_seeds']:.1f} ± {summary['return_se_over_seeds']:.1f}")
    with open(args.out, "w") as f:
        json.dump(summary, f, indent=1)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
