"""What one client may do to a shared daemon, without Zenoh: session ownership, quotas, option ceilings, placement,
idle time from when a session is usable, and workers that release MDPs with their last session."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from server import protocol as P
from server.pool import WorkerPool
from server.quotas import place
from tests.server.fake_agents import Gate
from tests.server.test_core import Harness


@pytest.fixture()
def gate() -> Iterator[Gate]:
    made = Gate()
    yield made
    made.close()


def act(h: Harness, sid: str, step: int = 0, **body: Any) -> P.Reply:
    return h.call(type="act", session=sid, step=step, state=[0] * h.mdp.n_states, steps_left=3, **body)


def test_a_session_is_usable_only_with_its_token(pool: WorkerPool, mdp_file: Path) -> None:
    h = Harness(pool, mdp_file)
    try:
        mine = h.open(client="alice")
        assert len(mine.token) == 32 and mine.token not in mine.session
        for request in ({"type": "act", "step": 0, "state": [0] * h.mdp.n_states, "steps_left": 3},
                        {"type": "reset", "seed": 1}, {"type": "close"}):
            foreign = h.call(session=mine.session, token="0" * 32, **request)          # mallory knows the id
            assert isinstance(foreign, P.ErrorReply) and foreign.field == "token"
            assert "belongs to another client" in foreign.message and mine.token not in foreign.message
        assert len(h.events("wrong_token")) == 3
        assert isinstance(act(h, mine.session), P.ActionReply)          # alice's session is untouched
        assert not any(mine.token in line for line in h.stream.getvalue().splitlines())   # never logged
    finally:
        h.close_all()


def test_option_ceilings_and_the_horizon_refuse_greedy_options_before_any_work(pool: WorkerPool,
                                                                               mdp_file: Path) -> None:
    h = Harness(pool, mdp_file, option_ceilings={"iterations": 500, "max_states": 1024})
    try:
        cases = [
            ({"agent": "vbp", "options": {"lookahead": 10_000}}, "options.lookahead", "above the horizon 10"),
            ({"agent": "vbp", "options": {"iterations": 10**9}}, "options.iterations",
             "iterations=1000000000 is above this daemon's ceiling of 500"),
            ({"agent": "exact", "options": {"max_states": 2**30}}, "options.max_states", "ceiling of 1024"),
        ]
        for body, field, match in cases:
            reply = h.call(type="open", instance=h.mdp.name, **body)
            assert isinstance(reply, P.ErrorReply) and reply.reason == "limit" and reply.field == field, reply
            assert match in reply.message
        assert h.core.n_sessions == 0 and not h.events("open")
        assert all(not pool.workers[i].submit("held").result(timeout=60) for i in (0, 1))   # no worker saw them
        fine = h.open(agent="vbp", options={"lookahead": 10, "iterations": 500})
        assert fine.options["lookahead"] == 10
    finally:
        h.close_all()


def test_a_client_cannot_hold_more_than_client_sessions(pool: WorkerPool, mdp_file: Path) -> None:
    h = Harness(pool, mdp_file, client_sessions=3, max_sessions=10)
    try:
        for _ in range(3):
            h.open(client="flooder")
        refused = h.call(type="open", instance=h.mdp.name, client="flooder")
        assert isinstance(refused, P.ErrorReply) and refused.reason == "busy"
        assert "client 'flooder' already has 3 sessions" in refused.message
        assert h.open(client="someone else").session          # the others are not locked out
    finally:
        h.close_all()


def test_a_client_cannot_have_more_than_client_inflight_requests(pool: WorkerPool, mdp_file: Path,
                                                                 gate: Gate) -> None:
    h = Harness(pool, mdp_file, client_inflight=1)
    try:
        busy = h.open(client="greedy", agent="blocking", options={"port": gate.port}).session
        other = h.open(client="greedy").session
        bystander = h.open(client="bystander").session
        replies: list[P.Reply] = []
        thread = threading.Thread(target=lambda: replies.append(act(h, busy)))
        thread.start()
        gate.wait_started()
        refused = act(h, other)
        assert isinstance(refused, P.ErrorReply) and refused.reason == "busy"
        assert "client 'greedy' already has 1 requests in progress" in refused.message
        assert isinstance(act(h, bystander), P.ActionReply)
        gate.release()
        thread.join(60)
        assert isinstance(replies[0], P.ActionReply) and replies[0].action_index == 1
        assert isinstance(act(h, other), P.ActionReply)        # once the first request is done
    finally:
        gate.release()
        h.close_all()


def test_one_clients_sessions_stay_off_the_worker_of_another(pool: WorkerPool, mdp_file: Path,
                                                             gate: Gate) -> None:
    """Two workers: a greedy client opens sessions first, yet its decisions never delay another client's."""
    h = Harness(pool, mdp_file, step_seconds=30.0)
    try:
        greedy = [h.open(client="greedy", agent="blocking", options={"port": gate.port}).session for _ in range(3)]
        victim = h.open(client="victim").session
        workers = {sid: h.core._sessions[sid].worker.index for sid in [*greedy, victim]}
        assert len({workers[sid] for sid in greedy}) == 1 and workers[victim] not in {workers[g] for g in greedy}
        thread = threading.Thread(target=act, args=(h, greedy[0]))
        thread.start()
        gate.wait_started()
        for step in range(5):                 # while the greedy decision blocks its worker
            reply = act(h, victim, step)
            assert isinstance(reply, P.ActionReply) and "fallback" not in reply.diagnostics
        gate.release()
        thread.join(60)
    finally:
        gate.release()
        h.close_all()


def test_placement_rule() -> None:
    class S:
        def __init__(self, client: str, worker_index: int) -> None:
            self.client, self.worker_index = client, worker_index

    assert place(3, [], "a", 2) == 0
    assert place(3, [S("a", 0)], "a", 2) == 1                     # spreads, within its span
    assert place(3, [S("a", 0), S("a", 1)], "a", 2) == 0          # span used up: back on its own workers
    assert place(3, [S("a", 0), S("a", 1)], "b", 2) == 2          # another client: the free worker
    assert place(2, [S("a", 0), S("b", 1), S("b", 1)], "c", 1) == 0   # fewest sessions of others


def test_the_idle_time_starts_when_the_session_is_usable(pool: WorkerPool, mdp_file: Path) -> None:
    h = Harness(pool, mdp_file, session_ttl=0.5)
    try:
        sid = h.open(agent="slowbuild", options={"build": 1.5}).session     # building outlasts the TTL
        assert h.core.expire_idle(time.monotonic()) == []
        assert isinstance(act(h, sid), P.ActionReply)
        assert h.core.expire_idle(time.monotonic() + 0.6) == [sid]
    finally:
        h.close_all()


def test_workers_release_an_mdp_with_its_last_session(pool: WorkerPool, mdp_file: Path) -> None:
    h = Harness(pool, mdp_file, client_workers=1)
    try:
        first, second = h.open().session, h.open().session
        worker = h.core._sessions[first].worker
        key = h.core._sessions[first].instance.key
        assert worker.submit("held").result(timeout=60) == [key]
        h.call(type="close", session=first)
        assert worker.submit("held").result(timeout=60) == [key]         # the second session still uses it
        assert h.core.expire_idle(time.monotonic() + 10_000) == [second]
        assert worker.submit("held").result(timeout=60) == []
        again = h.open().session                                          # and it is sent again when needed
        assert isinstance(act(h, again), P.ActionReply) and worker.submit("held").result(timeout=60) == [key]
    finally:
        h.close_all()
