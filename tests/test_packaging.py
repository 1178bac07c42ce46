"""The package as a user installs it: a wheel (not an editable install) carries its configs, and
`gensp-train` runs from any directory. Slow: it builds the wheel (pip fetches setuptools for the
isolated build) and makes a fresh virtual environment."""

from __future__ import annotations

import glob
import json
import os
import shutil
import site
import subprocess
import sys

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = ["family.horizon=6", "trainer.updates=4", "run.chunk_updates=2", "eval.episodes=16",
        "budget.episodes_per_task=4", "run.progress=false", "run.plots=false", "run.program_cache=null",
        "run.compilation_cache=null"]


@pytest.mark.slow
def test_wheel_install_carries_its_configs(tmp_path):
    source = tmp_path / "source"  # a copy: the build writes build/ and *.egg-info beside the sources
    shutil.copytree(REPO, source, ignore=shutil.ignore_patterns(".git", ".venv", "build", "*.egg-info", "runs",
                                                                 "__pycache__", ".pytest_cache", ".whl", ".gl"))
    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(wheels), str(source)],
                   check=True, capture_output=True, timeout=600)
    (wheel,) = glob.glob(str(wheels / "gensp_jax-*.whl"))
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    python = venv / "bin" / "python"
    # The dependencies come from this interpreter's site-packages (no download); the wheel's
    # gensp_jax is found first, before this checkout's editable finder.
    (fresh_site,) = glob.glob(str(venv / "lib" / "python*" / "site-packages"))
    with open(os.path.join(fresh_site, "deps.pth"), "w") as f:
        f.write("\n".join(site.getsitepackages()) + "\n")
    subprocess.run([str(python), "-m", "pip", "install", "-q", "--no-deps", wheel], check=True, timeout=300)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    where = subprocess.run([str(python), "-c", "import gensp_jax.configs as c; print(c.CONFIG_DIR)"], cwd=elsewhere,
                           capture_output=True, text=True, check=True).stdout.strip()
    assert where.startswith(fresh_site) and os.path.isfile(os.path.join(where, "config.yaml"))
    proc = subprocess.run([str(venv / "bin" / "gensp-train"), *TINY, "run_dir=run"], cwd=elsewhere,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.load(open(elsewhere / "run" / "report.json"))["status"] == "finished"
