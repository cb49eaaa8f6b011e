"""The one naming rule for ground fluents, shared by the compiler, the wire protocol and the rddlsim bridge."""

from __future__ import annotations

from collections.abc import Sequence


def ground_name(fluent: str, objects: Sequence[str] = ()) -> str:
    """``running(c1)``, ``alive(x1,y2)``; a fluent without parameters keeps its bare name (``move-north``)."""
    return f"{fluent}({','.join(objects)})" if objects else fluent
