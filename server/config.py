"""Daemon settings and the Zenoh configuration they go with.

One JSON5 file configures both. The Zenoh part is zenoh's own configuration (read with ``zenoh.Config.from_file``,
so every zenoh key works: TLS, user/password, access control, ...). The daemon's own settings live in the same
file under ``plugins/ippc``, a section zenoh keeps but ignores (plugin loading is off in a library session)::

    {
      mode: "peer",
      listen: { endpoints: ["tcp/127.0.0.1:7447"] },
      plugins: { ippc: { agent: "vbp", options: { lookahead: 9 }, workers: 2, session_ttl: 900 } },
    }

Precedence: built-in defaults < file < command line. Whatever the file says, multicast and gossip scouting are
turned off unless the file enables them explicitly, and a session that neither listens nor connects listens on
``tcp/127.0.0.1:7447``.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import socket
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from planner.agents.exact import DEFAULT_MAX_STATES
from planner.errors import IPPCError
from server.fairshare import Priority, SharePolicy
from server.protocol import DEFAULT_MAX_JSON, DEFAULT_MAX_PAYLOAD

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
KEY_PREFIX = "ippc/planner"
_ID = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")
_IDENTITY = re.compile(r"^[A-Za-z0-9_.@\-]{1,64}$")


class ConfigError(IPPCError, ValueError):
    """A setting or the configuration file is invalid; the message names the key and value."""


def zenoh_message(exc: BaseException) -> str:
    """A zenoh error's message without the Rust source location zenoh appends (`` at /...rs:123.``)."""
    return re.sub(r"\s+at\s+/\S+?\.rs:\d+\.?", "", str(exc)).strip()


def key_of(planner_id: str, leaf: str) -> str:
    """The Zenoh key ``ippc/planner/<planner_id>/<leaf>`` (``rpc`` for requests, ``alive`` for liveliness)."""
    return f"{KEY_PREFIX}/{planner_id}/{leaf}"


def rpc_key(planner_id: str, identity: str | None = None) -> str:
    """The key of ``planner_id``'s requests: ``ippc/planner/<id>/rpc``, or ``.../rpc/<identity>`` for a client that
    names its peer identity (the key its access-control rule lets it query; see ``identity_from_key``)."""
    return key_of(planner_id, "rpc" if identity is None else f"rpc/{check_identity(identity)}")


def identity_of_key(key: str) -> str | None:
    """The ``<peer>`` of a request key ``ippc/planner/<id>/rpc/<peer>``, or ``None`` (no such chunk, or not one
    ``check_identity`` accepts: wildcards never name a peer)."""
    parts = key.split("/")
    if len(parts) == 5 and "/".join(parts[:2]) == KEY_PREFIX and parts[3] == "rpc" and _IDENTITY.match(parts[4]):
        return parts[4]
    return None


def check_identity(identity: str) -> str:
    """Return ``identity`` or raise ``ConfigError``: 1-64 letters, digits, '_', '.', '@', '-' (one key chunk)."""
    if not isinstance(identity, str) or not _IDENTITY.match(identity):
        raise ConfigError(f"client identity {identity!r} must be 1-64 characters of letters, digits, "
                          "'_', '.', '@', '-'")
    return identity


def check_planner_id(planner_id: str) -> str:
    """Return ``planner_id`` or raise ``ConfigError``: 1-64 letters, digits, '_', '.', '-' (one key chunk)."""
    if not isinstance(planner_id, str) or not _ID.match(planner_id):
        raise ConfigError(f"planner id {planner_id!r} must be 1-64 characters of letters, digits, '_', '.', '-'")
    return planner_id


def default_planner_id() -> str:
    """``<host>-<pid>-<random>``, restricted to key-safe characters."""
    host = re.sub(r"[^A-Za-z0-9_.\-]", "-", socket.gethostname())[:32] or "host"
    return f"{host}-{os.getpid()}-{secrets.token_hex(2)}"


# Option ceilings of every session, by option name (whatever the agent): the largest value a client may ask for.
# ``lookahead`` is also capped by the instance's horizon. The planners' defaults are far below these.
DEFAULT_OPTION_CEILINGS: dict[str, float] = {
    "iterations": 10_000, "inner_iterations": 1_000, "anneal": 10_000, "updates": 100_000, "restarts": 32,
    "max_states": DEFAULT_MAX_STATES,
}


@dataclass(frozen=True)
class DaemonSettings:
    """Everything the daemon needs besides Zenoh. Times are seconds.

    * ``agent``/``options``: the default agent of sessions whose open message names none (or names the same
      agent); message options override these.
    * ``step_seconds``: explicit per-step budget (``None``: only ``time_left`` sets deadlines).
    * ``margin``: fraction of ``time_left / steps_left`` kept back for transport and bookkeeping.
    * ``overrun_grace``: how long after a deadline the daemon waits before answering noop.
    * ``max_step_seconds``: the longest a decision may take: the deadline of a decision whose request sets none; a
      worker still busy with one command after that long is killed.
    * ``session_ttl``: sessions unused for this long are dropped (counted from when the session became usable).
    * ``shutdown_grace``: in-flight steps get this long to finish on SIGINT/SIGTERM; the daemon exits right after.
    * ``mdp_files``: ``FactoredMDP.save()`` files served under their MDP's name (precompiled or synthetic MDPs).
    * ``agents``: extra agents, name -> ``"module:Class"``, added to the registry in every worker.
    * ``max_payload_bytes``: the largest request; ``max_json_bytes``: the largest JSON object of a request (decoded
      on a request thread; an open request's RDDL travels after it, see ``server.protocol``). Both are checked
      before anything is decoded.

    Client RDDL is compiled in separate processes (``server.compiler``), at most ``max_compiles`` at a time, each
    refused or stopped beyond ``compile_max_objects`` objects, ``compile_max_fluents`` ground state + action
    fluents, ``compile_max_table_entries`` table entries, ``compile_seconds`` or ``compile_memory_mb`` (address
    space). At most ``compile_cache_entries`` compiled instances and ``compile_cache_mb`` MiB are cached (least
    recently used first out).

    Per client (the ``client`` field of its open requests): at most ``client_sessions`` open sessions,
    ``client_inflight`` requests in progress, and sessions on at most ``client_workers`` workers (0: all workers but
    one when there are several, so that no single client can occupy every worker). ``option_ceilings`` caps option
    values by name (``lookahead`` is always capped by the instance's horizon).

    Fair share (``server.fairshare``): with ``fair_share``, a client's decisions run at a priority chosen from its
    recent CPU share (its decayed CPU seconds, half-life ``fair_half_life``, over the mean lifetime of a charge):
    normal below ``fair_light_share`` cores, lower in steps up to ``fair_heavy_share`` and above, lowest (niceness 19,
    and ``SCHED_IDLE`` with ``fair_idle``), while several clients are active (a request in progress or made within
    ``fair_half_life``); compilations run at that lowest thread priority, their process's scheduling group at their
    client's niceness (``server.fairshare``), and their CPU seconds are charged to that client.

    ``identity_from_key``: the client of a request is the last chunk of its key, ``ippc/planner/<id>/rpc/<peer>``,
    not the ``client`` field its sender chose; requests without one are refused. Only meaningful where zenoh's
    access control lets each authenticated user query only its own key (``server/examples/identity-daemon.json5``):
    then the quotas count per user, whatever names the user's programs claim.
    """

    planner_id: str = ""
    agent: str = "vbp"
    options: dict[str, Any] = field(default_factory=dict)
    workers: int = 1
    step_seconds: float | None = None
    margin: float = 0.1
    overrun_grace: float = 0.5
    max_step_seconds: float = 600.0
    session_ttl: float = 900.0
    max_sessions: int = 256
    max_payload_bytes: int = DEFAULT_MAX_PAYLOAD
    max_json_bytes: int = DEFAULT_MAX_JSON
    shutdown_grace: float = 5.0
    log_file: str | None = None
    mdp_files: tuple[str, ...] = ()
    agents: dict[str, str] = field(default_factory=dict)
    max_compiles: int = 1
    compile_seconds: float = 120.0
    compile_memory_mb: int = 2048
    compile_max_objects: int = 300
    compile_max_fluents: int = 2_000
    compile_max_table_entries: int = 1 << 24
    compile_cache_entries: int = 32
    compile_cache_mb: int = 512
    client_sessions: int = 64
    client_inflight: int = 16
    client_workers: int = 0
    option_ceilings: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_OPTION_CEILINGS))
    identity_from_key: bool = False
    fair_share: bool = True
    fair_half_life: float = 10.0
    fair_light_share: float = 0.02
    fair_heavy_share: float = 0.1
    fair_idle: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "planner_id", check_planner_id(self.planner_id or default_planner_id()))
        for name in ("workers", "max_sessions", "max_payload_bytes", "max_json_bytes", "max_compiles",
                     "compile_memory_mb", "compile_max_objects", "compile_max_fluents", "compile_max_table_entries",
                     "compile_cache_entries", "compile_cache_mb", "client_sessions", "client_inflight"):
            _check_count(name, getattr(self, name), minimum=1)
        _check_count("client_workers", self.client_workers, minimum=0)
        for name in ("overrun_grace", "max_step_seconds", "session_ttl", "shutdown_grace", "step_seconds",
                     "compile_seconds", "fair_half_life"):
            value = getattr(self, name)
            if value is None and name == "step_seconds":
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
                raise ConfigError(f"setting {name} must be a positive number of seconds, got {value!r}")
        if isinstance(self.margin, bool) or not isinstance(self.margin, (int, float)) or not 0 <= self.margin < 1:
            raise ConfigError(f"setting margin must be a fraction in [0, 1), got {self.margin!r}")
        for name in ("identity_from_key", "fair_share", "fair_idle"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"setting {name} must be true or false, got {getattr(self, name)!r}")
        light, heavy = self.fair_light_share, self.fair_heavy_share
        if any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in (light, heavy)) or \
                not 0 <= light < heavy:
            raise ConfigError(f"settings fair_light_share and fair_heavy_share must be shares of a core with "
                              f"0 <= fair_light_share < fair_heavy_share, got {light!r} and {heavy!r}")
        if not isinstance(self.options, dict):
            raise ConfigError(f"setting options must be an object, got {self.options!r}")
        if not isinstance(self.option_ceilings, dict) or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in self.option_ceilings.values()):
            raise ConfigError(f"setting option_ceilings must map option names to numbers, got {self.option_ceilings!r}")
        if isinstance(self.mdp_files, str) or not all(isinstance(v, str) for v in self.mdp_files):
            raise ConfigError(f"setting mdp_files must be a list of .npz paths, got {self.mdp_files!r}")
        object.__setattr__(self, "mdp_files", tuple(self.mdp_files))
        for path in self.mdp_files:
            if not Path(path).is_file():
                raise ConfigError(f"setting mdp_files: {path} does not exist")
        if not isinstance(self.agents, dict) or not all(isinstance(v, str) and v.count(":") == 1
                                                        for v in self.agents.values()):
            raise ConfigError(f"setting agents must map names to 'module:Class', got {self.agents!r}")

    @property
    def workers_per_client(self) -> int:
        """The number of workers one client's sessions may spread over (``client_workers`` resolved)."""
        if self.client_workers:
            return min(self.client_workers, self.workers)
        return max(1, self.workers - 1)

    @property
    def share_policy(self) -> SharePolicy | None:
        """The fair-share policy of these settings (``None`` without ``fair_share``)."""
        if not self.fair_share:
            return None
        return SharePolicy(self.fair_half_life, self.fair_light_share, self.fair_heavy_share, self.fair_idle)

    @property
    def compile_priority(self) -> Priority:
        """The priority of compilations: the lowest of a heavy client's planning."""
        return Priority(self.fair_idle, 19)

    def with_overrides(self, **overrides: Any) -> DaemonSettings:
        """A copy with the non-``None`` ``overrides`` applied.

        ``options`` are merged into the current ones, unless ``agent`` names another agent: then the current
        options (which belong to the old agent) are dropped. ``agents`` and ``option_ceilings`` are merged,
        ``mdp_files`` appended.
        """
        given = {k: v for k, v in overrides.items() if v is not None}
        if given.get("agent", self.agent) != self.agent:
            given.setdefault("options", {})
            base_options: dict[str, Any] = {}
        else:
            base_options = self.options
        if "options" in given:
            given["options"] = {**base_options, **given["options"]}
        for merged in ("agents", "option_ceilings"):
            if merged in given:
                given[merged] = {**getattr(self, merged), **given[merged]}
        if "mdp_files" in given:
            given["mdp_files"] = (*self.mdp_files, *given["mdp_files"])
        return replace(self, **given)


def _check_count(name: str, value: Any, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        kind = "a positive integer" if minimum == 1 else f"an integer >= {minimum}"
        raise ConfigError(f"setting {name} must be {kind}, got {value!r}")


def settings_from_json(section: dict[str, Any], source: str) -> DaemonSettings:
    """``DaemonSettings`` from the ``plugins/ippc`` object of a config file; unknown keys are errors."""
    if not isinstance(section, dict):
        raise ConfigError(f"{source}: plugins/ippc must be an object")
    known = {f.name for f in fields(DaemonSettings)}
    unknown = sorted(set(section) - known)
    if unknown:
        raise ConfigError(f"{source}: unknown setting(s) {', '.join(unknown)} under plugins/ippc; "
                          f"settings are {', '.join(sorted(known))}")
    if isinstance(section.get("option_ceilings"), dict):       # the file's ceilings refine the defaults
        section = {**section, "option_ceilings": {**DEFAULT_OPTION_CEILINGS, **section["option_ceilings"]}}
    return DaemonSettings(**section)


def load_config(path: str | Path | None, *, listen: list[str] | None = None, connect: list[str] | None = None,
                mode: str | None = None) -> tuple[Any, DaemonSettings]:
    """The ``zenoh.Config`` and ``DaemonSettings`` of config file ``path`` (or defaults), with CLI overrides.

    ``listen``/``connect`` replace the file's endpoints; ``mode`` is ``peer``, ``client`` or ``router``.
    """
    import zenoh

    if path is not None:
        if not Path(path).is_file():
            raise ConfigError(f"config file {path} does not exist")
        try:
            cfg = zenoh.Config.from_file(str(path))
        except zenoh.ZError as exc:
            raise ConfigError(f"config file {path}: {zenoh_message(exc)}") from None
        try:
            section = json.loads(cfg.get_json("plugins/ippc") or "null")
        except zenoh.ZError:            # the file has no plugins/ippc section
            section = None
        settings = settings_from_json(section, str(path)) if section is not None else DaemonSettings()
    else:
        cfg = zenoh.Config()
        settings = DaemonSettings()
    apply_defaults(cfg, listen=listen, connect=connect, mode=mode)
    return cfg, settings


def apply_defaults(cfg: Any, *, listen: list[str] | None = None, connect: list[str] | None = None,
                   mode: str | None = None) -> None:
    """Turn scouting off unless ``cfg`` enables it, set mode/endpoints, default to listening on loopback."""
    if mode is not None:
        if mode not in ("peer", "client", "router"):
            raise ConfigError(f"mode {mode!r} is not one of peer, client, router")
        cfg.insert_json5("mode", json.dumps(mode))
    for key in ("scouting/multicast/enabled", "scouting/gossip/enabled"):
        if json.loads(cfg.get_json(key) or "null") is not True:
            cfg.insert_json5(key, "false")
    if listen is not None:
        cfg.insert_json5("listen/endpoints", json.dumps(check_endpoints(listen, "listen")))
    if connect is not None:
        cfg.insert_json5("connect/endpoints", json.dumps(check_endpoints(connect, "connect")))
    current_mode = json.loads(cfg.get_json("mode") or '"peer"')
    listening = json.loads(cfg.get_json("listen/endpoints") or "null")
    connecting = json.loads(cfg.get_json("connect/endpoints") or "null")
    if not _explicit(listening) and not _explicit(connecting) and current_mode != "client":
        cfg.insert_json5("listen/endpoints", json.dumps([DEFAULT_ENDPOINT]))
    elif not _explicit(listening):
        cfg.insert_json5("listen/endpoints", "[]")


_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
_OTHER_PROTOCOLS = ("unixsock-stream", "unixpipe", "vsock", "serial")
_HOST_PORT = re.compile(r"^(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.\-]+):(\d{1,5})$")


def check_endpoints(endpoints: list[str], what: str) -> list[str]:
    """Return ``endpoints`` or raise ``ConfigError`` naming the first one that is not a Zenoh endpoint
    (``PROTOCOL/ADDRESS[?METADATA][#CONFIG]``; ``HOST:PORT`` addresses for the IP protocols), before zenoh parses it."""
    for text in endpoints:
        if not isinstance(text, str):
            raise ConfigError(f"{what} endpoint {text!r} is not a string")
        protocol, slash, rest = text.partition("/")
        address = re.split(r"[?#]", rest, maxsplit=1)[0]
        if not slash or protocol not in _IP_PROTOCOLS + _OTHER_PROTOCOLS or not address or any(c.isspace()
                                                                                            for c in text):
            raise ConfigError(f"{what} endpoint {text!r} is not a Zenoh endpoint: expected PROTOCOL/ADDRESS such as "
                              f"tcp/127.0.0.1:7447 (protocols: {', '.join(_IP_PROTOCOLS + _OTHER_PROTOCOLS)})")
        match = _HOST_PORT.match(address)
        if protocol in _IP_PROTOCOLS and (match is None or int(match.group(2)) > 65535):
            raise ConfigError(f"{what} endpoint {text!r}: the address {address!r} is not HOST:PORT with a port "
                              "from 0 to 65535 (e.g. tcp/127.0.0.1:7447, tcp/[::1]:7447)")
    return endpoints


def _explicit(endpoints: Any) -> bool:
    """True when an endpoints value is a non-empty list (zenoh's default is a per-mode object)."""
    return isinstance(endpoints, list) and len(endpoints) > 0
