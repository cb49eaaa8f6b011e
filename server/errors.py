"""The error every request handler raises to refuse a request: it becomes one ``error`` reply."""

from __future__ import annotations

from planner.errors import IPPCError


class RequestError(IPPCError):
    """A request cannot be served; becomes an ``error`` reply naming ``field``, with ``reason`` one of
    ``server.protocol.REASONS`` (``request``: the request is wrong; ``limit``: beyond a limit of the daemon; ``busy``: a
    quota or capacity is used up, try later; ``planner``: the agent failed on it; ``internal``: a bug of the daemon)."""

    def __init__(self, message: str, field: str | None = None, reason: str = "request") -> None:
        super().__init__(message)
        self.field = field
        self.reason = reason
