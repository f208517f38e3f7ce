"""``physical``: validate a scenario, or run the physical world (DBS, users, requests, wind)
against the twin over zenoh and the faulty links.

Exit codes: 0 success, 1 a peer that never answers (``--connect`` to nothing), 2 bad input
(one line on stderr naming the file and the key, or the option), 130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time

from bridge.cliargs import Parser, nonneg_float, nonneg_int, port_number, positive_float, positive_int, zenoh_options

from .scenario import load_or_exit


def clock_options(ap: argparse.ArgumentParser, lockstep_help: str) -> None:
    ap.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep",
                    help=lockstep_help + "; both processes must use the same (default lockstep)")
    ap.add_argument("--time-scale", type=positive_float, default=None,
                    help="realtime: scenario seconds per wall second (default: the scenario's live.time_scale)")


def session_options(ap: argparse.ArgumentParser) -> None:
    """--record FILE and --view PORT (bridge.record.SessionTap), shared with the twin."""
    ap.add_argument("--record", metavar="FILE",
                    help="record every message on the fleet's keys that this process's session sees (its own and "
                         "what reaches it) to an MCAP file, with derived Foxglove channels (docs/live.md)")
    ap.add_argument("--view", type=port_number, metavar="PORT",
                    help="serve the derived Foxglove channels (DBS position and track, cluster sites, actuations, "
                         "link counters) on a Foxglove websocket server at ws://127.0.0.1:PORT")


def check_record_path(prog: str, path: str | None) -> bool:
    """True if --record's file can be made; else one line on stderr."""
    from bridge.record import unwritable

    if path is None:
        return True
    why = unwritable(path)
    if why:
        print(f"{prog}: error: --record {path}: {why}", file=sys.stderr)
        return False
    return True


def open_session_tap(args: argparse.Namespace, sc, transport, ring, source: str):
    """The process's SessionTap for --record / --view, or None."""
    if args.record is None and args.view is None:
        return None
    from bridge.record import SessionTap

    from .endpoint import limits_of
    from .world import cluster_sites

    tap = SessionTap(transport, sc.scenario.fleet, record=args.record, view=args.view, sites=cluster_sites(sc),
                     keyring=ring, limits=limits_of(sc), source=source)
    if args.view is not None:
        print(f"{source}: Foxglove view on ws://127.0.0.1:{tap.view.port}", flush=True)
    if args.record is not None:
        print(f"{source}: recording dronetwin/{sc.scenario.fleet}/** to {args.record}", flush=True)
    return tap


def build_parser() -> argparse.ArgumentParser:
    ap = Parser(prog="physical", description="The physical world of dronetwin: DBS, users, requests, wind field, "
                "sensors. Validate a scenario with --check, or run it against a twin process over zenoh.")
    ap.add_argument("--scenario", required=True, metavar="FILE", help="scenario TOML file (e.g. scenarios/paper.toml)")
    ap.add_argument("--check", action="store_true",
                    help="validate the scenario (and the key, if one is given), print a summary and exit")
    ap.add_argument("--seed", type=nonneg_int, default=None, metavar="S",
                    help="world realisation to describe with --check (default: the scenario's seed)")
    clock_options(ap, "lockstep: a barrier with the twin, deterministic and as fast as the CPU allows; "
                      "realtime: time_scale x wall time")
    zenoh_options(ap, "zenoh endpoint to listen on (repeatable; default $DRONETWIN_ENDPOINT, else tcp/127.0.0.1:7447, unless the config file "
                      "or --connect says otherwise)",
                  "zenoh endpoint to connect to, e.g. a standalone router (`bridge router`) on another host",
                  mode_default="router")
    session_options(ap)
    ap.add_argument("--out", default="runs/physical", metavar="DIR", help="flight log directory (flights.jsonl)")
    ap.add_argument("--onboard", metavar="POLICY.pt", action="append",
                    help="TorchScript onboard policy (default: greedy); in a fleet, once for every DBS, or once for "
                         "all of them")
    ap.add_argument("--flights", type=nonneg_int, metavar="N", help="live flights (default: the scenario's live.flights)")
    ap.add_argument("--historical", type=nonneg_int, metavar="N",
                    help="historical expert flights published first (default: the scenario's live.historical_flights)")
    ap.add_argument("--wait-twin", type=nonneg_float, default=30.0, metavar="S",
                    help="wall seconds to wait for the twin to appear before flying (default 30; 0: do not wait)")
    return ap


def _check(sc, seed, keys_dir) -> int:
    print(sc.summary())
    from bridge.errors import ConfigError

    from .endpoint import key_source, keyring
    from .world import make_world

    seed = sc.scenario.seed if seed is None else seed
    w = make_world(sc, seed)
    n = w.requesting()
    print(f"  world seed {seed}: requesting users per cluster {n.tolist()}, "
          f"max wind {w.wind.max_speed():.1f} m/s, "
          f"hover-binding users {int((w.transfer_s > 2 * sc.clusters.radius_m / sc.dbs.ground_speed_mps).sum())}")
    src = key_source(sc, keys_dir)
    try:
        ring = keyring(sc, keys_dir, "physical")
        print(f"  authentication keys: ok ({src}: {', '.join(ring.kids())})")
    except ConfigError as e:
        if keys_dir or sc.live.auth_key_file or "is not set" not in str(e):
            print(f"physical: error: {src}: {e}", file=sys.stderr)
            return 2
        print(f"  authentication keys: none given yet ({src} is not set; a run needs them: --keys DIR from "
              f"`bridge keys new DIR`)")
    print("ok")
    return 0


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    sc = load_or_exit("physical", args.scenario)
    if args.check:
        return _check(sc, args.seed, args.keys)
    if args.onboard:  # checked before anything is opened: a file, TorchScript, for this cluster count
        from .policy_file import PolicyFileError, load_torchscript

        if len(args.onboard) not in (1, sc.fleet.size):
            print(f"physical: error: --onboard given {len(args.onboard)} times: once, or once per DBS "
                  f"({sc.path}: fleet.size {sc.fleet.size})", file=sys.stderr)
            return 2
        for path in args.onboard:
            try:
                load_torchscript(path, sc.clusters.count)
            except (FileNotFoundError, PolicyFileError) as e:
                print(f"physical: error: --onboard {e}", file=sys.stderr)
                return 2
        args.onboard = args.onboard[0] if len(args.onboard) == 1 else args.onboard
    from .endpoint import PeerError, StartError, open_session
    from .process import PhysicalProcess

    if not check_record_path("physical", args.record):
        return 2
    try:
        session = open_session(
            "physical", args.scenario, "physical", args.listen, args.connect, mode=args.mode, default_mode="router",
            config_file=args.zenoh_config, cfg=args.cfg, clock=args.clock, time_scale=args.time_scale,
            keys_dir=args.keys, echo=lambda s: print(s, flush=True))
    except StartError as e:
        print(e, file=sys.stderr)
        return 2
    except PeerError as e:
        print(e, file=sys.stderr)
        return 1
    sc, endpoints = session.sc, session.endpoints

    def on_twin(alive, instance):
        print(f"physical: twin {'appeared' if alive else 'disappeared'}", flush=True)

    with session:  # the process, the tap, then the zenoh session, closed whatever happens
        try:
            signal.signal(signal.SIGTERM, lambda *a: (_ for _ in ()).throw(KeyboardInterrupt()))
            session.keep(open_session_tap(args, sc, session.transport, session.ring, "physical"))
            proc = session.keep(PhysicalProcess(sc, session.transport, session.clock, args.out, onboard=args.onboard,
                                                lockstep=args.clock == "lockstep", flights=args.flights,
                                                historical=args.historical, echo=lambda s: print(s, flush=True),
                                                keys_=session.ring, on_twin=on_twin))
            proc.presence.start()
            if args.wait_twin > 0:
                print(f"physical: listening on {', '.join(endpoints) or '-'} (fleet {sc.scenario.fleet}, clock "
                      f"{args.clock}); waiting up to {args.wait_twin:g} s for the twin", flush=True)
                if not proc.presence.wait(args.wait_twin) and proc.presence.mismatch is None:
                    print(f"physical: no twin appeared within {args.wait_twin:g} s: flying on the onboard controller "
                          f"(start `twin --scenario {args.scenario} --connect {(endpoints or ['ENDPOINT'])[0]}` to "
                          f"join)", flush=True)
            t0 = time.time()
            summaries = proc.run()
            tw = sum(s["twin"] for s in summaries)
            ob = sum(s["onboard"] for s in summaries)
            mean_u = sum(s["utility"] for s in summaries) / max(len(summaries), 1)
            print(json.dumps({"flights": len(summaries), "mean_utility": round(mean_u, 4), "decisions_twin": tw,
                              "decisions_onboard": ob, "auth": proc.auth_stats(),
                              "wall_s": round(time.time() - t0, 1)}), flush=True)
        except KeyboardInterrupt:
            print("physical: interrupted", flush=True)
            return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
