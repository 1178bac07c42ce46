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
    return time_chunk(jax.jit(make_chunk(pop, updates), donate_argnums=0), state, family, repeats)


def time_chunk(jitted_chunk, state, family, repeats: int) -> dict:
    """Compile `jitted_chunk(state, family)` ahead of time, warm up once, time `repeats` calls:
    -> {"compile_s", "seconds_per_call" (median), "times_s"}."""
    t0 = time.perf_counter()
    chunk = jitted_chunk.lower(state, family).compile()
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


def time_call(jitted, *args, repeats: int) -> dict:
    """Compile `jitted(*args)` ahead of time, warm up once, time `repeats` calls on the same
    arguments: -> {"compile_s", "seconds_per_call" (median), "times_s"}."""
    t0 = time.perf_counter()
    call = jitted.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(call(*args))  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(call(*args))
        times.append(time.perf_counter() - t0)
    return {"compile_s": compile_s, "seconds_per_call": statistics.median(times), "times_s": times}


# (header, row key, format) of the columns every benchmark prints.
COLUMNS = [("size", "size", "{:>6}"), ("N", "n_tasks", "{:>4}"), ("eps/task", "episodes_per_task", "{:>8}"),
           ("compile s", "compile_s", "{:>9.2f}"), ("ms/update", "ms_per_update", "{:>10.2f}"),
           ("env-steps/s", "env_steps_per_s", "{:>12.3g}")]


def report(name: str, rows: list[dict], out: str, extra_columns=()) -> None:
    """Print the table of `rows` (extra (header, key, format) columns after N) and write
    `out/<name>_<backend>.json` with the backend, device and jax version."""
    import json
    import os
    import platform
    import re

    backend, device = jax.default_backend(), jax.devices()[0].device_kind
    columns = COLUMNS[:2] + list(extra_columns) + COLUMNS[2:]
    print(f"backend={backend} device={device} jax={jax.__version__}")
    width = lambda fmt: int(re.search(r">(\d+)", fmt).group(1))
    print(" ".join(header.rjust(width(fmt)) for header, _, fmt in columns))
    for r in rows:
        r = {**r, "ms_per_update": 1e3 * r["seconds_per_update"]}
        print(" ".join(fmt.format(r[key]) for _, key, fmt in columns))
    os.makedirs(out, exist_ok=True)
    path = os.path.join(out, f"{name}_{backend}.json")
    with open(path, "w") as f:
        json.dump({"backend": backend, "device": device, "jax": jax.__version__, "host": platform.node(),
                   "cpu_count": os.cpu_count(), "rows": rows}, f, indent=1)
    print(f"wrote {path}")
