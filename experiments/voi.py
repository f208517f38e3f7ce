"""The value of information: what the DBS's own view and the twin's view are worth, per candidate.

``python -m experiments.voi --scenario scenarios/paper.toml --grid users.lifetime_s=300,900 --grid links.sensing.delay=900,1800``

For each candidate (the base scenario with one value of every ``--grid`` key: their Cartesian
product), the exact planner replans at every hop (:func:`physical.demo.replan_through`: a
snapshot of what a link holds at each decision, each hop flown in the truth) on:

* the DBS's delayed view: what its ``sensing`` link holds (its delay, its contact windows);
* the DBS's erroneous view: current reports with the scenario's value noise (``[perception]``);
* the twin's view: what the ``backhaul`` holds, and with a recurring pattern also the forecast of
  the requests not yet announced from the scenario's own pattern (a perfect predictor);

each as a fraction of perfect knowledge (the planner on the truth, the paper's brute force), on
the held-out worlds ``learning evaluate`` scores (:func:`learning.vec_env.eval_seeds`), with a
paired bootstrap interval over the worlds; and the twin's view over each of the DBS's, which
bounds what a twin that decides as well as the exact planner can win over a DBS that does.

Writes ``OUT/voi.csv`` (one row per candidate), ``OUT/report.md``, ``OUT/voi.png`` and the
candidates' scenario files (``OUT/scenarios/``).
"""

from __future__ import annotations

import itertools
import json
import sys
import time
from pathlib import Path

import numpy as np

from bridge.cliargs import Parser, first_paragraph, positive_int

from .harness import write_scenario
from .output import log, progress_bar
from .stats import fmt_ci, paired_ratio

VIEWS = ("delayed", "erroneous", "twin")
LABELS = {"delayed": "DBS, delayed view (sensing)", "erroneous": "DBS, erroneous view (noise)",
          "twin": "twin's view (backhaul)"}


def parse_grid(items: list[str]) -> list[tuple[str, str, list[float]]]:
    """``TABLE.KEY=V1,V2`` (``links.sensing.delay``: the table ``links.sensing``) ->
    ``[(table, key, values)]``; ValueError naming the item."""
    out = []
    for it in items:
        name, sep, vals = it.partition("=")
        table, dot, key = name.rpartition(".")
        if not sep or not dot or not table or not key:
            raise ValueError(f"--grid {it!r}: expected TABLE.KEY=V1,V2 (e.g. users.lifetime_s=300,900)")
        try:
            values = [float(v) for v in vals.split(",") if v.strip()]
        except ValueError:
            raise ValueError(f"--grid {it!r}: values must be numbers") from None
        if not values:
            raise ValueError(f"--grid {it!r}: no values")
        out.append((table, key, values))
    return out


def candidate(out: Path, base: Path, combo: dict) -> Path:
    """The candidate's scenario file: ``base`` with ``combo`` ({(table, key): value})."""
    tables: dict[str, dict] = {}
    for (table, key), v in combo.items():
        tables.setdefault(table, {})[key] = v
    name = "_".join(f"{key}{v:g}" for (_, key), v in combo.items()) or "base"
    tables.setdefault("scenario", {})["name"] = f"voi-{name}"
    return write_scenario(out / "scenarios" / f"voi_{name}.toml", base, tables)


def measure(path: Path, worlds: int) -> dict:
    """Every view's replanning utilities on the held-out worlds of the scenario at ``path``."""
    from learning.vec_env import eval_seeds
    from physical.core import Batch
    from physical.demo import replan_through
    from physical.forecast import Pattern
    from physical.planner import solve
    from physical.scenario import load
    from physical.world import View, make_world

    sc = load(path)
    w = np.asarray(sc.intent.weights, float)
    pat = Pattern.of_scenario(sc) if sc.users.peak_pattern == "recurring" else None
    pn = sc.perception
    rows: dict[str, list] = {"perfect": [], **{v: [] for v in VIEWS}}
    for s in progress_bar(eval_seeds(sc, worlds), desc=path.stem, unit="world"):
        world = make_world(sc, int(s))
        rows["perfect"].append(solve(Batch.stack([View.truth(world)]), w).utility)
        rows["delayed"].append(replan_through(sc, world, w, "sensing"))
        rows["erroneous"].append(_erroneous(world, w, pn, int(s)))
        rows["twin"].append(replan_through(sc, world, w, "backhaul", pat))
    return {k: np.asarray(v, float) for k, v in rows.items()}


def _erroneous(world, w, pn, world_seed: int) -> float:
    """Replanning on current reports with the scenario's value noise (the erroneous view), each
    decision's reports noisy afresh (as the link draws a report's noise as it crosses), seeded by
    the world (as :func:`learning.evaluate.replan_held_out`)."""
    from physical.demo import replan

    return replan(world, w, None, pn.wind_noise_mps, pn.request_time_noise_s, seed=[world_seed, 0])


def main(argv=None) -> int:
    ap = Parser(prog="python -m experiments.voi", description=first_paragraph(__doc__))
    ap.add_argument("--scenario", default="scenarios/paper.toml", metavar="FILE",
                    help="base scenario file (default scenarios/paper.toml)")
    ap.add_argument("--grid", action="append", default=[], metavar="TABLE.KEY=V1,V2",
                    help="a key and its candidate values (repeatable; the candidates are every combination)")
    ap.add_argument("--worlds", type=positive_int, default=100, metavar="N",
                    help="held-out worlds per candidate (default 100)")
    ap.add_argument("--out", default="results/voi", metavar="DIR", help="output directory (default results/voi)")
    args = ap.parse_args(argv)
    from physical.scenario import ScenarioError, load

    try:
        grid = parse_grid(args.grid)
    except ValueError as e:
        ap.error(str(e))
    base = Path(args.scenario)
    try:
        load(base)
    except ScenarioError as e:
        print(f"voi: error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    from .common import allow_scenarios_under

    allow_scenarios_under(out)
    combos = [dict(zip([(t, k) for t, k, _ in grid], vals)) for vals in itertools.product(*[v for _, _, v in grid])]
    t0 = time.monotonic()
    results = []
    for combo in combos:
        try:
            path = candidate(out, base, combo)
            load(path)
        except ScenarioError as e:
            print(f"voi: error: {e}", file=sys.stderr)
            return 2
        u = measure(path, args.worlds)
        r = {"candidate": {f"{t}.{k}": v for (t, k), v in combo.items()}, "scenario": str(path),
             "perfect": float(u["perfect"].mean())}
        for v in VIEWS:
            r[v] = paired_ratio(u[v], u["perfect"])
        r["twin_over_delayed"] = paired_ratio(u["twin"], u["delayed"])
        r["twin_over_erroneous"] = paired_ratio(u["twin"], u["erroneous"])
        results.append(r)
        log(f"{r['candidate']}: perfect {r['perfect']:.3f}; " + ", ".join(f"{v} {r[v][0]:.2f}" for v in VIEWS)
            + f"; twin / delayed {r['twin_over_delayed'][0]:.2f} ({time.monotonic() - t0:.0f} s)")
    keys = [f"{t}.{k}" for t, k, _ in grid]
    cols = ["perfect"] + [f"{v}{s}" for v in VIEWS + ("twin_over_delayed", "twin_over_erroneous")
                          for s in ("", "_lo", "_hi")]
    import csv

    with open(out / "voi.csv", "w", newline="") as fh:
        wr = csv.writer(fh)
        wr.writerow(keys + cols)
        for r in results:
            wr.writerow([r["candidate"][k] for k in keys] + [f"{r['perfect']:.6f}"] + [
                f"{x:.6f}" for v in VIEWS + ("twin_over_delayed", "twin_over_erroneous") for x in r[v]])
    (out / "voi.json").write_text(json.dumps({"base": str(base), "worlds": args.worlds, "grid": args.grid,
                                              "results": results}, indent=2))
    cmd = "python -m experiments.voi --scenario " + str(base) + "".join(f" --grid {g}" for g in args.grid) + \
          f" --worlds {args.worlds}"
    lines = [f"# Value of information: {base} ({args.worlds} held-out worlds per candidate)", "",
             f"Command: `{cmd}`", "",
             "The exact planner replanning at every hop on each view, as a fraction of perfect knowledge [95% "
             "paired bootstrap over worlds]; then the twin's view over the DBS's.", "",
             "| " + " | ".join(keys) + " | perfect | " + " | ".join(LABELS[v] for v in VIEWS)
             + " | twin / delayed | twin / erroneous |", "|---" * (len(keys) + 6) + "|"]
    for r in results:
        lines.append("| " + " | ".join(f"{r['candidate'][k]:g}" for k in keys) + f" | {r['perfect']:.3f} | "
                     + " | ".join(fmt_ci(r[v], 2) for v in VIEWS + ("twin_over_delayed", "twin_over_erroneous"))
                     + " |")
    (out / "report.md").write_text("\n".join(lines) + "\n")
    draw(out, results, keys)
    print("\n".join(lines))
    print(f"wrote {out}/report.md, voi.csv, voi.png ({time.monotonic() - t0:.0f} s)")
    return 0


def draw(out: Path, results: list, keys: list) -> Path:
    """Each candidate's fractions of perfect knowledge, per view, with their intervals."""
    from .common import plt, save

    p = plt()
    fig, ax = p.subplots(figsize=(max(6.0, 0.9 * len(results) + 2), 4.6), layout="constrained")
    xs = np.arange(len(results))
    colors = {"delayed": "#E69F00", "erroneous": "#D55E00", "twin": "#009E73"}
    for j, v in enumerate(VIEWS):
        m, lo, hi = np.array([r[v] for r in results]).T
        ax.bar(xs + (j - 1) * 0.27, m, 0.25, yerr=[m - lo, hi - m], capsize=2, color=colors[v], label=LABELS[v])
    ax.set_xticks(xs, ["\n".join(f"{k.split('.')[-1]}={r['candidate'][k]:g}" for k in keys) for r in results],
                  fontsize=7)
    ax.set_ylabel("replanning utility / perfect knowledge")
    ax.axhline(1.0, color="#7f7f7f", lw=0.8)
    ax.set_title("What each view is worth to the exact planner")
    ax.legend(fontsize=8, loc="lower right")
    return save(fig, out / "voi.png")


if __name__ == "__main__":
    sys.exit(main())
