"""Scenario files: a typed TOML schema with units and ranges, and a role-aware loader.

A scenario is a TOML file (read with :mod:`tomllib` through :mod:`bridge.tomlfile`, the one home of
``[scenario] extends``).  Every key is declared below in
:data:`SCHEMA` with its type, default, unit and range.  Errors are :class:`ScenarioError`
and name the file and the dotted key path; an unknown key gets a did-you-mean.

Roles: ``load(path, role="physical")`` keeps ``[physical.intent]``; ``role="twin"`` drops it
before anything else sees the file, so nothing in the twin process can read the intent.

Tables that belong to another package are validated by it: ``[links.*]`` by
:func:`bridge.faults.parse_links`.
"""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

from bridge.keys import DEFAULT_FLEET

ROLES = ("physical", "twin")


class ScenarioError(ValueError):
    """A scenario file is missing, not TOML, or has a bad key or value."""

    def __init__(self, file: str | Path, key: str, message: str):
        self.file = str(file)
        self.key = key
        super().__init__(f"{self.file}: {key}: {message}" if key else f"{self.file}: {message}")


@dataclass(frozen=True)
class Field:
    """One scenario key: its type, default, unit, allowed range and meaning."""

    type: type | tuple
    default: Any
    doc: str
    unit: str = ""
    min: float | None = None
    max: float | None = None
    choices: tuple | None = None
    length: int | None = None  # for lists: exact length (None: any)
    item_type: type | None = None  # for lists


def _f(default, doc, unit="", lo=None, hi=None, t=float, **kw):
    return Field(t, default, doc, unit, lo, hi, **kw)


SCHEMA: dict[str, dict[str, Field]] = {
    "scenario": {
        "name": _f("unnamed", "Scenario name, shown in summaries", t=str),
        "seed": _f(0, "Base seed of world realisations (world i uses seed + i)", t=int, lo=0),
        "fleet": _f(DEFAULT_FLEET, "Fleet name in every zenoh key (dronetwin/<fleet>/...)", t=str),
        "extends": _f("", "Another scenario file (relative to this one) whose keys this file overrides", t=str),
    },
    "area": {
        "size_m": _f(20_000.0, "Side of the square service area", "m", 1.0, 1e6),
        "origin_m": Field(list, [0.0, 0.0], "Origin O of the DBS (launch and recharge)", "m",
                          length=2, item_type=float),
    },
    "clusters": {
        "count": _f(5, "Number of user clusters |C| (also K, the max trajectory length)", t=int, lo=1, hi=12),
        "radius_m": _f(500.0, "Cluster radius d_r", "m", 1.0, 10_000.0),
        "site_seed": _f(7, "Seed of the cluster sites (a fixed map shared by all realisations)", t=int, lo=0),
        "min_separation_m": _f(2_000.0, "Minimum distance between cluster centres and from O", "m", 0.0, 1e6),
        "margin_m": _f(1_000.0, "Minimum distance from a cluster centre to the area edge", "m", 0.0, 1e6),
    },
    "users": {
        "count": _f(52, "Number of users U, split as evenly as possible over clusters", t=int, lo=1, hi=10_000),
        "request_bits": _f(10e6, "Request size b_u (Table I: 10 Mb)", "bit", 1.0, 1e12),
        "request_bits_sigma": _f(0.0, "Log-normal sigma of request sizes (0: all equal to request_bits)", "", 0.0, 5.0),
        "lifetime_s": _f(900.0, "A request stays pending from t_u until served or t_u + lifetime "
                         "(0: the paper's literal reading, serve only inside the visit)", "s", 0.0, 1e7),
        "peak_spread_s": _f(300.0, "Std of request times around their cluster's peak time", "s", 0.0, 1e6),
        "announce_lead_s": _f(900.0, "Mean of the exponential lead time between a request's announcement "
                              "and its time t_u", "s", 0.0, 1e7),
        "peak_pattern": _f("per_flight", "How a cluster's request peak is drawn: per_flight (uniform in "
                           "[0.1 T, 0.9 T], anew each realisation) or recurring (the cluster's typical time, "
                           "peak_times_s, plus a per-flight jitter of std peak_jitter_s: a pattern to learn)",
                           t=str, choices=("per_flight", "recurring")),
        "peak_times_s": Field(list, [], "Recurring pattern: each cluster's typical peak time (empty: drawn "
                              "from pattern_seed, uniform in [0.1 T, 0.9 T], like the cluster sites)", "s",
                              item_type=float),
        "pattern_seed": _f(11, "Recurring pattern: seed of the typical peak times when peak_times_s is empty",
                           t=int, lo=0),
        "peak_jitter_s": _f(0.0, "Recurring pattern: std of a cluster's peak around its typical time, per "
                            "realisation", "s", 0.0, 1e6),
        "pattern_spread_s": _f(0.0, "Recurring pattern: std of a per-realisation offset of each cluster's typical "
                               "time itself (0: one pattern for all; the twin's synthetic worlds vary it, so its "
                               "policy learns to follow the forecast rather than one pattern)", "s", 0.0, 1e6),
    },
    "radio": {
        "altitude_m": _f(50.0, "DBS altitude H (Table I)", "m", 1.0, 10_000.0),
        "bandwidth_hz": _f(1e6, "RB bandwidth B (Table I)", "Hz", 1.0, 1e10),
        "carrier_hz": _f(2e9, "Carrier frequency f_c (Table I)", "Hz", 1e6, 1e12),
        "tx_power_dbm": _f(23.0, "User transmit power P (Table I)", "dBm", -50.0, 60.0),
        "noise_psd_dbm_hz": _f(-174.0, "Noise PSD N_0 (Table I)", "dBm/Hz", -250.0, -50.0),
        "los_a": _f(9.61, "Al-Hourani a (phi in eq. 1); urban 9.61, suburban 4.88", "", 0.0, 100.0),
        "los_b": _f(0.16, "Al-Hourani b (varphi in eq. 1); urban 0.16, suburban 0.43", "1/deg", 0.0, 10.0),
        "los_shifted": _f(True, "Use Al-Hourani's (theta - a) shift (false: eq. 1 literally)", t=bool),
        "snr_power_ratio": _f(True, "SNR divides by 10^(h/10) (false: eq. 1's literal 10^(h/20))", t=bool),
        "excess_los_db": Field(list, [1.0, 2.0], "Mean and std of the LoS excess path loss zeta", "dB",
                               length=2, item_type=float),
        "excess_nlos_db": Field(list, [20.0, 8.0], "Mean and std of the NLoS excess path loss zeta", "dB",
                                length=2, item_type=float),
    },
    "dbs": {
        "ground_speed_mps": _f(20.0, "Ground speed V the DBS holds (Table I)", "m/s", 1.0, 200.0),
        "battery_wh": _f(100.0, "Energy capacity E (Table I)", "Wh", 0.1, 1e5),
        "horizon_s": _f(3600.0, "Period T within which the DBS must be home", "s", 1.0, 1e7),
        "circle_radius_m": _f(300.0, "Radius r of the circular (hover) flight", "m", 1.0, 10_000.0),
        "c1": _f(9.26e-4, "Propulsion constant c1 (Zeng-Zhang fixed wing)", "kg/m", 0.0, 10.0),
        "c2": _f(2250.0, "Propulsion constant c2 (Zeng-Zhang fixed wing)", "kg m^3/s^4", 0.0, 1e6),
    },
    "fleet": {
        "size": _f(1, "DBSs in the world (physical.fleet): they share the users, a request served by one is "
                   "gone for the others", t=int, lo=1, hi=8),
        "origins_m": Field(list, [], "Each DBS's origin [x, y] (empty: every DBS at area.origin_m)", "m",
                           item_type=list),
        "batteries_wh": Field(list, [], "Each DBS's energy capacity (empty: every DBS has dbs.battery_wh)", "Wh",
                              item_type=float),
    },
    "wind": {
        "mean_speed_mps": _f(6.0, "Speed of the regional mean wind", "m/s", 0.0, 60.0),
        "mean_dir_deg": _f(45.0, "Direction the mean wind blows toward, counter-clockwise from east", "deg",
                           -360.0, 360.0),
        "dir_jitter_deg": _f(60.0, "Std of the per-realisation wind direction around mean_dir_deg", "deg", 0.0, 360.0),
        "grid": _f(4, "Wind stations per side: the field is a grid x grid of stations, bilinear between",
                   t=int, lo=1, hi=32),
        "spatial_sigma_mps": _f(2.0, "Std of each station's fixed offset from the mean", "m/s", 0.0, 60.0),
        "ou_sigma_mps": _f(3.0, "Stationary std of each station's Ornstein-Uhlenbeck drift", "m/s", 0.0, 60.0),
        "ou_tau_s": _f(900.0, "Correlation time of the drift", "s", 1.0, 1e7),
        "dt_s": _f(30.0, "Time step of the wind field", "s", 0.1, 3600.0),
        "history_s": _f(1800.0, "Scenario time before launch the field (and request announcements) cover, "
                        "so stale snapshots exist", "s", 0.0, 1e6),
    },
    "perception": {
        "wind_noise_mps": _f(3.0, "Default std of value noise on perceived wind (erroneous perception)", "m/s", 0.0, 100.0),
        "request_time_noise_s": _f(600.0, "Default std of value noise on perceived request times", "s", 0.0, 1e6),
    },
    "live": {
        "actuation_timeout_s": _f(30.0, "Scenario seconds the DBS waits for an actuation before falling back", "s",
                                  0.0, 1e6),
        "historical_flights": _f(64, "Expert flights published as demonstrations before live flights", t=int, lo=0),
        "flights": _f(20, "Live flights to fly", t=int, lo=0),
        "report_interval_s": _f(60.0, "Interval of sensor reports", "s", 0.1, 1e6),
        "time_scale": _f(60.0, "Realtime clock: scenario seconds per wall second", "", 1e-3, 1e6),
        "launch_lead_s": _f(20.0, "The DBS asks for its launch decision this long before launch", "s", 0.0, 1e5),
        "actuation_max_age_s": _f(60.0, "An actuation older (or newer) than this is rejected as stale", "s", 0.0, 1e6),
        "max_step_s": _f(30.0, "Lockstep: the longest clock step between two barriers", "s", 0.01, 1e5),
        "hindsight_demos": _f(True, "After each live flight the DBS publishes its optimal flight of that world "
                              "as a demonstration", t=bool),
        "world_seed_offset": _f(3_000_000, "Live flight i flies world seed + offset + i, historical flight j "
                                "seed + offset + 500000 + j: apart from learning's evaluation [0, 1e5), "
                                "training [1e6, 2e6) and demonstration [2e6, 3e6) ranges", t=int, lo=0),
        "onboard_view": _f("sensing", "What the DBS's onboard controller decides on: sensing (what its sensing link "
                           "has delivered, the default) or truth (the world as it is, every request and the true "
                           "wind: perfect knowledge, not through any link; the paper's full-knowledge PPO baseline)",
                           t=str, choices=("sensing", "truth")),
        "auth_key_env": _f("DRONETWIN_KEY", "Environment variable holding the actuation HMAC key", t=str),
        "auth_key_file": _f("", "File holding the actuation HMAC key (wins over the variable)", t=str),
    },
}

# Tables whose inner structure another package validates (or that are free-form lists).
OPEN_TABLES = ("links",)
EVENT_KINDS = {
    "wind_regime": {"t_s": Field(float, None, "Scenario time of the change", "s", 0.0, 1e7),
                    "mean_speed_mps": Field(float, None, "New mean wind speed", "m/s", 0.0, 60.0),
                    "mean_dir_deg": Field(float, None, "New mean direction", "deg", -360.0, 360.0)},
    "request_shift": {"t_s": Field(float, None, "Scenario time of the change", "s", 0.0, 1e7),
                      "clusters": Field(list, None, "Indices of the clusters whose requests change", item_type=int),
                      "peak_shift_s": Field(float, None, "Shift of those clusters' request peak for requests "
                                            "after t_s", "s", -1e7, 1e7)},
}
INTENT_FIELDS = {
    "weights": Field(list, None, "Private weight w_k per cluster (the DBS's intent; a fleet's first DBS's)",
                     item_type=float),
    "fleet_weights": Field(list, [], "A fleet's other DBSs' intents: one list of weights per DBS after the "
                           "first (fleet.size - 1 of them)", item_type=list),
}


class Section:
    """A read-only view of one validated table; attribute and item access."""

    def __init__(self, values: dict):
        object.__setattr__(self, "_v", MappingProxyType(dict(values)))

    def __getattr__(self, name):
        try:
            return self._v[name]
        except KeyError:
            raise AttributeError(name) from None

    def __getitem__(self, name):
        return self._v[name]

    def __setattr__(self, name, value):
        raise AttributeError("scenario sections are read-only")

    def as_dict(self) -> dict:
        return {k: (v.as_dict() if isinstance(v, Section) else v) for k, v in self._v.items()}

    def __repr__(self):
        return f"Section({dict(self._v)!r})"


@dataclass(frozen=True)
class Scenario:
    """A validated scenario as one role sees it."""

    path: str
    role: str
    sections: dict = field(repr=False)
    events: tuple = ()
    links: dict = field(default_factory=dict, repr=False)
    raw_links: dict = field(default_factory=dict, repr=False)
    intent: Section | None = None

    def __getattr__(self, name):
        sections = object.__getattribute__(self, "sections")
        if name in sections:
            return sections[name]
        raise AttributeError(name)

    @property
    def sensing_delay_s(self) -> float:
        """Age of the DBS's onboard perception: the base delay of the `sensing` link (to the
        DBS), the one home of this number for live runs and offline evaluations alike."""
        from bridge.faults import spec_for

        return float(spec_for(self.links, "sensing", "up").delay)

    def with_overrides(self, weights=None, fleet_weights=None, **section_values) -> "Scenario":
        """A copy with some keys replaced, e.g. ``with_overrides(clusters={"count": 8})``.

        ``weights`` replaces the intent (physical role), needed when the cluster count changes;
        ``fleet_weights`` a fleet's other DBSs' intents (kept when not given).
        """
        secs = dict(self.sections)
        for sec, vals in section_values.items():
            if sec not in SCHEMA:
                raise _unknown(self.path, sec, sec, SCHEMA)
            merged = secs[sec].as_dict()
            merged.update(vals)
            secs[sec] = Section(_validate_table(self.path, sec, merged, SCHEMA[sec]))
        _check_pattern(self.path, secs)
        _check_fleet(self.path, secs)
        intent = self.intent
        if weights is not None or fleet_weights is not None:
            if self.role != "physical":
                raise ScenarioError(self.path, "physical.intent", "the twin role has no intent")
            old = intent.as_dict()
            intent = Section({"weights": old["weights"] if weights is None else [float(x) for x in weights],
                              "fleet_weights": old["fleet_weights"] if fleet_weights is None
                              else [[float(x) for x in row] for row in fleet_weights]})
        if intent is not None:
            intent = Section(_check_intent(self.path, intent.as_dict(), secs["clusters"].count, secs["fleet"].size))
        return Scenario(self.path, self.role, secs, self.events, self.links, self.raw_links, intent)

    def with_intent(self, weights) -> "Scenario":
        """A physical-role copy with other intent weights."""
        return self.with_overrides(weights=weights)

    def summary(self) -> str:
        """A human-readable multi-line summary."""
        c, u, d = self.clusters, self.users, self.dbs
        lines = [
            f"scenario {self.scenario.name!r} ({self.path}), role {self.role}",
            f"  area {self.area.size_m / 1000:g} km x {self.area.size_m / 1000:g} km, origin {self.area.origin_m}",
            f"  {c.count} clusters of radius {c.radius_m:g} m, {u.count} users, b_u {u.request_bits / 1e6:g} Mb, "
            f"lifetime {u.lifetime_s:g} s",
            f"  DBS V {d.ground_speed_mps:g} m/s, E {d.battery_wh:g} Wh, T {d.horizon_s:g} s, "
            f"H {self.radio.altitude_m:g} m",
            f"  wind mean {self.wind.mean_speed_mps:g} m/s, {self.wind.grid}x{self.wind.grid} stations, "
            f"OU sigma {self.wind.ou_sigma_mps:g} m/s tau {self.wind.ou_tau_s:g} s",
            f"  events: {len(self.events)}; links: {', '.join(sorted(self.raw_links)) or 'none'}",
        ]
        if self.intent is not None:
            lines.append("  intent weights: " + ", ".join(f"{w:g}" for w in self.intent.weights))
        else:
            lines.append("  intent: not visible to this role")
        return "\n".join(lines)


def _type_name(t) -> str:
    return {float: "a number", int: "an integer", str: "a string", bool: "true or false", list: "a list"}.get(t, str(t))


def _coerce(file, key, value, f: Field):
    t = f.type
    if t is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ScenarioError(file, key, f"expected {_type_name(float)}, got {type(value).__name__} {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ScenarioError(file, key, f"must be finite, got {value!r}")
    elif t is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(file, key, f"expected {_type_name(int)}, got {type(value).__name__} {value!r}")
    elif t is bool:
        if not isinstance(value, bool):
            raise ScenarioError(file, key, f"expected {_type_name(bool)}, got {type(value).__name__} {value!r}")
    elif t is str:
        if not isinstance(value, str):
            raise ScenarioError(file, key, f"expected {_type_name(str)}, got {type(value).__name__} {value!r}")
    elif t is list:
        if not isinstance(value, list):
            raise ScenarioError(file, key, f"expected a list, got {type(value).__name__} {value!r}")
        if f.length is not None and len(value) != f.length:
            raise ScenarioError(file, key, f"expected {f.length} items, got {len(value)}")
        it = Field(f.item_type, None, "", f.unit, f.min, f.max) if f.item_type else None
        if it is not None:
            value = [_coerce(file, f"{key}[{i}]", v, it) for i, v in enumerate(value)]
        return value
    if f.min is not None and value < f.min:
        raise ScenarioError(file, key, f"{value!r} is below the minimum {f.min:g}{(' ' + f.unit) if f.unit else ''}")
    if f.max is not None and value > f.max:
        raise ScenarioError(file, key, f"{value!r} is above the maximum {f.max:g}{(' ' + f.unit) if f.unit else ''}")
    if f.choices is not None and value not in f.choices:
        raise ScenarioError(file, key, f"{value!r} is not one of {', '.join(map(repr, f.choices))}")
    return value


#: keys that moved: old dotted key -> where the value lives now
MOVED = {"perception.sensing_delay_s": "links.sensing.delay (the one home of the onboard perception's age)"}


def _unknown(file, key, name, known):
    if key in MOVED:
        return ScenarioError(file, key, f"this key moved to {MOVED[key]}")
    close = difflib.get_close_matches(name, list(known), n=1)
    hint = f"; did you mean {close[0]!r}?" if close else f"; known keys: {', '.join(sorted(known))}"
    return ScenarioError(file, key, f"unknown key{hint}")


def _validate_table(file, prefix, table: dict, schema: dict[str, Field], required=False) -> dict:
    if not isinstance(table, dict):
        raise ScenarioError(file, prefix, f"expected a table, got {type(table).__name__}")
    out = {}
    for name, value in table.items():
        if name not in schema:
            raise _unknown(file, f"{prefix}.{name}", name, schema)
        out[name] = _coerce(file, f"{prefix}.{name}", value, schema[name])
    for name, f in schema.items():
        if name not in out:
            if required or f.default is None:
                raise ScenarioError(file, f"{prefix}.{name}", "missing required key")
            out[name] = list(f.default) if isinstance(f.default, list) else f.default
    return out


def _check_intent(file, table, n_clusters, fleet_size: int = 1) -> dict:
    vals = _validate_table(file, "physical.intent", table, INTENT_FIELDS)
    rows = [("physical.intent.weights", vals["weights"])]
    if len(vals["fleet_weights"]) != fleet_size - 1:
        raise ScenarioError(file, "physical.intent.fleet_weights",
                            f"expected {fleet_size - 1} lists of weights (fleet.size - 1), got {len(vals['fleet_weights'])}")
    for i, row in enumerate(vals["fleet_weights"]):
        key = f"physical.intent.fleet_weights[{i}]"
        row = [_coerce(file, f"{key}[{j}]", x, Field(float, None, "")) for j, x in enumerate(row)]
        vals["fleet_weights"][i] = row
        rows.append((key, row))
    for key, w in rows:
        if len(w) != n_clusters:
            raise ScenarioError(file, key, f"expected {n_clusters} weights (clusters.count), got {len(w)}")
        if any(x < 0 for x in w) or sum(w) <= 0:
            raise ScenarioError(file, key, "weights must be >= 0 with a positive sum")
    return vals


def _check_fleet(file, sections) -> None:
    """Each DBS's origin inside the area, and one origin and battery per DBS (or none)."""
    f, size = sections["fleet"], sections["fleet"].size
    for key, vals in (("fleet.origins_m", f.origins_m), ("fleet.batteries_wh", f.batteries_wh)):
        if vals and len(vals) != size:
            raise ScenarioError(file, key, f"expected {size} entries (fleet.size) or none, got {len(vals)}")
    a = sections["area"].size_m
    for i, o in enumerate(f.origins_m):
        xy = [_coerce(file, f"fleet.origins_m[{i}][{j}]", x, Field(float, None, "", "m", 0.0, a))
              for j, x in enumerate(o)]
        if len(xy) != 2:
            raise ScenarioError(file, f"fleet.origins_m[{i}]", f"expected [x, y], got {len(xy)} numbers")
    for i, e in enumerate(f.batteries_wh):
        _coerce(file, f"fleet.batteries_wh[{i}]", e, SCHEMA["dbs"]["battery_wh"])


def _check_pattern(file, sections) -> None:
    """A recurring pattern's typical peak times: one per cluster, inside the horizon."""
    times = sections["users"].peak_times_s
    n, horizon = sections["clusters"].count, sections["dbs"].horizon_s
    if times and len(times) != n:
        raise ScenarioError(file, "users.peak_times_s", f"expected {n} times (one per cluster), got {len(times)}")
    for i, t in enumerate(times):
        if not 0.0 <= t <= horizon:
            raise ScenarioError(file, f"users.peak_times_s[{i}]", f"{t} is outside [0, dbs.horizon_s = {horizon}]")


def _parse_events(file, events, n_clusters) -> tuple:
    if not isinstance(events, list):
        raise ScenarioError(file, "events", "expected an array of tables [[events]]")
    out = []
    for i, ev in enumerate(events):
        key = f"events[{i}]"
        if not isinstance(ev, dict):
            raise ScenarioError(file, key, "expected a table")
        kind = ev.get("kind")
        if kind not in EVENT_KINDS:
            close = difflib.get_close_matches(str(kind), list(EVENT_KINDS), n=1)
            hint = f"; did you mean {close[0]!r}?" if close else f"; one of {', '.join(EVENT_KINDS)}"
            raise ScenarioError(file, f"{key}.kind", f"unknown event kind {kind!r}{hint}")
        body = {k: v for k, v in ev.items() if k != "kind"}
        vals = _validate_table(file, key, body, EVENT_KINDS[kind], required=True)
        if kind == "request_shift":
            for j, c in enumerate(vals["clusters"]):
                if not 0 <= c < n_clusters:
                    raise ScenarioError(file, f"{key}.clusters[{j}]", f"cluster index {c} out of range 0..{n_clusters - 1}")
        out.append(Section({"kind": kind, **vals}))
    return tuple(sorted(out, key=lambda e: e.t_s))


def _parse_links(file, table):
    from bridge.errors import ConfigError
    from bridge.faults import parse_links  # the bridge owns fault specs and validates them

    try:
        return parse_links(table, where="links")
    except ConfigError as e:
        raise ScenarioError(file, "", str(e)) from None


def _read_doc(text: str, file) -> dict:
    from bridge.tomlfile import TomlFileError, read_layered  # the one home of `extends`

    try:
        return read_layered(text, file)
    except TomlFileError as e:
        raise ScenarioError(e.file, e.key, e.message) from None


def parse(text: str, file: str | Path = "<string>", role: str = "physical") -> Scenario:
    """Validate scenario TOML text for a role (``scenario.extends`` merges a base file first)."""
    if role not in ROLES:
        raise ValueError(f"role must be one of {ROLES}")
    doc = _read_doc(text, file)
    # The intent is removed first, before any validation, in the twin role.
    phys = doc.pop("physical", None)
    known_top = set(SCHEMA) | {"events", "physical", *OPEN_TABLES}
    for name in doc:
        if name not in known_top:
            raise _unknown(file, name, name, known_top)
    sections = {name: Section(_validate_table(file, name, doc.get(name, {}), schema)) for name, schema in SCHEMA.items()}
    n = sections["clusters"].count
    _check_pattern(file, sections)
    _check_fleet(file, sections)
    events = _parse_events(file, doc.get("events", []), n)
    raw_links = doc.get("links", {})
    links = _parse_links(file, raw_links)
    size = sections["fleet"].size
    for name in links:  # a fleet member's own air link: air.<id>, id < fleet.size, only in a fleet
        if name.startswith("air.") and (size == 1 or int(name[4:]) >= size):
            raise ScenarioError(file, f"links.{name}", f"the fleet has {size} DBS{'s' if size > 1 else ''} "
                                f"(air.0 .. air.{size - 1})" if size > 1 else "a fleet of one has the link air only")
    intent = None
    if role == "physical":
        if phys is None or "intent" not in phys:
            raise ScenarioError(file, "physical.intent", "missing required table (the DBS's intent weights)")
        for name in phys:
            if name != "intent":
                raise _unknown(file, f"physical.{name}", name, ["intent"])
        intent = Section(_check_intent(file, phys["intent"], n, sections["fleet"].size))
    return Scenario(str(file), role, sections, events, links, raw_links, intent)


def load(path: str | Path, role: str = "physical") -> Scenario:
    """Read and validate a scenario file for a role (``physical`` or ``twin``)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ScenarioError(p, "", "no such file") from None
    except (IsADirectoryError, PermissionError, UnicodeDecodeError) as e:
        raise ScenarioError(p, "", f"cannot read: {e}") from None
    return parse(text, p, role)


def cluster_variant(sc: Scenario, n_clusters: int) -> Scenario:
    """The ``n_clusters`` point of a cluster sweep: the first n sites (site drawing is
    sequential, so they are the same sites) and, in the physical role, the first n weights."""
    if not 1 <= n_clusters <= sc.clusters.count:
        raise ScenarioError(sc.path, "clusters.count", f"a variant needs 1..{sc.clusters.count} clusters")
    weights = None if sc.intent is None else sc.intent.weights[:n_clusters]
    peaks = sc.users.peak_times_s[:n_clusters]  # the first n clusters' typical peaks (empty: drawn alike)
    return sc.with_overrides(weights=weights, clusters={"count": n_clusters}, users={"peak_times_s": peaks})


def load_or_exit(prog: str, path: str | Path, role: str = "physical") -> Scenario:
    """For command-line tools: load, or print ``prog: error: FILE: KEY: ...`` on stderr and
    exit with code 2."""
    import sys

    try:
        return load(path, role=role)
    except ScenarioError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
