"""``ippc host``: the server side of the rddlsim competition protocol, on our simulator and into our store.

``HostServer`` accepts connections on a TCP address and plays each in its own thread (``HostSession``), so clients
do not wait for each other, and any of them failing ends only its own session. A session runs as rddlsim's
``rddl.competition.Server`` runs one (read in its source, checked against the recordings in
``tests/client/rddlsim/fixtures``):

* ``session-request`` -> ``session-init`` (the base64 task, the session id: a connection counter from 1, the rounds,
  ``time-allowed`` in ms). An unknown instance, a request without a problem or client name, or one that is not XML
  closes the connection without a reply, as rddlsim does; so does ``input-language`` other than ``rddl``.
* Per round: ``round-request`` -> ``round-init`` (round-num from 1, round-left, time-left) and turn 1; each
  ``actions`` is applied and answered by the next turn, whose ``immediate-reward`` is R(s_t, a_t) of the step just
  played (turn 1 carries 0.0); after the horizon's last action comes ``round-end`` (round-num from 0, the round
  reward, turns-used: the actions applied, time-left, the last step's reward) instead of a turn.
* After the last round, ``session-end`` (instance, total reward, rounds-used, client name, session id, time-left),
  then the connection is closed. ``resource-request`` is answered with ``resource-notification`` wherever the
  session waits for the client.
* Time: ``time-left`` is the session's time limit minus the time since the connection was accepted (ms). As in
  rddlsim it is checked after each step: once it is used up the round ends there (its ``round-end`` comes early,
  with the turns used) and ``session-end`` follows at once. A client silent for longer than its time left plus
  ``grace`` seconds loses its session (rddlsim would wait for ever).
* An illegal action (more non-default actions than ``max-nondef-actions``, or one the state-action constraints
  forbid, in the current state for those that read it) is not applied and ends the round at once, as in rddlsim:
  ``round-end`` carries the reward of the steps before it and their number as turns-used; the session goes on with
  the next round. An action on objects the
  fluent does not take is ignored, as rddlsim ignores it; an action fluent the task does not have ends the session
  (rddlsim fails on it the same way), and so does an enum value (``slew(@up)``) the argument cannot take.
* Enum-valued state fluents are sent by their value's name as rddlsim writes it (``<fluent-value>@east``), and enum
  arguments of action fluents are read by theirs (``<action-arg>@east``).
* Malformed XML, a message out of sequence, or a client that vanishes end that session only, logged with what
  happened and where; its finished rounds are stored and the round in flight is not.

Every round is stored (``client.rddlsim.host_store``) before its ``round-end`` is sent: a full round as an ``ok``
episode, a round an illegal action or the time limit cut short as a ``cut`` one holding the steps it played, the
reason, the step it was cut at and, as its total, the reward of those steps -- what rddlsim's round-end reports and
adds to the session's total (``rddl.competition.Server``: both cases leave the turn loop with ``break`` and then add
the round's accumulated reward). The leaderboard counts a cut round at that total, as IPPC did, and says so.
"""

from __future__ import annotations

import logging
import queue
import socket
import sqlite3
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from client.rddlsim import host_messages as msg
from client.rddlsim.host_store import HostStore, Reservation
from client.rddlsim.protocol import Channel, ProtocolError, RDDLSimError
from client.results.episodes import episode_return
from client.results.store import EpisodeRecord, StepRecord, Store, StoreError
from planner.simulator import Simulator

if TYPE_CHECKING:
    import xml.etree.ElementTree as ET

    from client.rddlsim.hosted import HostedInstance

LOG = logging.getLogger("ippc.host")
IPPC_SECONDS_PER_ROUND = 36.0  # IPPC: 18 minutes for 30 rounds
REQUEST_TIMEOUT = 60.0  # seconds a new connection may take to send its session request


def default_time_limit(rounds: int) -> float:
    """The IPPC session time limit for ``rounds`` rounds: 18 minutes for 30, in proportion otherwise (seconds)."""
    return IPPC_SECONDS_PER_ROUND * rounds


@dataclass(frozen=True)
class HostEvent:
    """What a session reports on ``HostServer.events``: ``kind`` is ``session-open``, ``round-stored``,
    ``session-end`` (all rounds played, or the time limit) or ``session-error`` (``detail`` says what happened)."""

    kind: str
    session_id: int
    client: str | None = None
    instance: str | None = None
    round_num: int | None = None
    detail: str = ""


@dataclass
class RoundPlay:
    """One round as played: its steps, the state after the last, why it ended before the horizon (``cut_reason``,
    one of ``client.results.store.CUT_REASONS``, and ``cut_detail`` in words; None: it did not), and whether the
    session's time is used up."""

    steps: list[StepRecord] = field(default_factory=list)
    final_state: np.ndarray | None = None
    cut_reason: str | None = None
    cut_detail: str | None = None
    out_of_time: bool = False

    @property
    def reward(self) -> float:
        return episode_return(s.reward for s in self.steps)

    @property
    def last_reward(self) -> float:
        return self.steps[-1].reward if self.steps else 0.0


class HostSession:
    """One client connection, played to its end in the calling thread."""

    def __init__(self, server: HostServer, sock: socket.socket, peer: str, session_id: int, accepted: float) -> None:
        self.server = server
        self.sock = sock
        self.peer = peer
        self.id = session_id
        self.accepted = accepted
        self.channel = Channel(sock, "nul", peer="client", send_timeout=server.grace)
        self.no_header = False
        self.client: str | None = None
        self.instance: HostedInstance | None = None

    # ------------------------------------------------------------------------------------------ time
    def seconds_left(self) -> float:
        return self.server.time_limit - (self.server.clock() - self.accepted)

    def ms_left(self) -> float:
        return self.seconds_left() * 1000.0

    # ---------------------------------------------------------------------------------------- messages
    def send(self, message: str, where: str) -> None:
        self.channel.send_frame(msg.frame(message, self.no_header), where)

    def next_message(self, expected: str, where: str) -> ET.Element:
        """The next client message, which must be ``<expected>``; resource requests on the way are answered."""
        while True:
            wait = max(0.0, self.seconds_left()) + self.server.grace
            root = msg.parse_client_message(self.channel.receive(wait, where), where)
            if root.tag != "resource-request":
                break
            self.send(msg.resource_notification(self.ms_left()), where)
        if root.tag != expected:
            raise ProtocolError(f"the client sent <{root.tag}> where <{expected}> was expected", where)
        return root

    def describe(self) -> str:
        return (f"session {self.id} ({self.client or '?'} on {self.instance.name if self.instance else '?'} "
                f"from {self.peer})")

    def report(self, kind: str, round_num: int | None = None, detail: str = "") -> None:
        self.server.events.put(HostEvent(kind, self.id, self.client, self.instance.name if self.instance else None,
                                         round_num, detail))

    # -------------------------------------------------------------------------------------------- run
    def run(self) -> None:
        """Play the session; whatever ends it early is logged and reported, never raised."""
        try:
            self._play()
        except (RDDLSimError, StoreError, sqlite3.Error) as exc:
            LOG.warning("%s ended: %s", self.describe(), exc)
            self.report("session-error", detail=str(exc))
        except Exception as exc:  # a bug: logged with its traceback, and the server goes on serving the others
            LOG.exception("%s failed", self.describe())
            self.report("session-error", detail=f"{type(exc).__name__}: {exc}")
        finally:
            self.sock.close()

    def _play(self) -> None:
        where = "waiting for session-request"
        root = msg.parse_client_message(self.channel.receive(REQUEST_TIMEOUT, where), where)
        request = msg.session_request_of(root, where)
        self.client = request.client_name
        self.instance = self.server.instances.get(request.instance)
        if self.instance is None:
            served = ", ".join(sorted(self.server.instances)[:5])
            raise ProtocolError(f"unknown instance {request.instance!r}, closing without a reply as rddlsim does "
                                f"(served: {served}{', ...' if len(self.server.instances) > 5 else ''})", where)
        if request.input_language != "rddl":
            raise ProtocolError(f"input-language {request.input_language!r}: this server sends RDDL only", where)
        self.no_header = request.no_header
        host = self.server.store
        with host.open() as store:
            held = host.reserve(store, request, self.instance.record.name, self.server.rounds)
            try:
                self._play_rounds(store, held)
            finally:
                host.release(held)

    def _play_rounds(self, store: Store, held: Reservation) -> None:
        assert self.instance is not None and self.client is not None
        rounds = self.server.rounds
        self.send(msg.session_init(self.instance.task_base64, self.id, rounds, self.server.time_limit * 1000.0),
                  "session-init")
        LOG.info("%s opened: %d rounds, episodes %d-%d of run %d", self.describe(), rounds, held.first,
                 held.first + rounds - 1, held.run_id)
        self.report("session-open", detail=f"run {held.run_id}, episodes from {held.first}")
        total = 0.0
        played = 0
        for round_num in range(1, rounds + 1):
            self.next_message("round-request", f"round {round_num}, waiting for round-request")
            index = held.index(round_num)
            seed = self.server.store.seed(self.instance.record.name, index)
            started = time.perf_counter()
            play = self._play_round(round_num, seed)
            store.write_episode(self._record(held, index, seed, play, time.perf_counter() - started))
            total += play.reward
            played += 1
            cut = f", cut at step {len(play.steps)} ({play.cut_reason})" if play.cut_reason else ""
            self.report("round-stored", round_num, f"episode {index}, reward {play.reward!r}{cut}")
            LOG.info("%s round %d: reward %s in %d turns (episode %d%s)", self.describe(), round_num,
                     msg.java_double(play.reward), len(play.steps), index,
                     f", {play.cut_detail}" if play.cut_detail else "")
            self.send(msg.round_end(self.instance.name, self.client, round_num - 1, play.reward, len(play.steps),
                                    self.ms_left(), play.last_reward), f"round {round_num}, round-end")
            if play.out_of_time:
                break
        self.send(msg.session_end(self.instance.name, total, played, self.client, self.id, self.ms_left()),
                  "session-end")
        store.mark_run_finished(held.run_id)
        LOG.info("%s done: total %s over %d rounds", self.describe(), msg.java_double(total), played)
        self.report("session-end", detail=f"total {total!r} over {played} rounds")

    def _play_round(self, round_num: int, seed: int) -> RoundPlay:
        instance = self.instance
        assert instance is not None
        mdp = instance.mdp
        sim = Simulator(mdp, seed)
        state = sim.reset()
        play = RoundPlay()
        self.send(msg.round_init(round_num, self.server.rounds, self.ms_left()), f"round {round_num}, round-init")
        for t in range(mdp.horizon):
            where = f"round {round_num}, turn {t + 1}"
            self.send(msg.turn(t + 1, self.ms_left(), play.last_reward, instance.observed(state)), where)
            sent = time.perf_counter()
            action = instance.resolve(msg.actions_of(self.next_message("actions", where), where), where)
            seconds = time.perf_counter() - sent
            action = instance.legal_in(state, action)
            if action.index is None:
                play.cut_reason = "illegal-action"
                play.cut_detail = (f"illegal action at step {t} ({', '.join(action.true_fluents)}): {action.illegal}; "
                                   f"rddlsim ends the round there, its reward is the {t} steps before it")
                LOG.info("%s %s", self.describe(), play.cut_detail)
                break
            nxt, reward = sim.step(state, action.index, t)
            play.steps.append(StepRecord(t, state, action.index, reward, seconds))
            state = nxt
            if self.seconds_left() < 0:  # rddlsim: elapsed > allowed, checked after each step
                play.out_of_time = True
                if t + 1 < mdp.horizon:
                    play.cut_reason = "time-limit"
                    play.cut_detail = (f"the session time limit ended the round after {t + 1} of {mdp.horizon} "
                                       "steps")
                break
        play.final_state = state
        return play

    def _record(self, held: Reservation, index: int, seed: int, play: RoundPlay, seconds: float) -> EpisodeRecord:
        version = self.server.store.version
        steps = tuple(play.steps)
        if play.cut_reason is None:
            return EpisodeRecord(held.run_id, held.instance, index, seed, "ok", play.reward, seconds, steps,
                                 play.final_state, None, version)
        return EpisodeRecord(held.run_id, held.instance, index, seed, "cut", play.reward, seconds, steps,
                             play.final_state, play.cut_detail, version, play.cut_reason, len(steps))


class HostServer:
    """Listens on ``address`` and serves every connection in a thread of its own (at most ``max_sessions`` at once;
    a connection beyond that is closed at once and logged). ``serve_forever`` blocks until ``close``; ``start``
    serves in a background thread. ``clock`` (seconds, monotonic) times the sessions."""

    def __init__(self, address: tuple[str, int], instances: dict[str, HostedInstance], store: HostStore,
                 rounds: int, time_limit: float, *, grace: float = 60.0, max_sessions: int = 64,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.instances = instances
        self.store = store
        self.rounds = rounds
        self.time_limit = float(time_limit)
        self.grace = float(grace)
        self.max_sessions = max_sessions
        self.clock = clock
        self.events: queue.Queue[HostEvent] = queue.Queue()
        self.listener = socket.create_server(address, backlog=max_sessions)
        self.address: tuple[str, int] = self.listener.getsockname()[:2]
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._sessions: dict[int, tuple[threading.Thread, socket.socket]] = {}
        self._count = 0
        self._thread: threading.Thread | None = None

    def serve_forever(self) -> None:
        self.listener.settimeout(0.25)  # how soon ``close`` is noticed
        while not self._stop.is_set():
            try:
                sock, peer = self.listener.accept()
            except TimeoutError:
                continue
            except OSError:
                if self._stop.is_set():
                    break
                raise
            self._open(sock, f"{peer[0]}:{peer[1]}")

    def _open(self, sock: socket.socket, peer: str) -> None:
        accepted = self.clock()
        with self._lock:
            self._sessions = {k: v for k, v in self._sessions.items() if v[0].is_alive()}
            if len(self._sessions) >= self.max_sessions:
                LOG.warning("connection from %s refused: %d sessions in play", peer, self.max_sessions)
                sock.close()
                return
            self._count += 1
            session = HostSession(self, sock, peer, self._count, accepted)
            thread = threading.Thread(target=session.run, name=f"ippc-host-{self._count}", daemon=True)
            self._sessions[self._count] = (thread, sock)
        thread.start()

    def stop(self) -> None:
        """Make ``serve_forever`` return (safe from a signal handler); ``close`` then ends the sessions."""
        self._stop.set()

    def start(self) -> HostServer:
        self._thread = threading.Thread(target=self.serve_forever, name="ippc-host", daemon=True)
        self._thread.start()
        return self

    def close(self, timeout: float = 10.0) -> None:
        """Stop accepting, end the sessions in play (their finished rounds are stored) and wait for them."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        self.listener.close()
        with self._lock:
            sessions = list(self._sessions.values())
        for _, sock in sessions:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        for thread, _ in sessions:
            thread.join(timeout)

    def __enter__(self) -> HostServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
