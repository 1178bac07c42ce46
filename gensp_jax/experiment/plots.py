"""PNG plots of a run: learning curves against the oracle, per-task returns side by side.

`PlotWorker` renders them in a child process started when the run starts, so that importing
matplotlib overlaps the run's own start-up and compile instead of adding to its wall time. The
child runs this file as a script (`python plots.py`), importing only numpy and matplotlib.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def learning_curves(path: str, report: dict, metrics: list[dict]) -> None:
    """Batch mean return per chunk of both populations, with the oracle's mean as a line."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    steps = [m["step"] for m in metrics]
    if report.get("trainer") == "bc":  # no returns while cloning: show the BC loss
        for pop in ("generalist", "specialists"):
            ax.plot(steps, [m[pop]["loss"] for m in metrics], label=pop)
        ax.set_ylabel("BC loss: -log pi(a_demo | o, c)")
    else:
        for pop in ("generalist", "specialists"):
            ax.plot(steps, [m[pop]["mean_return"] for m in metrics], label=pop)
        ax.axhline(report["oracle_mean"], color="k", ls="--", lw=1, label=f"oracle ({report['oracle']})")
        ax.set_ylabel("mean discounted return (training batch)")
        lo = np.nanmin([m[p]["mean_return"] for m in metrics for p in ("generalist", "specialists")] or [np.nan])
        floor = report["oracle_mean"] - 3 * abs(report["oracle_mean"])
        ax.set_ylim(floor if np.isnan(lo) else max(lo, floor), None)
    ax.set_xlabel("update")
    ax.set_title(f"{report['family']}: learning curves")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def per_task_returns(path: str, report: dict) -> None:
    """Grouped bars per task: generalist, specialists, oracle, with standard-error whiskers."""
    plt = _plt()
    n = report["n_tasks"]
    x = np.arange(n)
    fig, ax = plt.subplots(figsize=(max(6, 0.8 * n + 2), 4), dpi=100)
    width = 0.27
    for k, pop in enumerate(("generalist", "specialists")):
        p = report["populations"][pop]["per_task"]
        ax.bar(x + (k - 1) * width, [t["J"] for t in p], width, yerr=[t["J_stderr"] for t in p], label=pop)
    ax.bar(x + width, report["oracle_J"], width, label=f"oracle ({report['oracle']})", color="0.5")
    ax.set_xticks(x, [str(t["task"]) for t in report["tasks"]])
    ax.set_xlabel("task")
    ax.set_ylabel("J_i (discounted return)")
    ax.set_title(f"{report['family']} ({report['split']}): per-task returns")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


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
