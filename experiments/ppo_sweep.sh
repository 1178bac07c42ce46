#!/usr/bin/env bash
# PPO against the Riccati optimum on both linear families, for a few policies and budgets. Each
# point is one `gensp-train` run; the report's regret per population is printed as it finishes.
# Usage: bash experiments/ppo_sweep.sh OUT_DIR [extra overrides...]
set -uo pipefail
out=${1:-runs/ppo_sweep}; shift || true
mkdir -p "$out"
train() { python3 -c "from gensp_jax.experiment.cli import train_main; train_main()" "$@" run.progress=false; }
for fam in seed_lab joint_lqr; do
  for policy in multihead lab_mlp film; do
    for cfg in "trainer.updates=1000 budget.episodes_per_task=256"; do
      name=$(echo "$fam $policy $cfg" | tr ' =.' '__-')
      if ! train experiment=$fam trainer=ppo policy=$policy $cfg run_dir=$out/$name "$@" > $out/$name.log 2>&1; then
        echo "FAILED $name"; tail -3 $out/$name.log; continue
      fi
      python3 -c "
import json; r=json.load(open('$out/$name/report.json'))
g,s=r['populations']['generalist'],r['populations']['specialists']
print('$name', 'gen %.4f worst %.4f | spec %.4f worst %.4f | env steps %.3g | train %.1fs' % (g['regret_rel'], g['worst_task_regret_rel'], s['regret_rel'], s['worst_task_regret_rel'], r['timing']['env_steps'], r['timing']['train_s']))"
    done
  done
done
