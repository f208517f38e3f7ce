"""Fidelity of the faulty link through two real zenoh sessions on loopback (fixed seeds)."""

import numpy as np
import pytest
from scipy import stats

from bridge.faults import LinkSpec
from bridge.messages import Telemetry

from bridge_fixtures import ZenohHarness

N = 10_000


def tele(i):
    return Telemetry(dbs=0, flight=0, step=i, node=1, x=0.0, y=0.0, energy_used_j=1.0, energy_return_j=2.0)


def seqs(h):
    return np.array([m.seq for m in h.got])


def test_bernoulli_loss_inside_99pct_binomial_interval():
    loss = 0.3
    with ZenohHarness(LinkSpec(loss=loss), seed=11) as h:
        h.stream(N, 0.0, tele)
        delivered = h.recv.stats()["delivered"]
        lo, hi = stats.binom.interval(0.99, N, 1 - loss)
        assert lo <= delivered <= hi, (delivered, lo, hi)
        assert h.send.stats()["dropped"]["loss"] == N - delivered
        assert h.recv.stats()["duplicates"] == 0 and h.recv.stats()["reordered"] == 0


def test_gilbert_elliott_mean_burst_length_near_one_over_r():
    p, r = 0.02, 0.25
    n = 2 * N
    with ZenohHarness(LinkSpec(ge_p=p, ge_r=r), seed=12) as h:
        h.stream(n, 0.0, tele)
        got = seqs(h)
    received = np.zeros(n + 2, dtype=bool)
    received[got] = True
    lost = ~received[1:n + 1]
    # runs of consecutive missing sequence numbers
    edges = np.diff(np.concatenate([[0], lost.astype(int), [0]]))
    bursts = np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)
    assert len(bursts) > 200
    mean = bursts.mean()
    # burst length is geometric(r): sd = sqrt(1 - r) / r; 4 standard errors
    se = np.sqrt(1 - r) / r / np.sqrt(len(bursts))
    assert abs(mean - 1 / r) < 4 * se, (mean, 1 / r, se)
    # and the lost fraction is near the stationary bad probability p / (p + r)
    assert abs(lost.mean() - p / (p + r)) < 0.02


@pytest.mark.parametrize("spec, dist", [
    (LinkSpec(delay=1.0, jitter=0.5, delay_dist="uniform", reorder=True), stats.uniform(loc=0.5, scale=1.0)),
    (LinkSpec(delay=2.0, jitter=0.3, delay_dist="normal", reorder=True), stats.norm(loc=2.0, scale=0.3)),
    (LinkSpec(delay=0.5, jitter=0.4, delay_dist="pareto", pareto_alpha=2.5, reorder=True),
     stats.lomax(c=2.5, loc=0.5, scale=0.4)),
], ids=["uniform", "normal", "pareto"])
def test_delay_samples_pass_ks_against_configured_distribution(spec, dist):
    with ZenohHarness(spec, seed=13) as h:
        h.stream(N, 0.0, tele)  # all sent at t=0; delivered one by one at each due time
        ages = h.recv.age_samples()
        assert len(ages) == N
        # the receiver's measured age (its clock at arrival minus the message's t)
        assert stats.kstest(ages, dist.cdf).pvalue > 0.01
        # and a wrong distribution is rejected (the test has power)
        wrong = stats.norm(loc=dist.mean() * 1.05, scale=dist.std())
        assert stats.kstest(ages, wrong.cdf).pvalue < 1e-6


def _simulated_reorders(n, dt, spec, replicas=200, seed=99):
    rng = np.random.default_rng(seed)
    send = np.arange(n) * dt
    counts = []
    for _ in range(replicas):
        arrive = send + np.maximum(0.0, spec.delay + rng.uniform(-spec.jitter, spec.jitter, n))
        # a duplicated message's first copy is whichever of its two copies arrives first
        copy = send + np.maximum(0.0, spec.delay + rng.uniform(-spec.jitter, spec.jitter, n))
        dup = rng.random(n) < spec.duplicate
        arrive = np.where(dup, np.minimum(arrive, copy), arrive)
        # message i is late if some later-sent message arrived before it
        suffix_min = np.minimum.accumulate(arrive[::-1])[::-1]
        later_min = np.concatenate([suffix_min[1:], [np.inf]])
        counts.append(int(np.sum(arrive > later_min)))
    return np.array(counts)


def test_duplicates_and_reorders_at_configured_rates():
    dup, dt = 0.05, 0.01
    spec = LinkSpec(delay=0.2, jitter=0.02, delay_dist="uniform", reorder=True, duplicate=dup)
    with ZenohHarness(spec, seed=14) as h:
        h.stream(N, dt, tele)
        r, s = h.recv.stats(), h.send.stats()
    lo, hi = stats.binom.interval(0.99, N, dup)
    assert lo <= s["duplicated"] <= hi and r["duplicates"] == s["duplicated"]
    assert r["delivered"] == N  # every copy counted as a duplicate and dropped
    # reorders: the count among first copies must lie in the central 99% of the model's replicas
    sim = _simulated_reorders(N, dt, spec)
    lo, hi = np.quantile(sim, [0.005, 0.995])
    assert sim.mean() > 100
    assert lo <= r["reordered"] <= hi, (r["reordered"], lo, hi)


def test_no_duplicates_or_reorders_when_not_configured():
    spec = LinkSpec(delay=0.2, jitter=0.05, delay_dist="uniform", reorder=False, loss=0.1)
    with ZenohHarness(spec, seed=15) as h:
        h.stream(N, 0.01, tele)
        r = h.recv.stats()
        assert r["duplicates"] == 0 and r["reordered"] == 0
        got = seqs(h)
        assert np.all(np.diff(got) > 0)


def test_partition_delivers_nothing_and_heals_on_clear():
    with ZenohHarness(LinkSpec(), seed=16) as h:
        h.send.set_spec(LinkSpec(partition=True))
        h.stream(1000, 0.01, tele)
        assert h.recv.stats()["delivered"] == 0 and h.send.stats()["dropped"]["partition"] == 1000
        h.send.clear()
        h.stream(1000, 0.01, tele)
        assert h.recv.stats()["delivered"] == 1000
