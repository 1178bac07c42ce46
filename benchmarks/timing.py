"""Shared timing for the benchmark scripts: compile once ahead of time, warm up, then time
`repeats` calls of a jitted chunk of updates (median), blocking on the result."""

from __future__ import annotations

import statistics
import time

import jax

from gensp_jax import make_chunk


def time_population(pop, family, updates: int, repeats: int, seed: int = 0) -> dict:
    """-> {"compile_s", "seconds_per_call" (median), "times_s"} for `updates` updates a call."""
    state = jax.jit(pop.init)(jax.random.PRNGKey(seed), family)
    t0 = time.perf_counter()
    chunk = jax.jit(make_chunk(pop, updates), donate_argnums=0).lower(state, family).compile()
    compile_s = time.perf_counter() - t0
    state, _ = chunk(state, family)  # warm-up
    jax.block_until_ready(state)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        state, _ = chunk(state, family)
        jax.block_until_ready(state)
        times.append(time.perf_counter() - t0)
    return {"compile_s": compile_s, "seconds_per_call": statistics.median(times), "times_s": times}
