#!/usr/bin/env bash
# The GPU measurements of docs/results.md, one device call's worth at a time, each part under its
# own time limit so a slow part cannot cost the rest. Usage on the GPU machine, after the wheels
# are installed (../shared/gpu/README.md): bash benchmarks/gpu_batch.sh PART...
# Output goes under $OUT. "Capped": the MJX solver capped at 2 iterations of 5 line-search
# steps, for raw, ours and brax alike ($CAPPED: inverted_pendulum, N=16, 4096 lanes).
# PART is one of (the docs/results.md table each one fills):
#   diffrollout         bench_diffrollout.py ("Differentiable-rollout trainer throughput")
#   mjx_raw             each family's raw MJX rate at 4k and 32k lanes ("MJX: raw step throughput")
#   mjx_ppo, mjx_ppo_whole   raw, ours (brax's unroll) and brax, the model's solver; ours on whole
#                       episodes ("MJX: our PPO against brax's PPO", H100 table)
#   mjx_raw_ip, mjx_ppo_capped   inverted_pendulum's raw rate with the model's solver; raw, ours
#                       and brax capped ("MJX: capping the constraint solver", the H200 table)
#   profile_trained_capped   profile_ppo.py's parts of one update, capped ("MJX: where a PPO
#                       update's time goes")
# and the parts "Not yet measured on a GPU" names:
#   ppo, sweep          bench_ppo.py ("PPO throughput"); bench_sweep.py ("Sweep throughput")
#   mjx_ppo_hopper      raw, ours and brax on the brax adapter's hopper (the model's solver)
#   mjx_ppo_32k         mjx_ppo_capped's rows at 32768 lanes
set -u
OUT=${OUT:-/tmp/out}
mkdir -p "$OUT"
export XLA_PYTHON_CLIENT_PREALLOCATE=false
CAPPED="--families inverted_pendulum --lanes 4096 --steps 200 --ppo-env inverted_pendulum --n-tasks 16
  --ppo-lanes 4096 --horizon 200 --threshold 150 --solver 2,5 --brax-timesteps 5000000 --brax-evals 10"
# capped LIMIT DIR ARGS...: bench_mjx.py on $CAPPED's setting (later ARGS override it) under a
# LIMIT-second timeout, output under $OUT/DIR.
capped() { local limit=$1 dir=$2; shift 2
  timeout "$limit" python3 benchmarks/bench_mjx.py $CAPPED "$@" --out "$OUT/$dir"; }
for part in "$@"; do
  echo "=== $part ($(date +%T))"
  case $part in
    diffrollout) timeout 150 python3 benchmarks/bench_diffrollout.py --sizes lab,large --remat 0,1 \
        --repeats 3 --out "$OUT" ;;
    mjx_raw) timeout 240 python3 benchmarks/bench_mjx.py --families pendulum,cartpole,reacher,reacher_multi,hopper \
        --lanes 4096,32768 --steps 200 --skip ours,brax --out "$OUT" ;;
    mjx_ppo) timeout 330 python3 benchmarks/bench_mjx.py --families inverted_pendulum --lanes 4096 --steps 200 \
        --ppo-env inverted_pendulum --n-tasks 16 --ppo-lanes 4096 --horizon 200 --threshold 150 \
        --time-budget 90 --brax-timesteps 5000000 --brax-evals 10 --out "$OUT" ;;
    mjx_ppo_whole) timeout 200 python3 benchmarks/bench_mjx.py --families inverted_pendulum --lanes 4096 --steps 200 \
        --ppo-env inverted_pendulum --n-tasks 16 --ppo-lanes 4096 --horizon 200 --threshold 150 \
        --time-budget 90 --ours-unroll 0 --skip raw,brax --out "$OUT/whole_episodes" ;;
    mjx_raw_ip) timeout 120 python3 benchmarks/bench_mjx.py --families inverted_pendulum --lanes 4096 --steps 200 \
        --skip ours,brax --out "$OUT/default_solver" ;;
    mjx_ppo_capped) capped 360 capped --time-budget 90 ;;
    profile_trained_capped) timeout 360 python3 benchmarks/profile_ppo.py --lanes 4096 --n-tasks 16 \
        --unroll-length 20 --minibatches 8 --only "raw,raw states,reset,collect,population,pop rollout,replay,learn together,learn apart" --train-to 150 \
        --train-budget 40 --solver 2,5 --out "$OUT/profile_capped" ;;
    ppo) timeout 200 python3 benchmarks/bench_ppo.py --sizes lab,large --repeats 2 --out "$OUT" ;;
    sweep) timeout 300 python3 benchmarks/bench_sweep.py --n-tasks 1,4,16,64 --out "$OUT" ;;
    mjx_ppo_hopper) timeout 330 python3 benchmarks/bench_mjx.py --families hopper --lanes 4096 --steps 200 \
        --ppo-env hopper --n-tasks 16 --ppo-lanes 4096 --horizon 200 --threshold 300 --time-budget 40 \
        --brax-timesteps 4000000 --brax-evals 4 --out "$OUT/hopper" ;;
    mjx_ppo_32k) capped 300 capped_32k --lanes 32768 --ppo-lanes 32768 --brax-timesteps 30000000 \
        --time-budget 40 ;;
    *) echo "unknown part $part" ;;
  esac 2>&1 | grep -v -i "warning" | tail -60
done
