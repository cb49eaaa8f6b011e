"""Compile functions that misbehave on purpose, run by the daemon's compiler processes in the tests
(``CompileService(..., compile_function="tests.server.fake_compilers:NAME")``)."""

from __future__ import annotations

from typing import Any

import numpy as np


def _recurse(depth: int) -> int:
    return _recurse(depth + 1) + 1


def recursing(domain_text: str, instance_text: str, source: str, limits: Any = None) -> Any:
    """A compiler bug: unbounded recursion (a RecursionError, as deep expressions once raised)."""
    return _recurse(0)


def hungry(domain_text: str, instance_text: str, source: str, limits: Any = None) -> Any:
    """Allocates 64 GiB (and touches it): only a memory limit stops it."""
    return np.ones(8 * 2**30)


def slow(domain_text: str, instance_text: str, source: str, limits: Any = None) -> Any:
    """Sleeps the seconds on the first line of ``domain_text`` (``sleep 2.5``), then compiles the rest for real."""
    import time

    from planner.rddl import compile_text

    first, rest = domain_text.split("\n", 1)
    time.sleep(float(first.split()[1]))
    return compile_text(rest, instance_text, source, limits)


def stubborn(domain_text: str, instance_text: str, source: str, limits: Any = None) -> Any:
    """For the domain text ``stubborn``: never returns and swallows every interruption (as a compilation stuck in
    native code would); other texts compile for real."""
    import time

    from planner.rddl import compile_text

    if domain_text != "stubborn":
        return compile_text(domain_text, instance_text, source, limits)
    while True:
        try:
            time.sleep(60)
        except BaseException:  # noqa: BLE001, S110 -- on purpose: the daemon must kill this process
            pass


def busy(domain_text: str, instance_text: str, source: str, limits: Any = None) -> Any:
    """Spins until this process has used the CPU seconds on the first line of ``domain_text`` (``busy 0.3``) since the
    call, then compiles the rest for real."""
    import time

    from planner.rddl import compile_text

    first, rest = domain_text.split("\n", 1)
    end = time.process_time() + float(first.split()[1])
    while time.process_time() < end:
        pass
    return compile_text(rest, instance_text, source, limits)
