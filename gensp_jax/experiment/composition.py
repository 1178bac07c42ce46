"""A run's config from Hydra overrides, by Hydra's compose API with Hydra's runtime set as
`hydra.main` sets it (so `${hydra:...}` resolves), every bad override one `ConfigError` line
before anything is built: what `gensp-train` and `gensp_jax.train` compose with (`gensp-sweep`
checks its overrides here; its grid composes in `sweep`).
"""

from __future__ import annotations

import contextlib
import copy
import math
import os
import re
from typing import Mapping

from gensp_jax.configs import CONFIG_DIR, config_groups, search_dirs
from gensp_jax.errors import ConfigError
from gensp_jax.experiment.config import ExperimentConfig, pin_files, validate

REQUIRED_GROUPS = ("family", "policy", "trainer")


class OverrideError(ConfigError):
    """A bad override in Hydra's own words, already one line naming what is wrong."""

    def __init__(self, message: str):
        ValueError.__init__(self, message)
        self.field, self.message = "overrides", message


def hydra_value(v) -> str:
    """A Python value in Hydra's override grammar: strings quoted (so `a,b` is no sweep and
    `"3"` stays a string), lists `[a,b]`, dicts `{k:v}`, None `null`."""
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float) and not math.isfinite(v):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")  # Hydra's words for them
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        # Hydra's quoted strings: a backslash escapes only a quote or the backslashes before one.
        quoted = re.sub(r"(\\*)'", lambda m: m.group(1) * 2 + "\\'", v)
        return "'" + re.sub(r"(\\+)$", lambda m: m.group(1) * 2, quoted) + "'"
    if isinstance(v, Mapping):
        return "{" + ",".join(f"{k}:{hydra_value(x)}" for k, x in v.items()) + "}"
    if isinstance(v, (list, tuple)):
        return "[" + ",".join(hydra_value(x) for x in v) + "]"
    raise ConfigError("overrides", f"cannot write {v!r} ({type(v).__name__}) as an override value")


def hydra_message(e: BaseException) -> str:
    """The line of a Hydra or OmegaConf error worth showing: its first, with the reason of an
    override that does not parse (which Hydra gives on the second)."""
    lines = [line.strip() for line in str(e).splitlines() if line.strip()]
    if not lines:
        return type(e).__name__
    if lines[0].startswith("Error parsing override") and len(lines) > 1:
        return f"{lines[0]}: {lines[1]}"
    return lines[0]


def parse_overrides(args: list[str]) -> list:
    """Hydra's parse of overrides (values, lists, sweeps); one that does not parse is one line."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    return _parsed(OverridesParser.create(), args)


def _parsed(parser, overrides: list[str]) -> list:
    from hydra.errors import HydraException

    try:
        return parser.parse_overrides(list(overrides))
    except HydraException as e:
        override = getattr(e, "override", None)
        if override is None:
            raise OverrideError(hydra_message(e)) from None
        key, eq, value = override.partition("=")
        why = hydra_message(e).split("': ", 1)[-1] if str(e).startswith("Error parsing override") else hydra_message(e)
        raise ConfigError(key if eq else "overrides", f"cannot parse {value if eq else override!r} ({why}); the "
                          "grammar: https://hydra.cc/docs/advanced/override_grammar/basic") from None


def _named_options(override) -> list | None:
    """The config-group options an override names: one, each of a list (`logger=[tensorboard,
    wandb]`) or each of a discrete sweep (`family=a,b`, `choice(a,b)`); None for `glob(...)`,
    which Hydra matches against the options, and for a dict, which Hydra merges as values."""
    from hydra.core.override_parser.types import Glob

    value = override.value()
    if isinstance(value, (Glob, dict)):
        return None
    discrete = override.is_sweep_override() and override.is_discrete_sweep()
    items = list(override.sweep_iterator()) if discrete else [value]
    return [x for item in items for x in (item if isinstance(item, list) else [item])]


def check_group_overrides(args: list[str], sweeps: bool = True) -> None:
    """Every option the command line names for a config group exists (`family=foo`: one line
    listing the allowed ones, instead of Hydra's multi-line error), and a run keeps a family, a
    policy and a trainer. sweeps: whether sweep syntax is allowed (`-m`); else one line saying so."""
    groups = config_groups(search_dirs(args))
    for o in parse_overrides(args):
        if o.is_sweep_override() and not sweeps:
            raise ConfigError(o.get_key_element(), f"{o.input_line.split('=', 1)[-1]} is a sweep: run it with -m (one "
                              "job per value), or give one value (a list is [a,b])")
        if o.key_or_group not in groups or o.is_delete():
            continue
        key, allowed = o.key_or_group, groups[o.key_or_group]
        for option in _named_options(o) or ():
            if option is None and key in REQUIRED_GROUPS:
                raise ConfigError(key, f"a run needs one; allowed: {', '.join(allowed)}")
            if option is not None and str(option) not in allowed:
                raise ConfigError(key, f"unknown {str(option)!r}; allowed: {', '.join(allowed)}")


def with_python_family(args: list[str]) -> list[str]:
    """`family._target_=module:function` without a `family=` choice starts from the empty family
    group `python` (not the default family, whose keys the user's builder does not take)."""
    keys = [a.lstrip("+~").partition("=")[0] for a in args]
    if "family._target_" in keys and "family" not in keys:
        return ["family=python"] + args
    return args


# ----------------------------------------------------------------------------- composing


@contextlib.contextmanager
def _hydra_initialized():
    from hydra import initialize_config_dir

    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        yield


def _compose(overrides: list[str]):
    """Inside `_hydra_initialized`: the composed config with Hydra's node (run mode: a sweep is
    an error); bad overrides as one line."""
    from hydra import compose as hydra_compose
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    try:
        return hydra_compose(config_name="config", overrides=list(overrides), return_hydra_config=True)
    except (HydraException, OmegaConfBaseException) as e:
        text = hydra_message(e)
        if text.startswith("Could not override '"):
            key = text.split("'")[1]
            group = key.split(".")[0]
            extra = " (a key of your own family's builder: +family.KEY=VALUE adds it)" if group == "family" else ""
            raise ConfigError(key, f"unknown key; the keys of '{group}' are in {CONFIG_DIR}/{group}/*.yaml or "
                              f"config.yaml{extra}") from None
        raise OverrideError(text) from None


def _set_runtime(cfg, mode: str, job_num: int | None = None) -> None:
    """Hydra's runtime as `hydra.main` sets it for a job (`hydra.core.utils.run_job`), so that
    `${hydra:...}` resolves: the mode, the job's number, and its output directory (run_dir's
    default): hydra.run.dir for one run (config.yaml points hydra.runtime.output_dir there),
    hydra.sweep.dir/hydra.sweep.subdir for job `job_num` of a multirun."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode
    from omegaconf import OmegaConf, open_dict, read_write

    with read_write(cfg.hydra), open_dict(cfg.hydra):
        cfg.hydra.mode = RunMode[mode]
        if job_num is not None:
            cfg.hydra.job.num = cfg.hydra.job.id = job_num
    HydraConfig.instance().set_config(cfg)
    if mode == "MULTIRUN":
        output_dir = os.path.join(str(OmegaConf.select(cfg, "hydra.sweep.dir")),
                                  str(OmegaConf.select(cfg, "hydra.sweep.subdir")))
        with read_write(cfg.hydra.runtime), open_dict(cfg.hydra.runtime):
            cfg.hydra.runtime.output_dir = os.path.abspath(output_dir)
        HydraConfig.instance().set_config(cfg)


def _job_config(cfg):
    """A composed config without its Hydra node: what a Hydra task function receives."""
    from omegaconf import open_dict, read_write

    job = copy.deepcopy(cfg)
    with read_write(job), open_dict(job):
        del job["hydra"]
    return job


def compose(overrides: list[str]):
    """The composed config of one run (Hydra's compose API; without Hydra's node), bad overrides
    as one line. Hydra's runtime is set as for a run (`_set_runtime`), so `${hydra:...}` resolves."""
    with _hydra_initialized():
        cfg = _compose(overrides)
    _set_runtime(cfg, "RUN")
    return _job_config(cfg)


def resolved(job_cfg) -> tuple[dict, ExperimentConfig]:
    """(the resolved config as plain data, files pinned; its validated `ExperimentConfig`)."""
    from omegaconf import OmegaConf

    config = pin_files(OmegaConf.to_container(job_cfg, resolve=True))
    return config, validate(config, allow_targets=True)  # the user's own command line
