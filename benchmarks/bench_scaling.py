"""Scaling over devices: throughput of the population trainers on a 1, 2, 4, 8-device mesh.

Each trainer is a label and Hydra overrides of the experiment config (family, trainer, policy...),
so any family/trainer pair runs here, e.g. an MJX family once one exists:
    --config "mjx_ppo:family=<mjx family>,trainer=ppo"
Weak scaling: `--episodes-per-task` episodes per task per device (work grows with the devices).
Strong scaling: `--episodes-per-task` x max(devices) episodes per task whatever the device count.
Both populations run (generalist lanes over every device, specialists split over the mesh's task
axis, see `gensp_jax.sharding`); env steps count each simulated step once, summed over both.
Efficiency = throughput(k) / (k x throughput(1)) (for strong scaling: speedup / k).

Prints a table and writes `benchmarks/results/scaling_<backend>.json`. On CPU, `--cpu-devices 8`
makes 8 virtual devices (they share the host's cores: the numbers test the code path, not the
scaling). Usage:
    python benchmarks/bench_scaling.py [--devices 1,2,4,8] [--modes weak,strong]
        [--episodes-per-task 256] [--common family.n_tasks=8,family.horizon=50]
        [--config LABEL:OVERRIDES ...] [--updates 10] [--repeats 3] [--cpu-devices 8]
"""

from __future__ import annotations

import argparse
import os
import sys

DEFAULT_CONFIGS = ["diffrollout:trainer=diffrollout", "ppo:trainer=ppo,trainer.minibatches=4"]


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--devices", default="1,2,4,8", help="mesh sizes (those above the visible count are skipped)")
    parser.add_argument("--modes", default="weak,strong")
    parser.add_argument("--episodes-per-task", type=int, default=256,
                        help="weak: per task per device; strong: x max(devices), in total")
    parser.add_argument("--common", default="family.n_tasks=8,family.horizon=50",
                        help="comma list of overrides for every config")
    parser.add_argument("--config", action="append", default=None,
                        help="LABEL:comma list of overrides (repeatable); default: diffrollout and ppo")
    parser.add_argument("--updates", type=int, default=10, help="updates per timed call")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--cpu-devices", type=int, default=0, help="virtual CPU devices (CPU runs only)")
    parser.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results"))
    return parser.parse_args(argv)


def split_overrides(text: str) -> list[str]:
    """`a=1,b=[2,3]` -> ["a=1", "b=[2,3]"] (commas inside brackets stay)."""
    out, depth, cur = [], 0, ""
    for ch in text:
        depth += (ch in "[(") - (ch in "])")
        if ch == "," and depth == 0:
            out.append(cur)
            cur = ""
        else:
            cur += ch
    return [o for o in out + [cur] if o]


def bench(overrides: list[str], updates: int, repeats: int) -> dict:
    """Build the experiment of `overrides` (mesh included), compile its chunk once on the mesh,
    time `repeats` calls (median) after a warm-up."""
    import jax
    from omegaconf import OmegaConf

    from gensp_jax import make_chunk
    from gensp_jax.experiment import cli
    from gensp_jax.experiment.config import lane_steps, validate
    from gensp_jax.experiment.build import build

    base = [f"run.chunk_updates={updates}", f"trainer.updates={updates * (repeats + 1)}", "run_dir=unused",
            "run.compilation_cache=null"]
    cfg = validate(OmegaConf.to_container(cli.compose(overrides + base), resolve=True))
    exp = build(cfg)
    layout = exp.layout
    family = layout.put(exp.train_family)
    abstract = exp.abstract_state()
    state = layout.jit_init(exp.trainer.init, abstract)(layout.put(jax.random.PRNGKey(cfg.seed)), family)
    from timing import time_chunk  # main() put benchmarks/ on the path (after setting XLA_FLAGS)

    timing = time_chunk(layout.jit_chunk(make_chunk(exp.trainer, updates), abstract), state, family, repeats)
    compile_s, times, t = timing["compile_s"], timing["times_s"], timing["seconds_per_call"]
    budget = cfg.budget.as_dict(cfg.trainer.updates, lane_steps(cfg.trainer, exp.spec.env.horizon))
    steps = budget["env_steps_total"] // cfg.trainer.updates * updates
    return {"family": exp.spec.name, "trainer": cfg.trainer_name, "n_tasks": exp.spec.train.n_tasks,
            "horizon": exp.spec.env.horizon, "devices": layout.n_devices, "mesh_tasks": layout.tasks,
            "mesh_episodes": layout.episodes, "mesh": f"{layout.tasks}x{layout.episodes}",
            "episodes_per_task": cfg.budget.specialist_episodes,
            "updates_per_call": updates, "compile_s": compile_s, "seconds_per_update": t / updates,
            "env_steps_per_update": steps // updates, "env_steps_per_s": steps / t, "times_s": times}


def main(argv=None):
    args = parse_args(argv)
    if args.cpu_devices:  # before jax is imported: the device count is fixed at backend start
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                                   f" --xla_force_host_platform_device_count={args.cpu_devices}").strip()
    import jax

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from timing import report

    from gensp_jax.experiment.config import ConfigError

    visible = len(jax.devices())
    counts = [int(d) for d in args.devices.split(",")]
    skipped = [d for d in counts if d > visible]
    counts = [d for d in counts if d <= visible]
    if skipped:
        print(f"skipping {skipped} devices: {visible} visible ({jax.devices()[0].device_kind})")
    common = split_overrides(args.common)
    rows = []
    for entry in args.config or DEFAULT_CONFIGS:
        label, _, text = entry.partition(":")
        for mode in args.modes.split(","):
            base = None
            for d in counts:
                eps = args.episodes_per_task * (d if mode == "weak" else max(counts))
                overrides = common + split_overrides(text) + [
                    "budget.mode=matched_per_task", f"budget.episodes_per_task={eps}", f"mesh.devices={d}"]
                try:
                    r = bench(overrides, args.updates, args.repeats)
                except ConfigError as e:  # e.g. episodes that do not split over d devices
                    print(f"{label} {mode} {d} devices: skipped: {e}", flush=True)
                    continue
                base = base or r
                r["efficiency"] = r["env_steps_per_s"] / (d / base["devices"] * base["env_steps_per_s"])
                rows.append({"size": label, "mode": mode, **r})
                print(f"{label} {mode} {d} devices: {r['env_steps_per_s']:.3g} env-steps/s, "
                      f"efficiency {r['efficiency']:.2f}", flush=True)
    report("scaling", rows, args.out, extra_columns=[
        ("mode", "mode", "{:>6}"), ("devices", "devices", "{:>7}"), ("mesh", "mesh", "{:>5}"),
        ("efficiency", "efficiency", "{:>10.2f}")])


if __name__ == "__main__":
    main()
