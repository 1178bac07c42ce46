"""The default run's quality bar across the lab's family space (issue 28, item 7), slow.

`benchmarks/defaults_battery.py` draws a seeded battery of scalar_linear families (other a
ranges of either sign and up to |a| = 1.25, N 1..64, horizons 20..200 with open-loop growth up
to 1e16, lam 0.01..10, either sign of b) and trains the default config on each; docs/results.md holds the full table. This test
reruns three of its hardest families under the default config and asserts the bar: mean regret
<= 1% and worst-task regret <= 1.5% of |J*| for both populations.
"""

from __future__ import annotations

import os
import sys

import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
import defaults_battery as battery  # noqa: E402

# The battery's (seed 0, 24 families) hardest under the default config: 17 (N=29, lam=7.5: the
# largest generalist worst-task regret, 0.68%), 5 (N=3, a in [-0.761, 0.964] so the optimal gains
# change sign: the largest generalist mean regret) and 9 (a up to 1.217 at H=177: open-loop growth
# 1.3e15, where the untrained gradient's squared norm overflows float32 and only
# `train.base.clip_by_global_norm` keeps the updates from being zeroed).
HARDEST = (17, 5, 9)


def test_battery_draw_is_the_documented_one():
    """The ids above (and docs/results.md's table) name these draws."""
    fams = battery.draw_families(0, 24)
    assert [f["n_tasks"] for f in fams].count(1) >= 1 and max(f["n_tasks"] for f in fams) == 64
    assert {k: fams[17][k] for k in ("n_tasks", "horizon", "lam")} == {"n_tasks": 29, "horizon": 109, "lam": 7.5376}
    assert {k: fams[5][k] for k in ("n_tasks", "a_min", "a_max")} == {"n_tasks": 3, "a_min": -0.761, "a_max": 0.964}
    assert {k: fams[9][k] for k in ("n_tasks", "a_max", "horizon")} == {"n_tasks": 2, "a_max": 1.217, "horizon": 177}


@pytest.mark.slow
@pytest.mark.parametrize("family_id", HARDEST)
def test_defaults_hold_the_bar(family_id, tmp_path_factory):
    fam = battery.draw_families(0, 24)[family_id]
    cache = tmp_path_factory.getbasetemp() / "defaults_battery_cache"
    row = battery.run_family(fam, caches={"compilation_cache": str(cache / "xla"),
                                          "program_cache": str(cache / "programs")})
    assert row["status"] == "finished"
    for pop in ("generalist", "specialists"):
        assert row[f"{pop}_regret_rel"] <= battery.MEAN_BAR, (pop, row)
        assert row[f"{pop}_worst_task_regret_rel"] <= battery.WORST_BAR, (pop, row)
