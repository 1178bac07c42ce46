"""Bad input, found where it is found: `ConfigError(field, message)`; `NonFiniteState` for a
train state or evaluation gone NaN; and the declared ranges
of numeric config fields (`bounded`) that the config schema checks before anything is built.

A range is declared on the field itself (`lr: float = bounded(3e-3, gt=0)`), so the value, its
default and what is allowed sit on one line; `check_range` is the one check every caller uses.
Every float that reaches the physics, the oracles or the optimizer must also be finite.
"""

from __future__ import annotations

import dataclasses
import math


class ConfigError(ValueError):
    """Bad input, reported as `field: what is wrong; what is allowed`."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


class NonFiniteState(FloatingPointError):
    """A train state or an evaluation holds NaN or inf: it is never checkpointed or written."""


@dataclasses.dataclass(frozen=True)
class Range:
    """An interval of allowed numbers: `gt`/`ge` below, `lt`/`le` above (None: unbounded)."""

    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None

    def contains(self, v: float) -> bool:
        return ((self.gt is None or v > self.gt) and (self.ge is None or v >= self.ge)
                and (self.lt is None or v < self.lt) and (self.le is None or v <= self.le))

    def describe(self) -> str:
        low = f"> {self.gt}" if self.gt is not None else f">= {self.ge}" if self.ge is not None else ""
        high = f"< {self.lt}" if self.lt is not None else f"<= {self.le}" if self.le is not None else ""
        if low and high:
            lo, hi = (self.gt if self.gt is not None else self.ge), (self.lt if self.lt is not None else self.le)
            return f"in {'(' if self.gt is not None else '['}{lo}, {hi}{')' if self.lt is not None else ']'}"
        return low or high or "finite"


def bounded(default, **bounds):
    """A dataclass field with a declared `Range` (`gt`, `ge`, `lt`, `le`), read by `field_range`."""
    return dataclasses.field(default=default, metadata={"range": Range(**bounds)})


def field_range(field: dataclasses.Field) -> Range | None:
    return field.metadata.get("range")


def is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def check_range(field: str, value, allowed: Range | None = None):
    """`value` if it is a finite number inside `allowed` (any finite number when None); else a
    `ConfigError` naming the field and the range."""
    if not is_number(value) or not math.isfinite(value):
        raise ConfigError(field, f"must be a finite number{'' if allowed is None else ' ' + allowed.describe()}, "
                          f"got {value!r}")
    if allowed is not None and not allowed.contains(value):
        raise ConfigError(field, f"must be {allowed.describe()}, got {value!r}")
    return value


def check_finite_tree(field: str, value, in_list: bool = False) -> None:
    """Every float inside `value` (numbers, lists, dicts of them) is finite, and every entry of
    a list is a number or a list (a `null` or a word in a list of task values is refused)."""
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(field, f"must be finite, got {value!r}")
    if in_list and not (is_number(value) or isinstance(value, (list, tuple))):
        raise ConfigError(field, f"must be a number, got {value!r}")
    if isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            check_finite_tree(f"{field}[{i}]", v, in_list=True)
    elif isinstance(value, dict):
        for k, v in value.items():
            check_finite_tree(f"{field}.{k}", v)
