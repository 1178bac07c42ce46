"""Per-task values of named MuJoCo model quantities, written into an `mjx.Model` inside the
traced step: what turns any MJX model (a user's MJCF, a MuJoCo Playground env) into a family.

A quantity is named by its MJCF element and an attribute, `kind:element.attribute`, e.g.
`body:pole.mass`, `joint:hinge.damping`, `actuator:slider.gear`, `geom:floor.friction`,
`body:lower_arm.pos_x`. On a Hydra command line, where a mapping's key cannot hold a colon,
`body.pole.mass` means the same (the kind is the first dot-separated part, the attribute the
last). `ATTRIBUTES` lists what each kind allows and the `mjx.Model` entries each writes:

- `body:B.mass` sets B's mass and scales its inertia by the same ratio (a heavier body of the
  same shape and uniform density); subtree masses are recomputed.
- `body:B.pos_x|pos_y|pos_z`: where B's frame sits in its parent's (e.g. where a child link
  hangs; the parent's own geom, mass and inertia stay where they are); `site:S.pos_x|...`
  likewise for a site (e.g. a reach target).
- `joint:J.damping|armature|frictionloss` (every dof of J), `joint:J.stiffness`; a friction
  loss only where the model has one (MJX builds its friction constraints from the model's own).
- `geom:G.friction`: the sliding friction coefficient.
- `actuator:A.gear`: the first gear entry (the torque or force per unit control).

MuJoCo derives some model fields when it compiles the XML (a geom's inertia from its size, the
constraint solver's `dof_invweight0` / `body_invweight0`, `actuator_acc0`); those are not
recomputed here (they set the softness of contacts and limits, not the smooth dynamics), and
sizes of geoms are no overridable quantity.
"""

from __future__ import annotations

import dataclasses
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from gensp_jax.errors import ConfigError, Range, check_range
from gensp_jax.tasks.mjx.base import explicit_tasks, sample_tasks, subtree_mass

KINDS = ("body", "joint", "geom", "actuator", "site")
POS = ("pos_x", "pos_y", "pos_z")
# kind -> attribute -> the range its values must lie in.
ATTRIBUTES: dict[str, dict[str, Range]] = {
    "body": {"mass": Range(gt=0), **{p: Range() for p in POS}},
    "joint": {"damping": Range(ge=0), "armature": Range(ge=0), "frictionloss": Range(ge=0),
              "stiffness": Range(ge=0)},
    "geom": {"friction": Range(ge=0)},
    "actuator": {"gear": Range()},
    "site": {p: Range() for p in POS},
}


@dataclasses.dataclass(frozen=True)
class FieldOverride:
    """One resolved quantity: its canonical `name` (`kind:element.attribute`), the `mjx.Model`
    `field` it writes and the flat entries `index` of that field, and the model's own value
    `base` (what a task that leaves it alone has)."""

    name: str
    kind: str
    attribute: str
    element_id: int
    field: str
    index: tuple[int, ...]
    base: float


def parse_name(name: str) -> tuple[str, str, str]:
    """`kind:element.attribute` (or `kind.element.attribute`) -> (kind, element, attribute)."""
    if not isinstance(name, str):
        raise ConfigError("family.vary", f"a quantity is named 'kind:element.attribute', got {name!r}")
    head, sep, rest = name.partition(":")
    if not sep:
        head, _, rest = name.partition(".")
    element, dot, attribute = rest.rpartition(".")
    if head not in KINDS:
        raise ConfigError(f"family.vary.{name}", f"unknown kind {head!r}; allowed: {', '.join(KINDS)} "
                          "(a quantity is named 'kind:element.attribute', e.g. body:pole.mass)")
    if not dot or not element:
        raise ConfigError(f"family.vary.{name}", "a quantity is named 'kind:element.attribute', e.g. body:pole.mass")
    if attribute not in ATTRIBUTES[head]:
        raise ConfigError(f"family.vary.{name}", f"unknown {head} attribute {attribute!r}; allowed: "
                          f"{', '.join(ATTRIBUTES[head])}")
    return head, element, attribute


def canonical(kind: str, element: str, attribute: str) -> str:
    return f"{kind}:{element}.{attribute}"


def element_names(mj_model, kind: str) -> list[str]:
    """The names of the model's elements of `kind` (unnamed ones left out)."""
    count = {"body": mj_model.nbody, "joint": mj_model.njnt, "geom": mj_model.ngeom,
             "actuator": mj_model.nu, "site": mj_model.nsite, "sensor": mj_model.nsensor, "key": mj_model.nkey}[kind]
    getter = getattr(mj_model, kind)
    return [n for n in (getter(i).name for i in range(count)) if n]


def element_id(mj_model, kind: str, element: str, field: str) -> int:
    """The id of the `kind` element named `element`; a bad name is one line listing the names
    of that kind the model has."""
    try:
        return int(getattr(mj_model, kind)(element).id)
    except KeyError:
        names = element_names(mj_model, kind)
        plural = "bodies" if kind == "body" else f"{kind}s"
        raise ConfigError(field, f"the model has no {kind} named {element!r}; its {plural}: "
                          f"{', '.join(names) if names else '(none named)'}") from None


def _entries(mj_model, kind: str, attribute: str, i: int) -> tuple[str, tuple[int, ...]]:
    """(mjx.Model field, flat indices into it) that `kind` element `i`'s `attribute` is."""
    flat = lambda field, rows, col=None: tuple(
        int(np.ravel_multi_index((r,) if col is None else (r, col), np.shape(getattr(mj_model, field))))
        for r in rows)
    if kind in ("body", "site") and attribute in POS:
        return f"{kind}_pos", flat(f"{kind}_pos", [i], POS.index(attribute))
    if kind == "body":
        return "body_mass", flat("body_mass", [i])
    if kind == "joint":
        if attribute == "stiffness":
            return "jnt_stiffness", flat("jnt_stiffness", [i])
        start = int(mj_model.jnt_dofadr[i])
        width = {0: 6, 1: 3, 2: 1, 3: 1}[int(mj_model.jnt_type[i])]  # free, ball, slide, hinge
        return f"dof_{attribute}", flat(f"dof_{attribute}", range(start, start + width))
    if kind == "geom":
        return "geom_friction", flat("geom_friction", [i], 0)
    return "actuator_gear", flat("actuator_gear", [i], 0)


def resolve(mj_model, names) -> tuple[FieldOverride, ...]:
    """The quantities `names` (each named once) resolved on `mj_model`, sorted by canonical name
    (the descriptor's order)."""
    check_unique(names)
    out = []
    for name in sorted(names, key=lambda n: canonical(*parse_name(n))):
        kind, element, attribute = parse_name(name)
        i = element_id(mj_model, kind, element, f"family.vary.{name}")
        field, index = _entries(mj_model, kind, attribute, i)
        if attribute == "frictionloss" and not np.all(np.ravel(mj_model.dof_frictionloss)[list(index)] > 0):
            raise ConfigError(f"family.vary.{name}", f"joint {element!r} has no friction loss in the model; MJX "
                              "builds its friction constraints from the model's own, so give it one > 0 in the XML")
        if kind == "body" and attribute == "mass" and not mj_model.body_mass[i] > 0:
            raise ConfigError(f"family.vary.{name}", f"body {element!r} has no mass in the model; a mass "
                              "override scales its inertia and needs one")
        base = float(np.ravel(getattr(mj_model, field))[index[0]])
        out.append(FieldOverride(f"{kind}:{element}.{attribute}", kind, attribute, i, field, index, base))
    return tuple(out)


def check_ranges(overrides, vary: Mapping) -> list[tuple[float, float]]:
    """The `[low, high]` of each resolved quantity (in `overrides`' order) from the config's
    `vary` mapping, each checked against its attribute's allowed values."""
    by_name = {}
    for key, value in vary.items():
        kind, element, attribute = parse_name(key)
        by_name[f"{kind}:{element}.{attribute}"] = (key, value)
    ranges = []
    for o in overrides:
        key, value = by_name[o.name]
        field = f"family.vary.{key}"
        if not isinstance(value, (list, tuple)) or len(value) != 2:
            raise ConfigError(field, f"must be a [low, high] list, got {value!r}")
        allowed = ATTRIBUTES[o.kind][o.attribute]
        lo, hi = (float(check_range(field, v, allowed)) for v in value)
        if lo > hi:
            raise ConfigError(field, f"need low <= high, got {list(value)!r}")
        ranges.append((lo, hi))
    return ranges


def check_tasks(field: str, rows, overrides) -> None:
    """Explicit task rows: each value inside its attribute's allowed values."""
    for row in np.asarray(rows, np.float64):
        for o, v in zip(overrides, row):
            check_range(f"{field} ({o.name})", float(v), ATTRIBUTES[o.kind][o.attribute])


def apply(model, overrides: tuple[FieldOverride, ...], values: jax.Array, parent: np.ndarray):
    """`model` (an `mjx.Model` of jax arrays) with each quantity set to `values [C]` (traced),
    a mass's inertia scaled along and the subtree masses recomputed when a mass changed.
    `parent`: the model's `body_parentid`."""
    fields = {}
    get = lambda f: fields.get(f, jnp.asarray(getattr(model, f)))
    for c, o in enumerate(overrides):
        v = values[c]
        flat = get(o.field).reshape(-1)
        fields[o.field] = flat.at[np.asarray(o.index)].set(v).reshape(np.shape(getattr(model, o.field)))
        if o.kind == "body" and o.attribute == "mass":
            inertia = get("body_inertia")
            fields["body_inertia"] = inertia.at[o.element_id].multiply(v / o.base)
    if "body_mass" in fields:
        fields["body_subtreemass"] = subtree_mass(fields["body_mass"], parent)
    return model.replace(**fields) if fields else model


def task_values(overrides, vary: Mapping, n_tasks: int, seed: int, tasks, heldout_tasks, n_heldout: int):
    """(training values `[N, C]`, held-out values `[M, C]`, the `[(low, high)]` ranges) of the
    resolved quantities: drawn uniformly from `vary`'s ranges (seeded), or the explicit rows
    `tasks` / `heldout_tasks` (values in `overrides`' order, i.e. sorted by name)."""
    ranges = check_ranges(overrides, vary)
    out = []
    for field, rows, n, s in (("tasks", tasks, n_tasks, seed), ("heldout_tasks", heldout_tasks, n_heldout, seed + 1)):
        if rows is None:
            out.append(sample_tasks(ranges, n, s))
        else:
            arr = explicit_tasks(field, rows, len(overrides))
            check_tasks(f"family.{field}", arr, overrides)
            out.append(arr)
    return out[0], out[1], ranges


def check_unique(vary: Mapping) -> None:
    """Two keys of `vary` naming one quantity (`body:pole.mass` and `body.pole.mass`) are refused."""
    seen = {}
    for key in vary:
        kind, element, attribute = parse_name(key)
        name = f"{kind}:{element}.{attribute}"
        if name in seen:
            raise ConfigError(f"family.vary.{key}", f"names the same quantity as {seen[name]!r}")
        seen[name] = key
