"""Plots of a sweep study (`sweep_report.build_study`). On log axes the lines are geometric
means over seeds and the bands their 95% t-intervals (a t-interval of the log values), which
stay positive; cells with a non-positive value fall back to the arithmetic mean +- 95% t.

- `regret_vs_N.png`: regret of both populations vs N at each data budget n, with the fitted
  C sqrt(dN/n) and C sqrt(d/n) curves.
- `regret_vs_n.png`: regret vs n at several N (log-log), with the fitted curves.
- `worst_vs_mean.png` (problem 5): regret of the mean and of the worst task vs N.

A panel is drawn only for a value with at least two points to join; a sweep of one n (or one N)
draws its regret against the other variable instead and says so in the title. Cells with
a non-positive value are left off the log axes, and each panel says how many.
- `heldout_vs_param.png`: held-out regret vs the task parameter at several N, training range
  shaded (interpolation inside, extrapolation outside).
"""

from __future__ import annotations

import os

import numpy as np

from gensp_jax.experiment.plots import _plt, legend_outside, save, wrap

POPS = ("generalist", "specialists")
COLORS = {"generalist": "C0", "specialists": "C3"}


def feature(pop: str, d: float, N, n):
    """The lesson's estimation-error shape: sqrt(d N / n) (specialists) or sqrt(d / n). Here, not
    in `sweep_report` (which fits it and imports it from here), so that the report can draw
    these plots without a circle."""
    N, n = np.broadcast_arrays(np.asarray(N, np.float64), np.asarray(n, np.float64))
    return np.sqrt(d * N / n) if pop == "specialists" else np.sqrt(d / n)


def _band(ax, x, stats, color, label, ls="-o") -> int:
    """Seed statistics `stats` against `x` as a line with a 95% band, on a log axis: cells whose
    value is not positive are left out -> how many were."""
    m = np.array([s.get("gmean", s["mean"]) for s in stats], np.float64)
    lo = np.array([s.get("g_lo", s["mean"] - s["ci95"]) for s in stats], np.float64)
    hi = np.array([s.get("g_hi", s["mean"] + s["ci95"]) for s in stats], np.float64)
    ok = np.isfinite(m) & (m > 0)
    if ok.any():
        ax.plot(x[ok], m[ok], ls, color=color, label=label, ms=4)
        if ok.sum() > 1:
            ax.fill_between(x[ok], np.maximum(lo[ok], 1e-3 * m[ok]), hi[ok], color=color, alpha=0.2, lw=0)
        else:  # one cell: its interval as an error bar (a band of one x is invisible)
            ax.errorbar(x[ok], m[ok], yerr=[m[ok] - np.maximum(lo[ok], 1e-3 * m[ok]), hi[ok] - m[ok]], fmt="none",
                        ecolor=color, capsize=3, lw=1)
    return int((~ok).sum())


def _note_dropped(ax, dropped: int) -> None:
    if dropped:
        ax.text(0.02, 0.02, f"{dropped} cell(s) with regret <= 0 not drawn (log axis)", transform=ax.transAxes,
                fontsize=7, color="0.3")


def _pick(values, k=4):
    values = sorted(set(values))
    if len(values) <= k:
        return values
    idx = np.unique(np.round(np.linspace(0, len(values) - 1, k)).astype(int))
    return [values[i] for i in idx]


AXIS = {"N": "number of tasks N", "n": "data budget n"}


def _regret_panels(study, x: str, panel: str, width=4.2):
    """One panel per value of `panel` ("N" or "n", up to 4 picked) holding at least two values of
    `x`, each with both populations' regret against `x` (bands over seeds); where no value of
    `panel` has two, one panel against the other variable instead (a sweep of one N or one n)
    -> (plt, fig, [(ax, panel value, x values)], x, panel)."""
    plt = _plt()
    cells = study["cells"]
    values = [v for v in sorted({c[panel] for c in cells}) if len({c[x] for c in cells if c[panel] == v}) > 1]
    if not values:  # every curve would be a single point: draw against the other variable
        x, panel = panel, x
        values = sorted({c[panel] for c in cells})
    values = _pick(values)
    fig, axes = plt.subplots(1, len(values), figsize=(max(width * len(values) + 0.6, 7.0), 5.2), dpi=100,
                             squeeze=False, layout="constrained")
    panels = []
    for ax, v in zip(axes[0], values):
        sel = sorted((c for c in cells if c[panel] == v), key=lambda c: c[x])
        xs = np.array([c[x] for c in sel], float)
        dropped = sum(_band(ax, xs, [c[p]["regret"] for c in sel], COLORS[p], p) for p in POPS)
        _note_dropped(ax, dropped)
        ax.set_yscale("log")
        ax.set_xscale("log", base=2 if x == "N" else 10)
        ax.set_xlabel(AXIS[x] + ("" if x == "N" else f" ({study['points'][0]['budget_unit']})"))
        ax.grid(True, which="major", alpha=0.3)
        panels.append((ax, v, xs))
    panels[0][0].set_ylabel("regret J* - J (mean over tasks)")
    return plt, fig, panels, x, panel


def _fit_lines(ax, study, x: str, fixed: float, xs, joint: bool) -> None:
    """Section 3's fitted curves over `xs` (the other variable at `fixed`); `joint`: problem 2's
    A + C sqrt(..) too."""
    fits, q = study.get("fits", {}), study.get("problem2", {})
    if xs.size < 2:
        return
    grid = np.geomspace(xs.min(), xs.max(), 50)
    N, n = (grid, fixed) if x == "N" else (fixed, grid)
    for p in POPS:
        if p in fits:
            ax.plot(grid, fits[p]["C"] * feature(p, fits["d"], N, n), "--", color=COLORS[p], lw=1,
                    label=f"fit {fits[p]['model']}, C={fits[p]['C']:.2g} (R²={fits[p]['r2']:.2f})")
            if joint and "C" in q:  # with the approximation term: A_p + C sqrt(...), one C (problem 2)
                A = q["A_specialists" if p == "specialists" else "A_generalist"]
                ax.plot(grid, A + q["C"] * feature(p, fits["d"], N, n), ":", color=COLORS[p], lw=1.5,
                        label=f"fit A + C sqrt(..), {p} (joint R²={q['r2']:.2f})")


def _panel_title(panel: str, v, unit: str) -> str:
    return f"n = {v:g} {unit}" if panel == "n" else f"N = {v}"


def _head(study) -> str:
    p = study["points"][0]
    return f"{p['family']} / {p['trainer']}"


def _regret_plot(path, study, x: str, panel: str, title: str, joint: bool):
    unit = study["points"][0]["budget_unit"]
    plt, fig, panels, x_drawn, panel_drawn = _regret_panels(study, x, panel)
    for ax, v, xs in panels:
        _fit_lines(ax, study, x_drawn, v, xs, joint)
        ax.set_title(_panel_title(panel_drawn, v, unit), fontsize=10)
    if x_drawn != x:
        xs = sorted({c[x] for c in study["cells"]})
        title += (f"\n(one {x} = {xs[0]:g} in this sweep: regret against {x_drawn} instead)" if len(xs) == 1
                  else f"\n(no {panel} of this sweep has two values of {x}: regret against {x_drawn} instead)")
    return _save(plt, fig, path, title, fig.get_figwidth())


def _save(plt, fig, path, title, width):
    legend_outside(fig, fig.axes)
    fig.suptitle(wrap(title, width - 0.4, 10), fontsize=10)
    return save(plt, fig, path)


def regret_vs_N(path, study):
    return _regret_plot(path, study, "N", "n", f"{_head(study)}: regret vs N at a fixed total budget n\n"
                        "(line: geometric mean over seeds, band: 95% t-interval; fits on arithmetic means)",
                        joint=False)


def regret_vs_n(path, study):
    return _regret_plot(path, study, "n", "N", f"{_head(study)}: regret vs data budget n: fitted C sqrt(d/n) "
                        "(generalist), C sqrt(dN/n) (specialists)", joint=True)


def worst_vs_mean(path, study):
    plt = _plt()
    cells = study["cells"]
    x, other = ("N", "n") if len({c["N"] for c in cells}) > 1 else ("n", "N")
    fixed = _pick([c[other] for c in cells], 3)
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.2), dpi=100, layout="constrained")
    styles = ["-o", "--s", ":^"]
    dropped = [0, 0]
    for k, v in enumerate(fixed):
        sel = sorted((c for c in cells if c[other] == v), key=lambda c: c[x])
        xs = np.array([c[x] for c in sel], float)
        for p in POPS:
            label = f"{p}, {other}={v:g}"
            dropped[0] += _band(axes[0], xs, [c[p]["regret"] for c in sel], COLORS[p], label, styles[k])
            dropped[1] += _band(axes[1], xs, [c[p]["worst_task_regret"] for c in sel], COLORS[p], label, styles[k])
    for ax, what, d in zip(axes, ("mean over tasks", "worst task"), dropped):
        ax.set_xscale("log", base=2 if x == "N" else 10)
        ax.set_yscale("log")
        ax.set_xlabel(AXIS[x])
        ax.set_ylabel(f"regret ({what})")
        ax.set_title(f"regret of the {what}", fontsize=10)
        ax.grid(True, which="major", alpha=0.3)
        _note_dropped(ax, d)
    p5 = study["problem5"]
    return _save(plt, fig, path, f"problem 5: the generalist better on the mean, worse on the worst task at "
          f"{len(p5['generalist_better_mean_worse_worst'])}/{p5['n_points']} points", 11)


def heldout_vs_param(path, study):
    plt = _plt()
    held = study.get("heldout", [])
    if not held:
        return False
    n_best = max(h["n"] for h in held)
    sel = [h for h in held if h["n"] == n_best]
    Ns = _pick([h["N"] for h in sel])
    fig, axes = plt.subplots(1, len(Ns), figsize=(max(4.2 * len(Ns) + 0.6, 7.0), 5.2), dpi=100, squeeze=False,
                             layout="constrained")
    names = [k for k in sel[0]["tasks"][0] if k not in POPS + ("region", "oracle", "oracle_J")]
    x_name = names[0]
    ref = sel[0]["tasks"][0]["oracle"]
    for ax, N in zip(axes[0], Ns):
        h = next(h for h in sel if h["N"] == N)
        tasks = sorted(h["tasks"], key=lambda t: t[x_name])
        x = np.array([t[x_name] for t in tasks])
        dropped = 0
        for p in POPS:
            label = p if p == "generalist" else "nearest trained specialist"
            dropped += _band(ax, x, [t[p]["regret"] for t in tasks], COLORS[p], label)
        _note_dropped(ax, dropped)
        inside = [t[x_name] for t in tasks if t["region"] == "interpolation"]
        if inside:
            ax.axvspan(min(inside), max(inside), color="0.9", zorder=0, label="interpolation range")
        ax.set_yscale("log")
        ax.set_xlabel(f"task parameter {x_name}")
        ax.set_title(f"N = {N}", fontsize=10)
        ax.grid(True, which="major", alpha=0.3)
    reference = f"J* ({ref})" if ref != "best_specialist" else "nearest specialist"
    axes[0, 0].set_ylabel(f"held-out regret vs {reference}")
    return _save(plt, fig, path, f"{_head(study)}: held-out tasks at n = {n_best:g} "
                 f"{study['points'][0]['budget_unit']}: interpolation (shaded) and extrapolation", fig.get_figwidth())


def write_all(sweep_dir: str, study: dict) -> list[str]:
    out = []
    for name, fn in (("regret_vs_N.png", regret_vs_N), ("regret_vs_n.png", regret_vs_n),
                     ("worst_vs_mean.png", worst_vs_mean), ("heldout_vs_param.png", heldout_vs_param)):
        path = os.path.join(sweep_dir, name)
        if fn(path, study) is not False:
            out.append(path)
    return out
