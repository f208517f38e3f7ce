"""Run-time fault injection: the control plane of the links.

Endpoint side -- every process that owns FaultyLinks runs one :class:`ControlAgent`::

    agent = ControlAgent(transport, fleet, links=[air_up, air_down], endpoint="twin")
    ...
    agent.close()

It subscribes to ``dronetwin/<fleet>/link/*/control`` and, for each :class:`LinkControl`
naming one of its links, applies it at once (inside the transport's callback, so well within
100 ms wall time) and publishes a :class:`LinkAck` per link direction touched on
``dronetwin/<fleet>/link/<link>/ack``.  Actions:

* ``set``: ``spec = {"up": {...}, "down": {...}}`` -- each direction present is replaced by
  ``LinkSpec.from_mapping(mapping)`` (an empty mapping = a perfect link).  A bad mapping is
  not applied; the ack carries ``error``.
* ``clear``: restores each named direction's baseline (the scenario's spec);
  ``spec = {"up": {}, ...}`` selects directions, an empty spec means both.
* ``show``: acks with the spec in force.
* ``stats``: publishes :class:`LinkStats` (``FaultyLink.stats()``) on ``.../link/<link>/stats``.

The control plane bypasses the faults (a partition can always be healed).  With a
:class:`~bridge.auth.KeyRing`, a ``set`` or ``clear`` is applied only when signed with the
``operator`` key; ``show`` and ``stats`` only read, and are answered unsigned or signed; the
agent signs its replies with its own role's key.  Every payload passes the agent's
:class:`~bridge.auth.Gate` (refusals counted by cause in :meth:`ControlAgent.plane_stats`,
which also carries the gates the process registers with :meth:`ControlAgent.add_gate`: the
lockstep barrier's and presence's).

Client side -- :class:`ControlClient` (used by the ``bridge`` CLI) publishes a request and
collects the replies carrying its ``request_id`` for a short wait.
"""

from __future__ import annotations

import collections
import threading
import time
import uuid
from typing import Any, Iterable, Mapping

from . import keys
from .auth import Gate, KeyRing
from .errors import ConfigError
from .faults import LinkSpec
from .keys import DIRECTIONS
from .link import FaultyLink
from .messages import LinkAck, LinkControl, LinkStats, encode

#: the pseudo-link whose stats are the process's non-link gates (control, clock, presence)
PLANE = "control"

ACTIONS = ("set", "clear", "show", "stats")


def _read_only(msg: Any) -> bool:
    """show / stats requests only read: they may come unsigned."""
    return isinstance(msg, LinkControl) and msg.action in ("show", "stats")


class ControlAgent:
    """Applies link-control messages to this process's links and acknowledges them."""

    def __init__(self, transport: Any, fleet: str, links: Iterable[FaultyLink], endpoint: str,
                 clock: Any = None, alive: bool = True, keyring: KeyRing | None = None) -> None:
        self.transport = transport
        self.fleet = keys.chunk(fleet, "fleet", wildcard=False)
        self.endpoint = keys.chunk(endpoint, "endpoint", wildcard=False)
        self.links: list[FaultyLink] = list(links)
        self.clock = clock
        self.counters: collections.Counter = collections.Counter()
        self._lock = threading.Lock()
        self._seq = 0
        self.keyring = keyring
        self._signer = keyring.signer(self.endpoint) if keyring is not None and self.endpoint in keyring else None
        self.gate = Gate(keyring, None, counters=self.counters)
        self._gates: dict[str, Gate] = {"control": self.gate}
        self._sub = transport.subscribe(keys.link_control(fleet, "*"), self._on_control)
        if alive and hasattr(transport, "declare_token"):
            transport.declare_token(keys.liveliness(fleet, endpoint))

    def add_link(self, link: FaultyLink) -> None:
        self.links.append(link)

    def _now(self) -> float:
        return self.clock.now() if self.clock is not None else 0.0

    def _next_seq(self) -> int:
        with self._lock:
            self._seq += 1
            return self._seq

    def add_gate(self, name: str, gate: Gate) -> None:
        """Report another gate of this process (e.g. ``clock``, ``hello``) in :meth:`plane_stats`."""
        self._gates[name] = gate

    def plane_stats(self) -> dict:
        """Accepted and refused payloads (by cause) of each non-link gate of the process."""
        return {name: {"accepted": int(g.counters.get("accepted", 0)), "rejected": g.rejected()}
                for name, g in self._gates.items()}

    def _on_control(self, key: str, payload: bytes) -> None:
        msg = self.gate.open(payload, ("operator",), unsigned_ok=_read_only)
        if msg is None:
            return
        if not isinstance(msg, LinkControl) or key != keys.link_control(self.fleet, msg.link) \
                or msg.action not in ACTIONS:
            self.counters["rejected"] += 1
            return
        if msg.link == PLANE:
            if msg.action == "stats":
                self._publish(keys.link_stats(self.fleet, PLANE),
                              LinkStats(link=PLANE, endpoint=f"{self.endpoint}/{PLANE}",
                                        counters={"gates": self.plane_stats()}, request_id=msg.request_id))
            return
        for link in self.links:  # ``air`` names every DBS's air link (air.<id>) too
            if link.name == msg.link or keys.family(link.name) == msg.link:
                self._apply(link, msg)

    def _apply(self, link: FaultyLink, msg: LinkControl) -> None:
        spec_table = msg.spec if isinstance(msg.spec, Mapping) else {}
        bad_dirs = [d for d in spec_table if d not in DIRECTIONS]
        error = ""
        if bad_dirs:
            error = f"unknown direction(s) {bad_dirs}; use up / down"
        if msg.action == "stats":
            counters = {**link.stats(), "endpoint": self._ident(link)}
            self._publish(keys.link_stats(self.fleet, msg.link),
                          LinkStats(link=link.name, endpoint=self._ident(link), counters=counters,
                                    request_id=msg.request_id))
            self.counters["stats"] += 1
            return
        if msg.action == "set":
            if link.direction not in spec_table and not error:
                return
            if not error:
                mapping = spec_table[link.direction]
                try:
                    link.set_spec(LinkSpec.from_mapping(mapping, f"control.{link.name}.{link.direction}"))
                    self.counters["applied"] += 1
                except ConfigError as exc:
                    error = str(exc)
        elif msg.action == "clear":
            if spec_table and link.direction not in spec_table and not error:
                return
            if not error:
                link.clear()
                self.counters["applied"] += 1
        if error:
            self.counters["rejected"] += 1
        spec = link.spec
        self._publish(keys.link_ack(self.fleet, msg.link),
                      LinkAck(link=link.name, endpoint=self._ident(link), spec_hash=spec.spec_hash(),
                              spec=spec.to_mapping(), direction=link.direction, request_id=msg.request_id,
                              error=error))

    def _ident(self, link: FaultyLink) -> str:
        return f"{self.endpoint}/{link.name}/{link.direction}"

    def _publish(self, key: str, msg: Any) -> None:
        import dataclasses

        msg = dataclasses.replace(msg, seq=self._next_seq(), t=self._now(), src=self.endpoint)
        self.transport.publish(key, encode(msg, self._signer))

    def publish_stats(self) -> None:
        """Publish every link's counters on its stats key (for periodic reporting)."""
        for link in self.links:
            self._publish(keys.link_stats(self.fleet, link.name),
                          LinkStats(link=link.name, endpoint=self._ident(link),
                                    counters={**link.stats(), "endpoint": self._ident(link)}))

    def close(self) -> None:
        self._sub.close()


class ControlClient:
    """Publishes link-control requests and collects the endpoints' replies."""

    def __init__(self, transport: Any, fleet: str, src: str = "operator", keyring: KeyRing | None = None) -> None:
        """``keyring``: sign requests with its ``operator`` key (needed for ``set`` and
        ``clear``); replies are shown as they come (they only inform)."""
        self.transport = transport
        self.fleet = keys.chunk(fleet, "fleet", wildcard=False)
        self.src = src
        self._signer = keyring.signer("operator") if keyring is not None and "operator" in keyring else None
        import time as _time

        self._seq = _time.time_ns() // 1000  # a new client's numbers are above any earlier one's

    def request(self, link: str, action: str, spec: Mapping[str, Any] | None = None, wait: float = 0.5,
                expect: int | None = None) -> list[Any]:
        """Send one request; return the replies (LinkAck, or LinkStats for ``stats``), one per endpoint."""
        if action not in ACTIONS:
            raise ConfigError(f"unknown action {action!r}")
        keys.chunk(link, "link name", wildcard=False)
        rid = uuid.uuid4().hex[:12]
        reply_key = keys.link_stats(self.fleet, link) if action == "stats" else keys.link_ack(self.fleet, link)
        replies: dict[str, Any] = {}
        cond = threading.Condition()

        gate = Gate(None, None, replay=False)

        def on_reply(key: str, payload: bytes) -> None:
            msg = gate.open(payload)
            if msg is None:
                return
            if getattr(msg, "request_id", None) == rid:
                with cond:
                    replies.setdefault(msg.endpoint, msg)
                    cond.notify_all()

        sub = self.transport.subscribe(reply_key, on_reply)
        try:
            self._seq += 1
            payload = encode(LinkControl(link=link, spec=dict(spec or {}), action=action, request_id=rid,
                                         seq=self._seq, t=0.0, src=self.src), self._signer)
            control_key = keys.link_control(self.fleet, link)
            deadline = time.monotonic() + wait
            has_subs = getattr(self.transport, "has_subscribers", None)
            with cond:
                # wait until some endpoint's subscription is known, then publish; republish until a reply
                while has_subs is not None and not has_subs(control_key) and time.monotonic() < deadline:
                    cond.wait(0.01)
                next_send = 0.0
                while True:
                    now = time.monotonic()
                    if not replies and now >= next_send:
                        self.transport.publish(control_key, payload)
                        next_send = now + 0.2
                    if now >= deadline or (expect is not None and len(replies) >= expect):
                        break
                    cond.wait(min(deadline, next_send if not replies else deadline) - now)
        finally:
            sub.close()
        return sorted(replies.values(), key=lambda m: m.endpoint)

    def set(self, link: str, specs: Mapping[str, LinkSpec], wait: float = 0.5, expect: int | None = None) -> list:
        return self.request(link, "set", {d: s.to_mapping() for d, s in specs.items()}, wait, expect)

    def clear(self, link: str, directions: Iterable[str] = DIRECTIONS, wait: float = 0.5,
              expect: int | None = None) -> list:
        return self.request(link, "clear", {d: {} for d in directions}, wait, expect)

    def show(self, link: str, wait: float = 0.5, expect: int | None = None) -> list:
        return self.request(link, "show", {}, wait, expect)

    def stats(self, link: str, wait: float = 0.5, expect: int | None = None) -> list:
        return self.request(link, "stats", {}, wait, expect)
