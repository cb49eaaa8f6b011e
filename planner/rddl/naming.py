"""The one naming rule for ground fluents, shared by the compiler, the wire protocol and the rddlsim bridge."""

from __future__ import annotations

import re
from collections.abc import Sequence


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
