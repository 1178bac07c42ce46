"""What a PPO update's loops hold on this backend: the top-level ops of a compiled loop body.

Compiles `profile_ppo.py`'s rows (its setting's arguments) and, for each row's `while` loops
whose trip count XLA knows to be the row's TRIP (`--rows ROW:TRIP,...`), counts the ops of
their bodies by kind (fusion, dot, custom-call, copy, ...) and by the jax op name they came
from, cut to `--depth` levels of the name stack. On a GPU each fusion, dot and custom call of a loop body is a kernel launch per
iteration, which at small batches costs more than the arithmetic; on the CPU the count is the
same kind of figure, with other fusion decisions (and threefry as loops of its own).

  python benchmarks/loop_ops.py --lanes 4096 --n-tasks 16 --solver 2,5 --rows "pop rollout:20,raw:200,raw states:200"
  CPU check: python benchmarks/loop_ops.py --lanes 64 --n-tasks 2 --horizon 20 --rows "pop rollout:20"
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import re

import jax

from profile_ppo import parts, setting_arguments, setting_family

# Ops that are no work of their own (tuple plumbing, views, constants).
FREE = {"parameter", "get-tuple-element", "tuple", "constant", "bitcast"}
INSTRUCTION = re.compile(r"^\s*(?:ROOT )?%?[\w.\-]+ = \S+ ([a-z][\w\-]*)\(")


def computations(hlo: str) -> dict[str, list[str]]:
    """The HLO module text's computations: name -> instruction lines."""
    comps, name = {}, None
    for line in hlo.splitlines():
        head = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$", line)
        if head and not line.startswith(" "):
            name = head.group(1)
            comps[name] = []
        elif name and line.strip() == "}":
            name = None
        elif name:
            comps[name].append(line)
    return comps


def loop_bodies(hlo: str, trip: int) -> list[str]:
    """Names of the bodies of the `while` loops with known trip count `trip`."""
    found = re.findall(r'while\(.*?body=%?([\w.\-]+).*?"known_trip_count":\{"n":"(\d+)"\}', hlo)
    return list(dict.fromkeys(body for body, n in found if int(n) == trip))


def body_ops(lines: list[str], depth: int) -> tuple[collections.Counter, collections.Counter]:
    """(ops by kind, ops by (kind, jax op name cut to `depth`)) of a computation's lines."""
    kinds, names = collections.Counter(), collections.Counter()
    for line in lines:
        m = INSTRUCTION.match(line)
        if not m or m.group(1) in FREE:
            continue
        op = re.search(r'op_name="([^"]+)"', line)
        name = re.sub(r"^jit\([^)]*\)/(jit\(main\)/)?", "", op.group(1)) if op else "?"
        kinds[m.group(1)] += 1
        names[(m.group(1), "/".join(name.split("/")[:depth]))] += 1
    return kinds, names


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    setting_arguments(p, minibatches=8, unroll_length=20)  # docs/results.md's setting: segments of 20, 8 minibatches
    p.add_argument("--rows", default="pop rollout:20",
                   help="comma list of ROW:TRIP, a profile_ppo.py row and the trip count of its loops to report")
    p.add_argument("--depth", type=int, default=6, help="levels of the jax op name to group by")
    p.add_argument("--top", type=int, default=20)
    args = p.parse_args()
    spec = setting_family(args)
    _, _, table = parts(spec, args.lanes, args.n_tasks, args.epochs, args.minibatches, args.unroll_length)
    loops = []
    for item in args.rows.split(","):
        row, trip = item.rsplit(":", 1)
        entry = table[row]
        fn, fargs, _ = entry() if callable(entry) else entry
        hlo = jax.jit(fn).lower(*fargs).compile().as_text()
        comps = computations(hlo)
        print(f"backend={jax.default_backend()} row {row!r}: loops of {trip} trips", flush=True)
        for body in loop_bodies(hlo, int(trip)):
            kinds, names = body_ops(comps[body], args.depth)
            print(f"{sum(kinds.values())} ops: " + ", ".join(f"{k} {v}" for k, v in kinds.most_common()))
            for (kind, name), count in names.most_common(args.top):
                print(f"{count:>6} {kind:<12} {name}")
            loops.append({"row": row, "trip": int(trip), "body": body, "ops": sum(kinds.values()), "kinds": dict(kinds),
                          "names": [[kind, name, count] for (kind, name), count in names.most_common()]})
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"loop_ops_{jax.default_backend()}.json")
    with open(path, "w") as f:
        json.dump({"backend": jax.default_backend(), "args": vars(args), "loops": loops}, f, indent=1)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
