"""Helpers for the tests of ``ippc host``: a server on an ephemeral loopback port, a raw protocol client that reads
either framing (NUL-terminated, or back-to-back messages after ``<no-header/>``), and a clock the tests move."""

from __future__ import annotations

import queue
import socket
import threading
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from client.rddlsim.host import HostEvent, HostServer
from client.rddlsim.host_store import HostStore
from client.rddlsim.hosted import HostedInstance, host_instance
from client.results.instances import InstanceRef

WAIT = 30.0  # every network wait of a test is bounded by this
DECLARATION = b'<?xml version="1.0" encoding="UTF-8"?>\n'
_INSTANCES: dict[str, HostedInstance] = {}


def hosted(name: str) -> HostedInstance:
    """A served instance, compiled once per test process."""
    if name not in _INSTANCES:
        _INSTANCES[name] = host_instance(InstanceRef(name))
    return _INSTANCES[name]


class ManualClock:
    """A monotonic clock that moves only when a test moves it (thread-safe)."""

    def __init__(self) -> None:
        self.now = 1000.0
        self._lock = threading.Lock()

    def __call__(self) -> float:
        with self._lock:
            return self.now

    def advance(self, seconds: float) -> None:
        with self._lock:
            self.now += seconds


@contextmanager
def running_host(db: Path, names: list[str], rounds: int = 3, time_limit: float = 1e6, seed: int = 0,
                 **kwargs: object) -> Iterator[HostServer]:
    """A ``HostServer`` serving ``names`` on 127.0.0.1 (a free port) in a background thread, closed afterwards."""
    store = HostStore(db, seed, "test")
    instances = {n: hosted(n) for n in names}
    with store.open() as opened:
        for instance in instances.values():
            opened.ensure_instance(instance.record)
    server = HostServer(("127.0.0.1", 0), instances, store, rounds, time_limit, **kwargs)  # type: ignore[arg-type]
    server.start()
    try:
        yield server
    finally:
        server.close()
        store.close()


def next_event(server: HostServer, kind: str, session_id: int | None = None) -> HostEvent:
    """The next event of ``kind`` (of session ``session_id`` if given), skipping the others; bounded by ``WAIT``."""
    while True:
        try:
            event = server.events.get(timeout=WAIT)
        except queue.Empty:
            raise AssertionError(f"no {kind} event within {WAIT} s") from None
        if event.kind == kind and (session_id is None or event.session_id == session_id):
            return event


class RawClient:
    """A protocol client at the byte level. Sends NUL-terminated messages; reads NUL-framed messages (each must
    start with the XML declaration), or, with ``no_header``, back-to-back messages ended by their closing tag
    (as PROST reads them), checking that no NUL and no declaration comes."""

    def __init__(self, address: tuple[str, int], no_header: bool = False) -> None:
        self.sock = socket.create_connection(address, timeout=WAIT)
        self.no_header = no_header
        self.buffer = b""

    def send(self, text: str | bytes) -> None:
        data = text.encode() if isinstance(text, str) else text
        self.sock.sendall(data + b"\0")

    def _fill(self) -> bool:
        chunk = self.sock.recv(65536)
        self.buffer += chunk
        return bool(chunk)

    def receive(self) -> bytes | None:
        """The next server message (None when the server closed the connection first)."""
        if not self.no_header:
            while b"\0" not in self.buffer:
                if not self._fill():
                    assert not self.buffer, f"unterminated message before the close: {self.buffer[:80]!r}"
                    return None
            message, self.buffer = self.buffer.split(b"\0", 1)
            assert message.startswith(DECLARATION), f"no XML declaration: {message[:60]!r}"
            return message
        while True:
            if self.buffer.startswith(b"<"):
                tag = self.buffer[1:self.buffer.find(b">")] if b">" in self.buffer else b""
                end = self.buffer.find(b"</" + tag + b">") if tag else -1
                if end >= 0:
                    stop = end + len(tag) + 3
                    message, self.buffer = self.buffer[:stop], self.buffer[stop:]
                    assert b"\0" not in message and b"<?xml" not in message, message[:80]
                    return message
            elif self.buffer:
                raise AssertionError(f"a no-header message must start with its root element: {self.buffer[:60]!r}")
            if not self._fill():
                assert not self.buffer, f"incomplete message before the close: {self.buffer[:80]!r}"
                return None

    def receive_xml(self) -> ET.Element:
        message = self.receive()
        assert message is not None, "the server closed the connection"
        return ET.fromstring(message)

    def closed_by_server(self) -> bool:
        """Whether the server closes the connection without sending anything more."""
        return self.receive() is None

    def close(self) -> None:
        self.sock.close()


def session_request(instance: str, client: str, no_header: bool = False, extra: str = "") -> str:
    return (f"<session-request><problem-name>{instance}</problem-name><client-name>{client}</client-name>"
            f"<input-language>rddl</input-language>{'<no-header/>' if no_header else ''}{extra}</session-request>")


def action(name: str, *args: str, value: str = "true") -> str:
    arg_xml = "".join(f"<action-arg>{a}</action-arg>" for a in args)
    return f"<action><action-name>{name}</action-name>{arg_xml}<action-value>{value}</action-value></action>"


def actions(*parts: str) -> str:
    return f"<actions>{''.join(parts)}</actions>"
