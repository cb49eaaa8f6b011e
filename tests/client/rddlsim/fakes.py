"""Test servers for the rddlsim bridge: a replay of a recorded session, a scripted server for error cases, and
pyRDDLGym's ``RDDLSimServer``.

All listen on 127.0.0.1 (an ephemeral port), serve one connection in a daemon thread, and bound every wait.
"""

from __future__ import annotations

import ast
import socket
import threading
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

from client.rddlsim.bridge import SessionResult

FIXTURES = Path(__file__).parent / "fixtures"
DOMAINS = Path(__file__).resolve().parents[3] / "rddl_domains" / "ippc2011"
ROUNDS = 3
TERMINATORS = {"nul": b"\0", "newlines": b"\n\n\n"}
WAIT = 10.0


@dataclass(frozen=True)
class Entry:
    """One recorded message; ``text`` is None for the end of a stream."""

    direction: str  # "C>S" or "S>C"
    text: str | None


def load_recording(name: str | Path) -> list[Entry]:
    """Parse a recording (a fixture name or a path): ``DIR t=SECONDS 'literal'``, with ``'<EOF>'`` or a bare
    ``<EOF>`` for a closed stream."""
    entries = []
    for line in (FIXTURES / name).read_text().splitlines():
        if not line.strip():
            continue
        direction, rest = line[:3], line[4:]
        assert direction in ("C>S", "S>C"), line[:40]
        quotes = [i for i in (rest.find("'"), rest.find('"')) if i >= 0]
        text = ast.literal_eval(rest[min(quotes):]) if quotes else None
        entries.append(Entry(direction, None if text in (None, "<EOF>") else text))
    return entries


def canonical(text: str | bytes) -> tuple:
    """What a client message means: its root tag and its content, independent of spelling (noop = no actions)."""
    root = ET.fromstring(text.strip())
    if root.tag == "session-request":
        return (root.tag, root.findtext("problem-name"), bool((root.findtext("client-name") or "").strip()),
                root.find("no-header") is None, (root.findtext("input-language") or "rddl").strip())
    if root.tag == "round-request":
        return (root.tag, (root.findtext("execute-policy") or "yes").strip())
    if root.tag == "actions":
        acts = set()
        for act in root.findall("action"):
            args = tuple((a.text or "").strip().lstrip("$") for a in act.findall("action-arg"))
            acts.add(((act.findtext("action-name") or "").strip(), args,
                      (act.findtext("action-value") or "").strip().lower()))
        return (root.tag, frozenset(acts))
    return (root.tag,)


class Connection:
    """The server side of one accepted connection, with framed, timed receives."""

    def __init__(self, sock: socket.socket, framing: str) -> None:
        self.sock = sock
        self.term = TERMINATORS[framing]
        self.buffer = b""
        sock.settimeout(WAIT)

    def receive(self) -> bytes | None:
        """The next client message without terminator, or None if the client closed the connection."""
        while self.term not in self.buffer:
            try:
                chunk = self.sock.recv(65536)
            except OSError:
                return None
            if not chunk:
                return None
            self.buffer += chunk
        message, self.buffer = self.buffer.split(self.term, 1)
        return message

    def send(self, text: str | bytes, terminate: bool = True) -> None:
        data = text.encode() if isinstance(text, str) else text
        self.sock.sendall(data + (self.term if terminate else b""))


class ThreadedServer:
    """Accept one connection on 127.0.0.1 and run ``script(connection)`` in a daemon thread."""

    def __init__(self, script: Callable[[Connection], None], framing: str = "nul") -> None:
        self.script = script
        self.framing = framing
        self.errors: list[BaseException] = []
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.listener.settimeout(WAIT)
        self.address = self.listener.getsockname()[:2]
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        try:
            sock, _ = self.listener.accept()
            with sock:
                self.script(Connection(sock, self.framing))
        except BaseException as exc:  # reported by join()
            self.errors.append(exc)
        finally:
            self.listener.close()

    def join(self) -> None:
        """Wait for the script to finish and re-raise what it raised."""
        self.thread.join(WAIT)
        assert not self.thread.is_alive(), "test server still running"
        if self.errors:
            raise self.errors[0]


class ReplayServer(ThreadedServer):
    """Plays the server side of a recording; checks each client message against the recorded one, in order.

    The two directions of a recording are each in order, but their interleaving in the file follows capture times
    and is not reliable, so the replay interleaves them by the protocol: the client speaks first, and again after
    session-init, after each turn and after a round-end that another round-init follows.
    ``transform`` rewrites each recorded server message before it is sent (to imitate older servers).
    ``received`` keeps every client message; a mismatch is raised by ``join()``.
    """

    def __init__(self, entries: list[Entry], framing: str = "nul",
                 transform: Callable[[str], str] | None = None) -> None:
        self.client_stream = [e.text for e in entries if e.direction == "C>S" and e.text is not None]
        self.server_stream = [e.text for e in entries if e.direction == "S>C" and e.text is not None]
        self.transform = transform or (lambda text: text)
        self.received: list[bytes] = []
        super().__init__(self._replay, framing)

    def _check_next(self, conn: Connection, after: str) -> None:
        index = len(self.received)
        assert index < len(self.client_stream), f"the recording has no client message left after {after}"
        want = self.client_stream[index]
        message = conn.receive()
        assert message is not None, f"client message {index}: the client closed; expected {want[:80]!r}"
        self.received.append(message)
        got, expected = canonical(message), canonical(want)
        assert got == expected, f"client message {index} (after {after}): sent {got}, the recording has {expected}"

    def _replay(self, conn: Connection) -> None:
        self._check_next(conn, "connecting")
        for index, text in enumerate(self.server_stream):
            conn.send(self.transform(text))
            tag = ET.fromstring(text.encode()).tag
            following = self.server_stream[index + 1] if index + 1 < len(self.server_stream) else ""
            if tag in ("session-init", "turn") or (tag == "round-end" and "<round-init>" in following):
                self._check_next(conn, f"server message {index} <{tag}>")
        assert len(self.received) == len(self.client_stream), "the client sent fewer messages than recorded"


def server_messages(name: str) -> list[str]:
    """The server side of a recording, in order (without the end of stream)."""
    return [e.text for e in load_recording(name) if e.direction == "S>C" and e.text is not None]


class PyRDDLGymServer:
    """pyRDDLGym's server for one session of ``ROUNDS`` rounds, run in a daemon thread on a free loopback port."""

    def __init__(self, domain: str, index: int, seed: int = 7, rounds: int = ROUNDS) -> None:
        from pyRDDLGym.core.server import RDDLSimServer

        with socket.create_server(("127.0.0.1", 0)) as probe:
            self.port = probe.getsockname()[1]
        folder = DOMAINS / domain
        self.server = RDDLSimServer(str(folder / "domain.rddl"), str(folder / f"instance{index}.rddl"), rounds, 1000,
                                    port=self.port, seed=seed)
        self.thread = threading.Thread(target=self.server.run, daemon=True)
        self.thread.start()

    def join(self) -> None:
        self.thread.join(30)
        assert not self.thread.is_alive(), "pyRDDLGym server still running"

    def round_rewards(self) -> list[float]:
        """Per round, the sum of the step rewards the server logged (the round's final log entry has no reward)."""
        return [sum(step["reward"] for step in log if "reward" in step) for log in self.server.logs]

    def actions(self) -> list[list[dict[str, bool]]]:
        return [[step["actions"] for step in log if step["actions"] is not False] for log in self.server.logs]


def check_totals(result: SessionResult, server: PyRDDLGymServer, rounds: int = ROUNDS, horizon: int = 40) -> None:
    assert len(result.rounds) == rounds and result.framing == "newlines"
    assert [r.turns for r in result.rounds] == [horizon - 1] * rounds  # pyRDDLGym plays horizon - 1 turns
    assert result.total_reward == pytest.approx(server.server.total_reward)
    assert [r.reward for r in result.rounds] == pytest.approx(server.round_rewards())
    assert [r.reward_sum for r in result.rounds] == pytest.approx(server.round_rewards())
    assert result.consistent
