"""A fleet of DBSs over shared users (physical/fleet.py): one DBS is exactly today's flight; a
request is served once, by whoever arrives first; the joint planner is exact (checked against a
search over every decision the fleet can take as it flies); the best-response planner lies
between the independent plans and the exact one; the scenario's [fleet] and its intents."""

from __future__ import annotations

import numpy as np
import pytest

from physical import fleet as F
from physical.core import Batch, fly_sequences
from physical.planner import solve
from physical.policies import greedy, rollout
from physical.scenario import ScenarioError, load, parse
from physical.world import View, make_world
from tests.live_fixtures import ROOT

PAPER = ROOT / "scenarios" / "paper.toml"


def truth_of(sc, seeds) -> Batch:
    return Batch.stack([View.truth(make_world(sc, s)) for s in seeds])


def small(n_clusters: int):
    """The paper scenario cut to its first clusters (their sites, their weights)."""
    sc = load(PAPER)
    return sc.with_overrides(weights=sc.intent.weights[:n_clusters], clusters={"count": n_clusters})


def test_one_dbs_is_exactly_the_single_flight():
    sc = load(PAPER)
    truth = truth_of(sc, range(40))
    one = F.Fleet.of(truth, [sc.intent.weights])
    fl = F.fly(one, [greedy])
    st, _ = rollout(truth, greedy)
    for f in ("served", "t", "e", "node", "visited", "steps", "done"):
        assert np.array_equal(getattr(fl.states[0], f), getattr(st, f)), f
    plans = [solve(truth, sc.intent.weights, b=b).sequence for b in range(truth.size)]
    fl = F.fly(one, [F.Plans(plans)])
    st, _ = fly_sequences(truth, [list(p) for p in plans], b=np.arange(truth.size))
    assert np.array_equal(fl.states[0].served, st.served) and np.array_equal(fl.states[0].t, st.t)
    assert np.allclose(fl.utilities(one)[0], [solve(truth, sc.intent.weights, b=b).utility for b in range(truth.size)],
                       rtol=0, atol=1e-12)
    assert (fl.twice() == 0).all()


def test_a_request_is_served_once_by_whoever_arrives_first():
    sc = load(PAPER)
    truth = truth_of(sc, range(30))
    w = np.asarray(sc.intent.weights)
    rng = np.random.default_rng(3)
    from physical.policies import make_random

    fleet = F.Fleet.of(truth, [w, w[::-1], np.ones_like(w)],
                       origins=[[0.0, 0.0], [20000.0, 20000.0], [10000.0, 0.0]])
    fl = F.fly(fleet, [make_random(rng) for _ in range(3)])
    masks = np.stack(fl.served_by)  # (D, N, C, M)
    assert masks.sum(axis=0).max() == 1  # no request served twice
    for d in range(3):  # each DBS's counts are the requests it took
        assert np.array_equal(fl.states[d].served, masks[d].sum(axis=2))
    assert fl.twice().sum() > 0  # random DBSs do come to clusters another has served
    for vs in fl.visits:  # visits happen in time order
        assert [v[2] for v in vs] == sorted(v[2] for v in vs)

    # two DBSs planning the same cluster: the nearer one arrives first, serves what it would
    # serve alone, and the other gets what is left
    k = 2
    near = truth.centers[0, k] + np.array([3000.0, 0.0])
    pair = F.Fleet.of(truth, [w, w], origins=[[0.0, 0.0], near])
    fl = F.fly(pair, [F.Plans([[k]] * truth.size) for _ in range(2)])
    alone = F.fly(F.Fleet.of(truth, [w], origins=[near]), [F.Plans([[k]] * truth.size)])
    assert np.array_equal(fl.served_by[1], alone.served_by[0])
    far_alone = F.fly(F.Fleet.of(truth, [w]), [F.Plans([[k]] * truth.size)])
    assert np.array_equal(fl.served_by[0], far_alone.served_by[0] & ~alone.served_by[0])
    assert all(vs[0][0] == 1 for vs in fl.visits if len(vs) == 2)


class _Branch(Exception):
    pass


def _search(fleet: F.Fleet, b: int) -> float:
    """The best total utility over every decision the fleet can take as it flies world ``b``: each
    DBS's choice at each of its decision points, in the order the flight asks for them (a
    closed-loop search; independent of the joint planner's fixed plans)."""
    best = -np.inf
    stack: list[list[int]] = [[]]
    while stack:
        script = stack.pop()
        pos = [0]

        def decide(view, state, targets, mask):
            if pos[0] < len(script):
                pos[0] += 1
                return np.array([script[pos[0] - 1]])
            raise _Branch(np.flatnonzero(mask[0]))

        try:
            fl = F.fly(fleet, [decide] * fleet.size, b=[b])
        except _Branch as e:
            stack += [script + [int(a)] for a in e.args[0]]
            continue
        best = max(best, float(fl.utilities(fleet)[:, 0].sum()))
    return best


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_joint_planner_is_exact(seed):
    sc = small(3)
    truth = truth_of(sc, [seed])
    w = np.asarray(sc.intent.weights)
    fleet = F.Fleet.of(truth, [w, w[::-1]], origins=[[0.0, 0.0], [20000.0, 20000.0]])
    plan = F.solve_joint(fleet)
    assert plan.evaluated == len(F.sequences_of(3)) ** 2 == 16 ** 2
    assert plan.total == pytest.approx(_search(fleet, 0), abs=1e-12)
    flown = F.evaluate_joint(fleet, [plan.sequences])[0]
    assert tuple(flown) == plan.utilities and sum(flown) == pytest.approx(plan.total, abs=1e-12)


def test_best_response_lies_between_the_independent_plans_and_the_exact_one():
    sc = small(4)
    truth = truth_of(sc, range(6))
    w = np.asarray(sc.intent.weights)
    fleet = F.Fleet.of(truth, [w, np.roll(w, 1)], origins=[[0.0, 0.0], [20000.0, 20000.0]])
    gaps = []
    for b in range(truth.size):
        ind, br, ex = F.solve_independent(fleet, b), F.solve_best_response(fleet, b), F.solve_joint(fleet, b)
        assert ind.total <= br.total + 1e-12 <= ex.total + 2e-12
        gaps.append(br.total / ex.total)
    assert min(gaps) > 0


def test_the_fleet_scenario_and_its_intents():
    sc = load(ROOT / "scenarios" / "fleet.toml")
    assert sc.fleet.size == 2 and len(sc.intent.fleet_weights) == 1
    fleet = F.Fleet.from_scenario(sc, truth_of(sc, [0]))
    assert fleet.size == 2 and np.allclose(fleet.truths[1].origin[0], [20000.0, 20000.0])
    assert np.allclose(fleet.weights[1], sc.intent.fleet_weights[0])
    twin = load(ROOT / "scenarios" / "fleet.toml", role="twin")
    assert twin.intent is None and twin.fleet.size == 2  # the twin knows the fleet, never an intent
    with pytest.raises(ValueError, match="twin role has none"):
        F.Fleet.from_scenario(twin, truth_of(sc, [0]))


@pytest.mark.parametrize("text,key", [
    ("[fleet]\nsize = 2\n", "physical.intent.fleet_weights"),
    ("[fleet]\nsize = 2\norigins_m = [[0.0, 0.0]]\n[physical.intent]\nfleet_weights = [[1, 1, 1, 1, 1]]\n",
     "fleet.origins_m"),
    ("[fleet]\nsize = 2\norigins_m = [[0.0, 0.0], [0.0, 30000.0]]\n[physical.intent]\nfleet_weights = [[1, 1, 1, 1, 1]]\n",
     "fleet.origins_m[1][1]"),
    ("[fleet]\nsize = 2\n[physical.intent]\nfleet_weights = [[1, 1]]\n", "physical.intent.fleet_weights[0]"),
    ("[fleet]\nsize = 2\nbatteries_wh = [100.0, -1.0]\n[physical.intent]\nfleet_weights = [[1, 1, 1, 1, 1]]\n",
     "fleet.batteries_wh[1]"),
])
def test_bad_fleet_input_names_the_key(text, key):
    base = f'[scenario]\nextends = "{PAPER}"\n'
    with pytest.raises(ScenarioError) as e:
        parse(base + text, "fleet_bad.toml")
    assert e.value.key == key, str(e.value)


# ---------------------------------------------------------------------------- the PettingZoo view
@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_the_parallel_env_passes_pettingzoo_s_checks_with_1_to_4_agents(n):
    from pettingzoo.test import parallel_api_test, parallel_seed_test

    from learning.env import DBSParallelEnv

    sc = load(PAPER)
    parallel_api_test(DBSParallelEnv(sc, weights=sc.intent.weights, n_agents=n, seeds=range(20)), num_cycles=100)
    parallel_seed_test(lambda: DBSParallelEnv(sc, weights=sc.intent.weights, n_agents=n, seeds=range(20)),
                       num_cycles=50)


def _episode(env, seed, pick):
    """One episode with ``pick(agent, mask)`` choosing for the acting agent: each agent's summed
    reward and its utility at termination."""
    obs, infos = env.reset(seed=seed)
    total = {a: 0.0 for a in env.possible_agents}
    utility = {}
    while env.agents:
        acts = {a: pick(a, infos[a]["action_mask"]) if infos[a]["acting"] else 0 for a in env.agents}
        assert sum(infos[a]["acting"] for a in env.agents) == 1  # one agent at a time
        obs, rew, term, trunc, infos = env.step(acts)
        for a, r in rew.items():
            total[a] += r
            if term[a]:
                utility[a] = infos[a]["utility"]
    return total, utility


def test_the_agents_interact_and_each_one_s_reward_sums_to_its_own_utility():
    from learning.env import DBSGymEnv, DBSParallelEnv

    sc = load(ROOT / "scenarios" / "fleet.toml")
    w = [sc.intent.weights, *sc.intent.fleet_weights]
    rng = np.random.default_rng(0)

    def random_pick(agent, mask):
        return int(rng.choice(np.flatnonzero(mask)))

    env = DBSParallelEnv(sc, weights=w, seeds=range(30))
    assert env.possible_agents == ["dbs_0", "dbs_1"]  # the scenario's fleet
    for ep in range(10):
        total, utility = _episode(env, ep, random_pick)
        assert total == pytest.approx(utility, abs=1e-12)
    fl = env._sim.flight()
    assert (np.stack(fl.served_by).sum(axis=0) <= 1).all()

    # one agent is the single-agent task: the same observations, rewards and utilities
    solo = DBSParallelEnv(load(PAPER), weights=load(PAPER).intent.weights, n_agents=1, seeds=range(30))
    gym = DBSGymEnv(load(PAPER), weights=load(PAPER).intent.weights, seeds=range(30))
    for ep in range(5):
        o1, i1 = solo.reset(seed=ep)
        o2, i2 = gym.reset(seed=ep)
        done = False
        while not done:
            assert np.array_equal(o1["dbs_0"], o2) and np.array_equal(i1["dbs_0"]["action_mask"], i2["action_mask"])
            a = int(np.flatnonzero(i2["action_mask"])[-1])
            o1, r1, t1, _, i1 = solo.step({"dbs_0": a})
            o2, r2, done, _, i2 = gym.step(a)
            assert r1["dbs_0"] == r2 and t1["dbs_0"] == done

    # two agents from one origin making the same choices: the second arrives where the first
    # has been and gets only what is left (no request served twice)
    pair = DBSParallelEnv(load(PAPER), weights=load(PAPER).intent.weights, n_agents=2, seeds=range(30))
    total, _ = _episode(pair, 3, lambda a, m: int(np.flatnonzero(m)[-1]))
    fl = pair._sim.flight()
    assert (np.stack(fl.served_by).sum(axis=0) <= 1).all() and fl.twice()[0] > 0


def test_the_planner_comparison_runs_and_refuses_bad_input(tmp_path):
    import csv
    import subprocess
    import sys

    p = subprocess.run([sys.executable, "-m", "experiments.fleet_planners", "--worlds", "2", "--clusters", "3",
                        "--ppo-epochs", "1", "--ppo-steps", "300", "--ppo-worlds", "64", "--demos", "10", "--out", str(tmp_path)], cwd=ROOT, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr
    rows = list(csv.DictReader(open(tmp_path / "planners.csv")))
    assert len(rows) == 2 * 6
    assert {r["planner"] for r in rows} == {"exact", "independent", "best_response", "twin_inferred",
                                            "independent_ppo", "ppo_deconflicted"}
    for ws in {r["world_seed"] for r in rows}:
        tot = {r["planner"]: float(r["total"]) for r in rows if r["world_seed"] == ws}
        assert tot["independent"] <= tot["best_response"] + 1e-12 <= tot["exact"] + 2e-12
        assert all(tot[p] <= tot["exact"] + 1e-12 for p in ("twin_inferred", "independent_ppo", "ppo_deconflicted"))
    assert "| 3 | exact |" in (tmp_path / "report.md").read_text()
    for bad, key in ((["--scenario", "scenarios/paper.toml"], "fleet.size: 1"), (["--clusters", "9"], "--clusters 9"),
                     (["--clusters", "x"], "--clusters"), (["--ppo-epochs", "-1"], "--ppo-epochs -1")):
        p = subprocess.run([sys.executable, "-m", "experiments.fleet_planners", *bad, "--out", str(tmp_path)], cwd=ROOT,
                           capture_output=True, text=True, timeout=120)
        assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and key in p.stderr, p.stderr


def test_what_others_served_is_gone_from_every_part_of_a_view():
    """A request another DBS served is gone from the first hop, from the observation's two- and
    three-hop lookahead, and from a forecast view's count, which still knows it was announced
    (its expected unannounced mass does not grow)."""
    from physical.core import State, evaluate_targets, hop
    from physical.observation import PER_PAIR, PER_PAIR_NEXT, observe
    from physical.perception import Perception
    from learning.vec_env import WorldPool

    sc = load(ROOT / "scenarios" / "paper_dt.toml")
    C = sc.clusters.count
    seeds = list(range(8))
    for view in (WorldPool(sc, seeds).truth, WorldPool(sc, seeds, Perception.through(sc, forecast="world")).view):
        st = State.start(np.arange(len(seeds)), C)
        none = evaluate_targets(view, st)
        st_all = st.copy()
        st_all.taken = np.ones(view.known.shape, bool)
        everything = evaluate_targets(view, st_all)
        b, k = np.repeat(st.b, C), np.tile(np.arange(C), len(seeds))
        known = hop(view, b, np.zeros_like(b), k, np.zeros(len(b)), np.zeros(len(b)), counts=False, users=True)
        heard = known.users.sum(axis=1).reshape(-1, C)
        assert np.allclose(everything.served, none.served - heard, atol=1e-9)  # only the forecast's mass is left
        if view.forecast is None:
            assert (everything.served == 0).all()
            o = observe(view, st_all, everything)
            two = o[:, -(PER_PAIR + PER_PAIR_NEXT) * C * C:][:, :PER_PAIR * C * C].reshape(-1, C, PER_PAIR, C)
            nxt = o[:, -PER_PAIR_NEXT * C * C:].reshape(-1, C, C, PER_PAIR_NEXT)
            assert (two[:, :, 1, :] == 0).all() and (nxt[..., 1:] == 0).all()
            o_none = observe(view, st, none)
            assert o_none[:, -(PER_PAIR + PER_PAIR_NEXT) * C * C:].any()


def test_a_fleet_scenario_keeps_its_other_intents_through_overrides():
    sc = load(ROOT / "scenarios" / "fleet.toml")
    w = sc.with_intent([1.0, 1.0, 1.0, 1.0, 1.0])
    assert w.intent.weights == [1.0] * 5 and w.intent.fleet_weights == sc.intent.fleet_weights
    v = sc.with_overrides(fleet_weights=[[0.0, 0.0, 0.0, 0.0, 1.0]])
    assert v.intent.fleet_weights == [[0.0, 0.0, 0.0, 0.0, 1.0]] and v.intent.weights == sc.intent.weights
    with pytest.raises(ScenarioError, match=r"fleet_weights\[0\]: expected 3 weights"):
        sc.with_overrides(weights=[1.0, 1.0, 1.0], clusters={"count": 3})


def test_state_put_refuses_a_taken_mask_on_one_side_only():
    from physical.core import State

    a, b = State.start([0, 1], 3), State.start([0], 3)
    b.taken = np.zeros((1, 3, 4), bool)
    with pytest.raises(ValueError, match="taken is on one side only"):
        a.put([0], b)


def test_the_parallel_env_refuses_weights_for_another_number_of_agents():
    from learning.env import DBSParallelEnv

    sc = load(ROOT / "scenarios" / "fleet.toml")
    with pytest.raises(ValueError, match=r"one per agent \(2\), got shape \(3, 5\)"):
        DBSParallelEnv(sc, weights=np.ones((3, 5)))


def test_an_onboard_learner_trains_as_its_own_dbs_and_flies_in_the_fleet():
    """``PPOTrainer(dbs=d)`` trains DBS d alone (its origin, battery and intent); its policy flies
    in the fleet through ``fleet.acting``, on its view with what the others served taken out."""
    from learning.ppo import PPOConfig, PPOTrainer

    sc = load(ROOT / "scenarios" / "fleet.toml")
    cfg = PPOConfig(epochs=1, steps_per_epoch=200, train_worlds=16)
    tr = [PPOTrainer(sc, cfg, seed=0, dbs=d) for d in range(2)]
    pool = tr[1].env.pool
    assert np.allclose(pool.truth.origin, [20000.0, 20000.0]) and np.allclose(pool.weights, sc.intent.fleet_weights[0])
    assert np.allclose(tr[0].env.pool.truth.origin, 0.0) and np.allclose(tr[0].env.pool.weights, sc.intent.weights)
    for t in tr:
        t.train_epoch()
    truth = truth_of(sc, range(10))
    fleet = F.Fleet.from_scenario(sc, truth)
    fl = F.fly(fleet, [F.acting(t.policy_act) for t in tr])
    assert (np.stack(fl.served_by).sum(axis=0) <= 1).all() and (fl.utilities(fleet) >= 0).all()
    with pytest.raises(ValueError, match="DBS 2: the scenario's fleet has 2"):
        PPOTrainer(sc, cfg, seed=0, dbs=2)


def test_deconflicting_keeps_a_dbs_from_a_cluster_another_reaches_first():
    sc = load(PAPER)
    truth = truth_of(sc, range(10))
    w = np.asarray(sc.intent.weights)
    k, other = 2, 0
    near = truth.centers[0, k] + np.array([3000.0, 0.0])
    fleet = F.Fleet.of(truth, [w, w], origins=[near, [0.0, 0.0]])  # DBS 0 decides first, and is nearer
    plans = lambda: [F.Plans([[k]] * truth.size), F.Plans([[k, other]] * truth.size)]  # noqa: E731
    free = F.fly(fleet, plans())
    held = F.fly(fleet, plans(), deconflict=True)
    assert all((1, k) in {(v[0], v[1]) for v in vs} for vs in free.visits)  # unchecked, DBS 1 comes second
    assert not any((1, k) == (v[0], v[1]) for vs in held.visits for v in vs)  # deconflicted it never goes there
    assert np.array_equal(held.served_by[0], free.served_by[0])  # DBS 0's flight is the same
    assert (held.twice() <= free.twice()).all()


def test_the_twin_coordinates_from_demonstrated_flights_never_the_intent():
    """twin.fleet: weights inferred from the clusters demonstrated flights visited (smoothed
    frequencies); the twin's plans do not change when the fleet's true weights do."""
    from twin.fleet import coordinate, inferred_weights

    assert np.allclose(inferred_weights([(0, 1), (1,), ()], 3), [2 / 5, 3 / 5, 1 / 5])
    with pytest.raises(ValueError, match="cluster 3 outside 0..2"):
        inferred_weights([(3,)], 3)
    sc = small(3)
    truth = truth_of(sc, [0, 1])
    demos = [[(0, 1), (0,)], [(2,), (2, 1)]]
    a = F.Fleet.of(truth, [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], origins=[[0.0, 0.0], [20000.0, 20000.0]])
    b = F.Fleet.of(truth, [[0.0, 5.0, 1.0], [3.0, 1.0, 0.0]], origins=[[0.0, 0.0], [20000.0, 20000.0]])
    for w in range(2):
        assert coordinate(a, demos, w) == coordinate(b, demos, w)


def test_best_response_mid_flight_begins_every_plan_with_what_was_flown():
    """Mid-flight (``flown``, ``done``): every DBS's plan begins with what it has flown, a DBS
    that is done keeps that alone, a start that still holds is never made worse, and one DBS
    with nothing flown gets its exact solo plan's utility."""
    sc = small(4)
    truth = truth_of(sc, range(4))
    w = np.asarray(sc.intent.weights)
    fleet = F.Fleet.of(truth, [w, np.roll(w, 1)], origins=[[0.0, 0.0], [20000.0, 20000.0]])
    for b in range(truth.size):
        ex = F.solve_joint(fleet, b)
        for flown, done in ((((ex.sequences[0][:1]), ()), (False, False)), (((2,), (1, 3)), (True, False)),
                            (((), ()), (False, False))):
            p = F.solve_best_response(fleet, b, flown=flown, done=done)
            assert all(s[:len(f)] == tuple(f) for s, f in zip(p.sequences, flown)), (flown, p.sequences)
            assert all(s == tuple(f) for s, f, o in zip(p.sequences, flown, done) if o)
            assert p.total <= ex.total + 1e-12
        warm = F.solve_best_response(fleet, b, flown=(ex.sequences[0][:1], ()), start=ex.sequences)
        assert warm.total == pytest.approx(ex.total, abs=1e-12)  # the exact plan is a coordinate-wise optimum
        one = F.Fleet.of(truth, [w])
        assert F.solve_best_response(one, b, flown=[()]).total == pytest.approx(solve(truth, w, b=b).utility, abs=1e-9)


def test_best_response_cut_at_its_deadline_keeps_the_deciding_dbs_own_best_response():
    """Anytime (``first``, ``deadline``): past the deadline only the deciding DBS's first best
    response is made, the others keep their start, and that is exactly d's best response with
    the others held; with time to spare the same search as without a deadline (d first)."""
    import time

    sc = load(ROOT / "scenarios" / "fleet4.toml")
    truth = truth_of(sc, [2])
    fleet = F.Fleet.from_scenario(sc, truth)
    n, b = fleet.size, 0
    for d in (0, n - 1):
        flown = [(k,) if e != d else () for e, k in enumerate(range(n))]
        cut = F.solve_best_response(fleet, b, flown=flown, done=[False] * n, first=d,
                                    deadline=time.monotonic() - 1.0)
        held = F.solve_best_response(fleet, b, flown=flown, done=[e != d for e in range(n)])
        assert cut.sequences[d] == held.sequences[d] and cut.total == pytest.approx(held.total, abs=1e-12)
        assert all(cut.sequences[e] == flown[e] for e in range(n) if e != d)
        full = F.solve_best_response(fleet, b, flown=flown, done=[False] * n, first=d)
        spare = F.solve_best_response(fleet, b, flown=flown, done=[False] * n, first=d,
                                      deadline=time.monotonic() + 600.0)
        assert spare.sequences == full.sequences and full.total >= cut.total - 1e-12
        assert cut.evaluated < full.evaluated


def test_the_twin_infers_each_intent_from_demonstrated_decisions_and_plans_on_it():
    """twin.fleet.fit_intent on the planner's flights of two intents (decisions only, encoded as
    on the truth): the plans made on the fitted weights, scored with the true intent on 30 other
    worlds, reach at least 0.98 of the optimum, above plans on visit frequencies
    (:func:`inferred_weights`) and on equal weights (measured: 0.99, 0.95, 0.87); the weights
    correlate with the intent (Pearson's r at least 0.9; seeds fixed).  The live Planner fits
    again only once a tenth more demonstrations have come, and its next hop for a DBS is the
    next cluster of the fleet's plan that begins with what each DBS flew."""
    from learning.experts import expert_demos
    from twin.fleet import Planner, demonstrated_sequences, fit_intent, inferred_weights

    sc = load(PAPER)
    w = np.asarray(sc.intent.weights)
    worlds = truth_of(sc, range(30))

    def value(guess, wt):  # planned on guess, scored with wt, over the optimum
        one = F.Fleet.of(worlds, [wt])
        plans = F.Plans([solve(worlds, guess, b=b).sequence for b in range(worlds.size)])
        return F.fly(one, [plans]).utilities(one)[0].mean() / np.mean(
            [solve(worlds, wt, b=b).utility for b in range(worlds.size)])

    fitted = {}
    for name, wt in (("paper", w), ("rolled", np.roll(w, 2))):
        demos = expert_demos(sc.with_overrides(weights=list(wt)), n=120)
        fitted[name] = fit_intent(demos, sc.clusters.count)
        assert fitted[name].max() == pytest.approx(1.0) and (fitted[name] >= 0).all()
        assert np.corrcoef(fitted[name], wt)[0, 1] >= 0.9, (name, fitted[name])
        got, freq = value(fitted[name], wt), value(inferred_weights(demonstrated_sequences(demos), len(w)), wt)
        assert got >= 0.98 and got > freq > value(np.ones(len(w)), wt), (name, got, freq)
    pl = Planner([((0.0, 0.0), None), ((20000.0, 20000.0), None)], sc.clusters.count)
    demos = expert_demos(sc, n=20)
    w0 = pl.weights(0, demos)
    assert np.array_equal(w0, fit_intent(demos, sc.clusters.count))
    assert pl.weights(0, demos + demos[:1]) is w0  # 21 < 22: not fitted again
    assert pl.weights(0, demos + demos[:2]) is not w0
    truth = truth_of(sc, [5])
    ws = [w0, fitted["rolled"]]
    a = pl.next_hop(truth, 0, 1, ws, [(1,), ()], [False, False])
    plan = F.solve_best_response(F.Fleet.of(truth, np.stack(ws), [(0.0, 0.0), (20000.0, 20000.0)]),
                                 flown=[(1,), ()], done=[False, False]).sequences
    assert plan[0][:1] == (1,) and a == (plan[1][0] + 1 if plan[1] else 0)


def test_the_live_planner_plans_afresh_for_a_dbs_heard_from_late():
    """A DBS left out of the plan (done: nothing heard from it yet) then heard from with
    nothing flown gets a full plan, not the local moves from the empty one the last plan gave
    it (from which it would be sent home at launch: the last lines show that it would)."""
    from twin.fleet import Planner

    sc = load(ROOT / "scenarios" / "fleet4.toml")
    truth = truth_of(sc, [1])
    fleet = F.Fleet.from_scenario(sc, truth)
    two = F.Fleet(fleet.truths[:2], fleet.weights[:2])
    pl = Planner([(tuple(o), None) for o in sc.fleet.origins_m[:2]], sc.clusters.count)
    first = pl.next_hop(truth, 0, 0, list(two.weights), [(), ()], [False, True])
    flown = [(first - 1,), ()]
    got = pl.next_hop(truth, 0, 1, list(two.weights), flown, [False, False])
    fresh = F.solve_best_response(two, flown=flown, done=[False, False]).sequences
    assert got == fresh[1][0] + 1
    stale = F.solve_best_response(two, flown=flown, done=[False, False],
                                  start=F.solve_best_response(two, flown=[(), ()], done=[False, True]).sequences)
    assert stale.sequences[1] == ()


def _four(world: int = 1):
    from twin.fleet import Planner

    sc = load(ROOT / "scenarios" / "fleet4.toml")
    truth = truth_of(sc, [world])
    fleet = F.Fleet.from_scenario(sc, truth)
    return truth, fleet, Planner([(tuple(o), None) for o in sc.fleet.origins_m], sc.clusters.count)


def test_the_realtime_launch_is_answered_from_one_whole_plan():
    """At a launch every DBS decides at the same instant and the realtime twin answers them in
    turn: the first decision, even with no time left (its deadline past), plans the whole fleet
    from each DBS's own optimal plan (never below them), and the others are answered from that
    plan at once, each with its part's first cluster; a decision at another instant, or one the
    plan no longer holds for (a DBS went elsewhere), is planned again; one whose own search would
    end after its answer must be sent is answered from its start."""
    import math
    import time

    truth, fleet, pl = _four()
    ws = list(fleet.weights)
    none, past = [()] * 4, -math.inf
    a0 = pl.next_hop(truth, 0, 0, ws, none, [False] * 4, deadline=past, t=0.0)
    plan = pl._last[1]
    ind = F.solve_independent(fleet)
    assert all(len(p) for p, q in zip(plan, ind.sequences) if q)  # a plan for every DBS, not the first alone
    assert F.evaluate_joint(fleet, [plan])[0].sum() >= ind.total - 1e-12
    assert a0 == (plan[0][0] + 1 if plan[0] else 0)
    flown = [plan[0][:1], (), (), ()]
    for d in (1, 2, 3):
        a = pl.next_hop(truth, 0, d, ws, flown, [False] * 4, deadline=past, t=0.0)
        assert a == (plan[d][0] + 1 if plan[d] else 0) and pl.shared == d and pl._last[1] is plan
        flown[d] = plan[d][:1]
    other = next(k for k in range(truth.n_clusters) if k not in plan[0][:1])
    pl.next_hop(truth, 0, 1, ws, [(other,), (), (), ()], [False] * 4, deadline=past, t=0.0)  # does not hold
    assert pl.shared == 3 and pl._last[1] is not plan
    pl.next_hop(truth, 0, 1, ws, flown, [False] * 4, deadline=past, t=60.0)  # another instant
    assert pl.shared == 3
    pl._respond_s = 10.0  # a response would end after the instant the answer must be sent: the start, unsearched
    start = pl.whole_start(fleet, 0, flown, (False,) * 4)
    a = pl.next_hop(truth, 0, 2, ws, flown, [False] * 4, deadline=past, t=120.0, late=time.monotonic() + 1.0)
    assert pl.unsearched == 1 and pl._last[1] == start and a == (start[2][1] + 1 if len(start[2]) > 1 else 0)
    _, _, lockstep = _four()
    lockstep.next_hop(truth, 0, 0, ws, none, [False] * 4, t=0.0)
    lockstep.next_hop(truth, 0, 1, ws, flown, [False] * 4, t=0.0)
    assert lockstep.shared == 0 and not lockstep.step_ahead()  # no deadline (lockstep): planned each time, nothing ahead


def test_a_plan_made_ahead_goes_on_from_the_decision_until_a_round_changes_nothing():
    """After a realtime decision cut at once, :meth:`Planner.step_ahead` improves the flight's
    last plan one DBS at a time (every sequence a candidate), never below it, until a round of
    every DBS changes nothing; a decision it still holds for is then answered from it at once;
    none is begun when a DBS is due before it would be done; a decision that plans anew ends the
    job of the plan before it.  On 4 worlds with 2 DBSs (seeded), decisions cut at once with the
    plan made ahead between them reach at least 0.9 of the twin's without a deadline
    (measured 0.93), more than those cut at once without it (0.85), and far more than the rule
    before the whole start (0.59); bench/bench_fleet_decisions.py measures more worlds."""
    import math
    import time

    truth, fleet, pl = _four()
    ws = list(fleet.weights)
    pl.next_hop(truth, 0, 0, ws, [()] * 4, [False] * 4, deadline=-math.inf, t=0.0)
    start = pl._last[1]
    totals, steps = [F.evaluate_joint(fleet, [start])[0].sum()], 0
    while pl.step_ahead():
        steps += 1
        totals.append(F.evaluate_joint(fleet, [pl._last[1]])[0].sum())
        assert steps <= 4 * 4
    assert all(b >= a - 1e-12 for a, b in zip(totals, totals[1:])) and steps >= 4 and steps % 4 == 0
    assert pl._last[1] != start and pl.ahead == steps
    assert steps < 4 * 4 and pl._settled is pl._last[1]  # its last round changed nothing: made to its end
    ahead = pl._last[1]
    first = tuple(p[:1] for p in ahead)
    pl.next_hop(truth, 0, 1, ws, [first[0], (), (), ()], [False] * 4, deadline=-math.inf, t=5.0)
    assert pl._last[1] is ahead and (pl.ready, pl.shared) == (1, 0)  # answered at once from it, at any instant
    pl.next_hop(truth, 0, 2, ws, [first[0], first[1], (), ()], [False] * 4, deadline=-math.inf, t=5.0)
    assert (pl.ready, pl.shared) == (2, 0)
    assert pl._job is not None  # and a job from it
    assert not pl.step_ahead(until=time.monotonic()) and pl._job is not None  # a DBS due before a step is done: wait
    pl._last = (1,) + pl._last[1:]  # the next flight has planned since: the job is over
    assert not pl.step_ahead() and pl._job is None
    import importlib.util

    spec = importlib.util.spec_from_file_location("bench_fleet_decisions", ROOT / "bench" / "bench_fleet_decisions.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    sc = load(ROOT / "scenarios" / "fleet4.toml")
    rng = np.random.default_rng(7)
    got = {h: [] for h in ("cut, as before", "cut", "cut, planned ahead", "no deadline")}
    for w in range(4):
        weights = [rng.uniform(0.1, 1.0, 5) for _ in range(2)]
        for h in got:
            got[h].append(bench.quality(sc, 2, w, weights, h))
    full = np.mean(got["no deadline"])
    ahead, cut, before = (np.mean(got[h]) / full for h in ("cut, planned ahead", "cut", "cut, as before"))
    assert ahead >= 0.9 and ahead > cut and ahead > before + 0.2, (ahead, cut, before)


def test_the_twin_s_planner_flown_offline_plans_on_what_its_view_holds():
    """:func:`twin.fleet.fly_planned` (the fleet's cause table): one DBS on the truth with its
    true intent, replanning at every decision, flies its exact plan; on a view that holds only
    the requests announced by each decision (:func:`physical.demo.seen_at`, a late link) it is
    never better than on the truth, and a decision's view holds no request announced after its
    information time."""
    from physical.demo import seen_at
    from twin.fleet import Planner, fly_planned

    sc = load(ROOT / "scenarios" / "fleet4.toml")
    late = []
    for seed in (3, 4, 5):
        world = make_world(sc, seed)
        truth = truth_of(sc, [seed])
        one = F.Fleet.of(truth, np.asarray(sc.intent.weights, float)[None])
        exact = solve(truth, one.weights[0], b=0).utility
        u = float(fly_planned(one, Planner([(None, None)], 5), list(one.weights)).utilities(one).sum())
        assert u == pytest.approx(exact, abs=1e-9)
        view_at = seen_at(world, lambda t: t - 1800.0)
        v = view_at(600.0)
        assert int(v.known.sum()) == int((world.announce_t <= -1200.0).sum()) < len(world.announce_t)
        late.append(float(fly_planned(one, Planner([(None, None)], 5), list(one.weights), view_at)
                          .utilities(one).sum()))
        assert late[-1] <= exact + 1e-9
    assert np.mean(late) < np.mean([solve(truth_of(sc, [s]), np.asarray(sc.intent.weights, float), b=0).utility
                                    for s in (3, 4, 5)])
