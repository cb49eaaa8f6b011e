"""The planner daemon's wire protocol: versioned JSON messages, their validation and typed dataclasses.

Every message is one UTF-8 JSON object with ``"schema": 2`` and a ``"type"``. Requests (client -> daemon):

* ``open``   -- ``instance`` (a shipped competition name) or ``domain_text`` + ``instance_text`` (RDDL), optional
  ``agent``, ``options`` (name -> bool/int/float/str), ``seed`` (episode seed), ``step_seconds`` (per-step budget),
  ``client`` (the client's name: per-client quotas and the logs; one program should send one name) and ``timeout``
  (seconds the client waits for the reply: the daemon abandons the open, and cancels its compilation, after that).
  Reply: ``opened``, whose ``token`` is the session's secret.
* ``act``    -- ``session``, ``token``, ``step`` (0-based, strictly consecutive), ``state``, ``steps_left`` (>= 1) and
  optional ``time_left`` (seconds available for the ``steps_left`` remaining decisions). ``state`` is either an
  object ``{fluent: bool}`` naming every state fluent exactly once (an integer value is accepted only for a
  multi-valued variable), or a list of one integer value per state variable in ``state_names`` order. Reply:
  ``action``.
* ``reset``  -- ``session``, ``token``, optional ``seed`` and ``step`` (the first step of the new episode, 0 unless
  resuming an episode after a daemon restart). Reply: ``ok``.
* ``close``  -- ``session``, ``token``. Reply: ``ok``.
* ``status`` -- no fields. Reply: ``status``.

The ``token`` of a session is sent only in the ``opened`` reply (which zenoh routes to the requesting client alone)
and in the payloads of that client's requests, never in a key expression: a session is usable only by who opened it.

Replies (daemon -> client): ``opened``, ``action``, ``ok``, ``status`` and ``error`` (``message``, ``field``,
``reason``: ``request`` a bad request; ``limit`` beyond a limit of the daemon (an option ceiling, a compile limit:
asking again is refused again); ``busy`` a quota or capacity of the daemon is used up, or it is shutting down (ask
again later); ``planner`` the agent failed on this request (raised, or its worker process died); ``internal`` a bug
in the daemon).
Anything malformed raises ``ProtocolError`` from the decoders, and the daemon turns it into an ``error`` reply.
Fluent names follow the FactoredMDP naming rule (``running(c1)``, ``alive(x1,y2)``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from typing import Any, ClassVar, Literal, TypeGuard, overload

import numpy as np

from planner.errors import IPPCError

SCHEMA = 2
TOKEN_LENGTH = 64
REASONS = ("request", "limit", "busy", "planner", "internal")
DEFAULT_MAX_PAYLOAD = 1024 * 1024     # 100x the largest shipped RDDL file
_MAX_SHOWN = 80


class ProtocolError(IPPCError, ValueError):
    """A message is malformed; ``field`` names the offending field (``None`` for the message as a whole)."""

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= _MAX_SHOWN else text[:_MAX_SHOWN] + "..."


# ----------------------------------------------------------------------------------------------- field readers
def _is_int(value: Any) -> TypeGuard[int]:
    return isinstance(value, int) and not isinstance(value, bool)


@overload
def _req_str(obj: Mapping[str, Any], name: str, *, optional: Literal[False] = False,
             max_len: int | None = None) -> str: ...
@overload
def _req_str(obj: Mapping[str, Any], name: str, *, optional: bool, max_len: int | None = None) -> str | None: ...
def _req_str(obj: Mapping[str, Any], name: str, *, optional: bool = False, max_len: int | None = None) -> str | None:
    value = obj.get(name)
    if value is None and optional:
        return None
    if not isinstance(value, str) or (not optional and not value):
        raise ProtocolError(f"field {name!r} must be a non-empty string, got {_show(value)}", name)
    if max_len is not None and len(value) > max_len:
        raise ProtocolError(f"field {name!r} is longer than {max_len} characters", name)
    return value


@overload
def _req_int(obj: Mapping[str, Any], name: str, *, minimum: int, optional: Literal[False] = False) -> int: ...
@overload
def _req_int(obj: Mapping[str, Any], name: str, *, minimum: int, optional: bool) -> int | None: ...
def _req_int(obj: Mapping[str, Any], name: str, *, minimum: int, optional: bool = False) -> int | None:
    value = obj.get(name)
    if value is None and optional:
        return None
    if not _is_int(value) or value < minimum:
        raise ProtocolError(f"field {name!r} must be an integer >= {minimum}, got {_show(value)}", name)
    return int(value)


def _req_seconds(obj: Mapping[str, Any], name: str, *, positive: bool) -> float | None:
    value = obj.get(name)
    if value is None:
        return None
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or value < 0 or (positive and value == 0):
        bound = "> 0" if positive else ">= 0"
        raise ProtocolError(f"field {name!r} must be a finite number of seconds {bound}, got {_show(value)}", name)
    return float(value)


def _check_keys(obj: Mapping[str, Any], allowed: set[str], kind: str) -> None:
    unknown = sorted(set(obj) - allowed - {"schema", "type"})
    if unknown:
        raise ProtocolError(f"{kind} message has unknown field(s) {', '.join(map(repr, unknown))}", unknown[0])


def _token(obj: Mapping[str, Any]) -> str:
    return _req_str(obj, "token", max_len=TOKEN_LENGTH)


def _options(obj: Mapping[str, Any]) -> dict[str, bool | int | float | str]:
    value = obj.get("options")
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise ProtocolError(f"field 'options' must be an object, got {_show(value)}", "options")
    for key, item in value.items():
        if not isinstance(item, (bool, int, float, str)) or (isinstance(item, float) and not math.isfinite(item)):
            raise ProtocolError(f"option {key!r} must be a boolean, number or string, got {_show(item)}",
                                f"options.{key}")
    return dict(value)


# ---------------------------------------------------------------------------------------------------- requests
@dataclass(frozen=True)
class OpenRequest:
    """Open a planning session on an instance (by name or RDDL text) with an agent and its options."""

    TYPE: ClassVar[str] = "open"
    instance: str | None = None
    domain_text: str | None = None
    instance_text: str | None = None
    agent: str | None = None
    options: dict[str, bool | int | float | str] = field(default_factory=dict)
    seed: int | None = None
    step_seconds: float | None = None
    client: str | None = None
    timeout: float | None = None

    @classmethod
    def parse(cls, obj: Mapping[str, Any]) -> OpenRequest:
        _check_keys(obj, {f.name for f in fields(cls)}, cls.TYPE)
        instance = _req_str(obj, "instance", optional=True, max_len=200)
        domain_text = _req_str(obj, "domain_text", optional=True)
        instance_text = _req_str(obj, "instance_text", optional=True)
        if instance is None and (domain_text is None or instance_text is None):
            raise ProtocolError("open needs 'instance' (a name) or both 'domain_text' and 'instance_text'",
                                "instance")
        if instance is not None and (domain_text is not None or instance_text is not None):
            raise ProtocolError("open takes 'instance' or RDDL texts, not both", "instance")
        return cls(instance=instance, domain_text=domain_text, instance_text=instance_text,
                   agent=_req_str(obj, "agent", optional=True, max_len=100), options=_options(obj),
                   seed=_req_int(obj, "seed", minimum=0, optional=True),
                   step_seconds=_req_seconds(obj, "step_seconds", positive=True),
                   client=_req_str(obj, "client", optional=True, max_len=200),
                   timeout=_req_seconds(obj, "timeout", positive=True))


@dataclass(frozen=True)
class ActRequest:
    """Ask for the action of ``session`` at ``step`` in ``state`` with ``steps_left`` decisions remaining."""

    TYPE: ClassVar[str] = "act"
    session: str
    token: str
    step: int
    state: dict[str, bool | int] | list[int]
    steps_left: int
    time_left: float | None = None

    @classmethod
    def parse(cls, obj: Mapping[str, Any]) -> ActRequest:
        _check_keys(obj, {f.name for f in fields(cls)}, cls.TYPE)
        state = obj.get("state")
        if isinstance(state, dict):
            state = dict(state)
        elif isinstance(state, list):
            state = list(state)
        else:
            raise ProtocolError(f"field 'state' must be an object fluent -> bool or a list of integers, "
                                f"got {_show(state)}", "state")
        return cls(session=_req_str(obj, "session", max_len=100), token=_token(obj),
                   step=_req_int(obj, "step", minimum=0),
                   state=state, steps_left=_req_int(obj, "steps_left", minimum=1),
                   time_left=_req_seconds(obj, "time_left", positive=False))


@dataclass(frozen=True)
class ResetRequest:
    """Start a new episode in ``session`` (agent reset with ``seed``); the next act must be at ``step``."""

    TYPE: ClassVar[str] = "reset"
    session: str
    token: str
    seed: int | None = None
    step: int = 0

    @classmethod
    def parse(cls, obj: Mapping[str, Any]) -> ResetRequest:
        _check_keys(obj, {f.name for f in fields(cls)}, cls.TYPE)
        step = _req_int(obj, "step", minimum=0, optional=True)
        return cls(session=_req_str(obj, "session", max_len=100), token=_token(obj),
                   seed=_req_int(obj, "seed", minimum=0, optional=True), step=0 if step is None else step)


@dataclass(frozen=True)
class CloseRequest:
    """End ``session`` and free its agent."""

    TYPE: ClassVar[str] = "close"
    session: str
    token: str

    @classmethod
    def parse(cls, obj: Mapping[str, Any]) -> CloseRequest:
        _check_keys(obj, {"session", "token"}, cls.TYPE)
        return cls(session=_req_str(obj, "session", max_len=100), token=_token(obj))


@dataclass(frozen=True)
class StatusRequest:
    """Ask the daemon for its id, agent, workers and open sessions."""

    TYPE: ClassVar[str] = "status"

    @classmethod
    def parse(cls, obj: Mapping[str, Any]) -> StatusRequest:
        _check_keys(obj, set(), cls.TYPE)
        return cls()


Request = OpenRequest | ActRequest | ResetRequest | CloseRequest | StatusRequest
_REQUESTS: dict[str, Any] = {c.TYPE: c for c in (OpenRequest, ActRequest, ResetRequest, CloseRequest, StatusRequest)}


# ----------------------------------------------------------------------------------------------------- replies
@dataclass(frozen=True)
class OpenedReply:
    """A session was opened: its id and secret ``token``, the daemon's id, the fluent names, horizon, agent and
    resolved options."""

    TYPE: ClassVar[str] = "opened"
    session: str
    token: str
    planner: str
    instance: str
    state_names: list[str]
    cardinality: list[int]
    action_fluents: list[str]
    horizon: int
    agent: str
    options: dict[str, Any]


@dataclass(frozen=True)
class ActionReply:
    """The decision of one step: the action as fluent -> bool, its flat index, seconds and diagnostics.

    ``diagnostics["fallback"]`` is set when the planner overran its deadline and noop was played instead (by design:
    a late decision is useless to the simulator); a planner that fails gets an ``error`` reply instead.
    """

    TYPE: ClassVar[str] = "action"
    session: str
    step: int
    action: dict[str, bool]
    action_index: int
    decision_seconds: float
    diagnostics: dict[str, Any]


@dataclass(frozen=True)
class OkReply:
    """A reset or close succeeded."""

    TYPE: ClassVar[str] = "ok"
    session: str


@dataclass(frozen=True)
class StatusReply:
    """The daemon's id, default agent, number of workers, open sessions and RDDL compilations so far."""

    TYPE: ClassVar[str] = "status"
    planner: str
    agent: str
    workers: int
    sessions: int
    compiles: int = 0


@dataclass(frozen=True)
class ErrorReply:
    """The request failed; ``message`` names the problem, ``field`` the offending field (if any) and ``reason`` one of
    ``REASONS``."""

    TYPE: ClassVar[str] = "error"
    message: str
    field: str | None = None
    reason: str = "request"


Reply = OpenedReply | ActionReply | OkReply | StatusReply | ErrorReply
_REPLIES: dict[str, Any] = {c.TYPE: c for c in (OpenedReply, ActionReply, OkReply, StatusReply, ErrorReply)}


# ------------------------------------------------------------------------------------------------ (de)coding
def json_safe(value: Any) -> Any:
    """``value`` with numpy scalars/arrays turned into Python values and non-finite floats into ``None``."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [json_safe(v) for v in value]
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer, int)):
        return int(value)
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(float(value)) else None
    return value


def encode(message: Request | Reply) -> bytes:
    """The wire form of ``message``: compact JSON with ``schema`` and ``type`` first."""
    body = {"schema": SCHEMA, "type": message.TYPE, **json_safe(asdict(message))}
    return json.dumps(body, separators=(",", ":"), allow_nan=False).encode()


def _load_object(data: bytes | bytearray | memoryview | str, max_bytes: int) -> dict[str, Any]:
    size = len(data.encode() if isinstance(data, str) else bytes(data))
    if size > max_bytes:
        raise ProtocolError(f"payload of {size} bytes exceeds the limit of {max_bytes} bytes")
    try:
        text = data if isinstance(data, str) else bytes(data).decode("utf-8")
        obj = json.loads(text, parse_constant=_reject_constant)
    except UnicodeDecodeError as exc:
        raise ProtocolError(f"payload is not UTF-8 ({exc.reason} at byte {exc.start})") from None
    except json.JSONDecodeError as exc:
        raise ProtocolError(f"payload is not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}") from None
    except RecursionError:
        raise ProtocolError("payload is nested too deeply") from None
    except ValueError as exc:   # e.g. an integer with too many digits, or a NaN/Infinity constant
        raise ProtocolError(f"payload is not acceptable JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise ProtocolError(f"message must be a JSON object, got {type(obj).__name__}")
    schema = obj.get("schema")
    if schema != SCHEMA or isinstance(schema, bool):
        raise ProtocolError(f"unsupported schema version {_show(schema)}; this daemon speaks schema {SCHEMA}",
                            "schema")
    return obj


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not allowed")


def decode_request(data: bytes | bytearray | memoryview | str, max_bytes: int = DEFAULT_MAX_PAYLOAD) -> Request:
    """Parse and validate one request; raises only ``ProtocolError``."""
    obj = _load_object(data, max_bytes)
    kind = obj.get("type")
    if not isinstance(kind, str) or kind not in _REQUESTS:
        raise ProtocolError(f"unknown message type {_show(kind)}; expected one of {', '.join(_REQUESTS)}", "type")
    return _REQUESTS[kind].parse(obj)


def decode_reply(data: bytes | bytearray | memoryview | str, max_bytes: int = 64 * DEFAULT_MAX_PAYLOAD) -> Reply:
    """Parse one reply from the daemon; raises only ``ProtocolError``."""
    obj = _load_object(data, max_bytes)
    kind = obj.get("type")
    if not isinstance(kind, str) or kind not in _REPLIES:
        raise ProtocolError(f"unknown reply type {_show(kind)}", "type")
    cls = _REPLIES[kind]
    names = {f.name for f in fields(cls)}
    body = {k: v for k, v in obj.items() if k in names}
    try:
        return cls(**body)
    except TypeError as exc:
        raise ProtocolError(f"malformed {kind} reply: {exc}") from None


# ---------------------------------------------------------------------------------------------- state checks
def state_vector(state: Mapping[str, Any] | Sequence[Any], state_names: Sequence[str],
                 cardinality: Sequence[int] | np.ndarray) -> np.ndarray:
    """The int array ``(n,)`` of a wire ``state``; ``ProtocolError`` names unknown/missing fluents and bad values.

    A boolean variable (cardinality 2) needs a JSON boolean in the object form; a multi-valued variable an integer
    in ``0 .. card-1``. The list form gives one integer (or boolean) per variable in ``state_names`` order.
    """
    card = np.asarray(cardinality, dtype=np.int64)
    n = len(state_names)
    if isinstance(state, Mapping):
        index = {name: i for i, name in enumerate(state_names)}
        unknown = [k for k in state if k not in index]
        if unknown:
            raise ProtocolError(f"unknown state fluent(s) {', '.join(map(repr, unknown[:5]))}"
                                + (f" and {len(unknown) - 5} more" if len(unknown) > 5 else ""), "state")
        missing = [name for name in state_names if name not in state]
        if missing:
            raise ProtocolError(f"missing state fluent(s) {', '.join(map(repr, missing[:5]))}"
                                + (f" and {len(missing) - 5} more" if len(missing) > 5 else ""), "state")
        values = [state[name] for name in state_names]
        labels = list(state_names)
    else:
        if len(state) != n:
            raise ProtocolError(f"state list has {len(state)} values, expected {n}", "state")
        values = list(state)
        labels = [f"{name} (position {i})" for i, name in enumerate(state_names)]
    out = np.empty(n, dtype=np.int64)
    for i, value in enumerate(values):
        if isinstance(value, bool):
            if card[i] != 2 and isinstance(state, Mapping):
                raise ProtocolError(f"state fluent {labels[i]} is multi-valued (0..{card[i] - 1}); "
                                    f"got the boolean {value}", f"state.{state_names[i]}")
            out[i] = int(value)
        elif _is_int(value) and (card[i] != 2 or not isinstance(state, Mapping)):
            if not 0 <= value < card[i]:
                raise ProtocolError(f"state value {value} of {labels[i]} is outside 0..{card[i] - 1}",
                                    f"state.{state_names[i]}")
            out[i] = int(value)
        else:
            raise ProtocolError(f"state fluent {labels[i]} must be a boolean, got {_show(value)}",
                                f"state.{state_names[i]}")
    return out


def action_mapping(action_fluents: Sequence[str], row: np.ndarray) -> dict[str, bool]:
    """The action fluent -> bool mapping of one row ``(n_action_fluents,)`` of ``FactoredMDP.actions``."""
    return {name: bool(on) for name, on in zip(action_fluents, row, strict=True)}
