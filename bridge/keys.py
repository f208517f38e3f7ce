"""Every key expression the project uses, in one place.

All keys live under ``dronetwin/<fleet>/``::

    dronetwin/<fleet>/sensing/<kind>            sensor reports on the `sensing` link (to onboard perception)
    dronetwin/<fleet>/backhaul/<kind>           sensor reports on the `backhaul` link (to the twin)
    dronetwin/<fleet>/dbs/<id>/telemetry        DBS telemetry (air, up)
    dronetwin/<fleet>/dbs/<id>/demo             completed flights as demonstrations (air, up)
    dronetwin/<fleet>/dbs/<id>/actuation        next-hop commands, HMAC-authenticated (air, down)
    dronetwin/<fleet>/link/<link>/control       fault specs and requests (control plane, never faulted)
    dronetwin/<fleet>/link/<link>/ack           endpoints' acknowledgements of control messages
    dronetwin/<fleet>/link/<link>/stats         endpoints' link counters
    dronetwin/<fleet>/alive/<role>              liveliness tokens, one per process role
    dronetwin/<fleet>/hello/<role>              a process's signed presence (bridge.presence)
    dronetwin/<fleet>/clock/tick|ack            lockstep barrier (bridge.lockstep), never faulted

Sensor report kinds used: ``wind`` (WindReport) and ``requests`` (RequestReport).
Any function argument may be ``"*"`` to build a subscription expression, e.g.
``actuation("*", "*")``.  ``"**"`` is accepted only where documented (``all_keys``).
"""

from __future__ import annotations

from .errors import KeyExprError

ROOT = "dronetwin"
#: the fleet of a scenario that names none (scenarios/paper.toml's, so the demo's), and of the
#: ``bridge`` CLI when given neither ``--scenario`` nor ``--fleet``
DEFAULT_FLEET = "demo"

#: link names the scenario may configure
LINKS = ("sensing", "backhaul", "air")
#: the link of each DBS of a fleet to the twin: ``air`` for a fleet of one, ``air.<id>`` in a
#: larger fleet (:func:`air_link`); a link command for ``air`` reaches every DBS's
AIR_FAMILY = "air"
#: the largest fleet (the scenario's ``fleet.size`` bound; a lockstep barrier message carries
#: at most 16 links' counts: backhaul and one air link per DBS fit)
MAX_FLEET = 8


def air_link(dbs_id: int, fleet_size: int = 1) -> str:
    """The name of DBS ``dbs_id``'s air link in a fleet of ``fleet_size``."""
    return AIR_FAMILY if fleet_size <= 1 else f"{AIR_FAMILY}.{int(dbs_id)}"


def is_link(name: object) -> bool:
    """A link name: one of :data:`LINKS`, or ``air.<id>`` (a fleet member's, id < :data:`MAX_FLEET`)."""
    if not isinstance(name, str):
        return False
    if name in LINKS:
        return True
    head, _, tail = name.partition(".")
    return head == AIR_FAMILY and tail.isascii() and tail.isdigit() and len(tail) == 1 and int(tail) < MAX_FLEET


def family(name: str) -> str:
    """``air`` for ``air.<id>``; any other link name is its own family."""
    return name.partition(".")[0] if is_link(name) else name


#: link directions: ``up`` toward the twin / onboard perception, ``down`` twin -> DBS
DIRECTIONS = ("up", "down")
#: sensor report kinds
SENSOR_KINDS = ("wind", "requests")

_RESERVED = set("/*$?#@ \t\r\n")


def chunk(value: object, what: str = "chunk", wildcard: bool = True) -> str:
    """Validate one key-expression chunk and return it as a string.

    ``"*"`` is allowed when ``wildcard`` is true; anything else must be non-empty
    and free of ``/ * $ ? # @`` and whitespace.
    """
    text = str(value)
    if wildcard and text == "*":
        return text
    if not text or any(c in _RESERVED for c in text):
        raise KeyExprError(f"invalid {what} {text!r}: must be non-empty, without '/ * $ ? # @' or spaces")
    return text


def fleet_root(fleet: str) -> str:
    return f"{ROOT}/{chunk(fleet, 'fleet')}"


def all_keys(fleet: str = "*") -> str:
    """Subscription expression for every key of a fleet (``dronetwin/<fleet>/**``)."""
    return f"{fleet_root(fleet)}/**"


def sensing(fleet: str, kind: str) -> str:
    """Sensor reports delivered over the ``sensing`` link to the DBS's onboard perception."""
    return f"{fleet_root(fleet)}/sensing/{chunk(kind, 'sensor kind')}"


def backhaul(fleet: str, kind: str) -> str:
    """Sensor reports delivered over the ``backhaul`` link to the twin."""
    return f"{fleet_root(fleet)}/backhaul/{chunk(kind, 'sensor kind')}"


def dbs(fleet: str, dbs_id: object) -> str:
    return f"{fleet_root(fleet)}/dbs/{chunk(dbs_id, 'dbs id')}"


def telemetry(fleet: str, dbs_id: object) -> str:
    return f"{dbs(fleet, dbs_id)}/telemetry"


def demo(fleet: str, dbs_id: object) -> str:
    return f"{dbs(fleet, dbs_id)}/demo"


def actuation(fleet: str, dbs_id: object) -> str:
    return f"{dbs(fleet, dbs_id)}/actuation"


def link_root(fleet: str, link: str) -> str:
    return f"{fleet_root(fleet)}/link/{chunk(link, 'link name')}"


def link_control(fleet: str, link: str) -> str:
    return f"{link_root(fleet, link)}/control"


def link_ack(fleet: str, link: str) -> str:
    return f"{link_root(fleet, link)}/ack"


def link_stats(fleet: str, link: str) -> str:
    return f"{link_root(fleet, link)}/stats"


def liveliness(fleet: str, role: str) -> str:
    return f"{fleet_root(fleet)}/alive/{chunk(role, 'role')}"


def hello(fleet: str, role: str) -> str:
    """A process's signed presence announcements (bridge.presence)."""
    return f"{fleet_root(fleet)}/hello/{chunk(role, 'role')}"


def clock(fleet: str, what: str) -> str:
    """Lockstep barrier keys: ``what`` is ``tick`` (master -> follower) or ``ack``."""
    return f"{fleet_root(fleet)}/clock/{chunk(what, 'clock key')}"


def parse(key: str) -> dict[str, str]:
    """Split a concrete key into its named parts, e.g. ``{'fleet': 'f', 'dbs': '0', 'topic': 'telemetry'}``.

    Raises KeyExprError for keys outside the scheme.
    """
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != ROOT:
        raise KeyExprError(f"not a {ROOT} key: {key!r}")
    fleet, area, rest = parts[1], parts[2], parts[3:]
    if area in ("sensing", "backhaul") and len(rest) == 1:
        return {"fleet": fleet, "link": area, "kind": rest[0]}
    if area == "dbs" and len(rest) == 2:
        return {"fleet": fleet, "dbs": rest[0], "topic": rest[1]}
    if area == "link" and len(rest) == 2:
        return {"fleet": fleet, "link": rest[0], "topic": rest[1]}
    if area in ("alive", "hello") and len(rest) == 1:
        return {"fleet": fleet, "role": rest[0]}
    if area == "clock" and len(rest) == 1:
        return {"fleet": fleet, "topic": rest[0]}
    raise KeyExprError(f"key outside the {ROOT} scheme: {key!r}")


def matches(keyexpr: str, key: str) -> bool:
    """True if the concrete ``key`` matches ``keyexpr`` (``*`` = one chunk, ``**`` = zero or more)."""
    pat = keyexpr.split("/")
    chunks = key.split("/")

    def rec(i: int, j: int) -> bool:
        while i < len(pat):
            p = pat[i]
            if p == "**":
                if i == len(pat) - 1:
                    return True
                return any(rec(i + 1, k) for k in range(j, len(chunks) + 1))
            if j >= len(chunks):
                return False
            if p != "*" and p != chunks[j]:
                return False
            i += 1
            j += 1
        return j == len(chunks)

    return rec(0, 0)
