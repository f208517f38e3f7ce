"""The exact planner: same optimum as plain enumeration, and better than the baselines."""

import itertools

import numpy as np
import pytest

from physical import core, planner
from physical.policies import greedy, rollout
from physical.world import View, make_world
from tests.model_fixtures import paper, small_scenario


def _reference_optimum(truth, weights):
    """Independent brute force: every ordered sequence flown with core.step; any infeasible
    hop makes a sequence invalid."""
    C = truth.n_clusters
    seqs = [()] + [s for k in range(1, C + 1) for s in itertools.permutations(range(C), k)]
    n = len(seqs)
    st = core.State.start(np.zeros(n, np.int64), C)
    valid = np.ones(n, bool)
    for depth in range(C):
        act = np.array([s[depth] + 1 if len(s) > depth else 0 for s in seqs])
        tg = core.evaluate_targets(truth, st)
        cl = np.clip(act - 1, 0, C - 1)
        bad = (act > 0) & ~tg.feasible[np.arange(n), cl] & ~st.done
        valid &= ~bad
        st, _, _ = core.step(truth, st, act, tg)
    st, _, _ = core.step(truth, st, np.zeros(n, np.int64))
    u = core.utility_of(truth, np.asarray(weights), st)
    u = np.where(valid, u, -1.0)
    return float(u.max())


def test_planner_matches_plain_enumeration_on_200_small_worlds():
    rng = np.random.default_rng(2024)
    mismatches = []
    for case in range(200):
        C = int(rng.integers(2, 7))
        sc = small_scenario(rng, C)
        w = make_world(sc, int(rng.integers(1 << 20)))
        truth = core.Batch.stack([View.truth(w)])
        ref = _reference_optimum(truth, sc.intent.weights)
        got = planner.solve(truth, sc.intent.weights)
        plain = planner.enumerate_all(truth, sc.intent.weights)
        if abs(got.utility - ref) > 1e-9 or abs(plain.utility - ref) > 1e-9:
            mismatches.append((case, C, ref, got.utility, plain.utility))
    assert not mismatches, mismatches[:5]


def test_plan_is_feasible_and_returns_home():
    sc = paper()
    truth = core.Batch.stack([View.truth(make_world(sc, s)) for s in range(20)])
    for b in range(20):
        p = planner.solve(truth, sc.intent.weights, b=b)
        assert p.energy_j <= truth.params.energy_j * (1 + 1e-9)
        assert p.duration_s <= truth.params.horizon_s + 1e-9
        assert len(set(p.sequence)) == len(p.sequence)
        assert 0.0 <= p.utility <= 1.0


def test_planner_beats_greedy_clearly_on_paper_scenario():
    sc = paper()
    truth = core.Batch.stack([View.truth(make_world(sc, s)) for s in range(100)])
    w = np.asarray(sc.intent.weights)
    plan_u = np.array([planner.solve(truth, w, b=b).utility for b in range(100)])
    st, _ = rollout(truth, greedy)
    greedy_u = core.utility_of(truth, w, st)
    assert (plan_u >= greedy_u - 1e-12).all()  # optimal: never below a feasible flight
    # clearly better on average: a paired bound, mean difference over 4 standard errors
    diff = plan_u - greedy_u
    assert diff.mean() > 4 * diff.std(ddof=1) / np.sqrt(len(diff))
    assert plan_u.mean() > 1.3 * greedy_u.mean()


def test_replanning_from_mid_flight_state():
    sc = paper()
    truth = core.Batch.stack([View.truth(make_world(sc, 3))])
    w = np.asarray(sc.intent.weights)
    full = planner.solve(truth, w)
    assert full.sequence
    st = core.State.start([0], sc.clusters.count)
    st, _, _ = core.step(truth, st, np.array([full.sequence[0] + 1]))
    rest = planner.solve(truth, w, start=st)
    # Bellman: the optimal tail from the optimal first hop is the rest of the optimum
    assert rest.utility == pytest.approx(full.utility)


def test_count_sequences():
    assert planner.count_sequences(3) == 3 + 6 + 6
    assert planner.count_sequences(10) == 9_864_100
