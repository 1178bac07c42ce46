"""Which builder a family config names: one of ours (`FAMILIES`), one another package registered
under the entry point group `gensp_jax.families`, or a user's `module:function` given as
`family._target_` on the command line.

A user's builder takes keyword arguments (its config keys; `n_tasks` among them or not) and
returns a `FamilySpec`. Register it in your package's `pyproject.toml`:

    [project.entry-points."gensp_jax.families"]
    my_robot = "my_pkg.my_module:make_family"

and `family.name=my_robot` names it; or name it directly, `family._target_=my_pkg.my_module:make_family`.

A run directory is data: its stored config never chooses code to import. A `_target_` read
from one resolves only if it is the value of a registered entry point (`trusted`).
"""

from __future__ import annotations

import importlib
import importlib.metadata
from typing import Callable

from gensp_jax.errors import ConfigError

ENTRY_POINTS = "gensp_jax.families"


def entry_points() -> dict:
    """Name -> `EntryPoint` of the families other installed packages register."""
    return {ep.name: ep for ep in importlib.metadata.entry_points(group=ENTRY_POINTS)}


def load_target(target: str, field: str = "family._target_") -> Callable:
    """The callable `module:attr` names; a bad target, or a module that fails to import, is one
    line."""
    module_name, _, attr = target.partition(":")
    if not module_name or not attr:
        raise ConfigError(field, f"must be 'module:function', got {target!r}")
    try:
        module = importlib.import_module(module_name)
    except Exception as e:  # noqa: BLE001 - the user's module: ImportError, SyntaxError, its own errors
        raise ConfigError(field, f"cannot import {module_name!r}: {type(e).__name__}: {e}") from None
    obj = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ConfigError(field, f"module {module_name!r} has no {attr!r}")
        obj = getattr(obj, part)
    if not callable(obj):
        raise ConfigError(field, f"{target!r} is not callable")
    return obj


def is_target(name: str) -> bool:
    """Whether a family name is a `module:function` target rather than a registered name."""
    return ":" in name


def trusted(target: str) -> bool:
    """Whether `target` is the value of a registered entry point (so a stored config may name it)."""
    return any(ep.value.replace(" ", "") == target.replace(" ", "") for ep in entry_points().values())


def family_builder(name: str, families: dict, allow_targets: bool = False) -> Callable:
    """The builder `name` stands for: `families[name]`, a registered entry point, or (a
    `module:function` target) the callable it names: with `allow_targets` (a config the user
    gave on this command line) any, else (a config read from a run directory, the default) only
    targets that a registered entry point names."""
    if name in families:
        return families[name]
    if is_target(name):
        if not (allow_targets or trusted(name)):
            raise ConfigError("family._target_", f"a stored config names the Python family {name!r}, and a run "
                              f"directory never chooses code to import: register it as an entry point of group "
                              f"{ENTRY_POINTS!r} (README: Your own robot) to read this run")
        return load_target(name)
    eps = entry_points()
    if name in eps:
        try:
            return eps[name].load()
        except Exception as e:  # noqa: BLE001 - a broken plug-in is the user's, reported in one line
            raise ConfigError("family.name", f"entry point {name!r} ({eps[name].value}) failed to load: "
                              f"{type(e).__name__}: {e}") from None
    allowed = sorted(families) + sorted(eps)
    raise ConfigError("family.name", f"unknown {name!r}; allowed: {', '.join(allowed)}, or "
                      "family._target_=module:function")


def is_ours(builder: Callable) -> bool:
    """Whether a builder's code is this package's (a program cache key covers only that)."""
    return getattr(builder, "__module__", "").startswith("gensp_jax.")
