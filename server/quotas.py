"""What one client may ask of a shared daemon, checked before any work starts: option ceilings, and where its sessions
go (so that one client's heavy planning delays its own sessions, not everyone's).

Per-client counts (sessions, requests in progress) live in ``server.core``; these are the pure rules.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, Protocol

from server.config import DaemonSettings
from server.errors import RequestError


def resolved_options(agent: str, options: Mapping[str, Any], settings: DaemonSettings,
                     horizon: int | None = None) -> dict[str, Any]:
    """The full configuration of ``agent`` for ``options``, or ``RequestError``: an unknown agent (field ``agent``), a
    bad option (``options``), a value above ``settings.option_ceilings`` or a ``lookahead`` above ``horizon`` (reason
    ``limit``, field ``options.<name>``)."""
    from planner.agents import AgentError, agent_class
    from planner.agents.base import resolve_options

    try:
        cls = agent_class(agent)
    except AgentError as exc:
        raise RequestError(str(exc), "agent") from None
    try:
        config = resolve_options(cls, options)
    except AgentError as exc:
        raise RequestError(str(exc), "options") from None
    for name, ceiling in settings.option_ceilings.items():
        value = config.get(name)
        if isinstance(value, (int, float)) and not isinstance(value, bool) and value > ceiling:
            raise RequestError(f"option {name}={value} is above this daemon's ceiling of {ceiling:g} "
                               "(setting option_ceilings)", f"options.{name}", "limit")
    lookahead = config.get("lookahead")
    if horizon is not None and isinstance(lookahead, int) and lookahead > horizon:
        raise RequestError(f"option lookahead={lookahead} is above the horizon {horizon} of the instance",
                           "options.lookahead", "limit")
    return config


class Placed(Protocol):
    """A session as placement sees it: its client and the index of its worker."""

    @property
    def client(self) -> str: ...

    @property
    def worker_index(self) -> int: ...


def place(n_workers: int, sessions: Iterable[Placed], client: str, span: int) -> int:
    """The worker index for a new session of ``client``.

    Among the workers allowed (all, until ``client``'s sessions are spread over ``span`` workers; then only those),
    the one with the fewest sessions of other clients, then the fewest sessions, then the lowest index. So sessions of
    different clients share a worker only when there are more clients than workers, and with ``span`` below the number
    of workers no single client can occupy every worker.
    """
    others: Counter[int] = Counter()
    total: Counter[int] = Counter()
    mine: set[int] = set()
    for s in sessions:
        total[s.worker_index] += 1
        if s.client == client:
            mine.add(s.worker_index)
        else:
            others[s.worker_index] += 1
    allowed: Sequence[int] = sorted(mine) if len(mine) >= span else range(n_workers)
    return min(allowed, key=lambda w: (others[w], total[w], w))
