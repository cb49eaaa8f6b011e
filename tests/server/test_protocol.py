"""The wire protocol: round trips, every malformed case with its message, and random payloads."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from server import protocol as P


def raw(**body: object) -> bytes:
    return json.dumps({"schema": P.SCHEMA, **body}).encode()


def test_requests_round_trip() -> None:
    messages = [
        P.OpenRequest(instance="sysadmin_inst_mdp__1", agent="vbp", options={"lookahead": 4, "damping": 0.5},
                      seed=3, step_seconds=1.5, client="me", timeout=30.0),
        P.OpenRequest(domain_rddl=b"domain d {}", instance_rddl="instance \u00e9 {}".encode(), client="me"),
        P.ActRequest("s1", "t1", 3, {"running(c1)": True, "running(c2)": False}, 37, 12.5),
        P.ActRequest("s1", "t1", 0, [0, 1, 2], 40),
        P.ResetRequest("s1", "t1", 7, 5), P.CloseRequest("s1", "t1"), P.StatusRequest(),
    ]
    for message in messages:
        assert P.decode_request(P.encode(message)) == message


def test_replies_round_trip() -> None:
    replies = [
        P.OpenedReply("s", "secret", "p", "i", ["a", "b"], [2, 3], ["f"], 40, "noop", {"seed": 0}),
        P.OpenedReply("s", "secret", "p", "i", ["a", "b"], [2, 3], ["f"], 40, "noop", {}, [[], ["@x", "@y", "@z"]]),
        P.OpenedReply("s", "secret", "p", "i", ["a"], [2], ["f"], 3, "thts", {}, [[]], [0.5, 1.0, 1.5]),
        P.ActionReply("s", 2, {"f": True}, 1, 0.01, {"value": 1.5, "fallback": "x"}),
        P.OkReply("s"), P.StatusReply("p", "vbp", 2, 5, 1), P.ErrorReply("bad", "step"),
        P.ErrorReply("failed", None, "planner"),
    ]
    for reply in replies:
        assert P.decode_reply(P.encode(reply)) == reply


def test_value_names_in_the_open_reply_are_backward_compatible() -> None:
    """An older daemon's open reply (no ``value_names``) decodes with ``None``, never as booleans; a reply with
    fields a client does not know (what an older client sees of ``value_names``) decodes without them."""
    old = raw(type="opened", session="s", token="t", planner="p", instance="i", state_names=["a"], cardinality=[3],
              action_fluents=["f"], horizon=5, agent="noop", options={})
    decoded = P.decode_reply(old)
    assert isinstance(decoded, P.OpenedReply) and decoded.value_names is None
    newer = json.loads(P.encode(P.OpenedReply("s", "t", "p", "i", ["a"], [3], ["f"], 5, "noop", {},
                                              [["@x", "@y", "@z"]])))
    reply = P.decode_reply(raw(**{k: v for k, v in newer.items() if k != "schema"}, future_field=[1]))
    assert isinstance(reply, P.OpenedReply) and reply.value_names == [["@x", "@y", "@z"]]


def test_encode_makes_numpy_and_non_finite_values_json() -> None:
    reply = P.ActionReply("s", 0, {"f": bool(np.True_)}, int(np.int64(1)), 0.1,
                          {"value": np.float64(np.nan), "arr": np.arange(2), "n": np.int32(4), "b": np.bool_(True)})
    body = json.loads(P.encode(reply))
    assert body["diagnostics"] == {"value": None, "arr": [0, 1], "n": 4, "b": True}
    assert body["schema"] == P.SCHEMA and body["type"] == "action"


@pytest.mark.parametrize(("payload", "match", "field"), [
    (b"\xff\xfe", "not UTF-8", None),
    (b"{not json", "not valid JSON", None),
    (b"[1, 2]", "must be a JSON object, got list", None),
    (b'{"type": "status"}', "unsupported schema version None", "schema"),
    (b'{"schema": 1, "type": "status"}', "unsupported schema version 1", "schema"),
    (b'{"schema": true, "type": "status"}', "unsupported schema version True", "schema"),
    (raw(type="teleport"), "unknown message type 'teleport'", "type"),
    (raw(), "unknown message type None", "type"),
    (raw(type="status", extra=1), "unknown field", "extra"),
    (raw(type="open"), "needs 'instance'", "instance"),
    (raw(type="open", domain_text="d"), "needs both 'domain_text' and 'instance_text'", "instance_text"),
    (raw(type="open", domain_size=1, instance_size=0), "nothing follows the JSON object", "domain_size"),
    (raw(type="open", domain_size=1, instance_size=1) + b"\0abc", "3 bytes of RDDL follow", "instance_size"),
    (raw(type="open", domain_size=-1, instance_size=2) + b"\0a", "'domain_size' must be an integer >= 0",
     "domain_size"),
    (raw(type="open", domain_text="d", instance_text="i", domain_size=0, instance_size=0) + b"\0",
     "as JSON strings or after the JSON object, not both", "domain_text"),
    (raw(type="open", instance="a", domain_size=1, instance_size=1) + b"\0ab", "not both", "instance"),
    (raw(type="status") + b"\0x", "a status request has nothing after its JSON object", None),
    (raw(type="open", instance="a", domain_text="d", instance_text="i"), "not both", "instance"),
    (raw(type="open", instance=3), "'instance' must be a non-empty string, got 3", "instance"),
    (raw(type="open", instance="a", options=[1]), "'options' must be an object", "options"),
    (raw(type="open", instance="a", options={"k": [1]}), "option 'k' must be a boolean, number or string",
     "options.k"),
    (raw(type="open", instance="a", seed=-1), "'seed' must be an integer >= 0, got -1", "seed"),
    (raw(type="open", instance="a", step_seconds=0), "'step_seconds' must be a finite number of seconds > 0",
     "step_seconds"),
    (raw(type="act", step=0, state={}, steps_left=1), "'session' must be a non-empty string", "session"),
    (raw(type="act", session="s", token="t", step=-1, state={}, steps_left=1), "'step' must be an integer >= 0",
     "step"),
    (raw(type="act", session="s", token="t", step=1.5, state={}, steps_left=1), "'step' must be an integer", "step"),
    (raw(type="act", session="s", token="t", step=True, state={}, steps_left=1), "'step' must be an integer", "step"),
    (raw(type="act", session="s", token="t", step=0, state={}, steps_left=0), "'steps_left' must be an integer >= 1",
     "steps_left"),
    (raw(type="act", session="s", token="t", step=0, state="x", steps_left=1), "'state' must be an object", "state"),
    (raw(type="act", session="s", token="t", step=0, state={}, steps_left=1, time_left=-1.0),
     "'time_left' must be a finite number of seconds >= 0", "time_left"),
    (b'{"schema": 2, "type": "act", "session": "s", "token": "t", "step": 0, "state": {}, "steps_left": 1, '
     b'"time_left": NaN}',
     "NaN is not allowed", None),
    (raw(type="reset", session="s", token="t", step="3"), "'step' must be an integer", "step"),
    (raw(type="close"), "'session' must be a non-empty string", "session"),
    (raw(type="close", session="s"), "'token' must be a non-empty string", "token"),
    (raw(type="act", session="s", step=0, state={}, steps_left=1), "'token' must be a non-empty string", "token"),
    (raw(type="reset", session="s", token="t" * 65), "'token' is longer than 64 characters", "token"),
    (raw(type="open", instance="a", timeout=0), "'timeout' must be a finite number of seconds > 0", "timeout"),
    (b"[" * 30_000 + b"]" * 30_000, "nested too deeply", None),       # within max_json_bytes
    (b'{"schema": 2, "type": "act", "step": 1' + b"0" * 5000 + b"}", "not acceptable JSON", None),
])
def test_malformed_requests_name_the_problem(payload: bytes, match: str, field: str | None) -> None:
    with pytest.raises(P.ProtocolError, match=match) as info:
        P.decode_request(payload)
    assert info.value.field == field


def test_oversized_payload_is_refused_before_parsing() -> None:
    payload = raw(type="open", domain_text="x" * 2000, instance_text="y")
    with pytest.raises(P.ProtocolError, match=r"payload of \d+ bytes exceeds the limit of 1000 bytes"):
        P.decode_request(payload, max_bytes=1000)


def test_rddl_travels_after_the_json_object_and_is_not_decoded(monkeypatch: pytest.MonkeyPatch) -> None:
    domain, instance = b"domain d { \xff }", b"instance i {" + b"x" * 500_000 + b"}"      # not even UTF-8
    payload = P.encode(P.OpenRequest(domain_rddl=domain, instance_rddl=instance, client="me"))
    assert payload.endswith(b"\0" + domain + instance)
    decoded_lengths: list[int] = []
    loads = json.loads

    def recording_loads(text: str, **kwargs: object) -> object:
        decoded_lengths.append(len(text))
        return loads(text, **kwargs)

    monkeypatch.setattr(P.json, "loads", recording_loads)
    request = P.decode_request(payload)
    assert isinstance(request, P.OpenRequest)
    assert (request.domain_rddl, request.instance_rddl, request.client) == (domain, instance, "me")
    assert decoded_lengths == [payload.index(b"\0")] and decoded_lengths[0] < 200     # only the JSON object


def test_rddl_as_json_strings_decodes_to_the_same_bytes() -> None:
    request = P.decode_request(raw(type="open", domain_text="domain d {}", instance_text="instance \u00e9 {}"))
    assert request == P.OpenRequest(domain_rddl=b"domain d {}", instance_rddl="instance \u00e9 {}".encode())


def test_a_json_object_over_max_json_bytes_is_refused_before_decoding(monkeypatch: pytest.MonkeyPatch) -> None:
    def no_loads(*args: object, **kwargs: object) -> object:
        raise AssertionError("json.loads was called")

    payload = raw(type="open", domain_text="x" * 5000, instance_text="y")
    monkeypatch.setattr(P.json, "loads", no_loads)
    with pytest.raises(P.ProtocolError, match=r"JSON object of the request is over 1000 bytes \(max_json_bytes\): "
                                              "send RDDL texts after it"):
        P.decode_request(payload, max_json_bytes=1000)
    framed = P.encode(P.OpenRequest(domain_rddl=b"d" * 5000, instance_rddl=b"i"))   # the same texts, after the object
    monkeypatch.undo()
    assert isinstance(P.decode_request(framed, max_json_bytes=1000), P.OpenRequest)


NAMES = ("a(x1)", "b", "level")
CARD = (2, 2, 3)


def test_state_vector_accepts_both_forms() -> None:
    assert P.state_vector({"a(x1)": True, "b": False, "level": 2}, NAMES, CARD).tolist() == [1, 0, 2]
    assert P.state_vector([1, 0, 2], NAMES, CARD).tolist() == [1, 0, 2]
    assert P.state_vector([True, False, 1], NAMES, CARD).tolist() == [1, 0, 1]


@pytest.mark.parametrize(("state", "match", "field"), [
    ({"a(x1)": True, "b": False, "level": 2, "zz": True}, "unknown state fluent.*'zz'", "state"),
    ({"a(x1)": True, "level": 2}, "missing state fluent.*'b'", "state"),
    ({"a(x1)": 1, "b": False, "level": 2}, r"state fluent a\(x1\) must be a boolean, got 1", "state.a(x1)"),
    ({"a(x1)": "true", "b": False, "level": 2}, "must be a boolean, got 'true'", "state.a(x1)"),
    ({"a(x1)": True, "b": False, "level": 3}, "state value 3 of level is outside 0..2", "state.level"),
    ({"a(x1)": True, "b": False, "level": True}, "level is multi-valued", "state.level"),
    ([1, 0], "state list has 2 values, expected 3", "state"),
    ([1, 2, 0], r"state value 2 of b \(position 1\) is outside 0..1", "state.b"),
    ([1, 0, 1.0], "must be a boolean, got 1.0", "state.level"),
])
def test_state_vector_names_bad_fluents_and_values(state: object, match: str, field: str) -> None:
    with pytest.raises(P.ProtocolError, match=match) as info:
        P.state_vector(state, NAMES, CARD)  # type: ignore[arg-type]
    assert info.value.field == field


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=8),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=12)
field_names = st.sampled_from(["schema", "type", "session", "step", "state", "steps_left", "time_left", "instance",
                               "domain_text", "instance_text", "agent", "options", "seed", "step_seconds", "x"])
messages = st.fixed_dictionaries(
    {"schema": st.one_of(st.just(1), json_values),
     "type": st.one_of(st.sampled_from(["open", "act", "reset", "close", "status"]), json_values)},
).flatmap(lambda base: st.dictionaries(field_names, json_values, max_size=6).map(lambda extra: {**extra, **base}))


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_random_bytes_raise_only_protocol_errors(payload: bytes) -> None:
    try:
        P.decode_request(payload)
    except P.ProtocolError:
        pass


@settings(max_examples=300, deadline=None)
@given(messages)
def test_random_messages_decode_or_raise_protocol_errors(message: dict) -> None:
    try:
        request = P.decode_request(json.dumps(message).encode())
    except P.ProtocolError as exc:
        assert str(exc)
        return
    assert P.decode_request(P.encode(request)) == request    # whatever decodes, re-encodes to itself
    if isinstance(request, P.ActRequest):
        try:
            P.state_vector(request.state, NAMES, CARD)
        except P.ProtocolError:
            pass
