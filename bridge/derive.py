"""Derived channels in Foxglove's own schemas, for a recording and for a live view.

From the fleet's messages (decoded and checked; with a KeyRing also authenticated, each kind
from the role that sends it, :data:`SIGNED_BY`: an operator's key draws nothing) a
:class:`Deriver` makes, per message, Foxglove messages (``foxglove.messages``, protobuf) on these
topics, with ``F`` the fleet and ``D`` the DBS id:

| topic | schema | from | what |
|---|---|---|---|
| ``/dronetwin/F/dbs/D/position`` | ``foxglove.LocationFix`` | telemetry | the DBS on a map (local metres placed at :data:`ORIGIN_LATLON`) |
| ``/dronetwin/F/dbs/D/track`` | ``foxglove.SceneUpdate`` | telemetry | the DBS (a sphere) and its flight's track (a line), frame ``area`` (metres) |
| ``/dronetwin/F/clusters`` | ``foxglove.SceneUpdate`` | requests reports, telemetry | each cluster site (a cylinder, red while requests are pending) with its count of pending requests |
| ``/dronetwin/F/dbs/D/actuation`` | ``foxglove.Log`` | actuations | one line per next-hop command |
| ``/dronetwin/F/links`` | JSON, schema ``dronetwin.LinkCounters`` (jsonschema) | clock ticks and acks, link stats | per endpoint and link, the payloads sent intact so far (plot them) |

Foxglove has no schema for named counters, so the link counters are a JSON channel with a
JSON Schema, which Foxglove's Plot panel reads without custom code.  Cluster sites are the
scenario's when given (``sites``), else learned from telemetry (the DBS's position at each node
it reaches).  "Pending" = users announced in the flight's request reports minus users served
there (the latest telemetry).  Timestamps are the receive wall time; scenario time is in each
message's text or metadata.

A sink is ``sink(topic, schema, message_encoding, data, log_time_ns)``; :class:`View` is one
that serves the channels on foxglove-sdk's websocket server.
"""

from __future__ import annotations

import json
import math
import threading
from typing import Any, Callable

from .errors import DecodeError

#: where the area's local origin (x = y = 0 metres) is put on a map
ORIGIN_LATLON = (0.0, 0.0)
TRACK_POINTS = 256  # points of a track kept per DBS (one flight has a handful)
_M_PER_DEG = 111_320.0

LINK_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema", "title": "dronetwin.LinkCounters",
    "description": "Per endpoint (role) and link/direction, payloads sent intact so far (clock ticks and acks), "
                   "or one endpoint's link counters (bridge stats replies)",
    "type": "object",
    "properties": {"t": {"type": "number", "description": "scenario time, s"},
                   "source": {"type": "string", "description": "clock_tick, clock_ack or link_stats"},
                   "endpoint": {"type": "string"},
                   "transmitted": {"type": "object", "additionalProperties": {"type": "number"}},
                   "counters": {"type": "object", "additionalProperties": {"type": "number"}}},
}

Sink = Callable[[str, Any, str, bytes, int], None]

#: with a KeyRing, who (a message's ``src``, which its key vouches for) may send each kind drawn
SIGNED_BY = {"telemetry": ("physical",), "requests": ("physical",), "actuation": ("twin",),
             "clock_tick": ("physical",), "clock_ack": ("twin",), "link_stats": ("physical", "twin")}


def latlon(x: float, y: float) -> tuple[float, float]:
    """Local metres (x east, y north) to degrees around :data:`ORIGIN_LATLON` (equirectangular)."""
    lat0, lon0 = ORIGIN_LATLON
    lat = lat0 + y / _M_PER_DEG
    return lat, lon0 + x / (_M_PER_DEG * max(math.cos(math.radians(lat0)), 1e-6))


class Deriver:
    """Turns the fleet's payloads into Foxglove messages for its sinks (thread-safe)."""

    def __init__(self, fleet: str, sites: Any = None, keyring: Any = None, limits: Any = None) -> None:
        from .auth import Gate

        self.fleet = fleet
        self.sinks: list[Sink] = []
        self._lock = threading.Lock()
        # authentic is enough to be drawn: a sender numbers each of its links on its own, so one
        # replay window per source (a receiver's) would refuse one link's numbers after another's
        self._gate = Gate(keyring, limits, replay=False) if keyring is not None else None
        self.limits = limits
        self.sites: dict[int, tuple[float, float]] = {}  # node (1..C) -> x, y
        if sites is not None:
            for i, (x, y) in enumerate(sites):
                self.sites[i + 1] = (float(x), float(y))
        self._given_sites = sites is not None
        self._track: dict[int, list] = {}
        self._track_flight: dict[int, int] = {}
        self._announced: dict[int, set] = {}  # cluster node -> users announced (current flight)
        self._served: dict[int, float] = {}
        self._flight = None
        self._sent: dict[str, dict] = {}
        self.refused = 0
        self._schemas: dict[str, Any] = {}

    def add_sink(self, sink: Sink) -> None:
        self.sinks.append(sink)

    # ------------------------------------------------------------------ input
    def _open(self, key: str, payload: bytes) -> Any:
        from .messages import decode

        if self._gate is not None:
            msg = self._gate.open(payload, ("physical", "sensing", "twin"))
            if msg is not None and msg.src not in SIGNED_BY.get(msg.kind, (msg.src,)):
                return None  # authentic, but not from the role that sends this kind
            return msg
        try:
            return decode(payload).validate(self.limits)
        except DecodeError:
            return None

    def feed(self, key: str, payload: bytes, t_ns: int) -> None:
        msg = self._open(key, payload)
        if msg is None:
            self.refused += 1
            return
        handler = getattr(self, "_on_" + msg.kind, None)
        if handler is not None:
            with self._lock:
                out = handler(msg, t_ns)
            for topic, fox in out:
                self._emit(topic, fox, t_ns)

    def _emit(self, topic: str, msg: Any, t_ns: int) -> None:
        if isinstance(msg, dict):
            import foxglove

            schema = self._schemas.get("links")
            if schema is None:
                schema = self._schemas["links"] = foxglove.Schema(name="dronetwin.LinkCounters",
                                                                  encoding="jsonschema",
                                                                  data=json.dumps(LINK_SCHEMA).encode())
            data, enc = json.dumps(msg).encode(), "json"
        else:
            name = type(msg).__name__
            schema = self._schemas.get(name)
            if schema is None:
                schema = self._schemas[name] = type(msg).get_schema()
            data, enc = msg.encode(), "protobuf"
        for sink in self.sinks:
            sink(topic, schema, enc, data, t_ns)

    # ------------------------------------------------------------------ helpers
    def _root(self) -> str:
        return f"/dronetwin/{self.fleet}"

    @staticmethod
    def _stamp(t_ns: int) -> Any:
        from foxglove.messages import Timestamp

        return Timestamp(t_ns // 1_000_000_000, t_ns % 1_000_000_000)

    def _new_flight(self, flight: int) -> None:
        if flight != self._flight:
            self._flight = flight
            self._announced = {}
            self._served = {}

    def _clusters(self, t_ns: int) -> tuple[str, Any]:
        from foxglove.messages import (Color, CylinderPrimitive, Pose, Quaternion, SceneEntity, SceneUpdate,
                                       TextPrimitive, Vector3)

        entities = []
        for node, (x, y) in sorted(self.sites.items()):
            pending = max(0, len(self._announced.get(node, ())) - int(self._served.get(node, 0)))
            color = Color(r=0.9, g=0.2, b=0.1, a=0.8) if pending else Color(r=0.2, g=0.6, b=0.9, a=0.6)
            h = 50.0 + 20.0 * pending
            pose = Pose(position=Vector3(x=x, y=y, z=h / 2), orientation=Quaternion(w=1.0))
            entities.append(SceneEntity(
                timestamp=self._stamp(t_ns), frame_id="area", id=f"cluster-{node}",
                cylinders=[CylinderPrimitive(pose=pose, size=Vector3(x=1000.0, y=1000.0, z=h), bottom_scale=1.0,
                                             top_scale=1.0, color=color)],
                texts=[TextPrimitive(pose=Pose(position=Vector3(x=x, y=y, z=h + 60), orientation=Quaternion(w=1.0)),
                                     billboard=True, font_size=14.0, scale_invariant=True,
                                     color=Color(r=1, g=1, b=1, a=1), text=f"cluster {node}: {pending} pending")]))
        return f"{self._root()}/clusters", SceneUpdate(entities=entities)

    # ------------------------------------------------------------------ kinds
    def _on_telemetry(self, m: Any, t_ns: int) -> list:
        from foxglove.messages import (Color, KeyValuePair, LinePrimitive, LinePrimitiveLineType, LocationFix,
                                       Point3, Pose, Quaternion, SceneEntity, SceneUpdate, SpherePrimitive, Vector3)

        self._new_flight(m.flight)
        if m.node > 0 and not self._given_sites:
            self.sites.setdefault(m.node, (m.x, m.y))
        for i, s in enumerate(m.served):
            self._served[i + 1] = s
        if self._track_flight.get(m.dbs) != m.flight:
            self._track_flight[m.dbs] = m.flight
            self._track[m.dbs] = []
        track = self._track.setdefault(m.dbs, [])
        track.append((m.x, m.y))
        del track[:-TRACK_POINTS]
        lat, lon = latlon(m.x, m.y)
        base = f"{self._root()}/dbs/{m.dbs}"
        meta = [KeyValuePair(key=k, value=str(v)) for k, v in (("t", m.t), ("flight", m.flight), ("step", m.step),
                                                                ("node", m.node), ("energy_used_j", m.energy_used_j))]
        fix = LocationFix(timestamp=self._stamp(t_ns), frame_id="area", latitude=lat, longitude=lon,
                          altitude=0.0, metadata=meta)
        pose = Pose(position=Vector3(x=m.x, y=m.y, z=0.0), orientation=Quaternion(w=1.0))
        ent = SceneEntity(timestamp=self._stamp(t_ns), frame_id="area", id=f"dbs-{m.dbs}",
                          spheres=[SpherePrimitive(pose=pose, size=Vector3(x=400.0, y=400.0, z=400.0),
                                                   color=Color(r=1.0, g=0.8, b=0.1, a=1.0))],
                          lines=[LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=3.0,
                                               scale_invariant=True, points=[Point3(x=x, y=y, z=0.0) for x, y in track],
                                               color=Color(r=1.0, g=0.8, b=0.1, a=1.0))])
        return [(f"{base}/position", fix), (f"{base}/track", SceneUpdate(entities=[ent])), self._clusters(t_ns)]

    def _on_requests(self, m: Any, t_ns: int) -> list:
        self._new_flight(m.flight)
        self._announced.setdefault(m.cluster + 1, set()).update(m.users)
        return [self._clusters(t_ns)] if self.sites else []

    def _on_actuation(self, m: Any, t_ns: int) -> list:
        from foxglove.messages import Log, LogLevel

        text = (f"flight {m.flight} step {m.step}: next node {m.next_node} (t={m.t:.3f}, perception "
                f"t={m.perception_t:.3f}, from {m.src or '-'})")
        return [(f"{self._root()}/dbs/{m.dbs}/actuation",
                 Log(timestamp=self._stamp(t_ns), level=LogLevel.Info, message=text, name=m.src or "twin"))]

    def _counts(self, sent: dict) -> dict:
        return {str(k): float(v) for k, v in sent.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}

    def _on_clock_tick(self, m: Any, t_ns: int) -> list:
        if m.n == 0:
            return []
        return [(f"{self._root()}/links", {"t": m.t, "source": "clock_tick", "endpoint": m.src or "physical",
                                            "transmitted": self._counts(m.sent), "counters": {}})]

    def _on_clock_ack(self, m: Any, t_ns: int) -> list:
        return [(f"{self._root()}/links", {"t": m.t, "source": "clock_ack", "endpoint": m.endpoint or m.src,
                                            "transmitted": self._counts(m.sent), "counters": {}})]

    def _on_link_stats(self, m: Any, t_ns: int) -> list:
        flat = {}
        for k, v in m.counters.items():
            if isinstance(v, dict):
                flat.update({f"{k}.{kk}": vv for kk, vv in v.items()})
            else:
                flat[k] = v
        return [(f"{self._root()}/links", {"t": m.t, "source": "link_stats", "endpoint": f"{m.endpoint}/{m.link}",
                                            "transmitted": {}, "counters": self._counts(flat)})]


class View:
    """A sink that serves the derived channels on foxglove-sdk's websocket server (loopback by default)."""

    def __init__(self, port: int, host: str = "127.0.0.1", name: str = "dronetwin") -> None:
        import foxglove

        self._fox = foxglove
        self.context = foxglove.Context()
        self.server = foxglove.start_server(name=name, host=host, port=port, context=self.context)
        self.port = self.server.port
        self._channels: dict[str, Any] = {}
        self._lock = threading.Lock()

    def __call__(self, topic: str, schema: Any, encoding: str, data: bytes, t_ns: int) -> None:
        with self._lock:
            ch = self._channels.get(topic)
            if ch is None:
                ch = self._channels[topic] = self._fox.Channel(topic, schema=schema, message_encoding=encoding,
                                                               context=self.context)
        ch.log(data, log_time=t_ns)

    def close(self) -> None:
        with self._lock:
            for ch in self._channels.values():
                ch.close()
            self._channels.clear()
        self.server.stop()
