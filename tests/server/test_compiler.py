"""The daemon's compile service with real compiler processes: limits, errors classified, cancellation, the cache."""

from __future__ import annotations

import dataclasses
import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from server.compiler import CompiledInstance, CompileService, InstanceInfo
from server.config import DaemonSettings
from server.errors import RequestError
from tests.server.helpers import wait_all_gone
from tests.server.rddl_texts import SYSADMIN_DOMAIN, sysadmin_instance


class Log:
    """Collects the service's log events; ``wait`` blocks on a condition until one of ``kind`` is logged."""

    def __init__(self) -> None:
        self.events: list[dict[str, Any]] = []
        self._logged = threading.Condition()

    def __call__(self, event: str, **fields: Any) -> None:
        with self._logged:
            self.events.append({"event": event, **fields})
            self._logged.notify_all()

    def of(self, kind: str) -> list[dict[str, Any]]:
        with self._logged:
            return [e for e in self.events if e["event"] == kind]

    def wait(self, kind: str, timeout: float) -> dict[str, Any]:
        with self._logged:
            assert self._logged.wait_for(lambda: any(e["event"] == kind for e in self.events), timeout), self.events
        return self.of(kind)[-1]


def make_service(compile_function: str | None = None, **settings: Any) -> tuple[CompileService, Log]:
    log = Log()
    kwargs = {"compile_function": compile_function} if compile_function else {}
    return CompileService(DaemonSettings(planner_id="test", **settings), log, **kwargs), log


@pytest.fixture(scope="module")
def service() -> Iterator[tuple[CompileService, Log]]:
    made = make_service()
    yield made
    made[0].close()


def compile_sysadmin(svc: CompileService, instance_text: str, until: float | None = None) -> CompiledInstance:
    return svc.instance(SYSADMIN_DOMAIN.encode(), instance_text.encode(), "<test>", "instance_text", until)


def test_each_text_compiles_once_and_equal_mdps_are_shared(service: tuple[CompileService, Log]) -> None:
    svc, log = service
    before = svc.compiles
    first = compile_sysadmin(svc, sysadmin_instance(4))
    assert compile_sysadmin(svc, sysadmin_instance(4)) is first and svc.compiles == before + 1
    assert first.info.n_states == 4 and first.info.state_names[0] == "running(c1)" and first.info.horizon == 20
    entries, size = svc.cached
    # a text that differs only in a comment is compiled (its hash differs), but holds the same MDP, stored once
    other = compile_sysadmin(svc, sysadmin_instance(4, comment="another comment"))
    assert svc.compiles == before + 2 and other is first
    assert svc.cached == (entries + 1, size)
    assert log.of("compiled")[-1]["instance"] == "sysadmin_4"


def test_the_compiler_process_decodes_the_rddl_bytes(service: tuple[CompileService, Log]) -> None:
    svc, _ = service
    text = sysadmin_instance(3).encode()
    with pytest.raises(RequestError, match=r"cannot compile the instance: the instance RDDL is not UTF-8 text "
                                           r"\(invalid start byte at byte 10\)") as bad:
        svc.instance(SYSADMIN_DOMAIN.encode(), text[:10] + b"\xff" + text[10:], "<test>", "instance_text", None)
    assert bad.value.reason == "request" and bad.value.field == "instance_text"


def test_a_compiler_process_is_a_session_and_so_a_scheduling_group_of_its_own(
        service: tuple[CompileService, Log]) -> None:
    svc, log = service
    svc.instance(SYSADMIN_DOMAIN.encode(), sysadmin_instance(4, comment="nice").encode(), "<t>", "instance_text", None,
                 "c", 7)
    pid = log.of("compile_started")[-1]["pid"]
    assert os.getsid(pid) == pid != os.getsid(0)
    autogroup = Path(f"/proc/{pid}/autogroup")
    assert not autogroup.exists() or autogroup.read_text().split()[-1] == "7"       # the job's group niceness


def test_bad_rddl_and_exceeded_limits_are_the_clients_errors(service: tuple[CompileService, Log]) -> None:
    svc, log = service
    with pytest.raises(RequestError, match=r"cannot compile the instance: <test>:instance:\d+") as bad:
        compile_sysadmin(svc, sysadmin_instance(3).replace("horizon = 20;", "horizon = ;"))
    assert bad.value.reason == "request" and bad.value.field == "instance_text"
    with pytest.raises(RequestError, match=r"lists 400 objects; the limit is 300 \(compile_max_objects\)") as big:
        compile_sysadmin(svc, sysadmin_instance(400))
    assert big.value.reason == "limit"
    assert [e["kind"] for e in log.of("compile_refused")][-2:] == ["rddl", "limit"]


def test_the_cache_evicts_least_recently_used_entries_by_count_and_bytes() -> None:
    svc, log = make_service(compile_cache_entries=2, compile_cache_mb=1)

    def instance(name: str, size: int) -> CompiledInstance:
        info = InstanceInfo(name, ("x",), (2,), ("a",), np.zeros((2, 1), dtype=bool), 10)
        return CompiledInstance(name * 8, info, bytes(size))

    a, b, c = instance("a", 1000), instance("b", 1000), instance("c", 1000)
    assert svc._store("ka", a) is a and svc._store("kb", b) is b
    svc._store("ka", a)                      # a used again: b is now the least recently used
    svc._store("kc", c)
    assert svc.cached[0] == 2 and [e["key"] for e in log.of("compile_evicted")] == ["kb"]
    svc._store("kd", instance("d", 900_000))
    svc._store("ke", instance("e", 900_000))   # 1.8 MB > 1 MiB: the older entries go, the newest stays
    assert svc.cached == (1, instance("e", 900_000).nbytes)


@pytest.fixture(scope="module")
def slow_service() -> Iterator[tuple[CompileService, Log]]:
    """A service whose compiler first sleeps the seconds on the domain text's first line (``sleep N``): a compilation
    as long as a test needs, however fast the machine."""
    made = make_service("tests.server.fake_compilers:slow")
    yield made
    made[0].close()


def sleep_first(seconds: float) -> bytes:
    return f"sleep {seconds:g}\n{SYSADMIN_DOMAIN}".encode()


def compile_slowly(svc: CompileService, seconds: float, instance_text: str, until: float | None = None
                   ) -> CompiledInstance:
    return svc.instance(sleep_first(seconds), instance_text.encode(), "<test>", "instance_text", until)


def test_a_compile_past_compile_seconds_is_killed(slow_service: tuple[CompileService, Log]) -> None:
    svc, log = slow_service
    compile_slowly(svc, 0, sysadmin_instance(2))          # a started compiler: the limit times the compilation alone
    svc.settings = dataclasses.replace(svc.settings, compile_seconds=1.0)
    try:
        with pytest.raises(RequestError, match=r"took longer than 1 s \(compile_seconds\)") as info:
            compile_slowly(svc, 600, sysadmin_instance(4))
    finally:
        svc.settings = dataclasses.replace(svc.settings, compile_seconds=120.0)
    assert info.value.reason == "limit"
    assert log.of("compile_killed")
    assert wait_all_gone([log.of("compile_started")[-1]["pid"]], 10.0) == []
    assert compile_slowly(svc, 0, sysadmin_instance(5)).info.n_states == 5     # a fresh compiler takes over


def test_a_client_that_gives_up_cancels_its_compile(slow_service: tuple[CompileService, Log]) -> None:
    svc, log = slow_service
    compile_slowly(svc, 0, sysadmin_instance(2))
    killed = len(log.of("compile_killed"))
    with pytest.raises(RequestError, match="gave up compiling") as info:
        compile_slowly(svc, 600, sysadmin_instance(4), until=time.monotonic() + 2.0)
    assert info.value.reason == "busy"
    cancelled = log.wait("compile_cancelled", 10.0)
    assert cancelled["why"] == "every request waiting for it gave up"
    pid = log.of("compile_started")[-1]["pid"]
    # the compilation was interrupted, not its process: the process compiles the next text
    assert compile_slowly(svc, 0, sysadmin_instance(6)).info.n_states == 6
    assert log.of("compile_started")[-1]["pid"] == pid and len(log.of("compile_killed")) == killed


def test_a_refused_compile_keeps_its_compiler_process(service: tuple[CompileService, Log]) -> None:
    svc, log = service
    compile_sysadmin(svc, sysadmin_instance(2))
    pid = log.of("compile_started")[-1]["pid"]
    with pytest.raises(RequestError, match="compile_max_objects"):
        compile_sysadmin(svc, sysadmin_instance(400))
    with pytest.raises(RequestError, match="cannot compile the instance"):
        compile_sysadmin(svc, sysadmin_instance(3).replace("horizon = 20;", "horizon = ;"))
    assert compile_sysadmin(svc, sysadmin_instance(7)).info.n_states == 7
    assert {e["pid"] for e in log.of("compile_started")[-4:]} == {pid}


def test_a_cancelled_compile_that_does_not_stop_is_killed() -> None:
    svc, log = make_service("tests.server.fake_compilers:stubborn")
    try:
        compile_sysadmin(svc, sysadmin_instance(2))                          # the compiler process is up
        with pytest.raises(RequestError, match="gave up compiling"):
            svc.instance(b"stubborn", b"instance", "<s>", "instance_text", time.monotonic() + 1.0)
        killed = log.wait("compile_killed", 30.0)
        assert killed["why"] == "a cancelled compilation did not stop"
        assert wait_all_gone([log.of("compile_started")[-1]["pid"]], 10.0) == []
        log.wait("compile_cancelled", 10.0)
    finally:
        svc.close()


def test_a_compilation_is_charged_to_the_client_that_started_it() -> None:
    charged: list[tuple[str, float]] = []
    log = Log()
    svc = CompileService(DaemonSettings(planner_id="test"), log, "tests.server.fake_compilers:busy",
                         charge=lambda client, seconds: charged.append((client, seconds)))
    busy = f"busy 0.3\n{SYSADMIN_DOMAIN}".encode()
    try:
        svc.instance(busy, sysadmin_instance(3).encode(), "<a>", "instance_text", None, "alice")
        assert [client for client, _ in charged] == ["alice"] and charged[0][1] >= 0.25   # 0.3 CPU s spun
        assert log.of("compiled")[-1]["cpu_seconds"] == charged[0][1]
        svc.instance(busy, sysadmin_instance(3).encode(), "<b>", "instance_text", None, "bob")  # the cache's
        assert [client for client, _ in charged] == ["alice"]
        with pytest.raises(RequestError, match="gave up compiling"):
            svc.instance(b"busy 600\n" + SYSADMIN_DOMAIN.encode(), sysadmin_instance(3).encode(), "<c>",
                         "instance_text", time.monotonic() + 0.5, "carol")
        log.wait("compile_cancelled", 30.0)
        assert [client for client, _ in charged] == ["alice", "carol"]          # a cancelled one too
    finally:
        svc.close()


def test_a_compile_shared_by_two_requests_goes_on_while_one_of_them_waits() -> None:
    svc, log = make_service("tests.server.fake_compilers:slow")
    domain = "sleep 3\n" + SYSADMIN_DOMAIN
    try:
        results: dict[str, Any] = {}

        def patient() -> None:
            results["patient"] = svc.instance(domain.encode(), sysadmin_instance(3).encode(), "<p>",
                                              "instance_text", None)

        thread = threading.Thread(target=patient)
        thread.start()
        log.wait("compile_started", 120.0)
        with pytest.raises(RequestError, match="gave up"):
            svc.instance(domain.encode(), sysadmin_instance(3).encode(), "<i>", "instance_text", time.monotonic() + 0.5)
        thread.join(120.0)
        assert results["patient"].info.n_states == 3 and not log.of("compile_cancelled")
    finally:
        svc.close()


def test_close_kills_a_running_compile_at_once() -> None:
    svc, log = make_service("tests.server.fake_compilers:slow")
    outcome: dict[str, Any] = {}

    def wait_for_it() -> None:
        try:
            svc.instance(f"sleep 600\n{SYSADMIN_DOMAIN}".encode(), sysadmin_instance(3).encode(), "<c>",
                         "instance_text", None)
        except RequestError as exc:
            outcome["error"] = exc

    thread = threading.Thread(target=wait_for_it)
    thread.start()
    started = log.wait("compile_started", 120.0)
    svc.close()
    thread.join(10.0)
    assert not thread.is_alive() and outcome["error"].reason == "busy"
    assert "shutting down" in str(outcome["error"])
    assert wait_all_gone([started["pid"]], 10.0) == []


def test_a_compiler_bug_is_an_internal_error_logged_with_its_traceback() -> None:
    svc, log = make_service("tests.server.fake_compilers:recursing")
    try:
        with pytest.raises(RequestError, match="internal error in planner test while compiling <test>: "
                                               "RecursionError") as info:
            compile_sysadmin(svc, sysadmin_instance(3))
        assert info.value.reason == "internal" and "not necessarily of the RDDL" in str(info.value)
        failed = log.of("compile_failed")
        assert len(failed) == 1 and "RecursionError" in failed[0]["traceback"]
        assert "in _recurse" in failed[0]["traceback"]
        assert not log.of("compile_refused")            # never reported as bad RDDL
    finally:
        svc.close()


def test_a_compile_beyond_compile_memory_mb_is_refused() -> None:
    svc, log = make_service("tests.server.fake_compilers:hungry", compile_memory_mb=1024)
    try:
        with pytest.raises(RequestError, match=r"needs more than 1024 MiB of memory") as info:
            compile_sysadmin(svc, sysadmin_instance(3))
        assert info.value.reason == "limit"
    finally:
        svc.close()


def test_the_largest_shipped_instances_are_within_the_default_limits() -> None:
    from planner.rddl import catalog, compile_text
    from planner.rddl.limits import check_parsed
    from planner.rddl.parse import parse
    from server.compiler import compile_limits

    limits = compile_limits(DaemonSettings(planner_id="x"))
    for domain in catalog.domains():
        files = catalog.find(f"{domain}_inst_mdp__10")
        check_parsed(parse(files.domain_path.read_text(), files.instance_path.read_text()), limits)
    files = catalog.find("crossing_traffic_inst_mdp__10")            # the most table entries of all 80
    compile_text(files.domain_path.read_text(), files.instance_path.read_text(), limits=limits)
