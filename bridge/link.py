"""The faulty link: one named link direction between a transport and the application.

Sender side::

    link = FaultyLink("air", "down", spec, clock, rng_seed=7, transport=tr, endpoint="twin")
    link.send(keys.actuation(fleet, 0), msg)     # faults applied, delivery scheduled

Receiver side (the same class; a process usually builds one FaultyLink per link direction it
takes part in, and uses ``send`` and/or ``subscribe`` on it)::

    link.subscribe(keys.actuation(fleet, "*"), lambda key, msg: ...)

Scheduling is in scenario time: a message sent at ``t`` with delay ``d`` leaves when the clock
reaches ``t + d``.  On a :class:`~bridge.clock.ManualClock` the link registers itself so every
``clock.set``/``clock.advance`` delivers what became due (and ``pump()`` does it by hand); on any
other clock a delivery thread sleeps until the next due time.  A message that is due at once
(no delay, nothing queued) is published inline by ``send``.

Randomness: one ``numpy.random.SeedSequence(rng_seed)`` spawns an independent generator per
fault (loss, bursts, noise, corruption, delay, duplication), so the same seed gives the same
fault pattern, and switching one fault on does not change the pattern of another.

Authentication: a link built with ``keys`` (a :class:`~bridge.auth.KeyRing`) and ``sign``
(a key id) signs what it sends with that key, after the value noise (a noisy reading is
still the sender's) and before the byte corruption (a corrupted payload fails its CRC).  Its
receiving side passes every payload through one :class:`~bridge.auth.Gate`: size, CRC,
schema, the tag of a key id the subscription accepts, ``src`` against the key,
:meth:`~bridge.messages.Message.validate` with the link's ``limits``, and a replay window per
source.  Only then does the callback see the message.

``stats()`` counters (sender side): ``sent`` (send calls), ``transmitted`` (copies published),
``transmitted_distinct`` (messages published at least once: a duplicate copy is not counted),
``transmitted_intact`` (of those, the ones not corrupted: what a receiver can attribute to
this sender), ``dropped`` by cause (``partition``, ``loss``, ``burst``, ``queue``),
``corrupted``, ``noised``, ``duplicated``, ``delay_p50``/``delay_p99`` (scheduled one-way delay,
s), ``queued`` (in flight).  Receiver side: ``received`` (payloads off the wire),
``delivered`` (accepted, handed to the callback), ``rejected`` by cause (the gate's:
``oversize``, ``checksum``, ``schema``, ``unsigned``, ``unknown_key``, ``bad_tag``,
``wrong_source``, ``invalid``, ``replay``), ``decode_errors`` (oversize + checksum + schema;
``checksum_errors`` is the CRC part), ``auth_errors`` (unsigned + unknown_key + bad_tag +
wrong_source), ``duplicates`` (a source's seq seen again: a network duplicate or a replay,
dropped), ``reordered`` (seq lower than the highest seen from that source, delivered),
``callback_errors``, ``age_p50``/``age_p99`` (receiver clock minus the message's ``t``, s).
"""

from __future__ import annotations

import collections
import dataclasses
import heapq
import itertools
import threading
from typing import Any, Callable, Iterable

import numpy as np

from .auth import Gate
from .clock import ManualClock
from .faults import LinkSpec
from .keys import DIRECTIONS, chunk
from .messages import Limits, Message, encode

_SAMPLES = 200_000


def _quantiles(samples: collections.deque) -> tuple[float | None, float | None]:
    if not samples:
        return None, None
    arr = np.fromiter(samples, dtype=float, count=len(samples))
    p50, p99 = np.quantile(arr, [0.5, 0.99])
    return float(p50), float(p99)


class _SourceTrack:
    """Per-source receive bookkeeping: highest seq (for ``reordered``) and handled count."""

    __slots__ = ("max_seq", "count")

    def __init__(self) -> None:
        self.count = 0
        self.max_seq: int | None = None


class Faults:
    """The random draws of a link's faults, one generator each (seeded from the link's seed, so a
    link's faults are the same in every run): loss, Gilbert-Elliott bursts, value noise,
    corruption, delay, duplication."""

    def __init__(self, rng_seed: int) -> None:
        rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(rng_seed).spawn(6)]
        self._loss, self._ge, self._noise, self._corrupt, self._delay, self._dup = rngs
        self._ge_bad = False

    def lost(self, spec: LinkSpec) -> str | None:
        """Why this message is lost (``partition``, ``loss``, ``burst``), or None."""
        if spec.partition:
            return "partition"
        if spec.loss > 0 and self._loss.random() < spec.loss:
            return "loss"
        if spec.ge_p > 0 and self._ge_lost(spec):
            return "burst"
        return None

    def _ge_lost(self, spec: LinkSpec) -> bool:
        """Advance the Gilbert-Elliott chain one message; True if this message is lost."""
        rng = self._ge
        if self._ge_bad:
            if rng.random() < spec.ge_r:
                self._ge_bad = False
        elif rng.random() < spec.ge_p:
            self._ge_bad = True
        p_ok = spec.ge_h if self._ge_bad else spec.ge_k
        return rng.random() >= p_ok

    def noised(self, msg: Message, spec: LinkSpec) -> Message | None:
        """``msg`` with the spec's Gaussian value noise on its float fields, or None if none applies."""
        names = set(msg.float_fields())
        changes: dict[str, Any] = {}
        rng = self._noise
        for fname, sigma in spec.noise:
            if fname not in names or sigma == 0:
                continue
            value = getattr(msg, fname)
            if isinstance(value, float):
                changes[fname] = value + float(rng.normal(0.0, sigma))
            elif value and isinstance(value[0], list):
                changes[fname] = [(np.asarray(row) + rng.normal(0.0, sigma, len(row))).tolist() for row in value]
            else:
                changes[fname] = (np.asarray(value, dtype=float) + rng.normal(0.0, sigma, len(value))).tolist()
        return dataclasses.replace(msg, **changes) if changes else None

    def corrupts(self, spec: LinkSpec) -> bool:
        return spec.corrupt > 0 and self._corrupt.random() < spec.corrupt

    def corrupted(self, payload: bytes) -> bytes:
        """``payload`` with one byte flipped."""
        buf = bytearray(payload)
        pos = int(self._corrupt.integers(len(buf)))
        buf[pos] ^= int(self._corrupt.integers(1, 256))
        return bytes(buf)

    def copies(self, spec: LinkSpec) -> int:
        return 2 if spec.duplicate > 0 and self._dup.random() < spec.duplicate else 1

    def delay(self, spec: LinkSpec) -> float:
        rng = self._delay
        if spec.delay_dist == "constant":
            d = spec.delay
        elif spec.delay_dist == "uniform":
            d = spec.delay + rng.uniform(-spec.jitter, spec.jitter)
        elif spec.delay_dist == "normal":
            d = spec.delay + rng.normal(0.0, spec.jitter)
        else:  # pareto: Lomax extra delay
            d = spec.delay + spec.jitter * rng.pareto(spec.pareto_alpha)
        return max(0.0, float(d))


class FaultyLink:
    """One direction of a named link, applying a :class:`LinkSpec` in scenario time."""

    def __init__(self, name: str, direction: str, spec: LinkSpec | None, clock: Any, rng_seed: int = 0,
                 transport: Any = None, endpoint: str = "", keys: Any = None, sign: str | None = None,
                 limits: Limits | None = None) -> None:
        self.name = chunk(name, "link name", wildcard=False)
        if direction not in DIRECTIONS:
            raise ValueError(f"direction must be one of {DIRECTIONS}, got {direction!r}")
        self.direction = direction
        self.clock = clock
        self.transport = transport
        self.endpoint = endpoint or f"{name}/{direction}"
        self.baseline = spec if spec is not None else LinkSpec()
        self._spec = self.baseline
        self.rng_seed = rng_seed
        self._faults = Faults(rng_seed)
        self._lock = threading.RLock()
        self._cond = threading.Condition(self._lock)
        self._heap: list[tuple[float, int, str, bytes, bool, bool]] = []
        self._order = itertools.count()
        self._last_due = -float("inf")
        self._busy_until = -float("inf")
        self._closed = False
        self._thread: threading.Thread | None = None
        self._subs: list[Any] = []
        self._sources: dict[str, _SourceTrack] = {}
        self._delays: collections.deque = collections.deque(maxlen=_SAMPLES)
        self._ages: collections.deque = collections.deque(maxlen=_SAMPLES)
        self._c = collections.Counter()
        self._signer = keys.signer(sign) if sign else None
        self.time_origin = 0.0
        """Scenario time from which contact windows are counted (see LinkSpec.contact_period)."""
        self.gate = Gate(keys, limits, counters=self._c, lock=self._lock)
        self._manual = isinstance(clock, ManualClock)
        if self._manual:
            clock.add_listener(self.pump, self.next_due)

    # ------------------------------------------------------------------ spec
    @property
    def spec(self) -> LinkSpec:
        return self._spec

    def set_spec(self, spec: LinkSpec) -> None:
        """Replace the faults in force (takes effect for the next send)."""
        with self._lock:
            self._spec = spec
            self._cond.notify_all()

    def clear(self) -> None:
        """Restore the baseline spec (the one the link was built with)."""
        self.set_spec(self.baseline)

    # ------------------------------------------------------------------ sending
    def send(self, key: str, msg: Message) -> bool:
        """Apply the faults to ``msg`` and schedule it on ``key``. Returns False if dropped."""
        if self.transport is None:
            raise RuntimeError("this link has no transport")
        spec = self._spec
        with self._lock:
            self._c["sent"] += 1
            cause = self._faults.lost(spec)
            if cause is not None:
                return self._drop(cause)
            noised = self._faults.noised(msg, spec) if spec.noise else None
            if noised is not None:
                msg = noised
                self._c["noised"] += 1
            payload = encode(msg, self._signer)
            corrupted = self._faults.corrupts(spec)
            if corrupted:
                self._c["corrupted"] += 1
                payload = self._faults.corrupted(payload)
            copies = self._faults.copies(spec)
            if copies == 2:
                self._c["duplicated"] += 1
            if spec.is_clean or (not spec.has_timing and not self._heap):
                self._c["transmitted"] += copies
                self._c["transmitted_distinct"] += 1
                self._c["transmitted_intact"] += not corrupted
                inline = True
            else:
                inline = False
                now = self.clock.now()
                first = True
                for _ in range(copies):
                    if spec.queue_limit and len(self._heap) >= spec.queue_limit:
                        self._drop("queue")
                        continue
                    self._schedule(key, payload, now, spec, first=first, intact=not corrupted)
                    first = False
        if inline:
            for _ in range(copies):
                self._delays.append(0.0)
                self.transport.publish(key, payload)
            return True
        self._kick()
        return True

    def _drop(self, cause: str) -> bool:
        self._c["dropped_" + cause] += 1
        return False

    def _schedule(self, key: str, payload: bytes, now: float, spec: LinkSpec, first: bool = True,
                  intact: bool = True) -> None:
        depart = now
        if spec.rate_msgs > 0 or spec.rate_bytes > 0:
            tx = (1.0 / spec.rate_msgs if spec.rate_msgs > 0 else 0.0) + \
                 (len(payload) / spec.rate_bytes if spec.rate_bytes > 0 else 0.0)
            depart = max(now, self._busy_until) + tx
            self._busy_until = depart
        if spec.contact_period > 0:  # store and forward: wait for the next contact window
            depart = self.time_origin + spec.next_open(depart - self.time_origin)
        due = depart + self._faults.delay(spec)
        if not spec.reorder:
            due = max(due, self._last_due)
        self._last_due = max(self._last_due, due)
        self._delays.append(due - now)
        heapq.heappush(self._heap, (due, next(self._order), key, payload, first, intact))

    # ------------------------------------------------------------------ delivery
    def next_due(self) -> float | None:
        """Scenario time of the next scheduled delivery, or None."""
        heap = self._heap
        return heap[0][0] if heap else None

    def pending(self) -> int:
        return len(self._heap)

    def pump(self) -> int:
        """Publish every message due by ``clock.now()``, in due order. Returns how many."""
        now = self.clock.now()
        out = []
        with self._lock:
            while self._heap and self._heap[0][0] <= now:
                _, _, key, payload, first, intact = heapq.heappop(self._heap)
                out.append((key, payload))
                self._c["transmitted_distinct"] += first
                self._c["transmitted_intact"] += first and intact
            self._c["transmitted"] += len(out)
        for key, payload in out:
            self.transport.publish(key, payload)
        return len(out)

    def _kick(self) -> None:
        if self._manual:
            if self._heap and self._heap[0][0] <= self.clock.now():
                self.pump()
            return
        with self._lock:
            if self._thread is None and not self._closed:
                self._thread = threading.Thread(target=self._run, name=f"link-{self.endpoint}", daemon=True)
                self._thread.start()
            self._cond.notify_all()

    def _run(self) -> None:
        scale = getattr(self.clock, "time_scale", 1.0)
        while True:
            with self._lock:
                if self._closed:
                    return
                if not self._heap:
                    self._cond.wait()
                    continue
                wait = (self._heap[0][0] - self.clock.now()) / scale
                if wait > 0:
                    self._cond.wait(timeout=min(wait, 1.0))
                    continue
            try:
                self.pump()
            except Exception as exc:  # keep the delivery thread alive (e.g. transport closing)
                self._c["publish_errors"] += 1
                if self._closed:
                    return
                del exc

    # ------------------------------------------------------------------ receiving
    def subscribe(self, keyexpr: str, callback: Callable[[str, Message], object],
                  accept: Iterable[str] | None = None, rule: Callable[[Message], bool] | None = None) -> Any:
        """Check what arrives on ``keyexpr`` (the link's :class:`~bridge.auth.Gate`, for the key
        ids ``accept``: None means any the link's ring holds; ``rule``: the key's own rule, see
        :meth:`~bridge.auth.Gate.open`) and call ``callback(key, msg)`` with what passes.

        Nothing escapes: refusals are counted by cause, callback exceptions are counted
        (``callback_errors``).
        """
        if self.transport is None:
            raise RuntimeError("this link has no transport")
        accept = None if accept is None else tuple(accept)

        def on_payload(key: str, payload: bytes) -> None:
            msg = self.gate.open(payload, accept, rule=rule)
            if msg is None:
                return
            with self._lock:
                track = self._sources.get(msg.src)
                if track is None:
                    track = self._sources[msg.src] = _SourceTrack()
                if track.max_seq is not None and msg.seq < track.max_seq:
                    self._c["reordered"] += 1
                if track.max_seq is None or msg.seq > track.max_seq:
                    track.max_seq = msg.seq
                self._ages.append(self.clock.now() - msg.t)
                self._c["delivered"] += 1
            try:
                callback(key, msg)
            except Exception:  # the application's problem, counted, never escapes
                with self._lock:
                    self._c["callback_errors"] += 1
            with self._lock:  # counted once the application has handled it (see received_from)
                track.count += 1

        sub = self.transport.subscribe(keyexpr, on_payload)
        self._subs.append(sub)
        return sub

    def received_from(self, src: str) -> int:
        """Payloads from header ``src`` that passed the gate (so authenticated, valid and not a
        replay) and whose callback has returned: what a lockstep barrier compares with
        ``src``'s ``transmitted_intact`` count, so a step starts only after the application has
        handled everything sent before it.  A third party's payloads never count."""
        with self._lock:
            track = self._sources.get(src)
            return track.count if track is not None else 0

    # ------------------------------------------------------------------ stats
    COUNTERS = ("sent", "transmitted", "transmitted_distinct", "transmitted_intact", "dropped_partition",
                "dropped_loss", "dropped_burst", "dropped_queue", "corrupted", "noised", "duplicated", "publish_errors",
                "received", "delivered", "decode_errors", "checksum_errors", "auth_errors", "duplicates", "reordered",
                "callback_errors")
    _DERIVED = {"decode_errors": ("oversize", "checksum", "schema"), "checksum_errors": ("checksum",),
                "auth_errors": ("unsigned", "unknown_key", "bad_tag", "wrong_source"), "duplicates": ("replay",)}

    def count(self, name: str) -> int:
        """One counter of :meth:`stats` (e.g. ``transmitted_distinct``), without the delay and
        age quantiles :meth:`stats` computes: what a lockstep barrier reads at every step."""
        if name not in self.COUNTERS:
            raise KeyError(f"no link counter {name!r} (one of {', '.join(self.COUNTERS)})")
        with self._lock:
            if name in self._DERIVED:
                return sum(int(self._c.get("rejected_" + c, 0)) for c in self._DERIVED[name])
            return int(self._c.get(name, 0))

    def stats(self) -> dict[str, Any]:
        """Counters of this link endpoint (see module docstring)."""
        with self._lock:
            c = dict(self._c)
            delays = collections.deque(self._delays)
            ages = collections.deque(self._ages)
            queued = len(self._heap)
        out: dict[str, Any] = {"link": self.name, "direction": self.direction, "endpoint": self.endpoint}
        for name in self.COUNTERS:
            derived = self._DERIVED.get(name)
            out[name] = sum(int(c.get("rejected_" + x, 0)) for x in derived) if derived else int(c.get(name, 0))
        out["rejected"] = {cause: int(c.get("rejected_" + cause, 0)) for cause in Gate.CAUSES}
        out["dropped"] = {cause: out[f"dropped_{cause}"] for cause in ("partition", "loss", "burst", "queue")}
        out["queued"] = queued
        out["delay_p50"], out["delay_p99"] = _quantiles(delays)
        out["age_p50"], out["age_p99"] = _quantiles(ages)
        out["spec_hash"] = self._spec.spec_hash()
        return out

    def delay_samples(self) -> np.ndarray:
        """The scheduled one-way delays of the most recent sends (s)."""
        with self._lock:
            return np.asarray(self._delays, dtype=float)

    def age_samples(self) -> np.ndarray:
        """Receiver-side ages (receiver clock minus message t) of recent deliveries (s)."""
        with self._lock:
            return np.asarray(self._ages, dtype=float)

    def reset_stats(self) -> None:
        with self._lock:
            self._c.clear()
            self._delays.clear()
            self._ages.clear()
            self._sources.clear()
        self.gate.reset()

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        """Stop the delivery thread and undeclare subscriptions (the transport stays open)."""
        with self._lock:
            self._closed = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for sub in self._subs:
            sub.close()
        self._subs.clear()
        if self._manual:
            self.clock.remove_listener(self.pump, self.next_due)

    def __enter__(self) -> "FaultyLink":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
