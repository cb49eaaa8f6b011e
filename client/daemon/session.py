"""``PlannerSession``: one planning session on a planner daemon, over Zenoh.

    with PlannerSession(endpoint="tcp/127.0.0.1:7447", instance="sysadmin_inst_mdp__1", agent="vbp") as s:
        s.start_episode(seed=0)
        reply = s.act(0, state, steps_left=s.horizon)        # reply.action: {fluent: bool}

The client opens its own Zenoh session in client mode (connected to ``endpoint``: a daemon or a router), finds
the daemon (``planner_id``, or the least loaded one that ``discover_planners`` reports), opens a planning session
and then sends one request per call, with the session's secret token (which only this object knows). The client
name sent to the daemon is ``<client_name>@<host>:<pid>``: the daemon's per-client quotas count every session of one
process together; a client whose zenoh config names a user sends its requests to ``.../rpc/<user>`` instead
(``peer_identity``), which a daemon with ``identity_from_key`` counts its quotas by. ``PlannerUnavailable`` is raised
when nothing answers within ``timeout`` (no daemon, a daemon that died, a timeout); ``PlannerError`` when the daemon
answers with an error, ``DecisionFailed`` (a ``PlannerError``) when that error is the agent failing on the request.
"""

from __future__ import annotations

import json
import os
import socket
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np

from planner.agents.schedule import decision_fraction
from planner.errors import IPPCError, UsageError
from server import protocol as P
from server.config import DEFAULT_ENDPOINT, KEY_PREFIX, ConfigError, check_identity, rpc_key, zenoh_message


class PlannerUnavailable(IPPCError, RuntimeError):
    """No daemon answered: none is running at the endpoint, it died, or it did not answer in time."""


class PlannerError(IPPCError, RuntimeError):
    """The daemon answered with an error; ``field`` names the offending request field, if any, and ``reason`` is one of
    ``server.protocol.REASONS``."""

    def __init__(self, message: str, field: str | None = None, reason: str = "request") -> None:
        super().__init__(message)
        self.field = field
        self.reason = reason


class DecisionFailed(PlannerError):
    """The agent failed on the request (it raised, or its worker process died): a failed decision, never a noop."""


def client_identity(name: str | None) -> str:
    """The name this process gives the daemon: ``<name>@<host>:<pid>`` (``python`` when ``name`` is None)."""
    return f"{name or 'python'}@{socket.gethostname()}:{os.getpid()}"


@dataclass(frozen=True)
class ActReply:
    """One decision: ``action`` maps every action fluent to a bool; ``action_index`` indexes the flat actions."""

    action: dict[str, bool]
    action_index: int
    decision_seconds: float
    diagnostics: dict[str, Any]


def client_config(endpoint: str, timeout: float, zenoh_config: str | None = None) -> Any:
    """A ``zenoh.Config`` connected to ``endpoint``: client mode, or the mode of the ``zenoh_config`` file.

    The file supplies everything else (TLS, credentials); ``endpoint`` always replaces its connect endpoints.
    ``open()`` waits up to ``timeout`` seconds for the connection; reconnection retries every 0.1-0.5 s.
    """
    import zenoh

    from server.config import apply_defaults

    if zenoh_config:
        try:
            cfg = zenoh.Config.from_file(zenoh_config)
        except zenoh.ZError as exc:
            raise ConfigError(f"zenoh config {zenoh_config}: {zenoh_message(exc)}") from None
    else:
        cfg = zenoh.Config()
        cfg.insert_json5("mode", '"client"')
    apply_defaults(cfg, connect=[endpoint])
    cfg.insert_json5("connect/timeout_ms", str(max(1, int(timeout * 1000))))
    cfg.insert_json5("connect/retry", '{"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 1.5}')
    return cfg


def peer_identity(cfg: Any) -> str | None:
    """The identity this client names in its request keys (``ippc/planner/<id>/rpc/<identity>``, which a daemon
    with ``identity_from_key`` counts its quotas by): ``plugins/ippc/identity`` of its zenoh config, else the user
    name it logs in with (``transport/auth/usrpwd/user``), else none (requests go to ``.../rpc``)."""
    import zenoh

    for key in ("plugins/ippc/identity", "transport/auth/usrpwd/user"):
        try:
            value = json.loads(cfg.get_json(key))
        except zenoh.ZError:                # no plugins/ippc section
            continue
        if value is not None:
            try:
                return check_identity(value)
            except ConfigError as exc:
                raise ConfigError(f"zenoh config {key}: {exc}") from None
    return None


def _open_zenoh(endpoint: str, timeout: float, zenoh_config: str | None) -> tuple[Any, str | None]:
    """A zenoh session connected to ``endpoint`` and the client's ``peer_identity``."""
    import zenoh

    cfg = client_config(endpoint, timeout, zenoh_config)
    identity = peer_identity(cfg)
    try:
        return zenoh.open(cfg), identity
    except zenoh.ZError as exc:
        raise PlannerUnavailable(f"cannot connect to a planner daemon or router at {endpoint} within "
                                 f"{timeout:g} s ({zenoh_message(exc)}); is 'ippc serve' running there?") from None


def _planner_ids(zs: Any, timeout: float) -> list[str]:
    ids = set()
    for reply in zs.liveliness().get(f"{KEY_PREFIX}/*/alive", timeout=timeout):
        if reply.ok is not None:
            parts = str(reply.ok.key_expr).split("/")
            if len(parts) == 4:
                ids.add(parts[2])
    return sorted(ids)


def discover_planners(endpoint: str = DEFAULT_ENDPOINT, timeout: float = 2.0,
                      zenoh_config: str | None = None) -> list[str]:
    """The ids of the planner daemons alive behind ``endpoint`` (their liveliness tokens), sorted."""
    zs, _ = _open_zenoh(endpoint, timeout, zenoh_config)
    try:
        return _planner_ids(zs, timeout)
    finally:
        _close_quietly(zs)


def planner_status(endpoint: str = DEFAULT_ENDPOINT, timeout: float = 2.0,
                   zenoh_config: str | None = None) -> list[dict[str, Any]]:
    """The status of every live daemon behind ``endpoint`` (planner, agent, workers, sessions, compiles), by id.

    A daemon that is alive but does not answer its status request is listed with ``"error"``.
    """
    zs, identity = _open_zenoh(endpoint, timeout, zenoh_config)
    try:
        out: list[dict[str, Any]] = []
        for planner_id in _planner_ids(zs, timeout):
            try:
                reply = _expect(_request(zs, planner_id, P.StatusRequest(), timeout, identity), P.StatusReply,
                                planner_id)
            except (PlannerUnavailable, PlannerError) as exc:
                out.append({"planner": planner_id, "error": str(exc)})
                continue
            out.append({"planner": reply.planner, "agent": reply.agent, "workers": reply.workers,
                        "sessions": reply.sessions, "compiles": reply.compiles})
        return out
    finally:
        _close_quietly(zs)


def _close_quietly(zs: Any) -> None:
    try:
        zs.close()
    except Exception:  # noqa: BLE001 -- closing a session whose peer froze may raise; nothing to do
        pass


def _request(zs: Any, planner_id: str, message: P.Request, timeout: float, identity: str | None = None) -> P.Reply:
    """Send one request (to ``rpc/<identity>`` if given) and decode the one reply; ``PlannerUnavailable`` if none,
    ``PlannerError`` if an error."""
    payload = P.encode(message)
    try:
        replies = list(zs.get(rpc_key(planner_id, identity), payload=payload, timeout=timeout))
    except Exception as exc:  # noqa: BLE001 -- a closed or broken zenoh session
        raise PlannerUnavailable(f"cannot send to planner {planner_id}: {exc}") from None
    for reply in replies:
        if reply.ok is not None:
            try:
                decoded = P.decode_reply(reply.ok.payload.to_bytes())
            except P.ProtocolError as exc:
                raise PlannerError(f"planner {planner_id} sent an unreadable reply: {exc}") from None
            if isinstance(decoded, P.ErrorReply):
                kind = DecisionFailed if decoded.reason == "planner" else PlannerError
                raise kind(f"planner {planner_id}: {decoded.message}", decoded.field, decoded.reason)
            return decoded
        text = reply.err.payload.to_string() if reply.err is not None else "?"
        if text == "Timeout":
            raise PlannerUnavailable(f"planner {planner_id} did not answer {message.TYPE} within {timeout:g} s"
                                     f"{_size_hint(payload)}")
        raise PlannerError(f"planner {planner_id}: {text}")
    raise PlannerUnavailable(f"no answer from planner {planner_id} to {message.TYPE}: the daemon is not running, "
                             f"died or is unreachable{_size_hint(payload)}")


def _size_hint(payload: bytes) -> str:
    """Why a large request may go unanswered (zenoh drops it: ``server.daemon.limit_message_sizes``)."""
    if len(payload) <= P.DEFAULT_MAX_PAYLOAD:
        return ""
    return (f", or it dropped this request of {len(payload)} bytes (requests over 4 times a daemon's "
            "max_payload_bytes, 1 MiB by default, are dropped unanswered)")


_R = TypeVar("_R", P.OpenedReply, P.ActionReply, P.OkReply, P.StatusReply, P.ErrorReply)


def _expect(reply: P.Reply, kind: type[_R], planner_id: str) -> _R:
    """``reply`` if it is a ``kind``; a ``PlannerError`` otherwise (a daemon speaking another dialect)."""
    if not isinstance(reply, kind):
        raise PlannerError(f"planner {planner_id} answered with a {reply.TYPE} reply where {kind.TYPE} was expected")
    return reply


def _choose_planner(zs: Any, ids: list[str], timeout: float, identity: str | None) -> str:
    """The daemon with the fewest open sessions (ties: the smallest id)."""
    loads = []
    for planner_id in ids:
        try:
            status = _expect(_request(zs, planner_id, P.StatusRequest(), timeout, identity), P.StatusReply,
                             planner_id)
        except (PlannerUnavailable, PlannerError):
            continue
        loads.append((status.sessions, planner_id))
    if not loads:
        raise PlannerUnavailable(f"none of the planners {', '.join(ids)} answered within {timeout:g} s")
    return min(loads)[1]


class PlannerSession:
    """A planning session on one daemon; a context manager (``close`` on exit).

    ``state_names``/``action_fluents``/``horizon``/``cardinality`` describe the compiled instance, and
    ``value_names[i]`` names the values of state variable ``i`` as RDDL writes them (``("@north", "@east", ...)``;
    ``()`` for a boolean), or is ``None`` when the daemon is older than value names (see ``require_value_names``);
    ``agent`` and ``options`` are what the daemon resolved. ``step_seconds`` asks for an explicit per-step planning
    budget. ``client_name`` names the program to the daemon (sent as ``<client_name>@<host>:<pid>``).
    """

    def __init__(self, *, endpoint: str = DEFAULT_ENDPOINT, instance: str | None = None,
                 domain_text: str | None = None, instance_text: str | None = None, agent: str | None = "vbp",
                 options: Mapping[str, bool | int | float | str] | None = None, planner_id: str | None = None,
                 timeout: float = 30.0, zenoh_config: str | None = None, step_seconds: float | None = None,
                 seed: int | None = None, client_name: str | None = None) -> None:
        if not timeout > 0:
            raise UsageError(f"timeout must be positive, got {timeout!r}")
        self.endpoint = endpoint
        self.timeout = float(timeout)
        self._zs, self.identity = _open_zenoh(endpoint, self.timeout, zenoh_config)
        self._closed = False
        try:
            if planner_id is None:
                ids = self._wait_for_planners()
                planner_id = ids[0] if len(ids) == 1 else _choose_planner(self._zs, ids, self.timeout,
                                                                           self.identity)
            self.planner_id: str = planner_id
            request = P.OpenRequest(instance=instance, domain_rddl=_utf8(domain_text),
                                    instance_rddl=_utf8(instance_text), agent=agent, options=dict(options or {}),
                                    seed=seed, step_seconds=step_seconds, client=client_identity(client_name),
                                    timeout=self.timeout)
            opened = _expect(self._send(request), P.OpenedReply, planner_id)
        except BaseException:
            _close_quietly(self._zs)
            self._closed = True
            raise
        self.session_id: str = opened.session
        self._token: str = opened.token
        self.instance: str = opened.instance
        self.state_names: tuple[str, ...] = tuple(opened.state_names)
        self.cardinality: tuple[int, ...] = tuple(opened.cardinality)
        self.action_fluents: tuple[str, ...] = tuple(opened.action_fluents)
        self.horizon: int = int(opened.horizon)
        self.agent: str = opened.agent
        self.options: dict[str, Any] = dict(opened.options)
        try:
            self.value_names: tuple[tuple[str, ...], ...] | None = _value_names(opened, planner_id)
            self.schedule: tuple[float, ...] | None = _schedule(opened, planner_id)
        except PlannerError:
            self.close()
            raise

    def require_value_names(self) -> tuple[tuple[str, ...], ...]:
        """``value_names``, or a ``PlannerError`` saying that the daemon is too old to send them."""
        if self.value_names is None:
            raise PlannerError(f"planner {self.planner_id} does not send the value names of state variables (a "
                               "daemon older than value names in its open reply); this task has enum-valued state "
                               "variables: upgrade the daemon", "value_names")
        return self.value_names

    def _wait_for_planners(self) -> list[str]:
        import time

        end = time.monotonic() + self.timeout
        while True:
            ids = _planner_ids(self._zs, min(2.0, self.timeout))
            if ids:
                return ids
            if time.monotonic() >= end:
                raise PlannerUnavailable(f"no planner daemon is alive behind {self.endpoint} "
                                         f"(waited {self.timeout:g} s for a liveliness token)")
            time.sleep(0.1)

    def _send(self, message: P.Request) -> P.Reply:
        if self._closed:
            raise PlannerUnavailable("this PlannerSession is closed")
        return _request(self._zs, self.planner_id, message, self.timeout, self.identity)

    # ------------------------------------------------------------------------------------------------ calls
    def start_episode(self, seed: int | None = None, *, step: int = 0) -> None:
        """Reset the agent with ``seed``; the next ``act`` must be at ``step`` (0, or the step to resume at)."""
        _expect(self._send(P.ResetRequest(self.session_id, self._token, seed, step)), P.OkReply, self.planner_id)

    def act(self, step: int, state: Mapping[str, bool] | Sequence[int] | np.ndarray, steps_left: int,
            time_left: float | None = None) -> ActReply:
        """The daemon's action at ``step`` for ``state`` (fluent -> bool, or one int per state variable).

        ``time_left``: seconds for the ``steps_left`` remaining decisions; the daemon plans for at most
        ``time_left / steps_left`` (less its margin), or with a ``schedule`` the decision's weight's share of it
        (``planner.agents.schedule.decision_fraction``), and this call waits that long plus ``timeout``.
        """
        if isinstance(state, Mapping):
            wire: dict[str, Any] | list[Any] = {k: _plain(v) for k, v in state.items()}
        else:
            wire = [_plain(v) for v in (state.tolist() if isinstance(state, np.ndarray) else state)]
        budget = 0.0 if time_left is None else \
            float(time_left) * decision_fraction(self.schedule, max(1, int(steps_left)))
        request = P.ActRequest(self.session_id, self._token, int(step), wire, int(steps_left),
                               None if time_left is None else float(time_left))
        if self._closed:
            raise PlannerUnavailable("this PlannerSession is closed")
        reply = _expect(_request(self._zs, self.planner_id, request, self.timeout + budget, self.identity),
                        P.ActionReply, self.planner_id)
        return ActReply(reply.action, reply.action_index, reply.decision_seconds, reply.diagnostics)

    def status(self) -> dict[str, Any]:
        """The daemon's status (id, default agent, workers, sessions, compiles)."""
        reply = _expect(self._send(P.StatusRequest()), P.StatusReply, self.planner_id)
        return {"planner": reply.planner, "agent": reply.agent, "workers": reply.workers,
                "sessions": reply.sessions, "compiles": reply.compiles}

    def close(self) -> None:
        """Close the planning session (best effort) and the Zenoh session; idempotent."""
        if self._closed:
            return
        try:
            _request(self._zs, self.planner_id, P.CloseRequest(self.session_id, self._token), min(self.timeout, 2.0),
                     self.identity)
        except (PlannerUnavailable, PlannerError):
            pass
        finally:
            self._closed = True
            _close_quietly(self._zs)

    def __enter__(self) -> PlannerSession:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _value_names(opened: P.OpenedReply, planner_id: str) -> tuple[tuple[str, ...], ...] | None:
    """The checked ``value_names`` of an open reply: one list per state variable, of strings, empty or one per value;
    ``None`` if the daemon sent none."""
    names = opened.value_names
    if names is None:
        return None
    ok = isinstance(names, list) and len(names) == len(opened.state_names) and all(
        isinstance(values, list) and all(isinstance(v, str) for v in values) and len(values) in (0, card)
        for values, card in zip(names, opened.cardinality, strict=False))
    if not ok:
        raise PlannerError(f"planner {planner_id} sent malformed value_names in its open reply: one list of value "
                           "names (or an empty one) per state variable expected", "value_names")
    return tuple(tuple(values) for values in names)


def _schedule(opened: P.OpenedReply, planner_id: str) -> tuple[float, ...] | None:
    """The checked ``schedule`` of an open reply: one positive weight per step of the horizon; ``None`` (even) if the
    daemon sent none."""
    weights = opened.schedule
    if weights is None:
        return None
    ok = isinstance(weights, list) and len(weights) == opened.horizon and all(
        isinstance(w, (int, float)) and not isinstance(w, bool) and 0 < w < float("inf") for w in weights)
    if not ok:
        raise PlannerError(f"planner {planner_id} sent a malformed schedule in its open reply: one positive weight "
                           "per step of the horizon expected", "schedule")
    return tuple(float(w) for w in weights)


def _utf8(text: str | None) -> bytes | None:
    """``text`` as the UTF-8 bytes the daemon receives (``surrogatepass``: a text that is not valid Unicode reaches
    the daemon, which names its first bad byte)."""
    return None if text is None else text.encode("utf-8", "surrogatepass")


def _plain(value: Any) -> Any:
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    return value
