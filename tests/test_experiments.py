"""The experiments: harness pieces, bad input, and the quick run of every figure end to end, in
three parts that run beside one another (live flights over zenoh on loopback; about a minute each)."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import time
import sys
from pathlib import Path

import numpy as np
import pytest

from experiments.harness import write_scenario
from experiments.methods import sensing_tables
from experiments.stats import epochs_to_converge, fmt_pct, seed_ci
from experiments.report import _ci

ROOT = Path(__file__).resolve().parent.parent
FIGS = ["fig1_trajectory", "fig2_shift", "fig2b_intent_shift", "fig3_cdf", "fig4_convergence", "fig5_clusters", "fig6_reliability",
        "fig7_scalability", "fig8_links", "regime", "fleet"]


def test_written_scenario_extends_the_base_and_sets_the_links(tmp_path):
    from physical.scenario import load

    base = load(ROOT / "scenarios" / "paper.toml")
    tables = sensing_tables(base, "ppo_erroneous")
    tables["links.air"] = {"loss": 0.5}
    tables["live"] = {"world_seed_offset": 3_100_000}
    ev = [{"kind": "request_shift", "t_s": 600.0, "clusters": [0, 1], "peak_shift_s": 1200.0}]
    p = write_scenario(tmp_path / "s.toml", ROOT / "scenarios" / "paper.toml", tables, ev)
    sc = load(p)
    assert sc.raw_links["sensing"]["delay"] == 0.0
    assert sc.raw_links["sensing"]["noise"] == {"wind_u": 3.0, "wind_v": 3.0, "request_times": 600.0}
    assert sc.raw_links["air"]["loss"] == 0.5 and sc.raw_links["backhaul"]["delay"] == 2.0  # base kept
    assert sc.live.world_seed_offset == 3_100_000 and len(sc.events) == 1
    assert list(sc.intent.weights) == list(base.intent.weights)
    assert load(p, role="twin").intent is None
    assert sensing_tables(base, "ppo_delayed")["links.sensing"]["delay"] == base.sensing_delay_s
    # the paper's PPO decides on the truth (a perfect link, and the world itself onboard); a PPO on a
    # perfect current link decides on what that link delivers; PPO delayed keeps the scenario's own
    # contact windows
    perfect = {"delay": 0.0, "contact_period": 0.0, "contact_window": 0.0}
    assert sensing_tables(base, "ppo") == {"links.sensing": perfect, "live": {"onboard_view": "truth"}}
    assert sensing_tables(base, "ppo_current") == {"links.sensing": perfect}
    assert load(write_scenario(tmp_path / "t.toml", ROOT / "scenarios" / "paper.toml",
                               sensing_tables(base, "ppo"))).live.onboard_view == "truth"
    assert load(p).live.onboard_view == "sensing"
    dt = load(ROOT / "scenarios" / "paper_dt.toml")
    assert "contact_period" not in sensing_tables(dt, "ppo_delayed")["links.sensing"]
    q = write_scenario(tmp_path / "d.toml", ROOT / "scenarios" / "paper_dt.toml", sensing_tables(dt, "ppo_delayed"))
    assert load(q).raw_links["sensing"]["contact_period"] == 900.0


def test_live_results_are_kept_and_reused_only_for_the_same_request(tmp_path, monkeypatch):
    from experiments import harness

    calls = []
    real = harness._run_method

    def counted(*a):
        calls.append(a[0])
        return real(*a)

    monkeypatch.setattr(harness, "_run_method", counted)
    d = tmp_path / "bf"
    r1 = harness.run_method("brute_force", ROOT / "scenarios" / "paper.toml", d, 2)
    (d / "marker").write_text("x")
    r2 = harness.run_method("brute_force", ROOT / "scenarios" / "paper.toml", d, 2)  # same request: read back, not flown
    assert calls == ["brute_force"] and (d / "marker").exists()
    np.testing.assert_array_equal(r1["utilities"], r2["utilities"])
    assert r2["world_seeds"] == list(r1["world_seeds"])
    r3 = harness.run_method("brute_force", ROOT / "scenarios" / "paper.toml", d, 3)  # another request: the directory is flown afresh
    assert calls == ["brute_force", "brute_force"] and not (d / "marker").exists() and len(r3["utilities"]) == 3
    (d / "result.json").write_text('{"request": ')  # torn by a crash: flown again
    harness.run_method("brute_force", ROOT / "scenarios" / "paper.toml", d, 3)
    assert len(calls) == 3 and json.loads((d / "result.json").read_text())["request"]["flights"] == 3


def test_models_are_kept_and_reused_only_for_the_same_request(tmp_path, monkeypatch):
    """A cached PPO model is used again only if it was trained with the same settings (here:
    another evaluation step retrains), and ``--reuse`` copies only a model of the same request."""
    import dataclasses

    from experiments import common
    from experiments.training import TrainSpec

    calls = []

    def fake_train(algo, scenario, out, seed, spec, progress="", perception="truth", dbs=0):
        calls.append(spec.eval_every)
        out.mkdir(parents=True, exist_ok=True)
        return {"policy": str(out / "policy.pt"), "curve": [(0, 0.1), (spec.epochs, 0.2)]}

    monkeypatch.setattr(common, "train", fake_train)
    spec = TrainSpec(epochs=4, eval_every=2)
    a = common.Context(common.SIZES["quick"], tmp_path / "a")
    a.ppo(0, spec=spec)
    a.ppo(0, spec=spec)
    assert calls == [2]
    a.ppo(0, spec=dataclasses.replace(spec, eval_every=1))  # another request: trained afresh
    assert calls == [2, 1]
    b = common.Context(common.SIZES["quick"], tmp_path / "b", reuse=tmp_path / "a")
    r = b.ppo(0, spec=dataclasses.replace(spec, eval_every=1))  # same request in the other run: copied
    assert calls == [2, 1] and r["policy"] == str(tmp_path / "b" / "models" / "ppo_paper_truth_s0" / "policy.pt")
    b.ppo(0, spec=spec)  # not the request of the model there: trained
    assert calls == [2, 1, 2]


def test_methods_narrow_what_a_run_flies_and_brute_force_stays(tmp_path):
    from experiments import common
    from experiments.methods import ALL_METHODS, PAPER_METHODS

    assert common.Context(common.SIZES["quick"], tmp_path / "a").chosen(ALL_METHODS) == ALL_METHODS
    ctx = common.Context(common.SIZES["quick"], tmp_path / "b", methods=("proposed", "ppo"))
    assert ctx.chosen(ALL_METHODS) == ("brute_force", "ppo", "proposed")
    assert common.Context(common.SIZES["quick"], tmp_path / "c", methods=PAPER_METHODS).chosen(ALL_METHODS) == \
        PAPER_METHODS


def test_the_paper_s_perception_baselines_fly_the_full_knowledge_ppo_unchanged(tmp_path, monkeypatch):
    """The paper's PPO with delayed / erroneous perception is the PPO trained on the truth, the
    same policy file, deciding on the sensing link's delayed / noisy view; the proposed
    method's fallback is that policy too; ours beside them fly PPOs trained on their own view;
    each method's onboard view is the one it names."""
    from experiments import common, harness, methods
    from physical.scenario import load

    trained, flown = [], {}

    def fake_train(algo, scenario, out, seed, spec, progress="", perception="truth", dbs=0):
        trained.append(perception)
        out.mkdir(parents=True, exist_ok=True)
        return {"policy": str(out / "policy.pt"), "curve": [(0, 0.1)]}

    def fake_live(scenario, out_dir, flights, onboard=None, twin=None, historical=0, **kw):
        sc = load(scenario)
        flown[Path(out_dir).name] = {"onboard": onboard, "view": sc.live.onboard_view,
                                     "sensing": sc.raw_links.get("sensing", {}), "twin": twin}
        summaries = [{"utility": 0.1, "world_seed": 7, "twin": 0, "onboard": 1}]
        return harness.LiveResult(summaries, 0.0)

    monkeypatch.setattr(common, "train", fake_train)
    monkeypatch.setattr(harness, "run_live", fake_live)
    monkeypatch.setattr(common.Context, "twin", lambda self, seed, **kw: {"ckpt_dir": str(tmp_path / "ck"), "epochs": 1})
    ctx = common.Context(common.SIZES["quick"], tmp_path / "run")
    live = [m for m in methods.ALL_METHODS if m != "brute_force"]
    common.evaluate_methods(ctx, "t", 0, 1, methods=live)
    assert sorted(trained) == ["delayed", "erroneous", "live", "truth"]  # one PPO per view, each trained once
    model = {v: str(ctx.models / f"ppo_paper_{v}_s0" / "policy.pt") for v in trained}
    sc = load(ROOT / "scenarios" / "paper.toml")
    for m in ("ppo", "ppo_delayed", "ppo_erroneous", "proposed", "proposed_planned"):
        assert flown[m]["onboard"] == model["truth"], m  # the full-knowledge PPO's file, unchanged
    assert flown["ppo_current"]["onboard"] == model["live"]
    assert flown["ppo_delayed_own"]["onboard"] == model["delayed"]
    assert flown["ppo_erroneous_own"]["onboard"] == model["erroneous"]
    assert {m for m, f in flown.items() if f["view"] == "truth"} == {"ppo"}
    for m in ("ppo_delayed", "ppo_delayed_own", "proposed", "proposed_planned"):
        assert flown[m]["sensing"]["delay"] == sc.sensing_delay_s and "noise" not in flown[m]["sensing"], m
    for m in ("ppo_erroneous", "ppo_erroneous_own"):
        assert flown[m]["sensing"]["delay"] == 0.0 and flown[m]["sensing"]["noise"]["wind_u"] == 3.0, m
    assert flown["ppo_current"]["sensing"] == {"delay": 0.0, "contact_period": 0.0, "contact_window": 0.0}
    assert flown["proposed"]["twin"].policy == "gail" and flown["proposed_planned"]["twin"].policy == "planned"
    assert all(flown[m]["twin"] is None for m in live if not methods.METHODS[m].twin)


def test_shift_curves_branch_from_one_checkpoint_found_and_kept(tmp_path):
    """Fig. 2's curves of one learner go on from one checkpoint at the change; the detecting
    twin still finds the intent change there (its checkpoint knows which demonstrations were
    tested); a second run reads the curves back, and another post-change length trains only
    the part after the change."""
    import dataclasses

    from experiments import common, fig_shift, output

    sz = dataclasses.replace(common.SIZES["quick"], seeds=(0,), shift_pre=2, shift_post=2, shift_demos=60, eval_seeds=20)
    ctx = common.Context(sz, tmp_path / "run")
    found = []
    curves = {a: fig_shift.curve(a, 0, ctx, "intent", found) for a in ("ppo", "proposed", "proposed_detect")}
    assert [e for e, _ in curves["ppo"]] == list(range(5))
    assert curves["proposed"][:2] == curves["proposed_detect"][:2] == fig_shift.before_change("gail", 0, ctx)["curve"]
    assert curves["ppo"][:2] == fig_shift.before_change("ppo", 0, ctx)["curve"]
    assert len(found) == 1 and found[0]["epoch"] == 2 and found[0]["regime_start"] == 60 and found[0]["p"] < 0.001
    # the same numbers as one trainer trained straight through the change
    from learning.evaluate import eval_pool, evaluate_act
    from learning.experts import expert_demos

    before, after, _ = fig_shift.scenarios(ctx, "intent")
    for algo in curves:
        tr, sight = fig_shift._trainer(algo, 0, ctx)
        if algo != "ppo":
            tr.add_demonstrations(expert_demos(before, n=60))
        straight = []
        for e in range(5):
            if e == 2:
                fig_shift.change(tr, sight, algo, "intent", ctx)
            straight.append((e, float(evaluate_act(tr.policy_act, eval_pool(before if e < 2 else after, 20)).mean())))
            if e < 4:
                tr.train_epoch()
        assert straight == curves[algo], algo
    work = output.WORK["done"]
    again = common.Context(sz, tmp_path / "run")
    refound = []
    assert fig_shift.curve("proposed_detect", 0, again, "intent", refound) == curves["proposed_detect"]
    assert refound == found and output.WORK["done"] == work  # read back
    longer = common.Context(dataclasses.replace(sz, shift_post=3), tmp_path / "run")
    c = fig_shift.curve("ppo", 0, longer, "intent")
    assert len(c) == 6 and c[:2] == curves["ppo"][:2] and output.WORK["done"] == work + 1  # the checkpoint was kept


def test_shift_in_the_dt_regime_trains_each_learner_on_its_view(tmp_path):
    """In the digital-twin set, Fig. 2's PPO (the paper's) trains and is scored on the truth,
    the PPO beside it on its onboard view (the sensing link's contact windows), and the twin on
    the backhaul plus the forecast of the
    pattern it learned from the demonstrations' flights; after the pattern moves, the twin has
    watched the new flights (its learned peaks moved with the scenario's) and its synthetic
    worlds follow; a curve branched at the change equals one trainer trained straight through."""
    import dataclasses

    from experiments import common, fig_shift
    from learning.evaluate import eval_pool, evaluate_act
    from physical.world import typical_peaks

    sz = dataclasses.replace(common.SIZES["quick"], seeds=(0,), shift_pre=2, shift_post=1, shift_demos=40, eval_seeds=16)
    ctx = common.Context(sz, tmp_path / "run", scenarios=common.SCENARIO_SETS["paper_dt"])
    before, after, _ = fig_shift.scenarios(ctx, "requests")
    assert fig_shift.algos_of("requests", ctx) == ("ppo", "ppo_delayed_own", "proposed", "proposed_detect")
    for algo in ("ppo", "ppo_delayed_own", "proposed"):
        c = fig_shift.curve(algo, 0, ctx, "requests")
        tr, sight = fig_shift._trainer(algo, 0, ctx)
        if algo == "ppo":
            assert tr.env.pool.perception.kind == "truth"  # the paper's PPO: full knowledge
        elif algo == "ppo_delayed_own":
            assert tr.env.pool.perception.contact_period_s == 900.0  # its onboard view
        else:
            pat = sight.twin.pattern
            assert pat is not None and np.allclose(pat.mu, typical_peaks(before), atol=200)
            assert tr.env.pool.perception.forecast == "world"
            tr.add_demonstrations(sight.demos(before))
        straight = []
        for e in range(4):
            if e == 2:
                fig_shift.change(tr, sight, algo, "requests", ctx)
            sc = before if e < 2 else after
            straight.append((e, float(evaluate_act(tr.policy_act, eval_pool(sc, 16, sight.of(sc))).mean())))
            if e < 3:
                tr.train_epoch()
        assert straight == c, algo
        if algo == "proposed":  # cluster 0's rush hour came 20 min later, cluster 2's 20 min earlier
            moved = sight.twin.pattern.mu - typical_peaks(before)
            assert moved[0] > 600 and moved[2] < -600 and abs(moved[1]) < 200


def test_epochs_to_converge_and_intervals():
    # plateau (0.5 + 0.49 + 0.5) / 3, target 95% of it: crossed on the line from (5, 0.2) to (10, 0.5)
    target = 0.95 * (0.5 + 0.49 + 0.5) / 3
    assert math.isclose(epochs_to_converge([(0, 0.1), (5, 0.2), (10, 0.5), (15, 0.49), (20, 0.5)]),
                        5 + (target - 0.2) / 0.3 * 5)
    # a dip below 95% of the plateau after reaching it pushes convergence later: (10, 0.3) -> (15, 0.5)
    assert math.isclose(epochs_to_converge([(0, 0.1), (5, 0.5), (10, 0.3), (15, 0.5), (20, 0.5), (25, 0.5)]),
                        10 + (0.475 - 0.3) / 0.2 * 5)
    assert epochs_to_converge([(0, 0.5), (1, 0.5), (2, 0.5)]) == 0.0  # there from the start
    m, lo, hi = seed_ci([np.array([0.2, 0.4]), np.array([0.3]), np.array([0.5, 0.5])])
    assert math.isclose(m, np.mean([0.3, 0.3, 0.5])) and lo < m < hi  # three seeds: t across the seeds' means
    m, lo, hi = seed_ci([np.array([0.2, 0.4]), np.array([0.3])])  # fewer: t over the pooled flights
    assert math.isclose(m, 0.3) and lo < m < hi
    from experiments.stats import seed_ratio

    r = seed_ratio([np.array([2.0, 2.0]), np.array([3.0]), np.array([2.5])], [np.array([1.0, 1.0])] * 3)
    assert math.isclose(r[0], 2.5) and r[1] < 2.5 < r[2]  # per seed, then t
    assert seed_ratio([np.array([2.0, 4.0])], [np.array([1.0, 2.0])])[0] == 2.0  # one seed: paired bootstrap


def test_shift_metrics_split_the_area_into_its_lasting_gap():
    """Fig. 2's metrics on a known curve: R = 1 for 5 epochs, a fall to 0.5, back to a plateau of
    0.9 (planner 0.4 before, 0.2 after the change, so U = 0.2 R after it)."""
    from experiments.fig_shift import less_loss_text, loss_measurable, shift_metrics

    r_post = [0.5, 0.7, 0.9, 0.9, 0.9, 0.9, 0.9, 0.9]
    c = [(e, 0.4) for e in range(5)] + [(5 + i, 0.2 * r) for i, r in enumerate(r_post)]
    m = shift_metrics(c, 5, {"before": 0.4, "after": 0.2})
    assert m["r_pre"] == pytest.approx(1.0) and m["plateau_post"] == pytest.approx(0.9)
    assert m["drop"] == pytest.approx(0.5) and m["recover_epochs"] == 2  # 0.9 >= 0.95 * 0.9
    assert m["area_loss"] == pytest.approx(sum(1 - r for r in r_post))
    assert m["area_lasting"] == pytest.approx(0.1 * len(r_post))  # the plateau's gap, every post epoch
    nothing, some = (0.0, -0.1, 0.1), (1.0, 0.5, 1.5)
    assert not loss_measurable({"proposed": {"area_loss": nothing}, "ppo": {"area_loss": nothing}})
    assert loss_measurable({"proposed": {"area_loss": nothing}, "ppo": {"area_loss": some}})
    assert less_loss_text({"proposed": {"area_loss": nothing}, "ppo": {"area_loss": nothing},
                           "less_loss": -232.1}).startswith("not measurable")
    assert less_loss_text({"proposed": {"area_loss": (0.5, 0.2, 0.8)}, "ppo": {"area_loss": some},
                           "less_loss": 0.5}) == "50%"


def test_report_percentages():
    """The claims table's percentages: whole numbers, a sign only where asked and never on 0."""
    assert [fmt_pct(x) for x in (-0.004, 0.004, 0.126, -0.2)] == ["0%", "0%", "13%", "-20%"]
    assert [fmt_pct(x, sign=True) for x in (-0.004, 0.37, -0.2)] == ["0%", "+37%", "-20%"]
    assert fmt_pct(float("nan")) == "undefined"
    assert _ci((-0.001, -0.02, 0.011), pct=True) == "0% [-2, 1]"
    assert _ci((0.2, float("nan"), float("nan")), pct=True) == "20% (one value: no interval)"


@pytest.mark.parametrize("args", [["fig9"], ["all", "--size", "huge"], ["all", "--quick", "--size", "full"],
                                  ["fig3", "--clusters", "2"], ["fig5", "--quick", "--clusters", "4"],
                                  ["fig5", "--clusters", "2,x"], ["report", "--out", "/nonexistent/run"],
                                  ["fig1", "--quick", "--reuse", str(ROOT / "docs")],
                                  ["fig6", "--quick", "--methods", "ppo,bogus"]])
def test_bad_input_is_one_line_and_exit_2(args):
    p = subprocess.run([sys.executable, "-m", "experiments", *args], cwd=ROOT, capture_output=True, text=True)
    assert p.returncode == 2
    assert len(p.stderr.strip().splitlines()) == 1 and p.stderr.startswith("experiments: error:")


def test_wall_times_of_parallel_invocations_are_merged(tmp_path):
    """Two invocations on one run directory (``fig5 --clusters``) each re-read the file before
    writing their own figure's time, so neither loses the other's."""
    from experiments.__main__ import _update_walls

    f = tmp_path / "wall_times.json"
    _update_walls(f, lambda w: w.update({"fig5 (clusters 2)": 10.0}))
    f.write_text(f.read_text().replace("10.0", "10.0, \"fig5 (clusters 10)\": 30.0"))  # the other one, meanwhile
    walls = _update_walls(f, lambda w: w.setdefault("interrupted", {}).update({"fig3": 4.0}))
    assert walls == {"fig5 (clusters 2)": 10.0, "fig5 (clusters 10)": 30.0, "interrupted": {"fig3": 4.0}}
    assert json.loads(f.read_text()) == walls and not list(tmp_path.glob("*.tmp"))
    f.write_text('{"fig1": ')  # not JSON: started afresh, the old one kept aside
    assert _update_walls(f, lambda w: w.update({"fig1": 1.0})) == {"fig1": 1.0}
    assert (tmp_path / "wall_times.json.bad").read_text() == '{"fig1": '


@pytest.mark.parametrize("sig,code", [("SIGTERM", 143), ("SIGINT", 130)])
def test_a_signal_keeps_the_interrupted_time_and_the_same_command_goes_on(tmp_path, sig, code):
    """A run stopped by SIGTERM or SIGINT (here started with SIGINT ignored, as a shell's
    background job is) unwinds: its exit code, the time it spent on the figure kept as
    interrupted, what it finished kept for the next run, and its worker processes (the default
    executor's) gone with it."""
    import signal
    import threading

    out = tmp_path / "run"
    kept = out / "models" / "shift_requests_ppo_s0" / "meta.json"
    cmd = [sys.executable, "-m", "experiments", "fig2", "--quick", "--out", str(out), "--jobs", "2"]
    p = subprocess.Popen(cmd, cwd=ROOT, stderr=subprocess.PIPE, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    watchdog = threading.Timer(180, p.kill)  # a hung run fails the test instead of blocking it
    watchdog.start()
    try:
        seen = []
        for line in p.stderr:  # wait until the first curve is kept
            seen.append(line)
            if kept.is_file():
                break
        workers = [int(c) for t in Path(f"/proc/{p.pid}/task").iterdir()
                   for c in (t / "children").read_text().split()]
        assert len(workers) >= 2, workers  # the pool's (and its resource tracker)
        p.send_signal(getattr(signal, sig))
        rest = p.stderr.read()
        assert p.wait(timeout=60) == code, "".join(seen) + rest
    finally:
        watchdog.cancel()
        if p.poll() is None:  # a failed assertion or wait: do not leave the run behind
            p.kill()
            p.wait()
    assert f"fig2: Stopped {sig} after" in rest and f"stopped by {sig}; the same command goes on" in rest
    walls = json.loads((out / "wall_times.json").read_text())
    assert walls["interrupted"]["fig2"] > 0 and "fig2" not in walls
    assert kept.is_file()  # the next run reads it back
    time.sleep(1)
    assert not [w for w in workers if Path(f"/proc/{w}").exists() and "zombie" not in
                Path(f"/proc/{w}/status").read_text().lower()], "worker processes outlived the run"


def _rows(path: Path) -> list[dict]:
    with open(path) as fh:
        return list(csv.DictReader(fh))


QUICK_PARTS = {"sweeps": ["fig5", "regime"], "headline": ["fig3", "fig1", "fig4"], "faults": ["fig2", "fig6", "fig8"]}
"""The quick run of every figure, in three parts that run beside one another (each trains the
models it needs in its own run directory)."""


QUICK_ENV = {**__import__("os").environ, "OMP_NUM_THREADS": "1"}


def _quick(out: Path, *what: str, timeout: float = 600) -> subprocess.CompletedProcess:
    """``python -m experiments WHAT... --quick --out OUT``; its exit code checked."""
    p = subprocess.run([sys.executable, "-m", "experiments", *what, "--quick", "--out", str(out)], cwd=ROOT,
                       capture_output=True, text=True, timeout=timeout, env=QUICK_ENV)
    assert p.returncode == 0, p.stderr[-3000:]
    return p


def _claims_table(report: str) -> str:
    return report.split("## The paper's numbers beside ours")[1].split("\n## ")[0]


def _check_quick_report(out: Path, figures: list[str], claims: tuple[str, ...]) -> str:
    """Every figure's files are there; the report holds the figures' claims and names the rest as
    not in this run (never rows of "not run")."""
    for f in figures:
        assert list((out / f).glob("*.png")) and list((out / f).glob("*.csv")), f
        assert json.loads((out / f / "numbers.json").read_text())
    report = (out / "report.md").read_text()
    table = _claims_table(report)
    for claim in claims:
        assert claim in table, claim
    assert "not run" not in report and "Not in this run" in table
    assert "The quick size is a smoke test" in report.split("## The paper's numbers")[0]
    return report


def test_all_is_every_figure_of_the_quick_runs_below():
    """``all`` runs the figures the three quick runs below cover between them (the fleet is not in
    ``all``), so together they run what ``all`` runs; the report code is the same for any subset."""
    from experiments.__main__ import ORDER_ALL, _figures

    assert _figures(["all"]) == ORDER_ALL
    assert sorted(ORDER_ALL) == sorted(QUICK_PARTS["sweeps"] + QUICK_PARTS["headline"] + QUICK_PARTS["faults"])
    assert _figures(["fig7", "report"]) == ["fig5"]


@pytest.mark.longest
def test_quick_fig5_swept_in_parts_then_drawn_and_the_regime_map(tmp_path):
    """Fig. 5's sweep first, as two ``fig5 --clusters`` invocations on the run directory at the
    same time (each sweeps its cluster counts, draws no figure, keeps its wall time); then
    ``fig5 regime`` draws Figs. 5 and 7 from the kept sweeps (training and flying nothing for
    them, adding no time) and runs the regime map; their files and claims."""
    out = tmp_path / "quick"
    base = [sys.executable, "-m", "experiments", "fig5", "--quick", "--out", str(out)]
    ps = [subprocess.Popen(base + ["--clusters", c], cwd=ROOT, stderr=subprocess.PIPE, text=True, env=QUICK_ENV)
          for c in ("2", "3")]
    try:
        errs = [p.communicate(timeout=400)[1] for p in ps]
    finally:
        for p in ps:  # a timeout: do not leave the runs behind
            if p.poll() is None:
                p.kill()
                p.wait()
    assert [p.returncode for p in ps] == [0, 0], errs
    assert not (out / "fig5_clusters").exists() and not (out / "report.md").exists()
    parts = json.loads((out / "wall_times.json").read_text())
    assert parts["fig5 (clusters 2)"] > 0 and parts["fig5 (clusters 3)"] > 0
    p = _quick(out, *QUICK_PARTS["sweeps"])
    assert "fig5 drawn in" in p.stderr and "from the kept sweeps of" in p.stderr
    walls = json.loads((out / "wall_times.json").read_text())
    assert "fig5" not in walls and {k: walls[k] for k in parts} == parts and walls["regime"] > 0
    assert sorted({int(r["clusters"]) for r in _rows(out / "fig5_clusters" / "utility_vs_clusters.csv")}) == [2, 3]
    report = _check_quick_report(out, ["fig5_clusters", "fig7_scalability", "regime"],
                                 ("2.5x", "137% / 62%", "6% / 22%", "2.36x", "2.5x (Fig. 5)"))
    assert "fig5 (clusters 3)" in report
    # the sweeps' per-flight CSVs hold the flights their means were made of
    flights = {}
    for r in _rows(out / "fig5_clusters" / "flights.csv"):
        flights.setdefault((r["clusters"], r["seed"], r["method"]), []).append(float(r["utility"]))
    means = {(r["clusters"], r["seed"], r["method"]): float(r["mean_utility"])
             for r in _rows(out / "fig5_clusters" / "utility_vs_clusters.csv")}
    assert flights.keys() == means.keys()
    from experiments.common import SIZES

    assert all(len(v) == SIZES["quick"].cluster_flights and np.mean(v) == pytest.approx(means[k], rel=1e-5)
               for k, v in flights.items())


@pytest.mark.longest
def test_quick_headline_figures_fly_every_method_on_the_same_worlds_and_read_back(tmp_path):
    """Figs. 3, 1 and 4: their files and claims; in Fig. 3 every method flew the same worlds and
    the twin decided the proposed flights, never the others; a second run of a figure reads
    everything back and keeps the wall time of the run that made it; the twin learned from
    demonstrations over the link."""
    out = tmp_path / "quick"
    _quick(out, *QUICK_PARTS["headline"])
    report = _check_quick_report(out, ["fig1_trajectory", "fig3_cdf", "fig4_convergence"], ("84%", "0.69"))
    assert report.index("## The paper's numbers beside ours") < report.index("## Fig. 1")
    rows = _rows(out / "fig3_cdf" / "utilities.csv")
    by = {}
    for r in rows:
        by.setdefault(r["method"], []).append((r["training_seed"], r["world_seed"]))
    from experiments.methods import ALL_METHODS

    assert len({tuple(v) for v in by.values()}) == 1 and set(by) == set(ALL_METHODS)
    u = np.array([float(r["utility"]) for r in rows])
    assert np.all((u >= 0) & (u <= 1))
    n3 = json.loads((out / "fig3_cdf" / "numbers.json").read_text())["methods"]
    assert n3["proposed"]["twin_decisions"] > 0 and n3["proposed"]["onboard_decisions"] == 0
    assert n3["proposed_planned"]["twin_decisions"] > 0
    assert all(n3[m]["twin_decisions"] == 0 for m in ALL_METHODS if not m.startswith("proposed"))
    walls = json.loads((out / "wall_times.json").read_text())
    p2 = _quick(out, "fig3", timeout=300)
    assert "fig3 re-read from the kept results" in p2.stderr, p2.stderr[-2000:]
    assert json.loads((out / "wall_times.json").read_text())["fig3"] == walls["fig3"] > 0
    twin_meta = json.loads((out / "models" / "twin_paper_s0" / "meta.json").read_text())
    assert twin_meta["epochs"] >= 1 and 0.9 * twin_meta["historical"] <= twin_meta["demos_received"] <= \
        twin_meta["demos_sent"]


@pytest.mark.longest
def test_quick_change_reliability_and_link_fault_figures(tmp_path):
    """Figs. 2 (and 2b), 6 and 8: their files and claims; Fig. 8 sweeps the three faults, and with
    the air link fully lossy the proposed DBS gets no actuation."""
    out = tmp_path / "quick"
    _quick(out, *QUICK_PARTS["faults"])
    _check_quick_report(out, ["fig2_shift", "fig2b_intent_shift", "fig6_reliability", "fig8_links"],
                        ("85%", "40% vs 6%", "30 vs 15", "0.64 -> 0.25"))
    assert {r["sweep"] for r in _rows(out / "fig8_links" / "flights.csv")} == {"delay", "noise", "air_loss"}
    # with the air link fully lossy the proposed DBS gets no actuation: it flies its onboard
    # PPO on delayed perception, after waiting for the twin (it is there, only unreachable) up
    # to the actuation timeout at every decision; PPO delayed has no twin and decides at once
    def decisions(method):
        fl = out / "live" / "links" / "airloss1" / "s0" / method / "physical" / "flights.jsonl"
        return [d for line in fl.read_text().splitlines() for d in json.loads(line)["decisions"]]

    lost = decisions("proposed")
    assert lost and all(d["source"] == "onboard" for d in lost)
    assert max(d["waited"] for d in lost) == pytest.approx(30.0) and all(d["waited"] <= 30.0 + 1e-6 for d in lost)
    assert all(d["waited"] == 0.0 and d["source"] == "onboard" for d in decisions("ppo_delayed"))


def test_the_dt_scenario_set_runs_and_a_run_keeps_its_set(tmp_path):
    """``--scenario paper_dt``: Fig. 1 and the regime map at the quick size fly the DT scenarios
    (the run records its set; the figures name their base); the same directory refuses the
    other set in one line, exit 2; an unknown set is one line too."""
    out = tmp_path / "dt"
    env = {**__import__("os").environ, "OMP_NUM_THREADS": "1"}

    def run(*args, timeout=600):
        return subprocess.run([sys.executable, "-m", "experiments", *args, "--quick", "--out", str(out)], cwd=ROOT,
                              capture_output=True, text=True, timeout=timeout, env=env)

    p = run("fig1", "regime", "--scenario", "paper_dt", "--methods", "paper")  # the paper's five: one PPO
    assert p.returncode == 0, p.stderr[-3000:]
    assert json.loads((out / "run.json").read_text()) == {"scenario": "paper_dt"}
    assert json.loads((out / "fig1_trajectory" / "numbers.json").read_text())["scenario"] == "scenarios/paper_dt.toml"
    reg = json.loads((out / "regime" / "numbers.json").read_text())
    assert reg["scenario"] == "scenarios/paper_dt.toml" and set(reg["panels"]) == {"delayed", "erroneous"}
    cells = _rows(out / "regime" / "regime.csv")
    assert len(cells) == 1 + 1  # 1 lead x 1 contact period, 1 lead x 1 noise level (quick)
    assert all(float(r["ratio_lo"]) <= float(r["ratio"]) <= float(r["ratio_hi"]) for r in cells)
    assert (out / "regime" / "regime.png").is_file() and "Regime map" in (out / "report.md").read_text()
    flown = (out / "scenarios" / "regime_L120_P1800.toml").read_text()
    assert "contact_period = 1800.0" in flown and "announce_lead_s = 120.0" in flown
    p = run("fig1", timeout=120)  # the default set on a paper_dt run
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "--scenario paper_dt" in p.stderr
    p = run("fig1", "--scenario", "nope", timeout=120)
    assert p.returncode == 2 and "unknown scenario set 'nope'" in p.stderr and len(p.stderr.strip().splitlines()) == 1


COMMITTED = {"full": ROOT / "docs" / "results" / "full", "medium": ROOT / "docs" / "results" / "medium",
             "medium_dt": ROOT / "docs" / "results" / "medium_dt",
             "medium_late": ROOT / "docs" / "results" / "medium_late", "medium_fleet": ROOT / "docs" / "results" / "medium_fleet",
             "medium_dt_paper": ROOT / "docs" / "results" / "medium_dt_paper",
             "medium_paper": ROOT / "docs" / "results" / "medium_paper"}


def _png_of(d: Path) -> Path:
    return d / f"{d.name}.png"


def test_redraw_makes_every_committed_figure_from_its_own_data_and_changes_nothing_else(tmp_path):
    """``python -m experiments.report --redraw`` on copies of the committed run directories, their
    PNGs deleted: every PNG is drawn again (and readable) and every other file is left byte for
    byte."""
    import shutil

    import matplotlib.image

    dirs = [shutil.copytree(src, tmp_path / size) for size, src in COMMITTED.items()]
    before = {p: p.read_bytes() for d in dirs for p in d.rglob("*") if p.is_file()}
    for png in (p for p in before if p.suffix == ".png"):
        png.unlink()
    p = subprocess.run([sys.executable, "-m", "experiments.report", "--redraw", *map(str, dirs)], cwd=ROOT,
                       capture_output=True, text=True, timeout=300, env={**__import__("os").environ, "OMP_NUM_THREADS": "1"})
    assert p.returncode == 0, p.stderr
    for d in dirs:
        for f in (f for f in FIGS if (d / f / "numbers.json").is_file()):  # runs before a figure existed lack it
            png = _png_of(d / f)
            img = matplotlib.image.imread(png)
            assert img.ndim == 3 and img.shape[0] > 300 and img.shape[1] > 500, png
    after = {p: p.read_bytes() for d in dirs for p in d.rglob("*") if p.is_file()}
    assert after.keys() == before.keys()
    assert all(after[p] == b for p, b in before.items() if p.suffix != ".png")


def test_a_run_of_some_figures_reports_only_the_claims_it_measured(tmp_path):
    """The committed run of the digital-twin set with its Figs. 5 and 7 taken out, its report
    rebuilt: no claims row says "not run"; the claims of the figures it did not fly are named in
    one line under the table, and only those; every other section is the committed one."""
    import shutil

    full = COMMITTED["medium_dt_paper"]
    d = shutil.copytree(full, tmp_path / "run")
    for fig in ("fig5_clusters", "fig7_scalability"):
        shutil.rmtree(d / fig)
    (d / "report.md").unlink()
    p = subprocess.run([sys.executable, "-m", "experiments", "report", "--size", "medium", "--scenario", "paper_dt",
                        "--out", str(d)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    report = (d / "report.md").read_text()
    assert "| not run |" not in report and "P(G > 0.8), proposed" in report
    left = [line for line in report.splitlines() if line.startswith("Not in this run")]
    assert len(left) == 1 and "convergence slowdown with more clusters" in left[0]
    assert "vs erroneous / delayed (max)" in left[0]
    assert "P(G > 0.8)" not in left[0] and "less loss" not in left[0] and "recover" not in left[0]
    committed = (full / "report.md").read_text()
    assert not any(line.startswith("Not in this run") for line in committed.splitlines())
    for fig in ("fig1_trajectory", "fig2_shift", "fig3_cdf", "fig4_convergence", "fig6_reliability", "fig8_links"):
        section = (d / fig / "section.md").read_text()
        assert section in report and section in committed, fig
    assert "## Fig. 5" not in report and "## Fig. 5" in committed


def test_the_cluster_claims_give_ours_in_the_order_their_row_names():
    """Fig. 5's claims rows put ours beside the paper's in the order of the two baselines the row
    names (erroneous / delayed in the "up to" row, delayed / erroneous in the mean row), each the
    ratio numbers.json holds; the committed late-view run's ratios all differ, so a swap shows."""
    from experiments.report import claims
    from experiments.stats import fmt_pct

    f5 = json.loads((COMMITTED["medium_late"] / "fig5_clusters" / "numbers.json").read_text())
    rows = claims({"fig5_clusters": f5}, "paper_late")
    up = next(r for r in rows if r.claim.startswith("up to x better"))
    mean = next(r for r in rows if r.claim.startswith("higher mean utility"))
    r, pl = f5["proposed_over"], f5["planned_over"]

    def pct(b, src=r):
        return fmt_pct(src[b]["mean"] - 1, True)

    def x(b, src=r):
        return f"{src[b]['max']:.2f}x"

    assert pct("ppo_delayed") != pct("ppo_erroneous") and pct("ppo_delayed", pl) != pct("ppo_erroneous", pl)
    assert mean.ours == f"{pct('ppo_delayed')} / {pct('ppo_erroneous')}"
    assert f"retrained on their own view {pct('ppo_delayed_own')} / {pct('ppo_erroneous_own')}" in mean.beside
    assert f"the planning twin over the paper's {pct('ppo_delayed', pl)} / {pct('ppo_erroneous', pl)}" in mean.beside
    assert up.ours == f"{x('ppo_erroneous')} / {x('ppo_delayed')}"
    assert f"retrained on their own view {x('ppo_erroneous_own')} / {x('ppo_delayed_own')}" in up.beside
    assert f"the planning twin over the paper's {x('ppo_erroneous', pl)} / {x('ppo_delayed', pl)}" in up.beside


def test_fig3_ratio_cdf_data_is_keyed_by_world():
    """utilities.csv holds, per flight, brute force's utility on the same world: the column matches
    the brute-force rows of the same (training seed, world), and the share of flights with
    G / G_bf > 0.8 from it is numbers.json's P(G / G_bf > 0.8) (but for ratios at 0.8 itself)."""
    runs = [d for d in COMMITTED.values() if (d / "fig3_cdf").is_dir()]  # the fleet run has no fig3
    assert len(runs) >= 3
    for d in runs:
        rows = _rows(d / "fig3_cdf" / "utilities.csv")
        bf = {(r["training_seed"], r["world_seed"]): float(r["utility"]) for r in rows if r["method"] == "brute_force"}
        assert all(float(r["brute_force"]) == bf[(r["training_seed"], r["world_seed"])] for r in rows)
        nums = json.loads((d / "fig3_cdf" / "numbers.json").read_text())["methods"]
        for m, q in nums.items():
            u = np.array([float(r["utility"]) for r in rows if r["method"] == m])
            b = np.array([float(r["brute_force"]) for r in rows if r["method"] == m])
            ratio = np.where(b > 0, u / np.where(b > 0, b, 1), 1.0)
            near = np.sum(np.abs(ratio - 0.8) < 1e-5)  # the CSV keeps 6 digits: a ratio of exactly 0.8 may round above
            assert abs(np.sum(ratio > 0.8) - q["p_ratio_gt_0.8"][0] * len(u)) <= near + 1e-9, m


def test_every_figure_takes_each_method_s_look_from_the_one_style_table(tmp_path, monkeypatch):
    """Drawn from the committed data of the newest runs, every legend entry of every figure that names a method has
    that method's colour, marker and line style from ``common.STYLE``; every line and band has a
    table colour (or the reference grey); and no figure module names a colour of its own."""
    import re
    import shutil

    import matplotlib.colors as mc
    from matplotlib.collections import PolyCollection
    from matplotlib.container import ErrorbarContainer
    from matplotlib.figure import Figure

    from experiments import common, report

    allowed = {mc.to_hex(s.color) for s in common.STYLE.values()} | {mc.to_hex(common.REFERENCE)}
    seen, lines = {}, []
    real = Figure.savefig

    def inspect(fig, path, *a, **kw):
        assert fig.legends, path  # one legend, below the axes
        for ax in fig.axes:
            assert ax.get_legend() is None, path  # none over the data
            for h, lab in zip(*ax.get_legend_handles_labels()):
                match = [m for m, s in common.STYLE.items() if lab.startswith(s.label)]
                if not match:
                    continue
                m = max(match, key=lambda k: len(common.STYLE[k].label))
                line = h.lines[0] if isinstance(h, ErrorbarContainer) else h
                seen.setdefault(m, set()).add((Path(path).name, mc.to_hex(line.get_color()), line.get_marker()))
            lines.extend((Path(path).name, mc.to_hex(x.get_color())) for x in ax.get_lines())
            for c in ax.collections:  # error bars (their lines) and bands (their faces)
                lines.extend((Path(path).name, mc.to_hex(col)) for col in
                             (c.get_facecolor() if isinstance(c, PolyCollection) else c.get_edgecolor()))
        return real(fig, path, *a, **kw)

    monkeypatch.setattr(Figure, "savefig", inspect)
    # the newest runs draw every figure and every method (the redraw test draws them all)
    for size, src in ((k, COMMITTED[k]) for k in ("medium_dt", "medium_late", "medium_fleet")):
        written, not_drawn = report.redraw(shutil.copytree(src, tmp_path / size))
        assert len(written) == sum((src / f / "numbers.json").is_file() for f in FIGS) and not not_drawn
    assert set(seen) == set(common.STYLE)
    for m, looks in seen.items():
        assert {(c, mk) for _, c, mk in looks} == {(mc.to_hex(common.STYLE[m].color), common.STYLE[m].marker)}, m
    assert {c for _, c in lines} <= allowed, sorted({x for x in lines if x[1] not in allowed})
    for f in sorted((ROOT / "experiments").glob("fig_*.py")):
        src = f.read_text()
        assert not re.search(r"color\s*=\s*['\"]|['\"]C\d['\"]|#[0-9a-fA-F]{6}\b|tab:", src), f.name


def test_dodge_spreads_series_symmetrically_within_the_spacing():
    from experiments.common import dodge

    off = dodge(range(2, 11), 5)
    assert off == pytest.approx([-0.25, -0.125, 0.0, 0.125, 0.25])
    assert dodge([0.0, 1.0], 2) == pytest.approx([-1 / 24, 1 / 24])  # two far-apart xs: a sixth of the range
    assert dodge([5], 1) == [0.0]


def test_progress_bars_are_quiet_off_a_terminal_and_log_lines_unchanged(capsys):
    from experiments.output import log, progress_bar

    bar = progress_bar(range(3), desc="units", unit="unit")
    assert bar.disable and list(bar) == [0, 1, 2]
    log("a line")
    err = capsys.readouterr().err
    assert err.endswith("] a line\n") and "units" not in err


@pytest.mark.parametrize("args", [["--redraw", "/nonexistent/run"], ["--redraw", str(ROOT / "docs")],
                                  ["--redraw", str(ROOT / "docs" / "results" / "full"), "--size", "huge"], []])
def test_redraw_bad_input_is_one_line_and_exit_2(args):
    p = subprocess.run([sys.executable, "-m", "experiments.report", *args], cwd=ROOT, capture_output=True, text=True)
    assert p.returncode == 2, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and p.stderr.startswith("python -m experiments.report: error:")


def test_fig1_map_of_an_older_run_is_kept_only_if_it_is_the_flown_world(tmp_path):
    """A Fig. 1 directory without clusters.csv gets the world of its seed made again, but only if
    brute force's plan and utility there are the run's; otherwise the figure is not drawn."""
    import shutil

    from experiments import common, fig_trajectory
    from experiments.harness import brute_force_plans
    from physical.scenario import load
    from physical.world import make_world

    d = shutil.copytree(COMMITTED["full"] / "fig1_trajectory", tmp_path / "fig1_trajectory")
    (d / "clusters.csv").unlink()
    nums = json.loads((d / "numbers.json").read_text())
    ws = nums["world_seed"]  # the run as this code would have flown it: brute force's plan and utility on its world
    nums["paths"]["brute_force"] = brute_force_plans(common.PAPER, [ws])[0]
    nums["utility"]["brute_force"] = float(_planner_utility(ws))
    wrong = {**nums, "utility": {**nums["utility"], "brute_force": nums["utility"]["brute_force"] + 1e-6}}
    (d / "numbers.json").write_text(json.dumps(wrong))
    png = d / "fig1_trajectory.png"
    old = png.read_bytes()
    with pytest.raises(fig_trajectory.Undrawable, match="not the one flown"):
        fig_trajectory.draw(d, common.SIZES["full"])
    assert png.read_bytes() == old and not (d / "clusters.csv").exists()
    (d / "numbers.json").write_text(json.dumps(nums))
    fig_trajectory.draw(d, common.SIZES["full"])
    sc = load(common.PAPER, role="physical")
    made = fig_trajectory.write_map(tmp_path, make_world(sc, ws), sc)
    assert (d / "clusters.csv").read_text() == made.read_text()


def _planner_utility(world_seed: int) -> float:
    """Brute force's utility on one world of the paper scenario."""
    from physical.core import Batch
    from physical.planner import solve
    from physical.scenario import load
    from physical.world import View, make_world

    from experiments.common import PAPER

    sc = load(PAPER, role="physical")
    return solve(Batch.stack([View.truth(make_world(sc, world_seed))]), np.asarray(sc.intent.weights, float)).utility


def test_a_scenario_file_being_written_is_never_read_half_written(tmp_path):
    """harness.write_scenario replaces the file atomically (the workers of a run write and read
    the same scenario files at once: a torn read made a cached model look like another
    request's, and it was trained again): a reader sees one whole version or the other."""
    import threading

    from experiments.harness import write_scenario

    path = tmp_path / "s.toml"
    base = ROOT / "scenarios" / "paper.toml"
    versions = [{"links.sensing": {"delay": float(i)}, "users": {"note": "x" * 20000}} for i in (1, 2)]
    texts = set()
    for v in versions:
        texts.add(write_scenario(path, base, v).read_text())
    stop, seen = threading.Event(), []

    def read():
        while not stop.is_set():
            seen.append(path.read_text())

    th = threading.Thread(target=read)
    th.start()
    for i in range(400):
        write_scenario(path, base, versions[i % 2])
    stop.set()
    th.join()
    assert seen and set(seen) <= texts, {len(x) for x in set(seen) - texts}
