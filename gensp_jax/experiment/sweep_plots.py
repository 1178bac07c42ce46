"""Plots of a sweep study (`sweep_report.build_study`). On log axes the lines are geometric
means over seeds and the bands their 95% t-intervals (a t-interval of the log values), which
stay positive; cells with a non-positive value fall back to the arithmetic mean +- 95% t.

- `regret_vs_N.png`: regret of both populations vs N at each data budget n, with the fitted
  C sqrt(dN/n) and C sqrt(d/n) curves.
- `regret_vs_n.png`: regret vs n at several N (log-log), with the fitted curves.
- `worst_vs_mean.png` (problem 5): regret of the mean and of the worst task vs N.
- `heldout_vs_param.png`: held-out regret vs the task parameter at several N, training range
  shaded (interpolation inside, extrapolation outside).
"""

from __future__ import annotations

import os

import numpy as np

POPS = ("generalist", "specialists")
COLORS = {"generalist": "C0", "specialists": "C3"}


def feature(pop: str, d: float, N, n):
    """The lesson's estimation-error shape: sqrt(d N / n) (specialists) or sqrt(d / n). Here, not
    in `sweep_report` (which fits it and imports it from here), so that the report can draw
    these plots without a circle."""
    N, n = np.broadcast_arrays(np.asarray(N, np.float64), np.asarray(n, np.float64))
    return np.sqrt(d * N / n) if pop == "specialists" else np.sqrt(d / n)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _band(ax, x, stats, color, label, ls="-o"):
    m = np.array([s.get("gmean", s["mean"]) for s in stats])
    lo = np.array([s.get("g_lo", s["mean"] - s["ci95"]) for s in stats])
    hi = np.array([s.get("g_hi", s["mean"] + s["ci95"]) for s in stats])
    ax.plot(x, m, ls, color=color, label=label, ms=4)
    ax.fill_between(x, np.maximum(lo, 1e-3 * np.abs(m)), hi, color=color, alpha=0.2, lw=0)


def _pick(values, k=4):
    values = sorted(set(values))
    if len(values) <= k:
        return values
    idx = np.unique(np.round(np.linspace(0, len(values) - 1, k)).astype(int))
    return [values[i] for i in idx]


def _regret_panels(study, x: str, panel: str):
    """One panel per value of `panel` ("N" or "n", up to 4 picked), each with both populations'
    regret against `x` (bands over seeds) -> (plt, fig, [(ax, panel value, x values)])."""
    plt = _plt()
    cells = study["cells"]
    values = _pick([c[panel] for c in cells])
    fig, axes = plt.subplots(1, len(values), figsize=(4.6 * len(values), 4), dpi=100, squeeze=False)
    panels = []
    for ax, v in zip(axes[0], values):
        sel = sorted((c for c in cells if c[panel] == v), key=lambda c: c[x])
        xs = np.array([c[x] for c in sel], float)
        for p in POPS:
            _band(ax, xs, [c[p]["regret"] for c in sel], COLORS[p], p)
        ax.set_yscale("log")
        panels.append((ax, v, xs))
    return plt, fig, panels


def _save(plt, fig, path, title):
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def regret_vs_N(path, study):
    fits, unit = study.get("fits", {}), study["points"][0]["budget_unit"]
    plt, fig, panels = _regret_panels(study, "N", "n")
    for ax, n, N in panels:
        for p in POPS:
            if p in fits:
                grid = np.geomspace(N.min(), N.max(), 50)
                ax.plot(grid, fits[p]["C"] * feature(p, fits["d"], grid, n), "--", color=COLORS[p], lw=1,
                        label=f"{fits[p]['model']}, C={fits[p]['C']:.2g} (R²={fits[p]['r2']:.2f})")
        ax.set_xscale("log", base=2)
        ax.set_xlabel("number of tasks N")
        ax.set_ylabel("regret J*_spec - J (mean over tasks)")
        ax.set_title(f"fixed total budget n = {n:g} {unit}")
        ax.legend(fontsize=7)
    _save(plt, fig, path, f"{study['points'][0]['family']} / {study['points'][0]['trainer']}: regret vs N "
          f"\n(geometric mean over seeds, band: 95% t-interval; fits on arithmetic means)")


def regret_vs_n(path, study):
    fits, q = study.get("fits", {}), study.get("problem2", {})
    plt, fig, panels = _regret_panels(study, "n", "N")
    for ax, N, n in panels:
        grid = np.geomspace(n.min(), n.max(), 50) if n.size > 1 else n
        for p in POPS:
            if p in fits:
                ax.plot(grid, fits[p]["C"] * feature(p, fits["d"], N, grid), "--", color=COLORS[p], lw=1,
                        label=f"fit {fits[p]['model']}")
                if "C" in q:  # with the approximation term: A_p + C sqrt(...), one C (problem 2)
                    A = q["A_specialists" if p == "specialists" else "A_generalist"]
                    ax.plot(grid, A + q["C"] * feature(p, fits["d"], N, grid), ":", color=COLORS[p], lw=1.5,
                            label=f"fit A + C*sqrt(..) (joint R²={q['r2']:.2f})")
        ax.set_xscale("log")
        ax.set_xlabel(f"data budget n ({study['points'][0]['budget_unit']})")
        ax.set_ylabel("regret")
        ax.set_title(f"N = {N}" + ("" if n.size > 1 else " (one n in this sweep)"))
        ax.legend(fontsize=7)
    _save(plt, fig, path, "regret vs data:\nfitted C sqrt(d/n) (generalist), C sqrt(dN/n) (specialists)")


def worst_vs_mean(path, study):
    plt = _plt()
    cells = study["cells"]
    ns = _pick([c["n"] for c in cells], 3)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), dpi=100)
    styles = ["-o", "-s", "-^"]
    for k, n in enumerate(ns):
        sel = sorted((c for c in cells if c["n"] == n), key=lambda c: c["N"])
        N = np.array([c["N"] for c in sel], float)
        for p in POPS:
            label = f"{p}, n={n:g}"
            _band(axes[0], N, [c[p]["regret"] for c in sel], COLORS[p], label, styles[k])
            _band(axes[1], N, [c[p]["worst_task_regret"] for c in sel], COLORS[p], label, styles[k])
    for ax, title in zip(axes, ("mean over tasks", "worst task")):
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xlabel("number of tasks N")
        ax.set_ylabel(f"regret ({title})")
        ax.set_title(f"regret of the {title}")
        ax.legend(fontsize=7)
    p5 = study["problem5"]
    _save(plt, fig, path, f"problem 5: generalist better on the mean, worse on the worst task at "
          f"{len(p5['generalist_better_mean_worse_worst'])}/{p5['n_points']} points")


def heldout_vs_param(path, study):
    plt = _plt()
    held = study.get("heldout", [])
    if not held:
        return False
    n_best = max(h["n"] for h in held)
    sel = [h for h in held if h["n"] == n_best]
    Ns = _pick([h["N"] for h in sel])
    fig, axes = plt.subplots(1, len(Ns), figsize=(4.6 * len(Ns), 4), dpi=100, squeeze=False)
    names = [k for k in sel[0]["tasks"][0] if k not in POPS + ("region", "oracle", "oracle_J")]
    x_name = names[0]
    for ax, N in zip(axes[0], Ns):
        h = next(h for h in sel if h["N"] == N)
        tasks = sorted(h["tasks"], key=lambda t: t[x_name])
        x = np.array([t[x_name] for t in tasks])
        ref = tasks[0]["oracle"]
        for p in POPS:
            label = p if p == "generalist" else "nearest trained specialist"
            _band(ax, x, [t[p]["regret"] for t in tasks], COLORS[p], label)
        inside = [t[x_name] for t in tasks if t["region"] == "interpolation"]
        if inside:
            ax.axvspan(min(inside), max(inside), color="0.9", zorder=0, label="interpolation range")
        ax.set_yscale("log")
        ax.set_xlabel(f"task parameter {x_name}")
        ax.set_ylabel(f"held-out regret vs {'J* (' + ref + ')' if ref != 'best_specialist' else 'nearest specialist'}")
        ax.set_title(f"N = {N}, n = {n_best:g}")
        ax.legend(fontsize=7)
    _save(plt, fig, path, "held-out tasks: interpolation (shaded) and extrapolation")
    return True


def write_all(sweep_dir: str, study: dict) -> list[str]:
    out = []
    for name, fn in (("regret_vs_N.png", regret_vs_N), ("regret_vs_n.png", regret_vs_n),
                     ("worst_vs_mean.png", worst_vs_mean), ("heldout_vs_param.png", heldout_vs_param)):
        path = os.path.join(sweep_dir, name)
        if fn(path, study) is not False:
            out.append(path)
    return out
