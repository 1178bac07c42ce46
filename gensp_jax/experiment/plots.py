"""PNG plots of a run: learning curves against the oracle, per-task regret side by side.

- `learning_curves.png`: per chunk of updates, each population's training-batch regret
  J* - J on a log axis against env steps where the family has an exact oracle (its return on a
  linear axis otherwise; the behaviour-cloning loss against updates for pure BC, which has no
  returns), the line the mean over tasks and the band the spread over tasks.
- `per_task_<split>.png`: the evaluation's regret J*_i - J_i per task with standard-error bars;
  without an exact oracle, the returns J_i on an axis fit to the data and, below them, the
  generalists' gap to the trained specialists.

Reads the flat rows of `metrics.jsonl` (`step`, `env_steps`, `P/loss`, `P/mean_return`,
`P/regret`, `P/task_{i}/return`, `P/task_{i}/regret`, ... for each population P); missing keys and
NaN values (PPO before a lane's first episode ends) leave gaps, never errors.

`PlotWorker` renders them in a child process started when the run starts, so that importing
matplotlib overlaps the run's own start-up and compile instead of adding to its wall time. The
child runs this file as a script (`python plots.py`), importing only numpy and matplotlib.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap
import warnings

import numpy as np

POPS = ("generalist", "specialists", "dr_generalist", "hybrid")
COLORS = {"generalist": "C0", "specialists": "C3", "dr_generalist": "C2", "hybrid": "C4"}
LABELS = {"generalist": "generalist", "specialists": "specialists", "dr_generalist": "DR generalist (no context)",
          "hybrid": "hybrid (frozen generalist encoder + per-task heads)"}
EXACT = ("lqr", "exact")  # oracles with exact J*; `best_specialist` is the trained specialists


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def wrap(text: str, width_in: float, fontsize: float = 10) -> str:
    """`text` broken into lines that fit `width_in` inches at `fontsize` (each line of it wrapped
    on its own), so that a title never runs past the figure's edges."""
    chars = max(20, int(width_in * 72 / (0.55 * fontsize)))
    return "\n".join(textwrap.fill(line, chars) for line in text.split("\n"))


def legend_outside(fig, axes, fontsize: float = 8) -> None:
    """One legend for `axes` (duplicate labels once), below them, in as many columns as fit the
    figure's width (constrained layout makes room for it)."""
    seen = {}
    for ax in np.ravel(axes):
        for h, label in zip(*ax.get_legend_handles_labels()):
            if not label.startswith("_"):
                seen.setdefault(label, h)
    if seen:
        longest = max(len(line) for label in seen for line in label.split("\n"))
        column_in = longest * 0.55 * fontsize / 72 + 0.7  # text + handle + spacing
        ncol = max(1, min(len(seen), int(0.95 * fig.get_figwidth() // column_in)))
        fig.legend(list(seen.values()), list(seen), loc="outside lower center", ncol=ncol, fontsize=fontsize,
                   frameon=False)


def save(plt, fig, path: str):
    """`fig` written to `path` and closed -> `fig` (its artists stay readable, for tests)."""
    fig.savefig(path)
    plt.close(fig)
    return fig


# ----------------------------------------------------------------------------- metrics columns


def _num(v) -> float:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else math.nan


def _column(metrics: list[dict], key: str) -> np.ndarray:
    """`[T]` float values of `key` per row, NaN where a row lacks it."""
    return np.array([_num(m.get(key)) for m in metrics], np.float64)


def _has(metrics: list[dict], key: str) -> bool:
    return any(key in m for m in metrics)


def _task_columns(metrics: list[dict], pop: str, what: str, n: int) -> np.ndarray | None:
    """`[T, N]` of `P/task_{i}/what`, or None where no row has any of them."""
    keys = [f"{pop}/task_{i}/{what}" for i in range(n)]
    if not any(_has(metrics, k) for k in keys):
        return None
    return np.stack([_column(metrics, k) for k in keys], axis=1)


def _quiet(fn, *args, **kwargs):
    """numpy's nan-reductions without their all-NaN warnings (an all-NaN row gives NaN)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return fn(*args, **kwargs)


def _spread(tasks: np.ndarray) -> tuple[np.ndarray, np.ndarray, str]:
    """(lo, hi, what) of the per-task values `[T, N]` at each row: min-max over up to 10 tasks,
    the 10-90% quantiles over more."""
    if tasks.shape[1] <= 10:
        return _quiet(np.nanmin, tasks, axis=1), _quiet(np.nanmax, tasks, axis=1), "min-max over tasks"
    lo, hi = _quiet(np.nanquantile, tasks, [0.1, 0.9], axis=1)
    return lo, hi, "10-90% over tasks"


def _x_axis(metrics: list[dict]) -> tuple[np.ndarray, str]:
    """Env steps where the rows count any (cumulative, all populations), else updates."""
    env = _column(metrics, "env_steps")
    if np.all(np.isfinite(env)) and env.size and env[-1] > 0:
        return env, "env steps (cumulative, all populations)"
    return _column(metrics, "step"), "updates"


def _curves(report: dict, metrics: list[dict], kind: str) -> dict:
    """pop -> (mean `[T]`, per-task `[T, N]` or None) of `kind` ("regret", "return", "loss").
    Regret missing from the rows but computable (rows of older runs: the report's exact J*,
    rows with returns) is derived from them: the report's oracle mean minus the batch's mean
    return, per task J*_i minus the task's return."""
    n, out = report["n_tasks"], {}
    for pop in POPS:
        mean_key = {"regret": "regret", "return": "mean_return", "loss": "loss"}[kind]
        if _has(metrics, f"{pop}/{mean_key}"):
            out[pop] = (_column(metrics, f"{pop}/{mean_key}"), _task_columns(metrics, pop, kind, n))
        elif kind == "regret" and _has(metrics, f"{pop}/mean_return"):
            tasks = _task_columns(metrics, pop, "return", n)
            out[pop] = (report["oracle_mean"] - _column(metrics, f"{pop}/mean_return"),
                        None if tasks is None else np.asarray(report["oracle_J"], np.float64) - tasks)
    return out


def _curve_kind(report: dict, metrics: list[dict]) -> str:
    """What the learning curves show: "regret" (exact oracle), "return", or "loss" (pure BC, or
    no finite return in any row yet)."""
    has_return = any(np.isfinite(_column(metrics, f"{p}/mean_return")).any() for p in POPS)
    if report.get("trainer") == "bc" or not has_return:
        return "loss"
    return "regret" if report.get("oracle") in EXACT and report.get("oracle_J") is not None else "return"


def _positive(arrays) -> np.ndarray:
    v = np.concatenate([np.ravel(a) for a in arrays] or [np.array([])])
    return v[np.isfinite(v) & (v > 0)]


def _log_floor(curves: dict) -> float | None:
    """Where a log axis draws the values below it (<= 0 among them): half the smallest positive
    value, but at most 3 decades below the smallest positive mean and 8 below the largest mean
    (per-task values where no mean is positive); None where no value is positive."""
    means = _positive([m for m, _ in curves.values()])
    every = _positive([m for m, _ in curves.values()] + [t for _, t in curves.values() if t is not None])
    if every.size == 0:
        return None
    if means.size == 0:
        return float(max(every.min() / 2, every.max() * 1e-8))
    return float(max(every.min() / 2, means.min() * 1e-3, means.max() * 1e-8))


def _limits(values: np.ndarray, log: bool, scale: float = 1.0) -> tuple[float, float] | None:
    """y-limits holding every finite value, 5% margins (a factor 1.4 on a log axis); a range of
    one value gets +-5% of it, or of `scale` where it is 0."""
    v = values[np.isfinite(values)]
    if v.size == 0:
        return None
    lo, hi = float(v.min()), float(v.max())
    if log:
        return lo / 1.4, hi * 1.4
    pad = 0.05 * (hi - lo) if hi > lo else 0.05 * (abs(hi) or abs(scale) or 1.0)
    return lo - pad, hi + pad


# ----------------------------------------------------------------------------- learning curves


def _draw_curves(ax, x, curves: dict, floor: float | None, suffix: str) -> tuple[list, bool]:
    """Each population's mean line (labelled with `suffix`) and band; values below `floor` (a log
    axis) drawn at it, the mean's as down-triangles -> (every value drawn, whether any was clipped)."""
    drawn, clipped = [], False
    marker = "o" if len(x) <= 40 else None
    for pop, (mean, tasks) in curves.items():
        color = COLORS[pop]
        shown = mean if floor is None else np.where(np.isfinite(mean), np.maximum(mean, floor), np.nan)
        ax.plot(x, shown, "-", marker=marker, ms=3, color=color, label=LABELS[pop] + suffix)
        drawn.append(shown)
        if floor is not None:
            low = np.isfinite(mean) & (mean < floor)
            if low.any():
                clipped = True
                ax.plot(x[low], np.full(low.sum(), floor), "v", color=color, ms=6, ls="none")
        if tasks is not None and tasks.shape[1] > 1:
            lo, hi, band_what = _spread(tasks)
            if floor is not None:
                clipped |= bool(np.any(np.isfinite(lo) & (lo < floor)))
                lo, hi = np.maximum(lo, floor), np.maximum(hi, floor)
            ok = np.isfinite(lo) & np.isfinite(hi)
            ax.fill_between(x, np.where(ok, lo, np.nan), np.where(ok, hi, np.nan), color=color, alpha=0.18, lw=0,
                            label=f"{LABELS[pop]}: {band_what}")
            drawn += [lo, hi]
    return drawn, clipped


def learning_curves(path: str, report: dict, metrics: list[dict]):
    """Training-batch regret (log) or return per chunk of each population, or the BC loss."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.5, 5.0), dpi=100, layout="constrained")
    kind = _curve_kind(report, metrics)
    x, x_label = _x_axis(metrics) if kind != "loss" else (_column(metrics, "step"), "updates")
    curves = _curves(report, metrics, kind)
    floor = _log_floor(curves) if kind == "regret" else None
    log = floor is not None
    if kind == "loss":  # a positive loss over more than 1.5 decades: log
        v = np.concatenate([mean for mean, _ in curves.values()] or [np.array([])])
        v = v[np.isfinite(v)]
        log = bool(v.size and v.min() > 0 and v.max() / v.min() > 30)
    drawn, clipped = _draw_curves(ax, x, curves, floor, "" if kind == "loss" else " (mean over tasks)")
    if log:
        ax.set_yscale("log")
    lim = _limits(np.concatenate(drawn) if drawn else np.array([]), log)
    if lim is not None:
        ax.set_ylim(*lim)
    else:
        ax.text(0.5, 0.5, "no finite value in metrics.jsonl yet", ha="center", va="center", transform=ax.transAxes)
    if kind == "regret":
        ylabel = f"regret J* - J (training batch, {report['oracle']} oracle)"
        if clipped:  # said in the legend, beside the lines it concerns
            ax.plot([], [], "v", color="0.3", ls="none",
                    label=f"regret < {floor:.2g}, incl. <= 0 (at J*, or a noisy\nbatch above it): drawn at {floor:.2g}")
        elif floor is None:
            ylabel += "\n(linear axis: no value is positive)"
    elif kind == "return":
        ylabel = "mean discounted return (training batch)"
    else:
        ylabel = "BC loss: -log pi(a_demo | o, c)" if report.get("trainer") == "bc" else "training loss"
    ax.set_ylabel(ylabel, fontsize=9)
    ax.set_xlabel(x_label)
    ax.grid(True, which="major", alpha=0.3)
    what = {"regret": "training-batch regret", "return": "training-batch return", "loss": "training loss"}[kind]
    note = "" if kind != "return" else f" (no exact oracle: {report.get('oracle', '?')})"
    ax.set_title(wrap(f"{report['family']} / {report.get('trainer', '?')}: {what}{note}, N = {report['n_tasks']}",
                      6.5), fontsize=10)
    legend_outside(fig, ax)
    return save(plt, fig, path)


# ----------------------------------------------------------------------------- per task


def _task_ticks(ax, report: dict, n: int, group_names: bool = True) -> None:
    """Task indices on the x axis (with the one descriptor that varies, where there is one and
    few tasks); embodiment groups separated (and named over the axes)."""
    tasks = report.get("tasks") or []
    names = [k for k in (tasks[0] if tasks else {}) if k not in ("task", "nearest_train_task", "instruction")]
    varying = [k for k in names if len({round(t[k], 9) for t in tasks}) > 1]
    if n <= 16:
        labels = [str(i) for i in range(n)]
        if len(varying) == 1 and len(tasks) == n:
            labels = [f"{i}\n{varying[0]}={t[varying[0]]:.3g}" for i, t in enumerate(tasks)]
        ax.set_xticks(np.arange(n), labels, fontsize=8)
    else:
        from matplotlib.ticker import MaxNLocator

        ax.xaxis.set_major_locator(MaxNLocator(nbins=16, integer=True))
    ax.set_xlim(-0.6, n - 0.4)
    for group in report.get("embodiments") or []:
        a, b = min(group["tasks"]), max(group["tasks"])
        if a > 0:
            ax.axvline(a - 0.5, color="0.4", lw=0.8, ls=":")
        if group_names:
            ax.text((a + b) / 2, 1.01, group["embodiment"], transform=ax.get_xaxis_transform(), ha="center",
                    va="bottom", fontsize=8, color="0.3")


def _per_task_series(ax, n, series: dict, bars: bool) -> list[np.ndarray]:
    """pop -> (values `[N]`, stderr `[N]`) as grouped bars (few tasks) or offset markers with
    error bars -> every value +- its error drawn."""
    x, k = np.arange(n), len(series)
    width = 0.8 / max(k, 1)
    out = []
    for j, (pop, (v, se)) in enumerate(series.items()):
        xs = x + (j - (k - 1) / 2) * (width if bars or n <= 16 else 0.0)
        if bars:
            ax.bar(xs, v, width, yerr=se, color=COLORS[pop], label=LABELS[pop], capsize=2, ecolor="0.2",
                   error_kw={"lw": 0.8})
        else:
            ax.errorbar(xs, v, yerr=se, fmt="o-" if n > 16 else "o", ms=3.5, lw=0.8, capsize=2, color=COLORS[pop],
                        label=LABELS[pop])
        out += [v - se, v + se]
    return out


def _regret_panel(ax, report: dict, pops: list[str], exact: bool, n: int) -> None:
    """Per-task regret of `pops` against J* (exact) or the trained specialists, stderr bars."""
    per = report["populations"]
    spec_se = np.array([t["J_stderr"] for t in per["specialists"]["per_task"]])
    series = {}
    for pop in pops:
        v = np.array([t["regret"] for t in per[pop]["per_task"]])
        se = np.array([t["J_stderr"] for t in per[pop]["per_task"]])
        series[pop] = (v, se if exact else np.hypot(se, spec_se))
    values = np.concatenate([v for v, _ in series.values()])
    log = bool(np.all(values > 0) and values.max() / values.min() > 20)  # over 1.3 decades: log, markers
    drawn = _per_task_series(ax, n, series, bars=n <= 16 and not log)
    if log:
        ax.set_yscale("log")
        lim = _limits(values, True)
    else:
        lim = _limits(np.concatenate(drawn + [np.zeros(1)]), False, scale=1e-2 * abs(report["oracle_mean"]))
        ax.axhline(0.0, color="k", lw=0.8)
        if not np.any(np.concatenate(drawn)):
            ax.text(0.5, 0.7, "regret 0 on every task", ha="center", transform=ax.transAxes)
    ax.set_ylim(*lim)
    if exact:
        ax.set_ylabel(f"regret: J*_i ({report['oracle']}) - J_i\n(error bars: 1 stderr of J_i)", fontsize=9)
    else:
        ax.set_ylabel("gap: J_i of the trained specialist - J_i\n(error bars: 1 stderr, both J_i's)", fontsize=9)
    ax.grid(True, axis="y", alpha=0.3)


def per_task_returns(path: str, report: dict):
    """The evaluation per task: regret against the exact oracle, or returns and the gap to the
    trained specialists where the family has none."""
    plt = _plt()
    n = report["n_tasks"]
    per = report["populations"]
    pops = [p for p in POPS if p in per]
    exact = report["oracle"] in EXACT
    width = float(np.clip(3.5 + (0.28 if n <= 16 else 0.16) * n * max(len(pops), 2) / 2, 7.5, 16))
    rows = 1 if exact else 2
    fig, axes = plt.subplots(rows, 1, figsize=(width, 3.6 * rows + 1.2), dpi=100, squeeze=False, sharex=True,
                             layout="constrained")
    axes = axes[:, 0]
    if not exact:  # the returns themselves, on an axis fit to them (differences of 0.2% show)
        column = lambda p, key: np.array([t[key] for t in per[p]["per_task"]])
        series = {p: (column(p, "J"), column(p, "J_stderr")) for p in pops}
        drawn = _per_task_series(axes[0], n, series, bars=False)
        axes[0].set_ylim(*_limits(np.concatenate(drawn), False))
        axes[0].set_ylabel("J_i (discounted return)\n(error bars: 1 stderr)", fontsize=9)
        axes[0].grid(True, axis="y", alpha=0.3)
        _task_ticks(axes[0], report, n)
    _regret_panel(axes[-1], report, pops if exact else [p for p in pops if p != "specialists"], exact, n)
    _task_ticks(axes[-1], report, n, group_names=exact)  # the names once, over the top panel
    axes[-1].set_xlabel("task")
    scale = max(abs(report["oracle_mean"]), 1e-300)
    means = ", ".join(f"{LABELS[p]} {per[p]['regret']:.3g} ({100 * per[p]['regret'] / scale:.3g}%)"
                      for p in pops if exact or p != "specialists")
    what = (f"per-task regret vs J* ({report['oracle']})" if exact else
            "per-task returns and gap to the trained specialists (no exact oracle)")
    axes[0].set_title(wrap(f"{report['family']} ({report['split']}), N = {n}: {what}; mean regret: {means}",
                           width - 1.5), fontsize=10, pad=16 if report.get("embodiments") else 6)
    legend_outside(fig, axes)
    return save(plt, fig, path)


def write_all(run_dir: str, report: dict, metrics: list[dict]) -> None:
    learning_curves(os.path.join(run_dir, "learning_curves.png"), report, metrics)
    per_task_returns(os.path.join(run_dir, f"per_task_{report['split']}.png"), report)


class PlotWorker:
    """`start()` spawns the child (it imports matplotlib, then waits on stdin); `submit(run_dir,
    report, metrics)` hands it the data and waits until the PNGs are written, raising
    `RuntimeError` with the child's stderr if it failed; `close()` stops an unused child."""

    def __init__(self):
        self.proc = None

    def start(self) -> "PlotWorker":
        """The child exits by itself when the parent dies (its stdin closes)."""
        env = {**os.environ, "MPLBACKEND": "Agg"}
        self.proc = subprocess.Popen([sys.executable, os.path.abspath(__file__)], stdin=subprocess.PIPE,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env,
                                     start_new_session=True)  # the terminal's Ctrl-C is the parent's to handle
        return self

    def submit(self, run_dir: str, report: dict, metrics: list[dict]) -> None:
        if self.proc is None:
            return write_all(run_dir, report, metrics)
        message = json.dumps({"run_dir": run_dir, "report": report, "metrics": metrics}).encode()
        try:
            _, err = self.proc.communicate(message)
        except BrokenPipeError:
            _, err = self.proc.communicate()
        proc, self.proc = self.proc, None
        if proc.returncode:
            raise RuntimeError(f"plotting failed: {err.decode(errors='replace').strip().splitlines()[-1:]}")

    def close(self) -> None:
        if self.proc is not None:
            self.proc.communicate(b"")  # empty input: the child exits without plotting
            self.proc = None


def _serve() -> None:
    """The child's side of `PlotWorker`: one JSON message on stdin, or none."""
    _plt()
    data = sys.stdin.buffer.read()
    if data:
        msg = json.loads(data)
        write_all(msg["run_dir"], msg["report"], msg["metrics"])


if __name__ == "__main__":
    _serve()
