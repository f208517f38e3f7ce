"""Launch the live system: the ``physical`` and ``twin`` processes over zenoh on loopback.

``python -m experiments.live --scenario scenarios/paper.toml`` (the README's main job) picks a
free loopback port and a fresh HMAC key, starts the twin and the physical process as two
processes, relays their output, stops the twin when the physical process has flown its
flights, and prints a summary table per flight: utility (and the exact planner's on the same
world, for reference), decisions from the twin vs the onboard controller, and link counters.

While it runs, in another terminal (the command is printed at start)::

    bridge watch 'dronetwin/**/actuation' --connect tcp/127.0.0.1:PORT
    bridge fault set air --loss 1 --connect tcp/127.0.0.1:PORT      # partition the air link
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _relay(proc: subprocess.Popen, prefix: str, sink: list, quiet: bool) -> threading.Thread:
    def run():
        for line in proc.stdout:
            line = line.rstrip("\n")
            sink.append(line)
            if not quiet:
                print(f"{prefix} {line}", flush=True)

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th


def start(cmd: list[str], env: dict) -> subprocess.Popen:
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            bufsize=1)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m experiments.live", description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="scenarios/paper.toml", metavar="FILE")
    ap.add_argument("--out", default="runs/live", metavar="DIR", help="run directory (replaced)")
    ap.add_argument("--flights", type=int, default=10, help="live flights (default 10)")
    ap.add_argument("--historical", type=int, default=64, help="historical expert flights first (default 64)")
    ap.add_argument("--warmup-epochs", type=int, default=60, help="twin: GAIL epochs before the first actuation")
    ap.add_argument("--train-every", type=float, default=600.0, help="twin: scenario s between later epochs")
    ap.add_argument("--steps-per-epoch", type=int, default=1000, help="twin: generator steps per epoch")
    ap.add_argument("--port", type=int, default=0, help="loopback port (default: a free one)")
    ap.add_argument("--quiet", action="store_true", help="print only the summary")
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from physical.scenario import load_or_exit

    sc = load_or_exit("live", args.scenario)
    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    port = args.port or free_port()
    ep = f"tcp/127.0.0.1:{port}"
    env = dict(os.environ)
    env.setdefault(sc.live.auth_key_env, "hex:" + secrets.token_hex(32))
    env["OMP_NUM_THREADS"] = "1"
    py = sys.executable
    print(f"live: {sc.scenario.name}: {args.flights} flights after {args.historical} historical demonstrations; "
          f"zenoh on {ep}")
    print(f"live: watch actuations:  {py} -m bridge.cli watch 'dronetwin/**/actuation' --connect {ep}")
    t0 = time.time()
    twin_lines, phys_lines = [], []
    twin = start([py, "-m", "twin.cli", "--scenario", args.scenario, "--state", str(out / "twin"), "--connect", ep,
                  "--warmup-epochs", str(args.warmup_epochs), "--train-every", str(args.train_every),
                  "--steps-per-epoch", str(args.steps_per_epoch)], env)
    th_t = _relay(twin, "[twin]    ", twin_lines, args.quiet)
    phys = start([py, "-m", "physical.cli", "--scenario", args.scenario, "--listen", ep, "--out", str(out / "physical"),
                  "--flights", str(args.flights), "--historical", str(args.historical), "--wait-twin", "60"], env)
    th_p = _relay(phys, "[physical]", phys_lines, args.quiet)
    try:
        rc = phys.wait()
    except KeyboardInterrupt:
        phys.send_signal(signal.SIGTERM)
        rc = phys.wait()
    twin.send_signal(signal.SIGTERM)
    try:
        twin.wait(timeout=60)
    except subprocess.TimeoutExpired:
        twin.kill()
    th_p.join(2)
    th_t.join(2)
    if rc != 0:
        print(f"live: the physical process exited with {rc}", file=sys.stderr)
        if args.quiet:
            print("\n".join(phys_lines[-20:]), file=sys.stderr)
        return 1
    summary(sc, out, time.time() - t0)
    return 0


def summary(sc, out: Path, wall: float) -> None:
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
        cum_up, cum_down = f["links"].get("air/up", {}), f["links"].get("air/down", {})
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


if __name__ == "__main__":
    sys.exit(main())
