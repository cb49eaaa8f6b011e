"""The planning worker process: holds MDPs and agents, runs one command at a time.

Started with the multiprocessing *spawn* context (never fork: the parent has Zenoh open). It reads
``(request_id, command, args)`` tuples from its pipe and answers ``(request_id, ok, result)``, where a failed
command's result is ``"ExceptionType: message"``. Commands:

* ``open (session, mdp_hash, npz_bytes | None, agent, options)`` -> resolved agent options; ``npz_bytes`` is sent
  the first time a worker sees an MDP (``FactoredMDP.save`` format), later sessions reuse the worker's copy.
* ``reset (session, seed)`` -> None
* ``act (session, state list, steps_left, deadline, abandon_at)`` -> ``(action_index, diagnostics dict)``; a request
  still queued at ``abandon_at`` (the daemon already answered noop for it) is skipped, so a planner that overruns
  does not leave a growing backlog behind it.
* ``drop (session,)`` -> None
* ``stop ()`` -> the worker exits.
"""

from __future__ import annotations

import io
import signal
import time
import traceback
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any

import numpy as np


def worker_main(conn: Connection, extra_agents: dict[str, str]) -> None:
    """Serve commands from ``conn`` until ``stop`` or until the parent goes away.

    ``extra_agents`` (name -> ``"module:Class"``) are added to the agent registry first.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # the daemon decides when workers stop
    from planner.agents import REGISTRY, build_agent
    from planner.mdp import FactoredMDP

    REGISTRY.update(extra_agents)
    mdps: dict[str, FactoredMDP] = {}
    agents: dict[str, Any] = {}

    def open_session(session: str, mdp_hash: str, npz: bytes | None, agent: str, options: dict[str, Any]) -> Any:
        if npz is not None and mdp_hash not in mdps:
            mdps[mdp_hash] = FactoredMDP.load(io.BytesIO(npz))
        built = build_agent(agent, mdps[mdp_hash], **options)
        agents[session] = built
        return dict(built.config)

    def act(session: str, state: list[int], steps_left: int, deadline: float | None,
            abandon_at: float | None) -> Any:
        if abandon_at is not None and time.monotonic() > abandon_at:
            raise TimeoutError("request was abandoned by the daemon before this worker got to it")
        agent = agents[session]
        index = agent.act(np.asarray(state, dtype=np.int64), steps_left, deadline)
        return index, agent.last.as_dict()

    def drop(session: str) -> None:
        agents.pop(session, None)

    commands: dict[str, Callable[..., Any]] = {
        "open": open_session, "reset": lambda session, seed: agents[session].reset(seed), "act": act, "drop": drop}
    while True:
        try:
            request_id, command, args = conn.recv()
        except (EOFError, OSError):
            return
        if command == "stop":
            conn.close()
            return
        try:
            result = (request_id, True, commands[command](*args))
        except Exception as exc:  # noqa: BLE001 -- every planner failure goes back to the daemon as a message
            last = traceback.extract_tb(exc.__traceback__)[-1] if exc.__traceback__ else None
            where = "" if isinstance(exc, ValueError) or last is None else \
                f" ({last.filename.rsplit('/', 1)[-1]}:{last.lineno})"
            result = (request_id, False, f"{type(exc).__name__}: {exc}{where}")
        try:
            conn.send(result)
        except (BrokenPipeError, OSError):
            return
