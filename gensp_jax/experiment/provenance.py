"""What made a report: the report format's name and version, and a `provenance` block (package
version and git commit, the versions of python and of the libraries that decide the numbers,
the backend and device, the command line and its config overrides).

`REPORT_VERSION` counts changes of the report's fields: a field added, renamed or changed in
meaning bumps it, so a reader can tell which fields a report has.
"""

from __future__ import annotations

import functools
import importlib.metadata
import os
import platform
import shlex
import subprocess
import sys

import jax

from gensp_jax.experiment.programs import PACKAGE_DIR, environment

REPORT_VERSION = 2  # 1: reports before the version was written (no `format`, `version`, `provenance`)
FORMATS = ("gensp_jax.report", "gensp_jax.sweep_report")


@functools.cache
def package_version() -> str | None:
    try:
        return importlib.metadata.version("gensp_jax")
    except importlib.metadata.PackageNotFoundError:
        return None


@functools.cache
def git_state(root: str = PACKAGE_DIR) -> dict | None:
    """`{"commit", "dirty"}` of the git work tree holding the package's source (an editable
    install or a checkout on `PYTHONPATH`); None for an installed wheel or without git."""
    def git(*args):
        return subprocess.run(["git", "-C", root, *args], capture_output=True, text=True, timeout=10)

    try:
        top = git("rev-parse", "--show-toplevel")
        # Only a work tree of this project (the package at its top): not a user's repository
        # that happens to hold the environment the package was installed into.
        if top.returncode or os.path.realpath(top.stdout.strip()) != os.path.realpath(os.path.dirname(root)):
            return None
        head = git("rev-parse", "HEAD")
        if head.returncode:
            return None
        status = git("status", "--porcelain", "--untracked-files=no", "--", ".")
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": head.stdout.strip(), "dirty": bool(status.stdout.strip()) if status.returncode == 0 else None}


def provenance(overrides: list[str] | None = None) -> dict:
    """The `provenance` block of a report written now by this process. `overrides`: the
    config overrides of the command (Hydra's; None where the command takes none)."""
    env = environment()
    versions = {"python": platform.python_version(), **env["versions"]}
    try:
        versions["orbax-checkpoint"] = importlib.metadata.version("orbax-checkpoint")
    except importlib.metadata.PackageNotFoundError:
        versions["orbax-checkpoint"] = None
    git = git_state()
    return {
        "package": "gensp_jax", "package_version": package_version(),
        "git_commit": None if git is None else git["commit"], "git_dirty": None if git is None else git["dirty"],
        "versions": versions,
        "backend": env["backend"], "device_kind": env["device_kind"], "device_count": jax.device_count(),
        "process_count": jax.process_count(), "platform": platform.platform(),
        "command": shlex.join([os.path.basename(sys.argv[0]), *sys.argv[1:]]) if sys.argv and sys.argv[0] else None,
        "overrides": None if overrides is None else list(overrides),
    }


def stamped(report: dict, prov: dict, kind: str = "gensp_jax.report") -> dict:
    """`report` with `format`, `version` first and `provenance` last."""
    body = {k: v for k, v in report.items() if k not in ("format", "version", "provenance")}
    return {"format": kind, "version": REPORT_VERSION, **body, "provenance": prov}
