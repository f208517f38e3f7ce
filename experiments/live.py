"""Launch the live system: the ``physical`` and ``twin`` processes over zenoh on loopback.

``python -m experiments.live --scenario scenarios/paper.toml`` (the README's main job) picks a
free loopback port and a fresh HMAC key, starts the twin and the physical process as two
processes, relays their output, stops the twin when the physical process has flown its
flights, and prints a summary table per flight: utility (and the exact planner's on the same
world, for reference), decisions from the twin vs the onboard controller, and link counters.

The two processes authenticate with a fresh key made for the run (``OUT/keys``, mode 0600,
as ``bridge keys new`` makes it).  While it runs, in another terminal (the commands are
printed at start, with the port)::

    .venv/bin/bridge watch 'dronetwin/**/actuation' --connect tcp/127.0.0.1:PORT
    .venv/bin/bridge fault set air --loss 1 --connect tcp/127.0.0.1:PORT      # partition the air link
    .venv/bin/bridge fault clear air --connect tcp/127.0.0.1:PORT
    .venv/bin/bridge stats --connect tcp/127.0.0.1:PORT
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from twin.options import TwinOptions

ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Display:
    """What the launcher shows of its processes' output.  By default: one progress bar per
    process on a terminal (the twin's training epochs, the physical side's flights), one line per
    flight, and every line that says something went wrong or changed; a twin's line per training
    epoch and the routine start-up lines are kept out (one line says what the warm-up trained).
    ``verbose``: every line as the processes print it; ``quiet``: nothing (the summary only)."""

    EPOCH = re.compile(r"^twin: (?:DBS \d+: )?epoch (\d+) demos (\d+) expert agreement ([\d.na]+)")
    FLIGHT = re.compile(r"^physical: flight +\d+ ")
    ROUTINE = ("stored demonstrations reloaded", "connecting to", "(it may be training)", '{"flights": ')

    def __init__(self, flights: int, epochs: int, learners: int, verbose: bool = False, quiet: bool = False):
        from tqdm import tqdm

        self.verbose, self.quiet, self.learners = verbose, quiet, learners
        self._lock = threading.Lock()
        self.epochs = 0  # epoch lines seen (every learner's)
        self.demos, self.agreement = 0, float("nan")
        self.flown = 0
        self.stopped: str | None = None  # the twin's stop line
        self.never: str | None = None  # its line saying it never trained
        bars = not (verbose or quiet)
        kw = dict(file=sys.stderr, dynamic_ncols=True, leave=False, disable=None if bars else True, mininterval=0.3)
        self.train = tqdm(total=max(epochs * learners, 1), desc="twin: training", unit="epoch", **kw)
        self.fly = tqdm(total=flights, desc="physical: flights", unit="flight", **kw)

    def _say(self, text: str) -> None:
        from tqdm import tqdm

        tqdm.write(text, file=sys.stdout)
        sys.stdout.flush()

    def line(self, prefix: str, line: str) -> None:
        with self._lock:
            m = self.EPOCH.match(line)
            if m:
                self.epochs += 1
                self.demos, self.agreement = int(m.group(2)), float(m.group(3))
                if self.epochs > self.train.total:  # training after the warm-up
                    self.train.total = self.epochs
                self.train.update()
            if line.startswith("twin: stopped"):
                self.stopped = line
            if line.startswith("twin: never trained"):
                self.never = line
            flight = bool(self.FLIGHT.match(line))
            if flight and self.flown == 0 and self.epochs and not self.verbose and not self.quiet:
                self._say(f"{'[twin]':<10} twin: trained {self.epochs} epochs{' (its learners together)' if self.learners > 1 else ''} "
                          f"before the first flight, its last on {self.demos} demonstrations (expert agreement "
                          f"{self.agreement:.3f})")
            if flight:
                self.flown += 1
                self.fly.update()
            routine = any(r in line for r in self.ROUTINE) and not (self.flown and "(it may be training)" in line)
            if self.quiet or (not self.verbose and (m or routine)):  # a stall once flying is worth a line
                return
            if not self.verbose and line.startswith("twin: stopped") and "; refused {" in line:
                head, _, counts = line.partition("; refused ")
                try:
                    n = sum(v for gate in json.loads(counts).values() for v in gate.values())
                    line = f"{head}; refused {n} payloads (by cause: --verbose)"
                except (ValueError, AttributeError, TypeError):
                    pass
            self._say(f"{prefix} {line}")

    def close(self) -> None:
        self.train.close()
        self.fly.close()

    def verdict(self, twin_decisions: int, onboard: int) -> str | None:
        """What the run's faults did, plainly, when the twin never trained or never actuated (what
        it got, from its own lines: its stop line, or the 'never trained' line it prints then)."""
        if self.epochs == 0:
            never = re.search(r"never trained.*?: ([\d/]+) demonstrations arrived \((\d+) needed", self.never or "")
            got = never.group(1) if never else None
            if got is None:
                m = re.search(r"demonstrations ([\d/]+)", self.stopped or "")
                got = m.group(1) if m else "an unknown number of"
            short = never is not None and all(int(n) < int(never.group(2)) for n in got.split("/"))
            return (f"twin never trained: {got} demonstrations, 0 epochs; every decision onboard"
                    + (" (too few demonstrations reached it: was the air link partitioned?)" if short and onboard else ""))
        if twin_decisions == 0 and onboard:
            return (f"the twin trained ({self.epochs} epochs) but no actuation reached the DBS: every decision "
                    "onboard (was the air link partitioned?)")
        return None


def _relay(proc: subprocess.Popen, prefix: str, sink: list, show: Display) -> threading.Thread:
    def run():
        for line in proc.stdout:
            line = line.rstrip("\n")
            sink.append(line)
            show.line(prefix, line)

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th


def start(cmd: list[str], env: dict) -> subprocess.Popen:
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            bufsize=1)


def bridge_command() -> str:
    """How to call the ``bridge`` tool of this installation, as a user would type it here."""
    exe = Path(sys.executable).parent / "bridge"
    try:
        return str(exe.relative_to(Path.cwd())) if exe.is_file() else f"{sys.executable} -m bridge.cli"
    except ValueError:
        return str(exe)


DEMO = TwinOptions(warmup_epochs=60, steps_per_epoch=1000)
"""The demo's twin (:class:`twin.options.TwinOptions`, the rest the twin's own defaults, an epoch
every 600 scenario seconds as it flies): 60 epochs of 1000 steps once the historical flights are
in, so that the twin actuates from the first flight and the demo ends in about two minutes on two
cores."""


def build_parser() -> argparse.ArgumentParser:
    from bridge.cliargs import Parser, nonneg_int, port_number, positive_float, positive_int
    from twin.fleet import COORDINATION, POLICIES


    ap = Parser(prog="python -m experiments.live",
                description="Launch the live system (the physical and twin processes over zenoh on a loopback "
                            "port) and print a summary table per flight.")
    ap.add_argument("--scenario", default="scenarios/paper.toml", metavar="FILE",
                    help="scenario file (default scenarios/paper.toml)")
    ap.add_argument("--out", default="runs/live", metavar="DIR", help="run directory (replaced; default runs/live)")
    ap.add_argument("--flights", type=positive_int, default=10, metavar="N", help="live flights (default 10)")
    ap.add_argument("--historical", type=nonneg_int, default=64, metavar="N",
                    help="historical expert flights first (default 64)")
    ap.add_argument("--warmup-epochs", type=nonneg_int, default=DEMO.warmup_epochs, metavar="N",
                    help=f"twin: GAIL epochs before the first actuation (default {DEMO.warmup_epochs})")
    ap.add_argument("--train-every", type=positive_float, default=DEMO.train_every_s, metavar="S",
                    help=f"twin: scenario seconds between later epochs (default {DEMO.train_every_s:g}, the twin's: "
                         f"about nine a flight; 3600, about one a flight, ends the demo sooner)")
    ap.add_argument("--steps-per-epoch", type=positive_int, default=DEMO.steps_per_epoch, metavar="N",
                    help=f"twin: generator steps per epoch (default {DEMO.steps_per_epoch})")
    ap.add_argument("--train-worlds", type=positive_int, default=None, metavar="N",
                    help="twin: synthetic training worlds (default: the twin's, 4096)")
    ap.add_argument("--coordinate", choices=COORDINATION, default=None,
                    help="twin, a fleet: how it coordinates the DBSs (twin --coordinate; default: the twin's, "
                         "mirrored; docs/learning.md)")
    ap.add_argument("--policy", choices=POLICIES, default=None,
                    help="twin: how it decides (twin --policy): gail (the default, the paper's method) or planned "
                         "(the intent inferred from the demonstrations, the exact plan on its view)")
    ap.add_argument("--port", type=nonneg_int, default=0, help="loopback port (default: a free one)")
    ap.add_argument("--view", type=port_number, default=None, metavar="PORT",
                    help="the twin serves a live view for Foxglove on ws://127.0.0.1:PORT (docs/live.md)")
    shown = ap.add_mutually_exclusive_group()
    shown.add_argument("--quiet", action="store_true", help="print only the summary")
    shown.add_argument("--verbose", action="store_true",
                       help="every line the processes print (each training epoch too), instead of a progress bar "
                            "per process and one line per flight")
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from physical.scenario import load_or_exit

    from bridge.auth import new_keys

    sc = load_or_exit("live", args.scenario)
    out = Path(args.out).absolute()  # the processes run from the repository: their paths are absolute
    if out.exists() and not out.is_dir():
        print(f"live: error: --out {out}: not a directory", file=sys.stderr)
        return 2
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    new_keys(out / "keys")  # this run's key, readable by its owner only
    port = args.port or free_port()
    ep = f"tcp/127.0.0.1:{port}"
    env = dict(os.environ)
    env["OMP_NUM_THREADS"] = "1"
    py = sys.executable
    br = bridge_command()
    # the run's own keys, named: the operator's signs fault set / clear, the processes' authenticate
    # what `bridge record` derives channels from (a $DRONETWIN_KEY set for other runs would win over
    # the demo's runs/live/keys found on disk)
    kd = f" --keys {os.path.relpath(out / 'keys')}" if out.is_relative_to(Path.cwd()) else f" --keys {out / 'keys'}"
    print(f"live: {sc.scenario.name}: {args.flights} flights after {args.historical} historical demonstrations; "
          f"zenoh on {ep}, fleet {sc.scenario.fleet}, key {out / 'keys'}")
    print(f"live: in another terminal, while it runs:\n"
          f"live:   {br} watch 'dronetwin/**/actuation' --connect {ep}\n"
          f"live:   {br} fault set air --loss 1 --connect {ep}{kd}    # partition: the DBS falls back\n"
          + (f"live:   {br} fault set air.1 --loss 1 --connect {ep}{kd}    # only DBS 1's link: it falls back "
             f"alone\n" if sc.fleet.size > 1 else "") +
          f"live:   {br} fault clear air --connect {ep}{kd}\n"
          f"live:   {br} stats --connect {ep}\n"
          f"live:   {br} record --scenario {args.scenario} --out runs/session.mcap --connect {ep}{kd}    "
          f"# then bridge inspect / replay it (docs/live.md)\n"
          + (f"live:   Foxglove: Open connection, Foxglove WebSocket, ws://127.0.0.1:{args.view}"
             if args.view is not None else "live:   a live view in Foxglove: run the demo with --view 8765"),
          flush=True)
    t0 = time.time()
    twin_lines, phys_lines = [], []
    twin = start([py, "-m", "twin.cli", "--scenario", str(Path(args.scenario).absolute()), "--state", str(out / "twin"), "--connect", ep,
                  "--keys", str(out / "keys"), "--warmup-epochs", str(args.warmup_epochs), "--train-every",
                  str(args.train_every), "--steps-per-epoch", str(args.steps_per_epoch)]
                 + (["--train-worlds", str(args.train_worlds)] if args.train_worlds else [])
                 + (["--coordinate", args.coordinate] if args.coordinate else [])
                 + (["--policy", args.policy] if args.policy else [])
                 + (["--view", str(args.view)] if args.view is not None else []), env)
    show = Display(args.flights, args.warmup_epochs, sc.fleet.size, verbose=args.verbose, quiet=args.quiet)
    th_t = _relay(twin, "[twin]    ", twin_lines, show)
    phys = start([py, "-m", "physical.cli", "--scenario", str(Path(args.scenario).absolute()), "--listen", ep, "--out", str(out / "physical"),
                  "--keys", str(out / "keys"), "--flights", str(args.flights), "--historical", str(args.historical),
                  "--wait-twin", "60"], env)
    th_p = _relay(phys, "[physical]", phys_lines, show)
    def on_term(*_):  # stopping the launcher stops both processes, as Ctrl-C does
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_term)
    try:
        rc = phys.wait()
    except KeyboardInterrupt:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        phys.send_signal(signal.SIGTERM)
        rc = phys.wait()
    twin.send_signal(signal.SIGTERM)
    try:
        twin.wait(timeout=60)
    except subprocess.TimeoutExpired:
        twin.kill()
    th_p.join(2)
    th_t.join(2)
    show.close()
    if rc != 0:
        print(f"live: the physical process exited with {rc}", file=sys.stderr)
        if args.quiet:
            print("\n".join(phys_lines[-20:]), file=sys.stderr)
        return 1
    summary(sc, out, time.time() - t0, show)
    return 0


def summary(sc, out: Path, wall: float, show: Display | None = None) -> None:
    if sc.fleet.size > 1:
        return fleet_summary(sc, out, wall, show)
    import numpy as np

    from physical.core import Batch
    from physical.planner import solve
    from physical.world import View, make_world

    flights = [json.loads(l) for l in (out / "physical" / "flights.jsonl").read_text().splitlines() if l.strip()]
    w = np.asarray(sc.intent.weights)
    print(f"\n{'flight':>6} {'utility':>8} {'planner':>8} {'twin':>5} {'onboard':>7} {'guard':>5} "
          f"{'air up sent/out':>17} {'air down recv':>13} {'dropped':>7}")
    us, ps = [], []
    prev_up, prev_down = {}, {}
    for f in flights:
        plan = solve(Batch.stack([View.truth(make_world(sc, f["world_seed"]))]), w).utility
        us.append(f["utility"])
        ps.append(plan)
        numeric = lambda d: {k: v for k, v in d.items() if isinstance(v, (int, float))}  # noqa: E731
        cum_up, cum_down = numeric(f["links"].get("air/up", {})), numeric(f["links"].get("air/down", {}))
        # the counters are cumulative: show this flight's share
        up = {k: v - prev_up.get(k, 0) for k, v in cum_up.items()}
        down = {k: v - prev_down.get(k, 0) for k, v in cum_down.items()}
        prev_up, prev_down = cum_up, cum_down
        drop = sum(v for k, v in up.items() if k.startswith("dropped"))
        print(f"{f['flight']:>6} {f['utility']:8.3f} {plan:8.3f} {f['twin']:>5} {f['onboard']:>7} {f['overridden']:>5} "
              f"{up.get('sent', 0):>8}/{up.get('transmitted', 0):<8} {down.get('delivered', 0):>13} {drop:>7}")
    tw = sum(f["twin"] for f in flights)
    ob = sum(f["onboard"] for f in flights)
    print(f"\nsummary: {len(flights)} flights in {wall:.0f} s wall; mean utility {np.mean(us):.3f} "
          f"(exact planner with perfect knowledge {np.mean(ps):.3f}, ratio {np.mean(us) / max(np.mean(ps), 1e-9):.2f}); "
          f"decisions from the twin {tw}, onboard {ob}; "
          f"auth {flights[-1]['auth'] if flights else {}}; logs in {out}/")
    said = show.verdict(tw, ob) if show is not None else None
    if said:
        print(f"summary: {said}")



def fleet_summary(sc, out: Path, wall: float, show: Display | None = None) -> None:
    """A fleet's table: per flight, the fleet's utility (the sum of each DBS's under its own
    intent), each DBS's, the joint plan's on the same world (coordinate-wise best response with
    perfect knowledge and every intent, :func:`physical.fleet.solve_best_response`), decisions
    from the twin vs onboard, and visits to a cluster another DBS had served before."""
    import numpy as np

    from physical.core import Batch
    from physical.fleet import Fleet, solve_best_response
    from physical.world import View, make_world

    flights = [json.loads(l) for l in (out / "physical" / "flights.jsonl").read_text().splitlines() if l.strip()]
    D = sc.fleet.size
    print(f"\n{'flight':>6} {'fleet':>7} " + " ".join(f"{'DBS ' + str(d):>6}" for d in range(D))
          + f" {'joint plan':>10} {'twin':>5} {'onboard':>7} {'guard':>5} {'twice':>5}")
    us, ps = [], []
    for f in flights:
        truth = Batch.stack([View.truth(make_world(sc, f["world_seed"]))])
        plan = solve_best_response(Fleet.from_scenario(sc, truth)).total
        us.append(f["utility"])
        ps.append(plan)
        print(f"{f['flight']:>6} {f['utility']:7.3f} " + " ".join(f"{p['utility']:6.3f}" for p in f["dbs"])
              + f" {plan:10.3f} {f['twin']:>5} {f['onboard']:>7} {f['overridden']:>5} {f['twice']:>5}")
    tw = sum(f["twin"] for f in flights)
    ob = sum(f["onboard"] for f in flights)
    print(f"\nsummary: {len(flights)} flights of {D} DBSs in {wall:.0f} s wall; mean fleet utility {np.mean(us):.3f} "
          f"(joint plan with perfect knowledge and every intent {np.mean(ps):.3f}, ratio "
          f"{np.mean(us) / max(np.mean(ps), 1e-9):.2f}); decisions from the twin {tw}, onboard {ob}; visits to a "
          f"cluster already served {sum(f['twice'] for f in flights)}; auth {flights[-1]['auth'] if flights else {}}; "
          f"logs in {out}/")
    said = show.verdict(tw, ob) if show is not None else None
    if said:
        print(f"summary: {said}")


if __name__ == "__main__":
    sys.exit(main())
