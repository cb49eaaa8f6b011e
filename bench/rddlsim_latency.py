"""Turn round-trip of the rddlsim bridge's Channel with and without TCP_QUICKACK re-armed after each receive.

A loopback server imitates rddlsim's writes: Nagle on (no TCP_NODELAY) and an 8 KiB buffered output stream, so a
message over 8 KiB leaves in two writes, and round-init is followed at once by turn 1. Without QUICKACK the second
write waits for the client's delayed ACK (~40 ms on Linux). Prints the median and 90th percentile per case.

    .venv/bin/python bench/rddlsim_latency.py [--turns 60] [--sizes 2000,11000,16000]
"""

from __future__ import annotations

import argparse
import socket
import statistics
import threading
import time

from client.rddlsim.protocol import Channel

BUFFER = 8192


def serve(listener: socket.socket, size: int, turns: int, pair: bool) -> None:
    """Answer each client message with a ``size``-byte turn, written the way a Java BufferedOutputStream does."""
    conn, _ = listener.accept()
    with conn:
        body = b"<turn>" + b"x" * max(0, size - 13) + b"</turn>" + b"\0"
        small = b"<round-init><round-num>1</round-num></round-init>\0"
        buffer = b""
        for _ in range(turns):
            while b"\0" not in buffer:
                chunk = conn.recv(65536)
                if not chunk:
                    return
                buffer += chunk
            buffer = buffer.split(b"\0", 1)[1]
            if pair:  # round-init then turn 1: two flushes back to back
                conn.sendall(small)
            for start in range(0, len(body), BUFFER):
                conn.sendall(body[start:start + BUFFER])


def measure(size: int, turns: int, quickack: bool, pair: bool) -> list[float]:
    with socket.create_server(("127.0.0.1", 0)) as listener:
        thread = threading.Thread(target=serve, args=(listener, size, turns, pair), daemon=True)
        thread.start()
        with socket.create_connection(listener.getsockname()[:2]) as sock:
            channel = Channel(sock, "nul", quickack=quickack)
            times = []
            for _ in range(turns):
                start = time.perf_counter()
                channel.send("<actions/>", "bench")
                if pair:
                    channel.receive(10.0, "bench")
                channel.receive(10.0, "bench")
                times.append(time.perf_counter() - start)
        thread.join(10)
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--turns", type=int, default=60)
    parser.add_argument("--sizes", default="2000,11000,16000", help="turn sizes in bytes (comma-separated)")
    args = parser.parse_args()
    print(f"{'case':<34} {'quickack':>8} {'median ms':>10} {'p90 ms':>8}")
    cases = [(f"turn of {int(s)} bytes", int(s), False) for s in args.sizes.split(",")]
    cases.append(("round-init + turn of 2000 bytes", 2000, True))
    for label, size, pair in cases:
        for quickack in (True, False):
            times = sorted(measure(size, args.turns, quickack, pair))
            p90 = times[int(0.9 * (len(times) - 1))]
            print(f"{label:<34} {str(quickack):>8} {1e3 * statistics.median(times):>10.2f} {1e3 * p90:>8.2f}")


if __name__ == "__main__":
    main()
