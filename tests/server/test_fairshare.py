"""Fair-share priority by client (server.fairshare): the usage accounting, the priority chosen per decision, the
threads that run decisions at it, and a real daemon on loopback that runs a heavy client's decisions at the lowest
priority and a light client's at normal priority (read from the worker's /proc)."""

from __future__ import annotations

import math
import os
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import pytest

from client.daemon.session import PlannerSession
from planner.mdp import FactoredMDP
from server.config import ConfigError, DaemonSettings
from server.fairshare import (
    LOWEST,
    NORMAL,
    GroupNiceness,
    Priority,
    PriorityThreads,
    SharePolicy,
    Usage,
    group_niceness,
)
from tests.server.fake_agents import AGENTS, thread_sched
from tests.server.helpers import Proc, boolean_mdp, free_port, start_daemon, write_config

LN2 = math.log(2)
T = TypeVar("T")


def test_the_share_is_the_decayed_usage_over_the_mean_lifetime_of_a_charge() -> None:
    policy = SharePolicy(half_life=10.0)
    assert policy.share(10.0 / LN2) == pytest.approx(1.0)     # one core busy without pause, in the limit
    assert policy.share(0.0) == 0.0


@pytest.mark.parametrize(("share", "expected"), [
    (0.0, NORMAL), (0.0999, NORMAL), (0.1001, Priority(False, 5)), (0.2, Priority(False, 5)),
    (0.24, Priority(False, 10)), (0.4, Priority(False, 15)), (0.4999, Priority(False, 15)), (0.5001, LOWEST),
    (7.0, LOWEST)])
def test_the_priority_falls_in_steps_from_the_light_share_to_the_heavy_share(share: float,
                                                                             expected: Priority) -> None:
    policy = SharePolicy(half_life=LN2, light_share=0.1, heavy_share=0.5)     # share == usage (to rounding)
    assert policy.priority(share) == expected
    assert SharePolicy(LN2, 0.1, 0.5, idle=False).priority(share) == \
        (Priority(False, 19) if expected == LOWEST else expected)


def test_priorities_order_from_normal_to_idle() -> None:
    assert NORMAL < Priority(False, 5) < Priority(False, 19) < LOWEST


def test_usage_decays_with_the_half_life_and_adds_charges() -> None:
    usage = Usage(half_life=10.0)
    assert usage.of("a", now=0.0) == 0.0
    assert usage.charge("a", 4.0, now=0.0) == 4.0
    assert usage.of("a", now=10.0) == pytest.approx(2.0)
    assert usage.of("a", now=20.0) == pytest.approx(1.0)
    assert usage.charge("a", 1.0, now=20.0) == pytest.approx(2.0)
    assert usage.of("a", now=30.0) == pytest.approx(1.0)
    assert usage.of("b", now=30.0) == 0.0
    assert usage.charge("b", -1.0, now=30.0) == 0.0          # nothing is ever refunded


def test_clients_whose_usage_decayed_to_nothing_are_forgotten() -> None:
    usage = Usage(half_life=1.0)
    for i in range(1100):
        usage.charge(f"c{i}", 1.0, now=float(i))            # after 20 half-lives a charge is below 1 ms
    assert len(usage) < 1100
    assert usage.of("c1099", now=1099.0) == pytest.approx(1.0)
    assert usage.of("c1090", now=1099.0) == pytest.approx(0.5 ** 9)


def own_sched() -> tuple[int, int, int]:
    """(native thread id, niceness, policy) of the calling thread."""
    tid = threading.get_native_id()
    return (tid, *thread_sched(os.getpid(), tid))


def in_thread(work: Callable[[], T]) -> T:
    """``work()`` on a new thread (whose priority it may lower), its result or exception here."""
    out: list[Any] = []

    def run() -> None:
        try:
            out.append((True, work()))
        except BaseException as exc:  # noqa: BLE001 -- re-raised below
            out.append((False, exc))

    thread = threading.Thread(target=run)
    thread.start()
    thread.join(120)
    ok, value = out[0]
    if not ok:
        raise value
    return value  # type: ignore[no-any-return]


def test_light_decisions_run_on_the_calling_thread_others_on_threads_of_their_priority() -> None:
    def check() -> None:
        threads = PriorityThreads()
        base, me = threads.base, threading.get_native_id()
        policy = SharePolicy(half_life=LN2, light_share=0.1, heavy_share=0.5)
        (light_tid, light_nice, light_policy), cpu = threads.run(own_sched, policy, 0.0)
        assert (light_tid, light_nice, light_policy) == (me, base, os.SCHED_OTHER) and cpu >= 0.0
        (heavy_tid, heavy_nice, heavy_policy), _ = threads.run(own_sched, policy, 3.0)
        assert heavy_tid != me and (heavy_nice, heavy_policy) == (19, os.SCHED_IDLE)
        (middle_tid, middle_nice, middle_policy), _ = threads.run(own_sched, policy, 0.3)
        assert middle_tid not in (me, heavy_tid)
        assert (middle_nice, middle_policy) == (min(19, base + 10), os.SCHED_OTHER)
        assert threads.run(own_sched, policy, 9.0)[0] == (heavy_tid, heavy_nice, heavy_policy)   # the same thread
        assert threads.run(own_sched, policy, 0.0)[0] == (me, base, os.SCHED_OTHER)     # never moved back up
        assert not threads.lowered()

    in_thread(check)


def burn_until_idle(limit: float = 30.0) -> tuple[int, int]:
    """Burn CPU until the calling thread has the SCHED_IDLE policy (at most ``limit`` CPU s): (tid, policy)."""
    tid, start = threading.get_native_id(), time.thread_time()
    while time.thread_time() - start < limit and thread_sched(os.getpid(), tid)[1] != os.SCHED_IDLE:
        pass
    return tid, thread_sched(os.getpid(), tid)[1]


def test_a_long_decision_is_lowered_as_its_cpu_adds_to_its_clients_usage() -> None:
    policy = SharePolicy(half_life=LN2, light_share=0.05, heavy_share=0.1)    # heavy after 0.1 CPU s

    threads = PriorityThreads()

    def lowered_here() -> None:
        (tid, sched_policy), cpu = threads.run(burn_until_idle, policy, 0.0)     # here, lowered as it burns
        assert tid == threading.get_native_id() and sched_policy == os.SCHED_IDLE and cpu >= 0.1
        assert threads.lowered()
        carried: list[tuple[int, int, int]] = []
        threads.carry_on(lambda: carried.append(own_sched()))       # as the worker's lowered command loop does
        for thread in threading.enumerate():
            if thread.name == "ippc-worker-loop":
                thread.join(60)
        assert carried[0][0] != tid and carried[0][1:] == (threads.base, os.SCHED_OTHER)

    def lowered_on_a_thread() -> None:
        (lane_tid, lane_policy), _ = threads.run(burn_until_idle, policy, 0.06)  # on a thread, lowered as it burns
        assert lane_tid != threading.get_native_id() and lane_policy == os.SCHED_IDLE and not threads.lowered()
        assert threads.run(own_sched, policy, 1.0)[0] == (lane_tid, 19, os.SCHED_IDLE)  # filed under its new priority

    in_thread(lowered_here)
    in_thread(lowered_on_a_thread)


def test_without_contention_every_call_runs_here_at_normal_priority() -> None:
    policy = SharePolicy(half_life=LN2, light_share=0.05, heavy_share=0.1)

    def check() -> None:
        threads = PriorityThreads(lambda: False)
        (tid, sched_policy), cpu = threads.run(lambda: burn_until_idle(limit=0.5), policy, 9.0)   # heavy, alone
        assert tid == threading.get_native_id() and sched_policy == os.SCHED_OTHER and cpu >= 0.5
        assert not threads.lowered()

    in_thread(check)


def test_a_failing_decision_raises_in_the_caller_and_its_thread_serves_on() -> None:
    def check() -> None:
        threads = PriorityThreads()
        policy = SharePolicy()

        def fail() -> None:
            raise ZeroDivisionError("planned badly")

        for usage in (0.0, 100.0):
            with pytest.raises(ZeroDivisionError, match="planned badly"):
                threads.run(fail, policy, usage)
            assert threads.run(lambda: 7, policy, usage)[0] == 7

    in_thread(check)


def test_a_groups_niceness_is_set_as_wanted_and_set_later_where_refused(tmp_path: Path) -> None:
    autogroup = tmp_path / "autogroup"
    autogroup.write_text("/autogroup-7 nice 0\n")
    assert GroupNiceness(str(autogroup), own=False).current is None     # a group shared with other processes
    group = GroupNiceness(str(autogroup), own=True)
    group.want(19)
    assert (group.current, autogroup.read_text()) == (19, "19")
    autogroup.unlink()
    autogroup.mkdir()                            # writing fails now, as the kernel's EAGAIN
    group.want(0)
    assert (group.current, group.wanted) == (19, 0)
    autogroup.rmdir()
    group.apply()
    assert (group.current, autogroup.read_text()) == (0, "0")
    assert GroupNiceness(str(tmp_path / "missing"), own=True).current is None       # no autogroup: nothing to do
    assert [group_niceness(p) for p in (NORMAL, Priority(False, 10), LOWEST)] == [0, 10, 19]


def autogroup_niceness(pid: int) -> int | None:
    """The niceness of process ``pid``'s autogroup (None without autogroup support)."""
    try:
        return int(Path(f"/proc/{pid}/autogroup").read_text().split()[-1])
    except OSError:
        return None


@pytest.mark.parametrize(("settings", "message"), [
    ({"fair_share": 1}, "fair_share must be true or false"),
    ({"fair_idle": "yes"}, "fair_idle must be true or false"),
    ({"fair_half_life": 0}, "fair_half_life must be a positive number"),
    ({"fair_light_share": 0.6, "fair_heavy_share": 0.5}, "fair_light_share < fair_heavy_share"),
    ({"fair_light_share": -0.1}, "0 <= fair_light_share")])
def test_bad_fair_share_settings_are_refused(settings: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        DaemonSettings(**settings)


def test_the_settings_give_the_policy_and_compilations_the_lowest_priority() -> None:
    assert DaemonSettings().share_policy == SharePolicy(10.0, 0.02, 0.1, True) == SharePolicy()
    assert DaemonSettings(fair_share=False).share_policy is None
    assert DaemonSettings().compile_priority == LOWEST
    assert DaemonSettings(fair_idle=False).compile_priority == Priority(False, 19)


# ------------------------------------------------------------------------------------------- a real daemon
HALF_LIFE = 3600.0       # no decay to speak of during the test
HEAVY_CPU = 0.25         # CPU seconds of decisions that make a client heavy


def fair_daemon(tmp: Path) -> tuple[Proc, str, FactoredMDP]:
    """A daemon with two workers on which 0.05 CPU s of decisions make a client less than normal, 0.25 s heavy."""
    mdp = boolean_mdp(seed=3, n=4, n_actions=3, horizon=10)
    mdp.save(tmp / "mdp.npz")
    share = LN2 / HALF_LIFE                                   # of one CPU second
    config = write_config(tmp / "daemon.json5", {"plugins": {"ippc": {
        "agents": AGENTS, "fair_half_life": HALF_LIFE, "fair_light_share": 0.05 * share,
        "fair_heavy_share": HEAVY_CPU * share}}})
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    daemon = start_daemon(tmp, "--config", str(config), "--agent", "burn", "--workers", "2", "--listen", endpoint,
                          "--planner-id", "fair", "--mdp", str(tmp / "mdp.npz"))
    return daemon, endpoint, mdp


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Proc, str, FactoredMDP]]:
    """``fair_daemon`` on which a light client is active (for the half-life of an hour): fair share is on."""
    daemon, endpoint, mdp = fair_daemon(tmp_path_factory.mktemp("fairshare"))
    with daemon:
        decide(endpoint, mdp, "bystander", burn=0.0)
        yield daemon, endpoint, mdp


def decide(endpoint: str, mdp: FactoredMDP, client: str, burn: float, build: float = 0.0) -> dict[str, Any]:
    """The diagnostics of one decision of a new ``burn`` session of ``client``."""
    with PlannerSession(endpoint=endpoint, instance=mdp.name, agent="burn", options={"burn": burn, "build": build},
                        timeout=60, client_name=client) as s:
        s.start_episode(0)
        return s.act(0, mdp.init_state, mdp.horizon).diagnostics


def test_a_heavy_clients_decisions_run_at_the_lowest_priority_and_a_light_clients_at_normal(
        served: tuple[Proc, str, FactoredMDP]) -> None:
    _, endpoint, mdp = served
    first = decide(endpoint, mdp, "heavy", burn=30.0)          # stops once lowered, after HEAVY_CPU CPU seconds
    assert (first["niceness_after"], first["policy_after"]) == (19, os.SCHED_IDLE)
    assert first["policy_before"] == os.SCHED_OTHER and first["niceness_before"] < 19
    later = decide(endpoint, mdp, "heavy", burn=0.0)
    assert thread_sched(later["pid"], later["tid"]) == (19, os.SCHED_IDLE)
    assert autogroup_niceness(later["pid"]) in (19, None)      # the heavy client's worker's group, where there is one
    light = decide(endpoint, mdp, "light", burn=0.0)
    assert thread_sched(light["pid"], light["tid"]) == (first["niceness_before"], os.SCHED_OTHER)
    assert light["tid"] not in (first["tid"], later["tid"])    # the lowered command loop went on on a new thread


def test_each_worker_is_a_session_and_so_a_scheduling_group_of_its_own(served: tuple[Proc, str, FactoredMDP]) -> None:
    daemon, endpoint, mdp = served
    sessions = [PlannerSession(endpoint=endpoint, instance=mdp.name, agent="burn", timeout=60, client_name=f"c{i}")
                for i in range(2)]                              # two clients: one on each worker
    try:
        pids = set()
        for s in sessions:
            s.start_episode(0)
            pids.add(s.act(0, mdp.init_state, mdp.horizon).diagnostics["pid"])
    finally:
        for s in sessions:
            s.close()
    assert len(pids) == 2 and all(os.getsid(pid) == pid for pid in pids)
    assert os.getsid(daemon.proc.pid) not in pids


def test_the_cpu_of_agent_builds_is_charged_to_their_client(served: tuple[Proc, str, FactoredMDP]) -> None:
    _, endpoint, mdp = served
    assert decide(endpoint, mdp, "light-builder", burn=0.0)["policy_before"] == os.SCHED_OTHER
    first = decide(endpoint, mdp, "builder", burn=0.0, build=2 * HEAVY_CPU)     # its first decision, after the build
    assert (first["niceness_before"], first["policy_before"]) == (19, os.SCHED_IDLE)


def test_a_client_alone_on_the_daemon_plans_at_normal_priority_until_another_comes(tmp_path: Path) -> None:
    daemon, endpoint, mdp = fair_daemon(tmp_path)
    with daemon:
        alone = decide(endpoint, mdp, "alone", burn=2 * HEAVY_CPU, build=2 * HEAVY_CPU)   # heavy, but alone
        assert alone["policy_before"] == alone["policy_after"] == os.SCHED_OTHER
        assert alone["niceness_after"] == alone["niceness_before"] < 19
        decide(endpoint, mdp, "newcomer", burn=0.0)
        later = decide(endpoint, mdp, "alone", burn=0.0)
        assert thread_sched(later["pid"], later["tid"]) == (19, os.SCHED_IDLE)
