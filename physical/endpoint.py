"""A process's end of the system: everything a process needs to talk to its peer, built from
the scenario in one place for both processes.

* :func:`open_session` (the CLIs): the scenario in the process's role, its keys, the zenoh session
  and the clock; a bad input is one :class:`StartError` line naming the file and the key.
* :class:`Endpoint` (the processes): the role's signed, faulty links (:class:`bridge.link.FaultyLink`,
  each with the scenario's spec and fault seed), the control agent that takes link commands, the
  presence (authenticated hellos and liveliness token) and the clock sync (the lockstep barrier or
  the realtime time announcements), closed together.

::

    ep = Endpoint(sc, transport, clock, "twin")
    ep.back.subscribe(...); ep.air[d][0].subscribe(...)         # the process's own receivers
    ep.follow(True, on_step=step, on_rejoin=..., on_tick=...)  # or ep.lead(...) on the physical side
    ep.greet(True, on_change=...).start()                      # last: every subscription is in place
    ...
    ep.close()

The links of each role (name, direction, fault seed index, who signs; ``None``: received):

==========  =========================  =====================  ==========================
role        sensing / backhaul          DBS d's air up         DBS d's air down
==========  =========================  =====================  ==========================
physical    up 1 ``sensing``, up 2      3 + 1000 d, physical   4 + 1000 d, received
twin        backhaul up 8, received     9 + 1000 d, received   10 + 1000 d, ``twin``
==========  =========================  =====================  ==========================

(a fleet's air links are ``air.<d>``: :func:`bridge.keys.air_link`; the 1000 d keeps two DBSs'
faults apart).  The twin hears no `sensing`: that is the DBS's own view.
"""

from __future__ import annotations

from contextlib import ExitStack
from pathlib import Path
from typing import Any, Callable

from bridge import keys
from bridge.auth import KeyRing, load_key
from bridge.clock import ManualClock, RealtimeClock
from bridge.control import ControlAgent
from bridge.errors import BridgeError, ConfigError
from bridge.link import FaultyLink
from bridge.lockstep import LockstepFollower, LockstepMaster, TimeAnnouncer, follow_time, link_id
from bridge.messages import Limits
from bridge.presence import Presence
from bridge.transport import ZenohTransport, default_endpoint, effective, parse_cfg, zenoh_config

from .observation import obs_dim
from .scenario import Scenario, ScenarioError, load

#: the peer each role talks to
PEER = {"physical": "twin", "twin": "physical"}


def link_spec(sc: Scenario, name: str, direction: str):
    """The scenario's spec of a link direction; a fleet member's air link (``air.<id>``) has
    its own (``[links."air.<id>"]``, laid over ``[links.air]``) where the scenario gives one,
    else the ``[links.air]`` one."""
    return (sc.links.get(name) or sc.links.get(keys.family(name), {})).get(direction)


class StartError(Exception):
    """A process cannot start: bad scenario, key or zenoh config (one line, exit code 2)."""


def open_session(prog: str, scenario_path: str, role: str, listen: list, connect: list,
                 mode: str | None = None, default_mode: str = "router", config_file: str | None = None,
                 cfg: list | None = None, clock: str = "lockstep", time_scale: float | None = None,
                 keys_dir: str | None = None, connect_wait_s: float = 60.0,
                 default: str | None = None, echo: Callable[[str], None] | None = None):
    """Load the scenario in ``role``, check the authentication key, open the zenoh session,
    make the clock (``lockstep``: a ManualClock; ``realtime``: a RealtimeClock at
    ``time_scale`` or the scenario's ``live.time_scale``).

    zenoh: explicit ``mode`` / ``listen`` / ``connect`` / ``cfg`` win over the user's
    ``config_file``, which wins over the project's defaults (``default_mode``; a router
    listens on ``default`` (:func:`bridge.transport.default_endpoint`), a peer or client
    connects to it, and waits up to
    ``connect_wait_s`` wall seconds for it).

    Returns the :class:`Session`; raises :class:`StartError` with a one-line message naming the
    file and key (bad input), or :class:`PeerError` when the endpoint to connect to never answers."""
    default = default or default_endpoint()

    try:
        sc = load(scenario_path, role=role)
    except ScenarioError as e:
        raise StartError(f"{prog}: error: {e}") from None
    try:
        key = keyring(sc, keys_dir, role)
    except ConfigError as e:
        raise StartError(f"{prog}: error: {key_source(sc, keys_dir)}: {e}") from None
    try:
        overrides = parse_cfg(cfg or [])
        probe = zenoh_config(listen=listen, connect=connect, mode=mode, file=config_file, default_mode=default_mode,
                             overrides=overrides)
        eff_mode = effective(probe, "mode")
        defaults: dict = {}
        if eff_mode == "router":
            defaults["listen/endpoints"] = [] if (connect or effective(probe, "connect/endpoints")) else [default]
        else:
            defaults["connect/endpoints"] = [] if listen else [default]
            defaults["connect/timeout_ms"] = int(connect_wait_s * 1000)
            defaults["connect/exit_on_failure"] = True
        conf = zenoh_config(listen=listen, connect=connect, mode=mode, file=config_file, default_mode=default_mode,
                            overrides=overrides, defaults=defaults)
    except ConfigError as e:
        raise StartError(f"{prog}: error: {e}") from None
    shown = effective(conf, "listen/endpoints" if eff_mode == "router" else "connect/endpoints") or []
    shown = shown if isinstance(shown, list) else []
    if eff_mode != "router" and shown and echo is not None:
        echo(f"{prog}: connecting to {', '.join(shown)} (waiting up to {connect_wait_s:g} s)")
    try:
        transport = ZenohTransport(conf, name=prog)
    except BridgeError as e:
        if eff_mode != "router" and shown:
            raise PeerError(f"{prog}: nothing answered at {', '.join(shown)} within {connect_wait_s:g} s: start the "
                            f"physical process first (physical --scenario ... --listen {shown[0]}), or pass "
                            f"--connect ENDPOINT") from None
        raise StartError(f"{prog}: error: {e}") from None
    clk = ManualClock() if clock == "lockstep" else RealtimeClock(time_scale or sc.live.time_scale)
    return Session(sc, transport, shown, clk, key)


class Session(ExitStack):
    """What :func:`open_session` opened: ``sc`` (the scenario in the role), ``transport`` (the zenoh
    session), ``endpoints`` (those it listens on or connects to, for messages), ``clock`` and
    ``ring`` (the role's keys).  Closing it (``with session:``) closes what was kept on it
    (:meth:`keep`), the last kept first, then the transport."""

    def __init__(self, sc: Scenario, transport: Any, endpoints: list, clock: Any, ring: KeyRing):
        super().__init__()
        self.sc, self.transport, self.endpoints, self.clock, self.ring = sc, transport, endpoints, clock, ring
        self.callback(transport.close)

    def keep(self, obj):
        """Close ``obj`` (if not None) when the session closes, before anything kept earlier."""
        if obj is not None:
            self.callback(obj.close)
        return obj


class PeerError(Exception):
    """A process cannot reach its peer (one line, exit code 1)."""


def key_source(sc: Scenario, keys_dir: str | None = None) -> str:
    """Where the authentication keys come from, for messages."""
    if keys_dir:
        return f"--keys {keys_dir}"
    if sc.live.auth_key_file:
        return f"{sc.path}: live.auth_key_file"
    return f"{sc.path}: live.auth_key_env ({sc.live.auth_key_env})"


#: the key ids each process needs: its own to sign, and those of the roles it hears from
ROLE_KEYS = {"physical": ("physical", "sensing", "twin", "operator"), "twin": ("twin", "physical", "operator")}


def keyring(sc: Scenario, keys_dir: str | None = None, role: str = "physical") -> KeyRing:
    """The process's keys: ``--keys DIR`` (one file per role, made by ``bridge keys new``), else
    every role's key derived from the scenario's single secret (``live.auth_key_file``,
    relative to the scenario, else the variable ``live.auth_key_env``).  Raises ConfigError
    naming what is missing."""
    lv = sc.live
    if keys_dir:
        ring = KeyRing.from_dir(keys_dir)
    elif lv.auth_key_file:
        ring = KeyRing.from_secret(load_key(path=str(Path(sc.path).parent / lv.auth_key_file)))
    else:
        ring = KeyRing.from_secret(load_key(env=lv.auth_key_env))
    return ring.require(ROLE_KEYS[role])


def limits_of(sc: Scenario) -> Limits:
    """The ranges received messages are held to, from the scenario."""
    C = sc.clusters.count
    return Limits(n_clusters=C, n_users=sc.users.count, obs_dim=obs_dim(C), n_stations=sc.wind.grid ** 2,
                  area_m=sc.area.size_m, n_dbs=sc.fleet.size)


def own_dbs(d: int) -> Callable[[Any], bool]:
    """The rule of DBS d's keys (``dronetwin/<fleet>/dbs/<d>/...``): a message there names DBS d."""
    return lambda msg: getattr(msg, "dbs", d) == d


class Endpoint:
    """One process's end (``role``: ``physical`` or ``twin``) of the scenario's links, with the
    control agent over them; the clock sync and the presence are added by :meth:`lead` /
    :meth:`follow` and :meth:`greet`, in the order the process needs (the presence last, once
    every subscription is in place).  ``ring``: the role's KeyRing (default :func:`keyring`)."""

    def __init__(self, sc: Scenario, transport: Any, clock: Any, role: str, ring: KeyRing | None = None):
        if role not in PEER:
            raise ValueError(f"role: {role!r} is not physical or twin")
        self.sc, self.transport, self.clock, self.role, self.peer = sc, transport, clock, role, PEER[role]
        self.fleet = sc.scenario.fleet
        self.ring = ring if ring is not None else keyring(sc, role=role)
        self.limits = limits_of(sc)
        n = sc.fleet.size
        if role == "physical":
            self.sense: FaultyLink | None = self.link("sensing", "up", 1, "sensing")  # to the DBSs' own perception
            self.back = self.link("backhaul", "up", 2, "physical")
            # each DBS's air link: telemetry and demonstrations up, the twin's actuations down (received)
            self.air = [(self.link(keys.air_link(d, n), "up", 3 + 1000 * d, "physical"),
                         self.link(keys.air_link(d, n), "down", 4 + 1000 * d, None)) for d in range(n)]
        else:
            self.sense = None
            self.back = self.link("backhaul", "up", 8, None)
            # each DBS's air link: telemetry and demonstrations up (received), actuations down (sent)
            self.air = [(self.link(keys.air_link(d, n), "up", 9 + 1000 * d, None),
                         self.link(keys.air_link(d, n), "down", 10 + 1000 * d, "twin")) for d in range(n)]
        self.links = [l for l in (self.sense, self.back) if l is not None] + [l for pair in self.air for l in pair]
        self.control = ControlAgent(transport, self.fleet, self.links, endpoint=role, clock=clock, alive=False,
                                    keyring=self.ring)
        self.presence: Presence | None = None
        self.lockstep: LockstepMaster | LockstepFollower | None = None
        self.announcer: TimeAnnouncer | None = None

    def link(self, name: str, direction: str, index: int, sign: str | None) -> FaultyLink:
        """A link direction as the scenario sets it, its faults drawn from the scenario's seed and
        ``index``; ``sign``: the role whose key signs what is sent (None: this end receives)."""
        sc = self.sc
        return FaultyLink(name, direction, link_spec(sc, name, direction), self.clock,
                          rng_seed=sc.scenario.seed * 16 + index, transport=self.transport, endpoint=self.role,
                          keys=self.ring, sign=sign, limits=self.limits)

    def _toward_twin(self) -> tuple[dict, dict]:
        """(the links from physical to twin, the links from twin to physical), by link id."""
        up = {link_id(l): l for l in [self.back] + [u for u, _ in self.air]}
        return up, {link_id(d): d for _, d in self.air}

    def lead(self, lockstep: bool, present: Callable[[], bool], on_slow: Callable[[str], None]) -> None:
        """The physical side's clock sync: the lockstep barrier's master (it waits while
        ``present()``), or the realtime clock's announcements."""
        if lockstep:
            up, down = self._toward_twin()
            self.lockstep = LockstepMaster(self.transport, self.fleet, self.clock, out_links=up, in_links=down,
                                           present=present, endpoint=self.role, on_slow=on_slow, keyring=self.ring,
                                           role=self.role, peer=self.peer)
            self.control.add_gate("clock", self.lockstep.gate)
        else:
            self.announcer = TimeAnnouncer(self.transport, self.fleet, self.clock, self.role, self.ring)

    def follow(self, lockstep: bool, on_step: Callable[[float], None], on_rejoin: Callable[[str], None],
               on_tick: Callable[[], None]) -> None:
        """The twin's clock sync: the lockstep barrier's follower (``on_step(t)`` each step;
        ``on_rejoin(instance)`` a new master), or with a realtime clock that can be aligned, the
        master's time announcements (``on_tick()``: a lockstep tick came instead)."""
        if lockstep:
            up, down = self._toward_twin()
            self.lockstep = LockstepFollower(self.transport, self.fleet, self.clock, out_links=down, in_links=up,
                                             on_step=on_step, endpoint=self.role, keyring=self.ring, role=self.role,
                                             peer=self.peer, on_rejoin=on_rejoin)
            self.control.add_gate("clock", self.lockstep.gate)
        elif hasattr(self.clock, "align"):
            self.control.add_gate("clock", follow_time(self.transport, self.fleet, self.clock, self.ring,
                                                       peer=self.peer, on_lockstep=on_tick))

    def greet(self, lockstep: bool, on_change: Callable[[bool, str], None] | None = None,
              on_mismatch: Callable[[str], None] | None = None) -> Presence:
        """The presence (its gate on the control plane); the caller starts it
        (:meth:`bridge.presence.Presence.start`) once its own subscriptions are in place."""
        self.presence = Presence(self.transport, self.fleet, self.role, self.peer, self.clock,
                                 "lockstep" if lockstep else "realtime", self.ring, on_change=on_change,
                                 on_mismatch=on_mismatch)
        self.control.add_gate("hello", self.presence.gate)
        return self.presence

    def refusals(self) -> dict:
        """Every payload this end refused, by gate and cause (links, control, clock, hello)."""
        out = {link_id(l): l.gate.rejected() for l in self.links}
        out.update({name: g["rejected"] for name, g in self.control.plane_stats().items()})
        return out

    def close(self) -> None:
        if self.presence is not None:
            self.presence.close()
        if self.lockstep is not None:
            self.lockstep.close()
        self.control.close()
        for l in self.links:
            l.close()

    def __enter__(self) -> "Endpoint":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
