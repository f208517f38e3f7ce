"""Fig. 1 (paper Fig. "Snapshot of trajectories"): every method's flight on one live
realisation (the first world of block 0), on the map of clusters coloured by intent weight."""

from __future__ import annotations

import numpy as np

from .common import PAPER, Context, evaluate_methods, plt, write_csv
from .harness import LABELS, METHODS, brute_force_plans

NAME = "fig1_trajectory"


def run(ctx: Context) -> dict:
    from physical.scenario import load
    from physical.world import make_world

    seed = ctx.size.seeds[0]
    res = evaluate_methods(ctx, "trajectory", seed, 1, world_block=0)
    sc = load(PAPER, role="physical")
    ws = res["ppo"]["world_seeds"][0]
    world = make_world(sc, ws)
    paths = {m: [a - 1 for a in res[m]["summaries"][0]["nodes"] if a > 0] for m in METHODS if m != "brute_force"}
    paths["brute_force"] = brute_force_plans(PAPER, [ws])[0]
    util = {m: float(res[m]["utilities"][0]) for m in METHODS}
    d = ctx.fig_dir(NAME)
    write_csv(d / "trajectories.csv", ["method", "world_seed", "utility", "clusters_visited"],
              [(m, ws, util[m], " ".join(f"C{k + 1}" for k in paths[m])) for m in METHODS])
    w = np.asarray(sc.intent.weights, float)
    p = plt()
    fig, ax = p.subplots(figsize=(6, 7.2))
    cmap = p.get_cmap("Purples")
    for k, (x, y) in enumerate(world.centers):
        ax.add_patch(p.Circle((x, y), sc.clusters.radius_m * 2, color=cmap(0.25 + 0.75 * w[k] / w.max()), alpha=0.9))
        ax.annotate(f"C{k + 1}\nw={w[k]:g}\nn={int(world.requesting()[k])}", (x, y), ha="center", va="center",
                    fontsize=7)
    o = world.origin
    ax.plot(*o, "ks", ms=8)
    for i, m in enumerate(METHODS):
        pts = np.array([o] + [world.centers[k] for k in paths[m]] + [o])
        off = (i - 2) * 120.0
        ax.plot(pts[:, 0] + off, pts[:, 1] + off, "-o", ms=3, lw=1.5, label=f"{LABELS[m]} (G={util[m]:.2f})")
    ax.set_xlim(0, sc.area.size_m)
    ax.set_ylim(0, sc.area.size_m)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"Trajectories on world seed {ws} (circles: 2 x cluster radius, shade: weight)")
    ax.title.set_fontsize(9)
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=2)
    fig.tight_layout()
    fig.savefig(d / "fig1_trajectory.png", dpi=120)
    p.close(fig)
    nums = {"world_seed": ws, "utility": util, "paths": paths}
    lines = [f"## Fig. 1: trajectory snapshot (world seed {ws}, training seed {seed})", "",
             f"![trajectories]({NAME}/fig1_trajectory.png)", "", "| method | utility | clusters visited |",
             "|---|---|---|"]
    lines += [f"| {LABELS[m]} | {util[m]:.3f} | {' -> '.join(['O'] + [f'C{k + 1}' for k in paths[m]] + ['O'])} |"
              for m in METHODS]
    lines.append("")
    ctx.record(NAME, nums, "\n".join(lines))
    return nums
