"""The root of the project's errors, at the lowest layer so that planner, server and client all derive from it.

An ``IPPCError`` is a problem meant for the person who caused it: bad input (RDDL, a file, an option, a message), a
service that is not there, a protocol exchange that failed. Its message names the problem (file and line, field,
value); the ``ippc`` command line prints it as one ``ippc: error: ...`` line and exits with status 2. Any other
exception is a bug and keeps its traceback.
"""

from __future__ import annotations


class IPPCError(Exception):
    """A user-facing error of this project; subclasses say which part raised it."""


class UsageError(IPPCError, ValueError):
    """An argument outside what a command or function accepts (a negative count, a malformed list, an unknown name)."""
