"""The composable YAML configs (package data: a wheel install has them too), and the user's own.

`CONFIG_DIR` is this directory: groups `family/`, `policy/`, `trainer/`, `experiment/` and the
primary `config.yaml`, plus `deploy.yaml` (the router's thresholds). A user adds config
directories of the same layout with Hydra's search path on the command line,
`hydra.searchpath=[file:///path/to/my_configs]`: their groups' options join ours
(`experiment=my_study`), and `search_dirs` finds them so that group checks know them too.
"""

from __future__ import annotations

import os
from importlib import resources

CONFIG_DIR = str(resources.files(__name__))


def search_dirs(args: list[str]) -> list[str]:
    """The directories a command line adds with `hydra.searchpath=[...]` (`file://` or plain
    paths; `pkg://` entries are Hydra's to resolve and are skipped)."""
    out = []
    for arg in args:
        key, eq, value = arg.lstrip("+").partition("=")
        if eq and key == "hydra.searchpath":
            for entry in value.strip().strip("[]").split(","):
                entry = entry.strip().strip("'\"")
                if entry.startswith("file://"):
                    out.append(entry[len("file://"):])
                elif entry and "://" not in entry:
                    out.append(entry)
    return out


def config_groups(extra_dirs: list[str] = ()) -> dict[str, list[str]]:
    """Config groups and their options (file names without .yaml) of `CONFIG_DIR` and of
    `extra_dirs` (a user's search path)."""
    groups: dict[str, set[str]] = {}
    for root in (CONFIG_DIR, *extra_dirs):
        if not os.path.isdir(root):
            continue
        for group in sorted(os.listdir(root)):
            path = os.path.join(root, group)
            if os.path.isdir(path) and not group.startswith("__"):
                groups.setdefault(group, set()).update(f[:-5] for f in os.listdir(path) if f.endswith(".yaml"))
    return {g: sorted(v) for g, v in sorted(groups.items())}
