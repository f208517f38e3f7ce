"""The ``bridge`` command: run-time fault injection, live watch, link statistics, keys, a router.

    bridge fault set air --loss 0.3 --delay 2.0 --jitter 0.5 [--direction up|down|both] [--partition]
    bridge fault clear air [--direction ...]
    bridge fault show [LINK ...]
    bridge watch 'dronetwin/**/actuation' [--json] [--count N] [--duration S]
    bridge stats [LINK ...] [--json]
    bridge keys new DIR [--force]
    bridge router --listen tcp/127.0.0.1:7447
    bridge record --scenario F --out session.mcap [KEYEXPR ...] [--duration S]
    bridge inspect session.mcap [--json]
    bridge replay session.mcap [--speed X | --lockstep] [--src ROLE] [KEYEXPR ...]

Common options of the commands that talk to a run: ``--connect tcp/127.0.0.1:PORT``
(repeatable), ``--scenario FILE`` (the fleet is the scenario's) or ``--fleet NAME`` (default
``demo``, the fleet of scenarios/paper.toml and so of the demo), ``--mode peer|client`` (default:
the config file's, else client), ``--zenoh-config FILE``, ``--cfg PATH:JSON`` (zenoh config
override, repeatable), ``--wait SECONDS`` (how long to collect replies).
Bad input: a one-line error on stderr and exit code 2.  No endpoint answering: exit 1.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import threading
import time
from typing import Any, Sequence

from . import keys
from .cliargs import Parser, number, positive_float, positive_int, zenoh_options
from .errors import BridgeError, ConfigError, DecodeError, TransportError
from .faults import DELAY_DISTS, LinkSpec
from .keys import DEFAULT_FLEET, DIRECTIONS, LINKS, is_link
from .messages import decode, to_dict



def _common() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(add_help=False)
    g = zenoh_options(p, "zenoh endpoint to listen on (repeatable; default none)",
                      "zenoh endpoint to connect to (repeatable; default $DRONETWIN_ENDPOINT, else tcp/127.0.0.1:7447, "
                      "unless the --zenoh-config file names some)", modes=("peer", "client"),
                      mode_default="client: a client reaches every process through the router, a peer may not",
                      keys=False)
    g.add_argument("--scenario", metavar="FILE",
                   help="the run's scenario file: its fleet (and nothing else) is used")
    g.add_argument("--fleet", default=None,
                   help=f"fleet namespace (default: the --scenario file's, else {DEFAULT_FLEET!r}, the demo's)")
    g.add_argument("--keys", metavar="DIR",
                   help="the run's keys directory: its operator.key signs fault set / clear, its physical.key and "
                        "twin.key authenticate what record derives channels from (default: the directory "
                        "$DRONETWIN_KEYS, else the single secret $DRONETWIN_KEY, else the demo's runs/live/keys if it "
                        "is there)")
    g.add_argument("--wait", type=positive_float, default=0.5, metavar="S",
                   help="seconds to collect endpoint replies (default 0.5)")
    g.add_argument("--timeout", type=positive_float, default=3.0, metavar="S",
                   help="seconds to wait for the zenoh endpoint to answer at start (default 3; a run still starting, "
                        "or one on another host, may need more)")
    g.add_argument("--expect", type=positive_int, metavar="N", help="stop waiting once N endpoints replied")
    return p


def _link_name(text: str) -> str:
    if is_link(text):  # air.<id>: one DBS's air link in a fleet (air: all of them)
        return text
    import difflib

    close = difflib.get_close_matches(text, LINKS, n=1)
    hint = f"did you mean {close[0]!r}? " if close else ""
    raise argparse.ArgumentTypeError(f"unknown link {text!r} ({hint}links: {', '.join(LINKS)})")


def build_parser() -> argparse.ArgumentParser:
    common = _common()
    parser = Parser(prog="bridge", description="Fault injection, live watch and link statistics for the "
                                               "dronetwin zenoh links; key files and a standalone router.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _fault_parser(sub, common)
    _watch_parsers(sub, common)
    _keys_and_router_parsers(sub)
    _recording_parsers(sub, common)
    return parser


def _fault_parser(sub, common) -> None:
    """``bridge fault set|clear|show``."""
    fault = sub.add_parser("fault", help="set, clear or show a link's faults")
    fsub = fault.add_subparsers(dest="fault_command", required=True, metavar="ACTION")

    fset = fsub.add_parser("set", parents=[common], help="replace a link's faults (options not given = no fault)",
                           description="Replace a link's fault spec at every endpoint of a run (options not given "
                                       "mean no such fault).")
    fset.add_argument("link", type=_link_name, help=f"link name ({', '.join(LINKS)}; air.ID: one DBS's air link in a fleet)")
    fset.add_argument("--direction", choices=("up", "down", "both"), default="both",
                      help="up: toward the twin and onboard perception, down: twin -> DBS (default both)")
    fset.add_argument("--delay", type=number, help="base delay, scenario seconds")
    fset.add_argument("--jitter", type=number, help="delay spread, scenario seconds")
    fset.add_argument("--dist", dest="delay_dist", choices=DELAY_DISTS, help="delay distribution")
    fset.add_argument("--pareto-alpha", type=number, help="shape of the pareto delay (default 3)")
    fset.add_argument("--reorder", action="store_true", help="let jitter reorder messages (netem-style)")
    fset.add_argument("--loss", type=number, help="Bernoulli loss probability (1: a partition)")
    fset.add_argument("--ge", nargs="+", type=number, metavar="P",
                      help="Gilbert-Elliott burst loss: p r [h [k]] (netem's gemodel)")
    fset.add_argument("--noise", action="append", default=[], metavar="FIELD=SIGMA",
                      help="Gaussian value noise on a message field (repeatable), e.g. wind_u=0.5")
    fset.add_argument("--corrupt", type=number, help="byte corruption probability")
    fset.add_argument("--duplicate", type=number, help="duplication probability")
    fset.add_argument("--rate-msgs", type=number, help="rate limit, messages per scenario second")
    fset.add_argument("--rate-bytes", type=number, help="rate limit, bytes per scenario second")
    fset.add_argument("--queue-limit", type=int, help="maximum messages in flight")
    fset.add_argument("--partition", action="store_true", help="deliver nothing")
    fset.add_argument("--contact-period", type=number, metavar="S",
                      help="intermittent connectivity: a contact window opens every S scenario seconds")
    fset.add_argument("--contact-window", type=number, metavar="S",
                      help="length of each contact window (messages sent outside one wait for the next)")

    fclear = fsub.add_parser("clear", parents=[common], help="restore a link's scenario faults",
                             description="Restore a link's fault spec to each endpoint's scenario spec.")
    fclear.add_argument("link", type=_link_name, help=f"link name ({', '.join(LINKS)}; air.ID: one DBS's air link in a fleet)")
    fclear.add_argument("--direction", choices=("up", "down", "both"), default="both",
                        help="which direction to restore (default both)")

    fshow = fsub.add_parser("show", parents=[common], help="print the faults in force at each endpoint",
                            description="Print the fault spec in force at each endpoint of a run.")
    fshow.add_argument("links", nargs="*", type=_link_name, help=f"links (default: {' '.join(LINKS)})")
    fshow.add_argument("--json", action="store_true", help="one JSON object per endpoint")


def _watch_parsers(sub, common) -> None:
    """``bridge watch`` and ``bridge stats``."""
    watch = sub.add_parser("watch", parents=[common], help="print decoded messages live",
                           description="Print every message matching a key expression as it arrives, decoded.")
    watch.add_argument("keyexpr", help="zenoh key expression, e.g. 'dronetwin/**/actuation'")
    watch.add_argument("--json", action="store_true", help="one JSON object per line")
    watch.add_argument("--count", type=positive_int, metavar="N", help="exit after N messages")
    watch.add_argument("--duration", type=positive_float, metavar="S", help="exit after S wall seconds")

    stats = sub.add_parser("stats", parents=[common], help="print per-link counters of each endpoint",
                           description="Print every endpoint's per-link counters.")
    stats.add_argument("links", nargs="*", type=_link_name, help=f"links (default: {' '.join(LINKS)})")
    stats.add_argument("--json", action="store_true", help="one JSON object per endpoint and link")


def _keys_and_router_parsers(sub) -> None:
    """``bridge keys new`` and ``bridge router``."""
    kp = sub.add_parser("keys", help="make the fleet's key files", description="Make the fleet's key files.")
    ksub = kp.add_subparsers(dest="keys_command", required=True, metavar="ACTION")
    knew = ksub.add_parser("new", help="a new keys directory with a fresh random key per role (mode 0600)",
                           description="Create DIR (mode 0700) with a fresh random 32-byte key per role (physical, "
                                       "sensing, twin, operator; mode 0600) for --keys DIR of physical, twin and "
                                       "the bridge tools.")
    knew.add_argument("dir", metavar="DIR", help="the keys directory to create")
    knew.add_argument("--force", action="store_true", help="replace a key already there")

    rp = sub.add_parser("router", help="run a standalone zenoh router (for processes on several hosts)",
                        description="Run a zenoh router until stopped, for a run whose processes all connect to "
                                    "it (see docs/live.md).")
    rp.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                    help="endpoint to listen on (repeatable; default $DRONETWIN_ENDPOINT, else tcp/127.0.0.1:7447)")
    rp.add_argument("--zenoh-config", metavar="FILE", help="zenoh JSON5 config file (e.g. with an ACL)")
    rp.add_argument("--cfg", action="append", default=[], metavar="PATH:JSON", help="zenoh config override")
    rp.add_argument("--duration", type=positive_float, metavar="S", help="exit after S wall seconds")


def _recording_parsers(sub, common) -> None:
    """``bridge record``, ``bridge inspect`` and ``bridge replay``."""
    rec = sub.add_parser("record", parents=[common], help="record every message on the fleet's keys to an MCAP file",
                         description="Record every payload on the fleet's keys (default all of them) as zenoh "
                                     "delivers it, unchanged, to an MCAP file: one channel per key, and derived "
                                     "channels in Foxglove's schemas beside them, from what the run's keys "
                                     "authenticate (docs/live.md). Runs until "
                                     "Ctrl-C / SIGTERM or --duration; a killed recorder leaves a file readable "
                                     "up to its last flushed chunk.")
    rec.add_argument("keyexprs", nargs="*", metavar="KEYEXPR",
                     help="zenoh key expressions to record (default: dronetwin/<fleet>/**)")
    rec.add_argument("--out", required=True, metavar="FILE", help="the MCAP file to write (replaced if there)")
    rec.add_argument("--duration", type=positive_float, metavar="S", help="stop after S wall seconds")
    rec.add_argument("--flush", type=positive_float, default=1.0, metavar="S",
                     help="write the chunk in progress to the file at least every S wall seconds (default 1)")
    rec.add_argument("--raw-only", action="store_true", help="no derived Foxglove channels")

    ins = sub.add_parser("inspect", help="per-key counts, time span, gaps and decode errors of a recording",
                         description="Read an MCAP recording and print one table: per key its message count, "
                                     "decode errors, receive-time span and largest gap, scenario-time span.")
    ins.add_argument("file", metavar="FILE", help="an MCAP file made by bridge record (or twin/physical --record)")
    ins.add_argument("--json", action="store_true", help="one JSON object instead of the table")

    rpl = sub.add_parser("replay", parents=[common], help="publish a recording back on zenoh",
                         description="Publish a recording's raw channels back on zenoh, in recorded order: with the "
                                     "recorded timing (scaled by --speed), or --lockstep: as the lockstep master, "
                                     "each recorded clock tick waiting for a live follower's ack (a twin run "
                                     "against a past session). Give --listen ENDPOINT (peer mode) for a twin to "
                                     "connect to, or --connect to a router.")
    rpl.add_argument("file", metavar="FILE", help="an MCAP file made by bridge record")
    rpl.add_argument("keyexprs", nargs="*", metavar="KEYEXPR", help="replay only keys matching these (default all)")
    how = rpl.add_mutually_exclusive_group()
    how.add_argument("--speed", type=positive_float, default=1.0, metavar="X",
                     help="replay X times as fast as recorded (default 1)")
    how.add_argument("--lockstep", action="store_true",
                     help="step by step: after each recorded clock tick wait for the follower's ack of it "
                          "(recorded acks are not replayed)")
    rpl.add_argument("--src", metavar="ROLE", action="append", default=[],
                     help="replay only payloads sent by this role (their src; repeatable), e.g. physical to run a "
                          "twin against the recording; undecodable payloads are then skipped and counted")
    rpl.add_argument("--wait-peer", type=positive_float, default=60.0, metavar="S",
                     help="--lockstep: wall seconds to wait for a follower's hello before starting, and for each "
                          "ack (default 60)")
    rpl.add_argument("--skip-damaged", action="store_true",
                     help="on a damaged part of the file, stop reading there but exit 0 (default: exit 1)")


def spec_from_args(args: argparse.Namespace) -> LinkSpec:
    mapping: dict[str, Any] = {}
    for name in ("delay", "jitter", "delay_dist", "pareto_alpha", "loss", "corrupt", "duplicate", "rate_msgs",
                 "rate_bytes", "queue_limit", "contact_period", "contact_window"):
        value = getattr(args, name)
        if value is not None:
            mapping[name] = value
    if args.reorder:
        mapping["reorder"] = True
    if args.partition:
        mapping["partition"] = True
    if args.ge:
        if len(args.ge) > 4:
            raise ConfigError("--ge takes p r [h [k]]")
        for name, value in zip(("ge_p", "ge_r", "ge_h", "ge_k"), args.ge):
            mapping[name] = value
    if args.noise:
        noise = {}
        for item in args.noise:
            name, sep, sigma = item.partition("=")
            try:
                noise[name] = float(sigma)
            except ValueError:
                raise ConfigError(f"--noise expects FIELD=SIGMA, got {item!r}") from None
            if not sep or not name:
                raise ConfigError(f"--noise expects FIELD=SIGMA, got {item!r}")
        mapping["noise"] = noise
    try:
        return LinkSpec.from_mapping(mapping, "fault")
    except ConfigError as exc:
        text = re.sub(r"fault\.noise\.(\w+)", r"--noise \1", str(exc))
        text = re.sub(r"fault\.(\w+)", lambda m: "--" + m.group(1).replace("_", "-"), text)
        raise ConfigError(text) from None


def _directions(choice: str) -> tuple[str, ...]:
    return DIRECTIONS if choice == "both" else (choice,)


def _fleet(args: argparse.Namespace) -> str:
    """--fleet, else the --scenario file's fleet, else the default (the demo's)."""
    if args.fleet is not None:
        return keys.chunk(args.fleet, "fleet", wildcard=False)
    if args.scenario:
        from .tomlfile import load_layered

        doc = load_layered(args.scenario)
        table = doc.get("scenario", {})
        fleet = table.get("fleet", DEFAULT_FLEET) if isinstance(table, dict) else DEFAULT_FLEET
        try:
            return keys.chunk(fleet, "fleet", wildcard=False)
        except BridgeError as exc:
            raise ConfigError(f"{args.scenario}: scenario.fleet: {exc}") from None
    return DEFAULT_FLEET


DEMO_KEYS = "runs/live/keys"
"""Where the demo writes its keys: the tools' last resort, taken only if nothing names keys."""
KEYS_ENV = "DRONETWIN_KEYS"
"""A keys directory (``bridge keys new DIR``)."""
SECRET_ENV = "DRONETWIN_KEY"
"""A single secret every role's key is derived from."""
DERIVED_FROM = ("physical", "twin")
"""The roles whose messages `bridge record` derives channels from: their keys are needed to check them."""


def run_keys(args: argparse.Namespace, need: tuple[str, ...]) -> tuple[str, Any]:
    """Where the run's keys are and their KeyRing, holding every key id in ``need``, in this
    order: ``--keys DIR``; the directory ``$DRONETWIN_KEYS``; the single secret ``$DRONETWIN_KEY``
    (every role's key derived from it); only then the demo's ``runs/live/keys``, if it is there.
    What is named wins over what is merely found: a directory an earlier demo left behind never
    overrides a key the user set.  The first string says where the keys came from (``--keys
    DIR``, ``$DRONETWIN_KEYS (DIR)``, ``$DRONETWIN_KEY``, ``runs/live/keys (found on disk)``) and
    is also the ring's ``source``; ``("", None)`` if none of them is there.  A named source that
    is unusable is a ConfigError naming it (it is never skipped for the next one)."""
    import os

    from .auth import KeyRing, load_key

    env_dir = os.environ.get(KEYS_ENV, "").strip()
    if args.keys:
        where, d = f"--keys {args.keys}", args.keys
    elif env_dir:
        where, d = f"${KEYS_ENV} ({env_dir})", env_dir
    elif os.environ.get(SECRET_ENV):
        where = f"${SECRET_ENV}"
        try:
            return where, KeyRing.from_secret(load_key(env=SECRET_ENV), where)
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from None
    elif os.path.isdir(DEMO_KEYS):
        where, d = f"{DEMO_KEYS} (found on disk)", DEMO_KEYS
    else:
        return "", None
    try:
        ring = KeyRing.from_dir(d)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None
    ring.source = where
    return where, ring.require(need)


def operator_keys(args: argparse.Namespace) -> Any:
    """The operator's KeyRing for fault set / clear (:func:`run_keys`; its ``source`` says where
    it came from, for the message of a command nobody acknowledged)."""
    ring = run_keys(args, ("operator",))[1]
    if ring is None:
        raise ConfigError(f"fault set / clear are signed with the operator's key: pass --keys DIR (or set "
                          f"${KEYS_ENV} or ${SECRET_ENV}; the demo's is {DEMO_KEYS}; `bridge keys new DIR` makes one)")
    return ring


def _open(args: argparse.Namespace, default_mode: str = "client") -> Any:
    from .transport import ZenohTransport, default_endpoint, parse_cfg, zenoh_config

    conf = zenoh_config(listen=args.listen, connect=args.connect, mode=args.mode, default_mode=default_mode,
                        overrides=parse_cfg(args.cfg), file=args.zenoh_config,
                        defaults={"connect/endpoints": [] if args.listen and not args.connect else [default_endpoint()],
                                  "connect/timeout_ms": int(1000 * getattr(args, "timeout", 3.0)),
                                  "connect/exit_on_failure": True})
    try:
        return ZenohTransport(conf, name="cli")
    except TransportError:
        from .transport import effective

        where = ", ".join(effective(conf, "connect/endpoints") or []) or "the configured endpoints"
        raise TransportError(f"nothing answered at {where} within {getattr(args, 'timeout', 3.0):g} s (is the run "
                             f"started? the demo prints its port; pass --connect ENDPOINT, or a longer --timeout)") from None


def _nobody(args: argparse.Namespace, tr: Any, what: str) -> None:
    """Say on stderr that nobody answered, and which fleets are alive here, if any."""
    from .lockstep import alive_roles

    live = alive_roles(tr, "*", timeout=min(args.wait, 1.0))
    if args.fleet_name in live:
        hint = f"the fleet's live processes: {', '.join(sorted(live[args.fleet_name]))}; try a longer --wait"
    elif live:
        names = sorted(live)
        hint = f"no process of fleet {args.fleet_name!r} is alive here; live fleets: {', '.join(names)} " \
               f"(use --fleet {names[0]} or --scenario FILE)"
    else:
        hint = "no dronetwin process is alive at this endpoint (is the run started, and is --connect right?)"
    sys.stderr.write(f"bridge: {what}; {hint}\n")


def _print_acks(acks: list, out: Any) -> None:
    for ack in acks:
        status = f"ERROR {ack.error}" if ack.error else "ok"
        out.write(f"{ack.endpoint:<28} {ack.spec_hash}  {status}  {json.dumps(ack.spec, sort_keys=True)}\n")


def _roles(acks: list) -> set[str]:
    return {a.endpoint.split("/")[0] for a in acks}


def _check_all_answered(args: argparse.Namespace, tr: Any, got: set[str]) -> int:
    """1 (and a line on stderr) if a process of the fleet that is alive did not answer."""
    from .lockstep import alive_roles

    live = alive_roles(tr, args.fleet_name, timeout=min(args.wait, 1.0)).get(args.fleet_name, set())
    missing = sorted(r for r in live - got if r in ("physical", "twin"))
    if missing:
        sys.stderr.write(f"bridge: {', '.join(missing)} (alive) did not answer within {args.wait:g} s; "
                         f"try --wait 2\n")
        return 1
    return 0


def cmd_fault(args: argparse.Namespace, tr: Any, out: Any) -> int:
    from .control import ControlClient

    client = ControlClient(tr, args.fleet_name, keyring=args.keyring)
    if args.fault_command == "show":
        rows = []
        for link in args.links or LINKS:
            rows += client.show(link, wait=args.wait, expect=args.expect)
        if args.json:
            for ack in rows:
                out.write(json.dumps(to_dict(ack)) + "\n")
        else:
            _print_acks(rows, out)
        if not rows:
            _nobody(args, tr, "no endpoint answered")
            return 1
        return 0
    if args.fault_command == "set":
        spec = spec_from_args(args)
        acks = client.set(args.link, {d: spec for d in _directions(args.direction)}, wait=args.wait,
                          expect=args.expect)
    else:
        acks = client.clear(args.link, _directions(args.direction), wait=args.wait, expect=args.expect)
    _print_acks(acks, out)
    if not acks:
        _nobody(args, tr, f"no endpoint of link {args.link!r} in fleet {args.fleet_name!r} acknowledged "
                          f"within {args.wait:g} s; it was signed with the operator key from {args.keyring.source}, "
                          f"and an endpoint holding another operator key ignores it (a key mismatch: pass the run's "
                          f"--keys DIR)")
        return 1
    out.write(f"{len(acks)} endpoint(s) acknowledged\n")
    if any(a.error for a in acks):
        return 1
    return _check_all_answered(args, tr, _roles(acks))


STAT_COLUMNS = ("sent", "transmitted", "received", "delivered", "dropped", "duplicated", "duplicates",
                "reordered", "decode_errors", "delay_p50", "delay_p99")


def _fmt(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, dict):
        return "/".join(str(value.get(c, 0)) for c in ("partition", "loss", "burst", "queue"))
    return str(value)


def cmd_stats(args: argparse.Namespace, tr: Any, out: Any) -> int:
    from .control import ControlClient

    client = ControlClient(tr, args.fleet_name)
    rows = []
    for link in args.links or LINKS:
        rows += client.stats(link, wait=args.wait, expect=args.expect)
    if args.json:
        for row in rows:
            out.write(json.dumps({**row.counters, "endpoint": row.endpoint, "link": row.link}) + "\n")
    else:
        out.write(f"{'endpoint':<28} " + " ".join(f"{c:>12}" for c in STAT_COLUMNS) + "\n")
        for row in rows:
            out.write(f"{row.endpoint:<28} " + " ".join(f"{_fmt(row.counters.get(c)):>12}" for c in STAT_COLUMNS)
                      + "\n")
        out.write("(dropped = partition/loss/burst/queue; delays in scenario seconds)\n")
    if not rows:
        _nobody(args, tr, f"no endpoint in fleet {args.fleet_name!r} answered within {args.wait:g} s")
        return 1
    return 0


def format_message(key: str, msg: Any) -> str:
    d = to_dict(msg)
    head = f"t={d.pop('t'):.3f} seq={d.pop('seq')} src={d.pop('src') or '-'} {key} {d.pop('kind')}"
    d.pop("v")
    body = " ".join(f"{k}={json.dumps(v, separators=(',', ':'))}" for k, v in d.items())
    return f"{head} {body}"


def cmd_watch(args: argparse.Namespace, tr: Any, out: Any) -> int:
    done = threading.Event()
    lock = threading.Lock()
    count = [0]

    def on_payload(key: str, payload: bytes) -> None:
        try:
            msg = decode(payload)
            line = json.dumps({"key": key, **to_dict(msg)}) if args.json else format_message(key, msg)
        except DecodeError as exc:
            line = json.dumps({"key": key, "error": str(exc), "size": len(payload)}) if args.json \
                else f"{key} undecodable ({len(payload)} bytes): {exc}"
        with lock:
            if done.is_set():
                return
            out.write(line + "\n")
            out.flush()
            count[0] += 1
            if args.count is not None and count[0] >= args.count:
                done.set()

    try:
        tr.subscribe(args.keyexpr, on_payload)
    except BridgeError as exc:
        raise ConfigError(f"watch {args.keyexpr!r}: {exc}") from None
    deadline = None if args.duration is None else time.monotonic() + args.duration
    try:
        while not done.is_set():
            if deadline is not None and time.monotonic() >= deadline:
                break
            done.wait(0.1 if deadline is None else max(0.0, min(0.1, deadline - time.monotonic())))
    except KeyboardInterrupt:
        pass
    done.set()
    return 0


def _check_out(path: str) -> None:
    """An output file that can be made (bad input otherwise)."""
    from .record import unwritable

    why = unwritable(path)
    if why:
        raise ConfigError(f"--out {path}: {why}")


def cmd_keys(args: argparse.Namespace, out: Any) -> int:
    from .auth import new_keys

    d = new_keys(args.dir, overwrite=args.force)
    out.write(f"{d}: a new key per role (physical, sensing, twin, operator; mode 0600); give each process "
              f"--keys {args.dir} (docs/protocol.md: which files each host needs)\n")
    return 0


def cmd_router(args: argparse.Namespace, out: Any) -> int:
    from .transport import ZenohTransport, default_endpoint, parse_cfg, zenoh_config

    conf = zenoh_config(listen=args.listen, mode="router", overrides=parse_cfg(args.cfg), file=args.zenoh_config,
                        defaults={"listen/endpoints": [default_endpoint()]})
    stop = threading.Event()
    import signal

    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    with ZenohTransport(conf, name="router") as tr:
        from .transport import effective

        out.write(f"bridge: router {tr.zid()} listening on {', '.join(effective(conf, 'listen/endpoints'))}\n")
        out.flush()
        try:
            stop.wait(args.duration)
        except KeyboardInterrupt:
            pass
    return 0


def _keyexprs(args: argparse.Namespace) -> list[str]:
    """The command's key expressions, checked (bad input: ConfigError) before connecting."""
    import zenoh

    exprs = list(args.keyexprs) or ([keys.all_keys(args.fleet_name)] if args.command == "record" else [])
    for e in exprs:
        try:
            zenoh.KeyExpr(e)
        except Exception:
            raise ConfigError(f"not a zenoh key expression: {e!r} (e.g. 'dronetwin/{args.fleet_name}/**')") from None
    return exprs


def cmd_record(args: argparse.Namespace, tr: Any, out: Any) -> int:
    from .record import Recorder, Tap

    derive, derived_from = None, "raw channels only (--raw-only)"
    if not args.raw_only:
        # what the derived channels show is what the run's own keys vouch for: a forged position or
        # actuation is recorded raw like everything else, and drawn nowhere
        where, ring = run_keys(args, ())
        missing = [k + ".key" for k in DERIVED_FROM if ring is not None and k not in ring]
        if ring is None or missing:
            why = (f"{where} has no {' or '.join(missing)}" if missing else
                   f"no keys were found (--keys DIR, ${KEYS_ENV}, ${SECRET_ENV} or {DEMO_KEYS})")
            derived_from = f"raw channels only: derived channels show only authenticated messages, and {why}"
        else:
            from .derive import Deriver

            derive = Deriver(args.fleet_name, keyring=ring)
            derived_from = f"derived channels from what the keys of {where} authenticate"
    rec = args.recorder = Recorder(args.out, fleet=args.fleet_name, keyexprs=tuple(args.exprs), flush_s=args.flush,
                                   derive=derive, source="bridge record")
    stop = threading.Event()
    import signal

    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    tap = Tap(tr, args.exprs, rec.add)
    try:
        out.write(f"bridge: recording {' '.join(args.exprs)} to {args.out}; {derived_from}\n")
        out.flush()
        try:
            stop.wait(args.duration)
        except KeyboardInterrupt:
            pass
    finally:
        tap.close()
        rec.close()
    refused = f", {derive.refused} payloads not derived (not authenticated or not decoded)" if derive else ""
    out.write(f"bridge: recorded {rec.messages} messages on {len(rec.counts)} keys (+{rec.derived} derived{refused}) "
              f"to {args.out}\n")
    return 0


def cmd_inspect(args: argparse.Namespace, out: Any) -> int:
    from .record import format_inspect, inspect

    report = inspect(args.file)
    out.write((json.dumps(report) if args.json else format_inspect(report)) + "\n")
    if report["damage"]:
        sys.stderr.write(f"bridge: {args.file}: damaged: {report['damage']}\n")
        return 1
    return 0


def cmd_replay(args: argparse.Namespace, tr: Any, out: Any) -> int:
    from .replay import replay

    res = replay(args.file, tr, keyexprs=args.exprs, speed=args.speed, lockstep=args.lockstep,
                 srcs=tuple(args.src), wait_s=args.wait_peer, fleet=args.fleet_given,
                 echo=lambda s: (out.write(s + "\n"), out.flush()))
    out.write(res.summary() + "\n")
    if res.error:
        sys.stderr.write(f"bridge: {args.file}: {res.error}\n")
        return 1
    if res.damage and not args.skip_damaged:
        sys.stderr.write(f"bridge: {args.file}: damaged, replay stopped there: {res.damage}\n")
        return 1
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    out = sys.stdout
    try:
        if args.command == "keys":
            return cmd_keys(args, out)
        if args.command == "router":
            return cmd_router(args, out)
        if args.command == "inspect":
            return cmd_inspect(args, out)
        if args.command == "replay":
            from .record import _open as open_recording

            open_recording(args.file).close()  # missing / not MCAP: bad input, before connecting
            args.fleet_given = args.fleet if args.fleet is not None or args.scenario else None
        if args.command in ("record", "replay"):
            args.fleet_name = _fleet(args)
            args.exprs = _keyexprs(args)
            if args.command == "record":
                _check_out(args.out)
        if args.command == "fault" and args.fault_command == "set":
            spec_from_args(args)  # validate before connecting
        args.keyring = operator_keys(args) if args.command == "fault" and args.fault_command != "show" else None
        if args.command not in ("record", "replay"):
            args.fleet_name = _fleet(args)
        tr = _open(args, default_mode="peer" if args.command == "replay" and args.listen and not args.connect
                   else "client")
    except ConfigError as exc:
        sys.stderr.write(f"bridge: error: {exc}\n")
        return 2
    except BridgeError as exc:
        sys.stderr.write(f"bridge: {str(exc).split(' at /')[0]}\n")
        return 1
    try:
        if args.command == "fault":
            return cmd_fault(args, tr, out)
        if args.command == "stats":
            return cmd_stats(args, tr, out)
        if args.command == "record":
            return cmd_record(args, tr, out)
        if args.command == "replay":
            return cmd_replay(args, tr, out)
        return cmd_watch(args, tr, out)
    except ConfigError as exc:
        sys.stderr.write(f"bridge: error: {exc}\n")
        return 2
    except BridgeError as exc:
        sys.stderr.write(f"bridge: {exc}\n")
        return 1
    except BrokenPipeError:
        return 0
    finally:
        tr.close()


if __name__ == "__main__":
    sys.exit(main())
