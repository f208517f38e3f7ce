"""A fleet, live (``python -m experiments fleet``): the first 1..4 DBSs of scenarios/fleet4.toml
(one from each corner, each with its own intent) fly the same users through the live system;
per fleet size, the fleet's utility (the sum of each DBS's under its own intent) and each DBS's,
and how often a DBS arrives at a cluster another had served before in that flight.

Methods, on the same worlds per fleet size and seed:

=================  ================================================================================
``joint``          the joint plan with perfect knowledge and every intent, offline on the flown worlds:
                   exact up to 2 DBSs (:func:`physical.fleet.solve_joint`), else coordinate-wise
                   best response (:func:`physical.fleet.solve_best_response`)
``independent``    each DBS's own exact plan with perfect knowledge, flown together (no coordination)
``ppo``            independent onboard PPO, one per DBS (trained alone on its own reward, from its
                   origin), ``sensing`` link perfect
``ppo_delayed``    the same on the scenario's delayed ``sensing`` link (each PPO trained on that view)
``twin``           the twin in the loop: one GAIL learner per DBS from that DBS's demonstrations
                   only, actuating each DBS on its own air link, on the joint mirrored state:
                   what the others served out of its state (:meth:`twin.coordinator.Coordinator.taken`),
                   the cluster another reaches first out of its mask (``claimed``)
``twin_alone``     the same learners, without that coordination (``twin --no-coordinate``)
``twin_planned``   the same twin coordinating by planning (``twin --coordinate planned``,
                   :class:`twin.fleet.Planner`): at each decision the fleet's plan on the mirror's
                   view, with each DBS's weights inferred from its demonstrations (never its
                   intent), by best response from what each DBS has flown; with one DBS, its own
                   plan on those weights
=================  ================================================================================

The twin's learners are trained once, live, in a fleet of the largest size (each learner only
ever sees its own DBS's demonstrations, so it does not depend on the fleet's size), and restored
in every run; the onboard fallback of the twin's DBSs is their PPO on the delayed view.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np

from .common import Context, errorbar_ci, legend_below, plt, save, write_csv
from .harness import TwinOptions, run_live, run_method, write_scenario
from .output import ROOT, log, write_json
from .stats import bootstrap_ci, fmt_ci, mean_ci, paired_ratio, seed_ci, seed_ratio

NAME = "fleet"
FLEET4 = ROOT / "scenarios" / "fleet4.toml"
LIVE = ("ppo", "ppo_delayed", "twin", "twin_alone", "twin_planned")
METHODS = ("joint", "independent") + LIVE
LABELS = {"joint": "joint plan (perfect knowledge)", "independent": "independent exact plans",
          "ppo": "independent PPO", "ppo_delayed": "independent PPO, delayed sensing",
          "twin": "twin, coordinated", "twin_alone": "twin, not coordinated",
          "twin_planned": "twin, planned on inferred weights"}
#: the joint plan is exact (enumerated) up to this many DBSs, best response above
EXACT_UP_TO = 2


def exact_up_to(ctx: Context) -> int:
    """:data:`EXACT_UP_TO`; at the quick size (a smoke test) best response throughout (enumerating 2
    DBSs' plans takes about 9 s a world at 5 clusters, the rest of the quick run less)."""
    return 1 if ctx.size.name == "quick" else EXACT_UP_TO
#: each method's look: the one style table's (experiments.common.STYLE)
STYLE_OF = {"joint": "brute_force", "independent": "independent_plans", "ppo": "ppo_current",
            "ppo_delayed": "ppo_delayed_own", "twin": "proposed", "twin_alone": "proposed_alone",
            "twin_planned": "proposed_planned"}
#: the harness's method (its sensing link) each live method flies as: a fleet's PPOs are each
#: trained on the view they fly on (a perfect current link, the scenario's delayed one)
AS = {"ppo": "ppo_current", "ppo_delayed": "ppo_delayed_own", "twin": "proposed", "twin_alone": "proposed",
      "twin_planned": "proposed"}
#: the twin's coordination (``twin --coordinate``) each twin method flies with
COORDINATION = {"twin": "mirrored", "twin_alone": "none", "twin_planned": "planned"}


def sizes(ctx: Context) -> tuple:
    return (1, 2) if ctx.size.name == "quick" else (1, 2, 3, 4)


def scenario(ctx: Context, n: int) -> Path:
    """The first ``n`` DBSs of scenarios/fleet4.toml, as a file of the run."""
    from physical.scenario import load

    sc = load(FLEET4)
    tables = {"fleet": {"size": n, "origins_m": [list(o) for o in sc.fleet.origins_m[:n]]},
              "physical.intent": {"fleet_weights": [list(w) for w in sc.intent.fleet_weights[:n - 1]]}}
    return write_scenario(ctx.out / "scenarios" / f"fleet{n}.toml", FLEET4, tables)


# ---------------------------------------------------------------------------- units
def ppo_unit(ctx: Context, spec: dict) -> dict:
    """A unit: DBS ``dbs``'s onboard PPO (trained alone, on its reward, from its origin)."""
    return ctx.ppo(spec["seed"], scenario=scenario(ctx, max(sizes(ctx))), tag="fleet", perception=spec["perception"],
                   dbs=spec["dbs"])


def twin_unit(ctx: Context, spec: dict) -> dict:
    """A unit: the twin's learners, trained live in a fleet of the largest size: the DBSs publish
    ``historical`` expert flights each, one learner per DBS trains ``twin_epochs`` GAIL epochs on
    its own, then they fly one flight; checkpointed.  ``{"state", "epochs"}``."""
    from .common import _request

    sz, seed = ctx.size, spec["seed"]
    sc_path = scenario(ctx, max(sizes(ctx)))
    d = ctx.models / f"fleet_twin_s{seed}"
    request = _request(sc_path, seed=seed, epochs=sz.twin_epochs, historical=sz.historical,
                       steps_per_epoch=sz.twin_steps, train_worlds=sz.twin_worlds)
    with ctx.locked(d):
        kept = ctx._kept(d, request)
        if kept is not None:
            return kept
        shutil.rmtree(d, ignore_errors=True)
        t0 = time.monotonic()
        opts = TwinOptions(steps_per_epoch=sz.twin_steps, train_worlds=sz.twin_worlds, warmup_epochs=sz.twin_epochs,
                           max_epochs=sz.twin_epochs, min_demos=max(1, int(0.9 * sz.historical)), seed=seed)
        r = run_live(sc_path, d / "live", flights=1, twin=opts, historical=sz.historical, checkpoint=True,
                     desc="fleet twin")
        if r.twin_epochs < 1:
            raise RuntimeError(f"the fleet's twin trained no epoch (demonstrations received: {r.twin_demos})")
        res = {"state": str(d / "live" / "twin"), "epochs": r.twin_epochs, "wall_s": time.monotonic() - t0,
               "request": request}
        write_json(d / "meta.json", res)
        return res


def live_unit(ctx: Context, call: dict) -> dict:
    """A unit: one live method's flights of a fleet of ``n``, training seed ``seed``."""
    n, seed, method = call["n"], call["seed"], call["method"]
    policies = [m["policy"] for m in call["ppo"]]
    twin = None
    if method.startswith("twin"):
        twin = TwinOptions(steps_per_epoch=200, train_worlds=16, warmup_epochs=0, max_epochs=int(call["twin"]["epochs"]),
                           min_demos=1, seed=seed, restore_fleet=Path(call["twin"]["state"]),
                           coordinate=COORDINATION[method])
    r = run_method(AS[method], scenario(ctx, n), ctx.out / "live" / NAME / f"n{n}" / f"s{seed}" / method,
                   ctx.size.flights, ppo_policy=policies if n > 1 else policies[0], twin=twin,
                   extra_tables={"live": {"world_seed_offset": 4_000_000 + 100_000 * seed}})
    return {"utilities": [float(u) for u in r["utilities"]], "world_seeds": r["world_seeds"],
            "per_dbs": [[p["utility"] for p in s["dbs"]] if "dbs" in s else [s["utility"]] for s in r["summaries"]],
            "twice": [int(s.get("twice", 0)) for s in r["summaries"]],
            "twin_decisions": r["twin_decisions"], "onboard_decisions": r["onboard_decisions"]}


def plan_unit(ctx: Context, call: dict) -> dict:
    """A unit: the joint and the independent plans of a fleet of ``n`` on the given worlds (kept
    in ``plans/``, with the request that made them: an interrupted run does not plan again)."""
    from .common import _request

    request = _request(scenario(ctx, call["n"]), world_seeds=list(call["world_seeds"]),
                       exact_up_to=exact_up_to(ctx))
    return kept_or_made(ctx, "plans", call, request, plans_of)


def kept_or_made(ctx: Context, kind: str, call: dict, request: dict, make) -> dict:
    """``make(ctx, call)``, kept in ``<fig dir>/<kind>/`` with the ``request`` that made it (an
    interrupted run does not make it again), or read back from there."""
    path = ctx.fig_dir(NAME) / kind / f"n{call['n']}_w{call['world_seeds'][0]}.json"
    try:
        kept = json.loads(path.read_text())
        if kept.get("request") == request:
            return kept[kind]
    except (OSError, ValueError):
        pass
    out = make(ctx, call)
    write_json(path, {"request": request, kind: out})
    return out


def plans_of(ctx: Context, call: dict) -> dict:
    from physical.core import Batch
    from physical.fleet import Fleet, Plans, fly, solve_best_response, solve_independent, solve_joint
    from physical.scenario import load
    from physical.world import View, make_world

    sc = load(scenario(ctx, call["n"]))
    out = {k: [] for m in ("joint", "independent") for k in (m, f"{m}_per_dbs", f"{m}_twice")}
    for seed in call["world_seeds"]:
        fleet = Fleet.from_scenario(sc, Batch.stack([View.truth(make_world(sc, seed))]))
        joint = solve_joint(fleet) if call["n"] <= exact_up_to(ctx) else solve_best_response(fleet)
        for name, plan in (("joint", joint), ("independent", solve_independent(fleet))):
            out[name].append(plan.total)
            out[f"{name}_per_dbs"].append(list(plan.utilities))
            out[f"{name}_twice"].append(int(fly(fleet, [Plans([s]) for s in plan.sequences]).twice()[0]))
    return out


# ---------------------------------------------------------------------------- where the twin loses
CAUSES = ("replanned", "replanned_inferred", "replanned_view", "replanned_view_inferred")
"""The twin's planner flown offline on the live twin's worlds (:func:`twin.fleet.fly_planned`:
the plan made in full at every decision, as the lockstep twin makes it), one cause at a time:
on the truth with the true intents (what the search loses against the joint plan made at the
launch), with the intents the twin infers, on the twin's view with the true intents, and with
both (the lockstep twin's plan, without the live system)."""
#: the cause table's fleet sizes: those of the aim (its replanning at every decision costs about
#: a minute of one core per world at 4 DBSs)
CAUSES_UP_TO = 3
CAUSE_LABELS = {"replanned": "replanned, truth, true intents", "replanned_inferred": "replanned, truth, inferred intents",
                "replanned_view": "replanned, twin's view, true intents",
                "replanned_view_inferred": "replanned, twin's view, inferred intents"}


def intent_unit(ctx: Context, spec: dict) -> list:
    """A unit: DBS ``dbs``'s weights as the twin infers them (:func:`twin.fleet.fit_intent`) from
    its ``historical`` expert flights (its intent, from its origin, alone), encoded in the
    twin's view after it has watched those flights (:class:`twin.offline.OfflineTwin`), as its
    learner receives them live."""
    from physical.fleet import member
    from physical.process import historical_seeds
    from physical.scenario import load
    from twin.fleet import fit_intent
    from twin.offline import OfflineTwin

    path = scenario(ctx, max(sizes(ctx)))
    sc = load(path)
    origin, battery, w = member(sc, spec["dbs"])
    own = sc.with_overrides(weights=list(map(float, w)), area={"origin_m": list(origin)}) if origin else \
        sc.with_overrides(weights=list(map(float, w)))
    seeds = historical_seeds(sc, ctx.size.historical)
    tw = OfflineTwin(own, load(path, role="twin"))
    tw.watch(seeds)
    return [float(x) for x in fit_intent(tw.demos(seeds=seeds), sc.clusters.count)]


def cause_unit(ctx: Context, call: dict) -> dict:
    """A unit: the flights of :data:`CAUSES` for a fleet of ``n`` on the given worlds (kept in
    ``causes/`` with the request that made them), the fleet's utility per world."""
    from .common import _request

    request = _request(scenario(ctx, call["n"]), world_seeds=list(call["world_seeds"]), inferred=call["inferred"],
                       historical=ctx.size.historical)
    return kept_or_made(ctx, "causes", call, request, causes_of)


def causes_of(ctx: Context, call: dict) -> dict:
    from physical.core import Batch
    from physical.demo import link_info, seen_at
    from physical.fleet import Fleet, member
    from physical.process import historical_seeds
    from physical.scenario import load
    from physical.world import View, make_world
    from twin.fleet import Planner, fly_planned
    from twin.offline import OfflineTwin

    path = scenario(ctx, call["n"])
    sc = load(path)
    tw = OfflineTwin(sc, load(path, role="twin"))
    tw.watch(historical_seeds(sc, ctx.size.historical))  # the pattern the twin's mirror learned, if any
    info = link_info(sc, "backhaul")
    members = [member(sc, d)[:2] for d in range(call["n"])]
    out = {k: [] for k in CAUSES}
    for seed in call["world_seeds"]:
        world = make_world(sc, seed)
        fleet = Fleet.from_scenario(sc, Batch.stack([View.truth(world)]))
        for k in CAUSES:
            weights = [np.asarray(w, float) for w in call["inferred"]] if k.endswith("inferred") else list(fleet.weights)
            view_at = seen_at(world, info, forecast=tw.pattern) if "view" in k else None
            f = fly_planned(fleet, Planner(members, sc.clusters.count), weights, view_at)
            out[k].append(float(f.utilities(fleet).sum()))
    return out


# ---------------------------------------------------------------------------- the figure
def run(ctx: Context) -> dict:
    sz = ctx.size
    ns, seeds = sizes(ctx), sz.live_seeds
    top = max(ns)
    ppo_specs = [{"dbs": d, "seed": s, "perception": p} for s in seeds for d in range(top) for p in ("live", "delayed")]
    models = dict(zip([(m["dbs"], m["seed"], m["perception"]) for m in ppo_specs],
                      ctx.map(ppo_unit, ppo_specs, f"{NAME}: PPO per DBS")))
    twins = dict(zip(seeds, ctx.map(twin_unit, [{"seed": s} for s in seeds], f"{NAME}: the twin's learners")))
    calls = [{"n": n, "seed": s, "method": m, "twin": twins[s] if m.startswith("twin") else None,
              "ppo": [models[(d, s, "live" if m == "ppo" else "delayed")] for d in range(n)]}
             for n in ns for s in seeds for m in LIVE if not (n == 1 and m == "twin_alone")]
    got = dict(zip([(c["n"], c["seed"], c["method"]) for c in calls], ctx.map(live_unit, calls, f"{NAME}: live")))
    for s in seeds:  # one DBS: nothing to coordinate, the same run
        got[(1, s, "twin_alone")] = got[(1, s, "twin")]
    plans = dict(zip([(n, s) for n in ns for s in seeds],
                     ctx.map(plan_unit, [{"n": n, "world_seeds": got[(n, s, "twin")]["world_seeds"]}
                                         for n in ns for s in seeds], f"{NAME}: plans")))
    for (n, s, m), r in got.items():
        if r["world_seeds"] != got[(n, s, "twin")]["world_seeds"]:
            raise RuntimeError(f"fleet of {n}, seed {s}: {m} flew other worlds than the twin")
    per = {}  # (n, method) -> per seed: fleet utilities, per-DBS utilities, visits to a served cluster
    for n in ns:
        for m in METHODS:
            rows = []
            for s in seeds:
                if m in LIVE:
                    r = got[(n, s, m)]
                    rows.append((r["utilities"], r["per_dbs"], r["twice"]))
                else:
                    p = plans[(n, s)]
                    rows.append((p[m], p[f"{m}_per_dbs"], p[f"{m}_twice"]))
            per[(n, m)] = rows
    d = ctx.fig_dir(NAME)
    write_csv(d / "flights.csv", ["fleet_size", "seed", "method", "flight", "world_seed", "fleet_utility",
                                  "per_dbs", "visits_to_served"],
              [(n, s, m, i, w, u, json.dumps(pd), tw[i])
               for n in ns for m in METHODS for s, (us, pds, tw) in zip(seeds, per[(n, m)])
               for i, (w, u, pd) in enumerate(zip(got[(n, s, "twin")]["world_seeds"], us, pds))])
    nums = {"scenario": "scenarios/fleet4.toml", "sizes": list(ns), "seeds": list(seeds), "flights": sz.flights,
            "mean": {}, "per_dbs": {}, "over_joint": {}, "twice": {}, "twin_over_ppo_delayed": {}, "twin_over_ppo": {},
            "coordination_gain": {}, "gain_over_alone": {}, "planned_over_ppo_delayed": {}, "planned_gain_over_alone": {},
            "planned_over_twin": {}, "exact_up_to": exact_up_to(ctx)}
    u = {(n, m): [np.asarray(r[0], float) for r in per[(n, m)]] for n in ns for m in METHODS}  # per seed
    for n in ns:
        k = str(n)
        nums["mean"][k] = {m: seed_ci(u[(n, m)]) for m in METHODS}
        nums["per_dbs"][k] = {m: [float(np.mean([x[dd] for r in per[(n, m)] for x in r[1]])) for dd in range(n)]
                              for m in METHODS}
        nums["over_joint"][k] = {m: seed_ratio(u[(n, m)], u[(n, "joint")]) for m in METHODS if m != "joint"}
        nums["twice"][k] = {m: bootstrap_ci(np.concatenate([np.asarray(r[2], float) for r in per[(n, m)]]))
                            for m in METHODS}
        nums["twin_over_ppo_delayed"][k] = seed_ratio(u[(n, "twin")], u[(n, "ppo_delayed")])
        nums["twin_over_ppo"][k] = seed_ratio(u[(n, "twin")], u[(n, "ppo")])
        nums["coordination_gain"][k] = seed_ratio(u[(n, "twin")], u[(n, "twin_alone")])
        # the twin's gain over onboard PPO (delayed) at n DBSs less its gain with one DBS alone, on
        # the same worlds (each seed flies the same world seeds at every fleet size)
        nums["gain_over_alone"][k] = gain_difference(u[(n, "twin")], u[(n, "ppo_delayed")], u[(1, "twin")],
                                                     u[(1, "ppo_delayed")])
        nums["planned_over_ppo_delayed"][k] = seed_ratio(u[(n, "twin_planned")], u[(n, "ppo_delayed")])
        nums["planned_over_twin"][k] = seed_ratio(u[(n, "twin_planned")], u[(n, "twin")])
        nums["planned_gain_over_alone"][k] = gain_difference(u[(n, "twin_planned")], u[(n, "ppo_delayed")],
                                                             u[(1, "twin_planned")], u[(1, "ppo_delayed")])
    nums["decisions"] = {f"{n}/{m}": [sum(got[(n, s, m)]["twin_decisions"] for s in seeds),
                                      sum(got[(n, s, m)]["onboard_decisions"] for s in seeds)]
                         for n in ns for m in LIVE}
    nums.update(cause_numbers(ctx, got, plans))
    aims = verdicts(nums)
    nums["aims"] = aims
    ctx.record(NAME, nums, section(nums))
    draw(d)
    log(f"{NAME}: " + "; ".join(f"{n} DBSs twin/joint {nums['over_joint'][str(n)]['twin'][0]:.2f}" for n in ns))
    return nums


def cause_numbers(ctx: Context, got: dict, plans: dict) -> dict:
    """The cause table's numbers: the intents the twin infers, then :data:`CAUSES` flown on the
    first ``cause_flights`` worlds of each seed's live flights (fleets of up to
    :data:`CAUSES_UP_TO`), each over the joint plan on those worlds, with the live planned twin
    beside them (``got``: the live units' results, ``plans``: the plan units')."""
    from physical.fleet import member
    from physical.scenario import load

    sz, ns, seeds = ctx.size, sizes(ctx), ctx.size.live_seeds
    top, cf = max(ns), ctx.size.cause_flights
    inferred = ctx.map(intent_unit, [{"dbs": d} for d in range(top)], f"{NAME}: the intents the twin infers")
    keys = [(n, s) for n in ns if n <= CAUSES_UP_TO for s in seeds]
    causes = dict(zip(keys, ctx.map(cause_unit, [
        {"n": n, "world_seeds": got[(n, s, "twin")]["world_seeds"][:cf], "inferred": inferred[:n]}
        for n, s in keys], f"{NAME}: where the planned twin loses")))
    out = {"inferred_weights": inferred, "historical": sz.historical, "cause_flights": cf, "causes": {},
           "true_weights": [list(map(float, member(load(scenario(ctx, top)), d)[2])) for d in range(top)]}
    for n in sorted({n for n, _ in keys}):
        joint = np.concatenate([plans[(n, s)]["joint"][:cf] for s in seeds])
        flown = {c: np.concatenate([causes[(n, s)][c] for s in seeds]) for c in CAUSES}
        flown["twin_planned"] = np.concatenate([got[(n, s, "twin_planned")]["utilities"][:cf] for s in seeds])
        row = out["causes"][str(n)] = {c: paired_ratio(v, joint) for c, v in flown.items()}
        row["live_over_offline"] = paired_ratio(flown["twin_planned"], flown["replanned_view_inferred"])
    return out


def gain_difference(tw_n, pd_n, tw_1, pd_1) -> tuple[float, float, float]:
    """(twin / PPO delayed at n DBSs) - (the same with one DBS), per seed then t across seeds
    (3 or more), else a bootstrap resampling the flights, which fly the same worlds at both sizes."""
    ratio = lambda a, b: float(np.mean(a) / max(np.mean(b), 1e-12))  # noqa: E731
    if len(tw_n) >= 3:
        return mean_ci([ratio(a, b) - ratio(c, d) for a, b, c, d in zip(tw_n, pd_n, tw_1, pd_1)])
    a, b, c, d = (np.concatenate(x) for x in (tw_n, pd_n, tw_1, pd_1))
    return bootstrap_ci(np.arange(len(a)), lambda i: ratio(a[i.astype(int)], b[i.astype(int)])
                        - ratio(c[i.astype(int)], d[i.astype(int)]))


def verdicts(nums: dict) -> dict:
    """The issue's aims, read from the numbers and their intervals: with 2-3 DBSs the coordinated
    twin within 10% of the joint plan (the interval of twin / joint at or above 0.9), and ahead of
    independent onboard PPO (delayed sensing, the onboard alternative) by more than with one DBS
    alone (the interval of the difference of the two gains above 0)."""
    out = {}
    for m, gain, over in (("twin", "gain_over_alone", "twin_over_ppo_delayed"),
                          ("twin_planned", "planned_gain_over_alone", "planned_over_ppo_delayed")):
        for k in ("2", "3"):
            if k not in nums["over_joint"]:
                continue
            r = nums["over_joint"][k][m]
            g = nums[gain][k]
            out[k if m == "twin" else f"{k}/{m}"] = {
                "method": m, "within_10pct_of_joint": bool(r[1] >= 0.9), "twin_over_joint": r,
                "ahead_of_ppo_more_than_alone": bool(g[1] > 0), "gain_over_alone": g,
                "twin_over_ppo_delayed": nums[over][k], "alone": nums[over]["1"]}
    return out


def section(nums: dict) -> str:
    ns = nums["sizes"]
    lines = [f"## A fleet, live (scenarios/fleet4.toml's first 1..{max(ns)} DBSs; seeds {nums['seeds']}, "
             f"{nums['flights']} live flights per fleet size, seed and method)", "",
             f"The joint plan is exact up to {nums['exact_up_to']} DBSs, coordinate-wise best response above. "
             "Ratios are on the same worlds: per seed, then t across seeds (3 or more; else a bootstrap over "
             "the flights). With one DBS the twin has nothing to coordinate: its two columns are one run.", "",
             f"![fleet]({NAME}/fleet.png)", "",
             "Mean fleet utility (the sum over the DBSs of each one's utility under its own intent), 95% intervals:", "",
             "| DBSs | " + " | ".join(LABELS[m] for m in METHODS) + " |", "|---" * (len(METHODS) + 1) + "|"]
    lines += [f"| {n} | " + " | ".join(fmt_ci(nums["mean"][str(n)][m]) for m in METHODS) + " |" for n in ns]
    lines += ["", "Over the joint plan on the same worlds (paired, bootstrap over flights):", "",
              "| DBSs | " + " | ".join(f"{LABELS[m]} / joint" for m in METHODS[1:]) + " |",
              "|---" * len(METHODS) + "|"]
    lines += [f"| {n} | " + " | ".join(fmt_ci(nums["over_joint"][str(n)][m]) for m in METHODS[1:]) + " |" for n in ns]
    lines += ["", "Visits to a cluster another DBS had visited before in the flight, per flight (bootstrap over "
              "flights):", "", "| DBSs | " + " | ".join(LABELS[m] for m in METHODS) + " |",
              "|---" * (len(METHODS) + 1) + "|"]
    lines += [f"| {n} | " + " | ".join(fmt_ci(nums["twice"][str(n)][m], 2) for m in METHODS) + " |" for n in ns]
    lines += ["", "The twin over independent onboard PPO, and the twin's coordination (coordinated over not; planned "
              "over coordinated):", "",
              "| DBSs | twin / PPO delayed | twin / PPO | coordinated / not | planned / PPO delayed | planned / coordinated |",
              "|---|---|---|---|---|---|"]
    lines += [f"| {n} | {fmt_ci(nums['twin_over_ppo_delayed'][str(n)])} | {fmt_ci(nums['twin_over_ppo'][str(n)])} | "
              f"{fmt_ci(nums['coordination_gain'][str(n)])} | {fmt_ci(nums['planned_over_ppo_delayed'][str(n)])} | "
              f"{fmt_ci(nums['planned_over_twin'][str(n)])} |" for n in ns]
    lines += ["", "Aims (with 2-3 DBSs): the coordinated twin within 10% of the joint plan (its interval's lower end "
              "at 0.9 or above); ahead of independent onboard PPO (delayed sensing) by more than with one DBS:", ""]
    for k, a in nums["aims"].items():
        lines.append(f"- {k.split('/')[0]} DBSs, {LABELS[a['method']]}: {LABELS[a['method']]} / joint "
                     f"{fmt_ci(a['twin_over_joint'])}: "
                     f"{'met' if a['within_10pct_of_joint'] else 'not met'}; over PPO delayed "
                     f"{fmt_ci(a['twin_over_ppo_delayed'])} against {fmt_ci(a['alone'])} alone, difference "
                     f"{fmt_ci(a['gain_over_alone'])}: {'met' if a['ahead_of_ppo_more_than_alone'] else 'not met'}.")
    if nums.get("causes"):
        ns_c = sorted(nums["causes"], key=int)
        cols = list(CAUSES) + ["twin_planned"]
        lines += ["", f"Where the planned twin loses, cause by cause: the twin's planner flown again offline "
                  f"(`twin.fleet.fly_planned`, the plan made in full at every decision as the lockstep twin "
                  f"makes it) on the first {nums['cause_flights']} worlds of each seed's live flights, beside the "
                  f"live planned twin on the same worlds; the fleet's utility over the joint plan's, paired, "
                  f"bootstrap over the worlds. The twin's view: what the `backhaul` holds at each decision "
                  f"(its delay and reports) with the forecast of the pattern the twin learns from the historical "
                  f"flights; the inferred intents: `fit_intent` on each DBS's {nums.get('historical', 'historical')} "
                  f"historical flights as the twin encodes them. Live over offline: the live planned twin over the "
                  f"last offline column, what the live system costs beyond both.", "",
                  "| DBSs | " + " | ".join(CAUSE_LABELS.get(c, "twin, planned on inferred weights (live)")
                                         for c in cols) + " | live / offline |",
                  "|---" * (len(cols) + 2) + "|"]
        lines += [f"| {k} | " + " | ".join(fmt_ci(nums["causes"][k][c]) for c in cols)
                  + f" | {fmt_ci(nums['causes'][k]['live_over_offline'])} |" for k in ns_c]
        lines += ["", "Inferred weights per DBS (the largest 1) against the true ones: "
                  + "; ".join(f"DBS {d}: {[round(x, 2) for x in w]} (true {[round(x, 2) for x in t]})"
                              for d, (w, t) in enumerate(zip(nums["inferred_weights"], nums["true_weights"]))) + "."]
    lines += ["", f"Decisions (twin, onboard) per fleet size and method: {json.dumps(nums['decisions'])}. "
              f"Every flight: `{NAME}/flights.csv`.", ""]
    return "\n".join(lines)


def draw(d: Path) -> Path:
    """Mean utility per DBS of the fleet vs fleet size, per method; visits to a served cluster."""
    nums = json.loads((d / "numbers.json").read_text())
    ns = nums["sizes"]
    pl = plt()
    fig, axes = pl.subplots(1, 2, figsize=(11.0, 4.8), layout="constrained")
    panels = (("mean", np.array(ns, float), "mean fleet utility per DBS", "Utility of a fleet over shared users"),
              ("twice", np.ones(len(ns)), "visits to a cluster already served, per flight",
               "Serving where another DBS has been"))
    for ax, (key, per, ylabel, title) in zip(axes, panels):
        for i, m in enumerate(METHODS):
            if m not in nums[key][str(ns[0])]:  # a run from before the method existed
                continue
            v = np.array([nums[key][str(n)][m] for n in ns]) / per[:, None]
            errorbar_ci(ax, ns, v, STYLE_OF[m], dx=(i - (len(METHODS) - 1) / 2) * 0.06, label=LABELS[m])
        ax.set_xticks(ns)
        ax.set_xlabel("DBSs in the fleet")
        ax.set_ylabel(ylabel)
        ax.set_title(title)
    legend_below(fig, axes, ncol=3, note=f"{len(nums['seeds'])} seed(s), {nums['flights']} live flights per "
                 "point; 95% intervals (t over seeds with 3 or more, else over flights; bootstrap for the visits).")
    return save(fig, d / "fleet.png")
