"""Fig. 1 (paper Fig. "Snapshot of trajectories"): every method's flight on one live
realisation (the first world of block 0), on the map of clusters shaded by intent weight.  The
map is kept beside the routes (``clusters.csv``), so the figure is drawn from its directory alone."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .common import (REFERENCE, STYLE, Context, evaluate_many, legend_below, plt, save, scenario_key, scenario_of,
                     write_csv)
from .harness import brute_force_plans
from .methods import ALL_METHODS, LABELS

NAME = "fig1_trajectory"
SIDESTEP_M = 170.0
"""Each method's route is drawn this much further to the side than the one before it, so that
routes which coincide stay visible."""


def run(ctx: Context) -> dict:
    from physical.scenario import load
    from physical.world import make_world

    seed = ctx.size.seeds[0]
    res = evaluate_many(ctx, [{"tag": "trajectory", "seed": seed, "flights": 1, "world_block": 0}], NAME)[0]
    methods = [m for m in ALL_METHODS if m in res]
    ws = res["brute_force"]["world_seeds"][0]
    paths = {m: [a - 1 for a in res[m]["summaries"][0]["nodes"] if a > 0] for m in methods if m != "brute_force"}
    paths["brute_force"] = brute_force_plans(ctx.base, [ws])[0]
    util = {m: float(res[m]["utilities"][0]) for m in methods}
    d = ctx.fig_dir(NAME)
    sc = load(ctx.base, role="physical")
    write_map(d, make_world(sc, ws), sc)
    write_csv(d / "trajectories.csv", ["method", "world_seed", "utility", "clusters_visited"],
              [(m, ws, util[m], " ".join(f"C{k + 1}" for k in paths[m])) for m in methods])
    nums = {"world_seed": ws, "utility": util, "paths": paths, "scenario": scenario_key(ctx.base)}
    lines = [f"## Fig. 1: trajectory snapshot (world seed {ws}, training seed {seed})", "",
             f"![trajectories]({NAME}/fig1_trajectory.png)", "", "| method | utility | clusters visited |",
             "|---|---|---|"]
    lines += [f"| {LABELS[m]} | {util[m]:.3f} | {' -> '.join(['O'] + [f'C{k + 1}' for k in paths[m]] + ['O'])} |"
              for m in methods]
    lines.append("")
    ctx.record(NAME, nums, "\n".join(lines))
    draw(d)
    return nums


def sideways(pts: np.ndarray, off: float) -> np.ndarray:
    """The polyline ``pts`` moved ``off`` to its left (mitred corners, the mitre capped at 1.5
    ``off``), so that parallel copies of one route do not lie on each other."""
    pts = np.asarray(pts, float)
    seg = np.diff(pts, axis=0)
    length = np.linalg.norm(seg, axis=1, keepdims=True)
    normal = np.c_[-seg[:, 1], seg[:, 0]] / np.where(length > 0, length, 1.0)
    out = []
    for i in range(len(pts)):
        ns = [normal[j] for j in (i - 1, i) if 0 <= j < len(normal) and np.any(normal[j])]
        if not ns:
            out.append(pts[i])
            continue
        v = np.sum(ns, axis=0)
        v = ns[0] if np.linalg.norm(v) < 1e-9 else v / np.linalg.norm(v)
        out.append(pts[i] + v * off / max(abs(float(np.dot(v, ns[0]))), 1 / 1.5))
    return np.array(out)


class Undrawable(Exception):
    """The kept data do not hold what the figure needs (the reason is the message)."""


def write_map(d: Path, world, sc) -> Path:
    """The map of the flown world (``clusters.csv``: centre, weight, users requesting), which
    the figure is drawn on; ``sc``: its physical-role scenario (the weights)."""
    w = np.asarray(sc.intent.weights, float)
    path = d / "clusters.csv"
    write_csv(path, ["cluster", "x_m", "y_m", "weight", "requesting"],
              [(f"C{k + 1}", float(x), float(y), float(w[k]), int(n))
               for k, ((x, y), n) in enumerate(zip(world.centers, world.requesting()))])
    return path


def flown_map(d: Path, nums: dict) -> Path:
    """``clusters.csv``, made for a run that kept none (older runs): the world of the run's seed
    made again from the scenario, kept only if it is the world that was flown (brute force's
    plan and utility on it equal the run's); else :class:`Undrawable`."""
    from physical.core import Batch
    from physical.planner import solve
    from physical.scenario import load
    from physical.world import View, make_world

    path = d / "clusters.csv"
    if path.is_file():
        return path
    ws = int(nums["world_seed"])
    sc = load(scenario_of(nums), role="physical")
    world = make_world(sc, ws)
    plan = solve(Batch.stack([View.truth(world)]), np.asarray(sc.intent.weights, float))
    kept = nums["paths"]["brute_force"], nums["utility"]["brute_force"]
    if list(plan.sequence) != list(kept[0]) or not np.isclose(plan.utility, kept[1], rtol=1e-9, atol=0):
        def route(p):
            return " ".join(f"C{k + 1}" for k in p)

        raise Undrawable(f"{d}: no clusters.csv, and world {ws} made by this code is not the one flown (brute force "
                         f"there: {route(plan.sequence)}, utility {plan.utility:.6f}; in the run: {route(kept[0])}, "
                         f"{kept[1]:.6f}): the world generator changed since the run")
    return write_map(d, world, sc)


def draw(d: Path, size=None) -> Path:
    """The map and the routes, from ``numbers.json`` (world seed, each method's clusters and
    utility) and ``clusters.csv`` (the map of that world; see :func:`flown_map`)."""
    from physical.scenario import load

    from .common import read_csv

    nums = json.loads((d / "numbers.json").read_text())
    ws, util, paths = nums["world_seed"], nums["utility"], nums["paths"]
    methods = [m for m in ALL_METHODS if m in paths]
    sc = load(scenario_of(nums), role="physical")
    rows = read_csv(flown_map(d, nums))
    centers = np.array([(float(r["x_m"]), float(r["y_m"])) for r in rows])
    w = np.array([float(r["weight"]) for r in rows])
    n = [int(r["requesting"]) for r in rows]
    o = np.asarray(sc.area.origin_m, float)
    p = plt()
    fig, ax = p.subplots(figsize=(6.4, 7.6), layout="constrained")
    cmap = p.get_cmap("Greys")
    for k, (x, y) in enumerate(centers):
        ax.add_patch(p.Circle((x, y), sc.clusters.radius_m * 2, color=cmap(0.12 + 0.4 * w[k] / w.max()), alpha=0.9,
                              zorder=1))
        ax.annotate(f"C{k + 1}\nw={w[k]:g}\nn={n[k]}", (x, y), ha="center", va="center",
                    fontsize=7, zorder=5)
    ax.plot(*o, marker="*", ms=12, color=REFERENCE, zorder=4)
    ax.annotate("O", o, xytext=(6, 6), textcoords="offset points", fontsize=8)
    for i, m in enumerate(methods):
        pts = sideways(np.array([o] + [centers[k] for k in paths[m]] + [o]), (i - len(methods) // 2) * SIDESTEP_M)
        ax.plot(pts[:, 0], pts[:, 1], lw=1.6, ms=4.5, alpha=0.9, zorder=3, label=f"{STYLE[m].label} (G = {util[m]:.2f})",
                **STYLE[m].kw())
    margin = (len(methods) // 2 + 2) * SIDESTEP_M  # the routes from the corner, moved sideways, stay in view
    ax.set_xlim(-margin, sc.area.size_m)
    ax.set_ylim(-margin, sc.area.size_m)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"Trajectories on world seed {ws}\n(circles: 2 x cluster radius; shade: weight w; "
                 "n: users requesting)", fontsize=9)
    same = [[m for m in methods if paths[m] == paths[a]] for a in methods]
    same = [g for i, g in enumerate(same) if len(g) > 1 and g[0] == methods[i]]
    note = ("Each route is drawn from the origin O through the centres of the clusters it served and back, "
            f"moved sideways by a multiple of {SIDESTEP_M:g} m per method so that routes that coincide stay "
            "visible; one flight, no interval."
            + "".join(f" {', '.join(LABELS[m] for m in g[:-1])} and {LABELS[g[-1]]} flew the same route." for g in same))
    legend_below(fig, ax, note=note, ncol=2)
    return save(fig, d / "fig1_trajectory.png")
