"""Human-readable tables of a report (the CLI prints these)."""

from __future__ import annotations


def format_table(report: dict) -> str:
    """Per task: descriptor, generalist J, specialists J (and the DR generalist's, the hybrid's), oracle J*; then
    mean / worst / q10 /
    regret rows, the problem-1 decomposition, each embodiment's means (several embodiments) and
    the classical baselines."""
    pops = [p for p in ("generalist", "specialists", "dr_generalist", "hybrid") if p in report["populations"]]
    titles = {"generalist": "generalist", "specialists": "specialists", "dr_generalist": "DR generalist",
              "hybrid": "hybrid"}
    oracle = {"lqr": "J* (LQR)", "exact": "J* (exact)"}.get(report["oracle"], "J* (best spec.)")
    names = [k for k in report["tasks"][0] if k not in ("task", "nearest_train_task", "instruction")]
    head = ["task"] + names + [c for p in pops for c in (titles[p], "+-")] + [oracle]
    rows = []
    for i, t in enumerate(report["tasks"]):
        cells = [c for p in pops for c in (f"{report['populations'][p]['per_task'][i]['J']:.5f}",
                                           f"{report['populations'][p]['per_task'][i]['J_stderr']:.1e}")]
        rows.append([str(t["task"])] + [f"{t[n]:.4g}" for n in names] + cells + [f"{report['oracle_J'][i]:.5f}"])
    pad = [""] * len(names)
    for label, key, fmt in (("mean", "mean", "{:.5f}"), ("worst", "worst", "{:.5f}"),
                            ("q10", "q10", "{:.5f}"), ("regret", "regret", "{:.5f}"),
                            ("regret %", "regret_rel", "{:.3%}"),
                            ("worst-task regret %", "worst_task_regret_rel", "{:.3%}")):
        oracle_cell = f"{report['oracle_mean']:.5f}" if key == "mean" else (
            f"{min(report['oracle_J']):.5f}" if key == "worst" else "")
        rows.append([label] + pad + [c for p in pops for c in (fmt.format(report["populations"][p][key]), "")]
                    + [oracle_cell])
    widths = [max(len(r[c]) for r in rows + [head]) for c in range(len(head))]
    line = lambda r: "  ".join(x.rjust(w) for x, w in zip(r, widths))
    out = [f"{report['family']} ({report['split']} split, N={report['n_tasks']}): {report['estimator']}",
           line(head), line(["-" * w for w in widths])]
    out += [line(r) for r in rows[: len(report["tasks"])]]
    out += [line(["-" * w for w in widths])] + [line(r) for r in rows[len(report["tasks"]):]]
    d = report["decomposition"]
    out.append(f"decomposition of the generalist's regret: optimization error of specialists "
               f"{d['optimization_error_specialists']:.5f} + generalist vs trained specialists "
               f"{d['generalist_vs_specialists']:.5f}")
    if "context_gain" in report:
        c = report["context_gain"]
        out.append(f"context gain (generalist - DR generalist, paired): {c['mean']:+.5f} +- {c['mean_stderr']:.1e}; "
                   f"better on tasks {c['tasks_better'] or 'none'}, worse on {c['tasks_worse'] or 'none'} (> 2 s.e.)")
    for t in report["tasks"]:
        if "instruction" in t:
            out.append(f"task {t['task']}: \"{t['instruction']}\"")
    for e in report.get("embodiments", []):
        out.append(f"embodiment {e['embodiment']:<10} tasks {e['tasks'][0]}-{e['tasks'][-1]}: generalist "
                   f"{e['generalist_mean']:.5f}  specialists {e['specialists_mean']:.5f}  generalist vs "
                   f"specialists {e['generalist_vs_specialists_rel']:+.2%}")
    for name, b in report.get("baselines", {}).items():
        out.append(f"baseline {name:<20} mean {b['mean']:.5f}  worst {b['worst']:.5f}  "
                   f"regret {b['regret_rel']:.3%}")
    if "timing" in report and "total_s" in report["timing"]:
        t = report["timing"]
        out.append(f"timing: compile {t['compile_s']:.2f} s, train {t['train_s']:.2f} s, total "
                   f"{t['total_s']:.2f} s, {t['env_steps']:.3g} env steps "
                   f"({t['env_steps_per_s']:.3g}/s), {t['n_train_compiles']} train compile(s)")
    return "\n".join(out)
