"""The planning worker process: holds MDPs and agents, runs one command at a time.

Started with the multiprocessing *spawn* context (never fork: the parent has Zenoh open). It reads
``(request_id, command, args)`` tuples from its pipe and answers ``(request_id, ok, result)``. Commands:

* ``open (session, mdp_hash, npz_bytes | None, agent, options, fair, usage)`` -> ``(resolved agent options,
  cpu_seconds, schedule)``, the agent built as a decision is run (below), ``schedule`` its
  ``Agent.schedule_weights`` as a list (None: even); ``npz_bytes`` is sent
  the first time a worker sees an MDP (``FactoredMDP.save`` format), later sessions reuse the worker's copy; without
  the bytes, an MDP the worker does not hold (it released it) fails with ``_MissingMDP`` (internal, never shown to a
  client) and the daemon sends them.
* ``reset (session, seed)`` -> None
* ``act (session, state list, steps_left, deadline, abandon_at, fair, usage)`` -> ``(action_index, diagnostics
  dict, cpu_seconds)``; a request still queued at ``abandon_at`` (the daemon already answered noop for it) is skipped,
  so a planner that overruns does not leave a growing backlog behind it. With ``fair`` (``SharePolicy.wire``), the
  decision runs at the priority of its client's decayed CPU ``usage`` (``server.fairshare.PriorityThreads``: on the
  command thread at normal priority, else on a thread of that priority; lowered as the decision's own CPU adds up);
  ``cpu_seconds`` is the process's CPU time during the decision.
* ``drop (session,)`` -> None; the session's MDP is released when no other session of this worker uses it.
* ``held ()`` -> the hashes of the MDPs this worker holds.
* ``stop ()`` -> the worker exits.

A failed command's result is ``(message, traceback)``: ``"ExceptionType: message (file:line)"`` and the formatted
traceback, for the daemon's log. The worker exits as soon as the daemon is gone (``server.process``).
"""

from __future__ import annotations

import functools
import io
import os
import signal
import time
import traceback
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from server.fairshare import GroupNiceness, PriorityThreads, SharePolicy
from server.process import exit_with_parent, own_scheduling_group


class _MissingMDP(KeyError):
    """``open`` without the MDP's bytes for an MDP this worker does not hold."""


def worker_main(conn: Connection, extra_agents: dict[str, str], contended: Any = None) -> None:
    """Serve commands from ``conn`` until ``stop`` or until the parent goes away.

    ``extra_agents`` (name -> ``"module:Class"``) are added to the agent registry first. ``contended`` is the pool's
    shared flag (``WorkerPool.contended``; ``None``: always contended): fair share lowers priorities only while it is
    set.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # the daemon decides when workers stop
    exit_with_parent()
    own_scheduling_group()
    from planner.agents import REGISTRY, build_agent
    from planner.mdp import FactoredMDP

    REGISTRY.update(extra_agents)
    mdps: dict[str, FactoredMDP] = {}
    agents: dict[str, tuple[Any, str]] = {}        # session -> (agent, hash of its MDP)
    threads = PriorityThreads((lambda: True) if contended is None else (lambda: bool(contended.value)),
                              GroupNiceness())                      # this process is a group of its own
    policies = functools.lru_cache(maxsize=4)(SharePolicy)

    def release_unused(mdp_hash: str) -> None:
        if all(used != mdp_hash for _, used in agents.values()):
            mdps.pop(mdp_hash, None)

    def run(call: Callable[[], Any], fair: tuple[float, float, float, bool] | None, usage: float) -> tuple[Any, float]:
        """``call()`` and its CPU seconds, at the client's priority with a fair-share policy (``SharePolicy.wire``)."""
        if fair is not None:
            return threads.run(call, policies(*fair), usage)
        start = time.process_time()
        result = call()
        return result, time.process_time() - start

    def open_session(session: str, mdp_hash: str, npz: bytes | None, agent: str, options: dict[str, Any],
                     fair: tuple[float, float, float, bool] | None = None, usage: float = 0.0) -> Any:
        if mdp_hash not in mdps:
            if npz is None:
                raise _MissingMDP(f"this worker does not hold MDP {mdp_hash[:16]}")
            mdps[mdp_hash] = FactoredMDP.load(io.BytesIO(npz))
        try:
            built, cpu = run(lambda: build_agent(agent, mdps[mdp_hash], **options), fair, usage)
        except BaseException:
            release_unused(mdp_hash)
            raise
        agents[session] = (built, mdp_hash)
        weights = built.schedule_weights()
        return dict(built.config), cpu, None if weights is None else [float(w) for w in weights]

    def act(session: str, state: list[int], steps_left: int, deadline: float | None, abandon_at: float | None,
            fair: tuple[float, float, float, bool] | None = None, usage: float = 0.0) -> Any:
        if abandon_at is not None and time.monotonic() > abandon_at:
            raise TimeoutError("request was abandoned by the daemon before this worker got to it")
        agent = agents[session][0]

        index, cpu = run(lambda: agent.act(np.asarray(state, dtype=np.int64), steps_left, deadline), fair, usage)
        return index, agent.last.as_dict(), cpu

    def drop(session: str) -> None:
        entry = agents.pop(session, None)
        if entry is not None:
            release_unused(entry[1])

    commands: dict[str, Callable[..., Any]] = {
        "open": open_session, "reset": lambda session, seed: agents[session][0].reset(seed), "act": act,
        "drop": drop, "held": lambda: sorted(mdps)}
    def serve() -> None:
        """The command loop; handed to a fresh thread at normal priority once a decision lowered this one's."""
        while True:
            try:
                request_id, command, args = conn.recv()
            except (EOFError, OSError):
                os._exit(0)
            if command == "stop":
                conn.close()
                os._exit(0)
            try:
                result = (request_id, True, commands[command](*args))
            except Exception as exc:  # noqa: BLE001 -- every planner failure goes back to the daemon as a message
                last = traceback.extract_tb(exc.__traceback__)[-1] if exc.__traceback__ else None
                where = "" if isinstance(exc, ValueError) or last is None else \
                    f" ({last.filename.rsplit('/', 1)[-1]}:{last.lineno})"
                result = (request_id, False, (f"{type(exc).__name__}: {exc}{where}",
                                              traceback.format_exc()[-20000:]))
            try:
                conn.send(result)
            except (BrokenPipeError, OSError):
                os._exit(0)
            if threads.lowered():
                threads.carry_on(serve)
                return

    serve()
