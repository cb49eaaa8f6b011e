"""Errors of the RDDL front end: every problem with RDDL input is an ``RDDLError`` naming file, line and fragment."""

from __future__ import annotations

from planner.errors import IPPCError


class RDDLError(IPPCError, ValueError):
    """RDDL text that cannot be compiled. ``file``, ``line`` (1-based) and ``fragment`` locate it when known."""

    def __init__(self, message: str, file: str | None = None, line: int | None = None,
                 fragment: str | None = None) -> None:
        self.message = message
        self.file = file
        self.line = line
        self.fragment = fragment
        where = file or ""
        if line is not None:
            where = f"{where}:{line}" if where else f"line {line}"
        text = f"{where}: {message}" if where else message
        if fragment:
            text += f"\n    {fragment.strip()}"
        super().__init__(text)


class UnsupportedFeatureError(RDDLError):
    """Valid RDDL that this compiler does not handle; the message reads ``unsupported: <feature> in <where>``."""

    def __init__(self, feature: str, where: str, file: str | None = None, line: int | None = None,
                 fragment: str | None = None) -> None:
        self.feature = feature
        self.where = where
        super().__init__(f"unsupported: {feature} in {where}", file, line, fragment)
