"""``twin``: the digital twin process (mirror, predictor, demonstrations store, GAIL, actuator).

Exit codes: 0 success, 2 bad input (one line on stderr naming the file and the key).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="twin", description="The digital twin: loads the scenario without the "
                                 "intent, mirrors the world from backhaul reports, learns the DBS's intent by "
                                 "imitation (GAIL) from its demonstrations, and actuates its next hops.")
    ap.add_argument("--scenario", required=True, metavar="FILE", help="scenario TOML file (its intent is never read)")
    ap.add_argument("--state", default="runs/twin", metavar="DIR",
                    help="state directory: demonstrations store, checkpoints, metrics (default runs/twin)")
    ap.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep",
                    help="must match the physical process (default lockstep)")
    ap.add_argument("--time-scale", type=float, default=None, help="realtime: scenario seconds per wall second")
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="zenoh endpoint of the physical process (default tcp/127.0.0.1:7447); repeatable")
    ap.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="zenoh endpoint to listen on")
    ap.add_argument("--zenoh-config", metavar="FILE", help="a zenoh JSON5 config file (endpoints still apply)")
    ap.add_argument("--seed", type=int, default=0, help="training seed (default 0)")
    ap.add_argument("--min-demos", type=int, default=8, help="demonstrations needed before training (default 8)")
    ap.add_argument("--epochs-per-train", type=int, default=1, help="lockstep: epochs per training slot (default 1)")
    ap.add_argument("--train-every", type=float, default=120.0, metavar="S",
                    help="lockstep: scenario seconds between training slots (default 120)")
    ap.add_argument("--warmup-epochs", type=int, default=0,
                    help="lockstep: epochs trained at once when enough demonstrations are in (default 0)")
    ap.add_argument("--max-epochs", type=int, default=None, help="stop training after this many epochs")
    ap.add_argument("--steps-per-epoch", type=int, default=None, help="generator steps per epoch (paper: 4000)")
    ap.add_argument("--reward", choices=("positive", "logit"), default="positive",
                    help="GAIL reward: positive = -log(1 - D) (default: with few demonstrations the logit "
                         "reward, negative once the discriminator wins, teaches the policy to end at launch)")
    ap.add_argument("--train-worlds", type=int, default=None, help="synthetic training worlds (default 4096)")
    ap.add_argument("--demo-window", type=int, default=0, metavar="N",
                    help="train on the N most recent demonstrations only (default 0: all; all stay stored)")
    ap.add_argument("--detect-change", action="store_true",
                    help="find the DBS's intent changes in its demonstrations (a batch of new flights that visits "
                         "the clusters significantly differently) and train on the flights since the last one only")
    ap.add_argument("--checkpoint-every", type=int, default=5, help="epochs between checkpoints (default 5)")
    ap.add_argument("--exit-idle", type=float, default=None, metavar="S",
                    help="lockstep: exit after S wall seconds without a clock tick (default: run until stopped)")
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    import dataclasses

    from bridge.keys import liveliness
    from bridge.lockstep import watch_liveliness
    from learning.gail import GAILConfig
    from physical.process import StartError, open_endpoint

    from .process import TwinProcess

    if args.demo_window < 0:
        print(f"twin: --demo-window must be >= 0, not {args.demo_window}", file=sys.stderr)
        return 2
    try:
        sc, transport, connect, clock = open_endpoint("twin", args.scenario, "twin", args.listen, args.connect,
                                                      "peer", args.zenoh_config, args.clock, args.time_scale)
    except StartError as e:
        print(e, file=sys.stderr)
        return 2
    cfg = GAILConfig(reward=args.reward, demo_window=args.demo_window, detect_change=args.detect_change)
    ppo_over = {k: v for k, v in (("steps_per_epoch", args.steps_per_epoch), ("train_worlds", args.train_worlds))
                if v is not None}
    if ppo_over:
        cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, **ppo_over))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    signal.signal(signal.SIGINT, lambda *a: stop.set())
    seen = {"physical": False}

    def on_live(key, alive):
        if alive != seen["physical"]:
            seen["physical"] = alive
            print(f"twin: physical {'appeared' if alive else 'disappeared'}", flush=True)

    proc = None
    try:
        watch_liveliness(transport, liveliness(sc.scenario.fleet, "physical"), on_live)
        proc = TwinProcess(sc, transport, clock, args.state, lockstep=args.clock == "lockstep", config=cfg,
                           seed=args.seed, min_demos=args.min_demos, epochs_per_train=args.epochs_per_train,
                           train_every_s=args.train_every, checkpoint_every=args.checkpoint_every,
                           max_epochs=args.max_epochs, warmup_epochs=args.warmup_epochs,
                           echo=lambda s: print(s, flush=True))
        print(f"twin: connected to {', '.join(connect) or '-'}; serving", flush=True)
        proc.run(stop, idle_exit_s=args.exit_idle)
        if proc.trainer.epoch > 0:
            proc.checkpoint()
        print(f"twin: stopped; epochs {proc.trainer.epoch}, demonstrations {len(proc.store)}, "
              f"actuations {proc.counters['actuations']}", flush=True)
    finally:
        if proc is not None:
            proc.close()
        transport.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
