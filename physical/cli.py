"""``physical``: validate a scenario, or run the physical world (DBS, users, requests, wind)
against the twin over zenoh and the faulty links.

Exit codes: 0 success, 2 bad input (one line on stderr naming the file and the key).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time

from .scenario import load_or_exit


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="physical", description="The physical world of dronetwin: DBS, users, "
                                 "requests, wind field, sensors. Validate a scenario with --check, or run it "
                                 "against a twin process over zenoh.")
    ap.add_argument("--scenario", required=True, metavar="FILE", help="scenario TOML file (e.g. scenarios/paper.toml)")
    ap.add_argument("--check", action="store_true", help="validate the scenario, print a summary and exit")
    ap.add_argument("--seed", type=int, default=None, help="world realisation to describe with --check")
    ap.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep",
                    help="lockstep: a barrier with the twin, deterministic and as fast as the CPU allows; "
                         "realtime: time_scale x wall time (default lockstep)")
    ap.add_argument("--time-scale", type=float, default=None, help="realtime: scenario seconds per wall second")
    ap.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                    help="zenoh endpoint to listen on (default tcp/127.0.0.1:7447); repeatable")
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="zenoh endpoint to connect to")
    ap.add_argument("--zenoh-config", metavar="FILE", help="a zenoh JSON5 config file (endpoints still apply)")
    ap.add_argument("--out", default="runs/physical", metavar="DIR", help="flight log directory (flights.jsonl)")
    ap.add_argument("--onboard", metavar="POLICY.pt", help="TorchScript onboard policy (default: greedy)")
    ap.add_argument("--flights", type=int, help="live flights (default: the scenario's live.flights)")
    ap.add_argument("--historical", type=int, help="historical expert flights published first")
    ap.add_argument("--wait-twin", type=float, default=30.0, metavar="S",
                    help="wall seconds to wait for the twin to appear before flying (default 30; 0: do not wait)")
    return ap


def _check(sc, seed) -> int:
    print(sc.summary())
    from .world import make_world

    seed = sc.scenario.seed if seed is None else seed
    w = make_world(sc, seed)
    n = w.requesting()
    print(f"  world seed {seed}: requesting users per cluster {n.tolist()}, "
          f"max wind {w.wind.max_speed():.1f} m/s, "
          f"hover-binding users {int((w.transfer_s > 2 * sc.clusters.radius_m / sc.dbs.ground_speed_mps).sum())}")
    print("ok")
    return 0


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    sc = load_or_exit("physical", args.scenario)
    if args.check:
        return _check(sc, args.seed)
    from bridge.keys import liveliness
    from bridge.lockstep import watch_liveliness

    from .process import PhysicalProcess, StartError, open_endpoint

    try:
        sc, transport, listen, clock = open_endpoint("physical", args.scenario, "physical", args.listen,
                                                     args.connect, "router", args.zenoh_config, args.clock,
                                                     args.time_scale)
    except StartError as e:
        print(e, file=sys.stderr)
        return 2
    twin_alive = threading.Event()

    def on_live(key, alive):
        if alive and not twin_alive.is_set():
            print("physical: twin appeared", flush=True)
            twin_alive.set()
        elif not alive and twin_alive.is_set():
            print("physical: twin disappeared", flush=True)
            twin_alive.clear()

    proc = None
    try:
        watch_liveliness(transport, liveliness(sc.scenario.fleet, "twin"), on_live)
        if args.wait_twin > 0:
            print(f"physical: listening on {', '.join(listen) or '-'}; waiting up to {args.wait_twin:g} s for the twin",
                  flush=True)
            twin_alive.wait(args.wait_twin)
        signal.signal(signal.SIGTERM, lambda *a: (_ for _ in ()).throw(KeyboardInterrupt()))
        proc = PhysicalProcess(sc, transport, clock, args.out, onboard=args.onboard,
                               lockstep=args.clock == "lockstep", twin_present=twin_alive.is_set,
                               flights=args.flights, historical=args.historical,
                               echo=lambda s: print(s, flush=True))
        t0 = time.time()
        summaries = proc.run()
        tw = sum(s["twin"] for s in summaries)
        ob = sum(s["onboard"] for s in summaries)
        mean_u = sum(s["utility"] for s in summaries) / max(len(summaries), 1)
        print(json.dumps({"flights": len(summaries), "mean_utility": round(mean_u, 4), "decisions_twin": tw,
                          "decisions_onboard": ob, "auth": proc.verifier.stats(),
                          "wall_s": round(time.time() - t0, 1)}), flush=True)
    except KeyboardInterrupt:
        print("physical: interrupted", flush=True)
        return 130
    finally:
        if proc is not None:
            proc.close()
        transport.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
