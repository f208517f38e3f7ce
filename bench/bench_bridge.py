"""Round-trip latency and throughput of the faulty link (all faults off) vs raw zenoh.

Two zenoh peer sessions on loopback, in one process.  Ping-pong: session A publishes a
message, session B's subscriber publishes it back, A's subscriber wakes the sender.

* raw:  ``publisher.put(bytes)`` / ``declare_subscriber`` with the same encoded payload
* link: ``FaultyLink.send(key, msg)`` (encode, sign, fault pipeline, publish) and
  ``FaultyLink.subscribe`` (the receive gate: size, CRC, schema, HMAC tag, source, ranges,
  replay window; counters) on both sides, as the live processes use it (signed with the
  physical role's key; ``--unsigned``: no keys)

Both paths use the same publishers (reliable, blocking congestion control).  Rounds are
interleaved in blocks so drift affects both equally.  Run: ``python bench/bench_bridge.py``.
"""

from __future__ import annotations

import argparse
import socket
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bridge.clock import ManualClock  # noqa: E402
from bridge.link import FaultyLink  # noqa: E402
from bridge.messages import Telemetry, encode  # noqa: E402
from bridge.transport import ZenohTransport, zenoh_config  # noqa: E402
from bridge.cliargs import Parser, first_paragraph

PING, PONG = "dronetwin/bench/dbs/0/telemetry", "dronetwin/bench/dbs/1/telemetry"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def msg(i: int) -> Telemetry:
    return Telemetry(dbs=0, flight=1, step=i, node=2, x=1.5, y=2.5, energy_used_j=1000.0, energy_return_j=50.0,
                     seq=i, t=0.0, src="physical")


class Pair:
    def __init__(self, signed: bool = True) -> None:
        from bridge.auth import KeyRing

        ring = KeyRing.from_secret(b"bench-secret-bench-secret-bench!") if signed else None
        sign = "physical" if signed else None
        self.seq = 0
        ep = f"tcp/127.0.0.1:{free_port()}"
        self.a = ZenohTransport(zenoh_config(listen=[ep]), name="a")
        self.b = ZenohTransport(zenoh_config(connect=[ep]), name="b")
        self.clock = ManualClock()
        self.got = threading.Event()
        self.count = 0
        self.target = 0
        self.mode = "raw"
        # raw path
        self.a.subscribe(PONG, self._raw_back)
        self.b.subscribe(PING, lambda k, p: self.b.publish(PONG, p) if self.mode == "raw" else None)
        # link path (subscribers on other keys so the two paths never see each other)
        self.la = FaultyLink("air", "down", None, self.clock, transport=self.a, endpoint="a", keys=ring, sign=sign)
        self.lb = FaultyLink("air", "up", None, self.clock, transport=self.b, endpoint="b", keys=ring, sign=sign)
        self.la.subscribe(PONG + "/l", self._link_back)
        self.lb.subscribe(PING + "/l", lambda k, m: self.lb.send(PONG + "/l", m))
        for key in (PING, PING + "/l"):
            while not self.a.has_subscribers(key):
                self.got.wait(0.01)
        for key in (PONG, PONG + "/l"):
            while not self.b.has_subscribers(key):
                self.got.wait(0.01)

    def _raw_back(self, key: str, payload: bytes) -> None:
        self.count += 1
        if self.count >= self.target:
            self.got.set()

    def _link_back(self, key: str, m: object) -> None:
        self.count += 1
        if self.count >= self.target:
            self.got.set()

    def rtt(self, mode: str, n: int) -> list[float]:
        self.mode = mode
        payload = encode(msg(0))
        self.make(n)
        out = []
        for i in range(n):
            self.count, self.target = 0, 1
            self.got.clear()
            t0 = time.perf_counter()
            if mode == "raw":
                self.a.publish(PING, payload)
            else:
                self.la.send(PING + "/l", self.next_msg())
            if not self.got.wait(5.0):
                raise RuntimeError("lost a ping")
            out.append(time.perf_counter() - t0)
        return out

    def next_msg(self) -> Telemetry:
        """A fresh sequence number every time (the receive gate drops replays); the messages
        are made before the timing starts (the raw path's payload is made before it, too)."""
        self.seq += 1
        return self.msgs[self.seq]

    def make(self, n: int) -> None:
        self.msgs = [msg(i) for i in range(self.seq + n + 1)]

    def throughput(self, mode: str, n: int) -> float:
        """Round trips per second with a window of n in flight (one-way messages = 2x)."""
        self.mode = mode
        payload = encode(msg(0))
        self.make(n)
        self.count, self.target = 0, n
        self.got.clear()
        t0 = time.perf_counter()
        for i in range(n):
            if mode == "raw":
                self.a.publish(PING, payload)
            else:
                self.la.send(PING + "/l", self.next_msg())
        if not self.got.wait(60.0):
            raise RuntimeError(f"throughput run lost messages ({self.count}/{n})")
        return n / (time.perf_counter() - t0)

    def close(self) -> None:
        self.la.close()
        self.lb.close()
        self.b.close()
        self.a.close()


def main(argv: list[str] | None = None) -> int:
    ap = Parser(description=first_paragraph(__doc__))
    ap.add_argument("--rounds", type=int, default=4000, help="round trips per path (default 4000)")
    ap.add_argument("--burst", type=int, default=5000, help="messages per throughput run (default 5000)")
    ap.add_argument("--unsigned", action="store_true", help="the link without keys (no signing, no tag check)")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    pair = Pair(signed=not args.unsigned)
    try:
        pair.rtt("raw", 200)
        pair.rtt("link", 200)  # warm-up
        raw, link = [], []
        block = 250
        for _ in range(max(1, args.rounds // block)):
            raw += pair.rtt("raw", block)
            link += pair.rtt("link", block)
        tp_raw = [pair.throughput("raw", args.burst) for _ in range(3)]
        tp_link = [pair.throughput("link", args.burst) for _ in range(3)]
        stats = pair.la.stats()
    finally:
        pair.close()
    r50, r99 = np.quantile(raw, [0.5, 0.99]) * 1e6
    l50, l99 = np.quantile(link, [0.5, 0.99]) * 1e6
    print(f"round trip over loopback zenoh, {len(raw)} rounds per path, payload {len(encode(msg(0)))} bytes")
    print(f"{'path':<22}{'p50 (us)':>10}{'p99 (us)':>10}{'round trips/s':>16}")
    print(f"{'raw zenoh put/sub':<22}{r50:>10.1f}{r99:>10.1f}{np.median(tp_raw):>16.0f}")
    print(f"{'faulty link, no fault':<22}{l50:>10.1f}{l99:>10.1f}{np.median(tp_link):>16.0f}")
    print(f"{'ratio link/raw':<22}{l50 / r50:>10.2f}{l99 / r99:>10.2f}{np.median(tp_raw) / np.median(tp_link):>16.2f}")
    tp_ratio = np.median(tp_raw) / np.median(tp_link)
    print(f"goals: p50 ratio <= 1.2 -> {'met' if l50 / r50 <= 1.2 else 'NOT met'}; throughput within 3x of raw -> "
          f"{'met' if tp_ratio <= 3 else 'NOT met'}; link counters: sent={stats['sent']} "
          f"delivered={pair.la.stats()['delivered']}, refused={sum(pair.la.stats()['rejected'].values())}")
    print(f"bench time {time.perf_counter() - t_start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
