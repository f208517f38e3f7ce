"""The ``bridge`` command: run-time fault injection, live watch, link statistics.

    bridge fault set air --loss 0.3 --delay 2.0 --jitter 0.5 [--direction up|down|both] [--partition]
    bridge fault clear air [--direction ...]
    bridge fault show [LINK ...]
    bridge watch 'dronetwin/**/actuation' [--json] [--count N] [--duration S]
    bridge stats [LINK ...] [--json]

Common options (on every subcommand): ``--connect tcp/127.0.0.1:PORT`` (repeatable),
``--fleet NAME``, ``--mode peer|client``, ``--zenoh-config FILE``, ``--cfg PATH:JSON``
(zenoh config override, repeatable), ``--wait SECONDS`` (how long to collect acks).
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
from .errors import BridgeError, ConfigError, DecodeError
from .faults import DELAY_DISTS, LinkSpec
from .keys import DIRECTIONS, LINKS
from .messages import decode, to_dict

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"


class _Parser(argparse.ArgumentParser):
    def __init__(self, *a: Any, **kw: Any) -> None:
        kw.setdefault("allow_abbrev", False)
        super().__init__(*a, **kw)

    def error(self, message: str) -> None:  # one line, exit 2
        self.exit(2, f"{self.prog}: error: {message}\n")


class UsageError(Exception):
    """Bad command-line input (exit 2)."""


def _common() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(add_help=False)
    g = p.add_argument_group("connection")
    g.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help=f"zenoh endpoint to connect to (repeatable; default {DEFAULT_CONNECT})")
    g.add_argument("--listen", action="append", metavar="ENDPOINT", default=[],
                   help="zenoh endpoint to listen on (repeatable; default none)")
    g.add_argument("--mode", choices=("peer", "client"), default="peer", help="zenoh mode (default peer)")
    g.add_argument("--fleet", default="default", help="fleet namespace (default: default)")
    g.add_argument("--zenoh-config", metavar="FILE", help="zenoh json5 config file")
    g.add_argument("--cfg", action="append", default=[], metavar="PATH:JSON",
                   help="zenoh config override, e.g. 'transport/auth/usrpwd/user:\"twin\"' (repeatable)")
    g.add_argument("--wait", type=_positive, default=0.5, metavar="S",
                   help="seconds to collect endpoint replies (default 0.5)")
    g.add_argument("--expect", type=int, metavar="N", help="stop waiting once N endpoints replied")
    return p


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return value


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None


def _link_name(text: str) -> str:
    try:
        return keys.chunk(text, "link name", wildcard=False)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def build_parser() -> argparse.ArgumentParser:
    common = _common()
    common.allow_abbrev = False
    parser = _Parser(prog="bridge", description="Fault injection, live watch and link statistics for the "
                                                "dronetwin zenoh links.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    fault = sub.add_parser("fault", help="set, clear or show a link's faults")
    fsub = fault.add_subparsers(dest="fault_command", required=True, parser_class=_Parser)

    fset = fsub.add_parser("set", parents=[common], help="replace a link's faults (unspecified = none)")
    fset.add_argument("link", type=_link_name, help=f"link name ({', '.join(LINKS)})")
    fset.add_argument("--direction", choices=("up", "down", "both"), default="both")
    fset.add_argument("--delay", type=_number, help="base delay, scenario seconds")
    fset.add_argument("--jitter", type=_number, help="delay spread, scenario seconds")
    fset.add_argument("--dist", dest="delay_dist", choices=DELAY_DISTS, help="delay distribution")
    fset.add_argument("--pareto-alpha", type=_number)
    fset.add_argument("--reorder", action="store_true", help="let jitter reorder messages (netem-style)")
    fset.add_argument("--loss", type=_number, help="Bernoulli loss probability")
    fset.add_argument("--ge", nargs="+", type=_number, metavar="P", help="Gilbert-Elliott p r [h [k]]")
    fset.add_argument("--noise", action="append", default=[], metavar="FIELD=SIGMA",
                      help="Gaussian value noise on a message field (repeatable)")
    fset.add_argument("--corrupt", type=_number, help="byte corruption probability")
    fset.add_argument("--duplicate", type=_number, help="duplication probability")
    fset.add_argument("--rate-msgs", type=_number, help="rate limit, messages per scenario second")
    fset.add_argument("--rate-bytes", type=_number, help="rate limit, bytes per scenario second")
    fset.add_argument("--queue-limit", type=int, help="maximum messages in flight")
    fset.add_argument("--partition", action="store_true", help="deliver nothing")

    fclear = fsub.add_parser("clear", parents=[common], help="restore a link's scenario faults")
    fclear.add_argument("link", type=_link_name)
    fclear.add_argument("--direction", choices=("up", "down", "both"), default="both")

    fshow = fsub.add_parser("show", parents=[common], help="print the faults in force at each endpoint")
    fshow.add_argument("links", nargs="*", type=_link_name, help=f"links (default: {' '.join(LINKS)})")
    fshow.add_argument("--json", action="store_true")

    watch = sub.add_parser("watch", parents=[common], help="print decoded messages live")
    watch.add_argument("keyexpr", help="zenoh key expression, e.g. 'dronetwin/**/actuation'")
    watch.add_argument("--json", action="store_true", help="one JSON object per line")
    watch.add_argument("--count", type=int, metavar="N", help="exit after N messages")
    watch.add_argument("--duration", type=_positive, metavar="S", help="exit after S wall seconds")

    stats = sub.add_parser("stats", parents=[common], help="print per-link counters of each endpoint")
    stats.add_argument("links", nargs="*", type=_link_name, help=f"links (default: {' '.join(LINKS)})")
    stats.add_argument("--json", action="store_true")
    return parser


def spec_from_args(args: argparse.Namespace) -> LinkSpec:
    mapping: dict[str, Any] = {}
    for name in ("delay", "jitter", "delay_dist", "pareto_alpha", "loss", "corrupt", "duplicate", "rate_msgs",
                 "rate_bytes", "queue_limit"):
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


def _open(args: argparse.Namespace) -> Any:
    from .transport import ZenohTransport, zenoh_config

    overrides: dict[str, Any] = {"connect/timeout_ms": 3000, "connect/exit_on_failure": True}
    for item in args.cfg:
        path, sep, value = item.partition(":")
        if not sep or not path:
            raise ConfigError(f"--cfg expects PATH:JSON, got {item!r}")
        try:
            json.loads(value)
        except ValueError:
            raise ConfigError(f"--cfg {path}: value is not JSON: {value!r}") from None
        overrides[path] = value
    conf = zenoh_config(listen=args.listen, connect=args.connect or [DEFAULT_CONNECT], mode=args.mode,
                        overrides=overrides, file=args.zenoh_config)
    return ZenohTransport(conf, name="cli")


def _print_acks(acks: list, out: Any) -> None:
    for ack in acks:
        status = f"ERROR {ack.error}" if ack.error else "ok"
        out.write(f"{ack.endpoint:<28} {ack.spec_hash}  {status}  {json.dumps(ack.spec, sort_keys=True)}\n")


def cmd_fault(args: argparse.Namespace, tr: Any, out: Any) -> int:
    from .control import ControlClient

    client = ControlClient(tr, args.fleet)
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
            sys.stderr.write("bridge: no endpoint answered\n")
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
        sys.stderr.write(f"bridge: no endpoint of link {args.link!r} acknowledged within {args.wait} s\n")
        return 1
    out.write(f"{len(acks)} endpoint(s) acknowledged\n")
    return 1 if any(a.error for a in acks) else 0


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

    client = ControlClient(tr, args.fleet)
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
        sys.stderr.write("bridge: no endpoint answered\n")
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


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    out = sys.stdout
    try:
        if args.command == "fault" and args.fault_command == "set":
            spec_from_args(args)  # validate before connecting
        if args.expect is not None and args.expect < 1:
            raise ConfigError("--expect must be >= 1")
        tr = _open(args)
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
