"""The competition bridge: plays a whole rddlsim (or pyRDDLGym ``RDDLSimServer``) session with a ``Decider``.

The bridge knows nothing about planning. ``play_session`` connects, sends the session request, hands the
``SessionInfo`` (with the task text when the server sends it) to a ``make_player`` callback, then plays every round:
each ``turn`` becomes a call ``decide(state, steps_left, time_left)`` whose answer (the true action fluents) is
validated and sent back. It checks the sequence (turn numbers, round numbers), adds up the immediate rewards to check
the server's round rewards, and stops with an ``RDDLSimError`` subclass naming what happened and where: a malformed
message, a server error message, an early round-end, a disconnect or a timeout. The rounds finished before the error
are attached to the exception as ``partial``.

The server's time limit is not an error: when a round ends with no session time left, the next message may be
``session-end`` (rddlsim ends the session there, possibly in the middle of a round). The session then ends normally
with the server's total, and the result says which rounds the limit cut short and which it left unplayed.

Steps left: rddlsim plays ``horizon`` turns per round; pyRDDLGym's server plays ``horizon - 1`` (recognised by its
``round-init``), and also reports a constant ``time-left`` of 1000 ms, which is then passed on as unknown (None).
"""

from __future__ import annotations

import functools
import math
import socket
import time
import types
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any, TextIO

from client.rddlsim.protocol import (
    ActionError,
    Channel,
    ConnectError,
    DeciderError,
    EarlyRoundEnd,
    ProtocolError,
    RDDLSimError,
    ReplyTimeout,
    RoundEnd,
    RoundInit,
    ServerClosed,
    SessionEnd,
    SessionInit,
    TaskText,
    Transcript,
    Turn,
    actions_message,
    parse_server_message,
    round_request,
    session_request,
    split_ground_name,
)
from planner.errors import UsageError

# A turn's state: ground state fluent -> its value, a bool, or for an enum- or object-valued fluent the value's name
# as rddlsim writes it (``@high``, ``c1``).
State = dict[str, bool | str]
# (state, decisions left in the round, seconds left (rddlsim: for the whole session) or None)
# -> action fluent -> value; the fluents mapped to True are sent, the others keep their default (false for every
# IPPC 2011 action fluent).
Decider = Callable[[State, int, float | None], dict[str, bool]]
# (round number from 1, turn number from 1, state, true action fluents sent)
TurnHook = Callable[[int, int, State, list[str]], None]
IPPC_HORIZON = 40  # decisions per round when the player does not know the task's horizon
_BOOLEANS = {"true": True, "false": False}


@dataclass(frozen=True)
class SessionInfo:
    """What ``session-init`` told us. ``task`` is None when the server sent no task (the IPPC 2011 server).
    ``connected_at``: ``time.monotonic()`` when the connection was made (rddlsim counts the session's time from its
    accept), None where unknown."""

    instance: str
    session_id: int | None
    num_rounds: int
    time_allowed_ms: float | None
    task: TaskText | None
    connected_at: float | None = None


@dataclass
class Player:
    """A decider plus what the bridge needs to validate its answers.

    ``state_fluents``: the ground state fluents the task has (a sent fluent outside it is an error; one the server
    omits takes ``state_defaults[name]``, and is an error if that default is unknown); ``state_values[name]``: the
    values an enum- or object-valued fluent may take, as rddlsim writes them (its value then stays that string; any
    other fluent's must be ``true`` or ``false``). ``action_fluents`` and
    ``max_nondef_actions`` validate the decider's answers before they are sent. ``horizon``: decisions per round.
    ``start_round(round_num, rounds_left)`` is called before each round, ``close()`` after the session;
    ``summary()`` describes its time use (per-step budgets, decision times, time left) in one line, and
    ``round_summary()`` that of the round played last.
    """

    decide: Decider
    horizon: int | None = None
    state_fluents: frozenset[str] | None = None
    state_defaults: Mapping[str, bool] = field(default_factory=dict)
    state_values: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    action_fluents: frozenset[str] | None = None
    max_nondef_actions: int | None = None
    start_round: Callable[[int, int], None] = lambda round_num, rounds_left: None
    close: Callable[[], None] = lambda: None
    summary: Callable[[], str] = lambda: ""
    round_summary: Callable[[], str] = lambda: ""


@dataclass(frozen=True)
class RoundResult:
    """One played round. ``reward`` is the server's ``round-reward`` (``reward_text`` as it was written);
    ``reward_sum`` adds the immediate rewards the server sent (turns 2.. and the round-end), None if it sent none;
    ``cut``: the session time ran out before the round's last turn."""

    round_num: int
    reward: float
    turns: int
    turns_used: int | None
    reward_sum: float | None
    decision_seconds: float
    time_left_ms: float | None = None
    reward_text: str = ""
    cut: bool = False

    @property
    def out_of_time(self) -> bool:
        """The round ended with no session time left (``time-left <= 0`` in round-end)."""
        return self.time_left_ms is not None and self.time_left_ms <= 0

    @property
    def consistent(self) -> bool:
        """The immediate rewards add up to the round reward (always true when the server sent none)."""
        return self.reward_sum is None or _close(self.reward_sum, self.reward)


@dataclass
class SessionResult:
    """A session: ``total_reward`` is the server's ``session-end`` total (None until it arrives), ``total_text`` as
    the server wrote it."""

    instance: str
    client_name: str
    framing: str | None = None
    info: SessionInfo | None = None
    rounds: list[RoundResult] = field(default_factory=list)
    total_reward: float | None = None
    total_text: str = ""

    @property
    def round_total(self) -> float:
        return float(sum(r.reward for r in self.rounds))

    @property
    def cut_rounds(self) -> list[int]:
        """The rounds the session time limit ended before their last turn."""
        return [r.round_num for r in self.rounds if r.cut]

    @property
    def unplayed_rounds(self) -> list[int]:
        """The rounds of the session that were never started (the server ended the session first)."""
        return list(range(len(self.rounds) + 1, self.info.num_rounds + 1)) if self.info else []

    @property
    def time_limited(self) -> bool:
        """The server's time limit ended the session before all its rounds were played in full."""
        return self.total_reward is not None and bool(self.cut_rounds or self.unplayed_rounds)

    @property
    def total_consistent(self) -> bool:
        """The server's total equals the sum of its round rewards (true until the total arrives)."""
        return self.total_reward is None or _close(self.total_reward, self.round_total)

    @property
    def consistent(self) -> bool:
        """Every round adds up, and the server's total equals the sum of its round rewards."""
        return all(r.consistent for r in self.rounds) and self.total_consistent


def _close(a: float, b: float) -> bool:
    return math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-6)


def connect(host: str, port: int, timeout: float) -> socket.socket:
    """Connect, retrying refused connections until ``timeout`` seconds have passed (a server may still be starting)."""
    deadline = time.monotonic() + timeout
    delay = 0.05
    while True:
        remaining = deadline - time.monotonic()
        try:
            return socket.create_connection((host, port), timeout=max(0.05, remaining))
        except (ConnectionRefusedError, TimeoutError) as exc:
            if time.monotonic() + delay >= deadline:
                raise ConnectError(f"cannot connect to {host}:{port} within {timeout:g} s: {exc}") from None
            time.sleep(delay)
            delay = min(0.5, delay * 2)
        except OSError as exc:
            raise ConnectError(f"cannot connect to {host}:{port}: {exc}") from None


def parse_address(text: str, what: str = "server address", any_port: bool = False) -> tuple[str, int]:
    """``HOST:PORT`` -> (host, port); ``UsageError`` naming ``what`` and the problem otherwise. ``any_port``
    allows port 0 (an address to listen on: any free port)."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not (0 if any_port else 1) <= int(port) < 65536:
        raise UsageError(f"{what} {text!r} is not HOST:PORT (e.g. 127.0.0.1:2323)")
    return host.strip("[]"), int(port)


def _state_dict(turn: Turn, player: Player, where: str, dialect: str = "rddlsim") -> State:
    """The state of a turn (booleans, and value names of the player's enum-valued fluents), with omitted fluents at
    their defaults (``ProtocolError`` for anything else). rddlsim writes an enum value with its ``@`` (``@north``);
    pyRDDLGym's server without it (``north``), which the ``pyrddlgym`` dialect reads as the ``@`` value."""
    if not turn.observed:
        raise ProtocolError("the turn carries no observations (a POMDP task); the bridge plays fully observed MDPs",
                            where)
    state: State = {}
    unmarked: Mapping[str, str] = _unmarked_names(player.state_fluents) if dialect == "pyrddlgym" else {}
    for name, raw in turn.fluents.items():
        name = unmarked.get(name, name)
        values = player.state_values.get(name)
        if values:
            if dialect == "pyrddlgym" and not raw.startswith("@") and f"@{raw}" in values:
                raw = f"@{raw}"
            if raw not in values:
                raise ProtocolError(f"state fluent {name} has the value {raw!r}, not one of {', '.join(values)}",
                                    where)
            state[name] = raw
            continue
        value = _BOOLEANS.get(raw.lower())
        if value is None:
            raise ProtocolError(f"state fluent {name} has the value {raw!r}; only boolean fluents are supported",
                                where)
        state[name] = value
    if player.state_fluents is not None:
        unknown = sorted(set(state) - player.state_fluents)
        if unknown:
            raise ProtocolError(f"the server sent state fluent(s) the task does not have: {', '.join(unknown[:5])}",
                                where)
        for name in sorted(player.state_fluents - set(state)):
            if name not in player.state_defaults:
                raise ProtocolError(f"the server omitted state fluent {name} and its default is unknown", where)
            state[name] = bool(player.state_defaults[name])
    return state


@functools.lru_cache(maxsize=8)
def _unmarked_names(names: frozenset[str] | None) -> Mapping[str, str]:
    """pyRDDLGym's server writes enum arguments without their ``@`` (``seen(left)`` for ``seen(@left)``): each of
    ``names`` that has an enum argument, by its name with every ``@`` dropped (names that would collide are left
    out, so nothing is guessed). Cached: a round asks it on every turn for the same task's fluents."""
    by_unmarked: dict[str, list[str]] = {}
    for name in names or ():
        if "@" in name:
            by_unmarked.setdefault(name.replace("@", ""), []).append(name)
    return types.MappingProxyType({key: found[0] for key, found in by_unmarked.items()
                                   if len(found) == 1 and key not in (names or ())})


def _true_actions(answer: object, player: Player, where: str) -> list[str]:
    """The true action fluents of a decider's answer, validated; ``ActionError`` otherwise."""
    if not isinstance(answer, Mapping):
        raise ActionError(f"the decider returned {type(answer).__name__}, not a dict of action fluent -> bool", where)
    true: list[str] = []
    for name, value in answer.items():
        if not isinstance(value, bool):
            raise ActionError(f"the decider set action {name!r} to {value!r}, not a bool", where)
        split_ground_name(name)
        if player.action_fluents is not None and name not in player.action_fluents:
            raise ActionError(f"the decider chose {name!r}, which is not an action fluent of the task "
                              "(the server would silently ignore it)", where)
        if value:
            true.append(name)
    if player.max_nondef_actions is not None and len(true) > player.max_nondef_actions:
        raise ActionError(f"the decider set {len(true)} action fluents true ({', '.join(sorted(true))}); the task "
                          f"allows {player.max_nondef_actions} (the server would end the round)", where)
    return sorted(true)


def _guarded(what: str, where: str, call: Callable[..., Any], *args: Any) -> Any:
    """``call(*args)``, with any exception other than an ``RDDLSimError`` reported as a ``DeciderError``."""
    try:
        return call(*args)
    except RDDLSimError:
        raise
    except Exception as exc:
        raise DeciderError(f"{what} failed: {type(exc).__name__}: {exc}", where) from exc


class _Session:
    """The state of one session in flight (one instance per ``play_session`` call)."""

    def __init__(self, channel: Channel, result: SessionResult, reply_timeout: float) -> None:
        self.channel = channel
        self.result = result
        self.reply_timeout = reply_timeout

    def receive(self, where: str) -> object:
        return parse_server_message(self.channel.receive(self.reply_timeout, where), where)

    def expect(self, message: object, kinds: tuple[type, ...], where: str) -> None:
        if not isinstance(message, kinds):
            expected = " or ".join(_TAGS[k] for k in kinds)
            raise ProtocolError(f"the server sent <{_TAGS[type(message)]}> where {expected} was expected", where)

    def play_round(self, round_num: int, player: Player, on_turn: TurnHook | None) -> None:
        rounds_left = self.result.info.num_rounds - round_num if self.result.info else 0
        _guarded("starting the round", f"round {round_num}", player.start_round, round_num, rounds_left)
        self.channel.send(round_request(), f"round {round_num}, round-request")
        where = f"round {round_num}, waiting for round-init"
        init = self.receive(where)
        self.expect(init, (RoundInit,), where)
        assert isinstance(init, RoundInit)
        if init.round_num != round_num:
            raise ProtocolError(f"round-init is numbered {init.round_num}, expected {round_num}", where)
        decisions = player.horizon or IPPC_HORIZON
        if init.dialect == "pyrddlgym":
            decisions -= 1
        actions_sent = 0
        rewards: list[float] = []
        rewards_complete = True
        seconds = 0.0
        while True:
            where = f"round {round_num}, waiting for turn {actions_sent + 1} or round-end"
            message = self.receive(where)
            self.expect(message, (Turn, RoundEnd), where)
            if isinstance(message, RoundEnd):
                break
            assert isinstance(message, Turn)
            where = f"round {round_num}, turn {message.turn_num}"
            if message.turn_num != actions_sent + 1:
                raise ProtocolError(f"turn {message.turn_num} arrived, expected turn {actions_sent + 1}", where)
            if actions_sent > 0:
                if message.immediate_reward is None:
                    rewards_complete = False
                else:
                    rewards.append(message.immediate_reward)
            state = _state_dict(message, player, where, init.dialect)
            steps_left = max(1, decisions - actions_sent)
            time_left = None if init.dialect == "pyrddlgym" or message.time_left_ms is None \
                else message.time_left_ms / 1000.0
            start = time.perf_counter()
            answer = _guarded("the decider", where, player.decide, state, steps_left, time_left)
            seconds += time.perf_counter() - start
            true = _true_actions(answer, player, where)
            if on_turn is not None:
                on_turn(round_num, message.turn_num, state, true)
            # pyRDDLGym's server names enum arguments without their '@' (slew(east)), rddlsim with it
            wire = [name.replace("@", "") for name in true] if init.dialect == "pyrddlgym" else true
            self.channel.send(actions_message(wire), where)
            actions_sent += 1
        end = message
        assert isinstance(end, RoundEnd)
        where = f"round {round_num}, round-end"
        numbered = round_num - 1 if init.dialect == "rddlsim" else round_num  # rddlsim counts round-end from 0
        if end.round_num is not None and end.round_num != numbered:
            raise ProtocolError(f"round-end is numbered {end.round_num}, expected {numbered} ({init.dialect} "
                                f"numbers round-end from {numbered - round_num + 1})", where)
        if actions_sent > 0 and end.immediate_reward is not None:
            rewards.append(end.immediate_reward)
        elif actions_sent > 0:
            rewards_complete = False
        reward_sum = float(sum(rewards)) if rewards_complete and actions_sent > 0 and rewards else None
        known = decisions if player.horizon else None
        outcome = RoundResult(round_num, end.round_reward, actions_sent, end.turns_used, reward_sum, seconds,
                              end.time_left_ms, end.round_reward_text)
        outcome = replace(outcome, cut=outcome.out_of_time and (known is None or actions_sent < known))
        self.result.rounds.append(outcome)
        self._check_round_end(end, outcome, known, where)

    def _check_round_end(self, end: RoundEnd, outcome: RoundResult, decisions: int | None, where: str) -> None:
        """``EarlyRoundEnd`` if the round was cut short by anything but the session time limit (a rejected action,
        or a round-end before the horizon with time left). A round the time limit cut (``outcome.cut``) is checked
        by ``play_session``: the server must then end the session."""
        used = end.turns_used
        if used is not None and used < outcome.turns:
            raise EarlyRoundEnd(f"round {outcome.round_num} ended early: the server applied {used} of the "
                                f"{outcome.turns} actions sent (round-reward {end.round_reward_text}); it rejected "
                                "the last action (an illegal action ends the round)", where)
        if not outcome.cut and decisions is not None and outcome.turns < decisions:
            raise EarlyRoundEnd(f"round {outcome.round_num} ended early after {outcome.turns} of {decisions} turns "
                                f"(round-reward {end.round_reward_text}, turns-used {used})", where)

    def end_by_time_limit(self, after: RoundResult, probe_seconds: float) -> bool:
        """After a round that ended with no session time left: True if the server then ended the session (its
        ``session-end`` is recorded), False if it waits for another round (it does not enforce its limit)."""
        where = f"after round {after.round_num}"
        try:
            message = parse_server_message(self.channel.receive(probe_seconds, where), where)
        except ReplyTimeout:
            if after.cut:
                raise EarlyRoundEnd(f"round {after.round_num} ended after {after.turns} turns with time-left "
                                    f"{after.time_left_ms:g} ms: the session time budget is exhausted, but the "
                                    f"server did not end the session within {probe_seconds:g} s", where) from None
            return False
        self.expect(message, (SessionEnd,), where)
        assert isinstance(message, SessionEnd)
        self.result.total_reward, self.result.total_text = message.total_reward, message.total_reward_text
        return True


_TAGS: dict[type, str] = {SessionInit: "session-init", RoundInit: "round-init", Turn: "turn", RoundEnd: "round-end",
                          SessionEnd: "session-end"}


def play_session(address: tuple[str, int], instance: str, make_player: Callable[[SessionInfo], Player], *,
                 client_name: str = "ippc", framing: str = "nul", connect_timeout: float = 10.0,
                 reply_timeout: float = 60.0, probe_seconds: float = 1.0,
                 on_turn: TurnHook | None = None, on_round: Callable[[RoundResult], None] | None = None,
                 transcript: TextIO | None = None) -> SessionResult:
    """Play one whole competition session on ``instance`` and return its result.

    ``make_player(info)`` is called once after ``session-init`` (it may compile the task). ``on_turn(round, turn,
    state, true_actions)`` and ``on_round(result)`` observe the session; every message is written to ``transcript``
    (a text stream) in the format of the recorded sessions, if given. Raises an ``RDDLSimError`` subclass (with
    ``partial`` set to the result so far) if the session cannot be completed.
    """
    result = SessionResult(instance=instance, client_name=client_name)
    host, port = address
    player: Player | None = None
    try:
        with connect(host, port, connect_timeout) as sock:
            connected_at = time.monotonic()
            channel = Channel(sock, framing, probe_seconds=probe_seconds,
                              transcript=None if transcript is None else Transcript(transcript))
            session = _Session(channel, result, reply_timeout)
            channel.send(session_request(instance, client_name), "session-request")
            where = "waiting for session-init"
            try:
                init = session.receive(where)
            except ServerClosed as exc:
                raise ServerClosed(f"{exc}; rddlsim closes the connection without a reply when it does not know the "
                                   f"instance {instance!r} or the request is malformed", exc.where) from None
            session.expect(init, (SessionInit,), where)
            assert isinstance(init, SessionInit)
            result.framing = channel.framing
            result.info = SessionInfo(instance, init.session_id, init.num_rounds, init.time_allowed_ms, init.task,
                                      connected_at)
            player = _guarded("setting up the player", "after session-init", make_player, result.info)
            for round_num in range(1, init.num_rounds + 1):
                session.play_round(round_num, player, on_turn)
                last = result.rounds[-1]
                if on_round is not None:
                    on_round(last)
                if last.out_of_time and round_num < init.num_rounds \
                        and session.end_by_time_limit(last, min(reply_timeout, 2.0)):
                    break
            if result.total_reward is None:
                where = "waiting for session-end"
                end = session.receive(where)
                session.expect(end, (SessionEnd,), where)
                assert isinstance(end, SessionEnd)
                result.total_reward, result.total_text = end.total_reward, end.total_reward_text
    except RDDLSimError as exc:
        exc.partial = result
        raise
    finally:
        if player is not None:
            player.close()
    return result
