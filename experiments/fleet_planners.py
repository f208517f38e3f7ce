"""A fleet's planners against each other: the exact joint plan, each DBS's own optimal plan flown
together (no coordination), and coordinate-wise best response, on the same worlds.

``.venv/bin/python -m experiments.fleet_planners [--scenario scenarios/fleet.toml] [--worlds 20]
[--clusters 4,5] [--out results/fleet_planners]``

For each cluster count (the scenario's first n clusters and their weights, for every DBS) and
world realisation, :func:`physical.fleet.solve_joint` enumerates every joint plan (exact),
:func:`~physical.fleet.solve_independent` flies each DBS's solo optimum together, and
:func:`~physical.fleet.solve_best_response` improves one DBS's plan at a time.  Reported: the
fleet's total utility (the sum of each DBS's own normalised utility), each planner's total over
the exact one's (mean with a 95% bootstrap interval over worlds), how often best response finds
the exact optimum, visits to a cluster another DBS had visited before, and the time per world.
``twin_inferred`` is the twin's coordination (:func:`twin.fleet.coordinate`): best response on
weights inferred from each DBS's ``--demos`` demonstrated flights (its own optimal flights alone,
in other worlds), never its intent; its plans are scored by the true intents.
With ``--ppo-epochs N``, also independent onboard PPO: one policy per DBS trained N epochs alone
(its origin, battery and intent, perfect knowledge; :class:`learning.ppo.PPOTrainer` ``dbs``),
the policies then flown together, each deciding on its own view with what the others served
taken out; and the same policies deconflicted (``fly(deconflict=True)``: no DBS is let fly to a
cluster another will reach first), a coordination that reads no intent.
Writes ``planners.csv`` and ``report.md`` under ``--out``.
"""

from __future__ import annotations

import csv
import sys
import time
from pathlib import Path

import numpy as np

from bridge.cliargs import Parser, first_paragraph, positive_int
from experiments.stats import bootstrap_ci

PLANNERS = ("exact", "independent", "best_response", "twin_inferred")
LEARNED = ("independent_ppo", "ppo_deconflicted")


def counts(text: str) -> list[int]:
    import argparse

    try:
        out = [int(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a comma-separated list of cluster counts: {text!r}") from None
    if not out or min(out) < 1:
        raise argparse.ArgumentTypeError(f"cluster counts must be >= 1: {text!r}")
    return out


def cut(sc, n_clusters: int):
    """The scenario on its first ``n_clusters`` clusters, every DBS's intent cut to them."""
    weights = [list(w[:n_clusters]) for w in (sc.intent.weights, *sc.intent.fleet_weights)]
    return sc.with_overrides(weights=weights[0], fleet_weights=weights[1:], clusters={"count": n_clusters})


def fleet_worlds(sc, n_clusters: int, seeds):
    """The scenario's fleet on its first ``n_clusters`` clusters, over the worlds ``seeds``."""
    from physical.core import Batch
    from physical.fleet import Fleet
    from physical.world import View, make_world

    small = cut(sc, n_clusters)
    return Fleet.from_scenario(small, Batch.stack([View.truth(make_world(small, s)) for s in seeds]))


def demonstrations(sc, n_clusters: int, n: int) -> list[list[tuple]]:
    """Each DBS's demonstrated flights as the twin receives them: its own optimal plan alone
    (:func:`physical.planner.solve`, its intent) in ``n`` demonstration worlds."""
    from learning.vec_env import demo_seeds
    from physical.planner import solve

    seeds = [int(s) for s in demo_seeds(sc, n)]
    fleet = fleet_worlds(sc, n_clusters, seeds)
    return [[tuple(solve(t, w, b=i).sequence) for i in range(len(seeds))] for t, w in zip(fleet.truths, fleet.weights)]


def twin_plan(fleet, demos, b: int):
    """The twin's coordinated plan (twin.fleet.coordinate), scored with the true intents."""
    from physical.fleet import JointPlan, evaluate_joint
    from twin.fleet import coordinate

    seqs = coordinate(fleet, demos, b)
    u = evaluate_joint(fleet, [seqs], b)[0]
    return JointPlan(tuple(seqs), tuple(float(x) for x in u), float(u.sum()), 0)


def independent_ppo(sc, n_clusters: int, fleet, seeds, epochs: int, steps: int | None = None,
                    worlds: int | None = None) -> list[dict]:
    """Rows of independent onboard PPO: one policy per DBS trained alone (``steps`` generator
    steps per epoch and ``worlds`` training worlds; None: PPOConfig's), flown together."""
    import dataclasses

    from experiments.output import log
    from learning.ppo import PPOConfig, PPOTrainer
    from physical import fleet as F

    small = cut(sc, n_clusters)
    t0 = time.monotonic()
    acts = []
    for d in range(fleet.size):
        cfg = PPOConfig(epochs=epochs)
        over = {k: v for k, v in (("steps_per_epoch", steps), ("train_worlds", worlds)) if v is not None}
        tr = PPOTrainer(small, dataclasses.replace(cfg, **over), seed=0, dbs=d)
        for _ in range(epochs):
            tr.train_epoch()
        acts.append(F.acting(tr.policy_act))
        log(f"{n_clusters} clusters: PPO of DBS {d} trained alone, {epochs} epochs ({time.monotonic() - t0:.0f} s)")
    rows = []
    for name, deconflict in zip(LEARNED, (False, True)):
        t1 = time.monotonic()
        f = F.fly(fleet, acts, deconflict=deconflict)
        per_world = (time.monotonic() - t1) / len(seeds)  # flying; the training is in the log
        u = f.utilities(fleet)
        twice = f.twice()
        rows += [{"clusters": n_clusters, "world_seed": s, "planner": name, "total": float(u[:, i].sum()),
                  **{f"utility_{d}": float(u[d, i]) for d in range(fleet.size)}, "served_twice": int(twice[i]),
                  "evaluated": 0, "wall_s": per_world,
                  "plan": " | ".join(" ".join(f"C{k + 1}" for _, k, _, _ in [v for v in f.visits[i] if v[0] == d])
                                     or "home" for d in range(fleet.size))} for i, s in enumerate(seeds)]
    return rows


def write_report(out: Path, rows: list[dict], sc, args) -> list[str]:
    """``planners.csv`` (every world and plan) and ``report.md`` (per cluster count and planner: the
    mean total and its ratio to the exact joint plan); -> the report's lines."""
    with open(out / "planners.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    lines = [f"# Fleet planners ({sc.fleet.size} DBSs of `{args.scenario}`, {args.worlds} worlds per cluster count)", "",
             "| clusters | planner | mean total | total / exact [95% bootstrap] | = exact | visits to a served cluster "
             "per world | s per world |", "|---|---|---|---|---|---|---|"]
    shown = PLANNERS + (LEARNED if args.ppo_epochs else ())
    for n in args.clusters:
        by = {p: sorted((r for r in rows if r["clusters"] == n and r["planner"] == p), key=lambda r: r["world_seed"])
              for p in shown}
        ex = np.array([r["total"] for r in by["exact"]])
        for p in shown:
            tot = np.array([r["total"] for r in by[p]])
            ratio = bootstrap_ci(np.where(ex > 0, tot / np.where(ex > 0, ex, 1), 1.0))
            same = np.mean(np.abs(tot - ex) <= 1e-9)
            twice = np.mean([r["served_twice"] for r in by[p]])
            wall = np.mean([r["wall_s"] for r in by[p]])
            lines.append(f"| {n} | {p} | {tot.mean():.3f} | {ratio[0]:.3f} [{ratio[1]:.3f}, {ratio[2]:.3f}] | "
                         f"{100 * same:.0f}% | {twice:.2f} | {wall:.2f} |")
    lines += ["", "Every world and plan: `planners.csv`.", ""]
    (out / "report.md").write_text("\n".join(lines))
    return lines


def main(argv=None) -> int:
    from experiments.output import progress_bar
    from physical import fleet as F
    from physical.scenario import ScenarioError, load_or_exit

    ap = Parser(prog="python -m experiments.fleet_planners", description=first_paragraph(__doc__))
    ap.add_argument("--scenario", default="scenarios/fleet.toml", metavar="FILE",
                    help="a scenario with a [fleet] of 2 or more DBSs (default scenarios/fleet.toml)")
    ap.add_argument("--worlds", type=positive_int, default=20, metavar="N", help="world realisations (default 20)")
    ap.add_argument("--clusters", type=counts, default=[4, 5], metavar="N,N",
                    help="cluster counts (default 4,5; the exact planner takes about 7 min a world at 6 with 2 DBSs)")
    ap.add_argument("--demos", type=positive_int, default=100, metavar="N",
                    help="demonstrated flights per DBS the twin infers its weights from (default 100)")
    ap.add_argument("--ppo-epochs", type=int, default=0, metavar="N",
                    help="also train an independent onboard PPO per DBS for N epochs and fly them together "
                         "(default 0: not)")
    ap.add_argument("--ppo-steps", type=positive_int, default=None, metavar="N",
                    help="--ppo-epochs: generator steps per PPO epoch (default: the paper's 4000)")
    ap.add_argument("--ppo-worlds", type=positive_int, default=None, metavar="N",
                    help="--ppo-epochs: synthetic training worlds (default 4096)")
    ap.add_argument("--out", default="results/fleet_planners", metavar="DIR",
                    help="output directory (default results/fleet_planners)")
    args = ap.parse_args(argv)
    prog = "experiments.fleet_planners"
    sc = load_or_exit(prog, args.scenario)
    if sc.fleet.size < 2:
        print(f"{prog}: error: {args.scenario}: fleet.size: {sc.fleet.size}, a fleet needs 2 or more DBSs",
              file=sys.stderr)
        return 2
    if args.ppo_epochs < 0:
        print(f"{prog}: error: --ppo-epochs {args.ppo_epochs}: at least 0", file=sys.stderr)
        return 2
    if max(args.clusters) > sc.clusters.count:
        print(f"{prog}: error: --clusters {max(args.clusters)}: the scenario has {sc.clusters.count}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    seeds = [sc.scenario.seed + i for i in range(args.worlds)]
    rows = []
    for n in args.clusters:
        try:
            fleet = fleet_worlds(sc, n, seeds)
        except ScenarioError as e:
            print(f"{prog}: error: {e}", file=sys.stderr)
            return 2
        if args.ppo_epochs:
            rows += independent_ppo(sc, n, fleet, seeds, args.ppo_epochs, args.ppo_steps, args.ppo_worlds)
        shown_demos = demonstrations(sc, n, args.demos)
        for b in progress_bar(range(len(seeds)), desc=f"{n} clusters", unit="world"):
            for name, solve in (("exact", F.solve_joint), ("independent", F.solve_independent),
                                ("best_response", F.solve_best_response),
                                ("twin_inferred", lambda f, b: twin_plan(f, shown_demos, b))):
                t0 = time.monotonic()
                plan = solve(fleet, b)
                wall = time.monotonic() - t0
                f = F.fly(fleet, [F.Plans([s]) for s in plan.sequences], b=[b])
                rows.append({"clusters": n, "world_seed": seeds[b], "planner": name, "total": plan.total,
                             **{f"utility_{d}": u for d, u in enumerate(plan.utilities)},
                             "served_twice": int(f.twice()[0]), "evaluated": plan.evaluated, "wall_s": wall,
                             "plan": " | ".join(" ".join(f"C{k + 1}" for k in s) or "home" for s in plan.sequences)})
    lines = write_report(out, rows, sc, args)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
