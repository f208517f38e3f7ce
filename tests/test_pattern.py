"""The recurring request pattern, the onboard view's update schedule (contact windows), and the
twin's predictor, which must beat persistence on held-out flights."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from bridge.clock import ManualClock
from bridge.faults import LinkSpec
from bridge.link import FaultyLink
from bridge.messages import Stamper, WindReport
from bridge.transport import MemoryBus, MemoryTransport
from physical.forecast import Pattern, expected_unannounced, posterior
from physical.perception import information_time
from physical.scenario import ScenarioError
from physical.world import make_world, typical_peaks
from tests.model_fixtures import paper

RECURRING = {"peak_pattern": "recurring", "peak_jitter_s": 300.0, "peak_spread_s": 180.0, "lifetime_s": 300.0,
             "announce_lead_s": 120.0}


@pytest.fixture(scope="module")
def sc():
    return paper().with_overrides(users=RECURRING)


def test_recurring_peaks_are_the_typical_times_plus_normal_jitter(sc):
    """Over many flights each cluster's peak is its typical time plus N(0, jitter^2) (KS test),
    and its users request around the flight's peak with the configured spread."""
    mu = typical_peaks(sc)
    worlds = [make_world(sc, s) for s in range(400)]
    peaks = np.array([w.peaks for w in worlds])
    for k in range(sc.clusters.count):
        assert stats.kstest((peaks[:, k] - mu[k]) / 300.0, "norm").pvalue > 0.01
    resid = np.concatenate([w.request_t[w.user_cluster == k] - w.peaks[k] for w in worlds[:100] for k in range(5)
                            if 400 < w.peaks[k] < 3200])  # away from the clipping at 0 and T
    assert abs(resid.std() - 180.0) < 10.0
    # the per-flight pattern is unchanged by default: peaks uniform in [0.1 T, 0.9 T]
    per_flight = np.array([make_world(paper(), s).peaks for s in range(400)]).ravel()
    assert stats.kstest((per_flight - 360.0) / 2880.0, "uniform").pvalue > 0.01


def test_pattern_keys_are_validated(sc):
    with pytest.raises(ScenarioError, match="users.peak_times_s: expected 5 times"):
        sc.with_overrides(users={"peak_times_s": [100.0, 200.0]})
    with pytest.raises(ScenarioError, match=r"users.peak_times_s\[1\]"):
        sc.with_overrides(users={"peak_times_s": [100.0, 9000.0, 1.0, 2.0, 3.0]})
    with pytest.raises(ScenarioError, match="users.peak_pattern"):
        sc.with_overrides(users={"peak_pattern": "weekly"})
    given = sc.with_overrides(users={"peak_times_s": [500.0, 1000.0, 1500.0, 2000.0, 2500.0]})
    assert typical_peaks(given).tolist() == [500.0, 1000.0, 1500.0, 2000.0, 2500.0]


def test_contact_windows_hold_messages_until_the_next_window():
    """A report made while the link is down leaves when the next window opens, then takes the
    delay; what an observer holds at each time is exactly information_time's answer."""
    spec = LinkSpec(delay=30.0, contact_period=900.0, contact_window=60.0)
    clock = ManualClock(-1800.0)
    bus = MemoryBus()
    tx = FaultyLink("sensing", "up", spec, clock, transport=MemoryTransport(bus))
    rx = FaultyLink("sensing", "up", None, clock, transport=MemoryTransport(bus))
    got: list[float] = []
    rx.subscribe("dronetwin/**", lambda k, m: got.append(m.t_local))
    stamp = Stamper("physical", clock)
    held = []
    for i in range(int((3600 + 1800) / 60)):
        t = -1800.0 + 60.0 * i
        clock.advance_to(t)
        held.append((t, max(got) if got else -np.inf))
        tx.send("dronetwin/f/sensing/wind", stamp(WindReport(0, 0.0, 0.0, 1.0, 1.0, t_local=t), t=t))
    times = np.array([t for t, _ in held])
    newest = np.array([h for _, h in held])
    expect = information_time(times, spec, 60.0, 1800.0)
    ok = np.isfinite(newest)
    assert ok[-1] and ok.sum() > 80
    assert np.array_equal(newest[ok], expect[ok])  # held at t: every report that arrived by t
    # after launch the observer's knowledge only moves at window openings (+ delay)
    after = [(t, h) for t, h in held if t > 0]
    jumps = [t for (t0, h0), (t, h) in zip(after, after[1:]) if h > h0]
    assert jumps and all((t - 30.0) % 900.0 < 60.0 + 60.0 for t in jumps), jumps


def test_information_time_of_the_three_kinds_of_link():
    t = np.array([0.0, 100.0, 1000.0, 1950.0])
    assert information_time(t, None, 60.0, 1800.0).tolist() == [0.0, 60.0, 960.0, 1920.0]
    assert information_time(t, LinkSpec(delay=900.0), 60.0, 1800.0).tolist() == [-900.0, -840.0, 60.0, 1020.0]
    windows = information_time(t, LinkSpec(contact_period=900.0, contact_window=120.0), 60.0, 1800.0)
    assert windows.tolist() == [0.0, 60.0, 960.0, 1860.0]


def test_forecast_posterior_and_mass_add_up():
    mu, var = posterior(np.array([1000.0]), np.array([300.0]), np.array([180.0]), np.array([0.0]), np.array([0.0]))
    assert mu[0] == 1000.0 and var[0] == pytest.approx(300.0 ** 2)
    mu, var = posterior(np.array([1000.0]), np.array([300.0]), np.array([180.0]), np.array([9.0]),
                        np.array([9 * 1300.0]))
    assert 1250.0 < mu[0] < 1300.0 and var[0] < 180.0 ** 2 / 9 + 1
    # the expected unannounced counts over a partition of the future add up to all of them
    edges = np.array([0.0, 500.0, 1000.0, 1500.0, 2000.0, np.inf])
    parts = [expected_unannounced(10.0, 1000.0, 300.0 ** 2, 180.0, 0.0, 120.0, edges[i], edges[i + 1])
             for i in range(len(edges) - 1)]
    assert sum(parts) == pytest.approx(10.0, rel=1e-6)


def _served_if_arriving(world, k, tau, lifetime, crossing):
    """How many of cluster k's requests a visit arriving at tau would serve (the truth)."""
    rt = world.request_t[world.user_cluster == k]
    return np.count_nonzero((rt <= tau + crossing) & (rt + lifetime >= tau))


def test_the_predictor_learns_the_pattern_and_beats_persistence(sc):
    """The twin's predictor, fed only past flights' requests (as heard over the link), learns
    each cluster's typical peak, and on held-out flights forecasts how many requests a visit
    would serve better than persistence (the requests announced so far only)."""
    from twin.offline import flight_log
    from twin.predictor import PatternLearner

    learner = PatternLearner(sc.clusters.count, window=64, report_interval_s=60.0)
    for s in range(10_000, 10_060):  # each flight's requests as heard over the link (at the next report)
        learner.add_flight(flight_log(make_world(sc, s), 60.0, sc.wind.history_s))
    pat = learner.pattern()
    truth = Pattern.of_scenario(sc)
    assert np.all(np.abs(pat.mu - truth.mu) < 150.0), (pat.mu, truth.mu)
    assert np.all(np.abs(pat.jitter - 300.0) < 120.0) and np.all(np.abs(pat.spread - 180.0) < 40.0)
    assert abs(pat.lead - 120.0) < 40.0
    lifetime, crossing = sc.users.lifetime_s, 2 * sc.clusters.radius_m / sc.dbs.ground_speed_mps
    err_pred, err_persist = [], []
    for s in range(500):  # held-out flights
        w = make_world(sc, s)
        for now in (300.0, 1200.0, 2100.0):
            known = w.announce_t <= now
            for k in range(sc.clusters.count):
                mine = w.user_cluster == k
                kt = w.request_t[mine & known]
                m, left = len(kt), pat.users[k] - len(kt)
                mu, var = posterior(pat.mu[k], pat.jitter[k], pat.spread[k], m, kt.sum())
                for tau in now + np.array([300.0, 900.0, 1500.0]):
                    truth_n = _served_if_arriving(w, k, tau, lifetime, crossing)
                    seen = np.count_nonzero((kt <= tau + crossing) & (kt + lifetime >= tau))
                    fc = expected_unannounced(max(left, 0.0), mu, var, pat.spread[k], now, pat.lead,
                                              tau - lifetime, tau + crossing)
                    err_pred.append(abs(truth_n - (seen + float(fc))))
                    err_persist.append(abs(truth_n - seen))
    err_pred, err_persist = np.array(err_pred), np.array(err_persist)
    d = err_persist - err_pred
    lo = d.mean() - 2.58 * d.std(ddof=1) / np.sqrt(len(d))
    assert lo > 0, (err_pred.mean(), err_persist.mean())  # better than persistence, 99% paired interval
    assert err_pred.mean() < 0.75 * err_persist.mean(), (err_pred.mean(), err_persist.mean())


def test_a_view_whose_knowledge_moves_is_the_snapshot_at_each_decisions_information_time(sc):
    """Batch.perceived(schedule): at every decision of a flight the targets and the observation
    are exactly those of View.snapshot at the schedule's information time (what a live
    perception built from the reports that arrived holds), here through contact windows."""
    from physical.core import Batch, State, action_mask, evaluate_targets, step
    from physical.observation import Encoder, observe
    from physical.perception import Schedule
    from physical.world import View

    sched = Schedule(LinkSpec(delay=45.0, contact_period=900.0, contact_window=60.0), 60.0, 1800.0)
    worlds = [make_world(sc, s) for s in range(12)]
    truth = Batch.stack([View.truth(w) for w in worlds])
    enc = Encoder(truth.perceived(sched), tables=True)
    st = State.start(np.arange(len(worlds)), sc.clusters.count)
    rng = np.random.default_rng(0)
    checked = 0
    while not st.done.all():
        tg = enc.targets(st)
        obs = enc.observe(st, tg)
        for i in np.flatnonzero(~st.done):
            s_i = sched.info(np.array([st.t[i]]))[0]
            snap = Batch.stack([View.snapshot(worlds[i], s_i)])
            one = st.take([i])
            one.b[:] = 0
            ref_tg = evaluate_targets(snap, one)
            np.testing.assert_array_equal(ref_tg.served[0], tg.served[i])
            np.testing.assert_array_equal(ref_tg.feasible[0], tg.feasible[i])
            np.testing.assert_array_equal(observe(snap, one, ref_tg)[0], obs[i])
            checked += 1
        mask = action_mask(tg)
        st, _, _ = step(truth, st, np.array([rng.choice(np.flatnonzero(m)) for m in mask]))
    assert checked >= 30


def test_a_forecast_adds_the_expected_unannounced_requests_to_a_visit():
    from physical.core import Batch, ForecastTable, State, evaluate_targets
    from physical.perception import Schedule
    from physical.world import View

    sc_ = paper().with_overrides(users=RECURRING)
    w = make_world(sc_, 3)
    truth = Batch.stack([View.truth(w)])
    sched = Schedule(None, 60.0, 1800.0)
    plain = truth.perceived(sched)
    pat = Pattern.of_scenario(sc_)
    fc = truth.perceived(sched, ForecastTable.of(pat, 1))
    st = State.start([0], sc_.clusters.count)
    a, b = evaluate_targets(plain, st), evaluate_targets(fc, st)
    assert np.all(b.served >= a.served) and b.served.sum() > a.served.sum()
    assert np.all(b.pending_later >= a.pending_later)
    # the forecast knows every user will request: what it adds is at most the users not yet heard of
    heard = (w.announce_t <= 0.0)
    for k in range(sc_.clusters.count):
        assert b.served[0, k] + b.pending_later[0, k] + b.expired[0, k] <= pat.users[k] + 1e-6 + \
            np.count_nonzero(heard & (w.user_cluster == k))
