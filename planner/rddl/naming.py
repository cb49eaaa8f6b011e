"""The one naming rule for ground fluents, shared by the compiler, the wire protocol and the rddlsim bridge.

Enum values keep their ``@`` in our names and on rddlsim's wire (``slew(@east)``; rddlsim writes an enum argument or
value with its ``@``, an object without one); pyRDDLGym strips it (``slew___east``, and an enum state fluent's value
in its observation is ``'east'``).
"""

from __future__ import annotations

import re
from collections.abc import Collection, Sequence


def ground_name(fluent: str, objects: Sequence[str] = ()) -> str:
    """``running(c1)``, ``alive(x1,y2)``; a fluent without parameters keeps its bare name (``move-north``)."""
    return f"{fluent}({','.join(objects)})" if objects else fluent


_GROUND = re.compile(r"(?P<fluent>[A-Za-z_][A-Za-z0-9_\-]*)(?:\((?P<args>[^()]*)\))?")
_OBJECT = re.compile(r"[A-Za-z0-9_@\-]+")


def split_ground_name(name: str) -> tuple[str, tuple[str, ...]]:
    """Inverse of ``ground_name``: ``"alive(x1,y2)" -> ("alive", ("x1", "y2"))``,
    ``"move-north" -> ("move-north", ())``.

    Raises ``ValueError`` naming the problem when ``name`` does not have that shape.
    """
    match = _GROUND.fullmatch(name) if isinstance(name, str) else None
    if match is None:
        raise ValueError(f"{name!r} is not a ground fluent name like reboot(c1) or move-north")
    raw = match.group("args")
    args = tuple(a.strip() for a in raw.split(",")) if raw is not None and raw.strip() else ()
    for arg in args:
        if not _OBJECT.fullmatch(arg):
            raise ValueError(f"{name!r}: argument {arg!r} is not an object name")
    return match.group("fluent"), args


# pyRDDLGym 2.7 grounds running(c1) as running___c1 and at(x1,y2) as at___x1__y2 (RDDLPlanningModel.ground_var)
PYRDDLGYM_FLUENT_SEP = "___"
PYRDDLGYM_OBJECT_SEP = "__"


def pyrddlgym_value(value: str) -> str:
    """An enum value or object as pyRDDLGym names it: ``@east`` -> ``east``, ``c1`` -> ``c1``."""
    return value[1:] if value.startswith("@") else value


def pyrddlgym_name(name: str) -> str:
    """Our ground name as pyRDDLGym names it: ``running(c1)`` -> ``running___c1``, ``at(x1,y2)`` ->
    ``at___x1__y2``, ``slew(@east)`` -> ``slew___east``, ``move-north`` -> ``move-north``."""
    fluent, objects = split_ground_name(name)
    if not objects:
        return fluent
    return fluent + PYRDDLGYM_FLUENT_SEP + PYRDDLGYM_OBJECT_SEP.join(pyrddlgym_value(o) for o in objects)


def from_pyrddlgym_name(key: str, enum_values: Collection[str] = ()) -> str:
    """Inverse of ``pyrddlgym_name``: ``running___c1`` -> ``running(c1)``; an argument that is one of
    ``enum_values`` (our names, ``@east``) gets its ``@`` back (``slew___east`` -> ``slew(@east)``)."""
    fluent, sep, objects = key.partition(PYRDDLGYM_FLUENT_SEP)
    restore = {pyrddlgym_value(v): v for v in enum_values}
    return ground_name(fluent, [restore.get(o, o) for o in objects.split(PYRDDLGYM_OBJECT_SEP)] if sep else ())
