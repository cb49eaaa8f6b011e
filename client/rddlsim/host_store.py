"""Where ``ippc host`` keeps what its clients played: one run per client, one episode per round, every step.

The run of a client is named ``host:<client-name>`` (the prefix keeps a client called ``noop`` or ``vbp`` apart from
our agents and references), its options what else the client said of itself in its session request (usually
nothing). Round ``k`` (from 1) of a client's first session on an instance is episode ``k - 1`` and is simulated with
``ippc evaluate``'s seed of that episode (``client.results.runs.episode_seed``), so the client faces the random
numbers our agents faced. A later session of the same client on the same instance continues after the episodes
stored (and those other sessions in flight have reserved): each session reserves as many consecutive indices as it
has rounds when it opens, and gives back the ones it did not store when it ends.

A round is written whole, its episode and all its steps in one transaction, before its ``round-end`` is sent (a
round that an illegal action or the time limit cut short is a ``cut`` episode); a round the client never finished
(it vanished, or broke the protocol, mid-round) is not written at all. Each session opens its own connection to the
store (SQLite in WAL mode serialises the writers), so sessions on several threads never share one. One ``ippc
host`` serves a store at a time (``STORE.host-lock``); ``ippc evaluate`` may write other runs into it meanwhile.
"""

from __future__ import annotations

import fcntl
import json
import os
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

from client.rddlsim.host_messages import SessionRequest
from client.results.runs import HOSTED_PREFIX, RunSpec, code_version, episode_seed, run_info
from client.results.store import RunKey, Store, StoreError


def run_key(request: SessionRequest) -> RunKey:
    """``host:<client-name>``, with what else the client said of itself as the options."""
    return RunKey(HOSTED_PREFIX + request.client_name, json.dumps(request.about, sort_keys=True,
                                                              separators=(",", ":")), 0)


@dataclass(frozen=True)
class Reservation:
    """Episode indices ``first .. first + count - 1`` of ``(run_id, instance)``, held by one session."""

    run_id: int
    instance: str
    first: int
    count: int

    def index(self, round_num: int) -> int:
        """The episode index of round ``round_num`` (from 1)."""
        return self.first + round_num - 1


class HostStore:
    """The store of one ``ippc host`` and the episode indices its sessions hold (``reserve`` / ``release``)."""

    def __init__(self, path: Path, base_seed: int, transport: str) -> None:
        self.path = Path(path)
        self.base_seed = int(base_seed)
        self.transport = transport
        self.version = code_version()
        self._lock = threading.Lock()
        self._held: list[Reservation] = []
        Store(self.path).close()  # the one place a missing or unwritable store is reported, before listening
        self._owner = self._claim()

    def _claim(self) -> TextIO:
        """Hold ``STORE.host-lock`` for as long as this host serves: the reservations live in this process, so a
        second ``ippc host`` on the same store (which could reserve the same indices) is refused."""
        lock_path = self.path.with_name(self.path.name + ".host-lock")
        owner = open(lock_path, "a+", encoding="utf-8")  # noqa: SIM115 - held until close()
        try:
            fcntl.flock(owner.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            owner.seek(0)
            pid = owner.read().strip() or "?"
            owner.close()
            raise StoreError(f"another ippc host (pid {pid}) serves {self.path}; one host per store, or another "
                             "--db") from None
        owner.truncate(0)
        owner.write(str(os.getpid()))
        owner.flush()
        return owner

    def close(self) -> None:
        """Give up the store (another host may then serve it)."""
        self._owner.close()

    def open(self) -> Store:
        """A connection of the calling thread's own."""
        return Store(self.path)

    def seed(self, instance: str, index: int) -> int:
        return episode_seed(self.base_seed, instance, index)

    def reserve(self, store: Store, request: SessionRequest, record_name: str, rounds: int) -> Reservation:
        """Register the client's run and reserve ``rounds`` indices after everything stored or held."""
        key = run_key(request)
        spec = RunSpec(key, {}, {"client-name": request.client_name, **request.about})
        info = run_info(spec, self.transport, self.version)
        with self._lock:
            run_id = store.ensure_run(key, info)
            stored = store.existing_episodes(run_id, record_name)
            ends = [i + 1 for i in stored] + [r.first + r.count for r in self._held
                                              if r.run_id == run_id and r.instance == record_name]
            held = Reservation(run_id, record_name, max(ends, default=0), rounds)
            self._held.append(held)
        return held

    def release(self, held: Reservation) -> None:
        with self._lock:
            self._held.remove(held)
