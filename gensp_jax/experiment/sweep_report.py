"""The study of a finished sweep (section 3, problems 2 and 5), rebuilt from its run directories.

`write_study(SWEEP_DIR)` reads every finished point (`<point>/config.json` + `report.json`,
and `report_heldout.json` when present), whichever path produced it (the vmapped sweep,
`gensp-sweep --path sequential`, or `gensp-train -m` with any Hydra launcher), and writes
`SWEEP_DIR/sweep_report.json` plus the plots of `sweep_plots.py`.

Definitions (absolute regret R = J*_spec - J, rho-weighted, in return units):
- n: the data budget the generalist learns from: demonstrations (BC: sum_i n_i) or episodes
  (RL: updates x episodes per update); each specialist learns from n_i = n / N of it.
- d: the number of actor parameters of one specialist (the per-task class of section 3).
- Section 3 fits, on the seed means of each (N, n): R_spec ~ C_s sqrt(d N / n) and
  R_gen ~ C_g sqrt(d / n) through the origin, with R^2 (1 - SS_res / SS_tot; negative when
  the curve describes the data worse than its mean) and the relative RMS error; and a free
  power law log R = c + alpha_N log N + alpha_n log n per population (the lesson predicts
  alpha_n = -1/2 for both, alpha_N = 1/2 for specialists and 0 for the generalist).
- Problem 2: R_spec = A_s + C sqrt(d N / n), R_gen = A_g + C sqrt(d / n) with one C, fitted
  jointly; Delta = A_g - A_s (the approximation gap). The generalist is predicted to win at
  (N, n) iff Delta < C (sqrt(d N / n) - sqrt(d / n)); the measured winner is the population
  with the lower seed-mean regret when the difference exceeds 2 standard errors ("tie"
  otherwise). In-sample: C and Delta are fitted on the same points they predict.
- Problem 5: points where the generalist has the better mean return but the worse worst task.
- Held-out tasks: interpolation when every descriptor lies inside the training range, else
  extrapolation; the generalist against the oracle (or the nearest trained specialist when
  the family has no oracle) and the nearest trained specialist.
"""

from __future__ import annotations

import functools
import json
import math
import os

import jax
import jax.numpy as jnp
import numpy as np

from gensp_jax.errors import ConfigError
from gensp_jax.experiment.config import validate
from gensp_jax.experiment import sweep_plots
from gensp_jax.experiment.provenance import provenance, stamped
from gensp_jax.experiment.run import evaluate_run
from gensp_jax.experiment.rundir import write_json
from gensp_jax.experiment.sweep_plots import POPS, feature
from gensp_jax.policies.networks import PolicyConfig
from gensp_jax.tasks import family_builder


def _read(path):
    try:
        with open(path) as f:
            out = json.load(f)
    except (ValueError, UnicodeDecodeError, RecursionError) as e:
        raise ConfigError("SWEEP_DIR", f"{path} is not valid JSON ({str(e)[:100]})") from None
    if not isinstance(out, dict):
        raise ConfigError("SWEEP_DIR", f"{path} holds no JSON object")
    return out


@functools.lru_cache(maxsize=None)
def _actor_params(policy: PolicyConfig, family: str, family_json: str, n_tasks: int, trainer: str) -> tuple[int, int]:
    """(d_generalist, d_specialist): actor parameter counts (plus BC/PPO's log-std vector) of a
    validated point config's policy on its family."""
    spec = family_builder(family, allow_targets=True)(**json.loads(family_json))  # its config was validated
    policy = policy.bind(spec)
    env = spec.env
    out = env.n_actions or env.act_dim
    extra = env.act_dim if trainer in ("bc", "ppo", "bc_rl") and not env.n_actions else 0
    obs = jnp.zeros((env.obs_dim,))
    desc = jnp.asarray(spec.train.descriptor[0])
    counts = []
    for specialist in (False, True):
        net = policy.build(out, n_tasks, specialist)
        shapes = jax.eval_shape(net.init, jax.random.PRNGKey(0), obs, jnp.zeros((), jnp.int32), desc)
        counts.append(sum(int(np.prod(x.shape)) for x in jax.tree.leaves(shapes)) + extra)
    return counts[0], counts[1]


def _data_budget(report: dict) -> tuple[float, str]:
    b = report.get("budget", {})
    if "demos_per_task" in b and report.get("trainer") == "bc":
        return float(sum(b["demos_per_task"])), "demonstrations"
    return float(b.get("updates", 0) * b.get("generalist_episodes_per_update", 0)), "episodes"


def load_point(run_dir: str, trusted: frozenset = frozenset()) -> dict | None:
    """A finished point's record for the study, or None if it is not finished. trusted: the
    `family._target_`s of this command line's own points (`run_sweep`), which may be imported."""
    path = os.path.join(run_dir, "report.json")
    if not (os.path.exists(path) and os.path.exists(os.path.join(run_dir, "config.json"))):
        return None
    report, config = _read(path), _read(os.path.join(run_dir, "config.json"))
    if report.get("status") != "finished":
        return None
    n, kind = _data_budget(report)
    family = config.get("family") if isinstance(config.get("family"), dict) else {}
    cfg = validate({**config, "run_dir": run_dir}, allow_targets=family.get("_target_") in trusted)
    d_gen, d_spec = _actor_params(cfg.policy, cfg.family, json.dumps(cfg.family_kwargs, sort_keys=True),
                                  report["n_tasks"], cfg.trainer_name)
    keys = ("mean", "mean_stderr", "worst", "q10", "regret", "regret_rel", "worst_task_regret",
            "worst_task_regret_rel")
    rec = {"name": os.path.basename(os.path.normpath(run_dir)), "seed": config.get("seed"),
           "N": report["n_tasks"], "n": n, "n_per_task": n / report["n_tasks"], "budget_unit": kind,
           "trainer": report["trainer"], "family": report["family"], "d_generalist": d_gen,
           "d_specialist": d_spec, "oracle": report["oracle"], "oracle_mean": report["oracle_mean"],
           "populations": {p: {k: report["populations"][p][k] for k in keys} for p in POPS},
           "decomposition": report["decomposition"], "budget": report.get("budget"),
           "timing": report.get("timing"), "sweep": report.get("sweep", {"path": "single run"})}
    held = os.path.join(run_dir, "report_heldout.json")
    if os.path.exists(held):
        rec["heldout"] = heldout_rows(_read(held), report)
    return rec


def heldout_rows(held: dict, train: dict) -> list[dict]:
    """Per held-out task: descriptor values, region, J and regret of both populations."""
    names = [k for k in train["tasks"][0] if k not in ("task", "nearest_train_task", "instruction")]
    lo = {k: min(t[k] for t in train["tasks"]) for k in names}
    hi = {k: max(t[k] for t in train["tasks"]) for k in names}
    rows = []
    for i, t in enumerate(held["tasks"]):
        inside = all(lo[k] - 1e-9 <= t[k] <= hi[k] + 1e-9 for k in names)
        row = {k: t[k] for k in names}
        row.update(region="interpolation" if inside else "extrapolation", oracle=held["oracle"],
                   oracle_J=held["oracle_J"][i], nearest_train_task=t["nearest_train_task"])
        for p in POPS:
            pt = held["populations"][p]["per_task"][i]
            row[p] = {"J": pt["J"], "regret": pt["regret"]}
        rows.append(row)
    return rows


def load_points(sweep_dir: str, trusted: frozenset = frozenset()) -> list[dict]:
    out = []
    for name in sorted(os.listdir(sweep_dir)):
        path = os.path.join(sweep_dir, name)
        if os.path.isdir(path) and not name.startswith("_"):
            rec = load_point(path, trusted)
            if rec is not None:
                out.append(rec)
    return out


# ----------------------------------------------------------------------------- statistics


def seed_stats(values) -> dict:
    """mean, std (ddof 1), standard error and 95% t half-width over seeds."""
    x = np.asarray(values, np.float64)
    k = x.size
    std = float(x.std(ddof=1)) if k > 1 else 0.0
    se = std / math.sqrt(k) if k > 1 else 0.0
    from scipy.stats import t as student_t  # ~0.8 s to import: only when a study is written

    t = float(student_t.ppf(0.975, k - 1)) if k > 1 else 0.0
    out = {"mean": float(x.mean()), "std": std, "se": se, "ci95": t * se if k > 1 else 0.0, "n_seeds": k}
    if np.all(x > 0):  # log-scale statistics: the geometric mean and its 95% t-interval
        lx = np.log(x)
        lse = float(lx.std(ddof=1)) / math.sqrt(k) if k > 1 else 0.0
        out.update(gmean=float(np.exp(lx.mean())), g_lo=float(np.exp(lx.mean() - t * lse)),
                   g_hi=float(np.exp(lx.mean() + t * lse)))
    return out


def aggregate(points: list[dict]) -> list[dict]:
    """Seed statistics per (N, n) of each population's regret, worst-task regret, mean and worst J."""
    cells: dict[tuple, list] = {}
    for r in points:
        cells.setdefault((r["N"], r["n"]), []).append(r)
    out = []
    for (N, n), rs in sorted(cells.items()):
        row = {"N": N, "n": n, "n_per_task": n / N, "seeds": sorted(r["seed"] for r in rs),
               "d_specialist": rs[0]["d_specialist"], "d_generalist": rs[0]["d_generalist"],
               "oracle_mean": float(np.mean([r["oracle_mean"] for r in rs]))}
        for p in POPS:
            row[p] = {k: seed_stats([r["populations"][p][k] for r in rs])
                      for k in ("regret", "regret_rel", "worst_task_regret", "mean", "worst")}
        out.append(row)
    return out


def _r2(y, pred) -> float:
    y, pred = np.asarray(y, np.float64), np.asarray(pred, np.float64)
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    ss_res = float(np.sum((y - pred) ** 2))
    return 1.0 - ss_res / ss_tot if ss_tot > 0 else float("nan")


def _rel_rmse(y, pred) -> float:
    y, pred = np.asarray(y, np.float64), np.asarray(pred, np.float64)
    return float(np.sqrt(np.mean((y - pred) ** 2)) / max(np.mean(np.abs(y)), 1e-300))


def fit_scalings(cells: list[dict]) -> dict:
    """C sqrt(d N / n) and C sqrt(d / n) through the origin, and free power laws, per population."""
    d = float(cells[0]["d_specialist"])
    N = np.array([c["N"] for c in cells], np.float64)
    n = np.array([c["n"] for c in cells], np.float64)
    out = {"d": d, "d_note": "actor parameters of one specialist (the per-task class)"}
    for p in POPS:
        y = np.array([c[p]["regret"]["mean"] for c in cells])
        x = feature(p, d, N, n)
        C = float(x @ y / (x @ x))
        entry = {"model": "C*sqrt(d*N/n)" if p == "specialists" else "C*sqrt(d/n)", "C": C,
                 "r2": _r2(y, C * x), "rel_rmse": _rel_rmse(y, C * x), "n_cells": len(cells)}
        ok = y > 0
        cols = [np.ones(ok.sum())]
        names = ["log_c"]
        for label, v in (("alpha_N", N), ("alpha_n", n)):
            if len(np.unique(v[ok])) > 1:
                cols.append(np.log(v[ok]))
                names.append(label)
        if ok.sum() > len(cols):
            A = np.stack(cols, axis=1)
            coef = np.linalg.lstsq(A, np.log(y[ok]), rcond=None)[0]
            entry["power_law"] = {**{k: float(v) for k, v in zip(names, coef)},
                                  "r2_log": _r2(np.log(y[ok]), A @ coef)}
        out[p] = entry
    return out


def problem2(cells: list[dict]) -> dict:
    """Joint fit R_spec = A_s + C sqrt(dN/n), R_gen = A_g + C sqrt(d/n); Delta = A_g - A_s and
    the predicted vs measured winner per (N, n)."""
    d = float(cells[0]["d_specialist"])
    rows, y = [], []
    for c in cells:
        rows.append([1.0, 0.0, float(feature("specialists", d, c["N"], c["n"]))])
        y.append(c["specialists"]["regret"]["mean"])
        rows.append([0.0, 1.0, float(feature("generalist", d, c["N"], c["n"]))])
        y.append(c["generalist"]["regret"]["mean"])
    A, y = np.array(rows), np.array(y)
    if len(cells) < 2:
        return {"note": "needs at least two (N, n) cells"}
    (A_s, A_g, C), *_ = np.linalg.lstsq(A, y, rcond=None)
    delta = float(A_g - A_s)
    per, agree, decided = [], 0, 0
    for c in cells:
        gap = float(C * (feature("specialists", d, c["N"], c["n"]) - feature("generalist", d, c["N"], c["n"])))
        predicted = "generalist" if delta < gap else "specialists"
        diff = c["specialists"]["regret"]["mean"] - c["generalist"]["regret"]["mean"]
        se = math.hypot(c["specialists"]["regret"]["se"], c["generalist"]["regret"]["se"])
        measured = "tie" if abs(diff) <= 2 * se else ("generalist" if diff > 0 else "specialists")
        if measured != "tie":
            decided += 1
            agree += measured == predicted
        per.append({"N": c["N"], "n": c["n"], "threshold": gap, "condition_holds": bool(delta < gap),
                    "predicted_winner": predicted, "measured_winner": measured,
                    "regret_difference_spec_minus_gen": diff, "difference_se": se})
    return {"model": "R_spec = A_s + C sqrt(dN/n), R_gen = A_g + C sqrt(d/n)", "d": d,
            "A_specialists": float(A_s), "A_generalist": float(A_g), "C": float(C), "Delta": delta,
            "r2": _r2(y, A @ np.array([A_s, A_g, C])),
            "condition": "generalist predicted to win iff Delta < C (sqrt(dN/n) - sqrt(d/n))",
            "points": per, "decided_points": decided, "agreements": agree,
            "agreement_rate": agree / decided if decided else None,
            "note": "in-sample: C and Delta are fitted on the points they predict"}


def problem5(points: list[dict]) -> dict:
    """Points where the generalist wins on the mean and loses on the worst task (and the reverse)."""
    cases, reverse = [], []
    for r in points:
        g, s = r["populations"]["generalist"], r["populations"]["specialists"]
        if g["mean"] > s["mean"] and g["worst"] < s["worst"]:
            cases.append(r["name"])
        if g["mean"] < s["mean"] and g["worst"] > s["worst"]:
            reverse.append(r["name"])
    return {"generalist_better_mean_worse_worst": cases, "specialists_better_mean_worse_worst": reverse,
            "n_points": len(points)}


def heldout_summary(points: list[dict]) -> list[dict]:
    """Per (N, n, held-out task): seed statistics of both populations' J and regret, and per
    (N, n) the mean regret over interpolation and extrapolation tasks."""
    cells: dict[tuple, list] = {}
    for r in points:
        if "heldout" in r:
            cells.setdefault((r["N"], r["n"]), []).append(r)
    out = []
    for (N, n), rs in sorted(cells.items()):
        tasks = []
        for i, t0 in enumerate(rs[0]["heldout"]):
            same = [r["heldout"][i] for r in rs if len(r["heldout"]) > i]
            row = {k: v for k, v in t0.items() if k not in POPS + ("oracle_J", "nearest_train_task")}
            row["oracle_J"] = float(np.mean([t["oracle_J"] for t in same]))
            for p in POPS:
                row[p] = {"J": seed_stats([t[p]["J"] for t in same]), "regret": seed_stats([t[p]["regret"] for t in same])}
            tasks.append(row)
        regions = {}
        for region in ("interpolation", "extrapolation"):
            sel = [t for t in tasks if t["region"] == region]
            if sel:
                regions[region] = {p: float(np.mean([t[p]["regret"]["mean"] for t in sel])) for p in POPS}
                regions[region]["n_tasks"] = len(sel)
        out.append({"N": N, "n": n, "tasks": tasks, "mean_regret_by_region": regions})
    return out


def build_study(points: list[dict], sweep_dir: str = "") -> dict:
    cells = aggregate(points)
    study = {"sweep_dir": os.path.abspath(sweep_dir) if sweep_dir else "", "n_points": len(points),
             "definitions": __doc__.split("Definitions")[1].strip() if __doc__ else "",
             "points": points, "cells": cells}
    if cells:
        study["fits"] = fit_scalings(cells)
        study["problem2"] = problem2(cells)
    study["problem5"] = problem5(points)
    study["heldout"] = heldout_summary(points)
    paths = sorted({json.dumps(r["sweep"].get("path")) for r in points})
    study["paths"] = [json.loads(p) for p in paths]
    return study


def write_study(sweep_dir: str, heldout: bool = False, plots: bool = True, log=print,
                trusted: frozenset = frozenset()) -> dict:
    """Rebuild `sweep_report.json` and the plots from the finished points in `sweep_dir`.
    heldout: first evaluate the held-out split of points that lack `report_heldout.json`.
    trusted: `family._target_`s the caller's own command line named (`load_point`)."""
    if heldout:
        for name in sorted(os.listdir(sweep_dir)):
            d = os.path.join(sweep_dir, name)
            if os.path.exists(os.path.join(d, "report.json")) and not os.path.exists(os.path.join(d, "report_heldout.json")):
                evaluate_run(d, "heldout")
    points = load_points(sweep_dir, trusted)
    if not points:
        raise FileNotFoundError(f"{sweep_dir} holds no finished points (<point>/report.json)")
    study = stamped(build_study(points, sweep_dir), provenance(), "gensp_jax.sweep_report")
    write_json(os.path.join(sweep_dir, "sweep_report.json"), study)  # an r^2 of constant data: null
    if plots:
        study["plots"] = sweep_plots.write_all(sweep_dir, study)
    log(format_study(study))
    return study


def format_study(study: dict) -> str:
    """The per-(N, n) table of seed-mean regrets, the fits, problem 2 and problem 5, as text."""
    out = [f"{study['n_points']} points; per (N, n): seed mean +- 95% t half-width of the regret J* - J"]
    out.append(f"{'N':>4} {'n':>8} {'n/N':>8} {'generalist':>22} {'specialists':>22} {'winner':>11}")
    p2 = {(r["N"], r["n"]): r for r in study.get("problem2", {}).get("points", [])}
    for c in study["cells"]:
        g, s = c["generalist"]["regret"], c["specialists"]["regret"]
        w = p2.get((c["N"], c["n"]), {}).get("measured_winner", "")
        out.append(f"{c['N']:>4} {c['n']:>8.0f} {c['n_per_task']:>8.3g} {g['mean']:>12.3e} +-{g['ci95']:.1e} "
                   f"{s['mean']:>12.3e} +-{s['ci95']:.1e} {w:>11}")
    fits = study.get("fits")
    if fits:
        for p in POPS:
            f = fits[p]
            pl = f.get("power_law", {})
            law = ", ".join(f"{k} {v:.2f}" for k, v in pl.items() if k.startswith("alpha"))
            out.append(f"fit {p:<11} {f['model']:<14} C {f['C']:.3e}  R^2 {f['r2']:.3f}  rel. RMSE {f['rel_rmse']:.2f}"
                       + (f"  | free power law: {law} (R^2 of logs {pl['r2_log']:.3f})" if law else ""))
    q = study.get("problem2")
    if q and "Delta" in q:
        rate = "n/a" if q["agreement_rate"] is None else f"{q['agreement_rate']:.0%}"
        out.append(f"problem 2: Delta = {q['Delta']:.3e}, C = {q['C']:.3e} (joint fit R^2 {q['r2']:.3f}); "
                   f"the condition predicted the measured winner at {q['agreements']}/{q['decided_points']} "
                   f"decided points ({rate}; in-sample)")
    p5 = study["problem5"]
    out.append(f"problem 5: generalist better on the mean but worse on the worst task at "
               f"{len(p5['generalist_better_mean_worse_worst'])}/{p5['n_points']} points")
    for h in study.get("heldout", []):
        regions = "; ".join(f"{k}: gen {v['generalist']:.3e} spec {v['specialists']:.3e}"
                            for k, v in h["mean_regret_by_region"].items())
        out.append(f"held-out N={h['N']} n={h['n']:.0f}: mean regret {regions}")
    return "\n".join(out)
