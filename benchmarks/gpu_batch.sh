#!/usr/bin/env bash
# One device-tool call's worth of GPU measurements (see benchmarks/RESULTS.md), each part under
# its own time limit so a slow part cannot cost the rest. Usage on the GPU machine, after the
# wheels are installed (../shared/gpu/README.md): bash benchmarks/gpu_batch.sh PART...
# Output goes under $OUT. "Capped": the MJX solver capped at 2 iterations of 5 line-search
# steps, for raw, ours and brax alike ($CAPPED: inverted_pendulum, N=16, 4096 lanes).
# PART is one of:
#   diffrollout, diffrollout_graphs   bench_diffrollout.py; the second under CUDA graphs over while loops
#   ppo, sweep                        bench_ppo.py; bench_sweep.py
#   mjx_raw                           each family's raw MJX rate at 4k and 32k lanes
#   mjx_raw_ip                        inverted_pendulum's raw rate, the model's solver
#   mjx_ppo, mjx_ppo_whole            raw, ours (brax's unroll) and brax; ours on whole episodes
#   profile, profile_trained          profile_ppo.py; with segments, the replay rows, a trained policy
#   mjx_ppo_capped, profile_trained_capped   mjx_ppo / profile_trained, capped
#   learn, learn_graphs               bench_learn.py's optimizer and loop variants (capped, kernel
#                                     profiles); loop and stacked under CUDA graphs, and unrolled
#   mjx_ppo_stacked, mjx_ppo_loop     mjx_ppo_capped's rows with ours stacked (make_ppo(stack=True));
#                                     ours unstacked alone
#   mjx_ppo_u40                       ours stacked and brax at 40 steps per lane per update in 8
#                                     minibatches: half the gradient steps per env step
#   mjx_ppo_32k                       mjx_ppo_stacked at 32768 lanes
#   mjx_ppo_ab                        raw, then ours stacked and unstacked, no brax, 20 s of training
#                                     each (at most 190 s: for a call with little device time left)
#   mjx_ppo_graphs                    mjx_ppo_ab's raw and stacked rows under $WHILE_GRAPHS
#   mjx_ppo_hopper                    raw, ours and brax on the brax adapter's hopper (the model's
#                                     solver, 4096 lanes): the contact-rich family
#   loop_ops                          loop_ops.py: the ops a step of the rollout and of raw holds on
#                                     this backend (compiles only)
# The next calls (RESULTS' sessions 18-19), one device call each: `mjx_ppo_hopper mjx_ppo_ab`,
# `mjx_ppo_32k mjx_ppo_graphs`, `mjx_ppo_u40 learn loop_ops`. `mjx_ppo_stacked mjx_ppo_32k
# mjx_ppo_loop` also fits one.
set -u
OUT=${OUT:-/tmp/out}
mkdir -p "$OUT"
export XLA_PYTHON_CLIENT_PREALLOCATE=false
CAPPED="--families inverted_pendulum --lanes 4096 --steps 200 --ppo-env inverted_pendulum --n-tasks 16
  --ppo-lanes 4096 --horizon 200 --threshold 150 --solver 2,5 --brax-timesteps 5000000 --brax-evals 10"
WHILE_GRAPHS="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
# capped LIMIT DIR ARGS...: bench_mjx.py on $CAPPED's setting (later ARGS override it) under a
# LIMIT-second timeout, output under $OUT/DIR.
capped() { local limit=$1 dir=$2; shift 2
  timeout "$limit" python3 benchmarks/bench_mjx.py $CAPPED "$@" --out "$OUT/$dir"; }
# The A/B rows at 20 s of training, no brax: raw and ours stacked.
AB_STACKED="--time-budget 20 --skip brax --ours-stack on"
for part in "$@"; do
  echo "=== $part ($(date +%T))"
  case $part in
    diffrollout) timeout 150 python3 benchmarks/bench_diffrollout.py --sizes lab,large --remat 0,1 --unroll 1,5 \
        --repeats 3 --out "$OUT" ;;
    diffrollout_graphs) XLA_FLAGS="$WHILE_GRAPHS" timeout 120 python3 benchmarks/bench_diffrollout.py \
        --sizes large --remat 1 --unroll 1,5 --repeats 3 --out "$OUT/while_graphs" ;;
    ppo) timeout 200 python3 benchmarks/bench_ppo.py --sizes lab,large --repeats 2 --out "$OUT" ;;
    mjx_raw) timeout 240 python3 benchmarks/bench_mjx.py --families pendulum,cartpole,reacher,reacher_multi,hopper \
        --lanes 4096,32768 --steps 200 --skip ours,brax --out "$OUT" ;;
    mjx_ppo) timeout 330 python3 benchmarks/bench_mjx.py --families inverted_pendulum --lanes 4096 --steps 200 \
        --ppo-env inverted_pendulum --n-tasks 16 --ppo-lanes 4096 --horizon 200 --threshold 150 \
        --time-budget 90 --brax-timesteps 5000000 --brax-evals 10 --out "$OUT" ;;
    mjx_ppo_whole) timeout 200 python3 benchmarks/bench_mjx.py --families inverted_pendulum --lanes 4096 --steps 200 \
        --ppo-env inverted_pendulum --n-tasks 16 --ppo-lanes 4096 --horizon 200 --threshold 150 \
        --time-budget 90 --ours-unroll 0 --skip raw,brax --out "$OUT/whole_episodes" ;;
    profile_trained) timeout 360 python3 benchmarks/profile_ppo.py --lanes 4096 --n-tasks 16 --unroll-length 20 \
        --minibatches 8 --only "raw,reset,collect,population,pop rollout,replay,learn together,learn apart" --train-to 150 --train-budget 40 \
        --profile /tmp/ppo_trace_segments --out "$OUT/profile_segments" ;;
    mjx_raw_ip) timeout 120 python3 benchmarks/bench_mjx.py --families inverted_pendulum --lanes 4096 --steps 200 \
        --skip ours,brax --out "$OUT/default_solver" ;;
    mjx_ppo_capped) capped 360 capped --time-budget 90 ;;
    mjx_ppo_stacked) capped 250 capped_stacked --time-budget 40 --ours-stack on ;;
    mjx_ppo_loop) capped 110 capped_loop --time-budget 30 --skip raw,brax --ours-stack off ;;
    mjx_ppo_u40) capped 200 u40_stacked --time-budget 40 --unroll 40 --ours-stack on --skip raw ;;
    mjx_ppo_32k) capped 300 capped_32k --lanes 32768 --ppo-lanes 32768 --brax-timesteps 30000000 \
        --time-budget 40 --ours-stack on ;;
    mjx_ppo_hopper) timeout 330 python3 benchmarks/bench_mjx.py --families hopper --lanes 4096 --steps 200 \
        --ppo-env hopper --n-tasks 16 --ppo-lanes 4096 --horizon 200 --threshold 300 --time-budget 40 \
        --brax-timesteps 4000000 --brax-evals 4 --out "$OUT/hopper" ;;
    mjx_ppo_graphs) XLA_FLAGS="$WHILE_GRAPHS" capped 100 graphs_stacked $AB_STACKED ;;
    mjx_ppo_ab) capped 100 ab_stacked $AB_STACKED
      capped 90 ab_loop --time-budget 20 --skip raw,brax --ours-stack off ;;
    loop_ops) timeout 200 python3 benchmarks/loop_ops.py --lanes 4096 --n-tasks 16 --solver 2,5 --top 12 \
        --rows "pop rollout:20,raw:200,raw states:200" --out "$OUT" ;;
    profile_trained_capped) timeout 360 python3 benchmarks/profile_ppo.py --lanes 4096 --n-tasks 16 \
        --unroll-length 20 --minibatches 8 --only "raw,raw states,reset,collect,population,pop rollout,replay,learn together,learn apart" --train-to 150 \
        --train-budget 40 --solver 2,5 --out "$OUT/profile_capped" ;;
    learn) timeout 240 python3 benchmarks/bench_learn.py --lanes 4096 --n-tasks 16 --solver 2,5 --unrolls 1 \
        --variants loop,stacked,cond,flat --profile /tmp/learn_trace --out "$OUT/learn" ;;
    learn_graphs) XLA_FLAGS="$WHILE_GRAPHS" timeout 120 python3 benchmarks/bench_learn.py --lanes 4096 --n-tasks 16 --solver 2,5 \
        --variants loop,stacked --unrolls 1 --out "$OUT/learn_graphs"
      timeout 90 python3 benchmarks/bench_learn.py --lanes 4096 --n-tasks 16 --solver 2,5 --variants stacked \
        --unrolls 8 --out "$OUT/learn_unroll" ;;
    profile) timeout 150 python3 benchmarks/profile_ppo.py --lanes 4096 --n-tasks 16 --profile /tmp/ppo_trace \
        --out "$OUT" ;;
    sweep) timeout 300 python3 benchmarks/bench_sweep.py --n-tasks 1,4,16,64 --out "$OUT" ;;
    *) echo "unknown part $part" ;;
  esac 2>&1 | grep -v -i "warning" | tail -60
done
