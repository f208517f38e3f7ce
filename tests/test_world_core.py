"""The world realisation and the vectorized flight core."""

import numpy as np
import pytest

from physical import core, model
from physical.policies import greedy, make_random, rollout
from physical.world import View, make_world
from tests.model_fixtures import paper


def _truth(sc, seeds):
    return core.Batch.stack([View.truth(make_world(sc, s)) for s in seeds])


def test_same_seed_same_world_other_seed_other_world():
    sc = paper()
    a, b, c = make_world(sc, 5), make_world(sc, 5), make_world(sc, 6)
    for f in ("user_xy", "request_t", "announce_t", "transfer_s"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    np.testing.assert_array_equal(a.wind.values, b.wind.values)
    assert not np.allclose(a.request_t, c.request_t)
    np.testing.assert_array_equal(a.centers, c.centers)  # the map is fixed, the realisation is not


def test_users_in_their_cluster_and_requests_in_horizon():
    sc = paper()
    w = make_world(sc, 1)
    d = np.linalg.norm(w.user_xy - w.centers[w.user_cluster], axis=1)
    assert (d <= sc.clusters.radius_m + 1e-9).all()
    assert ((w.request_t >= 0) & (w.request_t <= sc.dbs.horizon_s)).all()
    assert (w.announce_t <= w.request_t).all()
    assert w.requesting().sum() == sc.users.count


def test_wind_field_bilinear_and_drifting():
    w = make_world(paper(), 2).wind
    xy = w.station_xy()
    # at a station centre the field equals that station's value
    np.testing.assert_allclose(w.at(xy[5], 0.0), w.values[w.time_index(0.0)].reshape(-1, 2)[5])
    # it drifts in time (OU) and varies in space
    assert not np.allclose(w.at(xy[5], 0.0), w.at(xy[5], 1800.0))
    assert not np.allclose(w.at(xy[0], 0.0), w.at(xy[-1], 0.0))
    # frozen: persistence of the field at one instant
    f = w.frozen(-300.0)
    np.testing.assert_allclose(f.at(xy[3], 3000.0), w.at(xy[3], -300.0))


def test_wind_regime_event_changes_the_mean():
    sc = paper().with_overrides(wind={"ou_sigma_mps": 0.0, "spatial_sigma_mps": 0.0, "dir_jitter_deg": 0.0})
    ev = __import__("physical.scenario", fromlist=["parse"])
    text = open(sc.path).read() + '\n[[events]]\nkind = "wind_regime"\nt_s = 1200.0\nmean_speed_mps = 15.0\nmean_dir_deg = 180.0\n'
    sc2 = ev.parse(text, "shift.toml").with_overrides(wind={"ou_sigma_mps": 0.0, "spatial_sigma_mps": 0.0,
                                                            "dir_jitter_deg": 0.0})
    w = make_world(sc2, 0).wind
    np.testing.assert_allclose(w.at([5000.0, 5000.0], 0.0), [6 * np.cos(np.pi / 4), 6 * np.sin(np.pi / 4)], atol=1e-9)
    np.testing.assert_allclose(w.at([5000.0, 5000.0], 1500.0), [-15.0, 0.0], atol=1e-9)


def test_every_flight_returns_home_within_energy_and_horizon():
    sc = paper()
    truth = _truth(sc, range(60))
    wts = np.asarray(sc.intent.weights)
    for pol in (greedy, make_random(np.random.default_rng(1))):
        st, _ = rollout(truth, pol)
        assert st.done.all() and (st.node == core.HOME).all()
        assert (st.e <= truth.params.energy_j * (1 + 1e-9)).all()
        assert (st.t <= truth.params.horizon_s + 1e-9).all()
        # hit rates: served users never exceed the requesting ones; sum of mu_k <= 1
        n = truth.requesting[st.b]
        assert (st.served <= n).all()
        mu = model.hit_rate(st.served, n.sum(axis=1, keepdims=True))
        assert (mu.sum(axis=1) <= 1 + 1e-12).all()
        u = core.utility_of(truth, wts, st)
        assert ((u >= 0) & (u <= 1)).all()


def test_energy_infeasible_moves_are_masked_and_overridden():
    sc = paper().with_overrides(dbs={"battery_wh": 5.0})  # 18 kJ: about 3 km of flight
    truth = _truth(sc, [0])
    st = core.State.start([0], sc.clusters.count)
    tg = core.evaluate_targets(truth, st)
    mask = core.action_mask(tg)
    assert mask[0, 0] and not mask[0, 1:].any()
    new, served, over = core.step(truth, st, np.array([1]), tg)
    assert over[0] and new.done[0] and served[0] == 0 and new.node[0] == core.HOME


def test_step_matches_the_equations_on_one_visit():
    # big requests make eq. (2) bind: hover > 0 and the circular energy of eq. (5) is charged
    sc = paper().with_overrides(users={"request_bits": 2e9, "lifetime_s": 3600.0},
                                wind={"mean_speed_mps": 0.0, "ou_sigma_mps": 0.0, "spatial_sigma_mps": 0.0},
                                dbs={"battery_wh": 1000.0})
    V, dr = sc.dbs.ground_speed_mps, sc.clusters.radius_m
    for seed in range(50):  # a world where the first hop finds pending users
        w = make_world(sc, seed)
        d_all = np.linalg.norm(w.centers - w.origin, axis=1)
        pending = [((w.user_cluster == k) & (w.request_t <= d_all[k] / V + 2 * dr / V)).sum() for k in range(5)]
        if max(pending) > 0:
            k = int(np.argmax(pending))
            break
    truth = core.Batch.stack([View.truth(w)])
    st = core.State.start([0], sc.clusters.count)
    tg = core.evaluate_targets(truth, st)
    d = d_all[k]
    t_a = d / V
    users = (w.user_cluster == k) & (w.request_t <= t_a + 2 * dr / V) & (w.request_t + 3600 >= t_a)
    hover = model.hover_time(w.transfer_s[users].max() if users.any() else 0.0, dr, V)
    assert hover > 0
    e = (model.slf_energy(dr, d, V, V, sc.dbs.c1, sc.dbs.c2)
         + model.circular_energy(hover, V, sc.dbs.circle_radius_m, sc.dbs.c1, sc.dbs.c2))
    assert tg.served[0, k] == users.sum()
    assert tg.hover[0, k] == pytest.approx(hover)
    assert tg.energy[0, k] == pytest.approx(e)
    assert tg.depart[0, k] == pytest.approx(t_a + 2 * dr / V + hover)


def test_snapshot_knows_only_announced_requests_and_frozen_wind():
    w = make_world(paper(), 4)
    v = View.snapshot(w, 600.0)
    assert v.known.sum() == (w.announce_t <= 600.0).sum()
    assert v.wind.values.shape[0] == 1
    vt = View.truth(w)
    assert vt.known.sum() == len(w.request_t)
