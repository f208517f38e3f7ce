"""``twin``: the digital twin process (mirror, predictor, demonstrations store, GAIL, actuator).

Exit codes: 0 stopped, 1 the physical process never answered (nothing at ``--connect``), 2 bad
input (one line on stderr naming the file and the key, or the option; also a physical process
run with the other ``--clock``).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from bridge.cliargs import Parser, nonneg_int, positive_float, positive_int, zenoh_options
from twin.fleet import COORDINATION, POLICIES
from twin.options import TwinOptions


def build_parser() -> argparse.ArgumentParser:
    from physical.cli import clock_options, session_options

    D = TwinOptions()  # the defaults

    ap = Parser(prog="twin", description="The digital twin: loads the scenario without the intent, mirrors the "
                "world from backhaul reports, learns the DBS's intent by imitation (GAIL) from its demonstrations, "
                "and actuates its next hops.")
    ap.add_argument("--scenario", required=True, metavar="FILE", help="scenario TOML file (its intent is never read)")
    ap.add_argument("--state", default="runs/twin", metavar="DIR",
                    help="state directory: demonstrations store, checkpoints, metrics (default runs/twin)")
    clock_options(ap, "must match the physical process")
    zenoh_options(ap, "zenoh endpoint to listen on (repeatable; default none)",
                  "zenoh endpoint of the physical process or of a router (repeatable; default $DRONETWIN_ENDPOINT, else "
                  "tcp/127.0.0.1:7447)",
                  mode_default="client")
    session_options(ap)
    ap.add_argument("--wait-physical", type=positive_float, default=60.0, metavar="S",
                    help="wall seconds to wait for the endpoint to answer at start (default 60)")
    ap.add_argument("--seed", type=nonneg_int, default=D.seed, help=f"training seed (default {D.seed})")
    ap.add_argument("--min-demos", type=positive_int, default=D.min_demos, metavar="N",
                    help=f"demonstrations needed before training (default {D.min_demos})")
    ap.add_argument("--epochs-per-train", type=positive_int, default=D.epochs_per_train, metavar="N",
                    help=f"lockstep: epochs per training slot (default {D.epochs_per_train})")
    ap.add_argument("--train-every", type=positive_float, default=D.train_every_s, metavar="S",
                    help=f"lockstep: scenario seconds between training slots after the warm-up (default "
                         f"{D.train_every_s:g}: about nine slots a flight with its history)")
    ap.add_argument("--warmup-epochs", type=nonneg_int, default=D.warmup_epochs, metavar="N",
                    help=f"lockstep: epochs trained at once when enough demonstrations are in (default "
                         f"{D.warmup_epochs})")
    ap.add_argument("--max-epochs", type=positive_int, default=D.max_epochs, metavar="N",
                    help="stop training after this many epochs (default: never stop)")
    ap.add_argument("--steps-per-epoch", type=positive_int, default=D.steps_per_epoch, metavar="N",
                    help="generator steps per epoch (default: the paper's 4000)")
    ap.add_argument("--reward", choices=("positive", "logit"), default=D.reward,
                    help="GAIL reward: positive = -log(1 - D) (default: with few demonstrations the logit "
                         "reward, negative once the discriminator wins, teaches the policy to end at launch)")
    ap.add_argument("--train-worlds", type=positive_int, default=D.train_worlds, metavar="N",
                    help="synthetic training worlds (default 4096)")
    ap.add_argument("--demo-window", type=nonneg_int, default=D.demo_window, metavar="N",
                    help="train on the N most recent demonstrations only (default 0: all; all stay stored)")
    ap.add_argument("--detect-change", action="store_true",
                    help="find the DBS's intent changes in its demonstrations (a batch of new flights that visits "
                         "the clusters significantly differently) and train on the flights since the last one only")
    ap.add_argument("--checkpoint-every", type=positive_int, default=D.checkpoint_every, metavar="N",
                    help=f"epochs between checkpoints (default {D.checkpoint_every})")
    ap.add_argument("--policy", choices=POLICIES, default=D.policy,
                    help="how the twin decides: 'gail' (the default, the paper's method: the policy that imitates "
                         "the DBS's demonstrations) or 'planned' (the intent inferred from the demonstrations by "
                         "inverse RL, then the exact plan on the mirror's view at every decision; in a fleet the "
                         "same as --coordinate planned)")
    how = ap.add_mutually_exclusive_group()
    how.add_argument("--coordinate", choices=COORDINATION, default=None,
                    help="a fleet: 'mirrored' (the default) decides for each DBS with its imitated policy on the joint "
                         "mirrored state (what the others served taken out, the cluster another reaches first left to "
                         "it); 'planned' sends each DBS where the fleet's plan on the mirror sends it (weights inferred "
                         "from each DBS's demonstrations, best response); 'none': each policy decides alone")
    how.add_argument("--no-coordinate", action="store_true", help="the same as --coordinate none")
    ap.add_argument("--exit-idle", type=positive_float, default=None, metavar="S",
                    help="lockstep: exit after S wall seconds without a clock tick (default: run until stopped)")
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from physical.endpoint import PeerError, StartError, open_session

    from physical.cli import check_record_path, open_session_tap

    from .process import TwinProcess

    if not check_record_path("twin", args.record):
        return 2
    coordinate = "none" if args.no_coordinate else (args.coordinate or "mirrored")
    if args.policy == "planned" and (args.no_coordinate or args.coordinate not in (None, "planned")):
        print(f"twin: error: --policy planned plans the whole fleet (it is --coordinate planned): not with "
              f"{'--no-coordinate' if args.no_coordinate else '--coordinate ' + args.coordinate}", file=sys.stderr)
        return 2
    try:
        session = open_session(
            "twin", args.scenario, "twin", args.listen, args.connect, mode=args.mode, default_mode="client",
            config_file=args.zenoh_config, cfg=args.cfg, clock=args.clock, time_scale=args.time_scale,
            keys_dir=args.keys, connect_wait_s=args.wait_physical, echo=lambda s: print(s, flush=True))
    except StartError as e:
        print(e, file=sys.stderr)
        return 2
    except PeerError as e:
        print(e, file=sys.stderr)
        return 1
    opts = TwinOptions(seed=args.seed, min_demos=args.min_demos, epochs_per_train=args.epochs_per_train,
                       train_every_s=args.train_every, checkpoint_every=args.checkpoint_every,
                       max_epochs=args.max_epochs, warmup_epochs=args.warmup_epochs, coordinate=coordinate,
                       policy=args.policy, steps_per_epoch=args.steps_per_epoch, train_worlds=args.train_worlds,
                       reward=args.reward, demo_window=args.demo_window, detect_change=args.detect_change)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    signal.signal(signal.SIGINT, lambda *a: stop.set())
    def on_physical(alive, instance):
        print(f"twin: physical {'appeared' if alive else 'disappeared'}", flush=True)

    sc = session.sc
    with session:  # the process, the tap, then the zenoh session, closed whatever happens
        session.keep(open_session_tap(args, sc, session.transport, session.ring, "twin"))
        proc = session.keep(TwinProcess(sc, session.transport, session.clock, args.state,
                                        lockstep=args.clock == "lockstep", options=opts,
                                        echo=lambda s: print(s, flush=True), keys_=session.ring,
                                        on_physical=on_physical))
        print(f"twin: connected to {', '.join(session.endpoints) or '-'} (fleet {sc.scenario.fleet}, clock "
              f"{args.clock}); serving", flush=True)
        proc.run(stop, idle_exit_s=args.exit_idle)
        if proc.mismatch is not None:
            print(f"twin: error: {proc.mismatch}", file=sys.stderr, flush=True)
            return 2
        for L in proc.learners:
            if L.trainer.epoch > 0:
                proc.checkpoint(L)
        _say_stopped(proc, args)
    return 0


def _say_stopped(proc, args) -> None:
    """What the twin did, on one line; and plainly when it never trained or never actuated."""
    import json

    epochs = "/".join(str(L.trainer.epoch) for L in proc.learners)
    demos = "/".join(str(len(L.store)) for L in proc.learners)
    pl = proc.planner
    planned = (f" ({proc.counters['planned_decisions']} as planned; {pl.cut} plans cut at the realtime deadline, "
               f"{pl.shared} answered from the plan of a decision at the same instant, {pl.ready} from a plan "
               f"made ahead to its end, {pl.unsearched} from their start with no time to search; {pl.ahead} "
               f"best responses made ahead)"
               if proc.coordination == "planned" and len(proc.learners) > 1
               else f" ({proc.counters['planned_decisions']} as planned)" if proc.coordination == "planned" else "")
    print(f"twin: stopped; epochs {epochs}, demonstrations {demos}, "
          f"actuations {proc.counters['actuations']}{planned}; refused {json.dumps(proc.refusals())}", flush=True)
    untrained = [L for L in proc.learners if L.trainer.epoch == 0]
    if untrained:  # said plainly: a partition (or too short a run) kept it from learning
        who = "" if len(proc.learners) == 1 else " for DBS " + ", ".join(str(L.index) for L in untrained)
        print(f"twin: never trained{who}: {'/'.join(str(len(L.store)) for L in untrained)} demonstrations "
              f"arrived ({args.min_demos} needed, then {args.warmup_epochs} warm-up epochs), 0 epochs; it sent "
              f"{proc.counters['actuations']} actuations", flush=True)
    elif proc.counters["actuations"] == 0:
        print(f"twin: trained ({epochs} epochs) but sent no actuation: no telemetry asked for one", flush=True)


if __name__ == "__main__":
    sys.exit(main())
