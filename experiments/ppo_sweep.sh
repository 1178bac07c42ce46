#!/usr/bin/env bash
# PPO against the Riccati optimum on both linear families, at a few budgets. Each line is one
# `gensp-train` run; the report's regret_rel per population is printed at the end.
# Usage: bash experiments/ppo_sweep.sh OUT_DIR [extra overrides...]
set -euo pipefail
out=${1:-runs/ppo_sweep}; shift || true
train() { python3 -c "from gensp_jax.experiment.cli import train_main; train_main()" "$@" run.progress=false; }
for fam in seed_lab joint_lqr; do
  for cfg in "trainer.updates=1000" "trainer.updates=1000 budget.episodes_per_task=256"; do
    name=$(echo "$fam $cfg" | tr ' =.' '__-')
    mkdir -p $out; train experiment=$fam trainer=ppo $cfg run_dir=$out/$name "$@" > $out/$name.log 2>&1 || { echo "FAILED $name"; tail -5 $out/$name.log; continue; }
    python3 -c "
import json,sys; r=json.load(open('$out/$name/report.json'))
g,s=r['populations']['generalist'],r['populations']['specialists']
print('$name', 'gen %.4f worst %.4f | spec %.4f worst %.4f | env steps %d | train %.1fs' % (g['regret_rel'], g['worst_task_regret_rel'], s['regret_rel'], s['worst_task_regret_rel'], r['timing']['env_steps'], r['timing']['train_s']))"
  done
done
