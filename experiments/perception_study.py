"""Perception and instruction contexts at N=8 on the depth reacher (`experiment=reacher_depth`).

Four runs on the same eight tasks (link lengths and masses), the same budget and seed:
  depth_descriptor   the generalist sees the depth image and the task's descriptor; beside it
                     the specialists and the hybrid (its frozen encoder, a head per task)
  depth_instruction  the generalist reads the task's sentence instead (policy=instruction_cnn)
  depth_task_id      a learned task-id embedding instead (policy.context=task_id)
  target_descriptor  the same family told the target's coordinates instead of seeing it
                     (family.observation=target, an MLP policy): what perception costs
Each run is also evaluated on its held-out split (new tasks; for the instruction run also a
paraphrase of every training task). gensp-compare then pairs the three depth runs on common episodes
and routes each task of depth_descriptor (generalist, specialist or hybrid head).
Writes OUT/perception_study.json and prints the tables (docs/results.md holds the figures).

    python experiments/perception_study.py OUT [hydra overrides for every run...]
"""

from __future__ import annotations

import importlib.util
import json
import os
import sys
import time

from gensp_jax import api
from gensp_jax.deploy.compare import run_compare
from gensp_jax.experiment.run import evaluate_run

RUNS = {
    "depth_descriptor": [],
    "depth_instruction": ["policy=instruction_cnn", "populations.hybrid=false"],
    "depth_task_id": ["policy.context=task_id", "populations.hybrid=false"],
    "target_descriptor": ["family.observation=target", "policy=physics_mlp", "policy.encoder=[64]",
                          "populations.hybrid=false"],
}


def summary(report: dict) -> dict:
    """Each population's mean, worst task and regret against the run's specialists, per task J."""
    spec = report["populations"]["specialists"]
    out = {}
    for name, pop in report["populations"].items():
        out[name] = {"mean": pop["mean"], "worst": pop["worst"],
                     "gap_to_specialists_rel": (spec["mean"] - pop["mean"]) / abs(spec["mean"]),
                     "per_task": [t["J"] for t in pop["per_task"]]}
    return out


def main():
    out, overrides = sys.argv[1], sys.argv[2:]
    os.makedirs(out, exist_ok=True)
    result = {"overrides": overrides, "runs": {}}
    for name, extra in RUNS.items():
        run_dir = os.path.join(out, name)
        t0 = time.perf_counter()
        trained = api.train(["experiment=reacher_depth", "run.progress=false"] + extra + overrides, run_dir=run_dir,
                            log=lambda *a: None)
        held = evaluate_run(run_dir, "heldout")
        r = trained.report
        result["runs"][name] = {"train": summary(r), "heldout": summary(held), "wall_s": time.perf_counter() - t0,
                                "timing": r["timing"], "budget": r["budget"],
                                "instructions": [t.get("instruction") for t in held["tasks"]]}
        g = result["runs"][name]["train"]["generalist"]
        print(f"{name:>18}: generalist {g['mean']:.2f} (gap {g['gap_to_specialists_rel']:+.1%}), specialists "
              f"{result['runs'][name]['train']['specialists']['mean']:.2f}, {time.perf_counter() - t0:.0f} s",
              flush=True)
    depth = [os.path.join(out, n) for n in ("depth_descriptor", "depth_instruction", "depth_task_id")]
    plots = importlib.util.find_spec("matplotlib") is not None
    report, plans = run_compare(depth, out_dir=os.path.join(out, "compare"), plots=plots)
    result["compare_pairs"] = report["pairs"]
    result["deployment"] = plans["depth_descriptor"]
    print("router (depth_descriptor):", plans["depth_descriptor"]["summary"])
    with open(os.path.join(out, "perception_study.json"), "w") as f:
        json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
