"""Fault specifications of a link direction, parsed from scenario ``[links.*]`` tables.

Scenario form (TOML)::

    [links.air]                 # applies to both directions of the `air` link
    delay = 0.5                 # base one-way delay, scenario seconds
    jitter = 0.1                # spread of the delay distribution (see delay_dist)
    delay_dist = "normal"       # constant | uniform | normal | pareto (default: uniform if jitter > 0)
    loss = 0.01                 # Bernoulli loss probability

    [links.air.down]            # overrides for one direction (twin -> DBS)
    loss = 0.05
    noise = { perception_t = 0.2 }

    [links.sensing.up]
    noise = { wind_u = 0.5, wind_v = 0.5 }   # "erroneous perception"

Directions: ``up`` = toward the twin / toward onboard perception, ``down`` = twin -> DBS.
Every field and its meaning is on :class:`LinkSpec`; unknown keys raise
:class:`~bridge.errors.ConfigError` naming the full key path with a did-you-mean.
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import json
import math
import numbers
from dataclasses import dataclass
from typing import Any, Mapping

from .errors import ConfigError
from .keys import DIRECTIONS, LINKS, chunk, family, is_link
from .messages import REGISTRY

DELAY_DISTS = ("constant", "uniform", "normal", "pareto")

#: every message field value noise may name
NOISE_FIELDS = sorted({f for cls in REGISTRY.values() for f in cls.float_fields()})


@dataclass(frozen=True)
class LinkSpec:
    """Faults of one link direction. All times are scenario seconds. Defaults: a perfect link.

    Pipeline per message: partition -> Bernoulli loss -> Gilbert-Elliott loss -> value noise
    -> encode (and sign) -> corruption -> queue limit -> rate limit -> contact window -> delay
    (+jitter) -> duplication.
    """

    delay: float = 0.0
    """Base one-way delay (s)."""
    jitter: float = 0.0
    """Spread of the delay: uniform: +-jitter; normal: standard deviation; pareto: scale of
    the Lomax (Pareto II) extra delay ``jitter * Lomax(pareto_alpha)``."""
    delay_dist: str = ""
    """constant | uniform | normal | pareto. Empty: uniform if jitter > 0 else constant."""
    pareto_alpha: float = 3.0
    """Shape of the pareto extra delay (> 0; the mean is finite for > 1)."""
    reorder: bool = False
    """True: every message gets its own delay and may overtake (netem). False: delivery keeps
    send order, a message never leaves before its predecessor (Toxiproxy)."""
    loss: float = 0.0
    """Bernoulli (independent) loss probability."""
    ge_p: float = 0.0
    """Gilbert-Elliott: P(good -> bad) per message. 0 disables the model."""
    ge_r: float = 1.0
    """Gilbert-Elliott: P(bad -> good) per message; mean bad-state run is 1/r messages."""
    ge_h: float = 0.0
    """Gilbert-Elliott: P(delivered | bad). netem's third gemodel argument is 1-h."""
    ge_k: float = 1.0
    """Gilbert-Elliott: P(delivered | good). netem's fourth gemodel argument is 1-k."""
    noise: tuple[tuple[str, float], ...] = ()
    """Gaussian value noise {field: sigma} on float / list-of-float message fields."""
    corrupt: float = 0.0
    """Probability a message's encoded bytes get one random byte flipped (caught by the CRC)."""
    duplicate: float = 0.0
    """Probability a message is sent twice (the copy gets its own delay)."""
    rate_msgs: float = 0.0
    """Rate limit, messages per scenario second (0: unlimited); excess waits in the queue."""
    rate_bytes: float = 0.0
    """Rate limit, payload bytes per scenario second (0: unlimited)."""
    queue_limit: int = 0
    """Maximum messages in flight (scheduled, not yet delivered); 0: unlimited. Overflow is dropped."""
    partition: bool = False
    """Deliver nothing while true."""
    contact_period: float = 0.0
    """Intermittent connectivity (0: always connected): the link is up for ``contact_window``
    scenario seconds at the start of every ``contact_period``, counted from the link's time
    origin (:attr:`bridge.link.FaultyLink.time_origin`; the physical process sets it to each
    flight's launch), and always before it.  A message sent while it is down waits (store and forward) and leaves
    when the next window opens, then takes its delay."""
    contact_window: float = 0.0
    """Length of each contact window (s), at most ``contact_period``."""

    def __post_init__(self) -> None:
        dist = self.delay_dist or ("uniform" if self.jitter > 0 else "constant")
        object.__setattr__(self, "delay_dist", dist)
        if isinstance(self.noise, Mapping):
            object.__setattr__(self, "noise", tuple(sorted((str(k), float(v)) for k, v in self.noise.items())))
        else:
            object.__setattr__(self, "noise", tuple(sorted((str(k), float(v)) for k, v in self.noise)))
        _validate(self, "spec")
        defaults = _DEFAULTS or {}
        clean = bool(defaults) and all(getattr(self, k) == v for k, v in defaults.items())
        timing = self.delay > 0 or self.jitter > 0 or self.rate_msgs > 0 or self.rate_bytes > 0 or \
            self.contact_period > 0
        object.__setattr__(self, "_clean", clean)
        object.__setattr__(self, "_timing", timing)

    # ------------------------------------------------------------------ views
    @property
    def noise_map(self) -> dict[str, float]:
        return dict(self.noise)

    @property
    def is_clean(self) -> bool:
        """No fault at all: messages go out inline, unchanged."""
        return self._clean  # type: ignore[attr-defined]

    @property
    def has_timing(self) -> bool:
        """Delay, jitter or a rate limit: messages must be scheduled."""
        return self._timing  # type: ignore[attr-defined]

    def to_mapping(self) -> dict[str, Any]:
        """Plain dict (only non-default fields), the inverse of ``from_mapping``."""
        out: dict[str, Any] = {}
        default = LinkSpec()
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if value != getattr(default, f.name):
                out[f.name] = dict(value) if f.name == "noise" else value
        return out

    def next_open(self, t: float) -> float:
        """The first time >= ``t`` (counted from the time origin) the link is up."""
        if self.contact_period <= 0 or t < 0:  # before the origin: up (the DBS at its base)
            return t
        k, into = divmod(t, self.contact_period)
        return t if into < self.contact_window else (k + 1) * self.contact_period

    def spec_hash(self) -> str:
        """Short stable hash of the spec (acknowledged by endpoints)."""
        text = json.dumps(self.to_mapping(), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:12]

    def replace(self, **changes: Any) -> "LinkSpec":
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_mapping(cls, mapping: Mapping[str, Any], where: str = "link") -> "LinkSpec":
        """Parse one scenario table; ConfigError names the key path (``where.key``)."""
        if not isinstance(mapping, Mapping):
            raise ConfigError(f"{where}: expected a table, got {type(mapping).__name__}")
        names = [f.name for f in dataclasses.fields(cls)]
        kwargs: dict[str, Any] = {}
        for key, value in mapping.items():
            path = f"{where}.{key}"
            if key not in names:
                raise ConfigError(f"unknown key {path}{_did_you_mean(key, names)}")
            kwargs[key] = _convert(key, value, path)
        try:
            spec = cls(**{k: v for k, v in kwargs.items()})
        except ConfigError as exc:
            raise ConfigError(str(exc).replace("spec.", f"{where}.", 1)) from None
        return spec


_DEFAULTS: dict[str, Any] = {f.name: f.default for f in dataclasses.fields(LinkSpec)}
_DEFAULTS["delay_dist"] = "constant"

_FLOAT_FIELDS = {"delay", "jitter", "pareto_alpha", "loss", "ge_p", "ge_r", "ge_h", "ge_k", "corrupt",
                 "duplicate", "rate_msgs", "rate_bytes", "contact_period", "contact_window"}
_PROB_FIELDS = {"loss", "ge_p", "ge_r", "ge_h", "ge_k", "corrupt", "duplicate"}
_BOOL_FIELDS = {"reorder", "partition"}


def _did_you_mean(word: str, choices: list[str]) -> str:
    close = difflib.get_close_matches(word, choices, n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else f" (known: {', '.join(choices)})"


def _convert(key: str, value: Any, path: str) -> Any:
    if key in _FLOAT_FIELDS:
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise ConfigError(f"{path}: expected a number, got {value!r}")
        return float(value)
    if key in _BOOL_FIELDS:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true or false, got {value!r}")
        return value
    if key == "queue_limit":
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise ConfigError(f"{path}: expected an integer, got {value!r}")
        return int(value)
    if key == "delay_dist":
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {value!r}")
        return value
    if key == "noise":
        if not isinstance(value, Mapping):
            raise ConfigError(f"{path}: expected a table {{field = sigma}}, got {value!r}")
        out = {}
        for fname, sigma in value.items():
            fpath = f"{path}.{fname}"
            if fname not in NOISE_FIELDS:
                raise ConfigError(f"unknown noise field {fpath}{_did_you_mean(fname, NOISE_FIELDS)}")
            if isinstance(sigma, bool) or not isinstance(sigma, numbers.Real):
                raise ConfigError(f"{fpath}: expected a number (sigma), got {sigma!r}")
            out[fname] = float(sigma)
        return out
    raise AssertionError(key)


def _validate(spec: LinkSpec, where: str) -> None:
    for name in _FLOAT_FIELDS:
        value = getattr(spec, name)
        if not math.isfinite(value):
            raise ConfigError(f"{where}.{name}: must be finite, got {value!r}")
    for name in _PROB_FIELDS:
        value = getattr(spec, name)
        if not 0.0 <= value <= 1.0:
            raise ConfigError(f"{where}.{name}: must be a probability in [0, 1], got {value!r}")
    if spec.contact_period > 0 and not 0 < spec.contact_window <= spec.contact_period:
        raise ConfigError(f"{where}.contact_window: must be in (0, contact_period = {spec.contact_period}], got "
                          f"{spec.contact_window!r}")
    for name in ("delay", "jitter", "rate_msgs", "rate_bytes", "contact_period", "contact_window"):
        if getattr(spec, name) < 0:
            raise ConfigError(f"{where}.{name}: must be >= 0, got {getattr(spec, name)!r}")
    if spec.pareto_alpha <= 0:
        raise ConfigError(f"{where}.pareto_alpha: must be > 0, got {spec.pareto_alpha!r}")
    if spec.queue_limit < 0:
        raise ConfigError(f"{where}.queue_limit: must be >= 0, got {spec.queue_limit!r}")
    if spec.delay_dist not in DELAY_DISTS:
        raise ConfigError(f"{where}.delay_dist: must be one of {', '.join(DELAY_DISTS)}, got "
                          f"{spec.delay_dist!r}{_did_you_mean(spec.delay_dist, list(DELAY_DISTS))}")
    if spec.delay_dist == "constant" and spec.jitter > 0:
        raise ConfigError(f"{where}.jitter: a constant delay takes no jitter (set delay_dist)")
    if spec.ge_p > 0 and spec.ge_r <= 0:
        raise ConfigError(f"{where}.ge_r: must be > 0 when ge_p > 0 (the bad state would never end)")
    for fname, sigma in spec.noise:
        if fname not in NOISE_FIELDS:
            raise ConfigError(f"unknown noise field {where}.noise.{fname}{_did_you_mean(fname, NOISE_FIELDS)}")
        if not (sigma >= 0 and math.isfinite(sigma)):
            raise ConfigError(f"{where}.noise.{fname}: sigma must be finite and >= 0, got {sigma!r}")


def parse_link(name: str, table: Mapping[str, Any], where: str) -> dict[str, LinkSpec]:
    """Parse ``[links.<name>]`` with optional ``up`` / ``down`` override sub-tables."""
    if not isinstance(table, Mapping):
        raise ConfigError(f"{where}: expected a table, got {type(table).__name__}")
    base = {k: v for k, v in table.items() if k not in DIRECTIONS}
    LinkSpec.from_mapping(base, where)  # report base errors on the base path
    out = {}
    for direction in DIRECTIONS:
        override = table.get(direction, {})
        if not isinstance(override, Mapping):
            raise ConfigError(f"{where}.{direction}: expected a table, got {type(override).__name__}")
        merged = dict(base)
        for key, value in override.items():
            if key == "noise" and isinstance(value, Mapping) and isinstance(base.get("noise"), Mapping):
                merged["noise"] = {**base["noise"], **value}
            else:
                merged[key] = value
        # errors in the override carry the override's path
        for key in override:
            if key not in {f.name for f in dataclasses.fields(LinkSpec)}:
                names = [f.name for f in dataclasses.fields(LinkSpec)]
                raise ConfigError(f"unknown key {where}.{direction}.{key}{_did_you_mean(key, names)}")
        out[direction] = LinkSpec.from_mapping(merged, f"{where}.{direction}" if override else where)
    return out


def parse_links(table: Mapping[str, Any], where: str = "links",
                known: tuple[str, ...] | None = LINKS) -> dict[str, dict[str, LinkSpec]]:
    """Parse the scenario's ``[links]`` table: name -> direction -> LinkSpec.

    Links not named in the table are absent (callers use ``LinkSpec()`` = perfect link).
    With ``known`` set, an unknown link name is a ConfigError with a did-you-mean.  A fleet
    member's air link (``air.<id>``) is its table laid over ``[links.air]``'s, table by table
    (what it does not name is ``air``'s).
    """
    if not isinstance(table, Mapping):
        raise ConfigError(f"{where}: expected a table, got {type(table).__name__}")
    out = {}
    for name, sub in table.items():
        if known is not None and name not in known and not (known == LINKS and is_link(name)):
            raise ConfigError(f"unknown link {where}.{name}{_did_you_mean(name, list(known))}")
        try:
            chunk(name, "link name", wildcard=False)
        except ValueError as exc:
            raise ConfigError(f"{where}.{name}: {exc}") from None
        fam = family(name)
        if fam != name and isinstance(sub, Mapping) and isinstance(table.get(fam), Mapping):
            sub = _layer(table[fam], sub)
        out[name] = parse_link(name, sub, f"{where}.{name}")
    return out


def _layer(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict:
    """``over`` laid over ``base``: a table in both is merged (``over``'s keys win), any other
    value of ``over`` replaces ``base``'s."""
    out = dict(base)
    for k, v in over.items():
        out[k] = _layer(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), Mapping) else v
    return out


def spec_for(links: Mapping[str, Mapping[str, LinkSpec]], name: str, direction: str) -> LinkSpec:
    """The spec of one link direction, a perfect link when the scenario does not name it."""
    return links.get(name, {}).get(direction, LinkSpec())
