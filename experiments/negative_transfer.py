"""Problem 3 (negative transfer): the bandit family with and without a task descriptor.

Trains `experiment=bandit` twice, with `policy=no_context` (the generalist sees nothing of the
task) and with the default task-id context, and writes `OUT/negative_transfer.json`. Expected:
regret 1/2 without a descriptor whatever is learned, ~0 with one; specialists ~0 in both.

    python experiments/negative_transfer.py OUT [hydra overrides...]
"""

from __future__ import annotations

import json
import os
import sys

from omegaconf import OmegaConf

from gensp_jax.experiment import cli
from gensp_jax.experiment.config import validate
from gensp_jax.experiment.run import train


def main():
    out, overrides = sys.argv[1], sys.argv[2:]
    result = {}
    for name, policy in (("no_descriptor", "no_context"), ("task_id", "lab_mlp")):
        cfg = cli.compose(["experiment=bandit", f"policy={policy}", "run.progress=false",
                           f"run_dir={os.path.join(out, name)}"] + overrides)
        config = OmegaConf.to_container(cfg, resolve=True)
        report = train(validate(config), config, log=lambda *a: None)
        result[name] = {pop: {"mean": report["populations"][pop]["mean"], "regret": report["populations"][pop]["regret"]}
                        for pop in ("generalist", "specialists")}
        print(f"{name:>14}: generalist mean {result[name]['generalist']['mean']:.3f} regret "
              f"{result[name]['generalist']['regret']:.3f} | specialists regret {result[name]['specialists']['regret']:.3f}")
    with open(os.path.join(out, "negative_transfer.json"), "w") as f:
        json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
