"""The IPPC competition-server wire protocol (rddlsim and pyRDDLGym's ``RDDLSimServer``): framing and XML messages.

What goes over the wire (observed against the real servers; see ``docs/rddlsim-protocol.md`` of the shared notes):

* Framing. rddlsim ends every message with one NUL byte (``nul``); pyRDDLGym ends every message with three newlines
  (``newlines``). ``auto`` detects the framing from the first server reply; since the client speaks first, in ``auto``
  mode the session request is sent with the newline terminator and a NUL is appended only if no reply comes within
  ``probe_seconds``. pyRDDLGym answers the newline-terminated request; to rddlsim the three newlines are whitespace
  after the root element, which XML allows (checked against a NUL-framed test server, not against a real rddlsim).
* Every receive re-arms ``TCP_QUICKACK`` on Linux: rddlsim writes with Nagle on, so a message over 8 KiB (or
  round-init followed by turn 1) otherwise waits ~40 ms for our delayed ACK.
* XML is parsed with ``xml.etree``; a document type declaration is rejected (no entity expansion); ``<no-header/>``
  is never sent (it makes rddlsim drop the framing for every later session of its JVM).
* ``time-left``, ``immediate-reward`` and ``task`` are optional: the IPPC 2011 server sent none of them.

State fluents arrive as ``<observed-fluent>`` elements holding the bare fluent name, one ``<fluent-arg>`` per parameter
and the value; they are named here by the project's rule ``name(arg1,arg2)`` (``name`` alone without arguments).
Both servers send every ground state fluent, default values included; pyRDDLGym sends one empty ``<fluent-arg/>`` for
a fluent without parameters, which is dropped.
"""

from __future__ import annotations

import base64
import binascii
import re
import socket
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Literal, TextIO
from xml.sax.saxutils import escape

from planner.errors import IPPCError, UsageError
from planner.rddl import naming
from planner.rddl.naming import ground_name  # the project's one naming rule, re-exported for the bridge

FRAMINGS: tuple[str, ...] = ("nul", "newlines", "auto")
TERMINATORS: dict[str, bytes] = {"nul": b"\0", "newlines": b"\n\n\n"}
MAX_MESSAGE_BYTES = 16 * 1024 * 1024
XML_DECLARATION = '<?xml version="1.0" encoding="UTF-8"?>'
_RECV_CHUNK = 1 << 16
_IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_\-]*")


# ---------------------------------------------------------------------------------------------------- errors
class RDDLSimError(IPPCError):
    """Anything that ends a competition session early; ``where`` says at which point of the session it happened.

    The session loop attaches the rounds played so far as ``partial`` (a ``SessionResult``) before re-raising.
    """

    def __init__(self, message: str, where: str = "") -> None:
        super().__init__(f"{message} ({where})" if where else message)
        self.where = where
        self.partial: object | None = None


class ConnectError(RDDLSimError):
    """The server cannot be reached."""


class ServerClosed(RDDLSimError):
    """The server closed the connection (or the connection broke) where a message was expected."""


class ReplyTimeout(RDDLSimError):
    """No complete message arrived within the reply timeout."""


class ProtocolError(RDDLSimError):
    """A malformed message (bad framing, not XML, missing field) or a message out of sequence."""


class ServerErrorMessage(RDDLSimError):
    """The server sent an error message (a root element named ``error`` or ``*-error``)."""


class EarlyRoundEnd(RDDLSimError):
    """A round ended before all its turns were played (time budget exhausted, or an action was rejected)."""


class DeciderError(RDDLSimError):
    """The decider raised an exception (e.g. the planner daemon became unavailable)."""


class ActionError(RDDLSimError):
    """The decider returned an action the client refuses to send (unknown fluent, bad value, too many actions)."""


# ---------------------------------------------------------------------------------------------------- naming
def split_ground_name(fluent: str) -> tuple[str, tuple[str, ...]]:
    """``planner.rddl.naming.split_ground_name``, with ``ActionError`` for a malformed name."""
    try:
        return naming.split_ground_name(fluent)
    except ValueError as exc:
        raise ActionError(str(exc)) from None


# ---------------------------------------------------------------------------------------------------- task
@dataclass(frozen=True)
class TaskText:
    """The RDDL text of a task: the domain block, and the rest (non-fluents and instance blocks)."""

    domain_text: str
    instance_text: str


_TOKENS = re.compile(r"//[^\n]*|/\*.*?\*/|[{}]|\bdomain\b", re.DOTALL)


def split_task(text: str) -> TaskText:
    """Split the concatenated task text of ``session-init`` into the domain block and the instance part.

    rddlsim puts a blank line between domain and instance; pyRDDLGym puts nothing, so the split is found by brace
    matching from the ``domain`` keyword (comments skipped). ``ProtocolError`` if there is no complete domain block.
    """
    depth = 0
    seen_domain = False
    for token in _TOKENS.finditer(text):
        tok = token.group()
        if tok.startswith("/"):
            continue
        if tok == "domain":
            seen_domain = seen_domain or depth == 0
        elif tok == "{":
            depth += 1
        elif depth > 0:
            depth -= 1
            if depth == 0 and seen_domain:
                end = token.end()
                instance = text[end:]
                if not instance.strip():
                    raise ProtocolError("the task of session-init has a domain block but no instance", "session-init")
                return TaskText(text[:end], instance.lstrip("\n"))
    raise ProtocolError("the task of session-init holds no complete RDDL domain block", "session-init")


def decode_task(encoded: str) -> TaskText:
    """Decode the base64 ``task`` of ``session-init`` and split it (``ProtocolError`` if it is not base64 text)."""
    try:
        text = base64.b64decode("".join(encoded.split()), validate=True).decode("utf-8")
    except (binascii.Error, ValueError) as exc:
        raise ProtocolError(f"the task of session-init is not base64-encoded UTF-8 text: {exc}", "session-init") \
            from None
    return split_task(text)


# ---------------------------------------------------------------------------------------------------- framing
class Transcript:
    """Writes every message as one line in the format of the recorded sessions: ``C>S t=0.0123 '<literal>'``.

    ``t`` is seconds since the transcript started; a server that closes the connection is written ``'<EOF>'``.
    """

    def __init__(self, stream: TextIO) -> None:
        self.stream = stream
        self.start = time.monotonic()

    def write(self, direction: str, message: bytes | None) -> None:
        text = "<EOF>" if message is None else message.decode("utf-8", errors="replace")
        self.stream.write(f"{direction} t={time.monotonic() - self.start:.4f} {text!r}\n")
        self.stream.flush()


class Channel:
    """One framed, timed message stream over a connected TCP socket.

    ``framing`` is ``nul``, ``newlines`` or ``auto``; after the first reply ``self.framing`` holds the detected one.
    ``quickack=False`` leaves delayed ACKs on (only for measuring what ``TCP_QUICKACK`` saves). Every message sent
    and received is written to ``transcript`` if one is given.
    Every ``receive`` is bounded by its timeout and every send by ``send_timeout``; nothing here blocks without one.
    ``peer`` names the other side in error messages (``server`` for the bridge, ``client`` for ``ippc host``).
    """

    def __init__(self, sock: socket.socket, framing: str = "nul", *, probe_seconds: float = 1.0,
                 max_message_bytes: int = MAX_MESSAGE_BYTES, quickack: bool = True, send_timeout: float = 30.0,
                 transcript: Transcript | None = None, peer: str = "server") -> None:
        if framing not in FRAMINGS:
            raise UsageError(f"framing must be one of {', '.join(FRAMINGS)}, got {framing!r}")
        self.sock = sock
        self.framing: str | None = None if framing == "auto" else framing
        self.probe_seconds = float(probe_seconds)
        self.max_message_bytes = int(max_message_bytes)
        self.send_timeout = float(send_timeout)
        self.transcript = transcript
        self.peer = peer
        self._buffer = bytearray()
        self._received = 0  # complete messages received: once there is one, the framing is known to work
        self._nul_probe_pending = False
        self._quickack = getattr(socket, "TCP_QUICKACK", None) if quickack else None
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        except OSError:
            pass
        self._rearm_quickack()

    @property
    def _outgoing(self) -> str:
        return "S>C" if self.peer == "client" else "C>S"

    @property
    def _incoming(self) -> str:
        return "C>S" if self.peer == "client" else "S>C"

    def _rearm_quickack(self) -> None:
        if self._quickack is not None:
            try:
                self.sock.setsockopt(socket.IPPROTO_TCP, self._quickack, 1)
            except OSError:
                pass

    def send(self, text: str, where: str) -> None:
        """Send one message (``text`` without terminator); ``ServerClosed`` if the connection is gone."""
        payload = text.encode("utf-8")
        if self.transcript is not None:
            self.transcript.write(self._outgoing, payload)
        if self.framing is None:
            payload += TERMINATORS["newlines"]
            self._nul_probe_pending = True
        else:
            payload += TERMINATORS[self.framing]
        self._sendall(payload, where)

    def send_frame(self, payload: bytes, where: str) -> None:
        """Send ``payload`` exactly as given (the caller framed it); written to the transcript without change."""
        if self.transcript is not None:
            self.transcript.write(self._outgoing, payload)
        self._sendall(payload, where)

    def _sendall(self, payload: bytes, where: str) -> None:
        try:
            self.sock.settimeout(self.send_timeout)
            self.sock.sendall(payload)
        except TimeoutError:
            raise ReplyTimeout(f"the {self.peer} stopped reading our messages", where) from None
        except OSError as exc:
            raise ServerClosed(f"the connection broke while sending: {exc}", where) from None

    def _split(self) -> bytes | None:
        """Take one complete message off the buffer, detecting the framing if needed; None if incomplete."""
        if self.framing is None:
            found = [(pos, name) for name, term in TERMINATORS.items() if (pos := self._buffer.find(term)) >= 0]
            if not found:
                return None
            self.framing = min(found)[1]
            self._nul_probe_pending = False
        term = TERMINATORS[self.framing]
        pos = self._buffer.find(term)
        if pos < 0:
            return None
        message = bytes(self._buffer[:pos])
        del self._buffer[:pos + len(term)]
        return message

    def receive(self, timeout: float, where: str) -> bytes:
        """The next complete message (terminator removed), waiting at most ``timeout`` seconds for it."""
        deadline = time.monotonic() + timeout
        probe_at = time.monotonic() + self.probe_seconds if self._nul_probe_pending else None
        while (message := self._split()) is None:
            if len(self._buffer) > self.max_message_bytes:
                raise ProtocolError(f"a {self.peer} message exceeds {self.max_message_bytes} bytes without a terminator"
                                    f" ({self.framing or 'framing not yet detected'})", where)
            now = time.monotonic()
            if probe_at is not None and (self._buffer or now >= probe_at):
                if not self._buffer:  # silence: the server waits for a NUL (rddlsim)
                    self._sendall(TERMINATORS["nul"], where)
                probe_at = None
            wait_until = deadline if probe_at is None else min(deadline, probe_at)
            if now >= deadline:
                raise ReplyTimeout(f"no complete {self.peer} message within {timeout:g} s"
                                   + (f"; {len(self._buffer)} bytes of an unterminated message received"
                                      if self._buffer else "")
                                   + self._framing_hint(), where)
            self.sock.settimeout(max(1e-3, wait_until - now))
            try:
                chunk = self.sock.recv(_RECV_CHUNK)
            except TimeoutError:
                continue
            except OSError as exc:
                raise ServerClosed(f"the connection broke: {exc}", where) from None
            if not chunk:
                if self.transcript is not None:
                    self.transcript.write(self._incoming, None)
                tail = f"; {len(self._buffer)} bytes of an unterminated message before it" if self._buffer else ""
                raise ServerClosed(f"the {self.peer} closed the connection{tail}", where)
            self._rearm_quickack()
            self._buffer += chunk
        if self.transcript is not None:
            self.transcript.write(self._incoming, message)
        self._received += 1
        return message

    def _framing_hint(self) -> str:
        """A hint to try the other framing, while no message has arrived yet (after one, the framing works)."""
        if self._received or self.peer != "server":
            return ""
        if self.framing == "nul":
            return "; if the server is pyRDDLGym's RDDLSimServer, use framing 'newlines' (or 'auto')"
        if self.framing == "newlines":
            return "; if the server is rddlsim, use framing 'nul' (or 'auto')"
        return ""


# ---------------------------------------------------------------------------------------------------- XML in
def parse_xml(data: bytes, where: str, peer: str = "server") -> ET.Element:
    """Parse one message of ``peer``; ``ProtocolError`` for a document type declaration or anything that is not XML."""
    if b"<!doctype" in data.lower():
        raise ProtocolError(f"the {peer} message declares a document type or entities, which are refused", where)
    try:
        return ET.fromstring(data.strip())
    except ET.ParseError as exc:
        raise ProtocolError(f"malformed {peer} message ({exc}): {_preview(data)}", where) from None


def _preview(data: bytes, limit: int = 80) -> str:
    text = repr(data[:limit])
    return text + ("..." if len(data) > limit else "")


def _field(root: ET.Element, tag: str, where: str, *, required: bool = True) -> str | None:
    el = root.find(tag)
    if el is None:
        if required:
            raise ProtocolError(f"<{root.tag}> has no <{tag}>", where)
        return None
    return (el.text or "").strip()


def _float(root: ET.Element, tag: str, where: str) -> float | None:
    """The number in ``<tag>`` (None if absent); ``ProtocolError`` if it is not a number."""
    text = _field(root, tag, where, required=False)
    if text is None:
        return None
    try:
        return float(text)
    except ValueError:
        raise ProtocolError(f"<{root.tag}><{tag}> is {text!r}, not a number", where) from None


def _int(root: ET.Element, tag: str, where: str) -> int | None:
    """The integer in ``<tag>`` (None if absent); Java may write it as ``3`` or ``3.0``."""
    value = _float(root, tag, where)
    if value is None:
        return None
    if not value.is_integer():
        raise ProtocolError(f"<{root.tag}><{tag}> is {value!r}, not an integer", where)
    return int(value)


def _required(value: float | None, root: ET.Element, tag: str, where: str) -> float:
    if value is None:
        raise ProtocolError(f"<{root.tag}> has no <{tag}>", where)
    return value


def _req_int(root: ET.Element, tag: str, where: str) -> int:
    return int(_required(_int(root, tag, where), root, tag, where))


def _req_float(root: ET.Element, tag: str, where: str) -> float:
    return _required(_float(root, tag, where), root, tag, where)


@dataclass(frozen=True)
class SessionInit:
    task: TaskText | None
    session_id: int | None
    num_rounds: int
    time_allowed_ms: float | None


@dataclass(frozen=True)
class RoundInit:
    """``dialect`` is ``pyrddlgym`` when the message has ``rounds-left``/``sessionID`` (a round then has
    horizon - 1 turns and a constant ``time-left``), else ``rddlsim``."""

    round_num: int
    rounds_left: int | None
    time_left_ms: float | None
    dialect: Literal["rddlsim", "pyrddlgym"]


@dataclass(frozen=True)
class Turn:
    """``fluents``: ground fluent name -> raw value text, as sent (``observed`` is False for no-observed-fluents)."""

    turn_num: int
    time_left_ms: float | None
    immediate_reward: float | None
    fluents: dict[str, str]
    observed: bool


@dataclass(frozen=True)
class RoundEnd:
    """``round_reward_text``: the round reward as the server wrote it (reports show it unchanged)."""

    round_num: int | None
    round_reward: float
    turns_used: int | None
    time_left_ms: float | None
    immediate_reward: float | None
    round_reward_text: str


@dataclass(frozen=True)
class SessionEnd:
    """``total_reward_text``: the session total as the server wrote it."""

    total_reward: float
    rounds_used: int | None
    time_left_ms: float | None
    total_reward_text: str


ServerMessage = SessionInit | RoundInit | Turn | RoundEnd | SessionEnd


def _session_init(root: ET.Element, where: str) -> SessionInit:
    encoded = _field(root, "task", where, required=False)
    return SessionInit(task=decode_task(encoded) if encoded else None,
                       session_id=_int(root, "session-id", where),
                       num_rounds=_req_int(root, "num-rounds", where),
                       time_allowed_ms=_float(root, "time-allowed", where))


def _round_init(root: ET.Element, where: str) -> RoundInit:
    pyrddlgym = root.find("rounds-left") is not None or root.find("sessionID") is not None
    return RoundInit(round_num=_req_int(root, "round-num", where),
                     rounds_left=_int(root, "rounds-left" if pyrddlgym else "round-left", where),
                     time_left_ms=_float(root, "time-left", where),
                     dialect="pyrddlgym" if pyrddlgym else "rddlsim")


def _turn(root: ET.Element, where: str) -> Turn:
    fluents: dict[str, str] = {}
    for el in root.findall("observed-fluent"):
        name = _field(el, "fluent-name", where)
        value = _field(el, "fluent-value", where)
        args = [(a.text or "").strip() for a in el.findall("fluent-arg")]
        if not name or not _IDENT.fullmatch(name):
            raise ProtocolError(f"<observed-fluent> has the fluent name {name!r}", where)
        key = ground_name(name, [a.lstrip("$") for a in args if a])
        if key in fluents:
            raise ProtocolError(f"<turn> sends the fluent {key} twice", where)
        fluents[key] = value or ""
    return Turn(turn_num=_req_int(root, "turn-num", where),
                time_left_ms=_float(root, "time-left", where),
                immediate_reward=_float(root, "immediate-reward", where),
                fluents=fluents, observed=root.find("no-observed-fluents") is None)


def _round_end(root: ET.Element, where: str) -> RoundEnd:
    return RoundEnd(round_num=_int(root, "round-num", where),
                    round_reward=_req_float(root, "round-reward", where),
                    turns_used=_int(root, "turns-used", where),
                    time_left_ms=_float(root, "time-left", where),
                    immediate_reward=_float(root, "immediate-reward", where),
                    round_reward_text=_field(root, "round-reward", where) or "")


def _session_end(root: ET.Element, where: str) -> SessionEnd:
    return SessionEnd(total_reward=_req_float(root, "total-reward", where),
                      rounds_used=_int(root, "rounds-used", where),
                      time_left_ms=_float(root, "time-left", where),
                      total_reward_text=_field(root, "total-reward", where) or "")


_PARSERS: dict[str, Callable[[ET.Element, str], ServerMessage]] = {
    "session-init": _session_init, "round-init": _round_init, "turn": _turn, "round-end": _round_end,
    "session-end": _session_end}


def parse_server_message(data: bytes, where: str) -> ServerMessage:
    """Parse one framed server message into its dataclass.

    ``ServerErrorMessage`` for an error element, ``ProtocolError`` for anything malformed or unknown.
    """
    root = parse_xml(data, where)
    tag = root.tag
    if tag == "error" or tag.endswith("-error"):
        text = " ".join(t.strip() for t in root.itertext() if t.strip()) or "(no text)"
        raise ServerErrorMessage(f"the server sent <{tag}>: {text}", where)
    parser = _PARSERS.get(tag)
    if parser is None:
        raise ProtocolError(f"unknown server message <{tag}>: {_preview(data)}", where)
    return parser(root, where)


# ---------------------------------------------------------------------------------------------------- XML out
def session_request(problem_name: str, client_name: str) -> str:
    """The session request; ``input-language`` is included (pyRDDLGym requires it), ``no-header`` never is."""
    if not problem_name or not client_name:
        raise UsageError("a session request needs a problem name and a client name")
    return (f"{XML_DECLARATION}<session-request><problem-name>{escape(problem_name)}</problem-name>"
            f"<client-name>{escape(client_name)}</client-name><input-language>rddl</input-language>"
            "</session-request>")


def round_request() -> str:
    """A round request that executes the policy (pyRDDLGym requires ``execute-policy``)."""
    return f"{XML_DECLARATION}<round-request><execute-policy>yes</execute-policy></round-request>"


def actions_message(true_fluents: Iterable[str]) -> str:
    """The ``actions`` message setting each ground action fluent in ``true_fluents`` to true (empty: noop)."""
    parts = []
    for fluent in true_fluents:
        name, args = split_ground_name(fluent)
        arg_xml = "".join(f"<action-arg>{escape(a)}</action-arg>" for a in args)
        parts.append(f"<action><action-name>{escape(name)}</action-name>{arg_xml}"
                     "<action-value>true</action-value></action>")
    return f"{XML_DECLARATION}<actions>{''.join(parts)}</actions>"
