"""Benchmarks of the learning package on this machine, side by side in one run: this tree, and
with --baseline REV the same measurements of REV's code, with their ratios.

1. Encoded env steps/s: :class:`learning.vec_env.VecEnv` with N = 1024 episodes on a
   256-world pool with autoreset, a uniformly random allowed action per step (drawn in numpy,
   not timed), at C = 5 and C = 10 clusters (``scenarios/clusters10.toml`` and its 5-cluster
   variant): "cold" is the first 10 steps on a fresh pool, "steady" 40 steps after 20 more;
   "flight only" is the same flights without the encoding (targets, mask, step).
2. Training steps/s: environment steps consumed per second of ``train_epoch`` of PPO and of
   GAIL (``scenarios/paper.toml``, default configurations, 2000 planner demonstrations), over
   ``--train-epochs`` epochs after a first one; with ``--choices`` also PPO's at 80, 200, 400
   and 1000 envs and with 2 torch threads.
3. Wall time to 0.90 x and 0.93 x the exact planner's mean utility on 200 held-out worlds, for
   PPO and GAIL (default configurations; GAIL on 2000 planner demonstrations) on
   ``paper.toml`` and on the 7-cluster variant of ``clusters10.toml``, evaluated every
   ``--eval-every`` epochs, capped at ``--minutes``: from the trainer's construction on (its
   world pool and, for GAIL, the demonstrations included; "setup" is that part).
4. With ``--baseline REV``: REV is checked out into a git worktree under /tmp and this same
   script measures it in a subprocess (``--root``), after this tree's measurements.

    OMP_NUM_THREADS=1 .venv/bin/python bench/bench_learning.py [--baseline REV] [--skip-goal]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parents[1]


def _root_from_argv(argv) -> Path:
    """The tree whose code is measured (``--root``, default this one), found before any import."""
    for i, a in enumerate(argv):
        if a == "--root" and i + 1 < len(argv):
            return Path(argv[i + 1]).resolve()
        if a.startswith("--root="):
            return Path(a.split("=", 1)[1]).resolve()
    return HERE


ROOT = _root_from_argv(sys.argv[1:])
sys.path.insert(0, str(ROOT))

from physical import scenario as scn  # noqa: E402
from learning.vec_env import VecEnv, WorldPool, train_seeds  # noqa: E402

try:
    from bridge.cliargs import Parser, first_paragraph, positive_float, positive_int  # noqa: E402
except ImportError:  # a baseline from before the shared conventions
    Parser, positive_int, positive_float = argparse.ArgumentParser, int, float

    def first_paragraph(doc):
        return " ".join(line.strip() for line in (doc or "").strip().split("\n\n")[0].splitlines())

SCENARIOS = HERE / "scenarios"  # the scenarios are always this tree's: the same worlds on both sides
GOALS = (0.90, 0.93)


def scenario(name: str, role: str = "physical"):
    """``paper`` (paper.toml) or a cluster count (that variant of clusters10.toml)."""
    if name == "paper":
        return scn.load(SCENARIOS / "paper.toml", role=role)
    return scn.cluster_variant(scn.load(SCENARIOS / "clusters10.toml", role=role), int(name))


def _random_actions(rng, mask):
    return np.where(mask, rng.random(mask.shape), -1.0).argmax(axis=1)


def bench_env(sc, n_envs: int = 1024, pool_worlds: int = 256) -> dict:
    """Encoded env steps/s on a fresh pool: the first 10 steps (cold), then 40 after 20 more (steady)."""
    pool = WorldPool(sc, train_seeds(sc, pool_worlds), weights=sc.intent.weights)
    env = VecEnv(pool, n_envs, seed=0)
    _, mask = env.reset()
    rng = np.random.default_rng(0)
    spent = {"cold": 0.0, "steady": 0.0}
    counted = {"cold": 10, "steady": 40}
    for i in range(70):
        a = _random_actions(rng, mask)
        t0 = time.perf_counter()
        _, mask, _, _, _ = env.step(a)
        dt = time.perf_counter() - t0
        if i < 10:
            spent["cold"] += dt
        elif i >= 30:
            spent["steady"] += dt
    return {k: n_envs * counted[k] / spent[k] for k in spent}


def bench_flight(sc, n_envs: int = 1024, pool_worlds: int = 256, iters: int = 40) -> float:
    """The same random flights without the observation encoding: targets, mask, step."""
    from physical.core import State, action_mask, evaluate_targets, step

    pool = WorldPool(sc, train_seeds(sc, pool_worlds), weights=sc.intent.weights)
    rng = np.random.default_rng(0)
    C = pool.n_clusters
    state = State.start(rng.integers(0, len(pool), n_envs), C)
    spent = 0.0
    for i in range(iters + 2):
        t0 = time.perf_counter()
        tg = evaluate_targets(pool.truth, state)
        mask = action_mask(tg)
        t1 = time.perf_counter()
        a = _random_actions(rng, mask)
        t2 = time.perf_counter()
        state, _, _ = step(pool.truth, state, a, tg)
        if state.done.any():  # autoreset, as VecEnv does
            idx = np.flatnonzero(state.done)
            state.put(idx, State.start(rng.integers(0, len(pool), len(idx)), C))
        if i >= 2:
            spent += (t1 - t0) + (time.perf_counter() - t2)
    return n_envs * iters / spent


def bench_array_libs() -> dict:
    """The hot operations of :func:`physical.core.hop` on leg tables (request rows gathered and
    counted, a table gather, a time-step index), in numpy and in torch (CPU), in microseconds per
    call at the sizes one encoded step makes: C = 5 (1000 and 5000 evaluations, 11 requests per
    cluster) and the third hops at C = 10 (30000 evaluations, 6 requests)."""
    import torch

    rng = np.random.default_rng(0)

    def per_call(f, n=300):
        for _ in range(10):
            f()
        t0 = time.perf_counter()
        for _ in range(n):
            f()
        return (time.perf_counter() - t0) / n * 1e6

    out = {}
    for n, M in ((1000, 11), (5000, 11), (30000, 6)):
        rows = 2560
        rt = rng.uniform(0, 3600, (rows, M))
        end, flat = rt + 900, rng.integers(0, rows, n)
        ta, tab, idx = rng.uniform(0, 3600, n), rng.random(rows * 60), rng.integers(0, rows * 60, n)
        tc = ta + 50

        def with_numpy():
            r, e = rt.take(flat, axis=0), end.take(flat, axis=0)
            return (np.count_nonzero((r <= tc[:, None]) & (e >= ta[:, None]), axis=1), tab.take(idx) * 2 + ta,
                    np.clip(np.floor((ta + 1800) / 30).astype(np.int64), 0, 180))

        Rt, En, Fl, Ta, Tc, Tab, Ix = (torch.from_numpy(x) for x in (rt, end, flat, ta, tc, tab, idx))

        def with_torch():
            r, e = Rt.index_select(0, Fl), En.index_select(0, Fl)
            return (((r <= Tc[:, None]) & (e >= Ta[:, None])).sum(1), Tab.take(Ix) * 2 + Ta,
                    torch.clamp(torch.floor((Ta + 1800) / 30).long(), 0, 180))

        out[f"ops_numpy_n{n}"], out[f"ops_torch_n{n}"] = per_call(with_numpy), per_call(with_torch)
    return out


def _demos(sc, n: int):
    from learning.experts import expert_demos

    return expert_demos(sc, n=n)


def _trainer(algo: str, name: str, demos=None, seed: int = 0, **ppo_kw):
    from learning.gail import GAILConfig, GailTrainer
    from learning.ppo import PPOConfig, PPOTrainer

    cfg = PPOConfig(**ppo_kw)
    if algo == "ppo":
        return PPOTrainer(scenario(name), cfg, seed=seed)
    tr = GailTrainer(scenario(name, role="twin"), GAILConfig(ppo=cfg), seed=seed)
    tr.add_demonstrations(demos if demos is not None else _demos(scenario(name), 2000))
    return tr


def bench_training(algo: str, epochs: int, demos=None, **ppo_kw) -> float:
    """Environment steps per second of ``train_epoch`` (epochs 2 .. epochs + 1)."""
    tr = _trainer(algo, "paper", demos, **ppo_kw)
    tr.train_epoch()
    t0 = time.perf_counter()
    for _ in range(epochs):
        tr.train_epoch()
    return epochs * tr.n_steps * tr.env.n_envs / (time.perf_counter() - t0)


def bench_goal(algo: str, name: str, minutes: float, eval_every: int) -> dict:
    """Wall time from the trainer's construction to each goal (x the planner, held out)."""
    import torch

    from learning.evaluate import eval_pool, evaluate_act, evaluate_baseline

    torch.set_num_threads(1)
    sc = scenario(name)
    pool = eval_pool(sc, 200)
    planner = float(evaluate_baseline("planner", pool).mean())
    t0 = time.perf_counter()
    tr = _trainer(algo, name)
    out = {"planner": planner, "setup_s": time.perf_counter() - t0, "best": 0.0, "epochs": 0}
    while time.perf_counter() - t0 < minutes * 60 and len([g for g in GOALS if f"t{g}" not in out]):
        tr.train_epoch()
        out["epochs"] = tr.epoch
        if tr.epoch % eval_every:
            continue
        ratio = float(evaluate_act(tr.policy_act, pool).mean()) / planner
        wall = time.perf_counter() - t0
        out["best"] = max(out["best"], ratio)
        print(f"    {algo} {name} epoch {tr.epoch}: {ratio:.3f} x planner at {wall:.0f} s", file=sys.stderr, flush=True)
        for g in GOALS:
            if ratio >= g and f"t{g}" not in out:
                out[f"t{g}"], out[f"epoch{g}"] = wall, tr.epoch
    return out


def measure(args) -> dict:
    import torch

    torch.set_num_threads(1)
    res: dict = {"root": str(ROOT)}
    for C in (5, 10):
        sc = scenario(str(C))
        e = bench_env(sc)
        res[f"env_cold_C{C}"], res[f"env_steady_C{C}"] = e["cold"], e["steady"]
        res[f"flight_C{C}"] = bench_flight(sc)
        print(f"  env C = {C}: {e['steady']:.0f} steps/s steady, {e['cold']:.0f} cold, "
              f"{res[f'flight_C{C}']:.0f} flight only", file=sys.stderr, flush=True)
    if not args.skip_train:
        demos = _demos(scenario("paper"), 2000)
        res["train_ppo"] = bench_training("ppo", args.train_epochs)
        res["train_gail"] = bench_training("gail", args.train_epochs, demos)
        print(f"  training: PPO {res['train_ppo']:.0f}, GAIL {res['train_gail']:.0f} steps/s", file=sys.stderr,
              flush=True)
        if args.choices:
            res.update(bench_array_libs())
            for n_envs in (80, 200, 400, 1000):
                res[f"train_ppo_envs{n_envs}"] = bench_training("ppo", args.train_epochs, n_envs=n_envs)
            res["train_ppo_threads2"] = bench_training("ppo", args.train_epochs, torch_threads=2)
            torch.set_num_threads(1)
    if not args.skip_goal:
        for name in ("paper", "7"):
            for algo in ("ppo", "gail"):
                res[f"goal_{algo}_{name}"] = bench_goal(algo, name, args.minutes, args.eval_every)
    return res


def _worktree(rev: str) -> tuple[Path, Path]:
    tmp = Path(tempfile.mkdtemp(prefix="dronetwin-bench-"))
    tree = tmp / "tree"
    subprocess.run(["git", "-C", str(HERE), "worktree", "add", "--detach", str(tree), rev], check=True,
                   stdout=subprocess.DEVNULL)
    return tmp, tree


def measure_baseline(rev: str, argv: list[str]) -> dict:
    tmp, tree = _worktree(rev)
    try:
        out = tmp / "result.json"
        cmd = [sys.executable, str(Path(__file__).resolve()), "--root", str(tree), "--json", str(out), *argv]
        subprocess.run(cmd, check=True, env={**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")})
        return json.loads(out.read_text())
    finally:
        subprocess.run(["git", "-C", str(HERE), "worktree", "remove", "--force", str(tree)], check=False)
        subprocess.run(["rm", "-rf", str(tmp)], check=False)


def _fmt(v, unit):
    if v is None:
        return "-"
    if unit == "us":
        return f"{v:.0f} us"
    return f"{v:.0f} s" if unit == "s" else f"{v:,.0f}"


def report(cur: dict, base: dict | None, rev: str | None) -> None:
    head = f"{'':44s} {'this tree':>12s}"
    if base is not None:
        head += f" {rev[:12]:>12s} {'ratio':>7s}"
    print(head)

    def row(label, key, unit="", faster_is="higher", src=None):
        a = (src or (lambda d: d.get(key)))(cur)
        line = f"{label:44s} {_fmt(a, unit):>12s}"
        if base is not None:
            b = (src or (lambda d: d.get(key)))(base)
            ratio = "-" if a is None or b is None else f"{(a / b if faster_is == 'higher' else b / a):.2f}x"
            line += f" {_fmt(b, unit):>12s} {ratio:>7s}"
        print(line)

    for C in (5, 10):
        row(f"encoded env C = {C}, N = 1024 (steps/s), steady", f"env_steady_C{C}")
        row(f"encoded env C = {C}, N = 1024 (steps/s), cold", f"env_cold_C{C}")
        row(f"flight only C = {C}, N = 1024 (steps/s)", f"flight_C{C}")
    if "train_ppo" in cur:
        row("PPO training (env steps/s)", "train_ppo")
        row("GAIL training (env steps/s)", "train_gail")
    for k in sorted(x for x in cur if x.startswith("train_ppo_")):
        row(f"  PPO training, {k[len('train_ppo_'):]} (steps/s)", k)
    for k in sorted((x for x in cur if x.startswith("ops_")), key=lambda x: (int(x.rsplit("n", 1)[1]), x)):
        row(f"  hop's operations in {k.split('_')[1]}, {k.rsplit('n', 1)[1]} evaluations (us)", k, "us", "lower")
    for name in ("paper", "7"):
        for algo in ("ppo", "gail"):
            key = f"goal_{algo}_{name}"
            if key not in cur:
                continue
            label = f"{algo.upper()} on {'paper.toml' if name == 'paper' else '7 clusters'}"
            row(f"{label}: setup (pool{', demos' if algo == 'gail' else ''})", key, "s", "lower",
                lambda d, key=key: d.get(key, {}).get("setup_s"))
            for g in GOALS:
                row(f"{label}: wall to {g:.2f} x planner", key, "s", "lower",
                    lambda d, key=key, g=g: d.get(key, {}).get(f"t{g}"))
    for name in ("paper", "7"):
        for algo in ("ppo", "gail"):
            for src, d in (("this tree", cur), (rev, base)):
                if d is None or f"goal_{algo}_{name}" not in d:
                    continue
                g = d[f"goal_{algo}_{name}"]
                reached = ", ".join(f"{x:.2f} x at epoch {g[f'epoch{x}']}" for x in GOALS if f"t{x}" in g) or "none"
                print(f"  {algo} {name} ({src}): planner {g['planner']:.4f}; best {g['best']:.3f} x in "
                      f"{g['epochs']} epochs; reached {reached}")


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = Parser(description=first_paragraph(__doc__))
    ap.add_argument("--baseline", metavar="REV", help="also measure REV's code (a git worktree under /tmp)")
    ap.add_argument("--root", metavar="DIR", help="measure the code of this tree (what --baseline runs; default: this one)")
    ap.add_argument("--json", metavar="FILE", help="write the measurements as JSON to this file")
    ap.add_argument("--skip-train", action="store_true", help="skip the training-throughput measurements")
    ap.add_argument("--skip-goal", action="store_true", help="skip the wall-time-to-goal runs")
    ap.add_argument("--choices", action="store_true",
                    help="also PPO training throughput at 80, 200, 400, 1000 envs and with 2 torch threads")
    ap.add_argument("--train-epochs", type=positive_int, default=15, metavar="N",
                    help="epochs timed for training throughput, after a first one (default 15)")
    ap.add_argument("--minutes", type=positive_float, default=10.0, metavar="M",
                    help="cap of each wall-time-to-goal run, minutes (default 10)")
    ap.add_argument("--eval-every", type=positive_int, default=5, metavar="N",
                    help="epochs between held-out evaluations (default 5)")
    args = ap.parse_args(argv)
    print(f"measuring {ROOT} (load average {os.getloadavg()[0]:.2f})", file=sys.stderr, flush=True)
    cur = measure(args)
    if args.json:
        Path(args.json).write_text(json.dumps(cur))
    if args.root:  # a baseline run: the parent prints
        return 0
    base = None
    if args.baseline:
        passed = [a for a in argv if a not in ("--baseline", args.baseline) and not a.startswith("--baseline=")
                  and not a.startswith("--json") and a != args.json]
        base = measure_baseline(args.baseline, passed)
    print(f"load average at the end {os.getloadavg()[0]:.2f} (2 cores)")
    report(cur, base, args.baseline)
    return 0


if __name__ == "__main__":
    sys.exit(main())
