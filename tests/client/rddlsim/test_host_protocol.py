"""``ippc host`` speaks rddlsim: the recorded PROST and noop sessions driven as client scripts against it get replies
framed as rddlsim frames them (``<no-header/>``: no declaration, no NUL, back to back; otherwise declaration and NUL),
in order, with the recorded messages' fields; and the numbers are written as Java writes them."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from client.rddlsim.host_messages import java_double, java_long
from client.results.store import Store
from tests.client.rddlsim.fakes import load_recording
from tests.client.rddlsim.hosting import RawClient, next_event, running_host

INSTANCE = "sysadmin_inst_mdp__1"
IPPC_LIMIT = 1080.0  # the recordings' time-allowed: 1080000.0 ms


def shape(root: ET.Element) -> list[str]:
    """The child tags of a message in order (runs of observed-fluent kept), what rddlsim's layout fixes."""
    return [child.tag for child in root]


def fluents(root: ET.Element) -> set[tuple[str, tuple[str, ...]]]:
    return {(el.findtext("fluent-name") or "", tuple(a.text or "" for a in el.findall("fluent-arg")))
            for el in root.findall("observed-fluent")}


FIXED = {"session-init": ("num-rounds", "time-allowed"), "round-init": ("round-num", "round-left"),
         "turn": ("turn-num",), "round-end": ("instance-name", "client-name", "round-num", "turns-used"),
         "session-end": ("instance-name", "rounds-used", "client-name")}


def drive(address: tuple[str, int], recording: str, no_header: bool) -> tuple[list[bytes], list[ET.Element]]:
    """Send the recording's client messages in order, reading after each the server messages the protocol says
    follow it; returns our replies and the recorded ones."""
    entries = load_recording(recording)
    sent = [e.text for e in entries if e.direction == "C>S" and e.text is not None]
    recorded = [ET.fromstring(e.text.encode()) for e in entries if e.direction == "S>C" and e.text is not None]
    client = RawClient(address, no_header=no_header)
    replies: list[bytes] = []
    try:
        for text in sent:
            client.send(text)
            while True:
                message = client.receive()
                assert message is not None, f"the server closed after {len(replies)} replies"
                replies.append(message)
                tag = ET.fromstring(message).tag
                if tag in ("session-init", "turn", "session-end"):
                    break
                if tag == "round-end" and len(replies) < len(recorded) and recorded[len(replies)].tag != "session-end":
                    break
        assert client.closed_by_server(), "rddlsim closes the connection after session-end"
    finally:
        client.close()
    return replies, recorded


@pytest.mark.parametrize(("recording", "no_header"), [("prost_sysadmin1_2rounds.log", True),
                                                      ("noop_sysadmin1_3rounds.log", False)])
def test_a_recorded_client_gets_rddlsims_replies_in_rddlsims_framing(tmp_path: Path, recording: str,
                                                                     no_header: bool) -> None:
    rounds = 2 if "prost" in recording else 3
    with running_host(tmp_path / "h.sqlite", [INSTANCE], rounds=rounds, time_limit=IPPC_LIMIT) as server:
        replies, recorded = drive(server.address, recording, no_header)  # the framing is checked by RawClient
        next_event(server, "session-end")
    ours = [ET.fromstring(r) for r in replies]
    assert [r.tag for r in ours] == [r.tag for r in recorded]
    for mine, theirs in zip(ours, recorded, strict=True):
        assert shape(mine) == shape(theirs), mine.tag
        for tag in FIXED[mine.tag]:
            assert mine.findtext(tag) == theirs.findtext(tag), (mine.tag, tag)
        if mine.tag == "turn":
            assert fluents(mine) == fluents(theirs)
            assert {el.findtext("fluent-value") for el in mine.findall("observed-fluent")} <= {"true", "false"}
    assert ours[0].findtext("session-id") == ours[-1].findtext("session-id") == "1"  # the first connection
    # the PROST session was the recording server's first too, and its domain file is the one we ship (the noop
    # recording's has another revision of sysadmin's reward line): its session-init byte for byte
    if no_header:
        assert replies[0].decode() == next(e.text for e in load_recording(recording) if e.direction == "S>C")
    # the rewards: turn k+1 carries R(s_k, a_k); they add up to each round-end, the round-ends to the total
    total, immediate = 0.0, []
    for message in ours:
        if message.tag == "turn" and message.findtext("turn-num") != "1":
            immediate.append(float(message.findtext("immediate-reward") or "nan"))
        elif message.tag == "round-end":
            immediate.append(float(message.findtext("immediate-reward") or "nan"))
            assert sum(immediate) == pytest.approx(float(message.findtext("round-reward") or "nan"))
            total += float(message.findtext("round-reward") or "nan")
            immediate = []
    assert float(ours[-1].findtext("total-reward") or "nan") == pytest.approx(total)
    with Store(tmp_path / "h.sqlite") as store:
        (run,) = store.runs()
        assert run.key.agent == "host:" + (recorded[-1].findtext("client-name") or "")
        stored = store.episodes(run_id=run.id)
        assert [e.status for e in stored] == ["ok"] * rounds
        assert sum(e.total or 0.0 for e in stored) == pytest.approx(total)
        ends = [m for m in ours if m.tag == "round-end"]
        assert [float(m.findtext("round-reward") or "nan") for m in ends] == [e.total for e in stored]


@pytest.mark.parametrize(("value", "java"), [(0.0, "0.0"), (-0.0, "-0.0"), (10.0, "10.0"), (9.25, "9.25"),
                                             (-0.75, "-0.75"), (1080000.0, "1080000.0"), (1e7, "1.0E7"),
                                             (12345678.5, "1.23456785E7"), (5e-4, "5.0E-4"), (0.001, "0.001"),
                                             (-2.5e-5, "-2.5E-5"), (654.25, "654.25"), (1e21, "1.0E21")])
def test_numbers_are_written_as_java_writes_doubles(value: float, java: str) -> None:
    assert java_double(value) == java


def test_longs_truncate_toward_zero() -> None:
    assert [java_long(v) for v in (1071011.7, -44.9, 0.0)] == ["1071011", "-44", "0"]
