"""``python -m experiments all|fig1..fig8|regime|report [--quick | --size S] [--scenario SET] [--out DIR] [--executor serial|local|ray[:ADDRESS]] [--jobs N]``

Runs the paper's evaluation through the live system and writes ``results/<run>/report.md``
(the claims table first), with one directory per figure holding its CSV, PNG and numbers.
``--quick`` is the smoke-test size (tiny models, few flights, a few minutes).

Figures: fig1 trajectory snapshot; fig2 training across a change (writes Fig. 2, the request
shift, and Fig. 2b, the intent change); fig3 utility CDF; fig4 convergence; fig5 utility vs
number of clusters (writes Fig. 7 too: fig7 is the same run); fig6 reliability vs changed
clusters; fig8 utility vs link faults (`sensing` delay, noise, `air` loss); regime the map of
where the twin pays off (proposed over PPO delayed / erroneous vs the onboard view's staleness,
the noise and the announcement lead); fleet a fleet of 1..4 DBSs over shared users, live (the
joint plan, independent onboard PPO, the twin with and without its coordination and planning on the intents it inferred; not in all).  Sizes: quick (a
few minutes, numbers not meaningful), medium (about 3.5 h on two cores with every method: the
late set's Figs. 1-4, 6 and 8 took 2 h), full (the default: 5 h of figure time when it flew five
methods; about twice that with all nine).  Each figure's units of work (a model of one training seed, one
method's live flights at one point) run on ``--executor``: by default one worker process per
core; the same seeds give the same results on any executor.

Exit codes: 0 done, 1 units of work failed twice (each named on stderr; the others are kept), 2 bad
input (one line on stderr), 143 / 130 stopped by SIGTERM / SIGINT (the time spent so far is kept
in ``wall_times.json``; the same command goes on where it stopped).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

from .output import ROOT, Stopped, UsageError, ensure_key, log, restore_signals, stop_on_signals

FIGS = {"fig1": "fig_trajectory", "fig2": "fig_shift", "fig3": "fig_cdf", "fig4": "fig_convergence",
        "fig5": "fig_clusters", "fig6": "fig_reliability", "fig7": "fig_clusters", "fig8": "fig_links",
        "regime": "regime", "fleet": "fig_fleet"}
ORDER_ALL = ["fig3", "fig1", "fig4", "fig2", "fig6", "fig8", "fig5", "regime"]  # fig5 also writes fig7


def build_parser() -> argparse.ArgumentParser:
    doc = __doc__.split("\n\n")
    from bridge.cliargs import Parser

    ap = Parser(prog="python -m experiments", description=doc[1] + "\n\n" + doc[2],
                epilog=doc[3], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", nargs="+", help="all, report, regime, or figures fig1..fig8")
    ap.add_argument("--quick", action="store_true", help="the smoke-test size (same as --size quick)")
    ap.add_argument("--size", default=None, help="quick, medium or full (default full)")
    ap.add_argument("--scenario", default="paper", metavar="SET",
                    help="the scenarios the figures fly: paper (scenarios/paper.toml, Table I), paper_dt "
                         "(scenarios/paper_dt.toml, a recurring request pattern) or paper_late "
                         "(scenarios/paper_late.toml, short-lived requests the ground network hears of ahead, the "
                         "DBS's own view late); default paper")
    ap.add_argument("--out", default=None, metavar="DIR",
                    help="run directory (default results/<size>, results/<size>_<set> for another --scenario)")
    ap.add_argument("--clusters", default=None, metavar="N,N,...",
                    help="Figs. 5/7 only: sweep these cluster counts of the size's (the others are left to another "
                         "invocation on the same --out, which may run at the same time; a later fig5 without "
                         "--clusters reads them all back and draws the figures)")
    ap.add_argument("--executor", default="local", metavar="WHERE",
                    help="where the units of work run (experiments/executor.py): serial (this process), local "
                         "(worker processes on this machine; the default) or ray[:ADDRESS] (a Ray cluster: 'ray' "
                         "starts one here, ray:auto joins the local one, ray:HOST:PORT or ray:ray://HOST:10001 a "
                         "remote one; needs pip install -e '.[cluster]'). Results do not depend on it")
    ap.add_argument("--jobs", type=int, default=None, metavar="N",
                    help="--executor local: worker processes (default: one per core)")
    ap.add_argument("--methods", default=None, metavar="M,M,...",
                    help="fly only these methods (brute force always; 'paper' for the paper's five: brute_force, "
                         "ppo, ppo_erroneous, ppo_delayed, proposed); default every one (docs/experiments.md, Methods)")
    ap.add_argument("--reuse", default=None, metavar="DIR", help="another run directory: copy its trained models (DIR/models/*) of the same name instead of "
                         "training (use one of the same size)")
    return ap


def _figures(asked: list) -> list:
    """The figures to run, in order, for the positional arguments (``report`` alone: none)."""
    what = []
    for w in asked:
        if w == "all":
            what += ORDER_ALL
        elif w == "report":
            continue
        elif w in FIGS:
            what.append("fig5" if w == "fig7" else w)
        else:
            raise UsageError(f"unknown figure {w!r} (all, report, {', '.join(FIGS)})")
    return what


def _clusters_part(text: str, what: list, size: str, size_obj):
    """The size with only the cluster counts of ``--clusters`` (Figs. 5 / 7 alone)."""
    if set(what) != {"fig5"}:
        raise UsageError("--clusters: only with fig5 or fig7 alone")
    try:
        part = tuple(int(x) for x in text.split(","))
    except ValueError:
        raise UsageError(f"--clusters {text!r}: not a comma-separated list of cluster counts") from None
    if not part or not set(part) <= set(size_obj.clusters):
        raise UsageError(f"--clusters {text}: not among the {size} size's {list(size_obj.clusters)}")
    return dataclasses.replace(size_obj, clusters=tuple(c for c in size_obj.clusters if c in part))


def _methods(text: str) -> tuple:
    """The methods of ``--methods M,...`` (``paper``: the paper's five)."""
    from .methods import METHODS, PAPER_METHODS
    names = [m.strip() for m in text.split(",") if m.strip()]
    names = [x for m in names for x in (PAPER_METHODS if m == "paper" else (m,))]
    bad = [m for m in names if m not in METHODS]
    if bad or not names:
        raise UsageError(f"--methods {text!r}: unknown method {bad[0] if bad else '(none)'!r} (one of "
                         f"paper, {', '.join(METHODS)})")
    return tuple(names)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from .common import SCENARIO_SETS, SIZES

    try:
        size = "quick" if args.quick else (args.size or "full")
        if args.quick and args.size not in (None, "quick"):
            raise UsageError(f"--quick and --size {args.size} disagree")
        if size not in SIZES:
            raise UsageError(f"--size: unknown size {size!r} (one of {', '.join(SIZES)})")
        what = _figures(args.what)
        if args.scenario not in SCENARIO_SETS:
            raise UsageError(f"--scenario: unknown scenario set {args.scenario!r} (one of {', '.join(SCENARIO_SETS)})")
        out = Path(args.out) if args.out else ROOT / "results" / (size if args.scenario == "paper" else f"{size}_{args.scenario}")
        if out.exists() and not out.is_dir():
            raise UsageError(f"--out {out}: not a directory")
        flown = _run_set(out)
        if flown is not None and flown != args.scenario:
            raise UsageError(f"--out {out}: a run of --scenario {flown}, not {args.scenario} (use another --out)")
        if not what:  # only the report: it needs some figure's output to report
            from .report import ORDER
            if not any((out / name / "numbers.json").is_file() for name in ORDER):
                raise UsageError(f"--out {out}: no figure's output (*/numbers.json) to report: run a figure first")
        size_obj = SIZES[size]
        if args.clusters is not None:
            size_obj = _clusters_part(args.clusters, what, size, size_obj)
        methods = None if args.methods is None else _methods(args.methods)
        from .executor import parse

        executor = parse(args.executor, args.jobs)
        reuse = Path(args.reuse).resolve() if args.reuse else None
        if reuse is not None and not reuse.is_dir():
            raise UsageError(f"--reuse {reuse}: no such directory")
        if reuse is not None and not (reuse / "models").is_dir():
            raise UsageError(f"--reuse {reuse}: not a run directory (no models/ in it)")
    except UsageError as e:
        print(f"experiments: error: {e}", file=sys.stderr)
        return 2
    from .executor import UnitsFailed, log_start

    ensure_key()
    previous = stop_on_signals()
    log_start(executor)
    try:
        return _run(args, size, size_obj, what, out, reuse, executor, methods)
    except Stopped as e:
        log(f"stopped by {e}; the same command goes on from the kept models and flights")
        return e.exit_code
    except UnitsFailed as e:
        print(f"experiments: error: {e}: the same command runs them again and reuses the rest", file=sys.stderr)
        return 1
    except UsageError as e:  # found once the work had started (e.g. Ray not installed)
        print(f"experiments: error: {e}", file=sys.stderr)
        return 2
    finally:
        executor.close()
        restore_signals(previous)


def _run(args, size: str, size_obj, what: list, out: Path, reuse, executor, methods=None) -> int:
    import importlib

    from .common import Context
    from .output import WORK

    from .common import SCENARIO_SETS

    ctx = Context(size_obj, out, reuse, SCENARIO_SETS[args.scenario], executor, methods)
    _run_set(out, args.scenario)
    wall_file = out / "wall_times.json"
    part = args.clusters is not None  # a part of Fig. 5's sweep only: the figures are drawn by a fig5 without it
    suffix = f" (clusters {','.join(map(str, size_obj.clusters))})" if part else ""
    t_all = time.monotonic()
    walls = _update_walls(wall_file, lambda walls: None)
    for w in dict.fromkeys(what):
        mod = importlib.import_module(f".{FIGS[w]}", __package__)
        key = w + suffix
        log(f"{key} ({FIGS[w]}) ...")
        t0, work0 = time.monotonic(), WORK["done"]
        try:
            mod.sweep(ctx) if part else mod.run(ctx)
        except BaseException as e:
            spent = time.monotonic() - t0

            def cut(walls):  # time spent by runs of a figure that died before the end
                c = walls.setdefault("interrupted", {})
                c[key] = round(c.get(key, 0.0) + spent, 1)
            _update_walls(wall_file, cut)
            log(f"{key}: {type(e).__name__} {e} after {spent:.0f} s (kept in {wall_file} as interrupted)")
            raise
        spent = time.monotonic() - t0
        said = []

        def finish(walls):
            before = walls.setdefault("interrupted", {}).pop(key, 0.0)
            if WORK["done"] == work0 and key in walls:  # everything read back: keep the time of the run that made it
                said.append(f"{key} re-read from the kept results in {spent:.0f} s (it took {walls[key]:.0f} s to make)")
                return
            parts = [k for k in walls if k.startswith(f"{w} (clusters ")]
            if WORK["done"] == work0 and parts and not part:  # drawn from parts swept by --clusters invocations
                said.append(f"{key} drawn in {spent:.0f} s from the kept sweeps of " + ", ".join(parts))
                if before:
                    walls[key] = before  # what interrupted runs of it had spent
                return
            walls[key] = round(spent + before, 1)
            said.append(f"{key} done in {spent:.0f} s" + (f" ({before:.0f} s more in interrupted runs before)" if before else ""))
        walls = _update_walls(wall_file, finish)
        log(said[0])
    if part:
        log("a part of the Fig. 5 sweep: run fig5 without --clusters once every part is done to draw Figs. 5 and 7")
        return 0
    from . import report

    total = round(time.monotonic() - t_all, 1)
    done = {k: v for k, v in walls.items() if k != "interrupted"}
    ran = f"wall time of this invocation {total:.0f} s" if what else "report rebuilt from the figures' outputs"
    header = (f"Size **{size}**, scenario set **{args.scenario}** ({ctx.scenarios.what}) "
              f"(`python -m experiments {' '.join(args.what)}"
              f"{' --quick' if args.quick else f' --size {size}'}"
              f"{f' --scenario {args.scenario}' if args.scenario != 'paper' else ''}`): seeds {list(ctx.size.seeds)}; {ran}; "
              f"per figure, the wall time of the run that computed it on this machine (s): " + ", ".join(f"{k} {v:.0f}" for k, v in done.items())
              + f" (sum {sum(done.values()):.0f} s). Sizes: experiments/common.py."
              + (" **The quick size is a smoke test: too few seeds, epochs and flights for its numbers, or the "
                 "verdicts drawn from them, to mean anything; it checks that the pipeline runs.**"
                 if size == "quick" else ""))
    path = report.write(out, header)
    log(f"report: {path}")
    return 0


def _run_set(out: Path, name: str | None = None) -> str | None:
    """The scenario set a run directory flies (``run.json``; None for a new one, "paper" for
    runs that kept none); with ``name``, record it."""
    import json

    f = out / "run.json"
    if name is not None:
        out.mkdir(parents=True, exist_ok=True)
        f.write_text(json.dumps({"scenario": name}) + "\n")
        return name
    if f.is_file():
        return json.loads(f.read_text()).get("scenario", "paper")
    return "paper" if (out / "models").is_dir() else None


def _update_walls(path: Path, change) -> dict:
    """Read ``wall_times.json``, apply ``change`` to it and write it back atomically, under a
    lock: invocations on the same run directory at the same time (``--clusters``) keep each
    other's entries (their figures are distinct keys)."""
    import fcntl
    import json

    from .output import write_json

    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_name(path.name + ".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            walls = json.loads(path.read_text())
        except FileNotFoundError:
            walls = {}
        except ValueError:
            log(f"{path}: not JSON; starting it afresh (kept as {path.name}.bad)")
            os.replace(path, path.with_name(path.name + ".bad"))
            walls = {}
        change(walls)
        write_json(path, walls, indent=2)
    return walls


if __name__ == "__main__":
    sys.exit(main())
