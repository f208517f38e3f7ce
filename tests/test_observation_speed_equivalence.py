"""The fast observation encoding gives the observations of the reference encoding, to the bit.

tests/observation_reference.py is the encoding as it was before the fast encoder (the
per-call lookahead through the core).  Here both encode the same states: those of random
flights (autoreset, so launches and first hops recur and are answered from memory; and
flights run to their end) on many worlds of several scenarios (2 to 10 clusters, a binding
hover, a one-station wind field, the paper's literal request window, small random
scenarios) under perfect, delayed and erroneous perception.  Tolerance: none (float32 bit
patterns compared).
"""

import numpy as np
import pytest

from physical import scenario as scn
from physical.core import LazyRows, State, evaluate_targets, step
from physical.observation import Encoder, obs_dim, observe
from physical.perception import Perception
from learning.vec_env import VecEnv, WorldPool, train_seeds

from tests.model_fixtures import ROOT, paper, small_scenario
from tests.observation_reference import observe as reference

TEN = scn.load(ROOT / "scenarios" / "clusters10.toml")


def _scenarios():
    sc = paper()
    rng = np.random.default_rng(16)
    return [
        ("paper", sc),
        ("2 clusters", scn.cluster_variant(TEN, 2)),
        ("7 clusters", scn.cluster_variant(TEN, 7)),
        ("10 clusters", TEN),
        ("binding hover", sc.with_overrides(users={"request_bits": 2e8, "request_bits_sigma": 1.0})),  # binds at 2/3 of the clusters
        ("one wind station", sc.with_overrides(wind={"grid": 1})),
        ("literal window", sc.with_overrides(users={"lifetime_s": 0.0})),
        ("small 3", small_scenario(rng, 3)),
        ("small 6", small_scenario(rng, 6)),
    ]


SCENARIOS = _scenarios()
PERCEPTIONS = ("truth", "delayed", "erroneous")


def _snapshot(sc, delay, wind_noise=0.0, time_noise=0.0):
    """A fixed view (the reference encoding predates views whose knowledge moves; those are
    checked against per-decision snapshots in tests/test_pattern.py)."""
    return Perception("snapshot", delay, wind_noise, time_noise)


def _perception(kind, sc):
    p = sc.perception
    return {"truth": None, "delayed": _snapshot(sc, sc.sensing_delay_s),
            "erroneous": _snapshot(sc, 0.0, p.wind_noise_mps, p.request_time_noise_s)}[kind]


def _same_bits(a, b):
    return a.shape == b.shape and a.dtype == b.dtype == np.float32 and np.array_equal(a.view(np.uint32), b.view(np.uint32))


@pytest.mark.parametrize("kind", PERCEPTIONS)
@pytest.mark.parametrize("name,sc", SCENARIOS, ids=[n for n, _ in SCENARIOS])
def test_vec_env_observations_are_the_reference_ones(name, sc, kind):
    pool = WorldPool(sc, train_seeds(sc, 48), _perception(kind, sc), sc.intent.weights)
    env = VecEnv(pool, 160, seed=3)
    obs, mask = env.reset()
    rng = np.random.default_rng(0)
    assert obs.shape == (160, obs_dim(sc.clusters.count))
    for _ in range(10):  # about three flights per slot: launches and first hops come back
        st = env.state
        assert _same_bits(obs, reference(pool.view, st)), name
        assert _same_bits(observe(pool.view, st), obs)
        ref_tg = evaluate_targets(pool.view, st)
        for f in ("arrive", "depart", "energy", "energy_home", "served", "pending_later", "expired", "hover",
                  "feasible"):
            assert np.array_equal(getattr(env._targets, f), getattr(ref_tg, f)), f
        a = np.where(mask, rng.random(mask.shape), -1.0).argmax(axis=1)
        obs, mask, _, _, _ = env.step(a)
    assert pool.encoder._memo_used > 0  # the remembered observations were used


@pytest.mark.parametrize("name,sc", SCENARIOS[:5], ids=[n for n, _ in SCENARIOS[:5]])
def test_flights_to_their_end_are_the_reference_ones(name, sc):
    """Without autoreset: every state of whole flights, the ended ones (home, t > 0) too."""
    pool = WorldPool(sc, train_seeds(sc, 64, start=500), _perception("delayed", sc), sc.intent.weights)
    env = VecEnv(pool, 64, autoreset=False)
    obs, mask = env.reset(worlds=np.arange(64))
    rng = np.random.default_rng(1)
    for _ in range(sc.clusters.count + 2):
        assert _same_bits(obs, reference(pool.view, env.state))
        a = np.where(mask, rng.random(mask.shape), -1.0).argmax(axis=1)
        a[rng.random(64) < 0.15] = 0  # some go home early
        obs, mask, _, _, _ = env.step(a)
    assert env.state.done.all()
    assert _same_bits(obs, reference(pool.view, env.state))


def test_a_remembered_observation_serves_only_the_state_it_was_made_for():
    sc = paper()
    pool = WorldPool(sc, train_seeds(sc, 8), weights=sc.intent.weights)
    enc = Encoder(pool.view)
    st = State.start(np.arange(8), 5)
    tg = enc.targets(st)
    enc.observe(st, tg)  # remembers the launches
    k = np.argmax(tg.feasible, axis=1)
    first, _, _ = step(pool.view, st, k + 1, tg)
    assert _same_bits(enc.observe(first), reference(pool.view, first))  # remembers the first hops
    for change in ("t", "e"):  # the same (world, node, step) at another time or energy
        other = first.copy()
        setattr(other, change, getattr(other, change) + 1.0)
        assert _same_bits(enc.observe(other), reference(pool.view, other))
    other = st.copy()
    other.t = other.t + 60.0  # a launch an hour later is not the launch
    assert _same_bits(enc.observe(other), reference(pool.view, other))
    assert _same_bits(enc.observe(first), reference(pool.view, first))


def test_lazy_rows_compute_each_row_once_and_grow():
    calls = []

    def fill(rows):
        calls.append(rows.copy())
        return np.stack([rows * 10.0, rows * 10.0 + 1], axis=1)

    t = LazyRows(1000, 2)
    rows = np.array([5, 7, 5, 999])
    assert np.array_equal(t.get(rows, np.array([0, 1, 1, 0]), fill), [50.0, 71.0, 51.0, 9990.0])
    assert np.array_equal(t.rows(np.arange(200), fill), np.stack([np.arange(200) * 10.0, np.arange(200) * 10.0 + 1], 1))
    assert sorted(np.concatenate(calls).tolist()) == sorted(set(range(200)) | {999})
    assert t.used == 201
