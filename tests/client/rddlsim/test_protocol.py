"""Framing, XML messages, naming and task splitting of the competition-server protocol."""

from __future__ import annotations

import base64
import socket
import threading
import time
from pathlib import Path

import pytest

from client.rddlsim.protocol import (
    ActionError,
    Channel,
    ProtocolError,
    ReplyTimeout,
    RoundEnd,
    RoundInit,
    ServerClosed,
    ServerErrorMessage,
    SessionEnd,
    SessionInit,
    Turn,
    actions_message,
    decode_task,
    ground_name,
    parse_server_message,
    round_request,
    session_request,
    split_ground_name,
    split_task,
)
from tests.client.rddlsim.fakes import canonical, load_recording

DOMAINS = Path(__file__).resolve().parents[3] / "rddl_domains" / "ippc2011"


class ChunkSocket:
    """A socket whose ``recv`` returns the given chunks one by one, then b"" (closed); records what is sent."""

    def __init__(self, chunks: list[bytes]) -> None:
        self.chunks = list(chunks)
        self.sent: list[bytes] = []
        self.options: list[tuple[int, int, int]] = []

    def setsockopt(self, level: int, option: int, value: int) -> None:
        self.options.append((level, option, value))

    def settimeout(self, timeout: float) -> None:
        pass

    def recv(self, size: int) -> bytes:
        return self.chunks.pop(0) if self.chunks else b""

    def sendall(self, data: bytes) -> None:
        self.sent.append(data)


MESSAGES = [b"<round-init><round-num>1</round-num></round-init>", b"<turn><turn-num>1</turn-num></turn>",
            b'<?xml version="1.0" encoding="UTF-8"?>\n<round-end><round-reward>1.5</round-reward></round-end>']


def read_all(chunks: list[bytes], framing: str, count: int) -> tuple[list[bytes], Channel]:
    channel = Channel(ChunkSocket(chunks), framing)  # type: ignore[arg-type]
    return [channel.receive(1.0, "test") for _ in range(count)], channel


@pytest.mark.parametrize("framing", ["nul", "newlines"])
def test_messages_split_across_reads_and_several_in_one_read(framing: str) -> None:
    term = b"\0" if framing == "nul" else b"\n\n\n"
    stream = b"".join(m + term for m in MESSAGES)
    bytewise = [stream[i:i + 1] for i in range(len(stream))]
    assert read_all(bytewise, framing, 3)[0] == MESSAGES
    assert read_all([stream], framing, 3)[0] == MESSAGES
    # the terminator itself split across reads
    cut = len(MESSAGES[0]) + 1
    assert read_all([stream[:cut], stream[cut:]], framing, 3)[0] == MESSAGES


@pytest.mark.parametrize("framing", ["nul", "newlines"])
def test_auto_detects_the_framing_from_the_first_reply(framing: str) -> None:
    term = b"\0" if framing == "nul" else b"\n\n\n"
    stream = b"".join(m + term for m in MESSAGES)
    got, channel = read_all([stream[:7], stream[7:]], "auto", 3)
    assert got == MESSAGES and channel.framing == framing


def test_quickack_is_rearmed_after_every_receive() -> None:
    quickack = getattr(socket, "TCP_QUICKACK", None)
    if quickack is None:
        pytest.skip("TCP_QUICKACK is Linux-only")
    stream = b"".join(m + b"\0" for m in MESSAGES)
    sock = ChunkSocket([stream[:10], stream[10:40], stream[40:]])
    channel = Channel(sock, "nul")  # type: ignore[arg-type]
    for _ in range(3):
        channel.receive(1.0, "test")
    arms = [opt for opt in sock.options if opt == (socket.IPPROTO_TCP, quickack, 1)]
    assert len(arms) == 1 + 3  # once at start, once per recv
    quiet = ChunkSocket([stream])
    Channel(quiet, "nul", quickack=False).receive(1.0, "test")  # type: ignore[arg-type]
    assert all(opt[1] != quickack for opt in quiet.options)


def test_sent_messages_carry_the_terminator_of_the_framing() -> None:
    for framing, term in (("nul", b"\0"), ("newlines", b"\n\n\n")):
        sock = ChunkSocket([])
        Channel(sock, framing).send("<round-request/>", "test")  # type: ignore[arg-type]
        assert sock.sent == [b"<round-request/>" + term]


def pair() -> tuple[socket.socket, socket.socket]:
    listener = socket.create_server(("127.0.0.1", 0))
    client = socket.create_connection(listener.getsockname()[:2])
    server, _ = listener.accept()
    listener.close()
    return client, server


def test_auto_sends_newlines_first_and_a_nul_only_when_the_server_stays_silent() -> None:
    client, server = pair()
    with client, server:
        channel = Channel(client, "auto", probe_seconds=0.2)
        channel.send("<session-request/>", "test")
        got = bytearray()

        def rddlsim_like() -> None:  # waits for the NUL, then answers NUL-framed
            server.settimeout(5)
            while not got.endswith(b"\0"):
                got.extend(server.recv(100))
            server.sendall(MESSAGES[0] + b"\0")

        thread = threading.Thread(target=rddlsim_like)
        thread.start()
        assert channel.receive(5.0, "test") == MESSAGES[0]
        thread.join(5)
        assert bytes(got) == b"<session-request/>\n\n\n\0" and channel.framing == "nul"


def test_auto_sends_no_nul_to_a_server_that_answers() -> None:
    client, server = pair()
    with client, server:
        channel = Channel(client, "auto", probe_seconds=0.5)
        channel.send("<session-request/>", "test")
        server.settimeout(5)
        assert server.recv(100) == b"<session-request/>\n\n\n"
        server.sendall(MESSAGES[1] + b"\n\n\n")
        assert channel.receive(5.0, "test") == MESSAGES[1] and channel.framing == "newlines"
        channel.send("<round-request/>", "test")
        assert server.recv(100) == b"<round-request/>\n\n\n"


def test_framing_errors_are_clear() -> None:
    with pytest.raises(ServerClosed, match=r"closed the connection; 5 bytes of an unterminated message.*\(test\)"):
        read_all([b"<turn"], "nul", 1)
    with pytest.raises(ServerClosed, match=r"closed the connection \(where\)"):
        Channel(ChunkSocket([]), "nul").receive(1.0, "where")  # type: ignore[arg-type]
    with pytest.raises(ProtocolError, match="exceeds 100 bytes"):
        Channel(ChunkSocket([b"x" * 60] * 3), "nul", max_message_bytes=100).receive(1.0, "w")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="framing must be one of nul, newlines, auto"):
        Channel(ChunkSocket([]), "zero")  # type: ignore[arg-type]


def test_a_silent_server_times_out_with_a_framing_hint() -> None:
    client, server = pair()
    with client, server:
        server.sendall(b"<turn>")
        start = time.monotonic()
        with pytest.raises(ReplyTimeout, match=r"within 0.3 s; 6 bytes of an unterminated.*use framing 'newlines'"):
            Channel(client, "nul").receive(0.3, "round 1")
        assert time.monotonic() - start < 5


def test_no_framing_hint_once_messages_have_arrived() -> None:
    """A server that stalls after good messages is not a framing problem: the timeout then carries no hint."""
    client, server = pair()
    with client, server:
        channel = Channel(client, "nul")
        server.sendall(MESSAGES[1] + b"\0" + b"<turn>")
        assert channel.receive(5.0, "round 1") == MESSAGES[1]
        with pytest.raises(ReplyTimeout) as caught:
            channel.receive(0.3, "round 1, turn 2")
        assert "6 bytes of an unterminated message" in str(caught.value) and "framing" not in str(caught.value)


# ------------------------------------------------------------------------------------------------------- parsing
def test_every_recorded_server_message_parses() -> None:
    counts: dict[type, int] = {}
    for entry in load_recording("random_client.log"):
        if entry.direction == "S>C" and entry.text is not None:
            message = parse_server_message(entry.text.encode("ascii"), "test")
            counts[type(message)] = counts.get(type(message), 0) + 1
    assert counts == {SessionInit: 1, RoundInit: 3, Turn: 120, RoundEnd: 3, SessionEnd: 1}


def test_recorded_messages_carry_their_fields() -> None:
    server = [e.text for e in load_recording("noop_sysadmin1_3rounds.log") if e.direction == "S>C" and e.text]
    init = parse_server_message(server[0].encode(), "t")
    assert isinstance(init, SessionInit)
    assert (init.session_id, init.num_rounds, init.time_allowed_ms) == (3, 3, 1080000.0)
    round_init = parse_server_message(server[1].encode(), "t")
    assert round_init == RoundInit(1, 2, 1079992.0, "rddlsim")
    turn = parse_server_message(server[2].encode(), "t")
    assert isinstance(turn, Turn) and turn.turn_num == 1 and turn.immediate_reward == 0.0 and turn.observed
    assert turn.fluents == {f"running(c{i})": "true" for i in range(1, 11)}
    end = parse_server_message(server[-1].encode(), "t")
    assert end == SessionEnd(478.0, 3, 1079693.0, "478.0")


def test_pyrddlgym_messages_parse() -> None:
    init = parse_server_message(b"<round-init><round-num>1</round-num><time-left>1000</time-left><rounds-left>2"
                                b"</rounds-left><sessionID>0</sessionID></round-init>", "t")
    assert init == RoundInit(1, 2, 1000.0, "pyrddlgym")
    turn = parse_server_message(b"<turn><turn-num>3</turn-num><time-left>1000</time-left><immediate-reward>-1.5"
                                b"</immediate-reward><observed-fluent><fluent-name>robot-at</fluent-name><fluent-arg>"
                                b"x1</fluent-arg><fluent-arg>y2</fluent-arg><fluent-value>true</fluent-value>"
                                b"</observed-fluent><observed-fluent><fluent-name>done</fluent-name><fluent-arg>"
                                b"</fluent-arg><fluent-value>false</fluent-value></observed-fluent></turn>", "t")
    assert isinstance(turn, Turn) and turn.immediate_reward == -1.5
    assert turn.fluents == {"robot-at(x1,y2)": "true", "done": "false"}


def test_pomdp_first_turn_has_no_observations() -> None:
    turn = parse_server_message(b"<turn><turn-num>1</turn-num><no-observed-fluents/></turn>", "t")
    assert isinstance(turn, Turn) and not turn.observed and turn.fluents == {}
    assert turn.time_left_ms is None and turn.immediate_reward is None


@pytest.mark.parametrize(("data", "error", "match"), [
    (b"\x00\xffgarbage", ProtocolError, r"malformed server message .*garbage.*\(round 2, turn 3\)"),
    (b"<turn><turn-num>1</turn-num>", ProtocolError, "malformed server message"),
    (b'<!DOCTYPE t [<!ENTITY a "aaaa">]><turn>&a;</turn>', ProtocolError, "document type"),
    (b"<error>Instance name 'nope' not found.</error>", ServerErrorMessage,
     r"server sent <error>: Instance name 'nope' not found. \(round 2, turn 3\)"),
    (b"<fatal-server-error>NO ACTIONS NODE</fatal-server-error>", ServerErrorMessage, "NO ACTIONS NODE"),
    (b"<hello/>", ProtocolError, r"unknown server message <hello>"),
    (b"<turn><time-left>1</time-left></turn>", ProtocolError, r"<turn> has no <turn-num>"),
    (b"<turn><turn-num>one</turn-num></turn>", ProtocolError, r"<turn><turn-num> is 'one', not a number"),
    (b"<turn><turn-num>1.5</turn-num></turn>", ProtocolError, r"<turn><turn-num> is 1.5, not an integer"),
    (b"<round-end><round-reward>x</round-reward></round-end>", ProtocolError, "not a number"),
    (b"<round-end><turns-used>4</turns-used></round-end>", ProtocolError, "<round-end> has no <round-reward>"),
    (b"<session-init><task>!!!</task><num-rounds>3</num-rounds></session-init>", ProtocolError, "base64"),
    (b"<turn><turn-num>1</turn-num><observed-fluent><fluent-name>a</fluent-name><fluent-value>true</fluent-value>"
     b"</observed-fluent><observed-fluent><fluent-name>a</fluent-name><fluent-value>true</fluent-value>"
     b"</observed-fluent></turn>", ProtocolError, "sends the fluent a twice"),
])
def test_malformed_server_messages(data: bytes, error: type, match: str) -> None:
    with pytest.raises(error, match=match):
        parse_server_message(data, "round 2, turn 3")


# ------------------------------------------------------------------------------------------------------- writing
def test_client_messages_are_well_formed() -> None:
    request = session_request("sysadmin_inst_mdp__1", "me & you")
    assert canonical(request) == ("session-request", "sysadmin_inst_mdp__1", True, True, "rddl")
    assert "no-header" not in request and "me &amp; you" in request
    assert canonical(round_request()) == ("round-request", "yes")
    assert canonical(actions_message([])) == ("actions", frozenset())
    assert canonical(actions_message(["reboot(c1)", "move-north", "set(x1,y2)"])) == ("actions", frozenset({
        ("reboot", ("c1",), "true"), ("move-north", (), "true"), ("set", ("x1", "y2"), "true")}))


def test_ground_names_round_trip() -> None:
    assert ground_name("alive", ["x1", "y2"]) == "alive(x1,y2)" and ground_name("move-north", []) == "move-north"
    assert split_ground_name("alive(x1, y2)") == ("alive", ("x1", "y2"))
    assert split_ground_name("move-north") == ("move-north", ())
    for bad in ("reboot(c1", "re boot(c1)", "reboot(c<1)", "", "reboot((c1))"):
        with pytest.raises(ActionError, match="not"):
            split_ground_name(bad)


# ------------------------------------------------------------------------------------------------------- task
@pytest.mark.parametrize("domain", ["sysadmin", "elevators", "crossing_traffic", "game_of_life"])
@pytest.mark.parametrize("separator", ["\n\n", ""])
def test_split_task_recovers_domain_and_instance(domain: str, separator: str) -> None:
    domain_text = (DOMAINS / domain / "domain.rddl").read_text()
    instance_text = (DOMAINS / domain / "instance1.rddl").read_text()
    task = split_task(domain_text + separator + instance_text)
    assert task.domain_text.rstrip() == domain_text.rstrip()
    assert task.instance_text.strip() == instance_text.strip()


def test_split_task_errors() -> None:
    with pytest.raises(ProtocolError, match="no complete RDDL domain block"):
        split_task("// comment { only\ninstance x { }")
    with pytest.raises(ProtocolError, match="no instance"):
        split_task("domain d { types { t : object; }; }\n")


def test_recorded_task_decodes_to_the_sysadmin_files() -> None:
    init = next(e.text for e in load_recording("noop_sysadmin1_3rounds.log") if e.direction == "S>C")
    encoded = init.split("<task>")[1].split("</task>")[0]
    assert len(encoded) == 2804 and len(base64.b64decode(encoded)) == 2102
    text = base64.b64decode(encoded).decode()
    task = decode_task(encoded)
    assert task.domain_text.rstrip().endswith("}") and task.instance_text.startswith("non-fluents nf_sysadmin")
    assert text.replace("\n", "") == (task.domain_text + task.instance_text).replace("\n", "")
    assert "CONNECTED(c10,c2);" in task.instance_text and "instance sysadmin_inst_mdp__1" in task.instance_text
