"""The server side of the rddlsim wire protocol: the messages ``ippc host`` reads and writes, as rddlsim writes them.

Read: ``session-request`` (problem name, client name, ``input-language``, ``<no-header/>``), ``round-request``,
``actions`` and ``resource-request``; anything else where one of these is expected, or a message that is not XML,
is a ``ProtocolError`` naming the field. Action values are read as Java's ``Boolean.valueOf`` reads them (``true`` in
any case is true, everything else false) and ``$c1`` means ``c1``, as in rddlsim.

Written (``frame``): every message starts with the XML declaration and ends with one NUL byte; for a client that sent
``<no-header/>`` neither (rddlsim writes ``msg.substring(39)``: the 38-character declaration and its newline cut, no
terminator), so such a client finds each message's end by its closing tag, as PROST does. Unlike rddlsim, where
``<no-header/>`` sets a static flag for every later session of its JVM, it applies to its own session only.
Numbers are written as rddlsim writes them: ``time-allowed``, round-init's and turn's ``time-left`` and every reward
as a Java ``double`` (``java_double``: ``1080000.0``, ``9.25``, ``1.0E7``), round-end's and session-end's
``time-left`` as a Java ``long``. Text is US-ASCII (rddlsim's writer turns any other character into ``?``).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Iterable
from dataclasses import dataclass
from decimal import Decimal
from xml.sax.saxutils import escape

from client.rddlsim.protocol import XML_DECLARATION, ProtocolError, parse_xml

NUL = b"\0"


@dataclass(frozen=True)
class SessionRequest:
    """What a client asked for: ``instance`` (``problem-name``), ``client_name``, ``input_language`` (``rddl``
    unless it said otherwise), ``no_header``, and ``about``: what else it said of itself (every other child element of
    the request, tag -> text, e.g. a version), kept with its run."""

    instance: str
    client_name: str
    input_language: str
    no_header: bool
    about: dict[str, str]


@dataclass(frozen=True)
class ActionAssignment:
    """One ``<action>``: the bare fluent name, its arguments (``$`` removed) and its value as Java reads a boolean."""

    name: str
    args: tuple[str, ...]
    value: bool


_REQUEST_FIELDS = ("problem-name", "client-name", "input-language", "no-header")


def _text(root: ET.Element, tag: str) -> str | None:
    el = root.find(tag)
    return None if el is None else (el.text or "").strip()


def parse_client_message(data: bytes, where: str) -> ET.Element:
    """The root element of one client message (``ProtocolError`` if it is not XML)."""
    return parse_xml(data, where, peer="client")


def session_request_of(root: ET.Element, where: str) -> SessionRequest:
    """The session request in ``root``; ``ProtocolError`` naming the missing or bad field otherwise."""
    if root.tag != "session-request":
        raise ProtocolError(f"the client sent <{root.tag}> where <session-request> was expected", where)
    instance = _text(root, "problem-name")
    client = _text(root, "client-name")
    if not instance:
        raise ProtocolError("the session request has no <problem-name>", where)
    if not client:
        raise ProtocolError("the session request has no <client-name>", where)
    language = (_text(root, "input-language") or "rddl").lower()
    about = {child.tag: " ".join((child.text or "").split()) for child in root if child.tag not in _REQUEST_FIELDS}
    return SessionRequest(instance, client, language, root.find("no-header") is not None, about)


def actions_of(root: ET.Element, where: str) -> list[ActionAssignment]:
    """The assignments of an ``actions`` message (``ProtocolError`` for another root or an action without a name)."""
    if root.tag != "actions":
        raise ProtocolError(f"the client sent <{root.tag}> where <actions> was expected", where)
    out = []
    for element in root.iter("action"):
        name = _text(element, "action-name")
        if not name:
            raise ProtocolError("an <action> has no <action-name>", where)
        args = tuple((a.text or "").strip().removeprefix("$") for a in element.findall("action-arg"))
        value = (_text(element, "action-value") or "").lower() == "true"
        out.append(ActionAssignment(name, args, value))
    return out


# ---------------------------------------------------------------------------------------------------- writing
def java_double(value: float) -> str:
    """``value`` as Java's ``Double.toString`` writes it: ``10.0``, ``9.25``, ``-0.75``, ``1.0E7``, ``5.0E-4``."""
    value = float(value)
    if math.isnan(value):
        return "NaN"
    if math.isinf(value):
        return "Infinity" if value > 0 else "-Infinity"
    if value == 0:
        return "-0.0" if math.copysign(1.0, value) < 0 else "0.0"
    if 1e-3 <= abs(value) < 1e7:
        text = repr(value)
        return text if "." in text else text + ".0"
    sign, digits, exponent = Decimal(repr(value)).as_tuple()
    assert isinstance(exponent, int)  # finite: checked above
    shown = "".join(map(str, digits)).rstrip("0") or "0"
    power = exponent + len(digits) - 1
    return f"{'-' if sign else ''}{shown[0]}.{shown[1:] or '0'}E{power}"


def java_long(value: float) -> str:
    """A millisecond count as a Java ``long`` (truncated toward zero, as a cast does)."""
    return str(int(value))


def _element(tag: str, fields: Iterable[tuple[str, str]], body: str = "") -> str:
    inner = "".join(f"<{name}>{escape(text)}</{name}>" for name, text in fields)
    return f"<{tag}>{inner}{body}</{tag}>"


def frame(message: str, no_header: bool) -> bytes:
    """The bytes rddlsim sends for ``message``: declaration + newline + message + NUL, or the bare message for a
    client that sent ``<no-header/>``; US-ASCII, other characters as ``?``."""
    text = message if no_header else f"{XML_DECLARATION}\n{message}"
    return text.encode("ascii", errors="replace") + (b"" if no_header else NUL)


def session_init(task_base64: str, session_id: int, num_rounds: int, time_allowed_ms: float) -> str:
    return _element("session-init", [("task", task_base64), ("session-id", str(session_id)),
                                     ("num-rounds", str(num_rounds)), ("time-allowed", java_double(time_allowed_ms))])


def round_init(round_num: int, num_rounds: int, time_left_ms: float) -> str:
    """``round_num`` counts from 1; ``round-left`` is the rounds after this one."""
    return _element("round-init", [("round-num", str(round_num)), ("round-left", str(num_rounds - round_num)),
                                   ("time-left", java_double(time_left_ms))])


def turn(turn_num: int, time_left_ms: float, immediate_reward: float, fluents: Iterable[tuple[str, tuple[str, ...],
                                                                                              str]]) -> str:
    """A fully observed turn: ``fluents`` are (bare name, arguments, value text) for every ground state fluent;
    ``immediate_reward`` is the reward of the previous step (0.0 on turn 1)."""
    observed = "".join(
        "<observed-fluent>" + f"<fluent-name>{escape(name)}</fluent-name>"
        + "".join(f"<fluent-arg>{escape(a)}</fluent-arg>" for a in args)
        + f"<fluent-value>{escape(value)}</fluent-value></observed-fluent>" for name, args, value in fluents)
    return _element("turn", [("turn-num", str(turn_num)), ("time-left", java_double(time_left_ms)),
                             ("immediate-reward", java_double(immediate_reward))], observed)


def round_end(instance: str, client_name: str, round_index: int, round_reward: float, turns_used: int,
              time_left_ms: float, immediate_reward: float) -> str:
    """``round_index`` counts from 0, as rddlsim's round-end does (its round-init counts from 1)."""
    return _element("round-end", [("instance-name", instance), ("client-name", client_name),
                                  ("round-num", str(round_index)), ("round-reward", java_double(round_reward)),
                                  ("turns-used", str(turns_used)), ("time-left", java_long(time_left_ms)),
                                  ("immediate-reward", java_double(immediate_reward))])


def session_end(instance: str, total_reward: float, rounds_used: int, client_name: str, session_id: int,
                time_left_ms: float) -> str:
    return _element("session-end", [("instance-name", instance), ("total-reward", java_double(total_reward)),
                                    ("rounds-used", str(rounds_used)), ("client-name", client_name),
                                    ("session-id", str(session_id)), ("time-left", java_long(time_left_ms))])


def resource_notification(time_left_ms: float) -> str:
    return _element("resource-notification", [("time-left", java_double(time_left_ms)), ("memory-left", "enough")])
