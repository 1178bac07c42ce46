"""Behavior cloning vs the number of expert demonstrations per task (section 5 / issue 3).

A thin wrapper over the sweep machinery (`gensp_jax.experiment.sweep`): trains
`experiment=seed_lab trainer=bc` at n_i in {1, 4, 16, 64, 256} demonstrations per task, one run
directory per point (`OUT/trainer.demos_per_task=<n>/`; the task-id context ties the network
to N and each n_i sets the padded data length, so each point is its own program), then writes
`OUT/bc_data_sweep.json` (per n: each population's mean return, regret and gap to the expert)
and `OUT/bc_data_sweep.png` (gap vs n, log-log). The expert is the Riccati-optimal policy, so
its return is the exact J*. Rerunning resumes. `gensp-sweep-report OUT` gives the full study.

    python experiments/bc_data_sweep.py OUT [--n 1,4,16,64,256] [hydra overrides...]
"""

from __future__ import annotations

import argparse
import json
import os

from gensp_jax.experiment import sweep


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("out")
    parser.add_argument("--n", default="1,4,16,64,256")
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_args()
    ns = [int(x) for x in args.n.split(",")]
    overrides = ["experiment=seed_lab", "trainer=bc", f"trainer.demos_per_task={','.join(map(str, ns))}",
                 "run.progress=false", "run.plots=false"] + args.overrides
    sweep.run_sweep(args.out, overrides, log=print, report=False)
    rows = []
    for n in ns:
        with open(os.path.join(args.out, f"trainer.demos_per_task={n}", "report.json")) as f:
            report = json.load(f)
        row = {"demos_per_task": n, "expert_mean": report["oracle_mean"]}
        for pop in ("generalist", "specialists"):
            p = report["populations"][pop]
            row[pop] = {"mean": p["mean"], "worst": p["worst"], "regret": p["regret"],
                        "gap_to_expert_rel": p["regret_rel"], "worst_task_gap_rel": p["worst_task_regret_rel"]}
        rows.append(row)
        print(f"n={n:4d}  generalist gap {row['generalist']['gap_to_expert_rel']:.3%}  "
              f"specialists gap {row['specialists']['gap_to_expert_rel']:.3%}", flush=True)
    with open(os.path.join(args.out, "bc_data_sweep.json"), "w") as f:
        json.dump({"family": "scalar_linear", "trainer": "bc", "expert": "riccati", "points": rows}, f, indent=1)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    for pop in ("generalist", "specialists"):
        ax.loglog(ns, [max(r[pop]["gap_to_expert_rel"], 1e-6) for r in rows], "o-", label=pop)
    ax.set_xlabel("expert demonstrations per task n_i")
    ax.set_ylabel("relative gap to the expert's return")
    ax.set_title("BC on scalar_linear: gap vs data")
    ax.legend()
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "bc_data_sweep.png"))
    print(f"wrote {os.path.join(args.out, 'bc_data_sweep.json')}")


if __name__ == "__main__":
    main()
