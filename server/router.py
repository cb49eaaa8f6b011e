"""A Zenoh router in Python, for sites without ``zenohd``: a session opened in router mode routes for its clients.

``ippc router --listen tcp/0.0.0.0:7447`` lets daemons and clients on other machines meet through it, exactly as
through ``zenohd`` (the ``eclipse/zenoh`` image); TLS and credentials come from its ``--config`` file.
"""

from __future__ import annotations

import signal
import sys
import threading
from typing import Any, TextIO

from server.config import ConfigError, zenoh_message

ROUTER_READY = "IPPC-ROUTER-READY"


def run_router(cfg: Any, *, ready_stream: TextIO | None = None) -> int:
    """Route until SIGINT/SIGTERM; prints ``IPPC-ROUTER-READY <endpoints>`` once listening."""
    import zenoh

    cfg.insert_json5("mode", '"router"')
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            session = zenoh.open(cfg)
        except zenoh.ZError as exc:
            raise ConfigError(f"cannot start the router: {zenoh_message(exc)}") from None
        with session:
            print(f"{ROUTER_READY} {cfg.get_json('listen/endpoints')}", file=ready_stream or sys.stdout, flush=True)
            while not stop.wait(0.2):
                pass
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0
