"""The planner daemon's wire protocol: versioned JSON messages, their validation and typed dataclasses.

Every message is one UTF-8 JSON object with ``"schema": 2`` and a ``"type"``. Requests (client -> daemon):

* ``open``   -- ``instance`` (a shipped competition name) or RDDL texts (below), optional ``agent``, ``options``
  (name -> bool/int/float/str), ``seed`` (episode seed), ``step_seconds`` (per-step budget), ``client`` (the
  client's name: per-client quotas and the logs; one program should send one name) and ``timeout`` (seconds the
  client waits for the reply: the daemon abandons the open, and cancels its compilation, after that). Reply:
  ``opened``, whose ``token`` is the session's secret and whose ``value_names`` give, per state variable, the names
  of its values as RDDL writes them (``["@north", "@east", ...]``; ``[]`` for a boolean or a variable without
  names). Daemons older than ``value_names`` omit it: a client reads that as ``None`` (unknown), never as booleans.
* ``act``    -- ``session``, ``token``, ``step`` (0-based, strictly consecutive), ``state``, ``steps_left`` (>= 1) and
  optional ``time_left`` (seconds available for the ``steps_left`` remaining decisions; the daemon plans for this
  one's share: ``1 / steps_left`` of it, or its weight's by the open reply's ``schedule``). ``state`` is either an
  object ``{fluent: bool}`` naming every state fluent exactly once (an integer value is accepted only for a
  multi-valued variable), or a list of one integer value per state variable in ``state_names`` order (an enum
  value as its index in the open reply's ``value_names``: the form for enum tasks, since a two-valued enum takes a
  boolean in the object form). Reply: ``action``.
* ``reset``  -- ``session``, ``token``, optional ``seed`` and ``step`` (the first step of the new episode, 0 unless
  resuming an episode after a daemon restart). Reply: ``ok``.
* ``close``  -- ``session``, ``token``. Reply: ``ok``.
* ``status`` -- no fields. Reply: ``status``.

RDDL texts travel after the JSON object: the payload is the JSON object, one NUL byte, then the domain's and the
instance's UTF-8 bytes, whose lengths the object gives in ``domain_size`` and ``instance_size``. The daemon decodes
only the JSON object (at most ``max_json_bytes``, checked before decoding) and hands the RDDL bytes, undecoded, to its
compiler process, so a large text costs the daemon's request thread a copy, not a parse. (The texts may also be JSON
strings ``domain_text`` and ``instance_text`` in the object, as long as the object stays within ``max_json_bytes``;
daemons older than this form answer an open with RDDL after the object with "payload is not valid JSON".)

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
DEFAULT_MAX_JSON = 64 * 1024          # the JSON object of a request: decoded on the daemon's request thread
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
    """Open a planning session on an instance (by name, or by RDDL texts as UTF-8 bytes, undecoded) with an agent and
    its options."""

    TYPE: ClassVar[str] = "open"
    instance: str | None = None
    domain_rddl: bytes | None = None
    instance_rddl: bytes | None = None
    agent: str | None = None
    options: dict[str, bool | int | float | str] = field(default_factory=dict)
    seed: int | None = None
    step_seconds: float | None = None
    client: str | None = None
    timeout: float | None = None

    @classmethod
    def parse(cls, obj: Mapping[str, Any], rddl: memoryview | None = None) -> OpenRequest:
        """The request of JSON object ``obj``; ``rddl``: the bytes after it (``None``: the payload had none)."""
        _check_keys(obj, {f.name for f in fields(cls)} - {"domain_rddl", "instance_rddl"}
                    | {"domain_text", "instance_text", "domain_size", "instance_size"}, cls.TYPE)
        instance = _req_str(obj, "instance", optional=True, max_len=200)
        texts = _rddl_texts(obj, rddl)
        if instance is None and texts is None:
            raise ProtocolError("open needs 'instance' (a name) or the domain's and the instance's RDDL", "instance")
        if instance is not None and texts is not None:
            raise ProtocolError("open takes 'instance' or RDDL texts, not both", "instance")
        domain_rddl, instance_rddl = texts or (None, None)
        return cls(instance=instance, domain_rddl=domain_rddl, instance_rddl=instance_rddl,
                   agent=_req_str(obj, "agent", optional=True, max_len=100), options=_options(obj),
                   seed=_req_int(obj, "seed", minimum=0, optional=True),
                   step_seconds=_req_seconds(obj, "step_seconds", positive=True),
                   client=_req_str(obj, "client", optional=True, max_len=200),
                   timeout=_req_seconds(obj, "timeout", positive=True))


def _rddl_texts(obj: Mapping[str, Any], rddl: memoryview | None) -> tuple[bytes, bytes] | None:
    """The (domain, instance) RDDL bytes of an open request: after the JSON object (``domain_size``,
    ``instance_size``) or as JSON strings (``domain_text``, ``instance_text``); ``None`` if it has none."""
    as_json = [name for name in ("domain_text", "instance_text") if obj.get(name) is not None]
    sizes = [name for name in ("domain_size", "instance_size") if obj.get(name) is not None]
    if as_json and (sizes or rddl is not None):
        raise ProtocolError("open takes the RDDL texts as JSON strings or after the JSON object, not both",
                            as_json[0])
    if as_json:
        if len(as_json) < 2:
            missing = ({"domain_text", "instance_text"} - set(as_json)).pop()
            raise ProtocolError(f"open with RDDL texts needs both 'domain_text' and 'instance_text' ({missing!r} "
                                "is missing)", missing)
        domain, inst = (_req_str(obj, name) for name in ("domain_text", "instance_text"))
        return domain.encode("utf-8", "surrogatepass"), inst.encode("utf-8", "surrogatepass")
    if rddl is None and not sizes:
        return None
    if rddl is None:
        raise ProtocolError(f"field {sizes[0]!r} announces RDDL bytes, but nothing follows the JSON object", sizes[0])
    domain_size = _req_int(obj, "domain_size", minimum=0)
    instance_size = _req_int(obj, "instance_size", minimum=0)
    if domain_size + instance_size != len(rddl):
        raise ProtocolError(f"{len(rddl)} bytes of RDDL follow the JSON object, but domain_size + instance_size is "
                            f"{domain_size + instance_size}", "instance_size")
    return bytes(rddl[:domain_size]), bytes(rddl[domain_size:])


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
    resolved options. ``value_names[i]``: the value names of state variable ``i`` (``[]`` for a boolean); ``None``
    from a daemon older than the field (clients ignore fields they do not know, so older clients ignore it).
    ``schedule``: the agent's time schedule (``planner.agents.schedule``: H weights, ``schedule[k - 1]`` for the
    decision with ``k`` steps left), by which the daemon shares an act's ``time_left`` over the steps left; ``None``
    when it shares it evenly (and from daemons older than the field)."""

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
    value_names: list[list[str]] | None = None
    schedule: list[float] | None = None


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
    """The wire form of ``message``: compact JSON with ``schema`` and ``type`` first (an open request's RDDL bytes
    after it, behind a NUL byte)."""
    rddl = b""
    body = asdict(message)
    if isinstance(message, OpenRequest):
        domain, inst = body.pop("domain_rddl"), body.pop("instance_rddl")
        if domain is not None and inst is not None:
            body.update(domain_size=len(domain), instance_size=len(inst))
            rddl = b"\0" + domain + inst
    body = {"schema": SCHEMA, "type": message.TYPE, **json_safe(body)}
    return json.dumps(body, separators=(",", ":"), allow_nan=False).encode() + rddl


def _load_object(data: bytes, max_bytes: int) -> dict[str, Any]:
    if len(data) > max_bytes:
        raise ProtocolError(f"payload of {len(data)} bytes exceeds the limit of {max_bytes} bytes")
    try:
        obj = json.loads(data.decode("utf-8"), parse_constant=_reject_constant)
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


def _as_bytes(data: bytes | bytearray | memoryview | str) -> bytes:
    return data.encode("utf-8", "surrogatepass") if isinstance(data, str) else bytes(data)


def decode_request(data: bytes | bytearray | memoryview | str, max_bytes: int = DEFAULT_MAX_PAYLOAD,
                   max_json_bytes: int = DEFAULT_MAX_JSON) -> Request:
    """Parse and validate one request; raises only ``ProtocolError``. Sizes are checked before anything is decoded:
    the payload against ``max_bytes``, its JSON object (up to the first NUL byte, if any) against
    ``max_json_bytes``; the bytes after the NUL (an open request's RDDL) are not decoded here."""
    data = _as_bytes(data)
    if len(data) > max_bytes:
        raise ProtocolError(f"payload of {len(data)} bytes exceeds the limit of {max_bytes} bytes")
    end = data.find(b"\0", 0, max_json_bytes + 1)
    if end < 0 and len(data) > max_json_bytes:
        raise ProtocolError(f"the JSON object of the request is over {max_json_bytes} bytes (max_json_bytes): "
                            "send RDDL texts after it (domain_size, instance_size), not as JSON strings")
    header, rddl = (data, None) if end < 0 else (data[:end], memoryview(data)[end + 1:])     # the RDDL: not copied
    obj = _load_object(header, max_bytes)
    kind = obj.get("type")
    if not isinstance(kind, str) or kind not in _REQUESTS:
        raise ProtocolError(f"unknown message type {_show(kind)}; expected one of {', '.join(_REQUESTS)}", "type")
    if kind == OpenRequest.TYPE:
        return OpenRequest.parse(obj, rddl)
    if rddl is not None:
        raise ProtocolError(f"a {kind} request has nothing after its JSON object (a NUL byte ends it)")
    return _REQUESTS[kind].parse(obj)


def decode_reply(data: bytes | bytearray | memoryview | str, max_bytes: int = 64 * DEFAULT_MAX_PAYLOAD) -> Reply:
    """Parse one reply from the daemon; raises only ``ProtocolError``."""
    obj = _load_object(_as_bytes(data), max_bytes)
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
