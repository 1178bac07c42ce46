"""The run and sweep plots on synthetic data: what a reader needs is on the axes (the data's whole
range, a log axis for regret, every task), nothing hides it (legends outside the data, titles
inside the figure), and odd inputs (NaN rows, regret <= 0, one n in a sweep) draw without error."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gensp_jax.experiment import plots, sweep_plots

POPS = ("generalist", "specialists")


def metric_rows(n_tasks=5, chunks=10, oracle=True, dr=False, bc=False, nan_chunks=0, steps_per_chunk=20,
                env_steps_per_update=1000):
    """Flat `metrics.jsonl` rows: regret falling from ~1e3 to ~1e-3 over the chunks, the last
    chunks' training-batch regret of some tasks (and of one mean) <= 0 as a noisy batch gives,
    the first `nan_chunks` chunks' returns NaN (PPO before a lane's first episode ends)."""
    J_star = -1.0 - 0.1 * np.arange(n_tasks)
    rng = np.random.default_rng(0)
    rows = []
    for c in range(chunks):
        step = (c + 1) * steps_per_chunk
        row = {"step": step, "env_steps": step * env_steps_per_update * (3 if dr else 2), "wall_s": 0.1 * c,
               "updates_per_s": 100.0}
        for pop in POPS + (("dr_generalist",) if dr else ()):
            row.update({f"{pop}/loss": 10.0 ** (2 - c / 2), f"{pop}/grad_norm": 1.0, f"{pop}/nonfinite": 0})
            if bc:
                continue
            scale = 10.0 ** (3 - 6 * c / max(chunks - 1, 1))
            regret = scale * (1 + rng.uniform(0, 1, n_tasks))
            if c == chunks - 1:
                regret = regret - 2 * scale  # a noisy batch: J above J* on every task
            ret = J_star - regret
            if c < nan_chunks:
                ret = np.full(n_tasks, math.nan)
            row[f"{pop}/mean_return"] = float(np.mean(ret))
            if pop != "dr_generalist":
                for i in range(n_tasks):
                    row[f"{pop}/task_{i}/return"] = float(ret[i])
                    if oracle:
                        row[f"{pop}/task_{i}/regret"] = float(J_star[i] - ret[i])
            if oracle:
                row[f"{pop}/regret"] = float(np.mean(J_star) - np.mean(ret))
        rows.append(row)
    return rows


def run_report(n_tasks=5, oracle="lqr", dr=False, trainer="diffrollout", gap=2e-3, embodiments=None):
    """A report.json of `n_tasks` tasks whose populations differ by a relative `gap` of |J|."""
    J_star = -1.0 - 0.1 * np.arange(n_tasks)
    rng = np.random.default_rng(1)

    def pop(rel):
        J = J_star * (1 + rel * (1 + rng.uniform(0, 1, n_tasks)))
        ref = J_star if oracle != "best_specialist" else J_star * (1 + gap)
        return {"per_task": [{"task": i, "J": float(J[i]), "J_stderr": float(1e-4 * abs(J[i])),
                              "regret": float(ref[i] - J[i])} for i in range(n_tasks)],
                "mean": float(J.mean()), "regret": float(ref.mean() - J.mean())}

    pops = {"generalist": pop(gap / 2), "specialists": pop(gap)}
    if dr:
        pops["dr_generalist"] = pop(3 * gap)
    if oracle == "best_specialist":  # the specialists are the reference: their regret is 0
        ref = [t["J"] for t in pops["specialists"]["per_task"]]
        for p in pops.values():
            for t, r in zip(p["per_task"], ref):
                t["regret"] = r - t["J"]
            p["regret"] = float(np.mean(ref) - p["mean"])
    report = {"family": "synthetic_family_with_a_long_name", "split": "train", "n_tasks": n_tasks,
              "trainer": trainer, "oracle": oracle, "oracle_J": [float(x) for x in J_star],
              "oracle_mean": float(J_star.mean()), "populations": pops,
              "tasks": [{"task": i, "nearest_train_task": i, "a": 0.8 + 0.05 * i, "b": 0.5} for i in range(n_tasks)]}
    if embodiments:
        report["embodiments"] = embodiments
    return report


def _draw(fig):
    """The layout as saved (a closed figure has lost its Agg canvas: attach a new one)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return canvas.get_renderer()


def _overlaps(a, b) -> bool:
    return a.x0 < b.x1 - 1 and b.x0 < a.x1 - 1 and a.y0 < b.y1 - 1 and b.y0 < a.y1 - 1


def assert_readable(fig):
    """Every title and label inside the figure; the legend beside the axes, on none of them."""
    renderer = _draw(fig)
    box = fig.bbox
    texts = [fig._suptitle] if fig._suptitle is not None else []
    for ax in fig.axes:
        texts += [ax.title, ax.xaxis.label, ax.yaxis.label]
    for t in texts:
        if t.get_text():
            e = t.get_window_extent(renderer)
            assert e.x0 >= box.x0 - 1 and e.x1 <= box.x1 + 1 and e.y0 >= box.y0 - 1 and e.y1 <= box.y1 + 1, t.get_text()
    assert len(fig.legends) == 1
    legend = fig.legends[0].get_window_extent(renderer)
    assert legend.x1 <= box.x1 + 1 and legend.y1 <= box.y1 + 1
    for ax in fig.axes:
        assert ax.get_legend() is None
        assert not _overlaps(legend, ax.get_window_extent(renderer))
    for t in texts:  # nor on a title or label
        assert not (t.get_text() and _overlaps(legend, t.get_window_extent(renderer))), t.get_text()


def data_y(ax) -> np.ndarray:
    """Every finite y value the axes draw (lines, bands, bars)."""
    ys = [np.asarray(line.get_ydata(), float) for line in ax.lines]
    ys += [np.asarray(c.get_paths()[0].vertices[:, 1]) for c in ax.collections if c.get_paths()]
    ys += [np.array([p.get_y() + p.get_height()]) for p in ax.patches]
    y = np.concatenate([np.ravel(v) for v in ys] or [np.array([])])
    return y[np.isfinite(y)]


# ----------------------------------------------------------------------------- learning curves


def test_learning_curves_regret_on_log_axis_holding_the_whole_range(tmp_path):
    rows = metric_rows()
    fig = plots.learning_curves(str(tmp_path / "lc.png"), run_report(), rows)
    ax = fig.axes[0]
    assert ax.get_yscale() == "log" and "env steps" in ax.get_xlabel() and "regret" in ax.get_ylabel()
    positive = [r[f"{p}/regret"] for r in rows for p in POPS if r[f"{p}/regret"] > 0]
    lo, hi = ax.get_ylim()
    assert lo <= min(positive) and hi >= max(positive)  # the last chunks' 1e-3 as well as the first 1e3
    assert hi / lo < 1e8  # fit to the data, not a floor far below it
    x = np.asarray(ax.lines[0].get_xdata(), float)
    np.testing.assert_array_equal(x, [r["env_steps"] for r in rows])
    labels = fig.legends[0].get_texts()
    assert any("over tasks" in t.get_text() for t in labels)  # the per-task band
    assert any("<= 0" in t.get_text() for t in labels)  # the last chunk's regret <= 0, said
    assert_readable(fig)
    assert (tmp_path / "lc.png").stat().st_size > 0


def test_learning_curves_regret_below_zero_drawn_at_the_floor_not_dropped(tmp_path):
    rows = metric_rows()
    fig = plots.learning_curves(str(tmp_path / "lc.png"), run_report(), rows)
    ax = fig.axes[0]
    floor = ax.get_ylim()[0]
    mean = ax.lines[0]
    y = np.asarray(mean.get_ydata(), float)
    assert np.all(np.isfinite(y)) and np.all(y > floor)  # every chunk drawn, the last one at the floor
    assert rows[-1]["generalist/regret"] <= 0 and y[-1] == y.min()


def test_learning_curves_without_oracle_show_return_on_a_linear_axis(tmp_path):
    rows = [{k: v for k, v in r.items() if "regret" not in k} for r in metric_rows(chunks=6)]
    fig = plots.learning_curves(str(tmp_path / "lc.png"), run_report(oracle="best_specialist"), rows)
    ax = fig.axes[0]
    assert ax.get_yscale() == "linear" and "return" in ax.get_ylabel()
    values = [r[f"{p}/task_{i}/return"] for r in rows for p in POPS for i in range(5)]
    lo, hi = ax.get_ylim()
    assert lo <= min(values) and hi >= max(values)
    assert_readable(fig)


def test_learning_curves_derive_regret_from_the_report_where_rows_lack_it(tmp_path):
    rows = [{k: v for k, v in r.items() if "regret" not in k} for r in metric_rows(chunks=6)]
    fig = plots.learning_curves(str(tmp_path / "lc.png"), run_report(), rows)
    assert fig.axes[0].get_yscale() == "log" and "regret" in fig.axes[0].get_ylabel()


def test_learning_curves_nan_rows_and_a_dr_generalist(tmp_path):
    rows = metric_rows(dr=True, nan_chunks=3)
    fig = plots.learning_curves(str(tmp_path / "lc.png"), run_report(dr=True), rows)
    ax = fig.axes[0]
    lo, hi = ax.get_ylim()
    assert np.isfinite(lo) and np.isfinite(hi)
    assert any("DR generalist" in t.get_text() for t in fig.legends[0].get_texts())
    assert len([line for line in ax.lines if line.get_label().endswith("(mean over tasks)")]) == 3
    assert_readable(fig)
    # every return NaN (no episode has ended yet): the loss instead, no error
    nan_rows = metric_rows(nan_chunks=10)
    fig = plots.learning_curves(str(tmp_path / "lc2.png"), run_report(), nan_rows)
    assert "loss" in fig.axes[0].get_ylabel()
    # a row without any population, one row, no rows
    plots.learning_curves(str(tmp_path / "lc3.png"), run_report(), [{"step": 1, "env_steps": 0}])
    plots.learning_curves(str(tmp_path / "lc4.png"), run_report(), metric_rows(chunks=1))
    plots.learning_curves(str(tmp_path / "lc5.png"), run_report(), [])


def test_learning_curves_of_behaviour_cloning_show_the_loss_against_updates(tmp_path):
    rows = metric_rows(bc=True)
    for r in rows:
        r["env_steps"] = 0
    fig = plots.learning_curves(str(tmp_path / "lc.png"), run_report(trainer="bc"), rows)
    ax = fig.axes[0]
    assert "BC loss" in ax.get_ylabel() and ax.get_xlabel() == "updates"
    losses = [r[f"{p}/loss"] for r in rows for p in POPS]
    lo, hi = ax.get_ylim()
    assert lo <= min(losses) and hi >= max(losses)
    assert_readable(fig)


# ----------------------------------------------------------------------------- per task


@pytest.mark.parametrize("n_tasks", [2, 5, 64])
def test_per_task_regret_with_error_bars_and_the_legend_outside(tmp_path, n_tasks):
    report = run_report(n_tasks=n_tasks, dr=n_tasks == 5)
    fig = plots.per_task_returns(str(tmp_path / "pt.png"), report)
    (ax,) = fig.axes
    assert "regret" in ax.get_ylabel()
    regrets = [t["regret"] for p in report["populations"].values() for t in p["per_task"]]
    lo, hi = ax.get_ylim()
    assert lo <= min(regrets) and hi >= max(regrets)
    if n_tasks <= 16:  # bars of the regrets themselves
        heights = sorted(round(p.get_height(), 12) for p in ax.patches)
        assert heights == sorted(round(r, 12) for r in regrets)
    from matplotlib.container import ErrorbarContainer

    bars = [c for c in ax.containers if isinstance(c, ErrorbarContainer)]
    assert len(bars) == len(report["populations"])  # the stderr of each population's J_i, as error bars
    for c, p in zip(bars, report["populations"].values()):
        spans = sorted(round(abs(s[1, 1] - s[0, 1]) / 2, 12) for s in c.lines[2][0].get_segments())
        assert spans == sorted(round(t["J_stderr"], 12) for t in p["per_task"])
    assert_readable(fig)


def test_per_task_without_oracle_shows_differences_of_a_fraction_of_a_percent(tmp_path):
    report = run_report(n_tasks=8, oracle="best_specialist", gap=2e-3)
    fig = plots.per_task_returns(str(tmp_path / "pt.png"), report)
    top, bottom = fig.axes
    J = [t["J"] for p in report["populations"].values() for t in p["per_task"]]
    lo, hi = top.get_ylim()
    assert lo <= min(J) and hi >= max(J)
    assert hi - lo < 1.5 * (max(J) - min(J))  # fit to the data, not drawn from 0
    assert "specialist" in bottom.get_ylabel()
    gaps = [t["regret"] for t in report["populations"]["generalist"]["per_task"]]
    blo, bhi = bottom.get_ylim()
    assert blo <= min(gaps) and bhi >= max(gaps) and bhi - blo < 3 * (max(gaps) - min(min(gaps), 0))
    assert_readable(fig)


def test_per_task_names_embodiments_and_survives_zero_regret(tmp_path):
    groups = [{"embodiment": "reacher2", "tasks": [0, 1, 2]}, {"embodiment": "reacher3", "tasks": [3, 4, 5]}]
    fig = plots.per_task_returns(str(tmp_path / "pt.png"), run_report(n_tasks=6, embodiments=groups))
    assert {"reacher2", "reacher3"} <= {t.get_text() for t in fig.axes[0].texts}
    assert_readable(fig)
    report = run_report(n_tasks=2, oracle="exact", gap=0.0)
    for p in report["populations"].values():
        for t in p["per_task"]:
            t["regret"], t["J_stderr"] = 0.0, 0.0
    fig = plots.per_task_returns(str(tmp_path / "pt0.png"), report)
    lo, hi = fig.axes[0].get_ylim()
    assert lo < 0 < hi


def test_plot_worker_child_writes_both_pngs(tmp_path):
    worker = plots.PlotWorker().start()
    worker.submit(str(tmp_path), run_report(), metric_rows())
    assert (tmp_path / "learning_curves.png").exists() and (tmp_path / "per_task_train.png").exists()


# ----------------------------------------------------------------------------- sweeps


def sweep_points(Ns, ns, seeds=(0, 1), heldout=True):
    """Finished points of a synthetic sweep (`sweep_report.load_point`'s records): regret
    ~ sqrt(d N / n) (specialists), sqrt(d / n) (generalist), times seed noise."""
    out = []
    rng = np.random.default_rng(2)
    for N in Ns:
        for n in ns:
            for seed in seeds:
                pops = {}
                for p in POPS:
                    r = float(sweep_plots.feature(p, 4.0, N, n)) * rng.uniform(0.8, 1.25)
                    pops[p] = {"mean": -1 - r, "worst": -1.3 - 2 * r, "regret": r, "regret_rel": r,
                               "worst_task_regret": 2 * r, "mean_stderr": 0.0, "q10": -1.2 - r}
                rec = {"name": f"N{N}_n{n}_s{seed}", "seed": seed, "N": N, "n": float(n), "n_per_task": n / N,
                       "budget_unit": "demonstrations", "trainer": "bc", "family": "scalar_linear", "d_specialist": 4,
                       "d_generalist": 5, "oracle": "lqr", "oracle_mean": -1.0, "populations": pops,
                       "sweep": {"path": "vmapped"}}
                if heldout:
                    held = lambda a: {p: {"J": -1.0, "regret": pops[p]["regret"] * (1 + abs(a - 0.95))} for p in POPS}
                    rec["heldout"] = [{"a": a, "region": "interpolation" if 0.8 <= a <= 1.1 else "extrapolation",
                                       "oracle": "lqr", "oracle_J": -1.0, "nearest_train_task": 0, **held(a)}
                                      for a in (0.65, 0.8, 0.95, 1.1, 1.25)]
                out.append(rec)
    return out


def study_of(points):
    from gensp_jax.experiment.sweep_report import build_study

    return build_study(points)


def assert_no_empty_axes(fig):
    """Every panel draws data; every legend entry names an artist that draws at least 2 points
    (a line) or a marker, never a line of one point or none."""
    for ax in fig.axes:
        assert data_y(ax).size > 0, ax.get_title()
    drawn = {}
    for ax in fig.axes:
        for line in ax.lines:
            y = np.asarray(line.get_ydata(), float)
            n = int(np.isfinite(y).sum())
            shows = n >= 2 or (n == 1 and line.get_marker() not in (None, "None", "", " "))
            drawn[line.get_label()] = drawn.get(line.get_label(), False) or shows
        for c in ax.collections:
            drawn[c.get_label()] = True
        for p in ax.patches:
            drawn[p.get_label()] = True
    for t in fig.legends[0].get_texts():
        assert drawn.get(t.get_text()), t.get_text()


@pytest.mark.parametrize("grid", [((1, 4, 16), (64,)), ((1, 8), (64, 256, 1024)), ((4,), (64, 256)), ((1, 3), (6,)),
                                  ((4,), (64,))], ids=["one_n", "N_by_n", "one_N", "test_sweep_shape", "one_cell"])
def test_sweep_plots_fit_and_have_no_empty_panels(tmp_path, grid):
    study = study_of(sweep_points(*grid))
    for name, fn in (("regret_vs_N", sweep_plots.regret_vs_N), ("regret_vs_n", sweep_plots.regret_vs_n),
                     ("worst_vs_mean", sweep_plots.worst_vs_mean), ("heldout", sweep_plots.heldout_vs_param)):
        fig = fn(str(tmp_path / f"{name}.png"), study)
        assert_no_empty_axes(fig)
        assert_readable(fig)
        for ax in fig.axes:
            assert ax.get_yscale() == "log"
    assert sorted(p.split("/")[-1] for p in sweep_plots.write_all(str(tmp_path), study)) == [
        "heldout_vs_param.png", "regret_vs_N.png", "regret_vs_n.png", "worst_vs_mean.png"]


def test_regret_vs_n_of_one_n_says_so_and_draws_against_N(tmp_path):
    study = study_of(sweep_points((1, 4, 16), (64,), heldout=False))
    fig = sweep_plots.regret_vs_n(str(tmp_path / "n.png"), study)
    assert len(fig.axes) == 1 and "number of tasks" in fig.axes[0].get_xlabel()
    assert "one n = 64" in fig._suptitle.get_text().replace("\n", " ")
    assert sweep_plots.heldout_vs_param(str(tmp_path / "h.png"), study) is False


def test_sweep_plots_leave_non_positive_regret_off_and_say_so(tmp_path):
    points = sweep_points((1, 4, 16), (64, 256), heldout=False)
    for r in points:
        if r["N"] == 1:
            r["populations"]["specialists"]["regret"] = -1e-4  # a noisy evaluation beat J*
    fig = sweep_plots.regret_vs_N(str(tmp_path / "N.png"), study_of(points))
    assert any("not drawn" in t.get_text() for ax in fig.axes for t in ax.texts)
    assert_no_empty_axes(fig)
